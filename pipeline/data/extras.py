"""What a dataset may hold beside the step table: initial states and camera frames.

    initial_states.parquet   one row an episode: episode_index int32, then one column per
                             state key (the DAPG demos: qpos, qvel, door_body_pos), each
                             fixed_size_list<float64>[n] - what the episode started from, so
                             it can be re-simulated or re-rendered
    frames/NAME.parquet      one row a step of camera NAME: episode_index, frame_index int32,
                             timestamp float64, image struct<bytes: binary, path: string> (the
                             Hugging Face `Image` layout LeRobot's image features use; bytes
                             are JPEG, path is null); the schema's `bridger` metadata holds
                             {camera, height, width, format}, and its `huggingface` metadata
                             the columns' `datasets` features (the image an `Image`), as in
                             LeRobot's data files, so `datasets` decodes the frames as images

Both are also in episodes.mcap (`/episode/initial_state`, `/camera/NAME`), which is what
`bridger datasets verify` compares them with.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.data.steps import DataError, Steps

INITIAL_STATES_FILE = "initial_states.parquet"
FRAMES_DIR = "frames"
IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def huggingface_metadata(features: dict[str, dict]) -> str:
    """The Arrow schema metadata value under b"huggingface" that Hugging Face `datasets`
    writes and reads back ({"info": {"features": ...}}): without it `datasets` sees the image
    struct as a plain {bytes, path} dict, with it an `Image` feature it decodes. `features`
    maps each column to its `datasets` feature JSON, e.g. {"dtype": "int32", "_type": "Value"}
    or {"_type": "Image"}."""
    return json.dumps({"info": {"features": features}})


def hf_value(dtype: str) -> dict:
    """The `datasets` feature JSON of a plain column of `dtype` (Value)."""
    return {"dtype": dtype, "_type": "Value"}


HF_IMAGE = {"_type": "Image"}


def image_array(images: list[bytes]) -> pa.StructArray:
    """Encoded images as the Hugging Face `Image` struct column (bytes, null path)."""
    return pa.StructArray.from_arrays([pa.array(images, type=pa.binary()),
                                       pa.nulls(len(images), type=pa.string())], fields=list(IMAGE_TYPE))


def check_images(images: list[bytes], where: str, size: tuple[int, int] | None = None,
                 decode: bool = False) -> None:
    """DataError "`where` frame K: ..." for the first of `images` that is not a JPEG or PNG
    of at most MAX_IMAGE_SIDE a side (pipeline.envs.camera.image_size; `decode`: every pixel
    decoded too), or not of `size` (height, width) where given."""
    from pipeline.envs.camera import image_size  # noqa: PLC0415

    for k, data in enumerate(images):
        try:
            have = image_size(data, decode=decode)
        except ValueError as exc:
            raise DataError(f"{where} frame {k}: {exc}") from None
        if size is not None and have != tuple(size):
            raise DataError(f"{where} frame {k}: a {have[0]}x{have[1]} image; the feature says "
                            f"{size[0]}x{size[1]}")


def image_bytes(col, where: Path, name: str) -> list[bytes]:
    """The bytes of an `Image` struct column; DataError when it is not one or holds nulls."""
    col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
        raise DataError(f"{where}: column {name} is {col.type}, not an image struct<bytes, path>")
    data = col.field("bytes")
    if col.null_count or data.null_count:
        raise DataError(f"{where}: column {name} has frames without image bytes (paths to files are not read)")
    return data.to_pylist()


# --- initial states ----------------------------------------------------------------------

def write_initial_states(folder: Path, states: list[dict]) -> None:
    keys = list(states[0])
    cols = {"episode_index": pa.array(np.arange(len(states), dtype=np.int32))}
    for key in keys:
        x = np.stack([s[key] for s in states]).astype(np.float64)
        cols[key] = pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1])
    pq.write_table(pa.table(cols), folder / INITIAL_STATES_FILE, compression="zstd")


def read_initial_states(folder: str | Path) -> list[dict] | None:
    """Per episode {key: float64 array}, or None when the dataset has no initial states."""
    path = Path(folder) / INITIAL_STATES_FILE
    if not path.exists():
        return None
    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types on damaged files
        raise DataError(f"{path}: not a readable Parquet file ({exc})") from exc
    if "episode_index" not in table.column_names or \
            table.column("episode_index").to_pylist() != list(range(table.num_rows)):
        raise DataError(f"{path}: episode_index must run 0, 1, 2, ... one row an episode")
    out = [{} for _ in range(table.num_rows)]
    for key in table.column_names[1:]:
        col = table.column(key).combine_chunks()
        if not pa.types.is_fixed_size_list(col.type) or col.null_count or not (
                pa.types.is_floating(col.type.value_type) or pa.types.is_integer(col.type.value_type)):
            raise DataError(f"{path}: column {key} is {col.type}, expected fixed_size_list<double> without nulls")
        x = col.values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(col), -1)
        if not np.isfinite(x).all():
            raise DataError(f"{path}: column {key} holds NaN or infinite values")
        for e in range(len(col)):
            out[e][key] = x[e]
    return out


# --- camera frames ---------------------------------------------------------------------

def frames_path(folder: str | Path, camera: str) -> Path:
    """frames/CAMERA.parquet; DataError for a camera name that is not a plain file name
    (pipeline.envs.camera.is_camera_name), so no name reaches outside the folder."""
    from pipeline.envs.camera import CAMERA_NAME_RULE, is_camera_name  # noqa: PLC0415

    if not is_camera_name(camera):
        raise DataError(f"{Path(folder)}: camera {camera!r}: {CAMERA_NAME_RULE}")
    return Path(folder) / FRAMES_DIR / f"{camera}.parquet"


def write_frames(folder: Path, steps: Steps, camera: str, info: dict) -> None:
    (folder / FRAMES_DIR).mkdir(exist_ok=True)
    table = pa.table({"episode_index": pa.array(steps.episode_index, type=pa.int32()),
                      "frame_index": pa.array(steps.frame_index, type=pa.int32()),
                      "timestamp": pa.array(steps.timestamp, type=pa.float64()),
                      "image": image_array(steps.frames[camera])})
    hf = {"episode_index": hf_value("int32"), "frame_index": hf_value("int32"),
          "timestamp": hf_value("float64"), "image": HF_IMAGE}
    table = table.replace_schema_metadata({"bridger": json.dumps({"camera": camera, **info}),
                                           "huggingface": huggingface_metadata(hf)})
    # JPEG does not compress further; the index columns do
    pq.write_table(table, frames_path(folder, camera), compression="zstd")


def read_frames(folder: str | Path, camera: str, steps: Steps | None = None) -> list[bytes]:
    """Camera `camera`'s encoded images, one a step in step-table order; with `steps`, the
    episode and frame indices are checked against the table's."""
    path = frames_path(folder, camera)
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise DataError(f"{path}: missing (meta.json lists camera {camera!r})") from None
    except Exception as exc:  # pyarrow raises several types on damaged files
        raise DataError(f"{path}: not a readable Parquet file ({exc})") from exc
    for name in ("episode_index", "frame_index", "image"):
        if name not in table.column_names:
            raise DataError(f"{path}: missing column {name}")
    if steps is not None and (
            table.num_rows != len(steps)
            or not np.array_equal(table.column("episode_index").to_numpy(), steps.episode_index)
            or not np.array_equal(table.column("frame_index").to_numpy(), steps.frame_index)):
        raise DataError(f"{path}: its {table.num_rows} frames do not line up with the "
                        f"{len(steps)} steps of steps.parquet")
    images = image_bytes(table.column("image"), path, "image")
    check_images(images, f"{path}:")          # headers only: each frame is decoded where it is used
    return images
