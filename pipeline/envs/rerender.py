"""Camera frames for recorded demonstrations: each step's scene rebuilt from its observation.

The DAPG door demos (door-v0_demos.pickle, D4RL door-human) were recorded with mujoco-py;
replaying their actions open loop from `init_state_dict` in today's MuJoCo does not retrace
them (measured on the 25 demos: 8 of the 25 replays open the door, and joint angles drift by
0.02-0.2 rad in the median step). So frames are not made by replay but kinematically: the
door observation holds every joint but the first (qpos[1:28], the latch qpos[29] and the
hinge qpos[28]); the first, ARTz, is a slide joint, so the palm position is affine in it and
solving that line gives it exactly; the door's placement is the episode's
`init_state_dict["door_body_pos"]`. `mj_forward` then puts the model in the recorded pose,
which is rendered.

The report's `max_site_lag_m` compares the rebuilt palm and handle positions with the ones
the observation records. They are not equal, and should not be: the env reads
`site_xpos` after `mj_step`, whose kinematics were computed before the step's last 2 ms
substep, so the recorded positions lag the recorded joint angles by one substep (on the 25
door demos: at most 8.4 mm; 0.3-0.8 mm in the median step of the three demos checked).
On an observation whose kinematics are fresh (mj_forward first) the rebuild is exact to
1e-16 m (measured; tests/test_camera.py asserts under 1e-9 m and every qpos to 1e-12).

Only adroit-door is rebuilt this way: it is the one task whose human demos are here. The
other three observations drop the last six qpos (the object's joints) and give the object's
pose only in part (hammer: position and Euler angles; pen: position and axis; relocate:
differences of positions), so each would need its own rebuild, with demos to test it on.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from pipeline.data.steps import DataError, Episode
from pipeline.envs.camera import Camera, CameraSpec
from pipeline.envs.registry import Task

REBUILDABLE = ("adroit-door",)
HOW = "kinematic: each step's joint angles from its observation, door placement from init_state_dict"


def _door_pose(base, obs: np.ndarray, palm0: np.ndarray, axis: np.ndarray) -> np.ndarray:
    import mujoco  # noqa: PLC0415

    qpos = np.zeros(base.model.nq)
    qpos[1:28], qpos[29], qpos[28] = obs[:27], obs[27], obs[28]
    qpos[0] = float(np.dot(obs[29:32] - palm0, axis) / np.dot(axis, axis))
    base.data.qpos[:], base.data.qvel[:] = qpos, 0.0
    mujoco.mj_forward(base.model, base.data)
    palm = base.data.site_xpos[base.grasp_site_id]
    handle = base.data.site_xpos[base.handle_site_id]
    return np.array([np.abs(palm - obs[29:32]).max(), np.abs(handle - obs[32:35]).max()])


def _palm_line(base, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Palm position at ARTz = 0 and its change per unit ARTz, with the other joints of `obs`."""
    import mujoco  # noqa: PLC0415

    at = []
    for q0 in (0.0, 1.0):
        base.data.qpos[:] = 0.0
        base.data.qpos[0], base.data.qpos[1:28] = q0, obs[:27]
        mujoco.mj_forward(base.model, base.data)
        at.append(base.data.site_xpos[base.grasp_site_id].copy())
    return at[0], at[1] - at[0]


def rerender(task: Task, episodes: list[Episode], camera: CameraSpec, where: str,
             progress: Callable[[int], None] | None = None) -> tuple[list[Episode], dict]:
    """`episodes` with `camera`'s frames added, and a report {max_site_lag_m, frames}."""
    if task.name not in REBUILDABLE:
        raise DataError(f"{where}: --camera on recorded demonstrations is implemented for "
                        f"{', '.join(REBUILDABLE)} (got task {task.name}); record frames live with "
                        f"`bridger ingest rollout:{task.name} --camera NAME` instead")
    missing = [i for i, ep in enumerate(episodes) if not ep.initial_state or "door_body_pos" not in ep.initial_state]
    if missing:
        raise DataError(f"{where}: episodes {missing[:5]} have no init_state_dict['door_body_pos']; "
                        "the door's placement is needed to render them")
    env = task.make(0)
    base = env.unwrapped
    cam = Camera.of(env, camera)
    worst, out = 0.0, []
    try:
        for ep in episodes:
            base.model.body_pos[base.door_body_id] = ep.initial_state["door_body_pos"]
            obs = ep.observation.astype(np.float64)
            frames = []
            for t in range(len(obs)):
                palm0, axis = _palm_line(base, obs[t])
                worst = max(worst, float(_door_pose(base, obs[t], palm0, axis).max()))
                frames.append(cam.jpeg())
            out.append(Episode(ep.observation, ep.action, ep.reward, ep.terminated, ep.truncated, ep.success,
                               seed=ep.seed, initial_state=ep.initial_state,
                               frames={**ep.frames, camera.name: frames}))
            if progress:
                progress(1)
    finally:
        cam.close()
        env.close()
    return out, {"max_site_lag_m": worst, "frames": sum(len(e) for e in out)}
