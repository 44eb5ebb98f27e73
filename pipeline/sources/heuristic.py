"""Hand-crafted heuristic source policies for Adroit door and hammer (paper, Appendix C):

  door:   move the hand towards the handle, close the hand, rotate the wrist (forearm roll
          kept a little ahead of the observed latch angle, palm following the handle's
          swing), pull back; once the door is ajar, let go, go round its free edge and push
          it open from behind (door normal from the observed hinge angle);
  hammer: move the hand down onto the hammer's handle (it always starts at the same place),
          close the hand, raise the arm until the head (from the observed hammer pose) is
          at the nail's height, then swing the arm sideways into the nail, back, and again;
          a hammer dropped on the table is reached for again.

Measured (predict 16, execute 8): door 0.30 (seeds 0..19), hammer 0.20 (seeds 0..19 and
20..49); the paper reports 0.22 and 0.11. Most hammer failures drop the hammer on a hit or
hit the nail off-centre.

Deliberately crude: from the newest observation of the window only, pick a phase (palm to
target distance, whether the fingers are closed, latch / door angle) and return an
open-loop chunk of `pred_horizon` actuator targets ramping from the current joints towards
the phase's goal, plus seeded Gaussian noise (so the source is a distribution). The reach
uses one constant Cartesian->joint map (the damped pseudo-inverse of the palm Jacobian at
the rest pose), no IK, no model of the latch or the door.

Batched and env-free: obs (B, obs_horizon, obs_dim) normalised -> actions (B, pred_horizon,
action_dim) normalised, through the dataset's Normalizer held from the SourceContext.
Built by the registry as "heuristic": the task's own heuristic (`Task.heuristic`, a
"module:factory" called with (ctx, noise)), ValueError for a task without one. Door and
hammer name `HeuristicSource`, which dispatches on ctx.task. "heuristic:0.1" sets the noise
std (in env-action units, default 0.05).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from pipeline.envs.registry import TASKS, tasks_with
from pipeline.sources import _adroit as A
from pipeline.sources.base import SourceContext, plan_chunk

DEFAULT_NOISE = 0.05

# Closed-hand targets (raw rad) for the 22 hand joints FFJ3..THJ0.
_F = [0.0, 1.3, 1.4, 1.2]
_CLOSED = np.array([*_F, *_F, *_F, 0.3, *_F, 0.35, 1.2, 0.1, 0.4, -0.7])


@lru_cache(maxsize=2)
def _reach_map(task: str) -> np.ndarray:
    """(n_arm, 3): Cartesian palm displacement -> arm joint displacement at the rest pose."""
    import mujoco  # noqa: PLC0415

    name = "adroit_door.xml" if task == "adroit-door" else "adroit_hammer.xml"
    m = mujoco.MjModel.from_xml_path(str(A.door_xml().with_name(name)))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "S_grasp")
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, site)
    n = 4 if task == "adroit-door" else 2          # ARTz, ARRx, ARRy, (ARRz) / ARRx, ARRy
    J = jp[:, :n]
    return J.T @ np.linalg.inv(J @ J.T + 1e-3 * np.eye(3))


class HeuristicSource:
    """See the module docstring."""

    PLANS_FOR = ("adroit-door", "adroit-hammer")   # the tasks its code plans for (their Task.heuristic names it)

    # door heuristic constants (world-frame offsets, metres; rad)
    GRASP_OFFSET = np.array([0.0, -0.02, 0.01])
    LATCH_OPEN = 1.3
    TURN_STEP = 0.15
    PULL_STEP = (-0.1, -0.5, 0.0)
    GAIN = 2.5
    SWEEP_AT = 0.3
    SWEEP_Z = 0.12
    SWEEP_OUT = 0.17
    SWEEP_FRONT = 0.32
    SWEEP_BACK = 0.14
    PUSH_AT = 0.05
    PUSH_DEPTH = 0.15
    CLOSED_AT = 0.4
    HOLD_PUSH = (0.0, 0.0, -0.03)
    ROLL = 1.2
    ROLL_LEAD = 0.6
    # hammer heuristic constants (joint targets ARRx, ARRy, WRJ1, WRJ0 in rad; metres)
    H_CLOSED_AT = 0.6                    # mean finger flexion of a closed hand
    H_REACH = (0.2, -0.04, 0.1, 0.15)   # arm down over the handle, wrist tilted to it
    H_LOW = 0.025                        # palm this close above the hammer: close the hand
    H_LOST_Z = 0.04                      # hammer back on the table while the hand is up
    H_KZ = 3.0                           # ARRx change per metre the head is below the nail
    H_MAX_STEP = 0.2                     # ... at most, per chunk
    H_RAISED = 0.03                      # head within this of the nail's height: swing
    H_SWING = -0.3                       # ARRy of the swing (its joint limit)
    H_BACK_AT = -0.25                    # swung this far: come back (ARRy 0), then again
    H_WRIST = -0.15                      # WRJ1 while striking
    H_ROLL = (-0.18, -1.8)               # WRJ0 = a + b (nail height - 0.113): keep the head level
    H_ARM_RATIO = (1.0, 1.85)            # joint / actuator target ratio of ARRx, ARRy when held

    def __init__(self, ctx: SourceContext, noise: float = DEFAULT_NOISE):
        if ctx.task not in self.PLANS_FOR:
            raise _no_heuristic(ctx.task, self.PLANS_FOR)
        self.task, self.ctx, self.noise = ctx.task, ctx, float(noise)
        self.code_files = (A.__file__,)  # the shared Adroit helpers shape its actions too
        self.ref = "heuristic" if noise == DEFAULT_NOISE else f"heuristic:{noise:g}"
        self.H = ctx.pred_horizon
        self.reach = _reach_map(ctx.task)
        door = ctx.task == "adroit-door"
        self.lo, self.hi = (A.DOOR_CTRL_LO, A.DOOR_CTRL_HI) if door else (A.HAMMER_CTRL_LO, A.HAMMER_CTRL_HI)

    # ------------------------------------------------------------------ raw plans
    def plan(self, o: np.ndarray) -> np.ndarray:
        """Raw observations (B, obs_dim) -> env actions in [-1, 1] (B, H, action_dim), no noise."""
        return self._door(o) if self.task == "adroit-door" else self._hammer(o)

    def _ramp(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """(B, D) current and goal targets -> (B, H, D) linear ramp reaching the goal at H/2."""
        s = np.clip(np.arange(1, self.H + 1) / max(1, self.H // 2), 0.0, 1.0)[None, :, None]
        return start[:, None] + s * (goal - start)[:, None]

    def _door(self, o: np.ndarray) -> np.ndarray:
        B = len(o)
        q = np.zeros((B, 28))
        q[:, 1:28] = o[:, A.DOOR_Q]
        q[:, 0] = o[:, A.DOOR_PALM][:, 1] + 0.2            # ARTz: rough, from the palm's y
        palm, handle = o[:, A.DOOR_PALM], o[:, A.DOOR_HANDLE]
        lat = o[:, A.DOOR_LATCH]
        flex = o[:, [6, 10, 14, 19]].mean(axis=1)          # FF/MF/RF/LF J2 flexion
        to_grasp = handle + self.GRASP_OFFSET - palm
        dist = np.linalg.norm(to_grasp, axis=1)
        # phases, from this observation only (no memory): the finger flexion is the memory
        lost = np.linalg.norm(handle - palm, axis=1) > 0.12
        reach = lost | ((flex < 0.25) & (dist > 0.03))
        closed = ~reach & (flex > self.CLOSED_AT)
        turn = closed & (lat < self.LATCH_OPEN)
        pull = closed & (lat >= self.LATCH_OPEN)
        # Cartesian palm displacement wanted over the chunk
        d = np.where(reach[:, None], to_grasp, to_grasp + np.array(self.HOLD_PUSH))   # reach / hold on
        # turn: the handle swings down (then towards -x) about the latch axis: follow it
        tangent = np.stack([-np.sin(lat), np.zeros(B), -np.cos(lat)], axis=1)
        d = np.where(turn[:, None], (handle - palm) + self.TURN_STEP * tangent, d)
        # pull: straight back towards the arm, leaning the palm onto the (now upright) lever
        d = np.where(pull[:, None], (handle - palm) + np.array(self.PULL_STEP), d)
        # sweep: once the door is ajar, let go, come round its free edge and push it open
        # from behind (door normal and edge direction from the observed hinge angle)
        phi = o[:, A.DOOR_HINGE]
        sweep = phi > self.SWEEP_AT
        n = np.stack([-np.sin(phi), np.cos(phi), np.zeros(B)], axis=1)     # out of its back
        e = np.stack([-np.cos(phi), -np.sin(phi), np.zeros(B)], axis=1)    # towards the free edge
        axis = handle + 0.15 * n + np.array([0.0, 0.0, self.SWEEP_Z])              # ~ the latch axis
        r = palm - axis
        s_, u_ = (r * e).sum(1), (r * n).sum(1)
        front = u_ < 0.04
        way = np.where((front & (s_ < 0.16))[:, None], axis + self.SWEEP_OUT * e - self.SWEEP_FRONT * n,
                       np.where(front[:, None], axis + self.SWEEP_OUT * e + self.SWEEP_BACK * n,
                                axis - self.PUSH_AT * e - self.PUSH_DEPTH * n))
        d = np.where(sweep[:, None], way - palm, d)
        goal = q.copy()
        goal[:, :4] = q[:, :4] + self.GAIN * (self.reach @ d.T).T
        goal[:, 6:] = np.where((reach | sweep)[:, None], np.zeros(22), _CLOSED)
        goal[:, 3] = np.where(sweep, 0.0, goal[:, 3])
        goal[:, 4:6] = 0.0                                  # wrist held straight
        # rotate the wrist: roll the forearm with the latch
        goal[:, 3] = np.where(turn & ~sweep, np.minimum(q[:, 3] + self.ROLL, lat + self.ROLL_LEAD), goal[:, 3])
        goal[:, 3] = np.where(pull & ~sweep, q[:, 3], goal[:, 3])
        ctrl = self._ramp(self._ctrl_door(q), self._ctrl_door(goal))
        return A.to_action(ctrl, self.lo, self.hi)

    @staticmethod
    def _ctrl_door(q: np.ndarray) -> np.ndarray:
        """Joint goals -> actuator targets (arm servos settle at 2.5 x target; no gravity model)."""
        c = q.copy()
        c[:, :4] = q[:, :4] / 2.5
        c[:, 1] -= 0.035                                   # rough constant gravity offset (ARRx)
        return c

    def _hammer(self, o: np.ndarray) -> np.ndarray:
        q = o[:, A.HAMMER_Q].copy()                         # ARRx, ARRy, WRJ1, WRJ0, hand (22)
        obj, palm = o[:, A.HAMMER_OBJ], o[:, A.HAMMER_PALM]
        nail_z = o[:, A.HAMMER_NAIL][:, 2]
        closed = o[:, [5, 9, 13, 18]].mean(axis=1) > self.H_CLOSED_AT
        low = palm[:, 2] < obj[:, 2] + self.H_LOW
        lost = closed & (obj[:, 2] < self.H_LOST_Z) & (palm[:, 2] > obj[:, 2] + 0.06)
        reach = (~low & ~closed) | lost                      # move the hand down onto the handle
        strike = closed & ~lost                              # (between: low and open -> close the hand)
        goal = q.copy()
        goal[:, :4] = np.where(reach[:, None], np.array(self.H_REACH), q[:, :4])
        goal[:, 4:] = np.where(reach[:, None], np.zeros(22), _CLOSED)
        # raise the arm (ARRx < 0 is up) until the head is at the nail's height, then swing
        head = A.hammer_head(o)
        arrx = q[:, 0] - np.clip(self.H_KZ * (nail_z - head[:, 2]), -self.H_MAX_STEP, self.H_MAX_STEP)
        raised = head[:, 2] > nail_z - self.H_RAISED
        arry = np.where(raised & (q[:, 1] > self.H_BACK_AT), self.H_SWING, 0.0)
        roll = self.H_ROLL[0] + self.H_ROLL[1] * (nail_z - 0.113)
        hit = np.stack([arrx, arry, np.full_like(arrx, self.H_WRIST), roll], axis=1)
        goal[:, :4] = np.where(strike[:, None], hit, goal[:, :4])
        c = goal.copy()
        c[:, :2] = goal[:, :2] / np.array(self.H_ARM_RATIO)
        start = q.copy()
        start[:, :4] = c[:, :4]                               # arm and wrist: the target at once
        return A.to_action(self._ramp(start, c), self.lo, self.hi)

    # ------------------------------------------------------------------ Source protocol
    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """obs (B, obs_horizon, obs_dim) normalised -> (B, pred_horizon, action_dim) normalised."""
        raw = self.ctx.normalizer.obs.unnormalize(obs[:, -1].detach().to("cpu", torch.float64)).numpy()
        plan = self.plan(raw)  # (B, H, A): plan[:, 0] is the action for the current step
        return plan_chunk(plan, self.ctx, self.noise, generator, obs)


def _no_heuristic(task, known) -> ValueError:
    return ValueError(f"heuristic source: no heuristic for task {task!r}; known: {', '.join(known)}")


def make_heuristic_source(arg: str, ctx: SourceContext):
    """The task's heuristic (`Task.heuristic`) with noise std `arg` (default DEFAULT_NOISE)."""
    task = TASKS.get(ctx.task)
    factory = task.hook("heuristic") if task is not None else None
    if factory is None:
        raise _no_heuristic(ctx.task, tasks_with("heuristic"))
    return factory(ctx, float(arg) if arg else DEFAULT_NOISE)

