"""LeRobot v3.0: `bridger export lerobot NAME --out DIR` and `bridger ingest lerobot:DIR`.

The round trip is exact (steps.parquet equal, the meaningful meta.json fields equal, the
reset seeds in episodes.mcap equal), the folder has LeRobot's v3.0 layout, Rerun's own
LeRobot loader reads it, and bad input stops with exit 2 naming the file, leaving nothing.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.data.dataset import attach_extras, build_meta, load_meta, load_steps, write_dataset
from pipeline.data.lerobot import LeRobotExport, read_lerobot, write_lerobot
from pipeline.data.mcap_io import read_episode_seeds
from pipeline.data.steps import Episode, Steps
from pipeline.envs.registry import get_task
from tests.cli import invoke
from tests.factories import ACT, OBS, make_dataset, toy_steps

# what meta.json says about the data itself (name, provenance and created differ by design)
META_KEYS = ("format_version", "env_id", "task", "fps", "obs_dim", "action_dim", "obs_names",
             "action_names", "num_episodes", "num_steps", "episode_length", "success_labels",
             "success_rate", "stats", "cameras", "initial_state")


def same_dataset(a: Path, b: Path) -> None:
    """steps.parquet, meta.json (what it says of the data), the MCAP's seeds, the initial
    states and the camera frames (byte for byte) are equal."""
    sa, sb = load_steps(a), load_steps(b)
    assert sa.differences(sb) == []
    for name in Steps.COLUMNS:
        assert getattr(sa, name).dtype == getattr(sb, name).dtype, name
    assert pq.read_schema(a / "steps.parquet").remove_metadata() == \
        pq.read_schema(b / "steps.parquet").remove_metadata()
    ma, mb = load_meta(a), load_meta(b)
    assert {k: ma[k] for k in META_KEYS} == {k: mb[k] for k in META_KEYS}
    assert read_episode_seeds(a / "episodes.mcap") == read_episode_seeds(b / "episodes.mcap")
    ea, eb = attach_extras(a, ma, sa), attach_extras(b, mb, sb)
    assert ea.frames == eb.frames
    assert len(ea.initial_states) == len(eb.initial_states)
    for x, y in zip(ea.initial_states, eb.initial_states):
        assert list(x) == list(y) and all(np.array_equal(x[k], y[k]) for k in x)


def round_trip(workdirs, tmp_path, name: str, *extra) -> tuple[Path, Path]:
    out = tmp_path / f"{name}-lerobot"
    res = invoke("export", "lerobot", name, "--out", out, *extra)
    assert res.exit_code == 0, res.output
    res = invoke("ingest", f"lerobot:{out}", "--name", f"{name}-back")
    assert res.exit_code == 0, res.output
    back = workdirs[0] / f"{name}-back"
    assert invoke("datasets", "verify", back.name).exit_code == 0
    return out, back


@pytest.mark.parametrize("extra", [[], ["--data-file-size-mb", "0.0005"]], ids=["one-file", "many-files"])
def test_round_trip_is_exact(workdirs, tmp_path, extra):
    src = make_dataset(workdirs[0], "toy")
    out, back = round_trip(workdirs, tmp_path, "toy", *extra)
    same_dataset(src, back)
    n_files = len(list((out / "data").rglob("*.parquet")))
    assert n_files == (1 if not extra else 4)        # whole episodes per file
    prov = load_meta(back)["provenance"]
    assert prov["source"] == "lerobot" and prov["folder"] == str(out.resolve())
    assert len(prov["sha256"]) == 64 and "meta/info.json" in prov["files"]
    assert sum(k.startswith("data/") for k in prov["files"]) == n_files
    assert prov["exported_from"]["source"] == "test"
    assert prov["license"] == "made up for the test"   # the original's, carried through


def test_round_trip_without_names_success_labels_or_env(workdirs, tmp_path):
    steps = toy_steps(fps=7)
    steps.success[:] = False                      # no labels: no step marked successful
    src = make_dataset(workdirs[0], "bare", steps, names=False, success=False, env_id=None, fps=7)
    out, back = round_trip(workdirs, tmp_path, "bare")
    same_dataset(src, back)
    info = json.loads((out / "meta/info.json").read_text())
    assert "next.success" not in info["features"] and info["fps"] == 7
    assert info["features"]["observation.state"]["names"] is None
    meta = load_meta(back)
    assert meta["success_labels"] is False and meta["success_rate"] is None


def test_chunk_folders_roll_over(tmp_path):
    """chunks_size files per chunk folder, then chunk-001 (update_chunk_file_indices)."""
    steps = toy_steps(lengths=(3, 4, 5, 2, 6))
    write_lerobot(tmp_path, steps, LeRobotExport(fps=20, task="t", chunks_size=2,
                                                 data_files_size_in_mb=1e-6))
    files = sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "data").rglob("*.parquet"))
    assert files == ["data/chunk-000/file-000.parquet", "data/chunk-000/file-001.parquet",
                     "data/chunk-001/file-000.parquet", "data/chunk-001/file-001.parquet",
                     "data/chunk-002/file-000.parquet"]
    back = Steps.from_episodes(read_lerobot(tmp_path).episodes, 20)
    assert steps.differences(back) == []


def door_demos(shared_data) -> Path:
    path = shared_data / "adroit/door-v0_demos.pickle"
    if not path.is_file():
        pytest.skip(f"{path} not found (the hand_dapg door demonstrations; see datasets/README.md)")
    return path


def test_door_human_round_trip(workdirs, tmp_path, shared_data):
    res = invoke("ingest", f"dapg:{door_demos(shared_data)}", "--name", "door-human")
    assert res.exit_code == 0, res.output
    out, back = round_trip(workdirs, tmp_path, "door-human")
    same_dataset(workdirs[0] / "door-human", back)
    meta = load_meta(back)
    assert (meta["num_episodes"], meta["num_steps"], meta["fps"]) == (25, 6729, 100.0)
    assert (meta["env_id"], meta["task"]) == ("AdroitHandDoor-v1", "adroit-door")
    info = json.loads((out / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (25, 6729, 100)
    features = info["features"]
    obs_names = meta["obs_names"]
    assert features["observation.state"]["shape"] == [27]          # the hand's joints ...
    assert features["observation.state"]["names"] == obs_names[:27] and obs_names[26] == "THJ0"
    assert features["observation.environment_state"]["shape"] == [12]   # ... and the door's
    assert features["observation.environment_state"]["names"][:2] == ["latch", "door_hinge"]
    assert features["action"]["shape"] == [28]
    assert info["robot_type"] == "adroit_shadow_hand"
    check_diffusion_inputs(out)
    tasks = pq.read_table(out / "meta/tasks.parquet")["__index_level_0__"].to_pylist()
    assert tasks == [get_task("adroit-door").instruction]


# --- what LeRobot's diffusion policy asks of a dataset ---------------------------------

def check_diffusion_inputs(folder: Path) -> dict:
    """The checks `lerobot-train --policy.type=diffusion` makes of a dataset before training
    (LeRobot 0.6: `datasets/utils.dataset_to_policy_features` sorts info.json's features into
    VISUAL (image/video, shape (h, w, c) -> (c, h, w)), ENV (observation.environment_state),
    STATE (any other observation.*) and ACTION; `DiffusionConfig.validate_features` wants at
    least one image or the environment state, and images of one shape; the model conditions
    on observation.state; the normaliser needs mean, std, min and max of each of them), applied
    at the format level, since lerobot needs Python >= 3.12: the shapes are also those of the
    data files' columns and of stats.json, whose min and max are the data's. Returns
    {feature: (kind, shape)}."""
    info = json.loads((folder / "meta/info.json").read_text())
    stats = json.loads((folder / "meta/stats.json").read_text())
    kinds = {}
    for key, ft in info["features"].items():
        shape = tuple(ft["shape"])
        if ft["dtype"] in ("image", "video"):
            assert len(shape) == 3 and ft["names"][2] in ("channel", "channels"), key
            kinds[key] = ("VISUAL", (shape[2], shape[0], shape[1]))
        elif key == "observation.environment_state":
            kinds[key] = ("ENV", shape)
        elif key.startswith("observation"):
            kinds[key] = ("STATE", shape)
        elif key.startswith("action"):
            kinds[key] = ("ACTION", shape)
    inputs = {k: v for k, v in kinds.items() if v[0] != "ACTION"}
    assert any(kind in ("VISUAL", "ENV") for kind, _ in inputs.values()), \
        "You must provide at least one image or the environment state among the inputs."
    assert inputs.get("observation.state", ("",))[0] == "STATE"     # config.robot_state_feature
    assert kinds.get("action", ("",))[0] == "ACTION"
    assert len({shape for kind, shape in inputs.values() if kind == "VISUAL"}) <= 1
    tables = [pq.read_table(p) for p in sorted((folder / "data").rglob("*.parquet"))]
    for key, (kind, shape) in kinds.items():
        for t in tables:
            typ = t.schema.field(key).type
            if kind == "VISUAL":
                assert pa.types.is_struct(typ), key
            elif shape == (1,):
                assert not pa.types.is_nested(typ), key
            else:
                assert pa.types.is_fixed_size_list(typ) and (typ.list_size,) == shape, (key, typ)
        want = (3, 1, 1) if kind == "VISUAL" else shape
        for stat in ("mean", "std", "min", "max"):
            x = np.asarray(stats[key][stat], dtype=np.float64)
            assert x.shape == want and np.isfinite(x).all(), (key, stat, x.shape)
        assert (np.asarray(stats[key]["std"]) >= 0).all()
        if kind != "VISUAL":
            values = np.concatenate([np.asarray(t[key].combine_chunks().flatten()).reshape(len(t), -1)
                                     for t in tables])
            np.testing.assert_array_equal(stats[key]["min"], values.min(0).astype(np.float64), err_msg=key)
            np.testing.assert_array_equal(stats[key]["max"], values.max(0).astype(np.float64), err_msg=key)
    return kinds


def door_like(workdirs, name="door-like", steps: Steps | None = None) -> Path:
    """A small dataset of the adroit-door task's dims and names, random values."""
    from pipeline.envs.names import dimension_names

    rng = np.random.default_rng(3)
    steps = steps or Steps.from_episodes([Episode.build(
        rng.normal(size=(n, 39)), rng.uniform(-1, 1, (n, 28)), rng.normal(size=n), np.r_[np.zeros(n - 1, bool), True],
        np.zeros(n, bool), np.zeros(n, bool), seed=n) for n in (5, 3, 7)], 100)
    obs, act = dimension_names("adroit-door")
    meta = build_meta(steps, name, 100, {"source": "test", "license": "made up for the test"},
                      env_id="AdroitHandDoor-v1", task="adroit-door", obs_names=list(obs), action_names=list(act))
    folder = workdirs[0] / name
    folder.mkdir()
    write_dataset(folder, steps, meta)
    return folder


def test_state_only_export_passes_diffusions_feature_check(workdirs, tmp_path):
    """A task's export splits the observation into the robot's state and the scene's
    (Task.robot_state_dims), sets robot_type and the task's sentence, and reads back exactly."""
    src = door_like(workdirs)
    out, back = round_trip(workdirs, tmp_path, "door-like")
    same_dataset(src, back)
    kinds = check_diffusion_inputs(out)
    assert kinds["observation.state"] == ("STATE", (27,)) and kinds["observation.environment_state"] == ("ENV", (12,))
    info = json.loads((out / "meta/info.json").read_text())
    assert list(info["features"])[:3] == ["observation.state", "observation.environment_state", "action"]
    assert info["robot_type"] == "adroit_shadow_hand"
    text = get_task("adroit-door").instruction
    assert pq.read_table(out / "meta/tasks.parquet")["__index_level_0__"].to_pylist() == [text]
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    assert eps["tasks"].to_pylist() == [[text]] * 3
    assert np.shape(eps["stats/observation.environment_state/mean"].to_pylist()[0]) == (12,)
    meta = load_meta(back)
    assert meta["task"] == "adroit-door" and meta["provenance"]["robot_type"] == "adroit_shadow_hand"
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    joined = np.concatenate([np.stack(data[k].to_numpy(zero_copy_only=False))
                             for k in ("observation.state", "observation.environment_state")], axis=1)
    np.testing.assert_array_equal(joined, load_steps(src).observation)


def test_an_earlier_export_without_environment_state_still_reads(workdirs, tmp_path):
    """Exports made before the split: the whole observation in observation.state, the task
    text the registry name, robot_type null. They ingest as before, exactly."""
    from dataclasses import replace

    src = door_like(workdirs)
    meta, steps = load_meta(src), load_steps(src)
    steps.seeds = read_episode_seeds(src / "episodes.mcap")
    spec = replace(LeRobotExport.of_dataset(meta, steps.seeds), state_dims=None, robot_type=None, task="adroit-door")
    out = tmp_path / "old"
    out.mkdir()
    info = write_lerobot(out, steps, spec)
    assert info["features"]["observation.state"]["shape"] == [39] and "observation.environment_state" not in info["features"]
    res = invoke("ingest", f"lerobot:{out}", "--name", "old-back")
    assert res.exit_code == 0, res.output
    same_dataset(src, workdirs[0] / "old-back")


def test_bad_environment_state_is_refused(workdirs, tmp_path):
    door_like(workdirs)
    out = tmp_path / "o"
    assert invoke("export", "lerobot", "door-like", "--out", out).exit_code == 0
    path = out / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    i = t.column_names.index("observation.environment_state")
    short = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(len(t) * 11, np.float32)), 11)
    pq.write_table(t.set_column(i, pa.field("observation.environment_state", short.type), short), path)
    res = invoke("ingest", f"lerobot:{out}", "--name", "x")
    assert res.exit_code == 2 and f"{path}" in " ".join(res.output.split()), res.output
    assert "observation.environment_state has rows of [11] values" in " ".join(res.output.split())
    assert not (workdirs[0] / "x").exists()


def test_options_override_the_tasks_robot_and_text(workdirs, tmp_path):
    door_like(workdirs)
    out = tmp_path / "o"
    res = invoke("export", "lerobot", "door-like", "--out", out, "--robot-type", "my_hand", "--task-text", "Do it.")
    assert res.exit_code == 0, res.output
    assert json.loads((out / "meta/info.json").read_text())["robot_type"] == "my_hand"
    assert pq.read_table(out / "meta/tasks.parquet")["__index_level_0__"].to_pylist() == ["Do it."]


def test_an_unsplit_export_is_what_diffusion_refuses(workdirs, tmp_path):
    """Without a task that says where the robot's state ends, the whole observation is
    observation.state (as exports did before the split), robot_type null: the diffusion check
    refuses it, as LeRobot does. Such a folder still reads back exactly (test_round_trip_is_exact)."""
    make_dataset(workdirs[0], "toy")
    out = tmp_path / "toy-lerobot"
    assert invoke("export", "lerobot", "toy", "--out", out).exit_code == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert "observation.environment_state" not in info["features"] and info["robot_type"] is None
    with pytest.raises(AssertionError, match="at least one image or the environment state"):
        check_diffusion_inputs(out)


# --- the layout, as LeRobot v3.0 has it -------------------------------------------------

def test_layout_matches_lerobot_v3(workdirs, tmp_path):
    make_dataset(workdirs[0], "toy")
    out = tmp_path / "toy-lerobot"
    assert invoke("export", "lerobot", "toy", "--out", out).exit_code == 0
    steps = load_steps(workdirs[0] / "toy")
    n, e = len(steps), steps.num_episodes
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "data/chunk-000/file-000.parquet", "meta/bridger.json",
        "meta/episodes/chunk-000/file-000.parquet", "meta/info.json", "meta/stats.json",
        "meta/tasks.parquet"]
    info = json.loads((out / "meta/info.json").read_text())
    assert list(info) == ["codebase_version", "robot_type", "total_episodes", "total_frames",
                          "total_tasks", "chunks_size", "data_files_size_in_mb",
                          "video_files_size_in_mb", "fps", "splits", "data_path", "video_path",
                          "features"]
    assert info["codebase_version"] == "v3.0" and info["video_path"] is None
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (e, n, 1)
    assert (info["chunks_size"], info["data_files_size_in_mb"]) == (1000, 100)
    assert all(isinstance(info[k], int) for k in ("fps", "chunks_size", "data_files_size_in_mb",
                                                   "video_files_size_in_mb", "total_frames"))
    assert info["splits"] == {"train": f"0:{e}"} and isinstance(info["fps"], int)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    want = {"observation.state": ("float32", [OBS]), "action": ("float32", [ACT]),
            "next.reward": ("float64", [1]), "next.done": ("bool", [1]),
            "next.terminated": ("bool", [1]), "next.truncated": ("bool", [1]),
            "next.success": ("bool", [1]), "timestamp": ("float32", [1]),
            "frame_index": ("int64", [1]), "episode_index": ("int64", [1]),
            "index": ("int64", [1]), "task_index": ("int64", [1])}
    assert {k: (v["dtype"], v["shape"]) for k, v in info["features"].items()} == want
    assert list(info["features"])[-5:] == ["timestamp", "frame_index", "episode_index", "index",
                                           "task_index"]      # DEFAULT_FEATURES come last
    assert info["features"]["observation.state"]["names"] == [f"joint_{i}" for i in range(OBS)]
    assert info["features"]["action"]["names"] == ["x", "y", "z"]

    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    arrow = {"float32": pa.float32(), "float64": pa.float64(), "bool": pa.bool_(), "int64": pa.int64()}
    for key, (dtype, shape) in want.items():
        typ = data.schema.field(key).type
        if shape == [1]:
            assert typ == arrow[dtype], key                   # datasets.Value: a plain column
        else:
            assert pa.types.is_fixed_size_list(typ) and typ.list_size == shape[0], key
            assert typ.value_type == arrow[dtype], key        # datasets.Sequence(length=n)
    assert data.column_names == list(want)
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.state"] == {"feature": {"dtype": "float32", "_type": "Value"},
                                       "length": OBS, "_type": "Sequence"}
    assert hf["next.reward"] == {"dtype": "float64", "_type": "Value"}
    assert pq.ParquetFile(out / "data/chunk-000/file-000.parquet").metadata.num_row_groups == e
    np.testing.assert_array_equal(data["index"].to_numpy(), np.arange(n))
    np.testing.assert_array_equal(data["timestamp"].to_numpy(), steps.timestamp.astype(np.float32))
    np.testing.assert_array_equal(data["next.done"].to_numpy(), steps.terminated | steps.truncated)

    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet")
    assert eps.column_names[:7] == ["episode_index", "tasks", "length", "data/chunk_index",
                                    "data/file_index", "dataset_from_index", "dataset_to_index"]
    assert eps.column_names[-2:] == ["meta/episodes/chunk_index", "meta/episodes/file_index"]
    assert eps.schema.field("tasks").type == pa.list_(pa.string())
    for c in ("episode_index", "length", "data/chunk_index", "dataset_from_index"):
        assert eps.schema.field(c).type == pa.int64()
    bounds = steps.episode_bounds()
    assert eps["dataset_from_index"].to_pylist() == bounds[:, 0].tolist()
    assert eps["dataset_to_index"].to_pylist() == bounds[:, 1].tolist()
    assert eps["length"].to_pylist() == np.diff(bounds, axis=1)[:, 0].tolist()
    stats_keys = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
    for key in want:
        for stat in stats_keys:
            assert f"stats/{key}/{stat}" in eps.column_names, (key, stat)
    first = eps.slice(0, 1).to_pylist()[0]
    x0 = steps.observation[bounds[0, 0]:bounds[0, 1]].astype(np.float64)
    np.testing.assert_allclose(first["stats/observation.state/mean"], x0.mean(0), rtol=1e-12)
    assert first["stats/observation.state/count"] == [int(bounds[0, 1] - bounds[0, 0])]

    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(want)
    for key in want:
        assert list(stats[key]) == stats_keys
    np.testing.assert_allclose(stats["action"]["max"], steps.action.max(0), rtol=0, atol=0)
    assert stats["observation.state"]["count"] == [n]

    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.column_names == ["task_index", "__index_level_0__"]
    assert tasks.to_pylist() == [{"task_index": 0, "__index_level_0__": "Toy-v0"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]


# --- Rerun's LeRobot loader -------------------------------------------------------------

RERUN_PROBE = """
import json, sys
import rerun as rr
from rerun.chunk import RrdReader
folder, rrd = sys.argv[1], sys.argv[2]
rec = rr.RecordingStream("bridger-lerobot-check")
rec.save(rrd)
rec.log_file_from_path(folder)
rec.flush()
rec.disconnect()
reader = RrdReader(rrd)
out = {}
for store in reader.recordings():
    if not store.recording_id.startswith("episode_"):
        continue
    for chunk in reader.stream(store=store).to_chunks():
        batch = chunk.to_record_batch()
        entry = out.setdefault(store.recording_id, {}).setdefault(chunk.entity_path, {})
        if chunk.is_static and "SeriesLines:names" in batch.schema.names:
            entry["names"] = [x for cell in batch.column("SeriesLines:names").to_pylist() for x in cell]
        elif "Scalars:scalars" in batch.schema.names:
            entry.setdefault("frame", []).extend(batch.column("frame_index").cast("int64").to_pylist())
            entry.setdefault("values", []).extend(batch.column("Scalars:scalars").to_pylist())
print(json.dumps(out))
"""


def test_rerun_loader_reads_the_export(workdirs, tmp_path):
    make_dataset(workdirs[0], "toy")
    out = tmp_path / "toy-lerobot"
    assert invoke("export", "lerobot", "toy", "--out", out).exit_code == 0
    res = subprocess.run([sys.executable, "-c", RERUN_PROBE, str(out), str(tmp_path / "toy.rrd")],
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "RERUN_ANALYTICS": "false"})
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    steps = load_steps(workdirs[0] / "toy")
    assert sorted(seen) == [f"episode_{i}" for i in range(steps.num_episodes)]
    for e, (start, end) in enumerate(steps.episode_bounds()):
        ep = seen[f"episode_{e}"]
        for entity, column in (("/observation.state", steps.observation), ("/action", steps.action),
                               ("/next.reward", steps.reward[:, None])):
            assert ep[entity]["frame"] == list(range(end - start)), (e, entity)
            np.testing.assert_array_equal(np.asarray(ep[entity]["values"]), column[start:end])
        assert ep["/observation.state"]["names"] == [f"joint_{i}" for i in range(OBS)]


# --- bad input --------------------------------------------------------------------------

def fails(workdirs, *args, says: str):
    res = invoke(*args)
    text = " ".join(res.output.split())
    assert res.exit_code == 2, res.output
    assert says in text, res.output
    left = [p.name for p in workdirs[0].iterdir() if p.name not in ("toy",)]
    assert left == [], left
    return text


@pytest.fixture()
def exported(workdirs, tmp_path) -> Path:
    make_dataset(workdirs[0], "toy")
    out = tmp_path / "toy-lerobot"
    assert invoke("export", "lerobot", "toy", "--out", out).exit_code == 0
    return out


def test_missing_info_json(workdirs, exported):
    (exported / "meta/info.json").unlink()
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{exported / 'meta/info.json'}: missing")


def test_wrong_codebase_version(workdirs, exported):
    info_path = exported / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["codebase_version"] = "v2.1"
    info_path.write_text(json.dumps(info))
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{info_path}: codebase_version 'v2.1'")


def test_missing_feature(workdirs, exported):
    info_path = exported / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["action"]
    info_path.write_text(json.dumps(info))
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{info_path}: features lack 'action'")


def test_non_finite_values(workdirs, exported):
    path = exported / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    obs = t["observation.state"].combine_chunks()
    values = obs.flatten().to_numpy().copy()
    values[OBS * 8 + 2] = math.nan                 # a step of episode 2
    fixed = pa.FixedSizeListArray.from_arrays(pa.array(values), OBS)
    pq.write_table(t.set_column(0, pa.field("observation.state", fixed.type), fixed), path)
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{path}: episode 2: observations hold 1 NaN or infinite values")


def test_damaged_data_file(workdirs, exported):
    path = exported / "data/chunk-000/file-000.parquet"
    path.write_bytes(path.read_bytes()[:200])
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{path}: not a readable Parquet file")


def test_not_a_folder(workdirs, tmp_path):
    fails(workdirs, "ingest", f"lerobot:{tmp_path / 'nope'}", "--name", "x",
          says=f"{tmp_path / 'nope'}: no such folder")
    (tmp_path / "f.json").write_text("{}")
    fails(workdirs, "ingest", f"lerobot:{tmp_path / 'f.json'}", "--name", "x", says="is a file")


def test_export_refuses_an_existing_folder(workdirs, exported, tmp_path):
    fails(workdirs, "export", "lerobot", "toy", "--out", exported, says="already exists")
    assert invoke("export", "lerobot", "toy", "--out", exported, "--overwrite").exit_code == 0
    other = tmp_path / "precious"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    fails(workdirs, "export", "lerobot", "toy", "--out", other, "--overwrite",
          says="not a LeRobot dataset")
    assert (other / "notes.txt").read_text() == "keep me"


def test_export_refuses_a_fractional_fps(workdirs, tmp_path):
    make_dataset(workdirs[0], "toy", fps=12.5)
    out = tmp_path / "frac"
    fails(workdirs, "export", "lerobot", "toy", "--out", out, says="fps 12.5 is not a whole number")
    assert not out.exists() and list(tmp_path.glob(".frac*")) == []


def test_export_unknown_dataset(workdirs, tmp_path):
    fails(workdirs, "export", "lerobot", "nothing", "--out", tmp_path / "o", says="no dataset named 'nothing'")


def test_reads_a_plain_lerobot_folder(workdirs, exported):
    """A folder as LeRobot's own recorders write it: `next.done` and `next.truncated` only,
    variable-length list columns, a video feature, no meta/bridger.json."""
    (exported / "meta/bridger.json").unlink()
    info_path = exported / "meta/info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["next.terminated"]
    info["features"]["observation.images.top"] = {"dtype": "video", "shape": [8, 8, 3],
                                                  "names": ["height", "width", "channels"]}
    info_path.write_text(json.dumps(info))
    path = exported / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path).drop_columns(["next.terminated"])
    for name in ("observation.state", "action"):
        i = t.column_names.index(name)
        t = t.set_column(i, name, t[name].cast(pa.list_(pa.float32())))
    pq.write_table(t, path)
    res = invoke("ingest", f"lerobot:{exported}", "--name", "plain")
    assert res.exit_code == 0, res.output
    src, back = load_steps(workdirs[0] / "toy"), load_steps(workdirs[0] / "plain")
    assert src.differences(back) == ["terminated: 1 values differ"]    # the step with both flags
    np.testing.assert_array_equal(back.terminated, src.terminated & ~src.truncated)
    meta = load_meta(workdirs[0] / "plain")
    assert meta["env_id"] is None and meta["fps"] == 20.0
    assert meta["obs_names"] == [f"joint_{i}" for i in range(OBS)]
    assert meta["provenance"]["skipped_features"] == ["observation.images.top"]
    assert "exported_from" not in meta["provenance"]


# --- Hugging Face `datasets` reads the image columns as images ---------------------------

def test_hf_datasets_decodes_the_frames_as_images(workdirs, tmp_path):
    """frames/CAMERA.parquet and the LeRobot data files carry the `huggingface` schema
    metadata (the columns' `datasets` features), so `datasets.Dataset.from_parquet` gives PIL
    images for the image column, with no cast_column(..., Image()) needed."""
    from pipeline.envs.camera import decode_image, encode_jpeg

    steps = toy_steps()
    rng = np.random.default_rng(3)
    steps.frames = {"cam": [encode_jpeg(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)) for _ in range(len(steps))]}
    meta = build_meta(steps, "cams", 20, {"source": "test", "license": "made up for the test"},
                      cameras={"cam": {"height": 12, "width": 16, "format": "jpeg"}})
    folder = workdirs[0] / "cams"
    folder.mkdir()
    write_dataset(folder, steps, meta)
    frames = folder / "frames/cam.parquet"
    hf = json.loads(pq.read_schema(frames).metadata[b"huggingface"])["info"]["features"]
    assert hf == {"episode_index": {"dtype": "int32", "_type": "Value"},
                  "frame_index": {"dtype": "int32", "_type": "Value"},
                  "timestamp": {"dtype": "float64", "_type": "Value"}, "image": {"_type": "Image"}}
    out = tmp_path / "cams-lerobot"
    assert invoke("export", "lerobot", "cams", "--out", out).exit_code == 0

    datasets = pytest.importorskip("datasets")
    from PIL import Image

    for path, column in ((frames, "image"), (out / "data/chunk-000/file-000.parquet", "observation.images.cam")):
        ds = datasets.Dataset.from_parquet(str(path), cache_dir=str(tmp_path / "hf-cache"), keep_in_memory=True)
        assert isinstance(ds.features[column], datasets.Image), (path, ds.features)
        assert len(ds) == len(steps)
        for r in (0, len(steps) - 1):
            img = ds[r][column]
            assert isinstance(img, Image.Image) and img.size == (16, 12), path
            np.testing.assert_array_equal(np.asarray(img.convert("RGB")), decode_image(steps.frames["cam"][r]))
    # the frames still read as ours, and the dataset still verifies
    assert invoke("datasets", "verify", "cams").exit_code == 0
