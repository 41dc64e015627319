"""Predicted TRE: closed forms, finite differences of the real fit, and Monte Carlo registration."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from finepose.errors import DegenerateError, InputError, ShapeError
from finepose.geometry import apply, invert, kabsch, rotvec_from_matrix, transform_from_rotvec
from finepose.sample import (
    layout_conditioning,
    pose_covariance,
    predicted_fre_fw,
    predicted_tre,
    predicted_tre_fw,
    target_covariance,
)

PLATE = np.array([0.100, 0.075, 0.010])  # m, the sample of DESIGN.md
SIGMA = 10e-6  # m per axis, the scale of reference-scan / triangulation error in DESIGN.md


def plate_layout(rng, n):
    """Random markers in a 100 x 75 x 10 mm plate."""
    return rng.uniform(0.0, PLATE, (n, 3))


def plate_targets():
    """Plate centre, two opposite corners, and a point 60 mm beyond the plate (lever arm)."""
    return np.array([PLATE / 2, [0.0, 0.0, 0.0], PLATE, [0.16, -0.04, 0.03]])


def pose_delta(T_hat, T_true):
    """World-side error delta = (dtheta, dt) with T_hat = transform_from_rotvec(dtheta, dt) @ T_true."""
    E = T_hat @ invert(T_true)
    return np.concatenate([rotvec_from_matrix(E[:3, :3]), E[:3, 3]])


def anisotropic_covariances(rng, n, sigma):
    """Camera-like FLE: depth (z) 4x worse than lateral, per-marker scale 0.5-2 (heteroscedastic), rotated a bit."""
    scale = rng.uniform(0.5, 2.0, n)
    R = Rotation.from_rotvec(rng.normal(0.0, 0.2, (n, 3))).as_matrix()
    D = np.diag([1.0, 1.0, 16.0]) * sigma**2
    return scale[:, None, None] ** 2 * (R @ D @ np.swapaxes(R, 1, 2))


def test_fw_closed_form_on_a_cross_layout():
    # Markers (+-a, 0, 0), (0, +-a, 0): axes x, y, z; f_x^2 = f_y^2 = a^2/2, f_z^2 = a^2 (worked by hand).
    a, h, fle = 0.03, 0.05, 20e-6
    P = np.array([[a, 0, 0], [-a, 0, 0], [0, a, 0], [0, -a, 0]])
    lc = layout_conditioning(P)
    np.testing.assert_allclose(np.sort(lc.rms_axis_distance), [a / np.sqrt(2)] * 2 + [a], rtol=1e-12)
    targets = np.array([[0, 0, h], [h, 0, 0], [0, 0, 0]])
    expected = fle / 2 * np.sqrt([1 + 4 * h**2 / (3 * a**2), 1 + h**2 / a**2, 1.0])
    np.testing.assert_allclose(predicted_tre_fw(P, targets, fle), expected, rtol=1e-12)
    assert predicted_tre_fw(P, targets[0], fle).shape == ()


def test_fw_at_the_centroid_is_fle_over_sqrt_n():
    P = plate_layout(np.random.default_rng(0), 9)
    assert predicted_tre_fw(P, P.mean(axis=0), 30e-6) == pytest.approx(30e-6 / 3, rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(3, 25))
def test_isotropic_covariance_form_equals_fw_exactly(seed, n):
    rng = np.random.default_rng(seed)
    P = plate_layout(rng, n)
    T = transform_from_rotvec(rng.normal(size=3), rng.uniform(-1, 1, 3))
    targets = rng.uniform(-0.2, 0.3, (7, 3))
    fle = 10e-6
    fw = predicted_tre_fw(P, targets, fle)
    cov_form = predicted_tre(apply(T, P), apply(T, targets), fle**2 / 3 * np.eye(3))
    np.testing.assert_allclose(cov_form, fw, rtol=1e-9)
    # Isotropic FLE: the covariance of the TRE is also what FW's 2001 paper gives per principal axis.
    C = target_covariance(P, targets, fle**2 / 3 * np.eye(3))
    np.testing.assert_allclose(np.trace(C, axis1=1, axis2=2), fw**2, rtol=1e-9)


def test_layout_conditioning_against_brute_force():
    rng = np.random.default_rng(1)
    P = plate_layout(rng, 11)
    lc = layout_conditioning(P)
    np.testing.assert_allclose(lc.axes @ lc.axes.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(lc.axes) == pytest.approx(1.0)
    X = P - P.mean(axis=0)
    spread = np.sqrt(np.mean((X @ lc.axes.T) ** 2, axis=0))
    assert np.all(np.diff(spread) <= 0)  # decreasing
    np.testing.assert_allclose(lc.singular_values, np.linalg.svd(X, compute_uv=False), rtol=1e-12)
    # f_k: RMS distance of the markers from the line through the centroid along axis k.
    f = [np.sqrt(np.mean(np.sum(X**2, axis=1) - (X @ u) ** 2)) for u in lc.axes]
    np.testing.assert_allclose(lc.rms_axis_distance, f, rtol=1e-12)
    assert lc.condition_number == pytest.approx(max(f) / min(f))
    assert lc.spread_ratio == pytest.approx(spread[1] / spread[0])
    planar = layout_conditioning(P * [1, 1, 0])
    assert planar.planarity < 1e-12 and np.isfinite(planar.condition_number)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31))
def test_predictions_are_rigidly_invariant(seed):
    rng = np.random.default_rng(seed)
    P = plate_layout(rng, 7)
    r = rng.uniform(-0.1, 0.2, (5, 3))
    T = transform_from_rotvec(rng.normal(size=3), rng.uniform(-1, 1, 3))
    R = T[:3, :3]
    a, b = layout_conditioning(P), layout_conditioning(apply(T, P))
    np.testing.assert_allclose(b.rms_axis_distance, a.rms_axis_distance, rtol=1e-9)
    np.testing.assert_allclose(predicted_tre_fw(apply(T, P), apply(T, r), 1e-5), predicted_tre_fw(P, r, 1e-5), rtol=1e-9)
    C = anisotropic_covariances(rng, 7, SIGMA)
    S = target_covariance(P, r, C)
    St = target_covariance(apply(T, P), apply(T, r), R @ C @ R.T)
    np.testing.assert_allclose(St, R @ S @ R.T, rtol=1e-7, atol=1e-9 * np.abs(S).max())


def _numeric_pose_jacobian(fit, P, Q):
    """(6, 3N) central-difference Jacobian of the fitted pose error w.r.t. the measured points."""
    T0 = fit(Q)
    n = P.shape[0]
    D = np.empty((6, 3 * n))
    eps = 1e-7
    for k in range(3 * n):
        dQ = np.zeros(3 * n)
        dQ[k] = eps
        dQ = dQ.reshape(n, 3)
        D[:, k] = (pose_delta(fit(Q + dQ), T0) - pose_delta(fit(Q - dQ), T0)) / (2 * eps)
    return D


def _block_diag(C):
    n = len(C)
    out = np.zeros((3 * n, 3 * n))
    for i in range(n):
        out[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = C[i]
    return out


@pytest.mark.parametrize("weighted", [False, True])
def test_pose_covariance_matches_finite_differences_of_kabsch(weighted):
    rng = np.random.default_rng(2)
    n = 8
    P = plate_layout(rng, n)
    T = transform_from_rotvec([2.0, -0.5, 0.3], [0.05, -0.02, 0.95])
    Q = apply(T, P)
    C = anisotropic_covariances(rng, n, SIGMA)
    w = 1.0 / np.trace(C, axis1=1, axis2=2) if weighted else None
    D = _numeric_pose_jacobian(lambda Qx: kabsch(P, Qx, w).T, P, Q)
    expected = D @ _block_diag(C) @ D.T
    got = pose_covariance(Q, C, weights=w)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6 * np.abs(expected).max())
    targets = apply(T, plate_targets())
    # d(target)/d(delta): column k of the rotation block is e_k x r (independent of skew()).
    rot_block = np.cross(np.eye(3)[None], targets[:, None]).transpose(0, 2, 1)
    Jr = np.concatenate([rot_block, np.tile(np.eye(3), (len(targets), 1, 1))], axis=2)
    np.testing.assert_allclose(target_covariance(Q, targets, C, weights=w), Jr @ expected @ Jr.transpose(0, 2, 1), rtol=1e-5)


def test_matrix_weights_match_finite_differences_of_a_generalised_fit():
    # Independent reference: scipy least_squares minimising sum e_i^T W_i e_i over (rotvec, t).
    rng = np.random.default_rng(3)
    n = 6
    P = plate_layout(rng, n)
    C = anisotropic_covariances(rng, n, SIGMA)
    W = np.linalg.inv(C) * SIGMA**2  # ideal weighting, scaled to O(1)
    L = np.linalg.cholesky(W)  # W = L L^T, residual L^T e

    def fit(Qx):
        def res(x):
            e = Rotation.from_rotvec(x[:3]).apply(P) + x[3:] - Qx
            return np.einsum("nji,nj->ni", L, e).ravel()

        x = least_squares(res, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm").x
        return transform_from_rotvec(x[:3], x[3:])

    D = _numeric_pose_jacobian(fit, P, P.copy())
    expected = D @ _block_diag(C) @ D.T
    got = pose_covariance(P, C, weights=W)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5 * np.abs(expected).max())


def test_ideal_weighting_is_never_worse():
    # Gauss-Markov: with W_i = Sigma_i^-1 the target covariance is minimal (in the PSD order).
    rng = np.random.default_rng(4)
    P = plate_layout(rng, 10)
    C = anisotropic_covariances(rng, 10, SIGMA)
    r = rng.uniform(-0.1, 0.2, (20, 3))
    best = target_covariance(P, r, C, weights=np.linalg.inv(C))
    for w in (None, 1.0 / np.trace(C, axis1=1, axis2=2), rng.uniform(0.1, 1, 10)):
        other = target_covariance(P, r, C, weights=w)
        assert np.all(np.linalg.eigvalsh(other - best) > -1e-12 * np.abs(best).max())


@pytest.mark.parametrize(
    "call, err, match",
    [
        (lambda: predicted_tre_fw(np.eye(3)[:2], [0, 0, 0], 1e-5), DegenerateError, "at least 3 markers"),
        (lambda: predicted_tre_fw(np.outer(np.arange(5), [1, 2, 3]) * 1e-2, [0, 0, 0], 1e-5), DegenerateError, "collinear"),
        (lambda: predicted_tre_fw(np.zeros((4, 3)), [0, 0, 0], 1e-5), DegenerateError, "all markers coincide"),
        (lambda: predicted_tre_fw(np.eye(3), [0, 0, 0], -1.0), InputError, "fle_rms: expected a non-negative"),
        (lambda: predicted_tre_fw(np.eye(3), [0, 0], 1e-5), ShapeError, r"targets: expected shape \(..., 3\)"),
        (lambda: predicted_tre_fw(np.eye(3), [0, np.nan, 0], 1e-5), ShapeError, "targets: contains NaN"),
        (lambda: pose_covariance(np.outer(np.arange(5), [1, 2, 3]) * 1e-2, np.eye(3)), DegenerateError, "collinear"),
        (lambda: pose_covariance(np.eye(3), np.eye(2)), ShapeError, r"expected shape \(3, 3\) or \(3, 3, 3\)"),
        (lambda: pose_covariance(np.eye(3), [[1, 1, 0], [0, 1, 0], [0, 0, 1]]), InputError, "symmetric"),
        (lambda: pose_covariance(np.eye(3), -np.eye(3)), InputError, "positive semi-definite"),
        (lambda: pose_covariance(np.eye(3), np.diag([1.0, np.inf, 1.0])), ShapeError, "NaN or infinite"),
        (lambda: pose_covariance(np.eye(3), np.eye(3), weights=[1, 1]), ShapeError, r"weights: expected shape \(3,\)"),
        (lambda: pose_covariance(np.eye(3), np.eye(3), weights=[1, -1, 1]), InputError, "non-negative"),
        (lambda: pose_covariance(np.vstack([np.eye(3), [1, 1, 1]]), np.eye(3), weights=[1, 1, 0, 0]), DegenerateError, "at least 3 markers"),
        (lambda: target_covariance(np.eye(3), [[0, 0]], np.eye(3)), ShapeError, "targets"),
        (lambda: predicted_fre_fw(2, 1e-5), InputError, "n_markers: expected an integer >= 3"),
        (lambda: predicted_fre_fw(5, np.nan), InputError, "fle_rms"),
    ],
)
def test_error_paths(call, err, match):
    with pytest.raises(err, match=match):
        call()


# --------------------------------------------------------------------------- Monte Carlo
N_TRIALS = 4000  # MC standard error of an RMS over 4000 trials: ~1 %


def _monte_carlo(rng, P, T, C, targets, weights=None):
    """Observed RMS TRE (T,), pose errors (trials, 6) and fit residual RMS (trials,) of kabsch under FLE C (cam frame)."""
    Q0 = apply(T, P)
    tq = apply(T, targets)
    L = np.linalg.cholesky(C)
    err2 = np.zeros(len(targets))
    deltas = np.empty((N_TRIALS, 6))
    fre = np.empty(N_TRIALS)
    for k in range(N_TRIALS):
        Q = Q0 + np.einsum("nij,nj->ni", L, rng.standard_normal(Q0.shape))
        fit = kabsch(P, Q, weights)
        err2 += np.sum((apply(fit.T, targets) - tq) ** 2, axis=1)
        deltas[k] = pose_delta(fit.T, T)
        fre[k] = fit.rms
    return np.sqrt(err2 / N_TRIALS), deltas, fre


@pytest.mark.parametrize("n", [4, 8, 15])
def test_monte_carlo_isotropic_fw_and_covariance_form(n):
    rng = np.random.default_rng(100 + n)
    P = plate_layout(rng, n)
    T = transform_from_rotvec([2.4, 0.3, -0.5], [0.02, -0.01, 1.0])
    C = np.broadcast_to(SIGMA**2 * np.eye(3), (n, 3, 3))
    targets = plate_targets()
    observed, deltas, fre = _monte_carlo(rng, P, T, C, targets)
    fle_rms = np.sqrt(3) * SIGMA
    fw = predicted_tre_fw(P, targets, fle_rms)
    cov = predicted_tre(apply(T, P), apply(T, targets), C)
    np.testing.assert_allclose(observed, fw, rtol=0.10)
    np.testing.assert_allclose(observed, cov, rtol=0.10)
    # Pose covariance (world-side perturbation in the camera frame): standard deviations within 10 %.
    pred = pose_covariance(apply(T, P), C)
    np.testing.assert_allclose(deltas.std(axis=0), np.sqrt(np.diag(pred)), rtol=0.10)
    # Fit residual: <FRE^2> = (1 - 2/N) <FLE^2>.
    assert np.sqrt(np.mean(fre**2)) == pytest.approx(predicted_fre_fw(n, fle_rms), rel=0.10)


@pytest.mark.parametrize("n", [6, 12])
def test_monte_carlo_anisotropic_covariance_form(n):
    rng = np.random.default_rng(200 + n)
    P = plate_layout(rng, n)
    T = transform_from_rotvec([2.4, 0.3, -0.5], [0.02, -0.01, 1.0])
    C = anisotropic_covariances(rng, n, SIGMA / 2)  # cam frame: depth sigma 20 um at scale 1
    targets = plate_targets()
    Q0, tq = apply(T, P), apply(T, targets)
    for weights in (None, 1.0 / np.trace(C, axis1=1, axis2=2)):
        observed, deltas, _ = _monte_carlo(rng, P, T, C, targets, weights)
        predicted = predicted_tre(Q0, tq, C, weights=weights)
        np.testing.assert_allclose(observed, predicted, rtol=0.10)
        pred_pose = pose_covariance(Q0, C, weights=weights)
        np.testing.assert_allclose(deltas.std(axis=0), np.sqrt(np.diag(pred_pose)), rtol=0.10)
        # The same prediction made in the sample frame (covariances rotated in) gives the same RMS.
        R = T[:3, :3]
        in_sample = predicted_tre(P, targets, R.T @ C @ R, weights=weights)
        np.testing.assert_allclose(in_sample, predicted, rtol=1e-9)


def test_fw_misses_strongly_anisotropic_fle():
    # Why the covariance form exists: with camera-like (depth 4x) heteroscedastic FLE, FW fed the
    # overall RMS FLE is off by more than 10 % at some target, while the covariance form is within 10 %.
    rng = np.random.default_rng(7)
    n = 10
    P = plate_layout(rng, n)
    T = transform_from_rotvec([2.4, 0.3, -0.5], [0.02, -0.01, 1.0])
    C = anisotropic_covariances(rng, n, SIGMA / 2)
    targets = plate_targets()
    observed, _, _ = _monte_carlo(rng, P, T, C, targets)
    fle_rms = np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))
    fw_miss = np.max(np.abs(predicted_tre_fw(P, targets, fle_rms) / observed - 1))
    cov_miss = np.max(np.abs(predicted_tre(apply(T, P), apply(T, targets), C) / observed - 1))
    assert cov_miss < 0.10 < fw_miss
