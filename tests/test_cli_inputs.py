"""Odd and hostile inputs to the CLI: each is exit 2 with a message naming the option or the
file, no traceback, and nothing half-written; two writers of one output cannot race."""
from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from pipeline.store import output_lock
from tests.cli import invoke
from tests.factories import MLP, SHORT, dapg_demos, write_tiny_dataset


def _fails(result, says: str) -> None:
    text = " ".join(result.output.split())
    assert result.exit_code == 2, result.output
    assert says in text and "Traceback" not in result.output, result.output


@pytest.mark.parametrize("name, says", [("abc\n", "--name 'abc\\n'"), ("x" * 300, "up to 100"),
                                        ("-x", "starting with a letter or digit")])
def test_bad_dataset_names(tmp_path, workdirs, name, says):
    _fails(invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", name), says)
    assert list(workdirs[0].iterdir()) == []


@pytest.mark.parametrize("args, says", [
    (["--fps", "-1"], "--fps -1.0: must be a finite number > 0"),
    (["--fps", "nan"], "--fps nan: must be a finite number > 0"),
    (["--fps", "0"], "--fps 0.0: must be a finite number > 0"),
])
def test_bad_fps(tmp_path, workdirs, args, says):
    _fails(invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", "x", *args), says)


def test_negative_action_noise(workdirs, shared_data):
    policy = shared_data / "adroit" / "dapg_policies" / "door-v0.pickle"
    _fails(invoke("ingest", "rollout:adroit-door", "--policy", f"dapg:{policy}", "--episodes", "1",
                  "--action-noise", "-1", "--name", "x"), "--action-noise -1.0: must be a finite number >= 0")


def test_dapg_folder_is_named_as_a_folder(tmp_path, workdirs):
    _fails(invoke("ingest", f"dapg:{tmp_path}", "--name", "x"), f"{tmp_path}: is a folder; dapg: takes a file")


@pytest.mark.parametrize("env", ["BRIDGER_RUNS", "BRIDGER_DATASETS"])
def test_roots_that_are_files(tmp_path, workdirs, monkeypatch, env):
    write_tiny_dataset(workdirs[0])
    afile = tmp_path / "afile"
    afile.write_text("")
    monkeypatch.setenv(env, str(afile))
    _fails(invoke("train", "tiny", *MLP, *SHORT, "--steps", "1", "--batch-size", "8"), f"{env}={afile}: is a file")


def test_unwritable_runs_folder_fails_before_training(workdirs, monkeypatch):
    """/sys refuses new folders even to root: the run fails at once, not after training."""
    write_tiny_dataset(workdirs[0])
    monkeypatch.setenv("BRIDGER_RUNS", "/sys/bridger-runs")
    _fails(invoke("train", "tiny", *MLP, *SHORT, "--steps", "1", "--batch-size", "8"),
           "/sys/bridger-runs: cannot write there")


@pytest.mark.parametrize("args, says", [(["--seeds", "-1"], "--seeds: seeds must be >= 0"),
                                        (["--seeds", "0,0"], "--seeds: 0,0 repeats a value"),
                                        (["--steps", "2,2"], "--steps: 2,2 repeats a value")])
def test_bad_evaluation_seeds_and_steps(workdirs, args, says):
    from tests.factories import tiny_run
    tiny_run(workdirs[1] / "tiny")
    _fails(invoke("evaluate", "tiny", "--episodes", "1", "--envs", "1", *args), says)


def test_a_second_writer_of_one_output_fails_at_once(workdirs):
    """While one process holds the output lock of runs/r, a second `bridger train --out r`
    exits 2 at once naming the holder, and trains nothing."""
    ds, runs = workdirs
    write_tiny_dataset(ds)
    with output_lock(runs / "r"):
        res = invoke("train", "tiny", *MLP, *SHORT, "--steps", "1", "--batch-size", "8", "--out", "r")
    _fails(res, "another bridger process is writing it (pid")
    assert not (runs / "r").exists()
    ok = invoke("train", "tiny", *MLP, *SHORT, "--steps", "1", "--batch-size", "8", "--out", "r")
    assert ok.exit_code == 0, ok.output


def test_the_lock_is_held_across_processes_and_stale_temporaries_go(tmp_path):
    """The lock is an OS file lock (a separate process sees it), and the next writer removes
    the temporary folders a killed writer left."""
    final = tmp_path / "out"
    (tmp_path / ".out.tmp-deadbeef").mkdir()
    (tmp_path / ".out.old-cafef00d").mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, %r)\n"
        "from pipeline.store import output_lock\n"
        "with output_lock(%r):\n    print('held', flush=True); time.sleep(30)\n") % (os.getcwd(), str(final))],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        from pipeline.store import StoreError as StageError
        with pytest.raises(StageError, match=f"pid {holder.pid}"):
            with output_lock(final):
                pass
    finally:
        holder.kill()
        holder.wait()
    with output_lock(final):
        assert not list(tmp_path.glob(".out.tmp-*")) and not list(tmp_path.glob(".out.old-*"))


def test_atomic_rename_refuses_a_folder_that_appeared_meanwhile(tmp_path):
    from pipeline.atomic import atomic_dir
    final = tmp_path / "d"
    with pytest.raises(FileExistsError):
        with atomic_dir(final) as tmp:
            (tmp / "a").write_text("mine")
            final.mkdir()
            (final / "b").write_text("theirs")
    assert sorted(p.name for p in final.iterdir()) == ["b"]
    assert [p.name for p in tmp_path.iterdir()] == ["d"]


def test_a_full_disk_is_a_clean_error(tmp_path, workdirs, monkeypatch):
    import errno

    from stages import ingest

    def full(folder, *a, **kw):
        (folder / "episodes.mcap").write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device", str(folder / "steps.parquet"))
    monkeypatch.setattr(ingest, "write_dataset", full)
    _fails(invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", "x"), "steps.parquet: No space left on device")
    assert [p.name for p in workdirs[0].iterdir() if not p.name.endswith(".lock")] == []


@pytest.mark.slow
def test_sigterm_during_evaluate_leaves_no_temporary_folder(workdirs):
    from tests.factories import tiny_run
    tiny_run(workdirs[1] / "tiny")
    env = {**os.environ, "BRIDGER_RUNS": str(workdirs[1]), "BRIDGER_DATASETS": str(workdirs[0])}
    bridger = os.path.join(os.path.dirname(sys.executable), "bridger")
    proc = subprocess.Popen([bridger, "evaluate", "tiny", "--steps", "1", "--episodes", "200", "--seeds", "0",
                             "--envs", "2"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tmp = workdirs[1] / "tiny"
    deadline = time.time() + 120
    while not list(tmp.glob(".eval.tmp-*")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert list(tmp.glob(".eval.tmp-*")), "the evaluation never started writing"
    time.sleep(3)   # past the env's imports (a signal inside gymnasium's import guard becomes its own error)
    proc.terminate()
    code = proc.wait(timeout=60)
    assert code == 143, proc.stderr.read()[-3000:]
    assert not list(tmp.glob(".eval.tmp-*")) and not (tmp / "eval").exists()
