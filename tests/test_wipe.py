"""The wiping task (pipeline/envs/wipe.py), its scripted expert, and policies that see
(pipeline/envs/image_obs.py, pipeline/data/image_windows.py, net "image")."""
from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest

from pipeline.envs import wipe as W
from pipeline.envs.image_obs import ImageObservation, ImageSpec, frames_needed, image_normalizer
from pipeline.envs.registry import get_task
from pipeline.sources.wipe_scripted import MODES, ScriptedWipeExpert, frame_of, is_reset_obs
from tests.cli import invoke


@pytest.fixture
def env():
    e = W.WipeEnv()
    yield e
    e.close()


def _renderer(env, side=48):
    import mujoco
    return mujoco.Renderer(env.model, side, side)


def _frame(env, renderer):
    renderer.update_scene(env.data, camera=W.CAMERA)
    return renderer.render()


def test_the_observation_is_the_pads_state_alone(env):
    obs, info = env.reset(seed=5)
    np.testing.assert_array_equal(obs, np.concatenate([env.data.qpos[:3], env.data.qvel[:3]]))
    assert obs.shape == (6,) and is_reset_obs(obs) and info["cleaned"] == 0.0
    # the same start with another mark gives the same observation: the mark is in no state dimension
    marks = {}
    for seed in range(40):
        o, i = env.reset(seed=seed)
        marks.setdefault(i["mark"], o)
    assert len(marks) == 9
    env.reset(seed=0)
    first = env.mark
    env.mark = (first + 4) % 9
    assert np.array_equal(env._obs(), env.reset(seed=0)[0])


def test_cleaning_is_the_cells_under_the_pad_in_contact(env):
    env.reset(seed=1)
    c = W.MARKS[env.mark]
    target = np.array([c[0] - W.CELL / 2, c[1] + W.CELL / 2])     # centred on the 2 x 2 cells at the top left
    target += [-W.CELL, 0.0]
    for _ in range(10):                                           # hover over them: nothing is cleaned
        env.step(W.action_of([*target, 0.03]))
    assert env._info()["cleaned_cells"] == 0
    for _ in range(15):                                           # press down onto them
        _, _, _, _, info = env.step(W.action_of([*target, -0.01]))
    centres = W.MARKS[env.mark] + W.cell_offsets()
    under = (np.abs(centres - env.data.qpos[:2]) < W.PAD_HALF).all(axis=1)
    assert info["cleaned_cells"] == int(under.sum()) == 4
    assert sorted(info["episode_task_completions"]) == sorted(f"cell{i}" for i in np.flatnonzero(under))
    assert info["cleaned"] == 4 / 16 and not info["success"]
    assert np.all(env.model.geom_rgba[env._cells[under], 3] == 0) and np.all(env.model.geom_rgba[env._cells[~under], 3] == 1)
    env.reset(seed=1)                                             # a reset puts the whole mark back
    assert np.all(env.model.geom_rgba[env._cells, 3] == 1)


def test_the_mark_is_found_in_the_image_at_every_position(env):
    r = _renderer(env)
    try:
        for mark in range(9):
            env.reset(seed=0)
            env.mark = mark
            env.data.mocap_pos[0] = (*W.MARKS[mark], 0.0)
            import mujoco
            mujoco.mj_forward(env.model, env.data)
            assert W.find_mark(_frame(env, r)) == mark
    finally:
        r.close()


def _expert_episode(env, expert, seed, renderer):
    """One episode of the expert, shown the frame on its first step only (all it reads)."""
    spec = ImageSpec(W.CAMERA, 48, 48)
    obs, _ = env.reset(seed=seed)
    ep = expert.new_episode(np.random.default_rng(seed))
    blank = np.zeros((48, 48, 3), np.uint8)
    for t in range(W.MAX_STEPS):
        frame = _frame(env, renderer) if t == 0 else blank
        obs, _, _, _, info = env.step(expert.step(ep, spec.pack(obs, frame)))
    return info, ep


def test_the_expert_wipes_each_mark_both_ways(env):
    """Measured: 50 of 50 episodes fully cleaned (mean 1.00); here 8 episodes, both modes."""
    expert, r = ScriptedWipeExpert(0), _renderer(env)
    try:
        results = [_expert_episode(env, expert, seed, r) for seed in range(8)]
    finally:
        r.close()
    assert all(info["cleaned"] >= W.SUCCESS_FRACTION for info, _ in results), [i["cleaned"] for i, _ in results]
    assert {ep.mode for _, ep in results} == set(MODES)
    assert all(ep.mark == info["mark"] for info, ep in results)


def test_pack_unpack_and_the_normaliser():
    spec = ImageSpec("top", 5, 7)
    rng = np.random.default_rng(0)
    state, frame = rng.normal(size=(4, 3)), rng.integers(0, 256, (4, 5, 7, 3)).astype(np.uint8)
    obs = spec.pack(state, frame)
    assert obs.shape == (4, 3 + 105)
    s2, f2 = spec.unpack(obs, 3)
    assert np.array_equal(s2, state) and np.array_equal(f2, frame)
    assert obs[0, 3] == frame[0, 0, 0, 0] and obs[0, 3 + 35] == frame[0, 0, 0, 1]   # CHW
    from pipeline.data.normalize import MinMax, Normalizer
    norm = image_normalizer(Normalizer(MinMax(-np.ones(3), np.ones(3)), MinMax(-np.ones(2), np.ones(2))), spec)
    n = norm.obs.normalize(obs)
    np.testing.assert_allclose(n[:, 3:], obs[:, 3:] / 127.5 - 1)
    np.testing.assert_allclose(n[:, :3], state)
    assert ImageSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec


@pytest.mark.parametrize("to, ha", [(2, 8), (1, 8), (2, 1), (3, 2), (4, 4)])
def test_frames_needed_are_the_observations_a_chunk_is_planned_from(to, ha):
    """Plans every ha steps from the last `to` observations (the reset's repeated at the start)."""
    seen = set()
    for plan in range(0, 300, ha):
        seen |= {max(i, 0) for i in range(plan - to + 1, plan + 1)}
    needed = frames_needed(to, ha)
    assert {i for i in range(200) if needed(i)} == {i for i in seen if i < 200}


def test_image_observation_renders_only_what_is_seen():
    task = get_task("wipe")
    spec = ImageSpec(W.CAMERA, 48, 48)
    env = ImageObservation(task.make(0), spec, frames_needed(2, 8))
    try:
        obs, _ = env.reset(seed=3)
        state, frame = spec.unpack(obs, task.obs_dim)
        assert state.shape == (6,) and frame.std() > 10           # a real picture: table, mark, pad
        assert W.find_mark(frame) == env.unwrapped.mark
        for _ in range(16):
            env.step(np.zeros(3, np.float32))
        assert env.rendered == 1 + 4                            # obs 0 and 7, 8, 15, 16
    finally:
        env.close()


def test_evaluate_the_scripted_expert(workdirs):
    """`bridger evaluate scripted --task wipe`: the expert reads the frame the evaluation packs."""
    res = invoke("evaluate", "scripted", "--task", "wipe", "--episodes", "3", "--seeds", "0")
    assert res.exit_code == 0, res.output
    df = pl.read_parquet(workdirs[1] / "eval-scripted" / "episodes.parquet")
    assert df["subtasks"].min() >= 15 and df["success"].all()
    summary = json.loads((workdirs[1] / "eval-scripted" / "summary.json").read_text())
    assert summary["window"] == {"obs_horizon": 1, "pred_horizon": 1, "action_horizon": 1}
    assert summary["by_steps"]["0"]["cleaned_mean"] >= 0.9


def test_a_policy_that_sees_end_to_end(workdirs):
    """ingest with the camera -> train --image -> evaluate (frames rendered live) -> errors."""
    ds, runs = workdirs
    res = invoke("ingest", "rollout:wipe", "--name", "wipe", "--policy", "scripted", "--episodes", "2",
                 "--camera", "top", "--camera-size", "48x48")
    assert res.exit_code == 0, res.output
    meta = json.loads((ds / "wipe" / "meta.json").read_text())
    assert meta["obs_dim"] == 6 and meta["cameras"]["top"]["height"] == 48
    steps = pl.read_parquet(ds / "wipe" / "steps.parquet")
    assert steps.height == 200
    res = invoke("train", "wipe", "--method", "ddim", "--image", "top", "--hidden", "32", "--depth", "1",
                 "--steps", "4", "--batch-size", "8", "--lr", "1e-3", "--warmup-steps", "1", "--out", "seeing")
    assert res.exit_code == 0, res.output
    conf = json.loads((runs / "seeing" / "config.json").read_text())
    assert conf["image"] == {"camera": "top", "height": 48, "width": 48} and conf["cond"] == "image_window_flat"
    assert conf["net"]["kind"] == "image" and conf["net"]["cond_dim"] == 2 * (6 + 3 * 48 * 48)
    norm = json.loads((runs / "seeing" / "normalizer.json").read_text())
    assert len(norm["obs"]["low"]) == 6 + 3 * 48 * 48 and norm["obs"]["high"][-1] == 255.0
    manifest = json.loads((runs / "seeing" / "manifest.json").read_text())
    assert "frames" in manifest["inputs"]
    res = invoke("evaluate", "seeing", "--steps", "2", "--episodes", "1", "--seeds", "0")
    assert res.exit_code == 0, res.output
    assert pl.read_parquet(runs / "seeing" / "eval" / "episodes.parquet").height == 1
    # bad input: a camera the dataset has not; the image net without a camera; a source that cannot see yet
    for args, says in ((("--image", "side"), "no frames of camera 'side'"),
                       (("--net", "image"), "needs --image CAMERA"),
                       (("--image", "top", "--method", "bridger", "--source", "cvae:nosuch"), "cvae:nosuch")):
        res = invoke("train", "wipe", *args, "--steps", "2", "--batch-size", "8", "--out", "bad")
        assert res.exit_code == 2 and says in res.output, res.output
        assert not (runs / "bad").exists()


def test_frame_of_refuses_an_observation_without_a_frame():
    with pytest.raises(ValueError, match="top camera's square frame"):
        frame_of(np.zeros(6 + 10))


def test_tiny_wipe_demo_sees_and_reports_the_cleaned_fraction(workdirs):
    """`bridger demo --setting wipe --budget tiny`: the scripted wiping episodes with the top
    camera's frames, every model (and the CVAE) seeing them, the cells the cleaned fraction
    computed from the episodes, the paper's Table IV beside, the roughness table, a recording."""
    import re
    ds, runs = workdirs
    out = runs / "wipe"
    res = invoke("demo", "--setting", "wipe", "--budget", "tiny", "--out", out)
    assert res.exit_code == 0, res.output
    table = (out / "report" / "table.md").read_text()
    assert "## wipe (cleaned fraction)" in table and "(paper 0.46 ± 0.42)" in table
    report = (out / "report.md").read_text()
    assert "## Trajectory roughness" in report and "(paper, K = 5: 0.34 ± 0.02)" in report
    meta = json.loads((ds / "demo-wipe-tiny" / "meta.json").read_text())
    assert meta["cameras"]["top"]["height"] == 48 and meta["task"] == "wipe"
    for name in ("bridger-power-cvae", "bridger-power-heuristic", "bridger-power-gaussian", "residual-cvae", "ddim"):
        conf = json.loads((runs / f"demo-wipe-tiny-{name}" / "config.json").read_text())
        assert conf["image"]["camera"] == "top" and conf["net"]["kind"] == "image", name
    cvae = json.loads((runs / "demo-wipe-tiny-cvae" / "config.json").read_text())
    assert cvae["image"]["camera"] == "top"
    ddim = pl.read_parquet(runs / "demo-wipe-tiny-ddim" / "eval" / "episodes.parquet")
    row = next(line for line in table.splitlines() if line.startswith("| k=5 |"))
    header = next(line for line in table.splitlines() if line.startswith("| K |")).split("|")[2:-1]
    value = row.split("|")[2:-1][[h.strip() for h in header].index("DDIM")]
    mean = float(re.match(r"\s*([\d.]+)", value).group(1))
    assert mean == pytest.approx(ddim.filter(pl.col("steps") == 5)["subtasks"].mean() / 16, abs=0.005)
    assert (runs / "demo-wipe-tiny-bridger-power-cvae-rerun" / "rollouts.rrd").stat().st_size > 0


def test_the_heuristic_follows_the_centre_reference_and_ignores_the_image():
    import torch
    from pipeline.data.normalize import MinMax, Normalizer
    from pipeline.sources.base import SourceContext
    from pipeline.sources.wipe_heuristic import TRAVEL, WIPE, WipeHeuristicSource, _path
    from pipeline.sources.registry import make_source

    state = Normalizer(MinMax(np.full(6, -1.0), np.ones(6)), MinMax(-np.ones(3), np.ones(3)))
    ctx = SourceContext("wipe", 6, 3, 2, 16, state)
    src = make_source("heuristic:0", ctx)
    assert isinstance(src, WipeHeuristicSource) and src.ref == "heuristic:0"
    pts, s = _path()
    plan = W.target_of(src.plan(pts[1][None]))[0]              # on the path at the pressing point
    steps = np.linalg.norm(np.diff(np.vstack([pts[1], plan]), axis=0), axis=1)
    np.testing.assert_allclose(steps[:8], WIPE, atol=1e-9)      # along the path at the wiping speed
    far = np.array([0.25, -0.25, 0.10])                          # far away: straight at the path's start
    plan = W.target_of(src.plan(far[None]))[0]
    np.testing.assert_allclose(np.linalg.norm(plan[0] - far), TRAVEL, atol=1e-9)
    np.testing.assert_allclose(np.cross(plan[3] - far, pts[0] - far), 0, atol=1e-9)
    # the same chunk from an observation that sees, whatever the frame
    spec = ImageSpec("top", 8, 8)
    packed = SourceContext("wipe", 6, 3, 2, 16, image_normalizer(state, spec))
    src2 = make_source("heuristic:0", packed)
    obs = torch.tensor(np.array([[[*far, 0, 0, 0]] * 2]))
    frames = [np.zeros((8, 8, 3), np.uint8), np.full((8, 8, 3), 200, np.uint8)]
    outs = [src2.sample(packed.normalizer.obs.normalize(torch.tensor(spec.pack(obs.numpy(), np.stack([f, f])[None]))))
            for f in frames]
    assert torch.equal(outs[0], outs[1]) and torch.equal(outs[0], src.sample(obs))


def test_a_policy_that_sees_on_the_door_camera_dataset(workdirs):
    """--image works on any dataset with frames: the door's vil_camera, rendered live in evaluation."""
    ds, runs = workdirs
    res = invoke("ingest", "rollout:adroit-door", "--name", "door-cam", "--policy", "scripted", "--episodes", "1",
                 "--camera", "vil_camera", "--camera-size", "32x32")
    assert res.exit_code == 0, res.output
    res = invoke("train", "door-cam", "--method", "ddim", "--image", "vil_camera", "--hidden", "32", "--depth", "1",
                 "--steps", "2", "--batch-size", "8", "--lr", "1e-3", "--warmup-steps", "1", "--out", "door-seeing")
    assert res.exit_code == 0, res.output
    conf = json.loads((runs / "door-seeing" / "config.json").read_text())
    assert conf["image"] == {"camera": "vil_camera", "height": 32, "width": 32}
    assert conf["net"]["cond_dim"] == 2 * (39 + 3 * 32 * 32)
    res = invoke("evaluate", "door-seeing", "--steps", "1", "--episodes", "1", "--seeds", "0")
    assert res.exit_code == 0, res.output
    assert pl.read_parquet(runs / "door-seeing" / "eval" / "episodes.parquet")["length"].to_list() == [200]
