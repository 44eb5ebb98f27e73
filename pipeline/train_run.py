"""A training run on disk: the loop that trains a resolved `Plan` and writes its folder,
checkpointing on the way so that a killed run resumes to the same bits.

Interruption and resume. Until it finishes, a run lives in RUNS/.NAME.partial/; every
`checkpoint_every` steps its whole training state is written to
`.NAME.partial/resume/state.safetensors` (weights, EMA, AdamW moments, torch RNG states, and
in the header the step, the history and the run config) by one atomic rename, with a
readable `resume/state.json` and `train.parquet` beside it. Every batch is a function of
(seed, step) (pipeline.training.BatchOrder) and so is every generator that draws source and
noise samples (seed_for(seed, 1, step, shard)), so a run killed at any moment and resumed
ends with the same weights, bit for bit on the CPU, as an uninterrupted one. The finished
folder is built beside RUNS/NAME and renamed into place.

Data parallel. Under torchrun (WORLD_SIZE > 1) each process takes its shards of the same
global batch: the batch of B windows is cut into world_size × grad_accum micro-batches of
B/(world_size·grad_accum), shard j with its own generator; DistributedDataParallel averages
the gradients. The result depends on the number of shards, not on how they are spread over
processes, so 2 processes with grad_accum 1 equal 1 process with grad_accum 2 (to float
rounding of the gradient average). Only rank 0 writes files.
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import polars as pl
import torch

from pipeline.atomic import atomic_dir
from pipeline.layout import MANIFEST_FILE
from pipeline.bridge.couplings import TrainingPairs
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.checkpoint import CheckpointError, load_train_state, save_run, save_train_state
from pipeline.data.windows import WindowDataset, WindowSpec
from pipeline.errors import UserError
from pipeline.manifest import make_manifest, write_json
from pipeline.nets import build_net, count_params
from pipeline.sources.base import Source
from pipeline.training import BatchOrder, NonFiniteLoss, TrainConfig, Trainer, seed_for

STATE_FILE = Path("resume") / "state.safetensors"
Progress = Callable[[int, int, "dict | None"], None]  # (steps done, total, logged row or None)


class TrainRunError(UserError):
    """A run that cannot be started, resumed or finished as asked."""


def _exists(path: Path) -> TrainRunError:
    return TrainRunError(f"{path}: already exists (pass --overwrite to replace it)")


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

    cfg: object                  # the stage's TrainRunConfig (seed, checkpoint_every, resume, ...)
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
    cond: str = "obs_window_flat"            # the conditioning config.json records (grasps: "pointnet")
    image: dict | None = None                # the camera a policy sees (ImageSpec.to_dict()); None: the state


@dataclass
class TrainOutcome:
    folder: Path
    policy: Policy               # policy.net: the trained (raw) network
    ema_net: torch.nn.Module
    data: WindowDataset
    source: Source | None
    history: list[dict] = field(default_factory=list)


def _history_frame(history: list[dict]) -> pl.DataFrame:
    return pl.DataFrame(history).with_columns(pl.col("step").cast(pl.Int64))


def resume_state(partial: Path, cfg, identity: dict, dist: Dist) -> tuple[dict, dict] | None:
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
        raise TrainRunError(f"{exc}; pass --overwrite to start the run over") from None
    if not cfg.resume:
        raise TrainRunError(f"{partial}: an interrupted run of this name stopped at step {meta['trainer']['step']}; "
                         f"pass --resume to continue it or --overwrite to start over")
    old = meta["config"]
    if old != identity:
        diff = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k))
        raise TrainRunError(f"--resume: {path} was written with different settings: "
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


def execute(plan: Plan, progress: Progress | None = None) -> TrainOutcome:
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
    # which source draw each window is paired with (pipeline/bridge/couplings.py)
    pairs = TrainingPairs(cfg.coupling, source, rows, obs_all, act_all, spec.obs_horizon)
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
                a0 = pairs(take, obs, a1, gen)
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
        raise TrainRunError(f"training stopped: {error}")


def _write_run(plan: Plan, policy: Policy, trainer: Trainer, history: list[dict], figures: dict,
               wall_s: float) -> None:
    """The finished folder, built beside runs/NAME and renamed into place; then the partial goes."""
    meta, folder = plan.meta, plan.folder
    run_config = {
        "window": asdict(plan.spec), "obs_dim": meta["obs_dim"], "action_dim": meta["action_dim"],
        "task": meta.get("task"), "env_id": meta.get("env_id"), "dataset": folder.name,
        "dataset_path": str(folder.resolve()), "source": plan.source_ref, "coupling": plan.cfg.coupling,
        "cond": plan.cond, **({"image": plan.image} if plan.image else {}),
        "train": plan.train_cfg.to_dict(), "ema": trainer.ema.schedule if trainer.ema else None,
        "run": plan.identity,
    }
    losses = {k: v for k, v in history[-1].items() if k == "loss" or k.startswith("loss_")}
    with atomic_dir(plan.final, overwrite=plan.cfg.overwrite, exists=_exists, kinds="train") as tmp:
        save_run(tmp, policy, trainer.ema_net, plan.data.normalizer, run_config)
        _history_frame(history).write_parquet(tmp / "train.parquet")
        write_json(tmp / MANIFEST_FILE, make_manifest("train", plan.identity, inputs=plan.inputs,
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


