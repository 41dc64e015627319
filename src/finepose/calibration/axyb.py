"""Robot-world / hand-eye calibration: solve ``A_j X = Y B_j`` (seed 001, Eq. 1).

Naming (docs/conventions.md)::

    A_j = T_base_flange    (robot, per pose)      X = T_flange_target   (fixed, unknown)
    B_j = T_sensor_target  (sensor, per pose)     Y = T_base_sensor     (fixed, unknown)

    T_base_flange_j @ T_flange_target == T_base_sensor @ T_sensor_target_j

Split into rotation and translation (Eqs. 2-3)::

    R_Aj R_X = R_Y R_Bj
    R_Aj t_X + t_Aj = R_Y t_Bj + t_Y

Methods
-------
``"shah"``
    Shah (2013), the Kronecker-product closed form that seed 001 uses: the rotations come
    from the leading singular pair of ``sum_j R_Bj (x) R_Aj``, rescaled to unit determinant
    and orthogonalised (SVD projection); the translations then from linear least squares.
``"li"``
    Li, Wang & Wu (2010), the linear method: rotations and translations solved together from
    one linear system in 24 unknowns, rotations orthogonalised afterwards and the translations
    re-solved with the rotations held fixed.
``"refine"`` (default)
    Nonlinear least squares on SO(3) x R^3 for both unknowns, started from ``"shah"``: the
    rotation residual ``log(R_Aj R_X (R_Y R_Bj)^T)`` and the translation residual
    ``R_Aj t_X + t_Aj - R_Y t_Bj - t_Y`` are each divided by a robust (MAD) estimate of their
    scale and passed through a soft-L1 loss, so a few bad poses do not pull the answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..errors import CalibrationError, DegenerateMotionError, ShapeError
from ..geometry import (
    as_transform,
    matrix_from_rotvec,
    project_to_so3,
    rotvec_from_matrix,
    transform_from,
)
from ..utils import choose

__all__ = ["AXYBInfo", "check_motion_set", "solve_axyb"]

_METHODS = ("refine", "shah", "li")
_MAD = 1.482602218505602  # 1 / Phi^-1(3/4): MAD -> standard deviation for normal data


@dataclass(frozen=True)
class AXYBInfo:
    """Diagnostics of an ``A X = Y B`` solution.

    Attributes
    ----------
    method : str
        The method that produced ``X`` and ``Y``.
    n_poses : int
        Number of pose pairs ``J``.
    residual_rotation : (J,) float
        Angle in radians of ``R_Aj R_X (R_Y R_Bj)^T`` per pose.
    residual_translation : (J,) float
        ``|R_Aj t_X + t_Aj - R_Y t_Bj - t_Y|`` per pose, metres (base frame).
    rms_rotation, rms_translation : float
        Root-mean-square of the two residuals (rad, m).
    cov_X, cov_Y : (6, 6) float
        Linearised covariance of ``X`` and ``Y`` ordered (rotation vector, translation), rad and
        m; the rotation is a left perturbation ``R = exp([d_theta]) R_hat`` and the translation
        additive ``t = t_hat + d_t``. Scaled by the residual variance (a posteriori).
    std_X, std_Y : (6,) float
        Square roots of the diagonals of ``cov_X`` and ``cov_Y``.
    axis_spread : float
        Ratio of the second to the first singular value of the relative-rotation vectors
        ``log(R_A0^T R_Aj)``: 0 when every motion turns about one axis, about 1 when the motion
        axes cover the sphere.
    converged : bool
        Whether the nonlinear refinement converged (always True for the closed forms).
    """

    method: str
    n_poses: int
    residual_rotation: np.ndarray
    residual_translation: np.ndarray
    rms_rotation: float
    rms_translation: float
    cov_X: np.ndarray
    cov_Y: np.ndarray
    std_X: np.ndarray
    std_Y: np.ndarray
    axis_spread: float
    converged: bool


# --------------------------------------------------------------------------- validation
def _validate(A, B) -> tuple[np.ndarray, np.ndarray]:
    A = as_transform(A, "A (T_base_flange)")
    B = as_transform(B, "B (T_sensor_target)")
    if A.ndim != 3 or B.ndim != 3:
        raise ShapeError(f"A and B: expected stacks of shape (J, 4, 4), got {A.shape} and {B.shape}")
    if A.shape[0] != B.shape[0]:
        raise ShapeError(f"A and B must hold the same number of poses, got {A.shape[0]} and {B.shape[0]}")
    return A, B


def check_motion_set(A, B, *, min_poses: int = 3, min_axis_spread: float = 1e-2) -> float:
    """Check that robot motions ``A`` (and sensor poses ``B``) determine ``X`` and ``Y``.

    ``A X = Y B`` has a unique solution only if the relative motions ``A_0^-1 A_j`` turn about
    at least two non-parallel axes (the hand-eye condition of Tsai & Lenz), which needs at least
    three poses.

    Parameters
    ----------
    A, B : (J, 4, 4) float
        Robot poses ``T_base_flange`` and sensor poses ``T_sensor_target``.
    min_poses : int
        Fewest accepted poses.
    min_axis_spread : float
        Smallest accepted ratio of the second to the first singular value of the stacked
        relative-rotation vectors (see :attr:`AXYBInfo.axis_spread`).

    Returns
    -------
    float
        The axis spread.

    Raises
    ------
    DegenerateMotionError
        Too few poses, no rotation at all, or all rotations about (nearly) one axis.
    """
    A, B = _validate(A, B)
    J = A.shape[0]
    if J < min_poses:
        raise DegenerateMotionError(
            f"A X = Y B needs at least {min_poses} pose pairs with rotations about two different axes, got {J}"
        )
    spreads = []
    for name, R in (("robot (A)", A[:, :3, :3]), ("sensor (B)", B[:, :3, :3])):
        rv = rotvec_from_matrix(np.swapaxes(R[:1], -1, -2) @ R[1:])  # (J-1, 3)
        s = np.linalg.svd(rv, compute_uv=False)
        if s[0] < 1e-6:
            raise DegenerateMotionError(
                f"the {name} poses do not rotate relative to each other (largest relative rotation "
                f"{np.rad2deg(s[0]):.2e} deg): X and Y are undetermined; add poses with different orientations"
            )
        spreads.append(float(s[1] / s[0]))
    spread = min(spreads)
    if spread < min_axis_spread:
        raise DegenerateMotionError(
            f"all relative rotations are about (nearly) one axis (axis spread {spread:.1e} < {min_axis_spread:.0e}): "
            "the rotation of X about that axis and the translation along it are undetermined; "
            "add poses that rotate about a second axis"
        )
    return spread


# --------------------------------------------------------------------------- closed forms
def _translations(RA, tA, tB, RX, RY) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``t_X, t_Y`` from ``R_Aj t_X - t_Y = R_Y t_Bj - t_Aj`` (Eq. 3) with rotations fixed."""
    J = RA.shape[0]
    M = np.concatenate([RA, np.broadcast_to(-np.eye(3), (J, 3, 3))], axis=2).reshape(3 * J, 6)
    rhs = (tB @ RY.T - tA).reshape(3 * J)
    sol, *_ = np.linalg.lstsq(M, rhs, rcond=None)
    return sol[:3], sol[3:]


def _unit_det_rotation(V: np.ndarray) -> np.ndarray:
    """Scale a 3x3 matrix to determinant +1 and project it onto SO(3) (Shah 2013, Eq. 16-17)."""
    d = np.linalg.det(V)
    if abs(d) < 1e-300:
        raise CalibrationError("the Kronecker-product solution is singular: the motions do not determine X, Y")
    return project_to_so3(np.sign(d) / abs(d) ** (1.0 / 3.0) * V)


def _solve_shah(RA, tA, RB, tB):
    # R_Y = R_A R_X R_B^T  =>  vec(R_Y) = (R_B (x) R_A) vec(R_X), column-major vec.
    K = np.einsum("jab,jcd->acbd", RB, RA).reshape(9, 9)  # sum_j kron(R_Bj, R_Aj)
    U, _, Vt = np.linalg.svd(K)
    RX = _unit_det_rotation(Vt[0].reshape(3, 3, order="F"))
    RY = _unit_det_rotation(U[:, 0].reshape(3, 3, order="F"))
    tX, tY = _translations(RA, tA, tB, RX, RY)
    return RX, tX, RY, tY


def _solve_li(RA, tA, RB, tB):
    # Unknowns z = [r(R_X), r(R_Y), t_X, t_Y] with row-major r(M); r(A M B) = (A (x) B^T) r(M).
    J = RA.shape[0]
    I3 = np.eye(3)
    M = np.zeros((J, 12, 24))
    M[:, :9, :9] = np.einsum("jab,cd->jacbd", RA, I3).reshape(J, 9, 9)  # (R_A (x) I) r(R_X)
    M[:, :9, 9:18] = -np.einsum("ab,jdc->jacbd", I3, RB).reshape(J, 9, 9)  # -(I (x) R_B^T) r(R_Y)
    M[:, 9:, 9:18] = np.einsum("ab,jc->jabc", I3, tB).reshape(J, 3, 9)  # (I (x) t_B^T) r(R_Y)
    M[:, 9:, 18:21] = -RA
    M[:, 9:, 21:24] = I3
    rhs = np.zeros((J, 12))
    rhs[:, 9:] = tA
    z, *_ = np.linalg.lstsq(M.reshape(12 * J, 24), rhs.reshape(12 * J), rcond=None)
    RX = _unit_det_rotation(z[:9].reshape(3, 3))
    RY = _unit_det_rotation(z[9:18].reshape(3, 3))
    tX, tY = _translations(RA, tA, tB, RX, RY)
    return RX, tX, RY, tY


# --------------------------------------------------------------------------- refinement
def _residuals(RA, tA, RB, tB, RX, tX, RY, tY) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-vector residuals ``(J, 3)`` in rad and translation residuals ``(J, 3)`` in m."""
    r_rot = rotvec_from_matrix(RA @ RX @ np.swapaxes(RY @ RB, -1, -2))
    r_t = RA @ tX + tA - tB @ RY.T - tY
    return r_rot, r_t


def _perturbed(p, RX, tX, RY, tY):
    return (
        matrix_from_rotvec(p[0:3]) @ RX,
        tX + p[3:6],
        matrix_from_rotvec(p[6:9]) @ RY,
        tY + p[9:12],
    )


def _robust_scale(r: np.ndarray, floor: float) -> float:
    return max(_MAD * float(np.median(np.abs(r))), floor)


def _refine(RA, tA, RB, tB, RX, tX, RY, tY, *, loss: str, f_scale: float, rounds: int = 2):
    converged = True
    for _ in range(rounds):
        r_rot, r_t = _residuals(RA, tA, RB, tB, RX, tX, RY, tY)
        s_rot = _robust_scale(r_rot, 1e-12)
        s_t = _robust_scale(r_t, 1e-12)

        def fun(p, RX=RX, tX=tX, RY=RY, tY=tY, s_rot=s_rot, s_t=s_t):
            rr, rt = _residuals(RA, tA, RB, tB, *_perturbed(p, RX, tX, RY, tY))
            return np.concatenate([rr.ravel() / s_rot, rt.ravel() / s_t])

        sol = least_squares(fun, np.zeros(12), method="trf", loss=loss, f_scale=f_scale, x_scale="jac")
        converged = converged and bool(sol.success)
        RX, tX, RY, tY = _perturbed(sol.x, RX, tX, RY, tY)
    return RX, tX, RY, tY, converged


def _covariance(RA, tA, RB, tB, RX, tX, RY, tY) -> np.ndarray:
    """A-posteriori ``(12, 12)`` covariance of (X, Y) from the scale-normalised Jacobian."""
    r_rot, r_t = _residuals(RA, tA, RB, tB, RX, tX, RY, tY)
    s_rot = max(float(np.sqrt(np.mean(r_rot**2))), 1e-15)
    s_t = max(float(np.sqrt(np.mean(r_t**2))), 1e-15)
    J = RA.shape[0]
    eps = 1e-7

    def fun(p):
        rr, rt = _residuals(RA, tA, RB, tB, *_perturbed(p, RX, tX, RY, tY))
        return np.concatenate([rr.ravel() / s_rot, rt.ravel() / s_t])

    f0 = fun(np.zeros(12))
    Jac = np.empty((f0.size, 12))
    for k in range(12):
        dp = np.zeros(12)
        dp[k] = eps
        Jac[:, k] = (fun(dp) - fun(-dp)) / (2 * eps)
    dof = max(6 * J - 12, 1)
    chi2 = float(f0 @ f0) / dof
    JtJ = Jac.T @ Jac
    try:
        return chi2 * np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return np.full((12, 12), np.inf)


# --------------------------------------------------------------------------- public
def solve_axyb(
    A,
    B,
    method: str = "refine",
    *,
    loss: str = "soft_l1",
    f_scale: float = 3.0,
    min_axis_spread: float = 1e-2,
):
    """Solve ``A_j X = Y B_j`` for the hand-eye ``X`` and robot-world ``Y`` (seed 001, Eq. 1).

    Parameters
    ----------
    A : (J, 4, 4) float
        Robot poses ``T_base_flange`` (metres).
    B : (J, 4, 4) float
        Sensor poses ``T_sensor_target`` (metres), row ``j`` taken at robot pose ``A[j]``.
    method : {"refine", "shah", "li"}
        See the module docstring.
    loss : str
        ``scipy.optimize.least_squares`` loss of the refinement ("linear" for plain least squares).
    f_scale : float
        Inlier scale of the robust loss, in units of the robust residual standard deviation.
    min_axis_spread : float
        Degeneracy threshold, see :func:`check_motion_set`.

    Returns
    -------
    X : (4, 4) float
        ``T_flange_target``.
    Y : (4, 4) float
        ``T_base_sensor``.
    info : AXYBInfo
        Per-pose residuals, covariance of X and Y, and diagnostics.

    Raises
    ------
    ShapeError, InputError
        Malformed input: wrong shapes, NaN, non-rotation matrices.
    DegenerateMotionError
        Fewer than 3 poses or all rotations about one axis.
    """
    choose("method", method, _METHODS)
    A, B = _validate(A, B)
    spread = check_motion_set(A, B, min_axis_spread=min_axis_spread)
    RA, tA = A[:, :3, :3], A[:, :3, 3]
    RB, tB = B[:, :3, :3], B[:, :3, 3]
    converged = True
    if method == "li":
        RX, tX, RY, tY = _solve_li(RA, tA, RB, tB)
    else:
        RX, tX, RY, tY = _solve_shah(RA, tA, RB, tB)
        if method == "refine":
            RX, tX, RY, tY, converged = _refine(RA, tA, RB, tB, RX, tX, RY, tY, loss=loss, f_scale=f_scale)
    r_rot, r_t = _residuals(RA, tA, RB, tB, RX, tX, RY, tY)
    cov = _covariance(RA, tA, RB, tB, RX, tX, RY, tY)
    cov_X, cov_Y = cov[:6, :6].copy(), cov[6:, 6:].copy()
    rot_res = np.linalg.norm(r_rot, axis=1)
    t_res = np.linalg.norm(r_t, axis=1)
    info = AXYBInfo(
        method=method,
        n_poses=int(A.shape[0]),
        residual_rotation=rot_res,
        residual_translation=t_res,
        rms_rotation=float(np.sqrt(np.mean(rot_res**2))),
        rms_translation=float(np.sqrt(np.mean(t_res**2))),
        cov_X=cov_X,
        cov_Y=cov_Y,
        std_X=np.sqrt(np.abs(np.diag(cov_X))),
        std_Y=np.sqrt(np.abs(np.diag(cov_Y))),
        axis_spread=spread,
        converged=converged,
    )
    return transform_from(RX, tX), transform_from(RY, tY), info
