"""Stages as jobs for pipeline/parallel.py: one training or one evaluation, run in a worker
process or inline, and the bookkeeping the settings that run many of them share (the demo,
the grasp study): one progress bar for all, what was skipped, how long each took."""
from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

from pipeline.store import threads
from stages import evaluate as evaluate_stage
from stages import train as train_stage
from pipeline.parallel import Job, run_jobs

Start = Callable[[str, "int | None"], Callable[[int], None]]   # (description, total) -> set_done(n)
Log = Callable[[str], None]


def train_job(tcfg: train_stage.TrainRunConfig, progress) -> dict:
    """One training, in a worker process (pipeline.parallel) or inline."""
    t0 = time.perf_counter()
    with threads(tcfg.threads):
        outcome = train_stage.train_and_save(replace(tcfg, overwrite=True),
                                             progress=lambda done, total, _row: progress(done, total))
    return {"folder": str(outcome.folder), "steps": tcfg.steps, "loss": outcome.history[-1].get("loss", float("nan")),
            "wall_s": time.perf_counter() - t0}


def evaluate_job(ecfg: evaluate_stage.EvalConfig, progress) -> dict:
    t0 = time.perf_counter()
    folder = evaluate_stage.run(ecfg, progress=lambda _res, done, total, _succ: progress(done, total))
    return {"folder": str(folder), "wall_s": time.perf_counter() - t0}


def evaluate_all(ecfgs: dict[str, evaluate_stage.EvalConfig], workers: int, skipped: dict, walls: dict, log: Log,
                 start: Start, executor: str = "local") -> list[Path]:
    """Run stages.evaluate for each config (each skipped by the stage itself when its manifest
    is current), `workers` at a time; the folders in the order given."""
    before = {label: _created(ecfg) for label, ecfg in ecfgs.items()}
    jobs = [Job(label, evaluate_job, (ecfg,)) for label, ecfg in ecfgs.items()]
    where = "on Ray" if executor == "ray" else f"{workers} at a time"
    results = run_jobs(jobs, workers, combined(start, f"evaluating ({where})", None), executor=executor)
    folders = []
    for label in ecfgs:
        folder = Path(results[label]["folder"])
        skipped[label] = before[label] is not None and before[label] == _manifest_created(folder)
        walls[label] = results[label]["wall_s"]
        summary = json.loads((folder / "summary.json").read_text())
        rates = ", ".join(f"K={k} {v['success_mean']:.2f}" for k, v in summary["by_steps"].items())
        log(f"evaluate: {folder} " + ("is current, skipped" if skipped[label] else f"({rates})"))
        folders.append(folder)
    return folders


def combined(start: Start, description: str, totals: dict[str, int] | None):
    """One progress bar for several jobs: the sum of what each has done (of the sum of totals)."""
    done: dict[str, int] = {}
    set_done = None

    def report(label: str, n: int | None, total: int | None) -> None:
        nonlocal set_done
        if set_done is None:
            set_done = start(description, sum(totals.values()) if totals else None)
        done[label] = (totals or {}).get(label, 1) if n is None else n     # None: the job finished
        set_done(sum(done.values()))
    return report


def _created(ecfg: evaluate_stage.EvalConfig) -> str | None:
    return _manifest_created(evaluate_stage.out_folder(ecfg))


def _manifest_created(folder: Path) -> str | None:
    try:
        return json.loads((folder / "manifest.json").read_text()).get("created")
    except (OSError, json.JSONDecodeError):
        return None
