"""Antipodal grasp sampling on procedural objects, labelled by the MuJoCo grasp test.

1. sample a surface point p1 and its outward normal n1 (:func:`procedural.sample_surface`);
2. cast a ray from p1 along -n1 through the solid object; where it leaves is p2 with outward
   normal n2 (:func:`procedural.ray_exit`);
3. keep the pair when the line p1 -> p2 lies inside both friction cones (half-angle
   ``atan(friction)``: -n1 . d >= cos, n2 . d >= cos with d = (p2 - p1)/|p2 - p1|) and the
   width |p2 - p1| fits the open gripper (< ``max_width``);
4. build the gripper frame (ACRONYM's, see :mod:`pipeline.grasp.heuristic`): closing axis
   x = d, approach z a uniformly random direction perpendicular to x (a rotation about the
   contact line), y = z x x, and the origin placed so the fingertip midpoint (GRIPPER_DEPTH
   along +z) is the contact midpoint, optionally pushed deeper by ``depth_jitter``;
5. optionally jitter (translation sigma, rotation sigma);
6. label every candidate with :class:`pipeline.grasp.trial.GraspTester`.

:func:`antipodal_candidates` does 1-5, :func:`sample_grasps` all six, testing in batches until
enough grasps pass or the test budget is spent.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.grasp import procedural
from pipeline.grasp.heuristic import GRIPPER_DEPTH
from pipeline.grasp.se3 import so3_exp

MAX_WIDTH = 0.08  # m, Panda opening


@dataclass
class AntipodalConfig:
    friction: float = 0.5  # friction-cone half-angle = atan(friction) (~26.6 deg)
    max_width: float = MAX_WIDTH - 0.006  # the open fingers must clear the object (start_clearance)
    min_width: float = 0.002
    depth_jitter: float = 0.02  # m: fingertip midpoint pushed up to this much past the contacts
    trans_sigma: float = 0.0  # m, optional translation jitter
    rot_sigma: float = 0.0  # rad, optional rotation jitter


@dataclass
class Candidates:
    """poses (n,4,4) gripper -> object frame; p1, p2 (n,3) contacts; width (n,)."""

    poses: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    width: np.ndarray


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def antipodal_pairs(parts: list, n_points: int, config: AntipodalConfig | None = None, seed=0):
    """Antipodal contact pairs from ``n_points`` surface samples: (p1, p2, d) (k,3) each, k <= n,
    with d the unit closing direction p1 -> p2."""
    cfg = config or AntipodalConfig()
    rng = _rng(seed)
    p1, n1 = procedural.sample_surface(parts, n_points, rng)
    t, p2, n2 = procedural.ray_exit(parts, p1, -n1)
    ok = np.isfinite(t)
    d = p2 - p1
    w = np.linalg.norm(d, axis=1)
    ok &= (w > cfg.min_width) & (w < cfg.max_width)
    d = d / np.maximum(w, 1e-12)[:, None]
    cos = np.cos(np.arctan(cfg.friction))
    ok &= ((-n1 * d).sum(1) >= cos) & ((n2 * d).sum(1) >= cos)
    return p1[ok], p2[ok], d[ok]


def frames_from_pairs(p1: np.ndarray, p2: np.ndarray, config: AntipodalConfig | None = None,
                      seed=0) -> np.ndarray:
    """Gripper poses (n,4,4) for contact pairs: x along p1 -> p2, a random approach about it,
    fingertip midpoint at the contacts' midpoint (+ depth jitter along the approach)."""
    cfg = config or AntipodalConfig()
    rng = _rng(seed)
    p1, p2 = np.asarray(p1, float).reshape(-1, 3), np.asarray(p2, float).reshape(-1, 3)
    n = len(p1)
    x = p2 - p1
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    ref = np.where(np.abs(x[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    a = np.cross(x, ref)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(x, a)
    phi = rng.uniform(0, 2 * np.pi, n)[:, None]
    z = np.cos(phi) * a + np.sin(phi) * b
    y = np.cross(z, x)
    R = np.stack([x, y, z], -1)
    if cfg.rot_sigma > 0:
        R = R @ so3_exp(rng.normal(0, cfg.rot_sigma, (n, 3)))
    mid = 0.5 * (p1 + p2)
    depth = GRIPPER_DEPTH - (rng.uniform(0, cfg.depth_jitter, n) if cfg.depth_jitter > 0 else 0.0)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = mid - R[:, :, 2] * np.broadcast_to(depth, (n,))[:, None]
    if cfg.trans_sigma > 0:
        T[:, :3, 3] += rng.normal(0, cfg.trans_sigma, (n, 3))
    T[:, 3, 3] = 1.0
    return T


def antipodal_candidates(parts: list, n: int, config: AntipodalConfig | None = None, seed=0,
                         max_rounds: int = 20) -> Candidates:
    """``n`` antipodal candidate grasps (fewer only if the object has almost no antipodal
    pairs within ``max_rounds`` rounds of sampling)."""
    cfg = config or AntipodalConfig()
    rng = _rng(seed)
    got1, got2 = [], []
    have = 0
    for _ in range(max_rounds):
        p1, p2, _ = antipodal_pairs(parts, max(256, 2 * (n - have)), cfg, rng)
        got1.append(p1)
        got2.append(p2)
        have += len(p1)
        if have >= n:
            break
    p1, p2 = np.concatenate(got1)[:n], np.concatenate(got2)[:n]
    T = frames_from_pairs(p1, p2, cfg, rng)
    return Candidates(T, p1, p2, np.linalg.norm(p2 - p1, axis=1))


@dataclass
class SampledGrasps:
    """Every tested candidate: poses (n,4,4), success (n,) bool, collided (n,) bool."""

    poses: np.ndarray
    success: np.ndarray
    collided: np.ndarray

    @property
    def good(self) -> np.ndarray:
        return self.poses[self.success]


def sample_grasps(parts: list, tester, want: int, max_tests: int | None = None,
                  config: AntipodalConfig | None = None, seed=0, batch: int = 64,
                  max_candidates: int | None = None, progress=None) -> SampledGrasps:
    """Antipodal candidates labelled by ``tester`` (a GraspTester of the same object, same
    frame), in batches, until ``want`` pass, ``max_tests`` (default 4 x want) candidates have
    been *simulated* (those in collision at the start cost ~nothing and do not count), or
    ``max_candidates`` (default 25 x want) have been drawn. ``progress(n)`` is called with
    the number of candidates tested per batch."""
    rng = _rng(seed)
    max_tests = max_tests or 4 * want
    max_candidates = max_candidates or 25 * want
    poses, succ, coll = [], [], []
    n_good = n_sim = n_drawn = 0
    while n_good < want and n_sim < max_tests and n_drawn < max_candidates:
        c = antipodal_candidates(parts, batch, config, rng)
        if len(c.poses) == 0:
            break
        r = tester.test(c.poses)
        poses.append(c.poses)
        succ.append(r.success)
        coll.append(r.collided)
        n_good += int(r.success.sum())
        n_sim += int((~r.collided).sum())
        n_drawn += len(c.poses)
        if progress:
            progress(len(c.poses))
    if not poses:
        return SampledGrasps(np.zeros((0, 4, 4)), np.zeros(0, bool), np.zeros(0, bool))
    return SampledGrasps(np.concatenate(poses), np.concatenate(succ), np.concatenate(coll))
