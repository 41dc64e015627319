"""Robot arms: OPW kinematics with every IK branch, presets, a real arm's errors, a simulator.

Public entry points (stable)::

    from finepose.robot import preset
    arm = preset("tx2-60l")        # also "tx2-60", "rx160", "lwr4-j3-locked"
    T = arm.forward(q)             # q: (..., 6) rad -> (..., 4, 4) T_base_flange, metres
    Q = arm.inverse(T)             # (..., 8, 6) rad; NaN rows for invalid branches

See docs/robot.md for conventions, presets and the error model.
"""

from .errors_model import ErrorMagnitudes, ErrorModel, gravity_torques, iso9283_rp_sigma_factor
from .kinematics import (
    BRANCH_LABELS,
    REASON_JOINT_LIMIT,
    REASON_UNREACHABLE,
    SINGULAR_ELBOW,
    SINGULAR_SHOULDER,
    SINGULAR_WRIST,
    IKSolutions,
    OPWArm,
    forward_kinematics,
    inverse_joints,
    inverse_kinematics,
    inverse_nearest,
    joints_from_theta,
    theta_from_joints,
)
from .presets import PRESETS, arm_from_dict, arm_to_dict, load_arm, preset, preset_dict, preset_names, save_arm
from .protocol import Robot
from .simulated import SimulatedRobot

__all__ = [
    "BRANCH_LABELS",
    "ErrorMagnitudes",
    "ErrorModel",
    "IKSolutions",
    "OPWArm",
    "PRESETS",
    "REASON_JOINT_LIMIT",
    "REASON_UNREACHABLE",
    "Robot",
    "SINGULAR_ELBOW",
    "SINGULAR_SHOULDER",
    "SINGULAR_WRIST",
    "SimulatedRobot",
    "arm_from_dict",
    "arm_to_dict",
    "forward_kinematics",
    "gravity_torques",
    "inverse_joints",
    "inverse_kinematics",
    "inverse_nearest",
    "iso9283_rp_sigma_factor",
    "joints_from_theta",
    "load_arm",
    "preset",
    "preset_dict",
    "preset_names",
    "save_arm",
    "theta_from_joints",
]
