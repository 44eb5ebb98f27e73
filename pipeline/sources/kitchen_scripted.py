"""A scripted, multi-modal expert for Franka Kitchen (FrankaKitchen-v1, gymnasium-robotics 1.4.2)
on the four sub-tasks microwave, kettle, light switch and slide cabinet.

Closed loop, from the 59-d observation alone (9 joint positions, 9 joint velocities, 21 object
positions, 20 object velocities): the expert copies the joint and object positions into a
private MuJoCo copy of the kitchen model, reads the handle / switch / kettle positions off it,
and drives the "end_effector" site with damped-least-squares IK on mj_jacSite (the arm's
redundancy pulled towards a per-sub-task posture in the task's null space), plus gravity
compensation (mj_rne) for the position servos. Free-space moves are straight lines in joint
space to an IK solution seeded in a branch known to work (each sub-task after the first starts
from a home posture near the reset one); moves near and in contact with things are Cartesian.
No learned component.

Action semantics (read off franka_env.py): the env sets each position servo's target to
observed q + 2 a dt (a in [-1, 1], dt = 0.08 s), so the action for a joint goal q* is
(q* + g(q*) / kp - q) / (2 dt), clipped; the fingers open at a = +1 and close at a = -1.

Sub-task plans (world frame; the gripper's approach axis is the site's z, its closing axis y):
  microwave:     gripper facing the door, pitched down onto the vertical handle bar; grasp it,
                 swing it along the door's arc about the hinge (the grip's yaw following part
                 of the swing), let go, back off;
  kettle:        gripper facing the kettle, pitched down; grasp the left post of its handle,
                 lift, carry it (smooth speed profile) to the back-left burner, set it down,
                 let go, back off;
  light switch:  closed gripper beside the switch lever, sweep it round its pivot to the left;
  slide cabinet: closed gripper beside the handle bar, push the door to the right.
Each contact phase ends as soon as the observed object state is inside the env's goal test
(with a margin). The order of the four is drawn at random per episode, and so are the speeds,
approach offsets and tilts, pauses, the home posture, how far each thing is moved and how high
the kettle is lifted, so that demonstrations are multi-modal. A sub-task already completed
(seen in the object state) is skipped, so the expert may also start mid-episode.

Measured (run_episode, seeds 0..49 / 50..99, the env's 280-step limit): all four sub-tasks
on 0.94 / 0.92 of episodes, mean 3.94 / 3.92 sub-tasks, ~236 steps an episode; failures are
mostly the kettle slipping or swinging in the one-post grasp, or a missed microwave handle.

Use:
  expert = ScriptedKitchenExpert(seed=0)
  expert.reset(rng); a = expert.act(obs)              # one env, explicit episode starts
  policy = expert.policy(); collect(task, policy, ...)  # pipeline.data.collect interface
`policy()` keeps one episode per batch row and starts a new one (new order) when a row jumps
back to the env's reset state or its step count reaches the episode limit.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

SUBTASKS = ("microwave", "kettle", "light switch", "slide cabinet")
OBS_DIM, ACT_DIM = 59, 9
MAX_STEPS = 280
HOME_TOL = 0.45           # rad: near enough the home posture to start the next sub-task
DT = 0.08                 # env step (40 x 2 ms)
VEL_SCALE = 2.0           # action 1 = 2 rad/s (franka_env: act_rng = 2)
KP = np.array([870.0] * 4 + [120.0] * 3)   # position-servo gains of the 7 arm joints

# object joint positions in the observation (obs[18:39] = qpos[9:30])
OBJ = slice(18, 39)
LIGHT, SLIDE, MICRO = 26, 28, 31
KETTLE_POS, KETTLE_QUAT = slice(32, 35), slice(35, 39)
# the env's reset state (kitchen_env.py init_qpos, first 9 and the objects' 21)
INIT_Q = np.array([0.148388, -1.768486, 1.843903, -2.476858, 0.260252, 0.712533, 1.595154, 0.047927, 0.037135])
INIT_KETTLE = np.array([-0.269397, 0.350383, 1.619447])
KETTLE_GOAL = np.array([-0.23, 0.75, 1.62])     # kitchen_env OBS_ELEMENT_GOALS["kettle"][:3]
KETTLE_POST = np.array([-0.092, 0.0, 0.175])    # the handle's left post, in the kettle body frame

# done tests on the observed object state (the env's test: distance to goal < 0.3)
_GOALS = {"microwave": (slice(31, 32), np.array([-0.75])),
          "kettle": (slice(32, 39), np.array([-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06])),
          "light switch": (slice(26, 28), np.array([-0.69, -0.05])),
          "slide cabinet": (slice(28, 29), np.array([0.37]))}
DONE_MARGIN = 0.22       # the expert calls a sub-task done a little inside the env's 0.3


def subtask_done(obs: np.ndarray, name: str, margin: float = DONE_MARGIN) -> bool:
    idx, goal = _GOALS[name]
    return bool(np.linalg.norm(np.asarray(obs)[idx] - goal) < margin)


def kitchen_xml() -> Path:
    import gymnasium_robotics  # noqa: PLC0415

    return (Path(gymnasium_robotics.__file__).parent / "envs" / "assets" / "kitchen_franka" / "kitchen_assets"
            / "kitchen_env_model.xml")


@lru_cache(maxsize=1)
def _kitchen_model():
    import mujoco  # noqa: PLC0415

    return mujoco.MjModel.from_xml_path(str(kitchen_xml()))


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def frame(approach: np.ndarray, closing: np.ndarray) -> np.ndarray:
    """Site orientation (columns x, y, z) with z = approach and y = the fingers' closing axis."""
    z = approach / np.linalg.norm(approach)
    y = closing - z * np.dot(closing, z)
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


class KitchenArm:
    """Private kinematic copy of the kitchen: positions of the things to handle, the
    end-effector pose and Jacobian, gravity torques and IK, all from an observation."""

    ARM = slice(0, 7)

    def __init__(self):
        import mujoco  # noqa: PLC0415

        self._mj = mujoco
        self.model = _kitchen_model()
        self.data = mujoco.MjData(self.model)
        name = lambda kind, n: mujoco.mj_name2id(self.model, kind, n)   # noqa: E731
        S = mujoco.mjtObj.mjOBJ_SITE
        self.ee = name(S, "end_effector")
        self.sites = {k: name(S, v) for k, v in (("micro", "microhandle_site"), ("kettle", "kettle_site"),
                                                   ("light", "light_site"), ("slide", "slide_site"))}
        door = name(mujoco.mjtObj.mjOBJ_BODY, "microdoorroot")
        switch = name(mujoco.mjtObj.mjOBJ_BODY, "lightswitchroot")
        self.lo = self.model.jnt_range[:7, 0] + 0.01
        self.hi = self.model.jnt_range[:7, 1] - 0.01
        self._jp = np.zeros((3, self.model.nv))
        self._jr = np.zeros((3, self.model.nv))
        # the microwave door: hinge point (world), its yaw at angle 0, the handle in the door frame
        self.data.qpos[:] = 0.0
        mujoco.mj_kinematics(self.model, self.data)
        self.hinge = self.data.xpos[door].copy()
        R = self.data.xmat[door].reshape(3, 3)
        self.door_yaw0 = float(np.arctan2(R[1, 0], R[0, 0]))
        self.handle_in_door = R.T @ (self.data.site_xpos[self.sites["micro"]] - self.hinge)
        # the light switch lever: its pivot (world; it turns about z) and its tip relative to it
        self.switch_pivot = self.data.xpos[switch].copy()
        self.switch_tip = self.data.site_xpos[self.sites["light"]] - self.switch_pivot

    def set_obs(self, obs: np.ndarray) -> None:
        obs = np.asarray(obs, dtype=np.float64)
        self.data.qpos[:9] = obs[:9]
        self.data.qpos[9:30] = obs[OBJ]
        self._mj.mj_kinematics(self.model, self.data)

    def site(self, key: str) -> np.ndarray:
        return self.data.site_xpos[self.sites[key]].copy()

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self.ee].copy(), self.data.site_xmat[self.ee].reshape(3, 3).copy()

    def _set_arm(self, q: np.ndarray) -> None:
        self.data.qpos[:7] = q
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_comPos(self.model, self.data)

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, orientation, J (6, 7) over the arm joints) at arm joints q (7,)."""
        self._set_arm(q)
        self._mj.mj_jacSite(self.model, self.data, self._jp, self._jr, self.ee)
        p, R = self.pose()
        return p, R, np.vstack([self._jp[:, self.ARM], self._jr[:, self.ARM]])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torques on the 7 arm joints at rest at q."""
        self._set_arm(q)
        qvel = self.data.qvel.copy()
        self.data.qvel[:] = 0.0
        out = np.zeros(self.model.nv)
        self._mj.mj_rne(self.model, self.data, 0, out)
        self.data.qvel[:] = qvel
        return out[:7]

    def ik(self, q: np.ndarray, p_goal: np.ndarray, R_goal: np.ndarray | None, w_rot: float = 0.5,
           iters: int = 4, damping: float = 0.05, posture: np.ndarray | None = None,
           k_posture: float = 0.1) -> np.ndarray:
        """Arm joints (7,) bringing the site to (p_goal, R_goal): damped least squares from q;
        with `posture`, the arm's redundancy (the task's null space) is pulled towards it."""
        q = np.array(q[:7], dtype=np.float64)
        for _ in range(iters):
            p, R, J = self.jacobian(q)
            err, rows = [p_goal - p], [J[:3]]
            if R_goal is not None:
                err.append(w_rot * 0.5 * sum(np.cross(R[:, i], R_goal[:, i]) for i in range(3)))
                rows.append(w_rot * J[3:])
            A, b = np.vstack(rows), np.concatenate(err)
            H = A.T @ A + damping ** 2 * np.eye(7)
            dq = np.linalg.solve(H, A.T @ b)
            if posture is not None:
                null = np.eye(7) - np.linalg.solve(H, A.T @ A)
                dq += null @ (k_posture * (posture - q))
            q = np.clip(q + dq, self.lo, self.hi)
        return q


@dataclass
class _Episode:
    order: list[str]
    speed: float                      # Cartesian target speed near things, m / step
    jspeed: float                     # joint speed of the free-space moves, rad / step
    standoff: float                   # pre-contact distance in front of a handle (m)
    jitter: np.ndarray                # small offset (m) of the pre-contact poses
    pause: int                        # steps of stillness at the start
    gap: int                          # steps of stillness between sub-tasks
    door_goal: float                  # microwave angle aimed at (rad, negative = open)
    door_rate: float                  # rad / step
    door_tilt: float                  # gripper pitched down onto the handle bar by this (rad)
    door_follow: float                # fraction of the door's swing the gripper's yaw follows
    lift: float                       # kettle lift height (m)
    carry_speed: float                # top speed carrying the kettle (m / step)
    kettle_tilt: float                # gripper pitched down onto the kettle's handle post (rad)
    kettle_goal: np.ndarray           # where the kettle body is carried (world)
    switch_reach: float               # light switch: pushed this fraction of the lever's length out
    switch_goal: float                # ... round to this angle (rad)
    switch_rate: float                # ... at this rate (rad / step)
    push: float                       # slide cabinet: how far the door is pushed (m)
    home: np.ndarray = field(default_factory=lambda: INIT_Q[:7].copy())   # posture between sub-tasks
    t: int = 0
    task: str | None = None           # current sub-task
    phase: int = 0
    t_phase: int = 0
    target: np.ndarray | None = None  # current Cartesian site target
    q_cmd: np.ndarray | None = None   # joint goal of a free-space move (None: follow `target`)
    R: np.ndarray | None = None       # current site orientation goal
    grip: float = 1.0                 # +1 open, -1 closed
    done: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)


# Arm postures that pick the IK branch of each sub-task's approach (its joint-space move is
# solved from here, and the arm's redundancy is pulled towards it during the Cartesian moves):
# microwave: reaches the handle facing the door and can follow the door's swing (found by IK
# from the reset posture; another branch runs into the joint limits half-way); kettle: reaches
# its left handle post pitched down 0.6 - 0.9 rad and can carry it to the back burner without
# leaving the branch (multi-start IK, checked along the carry); light switch, slide cabinet: IK
# from the reset posture (from elsewhere the IK can land in branches whose joint-space route
# swings the arm round behind the robot).
MICROWAVE_SEED = np.array([-1.31, -1.75, 1.98, -1.31, -1.12, 1.11, 2.81])
KETTLE_SEED = np.array([-0.52, -0.73, 1.88, -2.76, 0.36, 1.52, 1.13])
LIGHT_SEED = np.array([-1.24, -1.16, 1.4, -2.29, -0.09, 1.99, 1.21])
SLIDE_SEED = np.array([-0.74, -0.45, 0.79, -1.89, -0.19, 1.57, 0.5])
HIGH = ("light switch", "slide cabinet")   # up by the hood: the slide cabinet may follow the switch directly

# site-to-grasp-centre offset along the approach axis (the finger pads span -1.4 .. +3.8 cm from the site)
REACH = 0.015


class ScriptedKitchenExpert:
    """Scripted Franka Kitchen expert; see the module docstring."""

    ref = "scripted-kitchen"

    def __init__(self, seed: int | None = 0, order: tuple[str, ...] | None = None, max_steps: int = MAX_STEPS):
        self.rng = np.random.default_rng(seed)
        self.fixed_order = tuple(order) if order is not None else None
        self.max_steps = max_steps
        self.arm = KitchenArm()
        self.ep: _Episode | None = None
        self._rows: list[_Episode | None] = []
        self._prev: list[np.ndarray | None] = []

    # ------------------------------------------------------------------ episodes
    def reset(self, rng: np.random.Generator | None = None, order: tuple[str, ...] | None = None) -> _Episode:
        """Start an episode: draw its sub-task order (unless fixed) and timing from `rng`."""
        self.ep = self.new_episode(rng if rng is not None else self.rng, order)
        return self.ep

    def new_episode(self, rng: np.random.Generator, order: tuple[str, ...] | None = None) -> _Episode:
        order = order or self.fixed_order
        order = list(order) if order else [SUBTASKS[i] for i in rng.permutation(len(SUBTASKS))]
        return _Episode(order=order, speed=rng.uniform(0.045, 0.06), jspeed=rng.uniform(0.14, 0.16), standoff=rng.uniform(0.08, 0.13),
                        jitter=rng.uniform(-1, 1, 3) * np.array([0.02, 0.0, 0.02]),
                        pause=int(rng.integers(0, 4)), gap=int(rng.integers(0, 3)),
                        door_goal=rng.uniform(-0.7, -0.6), door_rate=rng.uniform(0.05, 0.07),
                        door_tilt=rng.uniform(0.4, 0.8), door_follow=rng.uniform(0.3, 0.6),
                        lift=rng.uniform(0.04, 0.07), carry_speed=rng.uniform(0.03, 0.04), kettle_tilt=rng.uniform(0.6, 0.9),
                        kettle_goal=KETTLE_GOAL + np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.07, -0.03), 0.0]),
                        switch_reach=rng.uniform(0.7, 0.9), switch_goal=rng.uniform(-0.7, -0.6),
                        switch_rate=rng.uniform(0.08, 0.12), push=rng.uniform(0.3, 0.36),
                        home=np.clip(INIT_Q[:7] + rng.uniform(-0.1, 0.1, 7), self.arm.lo + 0.05, self.arm.hi - 0.05))

    @property
    def order(self) -> list[str] | None:
        return list(self.ep.order) if self.ep is not None else None

    # ------------------------------------------------------------------ acting
    def act(self, obs: np.ndarray, env=None) -> np.ndarray:
        """Action (9,) in [-1, 1] for one observation (59,); `env` is not used."""
        if self.ep is None:
            self.reset()
        return self.step(self.ep, np.asarray(obs, dtype=np.float64))

    __call__ = act

    def policy(self):
        """A `pipeline.data.collect` Policy: obs (B, 59) -> actions (B, 9), one episode per
        batch row, a new episode (new order) when a row jumps back to the reset state."""
        def policy(obs: np.ndarray) -> np.ndarray:
            obs = np.asarray(obs, dtype=np.float64).reshape(-1, OBS_DIM)
            if len(self._rows) != len(obs):
                self._rows, self._prev = [None] * len(obs), [None] * len(obs)
            out = np.empty((len(obs), ACT_DIM))
            for i, o in enumerate(obs):
                ep = self._rows[i]
                if is_episode_start(o, self._prev[i]) or ep is None or ep.t >= self.max_steps:
                    ep = self._rows[i] = self.new_episode(self.rng)
                self._prev[i] = o.copy()
                out[i] = self.step(ep, o)
            return out
        return policy

    def step(self, ep: _Episode, obs: np.ndarray) -> np.ndarray:
        """One closed-loop step of episode `ep` at observation `obs` -> action (9,)."""
        arm = self.arm
        arm.set_obs(obs)
        q = obs[:7]
        ee, R_now = arm.pose()
        ep.t += 1
        ep.t_phase += 1
        if ep.target is None:
            ep.target, ep.R = ee.copy(), R_now.copy()
        if ep.t <= ep.pause:
            return self._action(obs, arm.ik(q, ep.target, ep.R), ep.grip)
        if ep.task is None or ep.task in ep.done:
            self._next_task(ep, obs)
        if ep.task is not None and ep.phase < 0:     # back to the home posture between sub-tasks
            ep.q_cmd = ep.home
            if np.max(np.abs(ep.home - q)) < HOME_TOL or ep.t_phase > 40:
                ep.q_cmd = None
                ep.target, ep.R = ee.copy(), R_now.copy()
                self._enter(ep, 0)
        elif ep.task is not None:
            getattr(self, "_" + ep.task.replace(" ", "_"))(ep, obs, ee)
        if ep.q_cmd is not None:        # free-space move: straight in joint space
            dq = ep.q_cmd - q
            n = float(np.max(np.abs(dq)))
            ep.target = ee.copy()
            return self._action(obs, q + dq * min(1.0, ep.jspeed / max(n, 1e-9)), ep.grip)
        q_goal = arm.ik(q, ep.target, ep.R, w_rot=0.6, posture=self._posture(ep))
        return self._action(obs, q_goal, ep.grip)

    @staticmethod
    def _posture(ep: _Episode) -> np.ndarray:
        """Where the arm's redundancy is pulled during Cartesian moves: the sub-task's seeded
        branch (the home posture between sub-tasks)."""
        return {"microwave": MICROWAVE_SEED, "kettle": KETTLE_SEED, "light switch": LIGHT_SEED,
                "slide cabinet": SLIDE_SEED}.get(ep.task, ep.home)

    def _reach(self, ep: _Episode, q: np.ndarray, p: np.ndarray, R: np.ndarray, seed: np.ndarray | None = None) -> float:
        """Free-space move to the site pose (p, R): IK from `seed` (first call) or the last
        solution, then a joint-space move there; returns the largest joint error left."""
        qs = ep.extra.get("q_pre")
        first = qs is None
        if first:
            qs = np.asarray(seed if seed is not None else q, dtype=np.float64)
        qs = self.arm.ik(qs, p, R, iters=40 if first else 3)
        ep.extra["q_pre"] = ep.q_cmd = qs
        return float(np.max(np.abs(qs - q)))

    def _arrived(self, ep: _Episode, err: float, p: np.ndarray, R: np.ndarray, next_phase: int) -> None:
        """End a free-space move once the joints are there (or it times out)."""
        if err < 0.08 or ep.t_phase > 30:
            ep.q_cmd = None
            ep.target, ep.R = p.copy(), R.copy()
            self._enter(ep, next_phase)

    def _action(self, obs: np.ndarray, q_goal: np.ndarray, grip: float) -> np.ndarray:
        g = self.arm.gravity(q_goal)
        a = np.empty(ACT_DIM)
        a[:7] = (q_goal + g / KP - obs[:7]) / (VEL_SCALE * DT)
        a[7:] = grip
        return np.clip(a, -1.0, 1.0)

    def _next_task(self, ep: _Episode, obs: np.ndarray) -> None:
        for name in ep.order:
            if name not in ep.done and subtask_done(obs, name):
                ep.done.append(name)
        todo = [n for n in ep.order if n not in ep.done]
        ep.task = todo[0] if todo else None
        ep.phase, ep.t_phase = 0, -ep.gap if ep.done else 0
        direct = ep.task in HIGH and ep.done and ep.done[-1] in HIGH and ep.task != "light switch"
        if ep.done and not direct and np.max(np.abs(ep.home - obs[:7])) > HOME_TOL:
            ep.phase = -1           # back to the home posture first: the joint-space moves into
            # the seeded IK branches are only known to be clear of things from there
        ep.extra = {}
        if ep.task is None:         # all done: hold still, gripper open
            ep.grip = 1.0

    @staticmethod
    def _enter(ep: _Episode, phase: int) -> None:
        ep.phase, ep.t_phase = phase, 0

    @staticmethod
    def _move(ep: _Episode, goal: np.ndarray, speed: float) -> float:
        """Move the Cartesian target towards `goal` by at most `speed`; returns the distance left."""
        step = goal - ep.target
        n = float(np.linalg.norm(step))
        ep.target = goal.copy() if n <= speed else ep.target + step * (speed / n)
        return max(0.0, n - speed)

    def _finish(self, ep: _Episode) -> None:
        ep.done.append(ep.task)
        ep.task = None

    # ------------------------------------------------------------------ sub-tasks
    def _microwave(self, ep: _Episode, obs: np.ndarray, ee: np.ndarray) -> None:
        arm = self.arm
        theta = float(obs[MICRO])

        def door(th: float, out: float) -> tuple[np.ndarray, np.ndarray]:
            """Site position `out` m back from the handle along the approach, and the gripper
            orientation, with the door at angle th: the gripper comes at the bar tilted down by
            `door_tilt` and turns with the door by the fraction `door_follow` of its angle only
            (the arm cannot follow the full swing; the round bar lets the grip turn)."""
            Rz = rot_z(arm.door_yaw0 + th)
            Rf = rot_z(arm.door_yaw0 + ep.door_follow * th)
            app = Rf @ np.array([0.0, np.cos(ep.door_tilt), -np.sin(ep.door_tilt)])
            p = arm.hinge + Rz @ arm.handle_in_door - app * (REACH + out)
            return p, frame(app, Rf @ np.array([1.0, 0.0, 0.0]))

        if ep.phase == 0:            # to the pre-grasp pose in front of the handle, gripper open
            if ep.t_phase <= 0:
                return
            p, R = door(theta, ep.standoff)
            p = p + ep.jitter
            ep.grip = 1.0
            self._arrived(ep, self._reach(ep, obs[:7], p, R, MICROWAVE_SEED), p, R, 1)
        elif ep.phase == 1:          # in onto the handle
            p, ep.R = door(theta, 0.0)
            self._move(ep, p, 0.6 * ep.speed)
            if np.linalg.norm(ee - p) < 0.015 or ep.t_phase > 10:
                self._enter(ep, 2)
        elif ep.phase == 2:          # close the gripper
            ep.grip = -1.0
            if ep.t_phase >= 3:
                self._enter(ep, 3)
                ep.extra["th"] = theta
        elif ep.phase == 3:          # swing the door open along its arc
            th = max(ep.door_goal, ep.extra["th"] - ep.door_rate, theta - 0.12)
            ep.extra["th"] = th
            ep.target, ep.R = door(th, 0.0)
            if subtask_done(obs, "microwave") or theta <= ep.door_goal + 0.05 or ep.t_phase > 40:
                self._enter(ep, 4)
        elif ep.phase == 4:          # let go and back off
            ep.grip = 1.0
            if ep.t_phase >= 2:
                p, _ = door(theta, 0.12)
                self._move(ep, p, ep.speed)
                if ep.t_phase >= 5:
                    self._finish(ep)

    def _kettle(self, ep: _Episode, obs: np.ndarray, ee: np.ndarray) -> None:
        # grasp the handle's left post (a vertical bar, 4.6 cm thick: the 6.4 cm handle
        # itself leaves the 8 cm gripper no room) from the front, lift, carry, set down
        fwd = np.array([0.0, np.cos(ep.kettle_tilt), -np.sin(ep.kettle_tilt)])   # pitched down
        R = frame(fwd, np.array([1.0, 0.0, 0.0]))
        body = obs[KETTLE_POS]
        post = body + KETTLE_POST
        grasp = post - fwd * REACH
        if ep.phase == 0:
            if ep.t_phase <= 0:
                return
            ep.grip = 1.0
            p = grasp - fwd * ep.standoff + np.array([0.0, 0.0, 0.03]) + ep.jitter * np.array([0.3, 0.0, 0.3])
            self._arrived(ep, self._reach(ep, obs[:7], p, R, KETTLE_SEED), p, R, 1)
        elif ep.phase == 1:          # in onto the post
            ep.R = R
            self._move(ep, grasp, 0.6 * ep.speed)
            if np.linalg.norm(ee - grasp) < 0.012 or ep.t_phase > 10:
                self._enter(ep, 2)
        elif ep.phase == 2:          # close
            ep.grip = -1.0
            if ep.t_phase >= 3:
                self._enter(ep, 3)
                ep.extra["off"] = grasp - body      # the grasp, relative to the kettle body
                ep.extra["lift"] = grasp + np.array([0.0, 0.0, ep.lift])
        elif ep.phase == 3:          # lift
            self._move(ep, ep.extra["lift"], 0.03)
            if ep.t_phase >= 2:
                self._enter(ep, 4)
        elif ep.phase == 4:          # carry it over the goal burner
            # (smooth speed profile: the kettle hangs from one post and swings round it if jerked)
            goal = ep.kettle_goal + ep.extra["off"] + np.array([0.0, 0.0, ep.lift])
            dist = float(np.linalg.norm(goal - ep.target))
            v = min(ep.carry_speed, 0.006 * ep.t_phase, 0.004 + 0.25 * dist)
            left = self._move(ep, goal, v)
            if subtask_done(obs, "kettle") or (left < 1e-6 and np.linalg.norm(ee - goal) < 0.03) or ep.t_phase > 35:
                self._enter(ep, 5)
        elif ep.phase == 5:          # set it down
            goal = ep.kettle_goal + ep.extra["off"] + np.array([0.0, 0.0, 0.005])
            self._move(ep, goal, 0.02)
            if ep.t_phase >= 3:
                self._enter(ep, 6)
        elif ep.phase == 6:          # let go, back off
            ep.grip = 1.0
            if ep.t_phase >= 2:
                self._move(ep, ep.target - fwd * 0.1 + np.array([0.0, 0.0, 0.05]), ep.speed)
                if ep.t_phase >= 4:
                    self._finish(ep)

    def _light_switch(self, ep: _Episode, obs: np.ndarray, ee: np.ndarray) -> None:
        # closed fingers beside the lever (on its right), swept round its pivot to the left
        arm = self.arm
        fwd = np.array([0.0, 1.0, 0.0])
        R = frame(fwd, np.array([1.0, 0.0, 0.0]))
        lat = float(obs[LIGHT])

        def beside(angle: float, out: float) -> np.ndarray:
            """Site position with the finger pads `out` m right of the lever's tip end, the
            lever at `angle`."""
            Rz = rot_z(angle)
            tip = Rz @ arm.switch_tip
            side = Rz @ np.array([1.0, 0.0, 0.0])
            p = arm.switch_pivot + ep.switch_reach * tip + out * side
            return p - fwd * REACH

        if ep.phase == 0:
            if ep.t_phase <= 0:
                return
            ep.grip = -1.0
            p = beside(lat, 0.075) - fwd * ep.standoff + ep.jitter * np.array([0.3, 0, 0.5])
            self._arrived(ep, self._reach(ep, obs[:7], p, R, LIGHT_SEED), p, R, 1)
        elif ep.phase == 1:          # in beside the lever
            goal = beside(lat, 0.07)
            ep.R = R
            self._move(ep, goal, 0.6 * ep.speed)
            if np.linalg.norm(ee - goal) < 0.02 or ep.t_phase > 10:
                self._enter(ep, 2)
                ep.extra["a"] = lat
        elif ep.phase == 2:          # sweep it round to the left
            ep.extra["a"] = max(ep.switch_goal, ep.extra["a"] - ep.switch_rate, lat - 0.3)
            self._move(ep, beside(ep.extra["a"], 0.02), 0.05)
            if subtask_done(obs, "light switch") or lat <= ep.switch_goal + 0.1 or ep.t_phase > 25:
                self._enter(ep, 3)
        elif ep.phase == 3:          # back off
            self._move(ep, ep.target - fwd * 0.1, ep.speed)
            if ep.t_phase >= 3:
                self._finish(ep)

    def _slide_cabinet(self, ep: _Episode, obs: np.ndarray, ee: np.ndarray) -> None:
        fwd = np.array([0.0, 1.0, 0.0])
        R = frame(fwd, np.array([1.0, 0.0, 0.0]))
        bar = self.arm.site("slide")
        if ep.phase == 0:
            if ep.t_phase <= 0:
                return
            ep.grip = -1.0
            ep.extra.setdefault("x0", bar[0])
            p = bar + np.array([-0.065, -REACH - ep.standoff, 0.0]) + ep.jitter * np.array([0.3, 0, 1.0])
            self._arrived(ep, self._reach(ep, obs[:7], p, R, SLIDE_SEED), p, R, 1)
        elif ep.phase == 1:
            goal = np.array([bar[0] - 0.065, bar[1] - REACH + 0.02, bar[2]])
            self._move(ep, goal, 0.6 * ep.speed)
            if np.linalg.norm(ee - goal) < 0.02 or ep.t_phase > 10:
                self._enter(ep, 2)
        elif ep.phase == 2:          # push the door to the right
            goal = np.array([ep.extra["x0"] + ep.push, ep.target[1], ep.target[2]])
            left = self._move(ep, goal, 0.03)
            if subtask_done(obs, "slide cabinet") or obs[SLIDE] >= ep.push - 0.04 or left < 1e-6 or ep.t_phase > 25:
                self._enter(ep, 3)
        elif ep.phase == 3:
            self._move(ep, ep.target - fwd * 0.1, ep.speed)
            if ep.t_phase >= 3:
                self._finish(ep)


def is_reset_obs(obs: np.ndarray, tol: float = 0.02) -> bool:
    """Whether a kitchen observation is (within the env's noise) its reset state: arm at the
    initial posture, kettle where it starts, microwave, switch and cabinet closed."""
    o = np.asarray(obs, dtype=np.float64)
    return bool(np.all(np.abs(o[:7] - INIT_Q[:7]) < tol) and np.all(np.abs(o[KETTLE_POS] - INIT_KETTLE) < tol)
                and abs(o[MICRO]) < tol and abs(o[SLIDE]) < tol and abs(o[LIGHT]) < tol)


def is_episode_start(obs: np.ndarray, prev: np.ndarray | None) -> bool:
    """A row's first observation, or one back at the reset state right after one that was not."""
    return prev is None or (is_reset_obs(obs) and not is_reset_obs(prev))


def run_episode(expert: ScriptedKitchenExpert, env, seed: int, rng: np.random.Generator | None = None,
                order: tuple[str, ...] | None = None, record: bool = False):
    """Roll the expert out for one episode of `env` (a kitchen env whose observation is the
    59-d vector, reset with `seed`); returns (completed sub-tasks in order, steps, trace)."""
    obs, _ = env.reset(seed=seed)
    obs = obs["observation"] if isinstance(obs, dict) else obs
    expert.reset(rng if rng is not None else np.random.default_rng(seed), order=order)
    done: list[str] = []
    trace = []
    steps = 0
    while True:
        obs, _, term, trunc, info = env.step(expert.act(obs))
        obs = obs["observation"] if isinstance(obs, dict) else obs
        steps += 1
        done = list(info.get("episode_task_completions", done))
        if record:
            trace.append((expert.ep.task, expert.ep.phase, np.asarray(obs).copy(), expert.arm.pose()[0]))
        if term or trunc:
            break
    return done, steps, trace
