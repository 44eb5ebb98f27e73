"""The nets' common interface, their shapes and heads, and the EMA schedule against its
closed form. Small widths throughout, so the whole file runs in a few seconds."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from pipeline.nets import EMA, MLPConfig, TemporalUnet, UnetConfig, build_net, count_params, ema_decay

B, H, A, C = 3, 8, 4, 5
SMALL = {
    "mlp": dict(hidden=32, depth=2, time_embed_dim=16),
    "unet": dict(down_dims=(16, 32), kernel_size=3, n_groups=4, time_embed_dim=16),
}


def small(kind, cond_dim=C, heads=("v", "s"), **kw):
    return build_net(kind, action_dim=A, horizon=H, cond_dim=cond_dim, heads=heads, **{**SMALL[kind], **kw})


def inputs(cond_dim=C, batch=B):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(batch, H, A, generator=g)
    cond = torch.randn(batch, cond_dim, generator=g) if cond_dim else None
    return x, torch.rand(batch, generator=g), cond


@pytest.mark.parametrize("kind", ["mlp", "unet"])
@pytest.mark.parametrize("cond_dim", [0, C])
@pytest.mark.parametrize("heads", [("v", "s"), ("eps",), ("b", "s"), ("residual",)])
def test_output_heads_and_shapes(kind, cond_dim, heads):
    net = small(kind, cond_dim=cond_dim, heads=heads)
    x, t, cond = inputs(cond_dim)
    out = net(x, t, cond)
    assert list(out) == list(heads)
    for y in out.values():
        assert y.shape == (B, H, A) and y.dtype == x.dtype and torch.isfinite(y).all()


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_time_as_float_or_0dim_broadcasts(kind):
    net = small(kind).eval()
    x, _, cond = inputs()
    ref = net(x, torch.full((B,), 0.25), cond)
    for t in (0.25, torch.tensor(0.25), torch.tensor([0.25]), torch.full((B, 1), 0.25)):
        for name, y in net(x, t, cond).items():
            torch.testing.assert_close(y, ref[name])
    # a DDPM timestep, as an integer tensor, is accepted too
    assert net(x, torch.tensor([0, 500, 999]), cond)["v"].shape == (B, H, A)


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_time_enters_each_row_through_the_time_embedding_alone(kind):
    """Row b of the output depends on t[b] alone: changing t[0] moves row 0 (measured max
    change 0.045 mlp, 0.10 unet, on outputs of size ~1.5; asserted > 1e-3) and leaves the
    other rows as they were (measured bitwise equal). And t acts only through
    net.time_embed: given the embedding of 0.9 where that of 0.1 would be, the net gives
    net(x, 0.9, cond) (measured bitwise equal)."""
    torch.manual_seed(0)
    net = small(kind)
    x, _, cond = inputs()
    t = torch.full((B,), 0.1)
    ref = net(x, t, cond)["v"]
    later = t.clone()
    later[0] = 0.9
    out = net(x, later, cond)["v"]
    torch.testing.assert_close(out[1:], ref[1:], rtol=0, atol=1e-6)
    assert (out[0] - ref[0]).abs().max() > 1e-3
    embedded = net.time_embed(torch.full((B,), 0.9))
    hook = net.time_embed.register_forward_hook(lambda *_: embedded)
    try:
        swapped = net(x, 0.1, cond)["v"]
    finally:
        hook.remove()
    torch.testing.assert_close(swapped, net(x, 0.9, cond)["v"], rtol=0, atol=1e-6)


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_bad_inputs_name_the_argument(kind):
    net = small(kind)
    x, t, cond = inputs()
    with pytest.raises(ValueError, match="cond"):
        net(x, t, None)
    with pytest.raises(ValueError, match="cond"):
        small(kind, cond_dim=0)(x, t, cond)
    with pytest.raises(ValueError, match="x: expected"):
        net(x[:, :, :-1], t, cond)
    with pytest.raises(ValueError, match="t: expected"):
        net(x, t[:2], cond)


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_two_heads_share_the_trunk(kind):
    two = count_params(small(kind, heads=("v", "s")))
    one = count_params(small(kind, heads=("v",)))
    assert one < two < 1.5 * one  # far fewer than two one-head nets (2 * one)


def test_unet_shares_all_but_the_last_conv_at_full_size():
    full = dict(action_dim=28, horizon=64, cond_dim=39, down_dims=(256, 512, 1024))
    with torch.device("meta"):  # count without allocating 65M parameters
        one = count_params(TemporalUnet(UnetConfig(**full, heads=("eps",))))
        two = count_params(TemporalUnet(UnetConfig(**full, heads=("v", "s"))))
    assert two - one == 28 * 256 + 28  # weight and bias of the extra 1x1 output channels
    assert one == 65_815_580  # the figure quoted in pipeline/nets/unet.py


@pytest.mark.parametrize("horizon", [6, 10, 0])
def test_unet_horizon_must_divide_by_the_downsampling(horizon):
    with pytest.raises(ValueError, match=rf"horizon={horizon}.*down_dims=\(16, 32, 64\)"):
        UnetConfig(action_dim=A, horizon=horizon, down_dims=(16, 32, 64), n_groups=4)
    UnetConfig(action_dim=A, horizon=12, down_dims=(16, 32), n_groups=4)  # 12 = 6 · 2 is fine


def test_config_errors():
    with pytest.raises(ValueError, match="n_groups"):
        UnetConfig(action_dim=A, horizon=H, down_dims=(12, 24), n_groups=8)
    with pytest.raises(ValueError, match="kernel_size"):
        UnetConfig(action_dim=A, horizon=H, kernel_size=4)
    with pytest.raises(ValueError, match="heads"):
        MLPConfig(action_dim=A, horizon=H, heads=("v", "v"))
    with pytest.raises(ValueError, match="kind"):
        build_net("transformer", action_dim=A, horizon=H)
    with pytest.raises(TypeError, match="widht"):
        build_net("mlp", action_dim=A, horizon=H, widht=3)


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_gradients_reach_every_parameter(kind):
    net = small(kind)
    x, t, cond = inputs()
    out = net(x, t, cond)
    sum(y.square().mean() for y in out.values()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_same_seed_same_net_and_output(kind):
    x, t, cond = inputs()
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        outs.append(small(kind)(x, t, cond))
    for name in outs[0]:
        torch.testing.assert_close(outs[0][name], outs[1][name], rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_rebuild_from_config_dict(kind):
    net = small(kind)
    fields = dataclasses.asdict(net.cfg)
    fields = {k: list(v) if isinstance(v, tuple) else v for k, v in fields.items()}  # as JSON gives them back
    again = build_net(net.kind, **fields)
    again.load_state_dict(net.state_dict())
    x, t, cond = inputs()
    torch.testing.assert_close(again(x, t, cond)["s"], net(x, t, cond)["s"])


def test_batch_rows_are_independent():
    net = small("unet").eval()  # GroupNorm normalises within a sample, never across the batch
    x, t, cond = inputs()
    full = net(x, t, cond)["v"]
    torch.testing.assert_close(net(x[1:2], t[1:2], cond[1:2])["v"], full[1:2])


def test_fourier_features_closed_form():
    """The action part of the MLP's input is [x, sin 2πxB, cos 2πxB] with the net's own B."""
    net = small("mlp", fourier_features=6, fourier_scale=2.0)
    B_ = net.frequencies
    assert B_.shape == (H * A, 6)
    flat = torch.randn(B, H * A, generator=torch.Generator().manual_seed(3))
    phase = 2 * torch.pi * flat @ B_
    torch.testing.assert_close(net.features(flat), torch.cat([flat, phase.sin(), phase.cos()], -1))
    zero = net.features(torch.zeros(1, H * A))                    # sin 0 = 0, cos 0 = 1
    assert zero[0, : H * A + 6].abs().max() == 0 and (zero[0, H * A + 6:] == 1).all()
    # the frequencies' spread is the scale (48 · 6 draws of N(0, 2²))
    assert 1.6 < float(B_.std()) < 2.4


def test_fourier_frequencies_travel_with_the_weights():
    """B is a buffer: a net rebuilt from its config under another seed and loaded from the
    state dict gives the same outputs; a net without features has no such buffer."""
    torch.manual_seed(0)
    net = small("mlp", fourier_features=4)
    torch.manual_seed(1)
    again = small("mlp", fourier_features=4)
    assert not torch.equal(again.frequencies, net.frequencies)
    again.load_state_dict(net.state_dict())
    x, t, cond = inputs()
    torch.testing.assert_close(again(x, t, cond)["v"], net(x, t, cond)["v"], rtol=0, atol=0)
    assert "frequencies" not in small("mlp").state_dict()
    with pytest.raises(ValueError, match="fourier"):
        MLPConfig(action_dim=A, horizon=H, fourier_features=-1)
    with pytest.raises(ValueError, match="fourier"):
        MLPConfig(action_dim=A, horizon=H, fourier_features=4, fourier_scale=0.0)
    with pytest.raises(ValueError, match="fourier"):
        MLPConfig(action_dim=A, horizon=H, fourier_features=4, fourier_scale=float("inf"))


# --- EMA -------------------------------------------------------------------------------


@pytest.mark.parametrize("step", [0, 1, 2, 10, 1000, 10**6])
def test_ema_decay_closed_form(step):
    k = max(0, step - 1)  # update_after_step = 0
    expected = 0.0 if k == 0 else min(1 - (1 + k) ** -0.75, 0.9999)
    assert ema_decay(step) == pytest.approx(expected, abs=1e-12)
    assert EMA(torch.nn.Linear(2, 2)).get_decay(step) == pytest.approx(expected, abs=1e-12)


def test_ema_decay_values():
    assert ema_decay(2) == pytest.approx(1 - 2**-0.75)  # 0.405
    assert ema_decay(10**6) == 0.9999  # 1 - 1e6^-0.75 = 0.99997, clamped
    assert ema_decay(5, update_after_step=4) == 0.0
    assert EMA(torch.nn.Linear(2, 2), fixed_decay=0.75).get_decay(10**6) == 0.75


def test_ema_first_update_copies_and_is_frozen():
    model = small("unet")
    ema = EMA(model)
    assert not ema.model.training and not any(p.requires_grad for p in ema.model.parameters())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    assert ema.update(model) == 0.0
    for p_ema, p in zip(ema.model.parameters(), model.parameters()):
        torch.testing.assert_close(p_ema, p, rtol=0, atol=0)


def test_ema_of_a_constant_model_is_the_model():
    model = small("mlp")
    ema = EMA(model)
    for _ in range(20):
        ema.update(model)
    for p_ema, p in zip(ema.model.parameters(), model.parameters()):
        torch.testing.assert_close(p_ema, p)


def test_ema_averages_with_the_scheduled_decay():
    model = torch.nn.Linear(3, 1)
    ema = EMA(model)
    expected = model.weight.detach().clone()
    for i in range(6):
        with torch.no_grad():
            model.weight.fill_(float(i))
        d = ema_decay(i)
        assert ema.update(model) == d
        expected = d * expected + (1 - d) * model.weight.detach()
    torch.testing.assert_close(ema.model.weight, expected)


def test_ema_copies_buffers():
    model = torch.nn.BatchNorm1d(3)
    ema = EMA(model)
    model(torch.randn(8, 3))  # updates running statistics
    ema.update(model)
    torch.testing.assert_close(ema.model.running_mean, model.running_mean)
    assert ema.model.num_batches_tracked == 1


def test_ema_state_dict_round_trip():
    model = small("mlp")
    ema = EMA(model)
    for i in range(4):
        with torch.no_grad():
            next(model.parameters()).add_(i)
        ema.update(model)
    state = ema.state_dict()
    resumed = EMA(small("mlp"))
    resumed.load_state_dict(state)
    assert resumed.step == 4 and resumed.get_decay(resumed.step) == ema.get_decay(ema.step)
    for a, b in zip(resumed.model.state_dict().values(), ema.model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("kind", ["mlp", "unet"])
def test_cuda(kind):
    net = small(kind).cuda()
    x, t, cond = (a.cuda() for a in inputs())
    assert net(x, 0.5, cond)["v"].device.type == "cuda"
    ema = EMA(net)
    ema.update(net)
    assert net(x, t, cond)["s"].shape == (B, H, A)
