"""Correspondence-free marker registration (seed 000 Appendix A, done properly).

References: the true correspondence of simulated data, an independent ambiguity check
with networkx's clique enumeration, and Fitzpatrick-West for the pose error bound.
"""

import itertools

import networkx as nx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import pdist, squareform

from finepose import RegistrationError, register_markers
from finepose.errors import (
    AmbiguousRegistrationError,
    DegenerateRegistrationError,
    InputError,
    ShapeError,
    TooFewMatchesError,
)
from finepose.geometry import apply, invert, kabsch, transform_from_rotvec
from finepose.registration import register_markers_appendix_a
from finepose.sample.tre import predicted_tre_fw
from finepose.sim.layouts import observe_points, plate_layout

TOL = 5e-5


def random_pose(rng):
    return transform_from_rotvec(rng.normal(size=3), rng.uniform(-0.3, 0.3, 3) + [0.0, 0.0, 1.0])


def alternative_explanations(P, Q, tol, true_pairs):
    """Independent check (networkx): proper rigid correspondence sets, other than the truth,
    that explain at least as many measured points as the truth does."""
    DQ, DP = squareform(pdist(Q)), squareform(pdist(P))
    m, n = len(Q), len(P)
    G = nx.Graph()
    nodes = [(i, k) for i in range(m) for k in range(n)]
    G.add_nodes_from(nodes)
    for (i, k), (j, l) in itertools.combinations(nodes, 2):
        if i != j and k != l and abs(DQ[i, j] - DP[k, l]) < tol:
            G.add_edge((i, k), (j, l))
    truth = {tuple(p) for p in true_pairs}
    T_true = kabsch(Q[true_pairs[:, 0]], P[true_pairs[:, 1]]).T
    out = []
    for clique in nx.find_cliques(G):
        if len(clique) < max(3, len(truth) - 1):
            continue
        pairs = np.array(clique)
        fit = kabsch(Q[pairs[:, 0]], P[pairs[:, 1]], min_condition=0.0) if len(pairs) >= 3 else None
        if fit is None or fit.residuals.max() > 2 * tol:
            continue
        # explained points under this pose
        Pm = apply(invert(fit.T), P)
        D = np.linalg.norm(Q[:, None] - Pm[None], axis=2)
        support = int(np.sum(D.min(axis=1) <= 2 * tol))
        differs = np.max(np.linalg.norm(apply(fit.T, Q[true_pairs[:, 0]]) - apply(T_true, Q[true_pairs[:, 0]]), axis=1)) > 3 * tol
        if differs and support >= len(truth):
            out.append(pairs)
    return out


@given(
    n=st.integers(4, 40),
    missing=st.floats(0.0, 0.4),
    spurious=st.floats(0.0, 0.3),
    noise_frac=st.floats(0.0, 1.0 / 3.0),
    seed=st.integers(0, 2**31 - 1),
)
@settings(max_examples=int(__import__('os').environ.get('FINEPOSE_HYPOTHESIS_EXAMPLES', 150)), deadline=None)
def test_correct_correspondence_or_true_ambiguity(n, missing, spurious, noise_frac, seed):
    rng = np.random.default_rng(seed)
    P, _ = plate_layout(n, rng=rng)
    T = random_pose(rng)
    n_seen = n - int(missing * n)
    n_spur = int(spurious * n_seen)
    noise = noise_frac * TOL  # RMS 3D error of a measured point: up to tolerance / 3
    Q, truth = observe_points(P, T, missing=missing, n_spurious=n_spur, noise=noise, rng=rng)
    true_pairs = np.array([(i, k) for i, k in enumerate(truth) if k >= 0])
    try:
        r = register_markers(P, Q, TOL)
    except AmbiguousRegistrationError:
        # Only acceptable when an independent check finds a real alternative explanation.
        assert alternative_explanations(P, Q, TOL, true_pairs), "ambiguity reported for an unambiguous layout"
        return
    except DegenerateRegistrationError:
        seen = P[truth[truth >= 0]]
        sv = np.linalg.svd(seen - seen.mean(0), compute_uv=False)
        assert sv[1] / sv[0] < 1e-3
        return
    got = {int(i): int(k) for i, k in r.pairs}
    assert got == {int(i): int(k) for i, k in true_pairs}
    # Pose within the noise-level bound: at every marker, 5x the Fitzpatrick-West RMS TRE.
    err = np.linalg.norm(apply(r.T_ref_meas @ T, P) - P, axis=1)
    bound = 5 * predicted_tre_fw(P[true_pairs[:, 1]], P, max(noise, 1e-9)) + 1e-9
    assert np.all(err <= bound)
    np.testing.assert_allclose(r.residuals, np.linalg.norm(apply(r.T_ref_meas, Q[r.pairs[:, 0]]) - P[r.pairs[:, 1]], axis=1), atol=1e-12)
    assert abs(r.rms - np.sqrt(np.mean(r.residuals**2))) < 1e-15


def test_exact_data_exact_pose_and_stable_api():
    rng = np.random.default_rng(7)
    P, _ = plate_layout(20, rng=rng)
    T = random_pose(rng)
    Q, truth = observe_points(P, T, missing=0.2, n_spurious=4, rng=rng)
    r = register_markers(P, Q, tolerance=5e-5)
    assert r.T_ref_meas.shape == (4, 4) and r.pairs.shape[1] == 2 and r.pairs.dtype.kind == "i"
    np.testing.assert_allclose(r.T_ref_meas, invert(T), atol=1e-9)
    assert r.rms < 1e-9
    assert set(r.unmatched.tolist()) == set(np.nonzero(truth < 0)[0].tolist())
    assert len(r.missing) == 4
    assert isinstance(RegistrationError("x"), ValueError)


def square(side=0.02):
    return np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0.0]])


@pytest.mark.parametrize("k", [3, 4, 5, 6, 8])
def test_regular_polygons_are_ambiguous(k):
    ang = np.linspace(0, 2 * np.pi, k + 1)[:-1]
    P = np.column_stack([0.03 * np.cos(ang), 0.03 * np.sin(ang), np.zeros(k)])
    T = random_pose(np.random.default_rng(k))
    with pytest.raises(AmbiguousRegistrationError, match="ambiguous"):
        register_markers(P, apply(T, P), TOL)


def test_square_is_ambiguous_even_inside_a_larger_layout():
    rng = np.random.default_rng(8)
    P = np.vstack([square(), plate_layout(8, rng=rng)[0] + [0.0, 0.0, 0.03]])
    T = random_pose(rng)
    with pytest.raises(AmbiguousRegistrationError):
        register_markers(P, apply(T, P[:4]), TOL)  # only the square seen
    r = register_markers(P, apply(T, P), TOL)  # the whole layout is fine
    assert len(r.pairs) == len(P)


def test_planar_mirror_symmetric_subset_is_ambiguous():
    # An isosceles trapezoid on the top face: its mirror image is a rotation of it.
    trap = np.array([[-0.02, 0, 0], [0.02, 0, 0], [0.01, 0.03, 0], [-0.01, 0.03, 0]])
    others = np.array([[0.035, -0.02, 0.0], [-0.04, 0.025, 0.004], [0.003, -0.03, 0.008]])
    P = np.vstack([trap, others])
    T = random_pose(np.random.default_rng(9))
    with pytest.raises(AmbiguousRegistrationError):
        register_markers(P, apply(T, trap), TOL)
    assert len(register_markers(P, apply(T, P[[0, 1, 2, 3, 5]]), TOL).pairs) == 5


def test_non_planar_mirror_image_is_rejected_not_matched():
    # Subset symmetric about the plane x = 0 but not planar: the mirror correspondence is
    # distance-consistent, yet only a reflection (det = -1) realises it, so it must not count.
    P = np.array([[0, 0, 0], [0.03, 0.01, 0.005], [-0.03, 0.01, 0.005], [0, 0.04, 0.008],
                  [0.011, -0.02, 0.002], [0.04, -0.03, 0.0]])
    T = random_pose(np.random.default_rng(10))
    r = register_markers(P, apply(T, P[:4]), TOL)
    assert r.pairs.tolist() == [[0, 0], [1, 1], [2, 2], [3, 3]]
    # A mirrored measurement of an asymmetric 3D layout matches nothing rigidly.
    P3, _ = plate_layout(10, rng=3)
    with pytest.raises(TooFewMatchesError, match="mirror|consistent"):
        register_markers(P3, apply(T, P3 * [1.0, 1.0, -1.0]), TOL)


def test_spurious_point_that_fits_the_distances_is_dropped():
    rng = np.random.default_rng(11)
    P, _ = plate_layout(15, rng=rng)
    T = random_pose(rng)
    Q = apply(T, P) + rng.normal(scale=3e-6, size=P.shape)
    Q[4] += np.array([3.5e-5, 0.0, 0.0]) @ T[:3, :3].T  # inside the gate, 10x the noise: an outlier
    r = register_markers(P, Q, TOL)
    assert 4 in r.dropped and 4 not in r.pairs[:, 0]
    assert len(r.pairs) == 14


def test_paper_heuristic_fails_where_cliques_do_not():
    """Appendix A matches every point (spurious ones too) by edge counts; its candidates come from
    consecutive points only. Measured sets with many spurious points break it; ours does not."""
    rng = np.random.default_rng(12)
    fails_paper = 0
    for _ in range(30):
        P, _ = plate_layout(12, rng=rng)
        T = random_pose(rng)
        Q, truth = observe_points(P, T, missing=0.25, n_spurious=9, noise=1e-5, rng=rng)
        true = {i: int(k) for i, k in enumerate(truth) if k >= 0}
        ours = register_markers(P, Q, TOL)
        assert {int(i): int(k) for i, k in ours.pairs} == true
        try:
            theirs = register_markers_appendix_a(P, Q, TOL)
            ok = all(true.get(int(i)) == int(k) for i, k in theirs.pairs)
        except RegistrationError:
            ok = False
        fails_paper += not ok
    assert fails_paper > 0


def test_errors_name_the_cause():
    P, _ = plate_layout(10, rng=1)
    with pytest.raises(TooFewMatchesError, match="at least 3"):
        register_markers(P, P[:2], TOL)
    with pytest.raises(TooFewMatchesError, match="at least 3 markers"):
        register_markers(P[:2], P, TOL)
    line = np.outer(np.linspace(0, 0.1, 5), [1.0, 0.3, 0.0])
    line[:, 2] = 0
    line += np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    with pytest.raises(DegenerateRegistrationError, match="collinear"):
        register_markers(line * [1, 1.37, 1], line * [1, 1.37, 1], TOL)
    with pytest.raises(ShapeError, match="NaN"):
        register_markers(P, np.full((5, 3), np.nan), TOL)
    with pytest.raises(ShapeError, match=r"\(N, 3\)"):
        register_markers(P, P[:, :2], TOL)
    with pytest.raises(InputError, match="tolerance"):
        register_markers(P, P, -1.0)
    with pytest.raises(InputError, match="millimetres"):
        register_markers(P * 1e3, P * 1e3, TOL)
    with pytest.raises(TooFewMatchesError, match="consistent"):
        register_markers(P, np.random.default_rng(0).uniform(-0.05, 0.05, (8, 3)), TOL)
