"""`bridger toy`: the 2D synthetic design study (paper §IV-B, Figs. 3–6)."""
from __future__ import annotations

from typing import Optional

import typer

from cli.app import app
from stages.common import StageError


def _names(option: str, text: Optional[str]) -> Optional[tuple[str, ...]]:
    if text is None:
        return None
    return tuple(p.strip() for p in text.split(",") if p.strip())


def _numbers(option: str, text: Optional[str], kind) -> Optional[tuple]:
    if text is None:
        return None
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            out.append(kind(part))
        except ValueError:
            what = "integers" if kind is int else "numbers"
            raise StageError(f"{option}: {part!r} is not valid; accepted: a comma list of {what}") from None
    return tuple(out)


@app.command("toy")
def toy(
    out: str = typer.Option("runs/toy", "--out", help="Output folder (written atomically)."),
    preset: str = typer.Option("quick", "--preset", help="quick (the defaults, a few minutes) | paper (the full grid)."),
    targets: Optional[str] = typer.Option(None, "--targets", help="Comma list of ring, moons, checkerboard."),
    sources: Optional[str] = typer.Option(None, "--sources", help="Comma list of gaussian, narrow, shifted, blurred."),
    interpolants: Optional[str] = typer.Option(None, "--interpolants", help="Comma list of linear, power."),
    gamma_scales: Optional[str] = typer.Option(None, "--gamma-scales", help="Comma list of d > 0 in γ(t) = d·sqrt(2t(1−t))."),
    eps_scale: Optional[float] = typer.Option(None, "--eps-scale", help="c in ε(t) = c·(1 − t) [default: 1.0]."),
    steps: Optional[str] = typer.Option(None, "--steps", help="Comma list of sampling steps K >= 1."),
    seeds: Optional[str] = typer.Option(None, "--seeds", help="Comma list of seeds."),
    train_steps: Optional[int] = typer.Option(None, "--train-steps", help="Training steps per model."),
    n_samples: Optional[int] = typer.Option(None, "--n-samples", help="Samples per EMD evaluation."),
    no_ddim: bool = typer.Option(False, "--no-ddim", help="Skip the DDIM baseline."),
    sampler: Optional[str] = typer.Option(None, "--sampler", help="BRIDGeR sampler: jump | ode | sde | heun | published [default: jump]."),
    velocity: Optional[str] = typer.Option(None, "--velocity", help="What BRIDGeR's network predicts: target | decomposed | standard | endpoints [default: target]."),
    score: Optional[bool] = typer.Option(None, "--score/--no-score", help="Train BRIDGeR's score head [default: where the sampler needs it: sde, published]."),
    coupling: Optional[str] = typer.Option(None, "--coupling", help="BRIDGeR's training pairs: independent | ot (minibatch optimal transport) [default: independent]."),
    fig_steps: Optional[int] = typer.Option(None, "--fig-steps", help="K of the runs in the step-grid figures [default: 10]."),
    hidden: Optional[int] = typer.Option(None, "--hidden", help="MLP width [default: 128]."),
    fourier_scale: Optional[float] = typer.Option(None, "--fourier-scale", help="σ of 64 random Fourier features of the point fed to every model's MLP (Tancik et al. 2020); 0 = none [default: 0]."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Training batch (with --coupling ot: the size of each exact assignment) [default: 256]."),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads per model [default: 1]."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Models trained in parallel processes; 0 = one per core [default: 0]."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output folder."),
) -> None:
    """Train BRIDGeR on 2D targets from sources far to near, with both interpolants and
    several γ scales, sample at every K, and score by EMD (plus the DDIM baseline)."""
    from stages import toy as stage

    cfg = stage.ToyConfig.from_preset(
        preset, out=out, targets=_names("--targets", targets), sources=_names("--sources", sources),
        interpolants=_names("--interpolants", interpolants),
        gamma_scales=_numbers("--gamma-scales", gamma_scales, float), eps_scale=eps_scale,
        steps=_numbers("--steps", steps, int), seeds=_numbers("--seeds", seeds, int), train_steps=train_steps,
        n_samples=n_samples, ddim=False if no_ddim else None, sampler=sampler, velocity=velocity, score=score, coupling=coupling,
        fig_steps=fig_steps,
        hidden=hidden, fourier_scale=fourier_scale, batch_size=batch_size, threads=threads, workers=workers, overwrite=overwrite)
    path = stage.run(cfg)
    typer.echo(str(path))
