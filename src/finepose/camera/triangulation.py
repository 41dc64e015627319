"""Multi-view triangulation: DLT start, batched Gauss-Newton on the reprojection error, 3×3 covariance.

For a point ``X`` (rig frame) seen by cameras ``c`` with centre covariances
``Σ_c`` (px²), the estimate minimises ``Σ_c r_cᵀ Σ_c⁻¹ r_c`` with
``r_c = uv_c - π_c(R_c X + t_c)``. To first order its covariance is
``(Σ_c J_cᵀ Σ_c⁻¹ J_c)⁻¹`` with ``J_c = ∂π_c/∂X`` (Hartley & Zisserman 2004,
*Multiple View Geometry*, 2nd ed., section 5.2: backward propagation of
covariance). The linear start is HZ section 12.2 (homogeneous DLT) on
undistorted normalised coordinates; ``two_view_optimal`` is Hartley & Sturm's
optimal two-view method (HZ Algorithm 12.1, via ``cv2.correctMatches``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from .model import _distort_jac, _distort_xy, _undistort_core
from .rig import CameraRig

__all__ = ["TriangulationResult", "triangulate", "two_view_optimal", "normalized_observations"]

REASON_FEW_VIEWS = "seen by fewer than 2 cameras"
REASON_PARALLEL = "parallel rays"
REASON_BEHIND = "behind camera"
REASON_DIVERGED = "refinement did not converge"


@dataclass(frozen=True)
class TriangulationResult:
    """Triangulated points with covariances and diagnostics.

    Attributes
    ----------
    points : (K, 3) float
        Rig-frame points, metres (only the accepted ones).
    covariances : (K, 3, 3) float
        First-order covariances, m², propagated from the 2D centre covariances.
    index : (K,) int
        Row of each accepted point in the input ``uv``.
    observed : (K, C) bool
        Which cameras were used for each point.
    reprojection_px : (K, C) float
        Reprojection error magnitude in pixels (0 where not observed).
    chi2 : (K,) float
        ``Σ_c r_cᵀ Σ_c⁻¹ r_c`` at the solution (χ² with 2·n_views - 3 dof if the covariances are right).
    rejected : tuple of (int, str)
        Input rows that gave no point, with the reason.
    optimal_difference_m : (K,) float or None
        With ``check_optimal=True``: distance to the Hartley-Sturm optimal
        two-view point for points seen by exactly two cameras (NaN otherwise).
    iterations : int
        Gauss-Newton iterations performed.
    """

    points: np.ndarray
    covariances: np.ndarray
    index: np.ndarray
    observed: np.ndarray
    reprojection_px: np.ndarray
    chi2: np.ndarray
    rejected: tuple
    optimal_difference_m: np.ndarray | None
    iterations: int

    @property
    def n_views(self) -> np.ndarray:
        """(K,) number of cameras used per point."""
        return self.observed.sum(axis=1)

    @property
    def sigmas(self) -> np.ndarray:
        """(K, 3) standard deviations along rig x, y, z, metres."""
        return np.sqrt(np.diagonal(self.covariances, axis1=1, axis2=2))


def _check_rig(rig) -> CameraRig:
    if not isinstance(rig, CameraRig):
        raise InputError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    return rig


def _covariances(uv_shape, cov_uv, sigma_px) -> np.ndarray:
    M, C = uv_shape[:2]
    if cov_uv is not None and sigma_px is not None:
        raise InputError("give either cov_uv or sigma_px, not both")
    if cov_uv is not None:
        cov = np.asarray(cov_uv, dtype=np.float64)
        if cov.shape != (M, C, 2, 2):
            raise ShapeError(f"cov_uv: expected shape ({M}, {C}, 2, 2) px², got {cov.shape}")
        return cov
    s = 1.0 if sigma_px is None else np.asarray(sigma_px, dtype=np.float64)
    s = np.broadcast_to(s, (M, C))
    if np.any(~np.isfinite(s)) or np.any(s <= 0):
        raise InputError("sigma_px: centre standard deviations must be positive pixels")
    return (s**2)[..., None, None] * np.eye(2)


def normalized_observations(rig: CameraRig, uv: np.ndarray, mask: np.ndarray, *, tol_px: float = 1e-6):
    """Undistorted normalised coordinates ``(M, C, 2)`` of observed pixels ``(M, C, 2)``; converged mask ``(M, C)``.

    All cameras are undistorted in one batched Newton solve.
    """
    st = rig.stacked
    uvz = np.where(mask[..., None], uv, 0.0)
    yt = (uvz[..., 1] - st["cy"]) / st["fy"]
    xt = (uvz[..., 0] - st["cx"] - st["skew"] * yt) / st["fx"]
    x, y, ok, _ = _undistort_core(st["dist"], st["fx"], st["fy"], st["skew"], xt, yt, tol_px=tol_px, max_iter=50)
    return np.stack([x, y], axis=-1), mask & ok


def _dlt(T: np.ndarray, xy: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Homogeneous DLT (HZ 12.2) on normalised coordinates; returns (M, 3) points and (M,) |w| of the solution."""
    P = T[:, :3, :]  # (C, 3, 4) normalised projection matrices [R | t]
    A1 = xy[..., 0:1] * P[None, :, 2, :] - P[None, :, 0, :]  # (M, C, 4)
    A2 = xy[..., 1:2] * P[None, :, 2, :] - P[None, :, 1, :]
    w = mask[..., None].astype(np.float64)
    A = np.concatenate([A1 * w, A2 * w], axis=1)  # (M, 2C, 4)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1, :]
    scale = np.abs(Xh[:, 3])
    safe = np.where(scale < 1e-15, 1.0, Xh[:, 3])
    return Xh[:, :3] / safe[:, None], scale


def _max_ray_angle(rig: CameraRig, xy: np.ndarray, mask: np.ndarray) -> np.ndarray:
    R = rig.T_cam_rig[:, :3, :3]  # (C, 3, 3)
    d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    d = np.einsum("cji,mcj->mci", R, d)  # rig-frame directions R_cᵀ d
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    cosang = np.einsum("mci,mdi->mcd", d, d)
    both = mask[:, :, None] & mask[:, None, :]
    cosang = np.where(both, cosang, 1.0)
    return np.arccos(np.clip(cosang.min(axis=(1, 2)), -1.0, 1.0))


def _gauss_newton(rig, X, uv, W, mask, *, max_iter: int, tol_m: float):
    """Batched Gauss-Newton on all points and cameras at once.

    Returns X, H (normal matrix at the last evaluation), chi2, residual norms, depths, iterations.
    The last evaluation is at most one step (< ``tol_m`` once converged) before ``X``.
    """
    M = X.shape[0]
    active = np.ones(M, dtype=bool)
    it = 0
    for it in range(1, max_iter + 1):
        H, g, chi2, res, depth = _normal_equations(rig, X, uv, W, mask)
        # A tiny ridge keeps degenerate rows solvable (they are rejected by the caller).
        Hs = H + np.eye(3) * (1e-30 + 1e-12 * np.trace(H, axis1=1, axis2=2))[:, None, None]
        dX = np.linalg.solve(Hs, g[..., None])[..., 0]
        dX[~active] = 0.0
        X = X + dX
        active &= np.linalg.norm(dX, axis=1) > tol_m
        if not np.any(active):
            return X, H, chi2, res, depth, it
    H, g, chi2, res, depth = _normal_equations(rig, X, uv, W, mask)
    return X, H, chi2, res, depth, it


def _normal_equations(rig, X, uv, W, mask):
    """Dense (M points × C cameras) reprojection residuals and normal equations; unobserved views weigh 0."""
    st = rig.stacked
    R, t = st["R"], st["t"]
    Pc = np.einsum("cij,mj->mci", R, X) + t  # (M, C, 3)
    depth = np.where(mask, Pc[..., 2], np.inf)
    z = np.where(mask & (Pc[..., 2] > 1e-9), Pc[..., 2], 1.0)
    iz = 1.0 / z
    x, y = Pc[..., 0] * iz, Pc[..., 1] * iz
    xd, yd = _distort_xy(st["dist"], x, y)
    j00, j01, j10, j11 = _distort_jac(st["dist"], x, y)
    fx, fy, sk = st["fx"], st["fy"], st["skew"]
    ru = np.where(mask, uv[..., 0] - (fx * xd + sk * yd + st["cx"]), 0.0)
    rv = np.where(mask, uv[..., 1] - (fy * yd + st["cy"]), 0.0)
    # d(u, v)/d(x, y) then d(x, y)/d(P_cam): (M, C, 2, 3)
    a00, a01 = fx * j00 + sk * j10, fx * j01 + sk * j11
    a10, a11 = fy * j10, fy * j11
    J = np.empty(Pc.shape[:2] + (2, 3))
    J[..., 0, 0], J[..., 0, 1] = a00 * iz, a01 * iz
    J[..., 0, 2] = -(a00 * x + a01 * y) * iz
    J[..., 1, 0], J[..., 1, 1] = a10 * iz, a11 * iz
    J[..., 1, 2] = -(a10 * x + a11 * y) * iz
    J = J @ R  # d uv / d X_rig
    Wm = W * mask[..., None, None]
    r = np.stack([ru, rv], axis=-1)
    JtW = np.swapaxes(J, -1, -2) @ Wm  # (M, C, 3, 2)
    H = np.einsum("mcij,mcjk->mik", JtW, J)
    g = np.einsum("mcij,mcj->mi", JtW, r)
    chi2 = np.einsum("mci,mcij,mcj->m", r, Wm, r)
    res = np.sqrt(ru * ru + rv * rv)
    return H, g, chi2, res, depth


def triangulate(
    rig: CameraRig,
    uv,
    *,
    cov_uv=None,
    sigma_px=None,
    min_ray_angle_rad: float = np.deg2rad(1.0),
    max_iter: int = 20,
    tol_m: float = 1e-12,
    check_optimal: bool = False,
) -> TriangulationResult:
    """Triangulate points seen by two or more cameras of a rig.

    Parameters
    ----------
    rig : CameraRig
        ``C`` cameras (the estimated calibration).
    uv : (M, C, 2) float
        Pixel centres of ``M`` points in each camera; NaN where a camera does not see the point.
    cov_uv : (M, C, 2, 2) float, optional
        Centre covariances in px² (entries for unobserved views are ignored).
    sigma_px : float or (M, C) float, optional
        Isotropic centre standard deviations in px instead of ``cov_uv``
        (default 1 px: the covariance then scales with the true σ²).
    min_ray_angle_rad : float
        Points whose most divergent pair of rays is closer to parallel are rejected.
    max_iter, tol_m : int, float
        Gauss-Newton iteration limit and step tolerance (metres).
    check_optimal : bool
        Also compute the Hartley-Sturm optimal two-view point for two-view points
        and report the distance in ``optimal_difference_m``.

    Returns
    -------
    TriangulationResult
        Rows that cannot be triangulated (fewer than 2 views, parallel rays,
        behind a camera) are listed in ``rejected`` with the reason.
    """
    rig = _check_rig(rig)
    uv = np.asarray(uv, dtype=np.float64)
    C = len(rig)
    if uv.ndim != 3 or uv.shape[1:] != (C, 2):
        raise ShapeError(f"uv: expected shape (M, {C}, 2) for a rig of {C} cameras, got {uv.shape}")
    M = uv.shape[0]
    mask = np.isfinite(uv).all(axis=-1)
    cov = _covariances(uv.shape, cov_uv, sigma_px)
    covm = np.where(mask[..., None, None], cov, np.eye(2))
    if not np.all(np.isfinite(covm)) or np.any(np.linalg.det(covm) <= 0):
        raise InputError("cov_uv: centre covariances must be finite and positive definite")
    W = np.linalg.inv(covm)
    uvz = np.where(mask[..., None], uv, 0.0)

    xy, mask = normalized_observations(rig, uvz, mask)
    reasons = np.array([""] * M, dtype=object)
    n_views = mask.sum(axis=1)
    reasons[n_views < 2] = REASON_FEW_VIEWS
    live = n_views >= 2

    X = np.zeros((M, 3))
    if np.any(live):
        X_dlt, wabs = _dlt(rig.T_cam_rig, xy[live], mask[live])
        ang = _max_ray_angle(rig, xy[live], mask[live])
        parallel = (ang < min_ray_angle_rad) | (wabs < 1e-12)
        idx = np.nonzero(live)[0]
        for k in idx[parallel]:
            reasons[k] = f"{REASON_PARALLEL} (largest angle between rays {np.rad2deg(ang[idx == k][0]):.3g}° < {np.rad2deg(min_ray_angle_rad):.3g}°)"
        X[live] = X_dlt
        live[idx[parallel]] = False
        # Points behind a camera at the linear solution.
        if np.any(live):
            d0 = np.einsum("cij,mj->mci", rig.T_cam_rig[:, :3, :3], X[live]) + rig.T_cam_rig[None, :, :3, 3]
            behind = ((d0[..., 2] <= 0) & mask[live]).any(axis=1)
            li = np.nonzero(live)[0]
            for k in li[behind]:
                cams = [rig[c].name for c in range(C) if mask[k, c] and d0[li == k][0][c, 2] <= 0]
                reasons[k] = f"{REASON_BEHIND} {', '.join(cams)}"
            live[li[behind]] = False

    it = 0
    if np.any(live):
        Xl, H, chi2, res, depth, it = _gauss_newton(
            rig, X[live], uvz[live], W[live], mask[live], max_iter=max_iter, tol_m=tol_m
        )
        li = np.nonzero(live)[0]
        bad_depth = ((depth <= 0) & mask[live]).any(axis=1)
        bad_num = ~np.isfinite(Xl).all(axis=1) | ~np.isfinite(chi2)
        for n, k in enumerate(li):
            if bad_depth[n]:
                cams = [rig[c].name for c in range(C) if mask[k, c] and depth[n, c] <= 0]
                reasons[k] = f"{REASON_BEHIND} {', '.join(cams)} after refinement"
            elif bad_num[n]:
                reasons[k] = REASON_DIVERGED
        keep = ~(bad_depth | bad_num)
        X[li] = np.where(np.isfinite(Xl), Xl, 0.0)
        Hk = H[keep]
        covX = np.linalg.inv(Hk)
        covX = 0.5 * (covX + np.swapaxes(covX, 1, 2))
        sel = li[keep]
        resk = res[keep]
        chi2k = chi2[keep]
    else:
        sel = np.zeros(0, dtype=int)
        covX = np.zeros((0, 3, 3))
        resk = np.zeros((0, C))
        chi2k = np.zeros(0)

    opt = None
    if check_optimal:
        opt = np.full(sel.size, np.nan)
        for n, k in enumerate(sel):
            cams = np.nonzero(mask[k])[0]
            if cams.size == 2:
                i, j = cams
                Xo = two_view_optimal(rig, i, j, uvz[k, i][None], uvz[k, j][None])
                opt[n] = float(np.linalg.norm(Xo[0] - X[k]))

    rejected = tuple((int(k), str(reasons[k])) for k in range(M) if reasons[k])
    return TriangulationResult(
        points=X[sel].copy(),
        covariances=covX,
        index=sel,
        observed=mask[sel].copy(),
        reprojection_px=resk,
        chi2=chi2k,
        rejected=rejected,
        optimal_difference_m=opt,
        iterations=int(it),
    )


def two_view_optimal(rig: CameraRig, i: int, j: int, uv_i, uv_j) -> np.ndarray:
    """Hartley-Sturm optimal two-view triangulation (HZ Algorithm 12.1) of ``N`` correspondences.

    The pixels are undistorted to an ideal pinhole image with each camera's
    ``K``; ``cv2.correctMatches`` moves them onto a pair of corresponding
    epipolar lines with the least squared image distance; the corrected rays
    then intersect exactly and are triangulated linearly. Without lens
    distortion and with equal isotropic centre noise this is the maximum
    likelihood two-view point, the same optimum ``triangulate`` reaches.

    Parameters
    ----------
    uv_i, uv_j : (N, 2) float
        Pixels in cameras ``i`` and ``j``.

    Returns
    -------
    (N, 3) float
        Rig-frame points, metres.
    """
    import cv2

    rig = _check_rig(rig)
    uv_i = np.asarray(uv_i, dtype=np.float64).reshape(-1, 2)
    uv_j = np.asarray(uv_j, dtype=np.float64).reshape(-1, 2)
    if uv_i.shape != uv_j.shape:
        raise ShapeError(f"uv_i and uv_j must have the same shape, got {uv_i.shape} and {uv_j.shape}")
    Ki, Kj = rig[i].intrinsics.K, rig[j].intrinsics.K
    xy, _ = normalized_observations(rig, _place(len(rig), i, j, uv_i, uv_j), _mask(len(rig), i, j, uv_i.shape[0]))
    xi, xj = xy[:, i], xy[:, j]
    pi = xi @ Ki[:2, :2].T + Ki[:2, 2]
    pj = xj @ Kj[:2, :2].T + Kj[:2, 2]
    F = np.linalg.inv(Kj).T @ rig.essential(i, j) @ np.linalg.inv(Ki)
    # The optimum is invariant to a similarity of the image coordinates; centring and
    # scaling by the focal length keeps the sextic's coefficients well above DBL_EPSILON.
    Ai = np.array([[np.sqrt(Ki[0, 0] * Ki[1, 1]), 0, Ki[0, 2]], [0, np.sqrt(Ki[0, 0] * Ki[1, 1]), Ki[1, 2]], [0, 0, 1]])
    Aj = np.array([[np.sqrt(Kj[0, 0] * Kj[1, 1]), 0, Kj[0, 2]], [0, np.sqrt(Kj[0, 0] * Kj[1, 1]), Kj[1, 2]], [0, 0, 1]])
    Fq = Aj.T @ F @ Ai
    Fq /= np.linalg.norm(Fq)
    qi = (pi - Ai[:2, 2]) / Ai[0, 0]
    qj = (pj - Aj[:2, 2]) / Aj[0, 0]
    ci, cj = cv2.correctMatches(Fq, qi[None], qj[None])
    ci, cj = ci[0] * Ai[0, 0] + Ai[:2, 2], cj[0] * Aj[0, 0] + Aj[:2, 2]
    Kii, Kji = np.linalg.inv(Ki), np.linalg.inv(Kj)
    ni = ci @ Kii[:2, :2].T + Kii[:2, 2]
    nj = cj @ Kji[:2, :2].T + Kji[:2, 2]
    T = rig.T_cam_rig[[i, j]]
    X, _ = _dlt(T, np.stack([ni, nj], axis=1), np.ones((ni.shape[0], 2), dtype=bool))
    return X


def _place(C, i, j, uv_i, uv_j):
    uv = np.zeros((uv_i.shape[0], C, 2))
    uv[:, i], uv[:, j] = uv_i, uv_j
    return uv


def _mask(C, i, j, n):
    m = np.zeros((n, C), dtype=bool)
    m[:, [i, j]] = True
    return m
