"""finepose.geometry against scipy's Rotation, closed forms and invariants."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from finepose import geometry as g
from finepose.errors import DegenerateError, InputError, ShapeError

rotvecs = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


def random_transforms(rng, n):
    R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    return g.transform_from(R, rng.uniform(-1, 1, (n, 3)))


def test_rotvec_matches_scipy():
    rng = np.random.default_rng(0)
    rv = rng.normal(size=(500, 3))
    rv *= (rng.uniform(0, np.pi - 1e-6, 500) / np.linalg.norm(rv, axis=1))[:, None]
    R = g.matrix_from_rotvec(rv)
    np.testing.assert_allclose(R, Rotation.from_rotvec(rv).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(g.rotvec_from_matrix(R), rv, atol=1e-12)


def test_rotvec_small_and_near_pi():
    tiny = np.array([1e-9, -2e-9, 3e-10])
    np.testing.assert_allclose(g.rotvec_from_matrix(g.matrix_from_rotvec(tiny)), tiny, rtol=1e-6, atol=1e-18)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R = g.matrix_from_rotvec(axis * (np.pi - 1e-9))
    back = g.rotvec_from_matrix(R)
    assert abs(np.linalg.norm(back) - (np.pi - 1e-9)) < 1e-7
    assert abs(abs(back @ axis) - np.linalg.norm(back)) < 1e-7
    assert g.rotation_angle(np.eye(3)) == 0.0


@given(rotvecs, rotvecs)
@settings(max_examples=60, deadline=None)
def test_relative_angle_is_a_metric(a, b):
    Ra, Rb = g.matrix_from_rotvec(a), g.matrix_from_rotvec(b)
    expected = Rotation.from_matrix(Ra.T @ Rb).magnitude()
    assert abs(g.rotation_angle_between(Ra, Rb) - expected) < 1e-9
    assert abs(g.rotation_angle_between(Ra, Rb) - g.rotation_angle_between(Rb, Ra)) < 1e-9


def test_quaternion_round_trip_and_order():
    rng = np.random.default_rng(1)
    R = Rotation.random(200, random_state=1).as_matrix()
    q = g.quaternion_from_matrix(R)
    assert np.all(q[:, 0] >= 0)
    xyzw = Rotation.from_matrix(R).as_quat()  # scipy: (x, y, z, w)
    ref = np.column_stack([xyzw[:, 3], xyzw[:, :3]]) * np.sign(xyzw[:, 3:4])
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(g.matrix_from_quaternion(q), R, atol=1e-14)
    with pytest.raises(InputError, match="zero quaternion"):
        g.matrix_from_quaternion([0, 0, 0, 0])
    del rng


def test_compose_invert_apply():
    rng = np.random.default_rng(2)
    T_a_b, T_b_c = random_transforms(rng, 10), random_transforms(rng, 10)
    T_a_c = g.compose(T_a_b, T_b_c)
    p_c = rng.normal(size=(10, 5, 3))
    np.testing.assert_allclose(g.apply(T_a_c, p_c), g.apply(T_a_b, g.apply(T_b_c, p_c)), atol=1e-14)
    np.testing.assert_allclose(g.invert(T_a_c) @ T_a_c, np.broadcast_to(np.eye(4), (10, 4, 4)), atol=1e-14)
    np.testing.assert_allclose(g.invert(T_a_b), np.linalg.inv(T_a_b), atol=1e-13)
    single = g.apply(T_a_b[0], p_c[0, 0])
    np.testing.assert_allclose(single, T_a_b[0, :3, :3] @ p_c[0, 0] + T_a_b[0, :3, 3], atol=1e-15)


def test_project_to_so3_is_nearest_rotation():
    rng = np.random.default_rng(3)
    R = Rotation.random(50, random_state=3).as_matrix()
    M = R + rng.normal(scale=1e-3, size=R.shape)
    P = g.project_to_so3(M)
    assert np.allclose(np.linalg.det(P), 1.0)
    np.testing.assert_allclose(np.swapaxes(P, -1, -2) @ P, np.broadcast_to(np.eye(3), P.shape), atol=1e-12)
    # Nearest: no small perturbation of the projection is closer to M.
    for k in range(5):
        d0 = np.linalg.norm(P[k] - M[k])
        for _ in range(20):
            Q = g.matrix_from_rotvec(rng.normal(scale=1e-4, size=3)) @ P[k]
            assert np.linalg.norm(Q - M[k]) >= d0 - 1e-15
    # A reflection is fixed to a proper rotation.
    refl = np.diag([1.0, 1.0, -1.0])
    assert np.isclose(np.linalg.det(g.project_to_so3(refl)), 1.0)


def test_chordal_mean_against_brute_force():
    rng = np.random.default_rng(4)
    R0 = Rotation.random(random_state=4).as_matrix()
    Rs = g.matrix_from_rotvec(rng.normal(scale=0.2, size=(30, 3))) @ R0
    w = rng.uniform(0.1, 2.0, 30)
    M = g.chordal_mean(Rs, w)

    def cost(R):
        return np.sum(w * np.sum((Rs - R) ** 2, axis=(1, 2)))

    from scipy.optimize import minimize

    best = minimize(lambda v: cost(g.matrix_from_rotvec(v) @ R0), np.zeros(3), method="Nelder-Mead",
                    options=dict(xatol=1e-12, fatol=1e-14, maxiter=4000))
    assert g.rotation_angle_between(M, g.matrix_from_rotvec(best.x) @ R0) < 1e-5
    assert g.rotation_angle_between(g.chordal_mean(np.stack([R0] * 3)), R0) < 1e-12
    with pytest.raises(InputError, match="weights"):
        g.chordal_mean(Rs, -w)


@given(st.integers(3, 40), st.integers(0, 10_000), st.booleans())
@settings(max_examples=60, deadline=None)
def test_kabsch_recovers_exact_transform(n, seed, with_scale):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-0.05, 0.05, (n, 3))
    T = random_transforms(rng, 1)[0]
    s = rng.uniform(0.5, 2.0) if with_scale else 1.0
    Q = s * P @ T[:3, :3].T + T[:3, 3]
    r = g.kabsch(P, Q, with_scale=with_scale)
    np.testing.assert_allclose(r.T, T, atol=1e-9)
    assert abs(r.scale - s) < 1e-9
    assert r.rms < 1e-9


def test_kabsch_weighted_matches_direct_minimisation():
    rng = np.random.default_rng(5)
    P = rng.uniform(-0.05, 0.05, (12, 3))
    T = random_transforms(rng, 1)[0]
    Q = g.apply(T, P) + rng.normal(scale=1e-4, size=P.shape)
    w = rng.uniform(0.1, 3.0, 12)
    r = g.kabsch(P, Q, w)

    def cost(x):
        Tx = g.transform_from_rotvec(x[:3], x[3:])
        return np.sum(w * np.sum((g.apply(Tx, P) - Q) ** 2, axis=1))

    from scipy.optimize import least_squares

    x0 = np.concatenate(g.rotvec_translation_from_transform(r.T))
    fun = lambda x: (np.sqrt(w)[:, None] * (g.apply(g.transform_from_rotvec(x[:3], x[3:]), P) - Q)).ravel()  # noqa: E731
    sol = least_squares(fun, x0 + 1e-3, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    assert cost(x0) <= cost(sol.x) * (1 + 1e-9)


def test_kabsch_rejects_mirror_and_degenerate_input():
    rng = np.random.default_rng(6)
    P = rng.uniform(-0.05, 0.05, (8, 3))
    mirrored = P * np.array([1.0, 1.0, -1.0])
    r = g.kabsch(P, mirrored)
    assert np.isclose(np.linalg.det(r.T[:3, :3]), 1.0)  # never a reflection
    assert r.rms > 1e-3  # ... so a mirror image does not fit
    with pytest.raises(DegenerateError, match="at least 3"):
        g.kabsch(P[:2], P[:2])
    line = np.outer(np.linspace(0, 0.1, 6), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateError, match="collinear"):
        g.kabsch(line, line + 0.01)
    with pytest.raises(ShapeError, match=r"\(N, 3\)"):
        g.kabsch(P[:, :2], P[:, :2])
    with pytest.raises(ShapeError, match="NaN"):
        g.kabsch(np.full((4, 3), np.nan), P[:4])
    with pytest.raises(ShapeError, match="same N"):
        g.kabsch(P, P[:5])


def test_validation_messages():
    with pytest.raises(ShapeError, match=r"shape \(4, 4\), got array-like object|shape \(4, 4\), got array with shape \(3, 4\)"):
        g.as_transform(np.zeros((3, 4)))
    with pytest.raises(InputError, match="not a rotation matrix"):
        g.as_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ShapeError, match="numeric"):
        g.as_points("abc")
    T = g.as_transform(np.eye(4))
    assert T.dtype == np.float64


def test_rigid_motion_basis_spans_the_small_rigid_motions_of_a_point_set():
    """Against first-order rigid motions built directly (a small rotation about a random axis and a
    shift, applied with matrix_from_rotvec): the basis is orthonormal, holds every such motion and
    nothing of a non-rigid one (a scale)."""
    from finepose.geometry import matrix_from_rotvec, rigid_motion_basis

    g = np.random.default_rng(3)
    P = g.normal(size=(9, 3)) * 0.05
    Q = rigid_motion_basis(P)
    assert Q.shape == (27, 6)
    np.testing.assert_allclose(Q.T @ Q, np.eye(6), atol=1e-12)
    for _ in range(5):
        w, t = g.normal(size=3) * 1e-7, g.normal(size=3) * 1e-7
        d = (P @ matrix_from_rotvec(w).T + t - P).ravel()
        np.testing.assert_allclose(Q @ (Q.T @ d), d, atol=1e-6 * np.linalg.norm(d))
    scale = (P - P.mean(axis=0)).ravel()
    assert np.linalg.norm(Q.T @ scale) < 1e-12 * np.linalg.norm(scale) + 1e-14
