"""Grasp generation cost: time to generate 100 grasps for one point cloud at K = 5, by method.

Nets at the grasp study's default size (PointNet widths 32/64/128 -> 128 features, residual
MLP width 256 × 3 blocks; the CVAE at width 128 with a 32/64/128 -> 64 PointNet), untrained
and randomly initialised: the cost does not depend on the weights. The cloud is 256 points.
BRIDGeR and the residual policy include drawing their source's 100 samples (heuristic for
BRIDGeR and residual: the cheapest informative source; BRIDGeR from the CVAE also timed);
DDIM starts from N(0, I). Times are medians over repeated calls, one torch thread on CPU.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from bench.common import machine, median_time
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.data.normalize import MinMax, Normalizer
from pipeline.nets import build_net, count_params
from pipeline.sources.base import SourceContext
from pipeline.sources.cvae import Cvae, CvaeConfig
from pipeline.sources.grasp import GraspHeuristicSource

POINTS, N, K = 256, 100, 5


class _CvaeSource:
    def __init__(self, model):
        self.model = model

    def sample(self, obs, generator=None):
        return self.model.sample(obs, generator)


@torch.no_grad()
def run(out: Path, reps: int = 5) -> dict:
    torch.manual_seed(0)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    norm = Normalizer(MinMax(-0.1 * np.ones(3 * POINTS), 0.1 * np.ones(3 * POINTS)),
                      MinMax(np.r_[-0.2, -0.2, -0.2, -np.pi, -np.pi, -np.pi], np.r_[0.2, 0.2, 0.2, np.pi, np.pi, np.pi]))
    ctx = SourceContext("grasp", 3 * POINTS, 6, 1, 1, norm)
    heuristic = GraspHeuristicSource(ctx)
    cvae = Cvae(CvaeConfig(obs_dim=3 * POINTS, action_dim=6, obs_horizon=1, pred_horizon=1, latent_dim=8,
                           hidden=128, depth=2, points=POINTS)).to(device).eval()
    cloud = np.random.default_rng(0).normal(0, 0.03, (POINTS, 3))
    obs = torch.from_numpy(norm.obs.normalize(cloud.reshape(1, -1)).astype(np.float32)).repeat(N, 1)[:, None].to(device)
    cond = obs.reshape(N, -1)
    kw = dict(action_dim=6, horizon=1, cond_dim=3 * POINTS, hidden=256, depth=3)
    policies = {m: Policy(PolicyConfig(method=m, sampler="ode"),
                          build_net("pointnet", heads=PolicyConfig(method=m).heads, **kw).to(device).eval())
                for m in ("bridger", "ddim", "residual")}
    gen = torch.Generator(device=device).manual_seed(0)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize()

    def timed(fn):
        def call():
            fn()
            sync()
        return 1e3 * median_time(call, reps)

    cases = {
        "bridger_heuristic": lambda: policies["bridger"].sample(cond, heuristic.sample(obs, gen), K, gen),
        "bridger_cvae": lambda: policies["bridger"].sample(cond, cvae.sample(obs, gen), K, gen),
        "ddim": lambda: policies["ddim"].sample(cond, torch.randn(N, 1, 6, device=device, generator=gen), K),
        "residual_heuristic": lambda: policies["residual"].sample(cond, heuristic.sample(obs, gen), K),
        "cvae": lambda: cvae.sample(obs, gen),
        "heuristic": lambda: heuristic.sample(obs, gen),
    }
    ms = {name: timed(fn) for name, fn in cases.items()}
    return {"machine": machine(), "device": str(device), "points": POINTS, "grasps": N, "K": K,
            "params": {m: count_params(p.net) for m, p in policies.items()} | {"cvae": count_params(cvae)},
            "ms_per_100_grasps": ms,
            "note": "untrained nets; bridger/residual include their source's samples; one batch of 100"}
