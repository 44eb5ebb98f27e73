"""Image observations: one camera's frame packed after the state, so that windows, the
normaliser, the rollout loop, the chunk functions and the sources all handle an observation
that sees as they handle a state vector.

    spec = ImageSpec("top", 64, 64)
    obs = spec.pack(state (S,), frame (64, 64, 3) uint8)      # (S + 3·64·64,) float64, raw
    env = ImageObservation(task.make(seed), spec, needed=frames_needed(window))

The raw packed observation is the state, then the frame's pixels, 0..255, in CHW order. Its
normaliser (`image_normalizer`) keeps the state's min-max and maps every pixel with the fixed
range [0, 255] to [-1, 1], which is what the image net expects (pipeline/nets/image.py,
`ImageMLPNet`: pixel / 127.5 − 1). Training packs the dataset's stored frames
(frames/CAMERA.parquet, JPEG) and evaluation packs frames rendered live from the same camera at
the same size, passed through the same JPEG encoding, so both see the same kind of image.

Rendering is the cost on a CPU (software EGL: about 30 ms a 64 × 64 frame of the wiping scene
here), so `ImageObservation` renders only the observations a policy will see: with obs_horizon
To and action_horizon Ha a chunk is planned every Ha steps from the last To observations, so
observation i is seen only where (−i) mod Ha ≤ To − 1 (`frames_needed`); the others carry the
last rendered frame (never read).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from pipeline.data.normalize import MinMax, Normalizer


@dataclass(frozen=True)
class ImageSpec:
    """Which camera a policy sees, at what size."""

    camera: str
    height: int
    width: int

    @property
    def pixels(self) -> int:
        return 3 * self.height * self.width

    def pack(self, state: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """state (..., S), frame (..., h, w, 3) uint8 -> (..., S + 3·h·w) float64, pixels raw 0..255."""
        frame = np.asarray(frame)
        if frame.shape[-3:] != (self.height, self.width, 3):
            raise ValueError(f"camera {self.camera}: expected {self.height}x{self.width} RGB frames, got "
                             f"{frame.shape[-3:]}")
        chw = np.moveaxis(frame, -1, -3).reshape(*frame.shape[:-3], self.pixels)
        return np.concatenate([np.asarray(state, np.float64), chw.astype(np.float64)], axis=-1)

    def unpack(self, obs: np.ndarray, state_dim: int) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of `pack`: (state (..., S), frame (..., h, w, 3) uint8)."""
        obs = np.asarray(obs)
        chw = obs[..., state_dim:].reshape(*obs.shape[:-1], 3, self.height, self.width)
        return obs[..., :state_dim], np.clip(np.rint(np.moveaxis(chw, -3, -1)), 0, 255).astype(np.uint8)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "ImageSpec | None":
        return None if not d else cls(str(d["camera"]), int(d["height"]), int(d["width"]))


def image_normalizer(state: Normalizer, spec: ImageSpec) -> Normalizer:
    """The state's normaliser extended over the packed pixels, each with the range [0, 255]."""
    n = spec.pixels
    obs = MinMax(np.concatenate([state.obs.low, np.zeros(n)]), np.concatenate([state.obs.high, np.full(n, 255.0)]),
                 state.obs.eps)
    return Normalizer(obs, state.action)


def frames_needed(obs_horizon: int, action_horizon: int) -> Callable[[int], bool]:
    """Whether observation i (0 = the reset's) is in a window a chunk is planned from."""
    return lambda i: (-int(i)) % action_horizon <= obs_horizon - 1


def jpeg_round_trip(frame: np.ndarray, quality: int) -> np.ndarray:
    """The frame as a dataset stores it and training reads it back (JPEG at `quality`)."""
    from pipeline.envs.camera import decode_image, encode_jpeg  # noqa: PLC0415

    return decode_image(encode_jpeg(frame, quality))


def _gym():
    import gymnasium  # noqa: PLC0415

    return gymnasium


class ImageObservation(_gym().Wrapper):
    """An env whose observations are `spec.pack(state, frame)`; frames rendered where `needed(i)`
    (every observation when None), JPEG-encoded at `quality` and decoded (None: raw frames)."""

    def __init__(self, env, spec: ImageSpec, needed: Callable[[int], bool] | None = None,
                 quality: int | None = 90):
        from pipeline.envs.camera import Camera  # noqa: PLC0415

        gym = _gym()
        super().__init__(env)
        self.image, self.needed, self.quality = spec, needed, quality
        self.camera = Camera(env, spec.camera, spec.height, spec.width)
        state = env.observation_space
        self.observation_space = gym.spaces.Box(
            np.concatenate([np.broadcast_to(state.low, state.shape), np.zeros(spec.pixels)]),
            np.concatenate([np.broadcast_to(state.high, state.shape), np.full(spec.pixels, 255.0)]),
            dtype=np.float64)
        self.t, self.frame, self.rendered = 0, None, 0

    def _observe(self, state) -> np.ndarray:
        if self.frame is None or self.needed is None or self.needed(self.t):
            frame = self.camera.frame()
            self.frame = jpeg_round_trip(frame, self.quality) if self.quality else frame
            self.rendered += 1
        return self.image.pack(state, self.frame)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.t, self.frame = 0, None
        return self._observe(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        return self._observe(obs), reward, terminated, truncated, info

    def close(self):
        self.camera.close()
        super().close()
