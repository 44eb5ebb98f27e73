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

Interruption, resume and data-parallel training under torchrun: pipeline/train_run.py.
"""
from __future__ import annotations

import contextlib
import shutil
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from pipeline.bridge.couplings import COUPLINGS, has_posterior
from pipeline.bridge.ddim import PREDICTIONS, DDIMConfig
from pipeline.bridge.losses import VELOCITIES
from pipeline.bridge import methods
from pipeline.bridge.policy import SAMPLERS, PolicyConfig
from pipeline.bridge.schedules import INTERPOLANTS, Interpolant
from pipeline.data.dataset import TABLE_FILE, load_meta
from pipeline.data.steps import DataError
from pipeline.data.windows import WindowDataset, WindowSpec
from pipeline.manifest import manifest_is_current, sha256_file, source_inputs
from pipeline.nets import NETS as NET_KINDS
from pipeline.sources import Source, SourceContext, make_source
from pipeline.store import check_name, check_writable, find_dataset, output_lock, runs_dir
from pipeline.store import device as resolve_device
from pipeline.train_run import Dist, Plan, Progress, TrainOutcome, dist_from_env, execute, resume_state
from pipeline.training import TrainConfig
from stages.common import StageError, check_out
from stages.configs import RUNTIME_FIELDS, TrainRunConfig  # the config, light: the CLI reads its defaults
from stages.domains import domain_of
from pipeline.layout import MANIFEST_FILE

NETS = ("unet", "mlp", "pointnet", "image")  # pointnet: grasp datasets (PointNet encoder + MLP);
#                                             image: --image CAMERA (CNN encoder + MLP, pipeline/nets/image.py)
KIND = "train"   # --overwrite replaces only an earlier training run (its manifest.json's stage)


# ---- resolving the options (every check before anything touches the disk) ----------------------
def _choice(option: str, value: str, allowed) -> None:
    if value not in allowed:
        raise StageError(f"{option} {value!r}: expected one of {', '.join(allowed)}")


def _policy_config(cfg: TrainRunConfig) -> PolicyConfig:
    _choice("--method", cfg.method, methods.names())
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
    domain = domain_of(meta)

    def load(**kw):
        if cfg.image is not None:   # the camera's frames packed into every observation
            from pipeline.data.image_windows import load_image_windows  # noqa: PLC0415

            return load_image_windows(folder, spec, cfg.image, **kw)[0]
        return domain.load_windows(folder, meta, spec, **kw)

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
    common = dict(action_dim=methods.get_method(cfg.method).net_action_dim(meta["action_dim"]), horizon=spec.pred_horizon,
                  cond_dim=spec.obs_horizon * meta["obs_dim"], heads=tuple(heads))
    if cfg.net == "unet":
        return {**common, "down_dims": tuple(cfg.down_dims)}
    if cfg.net == "image":
        image = _image_spec(cfg, meta)
        return {**common, "cond_dim": spec.obs_horizon * (meta["obs_dim"] + image.pixels),
                "state_dim": meta["obs_dim"], "obs_horizon": spec.obs_horizon, "image_height": image.height,
                "image_width": image.width, "hidden": cfg.hidden, "depth": cfg.depth}
    return {**common, "hidden": cfg.hidden, "depth": cfg.depth}


def _image_spec(cfg: TrainRunConfig, meta: dict):
    """The --image camera's ImageSpec from the dataset's meta.json (StageError where it has none)."""
    from pipeline.data.image_windows import image_spec_of  # noqa: PLC0415

    try:
        return image_spec_of(meta, cfg.image, cfg.dataset)
    except DataError as exc:
        raise StageError(f"--image {cfg.image}: {exc}") from None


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
    if not methods.get_method(cfg.method).uses_source:
        if ref != "gaussian":
            raise StageError(f"--source {ref}: --method {cfg.method} starts from N(0, I) noise and takes no source")
        _check_coupling(cfg, ref, None)
        return ref, None
    ctx = SourceContext(task=meta.get("task"), obs_dim=meta["obs_dim"], action_dim=meta["action_dim"],
                        obs_horizon=spec.obs_horizon, pred_horizon=spec.pred_horizon,
                        normalizer=data.normalizer, runs_dir=runs_dir())
    try:
        source = make_source(ref, ctx)
        if hasattr(source, "to"):
            source = source.to(device) or source
        obs = torch.zeros(2, spec.obs_horizon, data.obs.shape[-1], device=device)   # packed where it sees
        with torch.no_grad():
            out = source.sample(obs, torch.Generator(device=device).manual_seed(0))
    except StageError:
        raise
    except (ValueError, KeyError, TypeError, OSError, RuntimeError) as exc:
        raise StageError(f"--source {ref}: {exc}") from None
    if cfg.image is not None and not getattr(source, "accepts_image_obs", False):
        raise StageError(f"--source {ref} with --image {cfg.image}: this source reads the state vector only and "
                         f"cannot take an observation that sees (the frame packed after the state); "
                         f"gaussian and the wipe task's heuristic can")
    sees = getattr(source, "sees", None)        # a source that reads a frame itself (a CVAE that sees)
    if cfg.image is not None and sees is not None:
        image = _image_spec(cfg, meta)
        if tuple(sees) != (image.camera, image.height, image.width):
            raise StageError(f"--source {ref} reads camera {sees[0]!r} at {sees[1]}x{sees[2]}; --image {cfg.image} "
                             f"packs camera {image.camera!r} at {image.height}x{image.width}")
    want = (2, spec.pred_horizon, meta["action_dim"])
    if tuple(out.shape) != want:
        raise StageError(f"--source {ref}: gives action chunks of shape {tuple(out.shape)[1:]}; "
                         f"this dataset and --pred-horizon need {want[1:]}")
    _check_coupling(cfg, ref, source)
    return ref, source


def _check_coupling(cfg: TrainRunConfig, ref: str, source) -> None:
    _choice("--coupling", cfg.coupling, COUPLINGS)
    if cfg.coupling == "independent":
        return
    if not methods.get_method(cfg.method).interpolates:
        raise StageError(f"--coupling {cfg.coupling}: pairs BRIDGeR's source draws with the demonstrations; "
                         f"--method {cfg.method} trains with the independent one")
    if cfg.coupling == "posterior" and not has_posterior(source):
        raise StageError(f"--coupling posterior: --source {ref} has no encoder q(z | a1, obs); it needs a CVAE "
                         f"source (cvae:RUN, optionally +noise/+blend)")


def is_current(tcfg: TrainRunConfig) -> bool:
    """Whether runs/NAME holds a finished run of exactly `tcfg`: its manifest has the identity
    and input hashes stages.train would write (resolved the way train_and_save resolves them)."""
    final = runs_dir() / tcfg.out
    if not (final / MANIFEST_FILE).is_file():
        return False
    tcfg, folder, meta = _prepare(tcfg)
    spec = _window(tcfg)
    data = _load_data(folder, meta, tcfg, spec)
    ref, source = _source(tcfg, meta, spec, data, torch.device("cpu"))
    inputs, identity = _inputs_and_identity(tcfg, folder, ref, source)
    return manifest_is_current(final, "train", identity, inputs)


def _prepare(cfg: TrainRunConfig) -> tuple[TrainRunConfig, Path, dict]:
    """The dataset folder and meta.json of `cfg`, and `cfg` as its domain resolves it
    (stages/domains.py: the window, horizons not given from the task's; a grasp dataset's one
    cloud in, one grasp out and PointNet-conditioned net: stages/grasp.py)."""
    folder = find_dataset(cfg.dataset)
    meta = load_meta(folder)
    cfg = domain_of(meta).train_config(cfg, meta)
    if cfg.image is not None:      # a policy that sees trains the image net (pipeline/nets/image.py)
        if cfg.net not in ("image", TrainRunConfig.net):
            raise StageError(f"--image {cfg.image} trains the image net; --net {cfg.net} cannot see")
        cfg = replace(cfg, net="image")
    elif cfg.net == "image":
        raise StageError("--net image: needs --image CAMERA (the dataset's camera frames it sees)")
    return cfg, folder, meta


def _inputs_and_identity(cfg: TrainRunConfig, folder: Path, ref: str, source) -> tuple[dict, dict]:
    """The manifest's inputs (the dataset's table, the source's code and weights) and the run's
    identity: the config that decides the result, with the input hashes in it."""
    inputs = {"steps": folder / TABLE_FILE, **source_inputs(ref, source)}
    if cfg.image is not None:             # the frames it sees are an input like the table
        from pipeline.data.extras import frames_path  # noqa: PLC0415

        inputs["frames"] = frames_path(folder, cfg.image)
    identity = {**cfg.identity(), "source": ref, "dataset": str(folder.resolve()),
                "inputs": {k: sha256_file(p) for k, p in inputs.items()}}
    return inputs, identity


def default_name(cfg: TrainRunConfig, dataset_name: str) -> str:
    extra = methods.get_method(cfg.method).run_name_parts(cfg, PolicyConfig.velocity, DDIMConfig().prediction)
    return "-".join([dataset_name, cfg.method, *extra, f"s{cfg.seed}"])


# ---- the run --------------------------------------------------------------------------------------
def train_and_save(cfg: TrainRunConfig, progress: Progress | None = None) -> TrainOutcome:
    """Train as `cfg` says and write runs/NAME/ (rank 0); the in-memory result with it."""
    dist = dist_from_env()
    if cfg.threads is not None:
        if cfg.threads < 1:
            raise StageError(f"--threads must be at least 1 (got {cfg.threads})")
        torch.set_num_threads(cfg.threads)
    cfg, folder, meta = _prepare(cfg)
    pcfg = _policy_config(cfg)
    tcfg = _train_config(cfg, dist)
    spec = _window(cfg)
    net_kwargs = _net_kwargs(cfg, meta, spec, pcfg.heads)
    _check_net(cfg, net_kwargs)
    device = resolve_device(cfg.device, dist.local_rank if dist.world > 1 else None)
    name = check_name("--out", cfg.out or default_name(cfg, folder.name))
    final, partial = runs_dir() / name, runs_dir() / f".{name}.partial"
    check_writable(runs_dir())
    with contextlib.ExitStack() as held:
        if dist.main:       # the lock before anything of this run's is looked at or removed
            held.enter_context(output_lock(final))
        return _train_locked(cfg, dist, device, folder, meta, pcfg, tcfg, spec, net_kwargs, final, partial,
                             progress)


def _train_locked(cfg: TrainRunConfig, dist: Dist, device: torch.device, folder: Path, meta: dict,
                  pcfg: PolicyConfig, tcfg: TrainConfig, spec: WindowSpec, net_kwargs: dict, final: Path,
                  partial: Path, progress: Progress | None) -> TrainOutcome:
    """train_and_save once rank 0 holds the output lock of `final`."""
    if cfg.overwrite or not (cfg.resume and final.is_dir()):
        # without --overwrite: nothing may be there; with it: only an earlier training run
        check_out(final, cfg.overwrite, KIND)
    data = _load_data(folder, meta, cfg, spec)
    pcfg = pcfg.method_obj.bind_data(pcfg, data.normalizer)
    ref, source = _source(cfg, meta, spec, data, device)
    inputs, identity = _inputs_and_identity(cfg, folder, ref, source)

    if final.exists() and not cfg.overwrite:
        if cfg.resume and manifest_is_current(final, "train", identity, inputs):
            if dist.main:  # killed between renaming the run into place and tidying up
                shutil.rmtree(partial, ignore_errors=True)
            raise StageError(f"{final}: already finished with these settings (nothing to resume); "
                             f"pass --overwrite to train it again")
        raise StageError(f"{final}: already exists (pass --overwrite to replace it)")
    state = resume_state(partial, cfg, identity, dist)

    if dist.world > 1 and not torch.distributed.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        own_group = True
    else:
        own_group = False
    image = _image_spec(cfg, meta).to_dict() if cfg.image is not None else None
    plan = Plan(cfg, dist, device, folder, meta, pcfg, tcfg, spec, net_kwargs, data, ref, source, inputs,
                identity, final, partial, state, cond="image_window_flat" if image else domain_of(meta).cond,
                image=image)
    try:
        return execute(plan, progress)
    finally:
        if own_group:
            torch.distributed.destroy_process_group()


def run(cfg: TrainRunConfig, progress: Progress | None = None) -> Path:
    """Train a policy on `cfg.dataset`; return the run folder."""
    return train_and_save(cfg, progress).folder
