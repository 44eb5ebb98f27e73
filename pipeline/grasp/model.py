"""How the policies see a grasp dataset: normalisation, windows, and poses <-> model space.

A grasp dataset (meta["task"] == "grasp") has one episode per object and one step per good
grasp: observation = the object's point cloud, P×3 flattened, metres, centred (cloud mean
at the origin); action = pose_to_vec(T), the 6-vector [translation, SO(3) log].

Normalisation (`grasp_normalizer`), chosen for this data rather than the per-dimension
min-max the other tasks use:
- points: ONE isotropic scale for every coordinate of every point, x_n = x / s with s the
  largest |coordinate| in the dataset (meta stats), so clouds land in [-1, 1] and keep
  their metric shape and relative size. Per-dimension min-max would stretch each of the
  P·3 slots differently (slot i is just the i-th sampled point) and distort the geometry.
- actions: per-dimension min-max to [-1, 1] of the 6-vector, as for every other task, so
  N(0, I) is a sensible Gaussian source and DDIM's x0 clipping keeps a valid range.
Both are stored as the ordinary Normalizer (min-max with low = -s, high = +s for the
points), so checkpoints and evaluation need nothing new.

The model sees one observation and predicts one action: WindowSpec(1, 1, 1) (GRASP_WINDOW).
"""
from __future__ import annotations

import numpy as np
import torch

from pipeline.data.normalize import MinMax, Normalizer
from pipeline.data.windows import WindowDataset, WindowSpec
from pipeline.grasp.se3 import pose_from_vec, pose_to_vec

GRASP_TASK = "grasp"
GRASP_WINDOW = WindowSpec(1, 1, 1)


def is_grasp(meta: dict | None) -> bool:
    return bool(meta) and meta.get("task") == GRASP_TASK


def grasp_normalizer(meta: dict) -> Normalizer:
    """The normaliser of a grasp dataset's meta.json (see the module docstring)."""
    obs, act = meta["stats"]["observation"], meta["stats"]["action"]
    s = float(max(np.abs(obs["min"]).max(), np.abs(obs["max"]).max()))
    s = s if s > 1e-9 else 1.0
    n = len(obs["min"])
    return Normalizer(MinMax(-s * np.ones(n), s * np.ones(n)), MinMax(act["min"], act["max"]))


def grasp_windows(folder, meta: dict, windows: int | None = None, episodes: int | None = None,
                  seed: int = 0) -> WindowDataset:
    """The dataset's (point cloud, grasp) pairs as windows of one step, grasp-normalised."""
    from pipeline.data.dataset import load_checked_steps  # noqa: PLC0415

    normalizer = grasp_normalizer(meta)
    steps = load_checked_steps(folder, meta)
    data = WindowDataset(steps, normalizer, GRASP_WINDOW, None, episodes, seed)
    if windows is not None:
        data = WindowDataset(steps, normalizer, GRASP_WINDOW, windows, episodes, seed)
    return data


def points_to_obs(points: np.ndarray, normalizer: Normalizer, n: int, device="cpu") -> torch.Tensor:
    """One object's cloud (P, 3) metres -> the model's observation (n, 1, P·3), normalised."""
    flat = np.asarray(points, dtype=np.float32).reshape(1, -1)
    obs = normalizer.obs.normalize(flat).astype(np.float32)
    return torch.from_numpy(np.repeat(obs, n, 0)).to(device)[:, None]


def obs_to_points(obs: torch.Tensor, normalizer: Normalizer) -> np.ndarray:
    """(B, To, P·3) normalised observations -> (B, P, 3) metres (the last observation)."""
    raw = normalizer.obs.unnormalize(obs[:, -1].detach().double().cpu().numpy())
    return raw.reshape(raw.shape[0], -1, 3)


def actions_to_poses(actions: torch.Tensor | np.ndarray, normalizer: Normalizer) -> np.ndarray:
    """(B, 1, 6) or (B, 6) normalised actions -> (B, 4, 4) gripper poses (metres)."""
    a = actions.detach().double().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
    return pose_from_vec(normalizer.action.unnormalize(a.reshape(-1, 6).astype(np.float64)))


def poses_to_actions(poses: np.ndarray, normalizer: Normalizer) -> np.ndarray:
    """(B, 4, 4) poses -> (B, 1, 6) normalised actions, float32."""
    return normalizer.action.normalize(pose_to_vec(poses)).astype(np.float32)[:, None]


def grasp_train_config(cfg):
    """A training config (any dataclass with the horizons and `net`) for a grasp dataset: one
    cloud in, one grasp out (horizons 1/1/1) and the PointNet-conditioned net "pointnet"."""
    import dataclasses  # noqa: PLC0415

    return dataclasses.replace(cfg, obs_horizon=GRASP_WINDOW.obs_horizon, pred_horizon=GRASP_WINDOW.pred_horizon,
                               action_horizon=GRASP_WINDOW.action_horizon, net="pointnet")
