"""A DAPG expert policy as a source: "dapg:PATH" (hand_dapg `dapg/policies/*.pickle`).

The paper's future-work idea of starting from a policy made for something else: the
policy maps one raw observation to one action, so the chunk is that action held for the
whole prediction horizon.

    o   = unnormalize(obs[:, -1])                        (B, O) raw, the newest observation
    a   = mean(o) [+ sigma * exp(log_std) * xi]          (B, A) raw, noise off by default
    out = normalize(clip(a, low, high)) repeated          (B, H, A) normalised

low/high is the task's action range ([-1, 1] for every Adroit task) when the context names
a registered task, else no clipping. "dapg:PATH?noise=1" scales the policy's own std by 1.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipeline.sources.base import SourceContext
from pipeline.sources.dapg import DapgPolicy

ADROIT_ACTION_RANGE = (-1.0, 1.0)


def _action_range(ctx: SourceContext) -> tuple[float, float] | None:
    """The env's action bounds: every Adroit and Kitchen action space is the box [-1, 1]."""
    from pipeline.envs.registry import TASKS  # noqa: PLC0415

    return ADROIT_ACTION_RANGE if ctx.task in TASKS else None


class DapgSource:
    def __init__(self, policy: DapgPolicy, ctx: SourceContext, ref: str = "dapg",
                 noise: float = 0.0, action_range: tuple[float, float] | None = None):
        if (policy.obs_dim, policy.action_dim) != (ctx.obs_dim, ctx.action_dim):
            raise ValueError(f"{policy.path}: the DAPG policy maps {policy.obs_dim} -> "
                             f"{policy.action_dim} dims; the source context (task {ctx.task}) "
                             f"needs {ctx.obs_dim} -> {ctx.action_dim}")
        self.ref, self.policy, self.noise = ref, policy, float(noise)
        self.normalizer, self.pred_horizon = ctx.normalizer, ctx.pred_horizon
        self.action_range = action_range

    def sample(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """obs (B, To, O) normalised -> (B, H, A) normalised constant chunks."""
        last = self.normalizer.obs.unnormalize(obs[:, -1].detach().double().cpu()).numpy()  # (B, O)
        action = torch.from_numpy(self.policy.mean(last))                                   # (B, A)
        if self.noise > 0:
            xi = torch.randn(action.shape, device=obs.device, dtype=torch.float64, generator=generator).cpu()
            action = action + self.noise * torch.from_numpy(np.exp(self.policy.log_std)) * xi
        if self.action_range is not None:
            action = action.clamp(*self.action_range)
        out = self.normalizer.action.normalize(action).to(obs.device, obs.dtype)
        return out[:, None].expand(-1, self.pred_horizon, -1).contiguous()


def parse_arg(arg: str) -> tuple[str, dict[str, float]]:
    """"PATH" or "PATH?noise=S" -> (PATH, {"noise": S})."""
    path, _, query = arg.partition("?")
    opts = {}
    for part in filter(None, query.split("&")):
        key, eq, value = part.partition("=")
        if key != "noise" or not eq:
            raise ValueError(f"dapg:{arg}: unknown option {part!r}; accepted: noise=S (times the policy's std)")
        try:
            opts[key] = float(value)
        except ValueError:
            raise ValueError(f"dapg:{arg}: noise={value!r} is not a number") from None
    return path, opts


def make_dapg_source(arg: str, ctx: SourceContext) -> DapgSource:
    """SOURCE_KINDS["dapg"]: "dapg:PATH[?noise=S]"."""
    path, opts = parse_arg(arg)
    if not path:
        raise ValueError("source 'dapg' needs a policy file: dapg:PATH")
    if not Path(path).is_file():
        raise FileNotFoundError(f"dapg:{path}: no such policy file")
    source = DapgSource(DapgPolicy.from_pickle(path), ctx, ref=f"dapg:{arg}", action_range=_action_range(ctx),
                        **opts)
    source.inputs = {"policy": Path(path)}                               # what its samples depend on
    return source
