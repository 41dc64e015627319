"""Tracker: weighted pose fit, end-to-end Mahalanobis consistency, robustness to blobs and one-camera markers."""

import numpy as np
import pytest
from scipy import optimize, stats

from finepose.camera import (
    CalibrationError,
    DetectionNoise,
    Detections,
    perturb_rig,
    plate_markers,
    simulate_detections,
    six_camera_rig,
    two_camera_rig,
)
from finepose.errors import DegenerateError, TrackingError
from finepose.geometry import apply, matrix_from_rotvec, rotvec_from_matrix, transform_from_rotvec
from finepose.tracking import Tracker, fit_pose_weighted


def pose_error(T_est, T_true):
    """(rotation vector, translation) error in the tracker's covariance convention."""
    return np.r_[rotvec_from_matrix(T_est[:3, :3] @ T_true[:3, :3].T), T_est[:3, 3] - T_true[:3, 3]]


def _random_cov(rng, k, scale):
    A = rng.normal(size=(k, 3, 3)) * scale
    return A @ np.swapaxes(A, 1, 2) + np.eye(3) * scale**2 * 0.1


def test_weighted_fit_matches_brute_force_least_squares():
    rng = np.random.default_rng(0)
    P = rng.uniform(-0.05, 0.05, (12, 3))
    T = transform_from_rotvec([0.3, -0.2, 0.1], [0.01, 0.02, -0.03])
    S = _random_cov(rng, 12, 5e-6)
    Q = apply(T, P) + np.einsum("kij,kj->ki", np.linalg.cholesky(S), rng.normal(size=(12, 3)))
    fit = fit_pose_weighted(P, Q, S, T)
    L = np.linalg.cholesky(np.linalg.inv(S))

    def resid(x):
        e = Q - (P @ (matrix_from_rotvec(x[:3]) @ T[:3, :3]).T + T[:3, 3] + x[3:])
        return np.einsum("kji,kj->ki", L, e).ravel()

    sol = optimize.least_squares(resid, np.zeros(6), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    T_bf = np.eye(4)
    T_bf[:3, :3] = matrix_from_rotvec(sol.x[:3]) @ T[:3, :3]
    T_bf[:3, 3] = T[:3, 3] + sol.x[3:]
    np.testing.assert_allclose(fit.T_meas_ref, T_bf, atol=1e-12)
    assert fit.chi2 == pytest.approx(np.sum(sol.fun**2), rel=1e-9)


def test_weighted_fit_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.05, 0.05, (10, 3))
    T = transform_from_rotvec([0.1, 0.2, -0.3], [0.0, 0.01, 0.0])
    S = _random_cov(rng, 10, 4e-6)
    Lc = np.linalg.cholesky(S)
    errs, pred = [], None
    for _ in range(1500):
        Q = apply(T, P) + np.einsum("kij,kj->ki", Lc, rng.normal(size=(10, 3)))
        fit = fit_pose_weighted(P, Q, S, T)
        errs.append(pose_error(fit.T_meas_ref, T))
        pred = fit.covariance
    np.testing.assert_allclose(np.var(errs, axis=0), np.diag(pred), rtol=0.12)


def test_weighted_fit_rejects_collinear_points():
    P = np.column_stack([np.linspace(0, 0.1, 5), np.zeros(5), np.zeros(5)])
    with pytest.raises(DegenerateError, match="collinear"):
        fit_pose_weighted(P, P, np.broadcast_to(np.eye(3) * 1e-12, (5, 3, 3)), np.eye(4))


def _workspace_centre_scene(rng):
    P_s, N_s, D = plate_markers(20, rng=rng)
    T = transform_from_rotvec(rng.normal(0, 0.05, 3), rng.normal(0, 1e-3, 3))  # at the workspace centre
    return P_s, N_s, D, T


def test_end_to_end_pose_error_is_consistent_with_predicted_covariance():
    """Two-camera preset, noise only (true calibration, no perspective bias): Mahalanobis test."""
    rig = two_camera_rig()
    rng = np.random.default_rng(2)
    P_s, N_s, D, T = _workspace_centre_scene(rng)
    tracker = Tracker(rig, P_s, normals=N_s, diameters=D)
    noise = DetectionNoise(perspective_bias=False)  # defocus, size-dependent σ, spurious blobs: on
    d2 = []
    for _ in range(150):
        sim = simulate_detections(rig, apply(T, P_s), N_s @ T[:3, :3].T, D, rng=rng, noise=noise)
        m = tracker.measure(sim.detections)
        assert m.n_markers == 20
        e = pose_error(m.T_rig_sample, T)
        d2.append(e @ np.linalg.solve(m.covariance, e))
    d2 = np.array(d2)
    # mean of a χ²(6) over 150 trials: 6 ± 0.6 (3σ = 1.2)
    assert abs(d2.mean() - 6.0) < 1.2
    assert np.mean(d2 < stats.chi2.ppf(0.99, 6)) >= 0.96
    assert np.all(m.reprojection_rms_px < 0.3) and np.all(m.markers_per_camera == 20)
    assert m.position_sigma_m.max() < 4e-6  # "image noise alone gives only 1-4 µm"


def _robust_scene(seed, rig):
    """20 markers, 3 seen by one camera only, 2 spurious blobs per image, calibration error."""
    rng = np.random.default_rng(seed)
    P_s, N_s, D = plate_markers(20, rng=rng)
    if len(rig) == 2:
        rv = rng.normal(0, 0.15, 3)
    else:
        n = np.ones(3) / np.sqrt(3)
        ax = np.cross([0, 0, 1.0], n)
        rv = ax / np.linalg.norm(ax) * np.arccos(n[2]) + rng.normal(0, 0.1, 3)
    T = transform_from_rotvec(rv, rng.uniform(-0.03, 0.03, 3))
    sim = simulate_detections(rig, apply(T, P_s), N_s @ T[:3, :3].T, D, rng=rng, noise=DetectionNoise(spurious_per_image=0))
    vis = sim.visible
    single = rng.choice(np.nonzero(vis.sum(0) >= 2)[0], 3, replace=False)
    uvs, covs, dias, marks = [], [], [], []
    for c in range(len(rig)):
        keep = np.ones(len(sim.marker[c]), bool)
        for s in single:
            if c != np.nonzero(vis[:, s])[0][0]:
                keep &= sim.marker[c] != s
        uv, k, d = sim.detections.uv[c][keep], sim.detections.cov[c][keep], sim.detections.diameter_px[c][keep]
        mk = sim.marker[c][keep]
        if len(uv):
            mk = np.r_[mk, [-1, -1]]
            uv = np.r_[uv, rng.uniform(uv.min(0), uv.max(0), (2, 2))]
            k = np.r_[k, np.broadcast_to(np.eye(2) * 0.05**2, (2, 2, 2))]
            d = np.r_[d, np.exp(rng.uniform(np.log(d.min()), np.log(d.max()), 2))]
        uvs.append(uv), covs.append(k), dias.append(d), marks.append(mk)
    det = Detections.from_arrays(rig.names, uvs, cov=covs, diameter_px=dias)
    truth = set(np.nonzero(vis.sum(0) >= 2)[0].tolist()) - set(single.tolist())
    est = perturb_rig(rig, CalibrationError(), rng=rng)
    return est, det, truth, T, P_s, N_s, D, marks


@pytest.mark.parametrize("rig_name", ["six", "pair"])
def test_no_false_point_survives_and_true_markers_are_used(rig_name):
    rig = six_camera_rig() if rig_name == "six" else two_camera_rig()
    missed = 0
    for seed in range(30):
        est, det, truth, T, P_s, N_s, D, marks = _robust_scene(seed, rig)
        m = Tracker(est, P_s, normals=N_s, diameters=D).measure(det)
        # every detection of every point used belongs to the marker it was registered as
        for mid, tr in zip(m.marker_ids, m.tracks):
            assert all(marks[c][tr[c]] == mid for c in range(len(rig)) if tr[c] >= 0)
        missed += len(truth - set(m.marker_ids.tolist()))
        # calibration error alone gives ~23 µm RMS position error with the pair (benchmark)
        assert np.linalg.norm(m.T_rig_sample[:3, 3] - T[:3, 3]) < 1.2e-4
    # Correspondence alone loses a marker now and then with two views (test_epipolar.py);
    # registration drops false pairs and guided matching recovers the marker.
    assert missed == 0


def test_tracker_errors():
    rig = two_camera_rig()
    P_s, N_s, D = plate_markers(20, rng=0)
    tracker = Tracker(rig, P_s)
    uv, _ = rig.project(P_s[:2])
    with pytest.raises(TrackingError, match="only 2 markers were triangulated"):
        tracker.measure(Detections.from_arrays(rig.names, list(uv)))
    with pytest.raises(Exception, match="at least 3"):
        Tracker(rig, P_s, min_markers=2)
