"""The one protocol every source policy follows (paper §IV: the source π0(a | x)).

    source.sample(obs, generator) -> actions

obs: (B, obs_horizon, obs_dim) NORMALISED observations (the training windows' space);
actions: (B, pred_horizon, action_dim) NORMALISED action chunks, on obs's device, aligned
like the training windows: entry obs_horizon − 1 is the action for the current step (the
one whose observation is obs[:, -1]); the entries before it are past and never executed.
Sources that think in raw units (heuristics, DAPG policies) hold the dataset's Normalizer
and convert at their edges. `ref` is the string that names the source in configs and on the
command line: "gaussian", "cvae:RUN", "heuristic", "dapg:PATH", optionally with a
degradation suffix (see `make_source`).

Sources are registered by kind in SOURCE_KINDS: kind -> factory(arg, ctx) where ctx is a
SourceContext giving the task name, horizons, normaliser and where runs live.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import torch
from torch import Tensor

from pipeline.data.normalize import Normalizer


class Source(Protocol):
    ref: str

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor: ...


@dataclass(frozen=True)
class SourceContext:
    task: str | None
    obs_dim: int
    action_dim: int
    obs_horizon: int
    pred_horizon: int
    normalizer: Normalizer
    runs_dir: Path | None = None      # where "cvae:RUN" looks for RUN


class GaussianSource:
    """Standard normal in normalised action space: the diffusion-policy start."""

    def __init__(self, ctx: SourceContext):
        self.ref, self.shape = "gaussian", (ctx.pred_horizon, ctx.action_dim)

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return torch.randn((obs.shape[0], *self.shape), device=obs.device, dtype=obs.dtype, generator=generator)


SOURCE_KINDS: dict[str, Callable[[str, SourceContext], Source]] = {
    "gaussian": lambda arg, ctx: GaussianSource(ctx),
}


SOURCE_ARGS = {"cvae": "RUN", "dapg": "PATH"}   # built-in kinds that need ":ARG"
NO_ARGS = ("gaussian", "grasp-heuristic")        # ... and those that take none (heuristic:NOISE is optional)


def make_source(ref: str, ctx: SourceContext) -> Source:
    """Build the source named by `ref` ("kind" or "kind:ARG"), optionally degraded by
    trailing "+noise=SIGMA" / "+blend=P" suffixes (pipeline/sources/degrade.py)."""
    from pipeline.sources.degrade import degrade, split_ref  # noqa: PLC0415  (it imports this module)

    base_ref, mods = split_ref(ref)
    kind, _, arg = base_ref.partition(":")
    if kind not in SOURCE_KINDS:
        raise ValueError(f"source: unknown kind {kind!r} in {ref!r}; known: {', '.join(sorted(SOURCE_KINDS))}")
    if kind in SOURCE_ARGS and not arg:
        raise ValueError(f"source {ref!r}: {kind} needs an argument, {kind}:{SOURCE_ARGS[kind]}")
    if kind in NO_ARGS and (arg or base_ref.endswith(":")):
        raise ValueError(f"source {ref!r}: {kind} takes no argument (got {arg!r})")
    source = SOURCE_KINDS[kind](arg, ctx)
    return degrade(source, mods, ctx, ref) if mods else source
