"""Compiled per-pixel loops of the detector (numba): the pixel stage of a window and the intensity-fit system.

NumPy spends most of a tracking call on call overhead (dozens of small array
operations per window) and on temporaries (a dozen ``(N,)`` arrays per
Gauss-Newton step); these loops do the same arithmetic in one pass. They are
compiled on first use and cached on disk (numba's ``cache=True``: next to this
file, or in the user's cache directory where that is read-only), so only the
first call after an install pays the compile time (≈ 10-20 s; a uint16 frame: ≈ 11 s).

The NumPy formulation of each loop is in the tests, as the reference it must match.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_INV_SQRT_2 = 1.0 / math.sqrt(2.0)


@njit(cache=True, nogil=True, inline="always")
def _ndtr_from_exp(z, e):
    """Φ(z) given ``e = exp(-z²/2)``: Abramowitz & Stegun 7.1.26 for erf (|error| ≤ 1.5e-7, i.e. ≤ 7.5e-8
    in Φ: 2e-4 DN on a 3000 DN edge, far below the pixel noise), sharing the Gaussian's exponential."""
    t = 1.0 / (1.0 + 0.3275911 * abs(z) * _INV_SQRT_2)
    tail = 0.5 * e * t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    return 1.0 - tail if z > 0 else tail


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def blurred_edge_system(theta, x, y, intensity, na, nb, starts, counts, ok):
    """Weighted Gauss-Newton system of the blurred-ellipse fits (:mod:`.edgefit`), one pass over the pixels.

    For each fit ``s`` (pixels ``starts[s] : starts[s] + counts[s]``, skipped where not ``ok[s]``) and
    parameters ``theta[s] = (A, B, C, D, E, a, b, log σ[, u, v])``: the model ``f = (a + b Φ(z)) h``, ``z``
    the signed distance to the ellipse over σ and ``h = 1 + u x + v y`` the shading (1 with 8
    parameters), its Jacobian ``J`` (8 or 10 rows), the weights ``w = 1 / max(na + nb max(f, 0), 1e-12)``
    and the residuals ``r = I - f``. Returns ``JᵀWJ`` ``(S, P, P)``, ``JᵀWr`` ``(S, P)`` and ``rᵀWr`` ``(S,)``.
    """
    S, P = theta.shape[0], theta.shape[1]
    shade = P == 10
    H = np.zeros((S, P, P))
    g = np.zeros((S, P))
    cost = np.zeros(S)
    blk = 128  # pixels per block: the Jacobian rows of a block are formed, then summed in contiguous (SIMD) loops
    J = np.empty((P + 1, blk))  # row P: the residual
    Jw = np.empty((P + 1, blk))
    for s in range(S):
        if not ok[s]:
            continue
        A, B, C, D, E = theta[s, 0], theta[s, 1], theta[s, 2], theta[s, 3], theta[s, 4]
        a, b, sig = theta[s, 5], theta[s, 6], math.exp(theta[s, 7])
        u_ = theta[s, 8] if shade else 0.0
        v_ = theta[s, 9] if shade else 0.0
        h = np.zeros((P + 1, P + 1))
        for n0 in range(starts[s], starts[s] + counts[s], blk):
            m = min(blk, starts[s] + counts[s] - n0)
            for k in range(m):
                _blurred_row(A, B, C, D, E, a, b, sig, u_, v_, shade, n0 + k, x, y, intensity, na, nb, J, Jw, k, P)
            _add_block(h, J, Jw, m, P)
        for i in range(P):
            g[s, i] = h[P, i]
            for j in range(i + 1):
                H[s, i, j] = h[i, j]
                H[s, j, i] = h[i, j]
        cost[s] = h[P, P]
    return H, g, cost


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def blurred_edge_groups(theta, x, y, intensity, na, nb, starts, counts, ok, centre, groups):
    """:func:`blurred_edge_system` per antipodal sector pair: the sums of every fit split by group, one pass.

    Pixel ``n`` of fit ``s`` belongs to group ``k mod groups``, ``k = ⌊(φ + π) · 2 groups / 2π⌋ mod 2 groups``,
    ``φ`` its angle about ``centre[s]`` (:func:`.edgefit.sector_groups` with ``2 groups`` sectors; the same up
    to rounding on the sector boundaries). Returns
    ``JᵀWJ`` ``(S, groups, P, P)``, ``JᵀWr`` ``(S, groups, P)``, ``rᵀWr`` ``(S,)`` (all groups) and the pixel
    count of every group ``(S, groups)``. Summed over the groups, the first three are
    :func:`blurred_edge_system`'s.
    """
    S, P = theta.shape[0], theta.shape[1]
    shade = P == 10
    H = np.zeros((S, groups, P, P))
    g = np.zeros((S, groups, P))
    cost = np.zeros(S)
    npg = np.zeros((S, groups), dtype=np.int64)
    cmax = 0
    for s in range(S):
        cmax = max(cmax, counts[s])
    grp = np.empty(cmax, dtype=np.int64)
    order = np.empty(cmax, dtype=np.int64)
    pos = np.empty(groups + 1, dtype=np.int64)
    blk = 128
    J = np.empty((P + 1, blk))
    Jw = np.empty((P + 1, blk))
    # group q holds the directions -(x - c) (and their opposites) at angles [q, q + 1) π / groups: counted by
    # the boundary directions below them (cross products, no arctangent)
    bx = np.array([math.cos(j * math.pi / groups) for j in range(1, groups)])
    by = np.array([math.sin(j * math.pi / groups) for j in range(1, groups)])
    for s in range(S):
        if not ok[s]:
            continue
        n0, c = starts[s], counts[s]
        cx, cy = centre[s, 0], centre[s, 1]
        for k in range(c):  # the group of every pixel, then a counting sort by group
            ux, uy = cx - x[n0 + k], cy - y[n0 + k]
            if uy < 0.0 or (uy == 0.0 and ux < 0.0):  # the opposite direction: the same group
                ux, uy = -ux, -uy
            q = 0
            for j in range(groups - 1):
                if bx[j] * uy - by[j] * ux >= 0.0:
                    q += 1
            grp[k] = q
            npg[s, q] += 1
        pos[0] = 0
        for q in range(groups):
            pos[q + 1] = pos[q] + npg[s, q]
        for k in range(c):
            order[pos[grp[k]]] = n0 + k
            pos[grp[k]] += 1
        A, B, C, D, E = theta[s, 0], theta[s, 1], theta[s, 2], theta[s, 3], theta[s, 4]
        a, b, sig = theta[s, 5], theta[s, 6], math.exp(theta[s, 7])
        u_ = theta[s, 8] if shade else 0.0
        v_ = theta[s, 9] if shade else 0.0
        first = 0
        for q in range(groups):
            h = np.zeros((P + 1, P + 1))
            last = first + npg[s, q]
            for k0 in range(first, last, blk):
                m = min(blk, last - k0)
                for k in range(m):
                    _blurred_row(A, B, C, D, E, a, b, sig, u_, v_, shade, order[k0 + k], x, y, intensity, na, nb, J, Jw, k, P)
                _add_block(h, J, Jw, m, P)
            first = last
            for i in range(P):
                g[s, q, i] = h[P, i]
                for j in range(i + 1):
                    H[s, q, i, j] = h[i, j]
                    H[s, q, j, i] = h[i, j]
            cost[s] += h[P, P]
    return H, g, cost, npg


@njit(cache=True, nogil=True, inline="always")
def _add_block(h, J, Jw, m, P):
    """``h += Jw[:, :m] J[:, :m]ᵀ`` on the lower triangle (row/column ``P``: the residual), in
    contiguous inner loops over the block's ``m`` pixels."""
    for i in range(P + 1):
        for j in range(i + 1):
            acc = 0.0
            for k in range(m):
                acc += Jw[i, k] * J[j, k]
            h[i, j] += acc


@njit(cache=True, nogil=True, inline="always")
def _blurred_row(A, B, C, D, E, a, b, sig, u_, v_, shade, n, x, y, intensity, na, nb, J, Jw, k, P):
    """Column ``k`` of the Jacobian ``J`` (row ``P``: the residual) and of ``w J`` for pixel ``n``
    (:func:`blurred_edge_system`'s model)."""
    xn, yn = x[n], y[n]
    xx, xy2, yy = xn * xn, 2.0 * xn * yn, yn * yn
    Q = A * xx + B * xy2 + C * yy + 2.0 * D * xn + 2.0 * E * yn - 1.0
    Qx = 2.0 * (A * xn + B * yn + D)
    Qy = 2.0 * (B * xn + C * yn + E)
    g2 = Qx * Qx + Qy * Qy
    # Q(q + t n) = Q + t |∇Q| + t² κ exactly; s = the root nearest the pixel
    kap = (A * Qx * Qx + 2.0 * B * Qx * Qy + C * Qy * Qy) / max(g2, 1e-24)
    rD = math.sqrt(max(g2 - 4.0 * Q * kap, 1e-24))
    z = -2.0 * Q / ((math.sqrt(g2) + rD) * sig)
    e = math.exp(-0.5 * z * z)
    phi = e * _INV_SQRT_2PI
    Phi = _ndtr_from_exp(z, e)
    sh = 1.0 + u_ * xn + v_ * yn
    base = a + b * Phi
    f = base * sh
    w = 1.0 / max(na[n] + nb[n] * max(f, 0.0), 1e-12)
    dq = -b * phi / (rD * sig) * sh
    J[0, k] = xx * dq
    J[1, k] = xy2 * dq
    J[2, k] = yy * dq
    J[3, k] = 2.0 * xn * dq
    J[4, k] = 2.0 * yn * dq
    J[5, k] = sh
    J[6, k] = Phi * sh
    J[7, k] = -b * phi * z * sh
    if shade:
        J[8, k] = base * xn
        J[9, k] = base * yn
    J[P, k] = intensity[n] - f
    for i in range(P + 1):
        Jw[i, k] = w * J[i, k]


@njit(cache=True, nogil=True, inline="always")
def _signed_distance(A, B, C, D, E, xn, yn):
    """Signed distance (positive inside) of ``(xn, yn)`` to the ellipse ``A x² + 2B xy + C y² + 2D x + 2E y = 1``
    along the gradient, and ``rD`` (``-1/rD = ∂s/∂Q``): ``Q(q + t n) = Q + t |∇Q| + t² κ`` exactly, and ``s``
    is its root nearest the point (exact for a circle)."""
    Q = A * xn * xn + 2.0 * B * xn * yn + C * yn * yn + 2.0 * D * xn + 2.0 * E * yn - 1.0
    Qx = 2.0 * (A * xn + B * yn + D)
    Qy = 2.0 * (B * xn + C * yn + E)
    g2 = Qx * Qx + Qy * Qy
    kap = (A * Qx * Qx + 2.0 * B * Qx * Qy + C * Qy * Qy) / max(g2, 1e-24)
    rD = math.sqrt(max(g2 - 4.0 * Q * kap, 1e-24))
    return -2.0 * Q / (math.sqrt(g2) + rD), rD


@njit(cache=True, nogil=True, inline="always")
def _signed_distance_grad(A, B, C, D, E, xn, yn, ds):
    """:func:`_signed_distance` ``s`` of ``(xn, yn)`` and its exact derivatives w.r.t. ``(A, B, C, D, E)``
    (written to ``ds`` ``(5,)``). ``s = -2Q / (G + R)``, ``G = |∇Q|``, ``R = √(G² - 4Qκ)``, ``κ = N / G²``,
    ``N = ∇Qᵀ [[A, B], [B, C]] ∇Q``."""
    Q = A * xn * xn + 2.0 * B * xn * yn + C * yn * yn + 2.0 * D * xn + 2.0 * E * yn - 1.0
    Qx = 2.0 * (A * xn + B * yn + D)
    Qy = 2.0 * (B * xn + C * yn + E)
    g2 = max(Qx * Qx + Qy * Qy, 1e-24)
    N = A * Qx * Qx + 2.0 * B * Qx * Qy + C * Qy * Qy
    kap = N / g2
    G = math.sqrt(g2)
    R = math.sqrt(max(g2 - 4.0 * Q * kap, 1e-24))
    GR = G + R
    sd = -2.0 * Q / GR
    for j in range(5):
        # ∂Q, ∂Qx, ∂Qy and the explicit ∂N of parameter j
        if j == 0:
            q_, qx_, qy_, n_ = xn * xn, 2.0 * xn, 0.0, Qx * Qx
        elif j == 1:
            q_, qx_, qy_, n_ = 2.0 * xn * yn, 2.0 * yn, 2.0 * xn, 2.0 * Qx * Qy
        elif j == 2:
            q_, qx_, qy_, n_ = yn * yn, 0.0, 2.0 * yn, Qy * Qy
        elif j == 3:
            q_, qx_, qy_, n_ = 2.0 * xn, 2.0, 0.0, 0.0
        else:
            q_, qx_, qy_, n_ = 2.0 * yn, 0.0, 2.0, 0.0
        g2_ = 2.0 * (Qx * qx_ + Qy * qy_)
        n_ += 2.0 * (A * Qx * qx_ + B * (qx_ * Qy + Qx * qy_) + C * Qy * qy_)
        k_ = (n_ - kap * g2_) / g2
        r_ = (g2_ - 4.0 * (q_ * kap + Q * k_)) / (2.0 * R)
        ds[j] = -2.0 * q_ / GR + 2.0 * Q * (g2_ / (2.0 * G) + r_) / (GR * GR)
    return sd


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def textured_edge_system(theta, x, y, intensity, na, nb, starts, counts, ok, ref, n_amp, n_slope):
    """Weighted Gauss-Newton system of the outer-edge fits (:func:`.edgefit.fit_textured_edges`), one pass.

    A dark ring (level ``a``) inside an ellipse, textured metal outside it:
    ``f = a + M(q) Φ(-z) + G(φ) σ φ_N(z)``, ``z = s / σ`` the signed distance (positive inside) to the
    ellipse over the blur, the metal ``M = Σ_k β_k F_k(φ) + t G(φ)`` with its radial slope
    ``G = Σ_j γ_j F_j(φ)``: ``F = (1, cos φ, sin φ, cos 2φ, sin 2φ, …)`` of the pixel's angle ``φ``
    about the centre of the reference ellipse ``ref[s]`` and ``t`` its distance outside that ellipse
    (both fixed: the metal is the image's, whatever the edge does), ``n_amp`` terms for the metal's
    level and ``n_slope`` for its slope. The last term is the blur of the slope: a Gaussian of width
    σ over a step onto ``M + G t'`` gives ``M Φ(-z) + G σ φ_N(z)`` (``φ_N`` the normal density);
    without it a slope ``G`` moves the edge by ``σ² G / M``. Parameters per fit:
    ``theta[s] = (A, B, C, D, E, a, β (n_amp), γ (n_slope), log σ)``; ``n_amp``, ``n_slope`` odd. Weights
    ``1 / max(na + nb max(f, 0), 1e-12)``. Returns ``JᵀWJ`` ``(S, P, P)``, ``JᵀWr`` ``(S, P)`` and
    ``rᵀWr`` ``(S,)``, ``P = 7 + n_amp + n_slope``.
    """
    S = theta.shape[0]
    P = 7 + n_amp + n_slope
    nF = max(n_amp, n_slope)
    H = np.zeros((S, P, P))
    g = np.zeros((S, P))
    cost = np.zeros(S)
    blk = 128
    J = np.empty((P + 1, blk))  # row P: the residual
    Jw = np.empty((P + 1, blk))
    F = np.empty(nF)
    ds = np.empty(5)
    for s in range(S):
        if not ok[s]:
            continue
        A, B, C, D, E = theta[s, 0], theta[s, 1], theta[s, 2], theta[s, 3], theta[s, 4]
        a, sig = theta[s, 5], math.exp(theta[s, P - 1])
        A0, B0, C0, D0, E0 = ref[s, 0], ref[s, 1], ref[s, 2], ref[s, 3], ref[s, 4]
        det = A0 * C0 - B0 * B0
        cx, cy = (-C0 * D0 + B0 * E0) / det, (B0 * D0 - A0 * E0) / det
        h = np.zeros((P + 1, P + 1))
        for n0 in range(starts[s], starts[s] + counts[s], blk):
            m = min(blk, starts[s] + counts[s] - n0)
            for k in range(m):
                n = n0 + k
                xn, yn = x[n], y[n]
                sd = _signed_distance_grad(A, B, C, D, E, xn, yn, ds)
                t = -_signed_distance(A0, B0, C0, D0, E0, xn, yn)[0]
                z = sd / sig
                e = math.exp(-0.5 * z * z)
                phi = e * _INV_SQRT_2PI
                Pc = 1.0 - _ndtr_from_exp(z, e)  # Φ(-z): 0 in the ring, 1 on the metal
                # the angular basis by the recurrence of cos kφ, sin kφ
                ux, uy = xn - cx, yn - cy
                rr = math.sqrt(ux * ux + uy * uy)
                c1, s1 = (ux / rr, uy / rr) if rr > 0 else (1.0, 0.0)
                F[0] = 1.0
                ck, sk = 1.0, 0.0
                for q in range(1, (nF + 1) // 2):
                    ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
                    F[2 * q - 1] = ck
                    F[2 * q] = sk
                metal = 0.0
                for q in range(n_amp):
                    metal += theta[s, 6 + q] * F[q]
                slope = 0.0
                for q in range(n_slope):
                    slope += theta[s, 6 + n_amp + q] * F[q]
                metal += slope * t
                sp = sig * phi
                f = a + metal * Pc + slope * sp
                w = 1.0 / max(na[n] + nb[n] * max(f, 0.0), 1e-12)
                dfs = -metal * phi / sig - slope * z * phi  # ∂f/∂s
                for q in range(5):
                    J[q, k] = dfs * ds[q]
                J[5, k] = 1.0
                for q in range(n_amp):
                    J[6 + q, k] = F[q] * Pc
                for q in range(n_slope):
                    J[6 + n_amp + q, k] = F[q] * (t * Pc + sp)
                J[P - 1, k] = metal * phi * z + slope * sp * (1.0 + z * z)
                J[P, k] = intensity[n] - f
                for i in range(P + 1):
                    Jw[i, k] = w * J[i, k]
            _add_block(h, J, Jw, m, P)
        for i in range(P):
            g[s, i] = h[P, i]
            for j in range(i + 1):
                H[s, i, j] = h[i, j]
                H[s, j, i] = h[i, j]
        cost[s] = h[P, P]
    return H, g, cost


_STAT_SAMPLES = 2048  # at most this many values per region statistic (an even subset; all for markers up to ~40 px)


@njit(cache=True, nogil=True)
def _even(v, n):
    """The first ``n`` values of ``v``, or an even subset of at most ``_STAT_SAMPLES`` of them."""
    return v[:n:-(-n // _STAT_SAMPLES)] if n > _STAT_SAMPLES else v[:n]


@njit(cache=True, nogil=True)
def _select(a, k):
    """Rearrange ``a`` (in place) so that ``a[k]`` is its k-th smallest value, smaller ones before it; returns it."""
    lo, hi = 0, a.size - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@njit(cache=True, nogil=True)
def _quantile(v, p):
    """``np.percentile(v, 100 p)`` (linear interpolation) of a copy of ``v``; NaN if empty."""
    n = v.size
    if n == 0:
        return np.nan
    a = v.astype(np.float64)
    pos = p * (n - 1)
    lo = int(math.floor(pos))
    x_lo = _select(a, lo)
    if lo + 1 >= n:
        return x_lo
    x_hi = a[lo + 1:].min()  # after the selection, everything past lo is >= a[lo]
    return x_lo + (x_hi - x_lo) * (pos - lo)


@njit(cache=True, nogil=True)
def _median(v):
    return _quantile(v, 0.5)


@njit(cache=True, nogil=True)
def _region_var(lap_vals, gain):
    """Immerkær's noise variance of a region from its Laplacian-difference values (NaN below 8 values)."""
    if lap_vals.size < 8:  # (the Laplacian of a constant-level region: pure noise)
        return np.nan
    m = _median(lap_vals)
    return (1.4826 * _median(np.abs(lap_vals - m))) ** 2 / gain


@njit(cache=True, nogil=True, inline="always")
def _nbhd(src, R, C):
    """The 3×3 neighbourhood of ``src[R, C]`` as float32 (row-major), replicated beyond the array's border."""
    H, W = src.shape
    if 0 < R < H - 1 and 0 < C < W - 1:
        return (np.float32(src[R - 1, C - 1]), np.float32(src[R - 1, C]), np.float32(src[R - 1, C + 1]),
                np.float32(src[R, C - 1]), np.float32(src[R, C]), np.float32(src[R, C + 1]),
                np.float32(src[R + 1, C - 1]), np.float32(src[R + 1, C]), np.float32(src[R + 1, C + 1]))
    r0, r1, r2 = max(R - 1, 0), min(max(R, 0), H - 1), min(R + 1, H - 1)
    c0, c1, c2 = max(C - 1, 0), min(max(C, 0), W - 1), min(C + 1, W - 1)
    return (np.float32(src[r0, c0]), np.float32(src[r0, c1]), np.float32(src[r0, c2]),
            np.float32(src[r1, c0]), np.float32(src[r1, c1]), np.float32(src[r1, c2]),
            np.float32(src[r2, c0]), np.float32(src[r2, c1]), np.float32(src[r2, c2]))


@njit(cache=True, nogil=True, inline="always")
def _scharr(src, R, C):
    """Scharr gradient ``(∂/∂col, ∂/∂row) / 32`` at ``src[R, C]`` (cv2.Scharr with ``scale = 1/32``)."""
    a, b, c, d, _, f, g, h, i = _nbhd(src, R, C)
    k3, k10, k32 = np.float32(3.0), np.float32(10.0), np.float32(1.0 / 32.0)
    gx = (k3 * (c - a) + k10 * (f - d) + k3 * (i - g)) * k32
    gy = (k3 * (g - a) + k10 * (h - b) + k3 * (i - c)) * k32
    return gx, gy


@njit(cache=True, nogil=True, inline="always")
def _laplace(src, R, C):
    """Immerkær's Laplacian difference ``[[1, -2, 1], [-2, 4, -2], [1, -2, 1]]`` at ``src[R, C]``."""
    a, b, c, d, e, f, g, h, i = _nbhd(src, R, C)
    two = np.float32(2.0)
    return (a - two * b + c) - two * (d - two * e + f) + (g - two * h + i)


@njit(cache=True, nogil=True)
def window_stage(src, r0, c0, h, w, dx, dy, ellipse, thresholds, extent, step, phase, k, r_in_px, scale, gain, outer, band,
                 band_sigmas, band_pad):
    """Region levels, edge pixels, noise model and intensity-fit band of one window, in two passes.

    The window is ``src[r0 : r0 + h, c0 : c0 + w]`` (the image itself, or a pyramid reduction of the
    window with ``r0 = c0 = 0``); gradients (Scharr) and the Laplacian difference are computed where
    needed, from the neighbours in ``src`` (replicated at its border). ``dx`` ``(w,)``, ``dy`` ``(h,)``
    float32: pixel offsets from the coarse centre (full-resolution px); ``ellipse`` float32
    ``(cos θ / a, sin θ / a, -sin θ / b, cos θ / b)`` of the coarse inner ellipse (``rho² = 1`` on it);
    ``thresholds`` float32 on ``rho²``: dot below [0], ring between [1] and [2], background above [3],
    inner edge between [4] and [5] (= the ring's middle) with inward gradients, outer edge between [5]
    and [6] with outward ones. ``extent`` ``(2,)``: every region but the background lies within
    ``|dx| <= extent[0]``, ``|dy| <= extent[1]``. ``step``, ``phase`` ``(2,)``: only the rows ``phase[0] + step i`` and the
    columns ``phase[1] + step j`` are used (``step`` 1: all); the background takes every 2nd of them. Region statistics (medians, the gradient percentile) use at
    most ``_STAT_SAMPLES`` values each, an even subset.

    Returns ``(status, values, inner, inner_g, outer, outer_g, band, band_v)``: status 0 (ok) or 1 (no
    usable edge: reject as ``"fit"``); ``values`` = ``(dot, ring, background, spread px, noise a, noise
    b)``; flat window indices (row-major) of the inner edge lines with their gradients ``(n, 2)``
    float32, the same for the outer edge (empty unless ``outer``), and of the band with its pixel values
    (empty unless ``band``).
    """
    e0, e1, e2, e3 = ellipse[0], ellipse[1], ellipse[2], ellipse[3]
    t_dot, t_r0, t_r1, t_bg, t_in0, t_mid, t_out = (thresholds[0], thresholds[1], thresholds[2], thresholds[3],
                                                     thresholds[4], thresholds[5], thresholds[6])
    nlat = ((h + step - 1) // step) * ((w + step - 1) // step)
    dot_v = np.empty(nlat, np.float32)
    dot_l = np.empty(nlat, np.float32)
    ring_v = np.empty(nlat, np.float32)
    ring_l = np.empty(nlat, np.float32)
    bg_v = np.empty(nlat, np.float32)
    in_i = np.empty(nlat, np.int64)
    in_g = np.empty((nlat, 3), np.float32)  # gx, gy, |g|²
    out_i = np.empty(nlat if outer else 0, np.int64)
    out_g = np.empty((nlat if outer else 0, 3), np.float32)
    nd = nr = nbg = ni = no = 0
    for i in range(0, (h - phase[0] + step - 1) // step):
        r = phase[0] + i * step
        y = dy[r]
        row_in = abs(y) <= extent[1]
        if not row_in and i % 2:
            continue
        for j in range(0, (w - phase[1] + step - 1) // step):
            c = phase[1] + j * step
            x = dx[c]
            if not (row_in and abs(x) <= extent[0]) and (i % 2 or j % 2):
                continue  # beyond every region but the background, which takes every 2nd row and column
            pp = x * e0 + y * e1
            qq = x * e2 + y * e3
            q = pp * pp + qq * qq
            R, C = r0 + r, c0 + c
            if q < t_dot:
                dot_v[nd] = np.float32(src[R, C])
                dot_l[nd] = _laplace(src, R, C)
                nd += 1
            elif q > t_r0 and q < t_r1:
                ring_v[nr] = np.float32(src[R, C])
                ring_l[nr] = _laplace(src, R, C)
                nr += 1
            elif q > t_bg and i % 2 == 0 and j % 2 == 0:
                bg_v[nbg] = np.float32(src[R, C])
                nbg += 1
            if q > t_in0 and q < t_out and (q < t_mid or outer):
                ux, uy = _scharr(src, R, C)
                radial = x * ux + y * uy
                if q < t_mid:
                    if radial < 0:
                        in_i[ni] = r * w + c
                        in_g[ni, 0], in_g[ni, 1], in_g[ni, 2] = ux, uy, ux * ux + uy * uy
                        ni += 1
                elif q > t_mid and radial > 0:
                    out_i[no] = r * w + c
                    out_g[no, 0], out_g[no, 1], out_g[no, 2] = ux, uy, ux * ux + uy * uy
                    no += 1
    values = np.full(6, np.nan)
    e_i, e_g = np.empty(0, np.int64), np.empty((0, 2), np.float32)
    e_v = np.empty(0, np.float64)
    dot, ring, bg = _median(_even(dot_v, nd)), _median(_even(ring_v, nr)), _median(_even(bg_v, nbg))
    values[0], values[1], values[2] = dot, ring, bg
    if not (np.isfinite(dot) and np.isfinite(ring) and dot > ring and bg > ring):
        return 1, values, e_i, e_g, e_i, e_g, e_i, e_v
    gpk_in = math.sqrt(_quantile(_even(in_g[:, 2], ni), 0.99)) if ni > 10 else 0.0
    gpk_out = 1.0
    if outer:
        gpk_out = math.sqrt(_quantile(_even(out_g[:, 2], no), 0.99)) if no > 10 else 0.0
    if gpk_in <= 0 or gpk_out <= 0:
        return 1, values, e_i, e_g, e_i, e_g, e_i, e_v
    spread = scale * (dot - ring) / gpk_in  # step / peak gradient, full-resolution px
    if scale > 1:  # less the pyramid's Gaussian (σ² = (s² - 1)/3 px²), in quadrature
        spread = math.sqrt(max(spread * spread - 2.0 * math.pi * (scale * scale - 1) / 3.0, 0.0))
    values[3] = spread
    # edge lines: gradients above 5 % of the edge's peak (drops pure-noise pixels symmetrically about the edge)
    inner, inner_g = _above(in_i, in_g, ni, (0.05 * gpk_in) ** 2)
    outer_idx, outer_g = e_i, e_g
    if outer:
        outer_idx, outer_g = _above(out_i, out_g, no, (0.05 * gpk_out) ** 2)
    if inner.size < 6 or (outer and outer_idx.size < 6):
        return 1, values, e_i, e_g, e_i, e_g, e_i, e_v
    # noise model a + b I from the dot's and the ring's Laplacian (shot noise: linear in the signal)
    v_dot, v_ring = _region_var(_even(dot_l, nd), gain), _region_var(_even(ring_l, nr), gain)
    if not np.isfinite(v_dot):
        v_dot = v_ring
    if not np.isfinite(v_ring):
        v_ring = v_dot
    if not np.isfinite(v_dot):
        v_dot = v_ring = 1.0 / 12.0
    nb = max((v_dot - v_ring) / max(dot - ring, 1e-6), 0.0)
    values[4], values[5] = max(v_ring - nb * ring, 1.0 / 12.0), nb
    band_idx, band_v = e_i, e_v
    if band:
        hw = (band_sigmas * spread / math.sqrt(2.0 * math.pi) + band_pad) / r_in_px
        lo, hi = max(0.35, 1.0 - hw), min(0.5 * (1.0 + k), 1.0 + hw)
        band_idx, band_v = annulus_pixels(src, r0, c0, h, w, dx, dy, ellipse, lo, hi, extent, step, phase)
    return 0, values, inner, inner_g, outer_idx, outer_g, band_idx, band_v


@njit(cache=True, nogil=True)
def annulus_pixels(src, r0, c0, h, w, dx, dy, ellipse, lo, hi, extent, step, phase):
    """Flat window indices (row-major) and values of the lattice pixels with ``lo < rho < hi`` inside ``extent``
    (arguments as :func:`window_stage`; ``rho`` the normalised radius w.r.t. its coarse inner ellipse)."""
    e0, e1, e2, e3 = ellipse[0], ellipse[1], ellipse[2], ellipse[3]
    lo2, hi2 = np.float32(lo * lo), np.float32(hi * hi)
    nlat = ((h + step - 1) // step) * ((w + step - 1) // step)
    idx = np.empty(nlat, np.int64)
    val = np.empty(nlat, np.float64)
    m = 0
    for r in range(phase[0], h, step):
        y = dy[r]
        if abs(y) > extent[1]:
            continue
        for c in range(phase[1], w, step):
            x = dx[c]
            if abs(x) > extent[0]:
                continue
            pp = x * e0 + y * e1
            qq = x * e2 + y * e3
            q = pp * pp + qq * qq
            if q > lo2 and q < hi2:
                idx[m] = r * w + c
                val[m] = src[r0 + r, c0 + c]
                m += 1
    return idx[:m].copy(), val[:m].copy()


@njit(cache=True, nogil=True)
def _above(idx, g, n, lim):
    """The first ``n`` pixels whose squared gradient ``g[:, 2]`` exceeds ``lim`` -> (indices, ``(m, 2)`` gradients)."""
    m = 0
    for j in range(n):
        if g[j, 2] > lim:
            m += 1
    out_i = np.empty(m, np.int64)
    out_g = np.empty((m, 2), np.float32)
    m = 0
    for j in range(n):
        if g[j, 2] > lim:
            out_i[m] = idx[j]
            out_g[m, 0], out_g[m, 1] = g[j, 0], g[j, 1]
            m += 1
    return out_i, out_g


@njit(cache=True, nogil=True)
def fit_points(idx, w, du_cols, dv_rows, poly):
    """Rows, columns and fit coordinates of flat window indices ``idx`` (row-major, ``w`` columns).

    ``du_cols`` ``(w,)``, ``dv_rows`` ``(h,)``: the pixels' offsets from the window centre (px);
    ``poly`` ``(2, 5)``: ``q_i = poly[i] · (du, dv, du², du dv, dv²)`` (the lens patch of the window).
    """
    n = idx.size
    rows, cols = np.empty(n, np.int64), np.empty(n, np.int64)
    qx, qy = np.empty(n), np.empty(n)
    for m in range(n):
        r, c = idx[m] // w, idx[m] % w
        rows[m], cols[m] = r, c
        du, dv = du_cols[c], dv_rows[r]
        uu, uv, vv = du * du, du * dv, dv * dv
        qx[m] = poly[0, 0] * du + poly[0, 1] * dv + poly[0, 2] * uu + poly[0, 3] * uv + poly[0, 4] * vv
        qy[m] = poly[1, 0] * du + poly[1, 1] * dv + poly[1, 2] * uu + poly[1, 3] * uv + poly[1, 4] * vv
    return rows, cols, qx, qy


@njit(cache=True, nogil=True, inline="always")
def _cholesky_solve(M, rhs, L, n):
    """Solve ``M[:n, :n] x = rhs[:n]`` (symmetric positive definite) in place in ``rhs`` by Cholesky, with ``L``
    ``(≥ n, ≥ n)`` as workspace. Returns False (``rhs`` undefined) where ``M`` is not positive definite."""
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            v = M[i, j]
            for k in range(j):
                v -= L[i, k] * L[j, k]
            L[i, j] = v / L[j, j]
    for i in range(n):
        v = rhs[i]
        for k in range(i):
            v -= L[i, k] * rhs[k]
        rhs[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = rhs[i]
        for k in range(i + 1, n):
            v -= L[k, i] * rhs[k]
        rhs[i] = v / L[i, i]
    return True


@njit(cache=True, nogil=True, inline="always")
def _conic_centre(t, Jc):
    """Centre ``(cx, cy)`` of the point conic ``t[:5] = (A, B, C, D, E)`` and its Jacobian ``Jc`` ``(2, 5)``
    (:func:`.edgefit._centres`); ``ok`` False where ``[[A, B], [B, C]]`` is singular."""
    A, B, C, D, E = t[0], t[1], t[2], t[3], t[4]
    det = A * C - B * B
    if abs(det) <= 1e-300:
        return 0.0, 0.0, False
    i00, i01, i11 = C / det, -B / det, A / det
    cx = -(i00 * D + i01 * E)
    cy = -(i01 * D + i11 * E)
    # c = -M⁻¹ d: dc/dθ = -M⁻¹ (∂M/∂θ c + ∂d/∂θ)
    Jc[0, 0], Jc[1, 0] = -(i00 * cx), -(i01 * cx)
    Jc[0, 1], Jc[1, 1] = -(i00 * cy + i01 * cx), -(i01 * cy + i11 * cx)
    Jc[0, 2], Jc[1, 2] = -(i01 * cy), -(i11 * cy)
    Jc[0, 3], Jc[1, 3] = -i00, -i01
    Jc[0, 4], Jc[1, 4] = -i01, -i11
    return cx, cy, True


@njit(cache=True, nogil=True)
def shading_models(Hg, gg, counts, ok_fit, theta):
    """The flat and the shaded blurred-ellipse model of every fit from the group sums of the shaded model's system
    at the flat solution (:func:`blurred_edge_groups`, shading zero): the shaded model one Newton step away,
    both centres, their noise covariances and the sector-pair jackknife of each (:func:`.edgefit.fit_flat_and_shaded`).

    ``Hg`` ``(S, G, 10, 10)``, ``gg`` ``(S, G, 10)``, ``counts`` ``(S, G)`` (pixels per group), ``ok_fit`` ``(S,)``, ``theta`` ``(S, 10)`` (the flat solution,
    shading zero). Returns ``step`` ``(S, 10)`` (shaded = theta + step), ``centre`` ``(S, 2, 2)`` ([flat, shaded]),
    ``noise`` and ``jack`` ``(S, 2, 2, 2)`` ([model] covariances), ``gstep`` ``(S,)`` (``gᵀ step``: the χ² the step
    removes) and ``ok`` ``(S, 2)``. The ridge ``1e-12 diag H`` as in :func:`.edgefit.residual_centre_covariance`.
    """
    S, G, P = Hg.shape[0], Hg.shape[1], Hg.shape[2]
    step = np.zeros((S, P))
    centre = np.zeros((S, 2, 2))
    noise = np.full((S, 2, 2, 2), np.inf)
    jack = np.full((S, 2, 2, 2), np.inf)
    gstep = np.zeros(S)
    ok = np.zeros((S, 2), dtype=np.bool_)
    H = np.empty((P, P))
    Ho = np.empty((P, P))
    L = np.empty((P, P))
    r = np.empty(P)
    g = np.empty(P)
    Jc = np.empty((2, 5))
    th = np.empty(P)
    dlt = np.empty((G, 2))
    used = np.empty(G, dtype=np.bool_)
    for s in range(S):
        if not ok_fit[s]:
            continue
        for i in range(P):
            g[i] = 0.0
            for j in range(P):
                H[i, j] = 0.0
        for q in range(G):
            for i in range(P):
                g[i] += gg[s, q, i]
                for j in range(P):
                    H[i, j] += Hg[s, q, i, j]
        finite = True
        for i in range(P):
            if not math.isfinite(g[i]):
                finite = False
            for j in range(P):
                if not math.isfinite(H[i, j]):
                    finite = False
        if not finite:
            continue
        # the shaded model: one Newton step from the flat solution
        for i in range(P):
            r[i] = g[i]
            for j in range(P):
                Ho[i, j] = H[i, j]
            Ho[i, i] += 1e-12 * H[i, i]
        if not _cholesky_solve(Ho, r, L, P):
            continue
        gs = 0.0
        for i in range(P):
            step[s, i] = r[i]
            gs += g[i] * r[i]
        gstep[s] = gs
        for m in range(2):  # 0: flat (first 8 parameters, at theta), 1: shaded (all 10, at theta + step)
            n = 8 if m == 0 else P
            for i in range(P):
                th[i] = theta[s, i] + (step[s, i] if m == 1 else 0.0)
            cx, cy, okc = _conic_centre(th, Jc)
            if not okc or (m == 1 and not (th[0] > 0.0 and th[0] * th[2] - th[1] * th[1] > 0.0)):
                continue
            centre[s, m, 0], centre[s, m, 1] = cx, cy
            # noise covariance J_c H⁻¹ J_cᵀ: solve H X = J_cᵀ (two right-hand sides)
            good = True
            for a in range(2):
                for i in range(n):
                    r[i] = Jc[a, i] if i < 5 else 0.0
                    for j in range(n):
                        Ho[i, j] = H[i, j]
                if not _cholesky_solve(Ho, r, L, n):
                    good = False
                    break
                for b in range(2):
                    v = 0.0
                    for i in range(5):
                        v += Jc[b, i] * r[i]
                    noise[s, m, a, b] = v
            if not good:
                noise[s, m, :, :] = np.inf
                continue
            # the jackknife: leaving group q out moves the parameters by (H - H_q)⁻¹ s_q
            cnt = 0
            for q in range(G):
                dlt[q, 0] = dlt[q, 1] = 0.0
                used[q] = counts[s, q] > 0
                if not used[q]:
                    continue
                for i in range(n):
                    v = gg[s, q, i]
                    if m == 1:  # the linearised scores of the shaded solution, s_q - H_q step
                        for j in range(P):
                            v -= Hg[s, q, i, j] * step[s, j]
                    r[i] = v
                    for j in range(n):
                        Ho[i, j] = H[i, j] - Hg[s, q, i, j]
                    Ho[i, i] += 1e-12 * H[i, i]
                if not _cholesky_solve(Ho, r, L, n):
                    used[q] = False
                    continue
                for a in range(2):
                    v = 0.0
                    for i in range(5):
                        v += Jc[a, i] * r[i]
                    dlt[q, a] = v
                cnt += 1
            m0 = m1 = 0.0
            for q in range(G):
                if used[q]:
                    m0 += dlt[q, 0]
                    m1 += dlt[q, 1]
            m0 /= max(cnt, 1)
            m1 /= max(cnt, 1)
            v00 = v01 = v11 = 0.0
            for q in range(G):
                if used[q]:
                    d0, d1 = dlt[q, 0] - m0, dlt[q, 1] - m1
                    v00 += d0 * d0
                    v01 += d0 * d1
                    v11 += d1 * d1
            f = (cnt - 1) / max(cnt, 1)
            jack[s, m, 0, 0], jack[s, m, 0, 1], jack[s, m, 1, 0], jack[s, m, 1, 1] = f * v00, f * v01, f * v01, f * v11
            ok[s, m] = True
    return step, centre, noise, jack, gstep, ok
