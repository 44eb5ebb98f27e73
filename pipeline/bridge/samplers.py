"""Samplers for BRIDGeR: the forward SDE and the probability-flow ODE.

Forward SDE (paper Eq. 8; Albergo et al. 2023, Thm 2.21):
    da = b_F(t, a) dt + sqrt(2ε(t)) dW,   b_F = b + ε(t)·s
solved by Euler–Maruyama on a uniform grid of K steps:
    a_{k+1} = a_k + b_F(t_k, a_k)·Δt + sqrt(2ε(t_k)Δt)·ξ_k,   ξ_k ~ N(0, I).
The last step adds no noise: its variance 2ε(t_{K−1})Δt = 2cΔt² is O(Δt²), so the scheme
keeps its weak order, and nothing is left undenoised at t = 1 (with K = 1 the single step
would otherwise add noise of variance 2c). The ODE da = b dt is the ε = 0 case (Euler),
with a second-order Heun variant.

The paper's Alg. 1 and the published code differ from this in two ways, reproduced only
when `published=True`: the noise is sqrt(2ε)·Δt·ξ (∝ Δt instead of sqrt(Δt)), and the
decomposition uses b = v − ε(t)·γγ̇·s. With exact fields, that sampler does not reach the
target distribution as K grows (see tests/test_bridge_math.py).

A field function `fields(a, t) -> {"v" or "b": (B, ...), "s": (B, ...)}` gives the
velocity (decomposed v or full b) and the score s at scalar time t. Every sampler calls
`callback(k, t_k, a_k)` for k = 0..K when a callback is given.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from torch import Tensor

from pipeline.bridge.schedules import Interpolant

FieldFn = Callable[[Tensor, Tensor], dict[str, Tensor]]
StepCallback = Callable[[int, float, Tensor], None]
METHODS = ("sde", "ode", "heun")


def drift_b(out: dict[str, Tensor], t: Tensor, interp: Interpolant, published: bool = False) -> Tensor:
    """The velocity b: given directly, or b = v − γγ̇·s (paper Eq. 11)."""
    if "b" in out:
        return out["b"]
    gg = interp.gamma_dgamma(t)
    if published:
        gg = gg * interp.eps(t)
    return out["v"] - gg * out["s"]


def time_grid(steps: int, device=None) -> Tensor:
    if steps < 1:
        raise ValueError(f"steps: K must be >= 1, got {steps}")
    return torch.linspace(0.0, 1.0, steps + 1, device=device, dtype=torch.float64)


def randn_like_rows(a: Tensor, generator) -> Tensor:
    """Standard normal noise shaped like `a`. `generator` is None, one torch.Generator for the
    whole batch, or a sequence of generators, one per row: then row i's noise comes from
    generator i alone, so a row's sample does not depend on which other rows share the batch."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(a.shape, device=a.device, dtype=a.dtype, generator=generator)
    gens = list(generator)
    if len(gens) != a.shape[0]:
        raise ValueError(f"generator: {len(gens)} per-row generators for a batch of {a.shape[0]}")
    return torch.cat([torch.randn((1, *a.shape[1:]), device=a.device, dtype=a.dtype, generator=g)
                      for g in gens])


def sample(fields: FieldFn, a0: Tensor, interp: Interpolant, steps: int, method: str = "sde",
           generator: torch.Generator | Sequence[torch.Generator] | None = None, callback: StepCallback | None = None,
           published: bool = False) -> Tensor:
    """Transport source samples a0 (B, ...) at t = 0 to t = 1 in `steps` steps."""
    if method not in METHODS:
        raise ValueError(f"sampler: unknown method {method!r}; expected one of {METHODS}")
    grid = time_grid(steps)
    a = a0
    if callback is not None:
        callback(0, 0.0, a)
    for k in range(steps):
        t0, t1 = grid[k].item(), grid[k + 1].item()
        dt = t1 - t0
        t = torch.tensor(t0, device=a.device, dtype=a.dtype)
        out = fields(a, t)
        b = drift_b(out, t, interp, published)
        if method == "sde":
            eps = interp.eps_scale * (1 - t0)
            a = a + (b + eps * out["s"]) * dt
            if k < steps - 1 or published:
                xi = randn_like_rows(a, generator)
                a = a + (math.sqrt(2 * eps) * dt if published else math.sqrt(2 * eps * dt)) * xi
        elif method == "ode":
            a = a + b * dt
        else:  # heun: trapezoidal corrector on the ODE
            a_pred = a + b * dt
            t_next = torch.tensor(t1, device=a.device, dtype=a.dtype)
            b_next = drift_b(fields(a_pred, t_next), t_next, interp, published)
            a = a + 0.5 * (b + b_next) * dt
        if callback is not None:
            callback(k + 1, t1, a)
    return a


def net_fields(net, interp: Interpolant, cond: Tensor | None) -> FieldFn:
    """Field function of a trained network with heads ("v"|"b", "s"), where "s" predicts
    ŝ = γ·s. The network is evaluated at t clipped to [t_start, 1 − t_end] and the score
    is recovered as s = ŝ / γ(t_clipped)."""
    def fields(a: Tensor, t: Tensor) -> dict[str, Tensor]:
        tc = interp.clip(t)
        out = dict(net(a, tc.expand(a.shape[0]), cond))
        out["s"] = out["s"] / interp.gamma(tc)
        return out
    return fields
