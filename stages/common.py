"""What every stage shares: where datasets and runs live, atomic output folders, manifests.

A stage reads artifacts from disk and writes artifacts to disk. Its output folder is built
under a temporary name beside the final one and renamed into place only when complete, so
an interrupted stage leaves nothing half-written. Each output folder holds `manifest.json`:
the resolved config, the sha256 of every input, code and package versions, wall time and the
headline figures.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from importlib import metadata
from pathlib import Path
from typing import Any, Iterator

from pipeline.atomic import atomic_dir as _atomic_dir
from pipeline.atomic import stale_temporaries


class StageError(Exception):
    """A user-facing error: bad input or options. The CLI (cli/app.py) prints it and exits
    with code 2, without a traceback.

    It names the file or option and says what was wrong.
    """

    exit_code = 2

    @property
    def message(self) -> str:
        return str(self)


def _root(env: str, default: str) -> Path:
    path = Path(os.environ.get(env, default))
    if path.exists() and not path.is_dir():
        raise StageError(f"{env}={path}: is a file, not a folder (point {env} at a folder)")
    return path


def datasets_dir() -> Path:
    return _root("BRIDGER_DATASETS", "datasets")


def runs_dir() -> Path:
    return _root("BRIDGER_RUNS", "runs")


NAME_MAX = 100
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def check_name(option: str, name: str) -> str:
    """A dataset or run name: letters, digits, '.', '_' and '-', starting with a letter or
    digit, at most NAME_MAX characters (the whole string: no trailing newline slips through)."""
    if not _NAME.fullmatch(name) or len(name) > NAME_MAX:
        raise StageError(f"{option} {name!r}: use up to {NAME_MAX} letters, digits, '.', '_' and '-', "
                         f"starting with a letter or digit")
    return name


@contextlib.contextmanager
def output_lock(final: str | Path) -> Iterator[None]:
    """Hold an exclusive lock on the output `final` for the whole run: a second writer of the
    same name fails at once (exit 2, naming the process that holds it). With the lock held, the
    temporary folders an interrupted writer of `final` left behind are removed: no live writer
    can own them. The lock is a file `.NAME.lock` beside `final`, removed on release."""
    final = Path(final)
    lock_path = final.parent / f".{final.name}.lock"
    handle = _acquire(lock_path, final)
    try:
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        handle.flush()
        for stale in stale_temporaries(final):
            shutil.rmtree(stale, ignore_errors=True)
        yield
    finally:
        lock_path.unlink(missing_ok=True)   # while still held: a later writer makes a new one
        handle.close()


def _acquire(lock_path: Path, final: Path):
    """Open and lock `lock_path`; retried when the file was replaced between the open and the
    lock (its holder released it and removed it), so two writers never hold two files."""
    while True:
        try:
            lock_path.parent.mkdir(parents=True, exist_ok=True)
            handle = open(lock_path, "a+")
        except OSError as exc:
            raise StageError(f"{lock_path.parent}: cannot write there ({exc.strerror})") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise StageError(f"{final}: another bridger process is writing it ({holder}); wait for it "
                             f"to finish or stop it") from None
        try:
            same = os.stat(lock_path).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return handle
        handle.close()


def check_writable(folder: str | Path) -> None:
    """Fail before any compute when outputs could not be written into `folder`."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".bridger-write-test-{uuid.uuid4().hex[:8]}"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise StageError(f"{folder}: cannot write there ({exc.strerror})") from None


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


def source_inputs(ref: str, source) -> dict[str, Path]:
    """Files the source's samples depend on, for the manifest: what the source names in an
    `inputs` attribute ({name: path}), else the weights a cvae:RUN or dapg:PATH ref points at."""
    if source is None:
        return {}
    code = source_code_inputs(source)
    named = getattr(source, "inputs", None)
    if isinstance(named, dict):
        return {**code, **{f"source.{k}": Path(v) for k, v in named.items()}}
    from pipeline.sources.cvae import WEIGHTS_FILE as CVAE_WEIGHTS  # noqa: PLC0415
    from pipeline.sources.degrade import split_ref  # noqa: PLC0415

    base, _ = split_ref(ref)                     # drop "+noise=..." / "+blend=..." suffixes
    kind, _, arg = base.partition(":")
    path = None
    if kind == "cvae" and arg:
        for run in (runs_dir() / arg, Path(arg)):
            if (run / CVAE_WEIGHTS).is_file():
                path = run / CVAE_WEIGHTS
                break
    elif kind == "dapg" and arg:
        path = Path(arg.partition("?")[0])
    return {**code, **({"source": path} if path is not None and path.is_file() else {})}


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
