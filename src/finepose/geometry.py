"""SE(3) and SO(3) math on plain arrays.

Conventions (docs/conventions.md): a transform is a float64 ``(..., 4, 4)``
homogeneous matrix named ``T_<to>_<from>``, so ``p_to = T_to_from @ p_from``
and chains cancel inner names. Points are rows, ``(..., N, 3)``. Rotation
vectors are axis * angle in radians, ``(..., 3)``. Quaternions are
``(w, x, y, z)``. Everything is in SI units and broadcasts over leading
dimensions; a single-item call is the batched call with no leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DegenerateError, InputError, ShapeError

__all__ = [
    "as_points",
    "as_rotation",
    "as_transform",
    "apply",
    "chordal_mean",
    "compose",
    "invert",
    "KabschResult",
    "kabsch",
    "matrix_from_quaternion",
    "matrix_from_rotvec",
    "project_to_so3",
    "quaternion_from_matrix",
    "rotation_angle",
    "rotation_angle_between",
    "rotation_between_vectors",
    "rotvec_from_matrix",
    "rigid_motion_basis",
    "skew",
    "transform_from",
    "transform_from_rotvec",
    "rotvec_translation_from_transform",
]

_ORTHO_TOL = 1e-6


# --------------------------------------------------------------------------- validation
def _as_float_array(x, name: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected a numeric array, got {type(x).__name__} ({exc})") from None
    return a


def _check_finite(a: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains NaN or infinite values")


def as_points(P, name: str = "points", *, min_points: int = 0) -> np.ndarray:
    """Validate a point array of shape ``(..., N, 3)`` and return it as float64."""
    a = _as_float_array(P, name)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ShapeError(f"{name}: expected points with shape (N, 3), got array with shape {a.shape}")
    if a.shape[-2] < min_points:
        raise ShapeError(f"{name}: expected at least {min_points} points, got {a.shape[-2]}")
    _check_finite(a, name)
    return a


def as_rotation(R, name: str = "R", *, tol: float = _ORTHO_TOL) -> np.ndarray:
    """Validate a rotation matrix stack ``(..., 3, 3)``: orthonormal with det = +1."""
    a = _as_float_array(R, name)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise ShapeError(f"{name}: expected rotation matrix with shape (3, 3), got array with shape {a.shape}")
    _check_finite(a, name)
    err = np.abs(np.swapaxes(a, -1, -2) @ a - np.eye(3)).max(initial=0.0)
    det = np.linalg.det(a)
    if err > tol or np.any(det < 0):
        raise InputError(
            f"{name}: not a rotation matrix (max |R^T R - I| = {err:.2e}, min det = {np.min(det):.3f}); "
            "use project_to_so3() to orthogonalise a near-rotation"
        )
    return a


def as_transform(T, name: str = "T", *, tol: float = _ORTHO_TOL) -> np.ndarray:
    """Validate a homogeneous transform stack ``(..., 4, 4)`` and return it as float64."""
    a = _as_float_array(T, name)
    if a.ndim < 2 or a.shape[-2:] != (4, 4):
        raise ShapeError(
            f"{name}: expected homogeneous transformation matrix with shape (4, 4), got array with shape {a.shape}"
        )
    _check_finite(a, name)
    if np.abs(a[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0) > 1e-12:
        raise InputError(f"{name}: last row of a homogeneous transform must be [0, 0, 0, 1]")
    as_rotation(a[..., :3, :3], f"{name} rotation part", tol=tol)
    return a


# --------------------------------------------------------------------------- SE(3)
def transform_from(R, t) -> np.ndarray:
    """Build ``(..., 4, 4)`` transforms from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R = _as_float_array(R, "R")
    t = _as_float_array(t, "t")
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ShapeError(f"expected R (..., 3, 3) and t (..., 3), got {R.shape} and {t.shape}")
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def compose(*transforms) -> np.ndarray:
    """Compose transforms left to right: ``compose(T_a_b, T_b_c) = T_a_c``. Broadcasts."""
    if not transforms:
        raise InputError("compose() needs at least one transform")
    out = np.asarray(transforms[0], dtype=np.float64)
    for T in transforms[1:]:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def invert(T) -> np.ndarray:
    """Invert rigid transforms ``(..., 4, 4)`` exactly: ``T_b_a = invert(T_a_b)``."""
    T = _as_float_array(T, "T")
    if T.shape[-2:] != (4, 4):
        raise ShapeError(f"T: expected shape (..., 4, 4), got {T.shape}")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def apply(T, P) -> np.ndarray:
    """Apply transforms ``(..., 4, 4)`` to points ``(..., N, 3)`` -> ``(..., N, 3)``."""
    T = _as_float_array(T, "T")
    P = _as_float_array(P, "P")
    if T.shape[-2:] != (4, 4) or P.shape[-1] != 3:
        raise ShapeError(f"expected T (..., 4, 4) and P (..., N, 3), got {T.shape} and {P.shape}")
    R = T[..., None, :3, :3] if P.ndim >= 2 else T[..., :3, :3]
    t = T[..., None, :3, 3] if P.ndim >= 2 else T[..., :3, 3]
    return np.einsum("...ij,...j->...i", R, P) + t


# --------------------------------------------------------------------------- SO(3)
def rigid_motion_basis(P) -> np.ndarray:
    """(3 N, 6) orthonormal basis of the small rigid motions of the point set ``P`` (N, 3), stacked
    as ``P.ravel()``: a rotation ``δθ`` moves point ``p`` by ``δθ × p``, a shift by itself (the
    directions a marker set's error has that no relative measurement of its points sees)."""
    P = as_points(P, "P")
    A = np.zeros((3 * P.shape[0], 6))
    for i, p in enumerate(P):
        A[3 * i:3 * i + 3, :3] = -skew(p)
        A[3 * i:3 * i + 3, 3:] = np.eye(3)
    return np.linalg.qr(A)[0]


def skew(v) -> np.ndarray:
    """Cross-product matrices ``(..., 3, 3)`` of vectors ``(..., 3)``: ``skew(a) @ b = a x b``."""
    v = _as_float_array(v, "v")
    if v.shape[-1] != 3:
        raise ShapeError(f"v: expected shape (..., 3), got {v.shape}")
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def matrix_from_rotvec(rv) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from rotation vectors ``(..., 3)`` (Rodrigues)."""
    rv = _as_float_array(rv, "rotvec")
    if rv.shape[-1] != 3:
        raise ShapeError(f"rotvec: expected shape (..., 3), got {rv.shape}")
    theta = np.linalg.norm(rv, axis=-1)[..., None, None]
    K = skew(rv)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    # Taylor series below 1e-6 rad keep full precision.
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    return np.eye(3) + a * K + b * (K @ K)


def rotvec_from_matrix(R) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` from rotation matrices ``(..., 3, 3)``; exact near 0 and pi."""
    R = _as_float_array(R, "R")
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"R: expected shape (..., 3, 3), got {R.shape}")
    lead = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    out = np.empty((Rf.shape[0], 3))
    # Quaternion route is numerically stable at every angle.
    q = quaternion_from_matrix(Rf)
    w = q[:, 0]
    v = q[:, 1:]
    sign = np.where(w < 0, -1.0, 1.0)
    w, v = w * sign, v * sign[:, None]
    s = np.linalg.norm(v, axis=1)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    out = v * scale[:, None]
    return out.reshape(lead + (3,))


def rotation_angle(R) -> np.ndarray:
    """Rotation angle in radians of rotation matrices ``(..., 3, 3)``, in [0, pi]; accurate at small angles."""
    return np.linalg.norm(rotvec_from_matrix(R), axis=-1)


def rotation_angle_between(R_a, R_b) -> np.ndarray:
    """Angle in radians of the relative rotation ``R_a^T R_b``; works on rotations or transforms."""
    R_a = np.asarray(R_a, dtype=np.float64)
    R_b = np.asarray(R_b, dtype=np.float64)
    if R_a.shape[-2:] == (4, 4):
        R_a = R_a[..., :3, :3]
    if R_b.shape[-2:] == (4, 4):
        R_b = R_b[..., :3, :3]
    return rotation_angle(np.swapaxes(R_a, -1, -2) @ R_b)


def rotation_between_vectors(a, b) -> np.ndarray:
    """Smallest rotation ``(3, 3)`` taking the direction of ``a`` (3,) to that of ``b`` (3,).

    For opposite directions (no unique smallest rotation) it turns by pi about an axis
    perpendicular to ``a``.
    """
    a = _as_float_array(a, "a").reshape(3)
    b = _as_float_array(b, "b").reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise InputError("rotation_between_vectors: zero-length vector")
    a, b = a / na, b / nb
    v = np.cross(a, b)
    s, c = float(np.linalg.norm(v)), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-15:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        return matrix_from_rotvec(axis / np.linalg.norm(axis) * np.pi)
    return matrix_from_rotvec(v / s * np.arctan2(s, c))


def project_to_so3(M) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to each matrix ``(..., 3, 3)``: SVD with det fix."""
    M = _as_float_array(M, "M")
    if M.shape[-2:] != (3, 3):
        raise ShapeError(f"M: expected shape (..., 3, 3), got {M.shape}")
    _check_finite(M, "M")
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def chordal_mean(R, weights=None) -> np.ndarray:
    """Weighted chordal L2 mean of rotations ``(N, 3, 3)`` -> ``(3, 3)``.

    The mean minimises ``sum_i w_i ||R - R_i||_F^2``: it is the SO(3) projection
    of the weighted arithmetic mean of the matrices.
    """
    R = as_rotation(R, "R", tol=1e-4)
    if R.ndim != 3 or R.shape[0] < 1:
        raise ShapeError(f"R: expected a stack (N, 3, 3) with N >= 1, got {R.shape}")
    if weights is None:
        w = np.full(R.shape[0], 1.0 / R.shape[0])
    else:
        w = _as_float_array(weights, "weights")
        if w.shape != (R.shape[0],) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
            raise InputError(f"weights: expected {R.shape[0]} non-negative finite values with a positive sum")
        w = w / w.sum()
    return project_to_so3(np.einsum("n,nij->ij", w, R))


def matrix_from_quaternion(q) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` ordered (w, x, y, z); normalised first."""
    q = _as_float_array(q, "q")
    if q.shape[-1] != 4:
        raise ShapeError(f"q: expected shape (..., 4) in (w, x, y, z) order, got {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise InputError("q: zero quaternion")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def quaternion_from_matrix(R) -> np.ndarray:
    """Unit quaternions ``(..., 4)`` (w, x, y, z) with w >= 0 from rotation matrices ``(..., 3, 3)``."""
    R = _as_float_array(R, "R")
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"R: expected shape (..., 3, 3), got {R.shape}")
    lead = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    # Shepperd's method: pick the largest of the four squared components.
    tr = np.trace(M, axis1=1, axis2=2)
    cand = np.stack([tr, M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((M.shape[0], 4))
    for case in range(4):
        idx = np.nonzero(k == case)[0]
        if idx.size == 0:
            continue
        m = M[idx]
        if case == 0:
            s = 2.0 * np.sqrt(np.maximum(1.0 + tr[idx], 1e-300))
            q[idx] = np.stack(
                [0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s],
                axis=1,
            )
        else:
            i = case - 1
            j, l = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + m[:, i, i] - m[:, j, j] - m[:, l, l], 1e-300))
            qq = np.empty((idx.size, 4))
            qq[:, 0] = (m[:, l, j] - m[:, j, l]) / s
            qq[:, 1 + i] = 0.25 * s
            qq[:, 1 + j] = (m[:, j, i] + m[:, i, j]) / s
            qq[:, 1 + l] = (m[:, l, i] + m[:, i, l]) / s
            q[idx] = qq
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(lead + (4,))


def transform_from_rotvec(rv, t) -> np.ndarray:
    """Transforms ``(..., 4, 4)`` from rotation vectors ``(..., 3)`` and translations ``(..., 3)``."""
    return transform_from(matrix_from_rotvec(rv), t)


def rotvec_translation_from_transform(T):
    """Split transforms ``(..., 4, 4)`` into rotation vectors ``(..., 3)`` and translations ``(..., 3)``."""
    T = _as_float_array(T, "T")
    return rotvec_from_matrix(T[..., :3, :3]), T[..., :3, 3].copy()


# --------------------------------------------------------------------------- Kabsch / Umeyama
@dataclass(frozen=True)
class KabschResult:
    """Best rigid (or similarity) fit ``Q ≈ s R P + t``.

    Attributes
    ----------
    T : (4, 4) float64
        ``T_q_p``: maps the ``P`` frame to the ``Q`` frame (rotation and translation; scale separate).
    scale : float
        Similarity scale ``s`` (1.0 unless ``with_scale=True``).
    residuals : (N,) float64
        Distances in metres between ``Q`` and the fitted ``P``.
    rms : float
        Weighted root-mean-square residual in metres.
    condition : float
        Ratio of the second to the first singular value of the weighted, centred
        ``P`` spread: 0 for collinear points, ~1 for an isotropic layout.
    """

    T: np.ndarray
    scale: float
    residuals: np.ndarray
    rms: float
    condition: float


def kabsch(P, Q, weights=None, *, with_scale: bool = False, min_condition: float = 1e-6) -> KabschResult:
    """Weighted least-squares rigid fit ``Q_i ≈ R P_i + t`` (Kabsch; Umeyama with ``with_scale``).

    Parameters
    ----------
    P, Q : (N, 3) float
        Corresponding points, metres; row i of ``P`` matches row i of ``Q``.
    weights : (N,) float, optional
        Non-negative weights (e.g. inverse variances); uniform by default.
    with_scale : bool
        Also estimate an isotropic scale (Umeyama 1991).
    min_condition : float
        Smallest accepted ratio of the second to the first singular value of the
        centred point spread; below it the points are (nearly) collinear and the
        rotation about their line is undetermined.

    Raises
    ------
    DegenerateError
        Fewer than 3 points with positive weight, or (nearly) collinear points.
    """
    P = as_points(P, "P")
    Q = as_points(Q, "Q")
    if P.ndim != 2 or P.shape != Q.shape:
        raise ShapeError(f"P and Q must both be (N, 3) with the same N, got {P.shape} and {Q.shape}")
    n = P.shape[0]
    if weights is None:
        w = np.ones(n)
    else:
        w = _as_float_array(weights, "weights")
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InputError(f"weights: expected {n} non-negative finite values, got shape {w.shape}")
    if np.count_nonzero(w > 0) < 3:
        raise DegenerateError(f"a rigid fit needs at least 3 points with positive weight, got {np.count_nonzero(w > 0)}")
    return _kabsch_core(P, Q, w, with_scale=with_scale, min_condition=min_condition)


def _kabsch_core(P, Q, w, *, with_scale=False, min_condition=1e-6) -> KabschResult:
    """:func:`kabsch` without input validation: ``P, Q`` (N, 3) finite, ``w`` (N,) or None."""
    if w is None:
        w = np.full(P.shape[0], 1.0 / P.shape[0])
    else:
        w = w / w.sum()
    cp = w @ P
    cq = w @ Q
    Pc = P - cp
    Qc = Q - cq
    sv_p = np.linalg.svd(np.sqrt(w)[:, None] * Pc, compute_uv=False)
    if sv_p[0] <= 0:
        raise DegenerateError("all points coincide: the rotation is undetermined")
    condition = float(sv_p[1] / sv_p[0])
    if condition < min_condition:
        raise DegenerateError(
            f"points are collinear (spread ratio {condition:.1e} < {min_condition:.0e}): "
            "the rotation about their common line is undetermined; use markers off that line"
        )
    H = (w[:, None] * Pc).T @ Qc  # (3, 3) cross-covariance
    U, S, Vt = np.linalg.svd(H)
    R = Vt.T @ U.T
    d = 1.0
    if np.linalg.det(R) < 0:  # reflection: flip the weakest axis (det = +1 enforced)
        d = -1.0
        R = Vt.T @ np.diag([1.0, 1.0, -1.0]) @ U.T
    s = 1.0
    if with_scale:
        var_p = np.sum(w[:, None] * Pc**2)
        s = float((S[0] + S[1] + d * S[2]) / var_p)
    t = cq - s * R @ cp
    res = np.linalg.norm(Q - (s * P @ R.T + t), axis=1)
    rms = float(np.sqrt(np.sum(w * res**2)))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return KabschResult(T=T, scale=s, residuals=res, rms=rms, condition=condition)
