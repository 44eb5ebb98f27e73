"""Stage `demo`: the whole pipeline on Adroit Door, in process, each stage skipped when its
manifest is current.

    run(DemoConfig(budget="default"))     # -> $BRIDGER_RUNS/demo-door/report.md

Setting "door-scripted" (the default; nothing is downloaded):
  1. collect   the embedded scripted expert (pipeline/sources/scripted.py) rolled out in
               AdroitHandDoor-v1 -> $BRIDGER_DATASETS/demo-door-scripted[-BUDGET]. Only
               successful episodes are recorded (the expert fails on some seeds; a failed
               episode is not a demonstration): episodes are tried with reset seeds
               COLLECT_SEED + 0, 1, 2, ... until `demos` successes are kept or
               `max_tries_factor * demos` were tried. The reset seeds are far from the
               evaluation's (seed * 10000 + e, e < 10000), so no demonstration starts where
               an evaluation episode does. The expert's own source files are inputs of the
               manifest: when the expert changes, the demonstrations are collected again.
  2. fit-source  the CVAE on those demonstrations (stages.fit_source).
  3. train     BRIDGeR from the CVAE, the door heuristic and the Gaussian (power-3
               interpolant, γ scale d = 0.03, ε scale c = 1, the probability-flow ODE
               sampler), and DDIM, all with the same network (stages.train): the budget's
               `net` (the scripted default: a residual MLP, which trains ~5x faster per step
               on a CPU than a U-Net of the same size; door-human: the U-Net).
  4. evaluate  every run at each K, and the bare sources (CVAE, heuristic, Gaussian) at
               K = 0, over the same seeds and episodes (stages.evaluate); one BRIDGeR run again
               with a Rerun recording of a few episodes.
  5. report    stages.report's table.md and success_vs_steps.png, and this stage's
               report.md: the table, the plot, per-cell standard errors (over seeds and
               binomial over episodes) and a sentence on BRIDGeR from an informative source
               against DDIM at K <= 5.

Setting "door-human": the same on the 25 DAPG human demonstrations (ingested with
stages.ingest from `demos`), with the paper's Table I columns: BRIDGeR power-3 and linear
from CVAE, heuristic and Gaussian, the residual policy on CVAE and heuristic, and DDIM,
at K in {5, 20, 80}; stages.report puts the paper's numbers beside ours.

Why the ODE: on the 2D study the probability-flow ODE is far better than the SDE at K <= 5;
the SDE with ε(t) = c(1−t) adds noise of variance 2cΔt per step, which a few large steps
cannot take back out. ε's scale is recorded but does not enter the ODE.
"""
from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl

from pipeline.bridge.ddim import DDIMConfig
from pipeline.bridge.policy import PolicyConfig
from stages import evaluate as evaluate_stage
from stages import fit_source as fit_stage
from stages import ingest as ingest_stage
from stages import report as report_stage
from stages import train as train_stage
from stages.parallel import Job, default_workers, run_jobs
from stages.common import (StageError, atomic_dir, datasets_dir, make_manifest, manifest_is_current, out_path,
                           runs_dir, source_inputs, write_json)

TASK = "adroit-door"
SETTINGS = ("door-scripted", "door-human", "adroit-expert")
EXPERT_TASKS = ("adroit-door", "adroit-hammer", "adroit-pen", "adroit-relocate")
HEURISTIC_TASKS = ("adroit-door", "adroit-hammer")   # pipeline/sources/heuristic.py
COLLECT_SEED = 1_000_000           # reset seed of the first demonstration episode
EXPERT_FILES = ("pipeline/sources/scripted.py", "pipeline/sources/_adroit.py")
REPO = Path(__file__).resolve().parent.parent

# (description, total) -> set_done(n): how a stage shows progress
Start = Callable[[str, "int | None"], Callable[[int], None]]
Log = Callable[[str], None]


@dataclass(frozen=True)
class Budget:
    """How much of everything one demo run does."""

    demos: int                              # scripted: successful episodes recorded
    cvae_steps: int
    train_steps: int
    batch_size: int
    warmup_steps: int
    steps: tuple[int, ...]                  # K evaluated
    episodes: int                           # per seed
    seeds: tuple[int, ...]
    envs: int
    down_dims: tuple[int, ...] = (32, 64, 128)   # net "unet"
    net: str = "unet"                       # unet | mlp (the same net for every method)
    hidden: int = 512                       # net "mlp": width
    depth: int = 3                          # net "mlp": residual blocks
    obs_horizon: int = 2                    # the window of every model and bare source
    pred_horizon: int = 16
    action_horizon: int = 8
    cvae_hidden: int = 256
    lr: float = 1e-3
    rerun_episodes: int = 2
    max_tries_factor: int = 3


# The default network and budget for every setting (README, "Baselines that train"): a
# residual MLP of width 128 and 3 blocks trained 30,000 steps of 64 windows. On the scripted
# door data the learners were limited by optimizer steps, not width: width 512 at 5,000
# steps took longer than width 128 at 30,000 and succeeded about half as often.
DEFAULT_NET = dict(net="mlp", hidden=128, depth=3, train_steps=30000, batch_size=64, warmup_steps=200)
DEFAULT_SCRIPTED = Budget(demos=100, cvae_steps=6000, steps=(1, 2, 5, 10), episodes=20, seeds=(0, 1, 2), envs=20,
                          **DEFAULT_NET)

BUDGETS: dict[str, dict[str, Budget]] = {
    "door-scripted": {
        "tiny": Budget(demos=3, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(1, 2),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1, net="mlp", hidden=64),
        "default": DEFAULT_SCRIPTED,
    },
    # adroit-expert: `demos` DAPG expert rollouts per task (the policy's own action noise)
    "adroit-expert": {
        "tiny": Budget(demos=2, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(5, 20),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1, net="mlp", hidden=64),
        "default": Budget(demos=25, cvae_steps=3000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          **DEFAULT_NET),
        "paper": Budget(demos=25, cvae_steps=10000, train_steps=50000, batch_size=256, warmup_steps=500,
                        steps=(5, 20, 80), episodes=100, seeds=(0, 1, 2), envs=25, down_dims=(256, 512, 1024),
                        cvae_hidden=1024, lr=1e-4),
    },
    "door-human": {
        "tiny": Budget(demos=0, cvae_steps=20, train_steps=20, batch_size=32, warmup_steps=5, steps=(5, 20),
                       episodes=2, seeds=(0,), envs=2, rerun_episodes=1),
        # the scripted default's network and steps, K = 5, 20, 80
        "default": Budget(demos=0, cvae_steps=6000, steps=(5, 20, 80), episodes=20, seeds=(0, 1, 2), envs=20,
                          **DEFAULT_NET),
        # the paper's scale: its U-Net widths and batch, 3 seeds x 100 episodes (hours on a CPU)
        "paper": Budget(demos=0, cvae_steps=10000, train_steps=50000, batch_size=256, warmup_steps=500,
                        steps=(5, 20, 80), episodes=100, seeds=(0, 1, 2), envs=25, down_dims=(256, 512, 1024),
                        cvae_hidden=1024, lr=1e-4),
    },
}


@dataclass(frozen=True)
class Model:
    """One trained column of the table."""

    method: str                             # bridger | residual | ddim
    source: str | None                      # cvae | heuristic | gaussian [+noise=S] | None (ddim)
    interpolant: str = "power"              # bridger: power (m = 3) | linear

    def name(self, prefix: str) -> str:
        if self.method == "ddim":
            return f"{prefix}-ddim"
        interp = f"-{self.interpolant}" if self.method == "bridger" else ""
        return f"{prefix}-{self.method}{interp}-{slug(self.source)}"

    def source_ref(self, cvae_run: str) -> str | None:
        """The source ref the model trains from: "cvae" names the setting's CVAE run."""
        return None if self.source is None else source_ref(self.source, cvae_run)


def source_ref(source: str, cvae_run: str) -> str:
    """"cvae+noise=1" -> "cvae:RUN+noise=1"; other sources are refs already."""
    base, plus, suffix = source.partition("+")
    return (f"cvae:{cvae_run}" if base == "cvae" else base) + plus + suffix


def slug(source: str) -> str:
    """A source for run and folder names: "heuristic+noise=1" -> "heuristic-noise1"."""
    return source.replace("+", "-").replace("=", "")


# The scripted door demonstrations are multi-modal (two grasp modes, random timing), and a
# deterministic source (the heuristic) or a near-deterministic one (the CVAE) carries no
# spread for BRIDGeR's deterministic transport to turn into the target's modes: trained from
# the plain sources, BRIDGeR stayed at 0.20-0.27 success while DDIM reached 0.68; from the
# same sources with N(0, 1) noise added it reached 0.47-0.60 (README, "Main job").
SPREAD = "+noise=1"


MODELS = {
    "door-scripted": (Model("bridger", "cvae" + SPREAD), Model("bridger", "heuristic" + SPREAD),
                      Model("bridger", "gaussian"), Model("ddim", None)),
    "door-human": (Model("bridger", "cvae"), Model("bridger", "heuristic"), Model("bridger", "gaussian"),
                   Model("bridger", "cvae", "linear"), Model("bridger", "heuristic", "linear"),
                   Model("bridger", "gaussian", "linear"), Model("residual", "cvae"),
                   Model("residual", "heuristic"), Model("ddim", None)),
    "adroit-expert": (Model("bridger", "cvae"), Model("bridger", "heuristic"), Model("bridger", "gaussian"),
                      Model("bridger", "cvae", "linear"), Model("residual", "cvae"), Model("ddim", None)),
}
BARE_SOURCES = {setting: ("cvae", "heuristic", "gaussian") for setting in SETTINGS}
BARE_SOURCES["door-scripted"] += ("cvae" + SPREAD, "heuristic" + SPREAD)


@dataclass
class DemoConfig:
    out: str | None = None                  # default: $BRIDGER_RUNS/demo-door[-human][-BUDGET]
    budget: str = "default"
    setting: str = "door-scripted"
    demos: str | None = None                # door-human: the DAPG demonstrations pickle
    policies: str | None = None             # adroit-expert: folder of the DAPG policies (door-v0.pickle, ...)
    tasks: tuple[str, ...] = EXPERT_TASKS   # adroit-expert: which of them
    sampler: str = PolicyConfig.sampler     # BRIDGeR's sampler (jump | ode | sde | heun | published)
    velocity: str = PolicyConfig.velocity   # what BRIDGeR's network predicts (target | decomposed | ...)
    prediction: str = DDIMConfig().prediction   # what DDIM's network predicts (sample | epsilon | v)
    gamma_scale: float = 0.03
    eps_scale: float = 1.0
    device: str = "auto"
    # torch CPU threads for training (evaluation uses 1). 1 by default: on a machine that
    # other jobs load, 2-thread OpenMP barriers made a 20-step training ~50x slower.
    threads: int | None = 1
    # independent stages (the trainings, the evaluations) run side by side, this many at a
    # time, each with `threads` torch threads (None: one per core)
    workers: int | None = None
    overwrite: bool = False


@dataclass
class DemoResult:
    folder: Path
    report: Path                            # report.md
    table: Path
    plot: Path
    rerun: Path
    skipped: dict[str, bool] = field(default_factory=dict)   # stage label -> skipped
    wall_s: float = 0.0


def _quiet_start(_desc, _total):
    return lambda _n: None


def tasks_of(cfg: DemoConfig) -> tuple[str, ...]:
    if cfg.setting != "adroit-expert":
        return (TASK,)
    bad = [t for t in cfg.tasks if t not in EXPERT_TASKS]
    if bad or not cfg.tasks:
        raise StageError(f"--tasks: {bad[0] if bad else 'none given'}; expected some of {', '.join(EXPERT_TASKS)}")
    return tuple(cfg.tasks)


def models_for(setting: str, task: str) -> tuple["Model", ...]:
    """The setting's columns, less the heuristic where the task has none."""
    return tuple(m for m in MODELS[setting] if not _is_heuristic(m.source) or task in HEURISTIC_TASKS)


def _is_heuristic(source: str | None) -> bool:
    return source is not None and source.partition("+")[0] == "heuristic"


def budget_of(cfg: DemoConfig) -> Budget:
    if cfg.setting not in SETTINGS:
        raise StageError(f"--setting {cfg.setting!r}: expected one of {', '.join(SETTINGS)}")
    budgets = BUDGETS[cfg.setting]
    if cfg.budget not in budgets:
        raise StageError(f"--budget {cfg.budget!r}: expected one of {', '.join(budgets)} for {cfg.setting}")
    return budgets[cfg.budget]


def prefix_of(cfg: DemoConfig) -> str:
    return f"demo-{cfg.setting}" + ("" if cfg.budget == "default" else f"-{cfg.budget}")


def out_folder(cfg: DemoConfig) -> Path:
    if cfg.out:
        return Path(cfg.out)
    base = {"door-scripted": "demo-door", "door-human": "demo-door-human"}.get(cfg.setting, f"demo-{cfg.setting}")
    return runs_dir() / (base + ("" if cfg.budget == "default" else f"-{cfg.budget}"))


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's intra-op CPU threads set to `n` (None: left as they are) for the block."""
    import torch  # noqa: PLC0415

    previous = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


# ---- 1. demonstrations ---------------------------------------------------------------------------
def collect_scripted(name: str, b: Budget, overwrite: bool, log: Log, start: Start) -> tuple[Path, bool]:
    """The scripted expert's successful episodes as dataset `name`; (folder, skipped)."""
    from pipeline.data.collect import rollout_episode  # noqa: PLC0415
    from pipeline.data.dataset import build_meta, write_dataset  # noqa: PLC0415
    from pipeline.data.steps import Steps  # noqa: PLC0415
    from pipeline.envs.registry import get_task  # noqa: PLC0415
    from pipeline.sources.scripted import ScriptedDoorExpert  # noqa: PLC0415

    final = datasets_dir() / name
    config = {"task": TASK, "expert": "scripted-door", "demos": b.demos, "first_seed": COLLECT_SEED,
              "max_tries": b.max_tries_factor * b.demos, "action_noise": 0.0, "record": "successful episodes"}
    inputs = {Path(f).name: REPO / f for f in EXPERT_FILES}
    if not overwrite and manifest_is_current(final, "collect-scripted", config, inputs):
        log(f"collect: {final} is current, skipped")
        return final, True
    t0 = time.perf_counter()
    task = get_task(TASK)
    expert = ScriptedDoorExpert(seed=0)
    policy = expert.policy()
    env = task.make(COLLECT_SEED)
    rng = np.random.default_rng(COLLECT_SEED)
    sigma = np.zeros(task.action_dim)
    kept, tried = [], 0
    advance = start("collecting demos", b.demos)
    try:
        while len(kept) < b.demos and tried < config["max_tries"]:
            ep = rollout_episode(env, task, policy, sigma, rng, COLLECT_SEED + tried)
            tried += 1
            if ep.success.any():
                kept.append(ep)
                advance(len(kept))
    finally:
        env.close()
    if len(kept) < b.demos:
        raise StageError(f"collect: the scripted expert opened the door in only {len(kept)} of {tried} "
                         f"episodes; {b.demos} demonstrations were asked for")
    steps = Steps.from_episodes(kept, task.fps, where=f"scripted expert on {task.env_id}")
    prov = {"source": "rollout", "policy": "scripted-door (pipeline/sources/scripted.py)", "task": TASK,
            "env_id": task.env_id, "first_seed": COLLECT_SEED, "episodes_tried": tried,
            "episodes_kept": len(kept), "kept": "successful episodes only", "action_noise": 0.0,
            "license": "generated here by the project's scripted expert"}
    meta = build_meta(steps, name, task.fps, prov, env_id=task.env_id, task=TASK, success_labels=True)
    with atomic_dir(final, overwrite=True) as tmp:
        write_dataset(tmp, steps, meta)
        write_json(tmp / "manifest.json", make_manifest(
            "collect-scripted", config, inputs=inputs, wall_s=time.perf_counter() - t0,
            figures={"episodes_tried": tried, "episodes_kept": len(kept), "expert_success": len(kept) / tried,
                     "num_steps": len(steps)}))
    log(f"collect: {len(kept)} successful of {tried} expert episodes -> {final} "
        f"({time.perf_counter() - t0:.0f} s)")
    return final, False


def ingest_human(name: str, demos: str | None, overwrite: bool, log: Log, start: Start) -> tuple[Path, bool]:
    if not demos:
        raise StageError("--demos: the door-human setting needs the DAPG demonstrations pickle "
                         "(e.g. ../shared/data/adroit/door-v0_demos.pickle)")
    path = Path(demos)
    if not path.is_file():
        raise StageError(f"--demos {demos}: no such file")
    cfg = ingest_stage.IngestConfig(source=f"dapg:{path}", name=name, task=TASK)
    return _ingest(cfg, {"source": path.resolve()}, str(path), overwrite, log, start)


def _ingest(cfg: "ingest_stage.IngestConfig", inputs: dict, what: str, overwrite: bool, log: Log,
            start: Start) -> tuple[Path, bool]:
    """stages.ingest of `cfg` (always replacing), skipped when its manifest is current."""
    final = datasets_dir() / cfg.name
    for variant in (cfg, replace(cfg, overwrite=True)):
        if not overwrite and manifest_is_current(final, "ingest", asdict(variant), inputs):
            log(f"ingest: {final} is current, skipped")
            return final, True
    t0 = time.perf_counter()
    folder = ingest_stage.run(replace(cfg, overwrite=True), progress=lambda d, t: _counter(start(d, t)))
    log(f"ingest: {what} -> {folder} ({time.perf_counter() - t0:.0f} s)")
    return folder, False


def expert_policy(policies: str | None, task: str) -> Path:
    """The DAPG expert pickle of `task` in folder `policies` (door-v0.pickle for adroit-door)."""
    if not policies:
        raise StageError("--policies: the adroit-expert setting needs the folder of the DAPG expert policies "
                         "(e.g. ../shared/data/adroit/dapg_policies)")
    folder = Path(policies)
    if not folder.is_dir():
        raise StageError(f"--policies {policies}: no such folder")
    path = folder / f"{task.removeprefix('adroit-')}-v0.pickle"
    if not path.is_file():
        raise StageError(f"--policies {policies}: {path.name} (the {task} expert) is missing")
    return path


def ingest_expert(name: str, task: str, policy: Path, b: Budget, overwrite: bool, log: Log,
                  start: Start) -> tuple[Path, bool]:
    """`demos` rollouts of the DAPG expert (with its own exp(log_std) action noise) as dataset `name`."""
    cfg = ingest_stage.IngestConfig(source=f"rollout:{task}", name=name, task=task, policy=f"dapg:{policy}",
                                    episodes=b.demos, seed=COLLECT_SEED)
    return _ingest(cfg, {"policy": policy.resolve()}, f"{b.demos} rollouts of {policy.name}", overwrite, log,
                   start)


def _counter(set_done: Callable[[int], None]) -> Callable[[int], None]:
    done = [0]

    def advance(n: int) -> None:
        done[0] += n
        set_done(done[0])
    return advance


# ---- 2. the CVAE ---------------------------------------------------------------------------------
def fit_cvae(dataset: str, name: str, b: Budget, device: str, threads: int | None, overwrite: bool, log: Log,
             start: Start) -> tuple[Path, bool, dict]:
    cfg = fit_stage.FitSourceConfig(dataset=dataset, out=name, obs_horizon=b.obs_horizon,
                                    pred_horizon=b.pred_horizon, action_horizon=b.action_horizon,
                                    steps=b.cvae_steps, batch_size=b.batch_size,
                                    hidden=b.cvae_hidden, device=device, overwrite=overwrite)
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
        gamma_scale=cfg.gamma_scale, eps_scale=cfg.eps_scale, sampler=cfg.sampler, velocity=cfg.velocity,
        prediction=cfg.prediction, net=b.net,
        down_dims=b.down_dims, hidden=b.hidden, depth=b.depth, obs_horizon=b.obs_horizon,
        pred_horizon=b.pred_horizon, action_horizon=b.action_horizon, steps=b.train_steps,
        batch_size=b.batch_size, lr=b.lr,
        warmup_steps=b.warmup_steps, seed=seed, log_every=max(1, min(10, b.train_steps // 10)),
        checkpoint_every=max(b.train_steps, 1), device=cfg.device, threads=cfg.threads, out=name)


def train_is_current(tcfg: train_stage.TrainRunConfig) -> bool:
    """Whether runs/NAME holds a finished run of exactly `tcfg`: its manifest has the identity
    and input hashes stages.train would write (resolved the way train_and_save resolves them)."""
    final = runs_dir() / tcfg.out
    if not (final / "manifest.json").is_file():
        return False
    import torch  # noqa: PLC0415

    from pipeline.data.dataset import TABLE_FILE, load_meta  # noqa: PLC0415

    folder = train_stage._dataset(tcfg.dataset)
    meta = load_meta(folder)
    spec = train_stage._window(tcfg)
    data = train_stage._load_data(folder, meta, tcfg, spec)
    ref, source = train_stage._source(tcfg, meta, spec, data, torch.device("cpu"))
    inputs = {"steps": folder / TABLE_FILE, **source_inputs(ref, source)}
    from stages.common import sha256_file  # noqa: PLC0415

    identity = {**tcfg.identity(), "source": ref, "dataset": str(folder.resolve()),
                "inputs": {k: sha256_file(p) for k, p in inputs.items()}}
    return manifest_is_current(final, "train", identity, inputs)


def _train_job(tcfg: train_stage.TrainRunConfig, progress) -> dict:
    """One training, in a worker process (stages.parallel) or inline."""
    t0 = time.perf_counter()
    with torch_threads(tcfg.threads):
        outcome = train_stage.train_and_save(replace(tcfg, overwrite=True),
                                             progress=lambda done, total, _row: progress(done, total))
    return {"folder": str(outcome.folder), "steps": tcfg.steps, "loss": outcome.history[-1].get("loss", float("nan")),
            "wall_s": time.perf_counter() - t0}


def _evaluate_job(ecfg: evaluate_stage.EvalConfig, progress) -> dict:
    t0 = time.perf_counter()
    folder = evaluate_stage.run(ecfg, progress=lambda _res, done, total, _succ: progress(done, total))
    return {"folder": str(folder), "wall_s": time.perf_counter() - t0}


def evaluate_all(ecfgs: dict[str, evaluate_stage.EvalConfig], workers: int, skipped: dict, walls: dict, log: Log,
                 start: Start) -> list[Path]:
    """Run stages.evaluate for each config (each skipped by the stage itself when its manifest
    is current), `workers` at a time; the folders in the order given."""
    before = {label: _created(ecfg) for label, ecfg in ecfgs.items()}
    jobs = [Job(label, _evaluate_job, (ecfg,)) for label, ecfg in ecfgs.items()]
    results = run_jobs(jobs, workers, _combined(start, f"evaluating ({workers} at a time)", None))
    folders = []
    for label in ecfgs:
        folder = Path(results[label]["folder"])
        skipped[label] = before[label] is not None and before[label] == _manifest_created(folder)
        walls[label] = results[label]["wall_s"]
        summary = json.loads((folder / "summary.json").read_text())
        rates = ", ".join(f"K={k} {v['success_mean']:.2f}" for k, v in summary["by_steps"].items())
        log(f"evaluate: {folder} " + ("is current, skipped" if skipped[label] else f"({rates})"))
        folders.append(folder)
    return folders


def _combined(start: Start, description: str, totals: dict[str, int] | None):
    """One progress bar for several jobs: the sum of what each has done (of the sum of totals)."""
    done: dict[str, int] = {}
    set_done = None

    def report(label: str, n: int, total: int) -> None:
        nonlocal set_done
        if set_done is None:
            set_done = start(description, sum(totals.values()) if totals else None)
        done[label] = n
        set_done(sum(done.values()))
    return report


def _created(ecfg: evaluate_stage.EvalConfig) -> str | None:
    for candidate in _eval_candidates(ecfg):
        created = _manifest_created(candidate)
        if created is not None:
            return created
    return None


def _eval_candidates(ecfg: evaluate_stage.EvalConfig) -> list[Path]:
    if ecfg.out:
        return [out_path(ecfg.out)]
    folder = evaluate_stage._run_folder(ecfg.target)   # as the evaluate stage resolves it
    return [(folder or runs_dir() / ecfg.target) / "eval"]


def _manifest_created(folder: Path) -> str | None:
    try:
        return json.loads((folder / "manifest.json").read_text()).get("created")
    except (OSError, json.JSONDecodeError):
        return None


# ---- 5. numbers ----------------------------------------------------------------------------------
def cell_stats(df: pl.DataFrame) -> list[dict]:
    """Per (method, source kind, interpolant, K): episodes, successes, the success rate, its
    mean ± std over seeds (ddof 0, as table.md), the standard error over seeds (sample std,
    ddof 1, / sqrt(n_seeds); None with one seed) and the binomial standard error over all
    episodes sqrt(p(1 − p) / n)."""
    out = []
    keys = ["task", "method", "source_kind", "interpolant", "steps"]
    for key, g in sorted(df.group_by(keys), key=lambda x: (*map(str, x[0][:4]), x[0][4])):
        per_seed = g.group_by("seed").agg(pl.col("success").cast(pl.Float64).mean().alias("s"))["s"].to_numpy()
        n, succ = g.height, int(g["success"].sum())
        p = succ / n
        out.append({
            "task": key[0], "method": key[1], "source": key[2], "interpolant": key[3], "K": int(key[4]),
            "episodes": n, "successes": succ, "rate": p, "seeds": len(per_seed),
            "seed_mean": float(per_seed.mean()), "seed_std": float(per_seed.std()),
            "se_seeds": float(per_seed.std(ddof=1) / math.sqrt(len(per_seed))) if len(per_seed) > 1 else None,
            "se_binomial": math.sqrt(p * (1 - p) / n),
        })
    return out


def _label(method: str, source: str, interpolant: str) -> str:
    return report_stage._column_label((method, source, interpolant))


def _outcome(row: dict) -> str:
    return "beat" if row["beat"] else ("lost" if row["lost"] else "not distinguishable")


def headline(stats: list[dict], ks: tuple[int, ...]) -> tuple[str, list[dict]]:
    """BRIDGeR (power-3) from CVAE / heuristic against DDIM at every evaluated K <= 5, in numbers.

    "Beat" = a higher success rate by more than two binomial standard errors of the difference,
    sqrt(se_b² + se_d²)."""
    by = {(s["task"], s["method"], s["source"], s["interpolant"], s["K"]): s for s in stats}
    tasks = sorted({s["task"] for s in stats})
    rows = []
    for task in tasks:
        for k in (k for k in ks if k <= 5):
            ddim = by.get((task, "ddim", "gaussian", "", k))
            informative = sorted({s["source"] for s in stats if s["task"] == task and s["method"] == "bridger"
                                  and s["source"].partition("+")[0] in ("cvae", "heuristic")})
            for src in informative:
                br = by.get((task, "bridger", src, "power3", k))
                if ddim is None or br is None:
                    continue
                diff = br["rate"] - ddim["rate"]
                se = math.sqrt(br["se_binomial"] ** 2 + ddim["se_binomial"] ** 2)
                rows.append({"task": task, "source": src, "K": k, "bridger": br["rate"], "ddim": ddim["rate"],
                             "diff": diff,
                             "counts": f"{br['successes']}/{br['episodes']} vs {ddim['successes']}/{ddim['episodes']}",
                             "se_diff": se, "beat": diff > 2 * se, "lost": diff < -2 * se,
                             "episodes": br["episodes"]})
    if not rows:
        return "No K <= 5 was evaluated, so BRIDGeR and DDIM are not compared at K <= 5 here.", rows
    beat = [r for r in rows if r["beat"]]
    lost = [r for r in rows if r["lost"]]
    where = (lambda r: f"{r['task'].removeprefix('adroit-')} ") if len(tasks) > 1 else (lambda r: "")
    detail = "; ".join(f"{where(r)}{report_stage.source_label(r['source'])} K={r['K']} {_outcome(r)}: "
                       f"{r['bridger']:.2f} vs DDIM {r['ddim']:.2f} ({r['counts']}; difference {r['diff']:+.2f} ± {r['se_diff']:.2f})"
                       for r in rows)
    n = rows[0]["episodes"]
    if len(beat) == len(rows):
        verdict = "Yes: here BRIDGeR from an informative source beat DDIM at every K ≤ 5 compared"
    elif beat:
        verdict = (f"Partly: here BRIDGeR from an informative source beat DDIM in {len(beat)} of {len(rows)} "
                   f"(source, K ≤ 5) comparisons")
    else:
        verdict = "No: here BRIDGeR from an informative source did not beat DDIM at any K ≤ 5"
    if lost:
        verdict += f", and did worse than DDIM in {len(lost)} of them"
    caveat = ""
    best_ddim = max(r["ddim"] for r in rows)
    if best_ddim < 0.1 <= max(r["bridger"] for r in rows):
        caveat = (f" DDIM itself succeeds at most {best_ddim:.2f} at these K, so the comparison is against a "
                  "baseline that is not trained to the task at this budget.")
    if max(max(r["bridger"], r["ddim"]) for r in rows) < 0.2:
        caveat = (" Every rate compared is below 0.2, and a binomial standard error is 0 at a rate of 0, so "
                  "this is weak evidence either way: the policies are far from trained at this budget.")
    return (f"{verdict} (\"beat\" = higher success by more than 2 binomial standard errors of the difference, "
            f"{n} episodes a cell): {detail}.{caveat}"), rows


def write_report(folder: Path, cfg: DemoConfig, b: Budget, df: pl.DataFrame, stats: list[dict], table_md: str,
                 facts: dict) -> str:
    sentence, rows = headline(stats, b.steps)
    lines = [f"# BRIDGeR demo: {cfg.setting} ({cfg.budget} budget)", ""]
    body = table_md[table_md.index("\n## "):].strip() if "\n## " in table_md else table_md
    lines += ["Cells: mean ± std over seeds of the per-seed success rate; K = 0 is the source alone "
              "(DDIM's K = 0 is the Gaussian). Layout of the paper's Table I (stages.report: report/table.md).",
              "", body.replace("## ", "### "), ""]
    lines += ["![success against K](report/success_vs_steps.png)", "", f"**BRIDGeR vs DDIM at K ≤ 5.** {sentence}", ""]
    lines += ["## Standard errors", "",
              "Success rate over all episodes of the cell; SE(seeds) = sample std of the per-seed rates "
              "(ddof 1) / sqrt(seeds); SE(binomial) = sqrt(p(1 − p) / episodes). The table's ± is the "
              "std over seeds (ddof 0), as in the paper.", "",
              "| task | column | K | episodes | successes | rate | mean ± std (seeds) | SE(seeds) | SE(binomial) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for s in stats:
        label = "Source / " + report_stage.source_label(s["source"]) if s["method"] == "source" \
            else _label(s["method"], s["source"], s["interpolant"])
        se_seeds = "n/a (1 seed)" if s["se_seeds"] is None else f"{s['se_seeds']:.3f}"
        lines.append(f"| {s['task']} | {label} | {s['K']} | {s['episodes']} | {s['successes']} | {s['rate']:.3f} | "
                     f"{s['seed_mean']:.2f} ± {s['seed_std']:.2f} | {se_seeds} | {s['se_binomial']:.3f} |")
    lines += ["", "## How these numbers were made", ""]
    lines += [f"- {line}" for line in facts["lines"]]
    lines += ["", "Every number above was computed in the run that wrote this file, from the "
              "episodes.parquet files listed in manifest.json.", ""]
    text = "\n".join(lines)
    (folder / "report.md").write_text(text)
    write_json(folder / "stats.json", {"cells": stats, "headline": sentence, "comparisons": rows, **facts})
    return sentence


# ---- the run -------------------------------------------------------------------------------------
def run(cfg: DemoConfig, log: Log | None = None, start: Start | None = None) -> DemoResult:
    """Run the demo; `log(line)` after each stage, `start(description, total)` for progress."""
    t0 = time.perf_counter()
    log = log or (lambda _line: None)
    start = start or _quiet_start
    b = budget_of(cfg)
    prefix = prefix_of(cfg)
    out = out_folder(cfg)
    skipped: dict[str, bool] = {}
    walls: dict[str, float] = {}

    def timed(label: str, fn, *args):
        t = time.perf_counter()
        res = fn(*args)
        walls[label] = time.perf_counter() - t
        return res

    evals, params, runs_all = [], {}, {}
    metas: dict[str, tuple[dict, Path, dict]] = {}
    common = dict(episodes=b.episodes, seeds=b.seeds, envs=min(b.envs, b.episodes), device=cfg.device,
                  overwrite=cfg.overwrite)
    workers = cfg.workers if cfg.workers is not None else default_workers(cfg.threads or 1)
    if workers < 1:
        raise StageError(f"--workers {workers}: must be at least 1")
    tasks = tasks_of(cfg)
    if cfg.setting == "adroit-expert":
        for task in tasks:               # every policy present before any work starts
            expert_policy(cfg.policies, task)
    for task in tasks:
        tprefix = prefix if cfg.setting != "adroit-expert" else f"{prefix}-{task.removeprefix('adroit-')}"
        # 1. data
        if cfg.setting == "door-scripted":
            dataset, skipped["collect"] = timed("collect", collect_scripted, tprefix, b, cfg.overwrite, log, start)
        elif cfg.setting == "door-human":
            dataset, skipped["ingest"] = timed("ingest", ingest_human, tprefix, cfg.demos, cfg.overwrite, log,
                                               start)
        else:
            label = f"ingest {task}"
            dataset, skipped[label] = timed(label, ingest_expert, tprefix, task, expert_policy(cfg.policies, task),
                                            b, cfg.overwrite, log, start)
        data_meta = json.loads((dataset / "meta.json").read_text())
        # 2. the CVAE
        cvae_name = f"{tprefix}-cvae"
        label = "fit-source" if len(tasks) == 1 else f"fit-source {task}"
        _, skipped[label], cvae_figs = timed(label, fit_cvae, dataset.name, cvae_name, b, cfg.device,
                                             cfg.threads, cfg.overwrite, log, start)
        metas[task] = (data_meta, dataset, cvae_figs)
        # 3. training, then 4. evaluation: independent stages, `workers` at a time
        runs = {}
        todo = []
        for m in models_for(cfg.setting, task):
            tcfg = train_config(m, dataset.name, cvae_name, m.name(tprefix), b, cfg)
            label = f"train {m.name(tprefix)}"
            runs[m] = runs_dir() / tcfg.out
            if not cfg.overwrite and train_is_current(tcfg):
                log(f"train: {runs[m]} is current, skipped")
                skipped[label], walls[label] = True, 0.0
            else:
                todo.append(Job(label, _train_job, (tcfg,)))
        for label, res in run_jobs(todo, workers, _combined(start, f"training ({workers} at a time)",
                                                            {j.label: j.args[0].steps for j in todo}),
                                   threads=cfg.threads or 1).items():
            skipped[label], walls[label] = False, res["wall_s"]
            log(f"train: {res['folder']} ({res['steps']} steps, final loss {res['loss']:.4f}, {res['wall_s']:.0f} s)")
        for m, folder in runs.items():
            params[m.name(tprefix)] = json.loads((folder / "manifest.json").read_text())["figures"]["params"]
        runs_all[task] = runs
        ecfgs = {f"evaluate {folder.name}": evaluate_stage.EvalConfig(target=str(folder), steps=b.steps, **common)
                 for folder in runs.values()}
        for src in BARE_SOURCES[cfg.setting]:
            if _is_heuristic(src) and task not in HEURISTIC_TASKS:
                continue
            ref = source_ref(src, cvae_name)
            name = f"{tprefix}-eval-{slug(src)}"
            ecfgs[f"evaluate {name}"] = evaluate_stage.EvalConfig(
                target=ref, task=task, dataset=dataset.name, out=name, obs_horizon=b.obs_horizon,
                pred_horizon=b.pred_horizon, action_horizon=b.action_horizon, **common)
        evals += evaluate_all(ecfgs, workers, skipped, walls, log, start)
    rerun_k = max([k for k in b.steps if k <= 5] or [min(b.steps)])
    rerun_run = runs_all[tasks[0]][next(m for m in MODELS[cfg.setting] if m.method == "bridger")]
    rcfg = evaluate_stage.EvalConfig(target=str(rerun_run), steps=(rerun_k,), episodes=b.rerun_episodes,
                                     seeds=(b.seeds[0],), envs=b.rerun_episodes, rerun=True,
                                     rerun_episodes=b.rerun_episodes, out=f"{prefix}-rerun", device=cfg.device,
                                     overwrite=cfg.overwrite)
    rerun_folder = evaluate_all({"evaluate --rerun": rcfg}, 1, skipped, walls, log, start)[0]
    # 5. report
    inputs = {f"eval{i}": f / "episodes.parquet" for i, f in enumerate(evals)}
    config = {**asdict(cfg), "budget_values": asdict(b), "out": str(out)}
    config.pop("overwrite")
    config.pop("workers")          # how many stages ran at once changes no result
    result = DemoResult(out, out / "report.md", out / "report" / "table.md", out / "report" / "success_vs_steps.png",
                        rerun_folder / "rollouts.rrd", skipped)
    if not cfg.overwrite and manifest_is_current(out, "demo", config, inputs) and result.report.is_file():
        skipped["report"] = True
        log(f"report: {out} is current, skipped")
        result.wall_s = time.perf_counter() - t0
        return result
    skipped["report"] = False
    with atomic_dir(out, overwrite=True) as tmp:
        report_stage.run(report_stage.ReportConfig(inputs=tuple(str(f) for f in evals), out=str(tmp / "report")))
        df, _ = report_stage.load([str(f) for f in evals])
        stats = cell_stats(df)
        table_md = (tmp / "report" / "table.md").read_text()
        wall = time.perf_counter() - t0
        facts = _facts(cfg, b, metas, params, walls, skipped, wall, rerun_run, rerun_k,
                       rerun_folder / "rollouts.rrd")
        sentence = write_report(tmp, cfg, b, df, stats, table_md, facts)
        write_json(tmp / "manifest.json", make_manifest("demo", config, inputs=inputs, wall_s=wall,
                                                        figures={"headline": sentence, "params": params,
                                                                 "stage_wall_s": walls, "skipped": skipped}))
    log(f"report: {out / 'report.md'}")
    result.wall_s = time.perf_counter() - t0
    return result


def _facts(cfg: DemoConfig, b: Budget, metas: dict[str, tuple[dict, Path, dict]], params: dict,
           walls: dict, skipped: dict, wall: float, rerun_run: Path, rerun_k: int, rrd: Path) -> dict:
    import os  # noqa: PLC0415

    n_params = sorted(set(params.values()))
    net = (f"U-Net, down_dims {','.join(map(str, b.down_dims))}" if b.net == "unet"
           else f"residual MLP, width {b.hidden}, {b.depth} blocks")
    data_lines, cvae_params = [], []
    for task, (data_meta, dataset, cvae_figs) in metas.items():
        prov = data_meta.get("provenance", {})
        cvae_params.append(cvae_figs.get("params", 0))
        if cfg.setting == "door-scripted":
            data_lines.append(f"Demonstrations: the scripted door expert, {prov.get('episodes_kept')} successful "
                              f"episodes kept of {prov.get('episodes_tried')} tried (only successes are recorded), "
                              f"{data_meta.get('num_steps')} steps, dataset {dataset}.")
        elif cfg.setting == "door-human":
            data_lines.append(f"Demonstrations: the DAPG human demos {prov.get('path')}, "
                              f"{data_meta.get('num_episodes')} episodes, {data_meta.get('num_steps')} steps, "
                              f"dataset {dataset}.")
        else:
            rate = data_meta.get("success_rate")
            data_lines.append(f"{task}: {data_meta.get('num_episodes')} rollouts of the DAPG expert "
                              f"{prov.get('policy')} with its own action noise (expert success in them "
                              f"{rate if rate is None else f'{rate:.2f}'}), {data_meta.get('num_steps')} steps, "
                              f"dataset {dataset}.")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    lines = [
        *data_lines,
        f"CVAE: {', '.join(f'{p:,}' for p in sorted(set(cvae_params)))} parameters, {b.cvae_steps} steps, "
        f"batch {b.batch_size}.",
        f"Networks: the same {net} for every method, "
        f"{', '.join(f'{p:,}' for p in n_params)} parameters; {b.train_steps} steps, batch {b.batch_size}, "
        f"peak lr {b.lr:g} ({b.warmup_steps} warm-up steps, cosine decay); window obs {b.obs_horizon} / "
        f"predict {b.pred_horizon} / execute {b.action_horizon} (models and bare sources alike).",
        f"BRIDGeR: power-3 interpolant (and linear where listed), γ scale d = {cfg.gamma_scale}, ε scale "
        f"c = {cfg.eps_scale} (used by the SDE only), network predicting {cfg.velocity!r}, sampler {cfg.sampler} "
        f"(README: what each measured); DDIM: the same network predicting {cfg.prediction!r}, deterministic DDIM "
        f"with trailing timesteps.",
        f"Evaluation: K ∈ {{{', '.join(map(str, b.steps))}}}, seeds {', '.join(map(str, b.seeds))} × "
        f"{b.episodes} episodes each (episode e of seed s resets with s·10000 + e, the same initial states for "
        f"every method); bare sources at K = 0.",
        f"Rerun recording: {rerun_run.name} at K = {rerun_k}, {b.rerun_episodes} episode(s) of seed "
        f"{b.seeds[0]}: {rrd} (open it with `bridger view {rrd}`).",
        f"Wall time of this run: {wall:.0f} s; by stage: "
        + ", ".join(f"{k} {v:.0f} s" + (" (skipped)" if skipped.get(k) else "") for k, v in walls.items()) + ".",
        f"Load average at the end (1, 5, 15 min): {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} on "
        f"{os.cpu_count()} cores.",
    ]
    return {"lines": lines, "wall_s": wall, "stage_wall_s": walls, "params": params,
            "load_avg": list(load), "budget": asdict(b), "rerun": str(rrd)}
