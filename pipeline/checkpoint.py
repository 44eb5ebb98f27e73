"""Model checkpoints: safetensors weights plus a JSON config; no pickles.

A run folder holds
    model.safetensors   the trained network's tensors and the EMA copy's ("ema." prefix)
    config.json         {"policy": PolicyConfig, "net": {"kind", **net config}, "window":
                         {obs_horizon, pred_horizon, action_horizon}, "obs_dim", "action_dim",
                         "task", "dataset", "source", "train": TrainConfig, ...}
    normalizer.json     the dataset statistics actions and observations were scaled with
`load_run` rebuilds the Policy (sampling with the EMA network) and the Normalizer.

A resumable training state (`save_train_state` / `load_train_state`) is one safetensors file:
flat named tensors (weights, EMA, optimizer moments, RNG states) with the JSON the trainer
needs (step counts, history, config) in its header, so one atomic rename commits it.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from pipeline.atomic import atomic_file
from pipeline.errors import UserError
from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.data.normalize import Normalizer
from pipeline.layout import RunFolder
from pipeline.nets import build_net


class CheckpointError(UserError):
    """A run folder that cannot be loaded; the message names the file."""


_atomic = atomic_file


def net_spec(net: torch.nn.Module) -> dict:
    return {"kind": net.kind, **{k: list(v) if isinstance(v, tuple) else v for k, v in asdict(net.cfg).items()}}


def save_run(folder: str | Path, policy: Policy, ema_net: torch.nn.Module, normalizer: Normalizer,
             config: dict) -> None:
    """Write model.safetensors, config.json and normalizer.json into `folder` (each atomically)."""
    folder = Path(folder)
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.net.state_dict().items()}
    tensors.update({f"ema.{k}": v.detach().cpu().contiguous() for k, v in ema_net.state_dict().items()})
    _atomic(folder / RunFolder.WEIGHTS, lambda p: save_file(tensors, str(p)))
    full = {**config, "policy": policy.cfg.to_dict(), "net": net_spec(policy.net)}
    _atomic(folder / RunFolder.CONFIG, lambda p: p.write_text(json.dumps(full, indent=2) + "\n"))
    _atomic(folder / RunFolder.NORMALIZER, lambda p: normalizer.save(p))


@dataclass
class LoadedRun:
    policy: Policy                # policy.net is the EMA network, in eval mode
    normalizer: Normalizer
    config: dict


def load_run(folder: str | Path, device: str | torch.device = "cpu") -> LoadedRun:
    folder = Path(folder)
    for name in (RunFolder.CONFIG, RunFolder.WEIGHTS, RunFolder.NORMALIZER):
        if not (folder / name).is_file():
            raise CheckpointError(f"{folder / name}: missing (is {folder} a training run?)")
    try:
        config = json.loads((folder / RunFolder.CONFIG).read_text())
        if not isinstance(config, dict):
            raise TypeError(f"a JSON {type(config).__name__}, not an object")
        _check_config_types(config)
        pcfg = PolicyConfig.from_dict(config["policy"])
        spec = dict(config["net"])
        net = build_net(spec.pop("kind"), **spec)
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{folder / 'config.json'}: not a valid run config ({exc})") from None
    normalizer = load_normalizer(folder / RunFolder.NORMALIZER, config)
    try:
        tensors = load_file(str(folder / RunFolder.WEIGHTS))
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{folder / 'model.safetensors'}: cannot read ({exc})") from None
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"{folder / 'model.safetensors'}: non-finite values in {len(bad)} tensor(s), "
                              f"first {bad[0]!r} (a diverged or damaged run)")
    ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
    try:
        net.load_state_dict(ema or tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"{folder / 'model.safetensors'}: weights do not match config.json ({exc})") from None
    net = net.to(device).eval()
    return LoadedRun(Policy(pcfg, net), normalizer, config)


_TEXT_KEYS = ("task", "env_id", "source", "dataset", "dataset_path", "data_kind", "cond")


def _check_config_types(config: dict) -> None:
    """The run config's keys that evaluation reads, of the types training writes (TypeError
    naming the key otherwise): names and paths strings (or null), dimensions positive integers."""
    for key in _TEXT_KEYS:
        if config.get(key) is not None and not isinstance(config[key], str):
            raise TypeError(f"{key!r} is {config[key]!r}: expected a string")
    for key in ("obs_dim", "action_dim"):
        value = config.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise TypeError(f"{key!r} is {value!r}: expected a positive integer")


def load_normalizer(path: Path, config: dict) -> Normalizer:
    """normalizer.json, checked: valid JSON, finite bounds with low <= high, and as many
    dimensions as the run's config says (obs_dim, action_dim)."""
    try:
        norm = Normalizer.load(path)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{path}: not a valid normaliser ({type(exc).__name__}: {exc})") from None
    obs_dim = config.get("obs_dim")
    image = config.get("image")
    if obs_dim is not None and isinstance(image, dict):   # a policy that sees: the frame's pixels follow the state
        try:
            obs_dim = int(obs_dim) + 3 * int(image["height"]) * int(image["width"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{path}: config.json's 'image' is invalid ({image!r})") from None
    for name, mm, dim in (("obs", norm.obs, obs_dim), ("action", norm.action, config.get("action_dim"))):
        if mm.low.ndim != 1 or mm.low.shape != mm.high.shape:
            raise CheckpointError(f"{path}: {name} low/high must be two lists of one length "
                                  f"(got shapes {mm.low.shape}, {mm.high.shape})")
        if dim is not None and mm.low.shape[0] != dim:
            raise CheckpointError(f"{path}: {name} has {mm.low.shape[0]} dimensions; config.json says {dim}")
        if not (np.isfinite(mm.low).all() and np.isfinite(mm.high).all()):
            raise CheckpointError(f"{path}: {name} bounds are not all finite")
        if (mm.low > mm.high).any():
            raise CheckpointError(f"{path}: {name} low exceeds high in dimension {int(np.argmax(mm.low > mm.high))}")
    return norm


# ---- resumable training state ---------------------------------------------------------------
STATE_META_KEY = "bridger_train_state"


def save_train_state(path: str | Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """One safetensors file holding the tensors and, in its header metadata, `meta` as JSON,
    written to a temporary name and renamed: the file is the commit point of a checkpoint,
    so a process killed at any moment leaves either the previous state or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    header = {STATE_META_KEY: json.dumps(meta)}
    _atomic(path, lambda p: save_file(tensors, str(p), metadata=header))


def load_train_state(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, meta) written by `save_train_state`; CheckpointError names the file."""
    path = Path(path)
    try:
        with safe_open(str(path), "pt") as f:
            meta = json.loads((f.metadata() or {})[STATE_META_KEY])
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing") from None
    except (KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: no training state in its header ({exc})") from None
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: cannot read ({exc})") from None
    return tensors, meta
