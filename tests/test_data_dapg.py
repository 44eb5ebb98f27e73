"""The real DAPG files: door human demos ingested, checked by Rerun; expert policies."""
from __future__ import annotations

import json

import io
import pickletools
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.cli import invoke
from pipeline.data.dataset import load_meta, load_steps
from pipeline.data.mcap_io import read_mcap
from pipeline.data.rrd_io import rrd_vectors
from pipeline.data.safe_pickle import safe_load
from pipeline.sources.dapg import DapgPolicy

RERUN = Path(__file__).resolve().parent.parent / ".venv" / "bin" / "rerun"
TASKS = ["door", "hammer", "pen", "relocate"]





@pytest.fixture(scope="module")
def door_dataset(shared_data, tmp_path_factory):
    """`bridger ingest dapg:door-v0_demos.pickle` into a module-wide dataset folder."""
    root = tmp_path_factory.mktemp("datasets")
    mp = pytest.MonkeyPatch()
    mp.setenv("BRIDGER_DATASETS", str(root))
    result = invoke("ingest", f"dapg:{shared_data / 'adroit/door-v0_demos.pickle'}", "--name", "door")
    assert result.exit_code == 0, result.output
    yield root / "door", safe_load(shared_data / "adroit/door-v0_demos.pickle")
    mp.undo()


def test_door_demos_in_both_files(door_dataset):
    folder, demos = door_dataset
    want_obs = np.concatenate([d["observations"] for d in demos]).astype(np.float32)
    want_act = np.concatenate([d["actions"] for d in demos]).astype(np.float32)
    lengths = [len(d["observations"]) for d in demos]
    for steps in (load_steps(folder), read_mcap(folder / "episodes.mcap")[0]):
        assert steps.num_episodes == 25 and len(steps) == 6729
        np.testing.assert_array_equal(steps.observation, want_obs)
        np.testing.assert_array_equal(steps.action, want_act)
        np.testing.assert_array_equal(np.bincount(steps.episode_index), lengths)
        assert steps.truncated.sum() == 25 and steps.truncated[np.cumsum(lengths) - 1].all()
    meta = load_meta(folder)
    assert meta["num_steps"] == 6729 and meta["num_episodes"] == 25
    assert meta["env_id"] == "AdroitHandDoor-v1" and len(meta["provenance"]["sha256"]) == 64
    np.testing.assert_allclose(meta["stats"]["action"]["min"], want_act.min(0), rtol=0, atol=0)


def test_mcap_carries_the_key_points_in_a_foxglove_schema(door_dataset):
    """/scene/keypoints: one foxglove.PointCloud a step (schema from foxglove-schemas-protobuf),
    decoded with that package's own class: the palm and handle positions of the observation,
    a colour each; /tf: one foxglove.FrameTransforms a step, "world" -> "palm" and "handle" at
    those positions, so Foxglove's 3D panel resolves the "world" frame."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from mcap.reader import make_reader

    from pipeline.data.foxglove import POINT_COLOURS, cloud_points, colour_hex

    folder, _ = door_dataset
    steps, meta = load_steps(folder), load_meta(folder)
    clouds, tfs = [], []
    with open(folder / "episodes.mcap", "rb") as f:
        reader = make_reader(f)
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        assert channels["/scene/keypoints"].metadata == {
            "frame": "world", "points": "palm,handle", "colors": ",".join(colour_hex(c) for c in POINT_COLOURS[:2])}
        assert channels["/tf"].metadata == {"root": "world", "frames": "palm,handle"}
        for schema, ch, message in reader.iter_messages(topics=["/scene/keypoints", "/tf"], log_time_order=True):
            assert schema.encoding == "protobuf"
            if ch.topic == "/tf":
                assert schema.name == "foxglove.FrameTransforms"
                tfs.append(FrameTransforms.FromString(message.data))
            else:
                assert schema.name == "foxglove.PointCloud"
                clouds.append(PointCloud.FromString(message.data))
    assert len(clouds) == len(tfs) == len(steps)
    names = meta["obs_names"]
    cols = [names.index(f"{p}_{a}") for p in ("palm", "handle") for a in "xyz"]
    for r in (0, 1234, len(steps) - 1):
        c = clouds[r]
        assert c.frame_id == "world" and c.point_stride == 16
        assert [f.name for f in c.fields] == ["x", "y", "z", "red", "green", "blue", "alpha"]
        xyz, rgba = cloud_points(c)
        np.testing.assert_array_equal(xyz.reshape(-1), steps.observation[r, cols])
        np.testing.assert_array_equal(rgba, np.array(POINT_COLOURS[:2], np.uint8))
        t = tfs[r].transforms
        assert [(x.parent_frame_id, x.child_frame_id) for x in t] == [("world", "palm"), ("world", "handle")]
        got = np.array([[x.translation.x, x.translation.y, x.translation.z] for x in t], np.float32)
        np.testing.assert_array_equal(got.reshape(-1), steps.observation[r, cols])
        assert all(x.rotation.w == 1.0 and x.timestamp == c.timestamp for x in t)


def test_mcap_names_every_dimension_and_documents_its_time_base(door_dataset):
    """The vector channels carry the dimension names (channel metadata `names`), and
    /observation/named, /action/named hold the same values under those names, so a viewer
    that reads only schemas (Foxglove) shows `latch`; log times are 2000-01-01 + dataset time,
    as the `bridger` metadata record says."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from pipeline.data.mcap_io import LOG_TIME_EPOCH_NS

    folder, _ = door_dataset
    steps, meta = load_steps(folder), load_meta(folder)
    named = {"/observation/named": [], "/action/named": []}
    times = []
    with open(folder / "episodes.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        for topic, key in (("/observation", "obs_names"), ("/action", "action_names")):
            assert json.loads(channels[topic].metadata["names"]) == meta[key]
            assert json.loads(channels[topic + "/named"].metadata["names"]) == meta[key]
            assert summary.schemas[channels[topic + "/named"].schema_id].name == f"bridger.named.{topic[1:].title()}"
        for _s, ch, message, decoded in reader.iter_decoded_messages(topics=list(named) + ["/observation"],
                                                                     log_time_order=True):
            if ch.topic == "/observation":
                times.append(message.log_time)
                continue
            named[ch.topic].append(decoded)
        f.seek(0)
        record = next(m for m in make_reader(f).iter_metadata() if m.name == "bridger").metadata
    assert record["log_time_epoch"] == "2000-01-01T00:00:00Z" and "dataset time" in record["time_base"]
    assert int(record["log_time_epoch_ns"]) == LOG_TIME_EPOCH_NS == 946684800 * 10 ** 9
    step = int(record["log_time_step_ns"])
    assert step == 10_000_000
    np.testing.assert_array_equal(times, LOG_TIME_EPOCH_NS + step * np.arange(len(steps)))
    obs = named["/observation/named"]
    assert len(obs) == len(named["/action/named"]) == len(steps)
    latch = meta["obs_names"].index("latch")
    for r in (0, 777, len(steps) - 1):
        assert (obs[r].episode_index, obs[r].frame_index) == (steps.episode_index[r], steps.frame_index[r])
        assert np.float32(obs[r].latch) == steps.observation[r, latch]
        np.testing.assert_array_equal([getattr(obs[r], n) for n in meta["obs_names"]], steps.observation[r])
        np.testing.assert_array_equal([getattr(named["/action/named"][r], n) for n in meta["action_names"]],
                                      steps.action[r])


def test_rerun_checks_and_decodes_the_mcap(door_dataset, tmp_path):
    folder, _ = door_dataset
    mcap = folder / "episodes.mcap"
    check = subprocess.run([RERUN, "mcap", "check", mcap], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = tmp_path / "door.rrd"
    conv = subprocess.run([RERUN, "mcap", "convert", mcap, "-o", rrd, "--application-id", "door"],
                          capture_output=True, text=True, timeout=60)
    assert conv.returncode == 0, conv.stderr
    steps = load_steps(folder)
    for entity, column in (("/observation", steps.observation), ("/action", steps.action)):
        episode, frame, values = rrd_vectors(rrd, entity)
        np.testing.assert_array_equal(values, column)
        np.testing.assert_array_equal(episode, steps.episode_index)
        np.testing.assert_array_equal(frame, steps.frame_index)


def test_datasets_commands(door_dataset, monkeypatch):
    folder, _ = door_dataset
    monkeypatch.setenv("BRIDGER_DATASETS", str(folder.parent))
    listed = invoke("datasets")
    assert listed.exit_code == 0 and "door" in listed.output and "6729" in listed.output
    shown = invoke("datasets", "show", "door")
    assert shown.exit_code == 0 and "AdroitHandDoor-v1" in shown.output
    verified = invoke("datasets", "verify", "door")
    assert verified.exit_code == 0, verified.output
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("BRIDGER_RUNS", str(folder.parent.parent / "runs-view"))
    viewed = invoke("view", "door", "--raw")
    assert viewed.exit_code == 0 and "episodes.mcap" in viewed.output
    assert invoke("datasets", "show", "nope").exit_code == 2
    for args in (["ingest"], ["datasets"], ["datasets", "verify"], ["view"]):
        helped = invoke(*args, "--help")
        assert helped.exit_code == 0 and "Usage" in helped.output


def test_view_plots_a_dataset_with_named_series(door_dataset, tmp_path, monkeypatch):
    """`bridger view DATASET` writes (once) a recording a reader we did not write accepts, with
    every episode's observation and action as named series on frame_index and dataset_time,
    and a TextLog at each episode's start."""
    from rerun.chunk import RrdReader

    folder, _ = door_dataset
    monkeypatch.setenv("BRIDGER_DATASETS", str(folder.parent))
    monkeypatch.setenv("BRIDGER_RUNS", str(tmp_path / "runs"))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    viewed = invoke("view", "door")
    rrd = next((tmp_path / "runs" / ".views").glob("door-*.rrd"))   # keyed by the dataset's identity
    assert viewed.exit_code == 0 and str(rrd) in viewed.output, viewed.output
    check = subprocess.run([RERUN, "rrd", "verify", rrd], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    steps, meta = load_steps(folder), json.loads((folder / "meta.json").read_text())
    s, t = steps.episode_bounds()[3]
    got, names, starts = {}, {}, set()
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        b = chunk.to_record_batch()
        if chunk.entity_path.startswith("/episodes/ep003/") and "Scalars:scalars" in b.schema.names:
            got[chunk.entity_path] = (b.column("frame_index").to_pylist(), b.column("dataset_time").to_pylist(),
                                      np.array(b.column("Scalars:scalars").to_pylist()))
        elif chunk.entity_path == "/episodes/ep003/observation" and chunk.is_static:
            names = b.column("SeriesLines:names").to_pylist()[0]
        elif chunk.entity_path.endswith("/start"):
            starts.add(chunk.entity_path)
    frames, clock, obs = got["/episodes/ep003/observation"]
    assert frames == list(range(t - s))
    np.testing.assert_allclose(np.array(clock, dtype="timedelta64[ns]").astype(np.int64) / 1e9,
                               (s + np.arange(t - s)) / meta["fps"], atol=1e-6)
    np.testing.assert_array_equal(obs, steps.observation[s:t].astype(np.float64))
    np.testing.assert_array_equal(got["/episodes/ep003/action"][2], steps.action[s:t].astype(np.float64))
    assert names == meta["obs_names"] and names[-1] == "door_open"
    assert len(starts) == steps.num_episodes
    made = rrd.stat().st_mtime_ns
    assert invoke("view", "door").exit_code == 0 and rrd.stat().st_mtime_ns == made   # made once


def test_verify_catches_a_changed_table(door_dataset, tmp_path, monkeypatch):
    import shutil

    from pipeline.data.table import write_table

    copy = tmp_path / "ds" / "door"
    shutil.copytree(door_dataset[0], copy)
    steps = load_steps(copy)
    steps.action[100, 3] += 1e-3
    write_table(copy / "steps.parquet", steps)
    monkeypatch.setenv("BRIDGER_DATASETS", str(copy.parent))
    result = invoke("datasets", "verify", "door")
    assert result.exit_code == 1 and "action" in result.output


# --- DAPG expert policies -----------------------------------------------------------

def raw_storages(path: Path) -> list[np.ndarray]:
    """Every torch storage in the pickle, in file order, decoded by torch itself
    (torch.load with weights_only=True on each embedded legacy-format blob)."""
    out = []
    for op, arg, _ in pickletools.genops(path.read_bytes()):
        if op.name in ("BINBYTES", "SHORT_BINBYTES") and bytes(arg[:4]) == b"\x80\x02\x8a\n":
            storage = torch.load(io.BytesIO(bytes(arg)), weights_only=True)
            out.append(np.array(storage.tolist(), dtype=np.float64))
    return out


def reference_mean(path: Path, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """mjrl's MLP from the raw tensors: W0 b0 W1 b1 W2 b2 in_shift in_scale out_shift
    out_scale log_std, in that order in the file."""
    s = raw_storages(path)
    biases = [s[1], s[3], s[5]]
    weights = [s[i].reshape(len(b), -1) for i, b in zip((0, 2, 4), biases)]
    h = (obs - s[6]) / (s[7] + 1e-8)
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = h @ w.T + b
        h = np.tanh(h) if i < 2 else h
    return h * s[9] + s[8], s[10]


@pytest.mark.filterwarnings("ignore:TypedStorage is deprecated")
@pytest.mark.parametrize("task", TASKS)
def test_policy_matches_reference(shared_data, task):
    path = shared_data / f"adroit/dapg_policies/{task}-v0.pickle"
    policy = DapgPolicy.from_pickle(path)
    obs = np.random.default_rng(0).normal(size=(16, policy.obs_dim))
    mean, log_std = reference_mean(path, obs)
    np.testing.assert_allclose(policy.mean(obs), mean, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(policy.log_std, log_std)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_policy_succeeds_when_rolled_out(shared_data, task):
    from pipeline.data.collect import collect, success_rate
    from pipeline.envs.registry import get_task

    policy = DapgPolicy.from_pickle(shared_data / f"adroit/dapg_policies/{task}-v0.pickle")
    episodes = collect(get_task(f"adroit-{task}"), policy.mean, episodes=3, sigma=0.0, seed=0)
    # Measured over seeds 0-9 with the mean action: door, hammer, relocate 10/10, pen 6/10.
    assert success_rate(episodes) >= 2 / 3


@pytest.mark.slow
def test_rollout_ingest_round_trip(shared_data, workdirs):
    policy = shared_data / "adroit/dapg_policies/relocate-v0.pickle"
    result = invoke("ingest", "rollout:adroit-relocate", "--policy", f"dapg:{policy}",
                    "--episodes", 2, "--seed", 7, "--name", "relocate-expert")
    assert result.exit_code == 0, result.output
    folder = workdirs[0] / "relocate-expert"
    steps, meta = load_steps(folder), load_meta(folder)
    assert steps.num_episodes == 2 and len(steps) == 400 and steps.obs_dim == 39
    assert np.abs(steps.action).max() <= 1.0  # executed (clipped) actions
    assert meta["provenance"]["seed"] == 7 and meta["success_rate"] == 1.0
    assert read_mcap(folder / "episodes.mcap")[0].differences(steps) == []
    assert read_mcap(folder / "episodes.mcap")[0].seeds == [7, 8]
    # the same seed gives the same data
    again = invoke("ingest", "rollout:adroit-relocate", "--policy", f"dapg:{policy}",
                   "--episodes", 2, "--seed", 7, "--name", "again")
    assert again.exit_code == 0
    assert load_steps(workdirs[0] / "again").differences(steps) == []
