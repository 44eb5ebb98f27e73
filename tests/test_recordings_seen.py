"""What a user sees in the rollout recordings: every panel has data on every timeline it is
shown on (resolved by rerun's own query rules, tests/viewcheck.py), the MuJoCo scene is there
as geometry that moves, and the series carry the task's dimension names."""
from __future__ import annotations

import numpy as np
import pytest

from tests.cli import invoke
from tests.factories import tiny_run
from tests.viewcheck import blueprint_views, matched, recording, timelines_of

pytest.importorskip("rerun")

BASE = "/eval/K2/seed0/ep0"


@pytest.fixture(scope="module")
def rollout_rrd(tmp_path_factory):
    root = tmp_path_factory.mktemp("seen")
    ds, runs = root / "datasets", root / "runs"
    ds.mkdir(), runs.mkdir()
    with pytest.MonkeyPatch.context() as mp:        # as the workdirs fixture, for the module
        mp.setenv("BRIDGER_DATASETS", str(ds))
        mp.setenv("BRIDGER_RUNS", str(runs))
        tiny_run(runs / "tiny")
        res = invoke("evaluate", "tiny", "--steps", "2", "--episodes", 1, "--seeds", "0", "--envs", 1,
                     "--rerun", "--rerun-episodes", 1, "--camera-every", 50, "--camera-size", "32x32")
        assert res.exit_code == 0, res.output
    return runs / "tiny" / "eval" / "rollouts.rrd"


_CHUNKS: dict = {}


def _rows(reader, rec, entity, column, timeline="env_step"):
    """[(time, value)] of `column` logged to `entity` on `timeline` (the file read once)."""
    if id(rec) not in _CHUNKS:
        by_entity: dict = {}
        for chunk in reader.stream(store=rec).to_chunks():
            by_entity.setdefault(chunk.entity_path, []).append((set(chunk.timeline_names), chunk.to_record_batch()))
        _CHUNKS.clear()
        _CHUNKS[id(rec)] = by_entity
    out = []
    for timelines, b in _CHUNKS[id(rec)].get(entity, []):
        if timeline in timelines and column in b.schema.names:
            out += [(t, v) for t, v in zip(b.column(timeline).to_pylist(), b.column(column).to_pylist())
                    if v is not None]
    return sorted(out, key=lambda r: r[0])


@pytest.mark.slow
def test_every_rollout_panel_has_data_on_env_step_and_refinement_step(rollout_rrd):
    reader, rec, bp = recording(rollout_rrd)
    views = {v["name"]: v for v in blueprint_views(reader, bp).values()}
    assert {"scene", "camera", "result", "chunk over diffusion steps", "chunk (horizon × action)",
            "executed slice", "executed actions", "observation", "reward & success"} <= set(views)
    for name, view in views.items():
        missing = {"env_step", "refinement_step"} - timelines_of(reader, rec, view)
        assert not missing, f"the {name!r} panel is blank on {sorted(missing)}"
    for name in ("executed actions", "observation", "reward & success"):
        assert {"env_step", "refinement_step"} <= timelines_of(reader, rec, views[name], "Scalars:scalars"), name


@pytest.mark.slow
def test_the_scene_is_the_mujoco_model_moving(rollout_rrd):
    from pipeline.envs.registry import get_task
    from pipeline.viz_scene import MujocoScene

    reader, rec, _ = recording(rollout_rrd)
    env = get_task("adroit-door").make(seed=0)
    scene = MujocoScene(env.unwrapped.model)
    env.close()
    found = matched(reader, rec, [f"{BASE}/scene/bodies/**"])
    shapes = {p for p, cols in found.items() if any(c.split(":")[0] in ("Mesh3D", "Capsules3D", "Boxes3D",
                                                                       "Cylinders3D", "Ellipsoids3D") for c in cols)}
    assert len(shapes) == len(scene.geoms) > 20           # every visible geom: the hand's meshes, the door
    assert any(p.split("/")[-2] == "frame" for p in shapes)    # the door's frame body
    # the forearm moves: its pose at the reset (env_step 0) differs from later ones, and the
    # reset pose is not overwritten by the first step's (which is at env_step 1)
    forearm = next(b for b in scene.body_paths.values() if b.lower() == "forearm")
    poses = _rows(reader, rec, f"{BASE}/scene/bodies/{forearm}", "Transform3D:translation")
    steps = [t for t, _ in poses]
    assert steps[0] == 0 and len(set(steps)) == len(steps) > 10
    assert len({tuple(np.round(v[0], 6)) for _, v in poses}) > 10
    # a body that never moves is logged once
    fixed = [b for b in scene.body_paths.values() if len(_rows(reader, rec, f"{BASE}/scene/bodies/{b}",
                                                              "Transform3D:translation")) == 1]
    assert fixed, "no body was logged once"
    palm = _rows(reader, rec, f"{BASE}/scene/palm", "Points3D:positions")
    assert [t for t, _ in palm] == list(range(201))       # reset, then after each of 200 steps


@pytest.mark.slow
def test_series_carry_the_tasks_dimension_names(rollout_rrd):
    from pipeline.envs.names import dimension_names

    reader, rec, _ = recording(rollout_rrd)
    obs_names, act_names = dimension_names("adroit-door")
    got = {}
    for chunk in reader.stream(store=rec).filter(content=[f"{BASE}/action", f"{BASE}/observation"]).to_chunks():
        b = chunk.to_record_batch()
        if "SeriesLines:names" in b.schema.names:
            got[chunk.entity_path] = b.column("SeriesLines:names").to_pylist()[-1]
    assert got[f"{BASE}/action"] == list(act_names) and got[f"{BASE}/action"][0] == "A_ARTz"
    assert got[f"{BASE}/observation"] == list(obs_names) and "latch" in got[f"{BASE}/observation"]
    obs = _rows(reader, rec, f"{BASE}/observation", "Scalars:scalars")
    assert [t for t, _ in obs] == list(range(201)) and len(obs[0][1]) == 39


# --- in a real viewer -----------------------------------------------------------------------

@pytest.mark.slow
def test_a_headless_viewer_shows_data_in_every_panel(rollout_rrd, tmp_path):
    """The rollout recording and the dataset view opened in Rerun's own viewer (headless, on
    a software Vulkan driver): every panel that is not text has data drawn in it, on env_step
    and on refinement_step (tests/viewer.py measures the coloured fraction of each panel's
    screenshot; an empty panel is all grey). `.ci/run` installs the driver."""
    from tests.factories import write_tiny_dataset
    from tests.viewer import INK_MIN, look, why_no_viewer

    reason = why_no_viewer()
    if reason:
        pytest.skip(reason)
    seen = look(rollout_rrd, tmp_path / "rollout", {"env_step": 120, "refinement_step": 40})
    assert {name for _, name in seen} >= {"scene", "camera", "chunk over diffusion steps", "chunk (horizon × action)",
                                          "executed slice", "executed actions", "observation", "reward & success"}
    empty = sorted(key for key, value in seen.items() if value < INK_MIN)
    assert not empty, f"panels drawn empty: {empty} (screenshots in {tmp_path / 'rollout'})"

    from pipeline.data.dataset_view import write_dataset_view
    rrd = write_dataset_view(write_tiny_dataset(tmp_path, episodes=2), tmp_path / "view.rrd")
    seen = look(rrd, tmp_path / "dataset")
    assert {name for _, name in seen} >= {"observation", "action", "reward & success"}
    empty = sorted(key for key, value in seen.items() if value < INK_MIN)
    assert not empty, f"panels drawn empty: {empty} (screenshots in {tmp_path / 'dataset'})"


def test_vertex_normals_in_closed_form():
    """A flat square's normals are the plane's; a regular tetrahedron's (centred, faces wound
    outwards) point from the centre through each vertex."""
    from pipeline.viz_scene import vertex_normals

    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    n = vertex_normals(square, np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
    assert np.allclose(n, [[0, 0, 1]] * 4, atol=1e-7)
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float32)
    faces = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], np.uint32)
    n = vertex_normals(tet, faces)
    assert np.allclose(n, tet / np.sqrt(3), atol=1e-6)
