"""Observation and action names of the Adroit tasks come from the env's own model and match
the values the env returns, dimension by dimension; ingest records them in meta.json."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.envs.names import NAMED_TASKS, dimension_names
from pipeline.envs.registry import get_task


@pytest.mark.parametrize("task", NAMED_TASKS)
def test_names_cover_every_dimension_once(task):
    obs, act = dimension_names(task)
    t = get_task(task)
    assert (len(obs), len(act)) == (t.obs_dim, t.action_dim)
    assert len(set(obs)) == len(obs) and len(set(act)) == len(act)


@pytest.mark.parametrize("task, checks", [
    ("adroit-door", {"palm_x": ("site", "S_grasp", 0), "handle_z": ("site", "S_handle", 2), "WRJ1": ("qpos", "WRJ1")}),
    ("adroit-relocate", {"ARTx": ("qpos", "ARTx"), "FFJ0": ("qpos", "FFJ0")}),
    ("adroit-hammer", {"palm_y": ("site", "S_grasp", 1), "target_z": ("site", "S_target", 2)}),
    ("adroit-pen", {"pen_x": ("body", "Object", 0), "THJ0": ("qpos", "THJ0")}),
])
def test_names_point_at_the_values_the_env_returns(task, checks):
    import mujoco
    obs_names, _ = dimension_names(task)
    env = get_task(task).make(seed=3)
    obs, _ = env.reset(seed=3)
    for _ in range(5):                                   # move away from the reset pose
        obs, *_ = env.step(env.action_space.sample())
    model, data = env.unwrapped.model, env.unwrapped.data
    for name, (kind, what, *axis) in checks.items():
        if kind == "qpos":
            value = data.qpos[model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, what)]]
        elif kind == "site":
            value = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, what)][axis[0]]
        else:
            value = data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, what)][axis[0]]
        np.testing.assert_allclose(obs[obs_names.index(name)], value, atol=1e-12, err_msg=f"{task}: {name}")
    env.close()


def test_ingest_records_the_names(shared_data, workdirs):
    from cli.app import load_commands
    res = CliRunner().invoke(load_commands(), ["ingest", f"dapg:{shared_data / 'adroit' / 'door-v0_demos.pickle'}",
                                               "--name", "door-human"])
    assert res.exit_code == 0, res.output
    meta = json.loads((workdirs[0] / "door-human" / "meta.json").read_text())
    obs, act = dimension_names("adroit-door")
    assert meta["obs_names"] == list(obs) and meta["action_names"] == list(act)
    assert act[0] == "A_ARTz" and obs[-1] == "door_open"
