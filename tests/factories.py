"""Builders the test modules share: tiny datasets, runs, evaluations, recordings and source
files, made the same way wherever a test needs one (tests/cli.py is the CLI they call)."""
from __future__ import annotations

import copy
import json
import pickle
from pathlib import Path

import h5py
import numpy as np
import polars as pl
import torch
from gymnasium.envs.registration import EnvSpec

from pipeline.bridge.policy import Policy, PolicyConfig
from pipeline.checkpoint import save_run
from pipeline.data.dataset import build_meta, write_dataset
from pipeline.data.normalize import MinMax, Normalizer
from pipeline.data.steps import Episode, Steps
from pipeline.nets import build_net

# ---- `bridger train` on a tiny dataset ------------------------------------------------------------
# tiny nets, one CPU thread (the machine is shared; a bitwise comparison needs one setting)
MLP = ["--net", "mlp", "--hidden", "32", "--depth", "1", "--threads", "1"]
SHORT = ["--obs-horizon", "2", "--pred-horizon", "8", "--action-horizon", "4"]


def write_tiny_dataset(root: Path, name: str = "tiny", episodes: int = 4, length: int = 20) -> Path:
    """A few short episodes, obs_dim 3, action_dim 2, written as `bridger ingest` would."""
    rng = np.random.default_rng(0)
    eps = []
    for e in range(episodes):
        t = np.linspace(0, 1, length)[:, None]
        obs = np.concatenate([np.sin(3 * t + e), np.cos(2 * t), t], 1) + 0.01 * rng.standard_normal((length, 3))
        act = np.concatenate([np.sin(3 * t + e + 0.1), t ** 2], 1)
        eps.append(Episode.build(obs, act))
    steps = Steps.from_episodes(eps, fps=10)
    folder = root / name
    folder.mkdir(parents=True)
    write_dataset(folder, steps, build_meta(steps, name, 10, {"source": "test"}))
    return folder


# ---- runs and evaluations on adroit-door ----------------------------------------------------------
DOOR_OBS, DOOR_ACT = 39, 28  # adroit-door


def fake_normalizer(obs_dim=DOOR_OBS, action_dim=DOOR_ACT) -> Normalizer:
    return Normalizer(MinMax(-2 * np.ones(obs_dim), 2 * np.ones(obs_dim)),
                      MinMax(-np.ones(action_dim), np.ones(action_dim)))


def tiny_run(folder: Path, method="bridger", sampler="ode", obs_dim=DOOR_OBS, action_dim=DOOR_ACT,
             task="adroit-door", window=(2, 8, 4), dataset=None) -> Path:
    """A tiny untrained MLP policy saved as a run (it need not be good)."""
    torch.manual_seed(0)
    pcfg = PolicyConfig(method=method, sampler=sampler)
    net = build_net("mlp", action_dim=action_dim, horizon=window[1], cond_dim=window[0] * obs_dim, hidden=32,
                    depth=1, time_embed_dim=16, heads=pcfg.heads)
    folder.mkdir(parents=True)
    config = {"window": dict(zip(("obs_horizon", "pred_horizon", "action_horizon"), window)), "task": task,
              "source": "gaussian", "obs_dim": obs_dim, "action_dim": action_dim}
    if dataset:
        config["dataset"] = dataset
    save_run(folder, Policy(pcfg, net), copy.deepcopy(net), fake_normalizer(obs_dim, action_dim), config)
    return folder


def fake_eval(root: Path, name: str, method: str, source: str, interpolant: str, steps, rates,
              data_kind="human", task="adroit-door") -> Path:
    """An evaluation folder with per-seed success rates rates[k][seed] over 10 episodes."""
    rows = []
    for k, per_seed in zip(steps, rates):
        for seed, rate in enumerate(per_seed):
            for e in range(10):
                rows.append({"task": task, "method": method, "source": source, "interpolant": interpolant,
                             "steps": k, "seed": seed, "episode": e, "success": e < round(rate * 10),
                             "subtasks": int(e < round(rate * 10)), "return": 1.0, "length": 200,
                             "roughness": 0.1, "time_per_chunk_ms": 1.0})
    folder = root / name
    folder.mkdir(parents=True)
    pl.DataFrame(rows).write_parquet(folder / "episodes.parquet")
    (folder / "summary.json").write_text(json.dumps({"data_kind": data_kind, "metric": "success"}))
    return folder


def dapg_demos(tmp_path, n=2, t=6):
    """A door-v0_demos.pickle of n random demos of t steps, in the DAPG layout."""
    rng = np.random.default_rng(0)
    path = tmp_path / "door-v0_demos.pickle"
    path.write_bytes(pickle.dumps([{"observations": rng.normal(size=(t, 39)), "actions": rng.normal(size=(t, 28)),
                                    "rewards": rng.normal(size=t)} for _ in range(n)], protocol=3))
    return path


def tiny_rrd(path: Path) -> Path:
    """A real (small) Rerun recording."""
    import rerun as rr
    rec = rr.RecordingStream("bridger-test")
    rec.save(str(path))
    rec.log("note", rr.TextLog("hello"))
    rec.flush()
    rec.disconnect()
    return path


# ---- toy datasets, and the Minari and D4RL files they are ingested from ----------------------------
OBS, ACT = 5, 3


def toy_steps(lengths=(6, 1, 9, 4), fps=20, seed=0) -> Steps:
    """Episodes ending every way: terminated, cut off, both at once, and a one-step one."""
    rng = np.random.default_rng(seed)
    episodes = []
    for i, n in enumerate(lengths):
        term, trunc = np.zeros(n, bool), np.zeros(n, bool)
        term[-1] = i % 3 != 1
        trunc[-1] = i % 3 != 0
        episodes.append(Episode.build(rng.normal(size=(n, OBS)) * 10, rng.uniform(-1, 1, (n, ACT)),
                                      rng.normal(size=n), term, trunc, rng.random(n) > 0.5,
                                      seed=[7, None, 2 ** 40, 0][i % 4]))
    return Steps.from_episodes(episodes, fps)


def make_dataset(root: Path, name: str, steps: Steps | None = None, fps: float = 20,
                 names: bool = True, success: bool = True, env_id: str | None = "Toy-v0",
                 task: str | None = None) -> Path:
    steps = steps or toy_steps(fps=fps)
    meta = build_meta(steps, name, fps, {"source": "test", "license": "made up for the test"},
                      env_id=env_id, task=task,
                      obs_names=[f"joint_{i}" for i in range(OBS)] if names else None,
                      action_names=["x", "y", "z"] if names else None, success_labels=success)
    folder = root / name
    folder.mkdir()
    write_dataset(folder, steps, meta)
    return folder


def box_space(shape, dtype="float64"):
    """A gymnasium Box space as Minari's metadata.json writes it."""
    n = int(np.prod(shape))
    return {"type": "Box", "dtype": dtype, "shape": list(shape), "low": [-10.0] * n, "high": [10.0] * n}


def make_episodes(lengths, seed=0):
    rng = np.random.default_rng(seed)
    return [{"obs": rng.normal(size=(n + 1, OBS)), "act": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
             "rew": rng.normal(size=n), "term": np.r_[np.zeros(n - 1, bool), [i % 2 == 0]],
             "succ": rng.random(n + 1) > 0.5} for i, n in enumerate(lengths)]


def write_minari(root: Path, dataset_id: str, episodes, dict_obs: bool = False, extra_meta: dict | None = None) -> Path:
    """Minari 0.5's HDF5 layout: ROOT/ID/data/{metadata.json, main_data.hdf5}, one group a
    episode with N+1 observations, N actions/rewards/terminations/truncations, infos."""
    data = root / dataset_id / "data"
    data.mkdir(parents=True)
    obs_space = {"type": "Dict", "subspaces": {"achieved_goal": box_space((2,)), "observation": box_space((OBS,))}} \
        if dict_obs else box_space((OBS,))
    total = sum(len(e["act"]) for e in episodes)
    (data / "metadata.json").write_text(json.dumps({
        "dataset_id": dataset_id, "total_episodes": len(episodes), "total_steps": total,
        "data_format": "hdf5", "jpeg_encoding": False, "minari_version": "0.5.4",
        "observation_space": json.dumps(obs_space),
        "action_space": json.dumps(box_space((ACT,), "float32")),
        "env_spec": EnvSpec("TinyToy-v0", max_episode_steps=200,
                            entry_point="tiny.toy:TinyToyEnv").to_json(),
        **(extra_meta or {}),
    }))
    with h5py.File(data / "main_data.hdf5", "w", track_order=True) as f:
        for i, e in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            g.attrs.update({"id": i, "total_steps": len(e["act"]), "seed": 100 + i})
            if dict_obs:
                o = g.create_group("observations")
                o.create_dataset("observation", data=e["obs"])
                o.create_dataset("achieved_goal", data=e["obs"][:, :2])
            else:
                g.create_dataset("observations", data=e["obs"])
            g.create_dataset("actions", data=e["act"])
            g.create_dataset("rewards", data=e["rew"])
            g.create_dataset("terminations", data=e["term"])
            g.create_dataset("truncations", data=~e["term"] & (np.arange(len(e["act"])) == len(e["act"]) - 1))
            g.create_group("infos").create_dataset("success", data=e["succ"])
    return data


def write_d4rl(path: Path, obs, act, rew, terminals, timeouts, **extra):
    with h5py.File(path, "w") as f:
        for k, v in dict(observations=obs, actions=act, rewards=rew, terminals=terminals,
                         timeouts=timeouts, **extra).items():
            f.create_dataset(k, data=v)
    return path
