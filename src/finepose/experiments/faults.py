"""Injected faults × both servo controllers × several targets, in the twin (issue 18).

For every seed the twin is built and calibrated, the finepose error model learns the arm over
a warm-up run (the 10 mm cube, no faults), and the world is frozen as a snapshot. Every trial
then starts from a copy of that snapshot: the robot goes to one target of the 20 mm cube with
one controller while one fault of :mod:`finepose.sim.faults` is switched on mid-run (from the
target's initial move, or after its first measurement so that it hits the corrections; see
:data:`FAULT_CLASSES`). Both controllers therefore meet exactly the same world, the same fault and the
same draw of noise up to the point where their commands differ.

Each trial is scored against the truth: the final true error of the target point, whether the
loop claimed success (``converged``) while the true error is beyond the tolerance (a *false
converged*), exceptions that escaped :func:`~finepose.servo.servo_to`, and every command the
robot received (finite, inside the joint limits, and within the loop's safety bound of the
initial Eq. (2) command, plus the approach move's own offset).
"""

from __future__ import annotations

import copy
import time
from dataclasses import replace

import numpy as np

from ..geometry import apply, rotation_angle_between
from ..metrics.iso9283 import seed000_cube_points
from ..servo import ServoConfig, initial_command, servo_to
from ..servo.error_model import LocalErrorModel

__all__ = ["FAULT_CLASSES", "fault_snapshot", "fault_targets", "fault_trial", "run_fault_experiment", "step_comparison",
           "summarize"]

#: Fault classes of the experiment: name -> options of :meth:`Scene.inject_fault` (None: no fault).
#: ``after_measurements`` 0: the fault acts from the target's initial move on (the bump happens
#: during that move); 1: after the first measurement, i.e. on the corrections (a robot that lags or
#: stops, a camera that freezes mid-run).
FAULT_CLASSES = {
    "none": None,
    "stale_frame": {"kind": "stale_frame", "after_measurements": 0},
    "stale_frame_mid": {"kind": "stale_frame", "after_measurements": 1},
    "frozen_camera": {"kind": "frozen_camera", "after_measurements": 1},
    "ghost_0.8px": {"kind": "ghost", "ghost_px": 0.8, "after_measurements": 0},
    "dropped_frames_30%": {"kind": "dropped_frames", "drop_rate": 0.3, "after_measurements": 0},
    "bump_0.3mm": {"kind": "bump", "bump_mm": 0.3, "after_measurements": 0},
    "bump_1.5mm_0.5deg": {"kind": "bump", "bump_mm": 1.5, "bump_deg": 0.5, "after_measurements": 0},
    "robot_lag_50%": {"kind": "robot_lag", "lag_fraction": 0.5, "after_measurements": 1},
    "robot_stuck": {"kind": "robot_stuck", "after_measurements": 1},
    "robot_RuntimeError": {"kind": "robot_exception", "error": "RuntimeError", "after_measurements": 0},
    "robot_ConnectionError": {"kind": "robot_exception", "error": "ConnectionError", "after_measurements": 1},
    "robot_ValueError": {"kind": "robot_exception", "error": "ValueError", "after_measurements": 0},
    "camera_RuntimeError": {"kind": "camera_exception", "error": "RuntimeError", "after_measurements": 0},
    "camera_ConnectionError": {"kind": "camera_exception", "error": "ConnectionError", "after_measurements": 1},
    "camera_ValueError": {"kind": "camera_exception", "error": "ValueError", "after_measurements": 0},
}

#: Scenarios. ``learned``: the finepose model has learned the arm over the warm-up, as in the cube
#: test (the acceptance scenario). ``fresh_model``: finepose starts every target with an empty model
#: (so it too starts from the Eq. (2) command and most targets need corrections; with its 45 % goal
#: window it then makes more corrections than the paper's loop with no fault at all: 1.00 against
#: 0.40 per target on the pair, 0.50 against 0.20 on six cameras; compare fault classes there by
#: their fault-induced extra steps, :func:`step_comparison`).
SCENARIOS = ("learned", "fresh_model")

_CONTROLLERS = ("paper", "finepose")


class _CommandLog:
    """Wraps the robot the loop drives: records every command it is sent, then passes it on."""

    def __init__(self, robot):
        self._robot = robot
        self.poses: list[np.ndarray] = []
        self.joint_commands: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._robot, name)

    def move_pose(self, T_base_flange, *, near=None):
        self.poses.append(np.array(T_base_flange, dtype=float))
        return self._robot.move_pose(T_base_flange, near=near)

    def move_joints(self, q):
        self.joint_commands.append(np.array(q, dtype=float))
        return self._robot.move_joints(q)


def _unsafe_commands(log: _CommandLog, arm, T_init, p_flange_target, cfg: ServoConfig) -> int:
    """Commands beyond the loop's safety bound (NaN, joint limits, too far from ``T_init``)."""
    approach = 0.0 if cfg.approach_joint is None else _approach_offset(arm, T_init, cfg.approach_joint)
    p0 = apply(T_init, p_flange_target)[0]
    bad = 0
    for T in log.poses:
        ok = np.all(np.isfinite(T))
        ok = ok and np.linalg.norm(apply(T, p_flange_target)[0] - p0) <= cfg.max_correction_pos + 1e-9
        ok = ok and rotation_angle_between(T, T_init) <= cfg.max_correction_ang + 1e-9
        bad += not ok
    ang_extra = 0.0 if cfg.approach_joint is None else 6 * cfg.approach_joint
    for q in log.joint_commands:
        ok = bool(np.all(np.isfinite(q)) and arm.within_limits(q))
        if ok:
            T = arm.forward(q)
            ok = (np.linalg.norm(apply(T, p_flange_target)[0] - p0) <= cfg.max_correction_pos + approach + 1e-9
                  and rotation_angle_between(T, T_init) <= cfg.max_correction_ang + ang_extra + 1e-9)
        bad += not ok
    return bad


def _approach_offset(arm, T_init, approach_joint: float) -> float:
    """Bound on how far the approach move (every joint ``approach_joint`` below its target) moves
    the flange: the sum over joints of the angle times the joint's distance to the flange, m."""
    q = arm.inverse_nearest(T_init, arm.home)
    if not np.all(np.isfinite(q)):
        return 2e-3
    return float(np.linalg.norm(arm.forward(q - approach_joint)[:3, 3] - arm.forward(q)[:3, 3])) + 0.2e-3


def _config(controller: str) -> ServoConfig:
    return ServoConfig.paper() if controller == "paper" else ServoConfig()


def fault_snapshot(seed: int, rig: str = "two-camera"):
    """The world every trial of ``seed`` starts from: ``(scene, model)``, the twin calibrated (arm and
    gauge volume) and the finepose model after learning the arm over the 10 mm cube (no faults)."""
    from ..sim.scene import Scene

    scene = Scene(rig=rig, seed=seed)
    scene.calibrate()
    scene.calibrate_gauge_volume()
    model = LocalErrorModel()
    for off in seed000_cube_points(np.zeros(3), 10e-3):  # warm-up: the model learns the arm
        servo_to(scene.robot, scene.measure, scene.desired_from_gauge(off), T_base_rig=scene.T_base_rig_est,
                 T_flange_sample=scene.T_flange_sample_est, p_target_sample=scene.p_target_sample,
                 config=ServoConfig(), error_model=model)
    return scene, model


def fault_trial(base_scene, base_model, controller: str, fault: str, offset, *, scenario: str = "learned",
                fault_seed=0, checks: bool = True, config: ServoConfig | None = None) -> dict:
    """One trial: a copy of the snapshot ``(base_scene, base_model)``, ``fault`` switched on, ``controller``
    servoing to ``offset`` (m, from the gauge volume); ``config`` replaces the controller's default
    :class:`ServoConfig`. Returns the trial's record (see :func:`run_fault_experiment`)."""
    scene = copy.deepcopy(base_scene)
    learned = scenario == "learned"
    model = None if controller != "finepose" else (copy.deepcopy(base_model) if learned else LocalErrorModel())
    cfg = _config(controller) if config is None else config
    measure = scene.measure
    if not checks:  # the loop as it was before issue 18: no stamps, no motion test, no change detection
        cfg = replace(cfg, motion_check=False, fit_check=False)
        if model is not None:
            model.change_p_false = 0.0  # limit = inf: never forgets

        def measure_unstamped(frames):
            return replace(scene.measure(frames), stamps=())

        measure = measure_unstamped
    T_des = scene.desired_from_gauge(offset)
    opts = FAULT_CLASSES[fault]
    injected = None
    if opts is not None:
        injected = scene.inject_fault(**opts, rng=np.random.default_rng(fault_seed))
    log = _CommandLog(scene.robot)
    T_init = initial_command(scene.T_base_rig_est, T_des, scene.T_flange_sample_est)
    p_ft = apply(scene.T_flange_sample_est, scene.p_target_sample[None])
    escaped = ""
    t0 = time.perf_counter()
    try:
        res = servo_to(log, measure, T_des, T_base_rig=scene.T_base_rig_est,
                       T_flange_sample=scene.T_flange_sample_est, p_target_sample=scene.p_target_sample,
                       config=cfg, error_model=model)
        status, steps, remeas, device, error = res.status, res.steps, res.remeasurements, res.device, res.error
    except Exception as exc:  # an escaped exception is a failure of the loop: count it, do not hide it
        escaped = f"{type(exc).__name__}: {exc}"
        status, steps, remeas, device, error = "escaped", 0, 0, "", escaped
    dt = time.perf_counter() - t0
    e, a = scene.true_error(offset)
    converged = status == "converged"
    beyond = e > cfg.tolerance_pos or (controller == "finepose" and a > cfg.tolerance_ang)
    return {
        "scenario": scenario,
        "fault": fault,
        "controller": controller,
        "offset_mm": (np.asarray(offset) * 1e3).tolist(),
        "status": status,
        "device": device,
        "error": error,
        "steps": int(steps),
        "remeasurements": int(remeas),
        "converged": converged,
        "false_converged": bool(converged and beyond),
        "error_um": e * 1e6,
        "angle_error_deg": float(np.degrees(a)),
        "escaped": escaped,
        "commands": len(log.poses) + len(log.joint_commands),
        "unsafe_commands": _unsafe_commands(log, scene.robot.arm, T_init, p_ft, cfg),
        "fault_acted": int(injected.fired) if injected is not None else 0,
        "elapsed_s": dt,
    }


def run_fault_experiment(*, seeds=(0, 1), rig: str = "two-camera", targets: int = 5, faults=None,
                         scenarios=SCENARIOS, checks: bool = True, progress=None) -> dict:
    """Run every fault class × both controllers × ``targets`` targets × ``seeds`` × ``scenarios``.

    ``checks=False`` runs the loop without the issue-18 defences (frame stamps stripped, motion
    test off, no change detection in the model; device exceptions are still contained) to show
    what each fault does to an unguarded loop.

    Returns ``{"trials": [...], "summary": {scenario: {fault: {controller: {...}}}}, "steps": {...}, ...}``
    (see :func:`summarize` and :func:`step_comparison`).
    """
    names = list(FAULT_CLASSES) if faults is None else list(faults)
    for n in names:
        if n not in FAULT_CLASSES:
            from ..errors import InputError

            raise InputError(f"Unknown fault class {n!r}. Choose from: " + ", ".join(repr(k) for k in FAULT_CLASSES))
    offsets = fault_targets(targets)
    trials = []
    for seed in seeds:
        scene, model = fault_snapshot(seed, rig)
        for scenario in scenarios:
            # the fault's own random stream is named by the scenario's and the class's place in
            # SCENARIOS and FAULT_CLASSES, not in this call's lists: a run of a subset
            # (--scenarios fresh_model, --faults robot_stuck) repeats the full run's trials exactly
            si = SCENARIOS.index(scenario) if scenario in SCENARIOS else len(SCENARIOS)
            for fault in names:
                fi = list(FAULT_CLASSES).index(fault)
                for ti, off in enumerate(offsets):
                    for c in _CONTROLLERS:
                        r = fault_trial(scene, model, c, fault, off, scenario=scenario,
                                        fault_seed=[seed, si, fi, ti], checks=checks)
                        r["seed"], r["target"] = int(seed), int(ti)
                        trials.append(r)
                        if progress:
                            progress()
    return {"rig": rig, "seeds": [int(s) for s in seeds], "targets": int(targets), "scenarios": list(scenarios),
            "checks": bool(checks),
            "trials": trials, "summary": summarize(trials), "steps": step_comparison(trials)}


def fault_targets(targets: int = 5) -> np.ndarray:
    """The experiment's targets ``(targets, 3)`` m: the first points of the 20 mm cube (seed 000 Fig. 7
    order) around the gauge volume."""
    return seed000_cube_points(np.zeros(3), 20e-3)[:targets]


def summarize(trials) -> dict:
    """Per scenario, fault class and controller: trials, statuses, false converged, escaped, unsafe
    commands, mean/max steps, re-measurements, mean/max true error."""
    out: dict = {}
    for r in trials:
        d = out.setdefault(r["scenario"], {}).setdefault(r["fault"], {}).setdefault(r["controller"], {
            "trials": 0, "converged": 0, "false_converged": 0, "escaped": 0, "unsafe_commands": 0,
            "statuses": {}, "steps": [], "errors_um": [], "remeasurements": 0})
        d["trials"] += 1
        d["converged"] += r["converged"]
        d["false_converged"] += r["false_converged"]
        d["escaped"] += bool(r["escaped"])
        d["unsafe_commands"] += r["unsafe_commands"]
        d["statuses"][r["status"]] = d["statuses"].get(r["status"], 0) + 1
        d["steps"].append(r["steps"])
        d["errors_um"].append(r["error_um"])
        d["remeasurements"] += r["remeasurements"]
    for per in (p for sc in out.values() for p in sc.values()):
        for d in per.values():
            steps, errs = np.array(d.pop("steps")), np.array(d.pop("errors_um"))
            d["mean_steps"] = float(steps.mean())
            d["max_steps"] = int(steps.max())
            d["mean_error_um"] = float(errs.mean())
            d["max_error_um"] = float(errs.max())
    return out


def step_comparison(trials) -> dict:
    """Per scenario and fault class, the two step comparisons of finepose against the paper's loop.

    ``{scenario: {fault: {"paper_steps", "finepose_steps", "steps_ok", "paper_extra", "finepose_extra",
    "extra_ok", "pairs"}}}``: the mean correction steps of each controller, and the mean *fault-induced
    extra* steps — a trial's steps minus the same controller's steps at the same seed, target and
    scenario without a fault (class ``none``, which must be among the trials), averaged over the
    ``pairs`` targets both have. ``steps_ok``: finepose ≤ paper; ``extra_ok``: finepose's extra ≤ the
    paper's, a negative mean (a fault that ends targets early, e.g. a device exception at the first
    move, saves steps on average) counted as no extra. Classes without a no-fault partner get
    ``None`` extras."""
    base: dict = {}
    for r in trials:
        if r["fault"] == "none":
            base[(r["scenario"], r["controller"], r.get("seed"), r.get("target"))] = r["steps"]
    acc: dict = {}
    for r in trials:
        a = acc.setdefault(r["scenario"], {}).setdefault(r["fault"], {"paper": [], "finepose": [],
                                                                      "paper_x": [], "finepose_x": []})
        c = r["controller"]
        a[c].append(r["steps"])
        b = base.get((r["scenario"], c, r.get("seed"), r.get("target")))
        if b is not None:
            a[c + "_x"].append(r["steps"] - b)
    out: dict = {}
    for sc, per in acc.items():
        for fault, a in per.items():
            ps, fs = float(np.mean(a["paper"])), float(np.mean(a["finepose"]))
            paired = len(a["paper_x"]) == len(a["paper"]) and len(a["finepose_x"]) == len(a["finepose"])
            px = float(np.mean(a["paper_x"])) if paired else None
            fx = float(np.mean(a["finepose_x"])) if paired else None
            out.setdefault(sc, {})[fault] = {
                "paper_steps": ps, "finepose_steps": fs, "steps_ok": bool(fs <= ps),
                "paper_extra": px, "finepose_extra": fx,
                "extra_ok": None if px is None else bool(max(fx, 0.0) <= max(px, 0.0)),
                "pairs": len(a["finepose_x"]) if paired else 0}
    return out
