"""The wiping task's heuristic source, the paper's kind (App. C, wound cleaning: a reference
wiping trajectory through the centre of the surface that ignores the image).

The reference is the scripted expert's left-to-right wipe of the centre mark
(pipeline/sources/wipe_scripted.waypoints at (0, 0), pressing 1 cm below the table's top):
down onto the upper stroke's start, along it, over to the lower stroke and back, then up. From
the newest observation's pad position alone (never the frame), `plan` picks where on that path
the pad is and returns the next pred_horizon set-points along it at the expert's mean speeds:

  * farther than 3 cm from the path: the approach, straight towards the path's start at 2.4 cm
    a step, levelling at the path's start height;
  * on the path: the nearest point of it (ahead of the last waypoint passed), then along the
    path at 1.15 cm a step; past its end, hold the end.

So it wipes the centre mark when that is the one there (1 in 9 episodes) and the table's centre
otherwise: an informative source about how to wipe, not where. Seeded Gaussian noise (std
`noise` in action units, default 0.05 = 1.5 cm in x and y) makes it a distribution. Batched and
env-free: obs (B, To, O) normalised -> (B, H, 3) normalised; O may be an observation that sees
(the frame packed after the 6 state values): only the state is read.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from pipeline.envs import wipe as W
from pipeline.sources.base import SourceContext, plan_chunk
from pipeline.sources.wipe_scripted import waypoints

DEFAULT_NOISE = 0.05
TRAVEL, WIPE = 0.024, 0.0115        # metres a step: the expert's mean speeds
ON_PATH = 0.03


def _path() -> tuple[np.ndarray, np.ndarray]:
    """The reference polyline (P, 3) and its cumulative arc length (P,)."""
    pts = np.array(waypoints(np.zeros(2), "left-right", -0.01))
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, s


def _at(pts: np.ndarray, s: np.ndarray, where: np.ndarray) -> np.ndarray:
    """Points at arc lengths `where` (clipped to the path)."""
    where = np.clip(where, 0.0, s[-1])
    return np.stack([np.interp(where, s, pts[:, j]) for j in range(3)], axis=-1)


def _project(pts: np.ndarray, s: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(distance to the path, arc length of the nearest point) of the point p (3,)."""
    best = (np.inf, 0.0)
    for i in range(len(pts) - 1):
        a, b = pts[i], pts[i + 1]
        d = b - a
        u = float(np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0))
        dist = float(np.linalg.norm(a + u * d - p))
        if dist < best[0] - 1e-9:
            best = (dist, s[i] + u * (s[i + 1] - s[i]))
    return best


class WipeHeuristicSource:
    """See the module docstring."""

    accepts_image_obs = True     # it reads the 6 state values in front of a packed frame

    def __init__(self, ctx: SourceContext, noise: float = DEFAULT_NOISE):
        if ctx.action_dim != 3:
            raise ValueError(f"wipe heuristic: expected 3 action dims, the dataset has {ctx.action_dim}")
        self.ctx, self.noise, self.H = ctx, float(noise), ctx.pred_horizon
        self.ref = "heuristic" if noise == DEFAULT_NOISE else f"heuristic:{noise:g}"
        self.code_files = (__file__, W.__file__)
        self.pts, self.s = _path()

    def plan(self, pad: np.ndarray) -> np.ndarray:
        """Pad positions (B, 3) -> set-points as actions (B, H, 3) in [-1, 1], no noise."""
        out = np.empty((len(pad), self.H, 3))
        steps = np.arange(1, self.H + 1)
        for i, p in enumerate(pad):
            dist, where = _project(self.pts, self.s, p)
            if dist > ON_PATH:                        # the approach: straight to the path's start
                goal = self.pts[0]
                delta = goal - p
                n = max(float(np.linalg.norm(delta)), 1e-12)
                travel = np.minimum(steps * TRAVEL, n)[:, None]
                targets = p + delta / n * travel
            else:
                targets = _at(self.pts, self.s, where + steps * WIPE)
            out[i] = W.action_of(targets)
        return out

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """obs (B, obs_horizon, O) normalised -> (B, pred_horizon, 3) normalised."""
        state_dim = 6
        low, high = self.ctx.normalizer.obs.low[:state_dim], self.ctx.normalizer.obs.high[:state_dim]
        from pipeline.data.normalize import MinMax  # noqa: PLC0415

        raw = MinMax(low, high).unnormalize(obs[:, -1, :state_dim].detach().to("cpu", torch.float64)).numpy()
        return plan_chunk(self.plan(raw[:, :3]), self.ctx, self.noise, generator, obs)


def make(ctx: SourceContext, noise: float = DEFAULT_NOISE) -> WipeHeuristicSource:
    """The wipe task's `Task.heuristic` factory."""
    return WipeHeuristicSource(ctx, noise)
