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
