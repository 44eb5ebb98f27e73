"""The demo's report: per-cell statistics (rates, standard errors over seeds and over
episodes), the headline sentence on BRIDGeR from an informative source against DDIM at
K <= 5, and report.md / stats.json / timing.json written into the report folder."""
from __future__ import annotations

import math
import os
from dataclasses import asdict
from pathlib import Path

import polars as pl

from pipeline.analysis.tables import column_label, source_label
from pipeline.bridge.methods import DDIM, Bridger
from pipeline.manifest import write_json
from pipeline.settings import data_windows

def cell_stats(df: pl.DataFrame) -> list[dict]:
    """Per (method, source kind, interpolant, K): episodes, successes, the success rate, its
    mean ± std over seeds (ddof 0, as table.md), the standard error over seeds (sample std,
    ddof 1, / sqrt(n_seeds); None with one seed), the binomial standard error over all
    episodes sqrt(p(1 − p) / n), and `se`, the one the headline uses (`se_with_runs`).

    A training run is an evaluation folder ("eval"); a column trained with R > 1 seeds has R."""
    out = []
    keys = ["task", "method", "source_kind", "interpolant", "steps"]
    for key, g in sorted(df.group_by(keys), key=lambda x: (*map(str, x[0][:4]), x[0][4])):
        # sorted: a group_by's groups come in no fixed order, and a float sum in another order can
        # differ in the last bit (stats.json must be the same bytes for the same episodes)
        per_seed = (g.group_by(["eval", "seed"]).agg(pl.col("success").cast(pl.Float64).mean().alias("s"))
                    .sort("eval", "seed")["s"].to_numpy())
        runs = g.group_by("eval").agg(pl.col("success").cast(pl.Float64).mean().alias("s")).sort("eval")
        per_run = runs["s"].to_numpy()
        n, succ = g.height, int(g["success"].sum())
        p = succ / n
        se_binomial = math.sqrt(p * (1 - p) / n)
        se_runs = float(per_run.std(ddof=1) / math.sqrt(len(per_run))) if len(per_run) > 1 else None
        out.append({
            "task": key[0], "method": key[1], "source": key[2], "interpolant": key[3], "K": int(key[4]),
            "episodes": n, "successes": succ, "rate": p, "seeds": len(per_seed),
            "seed_mean": float(per_seed.mean()), "seed_std": float(per_seed.std()),
            "se_seeds": float(per_seed.std(ddof=1) / math.sqrt(len(per_seed))) if len(per_seed) > 1 else None,
            "se_binomial": se_binomial, "runs": len(per_run), "run_rates": [float(r) for r in per_run],
            # the run (or evaluation) each rate is of, by name: stats.json holds no machine's paths
            "run_evals": [_run_name(e) for e in runs["eval"].to_list()],
            "se_runs": se_runs, "se": se_with_runs(se_binomial, se_runs),
        })
    return out


def _run_name(eval_folder: str) -> str:
    """RUNS/NAME/eval -> NAME; an evaluation folder of its own -> its name."""
    path = Path(eval_folder)
    return path.parent.name if path.name == "eval" else path.name


def se_with_runs(se_binomial: float, se_runs: float | None) -> float:
    """The standard error of a cell pooled over R training runs of m episodes each: the
    binomial variance of the episodes plus the variance between the runs' true rates,
    Var = p(1 − p)/(R·m) + max(0, s² − p(1 − p)/m)/R, with s² the sample variance (ddof 1) of
    the R runs' rates; that is max(s²/R, p(1 − p)/(R·m)), so never below the binomial one.
    s²/R alone estimates the same variance (it holds the between-run and within-run parts)
    but with R = 3 it has 2 degrees of freedom and can fall far below the episodes' own
    spread; the binomial floor keeps the "beat" test from trusting such a draw. One run:
    the binomial standard error."""
    return se_binomial if se_runs is None else max(se_runs, se_binomial)


def _label(method: str, source: str, interpolant: str) -> str:
    return column_label((method, source, interpolant))


def _outcome(row: dict) -> str:
    return "beat" if row["beat"] else ("lost" if row["lost"] else "not distinguishable")


def headline(stats: list[dict], ks: tuple[int, ...]) -> tuple[str, list[dict]]:
    """BRIDGeR (power-3) from CVAE / heuristic against DDIM at every evaluated K <= 5, in numbers.

    "Beat" = a higher success rate by more than two standard errors of the difference,
    sqrt(se_b² + se_d²), each cell's `se` (the spread between training runs included where a
    column has several)."""
    by = {(s["task"], s["method"], s["source"], s["interpolant"], s["K"]): s for s in stats}
    tasks = sorted({s["task"] for s in stats})
    rows = []
    for task in tasks:
        for k in (k for k in ks if k <= 5):
            ddim = by.get((task, DDIM.name, "gaussian", "", k))
            informative = sorted({s["source"] for s in stats if s["task"] == task and s["method"] == Bridger.name
                                  and s["source"].partition("+")[0] in ("cvae", "heuristic")})
            for src in informative:
                br = by.get((task, Bridger.name, src, "power3", k))
                if ddim is None or br is None:
                    continue
                diff = br["rate"] - ddim["rate"]
                se = math.sqrt(br["se"] ** 2 + ddim["se"] ** 2)
                rows.append({"task": task, "source": src, "K": k, "bridger": br["rate"], "ddim": ddim["rate"],
                             "diff": diff,
                             "counts": f"{br['successes']}/{br['episodes']} vs {ddim['successes']}/{ddim['episodes']}",
                             "se_diff": se, "beat": diff > 2 * se, "lost": diff < -2 * se,
                             "episodes": br["episodes"], "runs": min(br["runs"], ddim["runs"])})
    if not rows:
        return "No K <= 5 was evaluated, so BRIDGeR and DDIM are not compared at K <= 5 here.", rows
    beat = [r for r in rows if r["beat"]]
    lost = [r for r in rows if r["lost"]]
    where = (lambda r: f"{r['task'].removeprefix('adroit-')} ") if len(tasks) > 1 else (lambda r: "")
    detail = "; ".join(f"{where(r)}{source_label(r['source'])} K={r['K']} {_outcome(r)}: "
                       f"{r['bridger']:.2f} vs DDIM {r['ddim']:.2f} ({r['counts']}; difference {r['diff']:+.2f} ± {r['se_diff']:.2f})"
                       for r in rows)
    n = rows[0]["episodes"]
    if len(beat) == len(rows):
        verdict = "Yes: here BRIDGeR from an informative source beat DDIM at every K ≤ 5 compared"
    elif beat:
        verdict = (f"Partly: here BRIDGeR from an informative source beat DDIM in {len(beat)} of {len(rows)} "
                   f"(source, K ≤ 5) comparisons")
    else:
        verdict = "No: here BRIDGeR from an informative source did not beat DDIM at any K ≤ 5"
    if lost:
        verdict += f", and did worse than DDIM in {len(lost)} of them"
    caveat = ""
    best_ddim = max(r["ddim"] for r in rows)
    if best_ddim < 0.1 <= max(r["bridger"] for r in rows):
        caveat = (f" DDIM itself succeeds at most {best_ddim:.2f} at these K, so the comparison is against a "
                  "baseline that is not trained to the task at this budget.")
    if max(max(r["bridger"], r["ddim"]) for r in rows) < 0.2:
        caveat = (" Every rate compared is below 0.2, and a binomial standard error is 0 at a rate of 0, so "
                  "this is weak evidence either way: the policies are far from trained at this budget.")
    runs = rows[0]["runs"]
    what = (f"{n} episodes a cell from {runs} training runs; each cell's standard error includes the spread "
            f"between its runs" if runs > 1 else f"{n} episodes a cell, one training run: binomial standard errors")
    return (f"{verdict} (\"beat\" = higher success by more than 2 standard errors of the difference; "
            f"{what}): {detail}.{caveat}"), rows


def _cell_label(s: dict) -> str:
    return ("Source / " + source_label(s["source"])) if s["method"] == "source" \
        else _label(s["method"], s["source"], s["interpolant"])


def _se_table(stats: list[dict]) -> list[str]:
    """Per task: rows K, columns as in stats, cells "rate ± SE [successes/episodes]" (the SE
    the headline uses: training-run spread included)."""
    out = []
    for task in sorted({s["task"] for s in stats}):
        cells = [s for s in stats if s["task"] == task]
        cols = list(dict.fromkeys(_cell_label(s) for s in cells))
        ks = sorted({s["K"] for s in cells})
        grid = {(_cell_label(s), s["K"]): s for s in cells}
        runs = max(s["runs"] for s in cells)
        out += [f"## Success rate ± standard error ({task})", "",
                f"Over all episodes of the cell ({runs} training run(s) a column; K = 0: the bare source, "
                "one evaluation); ± is SE below.", "",
                "| K | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
        for k in ks:
            row = [(f"{c['rate']:.2f} ± {c['se']:.2f} [{c['successes']}/{c['episodes']}]"
                    if (c := grid.get((col, k))) else "—") for col in cols]
            out.append(f"| {k} | " + " | ".join(row) + " |")
        out.append("")
    return out


def write_report(folder: Path, cfg, b, df: pl.DataFrame, stats: list[dict], table_md: str,
                 facts: dict) -> str:
    sentence, rows = headline(stats, b.steps)
    lines = [f"# BRIDGeR demo: {cfg.setting} ({cfg.budget} budget)", ""]
    body = table_md[table_md.index("\n## "):].strip() if "\n## " in table_md else table_md
    lines += ["Cells: mean ± std over seeds of the per-seed score (the success rate; Kitchen: sub-tasks "
              "completed; wipe: the cleaned fraction of the mark); K = 0 is the source alone "
              "(DDIM's K = 0 is the Gaussian). Layout of the paper's Table I (stages.report: report/table.md).",
              "", body.replace("## ", "### "), ""]
    lines += ["![success against K](report/success_vs_steps.png)", "", f"**BRIDGeR vs DDIM at K ≤ 5.** {sentence}", ""]
    lines += _se_table(stats)
    lines += _roughness_table(df)
    lines += ["## Standard errors", "",
              "Success rate over all episodes of the cell; SE(seeds) = sample std of the per-seed rates "
              "(ddof 1) / sqrt(seeds); SE(binomial) = sqrt(p(1 − p) / episodes). The table's ± is the "
              "std over seeds (ddof 0), as in the paper.", "",
              "| task | column | K | episodes | successes | rate | mean ± std (seeds) | SE(seeds) | SE(binomial) "
              "| runs | SE(runs) | SE |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in stats:
        label = _cell_label(s)
        se_seeds = "n/a (1 seed)" if s["se_seeds"] is None else f"{s['se_seeds']:.3f}"
        se_runs = "n/a (1 run)" if s["se_runs"] is None else f"{s['se_runs']:.3f}"
        lines.append(f"| {s['task']} | {label} | {s['K']} | {s['episodes']} | {s['successes']} | {s['rate']:.3f} | "
                     f"{s['seed_mean']:.2f} ± {s['seed_std']:.2f} | {se_seeds} | {s['se_binomial']:.3f} | "
                     f"{s['runs']} | {se_runs} | {s['se']:.3f} |")
    lines += ["", "SE(runs) = sample std of the training runs' rates (ddof 1) / sqrt(runs); SE = max(SE(runs), "
              "SE(binomial)), the binomial variance plus the between-run variance (pipeline/analysis/"
              "demo_report.py `se_with_runs`).", ""]
    lines += ["", "## How these numbers were made", ""]
    lines += [f"- {line}" for line in facts["lines"]]
    lines += ["", "Every number above was computed in the run that wrote this file, from the "
              "episodes.parquet files listed in manifest.json.", ""]
    text = "\n".join(lines)
    (folder / "report.md").write_text(text)
    # stats.json: the numbers, the same wherever and however fast the run went (two runs of one
    # config give equal files); timing.json: how it went (wall times, load, the recording's path)
    write_json(folder / "stats.json", {"cells": stats, "headline": sentence, "comparisons": rows,
                                       "params": facts["params"], "budget": facts["budget"]})
    write_json(folder / "timing.json", {k: facts[k] for k in ("lines", "wall_s", "stage_wall_s", "load_avg", "rerun")})
    return sentence



def _roughness_table(df: pl.DataFrame) -> list[str]:
    """Trajectory roughness (the paper's Table V: the mean norm of the executed actions' second
    difference, per episode) per column and K, mean over the cell's episodes."""
    if "roughness" not in df.columns or df["roughness"].null_count() == df.height:
        return []
    from pipeline.analysis.tables import PAPER_CLEANING_ROUGHNESS, column_label  # noqa: PLC0415

    g = (df.group_by(["task", "method", "source_kind", "interpolant", "steps"])
         .agg(pl.col("roughness").mean().alias("r"), pl.len().alias("n"))
         .sort(["task", "method", "source_kind", "interpolant", "steps"]))
    lines = ["## Trajectory roughness", "",
             "Mean over the cell's episodes of the mean norm of the executed actions' second difference "
             "(the paper's Table V; lower is smoother), in the env's action units.", "",
             "| task | column | K | episodes | roughness |", "|---|---|---|---|---|"]
    for row in g.iter_rows(named=True):
        col = (row["method"], row["source_kind"], row["interpolant"])
        paper = PAPER_CLEANING_ROUGHNESS.get(col) if row["task"] == "wipe" else None
        extra = f" (paper, K = 5: {paper[0]:.2f} ± {paper[1]:.2f})" if paper and row["steps"] == 5 else ""
        lines.append(f"| {row['task']} | {column_label(col)} | {row['steps']} | {row['n']} | {row['r']:.4f}{extra} |")
    return lines + [""]


def facts(cfg, b, metas: dict[str, tuple[dict, Path, dict]], params: dict,
           walls: dict, skipped: dict, wall: float, rerun_run: Path, rerun_k: int, rrd: Path) -> dict:
    n_params = sorted(set(params.values()))
    net = (f"U-Net, down_dims {','.join(map(str, b.down_dims))}" if b.net == "unet"
           else f"image encoder (GroupNorm CNN + spatial softmax) and residual MLP, width {b.hidden}, {b.depth} blocks"
           if b.net == "image" else f"residual MLP, width {b.hidden}, {b.depth} blocks")
    data_lines, cvae_params = [], []
    for task, (data_meta, dataset, cvae_figs) in metas.items():
        prov = data_meta.get("provenance", {})
        cvae_params.append(cvae_figs.get("params", 0))
        if cfg.setting == "door-scripted":
            data_lines.append(f"Demonstrations: the scripted door expert, {prov.get('episodes_kept')} successful "
                              f"episodes kept of {prov.get('episodes_tried')} tried (only successes are recorded), "
                              f"{data_meta.get('num_steps')} steps, dataset {dataset}.")
        elif cfg.setting == "door-human":
            data_lines.append(f"Demonstrations: the DAPG human demos {prov.get('path')}, "
                              f"{data_meta.get('num_episodes')} episodes, {data_meta.get('num_steps')} steps, "
                              f"dataset {dataset}.")
        elif cfg.setting == "kitchen":
            rate = data_meta.get("success_rate")
            data_lines.append(f"Demonstrations: {data_meta.get('num_episodes')} episodes of the scripted Franka "
                              f"Kitchen expert, every episode kept (all four sub-tasks in "
                              f"{rate if rate is None else f'{rate:.2f}'} of them), {data_meta.get('num_steps')} "
                              f"steps, dataset {dataset}; the paper's numbers beside ours are from D4RL "
                              f"kitchen-mixed, other data.")
        elif cfg.setting == "wipe":
            rate = data_meta.get("success_rate")
            cams = ", ".join(f"{k} {v.get('height')}x{v.get('width')}" for k, v in (data_meta.get("cameras") or {}).items())
            data_lines.append(f"Demonstrations: {data_meta.get('num_episodes')} episodes of the scripted wiping expert "
                              f"(it reads the mark from the top camera and wipes it left to right or top to bottom), "
                              f"every episode kept (cleaned fraction >= 0.9 in "
                              f"{rate if rate is None else f'{rate:.2f}'} of them), {data_meta.get('num_steps')} steps, "
                              f"camera frames {cams}, dataset {dataset}. Every model and the CVAE see the "
                              f"{b.image} camera (net image); the metric is cleaned cells of 16 (fraction = /16).")
        else:
            rate = data_meta.get("success_rate")
            data_lines.append(f"{task}: {data_meta.get('num_episodes')} rollouts of the DAPG expert "
                              f"{prov.get('policy')} with its own action noise (expert success in them "
                              f"{rate if rate is None else f'{rate:.2f}'}), {data_meta.get('num_steps')} steps, "
                              f"dataset {dataset}.")
    train_seeds = tuple(getattr(cfg, "train_seeds", None) or getattr(b, "train_seeds", (0,)))
    split = 1 < len(train_seeds) <= len(b.seeds)
    if len(train_seeds) > 1:
        data_lines.append(f"Training seeds: every model trained with seeds {', '.join(map(str, train_seeds))}; a "
                          f"cell's mean ± std is over (training run, evaluation seed) pairs, and its SE includes "
                          f"the spread between the runs.")
    if cfg.data_size is not None:
        data_lines.append(f"Data size {cfg.data_size}: the CVAE and every model trained on {data_windows(cfg.data_size, cfg.setting)} "
                          f"windows of the data, spread evenly over it (seeded).")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    lines = [
        *data_lines,
        f"CVAE: {', '.join(f'{p:,}' for p in sorted(set(cvae_params)))} parameters, {b.cvae_steps} steps, "
        f"batch {b.batch_size}.",
        f"Networks: the same {net} for every method, "
        f"{', '.join(f'{p:,}' for p in n_params)} parameters; {b.train_steps} steps, batch {b.batch_size}, "
        f"peak lr {b.lr:g} ({b.warmup_steps} warm-up steps, cosine decay); window obs {b.obs_horizon} / "
        f"predict {b.pred_horizon} / execute {b.action_horizon} (models and bare sources alike).",
        f"BRIDGeR: power-3 interpolant (and linear where listed), γ scale d = {cfg.gamma_scale}, ε scale "
        f"c = {cfg.eps_scale} (used by the SDE only), network predicting {cfg.velocity!r}, sampler {cfg.sampler} "
        f"(README: what each measured); DDIM: the same network predicting {cfg.prediction!r}, deterministic DDIM "
        f"with trailing timesteps.",
        f"Evaluation: K ∈ {{{', '.join(map(str, b.steps))}}}, seeds {', '.join(map(str, b.seeds))} × "
        f"{b.episodes} episodes each (episode e of seed s resets with s·10000 + e, the same initial states for "
        f"every method); bare sources at K = 0"
        + (f"; the run of training seed {train_seeds[0]}, {train_seeds[1]}, ... meets evaluation seeds "
           f"{b.seeds[0]}, {b.seeds[1]}, ... in turn (every {len(train_seeds)}th), bare sources all of them."
           if split else "."),
        f"Rerun recording: {rerun_run.name} at K = {rerun_k}, {b.rerun_episodes} episode(s) of seed "
        f"{b.seeds[0]}: {rrd} (open it with `bridger view {rrd}`).",
        f"Wall time of this run: {wall:.0f} s; by stage: "
        + ", ".join(f"{k} {v:.0f} s" + (" (skipped)" if skipped.get(k) else "") for k, v in walls.items()) + ".",
        f"Load average at the end (1, 5, 15 min): {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} on "
        f"{os.cpu_count()} cores.",
    ]
    return {"lines": lines, "wall_s": wall, "stage_wall_s": walls, "params": params,
            "load_avg": list(load), "budget": asdict(b), "rerun": str(rrd)}
