"""Evaluating grasp generation: N grasps per object from its point cloud (the bare source's
samples, K = 0, or a run's refinement of them in K steps), each tested by the MuJoCo grasp
test, and the EMD to the object's labelled-good grasps with the grasp-literature cost
(translation distance + 1 − cos of the relative rotation angle; exact assignment,
pipeline.grasp.se3.emd). When the object has fewer good grasps than N, both sets are cut to
the smaller size (the first m generated, m of the dataset's drawn at random, seeded).
stages/grasp.py resolves what is evaluated and writes the folder."""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import polars as pl
import torch

from pipeline.grasp.model import actions_to_poses, points_to_obs
from pipeline.grasp.se3 import emd

SPLITS = ("train", "test", "unseen")
COLUMNS = ("task", "method", "source", "interpolant", "steps", "seed", "object", "category", "split",
           "success_rate", "emd", "collided", "grasps", "time_per_batch_ms")
SCHEMA = {"task": pl.Utf8, "method": pl.Utf8, "source": pl.Utf8, "interpolant": pl.Utf8, "steps": pl.Int64,
           "seed": pl.Int64, "object": pl.Utf8, "category": pl.Utf8, "split": pl.Utf8,
           "success_rate": pl.Float64, "emd": pl.Float64, "collided": pl.Float64, "grasps": pl.Int64,
           "time_per_batch_ms": pl.Float64}
RRD_FILE = "grasps.rrd"


# ---- the target ------------------------------------------------------------------------------------
@dataclasses.dataclass
class GraspTarget:
    kind: str                      # "run" | "source"
    method: str
    source_ref: str
    interpolant: str
    steps: tuple[int, ...]
    normalizer: object
    dataset: Path
    meta: dict
    source: object
    policy: object = None
    run_dir: Path | None = None
    inputs: dict = dataclasses.field(default_factory=dict)


# ---- generating and scoring ------------------------------------------------------------------------
def generate(target: GraspTarget, points: np.ndarray, n: int, k: int, generator: torch.Generator,
             device: torch.device, on_step=None) -> tuple[np.ndarray, float]:
    """n grasps (n, 4, 4) for one cloud (P, 3) at K = k (0: the bare source), and the seconds
    it took; on_step(i, poses) sees every intermediate set (i = 0 the source's)."""
    obs = points_to_obs(points, target.normalizer, n, device)          # (n, 1, P·3)
    callback = None
    if on_step is not None:
        def callback(i, t, a):  # noqa: ARG001
            on_step(i, actions_to_poses(a, target.normalizer))
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    with torch.no_grad():
        a0 = target.source.sample(obs, generator)                      # (n, 1, 6)
        if target.kind == "run":
            a = target.policy.sample(obs.reshape(n, -1), a0, k, generator, callback)
        else:
            a = a0
            if callback is not None:
                callback(0, 0.0, a0)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return actions_to_poses(a, target.normalizer), time.perf_counter() - t0


def score(poses: np.ndarray, good: np.ndarray, tester, seed: int) -> dict:
    """Success and collided fractions of `poses` under `tester`, and the EMD to `good`."""
    res = tester.test(poses)
    m = min(len(poses), len(good))
    if m == 0:
        dist = float("nan")
    else:
        ref = good[np.random.default_rng(seed).choice(len(good), m, replace=False)]
        dist = emd(poses[:m], ref)
    return {"success_rate": float(np.mean(res.success)), "collided": float(np.mean(res.collided)),
            "emd": dist}


# ---- Rerun ---------------------------------------------------------------------------------------
# the gripper as two line strips in its own frame (approach +z, fingers ±x, tips at 0.1122 m)
_GRIPPER = (np.array([[0.0, 0, 0], [0, 0, 0.066]]),
            np.array([[-0.04, 0, 0.1122], [-0.04, 0, 0.066], [0.04, 0, 0.066], [0.04, 0, 0.1122]]))


def gripper_strips(poses: np.ndarray) -> list[np.ndarray]:
    """Poses (N, 4, 4) -> 2N line strips (points in the object frame), float32."""
    out = []
    for T in poses:
        for strip in _GRIPPER:
            out.append((strip @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
    return out


class GraspRrd:
    """grasps.rrd: per object its point cloud (static) and, per K, the sampled grasps at every
    diffusion step; the blueprint (sent at close, once every object and K is known) gives each
    object a tab with one 3D panel per K (the cloud and that K's grasps), timeline diffusion_step."""

    def __init__(self, path: Path):
        import rerun as rr  # noqa: PLC0415

        from pipeline.viz_rollout import new_rrd  # noqa: PLC0415
        self.rr, self.rec = rr, new_rrd("bridger_grasp_eval", path)
        self.shown: dict[str, list[int]] = {}

    def points(self, obj: str, points: np.ndarray) -> None:
        self.shown.setdefault(obj, [])
        self.rec.log(f"/grasp/{obj}/points", self.rr.Points3D(points.astype(np.float32), radii=0.002,
                                                              colors=[(150, 150, 150)]), static=True)

    def hook(self, obj: str, k: int):
        ks = self.shown.setdefault(obj, [])
        if k not in ks:
            ks.append(k)

        def on_step(i: int, poses: np.ndarray) -> None:
            self.rec.set_time("diffusion_step", sequence=i)
            self.rec.log(f"/grasp/{obj}/K{k}/grasps", self.rr.LineStrips3D(gripper_strips(poses), radii=0.001,
                                                                           colors=[(60, 140, 230)]))
            self.rec.log(f"/grasp/{obj}/K{k}/positions", self.rr.Points3D(poses[:, :3, 3].astype(np.float32),
                                                                          radii=0.003, colors=[(230, 120, 30)]))
        return on_step

    def blueprint(self):
        import rerun.blueprint as rrb  # noqa: PLC0415

        tabs = [rrb.Horizontal(*(rrb.Spatial3DView(name=f"{obj}: K = {k}", origin=f"/grasp/{obj}",
                                                   contents=[f"/grasp/{obj}/points", f"/grasp/{obj}/K{k}/**"])
                                 for k in ks), name=obj)
                for obj, ks in self.shown.items() if ks]
        if not tabs:
            return None
        return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="diffusion_step"), collapse_panels=False)

    def close(self) -> None:
        from pipeline.viz_rollout import close_rrd  # noqa: PLC0415
        bp = self.blueprint()
        if bp is not None:
            self.rec.send_blueprint(bp)
        close_rrd(self.rec)


def summarize(df: pl.DataFrame) -> dict:
    """Per K: overall and per split, mean ± std over seeds of the per-seed means over objects."""
    def block(g: pl.DataFrame) -> dict:
        per_seed = g.group_by("seed").agg(pl.col("success_rate").mean().alias("s"), pl.col("emd").mean().alias("e"),
                                          pl.col("collided").mean().alias("c")).sort("seed")
        s, e = per_seed["s"].to_numpy(), per_seed["e"].to_numpy()
        return {"success_mean": float(s.mean()), "success_std": float(s.std()), "emd_mean": float(np.nanmean(e)),
                "emd_std": float(np.nanstd(e)), "collided_mean": float(per_seed["c"].mean()),
                "per_seed_success": s.tolist(), "per_seed_emd": e.tolist(), "objects": g["object"].n_unique(),
                "time_per_batch_ms": float(g["time_per_batch_ms"].mean())}
    out = {}
    for (k,), g in sorted(df.group_by(["steps"]), key=lambda x: x[0][0]):
        out[str(k)] = {**block(g), "by_split": {sp: block(gs) for (sp,), gs in
                                                sorted(g.group_by(["split"]), key=lambda x: x[0][0])}}
    return out


