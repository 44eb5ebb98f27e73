"""A task owns its facts (pipeline/envs/registry.py `Task`): a toy gym task, one `Task` entry
and the code it names (all in this file), is made, named, recorded and driven by its own
heuristic and scripted expert without any other table being touched. And the real tasks'
facts, read from the Task, are the ones the code used before they moved there."""
from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from pipeline.data.normalize import MinMax, Normalizer
from pipeline.data.windows import WindowSpec
from pipeline.envs import registry
from pipeline.envs.names import NAMED_TASKS, dimension_names
from pipeline.envs.registry import TASKS, Task, get_task, task_for_env_id, tasks_with
from pipeline.rollout import KeyPositions, RolloutHook, rollout, source_chunk_fn
from pipeline.sources import SourceContext, make_source
from pipeline.sources.heuristic import HeuristicSource
from pipeline.sources.scripted_source import NoScriptedExpert, scripted_policy

from tests.toy_task import ENV_ID, TOY, ToyReach


@pytest.fixture()
def toy(monkeypatch):
    """The toy Task entry, and nothing else, added to the registry for one test."""
    monkeypatch.setitem(TASKS, TOY.name, TOY)
    yield TOY
    gym.registry.pop(ENV_ID, None)


def _ctx(task: Task, obs_horizon=1, pred_horizon=4) -> SourceContext:
    ident = lambda n: MinMax(-np.ones(n), np.ones(n))   # noqa: E731  identity on [-1, 1]
    return SourceContext(task.name, task.obs_dim, task.action_dim, obs_horizon, pred_horizon,
                         Normalizer(ident(task.obs_dim), ident(task.action_dim)))


class _Positions(RolloutHook):
    """Keeps, per step, the positions the rollout reported and the env's own at that moment."""

    def __init__(self):
        self.reset, self.steps = None, []

    def wants(self, key):
        return True

    def on_reset(self, key, obs, positions, env=None):
        self.reset = positions

    def on_step(self, key, step, action, reward, success, positions, env=None, obs=None):
        data, model = env.unwrapped.data, env.unwrapped.model
        site = lambda n: data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n)]   # noqa: E731
        body = data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "puck")]
        self.steps.append((positions, {"tip": site("tip").copy(), "puck": body.copy(), "goal": site("goal").copy()}))


def test_a_new_task_is_one_entry(toy):
    assert get_task("toy-reach") is toy and task_for_env_id("BridgerToyReach-v3") is toy
    assert "toy-reach" in tasks_with("heuristic") and "toy-reach" in tasks_with("scripted")
    gym.registry.pop(ENV_ID, None)
    env = toy.make(seed=3)                       # its register hook ran before gym.make
    assert ENV_ID in gym.registry and isinstance(env.unwrapped, ToyReach)
    obs, _ = env.reset(seed=3)
    again, _ = toy.make(seed=3).reset(seed=3)
    np.testing.assert_array_equal(obs, again)    # seeded
    assert dimension_names("toy-reach") == (("slide_x", "slide_y"), ("push_x", "push_y"))
    assert list(KeyPositions(env)()) == ["tip", "puck", "goal"]
    env.close()


def test_a_new_tasks_rollout_records_its_key_positions(toy):
    env = toy.make(seed=0)
    hook = _Positions()
    zero = lambda obs, keys, cb: np.zeros((len(obs), 4, 2))   # noqa: E731
    [res] = rollout(toy, [env], zero, _ctx(toy).normalizer, WindowSpec(1, 4, 2), keys=[5], hook=hook)
    env.close()
    assert res.length == toy.max_episode_steps and not res.success    # the task's step limit
    assert list(hook.reset) == ["tip", "puck", "goal"]
    assert len(hook.steps) == res.length
    for got, want in hook.steps:
        assert list(got) == list(want)
        for label in want:
            np.testing.assert_allclose(got[label], want[label], rtol=0, atol=1e-6)


@pytest.mark.parametrize("ref", ["heuristic:0.01", "scripted"])
def test_a_new_tasks_heuristic_and_scripted_expert(toy, ref):
    ctx = _ctx(toy)
    source = make_source(ref, ctx)
    env = toy.make(seed=0)
    results = rollout(toy, [env], source_chunk_fn(source), ctx.normalizer, WindowSpec(1, 4, 1), keys=[0, 1])
    env.close()
    assert all(r.success for r in results), [(r.key, r.length) for r in results]
    policy, code = scripted_policy("toy-reach", seed=0)
    assert code.name == "toy_task.py" and policy(np.zeros((3, 2))).shape == (3, 2)


def test_a_task_without_a_heuristic_or_expert_says_which_have(toy, monkeypatch):
    bare = Task("toy-bare", ENV_ID, 2, 2, 40, register=f"{__name__}:register_toy")
    monkeypatch.setitem(TASKS, bare.name, bare)
    ctx = _ctx(bare)
    with pytest.raises(ValueError, match="no heuristic for task 'toy-bare'; known: adroit-door, adroit-hammer, "
                                         "wipe, toy-reach$"):
        make_source("heuristic", ctx)
    with pytest.raises(ValueError, match="no scripted expert for task 'toy-bare'; known: adroit-door, kitchen, "
                                         "toy-reach, wipe$"):
        make_source("scripted", ctx)
    with pytest.raises(NoScriptedExpert, match=r"\(known: adroit-door, kitchen, toy-reach, wipe\)$"):
        scripted_policy("toy-bare", 0)
    assert dimension_names("toy-bare") is None           # no layout: no names (as Kitchen)


# --- the real tasks' facts ---------------------------------------------------------------------

def test_the_real_tasks_facts():
    """What the tables outside Task said before (rollout.KEY_POSITIONS, names.NAMED_TASKS,
    heuristic.TASKS / settings.HEURISTIC_TASKS, scripted_source.EXPERTS)."""
    assert NAMED_TASKS == ("adroit-door", "adroit-hammer", "adroit-pen", "adroit-relocate")
    assert tasks_with("heuristic") == ("adroit-door", "adroit-hammer", "wipe")
    assert tasks_with("scripted") == ("adroit-door", "kitchen", "wipe")
    assert {n: t.register for n, t in TASKS.items() if t.register != "gymnasium_robotics"} == \
        {"wipe": "pipeline.envs.wipe:register"}
    palm = ("palm", "site", "S_grasp")
    assert {t.env_id.split("-v")[0]: t.key_positions for t in TASKS.values()} == {
        "AdroitHandDoor": (palm, ("handle", "site", "S_handle"), ("target", "site", "S_handle_target")),
        "AdroitHandHammer": (palm, ("object", "body", "Object"), ("target", "site", "S_target")),
        "AdroitHandPen": (palm, ("object", "body", "Object"), ("target", "body", "target")),
        "AdroitHandRelocate": (palm, ("object", "body", "Object"), ("target", "site", "target")),
        "FrankaKitchen": (("gripper", "site", "end_effector"), ("microwave", "site", "microhandle_site"),
                          ("kettle", "site", "kettle_site"), ("light_switch", "site", "light_site"),
                          ("slide_cabinet", "site", "slide_site")),
        "BridgerWipe": (("pad", "site", "pad_centre"),),
    }
    linked = tuple(n for n, t in TASKS.items() if t.heuristic == "pipeline.sources.heuristic:HeuristicSource")
    assert HeuristicSource.PLANS_FOR == linked        # the class plans for just the tasks that name it
    for task in TASKS.values():                       # every hook a task names resolves
        for fact in ("obs_layout", "heuristic", "scripted"):
            assert getattr(task, fact) is None or callable(task.hook(fact)), (task.name, fact)


def test_the_real_tasks_refusals_keep_their_text():
    pen = get_task("adroit-pen")
    ident = lambda n: MinMax(-np.ones(n), np.ones(n))   # noqa: E731
    ctx = SourceContext("adroit-pen", pen.obs_dim, pen.action_dim, 2, 16,
                        Normalizer(ident(pen.obs_dim), ident(pen.action_dim)))
    known = "known: adroit-door, adroit-hammer, wipe"
    with pytest.raises(ValueError, match=f"^heuristic source: no heuristic for task 'adroit-pen'; {known}$"):
        make_source("heuristic", ctx)
    with pytest.raises(ValueError, match="^heuristic source: no heuristic for task None; known: adroit-door, "
                                         "adroit-hammer$"):   # the Adroit class's own tasks
        HeuristicSource(SourceContext(None, 39, 28, 2, 16, ctx.normalizer))
    with pytest.raises(NoScriptedExpert, match=r"^rollout:adroit-pen: --policy scripted: no scripted expert for "
                                               r"this task \(known: adroit-door, kitchen, wipe\)$"):
        scripted_policy("adroit-pen", 0)


def test_the_registry_imports_no_heavy_module():
    """Task names its code by strings: importing the registry loads no torch, MuJoCo, gymnasium
    or source module."""
    import subprocess
    import sys
    code = ("import sys, pipeline.envs.registry; "
            "print(sorted(m for m in ('torch', 'mujoco', 'gymnasium', 'gymnasium_robotics', "
            "'pipeline.sources.heuristic', 'pipeline.envs.names') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_resolve_and_register_refs():
    assert registry.resolve("pipeline.envs.names:qpos_obs")(["a", "b"]) == ["a", "b"]
    with pytest.raises(ValueError, match="expected 'module:name'"):
        registry.resolve("pipeline.envs.names")
    registry.register_env(None)                       # nothing to register: no-op
