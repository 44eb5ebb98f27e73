"""Stage `toy`: the 2D synthetic design study of paper §IV-B (Figs. 3–6).

For every (target, source, interpolant, gamma scale d, seed) one BRIDGeR model is trained
(and one DDIM model per (target, seed), from Gaussian noise, on the same MLP); each model
is then sampled at every K in `steps`, each K from its own seeded generator (nothing is
shared between the K of one model but the trained weights and the source sample set).
Every generated set is scored by its exact EMD to a fresh draw of the true target, next to
the EMD of the source itself.

Outputs, under `out/` (written atomically):
    metrics.parquet      one row per (model, K): target, source, method, interpolant,
                         gamma_scale, eps_scale, steps, seed, emd_source, emd_generated, …
    fig3_sources_{target}.png       intermediate distributions, one row per source (+ DDIM)
    fig4_emd_{target}.png           generated EMD vs source EMD
    fig5_interpolants_{target}.png  intermediate distributions, one row per interpolant
    fig6_gamma_{target}.png         intermediate distributions, one row per d
    fig_steps_{target}.png          final samples at every K, one row per source (+ DDIM)
    toy.rrd              every intermediate sample set as Points2D on the `diffusion_step`
                         timeline, at toy/{target}/{source}/{interpolant}/d{d}/K{K}/seed{seed}/samples
                         (DDIM: toy/{target}/ddim/K{K}/seed{seed}/samples), and the target
                         samples (static) at toy/{target}/target/seed{seed}
    summary.md           mean generated EMD per source sorted by source EMD, the Spearman
                         rank correlation of the two, and what that says
    manifest.json        config, versions, wall time, headline figures
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import polars as pl
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pipeline import viz
from pipeline.bridge.losses import VELOCITIES
from pipeline.bridge.policy import SAMPLERS, PolicyConfig
from pipeline.bridge.schedules import INTERPOLANTS
from pipeline.manifest import make_manifest, write_json
from pipeline.metrics import emd
from pipeline.toy import SOURCES, TARGETS, sample_target
from pipeline.toy_study import (DDIM_MAX_STEPS, SCHEMA, ModelResult, derive_seed, model_specs, nearest,
                                seeded_generator, summarize, target_entity_path, toy_blueprint, train_and_evaluate,
                                write_figures)
from pipeline.parallel import default_workers
from pipeline.store import output_lock, threads
from stages.common import StageError, atomic_dir, check_out
from stages.workflow import Workflow, current

STAGE = "toy"
PRESETS = {
    # The defaults: one target, every source, both interpolants, three d — a few minutes.
    "quick": dict(targets=("ring",), sources=SOURCES, interpolants=INTERPOLANTS, gamma_scales=(0.03, 0.3, 3.0),
                  steps=(1, 2, 5, 10, 20, 40, 80), seeds=(0,), train_steps=1500, n_samples=1000),
    # The full grid of the paper's study.
    "paper": dict(targets=TARGETS, sources=SOURCES, interpolants=INTERPOLANTS, gamma_scales=(0.03, 0.3, 3.0),
                  steps=(1, 2, 5, 10, 20, 40, 80), seeds=(0, 1, 2), train_steps=4000, n_samples=1000),
}
PRESET_KEYS = tuple(PRESETS["quick"])
CONSOLE = Console(stderr=True)


@dataclass
class ToyConfig:
    out: str = "runs/toy"
    preset: str = "quick"
    targets: tuple[str, ...] = PRESETS["quick"]["targets"]
    sources: tuple[str, ...] = PRESETS["quick"]["sources"]
    interpolants: tuple[str, ...] = PRESETS["quick"]["interpolants"]
    gamma_scales: tuple[float, ...] = PRESETS["quick"]["gamma_scales"]
    eps_scale: float = 1.0
    steps: tuple[int, ...] = PRESETS["quick"]["steps"]
    seeds: tuple[int, ...] = PRESETS["quick"]["seeds"]
    train_steps: int = PRESETS["quick"]["train_steps"]
    n_samples: int = PRESETS["quick"]["n_samples"]
    ddim: bool = True
    sampler: str = PolicyConfig.sampler
    velocity: str = PolicyConfig.velocity
    score: bool | None = None    # train BRIDGeR's score head (None: policy.default_score)
    coupling: str = "independent"  # BRIDGeR's training pairs: independent | ot (pipeline/bridge/couplings.py)
    fig_steps: int = 10          # K of the runs drawn in Figs. 3, 5, 6 (nearest K in `steps`)
    hidden: int = 128
    depth: int = 3
    fourier_scale: float = 0.0   # σ of the MLP's 64 random Fourier features of the point (0: none)
    batch_size: int = 256
    lr: float = 1e-3
    threads: int = 1             # torch CPU threads per model; a small MLP trains fastest on one
    workers: int = 0             # models trained in parallel processes (0: one per CPU core)
    overwrite: bool = False

    @classmethod
    def from_preset(cls, preset: str = "quick", **options) -> "ToyConfig":
        """The preset's grid, with every option that is not None overriding it."""
        if preset not in PRESETS:
            raise StageError(f"--preset: unknown {preset!r}; expected one of {', '.join(PRESETS)}")
        values = {**PRESETS[preset], **{k: v for k, v in options.items() if v is not None}}
        return cls(preset=preset, **values)

    def resolved(self) -> dict:
        """What determines the outputs (the manifest's config): everything but out, overwrite
        and workers (results do not depend on how many models train at once)."""
        d = dataclasses.asdict(self)
        for k in ("out", "overwrite", "workers"):
            d.pop(k)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


TOY_COUPLINGS = ("independent", "ot")   # posterior needs a CVAE source: not in the 2D study


def _bad(option: str, value, accepted: str) -> StageError:
    return StageError(f"{option}: {value!r} is not valid; accepted: {accepted}")


def _distinct(option: str, values, ok, accepted: str) -> None:
    """A non-empty comma list of distinct values, each `ok`."""
    if not values:
        raise _bad(option, "", f"a comma list of {accepted}")
    for v in values:
        if not ok(v):
            raise _bad(option, v, accepted)
    if len(set(values)) != len(values):
        raise StageError(f"{option}: repeated values in {','.join(map(str, values))}")


def validate(cfg: ToyConfig) -> list[str]:
    """Raise StageError on a bad option (before any work); return notes on skipped cells."""
    for option, values, allowed in (("--targets", cfg.targets, TARGETS), ("--sources", cfg.sources, SOURCES),
                                    ("--interpolants", cfg.interpolants, INTERPOLANTS)):
        _distinct(option, values, allowed.__contains__, ", ".join(allowed))
    if cfg.sampler not in SAMPLERS:
        raise _bad("--sampler", cfg.sampler, ", ".join(SAMPLERS))
    if cfg.coupling not in TOY_COUPLINGS:
        raise _bad("--coupling", cfg.coupling, ", ".join(TOY_COUPLINGS))
    if cfg.velocity not in VELOCITIES or (cfg.velocity == "standard" and cfg.sampler == "jump"):
        raise _bad("--velocity", cfg.velocity, ", ".join(v for v in VELOCITIES
                                                         if v != "standard" or cfg.sampler != "jump"))
    _distinct("--gamma-scales", cfg.gamma_scales,
              lambda d: isinstance(d, (int, float)) and math.isfinite(d) and d > 0, "numbers d > 0")
    if not (math.isfinite(cfg.eps_scale) and cfg.eps_scale >= 0):
        raise _bad("--eps-scale", cfg.eps_scale, "a number c >= 0")
    _distinct("--steps", cfg.steps, lambda k: isinstance(k, int) and k >= 1, "integers K >= 1")
    _distinct("--seeds", cfg.seeds, lambda v: isinstance(v, int) and v >= 0, "distinct integers >= 0")
    for option, value, lo in (("--train-steps", cfg.train_steps, 1), ("--n-samples", cfg.n_samples, 2),
                              ("--hidden", cfg.hidden, 1), ("--batch-size", cfg.batch_size, 1),
                              ("--threads", cfg.threads, 1), ("--fig-steps", cfg.fig_steps, 1),
                              ("--depth", cfg.depth, 0), ("--workers", cfg.workers, 0)):
        if not (isinstance(value, int) and value >= lo):
            raise _bad(option, value, f"an integer >= {lo}")
    if not (cfg.lr > 0):
        raise _bad("--lr", cfg.lr, "a number > 0")
    if not (isinstance(cfg.fourier_scale, (int, float)) and math.isfinite(cfg.fourier_scale) and cfg.fourier_scale >= 0):
        raise _bad("--fourier-scale", cfg.fourier_scale, "a number σ >= 0 (0: no Fourier features)")
    notes = []
    if cfg.ddim:
        skipped = [k for k in cfg.steps if k > DDIM_MAX_STEPS]
        if skipped:
            notes.append(f"DDIM skipped at K = {', '.join(map(str, skipped))} (DDIM takes at most "
                         f"{DDIM_MAX_STEPS} inference steps, the number of DDPM training timesteps)")
    return notes


# --- the stage -----------------------------------------------------------------------------

def run(cfg: ToyConfig) -> Path:
    """Run the study into `cfg.out` (atomically); returns the output folder."""
    notes = validate(cfg)
    out = Path(cfg.out)
    config = cfg.resolved()
    with output_lock(out):              # one writer of `out`, from the first check to the rename
        if current(out, STAGE, config, overwrite=cfg.overwrite):
            CONSOLE.print(f"[green]{out}: up to date[/] (same config; pass --overwrite to rerun)")
            return out
        check_out(out, cfg.overwrite, STAGE)
        return _run(cfg, out, config, notes)


def _run(cfg: ToyConfig, out: Path, config: dict, notes: list[str]) -> Path:
    t_start = time.perf_counter()
    with atomic_dir(out, cfg.overwrite, kinds=STAGE) as tmp:
        with threads(cfg.threads):
            results, references, floors, rrd_info = _run_models(cfg, tmp)
        rows = []
        for r in results:
            for row in r.rows:
                row["emd_floor"] = floors[(row["target"], row["seed"])]
                rows.append(row)
        df = pl.DataFrame(rows, schema=SCHEMA).sort(
            "target", "seed", "method", "source", "interpolant", "gamma_scale", "steps", nulls_last=False)
        df.write_parquet(tmp / "metrics.parquet")
        figures = write_figures(cfg, tmp, results, references, df)
        summary, headline = summarize(cfg, df, notes)
        (tmp / "summary.md").write_text(summary + "\n")
        wall = time.perf_counter() - t_start
        headline["wall_s"] = wall
        headline["train_s"] = sum(r.train_s for r in results)
        headline["models"] = len(results)
        manifest = make_manifest(STAGE, config, figures=headline, wall_s=wall)
        manifest["notes"] = notes
        manifest["rrd"] = rrd_info
        manifest["execution"] = {"workers": n_workers(cfg, len(results)), "threads": cfg.threads}
        write_json(tmp / "manifest.json", manifest)
    CONSOLE.print(f"toy: {len(results)} models, {df.height} rows in {wall:.0f} s → {out}")
    return out


def n_workers(cfg: ToyConfig, n_models: int) -> int:
    w = cfg.workers or default_workers(cfg.threads)
    return max(1, min(w, n_models))


def _toy_job(cfg: ToyConfig, spec, reference, progress) -> ModelResult:
    """One model trained and sampled, in a worker process (pipeline.parallel)."""
    return train_and_evaluate(cfg, spec, reference)


def _run_models(cfg: ToyConfig, tmp: Path):
    specs = model_specs(cfg)
    references, floors = {}, {}
    for seed in cfg.seeds:
        for target in cfg.targets:
            references[(target, seed)] = sample_target(target, cfg.n_samples, seeded_generator("reference", seed, target))
            floors[(target, seed)] = emd(sample_target(target, cfg.n_samples, seeded_generator("floor", seed, target)),
                                         references[(target, seed)])
    rec = viz.new_recording("bridger_toy", tmp / "toy.rrd", recording_id=f"toy-{derive_seed(cfg.resolved())}")
    rec.send_blueprint(toy_blueprint(specs, cfg.steps))
    viz.log_text(rec, "toy/config", "```\n" + "\n".join(f"{k}: {v}" for k, v in cfg.resolved().items()) + "\n```")
    for (target, seed), pts in references.items():
        # a copy: Rerun holds the logged array's memory until it writes the chunk, and sending
        # `pts` to a worker moves its storage to shared memory (torch's pickling), freeing the
        # old one: the recorded target came out with garbage in its first points
        viz.log_static_points_2d(rec, target_entity_path(target, seed), pts.clone(), colors=[220, 60, 60])
    K_fig = nearest(cfg.steps, cfg.fig_steps)
    results, n_logged = [], 0
    workers = n_workers(cfg, len(specs))

    def record(res: ModelResult) -> None:
        nonlocal n_logged
        spec = res.spec
        for K, frames in res.frames.items():
            path = spec.entity_path(K)
            for k, (_, pts) in enumerate(frames):
                viz.log_points_2d(rec, path, k, pts, colors=[70, 150, 230])   # blue over the red target
            n_logged += 1
        # keep only what the figures need (the figure K, and the final set of every K) in memory
        res.finals = {K: frames[-1][1] for K, frames in res.frames.items()}
        res.frames = {K_fig: res.frames[K_fig]} if K_fig in res.frames else {}
        results.append(res)

    bars = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=CONSOLE, transient=False)
    flow = Workflow(workers=workers, threads=cfg.threads)
    labels = [f"{i} {spec.label}" for i, spec in enumerate(specs)]     # unique, whatever the d's labels
    arrived: dict[str, ModelResult] = {}
    try:
        with bars:
            overall = bars.add_task(f"models trained and evaluated ({workers} worker{'s' * (workers > 1)})",
                                    total=len(specs))
            job = _toy_job
            if workers == 1:        # here, one model at a time: a bar of each training, with its loss
                inner = bars.add_task("", total=cfg.train_steps)

                def here(cfg: ToyConfig, spec, reference, progress) -> ModelResult:
                    bars.reset(inner, total=cfg.train_steps, description=f"  train {spec.label}")

                    def on_log(step: int, row: dict) -> None:
                        bars.update(inner, completed=step + 1,
                                    description=f"  train {spec.label}  loss {row['loss']:.3f}")
                    return train_and_evaluate(cfg, spec, reference, on_log)
                job = here

            def on_result(label: str, res: ModelResult) -> None:
                # recorded in the specs' order, whichever worker finishes first: the recording's
                # order does not depend on it
                arrived[label] = res
                while len(results) < len(labels) and labels[len(results)] in arrived:
                    res = arrived.pop(labels[len(results)])
                    record(res)             # appends to results
                    if workers == 1:
                        bars.advance(overall)
                    else:
                        bars.update(overall, advance=1, description=(
                            f"models trained and evaluated ({workers} workers); last: {res.spec.label}, "
                            f"loss {res.final_loss:.3f}"))

            flow.run([flow.job(label, job, cfg, spec, references[(spec.target, spec.seed)])
                      for label, spec in zip(labels, specs)], wall=lambda res: res.train_s, on_result=on_result)
    finally:
        viz.close_recording(rec)
    return results, references, floors, {"path": "toy.rrd", "timeline": viz.DIFFUSION_TIMELINE,
                                          "trajectories": n_logged}
