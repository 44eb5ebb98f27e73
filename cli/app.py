"""The `bridger` command line. Parses options into stage configs; no logic of its own.

Each module under `cli/` adds its commands to `app`; `main` imports them all.
"""
from __future__ import annotations

import errno
import functools
import importlib
import os
import signal
import sys
import threading

import typer

os.environ.setdefault("RERUN_ANALYTICS", "false")
os.environ.setdefault("MUJOCO_GL", "egl")

class App(typer.Typer):
    """typer.Typer whose commands turn a UserError (pipeline/errors.py: bad input, a named file
    or option) into "Error: ..." on stderr and exit code 2, with no traceback. (The error type
    is our own: typer vendors click, so a click exception class from the click package would
    not be the one typer catches.)"""

    def command(self, *args, **kwargs):
        register = super().command(*args, **kwargs)

        def decorator(fn):
            register(_user_errors(fn))
            return fn
        return decorator

    def callback(self, *args, **kwargs):
        """A group's callback (`bridger datasets` with no subcommand runs one) is wrapped as
        a command is: its UserError is one line and exit 2 too, not a traceback."""
        register = super().callback(*args, **kwargs)

        def decorator(fn):
            register(_user_errors(fn))
            return fn
        return decorator


def _user_errors(fn):
    """`fn` with a UserError (or a full disk, a quota, a read-only or forbidden folder) turned
    into "Error: ..." on stderr and exit code 2, and SIGTERM into a clean exit."""
    @functools.wraps(fn)
    def run(*a, **kw):
        from pipeline.errors import UserError  # noqa: PLC0415

        previous = _exit_on_sigterm()
        try:
            return fn(*a, **kw)
        except UserError as exc:
            print(f"Error: {exc}", file=sys.stderr)
            raise typer.Exit(exc.exit_code) from None
        except OSError as exc:
            if exc.errno not in _FILESYSTEM_ERRORS:
                raise
            print(f"Error: {filesystem_message(exc)}", file=sys.stderr)
            raise typer.Exit(2) from None
        except MemoryError:
            print(f"Error: {OUT_OF_MEMORY}", file=sys.stderr)
            raise typer.Exit(2) from None
        except Exception as exc:
            from pipeline.atomic import disk_full  # noqa: PLC0415

            if _out_of_memory(exc):   # torch's allocators raise RuntimeError subclasses
                print(f"Error: {OUT_OF_MEMORY} ({str(exc).splitlines()[0][:200]})", file=sys.stderr)
                raise typer.Exit(2) from None
            reason = disk_full(exc)    # another writer's (safetensors, arrow) "no space left"
            if reason is None:
                raise
            print(f"Error: the disk is full ({reason}): {exc}; free some space and run it again",
                  file=sys.stderr)
            raise typer.Exit(2) from None
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
    return run


def filesystem_message(exc: OSError) -> str:
    """One line for a filesystem error that is the user's to fix: the file, what happened,
    and (a full disk, a quota) that nothing half-written was left."""
    where = f"{exc.filename}: " if exc.filename else ""
    what = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        what += " (the disk is full" + (" or the quota is used up" if exc.errno == errno.EDQUOT else "") \
                + "; free some space and run it again)"
    return f"{where}{what}; nothing half-written was left"


OUT_OF_MEMORY = ("out of memory: the options ask for more than this machine has (try a smaller --batch-size, "
                 "network, --envs or --env-workers); nothing half-written was left")


def _out_of_memory(exc: Exception) -> bool:
    """torch's CPU allocator ("DefaultCPUAllocator: can't allocate memory") or CUDA's
    (torch.OutOfMemoryError), whichever raised it."""
    text = str(exc)
    return isinstance(exc, RuntimeError) and (type(exc).__name__ == "OutOfMemoryError"
                                              or "can't allocate memory" in text or "out of memory" in text)


# a full disk, a quota, a read-only or forbidden folder: the user's to fix, not a bug
_FILESYSTEM_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}


def _exit_on_sigterm():
    """SIGTERM raises SystemExit(143) in the main thread, so that every `finally` and every
    atomic writer's clean-up runs (Python's default would end the process on the spot,
    leaving temporary folders behind). Returns the previous handler, None off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, lambda _sig, _frame: sys.exit(143))


app = App(
    name="bridger",
    help="BRIDGeR: refine a source policy into the expert's with stochastic interpolants.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version  # noqa: PLC0415
        try:
            v = version("bridger")
        except PackageNotFoundError:
            v = "unknown (not installed)"
        typer.echo(f"bridger {v}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")) -> None:
    """BRIDGeR: refine a source policy into the expert's with stochastic interpolants."""


def int_list(option: str, text: str) -> tuple[int, ...]:
    """A comma list of integers given to `option` ("0,1,2" -> (0, 1, 2)); a clear error otherwise."""
    from pipeline.errors import UserError  # noqa: PLC0415
    try:
        return tuple(int(p) for p in text.replace(" ", "").split(",") if p)
    except ValueError:
        raise UserError(f"{option} {text!r}: expected a comma list of integers") from None


def load_stage(name: str):
    """A stage module, imported when its command runs: stages load torch and MuJoCo, and
    `bridger --help` must not (tests/test_cli_startup.py)."""
    return importlib.import_module(f"stages.{name}")


COMMAND_MODULES = ["cli.toy", "cli.data", "cli.export", "cli.sources", "cli.train", "cli.evaluate", "cli.demo", "cli.grasp_study", "cli.grasp"]


def load_commands() -> typer.Typer:
    """Import every command module (each adds its commands to `app`) and return the app."""
    for name in COMMAND_MODULES:
        importlib.import_module(name)
    return app


def main() -> None:
    load_commands()()
