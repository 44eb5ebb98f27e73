"""Minari and D4RL sources: small files in the real layouts, ingested and read back."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from gymnasium.envs.registration import EnvSpec

from tests.cli import invoke
from tests.factories import ACT, OBS, box_space, make_episodes, write_d4rl, write_minari
from pipeline.data.dataset import load_meta, load_steps
from pipeline.data.mcap_io import read_mcap
from pipeline.data.readers import read_d4rl, read_minari, split_at_ends



def check_against(steps, episodes):
    assert steps.num_episodes == len(episodes)
    for i, (s, e) in enumerate(steps.episode_bounds()):
        ep = episodes[i]
        np.testing.assert_array_equal(steps.observation[s:e], ep["obs"][:-1].astype(np.float32))
        np.testing.assert_array_equal(steps.action[s:e], ep["act"])
        np.testing.assert_array_equal(steps.reward[s:e], ep["rew"])
        np.testing.assert_array_equal(steps.terminated[s:e], ep["term"])
        np.testing.assert_array_equal(steps.success[s:e], ep["succ"][1:])


@pytest.mark.parametrize("dict_obs", [False, True])
def test_minari_layout_is_real_and_ingests(tmp_path, workdirs, monkeypatch, dict_obs):
    import minari

    episodes = make_episodes([7, 4, 9])
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    write_minari(tmp_path / "minari", "test/door/tiny-v0", episodes, dict_obs)
    loaded = minari.load_dataset("test/door/tiny-v0")  # minari itself opens the file
    assert loaded.total_episodes == 3 and loaded.total_steps == 20
    ep = next(loaded.iterate_episodes())
    obs = ep.observations["observation"] if dict_obs else ep.observations
    np.testing.assert_array_equal(obs, episodes[0]["obs"])

    result = invoke("ingest", "minari:test/door/tiny-v0", "--name", "tiny")
    assert result.exit_code == 0, result.output
    folder = workdirs[0] / "tiny"
    check_against(load_steps(folder), episodes)
    check_against(read_mcap(folder / "episodes.mcap")[0], episodes)
    meta = load_meta(folder)
    assert meta["env_id"] == "TinyToy-v0" and meta["provenance"]["dataset_id"] == "test/door/tiny-v0"
    assert invoke("datasets", "verify", "tiny").exit_code == 0


@pytest.mark.parametrize("use_package", [True, False])
def test_minari_ingest_keeps_seeds_labels_and_metadata(tmp_path, workdirs, monkeypatch, use_package):
    """Seeds come through (both readers), all-False success is a label (success_rate 0.0, not
    "no labels"), and the dataset's author / algorithm / description / spaces / version stay
    in the provenance."""
    import pipeline.data.readers as readers
    from pipeline.data.mcap_io import read_episode_seeds
    monkeypatch.setattr(readers, "_have_minari", lambda: use_package)
    episodes = make_episodes([5, 3])
    for e in episodes:
        e["succ"][:] = False
    extra = {"author": "A. Person", "algorithm_name": "scripted", "description": "two episodes",
             "code_permalink": "https://example.org/x"}
    data = write_minari(tmp_path / "m", "ns/never-v0", episodes, extra_meta=extra)
    result = invoke("ingest", f"minari:{data}", "--name", "never")
    assert result.exit_code == 0, result.output
    folder = workdirs[0] / "never"
    meta = load_meta(folder)
    assert meta["success_labels"] is True and meta["success_rate"] == 0.0
    carried = meta["provenance"]["minari"]
    assert {k: carried[k] for k in extra} == extra and carried["minari_version"] == "0.5.4"
    assert json.loads(carried["action_space"])["shape"] == [ACT]
    assert read_episode_seeds(folder / "episodes.mcap") == [100, 101]


@pytest.mark.parametrize("use_package", [True, False])
def test_minari_64_bit_seeds_come_through_exactly(tmp_path, workdirs, monkeypatch, use_package):
    """Minari's DataCollector seeds a reset it is given no seed for with secrets.randbits(64)
    and stores the int as the group's `seed` attribute (h5py makes one above int64 a uint64):
    such seeds ingest (exit 0) and come back from episodes.mcap exactly, and through a
    LeRobot export and back."""
    import pipeline.data.readers as readers
    from pipeline.data.mcap_io import read_episode_seeds
    monkeypatch.setattr(readers, "_have_minari", lambda: use_package)
    seeds = [2 ** 64 - 1, 11393464702352979654, 2 ** 63, 7]
    data = write_minari(tmp_path / "m", "ns/autoseed-v0", make_episodes([3, 4, 2, 3]))
    with h5py.File(data / "main_data.hdf5", "a") as f:
        for i, seed in enumerate(seeds):
            f[f"episode_{i}"].attrs["seed"] = seed          # as Minari's HDF5 storage writes it
        assert f["episode_0"].attrs["seed"].dtype == np.uint64 and f["episode_3"].attrs["seed"].dtype == np.int64
    result = invoke("ingest", f"minari:{data}", "--name", "autoseed")
    assert result.exit_code == 0, result.output
    folder = workdirs[0] / "autoseed"
    assert read_episode_seeds(folder / "episodes.mcap") == seeds
    assert read_mcap(folder / "episodes.mcap")[0].seeds == seeds
    assert invoke("datasets", "verify", "autoseed").exit_code == 0
    out = tmp_path / "lerobot"
    assert invoke("export", "lerobot", "autoseed", "--out", out).exit_code == 0
    assert json.loads((out / "meta" / "bridger.json").read_text())["seeds"] == seeds
    assert invoke("ingest", f"lerobot:{out}", "--name", "autoseed-back").exit_code == 0
    assert read_episode_seeds(workdirs[0] / "autoseed-back" / "episodes.mcap") == seeds


def test_minari_without_success_infos_has_no_labels(tmp_path, workdirs):
    episodes = make_episodes([4])
    data = write_minari(tmp_path / "m", "ns/nolabels-v0", episodes)
    with h5py.File(data / "main_data.hdf5", "a") as f:
        del f["episode_0"]["infos"]
    assert invoke("ingest", f"minari:{data}", "--name", "nolabels").exit_code == 0
    meta = load_meta(workdirs[0] / "nolabels")
    assert meta["success_labels"] is False and meta["success_rate"] is None


@pytest.mark.parametrize("use_package", [True, False])
def test_minari_readers_agree_by_path(tmp_path, use_package):
    episodes = make_episodes([3, 6])
    data = write_minari(tmp_path, "ns/x-v1", episodes, dict_obs=True)
    for where in (data, data.parent):  # the data folder or the dataset folder
        got = read_minari(str(where), use_package=use_package)
        assert [len(e) for e in got.episodes] == [3, 6]
        np.testing.assert_array_equal(got.episodes[1].action, episodes[1]["act"])
        np.testing.assert_array_equal(got.episodes[1].success, episodes[1]["succ"][1:])


def test_d4rl_round_trip(tmp_path, workdirs):
    rng = np.random.default_rng(1)
    n = 30
    obs, act = rng.normal(size=(n, OBS)).astype(np.float32), rng.uniform(-1, 1, (n, ACT)).astype(np.float32)
    terminals, timeouts = np.zeros(n, bool), np.zeros(n, bool)
    terminals[9], timeouts[19] = True, True  # episodes: 0-9, 10-19, 20-29 (cut off)
    goal = rng.random(n) > 0.5
    path = write_d4rl(tmp_path / "door.hdf5", obs, act, rng.normal(size=n), terminals, timeouts,
                      **{"infos/goal_achieved": goal})
    data = read_d4rl(path)
    assert [len(e) for e in data.episodes] == [10, 10, 10]
    assert data.episodes[2].truncated[-1] and not data.episodes[0].truncated.any()

    result = invoke("ingest", f"d4rl:{path}", "--name", "d4", "--fps", 25)
    assert result.exit_code == 0, result.output
    steps = load_steps(workdirs[0] / "d4")
    np.testing.assert_array_equal(steps.observation, obs)
    np.testing.assert_array_equal(steps.action, act)
    np.testing.assert_array_equal(steps.terminated, terminals)
    np.testing.assert_array_equal(steps.success, goal)
    np.testing.assert_array_equal(steps.frame_index, np.tile(np.arange(10), 3))
    np.testing.assert_allclose(steps.timestamp[:10], np.arange(10) / 25)
    assert load_meta(workdirs[0] / "d4")["success_labels"] is True
    assert invoke("datasets", "verify", "d4").exit_code == 0


def test_split_at_ends():
    ends = np.array([0, 0, 1, 0, 1, 0], bool)
    assert split_at_ends(ends) == [slice(0, 3), slice(3, 5), slice(5, 6)]
    assert split_at_ends(np.array([0, 1], bool)) == [slice(0, 2)]


def test_view_finds_a_runs_recording_or_says_there_is_none(workdirs, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _, runs = workdirs
    (runs / "myrun" / "eval").mkdir(parents=True)
    from tests.factories import tiny_rrd
    tiny_rrd(runs / "myrun" / "eval" / "rollouts.rrd")      # view checks that it is a readable recording
    res = invoke("view", "myrun")
    assert res.exit_code == 0 and "eval/rollouts.rrd" in res.output, res.output
    (runs / "empty").mkdir()
    res = invoke("view", "empty")
    assert res.exit_code == 2 and "no Rerun recording" in res.output, res.output


KITCHEN_GOALS = {"microwave": 1, "kettle": 7, "light switch": 2, "slide cabinet": 1}


def write_kitchen_mixed(root: Path, lengths=(6, 4)) -> Path:
    """D4RL/kitchen/mixed-v2 as Minari 0.5 stores it: Dict observations with `observation`
    (59 float64) and the goal dicts `achieved_goal` / `desired_goal` keyed by sub-task, each a
    group of per-task arrays; 9-d float32 actions; FrankaKitchen-v1's env spec."""
    data = root / "D4RL" / "kitchen" / "mixed-v2" / "data"
    data.mkdir(parents=True)
    goal_space = {"type": "Dict", "subspaces": {k: box_space((n,)) for k, n in KITCHEN_GOALS.items()}}
    obs_space = {"type": "Dict", "subspaces": {"achieved_goal": goal_space, "desired_goal": goal_space,
                                               "observation": box_space((59,))}}
    (data / "metadata.json").write_text(json.dumps({
        "dataset_id": "D4RL/kitchen/mixed-v2", "total_episodes": len(lengths), "total_steps": sum(lengths),
        "data_format": "hdf5", "minari_version": "0.5.4", "algorithm_name": "Human",
        "author": ["Abhishek Gupta", "Vikash Kumar", "Corey Lynch", "Sergey Levine", "Karol Hausman"],
        "observation_space": json.dumps(obs_space), "action_space": json.dumps(box_space((9,), "float32")),
        "env_spec": EnvSpec("FrankaKitchen-v1", max_episode_steps=450, entry_point="gymnasium_robotics:KitchenEnv",
                            kwargs={"tasks_to_complete": list(KITCHEN_GOALS)}).to_json(),
    }))
    rng = np.random.default_rng(7)
    episodes = []
    with h5py.File(data / "main_data.hdf5", "w", track_order=True) as f:
        for i, n in enumerate(lengths):
            g = f.create_group(f"episode_{i}")
            g.attrs.update({"id": i, "total_steps": n})
            obs = rng.normal(size=(n + 1, 59))
            o = g.create_group("observations")
            o.create_dataset("observation", data=obs)
            for key in ("achieved_goal", "desired_goal"):
                sub = o.create_group(key)
                for task, width in KITCHEN_GOALS.items():
                    sub.create_dataset(task, data=rng.normal(size=(n + 1, width)))
            act = rng.uniform(-1, 1, (n, 9)).astype(np.float32)
            g.create_dataset("actions", data=act)
            g.create_dataset("rewards", data=rng.integers(0, 2, n).astype(np.float64))
            g.create_dataset("terminations", data=np.zeros(n, bool))
            g.create_dataset("truncations", data=np.arange(n) == n - 1)
            g.create_group("infos")
            episodes.append((obs, act))
    return data, episodes


@pytest.mark.parametrize("use_package", [True, False])
def test_kitchen_mixed_minari_layout_ingests_as_the_kitchen_task(tmp_path, workdirs, monkeypatch, use_package):
    """`bridger ingest minari:D4RL/kitchen/mixed-v2` from a local Minari folder: minari itself
    opens the file; the ingested dataset is the kitchen task (59 / 9 dims checked), keeps the
    Dict's `observation` and drops the goal dicts, and has no success labels (kitchen-mixed
    records none)."""
    import minari

    import pipeline.data.readers as readers
    monkeypatch.setattr(readers, "_have_minari", lambda: use_package)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _, episodes = write_kitchen_mixed(tmp_path / "minari")
    loaded = minari.load_dataset("D4RL/kitchen/mixed-v2")
    first = next(loaded.iterate_episodes())
    assert set(first.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert set(first.observations["desired_goal"]) == set(KITCHEN_GOALS)
    res = invoke("ingest", "minari:D4RL/kitchen/mixed-v2", "--name", "kitchen-mixed", "--task", "kitchen")
    assert res.exit_code == 0, res.output
    folder = workdirs[0] / "kitchen-mixed"
    steps, meta = load_steps(folder), load_meta(folder)
    assert meta["task"] == "kitchen" and meta["env_id"] == "FrankaKitchen-v1"
    assert (meta["obs_dim"], meta["action_dim"], meta["num_episodes"]) == (59, 9, 2)
    for (s, e), (obs, act) in zip(steps.episode_bounds(), episodes):
        np.testing.assert_array_equal(steps.observation[s:e], obs[:-1].astype(np.float32))
        np.testing.assert_array_equal(steps.action[s:e], act)
    assert meta["success_labels"] is False
    assert meta["provenance"]["minari"]["algorithm_name"] == "Human"


# --- episodes.mcap: names, transforms, colours and the time base; older files still read --

def _toy_with_positions(root: Path, name: str, obs_names: list[str]) -> Path:
    from pipeline.data.dataset import build_meta, write_dataset
    from tests.factories import toy_steps

    steps = toy_steps()
    steps.observation = np.concatenate([steps.observation, steps.observation[:, :len(obs_names) - OBS]], axis=1) \
        if len(obs_names) > OBS else steps.observation
    meta = build_meta(steps, name, 20, {"source": "test", "license": "made up for the test"},
                      env_id="Toy-v0", obs_names=obs_names, action_names=["x", "y", "z"])
    folder = root / name
    folder.mkdir()
    write_dataset(folder, steps, meta)
    return folder


def _as_written_before(path: Path) -> None:
    """Rewrite an episodes.mcap as bridger wrote it before the names, the transforms, the point
    colours and the epoch: log times from 1 ns, `dim` alone in the channel metadata, no named
    or /tf channels, x, y, z only in the point clouds, no time base in the metadata record."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from pipeline.data.foxglove import cloud_points, point_cloud
    from pipeline.data.mcap_io import LOG_TIME_EPOCH_NS

    drop = {"/observation/named", "/action/named", "/tf"}
    old = path.with_suffix(".new")
    path.rename(old)
    with open(old, "rb") as src, open(path, "wb") as dst:
        summary = make_reader(src).get_summary()
        writer = Writer(dst, compression=CompressionType.ZSTD)
        writer.start(profile="", library="bridger")
        sids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        cids = {}
        for cid, c in summary.channels.items():
            if c.topic not in drop:
                meta = {k: v for k, v in c.metadata.items() if k not in ("names", "colors")}
                cids[cid] = writer.register_channel(c.topic, c.message_encoding, sids[c.schema_id], meta)
        src.seek(0)
        for rec in make_reader(src).iter_metadata():
            writer.add_metadata(rec.name, {k: v for k, v in rec.metadata.items() if not k.startswith(("time_", "log_time"))})
        src.seek(0)
        for _s, c, m in make_reader(src).iter_messages(log_time_order=True):
            if c.id not in cids:
                continue
            t, data = m.log_time - LOG_TIME_EPOCH_NS + 1, m.data
            if c.topic == "/scene/keypoints":
                data = point_cloud(t, cloud_points(PointCloud.FromString(data))[0], "world")
            writer.add_message(cids[c.id], t, data, t, sequence=m.sequence)
        writer.finish()
    old.unlink()


def test_mcap_written_before_names_transforms_and_the_epoch_still_reads(tmp_path, workdirs):
    from mcap.reader import make_reader

    folder = _toy_with_positions(workdirs[0], "old", ["palm_x", "palm_y", "palm_z", "a", "b"])
    steps = load_steps(folder)
    new, _ = read_mcap(folder / "episodes.mcap")
    _as_written_before(folder / "episodes.mcap")
    with open(folder / "episodes.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c.metadata for c in summary.channels.values()}
    assert "/tf" not in topics and "/observation/named" not in topics and topics["/observation"] == {"dim": "5"}
    assert summary.statistics.message_start_time == 1
    old, description = read_mcap(folder / "episodes.mcap")
    assert old.differences(steps) == [] and new.differences(steps) == []
    assert old.seeds == new.seeds and "time_base" not in description
    assert invoke("datasets", "verify", "old").exit_code == 0
    res = invoke("export", "lerobot", "old", "--out", tmp_path / "lr")
    assert res.exit_code == 0, res.output


def test_mcap_field_names_for_any_dimension_names(workdirs):
    """Names that are not protobuf identifiers (spaces, a leading digit, repeats) become field
    names that are (the channel metadata `fields` lists them, `names` keeps the originals);
    the values are the observation's."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    names = ["hand x", "1st", "hand_x", "hand x", "episode_index"]
    folder = _toy_with_positions(workdirs[0], "odd", names)
    steps = load_steps(folder)
    with open(folder / "episodes.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channel = next(c for c in reader.get_summary().channels.values() if c.topic == "/observation/named")
        fields = json.loads(channel.metadata["fields"])
        assert json.loads(channel.metadata["names"]) == names
        assert fields == ["hand_x", "d1st", "hand_x_2", "hand_x_3", "episode_index_2"]
        msgs = [d for _s, _c, _m, d in reader.iter_decoded_messages(topics=["/observation/named"], log_time_order=True)]
    assert len(msgs) == len(steps)
    np.testing.assert_array_equal([[getattr(m, k) for k in fields] for m in msgs], steps.observation)
    np.testing.assert_array_equal([m.episode_index for m in msgs], steps.episode_index)
