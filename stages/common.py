"""What every stage shares: StageError and atomic output folders. Where datasets and runs
live is pipeline/store.py; manifests are pipeline/manifest.py.

A stage reads artifacts from disk and writes artifacts to disk. Its output folder is built
under a temporary name beside the final one and renamed into place only when complete, so
an interrupted stage leaves nothing half-written.
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

from pipeline.atomic import atomic_dir as _atomic_dir
from pipeline.errors import UserError


class StageError(UserError):
    """A user-facing error a stage raises: bad input or options (pipeline.errors.UserError;
    the CLI prints it and exits with code 2, without a traceback)."""


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside `final`; rename it to `final` when the block succeeds.

    On any exception the temporary folder is removed and `final` is untouched.
    """
    def exists(p: Path) -> StageError:
        return StageError(f"{p}: already exists (pass --overwrite to replace it)")
    with _atomic_dir(final, overwrite, exists) as tmp:
        yield tmp
