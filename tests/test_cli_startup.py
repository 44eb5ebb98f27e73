"""The CLI starts without the heavy libraries: --help and --version import no torch, MuJoCo
or rerun (each command imports its stage when it runs)."""
from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import version

import pytest

from cli.app import COMMAND_MODULES

HEAVY = ("torch", "mujoco", "rerun", "polars", "pyarrow", "gymnasium", "numpy")
PROBE = """
import json, sys
from cli.app import main
args, heavy = json.loads(sys.argv[1]), json.loads(sys.argv[2])
sys.argv = ["bridger", *args]
code = 0
try:
    main()
except SystemExit as exc:
    code = exc.code or 0
print(json.dumps({"code": code, "heavy": [m for m in heavy if m in sys.modules]}))
"""


def _probe(args: list[str]) -> tuple[dict, str]:
    out = subprocess.run([sys.executable, "-c", PROBE, json.dumps(args), json.dumps(HEAVY)],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1]), out


@pytest.mark.parametrize("args", [["--help"], ["train", "--help"], ["ingest", "--help"], ["evaluate", "--help"],
                                  ["demo", "--help"], ["datasets", "--help"], ["grasp-study", "--help"],
                                  ["export", "--help"], ["export", "lerobot", "--help"]])
def test_help_imports_nothing_heavy(args):
    result, out = _probe(args)
    assert result == {"code": 0, "heavy": []}, out


def test_version_prints_the_installed_version():
    result, out = _probe(["--version"])
    assert result == {"code": 0, "heavy": []}
    assert out.splitlines()[0] == f"bridger {version('bridger')}"


def test_every_command_module_is_light():
    for name in COMMAND_MODULES:
        code = f"import sys, {name}; print([m for m in {HEAVY!r} if m in sys.modules])"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        assert out.strip() == "[]", f"{name} imports {out.strip()} at import time"


def test_headless_view_prints_desktop_and_web_viewer_commands(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from cli.app import load_commands
    from tests.factories import tiny_rrd
    rrd = tiny_rrd(tmp_path / "x.rrd")      # view checks that it is a readable recording
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = CliRunner().invoke(load_commands(), ["view", str(rrd)])
    assert res.exit_code == 0, res.output
    assert f" {rrd}" in res.output and f"--web-viewer {rrd}" in res.output
