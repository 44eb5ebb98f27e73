"""`bridger grasp-study`: the reduced 6-DoF grasp study of the paper's §V end to end.

    run(GraspStudyConfig(budget="tiny", out="runs/grasp-study-tiny"))

1. data: procedural objects with MuJoCo-labelled antipodal grasps
   (pipeline.grasp.dataset.make_procedural_dataset) -> OUT/datasets/grasp-procedural;
2. fit-source: the PointNet-conditioned CVAE (about a tenth of the diffusion model's size);
3. train: BRIDGeR Power3 from the CVAE, the heuristic and the Gaussian, BRIDGeR Linear from
   the CVAE, DDIM, the residual policy on the CVAE and SE(3)-DiF, all with the same PointNet +
   MLP net, each once per training seed (the default budget: 0, 1, 2; seed t > 0 adds "-tT"
   to the run's name);
4. evaluate: every model at K in the budget's steps and the bare sources (K = 0) on the
   test (seen categories) and unseen-category objects, N grasps per object and seed;
5. report: OUT/report/table.md and grasp_vs_steps.png (Tables II / VI / VII layout); a cell
   pools a column's training runs and evaluation seeds.

Everything lives under OUT (OUT/datasets, OUT/runs: $BRIDGER_DATASETS and $BRIDGER_RUNS are
pointed there while the study runs). Each stage is skipped when its manifest is current
(the dataset: when OUT/state/dataset.json records the same generation config), so a second
run with the same budget does nothing; overwrite=True redoes everything.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from pipeline.bridge import defaults
from stages.common import StageError, check_train_seeds
from pipeline.store import find_dataset, runs_dir, threads
from pipeline.manifest import write_json
from stages.workflow import Log, Workflow


@dataclass(frozen=True)
class GraspBudget:
    objects: int
    grasps_per_object: int
    points: int
    cvae_steps: int
    cvae_hidden: int
    train_steps: int
    batch_size: int
    hidden: int
    depth: int
    lr: float
    warmup_steps: int
    eval_grasps: int
    seeds: tuple[int, ...]
    steps: tuple[int, ...] = (1, 2, 5, 10)
    # the CVAE's KL weight: at 1 its posterior collapsed on the grasp 6-vector (KL 0.0002
    # nats, every sample the mean grasp, at the object's centre: EMD 1.51, success 0); 0.1
    # kept the latent (KL 3.0; EMD 0.64, success 0.04 as a bare source), measured here
    cvae_beta: float = 0.1
    # every model trained once per seed (the paper: 3); cells pool the runs and their standard
    # errors include the spread between them (pipeline/analysis/grasp_tables.cells)
    train_seeds: tuple[int, ...] = (0,)


BUDGETS = {
    "tiny": GraspBudget(objects=6, grasps_per_object=8, points=64, cvae_steps=20, cvae_hidden=32, train_steps=20,
                        batch_size=16, hidden=32, depth=1, lr=1e-3, warmup_steps=5, eval_grasps=4, seeds=(0,),
                        steps=(1, 2)),
    "default": GraspBudget(objects=24, grasps_per_object=64, points=128, cvae_steps=1500, cvae_hidden=128,
                           train_steps=1500, batch_size=64, hidden=256, depth=3, lr=1e-3, warmup_steps=100,
                           eval_grasps=32, seeds=(0, 1), train_seeds=(0, 1, 2)),
}


@dataclass(frozen=True)
class GraspModel:
    name: str
    method: str
    source: str | None          # None (ddim), "cvae", "heuristic", "gaussian"
    interpolant: str = "power"


MODELS = (GraspModel("bridger-cvae", "bridger", "cvae"), GraspModel("bridger-heuristic", "bridger", "heuristic"),
          GraspModel("bridger-gaussian", "bridger", "gaussian"),
          GraspModel("bridger-linear-cvae", "bridger", "cvae", "linear"),
          GraspModel("ddim", "ddim", None), GraspModel("residual-cvae", "residual", "cvae"),
          GraspModel("se3dif", "se3dif", None))     # SE(3)-DiffusionFields (pipeline/bridge/se3dif.py): Table II's SE3
BARE = ("cvae", "heuristic", "gaussian")
DATASET, CVAE = "grasp-procedural", "cvae-grasp"


@dataclass
class GraspStudyConfig:
    budget: str = "default"
    out: str | None = None            # default $BRIDGER_RUNS/grasp-study[-BUDGET]
    gamma_scale: float = 0.3          # the paper's grasp setting (Table: d = 0.3, c = 1)
    eps_scale: float = 1.0
    sampler: str = defaults.SAMPLER
    device: str = "auto"
    threads: int = 1
    seed: int = 0                     # the dataset's and the CVAE's
    # every model trained once per seed [default: the budget's]; seed 0 keeps the plain run
    # name, seed t adds "-tT"; every run is evaluated on the budget's evaluation seeds
    train_seeds: tuple[int, ...] | None = None
    workers: int | None = None        # trainings side by side [default: one per core]
    executor: str = "local"           # local | ray (pipeline/parallel.py)
    overwrite: bool = False


@dataclass
class GraspStudyResult:
    folder: Path
    report: Path
    skipped: dict = field(default_factory=dict)
    wall_s: float = 0.0


@contextlib.contextmanager
def _dirs(out: Path):
    """Point $BRIDGER_DATASETS / $BRIDGER_RUNS at OUT/datasets and OUT/runs for the study."""
    old = {k: os.environ.get(k) for k in ("BRIDGER_DATASETS", "BRIDGER_RUNS")}
    (out / "datasets").mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    os.environ["BRIDGER_DATASETS"], os.environ["BRIDGER_RUNS"] = str(out / "datasets"), str(out / "runs")
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def make_data(out: Path, b: GraspBudget, seed: int, overwrite: bool, log: Log) -> bool:
    """The procedural dataset; True when it was already current."""
    final = out / "datasets" / DATASET
    record = out / "state" / "dataset.json"
    config = {"objects": b.objects, "grasps_per_object": b.grasps_per_object, "points": b.points, "seed": seed}
    try:
        from pipeline.grasp.dataset import make_procedural_dataset  # noqa: PLC0415
    except ImportError as exc:
        raise StageError(f"grasp-study needs pipeline/grasp/dataset.py's make_procedural_dataset ({exc})") from None
    if (not overwrite and (final / "meta.json").is_file() and record.is_file()
            and json.loads(record.read_text()) == config):
        return True
    log(f"data: {b.objects} procedural objects, {b.grasps_per_object} good grasps each, {b.points} points")
    tmp = final.parent / f".{DATASET}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        made = make_procedural_dataset(tmp / DATASET, num_objects=b.objects, grasps_per_object=b.grasps_per_object,
                                       num_points=b.points, seed=seed)
        made = Path(made) if made is not None else tmp / DATASET
        if final.exists():
            shutil.rmtree(final)
        os.replace(made, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    record.parent.mkdir(parents=True, exist_ok=True)
    write_json(record, config)
    return False


def _cvae_current(fcfg) -> bool:
    """Whether the study's CVAE run is current (fit_source would skip it)."""
    from pipeline.data.dataset import META_FILE, TABLE_FILE, load_meta  # noqa: PLC0415
    from stages import fit_source  # noqa: PLC0415
    from pipeline.manifest import manifest_is_current  # noqa: PLC0415

    ds = find_dataset(fcfg.dataset)
    return manifest_is_current(fit_source.out_folder(fcfg, ds), fit_source.STAGE,
                               fit_source.resolved(fcfg, load_meta(ds), ds),
                               {"steps": ds / TABLE_FILE, "meta": ds / META_FILE})


def run_name(m: GraspModel, seed: int) -> str:
    """The run of model `m` trained with seed `seed` (seed 0: the plain name)."""
    return m.name + (f"-t{seed}" if seed else "")


def train_seeds_of(cfg: GraspStudyConfig) -> tuple[int, ...]:
    return check_train_seeds(cfg.train_seeds if cfg.train_seeds is not None else BUDGETS[cfg.budget].train_seeds)


def _train_cfg(m: GraspModel, b: GraspBudget, cfg: GraspStudyConfig, seed: int):
    from stages import train as train_stage  # noqa: PLC0415
    from pipeline.grasp.model import grasp_train_config  # noqa: PLC0415

    source = None if m.source is None else (f"cvae:{CVAE}" if m.source == "cvae" else m.source)
    return grasp_train_config(train_stage.TrainRunConfig(
        dataset=DATASET, method=m.method, source=source, interpolant=m.interpolant, power=3,
        gamma_scale=cfg.gamma_scale, eps_scale=cfg.eps_scale, sampler=cfg.sampler, hidden=b.hidden, depth=b.depth,
        steps=b.train_steps, batch_size=b.batch_size, lr=b.lr, warmup_steps=b.warmup_steps, seed=seed,
        log_every=max(1, min(10, b.train_steps // 10)), checkpoint_every=max(b.train_steps, 1),
        device=cfg.device, threads=cfg.threads, out=run_name(m, seed)))


def run(cfg: GraspStudyConfig, log: Log | None = None) -> GraspStudyResult:
    t0 = time.perf_counter()
    if cfg.budget not in BUDGETS:
        raise StageError(f"--budget {cfg.budget!r}: expected one of {', '.join(BUDGETS)}")
    b = BUDGETS[cfg.budget]
    seeds = train_seeds_of(cfg)
    out = Path(cfg.out) if cfg.out else runs_dir() / ("grasp-study" + ("" if cfg.budget == "default" else f"-{cfg.budget}"))
    out = out.resolve()
    flow = Workflow.of(cfg.workers, cfg.threads, cfg.executor, cfg.device, log=log)
    # the study's torch threads, also for the CVAE fit (two threads crawl on a loaded machine)
    with threads(cfg.threads), _dirs(out):
        flow.skipped["data"] = make_data(out, b, cfg.seed, cfg.overwrite, flow.log)
        from stages import fit_source  # noqa: PLC0415
        fcfg = fit_source.FitSourceConfig(
            dataset=DATASET, kind="cvae", out=CVAE, steps=b.cvae_steps, batch_size=b.batch_size,
            hidden=b.cvae_hidden, depth=2, latent_dim=8, beta=b.cvae_beta, seed=cfg.seed, device=cfg.device)
        res = fit_source.run(dataclasses.replace(fcfg, overwrite=cfg.overwrite or not _cvae_current(fcfg)))
        flow.skipped["fit-source"] = res.skipped
        flow.log(f"fit-source: {'current' if res.skipped else 'fitted'} {res.folder.name} "
                 f"({res.figures.get('params', '?')} parameters)")
        from stages import jobs  # noqa: PLC0415
        names = [run_name(m, ts) for m in MODELS for ts in seeds]
        flow.run([flow.job(f"train {run_name(m, ts)}", jobs.train_job, _train_cfg(m, b, cfg, ts))
                  for m in MODELS for ts in seeds],
                 current=jobs.is_trained(cfg.overwrite),    # independent: `workers` at a time, or as Ray tasks
                 done_line=lambda job, res: f"{job.label} in {res['wall_s']:.0f} s")
        from stages import evaluate as ev  # noqa: PLC0415
        from stages.grasp import evaluate as grasp_evaluate  # noqa: PLC0415
        folders = []
        common = dict(steps=b.steps, seeds=b.seeds, grasps=b.eval_grasps, splits=("test", "unseen"),
                      device=cfg.device, overwrite=cfg.overwrite, dataset=DATASET)
        for name in names:
            label = f"evaluate {name}"
            folders.append(flow.timed(label, grasp_evaluate,
                                      ev.EvalConfig(target=name, replace_stale=True, **common)))
            flow.log(f"evaluate: {name} ({flow.walls[label]:.0f} s)")
        for src in BARE:
            ref = f"cvae:{CVAE}" if src == "cvae" else src
            folders.append(grasp_evaluate(ev.EvalConfig(target=ref, task="grasp", out=f"eval-grasp-{src}",
                                                        **{**common, "steps": (0,)}, replace_stale=True)))
        from stages import report  # noqa: PLC0415
        rep = report.run(report.ReportConfig(inputs=tuple(str(f) for f in folders), out=str(out / "report"),
                                             overwrite=True))     # the study's own report, redone
    wall = time.perf_counter() - t0
    table = (rep / "table.md").read_text()
    (out / "report.md").write_text(f"# Grasp study ({cfg.budget} budget)\n\nWall time {wall:.0f} s; "
                                   f"budget {json.dumps(asdict(b))}.\n\n" + table.split("\n", 1)[1])
    write_json(out / "study.json", {"config": asdict(cfg), "budget": asdict(b), "train_seeds": list(seeds), "wall_s": wall,
                                    "skipped": flow.skipped, "evaluations": [str(f) for f in folders]})
    return GraspStudyResult(out, rep / "table.md", flow.skipped, wall)
