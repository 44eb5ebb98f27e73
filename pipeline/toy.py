"""2D synthetic targets and source distributions for the design study of paper §IV-B
(Figs. 3–6), in normalised coordinates (roughly [-1, 1]², as a policy sees its actions).

Targets (what the demonstrations would be):
- `ring`:          eight Gaussians (sd 0.05) evenly spaced on a circle of radius 0.75
- `moons`:         scikit-learn-style two moons (noise 0.05), centred and scaled by 0.6
- `checkerboard`:  uniform on the 8 black cells of a 4×4 board covering [-1, 1]²

Sources (what the source policy would propose), from far to near the target:
- `gaussian`:  standard normal N(0, I) (what DDIM and plain diffusion start from)
- `narrow`:    N(0, 0.1² I), narrower than every target
- `shifted`:   a copy of the target rotated by 22.5° about the origin and translated by
               (0.2, 0.1): right shape, wrong place (a biased heuristic policy)
- `blurred`:   target + N(0, 0.15² I) noise: right place, smeared modes (stands in for a
               CVAE, which tends to blur a multi-modal target)

Every sampler takes a `torch.Generator` and draws fresh target samples where it needs them,
so sources are independent of the target samples they are paired with in training
(independent coupling). All samplers return float32 tensors of shape (n, 2).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

TARGETS = ("ring", "moons", "checkerboard")
SOURCES = ("gaussian", "narrow", "shifted", "blurred")

RING_MODES = 8
RING_RADIUS = 0.75
RING_SD = 0.05
MOONS_NOISE = 0.05
MOONS_SCALE = 0.6
CHECKER_CELLS = 4            # the board is CHECKER_CELLS × CHECKER_CELLS over [-1, 1]²
NARROW_SD = 0.1
SHIFT_ANGLE = math.pi / 8    # 22.5°: for the ring, half the spacing of its modes
SHIFT_OFFSET = (0.2, 0.1)
BLUR_SD = 0.15


def _check(name: str, allowed: tuple[str, ...], what: str) -> None:
    if name not in allowed:
        raise ValueError(f"{what}: unknown {name!r}; expected one of {', '.join(allowed)}")


def ring_centres() -> Tensor:
    """The eight mode centres of `ring`, (8, 2)."""
    ang = 2 * math.pi * torch.arange(RING_MODES, dtype=torch.float64) / RING_MODES
    return (RING_RADIUS * torch.stack([ang.cos(), ang.sin()], dim=-1)).float()


def _ring(n: int, g: torch.Generator | None) -> Tensor:
    idx = torch.randint(0, RING_MODES, (n,), generator=g)
    return ring_centres()[idx] + RING_SD * torch.randn(n, 2, generator=g)


def _moons(n: int, g: torch.Generator | None) -> Tensor:
    upper = torch.rand(n, generator=g) < 0.5
    theta = math.pi * torch.rand(n, generator=g)
    x = torch.where(upper, theta.cos(), 1 - theta.cos())
    y = torch.where(upper, theta.sin(), 0.5 - theta.sin())
    pts = torch.stack([x, y], dim=-1) + MOONS_NOISE * torch.randn(n, 2, generator=g)
    return (pts - torch.tensor([0.5, 0.25])) * MOONS_SCALE


def _checkerboard(n: int, g: torch.Generator | None) -> Tensor:
    c = CHECKER_CELLS
    black = torch.tensor([(i, j) for i in range(c) for j in range(c) if (i + j) % 2 == 0], dtype=torch.float32)
    cell = black[torch.randint(0, black.shape[0], (n,), generator=g)]
    size = 2.0 / c
    return -1.0 + size * (cell + torch.rand(n, 2, generator=g))


_TARGET_FNS = {"ring": _ring, "moons": _moons, "checkerboard": _checkerboard}


def sample_target(name: str, n: int, generator: torch.Generator | None = None) -> Tensor:
    """n samples (n, 2) of the target `name` (one of TARGETS)."""
    _check(name, TARGETS, "target")
    return _TARGET_FNS[name](int(n), generator).float()


def _rotation(angle: float) -> Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float32)


def sample_source(name: str, target: str, n: int, generator: torch.Generator | None = None) -> Tensor:
    """n samples (n, 2) of the source `name` (one of SOURCES) for the target `target`.
    `shifted` and `blurred` transform a fresh, independent draw of the target."""
    _check(name, SOURCES, "source")
    _check(target, TARGETS, "target")
    n = int(n)
    if name == "gaussian":
        return torch.randn(n, 2, generator=generator)
    if name == "narrow":
        return NARROW_SD * torch.randn(n, 2, generator=generator)
    pts = sample_target(target, n, generator)
    if name == "shifted":
        return pts @ _rotation(SHIFT_ANGLE).T + torch.tensor(SHIFT_OFFSET)
    return pts + BLUR_SD * torch.randn(n, 2, generator=generator)


OUTSIDE_SDS = 3.0            # `outside_modes`: a point farther than this many RING_SD from every centre


def outside_modes(points: Tensor, target: str) -> float | None:
    """For `ring`, the fraction of points (n, 2) farther than OUTSIDE_SDS · RING_SD from every
    mode centre (for the ring itself exp(−OUTSIDE_SDS²/2) ≈ 1.1 %): where a generated set
    misses the modes, between them or off the circle. None for the other targets."""
    if target != "ring":
        return None
    nearest = torch.cdist(points.double(), ring_centres().double()).min(dim=1).values
    return float((nearest > OUTSIDE_SDS * RING_SD).double().mean())


def as_actions(points: Tensor) -> Tensor:
    """(n, 2) points → (n, 1, 2) action chunks (H = 1, A = 2) for the policy."""
    return points.reshape(points.shape[0], 1, 2)


def as_points(actions: Tensor) -> Tensor:
    """(n, 1, 2) action chunks → (n, 2) points."""
    return actions.reshape(actions.shape[0], 2)
