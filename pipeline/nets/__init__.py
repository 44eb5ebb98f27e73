"""Networks for every policy in the pipeline, all with one interface:

    net(x: (B, H, A), t: (B,) | 0-dim tensor | float, cond: (B, C) | None) -> {head: (B, H, A)}

t is the interpolant time in [0, 1] (BRIDGeR) or a DDPM timestep as a float (DDIM);
cond is None when the net was built with cond_dim=0. The heads, named in the config
(("v", "s"), ("b", "s"), ("eps",), ("residual",)), share the whole trunk, so one
forward gives every field a sampler needs.

    net = build_net("unet", action_dim=28, horizon=64, cond_dim=39, heads=("v", "s"))
    build_net(net.kind, **dataclasses.asdict(net.cfg))  # rebuilds it, e.g. from config.json
"""
from __future__ import annotations

import torch.nn as nn

from .ema import EMA, ema_decay
from .image import ImageEncoder, ImageMLPConfig, ImageMLPNet, pack_image_obs, unpack_image_obs
from .mlp import MLPConfig, MLPNet
from .pointnet import PointNetEncoder, PointNetMLPConfig, PointNetMLPNet
from .unet import TemporalUnet, UnetConfig

NETS = {"mlp": (MLPConfig, MLPNet), "unet": (UnetConfig, TemporalUnet),
        "pointnet": (PointNetMLPConfig, PointNetMLPNet),  # point-cloud cond (pointnet.py)
        "image": (ImageMLPConfig, ImageMLPNet)}  # packed image observations (image.py)


def build_net(kind: str, **kwargs) -> nn.Module:
    """"mlp" | "unet" | "pointnet" | "image" and the fields of its config (MLPConfig, UnetConfig, …)."""
    if kind not in NETS:
        raise ValueError(f"kind: expected one of {sorted(NETS)}, got {kind!r}")
    config_cls, net_cls = NETS[kind]
    try:
        cfg = config_cls(**kwargs)
    except TypeError as err:  # an unknown or missing field
        raise TypeError(f"build_net({kind!r}): {err} (fields of {config_cls.__name__})") from None
    return net_cls(cfg)


def count_params(net: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in net.parameters() if p.requires_grad or not trainable_only)


__all__ = ["EMA", "ema_decay", "ImageEncoder", "ImageMLPConfig", "ImageMLPNet", "pack_image_obs", "unpack_image_obs", "MLPConfig", "MLPNet", "PointNetEncoder", "PointNetMLPConfig", "PointNetMLPNet", "UnetConfig", "TemporalUnet", "build_net", "count_params"]
