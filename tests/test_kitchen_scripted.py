"""The scripted Franka Kitchen expert (pipeline/sources/kitchen_scripted.py) and the
"scripted" source kind (pipeline/sources/scripted_source.py), on real FrankaKitchen-v1
rollouts (gymnasium-robotics 1.4.2, mujoco 3.11, CPU).

Measured with `run_episode` (the expert's episode drawn from default_rng(seed)), the env's
280-step limit, all four sub-tasks (microwave, kettle, light switch, slide cabinet):
seeds 0..49: all four on 47 of 50 (0.94), mean 3.94 sub-tasks, mean length 236 steps;
seeds 50..99: 46 of 50 (0.92), mean 3.92. `bridger evaluate scripted --task kitchen
--episodes 50 --seeds 0 --obs-horizon 1 --pred-horizon 1 --action-horizon 1`: 0.94, 3.94
sub-tasks (--seeds 1: 0.94, 3.92). The slow test asserts the >= 0.9 asked for on seeds 0..49.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.data.collect import collect
from pipeline.errors import UserError
from pipeline.data.normalize import MinMax, Normalizer
from pipeline.data.windows import WindowSpec
from pipeline.envs.registry import get_task
from pipeline.rollout import rollout, source_chunk_fn
from pipeline.sources import SourceContext, make_source
from pipeline.sources.kitchen_scripted import (SUBTASKS, ScriptedKitchenExpert, is_episode_start,
                                               is_reset_obs, run_episode, subtask_done)

KITCHEN = get_task("kitchen")


def _ctx(task_name: str, obs_horizon: int = 1, pred_horizon: int = 1) -> SourceContext:
    task = get_task(task_name)
    ident = lambda n: MinMax(-np.ones(n), np.ones(n))   # noqa: E731  identity normaliser
    return SourceContext(task_name, task.obs_dim, task.action_dim, obs_horizon, pred_horizon,
                         Normalizer(ident(task.obs_dim), ident(task.action_dim)))


def _rate(seeds) -> tuple[float, float, list]:
    env = KITCHEN.make(0)
    ex = ScriptedKitchenExpert(seed=0)
    done = [run_episode(ex, env, s)[0] for s in seeds]
    env.close()
    counts = np.array([len(d) for d in done])
    return float(np.mean(counts == 4)), float(counts.mean()), done


def test_expert_completes_all_four_in_random_orders():
    env = KITCHEN.make(0)
    ex = ScriptedKitchenExpert(seed=0)
    orders, results = [], []
    for seed in (0, 1, 2):
        done, steps, _ = run_episode(ex, env, seed)
        orders.append(tuple(ex.order))
        results.append((done, steps))
    env.close()
    assert all(sorted(d) == sorted(SUBTASKS) for d, _ in results), results
    assert all(steps <= KITCHEN.max_episode_steps for _, steps in results)
    assert len(set(orders)) == 3                          # the order is drawn per episode
    # the env reports the sub-tasks in the order the expert did them
    assert [d for d, _ in results] == [list(o) for o in orders]


def test_fixed_order_and_episode_parameters_vary():
    ex = ScriptedKitchenExpert(seed=0, order=("kettle", "microwave", "slide cabinet", "light switch"))
    a, b = ex.new_episode(np.random.default_rng(1)), ex.new_episode(np.random.default_rng(2))
    assert a.order == b.order == ["kettle", "microwave", "slide cabinet", "light switch"]
    assert a.speed != b.speed and a.door_tilt != b.door_tilt and a.lift != b.lift


def test_reset_detection_and_done_tests():
    env = KITCHEN.make(0)
    obs, _ = env.reset(seed=3)
    obs = obs.copy()
    assert is_reset_obs(obs) and is_episode_start(obs, None)
    assert not any(subtask_done(obs, t) for t in SUBTASKS)
    ex = ScriptedKitchenExpert(seed=0)
    ex.reset(np.random.default_rng(3))
    for _ in range(15):
        nxt, *_ = env.step(ex.act(obs))
        obs = nxt.copy()
    env.close()
    assert not is_reset_obs(obs)                          # the arm has moved off its reset posture
    assert not is_episode_start(obs, obs)


def test_batched_policy_runs_in_collect():
    """`policy()` is a pipeline.data.collect Policy: one episode per row, restarted (new order)
    at each reset; two successive episodes both finish all four sub-tasks."""
    ex = ScriptedKitchenExpert(seed=5)
    eps = collect(KITCHEN, ex.policy(), episodes=2, seed=0)
    assert len(eps) == 2
    assert all(ep.success.any() for ep in eps)           # task.success = all four sub-tasks
    assert all(len(ep.success) <= KITCHEN.max_episode_steps for ep in eps)
    a = ex.policy()(np.zeros((3, 59)))
    assert a.shape == (3, 9) and np.all(np.abs(a) <= 1)


def test_scripted_source_in_rollouts():
    """The registered "scripted" source drives the rollout loop used by `bridger evaluate`
    (one expert episode per rollout key; chunks of one action)."""
    ctx = _ctx("kitchen")
    source = make_source("scripted", ctx)
    assert source.ref == "scripted"
    envs = [KITCHEN.make(0), KITCHEN.make(0)]
    results = rollout(KITCHEN, envs, source_chunk_fn(source), ctx.normalizer, WindowSpec(1, 1, 1), keys=[0, 1])
    for e in envs:
        e.close()
    assert [r.subtasks for r in results] == [4, 4], [(r.key, r.subtasks, r.length) for r in results]
    out = source.sample(torch.zeros(2, 1, 59), None)   # a batch without episode keys: per row
    assert out.shape == (2, 1, 9)


def test_scripted_source_on_door_and_refusals():
    ctx = _ctx("adroit-door", pred_horizon=4)
    source = make_source("scripted", ctx)
    task = get_task("adroit-door")
    env = task.make(0)
    res = rollout(task, [env], source_chunk_fn(source), ctx.normalizer, WindowSpec(1, 4, 1), keys=[0])[0]
    env.close()
    assert res.success, (res.length, res.subtasks)
    with pytest.raises(ValueError, match="no scripted expert"):
        make_source("scripted", _ctx("adroit-hammer"))
    with pytest.raises(ValueError, match="takes no argument"):
        make_source("scripted:1", ctx)


@pytest.mark.slow
def test_expert_rate_over_50_seeds():
    rate, mean, done = _rate(range(50))
    assert rate >= 0.9, (rate, mean, [(s, d) for s, d in enumerate(done) if len(d) < 4])
    assert mean >= 3.8


def test_ingest_rollout_with_the_scripted_expert(workdirs):
    """`bridger ingest rollout:kitchen --policy scripted`: a dataset whose reward column marks
    the step each sub-task was completed at."""
    import json  # noqa: PLC0415

    import pyarrow.parquet as pq  # noqa: PLC0415

    from stages import ingest  # noqa: PLC0415

    folder = ingest.run(ingest.IngestConfig(source="rollout:kitchen", name="k1", policy="scripted", episodes=1))
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["task"] == "kitchen" and meta["num_episodes"] == 1 and meta["success_rate"] == 1.0
    assert meta["provenance"]["policy"] == "scripted" and meta["provenance"]["action_noise"] == 0.0
    table = pq.read_table(folder / "steps.parquet")
    reward = np.array(table.column("reward").to_pylist())
    assert reward.sum() == 4 and np.all(np.isin(reward, (0.0, 1.0)))
    with pytest.raises(UserError, match="no scripted expert"):
        ingest.run(ingest.IngestConfig(source="rollout:adroit-hammer", name="k2", policy="scripted", episodes=1))
