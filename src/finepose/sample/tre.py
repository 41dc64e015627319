"""Predicted target registration error of a marker layout.

When a rigid transform is fitted to markers whose positions are measured with
a localisation error (FLE), the error it makes at a point that is not a marker,
the target registration error (TRE), follows from the layout alone. Two
first-order predictions are provided:

* Fitzpatrick & West, "Predicting error in rigid-body point-based
  registration", IEEE TMI 17(5), 1998, and Fitzpatrick & West, "The
  distribution of target registration error in rigid-body point-based
  registration", IEEE TMI 20(9), 2001: for independent, identical, isotropic
  FLE and an unweighted fit,

      <TRE^2(r)> ~= <FLE^2>/N * (1 + 1/3 * sum_k d_k^2 / f_k^2),

  where ``d_k`` is the distance of the target ``r`` from principal axis ``k``
  of the marker layout (axes through the centroid) and ``f_k`` the RMS
  distance of the markers from that axis. :func:`predicted_tre_fw`.

* The general first-order covariance of a (weighted) least-squares rigid fit
  for anisotropic, heteroscedastic FLE with per-marker 3x3 covariances
  ``Sigma_i`` (the linearisation used by Danilchenko & Fitzpatrick, "General
  approach to first-order error prediction in rigid point registration",
  IEEE TMI 30(3), 2011, and Moghari & Abolmaesumi, IEEE TMI 26(3), 2007).
  Write the fitted transform as ``T_hat = Exp(delta) @ T_true`` with
  ``Exp(delta) = transform_from_rotvec(dtheta, dt)``, a world-side
  perturbation (docs/conventions.md): a point ``p`` of the frame in which the
  errors are stated moves by ``dtheta x p + dt``, so the residual of marker
  ``i`` linearises with ``J_i = [-[p_i]x, I]`` (3, 6) and, for a fit with
  weights ``W_i`` (scalar ``w_i I`` for :func:`finepose.geometry.kabsch`),

      Sigma_pose = A^-1 B A^-1,  A = sum_i J_i^T W_i J_i,  B = sum_i J_i^T W_i Sigma_i W_i J_i,
      Sigma_TRE(r) = [-[r]x, I] Sigma_pose [-[r]x, I]^T.

  With ``W_i = Sigma_i^-1`` this is ``A^-1``, the Cramer-Rao bound of the
  rigid fit. With ``Sigma_i = sigma^2 I`` and uniform weights the trace of
  ``Sigma_TRE`` equals the Fitzpatrick-West formula exactly (both are first
  order; the tests check this). :func:`pose_covariance`,
  :func:`target_covariance`, :func:`predicted_tre`.

Frames: all positions (markers ``P``, targets, covariances) are in one frame,
the frame in which the pose error is stated. For a layout study this is the
sample frame with the true pose taken as the identity; for a measured pose
pass ``apply(T_meas_ref, P_ref)`` and covariances in the measurement frame,
and ``Sigma_pose`` is then the covariance of ``delta`` in
``T_hat = transform_from_rotvec(dtheta, dt) @ T_true``.

What the model assumes: independent zero-mean FLE, errors small against the
layout (first order), exact correspondences, and reference positions that are
exact (reference-scan error adds to FLE: for isotropic errors of both sets,
``<FLE^2> = <FLE_ref^2> + <FLE_meas^2>`` to first order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import DegenerateError, InputError, ShapeError
from ..geometry import as_points, skew

__all__ = [
    "LayoutConditioning",
    "layout_conditioning",
    "pose_covariance",
    "predicted_fre_fw",
    "predicted_tre",
    "predicted_tre_fw",
    "target_covariance",
]

_COLLINEAR_TOL = 1e-6  # smallest accepted f_min / f_max (same spirit as kabsch's min_condition)


# --------------------------------------------------------------------------- layout
@dataclass(frozen=True)
class LayoutConditioning:
    """Principal-axis description of a marker layout (unweighted).

    Attributes
    ----------
    n_markers : int
        Number of markers ``N``.
    centroid : (3,) float64
        Mean marker position, metres.
    axes : (3, 3) float64
        Principal axes as rows (unit vectors, right-handed), ordered by
        decreasing spread of the markers along them.
    singular_values : (3,) float64
        Singular values of the centred ``(N, 3)`` marker matrix, metres,
        decreasing; ``singular_values / sqrt(N)`` is the RMS spread along each axis.
    rms_axis_distance : (3,) float64
        ``f_k``: RMS distance of the markers from principal axis ``k`` (through
        the centroid), metres; ``f_k^2 = s_i^2 + s_j^2`` over the two other
        axes' RMS spreads ``s``. Fitzpatrick-West's ``f_k``.
    condition_number : float
        ``max f_k / min f_k``: the square root of the condition number of the
        rotational normal matrix (the layout's inertia tensor). 1 is ideal
        (isotropic); a flat plate gives ~2; collinear markers give ``inf``.
    spread_ratio : float
        ``s_2 / s_1``: 0 for collinear markers (``KabschResult.condition``).
    planarity : float
        ``s_3 / s_1``: 0 for coplanar markers (harmless for registration, unlike
        collinearity).
    """

    n_markers: int
    centroid: np.ndarray
    axes: np.ndarray
    singular_values: np.ndarray
    rms_axis_distance: np.ndarray
    condition_number: float
    spread_ratio: float
    planarity: float


def _as_layout(P, name: str = "P") -> np.ndarray:
    P = as_points(P, name)
    if P.ndim != 2:
        raise ShapeError(f"{name}: expected marker positions with shape (N, 3), got {P.shape}")
    if P.shape[0] < 3:
        raise DegenerateError(f"{name}: a rigid registration needs at least 3 markers, got {P.shape[0]}")
    return P


def layout_conditioning(P) -> LayoutConditioning:
    """Principal axes, RMS axis distances and conditioning of a marker layout.

    Parameters
    ----------
    P : (N, 3) float
        Marker positions, metres, N >= 3.

    Returns
    -------
    LayoutConditioning

    Raises
    ------
    DegenerateError
        Fewer than 3 markers or all markers at one point.
    """
    P = _as_layout(P)
    n = P.shape[0]
    c = P.mean(axis=0)
    _, s, Vt = np.linalg.svd(P - c, full_matrices=False)  # s decreasing, rows of Vt = axes
    if s[0] <= 0:
        raise DegenerateError("P: all markers coincide; the layout has no extent")
    axes = Vt.copy()
    if np.linalg.det(axes) < 0:
        axes[2] *= -1.0
    spread2 = s**2 / n
    f = np.sqrt(spread2.sum() - spread2)  # f_k^2 = sum_{i != k} spread_i^2
    cond = float(f.max() / f.min()) if f.min() > _COLLINEAR_TOL * f.max() else float("inf")
    return LayoutConditioning(
        n_markers=n,
        centroid=c,
        axes=axes,
        singular_values=s,
        rms_axis_distance=f,
        condition_number=cond,
        spread_ratio=float(s[1] / s[0]),
        planarity=float(s[2] / s[0]),
    )


def _require_not_collinear(lc: LayoutConditioning) -> None:
    f = lc.rms_axis_distance
    if f.min() <= _COLLINEAR_TOL * f.max():
        raise DegenerateError(
            f"P: markers are collinear (spread ratio {lc.spread_ratio:.1e}): the rotation about their line "
            "is undetermined and the TRE is unbounded; add markers off that line"
        )


def _as_targets(targets) -> tuple[np.ndarray, tuple]:
    try:
        r = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"targets: expected a numeric array of shape (..., 3) ({exc})") from None
    if r.ndim < 1 or r.shape[-1] != 3:
        raise ShapeError(f"targets: expected shape (..., 3), got array with shape {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ShapeError("targets: contains NaN or infinite values")
    return r.reshape(-1, 3), r.shape[:-1]


# --------------------------------------------------------------------------- Fitzpatrick-West
def predicted_tre_fw(P, targets, fle_rms) -> np.ndarray:
    """RMS target registration error predicted by Fitzpatrick & West (1998).

    Parameters
    ----------
    P : (N, 3) float
        Marker positions, metres, N >= 3, not collinear.
    targets : (..., 3) float
        Target points, metres, same frame as ``P``.
    fle_rms : float
        RMS fiducial localisation error, metres: ``sqrt(<FLE^2>)``, the 3-D
        RMS (``sqrt(3) * sigma`` for per-axis standard deviation ``sigma``).
        Assumed identical, isotropic and independent for all markers; the fit
        unweighted.

    Returns
    -------
    (...,) float64
        ``sqrt(<TRE^2(r)>)`` in metres for each target.

    Raises
    ------
    DegenerateError
        Fewer than 3 markers, or collinear markers.
    InputError
        ``fle_rms`` negative or not finite.
    """
    lc = layout_conditioning(P)
    _require_not_collinear(lc)
    fle = float(fle_rms)
    if not np.isfinite(fle) or fle < 0:
        raise InputError(f"fle_rms: expected a non-negative RMS error in metres, got {fle_rms!r}")
    r, lead = _as_targets(targets)
    u = (r - lc.centroid) @ lc.axes.T  # (T, 3) target in principal-axis coordinates
    d2 = np.sum(u**2, axis=1, keepdims=True) - u**2  # (T, 3) squared distance from each axis
    f2 = lc.rms_axis_distance**2
    tre2 = fle**2 / lc.n_markers * (1.0 + np.sum(d2 / f2, axis=1) / 3.0)  # FW 1998: <FLE^2>/N (1 + 1/3 sum d_k^2/f_k^2)
    return np.sqrt(tre2).reshape(lead)


def predicted_fre_fw(n_markers: int, fle_rms) -> float:
    """Expected RMS fiducial registration error (fit residual), Fitzpatrick & West (1998).

    ``<FRE^2> ~= (1 - 2/N) <FLE^2>`` for isotropic FLE and an unweighted fit
    (the 3N residuals lose 6 degrees of freedom to the pose).
    Invert it to estimate the FLE from an observed fit residual:
    ``fle_rms ~= fre_rms / sqrt(1 - 2/N)``.

    Parameters
    ----------
    n_markers : int
        Number of markers ``N`` >= 3.
    fle_rms : float
        RMS fiducial localisation error, metres.

    Returns
    -------
    float
        ``sqrt(<FRE^2>)`` in metres; comparable with ``KabschResult.rms`` of an unweighted fit.
    """
    if int(n_markers) != n_markers or n_markers < 3:
        raise InputError(f"n_markers: expected an integer >= 3, got {n_markers!r}")
    fle = float(fle_rms)
    if not np.isfinite(fle) or fle < 0:
        raise InputError(f"fle_rms: expected a non-negative RMS error in metres, got {fle_rms!r}")
    return fle * float(np.sqrt(1.0 - 2.0 / n_markers))


# --------------------------------------------------------------------------- general covariance form
def _as_psd_stack(C, n: int, name: str) -> np.ndarray:
    try:
        C = np.asarray(C, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected a numeric array ({exc})") from None
    if C.shape == (3, 3):
        C = np.broadcast_to(C, (n, 3, 3))
    if C.shape != (n, 3, 3):
        raise ShapeError(f"{name}: expected shape (3, 3) or ({n}, 3, 3), got array with shape {C.shape}")
    if not np.all(np.isfinite(C)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    scale = np.abs(C).max(initial=0.0)
    asym = np.abs(C - np.swapaxes(C, -1, -2)).max(initial=0.0)
    if asym > 1e-9 * scale:
        raise InputError(f"{name}: matrices must be symmetric (max asymmetry {asym:.2e})")
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    eig_min = np.linalg.eigvalsh(C).min(initial=0.0)
    if eig_min < -1e-12 * scale:
        raise InputError(f"{name}: matrices must be positive semi-definite (smallest eigenvalue {eig_min:.2e})")
    return C


def _weights(weights, n: int) -> np.ndarray:
    """(N, 3, 3) weight matrices from None (uniform), (N,) scalars or (N, 3, 3) matrices."""
    if weights is None:
        return np.broadcast_to(np.eye(3), (n, 3, 3))
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == (n,):
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError(f"weights: expected {n} non-negative finite values")
        return w[:, None, None] * np.eye(3)
    if w.shape == (n, 3, 3):
        return _as_psd_stack(w, n, "weights")
    raise ShapeError(f"weights: expected shape ({n},) or ({n}, 3, 3), got {w.shape}")


def _centred_pose_covariance(P, point_covariances, weights):
    """Pose covariance for the perturbation about the centroid ``c``: returns ``(c, S)``."""
    P = _as_layout(P)
    n = P.shape[0]
    C = _as_psd_stack(point_covariances, n, "point_covariances")
    W = _weights(weights, n)
    if np.count_nonzero(np.trace(W, axis1=1, axis2=2) > 0) < 3:
        raise DegenerateError("weights: a rigid fit needs at least 3 markers with positive weight")
    c = P.mean(axis=0)
    # Centre for conditioning; the result is moved back to the origin by the caller.
    J = np.zeros((n, 3, 6))
    J[:, :, :3] = -skew(P - c)  # d(residual)/d(dtheta) = -[p]x
    J[:, :, 3:] = np.eye(3)
    WJ = W @ J  # (N, 3, 6)
    A = np.einsum("nki,nkj->ij", J, WJ)  # sum J^T W J
    B = np.einsum("nki,nkl,nlj->ij", WJ, C, WJ)  # sum J^T W Sigma W J
    d = np.sqrt(np.diag(A))
    if np.any(d <= 0):
        raise DegenerateError("P: the weighted markers do not determine the pose (zero normal-matrix diagonal)")
    An = A / np.outer(d, d)  # scale-free conditioning check (m and rad mixed)
    if np.linalg.cond(An) > 1e12:
        raise DegenerateError(
            "P: the (weighted) markers are collinear or too few: the rotation about their line is undetermined; "
            "add markers off that line"
        )
    Ainv = np.linalg.inv(An) / np.outer(d, d)
    S = Ainv @ B @ Ainv
    return c, 0.5 * (S + S.T)


def pose_covariance(P, point_covariances, *, weights=None) -> np.ndarray:
    """First-order covariance of a rigid fit's pose error from marker localisation error.

    Parameters
    ----------
    P : (N, 3) float
        Marker positions, metres, N >= 3, not collinear, in the frame where the
        errors are stated (see the module docstring).
    point_covariances : (N, 3, 3) or (3, 3) float
        Covariance of each marker's localisation error, m^2 (one matrix for all
        markers if (3, 3)); symmetric positive semi-definite.
    weights : None, (N,) or (N, 3, 3) float, keyword-only
        Weights of the least-squares fit: None is the uniform fit
        (``kabsch(P, Q)``), (N,) scalars are ``kabsch(P, Q, weights)``, (N, 3, 3)
        matrices a generalised fit minimising ``sum e_i^T W_i e_i`` (with
        ``W_i = Sigma_i^-1`` the result is the Cramer-Rao bound).

    Returns
    -------
    (6, 6) float64
        Covariance of ``delta = (dtheta, dt)`` (rad, m), with
        ``T_hat = transform_from_rotvec(dtheta, dt) @ T_true`` (world-side
        perturbation, rotation about the frame origin).

    Raises
    ------
    DegenerateError
        Fewer than 3 weighted markers, or collinear markers.
    ShapeError, InputError
        Malformed covariances or weights.
    """
    c, S = _centred_pose_covariance(P, point_covariances, weights)
    # About the origin: dt = dt_c + [c]x dtheta, since dtheta x (p - c) + dt_c = dtheta x p + dt.
    G = np.eye(6)
    G[3:, :3] = skew(c)
    out = G @ S @ G.T
    return 0.5 * (out + out.T)


def target_covariance(P, targets, point_covariances, *, weights=None) -> np.ndarray:
    """First-order covariance of the registration error at target points.

    ``Sigma_TRE(r) = [-[r]x, I] Sigma_pose [-[r]x, I]^T`` (see :func:`pose_covariance`).

    Parameters
    ----------
    P : (N, 3) float
        Marker positions, metres.
    targets : (..., 3) float
        Target points, metres, same frame as ``P``.
    point_covariances : (N, 3, 3) or (3, 3) float
        Marker localisation covariances, m^2.
    weights : None, (N,) or (N, 3, 3) float, keyword-only
        Fit weights, as in :func:`pose_covariance`.

    Returns
    -------
    (..., 3, 3) float64
        Covariance of the error at each target, m^2.
    """
    c, S = _centred_pose_covariance(P, point_covariances, weights)
    r, lead = _as_targets(targets)
    J = np.zeros((r.shape[0], 3, 6))
    J[:, :, :3] = -skew(r - c)
    J[:, :, 3:] = np.eye(3)
    out = J @ S @ np.swapaxes(J, -1, -2)  # (T, 3, 3)
    out = 0.5 * (out + np.swapaxes(out, -1, -2))
    return out.reshape(lead + (3, 3))


def predicted_tre(P, targets, point_covariances, *, weights=None) -> np.ndarray:
    """RMS target registration error ``sqrt(trace Sigma_TRE(r))`` from the covariance form.

    Same parameters as :func:`target_covariance`; returns ``(...,)`` metres.
    For ``point_covariances = (fle_rms**2 / 3) * I`` and uniform weights it
    equals :func:`predicted_tre_fw`.
    """
    cov = target_covariance(P, targets, point_covariances, weights=weights)
    return np.sqrt(np.maximum(np.trace(cov, axis1=-2, axis2=-1), 0.0))
