"""Hostile processes and numbers: a failing job in a worker pool, a killed parent, an output
deleted behind a manifest's back, an unreachable Ray cluster, numeric options out of range.
Each case: one line naming the file or option, exit 2, nothing left running or half-written."""
from __future__ import annotations

import time
from pathlib import Path

import pytest

from pipeline.errors import UserError
from pipeline.parallel import Job, run_jobs

REPO = Path(__file__).resolve().parent.parent


class _JobError(UserError):
    pass


def _job_fails(progress):
    time.sleep(0.2)
    raise _JobError("job b: this job's own message")


def _sleeps(seconds, progress):
    time.sleep(seconds)
    return seconds


def _killed(progress):
    import os
    import signal

    time.sleep(0.2)
    os.kill(os.getpid(), signal.SIGKILL)      # as the kernel's OOM killer would


def _nested(seconds, progress):
    """A job that runs two jobs of its own in workers (as the demo's evaluations may)."""
    return run_jobs([Job("x", _sleeps, (seconds,)), Job("y", _sleeps, (seconds,))], workers=2)


# --- 2. a failed job in the pool: its own error, not CancelledError -----------------------------

def test_pool_raises_the_failing_jobs_own_error():
    """Six jobs on two workers: the second fails while the first still runs and the last ones
    wait; those are cancelled, and the error raised is the failing job's own."""
    jobs = [Job("a", _sleeps, (2.0,)), Job("b", _job_fails, ())] + [Job(f"c{i}", _sleeps, (0.1,)) for i in range(4)]
    with pytest.raises(_JobError, match="this job's own message"):
        run_jobs(jobs, workers=2)


def test_a_worker_killed_mid_job_is_one_line_naming_the_job():
    """A worker killed by a signal (the OOM killer, say) is BrokenProcessPool in the parent: it
    becomes a UserError naming the job and what to try, not a traceback."""
    jobs = [Job("a", _sleeps, (1.0,)), Job("train big", _killed, ())]
    with pytest.raises(UserError, match="train big.*died"):
        run_jobs(jobs, workers=2)


# --- 3. a manifest is current only while the outputs it describes are intact ------------------

def test_manifest_is_not_current_once_an_output_is_gone_or_changed(tmp_path):
    from pipeline.manifest import make_manifest, manifest_is_current, write_json

    out = tmp_path / "out"
    (out / "sub").mkdir(parents=True)
    (out / "model.safetensors").write_bytes(b"weights")
    (out / "sub" / "episodes.parquet").write_bytes(b"rows")
    write_json(out / "manifest.json", make_manifest("train", {"a": 1}))
    assert manifest_is_current(out, "train", {"a": 1})
    (out / "later.txt").write_text("written after the manifest")      # not the manifest's: no matter
    assert manifest_is_current(out, "train", {"a": 1})
    (out / "sub" / "episodes.parquet").write_bytes(b"ROWS")             # same size, other bytes
    assert not manifest_is_current(out, "train", {"a": 1})
    (out / "sub" / "episodes.parquet").write_bytes(b"rows")
    assert manifest_is_current(out, "train", {"a": 1})
    (out / "model.safetensors").unlink()
    assert not manifest_is_current(out, "train", {"a": 1})


def test_a_run_whose_weights_were_deleted_is_not_current(workdirs):
    from stages import train as train_stage
    from tests.cli import invoke
    from tests.factories import write_tiny_dataset

    ds, runs = workdirs
    write_tiny_dataset(ds)
    cfg = train_stage.TrainRunConfig(dataset="tiny", method="ddim", net="mlp", hidden=32, depth=1, threads=1,
                                     obs_horizon=2, pred_horizon=8, action_horizon=4, steps=4, batch_size=8,
                                     log_every=2, out="r")
    train_stage.train_and_save(cfg)
    assert train_stage.is_current(cfg)
    (runs / "r" / "model.safetensors").unlink()
    assert not train_stage.is_current(cfg)


def test_an_evaluation_whose_episodes_were_deleted_is_not_skipped(workdirs):
    """Not "current, skipped": without --overwrite the damaged folder is refused (exit 2,
    named, left as it is); with it the evaluation is redone."""
    from tests.cli import invoke
    from tests.factories import tiny_run

    tiny_run(workdirs[1] / "tiny")
    args = ("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--envs", 1, "--out", "e")
    assert invoke(*args).exit_code == 0
    out = workdirs[1] / "e"
    (out / "episodes.parquet").unlink()
    res = invoke(*args)
    assert res.exit_code == 2 and str(out) in res.output and not (out / "episodes.parquet").exists(), res.output
    res = invoke(*args, "--overwrite")
    assert res.exit_code == 0 and (out / "episodes.parquet").is_file(), res.output


# --- 5. numeric options out of range: exit 2 naming the option, nothing written ----------------

def _fails(result, says: str) -> None:
    text = " ".join(result.output.replace("│", " ").split())
    assert result.exit_code == 2, result.output + repr(result.exception)
    assert says in text and "Traceback" not in result.output, result.output


@pytest.mark.parametrize("fps", ["1e-12", "1e-9", "1e12"])
def test_ingest_fps_whose_log_times_do_not_fit(tmp_path, workdirs, fps):
    """MCAP log times are r / fps in uint64 nanoseconds: a tiny fps overflows them, a huge one
    makes every step's time the same."""
    from tests.cli import invoke
    from tests.factories import dapg_demos

    _fails(invoke("ingest", f"dapg:{dapg_demos(tmp_path)}", "--name", "x", "--fps", fps), "--fps")
    assert list(workdirs[0].iterdir()) == []


@pytest.mark.parametrize("args, says", [
    (["--seed", str(2 ** 64)], "--seed"), (["--seed", str(2 ** 63)], "--seed"),
    (["--weight-decay", "nan"], "--weight-decay"), (["--weight-decay", "inf"], "--weight-decay"),
    (["--weight-decay", "-1"], "--weight-decay"), (["--lr", "inf"], "--lr"), (["--lr", "nan"], "--lr"),
    (["--gamma-scale", "inf"], "--gamma-scale"), (["--eps-scale", "inf"], "--eps-scale"),
    (["--threads", str(2 ** 40)], "--threads"), (["--power", str(2 ** 70)], "--power"),
])
def test_train_numbers_out_of_range(workdirs, args, says):
    from tests.cli import invoke
    from tests.factories import MLP, SHORT, write_tiny_dataset

    write_tiny_dataset(workdirs[0])
    _fails(invoke("train", "tiny", *MLP, *SHORT, "--steps", "2", "--batch-size", "8", "--out", "r", *args), says)
    assert list(workdirs[1].iterdir()) == []


def test_train_largest_seed_is_accepted(workdirs):
    from tests.cli import invoke
    from tests.factories import MLP, SHORT, write_tiny_dataset

    write_tiny_dataset(workdirs[0])
    res = invoke("train", "tiny", *MLP, *SHORT, "--steps", "2", "--batch-size", "8", "--out", "r",
                 "--seed", str(2 ** 63 - 1))
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("seeds", ["461168601842738790", str(2 ** 63 // 10000)])
def test_evaluate_seeds_whose_episode_keys_overflow(workdirs, seeds):
    """Episode keys are seed * 10000 + episode, int64 in episodes.parquet and the generators."""
    from tests.cli import invoke
    from tests.factories import tiny_run

    tiny_run(workdirs[1] / "tiny")
    _fails(invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", seeds, "--out", "e"), "--seeds")
    assert not (workdirs[1] / "e").exists()


@pytest.mark.parametrize("key, value", [("env_id", 5), ("task", ["adroit-door"]), ("window", "big"),
                                        ("dataset", 3), ("obs_dim", "39"), ("source", {"a": 1})])
def test_evaluate_run_config_of_the_wrong_types(workdirs, key, value):
    import json

    from tests.cli import invoke
    from tests.factories import tiny_run

    run = tiny_run(workdirs[1] / "tiny")
    conf = json.loads((run / "config.json").read_text())
    conf[key] = value
    (run / "config.json").write_text(json.dumps(conf))
    _fails(invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--out", "e"),
           f"{run / 'config.json'}")
    res = invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--out", "e")
    assert key in " ".join(res.output.split()), res.output
    assert not (workdirs[1] / "e").exists()


# --- 4. an unreachable Ray cluster: a bounded wait and one line naming RAY_ADDRESS -------------

def test_unreachable_ray_address_is_a_prompt_error_naming_it(tmp_path):
    """RAY_ADDRESS=127.0.0.1:1 (loopback; nothing listens on port 1): exit 2 naming RAY_ADDRESS,
    well within a minute (ray.init alone retries "Failed to connect to GCS" for many minutes)."""
    pytest.importorskip("ray", reason="the optional extra .[ray] (make install installs it)")
    import os
    import subprocess
    import sys

    code = ("import sys\n"
            "from pipeline.errors import UserError\n"
            "from pipeline.parallel import Job, run_jobs\n"
            "try:\n"
            "    run_jobs([Job('a', print, ())], 1, executor='ray')\n"
            "except UserError as exc:\n"
            "    print('Error:', exc)\n"
            "    sys.exit(exc.exit_code)\n")
    env = {**os.environ, "RAY_ADDRESS": "127.0.0.1:1"}
    t0 = time.monotonic()
    try:
        res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=100,
                             cwd=str(REPO))
    except subprocess.TimeoutExpired:
        pytest.fail("run_jobs on Ray with an unreachable RAY_ADDRESS still waits after 100 s")
    assert time.monotonic() - t0 < 60
    assert res.returncode == 2, res.stdout + res.stderr
    assert "RAY_ADDRESS=127.0.0.1:1" in res.stdout and "Traceback" not in res.stderr, res.stdout + res.stderr


@pytest.mark.parametrize("address", ["127.0.0.1", "127.0.0.1:x", "ray://127.0.0.1:99999"])
def test_malformed_ray_address_is_named(address):
    from pipeline.parallel import probe_ray_address

    with pytest.raises(UserError, match=f"RAY_ADDRESS={address}: expected HOST:PORT"):
        probe_ray_address(address)


# --- 1. kill -9 of the parent: no worker outlives it ------------------------------------------

def _children() -> dict[int, list[int]]:
    """{ppid: [pid, ...]} of every live (not zombie) process, from /proc."""
    import os

    out: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            stat = open(f"/proc/{name}/stat").read()
        except OSError:
            continue
        state, ppid = stat.rpartition(")")[2].split()[:2]
        if state not in ("Z", "X"):
            out.setdefault(int(ppid), []).append(int(name))
    return out


def _descendants(pid: int) -> set[int]:
    tree, seen, todo = _children(), set(), [pid]
    while todo:
        for child in tree.get(todo.pop(), []):
            if child not in seen:
                seen.add(child)
                todo.append(child)
    return seen


def _cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _kill_9_leaves_nothing(proc, workers: int, start_within: float, settle: float, running=True) -> None:
    """Wait until `proc` has `workers` pool workers (spawn_main children at any depth), let them
    work `settle` s, kill -9 `proc`, and assert that none of its descendants is alive 5 s
    later; whatever is left is killed either way."""
    import os
    import signal

    started: set[int] = set()
    try:
        deadline, found = time.monotonic() + start_within, []
        while time.monotonic() < deadline and proc.poll() is None:
            found = [p for p in _descendants(proc.pid) if "spawn_main" in _cmdline(p)]
            if len(found) >= workers:
                break
            time.sleep(0.2)
        assert len(found) >= workers, f"{workers} workers never started ({len(found)}; exit {proc.poll()})"
        time.sleep(settle)
        started |= _descendants(proc.pid)
        if running:
            assert all(_alive(p) for p in found), "a worker ended before the kill"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(_alive(p) for p in started):
            time.sleep(0.1)
        left = {p: _cmdline(p)[:120] for p in started if _alive(p)}
        assert not left, f"alive 5 s after the parent's kill -9: {left}"
    finally:                                   # whatever this test started and is still there goes
        started |= _descendants(proc.pid) if proc.poll() is None else set()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in started:
            if _alive(p):
                os.kill(p, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the children through /proc (Linux)")
def test_kill_9_of_evaluate_leaves_no_env_worker_alive(tmp_path):
    """`bridger evaluate --env-workers 2`, killed with SIGKILL while its two workers step their
    episodes: within 5 s no process it started (workers, queue helpers, resource tracker) lives."""
    import os
    import subprocess

    from tests.factories import tiny_run

    runs = tmp_path / "runs"
    tiny_run(runs / "tiny")
    env = {**os.environ, "BRIDGER_RUNS": str(runs), "BRIDGER_DATASETS": str(tmp_path / "datasets"),
           "MUJOCO_GL": "egl", "RERUN_ANALYTICS": "false"}
    proc = subprocess.Popen([str(REPO / ".venv" / "bin" / "bridger"), "evaluate", "tiny", "--steps", "1",
                             "--episodes", "400", "--seeds", "0", "--envs", "1", "--env-workers", "2", "--out", "e"],
                            env=env, cwd=str(tmp_path), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_9_leaves_nothing(proc, workers=2, start_within=60, settle=4)   # settle: into the episodes


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="finds the children through /proc (Linux)")
def test_kill_9_of_a_job_runner_leaves_no_worker_alive_nested_ones_too(tmp_path):
    """The demo's pool (two trainings at once), each job with a pool of its own: kill -9 of
    the top process ends every worker at every level within 5 s."""
    import subprocess
    import sys

    code = ("from pipeline.parallel import Job, run_jobs\n"
            "from tests.test_hostile_processes import _nested\n"
            "run_jobs([Job('a', _nested, (300,)), Job('b', _nested, (300,))], workers=2)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=str(REPO), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    _kill_9_leaves_nothing(proc, workers=6, start_within=90, settle=2, running=False)


@pytest.mark.parametrize("args, says", [
    (["--seed", str(2 ** 64)], "--seed"), (["--seed", "-1"], "--seed"), (["--lr", "inf"], "--lr"),
    (["--lr", "nan"], "--lr"), (["--beta", "nan"], "--beta"), (["--beta", "inf"], "--beta"),
])
def test_fit_source_numbers_out_of_range(workdirs, args, says):
    from tests.cli import invoke
    from tests.factories import write_tiny_dataset

    write_tiny_dataset(workdirs[0])
    _fails(invoke("fit-source", "tiny", "--steps", "2", "--batch-size", "8", "--hidden", "32", "--latent-dim", "4",
                  "--obs-horizon", "2", "--pred-horizon", "8", "--action-horizon", "4", "--device", "cpu",
                  "--out", "c", *args), says)
    assert list(workdirs[1].iterdir()) == []


@pytest.mark.parametrize("seed", [str(2 ** 64), str(2 ** 63), "-1"])
def test_ingest_rollout_seed_out_of_range(workdirs, seed):
    """Episode k of a rollout collection resets with --seed + k: a 64-bit seed, refused by name."""
    from tests.cli import invoke

    _fails(invoke("ingest", "rollout:adroit-door", "--policy", "scripted", "--episodes", "2", "--seed", seed,
                  "--name", "x"), "--seed")
    assert list(workdirs[0].iterdir()) == []


def test_demo_on_an_unreachable_ray_address_fails_before_any_work(workdirs, monkeypatch):
    """`demo --executor ray` checks RAY_ADDRESS before it collects or trains anything."""
    pytest.importorskip("ray", reason="the optional extra .[ray] (make install installs it)")
    from tests.cli import invoke

    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")
    t0 = time.monotonic()
    _fails(invoke("demo", "--budget", "tiny", "--executor", "ray", "--out", str(workdirs[1] / "d")),
           "RAY_ADDRESS=127.0.0.1:1")
    assert time.monotonic() - t0 < 30
    assert list(workdirs[0].iterdir()) == [] and list(workdirs[1].iterdir()) == []


def test_demo_train_seed_out_of_range(workdirs):
    from tests.cli import invoke

    _fails(invoke("demo", "--budget", "tiny", "--train-seeds", f"0,{2 ** 64}", "--out", str(workdirs[1] / "d")),
           "--train-seeds")
    assert list(workdirs[0].iterdir()) == [] and list(workdirs[1].iterdir()) == []


@pytest.mark.parametrize("args, says", [(["--threads", str(2 ** 40)], "--threads"), (["--threads", "0"], "--threads"),
                                        (["--steps", str(2 ** 70)], "--steps")])
def test_evaluate_numbers_out_of_range(workdirs, args, says):
    from tests.cli import invoke
    from tests.factories import tiny_run

    tiny_run(workdirs[1] / "tiny")
    _fails(invoke("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--out", "e", *args), says)
    assert not (workdirs[1] / "e").exists()


def test_options_that_need_more_memory_than_there_is_are_one_line(workdirs):
    """A network too large to allocate (torch's CPU allocator refuses it at once) is exit 2
    with one line naming the cause, no traceback and no run folder."""
    from tests.cli import invoke
    from tests.factories import write_tiny_dataset

    write_tiny_dataset(workdirs[0])
    res = invoke("train", "tiny", "--net", "mlp", "--hidden", 3_000_000, "--depth", 1, "--steps", 1,
                 "--obs-horizon", 2, "--pred-horizon", 8, "--action-horizon", 4, "--out", "huge")
    assert res.exit_code == 2, res.output
    assert "out of memory" in res.output and "Traceback" not in res.output
    assert not (workdirs[1] / "huge").exists()
    assert [p.name for p in workdirs[1].iterdir() if not p.name.startswith(".huge.lock")] == []
