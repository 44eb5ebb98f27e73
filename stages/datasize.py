"""Stage `datasize`: the paper's data-size figure (Fig. "success under different training data
size", door, k = 80): the door-human setting's BRIDGeR (CVAE and heuristic, Power3), residual
(CVAE) and DDIM, each trained on small / medium / large = 1,250 / 2,500 / 5,000 windows of the
25 DAPG human demonstrations (pipeline/settings.DATA_SIZES), evaluated at K = 80.

    run(DataSizeConfig(demos="door-v0_demos.pickle"))  # -> $BRIDGER_RUNS/paper-datasize/report.md

Each size is one `bridger demo --setting door-human --data-size SIZE` run (stages/demo.py),
written beside the report as OUT-SIZE/ and skipped when current; this stage gathers their
cells into report.md (ours as rate ± standard error, the spread between training runs
included, and the paper's mean ± std over seeds), datasize.json and datasize.png.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

from pipeline.analysis.datasize_report import COLUMNS, PAPER_DOOR_K80, plot, report
from pipeline.bridge.methods import get_method
from pipeline.manifest import make_manifest, write_json
from pipeline.settings import DATA_SIZES
from pipeline.store import output_lock, runs_dir
from stages import demo as demo_stage
from stages.common import StageError, atomic_dir, check_out
from stages.configs import DataSizeConfig  # the config, light: the CLI reads its defaults
from stages.workflow import Log, Start, current

# the figure's lines, as Model.key (their (method, source kind) columns: datasize_report.COLUMNS)
MODELS = ("bridger-power-cvae", "bridger-power-heuristic", "residual-cvae", "ddim")


def out_folder(cfg: DataSizeConfig) -> Path:
    if cfg.out:
        return Path(cfg.out)
    return runs_dir() / ("paper-datasize" + ("" if cfg.budget == "default" else f"-{cfg.budget}"))


def _cell(stats: dict, col: tuple[str, str], k: int) -> dict | None:
    for c in stats["cells"]:
        if (c["method"], c["source"], c["K"]) == (*col, k) and (not get_method(c["method"]).interpolates
                                                             or str(c["interpolant"]).startswith("power")):
            return c
    return None


def run(cfg: DataSizeConfig, log: Log | None = None, start: Start | None = None) -> Path:
    log = log or (lambda _line: None)
    bad = [s for s in cfg.sizes if s not in DATA_SIZES]
    if bad or not cfg.sizes:
        raise StageError(f"--sizes: {bad[0] if bad else 'none given'}; expected some of {', '.join(DATA_SIZES)}")
    if cfg.steps < 1:
        raise StageError(f"--steps {cfg.steps}: must be at least 1")
    out = out_folder(cfg)
    with output_lock(out):              # one datasize run per report folder, for the whole run
        check_out(out, True, "datasize")
        return _run(cfg, out, log, start)


def _run(cfg: DataSizeConfig, out: Path, log: Log, start: Start | None) -> Path:
    t0 = time.perf_counter()
    stats, folders = {}, {}
    for size in cfg.sizes:
        log(f"== data size {size}: {DATA_SIZES[size]} windows")
        dcfg = demo_stage.DemoConfig(out=str(out.parent / f"{out.name}-{size}"), budget=cfg.budget,
                                     setting="door-human", demos=cfg.demos, data_size=size, steps=(cfg.steps,),
                                     train_seeds=cfg.train_seeds,
                                     models=MODELS, device=cfg.device, threads=cfg.threads, workers=cfg.workers,
                                     executor=cfg.executor, overwrite=cfg.overwrite)
        res = demo_stage.run(dcfg, log=log, start=start)
        folders[size] = res.folder
        stats[size] = json.loads((res.folder / "stats.json").read_text())
    inputs = {f"stats-{size}": folders[size] / "stats.json" for size in cfg.sizes}
    config = {k: v for k, v in asdict(cfg).items() if k not in ("overwrite", "workers", "executor")}
    if current(out, "datasize", config, inputs, overwrite=cfg.overwrite, needs=(out / "report.md",)):
        log(f"datasize: {out} is current, skipped")
        return out
    rows = []
    for col in COLUMNS:
        for size in cfg.sizes:
            c = _cell(stats[size], col, cfg.steps)
            paper = PAPER_DOOR_K80[size].get(col)
            rows.append({"method": col[0], "source": col[1], "size": size, "windows": DATA_SIZES[size],
                         "mean": None if c is None else c["seed_mean"], "std": None if c is None else c["seed_std"],
                         "rate": None if c is None else c["rate"], "se": None if c is None else c["se"],
                         "runs": None if c is None else c.get("runs", 1),
                         "successes": None if c is None else c["successes"],
                         "episodes": None if c is None else c["episodes"],
                         "paper_mean": paper[0] if paper else None, "paper_std": paper[1] if paper else None})
    with atomic_dir(out, overwrite=True, kinds="datasize") as tmp:
        write_json(tmp / "datasize.json", {"K": cfg.steps, "rows": rows, "runs": {s: str(f) for s, f in folders.items()}})
        plot(rows, cfg.sizes, cfg.steps, tmp / "datasize.png")
        (tmp / "report.md").write_text(report(rows, cfg.sizes, cfg.steps, cfg.budget, folders))
        write_json(tmp / "manifest.json", make_manifest("datasize", config, inputs=inputs,
                                                        wall_s=time.perf_counter() - t0))
    log(f"datasize: {out / 'report.md'}")
    return out
