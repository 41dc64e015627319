"""Intensity fit of blurred ellipses: exact recovery from the model, covariance by Monte Carlo, a rendered edge."""

import numpy as np
import pytest
from scipy.special import ndtr

from finepose.errors import ShapeError
from finepose.markers.edgefit import fit_blurred_ellipses, point_conic_params


def _ellipse_image(centre, axes, angle, level, step, sigma, grid):
    """Pixel values of a Gaussian-blurred filled ellipse by the *exact* signed distance (dense boundary sampling)."""
    x, y = grid
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    b = (R @ np.c_[axes[0] * np.cos(t), axes[1] * np.sin(t)].T).T + centre
    d = np.min(np.hypot(x[:, None] - b[None, :, 0], y[:, None] - b[None, :, 1]), axis=1)
    u, v = R.T @ np.vstack([x - centre[0], y - centre[1]])
    inside = (u / axes[0]) ** 2 + (v / axes[1]) ** 2 < 1
    s = np.where(inside, d, -d)
    return level + step * ndtr(s / sigma)


def _band(rng, centre, axes, angle, half=0.35):
    g = np.linspace(-1.8, 1.8, 121)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    u, v = R.T @ np.vstack([x - centre[0], y - centre[1]])
    rho = np.sqrt((u / axes[0]) ** 2 + (v / axes[1]) ** 2)
    keep = np.abs(rho - 1) < half
    return x[keep], y[keep]


def _start(centre, axes, angle, rng):
    """A perturbed starting ellipse (what the dual-conic fit delivers), as point-conic parameters."""
    c = np.asarray(centre) + rng.normal(0, 0.003, 2)  # the dual-conic start: ~0.03 px on a 10 px radius
    a, b = np.asarray(axes) * (1 + rng.normal(0, 0.003, 2))
    co, si = np.cos(angle + 0.003), np.sin(angle + 0.003)
    A = co**2 / a**2 + si**2 / b**2
    C = si**2 / a**2 + co**2 / b**2
    B = co * si * (1 / a**2 - 1 / b**2)
    M = np.array([[A, B], [B, C]])
    d = -M @ c
    f = c @ M @ c - 1.0
    # scale so that the constant term is -1: (M, d, f) / (-f)
    return np.array([A, B, C, d[0], d[1]]) / -f


def test_fit_recovers_an_exactly_blurred_ellipse_without_noise():
    rng = np.random.default_rng(0)
    truth = [((0.031, -0.022), (1.0, 0.72), 0.5, 0.06), ((-0.04, 0.01), (1.0, 0.98), 0.1, 0.15)]
    xs, ys, vals, seg, c0 = [], [], [], [], []
    for k, (c, ax, ang, sig) in enumerate(truth):
        x, y = _band(rng, c, ax, ang)
        xs.append(x), ys.append(y), seg.append(np.full(x.size, k))
        vals.append(_ellipse_image(np.array(c), ax, ang, 400.0, 3000.0, sig, (x, y)))
        c0.append(_start(c, ax, ang, rng))
    f = fit_blurred_ellipses(np.concatenate(xs), np.concatenate(ys), np.concatenate(vals), np.concatenate(seg),
                             np.array([[1.0, 1.0]] * 2), np.array(c0), np.full(2, 380.0), np.full(2, 2900.0),
                             np.array([0.05, 0.1]), iterations=6)
    assert np.all(f.ok)
    # first-order signed distance: exact on the ellipse, the centre error stays far below 1e-3 of the radius
    for k, (c, ax, ang, sig) in enumerate(truth):
        assert np.linalg.norm(f.centre[k] - c) < 3e-4
        assert abs(np.exp(f.params[k, 7]) - sig) < 0.1 * sig


def test_reported_centre_covariance_matches_monte_carlo():
    rng = np.random.default_rng(1)
    c, ax, ang, sig = np.array([0.02, -0.01]), (1.0, 0.8), 0.3, 0.08
    x, y = _band(rng, c, ax, ang)
    clean = _ellipse_image(c, ax, ang, 450.0, 9000.0, sig, (x, y))
    alpha, beta = 10.0, 1.0  # variance = α + β I (shot noise)
    n = 120
    # all trials in one batched call: one segment per trial
    X, Y = np.tile(x, n), np.tile(y, n)
    I = np.concatenate([clean + rng.normal(0, 1, x.size) * np.sqrt(alpha + beta * clean) for _ in range(n)])
    seg = np.repeat(np.arange(n), x.size)
    c0 = np.array([_start(c, ax, ang, rng) for _ in range(n)])
    f = fit_blurred_ellipses(X, Y, I, seg, np.tile([alpha, beta], (n, 1)), c0, np.full(n, 450.0), np.full(n, 9000.0),
                             np.full(n, sig))
    assert np.all(f.ok)
    emp = np.cov(f.centre.T)
    rep = f.centre_cov.mean(axis=0)
    ratio = np.sqrt(np.diag(emp) / np.diag(rep))
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio  # 120 samples: σ to ±13 % (2σ)
    assert np.all(np.abs(f.centre.mean(axis=0) - c) < 4 * np.sqrt(np.diag(emp) / n))
    assert np.all(f.chi2 < 1.3)


def test_bad_input():
    with pytest.raises(ShapeError, match="non-decreasing"):
        fit_blurred_ellipses(np.zeros(3), np.zeros(3), np.zeros(3), np.array([1, 0, 0]), np.ones((2, 2)),
                             np.zeros((2, 5)), np.zeros(2), np.ones(2), np.ones(2))
    p, ok = point_conic_params(np.array([[1.0, 0.0, 1.0, 0.0, 0.0]]))  # dual of x² + y² = -1: no real ellipse
    assert not ok[0]


def _numpy_system(theta, x, y, intensity, na, nb, starts, counts, ok):
    """NumPy reference of the compiled Gauss-Newton system: model, Jacobian rows, weights, normal equations."""
    S = theta.shape[0]
    H, g, cost = np.zeros((S, 8, 8)), np.zeros((S, 8)), np.zeros(S)
    for s in np.flatnonzero(ok):
        sl = slice(starts[s], starts[s] + counts[s])
        xs, ys = x[sl], y[sl]
        A, B, C, D, E, a, b, ls = theta[s]
        X5 = np.stack([xs * xs, 2 * xs * ys, ys * ys, 2 * xs, 2 * ys])
        Q = theta[s, :5] @ X5 - 1.0
        Qx, Qy = 2 * (A * xs + B * ys + D), 2 * (B * xs + C * ys + E)
        g2 = Qx**2 + Qy**2
        kap = (A * Qx**2 + 2 * B * Qx * Qy + C * Qy**2) / g2
        rD = np.sqrt(g2 - 4 * Q * kap)
        z = -2 * Q / ((np.sqrt(g2) + rD) * np.exp(ls))
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        f = a + b * ndtr(z)
        J = np.vstack([X5 * (-b * phi / (rD * np.exp(ls))), np.ones_like(z), ndtr(z), -b * phi * z])
        w = 1.0 / (na[sl] + nb[sl] * np.maximum(f, 0))
        r = intensity[sl] - f
        H[s], g[s], cost[s] = (J * w) @ J.T, (J * w) @ r, np.sum(w * r * r)
    return H, g, cost


def test_compiled_system_matches_the_numpy_formulation():
    from finepose.markers._kernels import blurred_edge_system

    rng = np.random.default_rng(5)
    xs, ys, ths, counts = [], [], [], []
    for centre, axes, angle in [((0.02, -0.01), (1.0, 0.8), 0.3), ((-0.05, 0.03), (1.1, 1.05), 1.2), ((0.0, 0.0), (0.9, 0.6), -0.7)]:
        x, y = _band(rng, centre, axes, angle)
        xs.append(x), ys.append(y), counts.append(x.size)
        ths.append(np.r_[_start(centre, axes, angle, rng), 40.0, 200.0, np.log(0.08)])
    x, y, theta = np.concatenate(xs), np.concatenate(ys), np.array(ths)
    counts = np.array(counts)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    intensity = rng.uniform(30, 250, x.size)
    na, nb = np.full(x.size, 4.0), np.full(x.size, 0.3)
    ok = np.array([True, False, True])
    H, g, cost = blurred_edge_system(theta, x, y, intensity, na, nb, starts, counts, ok)
    H0, g0, c0 = _numpy_system(theta, x, y, intensity, na, nb, starts, counts, ok)
    # the kernel's Φ is Abramowitz & Stegun 7.1.26 (|error| < 1e-7): agreement to ~1e-7 relative
    np.testing.assert_allclose(H, H0, rtol=1e-6, atol=1e-7 * np.abs(H0).max())
    np.testing.assert_allclose(g, g0, rtol=1e-6, atol=1e-6 * np.abs(g0).max())
    np.testing.assert_allclose(cost, c0, rtol=1e-6)
    assert np.all(H[1] == 0) and cost[1] == 0  # a fit that is not ok is skipped


def test_kernel_normal_cdf_is_within_1e7_of_scipy():
    from finepose.markers._kernels import _ndtr_from_exp

    z = np.linspace(-12.0, 12.0, 24001)
    approx = np.array([_ndtr_from_exp(v, np.exp(-0.5 * v * v)) for v in z])
    assert np.max(np.abs(approx - ndtr(z))) < 1e-7
    assert approx[0] >= 0 and approx[-1] <= 1 and np.all(np.diff(approx) >= -1e-9)
