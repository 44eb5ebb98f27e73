"""`bridger ingest`, `bridger datasets [show|verify]` and `bridger view`."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cli.app import App, app, load_stage
from stages.configs import IngestConfig, default_of

console = Console()
datasets_app = App(help="List, inspect and verify datasets under $BRIDGER_DATASETS.",
                           invoke_without_command=True, no_args_is_help=False)
app.add_typer(datasets_app, name="datasets")


@contextlib.contextmanager
def progress_bars():
    """A rich progress display; yields `start(description, total) -> advance(n)`."""
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=Console(stderr=True), transient=True) as bar:
        def start(description: str, total: int | None):
            task = bar.add_task(description, total=total)
            return lambda n: bar.advance(task, n)
        yield start


@app.command()
def ingest(
    source: str = typer.Argument(..., help="dapg:PATH | minari:ID_OR_PATH | d4rl:PATH | lerobot:DIR | rollout:TASK"),
    name: str = typer.Option(..., "--name", help="dataset name: folder under $BRIDGER_DATASETS"),
    policy: Optional[str] = typer.Option(None, help="for rollout: the policy, dapg:PATH or scripted (the task's scripted expert)"),
    episodes: int = typer.Option(default_of(IngestConfig, "episodes"), help="for rollout: episodes to collect"),
    action_noise: Optional[float] = typer.Option(
       default_of(IngestConfig, "action_noise"), help="for rollout: Gaussian action noise sigma (default: the policy's exp(log_std), scripted: 0; 0 = mean)"),
    seed: int = typer.Option(default_of(IngestConfig, "seed"), help="for rollout: seed of episode 0 (episode k resets with seed+k)"),
    task: Optional[str] = typer.Option(None, help="registered task (e.g. adroit-door); checks dims"),
    obs_key: str = typer.Option(default_of(IngestConfig, "obs_key"), help="for Dict observations: the key to keep"),
    fps: Optional[float] = typer.Option(None, help="steps per second (default: the task's)"),
    license: Optional[str] = typer.Option(None, "--license", help="license note for meta.json"),
    overwrite: bool = typer.Option(default_of(IngestConfig, "overwrite"), help="replace an existing dataset of that name"),
    camera: Optional[str] = typer.Option(
       default_of(IngestConfig, "camera"), help="record this camera's frames (a model camera, e.g. vil_camera, or 'free'): rendered live "
                   "for rollout:, rebuilt from the initial states for dapg: door demos (needs MUJOCO_GL=egl headless)"),
    camera_size: str = typer.Option(default_of(IngestConfig, "camera_size"), help="with --camera: HEIGHTxWIDTH of the frames"),
) -> None:
    """Ingest demonstrations into $BRIDGER_DATASETS/NAME (episodes.mcap, steps.parquet, meta.json;
    initial_states.parquet and frames/CAMERA.parquet where there are any)."""
    ingest_stage, datasets_stage = load_stage("ingest"), load_stage("datasets")
    cfg = ingest_stage.IngestConfig(source=source, name=name, task=task, policy=policy,
                                    episodes=episodes, action_noise=action_noise, seed=seed,
                                    obs_key=obs_key, fps=fps, license=license, overwrite=overwrite,
                                    camera=camera, camera_size=camera_size)
    with progress_bars() as start:
        folder = ingest_stage.run(cfg, progress=start)
    meta = datasets_stage.show(folder.name)
    cams = meta.get("cameras") or {}
    console.print(f"wrote {folder}: {meta['num_episodes']} episodes, {meta['num_steps']} steps, "
                  f"obs {meta['obs_dim']}, action {meta['action_dim']}"
                  + "".join(f", camera {c} {v['height']}x{v['width']}" for c, v in cams.items()))


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


@datasets_app.callback()
def datasets_list(ctx: typer.Context) -> None:
    """List datasets with their size and source (run with no subcommand)."""
    if ctx.invoked_subcommand is not None:
        return
    datasets_stage = load_stage("datasets")
    rows = datasets_stage.list_datasets()
    if not rows:
        console.print(f"no datasets under {load_stage('ingest').datasets_dir()}")
        return
    table = Table("name", "env", "episodes", "steps", "size", "source")
    for r in rows:
        if "error" in r:
            table.add_row(escape(r["name"]), f"[red]{escape(r['error'])}[/red]", "", "", "", "")
        else:
            table.add_row(r["name"], str(r["env_id"]), str(r["episodes"]), str(r["steps"]),
                          _mb(r["size_bytes"]), str(r["source"]))
    console.print(table)


def _short(values: list, n: int = 4) -> str:
    head = ", ".join(f"{v:.4g}" for v in values[:n])
    return f"[{head}{', ...' if len(values) > n else ''}] ({len(values)})"


@datasets_app.command("show")
def datasets_show(name: str = typer.Argument(..., help="dataset name"),
                  json_out: bool = typer.Option(False, "--json", help="print meta.json as is")) -> None:
    """Print a dataset's meta.json readably."""
    meta = load_stage("datasets").show(name)
    if json_out:
        typer.echo(json.dumps(meta, indent=2))
        return
    for key, value in meta.items():
        if key == "stats":
            for column, stats in value.items():
                for stat, vals in stats.items():
                    console.print(f"  stats.{column}.{stat}: {_short(vals)}")
        elif isinstance(value, dict):
            console.print(f"{key}:")
            for k, v in value.items():
                console.print(f"  {k}: {v}")
        else:
            console.print(f"{key}: {value}")


@datasets_app.command("verify")
def datasets_verify(name: str = typer.Argument(..., help="dataset name")) -> None:
    """Re-read the MCAP, rebuild the table and check it equals steps.parquet and meta.json."""
    problems = load_stage("datasets").verify(name)
    if problems:
        for p in problems:
            console.print(f"[red]✗[/red] {p}")
        raise typer.Exit(1)
    console.print(f"[green]✓[/green] {name}: episodes.mcap, steps.parquet and meta.json agree")


def _rerun_binary() -> str:
    local = Path(sys.executable).with_name("rerun")
    return str(local) if local.exists() else (shutil.which("rerun") or "rerun")


@app.command()
def view(target: str = typer.Argument(..., help="dataset name, run name or folder, or a path to an .mcap or .rrd"),
         raw: bool = typer.Option(False, "--raw", help="a dataset: open its episodes.mcap as it is, not the "
                                                       "plotted recording")) -> None:
    """Open a dataset, a run's recording (rollouts.rrd, toy.rrd, grasps.rrd) or an .mcap/.rrd in the Rerun viewer; without a display, print the command."""
    path = load_stage("datasets").view_target(target, raw=raw)
    cmd = [_rerun_binary(), str(path)]
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        typer.echo("no display; open it with the desktop viewer:\n  " + " ".join(cmd)
                   + "\nor, over SSH, serve the web viewer and open the URL it prints (forward its port):\n  "
                   + " ".join([cmd[0], "--web-viewer", str(path)]))
        return
    subprocess.Popen(cmd, start_new_session=True)
    typer.echo(f"opened {path} in Rerun")
