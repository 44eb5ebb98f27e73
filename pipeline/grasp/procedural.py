"""Procedural graspable objects: boxes, cylinders, spheres and compositions of them.

An object is a list of primitive *parts*, each a dict (JSON-ready, metres, object frame z up)::

    {"type": "box",      "size": [hx, hy, hz],      "pos": [x, y, z], "quat": [w, x, y, z]}
    {"type": "cylinder", "size": [radius, half_h],  "pos": ..., "quat": ...}   # axis = local z
    {"type": "sphere",   "size": [radius],          "pos": ..., "quat": ...}

``size`` follows MuJoCo's geom ``size`` convention, so :func:`mujoco_geoms` exports the parts
as exact primitive geoms (no convex decomposition needed) and :func:`part_mesh` /
:func:`object_mesh` as closed triangle meshes (each part a closed, outward-oriented surface;
the object mesh is their concatenation). :func:`sample_surface` samples the surface of the
*union* of the parts (area-weighted, with outward normals; points inside another part are
rejected), which is what a depth camera would see; :func:`ray_exit` casts a ray through the
solid union (used by the antipodal sampler).

Categories (:data:`CATEGORIES`) are the object kinds: ``box``, ``cylinder``, ``sphere``,
``mug`` (cylinder + a three-box handle), ``hammer`` (handle cylinder + head box), ``ell``
(an L of two boxes), ``dumbbell`` (bar cylinder + two end cylinders or spheres), ``table``
(a small top box on four cylinder legs). Each is drawn in a ``size_class`` (small, medium,
large) that scales it; every object keeps at least one feature narrower than the Panda's
0.08 m opening. :func:`make_object` is seeded.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import UserError

PART_TYPES = ("box", "cylinder", "sphere")
CATEGORIES = ("box", "cylinder", "sphere", "mug", "hammer", "ell", "dumbbell", "table")
SIZE_CLASSES = {"small": 0.8, "medium": 1.0, "large": 1.25}
DENSITY = 400.0  # kg/m^3 (wood-like); mass = DENSITY x summed part volume, clipped
MASS_RANGE = (0.02, 0.4)
MAX_FEATURE = 0.07  # m: the graspable feature of every object stays below this width


class ProceduralError(UserError):
    """A malformed part list (unknown type, wrong size length, non-finite values)."""


@dataclass
class ProceduralObject:
    """A procedural object: ``parts`` (list of part dicts), its ``category`` and ``size_class``,
    ``name`` and ``mass`` (kg)."""

    name: str
    category: str
    size_class: str
    parts: list = field(default_factory=list)
    mass: float = 0.1

    def to_spec(self, offset=(0.0, 0.0, 0.0)) -> dict:
        """The ``objects/<name>.json`` content: kind, parts, offset, category, mass."""
        return {"kind": "procedural", "name": self.name, "category": self.category,
                "size_class": self.size_class, "parts": self.parts,
                "offset": [float(x) for x in offset], "mass": self.mass}


# -- geometry helpers --------------------------------------------------------------------

def quat_to_mat(q) -> np.ndarray:
    """Unit quaternion [w, x, y, z] -> (3,3) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _quat_axis_angle(axis, angle) -> list[float]:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    s = np.sin(angle / 2)
    return [float(np.cos(angle / 2)), *(float(a * s) for a in axis)]


_Z_TO_X = _quat_axis_angle([0, 1, 0], np.pi / 2)  # a cylinder lying along x
_Z_TO_Y = _quat_axis_angle([1, 0, 0], -np.pi / 2)  # a cylinder lying along y
_IDENT = [1.0, 0.0, 0.0, 0.0]


def part(type_: str, size, pos=(0, 0, 0), quat=_IDENT) -> dict:
    return {"type": type_, "size": [float(s) for s in size], "pos": [float(p) for p in pos],
            "quat": [float(q) for q in quat]}


def validate_parts(parts, where: str = "parts") -> None:
    """Raise :class:`ProceduralError` naming ``where`` when a part is malformed."""
    if not isinstance(parts, list) or not parts:
        raise ProceduralError(f"{where}: expected a non-empty list of parts")
    want = {"box": 3, "cylinder": 2, "sphere": 1}
    for i, p in enumerate(parts):
        if not isinstance(p, dict) or p.get("type") not in want:
            raise ProceduralError(f"{where}[{i}]: type must be one of {PART_TYPES}")
        for key, n in (("size", want[p["type"]]), ("pos", 3), ("quat", 4)):
            v = np.asarray(p.get(key, []), dtype=np.float64).ravel()
            if v.size != n or not np.isfinite(v).all():
                raise ProceduralError(f"{where}[{i}]: {key} must be {n} finite numbers")
        if min(p["size"]) <= 0:
            raise ProceduralError(f"{where}[{i}]: sizes must be positive")


def part_volume(p: dict) -> float:
    s = p["size"]
    if p["type"] == "box":
        return 8 * s[0] * s[1] * s[2]
    if p["type"] == "cylinder":
        return np.pi * s[0] ** 2 * 2 * s[1]
    return 4 / 3 * np.pi * s[0] ** 3


def part_area(p: dict) -> float:
    s = p["size"]
    if p["type"] == "box":
        return 8 * (s[0] * s[1] + s[1] * s[2] + s[0] * s[2])
    if p["type"] == "cylinder":
        return 2 * np.pi * s[0] * (2 * s[1]) + 2 * np.pi * s[0] ** 2
    return 4 * np.pi * s[0] ** 2


def _local(p: dict, pts: np.ndarray) -> np.ndarray:
    R = quat_to_mat(p["quat"])
    return (np.asarray(pts) - np.asarray(p["pos"])) @ R


def part_sdf(p: dict, pts: np.ndarray) -> np.ndarray:
    """Signed distance (N,) of points (N,3) to one part (negative inside)."""
    q = _local(p, pts)
    s = np.asarray(p["size"])
    if p["type"] == "sphere":
        return np.linalg.norm(q, axis=1) - s[0]
    if p["type"] == "box":
        d = np.abs(q) - s
    else:
        d = np.stack([np.linalg.norm(q[:, :2], axis=1) - s[0], np.abs(q[:, 2]) - s[1]], 1)
    outside = np.linalg.norm(np.maximum(d, 0.0), axis=1)
    return outside + np.minimum(d.max(1), 0.0)


def object_sdf(parts: list, pts: np.ndarray) -> np.ndarray:
    """Signed distance of points (N,3) to the union of the parts (exact outside each part's
    own surface; the min over parts)."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return np.min(np.stack([part_sdf(p, pts) for p in parts]), axis=0)


# -- meshes ------------------------------------------------------------------------------

def part_mesh(p: dict, segments: int = 32, rings: int = 16):
    """A closed, outward-oriented triangle mesh of one part: (vertices (V,3), faces (F,3))."""
    s = p["size"]
    if p["type"] == "box":
        c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * s
        # corners indexed (x,y,z) bits: 4x + 2y + z
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        f = [(a, b, c_) for a, b, c_, d in quads] + [(a, c_, d) for a, b, c_, d in quads]
        v, f = c, np.array(f)
    elif p["type"] == "cylinder":
        r, h = s
        a = 2 * np.pi * np.arange(segments) / segments
        ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
        v = np.concatenate([np.c_[ring, np.full(segments, -h)], np.c_[ring, np.full(segments, h)],
                            [[0, 0, -h], [0, 0, h]]])
        bot, top = 2 * segments, 2 * segments + 1
        f = []
        for i in range(segments):
            j = (i + 1) % segments
            f += [(i, j, segments + j), (i, segments + j, segments + i),
                  (bot, j, i), (top, segments + i, segments + j)]
        f = np.array(f)
    else:
        r = s[0]
        th = np.pi * np.arange(1, rings) / rings
        ph = 2 * np.pi * np.arange(segments) / segments
        v = [[0, 0, r]] + [[r * np.sin(t) * np.cos(q), r * np.sin(t) * np.sin(q), r * np.cos(t)]
                           for t in th for q in ph] + [[0, 0, -r]]
        v = np.array(v)
        last = len(v) - 1
        f = []
        for j in range(segments):
            k = (j + 1) % segments
            f.append((0, 1 + j, 1 + k))
            b = 1 + (rings - 2) * segments
            f.append((last, b + k, b + j))
        for i in range(rings - 2):
            for j in range(segments):
                k = (j + 1) % segments
                a0, a1 = 1 + i * segments + j, 1 + i * segments + k
                b0, b1 = a0 + segments, a1 + segments
                f += [(a0, b0, b1), (a0, b1, a1)]
        f = np.array(f)
    R = quat_to_mat(p["quat"])
    return v @ R.T + np.asarray(p["pos"]), f.astype(np.int64)


def object_mesh(parts: list, segments: int = 32):
    """All parts' closed meshes concatenated, as a :class:`pipeline.grasp.acronym.Mesh`
    (overlapping parts intersect; each part's surface is closed and outward-oriented)."""
    from pipeline.grasp.acronym import Mesh

    vs, fs, n = [], [], 0
    for p in parts:
        v, f = part_mesh(p, segments)
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return Mesh(np.concatenate(vs), np.concatenate(fs))


# -- surface sampling and rays -----------------------------------------------------------

def _sample_part(p: dict, n: int, rng: np.random.Generator):
    """n points uniformly on one part's surface, with outward normals (world frame)."""
    s = np.asarray(p["size"])
    if p["type"] == "sphere":
        d = rng.standard_normal((n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        q, nrm = s[0] * d, d
    elif p["type"] == "box":
        areas = np.array([s[1] * s[2], s[1] * s[2], s[0] * s[2], s[0] * s[2], s[0] * s[1], s[0] * s[1]])
        face = rng.choice(6, n, p=areas / areas.sum())
        q = rng.uniform(-1, 1, (n, 3)) * s
        axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
        q[np.arange(n), axis] = sign * s[axis]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis] = sign
    else:
        r, h = s
        side, cap = 2 * np.pi * r * 2 * h, np.pi * r * r
        kind = rng.choice(3, n, p=np.array([side, cap, cap]) / (side + 2 * cap))
        a = rng.uniform(0, 2 * np.pi, n)
        rr = np.where(kind == 0, r, r * np.sqrt(rng.random(n)))
        z = np.where(kind == 0, rng.uniform(-h, h, n), np.where(kind == 1, -h, h))
        q = np.stack([rr * np.cos(a), rr * np.sin(a), z], 1)
        nrm = np.where((kind == 0)[:, None], np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1),
                       np.stack([np.zeros(n), np.zeros(n), np.where(kind == 1, -1.0, 1.0)], 1))
    R = quat_to_mat(p["quat"])
    return q @ R.T + np.asarray(p["pos"]), nrm @ R.T


def sample_surface(parts: list, n: int, seed=0, tol: float = 1e-9):
    """``n`` points uniformly (area-weighted) on the surface of the union of ``parts``, with
    outward unit normals: (points (n,3), normals (n,3)) float64. Points of a part that lie
    inside another part are rejected. Seeded."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    areas = np.array([part_area(p) for p in parts])
    pts_out, nrm_out, have = [], [], 0
    for _ in range(100):
        m = max(64, int(1.5 * (n - have)) + 16)
        which = rng.choice(len(parts), m, p=areas / areas.sum())
        pts, nrm = np.empty((m, 3)), np.empty((m, 3))
        for k, p in enumerate(parts):
            sel = which == k
            if sel.any():
                pts[sel], nrm[sel] = _sample_part(p, int(sel.sum()), rng)
        keep = np.ones(m, bool)
        for k, p in enumerate(parts):
            other = which != k
            if other.any() and len(parts) > 1:
                keep[other] &= part_sdf(p, pts[other]) >= -tol
        pts_out.append(pts[keep])
        nrm_out.append(nrm[keep])
        have += int(keep.sum())
        if have >= n:
            break
    pts, nrm = np.concatenate(pts_out)[:n], np.concatenate(nrm_out)[:n]
    if len(pts) < n:
        raise ProceduralError("could not sample the surface (parts entirely inside others?)")
    return pts, nrm


def _ray_part(p: dict, o: np.ndarray, d: np.ndarray):
    """Ray o + t d (N rays) against one part: (t_in, t_out, normal at exit (N,3)); rays that
    miss have t_in = +inf."""
    R = quat_to_mat(p["quat"])
    lo = (o - np.asarray(p["pos"])) @ R
    ld = d @ R
    s = np.asarray(p["size"])
    n = len(o)
    inf = np.full(n, np.inf)
    if p["type"] == "sphere":
        b = (lo * ld).sum(1)
        c = (lo * lo).sum(1) - s[0] ** 2
        disc = b * b - c
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t0, t1 = np.where(ok, -b - sq, np.inf), np.where(ok, -b + sq, -np.inf)
        ex = lo + np.where(np.isfinite(t1), t1, 0.0)[:, None] * ld
        nrm = ex / s[0]
    else:
        if p["type"] == "box":
            half = s
        else:
            half = np.array([np.inf, np.inf, s[1]])
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / ld
            ta, tb = (-half - lo) * inv, (half - lo) * inv
        ta = np.where(np.isnan(ta), -np.inf, ta)
        tb = np.where(np.isnan(tb), np.inf, tb)
        tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
        if p["type"] == "cylinder":
            tmin[:, :2], tmax[:, :2] = -np.inf, np.inf
            a = (ld[:, :2] ** 2).sum(1)
            b = (lo[:, :2] * ld[:, :2]).sum(1)
            c = (lo[:, :2] ** 2).sum(1) - s[0] ** 2
            with np.errstate(divide="ignore", invalid="ignore"):
                disc = b * b - a * c
                sq = np.sqrt(np.maximum(disc, 0.0))
                c0 = np.where(a > 0, (-b - sq) / a, np.where(c <= 0, -np.inf, np.inf))
                c1 = np.where(a > 0, (-b + sq) / a, np.where(c <= 0, np.inf, -np.inf))
            c0 = np.where(disc < 0, np.inf, c0)
            c1 = np.where(disc < 0, -np.inf, c1)
            tmin[:, 0], tmax[:, 0] = c0, c1
        t0, t1 = tmin.max(1), tmax.min(1)
        exit_axis = tmax.argmin(1)
        ex = lo + np.where(np.isfinite(t1), t1, 0.0)[:, None] * ld
        nrm = np.zeros((n, 3))
        if p["type"] == "box":
            nrm[np.arange(n), exit_axis] = np.sign(ex[np.arange(n), exit_axis])
        else:
            side = exit_axis == 0
            rad = ex[:, :2] / s[0]
            nrm[side, :2] = rad[side]
            nrm[~side, 2] = np.sign(ex[~side, 2])
    miss = ~(t0 <= t1)
    t0 = np.where(miss, inf, t0)
    t1 = np.where(miss, -inf, t1)
    return t0, t1, np.nan_to_num(nrm, nan=0.0, posinf=0.0, neginf=0.0) @ R.T


def ray_exit(parts: list, origins: np.ndarray, dirs: np.ndarray, eps: float = 1e-7):
    """Cast rays that start on (or just inside) the object's surface and travel into it: the
    point where each ray leaves the solid union of the parts for the first time (merging
    overlapping part intervals). Returns (t (N,), exit points (N,3), outward normals (N,3));
    t = nan where the ray never enters the solid."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = len(o)
    ivs = [_ray_part(p, o, d) for p in parts]
    t_end = np.full(n, np.nan)
    nrm = np.zeros((n, 3))
    cur = np.full(n, eps)  # the solid must contain the ray just after its start
    active = np.zeros(n, bool)
    for t0, t1, nm in ivs:  # intervals containing the start
        hit = (t0 <= cur + 1e-6) & (t1 > cur)
        better = hit & (~active | (t1 > t_end))
        t_end = np.where(better, t1, t_end)
        nrm[better] = nm[better]
        active |= hit
    for _ in range(len(parts)):  # extend through overlapping intervals
        changed = False
        for t0, t1, nm in ivs:
            ext = active & (t0 <= t_end + 1e-9) & (t1 > t_end + 1e-9)
            if ext.any():
                t_end = np.where(ext, t1, t_end)
                nrm[ext] = nm[ext]
                changed = True
        if not changed:
            break
    t_end[~active] = np.nan
    return t_end, o + np.nan_to_num(t_end)[:, None] * d, nrm


# -- categories --------------------------------------------------------------------------

def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def _parts_for(category: str, k: float, rng: np.random.Generator) -> list:
    """Parts of one object of ``category`` scaled by ``k`` (size class), base frame z up,
    resting on z = 0 is not required (the dataset centres every object)."""
    w = lambda lo, hi: min(_u(rng, lo, hi) * k, MAX_FEATURE / 2)  # noqa: E731  a graspable half-width
    if category == "box":
        hx, hy = w(0.012, 0.03), _u(rng, 0.015, 0.05) * k
        return [part("box", [hx, hy, _u(rng, 0.015, 0.06) * k])]
    if category == "cylinder":
        return [part("cylinder", [w(0.012, 0.03), _u(rng, 0.03, 0.08) * k])]
    if category == "sphere":
        return [part("sphere", [w(0.015, 0.033)])]
    if category == "mug":
        r, h = w(0.025, 0.034), _u(rng, 0.035, 0.05) * k
        t, reach = 0.004 * k, _u(rng, 0.02, 0.03) * k  # handle bar half-thickness, reach
        hh = 0.6 * h
        x0 = r + reach
        return [part("cylinder", [r, h]),
                part("box", [t, t * 1.5, hh], [x0, 0, 0]),
                part("box", [reach / 2 + t, t * 1.5, t], [r + reach / 2 - 0.002, 0, hh - t]),
                part("box", [reach / 2 + t, t * 1.5, t], [r + reach / 2 - 0.002, 0, -hh + t])]
    if category == "hammer":
        rh, lh = w(0.008, 0.014), _u(rng, 0.07, 0.11) * k
        hx, hy, hz = _u(rng, 0.012, 0.02) * k, _u(rng, 0.035, 0.05) * k, _u(rng, 0.012, 0.02) * k
        return [part("cylinder", [rh, lh], [0, 0, 0], _Z_TO_X),
                part("box", [hx, hy, hz], [lh + hx - 0.004, 0, 0])]
    if category == "ell":
        t, a, b = w(0.01, 0.02), _u(rng, 0.04, 0.07) * k, _u(rng, 0.03, 0.06) * k
        d = w(0.012, 0.025)
        return [part("box", [a, t, d]), part("box", [t, b, d], [a - t, b - t, 0])]
    if category == "dumbbell":
        rb, lb = w(0.008, 0.013), _u(rng, 0.04, 0.07) * k
        if rng.random() < 0.5:
            re = _u(rng, 0.022, 0.033) * k
            ends = [part("sphere", [re], [s * (lb + 0.6 * re), 0, 0]) for s in (-1, 1)]
        else:
            re, he = _u(rng, 0.022, 0.035) * k, _u(rng, 0.01, 0.02) * k
            ends = [part("cylinder", [re, he], [s * (lb + he - 0.002), 0, 0], _Z_TO_X) for s in (-1, 1)]
        return [part("cylinder", [rb, lb], [0, 0, 0], _Z_TO_X)] + ends
    if category == "table":
        tx, ty, tz = _u(rng, 0.05, 0.08) * k, _u(rng, 0.04, 0.07) * k, w(0.006, 0.012)
        rl, hl = w(0.006, 0.01), _u(rng, 0.03, 0.05) * k
        legs = [part("cylinder", [rl, hl], [sx * (tx - 1.5 * rl), sy * (ty - 1.5 * rl), -hl - tz + 0.001])
                for sx in (-1, 1) for sy in (-1, 1)]
        return [part("box", [tx, ty, tz])] + legs
    raise ProceduralError(f"unknown category {category!r}; expected one of {CATEGORIES}")


def make_object(category: str, seed=0, name: str | None = None, size_class: str | None = None
                ) -> ProceduralObject:
    """One seeded object of ``category`` (see :data:`CATEGORIES`) in a size class (random
    when None). Mass = DENSITY x the parts' summed volume, clipped to MASS_RANGE."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if size_class is None:
        size_class = list(SIZE_CLASSES)[int(rng.integers(len(SIZE_CLASSES)))]
    if size_class not in SIZE_CLASSES:
        raise ProceduralError(f"unknown size class {size_class!r}; expected one of {list(SIZE_CLASSES)}")
    parts = _parts_for(category, SIZE_CLASSES[size_class], rng)
    if category not in ("sphere",) and rng.random() < 0.5:  # a random yaw, so nothing is axis-aligned
        yaw = _quat_axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))
        Rz = quat_to_mat(yaw)
        parts = [part(p["type"], p["size"], Rz @ np.asarray(p["pos"]),
                      _quat_mul(yaw, p["quat"])) for p in parts]
    mass = float(np.clip(DENSITY * sum(part_volume(p) for p in parts), *MASS_RANGE))
    return ProceduralObject(name or f"{category}-{size_class}", category, size_class, parts, mass)


def _quat_mul(a, b) -> list[float]:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def translate_parts(parts: list, offset) -> list:
    """The parts moved by ``offset`` (3,) (e.g. minus the point cloud's mean: centring)."""
    off = np.asarray(offset, dtype=np.float64)
    return [part(p["type"], p["size"], np.asarray(p["pos"]) + off, p["quat"]) for p in parts]


def mujoco_geoms(parts: list, mass: float, attrs: str = "", prefix: str = "obj") -> str:
    """MuJoCo ``<geom>`` elements for the parts (exact primitives), the mass split by volume.
    ``attrs`` is appended to every geom (contact parameters)."""
    vols = np.array([part_volume(p) for p in parts])
    out = []
    for i, (p, v) in enumerate(zip(parts, vols)):
        fmt = lambda a: " ".join(f"{x:.9g}" for x in a)  # noqa: E731
        out.append(f'<geom name="{prefix}{i}" type="{p["type"]}" size="{fmt(p["size"])}" '
                   f'pos="{fmt(p["pos"])}" quat="{fmt(p["quat"])}" mass="{mass * v / vols.sum():.9g}" {attrs}/>')
    return "\n      ".join(out)
