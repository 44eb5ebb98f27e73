"""The `bridger` command line. Parses options into stage configs; no logic of its own.

Each module under `cli/` adds its commands to `app`; `main` imports them all.
"""
from __future__ import annotations

import importlib
import importlib.util
import os

import typer

os.environ.setdefault("RERUN_ANALYTICS", "false")
os.environ.setdefault("MUJOCO_GL", "egl")

app = typer.Typer(
    name="bridger",
    help="BRIDGeR: refine a source policy into the expert's with stochastic interpolants.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

COMMAND_MODULES = ["cli.toy", "cli.data", "cli.sources", "cli.train", "cli.evaluate", "cli.demo", "cli.grasp_study", "cli.grasp"]


def load_commands() -> typer.Typer:
    """Import every command module (each adds its commands to `app`) and return the app."""
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name)
    return app


def main() -> None:
    load_commands()()
