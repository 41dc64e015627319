"""Iterative motion correction: move, measure the sample with the cameras, correct, repeat.

Seed 000 §2.3.1: the initial command is Eq. (2),

    T_base_flange_des = T_base_rig · T_rig_sample_des · T_sample_flange,

and after each move the measured sample pose gives the actual flange pose and the
motion error ``E = T_flange_des_flange_act``; the new command is Eq. (3),
``T_base_flange_new = T_base_flange_cmd · E⁻¹`` (applied to the current command, so that
the corrections accumulate). The paper stops when the measured position error is below
50 µm and goes back to the initial move after five unsuccessful steps.

Two controllers share this loop:

``"paper"``
    Eq. (3) as written, one camera frame per measurement, accept when the measured position
    error *plus its uncertainty* (``confidence_k`` standard deviations) is inside the tolerance
    (the paper accepted on the measured error alone: ``ServoConfig.paper(confidence_k=0)``).
``"finepose"``
    The paper blames its 7-step cases on new errors introduced while correcting. Here:

    * commands come from a local model of the robot's error (:class:`LocalErrorModel`),
      learned from every measurement at this target and at the targets before it: a
      Gaussian-kernel mean of the observed errors. Correcting each measured error in full
      also "corrects" the random repeatability noise of the last move, so the next move
      lands with the difference of two noise draws; averaging keeps the systematic part.
      The model works in the rig frame relative to the calibrated chain, so the correction
      depends on ``T_base_rig`` only through its rotation;
    * every move ends with the same short approach (all joints from slightly below their
      target angles), so each joint's backlash is taken up from the same side at every step
      and the correction does not change it; a correction moves the joints that go up straight
      to their targets and only those that reverse from slightly below (:func:`approach_joints`),
      so an arm that falls short of its commands is left short by little more than the
      correction itself;
    * a target is accepted only when the error *plus k standard deviations* of the
      measurement is inside the tolerance (position and angle) — for the first
      ``settle_steps`` corrections inside ``goal_fraction`` of it, aiming at the middle of
      the window; when the error is inside but not certainly, more frames are averaged
      before anything moves;
    * all cameras are fused by the tracker that produces the measurement.

Safety: a command is sent only if it is finite and its correction from the initial
command is within ``max_correction_pos`` / ``max_correction_ang`` at the target point; lost
tracking (too few markers or a tracking error) stops the loop without moving.

Fresh measurements only (both controllers). A measurement carries the identity and timestamp of
every camera frame it used (:class:`FrameStamp`). It is refused when a frame was taken before
the robot reported still for the current move (``robot.still_since_s``, or the ``clock`` passed
to :func:`servo_to`), when a frame was already used, or when its pose repeats (to 1e-12) one
measured at this target before the last move (a frozen camera). Then the *motion* must be consistent: the
observed error (measured pose against the pose the command should have produced) may change
between two measurements only by the arm's repeatability, the measurements' uncertainty and a
small allowance — equivalently, the measured change equals the commanded change within its
uncertainty (a χ² test on position and angle). A flagged step is re-measured without moving:
a bad measurement is replaced; a confirmed one means the world changed (a bump, a re-gripped
sample, a lagging arm): the loop re-anchors on it, the finepose model forgets, and finepose falls back
to the paper's direct move and measured Eq. (3) correction for the rest of the target (the model and
the one-sided approach assume an arm that does what it is told); a second confirmed flag at the
same target (a robot that does not move, a camera that lies) stops with ``inconsistent_motion``.
A confirmed flag whose sample did not move at all (an arm that stopped: it covered almost none of
the commanded motion and the measured motion is consistent with none) stops at once; one whose arm
covered little is re-tested on the next move with a 1-dof test along the command
(``stuck_fraction``, ``stuck_z``, ``stuck_p_still``).
A refused measurement makes the target suspect (see below). Refused measurements are retried ``remeasure`` times, then the loop stops
with ``stale_measurement`` or ``lost_tracking``.

A measurement whose own fit is implausible (the tracker's χ² far beyond its degrees of freedom:
ghost detections, a moved camera) gets its covariance scaled by χ²/dof; from then on, and after
any flagged motion, the target is *suspect* and every controller (the paper's too) accepts only
with ``suspect_k`` standard deviations of margin.

Fault containment: any exception from the robot or the cameras ends the target with a
:class:`ServoResult` (every step so far recorded, the robot not commanded again): statuses
``robot_error`` / ``camera_error`` name the device, ``error`` the exception; a robot that refuses
a command (a ``finepose.errors`` refusal other than unreachable) gives ``robot_refused``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.stats import chi2 as chi2_dist

from ..errors import (
    CameraDeviceError,
    DeviceError,
    FineposeError,
    InputError,
    KinematicsError,
    SafetyError,
    TrackingError,
    UnreachableError,
)
from ..geometry import (
    apply,
    as_transform,
    invert,
    matrix_from_rotvec,
    rotation_angle_between,
    rotvec_from_matrix,
    skew,
    transform_from,
)
from ..utils import choose
from ..validate import bounded_int, number
from .error_model import LocalErrorModel

__all__ = [
    "CONTROLLERS",
    "STATUSES",
    "FrameStamp",
    "PoseMeasurement",
    "ServoConfig",
    "ServoResult",
    "StepRecord",
    "approach_joints",
    "approach_target",
    "initial_command",
    "servo_to",
]

CONTROLLERS = ("paper", "finepose")
#: Every status :func:`servo_to` can end with.
STATUSES = (
    "converged",            # inside the tolerance (finepose: with its uncertainty)
    "max_steps",            # not inside after max_steps corrections
    "lost_tracking",        # too few markers / tracking error / NaN, after remeasure retries
    "unsafe_correction",    # the loop refused to send a command beyond its safety bound
    "unreachable",          # the robot: no IK branch / joint limits
    "robot_refused",        # the robot refused the command (its own safety check or another refusal)
    "robot_error",          # the robot raised a device error or any non-finepose exception
    "camera_error",         # the measurement raised a device error or any non-finepose exception
    "stale_measurement",    # frames not fresh after remeasure retries (stale buffer, frozen camera)
    "inconsistent_motion",  # measured motion disagreed with the commanded one twice (once: the arm did not move)
)


@dataclass(frozen=True)
class FrameStamp:
    """Identity of one camera frame behind a measurement.

    Attributes
    ----------
    camera : str
    frame_id : int
        The camera's frame counter (strictly increasing for new frames).
    time_s : float
        When the frame was exposed, s, on the clock the robot reports ``still_since_s`` with.
    """

    camera: str
    frame_id: int
    time_s: float


@dataclass(frozen=True)
class PoseMeasurement:
    """One (possibly multi-frame) measurement of the sample pose in the rig frame.

    Attributes
    ----------
    T_rig_sample : (4, 4) float
        Measured pose, metres.
    covariance : (6, 6) float
        Covariance of ``δ = (δθ, δt)`` (rad, m) with ``R = exp([δθ]×) R_true`` and
        ``t = t_true + δt`` (docs/conventions.md).
    n_markers : int
        Markers used.
    frames : int
        Camera frames averaged.
    stamps : tuple of FrameStamp
        Every camera frame used (empty: unknown; the loop then checks the motion only, or refuses
        the measurement with ``ServoConfig.require_stamps``).
    fit_chi2 : float
        χ² of the tracker's pose fit, summed over the frames (NaN: unknown).
    fit_dof : int
        Its degrees of freedom (``3k − 6`` per frame for k markers; 0: unknown).
    calibration_jacobian : (6, n) float or None
        ``∂δ/∂θ`` with respect to the rig calibration's parameters (averaged over the frames);
        with the calibration's covariance it gives the systematic part (finepose.servo.uncertainty).
    covariance_image : (6, 6) float or None
        The image-noise part of ``covariance`` (without the reference scan's share).
    reference_jacobian : (6, 3 N) float or None
        ``∂δ/∂p`` with respect to the reference markers (averaged over the frames).
    """

    T_rig_sample: np.ndarray
    covariance: np.ndarray
    n_markers: int
    frames: int = 1
    stamps: tuple = ()
    fit_chi2: float = float("nan")
    fit_dof: int = 0
    calibration_jacobian: np.ndarray | None = None
    covariance_image: np.ndarray | None = None
    reference_jacobian: np.ndarray | None = None


#: ``(key, lo, hi, lo open)`` of every real number of :class:`ServoConfig` (m, rad; probabilities
#: open at both ends). Beyond these a value is a unit mistake or nonsense, not a setting.
_SERVO_RANGES = (
    ("tolerance_pos", 0.0, 10e-3, True),
    ("tolerance_ang", 0.0, float(np.radians(10.0)), True),
    ("confidence_k", 0.0, 10.0, False),
    ("max_correction_pos", 0.0, 50e-3, True),
    ("max_correction_ang", 0.0, float(np.radians(20.0)), True),
    ("approach_joint", 0.0, float(np.radians(5.0)), False),
    ("correction_approach_joint", 0.0, float(np.radians(5.0)), False),
    ("gain", 0.0, 1.0, True),
    ("goal_fraction", 0.0, 1.0, True),
    ("motion_sigma_pos", 0.0, 10e-3, False),
    ("motion_sigma_ang", 0.0, float(np.radians(5.0)), False),
    ("motion_slack_pos", 0.0, 10e-3, False),
    ("motion_slack_ang", 0.0, float(np.radians(5.0)), False),
    ("motion_slack_rel", 0.0, 1.0, False),
    ("motion_p_false", 0.0, 1.0, True),
    ("fit_p_false", 0.0, 1.0, True),
    ("fit_ratio_limit", 1.0, 1e6, False),
    ("suspect_k", 0.0, 10.0, False),
    ("stuck_fraction", 0.0, 1.0, False),
    ("stuck_z", 0.0, 100.0, True),
    ("stuck_p_still", 0.0, 1.0, True),
)
_SERVO_OPTIONAL = ("approach_joint", "correction_approach_joint", "motion_slack_pos", "motion_slack_ang")
#: ``(key, lo, hi)`` of every count.
_SERVO_COUNTS = (
    ("restart_after", 1, 1000),
    ("max_steps", 0, 1000),
    ("min_markers", 3, 100_000),
    ("frames", 1, 1000),
    ("max_frames", 1, 1000),
    ("settle_steps", 0, 1000),
    ("remeasure", 0, 100),
    ("reanchor", 0, 100),
)


@dataclass(frozen=True)
class ServoConfig:
    """Settings of the servo loop (SI units).

    Attributes
    ----------
    controller : {"paper", "finepose"}
    tolerance_pos : float
        Accepted position error at the target point, metres (50 µm).
    tolerance_ang : float
        Accepted orientation error, radians (0.05°); the paper controller ignores it, as the paper did.
    confidence_k : float
        Standard deviations of the measurement added to the measured error before comparing with
        the tolerance (both controllers; the paper's printed rule is 0).
    restart_after : int
        Correction steps after which the loop goes back to the initial move (the paper's 5).
    max_steps : int
        Hard limit on correction steps, restarts included.
    max_correction_pos, max_correction_ang : float
        Safety bound on how far any command may move the target point from the initial command
        (2 mm, 1°).
    min_markers : int
        Fewer markers than this is lost tracking: stop, do not move.
    frames, max_frames : int
        Camera frames per measurement, and the most the finepose controller averages when
        uncertain.
    approach_joint : float or None
        finepose: every move first goes to the target joints minus this angle on every joint
        (rad), then to the target, so each joint takes up its backlash from the same side at every
        step; ``None`` moves straight to the target (the paper).
    correction_approach_joint : float or None
        finepose, corrections only: the arm stands where this loop's previous move put it, every
        joint approached from below, so a joint that moves further up keeps its backlash taken up
        and goes straight to its target; only a joint that must reverse first goes this angle (rad)
        below its target. The approach is also what an arm that falls short of its commands (covers
        a fraction λ of each move) leaves undone: λ(1 − λ) ≤ 1/4 of it, so a small one keeps a
        lagging arm near the tolerance after a small correction (:func:`approach_joints`). The
        default 0.01° is twice the TX2-60L's backlash dead band (0.005°, docs/robot.md). ``None``:
        every joint goes ``approach_joint`` below its target on corrections too.
    gain : float
        Fraction of the measured error corrected per step (1 = dead-beat).
    goal_fraction : float
        finepose: keep correcting until the error plus its uncertainty is inside this fraction of
        the tolerance (aim at the middle of the window, since every move adds the arm's fresh
        repeatability noise); after ``settle_steps`` corrections anything inside the full
        tolerance (with uncertainty) is accepted.
    settle_steps : int
        Corrections after which the full tolerance suffices (finepose).
    remeasure : int
        Fresh measurements tried (without moving) after a refused, failed or flagged one before the
        loop stops with ``stale_measurement``, ``lost_tracking`` or ``inconsistent_motion``.
    reanchor : int
        Confirmed motion inconsistencies per target the loop accepts as a changed world (a bump:
        re-anchor, the finepose model forgets) before the next one stops it with
        ``inconsistent_motion``.
    require_stamps : bool
        Refuse measurements without frame stamps (otherwise only their motion is checked).
    motion_check : bool
        Check that the measured motion agrees with the commanded one (see the module docstring).
    motion_sigma_pos, motion_sigma_ang : float
        One move's repeatability, per axis (m, rad): the TX2-60L's ISO RP 0.03 mm is σ ≈ 8.3 µm.
    motion_slack_pos, motion_slack_ang : float or None
        Allowance (1σ, per axis) for systematic changes of the arm's error between two commands
        of one target that no controller removes. ``None``: the backlash dead band (≈ 0.005° per
        joint; up to ≈ 40 µm at the flange when every joint flips; 20 µm / 5e-5 rad allowed) when
        moves may flip a joint's approach direction (``approach_joint`` None), 3 µm / 1e-5 rad with
        the one-sided approach.
    motion_slack_rel : float
        Further allowance per metre commanded between the two measurements (error gradient).
    motion_p_false : float
        False-alarm probability of one motion test (χ², 6 degrees of freedom).
    fit_check : bool
        Test the tracker's fit χ² (``PoseMeasurement.fit_chi2``): when it is implausible (χ²/dof
        above ``fit_ratio_limit`` and tail probability below ``fit_p_false``; ghost detections) the
        measurement's covariance is scaled by χ²/dof (the Birge ratio) and the target becomes
        *suspect*.
    fit_p_false : float
    fit_ratio_limit : float
        The tracker's covariance leaves out the rig's calibration error, so χ²/dof is 1-1.5 without
        faults on the seed-000 pair and up to 3.6 on the six-camera rig; 0.8 px ghosts give 3-7.
    suspect_k : float
        Once a target is suspect (an implausible fit, a flagged motion) every controller, the
        paper's included, accepts only when error + ``suspect_k`` σ is inside the tolerance.
    stuck_fraction, stuck_z : float
        A stopped arm. When a confirmed motion inconsistency at a target shows the arm covered less
        than ``stuck_fraction`` (0.25: nearer a stopped arm than a 50 % lag) of the commanded motion
        (measured along the commanded direction at the target point), the next move counts as
        *not made* too when it again covers less than ``stuck_fraction`` and "the arm followed" is
        rejected by ``stuck_z`` (2) standard deviations of that fraction (one-sided, 2.3 %): after
        a 6-dof χ² rejection at p = 1e-5 and its confirmation, one more move that does not move is
        conclusive, where the χ² test alone needs the commands to pile up to ≈ 150 µm. The
        re-measurement must confirm it; then the loop stops with ``inconsistent_motion`` instead
        of correcting again.
    stuck_p_still : float
        A stopped arm, at once: when the confirmed inconsistency itself shows that the sample did
        not move at all — covered fraction below ``stuck_fraction`` and its measured motion (6 dof,
        the motion test's covariance) consistent with none, χ² tail probability ≥ ``stuck_p_still``
        (0.01: χ² ≤ 16.8) while "it followed" was rejected at ``motion_p_false`` (χ² > 33.1), a
        likelihood ratio ≥ e⁸ for "not moving" — the loop stops with ``inconsistent_motion``
        without re-anchoring. A bump or a lag moves the sample and is re-anchored as before.
        ``stuck_fraction`` 0 switches it off.
    """

    controller: str = "finepose"
    tolerance_pos: float = 50e-6
    tolerance_ang: float = float(np.radians(0.05))
    confidence_k: float = 2.0
    restart_after: int = 5
    max_steps: int = 15
    max_correction_pos: float = 2e-3
    max_correction_ang: float = float(np.radians(1.0))
    min_markers: int = 4
    frames: int = 1
    max_frames: int = 8
    approach_joint: float | None = float(np.radians(0.05))
    correction_approach_joint: float | None = float(np.radians(0.01))
    gain: float = 1.0
    goal_fraction: float = 0.45
    settle_steps: int = 1
    remeasure: int = 2
    reanchor: int = 1
    require_stamps: bool = False
    motion_check: bool = True
    motion_sigma_pos: float = 10e-6
    motion_sigma_ang: float = 3e-5
    motion_slack_pos: float | None = None
    motion_slack_ang: float | None = None
    motion_slack_rel: float = 5e-3
    motion_p_false: float = 1e-5
    fit_check: bool = True
    fit_p_false: float = 1e-6
    fit_ratio_limit: float = 4.0
    suspect_k: float = 2.0
    stuck_fraction: float = 0.25
    stuck_z: float = 2.0
    stuck_p_still: float = 0.01

    def __post_init__(self):
        choose("controller", self.controller, CONTROLLERS)
        where = "ServoConfig"
        # Every number in a physical range (SI units: a tolerance of 50 means 50 m, not 50 µm) and
        # every count bounded (no configuration can make the loop run for hours).
        for key, lo, hi, lo_open in _SERVO_RANGES:
            v = getattr(self, key)
            if not (v is None and key in _SERVO_OPTIONAL):
                number(v, key, where, lo=lo, hi=hi, lo_open=lo_open, hi_open=key.endswith("p_false"), error=InputError)
        for key, lo, hi in _SERVO_COUNTS:
            object.__setattr__(self, key, bounded_int(getattr(self, key), key, lo, hi, where, error=InputError))
        if self.max_frames < self.frames:
            raise InputError(f"ServoConfig: 1 <= frames <= max_frames is required, got frames {self.frames}, "
                             f"max_frames {self.max_frames}")
        for key in ("require_stamps", "motion_check", "fit_check"):
            if not isinstance(getattr(self, key), (bool, np.bool_)):
                raise InputError(f"ServoConfig.{key} must be True or False, got {getattr(self, key)!r}")

    def motion_slack(self) -> tuple[float, float]:
        """``(slack_pos m, slack_ang rad)`` of the motion test (defaults resolved)."""
        one_sided = self.approach_joint is not None
        sp = self.motion_slack_pos if self.motion_slack_pos is not None else (3e-6 if one_sided else 20e-6)
        sa = self.motion_slack_ang if self.motion_slack_ang is not None else (1e-5 if one_sided else 5e-5)
        return float(sp), float(sa)

    @classmethod
    def paper(cls, **changes) -> "ServoConfig":
        """The paper's loop: Eq. (3), one frame, position error only, no approach move.

        Its acceptance test is the honest one every controller here uses: the measured position
        error plus ``confidence_k`` (2) standard deviations of the measurement must be inside the
        tolerance. The paper stopped on the measured error alone; that lets a target whose
        measurement says 49.9 µm end 50.5 µm off (true) and be reported as a success. The
        margin is a property of the acceptance test, not of the paper's correction law (Eq. 3),
        which is unchanged; ``ServoConfig.paper(confidence_k=0)`` is the paper's printed rule.
        """
        return replace(cls(controller="paper", approach_joint=None, max_frames=1, goal_fraction=1.0), **changes)


@dataclass(frozen=True)
class StepRecord:
    """One iteration of the loop (units: metres and radians).

    ``kind`` is ``"initial"``, ``"correction"`` or ``"restart"`` for the move that preceded the
    measurement; ``decision`` says what the loop did next.
    """

    index: int
    kind: str
    command: np.ndarray
    joints: np.ndarray
    measured: np.ndarray | None
    covariance: np.ndarray | None
    n_markers: int
    frames: int
    error_pos: float
    error_ang: float
    sigma_pos: float
    sigma_ang: float
    decision: str


@dataclass(frozen=True)
class ServoResult:
    """Outcome of :func:`servo_to`.

    Attributes
    ----------
    status : str
        One of :data:`STATUSES`: ``"converged"``, ``"max_steps"``, ``"lost_tracking"``,
        ``"unsafe_correction"``, ``"unreachable"``, ``"robot_refused"``, ``"robot_error"``,
        ``"camera_error"``, ``"stale_measurement"``, ``"inconsistent_motion"``.
    steps : int
        Correction moves after the initial move (restart moves included); 0 if the initial move landed.
    restarts : int
    records : tuple of StepRecord
    command : (4, 4) float
        Last command sent to the robot (``T_base_flange``).
    message : str
    device : str
        ``"robot"`` or ``"camera"`` when a device ended the target (error or refusal), else ``""``.
    error : str
        The device's exception, ``"ConnectionError: ..."``, else ``""``.
    remeasurements : int
        Measurements refused, failed or flagged and taken again (without moving).
    """

    status: str
    steps: int
    restarts: int
    records: tuple
    command: np.ndarray
    message: str = ""
    measured_errors: tuple = field(default=())
    device: str = ""
    error: str = ""
    remeasurements: int = 0

    @property
    def converged(self) -> bool:
        return self.status == "converged"


def initial_command(T_base_rig, T_rig_sample_des, T_flange_sample) -> np.ndarray:
    """Eq. (2): the flange command that should put the sample at ``T_rig_sample_des``."""
    return T_base_rig @ T_rig_sample_des @ invert(T_flange_sample)


def _target_stats(m: PoseMeasurement, T_des: np.ndarray, p_target: np.ndarray):
    """Position/angle error at the target point and their standard deviations (largest axis)."""
    p_meas = apply(m.T_rig_sample, p_target)[0]
    p_des = apply(T_des, p_target)[0]
    e_pos = float(np.linalg.norm(p_meas - p_des))
    e_ang = float(rotation_angle_between(m.T_rig_sample, T_des))
    C = np.asarray(m.covariance, dtype=float)
    # R = exp([δθ]×) R̂, t = t̂ + δt  =>  δp = δθ × (R̂ p_sample) + δt
    J = np.hstack([-skew(p_meas - m.T_rig_sample[:3, 3]), np.eye(3)])
    Cp = J @ C @ J.T
    s_pos = float(np.sqrt(max(np.linalg.eigvalsh(Cp)[-1], 0.0)))
    s_ang = float(np.sqrt(max(np.linalg.eigvalsh(C[:3, :3])[-1], 0.0)))
    return e_pos, e_ang, s_pos, s_ang


def _check_command(T_cmd, T_init, p_flange_target, cfg: ServoConfig) -> None:
    if not np.all(np.isfinite(T_cmd)):
        raise SafetyError("refused: the corrected command contains NaN or infinite values")
    d_pos = float(np.linalg.norm(apply(T_cmd, p_flange_target) - apply(T_init, p_flange_target)))
    d_ang = float(rotation_angle_between(T_cmd, T_init))
    if d_pos > cfg.max_correction_pos or d_ang > cfg.max_correction_ang:
        raise SafetyError(
            f"refused: the correction would move the target {d_pos * 1e3:.3f} mm / {np.degrees(d_ang):.3f} deg "
            f"from the initial command (bound {cfg.max_correction_pos * 1e3:.3f} mm / "
            f"{np.degrees(cfg.max_correction_ang):.3f} deg)"
        )


def _move(robot, T_cmd, cfg: ServoConfig, *, correction: bool = False):
    """Send ``T_cmd``: straight (``approach_joint`` None) or as the one-sided approach, two joint
    moves. ``correction``: the arm stands where the previous one-sided move of this loop put it,
    so only the joints that reverse approach from below, by ``correction_approach_joint``."""
    if cfg.approach_joint is None:
        return robot.move_pose(T_cmd)
    q_now = np.asarray(robot.joints(), dtype=float)
    q = np.asarray(robot.arm.inverse_nearest(T_cmd, q_now), dtype=float)
    if not np.all(np.isfinite(q)):
        raise UnreachableError("no inverse-kinematics branch reaches the corrected command within the joint limits")
    robot.move_joints(approach_joints(q_now, q, cfg, correction=correction))
    return robot.move_joints(q)


def approach_joints(q_now, q, cfg: ServoConfig, *, correction: bool = False) -> np.ndarray:
    """The one-sided approach's first sub-move ``(6,)`` rad towards the joints ``q`` from ``q_now``.

    Every joint ``approach_joint`` below its target; on a correction (``correction``: the arm
    approached ``q_now`` from below on every joint) a joint that moves up goes to its target at once
    (its backlash stays taken up, and the second sub-move does not move it) and a joint that must
    reverse goes ``correction_approach_joint`` below its target. Every joint of the sub-move stays
    within ``correction_approach_joint`` of the target (not at a corner of the joint box between
    ``q_now`` and ``q``, which a large correction can put far from both).
    """
    q = np.asarray(q, dtype=float)
    if not correction or cfg.correction_approach_joint is None:
        return q - cfg.approach_joint
    q_now = np.asarray(q_now, dtype=float)
    return np.where(q >= q_now, q, q - cfg.correction_approach_joint)


def approach_target(q_now, q_approach, cfg: ServoConfig, *, correction: bool = False) -> np.ndarray:
    """The inverse of :func:`approach_joints`: the target joints ``(6,)`` rad of the move whose
    approach sub-move from ``q_now`` is ``q_approach`` (a joint at or above ``q_now`` went straight
    to its target; one below it is ``correction_approach_joint`` short of it). What a caller that
    journals moves before they are sent (``finepose run``) expects the next command to be."""
    q_approach = np.asarray(q_approach, dtype=float)
    if not correction or cfg.correction_approach_joint is None:
        return q_approach + cfg.approach_joint
    q_now = np.asarray(q_now, dtype=float)
    return np.where(q_approach >= q_now, q_approach, q_approach + cfg.correction_approach_joint)


def _observed_error(m: PoseMeasurement, T_cmd, T_base_rig, T_flange_sample, p_target):
    """The observed error of one measurement: measured pose against the pose the command should
    have produced, at the target point (rig frame): ``δp (3,)`` m, ``δθ (3,)`` rad, and their
    covariances ``(3, 3)`` from the measurement."""
    A = invert(T_base_rig) @ T_cmd @ T_flange_sample
    M = m.T_rig_sample
    p_meas = apply(M, p_target)[0]
    dp = p_meas - apply(A, p_target)[0]
    dth = rotvec_from_matrix(M[:3, :3] @ A[:3, :3].T)
    C = np.asarray(m.covariance, dtype=float)
    J = np.hstack([-skew(p_meas - M[:3, 3]), np.eye(3)])
    return dp, dth, J @ C @ J.T, C[:3, :3], apply(A, p_target)[0]


@dataclass
class _Obs:
    """One accepted measurement inside :func:`servo_to` (for the freshness and motion tests)."""

    m: PoseMeasurement
    dp: np.ndarray
    dth: np.ndarray
    Cp: np.ndarray
    Ca: np.ndarray
    p_cmd: np.ndarray  # where the command should have put the target point (rig frame)
    move: int  # moves made before it


def _motion_chi2(a: _Obs, b: _Obs, cfg: ServoConfig, moves: int):
    """χ² (6 dof) of the change of the observed error between ``a`` and ``b``, and the change
    ``(position m, angle rad)``. ``moves``: moves between them (0: measurement noise only)."""
    rp, ra = b.dp - a.dp, b.dth - a.dth
    Sp, Sa = _motion_covariances(a, b, cfg, moves)
    chi2 = float(rp @ np.linalg.solve(Sp, rp) + ra @ np.linalg.solve(Sa, ra))
    return chi2, float(np.linalg.norm(rp)), float(np.linalg.norm(ra))


def _motion_covariances(a: _Obs, b: _Obs, cfg: ServoConfig, moves: int = 1):
    """Covariances (3, 3) of position (m) and angle (rad) of the difference between the
    observations ``a`` and ``b``: both measurements' own, plus, with ``moves`` between them, two
    draws of the arm's repeatability and the slack (growing with the commanded distance)."""
    sp, sa = cfg.motion_slack()
    if moves == 0:
        vp = va = 0.0
    else:
        d_cmd = float(np.linalg.norm(a.p_cmd - b.p_cmd))
        vp = 2 * cfg.motion_sigma_pos**2 + sp**2 + (cfg.motion_slack_rel * d_cmd) ** 2
        va = 2 * cfg.motion_sigma_ang**2 + sa**2
    return a.Cp + b.Cp + vp * np.eye(3), a.Ca + b.Ca + va * np.eye(3)


def _still_chi2(a: _Obs, b: _Obs, cfg: ServoConfig) -> float:
    """χ² (6 dof) of the measured motion of the sample between ``a`` and ``b`` against *no motion*
    (the motion test's covariance for measurements after different moves)."""
    rp = (b.dp + b.p_cmd) - (a.dp + a.p_cmd)  # measured position change at the target point
    Ma, Mb = a.m.T_rig_sample, b.m.T_rig_sample
    ra = rotvec_from_matrix(Mb[:3, :3] @ Ma[:3, :3].T)
    Sp, Sa = _motion_covariances(a, b, cfg)
    return float(rp @ np.linalg.solve(Sp, rp) + ra @ np.linalg.solve(Sa, ra))


def _covered_fraction(a: _Obs, b: _Obs, cfg: ServoConfig):
    """``(f, σ_f)``: the fraction of the motion commanded between ``a`` and ``b`` (measured after
    different moves) that the arm covered, along the commanded direction at the target point, and its
    standard deviation; ``(nan, inf)`` when nothing was commanded.

    The observed error is measured minus commanded position, so an arm that covers a fraction f
    of the commanded change c changes it by (f − 1) c: f = 1 + (δp_b − δp_a)·c / |c|², with the
    variance of the motion test (:func:`_motion_chi2`) projected on c."""
    c = b.p_cmd - a.p_cmd
    cc = float(c @ c)
    if not cc > 0.0:
        return float("nan"), float("inf")
    S, _ = _motion_covariances(a, b, cfg)
    f = 1.0 + float((b.dp - a.dp) @ c) / cc
    return f, float(np.sqrt(c @ S @ c)) / cc


def _as_measurement(m) -> PoseMeasurement:
    """The measurement as a checked :class:`PoseMeasurement`, or :class:`CameraDeviceError` naming
    what is malformed. Anything with ``T_rig_sample``, ``covariance`` and ``n_markers`` is accepted
    (e.g. the tracker's own measurement, whose ``chi2`` becomes the fit χ² on 3k − 6 dof)."""
    if not isinstance(m, PoseMeasurement):
        try:
            T, C, n = m.T_rig_sample, m.covariance, int(m.n_markers)
        except (AttributeError, TypeError, ValueError):
            raise CameraDeviceError(f"the measurement is a {type(m).__name__}, not a PoseMeasurement") from None
        chi2 = getattr(m, "fit_chi2", getattr(m, "chi2", float("nan")))
        dof = getattr(m, "fit_dof", max(3 * n - 6, 0) if hasattr(m, "chi2") else 0)
        try:
            m = PoseMeasurement(T, C, n, int(getattr(m, "frames", 1)), stamps=tuple(getattr(m, "stamps", ())),
                                fit_chi2=float(chi2), fit_dof=int(dof))
        except (TypeError, ValueError) as exc:
            raise CameraDeviceError(f"malformed measurement: {exc}") from None
    T, C = np.asarray(m.T_rig_sample), np.asarray(m.covariance)
    if T.shape != (4, 4) or C.shape != (6, 6) or not np.issubdtype(T.dtype, np.number) \
            or not np.issubdtype(C.dtype, np.number):
        raise CameraDeviceError(f"malformed measurement: pose {T.shape}, covariance {C.shape} (need (4, 4), (6, 6))")
    if not all(isinstance(s, FrameStamp) for s in m.stamps):
        raise CameraDeviceError("malformed measurement: stamps must be FrameStamp objects")
    return m


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def servo_to(
    robot,
    measure: Callable[[int], PoseMeasurement],
    T_rig_sample_des,
    *,
    T_base_rig,
    T_flange_sample,
    p_target_sample=(0.0, 0.0, 0.0),
    config: ServoConfig | None = None,
    error_model: LocalErrorModel | None = None,
    clock: Callable[[], float] | None = None,
    on_step: Callable[[StepRecord], None] | None = None,
) -> ServoResult:
    """Drive the sample to ``T_rig_sample_des`` with camera feedback.

    Parameters
    ----------
    robot : finepose.robot.Robot
        Anything with ``move_pose(T_base_flange)`` and ``joints()``; it must raise a
        ``finepose.errors`` exception for moves it cannot make. If it has ``still_since_s``
        (the time it reported still after its last move), measurements taken before that are refused.
    measure : callable
        ``measure(frames) -> PoseMeasurement`` of the sample in the rig frame; raises
        :class:`TrackingError` when the sample cannot be measured.
    T_rig_sample_des : (4, 4) float
        Desired sample pose in the rig (camera) frame.
    T_base_rig, T_flange_sample : (4, 4) float
        The calibrated rig pose and hand-eye transform (estimates, never the truth).
    p_target_sample : (3,) float
        Target point in the sample frame (e.g. the measurement point), metres.
    config : ServoConfig
    error_model : LocalErrorModel, optional
        finepose: the robot-error model to use and update; pass the same one to successive
        calls so that targets learn from the measurements made at earlier ones. A fresh model
        (this target only) by default. Ignored by the paper controller.
    clock : callable, optional
        ``clock() -> s`` on the cameras' timestamp clock, read after every move when the robot
        has no ``still_since_s``.
    on_step : callable, optional
        ``on_step(record)`` with every :class:`StepRecord` as soon as its decision is made, before
        the move it decides is sent (a run journals the steps there); an exception it raises ends
        the call.

    Returns
    -------
    ServoResult
        Never raises for a device's failure: the status says what ended the target (:data:`STATUSES`).
    """
    cfg = config or ServoConfig()
    T_des = as_transform(T_rig_sample_des, "T_rig_sample_des")
    T_base_rig = as_transform(T_base_rig, "T_base_rig")
    T_flange_sample = as_transform(T_flange_sample, "T_flange_sample")
    p_target = np.asarray(p_target_sample, dtype=float).reshape(1, 3)
    p_flange_target = apply(T_flange_sample, p_target)

    T_init = initial_command(T_base_rig, T_des, T_flange_sample)
    T_flange_des = T_init
    finepose = cfg.controller == "finepose"
    model = (error_model if error_model is not None else LocalErrorModel()) if finepose else None
    T_sample_flange = invert(T_flange_sample)
    chi2_limit = float(chi2_dist.isf(cfg.motion_p_false, 6))

    def model_command():
        return T_base_rig @ model.expected_pose_for(T_des, p_target) @ T_sample_flange

    records: list[StepRecord] = []
    steps = restarts = since_restart = 0
    frames = cfg.frames
    T_cmd = model_command() if finepose else T_init
    kind = "initial"
    q = np.full(6, np.nan)
    # "fallback": finepose after a confirmed motion inconsistency at this target — the arm (or the
    # world) does not do what the model and the one-sided approach assume, so the rest of the target
    # uses the paper's direct move and measured correction (Eq. 3), and the model stops learning.
    state = {"remeasurements": 0, "suspect": False, "fallback": False, "stuck": False}
    direct_cfg = replace(cfg, approach_joint=None)

    def move_cfg():
        return direct_cfg if state["fallback"] else cfg

    def finish(status, message="", device="", error=""):
        return ServoResult(status=status, steps=steps, restarts=restarts, records=tuple(records),
                           command=T_cmd, message=message, device=device, error=error,
                           remeasurements=state["remeasurements"])

    def stop_record(decision, T=None):
        records.append(StepRecord(len(records), kind, T_cmd if T is None else T, np.asarray(q, dtype=float),
                                  None, None, 0, frames, np.nan, np.nan, np.nan, np.nan, decision))
        if on_step is not None:
            on_step(records[-1])

    # Freshness state: the robot's "still" time after the current move, every frame used so far.
    moves = 0
    t_still = None
    used_frames: dict[str, int] = {}  # camera -> newest frame id used
    history: list[_Obs] = []  # accepted measurements since the last re-anchoring
    seen_poses: list[tuple[int, np.ndarray]] = []  # (moves before it, pose) of every fresh measurement
    reanchored = 0  # confirmed motion inconsistencies the loop re-anchored on

    def send(T_new, correction=False):
        """Check and send a command (``correction``: from the pose of the previous move of this
        target, see :func:`approach_joints`); returns a ServoResult when the target must end, else None."""
        nonlocal T_cmd, q, moves, t_still
        try:
            _check_command(T_new, T_init, p_flange_target, cfg)
        except SafetyError as exc:
            return finish("unsafe_correction", str(exc))
        T_cmd = T_new
        try:
            q = _move(robot, T_cmd, move_cfg(), correction=correction)
        except KinematicsError as exc:
            stop_record(f"stop: unreachable: {exc}")
            return finish("unreachable", str(exc), device="robot", error=_describe(exc))
        except DeviceError as exc:
            stop_record(f"stop: robot error: {_describe(exc)}")
            return finish("robot_error", f"robot: {_describe(exc)}", device="robot", error=_describe(exc))
        except FineposeError as exc:  # the robot refused the command (its own bounds, limits, ...)
            stop_record(f"stop: robot refused: {exc}")
            return finish("robot_refused", f"robot refused the command: {exc}", device="robot", error=_describe(exc))
        except Exception as exc:  # a driver's RuntimeError, ConnectionError, ValueError, ...
            stop_record(f"stop: robot error: {_describe(exc)}")
            return finish("robot_error", f"robot: {_describe(exc)}", device="robot", error=_describe(exc))
        moves += 1
        try:
            t_still = getattr(robot, "still_since_s", None)
            if t_still is None and clock is not None:
                t_still = clock()
            t_still = None if t_still is None else float(t_still)
        except Exception as exc:  # the robot (or the clock) could not say when it was still
            stop_record(f"stop: robot error: {_describe(exc)}")
            return finish("robot_error", f"robot: still time unavailable: {_describe(exc)}", device="robot",
                          error=_describe(exc))
        return None

    def stale_reason(m: PoseMeasurement):
        """Why ``m`` is not a fresh measurement of the current move, or None."""
        if not m.stamps:
            return "the measurement carries no frame stamps" if cfg.require_stamps else None
        seen = set()
        for st in m.stamps:
            key = (st.camera, st.frame_id)
            if key in seen:
                return f"frame {st.frame_id} of camera {st.camera} is used twice in one measurement"
            seen.add(key)
            if st.frame_id <= used_frames.get(st.camera, -np.inf):
                return (f"frame {st.frame_id} of camera {st.camera} is not newer than frame "
                        f"{used_frames[st.camera]} already used (stale buffer)")
            if t_still is not None and not (st.time_s > t_still):
                return (f"frame {st.frame_id} of camera {st.camera} was taken at {st.time_s:.3f} s, before the "
                        f"robot reported still at {t_still:.3f} s (stale frame)")
        # A frozen sensor repeats an earlier image: its pose repeats an earlier one to rounding (an
        # average of 8 identical frames differs from the single frame by ~1e-16), where a fresh image
        # after a move differs by the camera noise (~1e-6) at least.
        for mv, T_seen in seen_poses:
            if mv < moves and np.max(np.abs(T_seen - m.T_rig_sample)) <= 1e-12:
                return (f"the pose is identical (to 1e-12) to one measured before move {moves} at this target "
                        f"(frozen camera)")
        return None

    def retry() -> bool:
        """True if another measurement may be taken (without moving) after a refused, failed or
        flagged one; counts it."""
        nonlocal kind
        if state["remeasurements_step"] < cfg.remeasure:
            state["remeasurements_step"] += 1
            state["remeasurements"] += 1
            kind = "remeasure"
            return True
        return False

    state["remeasurements_step"] = 0
    out = send(T_cmd)
    if out is not None:
        return out

    pending: _Obs | None = None  # a flagged observation waiting for its confirming re-measurement
    while True:
        # ------------------------------------------------------------ measure
        try:
            m = _as_measurement(measure(frames))
            if m.n_markers < cfg.min_markers:
                raise TrackingError(f"only {m.n_markers} markers measured (need {cfg.min_markers})")
            if not (np.all(np.isfinite(m.T_rig_sample)) and np.all(np.isfinite(m.covariance))):
                raise TrackingError("the measured pose contains NaN")
        except DeviceError as exc:
            stop_record(f"stop: camera error: {_describe(exc)}")
            return finish("camera_error", f"camera: {_describe(exc)}", device="camera", error=_describe(exc))
        except FineposeError as exc:  # TrackingError and any other refusal of the measurement pipeline
            if state["remeasurements_step"] < cfg.remeasure:
                stop_record(f"lost tracking: {exc}; re-measure")
                retry()
                continue
            stop_record(f"stop: lost tracking: {exc}")
            return finish("lost_tracking", str(exc))
        except Exception as exc:  # a camera driver's RuntimeError, ConnectionError, ValueError, ...
            stop_record(f"stop: camera error: {_describe(exc)}")
            return finish("camera_error", f"camera: {_describe(exc)}", device="camera", error=_describe(exc))
        fit_note = ""
        if cfg.fit_check and m.fit_dof > 0 and np.isfinite(m.fit_chi2) \
                and m.fit_chi2 > cfg.fit_ratio_limit * m.fit_dof and chi2_dist.sf(m.fit_chi2, m.fit_dof) < cfg.fit_p_false:
            ratio = float(m.fit_chi2) / m.fit_dof
            m = replace(m, covariance=np.asarray(m.covariance, dtype=float) * ratio)
            state["suspect"] = True
            fit_note = f" [fit chi2 {m.fit_chi2:.0f} on {m.fit_dof} dof: covariance scaled x{ratio:.1f}, suspect]"
        e_pos, e_ang, s_pos, s_ang = _target_stats(m, T_des, p_target)

        def record(decision):
            decision = decision + fit_note
            records.append(StepRecord(len(records), kind, T_cmd, np.asarray(q, dtype=float), m.T_rig_sample,
                                      m.covariance, m.n_markers, m.frames, e_pos, e_ang, s_pos, s_ang, decision))
            if on_step is not None:
                on_step(records[-1])

        # ------------------------------------------------------------ fresh?
        why = stale_reason(m)
        if why is not None:
            state["suspect"] = True  # the camera pipeline is faulty at this target: accept only with margin
            record(f"refused: {why}")
            if retry():
                continue
            return finish("stale_measurement", why)
        for st in m.stamps:
            used_frames[st.camera] = max(used_frames.get(st.camera, -1), st.frame_id)
        seen_poses.append((moves, np.array(m.T_rig_sample, dtype=float)))
        obs = _Obs(m, *_observed_error(m, T_cmd, T_base_rig, T_flange_sample, p_target), move=moves)

        # ------------------------------------------------------------ motion consistent?
        note = ""
        if cfg.motion_check:
            if pending is not None:
                chi2, dpos, _ = _motion_chi2(pending, obs, move_cfg(), 0)
                if chi2 <= chi2_limit:  # confirmed: the world is as measured
                    if reanchored >= cfg.reanchor:
                        record(f"stop: motion inconsistent again after move {moves} ({state['flag']})")
                        return finish("inconsistent_motion",
                                      f"the measured motion disagreed with the commanded one {reanchored + 1} times "
                                      f"at this target (robot not following its commands?): {state['flag']}")
                    # Did the arm not move at all (rather than a bump, a lag)? If the sample did not
                    # move either, that is conclusive: stop. If it covered little of the command, the
                    # next move needs less evidence to show that it still does not (``stuck_z``).
                    f, _ = _covered_fraction(state["flag_ref"], obs, move_cfg())
                    state["stuck"] = bool(cfg.stuck_fraction > 0.0 and f < cfg.stuck_fraction)
                    if state["stuck"]:
                        still = _still_chi2(state["flag_ref"], obs, move_cfg())
                        if chi2_dist.sf(still, 6) >= cfg.stuck_p_still:
                            why = (f"the arm did not move: it covered {f:.2f} of the commanded motion and the sample's "
                                   f"measured motion is consistent with none (chi2 {still:.1f}; {state['flag']})")
                            record(f"stop: {why}")
                            return finish("inconsistent_motion", why)
                    reanchored += 1
                    history = []
                    note = f" (motion inconsistency confirmed: {state['flag']}; re-anchored"
                    if finepose:
                        model.forget()
                        if not state["fallback"]:
                            state["fallback"] = True
                            note += "; fall back to the measured correction (Eq. 3) with direct moves"
                    note += ")"
                # else: the flagged measurement was a bad one; judge this one afresh
                pending = None
            if not note:
                bad = None
                refs = [h for h in (history[-1:] + history[:1]) if h.move < moves]
                for h in refs:
                    chi2, dpos, dang = _motion_chi2(h, obs, move_cfg(), moves - h.move)
                    c_pos = float(np.linalg.norm(obs.p_cmd - h.p_cmd))
                    if chi2 > chi2_limit:
                        bad = (f"measured motion differs from the commanded {c_pos * 1e6:.1f} um by "
                               f"{dpos * 1e6:.1f} um / {np.degrees(dang):.4f} deg (chi2 {chi2:.1f} > {chi2_limit:.1f})")
                        break
                    if state["stuck"]:  # the arm was confirmed not to move here: did it move this time?
                        f, sf = _covered_fraction(h, obs, move_cfg())
                        if f < cfg.stuck_fraction and (1.0 - f) > cfg.stuck_z * sf:
                            bad = (f"the arm covered {f:.2f} (sd {sf:.2f}) of the commanded {c_pos * 1e6:.1f} um "
                                   f"again (below {cfg.stuck_fraction:g}; following rejected at {cfg.stuck_z:g} sd)")
                            break
                if bad is not None:
                    state["flag"], state["flag_ref"] = bad, h
                    state["suspect"] = True
                    record(f"flagged: {bad}")
                    if retry():
                        pending = obs
                        continue
                    return finish("inconsistent_motion", bad)
        history.append(obs)

        # ------------------------------------------------------------ accept, average or correct
        k = max(cfg.confidence_k, cfg.suspect_k) if state["suspect"] else cfg.confidence_k
        if cfg.controller == "paper":
            inside = e_pos + k * s_pos <= cfg.tolerance_pos
            nominal = e_pos <= cfg.tolerance_pos
        else:
            goal = cfg.goal_fraction if since_restart < cfg.settle_steps else 1.0
            inside = (e_pos + k * s_pos <= goal * cfg.tolerance_pos
                      and e_ang + k * s_ang <= goal * cfg.tolerance_ang)
            nominal = e_pos <= goal * cfg.tolerance_pos and e_ang <= goal * cfg.tolerance_ang

        def learn():
            if finepose and not state["fallback"]:
                A = LocalErrorModel.expected_pose(T_base_rig, T_cmd, T_flange_sample)
                if not hasattr(model, "update"):  # a model without change detection
                    model.observe(A, m.T_rig_sample, p_target)
                    return ""
                inn = model.update(A, m.T_rig_sample, p_target, covariance=m.covariance)
                if inn is not None and inn.changed:
                    return f"; model: world changed (innovation chi2 {inn.chi2:.0f}), forgot {inn.forgotten}"
            return ""

        if inside:
            record("accept" + note + learn())
            return finish("converged")
        if nominal and frames < cfg.max_frames:
            record(f"uncertain: average {min(2 * frames, cfg.max_frames)} frames" + note)
            frames = min(2 * frames, cfg.max_frames)
            kind = "remeasure"
            continue
        note += learn()
        if steps >= cfg.max_steps:
            record("stop: step limit" + note)
            return finish("max_steps", f"not within tolerance after {steps} correction steps")
        if since_restart >= cfg.restart_after:
            decision, next_kind = "restart from the initial move", "restart"
            T_new = T_init
            restarts += 1
            since_restart = 0
        else:
            if cfg.controller == "paper" or state["fallback"]:
                # Eq. (3): E = T_flange_des_flange_act; T_new = T_cmd · E⁻¹.
                T_flange_act = T_base_rig @ m.T_rig_sample @ invert(T_flange_sample)
                E = invert(T_flange_des) @ T_flange_act
                T_new = T_cmd @ invert(E)
            else:
                # The local error model, updated with this measurement, gives the command whose
                # expected pose lands on the target (rig frame, relative to the calibrated chain).
                T_new = model_command()
                if cfg.gain < 1.0:
                    D = T_new @ invert(T_cmd)
                    D = transform_from(matrix_from_rotvec(cfg.gain * rotvec_from_matrix(D[:3, :3])),
                                       cfg.gain * D[:3, 3])
                    T_new = D @ T_cmd
            decision, next_kind = "correct", "correction"
            since_restart += 1
        record(decision + note)
        kind = next_kind
        out = send(T_new, correction=next_kind == "correction")
        if out is not None:
            return out
        steps += 1
        frames = cfg.frames
        state["remeasurements_step"] = 0
