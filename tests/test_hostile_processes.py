"""Hostile processes and numbers: a failing job in a worker pool, a killed parent, an output
deleted behind a manifest's back, an unreachable Ray cluster, numeric options out of range.
Each case: one line naming the file or option, exit 2, nothing left running or half-written."""
from __future__ import annotations

import time

import pytest

from pipeline.errors import UserError
from pipeline.parallel import Job, run_jobs


class _JobError(UserError):
    pass


def _fails(progress):
    time.sleep(0.2)
    raise _JobError("job b: this job's own message")


def _sleeps(seconds, progress):
    time.sleep(seconds)
    return seconds


# --- 2. a failed job in the pool: its own error, not CancelledError -----------------------------

def test_pool_raises_the_failing_jobs_own_error():
    """Six jobs on two workers: the second fails while the first still runs and the last ones
    wait; those are cancelled, and the error raised is the failing job's own."""
    jobs = [Job("a", _sleeps, (2.0,)), Job("b", _fails, ())] + [Job(f"c{i}", _sleeps, (0.1,)) for i in range(4)]
    with pytest.raises(_JobError, match="this job's own message"):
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
    from tests.test_train import write_tiny_dataset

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
    from tests.test_evaluate import tiny_run

    tiny_run(workdirs[1] / "tiny")
    args = ("evaluate", "tiny", "--steps", "1", "--episodes", 1, "--seeds", "0", "--envs", 1, "--out", "e")
    assert invoke(*args).exit_code == 0
    out = workdirs[1] / "e"
    (out / "episodes.parquet").unlink()
    res = invoke(*args)
    assert res.exit_code == 2 and str(out) in res.output and not (out / "episodes.parquet").exists(), res.output
    res = invoke(*args, "--overwrite")
    assert res.exit_code == 0 and (out / "episodes.parquet").is_file(), res.output
