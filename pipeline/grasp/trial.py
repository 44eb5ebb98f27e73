"""A MuJoCo grasp test for ACRONYM-style Panda gripper poses.

One model holds a free-floating two-finger parallel-jaw gripper and one free object; each
pose is tested by resetting ``mjData`` (the model is built once, see :class:`GraspTester`).

Gripper (``GraspTestConfig.gripper="panda"``, the default; gripper frame of
:mod:`pipeline.grasp.heuristic`: approach +z, closing ±x): the hand and each finger are convex
mesh geoms whose shape was measured on ACRONYM's ``franka_gripper_collision_mesh.stl``: the
hand 0.2 m wide (x), 63 mm deep (y) near its base and ~40 mm above z = 0.02, up to z = 0.066;
each finger a fingertip pad 14 mm thick, 17.5 mm wide (y), whose flat inner face spans only
z in [0.0946, 0.1122], on a base at x in [0.055, 0.065] joined by a slanted face. The inner
pad faces sit at x = ±q, q in [0, 0.04] the finger opening (slide joints along ±x, position
actuators with a force limit). ``gripper="boxes"`` is the first model (finger boxes with a
flat inner face over z in [0.066, 0.1122], a 60 mm deep palm). The fingertip midpoint is at
z = 0.1034. The hand is a free body welded
(equality constraint) to a mocap target that follows the commanded motion, so it has real
velocities and carries the object by friction (a mocap body teleports, which friction cannot
follow); the fingers are its jointed children. Gravity acts on the object only (an applied
force ``m g`` after closing), so the hand never sags under its own weight.

Object: a box geom (:meth:`GraspTester.box`), primitive parts (:meth:`GraspTester.primitives`,
exact collisions, for procedural objects) or a mesh (:meth:`GraspTester.mesh`). MuJoCo
collides a mesh geom as its *convex hull*, which makes a mug's opening and handle solid; so
``mesh`` decomposes the mesh into convex pieces with CoACD by default
(:mod:`pipeline.grasp.decompose`, cached on disk) and collides one mesh geom per piece
(``decompose=False``: the single hull).

Test (per pose T, gripper frame -> object frame; the object frame is the world frame, z up):
1. gravity off, fingers open (0.04), gripper at T; a pose whose gripper touches the object
   (penetration deeper than ``collision_tol``) fails with ``collided=True``;
2. close the fingers (``close_s``); 3. gravity on, lift the gripper by ``lift_m`` along world
   +z (``lift_s``) then shake it (vertical oscillation and rotation about the closing axis,
   ``shake_s``); 4. success iff the object still touches both fingers (stays between them),
   the rule behind ACRONYM's ``object_in_gripper`` label; and, with ``max_slip_rad`` (default
   0.25 rad), the object must not have turned in the hand by more than that since closing.
   With ``start_clearance`` (default 2 mm) a pose whose open gripper comes that close to the
   object counts as starting in collision.

Agreement with ACRONYM's labels (``python -m bench.grasp``: 100 labelled-good and 100
labelled-bad grasps per object, seeded; good grasps that pass / bad grasps that fail):

=====================================  ===============  ===============
model                                   mug              table
=====================================  ===============  ===============
first model (boxes, friction 1), hull   22/100, 59/100   0/100, 100/100
first model, CoACD pieces (29 / 18)     98/100, 16/100   78/100, 42/100
default (panda, friction 0.5,           68/100, 91/100   59/100, 91/100
2 mm start clearance, 0.25 rad slip),
CoACD pieces
=====================================  ===============  ===============

The hull made most grasps start in collision; with the pieces nearly everything held,
labelled-bad grasps too: ACRONYM's bad mug grasps are mostly whole-body grasps 74-78 mm
wide (1-3 mm of clearance per finger), whose labels look random (35% good), and bad table
grasps turn in the hand. Friction 0.5, the clearance and the slip limit were chosen on a
different 40 + 40 sample per object (the finger geometry alone changed nothing); they are a
calibration to two objects, not a validated model of ACRONYM's FleX simulation.
Speed (one thread, 2 shared cores): ~15-55 fully simulated tests/s on the decomposed mug and
table, ~25-60/s on primitives; poses rejected at the start cost ~nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from pipeline.grasp.acronym import Mesh

FINGER_OPEN = 0.04  # m, per finger
PALM_TOP = 0.066
FINGER_TIP = 0.1122


@dataclass
class GraspTestConfig:
    timestep: float = 0.002
    close_s: float = 0.35
    close_speed: float = 0.2  # m/s per finger
    lift_s: float = 0.3
    shake_s: float = 0.5
    lift_m: float = 0.10
    shake_amp_m: float = 0.02  # vertical shake amplitude
    shake_amp_rad: float = 0.3  # rotational shake amplitude about the closing (x) axis
    shake_hz: float = 3.0
    # N per finger; None: ``force_per_weight`` x the object's weight, capped at ``max_force``.
    # Soft contacts penetrate by ~force/(object mass) so a fixed Panda-like 20-70 N crushes a
    # 13 g ACRONYM mug through its hull; what decides holding is the force-to-weight ratio.
    finger_force: float | None = None
    force_per_weight: float = 20.0
    max_force: float = 35.0  # Panda hand: 70 N continuous for both fingers
    contact_timeconst: float = 0.004  # s, solref of gripper/object contacts (>= 2 timesteps)
    # 0.5, not ACRONYM's object/friction 1.0: with 1.0 nearly every grasp of the ACRONYM mug
    # held, labelled-bad ones included (see bench/grasp.py)
    friction: float = 0.5
    torsional: float = 0.01  # m, torsional friction (about the patch radius of a finger pad)
    collision_tol: float = 1e-3  # m of initial penetration tolerated
    gravity: float = 9.81
    weld_timeconst: float = 0.01  # s, stiffness of the weld pulling the hand to the target
    # "panda": hand and fingers as convex hulls of the ACRONYM collision mesh's measured shape
    # (fingertip pads 17.5 mm wide, inner faces only over z in [0.0946, 0.1122]); "boxes": the
    # first model (flat finger boxes over the whole finger length, a fat palm)
    gripper: str = "panda"
    # success also needs the object to stay put in the hand: its pose relative to the hand
    # after shaking differs from the one after closing by at most these (None: not checked)
    max_slip_m: float | None = None
    # m: a pose whose open gripper comes closer than this to the object counts as starting in
    # collision (0: only real penetration, deeper than collision_tol, does)
    start_clearance: float = 0.002
    max_slip_rad: float | None = 0.25


@dataclass
class GraspResult:
    """Per-pose outcome arrays, each (N,) bool: ``success``, ``collided`` (failed at start)."""

    success: np.ndarray
    collided: np.ndarray


def _fmt(a) -> str:
    return " ".join(f"{x:.9g}" for x in np.asarray(a).ravel())


# Panda hand (ACRONYM collision mesh, measured; gripper frame, metres): the hand body is the
# convex hull of these points (mirrored in x and y); it is 0.2 m wide in x, 63 mm deep in y at
# its base (z < 0.015) and ~40 mm above z = 0.02, ending at PALM_TOP.
_HAND_PTS = [(0.100, 0.0316, -0.026), (0.100, 0.0316, 0.0143), (0.100, 0.0207, 0.0209),
             (0.100, 0.0190, 0.0586), (0.097, 0.0173, PALM_TOP)]
# one finger, open (inner pad face at x = FINGER_OPEN): a pad x in [0.040, 0.054],
# |y| <= 0.0087, z in [0.0946, 0.1122], on a base x in [0.055, 0.065], |y| <= 0.0105 that rises
# from the palm to z = 0.0768; the hull's slanted inner face joins them (as on the mesh).
_FINGER_PTS = [(0.040, 0.0087, 0.0946), (0.040, 0.0087, FINGER_TIP), (0.054, 0.0087, FINGER_TIP),
               (0.055, 0.0105, 0.0768), (0.065, 0.0105, 0.0768), (0.055, 0.0105, PALM_TOP),
               (0.065, 0.0105, PALM_TOP)]


def _mirror(points, axes) -> np.ndarray:
    out = []
    for p in points:
        for sx in ((1, -1) if 0 in axes else (1,)):
            for sy in ((1, -1) if 1 in axes else (1,)):
                out.append((sx * p[0], sy * p[1], p[2]))
    return np.unique(np.array(out), axis=0)


def _gripper_assets(cfg: GraspTestConfig) -> str:
    if cfg.gripper != "panda":
        return ""
    hand = _mirror(_HAND_PTS, (0, 1))
    finger = _mirror(_FINGER_PTS, (1,)) - (FINGER_OPEN, 0.0, 0.0)  # inner face at x = q
    return (f'<mesh name="hand" vertex="{_fmt(hand)}" inertia="convex"/>'
            f'<mesh name="finger_l" vertex="{_fmt(finger)}" inertia="convex"/>'
            f'<mesh name="finger_r" vertex="{_fmt(finger * (-1.0, 1.0, 1.0))}" inertia="convex"/>')


def _gripper_xml(cfg: GraspTestConfig) -> str:
    gc = f'contype="1" conaffinity="0" condim="4" solref="{cfg.contact_timeconst} 1"'
    fr = f'friction="{cfg.friction} {cfg.torsional} 0.0001"'
    if cfg.gripper == "panda":
        palm = f'<geom name="palm" type="mesh" mesh="hand" mass="0.6" {gc} {fr} rgba=".8 .8 .8 .5"/>'
        fl = f'<geom name="finger_l" type="mesh" mesh="finger_l" mass="0.05" {gc} {fr}/>'
        frr = f'<geom name="finger_r" type="mesh" mesh="finger_r" mass="0.05" {gc} {fr}/>'
    elif cfg.gripper == "boxes":
        fz = 0.5 * (PALM_TOP + FINGER_TIP)
        fh = 0.5 * (FINGER_TIP - PALM_TOP)
        palm = (f'<geom name="palm" type="box" size="0.1 0.03 {PALM_TOP / 2}" pos="0 0 {PALM_TOP / 2}" '
                f'mass="0.6" {gc} {fr} rgba=".8 .8 .8 .5"/>')
        fl = f'<geom name="finger_l" type="box" size="0.01 0.01 {fh}" pos="0.01 0 {fz}" mass="0.05" {gc} {fr}/>'
        frr = f'<geom name="finger_r" type="box" size="0.01 0.01 {fh}" pos="-0.01 0 {fz}" mass="0.05" {gc} {fr}/>'
    else:
        raise ValueError(f"GraspTestConfig.gripper {cfg.gripper!r}: expected 'panda' or 'boxes'")
    return f"""
    <body name="target" mocap="true"/>
    <body name="hand">
      <freejoint name="hand"/>
      {palm}
      <body name="finger_l">
        <joint name="jl" type="slide" axis="1 0 0" range="0 {FINGER_OPEN}" damping="20" armature="0.01"/>
        {fl}
      </body>
      <body name="finger_r">
        <joint name="jr" type="slide" axis="-1 0 0" range="0 {FINGER_OPEN}" damping="20" armature="0.01"/>
        {frr}
      </body>
    </body>"""


def _model_xml(object_xml: str, assets: str, cfg: GraspTestConfig, force: float) -> str:
    f = force
    return f"""
<mujoco model="grasp_test">
  <option timestep="{cfg.timestep}" gravity="0 0 0" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <asset>{_gripper_assets(cfg)}{assets}</asset>
  <worldbody>{_gripper_xml(cfg)}
    <body name="object">
      <freejoint name="object"/>
      {object_xml}
    </body>
  </worldbody>
  <equality>
    <weld body1="target" body2="hand" relpose="0 0 0 1 0 0 0" solref="{cfg.weld_timeconst} 1"/>
  </equality>
  <actuator>
    <position name="al" joint="jl" kp="1000" forcerange="-{f} {f}" ctrlrange="-0.01 {FINGER_OPEN}"/>
    <position name="ar" joint="jr" kp="1000" forcerange="-{f} {f}" ctrlrange="-0.01 {FINGER_OPEN}"/>
  </actuator>
</mujoco>"""


def _mat2quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).ravel())
    return q


class GraspTester:
    """Batched grasp tests on one compiled model. Build with :meth:`box` or :meth:`mesh`,
    then :meth:`test` poses (N,4,4) in the object frame (metres)."""

    def __init__(self, object_xml: str, assets: str = "", config: GraspTestConfig | None = None,
                 mass: float = 0.1):
        self.cfg = cfg = config or GraspTestConfig()
        self.finger_force = (cfg.finger_force if cfg.finger_force is not None
                             else min(cfg.max_force, cfg.force_per_weight * mass * cfg.gravity))
        self.xml = _model_xml(object_xml, assets, cfg, self.finger_force)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._fl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "finger_l")
        self._fr = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "finger_r")
        self._gripper_geoms = {self._fl, self._fr, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "palm")}
        obj_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        self._object_geoms = {g for g in range(m.ngeom) if m.geom_bodyid[g] == obj_body}
        self._jl = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "jl")]
        self._jr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "jr")]
        self._hand = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hand")]
        self._obj_body = obj_body
        self._hand_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
        self.last_slip = (0.0, 0.0)
        self._obj_weight = float(m.body_subtreemass[obj_body]) * self.cfg.gravity

    @classmethod
    def box(cls, half_size, pos=(0, 0, 0), mass: float = 0.1, config: GraspTestConfig | None = None):
        """An object that is a box of half extents ``half_size`` (3,) m centred at ``pos``."""
        cfg = config or GraspTestConfig()
        geom = (f'<geom name="obj" type="box" size="{_fmt(half_size)}" pos="{_fmt(pos)}" mass="{mass}" '
                f'contype="0" conaffinity="1" condim="4" solref="{cfg.contact_timeconst} 1" '
                f'friction="{cfg.friction} {cfg.torsional} 0.0001"/>')
        return cls(geom, "", cfg, mass)

    @staticmethod
    def _contact_attrs(cfg: GraspTestConfig) -> str:
        return (f'contype="0" conaffinity="1" condim="4" solref="{cfg.contact_timeconst} 1" '
                f'friction="{cfg.friction} {cfg.torsional} 0.0001"')

    @classmethod
    def primitives(cls, parts: list, mass: float, config: GraspTestConfig | None = None):
        """An object made of primitive parts (see :mod:`pipeline.grasp.procedural`: dicts with
        ``type`` box/cylinder/sphere, MuJoCo ``size``, ``pos``, ``quat``), collided exactly as
        MuJoCo primitives (no hull, no decomposition); the mass is split by part volume."""
        from pipeline.grasp.procedural import mujoco_geoms, validate_parts

        cfg = config or GraspTestConfig()
        validate_parts(parts)
        return cls(mujoco_geoms(parts, mass, cls._contact_attrs(cfg)), "", cfg, mass)

    @classmethod
    def mesh(cls, mesh: Mesh, mass: float, config: GraspTestConfig | None = None,
             decompose: bool = True, pieces: list | None = None, cache_dir=None,
             threshold: float | None = None, seed: int = 0):
        """An object given as a mesh (metres, object frame).

        By default (``decompose=True``) the mesh is split into convex pieces with CoACD
        (:func:`pipeline.grasp.decompose.convex_decomposition`, cached on disk under
        ``cache_dir``; ``threshold`` and ``seed`` are CoACD's) and collided as one mesh geom
        per piece, all in the object body, so a mug's opening and handle stay open. Pass
        ``pieces`` (a list of Mesh) to use a decomposition you already have, or
        ``decompose=False`` to collide the single convex hull of the whole mesh (MuJoCo's
        treatment of any mesh geom), which makes non-convex objects solid.
        """
        cfg = config or GraspTestConfig()
        if pieces is None:
            if decompose:
                from pipeline.grasp.decompose import DEFAULT_THRESHOLD, convex_decomposition

                pieces = convex_decomposition(mesh, threshold=threshold or DEFAULT_THRESHOLD,
                                              seed=seed, cache_dir=cache_dir)
            else:
                pieces = [mesh]
        attrs = cls._contact_attrs(cfg)
        vols = np.array([max(_hull_volume(p.vertices), 1e-12) for p in pieces])
        assets, geoms = [], []
        for i, (piece, vol) in enumerate(zip(pieces, vols)):
            v = piece.vertices
            c = v.mean(0)
            # centre the vertices; the geom is placed at c so the hull stays in the object frame
            assets.append(f'<mesh name="obj{i}" vertex="{_fmt(v - c)}" inertia="convex"/>')
            geoms.append(f'<geom name="obj{i}" type="mesh" mesh="obj{i}" pos="{_fmt(c)}" '
                         f'mass="{mass * vol / vols.sum():.9g}" {attrs}/>')
        return cls("\n      ".join(geoms), "".join(assets), cfg, mass)

    # -- one test -------------------------------------------------------------------------
    def _contacts(self):
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            yield int(c.geom1), int(c.geom2), float(c.dist)

    def in_collision(self) -> bool:
        for g1, g2, dist in self._contacts():
            if ({g1, g2} & self._gripper_geoms) and ({g1, g2} & self._object_geoms) and dist < -self.cfg.collision_tol:
                return True
        c = self.cfg.start_clearance
        if c > 0:  # the open gripper must also stay c away from the object
            for g1 in self._gripper_geoms:
                for g2 in self._object_geoms:
                    if mujoco.mj_geomDistance(self.model, self.data, g1, g2, c, None) < c:
                        return True
        return False

    def _touches_both_fingers(self) -> bool:
        left = right = False
        for g1, g2, _ in self._contacts():
            pair = {g1, g2}
            if pair & self._object_geoms:
                left |= self._fl in pair
                right |= self._fr in pair
        return left and right

    def _object_in_hand(self) -> np.ndarray:
        """(4,4) pose of the object body in the hand body's frame."""
        d = self.data
        out = np.eye(4)
        Rh = d.xmat[self._hand_body].reshape(3, 3)
        out[:3, :3] = Rh.T @ d.xmat[self._obj_body].reshape(3, 3)
        out[:3, 3] = Rh.T @ (d.xpos[self._obj_body] - d.xpos[self._hand_body])
        return out

    def test_one(self, T: np.ndarray) -> tuple[bool, bool]:
        """Test one pose T (4,4). Returns (success, collided)."""
        m, d, cfg = self.model, self.data, self.cfg
        mujoco.mj_resetData(m, d)
        R0, p0 = np.asarray(T[:3, :3], dtype=np.float64), np.asarray(T[:3, 3], dtype=np.float64)
        d.mocap_pos[0], d.mocap_quat[0] = p0, _mat2quat(R0)
        d.qpos[self._hand:self._hand + 3], d.qpos[self._hand + 3:self._hand + 7] = p0, d.mocap_quat[0]
        d.qpos[self._jl] = d.qpos[self._jr] = FINGER_OPEN
        d.ctrl[:] = FINGER_OPEN
        mujoco.mj_forward(m, d)
        if self.in_collision():
            return False, True
        # close: ramp the target to past 0 (so the force limit, not the target, sets the grip) at
        # ``close_speed``, then hold; a slamming finger would knock a light object away
        n_close = int(round(cfg.close_s / cfg.timestep))
        for k in range(1, n_close + 1):
            d.ctrl[:] = max(-0.01, FINGER_OPEN - cfg.close_speed * k * cfg.timestep)
            mujoco.mj_step(m, d)
        rel0 = self._object_in_hand()
        d.xfrc_applied[self._obj_body, 2] = -self._obj_weight  # gravity on (at the body's com)
        n_lift = int(round(cfg.lift_s / cfg.timestep))
        for k in range(1, n_lift + 1):
            s = k / n_lift
            d.mocap_pos[0] = p0 + (0.0, 0.0, cfg.lift_m * (3 * s * s - 2 * s ** 3))
            mujoco.mj_step(m, d)
        top = p0 + (0.0, 0.0, cfg.lift_m)
        xa = R0[:, 0]
        n_shake = int(round(cfg.shake_s / cfg.timestep))
        for k in range(1, n_shake + 1):
            ph = np.sin(2 * np.pi * cfg.shake_hz * k * cfg.timestep)
            d.mocap_pos[0] = top + (0.0, 0.0, cfg.shake_amp_m * ph)
            a = cfg.shake_amp_rad * ph
            Rk = _axis_angle(xa, a) @ R0
            d.mocap_quat[0] = _mat2quat(Rk)
            mujoco.mj_step(m, d)
        held = self._touches_both_fingers()
        self.last_slip = _slip(rel0, self._object_in_hand())
        if held and cfg.max_slip_m is not None and self.last_slip[0] > cfg.max_slip_m:
            held = False
        if held and cfg.max_slip_rad is not None and self.last_slip[1] > cfg.max_slip_rad:
            held = False
        return held, False

    def test(self, poses: np.ndarray) -> GraspResult:
        """Test poses (N,4,4) (gripper frame -> object frame, metres)."""
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
        out = np.array([self.test_one(T) for T in poses], dtype=bool).reshape(-1, 2)
        return GraspResult(success=out[:, 0], collided=out[:, 1])


def _slip(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two object-in-hand poses."""
    R = a[:3, :3].T @ b[:3, :3]
    ang = float(np.arccos(np.clip(0.5 * (np.trace(R) - 1.0), -1.0, 1.0)))
    return float(np.linalg.norm(b[:3, 3] - a[:3, 3])), ang


def _hull_volume(vertices: np.ndarray) -> float:
    """Volume of the convex hull of (V,3) points (0 for a degenerate set)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(np.asarray(vertices, dtype=np.float64)).volume)
    except (QhullError, ValueError):
        return 0.0


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)
