"""Bad input: every failure is a clear error naming the file, exit code 2, and no folder."""
from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest

from tests.cli import invoke
from tests.factories import make_episodes, write_d4rl, write_minari

run = invoke  # the CLI with a wide terminal, so rich does not wrap paths


def fails(workdirs, *args, says: str, code: int = 2):
    """Run the CLI, expect failure with `says` in the message and no dataset left behind."""
    result = run(*args)
    text = " ".join(result.output.split())
    assert result.exit_code == code, result.output
    assert says in text, result.output
    leftovers = [p.name for p in workdirs[0].iterdir() if p.name != "existing"]
    assert leftovers == [], leftovers
    return text


def demo_pickle(path, demos):
    path.write_bytes(pickle.dumps(demos, protocol=3))
    return path


def demos(n=2, t=6, obs=39, act=28):
    rng = np.random.default_rng(0)
    return [{"observations": rng.normal(size=(t, obs)), "actions": rng.normal(size=(t, act)),
             "rewards": rng.normal(size=t)} for _ in range(n)]


class Evil:
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned",))


def test_truncated_pickle(tmp_path, workdirs, shared_data):
    path = tmp_path / "door-v0_demos.pickle"
    path.write_bytes((shared_data / "adroit/door-v0_demos.pickle").read_bytes()[:100_000])
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", says=f"{path}: not a readable pickle")


def test_pickle_with_os_system_is_refused(tmp_path, workdirs):
    path = demo_pickle(tmp_path / "door.pickle", [{"observations": Evil()}])
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x",
          says="refuses to load global posix.system")


def test_policy_pickle_with_foreign_global_is_refused(tmp_path, workdirs):
    from pipeline.data.steps import DataError
    from pipeline.sources.dapg import DapgPolicy

    path = tmp_path / "door-v0.pickle"
    path.write_bytes(pickle.dumps(Evil(), protocol=3))
    with pytest.raises(DataError, match="refuses to load global posix.system"):
        DapgPolicy.from_pickle(path)
    # getattr may only fetch torch's tanh
    path.write_bytes(b"\x80\x03cbuiltins\ngetattr\ncbuiltins\ndict\nX\x04\x00\x00\x00keys\x86R.")
    with pytest.raises(DataError, match="refuses to load global builtins.dict"):
        DapgPolicy.from_pickle(path)
    fails(workdirs, "ingest", "rollout:adroit-door", "--policy", f"dapg:{path}", "--name", "x",
          says="builtins.dict")


def test_corrupt_policy_storage(tmp_path, shared_data):
    from pipeline.data.steps import DataError
    from pipeline.sources.dapg import DapgPolicy

    data = bytearray((shared_data / "adroit/dapg_policies/door-v0.pickle").read_bytes())
    path = tmp_path / "door-v0.pickle"
    path.write_bytes(bytes(data[:20_000]))
    with pytest.raises(DataError, match=str(path)):
        DapgPolicy.from_pickle(path)


def test_mismatched_lengths(tmp_path, workdirs):
    d = demos()
    d[1]["actions"] = d[1]["actions"][:-1]
    path = demo_pickle(tmp_path / "door.pickle", d)
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x",
          says=f"{path}: episode 1: 6 observations but 5 actions")


def test_wrong_dims_for_the_task(tmp_path, workdirs):
    path = demo_pickle(tmp_path / "door.pickle", demos(obs=40))
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", "--task", "adroit-door",
          says="observations have 40 dims and actions 28; task adroit-door")
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", "--task", "adroit-nope",
          says="unknown task")


def test_episodes_with_different_dims(tmp_path, workdirs):
    d = demos()
    d[1]["observations"] = d[1]["observations"][:, :30]
    path = demo_pickle(tmp_path / "door.pickle", d)
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", says="episode 1 has dims obs 30")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_values(tmp_path, workdirs, bad):
    d = demos()
    d[0]["actions"][3, 2] = bad
    path = demo_pickle(tmp_path / "door.pickle", d)
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x",
          says=f"{path}: episode 0: actions hold 1 NaN or infinite values (first at step 3)")


def test_value_that_overflows_float32(tmp_path, workdirs):
    """1e39 is finite in float64 and inf in the float32 that steps.parquet stores."""
    d = demos()
    d[1]["observations"][2, 5] = 1e39
    path = demo_pickle(tmp_path / "door.pickle", d)
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x",
          says=f"{path}: episode 1: observations overflow float32 (|value| > 3.4e38) or are 1 NaN or infinite "
               "values (first at step 2)")


def test_complex_values_are_refused(tmp_path, workdirs):
    d = demos()
    d[0]["actions"] = d[0]["actions"] + 1j
    path = demo_pickle(tmp_path / "door.pickle", d)
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", says="actions are not real numbers (dtype complex128)")


def test_zero_dimensional_observations(tmp_path, workdirs):
    path = demo_pickle(tmp_path / "door.pickle", demos(obs=0))
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "x", says="need at least one dimension")


def test_non_finite_in_hdf5(tmp_path, workdirs):
    obs = np.ones((10, 3))
    obs[4, 0] = np.nan
    path = write_d4rl(tmp_path / "x.hdf5", obs, np.ones((10, 2)), np.zeros(10),
                      np.zeros(10, bool), np.zeros(10, bool))
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says="observations hold 1 NaN")


def test_existing_name_needs_overwrite(tmp_path, workdirs):
    path = demo_pickle(tmp_path / "door.pickle", demos())
    (workdirs[0] / "existing").mkdir()
    fails(workdirs, "ingest", f"dapg:{path}", "--name", "existing",
          says="existing: already exists (pass --overwrite")
    ok = run("ingest", f"dapg:{path}", "--name", "existing", "--overwrite")
    assert ok.exit_code == 0, ok.output
    assert (workdirs[0] / "existing" / "meta.json").is_file()


def test_truncated_and_corrupt_d4rl(tmp_path, workdirs):
    path = write_d4rl(tmp_path / "d.hdf5", np.ones((10, 3)), np.ones((10, 2)), np.zeros(10),
                      np.zeros(10, bool), np.zeros(10, bool))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: not a readable HDF5 file")
    garbage = tmp_path / "g.hdf5"
    garbage.write_bytes(b"not hdf5 at all" * 100)
    fails(workdirs, "ingest", f"d4rl:{garbage}", "--name", "x", says=f"{garbage}: not a readable HDF5")
    short = write_d4rl(tmp_path / "s.hdf5", np.ones((10, 3)), np.ones((9, 2)), np.zeros(10),
                       np.zeros(10, bool), np.zeros(10, bool))
    fails(workdirs, "ingest", f"d4rl:{short}", "--name", "x",
          says=f"{short}: 'actions' has 9 rows, observations have 10")
    with h5py.File(tmp_path / "m.hdf5", "w") as f:
        f.create_dataset("observations", data=np.ones((3, 2)))
    fails(workdirs, "ingest", f"d4rl:{tmp_path / 'm.hdf5'}", "--name", "x", says="lacks dataset 'actions'")


@pytest.mark.parametrize("use_package", ["1", "0"])
def test_corrupt_minari(tmp_path, workdirs, monkeypatch, use_package):
    from pipeline.data import readers

    monkeypatch.setattr(readers, "_have_minari", lambda: use_package == "1")
    data = write_minari(tmp_path, "ns/broken-v0", make_episodes([4, 5]))
    main = data / "main_data.hdf5"
    main.write_bytes(main.read_bytes()[:3000])
    fails(workdirs, "ingest", f"minari:{data}", "--name", "x", says=f"{main}: cannot read Minari data")
    fails(workdirs, "ingest", "minari:ns/not-there-v0", "--name", "x", says="no Minari dataset found")


def test_minari_wrong_observation_count(tmp_path, workdirs):
    eps = make_episodes([4])
    eps[0]["obs"] = eps[0]["obs"][:-1]  # N instead of N+1
    data = write_minari(tmp_path, "ns/short-v0", eps)
    fails(workdirs, "ingest", f"minari:{data}", "--name", "x", says="4 observations for 4 actions")


def _ingest_door(workdirs, tmp_path):
    path = demo_pickle(tmp_path / "door.pickle", demos())
    result = run("ingest", f"dapg:{path}", "--name", "door")
    assert result.exit_code == 0, result.output
    return workdirs[0] / "door"


@pytest.mark.parametrize("name", ["episodes.mcap", "steps.parquet", "meta.json"])
def test_verify_reports_damaged_files(tmp_path, workdirs, name):
    folder = _ingest_door(workdirs, tmp_path)
    target = folder / name
    target.write_bytes(target.read_bytes()[: target.stat().st_size // 2])
    result = run("datasets", "verify", "door")
    assert result.exit_code == 2, result.output
    assert name in " ".join(result.output.split())


def test_mcap_with_flipped_bytes(tmp_path, workdirs):
    from pipeline.data.mcap_io import read_mcap
    from pipeline.data.steps import DataError

    folder = _ingest_door(workdirs, tmp_path)
    data = bytearray((folder / "episodes.mcap").read_bytes())
    data[200:260] = b"\xff" * 60
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(DataError, match=str(bad)):
        read_mcap(bad)


def test_unknown_source_kind(workdirs):
    fails(workdirs, "ingest", "zip:foo", "--name", "x", says="expected one of dapg:...")
    fails(workdirs, "ingest", "dapg:/no/such/file.pickle", "--name", "x", says="/no/such/file.pickle: no such file")
    fails(workdirs, "ingest", "rollout:adroit-door", "--name", "x", says="--policy dapg:PATH is required")
