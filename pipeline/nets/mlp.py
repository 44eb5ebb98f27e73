"""A residual MLP over the flattened action chunk, for low-dimensional problems such as
the 2D toy study (H=1, A=2, no conditioning), where it has to be fast.

Optionally the chunk also enters through random Fourier features (Tancik et al., "Fourier
features let networks learn high frequency functions in low dimensional domains", NeurIPS
2020): [x, sin 2πxB, cos 2πxB] with B ~ N(0, σ²) drawn once at construction and kept as a
buffer (saved with the weights). An MLP on raw coordinates fits smooth functions first, and
an OT-coupled bridge's map jumps between modes at the plan's boundaries. On the 2D ring the
features lowered the EMD from K = 2 on and did not change K = 1 (README, the 2D study)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
from torch import Tensor

from .common import ACTIVATIONS, TimeEmbedding, as_heads, batch_time, check_inputs


@dataclass
class MLPConfig:
    action_dim: int
    horizon: int
    cond_dim: int = 0
    hidden: int = 256
    depth: int = 3  # residual blocks
    time_embed_dim: int = 64
    heads: tuple[str, ...] = ("v", "s")
    activation: str = "mish"  # "mish" | "silu"
    fourier_features: int = 0  # random Fourier features of the flattened chunk (0: the chunk alone)
    fourier_scale: float = 1.0  # σ of their frequencies, in cycles per unit of the (normalised) action

    def __post_init__(self):
        self.heads = as_heads(self.heads)
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {self.activation!r}")
        for name in ("action_dim", "horizon", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected a positive integer, got {getattr(self, name)}")
        if self.fourier_features < 0 or not (math.isfinite(self.fourier_scale) and self.fourier_scale > 0):
            raise ValueError(f"fourier_features >= 0 and fourier_scale > 0 expected, got "
                             f"{self.fourier_features} and {self.fourier_scale}")
        if self.cond_dim < 0 or self.depth < 0:
            raise ValueError(f"cond_dim and depth: expected >= 0, got {self.cond_dim} and {self.depth}")


class ResidualBlock(nn.Module):
    """h + W2·act(W1·LayerNorm(h)): pre-norm, so the residual stream stays an identity path."""

    def __init__(self, width: int, activation: str):
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(width), nn.Linear(width, width), ACTIVATIONS[activation](), nn.Linear(width, width)
        )

    def forward(self, h: Tensor) -> Tensor:
        return h + self.net(h)


class MLPNet(nn.Module):
    """x (B, H, A), t, cond (B, C) | None -> {head: (B, H, A)}; all heads share the trunk
    and come out of one fused linear layer."""

    kind = "mlp"

    def __init__(self, cfg: MLPConfig):
        super().__init__()
        self.cfg = cfg
        flat = cfg.horizon * cfg.action_dim
        self.time_embed = TimeEmbedding(cfg.time_embed_dim)
        if cfg.fourier_features:
            self.register_buffer("frequencies", cfg.fourier_scale * torch.randn(flat, cfg.fourier_features))
        self.input = nn.Linear(flat + 2 * cfg.fourier_features + cfg.time_embed_dim + cfg.cond_dim, cfg.hidden)
        self.blocks = nn.Sequential(*[ResidualBlock(cfg.hidden, cfg.activation) for _ in range(cfg.depth)])
        self.output = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, len(cfg.heads) * flat))

    def forward(self, x: Tensor, t: Tensor | float, cond: Tensor | None = None) -> dict[str, Tensor]:
        cfg = self.cfg
        check_inputs(x, cond, cfg.horizon, cfg.action_dim, cfg.cond_dim)
        B = x.shape[0]
        temb = self.time_embed(batch_time(t, B, x.device)).to(x.dtype)  # (B, E)
        parts = [self.features(x.reshape(B, -1)), temb] + ([cond] if cfg.cond_dim else [])
        h = self.blocks(self.input(torch.cat(parts, dim=-1)))  # (B, hidden)
        out = self.output(h).view(B, len(cfg.heads), cfg.horizon, cfg.action_dim)  # (B, n_heads, H, A)
        return {name: out[:, i] for i, name in enumerate(cfg.heads)}

    def features(self, flat: Tensor) -> Tensor:
        """(B, H·A) -> the input's action part: the chunk, then sin and cos of 2π·chunk·B."""
        if not self.cfg.fourier_features:
            return flat
        phase = 2 * torch.pi * flat @ self.frequencies.to(flat.dtype)
        return torch.cat([flat, phase.sin(), phase.cos()], dim=-1)
