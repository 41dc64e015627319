"""Tests of solve_axyb (A X = Y B): exactness, OpenCV agreement, noise, uncertainty, bad input."""

import cv2
import numpy as np
import pytest

from finepose.calibration import check_motion_set, solve_axyb
from finepose.errors import DegenerateMotionError, InputError, ShapeError
from finepose.geometry import (
    invert,
    matrix_from_rotvec,
    rotation_angle_between,
    transform_from,
    transform_from_rotvec,
)


def _problem(rng, J=15, rot_noise=0.0, t_noise=0.0):
    X = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 0.1)  # T_flange_target
    Y = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))  # T_base_sensor
    A = transform_from_rotvec(rng.normal(size=(J, 3)), rng.normal(size=(J, 3)) * 0.5)  # T_base_flange
    B = invert(Y) @ A @ X  # T_sensor_target
    if rot_noise or t_noise:
        B = transform_from(
            matrix_from_rotvec(rng.normal(scale=rot_noise, size=(J, 3))) @ B[:, :3, :3],
            B[:, :3, 3] + rng.normal(scale=t_noise, size=(J, 3)),
        )
    return A, B, X, Y


@pytest.mark.parametrize("method", ["shah", "li", "refine"])
def test_exact_on_noise_free_data(method):
    A, B, X, Y = _problem(np.random.default_rng(0))
    Xh, Yh, info = solve_axyb(A, B, method=method)
    np.testing.assert_allclose(Xh, X, atol=1e-9)
    np.testing.assert_allclose(Yh, Y, atol=1e-9)
    assert info.rms_translation < 1e-9 and info.rms_rotation < 1e-9
    assert info.n_poses == 15 and info.method == method


def test_three_poses_suffice_noise_free():
    A, B, X, Y = _problem(np.random.default_rng(3), J=3)
    Xh, Yh, _ = solve_axyb(A, B)
    np.testing.assert_allclose(Xh, X, atol=1e-9)
    np.testing.assert_allclose(Yh, Y, atol=1e-9)


@pytest.mark.parametrize("cv_method", [cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI])
def test_opencv_mapping_noise_free(cv_method):
    # OpenCV solves cTw wTb = cTg gTb: our A -> "world2cam", B -> "base2gripper",
    # its "base2world" is our X and its "gripper2cam" our Y.
    A, B, X, Y = _problem(np.random.default_rng(1))
    R1, t1, R2, t2 = cv2.calibrateRobotWorldHandEye(
        list(A[:, :3, :3]), [t.reshape(3, 1) for t in A[:, :3, 3]],
        list(B[:, :3, :3]), [t.reshape(3, 1) for t in B[:, :3, 3]], method=cv_method,
    )
    np.testing.assert_allclose(transform_from(R1, t1.ravel()), X, atol=1e-9)
    np.testing.assert_allclose(transform_from(R2, t2.ravel()), Y, atol=1e-9)


@pytest.mark.parametrize("method", ["shah", "li"])
def test_closed_forms_match_opencv_on_noisy_data(method):
    # Same algorithm, same data: our Shah/Li and OpenCV's agree to rounding.
    A, B, _, _ = _problem(np.random.default_rng(2), J=30, rot_noise=1e-3, t_noise=1e-3)
    flag = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}[method]
    R1, t1, R2, t2 = cv2.calibrateRobotWorldHandEye(
        list(A[:, :3, :3]), [t.reshape(3, 1) for t in A[:, :3, 3]],
        list(B[:, :3, :3]), [t.reshape(3, 1) for t in B[:, :3, 3]], method=flag,
    )
    Xh, Yh, _ = solve_axyb(A, B, method=method)
    assert rotation_angle_between(Xh, R1) < 1e-6 and rotation_angle_between(Yh, R2) < 1e-6
    if method == "shah":  # OpenCV's Li keeps the joint-solve translations; ours re-solves them
        np.testing.assert_allclose(Xh[:3, 3], t1.ravel(), atol=1e-6)
        np.testing.assert_allclose(Yh[:3, 3], t2.ravel(), atol=1e-6)


def test_refine_not_worse_than_closed_form_and_uncertainty_is_calibrated():
    # Monte Carlo: refined error <= Shah error on average, and the reported std of X's
    # translation matches the observed spread within a factor of 2.
    rng = np.random.default_rng(7)
    err_ref, err_shah, std_rep = [], [], []
    for _ in range(40):
        A, B, X, Y = _problem(rng, J=20, rot_noise=2e-3, t_noise=1e-3)
        Xr, Yr, info = solve_axyb(A, B, method="refine", loss="linear")
        Xs, Ys, _ = solve_axyb(A, B, method="shah")
        err_ref.append(np.linalg.norm(Xr[:3, 3] - X[:3, 3]) + np.linalg.norm(Yr[:3, 3] - Y[:3, 3]))
        err_shah.append(np.linalg.norm(Xs[:3, 3] - X[:3, 3]) + np.linalg.norm(Ys[:3, 3] - Y[:3, 3]))
        std_rep.append(info.std_X[3:])
        # per-trial: X translation error component vs reported std
    assert np.mean(err_ref) <= np.mean(err_shah) * 1.01
    # Calibration of the covariance: RMS normalised error ~ 1.
    A, B, X, Y = _problem(np.random.default_rng(11), J=20)
    z = []
    for k in range(40):
        r = np.random.default_rng(100 + k)
        J = A.shape[0]
        Bn = transform_from(
            matrix_from_rotvec(r.normal(scale=2e-3, size=(J, 3))) @ B[:, :3, :3],
            B[:, :3, 3] + r.normal(scale=1e-3, size=(J, 3)),
        )
        Xr, _, info = solve_axyb(A, Bn, loss="linear")
        z.append((Xr[:3, 3] - X[:3, 3]) / info.std_X[3:])
    rms_z = float(np.sqrt(np.mean(np.square(z))))
    assert 0.5 < rms_z < 2.0


def test_refine_is_robust_to_an_outlier_pose():
    A, B, X, Y = _problem(np.random.default_rng(5), J=25, rot_noise=1e-4, t_noise=1e-4)
    B = B.copy()
    B[3, :3, 3] += 0.05  # one pose 50 mm off
    Xr, Yr, info = solve_axyb(A, B, method="refine")
    Xs, Ys, _ = solve_axyb(A, B, method="shah")
    e_r = np.linalg.norm(Yr[:3, 3] - Y[:3, 3])
    e_s = np.linalg.norm(Ys[:3, 3] - Y[:3, 3])
    assert e_r < 0.3 * e_s
    assert np.argmax(info.residual_translation) == 3


def test_too_few_poses():
    A, B, _, _ = _problem(np.random.default_rng(0), J=2)
    with pytest.raises(DegenerateMotionError, match="at least 3 pose pairs"):
        solve_axyb(A, B)


def test_single_axis_motion_is_reported():
    rng = np.random.default_rng(4)
    X = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3) * 0.1)
    Y = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))
    angles = np.linspace(-1.0, 1.0, 10)
    A = transform_from_rotvec(angles[:, None] * np.array([0.0, 0.0, 1.0]), rng.normal(size=(10, 3)))
    B = invert(Y) @ A @ X
    with pytest.raises(DegenerateMotionError, match="one axis"):
        solve_axyb(A, B)
    with pytest.raises(DegenerateMotionError, match="do not rotate"):
        check_motion_set(transform_from(np.broadcast_to(np.eye(3), (10, 3, 3)), rng.normal(size=(10, 3))), B)


def test_bad_input():
    A, B, _, _ = _problem(np.random.default_rng(0))
    bad = A.copy()
    bad[2, :3, :3] *= 1.1
    with pytest.raises(InputError, match="not a rotation matrix"):
        solve_axyb(bad, B)
    nan = A.copy()
    nan[0, 0, 3] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        solve_axyb(nan, B)
    with pytest.raises(ShapeError, match="same number of poses"):
        solve_axyb(A, B[:-1])
    with pytest.raises(ShapeError, match=r"\(J, 4, 4\)"):
        solve_axyb(A[0], B[0])
    with pytest.raises(InputError, match="Unknown method 'tsai'"):
        solve_axyb(A, B, method="tsai")
