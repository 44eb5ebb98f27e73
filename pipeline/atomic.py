"""Write a folder all at once: build it under a temporary name beside its final one and
rename it into place when complete, so an interrupted writer leaves nothing half-written."""
from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path
from typing import Callable, Iterator


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_file(path: str | Path, write: Callable[[Path], object]) -> None:
    """`write(tmp)` a file under a temporary name beside `path`, then rename it into place. The
    file gets the usual mode (0666 less the umask), not the 0600 that some writers (safetensors)
    give their files, so another user can read a run that is shared with them."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def stale_temporaries(final: str | Path) -> list[Path]:
    """The temporary and replaced folders an interrupted `atomic_dir` of `final` left behind."""
    final = Path(final)
    if not final.parent.is_dir():
        return []
    return sorted(p for pattern in (f".{final.name}.tmp-*", f".{final.name}.old-*")
                  for p in final.parent.glob(pattern))


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False,
               exists: Callable[[Path], Exception] | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside `final`; rename it to `final` when the block succeeds.

    On any exception the temporary folder is removed and `final` is untouched. When `final`
    exists and not `overwrite`, raise `exists(final)` (default FileExistsError), both before
    the block and at the rename: a folder that appeared meanwhile is never replaced.
    """
    final = Path(final)
    refuse = exists or (lambda p: FileExistsError(f"{p}: already exists"))
    if final.exists() and not overwrite:
        raise refuse(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists() and not overwrite:
        shutil.rmtree(tmp, ignore_errors=True)
        raise refuse(final)
    if final.exists():
        trash = final.with_name(f".{final.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(final, trash)
        os.replace(tmp, final)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, final)
