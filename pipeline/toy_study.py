"""The 2D design study of paper §IV-B (Figs. 3–6) as a library: the models of a grid, one
model trained and sampled at every K and scored by EMD, the figures and the summary.
stages/toy.py runs a grid of them (in parallel worker processes) and writes the outputs.
Every function takes the study's config, a `ToyConfig` (stages/toy.py) or anything with its
fields."""
from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import torch

from pipeline import viz
from pipeline.bridge.couplings import ot_pair
from pipeline.bridge import methods
from pipeline.bridge.ddim import DDIMConfig
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.bridge.schedules import Interpolant
from pipeline.metrics import emd, spearman
from pipeline.nets import build_net
from pipeline.toy import as_actions, as_points, outside_modes, sample_source, sample_target
from pipeline.training import TrainConfig, train

DDIM_MAX_STEPS = DDIMConfig().train_steps  # DDIM can take at most this many inference steps
TOY_FOURIER_FEATURES = 64               # random Fourier features of the point when the toy uses them (--fourier-scale)
# The study's two methods: BRIDGeR from each source, and DDIM from N(0, I)
BRIDGER, DDIM = methods.Bridger.name, methods.DDIM.name


# --- seeds -------------------------------------------------------------------------------

def derive_seed(*parts) -> int:
    """A 31-bit seed from the parts' text, stable across processes and runs (unlike hash())."""
    return zlib.crc32("/".join(str(p) for p in parts).encode()) & 0x7FFFFFFF


def seeded_generator(*parts) -> torch.Generator:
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


def toy_blueprint(specs, steps, seed: int | None = None):
    """The toy recording's layout: one tab per K, in each a grid of one 2D panel per model
    (the first seed's, or `seed`'s) showing its samples over the target ring; timeline
    diffusion_step (k = 0: the source's samples, k = K: the model's output)."""
    import rerun.blueprint as rrb  # noqa: PLC0415

    seed = specs[0].seed if seed is None else seed
    shown = [s for s in specs if s.seed == seed]
    tabs = []
    for K in steps:
        views = []
        for s in shown:
            if not s.samples_at(K):
                continue
            path = s.entity_path(K)
            name = s.m.label if not s.m.uses_source else f"{s.source} {s.interpolant} d={d_label(s.gamma_scale)}"
            views.append(rrb.Spatial2DView(name=f"{s.target}: {name}", origin="/",
                                           contents=[path, target_entity_path(s.target, s.seed)]))
        tabs.append(rrb.Grid(*views, name=f"K = {K}"))
    root = rrb.Tabs(*tabs, rrb.TextDocumentView(name="config", origin="/toy/config"))
    return rrb.Blueprint(root, rrb.TimePanel(timeline="diffusion_step"), collapse_panels=False)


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
    def m(self) -> methods.Method:
        return methods.get_method(self.method)

    def samples_at(self, K: int) -> bool:
        """Whether this model can take K steps (DDIM: at most its training timesteps)."""
        limit = self.m.max_steps()
        return limit is None or K <= limit

    def entity_path(self, K: int) -> str:
        return entity_path(self.target, self.source, self.interpolant if self.m.interpolates else None,
                           self.gamma_scale, K, self.seed)

    @property
    def label(self) -> str:
        if not self.m.uses_source:
            return f"{self.target}/{self.method}/seed{self.seed}"
        return f"{self.target}/{self.source}/{self.interpolant}/d{d_label(self.gamma_scale)}/seed{self.seed}"


@dataclass
class ModelResult:
    spec: ModelSpec
    rows: list[dict] = field(default_factory=list)
    frames: dict[int, list[tuple[float, np.ndarray]]] = field(default_factory=dict)   # K -> [(t_k, a_k)]
    finals: dict[int, np.ndarray] = field(default_factory=dict)                       # K -> a_K
    train_s: float = 0.0
    final_loss: float = math.nan


def model_specs(cfg) -> list[ModelSpec]:
    specs = []
    for seed in cfg.seeds:
        for target in cfg.targets:
            if cfg.ddim:
                specs.append(ModelSpec(target, "gaussian", DDIM, None, None, seed))
            for source in cfg.sources:
                for interp in cfg.interpolants:
                    for d in cfg.gamma_scales:
                        specs.append(ModelSpec(target, source, BRIDGER, interp, float(d), seed))
    return specs


def _policy_config(cfg, spec: ModelSpec) -> PolicyConfig:
    if not spec.m.interpolates:
        return PolicyConfig(method=spec.method)
    interp = Interpolant(kind=spec.interpolant, power=3, gamma_scale=spec.gamma_scale, eps_scale=cfg.eps_scale)
    return PolicyConfig(method=spec.method, interpolant=interp, velocity=cfg.velocity, sampler=cfg.sampler,
                        score=cfg.score)


def train_and_evaluate(cfg, spec: ModelSpec, reference: torch.Tensor, on_log=None) -> ModelResult:
    """Train one model, sample it at every K of cfg.steps, score each set against `reference`."""
    pcfg = _policy_config(cfg, spec)
    train_seed = derive_seed("train", spec.seed, spec.target, spec.method, spec.source, spec.interpolant,
                             spec.gamma_scale, cfg.train_steps, cfg.hidden, cfg.depth)
    torch.manual_seed(train_seed)
    ff = dict(fourier_features=TOY_FOURIER_FEATURES, fourier_scale=cfg.fourier_scale) if cfg.fourier_scale else {}
    net = build_net("mlp", action_dim=2, horizon=1, cond_dim=0, hidden=cfg.hidden, depth=cfg.depth, heads=pcfg.heads, **ff)
    policy = Policy(pcfg, net)
    target, source, uses_source = spec.target, spec.source, pcfg.uses_source

    pair = ot_pair if (uses_source and cfg.coupling == "ot") else None

    def batch_fn(batch_size: int, generator: torch.Generator):
        a1 = as_actions(sample_target(target, batch_size, generator))
        a0 = as_actions(sample_source(source, target, batch_size, generator)) if uses_source else None
        if pair is not None:
            a0 = pair(a1, a0)          # the batch's source draws, permuted by exact minibatch OT
        return a1, None, a0

    tcfg = TrainConfig(steps=cfg.train_steps, batch_size=cfg.batch_size, lr=cfg.lr,
                       warmup_steps=min(100, max(1, cfg.train_steps // 10)), ema=True, seed=train_seed)
    t0 = time.perf_counter()
    result = train(policy, batch_fn, tcfg, on_log=on_log)
    out = ModelResult(spec, train_s=time.perf_counter() - t0,
                      final_loss=float(result.history[-1]["loss"]) if result.history else math.nan)

    # The source sample set: the same for every K (and for every interpolant and d of this
    # source); DDIM starts from the same N(0, I) draw as the Gaussian source.
    a0 = as_actions(sample_source(source, target, cfg.n_samples, seeded_generator("source", spec.seed, target, source)))
    emd_source = emd(as_points(a0), reference)
    outside_source = outside_modes(as_points(a0), target)
    for K in cfg.steps:
        if not spec.samples_at(K):
            continue
        frames: list[tuple[float, np.ndarray]] = []

        def keep(k: int, t: float, a: torch.Tensor) -> None:
            frames.append((float(t), as_points(a).detach().cpu().numpy().copy()))

        gen = seeded_generator("sample", spec.seed, target, spec.method, source, spec.interpolant, spec.gamma_scale, K)
        a1 = policy.sample(None, a0.clone(), K, generator=gen, callback=keep, net=result.ema_net)
        out.frames[K] = frames
        out.rows.append(dict(
            target=target, source=source, method=spec.method, interpolant=spec.interpolant,
            gamma_scale=spec.gamma_scale, eps_scale=cfg.eps_scale if spec.m.interpolates else None,
            sampler=cfg.sampler if spec.m.interpolates else spec.method,
            coupling=cfg.coupling if spec.m.interpolates else None, steps=K, seed=spec.seed,
            train_steps=cfg.train_steps, n_samples=cfg.n_samples, final_loss=out.final_loss,
            emd_source=emd_source, emd_generated=emd(as_points(a1), reference),
            outside_source=outside_source, outside_generated=outside_modes(as_points(a1), target)))
    return out


# --- figures and summary -------------------------------------------------------------------

def _pick(values, preferred):
    return preferred if preferred in values else values[len(values) // 2]


def nearest(values, k):
    return min(values, key=lambda v: (abs(v - k), v))


def _frame_subset(frames, n_cols: int = 6):
    idx = sorted(set(np.linspace(0, len(frames) - 1, min(len(frames), n_cols)).round().astype(int).tolist()))
    return [frames[i] for i in idx]


def write_figures(cfg, out: Path, results: list[ModelResult], targets_pts: dict,
                  df: pl.DataFrame) -> list[str]:
    K = nearest(cfg.steps, cfg.fig_steps)
    seed = cfg.seeds[0]
    interp = _pick(list(cfg.interpolants), "power")
    d = _pick([float(x) for x in cfg.gamma_scales], 0.3)
    by = {(r.spec.target, r.spec.method, r.spec.source, r.spec.interpolant, r.spec.gamma_scale, r.spec.seed): r
          for r in results}
    written = []

    def frames_of(target, source, it, dd, method=BRIDGER):
        r = by.get((target, method, source, it, dd, seed))
        return _frame_subset(r.frames[K]) if r is not None and K in r.frames else None

    for target in cfg.targets:
        tgt = targets_pts[(target, seed)]
        rows = [(f"{s}", f) for s in cfg.sources if (f := frames_of(target, s, interp, d))]
        if cfg.ddim and (f := frames_of(target, "gaussian", None, None, DDIM)):
            rows.append(("DDIM", f))
        if rows:
            name = f"fig3_sources_{target}.png"
            viz.plot_step_grid(rows, tgt, out / name, title=f"{target}: sources (BRIDGeR {interp}, d = {d:g}, "
                                                            f"K = {K}, {cfg.sampler}) and DDIM from N(0, I)")
            written.append(name)
        # final samples at every K, one row per source (+ DDIM)
        rows = []
        for s_, method, it, dd_ in ([(s, BRIDGER, interp, d) for s in cfg.sources]
                                    + ([("gaussian", DDIM, None, None)] if cfg.ddim else [])):
            r = by.get((target, method, s_, it, dd_, seed))
            if r is not None and r.finals:
                rows.append((s_ if methods.get_method(method).uses_source else methods.method_label(method),
                             [(k, r.finals[k]) for k in sorted(r.finals)]))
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
            pts = sub.filter(pl.col("method") == BRIDGER).select(
                "emd_source", "emd_generated", "source", "interpolant").to_dicts()
            dd = sub.filter(pl.col("method") == DDIM)["emd_generated"]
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


def summarize(cfg, df: pl.DataFrame, notes: list[str]) -> tuple[str, dict]:
    """summary.md text and the manifest's headline figures."""
    ks = sorted(cfg.steps)
    K_head = nearest(cfg.steps, cfg.fig_steps)
    lines = ["# 2D toy study (paper §IV-B): does a nearer source give a better target?", "",
             f"Preset `{cfg.preset}`: targets {', '.join(cfg.targets)}; sources {', '.join(cfg.sources)}; "
             f"interpolants {', '.join(cfg.interpolants)}; d ∈ {{{', '.join(f'{d:g}' for d in cfg.gamma_scales)}}}; "
             f"c = {cfg.eps_scale:g}; sampler {cfg.sampler}; K ∈ {{{', '.join(map(str, ks))}}}; seeds "
             f"{', '.join(map(str, cfg.seeds))}; {cfg.train_steps} training steps; coupling {cfg.coupling}; MLP width "
             f"{cfg.hidden}" + (f" with {TOY_FOURIER_FEATURES} Fourier features, σ = {cfg.fourier_scale:g}"
                                if cfg.fourier_scale else "") + f"; EMD by exact optimal transport "
             f"between {cfg.n_samples} generated samples and {cfg.n_samples} fresh target samples.", ""]
    headline: dict = {}
    for target in cfg.targets:
        t_df = df.filter(pl.col("target") == target)
        br = t_df.filter(pl.col("method") == BRIDGER)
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
        dd = t_df.filter(pl.col("method") == DDIM)
        if dd.height:
            cells = []
            for k in ks:
                v = dd.filter(pl.col("steps") == k)["emd_generated"]
                cells.append(_fmt(float(v.mean())) if v.len() else "skipped")
            lines.append(f"| DDIM (from N(0, I)) | {float(dd['emd_source'].mean()):.3f} | " + " | ".join(cells) + " |")
            v = dd.filter(pl.col("steps") == K_head)["emd_generated"]
            head_t[f"ddim_emd_K{K_head}"] = float(v.mean()) if v.len() else None
        lines += ["", f"EMD between two fresh target draws (the floor a perfect sampler would reach): {floor:.3f}.", ""]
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


SCHEMA = {
    "target": pl.Utf8, "source": pl.Utf8, "method": pl.Utf8, "interpolant": pl.Utf8, "gamma_scale": pl.Float64,
    "eps_scale": pl.Float64, "sampler": pl.Utf8, "steps": pl.Int64, "seed": pl.Int64, "train_steps": pl.Int64,
    "n_samples": pl.Int64, "final_loss": pl.Float64, "emd_source": pl.Float64, "emd_generated": pl.Float64,
    "emd_floor": pl.Float64, "coupling": pl.Utf8,
    # ring only: the fraction of points farther than 3 sd from every mode (pipeline.toy.outside_modes)
    "outside_source": pl.Float64, "outside_generated": pl.Float64,
}
