"""A dataset is cross-checked before anything trains on it: every kind of damage that
`bridger datasets verify` finds also stops `bridger train` (and `fit-source`) with exit 2
before the first step, naming the file and the problem."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from tests.cli import invoke
from tests.factories import MLP, SHORT, write_tiny_dataset


def _rewrite(folder, fn):
    path = folder / "steps.parquet"
    pq.write_table(fn(pq.read_table(path)), path)


def _set(table, name, array):
    return table.set_column(table.column_names.index(name), name, array)


def _meta(folder, fn):
    path = folder / "meta.json"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps(fn(meta)))


def _half_rows(folder):
    _rewrite(folder, lambda t: t.slice(0, t.num_rows // 2))


def _shuffled_episodes(folder):
    _rewrite(folder, lambda t: _set(t, "episode_index", pa.array(
        np.random.default_rng(0).permutation(t.column("episode_index").to_numpy()), pa.int32())))


def _null_reward(folder):
    def fn(t):
        r = t.column("reward").to_pylist()
        r[3] = None
        return _set(t, "reward", pa.array(r, pa.float64()))
    _rewrite(folder, fn)


def _nan_observation(folder):
    def fn(t):
        col = t.column("observation").combine_chunks()
        values = col.values.to_numpy().copy()
        values[7] = np.nan
        return _set(t, "observation", pa.FixedSizeListArray.from_arrays(pa.array(values), col.type.list_size))
    _rewrite(folder, fn)


def _string_episode_index(folder):
    _rewrite(folder, lambda t: _set(t, "episode_index", pc.cast(t.column("episode_index"), pa.string())))


def _float64_observations(folder):
    def fn(t):
        col = t.column("observation").combine_chunks()
        values = pa.array(col.values.to_numpy().astype(np.float64))
        return _set(t, "observation", pa.FixedSizeListArray.from_arrays(values, col.type.list_size))
    _rewrite(folder, fn)


def _wrong_count(folder):
    _meta(folder, lambda m: {**m, "num_steps": m["num_steps"] + 1})


def _tampered_min(folder):
    def fn(m):
        m["stats"]["action"]["min"][0] -= 1.0
        return m
    _meta(folder, fn)


def _truncated_mcap(folder):
    path = folder / "episodes.mcap"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _missing_mcap(folder):
    (folder / "episodes.mcap").unlink()


def _meta_list(folder):
    (folder / "meta.json").write_text("[1, 2, 3]")


def _format_version(folder):
    _meta(folder, lambda m: {**m, "format_version": 99})


CASES = {
    "half-rows": (_half_rows, "meta.json num_steps is 80, steps.parquet has 40"),
    "shuffled-episodes": (_shuffled_episodes, "episode_index does not run 0, 1, 2, ... in order"),
    "null-reward": (_null_reward, "column reward holds 1 nulls"),
    "nan-observation": (_nan_observation, "observation holds NaN or infinite values"),
    "string-episode-index": (_string_episode_index, "column episode_index is string, the schema says int32"),
    "float64-observations": (_float64_observations, "the schema says fixed_size_list<float32>"),
    "wrong-count": (_wrong_count, "meta.json num_steps is 81, steps.parquet has 80"),
    "tampered-min": (_tampered_min, "meta.json stats.action.min differ from steps.parquet"),
    "truncated-mcap": (_truncated_mcap, "episodes.mcap"),
    "missing-mcap": (_missing_mcap, "episodes.mcap is missing"),
    "meta-list": (_meta_list, "not the object a dataset's meta.json is"),
    "format-version": (_format_version, "format_version 99; this version of bridger reads format 1"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_train_refuses_a_damaged_dataset_before_the_first_step(workdirs, case):
    ds, runs = workdirs
    folder = write_tiny_dataset(ds)
    damage, says = CASES[case]
    damage(folder)
    res = invoke("train", "tiny", *MLP, *SHORT, "--steps", "2", "--batch-size", "8", "--out", "r")
    text = " ".join(res.output.split())
    assert res.exit_code == 2, res.output
    assert says in text and "Traceback" not in res.output, res.output
    assert not any(runs.iterdir()), list(runs.iterdir())


@pytest.mark.parametrize("case", ["string-episode-index", "float64-observations", "null-reward"])
def test_verify_finds_schema_damage(workdirs, case):
    ds, _ = workdirs
    folder = write_tiny_dataset(ds)
    damage, says = CASES[case]
    damage(folder)
    res = invoke("datasets", "verify", "tiny")
    assert res.exit_code != 0 and says in " ".join(res.output.split()), res.output


def test_fit_source_refuses_a_damaged_dataset(workdirs):
    ds, runs = workdirs
    folder = write_tiny_dataset(ds)
    _half_rows(folder)
    res = invoke("fit-source", "tiny", "--kind", "cvae", "--steps", "2", *SHORT)
    assert res.exit_code == 2 and "steps.parquet has 40" in " ".join(res.output.split()), res.output


def test_a_meta_list_does_not_break_listing_other_datasets(workdirs):
    ds, _ = workdirs
    write_tiny_dataset(ds)
    broken = write_tiny_dataset(ds, "broken")
    _meta_list(broken)
    res = invoke("datasets")
    assert res.exit_code == 0 and "tiny" in res.output, res.output
