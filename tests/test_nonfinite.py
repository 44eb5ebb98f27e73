"""Nothing non-finite gets through: a diverged training stops with exit 2 and leaves no
finished run; a run with non-finite or damaged weights or normaliser is refused by evaluate
with exit 2 before anything is written; a policy that emits NaN stops the rollout."""
from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from pipeline.data.windows import WindowSpec
from pipeline.rollout import NonFiniteAction, rollout
from pipeline.envs.registry import get_task
from tests.cli import invoke
from tests.factories import MLP, SHORT, fake_normalizer, tiny_run, write_tiny_dataset


def _said(result) -> str:
    return " ".join(result.output.split())


def test_diverging_training_stops_and_leaves_no_run(workdirs):
    ds, runs = workdirs
    write_tiny_dataset(ds)
    res = invoke("train", "tiny", *MLP, *SHORT, "--steps", "10", "--batch-size", "8", "--lr", "1e30",
                 "--warmup-steps", "0", "--out", "r")
    assert res.exit_code == 2, res.output
    assert "non-finite at step" in _said(res) and "Traceback" not in res.output
    assert not (runs / "r").exists()
    assert not list(runs.glob(".r.tmp-*"))


def test_written_files_are_readable_by_others(workdirs):
    ds, runs = workdirs
    write_tiny_dataset(ds)
    res = invoke("train", "tiny", *MLP, *SHORT, "--steps", "2", "--batch-size", "8", "--out", "r")
    assert res.exit_code == 0, res.output
    for name in ("model.safetensors", "config.json", "normalizer.json"):
        mode = stat.S_IMODE((runs / "r" / name).stat().st_mode)
        assert mode == 0o666 & ~_umask(), (name, oct(mode))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


EVAL = ("--steps", "1", "--episodes", "1", "--seeds", "0", "--envs", "1")


@pytest.mark.parametrize("damage, says", [
    ("normalizer-not-json", "normalizer.json: not a valid normaliser"),
    ("normalizer-empty", "normalizer.json: not a valid normaliser"),
    ("normalizer-nan", "bounds are not all finite"),
    ("normalizer-dims", "obs has 5 dimensions; config.json says 39"),
    ("weights-nan", "non-finite values in"),
    ("config-list", "config.json: not a valid run config"),
])
def test_evaluate_refuses_a_damaged_run(workdirs, damage, says):
    run = tiny_run(workdirs[1] / "tiny")
    norm_path = run / "normalizer.json"
    if damage == "normalizer-not-json":
        norm_path.write_text("{ not json")
    elif damage == "normalizer-empty":
        norm_path.write_text("")
    elif damage == "normalizer-nan":
        d = json.loads(norm_path.read_text())
        d["obs"]["low"][3] = float("nan")
        norm_path.write_text(json.dumps(d))
    elif damage == "normalizer-dims":
        fake = fake_normalizer(5, 28)
        fake.save(norm_path)
    elif damage == "weights-nan":
        tensors = load_file(str(run / "model.safetensors"))
        key = next(k for k in tensors if k.startswith("ema."))
        tensors[key] = torch.full_like(tensors[key], float("nan"))
        save_file(tensors, str(run / "model.safetensors"))
    else:
        (run / "config.json").write_text("[1, 2]")
    res = invoke("evaluate", "tiny", *EVAL)
    assert res.exit_code == 2, res.output
    assert says in _said(res) and "Traceback" not in res.output
    assert not (run / "eval").exists() and not list(run.glob(".eval.tmp-*"))


def test_a_nan_action_stops_the_rollout_before_the_env_steps():
    task = get_task("adroit-door")
    env = task.make(0)
    stepped = []
    real_step = env.step
    env.step = lambda a: (stepped.append(1), real_step(a))[1]
    try:
        def chunk_fn(obs, keys, callback=None):
            return np.full((len(keys), 8, 28), np.nan)
        with pytest.raises(NonFiniteAction, match="non-finite action"):
            rollout(task, [env], chunk_fn, fake_normalizer(), WindowSpec(2, 8, 4), [0])
    finally:
        env.close()
    assert stepped == []
