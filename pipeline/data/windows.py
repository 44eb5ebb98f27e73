"""Training windows over the step table, as Diffusion Policy's sequence sampler makes them.

A window is pred_horizon consecutive steps of one episode; the model sees the first
obs_horizon observations and predicts all pred_horizon actions (it will execute
action_horizon of them). Windows start up to obs_horizon - 1 steps before an episode and
end up to action_horizon - 1 steps after it; those positions repeat the edge step. A window
never crosses an episode boundary.

Every window's row indices are computed once, (W, pred_horizon) int; a batch is one numpy
fancy-indexing gather from the normalised arrays, so the loader costs far less than a step.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.data.normalize import Normalizer
from pipeline.data.steps import Steps


@dataclass(frozen=True)
class WindowSpec:
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8

    def __post_init__(self):
        if not 1 <= self.obs_horizon <= self.pred_horizon:
            raise ValueError(f"need 1 <= obs_horizon ({self.obs_horizon}) <= pred_horizon "
                             f"({self.pred_horizon})")
        if not 1 <= self.action_horizon <= self.pred_horizon - self.obs_horizon + 1:
            raise ValueError(f"need 1 <= action_horizon ({self.action_horizon}) <= pred_horizon "
                             f"- obs_horizon + 1 ({self.pred_horizon - self.obs_horizon + 1})")


def episode_windows(start: int, end: int, spec: WindowSpec) -> np.ndarray:
    """(n, pred_horizon) row indices of every window of the episode in rows [start, end).

    First window begins obs_horizon - 1 before `start`, last ends action_horizon - 1 after
    `end - 1`; indices outside the episode are clamped to its first or last row. An episode
    too short for the full rule still gives one window.
    """
    first = start - (spec.obs_horizon - 1)
    last = end - spec.pred_horizon + (spec.action_horizon - 1)
    begins = np.arange(first, max(last, first) + 1)
    rows = begins[:, None] + np.arange(spec.pred_horizon)[None, :]
    return np.clip(rows, start, end - 1)


def window_rows(bounds: np.ndarray, spec: WindowSpec) -> tuple[np.ndarray, np.ndarray]:
    """All windows of all episodes: rows (W, pred_horizon) int64, episode (W,) int64."""
    per_episode = [episode_windows(int(s), int(e), spec) for s, e in bounds]
    episode = np.repeat(np.arange(len(bounds)), [len(w) for w in per_episode])
    return np.concatenate(per_episode), episode


def spread_choice(total: int, n: int, seed: int) -> np.ndarray:
    """n of range(total), one drawn at random from each of n equal strata: sorted, spread
    evenly over the whole range (not a prefix), reproducible from `seed`."""
    if not 1 <= n <= total:
        raise ValueError(f"cannot choose {n} of {total}")
    edges = np.linspace(0, total, n + 1)
    lo, hi = np.ceil(edges[:-1]).astype(np.int64), np.ceil(edges[1:]).astype(np.int64)
    hi = np.maximum(hi, lo + 1)
    return np.random.default_rng(seed).integers(lo, hi)


class WindowDataset(torch.utils.data.Dataset):
    """Normalised windows: item i (or an index array) -> {"obs", "action"} float32 tensors.

    obs (B, obs_horizon, obs_dim), action (B, pred_horizon, action_dim); a single int index
    drops the B axis. `episodes` keeps that many episodes (spread evenly, seeded), then
    `windows` keeps that many of their windows (likewise) - the paper's data-size subsets.
    """

    def __init__(self, steps: Steps, normalizer: Normalizer, spec: WindowSpec = WindowSpec(),
                 windows: int | None = None, episodes: int | None = None, seed: int = 0):
        self.spec = spec
        self.normalizer = normalizer
        self.obs = np.ascontiguousarray(normalizer.obs.normalize(steps.observation), np.float32)
        self.action = np.ascontiguousarray(normalizer.action.normalize(steps.action), np.float32)
        rows, episode = window_rows(steps.episode_bounds(), spec)
        if episodes is not None:
            keep = spread_choice(steps.num_episodes, episodes, seed)
            mask = np.isin(episode, keep)
            rows, episode = rows[mask], episode[mask]
        if windows is not None:
            pick = spread_choice(len(rows), windows, seed)
            rows, episode = rows[pick], episode[pick]
        self.rows, self.episode = rows, episode  # (W, pred_horizon), (W,)

    def __len__(self) -> int:
        return len(self.rows)

    def gather(self, index) -> dict[str, np.ndarray]:
        """The numpy arrays for `index` (int or (B,) ints): obs (B, To, O), action (B, H, A)."""
        rows = self.rows[index]  # (B, H) or (H,)
        return {"obs": self.obs[rows[..., :self.spec.obs_horizon]], "action": self.action[rows]}

    def __getitem__(self, index) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v) for k, v in self.gather(index).items()}

    def batches(self, batch_size: int, seed: int = 0, drop_last: bool = True):
        """Endless shuffled batches (an epoch is a permutation), without a DataLoader."""
        rng = np.random.default_rng(seed)
        while True:
            order = rng.permutation(len(self))
            stop = len(order) - batch_size + 1 if drop_last else len(order)
            for i in range(0, max(stop, 0), batch_size):
                yield self[order[i:i + batch_size]]


def make_loader(dataset: WindowDataset, batch_size: int, shuffle: bool = True, seed: int = 0,
                drop_last: bool = True, num_workers: int = 0) -> torch.utils.data.DataLoader:
    """A DataLoader whose sampler yields whole batches of indices; the dataset gathers each
    batch in one call (no per-item collation)."""
    generator = torch.Generator().manual_seed(seed)
    base = (torch.utils.data.RandomSampler(dataset, generator=generator) if shuffle
            else torch.utils.data.SequentialSampler(dataset))
    sampler = torch.utils.data.BatchSampler(base, batch_size, drop_last)
    return torch.utils.data.DataLoader(dataset, sampler=sampler, batch_size=None,
                                       num_workers=num_workers,
                                       collate_fn=lambda batch: batch)


def load_training_data(folder, spec: WindowSpec = WindowSpec(), windows: int | None = None,
                       episodes: int | None = None, seed: int = 0) -> WindowDataset:
    """A dataset folder's windows, normalised with the statistics in its meta.json."""
    from pipeline.data.dataset import load_checked_steps, load_meta  # noqa: PLC0415

    meta = load_meta(folder)
    steps = load_checked_steps(folder, meta)
    normalizer = Normalizer.from_stats(meta["stats"])
    return WindowDataset(steps, normalizer, spec, windows, episodes, seed)
