"""The wiping task's scripted expert (pipeline/envs/wipe.py): it reads the mark from the camera
image, as a policy must, and wipes it in one of two ways chosen at random per episode.

    expert = ScriptedWipeExpert(seed=0)
    ep = expert.new_episode(np.random.default_rng(key))
    action = expert.step(ep, obs)      # obs: the pad's state (6) then the "top" frame, packed

The observation it is given is the task's image observation (pipeline/envs/image_obs.py: the
6 state values, then the top camera's RGB frame, pixels 0..255 in CHW order, any size). On an
episode's first step it finds the mark in the frame (`wipe.find_mark`: the reddest of the 9
mark squares) and plans its path; it never looks at the env's internals.

The multi-modality of the demonstrations: each episode is wiped either left to right (two
horizontal strokes, the upper one first, left to right and back) or top to bottom (two vertical
strokes, the left one first, down and back up), with probability 1/2 each. Random timing: a
pause of 0-5 steps before it moves, a travel speed of 2.0-2.8 cm a step through the air, a wiping
speed of 0.9-1.4 cm a step, and a pressing target 0.5-1.5 cm below the table's top. A pass
covers 2 of the mark's 4 rows (the pad is 6 cm wide, a cell 3 cm), so two passes clean it all.

The command is a set-point moving along the path's waypoints at those speeds (the position
actuators follow it with a lag of about 2 steps); after the last waypoint it holds the pad
lifted. `policy()` is the batched collect policy: obs (B, O) -> actions (B, 3), one expert
episode per row, started afresh when a row's observation is a reset state.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.envs import wipe as W
from pipeline.envs.registry import TASKS

STATE_DIM = 6
MODES = ("left-right", "top-bottom")
MAX_STEPS = W.MAX_STEPS
SEES = TASKS["wipe"].image      # the frame it is given: the task's camera at the task's image size


def frame_of(obs: np.ndarray) -> np.ndarray:
    """The (H, W, 3) uint8 frame packed after the 6 state values (a square frame)."""
    pixels = np.asarray(obs[STATE_DIM:], dtype=np.float64)
    side = int(round(np.sqrt(pixels.size / 3)))
    if side < 8 or 3 * side * side != pixels.size:
        raise ValueError(f"the wiping expert needs the top camera's square frame packed after the state; "
                         f"got an observation of {len(obs)} values")
    return np.clip(pixels.reshape(3, side, side).transpose(1, 2, 0), 0, 255).astype(np.uint8)


def is_reset_obs(obs: np.ndarray) -> bool:
    """The pad at rest at the start height: what every reset gives (and nothing else does)."""
    return bool(abs(obs[2] - W.START_Z) < 1e-9 and np.all(obs[3:STATE_DIM] == 0.0))


def waypoints(mark_xy: np.ndarray, mode: str, press_z: float) -> list[np.ndarray]:
    """The path over the mark: (x, y, z) points, the first above the first stroke's start."""
    c = np.asarray(mark_xy, np.float64)
    half_pass, reach = W.CELL, W.CELL * W.CELLS / 2 - W.CELL / 3      # stroke offset 3 cm; ends 4 cm out
    if mode == "left-right":   # strokes along x at y = c + 3 cm (left to right), then c - 3 cm (back)
        pts = [(-reach, half_pass), (reach, half_pass), (reach, -half_pass), (-reach, -half_pass)]
    else:                      # strokes along y at x = c - 3 cm (downwards), then c + 3 cm (back up)
        pts = [(-half_pass, reach), (-half_pass, -reach), (half_pass, -reach), (half_pass, reach)]
    xy = [c + np.array(p) for p in pts]
    path = [np.array([*xy[0], 0.03]), np.array([*xy[0], press_z])]
    path += [np.array([*p, press_z]) for p in xy[1:]]
    path.append(np.array([*xy[-1], 0.08]))
    return path


@dataclass
class WipeEpisode:
    mode: str
    pause: int
    travel: float
    wipe: float
    press_z: float
    t: int = 0
    path: list = field(default_factory=list)
    index: int = 0
    setpoint: np.ndarray | None = None
    mark: int | None = None


class ScriptedWipeExpert:
    """See the module docstring."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def new_episode(self, rng: np.random.Generator | None = None) -> WipeEpisode:
        rng = rng if rng is not None else self.rng
        return WipeEpisode(mode=MODES[int(rng.integers(2))], pause=int(rng.integers(0, 6)),
                           travel=float(rng.uniform(0.020, 0.028)), wipe=float(rng.uniform(0.009, 0.014)),
                           press_z=float(rng.uniform(-0.015, -0.005)))

    def step(self, ep: WipeEpisode, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float64)
        if ep.setpoint is None:
            ep.mark = W.find_mark(frame_of(obs))
            ep.path = waypoints(W.MARKS[ep.mark], ep.mode, ep.press_z)
            ep.setpoint = obs[:3].copy()
        ep.t += 1
        if ep.t > ep.pause and ep.index < len(ep.path):
            goal = ep.path[ep.index]
            speed = ep.travel if ep.index == 0 else ep.wipe
            delta = goal - ep.setpoint
            dist = float(np.linalg.norm(delta))
            if dist <= speed:
                ep.setpoint = goal.copy()
                ep.index += 1
            else:
                ep.setpoint = ep.setpoint + delta * (speed / dist)
        return W.action_of(ep.setpoint)

    def policy(self):
        """The batched collect policy; it needs the frame (`sees`: the camera it reads)."""
        return _CollectPolicy(self)


class _CollectPolicy:
    """obs (B, O) -> actions (B, 3); a new episode per row at each reset observation."""

    sees = SEES                         # what collect must pack into the observation it is given

    def __init__(self, expert: ScriptedWipeExpert):
        self.expert, self.episodes = expert, {}

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        out = np.empty((len(obs), 3))
        for i, o in enumerate(np.asarray(obs, np.float64)):
            if i not in self.episodes or is_reset_obs(o):
                self.episodes[i] = self.expert.new_episode()
            out[i] = self.expert.step(self.episodes[i], o)
        return out
