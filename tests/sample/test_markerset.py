"""MarkerSet and MeasurementPoints: validation, derived sets, invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from finepose.errors import InputError, ShapeError
from finepose.geometry import apply, invert, matrix_from_rotvec, transform_from_rotvec
from finepose.sample import MarkerSet, MeasurementPoints

coords = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False, width=64)


def point_arrays(min_n=1, max_n=20):
    return st.integers(min_n, max_n).flatmap(lambda n: arrays(np.float64, (n, 3), elements=coords))


def rigid_transforms():
    vec = st.lists(st.floats(-3.0, 3.0, allow_nan=False), min_size=3, max_size=3)
    return st.tuples(vec, vec).map(lambda rt: transform_from_rotvec(np.array(rt[0]), np.array(rt[1])))


def _plate(n=6, seed=0):
    rng = np.random.default_rng(seed)
    P = rng.uniform([0, 0, 0], [0.1, 0.075, 0.01], (n, 3))
    return MarkerSet(
        P,
        ids=[f"M{i}" for i in range(n)],
        diameters=rng.uniform(0.5e-3, 4e-3, n),
        normals=rng.normal(size=(n, 3)),
    )


# --------------------------------------------------------------------------- construction
def test_arrays_are_read_only_copies():
    P = np.zeros((3, 3))
    P[:, 0] = [0.0, 0.01, 0.02]
    m = MarkerSet(P)
    P[0, 0] = 5.0  # the caller's array changes, the set does not
    assert m.P_sample[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        m.P_sample[0, 0] = 1.0
    assert len(m) == 3


def test_normals_are_normalised_and_ids_become_strings():
    m = MarkerSet(np.eye(3), ids=[1, 2, 3], normals=[[0, 0, 2.0], [3.0, 4.0, 0], [0, -0.5, 0]])
    np.testing.assert_allclose(m.normals, [[0, 0, 1], [0.6, 0.8, 0], [0, -1, 0]], atol=1e-15)
    assert m.ids.tolist() == ["1", "2", "3"]
    assert m.index_of(2) == 1 and m.index_of("3") == 2


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        (dict(P_sample=np.zeros((3, 2))), ShapeError, r"expected points with shape \(N, 3\)"),
        (dict(P_sample=np.zeros((0, 3))), ShapeError, "at least 1 points"),
        (dict(P_sample=[[0, 0, np.nan]]), ShapeError, "NaN"),
        (dict(P_sample=np.zeros((2, 4, 3))), ShapeError, r"expected shape \(N, 3\)"),
        (dict(P_sample=np.eye(3), ids=["a", "b", "a"]), InputError, r"duplicate id 'a' at rows \[0, 2\]"),
        (dict(P_sample=np.eye(3), ids=["a", "b"]), ShapeError, r"ids: expected shape \(3,\)"),
        (dict(P_sample=np.eye(3), ids=["a", "b c", "d"]), InputError, "no whitespace"),
        (dict(P_sample=np.eye(3), ids=["a", "", "d"]), InputError, "non-empty"),
        (dict(P_sample=np.eye(3), ids=["a", "b;", "d"]), InputError, "marker 1 has id 'b;'"),
        (dict(P_sample=np.eye(3), ids=[1.0, 2.0, 3.0]), InputError, "got floats"),
        (dict(P_sample=np.eye(3), diameters=[1e-3, 0.0, 1e-3]), InputError, "must be positive"),
        (dict(P_sample=np.eye(3), diameters=[1e-3, 1e-3]), ShapeError, r"expected shape \(3,\)"),
        (dict(P_sample=np.eye(3), diameters=[1e-3, np.inf, 1e-3]), ShapeError, "NaN or infinite"),
        (dict(P_sample=np.eye(3), normals=np.eye(3)[:2]), ShapeError, r"expected shape \(3, 3\)"),
        (dict(P_sample=np.eye(3), normals=[[0, 0, 1], [0, 0, 0], [1, 0, 0]]), InputError, "row 1 is a zero vector"),
    ],
)
def test_invalid_marker_sets_are_rejected(kwargs, err, match):
    with pytest.raises(err, match=match):
        MarkerSet(**kwargs)


# --------------------------------------------------------------------------- subset / transformed
def test_subset_by_indices_mask_and_slice():
    m = _plate(6)
    s = m.subset([4, 1])
    np.testing.assert_array_equal(s.P_sample, m.P_sample[[4, 1]])
    assert s.ids.tolist() == ["M4", "M1"]
    np.testing.assert_array_equal(s.diameters, m.diameters[[4, 1]])
    np.testing.assert_array_equal(s.normals, m.normals[[4, 1]])
    mask = np.array([True, False, True, False, False, True])
    assert m.subset(mask).ids.tolist() == ["M0", "M2", "M5"]
    assert m.subset(slice(None, None, 2)).ids.tolist() == ["M0", "M2", "M4"]
    assert m.subset([-1]).ids.tolist() == ["M5"]


@pytest.mark.parametrize(
    "indices, err, match",
    [
        ([0, 6], InputError, "out of range for a set of 6 points"),
        ([], InputError, "no markers selected"),
        (np.array([True, False]), ShapeError, r"boolean mask must have shape \(6,\)"),
        ([0.5], ShapeError, "integer indices"),
        ([1, 1], InputError, "duplicate id 'M1'"),
    ],
)
def test_subset_errors(indices, err, match):
    with pytest.raises(err, match=match):
        _plate(6).subset(indices)


def test_index_of_errors():
    with pytest.raises(InputError, match="no marker with id 'X'"):
        _plate(3).index_of("X")
    with pytest.raises(InputError, match="has no ids"):
        MarkerSet(np.eye(3)).index_of("1")


def test_transformed_rejects_non_rigid_and_stacks():
    m = _plate(4)
    with pytest.raises(ShapeError, match=r"shape \(4, 4\)"):
        m.transformed(np.eye(3))
    with pytest.raises(InputError, match="not a rotation matrix"):
        m.transformed(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ShapeError, match="single"):
        m.transformed(np.stack([np.eye(4)] * 2))


@settings(max_examples=60, deadline=None)
@given(P=point_arrays(), T=rigid_transforms())
def test_transformed_preserves_distances_and_inverts(P, T):
    n = len(P)
    rng = np.random.default_rng(n)
    m = MarkerSet(P, ids=[f"p{i}" for i in range(n)], normals=rng.normal(size=(n, 3)) + 0.1)
    mt = m.transformed(T)
    D = np.linalg.norm(P[:, None] - P[None], axis=-1)
    Dt = np.linalg.norm(mt.P_sample[:, None] - mt.P_sample[None], axis=-1)
    np.testing.assert_allclose(Dt, D, atol=1e-12)
    np.testing.assert_allclose(mt.P_sample, P @ T[:3, :3].T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(mt.normals, m.normals @ T[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(mt.normals, axis=1), 1.0, atol=1e-12)
    back = mt.transformed(invert(T))
    np.testing.assert_allclose(back.P_sample, P, atol=1e-12)
    np.testing.assert_allclose(back.normals, m.normals, atol=1e-12)
    assert back.ids.tolist() == m.ids.tolist()


@settings(max_examples=60, deadline=None)
@given(P=point_arrays(min_n=2), data=st.data())
def test_subset_is_row_selection(P, data):
    n = len(P)
    idx = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=n, unique=True))
    m = MarkerSet(P, ids=[f"m{i}" for i in range(n)], diameters=np.linspace(1e-3, 2e-3, n))
    s = m.subset(idx)
    assert len(s) == len(idx)
    np.testing.assert_array_equal(s.P_sample, P[idx])
    assert s.ids.tolist() == [f"m{i}" for i in idx]
    np.testing.assert_array_equal(s.diameters, m.diameters[idx])
    assert m.subset(np.arange(n)) == m


@settings(max_examples=40, deadline=None)
@given(P=point_arrays())
def test_equality_is_by_value(P):
    a = MarkerSet(P)
    b = MarkerSet(P.copy())
    assert a == b
    Q = P.copy()
    Q[0, 0] += 1.0
    assert a != MarkerSet(Q)
    assert a != MarkerSet(P, ids=[str(i) for i in range(len(P))])


# --------------------------------------------------------------------------- MeasurementPoints
def test_measurement_points_vectors_and_directions():
    pts = np.array([[0.0, 0, 0], [0.01, 0, 0]])
    V = np.array([[1.0, 0, 0, 0, 0, -1], [0, 1.0, 0, 0, 0, 0]])  # zero = no measurement
    mp = MeasurementPoints(pts, vectors=V)
    assert mp.vectors.shape == (1, 2, 6) and mp.n_detectors == 2 and mp.n_alignments == 1
    np.testing.assert_array_equal(mp.directions(detector=1), [[0, 0, -1], [0, 0, 0]])
    assert mp.enabled.tolist() == [True, True]
    R = matrix_from_rotvec([0.2, -0.4, 0.9])
    T = transform_from_rotvec([0.2, -0.4, 0.9], [0.1, 0.2, 0.3])
    mt = mp.transformed(T)
    np.testing.assert_allclose(mt.points, apply(T, pts), atol=1e-15)
    np.testing.assert_allclose(mt.directions(detector=0), mp.directions(detector=0) @ R.T, atol=1e-15)
    np.testing.assert_allclose(mt.directions(detector=1), mp.directions(detector=1) @ R.T, atol=1e-15)


@pytest.mark.parametrize(
    "kwargs, err, match",
    [
        (dict(points=np.zeros((2, 3)), vectors=np.zeros((2, 4))), ShapeError, r"\(M, 3k\)"),
        (dict(points=np.zeros((2, 3)), vectors=np.zeros((3, 3))), ShapeError, "M = 2 points"),
        (dict(points=np.zeros((2, 3)), vectors=[[1, 0, 0], [0.5, 0, 0]]), InputError, "point 1, detector 0 has length 0.5"),
        (dict(points=np.zeros((2, 3)), vectors=[[1, 0, 0], [np.nan, 0, 0]]), ShapeError, "NaN"),
        (dict(points=np.zeros((2, 3)), enabled=[1, 0]), ShapeError, "boolean array"),
        (dict(points=np.zeros((2, 2))), ShapeError, r"shape \(N, 3\)"),
    ],
)
def test_invalid_measurement_points(kwargs, err, match):
    with pytest.raises(err, match=match):
        MeasurementPoints(**kwargs)


def test_directions_errors():
    with pytest.raises(InputError, match="no vectors"):
        MeasurementPoints(np.zeros((1, 3))).directions()
    with pytest.raises(InputError, match="out of range"):
        MeasurementPoints(np.zeros((1, 3)), vectors=[[1.0, 0, 0]]).directions(detector=1)
