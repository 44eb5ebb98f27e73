"""Camera frames and initial states as dataset data.

`bridger ingest rollout:TASK --camera NAME` renders a frame a step; `bridger ingest dapg:...
--camera NAME` rebuilds the door demos' poses from their observations and initial states;
the frames live in frames/NAME.parquet and as foxglove.CompressedImage in episodes.mcap,
which Rerun's own MCAP loader reads as images; initial states in initial_states.parquet and
/episode/initial_state; both survive the LeRobot round trip, and Rerun's LeRobot loader
shows the frames.
"""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from pipeline.data.dataset import attach_extras, load_meta, load_steps
from pipeline.data.extras import read_frames, read_initial_states
from pipeline.data.safe_pickle import safe_load
from pipeline.envs.camera import CameraError, decode_image, encode_jpeg, parse_size
from tests.cli import invoke

DOOR_POLICY = "adroit/dapg_policies/door-v0.pickle"
RERUN = Path(sys.executable).parent / "rerun"          # the CLI of the rerun-sdk in this environment


def test_sizes_and_names_are_checked():
    assert parse_size("96x128") == (96, 128)
    for bad in ("128", "0x128", "128x5000", "axb"):
        with pytest.raises(CameraError):
            parse_size(bad)


def test_jpeg_round_trip_keeps_the_picture():
    rgb = np.zeros((32, 48, 3), np.uint8)
    rgb[:, :24] = (200, 30, 30)
    back = decode_image(encode_jpeg(rgb))
    assert back.shape == (32, 48, 3)
    assert np.abs(back.astype(int) - rgb).mean() < 3


def test_image_stats_from_histograms_equal_the_direct_computation():
    """LeRobot image statistics come from per-channel pixel histograms (one decode a frame);
    they equal numpy's over the decoded pixels, quantiles included."""
    from pipeline.data.lerobot import QUANTILES, image_stats, pixel_histogram

    rng = np.random.default_rng(1)
    frames = [encode_jpeg(rng.integers(0, 256, (20, 24, 3), dtype=np.uint8)) for _ in range(5)]
    x = np.stack([decode_image(b) for b in frames]).reshape(-1, 3).astype(np.float64) / 255.0
    got = image_stats(pixel_histogram(frames), len(frames))
    want = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    want.update({f"q{int(round(q * 100)):02d}": v for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0))})
    for stat, value in want.items():
        np.testing.assert_allclose(np.asarray(got[stat]).reshape(3), value, rtol=0, atol=1e-12, err_msg=stat)
    assert np.asarray(got["mean"]).shape == (3, 1, 1) and got["count"] == [5]


def test_unknown_camera_lists_the_models_cameras():
    from pipeline.envs.camera import Camera
    from pipeline.envs.registry import get_task

    env = get_task("adroit-door").make(0)
    try:
        with pytest.raises(CameraError, match="free, fixed, vil_camera"):
            Camera(env, "nope")
    finally:
        env.close()


def test_door_pose_rebuilt_from_an_observation_is_exact():
    """From an observation whose kinematics are fresh (mj_forward after the step) the rebuilt
    pose puts palm and handle where the observation says, to rounding."""
    import mujoco

    from pipeline.envs.registry import get_task
    from pipeline.envs.rerender import _door_pose, _palm_line

    live, model = get_task("adroit-door").make(3), get_task("adroit-door").make(0)
    base, other = live.unwrapped, model.unwrapped
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(25):
        live.step(rng.uniform(-1, 1, 28).astype(np.float32))
        mujoco.mj_forward(base.model, base.data)
        obs = base._get_obs().astype(np.float64)
        other.model.body_pos[other.door_body_id] = base.model.body_pos[base.door_body_id]
        palm0, axis = _palm_line(other, obs)
        worst = max(worst, float(_door_pose(other, obs, palm0, axis).max()))
        np.testing.assert_allclose(other.data.qpos, base.data.qpos, atol=1e-12)
    assert worst < 1e-9
    live.close()
    model.close()


def _camera_messages(path):
    from pipeline.data.foxglove import CompressedImage

    with open(path, "rb") as f:
        out = [(schema.name, channel.topic, CompressedImage.FromString(m.data)) for schema, channel, m
               in make_reader(f).iter_messages(topics=["/camera/vil_camera"], log_time_order=True)]
    return out


def _rerun_images(mcap, rrd) -> int:
    res = subprocess.run([str(RERUN), "mcap", "convert", str(mcap), "-o", str(rrd)], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "RERUN_ANALYTICS": "false"})
    assert res.returncode == 0, res.stderr
    from rerun.chunk import RrdReader

    reader, rows = RrdReader(str(rrd)), 0
    for store in reader.recordings():
        for chunk in reader.stream(store=store).to_chunks():
            batch = chunk.to_record_batch()
            if chunk.entity_path == "/camera/vil_camera" and "EncodedImage:blob" in batch.schema.names:
                rows += sum(v is not None for v in batch.column("EncodedImage:blob").to_pylist())
    return rows


@pytest.mark.slow
def test_rollout_ingest_records_frames(workdirs, tmp_path, shared_data):
    policy = shared_data / DOOR_POLICY
    common = ("--policy", f"dapg:{policy}", "--episodes", "1", "--seed", "4")
    res = invoke("ingest", "rollout:adroit-door", "--name", "cam", *common, "--camera", "vil_camera",
                 "--camera-size", "64x96")
    assert res.exit_code == 0, res.output
    assert invoke("ingest", "rollout:adroit-door", "--name", "plain", *common).exit_code == 0
    ds = workdirs[0]
    cam, plain = load_steps(ds / "cam"), load_steps(ds / "plain")
    assert cam.differences(plain) == []          # rendering changes nothing of the episodes
    meta = load_meta(ds / "cam")
    assert meta["cameras"]["vil_camera"]["height"] == 64 and meta["cameras"]["vil_camera"]["width"] == 96
    frames = read_frames(ds / "cam", "vil_camera", cam)
    assert len(frames) == len(cam) == 200
    assert decode_image(frames[0]).shape == (64, 96, 3)
    assert len({bytes(f) for f in frames}) > 100  # the hand moves: frames differ
    # the MCAP holds the same bytes as foxglove.CompressedImage, one a step
    msgs = _camera_messages(ds / "cam" / "episodes.mcap")
    assert [m.data for _s, _t, m in msgs] == frames
    assert {(s, m.format, m.frame_id) for s, _t, m in msgs} == {("foxglove.CompressedImage", "jpeg", "vil_camera")}
    # initial states come with a rollout too: the env's own get_env_state() after reset
    states = read_initial_states(ds / "cam")
    assert list(states[0]) == ["qpos", "qvel", "door_body_pos"]
    assert invoke("datasets", "verify", "cam").exit_code == 0
    # Rerun's own MCAP loader shows them as images
    assert _rerun_images(ds / "cam" / "episodes.mcap", tmp_path / "cam.rrd") == 200


@pytest.fixture()
def short_demos(shared_data, tmp_path):
    """The first two door demos cut to 30 steps, in hand_dapg's pickle layout."""
    path = shared_data / "adroit/door-v0_demos.pickle"
    if not path.is_file():
        pytest.skip(f"{path} not found (the hand_dapg door demonstrations; see datasets/README.md)")
    demos = safe_load(path)[:2]
    cut = [{"observations": d["observations"][:30], "actions": d["actions"][:30], "rewards": d["rewards"][:30],
            "init_state_dict": d["init_state_dict"]} for d in demos]
    out = tmp_path / "door-v0_demos.pickle"
    out.write_bytes(pickle.dumps(cut))
    return out, demos


def test_dapg_ingest_keeps_initial_states(workdirs, short_demos):
    path, demos = short_demos
    assert invoke("ingest", f"dapg:{path}", "--name", "door").exit_code == 0
    folder = workdirs[0] / "door"
    states = read_initial_states(folder)
    assert len(states) == 2
    for state, demo in zip(states, demos):
        assert list(state) == list(demo["init_state_dict"])
        for key, value in demo["init_state_dict"].items():
            np.testing.assert_array_equal(state[key], np.asarray(value, np.float64))
    meta = load_meta(folder)
    keys = list(demos[0]["init_state_dict"])          # the source's order: door_body_pos, qpos, qvel
    assert meta["initial_state"] == {"keys": keys, "sizes": [len(demos[0]["init_state_dict"][k]) for k in keys]}
    assert sorted(keys) == ["door_body_pos", "qpos", "qvel"]
    assert meta["cameras"] == {}
    assert invoke("datasets", "verify", "door").exit_code == 0
    # tampering with the Parquet copy is found against the MCAP's /episode/initial_state
    table = pq.read_table(folder / "initial_states.parquet").slice(0, 1)
    pq.write_table(table, folder / "initial_states.parquet")
    res = invoke("datasets", "verify", "door")
    assert res.exit_code != 0 and "initial states differ" in " ".join(res.output.split())


@pytest.mark.slow
def test_dapg_demos_rerendered_and_exported(workdirs, tmp_path, short_demos):
    path, _ = short_demos
    res = invoke("ingest", f"dapg:{path}", "--name", "door", "--camera", "vil_camera", "--camera-size", "48x64")
    assert res.exit_code == 0, res.output
    folder = workdirs[0] / "door"
    meta = load_meta(folder)
    info = meta["cameras"]["vil_camera"]
    assert info["rendered"].startswith("kinematic")
    assert info["max_site_lag_m"] < 0.01        # the recorded sites lag the joints by one 2 ms substep
    steps = attach_extras(folder, meta, load_steps(folder))
    assert len(steps.frames["vil_camera"]) == 60
    assert decode_image(steps.frames["vil_camera"][0]).shape == (48, 64, 3)
    assert invoke("datasets", "verify", "door").exit_code == 0
    # `bridger view` shows them: one image entity on dataset_time, a frame a step
    from rerun.chunk import RrdReader

    from pipeline.data.dataset_view import write_dataset_view

    rrd = write_dataset_view(folder, tmp_path / "view.rrd")
    shown = []
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        if chunk.entity_path == "/cameras/vil_camera":
            b = chunk.to_record_batch()
            shown += [(t, bytes(x[0])) for t, x in zip(b.column("dataset_time").to_pylist(),
                                                       b.column("EncodedImage:blob").to_pylist())]
    assert [x for _t, x in sorted(shown)] == steps.frames["vil_camera"]
    # LeRobot: an image feature in the data files, back exactly, and Rerun's loader shows it
    out = tmp_path / "door-lerobot"
    assert invoke("export", "lerobot", "door", "--out", out).exit_code == 0
    lr = json.loads((out / "meta/info.json").read_text())
    assert lr["features"]["observation.images.vil_camera"] == {
        "dtype": "image", "shape": [48, 64, 3], "names": ["height", "width", "channels"]}
    stats = json.loads((out / "meta/stats.json").read_text())["observation.images.vil_camera"]
    assert np.asarray(stats["mean"]).shape == (3, 1, 1) and 0 < np.asarray(stats["mean"]).min() < 1
    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert data.schema.field("observation.images.vil_camera").type.names == ["bytes", "path"]
    assert invoke("ingest", f"lerobot:{out}", "--name", "door-back").exit_code == 0
    back = attach_extras(workdirs[0] / "door-back", load_meta(workdirs[0] / "door-back"),
                         load_steps(workdirs[0] / "door-back"))
    assert back.frames == steps.frames
    # a frame changed in frames/vil_camera.parquet is found against the MCAP
    from pipeline.data.extras import frames_path, image_array

    table = pq.read_table(frames_path(folder, "vil_camera"))
    images = steps.frames["vil_camera"][:]
    images[7] = images[8]
    pq.write_table(table.set_column(3, "image", image_array(images)), frames_path(folder, "vil_camera"))
    res = invoke("datasets", "verify", "door")
    assert res.exit_code != 0 and "1 frames differ" in " ".join(res.output.split())
    assert all(np.array_equal(a[k], b[k]) for a, b in zip(steps.initial_states, back.initial_states) for k in a)
    probe = ("import sys, rerun as rr\nfrom rerun.chunk import RrdReader\n"
             "rec = rr.RecordingStream('probe'); rec.save(sys.argv[2]); rec.log_file_from_path(sys.argv[1])\n"
             "rec.flush(); rec.disconnect()\nr = RrdReader(sys.argv[2]); n = 0\n"
             "for s in r.recordings():\n"
             "    for c in r.stream(store=s).to_chunks():\n"
             "        b = c.to_record_batch()\n"
             "        if c.entity_path == '/observation.images.vil_camera' and 'EncodedImage:blob' in b.schema.names:\n"
             "            n += b.num_rows\nprint(n)\n")
    res = subprocess.run([sys.executable, "-c", probe, str(out), str(tmp_path / "lr.rrd")], capture_output=True,
                         text=True, timeout=120, env={**os.environ, "RERUN_ANALYTICS": "false"})
    assert res.returncode == 0, res.stderr
    assert int(res.stdout.strip().splitlines()[-1]) == 60


def test_non_finite_initial_state_is_refused_on_export(workdirs, short_demos, tmp_path):
    import pyarrow as pa

    path, _ = short_demos
    assert invoke("ingest", f"dapg:{path}", "--name", "door").exit_code == 0
    file = workdirs[0] / "door" / "initial_states.parquet"
    table = pq.read_table(file)
    col = table.column("qpos").combine_chunks()
    values = col.values.to_numpy().copy()
    values[3] = np.nan
    table = table.set_column(table.column_names.index("qpos"), "qpos",
                             pa.FixedSizeListArray.from_arrays(pa.array(values), col.type.list_size))
    pq.write_table(table, file)
    res = invoke("export", "lerobot", "door", "--out", tmp_path / "out")
    text = " ".join(res.output.split())
    assert res.exit_code == 2 and "initial_states.parquet" in text and "NaN" in text
    assert not (tmp_path / "out").exists()


def test_camera_on_a_source_without_a_scene_is_refused(workdirs, tmp_path):
    res = invoke("ingest", "d4rl:/nonexistent.hdf5", "--name", "x", "--camera", "bad name!")
    assert res.exit_code == 2 and "--camera" in res.output
    res = invoke("ingest", "rollout:adroit-door", "--name", "x", "--policy", "scripted", "--camera", "free",
                 "--camera-size", "12x12")
    assert res.exit_code == 2 and "16..2048" in " ".join(res.output.split())
    assert [p.name for p in workdirs[0].iterdir()] == []


def test_evaluate_camera_needs_rerun(workdirs):
    res = invoke("evaluate", "gaussian", "--task", "adroit-door", "--episodes", "1", "--seeds", "0",
                 "--camera", "vil_camera")
    assert res.exit_code == 2 and "add --rerun" in " ".join(res.output.split())
