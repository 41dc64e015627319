"""The run's budget against its re-referenced transform: the reference chain, the drift rate and age.

A run's tracker-to-instrument transform in force is a signed sum of reference measurements (the
gauge-volume calibration's, the gauge re-checks'); ``target_budget(references=)`` propagates their
covariances into the point. Checked here against a Monte Carlo of re-drawn rig calibrations and image
noise on the twin's tracker, and the drift estimate against its closed form and a Monte Carlo.
"""

from __future__ import annotations

import numpy as np
import pytest

from finepose.run.runner import RunConfig, _Run
from finepose.servo.uncertainty import target_budget


def _mean_d2(Y, C):
    return float(np.mean(np.einsum("ki,ij,kj->k", Y, np.linalg.inv(C), Y)))


def test_reference_chain_budget_against_monte_carlo_of_calibrations_and_image_noise():
    """Gauge calibration g facing the cameras; a baseline b0 and a later re-reference n of the sample
    turned 50°; a point measured at 52° after them: the transform in force is ``e_n - e_b0 + e_g`` and
    ``ε - ê = e_n - e_b0 + e_g - e_t`` (tracker errors at the gauge centre). Over re-drawn rig
    calibrations and image noise its spread matches the budget (mean d² 3), for the position and the
    angle; the budget of the calibration's measurement alone, its angle share turned with the target
    (the demo's frame, not the run's), does not."""
    from finepose.camera.simulate import perturb_rig, simulate_detections
    from finepose.geometry import apply, invert, matrix_from_rotvec, rotvec_from_matrix, transform_from
    from finepose.sim.scene import Scene
    from finepose.tracking import Tracker

    sc = Scene(seed=3)
    g0 = np.zeros(3)  # the gauge centre (rig origin)
    Tg = sc.desired_pose(g0)
    axis = np.array([1.0, 0.3, 0.0]) / np.linalg.norm([1.0, 0.3, 0.0])

    def turned(deg, p):  # the sample point p at the gauge centre, turned by deg about axis
        R = matrix_from_rotvec(np.radians(deg) * axis) @ Tg[:3, :3]
        return transform_from(R, g0 - R @ p)

    p_g = sc.p_target_sample
    p_b, p_t = p_g + np.array([4e-3, -2e-3, 0.0]), p_g + np.array([-3e-3, 3e-3, 0.0])
    poses = {"g": Tg, "b0": turned(50.0, p_b), "n": turned(53.0, p_b), "t": turned(52.0, p_t)}
    points = {"g": p_g, "b0": p_b, "n": p_b, "t": p_t}
    frames = {"g": 4, "b0": 4, "n": 4, "t": 2}

    def detect(T, rng):
        return simulate_detections(sc.rig_true, apply(T, sc.P_sample_true), sc.normals_sample @ T[:3, :3].T,
                                   sc.diameters, rng=rng, noise=sc.detection_noise).detections

    def measure(tr, k, rng):  # a frame-averaged measurement, as Scene.measure makes it
        ms = [tr.measure(detect(poses[k], rng)) for _ in range(frames[k])]
        T = np.mean([m.T_rig_sample for m in ms], axis=0)
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ Vt
        return T, ms

    def err6(T, k):  # tracker error at the gauge centre: (rotation vector, shift)
        Tt = poses[k]
        p = apply(invert(Tt), g0)
        return np.concatenate([rotvec_from_matrix(T[:3, :3] @ Tt[:3, :3].T), apply(T, p) - apply(Tt, p)])

    # the budget, from one measurement of each with the servo side's tracker
    rng = np.random.default_rng(1)
    meas = {}
    for k in poses:
        T, ms = measure(sc.tracker, k, rng)
        meas[k] = {"T_meas": T, "p_target_sample": points[k],
                   "random_cov": np.mean([m.covariance - m.covariance_reference for m in ms], axis=0) / len(ms),
                   "systematic_jacobian": np.mean([m.calibration_jacobian for m in ms], axis=0)}
    chain = [(1.0, meas["n"]), (-1.0, meas["b0"]), (1.0, meas["g"])]
    t = meas["t"]
    S = sc.rig_covariance.covariance
    b = target_budget(t["T_meas"], t["T_meas"], p_t, random_cov=t["random_cov"],
                      systematic_jacobian=t["systematic_jacobian"], calibration_covariance=S, references=chain)
    old = target_budget(t["T_meas"], t["T_meas"], p_t, random_cov=t["random_cov"],
                        systematic_jacobian=t["systematic_jacobian"], calibration_covariance=S,
                        gauge_T_meas=meas["g"]["T_meas"], gauge_random_cov=meas["g"]["random_cov"],
                        gauge_systematic_jacobian=meas["g"]["systematic_jacobian"], gauge_p_target_sample=p_g,
                        gauge_T_des=Tg)
    # the parts are what the chain says: random variances add, the gauge's weight enters squared
    np.testing.assert_allclose(np.trace(b.parts["angle/gauge_measurement_random"]),
                               sum(np.trace(meas[k]["random_cov"][:3, :3]) for k in ("g", "b0", "n")), rtol=1e-12)
    g = np.random.default_rng(7)
    X = []
    for _ in range(40):
        tr = Tracker(perturb_rig(sc.rig_true, sc.calibration_error, rng=g), sc.P_sample_ref, normals=sc.normals_sample,
                     tolerance=sc.tolerance, reference_sigma_m=sc.tracker.reference_sigma_m)
        e = {k: err6(measure(tr, k, g)[0], k) for k in poses}
        X.append(e["n"] - e["b0"] + e["g"] - e["t"])
    X = np.array(X)
    X -= X.mean(axis=0)  # the scan error's constant share (one scan for every trial)
    d2_pos, d2_ang = _mean_d2(X[:, 3:], b.position_covariance), _mean_d2(X[:, :3], b.angle_covariance)
    assert 1.8 < d2_pos < 4.2, d2_pos
    assert 1.8 < d2_ang < 4.2, d2_ang
    # the budget before: the angle share of the calibration's measurement turned by 52° with the
    # target, the re-references' noise left out
    assert _mean_d2(X[:, :3], old.angle_covariance) > 2 * d2_ang


class _World:
    """The least of a world that :meth:`_Run._use_reference` and the drift terms need."""

    def __init__(self):
        self.t = 0.0
        self.T_trk_inst = np.eye(4)
        self.gauge_inst = np.zeros(3)

    def now(self):
        return self.t


def _bare_run(cfg=None):
    run = object.__new__(_Run)
    run.cfg, run.w = cfg or RunConfig(rig_drift_um_per_h=0.0, rig_drift_deg_per_h=0.0), _World()
    run.ref_records, run.ref_times, run.chain = {"g": None}, {"g": 0.0}, {"g": 1.0}
    run.baselines = [{"R": np.eye(3), "T_ref": np.eye(4), "T_at": np.eye(4), "t": 0.0, "key": "g", "chain": {"g": 1.0}}]
    run.drift_obs, run.drift_cross = [], {}
    return run


def test_reference_age_follows_the_chain_through_a_baseline_at_a_new_orientation():
    """A baseline at a new orientation corrects nothing: the drift before it stays in the transform.
    Calibration at 0, baseline of a 30° orientation at 600 s, re-reference of it at 1800 s: the
    transform is ``e_n - e_b + e_g``, so at 2400 s the drift of 2400 - (1800 - 600 + 0) = 1200 s is
    left (not the 600 s since the last re-reference); a re-reference at the calibration's orientation
    then leaves only the time since it."""
    from finepose.geometry import matrix_from_rotvec, transform_from

    run = _bare_run()
    R30 = matrix_from_rotvec(np.radians([30.0, 0.0, 0.0]))
    drift = lambda t: transform_from(np.eye(3), np.array([1e-9, 0.0, 0.0]) * t)  # noqa: E731
    run.w.t = 600.0
    assert run._use_reference(R30, drift(600.0))["action"] == "baseline"
    run.w.t = 1800.0
    assert run._use_reference(R30, drift(1800.0))["action"] == "re-referenced"
    assert run.chain == {"check2": 1.0, "check1": -1.0, "g": 1.0}
    run.w.t = 2400.0
    assert run.reference_age() == pytest.approx(1200.0)
    run.w.t = 3000.0
    run._use_reference(np.eye(3), drift(3000.0))
    assert run.chain == {"check3": 1.0} and run.reference_age(3300.0) == pytest.approx(300.0)


def test_drift_rate_is_the_generalised_least_squares_estimate_and_covers_the_truth():
    """The rate from shifts ``s_i = v Δt_i + n_i``, ``n_i ~ N(0, N_i)``: equal to the whitened
    least-squares solution (a second implementation), its covariance ``(Σ Δt² N⁻¹)⁻¹`` right over a
    Monte Carlo of the noise (mean d² 3), the term after the correction ``Δt² Σ_v̂``; the
    prior of ``RunConfig.rig_drift_um_per_h`` alone when nothing was measured,
    and zero without either."""
    g = np.random.default_rng(4)
    v = np.array([4.0, -3.0, 2.0]) * 1e-6 / 3600.0  # m/s
    dts = np.array([900.0, 1500.0, 1200.0, 2400.0])
    Ns = []
    for _ in dts:
        A = g.normal(size=(6, 6)) * 2e-6
        Ns.append(A @ A.T + (1e-6) ** 2 * np.eye(6))
    run = _bare_run()
    assert np.all(run.drift_rate()[0][1] == 0.0) and np.all(run.drift_covariance()[0] == 0.0)
    d2 = []
    for trial in range(400):
        run.drift_obs = [(dt, np.r_[np.zeros(3), v * dt] + g.multivariate_normal(np.zeros(6), N), N)
                         for dt, N in zip(dts, Ns)]
        (vh, Sv), _ = run.drift_rate()
        if trial == 0:  # whitened stacked least squares
            L = [np.linalg.cholesky(np.linalg.inv(N[3:, 3:])).T for N in Ns]
            A = np.vstack([Li * dt for Li, dt in zip(L, dts)])
            y = np.concatenate([Li @ s[3:] for Li, (_, s, _) in zip(L, run.drift_obs)])
            np.testing.assert_allclose(vh, np.linalg.lstsq(A, y, rcond=None)[0], rtol=1e-8, atol=1e-16)
            np.testing.assert_allclose(Sv, np.linalg.inv(A.T @ A), rtol=1e-8)
        d2.append(float((vh - v) @ np.linalg.solve(Sv, vh - v)))
    assert 2.6 < np.mean(d2) < 3.4
    # the drift left after the reference age: corrected; without the references' coefficients (the
    # observations here are bare shifts) the correction's error is the whole Δt² Σ_v̂
    run.w.t = 1800.0
    Sp, _ = run.drift_covariance()
    (vh, Sv), _ = run.drift_rate()
    np.testing.assert_allclose(Sp, 1800.0 ** 2 * Sv, rtol=1e-12)
    np.testing.assert_allclose(run.drift_correction()[0], -vh * 1800.0, rtol=1e-12)
    # a prior alone: v ~ N(0, rate²/3 I)
    run = _bare_run(RunConfig(rig_drift_um_per_h=6.0))
    run.w.t = 3600.0
    np.testing.assert_allclose(run.drift_covariance()[0], (6e-6) ** 2 / 3 * np.eye(3), rtol=1e-12)


def test_a_resumed_run_rebuilds_the_reference_chain_and_the_drift_rate(tmp_path, plan_file, scene_file, monkeypatch):
    """The chain (weights, reference times and measurements) and the drift estimate a run had when it
    was stopped are rebuilt from the journal on resume: the budget of the points after the resume
    rests on the same references."""
    import threading

    from finepose.run import RunConfig, resume_run, start_run
    from finepose.run import runner

    runs = []
    orig_setup = runner._Run.setup

    def setup(self):
        orig_setup(self)
        self.setup_chain, self.setup_drift_rate = dict(self.chain), self.drift_rate()
        runs.append(self)

    monkeypatch.setattr(runner._Run, "setup", setup)
    stop = threading.Event()

    def progress(done, total):
        if done >= 4:
            stop.set()

    cfg = RunConfig(recheck_points=1, recheck_minutes=0.0, count_s=300.0)
    out, j = start_run(plan_file, tmp_path / "run.db", scene_path=scene_file, stop=stop, progress=progress, config=cfg)
    j.close()
    assert out.state == "stopped"
    live = runs[-1]
    assert len(live.chain) >= 1 and any(k != "g" for k in live.ref_records) and live.drift_obs
    chain, times = dict(live.chain), dict(live.ref_times)
    recs = {k: v for k, v in live.ref_records.items()}
    rate = live.drift_rate()
    out2, j = resume_run(tmp_path / "run.db", stop=threading.Event())
    j.close()
    rebuilt = runs[-1]
    assert rebuilt is not live and out2.state == "completed"
    # the chain as it was at the stop: the resumed run has re-checked since (its chain moved on), so
    # compare what setup() rebuilt: replay the same references
    n = len(times)
    assert list(rebuilt.ref_times)[:n] == list(times)
    np.testing.assert_allclose([rebuilt.ref_times[k] for k in times], list(times.values()), rtol=0, atol=1e-9)
    for k, rec in recs.items():
        for name in ("T_meas", "random_cov", "systematic_jacobian", "p_target_sample"):
            np.testing.assert_allclose(rebuilt.ref_records[k][name], rec[name], rtol=1e-12, atol=1e-15)
    assert rebuilt.setup_chain == chain
    for (v1, S1), (v2, S2) in zip(rate, rebuilt.setup_drift_rate):
        np.testing.assert_allclose(v2, v1, rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(S2, S1, rtol=1e-9, atol=1e-30)


class _LinearWorld(_World):
    """A world whose reference measurements are first-order linear in their errors: the budget is
    :func:`target_budget` of one measurement (image covariance, calibration Jacobian) with the
    rig calibration's covariance ``S``, the gauge centre at the tracker's origin."""

    def __init__(self, S):
        super().__init__()
        self.S = S

    def budget(self, samples, T_des, p, *, arm_sigma_m=0.0, arm_sigma_rad=0.0, references=None):
        m = samples[0]
        return target_budget(m.T_rig_sample, T_des, p, random_cov=m.covariance_image,
                             systematic_jacobian=m.calibration_jacobian, calibration_covariance=self.S,
                             arm_sigma_m=arm_sigma_m, arm_sigma_rad=arm_sigma_rad, references=references)


def _drift_scenario(seed=0):
    """Calibration g (0 s), its re-reference (900 s), a baseline at a 30° orientation (1200 s), its
    re-reference (2100 s), a point at 2700 s: the transform in force is ``e_3 - e_2 + e_1``, the
    reference age 900 s, and the three drift observations share references (check1 in two, check2 in
    two). Each measurement: pose (the point at the gauge centre, the origin), image covariance,
    calibration Jacobian (4 camera parameters), alignment σ 0.3 µm for the references."""
    from finepose.geometry import matrix_from_rotvec, transform_from

    g = np.random.default_rng(seed)
    S = np.diag([4.0, 1.0, 2.0, 0.5]) * 1e-8

    def meas(R, p, scale):
        A = g.normal(size=(6, 6))
        C = A @ A.T / 6 * scale ** 2
        C[:3, :3] *= (20e-6 / 1e-6) ** 2  # rotation: ~20 µrad where the shift is ~1 µm
        D = g.normal(size=(6, 4)) * 1e-3
        D[:3] *= 10.0
        return {"T_meas": transform_from(R, -R @ p), "p_target_sample": p, "random_cov": C,
                "systematic_jacobian": D, "alignment_sigma_m": 3e-7}

    R30 = matrix_from_rotvec(np.radians([30.0, 0.0, 0.0]))
    refs = [("g", 0.0, np.eye(3), meas(np.eye(3), np.array([0.01, 0.02, 0.0]), 0.5e-6)),
            ("check1", 900.0, np.eye(3), meas(np.eye(3), np.array([0.012, 0.018, 0.0]), 0.7e-6)),
            ("check2", 1200.0, R30, meas(R30, np.array([-0.01, 0.015, 0.005]), 0.7e-6)),
            ("check3", 2100.0, R30, meas(R30, np.array([-0.008, 0.016, 0.004]), 0.7e-6))]
    point = meas(R30, np.array([-0.009, 0.014, 0.006]), 0.6e-6)
    point.pop("alignment_sigma_m")
    return S, refs, point, 2700.0


def _pose_error(rec, theta, g):
    """A measurement's pose error δ (6,) and its error at the gauge centre u = (δθ, J δ) (+ alignment)."""
    from finepose.servo.uncertainty import _point_jacobian

    d = g.multivariate_normal(np.zeros(6), rec["random_cov"]) + rec["systematic_jacobian"] @ theta
    J = _point_jacobian(rec["T_meas"], rec["p_target_sample"])
    u = np.concatenate([d[:3], J @ d])
    if rec.get("alignment_sigma_m"):
        u[3:] += g.normal(scale=rec["alignment_sigma_m"], size=3)
    return u


def _run_drift_scenario(cfg, v, theta, g, scenario, prior_after_checks="drop", t_pt=None):
    """The scenario through :meth:`_Run._use_reference` with drawn errors; returns the run and the
    corrected estimate's error ``ε - ê_corr`` (6,) at the point, from the transform the run composed
    against the true one (independent of the budget's chain formula). ``t_pt``: the point measured
    then instead (the transform in force then, the drift corrected with the estimate of every check,
    also those after it, as :meth:`_Run.revise_results`); also returns its chain and reference age."""
    from finepose.geometry import invert, matrix_from_rotvec, transform_from
    from finepose.run.runner import _shift6

    S, refs, point, t_end = scenario
    t_pt = t_end if t_pt is None else float(t_pt)
    at_point = None

    def X_true(t):  # the stand's drift: rotation v[:3] t, shift v[3:] t of the gauge centre
        return transform_from(matrix_from_rotvec(v[:3] * t), v[3:] * t)

    run = _bare_run(cfg)
    run.PRIOR_AFTER_CHECKS = prior_after_checks
    run.w = _LinearWorld(S)
    run.ref_records = {"g": refs[0][3]}
    for key, t, R, rec in refs:
        if at_point is None and t > t_pt:
            at_point = (run.w.T_trk_inst.copy(), dict(run.chain), run.reference_age(t_pt))
        u = _pose_error(rec, theta, g)
        T_ref = transform_from(matrix_from_rotvec(u[:3]), u[3:]) @ X_true(t)
        run.w.t = t
        if key == "g":
            run.w.T_trk_inst = T_ref
            run.baselines[0].update(T_ref=T_ref, T_at=T_ref)
        else:
            run._use_reference(R, T_ref, t, measurement=rec)
    run.w.t = t_end
    u_t = _pose_error(point, theta, g)
    if at_point is None:
        at_point = (run.w.T_trk_inst, dict(run.chain), run.reference_age(t_pt))
    T_in_force, chain, age = at_point
    c = np.concatenate(run.drift_correction(age)[::-1])
    dev = _shift6(T_in_force @ invert(X_true(t_pt)), np.zeros(3)) - u_t - c
    if t_pt != t_end:
        return run, dev, chain, age
    return run, dev


@pytest.mark.parametrize("prior", [False, True])
def test_drift_corrected_estimate_against_monte_carlo_of_the_references_errors(prior):
    """The drift rate v̂ is estimated from the same reference measurements the transform in force
    rests on, and corrected in the estimate: ``ε - ê_corr = Σ_k (w_k I + Δt G_k) u_k - u_t + Δt S P₀⁻¹ v``.
    Once the checks measure the drift they take over (``P₀⁻¹`` out: the default), or, with
    ``_Run.PRIOR_AFTER_CHECKS``, the stated stability stays a prior (Bayesian). Over 1000 draws of
    image noise, rig calibration, alignments (and, with the prior kept, the drift rate drawn from that
    prior), the spread of the run's own corrected estimate (its transform and correction,
    not the chain formula) matches the budget with matrix weights (mean d² 3, position and angle);
    the independent-shares budget (scalar chain, correction's ``Δt² Σ_v̂``) does not."""
    from types import SimpleNamespace

    scenario = _drift_scenario()
    S, refs, point, _ = scenario
    cfg = RunConfig(rig_drift_um_per_h=2.3, rig_drift_deg_per_h=0.002)
    P0 = np.diag(np.r_[np.full(3, np.radians(0.002) / 3600.0), np.full(3, 2.3e-6 / 3600.0)] ** 2 / 3)
    g = np.random.default_rng(11)
    devs = []
    for trial in range(1000):
        v = g.multivariate_normal(np.zeros(6), P0) if prior else np.r_[0.0, 0.0, 3e-9, 1.1e-9, -0.8e-9, 0.6e-9]
        run, dev = _run_drift_scenario(cfg, v, g.multivariate_normal(np.zeros(4), S), g, scenario, "keep" if prior else "drop")
        devs.append(dev)
    devs = np.array(devs)
    assert run.reference_age() == pytest.approx(900.0)
    assert set(run.drift_gains()) == {"g", "check1", "check2", "check3"}
    m = SimpleNamespace(T_rig_sample=point["T_meas"], covariance_image=point["random_cov"],
                        calibration_jacobian=point["systematic_jacobian"])
    b = run.budget([m], point["T_meas"], point["p_target_sample"])
    d2_ang, d2_pos = _mean_d2(devs[:, :3], b.angle_covariance), _mean_d2(devs[:, 3:], b.position_covariance)
    assert 2.75 < d2_pos < 3.25, d2_pos
    assert 2.75 < d2_ang < 3.25, d2_ang
    # the prior's share is its closed form, else none (the checks alone)
    Sp = b.parts["position/rig_drift"]
    if prior:
        Sv = run.drift_rate()[0][1]
        np.testing.assert_allclose(Sp, 900.0 ** 2 * Sv @ np.linalg.inv(P0[3:, 3:]) @ Sv, rtol=1e-10)
    else:
        assert np.all(Sp == 0.0)
    # independent shares (the chain's scalar weights, the correction's error as Δt² Σ_v̂) do not hold
    # (no prior: mean d² 3.33)
    b0 = run.w.budget([m], point["T_meas"], point["p_target_sample"], references=run.references())
    (_, Svp), (_, Sva) = run.drift_rate()
    d2_ind = _mean_d2(devs[:, 3:], b0.position_covariance + 900.0 ** 2 * Svp)
    print(f"mean d2 position {d2_pos:.3f} angle {d2_ang:.3f}, independent shares {d2_ind:.3f}")
    if not prior:  # (with the prior kept its share dominates: 3.12 against 2.96)
        assert abs(d2_ind - 3.0) > abs(d2_pos - 3.0) + 0.2, (d2_ind, d2_pos)


def test_matrix_weights_equal_to_scalar_weights_give_the_scalar_budget():
    """``W_k = w_k I`` (6, 6) is the scalar path: the same covariance, every share (alignment too)."""
    S, refs, point, _ = _drift_scenario(seed=2)
    chain = [(1.0, refs[3][3]), (-1.0, refs[2][3]), (1.0, refs[1][3])]
    kw = dict(random_cov=point["random_cov"], systematic_jacobian=point["systematic_jacobian"],
              calibration_covariance=S)
    a = target_budget(point["T_meas"], point["T_meas"], point["p_target_sample"], references=chain, **kw)
    m = target_budget(point["T_meas"], point["T_meas"], point["p_target_sample"],
                      references=[(w * np.eye(6), r) for w, r in chain], **kw)
    np.testing.assert_allclose(m.position_covariance, a.position_covariance, rtol=1e-12, atol=1e-30)
    np.testing.assert_allclose(m.angle_covariance, a.angle_covariance, rtol=1e-12, atol=1e-30)
    for k, v in a.parts.items():
        np.testing.assert_allclose(m.parts[k], v, rtol=1e-12, atol=1e-30, err_msg=k)
    with pytest.raises(Exception, match="weight"):
        target_budget(point["T_meas"], point["T_meas"], point["p_target_sample"],
                      references=[(np.eye(3), refs[1][3])], **kw)


def test_the_stated_stability_alone_before_the_first_check():
    """Before any gauge check the drift term is the prior, ``Δt² rate²/3 I`` (GUM Type B), no
    correction; the default prior is the stated stand (1 m aluminium, 23 µm/m/K, 0.1 K/h)."""
    run = _bare_run(RunConfig())
    assert RunConfig().rig_drift_um_per_h == pytest.approx(23e-6 * 1.0 * 0.1 * 1e6)
    run.w.t = 1800.0
    Sp, Sa = run.drift_covariance()
    np.testing.assert_allclose(Sp, (2.3e-6 * 0.5) ** 2 / 3 * np.eye(3), rtol=1e-10)
    np.testing.assert_allclose(Sa, (np.radians(RunConfig().rig_drift_deg_per_h) * 0.5) ** 2 / 3 * np.eye(3),
                               rtol=1e-10)
    assert np.all(run.drift_correction()[0] == 0.0) and run.drift_gains() == {}
    # one check, noise σ² I, Δt_1: as a prior the share is Δt² S P₀⁻¹ S with S = (3 / r² + Δt_1² / σ²)⁻¹
    # per axis — by default while the check does not refute it (its shift s: d² = |s / Δt_1|² /
    # (σ²/Δt_1² + r²/3) ≤ χ²₃(0.95) = 7.81), always with "keep"; refuted or "drop": the check alone, 0
    r, sig, dt1 = 2.3e-6 / 3600.0, 0.8e-6, 900.0
    s_ax = 1.0 / (3.0 / r ** 2 + dt1 ** 2 / sig ** 2)
    prior_share = 1800.0 ** 2 * s_ax ** 2 * 3.0 / r ** 2 * np.eye(3)
    spread = np.sqrt(sig ** 2 / dt1 ** 2 + r ** 2 / 3)  # per axis, of the check's rate estimate
    for shift_rate, mode, kept in ((2.0, "refuted", True), (2.0, "keep", True), (2.0, "drop", False),
                                   (2.9, "refuted", False), (2.9, "keep", True)):
        run.PRIOR_AFTER_CHECKS = mode
        # |s / Δt_1| = shift_rate · spread: d² = shift_rate² (4.0 or 8.41 against 7.81)
        shift = np.r_[np.zeros(3), shift_rate * spread * dt1 * np.ones(3) / np.sqrt(3)]
        run.drift_obs = [(dt1, shift, sig ** 2 * np.eye(6), {"g": -1.0, "check1": 1.0})]
        np.testing.assert_allclose(run.drift_covariance()[0], prior_share if kept else np.zeros((3, 3)),
                                   rtol=1e-10, atol=0.0, err_msg=f"{shift_rate} {mode}")
        assert run.drift_prior_state()["position"] == ("stated" if kept else ("refuted" if mode == "refuted"
                                                                              else "none"))


@pytest.mark.parametrize("t_pt", [500.0, 1000.0])
def test_revised_budget_of_a_point_measured_before_later_checks_against_monte_carlo(t_pt):
    """:meth:`_Run.revise_results`: a point measured before some of the checks (at 500 s, before any;
    at 1000 s, after the first re-reference, before the 30° baseline and its re-reference) is
    re-evaluated at the end with the drift rate of every check, those after it included, over its own
    reference age and transform in force. Over 1000 draws (drift rate 3.3 µm/h, the checks alone), the
    run's own transform then and its correction with the final estimate match the revised budget
    (:meth:`_Run.budget_of` with the point's chain and age): mean d² 3, position and angle, and the
    deviation's mean is nil (the drift, 0.5-0.9 µm by then, corrected)."""
    scenario = _drift_scenario(1)
    S, refs, point, _ = scenario
    cfg = RunConfig(rig_drift_um_per_h=0.0, rig_drift_deg_per_h=0.0)
    g = np.random.default_rng(12)
    v = np.r_[0.0, 0.0, 3e-9, 0.7e-9, -0.5e-9, 0.4e-9]
    devs = []
    for trial in range(1000):
        run, dev, chain, age = _run_drift_scenario(cfg, v, g.multivariate_normal(np.zeros(4), S), g, scenario, "drop",
                                                   t_pt=t_pt)
        devs.append(dev)
    devs = np.array(devs)
    assert chain == ({"g": 1.0} if t_pt < 900 else {"check1": 1.0}) and age == pytest.approx(t_pt - (0 if t_pt < 900 else 900))
    assert set(run.drift_gains()) == {"g", "check1", "check2", "check3"}
    b = run.budget_of(point, point["T_meas"], point["p_target_sample"], dt=age, chain=chain)
    d2_ang, d2_pos = _mean_d2(devs[:, :3], b.angle_covariance), _mean_d2(devs[:, 3:], b.position_covariance)
    print(f"t {t_pt:g} s: mean d2 position {d2_pos:.3f} angle {d2_ang:.3f}")
    assert 2.75 < d2_pos < 3.25, d2_pos
    assert 2.75 < d2_ang < 3.25, d2_ang
    # the mean deviation is the estimate's noise only: the drift itself (3.3 µm/h x age) is corrected
    assert np.linalg.norm(devs[:, 3:].mean(axis=0)) < 0.15 * np.sqrt(np.trace(b.position_covariance))
