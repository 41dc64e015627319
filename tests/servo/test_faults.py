"""Issue 18: fresh measurements, motion consistency, fault containment, change detection.

Unit tests drive the loop with a fake robot and fake cameras whose faults are exact; the
end-to-end tests drive every fault class of the twin (finepose.sim.faults) through both
controllers and score against the truth.
"""

from dataclasses import replace

import numpy as np
import pytest

from finepose.errors import CameraDeviceError, RobotDeviceError, SafetyError
from finepose.geometry import invert, transform_from_rotvec
from finepose.robot import preset
from finepose.servo import STATUSES, FrameStamp, PoseMeasurement, ServoConfig, servo_to
from finepose.servo.error_model import LocalErrorModel

T_BASE_RIG = transform_from_rotvec([0.0, np.pi / 2, 0.0], [0.55, 0.0, 0.45])
T_FLANGE_SAMPLE = transform_from_rotvec([0.0, 0.0, 0.1], [0.0, 0.0, 0.08])
P_T = np.array([0.0, 0.0, 0.005])
E_80UM = transform_from_rotvec([0, 0, 0], [8e-5, 0, 0])  # the arm lands 80 um off: one correction needed


class Cell:
    """A fake robot + camera pair on one clock. The robot lands at ``command @ E``; every move
    takes 2 s, every frame 0.05 s; faults are switched by attributes."""

    def __init__(self, E=E_80UM):
        self.arm = preset("tx2-60l")
        self.E = E
        self.commands = []
        self.t = 0.0
        self.still_since_s = 0.0
        self.true = None
        self.frame = 0
        self.fail_move = None  # (move index, exception) raised by that move
        self.fail_measure = None  # (measurement index, exception)
        self.stuck_after = None  # moves after this index do not move the arm
        self.stale = False  # the camera hands back its previous frame
        self.bump_at = None  # (move index, T): the sample slips during that move
        self.measurements = 0
        self._buffer = None
        self._q = self.arm.home.copy()
        self.rng = np.random.default_rng(7)

    def joints(self):
        return self._q

    def move_pose(self, T, near=None):
        n = len(self.commands)
        self.commands.append(np.array(T))
        if self.fail_move is not None and n == self.fail_move[0]:
            raise self.fail_move[1]
        assert np.all(np.isfinite(T)), "a NaN command reached the robot"
        if self.stuck_after is None or n <= self.stuck_after:
            self.true = T @ self.E
        if self.bump_at is not None and n == self.bump_at[0]:
            self.E = self.E @ self.bump_at[1]
            self.true = T @ self.E
        self.t += 2.0
        self.still_since_s = self.t
        return self._q

    def move_joints(self, q):
        raise AssertionError("not used")

    def measure(self, frames):
        k = self.measurements
        self.measurements += 1
        if self.fail_measure is not None and k == self.fail_measure[0]:
            raise self.fail_measure[1]
        self.t += 0.05
        self.frame += 1
        # the cameras' noise: 1 urad, 1 um per axis, as the covariance says
        T = transform_from_rotvec(self.rng.normal(0, 1e-6, 3), self.rng.normal(0, 1e-6, 3)) @ (
            invert(T_BASE_RIG) @ self.true @ T_FLANGE_SAMPLE)
        cov = np.diag([1e-12] * 3 + [1e-12] * 3)
        m = PoseMeasurement(T, cov, 20, frames, stamps=(FrameStamp("cam0", self.frame, self.t),
                                                        FrameStamp("cam1", self.frame, self.t)))
        if self.stale:
            m, self._buffer = (self._buffer or m), m
        return m


def desired():
    return transform_from_rotvec([0.01, -0.02, 0.03], [0.001, -0.002, 0.0])


def run(cell, controller="finepose", **kw):
    kw.setdefault("approach_joint", None)  # the fake robot has no joint space
    cfg = ServoConfig(controller=controller, **kw) if controller == "finepose" else ServoConfig.paper(**kw)
    return servo_to(cell, cell.measure, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                    p_target_sample=P_T, config=cfg)


def true_error_um(cell):
    from finepose.geometry import apply

    T = invert(T_BASE_RIG) @ cell.true @ T_FLANGE_SAMPLE
    return float(np.linalg.norm(apply(T, P_T[None]) - apply(desired(), P_T[None]))) * 1e6


# ---------------------------------------------------------------------------------------------- fresh frames
@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_a_stale_buffer_is_refused_and_the_fresh_frame_used(controller):
    cell = Cell()
    cell.stale = True  # every frame one behind: the first after each move is from before it
    res = run(cell, controller)
    assert res.converged and res.steps == 1 and true_error_um(cell) < 10
    refused = [r for r in res.records if r.decision.startswith("refused")]
    assert refused and all("stale" in r.decision for r in refused)
    # the first frame ever has nothing before it; after the initial move the buffer holds it
    assert res.remeasurements == len(refused) == 1 and refused[0].kind == "correction"


def test_a_frame_taken_before_the_robot_was_still_is_refused():
    cell = Cell()

    def early(frames):  # a frame exposed 1 s before the move ended, with a new id
        m = Cell.measure(cell, frames)
        return replace(m, stamps=tuple(replace(s, time_s=cell.still_since_s - 1.0) for s in m.stamps))

    res = servo_to(cell, early, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=ServoConfig(approach_joint=None, remeasure=2))
    assert res.status == "stale_measurement" and "before the robot reported still" in res.message
    assert len(cell.commands) == 1 and cell.measurements == 3 and not res.converged


def test_frames_used_twice_and_unstamped_measurements():
    cell = Cell(E=np.eye(4))

    def twice(frames):
        m = Cell.measure(cell, frames)
        return replace(m, stamps=m.stamps + m.stamps[:1])

    res = servo_to(cell, twice, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=ServoConfig(approach_joint=None))
    assert res.status == "stale_measurement" and "used twice" in res.message

    def unstamped(frames):
        return replace(Cell.measure(cell, frames), stamps=())

    cfg = ServoConfig(approach_joint=None, require_stamps=True)
    res = servo_to(cell, unstamped, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=cfg)
    assert res.status == "stale_measurement" and "no frame stamps" in res.message
    res = servo_to(cell, unstamped, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=replace(cfg, require_stamps=False))
    assert res.converged  # without the requirement an unstamped measurement is checked by its motion only


@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_a_frozen_camera_stops_with_stale_measurement(controller):
    cell = Cell()
    first = {}

    def frozen(frames):  # fresh stamps, the image content of the first frame forever
        m = Cell.measure(cell, frames)
        first.setdefault("T", m.T_rig_sample)
        return replace(m, T_rig_sample=first["T"])

    res = servo_to(cell, frozen, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=ServoConfig(approach_joint=None) if controller == "finepose"
                   else ServoConfig.paper())
    assert res.status == "stale_measurement" and "frozen camera" in res.message
    assert len(cell.commands) == 2  # the initial move and one correction, then no further command


# ---------------------------------------------------------------------------------------------- motion
@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_a_robot_that_does_not_move_stops_with_inconsistent_motion(controller):
    cell = Cell(E=transform_from_rotvec([0, 0, 0], [3e-4, 0, 0]))  # 300 um: corrections well above noise
    cell.stuck_after = 0  # the arm makes the initial move, then never moves again
    res = run(cell, controller)
    assert res.status == "inconsistent_motion" and not res.converged
    # the first correction is flagged, and its re-measurement confirms that the sample did not move
    # at all (not a bump, not a lag): conclusive, the loop stops without a second correction
    assert res.steps == 1 and len(cell.commands) == 2
    flagged = [r for r in res.records if r.decision.startswith("flagged")]
    assert len(flagged) == 1
    commanded = float(flagged[0].decision.split("commanded ")[1].split(" um")[0])
    assert commanded == pytest.approx(300.0, abs=5.0)  # the correction of the 300 um error (+ camera noise)
    last = res.records[-1].decision
    assert last.startswith("stop: the arm did not move: it covered ")
    assert abs(float(last.split("covered ")[1].split(" ")[0])) <= 0.02  # 1 um camera noise on 300 um
    # switched off (stuck_fraction 0): re-anchored as for a bump, the second correction stops it
    cell = Cell(E=transform_from_rotvec([0, 0, 0], [3e-4, 0, 0]))
    cell.stuck_after = 0
    res = run(cell, controller, stuck_fraction=0.0)
    assert res.status == "inconsistent_motion" and res.steps == 2 and len(cell.commands) == 3
    assert len([r for r in res.records if r.decision.startswith("flagged")]) == 2


@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_an_arm_that_covers_half_of_each_move_is_not_taken_for_a_stopped_one(controller):
    """A 50 % lag moves the sample (covered fraction ≈ 0.5): re-anchored, never the stopped-arm stop."""

    class HalfCell(Cell):
        def move_pose(self, T, near=None):
            before = self.true
            q = super().move_pose(T, near)
            if before is not None:  # every move after the initial one covers half the commanded change
                from finepose.geometry import matrix_from_rotvec, rotvec_from_matrix, transform_from

                D = self.true @ invert(before)
                self.true = transform_from(matrix_from_rotvec(0.5 * rotvec_from_matrix(D[:3, :3])),
                                           0.5 * D[:3, 3]) @ before
            return q

    cell = HalfCell(E=transform_from_rotvec([0, 0, 0], [3e-4, 0, 0]))
    res = run(cell, controller, max_steps=15)
    assert not any("did not move" in r.decision for r in res.records)
    assert any("re-anchored" in r.decision for r in res.records)


@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_a_bump_is_re_anchored_and_converges(controller):
    cell = Cell(E=np.eye(4) @ transform_from_rotvec([0, 0, 0], [6e-5, 0, 0]))
    cell.bump_at = (1, transform_from_rotvec([0.0, 0.0, np.radians(0.5)], [1.5e-3, 0, 0]))  # during the 1st correction
    res = run(cell, controller, max_correction_pos=5e-3, max_correction_ang=np.radians(2))
    # inside finepose's goal window (45 % of 50 um; its model is first-order in the 0.5 deg error)
    assert res.converged and true_error_um(cell) < 22.5
    assert res.steps == 2  # the correction that the bump spoiled, then one more
    assert any("re-anchored" in r.decision for r in res.records)


def test_the_motion_test_false_alarm_rate_matches_its_setting():
    """Monte Carlo: with only the arm's repeatability (σ = motion_sigma_pos per axis and move), the
    χ² of the observed-error change follows χ²(6): the fraction beyond the limit is the setting."""
    from scipy.stats import chi2

    from finepose.servo.loop import _motion_chi2, _Obs

    rng = np.random.default_rng(3)
    cfg = ServoConfig(approach_joint=None, motion_slack_pos=0.0, motion_slack_ang=0.0, motion_slack_rel=0.0)
    Z = np.zeros((3, 3))
    n, p = 8000, 0.05
    lim = chi2.isf(p, 6)
    hits = 0
    for _ in range(n):
        a = _Obs(None, rng.normal(0, cfg.motion_sigma_pos, 3), rng.normal(0, cfg.motion_sigma_ang, 3), Z, Z, np.zeros(3), 0)
        b = _Obs(None, rng.normal(0, cfg.motion_sigma_pos, 3), rng.normal(0, cfg.motion_sigma_ang, 3), Z, Z, np.zeros(3), 1)
        # each observed error carries one move's noise; the difference has twice the variance
        hits += _motion_chi2(a, b, cfg, 1)[0] > lim
    assert abs(hits / n - p) < 4 * np.sqrt(p * (1 - p) / n)


# ---------------------------------------------------------------------------------------------- containment
@pytest.mark.parametrize("exc", [RuntimeError("link down"), ConnectionError("reset by peer"), ValueError("bad reply"),
                                 RobotDeviceError("E-stop")])
def test_a_robot_exception_ends_the_target_with_its_name(exc):
    cell = Cell()
    cell.fail_move = (1, exc)  # the first correction raises
    res = run(cell)
    assert res.status == "robot_error" and res.device == "robot"
    assert res.error == f"{type(exc).__name__}: {exc}" and type(exc).__name__ in res.message
    assert len(cell.commands) == 2  # the robot was not commanded again after the failed move
    assert [r.kind for r in res.records] == ["initial", "correction"]
    assert res.records[0].decision == "correct" and res.records[-1].decision.startswith("stop: robot error")


@pytest.mark.parametrize("exc", [RuntimeError("grab timeout"), ConnectionError("GigE lost"), ValueError("bad frame"),
                                 CameraDeviceError("no frame")])
def test_a_camera_exception_ends_the_target_with_its_name(exc):
    cell = Cell()
    cell.fail_measure = (1, exc)  # the measurement after the first correction raises
    res = run(cell, "paper")
    assert res.status == "camera_error" and res.device == "camera"
    assert res.error.startswith(type(exc).__name__) and len(cell.commands) == 2 and res.steps == 1
    assert len(res.records) == 2 and res.records[-1].decision.startswith("stop: camera error")


def test_a_robot_refusal_is_not_reported_as_an_unsafe_correction():
    cell = Cell()
    cell.fail_move = (1, SafetyError("flange step beyond the controller's bound"))
    res = run(cell)
    assert res.status == "robot_refused" and "controller's bound" in res.message and res.device == "robot"
    assert set(STATUSES) >= {"robot_refused", "robot_error", "camera_error", "stale_measurement",
                             "inconsistent_motion", "lost_tracking", "unsafe_correction", "unreachable"}


# ---------------------------------------------------------------------------------------------- change detection
def test_innovation_closed_form_and_forgetting():
    model = LocalErrorModel()
    A = transform_from_rotvec([0, 0, 0], [0.01, 0.02, 0.3])
    err = transform_from_rotvec([0, 0, 0], [2e-5, 0, 0])
    for _ in range(9):
        model.observe(A, err @ A, P_T)
    # a new observation at the same point, 40 um further along y
    bumped = transform_from_rotvec([0, 0, 0], [2e-5, 4e-5, 0]) @ A
    inn = model.innovation(A, bumped, P_T)
    # the prediction at the data's own point is their mean shrunk by the GP prior: m / (m + λ) of
    # it for m repeats, λ = (σ_n / σ_f)²; n_eff = 9
    lam = (model.noise_pos / model.prior_pos) ** 2
    nu = np.array([2e-5 * (1 - 9 / (9 + lam)), 4e-5, 0.0])
    s2 = model.change_sigma_pos**2 * (1 + 1 / 9) + model.change_floor_pos**2
    assert inn.n_eff == pytest.approx(9.0)
    np.testing.assert_allclose(inn.nu_pos, nu, atol=1e-13)
    assert inn.chi2 == pytest.approx(nu @ nu / s2, rel=1e-3) and not inn.changed  # 40 um: within noise
    r = model.update(A, bumped, P_T)
    assert r.forgotten == 0 and len(model) == 10
    far = transform_from_rotvec([0, 0, 0], [3e-4, 0, 0]) @ A  # a 0.3 mm bump
    r = model.update(A, far, P_T)
    assert r.changed and r.forgotten == 10 and len(model) == 1
    dp, _, _ = model.predict(apply_point(A))
    np.testing.assert_allclose(dp, [3e-4 / (1 + lam), 0, 0], atol=1e-12)  # the model now holds only the new world


def apply_point(A):
    return A[:3, :3] @ P_T + A[:3, 3]


# ---------------------------------------------------------------------------------------------- the twin
FRESH = ("none", "frozen_camera", "robot_lag_50%", "robot_stuck", "robot_ConnectionError")


@pytest.fixture(scope="module")
def fault_run():
    from finepose.experiments.faults import run_fault_experiment, summarize

    a = run_fault_experiment(seeds=(0,), targets=2, scenarios=("learned",))
    b = run_fault_experiment(seeds=(0,), targets=2, scenarios=("fresh_model",), faults=FRESH)
    trials = a["trials"] + b["trials"]
    return {"trials": trials, "summary": summarize(trials)}


def test_every_injected_fault_in_the_twin_no_false_success(fault_run):
    from finepose.experiments.faults import FAULT_CLASSES

    trials = fault_run["trials"]
    assert len(trials) == (len(FAULT_CLASSES) + len(FRESH)) * 2 * 2
    assert sum(r["false_converged"] for r in trials) == 0
    assert sum(bool(r["escaped"]) for r in trials) == 0
    assert sum(r["unsafe_commands"] for r in trials) == 0
    for r in trials:
        assert r["status"] in STATUSES
        if r["converged"]:
            assert r["error_um"] <= 50.0
    s = fault_run["summary"]
    for sc in s.values():
        for fault, per in sc.items():
            for c, d in per.items():
                if fault.startswith("robot_") and "Error" in fault:
                    assert set(d["statuses"]) <= {"robot_error", "converged"}
                if fault.startswith("camera_"):
                    assert set(d["statuses"]) <= {"camera_error", "converged"}
    # the faults acted (the stale buffer was refused, the frozen camera caught, the bump forgotten)
    learned = s["learned"]
    assert learned["stale_frame"]["finepose"]["remeasurements"] >= 2
    assert all(v["statuses"] == {"robot_error": 2} for v in learned["robot_RuntimeError"].values())
    assert s["fresh_model"]["frozen_camera"]["finepose"]["statuses"] == {"stale_measurement": 2}
    # a lagging arm: finepose converges (its corrections approach only the joints that reverse, by
    # 0.01 deg; a flagged and confirmed lag falls back to the paper's direct Eq. (3) correction)
    for sc in ("learned", "fresh_model"):
        assert s[sc]["robot_lag_50%"]["finepose"]["statuses"] == {"converged": 2}
    for fault in ("bump_0.3mm", "bump_1.5mm_0.5deg"):
        assert learned[fault]["finepose"]["converged"] == 2
    # the acceptance line on this small run: finepose needs no more corrections than the paper's loop on
    # any fault class (the paper's loop with its honest acceptance, error + 2 sigma)
    for fault, per in learned.items():
        assert per["finepose"]["mean_steps"] <= per["paper"]["mean_steps"], fault


def test_unsafe_command_counter_counts():
    from finepose.experiments.faults import _CommandLog, _unsafe_commands

    arm = preset("tx2-60l")
    T0 = arm.forward(arm.home)
    log = _CommandLog(None)
    off = T0.copy()
    off[:3, 3] += [3e-3, 0, 0]
    log.poses = [T0, np.full((4, 4), np.nan), off]
    log.joint_commands = [arm.home, arm.home + 0.1]
    cfg = ServoConfig()
    assert _unsafe_commands(log, arm, T0, np.zeros((1, 3)), cfg) == 3  # NaN, 3 mm, a 0.1 rad joint step


@pytest.mark.parametrize("bad", [{"pose": 1}, "frame", None])
def test_a_malformed_measurement_is_a_camera_error_not_a_crash(bad):
    cell = Cell()
    res = servo_to(cell, lambda frames: bad, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   config=ServoConfig(approach_joint=None))
    assert res.status == "camera_error" and "PoseMeasurement" in res.message and len(cell.commands) == 1

    def wrong_shape(frames):
        return PoseMeasurement(np.eye(3), np.eye(6), 20, 1)

    res = servo_to(cell, wrong_shape, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   config=ServoConfig(approach_joint=None))
    assert res.status == "camera_error" and "(3, 3)" in res.message


def test_a_robot_that_cannot_say_when_it_was_still_is_a_robot_error():
    class Broken(Cell):
        @property
        def still_since_s(self):
            raise ConnectionError("status channel closed")

        @still_since_s.setter
        def still_since_s(self, v):
            pass

    cell = Broken()
    res = run(cell)
    assert res.status == "robot_error" and "status channel closed" in res.error and len(cell.commands) == 1


@pytest.mark.parametrize("chi2_per_dof, steps", [(1.0, 0), (25.0, 1)])
def test_an_implausible_fit_scales_the_covariance_and_the_paper_loop_keeps_a_margin(chi2_per_dof, steps):
    """45 um off, σ = 1 um: the paper's rule accepts at once. With a fit χ² of 25 per dof (ghosts)
    σ becomes 5 um and the target suspect: 45 + 2 × 5 > 50, so it corrects first."""
    cell = Cell(E=transform_from_rotvec([0, 0, 0], [4.5e-5, 0, 0]))

    def measure(frames):
        return replace(Cell.measure(cell, frames), fit_chi2=chi2_per_dof * 51, fit_dof=51)

    res = servo_to(cell, measure, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                   p_target_sample=P_T, config=ServoConfig.paper())
    assert res.converged and res.steps == steps
    assert ("suspect" in res.records[0].decision) == (steps == 1)
    if steps:
        assert res.records[0].sigma_pos == pytest.approx(5e-6, rel=0.01)


def test_the_twin_stamps_its_frames_and_its_fault_switches_act():
    from finepose.sim.scene import Scene

    s = Scene(seed=1)
    s.move_home()
    a, b = s.measure(2), s.measure(1)
    ids = [st.frame_id for st in a.stamps + b.stamps]
    assert ids == [1, 1, 2, 2, 3, 3] and all(st.time_s > s.robot.still_since_s for st in a.stamps)
    assert a.fit_dof >= 2 * (3 * a.n_markers - 6) and 0.3 < a.fit_chi2 / a.fit_dof < 3
    s.inject_fault("stale_frame", after_measurements=0)
    c = s.measure(1)
    assert [st.frame_id for st in c.stamps] == [3, 3]  # the previous trigger's frame, its own id
    s.inject_fault("robot_stuck", after_measurements=0)
    T0 = s.true_T_rig_sample()
    s.robot.move_joints(s.robot.joints() + 1e-3)
    np.testing.assert_array_equal(s.true_T_rig_sample(), T0)  # the arm did not move, nor its noise
    s.clear_faults()
    s.robot.move_joints(s.robot.joints() - 1e-3)
    assert not np.array_equal(s.true_T_rig_sample(), T0)  # switched off: it moves again


def test_a_bump_moves_the_sample_in_its_holder_by_its_size():
    from finepose.sim.scene import Scene

    s = Scene(seed=1)
    X0 = s.T_flange_sample_true.copy()
    f = s.inject_fault("bump", bump_mm=1.5, bump_deg=0.5, after_measurements=0, rng=4)
    s.robot.move_joints(s.robot.joints())
    B = np.linalg.inv(X0) @ s.T_flange_sample_true
    assert np.linalg.norm(B[:3, 3]) == pytest.approx(1.5e-3, rel=1e-9) and f.fired == 1
    assert np.degrees(np.arccos((np.trace(B[:3, :3]) - 1) / 2)) == pytest.approx(0.5, rel=1e-6)
    s.robot.move_joints(s.robot.joints())  # once only
    np.testing.assert_array_equal(np.linalg.inv(X0) @ s.T_flange_sample_true, B)


def test_the_trackers_own_measurement_is_accepted_as_is():
    """Duck typing: a hardware or run layer may hand the tracker's measurement straight to the loop."""
    from finepose.sim.scene import Scene

    s = Scene(seed=1)
    s.move_home()
    seen = []

    def measure(frames):
        m = s.tracker.measure(s.detect().detections)
        seen.append(m)
        return m

    res = servo_to(s.robot, measure, s.desired_pose(np.zeros(3)), T_base_rig=s.T_base_rig_true,
                   T_flange_sample=s.T_flange_sample_true, p_target_sample=s.p_target_sample,
                   config=ServoConfig.paper())
    assert type(seen[0]).__module__ == "finepose.tracking.tracker"
    assert res.status in ("converged", "max_steps", "inconsistent_motion") and res.device == ""
    assert res.records[0].n_markers == seen[0].n_markers


@pytest.mark.slow
def test_fault_experiment_full():
    """The documented run (docs/servo.md): 3 seeds x 5 targets x every class x both scenarios."""
    from finepose.experiments.faults import run_fault_experiment

    out = run_fault_experiment(seeds=(0, 1, 2), targets=5)
    tr = out["trials"]
    assert sum(r["false_converged"] for r in tr) == 0 and sum(bool(r["escaped"]) for r in tr) == 0
    assert sum(r["unsafe_commands"] for r in tr) == 0
    for fault, per in out["summary"]["learned"].items():
        assert per["finepose"]["mean_steps"] <= per["paper"]["mean_steps"], fault
    # fresh_model: finepose's goal window costs steps without a fault, and no fault adds more to that
    # than to the paper's loop (fault-induced extra steps, paired by target)
    for fault, d in out["steps"]["fresh_model"].items():
        assert d["extra_ok"], (fault, d)
    assert out["steps"]["fresh_model"]["robot_stuck"]["finepose_extra"] <= 0.4


@pytest.mark.parametrize("controller", ["paper", "finepose"])
def test_acceptance_keeps_the_measurements_own_margin(controller):
    """49.5 um off as measured with σ = 1 um: 49.5 + 2 × 1 > 50, so neither controller reports success
    before a correction (the paper's printed rule, confidence_k = 0, accepts at once: a true error
    0.5 um further out would be a false "converged")."""
    cell = Cell(E=transform_from_rotvec([0, 0, 0], [4.95e-5, 0, 0]))
    res = run(cell, controller)
    assert res.converged and res.steps == 1
    assert res.records[0].error_pos == pytest.approx(49.5e-6, abs=3e-6) and res.records[0].decision.startswith("correct")
    assert true_error_um(cell) < 10.0
    assert ServoConfig.paper().confidence_k == ServoConfig().confidence_k == 2.0
    printed = Cell(E=transform_from_rotvec([0, 0, 0], [4.95e-5, 0, 0]))
    res0 = servo_to(printed, printed.measure, desired(), T_base_rig=T_BASE_RIG, T_flange_sample=T_FLANGE_SAMPLE,
                    p_target_sample=P_T, config=ServoConfig.paper(confidence_k=0.0))
    assert res0.converged and res0.steps == 0


# ---------------------------------------------------------------------------------------------- lag and the approach
class JointArm:
    """Joint space only: every move covers ``lag`` of the commanded change from where the arm really
    is (1: a healthy arm) while the controller reports the commanded joints; remembers each joint's
    last direction of motion (the side its backlash is taken up on)."""

    def __init__(self, q, lag=1.0):
        self.arm = preset("tx2-60l")
        self._q = np.array(q, dtype=float)
        self.actual = self._q.copy()
        self.lag = lag
        self.side = np.ones(6)  # the previous one-sided move came up on every joint
        self.sent = []

    def joints(self):
        return self._q.copy()

    def move_joints(self, q):
        q = np.asarray(q, dtype=float)
        self.sent.append(q.copy())
        d = self.lag * (q - self.actual)
        self.side = np.where(d != 0, np.sign(d), self.side)
        self.actual = self.actual + d
        self._q = q.copy()
        return q.copy()


Q0 = np.radians([10.0, 20.0, 95.0, 5.0, 40.0, -15.0])
DQ = np.radians([0.002, -0.003, 0.001, -0.0015, 0.0, 0.004])  # a small correction, mixed signs


def _correct(arm_robot, cfg):
    from finepose.servo.loop import _move

    T1 = arm_robot.arm.forward(Q0 + DQ)
    return _move(arm_robot, T1, cfg, correction=True)


def test_a_correction_approaches_only_the_joints_that_reverse():
    cfg = ServoConfig()
    robot = JointArm(Q0)
    q = _correct(robot, cfg)
    assert np.allclose(q, Q0 + DQ, atol=1e-10)  # the IK branch nearest the arm
    up = DQ >= 0
    first = robot.sent[0]
    assert np.allclose(first[up], (Q0 + DQ)[up], atol=1e-10)  # joints moving up go straight to their target
    assert np.allclose(first[~up], (Q0 + DQ - cfg.correction_approach_joint)[~up], atol=1e-10)
    # a healthy arm ends where it was sent with every joint's backlash taken up from below
    assert np.allclose(robot.actual, Q0 + DQ, atol=1e-10) and np.all(robot.side == 1)
    # the initial move (no correction) and the previous behaviour: every joint approach_joint below
    from finepose.servo.loop import approach_joints

    assert np.allclose(approach_joints(Q0, Q0 + DQ, cfg), Q0 + DQ - cfg.approach_joint)
    old = replace(cfg, correction_approach_joint=None)
    assert np.allclose(approach_joints(Q0, Q0 + DQ, old, correction=True), Q0 + DQ - cfg.approach_joint)
    # approach_target inverts it (what finepose run journals as the move after the approach)
    from finepose.servo.loop import approach_target

    rng = np.random.default_rng(3)
    for _ in range(50):
        q1 = Q0 + rng.normal(0, 1e-3, 6)
        for c, correction in ((cfg, True), (cfg, False), (old, True)):
            p = approach_joints(Q0, q1, c, correction=correction)
            assert np.allclose(approach_target(Q0, p, c, correction=correction), q1, atol=1e-12, rtol=0)


@pytest.mark.parametrize("lag", [0.5, 0.3, 0.8])
def test_what_a_lagging_arm_leaves_undone_after_a_correction_closed_form(lag):
    """Two sub-moves from q0 via p to q1 with a covered fraction λ leave q1 − x = (1−λ)(dq − λ(p − q0)):
    (1−λ)² dq on a joint that goes straight (p = q1), (1−λ)((1−λ) dq + λ b) on one that reverses
    (p = q1 − b), so never more than (1−λ)²|dq| + b/4 — against (1−λ)((1−λ) dq + λ a) on every joint
    with the previous approach a = 0.05°, 5 times larger."""
    cfg = ServoConfig()
    a, b = cfg.approach_joint, cfg.correction_approach_joint
    robot = JointArm(Q0, lag)
    _correct(robot, cfg)
    left = Q0 + DQ - robot.actual
    up = DQ >= 0
    expected = np.where(up, (1 - lag) ** 2 * DQ, (1 - lag) * ((1 - lag) * DQ + lag * b))
    assert np.allclose(left, expected, atol=1e-12)
    assert np.all(np.abs(left) <= (1 - lag) ** 2 * np.abs(DQ) + b / 4 + 1e-12)
    # every joint of the sub-move within the approach angle of the target (never further than before)
    assert np.all(np.abs(robot.sent[0] - (Q0 + DQ)) <= b + 1e-12)
    old = JointArm(Q0, lag)
    _correct(old, replace(cfg, correction_approach_joint=None))
    assert np.allclose(Q0 + DQ - old.actual, (1 - lag) * ((1 - lag) * DQ + lag * a), atol=1e-12)


@pytest.fixture(scope="module")
def lag_snapshot():
    from finepose.experiments.faults import fault_snapshot

    return fault_snapshot(0)


def test_under_lag_an_optional_correction_costs_one_move_as_without_a_fault(lag_snapshot):
    """Seed 0, two-camera, targets 2 and 3 of the fault experiment: the learned model's initial move
    lands inside the tolerance but outside finepose's 45 % goal, so finepose makes an optional
    correction, and the arm lags 50 % on it. With the full 0.05° approach on every joint the lag
    left a quarter of it undone (≈ 130 µm), which cost a second correction; approaching only the
    joints that reverse, by 0.01°, the correction lands inside the tolerance."""
    from finepose.experiments.faults import fault_targets, fault_trial

    scene, model = lag_snapshot
    for ti in (2, 3):
        off = fault_targets(5)[ti]
        kw = dict(fault_seed=[0, 0, 8, ti])
        paper = fault_trial(scene, model, "paper", "robot_lag_50%", off, **kw)
        fine = fault_trial(scene, model, "finepose", "robot_lag_50%", off, **kw)
        before = fault_trial(scene, model, "finepose", "robot_lag_50%", off,
                             config=ServoConfig(correction_approach_joint=None), **kw)
        none = fault_trial(scene, model, "finepose", "none", off, **kw)
        assert none["steps"] == 1  # the optional correction, made without a fault too
        assert before["steps"] == 2 and before["remeasurements"] >= 1  # spoiled, flagged, fallen back
        assert fine["status"] == "converged" and fine["steps"] == 1 and not fine["false_converged"]
        assert fine["steps"] == none["steps"] and fine["error_um"] <= 50.0
        assert paper["status"] == "converged" and paper["steps"] <= 1


def test_a_stopped_arm_in_the_twin_stops_as_soon_as_the_evidence_is_conclusive(lag_snapshot):
    """Seed 0, two-camera, ``fresh_model``, targets 1 and 2 of the fault experiment: the arm stops
    after the first measurement. The first correction is flagged by the χ² test and its
    re-measurement confirms that the sample did not move at all: the loop stops there (1
    correction). With that stop off, the re-anchored Eq. (3) correction again does not move the
    arm but is too small for the 6-dof χ² test alone (it needs the commands to pile up over a
    third correction); the 1-dof covered-fraction re-test flags it (2 corrections). With both off,
    3, as before this change."""
    from finepose.experiments.faults import fault_targets, fault_trial

    scene, model = lag_snapshot
    for ti in (1, 2):
        off = fault_targets(5)[ti]
        kw = dict(scenario="fresh_model", fault_seed=[0, 1, 9, ti])
        fine = fault_trial(scene, model, "finepose", "robot_stuck", off, **kw)
        chi2_only = fault_trial(scene, model, "finepose", "robot_stuck", off,
                                config=ServoConfig(stuck_fraction=0.0), **kw)
        assert chi2_only["status"] == "inconsistent_motion" and chi2_only["steps"] == 3
        assert fine["status"] == "inconsistent_motion" and fine["steps"] == 1
        # only the 1-dof re-test of the next move (stuck_p_still 0: no stop at the confirmation)
        retest = fault_trial(scene, model, "finepose", "robot_stuck", off,
                             config=ServoConfig(stuck_p_still=1.0), **kw)
        assert retest["status"] == "inconsistent_motion" and retest["steps"] == 2
        assert fine["commands"] < chi2_only["commands"]  # one correction (one or two joint moves) fewer
        assert fine["unsafe_commands"] == 0 and not fine["converged"]
        # the arm never moved after the initial move: both end where the initial move put it
        assert fine["error_um"] == pytest.approx(chi2_only["error_um"], abs=1e-6)


def test_the_covered_fraction_of_a_move_closed_form():
    """``_covered_fraction``: an arm covering f of the commanded change c changes the observed
    error (measured − commanded) by (f − 1) c; its σ is the motion test's variance along c."""
    from finepose.servo.loop import _covered_fraction, _Obs

    cfg = ServoConfig()
    rng = np.random.default_rng(3)
    c = np.array([40e-6, -50e-6, 20e-6])
    C = np.diag([4e-11, 9e-11, 1e-10])
    for f_true in (0.0, 0.5, 1.0):
        dp0 = rng.normal(0, 20e-6, 3)
        a = _Obs(None, dp0, np.zeros(3), C, C, np.zeros(3), 1)
        b = _Obs(None, dp0 + (f_true - 1) * c, np.zeros(3), C, C, c, 2)
        f, sf = _covered_fraction(a, b, cfg)
        assert f == pytest.approx(f_true, abs=1e-12)
        sp, _ = cfg.motion_slack()
        S = 2 * C + (2 * cfg.motion_sigma_pos**2 + sp**2 + cfg.motion_slack_rel**2 * (c @ c)) * np.eye(3)
        u = c / np.linalg.norm(c)
        assert sf == pytest.approx(np.sqrt(u @ S @ u) / np.linalg.norm(c), rel=1e-12)
    # Monte Carlo: with a stopped arm and Gaussian noise of covariance S, f ~ N(0, sf)
    draws = rng.multivariate_normal(np.zeros(3), S, 20000)
    fs = [(_covered_fraction(_Obs(None, np.zeros(3), np.zeros(3), C, C, np.zeros(3), 1),
                             _Obs(None, -c + d, np.zeros(3), C, C, c, 2), cfg))[0] for d in draws[:4000]]
    assert np.std(fs) == pytest.approx(sf, rel=0.05) and abs(np.mean(fs)) < 4 * sf / np.sqrt(4000)
    assert _covered_fraction(a, replace(b, p_cmd=a.p_cmd.copy()), cfg)[1] == np.inf


def test_step_comparison_pairs_by_target_against_the_no_fault_trials():
    """Brute force on hand-made trials: raw means, fault-induced extra steps paired by seed and
    target, and the verdicts (a negative mean extra counts as none)."""
    from finepose.experiments.faults import step_comparison

    def t(fault, c, seed, target, steps):
        return {"scenario": "s", "fault": fault, "controller": c, "seed": seed, "target": target, "steps": steps}

    trials = [t("none", "paper", 0, 0, 0), t("none", "paper", 0, 1, 2), t("none", "finepose", 0, 0, 1),
              t("none", "finepose", 0, 1, 1),
              t("stuck", "paper", 0, 0, 0), t("stuck", "paper", 0, 1, 4), t("stuck", "finepose", 0, 0, 1),
              t("stuck", "finepose", 0, 1, 3),
              t("exc", "paper", 0, 0, 0), t("exc", "paper", 0, 1, 0), t("exc", "finepose", 0, 0, 0),
              t("exc", "finepose", 0, 1, 1)]
    d = step_comparison(trials)["s"]
    assert d["stuck"]["paper_steps"] == 2.0 and d["stuck"]["finepose_steps"] == 2.0 and d["stuck"]["steps_ok"]
    assert d["stuck"]["paper_extra"] == 1.0 and d["stuck"]["finepose_extra"] == 1.0 and d["stuck"]["extra_ok"]
    assert d["exc"]["paper_extra"] == -1.0 and d["exc"]["finepose_extra"] == -0.5 and d["exc"]["extra_ok"]
    assert d["none"]["finepose_steps"] == 1.0 and d["none"]["steps_ok"] and d["none"]["pairs"] == 2  # a tie is ok
    trials[-1] = t("exc", "finepose", 0, 1, 3)  # finepose +1 on average: more than the paper's none
    assert step_comparison(trials)["s"]["exc"]["extra_ok"] is False


def test_a_frozen_camera_during_frame_averaging_is_caught_after_the_move(lag_snapshot):
    """Seed 0, two-camera, ``learned``, target 4: the first measurement is inside the tolerance but
    uncertain, so finepose averages 2, 4, 8 frames — of a camera that froze after the first one, so
    every average repeats the first frame's pose to ~1e-16, and the correction is decided on it.
    The measurement after the correction repeats that pose again: it must be refused as a frozen
    camera (it matched the first measurement exactly but not the 8-frame one bit for bit, which a
    comparison with the last measurement only let through to ``converged`` on a stale image)."""
    from finepose.experiments.faults import FAULT_CLASSES, fault_targets, fault_trial

    scene, model = lag_snapshot
    fi = list(FAULT_CLASSES).index("frozen_camera")
    r = fault_trial(scene, model, "finepose", "frozen_camera", fault_targets(5)[4], fault_seed=[0, 0, fi, 4])
    assert r["status"] == "stale_measurement" and r["steps"] == 1 and r["remeasurements"] == 2  # remeasure = 2
