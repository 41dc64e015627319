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
from ._kernels import blurred_edge_system
from .conic import duals_from_params

__all__ = ["EdgeFits", "fit_blurred_ellipses", "point_conic_params"]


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
    """

    params: np.ndarray
    centre: np.ndarray
    centre_cov: np.ndarray
    chi2: np.ndarray
    ok: np.ndarray

    def dual_params(self) -> np.ndarray:
        """``(S, 5)`` dual-conic parameters (:func:`.conic.solve_dual_conics` convention, ``C*_33 = 1``)."""
        C = _point_conics(self.params[:, :5])
        F = np.linalg.inv(np.where(self.ok[:, None, None], C, np.diag([1.0, 1.0, -1.0])))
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
                         iterations: int = 2) -> EdgeFits:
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

    Returns
    -------
    EdgeFits
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    I = np.asarray(intensity, np.float64)
    seg = np.asarray(seg, np.intp)
    noise = np.asarray(noise, np.float64)
    na, nb = noise[seg, 0], noise[seg, 1]
    S = conic0.shape[0]
    theta = np.concatenate([np.asarray(conic0, np.float64), np.c_[level0, step0, np.log(np.maximum(sigma0, 1e-6))]], axis=1)
    npix = np.bincount(seg, minlength=S)
    if seg.size and np.any(np.diff(seg) < 0):
        raise ShapeError("fit_blurred_ellipses: seg must be non-decreasing (pixels grouped by fit)")
    starts = np.concatenate([[0], np.cumsum(npix)[:-1]])
    ok = npix > 20
    H, g, cost = blurred_edge_system(theta, x, y, I, na, nb, starts, npix, ok)
    for _ in range(iterations):
        Hd = H + np.eye(8) * (1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] + 1e-300)
        good = ok & np.all(np.isfinite(Hd), axis=(1, 2)) & (np.abs(np.linalg.det(Hd)) > 0)
        step = np.zeros((S, 8))
        step[good] = np.linalg.solve(Hd[good], g[good][..., None])[..., 0]
        trial = theta + step
        Ht, gt, ct = blurred_edge_system(trial, x, y, I, na, nb, starts, npix, good)
        # accept unless the χ² grew by more than the weight change can explain (1 %)
        better = good & np.isfinite(ct) & (ct <= cost * 1.01)
        theta[better] = trial[better]
        H[better], g[better], cost[better] = Ht[better], gt[better], ct[better]
        ok &= np.isfinite(cost)
    c, Jc, ok_c = _centres(theta[:, :5])
    ok &= ok_c & (theta[:, 0] > 0) & (theta[:, 0] * theta[:, 2] - theta[:, 1] ** 2 > 0)
    dof = np.maximum(npix - 8, 1)
    chi2 = cost / dof
    Hs = np.where(ok[:, None, None], H, np.eye(8))
    try:
        Hinv = np.linalg.inv(Hs)
    except np.linalg.LinAlgError:
        Hinv = np.linalg.pinv(Hs)
    cov = np.einsum("sij,sjk,slk->sil", Jc, Hinv[:, :5, :5], Jc) * np.maximum(chi2, 1.0)[:, None, None]
    ok &= np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(c), axis=1)
    return EdgeFits(theta, c, cov, chi2, ok)
