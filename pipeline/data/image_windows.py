"""Training windows whose observations see: each step's state with its camera frame packed
after it (pipeline/envs/image_obs.py), read from the dataset's frames/CAMERA.parquet.

    data, image = load_image_windows(folder, spec, "top")    # WindowDataset, ImageSpec

The frames are the JPEGs the dataset stores (`bridger ingest ... --camera NAME`), decoded at
their stored size; evaluation renders the same camera at the same size and passes each frame
through the same JPEG encoding (`ImageObservation`), so training and rollout see alike. The
normaliser is the dataset's state statistics with every pixel mapped from [0, 255] to [-1, 1]
(`image_normalizer`). A packed 64 x 64 observation is 12,288 + state values: 6,000 steps hold
about 300 MB as float32.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.data.normalize import Normalizer
from pipeline.data.steps import DataError
from pipeline.data.windows import WindowDataset, WindowSpec
from pipeline.envs.image_obs import ImageSpec, image_normalizer


def image_spec_of(meta: dict, camera: str, where: str | Path) -> ImageSpec:
    """The ImageSpec of the dataset's `camera` frames; DataError naming the cameras it has."""
    cameras = meta.get("cameras") or {}
    if camera not in cameras:
        raise DataError(f"{where}: no frames of camera {camera!r} (this dataset has "
                        f"{', '.join(sorted(cameras)) or 'no camera frames'}; make them with "
                        f"`bridger ingest ... --camera {camera}`)")
    info = cameras[camera]
    return ImageSpec(camera, int(info["height"]), int(info["width"]))


def decode_frames(images: list[bytes], spec: ImageSpec, where: str) -> np.ndarray:
    """Encoded frames -> (N, h, w, 3) uint8, each checked to be spec's size."""
    from pipeline.envs.camera import decode_image  # noqa: PLC0415

    out = np.empty((len(images), spec.height, spec.width, 3), np.uint8)
    for i, data in enumerate(images):
        try:
            frame = decode_image(data)
        except ValueError as exc:
            raise DataError(f"{where}: frame {i}: {exc}") from None
        if frame.shape != out.shape[1:]:
            raise DataError(f"{where}: frame {i} is {frame.shape[0]}x{frame.shape[1]}, meta.json says "
                            f"{spec.height}x{spec.width}")
        out[i] = frame
    return out


def load_image_windows(folder, spec: WindowSpec, camera: str, windows: int | None = None,
                       episodes: int | None = None, seed: int = 0) -> tuple[WindowDataset, ImageSpec]:
    """The dataset's windows with `camera`'s frames packed into every observation."""
    from pipeline.data.dataset import load_checked_steps, load_meta  # noqa: PLC0415
    from pipeline.data.extras import frames_path, read_frames  # noqa: PLC0415

    meta = load_meta(folder)
    image = image_spec_of(meta, camera, folder)
    steps = load_checked_steps(folder, meta)
    frames = decode_frames(read_frames(folder, camera, steps), image, str(frames_path(folder, camera)))
    steps.observation = image.pack(steps.observation, frames)
    normalizer = image_normalizer(Normalizer.from_stats(meta["stats"]), image)
    return WindowDataset(steps, normalizer, spec, windows, episodes, seed), image
