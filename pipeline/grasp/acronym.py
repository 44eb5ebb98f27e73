"""Readers for ACRONYM grasp files (h5) and their OBJ meshes, and surface point sampling.

An ACRONYM grasp file holds, for one object:

* ``grasps/transforms`` (N,4,4) float: Panda gripper poses in the object frame (gripper frame
  -> object frame, metres; the object frame is the mesh frame after scaling).
* ``grasps/qualities/flex/object_in_gripper`` (N,) 0/1: the simulated success label (the object
  is still between the fingers after closing and shaking).
* ``object/file`` (bytes): the mesh path relative to the dataset root, e.g.
  ``meshes/Mug/<id>.obj``; ``object/scale`` (float): multiply raw mesh coordinates by it to get
  metres; ``object/com`` (3,) centre of mass in the object frame (metres); ``object/mass`` (kg).

The mesh root is always a parameter: the file's ``object/file`` path is joined to it (with the
data in this project, the root is ``<data>/acronym``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import UserError

TRANSFORMS_KEY = "grasps/transforms"
LABELS_KEY = "grasps/qualities/flex/object_in_gripper"
_OBJECT_KEYS = ("object/file", "object/scale", "object/com", "object/mass")


class AcronymError(UserError):
    """A grasp or mesh file that is missing, corrupt or lacks a required key."""


@dataclass
class Mesh:
    """A triangle mesh: ``vertices`` (V,3) float64, ``faces`` (F,3) int64 (0-based indices)."""

    vertices: np.ndarray
    faces: np.ndarray

    @property
    def triangles(self) -> np.ndarray:
        """(F,3,3): the corner coordinates of every face."""
        return self.vertices[self.faces]

    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas."""
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def scaled(self, scale: float) -> "Mesh":
        return Mesh(self.vertices * float(scale), self.faces.copy())

    @property
    def bounds(self) -> np.ndarray:
        """(2,3): per-axis minimum and maximum of the vertices."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])


@dataclass
class AcronymGrasps:
    """One ACRONYM grasp file.

    transforms: (N,4,4) float64 gripper poses in the object frame (metres).
    labels: (N,) bool, ``object_in_gripper``.
    mesh_file: the h5 ``object/file`` string (relative to the dataset root).
    scale: raw-mesh-units -> metres factor. com: (3,) metres, object frame. mass: kg.
    path: the h5 file read.
    """

    transforms: np.ndarray
    labels: np.ndarray
    mesh_file: str
    scale: float
    com: np.ndarray
    mass: float
    path: Path

    def __len__(self) -> int:
        return len(self.transforms)

    @property
    def success_fraction(self) -> float:
        return float(self.labels.mean()) if len(self.labels) else float("nan")

    def mesh_path(self, mesh_root: str | Path) -> Path:
        """The OBJ path: ``mesh_root / object/file``."""
        return Path(mesh_root) / self.mesh_file

    def load_mesh(self, mesh_root: str | Path) -> Mesh:
        """The object's mesh in the object frame, in metres (raw OBJ times ``scale``)."""
        return load_obj(self.mesh_path(mesh_root)).scaled(self.scale)


def load_grasps(path: str | Path) -> AcronymGrasps:
    """Read an ACRONYM grasp h5 file. Raises :class:`AcronymError` naming the file when it is
    missing, not HDF5, lacks a key, or has inconsistent shapes."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise AcronymError(f"ACRONYM grasp file not found: {path}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise AcronymError(f"{path}: not a readable HDF5 file ({e})") from e
    with f:
        for key in (TRANSFORMS_KEY, LABELS_KEY) + _OBJECT_KEYS:
            if key not in f:
                raise AcronymError(f"{path}: missing key {key!r} (not an ACRONYM grasp file?)")
        try:
            transforms = np.asarray(f[TRANSFORMS_KEY][()], dtype=np.float64)
            labels = np.asarray(f[LABELS_KEY][()])
            mesh_file = f["object/file"][()]
            scale = float(np.asarray(f["object/scale"][()]))
            com = np.asarray(f["object/com"][()], dtype=np.float64).reshape(-1)
            mass = float(np.asarray(f["object/mass"][()]))
        except (OSError, TypeError, ValueError) as e:
            raise AcronymError(f"{path}: could not read its datasets ({e})") from e
    if isinstance(mesh_file, bytes):
        mesh_file = mesh_file.decode()
    if transforms.ndim != 3 or transforms.shape[1:] != (4, 4):
        raise AcronymError(f"{path}: {TRANSFORMS_KEY} has shape {transforms.shape}, expected (N,4,4)")
    if labels.shape != (len(transforms),):
        raise AcronymError(f"{path}: {LABELS_KEY} has shape {labels.shape}, expected ({len(transforms)},)")
    if not np.isin(labels, (0, 1)).all():
        raise AcronymError(f"{path}: {LABELS_KEY} holds values other than 0/1")
    if com.shape != (3,):
        raise AcronymError(f"{path}: object/com has shape {com.shape}, expected (3,)")
    if not np.isfinite(transforms).all():
        raise AcronymError(f"{path}: {TRANSFORMS_KEY} holds non-finite values")
    return AcronymGrasps(transforms, labels.astype(bool), str(mesh_file), scale, com, mass, path)


def load_obj(path: str | Path) -> Mesh:
    """Parse the ``v`` and ``f`` lines of a Wavefront OBJ file (raw units, no scaling).

    Face corners may be ``i``, ``i/t``, ``i//n`` or ``i/t/n``, 1-based or negative (relative);
    polygons with more than 3 corners are fan-triangulated. Other lines are ignored.
    Raises :class:`AcronymError` naming the file on a missing file or a malformed line.
    """
    path = Path(path)
    if not path.is_file():
        raise AcronymError(f"mesh file not found: {path}")
    verts: list[list[float]] = []
    faces: list[tuple[int, int, int]] = []
    with open(path, "r", errors="replace") as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    verts.append([float(x) for x in parts[1:4]])
                    if len(verts[-1]) != 3:
                        raise ValueError("a vertex needs 3 coordinates")
                elif parts[0] == "f":
                    idx = []
                    for c in parts[1:]:
                        i = int(c.split("/")[0])
                        idx.append(i - 1 if i > 0 else len(verts) + i)
                    if len(idx) < 3:
                        raise ValueError("a face needs at least 3 corners")
                    for k in range(1, len(idx) - 1):
                        faces.append((idx[0], idx[k], idx[k + 1]))
            except ValueError as e:
                raise AcronymError(f"{path}:{lineno}: malformed OBJ line {line.strip()!r} ({e})") from e
    if not verts or not faces:
        raise AcronymError(f"{path}: no vertices or faces (not an OBJ mesh?)")
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise AcronymError(f"{path}: face index out of range (mesh has {len(v)} vertices)")
    return Mesh(v, f)


def load_mesh(grasps: AcronymGrasps, mesh_root: str | Path) -> Mesh:
    """The object mesh of ``grasps`` in metres; same as ``grasps.load_mesh(mesh_root)``."""
    return grasps.load_mesh(mesh_root)


def sample_surface(mesh: Mesh, n: int, seed: int | np.random.Generator = 0,
                   return_faces: bool = False):
    """Sample ``n`` points uniformly (area-weighted) on the mesh surface.

    Returns (n,3) float64 points in the mesh frame (and, with ``return_faces``, the (n,) face
    index of each point). The same seed gives the same points.
    """
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    areas = mesh.face_areas()
    total = areas.sum()
    if not total > 0:
        raise AcronymError("mesh has zero surface area")
    face = rng.choice(len(areas), size=n, p=areas / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0  # fold the unit square onto the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    t = mesh.triangles[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return (pts, face) if return_faces else pts
