"""Running a plan point by point, journaled, resumable (docs/run.md).

For each runnable point of the plan, in plan order:

1. **move** along the planned tour to the point's planned joints (transition waypoints
   included); the route always starts from where the robot *says* it is: its joints are located
   on the planned tour (a node, or the segment between two), and the robot travels the tour from
   there. A robot farther than ``locate_tolerance_deg`` from every planned configuration is not
   moved (one line: where it is, what is nearest);
2. **servo** into the gauge volume with the finepose controller (:func:`finepose.servo.servo_to`),
   the target point being the measurement point, the orientation the planned one;
3. **hold** while the instrument measures (:class:`~finepose.run.measurement.Measurement`),
   measuring the pose at the start, ``hold_samples`` times during and once after the count; a
   drift beyond ``hold_tolerance_um`` / ``hold_tolerance_deg`` (from the start of the hold), or a
   sample leaving the positioning tolerance, rejects the measurement and re-positions;
4. **record** the outcome and the per-point result.

Every robot command is journaled before it is sent (through :class:`JournaledRobot`), every pose
measurement (with the markers it used and its frame stamps), servo step and decision (through
``servo_to``'s ``on_step``, committed with the move it decides), instrument start/stop, gauge check,
outcome and error is appended as it happens. Each done point carries its full uncertainty budget
(:meth:`_Run.budget`); a point whose 95 % bound is beyond the tolerance is servoed again before its
count (the uncertainty gate). Policies (:class:`RunConfig`): lost tracking → re-measure with more frames, then skip
(default) or stop; robot refusal or error → stop (default) or skip; instrument failure → retry
``instrument_retries`` times, then the point fails; a servo that does not converge is retried
until ``max_attempts`` positioning attempts, then the point fails.
"""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..errors import FineposeError, InputError, JournalError, SafetyError, TrackingError
from ..geometry import apply, chordal_mean, invert, rotation_angle_between, rotvec_from_matrix, skew, transform_from
from ..servo import ServoConfig, initial_command, servo_to
from ..servo.loop import approach_target
from ..servo.error_model import LocalErrorModel
from ..utils import choose
from .journal import Journal

__all__ = ["RunConfig", "RunOutcome", "StopRequested", "RunHalted", "JournaledRobot", "execute"]


class StopRequested(Exception):
    """Ctrl-C (or a caller) asked the run to stop after the current motion. Not a FineposeError,
    so the servo loop does not swallow it."""


class RunHalted(FineposeError, RuntimeError):
    """A policy stopped the run (robot error with ``on_robot_error="stop"``, lost tracking with
    ``on_lost_tracking="stop"``, a robot that is not where the plan is)."""


# The default stated stability of the camera stand against the gauge volume (RunConfig's drift prior,
# an RMS rate; GUM Type B): thermal expansion of a 1 m aluminium stand (23 µm/m/K) in a hall whose
# temperature changes at 0.1 K/h (a climate-controlled hall, ±0.5 K about its set point over a
# shift) gives 2.3 µm/h; a tilt from the two sides of the stand (0.5 m apart) warming at rates 0.02
# K/h apart, 23e-6 × 1 m × 0.02 K/h / 0.5 m = 0.92 µrad/h = 5.3e-5 °/h. Not the twin's drift (5.4 µm/h,
# 0.001 °/h: faster than this, docs/run.md measures what that costs before the first check).
STAND_DRIFT_UM_PER_H = round(23e-6 * 1.0 * 0.1 * 1e6, 12)
STAND_DRIFT_DEG_PER_H = round(float(np.degrees(23e-6 * 1.0 * 0.02 / 0.5)), 12)


@dataclass(frozen=True)
class RunConfig:
    """Settings of a run (units in the names). Stored in the journal; a resumed run uses them.

    Attributes
    ----------
    count_s : float
        Instrument measurement time per point, s.
    hold_samples : int
        Pose measurements during the count (plus one at its start and one after it).
    hold_frames : int
        Camera frames per hold sample.
    hold_tolerance_um, hold_tolerance_deg : float
        Largest drift of the measurement point / orientation from the start of the hold.
    tolerance_um, tolerance_deg : float
        Positioning tolerance of the servo (seed 000: 50 µm, 0.05°).
    max_attempts : int
        Positioning attempts per point (re-positions after a non-converged servo or a rejected hold).
    on_lost_tracking : {"skip", "stop"}
    on_robot_error : {"stop", "skip"}
    instrument_retries : int
        Extra tries of a failed instrument measurement (the sample stays in place).
    lost_tracking_frames : int
        Frames of the re-measurement after lost tracking.
    recheck_points : int
        Re-check the gauge volume after this many measured points (0: never).
    recheck_minutes : float
        ... or after this much world time since the last check (0: never).
    locate_tolerance_deg : float
        How far (largest joint difference) the robot may be from the planned tour to be moved
        along it, and the planned joints from the calibrated IK of the planned pose.
    arm_sigma_um, arm_sigma_deg : float
        The arm's repeatability after the accepting measurement (σ per axis), in the per-point
        uncertainty budget; 0 in the twin (the arm holds still), the robot's datasheet on hardware.
    rig_drift_um_per_h, rig_drift_deg_per_h : float
        The camera stand's drift rate as far as known beforehand (its stated stability, RMS): the
        prior ``v ~ N(0, rate²/3 I)`` of the drift rate the budget estimates from the gauge re-checks
        (:meth:`_Run.drift_rate`), and before the first check the whole drift term (GUM Type B);
        0: no prior (the re-checks alone, nothing before them). Default: :data:`STAND_DRIFT_UM_PER_H`,
        :data:`STAND_DRIFT_DEG_PER_H` (a 1 m aluminium stand in a hall whose temperature changes
        0.1 K/h; docs/run.md) — state your stand's own.
    accept_on_bound95 : bool
        Uncertainty gate before the count: a point whose 95 % bound on the error (full budget) is
        beyond the tolerance is servoed again to the tolerance less its U95 (once per point).
    """

    count_s: float = 60.0
    hold_samples: int = 2
    hold_frames: int = 2
    hold_tolerance_um: float = 25.0
    hold_tolerance_deg: float = 0.025
    tolerance_um: float = 50.0
    tolerance_deg: float = 0.05
    max_attempts: int = 3
    on_lost_tracking: str = "skip"
    on_robot_error: str = "stop"
    instrument_retries: int = 2
    lost_tracking_frames: int = 16
    recheck_points: int = 10
    recheck_minutes: float = 30.0
    locate_tolerance_deg: float = 2.0
    arm_sigma_um: float = 0.0
    arm_sigma_deg: float = 0.0
    accept_on_bound95: bool = True
    rig_drift_um_per_h: float = STAND_DRIFT_UM_PER_H
    rig_drift_deg_per_h: float = STAND_DRIFT_DEG_PER_H

    def __post_init__(self):
        choose("on_lost_tracking policy", self.on_lost_tracking, ("skip", "stop"))
        choose("on_robot_error policy", self.on_robot_error, ("stop", "skip"))
        for name in ("count_s", "recheck_minutes", "arm_sigma_um", "arm_sigma_deg", "rig_drift_um_per_h",
                     "rig_drift_deg_per_h"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"RunConfig.{name} must be a non-negative number, got {v!r}")
        for name in ("hold_tolerance_um", "hold_tolerance_deg", "tolerance_um", "tolerance_deg", "locate_tolerance_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"RunConfig.{name} must be a positive number, got {v!r}")
        if self.max_attempts < 1 or self.instrument_retries < 0 or self.hold_samples < 0 or self.hold_frames < 1:
            raise InputError("RunConfig: max_attempts >= 1, instrument_retries >= 0, hold_samples >= 0 and "
                             "hold_frames >= 1 are required")
        if self.lost_tracking_frames < 1 or self.recheck_points < 0:
            raise InputError("RunConfig: lost_tracking_frames >= 1 and recheck_points >= 0 are required")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise InputError(f"run configuration: unknown key(s) {', '.join(sorted(unknown))}")
        return cls(**d)

    def servo(self, frames: int = 1) -> ServoConfig:
        return ServoConfig(tolerance_pos=self.tolerance_um * 1e-6, tolerance_ang=float(np.radians(self.tolerance_deg)),
                           frames=frames, max_frames=max(8, frames))


@dataclass
class RunOutcome:
    """How :func:`execute` ended: ``state`` is ``"completed"``, ``"stopped"`` (Ctrl-C) or ``"halted"``."""

    state: str
    message: str
    counts: dict


class JournaledRobot:
    """A robot whose every command is journaled (committed) before it is sent.

    Forwards everything else to the wrapped robot. Before a new command it checks the stop flag
    and raises :class:`StopRequested`, so a stop takes effect after the current motion.
    """

    def __init__(self, robot, journal: Journal, *, stop: threading.Event | None = None, on_moved=None):
        self._robot, self._journal, self._stop, self._on_moved = robot, journal, stop, on_moved
        self.context = {"point": None, "attempt": None, "phase": "setup"}
        # If set (the servo's ServoConfig): a joint move to q is expected to be followed by one to
        # the target of the servo's backlash approach (finepose.servo.loop.approach_target; a
        # correction's when ``correcting``), and both are journaled in one commit before the first.
        self.approach: ServoConfig | None = None
        self.correcting = False
        self._queued: list = []  # (command id, joints) journaled as a sequence, not yet sent
        # A journal failure or a stop request raised inside a move: the servo loop turns any
        # exception of a move into a status, so the run re-raises it from here (see fatal()).
        self.fatal: BaseException | None = None

    def raise_fatal(self) -> None:
        """Re-raise a journal failure or stop request that a caller (the servo loop) swallowed."""
        exc, self.fatal = self.fatal, None
        if exc is not None:
            raise exc

    def __getattr__(self, name):
        return getattr(self._robot, name)

    @property
    def arm(self):
        return self._robot.arm

    def joints(self):
        return self._robot.joints()

    def pose(self):
        return self._robot.pose()

    def _cancel_queued(self):
        for cid, _ in self._queued:
            self._journal.command_done(cid, "cancelled", None)
        self._queued = []

    def expect_route(self, qs, then=(), then_phase=None) -> None:
        """Journal the joint moves of a route, and the moves ``then`` expected right after it (phase
        ``then_phase``), in one commit before the first of them is sent."""
        if self._stop is not None and self._stop.is_set():
            raise StopRequested("stop requested")
        self._cancel_queued()
        qs = [np.asarray(q, dtype=float) for q in list(qs) + list(then)]
        if qs:
            ctx = dict(self.context)
            n_then = len(list(then))
            ctx["phase"] = [ctx["phase"]] * (len(qs) - n_then) + [then_phase or ctx["phase"]] * n_then
            ids = self._journal.commands_sent("move_joints", [{"joints_deg": np.degrees(q)} for q in qs], **ctx)
            self._queued = list(zip(ids, qs))

    def _finish(self, cid, call):
        try:
            out = call()
        except FineposeError as exc:
            self._journal.command_done(cid, "failed", {"error": str(exc)})
            self._cancel_queued()
            raise
        if self._on_moved is not None:
            self._on_moved()
        self._journal.command_done(cid, "done", {"joints_deg": np.degrees(out)})
        return out

    def move_joints(self, q):
        try:
            return self._move_joints(q)
        except (JournalError, StopRequested) as exc:
            self.fatal = exc
            raise

    def _move_joints(self, q):
        if self._stop is not None and self._stop.is_set():
            self._cancel_queued()
            raise StopRequested("stop requested")
        q = np.asarray(q, dtype=float)
        if self._queued and q.shape == (6,) and np.all(np.isfinite(q)) and np.max(np.abs(self._queued[0][1] - q)) <= 1e-9:
            cid, _ = self._queued.pop(0)  # journaled with its sequence already
        else:
            self._cancel_queued()
            seq = [q]
            if self.approach is not None and q.shape == (6,) and np.all(np.isfinite(q)):
                seq.append(approach_target(self._robot.joints(), q, self.approach, correction=self.correcting))
            ids = self._journal.commands_sent("move_joints", [{"joints_deg": np.degrees(x)} for x in seq],
                                              **self.context)
            cid = ids[0]
            self._queued = list(zip(ids[1:], seq[1:]))
        return self._finish(cid, lambda: self._robot.move_joints(q))

    def move_pose(self, T_base_flange, *, near=None):
        try:
            return self._move_pose(T_base_flange, near=near)
        except (JournalError, StopRequested) as exc:
            self.fatal = exc
            raise

    def _move_pose(self, T_base_flange, *, near=None):
        if self._stop is not None and self._stop.is_set():
            self._cancel_queued()
            raise StopRequested("stop requested")
        self._cancel_queued()
        T = np.array(T_base_flange, dtype=float)
        Tm = T.copy()
        Tm[:3, 3] *= 1e3
        cid = self._journal.command_sent("move_pose", {"T_base_flange_mm": Tm}, **self.context)
        return self._finish(cid, lambda: self._robot.move_pose(T, near=near))


def _mm(T) -> np.ndarray:
    T = np.array(T, dtype=float)
    T[:3, 3] *= 1e3
    return T


def _from_mm(L) -> np.ndarray:
    T = np.array(L, dtype=float)
    T[:3, 3] *= 1e-3
    return T


def _pose_stats(T, C, T_des, p):
    """Error of the point ``p`` (sample frame) and orientation against ``T_des``, and the k=1
    standard deviations (largest axis) from the pose covariance (δθ, δt) of PoseMeasurement."""
    p_meas = apply(T, p)
    e_pos = float(np.linalg.norm(p_meas - apply(T_des, p)))
    e_ang = float(rotation_angle_between(T, T_des))
    C = np.asarray(C, dtype=float)
    J = np.hstack([-skew(p_meas - T[:3, 3]), np.eye(3)])
    s_pos = float(np.sqrt(max(np.linalg.eigvalsh(J @ C @ J.T)[-1], 0.0)))
    s_ang = float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3])[-1], 0.0)))
    return e_pos, e_ang, s_pos, s_ang


class _Tour:
    """The planned tour as a chain of joint configurations: start, then per planned point (in
    plan order) its transition waypoints and its planned joints. A pair without a planned
    transition is travelled by one joint move (a plan without transitions)."""

    def __init__(self, plan, q_start):
        self.nodes, self.labels, self.point_node = [np.asarray(q_start, float)], ["start"], {}
        prev = None
        on_chain = set(plan.chain()) if plan.transitions else None
        for p in plan.sequence():
            if p.joints is None or p.status != "ok" or p.T_rig_sample is None:
                continue
            if on_chain is not None and p.index not in on_chain:
                continue  # the plan has transitions but none into this point: not travelled
            t = plan.transition(prev, p.index)
            if t is None and not p.enabled:
                continue  # a disabled point the plan's transitions go around
            # (a disabled point the transitions pass through stays on the tour: it is travelled, not measured)
            if t is not None:
                for k, w in enumerate(t.waypoints):
                    self.nodes.append(np.asarray(w, float))
                    self.labels.append(f"waypoint {k + 1} into point {p.index}")
            self.nodes.append(np.asarray(p.joints, float))
            self.labels.append(f"point {p.index}")
            self.point_node[p.index] = len(self.nodes) - 1
            prev = p.index

    def locate(self, q, *, hint: float | None = None, tolerance: float = np.radians(2.0)):
        """Where on the tour the joints ``q`` are: (position, distance rad), the position a float node
        index (``i + t`` on the segment from node ``i`` to ``i + 1``).

        Several places can be within ``tolerance`` (two measurement points 0.5 mm apart at the same
        orientation have nearly the same joints); then the one nearest along the tour to ``hint`` (the
        node the run is heading for) is taken. Without a place within the tolerance, the nearest
        place is returned (the caller refuses to move)."""
        q = np.asarray(q, float)
        places = [(float(i), float(np.max(np.abs(q - n)))) for i, n in enumerate(self.nodes)]
        for i in range(len(self.nodes) - 1):
            a, b = self.nodes[i], self.nodes[i + 1]
            ab = b - a
            L2 = float(ab @ ab)
            if L2 < 1e-18:
                continue
            t = float(np.clip((q - a) @ ab / L2, 0.0, 1.0))
            if 0.0 < t < 1.0:
                places.append((i + t, float(np.max(np.abs(q - (a + t * ab))))))
        near = [pl for pl in places if pl[1] <= tolerance]
        if not near:
            return min(places, key=lambda pl: pl[1])
        if hint is None:
            # a node wins unless a segment is clearly nearer (0.11°)
            best = min(near, key=lambda pl: pl[1])
            nodes = [pl for pl in near if pl[0] == int(pl[0]) and pl[1] <= best[1] + 2e-3]
            return min(nodes, key=lambda pl: pl[1]) if nodes else best
        return min(near, key=lambda pl: (abs(pl[0] - hint), pl[1]))

    def route(self, pos: float, target: int) -> list[int]:
        """Node indices to visit from tour position ``pos`` to node ``target`` (inclusive)."""
        if abs(pos - round(pos)) < 1e-9:
            i = int(round(pos))
            if i == target:
                return [target]
            step = 1 if target > i else -1
            return list(range(i + step, target + step, step))
        lo, hi = int(np.floor(pos)), int(np.ceil(pos))
        if target >= hi:
            return list(range(hi, target + 1))
        return list(range(lo, target - 1, -1))


def execute(journal: Journal, plan, world, instrument, config: RunConfig, *, resumed: bool = False,
            stop: threading.Event | None = None, progress=None, argv=None) -> RunOutcome:
    """Run (or continue) ``plan`` in ``world`` with ``instrument``, journaling everything.

    The journal must already hold the inputs and the points (:func:`finepose.run.start_run`
    does that). Returns how the run ended; raises :class:`JournalError` if the journal cannot be
    written (nothing moves after that) and lets ``KeyboardInterrupt`` through after recording it.
    """
    stop = stop or threading.Event()
    journal.world_time = world.now
    journal.begin_session(argv)
    if resumed:
        journal.recover()
    raw_robot = world.robot
    robot = JournaledRobot(raw_robot, journal, stop=stop, on_moved=world.save_state)
    world.install_robot(robot)
    run = _Run(journal, plan, world, instrument, config, robot, stop, progress, resumed)
    try:
        return run.go()
    except StopRequested:
        msg = f"stopped; the robot is at rest and the journal is consistent; continue with: finepose run --resume {journal.path}"
        if hasattr(run, "drift_obs"):  # set up: the results so far with every check so far
            run.revise_results()
        journal.end_session("stopped", msg)
        return RunOutcome("stopped", msg, _counts(journal))
    except RunHalted as exc:
        msg = f"{exc}; continue with: finepose run --resume {journal.path}"
        journal.event("halt", message=str(exc))
        if hasattr(run, "drift_obs"):
            run.revise_results()
        journal.end_session("halted", msg)
        return RunOutcome("halted", msg, _counts(journal))
    except KeyboardInterrupt:
        try:
            with journal._txn("record the interruption") as c:
                c.execute("UPDATE commands SET state = 'interrupted' WHERE state = 'sent' AND session = ?",
                          (journal.session,))
                c.execute("UPDATE instrument SET state = 'partial' WHERE state = 'running' AND session = ?",
                          (journal.session,))
            journal.end_session("interrupted", "stopped at once (second Ctrl-C)")
        except JournalError:
            pass
        raise
    finally:
        world.install_robot(raw_robot)


def _counts(journal) -> dict:
    out = {s: 0 for s in ("pending", "done", "skipped", "failed")}
    for p in journal.points():
        out[p["status"]] += 1
    return out


class _Run:
    def __init__(self, journal, plan, world, instrument, cfg, robot, stop, progress, resumed):
        self.j, self.plan, self.w, self.instr, self.cfg = journal, plan, world, instrument, cfg
        self.robot, self.stop, self.progress, self.resumed = robot, stop, progress, resumed
        self.models: list = []  # (planned joints of the first point, LocalErrorModel), see model_for
        self.T_inst_plan = transform_from(np.eye(3), world.gauge_inst - plan.gauge_centre)

    # ------------------------------------------------------------------ helpers
    def phase(self, phase, point=None, attempt=None):
        self.robot.context = {"point": point, "attempt": attempt, "phase": phase}

    def measure(self, frames, *, phase, point=None, attempt=None):
        """A journaled pose measurement (the event is committed before anything moves)."""
        try:
            m = self.w.measure(frames)
        except TrackingError as exc:
            self.j.event("pose", point=point, attempt=attempt, phase=phase, frames=frames, error=str(exc))
            raise
        self.j.event("pose", point=point, attempt=attempt, phase=phase, T_rig_sample_mm=_mm(m.T_rig_sample),
                     covariance=m.covariance, n_markers=int(m.n_markers), marker_ids=self.w_marker_ids(),
                     frames=int(m.frames), stamps=_stamps(m))
        return m

    def w_marker_ids(self):
        """The reference markers (IDs: rows of the sample's marker table) the world's last pose
        measurement used, in any of its frames, or None if the world does not say."""
        ids = getattr(self.w, "last_marker_ids", None)
        return None if ids is None else [int(i) for i in ids]

    def targets(self, pp):
        """Desired pose in the tracker frame, in the instrument frame, and the measurement point."""
        T_inst = self.T_inst_plan @ pp.T_rig_sample
        p_target = apply(invert(pp.T_rig_sample), self.plan.gauge_centre)
        return self.w.T_trk_inst @ T_inst, T_inst, p_target

    # ------------------------------------------------------------------ set-up
    def setup(self):
        cal = self.j.input("calibration")
        if cal is None:
            self.phase("calibration")
            self.j.event("calibration_start")
            cal = self.w.calibrate()
            self.j.set_input("calibration", cal)
            self.j.event("calibration_done", home_joints_deg=cal["home_joints_deg"])
        else:
            self.w.restore_calibration(cal)
        # gauge-check baselines: the calibration's reference, then the journaled checks (see recheck)
        T0 = self.w.T_trk_inst
        done = self.j.events("calibration_done")
        t_cal = done[-1]["world"] if done and done[-1]["world"] is not None else self.w.now()
        # the reference measurements the transform in force rests on (budget): key -> measurement
        # (None: not known), when it was taken, and the transform's error as their signed sum
        cal_ref = self.w.calibration_reference() if hasattr(self.w, "calibration_reference") else None
        self.ref_records, self.ref_times, self.chain = {"g": cal_ref}, {"g": t_cal}, {"g": 1.0}
        self.baselines = [{"R": np.asarray(cal["R_inst_sample_reference"], float), "T_ref": T0, "T_at": T0,
                           "t": t_cal, "key": "g", "chain": {"g": 1.0}}]
        # (Δt s, shift (6,) rotation vector and gauge-centre shift, its noise (6, 6), the shift as the
        # signed sum of the references' errors: {key: coefficient})
        self.drift_obs: list = []
        self.drift_cross: dict = {}  # (i, j), i < j: the cross-covariance (6, 6) of two observations' noise
        refs = self.j.events("gauge_check")
        for e in refs:
            d = e["data"]
            self._use_reference(np.asarray(d["R_inst_sample"], float), _from_mm(d["T_ref_mm"]),
                                e["world"] if e["world"] is not None else t_cal, d.get("measurement"))
        self.last_check_world = refs[-1]["world"] if refs else None
        if self.last_check_world is None:
            self.last_check_world = t_cal
        self.since_check = sum(1 for e in self.j.events() if e["kind"] == "point_done"
                               and (not refs or e["seq"] > refs[-1]["seq"]))
        self.tour = _Tour(self.plan, np.radians(cal["home_joints_deg"]))
        self._replay_model()

    MODEL_SHARE_DEG = 3.0

    def model_for(self, pp) -> LocalErrorModel:
        """The servo's learned error model for a point: shared with earlier points whose planned
        joints are all within :attr:`MODEL_SHARE_DEG` of the first point that started it, a new one
        otherwise. The arm's error is a function of its joint configuration; the model
        (``finepose.servo.error_model``) is local in the target's *position* only, and every point of
        a plan sits at the gauge centre, so points reached in other configurations (another strain
        direction, another IK branch) must not average each other's arm errors."""
        q = np.asarray(pp.joints, dtype=float)
        best, best_d = None, np.radians(self.MODEL_SHARE_DEG)
        for q0, m in self.models:
            d = float(np.max(np.abs(q - q0)))
            if d <= best_d:
                best, best_d = m, d
        if best is None:
            best = LocalErrorModel()
            self.models.append((q, best))
        return best

    def _replay_model(self):
        """Rebuild the servo's learned error models from the journaled servo runs (resume)."""
        X, Y = self.w.T_flange_sample, self.w.T_base_rig
        steps = [(e["point"], e["data"], [e["data"]]) for e in self.j.events("servo_step")[-2000:]]
        if not steps:  # a journal of an earlier version: the steps are inside the servo events
            steps = [(e["point"], e["data"], e["data"].get("records", [])) for e in self.j.events("servo")[-200:]]
        for point, d, records in steps:
            try:
                model = self.model_for(self.plan.point(point))
            except KeyError:
                continue
            p = np.asarray(d["p_target_sample_mm"], float) * 1e-3
            for r in records:
                if r.get("measured_mm") is None:
                    continue
                A = LocalErrorModel.expected_pose(Y, _from_mm(r["command_mm"]), X)
                model.observe(A, _from_mm(r["measured_mm"]), p)

    # ------------------------------------------------------------------ main loop
    def go(self) -> RunOutcome:
        self.setup()
        if self.resumed:
            self.locate_robot()
        total = sum(1 for _ in self.plan.points)
        for pp in self.plan.sequence():
            row = self.j.point_row(pp.index)
            if row["status"] != "pending":
                continue
            if not pp.runnable:
                why = "disabled in the plan" if not pp.enabled else f"plan: {pp.status}" + (
                    f" ({pp.reason})" if pp.reason else "")
                self.j.finish_point(pp.index, "skipped", reason=why)
                continue
            if pp.index not in self.tour.point_node:
                self.j.finish_point(pp.index, "skipped", reason="the plan has no transition into this point")
                continue
            if self.stop.is_set():
                raise StopRequested()
            self.point(pp)
            if self.progress is not None:
                c = _counts(self.j)
                self.progress(total - c["pending"], total)
        self.revise_results()
        self.j.end_session("completed", "all points recorded")
        return RunOutcome("completed", "all points recorded", _counts(self.j))

    def locate_robot(self):
        """Resume: read the joints, measure the pose, and say where on the tour the robot is."""
        q = self.robot.joints()
        ahead = [self.tour.point_node[p["index"]] for p in self.j.points()
                 if p["status"] == "pending" and p["index"] in self.tour.point_node]
        pos, d = self.tour.locate(q, hint=min(ahead) if ahead else None,
                                  tolerance=np.radians(self.cfg.locate_tolerance_deg))
        try:
            m = self.measure(self.cfg.hold_frames, phase="resume")
            measured = {"T_rig_sample_mm": _mm(m.T_rig_sample), "n_markers": int(m.n_markers)}
        except TrackingError as exc:
            measured = {"error": str(exc)}
        label = self.tour.labels[int(round(pos))] if abs(pos - round(pos)) < 1e-9 else (
            f"between {self.tour.labels[int(np.floor(pos))]} and {self.tour.labels[int(np.ceil(pos))]}")
        self.j.event("resume_locate", joints_deg=np.degrees(q), tour_position=pos, distance_deg=np.degrees(d),
                     nearest=label, **measured)

    def servo_first_moves(self, pp, T_des, p_target, scfg, q_end) -> list:
        """The servo's first two joint moves at ``pp`` (backlash approach, then the model's first
        command), as :func:`finepose.servo.servo_to` will compute them from the planned joints
        ``q_end``: nothing is measured between the end of the transition and them, so they are
        journaled in the route's commit (one fsync for the whole motion). A wrong guess costs
        nothing but a commit: the journaled moves are marked ``cancelled`` and the real ones are
        journaled before they are sent."""
        if scfg.approach_joint is None:
            return []
        try:
            T_fs, T_br = self.w.T_flange_sample, self.w.T_base_rig
            if scfg.controller == "finepose":
                T = T_br @ self.model_for(pp).expected_pose_for(T_des, p_target) @ invert(T_fs)
            else:
                T = initial_command(T_br, T_des, T_fs)
            q = np.asarray(self.robot.arm.inverse_nearest(T, q_end), dtype=float)
        except Exception:
            return []
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            return []
        return [q - scfg.approach_joint, q]

    def move_to_point(self, pp, attempt, then=None):
        """Travel the planned tour from where the robot is to ``pp``'s planned joints; ``then(q_end)``
        may name the moves expected right after it (journaled in the same commit, see
        :meth:`servo_first_moves`)."""
        q = self.robot.joints()
        tol = np.radians(self.cfg.locate_tolerance_deg)
        target = self.tour.point_node[pp.index]
        pos, d = self.tour.locate(q, hint=target, tolerance=tol)
        if d > tol:
            nearest = self.tour.labels[int(round(pos))] if abs(pos - round(pos)) < 1e-9 else self.tour.labels[int(np.floor(pos))]
            raise RunHalted(f"the robot is at joints {np.round(np.degrees(q), 2).tolist()} deg, "
                            f"{np.degrees(d):.2f} deg from the nearest planned configuration ({nearest}); "
                            "move it back near a planned pose")
        route = self.tour.route(pos, target)
        self.j.event("transition", point=pp.index, attempt=attempt, from_position=pos,
                     nodes=[self.tour.labels[i] for i in route])
        self.phase("transition", pp.index, attempt)
        moves, q_prev = [], q
        for i in route:
            moves += _densify(self.robot.arm, q_prev, self.tour.nodes[i])
            q_prev = self.tour.nodes[i]
        self.robot.expect_route(moves, then(moves[-1]) if then is not None and moves else [], "servo")
        for qm in moves:
            self.robot.move_joints(qm)

    def point(self, pp):
        cfg = self.cfg
        idx = pp.index
        lost_before = False
        frames = 1
        last_reason = ""
        t_split = {"motion": 0.0, "servo": 0.0, "tracking": 0.0, "measurement": 0.0}
        # attempts that ended in a positioning failure (an attempt cut short by a kill or a stop
        # does not count against max_attempts)
        failed = len(self.j.events("attempt_failed", point=idx))
        # (m, rad): the servo tolerance after the uncertainty gate (hold), also after a resume
        gates = self.j.events("uncertainty_gate", point=idx)
        tightened = None if not gates else (gates[-1]["data"]["tolerance_um"] * 1e-6,
                                            float(np.radians(gates[-1]["data"]["tolerance_deg"])))
        self._tighten = None
        while True:
            if failed >= cfg.max_attempts:
                self.j.finish_point(idx, "failed", reason=f"{last_reason or 'not positioned'} "
                                    f"(after {failed} failed attempts)")
                return
            attempt = self.j.begin_attempt(idx)
            T_des, T_inst, p_target = self.targets(pp)
            t0 = self.w.now()
            scfg = cfg.servo(frames)
            if tightened is not None:  # the uncertainty gate asked for a tighter servo goal (see hold)
                scfg = replace(scfg, tolerance_pos=tightened[0], tolerance_ang=tightened[1])
            try:
                self.move_to_point(pp, attempt, then=lambda q_end: self.servo_first_moves(pp, T_des, p_target, scfg,
                                                                                          q_end))
                # the planned joints must agree with the calibrated IK of the planned pose
                T0 = initial_command(self.w.T_base_rig, T_des, self.w.T_flange_sample)
                q0 = self.robot.arm.inverse_nearest(T0, self.robot.joints())
                dq = float(np.max(np.abs(q0 - pp.joints))) if np.all(np.isfinite(q0)) else np.inf
                if dq > np.radians(cfg.locate_tolerance_deg):
                    raise SafetyError(f"point {idx}: the planned joints are {np.degrees(dq):.2f} deg from the "
                                      "calibrated inverse kinematics of the planned pose (is the plan for this set-up?)")
            except FineposeError as exc:
                if isinstance(exc, (RunHalted, JournalError)):
                    raise
                self.j.event("error", point=idx, attempt=attempt, phase="transition", message=str(exc))
                if self.robot_policy(idx, f"robot: {exc}"):
                    return
                continue
            t1 = self.w.now()
            t_split["motion"] += t1 - t0
            # servo into the gauge volume
            self.phase("servo", idx, attempt)
            self.robot.approach = scfg if scfg.approach_joint is not None else None
            self.robot.correcting = False
            self.robot.fatal = None

            def on_step(rec):
                self.robot.correcting = rec.decision.startswith("correct")  # the next move is a correction
                # every step and its decision, queued for the commit of the move it decides (or of
                # the next physical action): on disk before anything acts on it
                d = _record(rec)
                d["step_kind"] = d.pop("kind")  # "initial", "correction", "restart", "remeasure"
                self.j.event("servo_step", point=idx, attempt=attempt, p_target_sample_mm=p_target * 1e3,
                             marker_ids=self.w_marker_ids() if rec.measured is not None else None, **d)

            try:
                res = servo_to(self.robot, lambda f: self.measure(f, phase="servo", point=idx, attempt=attempt), T_des,
                               T_base_rig=self.w.T_base_rig, T_flange_sample=self.w.T_flange_sample,
                               p_target_sample=p_target, config=scfg, error_model=self.model_for(pp),
                               on_step=on_step)
            finally:
                self.robot.approach = None
                self.robot._cancel_queued()
            self.robot.raise_fatal()  # a journal failure or a stop inside a servo move
            t2 = self.w.now()
            t_split["servo"] += t2 - t1
            self.j.event("servo", point=idx, attempt=attempt, status=res.status, steps=int(res.steps),
                         restarts=int(res.restarts), message=res.message, p_target_sample_mm=p_target * 1e3,
                         n_records=len(res.records))
            if res.status != "converged":
                last_reason = f"servo: {res.status}" + (f" ({res.message})" if res.message else "")
                if "tracking" in res.status:
                    if not lost_before:
                        lost_before = True
                        try:
                            self.measure(cfg.lost_tracking_frames, phase="remeasure", point=idx, attempt=attempt)
                            frames = 4  # tracking came back with more frames: servo with more
                            continue
                        except TrackingError as exc:
                            last_reason = f"lost tracking: {exc}"
                    if cfg.on_lost_tracking == "stop":
                        raise RunHalted(f"point {idx}: {last_reason} (policy: stop)")
                    self.j.finish_point(idx, "skipped", reason=last_reason, attempt=attempt)
                    return
                if res.status in ("unreachable", "unsafe_correction", "robot_refused", "robot_error", "camera_error"):
                    if self.robot_policy(idx, last_reason):
                        return
                failed += 1
                self.j.event("attempt_failed", point=idx, attempt=attempt, reason=last_reason)
                continue
            outcome = self.hold(pp, attempt, res, T_des, T_inst, p_target, t_split, gate=tightened is None)
            if outcome is None:
                return
            if self._tighten is not None:
                tightened, self._tighten = self._tighten, None
            last_reason = outcome
            failed += 1
            self.j.event("attempt_failed", point=idx, attempt=attempt, reason=last_reason)

    def robot_policy(self, idx, reason) -> bool:
        """Robot refusal/error: stop the run (default) or skip the point (returns True)."""
        if self.cfg.on_robot_error == "stop":
            raise RunHalted(f"point {idx}: {reason} (policy: stop)")
        self.j.finish_point(idx, "skipped", reason=reason)
        return True

    def uncertainty_gate(self, sample, T_des, p_target):
        """Before the count: is the point within the tolerance with 95 % confidence by the full
        budget (``bound95``), not only by the measured error? Returns None if so (or if the gate is
        off), else ``(reason, (tolerance m, tolerance rad))``: the servo goal that would make it so,
        the tolerance less the U95 radius (at least a quarter of the tolerance)."""
        cfg = self.cfg
        if not cfg.accept_on_bound95:
            return None
        b = self.budget([sample], T_des, p_target)
        tol_um, tol_deg = cfg.tolerance_um, cfg.tolerance_deg
        # bound95 <= |estimate| + U95 <= |estimate| + 2.7955 σ_max (the 95 % radius of three axes as
        # large as the largest): most points pass on that without the (slower) exact radii
        quick = [np.linalg.norm(e) + 2.7955 * np.sqrt(max(np.linalg.eigvalsh(S)[-1], 0.0))
                 for e, S in ((b.position_estimate, b.position_covariance), (b.angle_estimate, b.angle_covariance))]
        if quick[0] * 1e6 <= tol_um and np.degrees(quick[1]) <= tol_deg:
            return None
        u = b.to_dict()
        if u["position_bound95_um"] <= tol_um and u["angle_bound95_deg"] <= tol_deg:
            return None
        new = (max(tol_um - u["position_U95_um"], 0.25 * tol_um), max(tol_deg - u["angle_U95_deg"], 0.25 * tol_deg))
        why = (f"95 % bound {u['position_bound95_um']:.1f} um / {u['angle_bound95_deg']:.4f} deg beyond the tolerance "
               f"(measured {np.linalg.norm(u['position_estimate_um']):.1f} um, U95 {u['position_U95_um']:.1f} um): "
               f"servo again to {new[0]:.1f} um / {new[1]:.4f} deg")
        return why, (new[0] * 1e-6, float(np.radians(new[1])))

    def hold(self, pp, attempt, res, T_des, T_inst, p_target, t_split, gate=True):
        """Hold while the instrument measures; returns None when the point is finished, or the
        reason for re-positioning (with :attr:`_tighten` set when the uncertainty gate asks for a
        tighter servo goal)."""
        cfg, idx = self.cfg, pp.index
        for trial in range(cfg.instrument_retries + 1):
            t0 = self.w.now()
            try:
                samples = [self.measure(cfg.hold_frames, phase="hold_start", point=idx, attempt=attempt)]
            except TrackingError as exc:
                return f"lost tracking at the start of the hold: {exc}"
            if gate and trial == 0:
                g = self.uncertainty_gate(samples[0], T_des, p_target)
                if g is not None:
                    self.j.event("uncertainty_gate", point=idx, attempt=attempt, reason=g[0],
                                 tolerance_um=g[1][0] * 1e6, tolerance_deg=float(np.degrees(g[1][1])))
                    self._tighten = g[1]
                    return f"uncertainty gate: {g[0]}"
            twin = hasattr(self.w, "true_error_vectors")
            truth = [self.w.true_error_vectors(T_inst, p_target)] if twin else []
            markers = [self.w_marker_ids()]
            mid = f"p{idx}-a{attempt}-t{trial + 1}-s{self.j.session}"
            e0 = _pose_stats(samples[0].T_rig_sample, samples[0].covariance, T_des, p_target)
            info = {"index": idx, "attempt": attempt, "T_rig_sample_mm": _mm(pp.T_rig_sample),
                    "position_error_um": e0[0] * 1e6, "angle_error_deg": float(np.degrees(e0[1])),
                    "path_length_mm": pp.path_length_mm, **{k: v for k, v in pp.extra.items()}}
            self.j.instrument_started(mid, point=idx, attempt=attempt, duration_s=cfg.count_s)
            self.instr.start(info, cfg.count_s, mid)
            slice_s = cfg.count_s / (cfg.hold_samples + 1) if cfg.hold_samples else max(cfg.count_s, 1e-3)
            while True:
                done = self.instr.wait(slice_s)
                if self.stop.is_set():
                    self.instr.abort()
                    self.j.instrument_ended(mid, "partial", {"reason": "stop requested"})
                    raise StopRequested()
                if done:
                    break
                try:
                    samples.append(self.measure(cfg.hold_frames, phase="hold", point=idx, attempt=attempt))
                    markers.append(self.w_marker_ids())
                    if truth:
                        truth.append(self.w.true_error_vectors(T_inst, p_target))
                except TrackingError:
                    pass
            r = self.instr.result()
            try:
                samples.append(self.measure(cfg.hold_frames, phase="hold_end", point=idx, attempt=attempt))
                markers.append(self.w_marker_ids())
                if truth:
                    truth.append(self.w.true_error_vectors(T_inst, p_target))
            except TrackingError as exc:
                self.j.instrument_ended(mid, "rejected", {"reason": f"lost tracking after the hold: {exc}"})
                return f"lost tracking after the hold: {exc}"
            t_split["measurement"] += self.w.now() - t0
            if r.status != "complete":
                self.j.instrument_ended(mid, "failed", {"message": r.message, **r.data})
                self.j.event("error", point=idx, attempt=attempt, phase="instrument", message=r.message, trial=trial + 1)
                continue
            # hold drift and the positioning tolerance during the hold
            P = np.array([apply(m.T_rig_sample, p_target) for m in samples])
            drift_um = float(np.max(np.linalg.norm(P - P[0], axis=1))) * 1e6
            drift_deg = float(max(np.degrees(rotation_angle_between(m.T_rig_sample, samples[0].T_rig_sample))
                                  for m in samples))
            stats = [_pose_stats(m.T_rig_sample, m.covariance, T_des, p_target) for m in samples]
            worst_pos = max(s[0] for s in stats) * 1e6
            worst_ang = max(np.degrees(s[1]) for s in stats)
            # a drift counts when it is beyond the tolerance with confidence: the difference of two
            # samples has the standard deviation sqrt(σ0² + σi²) (largest axes, tracker covariance)
            k = cfg.servo().confidence_k
            s_pos = float(max(np.hypot(stats[0][2], s_[2]) for s_ in stats[1:])) * 1e6 if len(stats) > 1 else 0.0
            s_ang = float(np.degrees(max(np.hypot(stats[0][3], s_[3]) for s_ in stats[1:]))) if len(stats) > 1 else 0.0
            if drift_um - k * s_pos > cfg.hold_tolerance_um or drift_deg - k * s_ang > cfg.hold_tolerance_deg or \
                    worst_pos > cfg.tolerance_um or worst_ang > cfg.tolerance_deg:
                why = (f"hold drift {drift_um:.1f} um / {drift_deg:.4f} deg, worst error {worst_pos:.1f} um / "
                       f"{worst_ang:.4f} deg (tolerance {cfg.hold_tolerance_um:g} um / {cfg.hold_tolerance_deg:g} deg "
                       f"drift, {cfg.tolerance_um:g} um / {cfg.tolerance_deg:g} deg error)")
                self.j.instrument_ended(mid, "rejected", {"reason": why, **r.data})
                return why
            result = self.result(pp, attempt, res, samples, truth, T_des, p_target, drift_um, drift_deg, mid, r, t_split,
                                 markers)
            self.j.finish_point(idx, "done", result=result, measurement_id=mid, attempt=attempt)
            self.since_check += 1
            self.maybe_recheck(pp, attempt, T_inst, p_target)
            return None
        self.j.finish_point(idx, "failed", reason=f"instrument: {r.message} ({cfg.instrument_retries + 1} tries)",
                            attempt=attempt)
        return None

    def budget(self, samples, T_des, p_target):
        """The per-point uncertainty budget of a hold (:class:`~finepose.servo.uncertainty.TargetUncertainty`):
        the world's own (the twin: tracker random and systematic parts against the reference
        measurements the tracker-to-instrument transform in force rests on, :meth:`references`, and
        their alignments), or, for a world that gives none, the tracker's reported covariance of the
        hold mean; both with the arm's repeatability after acceptance (:class:`RunConfig`). The
        estimate is the measured error corrected by the predicted rig drift (:meth:`drift_correction`);
        the correction's error enters through the references' matrix weights (its estimate is a
        weighted sum of their errors) and the ``rig_drift`` share is what neither the checks nor the
        correction know (:meth:`drift_covariance`)."""
        return self.budget_of(self.hold_record(samples), T_des, p_target)

    def hold_record(self, samples) -> dict:
        """What the budget needs of a hold (:meth:`TwinWorld.hold_record`: its mean pose, the mean's
        image-noise covariance, the mean Jacobians); for a world that says nothing of it, the mean pose,
        the samples' mean covariance (not divided by their number: a hold's samples are not taken as
        independent) — the image-noise part where the world has a budget of its own, else the tracker's
        whole reported covariance, which then stands for everything — and their mean Jacobians."""
        if hasattr(self.w, "hold_record"):
            return self.w.hold_record(samples)
        T = np.stack([m.T_rig_sample for m in samples])

        def mean_of(name):
            v = [getattr(m, name, None) for m in samples]
            return None if any(x is None for x in v) else np.mean(v, axis=0)

        whole = not hasattr(self.w, "budget")
        C = [m.covariance if whole or getattr(m, "covariance_image", None) is None else m.covariance_image
             for m in samples]
        return {"T_meas": transform_from(chordal_mean(T[:, :3, :3]), T[:, :3, 3].mean(axis=0)),
                "random_cov": np.mean(C, axis=0), "systematic_jacobian": mean_of("calibration_jacobian"),
                "reference_jacobian": mean_of("reference_jacobian")}

    def budget_of(self, rec, T_des, p_target, *, dt=None, chain=None):
        """:meth:`budget` of a hold's record (:meth:`hold_record`) measured with the transform in force
        ``chain`` (default: the one now) at the reference age ``dt`` (s, default: now), with the drift
        estimate of every gauge check made so far (:meth:`revise_results`: also those made after it)."""
        from types import SimpleNamespace

        from ..servo.uncertainty import TargetUncertainty, target_budget

        arm = {"arm_sigma_m": self.cfg.arm_sigma_um * 1e-6, "arm_sigma_rad": float(np.radians(self.cfg.arm_sigma_deg))}
        dt = self.reference_age() if dt is None else float(dt)
        refs = self.references(corrected=True, dt=dt, chain=chain) if hasattr(self.w, "budget") else None
        if hasattr(self.w, "budget"):
            m = SimpleNamespace(T_rig_sample=rec["T_meas"], covariance=rec["random_cov"],
                                covariance_image=rec["random_cov"], calibration_jacobian=rec.get("systematic_jacobian"),
                                reference_jacobian=rec.get("reference_jacobian"))
            b = self.w.budget([m], T_des, p_target, **arm, **({} if refs is None else {"references": refs}))
        else:
            b = target_budget(rec["T_meas"], T_des, p_target, random_cov=rec["random_cov"], **arm)
        Sp, Sa = self.drift_covariance(exact=refs is not None, dt=dt)
        cp, ca = self.drift_correction(dt)
        return TargetUncertainty(b.position_estimate + cp, b.position_covariance + Sp, b.angle_estimate + ca,
                                 b.angle_covariance + Sa, {**b.parts, "position/rig_drift": Sp, "angle/rig_drift": Sa})

    def references(self, corrected: bool = False, *, dt=None, chain=None):
        """The transform in force as ``[(weight, reference measurement)]`` for the budget
        (``target_budget(references=)``), or None if one of them is not known (a journal of an
        earlier version: the calibration's measurement alone is used then). ``corrected``: with the
        drift correction's share, the weights ``W_k = w_k I + Δt G_k`` (6, 6) of every reference the
        transform or the drift estimate rests on (:meth:`drift_gains`); scalar weights if the drift
        is not estimated from the checks. ``chain``, ``dt``: of a point measured earlier (default: now)."""
        chain = self.chain if chain is None else chain
        gains = self.drift_gains() if corrected else {}
        keys = list(chain) + [k for k in gains if k not in chain]
        dt = self.reference_age(chain=chain) if dt is None else float(dt)
        out = []
        for k in keys:
            rec = self.ref_records.get(k)
            if rec is None:
                return None
            w = chain.get(k, 0.0)
            out.append((w * np.eye(6) + dt * gains[k], rec) if gains else (w, rec))
        return out

    def reference_age(self, t=None, *, chain=None) -> float:
        """Δt (s) over which the rig's drift is not corrected in the transform in force: its error is
        ``Σ w_k e_k`` over the references ``k`` taken at ``t_k`` (weights summing to 1), so a drift
        ``v t`` leaves ``v (t - Σ w_k t_k)`` at time ``t`` (a baseline at a new orientation corrects
        nothing: the drift before it stays in)."""
        t = self.w.now() if t is None else float(t)
        chain = self.chain if chain is None else chain
        return max(t - sum(w * self.ref_times[k] for k, w in chain.items()), 0.0)

    #: The stated stability once the gauge checks measure the drift: ``"refuted"`` (default) a prior
    #: until the checks' own estimate contradicts it at 95 % (``v̂_fᵀ (S_f + P₀)⁻¹ v̂_f > χ²₃(0.95)``,
    #: the flat-prior estimate against the prior's predictive spread), then the checks alone;
    #: ``"keep"`` always a prior (Bayesian: a stand drifting faster than stated keeps its measured
    #: drift shrunk towards the statement, a bias nothing covers); ``"drop"`` the checks alone from
    #: the first one (a weakly measured drift, the angle's, then adds its noise; docs/run.md).
    PRIOR_AFTER_CHECKS = "refuted"
    PRIOR_REFUTED_D2 = 7.814727903251178  # χ²₃ at 0.95

    def _prior(self):
        """The stated drift prior's covariance per block (rotation (3, 3) rad²/s², shift (3, 3)
        m²/s²), None where none is stated: ``v ~ N(0, rate²/3 I)``, ``rate`` the stand's stated
        stability (whether it is still in force: :meth:`_drift_normal`)."""
        out = []
        for rate in (np.radians(self.cfg.rig_drift_deg_per_h) / 3600.0, self.cfg.rig_drift_um_per_h * 1e-6 / 3600.0):
            out.append(rate ** 2 / 3.0 * np.eye(3) if rate > 0 else None)
        return out

    def _drift_normal(self):
        """Per block (rotation, shift): the generalised least squares of the drift observations
        ``s_j = v Δt_j + n_j`` with their joint noise covariance ``Σ_s`` (blocks ``N_j``, and between
        two observations that share a reference the cross-covariance of :attr:`drift_cross`; zero where
        it is not known): ``H = Σ_ij Δt_i Δt_j (Σ_s⁻¹)_ij`` (+ the prior's inverse), its inverse ``S``
        (None if nothing is known), ``b = Σ_ij Δt_i (Σ_s⁻¹)_ij s_j`` and each observation's gain
        ``Σ_i Δt_i (Σ_s⁻¹)_ij`` (so ``v̂ = S Σ_j gain_j s_j``) with its coefficients over the references.
        Kept until an observation is added or the prior's settings change: every point's budget (and
        :meth:`revise_results`, every done point's) asks it several times over the same checks."""
        key = (id(self.drift_obs), len(self.drift_obs), id(self.drift_cross), len(self.drift_cross),
               self.PRIOR_AFTER_CHECKS, self.cfg.rig_drift_um_per_h, self.cfg.rig_drift_deg_per_h)
        if self._normal_cache is None or self._normal_cache[0] != key:
            self._normal_cache = (key, self._solve_drift_normal())
        return self._normal_cache[1]

    _normal_cache = None  # (key, _solve_drift_normal()) of the checks it was solved for

    def _solve_drift_normal(self):
        """:meth:`_drift_normal`, solved."""
        out = []
        obs = self.drift_obs
        cross = self.drift_cross
        m = len(obs)
        mode = self.PRIOR_AFTER_CHECKS
        for sl, P0 in zip((slice(0, 3), slice(3, 6)), self._prior()):
            H = np.zeros((3, 3))
            b = np.zeros(3)
            gains = []
            if m:
                Ss = np.zeros((3 * m, 3 * m))
                for j, o in enumerate(obs):
                    Ss[3 * j:3 * j + 3, 3 * j:3 * j + 3] = o[2][sl, sl]
                    for i in range(j):
                        X = cross.get((i, j))
                        if X is not None:
                            Ss[3 * i:3 * i + 3, 3 * j:3 * j + 3] = X[sl, sl]
                            Ss[3 * j:3 * j + 3, 3 * i:3 * i + 3] = X[sl, sl].T
                T = np.vstack([o[0] * np.eye(3) for o in obs])  # (3 m, 3)
                K = np.linalg.solve(Ss, T).T  # Tᵀ Σ_s⁻¹ (3, 3 m)
                H = K @ T
                y = np.concatenate([o[1][sl] for o in obs])
                b = K @ y
                gains = [(K[:, 3 * j:3 * j + 3], o[3] if len(o) > 3 else None) for j, o in enumerate(obs)]
                if P0 is not None and mode == "drop":
                    P0 = None
                elif P0 is not None and mode == "refuted":
                    Sf = np.linalg.inv(H)
                    vf = Sf @ b
                    if float(vf @ np.linalg.solve(Sf + P0, vf)) > self.PRIOR_REFUTED_D2:
                        P0 = None
            if P0 is not None:
                H = H + np.linalg.inv(P0)
            S = np.linalg.inv(H) if np.any(H) else None
            out.append((S, b, gains, P0))
        return out

    def drift_prior_state(self) -> dict:
        """Per kind (``"position"``, ``"angle"``): ``"stated"`` (the stated stability is in force as a
        prior), ``"refuted"`` (the checks contradict it: their estimate alone) or ``"none"`` (none
        stated, or dropped after the checks)."""
        out = {}
        refuted = self.PRIOR_AFTER_CHECKS == "refuted"
        for kind, stated, (_, _, _, P0) in zip(("angle", "position"), self._prior(), self._drift_normal()):
            out[kind] = "stated" if P0 is not None else ("refuted" if stated is not None and refuted else "none")
        return out

    def _combination_noise(self, coef):
        """(6, 6) covariance (rotation, gauge-centre shift blocks) of ``Σ_k c_k u_k`` over the
        references' errors (``coef``: {key: c_k}), from :meth:`_shift_noise` (None if unknown)."""
        coef = {k: c for k, c in coef.items() if abs(c) > 1e-12}
        if not coef:
            return np.zeros((6, 6))
        t = max(coef, key=lambda k: abs(coef[k]))
        N = self._shift_noise(t, [(k, -c / coef[t]) for k, c in coef.items() if k != t])
        return None if N is None else coef[t] ** 2 * N

    def _add_drift_obs(self, dt, shift, N, coef):
        """Append a drift observation, with its noise's cross-covariance with every earlier one
        (:attr:`drift_cross`, by polarisation: ``(Q(c_i + c_j) - N_i - N_j) / 2``, ``Q`` the noise of
        a combination of the references): consecutive checks at one orientation share a reference, and
        every check shares the rig calibration's and the scan's errors, as far as they do not cancel."""
        j = len(self.drift_obs)
        for i, o in enumerate(self.drift_obs):
            if len(o) < 4:
                continue
            both = dict(o[3])
            for k, c in coef.items():
                both[k] = both.get(k, 0.0) + c
            Q = self._combination_noise(both)
            if Q is not None:
                self.drift_cross[(i, j)] = 0.5 * (Q - o[2] - N)
        self.drift_obs.append((dt, shift, N, coef))

    def drift_rate(self):
        """The rig's drift rate as estimated from the re-references: ``(v̂, Σ_v̂)`` for the gauge-centre
        shift (m/s, (3,), (3, 3)) and for the rotation (rad/s). Each check measured a shift
        ``s = v Δt + n`` with the noise covariance ``N`` of the references it compares (their image
        noise, calibration and scan differences, alignments: the budget of one against the other; a
        baseline at a new orientation against the transform in force, see :meth:`_use_reference`);
        generalised least squares over them with their joint noise covariance (consecutive checks at
        one orientation share a reference: :meth:`_add_drift_obs`; the budget's matrix weights carry
        the estimate's error exactly whatever the weighting, :meth:`drift_gains`), with
        ``RunConfig.rig_drift_um_per_h`` / ``_deg_per_h`` as the prior ``v ~ N(0, rate²/3 I)`` until
        the checks refute it (:attr:`PRIOR_AFTER_CHECKS`). Without either: zero."""
        rot, pos = [(np.zeros(3), np.zeros((3, 3))) if S is None else (S @ b, S)
                    for S, b, _, _ in self._drift_normal()]
        return pos, rot

    def drift_gains(self) -> dict:
        """``{key: G_k (6, 6)}``: the drift estimate as a weighted sum of the references' errors,
        ``v̂ = Σ_k G_k u_k + (I - S P₀⁻¹) v`` (``u_k`` the reference's error as (rotation vector,
        gauge-centre shift); block-diagonal, rotation first, as :func:`_shift6`). Empty if no drift
        observation carries its coefficients (a journal of an earlier version) or none was made."""
        blocks = self._drift_normal()
        if not self.drift_obs or any(len(o) < 4 for o in self.drift_obs):
            return {}
        out: dict = {}
        for i, (S, _, gains, _) in enumerate(blocks):
            if S is None:
                continue
            sl = slice(3 * i, 3 * i + 3)
            for g, coef in gains:
                for k, c in coef.items():
                    out.setdefault(k, np.zeros((6, 6)))[sl, sl] += c * S @ g
        return out

    def drift_correction(self, dt=None):
        """The correction of the measured error by the predicted rig drift (position m, rotation
        vector rad; (3,) each): ``-v̂ Δt`` (``Δt`` the :meth:`reference_age`), applied in the budget's
        estimate (not to the robot). Its error ``(v - v̂) Δt`` is a weighted sum of the references'
        errors, carried by the budget's matrix weights (:meth:`references`), plus what the prior
        leaves (:meth:`drift_covariance`). ``dt``: of a point measured earlier (default: now)."""
        dt = self.reference_age() if dt is None else float(dt)
        (vp, _), (va, _) = self.drift_rate()
        return -vp * dt, -va * dt

    def drift_covariance(self, exact: bool = True, dt=None):
        """The rig-drift term of the budget, position and angle (3, 3) each: what the corrected
        estimate still misses of the drift ``v Δt`` (``Δt`` the :meth:`reference_age`) beyond the
        references' errors. ``v - v̂ = -Σ_k G_k u_k + S P₀⁻¹ v``: with the references in the budget
        (``exact``) the first part is there, and this term is the prior's share ``Δt² S P₀⁻¹ S``
        (GUM Type B, ``v ~ N(0, P₀)``: ``Δt² P₀`` before any check; 0 without a stated stability,
        the checks alone); otherwise the whole ``Δt² Σ_v̂``."""
        dt = self.reference_age() if dt is None else float(dt)
        out = []
        for S, _, _, P0 in self._drift_normal():
            if S is None:
                out.append(np.zeros((3, 3)))
            elif exact and P0 is not None:
                out.append(dt * dt * S @ np.linalg.solve(P0, S))
            elif exact and all(len(o) >= 4 for o in self.drift_obs):
                out.append(np.zeros((3, 3)))  # the checks' share is in the references' weights (drift_gains)
            else:
                out.append(dt * dt * S)
        return out[1], out[0]

    def _shift_noise(self, k_new, against):
        """(6, 6) covariance (rotation, gauge-centre shift) of the difference between a reference
        measurement's tracker error and the signed sum ``against`` (``[(key, weight)]``) of others',
        from the world's budget of one against the others (None if one is unknown or the world gives
        no budget)."""
        rn = self.ref_records.get(k_new)
        ro = [(w, self.ref_records.get(k)) for k, w in against]
        if rn is None or any(r is None for _, r in ro) or not hasattr(self.w, "budget"):
            return None
        from types import SimpleNamespace

        m = SimpleNamespace(T_rig_sample=rn["T_meas"], covariance=rn["random_cov"], covariance_image=rn["random_cov"],
                            calibration_jacobian=rn.get("systematic_jacobian"),
                            reference_jacobian=rn.get("reference_jacobian"))
        b = self.w.budget([m], rn["T_meas"], rn["p_target_sample"], references=ro)
        N = np.zeros((6, 6))
        N[:3, :3] = b.angle_covariance
        N[3:, 3:] = b.position_covariance + float(rn.get("alignment_sigma_m") or 0.0) ** 2 * np.eye(3)
        return N

    def result(self, pp, attempt, res, samples, truth, T_des, p_target, drift_um, drift_deg, mid, r, t_split,
               markers=None):
        T = np.stack([m.T_rig_sample for m in samples])
        T_ach = transform_from(chordal_mean(T[:, :3, :3]), T[:, :3, 3].mean(axis=0))
        e_pos, e_ang = _pose_stats(T_ach, np.zeros((6, 6)), T_des, p_target)[:2]
        rec, dt, chain = self.hold_record(samples), self.reference_age(), dict(self.chain)
        b = self.budget_of(rec, T_des, p_target, dt=dt, chain=chain)
        # everything a later revision of the budget needs (revise_results), beside the point's result
        self.j.event("hold_record", point=pp.index, attempt=attempt, record=rec, T_des=T_des, p_target_sample=p_target,
                     reference_age_s=dt, chain=chain)
        T_plan = invert(self.T_inst_plan) @ invert(self.w.T_trk_inst) @ T_ach
        rec0 = res.records[0] if res.records else None
        ids = sorted({i for ms in (markers or []) if ms for i in ms}) or None  # every marker the hold used
        out = {
            "index": pp.index, "attempt": attempt,
            "T_rig_sample_mm": _mm(T_plan),
            "position_error_um": e_pos * 1e6, "angle_error_deg": float(np.degrees(e_ang)),
            **self._uncertainty_fields(b, dt),
            "marker_ids": ids,
            "servo_steps": int(res.steps), "servo_restarts": int(res.restarts),
            "initial_error_um": (rec0.error_pos * 1e6) if rec0 is not None else None,
            "initial_angle_error_deg": float(np.degrees(rec0.error_ang)) if rec0 is not None else None,
            "hold_drift_um": drift_um, "hold_drift_deg": drift_deg, "hold_samples": len(samples),
            "path_length_mm": pp.path_length_mm, "measurement_id": mid, "measurement_status": r.status,
            "measurement_data": r.data, "time_s": dict(t_split), "world_time_s": self.w.now(),
            "n_markers": int(min(m.n_markers for m in samples)),
        }
        if truth:
            out["true_position_error_um"] = max(float(np.linalg.norm(t[0])) for t in truth) * 1e6
            out["true_angle_error_deg"] = float(np.degrees(max(float(np.linalg.norm(t[1])) for t in truth)))
            # the hold mean of the true error vectors (tracker axes), beside the estimate: coverage
            ev = np.mean([t[0] for t in truth], axis=0)
            av = np.mean([t[1] for t in truth], axis=0)
            out["true_error_vector_um"] = ev * 1e6
            out["true_angle_vector_deg"] = np.degrees(av)
            out.update(_coverage(b, out))
        return out

    #: result keys that follow from the budget (:meth:`_uncertainty_fields`, twin: :func:`_coverage`);
    #: a revision keeps their values at the time of the measurement in ``"at_measurement"``
    BUDGET_KEYS = ("position_uncertainty_k2_um", "angle_uncertainty_k2_deg", "uncertainty", "position_U95_um",
                   "angle_U95_deg", "position_bound95_um", "angle_bound95_deg", "rig_drift_predicted_um",
                   "rig_drift_correction_um", "rig_drift_correction_deg", "rig_drift_prior", "true_position_in_U95",
                   "true_angle_in_U95")

    def _uncertainty_fields(self, b, dt) -> dict:
        """The result's keys from the point's budget ``b`` (the full budget, docs/run.md,
        docs/uncertainty.md: largest axis, k = 2; U95 radii) and the drift correction at reference age ``dt``."""
        u = b.to_dict()
        corr_pos, corr_ang = self.drift_correction(dt)
        s_pos = float(np.sqrt(max(np.linalg.eigvalsh(b.position_covariance)[-1], 0.0)))
        s_ang = float(np.sqrt(max(np.linalg.eigvalsh(b.angle_covariance)[-1], 0.0)))
        return {
            "position_uncertainty_k2_um": 2 * s_pos * 1e6, "angle_uncertainty_k2_deg": float(np.degrees(2 * s_ang)),
            "uncertainty": u,
            "position_U95_um": u["position_U95_um"], "angle_U95_deg": u["angle_U95_deg"],
            "position_bound95_um": u["position_bound95_um"], "angle_bound95_deg": u["angle_bound95_deg"],
            # the stand's drift predicted since the transform in force was made (tracker axes), and the
            # correction it makes to the measured error in the budget's estimate (not applied to the robot)
            "rig_drift_predicted_um": (-corr_pos * 1e6).tolist(),
            "rig_drift_correction_um": (corr_pos * 1e6).tolist(),
            "rig_drift_correction_deg": np.degrees(corr_ang).tolist(),
            "rig_drift_prior": self.drift_prior_state(),
        }

    def revise_results(self) -> int:
        """Re-evaluate every done point's budget with all the gauge checks made so far, also those made
        after the point: the drift rate then rests on checks before and after it (interpolated, not
        extrapolated from the checks before it alone), and whether the stated stability holds is
        judged on all of them. The point's transform in force and reference age are its own (its
        ``hold_record`` event). The values the run had when it measured the point (what its
        uncertainty gate saw) stay in the result's ``"at_measurement"``. Returns how many points were
        revised (0 without any drift observation: nothing to add); an event ``results_revised``
        records it. Called at the end of every session (completed, stopped, halted)."""
        if not self.drift_obs:
            return 0  # no check: nothing to add to what the run had
        records = {e["point"]: e["data"] for e in self.j.events("hold_record")}  # the last attempt's
        out = {}
        for p in self.j.points():
            r, d = p["result"], records.get(p["index"])
            if p["status"] != "done" or not r or d is None:
                continue
            b = self.budget_of(_record_arrays(d["record"]), np.asarray(d["T_des"], float),
                               np.asarray(d["p_target_sample"], float), dt=d["reference_age_s"], chain=d["chain"])
            new = self._uncertainty_fields(b, d["reference_age_s"])
            if "true_error_vector_um" in r:
                new.update(_coverage(b, r))
            if "at_measurement" not in r:
                r["at_measurement"] = {k: r[k] for k in self.BUDGET_KEYS if k in r}
            r.update(new)
            out[p["index"]] = r
        if out:
            self.j.revise_results(out)
            self.j.event("results_revised", points=len(out), checks=len(self.ref_records) - 1,
                         drift_observations=len(self.drift_obs), prior=self.drift_prior_state(), commit=True)
        return len(out)

    REFERENCE_SHARE_DEG = 10.0

    def _use_reference(self, R, T_ref, t=None, measurement=None) -> dict:
        """Fold a reference measurement into the tracker-to-instrument transform.

        The tracker's systematic error depends on how the sample is turned (which markers, seen how),
        so a reference taken at one orientation says nothing about the drift when compared with one
        taken at another. A reference is therefore compared with the last one taken within
        :attr:`REFERENCE_SHARE_DEG` of the same orientation (the calibration's, at first): their
        difference is the drift since then, applied to the transform in force at that time. A
        reference at a new orientation becomes that orientation's baseline and changes nothing.

        For the budget the transform's error is kept as the signed sum of the reference
        measurements' errors (:attr:`chain`): a re-reference against baseline ``b`` makes it
        ``e_new - e_b + (the chain of b's transform)``. Every check also observes the rig's drift, for
        :meth:`drift_rate`: a re-reference its shift over the time since the reference it is compared
        with; a baseline its difference from the transform in force over the reference age, whose
        noise includes the tracker's orientation-dependent error (the budget of the new reference
        against the chain: larger, and weighted accordingly).
        ``measurement``: the reference's own measurement (:meth:`TwinWorld.reference`), or None."""
        t = self.w.now() if t is None else float(t)
        key = f"check{len(self.ref_records)}"
        self.ref_records[key] = _record_arrays(measurement)
        self.ref_times[key] = t
        best, best_a = None, np.radians(self.REFERENCE_SHARE_DEG)
        for b in self.baselines:
            a = float(rotation_angle_between(R, b["R"]))
            if a <= best_a:
                best, best_a = b, a
        old = self.w.T_trk_inst
        g = self.w.gauge_inst
        if best is None:
            # not a correction, but an observation of the drift: the reference against the transform in
            # force differs by the drift over the reference age, plus the tracker's orientation-dependent
            # error (in the noise: the budget of this reference against the chain)
            age = self.reference_age(t)
            N = self._shift_noise(key, list(self.chain.items())) if age > 0 else None
            if N is not None:
                coef = {k: -w for k, w in self.chain.items()}
                coef[key] = coef.get(key, 0.0) + 1.0
                self._add_drift_obs(age, _shift6(T_ref @ invert(old), g), N, coef)
            self.baselines.append({"R": R, "T_ref": T_ref, "T_at": old, "t": t, "key": key, "chain": dict(self.chain)})
            return {"action": "baseline", "shift_um": None, "shift_deg": None}
        D = T_ref @ invert(best["T_ref"])  # the drift since that reference
        new = D @ best["T_at"]
        dt = t - best["t"]
        if dt > 0:
            N = self._shift_noise(key, [(best["key"], 1.0)])
            if N is not None:
                self._add_drift_obs(dt, _shift6(D, g), N, {key: 1.0, best["key"]: -1.0})
        chain = dict(best["chain"])
        chain[key] = chain.get(key, 0.0) + 1.0
        chain[best["key"]] = chain.get(best["key"], 0.0) - 1.0
        chain = {k: w for k, w in chain.items() if abs(w) > 1e-12}
        best.update(T_ref=T_ref, T_at=new, t=t, key=key, chain=chain)
        self.chain = dict(chain)
        self.w.T_trk_inst = new
        return {"action": "re-referenced",
                "shift_um": float(np.linalg.norm(apply(new, g) - apply(old, g))) * 1e6,
                "shift_deg": float(np.degrees(rotation_angle_between(new, old)))}

    def maybe_recheck(self, pp, attempt, T_inst, p_target):
        cfg = self.cfg
        due_n = cfg.recheck_points and self.since_check >= cfg.recheck_points
        due_t = cfg.recheck_minutes and (self.w.now() - self.last_check_world) >= 60.0 * cfg.recheck_minutes
        if not (due_n or due_t):
            return
        try:
            ref = self.w.reference(T_inst, p_target)
        except TrackingError as exc:
            self.j.event("error", point=pp.index, phase="gauge_check", message=str(exc))
            return
        R = T_inst[:3, :3]
        used = self._use_reference(R, _from_mm(ref["T_ref_mm"]), measurement=ref.get("measurement"))
        self.j.event("gauge_check", point=pp.index, attempt=attempt, reason="points" if due_n else "minutes",
                     R_inst_sample=R, T_trk_inst_mm=_mm(self.w.T_trk_inst), **ref, **used)
        self.last_check_world = self.w.now()
        self.since_check = 0


def _shift6(S, g) -> np.ndarray:
    """A transform change ``S`` as the drift observation (6,): its rotation vector, then the shift it
    gives the gauge-volume centre ``g``."""
    return np.concatenate([rotvec_from_matrix(S[:3, :3]), apply(S, g) - g])


def _coverage(b, r) -> dict:
    """Twin only: whether the true error vectors of a result ``r`` (hold mean, tracker axes) lie
    within the U95 radii of the budget ``b``'s estimate."""
    u = b.to_dict()
    ev = np.asarray(r["true_error_vector_um"], float) * 1e-6
    av = np.radians(np.asarray(r["true_angle_vector_deg"], float))
    return {"true_position_in_U95": bool(np.linalg.norm(ev - b.position_estimate) <= u["position_U95_um"] * 1e-6),
            "true_angle_in_U95": bool(np.linalg.norm(av - b.angle_estimate) <= np.radians(u["angle_U95_deg"]))}


def _record_arrays(d):
    """A reference measurement (:meth:`TwinWorld.reference`'s ``measurement``, perhaps read back
    from the journal as lists) with arrays, or None."""
    if not d:
        return None
    return {k: (v if v is None or isinstance(v, str) or k == "alignment_sigma_m" else np.asarray(v, dtype=float))
            for k, v in d.items()}


def _densify(arm, q_from, q_to, *, max_step_m: float = 0.1, max_joint: float = float(np.radians(20.0))) -> list:
    """Joint configurations along the straight joint-space segment ``q_from`` -> ``q_to`` (the path a
    planned transition is checked on), ending at ``q_to``, spaced so that no single move turns a joint
    by more than ``max_joint`` or moves the flange (nominal model) by more than ``max_step_m``: the
    same path, in moves a controller with a step bound accepts."""
    a, b = np.asarray(q_from, float), np.asarray(q_to, float)
    n = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_joint)))
    while n < 256:
        qs = [a + (b - a) * k / n for k in range(n + 1)]
        P = np.array([arm.forward(q)[:3, 3] for q in qs])
        if np.max(np.linalg.norm(np.diff(P, axis=0), axis=1)) <= max_step_m:
            break
        n *= 2
    return [a + (b - a) * k / n for k in range(1, n)] + [b]


def _stamps(m) -> dict | None:
    """Frame stamps of a measurement, compactly: per camera the first and last frame id and time."""
    out = {}
    for st in getattr(m, "stamps", ()) or ():
        c = out.setdefault(str(st.camera), [st.frame_id, st.frame_id, st.time_s, st.time_s])
        c[0], c[1] = min(c[0], st.frame_id), max(c[1], st.frame_id)
        c[2], c[3] = min(c[2], st.time_s), max(c[3], st.time_s)
    return out or None


def _record(r) -> dict:
    return {"index": int(r.index), "kind": r.kind, "decision": r.decision, "command_mm": _mm(r.command),
            "joints_deg": np.degrees(np.asarray(r.joints, float)),
            "measured_mm": _mm(r.measured) if r.measured is not None else None,
            "n_markers": int(r.n_markers), "frames": int(r.frames), "error_um": r.error_pos * 1e6,
            "error_deg": float(np.degrees(r.error_ang)), "sigma_um": r.sigma_pos * 1e6,
            "sigma_deg": float(np.degrees(r.sigma_ang))}
