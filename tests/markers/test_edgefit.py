"""Intensity fits of blurred ellipses (inner edge) and of dark rings on textured metal (outer edge): exact recovery,
covariance by Monte Carlo, the compiled systems against NumPy."""

import cv2
import numpy as np
import pytest
from scipy.special import ndtr

from finepose.errors import ShapeError
from finepose.markers.edgefit import (fit_blurred_ellipses, fit_flat_and_shaded, fit_textured_edges, point_conic_params,
                                      refine_shaded, residual_centre_covariance, sector_groups, without_shading)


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
    S, P = theta.shape
    H, g, cost = np.zeros((S, P, P)), np.zeros((S, P)), np.zeros(S)
    for s in np.flatnonzero(ok):
        sl = slice(starts[s], starts[s] + counts[s])
        xs, ys = x[sl], y[sl]
        A, B, C, D, E, a, b, ls = theta[s, :8]
        u, v = theta[s, 8:10] if P == 10 else (0.0, 0.0)
        h = 1.0 + u * xs + v * ys
        X5 = np.stack([xs * xs, 2 * xs * ys, ys * ys, 2 * xs, 2 * ys])
        Q = theta[s, :5] @ X5 - 1.0
        Qx, Qy = 2 * (A * xs + B * ys + D), 2 * (B * xs + C * ys + E)
        g2 = Qx**2 + Qy**2
        kap = (A * Qx**2 + 2 * B * Qx * Qy + C * Qy**2) / g2
        rD = np.sqrt(g2 - 4 * Q * kap)
        z = -2 * Q / ((np.sqrt(g2) + rD) * np.exp(ls))
        phi = np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)
        base = a + b * ndtr(z)
        f = base * h
        J = np.vstack([X5 * (-b * phi / (rD * np.exp(ls))), np.ones_like(z), ndtr(z), -b * phi * z]) * h
        if P == 10:
            J = np.vstack([J, base * xs, base * ys])
        w = 1.0 / (na[sl] + nb[sl] * np.maximum(f, 0))
        r = intensity[sl] - f
        H[s], g[s], cost[s] = (J * w) @ J.T, (J * w) @ r, np.sum(w * r * r)
    return H, g, cost


@pytest.mark.parametrize("shading", [False, True])
def test_compiled_system_matches_the_numpy_formulation(shading):
    from finepose.markers._kernels import blurred_edge_system

    rng = np.random.default_rng(5)
    xs, ys, ths, counts = [], [], [], []
    for centre, axes, angle in [((0.02, -0.01), (1.0, 0.8), 0.3), ((-0.05, 0.03), (1.1, 1.05), 1.2), ((0.0, 0.0), (0.9, 0.6), -0.7)]:
        x, y = _band(rng, centre, axes, angle)
        xs.append(x), ys.append(y), counts.append(x.size)
        ths.append(np.r_[_start(centre, axes, angle, rng), 40.0, 200.0, np.log(0.08)])
    x, y, theta = np.concatenate(xs), np.concatenate(ys), np.array(ths)
    if shading:
        theta = np.c_[theta, rng.normal(0, 0.05, (3, 2))]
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


def test_grouped_system_sums_to_the_system_by_sector_pairs():
    """blurred_edge_groups: per antipodal sector pair the NumPy system of that pair's pixels (sector_groups),
    and summed over the pairs blurred_edge_system's."""
    from finepose.markers._kernels import blurred_edge_groups, blurred_edge_system

    rng = np.random.default_rng(6)
    xs, ys, ths, counts, cs = [], [], [], [], []
    for centre, axes, angle in [((0.02, -0.01), (1.0, 0.8), 0.3), ((-0.05, 0.03), (1.1, 1.05), 1.2)]:
        x, y = _band(rng, centre, axes, angle)
        xs.append(x), ys.append(y), counts.append(x.size), cs.append(centre)
        ths.append(np.r_[_start(centre, axes, angle, rng), 40.0, 200.0, np.log(0.08), rng.normal(0, 0.05, 2)])
    x, y, theta, centre = np.concatenate(xs), np.concatenate(ys), np.array(ths), np.array(cs, float)
    centre += [1.234e-4, -2.345e-4]  # (off the pixel grid's diagonals: no pixel on a sector boundary)
    counts = np.array(counts)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    intensity = rng.uniform(30, 250, x.size)
    na, nb = np.full(x.size, 4.0), np.full(x.size, 0.3)
    ok = np.ones(2, bool)
    Hg, gg, cost, npg = blurred_edge_groups(theta, x, y, intensity, na, nb, starts, counts, ok, centre, 12)
    seg = np.repeat(np.arange(2), counts)
    grp = sector_groups(x, y, centre, seg, 24)
    assert np.array_equal(npg, np.array([np.bincount(grp[seg == s], minlength=12) for s in range(2)]))
    for s in range(2):
        for q in (0, 5, 11):
            m = (seg == s) & (grp == q)
            H0, g0, _ = _numpy_system(theta[s:s + 1], x[m], y[m], intensity[m], na[m], nb[m], np.array([0]),
                                      np.array([m.sum()]), np.ones(1, bool))
            np.testing.assert_allclose(Hg[s, q], H0[0], rtol=1e-6, atol=1e-7 * np.abs(H0).max())
            np.testing.assert_allclose(gg[s, q], g0[0], rtol=1e-6, atol=1e-6 * np.abs(g0).max())
    H, g, c = blurred_edge_system(theta, x, y, intensity, na, nb, starts, counts, ok)
    np.testing.assert_allclose(Hg.sum(axis=1), H, rtol=1e-9, atol=1e-12 * np.abs(H).max())
    np.testing.assert_allclose(gg.sum(axis=1), g, rtol=1e-9, atol=1e-9 * np.abs(g).max())
    np.testing.assert_allclose(cost, c, rtol=1e-9)


def test_kernel_normal_cdf_is_within_1e7_of_scipy():
    from finepose.markers._kernels import _ndtr_from_exp

    z = np.linspace(-12.0, 12.0, 24001)
    approx = np.array([_ndtr_from_exp(v, np.exp(-0.5 * v * v)) for v in z])
    assert np.max(np.abs(approx - ndtr(z))) < 1e-7
    assert approx[0] >= 0 and approx[-1] <= 1 and np.all(np.diff(approx) >= -1e-9)


# --------------------------------------------------------------------------- the outer edge on textured metal


def _signed_distance_np(c5, x, y):
    A, B, C, D, E = c5
    Q = A * x * x + 2 * B * x * y + C * y * y + 2 * D * x + 2 * E * y - 1
    Qx, Qy = 2 * (A * x + B * y + D), 2 * (B * x + C * y + E)
    g2 = Qx**2 + Qy**2
    kap = (A * Qx**2 + 2 * B * Qx * Qy + C * Qy**2) / g2
    return -2 * Q / (np.sqrt(g2) + np.sqrt(g2 - 4 * Q * kap))


def _textured_model(th, ref, x, y, n_amp, n_slope):
    """NumPy formulation of the outer-edge model of :func:`fit_textured_edges` (module ``_kernels``)."""
    A0, B0, C0, D0, E0 = ref
    M = np.array([[A0, B0], [B0, C0]])
    c = -np.linalg.solve(M, [D0, E0])
    phi = np.arctan2(y - c[1], x - c[0])
    F = np.array([np.ones_like(phi)] + [f(k * phi) for k in range(1, max(n_amp, n_slope) // 2 + 1) for f in (np.cos, np.sin)])
    t = -_signed_distance_np(ref, x, y)
    slope = th[6 + n_amp:6 + n_amp + n_slope] @ F[:n_slope]
    sig = np.exp(th[-1])
    z = _signed_distance_np(th[:5], x, y) / sig
    return th[5] + (th[6:6 + n_amp] @ F[:n_amp] + t * slope) * ndtr(-z) + slope * sig * np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi)


def test_textured_system_matches_the_numpy_formulation_with_numerical_derivatives():
    from finepose.markers._kernels import textured_edge_system

    rng = np.random.default_rng(6)
    n_amp, n_slope = 5, 3
    xs, ys, ths, refs, counts = [], [], [], [], []
    for centre, axes, angle in [((0.02, -0.01), (2.0, 1.6), 0.3), ((-0.05, 0.03), (2.1, 2.0), 1.2)]:
        x, y = _band(rng, centre, axes, angle, half=0.3)
        x, y = 1.5 * x, 1.5 * y  # a ring of radius ~2 fit units (the outer edge of a k = 2 marker)
        ref = _start(centre, axes, angle, rng)
        th = np.r_[_start(centre, axes, angle, rng), 40.0, 900.0, rng.normal(0, 30, n_amp - 1), rng.normal(0, 50, n_slope),
                   np.log(0.1)]
        xs.append(x), ys.append(y), ths.append(th), refs.append(ref), counts.append(x.size)
    x, y, theta, ref = np.concatenate(xs), np.concatenate(ys), np.array(ths), np.array(refs)
    counts = np.array(counts)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    intensity = rng.uniform(30, 1000, x.size)
    na, nb = np.full(x.size, 4.0), np.full(x.size, 0.3)
    H, g, cost = textured_edge_system(theta, x, y, intensity, na, nb, starts, counts, np.ones(2, bool), ref, n_amp, n_slope)
    for s in range(2):
        sl = slice(starts[s], starts[s] + counts[s])
        f0 = _textured_model(theta[s], ref[s], x[sl], y[sl], n_amp, n_slope)
        J = np.empty((theta.shape[1], counts[s]))
        for j in range(theta.shape[1]):  # central differences: independent of the kernel's analytic Jacobian
            h = 1e-6 * max(1.0, abs(theta[s, j]))
            tp, tm = theta[s].copy(), theta[s].copy()
            tp[j] += h
            tm[j] -= h
            J[j] = (_textured_model(tp, ref[s], x[sl], y[sl], n_amp, n_slope)
                    - _textured_model(tm, ref[s], x[sl], y[sl], n_amp, n_slope)) / (2 * h)
        w = 1.0 / (na[sl] + nb[sl] * np.maximum(f0, 0))
        r = intensity[sl] - f0
        np.testing.assert_allclose(cost[s], np.sum(w * r * r), rtol=1e-6)
        np.testing.assert_allclose(g[s], (J * w) @ r, rtol=1e-4, atol=1e-5 * np.abs((J * w) @ r).max())
        H0 = (J * w) @ J.T
        np.testing.assert_allclose(H[s], H0, rtol=1e-4, atol=1e-6 * np.abs(H0).max())


def _ring_on_graded_metal(centre, axes, angle, sigma_px, scale_px, size=121, ss=4):
    """A dark ellipse (level 40) on metal with a linear gradient and an angular pattern, Gaussian-blurred
    (on a 4× supersampled grid, then area-averaged): pixel positions (fit units = px / scale_px) and values."""
    n = size * ss
    g = (np.arange(n) - (n - 1) / 2) / ss  # px
    X, Y = np.meshgrid(g, g)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    u, v = np.tensordot(R.T, np.stack([X / scale_px - centre[0], Y / scale_px - centre[1]]), axes=1)
    inside = (u / axes[0]) ** 2 + (v / axes[1]) ** 2 < 1
    phi = np.arctan2(Y, X)
    metal = 900.0 * (1 + 0.004 * X + 0.003 * Y + 0.04 * np.cos(3 * phi + 0.5) + 0.03 * np.sin(phi))
    img = np.where(inside, 40.0, metal)
    img = cv2.GaussianBlur(img, (0, 0), sigma_px * ss)
    img = img.reshape(size, ss, size, ss).mean(axis=(1, 3))
    gp = (np.arange(size) - (size - 1) / 2) / scale_px
    x, y = (a.ravel() for a in np.meshgrid(gp, gp))
    return x, y, img.ravel()


_OUTER = 20.0, np.array([0.013, -0.021]), (2.0, 1.45), 0.4, 1.8  # px per fit unit, centre, axes, angle, blur σ px


def _outer_band():
    """The outer edge of a 40 px marker (radius 40 px, 20 px per fit unit) at 45°, blurred σ = 1.8 px, on graded
    metal: the band of ±(2.5 σ + 2.5) px about a perturbed starting ellipse -> (x, y, values, start)."""
    scale, c, ax, ang, sig = _OUTER
    x, y, val = _ring_on_graded_metal(c, ax, ang, sig, scale)
    ref = _start(c, ax, ang, np.random.default_rng(2))
    band = np.abs(_signed_distance_np(ref, x, y)) * scale < 2.5 * sig + 2.5
    return x[band], y[band], val[band], ref


def test_textured_fit_finds_the_edge_on_graded_metal_where_a_uniform_level_is_pulled():
    scale, c, _, _, sig = _OUTER
    x, y, val, ref = _outer_band()
    seg = np.zeros(x.size, int)
    args = (x, y, val, seg, np.array([[10.0, 0.5]]), ref[None], np.array([40.0]), np.array([860.0]), np.array([sig / scale]))
    tex = fit_textured_edges(*args)
    flat = fit_textured_edges(*args, harmonics=0, slope_harmonics=0)
    assert tex.ok[0] and flat.ok[0]
    e_tex, e_flat = (np.linalg.norm(f.centre[0] - c) * scale for f in (tex, flat))
    assert e_flat > 0.02  # px: the gradient of the metal pulls a uniform-level fit
    assert e_tex < 0.1 * e_flat and e_tex < 0.003


def test_textured_fit_covariance_matches_monte_carlo():
    scale, c, _, _, sig = _OUTER
    x, y, clean, ref = _outer_band()
    rng = np.random.default_rng(9)
    alpha, beta, n = 10.0, 1.0, 100
    I = np.concatenate([clean + rng.normal(0, 1, x.size) * np.sqrt(alpha + beta * clean) for _ in range(n)])
    f = fit_textured_edges(np.tile(x, n), np.tile(y, n), I, np.repeat(np.arange(n), x.size), np.tile([alpha, beta], (n, 1)),
                           np.tile(ref, (n, 1)), np.full(n, 40.0), np.full(n, 860.0), np.full(n, sig / scale))
    assert np.all(f.ok)
    emp = np.cov(f.centre.T)
    ratio = np.sqrt(np.diag(emp) / np.diag(f.centre_cov.mean(axis=0)))
    assert np.all((ratio > 0.75) & (ratio < 1.33)), ratio  # 100 samples: σ to ±14 % (2σ)
    assert np.all(np.abs(f.centre.mean(axis=0) - c) < 4 * np.sqrt(np.diag(emp) / n) + 0.002 / scale)
    assert f.conic_cov.shape == (n, 5, 5)


def test_textured_fit_bad_input():
    with pytest.raises(ShapeError, match="harmonics"):
        fit_textured_edges(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, int), np.ones((1, 2)), np.zeros((1, 5)),
                           np.zeros(1), np.ones(1), np.ones(1), harmonics=-1)


# --------------------------------------------------------------------------- σ from the fit's own residuals; shading


def _noisy_trials(rng, n, clean, x, alpha=10.0, beta=1.0):
    return np.concatenate([clean + rng.normal(0, 1, x.size) * np.sqrt(alpha + beta * clean) for _ in range(n)])


def test_residual_covariance_matches_monte_carlo_on_pure_noise_and_vanishes_without_it():
    """The sector-pair jackknife (residual_centre_covariance) on edges with pixel noise only: on average the
    empirical covariance of 200 fits (the noise covariance it must reproduce), and ~0 on a noise-free edge,
    where the profile model's own misfit cancels (a per-pixel sandwich counted it)."""
    rng = np.random.default_rng(1)
    c, ax, ang, sig = np.array([0.02, -0.01]), (1.0, 0.8), 0.3, 0.08
    x, y = _band(rng, c, ax, ang)
    clean = _ellipse_image(c, ax, ang, 450.0, 9000.0, sig, (x, y))
    n = 200
    X, Y, seg = np.tile(x, n), np.tile(y, n), np.repeat(np.arange(n), x.size)
    I = _noisy_trials(rng, n, clean, x)
    noise = np.tile([10.0, 1.0], (n, 1))
    c0 = np.array([_start(c, ax, ang, rng) for _ in range(n)])
    f = fit_blurred_ellipses(X, Y, I, seg, noise, c0, np.full(n, 450.0), np.full(n, 9000.0), np.full(n, sig))
    V, N0 = residual_centre_covariance(f, X, Y, I, seg, noise)
    emp = np.cov(f.centre.T)
    ratio = np.sqrt(np.diag(V.mean(axis=0)) / np.diag(emp))
    assert np.all((ratio > 0.85) & (ratio < 1.3)), ratio  # 200 fits: σ to ±10 % (2σ); the jackknife errs high
    assert np.all(np.abs(np.sqrt(np.diag(N0.mean(axis=0)) / np.diag(emp)) - 1) < 0.15)
    f0 = fit_blurred_ellipses(x, y, clean, np.zeros(x.size, int), noise[:1], c0[:1], np.full(1, 450.0),
                              np.full(1, 9000.0), np.full(1, sig), iterations=6)
    V0, N00 = residual_centre_covariance(f0, x, y, clean, np.zeros(x.size, int), noise[:1])
    assert np.all(np.diag(V0[0]) < 0.01 * np.diag(N00[0]))


def test_residual_covariance_sees_a_one_sided_misfit():
    """A bright streak across one side of the edge (a texture edge): the fitted centre moves; the noise
    covariance does not know, the residual covariance grows to cover the shift."""
    rng = np.random.default_rng(2)
    c, ax, ang, sig = np.array([0.0, 0.0]), (1.0, 0.9), 0.2, 0.08
    x, y = _band(rng, c, ax, ang)
    clean = _ellipse_image(c, ax, ang, 450.0, 9000.0, sig, (x, y))
    streak = 600.0 * ((x > 0.9) & (np.abs(y) < 0.25))  # 7 % of the step on a short arc of the edge
    n = 40
    X, Y, seg = np.tile(x, n), np.tile(y, n), np.repeat(np.arange(n), x.size)
    I = _noisy_trials(rng, n, clean + streak, x)
    noise = np.tile([10.0, 1.0], (n, 1))
    c0 = np.array([_start(c, ax, ang, rng) for _ in range(n)])
    f = fit_blurred_ellipses(X, Y, I, seg, noise, c0, np.full(n, 450.0), np.full(n, 9000.0), np.full(n, sig))
    V, N0 = residual_centre_covariance(f, X, Y, I, seg, noise)
    shift = np.abs(f.centre.mean(axis=0)[0] - c[0])
    assert shift > 5 * np.sqrt(N0[:, 0, 0].mean())  # the misfit moves the centre far beyond the noise σ
    assert shift < 2.5 * np.sqrt(V[:, 0, 0].mean())  # the residual covariance covers it


def test_shading_removes_the_centre_shift_of_a_brightness_gradient():
    """A multiplicative brightness gradient (vignetting) across the edge moves the flat model's centre by
    ~2√π σ g (a + b/2)/b (module docstring); the shaded model is unbiased, and holding its shading at zero
    (without_shading) gives the flat fit itself."""
    rng = np.random.default_rng(3)
    c, ax, ang, sig = np.array([0.01, 0.0]), (1.0, 0.85), 0.4, 0.08
    x, y = _band(rng, c, ax, ang)
    g = 0.03  # relative brightness change per unit x (fit units: the radius)
    clean = _ellipse_image(c, ax, ang, 450.0, 9000.0, sig, (x, y)) * (1.0 + g * x)
    n = 30
    X, Y, seg = np.tile(x, n), np.tile(y, n), np.repeat(np.arange(n), x.size)
    I = _noisy_trials(rng, n, clean, x)
    noise = np.tile([10.0, 1.0], (n, 1))
    c0 = np.array([_start(c, ax, ang, rng) for _ in range(n)])
    args = (X, Y, I, seg, noise, c0, np.full(n, 450.0), np.full(n, 9000.0), np.full(n, sig))
    flat = fit_blurred_ellipses(*args, iterations=4)
    shaded = fit_blurred_ellipses(*args, iterations=4, shading=True)
    se = np.sqrt(shaded.centre_cov[:, 0, 0].mean() / n)
    predicted = 2 * np.sqrt(np.pi) * sig * g * (450.0 + 4500.0) / 9000.0
    assert abs(flat.centre[:, 0].mean() - c[0] - predicted) < 0.35 * predicted  # (first order in g and σ)
    assert abs(shaded.centre[:, 0].mean() - c[0]) < 4 * se
    assert np.allclose(shaded.params[:, 8].mean(), g, rtol=0.1)
    # one linearised step from the shaded solution: the flat fit to ~3 % of the shift the shading makes
    # (here, at a 9000-count step, that is ~2 σ; at the detector's noise and shifts ≪ σ)
    held = without_shading(shaded)
    assert np.all(np.linalg.norm(held.centre - flat.centre, axis=1) < 0.05 * predicted)



def test_flat_and_shaded_match_the_separate_fits_and_their_jackknifes():
    """fit_flat_and_shaded (the flat fit, the shaded model one Newton step away, both jackknifes from one grouped
    pass) against the separate fits run to convergence and residual_centre_covariance of each: the centres to a
    few hundredths of their σ, the noise covariances and the jackknifes to a few per cent, on edges with and
    without a brightness gradient."""
    rng = np.random.default_rng(7)
    c, ax, ang, sig = np.array([0.01, 0.0]), (1.0, 0.85), 0.4, 0.08
    x, y = _band(rng, c, ax, ang)
    n = 12
    X, Y, seg = np.tile(x, n), np.tile(y, n), np.repeat(np.arange(n), x.size)
    gain = np.repeat(np.where(np.arange(n) % 2 == 0, 0.0, 0.03), x.size)  # every second edge shaded
    clean = np.tile(_ellipse_image(c, ax, ang, 450.0, 9000.0, sig, (x, y)), n) * (1.0 + gain * X)
    I = clean + rng.normal(0, 1, X.size) * np.sqrt(10.0 + clean)
    noise = np.tile([10.0, 1.0], (n, 1))
    c0 = np.array([_start(c, ax, ang, rng) for _ in range(n)])
    args = (X, Y, I, seg, noise, c0, np.full(n, 450.0), np.full(n, 9000.0), np.full(n, sig))
    # the default: the flat fit is fit_blurred_ellipses' (two Gauss-Newton steps)
    flat2 = fit_blurred_ellipses(*args)
    se2 = np.sqrt(flat2.centre_cov[:, 0, 0] / np.maximum(flat2.chi2, 1.0))
    assert np.all(np.linalg.norm(fit_flat_and_shaded(*args).flat.centre - flat2.centre, axis=1) < 1e-3 * se2)
    # converged (8 steps): the shaded model one step from the flat solution is the shaded fit's
    one = fit_flat_and_shaded(*args, iterations=8)
    both = refine_shaded(one, np.ones(n, bool), X, Y, I, seg, noise)
    flat = fit_blurred_ellipses(*args, iterations=8)
    shaded = fit_blurred_ellipses(*args, iterations=8, shading=True)
    se_f = np.sqrt(flat.centre_cov[:, 0, 0] / np.maximum(flat.chi2, 1.0))
    se_s = np.sqrt(shaded.centre_cov[:, 0, 0] / np.maximum(shaded.chi2, 1.0))
    assert np.all(both.flat.ok & both.shaded.ok)
    assert np.all(np.linalg.norm(both.flat.centre - flat.centre, axis=1) < 1e-3 * se_f)
    # the gradient moves the centre by ~40 σ here (a 9000-count step); each Newton step leaves ≲ 6 % of what
    # is left (the weights follow the model): one step from the flat solution ~2.5 σ, the second ~0.15 σ
    # (at the detector's noise the shift is a few σ, so the second step leaves a few hundredths of σ)
    shift = np.linalg.norm(flat.centre - shaded.centre, axis=1)
    off1 = np.linalg.norm(one.shaded.centre - shaded.centre, axis=1)
    off2 = np.linalg.norm(both.shaded.centre - shaded.centre, axis=1)
    assert np.all(shift[1::2] > 25 * se_s[1::2])
    assert np.all(off1[1::2] < 0.08 * shift[1::2]) and np.all(off2[1::2] < 0.1 * off1[1::2])
    assert np.all(off2 < 0.25 * se_s) and np.all(off2[0::2] < 0.05 * se_s[0::2])
    np.testing.assert_allclose(both.shaded.params[:, 8], shaded.params[:, 8], atol=0.002)  # the gradient itself
    np.testing.assert_allclose(np.sqrt(both.flat.centre_cov[:, 0, 0]), se_f, rtol=0.02)
    np.testing.assert_allclose(np.sqrt(both.shaded.centre_cov[:, 0, 0]), se_s, rtol=0.02)
    np.testing.assert_allclose(both.shaded.chi2, shaded.chi2, rtol=0.01)
    V_f, _ = residual_centre_covariance(flat, X, Y, I, seg, noise)
    V_s, _ = residual_centre_covariance(shaded, X, Y, I, seg, noise)
    for V, ref in ((both.flat_residual_cov, V_f), (both.shaded_residual_cov, V_s)):
        np.testing.assert_allclose(np.sqrt(V[:, 0, 0]), np.sqrt(ref[:, 0, 0]), rtol=0.05)
        np.testing.assert_allclose(np.sqrt(V[:, 1, 1]), np.sqrt(ref[:, 1, 1]), rtol=0.05)
    with pytest.raises(ShapeError, match="iterations"):
        fit_flat_and_shaded(*args, iterations=0)
