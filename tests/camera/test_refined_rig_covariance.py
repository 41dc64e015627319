"""The rig refinement's posterior (`RigCovariance.from_marker_refinement`, `marker_cross_covariance`)
propagated into a target's error against the gauge volume, against a Monte Carlo of re-drawn
refinements (new a-priori calibration, new reference scan, new detection noise each draw)."""

import numpy as np
import pytest

from finepose.camera import CameraRig
from finepose.camera.calibrate import refine_rig_with_markers
from finepose.camera.simulate import CalibrationError, DetectionNoise, perturb_rig, simulate_detections, simulate_marker_views
from finepose.camera.uncertainty import RigCovariance, camera_deltas, datum_projection, marker_cross_covariance
from finepose.geometry import apply, matrix_from_rotvec, rotvec_from_matrix, transform_from
from finepose.servo.uncertainty import target_budget
from finepose.sim.layouts import plate_layout
from finepose.sim.scene import facing_rotation
from finepose.tracking import Tracker


def _world(n_views, seed=0):
    rng = np.random.default_rng(seed)
    rig_true = CameraRig.preset("seed000-pair")
    P, N = plate_layout(20, size=(0.1, 0.075, 0.01), side_fraction=0.15, min_separation=6e-3, rng=rng)
    D = np.exp(rng.uniform(np.log(5e-4), np.log(4e-3), 20))
    f = facing_rotation(rig_true)
    poses = []
    for _ in range(n_views):
        ax = rng.normal(size=3)
        R = matrix_from_rotvec(ax / np.linalg.norm(ax) * np.radians(rng.uniform(0, 60))) @ f
        poses.append(transform_from(R, rng.uniform(-0.02, 0.02, 3)))
    return rig_true, P, N, D, poses, f


def _views(rig_true, P, N, D, poses, rng):
    return simulate_marker_views(rig_true, P, N, D, poses, rng=rng)


def test_datum_projection_removes_exactly_the_rigid_motions_of_the_rig():
    rig = CameraRig.preset("six-camera")
    M = datum_projection(rig)
    np.testing.assert_allclose(M @ M, M, atol=1e-8)  # a projection
    assert np.linalg.matrix_rank(np.eye(M.shape[0]) - M, tol=1e-6) == 6  # onto the 6 rigid motions
    # a rigid motion of the whole rig (every camera's centre and orientation moved alike) is removed
    w, t = np.array([3e-5, -2e-5, 1e-5]), np.array([2e-5, 1e-5, -3e-5])
    moved = CameraRig([type(c)(c.name, c.intrinsics, c.T_cam_rig @ np.linalg.inv(transform_from(matrix_from_rotvec(w), t)),
                               c.optics) for c in rig], name=rig.name)
    d = camera_deltas(rig, moved).reshape(-1)
    assert np.abs(M @ d).max() < 1e-3 * np.abs(d).max()
    # intrinsics and a change of one camera against the others are kept
    d = np.zeros((len(rig), 23))
    d[0, 0], d[2, 17], d[3, 21] = 1.5, 4e-5, 3e-5
    kept = (M @ d.reshape(-1)).reshape(len(rig), 23)
    assert kept[0, 0] == pytest.approx(1.5)
    # one camera turned against the others: what remains of it is not rigid (M keeps it, up to the
    # share of the whole rig's rigid motion that Kabsch attributes to it)
    assert kept[2, 17] == pytest.approx(4e-5 * (1 - 1 / len(rig)), rel=0.35)


def _monte_carlo(draws):
    """d² of the targets' errors against the gauge volume under the refined budget and under the
    a-priori one, over ``draws`` re-drawn refinements (8 views of 20 markers, exact detections at
    the targets: only the rig and the markers are in error)."""
    rig_true, P, N, D, poses, f = _world(n_views=8)
    p = np.zeros(3)
    Tg = transform_from(f, np.zeros(3))  # the gauge-volume pose
    Rturn = matrix_from_rotvec(np.radians(30.0) * np.array([1.0, 0.0, 0.0]))
    targets = [transform_from(f, np.array([0.02, 0.02, 0.02])), transform_from(Rturn @ f, np.zeros(3))]
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=False)
    dets = [simulate_detections(rig_true, apply(T, P), N @ T[:3, :3].T, D, rng=0, noise=exact).detections
            for T in [Tg] + targets]
    err, sigma = CalibrationError(), 8e-6 / np.sqrt(3.0)
    prior = RigCovariance.from_calibration_error(rig_true, err)  # (its linearisation point hardly matters)
    g = np.random.default_rng(5)
    out = {"position": [], "angle": [], "ratio": [], "angle_prior": []}
    for _ in range(draws):
        start = perturb_rig(rig_true, err, rng=g)  # the a-priori calibration: re-drawn
        P_scan = P + g.normal(scale=sigma, size=P.shape)  # the reference scan: re-drawn
        r = refine_rig_with_markers(start, _views(rig_true, P, N, D, poses, g), P_scan, normals=N, diameters=D,
                                    points_sigma_m=sigma)
        S = RigCovariance.from_marker_refinement(r, prior=prior)
        tr = Tracker(r.rig, r.P_sample, normals=N, reference_sigma_m=float(np.sqrt(np.mean(np.diag(r.points_covariance)))),
                     calibration_covariance=S)
        mg, *mt = [tr.measure(d) for d in dets]
        for m, T in zip(mt, targets):
            # the error of the target against the gauge-volume measurement (the servo's frame), position and angle
            e = (apply(m.T_rig_sample, p) - apply(T, p)) - (apply(mg.T_rig_sample, p) - apply(Tg, p))
            Rt = T[:3, :3] @ Tg[:3, :3].T
            a = rotvec_from_matrix(m.T_rig_sample[:3, :3] @ T[:3, :3].T) - Rt @ rotvec_from_matrix(
                mg.T_rig_sample[:3, :3] @ Tg[:3, :3].T)
            kw = dict(random_cov=np.zeros((6, 6)), systematic_jacobian=m.calibration_jacobian,
                      gauge_T_meas=mg.T_rig_sample, gauge_systematic_jacobian=mg.calibration_jacobian,
                      reference_jacobian=m.reference_jacobian, gauge_reference_jacobian=mg.reference_jacobian,
                      gauge_T_des=Tg)
            b = target_budget(m.T_rig_sample, T, p, calibration_covariance=S.covariance,
                              reference_covariance=r.points_covariance,
                              calibration_reference_covariance=marker_cross_covariance(r), **kw)
            out["position"].append(e @ np.linalg.solve(b.position_covariance, e))
            out["angle"].append(a @ np.linalg.solve(b.angle_covariance, a))
            out["ratio"].append(np.linalg.norm(e) / np.sqrt(np.trace(b.position_covariance)))
            # the a-priori calibration model with the scan's σ: what the budget used before the refinement
            b0 = target_budget(m.T_rig_sample, T, p, calibration_covariance=prior.covariance, reference_sigma_m=sigma, **kw)
            out["angle_prior"].append(a @ np.linalg.solve(b0.angle_covariance, a))
    return {k: np.array(v) for k, v in out.items()}


def test_refined_rig_covariance_against_monte_carlo_of_refinements():
    r = _monte_carlo(10)
    # mean d² of a 3-D error under its covariance is 3; 20 values from 10 draws (the two targets of a
    # draw share it): about ±1.3 at 2σ
    assert 1.6 < r["position"].mean() < 4.6
    assert 1.6 < r["angle"].mean() < 4.6
    assert 0.65 < np.sqrt(np.mean(r["ratio"] ** 2)) < 1.5
    # this refinement (8 views, 20 markers, no holder) is weaker than the a-priori calibration in the
    # turned target's angle: the a-priori model cannot explain its errors (the check can fail; 17.5
    # with the datum on the lines of sight, above 20 with the datum on the camera axes, which turned
    # the refined frame by the a-priori principal point's split)
    assert r["angle_prior"].mean() > 10.0


@pytest.mark.slow
def test_refined_rig_covariance_against_monte_carlo_of_refinements_40_draws():
    r = _monte_carlo(40)
    # 80 values from 40 draws: mean d² 3 ± ~0.65 at 2σ
    assert 2.3 < r["position"].mean() < 3.8
    assert 2.3 < r["angle"].mean() < 3.8
    assert 0.8 < np.sqrt(np.mean(r["ratio"] ** 2)) < 1.2
