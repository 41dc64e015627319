"""U95 radius and 95 % bound from a covariance, and the target budget against the gauge volume."""

import numpy as np
import pytest
from scipy.stats import chi2, ncx2, norm

from finepose.errors import InputError, ShapeError
from finepose.geometry import transform_from_rotvec
from finepose.servo.uncertainty import bound95, expanded_k2, quadratic_form_cdf, target_budget, u95_radius


def test_u95_closed_forms():
    s = 3e-6
    assert u95_radius(s**2 * np.eye(3)) == pytest.approx(s * np.sqrt(chi2.ppf(0.95, 3)), rel=2e-3)
    assert u95_radius(s**2 * np.eye(2)) == pytest.approx(s * np.sqrt(chi2.ppf(0.95, 2)), rel=2e-3)
    assert u95_radius(np.diag([s**2, 0.0, 0.0])) == pytest.approx(s * norm.ppf(0.975), rel=1e-4)
    # 2σ holds only 74 % in 3-D
    assert quadratic_form_cdf(4.0, [1.0, 1.0, 1.0]) == pytest.approx(chi2.cdf(4.0, 3), abs=2e-4)
    # non-central, isotropic: ncx2 with 3 dof
    d = np.array([1.0, -0.5, 2.0])
    assert quadratic_form_cdf(9.0, [1.0, 1.0, 1.0], d) == pytest.approx(ncx2.cdf(9.0, 3, d @ d), abs=3e-4)
    assert bound95([5.0, 0, 0], np.diag([1.0, 0, 0])) == pytest.approx(5.0 + norm.ppf(0.95), rel=1e-4)
    assert bound95([3.0, 4.0, 0.0], np.zeros((3, 3))) == pytest.approx(5.0)
    assert np.allclose(expanded_k2(np.diag([1.0, 4.0, 9.0])), [2.0, 4.0, 6.0])


def test_u95_and_bound_against_monte_carlo_anisotropic():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    S = A @ np.diag([1.0, 0.1, 0.003]) @ A.T
    x = rng.multivariate_normal(np.zeros(3), S, 200_000)
    r = u95_radius(S)
    assert np.mean(np.linalg.norm(x, axis=1) <= r) == pytest.approx(0.95, abs=0.002)
    m = np.array([0.4, -1.0, 0.3])
    b = bound95(m, S)
    assert np.mean(np.linalg.norm(x + m, axis=1) <= b) == pytest.approx(0.95, abs=0.002)


def test_u95_bad_input():
    with pytest.raises(ShapeError):
        u95_radius(np.ones(3))
    with pytest.raises(InputError, match="finite"):
        u95_radius(np.full((3, 3), np.nan))
    with pytest.raises(InputError, match="semi-definite"):
        u95_radius(-np.eye(3))
    with pytest.raises(ShapeError):
        bound95([1.0, 2.0], np.eye(3))


def test_target_budget_cancels_common_systematic_error():
    """Identical calibration Jacobians at the target and the gauge volume: no systematic share;
    random parts of the two measurements add."""
    rng = np.random.default_rng(3)
    T = transform_from_rotvec([0.1, -0.2, 0.3], [0.01, 0.02, 0.3])
    p = np.array([0.0, 0.0, 0.005])
    D = rng.normal(size=(6, 46)) * 1e-6
    Sth = np.diag(rng.uniform(0.1, 1.0, 46))
    C = np.diag([1e-10, 1e-10, 1e-10, 1e-12, 1e-12, 1e-12])
    b = target_budget(T, T, p, random_cov=C, systematic_jacobian=D, gauge_random_cov=C, gauge_T_meas=T,
                      gauge_systematic_jacobian=D, calibration_covariance=Sth, gauge_alignment_sigma_m=2e-6)
    assert np.allclose(b.parts["position/tracker_systematic"], 0, atol=1e-30)
    assert np.allclose(b.position_estimate, 0) and np.allclose(b.angle_estimate, 0)
    assert np.allclose(b.angle_covariance, 2 * C[:3, :3])
    Rp = T[:3, :3] @ p
    Jp = np.hstack([-np.array([[0, -Rp[2], Rp[1]], [Rp[2], 0, -Rp[0]], [-Rp[1], Rp[0], 0]]), np.eye(3)])
    assert np.allclose(b.position_covariance, 2 * Jp @ C @ Jp.T + 4e-12 * np.eye(3))
    d = b.to_dict()
    assert d["position_U95_um"] == pytest.approx(u95_radius(b.position_covariance) * 1e6)
    assert set(d["budget_sigma_um"]) >= {"tracker_random", "tracker_systematic", "gauge_alignment", "arm_after_acceptance"}


def test_target_budget_against_monte_carlo_of_the_error_chain():
    """ε = ê - (m_t - m_g) + a: simulate the chain, compare the spread with the budget."""
    rng = np.random.default_rng(9)
    T = transform_from_rotvec([0.0, 0.3, 0.0], [0.0, 0.0, 0.3])
    Tg = transform_from_rotvec([0.0, 0.3, 0.0], [0.02, -0.01, 0.3])
    p = np.array([0.01, 0.0, 0.005])
    n = 12
    Dt, Dg = rng.normal(size=(6, n)) * 1e-5, rng.normal(size=(6, n)) * 1e-5
    Sth = np.eye(n)
    C = np.diag([4e-10, 1e-10, 2e-10, 1e-12, 2e-12, 1e-12])
    b = target_budget(T, T, p, random_cov=C, systematic_jacobian=Dt, gauge_T_meas=Tg, gauge_random_cov=C,
                      gauge_systematic_jacobian=Dg, calibration_covariance=Sth)
    from finepose.servo.uncertainty import _point_jacobian

    Jt, Jg = _point_jacobian(T, p), _point_jacobian(Tg, p)
    k = 20000
    th = rng.normal(size=(k, n))
    mt = rng.multivariate_normal(np.zeros(6), C, k) + th @ Dt.T
    mg = rng.multivariate_normal(np.zeros(6), C, k) + th @ Dg.T
    E = mt @ Jt.T - mg @ Jg.T
    ratio = np.diag(np.cov(E.T)) / np.diag(b.position_covariance)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio


def test_target_budget_of_a_turned_target_against_monte_carlo_of_calibrations():
    """A target turned 60° against the gauge-volume pose (the directions experiment): the spread of
    the calibration's share of ``ε - ê = -(m_t - m_g)`` (position) and ``-(m_t - R_turn m_g)``
    (angle) over re-drawn rig calibrations matches the budget's systematic parts (mean d² 3);
    without turning the gauge's angle error with the target (the budget before), the angle's is far off."""
    from finepose.camera.simulate import DetectionNoise, perturb_rig, simulate_detections
    from finepose.geometry import apply, matrix_from_rotvec, rotvec_from_matrix, transform_from
    from finepose.sim.scene import Scene
    from finepose.tracking import Tracker

    sc = Scene(seed=2)
    p = sc.p_target_sample
    Tg = sc.desired_pose(np.zeros(3))
    R_turn = matrix_from_rotvec(np.radians(60.0) * np.array([1.0, 0.0, 0.0]))
    R = R_turn @ Tg[:3, :3]
    Tt = transform_from(R, apply(Tg, p) - R @ p)  # turned about the target point
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=False)
    dets = [simulate_detections(sc.rig_true, apply(T, sc.P_sample_true), sc.normals_sample @ T[:3, :3].T,
                                sc.diameters, rng=0, noise=exact).detections for T in (Tg, Tt)]
    mg, mt = (sc.tracker.measure(d) for d in dets)
    S = sc.rig_covariance.covariance
    b = target_budget(mt.T_rig_sample, mt.T_rig_sample, p, random_cov=np.zeros((6, 6)),
                      systematic_jacobian=mt.calibration_jacobian, gauge_T_meas=mg.T_rig_sample,
                      gauge_systematic_jacobian=mg.calibration_jacobian, calibration_covariance=S)
    Cp, Ca = b.parts["position/tracker_systematic"], b.parts["angle/tracker_systematic"]
    Ad = mt.calibration_jacobian[:3] - mg.calibration_jacobian[:3]
    Ca_unturned = Ad @ S @ Ad.T
    g = np.random.default_rng(5)
    X, A = [], []
    for _ in range(40):
        tr = Tracker(perturb_rig(sc.rig_true, sc.calibration_error, rng=g), sc.P_sample_ref, normals=sc.normals_sample,
                     tolerance=sc.tolerance, reference_sigma_m=sc.tracker.reference_sigma_m)
        Mg, Mt = (tr.measure(d).T_rig_sample for d in dets)
        X.append((apply(Mt, p) - apply(Tt, p)) - (apply(Mg, p) - apply(Tg, p)))
        A.append(rotvec_from_matrix(Mt[:3, :3] @ Tt[:3, :3].T) - R_turn @ rotvec_from_matrix(Mg[:3, :3] @ Tg[:3, :3].T))
    X, A = np.array(X), np.array(A)
    X, A = X - X.mean(0), A - A.mean(0)  # the scan error's constant share (one scan)

    def mean_d2(Y, C):
        return float(np.mean(np.einsum("ki,ij,kj->k", Y, np.linalg.inv(C), Y)))

    assert 1.8 < mean_d2(X, Cp) < 4.2
    assert 1.8 < mean_d2(A, Ca) < 4.2
    assert mean_d2(A, Ca_unturned) > 8.0


def test_target_budget_with_jointly_estimated_rig_and_markers_against_monte_carlo():
    """The refinement's joint posterior of cameras θ and markers P: the budget's shares
    (rig, markers, cross term) add up to the spread of m_t − m_g drawn from the joint Gaussian
    through the tracker's Jacobians; a diagonal marker covariance equals ``reference_sigma_m``."""
    rng = np.random.default_rng(21)
    T = transform_from_rotvec([0.0, 0.3, 0.0], [0.02, 0.02, 0.3])
    Tg = transform_from_rotvec([0.1, 0.3, 0.0], [0.0, 0.0, 0.3])
    p = np.array([0.01, 0.0, 0.005])
    n, n3 = 10, 9
    Dt, Dg = rng.normal(size=(6, n)) * 1e-6, rng.normal(size=(6, n)) * 1e-6
    Gt, Gg = rng.normal(size=(6, n3)) * 0.3, rng.normal(size=(6, n3)) * 0.3
    A = rng.normal(size=(n + n3, n + n3))
    S = A @ A.T / (n + n3)
    sc = np.concatenate([np.ones(n), np.full(n3, 3e-6)])  # cameras in their own units, markers in m
    S = S * np.outer(sc, sc)  # correlated by construction; both shares of the error of similar size
    kw = dict(random_cov=np.zeros((6, 6)), systematic_jacobian=Dt, gauge_T_meas=Tg, gauge_systematic_jacobian=Dg,
              reference_jacobian=Gt, gauge_reference_jacobian=Gg, gauge_T_des=Tg)
    b = target_budget(T, T, p, calibration_covariance=S[:n, :n], reference_covariance=S[n:, n:],
                      calibration_reference_covariance=S[:n, n:], **kw)
    from finepose.servo.uncertainty import _point_jacobian

    Jt, Jg = _point_jacobian(T, p), _point_jacobian(Tg, p)
    x = rng.multivariate_normal(np.zeros(n + n3), S, 40000)
    mt = x[:, :n] @ Dt.T + x[:, n:] @ Gt.T
    mg = x[:, :n] @ Dg.T + x[:, n:] @ Gg.T
    Rturn = T[:3, :3] @ Tg[:3, :3].T
    E = mt @ Jt.T - mg @ Jg.T
    Ea = mt[:, :3] - mg[:, :3] @ Rturn.T
    for cov_mc, cov in ((np.cov(E.T), b.position_covariance), (np.cov(Ea.T), b.angle_covariance)):
        np.testing.assert_allclose(cov_mc, cov, rtol=0.05, atol=0.05 * np.abs(cov).max())
    cross = b.parts["position/calibration_reference"]
    assert np.abs(cross).max() > 0.05 * np.abs(b.position_covariance).max()  # the cross term matters here
    d = b.to_dict()
    assert d["budget_sigma_um"]["calibration_reference"] == pytest.approx(
        np.sign(np.trace(cross)) * np.sqrt(abs(np.trace(cross))) * 1e6)
    # a diagonal marker covariance and no cross term: the same as reference_sigma_m
    b1 = target_budget(T, T, p, calibration_covariance=S[:n, :n], reference_covariance=4e-12 * np.eye(n3), **kw)
    b2 = target_budget(T, T, p, calibration_covariance=S[:n, :n], reference_sigma_m=2e-6, **kw)
    np.testing.assert_allclose(b1.position_covariance, b2.position_covariance, rtol=1e-12)
    with pytest.raises(ShapeError, match="reference_covariance"):
        target_budget(T, T, p, calibration_covariance=S[:n, :n], reference_covariance=np.eye(3), **kw)
