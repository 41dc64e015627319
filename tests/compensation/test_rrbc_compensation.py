"""Tests of the RRBC equations (seed 001, Eqs. 4-15) against direct loop implementations."""

import time

import numpy as np
import pytest

from finepose.compensation import (
    RRBC,
    fiducial_corrections,
    interpolate_corrections,
    inverse_distance_weights,
    pose_errors,
    reduction,
    sensor_to_robot,
)
from finepose.errors import InputError, ShapeError
from finepose.geometry import (
    invert,
    matrix_from_rotvec,
    project_to_so3,
    rotation_angle,
    transform_from_rotvec,
)

_M_ROT = np.random.default_rng(42).normal(scale=0.6, size=(3, 6))
_M_POS = np.random.default_rng(43).normal(scale=0.3, size=(3, 6))


def _toy_robot(q):
    """A smooth SE(3) map of 6 joints (stands in for forward kinematics)."""
    q = np.asarray(q, dtype=float)
    return transform_from_rotvec(q @ _M_ROT.T, q @ _M_POS.T + np.array([0.5, 0.0, 0.4]))


def _true_robot(q):
    """The same robot with joint offsets and a configuration-dependent error."""
    q = np.asarray(q, dtype=float)
    err = np.array([0.008, -0.006, 0.01, 0.005, -0.007, 0.004])
    return _toy_robot(q + err + 0.01 * np.sin(2 * q))


def _scene(rng, K=6, n=16):
    X = transform_from_rotvec(rng.normal(scale=0.5, size=3), np.array([0.01, 0.02, 0.08]))
    Y = transform_from_rotvec(rng.normal(size=3), np.array([1.5, -0.4, 0.7]))
    q_t = rng.uniform(-1, 1, size=(K, 6))
    signs = np.array(np.meshgrid(*[[-1, 1]] * 4, indexing="ij")).reshape(4, -1).T[:n]
    dq = np.zeros((n, 6))
    dq[:, 2:] = signs * np.deg2rad([2, 3, 3, 4])
    q_f = (q_t[:, None, :] + dq).reshape(-1, 6)
    nb = np.arange(K * n).reshape(K, n)
    A_f, A_t = _toy_robot(q_f), _toy_robot(q_t)
    B_f = invert(Y) @ _true_robot(q_f) @ X
    B_t = invert(Y) @ _true_robot(q_t) @ X
    return dict(X=X, Y=Y, q_t=q_t, q_f=q_f, nb=nb, A_f=A_f, A_t=A_t, B_f=B_f, B_t=B_t)


# --------------------------------------------------------------------------- direct references
def _direct_sensor_to_robot(B, X, Y):
    RX, x, RY, y = X[:3, :3], X[:3, 3], Y[:3, :3], Y[:3, 3]
    A_t = RY @ B[:3, :3] @ RX.T  # Eq. (8)
    a_t = RY @ B[:3, 3] + y - A_t @ x  # Eq. (9)
    return A_t, a_t


def _direct_weights(qt, qf):
    d = np.array([np.sqrt(sum((qt[n] - qj[n]) ** 2 for n in range(len(qt)))) for qj in qf])  # Eq. (14)
    dp = 1.0 / d
    return dp / dp.sum()  # Eq. (15)


def test_sensor_to_robot_matches_eqs_8_9():
    s = _scene(np.random.default_rng(0), K=2, n=3)
    T = sensor_to_robot(s["B_t"], s["X"], s["Y"])
    for k in range(2):
        A_t, a_t = _direct_sensor_to_robot(s["B_t"][k], s["X"], s["Y"])
        np.testing.assert_allclose(T[k, :3, :3], A_t, atol=1e-12)
        np.testing.assert_allclose(T[k, :3, 3], a_t, atol=1e-12)


def test_fiducial_corrections_match_direct_and_are_exact_at_fiducials():
    s = _scene(np.random.default_rng(1), K=2, n=4)
    Lam, lam = fiducial_corrections(s["A_f"], s["B_f"], s["X"], s["Y"])
    for j in range(len(s["A_f"])):
        A_t, a_t = _direct_sensor_to_robot(s["B_f"][j], s["X"], s["Y"])
        RA, a = s["A_f"][j, :3, :3], s["A_f"][j, :3, 3]
        printed = s["Y"][:3, :3] @ s["B_f"][j, :3, :3] @ s["X"][:3, :3].T @ RA.T  # Eq. (4) as printed
        np.testing.assert_allclose(Lam[j], printed.T, atol=1e-12)
        np.testing.assert_allclose(Lam[j] @ A_t, RA, atol=1e-12)
        np.testing.assert_allclose(a_t + lam[j], a, atol=1e-12)


def test_printed_sign_doubles_the_error():
    # Why the module transposes Eq. (4): applied literally in Eq. (12), the error at a fiducial doubles.
    s = _scene(np.random.default_rng(2), K=1, n=2)
    A_t, _ = _direct_sensor_to_robot(s["B_f"][0], s["X"], s["Y"])
    RA = s["A_f"][0, :3, :3]
    printed = s["Y"][:3, :3] @ s["B_f"][0, :3, :3] @ s["X"][:3, :3].T @ RA.T
    rho_unc = rotation_angle(A_t @ RA.T)
    rho_literal = rotation_angle(printed @ A_t @ RA.T)
    assert rho_unc > 1e-3
    np.testing.assert_allclose(rho_literal, 2 * rho_unc, rtol=0.05)


def test_weights_match_direct_eq_14_15():
    rng = np.random.default_rng(3)
    qt = rng.normal(size=(4, 6))
    qf = rng.normal(size=(4, 7, 6))
    W = inverse_distance_weights(qt, qf)
    for k in range(4):
        np.testing.assert_allclose(W[k], _direct_weights(qt[k], qf[k]), rtol=1e-12)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    # shared fiducial set broadcasts
    W2 = inverse_distance_weights(qt, qf[0])
    np.testing.assert_allclose(W2[1], _direct_weights(qt[1], qf[0]), rtol=1e-12)


def test_weights_at_zero_distance():
    qf = np.array([[0.0] * 6, [1.0] * 6, [0.0] * 6])
    W = inverse_distance_weights(np.zeros((1, 6)), qf)
    np.testing.assert_allclose(W, [[0.5, 0.0, 0.5]])


def test_interpolation_matches_direct_eq_6_7():
    rng = np.random.default_rng(4)
    Lam = matrix_from_rotvec(rng.normal(scale=0.01, size=(3, 5, 3)))
    lam = rng.normal(size=(3, 5, 3))
    W = rng.uniform(size=(3, 5))
    W /= W.sum(axis=1, keepdims=True)
    La, la = interpolate_corrections(W, Lam, lam)
    for k in range(3):
        M = sum(W[k, j] * Lam[k, j] for j in range(5))
        U, _, Vt = np.linalg.svd(M)
        np.testing.assert_allclose(La[k], U @ Vt, atol=1e-12)  # Eq. (6): ort() of a near-rotation
        np.testing.assert_allclose(la[k], sum(W[k, j] * lam[k, j] for j in range(5)), atol=1e-12)  # Eq. (7)


def test_pose_errors_match_eqs_10_13_and_are_frame_invariant():
    rng = np.random.default_rng(5)
    T1 = transform_from_rotvec(rng.normal(size=(8, 3)), rng.normal(size=(8, 3)))
    T2 = transform_from_rotvec(rng.normal(size=(8, 3)), rng.normal(size=(8, 3)))
    rho, delta = pose_errors(T1, T2)
    for k in range(8):
        R = T1[k, :3, :3] @ T2[k, :3, :3].T
        angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))  # Eq. (10)
        np.testing.assert_allclose(rho[k], angle, atol=1e-7)
        np.testing.assert_allclose(delta[k], np.linalg.norm(T1[k, :3, 3] - T2[k, :3, 3]), atol=1e-12)  # Eq. (11)
    G = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))
    rho_g, delta_g = pose_errors(G @ T1, G @ T2)
    np.testing.assert_allclose(rho_g, rho, atol=1e-9)
    np.testing.assert_allclose(delta_g, delta, atol=1e-12)


def test_reduction_eq_23_24():
    assert reduction([1.0, 2.0, 3.0], [0.1, 0.2, 0.3]) == pytest.approx(0.9)
    with pytest.raises(InputError, match="zero"):
        reduction([0.0, 0.0], [0.0, 0.0])


def test_correct_matches_direct_pipeline():
    s = _scene(np.random.default_rng(6), K=3, n=5)
    model = RRBC.fit(s["A_f"], s["B_f"], s["q_f"], X=s["X"], Y=s["Y"])
    corr = model.correct(s["B_t"], s["q_t"], neighbours=s["nb"])
    for k in range(3):
        idx = s["nb"][k]
        w = _direct_weights(s["q_t"][k], s["q_f"][idx])
        Ls, ls = [], []
        for j in idx:
            A_j, a_j = _direct_sensor_to_robot(s["B_f"][j], s["X"], s["Y"])
            Ls.append(s["A_f"][j, :3, :3] @ A_j.T)
            ls.append(s["A_f"][j, :3, 3] - a_j)
        La = project_to_so3(sum(wj * L for wj, L in zip(w, Ls)))
        la = sum(wj * l for wj, l in zip(w, ls))
        A_t, a_t = _direct_sensor_to_robot(s["B_t"][k], s["X"], s["Y"])
        np.testing.assert_allclose(corr.T_corrected[k, :3, :3], La @ A_t, atol=1e-12)
        np.testing.assert_allclose(corr.T_corrected[k, :3, 3], a_t + la, atol=1e-12)


def test_target_at_a_fiducial_is_corrected_exactly():
    s = _scene(np.random.default_rng(7), K=2, n=4)
    model = RRBC.fit(s["A_f"], s["B_f"], s["q_f"])
    res = model.evaluate(s["A_f"][:3], s["B_f"][:3], s["q_f"][:3])
    np.testing.assert_allclose(res.delta_cor, 0.0, atol=1e-12)
    np.testing.assert_allclose(res.rho_cor, 0.0, atol=1e-7)
    assert np.all(res.delta_unc > 1e-4)


def test_rrbc_reduces_a_smooth_error_strongly():
    s = _scene(np.random.default_rng(8), K=20, n=16)
    model = RRBC.fit(s["A_f"], s["B_f"], s["q_f"], method="shah")
    res = model.evaluate(s["A_t"], s["B_t"], s["q_t"], neighbours=s["nb"])
    assert np.median(res.delta_unc) > 1e-3  # several mm uncorrected
    assert res.gamma_pos > 0.97
    assert res.gamma_ang > 0.97
    # Frame invariance: moving the sensor (Y) changes nothing in the errors.
    G = transform_from_rotvec([0.3, -0.2, 0.5], [0.2, 0.1, -0.3])
    B_f2, B_t2 = invert(G) @ s["B_f"], invert(G) @ s["B_t"]
    model2 = RRBC.fit(s["A_f"], B_f2, s["q_f"], method="shah")
    res2 = model2.evaluate(s["A_t"], B_t2, s["q_t"], neighbours=s["nb"])
    np.testing.assert_allclose(res2.delta_cor, res.delta_cor, atol=1e-9)
    np.testing.assert_allclose(res2.rho_cor, res.rho_cor, atol=1e-9)


def test_3234_poses_under_a_second():
    s = _scene(np.random.default_rng(9), K=66, n=16)
    # 66 targets x 48 fiducials: three copies of the 16 with scaled deviations
    q_f = np.concatenate([s["q_f"], s["q_f"] * 1.001, s["q_f"] * 0.999])
    A_f, B_f = _toy_robot(q_f), invert(s["Y"]) @ _true_robot(q_f) @ s["X"]
    nb = np.concatenate([s["nb"], s["nb"] + 66 * 16, s["nb"] + 2 * 66 * 16], axis=1)
    t0 = time.perf_counter()
    model = RRBC.fit(A_f, B_f, q_f)
    res = model.evaluate(s["A_t"], s["B_t"], s["q_t"], neighbours=nb)
    dt = time.perf_counter() - t0
    assert len(A_f) + len(s["A_t"]) == 3234
    assert res.gamma_pos > 0.9
    assert dt < 2.0  # the benchmark checks < 1 s; 2 s here leaves room for a shared CPU


def test_bad_input():
    s = _scene(np.random.default_rng(10), K=2, n=4)
    q = s["q_f"].copy()
    q[0, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        RRBC.fit(s["A_f"], s["B_f"], q)
    with pytest.raises(ShapeError, match="one per pose"):
        RRBC.fit(s["A_f"], s["B_f"], s["q_f"][:-1])
    with pytest.raises(InputError, match="both X and Y"):
        RRBC.fit(s["A_f"], s["B_f"], s["q_f"], X=s["X"])
    bad = s["B_f"].copy()
    bad[0, :3, :3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(InputError, match="not a rotation matrix"):
        RRBC.fit(s["A_f"], bad, s["q_f"])
    model = RRBC.fit(s["A_f"], s["B_f"], s["q_f"])
    with pytest.raises(InputError, match="indices must lie"):
        model.correct(s["B_t"], s["q_t"], neighbours=s["nb"] + 100)
    with pytest.raises(ShapeError, match="joints per pose"):
        model.correct(s["B_t"], s["q_t"][:, :5])
