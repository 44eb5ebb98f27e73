"""The image net (pipeline/nets/image.py): the packed-observation convention, the common
interface, batch independence, the random crop, the sampling cache, the config's checks and
round trip, the spatial softmax's coordinates, and that the net learns to read an image.
Tiny images and channels throughout, so the file runs in seconds on one core."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from pipeline.nets import ImageEncoder, ImageMLPConfig, ImageMLPNet, build_net, pack_image_obs, unpack_image_obs
from pipeline.nets.image import SpatialSoftmax, crop_frames

B, H, A, S, TO, HW = 4, 8, 3, 5, 2, 24
O = S + 3 * HW * HW
SMALL = dict(hidden=32, depth=1, time_embed_dim=16, channels=(8, 16), embed_dim=16, groups=4, crop=4)


def small(heads=("v", "s"), **kw) -> ImageMLPNet:
    return build_net("image", action_dim=A, horizon=H, cond_dim=TO * O, state_dim=S, obs_horizon=TO,
                     image_height=HW, image_width=HW, heads=heads, **{**SMALL, **kw})


def inputs(batch=B, seed=1):
    """x, t and a packed cond built from random uint8 frames, as a dataset would give it."""
    g = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (batch, TO, HW, HW, 3), generator=g, dtype=torch.uint8)
    cond = pack_image_obs(torch.randn(batch, TO, S, generator=g), frames).reshape(batch, TO * O)
    return torch.randn(batch, H, A, generator=g), torch.rand(batch, generator=g), cond


@pytest.mark.parametrize("heads", [("v", "s"), ("eps",), ("residual",)])
def test_output_heads_and_shapes(heads):
    net = small(heads)
    x, t, cond = inputs()
    for train in (True, False):
        out = net.train(train)(x, t, cond)
        assert list(out) == list(heads) and net.kind == "image"
        for y in out.values():
            assert y.shape == (B, H, A) and y.dtype == torch.float32 and torch.isfinite(y).all()
    assert net.encode(cond).shape == (B, TO * (SMALL["embed_dim"] + S))
    assert ImageEncoder((8, 16), 12, groups=4)(torch.zeros(3, 3, 20, 20)).shape == (3, 12)


def test_pack_unpack_round_trip_is_exact():
    rng = np.random.default_rng(0)
    state = rng.standard_normal((2, 3, S)).astype(np.float64)
    frames = rng.integers(0, 256, (2, 3, 6, 7, 3), dtype=np.uint8)
    frames[0, 0, 0, 0] = (0, 255, 128)
    for lib in ("numpy", "torch"):
        s_in, f_in = (state, frames) if lib == "numpy" else (torch.from_numpy(state), torch.from_numpy(frames))
        obs = pack_image_obs(s_in, f_in)
        assert obs.shape == (2, 3, S + 3 * 6 * 7) and str(obs.dtype).endswith("float32")
        st, img = unpack_image_obs(obs, S, 6, 7)
        st, img = np.asarray(st), np.asarray(img)
        assert img.shape == (2, 3, 3, 6, 7)
        np.testing.assert_array_equal(st, state.astype(np.float32))
        chw = np.moveaxis(frames, -1, -3)                             # HWC -> CHW
        np.testing.assert_array_equal(img, chw.astype(np.float32) / np.float32(127.5) - np.float32(1))
        np.testing.assert_array_equal(np.rint((img + 1) * 127.5).astype(np.uint8), chw)
        assert tuple(img[0, 0, :, 0, 0]) == (-1.0, 1.0, np.float32(128) / np.float32(127.5) - 1)  # R, G, B of (0, 0)
        assert img.min() >= -1 and img.max() <= 1
    with pytest.raises(ValueError, match="uint8"):
        pack_image_obs(state, frames.astype(np.float32))
    with pytest.raises(ValueError, match="obs"):
        unpack_image_obs(np.zeros((2, 10)), S, 6, 7)


def test_a_row_does_not_depend_on_the_rest_of_its_batch():
    """GroupNorm, not BatchNorm: row i alone gives row i of the batch. Not bitwise: the BLAS
    kernels sum differently for other batch sizes (measured max difference 5e-8 in the
    encoder's feature, 7e-7 on outputs of size ~1.4, from MLPNet's Linear layers alone)."""
    net = small().eval()
    x, t, cond = inputs(batch=5)
    for no_grad in (False, True):
        with torch.set_grad_enabled(not no_grad):
            feats, full = net.features(cond), net(x, t, cond)
            for i in range(5):
                row = cond[i:i + 1].clone()
                torch.testing.assert_close(net.features(row)[0], feats[i], atol=1e-6, rtol=0)
                alone = net(x[i:i + 1], t[i:i + 1], row)
                for k in full:
                    torch.testing.assert_close(alone[k][0], full[k][i], atol=1e-6, rtol=1e-5)
    # a batch of one given as a single (To·O,) row; and one observation repeated for N samples
    one = net(x[:1], t[:1], cond[0].clone())
    torch.testing.assert_close(one["v"], net(x[:1], t[:1], cond[:1].clone())["v"], atol=0, rtol=0)
    with torch.no_grad():
        same = cond[:1].repeat(5, 1)
        rep = net(x, t, same)["s"]
        ref = torch.cat([net(x[i:i + 1], t[i:i + 1], cond[:1].clone())["s"] for i in range(5)])
    torch.testing.assert_close(rep, ref, atol=1e-6, rtol=1e-5)


def test_eval_uses_the_centre_crop_and_training_a_random_crop_per_seed():
    net = small()
    x, t, cond = inputs()
    net.eval()
    a, b = net(x, t, cond)["v"], net(x, t, cond)["v"]
    assert torch.equal(a, b)
    with torch.no_grad():                                   # train mode without grad: centre crop too
        assert torch.equal(net.train()(x, t, cond)["v"], a)
    net.train()
    outs = {}
    for seed in (0, 0, 1):
        torch.manual_seed(seed)
        outs.setdefault(seed, []).append(net(x, t, cond)["v"])
    assert torch.equal(outs[0][0], outs[0][1])              # same seed, same crops
    assert not torch.allclose(outs[0][0], outs[1][0], atol=1e-4)   # another seed moves the crops
    assert not torch.allclose(outs[0][0], a, atol=1e-4)


def test_crop_frames_offsets():
    N, c, crop = 64, 2, 4
    img = torch.arange(N * c * 10 * 12, dtype=torch.float32).reshape(N, c, 10, 12)
    centre = crop_frames(img, crop, random=False)
    assert torch.equal(centre, img[:, :, 2:8, 2:10])
    torch.manual_seed(0)
    out = crop_frames(img, crop, random=True)
    assert out.shape == (N, c, 6, 8)
    offsets = set()
    for n in range(N):
        top = int((out[n, 0, 0, 0] - img[n, 0, 0, 0]) // 12)
        left = int((out[n, 0, 0, 0] - img[n, 0, 0, 0]) % 12)
        assert 0 <= top <= crop and 0 <= left <= crop
        assert torch.equal(out[n], img[n, :, top:top + 6, left:left + 8])   # one window, every channel
        offsets.add((top, left))
    assert len(offsets) > 5                                 # each frame draws its own offset
    assert crop_frames(img, 0, random=True) is img


def test_sampling_cache_reuses_the_feature_until_cond_or_weights_change():
    net = small().eval()
    x, t, cond = inputs()
    with torch.no_grad():
        f1 = net.encode(cond)
        assert net.encode(cond) is f1                       # same tensor, same version: reused
        torch.testing.assert_close(net(x, t, cond)["v"], net.mlp(x, t, net.features(cond))["v"], atol=0, rtol=0)
        assert net.encode(cond.clone()) is not f1           # another tensor: recomputed
        f2 = net.encode(cond)
        cond[1, 3] += 1.0                                   # in-place edit of the state
        f3 = net.encode(cond)
        assert f3 is not f2 and not torch.equal(f3, f2)
        torch.testing.assert_close(f3, net.features(cond), atol=0, rtol=0)
        cond[2, S + 12 * HW + 12] += 1.0                    # in-place edit of a pixel (inside the crop)
        f4 = net.encode(cond)
        assert f4 is not f3 and not torch.equal(f4[2], f3[2]) and torch.equal(f4[0], f3[0])
        net.encoder.head.bias.add_(0.5)                     # an optimiser / EMA step on the weights
        f5 = net.encode(cond)
        assert f5 is not f4 and not torch.equal(f5, f4)
        with torch.inference_mode():                        # inference tensors have no version
            c = cond.clone()
            g1 = net.encode(c)
            assert net.encode(c) is g1
            c[0, 0] += 1.0
            g2 = net.encode(c)
            assert g2 is not g1 and not torch.equal(g2[0], g1[0])
    net.train()
    with torch.no_grad():
        assert net.encode(cond) is not net.encode(cond)     # training: never cached
    f = net.eval().encode(cond)                             # grad enabled: never cached
    assert f.requires_grad and net.encode(cond) is not f


def test_config_validation():
    base = dict(action_dim=A, horizon=H, cond_dim=TO * O, state_dim=S, obs_horizon=TO,
                image_height=HW, image_width=HW, channels=(8, 16), groups=4, crop=4)
    ImageMLPConfig(**base)
    with pytest.raises(ValueError, match=rf"cond_dim: expected .* = {TO * O}, got {TO * O + 1}"):
        ImageMLPConfig(**{**base, "cond_dim": TO * O + 1})
    with pytest.raises(ValueError, match="groups"):
        ImageMLPConfig(**{**base, "groups": 3})
    with pytest.raises(ValueError, match="crop"):
        ImageMLPConfig(**{**base, "crop": HW - 2})
    with pytest.raises(ValueError, match="crop"):
        ImageMLPConfig(**{**base, "crop": -1})
    with pytest.raises(ValueError, match="channels"):
        ImageMLPConfig(**{**base, "channels": ()})
    with pytest.raises(ValueError, match="activation"):
        ImageMLPConfig(**{**base, "activation": "relu"})
    with pytest.raises(ValueError, match="obs_horizon"):
        ImageMLPConfig(**{**base, "obs_horizon": 0})
    with pytest.raises(ValueError, match="cond"):
        small()(torch.zeros(2, H, A), 0.5, torch.zeros(2, TO * O + 1))


def test_build_net_round_trip_through_json():
    net = small(heads=("b", "s"), channels=[8, 16])           # a list, as JSON gives it
    assert net.cfg.channels == (8, 16) and net.cfg.heads == ("b", "s")
    conf = json.loads(json.dumps(dataclasses.asdict(net.cfg)))
    again = build_net(net.kind, **conf)
    assert again.cfg == net.cfg and isinstance(again, ImageMLPNet)
    again.load_state_dict(net.state_dict())
    x, t, cond = inputs()
    for k, y in net.eval()(x, t, cond).items():
        assert torch.equal(y, again.eval()(x, t, cond)[k])


def test_spatial_softmax_expected_coordinates():
    pool = SpatialSoftmax()
    feat = torch.zeros(2, 3, 5, 7)
    feat[0, 0, 1, 5] = 1.0                                 # hot pixel: row 1 of 5, column 5 of 7
    feat[1, 2, 4, 0] = 1.0                                 # bottom-left corner
    with torch.no_grad():
        pool.log_temperature.fill_(math.log(1e-3))         # a sharp softmax
    out = pool(feat).reshape(2, 3, 2)
    torch.testing.assert_close(out[0, 0], torch.tensor([-1 + 2 * 5 / 6, -1 + 2 * 1 / 4]))
    torch.testing.assert_close(out[1, 2], torch.tensor([-1.0, 1.0]))
    torch.testing.assert_close(out[0, 1], torch.zeros(2), atol=1e-6, rtol=0)   # flat map: the centre
    with torch.no_grad():
        pool.log_temperature.fill_(0.0)                    # temperature 1: pulled towards the centre
    soft = pool(feat).reshape(2, 3, 2)[0, 0]
    assert 0 < soft[0] < out[0, 0, 0] and out[0, 0, 1] < soft[1] < 0
    assert pool.log_temperature.requires_grad              # learnable


def test_the_net_learns_where_a_bright_square_is():
    """The target is the centre of a bright 6×6 square on a dark 24×24 frame; the state is
    noise. 250 Adam steps (a few seconds on one core) take the held-out error far below the
    constant prediction's (measured ratio 0.004-0.006 over seeds 0-4; asserted < 0.25)."""
    torch.manual_seed(0)
    side, sq = 24, 6

    def data(n, g):
        pos = torch.randint(0, side - sq + 1, (n, 2), generator=g)        # (row, col) of the corner
        frames = torch.zeros(n, 1, side, side, 3, dtype=torch.uint8)
        for i, (r, c) in enumerate(pos.tolist()):
            frames[i, 0, r:r + sq, c:c + sq] = 255
        cond = pack_image_obs(torch.randn(n, 1, 2, generator=g), frames).reshape(n, -1)
        target = (pos.float() + sq / 2) / side * 2 - 1                    # centre, in [-1, 1]
        return cond, target[:, None, :]                                   # (n, 1, 2)

    g = torch.Generator().manual_seed(0)
    train_c, train_y = data(512, g)
    test_c, test_y = data(256, g)
    net = build_net("image", action_dim=2, horizon=1, cond_dim=2 + 3 * side * side, state_dim=2,
                    obs_horizon=1, image_height=side, image_width=side, hidden=64, depth=1,
                    time_embed_dim=16, heads=("v",), channels=(8, 16, 16), embed_dim=16, groups=4, crop=2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    zeros = torch.zeros(64, 1, 2)
    net.train()
    for step in range(250):
        idx = torch.randint(0, 512, (64,))
        loss = (net(zeros, 0.0, train_c[idx])["v"] - train_y[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        err = (net(torch.zeros(256, 1, 2), 0.0, test_c)["v"] - test_y).square().mean()
    baseline = (test_y - train_y.mean(dim=0)).square().mean()
    assert err < 0.25 * baseline, (float(err), float(baseline))
