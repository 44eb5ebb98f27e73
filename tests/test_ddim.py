"""The DDIM baseline against closed forms and against diffusers' DDIMScheduler, for each of
its three parameterisations (ε, x0 = "sample", v)."""
from __future__ import annotations

import math

import pytest
import torch
from diffusers import DDIMScheduler

from pipeline.bridge import ddim

PREDS = ddim.PREDICTIONS


class GaussianTarget:
    """x0 ~ N(μ, σ²) per entry: x_t | x0 is Gaussian, so E[x0 | x_t] and E[ε | x_t] are affine."""

    def __init__(self, mu: float, sd: float, train_steps: int = 100):
        self.mu, self.sd = mu, sd
        self.abar = ddim.alphas_cumprod(train_steps)

    def posterior(self, x: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(E[x0 | x_t], E[ε | x_t]) at timestep t."""
        ab = self.abar[t]
        r = (x - ab.sqrt() * self.mu) / (ab * self.sd ** 2 + 1 - ab)
        return self.mu + ab.sqrt() * self.sd ** 2 * r, (1 - ab).sqrt() * r

    def model(self, prediction: str):
        """The exact network of each parameterisation: E[target | x_t]."""
        def fn(x, t):
            x0, eps = self.posterior(x, t)
            return ddim.prediction_target(prediction, x0, eps, self.abar[t])
        return fn


@pytest.fixture(autouse=True)
def float64():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def test_cosine_schedule_and_timesteps():
    abar = ddim.alphas_cumprod(100)
    assert abar.shape == (100,) and bool((abar[1:] < abar[:-1]).all())
    betas = 1 - abar / torch.cat([torch.ones(1, dtype=abar.dtype), abar[:-1]])
    assert float(betas.max()) <= 0.999 + 1e-12
    assert float(abar[0]) == pytest.approx(math.cos((0.01 + 0.008) / 1.008 * math.pi / 2) ** 2
                                           / math.cos(0.008 / 1.008 * math.pi / 2) ** 2, rel=1e-9)
    assert ddim.ddim_timesteps(1) == [99] and ddim.ddim_timesteps(5) == [99, 79, 59, 39, 19]
    assert ddim.ddim_timesteps(5, spacing="leading") == [80, 60, 40, 20, 0]
    assert ddim.ddim_timesteps(100) == list(range(99, -1, -1))
    with pytest.raises(ValueError):
        ddim.ddim_timesteps(101)
    with pytest.raises(ValueError):
        ddim.ddim_timesteps(0)


@pytest.mark.parametrize("prediction", PREDS)
def test_target_and_split_are_inverse(prediction):
    """What the loss regresses onto, fed back to the sampler, gives back the x0 and ε that
    made x_t, at every timestep."""
    g = torch.Generator().manual_seed(0)
    abar = ddim.alphas_cumprod(100)
    for t in (0, 1, 50, 98, 99):
        x0, eps = torch.randn(4, 3, 2, generator=g), torch.randn(4, 3, 2, generator=g)
        ab = abar[t]
        x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
        got_x0, got_eps = ddim.split_prediction(prediction, ddim.prediction_target(prediction, x0, eps, ab),
                                                x_t, float(ab))
        torch.testing.assert_close(got_x0, x0, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(got_eps, eps, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("spacing", ddim.SPACINGS)
@pytest.mark.parametrize("prediction", PREDS)
def test_one_ddim_step_is_the_closed_form_posterior_mean(prediction, spacing):
    """With the exact predictor of a Gaussian target, a DDIM step from t to s lands on
    sqrt(ᾱ_s)·E[x0|x_t] + sqrt(1−ᾱ_s)·E[ε|x_t]; K = 1 from t = 99 gives E[x0 | x_99] itself."""
    target = GaussianTarget(0.3, 0.2)
    cfg = ddim.DDIMConfig(clip_sample=False, spacing=spacing, prediction=prediction)
    x = torch.linspace(-2, 2, 9).reshape(9, 1, 1)
    K = 5
    ts = ddim.ddim_timesteps(K, spacing=spacing)
    seen = []
    ddim.ddim_sample(target.model(prediction), x, cfg, K, lambda k, tau, a: seen.append(a))
    x0, eps = target.posterior(x, ts[0])
    ab_s = target.abar[ts[1]]
    torch.testing.assert_close(seen[1], ab_s.sqrt() * x0 + (1 - ab_s).sqrt() * eps)
    if spacing == "trailing":
        torch.testing.assert_close(ddim.ddim_sample(target.model(prediction), x, cfg, 1),
                                   target.posterior(x, 99)[0])


@pytest.mark.parametrize("prediction", PREDS)
def test_many_steps_reach_the_target_for_every_prediction(prediction):
    """Pushing x_T ∈ {−1, 1} (the ±1 sd points of N(0, 1) ≈ x_T) through exact DDIM: the
    image's mean and half-spread converge to μ and σ as K grows."""
    target = GaussianTarget(0.3, 0.2)
    cfg = ddim.DDIMConfig(clip_sample=False, prediction=prediction)
    x_T = torch.tensor([[[-1.0]], [[1.0]]])
    errs = []
    for K in (5, 20, 100):
        out = ddim.ddim_sample(target.model(prediction), x_T, cfg, K)
        errs.append(abs(out.mean().item() - 0.3) + abs((out[1] - out[0]).abs().item() / 2 - 0.2))
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.01, errs


@pytest.mark.parametrize("prediction", PREDS)
def test_clipping_keeps_samples_in_range(prediction):
    target = GaussianTarget(0.9, 0.5)
    cfg = ddim.DDIMConfig(clip_sample=True, prediction=prediction)
    noise = torch.randn(1000, 1, 1, generator=torch.Generator().manual_seed(0))
    out = ddim.ddim_sample(target.model(prediction), noise, cfg, 3)
    assert float(out.abs().max()) <= 1.0 + 1e-9


@pytest.mark.parametrize("prediction", PREDS)
def test_loss_targets_what_the_prediction_names(prediction):
    """ddpm_loss is zero for a network that returns the true target of each draw (it knows x0
    and reads ε back from x_t), and positive for one that returns another parameterisation's."""
    a1 = torch.rand(64, 4, 2) * 2 - 1
    abar = ddim.alphas_cumprod(100)
    cfg = ddim.DDIMConfig(prediction=prediction)

    def oracle(wants):
        def net(x_t, t, cond):
            ab = abar[t.long()].reshape(-1, 1, 1)
            eps = (x_t - ab.sqrt() * a1) / (1 - ab).sqrt()
            return {cfg.head: ddim.prediction_target(wants, a1, eps, ab)}
        return net

    loss, parts = ddim.ddpm_loss(oracle(prediction), cfg, a1, None, torch.Generator().manual_seed(0))
    assert float(loss) < 1e-20 and set(parts) == {f"loss_{cfg.head}"}
    other = next(p for p in PREDS if p != prediction)
    assert float(ddim.ddpm_loss(oracle(other), cfg, a1, None, torch.Generator().manual_seed(0))[0]) > 1e-3


def test_config_names_and_old_runs():
    assert {ddim.DDIMConfig(prediction=p).head for p in PREDS} == {"eps", "x0", "v_ddpm"}
    assert ddim.DDIMConfig.from_dict({"train_steps": 100}).prediction == "epsilon"   # written before `prediction`
    with pytest.raises(ValueError, match="unknown prediction"):
        ddim.DDIMConfig(prediction="x0")


# diffusers as the reference -------------------------------------------------------------------

class TinyNet(torch.nn.Module):
    """A fixed random network of (x, t): any function will do, as long as both samplers call it
    on the same inputs."""

    def __init__(self, dim: int):
        super().__init__()
        g = torch.Generator().manual_seed(1)
        self.w1 = torch.randn(dim + 1, 32, generator=g, dtype=torch.float32) / math.sqrt(dim + 1)
        self.w2 = torch.randn(32, dim, generator=g, dtype=torch.float32) / math.sqrt(32)

    def forward(self, x: torch.Tensor, t) -> torch.Tensor:
        tt = torch.full((*x.shape[:-1], 1), float(t) / 100, dtype=x.dtype)
        return torch.tanh(torch.cat([x, tt], -1) @ self.w1) @ self.w2


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("spacing", ddim.SPACINGS)
@pytest.mark.parametrize("prediction", PREDS)
def test_ddim_equals_diffusers(prediction, spacing, clip):
    """Same network, same noise: our sampler and diffusers' DDIMScheduler (Diffusion Policy's
    settings: 100 steps, squaredcos_cap_v2, set_alpha_to_one, steps_offset 0) agree at every K
    that divides 100 (where K does not, diffusers steps to t − T//K; see pipeline/bridge/ddim.py)."""
    torch.set_default_dtype(torch.float32)
    net = TinyNet(3)
    noise = torch.randn(16, 8, 3, generator=torch.Generator().manual_seed(0))
    ref_prediction = {"epsilon": "epsilon", "sample": "sample", "v": "v_prediction"}[prediction]
    sched = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=clip,
                          set_alpha_to_one=True, steps_offset=0, prediction_type=ref_prediction,
                          timestep_spacing=spacing)
    cfg = ddim.DDIMConfig(clip_sample=clip, spacing=spacing, prediction=prediction)
    for K in (1, 2, 5, 10, 20, 50, 100):
        sched.set_timesteps(K)
        assert [int(t) for t in sched.timesteps] == ddim.ddim_timesteps(K, spacing=spacing)
        x = noise.clone()
        for t in sched.timesteps:
            x = sched.step(net(x, int(t)), t, x, eta=0.0).prev_sample
        ours = ddim.ddim_sample(lambda a, t: net(a, t), noise.clone(), cfg, K)
        # float32 in diffusers' ᾱ against our float64 ᾱ: rounding-level differences
        torch.testing.assert_close(ours, x, rtol=1e-4, atol=1e-4, msg=lambda m: f"K={K}: {m}")
