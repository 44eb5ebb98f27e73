"""Stage `train`: a dataset (and a source policy) -> $BRIDGER_RUNS/NAME/.

    model.safetensors  the network and its EMA copy (pipeline.checkpoint.save_run)
    config.json        policy, net, window, dims, task, dataset, source and train config
    normalizer.json    the dataset statistics observations and actions were scaled with
    train.parquet      one row per logged step: step, loss, loss_<head>..., lr, time_s
    manifest.json      the run config, sha256 of the dataset's steps.parquet and of the
                       source's weights, wall time, final losses

The model is conditioned on the flattened normalised observation window
cond = obs[:, :obs_horizon] (B, obs_horizon·obs_dim); BRIDGeR and the residual policy start
from a0 = source.sample(obs), DDIM from N(0, I).

Interruption and resume. Until it finishes, a run lives in runs/.NAME.partial/; every
`checkpoint_every` steps its whole training state is written to
`.NAME.partial/resume/state.safetensors` (weights, EMA, AdamW moments, torch RNG states, and
in the header the step, the history and the run config) by one atomic rename, with a
readable `resume/state.json` and `train.parquet` beside it. `--resume` continues from it.
Every batch is a function of (seed, step) (pipeline.training.BatchOrder) and so is every
generator that draws source and noise samples (seed_for(seed, 1, step, shard)), so a run
killed at any moment and resumed ends with the same weights, bit for bit on the CPU, as an
uninterrupted one. The finished folder is built beside runs/NAME and renamed into place.

Data parallel. Under torchrun (WORLD_SIZE > 1) each process takes its shards of the same
global batch: the batch of B windows is cut into world_size × grad_accum micro-batches of
B/(world_size·grad_accum), shard j with its own generator; DistributedDataParallel averages
the gradients. The result depends on the number of shards, not on how they are spread over
processes, so 2 processes with grad_accum 1 equal 1 process with grad_accum 2 (to float
rounding of the gradient average). Only rank 0 writes files.
"""
from __future__ import annotations

import contextlib
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import polars as pl
import torch

from pipeline.bridge.ddim import PREDICTIONS, DDIMConfig
from pipeline.bridge.losses import VELOCITIES
from pipeline.bridge.policy import POLICY_METHODS, Policy, PolicyConfig
from pipeline.bridge.policy import SAMPLERS
from pipeline.bridge.schedules import INTERPOLANTS, Interpolant
from pipeline.checkpoint import CheckpointError, load_train_state, save_run, save_train_state
from pipeline.data.dataset import TABLE_FILE, load_meta
from pipeline.data.steps import DataError
from pipeline.data.windows import WindowDataset, WindowSpec, load_training_data
from pipeline.grasp.model import grasp_windows, is_grasp
from pipeline.nets import NETS as NET_KINDS
from pipeline.nets import build_net, count_params
from pipeline.sources.base import Source, SourceContext, make_source
from pipeline.training import BatchOrder, NonFiniteLoss, TrainConfig, Trainer, seed_for
from stages.common import (StageError, atomic_dir, check_name, check_writable, make_manifest, manifest_is_current,
                           output_lock, runs_dir, sha256_file, source_inputs, write_json)
from stages.datasets import dataset_folder

NETS = ("unet", "mlp", "pointnet")  # pointnet: grasp datasets (PointNet encoder + MLP)
# options that change how a run is carried out, not what it computes
RUNTIME_FIELDS = ("device", "threads", "checkpoint_every", "resume", "overwrite")
STATE_FILE = Path("resume") / "state.safetensors"

Progress = Callable[[int, int, "dict | None"], None]  # (steps done, total, logged row or None)


@dataclass
class TrainRunConfig:
    """What `bridger train` was asked. source None = "gaussian" (the only start DDIM takes)."""

    dataset: str
    method: str = "bridger"
    source: str | None = None
    interpolant: str = "power"
    power: int = 3
    gamma_scale: float = 0.03
    eps_scale: float = 1.0
    velocity: str = PolicyConfig.velocity
    sampler: str = PolicyConfig.sampler
    score: bool | None = None                     # bridger: train the score head (None: policy.default_score)
    times: str = PolicyConfig.times               # bridger: training times, uniform | beta
    prediction: str = DDIMConfig().prediction     # ddim: epsilon | sample | v
    net: str = "unet"
    down_dims: tuple[int, ...] = (256, 512, 1024)
    hidden: int = 256
    depth: int = 3
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    grad_clip: float | None = 1.0
    grad_accum: int = 1
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    windows: int | None = None
    episodes: int | None = None
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500
    device: str = "auto"
    threads: int | None = None
    out: str | None = None
    resume: bool = False
    overwrite: bool = False

    def identity(self) -> dict:
        """The fields that decide the result (what a resumed run must agree on)."""
        d = asdict(self)
        for k in RUNTIME_FIELDS:
            d.pop(k)
        d["down_dims"] = list(d["down_dims"])
        unused = ("hidden", "depth") if self.net == "unet" else ("down_dims",)
        return {**d, **dict.fromkeys(unused)}


@dataclass(frozen=True)
class Dist:
    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def dist_from_env() -> Dist:
    """The torchrun process layout (WORLD_SIZE, RANK, LOCAL_RANK), or one process."""
    return Dist(int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0")),
                int(os.environ.get("LOCAL_RANK", "0")))


@dataclass
class Plan:
    """Everything `cfg` resolves to, checked before anything is written."""

    cfg: TrainRunConfig
    dist: Dist
    device: torch.device
    folder: Path                 # the dataset
    meta: dict
    policy_cfg: PolicyConfig
    train_cfg: TrainConfig
    spec: WindowSpec
    net_kwargs: dict
    data: WindowDataset
    source_ref: str
    source: Source | None
    inputs: dict[str, Path]      # manifest inputs: the dataset's steps.parquet, the source's weights
    identity: dict               # the run config that a resume must match
    final: Path
    partial: Path
    state: tuple[dict, dict] | None = None   # an interrupted run's (tensors, meta) to continue


@dataclass
class TrainOutcome:
    folder: Path
    policy: Policy               # policy.net: the trained (raw) network
    ema_net: torch.nn.Module
    data: WindowDataset
    source: Source | None
    history: list[dict] = field(default_factory=list)


# ---- resolving the options (every check before anything touches the disk) ----------------------
def _choice(option: str, value: str, allowed) -> None:
    if value not in allowed:
        raise StageError(f"{option} {value!r}: expected one of {', '.join(allowed)}")


def resolve_device(name: str, dist: Dist) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name != "cpu" and not re.fullmatch(r"cuda(:\d+)?", name):
        raise StageError(f"--device {name!r}: expected auto, cpu, cuda or cuda:N")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise StageError(f"--device {name}: CUDA is not available on this machine")
        if dist.world > 1:  # one GPU per process
            return torch.device("cuda", dist.local_rank)
    return torch.device(name)


def _dataset(ref: str) -> Path:
    path = Path(ref)
    if (path / "meta.json").is_file():
        return path
    if os.sep in ref or ref.startswith("."):
        raise StageError(f"DATASET {ref}: no dataset folder there (no meta.json)")
    return dataset_folder(ref)


def _policy_config(cfg: TrainRunConfig) -> PolicyConfig:
    _choice("--method", cfg.method, POLICY_METHODS)
    _choice("--interpolant", cfg.interpolant, INTERPOLANTS)
    _choice("--velocity", cfg.velocity, tuple(VELOCITIES))
    _choice("--sampler", cfg.sampler, SAMPLERS)
    _choice("--prediction", cfg.prediction, PREDICTIONS)
    try:
        interp = Interpolant(kind=cfg.interpolant, power=cfg.power, gamma_scale=cfg.gamma_scale,
                             eps_scale=cfg.eps_scale)
    except ValueError as exc:
        raise StageError(f"--gamma-scale/--eps-scale: {exc}") from None
    try:
        return PolicyConfig(method=cfg.method, interpolant=interp, velocity=cfg.velocity, score=cfg.score,
                            times=cfg.times, sampler=cfg.sampler, ddim=DDIMConfig(prediction=cfg.prediction))
    except ValueError as exc:
        raise StageError(f"--sampler {cfg.sampler} --velocity {cfg.velocity}: {exc}") from None


def _train_config(cfg: TrainRunConfig, dist: Dist) -> TrainConfig:
    for option, value, low in (("--steps", cfg.steps, 1), ("--batch-size", cfg.batch_size, 1),
                               ("--grad-accum", cfg.grad_accum, 1), ("--log-every", cfg.log_every, 1),
                               ("--checkpoint-every", cfg.checkpoint_every, 1),
                               ("--warmup-steps", cfg.warmup_steps, 0), ("--seed", cfg.seed, 0)):
        if value < low:
            raise StageError(f"{option} must be at least {low} (got {value})")
    if not cfg.lr > 0:
        raise StageError(f"--lr must be > 0 (got {cfg.lr})")
    shards = dist.world * cfg.grad_accum
    if cfg.batch_size % shards:
        raise StageError(f"--batch-size {cfg.batch_size}: must divide into {dist.world} processes × "
                         f"--grad-accum {cfg.grad_accum} = {shards} equal micro-batches")
    return TrainConfig(steps=cfg.steps, batch_size=cfg.batch_size, lr=cfg.lr, weight_decay=cfg.weight_decay,
                       warmup_steps=cfg.warmup_steps, seed=cfg.seed, grad_clip=cfg.grad_clip,
                       log_every=cfg.log_every, grad_accum=cfg.grad_accum)


def _window(cfg: TrainRunConfig) -> WindowSpec:
    try:
        return WindowSpec(cfg.obs_horizon, cfg.pred_horizon, cfg.action_horizon)
    except ValueError as exc:
        raise StageError(f"--obs-horizon/--pred-horizon/--action-horizon: {exc}") from None


def _load_data(folder: Path, meta: dict, cfg: TrainRunConfig, spec: WindowSpec) -> WindowDataset:
    if cfg.episodes is not None and not 1 <= cfg.episodes <= meta["num_episodes"]:
        raise StageError(f"--episodes {cfg.episodes}: {folder} has {meta['num_episodes']} episodes")
    def load(**kw):
        if is_grasp(meta):  # grasp normaliser: isotropic points, min-max grasps
            return grasp_windows(folder, meta, **kw)
        return load_training_data(folder, spec, **kw)

    try:
        data = load(episodes=cfg.episodes, seed=cfg.seed)
        if cfg.windows is not None:
            if not 1 <= cfg.windows <= len(data):
                raise StageError(f"--windows {cfg.windows}: {folder} gives {len(data)} windows "
                                 f"with these horizons{' and --episodes' if cfg.episodes else ''}")
            data = load(windows=cfg.windows, episodes=cfg.episodes, seed=cfg.seed)
    except (DataError, KeyError) as exc:
        raise StageError(f"{folder}: {exc}") from None
    return data


def _net_kwargs(cfg: TrainRunConfig, meta: dict, spec: WindowSpec, heads) -> dict:
    _choice("--net", cfg.net, NETS)
    common = dict(action_dim=meta["action_dim"], horizon=spec.pred_horizon,
                  cond_dim=spec.obs_horizon * meta["obs_dim"], heads=tuple(heads))
    if cfg.net == "unet":
        return {**common, "down_dims": tuple(cfg.down_dims)}
    return {**common, "hidden": cfg.hidden, "depth": cfg.depth}


def _check_net(cfg: TrainRunConfig, kwargs: dict) -> None:
    """Validate the net's config (its __post_init__) without building the net."""
    try:
        NET_KINDS[cfg.net][0](**kwargs)
    except (ValueError, TypeError) as exc:
        shape = f"--down-dims {','.join(map(str, cfg.down_dims))}" if cfg.net == "unet" else f"--hidden {cfg.hidden}"
        raise StageError(f"--net {cfg.net} with --pred-horizon {cfg.pred_horizon} and {shape}: {exc}") from None


def _source(cfg: TrainRunConfig, meta: dict, spec: WindowSpec, data: WindowDataset,
            device: torch.device) -> tuple[str, Source | None]:
    ref = cfg.source or "gaussian"
    if cfg.method == "ddim":
        if ref != "gaussian":
            raise StageError(f"--source {ref}: --method ddim starts from N(0, I) noise and takes no source")
        return ref, None
    ctx = SourceContext(task=meta.get("task"), obs_dim=meta["obs_dim"], action_dim=meta["action_dim"],
                        obs_horizon=spec.obs_horizon, pred_horizon=spec.pred_horizon,
                        normalizer=data.normalizer, runs_dir=runs_dir())
    try:
        source = make_source(ref, ctx)
        if hasattr(source, "to"):
            source = source.to(device) or source
        obs = torch.zeros(2, spec.obs_horizon, meta["obs_dim"], device=device)
        with torch.no_grad():
            out = source.sample(obs, torch.Generator(device=device).manual_seed(0))
    except StageError:
        raise
    except (ValueError, KeyError, TypeError, OSError, RuntimeError) as exc:
        raise StageError(f"--source {ref}: {exc}") from None
    want = (2, spec.pred_horizon, meta["action_dim"])
    if tuple(out.shape) != want:
        raise StageError(f"--source {ref}: gives action chunks of shape {tuple(out.shape)[1:]}; "
                         f"this dataset and --pred-horizon need {want[1:]}")
    return ref, source


def default_name(cfg: TrainRunConfig, dataset_name: str) -> str:
    parts = [dataset_name, cfg.method]
    if cfg.method == "bridger" and cfg.velocity != PolicyConfig.velocity:
        parts.append(cfg.velocity)
    if cfg.method == "ddim" and cfg.prediction != DDIMConfig().prediction:
        parts.append(cfg.prediction)
    if cfg.method != "ddim":
        parts.append((cfg.source or "gaussian").partition(":")[0])
    return "-".join(parts + [f"s{cfg.seed}"])


# ---- the run --------------------------------------------------------------------------------------
def _history_frame(history: list[dict]) -> pl.DataFrame:
    return pl.DataFrame(history).with_columns(pl.col("step").cast(pl.Int64))


def _resume_state(partial: Path, cfg: TrainRunConfig, identity: dict, dist: Dist) -> tuple[dict, dict] | None:
    """The interrupted run's (tensors, meta) if one may be continued; None to start afresh."""
    path = partial / STATE_FILE
    if not path.is_file():
        if partial.exists() and dist.main:  # killed before its first checkpoint: nothing to keep
            shutil.rmtree(partial, ignore_errors=True)
        return None
    if cfg.overwrite and not cfg.resume:
        if dist.main:
            shutil.rmtree(partial, ignore_errors=True)
        return None
    try:
        tensors, meta = load_train_state(path)
    except CheckpointError as exc:
        raise StageError(f"{exc}; pass --overwrite to start the run over") from None
    if not cfg.resume:
        raise StageError(f"{partial}: an interrupted run of this name stopped at step {meta['trainer']['step']}; "
                         f"pass --resume to continue it or --overwrite to start over")
    old = meta["config"]
    if old != identity:
        diff = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
        raise StageError(f"--resume: {path} was written with different settings: "
                         + "; ".join(f"{k} {old.get(k)!r} there, {identity.get(k)!r} now" for k in diff))
    return tensors, meta


def _checkpoint(partial: Path, trainer: Trainer, identity: dict, history: list[dict], wall_s: float) -> None:
    tensors, trainer_meta = trainer.state()
    save_train_state(partial / STATE_FILE, tensors,
                     {"version": 1, "config": identity, "trainer": trainer_meta, "history": history,
                      "wall_s": wall_s})
    write_json(partial / STATE_FILE.with_suffix(".json"),
               {"step": trainer.step, "steps": identity["steps"], "wall_s": wall_s,
                "note": "a readable summary; state.safetensors (header and tensors) is what --resume reads"})
    _history_frame(history).write_parquet(partial / "train.parquet")


def train_and_save(cfg: TrainRunConfig, progress: Progress | None = None) -> TrainOutcome:
    """Train as `cfg` says and write runs/NAME/ (rank 0); the in-memory result with it."""
    dist = dist_from_env()
    if cfg.threads is not None:
        if cfg.threads < 1:
            raise StageError(f"--threads must be at least 1 (got {cfg.threads})")
        torch.set_num_threads(cfg.threads)
    folder = _dataset(cfg.dataset)
    try:
        meta = load_meta(folder)
    except DataError as exc:
        raise StageError(str(exc)) from None
    if is_grasp(meta):  # one cloud in, one grasp out, PointNet-conditioned net (stages/grasp.py)
        from stages.grasp import grasp_train_config  # noqa: PLC0415
        cfg = grasp_train_config(cfg)
    pcfg = _policy_config(cfg)
    tcfg = _train_config(cfg, dist)
    spec = _window(cfg)
    net_kwargs = _net_kwargs(cfg, meta, spec, pcfg.heads)
    _check_net(cfg, net_kwargs)
    device = resolve_device(cfg.device, dist)
    name = check_name("--out", cfg.out or default_name(cfg, folder.name))
    final, partial = runs_dir() / name, runs_dir() / f".{name}.partial"
    check_writable(runs_dir())
    if final.exists() and not (cfg.overwrite or cfg.resume):
        raise StageError(f"{final}: already exists (pass --overwrite to replace it)")
    data = _load_data(folder, meta, cfg, spec)
    ref, source = _source(cfg, meta, spec, data, device)
    inputs = {"steps": folder / TABLE_FILE, **source_inputs(ref, source)}
    identity = {**cfg.identity(), "source": ref, "dataset": str(folder.resolve()),
                "inputs": {k: sha256_file(p) for k, p in inputs.items()}}

    if final.exists() and not cfg.overwrite:
        if cfg.resume and manifest_is_current(final, "train", identity, inputs):
            if dist.main:  # killed between renaming the run into place and tidying up
                shutil.rmtree(partial, ignore_errors=True)
            raise StageError(f"{final}: already finished with these settings (nothing to resume); "
                             f"pass --overwrite to train it again")
        raise StageError(f"{final}: already exists (pass --overwrite to replace it)")
    state = _resume_state(partial, cfg, identity, dist)
    if dist.main:  # what a run killed while writing its final folder left (stages.common.atomic_dir)
        for stale in runs_dir().glob(f".{name}.tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)

    if dist.world > 1 and not torch.distributed.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        own_group = True
    else:
        own_group = False
    plan = Plan(cfg, dist, device, folder, meta, pcfg, tcfg, spec, net_kwargs, data, ref, source, inputs,
                identity, final, partial, state)
    try:
        with output_lock(final) if dist.main else contextlib.nullcontext():
            return _run(plan, progress)
    finally:
        if own_group:
            torch.distributed.destroy_process_group()


def _run(plan: Plan, progress: Progress | None) -> TrainOutcome:
    cfg, dist, device, spec, data, source = plan.cfg, plan.dist, plan.device, plan.spec, plan.data, plan.source
    tcfg = plan.train_cfg
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    net = build_net(cfg.net, **plan.net_kwargs).to(device)
    policy = Policy(plan.policy_cfg, net)
    forward = net
    if dist.world > 1:
        forward = torch.nn.parallel.DistributedDataParallel(
            net, device_ids=[device.index] if device.type == "cuda" else None)
    trainer = Trainer(policy, tcfg, forward)
    history, wall_before = [], 0.0
    if plan.state is not None:
        tensors, smeta = plan.state
        trainer.load_state(tensors, smeta["trainer"])
        history, wall_before = smeta["history"], float(smeta["wall_s"])

    # the data lives on the device; a batch is two gathers there
    rows = torch.from_numpy(data.rows).to(device)          # (W, H) row indices
    obs_all = torch.from_numpy(data.obs).to(device)        # (N, O) normalised
    act_all = torch.from_numpy(data.action).to(device)     # (N, A) normalised
    order = BatchOrder(len(data), tcfg.batch_size, cfg.seed)
    micro = tcfg.batch_size // (dist.world * tcfg.grad_accum)
    gens = [torch.Generator(device=device) for _ in range(tcfg.grad_accum)]

    def micro_batches(step: int):
        idx = order.indices(step)                          # (B,) the global batch
        for a in range(tcfg.grad_accum):
            shard = dist.rank * tcfg.grad_accum + a
            take = torch.from_numpy(idx[shard * micro:(shard + 1) * micro]).to(device)
            r = rows[take]                                 # (b, H)
            obs = obs_all[r[:, :spec.obs_horizon]]         # (b, To, O)
            a1 = act_all[r]                                # (b, H, A)
            gen = gens[a].manual_seed(seed_for(cfg.seed, 1, step, shard))
            with torch.no_grad():
                a0 = source.sample(obs, gen) if source is not None else None
            yield a1, obs.reshape(micro, -1), a0, gen

    if progress is not None:
        progress(trainer.step, tcfg.steps, history[-1] if history else None)
    t_loop = time.perf_counter()
    first_step = trainer.step
    for step in range(trainer.step, tcfg.steps):
        out = trainer.train_step(micro_batches(step), tcfg.grad_accum)
        row = None
        done = step + 1
        checkpoint = dist.main and done % cfg.checkpoint_every == 0 and done < tcfg.steps
        if step % tcfg.log_every == 0 or step == tcfg.steps - 1 or checkpoint:
            _check_finite(trainer, checkpoint or step == tcfg.steps - 1, dist, device)
        if step % tcfg.log_every == 0 or step == tcfg.steps - 1:
            row = _log_row(step, out, dist, device, wall_before + time.perf_counter() - t_start)
            history.append(row)
        if checkpoint:
            _checkpoint(plan.partial, trainer, plan.identity, history, wall_before + time.perf_counter() - t_start)
        if progress is not None:
            progress(done, tcfg.steps, row)
    loop_s = time.perf_counter() - t_loop
    net.eval()

    if dist.main:
        figures = {"steps": tcfg.steps, "params": count_params(net), "windows": len(data),
                   "world_size": dist.world, "device": str(device),
                   "samples_per_s": (tcfg.steps - first_step) * tcfg.batch_size / max(loop_s, 1e-9)}
        _write_run(plan, policy, trainer, history, figures, wall_before + time.perf_counter() - t_start)
    return TrainOutcome(plan.final, policy, trainer.ema_net, data, source, history)


def _check_finite(trainer: Trainer, weights: bool, dist: Dist, device: torch.device) -> None:
    """Stop a diverged run before it logs, checkpoints or saves anything non-finite: the last
    good checkpoint stays for --resume, and no finished run is written. Under torchrun every
    process stops together (one all-reduce of the flag)."""
    error = None
    try:
        trainer.check_finite(weights)
    except NonFiniteLoss as exc:
        error = exc
    if dist.world > 1:
        flag = torch.tensor([0 if error is None else 1], device=device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        if int(flag.item()) and error is None:
            error = NonFiniteLoss(trainer.step - 1, float("nan"), "another process's loss")
    if error is not None:
        raise StageError(f"training stopped: {error}")


def _write_run(plan: Plan, policy: Policy, trainer: Trainer, history: list[dict], figures: dict,
               wall_s: float) -> None:
    """The finished folder, built beside runs/NAME and renamed into place; then the partial goes."""
    meta, folder = plan.meta, plan.folder
    run_config = {
        "window": asdict(plan.spec), "obs_dim": meta["obs_dim"], "action_dim": meta["action_dim"],
        "task": meta.get("task"), "env_id": meta.get("env_id"), "dataset": folder.name,
        "dataset_path": str(folder.resolve()), "source": plan.source_ref,
        "cond": "pointnet" if is_grasp(meta) else "obs_window_flat",
        "train": plan.train_cfg.to_dict(), "ema": trainer.ema.schedule if trainer.ema else None,
        "run": plan.identity,
    }
    losses = {k: v for k, v in history[-1].items() if k == "loss" or k.startswith("loss_")}
    with atomic_dir(plan.final, overwrite=plan.cfg.overwrite) as tmp:
        save_run(tmp, policy, trainer.ema_net, plan.data.normalizer, run_config)
        _history_frame(history).write_parquet(tmp / "train.parquet")
        write_json(tmp / "manifest.json", make_manifest("train", plan.identity, inputs=plan.inputs,
                                                        figures={**losses, **figures}, wall_s=wall_s))
    shutil.rmtree(plan.partial, ignore_errors=True)


def _log_row(step: int, out: dict, dist: Dist, device: torch.device, wall_s: float) -> dict:
    """The logged losses, averaged over every process (one all-reduce, on log steps only)."""
    keys = [k for k in out if k not in ("lr",)]
    values = torch.stack([torch.as_tensor(out[k], dtype=torch.float32, device=device) for k in keys])
    if dist.world > 1:
        torch.distributed.all_reduce(values)
        values = values / dist.world
    return {"step": step, **dict(zip(keys, values.tolist())), "lr": out["lr"], "time_s": wall_s}


def run(cfg: TrainRunConfig, progress: Progress | None = None) -> Path:
    """Train a policy on `cfg.dataset`; return the run folder."""
    return train_and_save(cfg, progress).folder
