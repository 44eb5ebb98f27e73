"""`bridger demo`: the whole pipeline on Adroit Door (stages/demo.py), with progress."""
from __future__ import annotations

import contextlib
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cli.app import app, int_list
from stages.configs import DataSizeConfig, DemoConfig, comma_list, default_of

console = Console(soft_wrap=True)  # paths stay whole on one line


@contextlib.contextmanager
def _progress():
    """A rich bar per stage; yields `start(description, total) -> set_done(n)`."""
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=Console(stderr=True, soft_wrap=True), transient=True) as bar:
        current = {}

        def start(description: str, total: int | None):
            if "task" in current:
                bar.remove_task(current["task"])
            task = current["task"] = bar.add_task(description, total=total)
            return lambda n: bar.update(task, completed=n)
        yield start, bar.console


@app.command("demo")
def demo(
    out: Optional[str] = typer.Option(None, "--out", help="output folder [default: $BRIDGER_RUNS/demo-door[-BUDGET]]"),
    budget: str = typer.Option(default_of(DemoConfig, "budget"), help="tiny (under a minute) | default (door-scripted: <= 15 min on "
                                                "2 cores) | paper (door-human, adroit-expert; hours)"),
    setting: str = typer.Option(default_of(DemoConfig, "setting"), help="door-scripted (the embedded scripted expert, nothing "
                                                       "downloaded) | door-human (the DAPG human demos, --demos) "
                                                       "| adroit-expert (DAPG expert rollouts, --policies) "
                                                       "| kitchen (the scripted Franka Kitchen expert) "
                                                       "| wipe (the wiping task, every model seeing the top camera)"),
    demos: Optional[str] = typer.Option(None, help="door-human: the DAPG demonstrations pickle"),
    policies: Optional[str] = typer.Option(None, help="adroit-expert: folder of the DAPG expert policies "
                                                      "(door-v0.pickle, hammer-v0.pickle, ...)"),
    tasks: str = typer.Option(comma_list(default_of(DemoConfig, "tasks")),
                              help="adroit-expert: comma-separated tasks"),
    sampler: str = typer.Option(default_of(DemoConfig, "sampler"), help="BRIDGeR's sampler: jump | ode | sde | heun | published"),
    velocity: str = typer.Option(default_of(DemoConfig, "velocity"), help="what BRIDGeR's network predicts: target | decomposed | "
                                                              "standard | endpoints"),
    prediction: str = typer.Option(default_of(DemoConfig, "prediction"), help="what DDIM's network predicts: sample | epsilon | v"),
    gamma_scale: float = typer.Option(default_of(DemoConfig, "gamma_scale"), help="d in γ(t) = d·sqrt(2t(1−t))"),
    eps_scale: float = typer.Option(default_of(DemoConfig, "eps_scale"), help="c in ε(t) = c·(1−t) (the SDE's diffusion; unused by the ODE)"),
    device: str = typer.Option(default_of(DemoConfig, "device"), help="auto | cpu | cuda | cuda:N"),
    threads: int = typer.Option(default_of(DemoConfig, "threads"), help="torch CPU threads for fitting and training (evaluation uses 1); "
                                        "more than 1 is slower on a loaded machine"),
    workers: Optional[int] = typer.Option(None, help="independent stages (trainings, evaluations) run side by "
                                                     "side, this many at a time [default: one per core]"),
    data_size: Optional[str] = typer.Option(None, help="train the CVAE and every model on this many windows "
                                                       "(spread over the data): small (1250) | medium (2500) | "
                                                       "large (5000) | a number [default: all]"),
    steps: Optional[str] = typer.Option(None, help="K to evaluate, comma list [default: the budget's]"),
    models: Optional[str] = typer.Option(None, help="which columns, comma list of e.g. bridger-power-cvae, "
                                                    "residual-cvae, ddim [default: the setting's all]"),
    executor: str = typer.Option(default_of(DemoConfig, "executor"), help="where trainings and evaluations run: local (worker processes) | "
                                               "ray (Ray tasks; RAY_ADDRESS selects a cluster)"),
    train_seeds: Optional[str] = typer.Option(None, help="train every model once per seed, comma list (the paper: "
                                                         "0,1,2); cells pool the runs and their standard errors "
                                                         "include the spread between them [default: the budget's: "
                                                         "0,1,2 for the door demo's default, else 0]"),
    overwrite: bool = typer.Option(default_of(DemoConfig, "overwrite"), help="redo every stage even where its manifest is current"),
) -> None:
    """Collect demonstrations, fit the CVAE, train BRIDGeR and DDIM (the default budget: from
    the CVAE + noise, three training seeds each; --models adds the heuristic, the Gaussian and
    couplings), evaluate at each K and report, on AdroitHandDoor-v1. Each stage is skipped
    when its manifest is current."""
    from stages import demo as stage  # noqa: PLC0415

    cfg = stage.DemoConfig(out=out, budget=budget, setting=setting, demos=demos, policies=policies,
                           tasks=tuple(t.strip() for t in tasks.split(",") if t.strip()), sampler=sampler,
                           velocity=velocity, prediction=prediction, gamma_scale=gamma_scale, eps_scale=eps_scale,
                           device=device, threads=threads, workers=workers, data_size=data_size, executor=executor,
                           train_seeds=None if train_seeds is None else int_list("--train-seeds", train_seeds),
                           steps=None if steps is None else int_list("--steps", steps),
                           models=None if models is None else tuple(m.strip() for m in models.split(",") if m.strip()),
                           overwrite=overwrite)
    with _progress() as (start, bar_console):
        result = stage.run(cfg, log=lambda line: bar_console.print(line), start=start)
    done = [k for k, v in result.skipped.items() if v]
    console.print(f"demo finished in {result.wall_s:.0f} s; {len(done)} of {len(result.skipped)} stages "
                  f"skipped (manifests current)" + (" - all of them" if len(done) == len(result.skipped) else ""))
    console.print(f"report:  {result.report}")
    console.print(f"table:   {result.table}")
    console.print(f"plot:    {result.plot}")
    console.print(f"rerun:   {result.rerun}  (open with `bridger view {result.rerun}`)")


@app.command("datasize")
def datasize(
    demos: str = typer.Option(..., help="the DAPG door demonstrations pickle (door-v0_demos.pickle)"),
    out: Optional[str] = typer.Option(None, "--out", help="report folder [default: $BRIDGER_RUNS/paper-datasize"
                                                          "[-BUDGET]]; each size's run goes beside it as OUT-SIZE"),
    budget: str = typer.Option(default_of(DataSizeConfig, "budget"), help="the door-human setting's budget: tiny | default | paper"),
    sizes: str = typer.Option(comma_list(default_of(DataSizeConfig, "sizes")), help="data sizes, comma list"),
    steps: int = typer.Option(default_of(DataSizeConfig, "steps"), help="the K of the figure"),
    train_seeds: Optional[str] = typer.Option(None, help="train every model once per seed, comma list; cells pool "
                                                         "the runs [default: the budget's: 0,1,2 for default]"),
    device: str = typer.Option(default_of(DataSizeConfig, "device"), help="auto | cpu | cuda | cuda:N"),
    threads: int = typer.Option(default_of(DataSizeConfig, "threads"), help="torch CPU threads for fitting and training"),
    workers: Optional[int] = typer.Option(None, help="stages side by side [default: one per core]"),
    executor: str = typer.Option(default_of(DataSizeConfig, "executor"), help="local | ray (RAY_ADDRESS selects a cluster)"),
    overwrite: bool = typer.Option(default_of(DataSizeConfig, "overwrite"), help="redo every stage even where its manifest is current"),
) -> None:
    """The paper's data-size figure on door: BRIDGeR (CVAE, heuristic), residual and DDIM trained
    on 1,250 / 2,500 / 5,000 windows of the human demos, success at K = 80 beside the paper's."""
    from stages import datasize as stage  # noqa: PLC0415

    cfg = stage.DataSizeConfig(demos=demos, out=out, budget=budget, steps=steps, device=device, threads=threads,
                               train_seeds=None if train_seeds is None else int_list("--train-seeds", train_seeds),
                               workers=workers, overwrite=overwrite, executor=executor,
                               sizes=tuple(s.strip() for s in sizes.split(",") if s.strip()))
    with _progress() as (start, bar_console):
        folder = stage.run(cfg, log=lambda line: bar_console.print(line), start=start)
    console.print(f"report:  {folder / 'report.md'}")
    console.print(f"plot:    {folder / 'datasize.png'}")
