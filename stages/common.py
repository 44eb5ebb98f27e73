"""What every stage shares: StageError and atomic output folders. Where datasets and runs
live is pipeline/store.py; manifests are pipeline/manifest.py.

A stage reads artifacts from disk and writes artifacts to disk. Its output folder is built
under a temporary name beside the final one and renamed into place only when complete, so
an interrupted stage leaves nothing half-written.
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterable, Iterator

from pipeline.atomic import atomic_dir as _atomic_dir
from pipeline.atomic import check_replaceable
from pipeline.errors import UserError


class StageError(UserError):
    """A user-facing error a stage raises: bad input or options (pipeline.errors.UserError;
    the CLI prints it and exits with code 2, without a traceback)."""


def _exists(p: Path) -> StageError:
    return StageError(f"{p}: already exists (pass --overwrite to replace it)")


def check_out(final: str | Path, overwrite: bool, kinds: str | Iterable[str] | None = None) -> None:
    """Fail before any work when `final` may not be written: it exists and not `overwrite`,
    or it is not an earlier output of `kinds` (pipeline.atomic.check_replaceable)."""
    check_replaceable(final, overwrite, kinds, _exists)


@contextlib.contextmanager
def atomic_dir(final: str | Path, overwrite: bool = False,
               kinds: str | Iterable[str] | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside `final`; rename it to `final` when the block succeeds.

    On any exception the temporary folder is removed and `final` is untouched. With
    `kinds`, --overwrite replaces only an earlier output of those stages (its manifest.json)
    or an empty folder; a file, a dataset or a user's folder is never replaced.
    """
    with _atomic_dir(final, overwrite, _exists, kinds) as tmp:
        yield tmp


def with_threads(cfg, fn):
    """fn(device) with torch's intra-op threads at cfg.torch_threads (an evaluation config), by
    default one on CPU: the batches are small, and on a loaded machine OpenMP's barriers make a
    2-thread LayerNorm of a (3, 32) tensor take ~17 ms instead of ~7 us."""
    from pipeline.store import device as resolve_device  # noqa: PLC0415
    from pipeline.store import threads as torch_threads  # noqa: PLC0415

    device = resolve_device(cfg.device)
    with torch_threads(cfg.torch_threads or (1 if device.type == "cpu" else None)):
        return fn(device)


def check_train_seeds(seeds: tuple[int, ...]) -> tuple[int, ...]:
    """`--train-seeds`: at least one, distinct, each a valid torch seed; returned as given."""
    seeds = tuple(seeds)
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0 or max(seeds) > 2 ** 63 - 1:
        raise StageError(f"--train-seeds {','.join(map(str, seeds))}: expected distinct seeds in [0, {2 ** 63 - 1}]")
    return seeds
