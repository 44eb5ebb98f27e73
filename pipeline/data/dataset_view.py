"""A dataset as a Rerun recording a person can read: `bridger view DATASET` opens this.

The raw `episodes.mcap` opens in Rerun too, but as one protobuf struct per message with no
plot. This recording instead logs, per episode `/episodes/ep{e:03d}`:

    observation   rr.Scalars (obs_dim,), one series per dimension named by meta.json's
                  obs_names (o0, o1, ... where unknown)
    action        rr.Scalars (action_dim,), named by action_names
    reward        rr.Scalars
    success       rr.Scalars (0/1), where the dataset has success labels
    start         rr.TextLog at the episode's first step: its index, length, seed, return

and, for each camera the dataset has, `/cameras/NAME` (rr.EncodedImage, the JPEG bytes as
stored) on `dataset_time` only: one entity for all episodes, so the image view shows the
frame of the step under the cursor;

on two timelines: `frame_index` (the step within its episode: episodes overlay, to compare
them) and `dataset_time` (a duration: episodes laid end to end one step, 1/fps, apart, the
MCAP's log time, so scrubbing it walks the whole dataset and each TextLog marks a boundary).
A blueprint opens with observation, action and reward/success plots on `dataset_time`, a
log of the episodes' starts (each panel lists its entities episode by episode) and an image
view per camera.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.data.dataset import load_meta, load_steps
from pipeline.data.extras import read_frames
from pipeline.data.mcap_io import read_episode_seeds

# part of the cached recording's key ($BRIDGER_RUNS/.views/): bump it when what this writes
# changes, so a dataset viewed before gets a new recording instead of the stale one
# (2: the blueprint's panels list each episode's entities; 1's `/episodes/**/observation` showed nothing)
LAYOUT_VERSION = 2
FRAME_TIMELINE = "frame_index"
TIME_TIMELINE = "dataset_time"


def _names(meta: dict, key: str, prefix: str, n: int) -> list[str]:
    names = meta.get(key)
    return list(names) if isinstance(names, list) and len(names) == n else [f"{prefix}{i}" for i in range(n)]


def _per_episode(episodes: int, *leaves: str) -> list[str]:
    """A view's contents: each episode's `leaves`, listed. Rerun's entity path filters take
    `**` only as a path's last part (`/episodes/**` is the subtree; `/episodes/**/action`
    matches nothing), so "every episode's action" is one rule per episode."""
    return [f"/episodes/ep{e:03d}/{leaf}" for e in range(episodes) for leaf in leaves]


def write_dataset_view(folder: str | Path, path: str | Path, episodes: int | None = None) -> Path:
    """Write `folder`'s dataset (its first `episodes`, default all) to the .rrd `path`."""
    os.environ.setdefault("RERUN_ANALYTICS", "false")
    import rerun as rr  # noqa: PLC0415
    import rerun.blueprint as rrb  # noqa: PLC0415

    folder, path = Path(folder), Path(path)
    meta, steps = load_meta(folder), load_steps(folder)
    seeds = read_episode_seeds(folder / "episodes.mcap")
    fps = float(meta["fps"])
    obs_names = _names(meta, "obs_names", "o", steps.observation.shape[1])
    act_names = _names(meta, "action_names", "a", steps.action.shape[1])
    bounds = steps.episode_bounds()[:episodes]
    rec = rr.RecordingStream(f"bridger-dataset-{meta['name']}")
    rec.save(str(path))
    try:
        for e, (s, t) in enumerate(bounds):
            base = f"/episodes/ep{e:03d}"
            n = t - s
            frames = np.arange(n)
            clock = (s + frames) / fps                  # the MCAP's log time: episodes end to end
            index = [rr.TimeColumn(FRAME_TIMELINE, sequence=frames), rr.TimeColumn(TIME_TIMELINE, duration=clock)]
            rec.log(f"{base}/observation", rr.SeriesLines(names=obs_names), static=True)
            rec.log(f"{base}/action", rr.SeriesLines(names=act_names), static=True)
            rec.log(f"{base}/reward", rr.SeriesLines(names=["reward"]), static=True)
            rec.send_columns(f"{base}/observation", indexes=index,
                             columns=rr.Scalars.columns(scalars=steps.observation[s:t].astype(np.float64)))
            rec.send_columns(f"{base}/action", indexes=index,
                             columns=rr.Scalars.columns(scalars=steps.action[s:t].astype(np.float64)))
            rec.send_columns(f"{base}/reward", indexes=index, columns=rr.Scalars.columns(scalars=steps.reward[s:t]))
            if meta.get("success_labels"):
                rec.log(f"{base}/success", rr.SeriesLines(names=["success"]), static=True)
                rec.send_columns(f"{base}/success", indexes=index,
                                 columns=rr.Scalars.columns(scalars=steps.success[s:t].astype(np.float64)))
            rec.set_time(FRAME_TIMELINE, sequence=0)
            rec.set_time(TIME_TIMELINE, duration=float(clock[0]))
            seed = seeds[e] if e < len(seeds) else None
            rec.log(f"{base}/start", rr.TextLog(
                f"episode {e}: {n} steps, seed {seed if seed is not None else 'unknown'}, "
                f"return {float(steps.reward[s:t].sum()):.2f}"
                + (f", success {bool(steps.success[s:t].any())}" if meta.get("success_labels") else "")))
        cameras = sorted(meta.get("cameras") or {})
        end = int(bounds[-1][1]) if len(bounds) else 0
        clock = np.arange(end) / fps
        for cam in cameras:
            frames = read_frames(folder, cam, steps)[:end]
            media = f"image/{(meta['cameras'][cam] or {}).get('format', 'jpeg')}"   # jpeg, or png from LeRobot
            rec.send_columns(f"/cameras/{cam}", indexes=[rr.TimeColumn(TIME_TIMELINE, duration=clock)],
                             columns=rr.EncodedImage.columns(blob=frames, media_type=[media] * len(frames)))
        views = [rrb.TimeSeriesView(name="observation", contents=_per_episode(len(bounds), "observation")),
                 rrb.TimeSeriesView(name="action", contents=_per_episode(len(bounds), "action")),
                 rrb.Vertical(rrb.TimeSeriesView(name="reward & success", contents=_per_episode(
                                  len(bounds), "reward", *(["success"] if meta.get("success_labels") else []))),
                              rrb.TextLogView(name="episodes", contents=_per_episode(len(bounds), "start")))]
        if cameras:
            views.insert(0, rrb.Vertical(*[rrb.Spatial2DView(name=cam, origin=f"/cameras/{cam}") for cam in cameras]))
        rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(*views), rrb.TimePanel(timeline=TIME_TIMELINE),
                                         collapse_panels=False))
    finally:
        rec.flush()
        rec.disconnect()
    return path
