"""Conics for circle-marker centres: ellipse <-> conic matrix, dual-conic fit from gradients, pencil pole.

A point conic is a symmetric ``(3, 3)`` matrix ``C`` with ``xᵀ C x = 0`` for the
homogeneous points ``x = (u, v, 1)`` on it; its dual ``C* = C⁻¹`` holds the
tangent lines, ``lᵀ C* l = 0``. The centre of an ellipse is the pole of the line
at infinity, ``C⁻¹ (0, 0, 1)ᵀ`` (Hartley & Zisserman 2004, section 2.2.3 and
Result 2.13; ``C' = H⁻ᵀ C H⁻¹`` under a homography ``H``, Eq. (2.6)).

Perspective bias of circle centres. A circle's image is an ellipse whose centre
is *not* the image of the circle's centre. Two concentric circles of radii
``r1 < r2`` have, in the plane's own coordinates, ``C1 = diag(1, 1, -r1²)`` and
``C2 = diag(1, 1, -r2²)``; ``C1 - C2 = diag(0, 0, r2² - r1²)`` is the line at
infinity counted twice, and the centre ``(0, 0, 1)`` is the eigenvector of the
*simple* eigenvalue of ``C2⁻¹ C1 = diag(1, 1, r1²/r2²)``. Both statements are
invariant under the homography that maps the plane to the image: the image of
the true centre is the generalised eigenvector ``C1 x = μ C2 x`` of the simple
eigenvalue, i.e. the pole (w.r.t. either conic) of the vanishing line of the
plane, which is the rank-one member of the pencil ``C1 - λ C2`` (Kim et al. 2005,
"Geometric and algebraic constraints of projected concentric circles and their
applications to camera calibration", IEEE PAMI 27(4), Eq. (7)-(10)).

Dual-conic fit (Ouellet & Hébert 2009, "Precise ellipse estimation without contour
point extraction", Machine Vision and Applications 21, Eq. (5)-(9)): every pixel
with image gradient ``g`` at position ``x`` gives the line ``l = (g, -gᵀx)``
through ``x`` normal to ``g``; near an edge these lines are tangent to the
ellipse, so ``lᵀ C* l ≈ 0``. Weighted linear least squares in the five free
entries of ``C*`` (``C*_33 = 1``) gives the conic without extracting edge points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DegenerateError, ShapeError

__all__ = [
    "DualConicFit",
    "conic_centre",
    "conic_from_ellipse",
    "ellipse_from_conic",
    "fit_dual_conic",
    "solve_dual_conic",
    "ellipses_from_conics",
    "pencil_centre",
    "pencil_centre_jacobian",
    "pencil_centres_jacobian",
    "r2_extrapolated_centre",
    "solve_dual_conics",
    "cone_centres",
    "cone_normals",
    "duals_from_params",
]


def conic_from_ellipse(centre, axes, angle) -> np.ndarray:
    """Point conic ``(..., 3, 3)`` of ellipses.

    Parameters
    ----------
    centre : (..., 2) float
        Ellipse centres.
    axes : (..., 2) float
        Semi-axes ``(a, b)``, positive.
    angle : (...,) float
        Angle of the ``a`` axis from the first coordinate axis, radians.
    """
    c = np.asarray(centre, dtype=np.float64)
    ax = np.asarray(axes, dtype=np.float64)
    th = np.asarray(angle, dtype=np.float64)
    if c.shape[-1:] != (2,) or ax.shape[-1:] != (2,):
        raise ShapeError(f"centre and axes: expected (..., 2), got {c.shape} and {ax.shape}")
    co, si = np.cos(th), np.sin(th)
    R = np.stack([np.stack([co, -si], -1), np.stack([si, co], -1)], -2)  # (..., 2, 2)
    D = np.zeros(ax.shape[:-1] + (2, 2))
    D[..., 0, 0] = 1.0 / ax[..., 0] ** 2
    D[..., 1, 1] = 1.0 / ax[..., 1] ** 2
    A = R @ D @ np.swapaxes(R, -1, -2)
    C = np.zeros(A.shape[:-2] + (3, 3))
    C[..., :2, :2] = A
    Ac = np.einsum("...ij,...j->...i", A, c)
    C[..., :2, 2] = -Ac
    C[..., 2, :2] = -Ac
    C[..., 2, 2] = np.einsum("...i,...i->...", c, Ac) - 1.0
    return C


def conic_centre(C) -> np.ndarray:
    """Centre ``(..., 2)`` of point conics ``(..., 3, 3)``: the pole of the line at infinity (Eq. (2.6) of H&Z)."""
    C = np.asarray(C, dtype=np.float64)
    A = C[..., :2, :2]
    b = C[..., :2, 2]
    return -np.linalg.solve(A, b[..., None])[..., 0]


def ellipse_from_conic(C) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre ``(2,)``, semi-axes ``(2,)`` (``a ≥ b``) and angle (rad) of the ellipse of a ``(3, 3)`` point conic.

    Raises
    ------
    DegenerateError
        The conic is not a real ellipse.
    """
    C = np.asarray(C, dtype=np.float64)
    if C.shape != (3, 3):
        raise ShapeError(f"C: expected (3, 3), got {C.shape}")
    c = conic_centre(C)
    A = C[:2, :2]
    k = -(C[2, 2] + C[:2, 2] @ c)  # xᵀ A x = k about the centre
    w, V = np.linalg.eigh(A / k) if k != 0 else (np.array([-1.0, -1.0]), np.eye(2))
    if np.any(w <= 0):
        raise DegenerateError("conic is not a real ellipse (hyperbola, parabola or imaginary)")
    ax = 1.0 / np.sqrt(w)  # eigh sorts ascending -> axes descending
    angle = float(np.arctan2(V[1, 0], V[0, 0]))
    return c, ax, angle


def ellipses_from_conics(C) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batched :func:`ellipse_from_conic`: ``(k, 3, 3)`` point conics -> centres ``(k, 2)``, semi-axes ``(k, 2)``
    (``a ≥ b``), angles ``(k,)`` (rad) and ``ok`` ``(k,)`` (False where the conic is not a real ellipse; its
    other outputs are then meaningless)."""
    C = np.asarray(C, dtype=np.float64)
    A = C[:, :2, :2]
    b = C[:, :2, 2]
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    ok = np.abs(det) > 1e-300
    det = np.where(ok, det, 1.0)
    c = -np.stack([A[:, 1, 1] * b[:, 0] - A[:, 0, 1] * b[:, 1], A[:, 0, 0] * b[:, 1] - A[:, 1, 0] * b[:, 0]], -1) / det[:, None]
    k = -(C[:, 2, 2] + np.sum(b * c, axis=1))  # xᵀ A x = k about the centre
    ok &= k != 0
    k = np.where(ok, k, 1.0)
    w, V = np.linalg.eigh(A / k[:, None, None])
    ok &= np.all(w > 0, axis=1) & np.all(np.isfinite(c), axis=1)
    ax = 1.0 / np.sqrt(np.where(w > 0, w, 1.0))  # eigh sorts ascending -> axes descending
    return c, ax, np.arctan2(V[:, 1, 0], V[:, 0, 0]), ok


@dataclass(frozen=True)
class DualConicFit:
    """Result of :func:`fit_dual_conic`.

    Attributes
    ----------
    dual : (3, 3) float
        Dual conic ``C*`` normalised to ``C*_33 = 1``, in the input coordinates.
    conic : (3, 3) float
        Point conic ``C = C*⁻¹``.
    centre : (2,) float
        Ellipse centre ``(C*_13, C*_23)``.
    params : (5,) float
        ``(C*_11, 2 C*_12, C*_22, 2 C*_13, 2 C*_23)``, the least-squares unknowns.
    params_cov : (5, 5) float
        Their covariance from the weighted residuals (independent-residual model).
    rms : float
        Weighted RMS of the algebraic residuals.
    n : int
        Number of lines used.
    sensitivity : (N, 5, 2) float or None
        First-order derivative of ``params`` with respect to each input normal
        (the unnormalised gradient), for noise propagation; zero rows for
        zero-length normals.
    """

    dual: np.ndarray
    conic: np.ndarray
    centre: np.ndarray
    params: np.ndarray
    params_cov: np.ndarray
    rms: float
    n: int
    sensitivity: np.ndarray | None = None


def dual_from_params(p) -> np.ndarray:
    """``(3, 3)`` dual conic from the five :class:`DualConicFit` parameters (``C*_33 = 1``)."""
    a, b, c, d, e = p
    return np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, 1.0]])


def fit_dual_conic(points, normals, weights, *, sensitivity: bool = False) -> DualConicFit:
    """Fit a dual conic to lines through ``points`` with normals ``normals`` (Ouellet & Hébert 2009, Eq. (9)).

    Parameters
    ----------
    points : (N, 2) float
        Positions the lines pass through (pixels or normalised coordinates;
        for conditioning they should be centred near the ellipse and scaled to
        about unit radius).
    normals : (N, 2) float
        Line normals (image gradients); any length, they are normalised.
    weights : (N,) float
        Weights of the squared residuals (``|g|²`` in the paper).
    sensitivity : bool
        Also return ``d params / d normals`` assuming ``weights = |normals|²``
        (differentiating the normal equations ``Σ w m (mᵀp - b) = 0`` row by row).

    Returns
    -------
    DualConicFit

    Raises
    ------
    DegenerateError
        Fewer than 5 lines or a singular system (all lines through one point, ...).
    """
    x = np.asarray(points, dtype=np.float64)
    g = np.asarray(normals, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[1] != 2 or g.shape != x.shape or w.shape != (x.shape[0],):
        raise ShapeError(f"points, normals, weights: expected (N, 2), (N, 2), (N,); got {x.shape}, {g.shape}, {w.shape}")
    n = x.shape[0]
    sol = solve_dual_conic(x[:, 0], x[:, 1], g[:, 0], g[:, 1], w)
    S = None
    if sensitivity:
        tx, ty = sol.sensitivity(-sol.inv)  # d params / d normals = -G⁻¹ T
        S = np.zeros((n, 5, 2))
        S[slice(None) if sol.ok is None else sol.ok] = np.stack([tx.T, ty.T], axis=-1)
    cov = sol.inv * sol.s2 * sol.mean_w
    return DualConicFit(sol.dual, sol.conic, np.array([sol.params[3] / 2, sol.params[4] / 2]), sol.params, cov,
                        float(np.sqrt(sol.s2)), sol.n, S)


def _line_derivatives(x, y, l1, l2, l3, m, p):
    """Derivatives of ``e = lᵀ C* l`` and of the design row ``m`` per unit turn ``δτ`` of each line normal.

    ``p`` holds the dual-conic parameters, ``(5,)`` for one fit or ``(5, N)`` per line.
    The unit normal only turns: ``δl = (-l2, l1, x l2 - y l1) δτ`` (``l3 = -l̂·x``).
    """
    d1, d2, d3 = -l2, l1, x * l2 - y * l1
    f1 = p[0] * l1 + 0.5 * (p[1] * l2 + p[3] * l3)  # (C* l)_1
    f2 = 0.5 * p[1] * l1 + p[2] * l2 + 0.5 * p[4] * l3
    f3 = 0.5 * (p[3] * l1 + p[4] * l2) + l3
    de = 2.0 * (f1 * d1 + f2 * d2 + f3 * d3)
    dm = np.empty_like(m)
    np.multiply(2.0 * l1, d1, out=dm[0])
    dm[1] = l1 * d2 + l2 * d1
    np.multiply(2.0 * l2, d2, out=dm[2])
    dm[3] = l1 * d3 + l3 * d1
    dm[4] = l2 * d3 + l3 * d2
    return de, dm


@dataclass(frozen=True)
class DualConicSolution:
    """Normal-equation solution of :func:`solve_dual_conic` (the core of :func:`fit_dual_conic`).

    Attributes
    ----------
    params : (5,) float
        ``(C*_11, 2 C*_12, C*_22, 2 C*_13, 2 C*_23)``.
    inv : (5, 5) float
        Inverse of the normal matrix ``G = Σ w m mᵀ``.
    dual, conic : (3, 3) float
        ``C*`` (``C*_33 = 1``) and ``C = C*⁻¹``.
    s2 : float
        Residual variance factor (weighted residual sum / (n - 5) / mean weight).
    mean_w : float
        Mean weight of the lines used.
    n : int
        Number of lines used (non-zero normals).
    ok : (N,) bool or None
        Which input lines were used (None: all).
    lines : tuple
        Per-line arrays kept for :meth:`sensitivity`.
    """

    params: np.ndarray
    inv: np.ndarray
    dual: np.ndarray
    conic: np.ndarray
    s2: float
    mean_w: float
    n: int
    ok: np.ndarray | None
    lines: tuple

    def sensitivity(self, P=None) -> tuple[np.ndarray, np.ndarray]:
        """``P T`` for the first and second normal component, ``(k, n)`` each, with ``d params / d n = -G⁻¹ T``.

        ``P`` ``(k, 5)`` projects the five parameter rows (default: identity), so
        that ``d (Q params) / d n = -(Q G⁻¹) T`` costs ``k`` rows per line instead of 5.
        Assumes ``weights = |n|²`` for the derivative of the weights.
        """
        x, y, nx, ny, w, gn, l1, l2, l3, m, e = self.lines
        p = self.params
        P = np.eye(5) if P is None else np.asarray(P, dtype=np.float64)
        # δp = -G⁻¹ [w (m ∂e/∂n + e ∂m/∂n) + m e ∂w/∂n] δn with e = lᵀ C* l, w = |n|².
        # The unit line normal only turns: δl̂ = t (tᵀ δn)/|n| with the tangent t = (-l2, l1),
        # so δl = (-l2, l1, x l2 - y l1) δτ with δτ = tᵀ δn / |n| (l3 = -l̂·x).
        de, dm = _line_derivatives(x, y, l1, l2, l3, m, p)
        Pm = P @ m
        R = (Pm * de + (P @ dm) * e) * (w / gn)  # w × (rotation part per δτ) / |n|
        me2 = Pm * (2.0 * e)
        return R * (-l2) + me2 * nx, R * l1 + me2 * ny


def solve_dual_conic(x, y, nx, ny, w) -> DualConicSolution:
    """Weighted least squares of :func:`fit_dual_conic` on flat float64 arrays, without validation.

    Parameters
    ----------
    x, y : (N,) float
        Points the lines pass through.
    nx, ny : (N,) float
        Line normals (any length).
    w : (N,) float
        Weights (``|n|²`` when :meth:`DualConicSolution.sensitivity` is wanted).

    Returns
    -------
    DualConicSolution

    Raises
    ------
    DegenerateError
        Fewer than 6 lines or a singular system.
    """
    if x.shape[0] < 6:
        raise DegenerateError(f"dual-conic fit needs at least 6 edge pixels, got {x.shape[0]}")
    gn = np.sqrt(nx * nx + ny * ny)
    ok = gn > 0
    if ok.all():
        ok = None
    else:
        x, y, nx, ny, w, gn = x[ok], y[ok], nx[ok], ny[ok], w[ok], gn[ok]
    l1, l2 = nx / gn, ny / gn
    l3 = -(l1 * x + l2 * y)
    m = np.empty((5, x.shape[0]))
    np.multiply(l1, l1, out=m[0])
    np.multiply(l1, l2, out=m[1])
    np.multiply(l2, l2, out=m[2])
    np.multiply(l1, l3, out=m[3])
    np.multiply(l2, l3, out=m[4])
    b = -(l3 * l3)  # Eq. (9): m·p = b for a line tangent to the conic
    mw = m * w
    G = mw @ m.T
    try:
        p = np.linalg.solve(G, mw @ b)
        inv = np.linalg.inv(G)
    except np.linalg.LinAlgError:
        raise DegenerateError("dual-conic fit: singular normal equations (edge lines do not surround an ellipse)") from None
    if not np.all(np.isfinite(p)):
        raise DegenerateError("dual-conic fit: no finite solution")
    e = p @ m - b  # algebraic residual lᵀ C* l
    k = x.shape[0]
    mean_w = max(float(np.mean(w)), 1e-300)
    s2 = float(w @ (e * e)) / max(k - 5, 1) / mean_w
    F = dual_from_params(p)
    try:
        C = np.linalg.inv(F)
    except np.linalg.LinAlgError:
        raise DegenerateError("dual-conic fit: degenerate dual conic") from None
    return DualConicSolution(p, inv, F, C, s2, mean_w, k, ok, (x, y, nx, ny, w, gn, l1, l2, l3, m, e))


@dataclass(frozen=True)
class DualConicBatch:
    """Normal-equation solutions of :func:`solve_dual_conics`: ``S`` fits on one flat set of lines.

    Attributes
    ----------
    params : (S, 5) float
        ``(C*_11, 2 C*_12, C*_22, 2 C*_13, 2 C*_23)`` per fit.
    inv : (S, 5, 5) float
        Inverses of the normal matrices.
    conic : (S, 3, 3) float
        Point conics ``C = C*⁻¹``.
    ok : (S,) bool
        False where a fit failed (too few lines, singular system, degenerate dual conic);
        its other entries are then meaningless.
    seg : (N,) int
        Fit index of every line.
    lines : tuple
        Per-line arrays kept for :meth:`sensitivity`.
    """

    params: np.ndarray
    inv: np.ndarray
    conic: np.ndarray
    ok: np.ndarray
    seg: np.ndarray
    lines: tuple

    def sensitivity(self, P) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`DualConicSolution.sensitivity` of every line with the projection ``P[seg]`` ``(S, k, 5)`` -> ``(k, N)`` twice."""
        x, y, nx, ny, w, gn, l1, l2, l3, m, e = self.lines
        counts = np.bincount(self.seg, minlength=self.params.shape[0])  # lines are sorted by fit
        p = np.repeat(self.params.T, counts, axis=1)  # (5, N)
        Ps = np.repeat(np.asarray(P, dtype=np.float64).transpose(1, 2, 0), counts, axis=2)  # (k, 5, N)
        de, dm = _line_derivatives(x, y, l1, l2, l3, m, p)
        Pm = np.einsum("kjn,jn->kn", Ps, m)
        Pdm = np.einsum("kjn,jn->kn", Ps, dm)
        R = (Pm * de + Pdm * e) * (w / gn)
        me2 = Pm * (2.0 * e)
        return R * (-l2) + me2 * nx, R * l1 + me2 * ny


def solve_dual_conics(x, y, nx, ny, w, starts) -> DualConicBatch:
    """:func:`solve_dual_conic` for many fits at once, on flat float64 arrays sorted by fit, without validation.

    Parameters
    ----------
    x, y, nx, ny, w : (N,) float
        Lines of all fits (as :func:`solve_dual_conic`; normals must be non-zero).
    starts : (S,) int
        Index of the first line of each fit (increasing; fit ``s`` is ``starts[s]:starts[s+1]``).

    Returns
    -------
    DualConicBatch
        Fits with fewer than 6 lines or singular systems are flagged in ``ok``.
    """
    starts = np.asarray(starts, dtype=np.intp)
    S, N = starts.shape[0], x.shape[0]
    counts = np.diff(np.append(starts, N))
    seg = np.repeat(np.arange(S), counts)
    gn = np.sqrt(nx * nx + ny * ny)
    l1, l2 = nx / gn, ny / gn
    l3 = -(l1 * x + l2 * y)
    mb = np.empty((6, N))  # design rows m (5) and right-hand side b of every line
    m = mb[:5]
    np.multiply(l1, l1, out=m[0])
    np.multiply(l1, l2, out=m[1])
    np.multiply(l2, l2, out=m[2])
    np.multiply(l1, l3, out=m[3])
    np.multiply(l2, l3, out=m[4])
    np.multiply(l3, l3, out=mb[5])
    b = np.negative(mb[5], out=mb[5])  # Eq. (9): m·p = b for a line tangent to the conic
    mw = m * w
    ok = counts >= 6
    # Normal equations [G | rhs] = Σ w m [mᵀ | b] per fit: one small sum of products per fit (no BLAS threads).
    sums = np.empty((S, 5, 6))
    for f, (i0, i1) in enumerate(zip(starts, starts + counts)):
        np.einsum("in,jn->ij", mw[:, i0:i1], mb[:, i0:i1], out=sums[f])
    G = np.ascontiguousarray(sums[:, :, :5])
    rhs = sums[:, :, 5]  # (S, 5)
    G[~ok] = np.eye(5)
    det = np.linalg.det(G)
    scale = np.prod(np.diagonal(G, axis1=1, axis2=2), axis=1)
    ok &= np.isfinite(det) & (np.abs(det) > 1e-13 * np.abs(scale))
    G[~ok] = np.eye(5)
    inv = np.linalg.inv(G)
    p = np.einsum("sij,sj->si", inv, rhs)
    ok &= np.all(np.isfinite(p), axis=1)
    p[~ok] = 0.0
    e = np.sum(np.repeat(p.T, counts, axis=1) * m, axis=0) - b  # algebraic residual lᵀ C* l
    F = duals_from_params(p)
    detF = np.linalg.det(F)
    ok &= np.abs(detF) > 1e-300
    F[~ok] = np.eye(3)
    C = np.linalg.inv(F)
    return DualConicBatch(p, inv, C, ok, seg, (x, y, nx, ny, w, gn, l1, l2, l3, m, e))


def _pencil_centres(C1: np.ndarray, C2: np.ndarray) -> np.ndarray:
    """Batched core of :func:`pencil_centre`: ``(..., 3, 3)`` conics -> ``(..., 3)`` homogeneous centres (NaN if none)."""
    w, V = np.linalg.eig(np.linalg.solve(C2, C1))
    d = np.abs(w[..., :, None] - w[..., None, :])  # (..., 3, 3)
    sep = np.sort(d, axis=-1)[..., 1]  # distance of each eigenvalue to its nearer neighbour
    k = np.argmax(sep, axis=-1)
    wk = np.take_along_axis(w, k[..., None], -1)[..., 0]
    v = np.take_along_axis(V, k[..., None, None], -1)[..., 0]  # (..., 3)
    big = np.take_along_axis(v, np.argmax(np.abs(v), axis=-1)[..., None], -1)
    v = np.real(v * np.exp(-1j * np.angle(big)))
    bad = (np.abs(wk.imag) > 1e-9 * np.maximum(np.abs(wk), 1e-300)) | (np.abs(v[..., 2]) < 1e-12 * np.linalg.norm(v, axis=-1))
    return np.where(bad[..., None], np.nan, v)


def pencil_centre(C1, C2) -> np.ndarray:
    """Image of the common centre of two concentric circles from their image conics.

    The generalised eigenvector of ``C1 x = μ C2 x`` for the simple eigenvalue
    (the other two are equal for exact data; module docstring, Kim et al. 2005).

    Parameters
    ----------
    C1, C2 : (3, 3) float
        Point conics of the two circles' images (any scale, any order).

    Returns
    -------
    (2,) float
        Inhomogeneous image point.

    Raises
    ------
    DegenerateError
        No real, finite eigenvector (the conics are not images of concentric circles).
    """
    C1 = np.asarray(C1, dtype=np.float64)
    C2 = np.asarray(C2, dtype=np.float64)
    if C1.shape != (3, 3) or C2.shape != (3, 3):
        raise ShapeError(f"C1, C2: expected (3, 3), got {C1.shape} and {C2.shape}")
    try:
        v = _pencil_centres(C1, C2)
    except np.linalg.LinAlgError:
        raise DegenerateError("pencil_centre: singular conic") from None
    if not np.all(np.isfinite(v)):
        raise DegenerateError("pencil_centre: no real finite simple eigenvector (conics not images of concentric circles)")
    return v[:2] / v[2]


def pencil_centre_jacobian(p1, p2, *, step: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pencil_centre` of two dual-conic parameter vectors and its Jacobian ``(2, 10)`` (central differences)."""
    c, J, ok = pencil_centres_jacobian(np.asarray(p1, dtype=np.float64)[None], np.asarray(p2, dtype=np.float64)[None], step=step)
    if not ok[0]:
        raise DegenerateError("pencil_centre: no real finite simple eigenvector (conics not images of concentric circles)")
    return c[0], J[0]


def pencil_centres_jacobian(p1, p2, *, step: float = 1e-7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched :func:`pencil_centre_jacobian`: ``(k, 5)`` twice -> centres ``(k, 2)``, Jacobians ``(k, 2, 10)``, ``ok`` ``(k,)``.

    ``ok`` is False where a conic is singular or the pole is not real and finite.
    """
    q0 = np.concatenate([np.asarray(p1, dtype=np.float64), np.asarray(p2, dtype=np.float64)], axis=1)  # (k, 10)
    h = step * np.maximum(1.0, np.abs(q0))
    Q = np.repeat(q0[:, None], 21, axis=1)  # (k, 21, 10)
    Q[:, 1:11][:, np.arange(10), np.arange(10)] += h
    Q[:, 11:][:, np.arange(10), np.arange(10)] -= h
    F1, F2 = duals_from_params(Q[..., :5]), duals_from_params(Q[..., 5:])
    good = (np.abs(np.linalg.det(F1)) > 1e-300) & (np.abs(np.linalg.det(F2)) > 1e-300)  # (k, 21)
    F1[~good] = F2[~good] = np.eye(3)
    C1, C2 = np.linalg.inv(F1), np.linalg.inv(F2)
    good &= np.abs(np.linalg.det(C2)) > 1e-300
    C2[~good] = np.eye(3)
    v = _pencil_centres(C1, C2)
    ok = np.all(good, axis=1) & np.all(np.isfinite(v), axis=(1, 2))
    c = v[..., :2] / np.where(ok[:, None], v[..., 2], 1.0)[..., None]
    J = np.swapaxes((c[:, 1:11] - c[:, 11:]) / (2 * h[..., None]), 1, 2)
    return c[:, 0], J, ok


def r2_extrapolated_centre(c1, c2, r1, r2) -> np.ndarray:
    """Linear extrapolation of two ellipse centres to zero radius in ``r²``.

    The centre of the image ellipse of a circle of radius ``r`` moves along a
    line as ``r²`` grows (``h(r²) = r² a - c_z c``, module docstring of
    :mod:`finepose.camera.simulate`); to first order in the bias,
    ``c(0) = (r2² c1 - r1² c2) / (r2² - r1²)``. Exact only to first order;
    :func:`pencil_centre` is exact.

    Parameters
    ----------
    c1, c2 : (..., 2) float
        Ellipse centres of the circles of radii ``r1`` and ``r2`` (``r1 != r2``).
    r1, r2 : float or (...,) float
    """
    c1 = np.asarray(c1, dtype=np.float64)
    c2 = np.asarray(c2, dtype=np.float64)
    a, b = np.asarray(r1, dtype=np.float64) ** 2, np.asarray(r2, dtype=np.float64) ** 2
    return (b[..., None] * c1 - a[..., None] * c2) / (b - a)[..., None]


# --------------------------------------------------------------------------- calibrated cone
def duals_from_params(p: np.ndarray) -> np.ndarray:
    """``(..., 5)`` dual-conic parameters -> ``(..., 3, 3)`` dual conics (``C*_33 = 1``); batched :func:`dual_from_params`."""
    F = np.empty(p.shape[:-1] + (3, 3))
    F[..., 0, 0], F[..., 1, 1], F[..., 2, 2] = p[..., 0], p[..., 2], 1.0
    F[..., 0, 1] = F[..., 1, 0] = p[..., 1] / 2
    F[..., 0, 2] = F[..., 2, 0] = p[..., 3] / 2
    F[..., 1, 2] = F[..., 2, 1] = p[..., 4] / 2
    return F


def cone_normals(C_ray) -> tuple[np.ndarray, np.ndarray]:
    """The two plane normals of a circle whose image cone is ``C_ray`` (calibrated camera).

    ``C_ray`` is the point conic of the image in undistorted normalised
    coordinates, i.e. the cone ``Xᵀ C X = 0`` of rays ``X = (x, y, 1)`` through
    the circle. With the eigenvalues ordered ``λ1 ≥ λ2 > 0 > λ3`` (sign of ``C``
    chosen so that two are positive) and eigenvectors ``e1, e2, e3``, the circle
    lies in a plane with normal ``±√((λ1-λ2)/(λ1-λ3)) e1 + √((λ2-λ3)/(λ1-λ3)) e3``
    (Safaee-Rad et al. 1992, "Three-dimensional location estimation of circular
    features for machine vision", IEEE Trans. Robot. Autom. 8(5), Eq. (24)-(29);
    Chen, Wu & Wada 2004, Eq. (8)): two solutions, equal for a view along the
    cone's axis. Normals are returned facing the camera (``n_z < 0``).

    Parameters
    ----------
    C_ray : (..., 3, 3) float

    Returns
    -------
    normals : (..., 2, 3) float
        Unit normals of the two solutions.
    ok : (...,) bool
        False where the signature is not (2 positive, 1 negative): not the cone of an ellipse.
    """
    C = np.asarray(C_ray, dtype=np.float64)
    C = C / np.linalg.norm(C, axis=(-2, -1), keepdims=True)
    w, V = np.linalg.eigh(C)  # ascending
    flip = np.sum(w > 0, axis=-1) == 1
    w = np.where(flip[..., None], -w[..., ::-1], w)
    V = np.where(flip[..., None, None], V[..., ::-1], V)
    # now w ascending with w[0] < 0 < w[1] <= w[2]: λ3 = w[0], λ2 = w[1], λ1 = w[2]
    l3, l2, l1 = w[..., 0], w[..., 1], w[..., 2]
    ok = (l3 < 0) & (l2 > 0)
    den = np.where(ok, l1 - l3, 1.0)
    a = np.sqrt(np.clip((l1 - l2) / den, 0.0, 1.0))
    b = np.sqrt(np.clip((l2 - l3) / den, 0.0, 1.0))
    e1, e3 = V[..., :, 2], V[..., :, 0]
    n = np.stack([a[..., None] * e1 + b[..., None] * e3, -a[..., None] * e1 + b[..., None] * e3], axis=-2)
    n = np.where(n[..., 2:3] > 0, -n, n)
    return n, ok


def _cone_centres(p: np.ndarray, origin: np.ndarray, unit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Core of :func:`cone_centres` without derivatives: ``(..., 5)`` -> centres ``(..., 2, 2)``, ok ``(...)``, normals ``(..., 2, 3)``."""
    F = duals_from_params(p)
    ok = np.abs(np.linalg.det(F)) > 1e-300
    F = np.where(ok[..., None, None], F, np.eye(3))
    C_q = np.linalg.inv(F)
    # ray X = M (q, 1): M = [[u, 0, ox], [0, u, oy], [0, 0, 1]]; C_ray = M⁻ᵀ C_q M⁻¹
    Minv = np.zeros(p.shape[:-1] + (3, 3))
    Minv[..., 0, 0] = Minv[..., 1, 1] = 1.0 / unit
    Minv[..., 0, 2] = -origin[..., 0] / unit
    Minv[..., 1, 2] = -origin[..., 1] / unit
    Minv[..., 2, 2] = 1.0
    C_ray = np.swapaxes(Minv, -1, -2) @ C_q @ Minv
    n, ok_n = cone_normals(C_ray)
    # vanishing line n·X = 0 in fit coordinates: l_q = Mᵀ n; the centre is its pole C_q⁻¹ l_q = F l_q
    lq = np.stack([unit[..., None] * n[..., 0], unit[..., None] * n[..., 1],
                   origin[..., None, 0] * n[..., 0] + origin[..., None, 1] * n[..., 1] + n[..., 2]], axis=-1)
    h = np.einsum("...ij,...kj->...ki", F, lq)
    good = ok & ok_n & np.all(np.abs(h[..., 2]) > 1e-300, axis=-1)
    c = h[..., :2] / np.where(good[..., None], h[..., 2], 1.0)[..., None]
    return c, good, n


def cone_centres(p, origin, unit, *, step: float = 1e-7, derivatives: bool = True) -> tuple:
    """Images of a circle's centre from its image alone, for the two plane solutions of a calibrated camera.

    The image of the centre is the pole of the plane's vanishing line (module
    docstring); with a calibrated camera the vanishing line of each solution of
    :func:`cone_normals` is ``n · X = 0``. One of the two centres is exact; which
    one must come from elsewhere (the second circle of the marker,
    :func:`pencil_centre`). Because the correction from the ellipse centre is
    ``O(r/f)`` of the radius, the centres carry essentially the noise of the
    ellipse centre alone.

    Parameters
    ----------
    p : (k, 5) float
        Dual-conic parameters in fit coordinates ``q``, where the undistorted
        normalised coordinates are ``x = origin + unit q``.
    origin : (k, 2) float
    unit : (k,) float
    step : float
        Relative step of the central differences.
    derivatives : bool
        False: no Jacobians (None; a tenth of the work).

    Returns
    -------
    centres : (k, 2, 2) float
        ``[:, s]``: centre (fit coordinates) for plane solution ``s``.
    jacobians : (k, 2, 2, 5) float or None
        Derivatives of each centre with respect to ``p``.
    ok : (k,) bool
        False where the conic is singular or not an ellipse's cone.
    normals : (k, 2, 3) float
        The plane normal of each solution (camera frame, facing the camera).
    """
    p = np.asarray(p, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    unit = np.asarray(unit, dtype=np.float64)
    if not derivatives:
        c, good, nrm = _cone_centres(p, origin, unit)
        return c, None, good, nrm
    h = step * np.maximum(1.0, np.abs(p))
    Q = np.repeat(p[:, None], 11, axis=1)  # (k, 11, 5): p, p + h e_j, p - h e_j
    Q[:, 1:6][:, np.arange(5), np.arange(5)] += h
    Q[:, 6:][:, np.arange(5), np.arange(5)] -= h
    c, good, nrm = _cone_centres(Q, np.repeat(origin[:, None], 11, axis=1), np.repeat(unit[:, None], 11, axis=1))
    # keep each branch matched across the perturbed evaluations (nearest to the unperturbed centre)
    c0 = c[:, :1]
    swap = np.sum((c[..., 0, :] - c0[..., 0, :]) ** 2, -1) > np.sum((c[..., 1, :] - c0[..., 0, :]) ** 2, -1)
    c = np.where(swap[..., None, None], c[..., ::-1, :], c)
    J = (c[:, 1:6] - c[:, 6:]) / (2 * h[:, :, None, None])  # (k, 5, 2, 2)
    return c[:, 0], np.transpose(J, (0, 2, 3, 1)), np.all(good, axis=1), nrm[:, 0]
