"""Evaluation tables in the layout of the paper's Table I, and the success-against-K plot.

table.md: one section per task; rows K (0 = the bare source), columns method / source
(/ interpolant for BRIDGeR), cells mean ± std over seeds of the per-seed success rate (the
number of sub-tasks for Kitchen). A bare-source evaluation (method "source") fills the
K = 0 row of every column built on that source, as the paper's k = 0 row does (DDIM's
K = 0 is the Gaussian). Where the setting is the paper's (adroit-door trained on the human
demonstrations, or kitchen: `paper_numbers`), each cell also shows the paper's number for the
same column and K.
success_vs_steps.png: success against K, one line per column, one panel per task.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from pipeline.bridge.methods import METHODS, method_label, method_order
from pipeline.errors import UserError
from pipeline.layout import EvalFolder, read_json
from pipeline.sources.kinds import source_label as kind_label, source_order
from pipeline.sources.ref import source_kind


class ReportError(UserError):
    """An evaluation folder a report cannot be made from."""


# The paper's Adroit Door numbers with the Large data size (5k sequences of the DAPG human
# demonstrations): success rate mean ± std over 3 seeds, 100 episodes each.
# BRIDGeR (Power3), Residual and DDIM: Table IX (table:full_d4rl_franka_large_main; k = 0, 5,
# 20, 80 also in Table I); BRIDGeR / Linear: the Large-data interpolant table (table:full_d4rl_franka_large_interpolant).
# Keyed by (method, source kind, interpolant) -> {K: (mean, std)}.
PAPER_DOOR_LARGE: dict[tuple[str, str, str], dict[int, tuple[float, float]]] = {
    ("bridger", "cvae", "power3"): {0: (0.21, 0.04), 5: (0.60, 0.15), 10: (0.54, 0.18), 20: (0.52, 0.23),
                                    40: (0.48, 0.19), 80: (0.50, 0.14)},
    ("bridger", "heuristic", "power3"): {0: (0.22, 0.06), 5: (0.00, 0.00), 10: (0.27, 0.01), 20: (0.45, 0.04),
                                         40: (0.72, 0.02), 80: (0.63, 0.08)},
    ("bridger", "gaussian", "power3"): {0: (0.00, 0.00), 5: (0.08, 0.06), 10: (0.07, 0.05), 20: (0.10, 0.07),
                                        40: (0.07, 0.05), 80: (0.12, 0.09)},
    ("residual", "cvae", ""): {0: (0.21, 0.04), 5: (0.04, 0.06), 10: (0.04, 0.06), 20: (0.04, 0.06),
                               40: (0.04, 0.06), 80: (0.04, 0.06)},
    ("residual", "heuristic", ""): {0: (0.22, 0.06), 5: (0.00, 0.00), 10: (0.00, 0.00), 20: (0.00, 0.00),
                                    40: (0.00, 0.00), 80: (0.00, 0.00)},
    ("ddim", "gaussian", ""): {0: (0.00, 0.00), 5: (0.02, 0.02), 10: (0.31, 0.08), 20: (0.38, 0.11),
                               40: (0.03, 0.00), 80: (0.05, 0.02)},
    ("bridger", "cvae", "linear"): {0: (0.21, 0.04), 5: (0.44, 0.26), 10: (0.44, 0.32), 20: (0.45, 0.29),
                                    40: (0.46, 0.30), 80: (0.42, 0.29)},
    ("bridger", "heuristic", "linear"): {0: (0.22, 0.06), 5: (0.16, 0.01), 10: (0.16, 0.02), 20: (0.18, 0.03),
                                         40: (0.11, 0.02), 80: (0.14, 0.06)},
    ("bridger", "gaussian", "linear"): {0: (0.00, 0.00), 5: (0.04, 0.06), 10: (0.21, 0.15), 20: (0.31, 0.20),
                                        40: (0.33, 0.18), 80: (0.20, 0.09)},
}
PAPER_TASK = "adroit-door"

# The paper's Franka Kitchen (D4RL kitchen-mixed, Large = 64k sequences) numbers: sub-tasks
# completed of the four, mean ± std over 3 seeds. Same tables as PAPER_DOOR_LARGE.
PAPER_KITCHEN_LARGE: dict[tuple[str, str, str], dict[int, tuple[float, float]]] = {
    ("bridger", "cvae", "power3"): {0: (1.53, 0.09), 5: (1.96, 0.03), 10: (2.13, 0.01), 20: (2.09, 0.04),
                                    40: (2.13, 0.06), 80: (2.16, 0.03)},
    ("bridger", "gaussian", "power3"): {0: (0.00, 0.00), 5: (1.18, 0.02), 10: (1.28, 0.24), 20: (1.54, 0.03),
                                        40: (1.67, 0.01), 80: (1.70, 0.05)},
    ("bridger", "cvae", "linear"): {0: (1.53, 0.09), 5: (2.03, 0.11), 10: (2.10, 0.01), 20: (2.11, 0.05),
                                    40: (2.08, 0.06), 80: (2.06, 0.06)},
    ("bridger", "gaussian", "linear"): {0: (0.00, 0.00), 5: (1.12, 0.09), 10: (1.55, 0.09), 20: (1.70, 0.04),
                                        40: (1.79, 0.04), 80: (1.79, 0.01)},
    ("residual", "cvae", ""): {k: (1.55, 0.10) for k in (5, 10, 20, 40, 80)} | {0: (1.53, 0.09)},
    ("ddim", "gaussian", ""): {0: (0.00, 0.00), 5: (1.84, 0.06), 10: (1.91, 0.01), 20: (1.93, 0.07),
                               40: (1.99, 0.04), 80: (1.92, 0.02)},
}

# The paper's cleaning experiment (Table IV, real robot: a Shadow hand on a UR5e wiping a mark off a
# surgical practice model, 60 demonstrations): normalised cleaned area, mean ± std over the 9 mark
# positions; and its roughness (Table V, the mean norm of the actions' second difference, at K = 5).
# Shown beside the wiping task's cleaned fraction (another robot, task and action space: the shape
# of the comparison, not the numbers, is what carries over).
PAPER_CLEANING: dict[tuple[str, str, str], dict[int, tuple[float, float]]] = {
    ("bridger", "cvae", "power3"): {0: (0.00, 0.00), 5: (0.46, 0.42), 20: (0.47, 0.39), 80: (0.32, 0.31)},
    ("bridger", "heuristic", "power3"): {0: (0.14, 0.31), 5: (0.50, 0.35), 20: (0.51, 0.33), 80: (0.31, 0.29)},
    ("ddim", "gaussian", ""): {0: (0.00, 0.00), 5: (0.19, 0.25), 20: (0.27, 0.33), 80: (0.16, 0.15)},
}
PAPER_CLEANING_ROUGHNESS = {("bridger", "cvae", "power3"): (0.12, 0.01), ("bridger", "heuristic", "power3"): (0.08, 0.01),
                            ("ddim", "gaussian", ""): (0.34, 0.02)}

_COUPLING_LABEL = {"ot": "OT coupling", "posterior": "posterior coupling"}


def load(folders) -> tuple[pl.DataFrame, list[dict]]:
    """All episodes of the evaluation folders (with a source_kind column and the data_kind of
    their evaluation) and their summaries. ReportError names a folder that cannot be read."""
    frames, summaries = [], []
    for folder in map(Path, folders):
        try:
            df = pl.read_parquet(EvalFolder(folder).episodes)
            summary = read_json(EvalFolder(folder).summary) if EvalFolder(folder).summary.is_file() else {}
        except Exception as exc:  # polars / json raise their own types
            raise ReportError(f"{folder}: cannot read the evaluation ({exc})") from None
        missing = {"task", "method", "source", "interpolant", "steps", "seed", "success"} - set(df.columns)
        if missing:
            raise ReportError(f"{EvalFolder(folder).episodes}: missing columns {sorted(missing)}")
        if "subtasks" not in df.columns:
            df = df.with_columns(pl.col("success").cast(pl.Int64).alias("subtasks"))
        kinds = {ref: source_kind(ref) for ref in df["source"].unique().to_list()}
        kind = pl.col("source").replace_strict(kinds, return_dtype=pl.Utf8)
        if "coupling" in df.columns:   # a coupling other than independent is its own column: "cvae+posterior"
            other = ~pl.col("coupling").fill_null("").is_in(["", "independent"])
            kind = pl.when(other).then(kind + "+" + pl.col("coupling")).otherwise(kind)
        if "roughness" not in df.columns:
            df = df.with_columns(pl.lit(None, dtype=pl.Float64).alias("roughness"))
        df = df.with_columns(kind.alias("source_kind"),
                             pl.lit(summary.get("data_kind") or "").alias("data_kind"),
                             pl.lit(summary.get("metric") or "success").alias("metric"),
                             pl.lit(str(folder)).alias("eval"))
        frames.append(df.select(["task", "method", "source", "source_kind", "interpolant", "steps", "seed",
                                 "success", "subtasks", "data_kind", "metric", "eval", "roughness"]))
        summaries.append({**summary, "folder": str(folder)})
    if not frames:
        raise ReportError("report: give at least one evaluation folder")
    return pl.concat(frames), summaries


def cells(df: pl.DataFrame) -> pl.DataFrame:
    """(task, method, source_kind, interpolant, steps) -> mean, std over seeds, seeds, metric.
    A "seed" is an (evaluation folder, evaluation seed) pair: a column trained with several
    training seeds (one evaluation each) spreads over training and evaluation seeds."""
    per_seed = df.group_by(["task", "method", "source_kind", "interpolant", "steps", "eval", "seed", "metric"]).agg(
        pl.when(pl.col("metric").first() == "subtasks").then(pl.col("subtasks").cast(pl.Float64).mean())
        .otherwise(pl.col("success").cast(pl.Float64).mean()).alias("score"))
    # a task that scores the fraction of its sub-tasks done (wipe: the cleaned fraction) shows that fraction
    per_seed = per_seed.with_columns(pl.col("score") / pl.col("task").replace_strict(
        {t: float(n) for t in per_seed["task"].unique().to_list() if (n := _fraction_of(t))}, default=1.0,
        return_dtype=pl.Float64))
    # in a fixed order: groups come in none, and a mean summed in another order can differ in the last bit
    per_seed = per_seed.sort(["task", "method", "source_kind", "interpolant", "steps", "eval", "seed"])
    return per_seed.group_by(["task", "method", "source_kind", "interpolant", "steps", "metric"], maintain_order=True).agg(
        pl.col("score").mean().alias("mean"), pl.col("score").std(ddof=0).alias("std"),
        pl.len().alias("seeds"))


Column = tuple[str, str, str]  # (method, source kind, interpolant)


def source_label(kind: str) -> str:
    """"cvae" -> "CVAE"; "heuristic+noise=1" -> "Heuristic + noise 1" (a degraded source);
    "cvae+noise=1+posterior" -> "CVAE + noise 1, posterior coupling" (load: a coupling)."""
    base, *mods = kind.split("+")
    coupling = [m for m in mods if m in _COUPLING_LABEL]
    text = " + ".join([kind_label(base), *(m.replace("=", " ") for m in mods if m not in coupling)])
    return text + "".join(f", {_COUPLING_LABEL[m]}" for m in coupling)


def source_base(kind: str) -> str:
    """The source kind less a coupling: "cvae+noise=1+posterior" -> "cvae+noise=1" (whose bare
    evaluation is the column's K = 0)."""
    return "+".join(p for p in kind.split("+") if p not in _COUPLING_LABEL)


def column_label(col: Column) -> str:
    method, src, interp = col
    parts = [method_label(method)]
    if method not in METHODS or METHODS[method].uses_source:
        parts.append(source_label(src))
    if interp:
        parts.append(interp[0].upper() + interp[1:])
    return " / ".join(parts)


def _column_key(col: Column):
    return (method_order(col[0]), source_order(col[1].partition("+")[0]), col[1], col[2])


def task_grid(c: pl.DataFrame, task: str) -> tuple[list[Column], list[int], dict]:
    """Columns, Ks and {(column, K): (mean, std, seeds)} of one task, k = 0 filled from sources."""
    rows = c.filter(pl.col("task") == task)
    refined = [r for r in rows.iter_rows(named=True) if r["method"] != "source"]
    bare = [r for r in rows.iter_rows(named=True) if r["method"] == "source"]
    columns = sorted({(r["method"], r["source_kind"], r["interpolant"]) for r in refined}, key=_column_key)
    grid = {((r["method"], r["source_kind"], r["interpolant"]), r["steps"]): (r["mean"], r["std"], r["seeds"])
            for r in refined}
    for r in bare:
        homes = [col for col in columns if source_base(col[1]) == r["source_kind"]]
        if not homes:
            homes = [("source", r["source_kind"], "")]
            columns.append(homes[0])
        for col in homes:
            grid[(col, 0)] = (r["mean"], r["std"], r["seeds"])
    columns = sorted(set(columns), key=_column_key)
    ks = sorted({k for _, k in grid})
    return columns, ks, grid


def _fmt(mean: float, std: float | None) -> str:
    return f"{mean:.2f} ± {0.0 if std is None or np.isnan(std) else std:.2f}"


def paper_numbers(df: pl.DataFrame, task: str) -> dict | None:
    """The paper's numbers to show beside ours: door when the models trained on human
    demonstrations (the paper's data), Kitchen always (its data, kitchen-mixed, is D4RL's;
    ours may be the scripted expert's, which the report's data line says)."""
    if task == "kitchen":
        return PAPER_KITCHEN_LARGE
    if task == "wipe":
        return PAPER_CLEANING
    if task != PAPER_TASK:
        return None
    kinds = df.filter((pl.col("task") == task) & (pl.col("method") != "source"))["data_kind"].unique().to_list()
    return PAPER_DOOR_LARGE if "human" in kinds else None


def markdown(df: pl.DataFrame, c: pl.DataFrame) -> str:
    lines = ["# Evaluation: success against diffusion steps K", "",
             "Cells: mean ± std over seeds of the per-seed success rate (Kitchen: sub-tasks completed). "
             "K = 0 is the source policy alone. Layout of the paper's Table I.", ""]
    tasks = sorted(c["task"].unique().to_list(), key=_task_order)
    for task in tasks:
        columns, ks, grid = task_grid(c, task)
        paper = paper_numbers(df, task)
        metric = c.filter(pl.col("task") == task)["metric"][0]
        label = metric_label(task, metric)
        lines += [f"## {task}" + (" (sub-tasks)" if label == "sub-tasks completed" else f" ({label})"), ""]
        if paper:
            lines += ["Beside ours, in parentheses: the paper's number for the same column and K "
                      "(Tables I / IX and the Large-data interpolant table, 3 seeds × 100 episodes).", ""]
        lines.append("| K | " + " | ".join(column_label(col) for col in columns) + " |")
        lines.append("|---|" + "---|" * len(columns))
        for k in ks:
            row = [f"k={k}"]
            for col in columns:
                cell = grid.get((col, k))
                text = _fmt(cell[0], cell[1]) if cell else "-"
                ref = paper.get(col, {}).get(k) if paper else None
                if ref is not None:
                    text += f" (paper {_fmt(*ref)})"
                row.append(text)
            lines.append("| " + " | ".join(row) + " |")
        seeds = sorted({int(v[2]) for v in grid.values()})
        lines += ["", f"Seeds per cell: {', '.join(map(str, seeds))}.", ""]
    return "\n".join(lines) + "\n"


def _fraction_of(task: str) -> int | None:
    """The number of sub-tasks a task's score is the fraction of (`Task.fraction_name`), else None."""
    from pipeline.envs.registry import TASKS  # noqa: PLC0415

    t = TASKS.get(task)
    return len(t.subtask_names) if t is not None and t.fraction_name else None


def metric_label(task: str, metric: str) -> str:
    """What a task's cells are: "success rate", "sub-tasks completed", "cleaned fraction"."""
    from pipeline.envs.registry import TASKS  # noqa: PLC0415

    t = TASKS.get(task)
    if metric == "subtasks" and t is not None and t.fraction_name:
        return f"{t.fraction_name} fraction"
    return "sub-tasks completed" if metric == "subtasks" else "success rate"


def _task_order(task: str):
    from pipeline.envs.registry import TASKS  # noqa: PLC0415

    names = list(TASKS)
    return (names.index(task) if task in names else len(names), task)


def plot(df: pl.DataFrame, c: pl.DataFrame, path: Path) -> Path:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    tasks = sorted(c["task"].unique().to_list(), key=_task_order)
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.2 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        columns, ks, grid = task_grid(c, task)
        paper = paper_numbers(df, task)
        ticks = set(ks)
        for i, col in enumerate(columns):
            pts = sorted((k, v) for (cc, k), v in grid.items() if cc == col)
            x = np.array([k for k, _ in pts], dtype=float)
            y = np.array([v[0] for _, v in pts])
            e = np.nan_to_num(np.array([v[1] if v[1] is not None else 0.0 for _, v in pts], dtype=float))
            colour = f"C{i % 10}"
            ax.errorbar(x, y, yerr=e, marker="o", ms=4, capsize=3, color=colour, label=column_label(col))
            ref = paper.get(col) if paper else None
            if ref:
                kk = sorted(ref)
                ticks.update(kk)
                ax.plot(kk, [ref[k][0] for k in kk], ls=":", marker="x", ms=4, color=colour,
                        label=f"{column_label(col)} (paper)")
        ax.set_xscale("symlog", linthresh=1)
        ax.set_xticks(sorted(ticks))
        ax.set_xticklabels([str(k) for k in sorted(ticks)])
        metric = c.filter(pl.col("task") == task)["metric"][0]
        ax.set_xlabel("diffusion steps K")
        ax.set_ylabel(metric_label(task, metric))
        if metric_label(task, metric) != "sub-tasks completed":
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


