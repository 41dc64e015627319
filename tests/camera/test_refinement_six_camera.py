"""The rig refinement on the six-camera rig: its markers' posterior against re-drawn refinements, and
gross outliers (a mislabelled marker image) rejected instead of inflating the whole posterior.

On the six-camera twin (examples/weld/scene-six-camera.toml) one seed in twenty had a spurious blob
taken for a holder marker in one frame of one view: 2.6 px, 110 σ. Kept in the fit it raised the
a-posteriori factor sigma0 to 1.39 and, through ``max(sigma0, 1)²``, every variance of that draw by
1.93 (docs/uncertainty.md, "The six-camera rig's refined markers")."""

import numpy as np
import pytest

from finepose.camera import CameraRig
from finepose.camera.calibrate import MarkerView, refine_rig_with_markers
from finepose.camera.simulate import CalibrationError, perturb_rig, simulate_marker_views
from finepose.errors import InputError
from finepose.geometry import matrix_from_rotvec, rigid_motion_basis, transform_from
from finepose.sim.layouts import plate_layout
from finepose.sim.scene import facing_rotation


def _world(seed, n_markers=14, n_views=10):
    rng = np.random.default_rng(seed)
    rig = CameraRig.preset("six-camera")
    P, N = plate_layout(n_markers, size=(0.1, 0.075, 0.01), side_fraction=0.3, min_separation=6e-3, rng=rng)
    D = np.exp(rng.uniform(np.log(1e-3), np.log(4e-3), n_markers))
    f = facing_rotation(rig)
    poses = []
    for _ in range(n_views):
        ax = rng.normal(size=3)
        R = matrix_from_rotvec(ax / np.linalg.norm(ax) * np.radians(rng.uniform(0, 60))) @ f
        poses.append(transform_from(R, rng.uniform(-0.01, 0.01, 3)))
    return rig, P, N, D, poses


def _views(rig, P, N, D, poses, rng):
    return simulate_marker_views(rig, P, N, D, poses, rng=rng)


SIGMA = 8e-6 / np.sqrt(3.0)  # the reference scan's σ per axis (scan_error_um = 8)


def test_six_camera_markers_posterior_against_monte_carlo_of_refinements():
    """Each draw: a new scan, a new a-priori calibration, new detection noise, one refinement. The
    refined markers' error against the truth, in the posterior's own metric: the part the views see
    (3 N - 6 dof per draw), the rigid part (the scan's, 6 dof) and the posterior's largest and
    smallest eigen-directions of the seen part separately (a covariance right on average but wrong
    in shape fails one of them)."""
    rig, P, N, D, poses = _world(11)
    rng = np.random.default_rng(12)
    Q = rigid_motion_basis(P)
    n = P.size
    B = np.linalg.svd(np.eye(n) - Q @ Q.T)[0][:, : n - 6]  # the complement of the rigid motions
    seen, rigid, big, small, sigma0 = [], [], [], [], []
    for _ in range(6):
        P_scan = P + rng.normal(scale=SIGMA, size=P.shape)
        start = perturb_rig(rig, CalibrationError(), rng=rng)
        r = refine_rig_with_markers(start, _views(rig, P, N, D, poses, rng), P_scan, normals=N, diameters=D,
                                    points_sigma_m=SIGMA)
        S, d = r.points_covariance, (r.P_sample - P).ravel()
        Sb, e = B.T @ S @ B, B.T @ d
        seen.append(e @ np.linalg.solve(Sb, e) / e.size)
        c = Q.T @ d
        rigid.append(c @ np.linalg.solve(Q.T @ S @ Q, c))
        lam, U = np.linalg.eigh(Sb)
        z2 = (U.T @ e) ** 2 / lam
        big.append(z2[-8:])  # ascending: the 8 largest variances of the seen part
        small.append(z2[:8])
        sigma0.append(r.sigma0)
        assert r.n_rejected <= 1  # clean data: the threshold is a 1 % tail over all marker images
    # 6 draws × 36 dof: mean 1 ± 0.24 at 2.5σ; the seen part's σ is ~0.05 of the scan's, so a
    # posterior that leaked the prior into it, or missed a camera's data, is off by far more
    assert 0.76 < np.mean(seen) < 1.24, np.mean(seen)
    # the rigid part: χ²₆ per draw, 6 draws (mean 6 ± 3.5 at 2.5σ)
    assert 2.5 < np.mean(rigid) < 9.5, np.mean(rigid)
    # 48 values each: mean 1 ± 0.51 at 2.5σ (the large directions alone, and the small ones alone)
    assert 0.49 < np.mean(big) < 1.51, np.mean(big)
    assert 0.49 < np.mean(small) < 1.51, np.mean(small)
    assert max(sigma0) < 1.1


def test_a_mislabelled_marker_image_is_rejected_and_leaves_the_posterior_as_without_it():
    rig, P, N, D, poses = _world(21)
    rng = np.random.default_rng(22)
    P_scan = P + rng.normal(scale=SIGMA, size=P.shape)
    start = perturb_rig(rig, CalibrationError(), rng=23)
    views = _views(rig, P, N, D, poses, rng)
    clean = refine_rig_with_markers(start, views, P_scan, normals=N, diameters=D, points_sigma_m=SIGMA)
    # one camera's image of one marker in one view replaced by a blob 2.6 px away (as on six-camera seed 8)
    ids, uv, s = views[4].cameras[2]
    assert ids.size > 3
    uv = uv.copy()
    uv[1] += [2.2, -1.4]
    bad_views = list(views)
    bad_views[4] = MarkerView(views[4].T_rig_sample, views[4].cameras[:2] + ((ids, uv, s),) + views[4].cameras[3:])
    kept = refine_rig_with_markers(start, bad_views, P_scan, normals=N, diameters=D, points_sigma_m=SIGMA,
                                   reject_chi2=np.inf)
    robust = refine_rig_with_markers(start, bad_views, P_scan, normals=N, diameters=D, points_sigma_m=SIGMA)
    # kept in the fit (the old behaviour), the blob (≥ 50 σ) inflates sigma0 and every variance
    assert kept.n_rejected == 0 and kept.sigma0 > 1.1
    assert np.trace(kept.points_covariance) > 1.2 * np.trace(clean.points_covariance)
    # rejected: the refinement is the clean one (markers within 2 % of their own σ, the same posterior)
    assert robust.n_rejected >= 1 and robust.n_observations >= clean.n_observations - robust.n_rejected
    assert robust.sigma0 < 1.1
    sd = np.sqrt(np.diag(clean.points_covariance))
    assert np.max(np.abs(robust.P_sample - clean.P_sample).ravel() / sd) < 0.1
    np.testing.assert_allclose(robust.points_covariance, clean.points_covariance,
                               rtol=0.05, atol=0.05 * float(np.max(np.diag(clean.points_covariance))))
    with pytest.raises(InputError, match="reject_chi2"):
        refine_rig_with_markers(start, views, P_scan, normals=N, diameters=D, points_sigma_m=SIGMA, reject_chi2=0.0)
