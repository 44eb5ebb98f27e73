"""Offscreen camera frames of a MuJoCo env, as JPEG bytes (what datasets and recordings store).

    cam = Camera(env, "vil_camera", height=128, width=128)   # a model camera, or "free"
    rgb = cam.frame()                                         # (H, W, 3) uint8
    data = cam.jpeg()                                         # the same frame, JPEG-encoded

`free` is MuJoCo's default free camera (the one a viewer opens with); any other name must be
one of the model's cameras (`camera_names(model)`; Adroit: fixed, vil_camera; pen adds view_1
... view_5). Rendering needs an OpenGL context: set MUJOCO_GL=egl (or osmesa) on a machine
without a display. Software EGL renders a 128 x 128 Adroit frame in roughly 10-20 ms and a
240 x 320 one in about 80 ms here, so frames cost more than the simulation they show.
"""
from __future__ import annotations

import io
import re
import warnings
from dataclasses import dataclass

import numpy as np

from pipeline.errors import UserError

FREE = "free"
JPEG_QUALITY = 90
DEFAULT_SIZE = (128, 128)          # (height, width)


class CameraError(UserError):
    """A camera that cannot be made: an unknown name, a bad size, no OpenGL context."""


def camera_names(model) -> list[str]:
    """The model's named cameras, in id order."""
    import mujoco  # noqa: PLC0415

    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]


def parse_size(text: str) -> tuple[int, int]:
    """'HxW' (e.g. 128x128, 240x320) -> (height, width), each 16..2048."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m:
        raise CameraError(f"--camera-size {text!r}: expected HEIGHTxWIDTH, e.g. 128x128")
    h, w = int(m.group(1)), int(m.group(2))
    if not (16 <= h <= 2048 and 16 <= w <= 2048):
        raise CameraError(f"--camera-size {text!r}: height and width must be 16..2048")
    return h, w


CAMERA_NAME_RULE = "a camera name is 1-64 letters, digits, '_', '.' or '-' (not '.' or '..')"


def is_camera_name(name) -> bool:
    """Whether `name` may name a camera: it becomes a file name (frames/NAME.parquet), so no
    path separators, no '.' or '..', nothing outside [A-Za-z0-9_.-], 1-64 characters."""
    return isinstance(name, str) and name not in (".", "..") and \
        re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", name) is not None


def check_camera_name(name: str) -> str:
    if not is_camera_name(name):
        raise CameraError(f"--camera {name!r}: {CAMERA_NAME_RULE}")
    return name


@dataclass(frozen=True)
class CameraSpec:
    """Record camera `name` (a model camera or "free") at height x width, JPEG `quality`."""

    name: str
    height: int = DEFAULT_SIZE[0]
    width: int = DEFAULT_SIZE[1]
    quality: int = JPEG_QUALITY

    @classmethod
    def parse(cls, name: str, size: str) -> "CameraSpec":
        """From the CLI's `--camera NAME --camera-size HxW`; CameraError when either is bad."""
        height, width = parse_size(size)
        return cls(check_camera_name(name), height, width)

    def info(self, how: str) -> dict:
        """meta.json's record of these frames; `how` says how they were made."""
        return {"height": self.height, "width": self.width, "format": "jpeg", "quality": self.quality,
                "rendered": how}


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """(H, W, 3) uint8 -> baseline JPEG bytes (Pillow)."""
    from PIL import Image  # noqa: PLC0415

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), mode="RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


MAX_IMAGE_SIDE = 8192               # the largest height or width of an image read from a file
IMAGE_FORMATS = ("JPEG", "PNG")


def image_size(data: bytes, decode: bool = False) -> tuple[int, int]:
    """(height, width) of encoded image bytes, read from the header; `decode` also decodes
    every pixel (a truncated or corrupt body fails). ValueError saying why when the bytes are
    not a JPEG or PNG image, or one over MAX_IMAGE_SIDE on a side (checked before any pixel
    is decoded, so a decompression bomb costs nothing)."""
    from PIL import Image  # noqa: PLC0415

    try:
        with warnings.catch_warnings():        # images over Pillow's warning size are refused below
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
        with im:
            width, height = im.size
            if im.format not in IMAGE_FORMATS:
                raise ValueError(f"a {im.format} image; frames are JPEG or PNG")
            if not (0 < height <= MAX_IMAGE_SIDE and 0 < width <= MAX_IMAGE_SIDE):
                raise ValueError(f"a {height}x{width} image; the most read is {MAX_IMAGE_SIDE} a side")
            if decode:
                im.convert("RGB").load()
    except ValueError:
        raise
    except Exception as exc:  # UnidentifiedImageError, OSError (truncated), DecompressionBombError ...
        raise ValueError(f"not a readable image ({type(exc).__name__}: {exc})") from None
    return height, width


def decode_image(data: bytes) -> np.ndarray:
    """Encoded image bytes (JPEG, PNG) -> (H, W, 3) uint8; ValueError (image_size) when they
    are not a readable image of at most MAX_IMAGE_SIDE a side."""
    from PIL import Image  # noqa: PLC0415

    image_size(data)
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as exc:  # a corrupt body
        raise ValueError(f"not a readable image ({type(exc).__name__}: {exc})") from None


class Camera:
    """Renders `env`'s MuJoCo scene from camera `name` ("free" or a model camera)."""

    def __init__(self, env, name: str = FREE, height: int = DEFAULT_SIZE[0], width: int = DEFAULT_SIZE[1],
                 quality: int = JPEG_QUALITY):
        import mujoco  # noqa: PLC0415

        base = env.unwrapped
        self.model, self.data, self.name, self.quality = base.model, base.data, name, int(quality)
        self.height, self.width = int(height), int(width)
        if name == FREE:
            self.camera_id = -1
        else:
            names = camera_names(self.model)
            if name not in names:
                raise CameraError(f"--camera {name!r}: this model's cameras are "
                                  f"{', '.join([FREE] + [n for n in names if n])}")
            self.camera_id = names.index(name)
        # the offscreen buffer must hold the frame: raise the model's limit where it is smaller
        vis = self.model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, self.width), max(vis.offheight, self.height)
        try:
            self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        except Exception as exc:  # no GL context: MuJoCo raises several types
            raise CameraError(f"--camera {name}: cannot render offscreen ({type(exc).__name__}: {exc}); "
                              "set MUJOCO_GL=egl (or osmesa) on a machine without a display") from exc

    @classmethod
    def of(cls, env, spec: CameraSpec) -> "Camera":
        return cls(env, spec.name, spec.height, spec.width, spec.quality)

    def frame(self) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=self.camera_id)
        return self.renderer.render()

    def jpeg(self) -> bytes:
        return encode_jpeg(self.frame(), self.quality)

    def close(self) -> None:
        renderer, self.renderer = getattr(self, "renderer", None), None
        if renderer is not None:
            renderer.close()
