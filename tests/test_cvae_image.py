"""A CVAE source that sees (pipeline/sources/cvae.py, image_height/image_width > 0): each
step's camera frame, packed after the state, is encoded by a small CNN. `bridger fit-source
--image CAMERA` fits it on a dataset's packed windows; as a source it takes packed
observations (`accepts_image_obs`, bridger train --image) and names the frame a bare
evaluation must render (`sees`). A 2-episode 48 x 48 wipe dataset made through the CLI, tiny
fits and a few training steps: the file runs in well under a minute on one core."""
from __future__ import annotations

import json
import shutil

import numpy as np
import polars as pl
import pytest
import torch

from pipeline.checkpoint import CheckpointError
from pipeline.data.image_windows import load_image_windows
from pipeline.data.normalize import MinMax, Normalizer
from pipeline.data.windows import WindowSpec
from pipeline.envs.image_obs import image_normalizer
from pipeline.nets.image import pack_image_obs
from pipeline.sources import SourceContext, make_source
from pipeline.sources.cvae import Cvae, CvaeConfig, load_cvae
from tests.cli import invoke

S, A, HW = 6, 3, 48                 # the wipe task: pad state 6, action 3; frames 48 x 48
O = S + 3 * HW * HW
FIT = ("--steps", "30", "--batch-size", "16", "--hidden", "32", "--latent-dim", "4", "--depth", "1",
       "--device", "cpu", "--threads", "1")
TRAIN = ("--hidden", "32", "--depth", "1", "--steps", "3", "--batch-size", "8", "--lr", "1e-3",
         "--warmup-steps", "1", "--device", "cpu", "--threads", "1")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """$BRIDGER_DATASETS/wipe (2 scripted episodes, the top camera at 48 x 48) and the image
    CVAE fitted on it, $BRIDGER_RUNS/seeing; the folders stay set for the module."""
    root = tmp_path_factory.mktemp("cvae-image")
    ds, runs = root / "datasets", root / "runs"
    ds.mkdir()
    runs.mkdir()
    with pytest.MonkeyPatch.context() as mp:        # as the workdirs fixture, for the module
        mp.setenv("BRIDGER_DATASETS", str(ds))
        mp.setenv("BRIDGER_RUNS", str(runs))
        res = invoke("ingest", "rollout:wipe", "--name", "wipe", "--policy", "scripted", "--episodes", "2",
                     "--camera", "top", "--camera-size", f"{HW}x{HW}")
        assert res.exit_code == 0, res.output
        res = invoke("fit-source", "wipe", "--kind", "cvae", "--image", "top", "--out", "seeing", *FIT)
        assert res.exit_code == 0, res.output
        yield ds, runs


def _ctx(normalizer, runs=None, spec=WindowSpec(2, 16, 8)) -> SourceContext:
    return SourceContext("wipe", S, A, spec.obs_horizon, spec.pred_horizon, normalizer, runs)


def _windows(ds, n=6):
    data, image = load_image_windows(ds / "wipe", WindowSpec(2, 16, 8), "top")
    return data, image, data[np.linspace(0, len(data) - 1, n).astype(int)]


# --- fit-source --image ------------------------------------------------------------------------

def test_fit_source_image_round_trip(work):
    ds, runs = work
    run = runs / "seeing"
    conf = json.loads((run / "config.json").read_text())
    assert conf["image"] == {"camera": "top", "height": HW, "width": HW}
    assert conf["obs_dim"] == S and conf["model"]["obs_dim"] == S
    assert (conf["model"]["image_height"], conf["model"]["image_width"]) == (HW, HW)
    norm = json.loads((run / "normalizer.json").read_text())
    assert len(norm["obs"]["low"]) == len(norm["obs"]["high"]) == S + 3 * HW * HW
    assert norm["obs"]["low"][-1] == 0.0 and norm["obs"]["high"][-1] == 255.0
    manifest = json.loads((run / "manifest.json").read_text())
    assert set(manifest["inputs"]) == {"steps", "meta", "frames"}
    assert manifest["inputs"]["frames"]["path"].endswith("top.parquet")
    assert manifest["config"]["image"] == "top" and "threads" not in manifest["config"]
    loaded = load_cvae(run)
    c = loaded.model.cfg
    assert c.sees and c.obs_in == O and c.obs_flat == 2 * (c.image_embed + S)
    # the same command again: current, skipped; the frames are an input of that check
    res = invoke("fit-source", "wipe", "--kind", "cvae", "--image", "top", "--out", "seeing", *FIT)
    assert res.exit_code == 0 and "up to date" in res.output, res.output


def test_fit_source_image_errors_write_nothing(work):
    ds, runs = work
    before = sorted(p.name for p in runs.iterdir())
    res = invoke("fit-source", "wipe", "--image", "side", "--out", "bad", *FIT)
    assert res.exit_code == 2 and "no frames of camera 'side'" in res.output and "meta.json" not in res.output
    assert str(ds / "wipe") in res.output and "top" in res.output, res.output   # the dataset, the cameras it has
    # the frames file named in meta.json but gone
    shutil.copytree(ds / "wipe", ds / "wipe-noframes")
    frames = next((ds / "wipe-noframes").rglob("top.parquet"))
    frames.unlink()
    res = invoke("fit-source", "wipe-noframes", "--image", "top", "--out", "bad", *FIT)
    assert res.exit_code == 2 and str(frames) in res.output and "missing" in res.output, res.output
    shutil.rmtree(ds / "wipe-noframes")
    assert sorted(p.name for p in runs.iterdir()) == before


# --- the model ---------------------------------------------------------------------------------

def test_features_shape_and_batch_independence(work):
    ds, _ = work
    model = load_cvae(work[1] / "seeing").model
    _, _, batch = _windows(ds)
    obs = batch["obs"]
    assert obs.shape == (6, 2, O)
    c = model.cfg
    for mode in (model.eval, model.train):      # eval, and training mode without grad: centre crop
        mode()
        with torch.no_grad():
            f = model.features(obs)
            assert f.shape == (6, c.obs_flat)
            torch.testing.assert_close(model.features(obs[2:4]), f[2:4])
            torch.testing.assert_close(model.features(obs[[5, 0]]), f[[5, 0]])
            # the state parts are the state, after each step's embedding
            torch.testing.assert_close(f.view(6, 2, -1)[..., c.image_embed:], obs[..., :S])
    model.train()                               # training with grad: a random crop per frame
    torch.manual_seed(0)
    a = model.features(obs)
    torch.manual_seed(1)
    assert not torch.allclose(a, model.features(obs))
    model.eval()


def _tiny(seed=0) -> Cvae:
    torch.manual_seed(seed)
    return Cvae(CvaeConfig(obs_dim=S, action_dim=A, image_height=HW, image_width=HW, image_channels=(8, 8),
                           image_embed=8, image_groups=4, hidden=32, depth=1, latent_dim=4)).eval()


def test_the_chunk_depends_on_the_image():
    """Same state, same z, two frames: the decoder's chunks differ; the same frame twice gives
    the same chunk; and with the image encoder's output layer zeroed the frames no longer
    matter (so the difference came through the image, not from anything else in the batch)."""
    model = _tiny()
    state = torch.randn(1, 2, S).expand(2, 2, S)
    dark = np.full((1, 2, HW, HW, 3), 40, np.uint8)
    square = dark.copy()
    square[:, :, 8:20, 28:40] = 230                # a bright square, as the wipe mark is a coloured patch
    frames = torch.as_tensor(np.concatenate([dark, square]))
    obs = pack_image_obs(state, frames)             # (2, 2, O) normalised: pixels in [-1, 1]
    z = torch.randn(1, 4).expand(2, 4)
    with torch.no_grad():
        out = model.decode(z, obs)
        assert (out[0] - out[1]).abs().max() > 1e-4
        torch.testing.assert_close(model.decode(z, obs[[0, 0]]), out[[0, 0]])
        torch.testing.assert_close(model.decode(z, obs[[1, 1]]), out[[1, 1]])
        model.image_encoder.head.weight.zero_()
        model.image_encoder.head.bias.zero_()
        blind = model.decode(z, obs)
        torch.testing.assert_close(blind[0], blind[1])


def test_the_fitted_source_reads_the_frame(work):
    """The fitted run: the same windows with the frames of two other windows swapped in give
    other chunks for the same latent (the generators seeded alike)."""
    ds, runs = work
    data, _, batch = _windows(ds)
    src = make_source("cvae:seeing", _ctx(data.normalizer, runs))
    assert src.accepts_image_obs and src.sees == ("top", HW, HW)
    obs = batch["obs"][:2]
    swapped = obs.clone()
    swapped[..., S:] = batch["obs"][[3, 5]][..., S:]
    a = src.sample(obs, torch.Generator().manual_seed(0))
    b = src.sample(swapped, torch.Generator().manual_seed(0))
    assert a.shape == (2, 16, A) and (a - b).abs().max() > 1e-4
    torch.testing.assert_close(src.sample(obs, torch.Generator().manual_seed(0)), a)
    noisy = make_source("cvae:seeing+noise=0.1+blend=0.2", _ctx(data.normalizer, runs))   # a degradation sees too
    assert noisy.accepts_image_obs and noisy.sees == ("top", HW, HW)
    assert noisy.sample(obs, torch.Generator().manual_seed(0)).shape == (2, 16, A)


def test_samples_agree_under_the_evaluations_normaliser(work):
    """The run's own normaliser, another dataset's image normaliser and the identity a bare
    evaluation uses (raw pixels): the same raw observation gives the same raw chunk."""
    ds, runs = work
    data, image, batch = _windows(ds, 4)
    own = data.normalizer
    raw = own.obs.unnormalize(batch["obs"].double())
    identity = Normalizer(MinMax(-np.ones(O), np.ones(O)), MinMax(-np.ones(A), np.ones(A)))
    other = image_normalizer(Normalizer(MinMax(own.obs.low[:S] - 1, own.obs.high[:S] + 2),
                                        MinMax(own.action.low - 0.5, own.action.high + 0.5)), image)
    chunks = []
    for norm in (own, identity, other):
        src = make_source("cvae:seeing", _ctx(norm, runs))
        assert src.renormalize == (norm is not own)
        a = src.sample(norm.obs.normalize(raw).float(), torch.Generator().manual_seed(3))
        chunks.append(norm.action.unnormalize(a.double()))
    torch.testing.assert_close(chunks[1], chunks[0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(chunks[2], chunks[0], atol=1e-4, rtol=1e-4)


def test_without_the_frame_is_a_clear_error(work):
    ds, runs = work
    data, _, _ = _windows(ds)
    state_only = Normalizer(MinMax(data.normalizer.obs.low[:S], data.normalizer.obs.high[:S]), data.normalizer.action)
    src = make_source("cvae:seeing", _ctx(state_only, runs))   # as a bare evaluation first makes it
    with pytest.raises(ValueError, match=r"this CVAE sees.*\(B, 2, 6918\); got \(3, 2, 6\)"):
        src.sample(torch.zeros(3, 2, S))
    with pytest.raises(ValueError, match="this CVAE sees"):
        src.sample_posterior(torch.zeros(3, 16, A), torch.zeros(3, 2, S))


def test_a_broken_image_config_is_named(work, tmp_path):
    _, runs = work
    run = tmp_path / "run"
    shutil.copytree(runs / "seeing", run)
    conf = json.loads((run / "config.json").read_text())
    for image, says in ((None, "'image' .* missing"), ({"camera": "top", "height": 32, "width": 32}, "32x32")):
        (run / "config.json").write_text(json.dumps({**conf, "image": image}))
        with pytest.raises(CheckpointError, match=says):
            load_cvae(run)
    with pytest.raises(ValueError, match="both be >= 1"):
        CvaeConfig(obs_dim=S, action_dim=A, image_height=HW)
    with pytest.raises(ValueError, match="image_crop"):
        CvaeConfig(obs_dim=S, action_dim=A, image_height=8, image_width=8, image_crop=6)
    with pytest.raises(ValueError, match="points and an image"):
        CvaeConfig(obs_dim=6, action_dim=A, points=2, image_height=HW, image_width=HW)
    old = CvaeConfig(**{k: v for k, v in conf["model"].items() if not k.startswith("image_")})
    assert not old.sees and old.obs_in == S and old.obs_flat == 2 * S     # a config from before


# --- train and evaluate with it ------------------------------------------------------------------

@pytest.mark.parametrize("method", ["bridger", "residual"])
def test_train_with_it_and_evaluate(work, method):
    ds, runs = work
    out = f"with-{method}"
    res = invoke("train", "wipe", "--image", "top", "--method", method, "--source", "cvae:seeing", *TRAIN,
                 "--out", out)
    assert res.exit_code == 0, res.output
    conf = json.loads((runs / out / "config.json").read_text())
    assert conf["source"] == "cvae:seeing" and conf["image"]["camera"] == "top"
    manifest = json.loads((runs / out / "manifest.json").read_text())
    assert {"frames", "source.weights"} <= set(manifest["inputs"])
    if method == "bridger":
        res = invoke("evaluate", out, "--steps", "1", "--episodes", "1", "--seeds", "0")
        assert res.exit_code == 0, res.output
        assert pl.read_parquet(runs / out / "eval" / "episodes.parquet").height == 1


def test_evaluate_it_bare(work):
    _, runs = work
    res = invoke("evaluate", "cvae:seeing", "--task", "wipe", "--episodes", "1", "--seeds", "0")
    assert res.exit_code == 0, res.output
    summary = json.loads((runs / "eval-cvae-seeing" / "summary.json").read_text())
    assert 0.0 <= summary["by_steps"]["0"]["cleaned_mean"] <= 1.0
    assert pl.read_parquet(runs / "eval-cvae-seeing" / "episodes.parquet").height == 1


def test_train_errors(work):
    """A CVAE that sees without --image; a state-only CVAE with --image: exit 2, nothing written."""
    _, runs = work
    res = invoke("train", "wipe", "--method", "bridger", "--source", "cvae:seeing", *TRAIN, "--out", "bad")
    assert res.exit_code == 2 and "this CVAE sees" in res.output and "--image" in res.output, res.output
    res = invoke("fit-source", "wipe", "--out", "blind", *FIT)
    assert res.exit_code == 0, res.output
    assert "image" not in json.loads((runs / "blind" / "config.json").read_text())
    res = invoke("train", "wipe", "--image", "top", "--method", "bridger", "--source", "cvae:blind", *TRAIN,
                 "--out", "bad")
    assert res.exit_code == 2 and "state vector only" in res.output, res.output
    # one that sees another camera at the same size (its config.json says so)
    shutil.copytree(runs / "seeing", runs / "side-seeing")
    conf = json.loads((runs / "side-seeing" / "config.json").read_text())
    (runs / "side-seeing" / "config.json").write_text(json.dumps({**conf, "image": {**conf["image"], "camera": "side"}}))
    res = invoke("train", "wipe", "--image", "top", "--method", "bridger", "--source", "cvae:side-seeing", *TRAIN,
                 "--out", "bad")
    assert res.exit_code == 2 and "reads camera 'side' at 48x48" in res.output, res.output
    assert not (runs / "bad").exists()
