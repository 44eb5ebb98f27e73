"""Stage `export`: a dataset -> another format's folder. `lerobot`: a LeRobot v3.0 dataset
(pipeline/data/lerobot.py), which `bridger ingest lerobot:DIR` reads back exactly.

The folder is built under a temporary name beside DIR and renamed into place when complete;
an existing DIR is refused without --overwrite, and --overwrite replaces only an earlier
LeRobot folder (one with meta/info.json) or an empty folder, never anything else.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.data.dataset import MCAP_FILE, META_FILE, TABLE_FILE, attach_extras, load_checked_steps, load_meta
from pipeline.data.lerobot import (DEFAULT_DATA_FILE_SIZE_IN_MB, INFO_PATH, SIDECAR_PATH,
                                   LeRobotExport, write_lerobot)
from pipeline.data.mcap_io import read_episode_seeds
from pipeline.data.steps import DataError
from pipeline.manifest import make_manifest, sha256_file
from pipeline.store import find_dataset, output_lock
from stages.common import StageError, atomic_dir
from stages.configs import ExportConfig  # the config, light: the CLI reads its defaults

FORMATS = ("lerobot",)


def _check_out(out: Path, overwrite: bool) -> None:
    if not out.exists():
        return
    if not overwrite:
        raise StageError(f"{out}: already exists (pass --overwrite to replace it)")
    if not out.is_dir():
        raise StageError(f"{out}: is a file; --overwrite replaces only a LeRobot dataset folder")
    if any(out.iterdir()) and not (out / INFO_PATH).is_file():
        raise StageError(f"{out}: is a folder that is not a LeRobot dataset (no {INFO_PATH}); "
                         "--overwrite replaces only a LeRobot dataset folder or an empty one")


def _check_meta(meta: dict, path: Path) -> None:
    """The meta.json fields an export copies into info.json and meta/bridger.json, checked for
    their types, so a damaged meta.json is one error naming it (not a traceback) and an export
    never writes a folder that `ingest lerobot:` refuses."""
    def bad(key: str, want: str) -> StageError:
        return StageError(f"{path}: {key} is {meta.get(key)!r}; expected {want}")

    fps = meta.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)):
        raise bad("fps", "a number")
    for key in ("name", "env_id", "task"):
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise bad(key, "a string or null")
    for key, dim in (("obs_names", "obs_dim"), ("action_names", "action_dim")):
        names = meta.get(key)
        if names is not None and not (isinstance(names, list) and all(isinstance(n, str) for n in names)
                                      and len(names) == meta[dim]):
            raise bad(key, f"a list of {meta[dim]} strings ({dim}) or null")
    if meta.get("success_labels") is not None and not isinstance(meta["success_labels"], bool):
        raise bad("success_labels", "true, false or null")
    cameras = meta.get("cameras")
    if cameras is not None and not (isinstance(cameras, dict) and all(isinstance(v, dict) for v in cameras.values())):
        raise bad("cameras", "an object of camera name: {height, width, ...}")
    if meta.get("provenance") is not None and not isinstance(meta["provenance"], dict):
        raise bad("provenance", "an object")


def run(cfg: ExportConfig) -> Path:
    """Export dataset `cfg.dataset` to `cfg.out`; return the folder written."""
    if cfg.format not in FORMATS:
        raise StageError(f"export format {cfg.format!r}: expected one of {', '.join(FORMATS)}")
    size = cfg.data_files_size_in_mb
    if isinstance(size, bool) or not isinstance(size, (int, float)) or not (math.isfinite(size) and size > 0):
        raise StageError(f"--data-file-size-mb {size}: must be a finite number > 0")
    t0 = time.perf_counter()
    try:
        folder = find_dataset(cfg.dataset)
        meta = load_meta(folder)
        _check_meta(meta, folder / META_FILE)
        steps = load_checked_steps(folder, meta)
        steps.seeds = read_episode_seeds(folder / MCAP_FILE)
        attach_extras(folder, meta, steps)
    except DataError as exc:
        raise StageError(str(exc)) from exc
    out = Path(cfg.out).expanduser()
    _check_out(out, cfg.overwrite)
    inputs = {TABLE_FILE: folder / TABLE_FILE, META_FILE: folder / META_FILE,
              MCAP_FILE: folder / MCAP_FILE}
    inputs.update({str(p.relative_to(folder)): p for p in sorted(folder.glob("initial_states.parquet"))
                   + sorted(folder.glob("frames/*.parquet"))})
    with output_lock(out):
        _check_out(out, cfg.overwrite)
        try:
            with atomic_dir(out, overwrite=cfg.overwrite) as tmp:
                spec = LeRobotExport.of_dataset(meta, steps.seeds, cfg.task_text, cfg.robot_type,
                                                cfg.data_files_size_in_mb,
                                                {k: sha256_file(p) for k, p in inputs.items()},
                                                initial_states=steps.initial_states)
                write_lerobot(tmp, steps, spec)
                _add_manifest(tmp, cfg, inputs, meta, t0)
        except DataError as exc:
            raise StageError(str(exc)) from exc
    return out


def _add_manifest(tmp: Path, cfg: ExportConfig, inputs: dict, meta: dict, t0: float) -> None:
    """The export's manifest goes into meta/bridger.json (a LeRobot folder has no
    manifest.json of its own, and nothing else in it is ours)."""
    path = tmp / SIDECAR_PATH
    side = json.loads(path.read_text())
    side["manifest"] = make_manifest("export", asdict(cfg), inputs=inputs,
                                     wall_s=time.perf_counter() - t0,
                                     figures={"num_episodes": meta["num_episodes"],
                                              "num_steps": meta["num_steps"]})
    path.write_text(json.dumps(side, indent=4, default=str, allow_nan=False) + "\n")
