"""Stages behind `bridger datasets` and `bridger view`: list, show, verify, locate."""
from __future__ import annotations

import os
from pathlib import Path

from pipeline.data.dataset import MCAP_FILE, load_meta, verify_dataset
from pipeline.data.steps import DataError
from stages.common import StageError
from pipeline.store import find_dataset, datasets_dir, runs_dir


dataset_folder = find_dataset


def _size_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())      # frames/ included


def list_datasets() -> list[dict]:
    """One summary row per dataset folder under datasets_dir() (temporary folders skipped)."""
    root = datasets_dir()
    rows = []
    for folder in sorted(root.iterdir()) if root.is_dir() else []:
        if folder.name.startswith(".") or not (folder / "meta.json").is_file():
            continue
        try:       # one broken dataset is a row saying why, never the end of the listing
            meta = load_meta(folder)
            rows.append({"name": folder.name, "env_id": meta.get("env_id"),
                         "episodes": meta.get("num_episodes"), "steps": meta.get("num_steps"),
                         "size_bytes": _size_bytes(folder),
                         "source": (meta.get("provenance") or {}).get("source")})
        except DataError as exc:
            rows.append({"name": folder.name, "error": f"broken: {exc}"})
        except (OSError, ValueError, TypeError, AttributeError, KeyError) as exc:
            rows.append({"name": folder.name, "error": f"broken: {folder}: {type(exc).__name__}: {exc}"})
    return rows


def show(name: str) -> dict:
    try:
        return load_meta(dataset_folder(name))
    except DataError as exc:
        raise StageError(str(exc)) from exc


def verify(name: str) -> list[str]:
    """Differences between the MCAP, the Parquet table and meta.json (empty when they agree)."""
    try:
        return verify_dataset(dataset_folder(name))
    except DataError as exc:
        raise StageError(str(exc)) from exc


def view_target(target: str, raw: bool = False) -> Path:
    """The file `bridger view TARGET` opens: an .mcap/.rrd path; a run or output folder (a
    path, or a name under BRIDGER_RUNS) holding a Rerun recording (its rollouts.rrd or
    toy.rrd or grasps.rrd, else the first .rrd below it); or, for a dataset, its plotted
    recording (dataset_view: made once into $BRIDGER_RUNS/.views/NAME.rrd, again when the
    dataset changes), or with `raw` its episodes.mcap."""
    path = Path(target)
    if path.suffix in (".mcap", ".rrd"):
        if not path.is_file():
            raise StageError(f"{path}: no such file")
        return path
    for folder in (path, runs_dir() / target):
        if folder.is_dir() and not (folder / MCAP_FILE).is_file():
            recordings = [folder / n for n in ("rollouts.rrd", "toy.rrd", "grasps.rrd", "eval/rollouts.rrd",
                                               "eval/grasps.rrd")]
            found = [r for r in recordings if r.is_file()] or sorted(folder.rglob("*.rrd"))
            if found:
                return found[0]
            raise StageError(f"{folder}: no Rerun recording (.rrd) in this folder "
                             f"(evaluate with --rerun to make one)")
    folder = dataset_folder(target)
    return folder / MCAP_FILE if raw else dataset_view(folder)


def dataset_view(folder: Path) -> Path:
    """The dataset's plotted recording, rebuilt when older than its table or meta.json."""
    from pipeline.data.dataset_view import write_dataset_view  # noqa: PLC0415  (rerun: on use)

    out = runs_dir() / ".views" / f"{folder.name}.rrd"
    newest = max((folder / f).stat().st_mtime_ns for f in ("steps.parquet", "meta.json", MCAP_FILE))
    if out.is_file() and out.stat().st_mtime_ns >= newest:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        write_dataset_view(folder, tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
