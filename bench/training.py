"""Training throughput: samples per second of one optimiser step for each variant at the
sampling benchmark's network size (~33M-parameter U-Net per field, chunk 64 × 28), ours and
the published algorithm's layout (three U-Nets, three losses, EMA update; bench/published.py)
measured side by side in one run."""
from __future__ import annotations

from pathlib import Path

import torch

from bench.common import machine, median_time
from bench.published import PublishedLayout
from bench.sampling import DOOR
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.bridge.schedules import Interpolant
from pipeline.nets import build_net
from pipeline.nets.ema import EMA


def _batch(batch: int):
    a1 = torch.randn(batch, DOOR["horizon"], DOOR["action_dim"])
    return a1, torch.randn_like(a1), torch.randn(batch, DOOR["cond_dim"])


def _step_fn(policy: Policy, batch: int):
    opt = torch.optim.AdamW(policy.net.parameters(), lr=1e-4)
    ema = EMA(policy.net)
    gen = torch.Generator().manual_seed(0)
    a1, a0, cond = _batch(batch)

    def step():
        loss, _ = policy.loss(a1, cond, None if policy.cfg.method == "ddim" else a0, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(policy.net)
    return step


def _published_step_fn(model: PublishedLayout, batch: int):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    a1, a0, cond = _batch(batch)
    interp = Interpolant()

    def step():
        loss = model.loss(a1, cond, a0, interp, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        model.update_ema()
    return step


def run(out: Path, batch: int = 32, reps: int = 3) -> dict:
    torch.manual_seed(0)
    two = PolicyConfig(method="bridger", velocity="decomposed", score=True)   # heads v, ŝ
    one = PolicyConfig(method="bridger")                                     # the default: one head, â1
    variants = {
        "bridger_two_head": Policy(two, build_net("unet", heads=two.heads, **DOOR)),
        "bridger_one_head": Policy(one, build_net("unet", heads=one.heads, **DOOR)),
        "ddim": Policy(PolicyConfig(method="ddim"), build_net("unet", heads=("x0",), **DOOR)),
        "residual": Policy(PolicyConfig(method="residual"), build_net("unet", heads=("residual",), **DOOR)),
    }
    figures: dict = {"machine": machine(), "batch": batch, "samples_per_s": {}}
    for name, policy in variants.items():
        policy.net.train()
        figures["samples_per_s"][name] = batch / median_time(_step_fn(policy, batch), reps)
    published = PublishedLayout(**DOOR).train()
    figures["samples_per_s"]["published_three_nets"] = batch / median_time(_published_step_fn(published, batch), reps)
    pub = figures["samples_per_s"]["published_three_nets"]
    figures["speedup_vs_published"] = {k: v / pub for k, v in figures["samples_per_s"].items()
                                       if k != "published_three_nets"}
    return figures
