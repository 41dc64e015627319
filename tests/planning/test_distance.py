"""Closed-form segment-box and segment-segment distances (numpy reference and the compiled
kernels of the collision world) against brute force and fcl."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.planning.distance import _seg_box, _seg_seg, segment_box_distance, segment_segment_distance


def _segments(rng, n):
    P0 = rng.normal(size=(n, 3)) * 0.3
    P1 = P0 + rng.normal(size=(n, 3)) * 0.3
    P1[: n // 10] = P0[: n // 10]  # points
    P1[n // 10: n // 5, 1:] = P0[n // 10: n // 5, 1:]  # along a box axis
    return P0, P1


def test_segment_box_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 200
    P0, P1 = _segments(rng, n)
    h = rng.uniform(0.01, 0.2, (n, 3))
    d = segment_box_distance(P0, P1, h)
    t = np.linspace(0, 1, 20001)
    brute = np.empty(n)
    for i in range(n):  # a dense sampling can only overestimate, by at most half a step
        P = P0[i] + t[:, None] * (P1[i] - P0[i])
        g = np.maximum(np.abs(P) - h[i], 0.0)
        brute[i] = np.sqrt(np.min(np.sum(g * g, axis=1)))
    step = np.linalg.norm(P1 - P0, axis=1) / 20000
    assert np.all(d <= brute + 1e-12)
    assert np.all(d >= brute - 0.5 * step - 1e-12)
    assert np.sum(d == 0.0) > 5  # some enter the box
    compiled = np.array([_seg_box(*P0[i], *P1[i], *h[i]) for i in range(n)])
    np.testing.assert_allclose(compiled, d, rtol=0, atol=1e-14)


def test_segment_segment_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    n = 100
    P0, P1 = _segments(rng, n)
    Q0 = rng.normal(size=(n, 3)) * 0.3
    Q1 = Q0 + rng.normal(size=(n, 3)) * 0.3
    Q1[:15] = Q0[:15]
    Q1[15:50] = Q0[15:50] + (P1 - P0)[15:50] * rng.uniform(-2, 2, (35, 1))  # parallel pairs
    d = segment_segment_distance(P0, P1, Q0, Q1)
    t = np.linspace(0, 1, 401)
    for i in range(n):
        A = P0[i] + t[:, None] * (P1[i] - P0[i])
        B = Q0[i] + t[:, None] * (Q1[i] - Q0[i])
        brute = np.sqrt(np.min(np.sum((A[:, None] - B[None]) ** 2, axis=-1)))
        step = (np.linalg.norm(P1[i] - P0[i]) + np.linalg.norm(Q1[i] - Q0[i])) / 400
        assert d[i] <= brute + 1e-12 and d[i] >= brute - step
        assert abs(_seg_seg(P0[i], P1[i], Q0[i], Q1[i]) - d[i]) < 1e-14


def test_world_pair_bounds_against_fcl(setup, box_solid, box_markers):
    """At random joints: capsule pairs are exact (numpy reference to 1e-12 m; fcl's GJK distance is
    never below them and above by at most 0.1 mm + 0.2 %: fcl overestimates capsule distances), and
    no other pair's bound exceeds fcl's distance."""
    from finepose.planning import Planner

    from .conftest import box_task
    from .test_transitions import reference_pair_distance

    task = box_task(box_solid, box_markers, [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    w = Planner(task, setup).world
    rng = np.random.default_rng(2)
    arm = setup.arm
    Q = rng.uniform(arm.limits[:, 0] * 0.6, arm.limits[:, 1] * 0.6, (12, 6))
    ex = w._exact_mask
    assert ex.sum() > 20
    n_close = 0
    for q in Q:
        bound, _ = w.distances(q, cutoff=-1.0)  # bounds and closed forms only, no fcl
        ref, _ = w.distances(q, exact_all=True)  # fcl for every pair
        assert np.all(bound[~ex] <= np.maximum(ref[~ex], 0.0) + 1e-9)
        pos = ex & (ref > 0)
        assert np.all(bound[pos] <= ref[pos] + 1e-9)
        assert np.all(bound[pos] >= ref[pos] - 1e-4 - 2e-3 * ref[pos])
        for k in np.nonzero(ex & (bound < 0.2))[0]:
            n_close += 1
            assert abs(bound[k] - reference_pair_distance(w, q, int(k))) < 1e-12
    assert n_close > 5


@pytest.mark.parametrize("name", ["tx2-60l", "rx160"])
def test_compiled_chain_matches_the_kinematics(name, box_solid):
    """The capsule model's compiled chain against robot.forward_kinematics and capsule_segments."""
    from finepose.instrument import instrument_preset
    from finepose.planning import CollisionWorld
    from finepose.robot import preset
    from finepose.robot.collision import capsule_segments

    arm = preset(name)
    rng = np.random.default_rng(3)
    T_base_rig = np.eye(4)
    T_base_rig[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0] * np.array([1, 1, 1])
    if np.linalg.det(T_base_rig[:3, :3]) < 0:
        T_base_rig[:3, 0] *= -1
    T_base_rig[:3, 3] = [0.6, 0.1, 0.7]
    T_fs = np.eye(4)
    T_fs[:3, 3] = [0.0, 0.0, 0.08]
    w = CollisionWorld(arm, T_base_rig, T_fs, box_solid, instrument_preset("stress-spec"), floor=False)
    Q = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (50, 6))
    b = w.bodies(Q)
    T_rb = np.linalg.inv(T_base_rig)
    T_bf = arm.forward(Q)
    np.testing.assert_allclose(b.T_rs, T_rb @ T_bf @ T_fs, atol=1e-12)
    np.testing.assert_allclose(b.seg, capsule_segments(arm, Q) @ T_rb[:3, :3].T + T_rb[:3, 3], atol=1e-12)
    np.testing.assert_allclose(b.hold[:, 0], (T_rb @ T_bf)[:, :3, 3], atol=1e-12)
