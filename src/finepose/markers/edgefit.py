"""Intensity fit of a blurred elliptical edge: the inner edge of CCC markers to the noise limit.

The dual-conic fit (:mod:`.conic`) uses the gradient *directions* of the edge
pixels and weights them by ``|g|²``; on a defocused edge the gradient is nearly
flat across the blur disk, so the weights no longer say where the edge is and
the centre noise is ~2× its Cramér-Rao bound. Here the pixel *values* of a band
around the edge are fitted directly with the model

    I(q) = a + b Φ(s(q) / σ),

a step of height ``b`` above the level ``a``, blurred by a Gaussian of width
``σ``, across the ellipse ``Q(q) = A x² + 2B xy + C y² + 2D x + 2E y - 1 = 0``.
``s`` is the signed distance (positive inside) to the ellipse along the
gradient ``n`` of ``Q``: because ``Q`` is quadratic, ``Q(q + t n) = Q + t |∇Q| +
t² κ`` exactly, and ``s`` is its root nearest ``q`` (exact for a circle; the
first-order Sampson distance ``-Q / |∇Q|`` misfits blurred edges by ~κ s²). The eight
parameters ``(A, B, C, D, E, a, b, log σ)`` of each edge are found by weighted
Gauss-Newton from the dual-conic result, with the per-pixel noise variance of
the detector's noise model as weights, and the centre covariance is
``(Jᵀ W J)⁻¹`` (inflated by the reduced χ² where the Gaussian profile does not
fit, e.g. a pill-box defocus). A symmetric profile mismatch shifts the fitted
radius, not the centre.

All fits of a frame run together on flat arrays (segment index per pixel); the model, its
Jacobian and the normal equations are one compiled pass (:func:`._kernels.blurred_edge_system`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapeError
from ._kernels import blurred_edge_groups, blurred_edge_system, shading_models, textured_edge_system
from .conic import duals_from_params

__all__ = ["EdgeFits", "ShadingFits", "dual_conic_params", "fit_blurred_ellipses", "fit_flat_and_shaded", "fit_textured_edges",
           "grouped_covariance", "point_conic_params", "refine_shaded", "residual_centre_covariance", "sector_groups",
           "without_shading"]


@dataclass(frozen=True)
class EdgeFits:
    """Results of :func:`fit_blurred_ellipses` for S edges.

    Attributes
    ----------
    params : (S, 8) float
        ``(A, B, C, D, E, a, b, log σ)``, fit coordinates and intensity units.
    centre : (S, 2) float
        Ellipse centres, fit coordinates.
    centre_cov : (S, 2, 2) float
        Their covariances (χ²-inflated where the fit is worse than the noise).
    chi2 : (S,) float
        Reduced χ² of the fits.
    ok : (S,) bool
        False where the fit failed (too few pixels, singular, not an ellipse, diverged).
    conic_cov : (S, 5, 5) float or None
        Covariance of ``(A, B, C, D, E)`` (χ²-inflated like ``centre_cov``).
    normal_matrix : (S, P, P) float or None
        ``Jᵀ W J`` at ``params`` (not inflated).
    """

    params: np.ndarray
    centre: np.ndarray
    centre_cov: np.ndarray
    chi2: np.ndarray
    ok: np.ndarray
    conic_cov: np.ndarray | None = None
    normal_matrix: np.ndarray | None = None

    def dual_params(self) -> np.ndarray:
        """``(S, 5)`` dual-conic parameters (:func:`.conic.solve_dual_conics` convention, ``C*_33 = 1``)."""
        return dual_conic_params(self.params[:, :5], self.ok)


def dual_conic_params(c5: np.ndarray, ok=None) -> np.ndarray:
    """Point-conic parameters ``(A, B, C, D, E)`` ``(S, 5)`` -> dual-conic parameters ``(S, 5)`` (``C*_33 = 1``;
    the unit circle's where ``ok`` is False)."""
    C = _point_conics(np.asarray(c5, np.float64))
    if ok is not None:
        C = np.where(np.asarray(ok)[:, None, None], C, np.diag([1.0, 1.0, -1.0]))
    F = np.linalg.inv(C)
    F = F / F[:, 2:3, 2:3]
    return np.stack([F[:, 0, 0], 2 * F[:, 0, 1], F[:, 1, 1], 2 * F[:, 0, 2], 2 * F[:, 1, 2]], axis=1)


def _point_conics(c5: np.ndarray) -> np.ndarray:
    C = np.empty(c5.shape[:-1] + (3, 3))
    C[..., 0, 0], C[..., 1, 1], C[..., 2, 2] = c5[..., 0], c5[..., 2], -1.0
    C[..., 0, 1] = C[..., 1, 0] = c5[..., 1]
    C[..., 0, 2] = C[..., 2, 0] = c5[..., 3]
    C[..., 1, 2] = C[..., 2, 1] = c5[..., 4]
    return C


def point_conic_params(dual_p) -> tuple[np.ndarray, np.ndarray]:
    """Dual-conic parameters ``(S, 5)`` -> point-conic parameters ``(A, B, C, D, E)`` with ``C_33 = -1``, and ok."""
    F = duals_from_params(np.asarray(dual_p, dtype=np.float64))
    ok = np.abs(np.linalg.det(F)) > 1e-300
    C = np.linalg.inv(np.where(ok[..., None, None], F, np.eye(3)))
    ok &= np.abs(C[..., 2, 2]) > 1e-300
    C = C / np.where(ok, -C[..., 2, 2], 1.0)[..., None, None]
    # an ellipse with the origin (near its centre) inside: Q(0) = -1 < 0 and a positive-definite quadratic part
    ok &= (C[..., 0, 0] > 0) & (C[..., 0, 0] * C[..., 1, 1] - C[..., 0, 1] ** 2 > 0)
    return np.stack([C[..., 0, 0], C[..., 0, 1], C[..., 1, 1], C[..., 0, 2], C[..., 1, 2]], axis=-1), ok


def _centres(c5: np.ndarray):
    """Centres ``(S, 2)`` of point conics and their Jacobians ``(S, 2, 5)`` w.r.t. ``(A, B, C, D, E)``."""
    M = np.stack([np.stack([c5[:, 0], c5[:, 1]], -1), np.stack([c5[:, 1], c5[:, 2]], -1)], -2)
    ok = np.abs(np.linalg.det(M)) > 1e-300
    Minv = np.linalg.inv(np.where(ok[:, None, None], M, np.eye(2)))
    c = -np.einsum("sij,sj->si", Minv, c5[:, 3:5])
    J = np.empty((c5.shape[0], 2, 5))
    zero = np.zeros(c5.shape[0])
    # c = -M⁻¹ d: dc/dθ = -M⁻¹ (∂M/∂θ c + ∂d/∂θ)
    for j, v in enumerate((np.stack([c[:, 0], zero], -1), np.stack([c[:, 1], c[:, 0]], -1), np.stack([zero, c[:, 1]], -1))):
        J[:, :, j] = -np.einsum("sij,sj->si", Minv, v)
    J[:, :, 3] = -Minv[:, :, 0]
    J[:, :, 4] = -Minv[:, :, 1]
    return c, J, ok


def fit_blurred_ellipses(x, y, intensity, seg, noise, conic0, level0, step0, sigma0, *,
                         iterations: int = 2, shading: bool = False) -> EdgeFits:
    """Weighted Gauss-Newton fits of blurred elliptical edges (module docstring), many at once.

    Parameters
    ----------
    x, y : (N,) float
        Pixel positions in fit coordinates.
    intensity : (N,) float
        Pixel values.
    seg : (N,) int
        Fit index of each pixel, ``0 <= seg < S``, non-decreasing (pixels grouped by fit).
    noise : (S, 2) float
        Noise variance ``α + β I`` per fit (shot noise grows with the signal). The weights use the
        *model* value of ``I``, updated every step: weights from the observed values would
        correlate with the noise and bias the fit.
    conic0 : (S, 5) float
        Starting ellipses ``(A, B, C, D, E)`` (:func:`point_conic_params`).
    level0, step0, sigma0 : (S,) float
        Starting outside level ``a``, step ``b`` (inside minus outside) and blur ``σ`` (fit units).
    iterations : int
        Gauss-Newton steps (the start is the dual-conic fit, within a few hundredths of a pixel).
    shading : bool
        Multiply the model by ``h = 1 + u x + v y`` (two more parameters, ``params[:, 8:10]``): a
        brightness that varies across the marker (vignetting, uneven light). Without it a gradient moves
        the fitted centre, by about ``2√π σ g r (a + b/2) / b`` for a relative gradient ``g`` per pixel, a
        radius ``r`` and blur ``σ`` (px): 0.03 px at 40 % vignetting on a 30 px disk — and the residuals
        cannot show it (it is the ellipse's own first harmonic).

    Returns
    -------
    EdgeFits
    """
    theta = np.concatenate([np.asarray(conic0, np.float64), np.c_[level0, step0, np.log(np.maximum(sigma0, 1e-6))]], axis=1)
    if shading:
        theta = np.concatenate([theta, np.zeros((theta.shape[0], 2))], axis=1)
    x, y, I, na, nb, starts, npix = _flat_inputs("fit_blurred_ellipses", x, y, intensity, seg, noise, theta.shape[0])
    return _gauss_newton(lambda th, ok_: blurred_edge_system(th, x, y, I, na, nb, starts, npix, ok_), npix, theta,
                         iterations, min_pixels=20)


def fit_textured_edges(x, y, intensity, seg, noise, conic0, level0, metal0, sigma0, *,
                       harmonics: int = 4, slope_harmonics: int | None = 1, iterations: int = 4) -> EdgeFits:
    """Weighted Gauss-Newton fits of the blurred outer edge of dark rings on textured metal, many at once.

    The ring (level ``a``) is uniform; the metal beyond it is not. Its level is a Fourier series of
    the angle ``φ`` about the starting ellipse's centre to order ``harmonics``, its radial slope ``G``
    one to order ``slope_harmonics``:

        f = a + (Σ β_k F_k(φ) + t G(φ)) Φ(-s/σ) + G(φ) σ φ_N(s/σ),   G = Σ γ_j F_j(φ),

    ``s`` the signed distance to the ellipse (positive inside, as in :func:`fit_blurred_ellipses`),
    ``t`` the distance outside the *starting* ellipse and ``φ`` fixed per pixel (the metal does not
    move with the edge), ``φ_N`` the normal density. The last term is the blur of the slope: a
    Gaussian over a step onto a sloped level. (:func:`._kernels.textured_edge_system`.)

    Why: with a uniform metal level the texture's variation along the edge pulls the ellipse. A linear
    gradient of the metal across the marker is the first harmonic of the level *and* of the slope, and
    without the blur term a slope ``G`` moves the edge by ``σ² G / M``. On the benchmark's 40 px, 45°,
    defocused markers the gradient fit of this edge chose the wrong plane solution of the inner cone
    for 11 of 60 markers; this fit for none (docs/images.md §4).

    Parameters as :func:`fit_blurred_ellipses`, and ``level0`` the ring's level, ``metal0`` the metal's
    minus the ring's. The metal's terms are first solved for linearly, then ``iterations``
    Levenberg-Marquardt steps follow. ``params`` of the result: ``(A, B, C, D, E, a, β (2 harmonics +
    1), γ (2 slope_harmonics + 1, none for ``slope_harmonics=None``), log σ)``; ``conic_cov`` is filled.
    """
    if harmonics < 0 or (slope_harmonics is not None and slope_harmonics < 0):
        raise ShapeError("fit_textured_edges: harmonics and slope_harmonics must be >= 0 (slope_harmonics None: no slope)")
    n_amp, n_slope = 2 * int(harmonics) + 1, 0 if slope_harmonics is None else 2 * int(slope_harmonics) + 1
    S = np.asarray(conic0).shape[0]
    theta = np.zeros((S, 7 + n_amp + n_slope))
    theta[:, :5] = conic0
    theta[:, 5], theta[:, 6] = level0, metal0
    theta[:, -1] = np.log(np.maximum(sigma0, 1e-6))
    ref = theta[:, :5].copy()
    x, y, I, na, nb, starts, npix = _flat_inputs("fit_textured_edges", x, y, intensity, seg, noise, S)
    return _gauss_newton(lambda th, ok_: textured_edge_system(th, x, y, I, na, nb, starts, npix, ok_, ref, n_amp, n_slope),
                         npix, theta, iterations, min_pixels=3 * theta.shape[1],
                         linear=np.arange(5, theta.shape[1] - 1))


def _flat_inputs(name, x, y, intensity, seg, noise, S):
    """Pixel arrays as float64, the per-pixel noise terms, and each fit's first pixel and pixel count."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    I = np.asarray(intensity, np.float64)
    seg = np.asarray(seg, np.intp)
    noise = np.asarray(noise, np.float64)
    na, nb = noise[seg, 0], noise[seg, 1]
    npix = np.bincount(seg, minlength=S)
    if seg.size and np.any(np.diff(seg) < 0):
        raise ShapeError(f"{name}: seg must be non-decreasing (pixels grouped by fit)")
    starts = np.concatenate([[0], np.cumsum(npix)[:-1]])
    return x, y, I, na, nb, starts, npix


def _gauss_newton(system, npix, theta, iterations, min_pixels, linear=None) -> EdgeFits:
    """Gauss-Newton on ``system(theta, ok) -> (JᵀWJ, JᵀWr, rᵀWr)`` of every fit at once (fits with more than
    ``min_pixels`` pixels); a step is kept unless the χ² grew by more than the weight change can explain (1 %).

    ``linear`` (parameter indices, or None): the model is linear in these; they are first solved for
    alone (exact for the start's nonlinear parameters), and the steps are then damped à la
    Levenberg-Marquardt (``H + λ diag H``, λ ×4 on a rejected step, ÷3 on a kept one) instead of repeating
    a rejected one.
    """
    theta, H, _, cost, ok = _gauss_newton_steps(system, npix, theta, iterations, min_pixels, linear)
    S, P = theta.shape
    c, Jc, ok_c = _centres(theta[:, :5])
    ok &= ok_c & (theta[:, 0] > 0) & (theta[:, 0] * theta[:, 2] - theta[:, 1] ** 2 > 0)
    dof = np.maximum(npix - P, 1)
    chi2 = cost / dof
    Hs = np.where(ok[:, None, None], H, np.eye(P))
    try:
        Hinv = np.linalg.inv(Hs)
    except np.linalg.LinAlgError:
        Hinv = np.linalg.pinv(Hs)
    infl = np.maximum(chi2, 1.0)[:, None, None]
    conic_cov = Hinv[:, :5, :5] * infl
    cov = np.einsum("sij,sjk,slk->sil", Jc, conic_cov, Jc)
    ok &= np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(c), axis=1)
    return EdgeFits(theta, c, cov, chi2, ok, conic_cov, H)


def _gauss_newton_steps(system, npix, theta, iterations, min_pixels, linear=None):
    """The steps of :func:`_gauss_newton`: ``(theta, H, g, cost, ok)`` after ``iterations`` steps (``H``, ``g``
    and ``cost`` at ``theta``)."""
    S, P = theta.shape
    ok = npix > min_pixels
    H, g, cost = system(theta, ok)
    lam = np.zeros(S)
    if linear is not None:
        li = np.asarray(linear)
        Hl = H[:, li[:, None], li]
        Hl = Hl + 1e-12 * np.eye(li.size) * np.diagonal(Hl, axis1=1, axis2=2)[:, None, :] + 1e-300 * np.eye(li.size)
        good = ok & np.all(np.isfinite(Hl), axis=(1, 2)) & (np.abs(np.linalg.det(Hl)) > 0)
        theta[np.ix_(np.flatnonzero(good), li)] += np.linalg.solve(Hl[good], g[good][:, li, None])[..., 0]
        H, g, cost = system(theta, ok)
        lam[:] = 1e-3
    for _ in range(iterations):
        step, good = _gauss_newton_step(H, g, ok, None if linear is None else lam)
        trial = theta + step
        Ht, gt, ct = system(trial, good)
        better = good & np.isfinite(ct) & (ct <= cost * 1.01)
        theta[better] = trial[better]
        H[better], g[better], cost[better] = Ht[better], gt[better], ct[better]
        if linear is not None:
            lam = np.where(better, lam / 3.0, lam * 4.0)
        ok &= np.isfinite(cost)
    return theta, H, g, cost, ok


def _gauss_newton_step(H, g, ok, lam=None):
    """One step ``(S, P)`` of :func:`_gauss_newton_steps` and where it was solvable ``(S,)`` (``lam``: the
    Levenberg-Marquardt damping, None for plain Gauss-Newton with a tiny ridge)."""
    S, P = g.shape
    if lam is None:
        Hd = H + np.eye(P) * (1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] + 1e-300)
    else:  # the parameters' scales differ by ~1e9 (conic vs levels): a ridge relative to each diagonal
        Hd = H + (lam + 1e-12)[:, None, None] * (np.eye(P) * np.diagonal(H, axis1=1, axis2=2)[:, None, :]) + 1e-300 * np.eye(P)
    good = ok & np.all(np.isfinite(Hd), axis=(1, 2)) & (np.abs(np.linalg.det(Hd)) > 0)
    step = np.zeros((S, P))
    step[good] = np.linalg.solve(Hd[good], g[good][..., None])[..., 0]
    return step, good


SECTORS = 24  # angular sectors of an edge for the residual covariance (12 antipodal pairs)


def sector_groups(x, y, centre, seg, sectors: int = SECTORS) -> np.ndarray:
    """Antipodal-pair sector index ``(N,)`` (``0 … sectors/2 - 1``) of every pixel or line, by its angle about
    ``centre[seg]`` ``(S, 2)``: sectors ``k`` and ``k + sectors/2`` share group ``k``."""
    c = np.asarray(centre, np.float64)[np.asarray(seg, np.intp)]
    phi = np.arctan2(np.asarray(y) - c[:, 1], np.asarray(x) - c[:, 0])
    k = np.floor((phi + np.pi) * (sectors / (2.0 * np.pi))).astype(np.intp) % sectors
    return k % (sectors // 2)


def grouped_covariance(delta: np.ndarray, groups_ok: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Delete-a-group jackknife covariance ``(S, d, d)`` from the leave-one-group-out changes ``(S, G, d)``.

    ``delta[s, g]`` is how much estimate ``s`` moves when group ``g`` of its data is left out; the groups
    must be (nearly) independent. ``V = (G - 1)/G Σ_g (δ_g - δ̄)(δ_g - δ̄)ᵀ`` over the groups used
    (``groups_ok``). Returns ``V`` and the number of groups used ``(S,)``.
    """
    d = np.asarray(delta, np.float64)
    used = np.ones(d.shape[:2], bool) if groups_ok is None else np.asarray(groups_ok, bool)
    n = used.sum(axis=1)
    mean = np.where(used[..., None], d, 0.0).sum(axis=1) / np.maximum(n, 1)[:, None]
    dc = np.where(used[..., None], d - mean[:, None], 0.0)
    V = np.einsum("sgi,sgj->sij", dc, dc) * ((n - 1) / np.maximum(n, 1))[:, None, None]
    return V, n


def residual_centre_covariance(fits: EdgeFits, x, y, intensity, seg, noise, *, sectors: int = SECTORS, textured=None):
    """Centre covariances of :func:`fit_blurred_ellipses` results from the fits' own residuals.

    The pixels of each edge are pooled in antipodal pairs of angular sectors about the fitted centre
    (:func:`sector_groups`); each pair's score ``Jᵀ W r`` moves the parameters by ``H⁻¹ Jᵀ W r`` and the
    centre by ``J_c`` of that; the delete-a-group jackknife of these (:func:`grouped_covariance`, leaving a
    pair out moves the parameters by ``(H - H_g)⁻¹ s_g``). Why pooled, and why in pairs:

    * neighbouring pixels' residuals are correlated wherever the model misfits (a texture edge, a JPEG
      block, a neighbour's ring): pooled per sector, the sectors are nearly independent, and the count of
      *sectors* is the effective number of degrees of freedom, not that of pixels;
    * a misfit that is the same in opposite sectors (a profile shape that is not Gaussian, the ellipse's
      own symmetric deviations) cancels in the centre; in one group it cancels in the group's influence
      too, so it does not count as error (a per-pixel sandwich counted it: ~20× too large on clean edges).

    With pure pixel noise of the model's variance the result equals the noise covariance ``J_c H⁻¹ J_cᵀ``
    on average. Returns ``(V (S, 2, 2), noise (S, 2, 2))``: this covariance and the noise-only one
    (not χ²-inflated), fit units. ``textured``: ``(ref (S, 5), harmonics, slope_harmonics)`` for fits of
    :func:`fit_textured_edges` (its starting ellipses and orders) instead of :func:`fit_blurred_ellipses`.
    """
    G = sectors // 2
    x, y, I, na, nb, _, npix = _flat_inputs("residual_centre_covariance", x, y, intensity, seg, noise, fits.params.shape[0])
    S = fits.params.shape[0]
    key = np.asarray(seg, np.intp) * G + sector_groups(x, y, fits.centre, seg, sectors)
    order = np.argsort(key, kind="stable")
    counts = np.bincount(key, minlength=S * G)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    theta = np.repeat(fits.params, G, axis=0)
    P = theta.shape[1]
    ok = np.repeat(fits.ok, G) & (counts > 0)
    if textured is None:
        Hg, gg, _ = blurred_edge_system(theta, x[order], y[order], I[order], na[order], nb[order], starts, counts, ok)
    else:
        ref, harm, slope = textured
        n_amp, n_slope = 2 * int(harm) + 1, 0 if slope is None else 2 * int(slope) + 1
        Hg, gg, _ = textured_edge_system(theta, x[order], y[order], I[order], na[order], nb[order], starts, counts, ok,
                                         np.repeat(np.asarray(ref, np.float64), G, axis=0), n_amp, n_slope)
    Hg, gg = Hg.reshape(S, G, P, P), gg.reshape(S, G, P)
    H = Hg.sum(axis=1)
    good = fits.ok & np.all(np.isfinite(H), axis=(1, 2))
    Hs = np.where(good[:, None, None], H, np.eye(P))
    Hinv = np.linalg.pinv(Hs)
    _, Jc, _ = _centres(fits.params[:, :5])
    # leaving group g out moves the parameters by (H - H_g)⁻¹ s_g (exact for the linearised fit), the centre by J_c of that
    Hout = Hs[:, None] - np.where(ok.reshape(S, G)[..., None, None], Hg, 0.0)
    Hout = Hout + 1e-12 * np.eye(P) * np.diagonal(Hs, axis1=1, axis2=2)[:, None, None, :]
    step = np.linalg.solve(Hout, np.where(ok.reshape(S, G)[..., None], gg, 0.0)[..., None])[..., 0]  # (S, G, P)
    V, _ = grouped_covariance(np.einsum("sik,sgk->sgi", Jc, step[..., :5]), ok.reshape(S, G))
    noise_cov = np.einsum("sij,sjk,slk->sil", Jc, Hinv[:, :5, :5], Jc)
    V[~good], noise_cov[~good] = np.inf, np.inf
    return V, noise_cov


def without_shading(fits: EdgeFits) -> EdgeFits:
    """The fits of :func:`fit_blurred_ellipses` ``(shading=True)`` with the shading held at zero.

    One constrained step from the shaded solution, ``θ₈ += H₈₈⁻¹ H₈ₛ (u, v)`` (exact for the linearised
    fit: the least-squares solution with ``u = v = 0``). ``centre_cov`` is the noise covariance
    ``J_c H₈₈⁻¹ J_cᵀ`` (not χ²-inflated); ``chi2`` is carried over.
    """
    H = fits.normal_matrix
    if fits.params.shape[1] != 10 or H is None:
        raise ShapeError("without_shading: needs fits of fit_blurred_ellipses(shading=True)")
    S = H.shape[0]
    ok = fits.ok & np.all(np.isfinite(H), axis=(1, 2))
    H88 = np.where(ok[:, None, None], H[:, :8, :8], np.eye(8))
    theta = fits.params[:, :8] + np.linalg.solve(H88, np.einsum("sij,sj->si", H[:, :8, 8:], fits.params[:, 8:])[..., None])[..., 0]
    c, Jc, ok_c = _centres(theta[:, :5])
    inv = np.linalg.pinv(H88)
    cov = np.einsum("sij,sjk,slk->sil", Jc, inv[:, :5, :5], Jc)
    ok &= ok_c & np.all(np.isfinite(cov), axis=(1, 2))
    return EdgeFits(theta, c, cov, fits.chi2, ok, inv[:, :5, :5], H88 if S else H88)


@dataclass(frozen=True)
class ShadingFits:
    """Results of :func:`fit_flat_and_shaded` for S edges: the flat model and the shaded one, each with the
    noise covariance of its centre and the covariance from its own residuals.

    Attributes
    ----------
    flat : EdgeFits
        The model without shading (8 parameters); ``centre_cov`` is the noise covariance ``J_c H⁻¹ J_cᵀ``
        (not χ²-inflated), ``chi2`` its reduced χ².
    shaded : EdgeFits
        With the shading (10 parameters); ``centre_cov`` the noise covariance likewise, ``chi2`` its own.
    flat_residual_cov, shaded_residual_cov : (S, 2, 2) float
        The sector-pair jackknife of each model's centre (:func:`residual_centre_covariance`), fit units.
    """

    flat: EdgeFits
    shaded: EdgeFits
    flat_residual_cov: np.ndarray
    shaded_residual_cov: np.ndarray


def fit_flat_and_shaded(x, y, intensity, seg, noise, conic0, level0, step0, sigma0, *, iterations: int = 2,
                        sectors: int = SECTORS) -> ShadingFits:
    """The blurred-ellipse fits of :func:`fit_blurred_ellipses` without and with the shading, and the
    residual covariance of both, for the price of the flat fit and one more pass over the pixels.

    The flat model is fitted by Gauss-Newton (``iterations`` steps, as :func:`fit_blurred_ellipses`). The last
    step's trial is evaluated by one pass of the shaded model's system at it (shading zero, where its first
    eight rows are the flat model's system), which gives, per
    antipodal sector pair (:func:`._kernels.blurred_edge_groups`), the sums that both need: the shaded fit
    is one Newton step from there (exact for the linearised fit; where the shading moves the centre by
    several σ this step leaves ~6 % of the shift, and :func:`refine_shaded` takes a second one), and the
    jackknife of either model
    (:func:`residual_centre_covariance`) comes from the same sums — the flat one's from their first eight
    rows, the shaded one's with its scores moved by the step (``s_g - H_g δ``, the linearised residuals of
    the shaded solution). The shaded fit's χ² is the flat one's less the step's reduction ``gᵀ δ``.

    Parameters and pixel order as :func:`fit_blurred_ellipses`. Returns :class:`ShadingFits`.
    """
    if iterations < 1:
        raise ShapeError(f"fit_flat_and_shaded: iterations must be >= 1, got {iterations}")
    S, G = np.asarray(conic0).shape[0], sectors // 2
    theta = np.concatenate([np.asarray(conic0, np.float64), np.c_[level0, step0, np.log(np.maximum(sigma0, 1e-6))]], axis=1)
    x, y, I, na, nb, starts, npix = _flat_inputs("fit_flat_and_shaded", x, y, intensity, seg, noise, S)
    system = lambda th, ok_: blurred_edge_system(th, x, y, I, na, nb, starts, npix, ok_)  # noqa: E731
    theta, H, g, cost, ok = _gauss_newton_steps(system, npix, theta, iterations - 1, min_pixels=20)
    # the last flat step: its trial evaluated by the grouped pass of the shaded system (shading zero), which is
    # all that the rest needs (as in :func:`_gauss_newton_steps`: kept unless χ² grew by more than 1 %)
    step, good = _gauss_newton_step(H, g, ok)
    trial = np.concatenate([theta + step, np.zeros((S, 2))], axis=1)
    Hg, gg, ct, counts = blurred_edge_groups(trial, x, y, I, na, nb, starts, npix, good, _centres(trial[:, :5])[0], G)
    better = good & np.isfinite(ct) & (ct <= cost * 1.01)
    stay = ok & ~better
    if np.any(stay):  # (rare) the step is refused: the grouped pass at the previous solution
        here = np.concatenate([theta, np.zeros((S, 2))], axis=1)
        Hg2, gg2, c2, n2 = blurred_edge_groups(here, x, y, I, na, nb, starts, npix, stay, _centres(here[:, :5])[0], G)
        Hg, gg, counts = (np.where(stay.reshape((S,) + (1,) * (a.ndim - 1)), b, a) for a, b in ((Hg, Hg2), (gg, gg2), (counts, n2)))
        trial[stay], ct[stay] = here[stay], c2[stay]
    ok &= np.isfinite(ct) & (better | stay)
    theta, cost = trial, ct
    ok &= (theta[:, 0] > 0) & (theta[:, 0] * theta[:, 2] - theta[:, 1] ** 2 > 0)
    step, centre, noise_cov, jack, gstep, ok2 = shading_models(Hg, gg, counts, ok, theta)
    H = Hg.sum(axis=1)
    chi2_f = np.where(ok, cost / np.maximum(npix - 8, 1), np.inf)
    chi2_s = np.where(ok, (cost - gstep) / np.maximum(npix - 10, 1), np.inf)
    flat_fits = EdgeFits(theta[:, :8], centre[:, 0], noise_cov[:, 0], chi2_f, ok2[:, 0], None, H[:, :8, :8])
    shaded = EdgeFits(theta + step, centre[:, 1], noise_cov[:, 1], chi2_s, ok2[:, 1], None, H)
    return ShadingFits(flat_fits, shaded, jack[:, 0], jack[:, 1])



def refine_shaded(fits: ShadingFits, which, x, y, intensity, seg, noise, *, sectors: int = SECTORS) -> ShadingFits:
    """``fits`` (:func:`fit_flat_and_shaded`) with the shaded model of the fits ``which`` (``(S,)`` bool) one
    Newton step further, its noise covariance, χ² and jackknife from one grouped pass at its solution.

    The first step starts at the flat solution, where the shading moves the centre (0.03 px at 40 %
    vignetting, several σ); the model is not linear in the conic and its weights follow the model, so one
    step leaves ~6 % of that shift (tests/markers/test_edgefit.py). Where the shaded model is the one kept,
    this second step leaves ~0.4 %. Pixel arguments as :func:`fit_flat_and_shaded`.
    """
    which = np.asarray(which, bool) & fits.shaded.ok
    if not np.any(which):
        return fits
    sh = fits.shaded
    S, G = sh.params.shape[0], sectors // 2
    x, y, I, na, nb, starts, npix = _flat_inputs("refine_shaded", x, y, intensity, seg, noise, S)
    Hg, gg, cost, counts = blurred_edge_groups(sh.params, x, y, I, na, nb, starts, npix, which, sh.centre, G)
    step, centre, noise_cov, jack, gstep, ok = shading_models(Hg, gg, counts, which & np.isfinite(cost), sh.params)
    upd = which & ok[:, 1]
    params, c, N, chi2, ok_s, H = (np.array(a, copy=True) for a in (sh.params, sh.centre, sh.centre_cov, sh.chi2, sh.ok,
                                                                     sh.normal_matrix))
    V = fits.shaded_residual_cov.copy()
    params[upd] += step[upd]
    c[upd], N[upd], V[upd] = centre[upd, 1], noise_cov[upd, 1], jack[upd, 1]
    chi2[upd] = (cost[upd] - gstep[upd]) / np.maximum(npix[upd] - 10, 1)
    H[upd] = Hg[upd].sum(axis=1)
    ok_s[which & ~ok[:, 1]] = False
    return ShadingFits(fits.flat, EdgeFits(params, c, N, chi2, ok_s, None, H), fits.flat_residual_cov, V)
