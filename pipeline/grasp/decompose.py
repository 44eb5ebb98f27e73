"""Convex decomposition of non-convex meshes with CoACD, cached on disk.

MuJoCo collides a mesh geom as its convex hull, so a mug's opening and handle become solid.
:func:`convex_decomposition` splits a mesh into convex pieces with CoACD (Wei et al., SIGGRAPH
2022; ``coacd`` package, seeded) so the grasp test can collide one mesh geom per piece
(:meth:`pipeline.grasp.trial.GraspTester.mesh`, the default there).

CoACD takes seconds to minutes per object, so pieces are cached: the key is the sha256 of
the float64 vertices, int64 faces and the CoACD parameters, the value an ``.npz`` holding
every piece's vertices and faces. The cache folder is an argument; None means
``$BRIDGER_CACHE/coacd`` or ``~/.cache/bridger/coacd`` (:func:`default_cache_dir`). A grasp
dataset keeps its pieces beside each mesh (``objects/<name>.coacd.npz``).
"""
from __future__ import annotations

import hashlib
import json
import os
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.grasp.acronym import Mesh

DEFAULT_THRESHOLD = 0.05  # CoACD's concavity threshold (its default); lower = more pieces


@dataclass(frozen=True)
class CoacdParams:
    """The CoACD parameters that change the result (all part of the cache key).

    The defaults trade a little fidelity for speed (CoACD's own defaults, resolution 2000 and
    150 MCTS iterations, take ~100 s on the ACRONYM mug on one loaded core; these ~4x less)."""

    threshold: float = DEFAULT_THRESHOLD
    seed: int = 0
    resolution: int = 1000
    preprocess_resolution: int = 50
    mcts_iterations: int = 60
    mcts_nodes: int = 20
    mcts_max_depth: int = 3
    max_convex_hull: int = -1
    max_ch_vertex: int = 128


class DecompositionError(RuntimeError):
    """CoACD failed or is not installed."""


def default_cache_dir() -> Path:
    env = os.environ.get("BRIDGER_CACHE")
    return (Path(env) if env else Path.home() / ".cache" / "bridger") / "coacd"


def cache_key(mesh: Mesh, params: CoacdParams) -> str:
    """sha256 over the mesh's float64 vertices, int64 faces and the parameters."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(asdict(params), sort_keys=True).encode())
    return h.hexdigest()


def save_pieces(path: str | Path, pieces: list[Mesh], key: str = "") -> None:
    """Write pieces to an ``.npz`` (atomically: temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"key": np.array(key), "count": np.array(len(pieces))}
    for i, p in enumerate(pieces):
        arrays[f"v{i}"], arrays[f"f{i}"] = p.vertices, p.faces
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def load_pieces(path: str | Path, key: str | None = None) -> list[Mesh] | None:
    """Pieces from an ``.npz`` written by :func:`save_pieces`; None when absent, unreadable, or
    (with ``key``) made from another mesh or other parameters."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if key is not None and str(z["key"]) != key:
                return None
            return [Mesh(np.asarray(z[f"v{i}"], np.float64), np.asarray(z[f"f{i}"], np.int64))
                    for i in range(int(z["count"]))]
    except (OSError, KeyError, ValueError):
        return None


def run_coacd(mesh: Mesh, params: CoacdParams) -> list[Mesh]:
    """Run CoACD (uncached). Raises :class:`DecompositionError`."""
    try:
        import coacd
    except ImportError as exc:  # pragma: no cover - coacd is a pinned dependency
        raise DecompositionError("coacd is not installed (pip install coacd==1.0.14)") from exc
    coacd.set_log_level("error")
    p = asdict(params)
    try:
        parts = coacd.run_coacd(coacd.Mesh(np.asarray(mesh.vertices, np.float64),
                                           np.asarray(mesh.faces, np.int32)), **p)
    except Exception as exc:  # CoACD raises RuntimeError and others on bad meshes
        raise DecompositionError(f"CoACD failed ({type(exc).__name__}: {exc})") from exc
    out = [Mesh(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]
    if not out:
        raise DecompositionError("CoACD returned no pieces")
    return out


def convex_decomposition(mesh: Mesh, threshold: float = DEFAULT_THRESHOLD, seed: int = 0,
                         cache_dir: str | Path | None = None, cache_file: str | Path | None = None,
                         params: CoacdParams | None = None) -> list[Mesh]:
    """Convex pieces of ``mesh`` (same frame and units), cached.

    ``threshold`` (CoACD concavity, default 0.05) and ``seed`` override ``params``. The cache
    is ``cache_file`` when given (one file, checked against the key), else
    ``cache_dir/<sha256>.npz`` (``cache_dir`` None: :func:`default_cache_dir`).
    """
    params = params or CoacdParams()
    params = CoacdParams(**{**asdict(params), "threshold": float(threshold), "seed": int(seed)})
    key = cache_key(mesh, params)
    path = Path(cache_file) if cache_file else Path(cache_dir or default_cache_dir()) / f"{key}.npz"
    cached = load_pieces(path, key)
    if cached is not None:
        return cached
    pieces = run_coacd(mesh, params)
    try:
        save_pieces(path, pieces, key)
    except OSError:
        pass  # a read-only cache only costs time
    return pieces
