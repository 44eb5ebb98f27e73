"""Stage `fit-source`: a dataset's training windows -> a fitted source policy in
$BRIDGER_RUNS/NAME/ (cvae.safetensors, config.json, normalizer.json, manifest.json).

The dataset's domain (stages/domains.py) gives the window (horizons not given: the task's),
the windows' loader and the fit's extra arguments: on a grasp dataset (meta task "grasp") the
window is one step and the CVAE conditions on a PointNet encoding of the cloud, with the grasp
normaliser (stages/grasp.py, pipeline/grasp/model.py). With --image CAMERA the windows'
observations see (pipeline/data/image_windows.py: the dataset's frames/CAMERA.parquet packed
after each state, the image normaliser) and the kind's fit is given `image=` the ImageSpec;
the frames file is an input of the manifest like the table.

A kind is fitted by its record's fit function (pipeline/sources/kinds.py: today only the CVAE,
pipeline/sources/cvae.py's `fit_source_run`); the other kinds need no fit and are named
directly as a source ref ("dapg:PATH", ...). The run is built in a temporary folder and
renamed into place; a run whose manifest matches this config and the dataset's files is
skipped (unless overwrite).
"""
from __future__ import annotations

import math
import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import torch

from pipeline.data.dataset import META_FILE, TABLE_FILE, load_meta
from pipeline.data.steps import DataError
from pipeline.data.windows import WindowSpec
from pipeline.store import device as resolve_device
from pipeline.store import threads as torch_threads
from pipeline.sources.kinds import SOURCE_KINDS, fit_kinds
from stages.common import StageError, atomic_dir, check_out
from stages.configs import FitSourceConfig  # the config, light: the CLI reads its defaults
from stages.domains import domain_of
from pipeline.layout import MANIFEST_FILE, read_json
from pipeline.store import find_dataset, output_lock, runs_dir
from pipeline.manifest import make_manifest, manifest_is_current, write_json

STAGE = "fit-source"
IMAGE_KINDS = ("cvae",)     # kinds whose fit takes windows that see (`image=`)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


@dataclass
class FitSourceResult:
    folder: Path
    skipped: bool                           # the run was current; nothing was done
    figures: dict


def out_folder(cfg: FitSourceConfig, dataset: Path) -> Path:
    """Where `run(cfg)` writes: --out (a name under $BRIDGER_RUNS, or a path), else KIND-DATASET."""
    name = cfg.out or f"{cfg.kind}-{dataset.name}"
    if "/" in name or name.startswith("."):
        return Path(name)
    if not _NAME.match(name):
        raise StageError(f"--out {name!r}: use letters, digits, '.', '_' and '-' (or give a path)")
    return runs_dir() / name


def _check(cfg: FitSourceConfig) -> None:
    kind = SOURCE_KINDS.get(cfg.kind)
    if kind is not None and kind.fit is None:
        raise StageError(f"--kind {cfg.kind}: this source needs no fit; name it directly as the "
                         f"source ({kind.usage!r}) where a source is asked for")
    if kind is None:
        raise StageError(f"--kind {cfg.kind!r}: expected one of {', '.join(fit_kinds())} "
                         f"(no fit needed for {', '.join(k for k in SOURCE_KINDS if k not in fit_kinds())})")
    for name in ("steps", "batch_size", "latent_dim", "hidden", "depth"):
        if getattr(cfg, name) < 1:
            raise StageError(f"--{name.replace('_', '-')} must be at least 1 (got {getattr(cfg, name)})")
    if not (math.isfinite(cfg.lr) and cfg.lr > 0 and math.isfinite(cfg.beta) and cfg.beta >= 0):
        raise StageError(f"need finite --lr > 0 and --beta >= 0 (got {cfg.lr}, {cfg.beta})")
    if not 0 <= cfg.seed <= 2 ** 63 - 1:
        raise StageError(f"--seed {cfg.seed}: must be in [0, {2 ** 63 - 1}]")
    for name in ("windows", "episodes"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise StageError(f"--{name} must be at least 1 (got {getattr(cfg, name)})")
    if cfg.device not in ("auto", "cpu") and not cfg.device.startswith("cuda"):
        raise StageError(f"--device {cfg.device!r}: expected auto, cpu or cuda[:N]")
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise StageError(f"--device {cfg.device}: CUDA is not available here (use cpu or auto)")
    if cfg.threads is not None and cfg.threads < 1:
        raise StageError(f"--threads must be at least 1 (got {cfg.threads})")
    if cfg.image is not None and cfg.kind not in IMAGE_KINDS:
        raise StageError(f"--image {cfg.image}: --kind {cfg.kind} cannot see (only {', '.join(IMAGE_KINDS)})")


def _spec(cfg: FitSourceConfig, meta: dict) -> WindowSpec:
    return domain_of(meta).window(meta.get("task"), (cfg.obs_horizon, cfg.pred_horizon, cfg.action_horizon))


def resolved(cfg: FitSourceConfig, meta: dict, dataset: Path) -> dict:
    """The config the manifest records (horizons filled in; overwrite and device left out,
    since neither changes what is fitted)."""
    spec = _spec(cfg, meta)
    out = asdict(cfg) | asdict(spec) | {"dataset": str(dataset.resolve())}
    for runtime in ("overwrite", "device", "threads"):
        out.pop(runtime)
    if out["image"] is None:
        out.pop("image")        # as every run fitted on the state alone before --image: still current
    return out


def _inputs(cfg: FitSourceConfig, meta: dict, dataset: Path) -> dict:
    """The manifest's inputs: the table and meta.json, and with --image the camera's frames
    (StageError, before anything is written, for a camera the dataset has not)."""
    inputs = {"steps": dataset / TABLE_FILE, "meta": dataset / META_FILE}
    if cfg.image is not None:
        from pipeline.data.extras import frames_path  # noqa: PLC0415
        from pipeline.data.image_windows import image_spec_of  # noqa: PLC0415

        domain = domain_of(meta)
        if domain.source_fit_kwargs(meta):
            raise StageError(f"--image {cfg.image}: a {domain.name} dataset's source has its own observation "
                             f"encoder ({', '.join(domain.source_fit_kwargs(meta))}); fit it without --image")
        try:
            image_spec_of(meta, cfg.image, dataset)
        except DataError as exc:
            raise StageError(f"--image {cfg.image}: {exc}") from None
        frames = frames_path(dataset, cfg.image)
        if not frames.is_file():
            raise StageError(f"--image {cfg.image}: {frames}: missing (meta.json lists camera "
                             f"{cfg.image!r}; re-ingest the dataset with `--camera {cfg.image}`)")
        inputs["frames"] = frames
    return inputs


def run(cfg: FitSourceConfig, progress: Callable[[int, dict], None] | None = None) -> FitSourceResult:
    """Fit the source `cfg.kind` on `cfg.dataset`; `progress(step, row)` follows training."""
    _check(cfg)
    dataset = find_dataset(cfg.dataset)
    try:
        meta = load_meta(dataset)
    except DataError as exc:
        raise StageError(str(exc)) from exc
    final = out_folder(cfg, dataset)
    config = resolved(cfg, meta, dataset)
    inputs = _inputs(cfg, meta, dataset)
    if final.exists() and not cfg.overwrite and manifest_is_current(final, STAGE, config, inputs):
        return FitSourceResult(final, True, _old_figures(final))
    with output_lock(final):     # one writer of `final`, from the first check to the rename
        if final.exists() and not cfg.overwrite and manifest_is_current(final, STAGE, config, inputs):
            return FitSourceResult(final, True, _old_figures(final))     # another writer just made it
        if final.exists() and final.is_dir() and not cfg.overwrite:
            raise StageError(f"{final}: already exists with another config or dataset "
                             f"(pass --overwrite to replace it)")
        check_out(final, cfg.overwrite, STAGE)
        with torch_threads(cfg.threads):
            return _fit(cfg, dataset, meta, final, config, inputs, progress)


def _fit(cfg: FitSourceConfig, dataset: Path, meta: dict, final: Path, config: dict, inputs: dict,
         progress: Callable[[int, dict], None] | None) -> FitSourceResult:
    spec = WindowSpec(config["obs_horizon"], config["pred_horizon"], config["action_horizon"])
    t0 = time.perf_counter()
    domain = domain_of(meta)
    kwargs = dict(domain.source_fit_kwargs(meta))
    try:
        if cfg.image is not None:   # the camera's frames packed into every observation
            from pipeline.data.image_windows import load_image_windows  # noqa: PLC0415

            data, kwargs["image"] = load_image_windows(dataset, spec, cfg.image, windows=cfg.windows,
                                                       episodes=cfg.episodes, seed=cfg.seed)
        else:
            data = domain.load_windows(dataset, meta, spec, windows=cfg.windows, episodes=cfg.episodes,
                                       seed=cfg.seed)
    except (DataError, ValueError) as exc:
        raise StageError(f"{dataset}: {exc}") from exc
    device = resolve_device(cfg.device)
    try:
        save, figures = SOURCE_KINDS[cfg.kind].fitter()(cfg, data, meta, spec, device, progress, **kwargs)
    except ValueError as exc:       # the model's config refuses the data (a crop larger than the frames, ...)
        raise StageError(f"--kind {cfg.kind}: {exc}") from None
    with atomic_dir(final, overwrite=cfg.overwrite, kinds=STAGE) as tmp:
        save(tmp)
        figures["wall_s"] = time.perf_counter() - t0
        manifest = make_manifest(STAGE, config, inputs=inputs, figures=figures, wall_s=figures["wall_s"])
        write_json(tmp / MANIFEST_FILE, manifest)
    return FitSourceResult(final, False, figures)


def _old_figures(folder: Path) -> dict:
    try:
        return read_json(folder / MANIFEST_FILE).get("figures", {})
    except (OSError, UnicodeDecodeError, ValueError):
        return {}
