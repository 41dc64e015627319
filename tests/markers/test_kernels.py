"""The compiled pixel stage against a NumPy/OpenCV formulation of the same regions, levels and noise model."""

import math

import cv2
import numpy as np
import pytest

from finepose.markers._kernels import _quantile, fit_points, window_stage
from finepose.markers.render import render_frame

from ._scenes import OPTICS, crop_camera, markers_at

_LAPLACE_N = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]], np.float32)


def _even(v, cap=2048):
    """The statistics' sample: all values, or an even subset of at most ``cap``."""
    v = v.astype(np.float64)
    return v[:: -(-v.size // cap)] if v.size > cap else v


def _reference(win, dx, dy, ell, thr, extent, step, phase, k, r_in, band_sigmas=2.0, band_pad=1.5):
    """NumPy/OpenCV reference of :func:`window_stage` (scale 1, with outer edge and band)."""
    gx = cv2.Scharr(win, cv2.CV_32F, 1, 0, scale=1.0 / 32.0)
    gy = cv2.Scharr(win, cv2.CV_32F, 0, 1, scale=1.0 / 32.0)
    lap = cv2.filter2D(win, cv2.CV_32F, _LAPLACE_N, borderType=cv2.BORDER_REPLICATE)
    X, Y = dx[None, :], dy[:, None]
    pp, qq = X * ell[0] + Y * ell[1], X * ell[2] + Y * ell[3]
    rho2 = pp * pp + qq * qq
    h, w = win.shape
    lat = np.zeros((h, w), bool)
    lat[phase[0]::step, phase[1]::step] = True
    bg_lat = np.zeros((h, w), bool)
    bg_lat[phase[0]:: 2 * step, phase[1]:: 2 * step] = True
    radial, gm2 = X * gx + Y * gy, gx * gx + gy * gy
    dot_m, ring_m = lat & (rho2 < thr[0]), lat & (rho2 > thr[1]) & (rho2 < thr[2])
    bg_m = bg_lat & (rho2 > thr[3])
    g_in = lat & (rho2 > thr[4]) & (rho2 < thr[5]) & (radial < 0)
    g_out = lat & (rho2 > thr[5]) & (rho2 < thr[6]) & (radial > 0)
    dot, ring, bg = (float(np.median(_even(win[m]))) for m in (dot_m, ring_m, bg_m))
    gpk_in, gpk_out = (math.sqrt(np.percentile(_even(gm2[m]), 99)) for m in (g_in, g_out))
    sel_in = np.flatnonzero((g_in & (gm2 > (0.05 * gpk_in) ** 2)).ravel())
    sel_out = np.flatnonzero((g_out & (gm2 > (0.05 * gpk_out) ** 2)).ravel())

    def region_var(m):
        v = _even(lap[m])
        return (1.4826 * np.median(np.abs(v - np.median(v)))) ** 2 / 36.0

    v_dot, v_ring = region_var(dot_m), region_var(ring_m)
    nb = max((v_dot - v_ring) / (dot - ring), 0.0)
    na = max(v_ring - nb * ring, 1.0 / 12.0)
    spread = (dot - ring) / gpk_in
    hw = (band_sigmas * spread / math.sqrt(2 * math.pi) + band_pad) / r_in
    lo, hi = max(0.35, 1 - hw), min(0.5 * (1 + k), 1 + hw)
    band = np.flatnonzero((lat & (rho2 > np.float32(lo * lo)) & (rho2 < np.float32(hi * hi))).ravel())
    return (dot, ring, bg, spread, na, nb), sel_in, sel_out, band, gx, gy


@pytest.mark.parametrize("step", [1, 2, 3])
@pytest.mark.parametrize("outer", [True, False])
def test_window_stage_matches_the_numpy_formulation(step, outer):
    intr = crop_camera(size=200)
    P, n, D = markers_at(intr, [[100.3, 99.6]], 40.0, 35.0, dz=0.02, rng=3)
    img = render_frame(intr, P, n, D, rng=4, optics=OPTICS).image
    assert img.dtype == np.uint16
    c0 = np.array([100.3, 99.6])  # a coarse centre, axes and angle as the candidate search gives them
    a_in, k, ang = np.array([20.0, 17.0]), 2.0, 0.4
    x0, y0, size = 40, 39, 121  # the window, well inside the image
    win = img[y0:y0 + size, x0:x0 + size].astype(np.float32)
    dx = (x0 + np.arange(size) - c0[0]).astype(np.float32)
    dy = (y0 + np.arange(size) - c0[1]).astype(np.float32)
    co, si = math.cos(ang), math.sin(ang)
    ell = np.array([co / a_in[0], si / a_in[0], -si / a_in[1], co / a_in[1]], np.float32)
    r_in = math.sqrt(a_in[0] * a_in[1])
    thr = np.array([0.36, 1.3**2, 1.7**2, 2.5**2, 0.35**2, 1.5**2, (2.75 + 2 / r_in) ** 2], np.float32)
    # the detector's box: the regions' bounding box (the reference, which uses no box, checks that it holds them)
    sq, a2, b2 = math.sqrt(float(thr[6] if outer else max(thr[2], thr[5]))), a_in[0] ** 2, a_in[1] ** 2
    extent = np.array([sq * math.sqrt(a2 * co * co + b2 * si * si) + 1.0, sq * math.sqrt(a2 * si * si + b2 * co * co) + 1.0])
    assert extent.min() < np.abs(dx).max() - 3  # the box is smaller than the window
    phase = np.array([1, 2]) % step
    status, values, inner, g_in, outer_idx, g_out, band, band_v = window_stage(
        img, y0, x0, size, size, dx, dy, ell, thr, extent, step, phase, k, r_in, 1, 36.0, outer, True, 2.0, 1.5)
    assert status == 0
    ref, sel_in, sel_out, ref_band, gx, gy = _reference(win, dx, dy, ell, thr, extent, step, phase, k, r_in)
    np.testing.assert_array_equal(inner, sel_in)
    if outer:
        np.testing.assert_array_equal(outer_idx, sel_out)
        np.testing.assert_array_equal(g_out, np.c_[gx.ravel()[outer_idx], gy.ravel()[outer_idx]])
    else:
        assert outer_idx.size == 0
    np.testing.assert_array_equal(band, ref_band)
    assert inner.size > 400 // step**2 and sel_out.size > 400 // step**2 and band.size > 600 // step**2
    np.testing.assert_array_equal(g_in, np.c_[gx.ravel()[inner], gy.ravel()[inner]])  # integer image: exact
    np.testing.assert_array_equal(band_v, win.ravel()[band])
    np.testing.assert_allclose(values, ref, rtol=1e-6)


def test_window_stage_rejects_a_window_without_contrast():
    img = np.full((60, 60), 1000, np.uint16)
    d = (np.arange(60) - 30.0).astype(np.float32)
    thr = np.array([0.36, 1.69, 2.89, 6.25, 0.1225, 2.25, 7.6], np.float32)
    out = window_stage(img, 0, 0, 60, 60, d, d, np.array([0.1, 0, 0, 0.1], np.float32), thr, np.full(2, 40.0), 1,
                       np.zeros(2, np.int64),
                       2.0, 10.0, 1, 36.0, True, True, 2.0, 1.5)
    assert out[0] == 1 and out[2].size == 0


def test_quantiles_match_numpy():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 10, 11, 999, 2048):
        v = rng.normal(size=n).astype(np.float32)
        v[::3] = v[0]  # ties
        for p in (0.0, 0.5, 0.99, 1.0):
            assert _quantile(v, p) == pytest.approx(np.percentile(v.astype(np.float64), 100 * p), abs=1e-12)
    assert np.isnan(_quantile(np.zeros(0, np.float32), 0.5))


def test_fit_points_is_the_lens_polynomial():
    rng = np.random.default_rng(1)
    w, h = 7, 5
    du, dv = rng.normal(size=w), rng.normal(size=h)
    poly = rng.normal(size=(2, 5))
    idx = np.array([0, 3, 9, 34, 12])
    rows, cols, qx, qy = fit_points(idx, w, du, dv, poly)
    np.testing.assert_array_equal(rows * w + cols, idx)
    m = np.stack([du[cols], dv[rows], du[cols] ** 2, du[cols] * dv[rows], dv[rows] ** 2])
    np.testing.assert_allclose(np.c_[qx, qy], (poly @ m).T, rtol=1e-14)
