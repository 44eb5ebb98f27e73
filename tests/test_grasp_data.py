"""Grasp data: convex decomposition, procedural objects, the antipodal sampler, grasp datasets
(API, CLI, bad input) and their MCAP's Foxglove channels in Rerun."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.data.dataset import verify_dataset
from pipeline.data.steps import DataError
from pipeline.grasp import procedural as P
from pipeline.grasp.antipodal import antipodal_candidates, antipodal_pairs, sample_grasps
from pipeline.grasp.decompose import CoacdParams, convex_decomposition
from pipeline.grasp.heuristic import GRIPPER_DEPTH
from pipeline.grasp.trial import GraspTester
from tests.cli import invoke

RERUN = Path(sys.executable).parent / "rerun"
FAST_COACD = CoacdParams(resolution=400, preprocess_resolution=20, mcts_iterations=10, mcts_nodes=8,
                         max_ch_vertex=32)


# -- convex decomposition ------------------------------------------------------------------

def test_decomposition_of_a_mug_gives_convex_pieces_and_the_tester_uses_them(tmp_path):
    mug = P.make_object("mug", seed=0, size_class="large")
    mesh = P.object_mesh(mug.parts, segments=12)
    pieces = convex_decomposition(mesh, threshold=0.05, params=FAST_COACD, cache_dir=tmp_path)
    assert len(pieces) >= 3  # body + handle bars at least
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = convex_decomposition(mesh, threshold=0.05, params=FAST_COACD, cache_dir=tmp_path)
    assert len(again) == len(pieces) and all(np.array_equal(a.vertices, b.vertices) for a, b in zip(pieces, again))
    # together the pieces cover the mug: every surface sample is near some piece's hull
    from scipy.spatial import Delaunay

    pts, _ = P.sample_surface(mug.parts, 500, seed=1)
    inside = np.zeros(len(pts), bool)
    for p in pieces:
        c = p.vertices.mean(0)
        inside |= Delaunay(c + 1.01 * (p.vertices - c)).find_simplex(pts) >= 0
    assert inside.mean() > 0.9
    tester = GraspTester.mesh(mesh, mug.mass, pieces=pieces)
    assert len(tester._object_geoms) == len(pieces)
    hull = GraspTester.mesh(mesh, mug.mass, decompose=False)
    assert len(hull._object_geoms) == 1
    # grasps of the handle's outer bar, which the hull makes solid: pass with the pieces
    prim = GraspTester.primitives(mug.parts, mug.mass)
    s = sample_grasps(mug.parts, prim, want=20, seed=0)
    good = s.good[:20]
    r = tester.test(good)
    assert r.success.mean() > 0.6
    assert hull.test(good).collided.sum() >= r.collided.sum()


# -- procedural objects --------------------------------------------------------------------

@pytest.mark.parametrize("category", P.CATEGORIES)
def test_procedural_meshes_closed_and_samples_on_the_surface(category):
    obj = P.make_object(category, seed=3)
    P.validate_parts(obj.parts)
    for part in obj.parts:
        v, f = P.part_mesh(part, segments=16)
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        directed = {tuple(e) for e in edges.tolist()}
        assert len(directed) == len(edges)  # each directed edge once
        assert all((b, a) in directed for a, b in directed)  # ... and its reverse once: closed
        t = v[f]
        signed_vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6
        assert signed_vol == pytest.approx(P.part_volume(part), rel=0.1)  # outward, right size
    pts, nrm = P.sample_surface(obj.parts, 3000, seed=0)
    assert np.abs(P.object_sdf(obj.parts, pts)).max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-9)
    # normals point out: a step along them leaves the solid, a step against enters it
    assert (P.object_sdf(obj.parts, pts + 1e-4 * nrm) > 0).mean() > 0.99
    assert (P.object_sdf(obj.parts, pts - 1e-4 * nrm) < 0).mean() > 0.99
    a, b = P.sample_surface(obj.parts, 50, seed=5), P.sample_surface(obj.parts, 50, seed=5)
    assert np.array_equal(a[0], b[0])
    assert 0.02 <= obj.mass <= 0.4


def test_size_classes_and_seeds():
    small = P.make_object("cylinder", seed=1, size_class="small")
    large = P.make_object("cylinder", seed=1, size_class="large")
    assert large.parts[0]["size"][1] > small.parts[0]["size"][1]
    assert P.make_object("hammer", seed=4).parts == P.make_object("hammer", seed=4).parts
    with pytest.raises(P.ProceduralError, match="unknown category"):
        P.make_object("teapot")


def test_ray_exit_through_union():
    box = [P.part("box", [0.02, 0.03, 0.05])]
    t, ex, n = P.ray_exit(box, np.array([[-0.02, 0, 0], [0, 0.03, 0.01]]), np.array([[1.0, 0, 0], [0, -1.0, 0]]))
    np.testing.assert_allclose(t, [0.04, 0.06])
    np.testing.assert_allclose(n, [[1, 0, 0], [0, -1, 0]], atol=1e-12)
    two = [P.part("box", [0.01, 0.01, 0.01]), P.part("box", [0.01, 0.01, 0.01], [0.015, 0, 0])]
    t, _, _ = P.ray_exit(two, np.array([[-0.01, 0, 0]]), np.array([[1.0, 0, 0]]))
    assert t[0] == pytest.approx(0.035)  # through both overlapping boxes


# -- antipodal sampler ---------------------------------------------------------------------

def test_antipodal_pairs_on_a_box_are_on_opposite_faces():
    h = np.array([0.02, 0.03, 0.05])
    parts = [P.part("box", h)]
    p1, p2, d = antipodal_pairs(parts, 2000, seed=0)
    assert len(p1) > 500
    w = np.linalg.norm(p2 - p1, axis=1)
    # widths are the x (0.04) and y (0.06) extents; z (0.10) does not fit the gripper
    assert np.all(np.isclose(w, 0.04) | np.isclose(w, 0.06))
    ax = np.argmax(np.abs(d), axis=1)
    np.testing.assert_allclose(np.abs(p1[np.arange(len(p1)), ax]), h[ax])
    np.testing.assert_allclose(p2[np.arange(len(p1)), ax], -p1[np.arange(len(p1)), ax])


def test_antipodal_on_a_sphere_width_is_the_diameter_and_frames_are_acronyms():
    parts = [P.part("sphere", [0.03])]
    c = antipodal_candidates(parts, 300, seed=1)
    np.testing.assert_allclose(c.width, 0.06, atol=1e-9)
    R = c.poses[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (300, 1, 1)), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    d = (c.p2 - c.p1) / c.width[:, None]
    np.testing.assert_allclose(R[:, :, 0], d, atol=1e-9)  # fingers close along x
    tip = c.poses[:, :3, 3] + R[:, :, 2] * GRIPPER_DEPTH  # fingertip midpoint
    offset = tip - 0.5 * (c.p1 + c.p2)
    along = (offset * R[:, :, 2]).sum(1)
    assert along.min() >= -1e-9 and along.max() <= 0.02 + 1e-9  # on the approach axis, depth jitter
    np.testing.assert_allclose(offset - along[:, None] * R[:, :, 2], 0.0, atol=1e-9)


@pytest.mark.parametrize("category", ["box", "sphere", "cylinder"])
def test_antipodal_grasps_mostly_pass_the_trial(category):
    obj = P.make_object(category, seed=0, size_class="medium")
    tester = GraspTester.primitives(obj.parts, obj.mass)
    s = sample_grasps(obj.parts, tester, want=15, seed=0, batch=32)
    sim = ~s.collided
    assert s.success.sum() >= 15
    assert s.success[sim].mean() > 0.8  # of the candidates that do not start in collision


# -- datasets ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from pipeline.grasp.dataset import make_procedural_dataset

    out = tmp_path_factory.mktemp("grasp") / "tiny"
    made = make_procedural_dataset(out, num_objects=10, grasps_per_object=6, num_points=64, seed=0)
    assert made == out
    return out


def test_procedural_dataset_round_trip(tiny):
    from pipeline.grasp.dataset import load_grasp_dataset, tester_for

    assert verify_dataset(tiny) == []
    meta = json.loads((tiny / "meta.json").read_text())
    assert meta["task"] == "grasp" and meta["obs_dim"] == 192 and meta["action_dim"] == 6
    g = meta["grasp"]
    assert g["num_points"] == 64 and g["frame"] == "centred" and len(g["objects"]) == 10
    objs = load_grasp_dataset(tiny)
    assert [o.name for o in objs] == [r["name"] for r in g["objects"]]
    splits = {o.category: o.split for o in objs}
    assert splits["hammer"] == splits["dumbbell"] == "unseen"
    assert {o.split for o in objs} <= {"train", "test", "unseen"} and "train" in {o.split for o in objs}
    for o, rec in zip(objs, g["objects"]):
        assert o.points.shape == (64, 3) and o.points.dtype == np.float32
        assert np.abs(o.points.astype(np.float64).mean(0)).max() < 1e-6  # centred frame
        assert 1 <= len(o.grasps) <= 6 and o.grasps.shape[1:] == (4, 4)
        assert rec["grasps_good"] >= len(o.grasps) and rec["grasps_tested"] >= rec["grasps_good"]
        assert o.spec["kind"] == "procedural" and (tiny / rec["spec"]).is_file()
        # the cloud lies on the (centred) object's surface
        assert np.abs(P.object_sdf(o.spec["parts"], o.points)).max() < 1e-6
        assert tester_for(tiny, o).test(o.grasps).success.all()
    # one episode per object, the same cloud on every step
    from pipeline.data.dataset import load_steps

    steps = load_steps(tiny)
    for (a, b), o in zip(steps.episode_bounds(), objs):
        assert np.array_equal(steps.observation[a:b], np.tile(o.points.reshape(1, -1), (b - a, 1)))
    assert steps.success.all()


def test_not_a_grasp_dataset_is_a_clear_error(tiny, tmp_path):
    import shutil

    from pipeline.grasp.dataset import load_grasp_dataset

    with pytest.raises(DataError, match=r"meta\.json"):
        load_grasp_dataset(tmp_path)
    other = tmp_path / "other"
    shutil.copytree(tiny, other)
    meta = json.loads((other / "meta.json").read_text())
    meta["task"] = "adroit-door"
    (other / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DataError, match=r"meta\.json.*not a grasp dataset"):
        load_grasp_dataset(other)
    meta["task"] = "grasp"
    (other / "meta.json").write_text(json.dumps(meta))
    spec = other / meta["grasp"]["objects"][0]["spec"]
    spec.unlink()
    with pytest.raises(DataError, match=spec.name):
        load_grasp_dataset(other)


def test_mcap_shows_points_and_grasp_poses_in_rerun(tiny, tmp_path):
    from rerun.chunk import RrdReader

    rrd = tmp_path / "g.rrd"
    proc = subprocess.run([str(RERUN), "mcap", "convert", str(tiny / "episodes.mcap"), "-o", str(rrd)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    check = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr   # every column deserialises
    cols: dict[str, dict] = {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" not in name:  # components only (timelines hold ns timestamps)
                continue
            cols.setdefault(chunk.entity_path, {}).setdefault(name, []).extend(batch.column(name).to_pylist())
    meta = json.loads((tiny / "meta.json").read_text())
    n_obj, n_steps = len(meta["grasp"]["objects"]), meta["num_steps"]
    clouds = cols["/grasp/cloud"]["Points3D:positions"]
    assert len(clouds) == n_obj and all(len(c) == 64 for c in clouds)
    from pipeline.grasp.dataset import load_grasp_dataset

    objs = load_grasp_dataset(tiny)
    np.testing.assert_allclose(np.array(clouds[0]), objs[0].points, atol=1e-6)
    poses = cols["/grasp/poses"]["InstancePoses3D:translations"]
    assert [len(p) for p in poses] == [len(o.grasps) for o in objs]
    np.testing.assert_allclose(np.array(poses[0]), objs[0].grasps[:, :3, 3], atol=1e-6)
    assert len(cols["/grasp/gripper"]["Transform3D:translation"]) == n_steps
    assert {"/observation", "/action", "/step", "/episode"} <= set(cols)  # standard channels kept
    assert cols["/grasp/cloud"]["InstancePoses3D:translations"][0] == [[0.0, 0.0, 0.0]]  # the cloud's pose


def test_cli_procedural_end_to_end_and_bad_input(workdirs):
    ds, _ = workdirs
    res = invoke("grasp-data", "procedural", "--out", "g", "--objects", "3", "--grasps", "4", "--points", "32")
    assert res.exit_code == 0, res.output + repr(res.exception)
    folder = ds / "g"
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["stage"] == "grasp-data" and manifest["figures"]["num_objects"] == 3
    assert verify_dataset(folder) == []
    again = invoke("grasp-data", "procedural", "--out", "g", "--objects", "3")
    assert again.exit_code == 2 and "already exists" in again.output
    bad = invoke("grasp-data", "procedural", "--out", "h", "--unseen", "teapot")
    assert bad.exit_code == 2 and "teapot" in bad.output
    junk = ds.parent / "junk.h5"
    junk.write_bytes(b"not hdf5")
    res = invoke("grasp-data", "acronym", str(junk), "--meshes", str(ds.parent), "--out", "a")
    assert res.exit_code == 2 and "junk.h5" in res.output
    res = invoke("grasp-data", "acronym", str(ds.parent / "absent.h5"), "--meshes", str(ds.parent), "--out", "a")
    assert res.exit_code == 2 and "absent.h5" in res.output
    assert sorted(p.name for p in ds.iterdir()) == ["g"]  # nothing half-written


@pytest.mark.slow
def test_acronym_dataset_from_the_real_table(shared_data, workdirs, monkeypatch, tmp_path):
    """The real table (CoACD ~20-60 s on first use, cached under BRIDGER_CACHE)."""
    from pipeline.grasp.dataset import load_grasp_dataset, tester_for

    monkeypatch.setenv("BRIDGER_CACHE", str(tmp_path / "cache"))
    ds, _ = workdirs
    root = shared_data / "acronym"
    table = next((root / "grasps").glob("Table_*.h5"))
    res = invoke("grasp-data", "acronym", str(table), "--meshes", str(root), "--out", "acr",
                 "--grasps", "20", "--points", "128")
    assert res.exit_code == 0, res.output + repr(res.exception)
    folder = ds / "acr"
    assert verify_dataset(folder) == []
    (obj,) = load_grasp_dataset(folder)
    assert obj.category == "Table" and obj.spec["kind"] == "mesh" and obj.grasps.shape == (20, 4, 4)
    assert (folder / obj.spec["obj"]).is_file() and (folder / obj.spec["pieces"]).is_file()
    assert obj.info["grasps_good"] == 1559 and obj.info["grasps_tested"] == 2000
    assert np.abs(obj.points.mean(0)).max() < 1e-6
    tester = tester_for(folder, obj)  # reads the pieces stored beside the mesh, no CoACD run
    assert len(tester._object_geoms) > 1
