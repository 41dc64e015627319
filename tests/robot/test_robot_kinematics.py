"""OPW forward and inverse kinematics against independent references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from finepose.errors import InputError, JointLimitError, ShapeError
from finepose.geometry import rotation_angle_between, transform_from_rotvec
from finepose.robot import (
    BRANCH_LABELS,
    REASON_JOINT_LIMIT,
    REASON_UNREACHABLE,
    SINGULAR_ELBOW,
    SINGULAR_SHOULDER,
    SINGULAR_WRIST,
    OPWArm,
    joints_from_theta,
    preset,
    preset_names,
)

PRESETS = preset_names()


def _random_joints(arm, n, rng):
    return rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (n, 6))


def _fk_errors(arm, Q, T):
    """Position (m) and angle (rad) errors of FK of every finite branch row of Q (..., 8, 6)."""
    ok = ~np.isnan(Q[..., 0])
    Tq = arm.forward(np.where(np.isnan(Q), 0.0, Q))
    pe = np.linalg.norm(Tq[..., :3, 3] - T[..., None, :3, 3], axis=-1)[ok]
    ae = rotation_angle_between(Tq, T[..., None, :, :])[ok]
    return pe, ae


# --------------------------------------------------------------------------- forward
@pytest.mark.parametrize("name", PRESETS)
def test_forward_matches_elementary_chain(name, rh):
    arm = preset(name)
    rng = np.random.default_rng(1)
    q = _random_joints(arm, 50, rng)
    T = arm.forward(q)
    ref = np.stack([rh.elementary_chain(arm, qi) for qi in q])
    np.testing.assert_allclose(T, ref, atol=1e-14)


def test_forward_with_offsets_signs_and_flange_matches_elementary_chain(rh):
    arm = OPWArm(
        "odd", 0.1, -0.05, 0.03, 0.5, 0.6, 0.45, 0.1,
        offsets=[0.1, -np.pi / 2, 0.3, 0.0, -0.2, 0.5], signs=[-1, 1, 1, -1, 1, -1],
        T_link6_flange=transform_from_rotvec([0.1, 0.2, -0.3], [0.01, -0.02, 0.03]),
    )
    rng = np.random.default_rng(2)
    q = rng.uniform(-np.pi, np.pi, (30, 6))
    ref = np.stack([rh.elementary_chain(arm, qi) for qi in q])
    np.testing.assert_allclose(arm.forward(q), ref, atol=1e-14)


def test_forward_at_zero_stands_straight_up():
    arm = preset("tx2-60l")
    T = arm.forward(np.zeros(6))
    # Flange above the base at c1 + c2 + c3 + c4, offset b sideways, pointing up.
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.02, 0.375 + 0.40 + 0.45 + 0.07], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-15)


def test_lwr_preset_equals_seven_axis_dh_chain_with_j3_locked():
    # Standard DH table of the KUKA LWR 4+ (d in m, alpha in rad, a = 0), J3 = 0.
    d = [0.3105, 0.0, 0.40, 0.0, 0.39, 0.0, 0.078]
    alpha = [np.pi / 2, -np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, 0.0]

    def dh(theta, di, al):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(al), np.sin(al)
        return np.array([[ct, -st * ca, st * sa, 0], [st, ct * ca, -ct * sa, 0], [0, sa, ca, di], [0, 0, 0, 1]])

    arm = preset("lwr4-j3-locked")
    rng = np.random.default_rng(3)
    for q in _random_joints(arm, 20, rng):
        q7 = [q[0], q[1], 0.0, q[2], q[3], q[4], q[5]]
        T = np.eye(4)
        for i in range(7):
            T = T @ dh(q7[i], d[i], alpha[i])
        np.testing.assert_allclose(arm.forward(q), T, atol=1e-14)


def test_forward_broadcasts_and_validates():
    arm = preset("tx2-60l")
    q = np.zeros((2, 3, 6))
    assert arm.forward(q).shape == (2, 3, 4, 4)
    with pytest.raises(ShapeError, match=r"shape \(\.\.\., 6\)"):
        arm.forward(np.zeros(5))


# --------------------------------------------------------------------------- inverse: round trip
@pytest.mark.parametrize("name", PRESETS)
def test_ik_round_trip_10000_poses(name, rh):
    """FK(IK(T)) = T to 1e-9 m / 1e-9 rad for every valid branch; the source joints are found."""
    arm = preset(name)
    rng = np.random.default_rng(10)
    q = _random_joints(arm, 10_000, rng)
    T = arm.forward(q)
    sol = arm.inverse_solutions(T)
    assert sol.q.shape == (10_000, 8, 6)
    pe, ae = _fk_errors(arm, sol.q, T)
    assert pe.size >= 10_000
    assert pe.max() < 1e-9, pe.max()
    assert ae.max() < 1e-9, ae.max()
    # The joints the pose came from are one of the valid branches (up to 2 pi on wide joints).
    d = np.nanmin(np.max(np.abs(rh.angdiff(sol.q, q[:, None, :])), axis=-1), axis=-1)
    assert np.all(sol.n_valid >= 1)
    assert np.nanmax(d) < 1e-8
    # Every reachable branch (in limits or not) is an exact solution too.
    pe_raw, ae_raw = _fk_errors(arm, sol.q_raw, T)
    assert pe_raw.max() < 1e-9 and ae_raw.max() < 1e-9


@pytest.mark.parametrize("name", PRESETS)
def test_valid_branches_respect_limits_and_invalid_rows_are_nan(name):
    arm = preset(name)
    rng = np.random.default_rng(11)
    T = arm.forward(_random_joints(arm, 3000, rng))
    sol = arm.inverse_solutions(T)
    Q = sol.q
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    v = sol.valid
    assert np.all((Q[v] >= lo - 1e-12) & (Q[v] <= hi + 1e-12))
    assert np.all(np.isnan(Q[~v]))
    np.testing.assert_array_equal(np.isnan(arm.inverse(T)), np.isnan(Q))
    np.testing.assert_allclose(np.nan_to_num(arm.inverse(T)), np.nan_to_num(Q), atol=0)
    # Limit-violating rows: q_raw is outside its limits exactly at the flagged joints,
    # with no 2 pi shift that would fit.
    lim = (sol.reason & REASON_JOINT_LIMIT) != 0
    assert np.any(lim)
    raw = sol.q_raw[lim]
    flagged = sol.out_of_limits[lim]
    fits_some_shift = np.zeros_like(flagged)
    for k in range(-2, 3):
        c = raw + 2 * np.pi * k
        fits_some_shift |= (c >= lo - 1e-12) & (c <= hi + 1e-12)
    np.testing.assert_array_equal(flagged, ~fits_some_shift)


# --------------------------------------------------------------------------- inverse: branch count
@pytest.mark.parametrize("name", PRESETS)
def test_valid_branch_count_matches_numeric_multistart(name, rh):
    """Independent check: Levenberg-Marquardt from 256 random seeds finds the same solution set."""
    arm = preset(name)
    rng = np.random.default_rng(12)
    for _ in range(4):
        T = arm.forward(_random_joints(arm, 1, rng)[0])
        q, res = rh.numeric_ik_all(arm, T, rng.uniform(-np.pi, np.pi, (256, 6)))
        numeric = rh.distinct_in_limits(arm, q, res)
        Q = arm.inverse(T)
        closed = Q[~np.isnan(Q[:, 0])]
        assert len(numeric) == len(closed)
        for s in numeric:  # each numeric solution is one of the closed-form branches
            assert np.min(np.max(np.abs(rh.angdiff(closed, s)), axis=-1)) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("name", PRESETS)
def test_valid_branch_count_matches_numeric_multistart_many(name, rh):
    arm = preset(name)
    rng = np.random.default_rng(13)
    for _ in range(40):
        T = arm.forward(_random_joints(arm, 1, rng)[0])
        q, res = rh.numeric_ik_all(arm, T, rng.uniform(-np.pi, np.pi, (256, 6)))
        Q = arm.inverse(T)
        assert len(rh.distinct_in_limits(arm, q, res)) == np.count_nonzero(~np.isnan(Q[:, 0]))


# --------------------------------------------------------------------------- labels
@pytest.mark.parametrize("name", ["tx2-60l", "lwr4-j3-locked"])
def test_branch_labels_match_geometry(name):
    """For a1 = a2 = 0: 'front' puts the wrist centre on the J1 side, 'up' the elbow above the
    shoulder-wrist line, 'noflip' has theta5 >= 0."""
    arm = preset(name)
    rng = np.random.default_rng(14)
    T = arm.forward(_random_joints(arm, 2000, rng))
    sol = arm.inverse_solutions(T)
    th = np.where(np.isnan(sol.q_raw), 0.0, sol.q_raw) * arm.signs - arm.offsets
    t2, t23 = th[..., 1], th[..., 1] + th[..., 2]
    ex, ez = arm.c2 * np.sin(t2), arm.c2 * np.cos(t2)  # elbow, arm plane, from the shoulder
    wx, wz = ex + arm.c3 * np.sin(t23), ez + arm.c3 * np.cos(t23)  # wrist centre
    above = np.sign((wx * ez - wz * ex) * wx) > 0
    ok = ~np.isnan(sol.q_raw[..., 0])
    for i, (shoulder, elbow, wrist) in enumerate(BRANCH_LABELS):
        m = ok[:, i]
        assert np.all((wx[m, i] > 0) == (shoulder == "front"))
        assert np.all(above[m, i] == (elbow == "up"))
        assert np.all((np.sin(th[m, i, 4]) >= -1e-15) == (wrist == "noflip"))


# --------------------------------------------------------------------------- singularities
def _pose_from_theta(arm, th):
    q = joints_from_theta(arm, np.asarray(th, float))
    return q, arm.forward(q)


def _shoulder_singular_theta(arm, t2=0.4):
    """theta3 putting the wrist centre on the J1 axis (beyond b) for the given theta2."""
    f = lambda t3: arm.c2 * np.sin(t2) + arm.c3 * np.sin(t2 + t3) + arm.a2 * np.cos(t2 + t3) + arm.a1  # noqa: E731
    g = np.linspace(-3, 3, 61)
    v = f(g)
    i = np.nonzero(np.sign(v[:-1]) != np.sign(v[1:]))[0][0]
    return brentq(f, g[i], g[i + 1], xtol=1e-15)


@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize(
    "case, flag",
    [("wrist", SINGULAR_WRIST), ("wrist_near", SINGULAR_WRIST), ("elbow", SINGULAR_ELBOW),
     ("shoulder", SINGULAR_SHOULDER)],
)
def test_singular_poses_give_exact_flagged_solutions(name, case, flag):
    arm = preset(name)
    psi3 = np.arctan2(arm.a2, arm.c3)
    th = {
        "wrist": [0.3, 0.2, 0.5, 0.4, 0.0, 0.7],
        "wrist_near": [0.3, 0.2, 0.5, 0.4, 1e-9, 0.7],
        "elbow": [0.3, 0.2, -psi3, 0.4, 0.6, 0.7],
        "shoulder": [0.3, 0.4, _shoulder_singular_theta(arm), 0.4, 0.6, 0.7],
    }[case]
    _, T = _pose_from_theta(arm, th)
    sol = arm.inverse_solutions(T)
    reach = (sol.reason & REASON_UNREACHABLE) == 0
    assert np.count_nonzero(reach) >= 4
    assert np.all(np.isfinite(sol.q_raw[reach]))
    flagged = (sol.singular & flag) != 0
    if case == "shoulder":  # the wrist-centre position is shared by all branches
        assert np.all(flagged[reach])
    else:  # wrist: the source arm solution and its flip; elbow: at least the source elbow pair
        assert np.count_nonzero(flagged) >= 2
    pe, ae = _fk_errors(arm, sol.q_raw, T)
    assert pe.max() < 1e-9 and ae.max() < 1e-9


def test_fully_singular_pose_straight_up_is_solved_and_flagged():
    arm = preset("lwr4-j3-locked")  # b = 0: wrist centre on the J1 axis, stretched, th5 = 0
    T = arm.forward(np.zeros(6))
    sol = arm.inverse_solutions(T)
    assert sol.n_valid >= 1
    v = sol.valid
    assert np.all(sol.singular[v] == SINGULAR_WRIST | SINGULAR_SHOULDER | SINGULAR_ELBOW)
    pe, ae = _fk_errors(arm, sol.q, T)
    assert pe.max() < 1e-12 and ae.max() < 1e-12


def test_nearest_takes_free_joints_from_the_reference_at_singularities():
    arm = preset("lwr4-j3-locked")
    q_ref = np.radians([25.0, 0.5, 0.3, -30.0, 0.2, 40.0])
    T = arm.forward(np.radians([25.0, 0.0, 0.0, 10.0, 0.0, 0.0]))  # straight up: J1 and J4 free
    q = arm.inverse_nearest(T, q_ref)
    assert abs(q[0] - q_ref[0]) < 1e-12  # J1 free at the shoulder singularity
    assert abs(q[3] - q_ref[3]) < 1e-12  # J4 free at the wrist singularity
    Tq = arm.forward(q)
    assert np.linalg.norm(Tq[:3, 3] - T[:3, 3]) < 1e-12
    assert rotation_angle_between(Tq, T) < 1e-9


# --------------------------------------------------------------------------- unreachable, nearest, validation
def test_unreachable_pose_marks_all_branches():
    arm = preset("tx2-60l")
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.5]  # 2 m away, reach is < 1 m
    sol = arm.inverse_solutions(T)
    assert np.all(sol.reason == REASON_UNREACHABLE)
    assert not np.any(sol.valid)
    assert np.all(np.isnan(sol.q)) and np.all(np.isnan(sol.q_raw))
    assert np.all(np.isnan(arm.inverse_nearest(T, arm.home)))


def test_wrist_centre_inside_the_b_cylinder_is_unreachable():
    arm = preset("tx2-60l")  # b = 20 mm
    T = np.eye(4)
    T[:3, 3] = [0.005, 0.0, 0.9 + arm.c4]  # wrist centre 5 mm from the J1 axis, flange up
    assert np.all(arm.inverse_solutions(T).reason == REASON_UNREACHABLE)


@pytest.mark.parametrize("name", PRESETS)
def test_inverse_nearest_is_the_brute_force_nearest(name):
    arm = preset(name)
    rng = np.random.default_rng(15)
    T = arm.forward(_random_joints(arm, 300, rng))
    ref = _random_joints(arm, 300, rng)
    qn = arm.inverse_nearest(T, ref)
    Q = arm.inverse(T)
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    for i in range(300):
        best = np.inf
        for row in Q[i][~np.isnan(Q[i, :, 0])]:
            # every 2 pi representative of every joint inside the limits, nearest per joint
            d2 = 0.0
            for j in range(6):
                c = [row[j] + 2 * np.pi * k for k in range(-2, 3)]
                c = [x for x in c if lo[j] - 1e-12 <= x <= hi[j] + 1e-12]
                d2 += min((x - ref[i, j]) ** 2 for x in c)
            best = min(best, d2)
        assert abs(np.sum((qn[i] - ref[i]) ** 2) - best) < 1e-12
    np.testing.assert_allclose(arm.forward(qn)[:, :3, 3], T[:, :3, 3], atol=1e-9)


def test_inverse_nearest_broadcasts_one_pose_against_many_references():
    arm = preset("tx2-60l")
    T = arm.forward(arm.home)
    refs = arm.inverse(T)
    refs = refs[~np.isnan(refs[:, 0])]
    out = arm.inverse_nearest(T, refs)
    np.testing.assert_allclose(out, refs, atol=1e-12)


def test_wide_joints_wrap_into_range_and_nearest_uses_the_2pi_copy():
    arm = preset("tx2-60l")  # J6 +-270 deg
    q = np.radians([10.0, 20.0, 30.0, 40.0, 50.0, 250.0])
    T = arm.forward(q)
    Q = arm.inverse(T)
    assert np.nanmin(np.max(np.abs(Q - q), axis=-1)) > 1.0  # IK reports J6 = -110 deg, the small one
    np.testing.assert_allclose(arm.inverse_nearest(T, q + 0.01), q, atol=1e-10)


def test_inverse_validates_input():
    arm = preset("tx2-60l")
    with pytest.raises(ShapeError, match=r"expected homogeneous transformation matrix with shape \(4, 4\)"):
        arm.inverse(np.eye(3))
    with pytest.raises(ShapeError, match="NaN"):
        arm.inverse(np.full((4, 4), np.nan))
    with pytest.raises(InputError, match="not a rotation matrix"):
        arm.inverse(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ShapeError, match="q_near"):
        arm.inverse_nearest(np.eye(4), [np.nan] * 6)
    with pytest.raises(InputError, match="weights"):
        arm.inverse_nearest(np.eye(4), np.zeros(6), weights=[-1, 1, 1, 1, 1, 1])


def test_inverse_broadcast_shape():
    arm = preset("rx160")
    rng = np.random.default_rng(16)
    T = arm.forward(_random_joints(arm, 6, rng).reshape(2, 3, 6))
    assert arm.inverse(T).shape == (2, 3, 8, 6)
    sol = arm.inverse_solutions(T)
    assert sol.valid.shape == (2, 3, 8) and sol.singular.shape == (2, 3, 8)
    assert arm.inverse(T[0, 0]).shape == (8, 6)


def test_check_joints_and_within_limits():
    arm = preset("tx2-60l")
    q = np.radians([0, 0, 160.0, 0, 0, 0])
    assert not arm.within_limits(q)
    assert arm.within_limits(arm.home)
    with pytest.raises(JointLimitError, match=r"J3 = 160\.000 deg not in \[-152\.5, 152\.5\]"):
        arm.check_joints(q)
    with pytest.raises(ShapeError, match="NaN"):
        arm.check_joints([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(ShapeError, match=r"shape \(6,\)"):
        arm.check_joints(np.zeros(7))


def test_arm_validation_messages():
    with pytest.raises(InputError, match="signs must each be"):
        OPWArm("x", 0, 0, 0, 0.3, 0.4, 0.4, 0.1, signs=[1, 1, 2, 1, 1, 1])
    with pytest.raises(InputError, match="lower limit must be below"):
        OPWArm("x", 0, 0, 0, 0.3, 0.4, 0.4, 0.1, limits=[[1, 0]] * 6)
    with pytest.raises(InputError, match="c2 and hypot"):
        OPWArm("x", 0, 0, 0, 0.3, 0.0, 0.4, 0.1)
