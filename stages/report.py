"""`bridger report`: evaluation folders -> a table in the layout of the paper's Table I and a
success-against-K plot (pipeline/analysis/tables.py: the layout; pipeline/analysis/
grasp_tables.py: grasp evaluations).

    run(ReportConfig(inputs=("door-bridger-cvae", "eval-cvae-door")))   # -> $BRIDGER_RUNS/report

The layout of table.md and success_vs_steps.png is described in pipeline/analysis/tables.py.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.analysis import grasp_tables
from pipeline.analysis.tables import cells, load, markdown, plot
from pipeline.manifest import make_manifest, write_json
from pipeline.store import output_lock, runs_dir
from stages.common import StageError, atomic_dir
from stages.configs import ReportConfig  # the config, light: the CLI reads its defaults

KIND = "report"   # --overwrite replaces only an earlier report (its manifest.json's stage)


def _eval_folder(name: str) -> Path:
    for base in (Path(name), runs_dir() / name):
        for candidate in (base, base / "eval"):
            if (candidate / "episodes.parquet").is_file():
                return candidate
    raise StageError(f"{name}: no episodes.parquet in {Path(name)}, {Path(name) / 'eval'} or "
                     f"{runs_dir() / name} (run `bridger evaluate` first)")


def run(cfg: ReportConfig) -> Path:
    t0 = time.perf_counter()
    if not cfg.inputs:
        raise StageError("report: give at least one evaluation folder")
    folders = [_eval_folder(name) for name in cfg.inputs]
    grasp = [grasp_tables.is_grasp_eval(f) for f in folders]
    if any(grasp):  # grasp evaluations: Tables II / VI / VII (pipeline/analysis/grasp_tables.py)
        if not all(grasp):
            raise StageError("report: grasp and non-grasp evaluations cannot share one report: "
                             + ", ".join(str(f) for f, g in zip(folders, grasp) if not g))
        return _grasp_report(cfg, folders, t0)
    df, summaries = load(folders)
    c = cells(df)
    out = Path(cfg.out) if cfg.out else runs_dir() / "report"
    with output_lock(out), atomic_dir(out, overwrite=cfg.overwrite, kinds=KIND) as tmp:
        (tmp / "table.md").write_text(markdown(df, c))
        plot(df, c, tmp / "success_vs_steps.png")
        inputs = {f"eval{i}": Path(s["folder"]) / "episodes.parquet" for i, s in enumerate(summaries)}
        write_json(tmp / "cells.json", c.sort(["task", "method", "source_kind", "interpolant", "steps"]).to_dicts())
        write_json(tmp / "manifest.json", make_manifest("report", asdict(cfg), inputs=inputs,
                                                        wall_s=time.perf_counter() - t0,
                                                        figures={"cells": c.height}))
    return out


def _grasp_report(cfg: ReportConfig, folders: list[Path], t0: float) -> Path:
    """The grasp report of evaluation `folders` into cfg.out (default $BRIDGER_RUNS/report)."""
    df = grasp_tables.load(folders)
    c = grasp_tables.cells(df)
    out = Path(cfg.out) if cfg.out else runs_dir() / "report"
    with output_lock(out), atomic_dir(out, overwrite=cfg.overwrite, kinds=KIND) as tmp:
        (tmp / "table.md").write_text(grasp_tables.markdown(c))
        grasp_tables.plot(c, tmp / "grasp_vs_steps.png")
        write_json(tmp / "cells.json", c.sort(["split", "method", "source_kind", "interpolant", "steps"]).to_dicts())
        inputs = {f"eval{i}": f / "episodes.parquet" for i, f in enumerate(folders)}
        write_json(tmp / "manifest.json", make_manifest("report", {**asdict(cfg), "task": "grasp"}, inputs=inputs,
                                                        wall_s=time.perf_counter() - t0, figures={"cells": c.height}))
    return out
