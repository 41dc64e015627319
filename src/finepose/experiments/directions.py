"""The same point from many directions: the target point held at the gauge volume while the sample turns.

The reason for a robot at a diffractometer is to measure one location of a sample along many
directions (seed 000, abstract and §1): a strain measurement tilts the sample by ψ and rotates
it by φ about the scattering vector, a texture measurement covers the whole hemisphere. This
experiment holds the target point at the gauge-volume centre and turns the sample through

* **ψ-φ targets**: tilts ψ = 0-90° of the sample's normal away from the scattering vector and
  rotations φ = 0-360° about it, and
* **random-axis targets**: turns of 0-90° about random axes through the target point,

each reached from the previous one in a realistic order (ψ rising, φ sweeping back and forth
within each ψ; random targets after them, each the nearest in orientation to the one before),
with open loop, the paper's Eq. 3 loop and the finepose controller side by side on the same
simulated world; one learned error model per controller across all targets, as a measurement
run would use it.

Geometry (a documented default; the twin has no instrument model yet): the scattering vector
``Q`` is the direction the sample's marker face points at the gauge-volume pose (the sample's
+z seen through the tracker), as a 2θ = 90° instrument with incident beam and detector 45°
either side of the camera axis would have it; so ψ = 0 measures the strain normal to the face.
A target's turn is ``R = Rot(a, ψ) · Rot(n, φ)`` about the target point (rig frame), with ``n``
the sample normal (= ``Q`` at ψ = 0) and ``a`` the horizontal axis perpendicular to ``Q``. The
sample direction measured along ``Q`` is then the one at polar angle ψ, azimuth −φ from the
normal — the same set as ``Rot(Q, φ) · Rot(a, ψ)``, the two differ by a turn about ``Q`` (the
strain measurement's free angle), and this order keeps the wrist in range. For every target the
record gives the swing-twist split of its turn: ``tilt_deg`` (angle between the turned normal
and ``Q``), ``rotation_deg`` (twist about ``Q``) and ``axis`` (unit axis of the whole turn, rig
frame).

The true errors are the twin's: position of the target point against the gauge-volume centre,
orientation against the turn applied to the true desired orientation (the turn is the
instrument's, i.e. the true rig frame's).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import __version__
from ..errors import FineposeError, InputError
from ..geometry import (
    apply,
    matrix_from_rotvec,
    rotation_angle_between,
    rotvec_from_matrix,
    transform_from,
)
from ..servo import ServoConfig, initial_command, servo_to
from ..servo.error_model import LocalErrorModel

__all__ = [
    "CONTROLLERS",
    "DirectionTarget",
    "GaugeCalibration",
    "calibrate_gauge_orientations",
    "gauge_calibration_turns",
    "direction_targets",
    "directions_plan",
    "directions_work_units",
    "run_directions",
    "run_directions_demo",
    "scattering_frame",
    "summarize_directions",
]

CONTROLLERS = ("open_loop", "paper", "finepose")


@dataclass(frozen=True)
class DirectionTarget:
    """One orientation of the sample with the target point at the gauge volume.

    ``R_turn`` is the rotation (rig frame, about the target point) applied to the gauge-volume pose.
    """

    kind: str  # "psi-phi" or "random"
    tilt_deg: float
    rotation_deg: float
    R_turn: np.ndarray = field(repr=False)

    @property
    def turn_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(rotvec_from_matrix(self.R_turn))))

    @property
    def axis(self) -> list:
        rv = rotvec_from_matrix(self.R_turn)
        n = float(np.linalg.norm(rv))
        return (rv / n).tolist() if n > 1e-12 else [0.0, 0.0, 0.0]


def scattering_frame(scene):
    """``(Q, a)``: the default scattering vector and the tilt axis, unit (3,) in the rig frame.

    ``Q`` is the sample normal at the gauge-volume pose; ``a`` is horizontal (perpendicular to
    the robot base's z axis) and perpendicular to ``Q``.
    """
    if scene.T_rig_sample_gauge is None:
        raise InputError("calibrate_gauge_volume() must run before the multi-direction targets are defined")
    Q = scene.T_rig_sample_gauge[:3, 2].copy()
    T_base_rig = scene.T_base_rig_est if scene.T_base_rig_est is not None else scene.T_base_rig_true
    up = T_base_rig[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # base z in the rig frame
    a = np.cross(up, Q)
    if np.linalg.norm(a) < 1e-6:
        a = np.cross([1.0, 0.0, 0.0], Q)
    return Q / np.linalg.norm(Q), a / np.linalg.norm(a)


def _swing_twist(R, Q):
    """Tilt (angle between ``R Q`` and ``Q``) and twist about ``Q`` of the rotation ``R``, degrees."""
    tilt = float(np.degrees(np.arccos(np.clip(Q @ R @ Q, -1.0, 1.0))))
    # twist: R = R_swing · R_twist, R_swing the shortest rotation Q -> R Q
    v = R @ Q
    c = np.cross(Q, v)
    s = float(np.linalg.norm(c))
    if s < 1e-12:
        R_swing = np.eye(3) if Q @ v > 0 else matrix_from_rotvec(np.pi * _perp(Q))
    else:
        R_swing = matrix_from_rotvec(c / s * np.arctan2(s, float(Q @ v)))
    rv = rotvec_from_matrix(R_swing.T @ R)
    twist = float(np.degrees(rv @ Q))
    return tilt, twist % 360.0


def _perp(v):
    p = np.cross(v, [1.0, 0.0, 0.0])
    if np.linalg.norm(p) < 1e-6:
        p = np.cross(v, [0.0, 1.0, 0.0])
    return p / np.linalg.norm(p)


def direction_targets(scene, *, tilts_deg=(0, 15, 30, 45, 60, 75, 90), rotations_deg=tuple(range(0, 360, 45)),
                      n_random: int = 12, max_random_deg: float = 90.0, rng=None) -> list[DirectionTarget]:
    """The experiment's targets in the order they are visited (see the module docstring).

    ``rotations_deg`` is swept forwards at even tilt indices and backwards at odd ones; random
    turns (angle uniform in ``[0, max_random_deg]``, axis uniform on the sphere) follow, each the
    nearest in orientation to the previous target.
    """
    from ..utils import as_rng

    g = as_rng(rng)
    Q, a = scattering_frame(scene)
    out = []
    for i, psi in enumerate(tilts_deg):
        phis = list(rotations_deg) if i % 2 == 0 else list(rotations_deg)[::-1]
        for phi in phis:
            R = matrix_from_rotvec(a * np.radians(psi)) @ matrix_from_rotvec(Q * np.radians(phi))
            t, r = _swing_twist(R, Q)
            out.append(DirectionTarget("psi-phi", t, r, R))
    rand = []
    for _ in range(int(n_random)):
        ax = g.normal(size=3)
        ax /= np.linalg.norm(ax)
        rand.append(matrix_from_rotvec(ax * np.radians(g.uniform(0.0, max_random_deg))))
    last = out[-1].R_turn if out else np.eye(3)
    while rand:
        j = int(np.argmin([rotation_angle_between(R, last) for R in rand]))
        R = rand.pop(j)
        t, r = _swing_twist(R, Q)
        out.append(DirectionTarget("random", t, r, R))
        last = R
    return out


def _desired(scene, target: DirectionTarget, gauge=None) -> np.ndarray:
    """Desired ``T_rig_sample`` (tracker frame): the gauge pose turned by ``R_turn`` about the target point,
    the target point moved by the multi-orientation gauge calibration's offset if one is given."""
    G = scene.T_rig_sample_gauge
    p_t = apply(G, scene.p_target_sample)
    if gauge is not None:
        p_t = p_t + gauge.offset(target.R_turn)
    R = target.R_turn @ G[:3, :3]
    return transform_from(R, p_t - R @ scene.p_target_sample)


@dataclass(frozen=True)
class GaugeCalibration:
    """The gauge-volume centre as the tracker sees it, calibrated at several orientations of the sample.

    The tracker's bias at the target point depends on where the markers sit in the cameras' images
    (docs/servo.md, "Turned samples"), so the centre calibrated at one orientation is off at another.
    ``turns`` (k, 3, 3) are the calibrated turns, ``offsets`` (k, 3) the tracker-frame shift of the
    gauge centre there against the single-orientation calibration (m); :meth:`offset` interpolates
    with Gaussian weights in the rotation angle (``scale`` rad), the nearest one far from all.
    """

    turns: np.ndarray
    offsets: np.ndarray
    scale: float = float(np.radians(20.0))

    def offset(self, R_turn) -> np.ndarray:
        th = np.array([rotation_angle_between(np.asarray(R_turn, float), R) for R in self.turns])
        w = np.exp(-0.5 * (th / self.scale) ** 2)
        if w.sum() < 1e-9:
            return self.offsets[int(np.argmin(th))].copy()
        return (w[:, None] * self.offsets).sum(axis=0) / w.sum()


def gauge_calibration_turns(scene) -> list:
    """Turns at which :func:`calibrate_gauge_orientations` calibrates: φ = 0/90/180/270° at ψ = 0, and
    ψ = 45° and 90° tilts towards four directions (up, down and to either side), each at φ = 0 and 180°."""
    Q, a = scattering_frame(scene)
    turns = [matrix_from_rotvec(Q * np.radians(phi)) for phi in (0, 90, 180, 270)]
    for az in (0, 90, 180, 270):
        axis = matrix_from_rotvec(Q * np.radians(az)) @ a
        for psi in (45, 90):
            for phi in (0, 180):
                turns.append(matrix_from_rotvec(axis * np.radians(psi)) @ matrix_from_rotvec(Q * np.radians(phi)))
    return turns


def calibrate_gauge_orientations(scene, turns=None, *, frames: int = 8, uncertainty_m: float = 0.0,
                                 rng=None) -> GaugeCalibration:
    """Calibrate the gauge-volume centre at several sample orientations (the twin's stand-in for entry scans).

    At every turn the finepose loop brings the target point to the single-orientation gauge target,
    the tracker measures the pose (``frames`` frames), and an independent alignment gives the true
    offset of the target point from the gauge centre (here the twin's truth plus ``uncertainty_m``
    per axis, as :meth:`Scene.calibrate_gauge_volume`). Turns that cannot be reached or tracked are
    left out.
    """
    from ..utils import as_rng

    g = as_rng(rng)
    turns = gauge_calibration_turns(scene) if turns is None else list(turns)
    p0 = apply(scene.T_rig_sample_gauge, scene.p_target_sample)
    kept, offs = [np.eye(3)], [np.zeros(3)]
    for R in turns:
        if rotation_angle_between(R, np.eye(3)) < 1e-9:
            continue
        t = DirectionTarget("calibration", 0.0, 0.0, np.asarray(R, float))
        res = servo_to(scene.robot, scene.measure, _desired(scene, t), T_base_rig=scene.T_base_rig_est,
                       T_flange_sample=scene.T_flange_sample_est, p_target_sample=scene.p_target_sample,
                       config=ServoConfig())
        if res.status in ("lost_tracking", "unreachable", "unsafe_correction"):
            continue
        try:
            m = scene.measure(frames)
        except FineposeError:
            continue
        p_true = apply(scene.true_T_rig_sample(), scene.p_target_sample)
        centre = apply(m.T_rig_sample, scene.p_target_sample) + (scene.gauge_volume_rig - p_true)
        centre = centre + g.normal(scale=uncertainty_m, size=3)
        kept.append(np.asarray(R, float))
        offs.append(centre - p0)
    scene.move_home()
    return GaugeCalibration(np.stack(kept), np.stack(offs))


def _true_error(scene, target: DirectionTarget):
    """True position (m) and angle (rad) errors of the target point at this orientation."""
    T = scene.true_T_rig_sample()
    e = float(np.linalg.norm(apply(T, scene.p_target_sample) - scene.gauge_volume_rig))
    a = float(rotation_angle_between(T[:3, :3], target.R_turn @ scene.R_rig_sample_des_true))
    return e, a


def _config(controller: str, tolerance_pos: float, tolerance_ang: float) -> ServoConfig:
    if controller == "paper":
        return ServoConfig.paper(tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang)
    return ServoConfig(tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang)


def _reach(scene, controller, target, *, tolerance_pos, tolerance_ang, error_model, gauge=None) -> dict:
    T_des = _desired(scene, target, gauge)
    true_steps, markers, measured, last = [], [], [], []
    p_des = apply(T_des, scene.p_target_sample)

    def measure(frames: int):
        m = scene.measure(frames)
        last[:] = [m]
        true_steps.append(_true_error(scene, target)[0])
        markers.append(int(m.n_markers))
        measured.append(float(np.linalg.norm(apply(m.T_rig_sample, scene.p_target_sample) - p_des)))
        return m

    steps = 0
    if controller == "open_loop":
        status = "open_loop"
        try:
            scene.robot.move_pose(initial_command(scene.T_base_rig_est, T_des, scene.T_flange_sample_est))
        except FineposeError:
            status = "unreachable"
        else:
            try:
                measure(scene.frames)
            except FineposeError:
                status = "lost_tracking"
    else:
        res = servo_to(scene.robot, measure, T_des, T_base_rig=scene.T_base_rig_est,
                       T_flange_sample=scene.T_flange_sample_est, p_target_sample=scene.p_target_sample,
                       config=_config(controller, tolerance_pos, tolerance_ang), error_model=error_model)
        status, steps = res.status, res.steps
    e, a = _true_error(scene, target)
    return {
        "kind": target.kind,
        "tilt_deg": float(target.tilt_deg),
        "rotation_deg": float(target.rotation_deg),
        "turn_deg": target.turn_deg,
        "axis": target.axis,
        "status": status,
        "steps": int(steps),
        "error_um": e * 1e6,
        "angle_error_deg": float(np.degrees(a)),
        "initial_error_um": float(true_steps[0] * 1e6) if true_steps else float("nan"),
        "markers": int(markers[-1]) if markers else 0,
        "measured_error_um": float(measured[-1] * 1e6) if measured else float("nan"),
        "step_true_errors_um": [v * 1e6 for v in true_steps],
        "uncertainty": _uncertainty(scene, target, last[0], T_des) if last and gauge is None else None,
    }


def _uncertainty(scene, target: DirectionTarget, m, T_des) -> dict:
    """The achieved error's budget (``Scene.target_uncertainty``, docs/uncertainty.md) with the twin's
    true error vectors beside it (for the coverage check of benchmarks/uncertainty_coverage.py).

    Only for the single-orientation gauge calibration: with ``--gauge-orientations multi`` the
    target's reference is a weighted mix of several gauge measurements, which the budget does not model.
    """
    unc = scene.target_uncertainty(m, T_des).to_dict()
    T = scene.true_T_rig_sample()
    unc["true_error_vector_um"] = ((apply(T, scene.p_target_sample) - scene.gauge_volume_rig) * 1e6).tolist()
    R_des_true = target.R_turn @ scene.R_rig_sample_des_true
    unc["true_angle_vector_deg"] = np.degrees(rotvec_from_matrix(T[:3, :3] @ R_des_true.T)).tolist()
    return unc


def run_directions(scene, targets, *, controllers=CONTROLLERS, tolerance_pos=50e-6,
                   tolerance_ang=float(np.radians(0.05)), error_model_factory=LocalErrorModel,
                   gauge: GaugeCalibration | None = None, progress=None) -> dict:
    """Run every controller over ``targets`` on a calibrated scene; the ``directions`` results dict.

    Each controller starts from the workspace centre and gets one fresh error model
    (``error_model_factory()``), shared by all its targets. With ``gauge`` the targets use the
    gauge centre calibrated at several orientations (:func:`calibrate_gauge_orientations`).
    """
    out = {}
    for c in controllers:
        if c not in CONTROLLERS:
            raise InputError(f"Unknown controller {c!r}. Choose from: " + ", ".join(repr(x) for x in CONTROLLERS))
        scene.move_home()
        model = error_model_factory()
        rows = []
        for t in targets:
            rows.append(_reach(scene, c, t, tolerance_pos=tolerance_pos, tolerance_ang=tolerance_ang,
                               error_model=model, gauge=gauge))
            if progress:
                progress()
        out[c] = {"targets": rows}
    return {"controllers": out}


def summarize_directions(directions: dict, *, tolerance_um: float = 50.0, tolerance_deg: float = 0.05) -> dict:
    """Per controller: tracked fraction, within-tolerance fraction, corrections and errors of tracked targets."""
    out = {}
    for c, d in directions["controllers"].items():
        t = d["targets"]
        tracked = [r for r in t if r["status"] not in ("lost_tracking", "unreachable")]
        err = np.array([r["error_um"] for r in tracked]) if tracked else np.zeros(0)
        ang = np.array([r["angle_error_deg"] for r in tracked]) if tracked else np.zeros(0)
        ok = [(r["error_um"] <= tolerance_um and r["angle_error_deg"] <= tolerance_deg) for r in tracked]
        steps = [r["steps"] for r in tracked]
        out[c] = {
            "targets": len(t),
            "tracked_fraction": len(tracked) / max(len(t), 1),
            "within_tolerance_fraction": float(np.mean(ok)) if ok else 0.0,
            "converged_fraction": float(np.mean([r["status"] == "converged" for r in tracked])) if tracked else 0.0,
            "mean_error_um": float(err.mean()) if err.size else float("nan"),
            "max_error_um": float(err.max()) if err.size else float("nan"),
            "max_angle_error_deg": float(ang.max()) if ang.size else float("nan"),
            "total_steps": int(sum(steps)),
            "max_steps": int(max(steps)) if steps else 0,
            "within_one_correction": float(np.mean([s <= 1 for s in steps])) if steps else 0.0,
            "mean_initial_error_um": float(np.nanmean([r["initial_error_um"] for r in tracked])) if tracked else float("nan"),
        }
    return out


def directions_plan(quick: bool) -> dict:
    """Targets of ``finepose demo --directions`` (``--quick``: 4 tilts x 3 rotations + 4 random)."""
    if quick:
        return {"tilts_deg": (0, 30, 60, 90), "rotations_deg": (0, 120, 240), "n_random": 4}
    return {"tilts_deg": (0, 15, 30, 45, 60, 75, 90), "rotations_deg": tuple(range(0, 360, 45)), "n_random": 12}


def directions_work_units(quick: bool) -> int:
    """Progress ticks of :func:`run_directions_demo`."""
    p = directions_plan(quick)
    return len(CONTROLLERS) * (len(p["tilts_deg"]) * len(p["rotations_deg"]) + p["n_random"])


def run_directions_demo(*, rig: str = "two-camera", seed: int = 0, quick: bool = False, scene_path=None,
                        gauge_orientations: str = "single", progress=None) -> dict:
    """``finepose demo --directions``: build and calibrate the twin, run the multi-direction experiment.

    ``gauge_orientations``: ``"single"`` calibrates the gauge-volume centre at the gauge orientation
    only, as the cube test does; ``"multi"`` at the 20 orientations of :func:`gauge_calibration_turns`
    as well (docs/servo.md: it halves the tracker's orientation-dependent bias on average, but the
    bias changes abruptly where markers enter or leave the view, so the interpolated offsets do not
    lower the worst case).
    Returns the ``results.json`` dictionary; the experiment is under the stable key ``directions``.
    """
    from ..utils import choose

    choose("gauge_orientations", gauge_orientations, ("multi", "single"))
    from ..sim.scene import Scene, load_scene_config
    from .iso_cube import scene_geometry

    t0 = time.perf_counter()
    scene = Scene(load_scene_config(scene_path), rig=rig, seed=seed)
    X, Y, _ = scene.calibrate()
    scene.calibrate_gauge_volume(frames=8)
    plan = directions_plan(quick)
    targets = direction_targets(scene, tilts_deg=plan["tilts_deg"], rotations_deg=plan["rotations_deg"],
                                n_random=plan["n_random"], rng=np.random.default_rng([seed, 19]))
    gauge = calibrate_gauge_orientations(scene) if gauge_orientations == "multi" else None
    directions = run_directions(scene, targets, gauge=gauge, progress=progress)
    directions["gauge_calibration"] = {
        "orientations": 1 if gauge is None else int(len(gauge.turns)),
        "max_offset_um": 0.0 if gauge is None else float(np.linalg.norm(gauge.offsets, axis=1).max() * 1e6),
    }
    Q, a = scattering_frame(scene)
    directions["scattering_vector_rig"] = Q.tolist()
    directions["tilt_axis_rig"] = a.tolist()
    directions["summary"] = summarize_directions(directions)
    return {
        "finepose_version": __version__,
        "experiment": "directions",
        "geometry": scene_geometry(scene),
        "scene": scene.config["scene"]["name"],
        "scene_file": scene.config.source,
        "rig": rig,
        "seed": int(seed),
        "quick": bool(quick),
        "images": False,
        "calibration": {
            "T_base_rig_error_um": float(np.linalg.norm(Y[:3, 3] - scene.T_base_rig_true[:3, 3]) * 1e6),
            "T_base_rig_error_deg": float(np.degrees(rotation_angle_between(Y, scene.T_base_rig_true))),
            "T_flange_sample_error_um": float(np.linalg.norm(X[:3, 3] - scene.T_flange_sample_true[:3, 3]) * 1e6),
            "T_flange_sample_error_deg": float(np.degrees(rotation_angle_between(X, scene.T_flange_sample_true))),
            "rig_refinement": _refinement_summary(scene),
        },
        "directions": directions,
        "elapsed_s": time.perf_counter() - t0,
    }


def _refinement_summary(scene) -> dict | None:
    """The calibration's bundle adjustment in numbers (None when it did not run): views, marker images,
    weighted RMS before and after (units of the detections' σ), σ₀, the markers' RMS σ (µm)."""
    r = scene.rig_refinement
    if r is None:
        return None
    return {"views": int(r.n_views), "observations": int(r.n_observations), "rms_before": float(r.rms_before),
            "rms_after": float(r.rms_after), "sigma0": float(r.sigma0),
            "marker_sigma_um": float(scene.reference_sigma_m * 1e6)}
