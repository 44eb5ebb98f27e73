"""Grasp sources (paper App. C): the heuristic sphere source in the source protocol.

    "grasp-heuristic"            always the grasp heuristic
    "heuristic"                  the grasp heuristic when the context's task is "grasp",
                                 else the Adroit heuristics (pipeline/sources/heuristic.py)

`GraspHeuristicSource.sample(obs (B, 1, P·3) normalised)` un-normalises each cloud to
metres, draws one pose per row with pipeline.grasp.heuristic.heuristic_grasps (on a sphere
of radius mean distance + 0.5/8 m about the cloud's mean, +z pointing at it, random roll),
and returns its 6-vector normalised, (B, 1, 6). Randomness: one numpy seed drawn from the
torch generator, so the same generator state gives the same poses. "gaussian" (N(0, I) in
normalised action space) and "cvae:RUN" (a CVAE conditioned on the PointNet encoding,
pipeline/sources/cvae.py) need nothing grasp-specific here.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from pipeline.grasp.heuristic import heuristic_grasps
from pipeline.grasp.model import obs_to_points, poses_to_actions
from pipeline.sources.base import SourceContext


class GraspHeuristicSource:
    def __init__(self, ctx: SourceContext, ref: str = "grasp-heuristic"):
        if ctx.action_dim != 6 or ctx.obs_dim % 3:
            raise ValueError(f"{ref}: needs a grasp dataset (action_dim 6, obs = P·3 points), got "
                             f"obs_dim {ctx.obs_dim}, action_dim {ctx.action_dim}")
        self.ref, self.normalizer, self.pred_horizon = ref, ctx.normalizer, ctx.pred_horizon
        import pipeline.grasp.heuristic as module  # noqa: PLC0415
        self.code_files = (module.__file__,)

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device
                                 if generator is not None else "cpu").item())
        rng = np.random.default_rng(seed)
        clouds = obs_to_points(obs, self.normalizer)                       # (B, P, 3) metres
        # clouds repeat (one object, many grasps): draw all poses of one cloud in one call
        poses = np.empty((len(clouds), 4, 4))
        start = 0
        while start < len(clouds):
            end = start + 1
            while end < len(clouds) and np.array_equal(clouds[end], clouds[start]):
                end += 1
            poses[start:end] = heuristic_grasps(clouds[start], end - start, rng)
            start = end
        a = torch.from_numpy(poses_to_actions(poses, self.normalizer)).to(obs.device, obs.dtype)
        return a.expand(-1, self.pred_horizon, -1).contiguous()


def make_grasp_heuristic(arg: str, ctx: SourceContext) -> GraspHeuristicSource:
    return GraspHeuristicSource(ctx)
