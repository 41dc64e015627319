"""The error model of a real arm: gravity compliance, absolute error, repeatability, drift."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.errors import InputError
from finepose.geometry import rotation_angle_between
from finepose.robot import (
    ErrorMagnitudes,
    ErrorModel,
    SimulatedRobot,
    gravity_torques,
    iso9283_rp_sigma_factor,
    joints_from_theta,
    preset,
)


def _uniform_joints(arm, n, seed):
    return np.random.default_rng(seed).uniform(arm.limits[:, 0], arm.limits[:, 1], (n, 6))


def test_ideal_model_is_the_nominal_arm():
    arm = preset("rx160")
    q = _uniform_joints(arm, 100, 0)
    em = ErrorModel.ideal(arm)
    np.testing.assert_allclose(em.true_forward(q, approach=np.ones(6), time_s=1e5), arm.forward(q), atol=1e-15)
    np.testing.assert_allclose(em.true_joints(q), q, atol=0)


@pytest.mark.parametrize("name", ["tx2-60l", "rx160", "lwr4-j3-locked"])
def test_gravity_torques_are_minus_the_gradient_of_potential_energy(name, rh):
    """Independent check: finite differences of V = -sum m g.p over an elementary-transform chain."""
    arm = preset(name)
    g = arm.gravity

    def potential(q):
        coms = []
        T = rh.elementary_chain(arm, q, masses_out=coms)
        V = -sum(m * g @ p for m, p in zip(arm.link_masses, coms))
        return V - arm.payload_kg * g @ (T[:3, :3] @ arm.payload_com + T[:3, 3])

    h = 1e-6
    for q in _uniform_joints(arm, 5, 1):
        dV = np.array([(potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(6)])
        tau = gravity_torques(arm, q)  # about the +theta axes; theta = sign * q - offset
        np.testing.assert_allclose(tau, -dV * arm.signs, atol=1e-6)


def test_gravity_torque_of_horizontal_arm_matches_hand_calculation():
    arm = preset("tx2-60l")
    q = joints_from_theta(arm, [0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0])  # arm stretched along +x
    m = arm.link_masses
    c2, c3, c4 = arm.c2, arm.c3, arm.c4
    lever = m[1] * c2 / 2 + m[2] * (c2 + c3 / 2) + (m[3] + m[4]) * (c2 + c3) + m[5] * (c2 + c3 + c4 / 2)
    lever += arm.payload_kg * (c2 + c3 + c4 + arm.payload_com[2])
    tau = gravity_torques(arm, q)
    assert tau[1] == pytest.approx(9.80665 * lever, rel=1e-12)
    assert tau[0] == pytest.approx(0.0, abs=1e-12)  # vertical J1 axis carries no gravity torque


def test_gravity_deflection_grows_linearly_with_payload():
    arm = preset("tx2-60l")
    em = ErrorModel.sample(arm, rng=0)
    q = joints_from_theta(arm, [0.0, 1.2, 0.3, 0.0, 0.4, 0.0])
    masses = [0.0, 1.0, 2.0, 3.7]
    dq = np.array([em.deflection(q, payload_kg=m) for m in masses])
    assert np.all(np.diff(np.abs(dq[:, 1])) > 0) and np.all(np.diff(np.abs(dq[:, 2])) > 0)
    np.testing.assert_allclose(dq[2] - dq[0], 2 * (dq[1] - dq[0]), atol=1e-15)
    # The flange really sags more with the heavier load (true pose, nominal unchanged).
    sag = [arm.forward(q)[2, 3] - em.true_forward(q, payload_kg=m)[2, 3] for m in masses]
    assert np.all(np.diff(sag) > 0)
    # At k = 1e5 N m/rad a 1 kg load ~0.9 m out adds ~9.8 * 0.9 / 1e5 rad ~ 0.09 mrad at J2.
    assert abs(dq[1, 1] - dq[0, 1]) == pytest.approx(9.80665 * 1.0 * 0.884 / 1e5, rel=0.15)


def test_default_absolute_error_of_the_tx2_60l_is_0p3_to_0p6_mm():
    """Measured over 20 sampled arms x 2000 poses uniform in the joint ranges."""
    arm = preset("tx2-60l")
    q = _uniform_joints(arm, 2000, 2)
    T = arm.forward(q)
    mean_err = []
    for seed in range(20):
        em = ErrorModel.sample(arm, rng=seed)
        Tt = em.true_forward(q, approach=np.ones(6))
        mean_err.append(np.mean(np.linalg.norm(Tt[:, :3, 3] - T[:, :3, 3], axis=1)))
    med = float(np.median(mean_err))
    assert 0.3e-3 <= med <= 0.6e-3, med


def test_every_error_source_contributes():
    arm = preset("tx2-60l")
    q = _uniform_joints(arm, 500, 3)
    T = arm.forward(q)
    full = ErrorModel.sample(arm, rng=4)
    zero = dict(joint_offsets=np.zeros(6), link_errors=np.zeros((6, 6)), compliance=np.zeros(6), backlash=np.zeros(6))
    for key in zero:
        only = full.replace(**{k: v for k, v in zero.items() if k != key})
        e = np.linalg.norm(only.true_forward(q, approach=np.ones(6))[:, :3, 3] - T[:, :3, 3], axis=1)
        assert 5e-6 < np.mean(e) < 1e-3, (key, np.mean(e))


def test_scale_multiplies_the_systematic_errors():
    arm = preset("lwr4-j3-locked")
    q = _uniform_joints(arm, 1000, 5)
    T = arm.forward(q)

    def med(scale):
        em = ErrorModel.sample(arm, rng=6, scale=scale)
        Tt = em.true_forward(q, approach=np.ones(6))
        return np.median(np.linalg.norm(Tt[:, :3, 3] - T[:, :3, 3], axis=1)), np.median(rotation_angle_between(Tt, T))

    p1, a1 = med(1.0)
    p6, a6 = med(6.0)
    assert p6 / p1 == pytest.approx(6.0, rel=0.03)
    assert a6 / a1 == pytest.approx(6.0, rel=0.03)
    # Seed 001, Table 1 (A-sim): several millimetres and about a degree uncorrected.
    assert 5e-3 < p6 < 15e-3 and 0.5 < np.degrees(a6) < 1.5


def test_backlash_depends_on_the_approach_direction():
    arm = preset("tx2-60l")
    em = ErrorModel.sample(arm, rng=7)
    q = arm.home
    up = em.true_joints(q, approach=np.ones(6))
    down = em.true_joints(q, approach=-np.ones(6))
    np.testing.assert_allclose(down - up, em.backlash, atol=1e-15)
    assert np.all(em.backlash > 0)


def test_thermal_drift_scales_every_length():
    arm = preset("tx2-60l")
    em = ErrorModel.ideal(arm).replace(thermal_delta_k=5.0, thermal_tau_s=1800.0)
    z0 = arm.forward(np.zeros(6))[2, 3]
    assert em.true_forward(np.zeros(6), time_s=0.0)[2, 3] == pytest.approx(z0, abs=1e-15)
    grow = 23e-6 * 5.0
    z_tau = em.true_forward(np.zeros(6), time_s=1800.0)[2, 3]
    assert z_tau == pytest.approx(z0 * (1 + grow * (1 - np.exp(-1))), rel=1e-12)
    assert em.true_forward(np.zeros(6), time_s=1e7)[2, 3] == pytest.approx(z0 * (1 + grow), rel=1e-12)


def test_sampling_is_seeded():
    arm = preset("tx2-60")
    a, b, c = (ErrorModel.sample(arm, rng=s) for s in (11, 11, 12))
    np.testing.assert_array_equal(a.joint_offsets, b.joint_offsets)
    np.testing.assert_array_equal(a.link_errors, b.link_errors)
    assert not np.allclose(a.joint_offsets, c.joint_offsets)


def test_sampled_magnitudes_follow_the_requested_sigmas():
    arm = preset("tx2-60l")
    mag = ErrorMagnitudes()
    offs = np.array([ErrorModel.sample(arm, rng=s).joint_offsets for s in range(400)])
    assert np.std(offs) == pytest.approx(mag.joint_offset_rad, rel=0.05)
    em = ErrorModel.sample(arm, rng=0)
    noise = em.sample_noise(np.random.default_rng(1), 20000)
    assert np.std(noise[:, :3, 3]) == pytest.approx(arm.repeatability_m / iso9283_rp_sigma_factor, rel=0.03)


def test_iso9283_repeatability_is_close_to_the_datasheet_value():
    """ISO 9283 RP measured on the simulator: 5 poses of a 160 mm cube diagonal plane, 60 cycles
    each, every pose approached from the same staging pose (unidirectional)."""
    arm = preset("tx2-60l")
    robot = SimulatedRobot(arm, rng=8)
    T0 = arm.forward(arm.home)
    offsets = [[0, 0, 0], [0.08, 0.08, 0.08], [0.08, -0.08, -0.08], [-0.08, -0.08, 0.08], [-0.08, 0.08, -0.08]]
    rps = []
    for d in offsets:
        T = T0.copy()
        T[:3, 3] += d
        staging = T.copy()
        staging[:3, 3] += [0.0, 0.0, 0.05]
        P = []
        for _ in range(60):
            robot.move_pose(staging)
            robot.move_pose(T)
            P.append(robot.true_pose()[:3, 3])
        P = np.array(P)
        ell = np.linalg.norm(P - P.mean(axis=0), axis=1)  # ISO 9283 7.2.2
        rps.append(ell.mean() + 3 * ell.std(ddof=1))
    assert np.mean(rps) == pytest.approx(0.03e-3, rel=0.10), np.mean(rps)


def test_sample_validates_its_arguments():
    arm = preset("tx2-60l")
    with pytest.raises(InputError, match="scale"):
        ErrorModel.sample(arm, rng=0, scale=-1.0)
    with pytest.raises(InputError, match="joint_offset_rad"):
        ErrorMagnitudes(joint_offset_rad=-1.0)
    with pytest.raises(InputError, match="expected an OPWArm"):
        ErrorModel.sample("tx2-60l", rng=0)
    with pytest.raises(InputError, match="payload_kg"):
        gravity_torques(arm, arm.home, payload_kg=-2.0)
