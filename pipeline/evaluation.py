"""Evaluating a policy (or a bare source) on a gym task: for each K and seed, `episodes`
episodes stepped `envs` at a time (pipeline/rollout.py), one row an episode; the per-K
summary over seeds; an optional Rerun recording of the first episodes of the first seed.
stages/evaluate.py resolves what is evaluated and writes the folder.

The target is anything with the fields of stages.evaluate.Target: kind ("run" | "source"),
task, method, source_ref, interpolant, window, normalizer, policy and source.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import polars as pl

from pipeline.rollout import EpisodeResult, KeyPositions, episode_key, policy_chunk_fn, rollout, source_chunk_fn

COLUMNS = ("task", "method", "source", "interpolant", "coupling", "steps", "seed", "episode", "success", "subtasks",
           "return", "length", "roughness", "time_per_chunk_ms")
SCHEMA = {"task": pl.Utf8, "method": pl.Utf8, "source": pl.Utf8, "interpolant": pl.Utf8, "coupling": pl.Utf8,
           "steps": pl.Int64, "seed": pl.Int64, "episode": pl.Int64, "success": pl.Boolean, "subtasks": pl.Int64,
           "return": pl.Float64, "length": pl.Int64, "roughness": pl.Float64, "time_per_chunk_ms": pl.Float64}
assert tuple(SCHEMA) == COLUMNS


def _row(target, k: int, seed: int, episode: int, r: EpisodeResult) -> tuple:
    return (target.task.name, target.method, target.source_ref, target.interpolant,
            getattr(target, "coupling", ""), int(k), int(seed), int(episode),
            bool(r.success), int(r.subtasks), float(r.ret), int(r.length), float(r.roughness),
            float(r.time_per_chunk_ms))


def run_episodes(target, steps, seeds, episodes: int, envs: int, device, rrd: Path | None = None,
                 rerun_episodes: int = 0, camera: tuple | None = None,
                 on_episode: Callable[[EpisodeResult], None] | None = None, first: int = 0) -> pl.DataFrame:
    """Every (K, seed, episode) of the target, one row each (COLUMNS), for episodes first ..
    first + episodes - 1. Episode e of seed s resets with s * 10000 + e, so every method meets
    the same initial states (and a block of episodes is the same wherever it runs). `camera`
    (CameraSpec, every N steps) adds camera frames to the logged episodes."""
    task = target.task
    rows = []
    rec = None
    env_list = [task.make(episode_key(seeds[0], first + i)) for i in range(min(envs, episodes))]
    image = getattr(target, "image", None)
    if image is not None:   # observations that see: the frame packed after the state, rendered where read
        from pipeline.envs.image_obs import ImageObservation, frames_needed  # noqa: PLC0415

        needed = frames_needed(target.window.obs_horizon, target.window.action_horizon)
        env_list = [ImageObservation(env, image, needed) for env in env_list]
    names = None
    try:
        if rrd is not None and rerun_episodes:
            from pipeline.viz_rollout import new_rrd, rollout_blueprint  # noqa: PLC0415
            from pipeline.viz_scene import eye_of, series_names  # noqa: PLC0415

            rec = new_rrd("bridger_eval", rrd)
            model = getattr(env_list[0].unwrapped, "model", None)
            names = series_names(task, model)
            rec.send_blueprint(rollout_blueprint({f"K{k} ep{e}": f"/eval/K{k}/seed{seeds[0]}/ep{e}" for k in steps
                                                  for e in range(rerun_episodes)}, camera=camera is not None,
                                                 eye=eye_of(model, KeyPositions(env_list[0])().values())
                                                 if model is not None else None))
        for k in steps:
            for seed in seeds:
                keys = [episode_key(seed, e) for e in range(first, first + episodes)]
                chunk_fn = (policy_chunk_fn(target.policy, target.source, k, device) if target.kind == "run"
                            else source_chunk_fn(target.source, device))
                hook = None
                if rec is not None and seed == seeds[0]:
                    from pipeline.viz_rollout import RerunRolloutHook  # noqa: PLC0415
                    hook = RerunRolloutHook(rec, {episode_key(seed, e): f"/eval/K{k}/seed{seed}/ep{e}"
                                                  for e in range(rerun_episodes)}, task.action_dim, camera, names,
                                            state_dim=task.obs_dim if image is not None else None)
                results = rollout(task, env_list, chunk_fn, target.normalizer, target.window, keys, hook=hook,
                                  on_episode=on_episode)
                rows += [_row(target, k, seed, first + i, r) for i, r in enumerate(results)]
    finally:
        for env in env_list:
            env.close()
        if rec is not None:
            from pipeline.viz_rollout import close_rrd  # noqa: PLC0415
            close_rrd(rec)
    return pl.DataFrame(rows, schema=SCHEMA, orient="row")


def summarize(df: pl.DataFrame, metric: str) -> dict:
    """Per K: mean ± std over seeds of the per-seed success (and sub-task) means, and means of
    return, roughness, length and time per chunk over all episodes."""
    out = {}
    for (k,), g in sorted(df.group_by(["steps"]), key=lambda x: x[0][0]):
        per_seed = g.group_by("seed").agg(pl.col("success").cast(pl.Float64).mean().alias("s"),
                                          pl.col("subtasks").cast(pl.Float64).mean().alias("n")).sort("seed")
        s, n = per_seed["s"].to_numpy(), per_seed["n"].to_numpy()
        out[str(k)] = {
            "success_mean": float(s.mean()), "success_std": float(s.std()),
            "subtasks_mean": float(n.mean()), "subtasks_std": float(n.std()),
            "per_seed_success": s.tolist(), "per_seed_subtasks": n.tolist(),
            "score_mean": float((n if metric == "subtasks" else s).mean()),
            "score_std": float((n if metric == "subtasks" else s).std()),
            "return_mean": float(g["return"].mean()), "roughness_mean": float(g["roughness"].mean()),
            "length_mean": float(g["length"].mean()), "time_per_chunk_ms": float(g["time_per_chunk_ms"].mean()),
            "episodes": g.height,
        }
    return out


