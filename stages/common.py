"""What every stage shares: where datasets and runs live, atomic output folders, manifests.

A stage reads artifacts from disk and writes artifacts to disk. Its output folder is built
under a temporary name beside the final one and renamed into place only when complete, so
an interrupted stage leaves nothing half-written. Each output folder holds `manifest.json`:
the resolved config, the sha256 of every input, code and package versions, wall time and the
headline figures.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
import time
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator

from pipeline.atomic import atomic_dir as _atomic_dir


class StageError(Exception):
    """A user-facing error: bad input or options. The CLI (cli/app.py) prints it and exits
    with code 2, without a traceback.

    It names the file or option and says what was wrong.
    """

    exit_code = 2

    @property
    def message(self) -> str:
        return str(self)


def datasets_dir() -> Path:
    return Path(os.environ.get("BRIDGER_DATASETS", "datasets"))


def runs_dir() -> Path:
    return Path(os.environ.get("BRIDGER_RUNS", "runs"))


def out_path(out: str | Path) -> Path:
    """An --out value: a bare name is a folder under BRIDGER_RUNS; a path (absolute, or with a
    folder in it) is taken as it is."""
    p = Path(out)
    return p if (p.is_absolute() or len(p.parts) > 1) else runs_dir() / p


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def code_version() -> str:
    here = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "-C", str(here), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=5)
        if out.returncode == 0:
            return out.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return metadata.version("bridger")


_PACKAGES = ("torch", "numpy", "mujoco", "gymnasium-robotics", "rerun-sdk", "mcap", "polars", "pyarrow")


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically (temp file + rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def source_code_inputs(source) -> dict[str, Path]:
    """The project files that define a source's behaviour, as manifest inputs, so an edited
    heuristic (or any in-project source) is re-evaluated. A degraded source (``.base``) counts
    its base's files too; a class can name extra files in ``code_files``."""
    import inspect  # noqa: PLC0415

    files: list[Path] = []
    seen = set()
    while source is not None and id(source) not in seen:
        seen.add(id(source))
        try:
            files.append(Path(inspect.getsourcefile(type(source))).resolve())
        except (TypeError, OSError):
            pass
        files += [Path(f).resolve() for f in getattr(source, "code_files", ())]
        source = getattr(source, "base", None)
    return {f"source_code/{f.name}": f for f in dict.fromkeys(files) if f.is_file()}


def make_manifest(stage: str, config: dict, inputs: dict[str, str | Path] | None = None,
                  figures: dict | None = None, wall_s: float | None = None) -> dict:
    return {
        "stage": stage,
        "config": config,
        "inputs": {k: {"path": str(p), "sha256": sha256_file(p)} for k, p in (inputs or {}).items()},
        "code_version": code_version(),
        "packages": package_versions(),
        "wall_s": wall_s,
        "figures": figures or {},
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def manifest_is_current(out: Path, stage: str, config: dict,
                        inputs: dict[str, str | Path] | None = None) -> bool:
    """True when `out/manifest.json` was written by the same stage, config and input hashes."""
    path = Path(out) / "manifest.json"
    if not path.is_file():
        return False
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        return False
    want = {k: sha256_file(p) for k, p in (inputs or {}).items()}
    have = {k: v.get("sha256") for k, v in old.get("inputs", {}).items()}
    return (old.get("stage") == stage and old.get("config") == json.loads(json.dumps(config, default=_json_default))
            and have == want)


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `final`; rename it to `final` when the block succeeds.

    On any exception the temporary folder is removed and `final` is untouched.
    """
    def exists(p: Path) -> StageError:
        return StageError(f"{p}: already exists (pass --overwrite to replace it)")
    with _atomic_dir(final, overwrite, exists) as tmp:
        yield tmp
