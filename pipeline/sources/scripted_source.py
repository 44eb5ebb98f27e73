"""A task's scripted expert as a source: "scripted" (the Franka Kitchen expert on "kitchen",
the door expert on "adroit-door"). Which expert a task has is the task's own fact
(`Task.scripted`: a "module:function" returning its `ExpertAdapter`; `door_expert` and
`kitchen_expert` here).

The scripted experts (pipeline/sources/kitchen_scripted.py, scripted.py) are closed-loop
controllers with per-episode state (sub-task order or mode, phase, timing). The rollout loop
samples a source one episode at a time with that episode's own generator, seeded with the
episode key (pipeline.rollout._source_sample), so the source keeps one expert episode per key
(`generator.initial_seed()`) and starts a new one, its parameters drawn from
np.random.default_rng(key), when the observation jumps back to the env's reset state. Called
without a generator, or on a batch (as training does with dataset windows), each row gets its
own episode by position in the batch, started afresh whenever it looks like an episode start.

    o   = unnormalize(obs[:, -1])               (B, O) raw, the newest observation
    a   = expert step on o                      (B, A) in the env's [-1, 1] box
    out = normalize(a) repeated over the chunk   (B, H, A) normalised

Only the chunk's current entry (obs_horizon - 1) is closed loop: the expert advances one step
per call, so evaluate it with action_horizon 1 (the entries after it repeat the action).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from pipeline.envs.registry import TASKS, tasks_with
from pipeline.errors import UserError
from pipeline.sources.base import SourceContext

MAX_EPISODES = 512      # episodes kept (oldest dropped first)


@dataclass
class ExpertAdapter:
    """How the scripted-source and collect code drive one task's scripted expert."""

    make: Callable[[int], object]                       # seed -> expert
    new_episode: Callable[[object, np.random.Generator], object]
    step: Callable[[object, object, np.ndarray], np.ndarray]
    is_start: Callable[[np.ndarray, np.ndarray | None, object], bool]   # (obs, prev obs, episode)
    max_steps: int
    files: tuple[str, ...]                              # files[0]: the module that defines the expert
    sees: tuple[str, int, int] | None = None            # (camera, height, width): the frame it reads,
    #                                                     packed after the state (pipeline/envs/image_obs.py)


def kitchen_expert() -> ExpertAdapter:
    from pipeline.sources import kitchen_scripted as K  # noqa: PLC0415

    return ExpertAdapter(make=lambda seed: K.ScriptedKitchenExpert(seed=seed),
                         new_episode=lambda ex, rng: ex.new_episode(rng),
                         step=lambda ex, ep, o: ex.step(ep, o),
                         is_start=lambda o, prev, ep: K.is_episode_start(o, prev),
                         max_steps=K.MAX_STEPS, files=(K.__file__,))


def door_expert() -> ExpertAdapter:
    from pipeline.sources import _adroit as A  # noqa: PLC0415
    from pipeline.sources import scripted as S  # noqa: PLC0415

    return ExpertAdapter(make=lambda seed: S.ScriptedDoorExpert(seed=seed),
                         new_episode=lambda ex, rng: ex.new_episode(rng),
                         step=lambda ex, ep, o: ex.act_in(ep, o),
                         is_start=lambda o, prev, ep: prev is None or S.is_reset_obs(o),
                         max_steps=200, files=(S.__file__, A.__file__))


def wipe_expert() -> ExpertAdapter:
    from pipeline.envs import wipe as W  # noqa: PLC0415
    from pipeline.sources import wipe_scripted as S  # noqa: PLC0415

    return ExpertAdapter(make=lambda seed: S.ScriptedWipeExpert(seed=seed),
                         new_episode=lambda ex, rng: ex.new_episode(rng),
                         step=lambda ex, ep, o: ex.step(ep, o),
                         is_start=lambda o, prev, ep: prev is None or S.is_reset_obs(o),
                         max_steps=S.MAX_STEPS, files=(S.__file__, W.__file__),
                         sees=S.SEES)


def expert_adapter(task: str | None) -> ExpertAdapter | None:
    """The scripted expert of `task` (`Task.scripted`), or None where it has none."""
    t = TASKS.get(task)
    return t.hook("scripted")() if t is not None and t.scripted is not None else None


def _known() -> str:
    return ", ".join(sorted(tasks_with("scripted")))


class NoScriptedExpert(UserError):
    pass


def scripted_policy(task: str, seed: int):
    """The task's scripted expert as a batched collect policy (obs (B, O) -> actions (B, A)),
    and the file that defines it (a manifest input of the data it makes)."""
    adapter = expert_adapter(task)
    if adapter is None:
        raise NoScriptedExpert(f"rollout:{task}: --policy scripted: no scripted expert for this task "
                               f"(known: {_known()})")
    return adapter.make(seed).policy(), Path(adapter.files[0])


class _Row:
    __slots__ = ("episode", "prev", "steps")

    def __init__(self, episode):
        self.episode, self.prev, self.steps = episode, None, 0


class ScriptedSource:
    """See the module docstring."""

    def __init__(self, ctx: SourceContext):
        adapter = expert_adapter(ctx.task)
        if adapter is None:
            raise ValueError(f"scripted source: no scripted expert for task {ctx.task!r}; known: {_known()}")
        self.ref, self.ctx = "scripted", ctx
        self.adapter = adapter
        self.expert = self.adapter.make(0)
        self.code_files = self.adapter.files
        self.sees = self.adapter.sees          # the frame it must be given (None: the state alone)
        self._episodes: dict[object, _Row] = {}

    def _row(self, key, obs: np.ndarray, seed: int | None) -> _Row:
        row = self._episodes.get(key)
        if row is None or row.steps >= self.adapter.max_steps or self.adapter.is_start(obs, row.prev, row.episode):
            rng = np.random.default_rng(seed)
            row = _Row(self.adapter.new_episode(self.expert, rng))
            self._episodes.pop(key, None)
            self._episodes[key] = row
            while len(self._episodes) > MAX_EPISODES:
                self._episodes.pop(next(iter(self._episodes)))
        return row

    def act(self, raw: np.ndarray, generator: torch.Generator | None = None) -> np.ndarray:
        """Raw observations (B, O) -> env actions (B, A), one expert step per row."""
        out = np.empty((len(raw), self.ctx.action_dim))
        for i, o in enumerate(raw):
            if generator is not None and len(raw) == 1:
                seed = int(generator.initial_seed())
                key = ("episode", seed)
            else:
                seed, key = None, ("row", i)
            row = self._row(key, o, seed)
            out[i] = self.adapter.step(self.expert, row.episode, o)
            row.prev, row.steps = o.copy(), row.steps + 1
        return out

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """obs (B, obs_horizon, obs_dim) normalised -> (B, pred_horizon, action_dim) normalised."""
        raw = self.ctx.normalizer.obs.unnormalize(obs[:, -1].detach().to("cpu", torch.float64)).numpy()
        act = torch.as_tensor(np.clip(self.act(raw, generator), -1.0, 1.0), dtype=torch.float64)
        out = self.ctx.normalizer.action.normalize(act).to(device=obs.device, dtype=obs.dtype)
        return out[:, None].expand(-1, self.ctx.pred_horizon, -1).contiguous()


def make_scripted_source(arg: str, ctx: SourceContext) -> ScriptedSource:
    return ScriptedSource(ctx)
