"""Seed 000's cube test (§3.2, Figs. 7-13) and ISO 9283 pose accuracy/repeatability, in the twin.

For each cube edge (10, 20, 30, 40 mm) the target point visits the centre and the eight
corners in the order of seed 000 Fig. 7, each reached from the previous one, under three
controllers side by side on the same simulated world:

``open_loop``  the robot alone: the Eq. (2) command from the calibrated transforms;
``paper``      seed 000's Eq. (3) loop;
``finepose``   our loop (finepose.servo).

Targets are defined relative to the instrument's gauge volume as measured by the tracker
(:meth:`Scene.calibrate_gauge_volume`); the twin's truth gives the real error of every final
position; the simulated laser tracker measures them as well (Fig. 10's distance table is
computed from its readings). ISO 9283 AP_P and RP_l come from 30 cycles over P1-P5.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .. import __version__
from ..errors import FineposeError, InputError
from ..geometry import apply, invert
from ..metrics.iso9283 import iso_cube_points, pose_accuracy, pose_repeatability, seed000_cube_points
from ..servo import ServoConfig, initial_command, servo_to
from ..servo.error_model import LocalErrorModel

__all__ = ["CONTROLLERS", "run_cube_test", "run_iso9283", "run_demo", "distance_deviation_table"]

CONTROLLERS = ("open_loop", "paper", "finepose")
CUBE_EDGES_MM = (10.0, 20.0, 30.0, 40.0)


@dataclass
class _Probe:
    """Wraps the scene's measurement so that every step also records the truth (for the report)."""

    scene: object
    offset: np.ndarray
    true_errors: list
    measured_errors: list
    T_des: np.ndarray
    last: object = None

    def __call__(self, frames: int):
        m = self.scene.measure(frames)
        self.last = m
        e, _ = self.scene.true_error(self.offset)
        self.true_errors.append(e)
        p_t = self.scene.p_target_sample
        self.measured_errors.append(float(np.linalg.norm(apply(m.T_rig_sample, p_t) - apply(self.T_des, p_t))))
        return m


def _config(controller: str, tolerance_pos: float, tolerance_ang: float) -> ServoConfig:
    if controller == "paper":
        return ServoConfig.paper(tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang)
    return ServoConfig(tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang)


def _reach(scene, controller: str, offset, *, tolerance_pos: float, tolerance_ang: float, error_model=None,
           uncertainty: bool = True) -> dict:
    """Bring the target point to ``gauge volume + offset`` with one controller; score it."""
    T_des = scene.desired_from_gauge(offset)
    probe = _Probe(scene, np.asarray(offset, float), [], [], T_des)
    status, steps, restarts = "open_loop", 0, 0
    if controller == "open_loop":
        try:
            scene.robot.move_pose(initial_command(scene.T_base_rig_est, T_des, scene.T_flange_sample_est))
            probe(scene.frames)
        except FineposeError as exc:
            status = f"failed: {exc}"
    else:
        res = servo_to(scene.robot, probe, T_des, T_base_rig=scene.T_base_rig_est,
                       T_flange_sample=scene.T_flange_sample_est, p_target_sample=scene.p_target_sample,
                       config=_config(controller, tolerance_pos, tolerance_ang), error_model=error_model)
        status, steps, restarts = res.status, res.steps, res.restarts
    e, a = scene.true_error(offset)
    unc = None
    if uncertainty and probe.last is not None:
        # Uncertainty of the achieved error from the budget (docs/uncertainty.md); the truth
        # beside it lets benchmarks/uncertainty_coverage.py check its coverage.
        ev, av = scene.true_error_vector(offset)
        unc = scene.target_uncertainty(probe.last, T_des).to_dict()
        unc["true_error_vector_um"] = (ev * 1e6).tolist()
        unc["true_angle_vector_deg"] = np.degrees(av).tolist()
    lt = scene.laser_tracker_target()
    robot_error = float(np.linalg.norm(scene.robot.true_pose()[:3, 3] - scene.robot.pose()[:3, 3]))
    if controller == "open_loop":
        converged = e <= tolerance_pos and a <= tolerance_ang
    else:
        converged = status == "converged"
    return {
        "steps": int(steps),
        "restarts": int(restarts),
        "status": status,
        "converged": bool(converged),
        "error_um": e * 1e6,
        "angle_error_deg": float(np.degrees(a)),
        "robot_error_um": robot_error * 1e6,
        "laser_tracker_mm": (lt * 1e3).tolist(),
        "step_errors_um": [v * 1e6 for v in probe.measured_errors],
        "step_true_errors_um": [v * 1e6 for v in probe.true_errors],
        "uncertainty": unc,
    }


def distance_deviation_table(points_measured, points_nominal) -> np.ndarray:
    """Seed 000 Fig. 10: measured minus nominal distance between every pair of points, (n, n) metres."""
    A = np.asarray(points_measured, dtype=float)
    B = np.asarray(points_nominal, dtype=float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise InputError(f"points: expected two (n, 3) arrays of the same shape, got {A.shape} and {B.shape}")
    dA = np.linalg.norm(A[:, None] - A[None], axis=2)
    dB = np.linalg.norm(B[:, None] - B[None], axis=2)
    return dA - dB


def _tracker_errors(lt_points_m: np.ndarray, nominal_m: np.ndarray) -> np.ndarray:
    """Per-point error as the laser tracker reports it: its readings best-fitted (Kabsch) onto the
    nominal cube, as a metrologist registers a tracker without a common frame."""
    from ..geometry import kabsch

    fit = kabsch(lt_points_m, nominal_m)
    return fit.residuals


def run_cube_test(scene, *, edges_mm=CUBE_EDGES_MM, controllers=CONTROLLERS, tolerance_pos=50e-6,
                  tolerance_ang=np.radians(0.05), progress=None) -> dict:
    """Run the cube test on a calibrated scene (see module docstring); returns the ``controllers`` dict."""
    out = {}
    for c in controllers:
        if c not in CONTROLLERS:
            raise InputError(f"Unknown controller {c!r}. Choose from: " + ", ".join(repr(x) for x in CONTROLLERS))
        cubes = []
        model = LocalErrorModel()  # finepose learns the arm's error over the whole test
        for edge in edges_mm:
            offsets = seed000_cube_points(np.zeros(3), edge * 1e-3)
            pts = []
            for i, off in enumerate(offsets):
                r = _reach(scene, c, off, tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang,
                           error_model=model)
                r["index"] = i
                pts.append(r)
                if progress:
                    progress()
            lt = np.array([p["laser_tracker_mm"] for p in pts]) * 1e-3
            terr = _tracker_errors(lt, offsets)
            for p, t in zip(pts, terr):
                p["tracker_error_um"] = float(t * 1e6)
            errs = np.array([p["error_um"] for p in pts])
            cubes.append({
                "edge_mm": float(edge),
                "mean_error_um": float(errs.mean()),
                "max_error_um": float(errs.max()),
                "mean_angle_error_deg": float(np.mean([p["angle_error_deg"] for p in pts])),
                "converged_fraction": float(np.mean([p["converged"] for p in pts])),
                "distance_deviation_um": (distance_deviation_table(lt, offsets) * 1e6).tolist(),
                "points": pts,
            })
        out[c] = {"cubes": cubes}
    return out


def run_iso9283(scene, *, edge_mm: float = 40.0, cycles: int = 30, controllers=("open_loop", "finepose"),
                tolerance_pos=50e-6, tolerance_ang=np.radians(0.05), progress=None) -> dict:
    """ISO 9283 AP_P and RP_l over P1-P5 of a cube of ``edge_mm``; worst position reported, all listed."""
    offsets = iso_cube_points(np.zeros(3), edge_mm * 1e-3)
    out = {}
    for c in controllers:
        model = LocalErrorModel()
        attained = np.zeros((cycles, len(offsets), 3))
        lt = np.zeros_like(attained)
        for k in range(cycles):
            for j, off in enumerate(offsets):
                _reach(scene, c, off, tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang, error_model=model,
                       uncertainty=False)
                attained[k, j] = scene.true_target_rig()
                lt[k, j] = scene.laser_tracker_target()
                if progress:
                    progress()
        ap = [pose_accuracy(attained[:, j], scene.gauge_volume_rig + offsets[j]) for j in range(len(offsets))]
        rp = [pose_repeatability(attained[:, j]) for j in range(len(offsets))]
        rp_lt = [pose_repeatability(lt[:, j]) for j in range(len(offsets))]
        out[c] = {
            "AP_um": float(max(ap) * 1e6),
            "RP_um": float(max(rp) * 1e6),
            "RP_laser_tracker_um": float(max(rp_lt) * 1e6),
            "per_position": [{"position": f"P{j + 1}", "AP_um": a * 1e6, "RP_um": r * 1e6, "RP_laser_tracker_um": t * 1e6}
                             for j, (a, r, t) in enumerate(zip(ap, rp, rp_lt))],
            "edge_mm": float(edge_mm),
            "cycles": int(cycles),
        }
    return out


def demo_plan(quick: bool, images: bool) -> dict:
    """What :func:`run_demo` runs: cube edges, ISO cycles and calibration overrides.

    With ``images`` every measurement renders and detects camera images (~0.6 s for two
    cameras), so the image demo calibrates from fewer single-frame poses and runs fewer ISO
    cycles; ``quick`` keeps it to the 10 mm cube.
    """
    if images:
        # the cube test only translates: the image demo renders the bare plate (the holder's 56 markers
        # would cost 4x the rendering and detection; the image path does track them, docs/servo.md)
        return {"edges": (10.0,) if quick else CUBE_EDGES_MM, "cycles": 2 if quick else 10,
                "calibration": {"poses": 8 if quick else 15, "frames": 1, "refinement_poses": 0 if quick else 8},
                "sample": {"holder": "none"}}
    return {"edges": (10.0, 40.0) if quick else CUBE_EDGES_MM, "cycles": 3 if quick else 30, "calibration": {}}


def run_demo(*, rig: str | None = None, seed: int | None = None, quick: bool = False, scene_path=None,
             progress=None, images: bool = False, overrides: dict | None = None, robot_from_scene=None) -> dict:
    """The whole sequence behind ``finepose demo``: build the twin, calibrate, cube test, ISO 9283.

    ``rig`` and ``seed`` override the scene file's ``rig.preset`` and ``scene.seed`` only when
    given (None: the file's value, or the default when the file has none); ``overrides``
    (``{section: {key: value}}``) override any other key. ``robot_from_scene(scene) -> Robot``,
    if given, replaces the twin's robot (``--hardware``: a device robot the twin follows,
    :class:`finepose.hardware.MirroredRobot`). Returns the ``results.json`` dictionary (stable
    keys, see docs/servo.md); ``"config"`` is the effective configuration and
    ``"config_sources"`` says which keys came from the file or an override.
    """
    from ..sim.scene import Scene, load_scene_config

    t0 = time.perf_counter()
    plan = demo_plan(quick, images)
    ov: dict = {}
    if plan["calibration"]:
        ov["calibration"] = dict(plan["calibration"])
    if plan.get("sample"):
        ov["sample"] = dict(plan["sample"])
    for section, keys in (overrides or {}).items():
        ov.setdefault(section, {}).update(keys)
    if rig is not None:
        ov.setdefault("rig", {})["preset"] = rig
    if seed is not None:
        ov.setdefault("scene", {})["seed"] = seed
    cfg = load_scene_config(scene_path, overrides=ov or None)
    scene = Scene(cfg, images=images)
    if robot_from_scene is not None:
        scene.robot = robot_from_scene(scene)
    X, Y, info = scene.calibrate()
    scene.calibrate_gauge_volume(frames=2 if images else 8)
    edges, cycles = plan["edges"], plan["cycles"]
    cubes = run_cube_test(scene, edges_mm=edges, progress=progress)
    iso = run_iso9283(scene, cycles=cycles, progress=progress)
    from ..geometry import rotation_angle_between

    return {
        "finepose_version": __version__,
        "geometry": scene_geometry(scene),
        "scene": scene.config["scene"]["name"],
        "scene_file": scene.config.source,
        "rig": scene.rig_name,
        "seed": int(scene.seed),
        "config": scene.config.data,
        "config_sources": dict(sorted(scene.config.sources.items())),
        "quick": bool(quick),
        "images": bool(images),
        "calibration": {
            "poses": int(len(info.residuals_position)) if hasattr(info, "residuals_position") else None,
            "T_base_rig_error_um": float(np.linalg.norm(Y[:3, 3] - scene.T_base_rig_true[:3, 3]) * 1e6),
            "T_base_rig_error_deg": float(np.degrees(rotation_angle_between(Y, scene.T_base_rig_true))),
            "T_flange_sample_error_um": float(np.linalg.norm(X[:3, 3] - scene.T_flange_sample_true[:3, 3]) * 1e6),
            "T_flange_sample_error_deg": float(np.degrees(rotation_angle_between(X, scene.T_flange_sample_true))),
        },
        "controllers": cubes,
        "iso9283": iso,
        "elapsed_s": time.perf_counter() - t0,
    }


def scene_geometry(scene) -> dict:
    """Where things are, in the robot base frame (mm), for the 3D picture of the report."""
    from ..robot.errors_model import _chain
    from ..robot.kinematics import theta_from_joints

    arm = scene.robot.arm
    frames = _chain(arm, theta_from_joints(arm, scene.robot.joints()))
    pts = [np.zeros(3)] + [F[:3, 3] for F in frames[1::2]]
    T_base_sample = scene.robot.true_pose() @ scene.T_flange_sample_true
    cams = []
    for cam in scene.rig_true:
        T_base_cam = scene.T_base_rig_true @ invert(cam.T_cam_rig)
        cams.append({"name": cam.name, "centre_mm": (T_base_cam[:3, 3] * 1e3).tolist(),
                     "axis": T_base_cam[:3, 2].tolist()})
    T_base_tracker = scene.T_base_rig_true @ invert(scene.T_tracker_rig)
    return {
        "robot_points_mm": (np.array(pts) * 1e3).tolist(),
        "markers_mm": (apply(T_base_sample, scene.P_sample_true) * 1e3).tolist(),
        "cameras": cams,
        "laser_tracker_mm": (T_base_tracker[:3, 3] * 1e3).tolist(),
        "workspace_centre_mm": (scene.T_base_rig_true[:3, 3] * 1e3).tolist(),
    }


def demo_work_units(quick: bool, images: bool = False) -> int:
    """Number of progress ticks :func:`run_demo` makes (for a progress bar)."""
    plan = demo_plan(quick, images)
    return len(CONTROLLERS) * len(plan["edges"]) * 9 + 2 * plan["cycles"] * 5



