"""A MuJoCo model in Rerun: its visible geoms logged once, each moving body's pose per step.

    scene = MujocoScene(env.unwrapped.model)
    root = "/eval/K5/seed0/ep0/scene"
    scene.log_geometry(rec, root)                                        # static, once per episode
    scene.log_poses(rec, root, env.unwrapped.data, {"env_step": i})   # each step (buffered)
    scene.flush(rec, root)                                               # at the episode's end

Entity layout under the scene root (world frame, z up, metres, as MuJoCo's):

    bodies/{body}            rr.Transform3D: the body's world pose (data.xpos, data.xquat),
                             logged whenever it changed since the last call (so a fixed body
                             once, a moving one every step), sent as one chunk a body
    bodies/{body}/{geom}     static: rr.Transform3D (the geom's pose in its body, model.geom_pos,
                             geom_quat) and one primitive: Boxes3D, Ellipsoids3D (spheres and
                             ellipsoids), Capsules3D, Cylinders3D, Mesh3D (the compiled mesh's
                             vertices and faces), a thin box for a plane

Only geoms a viewer would draw are logged: groups 0-2 (MuJoCo's viewer shows 0-2 by default;
the Adroit and Kitchen models put collision geoms in groups 3 and 4) with alpha > 0. Colours
are the geom's rgba, or its material's where the geom keeps MuJoCo's default grey.
`eye_of(model, points)` frames a 3D view on the scene's key points (or the model's centre).
"""
from __future__ import annotations

import os
import re

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "false")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

VISIBLE_GROUPS = (0, 1, 2)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
_PLANE, _HFIELD, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = range(8)


def _xyzw(wxyz) -> rr.Quaternion:
    w, x, y, z = (float(v) for v in wxyz)
    return rr.Quaternion(xyzw=[x, y, z, w])


def _part(text: str) -> str:
    """An entity path part from a MuJoCo name (letters, digits, '_', '-', '.')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", text) or "_"


def _name(model, kind, i: int, fallback: str) -> str:
    import mujoco  # noqa: PLC0415

    return _part(mujoco.mj_id2name(model, kind, i) or fallback)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit per-vertex normals: the area-weighted sum of the normals of the faces around each
    vertex (without them the viewer cannot shade a mesh, and a hand is a flat silhouette)."""
    v = verts.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])   # |fn| = 2 x area
    out = np.zeros_like(v)
    for corner in range(3):
        np.add.at(out, faces[:, corner], fn)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return (out / np.where(norm > 0, norm, 1.0)).astype(np.float32)


class MujocoScene:
    """The visible geometry of one MuJoCo model, grouped by body."""

    def __init__(self, model):
        import mujoco  # noqa: PLC0415

        self.model = model
        self.geoms: list[int] = [i for i in range(model.ngeom)
                                 if int(model.geom_group[i]) in VISIBLE_GROUPS and float(model.geom_rgba[i, 3]) > 0
                                 and int(model.geom_type[i]) != _HFIELD]
        bodies = sorted({int(model.geom_bodyid[i]) for i in self.geoms})
        seen: dict[str, int] = {}
        self.body_paths: dict[int, str] = {}
        for b in bodies:
            name = _name(model, mujoco.mjtObj.mjOBJ_BODY, b, f"body{b}")
            seen[name] = seen.get(name, 0) + 1
            self.body_paths[b] = name if seen[name] == 1 else f"{name}_{b}"
        self._last: dict[str, dict[int, np.ndarray]] = {}       # root -> body -> last logged pose
        self._pending: dict[str, dict[str, list]] = {}           # root -> body path -> [(times, pose)]
        self._prims: dict = {}                                    # geom -> its Rerun archetype (or None)

    def _rgba(self, g: int) -> np.ndarray:
        m = self.model
        rgba = np.asarray(m.geom_rgba[g], np.float32)
        mat = int(m.geom_matid[g])
        if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
            rgba = np.asarray(m.mat_rgba[mat], np.float32)
        return (np.clip(rgba, 0, 1) * 255).astype(np.uint8)

    def _primitive(self, g: int):
        m = self.model
        kind, size, colour = int(m.geom_type[g]), np.asarray(m.geom_size[g], np.float32), self._rgba(g)
        fill = rr.components.FillMode.Solid
        if kind == _BOX:
            return rr.Boxes3D(half_sizes=[size], colors=[colour], fill_mode=fill)
        if kind == _PLANE:   # an infinite plane (size 0) drawn as 2 m x 2 m
            hx, hy = (float(size[0]) or 1.0), (float(size[1]) or 1.0)
            return rr.Boxes3D(half_sizes=[[hx, hy, 1e-4]], colors=[colour], fill_mode=fill)
        if kind == _SPHERE:
            return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[colour], fill_mode=fill)
        if kind == _ELLIPSOID:
            return rr.Ellipsoids3D(half_sizes=[size], colors=[colour], fill_mode=fill)
        if kind == _CAPSULE:     # Rerun's capsule starts at its translation and runs along +z
            return rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], translations=[[0, 0, -size[1]]],
                                 colors=[colour], fill_mode=fill)
        if kind == _CYLINDER:
            return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[colour], fill_mode=fill)
        if kind == _MESH:
            mesh = int(m.geom_dataid[g])
            v0, nv = int(m.mesh_vertadr[mesh]), int(m.mesh_vertnum[mesh])
            f0, nf = int(m.mesh_faceadr[mesh]), int(m.mesh_facenum[mesh])
            verts = np.asarray(m.mesh_vert[v0:v0 + nv], np.float32)
            faces = np.asarray(m.mesh_face[f0:f0 + nf], np.uint32)
            return rr.Mesh3D(vertex_positions=verts, triangle_indices=faces, vertex_normals=vertex_normals(verts, faces),
                             albedo_factor=colour)
        return None

    def log_geometry(self, rec: rr.RecordingStream, root: str) -> int:
        """Every visible geom under `root`/bodies, static; returns how many were logged."""
        import mujoco  # noqa: PLC0415

        m = self.model
        rec.log(root, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        count = 0
        for g in self.geoms:
            if g not in self._prims:            # built once a model, logged once an episode
                self._prims[g] = self._primitive(g)
            prim = self._prims[g]
            if prim is None:
                continue
            body = self.body_paths[int(m.geom_bodyid[g])]
            path = f"{root}/bodies/{body}/{_name(m, mujoco.mjtObj.mjOBJ_GEOM, g, f'geom{g}')}_{g}"
            rec.log(path, rr.Transform3D(translation=np.asarray(m.geom_pos[g], np.float32),
                                         quaternion=_xyzw(m.geom_quat[g])), prim, static=True)
            count += 1
        self._last[root] = {}
        return count

    def log_poses(self, rec: rr.RecordingStream, root: str, data, times: dict[str, int]) -> int:
        """Each body's world pose at `times` ({timeline: sequence value}), where it moved since
        the last call for `root` (all of them the first time); returns how many changed. The
        poses are buffered and go out as one chunk a body at `flush` (row by row, 30 bodies a
        step made ten thousand tiny chunks: 25 MB for two episodes)."""
        last = self._last.setdefault(root, {})
        pending = self._pending.setdefault(root, {})
        count = 0
        for b, name in self.body_paths.items():
            pose = np.concatenate([data.xpos[b], data.xquat[b]]).astype(np.float64)
            if b in last and np.array_equal(last[b], pose):
                continue
            last[b] = pose
            rows = pending.setdefault(name, [])
            rows.append((dict(times), pose))
            count += 1
        return count

    def flush(self, rec: rr.RecordingStream, root: str) -> None:
        """Send the buffered poses of `root`, one send_columns call a body."""
        for name, rows in self._pending.pop(root, {}).items():
            timelines = list(rows[0][0])
            poses = np.array([p for _, p in rows])
            wxyz = poses[:, 3:]
            rec.send_columns(f"{root}/bodies/{name}",
                             indexes=[rr.TimeColumn(t, sequence=[r[0][t] for r in rows]) for t in timelines],
                             columns=rr.Transform3D.columns(translation=poses[:, :3].astype(np.float32),
                                                            quaternion=wxyz[:, [1, 2, 3, 0]].astype(np.float32)))


def eye_of(model, points=None, direction=(0.6, -1.0, 0.55)) -> rrb.EyeControls3D:
    """A 3D view's eye, z up, looking from `direction` (normalised) at the centre of `points`
    (the scene's key points at reset: the hand and what it works on) from 2.5 times their
    spread (at least 0.5 m); with no points, at MuJoCo's model centre from its extent."""
    pts = np.asarray(list(points), np.float64).reshape(-1, 3) if points is not None else np.zeros((0, 3))
    if len(pts):
        centre = pts.mean(axis=0)
        distance = max(2.5 * float(np.linalg.norm(pts - centre, axis=1).max()), 0.5)
    else:
        centre = np.asarray(model.stat.center, np.float64)
        distance = 1.3 * (float(model.stat.extent) or 1.0)
    d = np.asarray(direction, np.float64)
    d /= np.linalg.norm(d)
    return rrb.EyeControls3D(position=(centre + distance * d).tolist(), look_target=centre.tolist(),
                             eye_up=[0.0, 0.0, 1.0])


def series_names(task, model=None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(observation names, action names) for a recording's series: the task's dimension names
    (pipeline/envs/names.py) where it has them, else the model's actuator names for the actions
    (when there is one per action dimension) and () for the observation."""
    from pipeline.envs.names import dimension_names  # noqa: PLC0415

    named = dimension_names(task.name)
    if named is not None:
        return named
    acts: tuple[str, ...] = ()
    if model is not None and int(model.nu) == int(task.action_dim):
        import mujoco  # noqa: PLC0415
        acts = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) or f"a{i}" for i in range(model.nu))
    return (), acts
