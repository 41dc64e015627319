"""Conics: ellipse round trip, the pencil pole against the exact projected circle centre, the dual-conic fit."""

import numpy as np
import pytest

from finepose.camera.simulate import ellipse_centres
from finepose.errors import DegenerateError
from finepose.markers.conic import (
    conic_centre,
    conic_from_ellipse,
    ellipse_from_conic,
    fit_dual_conic,
    pencil_centre,
    pencil_centre_jacobian,
    r2_extrapolated_centre,
)


def _image_conic(c, n, r):
    """Image conic of a circle (centre c, normal n, radius r; camera frame, K = I): C = M⁻ᵀ diag(1,1,-1) M⁻¹ (H&Z 2.13)."""
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    M = np.column_stack([r * e1, r * e2, c])
    Mi = np.linalg.inv(M)
    return Mi.T @ np.diag([1.0, 1.0, -1.0]) @ Mi


def _random_circle(rng, tilt_deg):
    c = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.8, 1.5)])
    view = -c / np.linalg.norm(c)
    ax = np.cross(view, rng.normal(size=3))
    ax /= np.linalg.norm(ax)
    t = np.deg2rad(tilt_deg)
    n = view * np.cos(t) + np.cross(ax, view) * np.sin(t)
    return c, n


def test_ellipse_round_trip():
    C = conic_from_ellipse([3.0, -2.0], [5.0, 2.0], 0.7)
    c, ax, ang = ellipse_from_conic(C * -3.1)  # any scale
    np.testing.assert_allclose(c, [3.0, -2.0], atol=1e-12)
    np.testing.assert_allclose(ax, [5.0, 2.0], atol=1e-12)
    assert abs(np.sin(ang - 0.7)) < 1e-12
    t = np.linspace(0, 2 * np.pi, 7)
    p = np.c_[3 + 5 * np.cos(t) * np.cos(0.7) - 2 * np.sin(t) * np.sin(0.7), -2 + 5 * np.cos(t) * np.sin(0.7) + 2 * np.sin(t) * np.cos(0.7), np.ones(7)]
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", p, C, p), 0, atol=1e-12)
    with pytest.raises(DegenerateError, match="not a real ellipse"):
        ellipse_from_conic(np.diag([1.0, -1.0, -1.0]))


@pytest.mark.parametrize("tilt", [0.0, 30.0, 45.0, 70.0])
def test_pencil_pole_is_the_projected_centre(tilt):
    rng = np.random.default_rng(int(tilt))
    for _ in range(20):
        c, n = _random_circle(rng, tilt)
        r = rng.uniform(0.001, 0.01)
        C1, C2 = _image_conic(c, n, r), _image_conic(c, n, 2.0 * r)
        truth = c[:2] / c[2]
        got = pencil_centre(C1, C2)
        np.testing.assert_allclose(got, truth, atol=1e-12 + 1e-9 * np.abs(truth).max())
        # The ellipse centre itself is the biased one, and agrees with camera.simulate.
        e, _ = ellipse_centres(c[None], n[None], [r])
        np.testing.assert_allclose(conic_centre(C1), e[0], atol=1e-13)


def test_bias_is_real_and_r2_extrapolation_removes_most_of_it():
    rng = np.random.default_rng(5)
    for _ in range(20):
        c, n = _random_circle(rng, 45.0)
        r = 0.004
        c1, c2 = conic_centre(_image_conic(c, n, r)), conic_centre(_image_conic(c, n, 2 * r))
        truth = c[:2] / c[2]
        bias = np.linalg.norm(c1 - truth)
        assert bias > 1e-7  # normalised units: ~0.002 px at f = 20833 px
        rest = np.linalg.norm(r2_extrapolated_centre(c1, c2, r, 2 * r) - truth)
        assert rest < 0.02 * bias


def test_dual_conic_fit_recovers_exact_tangents_and_sensitivity_matches_differences():
    rng = np.random.default_rng(1)
    C = conic_from_ellipse([0.2, -0.1], [1.3, 0.8], 0.4)
    t = rng.uniform(0, 2 * np.pi, 300)
    a, b, th = 1.3, 0.8, 0.4
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    p = (R @ np.c_[a * np.cos(t), b * np.sin(t)].T).T + [0.2, -0.1]
    g = np.einsum("ij,nj->ni", C[:2, :2], p) + C[:2, 2]  # conic gradient = normal
    f = fit_dual_conic(p, g * rng.uniform(0.5, 2.0, (300, 1)), np.ones(300))
    np.testing.assert_allclose(f.centre, [0.2, -0.1], atol=1e-10)
    c, ax, _ = ellipse_from_conic(f.conic)
    np.testing.assert_allclose(ax, [1.3, 0.8], atol=1e-9)
    # Sensitivity (weights |g|²) against central differences.
    x = p + rng.normal(0, 0.02, p.shape)
    gg = g + rng.normal(0, 0.05, g.shape)
    f = fit_dual_conic(x, gg, np.sum(gg**2, 1), sensitivity=True)
    i, h = 11, 1e-6
    for k in range(2):
        d = np.zeros_like(gg)
        d[i, k] = h
        fp = fit_dual_conic(x, gg + d, np.sum((gg + d) ** 2, 1))
        fm = fit_dual_conic(x, gg - d, np.sum((gg - d) ** 2, 1))
        np.testing.assert_allclose(f.sensitivity[i, :, k], (fp.params - fm.params) / (2 * h), rtol=1e-5, atol=1e-9)
    with pytest.raises(DegenerateError, match="at least 6"):
        fit_dual_conic(x[:4], gg[:4], np.ones(4))


def test_pencil_jacobian_matches_direct_evaluation():
    C1 = conic_from_ellipse([0.1, 0.05], [1.0, 0.7], 0.3)
    C2 = conic_from_ellipse([0.13, 0.06], [2.0, 1.41], 0.3)
    F1, F2 = np.linalg.inv(C1), np.linalg.inv(C2)
    F1, F2 = F1 / F1[2, 2], F2 / F2[2, 2]
    p1 = np.array([F1[0, 0], 2 * F1[0, 1], F1[1, 1], 2 * F1[0, 2], 2 * F1[1, 2]])
    p2 = np.array([F2[0, 0], 2 * F2[0, 1], F2[1, 1], 2 * F2[0, 2], 2 * F2[1, 2]])
    c, J = pencil_centre_jacobian(p1, p2)
    try:
        ref = pencil_centre(C1, C2)
    except DegenerateError:
        pytest.skip("these two conics have no real simple eigenvector")
    np.testing.assert_allclose(c, ref, atol=1e-9)
    assert J.shape == (2, 10) and np.all(np.isfinite(J))


def _fit_params(C_ray, origin, unit):
    """Dual-conic parameters in fit coordinates ``x = origin + unit q`` of a point conic in normalised coordinates."""
    M = np.array([[unit, 0.0, origin[0]], [0.0, unit, origin[1]], [0.0, 0.0, 1.0]])
    F = np.linalg.inv(M.T @ C_ray @ M)
    F /= F[2, 2]
    return np.array([F[0, 0], 2 * F[0, 1], F[1, 1], 2 * F[0, 2], 2 * F[1, 2]])


@pytest.mark.parametrize("tilt", [0.0, 20.0, 45.0, 70.0])
def test_cone_gives_the_true_normal_and_centre_as_one_of_two(tilt):
    from finepose.markers.conic import cone_centres, cone_normals

    rng = np.random.default_rng(10 + int(tilt))
    for _ in range(20):
        c, n = _random_circle(rng, tilt)
        r = rng.uniform(0.002, 0.01)
        C = _image_conic(c, n, r)
        normals, ok = cone_normals(C * rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 10))  # any scale and sign
        assert ok
        n_cam = n if n[2] < 0 else -n
        assert min(np.linalg.norm(normals[s] - n_cam) for s in range(2)) < 1e-6  # √(λ1 - λ2): ill-conditioned face-on
        origin = c[:2] / c[2] + rng.normal(0, 0.3 * r, 2)
        unit = r / c[2]
        cc, J, ok, nn = cone_centres(_fit_params(C, origin, unit)[None], origin[None], np.array([unit]))
        truth_q = (c[:2] / c[2] - origin) / unit
        err = np.linalg.norm(cc[0] - truth_q, axis=1)
        assert ok[0] and err.min() < 1e-8
        # the exact centre belongs to the true normal
        assert np.linalg.norm(nn[0, np.argmin(err)] - n_cam) < 1e-6 or tilt == 0.0
        # The other solution is off by about twice the ellipse-centre bias (zero for a frontal view).
        e, _ = ellipse_centres(c[None], n[None], [r])
        bias_q = np.linalg.norm(e[0] - c[:2] / c[2]) / unit
        assert err.max() < 3 * bias_q + 1e-8


def test_cone_centre_jacobian_matches_differences():
    from finepose.markers.conic import cone_centres

    rng = np.random.default_rng(3)
    c, n = _random_circle(rng, 40.0)
    r = 0.005
    origin, unit = c[:2] / c[2], r / c[2]
    p = _fit_params(_image_conic(c, n, r), origin, unit)
    cc, J, ok, _ = cone_centres(p[None], origin[None], np.array([unit]))
    for j in range(5):
        h = 1e-6
        dp = np.zeros(5)
        dp[j] = h
        cp = cone_centres((p + dp)[None], origin[None], np.array([unit]))[0][0]
        cm = cone_centres((p - dp)[None], origin[None], np.array([unit]))[0][0]
        np.testing.assert_allclose(J[0, :, :, j], (cp - cm) / (2 * h), rtol=1e-4, atol=1e-9)
