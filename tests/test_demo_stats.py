"""The demo's statistics across training runs: the standard error that holds the spread
between training runs (closed form), the headline's "beat" test using it, which evaluation
seeds each training run meets, and a coupling as a column of its own."""
from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest

from pipeline.analysis.demo_report import cell_stats, headline, se_with_runs
from pipeline.analysis.tables import cells, load, source_base, source_label
from pipeline.settings import BUDGETS, select_models
from stages.demo import eval_seeds_of


def _episodes(column: tuple[str, str], k: int, run_successes: list[int], m: int) -> list[dict]:
    """m episodes per training run, the first `s` of run r successes."""
    method, kind = column
    return [{"task": "adroit-door", "method": method, "source_kind": kind, "interpolant": "power3" * (method == "bridger"),
             "steps": k, "eval": f"{method}-{kind}-run{r}", "seed": r, "success": e < s, "subtasks": 0,
             "metric": "success"}
            for r, s in enumerate(run_successes) for e in range(m)]


def test_se_is_the_binomial_one_plus_the_spread_between_runs():
    """Three runs of 20 episodes: 2, 10, 18 successes (rate 0.5 pooled). The between-run sample
    variance s² = 0.16 exceeds the episodes' p(1 − p)/m = 0.0125, so SE = s/sqrt(3); runs that
    agree (10, 10, 10) leave the binomial SE sqrt(0.25/60)."""
    spread = cell_stats(pl.DataFrame(_episodes(("ddim", "gaussian"), 1, [2, 10, 18], 20)))[0]
    assert spread["runs"] == 3 and spread["run_rates"] == [0.1, 0.5, 0.9]
    assert spread["run_evals"] == ["ddim-gaussian-run0", "ddim-gaussian-run1", "ddim-gaussian-run2"]
    assert spread["se_binomial"] == pytest.approx(math.sqrt(0.25 / 60))
    assert spread["se_runs"] == pytest.approx(math.sqrt(0.16 / 3))
    assert spread["se"] == pytest.approx(math.sqrt(0.16 / 3))
    # the closed form: binomial variance + max(0, s² − p(1 − p)/m)/R
    assert spread["se"] ** 2 == pytest.approx(0.25 / 60 + max(0.0, 0.16 - 0.25 / 20) / 3)
    agree = cell_stats(pl.DataFrame(_episodes(("ddim", "gaussian"), 1, [10, 10, 10], 20)))[0]
    assert agree["se_runs"] == 0.0 and agree["se"] == pytest.approx(math.sqrt(0.25 / 60))
    one = cell_stats(pl.DataFrame(_episodes(("ddim", "gaussian"), 1, [10], 60)))[0]
    assert one["runs"] == 1 and one["se_runs"] is None and one["se"] == one["se_binomial"]
    assert se_with_runs(0.05, None) == 0.05 and se_with_runs(0.05, 0.2) == 0.2 and se_with_runs(0.05, 0.01) == 0.05


def test_beat_needs_more_than_two_standard_errors_with_the_runs_spread():
    """BRIDGeR 42/60 against DDIM 26/60 is beyond two binomial standard errors of the
    difference (0.27 > 2 × 0.088); when BRIDGeR's runs disagree (2, 20, 20 of 20) the spread
    between them widens its SE to 0.20 and the same totals are no longer a win."""
    ddim = _episodes(("ddim", "gaussian"), 1, [9, 8, 9], 20)
    steady = cell_stats(pl.DataFrame(ddim + _episodes(("bridger", "cvae"), 1, [14, 14, 14], 20)))
    _, rows = headline(steady, (1,))
    assert rows[0]["beat"] and rows[0]["counts"] == "42/60 vs 26/60"
    assert rows[0]["se_diff"] == pytest.approx(math.sqrt(0.7 * 0.3 / 60 + (26 / 60) * (34 / 60) / 60))
    unsteady = cell_stats(pl.DataFrame(ddim + _episodes(("bridger", "cvae"), 1, [2, 20, 20], 20)))
    sentence, rows = headline(unsteady, (1,))
    assert rows[0]["counts"] == "42/60 vs 26/60" and not rows[0]["beat"] and not rows[0]["lost"]
    assert rows[0]["se_diff"] > 0.2 and "3 training runs" in sentence and "spread between its runs" in sentence


@pytest.mark.parametrize("train_seeds, expect", [
    ((0, 1, 2), [(0,), (1,), (2,)]),         # the demo: run i meets evaluation seed i
    ((5, 7, 9), [(0,), (1,), (2,)]),         # by position, not by value
    ((0, 1), [(0, 2), (1,)]),                 # every second one
    ((0,), [(0, 1, 2)]),                      # one run: all of them
    ((0, 1, 2, 3), [(0, 1, 2)] * 4),          # more runs than seeds: every run all of them
])
def test_eval_seeds_split_among_training_runs(train_seeds, expect):
    got = [eval_seeds_of((0, 1, 2), train_seeds, ts) for ts in train_seeds]
    assert got == expect
    if len(train_seeds) <= 3:   # together they cover each evaluation seed once
        assert sorted(s for seeds in got for s in seeds) == [0, 1, 2]


def test_default_demo_budget_has_three_training_seeds_of_the_headline_columns():
    b = BUDGETS["door-scripted"]["default"]
    assert b.train_seeds == (0, 1, 2) and len(b.seeds) == 3
    assert [m.key for m in select_models("door-scripted", "adroit-door", None, b.models)] == \
        ["bridger-power-cvae-noise1", "ddim"]
    # --models still reaches every column, the couplings included
    keys = ("bridger-power-gaussian", "bridger-power-cvae-noise1-posterior", "bridger-power-cvae-noise1-ot")
    got = select_models("door-scripted", "adroit-door", keys, b.models)
    assert [m.key for m in got] == list(keys[:1]) + list(keys[1:]) and got[1].coupling == "posterior"


def test_a_coupling_is_a_column_of_its_own_with_its_sources_k0(tmp_path):
    """Two evaluations of BRIDGeR from the same source, one trained with --coupling posterior,
    and the bare source: load() keeps them apart ("cvae+noise=1+posterior"), labels the
    coupling, and both columns get the bare source's K = 0."""
    def write(name, method, source, coupling, k, success):
        folder = tmp_path / name
        folder.mkdir()
        pl.DataFrame({"task": ["adroit-door"] * 4, "method": [method] * 4, "source": [source] * 4,
                      "interpolant": ["power3" if method == "bridger" else ""] * 4, "coupling": [coupling] * 4,
                      "steps": [k] * 4, "seed": [0] * 4, "episode": list(range(4)),
                      "success": success}).write_parquet(folder / "episodes.parquet")
        return folder
    src = "cvae:c+noise=1"
    folders = [write("indep", "bridger", src, "independent", 1, [True, False, False, False]),
               write("post", "bridger", src, "posterior", 1, [True, True, True, False]),
               write("bare", "source", src, "", 0, [True, True, False, False])]
    df, _ = load(folders)
    assert sorted(df["source_kind"].unique().to_list()) == ["cvae+noise=1", "cvae+noise=1+posterior"]
    assert source_base("cvae+noise=1+posterior") == "cvae+noise=1"
    assert source_label("cvae+noise=1+posterior") == "CVAE + noise 1, posterior coupling"
    c = {(r["source_kind"], r["steps"]): r["mean"] for r in cells(df).iter_rows(named=True)}
    assert c[("cvae+noise=1", 1)] == 0.25 and c[("cvae+noise=1+posterior", 1)] == 0.75
    from pipeline.analysis.tables import task_grid
    columns, _, grid = task_grid(cells(df), "adroit-door")
    assert {col[1] for col in columns} == {"cvae+noise=1", "cvae+noise=1+posterior"}
    assert all(grid[(col, 0)][0] == 0.5 for col in columns)
