"""Restoration of Rigid Body Condition (RRBC): static pose-correction maps (seed 001, section 3).

Fiducial poses are known in both frames: the robot's own pose ``A_j = T_base_flange`` (from its
kinematic model and joints ``q_j``) and the sensor's ``B_j = T_sensor_target``. With ``X =
T_flange_target`` and ``Y = T_base_sensor`` from ``A X = Y B`` (:func:`finepose.calibration.solve_axyb`),
a pose seen by the sensor maps into the robot frame as (Eqs. 8-9)::

    T~ = Y B X^-1,   i.e.   A~ = R_Y R_B R_X^T,   a~ = R_Y b + y - A~ x

Each fiducial gives the small correction that takes its sensor-derived pose onto its robot pose,
and a target's correction is the inverse-joint-distance-weighted mean of its fiducials'
corrections (Eqs. 6-7, 14-15). The corrected target is ``(Lambda_a A~, a~ + lambda_a)`` and its
errors against the robot pose are Eqs. 10-13.

Sign convention (deviation from the printed equations)
------------------------------------------------------
As printed, Eq. (4) ``Lambda_j = Y B_j X^T A_j^T`` equals ``A~_j A_j^T`` and Eq. (5) is the
sensor-minus-robot position of the *target point*; inserted into Eqs. (12)-(13) they double the
error instead of removing it (at a fiducial itself, ``Lambda_j A~_j A_j^T = (A~_j A_j^T)^2``).
Here the corrections are defined so that they are exact at every fiducial, which is what the
text describes and what Eqs. (6)-(13) need::

    Lambda_j = A_j A~_j^T = (Y B_j X^T A_j^T)^T        # Eq. (4), transposed
    lambda_j = a_j - a~_j                               # Eq. (5), at the flange, robot minus sensor

Eqs. (6)-(15) are used exactly as printed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import as_transform, compose, invert, project_to_so3, rotation_angle, transform_from

__all__ = [
    "RRBC",
    "RRBCCorrection",
    "RRBCResult",
    "fiducial_corrections",
    "interpolate_corrections",
    "inverse_distance_weights",
    "pose_errors",
    "reduction",
    "sensor_to_robot",
]


# --------------------------------------------------------------------------- equations
def sensor_to_robot(B, X, Y) -> np.ndarray:
    """Map sensor poses into the robot frame, ``T~ = Y B X^-1`` (Eqs. 8-9).

    Parameters
    ----------
    B : (..., 4, 4) float
        ``T_sensor_target``, metres.
    X : (4, 4) float
        ``T_flange_target``.
    Y : (4, 4) float
        ``T_base_sensor``.

    Returns
    -------
    (..., 4, 4) float
        ``T~_base_flange``: rotation ``A~ = R_Y R_B R_X^T`` (Eq. 8) and position
        ``a~ = R_Y b + y - A~ x`` (Eq. 9).
    """
    return compose(Y, B, invert(X))


def fiducial_corrections(A, B, X, Y) -> tuple[np.ndarray, np.ndarray]:
    """Per-fiducial corrections ``Lambda_j`` ``(J, 3, 3)`` and ``lambda_j`` ``(J, 3)`` (Eqs. 4-5).

    ``Lambda_j A~_j = A_j`` and ``a~_j + lambda_j = a_j`` hold exactly (see the module note on
    signs). ``A`` are the robot poses ``T_base_flange`` ``(J, 4, 4)``, ``B`` the sensor poses
    ``T_sensor_target`` ``(J, 4, 4)``; ``lambda_j`` is in metres.
    """
    A = np.asarray(A, dtype=np.float64)
    T_tilde = sensor_to_robot(B, X, Y)
    Lam = A[..., :3, :3] @ np.swapaxes(T_tilde[..., :3, :3], -1, -2)  # Eq. (4), transposed
    lam = A[..., :3, 3] - T_tilde[..., :3, 3]  # Eq. (5), robot minus sensor at the flange
    return Lam, lam


def inverse_distance_weights(q_target, q_fiducial) -> np.ndarray:
    """Inverse joint-distance weights ``w_kj`` (Eqs. 14-15).

    Parameters
    ----------
    q_target : (K, N) float
        Joint vectors of the targets, radians.
    q_fiducial : (K, n, N) or (n, N) float
        Joint vectors of each target's fiducials (or one set shared by all targets).

    Returns
    -------
    (K, n) float
        Non-negative weights summing to 1 per target. Where a target's joints coincide with one or
        more fiducials', those share the weight equally (the limit of Eq. 15).
    """
    qt = np.asarray(q_target, dtype=np.float64)
    qf = np.asarray(q_fiducial, dtype=np.float64)
    if qf.ndim == 2:
        qf = np.broadcast_to(qf, (qt.shape[0],) + qf.shape)
    d = np.sqrt(np.sum((qt[:, None, :] - qf) ** 2, axis=-1))  # Eq. (14), (K, n)
    zero = d <= 1e-12
    with np.errstate(divide="ignore"):
        inv = np.where(zero, 0.0, 1.0 / np.where(zero, 1.0, d))
    has_zero = zero.any(axis=1, keepdims=True)
    inv = np.where(has_zero, zero.astype(np.float64), inv)
    return inv / inv.sum(axis=1, keepdims=True)  # Eq. (15)


def interpolate_corrections(weights, Lam, lam) -> tuple[np.ndarray, np.ndarray]:
    """Weighted, orthogonalised correction per target (Eqs. 6-7).

    Parameters
    ----------
    weights : (K, n) float
        Weights from :func:`inverse_distance_weights`.
    Lam : (K, n, 3, 3) float
        Rotation corrections of each target's fiducials.
    lam : (K, n, 3) float
        Position corrections of each target's fiducials, metres.

    Returns
    -------
    Lam_a : (K, 3, 3) float
        ``ort(sum_j w_j Lambda_j)`` (Eq. 6), ``ort`` the nearest rotation (SVD projection).
    lam_a : (K, 3) float
        ``sum_j w_j lambda_j`` (Eq. 7), metres.
    """
    Lam_a = project_to_so3(np.einsum("kn,knij->kij", weights, Lam))  # Eq. (6)
    lam_a = np.einsum("kn,kni->ki", weights, lam)  # Eq. (7)
    return Lam_a, lam_a


def pose_errors(T_est, T_ref) -> tuple[np.ndarray, np.ndarray]:
    """Frame-invariant pose errors ``rho`` (rad) and ``delta`` (m) (Eqs. 10-13).

    ``R(rho, u) = R_est R_ref^T`` with ``rho`` in ``[0, pi]`` and ``delta = |t_est - t_ref|``.
    Inputs are ``(..., 4, 4)`` transforms in the same frame; outputs ``(...)``.
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_ref = np.asarray(T_ref, dtype=np.float64)
    rho = rotation_angle(T_est[..., :3, :3] @ np.swapaxes(T_ref[..., :3, :3], -1, -2))
    delta = np.linalg.norm(T_est[..., :3, 3] - T_ref[..., :3, 3], axis=-1)
    return rho, delta


def reduction(err_unc, err_cor) -> float:
    """Reduction rate of the medians, ``(med(unc) - med(cor)) / med(unc)`` (Eqs. 23-24)."""
    m_unc = float(np.median(err_unc))
    m_cor = float(np.median(err_cor))
    if m_unc <= 0:
        raise InputError("the median uncorrected error is zero: a reduction rate is undefined")
    return (m_unc - m_cor) / m_unc


# --------------------------------------------------------------------------- model
@dataclass(frozen=True)
class RRBCCorrection:
    """Corrected targets.

    Attributes
    ----------
    T_uncorrected : (K, 4, 4) float
        Sensor-derived robot-frame poses ``T~ = Y B X^-1`` (Eqs. 8-9).
    T_corrected : (K, 4, 4) float
        ``(Lambda_a A~, a~ + lambda_a)`` (Eqs. 6-7 applied as in Eqs. 12-13): the robot pose to
        command so that the flange is where the sensor pose asks for.
    weights : (K, n) float
        Interpolation weights (Eq. 15).
    neighbours : (K, n) int
        Indices of the fiducials used per target.
    """

    T_uncorrected: np.ndarray
    T_corrected: np.ndarray
    weights: np.ndarray
    neighbours: np.ndarray


@dataclass(frozen=True)
class RRBCResult:
    """Target errors before and after correction (Eqs. 10-13, 23-24); SI units.

    ``rho_*`` are ``(K,)`` angles in radians, ``delta_*`` ``(K,)`` distances in metres.
    """

    rho_unc: np.ndarray
    rho_cor: np.ndarray
    delta_unc: np.ndarray
    delta_cor: np.ndarray

    @property
    def gamma_pos(self) -> float:
        """Median position-error reduction (Eq. 23), a fraction."""
        return reduction(self.delta_unc, self.delta_cor)

    @property
    def gamma_ang(self) -> float:
        """Median angle-error reduction (Eq. 24), a fraction."""
        return reduction(self.rho_unc, self.rho_cor)


def _as_joints(q, name: str, n: int | None = None) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2:
        raise ShapeError(f"{name}: expected joint vectors with shape (n, N), got {q.shape}")
    if n is not None and q.shape[0] != n:
        raise ShapeError(f"{name}: expected {n} joint vectors (one per pose), got {q.shape[0]}")
    if not np.all(np.isfinite(q)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    return q


@dataclass(frozen=True)
class RRBC:
    """A fitted RRBC correction map (seed 001, section 3).

    Build with :meth:`fit`; apply with :meth:`correct`; score with :meth:`evaluate`.

    Attributes
    ----------
    X : (4, 4) float
        ``T_flange_target``.
    Y : (4, 4) float
        ``T_base_sensor``.
    q_fiducial : (J, N) float
        Fiducial joint vectors, radians.
    Lam : (J, 3, 3) float
        Rotation corrections (Eq. 4).
    lam : (J, 3) float
        Position corrections, metres (Eq. 5).
    """

    X: np.ndarray
    Y: np.ndarray
    q_fiducial: np.ndarray
    Lam: np.ndarray
    lam: np.ndarray

    @classmethod
    def fit(cls, A_fiducial, B_fiducial, q_fiducial, *, X=None, Y=None, method: str = "shah") -> "RRBC":
        """Corrections from fiducials measured in both frames.

        Parameters
        ----------
        A_fiducial : (J, 4, 4) float
            Robot poses ``T_base_flange`` of the fiducials.
        B_fiducial : (J, 4, 4) float
            Sensor poses ``T_sensor_target`` of the same fiducials.
        q_fiducial : (J, N) float
            Their joint vectors, radians.
        X, Y : (4, 4) float, optional
            ``T_flange_target`` and ``T_base_sensor``; if omitted they are solved from the
            fiducials with :func:`finepose.calibration.solve_axyb` (``method``; the paper uses
            Shah's closed form).
        """
        A = as_transform(A_fiducial, "A_fiducial")
        B = as_transform(B_fiducial, "B_fiducial")
        if A.ndim != 3 or A.shape != B.shape:
            raise ShapeError(f"A_fiducial and B_fiducial: expected matching (J, 4, 4) stacks, got {A.shape} and {B.shape}")
        q = _as_joints(q_fiducial, "q_fiducial", A.shape[0])
        if (X is None) != (Y is None):
            raise InputError("give both X and Y, or neither (then they are solved from the fiducials)")
        if X is None:
            from ..calibration import solve_axyb

            X, Y, _ = solve_axyb(A, B, method=method)
        else:
            X = as_transform(X, "X (T_flange_target)")
            Y = as_transform(Y, "Y (T_base_sensor)")
        Lam, lam = fiducial_corrections(A, B, X, Y)
        return cls(X=np.array(X), Y=np.array(Y), q_fiducial=q.copy(), Lam=Lam, lam=lam)

    def correct(self, B_target, q_target, *, neighbours=None) -> RRBCCorrection:
        """Corrected robot-frame poses of targets seen by the sensor.

        Parameters
        ----------
        B_target : (K, 4, 4) float
            Sensor poses ``T_sensor_target`` of the targets.
        q_target : (K, N) float
            Joint vectors at which the targets are (to be) reached, radians (Eq. 14).
        neighbours : (K, n) int, optional
            Indices of the fiducials that surround each target; all fiducials by default.
        """
        B = as_transform(B_target, "B_target")
        if B.ndim != 3:
            raise ShapeError(f"B_target: expected a stack (K, 4, 4), got {B.shape}")
        K = B.shape[0]
        q = _as_joints(q_target, "q_target", K)
        J = self.q_fiducial.shape[0]
        if q.shape[1] != self.q_fiducial.shape[1]:
            raise ShapeError(f"q_target has {q.shape[1]} joints per pose, the fiducials {self.q_fiducial.shape[1]}")
        if neighbours is None:
            idx = np.broadcast_to(np.arange(J), (K, J))
        else:
            idx = np.asarray(neighbours)
            if idx.ndim != 2 or idx.shape[0] != K or not np.issubdtype(idx.dtype, np.integer):
                raise ShapeError(f"neighbours: expected integer indices with shape ({K}, n), got {idx.shape} {idx.dtype}")
            if idx.size == 0 or idx.min() < 0 or idx.max() >= J:
                raise InputError(f"neighbours: indices must lie in [0, {J - 1}] and be non-empty")
        W = inverse_distance_weights(q, self.q_fiducial[idx])  # Eqs. (14)-(15)
        Lam_a, lam_a = interpolate_corrections(W, self.Lam[idx], self.lam[idx])  # Eqs. (6)-(7)
        T_tilde = sensor_to_robot(B, self.X, self.Y)  # Eqs. (8)-(9)
        T_cor = transform_from(Lam_a @ T_tilde[:, :3, :3], T_tilde[:, :3, 3] + lam_a)
        return RRBCCorrection(T_uncorrected=T_tilde, T_corrected=T_cor, weights=W, neighbours=np.array(idx))

    def evaluate(self, A_target, B_target, q_target, *, neighbours=None) -> RRBCResult:
        """Errors of the uncorrected and corrected targets against their robot poses (Eqs. 10-13).

        ``A_target`` ``(K, 4, 4)`` are the targets' robot poses ``T_base_flange``.
        """
        A = as_transform(A_target, "A_target")
        corr = self.correct(B_target, q_target, neighbours=neighbours)
        if A.shape != corr.T_uncorrected.shape:
            raise ShapeError(f"A_target: expected shape {corr.T_uncorrected.shape}, got {A.shape}")
        rho_unc, delta_unc = pose_errors(corr.T_uncorrected, A)  # Eqs. (10)-(11)
        rho_cor, delta_cor = pose_errors(corr.T_corrected, A)  # Eqs. (12)-(13)
        return RRBCResult(rho_unc=rho_unc, rho_cor=rho_cor, delta_unc=delta_unc, delta_cor=delta_cor)
