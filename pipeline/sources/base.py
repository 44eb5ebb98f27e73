"""The one protocol every source policy follows (paper §IV: the source π0(a | x)).

    source.sample(obs, generator) -> actions

obs: (B, obs_horizon, obs_dim) NORMALISED observations (the training windows' space);
actions: (B, pred_horizon, action_dim) NORMALISED action chunks, on obs's device, aligned
like the training windows: entry obs_horizon − 1 is the action for the current step (the
one whose observation is obs[:, -1]); the entries before it are past and never executed.
Sources that think in raw units (heuristics, DAPG policies) hold the dataset's Normalizer
and convert at their edges. `ref` is the string that names the source in configs and on the
command line: "gaussian", "cvae:RUN", "heuristic", "dapg:PATH", optionally with a
degradation suffix. Every kind is built by name in pipeline/sources/registry.py.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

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

    accepts_image_obs = True     # it ignores the observation, so one that sees is as good as any

    def __init__(self, ctx: SourceContext):
        self.ref, self.shape = "gaussian", (ctx.pred_horizon, ctx.action_dim)

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        return torch.randn((obs.shape[0], *self.shape), device=obs.device, dtype=obs.dtype, generator=generator)


def make_gaussian_source(arg: str, ctx: SourceContext) -> GaussianSource:
    """The "gaussian" kind's factory (pipeline/sources/kinds.py)."""
    return GaussianSource(ctx)


def plan_chunk(plan, ctx: SourceContext, noise: float, generator, like):
    """A hand-written source's plan as its sample: `plan` (B, H, A) env actions in [-1, 1], whose
    entry 0 is the action for the current step, aligned with the training windows (entry
    obs_horizon − 1 is the current step, the entries before it repeat the first), plus
    N(0, noise²) drawn with `generator`, clamped to the box and normalised; on `like`'s device
    and dtype. The heuristics' shared tail (pipeline/sources/heuristic.py, wipe_heuristic.py)."""
    import numpy as np  # noqa: PLC0415
    import torch  # noqa: PLC0415

    past = ctx.obs_horizon - 1
    plan = np.concatenate([np.repeat(plan[:, :1], past, axis=1), plan[:, :ctx.pred_horizon - past]], axis=1)
    act = torch.as_tensor(plan, dtype=torch.float64)
    if noise > 0:
        act = act + noise * torch.randn(act.shape, generator=generator, dtype=torch.float64)
    act = act.clamp(-1.0, 1.0)
    return ctx.normalizer.action.normalize(act).to(device=like.device, dtype=like.dtype)
