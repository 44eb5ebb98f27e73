"""`bridger report` on grasp evaluations: tables in the layout of the paper's Tables II / VI
(success rate) and VII (EMD), seen vs unseen categories, and a plot.

Rows K (0 = the source alone, from bare-source evaluations), grouped by "Seen categories"
(the dataset's test split: new objects of the training categories; the train split, when
evaluated, gets its own group) and "Unseen categories" (split "unseen"); columns method /
source (/ interpolant). A cell pools a column's training runs (one evaluation folder each)
and evaluation seeds: the mean of the per-(run, seed) means over objects, ± its standard
error with the spread between training runs in it (`cells`).
A second pair of tables puts BRIDGeR Power3 beside Linear (the paper's interpolant tables).

Paper numbers beside ours, in parentheses, only at K ∈ {0, 5, 10} where the paper's full
tables (table:full_grasp_success_main, table:full_grasp_emd_main, and the interpolant
tables table:full_grasp_success_interpolant / table:full_grasp_emd_interpolant) give them,
read from the LaTeX: ACRONYM objects tested in Isaac Gym with 100 grasps per object, not
our procedural objects and MuJoCo test, so they show the paper's trend, not a target.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from pipeline.analysis.tables import ReportError
from pipeline.bridge.methods import METHODS, method_label, method_order
from pipeline.layout import EvalFolder, read_json
from pipeline.sources.kinds import source_label, source_order
from pipeline.sources.ref import source_kind

# (method, source kind, interpolant) -> group -> {K: (mean, std)}; groups "seen" / "unseen"
_COLS = [("bridger", "cvae", "power3"), ("bridger", "heuristic", "power3"), ("bridger", "gaussian", "power3"),
         ("residual", "cvae", ""), ("residual", "heuristic", ""), ("ddim", "gaussian", ""), ("se3dif", "gaussian", "")]
_SUCCESS_MAIN = {  # Table VI (table:full_grasp_success_main), K = 0, 5, 10, columns as _COLS (SE3: SE(3)-DiF)
    "seen": {0: [(.26, .02), (.06, .00), (.00, .00), (.26, .02), (.06, .00), (.00, .00), (.00, .00)],
             5: [(.73, .15), (.64, .17), (.56, .17), (.09, .15), (.01, .03), (.52, .24), (.38, .26)],
             10: [(.85, .17), (.87, .12), (.72, .27), (.09, .15), (.01, .03), (.61, .27), (.56, .20)]},
    "unseen": {0: [(.23, .04), (.00, .00), (.00, .00), (.23, .04), (.00, .00), (.00, .00), (.00, .00)],
               5: [(.48, .12), (.43, .19), (.45, .14), (.09, .15), (.01, .03), (.33, .20), (.20, .10)],
               10: [(.59, .31), (.61, .26), (.60, .21), (.09, .15), (.01, .03), (.38, .21), (.39, .15)]},
}
_EMD_MAIN = {  # Table VII (table:full_grasp_emd_main)
    "seen": {0: [(.66, .09), (1.21, .06), (1.45, .08), (.66, .09), (1.21, .06), (1.45, .08), (1.45, .08)],
             5: [(.38, .03), (.36, .03), (.39, .05), (.69, .02), (1.55, .03), (1.41, .14), (.44, .03)],
             10: [(.38, .03), (.36, .03), (.37, .04), (.69, .02), (1.55, .03), (1.41, .14), (.41, .03)]},
    "unseen": {0: [(.83, .15), (1.21, .12), (1.42, .04), (.83, .15), (1.21, .12), (1.42, .04), (1.38, .02)],
               5: [(.48, .13), (.44, .09), (.45, .09), (1.48, .06), (1.57, .06), (.73, .08), (.49, .07)],
               10: [(.49, .15), (.45, .11), (.44, .09), (1.48, .06), (1.57, .06), (.80, .10), (.45, .06)]},
}
_LIN = [("bridger", "cvae", "linear"), ("bridger", "heuristic", "linear"), ("bridger", "gaussian", "linear")]
_SUCCESS_LIN = {  # table:full_grasp_success_interpolant, Linear columns (K = 0 as Power3's)
    "seen": {0: [(.26, .02), (.06, .00), (.00, .00)], 5: [(.52, .29), (.31, .28), (.30, .30)],
             10: [(.71, .30), (.53, .27), (.68, .24)]},
    "unseen": {0: [(.23, .04), (.00, .00), (.00, .00)], 5: [(.20, .14), (.19, .18), (.20, .14)],
               10: [(.52, .25), (.50, .22), (.52, .25)]},
}
_EMD_LIN = {  # table:full_grasp_emd_interpolant, Linear columns
    "seen": {0: [(.66, .09), (1.21, .06), (1.45, .08)], 5: [(.56, .12), (.42, .04), (.42, .04)],
             10: [(.49, .09), (.42, .06), (.43, .05)]},
    "unseen": {0: [(.83, .15), (1.21, .12), (1.42, .04)], 5: [(.56, .08), (.51, .10), (.54, .05)],
               10: [(.62, .18), (.48, .10), (.54, .10)]},
}


def _paper(table: dict, cols: list, lin: dict, lin_cols: list) -> dict:
    out = {}
    for group, by_k in table.items():
        for k, cells in by_k.items():
            for col, cell in zip(cols, cells):
                out[(group, col, k)] = cell
    for group, by_k in lin.items():
        for k, cells in by_k.items():
            for col, cell in zip(lin_cols, cells):
                out[(group, col, k)] = cell
    return out


PAPER = {"success_rate": _paper(_SUCCESS_MAIN, _COLS, _SUCCESS_LIN, _LIN),
         "emd": _paper(_EMD_MAIN, _COLS, _EMD_LIN, _LIN)}
GROUPS = {"train": ("train", "Training objects"), "test": ("seen", "Seen categories"),
          "unseen": ("unseen", "Unseen categories")}
METRICS = {"success_rate": "Success rate (higher is better)", "emd": "EMD to the dataset's grasps (lower is better)"}


def is_grasp_eval(folder: Path) -> bool:
    try:
        return read_json(EvalFolder(folder).summary).get("task") == "grasp"
    except (OSError, UnicodeDecodeError, ValueError):
        return False


def load(folders: list[Path]) -> pl.DataFrame:

    frames = []
    for folder in folders:
        try:
            df = pl.read_parquet(EvalFolder(folder).episodes)
        except Exception as exc:  # polars raises its own types
            raise ReportError(f"{folder}: cannot read the evaluation ({exc})") from None
        need = {"method", "source", "interpolant", "steps", "seed", "object", "split", "success_rate", "emd"}
        if need - set(df.columns):
            raise ReportError(f"{EvalFolder(folder).episodes}: missing columns {sorted(need - set(df.columns))}")
        kinds = {r: source_kind(r).replace("grasp-heuristic", "heuristic") for r in df["source"].unique().to_list()}
        frames.append(df.with_columns(pl.col("source").replace_strict(kinds, return_dtype=pl.Utf8).alias("source_kind"),
                                      pl.lit(str(folder)).alias("eval")))
    return pl.concat(frames, how="diagonal_relaxed")


def cells(df: pl.DataFrame) -> pl.DataFrame:
    """(split, method, source_kind, interpolant, steps) -> per metric: mean, std and se; runs,
    seeds, objects.

    A training run is one evaluation folder (the `eval` column); x_rs is run r's mean over
    objects at evaluation seed s (R runs, S_r seeds each). mean = the mean of the x_rs; std =
    their spread (ddof 0: the paper's "± std over seeds", here over runs × seeds); se = the
    larger of the between-run standard error sd(x̄_r)/√R (ddof 1; it holds the training spread
    and the evaluation noise both) and the evaluation seeds' own, √(mean_r(s_r²/S_r)/R) with
    s_r² the variance (ddof 1) of run r's x_rs: the floor keeps R = 3 runs that happen to agree
    from claiming less noise than one run's seeds show (the demo's `se_with_runs` rule). None
    where neither exists (one run, one seed)."""
    keys = ["split", "method", "source_kind", "interpolant", "steps"]
    metrics = ("success_rate", "emd")
    if "eval" not in df.columns:            # one folder's rows: one run
        df = df.with_columns(pl.lit("").alias("eval"))
    per_seed = df.group_by(keys + ["eval", "seed"]).agg(*(pl.col(m).mean() for m in metrics),
                                                        pl.col("object").n_unique().alias("objects"))
    per_run = per_seed.group_by(keys + ["eval"]).agg(
        *(pl.col(m).mean().alias(f"{m}_run") for m in metrics),
        *((pl.col(m).var(ddof=1) / pl.len()).alias(f"{m}_within") for m in metrics))
    between = per_run.group_by(keys).agg(
        pl.len().alias("runs"),
        *((pl.col(f"{m}_run").std(ddof=1) / pl.len().sqrt()).alias(f"{m}_se_runs") for m in metrics),
        *((pl.col(f"{m}_within").mean() / pl.len()).sqrt().alias(f"{m}_se_eval") for m in metrics))
    c = per_seed.group_by(keys).agg(
        *(e for m in metrics for e in (pl.col(m).mean().alias(f"{m}_mean"), pl.col(m).std(ddof=0).alias(f"{m}_std"))),
        pl.col("seed").n_unique().alias("seeds"), pl.col("objects").max().alias("objects"))
    c = c.join(between, on=keys, how="left", nulls_equal=True)
    c = c.with_columns(*(pl.max_horizontal(f"{m}_se_runs", f"{m}_se_eval").alias(f"{m}_se") for m in metrics))
    return c.drop([f"{m}_se_{k}" for m in metrics for k in ("runs", "eval")])




def _label(col) -> str:
    m, s, i = col
    parts = [method_label(m)] + ([source_label(s)] if m not in METHODS or METHODS[m].uses_source else [])
    return " / ".join(parts + ([i[0].upper() + i[1:]] if i else []))


def grid(c: pl.DataFrame) -> tuple[list, list, dict]:
    """Columns, Ks, {(split, column, K): row}; bare sources fill K = 0 of their columns."""
    rows = list(c.iter_rows(named=True))
    refined = [r for r in rows if r["method"] != "source"]
    cols = {(r["method"], r["source_kind"], r["interpolant"]) for r in refined}
    out = {(r["split"], (r["method"], r["source_kind"], r["interpolant"]), r["steps"]): r for r in refined}
    for r in rows:
        if r["method"] == "source":
            homes = [col for col in cols if col[1] == r["source_kind"]] or [("source", r["source_kind"], "")]
            cols.update(homes)
            for col in homes:
                out[(r["split"], col, 0)] = r
    ddim = [col for col in cols if col[0] in METHODS and not METHODS[col[0]].uses_source]
    for (split, col, k), r in list(out.items()):  # DDIM's K = 0 is the Gaussian alone
        if k == 0 and col[1] == "gaussian":
            for d in ddim:
                out.setdefault((split, d, 0), r)
    cols = sorted(cols, key=lambda x: (method_order(x[0]), x[2] == "linear", source_order(x[1]), x[1], x[2]))
    return cols, sorted({k for _, _, k in out}), out


def _missing(x) -> bool:
    return x is None or (isinstance(x, float) and np.isnan(x))


def _fmt(m, s) -> str:
    """mean ± standard error; the mean alone where there is no error (one run, one seed)."""
    return "-" if _missing(m) else f"{m:.2f}" + ("" if _missing(s) else f" ± {s:.2f}")


def table(c: pl.DataFrame, metric: str, columns_filter=None, paper: bool = True) -> list[str]:
    cols, ks, g = grid(c)
    if columns_filter is not None:
        cols = [col for col in cols if columns_filter(col)]
    if not cols:
        return []
    lines = ["| | K | " + " | ".join(_label(col) for col in cols) + " |", "|---|---|" + "---|" * len(cols)]
    splits = [s for s in ("train", "test", "unseen") if any(k[0] == s for k in g)]
    for split in splits:
        group, name = GROUPS[split]
        for k in ks:
            row = [name, f"k={k}"]
            for col in cols:
                r = g.get((split, col, k))
                text = _fmt(r[f"{metric}_mean"], r[f"{metric}_se"]) if r else "-"
                ref = PAPER[metric].get((group, col, k)) if paper and split != "train" else None
                if ref is not None:
                    text += f" (paper {ref[0]:.2f} ± {ref[1]:.2f})"
                row.append(text)
            lines.append("| " + " | ".join(row) + " |")
    return lines


def versus(c: pl.DataFrame, baseline: str) -> list[str]:
    """Where BRIDGeR (each Power3 column) beats the method `baseline` and where it does not, per
    split and K >= 1: success higher (EMD lower) by more than two standard errors of the
    difference, √(se_a² + se_b²) with each cell's `se` (training runs and seeds, `cells`; a
    cell without one counts 0)."""
    cols, ks, g = grid(c)
    base = [col for col in cols if col[0] == baseline]
    ours = [col for col in cols if col[0] in METHODS and METHODS[col[0]].primary and col[2] == "power3"]
    if not base or not ours:
        return []
    lines = [f"## BRIDGeR against {method_label(baseline)}", "",
             f"Per split and K: BRIDGeR (Power3) minus {method_label(baseline)}; \"beats\" = better by more than two "
             "standard errors of the difference (training runs and evaluation seeds; success higher, EMD lower), "
             "\"loses\" = worse by as much.", "",
             "| | K | column | success diff ± se | EMD diff ± se | verdict |", "|---|---|---|---|---|---|"]
    for split in [s for s in ("test", "unseen") if any(k[0] == s for k in g)]:
        for k in (k for k in ks if k >= 1):
            b = g.get((split, base[0], k))
            for col in ours:
                r = g.get((split, col, k))
                if b is None or r is None:
                    continue
                verdict, diffs = [], []
                for metric, sign in (("success_rate", 1), ("emd", -1)):
                    d = r[f"{metric}_mean"] - b[f"{metric}_mean"]
                    se = np.sqrt(sum(0.0 if _missing(x[f"{metric}_se"]) else x[f"{metric}_se"] ** 2 for x in (r, b)))
                    word = "beats" if sign * d > 2 * se else "loses" if sign * d < -2 * se else "no clear difference"
                    verdict.append(f"{'success' if metric == 'success_rate' else 'EMD'}: {word}")
                    diffs.append(f"{d:+.3f} ± {se:.3f}")
                lines.append(f"| {GROUPS[split][1]} | k={k} | {_label(col)} | {diffs[0]} | {diffs[1]} | "
                             f"{'; '.join(verdict)} |")
    return lines + [""] if len(lines) > 6 else []      # no test or unseen cells to compare: no section


def markdown(c: pl.DataFrame) -> str:
    objects = int(c["objects"].max()) if c.height else 0
    trained = c.filter(pl.col("method") != "source")["runs"] if c.height else pl.Series([1])
    lo, hi = int(trained.min() or 1), int(trained.max() or 1)     # a report of other runs can mix counts
    runs = f"{lo}" if lo == hi else f"{lo}–{hi}"
    seeds = int(c["seeds"].max()) if c.height else 0
    out = ["# Grasp generation: success rate and EMD against diffusion steps K", "",
           f"Cells: mean ± standard error over {runs} training run{'s' if hi != 1 else ''} per model × {seeds} "
           f"evaluation seed{'s' if seeds != 1 else ''} of the per-seed mean over objects (the error includes the "
           "spread between training runs; none is shown where one run and one seed give none). "
           "K = 0 is the source alone (DDIM's: the "
           "Gaussian). Seen categories = the test split (new objects of the training categories); unseen = objects "
           "of categories never trained on. In parentheses: the paper's number for the same column and K "
           "(Tables VI / VII and the interpolant tables; ACRONYM in Isaac Gym, so a trend to compare, not a target).",
           f"At most {objects} objects per split.", ""]
    for metric, title in METRICS.items():
        out += [f"## {title} (layout of Table {'II / VI' if metric == 'success_rate' else 'VII'})", ""]
        out += table(c, metric, lambda col: col[2] != "linear") + [""]
    out += versus(c, "ddim") + versus(c, "se3dif")
    lin = [col for col in grid(c)[0] if col[2] == "linear"]
    if lin:
        for metric, title in METRICS.items():
            out += [f"## BRIDGeR Power3 vs Linear: {title}", ""]
            out += table(c, metric, lambda col: col[2] in ("power3", "linear")) + [""]
    return "\n".join(out) + "\n"


def plot(c: pl.DataFrame, path: Path) -> Path:
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    cols, ks, g = grid(c)
    splits = [s for s in ("train", "test", "unseen") if any(k[0] == s for k in g)]
    fig, axes = plt.subplots(2, len(splits), figsize=(5 * len(splits), 7), squeeze=False)
    for j, split in enumerate(splits):
        for i, metric in enumerate(METRICS):
            ax = axes[i, j]
            for n, col in enumerate(cols):
                pts = sorted((k, r) for (s, cc, k), r in g.items() if s == split and cc == col)
                if not pts:
                    continue
                x = [k for k, _ in pts]
                y = [r[f"{metric}_mean"] for _, r in pts]
                e = [0.0 if _missing(r[f"{metric}_se"]) else r[f"{metric}_se"] for _, r in pts]
                ax.errorbar(x, y, yerr=e, marker="o", ms=4, capsize=3, color=f"C{n % 10}",
                            ls="--" if col[2] == "linear" else "-", label=_label(col))
            ax.set_xscale("symlog", linthresh=1)
            ax.set_xticks(ks)
            ax.set_xticklabels([str(k) for k in ks])
            ax.set_xlabel("diffusion steps K")
            ax.set_ylabel("success rate" if metric == "success_rate" else "EMD")
            ax.set_title(GROUPS[split][1])
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
