"""The data-size figure's report (stages/datasize.py): the paper's numbers, report.md and
datasize.png from the rows the stage gathers."""
from __future__ import annotations

from pathlib import Path

from pipeline.analysis.tables import column_label
from pipeline.bridge.methods import get_method
from pipeline.settings import DATA_SIZES

# (method, source kind) of the figure's lines
COLUMNS = (("bridger", "cvae"), ("bridger", "heuristic"), ("residual", "cvae"), ("ddim", "gaussian"))

# The paper's door success at k = 80 (mean ± std over 3 seeds) for each data size, from its
# appendix Tables (table:full_d4rl_franka_{small,medium,large}_main, Door block, k = 80 row).
PAPER_DOOR_K80 = {
    "small": {("bridger", "cvae"): (0.14, 0.14), ("bridger", "heuristic"): (0.00, 0.00),
              ("residual", "cvae"): (0.00, 0.00), ("ddim", "gaussian"): (0.00, 0.00)},
    "medium": {("bridger", "cvae"): (0.18, 0.13), ("bridger", "heuristic"): (0.08, 0.06),
               ("residual", "cvae"): (0.16, 0.11), ("ddim", "gaussian"): (0.00, 0.00)},
    "large": {("bridger", "cvae"): (0.50, 0.14), ("bridger", "heuristic"): (0.63, 0.08),
              ("residual", "cvae"): (0.04, 0.06), ("ddim", "gaussian"): (0.05, 0.02)},
}


def _fmt(mean, std) -> str:
    return "-" if mean is None else f"{mean:.2f} ± {std:.2f}"


def report(rows: list[dict], sizes, k: int, budget: str, folders: dict) -> str:
    """report.md: a row per column, a cell per size (ours [successes/episodes] and the paper's)."""
    sizes = list(sizes)
    head = "| column | " + " | ".join(f"{s} ({DATA_SIZES[s]:,} windows)" for s in sizes) + " |"
    lines = [f"# Success against training data size: door, K = {k} ({budget} budget)", "",
             "Success rate ± standard error over every episode of the cell, the spread between training "
             "runs included (the larger of s/√R and √(p(1 − p)/n), for R runs whose rates have sample std s, n episodes), "
             "[successes / episodes] and the training runs pooled; the paper's number (mean ± std, "
             "its appendix tables, 3 seeds × 100 episodes) in parentheses.", "", head,
             "|---|" + "---|" * len(sizes)]
    for col in COLUMNS:
        cells = []
        for s in sizes:
            r = next(r for r in rows if (r["method"], r["source"], r["size"]) == (*col, s))
            paper = "" if r["paper_mean"] is None else f" (paper {_fmt(r['paper_mean'], r['paper_std'])})"
            n = "" if r["successes"] is None else f" [{r['successes']}/{r['episodes']}, {r['runs']} run" \
                + ("s" if r["runs"] != 1 else "") + "]"
            cells.append(_fmt(r["rate"], r["se"]) + n + paper)
        label = column_label((col[0], col[1], "power3" if get_method(col[0]).interpolates else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "![success against data size](datasize.png)", "",
              "Each size's full report (every cell, standard errors, how the numbers were made): "
              + ", ".join(f"[{s}]({folders[s]}/report.md)" for s in sizes) + "."]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], sizes, k: int, path: Path) -> None:
    """datasize.png: success at K against training windows, ours solid (± standard error), the paper's dashed."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    for i, col in enumerate(COLUMNS):
        mine = [r for r in rows if (r["method"], r["source"]) == col]
        label = column_label((col[0], col[1], "power3" if get_method(col[0]).interpolates else ""))
        xs = [r["windows"] for r in mine if r["rate"] is not None]
        ys = [r["rate"] for r in mine if r["rate"] is not None]
        es = [r["se"] for r in mine if r["rate"] is not None]       # the standard error, training spread included
        ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, color=f"C{i}", label=label)
        px = [r["windows"] for r in mine if r["paper_mean"] is not None]
        py = [r["paper_mean"] for r in mine if r["paper_mean"] is not None]
        ax.plot(px, py, ls="--", marker="x", color=f"C{i}", alpha=0.6)
    ax.set_xscale("log", base=2)
    ax.set_xticks([DATA_SIZES[s] for s in sizes], [f"{s}\n{DATA_SIZES[s]:,}" for s in sizes])
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("training windows")
    ax.set_ylabel(f"success at K = {k}")
    ax.set_title("door: ours (solid) and the paper's (dashed)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
