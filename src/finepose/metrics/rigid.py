"""Ground-truth-free metrics of marker-based pose measuring systems (seed 001, section 4).

A pose measuring system that derives a pose from ``N >= 3`` measured marker positions should see
them as a rigid body. Four metrics say how far it is from that:

1. ``sigma_L / L_bar`` per marker pair (section 4.1), :func:`distance_metric`;
2. the median angle ``psi_hat`` between each registered marker tuple's orientation and their
   mean (section 4.2, Eqs. 16-19), :func:`psi_metric`;
3. the standard deviation ``sigma_Delta`` of the differences of relative-rotation angles seen in
   two frames (section 4.3, Eqs. 20-22), :func:`delta_metric`;
4. the median ``sigma_phi_hat`` over Cartesian poses of the spread of measured orientation
   angles over the inverse-kinematics branches of each pose (section 4.4), :func:`phi_metric`.

Marker tuples are ``(J, N, 3)`` arrays: ``J`` poses, ``N`` markers, metres, sensor frame.
Markers are identified by sorting their distances to the tuple centroid
(:func:`identify_markers`); after it, index 0 is the marker nearest the centroid (``S``) and
index ``N-1`` the farthest (``L``).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from ..errors import DegenerateError, InputError, MarkerIdentificationError, ShapeError
from ..geometry import apply, as_points, as_rotation, chordal_mean, kabsch, rotation_angle, rotation_angle_between, transform_from

__all__ = [
    "DeltaMetric",
    "DistanceMetric",
    "PhiMetric",
    "PsiMetric",
    "delta_metric",
    "distance_metric",
    "identify_markers",
    "orientation_from_markers",
    "phi_metric",
    "pose_from_markers",
    "psi_metric",
]


# --------------------------------------------------------------------------- markers
def _as_tuples(P, name: str = "P") -> np.ndarray:
    P = as_points(P, name, min_points=3)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3:
        raise ShapeError(f"{name}: expected marker tuples with shape (J, N, 3), got {P.shape}")
    return P


def identify_markers(P, *, min_gap: float = 1e-3) -> np.ndarray:
    """Order each pose's markers by their distance to the centroid (seed 001, section 4.1).

    Parameters
    ----------
    P : (J, N, 3) float
        Measured markers in arbitrary order per pose, metres.
    min_gap : float
        Smallest accepted difference, metres, between two consecutive sorted centroid distances.
        Closer distances cannot be told apart reliably, so the markers would be mislabelled.

    Returns
    -------
    (J, N, 3) float
        The markers sorted from nearest (``S``) to farthest (``L``) from the centroid.

    Raises
    ------
    MarkerIdentificationError
        Two centroid distances of some pose differ by less than ``min_gap``.
    """
    P = _as_tuples(P)
    r = np.linalg.norm(P - P.mean(axis=1, keepdims=True), axis=2)  # (J, N)
    order = np.argsort(r, axis=1)
    r_sorted = np.take_along_axis(r, order, axis=1)
    gaps = np.diff(r_sorted, axis=1)
    if gaps.size and gaps.min() < min_gap:
        j, k = np.unravel_index(np.argmin(gaps), gaps.shape)
        raise MarkerIdentificationError(
            f"pose {j}: two markers are {r_sorted[j, k]:.6f} m and {r_sorted[j, k + 1]:.6f} m from the centroid "
            f"(gap {gaps[j, k] * 1e3:.3f} mm < min_gap {min_gap * 1e3:.3f} mm), so they cannot be told apart; "
            "place the markers at clearly different distances from their centroid"
        )
    return np.take_along_axis(P, order[:, :, None], axis=1)


def _orientation_triplet(P: np.ndarray) -> np.ndarray:
    bS, bM, bL = P[..., 0, :], P[..., 1, :], P[..., 2, :]
    c = P.mean(axis=-2)
    n3 = np.cross(bL - bM, bS - bM)  # Eq. (17)
    n2 = bL - c  # Eq. (18)
    s3 = np.linalg.norm(n3, axis=-1, keepdims=True)
    s2 = np.linalg.norm(n2, axis=-1, keepdims=True)
    if np.any(s3 < 1e-12) or np.any(s2 < 1e-12):
        raise DegenerateError("marker triplet is collinear: its orientation (Eqs. 16-19) is undefined")
    n3 = n3 / s3
    n2 = n2 / s2
    n1 = np.cross(n2, n3)  # Eq. (19) with the factors swapped: as printed, n3 x n2 gives det = -1
    return np.stack([n1, n2, n3], axis=-1)  # Eq. (16): columns n1, n2, n3


def _orientation_svd(P: np.ndarray) -> np.ndarray:
    C = P - P.mean(axis=-2, keepdims=True)
    _, s, Vt = np.linalg.svd(C, full_matrices=False)  # principal axes of the N x 3 matrix
    if np.any(s[..., 1] < 1e-9 * np.maximum(s[..., 0], 1e-300)):
        raise DegenerateError("markers are collinear: their orientation is undefined")
    V = np.swapaxes(Vt, -1, -2)  # columns = axes
    # Fix each axis's sign by the third moment of the projections (SVD signs are arbitrary).
    proj = C @ V[..., :, :2]
    sgn = np.sign(np.sum(proj**3, axis=-2))
    sgn = np.where(sgn == 0, 1.0, sgn)
    v1 = V[..., :, 0] * sgn[..., 0:1]
    v2 = V[..., :, 1] * sgn[..., 1:2]
    return np.stack([v1, v2, np.cross(v1, v2)], axis=-1)


def orientation_from_markers(P) -> np.ndarray:
    """Orientation ``B`` ``(J, 3, 3)`` of identified marker tuples ``(J, N, 3)``.

    ``N = 3``: Eqs. (16)-(19) with the markers ordered ``S, M, L``, except that ``n1 = n2 x n3``:
    the printed ``n1 = n3 x n2`` makes ``[n1 n2 n3]`` a reflection (det -1). Relative angles
    (``psi``, ``Delta``) are the same either way. ``N > 3``: the principal axes
    of the centred ``N x 3`` marker matrix (SVD), signs fixed by the third moment of the
    projections, third axis their cross product.
    """
    P = _as_tuples(P)
    return _orientation_triplet(P) if P.shape[1] == 3 else _orientation_svd(P)


def pose_from_markers(P) -> np.ndarray:
    """Poses ``T_sensor_target`` ``(J, 4, 4)``: orientation as :func:`orientation_from_markers`,
    position the marker centroid (seed 001, section 5)."""
    P = _as_tuples(P)
    return transform_from(orientation_from_markers(P), P.mean(axis=1))


# --------------------------------------------------------------------------- metric 1
@dataclass(frozen=True)
class DistanceMetric:
    """Metric 1 (section 4.1).

    Attributes
    ----------
    pairs : (M, 2) int
        Marker index pairs ``(n, m)``, ``n < m``, in identified order.
    lengths : (J, M) float
        ``L_nm(j)``, metres.
    mean, std : (M,) float
        ``L_bar`` and ``sigma_L`` (sample standard deviation), metres.
    ratio : (M,) float
        ``sigma_L / L_bar`` (dimensionless).
    """

    pairs: np.ndarray
    lengths: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    ratio: np.ndarray


def distance_metric(P) -> DistanceMetric:
    """``sigma_L / L_bar`` for every marker pair over the poses of identified tuples ``(J, N, 3)``."""
    P = _as_tuples(P)
    if P.shape[0] < 2:
        raise DegenerateError(f"a spread of distances needs at least 2 poses, got {P.shape[0]}")
    pairs = np.array(list(combinations(range(P.shape[1]), 2)))
    L = np.linalg.norm(P[:, pairs[:, 0]] - P[:, pairs[:, 1]], axis=2)
    mean = L.mean(axis=0)
    std = L.std(axis=0, ddof=1)
    return DistanceMetric(pairs=pairs, lengths=L, mean=mean, std=std, ratio=std / mean)


# --------------------------------------------------------------------------- metric 2
@dataclass(frozen=True)
class PsiMetric:
    """Metric 2 (section 4.2): ``psi`` ``(J,)`` radians and its median ``psi_median`` (rad)."""

    psi: np.ndarray
    psi_median: float


def psi_metric(P) -> PsiMetric:
    """Angles of deviation from the mean rotation of tuples registered to the first (section 4.2).

    Every tuple ``P[j]`` is registered to ``P[0]`` by a least-squares rigid fit (Kabsch); the
    orientations ``B~_j`` of the registered tuples (Eqs. 16-19, or SVD for ``N > 3``) are averaged
    (chordal mean, the SVD orthogonalisation of the mean matrix) and ``psi_j`` is the angle of
    ``B~_avg^T B~_j``.
    """
    P = _as_tuples(P)
    if P.shape[0] < 2:
        raise DegenerateError(f"psi needs at least 2 poses, got {P.shape[0]}")
    reg = np.empty_like(P)
    for j in range(P.shape[0]):
        reg[j] = apply(kabsch(P[j], P[0]).T, P[j])
    B = orientation_from_markers(reg)
    B_avg = chordal_mean(B)
    psi = rotation_angle_between(B_avg, B)
    return PsiMetric(psi=psi, psi_median=float(np.median(psi)))


# --------------------------------------------------------------------------- metric 3
@dataclass(frozen=True)
class DeltaMetric:
    """Metric 3 (section 4.3).

    ``delta`` ``(P,)``: ``omega_sen - omega_rob`` per pose pair, radians; ``sigma_delta`` its
    sample standard deviation; ``pairs`` ``(P, 2)`` the index pairs ``(j, k)``.
    """

    pairs: np.ndarray
    delta: np.ndarray
    sigma_delta: float


def delta_metric(R_A, R_B, pairs=None) -> DeltaMetric:
    """Differences of relative-rotation angles between two frames (Eqs. 20-22).

    Parameters
    ----------
    R_A : (J, 3, 3) or (J, 4, 4) float
        Orientations in frame {A} (the robot's, ``T_base_flange``).
    R_B : (J, 3, 3) or (J, 4, 4) float
        The same poses' orientations in frame {B} (the sensor's, ``T_sensor_target``).
    pairs : (P, 2) int, optional
        Index pairs ``(j, k)`` to compare (the paper uses target-fiducial pairs); all pairs
        ``j < k`` by default.
    """
    R_A = np.asarray(R_A, dtype=np.float64)
    R_B = np.asarray(R_B, dtype=np.float64)
    R_A = as_rotation(R_A[..., :3, :3] if R_A.shape[-2:] == (4, 4) else R_A, "R_A", tol=1e-5)
    R_B = as_rotation(R_B[..., :3, :3] if R_B.shape[-2:] == (4, 4) else R_B, "R_B", tol=1e-5)
    if R_A.ndim != 3 or R_A.shape != R_B.shape:
        raise ShapeError(f"R_A and R_B: expected matching (J, 3, 3) stacks, got {R_A.shape} and {R_B.shape}")
    J = R_A.shape[0]
    if pairs is None:
        if J > 3000:
            raise InputError(f"{J} poses give {J * (J - 1) // 2} pairs; pass the pairs to compare explicitly")
        pairs = np.array(list(combinations(range(J), 2)), dtype=int).reshape(-1, 2)
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or not np.issubdtype(pairs.dtype, np.integer):
        raise ShapeError(f"pairs: expected integer index pairs with shape (P, 2), got {pairs.shape} {pairs.dtype}")
    if pairs.shape[0] < 2 or pairs.min() < 0 or pairs.max() >= J:
        raise InputError(f"pairs: need at least 2 pairs with indices in [0, {J - 1}]")
    j, k = pairs[:, 0], pairs[:, 1]
    w_rob = rotation_angle(R_A[j] @ np.swapaxes(R_A[k], -1, -2))  # Eq. (20)
    w_sen = rotation_angle(R_B[j] @ np.swapaxes(R_B[k], -1, -2))  # Eq. (21)
    delta = w_sen - w_rob  # Eq. (22)
    return DeltaMetric(pairs=pairs, delta=delta, sigma_delta=float(np.std(delta, ddof=1)))


# --------------------------------------------------------------------------- metric 4
@dataclass(frozen=True)
class PhiMetric:
    """Metric 4 (section 4.4).

    ``sigma_phi`` ``(J',)`` radians per Cartesian pose that has at least ``min_solutions`` valid
    branches, ``pose_index`` ``(J',)`` which poses those are, ``n_solutions`` ``(J,)`` the branch
    count ``M(j)`` of every pose, and ``sigma_phi_median`` the median (rad).
    """

    sigma_phi: np.ndarray
    pose_index: np.ndarray
    n_solutions: np.ndarray
    sigma_phi_median: float


def phi_metric(R_B, valid=None, *, min_solutions: int = 4, about: str = "angle") -> PhiMetric:
    """Spread of measured orientations over the IK branches of each Cartesian pose (section 4.4).

    Parameters
    ----------
    R_B : (J, M, 3, 3) or (J, M, 4, 4) float
        Measured orientations ``B(phi_jm, u_jm)`` of Cartesian pose ``j`` reached by branch ``m``.
        Entries where ``valid`` is False are ignored (they may hold NaN).
    valid : (J, M) bool, optional
        Which branches were reached; all by default.
    min_solutions : int
        Poses with fewer valid branches are skipped (the paper uses 4).
    about : {"angle", "mean"}
        ``"angle"`` (the paper): ``phi_jm`` is the rotation angle of ``B_jm`` itself.
        ``"mean"``: the root-mean-square angle (``n - 1`` in the denominator) of the ``B_jm``
        from the chordal mean of pose ``j``'s branches, which does not depend on the sensor frame.
    """
    R = np.asarray(R_B, dtype=np.float64)
    if R.ndim != 4 or R.shape[-2:] not in ((3, 3), (4, 4)):
        raise ShapeError(f"R_B: expected shape (J, M, 3, 3) or (J, M, 4, 4), got {R.shape}")
    R = R[..., :3, :3]
    mask = np.ones(R.shape[:2], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if mask.shape != R.shape[:2]:
        raise ShapeError(f"valid: expected shape {R.shape[:2]}, got {mask.shape}")
    if about not in ("angle", "mean"):
        raise InputError(f"Unknown about {about!r}. Choose from: 'angle', 'mean'")
    as_rotation(R[mask], "R_B (valid branches)", tol=1e-5)
    n_sol = mask.sum(axis=1)
    keep = np.nonzero(n_sol >= max(min_solutions, 2))[0]
    if keep.size == 0:
        raise DegenerateError(f"no Cartesian pose has at least {min_solutions} valid inverse-kinematics branches")
    sig = np.empty(keep.size)
    for i, j in enumerate(keep):
        Rj = R[j][mask[j]]
        if about == "angle":
            sig[i] = np.std(rotation_angle(Rj), ddof=1)
        else:
            dev = rotation_angle_between(chordal_mean(Rj), Rj)
            sig[i] = np.sqrt(np.sum(dev**2) / (dev.size - 1))
    return PhiMetric(sigma_phi=sig, pose_index=keep, n_solutions=n_sol, sigma_phi_median=float(np.median(sig)))
