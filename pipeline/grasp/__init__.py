"""6-DoF grasp generation: ACRONYM reading, SE(3) maps, the heuristic grasp source, a
MuJoCo grasp test (paper §V grasp generation, Appendix C grasp heuristic) and grasp data.

Modules: ``acronym`` (grasp files, OBJ meshes, surface sampling), ``se3`` (log/exp, pose
6-vectors, grasp distance, EMD), ``heuristic`` (the Appendix C source), ``trial``
(:class:`GraspTester`), ``decompose`` (CoACD convex pieces, cached), ``procedural``
(box/cylinder/sphere compositions in eight categories), ``antipodal`` (antipodal grasp
sampling labelled by the test), ``dataset`` (grasp datasets: ``load_grasp_dataset``,
``tester_for``, ``make_procedural_dataset``, ``make_acronym_dataset``). The heavy modules
(MuJoCo, CoACD) are not imported here.

Frames: every pose here is a 4x4 homogeneous transform ``T`` (numpy float64) mapping points
from the Panda gripper frame to the object (mesh) frame, ``p_obj = T[:3,:3] @ p_grip + T[:3,3]``.
The gripper frame is ACRONYM's: approach along +z, fingers closing along ±x, the fingertip
midpoint at ``GRIPPER_DEPTH`` (0.1034 m) along +z (see :mod:`pipeline.grasp.heuristic`).
"""
from pipeline.grasp.acronym import AcronymGrasps, Mesh, load_grasps, load_mesh, load_obj, sample_surface
from pipeline.grasp.se3 import (
    grasp_distance,
    pose_from_vec,
    pose_to_vec,
    so3_exp,
    so3_log,
)

__all__ = [
    "AcronymGrasps",
    "Mesh",
    "load_grasps",
    "load_mesh",
    "load_obj",
    "sample_surface",
    "so3_exp",
    "so3_log",
    "pose_to_vec",
    "pose_from_vec",
    "grasp_distance",
]
