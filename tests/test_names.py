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


@pytest.mark.parametrize("task", NAMED_TASKS)
def test_robot_state_is_the_joints_the_hand_drives(task):
    """The robot/scene split of the observation (Task.robot_state_dims, LeRobot's
    observation.state / observation.environment_state): every robot dimension is a joint with
    an actuator of its own (A_<joint>), and no scene dimension is."""
    obs, act = dimension_names(task)
    t = get_task(task)
    n = t.state_split(len(obs))
    assert n is not None and t.robot_type == "adroit_shadow_hand" and t.instruction.endswith(".")
    assert all(f"A_{name}" in act for name in obs[:n]), obs[:n]
    assert not any(f"A_{name}" in act for name in obs[n:]), obs[n:]


def test_kitchen_robot_state_is_the_pandas_joints():
    """Kitchen's observation starts with the robot's own 9 joint positions and 9 velocities
    (FrankaRobot._get_obs), then the objects'."""
    t = get_task("kitchen")
    env = t.make(seed=0)
    try:
        robot = env.unwrapped.robot_env
        assert len(robot._get_obs()) == t.state_split(t.obs_dim) == 18
        assert all(name.startswith("robot:panda0_") for name in robot.model_names.joint_names[:9])
    finally:
        env.close()
    assert t.robot_type == "franka_panda" and t.instruction.endswith(".")
    assert t.state_split(t.obs_dim + 1) is None          # dims that are not the task's: no split
