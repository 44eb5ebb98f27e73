"""`bridger export lerobot NAME --out DIR`: a dataset as another format's folder."""
from __future__ import annotations

from typing import Optional

import typer
from rich.console import Console

from cli.app import App, app, load_stage
from stages.configs import ExportConfig, default_of

console = Console()
export_app = App(help="Write a dataset in another format (lerobot: a LeRobot v3.0 dataset folder).",
                 no_args_is_help=True)
app.add_typer(export_app, name="export")


@export_app.command("lerobot")
def export_lerobot(
    name: str = typer.Argument(..., help="dataset name (or folder) under $BRIDGER_DATASETS"),
    out: str = typer.Option(..., "--out", help="the LeRobot dataset folder to write"),
    overwrite: bool = typer.Option(default_of(ExportConfig, "overwrite"), help="replace an earlier LeRobot folder at --out"),
    robot_type: Optional[str] = typer.Option(
       default_of(ExportConfig, "robot_type"), help="info.json robot_type (default: the task's robot, e.g. adroit_shadow_hand, franka_panda; "
                   "else null)"),
    task_text: Optional[str] = typer.Option(
       default_of(ExportConfig, "task_text"), "--task-text", help="LeRobot's task for every episode (default: the task's instruction sentence, "
                                  "else the dataset's task, env id or name)"),
    data_file_size_mb: float = typer.Option(
        float(default_of(ExportConfig, "data_files_size_in_mb")), "--data-file-size-mb", help="start a new data file before one reaches this size (LeRobot's default 100)"),
) -> None:
    """Write dataset NAME as a LeRobot v3.0 dataset folder; `bridger ingest lerobot:DIR` reads it back."""
    stage = load_stage("export")
    cfg = stage.ExportConfig(dataset=name, out=out, format="lerobot", overwrite=overwrite,
                             robot_type=robot_type, task_text=task_text,
                             data_files_size_in_mb=data_file_size_mb)
    folder = stage.run(cfg)
    console.print(f"wrote {folder} (LeRobot v3.0)")
