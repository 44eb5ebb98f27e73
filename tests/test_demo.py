"""`bridger demo --budget tiny` end to end from the CLI: every stage runs, the report's table
holds a number in every method x K cell, each equal to the success rate computed from that
run's episodes.parquet files, and a second run skips every stage."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cli.app import load_commands

CELL = re.compile(r"^(\d+\.\d\d) ± (\d+\.\d\d)$")


def _table(md: str) -> tuple[list[str], dict[tuple[str, int], tuple[float, float]]]:
    """The first markdown table of `md`: its column labels and {(label, K): (mean, std)}."""
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    header = [c.strip() for c in rows[0].strip("|").split("|")]
    assert header[0] == "K"
    labels, cells = header[1:], {}
    for line in rows[1:]:
        parts = [c.strip() for c in line.strip("|").split("|")]
        if not parts[0].startswith("k="):
            break
        k = int(parts[0][2:])
        for label, text in zip(labels, parts[1:]):
            if text == "-":          # a bare source's column holds only K = 0
                continue
            m = CELL.match(text)
            assert m, f"cell {label} K={k} is {text!r}, not a number"
            cells[(label, k)] = (float(m.group(1)), float(m.group(2)))
    return labels, cells


def _label(method: str, source: str, interpolant: str) -> str:
    from pipeline.analysis.tables import column_label

    return column_label((method, source, interpolant))


def _expected(eval_folders: list[Path]) -> dict[tuple[str, int], float]:
    """(column label, K) -> mean over seeds of the per-seed success rate, from episodes.parquet;
    a bare source's K = 0 goes to every column built on that source, or to a column of its own."""
    from pipeline.sources.ref import source_kind

    df = pl.concat([pl.read_parquet(f / "episodes.parquet") for f in eval_folders])
    kind = {r: source_kind(r) for r in df["source"].unique().to_list()}
    df = df.with_columns(pl.col("source").replace_strict(kind, return_dtype=pl.Utf8).alias("kind"))
    per_seed = df.group_by(["method", "kind", "interpolant", "steps", "seed"]).agg(
        pl.col("success").cast(pl.Float64).mean().alias("s"))
    cells = per_seed.group_by(["method", "kind", "interpolant", "steps"]).agg(pl.col("s").mean())
    result, bare, built_on = {}, {}, {}
    for r in cells.iter_rows(named=True):
        if r["method"] == "source":
            bare[r["kind"]] = r["s"]
        else:
            label = _label(r["method"], r["kind"], r["interpolant"])
            result[(label, r["steps"])] = r["s"]
            built_on.setdefault(r["kind"], set()).add(label)
    for src, value in bare.items():
        for label in built_on.get(src) or {_label("source", src, "")}:
            result[(label, 0)] = value
    return result


@pytest.mark.slow
@pytest.mark.parametrize("relative", [False, True], ids=["absolute-dirs", "relative-dirs"])
def test_tiny_demo_end_to_end_then_skipped(workdirs, monkeypatch, relative):
    _, runs = workdirs
    if relative:  # the default: BRIDGER_RUNS=runs, BRIDGER_DATASETS=datasets, relative to the cwd
        monkeypatch.chdir(runs.parent)
        monkeypatch.setenv("BRIDGER_RUNS", "runs")
        monkeypatch.setenv("BRIDGER_DATASETS", "datasets")
    app = load_commands()
    runner = CliRunner()
    out = runs / "demo"
    first = runner.invoke(app, ["demo", "--budget", "tiny", "--out", str(out)])
    assert first.exit_code == 0, first.output
    assert "0 of" in first.output and "stages skipped" in first.output
    report, table = out / "report.md", out / "report" / "table.md"
    for path in (report, table, out / "report" / "success_vs_steps.png", out / "stats.json", out / "timing.json"):
        assert path.is_file(), path
    rrd = Path(json.loads((out / "timing.json").read_text())["rerun"])
    assert str(rrd) in first.output
    assert rrd.is_file() and rrd.stat().st_size > 0

    manifest = json.loads((out / "manifest.json").read_text())
    evals = [Path(v["path"]).parent for v in manifest["inputs"].values()]
    want = _expected(evals)
    labels, cells = _table(table.read_text())
    models = {"BRIDGeR / CVAE + noise 1 / Power3", "BRIDGeR / Heuristic + noise 1 / Power3",
              "BRIDGeR / Gaussian / Power3", "DDIM"}
    bare = {"Source / CVAE", "Source / Heuristic"}      # the plain sources the spread ones come from: K = 0 only
    assert set(labels) == models | bare
    assert set(cells) == {(label, k) for label in models for k in (0, 1, 2)} | {(label, 0) for label in bare}
    assert set(cells) == set(want)
    for key, (mean, _std) in cells.items():
        assert mean == pytest.approx(round(want[key], 2), abs=0.005), key
    assert _table(report.read_text())[1] == cells      # report.md opens with the same table
    text = report.read_text()
    assert "BRIDGeR vs DDIM at K ≤ 5" in text and "SE(binomial)" in text
    stats = json.loads((out / "stats.json").read_text())
    for cell in stats["cells"]:
        assert cell["se_binomial"] == pytest.approx(np.sqrt(cell["rate"] * (1 - cell["rate"]) / cell["episodes"]))

    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("manifest.json")}
    second = runner.invoke(app, ["demo", "--budget", "tiny", "--out", str(out)])
    assert second.exit_code == 0, second.output
    assert "all of them" in second.output, second.output
    assert {p: p.stat().st_mtime_ns for p in runs.rglob("manifest.json")} == stamps


def _tables(md: str) -> dict[str, list[str]]:
    """{task heading: column labels} of every '## TASK (...)' table in a report's table.md."""
    out, task = {}, None
    for line in md.splitlines():
        if line.startswith("## "):
            task = line[3:].split(" (")[0]
        elif line.startswith("| K |") and task:
            out[task] = [c.strip() for c in line.strip("|").split("|")][1:]
    return out


@pytest.mark.slow
def test_tiny_adroit_expert_demo_covers_each_task(shared_data, workdirs):
    """`--setting adroit-expert`: DAPG expert rollouts per task; the heuristic only where one exists."""
    _, runs = workdirs
    app = load_commands()
    out = runs / "expert"
    res = CliRunner().invoke(app, ["demo", "--setting", "adroit-expert", "--budget", "tiny", "--policies",
                                   str(shared_data / "adroit" / "dapg_policies"), "--tasks",
                                   "adroit-door,adroit-pen", "--out", str(out)])
    assert res.exit_code == 0, res.output
    tables = _tables((out / "report" / "table.md").read_text())
    assert set(tables) == {"adroit-door", "adroit-pen"}
    assert "BRIDGeR / Heuristic / Power3" in tables["adroit-door"]
    assert "BRIDGeR / Heuristic / Power3" not in tables["adroit-pen"]
    for labels in tables.values():
        assert {"BRIDGeR / CVAE / Power3", "BRIDGeR / CVAE / Linear", "Residual / CVAE", "DDIM"} <= set(labels)
    stats = json.loads((out / "stats.json").read_text())
    assert {c["task"] for c in stats["cells"]} == {"adroit-door", "adroit-pen"}
    for task in ("door", "pen"):
        meta = json.loads((runs.parent / "datasets" / f"demo-adroit-expert-tiny-{task}" / "meta.json").read_text())
        assert meta["num_episodes"] == 2 and meta["provenance"]["policy"].endswith(f"{task}-v0.pickle")


@pytest.mark.parametrize("args, message", [
    (["--setting", "adroit-expert"], "--policies"),
    (["--setting", "adroit-expert", "--policies", "/nonexistent"], "no such folder"),
    (["--setting", "adroit-expert", "--policies", ".", "--tasks", "kitchen"], "--tasks"),
])
def test_adroit_expert_bad_input_exits_2(workdirs, args, message):
    res = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", *args])
    assert res.exit_code == 2, res.output
    assert message in res.output


@pytest.mark.slow
def test_tiny_demo_gives_the_same_numbers_one_or_two_at_a_time(tmp_path, monkeypatch):
    """The trainings and evaluations are seeded functions of their configs, so running them
    two at a time in worker processes (pipeline/parallel.py) changes no number."""
    stats = {}
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        monkeypatch.setenv("BRIDGER_RUNS", str(root / "runs"))
        monkeypatch.setenv("BRIDGER_DATASETS", str(root / "datasets"))
        res = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", "--workers", str(workers),
                                                   "--out", str(root / "demo")])
        assert res.exit_code == 0, res.output
        stats[workers] = json.loads((root / "demo" / "stats.json").read_text())
    assert stats[1] == stats[2]                    # the whole stats.json (timings are in timing.json)


def _episodes(runs: Path) -> dict[str, list]:
    """Every evaluation's episodes (run name -> rows without timings), to compare runs exactly."""
    out = {}
    for f in sorted(runs.rglob("episodes.parquet")):
        df = pl.read_parquet(f).drop("time_per_chunk_ms")
        out[str(f.relative_to(runs))] = df.rows()
    return out


@pytest.mark.slow
def test_tiny_demo_on_ray_equals_local_and_then_skips(tmp_path, monkeypatch):
    """`--executor ray` (a local Ray with 2 CPUs) runs the trainings and evaluations as Ray
    tasks: every episode equals the local executor's, the report's numbers too, and a second
    Ray run skips every stage (the manifests are the truth, whichever executor wrote them)."""
    pytest.importorskip("ray", reason="the optional extra .[ray] (make install installs it)")
    import ray
    from pipeline.parallel import ray_init
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    runs, stats = {}, {}
    for executor in ("local", "ray"):
        root = tmp_path / executor
        monkeypatch.setenv("BRIDGER_RUNS", str(root / "runs"))
        monkeypatch.setenv("BRIDGER_DATASETS", str(root / "datasets"))
        if executor == "ray":
            ray_init()          # started here with this test's environment; the tasks get it too
        try:
            res = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", "--executor", executor,
                                                       "--out", str(root / "demo")])
            assert res.exit_code == 0, res.output
            if executor == "ray":
                again = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", "--executor", "ray",
                                                             "--out", str(root / "demo")])
                assert again.exit_code == 0 and "- all of them" in again.output, again.output
        finally:
            if executor == "ray":
                ray.shutdown()
        runs[executor] = _episodes(root / "runs")
        stats[executor] = json.loads((root / "demo" / "stats.json").read_text())
    assert runs["local"] and runs["local"] == runs["ray"]
    assert stats["local"] == stats["ray"]          # the whole stats.json (timings are in timing.json)


def test_unknown_executor_exits_2(workdirs):
    res = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", "--executor", "slurm"])
    assert res.exit_code == 2 and "--executor" in res.output, res.output


@pytest.mark.slow
def test_datasize_trains_on_the_asked_windows_and_reports_beside_the_paper(shared_data, workdirs):
    """`bridger datasize`: each size is a door-human demo run whose CVAE and models trained on
    exactly that many windows; the report has our cell (from that run's stats.json) and the
    paper's number for every column."""
    from pipeline.analysis.datasize_report import PAPER_DOOR_K80
    _, runs = workdirs
    out = runs / "ds"
    res = CliRunner().invoke(load_commands(), ["datasize", "--demos", str(shared_data / "adroit" / "door-v0_demos.pickle"),
                                               "--budget", "tiny", "--sizes", "small", "--steps", "2",
                                               "--train-seeds", "0,1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    for run in ("demo-door-human-tiny-small-cvae", "demo-door-human-tiny-small-ddim",
                "demo-door-human-tiny-small-ddim-t1",          # --train-seeds 0,1: a second run per model
                "demo-door-human-tiny-small-bridger-power-heuristic", "demo-door-human-tiny-small-residual-cvae"):
        manifest = json.loads((runs / run / "manifest.json").read_text())
        assert manifest["config"]["windows"] == 1250 and manifest["figures"]["windows"] == 1250, run
    assert not (runs / "demo-door-human-tiny-small-bridger-linear-cvae").exists()   # only the figure's columns
    data = json.loads((out / "datasize.json").read_text())
    stats = json.loads((runs / "ds-small" / "stats.json").read_text())
    for row in data["rows"]:
        cell = next(c for c in stats["cells"] if (c["method"], c["source"], c["K"]) == (row["method"], row["source"], 2))
        assert row["mean"] == cell["seed_mean"] and row["episodes"] == cell["episodes"] == 4   # 2 runs x 2
        assert (row["rate"], row["se"]) == (cell["rate"], cell["se"]) and row["runs"] == cell["runs"] == 2
        assert (row["paper_mean"], row["paper_std"]) == PAPER_DOOR_K80["small"][(row["method"], row["source"])]
    report = (out / "report.md").read_text()
    assert "(paper 0.14 ± 0.14)" in report and "2 runs]" in report and (out / "datasize.png").stat().st_size > 0
    again = CliRunner().invoke(load_commands(), ["datasize", "--demos", str(shared_data / "adroit" / "door-v0_demos.pickle"),
                                                 "--budget", "tiny", "--sizes", "small", "--steps", "2",
                                                 "--train-seeds", "0,1", "--out", str(out)])
    assert again.exit_code == 0 and "is current, skipped" in again.output


@pytest.mark.parametrize("args, message", [
    (["demo", "--data-size", "huge"], "--data-size"),
    (["demo", "--models", "nope"], "--models"),
    (["demo", "--steps", "0"], "--steps"),
    (["datasize", "--demos", "x", "--sizes", "huge"], "--sizes"),
])
def test_data_size_bad_input_exits_2(workdirs, args, message):
    res = CliRunner().invoke(load_commands(), [*args, "--budget", "tiny"])
    assert res.exit_code == 2, res.output
    assert message in res.output


@pytest.mark.slow
def test_tiny_kitchen_demo_reports_subtasks_beside_the_paper(workdirs):
    """`--setting kitchen`: the scripted Kitchen expert's episodes, the paper's Kitchen columns,
    cells that are the mean number of sub-tasks completed (from the episodes), the paper's
    Kitchen numbers beside them."""
    _, runs = workdirs
    out = runs / "kitchen"
    res = CliRunner().invoke(load_commands(), ["demo", "--setting", "kitchen", "--budget", "tiny", "--out", str(out)])
    assert res.exit_code == 0, res.output
    table = (out / "report" / "table.md").read_text()
    assert "## kitchen (sub-tasks)" in table and "(paper 1.96 ± 0.03)" in table
    labels, cells = _table(re.sub(r" \(paper [^)]*\)", "", table))
    assert set(labels) == {"BRIDGeR / CVAE / Power3", "BRIDGeR / CVAE / Linear", "BRIDGeR / Gaussian / Power3",
                           "Residual / CVAE", "DDIM"}
    ddim = pl.read_parquet(runs / "demo-kitchen-tiny-ddim" / "eval" / "episodes.parquet")
    for k in (5, 20):
        per_seed = ddim.filter(pl.col("steps") == k).group_by("seed").agg(pl.col("subtasks").mean())["subtasks"]
        assert cells[("DDIM", k)][0] == pytest.approx(float(per_seed.mean()), abs=0.005)
    meta = json.loads((runs.parent / "datasets" / "demo-kitchen-tiny" / "meta.json").read_text())
    assert meta["num_episodes"] == 2 and meta["provenance"]["policy"] == "scripted" and meta["task"] == "kitchen"


@pytest.mark.slow
def test_train_seeds_train_each_model_per_seed_and_pool_them(workdirs):
    """--train-seeds 0,1: every model twice (seed 0 under its plain name, seed 1 as -t1, different
    weights); a cell pools both runs: its mean is the mean of the (run, evaluation seed) rates.
    A coupling named by --models trains with it (config.json) and is a column of its own."""
    _, runs = workdirs
    out = runs / "ts"
    res = CliRunner().invoke(load_commands(), ["demo", "--budget", "tiny", "--train-seeds", "0,1", "--out", str(out),
                                               "--models", "bridger-power-cvae-noise1,"
                                               "bridger-power-cvae-noise1-posterior,ddim"])
    assert res.exit_code == 0, res.output
    a, b = (runs / "demo-door-scripted-tiny-ddim", runs / "demo-door-scripted-tiny-ddim-t1")
    assert (a / "model.safetensors").read_bytes() != (b / "model.safetensors").read_bytes()
    stats = json.loads((out / "stats.json").read_text())
    rates = [pl.read_parquet(r / "eval" / "episodes.parquet").filter(pl.col("steps") == 1)
             .group_by("seed").agg(pl.col("success").cast(pl.Float64).mean())["success"].to_list() for r in (a, b)]
    cell = next(c for c in stats["cells"] if c["method"] == "ddim" and c["K"] == 1)
    assert cell["seeds"] == 2 and cell["seed_mean"] == pytest.approx(float(np.mean(sum(rates, []))))
    assert "Training seeds: every model trained with seeds 0, 1" in (out / "report.md").read_text()
    post = runs / "demo-door-scripted-tiny-bridger-power-cvae-noise1-posterior-t1"
    assert json.loads((post / "config.json").read_text())["coupling"] == "posterior"
    assert pl.read_parquet(post / "eval" / "episodes.parquet")["coupling"].unique().to_list() == ["posterior"]
    plain = pl.read_parquet(runs / "demo-door-scripted-tiny-bridger-power-cvae-noise1" / "eval" / "episodes.parquet")
    assert plain["coupling"].unique().to_list() == ["independent"]
    kinds = {c["source"] for c in stats["cells"] if c["method"] == "bridger"}
    assert kinds == {"cvae+noise=1", "cvae+noise=1+posterior"}
    assert all(c["runs"] == 2 for c in stats["cells"] if c["method"] != "source")
    assert "CVAE + noise 1, posterior coupling" in (out / "report" / "table.md").read_text()


def test_run_names_say_which_non_default_options_trained_them():
    """A run's name carries the demo-wide options its method reads where they differ from the
    defaults; with the defaults the names are the plain ones."""
    from stages.demo import DemoConfig, models_of, variant_of
    base = DemoConfig(setting="door-human", budget="tiny")
    models = {m.key: m for m in models_of(base, "adroit-door")}
    bridger, ddim, residual = models["bridger-power-cvae"], models["ddim"], models["residual-cvae"]
    assert {variant_of(base, m) for m in models.values()} == {""}
    dec = DemoConfig(setting="door-human", budget="tiny", velocity="decomposed", gamma_scale=0.3)
    assert variant_of(dec, bridger) == "-velocity-decomposed-gamma-0.3"
    assert variant_of(dec, ddim) == variant_of(dec, residual) == ""         # neither reads them
    eps = DemoConfig(setting="door-human", budget="tiny", prediction="epsilon", sampler="ode")
    assert (variant_of(eps, ddim), variant_of(eps, bridger), variant_of(eps, residual)) == \
        ("-prediction-epsilon", "-sampler-ode", "")


@pytest.mark.slow
def test_a_demo_with_another_velocity_keeps_the_default_runs(workdirs):
    """`--velocity decomposed` trains BRIDGeR into runs of its own; the default demo's BRIDGeR
    run is left as it was (same weights), and DDIM, which does not read the option, is shared
    (skipped as current)."""
    _, runs = workdirs
    base = ["demo", "--budget", "tiny", "--models", "bridger-power-cvae-noise1,ddim"]
    assert CliRunner().invoke(load_commands(), [*base, "--out", str(runs / "a")]).exit_code == 0
    plain = runs / "demo-door-scripted-tiny-bridger-power-cvae-noise1"
    weights = (plain / "model.safetensors").read_bytes()
    res = CliRunner().invoke(load_commands(), [*base, "--velocity", "decomposed", "--out", str(runs / "b")])
    assert res.exit_code == 0, res.output
    assert "demo-door-scripted-tiny-ddim is current, skipped" in res.output
    dec = runs / "demo-door-scripted-tiny-bridger-power-cvae-noise1-velocity-decomposed"
    assert json.loads((dec / "config.json").read_text())["policy"]["velocity"] == "decomposed"
    assert json.loads((plain / "config.json").read_text())["policy"]["velocity"] == "target"
    assert (plain / "model.safetensors").read_bytes() == weights
