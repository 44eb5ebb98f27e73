"""Sampling cost: time per action chunk, ours against the published algorithm's layout at
equal width, measured side by side in one run.

At Adroit door size (chunk 64 × 28, observation 2 × 39) with a temporal U-Net of about the
published BRIDGeR code's size per field (~33M parameters), at batch 1 and 16 and K = 1, 5, 20:
- ours: one network whose heads give every field (two heads, v and ŝ, for the ODE; or the
  default one head â1 for the jump sampler), one forward per step, from the EMA copy directly;
- the published layout (bench/published.py): three networks, two evaluated per step, the
  EMA store/copy/restore on every sample call;
- DDIM at the same width (one head);
- the sampler's overhead: time per chunk / (K × one forward), target ≤ 1.1.
"""
from __future__ import annotations

from pathlib import Path

import torch

from bench.common import machine, median_time
from bench.published import PublishedLayout
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.bridge.schedules import Interpolant
from pipeline.nets import build_net, count_params

DOOR = dict(action_dim=28, horizon=64, cond_dim=2 * 39, down_dims=(176, 352, 704), kernel_size=5)
BATCHES = (1, 16)
KS = (1, 5, 20)


@torch.no_grad()
def run(out: Path, reps: int = 3) -> dict:
    torch.manual_seed(0)
    two = PolicyConfig(method="bridger", sampler="ode", velocity="decomposed", score=True)   # heads v, ŝ
    one = PolicyConfig(method="bridger")                     # the default: one head (â1), jump sampler
    ours = {"two_head_ode": Policy(two, build_net("unet", heads=two.heads, **DOOR).eval()),
            "one_head_jump": Policy(one, build_net("unet", heads=one.heads, **DOOR).eval())}
    ddim_pol = Policy(PolicyConfig(method="ddim"), build_net("unet", heads=("x0",), **DOOR).eval())
    published = PublishedLayout(**DOOR).eval()
    interp = Interpolant()
    figures: dict = {"machine": machine(), "net": {k: list(v) if isinstance(v, tuple) else v for k, v in DOOR.items()},
                     "params": {"ours_two_head": count_params(ours["two_head_ode"].net),
                                "ours_one_head": count_params(ours["one_head_jump"].net),
                                "published_three_nets": count_params(published)},
                     "batches": {}}
    for B in BATCHES:
        x = torch.randn(B, DOOR["horizon"], DOOR["action_dim"])
        cond = torch.randn(B, DOOR["cond_dim"])
        t = torch.full((B,), 0.5)
        net = ours["two_head_ode"].net
        median_time(lambda: net(x, t, cond), 1, warmup=3)  # first calls allocate; not counted
        fwd = median_time(lambda: net(x, t, cond), 3 * reps)
        row: dict = {"forward_ms_two_head": 1e3 * fwd, "per_K": {}}
        for K in KS:
            gen = torch.Generator().manual_seed(0)
            cell = {f"ours_{name}_ms": 1e3 * median_time(lambda p=p: p.sample(cond, x, K, gen), reps)
                    for name, p in ours.items()}
            cell["ddim_ms"] = 1e3 * median_time(lambda: ddim_pol.sample(cond, x, K), reps)
            cell["published_ms"] = 1e3 * median_time(lambda: published.sample(cond, x, K, interp, gen),
                                                     max(2, reps - 1), warmup=1)
            cell["ours_overhead_vs_K_forwards"] = cell["ours_two_head_ode_ms"] / (1e3 * K * fwd)
            cell["speedup_vs_published"] = cell["published_ms"] / cell["ours_two_head_ode_ms"]
            cell["speedup_vs_published_one_head"] = cell["published_ms"] / cell["ours_one_head_jump_ms"]
            row["per_K"][K] = cell
        figures["batches"][B] = row
    return figures
