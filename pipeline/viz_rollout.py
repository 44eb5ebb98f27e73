"""Rerun logging of rollouts (rerun-sdk 0.41): a RolloutHook that writes straight to an .rrd.

Entity layout, one subtree per logged episode (`{prefix}/ep{e}`, e.g. /eval/K5/seed0/ep0):

    chunk/intermediate   rr.Tensor (H, A), raw action units, at (env_step = the step the
                         chunk was planned at, diffusion_step = k) for k = 0..K
    chunk/curves         rr.LineStrips2D: one strip per action dim, x = horizon index
    chunk/source         the source sample (k = 0) on its own, at diffusion_step 0
    chunk/executed       rr.LineStrips2D of the executed slice, at the chunk's env_step
    action               rr.Scalars (A,) executed action per env step (one series per dim)
    reward, success      rr.Scalars per env step
    scene/{palm,handle,object,target}   rr.Points3D, world frame, per env step (Adroit;
                         Kitchen: gripper, microwave, kettle, light_switch, slide_cabinet)
    scene/palm_path      rr.LineStrips3D of the palm's (or gripper's) path so far
    camera               rr.EncodedImage (JPEG) every N env steps from the chosen camera
                         (`--camera NAME --camera-every N`; offscreen MuJoCo render)
    result               rr.TextDocument at the episode's end

Time-varying data sits on the sequence timelines `env_step` and, for chunks,
`diffusion_step` and `refinement_step`. A viewer shows the latest row at a time value, so on
`diffusion_step` alone the last chunk hides the others; `refinement_step` counts every
(chunk, k) of an episode in order (chunk i's k-th intermediate at Σ_{j<i}(K_j + 1) + k), so
scrubbing it plays each planned chunk's refinement in turn, and each row also carries the
chunk's `env_step` and `diffusion_step`. `rollout_blueprint` lays these out; it is sent into
the same file.
No viewer is ever spawned.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

os.environ.setdefault("RERUN_ANALYTICS", "false")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from pipeline.rollout import EpisodeResult, RolloutHook  # noqa: E402

ENV_TIMELINE = "env_step"
DIFFUSION_TIMELINE = "diffusion_step"
REFINEMENT_TIMELINE = "refinement_step"
_POINT_COLOURS = {"palm": (230, 120, 30), "gripper": (230, 120, 30), "handle": (40, 160, 60),
                  "object": (40, 160, 60), "target": (200, 40, 40)}


def new_rrd(application_id: str, path: str | Path) -> rr.RecordingStream:
    """A recording stream (not the global one) saving to the .rrd file `path`."""
    try:
        from pipeline.viz import new_recording  # noqa: PLC0415  (shared helper when present)
        return new_recording(application_id, path)
    except ImportError:
        rec = rr.RecordingStream(application_id)
        rec.save(str(path))
        return rec


def close_rrd(rec: rr.RecordingStream) -> None:
    rec.flush()
    rec.disconnect()


def _strips(chunk: np.ndarray) -> list[np.ndarray]:
    """(H, A) -> A line strips of (H, 2) points (horizon index, value)."""
    h = np.arange(chunk.shape[0], dtype=np.float32)
    return [np.stack([h, chunk[:, j].astype(np.float32)], axis=1) for j in range(chunk.shape[1])]


class RerunRolloutHook(RolloutHook):
    """Logs the episodes in `episodes` ({key: entity path}) into `rec`.

    Times: the state an episode starts in is at env_step 0, the state after its i-th action
    (0-based) at env_step i + 1; the i-th action, its reward and success at env_step i. Every
    row also carries refinement_step: the index the episode's next intermediate will get, so
    scrubbing refinement_step through chunk c's intermediates shows the state and actions it
    was planned from, and the scene, actions and executed slice are never blank there.
    """

    def __init__(self, rec: rr.RecordingStream, episodes: dict[int, str], action_dim: int,
                 camera: tuple | None = None, names: tuple[Sequence[str], Sequence[str]] | None = None,
                 state_dim: int | None = None):
        """`camera`: (CameraSpec, every N env steps), or None for no frames. `names`:
        (observation names, action names) for the series (default o0.., a0..). `state_dim`:
        log only the observation's first N values (an observation that sees packs the camera
        frame after the state: pipeline/envs/image_obs.py; the frame is the camera panel's)."""
        self.rec, self.paths = rec, dict(episodes)
        self.state_dim = state_dim
        self.camera, self.camera_every = camera if camera is not None else (None, 0)
        self.palm_path: dict[int, list[np.ndarray]] = {}
        self.refined: dict[int, int] = {}          # intermediates logged so far, per episode
        self.cameras: dict = {}                  # episode key -> Camera, or None where none can render
        self.scenes: dict = {}                   # id(model) -> MujocoScene
        obs_names, act_names = names if names is not None else ((), ())
        self.action_names = list(act_names) if len(act_names) == action_dim else [f"a{j}" for j in range(action_dim)]
        self.obs_names = list(obs_names)
        for path in self.paths.values():
            rec.log(f"{path}/action", rr.SeriesLines(names=self.action_names), static=True)
            rec.log(f"{path}/reward", rr.SeriesLines(names=["reward"]), static=True)
            rec.log(f"{path}/success", rr.SeriesLines(names=["success"]), static=True)

    def wants(self, key: int) -> bool:
        return key in self.paths

    def _at(self, env_step: int, diffusion_step: int | None = None, refinement: int | None = None) -> None:
        self.rec.reset_time()
        self.rec.set_time(ENV_TIMELINE, sequence=int(env_step))
        if diffusion_step is not None:
            self.rec.set_time(DIFFUSION_TIMELINE, sequence=int(diffusion_step))
        if refinement is not None:
            self.rec.set_time(REFINEMENT_TIMELINE, sequence=int(refinement))

    def _scene(self, env):
        model = getattr(getattr(env, "unwrapped", env), "model", None)
        if model is None:
            return None
        if id(model) not in self.scenes:
            from pipeline.viz_scene import MujocoScene  # noqa: PLC0415
            self.scenes[id(model)] = MujocoScene(model)
        return self.scenes[id(model)]

    def on_reset(self, key, obs, positions, env=None):
        path = self.paths[key]
        self.palm_path[key] = []
        self.refined[key] = 0
        scene = self._scene(env) if env is not None else None
        if scene is not None:
            scene.log_geometry(self.rec, f"{path}/scene")
        if obs is not None and self.state_dim is not None:
            obs = np.asarray(obs).ravel()[:self.state_dim]
        if obs is not None:                  # the task's names where they fit, else o0, o1, ...
            dim = np.asarray(obs).size
            names = self.obs_names if len(self.obs_names) == dim else [f"o{j}" for j in range(dim)]
            self.rec.log(f"{path}/observation", rr.SeriesLines(names=names), static=True)
        self._at(0, refinement=0)
        self.rec.log(f"{path}/result", rr.TextDocument(f"episode {key}: running (the result appears at its end)"))
        self._state(key, 0, positions, env, obs)

    def _state(self, key, env_step, positions, env, obs):
        """The state at env_step: observation, key points, body poses, camera frame."""
        path = self.paths[key]
        self._at(env_step, refinement=self.refined.get(key, 0))
        if obs is not None:
            obs = np.asarray(obs, np.float64).ravel()
            self.rec.log(f"{path}/observation", rr.Scalars(obs[:self.state_dim] if self.state_dim else obs))
        self._log_positions(key, positions)
        if env is not None:
            scene = self._scene(env)
            if scene is not None:
                scene.log_poses(self.rec, f"{path}/scene", env.unwrapped.data,
                                {ENV_TIMELINE: env_step, REFINEMENT_TIMELINE: self.refined.get(key, 0)})
            if self.camera_every > 0 and env_step % self.camera_every == 0:
                self._log_camera(key, path, env)

    def on_chunk(self, key, env_step, intermediates, executed):
        path = self.paths[key]
        for k, t, a in intermediates:
            self._at(env_step, k, self.refined.get(key, 0))
            self.refined[key] = self.refined.get(key, 0) + 1
            a32 = a.astype(np.float32)
            self.rec.log(f"{path}/chunk/intermediate",
                         rr.Tensor(a32, dim_names=["horizon", "action"]))
            self.rec.log(f"{path}/chunk/curves", rr.LineStrips2D(_strips(a32), radii=0.005))
            self.rec.log(f"{path}/chunk/t", rr.Scalars([t]))
            if k == 0:
                self.rec.log(f"{path}/chunk/source", rr.Tensor(a32, dim_names=["horizon", "action"]))
        # the slice run next, at the chunk's last intermediate (the one it is taken from)
        self._at(env_step, refinement=max(self.refined.get(key, 0) - 1, 0))
        self.rec.log(f"{path}/chunk/executed", rr.LineStrips2D(_strips(np.asarray(executed, np.float32)),
                                                                radii=0.01))

    def on_step(self, key, env_step, action, reward, success, positions, env=None, obs=None):
        path = self.paths[key]
        self._at(env_step, refinement=self.refined.get(key, 0))
        self.rec.log(f"{path}/action", rr.Scalars(np.asarray(action, np.float64)))
        self.rec.log(f"{path}/reward", rr.Scalars([float(reward)]))
        self.rec.log(f"{path}/success", rr.Scalars([float(success)]))
        self._state(key, env_step + 1, positions, env, obs)

    def _log_positions(self, key, positions):
        if not positions:
            return
        path = self.paths[key]
        for label, p in positions.items():
            self.rec.log(f"{path}/scene/{label}", rr.Points3D(p[None], radii=0.012, labels=[label],
                                                              colors=[_POINT_COLOURS.get(label, (90, 90, 90))]))
        effector = next(iter(positions))          # palm (Adroit) or gripper (Kitchen)
        if effector in ("palm", "gripper"):
            self.palm_path[key].append(positions[effector])
            if len(self.palm_path[key]) > 1:
                self.rec.log(f"{path}/scene/palm_path", rr.LineStrips3D([np.asarray(self.palm_path[key])],
                                                                         radii=0.003))

    def _log_camera(self, key, path, env):
        if key not in self.cameras:
            from pipeline.envs.camera import Camera, CameraError  # noqa: PLC0415

            try:
                self.cameras[key] = Camera.of(env, self.camera)
            except CameraError:
                raise                     # an unknown camera name: the user's to fix
            except Exception as exc:  # no GL context here: log why, once, and go on without frames
                self.cameras[key] = None
                self.rec.log(f"{path}/camera_error", rr.TextDocument(f"no camera frames: {exc}"), static=True)
        cam = self.cameras[key]
        if cam is not None:
            # JPEG: an uncompressed 240 x 320 frame is 230 KB, this about a tenth of it
            self.rec.log(f"{path}/camera", rr.EncodedImage(contents=cam.jpeg(), media_type="image/jpeg"))

    def on_end(self, key, result: EpisodeResult):
        path = self.paths[key]
        self._at(result.length, refinement=self.refined.get(key, 0))
        self.rec.log(f"{path}/result", rr.TextDocument(
            f"success: {result.success}  \nsub-tasks: {result.subtasks}  \nreturn: {result.ret:.2f}  \n"
            f"length: {result.length}  \nroughness: {result.roughness:.4f}  \n"
            f"time per chunk: {result.time_per_chunk_ms:.2f} ms", media_type="text/markdown"))
        for scene in self.scenes.values():
            scene.flush(self.rec, f"{path}/scene")
        cam = self.cameras.pop(key, None)
        if cam is not None:
            cam.close()
        self.palm_path.pop(key, None)


def episode_view(path: str, name: str, camera: bool = False, eye=None) -> rrb.Container:
    """The views of one logged episode: the scene in 3D (and the camera), the chunk's
    refinement, the executed actions, the observation, reward and success. `eye`: an
    rrb.EyeControls3D framing the scene (viz_scene.eye_of)."""
    scene = [rrb.Spatial3DView(name="scene", origin=f"{path}/scene", eye_controls=eye)]
    if camera:
        scene.append(rrb.Spatial2DView(name="camera", origin=f"{path}/camera"))
    return rrb.Horizontal(
        rrb.Vertical(*scene, rrb.TextDocumentView(name="result", origin=f"{path}/result"),
                     row_shares=[3] * len(scene) + [1]),
        rrb.Vertical(
            rrb.Spatial2DView(name="chunk over diffusion steps", origin=f"{path}/chunk/curves"),
            rrb.TensorView(name="chunk (horizon × action)", origin=f"{path}/chunk/intermediate"),
            rrb.Spatial2DView(name="executed slice", origin=f"{path}/chunk/executed"),
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(name="executed actions", origin=f"{path}/action"),
            rrb.TimeSeriesView(name="observation", origin=f"{path}/observation"),
            rrb.TimeSeriesView(name="reward & success", contents=[f"{path}/reward", f"{path}/success"]),
        ),
        column_shares=[3, 2, 2],
        name=name,
    )


def rollout_blueprint(episodes: dict[str, str], camera: bool = False, eye=None) -> rrb.Blueprint:
    """One tab per logged episode ({tab name: entity path}), timeline env_step."""
    tabs = [episode_view(path, name, camera, eye) for name, path in episodes.items()]
    root = tabs[0] if len(tabs) == 1 else rrb.Tabs(*tabs)
    return rrb.Blueprint(root, rrb.TimePanel(timeline=ENV_TIMELINE), collapse_panels=False)
