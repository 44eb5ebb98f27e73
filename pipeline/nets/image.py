"""A small CNN image encoder and a net that conditions on packed image observations.

    enc = ImageEncoder(channels=(32, 64, 128), embed_dim=64, activation="mish", groups=8)
    enc(images (N, 3, h, w) in [-1, 1]) -> (N, embed_dim)

In the spirit of Diffusion Policy's image variant (Chi et al. 2023: a ResNet-18 with GroupNorm
in place of BatchNorm and a spatial softmax in place of global average pooling), sized for
CPU: one Conv2d 3×3 stride 2 (padding 1, no bias) + GroupNorm(groups) + activation per entry
of `channels` (every stage strides, the first included: a 56×56 crop becomes a 28 → 14 → 7
map with the defaults, about four times cheaper than a stride-1 first stage), then a spatial
softmax and a Linear layer to embed_dim. The spatial softmax (`SpatialSoftmax`) turns each of
the C channels into a distribution over its H·W positions, softmax(feature / temperature)
with one learnable temperature (kept positive as a log), and outputs the expected (x, y)
under it, each in [-1, 1] (x across the width, y down the height): 2·C values, a keypoint
per channel. GroupNorm, never BatchNorm: a row's output must not depend on the rest of its
batch (tests/test_image_net.py checks it).

`ImageMLPNet` (kind "image") is the common net interface for packed image observations:

    net(x (B, H, A), t, cond (B, To·O)) -> {head: (B, H, A)}

cond is the flattened normalised observation window; each step's observation is
O = state_dim + 3·image_height·image_width values, the low-dimensional state (already
normalised) then one RGB frame in CHW order scaled to [-1, 1] (`pack_image_obs` writes it,
`unpack_image_obs` reads it). The net reshapes cond to (B, To, O), encodes each of the B·To
frames, and conditions a residual MLP (pipeline/nets/mlp.py) on the To frame embeddings and
the To states, (B, To·(embed_dim + state_dim)), as `PointNetMLPNet` conditions its MLP on the
cloud's encoding. So every policy (BRIDGeR, DDIM, residual) uses it unchanged.

Random-crop augmentation (Diffusion Policy's): `crop` pixels come off each axis in total.
In training mode with grad enabled every frame gets its own random offset, drawn from
torch's global RNG (the training loop seeds it); otherwise (eval, no_grad, inference_mode)
the centre crop. The encoder sees (h − crop) × (w − crop) either way.

Sampling calls the net K times with one cond: in eval mode without grad the feature is kept
with cond (the same tensor object, unmodified: same version; an inference tensor, which has
no version, is compared with a kept copy) and the encoder's weights (their versions), and
reused; a cond whose rows are all one observation is encoded once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from .common import ACTIVATIONS, FeatureCache, as_heads
from .mlp import MLPConfig, MLPNet


def pack_image_obs(state, frames):
    """state (..., S) float, frames (..., h, w, 3) uint8 -> (..., S + 3·h·w) float32: the state,
    then the frame transposed HWC -> CHW and scaled to [-1, 1] (pixel / 127.5 − 1). numpy or
    torch; a torch tensor in either argument gives a torch tensor (on frames' device)."""
    as_torch = isinstance(state, Tensor) or isinstance(frames, Tensor)
    if as_torch:
        frames = torch.as_tensor(frames)
        state = torch.as_tensor(state, device=frames.device)
        uint8 = frames.dtype == torch.uint8
    else:
        frames, state = np.asarray(frames), np.asarray(state)
        uint8 = frames.dtype == np.uint8
    if not uint8:
        raise ValueError(f"frames: expected uint8 pixels (0..255), got dtype {frames.dtype}")
    if frames.ndim < 3 or frames.shape[-1] != 3:
        raise ValueError(f"frames: expected (..., h, w, 3) RGB frames, got shape {tuple(frames.shape)}")
    if state.ndim < 1 or tuple(state.shape[:-1]) != tuple(frames.shape[:-3]):
        raise ValueError(f"state {tuple(state.shape)} and frames {tuple(frames.shape)}: expected "
                         f"(..., S) and (..., h, w, 3) with the same leading axes")
    lead, (h, w) = tuple(frames.shape[:-3]), frames.shape[-3:-1]
    if as_torch:
        pixels = frames.to(torch.float32).div(127.5).sub(1.0).movedim(-1, -3).reshape(*lead, 3 * h * w)
        return torch.cat([state.to(torch.float32), pixels], dim=-1)
    pixels = (frames.astype(np.float32) / np.float32(127.5) - np.float32(1.0))
    pixels = np.moveaxis(pixels, -1, -3).reshape(*lead, 3 * h * w)
    return np.concatenate([state.astype(np.float32), pixels], axis=-1)


def unpack_image_obs(obs, state_dim: int, h: int, w: int):
    """obs (..., S + 3·h·w) -> (state (..., S), images (..., 3, h, w)): views of obs, images
    still in [-1, 1]. numpy or torch."""
    if obs.shape[-1] != state_dim + 3 * h * w:
        raise ValueError(f"obs: expected (..., state_dim + 3·h·w = {state_dim} + 3·{h}·{w} = "
                         f"{state_dim + 3 * h * w}), got {tuple(obs.shape)}")
    lead = tuple(obs.shape[:-1])
    return obs[..., :state_dim], obs[..., state_dim:].reshape(*lead, 3, h, w)


def crop_frames(images: Tensor, crop: int, random: bool) -> Tensor:
    """(N, C, h, w) -> (N, C, h − crop, w − crop): a random offset per frame (torch's global
    RNG) when `random`, else the centre crop."""
    if crop == 0:
        return images
    N, C, h, w = images.shape
    ch, cw = h - crop, w - crop
    if not random:
        top, left = crop // 2, crop // 2
        return images[:, :, top:top + ch, left:left + cw]
    dev = images.device
    top = torch.randint(0, crop + 1, (N,), device=dev)
    left = torch.randint(0, crop + 1, (N,), device=dev)
    rows = (top[:, None] + torch.arange(ch, device=dev))[:, None, :, None]     # (N, 1, ch, 1)
    cols = (left[:, None] + torch.arange(cw, device=dev))[:, None, None, :]    # (N, 1, 1, cw)
    n = torch.arange(N, device=dev)[:, None, None, None]
    c = torch.arange(C, device=dev)[None, :, None, None]
    return images[n, c, rows, cols]


class SpatialSoftmax(nn.Module):
    """(N, C, H, W) -> (N, 2·C): per channel, softmax(feature / temperature) over the H·W
    positions and the expected (x, y) under it, in [-1, 1]; laid out [x_0, y_0, x_1, y_1, …]."""

    def __init__(self, temperature: float = 1.0, learnable: bool = True):
        super().__init__()
        if temperature <= 0:
            raise ValueError(f"temperature: expected > 0, got {temperature}")
        log_t = torch.tensor(math.log(temperature))
        if learnable:
            self.log_temperature = nn.Parameter(log_t)
        else:
            self.register_buffer("log_temperature", log_t)

    @property
    def temperature(self) -> Tensor:
        return self.log_temperature.exp()

    def forward(self, features: Tensor) -> Tensor:
        if features.dim() != 4:
            raise ValueError(f"features: expected (N, C, H, W), got {tuple(features.shape)}")
        N, C, H, W = features.shape
        attn = torch.softmax(features.reshape(N, C, H * W) / self.temperature, dim=-1)  # (N, C, H·W)
        attn = attn.reshape(N, C, H, W)
        xs = torch.linspace(-1.0, 1.0, W, device=features.device, dtype=features.dtype)
        ys = torch.linspace(-1.0, 1.0, H, device=features.device, dtype=features.dtype)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)   # (N, C): the marginal over columns · x
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)   # (N, C): the marginal over rows · y
        return torch.stack([ex, ey], dim=-1).reshape(N, 2 * C)


def conv_out(size: int, stages: int) -> int:
    """The side of the map after `stages` 3×3 stride-2 padding-1 convolutions: ceil halvings."""
    for _ in range(stages):
        size = (size + 1) // 2
    return size


class ImageEncoder(nn.Module):
    """images (N, 3, h, w) in [-1, 1] -> (N, embed_dim); each row on its own (GroupNorm)."""

    def __init__(self, channels: tuple[int, ...] = (32, 64, 128), embed_dim: int = 64,
                 activation: str = "mish", groups: int = 8, in_channels: int = 3):
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if not channels or min(channels) < 1 or embed_dim < 1 or groups < 1:
            raise ValueError(f"channels, embed_dim and groups: expected positive sizes, got "
                             f"{channels}, {embed_dim}, {groups}")
        if any(c % groups for c in channels):
            raise ValueError(f"groups: expected a divisor of every channel count {channels}, got {groups}")
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.in_channels = in_channels
        layers, width = [], in_channels
        for c in channels:
            layers += [nn.Conv2d(width, c, 3, stride=2, padding=1, bias=False), nn.GroupNorm(groups, c),
                       ACTIVATIONS[activation]()]
            width = c
        self.convs = nn.Sequential(*layers)
        self.pool = SpatialSoftmax()
        self.head = nn.Linear(2 * channels[-1], embed_dim)

    def forward(self, images: Tensor) -> Tensor:
        if images.dim() != 4 or images.shape[1] != self.in_channels:
            raise ValueError(f"images: expected (N, {self.in_channels}, h, w), got {tuple(images.shape)}")
        return self.head(self.pool(self.convs(images)))     # (N, C', h', w') -> (N, 2C') -> (N, E)


@dataclass
class ImageMLPConfig:
    """The residual MLP's fields (MLPConfig), the observation's layout and the encoder's.
    cond_dim = obs_horizon · (state_dim + 3·image_height·image_width), the packed window the
    net is given; the MLP itself is conditioned on obs_horizon · (embed_dim + state_dim)."""

    action_dim: int
    horizon: int
    cond_dim: int
    state_dim: int
    obs_horizon: int
    image_height: int
    image_width: int
    hidden: int = 256
    depth: int = 3
    time_embed_dim: int = 64
    heads: tuple[str, ...] = ("v", "s")
    activation: str = "mish"
    channels: tuple[int, ...] = (16, 32, 64)   # a training step of 64 windows at 48 x 48 on one core here:
    #                                            92 ms; (32, 64, 128) about twice that (README, "Policies that see")
    embed_dim: int = 64
    crop: int = 4          # pixels off each axis: 44 x 44 crops of 48 x 48 (Diffusion Policy: 76 of 84)
    groups: int = 8

    def __post_init__(self):
        self.heads = as_heads(self.heads)
        self.channels = tuple(int(c) for c in self.channels)
        for name in ("obs_horizon", "image_height", "image_width", "embed_dim", "groups"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if self.state_dim < 0:
            raise ValueError(f"state_dim: expected >= 0, got {self.state_dim}")
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"channels: expected a non-empty tuple of positive ints, got {self.channels}")
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"groups: expected a divisor of every channel count {self.channels}, got {self.groups}")
        if self.cond_dim != self.obs_horizon * self.obs_dim:
            raise ValueError(
                f"cond_dim: expected obs_horizon · (state_dim + 3·image_height·image_width) = "
                f"{self.obs_horizon} · ({self.state_dim} + 3·{self.image_height}·{self.image_width}) = "
                f"{self.obs_horizon * self.obs_dim}, got {self.cond_dim}")
        side = min(self.image_height, self.image_width) - self.crop
        if self.crop < 0 or conv_out(side, len(self.channels)) < 2:
            raise ValueError(
                f"crop: expected 0 <= crop and a crop of at least 2 × 2 positions after the "
                f"{len(self.channels)} stride-2 stages, got crop={self.crop} on "
                f"{self.image_height}×{self.image_width} ({side} px -> {conv_out(max(side, 0), len(self.channels))})")
        self.mlp_config()  # validates the MLP's fields (activation included)

    @property
    def obs_dim(self) -> int:
        """O, one packed step: the state then the CHW frame."""
        return self.state_dim + 3 * self.image_height * self.image_width

    @property
    def feature_dim(self) -> int:
        return self.obs_horizon * (self.embed_dim + self.state_dim)

    def mlp_config(self) -> MLPConfig:
        return MLPConfig(action_dim=self.action_dim, horizon=self.horizon, cond_dim=self.feature_dim,
                         hidden=self.hidden, depth=self.depth, time_embed_dim=self.time_embed_dim,
                         heads=self.heads, activation=self.activation)


class ImageMLPNet(nn.Module):
    """x (B, H, A), t, cond (B, To·O) -> {head: (B, H, A)}: CNN encoding of each frame,
    with the states -> residual MLP."""

    kind = "image"

    def __init__(self, cfg: ImageMLPConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ImageEncoder(cfg.channels, cfg.embed_dim, cfg.activation, cfg.groups)
        self.mlp = MLPNet(cfg.mlp_config())

    def features(self, cond: Tensor) -> Tensor:
        """(B, To·O) -> (B, To·(embed_dim + S)), always computed (no cache)."""
        cfg = self.cfg
        B = cond.shape[0]
        state, images = unpack_image_obs(cond.reshape(B, cfg.obs_horizon, cfg.obs_dim), cfg.state_dim,
                                         cfg.image_height, cfg.image_width)  # (B, To, S), (B, To, 3, h, w)
        images = images.reshape(B * cfg.obs_horizon, 3, cfg.image_height, cfg.image_width)
        images = crop_frames(images, cfg.crop, random=self.training and torch.is_grad_enabled())
        emb = self.encoder(images).reshape(B, cfg.obs_horizon, cfg.embed_dim)
        return torch.cat([emb, state], dim=-1).reshape(B, cfg.feature_dim)

    def encode(self, cond: Tensor) -> Tensor:
        """(B, To·O), or (To·O,) for a batch of one -> (B, To·(embed_dim + S)).

        Sampling (eval mode, no grad) calls the net K times with the same cond: there the
        feature of each distinct observation window is computed once (a cond whose rows are
        all equal is encoded from its first row) and kept while the same cond tensor comes
        back unmodified (same version) and the encoder's weights are unchanged."""
        cfg = self.cfg
        if cond is None or cond.shape[-1] != cfg.cond_dim or cond.dim() not in (1, 2):
            raise ValueError(f"cond: expected (B, {cfg.cond_dim}) packed observations, got "
                             f"{None if cond is None else tuple(cond.shape)}")
        rows = cond[None] if cond.dim() == 1 else cond
        if torch.is_grad_enabled() or self.training:
            return self.features(rows)
        cache = self.__dict__.setdefault("_feature_cache", FeatureCache())
        weights = FeatureCache.weights_key(self.encoder)
        out = cache.get(cond, weights)
        if out is not None:
            return out
        if rows.shape[0] > 1 and bool((rows == rows[:1]).all()):
            out = self.features(rows[:1]).expand(rows.shape[0], -1)
        else:
            out = self.features(rows)
        cache.put(cond, weights, out)
        return out

    def forward(self, x: Tensor, t: Tensor | float, cond: Tensor | None = None) -> dict[str, Tensor]:
        return self.mlp(x, t, self.encode(cond))
