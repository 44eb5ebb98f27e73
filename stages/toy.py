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
import os
import time
from concurrent.futures import ProcessPoolExecutor
import multiprocessing
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pipeline import viz
from pipeline.bridge.ddim import DDIMConfig
from pipeline.bridge.losses import VELOCITIES
from pipeline.bridge.policy import SAMPLERS, Policy, PolicyConfig
from pipeline.bridge.schedules import INTERPOLANTS, Interpolant
from pipeline.metrics import emd, spearman
from pipeline.nets import build_net
from pipeline.toy import SOURCES, TARGETS, as_actions, as_points, sample_source, sample_target
from pipeline.training import TrainConfig, train
from stages.common import StageError, atomic_dir, make_manifest, manifest_is_current, write_json

STAGE = "toy"
DDIM_MAX_STEPS = DDIMConfig().train_steps  # DDIM can take at most this many inference steps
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
    fig_steps: int = 10          # K of the runs drawn in Figs. 3, 5, 6 (nearest K in `steps`)
    hidden: int = 128
    depth: int = 3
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


def _bad(option: str, value, accepted: str) -> StageError:
    return StageError(f"{option}: {value!r} is not valid; accepted: {accepted}")


def validate(cfg: ToyConfig) -> list[str]:
    """Raise StageError on a bad option (before any work); return notes on skipped cells."""
    def check_names(option: str, values, allowed):
        if not values:
            raise _bad(option, "", f"a comma list of {', '.join(allowed)}")
        for v in values:
            if v not in allowed:
                raise _bad(option, v, ", ".join(allowed))
        if len(set(values)) != len(values):
            raise StageError(f"{option}: repeated values in {','.join(map(str, values))}")

    check_names("--targets", cfg.targets, TARGETS)
    check_names("--sources", cfg.sources, SOURCES)
    check_names("--interpolants", cfg.interpolants, INTERPOLANTS)
    if cfg.sampler not in SAMPLERS:
        raise _bad("--sampler", cfg.sampler, ", ".join(SAMPLERS))
    if cfg.velocity not in VELOCITIES or (cfg.velocity == "standard" and cfg.sampler == "jump"):
        raise _bad("--velocity", cfg.velocity, ", ".join(v for v in VELOCITIES
                                                         if v != "standard" or cfg.sampler != "jump"))
    if not cfg.gamma_scales:
        raise _bad("--gamma-scales", "", "a comma list of numbers d > 0")
    for d in cfg.gamma_scales:
        if not (isinstance(d, (int, float)) and math.isfinite(d) and d > 0):
            raise _bad("--gamma-scales", d, "numbers d > 0")
    if len(set(cfg.gamma_scales)) != len(cfg.gamma_scales):
        raise StageError("--gamma-scales: repeated values")
    if not (math.isfinite(cfg.eps_scale) and cfg.eps_scale >= 0):
        raise _bad("--eps-scale", cfg.eps_scale, "a number c >= 0")
    if not cfg.steps:
        raise _bad("--steps", "", "a comma list of integers K >= 1")
    for k in cfg.steps:
        if not (isinstance(k, int) and k >= 1):
            raise _bad("--steps", k, "integers K >= 1")
    if len(set(cfg.steps)) != len(cfg.steps):
        raise StageError("--steps: repeated values")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds) or any(s < 0 for s in cfg.seeds):
        raise _bad("--seeds", ",".join(map(str, cfg.seeds)), "distinct integers >= 0")
    for option, value, lo in (("--train-steps", cfg.train_steps, 1), ("--n-samples", cfg.n_samples, 2),
                              ("--hidden", cfg.hidden, 1), ("--batch-size", cfg.batch_size, 1),
                              ("--threads", cfg.threads, 1), ("--fig-steps", cfg.fig_steps, 1),
                              ("--depth", cfg.depth, 0), ("--workers", cfg.workers, 0)):
        if not (isinstance(value, int) and value >= lo):
            raise _bad(option, value, f"an integer >= {lo}")
    if not (cfg.lr > 0):
        raise _bad("--lr", cfg.lr, "a number > 0")
    notes = []
    if cfg.ddim:
        skipped = [k for k in cfg.steps if k > DDIM_MAX_STEPS]
        if skipped:
            notes.append(f"DDIM skipped at K = {', '.join(map(str, skipped))} (DDIM takes at most "
                         f"{DDIM_MAX_STEPS} inference steps, the number of DDPM training timesteps)")
    return notes


# --- seeds -------------------------------------------------------------------------------

def derive_seed(*parts) -> int:
    """A 31-bit seed from the parts' text, stable across processes and runs (unlike hash())."""
    return zlib.crc32("/".join(str(p) for p in parts).encode()) & 0x7FFFFFFF


def _gen(*parts) -> torch.Generator:
    return torch.Generator().manual_seed(derive_seed(*parts))


def d_label(d: float) -> str:
    return f"{d:g}"


def entity_path(target: str, source: str, interpolant: str | None, d: float | None, steps: int, seed: int) -> str:
    """Rerun entity of one generated trajectory (interpolant None: the DDIM baseline)."""
    if interpolant is None:
        return f"toy/{target}/ddim/K{steps}/seed{seed}/samples"
    return f"toy/{target}/{source}/{interpolant}/d{d_label(d)}/K{steps}/seed{seed}/samples"


def target_entity_path(target: str, seed: int) -> str:
    return f"toy/{target}/target/seed{seed}"


# --- one model -----------------------------------------------------------------------------

@dataclass
class ModelSpec:
    target: str
    source: str            # "gaussian" for DDIM
    method: str            # "bridger" | "ddim"
    interpolant: str | None
    gamma_scale: float | None
    seed: int

    @property
    def label(self) -> str:
        if self.method == "ddim":
            return f"{self.target}/ddim/seed{self.seed}"
        return f"{self.target}/{self.source}/{self.interpolant}/d{d_label(self.gamma_scale)}/seed{self.seed}"


@dataclass
class ModelResult:
    spec: ModelSpec
    rows: list[dict] = field(default_factory=list)
    frames: dict[int, list[tuple[float, np.ndarray]]] = field(default_factory=dict)   # K -> [(t_k, a_k)]
    finals: dict[int, np.ndarray] = field(default_factory=dict)                       # K -> a_K
    train_s: float = 0.0
    final_loss: float = math.nan


def model_specs(cfg: ToyConfig) -> list[ModelSpec]:
    specs = []
    for seed in cfg.seeds:
        for target in cfg.targets:
            if cfg.ddim:
                specs.append(ModelSpec(target, "gaussian", "ddim", None, None, seed))
            for source in cfg.sources:
                for interp in cfg.interpolants:
                    for d in cfg.gamma_scales:
                        specs.append(ModelSpec(target, source, "bridger", interp, float(d), seed))
    return specs


def _policy_config(cfg: ToyConfig, spec: ModelSpec) -> PolicyConfig:
    if spec.method == "ddim":
        return PolicyConfig(method="ddim")
    interp = Interpolant(kind=spec.interpolant, power=3, gamma_scale=spec.gamma_scale, eps_scale=cfg.eps_scale)
    return PolicyConfig(method="bridger", interpolant=interp, velocity=cfg.velocity, sampler=cfg.sampler,
                        score=cfg.score)


def train_and_evaluate(cfg: ToyConfig, spec: ModelSpec, reference: torch.Tensor, on_log=None) -> ModelResult:
    """Train one model, sample it at every K of cfg.steps, score each set against `reference`."""
    pcfg = _policy_config(cfg, spec)
    train_seed = derive_seed("train", spec.seed, spec.target, spec.method, spec.source, spec.interpolant,
                             spec.gamma_scale, cfg.train_steps, cfg.hidden, cfg.depth)
    torch.manual_seed(train_seed)
    net = build_net("mlp", action_dim=2, horizon=1, cond_dim=0, hidden=cfg.hidden, depth=cfg.depth, heads=pcfg.heads)
    policy = Policy(pcfg, net)
    target, source, uses_source = spec.target, spec.source, pcfg.uses_source

    def batch_fn(batch_size: int, generator: torch.Generator):
        a1 = as_actions(sample_target(target, batch_size, generator))
        a0 = as_actions(sample_source(source, target, batch_size, generator)) if uses_source else None
        return a1, None, a0

    tcfg = TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, lr=cfg.lr,
                       warmup_steps=min(100, max(1, cfg.train_steps // 10)), ema=True, seed=train_seed)
    t0 = time.perf_counter()
    result = train(policy, batch_fn, tcfg, on_log=on_log)
    out = ModelResult(spec, train_s=time.perf_counter() - t0,
                      final_loss=float(result.history[-1]["loss"]) if result.history else math.nan)

    # The source sample set: the same for every K (and for every interpolant and d of this
    # source); DDIM starts from the same N(0, I) draw as the Gaussian source.
    a0 = as_actions(sample_source(source, target, cfg.n_samples, _gen("source", spec.seed, target, source)))
    emd_source = emd(as_points(a0), reference)
    for K in cfg.steps:
        if spec.method == "ddim" and K > DDIM_MAX_STEPS:
            continue
        frames: list[tuple[float, np.ndarray]] = []

        def keep(k: int, t: float, a: torch.Tensor) -> None:
            frames.append((float(t), as_points(a).detach().cpu().numpy().copy()))

        gen = _gen("sample", spec.seed, target, spec.method, source, spec.interpolant, spec.gamma_scale, K)
        a1 = policy.sample(None, a0.clone(), K, generator=gen, callback=keep, net=result.ema_net)
        out.frames[K] = frames
        out.rows.append(dict(
            target=target, source=source, method=spec.method, interpolant=spec.interpolant,
            gamma_scale=spec.gamma_scale, eps_scale=cfg.eps_scale if spec.method == "bridger" else None,
            sampler=cfg.sampler if spec.method == "bridger" else "ddim", steps=K, seed=spec.seed,
            train_steps=cfg.train_steps, n_samples=cfg.n_samples, final_loss=out.final_loss,
            emd_source=emd_source, emd_generated=emd(as_points(a1), reference)))
    return out


# --- figures and summary -------------------------------------------------------------------

def _pick(values, preferred):
    return preferred if preferred in values else values[len(values) // 2]


def _nearest(values, k):
    return min(values, key=lambda v: (abs(v - k), v))


def _frame_subset(frames, n_cols: int = 6):
    idx = sorted(set(np.linspace(0, len(frames) - 1, min(len(frames), n_cols)).round().astype(int).tolist()))
    return [frames[i] for i in idx]


def write_figures(cfg: ToyConfig, out: Path, results: list[ModelResult], targets_pts: dict,
                  df: pl.DataFrame) -> list[str]:
    K = _nearest(cfg.steps, cfg.fig_steps)
    seed = cfg.seeds[0]
    interp = _pick(list(cfg.interpolants), "power")
    d = _pick([float(x) for x in cfg.gamma_scales], 0.3)
    by = {(r.spec.target, r.spec.method, r.spec.source, r.spec.interpolant, r.spec.gamma_scale, r.spec.seed): r
          for r in results}
    written = []

    def frames_of(target, source, it, dd, method="bridger"):
        r = by.get((target, method, source, it, dd, seed))
        return _frame_subset(r.frames[K]) if r is not None and K in r.frames else None

    for target in cfg.targets:
        tgt = targets_pts[(target, seed)]
        rows = [(f"{s}", f) for s in cfg.sources if (f := frames_of(target, s, interp, d))]
        if cfg.ddim and (f := frames_of(target, "gaussian", None, None, "ddim")):
            rows.append(("DDIM", f))
        if rows:
            name = f"fig3_sources_{target}.png"
            viz.plot_step_grid(rows, tgt, out / name, title=f"{target}: sources (BRIDGeR {interp}, d = {d:g}, "
                                                            f"K = {K}, {cfg.sampler}) and DDIM from N(0, I)")
            written.append(name)
        # final samples at every K, one row per source (+ DDIM)
        rows = []
        for s_, method, it, dd_ in ([(s, "bridger", interp, d) for s in cfg.sources]
                                    + ([("gaussian", "ddim", None, None)] if cfg.ddim else [])):
            r = by.get((target, method, s_, it, dd_, seed))
            if r is not None and r.finals:
                rows.append((s_ if method == "bridger" else "DDIM", [(k, r.finals[k]) for k in sorted(r.finals)]))
        if rows:
            name = f"fig_steps_{target}.png"
            viz.plot_step_grid(rows, tgt, out / name, col_title="K = {:d}",
                               title=f"{target}: final samples at every K (BRIDGeR {interp}, d = {d:g}, {cfg.sampler}; "
                                     f"DDIM from N(0, I))")
            written.append(name)
        src = _pick(list(cfg.sources), "gaussian")
        rows = [(it, f) for it in cfg.interpolants if (f := frames_of(target, src, it, d))]
        if rows:
            name = f"fig5_interpolants_{target}.png"
            viz.plot_step_grid(rows, tgt, out / name, title=f"{target}: interpolants ({src} source, d = {d:g}, K = {K})")
            written.append(name)
        src = _pick(list(cfg.sources), "narrow")
        rows = [(f"d = {dd:g}", f) for dd in sorted(float(x) for x in cfg.gamma_scales)
                if (f := frames_of(target, src, interp, dd))]
        if rows:
            name = f"fig6_gamma_{target}.png"
            viz.plot_step_grid(rows, tgt, out / name, title=f"{target}: gamma(t) = d sqrt(2t(1-t)) ({src} source, "
                                                            f"{interp}, K = {K})")
            written.append(name)
        # Fig. 4: generated vs source EMD at the figure K and at the largest K
        panels = []
        for k in sorted({K, max(cfg.steps)}):
            sub = df.filter((pl.col("target") == target) & (pl.col("steps") == k))
            pts = sub.filter(pl.col("method") == "bridger").select(
                "emd_source", "emd_generated", "source", "interpolant").to_dicts()
            dd = sub.filter(pl.col("method") == "ddim")["emd_generated"]
            floor = sub["emd_floor"].mean() if sub.height else None
            panels.append((f"{target}, K = {k}", pts, float(dd.mean()) if dd.len() else None, floor))
        if any(p[1] for p in panels):
            name = f"fig4_emd_{target}.png"
            viz.plot_emd_scatter(panels, out / name, title=f"{target}: EMD to the true target "
                                                           f"(every d and seed; marker = source, colour = interpolant)")
            written.append(name)
    return written


def _fmt(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3f}"


def summarise(cfg: ToyConfig, df: pl.DataFrame, notes: list[str]) -> tuple[str, dict]:
    """summary.md text and the manifest's headline figures."""
    ks = sorted(cfg.steps)
    K_head = _nearest(cfg.steps, cfg.fig_steps)
    lines = ["# 2D toy study (paper §IV-B): does a nearer source give a better target?", "",
             f"Preset `{cfg.preset}`: targets {', '.join(cfg.targets)}; sources {', '.join(cfg.sources)}; "
             f"interpolants {', '.join(cfg.interpolants)}; d ∈ {{{', '.join(f'{d:g}' for d in cfg.gamma_scales)}}}; "
             f"c = {cfg.eps_scale:g}; sampler {cfg.sampler}; K ∈ {{{', '.join(map(str, ks))}}}; seeds "
             f"{', '.join(map(str, cfg.seeds))}; {cfg.train_steps} training steps; EMD by exact optimal transport "
             f"between {cfg.n_samples} generated samples and {cfg.n_samples} fresh target samples.", ""]
    headline: dict = {}
    for target in cfg.targets:
        t_df = df.filter(pl.col("target") == target)
        br = t_df.filter(pl.col("method") == "bridger")
        floor = float(t_df["emd_floor"].mean())
        lines += [f"## {target}", "",
                  "Mean EMD(generated, target) per source, over interpolants, d and seeds; rows sorted by the "
                  "source's own EMD (nearest first).", ""]
        lines.append("| source | emd_source | " + " | ".join(f"K={k}" for k in ks) + " |")
        lines.append("|---|---|" + "---|" * len(ks))
        per_source = (br.group_by("source", "steps").agg(pl.col("emd_source").mean(), pl.col("emd_generated").mean()))
        order = (br.group_by("source").agg(pl.col("emd_source").mean()).sort("emd_source"))
        head_t: dict = {"emd_floor": floor, "per_source": {}, "spearman": {}}
        for src, e_src in order.iter_rows():
            cells = []
            for k in ks:
                v = per_source.filter((pl.col("source") == src) & (pl.col("steps") == k))["emd_generated"]
                cells.append(_fmt(float(v[0]) if v.len() else None))
            lines.append(f"| {src} | {e_src:.3f} | " + " | ".join(cells) + " |")
            v = per_source.filter((pl.col("source") == src) & (pl.col("steps") == K_head))["emd_generated"]
            head_t["per_source"][src] = {"emd_source": e_src, f"emd_generated_K{K_head}": float(v[0]) if v.len() else None}
        dd = t_df.filter(pl.col("method") == "ddim")
        if dd.height:
            cells = []
            for k in ks:
                v = dd.filter(pl.col("steps") == k)["emd_generated"]
                cells.append(_fmt(float(v.mean())) if v.len() else "skipped")
            lines.append(f"| DDIM (from N(0, I)) | {float(dd['emd_source'].mean()):.3f} | " + " | ".join(cells) + " |")
            v = dd.filter(pl.col("steps") == K_head)["emd_generated"]
            head_t[f"ddim_emd_K{K_head}"] = float(v.mean()) if v.len() else None
        lines += ["", f"EMD between two fresh target draws (the floor a perfect sampler would reach): {floor:.3f}.", ""]
        if cfg.ddim is False or dd.height == 0:
            pass
        # Spearman over every BRIDGeR model (each source × interpolant × d × seed) at each K
        rhos = {}
        for k in ks:
            sub = br.filter(pl.col("steps") == k)
            rhos[k] = spearman(sub["emd_source"].to_numpy(), sub["emd_generated"].to_numpy())
        head_t["spearman"] = {f"K{k}": v for k, v in rhos.items()}
        n_models = br.filter(pl.col("steps") == ks[0]).height
        lines.append(f"Spearman rank correlation between emd_source and emd_generated, per K, over all {n_models} "
                     "BRIDGeR models and within each d (positive: nearer sources gave better targets):")
        lines.append("")
        lines.append("| models | " + " | ".join(f"K={k}" for k in ks) + " |")
        lines.append("|---|" + "---|" * len(ks))
        lines.append("| all | " + " | ".join(_fmt(rhos[k]) for k in ks) + " |")
        if len(cfg.gamma_scales) > 1:
            for d in sorted(float(x) for x in cfg.gamma_scales):
                cells = []
                for k in ks:
                    sub = br.filter((pl.col("steps") == k) & (pl.col("gamma_scale") == d))
                    cells.append(_fmt(spearman(sub["emd_source"].to_numpy(), sub["emd_generated"].to_numpy())))
                lines.append(f"| d = {d:g} | " + " | ".join(cells) + " |")
        lines.append("")
        # one configuration per source, without averaging over d (large d can diverge)
        it0, d0 = _pick(list(cfg.interpolants), "power"), _pick([float(x) for x in cfg.gamma_scales], 0.3)
        if len(cfg.gamma_scales) > 1 or len(cfg.interpolants) > 1:
            lines.append(f"EMD(generated, target) per source at {it0}, d = {d0:g} (mean over seeds):")
            lines.append("")
            lines.append("| source | emd_source | " + " | ".join(f"K={k}" for k in ks) + " |")
            lines.append("|---|---|" + "---|" * len(ks))
            one = br.filter((pl.col("interpolant") == it0) & (pl.col("gamma_scale") == d0))
            for src, e_src in order.iter_rows():
                cells = []
                for k in ks:
                    v = one.filter((pl.col("source") == src) & (pl.col("steps") == k))["emd_generated"]
                    cells.append(_fmt(float(v.mean())) if v.len() else "–")
                lines.append(f"| {src} | {e_src:.3f} | " + " | ".join(cells) + " |")
            lines.append("")
        # best d / interpolant at the headline K
        sub = br.filter(pl.col("steps") == K_head)
        if sub.height:
            tab = (sub.group_by("interpolant", "gamma_scale").agg(pl.col("emd_generated").mean())
                   .sort("interpolant", "gamma_scale"))
            lines.append(f"Mean emd_generated at K = {K_head} by interpolant and d (over sources and seeds):")
            lines.append("")
            lines.append("| interpolant | d | emd_generated |")
            lines.append("|---|---|---|")
            for it, d, v in tab.iter_rows():
                lines.append(f"| {it} | {d:g} | {v:.3f} |")
            lines.append("")
        lines.append(_verdict(target, order, per_source, rhos, K_head, ks))
        lines.append("")
        headline[target] = head_t
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(lines), headline


def _verdict(target, order, per_source, rhos, K_head, ks) -> str:
    """One honest sentence from the numbers."""
    if order.height < 2:
        return f"Only one source was run on {target}, so nearer-vs-farther cannot be judged."
    finite = [v for v in rhos.values() if math.isfinite(v)]
    if not finite:
        return f"On {target} the rank correlation is undefined (too few models), so nothing can be concluded."
    near, far = order["source"][0], order["source"][-1]

    def at(src, k):
        v = per_source.filter((pl.col("source") == src) & (pl.col("steps") == k))["emd_generated"]
        return float(v[0]) if v.len() else math.nan

    rho_head, rho_max = rhos[K_head], rhos[ks[-1]]
    strong = [k for k in ks if math.isfinite(rhos[k]) and rhos[k] >= 0.5]
    if len(strong) == len(ks):
        lead = f"On {target}, nearer sources gave better targets at every K"
    elif strong:
        lead = (f"On {target}, nearer sources gave clearly better targets at K ∈ {{{', '.join(map(str, strong))}}} "
                f"(Spearman ρ ≥ 0.5) but not at every K")
    elif max(finite) > 0:
        lead = f"On {target}, nearer sources gave only weakly better targets (Spearman ρ < 0.5 at every K)"
    else:
        lead = f"On {target}, nearer sources did not give better targets (Spearman ρ ≤ 0 at every K)"
    return (f"{lead}: ρ = {rho_head:.2f} at K = {K_head} and {rho_max:.2f} at K = {ks[-1]}; the nearest source "
            f"({near}) reached a mean EMD of {at(near, K_head):.3f} at K = {K_head} and {at(near, ks[-1]):.3f} at "
            f"K = {ks[-1]}, the farthest ({far}) {at(far, K_head):.3f} and {at(far, ks[-1]):.3f}.")


# --- the stage -----------------------------------------------------------------------------

def run(cfg: ToyConfig) -> Path:
    """Run the study into `cfg.out` (atomically); returns the output folder."""
    notes = validate(cfg)
    out = Path(cfg.out)
    config = cfg.resolved()
    if out.exists() and not cfg.overwrite and manifest_is_current(out, STAGE, config):
        CONSOLE.print(f"[green]{out}: up to date[/] (same config; pass --overwrite to rerun)")
        return out
    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    with atomic_dir(out, cfg.overwrite) as tmp:
        torch.set_num_threads(cfg.threads)
        try:
            results, references, floors, rrd_info = _run_models(cfg, tmp)
        finally:
            torch.set_num_threads(threads)
        rows = []
        for r in results:
            for row in r.rows:
                row["emd_floor"] = floors[(row["target"], row["seed"])]
                rows.append(row)
        df = pl.DataFrame(rows, schema=_SCHEMA).sort(
            "target", "seed", "method", "source", "interpolant", "gamma_scale", "steps", nulls_last=False)
        df.write_parquet(tmp / "metrics.parquet")
        figures = write_figures(cfg, tmp, results, references, df)
        summary, headline = summarise(cfg, df, notes)
        (tmp / "summary.md").write_text(summary + "\n")
        wall = time.perf_counter() - t_start
        headline["wall_s"] = wall
        headline["train_s"] = sum(r.train_s for r in results)
        headline["models"] = len(results)
        manifest = make_manifest(STAGE, config, figures=headline, wall_s=wall)
        manifest["outputs"] = ["metrics.parquet", "summary.md", "toy.rrd", *figures]
        manifest["notes"] = notes
        manifest["rrd"] = rrd_info
        manifest["execution"] = {"workers": n_workers(cfg, len(results)), "threads": cfg.threads}
        write_json(tmp / "manifest.json", manifest)
    CONSOLE.print(f"toy: {len(results)} models, {df.height} rows in {wall:.0f} s → {out}")
    return out


_SCHEMA = {
    "target": pl.Utf8, "source": pl.Utf8, "method": pl.Utf8, "interpolant": pl.Utf8, "gamma_scale": pl.Float64,
    "eps_scale": pl.Float64, "sampler": pl.Utf8, "steps": pl.Int64, "seed": pl.Int64, "train_steps": pl.Int64,
    "n_samples": pl.Int64, "final_loss": pl.Float64, "emd_source": pl.Float64, "emd_generated": pl.Float64,
    "emd_floor": pl.Float64,
}


def n_workers(cfg: ToyConfig, n_models: int) -> int:
    w = cfg.workers or (os.cpu_count() or 1) // max(1, cfg.threads)
    return max(1, min(w, n_models))


def _init_worker(threads: int) -> None:
    torch.set_num_threads(threads)


def _evaluate_job(args) -> ModelResult:
    cfg, spec, reference = args
    return train_and_evaluate(cfg, spec, reference)


def _run_models(cfg: ToyConfig, tmp: Path):
    specs = model_specs(cfg)
    references, floors = {}, {}
    for seed in cfg.seeds:
        for target in cfg.targets:
            references[(target, seed)] = sample_target(target, cfg.n_samples, _gen("reference", seed, target))
            floors[(target, seed)] = emd(sample_target(target, cfg.n_samples, _gen("floor", seed, target)),
                                         references[(target, seed)])
    rec = viz.new_recording("bridger_toy", tmp / "toy.rrd", recording_id=f"toy-{derive_seed(cfg.resolved())}")
    viz.log_text(rec, "toy/config", "```\n" + "\n".join(f"{k}: {v}" for k, v in cfg.resolved().items()) + "\n```")
    for (target, seed), pts in references.items():
        viz.log_static_points_2d(rec, target_entity_path(target, seed), pts, colors=[220, 60, 60])
    K_fig = _nearest(cfg.steps, cfg.fig_steps)
    results, n_logged = [], 0
    workers = n_workers(cfg, len(specs))

    def record(res: ModelResult) -> None:
        nonlocal n_logged
        spec = res.spec
        for K, frames in res.frames.items():
            path = entity_path(spec.target, spec.source, spec.interpolant if spec.method == "bridger" else None,
                               spec.gamma_scale, K, spec.seed)
            for k, (_, pts) in enumerate(frames):
                viz.log_points_2d(rec, path, k, pts)
            n_logged += 1
        # keep only what the figures need (the figure K, and the final set of every K) in memory
        res.finals = {K: frames[-1][1] for K, frames in res.frames.items()}
        res.frames = {K_fig: res.frames[K_fig]} if K_fig in res.frames else {}
        results.append(res)

    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), console=CONSOLE, transient=False)
    try:
        with progress:
            overall = progress.add_task(f"models trained and evaluated ({workers} worker{'s' * (workers > 1)})",
                                        total=len(specs))
            if workers == 1:
                inner = progress.add_task("", total=cfg.train_steps)
                for spec in specs:
                    progress.reset(inner, total=cfg.train_steps, description=f"  train {spec.label}")

                    def on_log(step: int, row: dict, _label=spec.label) -> None:
                        progress.update(inner, completed=step + 1,
                                        description=f"  train {_label}  loss {row['loss']:.3f}")

                    res = train_and_evaluate(cfg, spec, references[(spec.target, spec.seed)], on_log)
                    record(res)
                    progress.advance(overall)
            else:
                jobs = [(cfg, spec, references[(spec.target, spec.seed)]) for spec in specs]
                ctx = multiprocessing.get_context("spawn")
                with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                                         initargs=(cfg.threads,)) as pool:
                    # map returns in submission order, so the recording's order does not
                    # depend on which worker finishes first
                    for res in pool.map(_evaluate_job, jobs):
                        record(res)
                        progress.update(overall, advance=1, description=(
                            f"models trained and evaluated ({workers} workers); last: {res.spec.label}, "
                            f"loss {res.final_loss:.3f}"))
    finally:
        viz.close_recording(rec)
    return results, references, floors, {"path": "toy.rrd", "timeline": viz.DIFFUSION_TIMELINE,
                                          "trajectories": n_logged}
