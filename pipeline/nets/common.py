"""Pieces every net shares: the time embedding, the argument checks of the common
interface, and the split of one fused output into named heads.

The interface (see ``pipeline/nets/__init__.py``):
    net(x (B, H, A), t (B,) | 0-dim | float, cond (B, C) | None) -> {head: (B, H, A)}
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
from torch import Tensor

ACTIVATIONS = {"mish": nn.Mish, "silu": nn.SiLU}


def as_heads(heads) -> tuple[str, ...]:
    """Normalise a config's heads (a JSON list arrives as a list) and check them."""
    heads = (heads,) if isinstance(heads, str) else tuple(heads)
    if not heads or len(set(heads)) != len(heads) or not all(isinstance(h, str) and h for h in heads):
        raise ValueError(f"heads: expected a non-empty tuple of distinct names, got {heads!r}")
    return heads


class SinusoidalEmbedding(nn.Module):
    """t (B,) -> [sin(t·f_k), cos(t·f_k)] (B, dim), f_k = max_period^(-k/(dim/2-1)).

    The frequencies span 1 … 1/max_period, so a DDPM timestep in [0, 1000) and an
    interpolant time in [0, 1] both embed without aliasing (the latter mostly through
    the lowest-index, fastest frequencies; the MLP that follows does the rest)."""

    def __init__(self, dim: int, max_period: float = 10_000.0):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"time_embed_dim: expected an even number >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)  # (dim/2,)

    def forward(self, t: Tensor) -> Tensor:
        arg = t.to(self.freqs.dtype)[:, None] * self.freqs[None]  # (B, dim/2)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)  # (B, dim)


class TimeEmbedding(nn.Sequential):
    """Sinusoidal embedding then a two-layer Mish MLP: t (B,) -> (B, dim)."""

    def __init__(self, dim: int):
        super().__init__(SinusoidalEmbedding(dim), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))


def batch_time(t: Tensor | float, batch: int, device: torch.device) -> Tensor:
    """A python number, a 0-dim or 1-element tensor, or a (B,) / (B, 1) tensor -> (B,)."""
    t = torch.as_tensor(t, device=device)
    if t.numel() == 1:
        return t.reshape(1).expand(batch)
    t = t.reshape(-1)
    if t.shape[0] != batch:
        raise ValueError(f"t: expected a scalar or {batch} times (one per sample), got shape {tuple(t.shape)}")
    return t


def check_inputs(x: Tensor, cond: Tensor | None, horizon: int, action_dim: int, cond_dim: int) -> None:
    """Raise a ValueError naming the argument whose shape does not fit the config."""
    if x.dim() != 3 or x.shape[1:] != (horizon, action_dim):
        raise ValueError(f"x: expected (B, horizon={horizon}, action_dim={action_dim}), got {tuple(x.shape)}")
    if cond_dim == 0:
        if cond is not None and cond.numel() != 0:
            raise ValueError(f"cond: the net was built with cond_dim=0, got a cond of shape {tuple(cond.shape)}")
        return
    if cond is None:
        raise ValueError(f"cond: the net was built with cond_dim={cond_dim}, got None")
    if cond.shape != (x.shape[0], cond_dim):
        raise ValueError(f"cond: expected (B={x.shape[0]}, cond_dim={cond_dim}), got {tuple(cond.shape)}")


def split_heads(out: Tensor, heads: tuple[str, ...]) -> dict[str, Tensor]:
    """(B, H, len(heads)·A) -> {head: (B, H, A)}, in the order the heads were given."""
    parts = out.chunk(len(heads), dim=-1)
    return {name: part.contiguous() for name, part in zip(heads, parts)}


class FeatureCache:
    """The encoding of the last observation tensor a net saw while sampling (eval mode, no
    grad), where the sampler calls the net K times with the same cond.

    An entry is found again only for the same tensor object, unmodified since (the same
    `_version`; an inference tensor has none, so its values are compared with a kept copy),
    and the same encoder weights (each parameter's storage and version: any optimiser or EMA
    step, load_state_dict or move changes them). The entry holds cond, so its storage cannot
    be reused by another tensor while it is kept."""

    def __init__(self):
        self._entry = None

    @staticmethod
    def weights_key(module: nn.Module) -> tuple:
        return tuple((p.data_ptr(), None if p.is_inference() else p._version) for p in module.parameters())

    def get(self, cond: Tensor, weights: tuple) -> Tensor | None:
        e = self._entry
        if e is None or e[0] is not cond or e[2] != weights:
            return None
        if cond.is_inference():
            return e[4] if (e[1] is None and torch.equal(e[3], cond)) else None
        return e[4] if e[1] == cond._version else None

    def put(self, cond: Tensor, weights: tuple, out: Tensor) -> Tensor:
        inference = cond.is_inference()
        self._entry = (cond, None if inference else cond._version, weights,
                       cond.clone() if inference else None, out)
        return out
