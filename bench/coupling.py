"""Couplings and why K = 1 cannot profit from a source under independent coupling.

1. `published_fraction`: exact fields of a Gaussian bridge (tests/gaussian_bridge.py; Power3,
   d = 0.03, a0 ~ N(−1, 0.5²), a1 ~ N(2, 0.8²), independent coupling): the fraction of the way
   from μ0 to μ1 the samples' mean covers after K steps, for the published code's sampler
   (fields at the end of each step: it returns the source unchanged at K = 1) and for ours
   (jump: E[a1 | a_t] at the start of each step, exact at every K).
2. `ring`: the 2D ring (pipeline/toy.py), linear and power interpolants, d = 0.03, the jump
   sampler and the target head (the defaults), from the blurred source and the Gaussian,
   trained with the independent and the minibatch-OT coupling (same seed, same batches):
   EMD to the ring at K = 1, 2, 5, 20, 80 (floor: two fresh draws of the ring), the source's
   own EMD, and the gain at t = 0, mean over samples of ||∂â1/∂a0||_F / sqrt(2): 1 when the
   output moves one-for-one with the source sample, 0 when it ignores it (independent
   coupling's optimum E[a1 | a0] = E[a1]).

3. `ideal_one_step`: what the coupling alone allows at K = 1, without a network. The jump
   sampler's one step returns the network's â1 at t = 0, whose optimum is E[a1 | a0] under
   the training pairs. Estimated by the mean a1 of the k nearest a0 among `pairs` pairs
   drawn as training draws them (independent, or exact OT within each batch of `batch`),
   its EMD to the ring is the K = 1 figure a perfect regression would reach. Independent
   pairs collapse it onto E[a1] (the ring's centre: EMD ≈ the radius, 0.75).

`python -m bench --only coupling`; `run(out, train_steps=..., n=...)` takes a smaller size
(tests/test_couplings.py runs it tiny).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import torch

from bench.common import machine
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.bridge.samplers import jump_sample, published_sde
from pipeline.bridge.schedules import Interpolant
from pipeline.metrics import emd
from pipeline.nets import build_net
from pipeline.store import threads
from pipeline.toy import as_actions, as_points, sample_source, sample_target
from pipeline.training import TrainConfig, train

_REPO = Path(__file__).resolve().parent.parent
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))
from tests.gaussian_bridge import GaussianBridge  # noqa: E402

KS = (1, 2, 5, 20, 80)


def published_fraction(ks=(1, 2, 5, 10, 20, 80), n: int = 20_000) -> dict:
    g = GaussianBridge(Interpolant("power", power=3, gamma_scale=0.03), mu0=-1.0, sd0=0.5, mu1=2.0, sd1=0.8)

    def raw(a, t):          # what our network predicts for the exact fields: v, ŝ = γ·s
        return {"v": g.v(t, a), "s": g.interp.gamma(t) * g.s(t, a)}

    def target(a, t):       # E[a1 | a_t] = μ1 + β σ1² / S_t (a − m_t), and ŝ
        m, S = g.moments(t)
        return {"a1": g.mu1 + g.interp.beta(t) * g.sd1 ** 2 / S * (a - m), "s": g.interp.gamma(t) * g.s(t, a)}

    out = {}
    for k in ks:
        gen = torch.Generator().manual_seed(k)
        a0 = (g.mu0 + g.sd0 * torch.randn(n, 1, 1, generator=gen)).double()
        start = a0.mean().item()        # the draw's own mean: the fraction is free of its sampling noise
        pub = published_sde(raw, a0, g.interp, k, gen).mean().item()
        jump = jump_sample(target, a0, g.interp, k).mean().item()
        out[f"K{k}"] = {"published": (pub - start) / (g.mu1 - start), "jump": (jump - start) / (g.mu1 - start)}
    return out


def _gain(net, a0: torch.Tensor) -> float:
    """Mean over rows of ||∂â1/∂a0||_F / sqrt(2) at t = 0 (2D actions, horizon 1)."""
    x = a0.detach().clone().requires_grad_(True)
    t = torch.zeros(x.shape[0])
    y = net(x, t, None)["a1"]
    rows = []
    for j in range(2):               # the Jacobian's rows, one backward each: outputs are per-sample
        (grad,) = torch.autograd.grad(y[:, 0, j].sum(), x, retain_graph=True)
        rows.append(grad[:, 0, :])
    jac = torch.stack(rows, 1)                                       # (N, 2, 2)
    return float(jac.pow(2).sum((1, 2)).sqrt().mean() / 2 ** 0.5)


def ring(train_steps: int = 1500, n: int = 1000, sources=("blurred", "gaussian"),
         interpolants=("linear", "power"), seeds=(0, 1)) -> dict:
    gen = torch.Generator().manual_seed(12345)
    reference = sample_target("ring", n, gen)
    floor = emd(sample_target("ring", n, gen), reference)
    out = {"floor": floor, "train_steps": train_steps, "n": n, "seeds": list(seeds), "cells": []}
    for source in sources:
        for kind in interpolants:
            interp = Interpolant(kind, power=3, gamma_scale=0.03)
            for coupling in ("independent", "ot"):
                for seed in seeds:
                    out["cells"].append(_ring_cell(source, interp, coupling, seed, train_steps, n, reference))
    return out


def _ring_cell(source, interp, coupling, seed, train_steps, n, reference) -> dict:
    from pipeline.bridge.couplings import ot_pair  # noqa: PLC0415

    cfg = PolicyConfig(method="bridger", interpolant=interp)
    torch.manual_seed(1000 + seed)
    net = build_net("mlp", action_dim=2, horizon=1, cond_dim=0, hidden=128, depth=3, heads=cfg.heads)
    policy = Policy(cfg, net)

    def batch_fn(batch_size, generator):
        a1 = as_actions(sample_target("ring", batch_size, generator))
        a0 = as_actions(sample_source(source, "ring", batch_size, generator))
        return a1, None, (ot_pair(a1, a0) if coupling == "ot" else a0)

    t0 = time.perf_counter()
    result = train(policy, batch_fn, TrainConfig(steps=train_steps, batch_size=256, lr=1e-3,
                                                 warmup_steps=min(100, max(1, train_steps // 10)), ema=True,
                                                 seed=1000 + seed))
    train_s = time.perf_counter() - t0
    a0 = as_actions(sample_source(source, "ring", n, torch.Generator().manual_seed(777 + seed)))
    cell = {"source": source, "interpolant": interp.kind, "coupling": coupling, "seed": seed,
            "emd_source": emd(as_points(a0), reference), "train_s": train_s}
    ema = result.ema_net.eval()
    for k in KS:
        a1 = policy.sample(None, a0.clone(), k, net=ema)
        cell[f"emd_K{k}"] = emd(as_points(a1), reference)
    cell["gain_t0"] = _gain(ema, a0[:256])
    return cell


def ideal_one_step(source: str = "blurred", coupling: str = "ot", batch: int = 256, pairs: int = 131_072,
                   k: int = 32, n: int = 1000, seed: int = 0) -> dict:
    """EMD to a ring draw of the k-nearest-neighbour estimate of E[a1 | a0] at n fresh source
    draws, from `pairs` training pairs of the given coupling (see the module docstring)."""
    from scipy.spatial import cKDTree  # noqa: PLC0415

    from pipeline.bridge.couplings import ot_pair  # noqa: PLC0415
    from pipeline.toy import outside_modes  # noqa: PLC0415

    if coupling not in ("independent", "ot"):
        raise ValueError(f"coupling: {coupling!r}; the ring's ideal one step takes independent or ot")
    gen = torch.Generator().manual_seed(seed)
    a0s, a1s = [], []
    t0 = time.perf_counter()
    for _ in range(max(1, pairs // batch)):
        a1 = sample_target("ring", batch, gen)
        a0 = sample_source(source, "ring", batch, gen)
        a0s.append(ot_pair(a1, a0) if coupling == "ot" else a0)
        a1s.append(a1)
    pair_s = time.perf_counter() - t0
    a0_all, a1_all = torch.cat(a0s).numpy(), torch.cat(a1s).numpy()
    query = sample_source(source, "ring", n, torch.Generator().manual_seed(seed + 1)).numpy()
    reference = sample_target("ring", n, torch.Generator().manual_seed(seed + 2))
    _, idx = cKDTree(a0_all).query(query, k=min(k, len(a0_all)))
    pred = torch.from_numpy(a1_all[idx.reshape(n, -1)].mean(axis=1))
    return {"source": source, "coupling": coupling, "batch": batch, "pairs": len(a0_all), "k": k, "n": n,
            "seed": seed, "emd_K1_ideal": emd(pred, reference),
            "floor": emd(sample_target("ring", n, torch.Generator().manual_seed(seed + 3)), reference),
            "outside": outside_modes(pred, "ring"), "pair_s": pair_s}


def run(out: Path, train_steps: int = 1500, n: int = 1000, seeds=(0, 1)) -> dict:
    with threads(1):
        return {"machine": machine(), "published_fraction": published_fraction(),
                "ring": ring(train_steps=train_steps, n=n, seeds=seeds),
                "ideal_one_step": [ideal_one_step("blurred", c, b, n=n) for c, b in
                                   (("independent", 256), ("ot", 256), ("ot", 1024))]}

