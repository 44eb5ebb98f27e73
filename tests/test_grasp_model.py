"""The grasp model side: PointNet encoder, grasp sources, training all three methods on a grasp
dataset, the grasp evaluation (rows, EMD, Rerun), the report, and bad input."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from pipeline.checkpoint import load_run
from pipeline.data.dataset import build_meta, write_dataset
from pipeline.data.steps import Episode, Steps
from pipeline.grasp.heuristic import GRIPPER_DEPTH
from pipeline.grasp.model import grasp_normalizer, points_to_obs
from pipeline.grasp.trial import GraspTester
from pipeline.grasp.se3 import emd, pose_to_vec
from pipeline.nets import PointNetEncoder, build_net
from tests.cli import invoke

RERUN = Path(__file__).resolve().parent.parent / ".venv" / "bin" / "rerun"
P = 64
BOXES = {  # name: (half sizes, category, split)
    "box-a": ((0.02, 0.02, 0.025), "box", "train"),
    "box-b": ((0.018, 0.025, 0.02), "box", "test"),
    "box-c": ((0.025, 0.015, 0.022), "slab", "unseen"),
}


# --- a tiny grasp dataset in the data side's layout ---------------------------------------------
def _surface(half, n, rng):
    """n points on a box's surface (centred at the origin)."""
    half = np.asarray(half)
    pts = rng.uniform(-1, 1, (n, 3)) * half
    axis = rng.integers(0, 3, n)
    pts[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * half[axis]
    return pts


def _top_down(yaw, height=0.0):
    """A grasp from above: approach -z world, fingertips at the box centre (+height)."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, z = np.array([c, s, 0.0]), np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = np.array([0, 0, height]) - GRIPPER_DEPTH * z
    return T


def make_tiny_grasp_dataset(folder: Path, grasps: int = 12, seed: int = 0) -> Path:
    """Three boxes, each with `grasps` top-down grasps labelled good by the MuJoCo test."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    (folder / "objects").mkdir()
    episodes, objects = [], []
    for e, (name, (half, category, split)) in enumerate(BOXES.items()):
        pts = _surface(half, P, rng)
        pts -= pts.mean(0)  # the centred frame
        spec = {"kind": "procedural", "parts": [{"type": "box", "size": list(half), "pos": [0.0, 0.0, 0.0],
                                                 "quat": [1.0, 0.0, 0.0, 0.0]}]}
        tester = GraspTester.primitives(spec["parts"], 0.1)
        cand = np.stack([_top_down(y, h) for y, h in zip(rng.uniform(0, np.pi, 3 * grasps),
                                                        rng.uniform(-0.008, 0.008, 3 * grasps))])
        ok = tester.test(cand).success
        good = cand[ok][:grasps]
        assert len(good) == grasps, (name, ok.sum())
        (folder / "objects" / f"{name}.json").write_text(json.dumps(spec))
        episodes.append(Episode.build(np.repeat(pts.reshape(1, -1), grasps, 0), pose_to_vec(good),
                                      success=np.ones(grasps, bool), where=name))
        objects.append({"episode": e, "name": name, "category": category, "split": split, "source": "test",
                        "spec": f"objects/{name}.json", "mass": 0.1, "grasps_tested": 3 * grasps,
                        "grasps_good": grasps})
    steps = Steps.from_episodes(episodes, fps=1.0)
    meta = build_meta(steps, folder.name, 1.0, {"source": "tests"}, task="grasp")
    meta["grasp"] = {"num_points": P, "frame": "centred", "objects": objects}
    write_dataset(folder, steps, meta)
    return folder


@pytest.fixture()
def grasp_data(workdirs):
    """The tiny box dataset (three procedural boxes, read by pipeline.grasp.dataset)."""
    return make_tiny_grasp_dataset(workdirs[0] / "tiny-grasp")


# --- the encoder -----------------------------------------------------------------------------------
@pytest.mark.parametrize("global_concat", [True, False])
def test_pointnet_is_permutation_invariant(global_concat):
    torch.manual_seed(0)
    enc = PointNetEncoder((16, 32), 24, global_concat=global_concat)
    pts = torch.randn(3, 50, 3)
    perm = torch.randperm(50)
    a, b = enc(pts), enc(pts[:, perm])
    assert a.shape == (3, 24)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    assert not torch.allclose(enc(pts)[0], enc(pts * 1.5)[0])  # it does see the shape


def test_pointnet_net_follows_the_common_interface():
    net = build_net("pointnet", action_dim=6, horizon=1, cond_dim=3 * 20, hidden=32, depth=1,
                    point_widths=(8, 16), embed_dim=16, heads=("v", "s"))
    out = net(torch.randn(4, 1, 6), torch.rand(4), torch.randn(4, 60))
    assert set(out) == {"v", "s"} and out["v"].shape == (4, 1, 6)
    from pipeline.checkpoint import net_spec
    spec = json.loads(json.dumps(net_spec(net)))
    assert build_net(spec.pop("kind"), **spec).cfg == net.cfg
    with pytest.raises(ValueError, match="cond_dim"):
        build_net("pointnet", action_dim=6, horizon=1, cond_dim=61)


def test_pointnet_sampling_cache_matches_the_plain_forward_until_cond_or_weights_change():
    torch.manual_seed(0)
    net = build_net("pointnet", action_dim=6, horizon=1, cond_dim=3 * 20, hidden=16, depth=1,
                    point_widths=(8,), embed_dim=8, heads=("eps",)).eval()
    x, t = torch.randn(4, 1, 6), torch.rand(4)
    clouds = [torch.randn(1, 60).repeat(4, 1), torch.randn(4, 60)]  # one cloud repeated; four clouds
    for cond in clouds + clouds:
        want = net(x, t, cond)["eps"]                  # grad enabled: no cache
        with torch.no_grad():
            got, again = net(x, t, cond)["eps"], net(x, t, cond)["eps"]
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(again, want, rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        cond = clouds[1].clone()
        before = net(x, t, cond)["eps"]
        cond.mul_(2.0)                                  # modified in place: re-encoded
        assert not torch.allclose(net(x, t, cond)["eps"], before)
        f1 = net.encode(cond)
        assert net.encode(cond) is f1                   # same tensor, same weights: reused
        next(net.encoder.parameters()).add_(0.5)        # an optimiser / EMA step on the encoder
        f2 = net.encode(cond)
        assert f2 is not f1 and not torch.equal(f2, f1)
        torch.testing.assert_close(f2, net.encoder(cond.reshape(4, -1, 3)), rtol=1e-5, atol=1e-6)
    with torch.inference_mode():                        # the rollout loop's mode: no tensor versions
        c = clouds[1].clone()
        g1 = net.encode(c)
        assert net.encode(c) is g1
        c[0, 0] += 1.0                                  # in place: compared with the kept copy
        g2 = net.encode(c)
        assert g2 is not g1 and not torch.equal(g2[0], g1[0]) and torch.equal(g2[1:], g1[1:])


# --- sources -----------------------------------------------------------------------------------------
def test_grasp_heuristic_points_at_the_centre(grasp_data):
    import pipeline.sources  # noqa: F401
    from pipeline.data.dataset import load_meta
    from pipeline.sources import SourceContext, make_source
    from pipeline.grasp.model import actions_to_poses

    meta = load_meta(grasp_data)
    norm = grasp_normalizer(meta)
    ctx = SourceContext("grasp", meta["obs_dim"], 6, 1, 1, norm, None)
    src = make_source("heuristic", ctx)
    assert type(src).__name__ == "GraspHeuristicSource"
    assert type(make_source("grasp-heuristic", ctx)).__name__ == "GraspHeuristicSource"
    pts = np.random.default_rng(0).normal(0, 0.02, (P, 3))
    pts -= pts.mean(0)
    obs = points_to_obs(pts, norm, 200)
    a = src.sample(obs, torch.Generator().manual_seed(0))
    assert a.shape == (200, 1, 6)
    T = actions_to_poses(a, norm)
    to_centre = -T[:, :3, 3] / np.linalg.norm(T[:, :3, 3], axis=1, keepdims=True)
    np.testing.assert_allclose(np.einsum("ni,ni->n", T[:, :3, 2], to_centre), 1.0, atol=1e-5)
    r = np.linalg.norm(pts, axis=1).mean() + 0.5 / 8
    np.testing.assert_allclose(np.linalg.norm(T[:, :3, 3], axis=1), r, rtol=1e-4)
    b = src.sample(obs, torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)


def test_grasp_normalizer_is_isotropic_on_points(grasp_data):
    from pipeline.data.dataset import load_meta
    meta = load_meta(grasp_data)
    norm = grasp_normalizer(meta)
    assert np.ptp(norm.obs.low) == 0 and np.ptp(norm.obs.high) == 0 and norm.obs.high[0] > 0
    assert np.allclose(norm.action.low, meta["stats"]["action"]["min"])


# --- training all three methods ----------------------------------------------------------------------
TINY = ["--steps", 6, "--batch-size", 8, "--hidden", 32, "--depth", 1, "--warmup-steps", 2, "--log-every", 2,
        "--device", "cpu"]


def _train(name, *args):
    r = invoke("train", "tiny-grasp", "--out", name, *TINY, *args)
    assert r.exit_code == 0, r.output
    return name


def test_each_method_trains_and_reloads_to_the_same_grasps(grasp_data, workdirs):
    from stages import grasp as stage
    from stages.evaluate import EvalConfig

    runs = {"bridger-power": _train("g-bp", "--source", "heuristic"),
            "bridger-linear": _train("g-bl", "--source", "gaussian", "--interpolant", "linear"),
            "ddim": _train("g-dd", "--method", "ddim"),
            "residual": _train("g-res", "--method", "residual", "--source", "heuristic")}
    for name in runs.values():
        conf = json.loads((workdirs[1] / name / "config.json").read_text())
        assert conf["net"]["kind"] == "pointnet" and conf["window"]["pred_horizon"] == 1
        assert conf["task"] == "grasp" and conf["cond"] == "pointnet"
        pts = np.random.default_rng(1).normal(0, 0.02, (P, 3)).astype(np.float32)
        outs = []
        for _ in range(2):
            target = stage.resolve(EvalConfig(target=name, steps=(2,)), torch.device("cpu"))
            poses, _ = stage.generate(target, pts, 5, 2, torch.Generator().manual_seed(3), torch.device("cpu"))
            outs.append(poses)
        assert outs[0].shape == (5, 4, 4)
        np.testing.assert_array_equal(outs[0], outs[1])
    assert load_run(workdirs[1] / "g-dd").policy.cfg.method == "ddim"


def test_fit_cvae_on_a_grasp_dataset_and_use_it(grasp_data, workdirs):
    r = invoke("fit-source", "tiny-grasp", "--kind", "cvae", "--steps", 5, "--batch-size", 8, "--hidden", 16,
               "--latent-dim", 4, "--device", "cpu")
    assert r.exit_code == 0, r.output
    conf = json.loads((workdirs[1] / "cvae-tiny-grasp" / "config.json").read_text())
    assert conf["model"]["points"] == P and conf["window"]["pred_horizon"] == 1
    _train("g-cvae", "--source", "cvae:cvae-tiny-grasp")


# --- evaluation ----------------------------------------------------------------------------------------
def test_scoring_the_dataset_grasps_gives_emd_zero_and_their_labels(grasp_data):
    from pipeline.grasp.dataset import load_grasp_dataset, tester_for
    from stages import grasp as stage
    objs = load_grasp_dataset(grasp_data)
    for o in objs:
        tester = tester_for(grasp_data, o)
        sc = stage.score(o.grasps[::-1].copy(), o.grasps, tester, seed=0)
        assert sc["emd"] == pytest.approx(0.0, abs=1e-9)
        assert sc["success_rate"] == 1.0 and sc["collided"] == 0.0  # every one was labelled good
        far = o.grasps.copy()
        far[:, :3, 3] += [0.3, 0, 0]  # 30 cm away, same rotations: EMD = 0.3 and none holds
        sc = stage.score(far, o.grasps, tester, seed=0)
        assert sc["emd"] == pytest.approx(0.3, abs=1e-9) and sc["success_rate"] == 0.0
    # the emd with rotation: a half-turn about the approach axis costs 1 - cos(pi) = 2
    flip = objs[0].grasps @ np.diag([-1.0, -1.0, 1.0, 1.0])
    assert emd(flip[:1], objs[0].grasps[:1]) == pytest.approx(2.0)


def test_the_data_sides_own_grasps_score_emd_zero_and_pass(tmp_path):
    import pipeline.grasp.dataset as real
    from stages import grasp as stage
    folder = real.make_procedural_dataset(tmp_path / "proc", num_objects=3, grasps_per_object=6, num_points=64, seed=1)
    for o in real.load_grasp_dataset(folder):
        sc = stage.score(o.grasps, o.grasps, real.tester_for(folder, o), seed=0)
        assert sc["emd"] == pytest.approx(0.0, abs=1e-9)
        # labelled good by the same test (the stored float32 6-vectors may flip a borderline one)
        assert sc["success_rate"] >= 0.8 and sc["collided"] == 0.0, (o.name, sc)


def test_evaluate_a_bare_source_and_a_run_with_rerun(grasp_data, workdirs):
    r = invoke("evaluate", "heuristic", "--task", "grasp", "--dataset", "tiny-grasp", "--grasps", 6,
               "--seeds", "0,1", "--split", "test,unseen", "--device", "cpu")
    assert r.exit_code == 0, r.output
    out = workdirs[1] / "eval-grasp-heuristic-tiny-grasp"
    df = pl.read_parquet(out / "episodes.parquet")
    assert tuple(df.columns) == tuple(__import__("pipeline.grasp.evaluation", fromlist=["COLUMNS"]).COLUMNS)
    assert df.height == 2 * 2 and set(df["steps"]) == {0} and set(df["split"]) == {"test", "unseen"}
    assert df.null_count().sum_horizontal().item() == 0 and (df["emd"] > 0).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "grasp" and set(summary["by_steps"]["0"]["by_split"]) == {"test", "unseen"}

    _train("g-eval", "--source", "heuristic")
    r = invoke("evaluate", "g-eval", "--steps", "1,3", "--grasps", 4, "--seeds", "0", "--rerun",
               "--rerun-episodes", 1, "--device", "cpu")
    assert r.exit_code == 0, r.output
    ev = workdirs[1] / "g-eval" / "eval"
    df = pl.read_parquet(ev / "episodes.parquet")
    assert df.height == 2 * 2 and set(df["method"]) == {"bridger"} and set(df["interpolant"]) == {"power3"}
    assert (df["time_per_batch_ms"] > 0).all()
    rrd = ev / "grasps.rrd"
    check = subprocess.run([RERUN, "rrd", "verify", rrd], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stderr
    from rerun.chunk import RrdReader
    entities, steps = set(), {}
    for chunk in RrdReader(str(rrd)).stream().to_chunks():
        entities.add(chunk.entity_path)
        if "diffusion_step" in chunk.timeline_names:
            steps.setdefault(chunk.entity_path, set()).update(
                chunk.to_record_batch().column("diffusion_step").to_pylist())
    obj = "box-b"  # the first object of the test split
    assert f"/grasp/{obj}/points" in entities
    assert steps[f"/grasp/{obj}/K1/grasps"] == {0, 1} and steps[f"/grasp/{obj}/K3/grasps"] == {0, 1, 2, 3}
    # what the viewer shows: a tab per object, a 3D panel per K with the cloud and that K's grasps
    from tests.viewcheck import blueprint_views, matched, query_of, recording, timelines_of
    reader, rec, bp = recording(rrd)
    views = {v["name"]: v for v in blueprint_views(reader, bp).values() if v.get("class") == "3D"}
    assert {f"{obj}: K = 1", f"{obj}: K = 3"} <= set(views)
    for k in (1, 3):
        view = views[f"{obj}: K = {k}"]
        assert set(matched(reader, rec, query_of(view))) == {f"/grasp/{obj}/points", f"/grasp/{obj}/K{k}/grasps",
                                                             f"/grasp/{obj}/K{k}/positions"}
        assert "diffusion_step" in timelines_of(reader, rec, view, "LineStrips3D:strips")
    # a second call with the same config is skipped (the manifest is current)
    mtime = (ev / "episodes.parquet").stat().st_mtime
    r = invoke("evaluate", "g-eval", "--steps", "1,3", "--grasps", 4, "--seeds", "0", "--rerun",
               "--rerun-episodes", 1, "--device", "cpu")
    assert r.exit_code == 0 and (ev / "episodes.parquet").stat().st_mtime == mtime

    r = invoke("report", str(out), str(ev), "--out", str(workdirs[1] / "rep"))
    assert r.exit_code == 0, r.output
    text = (workdirs[1] / "rep" / "table.md").read_text()
    assert "Seen categories" in text and "Unseen categories" in text and "EMD" in text
    assert (workdirs[1] / "rep" / "grasp_vs_steps.png").is_file()


def test_bad_grasp_input_exits_2(grasp_data, workdirs):
    _train("g-bad", "--source", "gaussian")
    r = invoke("evaluate", "g-bad", "--task", "adroit-door", "--device", "cpu")
    assert r.exit_code == 2 and "grasp" in r.output
    r = invoke("evaluate", "g-bad", "--steps", "0,1", "--device", "cpu")
    assert r.exit_code == 2 and "K must be >= 1" in r.output
    r = invoke("evaluate", "g-bad", "--split", "seen", "--device", "cpu")
    assert r.exit_code == 2 and "--split" in r.output
    r = invoke("evaluate", "g-bad", "--grasps", 0, "--device", "cpu")
    assert r.exit_code == 2 and "--grasps" in r.output
    r = invoke("evaluate", "heuristic", "--task", "grasp", "--device", "cpu")
    assert r.exit_code == 2 and "--dataset" in r.output
    r = invoke("evaluate", "g-bad", "--seeds", "0,one", "--device", "cpu")
    assert r.exit_code == 2 and "--seeds '0,one': expected a comma list of integers" in r.output, r.output
    out = workdirs[1] / "no-study"
    r = invoke("grasp-study", "--budget", "tiny", "--out", out, "--train-seeds", "0,x")
    assert r.exit_code == 2 and "--train-seeds '0,x'" in r.output and not out.exists(), r.output


# --- the study end to end ------------------------------------------------------------------------------
def test_tiny_grasp_study_end_to_end_from_the_cli(workdirs):
    """Two training seeds: each model's -t1 run is trained and evaluated, and every cell pools
    both runs (its mean is the mean of the two runs' per-seed means)."""
    out = workdirs[1] / "study"
    r = invoke("grasp-study", "--budget", "tiny", "--out", out, "--device", "cpu", "--train-seeds", "0,1")
    assert r.exit_code == 0, r.output
    for name in ("bridger-cvae", "ddim", "se3dif"):
        first = json.loads((out / "runs" / name / "manifest.json").read_text())["config"]
        second = json.loads((out / "runs" / f"{name}-t1" / "manifest.json").read_text())["config"]
        assert (first["seed"], second["seed"]) == (0, 1)
        assert {k: v for k, v in first.items() if k not in ("seed", "out")} == \
            {k: v for k, v in second.items() if k not in ("seed", "out")}
    text = (out / "report" / "table.md").read_text()
    assert "over 2 training runs per model × 1 evaluation seed" in text, text
    assert "## BRIDGeR against DDIM" in text and "## BRIDGeR against SE(3)-DiF" in text
    cells = {(c["split"], c["method"], c["source_kind"], c["interpolant"], c["steps"]): c
             for c in json.loads((out / "report" / "cells.json").read_text())}
    cell = cells[("unseen", "bridger", "cvae", "power3", 2)]     # the tiny budget's objects: no test split
    assert cell["runs"] == 2
    for metric in ("success_rate", "emd"):      # one evaluation seed: se = sd(2 run means)/sqrt(2) = |diff|/2
        run_means = [pl.read_parquet(out / "runs" / n / "eval" / "episodes.parquet")
                     .filter((pl.col("split") == "unseen") & (pl.col("steps") == 2))[metric].mean()
                     for n in ("bridger-cvae", "bridger-cvae-t1")]
        assert cell[f"{metric}_mean"] == pytest.approx(sum(run_means) / 2, abs=1e-12)
        assert cell[f"{metric}_se"] == pytest.approx(abs(run_means[0] - run_means[1]) / 2, abs=1e-12)
    assert cell["emd_se"] > 0                   # two trainings with different seeds differ
    assert cells[("unseen", "source", "cvae", "", 0)]["runs"] == 1      # a bare source: one evaluation
    rows = [line for line in text.splitlines() if line.startswith("| ") and "k=" in line]
    assert rows and all(" - " not in f" {cell} " for line in rows for cell in line.split("|")[3:-1]), text
    header = next(line for line in text.splitlines() if line.startswith("| | K |"))
    for label in ("BRIDGeR / CVAE / Power3", "BRIDGeR / Heuristic / Power3", "BRIDGeR / Gaussian / Power3",
                  "Residual / CVAE", "DDIM", "SE(3)-DiF"):
        assert label in header, header
    assert {"k=0", "k=1", "k=2"} <= {c.strip() for line in rows for c in line.split("|")[2:3]}
    assert (out / "report" / "grasp_vs_steps.png").is_file()
    study = json.loads((out / "study.json").read_text())
    assert not any(study["skipped"].values())
    r = invoke("grasp-study", "--budget", "tiny", "--out", out, "--device", "cpu", "--train-seeds", "0,1")
    assert r.exit_code == 0 and "nothing was redone" in r.output, r.output
    assert all(json.loads((out / "study.json").read_text())["skipped"].values())
    r = invoke("grasp-study", "--budget", "tiny", "--out", out, "--device", "cpu", "--train-seeds", "1,1")
    assert r.exit_code == 2 and "--train-seeds 1,1" in r.output, r.output


def test_grasp_cells_pool_training_runs_with_the_larger_standard_error():
    """grasp_tables.cells against hand-computed numbers: two runs x two seeds x two objects.
    Runs that disagree: the between-run error sd(run means)/sqrt(R) wins; runs that agree with
    noisy seeds: the evaluation seeds' floor sqrt(mean(s_r^2 / S) / R) wins."""
    from pipeline.analysis import grasp_tables

    def frame(values):
        return pl.DataFrame([dict(split="test", method="bridger", source_kind="cvae", interpolant="power3", steps=5,
                                  eval=run, seed=seed, object=f"o{i}", success_rate=x, emd=1.0 - x)
                             for (run, seed), xs in values.items() for i, x in enumerate(xs)])

    # per-seed means a: 0.2, 0.4 (run mean 0.3); b: 0.7, 0.7 (0.7): between 0.4/sqrt(2)/sqrt(2) = 0.2;
    # floor: a's s^2 = 0.02, b's 0: sqrt((0.02/2 + 0)/2 / 2) = 0.05
    c = grasp_tables.cells(frame({("a", 0): [0.1, 0.3], ("a", 1): [0.4, 0.4], ("b", 0): [0.7, 0.7],
                                  ("b", 1): [0.6, 0.8]})).row(0, named=True)
    assert (c["runs"], c["seeds"], c["objects"]) == (2, 2, 2)
    assert c["success_rate_mean"] == pytest.approx(0.5) and c["emd_mean"] == pytest.approx(0.5)
    assert c["success_rate_se"] == pytest.approx(0.2) and c["emd_se"] == pytest.approx(0.2)
    assert c["success_rate_std"] == pytest.approx(np.std([0.2, 0.4, 0.7, 0.7]))
    # equal run means 0.5 and 0.5, seeds 0.3 / 0.7 in both: between 0, floor sqrt((0.08/2)/2) = sqrt(0.02)
    c = grasp_tables.cells(frame({("a", 0): [0.3], ("a", 1): [0.7], ("b", 0): [0.7], ("b", 1): [0.3]})).row(0, named=True)
    assert c["success_rate_se"] == pytest.approx(np.sqrt(0.02))
    # one run, one seed: no error, and the table shows the mean alone
    one = grasp_tables.cells(frame({("a", 0): [0.25, 0.75]}))
    assert one.row(0, named=True)["success_rate_se"] is None
    assert "| Seen categories | k=5 | 0.50 |" in "\n".join(grasp_tables.table(one, "success_rate", paper=False))


def test_the_report_says_where_bridger_beats_se3dif_and_where_not():
    """grasp_tables.versus on cells with known answers: a clear win, a clear loss, and a tie."""
    import polars as pl

    from pipeline.analysis import grasp_tables

    def cell(method, src, interp, k, sr, sr_std, emd, emd_std):     # 4 seeds of one run: se = std / 2
        return dict(split="test", method=method, source_kind=src, interpolant=interp, steps=k,
                    success_rate_mean=sr, success_rate_std=sr_std, emd_mean=emd, emd_std=emd_std, seeds=4, objects=3,
                    runs=1, success_rate_se=sr_std / 2, emd_se=emd_std / 2)

    c = pl.DataFrame([cell("bridger", "cvae", "power3", 5, 0.80, 0.02, 0.30, 0.01),
                      cell("se3dif", "gaussian", "", 5, 0.40, 0.02, 0.60, 0.01),     # BRIDGeR far ahead
                      cell("bridger", "cvae", "power3", 10, 0.20, 0.02, 0.90, 0.01),
                      cell("se3dif", "gaussian", "", 10, 0.60, 0.02, 0.40, 0.01),    # far behind
                      cell("bridger", "cvae", "power3", 20, 0.50, 0.20, 0.50, 0.20),
                      cell("se3dif", "gaussian", "", 20, 0.52, 0.20, 0.49, 0.20)])   # within the noise
    lines = grasp_tables.versus(c, "se3dif")
    rows = {line.split("|")[2].strip(): line for line in lines if line.startswith("| Seen")}
    assert "success: beats; EMD: beats" in rows["k=5"] and "+0.400 ± 0.014" in rows["k=5"]   # se sqrt(2) * 0.01
    assert "success: loses; EMD: loses" in rows["k=10"]
    assert "success: no clear difference; EMD: no clear difference" in rows["k=20"]
    assert grasp_tables.versus(c.filter(pl.col("method") != "se3dif"), "se3dif") == []
