"""`bridger grasp-study`: the reduced 6-DoF grasp study end to end (stages/grasp_study.py)."""
from __future__ import annotations

from typing import Optional

import typer
from rich.console import Console

from cli.app import app, int_list
from stages.configs import default_of
from stages.grasp_study import GraspStudyConfig  # light: no torch

console = Console(soft_wrap=True)


@app.command("grasp-study")
def grasp_study(
    budget: str = typer.Option(default_of(GraspStudyConfig, "budget"), help="tiny (seconds, for tests) | default (the measured run)"),
    out: Optional[str] = typer.Option(None, "--out", help="output folder [default: $BRIDGER_RUNS/grasp-study[-BUDGET]]"),
    gamma_scale: float = typer.Option(default_of(GraspStudyConfig, "gamma_scale"), help="d in γ(t) = d·sqrt(2t(1−t)) (the paper's grasp setting: 0.3)"),
    eps_scale: float = typer.Option(default_of(GraspStudyConfig, "eps_scale"), help="c in ε(t) = c·(1−t)"),
    sampler: str = typer.Option(default_of(GraspStudyConfig, "sampler"), help="BRIDGeR's sampler: jump | ode | sde | heun | published"),
    device: str = typer.Option(default_of(GraspStudyConfig, "device"), help="auto | cpu | cuda | cuda:N"),
    threads: int = typer.Option(default_of(GraspStudyConfig, "threads"), help="torch CPU threads for fitting and training"),
    seed: int = typer.Option(default_of(GraspStudyConfig, "seed"), help="seed of the dataset and the CVAE"),
    train_seeds: Optional[str] = typer.Option(None, help="train every model once per seed, comma list; cells pool the "
                                                         "runs and their standard errors include the spread between "
                                                         "them [default: the budget's: 0,1,2 for default, 0 for tiny]"),
    workers: Optional[int] = typer.Option(None, help="trainings side by side [default: one per core]"),
    executor: str = typer.Option(default_of(GraspStudyConfig, "executor"), help="local (worker processes) | ray (Ray tasks; RAY_ADDRESS: a cluster)"),
    overwrite: bool = typer.Option(default_of(GraspStudyConfig, "overwrite"), help="redo every stage even where its manifest is current"),
) -> None:
    """Procedural grasp dataset -> CVAE -> BRIDGeR (CVAE, heuristic, Gaussian; Power3 and Linear),
    DDIM, residual and SE(3)-DiF, each once per training seed -> evaluation at each K -> report
    (Tables II / VI / VII layout)."""
    from stages import grasp_study as stage  # noqa: PLC0415

    cfg = stage.GraspStudyConfig(budget=budget, out=out, gamma_scale=gamma_scale, eps_scale=eps_scale,
                                 sampler=sampler, device=device, threads=threads, seed=seed, workers=workers,
                                 train_seeds=None if train_seeds is None else int_list("--train-seeds", train_seeds),
                                 executor=executor, overwrite=overwrite)
    result = stage.run(cfg, log=lambda line: console.print(line))
    done = [k for k, v in result.skipped.items() if v]
    if done and len(done) == len(result.skipped):
        console.print("every stage was current; nothing was redone (pass --overwrite to redo)")
    console.print(f"wrote {result.report} ({result.wall_s:.0f} s)")
    console.print(result.report.read_text())
