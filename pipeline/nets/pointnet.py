"""A PointNet-style point-cloud encoder (Qi et al. 2017) and a net that conditions on it.

    enc = PointNetEncoder(widths=(32, 64, 128), out_dim=128, global_concat=False)
    enc(points (B, P, 3)) -> (B, out_dim)

A shared per-point MLP (the same Linear layers applied to every point) lifts each point to
widths[-1] features; a max pool over the points gives the global feature g. With
`global_concat` a second shared MLP sees every point's features concatenated with g (the
segmentation network's trick: each point's feature knows the shape around it) and is max
pooled again. A linear layer maps to out_dim. The defaults (32/64/128 -> 128, no second
stage) are sized for CPU training: with 64/128/256 and the second stage a training step of
128 clouds × 256 points took 1.04 s on one core here, against 0.04–0.07 s. Max pooling makes the encoding invariant to
the order of the points (tests/test_grasp_model.py checks it).

`PointNetMLPNet` (kind "pointnet") is the common net interface for point-cloud observations:

    net(x (B, H, A), t, cond (B, P·3)) -> {head: (B, H, A)}

cond is the flattened point cloud (the grasp dataset's observation, normalised); it is
reshaped to (B, P, 3), encoded, and the encoding conditions a residual MLP (pipeline/nets/
mlp.py). So every policy (BRIDGeR, DDIM, residual) uses it unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
from torch import Tensor

from .common import ACTIVATIONS, FeatureCache, as_heads
from .mlp import MLPConfig, MLPNet


def _shared_mlp(n_in: int, widths: tuple[int, ...], activation: str) -> nn.Sequential:
    """Linear + LayerNorm + activation per width, applied to the last axis (every point alike)."""
    layers, width = [], n_in
    for w in widths:
        layers += [nn.Linear(width, w), nn.LayerNorm(w), ACTIVATIONS[activation]()]
        width = w
    return nn.Sequential(*layers)


class PointNetEncoder(nn.Module):
    """points (B, P, 3) -> (B, out_dim), invariant to the order of the P points."""

    def __init__(self, widths: tuple[int, ...] = (32, 64, 128), out_dim: int = 128,
                 global_concat: bool = False, activation: str = "mish", point_dim: int = 3):
        super().__init__()
        widths = tuple(int(w) for w in widths)
        if not widths or min(widths) < 1 or out_dim < 1:
            raise ValueError(f"point_widths and embed_dim: expected positive sizes, got {widths}, {out_dim}")
        self.point_dim = point_dim
        self.local = _shared_mlp(point_dim, widths, activation)
        self.global_concat = global_concat
        if global_concat:
            self.second = _shared_mlp(2 * widths[-1], (widths[-1],), activation)
        self.head = nn.Linear(widths[-1], out_dim)

    def forward(self, points: Tensor) -> Tensor:
        if points.dim() != 3 or points.shape[-1] != self.point_dim:
            raise ValueError(f"points: expected (B, P, {self.point_dim}), got {tuple(points.shape)}")
        h = self.local(points)                              # (B, P, W)
        g = h.max(dim=1).values                             # (B, W)
        if self.global_concat:
            h = self.second(torch.cat([h, g[:, None].expand_as(h)], dim=-1))  # (B, P, W)
            g = h.max(dim=1).values
        return self.head(g)                                 # (B, out_dim)


def encode_distinct(encoder: PointNetEncoder, flat: Tensor) -> Tensor:
    """encoder over (B, P·3) clouds, computed once when every row is the same cloud."""
    if flat.shape[0] > 1 and bool((flat == flat[:1]).all()):
        return encoder(flat[:1].reshape(1, -1, 3)).expand(flat.shape[0], -1)
    return encoder(flat.reshape(flat.shape[0], -1, 3))


@dataclass
class PointNetMLPConfig:
    """The residual MLP's fields (MLPConfig) plus the encoder's. cond_dim = num_points · 3,
    the flattened cloud the net is given; the MLP itself is conditioned on embed_dim."""

    action_dim: int
    horizon: int
    cond_dim: int
    hidden: int = 256
    depth: int = 3
    time_embed_dim: int = 64
    heads: tuple[str, ...] = ("v", "s")
    activation: str = "mish"
    point_widths: tuple[int, ...] = (32, 64, 128)
    embed_dim: int = 128
    global_concat: bool = False

    def __post_init__(self):
        self.heads = as_heads(self.heads)
        self.point_widths = tuple(int(w) for w in self.point_widths)
        if self.cond_dim < 3 or self.cond_dim % 3:
            raise ValueError(f"cond_dim: expected a flattened point cloud (num_points · 3), got {self.cond_dim}")
        if self.embed_dim < 1 or not self.point_widths or min(self.point_widths) < 1:
            raise ValueError(f"embed_dim and point_widths must be positive, got {self.embed_dim}, {self.point_widths}")
        self.mlp_config()  # validates the MLP's fields

    @property
    def num_points(self) -> int:
        return self.cond_dim // 3

    def mlp_config(self) -> MLPConfig:
        return MLPConfig(action_dim=self.action_dim, horizon=self.horizon, cond_dim=self.embed_dim,
                         hidden=self.hidden, depth=self.depth, time_embed_dim=self.time_embed_dim,
                         heads=self.heads, activation=self.activation)


class PointNetMLPNet(nn.Module):
    """x (B, H, A), t, cond (B, P·3) -> {head: (B, H, A)}: PointNet encoding -> residual MLP."""

    kind = "pointnet"

    def __init__(self, cfg: PointNetMLPConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = PointNetEncoder(cfg.point_widths, cfg.embed_dim, cfg.global_concat, cfg.activation)
        self.mlp = MLPNet(cfg.mlp_config())

    def encode(self, cond: Tensor) -> Tensor:
        """(B, P·3) (or (B, P, 3)) -> (B, embed_dim).

        Sampling (no grad) calls the net K times with the same cond, usually one cloud
        repeated for N grasps: there the encoding of each distinct cloud is computed once
        and kept while the same cond tensor comes back unmodified and the encoder's weights are
        unchanged (nets.common.FeatureCache; inference tensors too)."""
        if cond is None or cond.shape[-1] not in (3, self.cfg.cond_dim):
            raise ValueError(f"cond: expected (B, {self.cfg.cond_dim}) points, got "
                             f"{None if cond is None else tuple(cond.shape)}")
        if torch.is_grad_enabled() or self.training:
            return self.encoder(cond.reshape(cond.shape[0], -1, 3))
        cache = self.__dict__.setdefault("_feature_cache", FeatureCache())
        weights = FeatureCache.weights_key(self.encoder)
        out = cache.get(cond, weights)
        if out is None:
            out = cache.put(cond, weights, encode_distinct(self.encoder, cond.reshape(cond.shape[0], -1)))
        return out

    def forward(self, x: Tensor, t: Tensor | float, cond: Tensor | None = None) -> dict[str, Tensor]:
        return self.mlp(x, t, self.encode(cond))
