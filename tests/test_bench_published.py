"""bench/published.py, the published algorithm's layout that the benchmarks time beside ours:
it must do the work it claims (three networks, two per sampling step, the EMA swapped in and
out on every sample call, three losses per training step)."""
from __future__ import annotations

import pytest
import torch

from bench.published import PublishedLayout
from pipeline.bridge.schedules import Interpolant

SMALL = dict(action_dim=3, horizon=8, cond_dim=4, down_dims=(8, 16), kernel_size=3, n_groups=4)


def test_published_layout_samples_with_the_ema_and_restores_the_live_weights():
    torch.manual_seed(0)
    model = PublishedLayout(**SMALL).eval()
    live = [p.detach().clone() for p in model.parameters()]
    with torch.no_grad():
        for s in model.shadow:
            s.add_(0.5)                                 # an EMA that differs from the live weights
    calls = {"v": 0, "s": 0, "b": 0}
    for name, net in model.nets.items():
        net.register_forward_hook(lambda *_a, _n=name: calls.__setitem__(_n, calls[_n] + 1))
    seen = []
    model.nets["v"].register_forward_pre_hook(lambda m, _i: seen.append(next(m.parameters()).detach().clone()))
    a0, cond = torch.randn(2, 8, 3), torch.randn(2, 4)
    out = model.sample(cond, a0, 5, Interpolant())
    assert out.shape == a0.shape and torch.isfinite(out).all()
    assert calls == {"v": 5, "s": 5, "b": 0}              # two networks a step, the b net unused
    torch.testing.assert_close(seen[0], live[0] + 0.5)     # sampled with the EMA weights ...
    for p, q in zip(model.parameters(), live):             # ... and the live ones are back
        torch.testing.assert_close(p, q)


def test_published_layout_trains_all_three_networks():
    torch.manual_seed(0)
    model = PublishedLayout(**SMALL).train()
    a1, a0, cond = torch.randn(4, 8, 3), torch.randn(4, 8, 3), torch.randn(4, 4)
    loss = model.loss(a1, cond, a0, Interpolant(), torch.Generator().manual_seed(0))
    loss.backward()
    for name, net in model.nets.items():
        assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in net.parameters()), name
    before = [s.clone() for s in model.shadow]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.update_ema()                                      # fixed decay 0.75, as published
    for old, new, p in zip(before, model.shadow, model.parameters()):
        torch.testing.assert_close(new, 0.75 * old + 0.25 * p.detach())


@pytest.mark.parametrize("module", ["bench.sampling", "bench.training", "bench.score"])
def test_benchmarks_run_with_the_current_defaults(module, tmp_path, monkeypatch):
    """Each benchmark runs end to end on a tiny net (its figures are only written to files,
    never asserted): a default that changes the heads must not break `make bench`."""
    import importlib
    mod = importlib.import_module(module)
    if hasattr(mod, "DOOR"):
        monkeypatch.setattr(mod, "DOOR", dict(mod.DOOR, down_dims=(8, 16, 32)))
    for name, value in (("BATCHES", (1,)), ("KS", (1, 2)), ("GAMMAS", (0.3,)), ("SOURCES", ("gaussian",))):
        if hasattr(mod, name):
            monkeypatch.setattr(mod, name, value)
    figures = mod.run(tmp_path, **({"reps": 1} if module != "bench.score" else {"train_steps": 20, "n": 64}))
    assert figures and "machine" in figures


def test_every_benchmark_module_builds_its_networks():
    """The modules `make bench` runs import, and rollout's networks build from the settings they name."""
    import importlib

    from bench.__main__ import MODULES
    for name in MODULES:
        importlib.import_module(name)
    from bench import rollout
    for method in ("bridger", "ddim"):
        for net in rollout.NETS:
            assert rollout._policy(method, net).net is not None
