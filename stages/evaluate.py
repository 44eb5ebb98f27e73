"""`bridger evaluate`: roll a trained run (or a bare source) out in its task's MuJoCo env.

    run(EvalConfig(target="runs/door-bridger", steps=(1, 2, 5, 10), episodes=100, seeds=(0, 1, 2)))

TARGET is a run (a folder with config.json, under $BRIDGER_RUNS or a path) or a bare source
ref ("heuristic", "cvae:RUN", "dapg:PATH", "gaussian"; evaluated with no refinement, the
paper's k = 0 row, written as steps = 0). For every K in `steps` and every seed s, episodes
0..N-1 run `envs` at a time; episode e of seed s resets its env with s * 10000 + e
(pipeline.rollout.episode_key), so every method meets the same initial states.

Output folder (default RUN/eval, or $BRIDGER_RUNS/eval-SOURCE), written atomically:
    episodes.parquet   one row an episode: task, method, source, interpolant, coupling (a
                       BRIDGeR run's --coupling, "" otherwise), steps, seed,
                       episode, success, subtasks, return, length, roughness, time_per_chunk_ms
    summary.json       per K: success (or sub-tasks) mean ± std over seeds (std with ddof 0,
                       of the per-seed means), mean return and roughness
    manifest.json      resolved config, input hashes, versions, wall time, headline figures
    rollouts.rrd       with rerun=True: the first `rerun_episodes` episodes of the first seed
                       at every K (pipeline/viz_rollout.py)
An output folder whose manifest matches the resolved config and input hashes is kept as it
is (the stage is skipped); any other existing folder needs overwrite=True.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import torch

from pipeline.bridge.policy import Policy
from pipeline.sources.ref import ref_slug, source_kind
from pipeline.checkpoint import CheckpointError, load_run
from pipeline.data.normalize import MinMax, Normalizer
from pipeline.envs.registry import TASKS, get_task
from pipeline.evaluation import SCHEMA, run_episodes, summarize
from pipeline.parallel import Job, run_jobs
from pipeline.data.windows import WindowSpec
from pipeline.rollout import EpisodeResult, NonFiniteAction, episode_key, window_from_dict
from stages.common import StageError, atomic_dir, with_threads
from pipeline.layout import DatasetFolder, EvalFolder, RunFolder, read_json
from stages.configs import EvalConfig  # the config, light: the CLI reads its defaults
from stages.domain import resolve_window
from stages.domains import evaluation_domain
from pipeline.store import find_dataset, find_run, out_path, output_lock, runs_dir, trained_on
from pipeline.manifest import make_manifest, manifest_is_current, source_inputs, write_json

SOURCE_METHOD = "source"          # the method column of a bare-source evaluation


@dataclass
class Target:
    """What is evaluated, resolved and checked."""

    kind: str                                     # "run" | "source"
    task: object
    method: str
    source_ref: str
    interpolant: str
    window: WindowSpec
    normalizer: Normalizer
    steps: tuple[int, ...]
    run_dir: Path | None = None
    policy: object = None
    source: object = None
    inputs: dict = field(default_factory=dict)
    data_kind: str | None = None                  # "human" | "rollout" | ... of the training data
    dataset: str | None = None
    coupling: str = ""                            # a BRIDGeR run's training pairs (independent | ot | posterior)
    image: object = None                          # ImageSpec: the camera frame packed into each observation
    #                                               (pipeline/envs/image_obs.py); None: the state alone


# --- resolving the target ------------------------------------------------------------------

def _task(name: str | None):
    if name is None:
        raise StageError("--task: needed for a bare source (known tasks: " + ", ".join(sorted(TASKS)) + ")")
    try:
        return get_task(name)
    except KeyError as exc:
        raise StageError(f"--task: {exc.args[0]}") from None


def data_kind(meta: dict | None) -> str | None:
    """"human" for human demonstrations (DAPG demos, D4RL/Minari human), "rollout" for a
    policy rolled out, else the provenance's source name."""
    if not meta:
        return None
    prov = meta.get("provenance", {}) or {}
    src = prov.get("source")
    text = " ".join(str(prov.get(k, "")) for k in ("path", "dataset_id", "folder")).lower()
    if src == "dapg" or "human" in text:
        return "human"
    return src


def _read_meta(folder: Path) -> dict | None:
    try:
        return read_json(DatasetFolder(folder).meta)
    except (OSError, UnicodeDecodeError, ValueError):      # json.JSONDecodeError is a ValueError
        return None


def _make_source(ref: str, ctx):
    from pipeline.sources import make_source  # noqa: PLC0415

    try:
        return make_source(ref, ctx)
    except StageError:
        raise
    except Exception as exc:  # each source kind raises its own (ValueError, DataError, CheckpointError, OSError)
        raise StageError(f"source {ref!r}: {exc}") from None


def resolve(cfg: EvalConfig, device: torch.device) -> Target:
    """Check everything before anything runs; StageError names what is wrong."""
    from pipeline.sources.base import GaussianSource, SourceContext  # noqa: PLC0415

    folder = find_run(cfg.target)
    if folder is not None and RunFolder(folder).exists():
        return _resolve_run(cfg, folder, device)
    from pipeline.sources.registry import SOURCE_KINDS, is_source  # noqa: PLC0415

    if not is_source(cfg.target):
        if folder is not None:
            raise StageError(f"{folder / 'config.json'}: missing (is {folder} a training run?)")
        raise StageError(f"{cfg.target!r}: neither a run folder (in {runs_dir()} or as a path) nor a source "
                         f"(kinds: {', '.join(sorted(SOURCE_KINDS))})")
    task = _task(cfg.task)
    given = (cfg.obs_horizon, cfg.pred_horizon, cfg.action_horizon)
    own = SOURCE_KINDS[source_kind(cfg.target)].window if source_kind(cfg.target) in SOURCE_KINDS else None
    if own is not None:           # the kind's own window (the scripted experts': 1 / 1 / 1) unless told
        given = tuple(d if g is None else g for g, d in zip(given, own))
    window = resolve_window(task.name, given)
    meta, inputs, dataset = None, {}, None
    if cfg.dataset:
        ds = find_dataset(cfg.dataset)
        meta, dataset = _read_meta(ds), str(ds)
        try:
            normalizer = Normalizer.from_stats(meta["stats"])
        except (KeyError, TypeError, ValueError) as exc:
            raise StageError(f"{DatasetFolder(ds).meta}: no usable stats ({exc})") from None
        inputs["dataset_meta"] = DatasetFolder(ds).meta
    else:  # identity on observations, the env's [-1, 1] box on actions: raw = normalised
        normalizer = Normalizer(MinMax(-np.ones(task.obs_dim), np.ones(task.obs_dim)),
                                MinMax(-np.ones(task.action_dim), np.ones(task.action_dim)))
    if (normalizer.obs.low.shape[0], normalizer.action.low.shape[0]) != (task.obs_dim, task.action_dim):
        raise StageError(f"--dataset {cfg.dataset}: its data has obs {normalizer.obs.low.shape[0]} / action "
                         f"{normalizer.action.low.shape[0]} dims; task {task.name} has {task.obs_dim} / "
                         f"{task.action_dim}")
    ctx = SourceContext(task.name, task.obs_dim, task.action_dim, window.obs_horizon, window.pred_horizon,
                        normalizer, runs_dir())
    source = GaussianSource(ctx) if cfg.target == "gaussian" else _make_source(cfg.target, ctx)
    image = None
    if getattr(source, "sees", None) is not None:   # a source that reads a camera frame (the wiping expert)
        from pipeline.envs.image_obs import ImageSpec, image_normalizer  # noqa: PLC0415

        image = ImageSpec(*source.sees)
        normalizer = image_normalizer(normalizer, image)
        if not cfg.dataset:   # identity: the source is given raw pixels (0..255)
            normalizer.obs = MinMax(np.full(task.obs_dim + image.pixels, -1.0), np.ones(task.obs_dim + image.pixels))
        source = _make_source(cfg.target, replace(ctx, normalizer=normalizer))   # made again with it
    inputs.update(source_inputs(cfg.target, source))   # its code, and a cvae:RUN's or dapg:PATH's weights
    return Target("source", task, SOURCE_METHOD, cfg.target, "", window, normalizer, (0,), source=source,
                  inputs=inputs, data_kind=data_kind(meta), dataset=dataset, image=image)


def _resolve_run(cfg: EvalConfig, folder: Path, device: torch.device) -> Target:
    from pipeline.sources.base import GaussianSource, SourceContext  # noqa: PLC0415

    try:
        loaded = load_run(folder, device=device)
    except CheckpointError as exc:
        raise StageError(str(exc)) from None
    conf = loaded.config
    from pipeline.envs.registry import task_for_env_id  # noqa: PLC0415

    by_env = task_for_env_id(conf["env_id"]) if conf.get("env_id") else None
    task = _task(cfg.task or conf.get("task") or (by_env.name if by_env else None))
    if conf.get("task") and cfg.task and conf["task"] != cfg.task:
        raise StageError(f"{folder / 'config.json'}: the run was trained for task {conf['task']!r}, "
                         f"not {cfg.task!r}")
    dims = (conf.get("obs_dim"), conf.get("action_dim"))
    if dims != (task.obs_dim, task.action_dim):
        raise StageError(f"{folder / 'config.json'}: obs_dim/action_dim {dims[0]}/{dims[1]} do not match task "
                         f"{task.name} ({task.obs_dim}/{task.action_dim})")
    try:
        window = window_from_dict(conf["window"])
    except (KeyError, TypeError, ValueError) as exc:
        raise StageError(f"{folder / 'config.json'}: 'window' is missing or invalid ({exc})") from None
    policy = loaded.policy
    method = policy.cfg.method
    if cfg.sampler is not None and cfg.sampler != policy.cfg.sampler:
        if not policy.cfg.method_obj.interpolates:
            raise StageError(f"--sampler {cfg.sampler}: only a BRIDGeR run has a sampler to choose; "
                             f"{folder} is a {method} run")
        try:
            policy = Policy(replace(policy.cfg, sampler=cfg.sampler), policy.net)
        except ValueError as exc:
            raise StageError(f"--sampler {cfg.sampler}: {folder}: {exc}") from None
    try:
        policy.cfg.check_steps(cfg.steps)
    except ValueError as exc:
        raise StageError(str(exc)) from None
    ctx = SourceContext(task.name, task.obs_dim, task.action_dim, window.obs_horizon, window.pred_horizon,
                        loaded.normalizer, runs_dir())
    if policy.cfg.uses_source:
        ref = conf.get("source") or "gaussian"
        source = GaussianSource(ctx) if ref == "gaussian" else _make_source(ref, ctx)
    else:  # DDIM starts from N(0, I)
        ref, source = "gaussian", GaussianSource(ctx)
    trained = trained_on(conf)
    meta = _read_meta(trained) if trained is not None else None
    inputs = RunFolder(folder).files
    inputs.update(source_inputs(ref, source))           # the source's code and weights: a0 comes from it
    from pipeline.envs.image_obs import ImageSpec  # noqa: PLC0415

    try:
        image = ImageSpec.from_dict(conf.get("image"))
    except (KeyError, TypeError, ValueError) as exc:
        raise StageError(f"{folder / 'config.json'}: 'image' is invalid ({exc})") from None
    return Target("run", task, method, ref, policy.cfg.interpolant_label, window, loaded.normalizer,
                  cfg.steps, run_dir=folder, policy=policy, source=source, inputs=inputs, image=image,
                  data_kind=conf.get("data_kind") or data_kind(meta), dataset=conf.get("dataset"),
                  coupling=(conf.get("coupling") or "independent") if policy.cfg.method_obj.interpolates else "")


def out_folder(cfg: EvalConfig) -> Path:
    """Where `run(cfg)` writes: --out, else RUN/eval for a run, else $BRIDGER_RUNS/eval-SOURCE."""
    if cfg.out:
        return out_path(cfg.out)
    folder = find_run(cfg.target)
    return folder / "eval" if folder is not None else runs_dir() / f"eval-{ref_slug(cfg.target)}"


MAX_SEED = (2 ** 63 - 1) // 10000 - 1        # seed * 10000 + episode (< 10000) fits in an int64
MAX_STEPS = 100000                           # diffusion steps K (the paper's largest: 80)


def check_config(cfg: EvalConfig) -> None:
    for name in ("episodes", "envs", "env_workers"):
        if getattr(cfg, name) < 1:
            raise StageError(f"--{name.replace('_', '-')}: must be at least 1 (got {getattr(cfg, name)})")
    if not cfg.seeds:
        raise StageError("--seeds: give at least one seed, e.g. --seeds 0,1,2")
    if min(cfg.seeds) < 0:
        raise StageError(f"--seeds: seeds must be >= 0 (got {min(cfg.seeds)})")
    if max(cfg.seeds) > MAX_SEED:
        raise StageError(f"--seeds: seeds must be at most {MAX_SEED} (got {max(cfg.seeds)}): episode keys "
                         f"seed * 10000 + episode are 64-bit integers")
    for option, values in (("--seeds", cfg.seeds), ("--steps", cfg.steps)):
        if len(set(values)) != len(values):
            raise StageError(f"{option}: {','.join(map(str, values))} repeats a value (each would give the same "
                             f"rows twice)")
    if cfg.torch_threads is not None and not 1 <= cfg.torch_threads <= 1024:
        raise StageError(f"--threads {cfg.torch_threads}: must be in [1, 1024]")
    if cfg.steps and max(cfg.steps) > MAX_STEPS:
        raise StageError(f"--steps: K must be at most {MAX_STEPS} (got {max(cfg.steps)})")
    if cfg.episodes > 10000:
        raise StageError(f"--episodes: at most 10000 per seed (episode keys are seed * 10000 + e), got {cfg.episodes}")
    if cfg.rerun_episodes < 0 or cfg.camera_every < 0:
        raise StageError("--rerun-episodes and --camera-every must be >= 0")
    if (cfg.camera is not None or cfg.camera_every) and not cfg.rerun:
        raise StageError("--camera / --camera-every record frames into rollouts.rrd: add --rerun")
    camera_spec(cfg)


def camera_spec(cfg: EvalConfig):
    """The camera frames go into rollouts.rrd with (None: no frames) and how often."""
    every = cfg.camera_every or (1 if cfg.camera is not None else 0)
    if not every:
        return None
    from pipeline.envs.camera import CameraSpec  # noqa: PLC0415

    return CameraSpec.parse(cfg.camera or "free", cfg.camera_size), every


# --- running -------------------------------------------------------------------------------

def _block(cfg: EvalConfig, first: int, count: int, rrd: Path | None, n_rrd: int, progress) -> list[dict]:
    """Episodes first .. first + count - 1 of every K and seed, in a worker process (the target
    is resolved there from its config)."""
    def run_block(device):
        target = resolve(cfg, device)
        return run_episodes(target, target.steps, cfg.seeds, count, cfg.envs, device, rrd, n_rrd, camera_spec(cfg),
                            first=first).to_dicts()
    return with_threads(cfg, run_block)


def _in_workers(cfg: EvalConfig, target, rrd: Path | None, n_rrd: int, on_episode) -> pl.DataFrame:
    """`--env-workers W`: the episodes cut into W contiguous blocks, each stepped in its own
    process (the first also records the Rerun episodes); rows in the one-process order."""
    workers = min(cfg.env_workers, cfg.episodes)
    edges = [round(i * cfg.episodes / workers) for i in range(workers + 1)]
    jobs = [Job(f"episodes {a}..{b - 1}", _block, (cfg, a, b - a, rrd if a == 0 else None, n_rrd if a == 0 else 0))
            for a, b in zip(edges[:-1], edges[1:])]
    results = run_jobs(jobs, workers)
    df = pl.DataFrame([row for job in jobs for row in results[job.label]], schema=SCHEMA, orient="row")
    df = df.sort("steps", "seed", "episode", maintain_order=True)
    for row in df.iter_rows(named=True):     # progress once the blocks are back
        on_episode(EpisodeResult(key=episode_key(row["seed"], row["episode"]), success=row["success"],
                                 subtasks=row["subtasks"], ret=row["return"], length=row["length"],
                                 roughness=row["roughness"]))
    return df


def run(cfg: EvalConfig, progress: Callable[[EpisodeResult, int, int, int], None] | None = None) -> Path:
    """Evaluate; `progress(result, done, total, successes)` after every episode. The domain the
    run or --task belongs to evaluates (stages/domains.py: a grasp run or `task="grasp"` goes to
    stages/grasp.py, which calls progress(None, done, total, rate))."""
    t_start = time.perf_counter()
    domain = evaluation_domain(cfg)
    if domain.evaluate is not None:
        return domain.evaluate(cfg, progress, t_start)
    check_config(cfg)     # the generic evaluation: rollouts in the task's MuJoCo env
    return with_threads(cfg, lambda device: _run(cfg, device, progress, t_start))


def _run(cfg: EvalConfig, device: torch.device, progress, t_start: float) -> Path:
    target = resolve(cfg, device)
    if cfg.sampler is not None and target.kind == "source":
        raise StageError(f"--sampler {cfg.sampler}: a bare source ({cfg.target}) has no sampler; "
                         f"--sampler chooses a BRIDGeR run's")
    final = out_folder(cfg)
    # grasps/splits: task grasp only (stages/grasp.py); env_workers changes where, not what
    ignored = ("overwrite", "replace_stale", "grasps", "splits", "env_workers")
    resolved = {**{k: v for k, v in asdict(cfg).items() if k not in ignored}, "steps": list(target.steps),
                "device": str(device), "window": asdict(target.window), "method": target.method,
                "source": target.source_ref}
    if final.exists() and not cfg.overwrite and manifest_is_current(final, "evaluate", resolved, target.inputs):
        return final  # the same evaluation of the same inputs is already on disk
    task = target.task
    total = len(target.steps) * len(cfg.seeds) * cfg.episodes
    counts = {"done": 0, "succ": 0}

    def on_episode(res: EpisodeResult):
        counts["done"] += 1
        counts["succ"] += int(res.success)
        if progress is not None:
            progress(res, counts["done"], total, counts["succ"])

    with output_lock(final), atomic_dir(final, overwrite=cfg.overwrite or cfg.replace_stale, kinds="evaluate") as tmp:
        try:
            rrd, n_rrd = tmp / "rollouts.rrd" if cfg.rerun else None, min(cfg.rerun_episodes, cfg.episodes)
            if cfg.env_workers > 1:
                df = _in_workers(cfg, target, rrd, n_rrd, on_episode)
            else:
                df = run_episodes(target, target.steps, cfg.seeds, cfg.episodes, cfg.envs, device, rrd, n_rrd,
                                  camera_spec(cfg), on_episode)
        except NonFiniteAction as exc:
            raise StageError(f"{target.run_dir or target.source_ref}: {exc}; no evaluation was written") from None
        df.write_parquet(EvalFolder(tmp).episodes)
        metric = getattr(task, "metric", "success")
        summary = {
            "task": task.name, "method": target.method, "source": target.source_ref,
            "source_kind": source_kind(target.source_ref), "interpolant": target.interpolant,
            "coupling": target.coupling,
            "target": str(target.run_dir or target.source_ref), "kind": target.kind,
            "metric": metric, "episodes": cfg.episodes, "seeds": list(cfg.seeds),
            "window": asdict(target.window), "dataset": target.dataset, "data_kind": target.data_kind,
            "device": str(device), "by_steps": summarize(df, metric),
            **({"note": "a bare source: evaluated with no refinement, K = 0"} if target.kind == "source" else {}),
        }
        if task.subtask_names:   # the fraction of the sub-tasks done (wipe: the cleaned fraction of the mark)
            for k, v in summary["by_steps"].items():
                v["subtasks_fraction_mean"] = v["subtasks_mean"] / len(task.subtask_names)
                if task.fraction_name:
                    v[f"{task.fraction_name}_mean"] = v["subtasks_fraction_mean"]
        write_json(EvalFolder(tmp).summary, summary)
        figures = {f"success_K{k}": v["success_mean"] for k, v in summary["by_steps"].items()}
        write_json(EvalFolder(tmp).manifest, make_manifest("evaluate", resolved, inputs=target.inputs,
                                                        figures=figures, wall_s=time.perf_counter() - t_start))
    return final


