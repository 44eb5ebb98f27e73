"""Collect demonstrations by rolling a policy out in a registered task.

The recorded action is the one the env executed: mean + Gaussian noise, clipped to the
action space. Episode k is reset with seed + k, so a dataset is reproducible from its seed.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable

import numpy as np

from pipeline.data.steps import Episode
from pipeline.envs.camera import JPEG_QUALITY, encode_jpeg
from pipeline.envs.registry import Task

if TYPE_CHECKING:
    from pipeline.envs.camera import CameraSpec

Policy = Callable[[np.ndarray], np.ndarray]  # obs (B, obs_dim) -> mean action (B, action_dim)


def rollout_episode(env, task: Task, policy: Policy, sigma: np.ndarray, rng: np.random.Generator,
                    seed: int, camera=None) -> Episode:
    """One episode from reset(seed) until the env terminates or truncates. With `camera`
    (a pipeline.envs.camera.Camera on this env), frame t is rendered before action t, so it
    shows the scene of observation t. A policy that sees (`policy.sees`: (camera, height,
    width), as the wiping expert) is given that camera's frame packed after the state
    (pipeline/envs/image_obs.py; the same frame as the dataset's where the camera and size are
    the same); what is recorded is the state alone."""
    obs, _ = env.reset(seed=seed)
    initial = initial_state(env)
    low, high = env.action_space.low, env.action_space.high
    rec = {k: [] for k in ("obs", "act", "rew", "term", "trunc", "succ")}
    frames = []
    sees = getattr(policy, "sees", None)
    eye = None
    if sees is not None:
        from pipeline.envs.camera import Camera  # noqa: PLC0415
        from pipeline.envs.camera import decode_image  # noqa: PLC0415
        from pipeline.envs.image_obs import ImageSpec, jpeg_round_trip  # noqa: PLC0415

        spec = ImageSpec(*sees)
        shared = camera is not None and (camera.name, camera.height, camera.width) == tuple(sees)
        eye = camera if shared else Camera(env, spec.camera, spec.height, spec.width)
    try:
        while True:
            frame = None
            if camera is not None:
                frame = camera.frame()
                frames.append(encode_jpeg(frame, camera.quality))
            seen = np.asarray(obs)
            if eye is not None:       # the frame as the dataset stores it: decoded from its JPEG
                seen = spec.pack(seen, decode_image(frames[-1]) if eye is camera
                                 else jpeg_round_trip(eye.frame(), JPEG_QUALITY))
            mean = np.asarray(policy(seen[None]))[0]
            action = np.clip(mean + sigma * rng.standard_normal(mean.shape), low, high)
            next_obs, reward, terminated, truncated, info = env.step(action.astype(env.action_space.dtype))
            for key, value in zip(rec, (obs, action, reward, terminated, truncated, task.success(info))):
                rec[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
    finally:
        if eye is not None and eye is not camera:
            eye.close()
    return Episode.build(np.array(rec["obs"]), np.array(rec["act"]), np.array(rec["rew"]),
                         np.array(rec["term"]), np.array(rec["trunc"]), np.array(rec["succ"]),
                         seed=seed, where=f"rollout {task.name} seed {seed}",
                         frames={camera.name: frames} if camera is not None else None,
                         initial_state=initial)


def initial_state(env) -> dict | None:
    """The simulator state after reset: the env's own `get_env_state()` where it has one
    (Adroit: qpos, qvel and the object and target placements), else MuJoCo's qpos and qvel."""
    base = env.unwrapped
    if hasattr(base, "get_env_state"):
        state = base.get_env_state()
        if isinstance(state, dict):
            return {k: np.array(v, dtype=np.float64).reshape(-1) for k, v in state.items()}
    data = getattr(base, "data", None)
    if data is not None and hasattr(data, "qpos"):
        return {"qpos": np.array(data.qpos, dtype=np.float64), "qvel": np.array(data.qvel, dtype=np.float64)}
    return None


def collect(task: Task, policy: Policy, episodes: int, sigma: float | np.ndarray = 0.0,
            seed: int = 0, progress: Callable[[int], None] | None = None,
            camera: CameraSpec | None = None) -> list[Episode]:
    """`episodes` rollouts with per-dimension noise `sigma` (scalar or (action_dim,)); with
    `camera`, each step's frame too. Rendering draws no random numbers, so the episodes are
    the same with and without frames."""
    env = task.make(seed)
    rng = np.random.default_rng(seed)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (task.action_dim,))
    out, cam = [], None
    try:
        if camera is not None:
            from pipeline.envs.camera import Camera  # noqa: PLC0415

            cam = Camera.of(env, camera)
        for k in range(episodes):
            out.append(rollout_episode(env, task, policy, sigma, rng, seed + k, cam))
            if progress:
                progress(1)
    finally:
        if cam is not None:
            cam.close()
        env.close()
    return out


def success_rate(episodes: list[Episode]) -> float:
    """Fraction of episodes in which the env reported success at any step."""
    return float(np.mean([ep.success.any() for ep in episodes])) if episodes else 0.0


def collect_successful(task: Task, policy: Policy, episodes: int, first_seed: int, max_tries: int,
                       progress: Callable[[int], None] | None = None) -> tuple[list[Episode], int]:
    """Roll `policy` out (no added noise) with reset seeds first_seed, first_seed + 1, ... and
    keep the episodes in which the env reported success, until `episodes` are kept or
    `max_tries` were tried; returns (kept, tried). A failed episode is not a demonstration."""
    env = task.make(first_seed)
    rng = np.random.default_rng(first_seed)
    sigma = np.zeros(task.action_dim)
    kept, tried = [], 0
    try:
        while len(kept) < episodes and tried < max_tries:
            ep = rollout_episode(env, task, policy, sigma, rng, first_seed + tried)
            tried += 1
            if ep.success.any():
                kept.append(ep)
                if progress:
                    progress(len(kept))
    finally:
        env.close()
    return kept, tried
