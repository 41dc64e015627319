"""Triangulation: exactness, covariance against Monte Carlo, Hartley-Sturm, rejections."""

import numpy as np
import pytest

from finepose.camera import Camera, CameraRig, Intrinsics, look_at, six_camera_rig, triangulate, two_camera_rig, two_view_optimal
from finepose.errors import ShapeError

RIGS = {"pair": two_camera_rig, "six": six_camera_rig}


@pytest.mark.parametrize("name", RIGS)
def test_exact_centres_give_exact_points(name):
    rig = RIGS[name]()
    P = np.random.default_rng(0).uniform(-0.06, 0.06, (50, 3))
    uv, vis = rig.project(P)
    assert vis.all()
    res = triangulate(rig, uv.transpose(1, 0, 2))
    assert res.rejected == ()
    assert np.abs(res.points - P).max() < 1e-9
    assert res.reprojection_px.max() < 1e-6


@pytest.mark.parametrize("name", RIGS)
def test_covariance_matches_monte_carlo(name):
    rig = RIGS[name]()
    rng = np.random.default_rng(1)
    X = np.array([0.021, -0.013, 0.008])
    uv, _ = rig.project(X[None])
    C = len(rig)
    n = 4000
    sig = rng.uniform(0.03, 0.09, size=C)  # different σ per camera, px
    noisy = uv.transpose(1, 0, 2) + rng.normal(size=(n, C, 2)) * sig[None, :, None]
    res = triangulate(rig, noisy, sigma_px=np.broadcast_to(sig, (n, C)))
    assert res.points.shape == (n, 3)
    emp = np.cov((res.points - X).T)
    pred = res.covariances.mean(axis=0)
    # Per axis, the Monte Carlo variance agrees with the predicted one within 10 %
    # (its own standard error at n = 4000 is 2.2 %).
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.10)
    # and the full matrix: whitened errors have identity covariance
    L = np.linalg.cholesky(pred)
    w = np.linalg.solve(L, (res.points - X).T)
    np.testing.assert_allclose(np.cov(w), np.eye(3), atol=0.1)
    assert abs(res.chi2.mean() - (2 * C - 3)) < 0.1 * (2 * C - 3)


def _pinhole_pair():
    cams = []
    for name, x in (("a", -0.65), ("b", 0.65)):
        k = Intrinsics(fx=20833.3, fy=20833.3, cx=2730.1, cy=1830.2, width=5472, height=3648)
        cams.append(Camera(name, k, look_at([x, 0.0, 1.0], [0, 0, 0], [0, 1, 0])))
    return CameraRig(cams)


def test_refinement_equals_hartley_sturm_optimum():
    # Without distortion and with equal isotropic noise, the Gauss-Newton optimum
    # is the maximum-likelihood two-view point that Hartley-Sturm computes in closed form.
    rig = _pinhole_pair()
    rng = np.random.default_rng(2)
    P = rng.uniform(-0.05, 0.05, (30, 3))
    uv, _ = rig.project(P)
    uv = uv.transpose(1, 0, 2) + rng.normal(0, 0.3, (30, 2, 2))
    res = triangulate(rig, uv, sigma_px=0.3, check_optimal=True)
    hs = two_view_optimal(rig, 0, 1, uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(res.points, hs, atol=1e-11)
    assert np.nanmax(res.optimal_difference_m) < 1e-11
    # the noise did move the points, so the agreement above is not the trivial one at the truth
    assert np.abs(res.points - P).max() > 1e-7


def test_rejections_name_the_reason():
    rig = two_camera_rig()
    P = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
    uv, _ = rig.project(P)
    uv = uv.transpose(1, 0, 2).copy()
    uv[1, 1] = np.nan  # second point seen by one camera only
    # a point behind camera 0 (in front of camera 1): its cam-0 pixel is the mirror ray's
    Xb = np.array([-1.3, 0.0, 1.6])
    T0, T1 = rig[0].T_cam_rig, rig[1].T_cam_rig
    pc0 = T0[:3, :3] @ Xb + T0[:3, 3]
    pc1 = T1[:3, :3] @ Xb + T1[:3, 3]
    assert pc0[2] < 0 < pc1[2]
    k0, k1 = rig[0].intrinsics, rig[1].intrinsics
    from finepose.camera import project_normalized

    uvb = np.stack([project_normalized(k0, pc0[:2] / pc0[2]), project_normalized(k1, pc1[:2] / pc1[2])])
    res = triangulate(rig, np.concatenate([uv, uvb[None]]))
    reasons = dict(res.rejected)
    assert reasons[1] == "seen by fewer than 2 cameras"
    assert reasons[2].startswith("behind camera cam0")
    np.testing.assert_array_equal(res.index, [0])


def test_parallel_rays_rejected():
    k = Intrinsics(fx=20833.3, fy=20833.3, cx=2735.5, cy=1823.5, width=5472, height=3648)
    cams = [Camera("a", k, look_at([0, 0, 1.0], [0, 0, 0], [0, 1, 0])), Camera("b", k, look_at([0.001, 0, 1.0], [0.001, 0, 0], [0, 1, 0]))]
    rig = CameraRig(cams)
    uv, _ = rig.project(np.array([[0.0005, 0.0, 0.0]]))
    res = triangulate(rig, uv.transpose(1, 0, 2))
    assert res.points.shape == (0, 3)
    assert res.rejected[0][1].startswith("parallel rays")


def test_shape_errors():
    rig = two_camera_rig()
    with pytest.raises(ShapeError, match=r"expected shape \(M, 2, 2\)"):
        triangulate(rig, np.zeros((3, 3, 2)))
    with pytest.raises(ShapeError, match="cov_uv"):
        triangulate(rig, np.zeros((3, 2, 2)), cov_uv=np.zeros((3, 2, 2)))
