"""`bridger evaluate` and `bridger report`."""
from __future__ import annotations

from typing import List, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.app import app, int_list
from pipeline.sources.kinds import refs_help
from stages.configs import EvalConfig, ReportConfig, comma_list, default_of

console = Console()


@app.command("evaluate")
def evaluate(
    target: str = typer.Argument(..., help="a run (folder under $BRIDGER_RUNS, or a path) or a bare source: "
                                           + refs_help()),
    task: Optional[str] = typer.Option(None, help="registered task, e.g. adroit-door, or grasp (with --dataset "
                                                  "for a bare grasp source) (default: the run's)"),
    steps: str = typer.Option(comma_list(default_of(EvalConfig, "steps")), help="diffusion steps K, comma-separated (a bare source: K = 0)"),
    sampler: Optional[str] = typer.Option(None, help="a BRIDGeR run: ode | sde | heun | published, instead of "
                                                     "the sampler it was trained with"),
    episodes: int = typer.Option(default_of(EvalConfig, "episodes"), help="episodes per seed"),
    seeds: str = typer.Option(comma_list(default_of(EvalConfig, "seeds")), help="evaluation seeds; episode e of seed s resets with s*10000+e"),
    envs: int = typer.Option(default_of(EvalConfig, "envs"), "--envs", help="environments stepped together (each one's chunk sampled on its own: the episodes do not depend on this)"),
    env_workers: int = typer.Option(default_of(EvalConfig, "env_workers"), "--env-workers", help="processes stepping environments, each its block of "
                                                             "the episodes (results as with 1)"),
    rerun: bool = typer.Option(default_of(EvalConfig, "rerun"), "--rerun", help="write rollouts.rrd (diffusion intermediates, actions, scene)"),
    rerun_episodes: int = typer.Option(default_of(EvalConfig, "rerun_episodes"), help="with --rerun: episodes of the first seed logged at every K"),
    camera_every: int = typer.Option(default_of(EvalConfig, "camera_every"), help="with --rerun: an offscreen camera frame every N env steps (slow)"),
    camera: Optional[str] = typer.Option(None, help="with --rerun: the camera to record (a model camera, e.g. "
                                                    "vil_camera, or 'free'); alone it means every step"),
    camera_size: str = typer.Option(default_of(EvalConfig, "camera_size"), help="with --camera: HEIGHTxWIDTH of the frames"),
    dataset: Optional[str] = typer.Option(None, help="bare sources: the dataset whose normaliser to use "
                                                     "(default: identity obs, the env's [-1, 1] actions)"),
    out: Optional[str] = typer.Option(None, help="output: name under $BRIDGER_RUNS or a path "
                                                 "(default RUN/eval or eval-SOURCE)"),
    device: str = typer.Option(default_of(EvalConfig, "device"), help="auto | cpu | cuda | cuda:N"),
    obs_horizon: Optional[int] = typer.Option(None, help="bare sources: observations seen (default: the task's)"),
    pred_horizon: Optional[int] = typer.Option(None, help="bare sources: actions per chunk"),
    action_horizon: Optional[int] = typer.Option(None, help="bare sources: actions executed per chunk"),
    threads: Optional[int] = typer.Option(None, help="torch intra-op threads (default on CPU: 1)"),
    grasps: int = typer.Option(default_of(EvalConfig, "grasps"), help="task grasp: grasps generated per object and seed"),
    split: str = typer.Option(comma_list(default_of(EvalConfig, "splits")), help="task grasp: object splits, comma list of train, test, unseen"),
    overwrite: bool = typer.Option(default_of(EvalConfig, "overwrite"), help="replace an existing output folder"),
) -> None:
    """Roll out a trained run (or a bare source, K = 0) and write episodes.parquet, summary.json.
    On a grasp run (or --task grasp --dataset D): N grasps per object, MuJoCo-tested, with EMD."""
    from stages import evaluate as stage  # noqa: PLC0415

    cfg = stage.EvalConfig(target=target, task=task, steps=int_list("--steps", steps), sampler=sampler,
                           episodes=episodes,
                           seeds=int_list("--seeds", seeds), envs=envs, env_workers=env_workers, rerun=rerun, rerun_episodes=rerun_episodes,
                           camera_every=camera_every, camera=camera, camera_size=camera_size, dataset=dataset, out=out, device=device,
                           obs_horizon=obs_horizon, pred_horizon=pred_horizon, action_horizon=action_horizon,
                           torch_threads=threads, grasps=grasps,
                           splits=tuple(x for x in split.replace(" ", "").split(",") if x), overwrite=overwrite)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("success {task.fields[rate]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=Console(stderr=True), transient=True) as bar:
        job = bar.add_task("episodes", total=None, rate="-")

        def progress(result, done, total, successes):  # grasp: result None, successes = the rate
            rate = successes if result is None else successes / done
            bar.update(job, completed=done, total=total, rate=f"{rate:.2f}")

        folder = stage.run(cfg, progress=progress)
    from pipeline.layout import EvalFolder, read_json  # noqa: PLC0415

    summary = read_json(EvalFolder(folder).summary)
    console.print(f"wrote {folder}")
    for k, v in summary["by_steps"].items():
        if summary.get("task") == "grasp":
            console.print(f"  K={k:>3}  success {v['success_mean']:.2f} ± {v['success_std']:.2f}  "
                          f"EMD {v['emd_mean']:.3f} ± {v['emd_std']:.3f}  collided {v['collided_mean']:.2f}  "
                          f"{v['time_per_batch_ms']:.1f} ms/batch")
            continue
        console.print(f"  K={k:>3}  success {v['success_mean']:.2f} ± {v['success_std']:.2f}  "
                      f"return {v['return_mean']:.1f}  roughness {v['roughness_mean']:.4f}  "
                      f"{v['time_per_chunk_ms']:.1f} ms/chunk")


@app.command("report")
def report(
    inputs: List[str] = typer.Argument(..., help="evaluation folders, or runs (their eval/ is used)"),
    out: Optional[str] = typer.Option(None, help="output folder (default $BRIDGER_RUNS/report)"),
    overwrite: bool = typer.Option(default_of(ReportConfig, "overwrite"), help="replace an earlier report at --out (never any other folder)"),
) -> None:
    """A table in the layout of the paper's Table I and a success-vs-K plot."""
    from stages import report as stage  # noqa: PLC0415

    folder = stage.run(stage.ReportConfig(inputs=tuple(inputs), out=out, overwrite=overwrite))
    png = next((p for p in (folder / "success_vs_steps.png", folder / "grasp_vs_steps.png") if p.is_file()), None)
    console.print(f"wrote {folder / 'table.md'} and {png}")
    console.print((folder / "table.md").read_text())
