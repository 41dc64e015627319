"""SimulatedRobot: a nominal-model controller with a hidden true arm, and the Robot protocol."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.errors import InputError, JointLimitError, SafetyError, ShapeError, UnreachableError
from finepose.geometry import rotation_angle_between
from finepose.robot import ErrorModel, Robot, SimulatedRobot, preset


def _ideal(arm="tx2-60l", **kw):
    a = preset(arm) if isinstance(arm, str) else arm
    return SimulatedRobot(a, errors=ErrorModel.ideal(a), rng=0, **kw)


def test_simulated_robot_satisfies_the_protocol():
    assert isinstance(_ideal(), Robot)
    assert not isinstance(object(), Robot)


def test_controller_reports_nominal_state_and_truth_differs():
    arm = preset("tx2-60l")
    robot = SimulatedRobot(arm, rng=1)
    q = np.radians([10, -20, 100, 5, 60, -30])
    out = robot.move_joints(q)
    np.testing.assert_array_equal(out, q)
    np.testing.assert_array_equal(robot.joints(), q)
    np.testing.assert_allclose(robot.pose(), arm.forward(q), atol=0)
    err = np.linalg.norm(robot.true_pose()[:3, 3] - robot.pose()[:3, 3])
    assert 1e-5 < err < 3e-3  # a real arm: off by a fraction of a millimetre
    # Ground truth is the error model's prediction plus this move's (fixed) noise.
    T_det = robot.errors.true_forward(q, approach=np.sign(q - arm.home), time_s=robot.time_s)
    assert np.linalg.norm(robot.true_pose()[:3, 3] - T_det[:3, 3]) < 1e-4
    np.testing.assert_array_equal(robot.true_pose(), robot.true_pose())  # still between moves


def test_ideal_robot_without_noise_is_exact():
    robot = _ideal()
    q = np.radians([30, 10, 80, -20, 40, 10])
    robot.move_joints(q)
    np.testing.assert_allclose(robot.true_pose(), robot.pose(), atol=1e-15)
    np.testing.assert_allclose(robot.true_joints(), q, atol=0)


def test_move_pose_picks_the_branch_nearest_the_current_joints():
    arm = preset("tx2-60l")
    robot = _ideal(arm)
    q_target = np.radians([20, 30, 70, 40, -50, 60])
    T = arm.forward(q_target)
    Q = arm.inverse(T)
    others = Q[~np.isnan(Q[:, 0])]
    assert len(others) >= 2
    q = robot.move_pose(T)
    np.testing.assert_allclose(robot.pose(), T, atol=1e-12)
    d = np.linalg.norm(others - arm.home, axis=1)
    np.testing.assert_allclose(q, others[np.argmin(d)], atol=1e-12)
    # With near=..., another branch is taken.
    far = others[np.argmax(d)]
    q2 = robot.move_pose(T, near=far)
    np.testing.assert_allclose(q2, far, atol=1e-12)
    np.testing.assert_allclose(robot.pose(), T, atol=1e-12)


def test_moves_outside_the_limits_are_refused_and_the_arm_stays():
    robot = _ideal()
    q0 = robot.joints()
    with pytest.raises(JointLimitError, match="J2 = 130.000 deg not in"):
        robot.move_joints(np.radians([0, 130, 90, 0, 90, 0]))
    np.testing.assert_array_equal(robot.joints(), q0)


def test_unreachable_poses_raise_with_the_reason():
    arm = preset("tx2-60l")
    robot = _ideal(arm)
    T = np.eye(4)
    T[:3, 3] = [1.5, 0.0, 0.4]
    with pytest.raises(UnreachableError, match="out of reach"):
        robot.move_pose(T)
    # Reachable only with J3 beyond its limit: fold the arm further than +-152.5 deg.
    T_fold = arm.replace(limits=np.tile([-4.0, 4.0], (6, 1))).forward(np.radians([0, 0, 165, 0, 0, 0]))
    with pytest.raises(UnreachableError, match="violates the joint limits"):
        robot.move_pose(T_fold)
    np.testing.assert_array_equal(robot.joints(), arm.home)


def test_nan_commands_are_refused():
    robot = _ideal()
    with pytest.raises(SafetyError, match="NaN"):
        robot.move_joints([0, 0, np.nan, 0, 0, 0])
    T = robot.pose()
    T[0, 3] = np.nan
    with pytest.raises(SafetyError, match="NaN"):
        robot.move_pose(T)
    with pytest.raises(SafetyError, match="near"):
        robot.move_pose(robot.pose(), near=[np.nan] * 6)
    with pytest.raises(ShapeError, match=r"shape \(6,\)"):
        robot.move_joints(np.zeros(5))


def test_step_bounds_refuse_large_moves():
    robot = _ideal(max_joint_step=np.radians(5.0), max_translation_step=0.01)
    q = robot.joints()
    with pytest.raises(SafetyError, match="joint step of J1 is 10.000 deg"):
        robot.move_joints(q + np.radians([10, 0, 0, 0, 0, 0]))
    T = robot.pose()
    T[0, 3] += 0.02
    with pytest.raises(SafetyError, match="flange step is 20.000 mm"):
        robot.move_pose(T)
    T[0, 3] -= 0.015  # 5 mm: allowed
    robot.move_pose(T)
    np.testing.assert_allclose(robot.pose(), T, atol=1e-12)
    with pytest.raises(InputError, match="max_joint_step"):
        SimulatedRobot("tx2-60l", max_joint_step=-1.0)


def test_backlash_shows_when_a_pose_is_approached_from_the_other_side():
    arm = preset("tx2-60l")
    quiet = ErrorModel.sample(arm, rng=2).replace(noise_position_m=0.0, noise_rotation_rad=0.0)
    robot = SimulatedRobot(arm, errors=quiet)
    q = arm.home
    robot.move_joints(q - 0.1)
    robot.move_joints(q)
    T_from_below = robot.true_pose()
    robot.move_joints(q + 0.1)
    robot.move_joints(q)
    T_from_above = robot.true_pose()
    robot.move_joints(q - 0.05)
    robot.move_joints(q)
    np.testing.assert_allclose(robot.true_pose(), T_from_below, atol=1e-15)  # same side: same pose
    assert 1e-6 < np.linalg.norm(T_from_above[:3, 3] - T_from_below[:3, 3]) < 1e-3


def test_payload_changes_the_true_pose_only():
    arm = preset("tx2-60l")
    em = ErrorModel.sample(arm, rng=3).replace(noise_position_m=0.0, noise_rotation_rad=0.0)
    robot = SimulatedRobot(arm, errors=em, payload_kg=0.0)
    q = np.radians([0, 60, 30, 0, 0, 0])
    robot.move_joints(q)
    light_true, light_nominal = robot.true_pose(), robot.pose()
    robot.set_payload(3.5, [0, 0, 0.05])
    assert robot.payload[0] == 3.5
    np.testing.assert_array_equal(robot.pose(), light_nominal)
    assert light_true[2, 3] - robot.true_pose()[2, 3] > 1e-5  # it sags more
    with pytest.raises(InputError, match="exceeds the maximum 3.700 kg"):
        robot.set_payload(10.0)


def test_thermal_drift_follows_simulated_time():
    arm = preset("tx2-60l")
    em = ErrorModel.ideal(arm).replace(thermal_delta_k=5.0, thermal_tau_s=3600.0)
    robot = SimulatedRobot(arm, errors=em, move_time_s=0.0)
    z0 = robot.true_pose()[2, 3]
    robot.advance(3 * 3600.0)
    assert robot.time_s == pytest.approx(10800.0)
    assert robot.true_pose()[2, 3] - z0 == pytest.approx(z0 * 23e-6 * 5.0 * (1 - np.exp(-3)), rel=1e-9)


def test_errors_of_another_arm_are_rejected():
    with pytest.raises(InputError, match="drawn for arm 'rx160'"):
        SimulatedRobot("tx2-60l", errors=ErrorModel.sample(preset("rx160"), rng=0))


def test_true_tool_pose_uses_the_tool_transform():
    robot = _ideal()
    T_ft = np.eye(4)
    T_ft[2, 3] = 0.1
    T = robot.true_tool_pose(T_ft)
    np.testing.assert_allclose(T[:3, 3], robot.pose()[:3, 3] + 0.1 * robot.pose()[:3, 2], atol=1e-15)
    assert rotation_angle_between(T, robot.pose()) < 1e-15
