"""Shared facts about the gymnasium-robotics Adroit door/hammer envs (v1) for the scripted
expert and the heuristic sources: observation layouts, the action <-> actuator-target map,
and a private MuJoCo copy of the door arm for kinematics (Jacobians, gravity) computed
from an observation alone, so that no env handle is needed.

Everything here was read off the env source and XML (adroit_door.py, adroit_hammer.py,
assets/adroit_hand/*.xml) in gymnasium-robotics 1.4.2.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

# ---------------------------------------------------------------- door (obs 39, act 28)
# obs = qpos[1:28] (ARRx..THJ0, 27), latch, door_hinge, palm xyz, handle xyz, palm-handle, open flag
DOOR_OBS_DIM, DOOR_ACT_DIM = 39, 28
DOOR_Q = slice(0, 27)            # qpos[1:28]: ARRx, ARRy, ARRz, WRJ1, WRJ0, fingers, thumb
DOOR_LATCH, DOOR_HINGE = 27, 28
DOOR_PALM, DOOR_HANDLE, DOOR_REL = slice(29, 32), slice(32, 35), slice(35, 38)
DOOR_OPEN_FLAG = 38
DOOR_SUCCESS_ANGLE = 1.35

# Actuator control ranges (model actuator_ctrlrange; the env maps a in [-1, 1] to mean + a * rng).
# Order: ARTz, ARRx, ARRy, ARRz, WRJ1, WRJ0, FF(J3,J2,J1,J0), MF(..), RF(..), LF(J4,J3,J2,J1,J0),
# TH(J4,J3,J2,J1,J0).
_FINGER_LO = [-0.44, 0.0, 0.0, 0.0]
_FINGER_HI = [0.44, 1.6, 1.6, 1.6]
_HAND_LO = np.array([-0.524, -0.79, *_FINGER_LO * 3, 0.0, *_FINGER_LO, -1.0, 0.0, -0.26, -0.52, -1.571])
_HAND_HI = np.array([0.175, 0.61, *_FINGER_HI * 3, 0.7, *_FINGER_HI, 1.0, 1.3, 0.26, 0.52, 0.0])
DOOR_CTRL_LO = np.concatenate([[-0.3, -0.75, -0.75, -1.0], _HAND_LO])
DOOR_CTRL_HI = np.concatenate([[0.5, 0.75, 0.75, 2.0], _HAND_HI])
HAMMER_CTRL_LO = np.concatenate([[-0.4, -0.3], _HAND_LO])
HAMMER_CTRL_HI = np.concatenate([[0.25, 0.3], _HAND_HI])

# Door geometry in the (unrotated) door-frame axes, from adroit_door.xml: the latch axis sits
# at frame + (0.14, 0, -0.025), the hinge at frame + (0.6, 0, 0), and S_handle at
# latch + R_y(latch) (0.15, -0.15, 0); the hinge turns about world z, the latch about y.
HANDLE_IN_LATCH = np.array([0.15, -0.15, 0.0])
LATCH_IN_HINGE = np.array([-0.46, 0.0, -0.025])

# ---------------------------------------------------------------- hammer (obs 46, act 26)
# obs = qpos[:-6] (ARRx, ARRy, WRJ1, WRJ0, fingers, thumb, nail slide: 27), hammer qvel (6),
# palm xyz, hammer xyz, hammer euler, nail xyz, nail force
HAMMER_OBS_DIM, HAMMER_ACT_DIM = 46, 26
HAMMER_Q = slice(0, 26)
HAMMER_PALM, HAMMER_OBJ, HAMMER_ROT, HAMMER_NAIL = slice(33, 36), slice(36, 39), slice(39, 42), slice(42, 45)
# The hammer head (site "tool") in the hammer body's frame: at reset the body sits at
# (0, -0.2, 0.035) with the head at (-0.2, -0.16, 0.035) and body axes x, -z, y.
HAMMER_HEAD_OFFSET = np.array([-0.2, 0.0, -0.04])


def euler_to_mat(e: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles as the Adroit envs observe them (gymnasium_robotics' quat2euler)
    -> (..., 3, 3) rotation matrices R = Rx(e0) Ry(e1) Rz(e2)."""
    e = np.asarray(e, dtype=np.float64)
    c, s = np.cos(e), np.sin(e)
    one, zero = np.ones(e.shape[:-1]), np.zeros(e.shape[:-1])

    def mat(rows):
        return np.stack([np.stack(r, -1) for r in rows], -2)
    rx = mat([[one, zero, zero], [zero, c[..., 0], -s[..., 0]], [zero, s[..., 0], c[..., 0]]])
    ry = mat([[c[..., 1], zero, s[..., 1]], [zero, one, zero], [-s[..., 1], zero, c[..., 1]]])
    rz = mat([[c[..., 2], -s[..., 2], zero], [s[..., 2], c[..., 2], zero], [zero, zero, one]])
    return rx @ ry @ rz


def hammer_head(obs: np.ndarray) -> np.ndarray:
    """(B, 46) raw hammer observations -> (B, 3) world position of the hammer head."""
    return obs[:, HAMMER_OBJ] + np.einsum("bij,j->bi", euler_to_mat(obs[:, HAMMER_ROT]), HAMMER_HEAD_OFFSET)


def to_action(ctrl: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Actuator targets (raw units) -> env action in [-1, 1] (inverse of mean + a * rng)."""
    mean, rng = (hi + lo) / 2, (hi - lo) / 2
    return np.clip((np.asarray(ctrl) - mean) / rng, -1.0, 1.0)


def from_action(action: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return (hi + lo) / 2 + np.clip(action, -1.0, 1.0) * (hi - lo) / 2


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def door_frame(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(hinge point, latch-axis point, door angle, latch angle) recovered from a door obs."""
    phi, lat = float(obs[DOOR_HINGE]), float(obs[DOOR_LATCH])
    handle = np.asarray(obs[DOOR_HANDLE], dtype=np.float64)
    latch = handle - rot_z(phi) @ rot_y(lat) @ HANDLE_IN_LATCH
    hinge = latch - rot_z(phi) @ LATCH_IN_HINGE
    return hinge, latch, phi, lat


def door_point(hinge: np.ndarray, phi: float, lat: float, p_latch: np.ndarray) -> np.ndarray:
    """World position of a point given in the latch frame (origin at the latch axis)."""
    return hinge + rot_z(phi) @ (LATCH_IN_HINGE + rot_y(lat) @ p_latch)


def door_xml() -> Path:
    import gymnasium_robotics  # noqa: PLC0415

    return Path(gymnasium_robotics.__file__).parent / "envs" / "assets" / "adroit_hand" / "adroit_door.xml"


@lru_cache(maxsize=1)
def _door_model():
    import mujoco  # noqa: PLC0415

    return mujoco.MjModel.from_xml_path(str(door_xml()))


class DoorArm:
    """A private kinematic copy of the door hand: pose, site Jacobian and gravity torques for
    a joint vector, with ARTz (absent from the obs) recovered from the observed palm."""

    ARM = slice(0, 6)  # ARTz, ARRx, ARRy, ARRz, WRJ1, WRJ0

    def __init__(self):
        import mujoco  # noqa: PLC0415

        self._mj = mujoco
        self.model = _door_model()
        self.data = mujoco.MjData(self.model)
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "S_grasp")
        self.lo = self.model.jnt_range[:28, 0].copy()
        self.hi = self.model.jnt_range[:28, 1].copy()
        self._jp = np.zeros((3, self.model.nv))
        self._jr = np.zeros((3, self.model.nv))

    def q_from_obs(self, obs: np.ndarray) -> np.ndarray:
        """The hand's 28 joint positions (ARTz first) from a door observation."""
        q = np.zeros(28)
        q[1:28] = obs[DOOR_Q]
        p0, _ = self.pose(q)
        axis = self.data.xaxis[0].copy()       # the slide axis (world), fixed
        q[0] = float(np.dot(np.asarray(obs[DOOR_PALM]) - p0, axis))
        return q

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Palm site position (3,) and orientation (3, 3) at hand joints q (28,)."""
        self.data.qpos[:28] = q
        self._mj.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site].copy(), self.data.site_xmat[self.site].reshape(3, 3).copy()

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, orientation, J (6, 6) over the arm joints ARTz..WRJ0) at q."""
        p, R = self.pose(q)
        self._mj.mj_comPos(self.model, self.data)
        self._mj.mj_jacSite(self.model, self.data, self._jp, self._jr, self.site)
        return p, R, np.vstack([self._jp[:, self.ARM], self._jr[:, self.ARM]])

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity forces on the 28 hand joints at rest in configuration q."""
        self.data.qpos[:28] = q
        self.data.qvel[:] = 0.0
        self._mj.mj_kinematics(self.model, self.data)
        self._mj.mj_comPos(self.model, self.data)
        out = np.zeros(self.model.nv)
        self._mj.mj_rne(self.model, self.data, 0, out)
        return out[:28]

    def ik(self, q: np.ndarray, p_goal: np.ndarray, R_goal: np.ndarray | None, w_rot: float = 0.3,
           iters: int = 4, damping: float = 0.03, posture: np.ndarray | None = None,
           w_posture: float = 0.02) -> np.ndarray:
        """Arm joints (ARTz..WRJ0) reaching the palm pose: damped least squares from q."""
        q = np.array(q, dtype=np.float64)
        for _ in range(iters):
            p, R, J = self.jacobian(q)
            err = [p_goal - p]
            rows = [J[:3]]
            if R_goal is not None:
                e_rot = 0.5 * sum(np.cross(R[:, i], R_goal[:, i]) for i in range(3))
                err.append(w_rot * e_rot)
                rows.append(w_rot * J[3:])
            if posture is not None:
                err.append(w_posture * (posture - q[self.ARM]))
                rows.append(w_posture * np.eye(6))
            A, b = np.vstack(rows), np.concatenate(err)
            dq = np.linalg.solve(A.T @ A + damping ** 2 * np.eye(6), A.T @ b)
            q[self.ARM] = np.clip(q[self.ARM] + dq, self.lo[self.ARM], self.hi[self.ARM])
        return q[self.ARM]
