"""Transitions: an obstacle that blocks the direct move; the waypoint route keeps the clearance when
sampled independently so that no body point moves more than 0.1 mm between samples."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.planning import Box, PlanConfig, Planner

from .conftest import box_task


def reference_pair_distance(world, q, k):
    """Distance of pair k at joints q by a second implementation: the numpy closed forms for a
    capsule (arm link, holder) against a box or a capsule, fcl for the rest (meshes)."""
    from finepose.planning.distance import segment_box_distance, segment_segment_distance

    if not world._exact_mask[k]:
        return world._exact_pair(q, k)
    b = world.bodies(q)
    caps = np.concatenate([b.seg, b.hold[None]])
    r = np.append(world.links.radii, world.holder_radius)
    A, S, Bm = world._pair_lists
    a = A[k]
    if S[k] is None:
        c = Bm[k]
        return float(segment_segment_distance(*caps[a], *caps[c])) - r[a] - r[c]
    mi, si = world._ms_idx
    j = list(world._box_idx).index(int(si[k]))
    E = (caps[a] - world._box_c[j]) @ world._box_R[j]
    return float(segment_box_distance(E[0], E[1], world._box_h[j])) - r[a]


def _sampled_min_distance(world, q0, q1, clearance, max_motion=1e-4):
    """Smallest pair distance along q0 -> q1 sampled at <= max_motion of any body point (an exact
    distance by a second implementation, :func:`reference_pair_distance`, for every pair whose
    bound comes within clearance + 5 mm)."""
    q0, q1 = np.asarray(q0), np.asarray(q1)

    def points(S):
        seg, hold, T_rs, _ = world.bodies(q0 + S[:, None] * (q1 - q0))
        C = np.einsum("nij,kj->nki", T_rs[:, :3, :3], world._sample_corners) + T_rs[:, None, :3, 3]
        return np.concatenate([seg.reshape(len(S), -1, 3), hold, C], axis=1)

    n = 64
    while True:  # refine until consecutive samples are within max_motion for every tracked point
        S = np.linspace(0, 1, n + 1)
        X = points(S)
        step = np.max(np.linalg.norm(np.diff(X, axis=0), axis=-1))
        if step <= max_motion:
            break
        n = int(np.ceil(n * step / max_motion * 1.05))
    d_all = []
    for k in range(0, len(S), 256):
        Sk = S[k:k + 256]
        d, _ = world._along(q0, q1 - q0, Sk)
        for i, s in enumerate(Sk):
            near = np.nonzero(d[i] < clearance + 5e-3)[0]
            for j in near:
                d[i, j] = reference_pair_distance(world, q0 + s * (q1 - q0), int(j))
        d_all.append(d.min(axis=1))
    return float(np.min(np.concatenate(d_all))), len(S)


def _obstacle_distance(world, q):
    d, names = world.distances(q, exact_all=True)
    return min(x for x, n in zip(d, names) if "obstacle" in n)


def _blocking_box(make_world, qa, qb, clearance):
    """A 30 mm cube where the sample passes in the middle of the move, clear of both end poses by 10 mm."""
    world = make_world(())
    lo, hi = world.sample.mesh.bounds
    c = 0.5 * (lo + hi)
    probes = np.array([[x, y, z] for x in (lo[0], c[0], hi[0]) for y in (lo[1], c[1], hi[1]) for z in (lo[2], hi[2])])
    for s in (0.5, 0.4, 0.6):
        T_rs = world.bodies(qa + s * (qb - qa)).T_rs
        for p in probes @ T_rs[:3, :3].T + T_rs[:3, 3]:
            T = np.eye(4)
            T[:3, 3] = p
            ob = Box("obstacle", T, np.array([0.02, 0.02, 0.02]))
            w = make_world((ob,))
            if all(_obstacle_distance(w, q) >= clearance + 0.005 for q in (qa, qb)):
                return ob
    raise AssertionError("no blocking position found")


def test_obstacle_between_two_points_gets_a_waypoint_route(setup, box_solid, box_markers):
    """Two entries: the same point and direction at free angles 180 deg apart. A cube where the
    sample passes in the middle of the direct move blocks it; the planner finds the retreat route."""
    task = box_task(box_solid, box_markers, [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    cfg = PlanConfig(transitions=False)
    free = Planner(task, setup, cfg)
    a = free.plan().points[0]
    assert a.status == "ok"
    from finepose.planning.planner import _rot_about

    qv = task.instrument.detectors[0].scattering_vector
    qb, T_b = None, None
    for ang in (180.0, 150.0, 120.0, 90.0):  # the same point and direction, the free angle turned by ang
        T = a.T_rig_sample.copy()
        T[:3, :3] = _rot_about(qv, np.radians([ang]))[0] @ T[:3, :3]
        T[:3, 3] = -T[:3, :3] @ a.point_sample
        q = setup.arm.inverse_nearest(setup.T_base_rig @ T @ np.linalg.inv(setup.T_flange_sample), a.joints)
        if np.all(np.isfinite(q)) and free.world.exact_clearance(q)[0] >= free.clearance:
            qb, T_b = q, T
            break
    assert qb is not None
    ob = _blocking_box(lambda obs: Planner(task, setup, cfg, obstacles=obs).world, a.joints, qb, free.clearance)
    pl = Planner(task, setup, cfg, obstacles=[ob])
    direct_d, _ = _sampled_min_distance(pl.world, a.joints, qb, pl.clearance)
    assert direct_d < pl.clearance  # the obstacle really blocks the direct move
    t = pl.transition(a.joints, qb, 0, 1, a.T_rig_sample, T_b)
    assert t.status == "ok" and len(t.waypoints) == 2, t.reason
    free_direct, _ = _sampled_min_distance(free.world, a.joints, qb, free.clearance)
    assert "blocked" in t.reason, (t.reason, free_direct)
    route = [a.joints, *t.waypoints, qb]
    for q0, q1 in zip(route[:-1], route[1:]):
        d, n = _sampled_min_distance(pl.world, q0, q1, pl.clearance)
        assert d >= pl.clearance, (d, n)


@pytest.mark.slow
def test_swept_check_agrees_with_dense_sampling_on_the_example(setup, box_solid, box_markers):
    """Direct moves between planned entries: where check_segment says free, dense sampling agrees."""
    V = np.stack([[[1.0, 0.0, 0.0]] * 2, [[0.0, 1.0, 0.0]] * 2])
    task = box_task(box_solid, box_markers, [[0.0, 0.0, 0.0], [30.0, 10.0, 0.0]], V)
    pl = Planner(task, setup, PlanConfig(transitions=False))
    plan = pl.plan()
    q = [e.joints for e in plan.points if e.status == "ok"]
    assert len(q) >= 3
    for q0, q1 in zip(q[:-1], q[1:]):
        ok, d, pair, s = pl.world.check_segment(q0, q1, pl.clearance)
        dense, _ = _sampled_min_distance(pl.world, q0, q1, pl.clearance)
        if ok:
            assert dense >= pl.clearance
            assert d >= dense - 1e-9 or d >= pl.clearance
        else:
            assert dense < pl.clearance + 1e-4 + 1e-9
