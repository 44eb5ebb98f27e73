"""`bridger train`: a dataset (and a source policy) -> $BRIDGER_RUNS/NAME/.

Data parallel: run it under torchrun, e.g.
    torchrun --nproc-per-node 2 --no-python bridger train DATASET ...
(each process takes its shards of every global batch; only rank 0 writes or prints).
"""
from __future__ import annotations

import contextlib
import math
import os
from typing import Optional

import typer
from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

from cli.app import app
from pipeline.errors import UserError
from pipeline.bridge.methods import names as method_names
from pipeline.sources.kinds import refs_help
from stages.configs import TrainRunConfig, comma_list, default_of

console = Console()


def _dims(text: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise UserError(f"--down-dims {text!r}: expected a comma list of integers, e.g. 64,128,256") from None
    if not dims or min(dims) < 1:
        raise UserError(f"--down-dims {text!r}: expected a comma list of positive integers")
    return dims


MAX_SEED = 2 ** 63 - 1      # torch and numpy take it; every seed derived from it is hashed (seed_for)


MAX_THREADS, MAX_POWER = 1024, 1000


def _check_numbers(seed: int, lr: float, weight_decay: float, gamma_scale: float, eps_scale: float,
                   threads: int | None = None, power: int = 3) -> None:
    """Numbers torch would refuse with a traceback, or train on into NaN: refused by name."""
    if threads is not None and not 1 <= threads <= MAX_THREADS:
        raise UserError(f"--threads {threads}: must be in [1, {MAX_THREADS}]")
    if not 1 <= power <= MAX_POWER:
        raise UserError(f"--power {power}: must be in [1, {MAX_POWER}] (α = (1−t)^m)")
    if not 0 <= seed <= MAX_SEED:
        raise UserError(f"--seed {seed}: must be in [0, {MAX_SEED}]")
    if not (math.isfinite(lr) and lr > 0):
        raise UserError(f"--lr {lr}: must be a finite number > 0")
    if not (math.isfinite(weight_decay) and weight_decay >= 0):
        raise UserError(f"--weight-decay {weight_decay}: must be a finite number >= 0")
    for option, value in (("--gamma-scale", gamma_scale), ("--eps-scale", eps_scale)):
        if not math.isfinite(value):
            raise UserError(f"{option} {value}: must be a finite number")


@contextlib.contextmanager
def _progress(enabled: bool):
    """A rich bar with the latest logged losses; yields the stage's progress callback."""
    if not enabled:
        yield None
        return
    with Progress(TextColumn("training"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TimeRemainingColumn(), TextColumn("{task.fields[losses]}"),
                  console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("train", total=None, losses="")

        def update(done: int, total: int, row: dict | None) -> None:
            fields = {}
            if row is not None:
                fields["losses"] = "  ".join(f"{k} {v:.4f}" for k, v in row.items()
                                             if k == "loss" or k.startswith("loss_")) + f"  lr {row['lr']:.2e}"
            bar.update(task, completed=done, total=total, **fields)
        yield update


@app.command("train")
def train(
    dataset: str = typer.Argument(..., help="dataset name under $BRIDGER_DATASETS, or a dataset folder"),
    method: str = typer.Option(default_of(TrainRunConfig, "method"), help=" | ".join(method_names())),
    source: Optional[str] = typer.Option(
       default_of(TrainRunConfig, "source"), help=f"bridger/residual start: {refs_help()} [default: gaussian]"),
    interpolant: str = typer.Option(default_of(TrainRunConfig, "interpolant"), help="linear | power (α = (1−t)^m)"),
    power: int = typer.Option(default_of(TrainRunConfig, "power"), help="m of the power interpolant"),
    gamma_scale: float = typer.Option(default_of(TrainRunConfig, "gamma_scale"), help="d in γ(t) = d·sqrt(2t(1−t))"),
    eps_scale: float = typer.Option(default_of(TrainRunConfig, "eps_scale"), help="c in ε(t) = c·(1−t) (the SDE sampler's diffusion)"),
    velocity: str = typer.Option(default_of(TrainRunConfig, "velocity"),
                                 help="bridger: what the network predicts: target (a1) | decomposed (v) | "
                                      "standard (b) | endpoints (a0, a1)"),
    score: Optional[bool] = typer.Option(None, "--score/--no-score",
                                         help="bridger: train the score head ŝ [default: where the sampler needs it "
                                              "(sde, published) or --gamma-scale >= 0.1]"),
    times: str = typer.Option(default_of(TrainRunConfig, "times"),
                              help="bridger: training times: uniform (t ~ U(0,1)) | beta (uniform in β(t))"),
    coupling: str = typer.Option(default_of(TrainRunConfig, "coupling"),
                                 help="bridger: which source draw a demonstrated chunk is trained with: "
                                      "independent (a0 ~ π0(·|obs)) | ot (minibatch optimal transport among a "
                                      "window's 8 nearest windows) | posterior (a CVAE's q(z|a1, obs); "
                                      "sampling always draws from the prior)"),
    sampler: str = typer.Option(default_of(TrainRunConfig, "sampler"),
                                help="bridger: jump | ode | sde | heun | published (recorded for evaluation; "
                                     "`bridger evaluate --sampler` overrides it; see README)"),
    prediction: str = typer.Option(default_of(TrainRunConfig, "prediction"),
                                   help="ddim: what the network predicts: sample (x0) | epsilon | v"),
    image: Optional[str] = typer.Option(default_of(TrainRunConfig, "image"),
                                        help="the camera the policy sees: its frames (the dataset's frames/CAMERA.parquet, "
                                             "`ingest --camera`) packed with the state into every observation, a CNN "
                                             "encoder trained end to end (net image); evaluation renders it live"),
    net: str = typer.Option(default_of(TrainRunConfig, "net"), help="unet | mlp (a grasp dataset always trains the pointnet net, "
                                         "window 1/1/1; --hidden/--depth size its MLP)"),
    down_dims: str = typer.Option(comma_list(default_of(TrainRunConfig, "down_dims")), help="U-Net widths per level, comma list"),
    hidden: int = typer.Option(default_of(TrainRunConfig, "hidden"), help="MLP width"),
    depth: int = typer.Option(default_of(TrainRunConfig, "depth"), help="MLP residual blocks"),
    steps: int = typer.Option(default_of(TrainRunConfig, "steps"), help="optimizer steps"),
    batch_size: int = typer.Option(default_of(TrainRunConfig, "batch_size"), help="global batch (split over processes and --grad-accum)"),
    lr: float = typer.Option(default_of(TrainRunConfig, "lr"), help="peak AdamW learning rate"),
    weight_decay: float = typer.Option(default_of(TrainRunConfig, "weight_decay"), help="AdamW weight decay"),
    warmup_steps: int = typer.Option(default_of(TrainRunConfig, "warmup_steps"), help="linear warm-up steps before the cosine decay"),
    grad_accum: int = typer.Option(default_of(TrainRunConfig, "grad_accum"), help="micro-batches per process per step"),
    obs_horizon: Optional[int] = typer.Option(default_of(TrainRunConfig, "obs_horizon"),
                                              help="observations the model sees (default: the task's, else 2)"),
    pred_horizon: Optional[int] = typer.Option(default_of(TrainRunConfig, "pred_horizon"),
                                               help="actions the model predicts (default: the task's, else 16)"),
    action_horizon: Optional[int] = typer.Option(default_of(TrainRunConfig, "action_horizon"),
                                                 help="actions executed of each prediction (default: the task's, else 8)"),
    windows: Optional[int] = typer.Option(None, help="train on this many windows (spread, seeded)"),
    episodes: Optional[int] = typer.Option(None, help="train on this many episodes (spread, seeded)"),
    seed: int = typer.Option(default_of(TrainRunConfig, "seed"), help="seed of the weights, the batch order and every sample"),
    log_every: int = typer.Option(default_of(TrainRunConfig, "log_every"), help="steps between rows of train.parquet"),
    checkpoint_every: int = typer.Option(default_of(TrainRunConfig, "checkpoint_every"), help="steps between resumable checkpoints"),
    device: str = typer.Option(default_of(TrainRunConfig, "device"), help="auto (CUDA when available) | cpu | cuda | cuda:N"),
    threads: Optional[int] = typer.Option(None, help="torch CPU threads [default: torch's]"),
    out: Optional[str] = typer.Option(None, "--out", help="run name under $BRIDGER_RUNS "
                                      "[default: DATASET-METHOD[-SOURCE]-sSEED]"),
    resume: bool = typer.Option(default_of(TrainRunConfig, "resume"), help="continue the interrupted run of this name"),
    overwrite: bool = typer.Option(default_of(TrainRunConfig, "overwrite"), help="replace a finished (or interrupted) run of this name"),
) -> None:
    """Train a BRIDGeR, DDIM or residual policy; write model.safetensors, config.json,
    normalizer.json, train.parquet and manifest.json under $BRIDGER_RUNS/NAME."""
    from stages import train as train_stage  # noqa: PLC0415  (torch: only when a command runs)

    _check_numbers(seed=seed, lr=lr, weight_decay=weight_decay, gamma_scale=gamma_scale, eps_scale=eps_scale,
                   threads=threads, power=power)
    cfg = train_stage.TrainRunConfig(
        dataset=dataset, method=method, source=source, interpolant=interpolant, power=power,
        gamma_scale=gamma_scale, eps_scale=eps_scale, velocity=velocity, score=score, times=times, coupling=coupling, sampler=sampler,
        prediction=prediction, image=image, net=net,
        down_dims=_dims(down_dims), hidden=hidden, depth=depth, steps=steps, batch_size=batch_size,
        lr=lr, weight_decay=weight_decay, warmup_steps=warmup_steps, grad_accum=grad_accum,
        obs_horizon=obs_horizon, pred_horizon=pred_horizon, action_horizon=action_horizon,
        windows=windows, episodes=episodes, seed=seed, log_every=log_every,
        checkpoint_every=checkpoint_every, device=device, threads=threads, out=out, resume=resume,
        overwrite=overwrite)
    main = int(os.environ.get("RANK", "0")) == 0
    with _progress(main) as progress:
        outcome = train_stage.train_and_save(cfg, progress)
    if main:
        last = outcome.history[-1]
        losses = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k == "loss" or k.startswith("loss_"))
        console.print(f"wrote {outcome.folder}: {cfg.steps} steps, {losses}")
