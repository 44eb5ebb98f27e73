"""A wiping task in the spirit of the paper's wound cleaning (§VI, App. C): wipe a mark off a
surface, where the mark's position is seen only in the camera image.

    env = gym.make("BridgerWipe-v0")          # registered by `register()` (Task "wipe")
    obs, info = env.reset(seed=3)             # obs: the pad's position and velocity (6,)
    obs, r, term, trunc, info = env.step(a)   # a in [-1, 1]^3: the pad's target position

The scene (MuJoCo, built below as MJCF): a 0.6 x 0.6 m table whose top is at z = 0; a
6 x 6 cm wiping pad (1 cm thick, 0.2 kg) on three slide joints (x, y, z) driven by position
actuators, so an action is the pad's target position, mapped from [-1, 1] to
x, y in [-0.3, 0.3] m and z in [-0.03, 0.12] m (a target below the table's top presses the pad
onto it); and a mark, a 4 x 4 grid of 3 cm cells (12 cm square), at one of 9 positions
(x, y in {-0.18, 0, 0.18}), drawn at reset. A top-down camera "top" sees the whole table.

Cleaning is contact-based: after every physics step, each mark cell whose centre lies under
the pad's footprint while the pad touches the table (a MuJoCo contact between the two geoms)
and slides no faster than 0.5 m/s (MAX_WIPE_SPEED) is cleaned, and disappears from the image
(its geom turns transparent). The speed rule keeps flailing from scrubbing the mark off: the
scripted expert wipes at 0.22 m/s (0.39 at most, 20 episodes), while uniformly random actions
(N(0, 1) clipped to the box) touch the table at 2.6 m/s (median) and without the rule cleaned
0.17 of the mark on average (20 episodes). The score is the
**cleaned fraction** of the mark's 16 cells (the paper's normalised cleaned area), reported in
`info["cleaned"]`; `info["cleaned_cells"]` is the count and `info["success"]` is True from
the step the fraction reaches 0.9 (SUCCESS_FRACTION). The reward is the fraction newly cleaned
in the step. Episodes run 100 control steps of 0.04 s (20 physics steps of 2 ms) and are
truncated then; nothing terminates early.

The observation is the pad's state only, position (3) and velocity (3): which of the 9 marks
is there is in no state dimension, so a policy must read it from the camera. The pad starts
at rest at a random position (x, y uniform in [-0.25, 0.25], z = 0.10).
"""
from __future__ import annotations

import numpy as np

ENV_ID = "BridgerWipe-v0"
MAX_STEPS = 100
FRAME_SKIP = 20
TIMESTEP = 0.002
CAMERA = "top"
SUCCESS_FRACTION = 0.9
MAX_WIPE_SPEED = 0.5             # m/s: a pad sliding faster skims over the mark and cleans nothing

TABLE_HALF = 0.3
PAD_HALF = 0.03                  # the pad's half width (x and y), metres
PAD_THICK = 0.005                # its half thickness
CELL = 0.03                      # a mark cell's side
CELLS = 4                        # cells per side of the mark
MARK_OFFSETS = (-0.18, 0.0, 0.18)
MARKS = np.array([(x, y) for y in MARK_OFFSETS[::-1] for x in MARK_OFFSETS])  # (9, 2): row-major, top row first
CTRL_LOW = np.array([-TABLE_HALF, -TABLE_HALF, -0.03])
CTRL_HIGH = np.array([TABLE_HALF, TABLE_HALF, 0.12])
START_HALF = 0.25
START_Z = 0.10
MARK_RGBA = (0.55, 0.08, 0.08, 1.0)


def cell_offsets() -> np.ndarray:
    """(16, 2): the cells' centres relative to the mark's centre, row by row."""
    c = (np.arange(CELLS) - (CELLS - 1) / 2) * CELL
    return np.array([(x, y) for y in c[::-1] for x in c])


def mjcf() -> str:
    cells = "\n".join(
        f'      <geom name="cell{i}" type="box" size="{CELL / 2 - 0.001} {CELL / 2 - 0.001} 0.0005" '
        f'pos="{x:.4f} {y:.4f} 0.0006" rgba="{" ".join(map(str, MARK_RGBA))}" contype="0" conaffinity="0" '
        f'group="1"/>' for i, (x, y) in enumerate(cell_offsets()))
    return f"""
<mujoco model="bridger_wipe">
  <option timestep="{TIMESTEP}" gravity="0 0 -9.81"/>
  <visual><global offwidth="256" offheight="256"/><headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/></visual>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <camera name="{CAMERA}" pos="0 0 0.95" xyaxes="1 0 0 0 1 0" fovy="40"/>
    <camera name="side" pos="0 -0.9 0.6" xyaxes="1 0 0 0 0.55 0.83" fovy="45"/>
    <geom name="table" type="box" size="{TABLE_HALF} {TABLE_HALF} 0.02" pos="0 0 -0.02"
          rgba="0.82 0.80 0.74 1" friction="0.3 0.005 0.0001"/>
    <body name="mark" mocap="true" pos="0 0 0">
{cells}
    </body>
    <body name="pad" pos="0 0 0">
      <joint name="pad_x" type="slide" axis="1 0 0" damping="20" range="-0.35 0.35" limited="true"/>
      <joint name="pad_y" type="slide" axis="0 1 0" damping="20" range="-0.35 0.35" limited="true"/>
      <joint name="pad_z" type="slide" axis="0 0 1" damping="20" range="-0.05 0.2" limited="true"/>
      <geom name="pad" type="box" size="{PAD_HALF} {PAD_HALF} {PAD_THICK}" mass="0.2"
            rgba="0.15 0.35 0.85 1" friction="0.3 0.005 0.0001"/>
      <geom name="handle" type="cylinder" size="0.008 0.03" pos="0 0 0.035" mass="0.02"
            rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0"/>
      <site name="pad_centre" pos="0 0 -{PAD_THICK}" size="0.005"/>
    </body>
  </worldbody>
  <actuator>
    <position name="A_x" joint="pad_x" kp="300" ctrlrange="{CTRL_LOW[0]} {CTRL_HIGH[0]}" ctrllimited="true"/>
    <position name="A_y" joint="pad_y" kp="300" ctrlrange="{CTRL_LOW[1]} {CTRL_HIGH[1]}" ctrllimited="true"/>
    <position name="A_z" joint="pad_z" kp="300" ctrlrange="{CTRL_LOW[2]} {CTRL_HIGH[2]}" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


def action_of(target: np.ndarray) -> np.ndarray:
    """A pad target position (x, y, z) in metres -> the action in [-1, 1]^3 that commands it."""
    return np.clip(2 * (np.asarray(target, np.float64) - CTRL_LOW) / (CTRL_HIGH - CTRL_LOW) - 1, -1, 1)


def target_of(action: np.ndarray) -> np.ndarray:
    """The inverse of `action_of`."""
    return CTRL_LOW + (np.clip(np.asarray(action, np.float64), -1, 1) + 1) / 2 * (CTRL_HIGH - CTRL_LOW)


def _gym():
    import gymnasium  # noqa: PLC0415

    return gymnasium


class WipeEnv(_gym().Env):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / (FRAME_SKIP * TIMESTEP)))}

    def __init__(self, render_mode: str | None = None, width: int = 128, height: int = 128):
        import mujoco  # noqa: PLC0415

        gym = _gym()
        self.model = mujoco.MjModel.from_xml_string(mjcf())
        self.data = mujoco.MjData(self.model)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.render_mode, self._size, self._renderer = render_mode, (height, width), None
        ids = lambda name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self._pad, self._table = ids("pad"), ids("table")
        self._cells = np.array([ids(f"cell{i}") for i in range(CELLS * CELLS)])
        self._offsets = cell_offsets()
        self.mark = 0
        self.cleaned = np.zeros(CELLS * CELLS, bool)

    # --- state ---------------------------------------------------------------------------
    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[:3], self.data.qvel[:3]]).astype(np.float64)

    def _touching(self) -> bool:
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            if {int(c.geom1), int(c.geom2)} == {self._pad, self._table}:
                return True
        return False

    def _clean(self) -> int:
        """Clean the cells under the pad if it touches the table; returns how many were new."""
        if not self._touching() or np.hypot(*self.data.qvel[:2]) > MAX_WIPE_SPEED:
            return 0
        centre = MARKS[self.mark] + self._offsets                              # (16, 2) world
        under = (np.abs(centre - self.data.qpos[:2]) < PAD_HALF).all(axis=1) & ~self.cleaned
        if under.any():
            self.cleaned |= under
            self.model.geom_rgba[self._cells[under], 3] = 0.0
        return int(under.sum())

    def _info(self) -> dict:
        n = int(self.cleaned.sum())
        frac = n / self.cleaned.size
        return {"cleaned": frac, "cleaned_cells": n, "success": frac >= SUCCESS_FRACTION, "mark": int(self.mark),
                "episode_task_completions": [f"cell{i}" for i in np.flatnonzero(self.cleaned)]}

    # --- gym API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import mujoco  # noqa: PLC0415

        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.mark = int(self.np_random.integers(len(MARKS)))
        start = self.np_random.uniform(-START_HALF, START_HALF, 2)
        self.data.qpos[:3] = (start[0], start[1], START_Z)
        self.data.ctrl[:] = (start[0], start[1], START_Z)
        self.data.mocap_pos[0] = (*MARKS[self.mark], 0.0)
        self.cleaned[:] = False
        self.model.geom_rgba[self._cells, 3] = MARK_RGBA[3]
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def step(self, action):
        import mujoco  # noqa: PLC0415

        self.data.ctrl[:] = target_of(action)
        new = 0
        for _ in range(FRAME_SKIP):
            mujoco.mj_step(self.model, self.data)
            new += self._clean()
        return self._obs(), new / self.cleaned.size, False, False, self._info()

    def render(self):
        import mujoco  # noqa: PLC0415

        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, *self._size)
        self._renderer.update_scene(self.data, camera=CAMERA)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def register() -> None:
    """Make BridgerWipe-v0 known to gymnasium (Task "wipe"'s `register` hook)."""
    gym = _gym()
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="pipeline.envs.wipe:WipeEnv", max_episode_steps=MAX_STEPS)


# --- the camera's geometry (what the scripted expert reads the mark with) -----------------

def pixel_of(xy: np.ndarray, height: int, width: int, fovy_deg: float = 40.0, cam_z: float = 0.95) -> np.ndarray:
    """World (x, y) on the table's top -> (row, col) pixel coordinates in the "top" camera's
    frame of height x width (row 0 at the top of the image, which is +y)."""
    half = cam_z * np.tan(np.radians(fovy_deg) / 2)            # metres from the centre to the top edge
    xy = np.asarray(xy, np.float64)
    row = (0.5 - xy[..., 1] / (2 * half)) * height
    col = width / 2 + xy[..., 0] / (2 * half) * height
    return np.stack([row, col], axis=-1)


def find_mark(frame: np.ndarray) -> int:
    """Which of the 9 marks a "top" camera frame (H, W, 3) uint8 shows: the mark position
    whose square is reddest (red minus the mean of green and blue, summed over its pixels).
    Cleaned cells are gone from the image, so a mostly cleaned mark still wins where any of it
    is left; a fully cleaned one returns the reddest square, whatever it is."""
    f = frame.astype(np.float64)
    red = f[..., 0] - (f[..., 1] + f[..., 2]) / 2
    h, w = frame.shape[:2]
    scores = []
    for xy in MARKS:
        (r0, c0), (r1, c1) = pixel_of(xy + CELL * CELLS / 2 * np.array([-1, 1]), h, w), \
            pixel_of(xy + CELL * CELLS / 2 * np.array([1, -1]), h, w)
        rs, cs = slice(max(int(np.floor(r0)), 0), int(np.ceil(r1))), slice(max(int(np.floor(c0)), 0), int(np.ceil(c1)))
        scores.append(red[rs, cs].sum())
    return int(np.argmax(scores))
