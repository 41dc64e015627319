"""Tests of the rigid-body metrics of seed 001 section 4 (Eqs. 16-22) and marker identification."""

import numpy as np
import pytest

from finepose.errors import DegenerateError, InputError, MarkerIdentificationError, ShapeError
from finepose.geometry import apply, kabsch, matrix_from_rotvec, rotation_angle, transform_from_rotvec
from finepose.metrics import (
    delta_metric,
    distance_metric,
    identify_markers,
    orientation_from_markers,
    phi_metric,
    pose_from_markers,
    psi_metric,
)

# Triplet with centroid distances clearly different (S, M, L order), metres.
TRIPLET = np.array([[0.0, 0.0, 0.0], [0.09, 0.0, 0.0], [0.02, 0.13, 0.0]])
TRIPLET = TRIPLET[np.argsort(np.linalg.norm(TRIPLET - TRIPLET.mean(0), axis=1))]
FIVE = np.array([[0.0, 0.0, 0.0], [0.1, 0.01, 0.0], [0.03, 0.12, 0.01], [0.15, 0.09, 0.02], [0.07, -0.05, 0.03]])


def _poses(rng, J):
    return transform_from_rotvec(rng.normal(size=(J, 3)), rng.normal(size=(J, 3)))


def test_identify_markers_sorts_by_centroid_distance():
    rng = np.random.default_rng(0)
    T = _poses(rng, 6)
    P = apply(T, TRIPLET)  # (6, 3, 3) in S, M, L order
    shuffled = np.stack([p[rng.permutation(3)] for p in P])
    np.testing.assert_allclose(identify_markers(shuffled), P, atol=1e-15)


def test_identify_markers_rejects_unsortable():
    P = np.array([[[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0005, 0]]])  # two at nearly the same distance
    with pytest.raises(MarkerIdentificationError, match="cannot be told apart"):
        identify_markers(P, min_gap=1e-3)


def test_orientation_triplet_matches_direct_eq_16_19():
    rng = np.random.default_rng(1)
    P = apply(_poses(rng, 4), TRIPLET)
    B = orientation_from_markers(P)
    for j in range(4):
        bS, bM, bL = P[j]
        c = (bS + bM + bL) / 3
        n3 = np.cross(bL - bM, bS - bM)
        n3 /= np.linalg.norm(n3)
        n2 = (bL - c) / np.linalg.norm(bL - c)
        n1 = -np.cross(n3, n2)  # Eq. (19) printed as n3 x n2, which is left-handed
        np.testing.assert_allclose(B[j], np.column_stack([n1, n2, n3]), atol=1e-12)
        np.testing.assert_allclose(B[j].T @ B[j], np.eye(3), atol=1e-12)
        assert np.linalg.det(B[j]) == pytest.approx(1.0)


@pytest.mark.parametrize("layout", [TRIPLET, FIVE])
def test_orientation_is_equivariant(layout):
    rng = np.random.default_rng(2)
    T = _poses(rng, 5)
    B0 = orientation_from_markers(layout[None])[0]
    B = orientation_from_markers(apply(T, layout))
    np.testing.assert_allclose(B, T[:, :3, :3] @ B0, atol=1e-10)
    Tp = pose_from_markers(apply(T, layout))
    np.testing.assert_allclose(Tp[:, :3, 3], apply(T, layout).mean(axis=1), atol=1e-12)


def test_distance_metric_matches_direct():
    rng = np.random.default_rng(3)
    P = apply(_poses(rng, 30), TRIPLET) + rng.normal(scale=1e-4, size=(30, 3, 3))
    m = distance_metric(P)
    for p, (a, b) in enumerate(m.pairs):
        L = [np.linalg.norm(P[j, a] - P[j, b]) for j in range(30)]
        np.testing.assert_allclose(m.ratio[p], np.std(L, ddof=1) / np.mean(L), rtol=1e-12)
    assert m.pairs.tolist() == [[0, 1], [0, 2], [1, 2]]


def test_rigid_motion_gives_zero_metrics():
    rng = np.random.default_rng(4)
    P = apply(_poses(rng, 20), TRIPLET)
    assert distance_metric(P).ratio.max() < 1e-12
    assert psi_metric(P).psi.max() < 1e-7


def test_psi_matches_direct_and_homogeneous_scale_leaves_it_zero():
    rng = np.random.default_rng(5)
    T = _poses(rng, 12)
    # Homogeneous per-pose scaling (section 4.2): orientation intact, distances not.
    s = 1 + rng.normal(scale=1e-3, size=12)
    P_h = apply(T, TRIPLET[None] * s[:, None, None])
    assert psi_metric(P_h).psi_median < 1e-7
    assert distance_metric(P_h).ratio.min() > 1e-4
    # Anisotropic scaling tilts the registered frames: psi > 0; compare with a direct loop.
    P_a = apply(T, TRIPLET[None] * (1 + rng.normal(scale=2e-3, size=(12, 1, 3))))
    m = psi_metric(P_a)
    reg = [apply(kabsch(P_a[j], P_a[0]).T, P_a[j]) for j in range(12)]
    Bs = orientation_from_markers(np.stack(reg))
    U, _, Vt = np.linalg.svd(Bs.mean(axis=0))
    B_avg = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    psi_direct = [rotation_angle(B_avg.T @ B) for B in Bs]
    np.testing.assert_allclose(m.psi, psi_direct, atol=1e-12)
    assert m.psi_median > 1e-5


def test_delta_metric_zero_for_consistent_frames_and_frame_independent():
    rng = np.random.default_rng(6)
    A = _poses(rng, 10)
    X = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))
    Y = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))
    B = np.linalg.inv(Y) @ A @ X
    assert np.abs(delta_metric(A, B).delta).max() < 1e-9
    # perturb B, then a change of sensor frame must not change Delta (Eqs. 20-22 are invariant)
    Bn = B.copy()
    Bn[:, :3, :3] = matrix_from_rotvec(rng.normal(scale=1e-3, size=(10, 3))) @ B[:, :3, :3]
    G = transform_from_rotvec(rng.normal(size=3), rng.normal(size=3))
    d1 = delta_metric(A, Bn)
    d2 = delta_metric(A, G @ Bn)
    np.testing.assert_allclose(d1.delta, d2.delta, atol=1e-9)
    # direct, for one pair
    j, k = d1.pairs[7]
    w_rob = rotation_angle(A[j, :3, :3] @ A[k, :3, :3].T)
    w_sen = rotation_angle(Bn[j, :3, :3] @ Bn[k, :3, :3].T)
    np.testing.assert_allclose(d1.delta[7], w_sen - w_rob, atol=1e-12)
    assert d1.sigma_delta == pytest.approx(np.std(d1.delta, ddof=1))


def test_delta_metric_with_pairs():
    rng = np.random.default_rng(7)
    A = _poses(rng, 5)
    m = delta_metric(A, A, pairs=np.array([[0, 1], [2, 3], [1, 4]]))
    assert m.delta.shape == (3,)
    with pytest.raises(InputError, match="indices"):
        delta_metric(A, A, pairs=np.array([[0, 1], [2, 9]]))


def test_phi_metric_matches_direct_and_respects_mask():
    rng = np.random.default_rng(8)
    R = matrix_from_rotvec(rng.normal(scale=1.0, size=(1, 3)) + rng.normal(scale=0.01, size=(6, 8, 3)))
    valid = np.ones((6, 8), dtype=bool)
    valid[0, 3:] = False  # pose 0 has only 3 branches: skipped with min_solutions=4
    R = R.copy()
    R[0, 3:] = np.nan
    m = phi_metric(R, valid)
    assert m.pose_index.tolist() == [1, 2, 3, 4, 5]
    assert m.n_solutions.tolist() == [3, 8, 8, 8, 8, 8]
    np.testing.assert_allclose(m.sigma_phi[0], np.std(rotation_angle(R[1]), ddof=1), rtol=1e-12)
    assert m.sigma_phi_median == pytest.approx(np.median(m.sigma_phi))
    # the 'mean' variant does not depend on the sensor frame
    G = matrix_from_rotvec([0.4, -1.0, 2.0])
    a = phi_metric(R, valid, about="mean").sigma_phi
    b = phi_metric(np.where(valid[..., None, None], G @ np.nan_to_num(R), np.nan), valid, about="mean").sigma_phi
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_bad_input():
    P = apply(_poses(np.random.default_rng(9), 4), TRIPLET)
    nanP = P.copy()
    nanP[1, 0, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        distance_metric(nanP)
    with pytest.raises(ShapeError, match="at least 3 points"):
        psi_metric(P[:, :2])
    with pytest.raises(DegenerateError, match="at least 2 poses"):
        psi_metric(P[:1])
    line = np.array([[[0, 0, 0], [0.1, 0, 0], [0.25, 0, 0]]], dtype=float).repeat(3, 0)
    with pytest.raises(DegenerateError, match="collinear"):
        orientation_from_markers(line)
    bad = np.tile(np.eye(3), (4, 1, 1)) * 1.1
    with pytest.raises(InputError, match="not a rotation matrix"):
        delta_metric(bad, bad)
    R = np.tile(np.eye(3), (2, 8, 1, 1))
    v = np.ones((2, 8), dtype=bool)
    R[0, 0] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        phi_metric(R, v)
    with pytest.raises(DegenerateError, match="at least 9"):
        phi_metric(np.tile(np.eye(3), (2, 8, 1, 1)), min_solutions=9)
