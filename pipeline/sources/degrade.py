"""Degraded sources, to study how source quality moves the result (paper Thm. 1: the
nearer π0 is to the expert, the tighter the bound).

A ref may end in any number of "+NAME=VALUE" suffixes, applied left to right:

    "cvae:RUN+noise=0.3"    a0 + 0.3 xi, xi ~ N(0, I) in normalised action space
                            (adds 0.3^2 to every element's variance)
    "heuristic+blend=0.5"   per sample, with probability 0.5 a standard-normal chunk
                            (the Gaussian source) instead: the mixture
                            0.5 N(0, I) + 0.5 π0
    "dapg:P+noise=0.1+blend=0.2"   noise first, then the mixture

Both draw from the caller's generator, so a degraded source is as repeatable as its base.
"""
from __future__ import annotations

import torch
from torch import Tensor

from pipeline.sources.base import GaussianSource, Source, SourceContext
from pipeline.sources.ref import split_ref  # noqa: F401  (the suffixes' parser, re-exported)



class _Wrapper:
    """A degradation sees what its base sees: it takes the observations its base takes
    (`accepts_image_obs`: packed ones that see) and needs the frame its base needs (`sees`)."""

    @property
    def accepts_image_obs(self) -> bool:
        return bool(getattr(self.base, "accepts_image_obs", False))

    @property
    def sees(self):
        return getattr(self.base, "sees", None)


class NoisySource(_Wrapper):
    """a0 + sigma * xi: the base source blurred in normalised space."""

    def __init__(self, base: Source, sigma: float, ref: str):
        if sigma < 0:
            raise ValueError(f"source {ref!r}: noise must be >= 0, got {sigma}")
        self.base, self.sigma, self.ref = base, float(sigma), ref

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return self._noisy(self.base.sample(obs, generator), generator)

    def sample_posterior(self, action: Tensor, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """The base's posterior draw (the `posterior` coupling), blurred the same way."""
        return self._noisy(self.base.sample_posterior(action, obs, generator), generator)

    def _noisy(self, a0: Tensor, generator) -> Tensor:
        return a0 + self.sigma * torch.randn(a0.shape, device=a0.device, dtype=a0.dtype, generator=generator)


class BlendSource(_Wrapper):
    """Per sample: the Gaussian source with probability p, else the base source."""

    def __init__(self, base: Source, p: float, ctx: SourceContext, ref: str):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"source {ref!r}: blend must be in [0, 1], got {p}")
        self.base, self.p, self.ref = base, float(p), ref
        self.gaussian = GaussianSource(ctx)

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return self._blend(self.base.sample(obs, generator), obs, generator)

    def sample_posterior(self, action: Tensor, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """The base's posterior draw (the `posterior` coupling), mixed the same way."""
        return self._blend(self.base.sample_posterior(action, obs, generator), obs, generator)

    def _blend(self, a0: Tensor, obs: Tensor, generator) -> Tensor:
        noise = self.gaussian.sample(obs, generator).to(a0.dtype)              # (B, H, A)
        pick = torch.rand((a0.shape[0], 1, 1), device=a0.device, generator=generator) < self.p
        return torch.where(pick, noise, a0)


def degrade(source: Source, mods: list[tuple[str, float]], ctx: SourceContext, ref: str) -> Source:
    """Wrap `source` in each degradation of `mods`, in order; the outer one's ref is `ref`."""
    base_ref = source.ref
    for name, value in mods:
        base_ref = f"{base_ref}+{name}={value:g}"
        source = NoisySource(source, value, base_ref) if name == "noise" else BlendSource(source, value, ctx, base_ref)
    source.ref = ref
    return source
