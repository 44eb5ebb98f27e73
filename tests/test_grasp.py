"""Grasp generation pieces: ACRONYM reading, SE(3) maps, the heuristic source, the MuJoCo test."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.grasp.acronym import AcronymError, Mesh, load_grasps, load_obj, sample_surface
from pipeline.grasp.heuristic import GRIPPER_DEPTH, heuristic_grasps, normalise, sphere_radius
from pipeline.grasp.se3 import emd, grasp_distance, pose_from_vec, pose_to_vec, so3_exp, so3_log

MUG = "Mug_10f6e09036350e92b3f21f1137c3c347_0.0002682457830986903.h5"
TABLE = "Table_99cf659ae2fe4b87b72437fd995483b_0.009700376721042367.h5"


@pytest.fixture(scope="module")
def acronym(shared_data):
    root = shared_data / "acronym"
    out = {}
    for name, f in (("mug", MUG), ("table", TABLE)):
        g = load_grasps(root / "grasps" / f)
        out[name] = (g, g.load_mesh(root))
    return out


# -- ACRONYM reader ----------------------------------------------------------------------

def test_real_files_counts_and_label_fractions(acronym):
    mug, table = acronym["mug"][0], acronym["table"][0]
    assert len(mug) == len(table) == 2000
    assert mug.transforms.shape == (2000, 4, 4) and mug.labels.dtype == bool
    assert mug.labels.sum() == 1290 and mug.success_fraction == pytest.approx(0.645)
    assert table.labels.sum() == 1559 and table.success_fraction == pytest.approx(0.7795)
    assert mug.mesh_file == "meshes/Mug/10f6e09036350e92b3f21f1137c3c347.obj"
    assert mug.scale == pytest.approx(0.0002682458) and mug.mass == pytest.approx(0.0130879738)
    np.testing.assert_allclose(mug.transforms[:, 3], np.tile([0, 0, 0, 1.0], (2000, 1)))


def test_meshes_in_metres(acronym):
    mug_mesh = acronym["mug"][1]
    assert mug_mesh.vertices.shape == (1167, 3) and mug_mesh.faces.shape == (2334, 3)
    ext = np.ptp(mug_mesh.vertices, axis=0)
    assert 0.05 < ext.max() < 0.15  # a mug, in metres
    g = acronym["mug"][0]
    assert np.linalg.norm(g.com - mug_mesh.vertices.mean(0)) < 0.03  # com inside the mug


def test_missing_key_and_corrupt_file_errors_name_the_file(tmp_path):
    import h5py

    bad = tmp_path / "nolabels.h5"
    with h5py.File(bad, "w") as f:
        f["grasps/transforms"] = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(AcronymError, match=r"nolabels\.h5.*object_in_gripper"):
        load_grasps(bad)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(AcronymError, match=r"junk\.h5"):
        load_grasps(junk)
    with pytest.raises(AcronymError, match="not found"):
        load_grasps(tmp_path / "absent.h5")
    obj = tmp_path / "bad.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n")
    with pytest.raises(AcronymError, match=r"bad\.obj:4"):
        load_obj(obj)


def test_obj_parser_triangulates_polygons_and_slashes(tmp_path):
    obj = tmp_path / "quad.obj"
    obj.write_text("# a unit square\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 -1//1\n")
    m = load_obj(obj)
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert m.face_areas().sum() == pytest.approx(1.0)


def test_surface_sampling_seeded_and_on_mesh(acronym):
    mesh = acronym["mug"][1]
    a, fa = sample_surface(mesh, 1024, seed=3, return_faces=True)
    b = sample_surface(mesh, 1024, seed=3)
    c = sample_surface(mesh, 1024, seed=4)
    assert a.shape == (1024, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    # each point lies in the plane of its face and inside the triangle (barycentric >= 0)
    t = mesh.triangles[fa]
    e1, e2, p = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0], a - t[:, 0]
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs((p * n).sum(1)).max() < 1e-9
    M = np.stack([e1, e2], -1)  # (n,3,2)
    uv = np.linalg.lstsq(M[0], p[0], rcond=None)[0]
    assert uv.min() >= -1e-9 and uv.sum() <= 1 + 1e-9
    # area weighting: a 1x1 square and a 3x1 rectangle get samples in ratio 1:3
    two = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                         [0, 0, 5], [3, 0, 5], [3, 1, 5], [0, 1, 5]], float),
               np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]))
    z = sample_surface(two, 20000, seed=0)[:, 2]
    assert (z > 1).mean() == pytest.approx(0.75, abs=0.02)


# -- SE(3) -------------------------------------------------------------------------------

def test_so3_log_exp_round_trip_random():
    R = Rotation.random(500, random_state=0).as_matrix()
    w = so3_log(R)
    np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)
    np.testing.assert_allclose(w, Rotation.from_matrix(R).as_rotvec(), atol=1e-10)
    assert np.linalg.norm(w, axis=1).max() <= np.pi + 1e-12


@pytest.mark.parametrize("theta", [0.0, 1e-12, 1e-8, 1e-6, 1e-4, 0.5, np.pi - 1e-2, np.pi - 1e-5, np.pi - 1e-9])
def test_so3_log_exp_near_identity_and_pi(theta):
    rng = np.random.default_rng(1)
    n = rng.standard_normal((50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = theta * n
    R = so3_exp(w)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.tile(np.eye(3), (50, 1, 1)), atol=1e-12)
    w2 = so3_log(R)
    assert np.isfinite(w2).all()
    np.testing.assert_allclose(so3_exp(w2), R, atol=1e-10)
    if theta < np.pi - 1e-6:  # away from π the axis sign is determined
        np.testing.assert_allclose(w2, w, atol=1e-9)


def test_so3_log_at_exactly_pi():
    for axis in np.eye(3):
        R = so3_exp(np.pi * axis)
        w = so3_log(R)
        assert np.linalg.norm(w) == pytest.approx(np.pi)
        assert abs(abs(w @ axis) - np.pi) < 1e-9


def test_pose_vec_round_trip_and_distance():
    rng = np.random.default_rng(2)
    T = np.tile(np.eye(4), (100, 1, 1))
    T[:, :3, :3] = Rotation.random(100, random_state=3).as_matrix()
    T[:, :3, 3] = rng.normal(size=(100, 3))
    x = pose_to_vec(T)
    assert x.shape == (100, 6)
    np.testing.assert_allclose(pose_from_vec(x), T, atol=1e-12)
    np.testing.assert_allclose(grasp_distance(T, T), 0.0, atol=1e-12)
    # pure translation: distance = |dt|; pure rotation by θ: 1 - cos θ
    U = T.copy()
    U[:, :3, 3] += [0.3, 0.4, 0.0]
    np.testing.assert_allclose(grasp_distance(T, U), 0.5, atol=1e-12)
    V = T.copy()
    V[:, :3, :3] = T[:, :3, :3] @ so3_exp(np.array([0.0, 0.0, np.pi / 3]))
    np.testing.assert_allclose(grasp_distance(T, V), 0.5, atol=1e-12)
    D = grasp_distance(T[:10], U[:7], pairwise=True)
    assert D.shape == (10, 7) and D[3, 3] == pytest.approx(0.5)
    assert emd(T[:20], T[:20][::-1]) == pytest.approx(0.0, abs=1e-12)
    assert emd(T[:20], U[:20]) == pytest.approx(0.5)


# -- gripper convention and heuristic ----------------------------------------------------

@pytest.mark.parametrize("name", ["mug", "table"])
def test_acronym_gripper_convention(acronym, name):
    """Good grasps: +z points at the object, the point 0.1034 m along +z is on the surface,
    and the open fingers (inner faces at x = ±0.04) do not cut into the object."""
    g, mesh = acronym[name]
    pc = sample_surface(mesh, 20000, seed=0)
    T = g.transforms[g.labels]
    to_c = pc.mean(0) - T[:, :3, 3]
    to_c /= np.linalg.norm(to_c, axis=1, keepdims=True)
    assert (T[:, :3, 2] * to_c).sum(1).mean() > 0.85
    d_plus, _ = cKDTree(pc).query(T[:, :3, :3] @ [0, 0, GRIPPER_DEPTH] + T[:, :3, 3])
    d_minus, _ = cKDTree(pc).query(T[:, :3, :3] @ [0, 0, -GRIPPER_DEPTH] + T[:, :3, 3])
    assert np.median(d_plus) < 0.01 < np.median(d_minus)
    # surface points in the gripper frame, for 200 good grasps
    local = np.einsum("nji,nkj->nki", T[:200, :3, :3], pc[None] - T[:200, None, :3, 3])

    def in_fingers(ax_close, ax_width):
        c, w, z = np.abs(local[..., ax_close]), np.abs(local[..., ax_width]), local[..., 2]
        return ((c > 0.045) & (c < 0.06) & (w < 0.008) & (z > 0.075) & (z < 0.11)).any(1).mean()

    assert in_fingers(0, 1) < 0.05 < in_fingers(1, 0)  # fingers close along ±x, not ±y


def test_heuristic_poses_point_at_centre_at_radius(acronym):
    pc = sample_surface(acronym["mug"][1], 1024, seed=0)
    T = heuristic_grasps(pc, 500, seed=7)
    assert T.shape == (500, 4, 4)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", T[:, :3, :3], T[:, :3, :3]),
                               np.tile(np.eye(3), (500, 1, 1)), atol=1e-12)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)
    c = pc.mean(0)
    d = c - T[:, :3, 3]
    r = np.linalg.norm(d, axis=1)
    expected = np.linalg.norm(pc - c, axis=1).mean() + 0.5 / 8.0
    np.testing.assert_allclose(r, expected, rtol=1e-12)
    assert sphere_radius(pc) == pytest.approx(expected)
    np.testing.assert_allclose((T[:, :3, 2] * d / r[:, None]).sum(1), 1.0, atol=1e-12)
    # uniform on the sphere: direction mean ~0, each coordinate's second moment ~1/3
    u = -d / r[:, None]
    assert np.abs(u.mean(0)).max() < 0.1 and np.abs((u ** 2).mean(0) - 1 / 3).max() < 0.05
    # rolls vary; seeded
    assert np.array_equal(T, heuristic_grasps(pc, 500, seed=7))
    assert not np.array_equal(T, heuristic_grasps(pc, 500, seed=8))
    # in the normalised frame the radius is mean distance + 0.5
    pn, Tn, _ = normalise(pc, T)
    np.testing.assert_allclose(np.linalg.norm(Tn[:, :3, 3], axis=1),
                               np.linalg.norm(pn, axis=1).mean() + 0.5, rtol=1e-12)


# -- MuJoCo grasp test -------------------------------------------------------------------

def _top_down(pos):
    """Gripper above ``pos`` (world z up), approaching downwards, fingers closing along world x."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.asarray(pos) + [0, 0, GRIPPER_DEPTH]
    return T


def test_mujoco_box_good_grasp_passes_and_miss_fails():
    from pipeline.grasp.trial import GraspTester

    tester = GraspTester.box([0.025, 0.025, 0.025], mass=0.1)
    good = _top_down([0, 0, 0])
    miss = good.copy()
    miss[:3, 3] += [0.2, 0, 0]
    side = np.eye(4)  # approach along +x world, fingers closing along world z
    side[:3, :3] = np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])  # columns x, y, z
    side[:3, 3] = [-GRIPPER_DEPTH, 0, 0]
    into = _top_down([0, 0, -0.08])  # palm inside the box
    r = tester.test(np.stack([good, miss, side, into, good]))
    assert r.success.tolist() == [True, False, True, False, True]
    assert r.collided.tolist() == [False, False, False, True, False]


def test_mujoco_mesh_hull_in_object_frame(acronym):
    """The mesh object's hull sits where the mesh is (object frame = world frame); poses that
    put a finger inside the mug (its hull is solid) are reported as starting in collision."""
    import mujoco

    from pipeline.grasp.trial import GraspTester

    g, mesh = acronym["mug"]
    tester = GraspTester.mesh(mesh, g.mass, decompose=False)
    m, d = tester.model, tester.data
    mujoco.mj_forward(m, d)
    gid = next(iter(tester._object_geoms))
    adr, n = m.mesh_vertadr[m.geom_dataid[gid]], m.mesh_vertnum[m.geom_dataid[gid]]
    verts = d.geom_xpos[gid] + m.mesh_vert[adr:adr + n] @ d.geom_xmat[gid].reshape(3, 3).T
    np.testing.assert_allclose(verts.min(0), mesh.bounds[0], atol=1e-6)
    np.testing.assert_allclose(verts.max(0), mesh.bounds[1], atol=1e-6)
    r = tester.test(g.transforms[:20])
    assert not (r.success & r.collided).any() and r.collided.any()


def test_mujoco_start_clearance_and_slip_rules():
    """A box 78 mm wide leaves 1 mm per open finger: rejected at the start under the default
    2 mm clearance, tested (and held) without it; the slip limit fails a grasp far from the
    centre of mass that lets the object turn in the hand."""
    from pipeline.grasp.trial import GraspTestConfig, GraspTester

    wide = GraspTester.box([0.039, 0.02, 0.02], mass=0.05)
    r = wide.test(_top_down([0, 0, 0])[None])
    assert r.collided.tolist() == [True]
    lax = GraspTester.box([0.039, 0.02, 0.02], mass=0.05, config=GraspTestConfig(start_clearance=0.0))
    assert lax.test(_top_down([0, 0, 0])[None]).success.tolist() == [True]
    # a long bar held 12 cm from its centre without torsional friction swings down in the hand
    # (~0.9 rad) yet still touches both fingers: it passes without the slip limit and fails
    # with the default 0.25 rad one (the simulation is deterministic)
    weak = dict(torsional=0.0)
    slack = GraspTester.box([0.15, 0.015, 0.015], mass=0.1, config=GraspTestConfig(max_slip_rad=None, **weak))
    pose = _top_down([0.12, 0, 0.0])
    pose[:3, :3] = np.array([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]])  # fingers close along world y
    held, _ = slack.test_one(pose)
    turned = slack.last_slip[1]
    assert held and turned > 0.5
    strict = GraspTester.box([0.15, 0.015, 0.015], mass=0.1, config=GraspTestConfig(**weak))
    assert strict.test_one(pose) == (False, False)


def test_panda_gripper_shape():
    """The default gripper's finger pads: flat inner faces at x = ±0.04 (open) only over
    z in [0.0946, 0.1122], 17.5 mm wide; a thin plate below the pads is not touched."""
    import mujoco

    from pipeline.grasp.trial import GraspTester

    t = GraspTester.box([0.01, 0.01, 0.01])
    m, d = t.model, t.data
    mujoco.mj_resetData(m, d)
    d.qpos[t._jl] = d.qpos[t._jr] = 0.04
    d.qpos[t._hand:t._hand + 3] = [0, 0, 1.0]  # far from the box
    d.qpos[t._hand + 3:t._hand + 7] = [1, 0, 0, 0]
    mujoco.mj_forward(m, d)
    g = t._fl
    adr, n = m.mesh_vertadr[m.geom_dataid[g]], m.mesh_vertnum[m.geom_dataid[g]]
    v = d.geom_xpos[g] + m.mesh_vert[adr:adr + n] @ d.geom_xmat[g].reshape(3, 3).T - [0, 0, 1.0]
    inner = v[np.isclose(v[:, 0], 0.04, atol=1e-6)]
    assert inner[:, 2].min() == pytest.approx(0.0946, abs=1e-6) and inner[:, 2].max() == pytest.approx(0.1122, abs=1e-6)
    assert np.ptp(inner[:, 1]) == pytest.approx(0.0174, abs=1e-6)
    assert v[:, 0].min() == pytest.approx(0.04, abs=1e-6)


@pytest.mark.slow
def test_agreement_with_acronym_labels_on_the_real_objects(acronym):
    """bench/grasp.py's measurement on a smaller sample (30 good + 30 bad per object, seed 2;
    CoACD pieces, cached under ~/.cache/bridger/coacd; the first run decomposes, ~1-2 min).
    Measured with n = 100 (seed 0): mug 68/100 good pass, 91/100 bad fail; table 59/100,
    91/100. The floors here leave room for the smaller sample."""
    from pipeline.grasp.trial import GraspTester

    for name in ("mug", "table"):
        g, mesh = acronym[name]
        rng = np.random.default_rng(2)
        idx = np.concatenate([rng.choice(np.flatnonzero(g.labels), 30, replace=False),
                              rng.choice(np.flatnonzero(~g.labels), 30, replace=False)])
        r = GraspTester.mesh(mesh, g.mass).test(g.transforms[idx])
        good_pass, bad_fail = r.success[:30].mean(), (~r.success[30:]).mean()
        assert good_pass > 0.4 and bad_fail > 0.7 and (good_pass + bad_fail) / 2 > 0.65, (name, good_pass, bad_fail)
