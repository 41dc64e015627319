"""Lens model: OpenCV agreement, round trips, Jacobians against finite differences."""

import cv2
import numpy as np
import pytest

from finepose.camera import (
    Intrinsics,
    distort_jacobian,
    field_of_view,
    in_image,
    project,
    project_intrinsics_jacobian,
    project_jacobian,
    project_normalized,
    rays_from_pixels,
    undistort,
    unproject,
    unproject_jacobian,
)
from finepose.errors import DegenerateError, InputError, ShapeError

FULL_DIST = (-0.12, 0.35, 4e-4, -3e-4, -0.4, 0.02, -0.05, 0.1, 1e-3, -5e-4, 7e-4, 2e-4)


def _cam(dist=FULL_DIST, skew=0.0):
    return Intrinsics(fx=20833.3, fy=20850.1, cx=2741.2, cy=1818.7, width=5472, height=3648, skew=skew, dist=dist)


def _points(rng, n=500):
    xy = rng.uniform([-0.14, -0.09], [0.14, 0.09], size=(n, 2))
    z = rng.uniform(0.5, 2.0, size=n)
    return np.column_stack([xy * z[:, None], z])


@pytest.mark.parametrize("ncoef", [4, 5, 8, 12])
def test_project_matches_opencv(ncoef):
    rng = np.random.default_rng(1)
    k = _cam(FULL_DIST[:ncoef])
    P = _points(rng)
    uv = project(k, P)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), k.K, np.array(FULL_DIST[:ncoef]))
    np.testing.assert_allclose(uv, ref[:, 0], atol=1e-9, rtol=0)


def test_skew_enters_as_documented():
    rng = np.random.default_rng(2)
    P = _points(rng, 50)
    k0, k1 = _cam(), _cam(skew=3.5)
    uv0, uv1 = project(k0, P), project(k1, P)
    yd = (uv0[:, 1] - k0.cy) / k0.fy
    np.testing.assert_allclose(uv1[:, 0] - uv0[:, 0], 3.5 * yd, atol=1e-9)
    np.testing.assert_allclose(uv1[:, 1], uv0[:, 1], atol=1e-12)


@pytest.mark.parametrize("skew", [0.0, 2.0])
def test_unproject_round_trip(skew):
    rng = np.random.default_rng(3)
    k = _cam(skew=skew)
    P = _points(rng)
    uv = project(k, P)
    xy = unproject(k, uv)
    np.testing.assert_allclose(xy, P[:, :2] / P[:, 2:], atol=1e-10 / k.fx * 1e4)  # ≤ 1e-6 px in normalised units
    np.testing.assert_allclose(project_normalized(k, xy), uv, atol=1e-6, rtol=0)
    d = rays_from_pixels(k, uv)
    np.testing.assert_allclose(d, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-10)


def test_unproject_matches_opencv_iterative_undistort():
    rng = np.random.default_rng(4)
    k = _cam()
    uv = project(k, _points(rng, 200))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ref = cv2.undistortPoints(uv[:, None], k.K, k.dist_coeffs, None, None, criteria=crit)[:, 0]
    np.testing.assert_allclose(unproject(k, uv), ref, atol=1e-9)


def _fd(f, x, h):
    cols = []
    for i in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[i] = h[i] if np.ndim(h) else h
        cols.append((f(x + e) - f(x - e)) / (2 * (e[i])))
    return np.stack(cols, axis=-1)


def test_point_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    k = _cam()
    for P in _points(rng, 20):
        uv, J = project_jacobian(k, P[None])
        Jn = _fd(lambda x: project(k, x[None])[0], P, 1e-6)
        np.testing.assert_allclose(J[0], Jn, rtol=1e-6, atol=1e-3)  # px/m, entries ~2e4
        np.testing.assert_allclose(uv[0], project(k, P[None])[0])


def test_distortion_and_unproject_jacobians():
    rng = np.random.default_rng(6)
    k = _cam()
    xy = rng.uniform(-0.14, 0.14, size=(30, 2))
    J = distort_jacobian(k, xy)
    from finepose.camera import distort

    for n in range(30):
        Jn = _fd(lambda x: distort(k, x), xy[n], 1e-7)
        np.testing.assert_allclose(J[n], Jn, atol=1e-7)
    uv = project_normalized(k, xy)
    _, Ju = unproject_jacobian(k, uv)
    for n in range(5):
        Jn = _fd(lambda u: unproject(k, u[None])[0], uv[n], 1e-3)
        np.testing.assert_allclose(Ju[n], Jn, rtol=1e-6, atol=1e-12)


def test_intrinsics_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    k = _cam(skew=1.0)
    P = _points(rng, 10)
    J = project_intrinsics_jacobian(k, P)
    p0 = k.params()
    steps = np.where(np.arange(17) < 5, 1e-3, 1e-7)
    Jn = _fd(lambda p: project(k.with_params(p), P), p0, steps)
    np.testing.assert_allclose(J, Jn, rtol=1e-5, atol=1e-6 * np.abs(Jn).max())


def test_field_of_view_pinhole_closed_form():
    k = Intrinsics(fx=20833.3, fy=20833.3, cx=2735.5, cy=1823.5, width=5472, height=3648)
    h, v = field_of_view(k)
    assert h == pytest.approx(2 * np.arctan(2736 / 20833.3), rel=1e-12)
    assert v == pytest.approx(2 * np.arctan(1824 / 20833.3), rel=1e-12)


def test_in_image_border_convention():
    k = Intrinsics(fx=100, fy=100, cx=4.5, cy=2.5, width=10, height=6)
    uv = np.array([[-0.5, -0.5], [9.5, 5.5], [-0.51, 0], [9.51, 0], [5, 5.6]])
    np.testing.assert_array_equal(in_image(k, uv), [True, True, False, False, False])
    np.testing.assert_array_equal(in_image(k, uv[:2], margin_px=1), [False, False])


def test_errors():
    k = _cam()
    with pytest.raises(InputError, match="behind the camera"):
        project(k, [[0, 0, -1.0]])
    with pytest.raises(ShapeError, match=r"expected shape \(N, 3\)"):
        project(k, [[0, 0]])
    with pytest.raises(InputError, match="4, 5, 8 or 12 coefficients"):
        Intrinsics(fx=1, fy=1, cx=0, cy=0, width=2, height=2, dist=(0.1, 0.2, 0.3))
    with pytest.raises(InputError, match="focal lengths must be positive"):
        Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=2, height=2)
    strong = Intrinsics(fx=1000, fy=1000, cx=500, cy=500, width=1000, height=1000, dist=(-5.0, 0, 0, 0, 0))
    with pytest.raises(DegenerateError, match="did not converge"):
        undistort(strong, [[0.5, 0.5]])
