"""Hostile data (issue 20): crafted LeRobot folders, D4RL and Minari files, datasets and export
options. Each is refused with one line naming the file (or option) and the problem, exit 2,
nothing half-written, and nothing that existed before changed."""
from __future__ import annotations

import hashlib
import io
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.data.dataset import build_meta, load_meta, write_dataset
from pipeline.data.extras import image_array
from pipeline.envs.camera import encode_jpeg
from tests.cli import invoke
from tests.factories import OBS, make_dataset, make_episodes, toy_steps, write_d4rl, write_minari

DATA_FILE = "data/chunk-000/file-000.parquet"


def snapshot(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under root (hidden folders included)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def fails(workdirs, *args, says: str, keep=("toy", "base")):
    """exit 2, `says` in one line of output, no traceback, no new dataset folder."""
    res = invoke(*args)
    text = " ".join(res.output.split())
    assert res.exit_code == 2, (res.output, res.exception)
    assert says in text, res.output
    assert "Traceback" not in res.output
    left = [p.name for p in workdirs[0].iterdir() if p.name not in keep]
    assert left == [], left
    return text


def camera_dataset(root: Path, name: str = "toy", size=(16, 16)) -> Path:
    """A toy dataset with camera `cam` (JPEG frames) and initial states."""
    steps = toy_steps()
    rng = np.random.default_rng(3)
    steps.frames = {"cam": [encode_jpeg(rng.integers(0, 255, (*size, 3), dtype=np.uint8))
                            for _ in range(len(steps))]}
    steps.initial_states = [{"qpos": rng.normal(size=3)} for _ in range(steps.num_episodes)]
    meta = build_meta(steps, name, 20, {"source": "test", "license": "made up for the test"},
                      env_id="Toy-v0", cameras={"cam": {"height": size[0], "width": size[1],
                                                        "format": "jpeg", "rendered": "test"}})
    folder = root / name
    folder.mkdir()
    write_dataset(folder, steps, meta)
    return folder


@pytest.fixture()
def exported(workdirs, tmp_path) -> Path:
    """A LeRobot export of a camera dataset `toy`, beside a second dataset `base`."""
    camera_dataset(workdirs[0])
    make_dataset(workdirs[0], "base")
    out = tmp_path / "toy-lerobot"
    res = invoke("export", "lerobot", "toy", "--out", out)
    assert res.exit_code == 0, res.output
    return out


def edit_json(path: Path, change) -> None:
    obj = json.loads(path.read_text())
    change(obj)
    path.write_text(json.dumps(obj))


def rename_image_feature(folder: Path, new: str) -> None:
    old = "observation.images.cam"
    edit_json(folder / "meta/info.json", lambda info: info["features"].__setitem__(
        new, info["features"].pop(old)))
    path = folder / DATA_FILE
    t = pq.read_table(path)
    pq.write_table(t.rename_columns([new if c == old else c for c in t.column_names]), path)


def set_column(folder: Path, name: str, values: pa.Array) -> None:
    path = folder / DATA_FILE
    t = pq.read_table(path)
    i = t.column_names.index(name) if name in t.column_names else None
    t = t.append_column(name, values) if i is None else t.set_column(i, name, values)
    pq.write_table(t, path)


# --- 1. paths read from or written for a folder stay inside it ---------------------------

@pytest.mark.parametrize("camera", ["../../base/steps", "../../../x", "a/b", "ABS/abs-x", "", "c\nd"],
                         ids=["sibling-dataset", "up", "slash", "absolute", "empty", "newline"])
def test_crafted_camera_feature_name_is_refused(workdirs, exported, tmp_path, camera):
    camera = camera.replace("ABS", str(tmp_path))
    before = snapshot(workdirs[0])
    feature = "observation.images." + camera
    rename_image_feature(exported, feature)
    text = fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
                 says=f"{exported / 'meta/info.json'}: feature")
    assert "a camera name is 1-64 letters" in text
    assert snapshot(workdirs[0]) == before                   # every other dataset byte-identical
    assert not (tmp_path / "x.parquet").exists() and not (tmp_path / "abs-x.parquet").exists()


@pytest.mark.parametrize("template", ["../outside/{chunk_index}-{file_index}.parquet",
                                      "/ABS/{chunk_index}-{file_index}.parquet",
                                      "data/{chunk_index.real.__class__}/{file_index}.parquet"],
                         ids=["dotdot", "absolute", "attribute"])
def test_data_path_outside_the_folder_is_refused(workdirs, exported, tmp_path, template):
    # a readable copy of the data file where the template points
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside/0-0.parquet").write_bytes((exported / DATA_FILE).read_bytes())
    template = template.replace("/ABS", str(tmp_path / "outside"))
    edit_json(exported / "meta/info.json", lambda info: info.__setitem__("data_path", template))
    text = fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
                 says=f"{exported / 'meta/info.json'}: data_path")
    assert "leads outside the folder" in text or "is not one of {chunk_index}, {file_index}" in text


def test_data_file_symlinked_outside_the_folder_is_refused(workdirs, exported, tmp_path):
    real = tmp_path / "elsewhere.parquet"
    (exported / DATA_FILE).rename(real)
    (exported / DATA_FILE).symlink_to(real)
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x", says="outside the folder")


def test_video_path_outside_the_folder_is_refused(workdirs, exported):
    edit_json(exported / "meta/info.json",
              lambda info: info.__setitem__("video_path", "../../videos/{video_key}/{chunk_index}.mp4"))
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{exported / 'meta/info.json'}: video_path")


def test_dataset_camera_name_outside_the_set_is_refused(workdirs, tmp_path):
    """meta.json `cameras` is read to find frames/NAME.parquet: a crafted name is refused."""
    folder = camera_dataset(workdirs[0])
    edit_json(folder / "meta.json", lambda m: m.__setitem__("cameras", {"../../base/steps": {}}))
    fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o", says="a camera name is 1-64")
    assert not (tmp_path / "o").exists()


# --- 2. meta/bridger.json of the wrong types ----------------------------------------------

@pytest.mark.parametrize("key,value,says", [
    ("seeds", ["1", "2", "3", "4"], "seeds[0]"),
    ("seeds", [1e30, 0, 0, 0], "seeds[0]"),
    ("seeds", [0.5, 0, 0, 0], "seeds[0]"),
    ("seeds", [-1, 0, 0, 0], "seeds[0]"),
    ("seeds", [2 ** 64, 0, 0, 0], "seeds[0]"),
    ("seeds", [True, 0, 0, 0], "seeds[0]"),
    ("seeds", "0,1,2,3", "seeds"),
    ("task", ["a"], "task"),
    ("env_id", 5, "env_id"),
    ("cameras", ["cam"], "cameras"),
    ("cameras", "cam", "cameras"),
    ("cameras", {"cam": "x"}, "cameras"),
    ("provenance", "a string", "provenance"),
    ("success_labels", "yes", "success_labels"),
    ("initial_states", "x", "initial_states"),
], ids=lambda v: str(v)[:12])
def test_sidecar_of_the_wrong_types_is_refused(workdirs, exported, key, value, says):
    edit_json(exported / "meta/bridger.json", lambda side: side.__setitem__(key, value))
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{exported / 'meta/bridger.json'}: {says}")


# --- 3. images that are not images ---------------------------------------------------------

def png_header(height: int, width: int) -> bytes:
    """A PNG that says it is height x width RGB (a few hundred bytes: a decompression bomb
    when large); its pixel data is a stub."""
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("bad", ["garbage", "truncated", "bomb", "wrong-size"])
def test_bad_image_bytes_are_refused_at_ingest(workdirs, exported, tmp_path, bad):
    col = pq.read_table(exported / DATA_FILE).column("observation.images.cam").combine_chunks()
    images = col.field("bytes").to_pylist()
    if bad == "garbage":
        images[5] = b"not an image at all"
    elif bad == "truncated":
        images[5] = images[5][:40]
    elif bad == "bomb":
        images[5] = png_header(14000, 14000)
    else:
        from PIL import Image
        buf = io.BytesIO()
        Image.new("RGB", (20, 16)).save(buf, format="PNG")
        images[5] = buf.getvalue()
    set_column(exported, "observation.images.cam", image_array(images))
    text = fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
                 says=f"{exported / DATA_FILE}: episode 0: observation.images.cam frame 5")
    if bad == "bomb":
        assert "14000x14000" in text or "196000000 pixels" in text


def test_bad_image_in_a_dataset_is_refused_at_export(workdirs, tmp_path):
    folder = camera_dataset(workdirs[0])
    path = folder / "frames/cam.parquet"
    t = pq.read_table(path)
    images = t.column("image").combine_chunks().field("bytes").to_pylist()
    images[3] = png_header(14000, 14000)
    pq.write_table(t.set_column(t.column_names.index("image"), "image", image_array(images))
                   .replace_schema_metadata(t.schema.metadata), path)
    fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o", says=f"{path}: frame 3")
    assert not (tmp_path / "o").exists()


# --- 4. D4RL and Minari files of the wrong shapes and types ----------------------------------

def d4rl(tmp_path, n=10, **over):
    cols = dict(obs=np.ones((n, 3)), act=np.ones((n, 2)), rew=np.zeros(n),
                terminals=np.r_[np.zeros(n - 1, bool), True], timeouts=np.zeros(n, bool))
    extra = over.pop("extra", {})
    cols.update(over)
    return write_d4rl(tmp_path / "d.hdf5", cols["obs"], cols["act"], cols["rew"], cols["terminals"],
                      cols["timeouts"], **extra)


@pytest.mark.parametrize("key", ["rew", "terminals", "timeouts", "obs"])
def test_d4rl_scalar_dataset_is_refused(tmp_path, workdirs, key):
    path = d4rl(tmp_path, **{key: np.float64(1.0)})
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: '")


def test_d4rl_two_d_terminals_are_refused(tmp_path, workdirs):
    path = d4rl(tmp_path, terminals=np.zeros((10, 2), bool))
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: 'terminals'")


@pytest.mark.parametrize("values", [np.array([b"no"] * 9 + [b"yes"]), np.r_[np.zeros(9), np.nan],
                                    np.r_[np.zeros(9), 2.0]], ids=["bytes", "nan", "two"])
def test_d4rl_terminals_that_are_not_flags_are_refused(tmp_path, workdirs, values):
    path = d4rl(tmp_path, terminals=values)
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: 'terminals'")
    path = d4rl(tmp_path, timeouts=values)
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: 'timeouts'")


def test_d4rl_int_env_id_is_refused(tmp_path, workdirs):
    path = d4rl(tmp_path)
    with h5py.File(path, "a") as f:
        f.attrs["env_id"] = 5
    fails(workdirs, "ingest", f"d4rl:{path}", "--name", "x", says=f"{path}: attribute env_id")


def test_d4rl_float_flags_still_read(tmp_path, workdirs):
    path = d4rl(tmp_path, terminals=np.r_[np.zeros(4), 1.0, np.zeros(5)])
    res = invoke("ingest", f"d4rl:{path}", "--name", "x")
    assert res.exit_code == 0, res.output
    assert load_meta(workdirs[0] / "x")["num_episodes"] == 2


@pytest.mark.parametrize("seed", [1e30, 0.5, -1, float(2 ** 64), "7"], ids=str)
@pytest.mark.parametrize("use_package", ["0", "1"])
def test_minari_bad_seed_is_refused(tmp_path, workdirs, monkeypatch, use_package, seed):
    from pipeline.data import readers

    monkeypatch.setattr(readers, "_have_minari", lambda: use_package == "1")
    data = write_minari(tmp_path, "ns/seed-v0", make_episodes([4, 5]))
    with h5py.File(data / "main_data.hdf5", "a") as f:
        f["episode_1"].attrs["seed"] = seed      # 2**64 (one past uint64) only fits HDF5 as a float
    fails(workdirs, "ingest", f"minari:{data}", "--name", "x", says="episode_1: seed")


# --- 5. initial_states.parquet of the wrong types -----------------------------------------

@pytest.mark.parametrize("kind", ["strings", "numeric-strings", "string-index"])
def test_initial_states_of_strings_are_refused(workdirs, tmp_path, kind):
    folder = camera_dataset(workdirs[0])
    path = folder / "initial_states.parquet"
    t = pq.read_table(path)
    n = t.num_rows
    if kind == "string-index":
        t = t.set_column(0, "episode_index", pa.array([str(i) for i in range(n)]))
    else:
        word = "abc" if kind == "strings" else "1.5"
        strings = pa.FixedSizeListArray.from_arrays(pa.array([word] * (3 * n)), 3)
        t = t.set_column(1, "qpos", strings)
    pq.write_table(t, path)
    fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o", says=f"{path}:")
    res = invoke("datasets", "verify", "toy")
    assert res.exit_code == 2 and str(path) in " ".join(res.output.split()), res.output
    assert "Traceback" not in res.output


# --- 6. boolean columns holding NaN or other numbers ----------------------------------------

@pytest.mark.parametrize("column", ["next.success", "next.terminated", "next.truncated", "next.done"])
@pytest.mark.parametrize("value", [math.nan, 2.0])
def test_nan_in_a_boolean_column_is_refused(workdirs, exported, column, value):
    n = pq.read_metadata(exported / DATA_FILE).num_rows
    set_column(exported, column, pa.array(np.full(n, value)))
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x",
          says=f"{exported / DATA_FILE}: column {column}")


def test_numeric_zero_one_flags_still_read(workdirs, exported):
    t = pq.read_table(exported / DATA_FILE)
    set_column(exported, "next.success", pa.array(t.column("next.success").to_numpy().astype(np.float32)))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "x")
    assert res.exit_code == 0, res.output


# --- 7. export options that would write non-JSON ----------------------------------------------

@pytest.mark.parametrize("size", ["inf", "-inf", "nan", "0", "-1"])
def test_export_data_file_size_must_be_finite_and_positive(workdirs, tmp_path, size):
    make_dataset(workdirs[0], "toy")
    out = tmp_path / "o"
    fails(workdirs, "export", "lerobot", "toy", "--out", out, "--data-file-size-mb", size,
          says="--data-file-size-mb")
    assert not out.exists() and list(tmp_path.glob(".o*")) == []


def test_export_writes_strict_json(workdirs, tmp_path):
    """Every JSON file of an export parses without NaN/Infinity extensions."""
    camera_dataset(workdirs[0])
    out = tmp_path / "o"
    assert invoke("export", "lerobot", "toy", "--out", out, "--data-file-size-mb", "0.001").exit_code == 0

    def refuse(name):
        raise ValueError(name)
    for path in out.rglob("*.json"):
        json.loads(path.read_text(), parse_constant=refuse)


# --- 8. export refuses a dataset missing what meta.json lists ---------------------------------

def test_export_refuses_missing_initial_states(workdirs, tmp_path):
    folder = camera_dataset(workdirs[0])
    (folder / "initial_states.parquet").unlink()
    fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o",
          says=f"{folder / 'initial_states.parquet'}: missing")
    assert not (tmp_path / "o").exists()


# --- 9. provenance claimed only when the data is what was exported ----------------------------

def test_exported_from_is_claimed_only_for_unchanged_data(workdirs, exported):
    res = invoke("ingest", f"lerobot:{exported}", "--name", "same")
    assert res.exit_code == 0, res.output
    prov = load_meta(workdirs[0] / "same")["provenance"]
    assert prov["exported_from"]["source"] == "test" and prov["license"] == "made up for the test"
    # one value changed: the folder is not the export bridger.json describes
    t = pq.read_table(exported / DATA_FILE)
    values = t["observation.state"].combine_chunks().flatten().to_numpy().copy()
    values[OBS * 3 + 1] += 1.0
    set_column(exported, "observation.state",
               pa.FixedSizeListArray.from_arrays(pa.array(values), OBS))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "changed")
    assert res.exit_code == 0, res.output
    prov = load_meta(workdirs[0] / "changed")["provenance"]
    assert "exported_from" not in prov
    claim = prov["unverified_export_claim"]
    assert claim["claimed"]["source"] == "test"
    assert DATA_FILE in claim["reason"]
    assert prov["license"] != "made up for the test"


def test_export_without_a_content_record_claims_nothing(workdirs, exported):
    """An export record with no content hashes (or a folder edited after) is not trusted."""
    edit_json(exported / "meta/bridger.json", lambda side: side.pop("content_sha256"))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "old")
    assert res.exit_code == 0, res.output
    prov = load_meta(workdirs[0] / "old")["provenance"]
    assert "exported_from" not in prov and "unverified_export_claim" in prov


# --- further cases tried: episode metadata and features of the wrong types -----------------

EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"


@pytest.mark.parametrize("column,values", [
    ("tasks", pa.array([{"a": 1}] * 4)),
    ("tasks", pa.array([[1], [2], [3], [4]])),
    ("dataset_from_index", pa.array(["0", "6", "7", "16"])),
    ("dataset_from_index", pa.array([0, None, 7, 16], pa.int64())),
    ("dataset_to_index", pa.array([0.5, 1.5, 2.5, 3.5])),
], ids=["tasks-struct", "tasks-ints", "from-strings", "from-null", "to-floats"])
def test_episode_metadata_of_the_wrong_types_is_refused(workdirs, exported, column, values):
    path = exported / EPISODES_FILE
    t = pq.read_table(path)
    pq.write_table(t.set_column(t.column_names.index(column), column, values), path)
    fails(workdirs, "ingest", f"lerobot:{exported}", "--name", "x", says=f"{path}: column {column}")


def test_image_feature_of_an_odd_shape_is_skipped(workdirs, exported):
    edit_json(exported / "meta/info.json",
              lambda info: info["features"]["observation.images.cam"].__setitem__("shape", [3]))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "x")
    assert res.exit_code == 0, (res.output, res.exception)
    meta = load_meta(workdirs[0] / "x")
    assert meta["cameras"] == {} and meta["provenance"]["skipped_features"] == ["observation.images.cam"]


def test_video_feature_with_any_name_is_skipped(workdirs, exported):
    """Video features are not read, so their names are not file names here."""
    edit_json(exported / "meta/info.json", lambda info: info["features"].__setitem__(
        "observation.images.wrist cam/left", {"dtype": "video", "shape": [8, 8, 3], "names": None}))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "x")
    assert res.exit_code == 0, (res.output, res.exception)
    assert "observation.images.wrist cam/left" in load_meta(workdirs[0] / "x")["provenance"]["skipped_features"]


def test_sidecar_camera_info_cannot_contradict_the_frames(workdirs, exported):
    """bridger.json's camera record keeps its notes, but height, width and format are the frames'."""
    edit_json(exported / "meta/bridger.json", lambda side: side["cameras"]["cam"].update(
        format=5, height="x", width=1e9, rendered="notes kept"))
    res = invoke("ingest", f"lerobot:{exported}", "--name", "x")
    assert res.exit_code == 0, (res.output, res.exception)
    cam = load_meta(workdirs[0] / "x")["cameras"]["cam"]
    assert (cam["height"], cam["width"], cam["format"], cam["rendered"]) == (16, 16, "jpeg", "notes kept")


@pytest.mark.parametrize("key", ["terminations", "truncations", "infos/success"])
@pytest.mark.parametrize("use_package", ["0", "1"])
def test_minari_flags_that_are_not_flags_are_refused(tmp_path, workdirs, monkeypatch, use_package, key):
    from pipeline.data import readers

    monkeypatch.setattr(readers, "_have_minari", lambda: use_package == "1")
    data = write_minari(tmp_path, "ns/flags-v0", make_episodes([4, 5]))
    with h5py.File(data / "main_data.hdf5", "a") as f:
        n = len(f[f"episode_1/{key}"])
        del f[f"episode_1/{key}"]
        f[f"episode_1/{key}"] = np.full(n, np.nan)
    fails(workdirs, "ingest", f"minari:{data}", "--name", "x", says="episode_1")


# --- meta.json statistics of the wrong types (read by export and verify) ------------------------

@pytest.mark.parametrize("stats", [[], {"observation": 5}, "x", {"observation": {"min": "a"}},
                                   {"observation": {"min": [[1, 2]]}}], ids=str)
def test_meta_stats_of_the_wrong_types(workdirs, tmp_path, stats):
    folder = make_dataset(workdirs[0], "toy")
    edit_json(folder / "meta.json", lambda m: m.__setitem__("stats", stats))
    text = fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o", says=f"{folder}")
    assert "stats" in text
    res = invoke("datasets", "verify", "toy")
    assert res.exit_code != 0 and res.exception is None or isinstance(res.exception, SystemExit), res.output
    assert "Traceback" not in res.output and "stats" in res.output, res.output


@pytest.mark.parametrize("key,value", [("fps", "20"), ("fps", None), ("task", ["a"]), ("env_id", 5),
                                       ("name", 3), ("obs_names", "abc"), ("obs_names", ["a"]), ("action_names", [1, 2, 3]),
                                       ("cameras", ["cam"]), ("cameras", {"cam": 5}), ("provenance", "a string"),
                                       ("success_labels", "yes")], ids=str)
def test_export_refuses_meta_of_the_wrong_types(workdirs, tmp_path, key, value):
    """meta.json fields the export copies into info.json and bridger.json are checked, so an
    export never writes a folder its own ingest refuses."""
    folder = make_dataset(workdirs[0], "toy")
    edit_json(folder / "meta.json", lambda m: m.__setitem__(key, value))
    fails(workdirs, "export", "lerobot", "toy", "--out", tmp_path / "o", says=f"{folder / 'meta.json'}: {key}")
    assert not (tmp_path / "o").exists()
