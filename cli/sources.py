"""`bridger fit-source`: fit a source policy (the CVAE) on a dataset's training windows."""
from __future__ import annotations

from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cli.app import app
from pipeline.sources.kinds import SOURCE_KINDS, fit_kinds
from stages.configs import FitSourceConfig, default_of

console = Console(soft_wrap=True)  # paths stay whole on one line


@app.command("fit-source")
def fit_source(
    dataset: str = typer.Argument(..., help="dataset name under $BRIDGER_DATASETS, or a path to one"),
    kind: str = typer.Option(default_of(FitSourceConfig, "kind"), "--kind", help=f"source to fit: {' | '.join(fit_kinds())} (the others need no fit: {', '.join(k for k in SOURCE_KINDS if k not in fit_kinds())})"),
    out: Optional[str] = typer.Option(None, "--out", help="run name under $BRIDGER_RUNS (or a path) (default: KIND-DATASET)"),
    obs_horizon: Optional[int] = typer.Option(None, help="observations per window (default: the task's, else 2)"),
    pred_horizon: Optional[int] = typer.Option(None, help="actions predicted per window (default: the task's, else 16)"),
    action_horizon: Optional[int] = typer.Option(None, help="actions executed per window (default: the task's, else 8)"),
    steps: int = typer.Option(default_of(FitSourceConfig, "steps"), help="training steps"),
    batch_size: int = typer.Option(default_of(FitSourceConfig, "batch_size"), help="windows per step"),
    lr: float = typer.Option(default_of(FitSourceConfig, "lr"), help="peak AdamW learning rate (warm-up, then cosine to 0)"),
    latent_dim: int = typer.Option(default_of(FitSourceConfig, "latent_dim"), help="CVAE latent size"),
    hidden: int = typer.Option(default_of(FitSourceConfig, "hidden"), help="MLP width (1024 gives the paper's ~3M parameters)"),
    depth: int = typer.Option(default_of(FitSourceConfig, "depth"), help="hidden layers in the encoder and in the decoder"),
    beta: float = typer.Option(default_of(FitSourceConfig, "beta"), help="KL weight per action element (decoder variance beta/2)"),
    seed: int = typer.Option(default_of(FitSourceConfig, "seed"), help="seed of the weights, batches, latents and subsets"),
    windows: Optional[int] = typer.Option(None, help="keep this many training windows (spread evenly)"),
    episodes: Optional[int] = typer.Option(None, help="keep this many episodes (spread evenly)"),
    image: Optional[str] = typer.Option(default_of(FitSourceConfig, "image"), "--image", help="a CVAE that sees: this camera's frames (the dataset's frames/CAMERA.parquet) packed after each state, each encoded by a small CNN; use it where observations see (train --image CAMERA, or evaluate it bare: the frames rendered live)"),
    device: str = typer.Option(default_of(FitSourceConfig, "device"), help="auto | cpu | cuda[:N]"),
    threads: Optional[int] = typer.Option(default_of(FitSourceConfig, "threads"), help="torch CPU threads for the fit [default: torch's]"),
    overwrite: bool = typer.Option(default_of(FitSourceConfig, "overwrite"), help="refit and replace an existing run"),
) -> None:
    """Fit a source (the CVAE, or another kind with a fit) on DATASET into $BRIDGER_RUNS/NAME; use it
    as the source `KIND:NAME`."""
    from stages import fit_source as stage  # noqa: PLC0415  (torch is imported only when asked)

    cfg = stage.FitSourceConfig(dataset=dataset, kind=kind, out=out, obs_horizon=obs_horizon,
                                pred_horizon=pred_horizon, action_horizon=action_horizon, steps=steps,
                                batch_size=batch_size, lr=lr, latent_dim=latent_dim, hidden=hidden,
                                depth=depth, beta=beta, seed=seed, windows=windows, episodes=episodes,
                                image=image, device=device, threads=threads, overwrite=overwrite)
    with Progress(TextColumn("fitting {task.fields[kind]}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(),
                  console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("fit", total=steps, kind=kind, loss="-")

        def progress(step: int, row: dict) -> None:
            bar.update(task, completed=step + 1, loss=f"{row['loss']:.4f}")

        result = stage.run(cfg, progress=progress)
    from pipeline.store import runs_dir  # noqa: PLC0415

    in_runs = result.folder.resolve().parent == runs_dir().resolve()
    name = result.folder.name if in_runs else str(result.folder.resolve())
    if result.skipped:
        console.print(f"{result.folder}: up to date (same config and dataset; pass --overwrite to refit)")
    else:
        f = result.figures
        if {"params", "final_loss", "final_recon", "final_kl", "device"} <= f.keys():     # a network's fit
            console.print(f"wrote {result.folder}: {f['params']:,} parameters, {f['windows']} windows, "
                          f"final loss {f['final_loss']:.4f} (recon {f['final_recon']:.4f}, kl {f['final_kl']:.2f}) "
                          f"in {f['wall_s']:.1f} s on {f['device']}")
        else:
            shown = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in f.items()
                              if k != "wall_s")
            console.print(f"wrote {result.folder}: {shown} in {f['wall_s']:.1f} s")
    console.print(f"use it as the source {kind}:{name}")
