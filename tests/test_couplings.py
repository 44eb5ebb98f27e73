"""Couplings (pipeline/bridge/couplings.py): exact minibatch OT against closed forms, the
grouped assignment keeping the source marginal, the neighbour table against brute force."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from scipy import stats

from pipeline.bridge.couplings import (check_coupling, neighbours, ot_assignment, ot_pair, ot_pair_grouped,
                                       posterior_gap, sq_cost)


def test_ot_in_one_dimension_pairs_by_rank():
    """In 1D with squared cost the optimal coupling is the monotone one: the i-th smallest
    target gets the i-th smallest source draw."""
    g = torch.Generator().manual_seed(0)
    a1, a0 = torch.randn(64, 1, 1, generator=g), torch.randn(64, 1, 1, generator=g) * 2 + 1
    paired = ot_pair(a1, a0)
    order1 = torch.argsort(a1.flatten())
    assert torch.equal(paired.flatten()[order1], torch.sort(a0.flatten()).values)


def test_ot_is_the_cheapest_permutation_and_keeps_the_draws():
    g = torch.Generator().manual_seed(1)
    a1, a0 = torch.randn(7, 2, 3, generator=g), torch.randn(7, 2, 3, generator=g)
    cost = sq_cost(a1, a0)
    perm = ot_assignment(cost)
    best = min(sum(float(cost[i, p[i]]) for i in range(7)) for p in itertools.permutations(range(7)))
    assert sum(float(cost[i, perm[i]]) for i in range(7)) == pytest.approx(best, rel=1e-12)
    paired = ot_pair(a1, a0)
    assert sorted(map(tuple, paired.reshape(7, -1).tolist())) == sorted(map(tuple, a0.reshape(7, -1).tolist()))


def test_ot_makes_the_source_sample_tell_the_mode():
    """Targets ±1 (two modes), Gaussian source: independent pairs carry no information about
    the mode (half agree in sign), OT pairs nearly always do, so E[a1 | a0] is no longer E[a1]."""
    g = torch.Generator().manual_seed(2)
    a1 = (torch.randint(0, 2, (512, 1, 1), generator=g) * 2 - 1).double()
    a0 = torch.randn(512, 1, 1, generator=g).double()
    agree = lambda x: float((torch.sign(x) == torch.sign(a1)).double().mean())  # noqa: E731
    assert abs(agree(a0) - 0.5) < 0.06
    assert agree(ot_pair(a1, a0)) > 0.95


def test_grouped_ot_keeps_the_draw_of_the_windows_own_chunk():
    g = torch.Generator().manual_seed(3)
    draws = torch.randn(5, 4, 2, 3, generator=g)
    perm = torch.stack([torch.randperm(4, generator=g) for _ in range(5)])
    targets = draws[torch.arange(5)[:, None], perm]          # targets are the draws, shuffled
    kept = ot_pair_grouped(targets, draws)
    assert torch.equal(kept, targets[:, 0])                   # zero cost: its own draw


def test_grouped_ot_keeps_the_source_marginal_among_exchangeable_neighbours():
    """When a window's neighbours share its observation (targets i.i.d. from the expert), the
    kept draw is a uniform pick of i.i.d. source draws: its law is the source's."""
    g = torch.Generator().manual_seed(4)
    n, m = 4000, 8
    # continuous targets (two modes): with tied targets the solver's tie-break would pick
    # among equal-cost draws by position, not at random
    modes = (torch.randint(0, 2, (n, m, 1, 1), generator=g) * 2 - 1).double() * 2.0
    targets = modes + 0.1 * torch.randn(n, m, 1, 1, generator=g).double()
    draws = torch.randn(n, m, 1, 1, generator=g).double()
    kept = ot_pair_grouped(targets, draws).flatten().numpy()
    assert stats.kstest(kept, "norm").pvalue > 0.01
    assert float((np.sign(kept) == np.sign(targets[:, 0].flatten().numpy())).mean()) > 0.75


def test_neighbours_match_brute_force():
    g = torch.Generator().manual_seed(5)
    x = torch.randn(50, 3, generator=g)
    got = neighbours(x, 4, block=7)
    d = torch.cdist(x.double(), x.double())
    d.fill_diagonal_(float("inf"))
    assert torch.equal(got, torch.argsort(d, dim=1, stable=True)[:, :4])
    with pytest.raises(ValueError, match="need 1 <= k"):
        neighbours(x, 50)


def test_posterior_gap_is_zero_for_the_prior():
    gap = posterior_gap(torch.zeros(100, 4), torch.zeros(100, 4))
    assert gap == {"kl_mean": 0.0, "aggregate_mean_abs": 0.0, "aggregate_var_mean": 1.0}
    # a posterior that is a point at ±1: KL > 0, and the aggregate's variance 1 + 1e-4 - ...
    mu = torch.tensor([[1.0], [-1.0]])
    gap = posterior_gap(mu, torch.full((2, 1), float(np.log(1e-4))))
    assert gap["aggregate_mean_abs"] == 0.0 and gap["aggregate_var_mean"] == pytest.approx(1.0001)
    assert gap["kl_mean"] == pytest.approx(0.5 * (1 + 1e-4 - 1 - np.log(1e-4)))


def test_unknown_coupling_is_refused():
    assert check_coupling("ot") == "ot"
    with pytest.raises(ValueError, match="expected one of independent, ot, posterior"):
        check_coupling("sinkhorn")


def test_coupling_benchmark_mechanism_and_a_tiny_run(tmp_path):
    """bench/coupling.py: with exact fields the published sampler all but returns the source
    at K = 1 (its one step evaluates the fields at t = 1 − 1e-3, where the power-3 path's drift
    has died out) and covers more of the way with K; the jump sampler keeps the mean exactly
    at every K (all of the way; Monte-Carlo noise of the target's spread aside). The ring part
    runs end to end on a tiny budget (its EMDs are figures, not asserted)."""
    from bench import coupling

    frac = coupling.published_fraction(ks=(1, 2, 5, 80), n=4000)
    assert abs(frac["K1"]["published"]) < 0.01
    pub = [frac[f"K{k}"]["published"] for k in (1, 2, 5, 80)]
    assert pub == sorted(pub) and pub[-1] > 0.9
    assert all(frac[f"K{k}"]["jump"] == pytest.approx(1.0, abs=0.01) for k in (1, 2, 5, 80))
    ring = coupling.ring(train_steps=5, n=64, sources=("blurred",), interpolants=("linear",), seeds=(0,))
    assert {c["coupling"] for c in ring["cells"]} == {"independent", "ot"}
    assert all(0.0 <= c["gain_t0"] for c in ring["cells"]) and ring["floor"] > 0


def test_ideal_one_step_collapses_under_independent_pairs_and_not_under_ot():
    """bench.coupling.ideal_one_step: with independent pairs E[a1 | a0] = E[a1], the ring's
    centre, so every estimate sits near the origin and its EMD to the ring is about the
    radius (0.75, less the small spread of the k-means about the origin); minibatch-OT pairs
    keep the clusters apart, far below that. Seeded draws: the same numbers on every CPU."""
    from bench import coupling
    from pipeline.toy import RING_RADIUS

    ind = coupling.ideal_one_step("blurred", "independent", batch=64, pairs=8192, k=256, n=200)
    assert ind["emd_K1_ideal"] == pytest.approx(RING_RADIUS, abs=0.08)   # 0.71 here: the k-mean's own spread
    assert ind["outside"] == 1.0
    ot = coupling.ideal_one_step("blurred", "ot", batch=64, pairs=8192, k=16, n=200)
    assert ot["emd_K1_ideal"] < 0.25 and ot["outside"] < 0.6 and ot["pairs"] == 8192
    with pytest.raises(ValueError, match="coupling"):
        coupling.ideal_one_step("blurred", "posterior", batch=64, pairs=64)
