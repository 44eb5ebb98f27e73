"""The in-memory form of a dataset: episodes, and the flat step table they make.

Every reader returns a list of `Episode`; `Steps.from_episodes` validates them and lays them
end to end, one row a step, which is what both `steps.parquet` and `episodes.mcap` hold.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import UserError


class DataError(UserError):
    """Bad input data. The message names the file (or source) and what was wrong."""


def read_json(path: Path, missing: str) -> dict:
    """Parse a JSON file; DataError naming the file when it is absent (`missing` says what
    the folder should be) or not valid JSON."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: missing; {missing}") from None
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc


@dataclass
class Episode:
    """One demonstration. T steps: observation_t, the action taken in it, what followed.

    observation (T, obs_dim), action (T, action_dim), reward (T,), terminated (T,),
    truncated (T,), success (T,). `seed` is the env reset seed when known; `initial_state`
    the simulator state the episode started from when the source recorded it (the DAPG
    demos' `init_state_dict`: qpos, qvel, ...; 1-D float64 arrays); `frames` camera name ->
    T encoded images (JPEG bytes), frame t showing the scene of observation t.
    """

    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    seed: int | None = None
    initial_state: dict | None = None
    frames: dict = field(default_factory=dict)

    @classmethod
    def build(cls, observation, action, reward=None, terminated=None, truncated=None,
              success=None, seed: int | None = None, where: str = "episode",
              initial_state: dict | None = None, frames: dict | None = None) -> "Episode":
        """Coerce arrays to their dtypes, fill what the source lacks, and validate.

        A missing reward is 0, missing flags are False except `truncated` on the last step
        (an episode that ends without a terminal state was cut off).
        """
        observation = np.asarray(observation)
        action = np.asarray(action)
        t = len(observation)
        if terminated is None:
            terminated = np.zeros(t, bool)
        if truncated is None:
            truncated = np.zeros(t, bool)
            if t and not np.asarray(terminated, bool)[-1]:
                truncated[-1] = True
        ep = cls(observation=observation, action=action,
                 reward=np.zeros(t) if reward is None else np.asarray(reward),
                 terminated=np.asarray(terminated), truncated=np.asarray(truncated),
                 success=np.zeros(t, bool) if success is None else np.asarray(success),
                 seed=seed, initial_state=_initial_state(initial_state, where),
                 frames=_frames(frames, t, where))
        ep.validate(where)
        with np.errstate(over="ignore"):        # an overflow is reported just below, by name
            ep.observation = ep.observation.astype(np.float32)
            ep.action = ep.action.astype(np.float32)
        ep.reward = ep.reward.astype(np.float64).reshape(t)
        ep.validate(where, stored=True)          # what is written must be finite too (1e39 -> inf in float32)
        for name in ("terminated", "truncated", "success"):
            setattr(ep, name, getattr(ep, name).astype(bool).reshape(t))
        return ep

    def __len__(self) -> int:
        return len(self.observation)

    def validate(self, where: str, stored: bool = False) -> None:
        """Raise DataError naming `where` when shapes disagree or values are not finite real
        numbers (`stored`: checking the float32 / float64 arrays that will be written)."""
        obs, act = self.observation, self.action
        if obs.ndim != 2 or act.ndim != 2:
            raise DataError(f"{where}: observations and actions must be 2-D (T, dim); "
                            f"got observations {obs.shape} and actions {act.shape}")
        if len(obs) == 0:
            raise DataError(f"{where}: episode has no steps")
        if obs.shape[1] == 0 or act.shape[1] == 0:
            raise DataError(f"{where}: observations and actions need at least one dimension; got "
                            f"observations {obs.shape} and actions {act.shape}")
        if len(obs) != len(act):
            raise DataError(f"{where}: {len(obs)} observations but {len(act)} actions")
        for name in ("reward", "terminated", "truncated", "success"):
            n = np.asarray(getattr(self, name)).size
            if n != len(obs):
                raise DataError(f"{where}: {name} has {n} values for {len(obs)} steps")
        for name, arr in (("observations", obs), ("actions", act), ("rewards", self.reward)):
            dtype = np.asarray(arr).dtype
            if not np.issubdtype(dtype, np.number) or np.issubdtype(dtype, np.complexfloating):
                raise DataError(f"{where}: {name} are not real numbers (dtype {dtype})")
            bad = ~np.isfinite(np.asarray(arr) if stored else np.asarray(arr, dtype=np.float64))
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                kind = "overflow float32 (|value| > 3.4e38) or are" if stored else "hold"
                raise DataError(f"{where}: {name} {kind} {int(bad.sum())} NaN or infinite values "
                                f"(first at step {row})")


def _initial_state(state: dict | None, where: str) -> dict | None:
    """{key: 1-D finite float64 array}, keys in the source's order."""
    if state is None:
        return None
    if not isinstance(state, dict) or not state:
        raise DataError(f"{where}: the initial state must be a non-empty dict of arrays, got {type(state).__name__}")
    out = {}
    for key, value in state.items():
        try:
            arr = np.asarray(value, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise DataError(f"{where}: initial state {key!r} is not numeric") from None
        if not isinstance(key, str) or not key or not np.isfinite(arr).all():
            raise DataError(f"{where}: initial state {key!r} must be a named array of finite numbers")
        out[key] = arr
    return out


def _frames(frames: dict | None, t: int, where: str) -> dict:
    out = {}
    for name, images in (frames or {}).items():
        images = list(images)
        if len(images) != t or not all(isinstance(b, bytes) and b for b in images):
            raise DataError(f"{where}: camera {name!r} needs one encoded image (bytes) per step: "
                            f"{len(images)} for {t} steps")
        out[str(name)] = images
    return out


@dataclass
class Steps:
    """All episodes end to end, one row a step (N rows).

    episode_index (N,) int32, frame_index (N,) int32, timestamp (N,) float64 seconds since
    the episode start, observation (N, obs_dim) float32, action (N, action_dim) float32,
    reward (N,) float64, terminated/truncated/success (N,) bool.
    """

    episode_index: np.ndarray
    frame_index: np.ndarray
    timestamp: np.ndarray
    observation: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    seeds: list = field(default_factory=list)
    initial_states: list = field(default_factory=list)   # per episode: {key: array} or None
    frames: dict = field(default_factory=dict)           # camera -> N encoded images, row-aligned

    COLUMNS = ("episode_index", "frame_index", "timestamp", "observation", "action",
               "reward", "terminated", "truncated", "success")

    @classmethod
    def from_episodes(cls, episodes: list[Episode], fps: float, where: str = "input") -> "Steps":
        """Concatenate episodes; every episode must have the same observation and action dims."""
        if not episodes:
            raise DataError(f"{where}: no episodes")
        obs_dim, act_dim = episodes[0].observation.shape[1], episodes[0].action.shape[1]
        for i, ep in enumerate(episodes):
            if ep.observation.shape[1] != obs_dim or ep.action.shape[1] != act_dim:
                raise DataError(f"{where}: episode {i} has dims obs {ep.observation.shape[1]}, "
                                f"action {ep.action.shape[1]}; episode 0 has {obs_dim}, {act_dim}")
        cameras = sorted(episodes[0].frames)
        for i, ep in enumerate(episodes):
            if sorted(ep.frames) != cameras:
                raise DataError(f"{where}: episode {i} has camera frames {sorted(ep.frames)}; "
                                f"episode 0 has {cameras}")
        keys = [None if ep.initial_state is None else list(ep.initial_state) for ep in episodes]
        if any(k != keys[0] for k in keys):
            raise DataError(f"{where}: episodes record different initial-state keys "
                            f"({keys[0]} in episode 0, {next(k for k in keys if k != keys[0])} elsewhere)")
        lengths = np.array([len(ep) for ep in episodes])
        frame = np.concatenate([np.arange(n, dtype=np.int32) for n in lengths])
        cat = lambda name: np.concatenate([getattr(ep, name) for ep in episodes])  # noqa: E731
        return cls(episode_index=np.repeat(np.arange(len(episodes), dtype=np.int32), lengths),
                   frame_index=frame, timestamp=frame / float(fps),
                   observation=cat("observation"), action=cat("action"), reward=cat("reward"),
                   terminated=cat("terminated"), truncated=cat("truncated"),
                   success=cat("success"), seeds=[ep.seed for ep in episodes],
                   initial_states=[ep.initial_state for ep in episodes] if keys[0] is not None else [],
                   frames={c: [b for ep in episodes for b in ep.frames[c]] for c in cameras})

    def __len__(self) -> int:
        return len(self.frame_index)

    @property
    def num_episodes(self) -> int:
        return int(self.episode_index[-1]) + 1 if len(self) else 0

    @property
    def obs_dim(self) -> int:
        return int(self.observation.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])

    def episode_bounds(self) -> np.ndarray:
        """(E, 2) int64 [start, end) row of each episode."""
        starts = np.flatnonzero(np.r_[True, np.diff(self.episode_index) != 0])
        return np.stack([starts, np.r_[starts[1:], len(self)]], axis=1)

    def differences(self, other: "Steps") -> list[str]:
        """Names of columns that differ from `other` (exact comparison), with a short reason."""
        out = []
        for name in self.COLUMNS:
            a, b = getattr(self, name), getattr(other, name)
            if a.shape != b.shape:
                out.append(f"{name}: shape {a.shape} != {b.shape}")
            elif not np.array_equal(a, b):
                n = int(np.sum(a != b))
                out.append(f"{name}: {n} values differ")
        return out


def _quantile(x: np.ndarray, q: float) -> list[float]:
    return np.quantile(x, q, axis=0).tolist()


def column_stats(x: np.ndarray) -> dict[str, list[float]]:
    """Per-dimension statistics of x (N, D), computed in float64: min/max/mean/std/q01/q99."""
    x = np.asarray(x, dtype=np.float64)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "q01": _quantile(x, 0.01), "q99": _quantile(x, 0.99)}


def compute_stats(steps: Steps) -> dict[str, dict[str, list[float]]]:
    """Statistics of the observation, action and reward columns, as meta.json stores them."""
    return {"observation": column_stats(steps.observation),
            "action": column_stats(steps.action),
            "reward": column_stats(steps.reward[:, None])}


__all__ = ["DataError", "Episode", "Steps", "column_stats", "compute_stats"]
