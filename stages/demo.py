"""Stage `demo`: the whole pipeline in process, each stage skipped when its manifest is
current; what each setting trains and evaluates is data, in pipeline/settings.py.

    run(DemoConfig(budget="default"))     # -> $BRIDGER_RUNS/demo-door/report.md

  1. data        door-scripted: the embedded scripted expert rolled out in AdroitHandDoor-v1,
                 successful episodes only, reset seeds from COLLECT_SEED on (far from the
                 evaluation's s * 10000 + e); its source files are manifest inputs, so a
                 changed expert means new demonstrations. door-human: the DAPG human demos
                 (stages.ingest). adroit-expert: DAPG expert rollouts per task.
  2. fit-source  the CVAE on them (stages.fit_source).
  3. train       every model of the setting with the same network (stages.train), `workers`
                 at a time in worker processes (pipeline/parallel.py; seeded, so the numbers do
                 not depend on it).
  4. evaluate    every run at each K and the bare sources at K = 0, the same seeds and
                 episodes for all (stages.evaluate); one BRIDGeR run again with a Rerun
                 recording of a few episodes.
  5. report      stages.report's table.md and plot, and report.md / stats.json
                 (pipeline/analysis/demo_report.py): standard errors and the sentence on
                 BRIDGeR from an informative source against DDIM at K <= 5.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from pipeline.analysis import demo_report
from pipeline.analysis.tables import load as load_evaluations
from pipeline.bridge.methods import get_method
from pipeline.envs.registry import get_task
from pipeline.manifest import make_manifest, write_json
from pipeline.settings import (BARE_SOURCES, BUDGETS, EXPERT_TASKS, HEURISTIC_TASKS, SETTING_TASK, SETTINGS, TASK,
                               Budget, Model,
                               data_windows, is_heuristic, select_models, slug, source_ref)
from pipeline.store import output_lock, runs_dir
from pipeline.store import threads as torch_threads
from stages import evaluate as evaluate_stage
from stages import fit_source as fit_stage
from stages import report as report_stage
from stages import train as train_stage
from stages.common import StageError, atomic_dir, check_out, check_train_seeds
from stages.configs import DemoConfig  # the config, light: the CLI reads its defaults
from stages import jobs
from stages.demo_data import expert_policy, make_data
from stages.workflow import Log, Start, Workflow, current
from pipeline.parallel import probe_ray_address


@dataclass
class DemoResult:
    folder: Path
    report: Path                            # report.md
    table: Path
    plot: Path
    rerun: Path
    skipped: dict[str, bool] = field(default_factory=dict)   # stage label -> skipped
    wall_s: float = 0.0


def tasks_of(cfg: DemoConfig) -> tuple[str, ...]:
    if cfg.setting != "adroit-expert":
        return (SETTING_TASK.get(cfg.setting, TASK),)
    bad = [t for t in cfg.tasks if t not in EXPERT_TASKS]
    if bad or not cfg.tasks:
        raise StageError(f"--tasks: {bad[0] if bad else 'none given'}; expected some of {', '.join(EXPERT_TASKS)}")
    return tuple(cfg.tasks)


def budget_of(cfg: DemoConfig) -> Budget:
    if cfg.setting not in SETTINGS:
        raise StageError(f"--setting {cfg.setting!r}: expected one of {', '.join(SETTINGS)}")
    budgets = BUDGETS[cfg.setting]
    if cfg.budget not in budgets:
        raise StageError(f"--budget {cfg.budget!r}: expected one of {', '.join(budgets)} for {cfg.setting}")
    b = budgets[cfg.budget]
    if cfg.steps is not None:
        if not cfg.steps or min(cfg.steps) < 1 or len(set(cfg.steps)) != len(cfg.steps):
            raise StageError(f"--steps {cfg.steps}: expected distinct K >= 1")
        b = replace(b, steps=tuple(cfg.steps))
    return b


def windows_of(cfg: DemoConfig) -> int | None:
    """The number of training windows --data-size asks for (None: all)."""
    return data_windows(cfg.data_size, cfg.setting)


def models_of(cfg: DemoConfig, task: str) -> tuple[Model, ...]:
    return select_models(cfg.setting, task, cfg.models, budget_of(cfg).models)


def train_seeds_of(cfg: DemoConfig) -> tuple[int, ...]:
    return tuple(cfg.train_seeds) if cfg.train_seeds is not None else budget_of(cfg).train_seeds


def eval_seeds_of(seeds: tuple[int, ...], train_seeds: tuple[int, ...], ts: int) -> tuple[int, ...]:
    """The evaluation seeds the run of training seed `ts` meets. With R training seeds and at
    least R evaluation seeds, the i-th run takes every R-th of them from the i-th on (R = 3 and
    seeds 0, 1, 2: run i meets seed i's 20 initial states), so a cell holds the episodes of one
    run's evaluation, the same initial states as with one training seed, and evaluation costs
    what it did; with more training seeds than evaluation seeds every run meets all of them."""
    r = len(train_seeds)
    return tuple(seeds) if r > len(seeds) else tuple(seeds[train_seeds.index(ts)::r])


def data_prefix_of(cfg: DemoConfig) -> str:
    """The dataset's name (shared by every data size)."""
    return f"demo-{cfg.setting}" + ("" if cfg.budget == "default" else f"-{cfg.budget}")


def prefix_of(cfg: DemoConfig) -> str:
    """The prefix of the CVAE's, the models' and the evaluations' names."""
    return data_prefix_of(cfg) + ("" if cfg.data_size is None else f"-{cfg.data_size}")


# the demo-wide options a model's training may read; each method's record says which it does
_TRAINING_OPTIONS = ("sampler", "velocity", "gamma_scale", "eps_scale", "prediction")


def variant_of(cfg: DemoConfig, m: Model) -> str:
    """The suffix of a model's run name for the options it was trained with that differ from
    DemoConfig's defaults ("-velocity-decomposed", "-sampler-ode-gamma-0.3"; "" with the
    defaults, so default runs keep their names). Without it a `--velocity decomposed` demo
    would train into, and replace, the `target` runs of the same name."""
    base = DemoConfig()
    parts = [f"-{k.removesuffix('_scale')}-{getattr(cfg, k):g}" if isinstance(getattr(cfg, k), float)
             else f"-{k}-{getattr(cfg, k)}" for k in _options_read(m) if getattr(cfg, k) != getattr(base, k)]
    return "".join(parts)


def _options_read(m: Model) -> tuple[str, ...]:
    return get_method(m.method).reads


def _trained_options(cfg: DemoConfig, m: Model) -> dict:
    """The five options as the model's training gets them: the demo's where the method reads
    them, the defaults where it does not (so a DDIM run is the same run, and current, under any
    --velocity)."""
    base, read = DemoConfig(), _options_read(m)
    return {k: getattr(cfg if k in read else base, k) for k in _TRAINING_OPTIONS}


def out_folder(cfg: DemoConfig) -> Path:
    if cfg.out:
        return Path(cfg.out)
    base = {"door-scripted": "demo-door", "door-human": "demo-door-human"}.get(cfg.setting, f"demo-{cfg.setting}")
    return runs_dir() / (base + ("" if cfg.budget == "default" else f"-{cfg.budget}")
                         + ("" if cfg.data_size is None else f"-{cfg.data_size}"))


# ---- 2. the CVAE ---------------------------------------------------------------------------------
def fit_cvae(dataset: str, name: str, b: Budget, device: str, threads: int | None, overwrite: bool, log: Log,
             start: Start, windows: int | None = None) -> tuple[Path, bool, dict]:
    cfg = fit_stage.FitSourceConfig(dataset=dataset, out=name, windows=windows, obs_horizon=b.obs_horizon,
                                    pred_horizon=b.pred_horizon, action_horizon=b.action_horizon,
                                    steps=b.cvae_steps, batch_size=b.batch_size,
                                    hidden=b.cvae_hidden, device=device, overwrite=overwrite,
                                    **({"image": b.image} if b.image else {}))
    set_done = start("fitting the CVAE", b.cvae_steps)
    with torch_threads(threads):
        res = fit_stage.run(cfg, progress=lambda step, _row: set_done(step + 1))
    log(f"fit-source: {res.folder} " + ("is current, skipped" if res.skipped else
        f"fitted ({res.figures.get('params', 0):,} parameters, {res.figures.get('wall_s', 0):.0f} s)"))
    return res.folder, res.skipped, res.figures


# ---- 3. training ---------------------------------------------------------------------------------
def train_config(m: Model, dataset: str, cvae_run: str, name: str, b: Budget, cfg: DemoConfig,
                 seed: int = 0) -> train_stage.TrainRunConfig:
    source = m.source_ref(cvae_run)
    return train_stage.TrainRunConfig(
        dataset=dataset, method=m.method, source=source, interpolant=m.interpolant, power=3,
        **_trained_options(cfg, m), net=b.net, image=b.image,
        down_dims=b.down_dims, hidden=b.hidden, depth=b.depth, obs_horizon=b.obs_horizon,
        pred_horizon=b.pred_horizon, action_horizon=b.action_horizon, steps=b.train_steps,
        batch_size=b.batch_size, lr=b.lr, windows=windows_of(cfg), coupling=m.coupling,
        warmup_steps=b.warmup_steps, seed=seed, log_every=max(1, min(10, b.train_steps // 10)),
        checkpoint_every=max(b.train_steps, 1), device=cfg.device, threads=cfg.threads, out=name)


# ---- the run -------------------------------------------------------------------------------------
KIND = "demo"     # the out folder replaces only an earlier demo's (its manifest.json's stage)


def run(cfg: DemoConfig, log: Log | None = None, start: Start | None = None) -> DemoResult:
    """Run the demo; `log(line)` after each stage, `start(description, total)` for progress.
    The out folder's lock is held for the whole run: a second demo on the same out folder
    fails at once instead of collecting into, and reading, the same datasets and runs."""
    out = out_folder(cfg)
    with output_lock(out):
        check_out(out, True, KIND)      # before any work: never onto a dataset or a user's folder
        return _run(cfg, log, start)


def _run(cfg: DemoConfig, log: Log | None, start: Start | None) -> DemoResult:
    t0 = time.perf_counter()
    b = budget_of(cfg)
    prefix = prefix_of(cfg)
    out = out_folder(cfg)
    evals, params, runs_all = [], {}, {}
    metas: dict[str, tuple[dict, Path, dict]] = {}
    common = dict(episodes=b.episodes, seeds=b.seeds, envs=min(b.envs, b.episodes), device=cfg.device,
                  overwrite=cfg.overwrite, replace_stale=True)
    tasks = tasks_of(cfg)
    windows = windows_of(cfg)
    train_seeds = check_train_seeds(train_seeds_of(cfg))
    if cfg.executor == "ray" and os.environ.get("RAY_ADDRESS"):
        probe_ray_address(os.environ["RAY_ADDRESS"])     # an unreachable cluster fails before any work
    flow = Workflow.of(cfg.workers, cfg.threads, cfg.executor, cfg.device, log=log, start=start)
    for task in tasks:
        models_of(cfg, task)
    if cfg.setting == "adroit-expert":
        for task in tasks:               # every policy present before any work starts
            expert_policy(cfg.policies, task)
    for task in tasks:
        per_task = "" if cfg.setting != "adroit-expert" else f"-{task.removeprefix('adroit-')}"
        dprefix, tprefix = data_prefix_of(cfg) + per_task, prefix + per_task
        # 1. data
        t_data = time.perf_counter()
        label, dataset, flow.skipped[label] = make_data(cfg, task, dprefix, b, flow.log, flow.start)
        flow.walls[label] = time.perf_counter() - t_data           # the label is make_data's
        data_meta = json.loads((dataset / "meta.json").read_text())
        # 2. the CVAE
        cvae_name = f"{tprefix}-cvae"
        label = "fit-source" if len(tasks) == 1 else f"fit-source {task}"
        _, flow.skipped[label], cvae_figs = flow.timed(label, fit_cvae, dataset.name, cvae_name, b, cfg.device,
                                                       cfg.threads, cfg.overwrite, flow.log, flow.start, windows)
        metas[task] = (data_meta, dataset, cvae_figs)
        # 3. training, then 4. evaluation: independent stages, `workers` at a time
        runs, trainings = {}, []
        for m in models_of(cfg, task):
            for ts in train_seeds:                 # training seed 0 keeps the run's plain name
                name = m.name(tprefix) + variant_of(cfg, m) + (f"-t{ts}" if ts else "")
                tcfg = train_config(m, dataset.name, cvae_name, name, b, cfg, seed=ts)
                runs[(m, ts)] = runs_dir() / tcfg.out
                trainings.append(flow.job(f"train {name}", jobs.train_job, tcfg))
        flow.run(trainings, "training", current=jobs.is_trained(cfg.overwrite), total=lambda job: job.args[0].steps,
                 skip_line=lambda job: f"train: {runs_dir() / job.args[0].out} is current, skipped",
                 done_line=lambda _job, res: f"train: {res['folder']} ({res['steps']} steps, final loss "
                                             f"{res['loss']:.4f}, {res['wall_s']:.0f} s)")
        for folder in runs.values():
            params[folder.name] = json.loads((folder / "manifest.json").read_text())["figures"]["params"]
        runs_all[task] = runs
        ecfgs = {f"evaluate {folder.name}": evaluate_stage.EvalConfig(
                     target=str(folder), steps=b.steps, **{**common, "seeds": eval_seeds_of(b.seeds, train_seeds, ts)})
                 for (_, ts), folder in runs.items()}
        for src in BARE_SOURCES[cfg.setting]:
            if is_heuristic(src) and task not in HEURISTIC_TASKS:
                continue
            ref = source_ref(src, cvae_name)
            name = f"{tprefix}-eval-{slug(src)}"
            ecfgs[f"evaluate {name}"] = evaluate_stage.EvalConfig(
                target=ref, task=task, dataset=dataset.name, out=name, obs_horizon=b.obs_horizon,
                pred_horizon=b.pred_horizon, action_horizon=b.action_horizon, **common)
        evals += jobs.evaluate_all(flow, ecfgs)
    rerun_k = max([k for k in b.steps if k <= 5] or [min(b.steps)])
    first = runs_all[tasks[0]]
    rerun_run = first[next((key for key in first if get_method(key[0].method).primary), next(iter(first)))]
    rcfg = evaluate_stage.EvalConfig(target=str(rerun_run), steps=(rerun_k,), episodes=b.rerun_episodes,
                                     seeds=(b.seeds[0],), envs=b.rerun_episodes, rerun=True,
                                     # named after the run it records: another --models choice in the
                                     # same runs folder records another run, not a clash at the end
                                     rerun_episodes=b.rerun_episodes, out=f"{Path(rerun_run).name}-rerun",
                                     # the camera too, every 4th step at 128 x 128 (about 15 ms a
                                     # frame in software EGL): a second or two for the whole file
                                     camera=get_task(tasks[0]).view_camera, camera_every=4, camera_size="128x128",
                                     device=cfg.device,
                                     overwrite=cfg.overwrite, replace_stale=True)
    rerun_folder = jobs.evaluate_all(flow.sharing(workers=1, executor="local"), {"evaluate --rerun": rcfg})[0]
    # 5. report
    inputs = {f"eval{i}": f / "episodes.parquet" for i, f in enumerate(evals)}
    config = {**asdict(cfg), "train_seeds": list(train_seeds), "budget_values": asdict(b), "out": str(out)}
    config.pop("overwrite")
    config.pop("workers")          # how many stages ran at once, and where, changes no result
    config.pop("executor")
    result = DemoResult(out, out / "report.md", out / "report" / "table.md", out / "report" / "success_vs_steps.png",
                        rerun_folder / "rollouts.rrd", flow.skipped)
    if current(out, "demo", config, inputs, overwrite=cfg.overwrite, needs=(result.report,)):
        flow.skip("report", f"report: {out} is current, skipped")
        result.wall_s = time.perf_counter() - t0
        return result
    flow.skipped["report"] = False
    with atomic_dir(out, overwrite=True, kinds=KIND) as tmp:
        report_stage.run(report_stage.ReportConfig(inputs=tuple(str(f) for f in evals), out=str(tmp / "report")))
        df, _ = load_evaluations(evals)
        stats = demo_report.cell_stats(df)
        table_md = (tmp / "report" / "table.md").read_text()
        wall = time.perf_counter() - t0
        facts = demo_report.facts(cfg, b, metas, params, flow.walls, flow.skipped, wall, rerun_run, rerun_k,
                       rerun_folder / "rollouts.rrd")
        sentence = demo_report.write_report(tmp, cfg, b, df, stats, table_md, facts)
        write_json(tmp / "manifest.json", make_manifest("demo", config, inputs=inputs, wall_s=wall,
                                                        figures={"headline": sentence, "params": params,
                                                                 "stage_wall_s": flow.walls, "skipped": flow.skipped}))
    flow.log(f"report: {out / 'report.md'}")
    result.wall_s = time.perf_counter() - t0
    return result


