"""The rig refinement's posterior of the markers (`MarkerRigRefinement.points_covariance`) against a
Monte Carlo of re-drawn refinements: new reference scan, new a-priori calibration, new detection noise
each draw. The rigid motions of the whole marker set are unobservable by the views (every view's pose is
free): their posterior is the scan's prior, and the refined set's rigid error is the scan's."""

import numpy as np

from finepose.camera import CameraRig
from finepose.camera.calibrate import refine_rig_with_markers
from finepose.camera.simulate import CalibrationError, DetectionNoise, perturb_rig, simulate_marker_views
from finepose.geometry import matrix_from_rotvec, rigid_motion_basis, transform_from
from finepose.sim.layouts import plate_layout
from finepose.sim.scene import facing_rotation


DRAWS = 6  # ≈ 3 s each


def test_refined_markers_posterior_against_monte_carlo_of_refinements():
    rng = np.random.default_rng(3)
    rig_true = CameraRig.preset("seed000-pair")
    P, N = plate_layout(20, size=(0.1, 0.075, 0.01), side_fraction=0.15, min_separation=6e-3, rng=rng)
    D = np.exp(rng.uniform(np.log(5e-4), np.log(4e-3), 20))
    f = facing_rotation(rig_true)
    poses = []
    for _ in range(8):
        ax = rng.normal(size=3)
        R = matrix_from_rotvec(ax / np.linalg.norm(ax) * np.radians(rng.uniform(0, 60))) @ f
        poses.append(transform_from(R, rng.uniform(-0.02, 0.02, 3)))
    sigma, err = 8e-6 / np.sqrt(3.0), CalibrationError()
    Q = rigid_motion_basis(P)
    noise = DetectionNoise(spurious_per_image=0.0)
    per_marker, whole, rigid, rigid_pred, scan_rigid = [], [], [], [], []
    for _ in range(DRAWS):
        start = perturb_rig(rig_true, err, rng=rng)
        P_scan = P + rng.normal(scale=sigma, size=P.shape)
        views = simulate_marker_views(rig_true, P, N, D, poses, rng=rng, noise=noise)
        r = refine_rig_with_markers(start, views, P_scan, normals=N, diameters=D, points_sigma_m=sigma)
        S = r.points_covariance
        d = (r.P_sample - P).ravel()
        per_marker += [d[3 * i:3 * i + 3] @ np.linalg.solve(S[3 * i:3 * i + 3, 3 * i:3 * i + 3], d[3 * i:3 * i + 3])
                       for i in range(P.shape[0])]
        whole.append(d @ np.linalg.solve(S, d) / d.size)
        c, Sr = Q.T @ d, Q.T @ S @ Q
        rigid.append(c @ np.linalg.solve(Sr, c))
        rigid_pred.append(Sr)
        scan_rigid.append(Q.T @ (P_scan - P).ravel() - c)
    # the whole set: mean d² per degree of freedom 1 (6 draws of 60: ±0.19 at 2.5σ); a posterior
    # scaled by a floor on σ̂² or missing the prior would be off by far more
    assert 0.8 < np.mean(whole) < 1.2
    # per marker: mean d² 3 (120 values, correlated within a draw through the rigid part)
    assert 2.2 < np.mean(per_marker) < 3.8
    # the rigid part: χ²₆ per draw, 6 draws: 6 ± 3.5 at 2.5σ (a gauge removed from the covariance: ∞)
    assert 2.5 < np.mean(rigid) < 9.5
    # ... it is the prior's: σ² I in the orthonormal basis, and the refined set's rigid error is the scan's
    np.testing.assert_allclose(np.mean(rigid_pred, axis=0), sigma ** 2 * np.eye(6), rtol=0.02, atol=0.02 * sigma ** 2)
    assert np.sqrt(np.mean(np.square(scan_rigid))) < 0.05 * sigma
