"""The 2D toy study: EMD, target/source samplers, `bridger toy` as a user calls it."""
from __future__ import annotations

import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from pipeline.metrics import emd, spearman
from pipeline.toy import (RING_RADIUS, RING_SD, SOURCES, TARGETS, ring_centres, sample_source, sample_target)
from pipeline import toy_study
from stages import toy as stage
from tests.cli import invoke

RERUN = Path(sys.executable).parent / "rerun"
COLUMNS = ["target", "source", "method", "interpolant", "gamma_scale", "eps_scale", "steps", "seed",
           "emd_source", "emd_generated"]
TINY = ["--targets", "ring", "--sources", "gaussian,blurred", "--interpolants", "power", "--gamma-scales", "0.3",
        "--steps", "1,3", "--train-steps", "30", "--n-samples", "64", "--workers", "1"]


def g(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# --- EMD ---------------------------------------------------------------------------------

def test_emd_of_a_set_with_itself_is_zero():
    x = torch.randn(200, 2, generator=g(0))
    assert emd(x, x) == 0.0
    assert emd(x, x[torch.randperm(200, generator=g(1))]) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("c", [(0.3, -0.4), (2.0, 0.0), (-1.5, 3.5)])
def test_emd_of_a_translated_set_is_the_translation_length(c):
    x = np.random.default_rng(0).normal(size=(150, 2))
    assert emd(x, x + np.asarray(c)) == pytest.approx(math.hypot(*c), rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_emd_matches_brute_force_over_permutations(seed):
    rng = np.random.default_rng(seed)
    x, y = rng.normal(size=(6, 2)), rng.normal(size=(6, 2)) + 0.5
    cost = np.linalg.norm(x[:, None] - y[None], axis=-1)
    brute = min(cost[np.arange(6), list(p)].mean() for p in itertools.permutations(range(6)))
    assert emd(x, y) == pytest.approx(brute, rel=1e-12)
    assert emd(y, x) == pytest.approx(brute, rel=1e-12)


def test_emd_rejects_unequal_sizes():
    with pytest.raises(ValueError, match="equal-size"):
        emd(np.zeros((3, 2)), np.zeros((4, 2)))


def test_spearman():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(spearman([1, 2], [1, 2]))


# --- samplers ----------------------------------------------------------------------------

def test_ring_has_eight_modes_at_the_right_radius():
    pts = sample_target("ring", 8000, g(0))
    centres = ring_centres()
    assert centres.shape == (8, 2)
    assert torch.allclose(centres.norm(dim=-1), torch.full((8,), RING_RADIUS))
    d = torch.cdist(pts, centres)                       # (n, 8)
    nearest = d.argmin(dim=1)
    counts = torch.bincount(nearest, minlength=8).float() / len(pts)
    assert torch.all((counts - 1 / 8).abs() < 0.02)     # 8 equally weighted modes
    assert d.min(dim=1).values.max() < 6 * RING_SD      # every point sits on a mode
    assert pts.norm(dim=-1).mean() == pytest.approx(RING_RADIUS, abs=0.01)
    # within a mode the spread is RING_SD
    own = pts - centres[nearest]
    assert own.std(dim=0).numpy() == pytest.approx([RING_SD, RING_SD], rel=0.05)


def test_outside_modes_counts_the_points_off_every_mode():
    from pipeline.toy import OUTSIDE_SDS, outside_modes
    centres = ring_centres()
    assert outside_modes(centres, "ring") == 0.0
    assert outside_modes(torch.zeros(4, 2), "ring") == 1.0               # the ring's centre: no mode
    half = torch.cat([centres, (centres[:4] + centres[1:5]) / 2])         # 8 on modes, 4 half-way between
    assert outside_modes(half, "ring") == pytest.approx(4 / 12)
    r = OUTSIDE_SDS * RING_SD
    edge = centres[:2] + torch.tensor([[0.99 * r, 0.0], [0.0, 1.01 * r]])
    assert outside_modes(edge, "ring") == 0.5
    # a draw of the ring: P(|N(0, sd² I₂)| > 3 sd) = exp(-9/2) = 1.11 %
    frac = outside_modes(sample_target("ring", 40000, g(1)), "ring")
    assert frac == pytest.approx(math.exp(-OUTSIDE_SDS ** 2 / 2), abs=0.003)
    assert outside_modes(sample_target("moons", 10, g(0)), "moons") is None


@pytest.mark.parametrize("target", TARGETS)
def test_targets_sizes_seeds_and_range(target):
    a, b, c = sample_target(target, 500, g(3)), sample_target(target, 500, g(3)), sample_target(target, 500, g(4))
    assert a.shape == (500, 2) and a.dtype == torch.float32
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.abs().max() < 1.25                          # normalised coordinates
    assert sample_target(target, 1, g(0)).shape == (1, 2)


@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("target", TARGETS)
def test_sources_sizes_and_seeds(source, target):
    a, b = sample_source(source, target, 300, g(5)), sample_source(source, target, 300, g(5))
    assert a.shape == (300, 2) and a.dtype == torch.float32 and torch.equal(a, b)
    assert not torch.equal(a, sample_source(source, target, 300, g(6)))


def test_sources_range_from_far_to_near():
    ref = sample_target("ring", 800, g(10))
    e = {s: emd(sample_source(s, "ring", 800, g(11)), ref) for s in SOURCES}
    floor = emd(sample_target("ring", 800, g(12)), ref)
    assert floor < e["blurred"] < e["shifted"] < min(e["gaussian"], e["narrow"])
    assert sample_source("narrow", "ring", 4000, g(0)).std(dim=0).numpy() == pytest.approx([0.1, 0.1], rel=0.05)


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="target"):
        sample_target("spiral", 10)
    with pytest.raises(ValueError, match="source"):
        sample_source("uniform", "ring", 10)


def test_ddim_beyond_its_timesteps_is_skipped_with_a_note():
    notes = stage.validate(stage.ToyConfig(steps=(5, 120)))
    assert any("DDIM skipped at K = 120" in n for n in notes)
    assert stage.validate(stage.ToyConfig(steps=(5, 120), ddim=False)) == []


# --- the CLI -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy") / "run"
    res = invoke("toy", "--out", str(out), *TINY)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return out


def test_cli_writes_every_cell_and_artifact(tiny_run):
    out = tiny_run
    df = pl.read_parquet(out / "metrics.parquet")
    assert set(COLUMNS) <= set(df.columns)
    br = df.filter(pl.col("method") == "bridger")
    cells = set(br.select("source", "interpolant", "gamma_scale", "steps").iter_rows())
    assert cells == {(s, "power", 0.3, k) for s in ("gaussian", "blurred") for k in (1, 3)}
    dd = df.filter(pl.col("method") == "ddim")
    assert sorted(dd["steps"].to_list()) == [1, 3]
    assert dd["source"].to_list() == ["gaussian", "gaussian"] and dd["interpolant"].null_count() == 2
    assert df.height == 6 and df["seed"].unique().to_list() == [0]
    assert df["emd_source"].min() > 0 and df["emd_generated"].is_finite().all()
    assert df["outside_generated"].is_between(0, 1).all() and df["outside_source"].is_between(0, 1).all()
    assert br["coupling"].unique().to_list() == ["independent"] and dd["coupling"].null_count() == 2
    for name in ("fig3_sources_ring.png", "fig4_emd_ring.png", "fig5_interpolants_ring.png", "fig6_gamma_ring.png",
                 "fig_steps_ring.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    summary = (out / "summary.md").read_text()
    assert "Spearman" in summary and "| blurred |" in summary and "| gaussian |" in summary
    manifest = __import__("json").loads((out / "manifest.json").read_text())
    assert manifest["stage"] == "toy" and manifest["wall_s"] > 0 and "ring" in manifest["figures"]
    assert not list(out.parent.glob(".run.tmp-*"))


def test_rrd_verifies_and_holds_every_diffusion_step(tiny_run):
    rrd = tiny_run / "toy.rrd"
    proc = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    from rerun.chunk import RrdReader

    steps: dict[str, set[int]] = {}
    static = set()
    for chunk in RrdReader(rrd).stream().to_chunks():
        if chunk.is_static:
            static.add(chunk.entity_path)
            continue
        batch = chunk.to_record_batch()
        if "diffusion_step" in batch.schema.names:
            steps.setdefault(chunk.entity_path, set()).update(batch.column("diffusion_step").to_pylist())
    K3 = "/" + toy_study.entity_path("ring", "gaussian", "power", 0.3, 3, 0)
    assert K3 == "/toy/ring/gaussian/power/d0.3/K3/seed0/samples"
    assert steps[K3] == {0, 1, 2, 3}
    assert steps["/" + toy_study.entity_path("ring", "blurred", "power", 0.3, 1, 0)] == {0, 1}
    assert steps["/toy/ring/ddim/K3/seed0/samples"] == {0, 1, 2, 3}
    assert "/toy/ring/target/seed0" in static


def test_same_seed_gives_identical_metrics(tiny_run, tmp_path):
    res = invoke("toy", "--out", str(tmp_path / "again"), *TINY)
    assert res.exit_code == 0, res.output + repr(res.exception)
    a = pl.read_parquet(tiny_run / "metrics.parquet")
    b = pl.read_parquet(tmp_path / "again" / "metrics.parquet")
    assert a.equals(b)
    c = invoke("toy", "--out", str(tmp_path / "other"), *TINY, "--seeds", "1")
    assert c.exit_code == 0
    assert not pl.read_parquet(tmp_path / "other" / "metrics.parquet")["emd_generated"].equals(a["emd_generated"])


def _logged_points(rrd: Path) -> dict[str, list]:
    """Every Points2D row of a recording by entity, as (diffusion step or None, positions), sorted."""
    from rerun.chunk import RrdReader

    rows: dict[str, list] = {}
    for chunk in RrdReader(rrd).stream().to_chunks():
        batch = chunk.to_record_batch()
        if "Points2D:positions" not in batch.schema.names:
            continue
        steps = (batch.column("diffusion_step").to_pylist() if "diffusion_step" in batch.schema.names
                 else [None] * batch.num_rows)
        rows.setdefault(chunk.entity_path, []).extend(zip(steps, batch.column("Points2D:positions").to_pylist()))
    return {entity: sorted(r, key=lambda row: (row[0] is not None, row[0] or 0)) for entity, r in rows.items()}


@pytest.mark.slow
def test_metrics_and_recording_do_not_depend_on_the_worker_count(tiny_run, tmp_path):
    res = invoke("toy", "--out", str(tmp_path / "parallel"), *TINY[:-1], "2")   # --workers 2
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert pl.read_parquet(tiny_run / "metrics.parquet").equals(pl.read_parquet(tmp_path / "parallel" / "metrics.parquet"))
    one, two = _logged_points(tiny_run / "toy.rrd"), _logged_points(tmp_path / "parallel" / "toy.rrd")
    target = "/" + toy_study.target_entity_path("ring", 0)
    reference = sample_target("ring", 64, toy_study.seeded_generator("reference", 0, "ring"))
    assert one[target] == [(None, reference.tolist())]
    assert set(one) == set(two) and len(one) == 7       # the target and 3 models x 2 K
    for entity in one:          # the target's points too, though the workers were sent that tensor
        assert two[entity] == one[entity], entity


def test_existing_folder_needs_overwrite(tiny_run):
    res = invoke("toy", "--out", str(tiny_run), *TINY, "--seeds", "1")
    assert res.exit_code == 2 and "--overwrite" in res.output


@pytest.mark.parametrize("args, option", [
    (["--sources", "gaussian,uniform"], "--sources"),
    (["--targets", "spiral"], "--targets"),
    (["--interpolants", "cubic"], "--interpolants"),
    (["--steps", "0,5"], "--steps"),
    (["--steps", "five"], "--steps"),
    (["--gamma-scales", "0"], "--gamma-scales"),
    (["--gamma-scales", "-0.3"], "--gamma-scales"),
    (["--sampler", "euler"], "--sampler"),
    (["--preset", "huge"], "--preset"),
    (["--n-samples", "1"], "--n-samples"),
    (["--fourier-scale", "-1"], "--fourier-scale"),
    (["--fourier-scale", "nan"], "--fourier-scale"),
])
def test_bad_options_exit_2_before_any_work(tmp_path, args, option):
    out = tmp_path / "bad"
    res = invoke("toy", "--out", str(out), *args)
    assert res.exit_code == 2, res.output
    assert option in res.output
    assert not out.exists() and not list(tmp_path.iterdir())


# --- the study's headline, on a short training run ------------------------------------------

@pytest.mark.slow
def test_gaussian_source_recovers_the_ring():
    cfg = stage.ToyConfig(steps=(40,), train_steps=1500, n_samples=1000)
    ref = sample_target("ring", 1000, g(100))
    torch.set_num_threads(1)
    res = toy_study.train_and_evaluate(cfg, toy_study.ModelSpec("ring", "gaussian", "bridger", "power", 0.3, 0), ref)
    (row,) = res.rows
    shifted = emd(sample_source("shifted", "ring", 1000, g(101)), ref)
    # measured: emd_source ≈ 0.62, emd_generated ≈ 0.12–0.13, shifted source ≈ 0.28, floor ≈ 0.05
    assert row["emd_generated"] < 0.5 * row["emd_source"]
    assert row["emd_generated"] < 0.2
    assert row["emd_generated"] < shifted


def test_the_recording_shows_each_model_over_the_target_at_each_k(tiny_run):
    """toy.rrd's blueprint: a tab per K, a 2D panel per model; each panel's query (resolved by
    rerun's own rules) finds that model's samples on diffusion_step and the target ring."""
    from tests.viewcheck import blueprint_views, matched, query_of, recording, timelines_of

    reader, rec, bp = recording(tiny_run / "toy.rrd")
    views = [v for v in blueprint_views(reader, bp).values() if v.get("class") == "2D"]
    assert len(views) == 3 * 2                 # (DDIM + 2 sources) x K in {1, 3}
    for v in views:
        found = matched(reader, rec, query_of(v))
        samples = [p for p in found if p.endswith("/samples")]
        assert len(samples) == 1 and "/target/seed0" in " ".join(found), (v["name"], sorted(found))
        assert "diffusion_step" in timelines_of(reader, rec, {**v, "query": [samples[0]]}, "Points2D:positions")
    assert {v["name"] for v in views} == {"ring: DDIM", "ring: gaussian power d=0.3", "ring: blurred power d=0.3"}
