"""The digital-twin scene: robot, cameras, sample, laser tracker, and the truth behind them.

A :class:`Scene` is built from a TOML file (``finepose/scenes/stress-spec.toml`` is the
default, seed 000's STRESS-SPEC set-up). It owns the *true* world — the real arm (nominal
model plus :class:`~finepose.robot.ErrorModel`), the true camera rig, the true marker
positions, ``T_base_rig`` and ``T_flange_sample`` — and hands the servo side only what a
real system would have:

* a :class:`~finepose.robot.SimulatedRobot` whose controller knows the nominal model;
* a :class:`~finepose.tracking.Tracker` built on the *estimated* rig (the true one with a
  calibration error) and on the *scanned* reference markers (true ones plus scan error);
* ``T_base_rig`` and ``T_flange_sample`` *estimated* by running the robot-world/hand-eye
  calibration in the twin (:meth:`Scene.calibrate`: robot to N poses, the tracker measures,
  :func:`~finepose.calibration.solve_axyb`).

Truth is reached only through methods named ``true_*``; the experiments use them to score.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError, TrackingError
from ..geometry import (
    apply,
    chordal_mean,
    invert,
    matrix_from_rotvec,
    rotation_between_vectors,
    transform_from,
    transform_from_rotvec,
)
from ..utils import as_rng
from ..validate import bounded_int, check_keys, number, numbers, parse_toml, read_text, suggest

__all__ = ["Scene", "SceneConfig", "load_scene_config", "default_scene_path", "facing_rotation", "usable_detections"]

RIGS = {"two-camera": "seed000-pair", "six-camera": "six-camera"}

_DEFAULTS = {
    "scene": {"name": "stress-spec", "seed": 0},
    "robot": {"preset": "tx2-60l", "errors": "default", "error_scale": 1.0, "payload_kg": 1.5,
              "payload_com_mm": [0.0, 0.0, 60.0], "max_translation_step_mm": 200.0,
              "repeatability_scale": 1.0},
    "rig": {"preset": "two-camera", "calibration_error": "default", "workspace_centre_base_mm": [550.0, 0.0, 450.0],
            "drift_um_per_h": [0.0, 0.0, 0.0], "drift_deg_per_h": [0.0, 0.0, 0.0]},
    "sample": {"size_mm": [100.0, 75.0, 10.0], "markers": 20, "side_fraction": 0.15,
               "diameter_range_mm": [0.5, 4.0], "min_separation_mm": 6.0, "scan_error_um": 8.0,
               "flange_offset_mm": [0.0, 0.0, 80.0], "flange_rotvec_deg": [0.0, 0.0, 10.0],
               "target_mm": [0.0, 0.0, 5.0], "holder": "ring"},
    "tracker": {"tolerance_um": 60.0, "frames": 1},
    "laser_tracker": {"model": "laser-tracker", "distance_m": 2.0},
    "calibration": {"poses": 20, "rotation_deg": 30.0, "translation_mm": 50.0, "frames": 4,
                    "cad_error_mm": 3.0, "cad_error_deg": 1.0, "rig_refinement": "markers",
                    "refinement_poses": 16, "refinement_tilt_deg": [45.0, 90.0]},
}


def default_scene_path() -> Path:
    """Path of the shipped default scene file (``stress-spec.toml``)."""
    return Path(str(resources.files("finepose") / "scenes" / "stress-spec.toml"))


# Physical ranges of the numeric keys (file units, as in the key names). Counts have upper
# bounds so that no scene file can make a command run for hours (calibration.poses = 1e8).
_RANGES = {
    "scene.seed": (0, 2**63 - 1),
    "robot.error_scale": (0.0, 100.0),
    "robot.payload_kg": (0.0, 100.0),
    "robot.payload_com_mm": (-2000.0, 2000.0),
    "robot.max_translation_step_mm": (0.001, 2000.0),
    "robot.repeatability_scale": (0.0, 100.0),
    "rig.workspace_centre_base_mm": (-5000.0, 5000.0),
    "sample.size_mm": (1.0, 2000.0),
    "sample.markers": (3, 200),
    "sample.side_fraction": (0.0, 1.0),
    "sample.diameter_range_mm": (0.01, 100.0),
    "sample.min_separation_mm": (0.0, 500.0),
    "sample.scan_error_um": (0.0, 1000.0),
    "sample.flange_offset_mm": (-2000.0, 2000.0),
    "sample.flange_rotvec_deg": (-360.0, 360.0),
    "sample.target_mm": (-2000.0, 2000.0),
    "tracker.tolerance_um": (0.001, 100000.0),
    "tracker.frames": (1, 100),
    "laser_tracker.distance_m": (0.1, 100.0),
    "calibration.poses": (3, 1000),
    "calibration.rotation_deg": (0.0, 90.0),
    "calibration.translation_mm": (0.0, 1000.0),
    "calibration.frames": (1, 100),
    "calibration.cad_error_mm": (0.0, 100.0),
    "calibration.cad_error_deg": (0.0, 45.0),
    "calibration.refinement_poses": (0, 1000),
    "calibration.refinement_tilt_deg": (0.0, 90.0),
}
_CHOICES = {
    "rig.preset": tuple(RIGS),
    "rig.calibration_error": ("default", "none"),
    "robot.errors": ("default", "ideal"),
    "sample.holder": ("ring", "none"),
    "calibration.rig_refinement": ("markers", "none"),
}


def _merge(defaults: dict, given: dict, where: str, sources: dict | None = None, origin: str = "file") -> dict:
    """``defaults`` updated by ``given`` (checked: keys, types, ranges); ``sources`` records
    ``"section.key" -> origin`` for every key ``given`` sets."""
    if not isinstance(given, dict):
        raise FileFormatError(f"{where}: expected tables at the top level")
    for section in given:
        if section not in defaults:
            raise FileFormatError(f"{where}: unknown section [{section}]{suggest(section, defaults)}. "
                                  "Valid sections: " + ", ".join(defaults))
    out = {}
    for section, keys in defaults.items():
        sec = dict(keys)
        user = given.get(section, {})
        if not isinstance(user, dict):
            raise FileFormatError(f"{where}: [{section}] must be a table, got {user!r}")
        check_keys(user, keys, where, prefix=f"{section}.")
        for k, v in user.items():
            name = f"{section}.{k}"
            default = keys[k]
            lo, hi = _RANGES.get(name, (None, None))
            if isinstance(default, list):
                v = numbers(v, len(default), name, where, lo=lo, hi=hi)
            elif isinstance(default, str):
                if not isinstance(v, str):
                    raise FileFormatError(f"{where}: {name} must be a string, got {v!r}")
                if name in _CHOICES and v not in _CHOICES[name]:
                    raise FileFormatError(f"{where}: {name} must be one of {', '.join(map(repr, _CHOICES[name]))}, "
                                          f"got {v!r}{suggest(v, _CHOICES[name])}")
            elif isinstance(default, int):
                v = bounded_int(v, name, lo if lo is not None else -(2**63), hi if hi is not None else 2**63 - 1, where)
            else:
                v = number(v, name, where, lo=lo, hi=hi)
            sec[k] = v
            if sources is not None:
                sources[name] = origin
        out[section] = sec
    return out


@dataclass(frozen=True)
class SceneConfig:
    """Validated scene settings (the TOML file's tables, defaults filled in).

    ``sources`` maps ``"section.key"`` to where its value came from: ``"file"`` (the scene
    file) or ``"override"`` (a command-line flag or a caller); keys absent are defaults.
    """

    data: dict
    source: str
    sources: dict = field(default_factory=dict)

    def __getitem__(self, section: str) -> dict:
        return self.data[section]


def load_scene_config(path=None, *, overrides: dict | None = None) -> SceneConfig:
    """Read and validate a scene TOML file (default: the shipped ``stress-spec.toml``).

    ``overrides`` (``{section: {key: value}}``) win over the file; they are checked like it.
    Unknown sections or keys (with the nearest valid one suggested), wrong types and values
    outside the physical ranges raise :class:`FileFormatError` naming the key and the range.
    """
    p = default_scene_path() if path is None else Path(path)
    where = f"scene file {p}"
    given = parse_toml(read_text(p, "scene file"), where)
    sources: dict = {}
    data = _merge(_DEFAULTS, given, where, sources, "file")
    if overrides:
        data = _merge(data, overrides, "overrides", sources, "override")
    _check_ranges(data, where)
    return SceneConfig(data=data, source=str(p), sources=sources)


def _check_ranges(d: dict, where: str) -> None:
    def need(cond, key, what):
        if not cond:
            raise FileFormatError(f"{where}: {key} {what}")

    lo, hi = d["sample"]["diameter_range_mm"]
    need(0 < lo <= hi, "sample.diameter_range_mm", "must be 0 < min <= max")
    lo, hi = d["calibration"]["refinement_tilt_deg"]
    need(lo <= hi, "calibration.refinement_tilt_deg", "must be [min, max] with min <= max")
    from ..robot.presets import _ALIASES

    name = d["robot"]["preset"]
    need(name.strip().lower() in _ALIASES, "robot.preset",
         f"must be one of {', '.join(map(repr, sorted(set(_ALIASES.values()))))}, got {name!r}"
         + suggest(name, sorted(set(_ALIASES.values()))))
    need(d["laser_tracker"]["model"] in ("ideal", "laser-tracker", "motion-capture"), "laser_tracker.model",
         f"must be one of 'ideal', 'laser-tracker', 'motion-capture', got {d['laser_tracker']['model']!r}")


def usable_detections(res, *, max_sigma_ratio: float = 100.0, min_axis_ratio: float = 0.25,
                      sigma_range_px=(1e-5, 2.0)):
    """``res`` (:class:`~finepose.markers.MarkerDetections`) without the detections a triangulation
    cannot use: a centre covariance that is not finite and positive definite, with a σ outside
    ``sigma_range_px``, or whose σ along its two axes differ by more than ``max_sigma_ratio``, or an
    inner ellipse flatter than
    ``min_axis_ratio`` (a grazing view). They move to ``rejected`` with the reason."""
    from dataclasses import replace

    n = len(res)
    if not n:
        return res
    cov = np.asarray(res.cov, float)
    ok = np.all(np.isfinite(cov.reshape(n, -1)), axis=1)
    ev = np.full((n, 2), np.nan)
    if ok.any():
        ev[ok] = np.linalg.eigvalsh(0.5 * (cov[ok] + np.swapaxes(cov[ok], 1, 2)))
    reasons = []
    keep = np.ones(n, dtype=bool)
    ax = np.asarray(res.axes_px, float)
    for i in range(n):
        if not ok[i] or not ev[i, 0] > 0:
            reasons.append("centre covariance not positive definite")
        elif not sigma_range_px[0] ** 2 <= ev[i, 0] <= ev[i, 1] <= sigma_range_px[1] ** 2:
            reasons.append(f"centre sigma {np.sqrt(ev[i, 0]):.2g}-{np.sqrt(ev[i, 1]):.2g} px outside "
                           f"{sigma_range_px[0]:g}-{sigma_range_px[1]:g} px")
        elif ev[i, 1] > max_sigma_ratio**2 * ev[i, 0]:
            reasons.append(f"centre covariance degenerate (sigma ratio {np.sqrt(ev[i, 1] / ev[i, 0]):.0f})")
        elif ax[i, 0] > 0 and ax[i, 1] / ax[i, 0] < min_axis_ratio:
            reasons.append(f"grazing view (ellipse axis ratio {ax[i, 1] / ax[i, 0]:.2f})")
        else:
            continue
        keep[i] = False
    if keep.all():
        return res
    bad = ~keep
    return replace(res, uv=res.uv[keep], cov=res.cov[keep], radius_px=res.radius_px[keep],
                   inner_uv=res.inner_uv[keep], outer_uv=res.outer_uv[keep], axes_px=res.axes_px[keep],
                   edge_spread_px=res.edge_spread_px[keep],
                   rejected_uv=np.vstack([np.asarray(res.rejected_uv, float).reshape(-1, 2), res.uv[bad]]),
                   rejected_reason=tuple(res.rejected_reason) + tuple(reasons))


def _marker_view(T_rig_sample, frames):
    """One :class:`~finepose.camera.calibrate.MarkerView` from the recorded frames of one pose:
    ``frames`` is a list of (Detections, marker_ids (k,), tracks (k, C)) as the tracker labelled them;
    each marker's centres are averaged over the frames (weighted by 1/σ²)."""
    from ..camera.calibrate import MarkerView

    C = frames[0][0].n_cameras if frames else 0
    cams = []
    for c in range(C):
        ids, uv, sig = [], [], []
        for det, mid, tracks in frames:
            sel = tracks[:, c] >= 0
            j = tracks[sel, c]
            ids.append(mid[sel])
            uv.append(det.uv[c][j])
            cov = det.cov[c][j]
            sig.append(np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1])))
        ids, uv, sig = np.concatenate(ids).astype(int), np.concatenate(uv).reshape(-1, 2), np.concatenate(sig)
        # the frames of one pose see the same marker images: their weighted mean is the same datum
        u, inv = np.unique(ids, return_inverse=True)
        w = 1.0 / sig**2
        W = np.bincount(inv, weights=w, minlength=u.size)
        uvm = np.column_stack([np.bincount(inv, weights=w * uv[:, a], minlength=u.size) for a in (0, 1)]) / W[:, None]
        cams.append((u, uvm, 1.0 / np.sqrt(W)))
    return MarkerView(np.asarray(T_rig_sample, float), tuple(cams))


def facing_rotation(rig) -> np.ndarray:
    """Rotation ``R_rig_sample`` that turns the sample's +z (marker side) towards the cameras.

    The facing direction is the mean unit vector from the rig origin to the camera centres;
    the sample's x axis stays as close to the rig's x axis as possible.
    """
    c = rig.centres
    f = np.sum(c / np.linalg.norm(c, axis=1, keepdims=True), axis=0)
    f /= np.linalg.norm(f)
    x = np.array([1.0, 0.0, 0.0]) - f[0] * f
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - f[1] * f
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(f, x), f])


class Scene:
    """The digital twin of one set-up. See the module docstring.

    Parameters
    ----------
    config : SceneConfig or path, optional
        Default: the shipped ``stress-spec.toml``.
    rig : {"two-camera", "six-camera"}, optional
        Overrides ``rig.preset``.
    seed : int, optional
        Overrides ``scene.seed``: draws the world (arm errors, calibration error, layout, scan error).
    images : bool
        Measure from rendered camera images with the real detector (``finepose.markers``) instead
        of simulated detections: every measurement renders the windows around the markers'
        predicted positions and runs the detector's tracking mode on them (docs/images.md).
    """

    def __init__(self, config=None, *, rig: str | None = None, seed: int | None = None, images: bool = False):
        from ..camera.rig import CameraRig
        from ..camera.simulate import CalibrationError, DetectionNoise, perturb_rig
        from ..robot import ErrorModel, SimulatedRobot, preset
        from ..sim.layouts import plate_layout
        from ..sim.sensors import sensor_model

        cfg = config if isinstance(config, SceneConfig) else load_scene_config(config)
        if rig is not None:
            if rig not in RIGS:
                raise InputError(f"Unknown rig {rig!r}. Choose from: " + ", ".join(repr(r) for r in RIGS))
            cfg = SceneConfig(data={**cfg.data, "rig": {**cfg["rig"], "preset": rig}}, source=cfg.source,
                              sources={**cfg.sources, "rig.preset": "override"})
        if seed is not None:
            seed = bounded_int(seed, "seed", 0, 2**63 - 1, "Scene", error=InputError)
            cfg = SceneConfig(data={**cfg.data, "scene": {**cfg["scene"], "seed": seed}}, source=cfg.source,
                              sources={**cfg.sources, "scene.seed": "override"})
        self.config = cfg  # the effective configuration: what this twin was built from
        self.seed = int(cfg["scene"]["seed"])
        self.rig_name = cfg["rig"]["preset"]
        world = np.random.default_rng([self.seed, 17])
        self._rng = np.random.default_rng([self.seed, 23])  # measurement noise, robot noise

        # --- sample: true markers and their scan
        s = cfg["sample"]
        size = np.array(s["size_mm"]) * 1e-3
        P, N = plate_layout(int(s["markers"]), size=size, side_fraction=float(s["side_fraction"]),
                            min_separation=float(s["min_separation_mm"]) * 1e-3, rng=world)
        lo, hi = np.array(s["diameter_range_mm"]) * 1e-3
        self.P_sample_true = P
        self.normals_sample = N
        self.diameters = np.exp(world.uniform(np.log(lo), np.log(hi), P.shape[0]))
        scan = float(s["scan_error_um"]) * 1e-6
        self.scan_error_m = scan
        self.P_sample_ref = P + world.normal(scale=scan / np.sqrt(3.0), size=P.shape)
        self.reference_sigma_m = scan / np.sqrt(3.0)  # σ per axis of the servo side's marker positions
        self.n_sample_markers = P.shape[0]
        self.holder = s["holder"]
        if self.holder == "ring":
            # the holder's fixed markers (seed 000 §2.1), registered with the sample's own: one
            # rigid body; scanned with the sample (their own draw, so the world stays the same).
            from ..sim.layouts import holder_ring_layout

            Ph, Nh, Dh = holder_ring_layout()
            g = np.random.default_rng([self.seed, 31])
            self.P_sample_true = np.vstack([P, Ph])
            self.normals_sample = np.vstack([N, Nh])
            self.diameters = np.concatenate([self.diameters, Dh])
            self.P_sample_ref = np.vstack([self.P_sample_ref, Ph + g.normal(scale=scan / np.sqrt(3.0), size=Ph.shape)])
        self.sample_size = size
        self.p_target_sample = np.array(s["target_mm"]) * 1e-3
        self.T_flange_sample_true = transform_from_rotvec(np.radians(s["flange_rotvec_deg"]),
                                                          np.array(s["flange_offset_mm"]) * 1e-3)

        # --- cameras
        self.rig_true = CameraRig.preset(RIGS[self.rig_name])
        if cfg["rig"]["calibration_error"] == "default":
            self.calibration_error = CalibrationError()
        else:
            self.calibration_error = CalibrationError.none()
        self.rig_est = perturb_rig(self.rig_true, self.calibration_error, rng=world)
        self.detection_noise = DetectionNoise()
        # Slow drift of the camera stand against the gauge volume (thermal; docs/run.md): a rotation
        # vector and a translation growing linearly with the robot simulator's clock.
        self._drift_rate = (np.radians(cfg["rig"]["drift_deg_per_h"]) / 3600.0,
                            np.array(cfg["rig"]["drift_um_per_h"]) * 1e-6 / 3600.0)
        self.R_rig_sample_facing = facing_rotation(self.rig_true)
        # Rig placement: the sample faces base +x, the workspace centre where the config says.
        R0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # rig z -> base x
        z_rig = np.array([0.0, 0.0, 1.0])
        f = self.R_rig_sample_facing[:, 2]
        Q = rotation_between_vectors(f, z_rig)
        self.T_base_rig_true = transform_from(R0 @ Q, np.array(cfg["rig"]["workspace_centre_base_mm"]) * 1e-3)

        # --- robot
        r = cfg["robot"]
        arm = preset(r["preset"])
        errors = ErrorModel.ideal(arm) if r["errors"] == "ideal" else ErrorModel.sample(
            arm, rng=world, scale=float(r["error_scale"]))
        k = float(r["repeatability_scale"])
        errors = errors.replace(noise_position_m=errors.noise_position_m * k, noise_rotation_rad=errors.noise_rotation_rad * k)
        T0 = self.T_base_rig_true @ self.desired_pose(np.zeros(3)) @ invert(self.T_flange_sample_true)
        q0 = arm.inverse_nearest(T0, arm.home)
        if not np.all(np.isfinite(q0)):
            raise InputError("scene: the robot cannot reach the workspace centre; move rig.workspace_centre_base_mm")
        self.robot = SimulatedRobot(arm, errors=errors, rng=self._rng, q0=q0, payload_kg=float(r["payload_kg"]),
                                    payload_com=np.array(r["payload_com_mm"]) * 1e-3,
                                    max_translation_step=float(r["max_translation_step_mm"]) * 1e-3)

        # --- tracker (servo side: estimated rig, scanned markers)
        t = cfg["tracker"]
        # the tracker removes the perspective (ellipse-centre) bias of the simulated detections
        # (raw ellipse centres) exactly; off by default (the demo's behaviour), on for a run's twin
        # (run.twin.TwinWorld, :meth:`use_perspective_correction`)
        self.correct_perspective = False
        self.tolerance = float(t["tolerance_um"]) * 1e-6
        self.frames = int(t["frames"])
        # The servo side knows the calibration's uncertainty (the error model's covariance,
        # linearised about its estimated rig); it adds the systematic part of each pose.
        self._set_rig_est(self.rig_est)
        self.rig_refinement = None  # camera.calibrate.MarkerRigRefinement, from calibrate()
        self._recording: list | None = None  # labelled detections of every frame measured, while calibrating
        self.occluders = ()
        self.faults = None  # finepose.sim.faults.Faults, switched on by inject_fault()
        self.frame_count = 0  # triggers so far: every camera's frame of one trigger has this id
        self.frame_interval_s = 0.05  # simulated time per trigger, s
        self._last_capture = None  # what the cameras' buffers hold (for the stale-frame fault)
        self.images = bool(images)
        self.search_px = 80.0  # tracking-mode search radius around a predicted marker, px
        self.max_track_view_deg = 75.0  # tracking mode looks only for markers seen less obliquely
        self._T_rig_sample_plan: np.ndarray | None = None  # servo-side prediction before calibration
        self._plan_error: np.ndarray | None = None

        # --- laser tracker (ground truth instrument, seed 000 §3.1)
        lt = cfg["laser_tracker"]
        self.laser_tracker = sensor_model(lt["model"])
        d = float(lt["distance_m"])
        # Beside the camera pair, `distance_m` from the sample, looking at it.
        c = np.array([0.45, 0.2, 0.87]) * d / np.linalg.norm([0.45, 0.2, 0.87])
        self.T_tracker_rig = transform_from(np.eye(3), -c)

        # --- the instrument: its gauge-volume centre is the rig origin (where the cameras look)
        self.gauge_volume_rig = np.zeros(3)
        self.R_rig_sample_des_true = self.R_rig_sample_facing

        # --- servo-side calibration results (filled by calibrate() and calibrate_gauge_volume())
        self.T_rig_sample_gauge: np.ndarray | None = None
        self.T_base_rig_est: np.ndarray | None = None
        self.T_flange_sample_est: np.ndarray | None = None
        self.calibration_info = None
        self.gauge_measurement = None  # the tracker's PoseMeasurement at the gauge-volume calibration
        self.gauge_alignment_sigma_m = 0.0

    def _set_rig_est(self, rig, covariance=None) -> None:
        """Use ``rig`` as the servo side's calibrated rig: the tracker and its calibration covariance.

        ``covariance`` (a :class:`~finepose.camera.uncertainty.RigCovariance`): the rig's
        uncertainty; default the a-priori calibration error's (docs/tracking.md), linearised about
        ``rig``. :meth:`refine_rig` passes the refinement's posterior. The marker positions'
        covariance and their cross-covariance with the cameras (``reference_covariance``,
        ``calibration_reference_covariance``) are set by :meth:`refine_rig`, None otherwise (the
        scan's σ per axis, ``reference_sigma_m``, independent between markers)."""
        from ..camera.uncertainty import RigCovariance
        from ..tracking import Tracker

        self.rig_est = rig
        self.rig_covariance = covariance if covariance is not None else \
            RigCovariance.from_calibration_error(rig, self.calibration_error)
        if covariance is None:
            self.reference_covariance = None
            self.calibration_reference_covariance = None
        self.tracker = Tracker(rig, self.P_sample_ref, normals=self.normals_sample,
                               tolerance=self.tolerance, reference_sigma_m=self.reference_sigma_m,
                               calibration_covariance=self.rig_covariance,
                               diameters=self.diameters if self.correct_perspective else None,
                               correct_perspective=self.correct_perspective)

    def use_perspective_correction(self, on: bool = True) -> None:
        """Let the servo side's tracker remove the perspective bias of the simulated detections
        (``Tracker(correct_perspective=True)``: each raw ellipse centre's bias computed exactly from
        the fitted pose, the markers' normals and diameters). Simulated detections only: the image
        detector corrects its centres itself (``images=True`` keeps the tracker as it is)."""
        self.correct_perspective = bool(on) and not self.images
        self._set_rig_est(self.rig_est, self.rig_covariance)

    # ------------------------------------------------------------------ poses
    def desired_pose(self, target_rig) -> np.ndarray:
        """``T_rig_sample`` that puts the target point at ``target_rig`` (3,) m, facing the cameras."""
        R = self.R_rig_sample_facing
        return transform_from(R, np.asarray(target_rig, dtype=float) - R @ self.p_target_sample)

    # ------------------------------------------------------------------ truth (scoring only)
    def true_T_rig_sample(self) -> np.ndarray:
        """The sample's true pose in the true rig frame (simulator only)."""
        return invert(self.T_base_rig_true) @ self.robot.true_pose() @ self.T_flange_sample_true

    def true_target_rig(self) -> np.ndarray:
        """True position (3,) of the target point in the rig frame, metres."""
        return apply(self.true_T_rig_sample(), self.p_target_sample)

    def laser_tracker_target(self) -> np.ndarray:
        """The laser tracker's reading of the target point, in the tracker frame (3,), metres."""
        p_tr = apply(self.T_tracker_rig, self.true_target_rig())
        return self.laser_tracker.measure(p_tr[None], self._rng)[0]

    def rig_drift(self, time_s: float | None = None) -> np.ndarray:
        """How the drifted cameras see the rig frame after ``time_s`` (default: now, the robot's
        clock): ``(4, 4)``, identity without drift. The camera stand has moved by its inverse, so a
        point at ``p`` (gauge-volume frame) is seen at ``rig_drift() @ p`` (simulator only)."""
        t = self.robot.time_s if time_s is None else float(time_s)
        w, v = self._drift_rate
        return transform_from_rotvec(w * t, v * t)

    def twin_state(self) -> dict:
        """The twin's physical state that outlives a crashed process: joints, backlash side, clock."""
        r = self.robot
        return {"joints": r._q.tolist(), "approach": r._approach.tolist(), "time_s": float(r._time_s)}

    def restore_twin_state(self, state: dict) -> None:
        """Put the twin back into a state from :meth:`twin_state` (the robot is where it was)."""
        r = self.robot
        r._q = r._checked_joints(state["joints"], "joints")
        r._approach = np.asarray(state["approach"], dtype=float).reshape(6)
        r._time_s = float(state["time_s"])
        r._noise = r.errors.sample_noise(self._rng)

    # ------------------------------------------------------------------ measurement (servo side)
    def detect(self):
        """Simulated detections of the sample at its current true pose (one frame per camera)."""
        from ..camera.simulate import simulate_detections

        T = self.rig_drift() @ self.true_T_rig_sample()
        P_rig = apply(T, self.P_sample_true)
        N_rig = self.normals_sample @ T[:3, :3].T
        return simulate_detections(self.rig_true, P_rig, N_rig, self.diameters, rng=self._rng,
                                   noise=self.detection_noise, occluders=self.occluders)

    def predicted_pose(self) -> np.ndarray:
        """Servo-side prediction of ``T_rig_sample`` (for tracking mode): the controller's belief
        through the calibrated transforms, or the planning (CAD) ones before calibration."""
        if self.T_base_rig_est is not None and self.T_flange_sample_est is not None:
            return invert(self.T_base_rig_est) @ self.robot.pose() @ self.T_flange_sample_est
        if self._T_rig_sample_plan is not None:
            # the planning transforms are off by a few mm; correct by the last plan-vs-measured error
            E = self._plan_error if self._plan_error is not None else np.eye(4)
            return E @ self._T_rig_sample_plan
        return invert(self.T_base_rig_true) @ self.robot.pose() @ self.T_flange_sample_true

    def detect_images(self, *, full: bool = False):
        """Render the cameras' views of the sample (windows around the predicted markers) and detect.

        Returns the tracker's :class:`~finepose.camera.Detections`. The prediction uses only the
        servo side (estimated rig, scanned markers, :meth:`predicted_pose`); the rendering uses the
        truth (true rig, true markers, true pose).
        """
        from ..camera.model import project
        from ..markers import detect_markers, render_frame, render_windows, track_markers
        from ..markers.detect import detections_from_results

        T_true = self.rig_drift() @ self.true_T_rig_sample()
        P_rig = apply(T_true, self.P_sample_true)
        N_rig = self.normals_sample @ T_true[:3, :3].T
        T_pred = self.predicted_pose()
        P_pred = apply(T_pred, self.P_sample_ref)
        N_pred = self.normals_sample @ T_pred[:3, :3].T
        results = []
        for cam_true, cam_est in zip(self.rig_true, self.rig_est):
            # prediction (servo side): markers facing the camera and in front of it
            Pc = apply(cam_est.T_cam_rig, P_pred)
            Nc = N_pred @ cam_est.T_cam_rig[:3, :3].T
            # facing the camera, in front of it and not grazing (beyond max_track_view_deg a marker's
            # image is a thin ellipse: the detector's centre and its covariance are not usable)
            cosv = -np.sum(Nc * Pc, axis=1) / np.linalg.norm(Pc, axis=1)
            facing = (cosv > np.cos(np.radians(self.max_track_view_deg))) & (Pc[:, 2] > 0)
            uv = project(cam_est.intrinsics, Pc[facing]) if facing.any() else np.zeros((0, 2))
            d_px = self.diameters[facing] * cam_est.intrinsics.fx / np.maximum(Pc[facing, 2], 1e-3)
            half = np.ceil(0.5 * d_px * 2.0 * 1.3 + self.search_px + 3).astype(int)
            windows = np.column_stack([uv[:, 0] - half, uv[:, 1] - half, uv[:, 0] + half + 1, uv[:, 1] + half + 1])
            # rendering (truth)
            Pt = apply(cam_true.T_cam_rig, P_rig)
            Nt = N_rig @ cam_true.T_cam_rig[:3, :3].T
            frame = None if full else render_windows(cam_true, Pt, Nt, self.diameters, windows.astype(int), rng=self._rng)
            res = None if full else track_markers(frame.image, uv, search_px=self.search_px, diameter_px=d_px,
                                                  intrinsics=cam_est.intrinsics, normals=Nc[facing])
            if res is None or len(res) < self.tracker.min_markers:
                # lost in tracking mode: search the whole frame, as a real system would
                full = render_frame(cam_true, Pt, Nt, self.diameters, rng=self._rng)
                res = detect_markers(full.image, intrinsics=cam_est.intrinsics)
            results.append(usable_detections(res))
        return detections_from_results(self.rig_est.names, results)

    def measure(self, frames: int = 1):
        """Measure the sample pose with the tracker, averaging ``frames`` camera frames.

        Returns a :class:`finepose.servo.PoseMeasurement` that carries the identity and timestamp
        of every camera frame it used (``stamps``); raises :class:`TrackingError` if no frame
        gives a pose. Injected faults (:meth:`inject_fault`) act here and in the robot.
        """
        from ..servo import PoseMeasurement

        poses, covs, counts, stamps = [], [], [], []
        jacs, covs_img, rjacs = [], [], []
        fit = [0.0, 0]  # the tracker fits' chi2 and degrees of freedom, summed over frames
        last_error = None
        try:
            wanted = max(1, int(frames))
            done = dropped = 0
            while done < wanted and dropped < 2 * wanted:
                try:
                    cap = self._capture()
                except TrackingError as exc:  # the detector found nothing usable in this frame
                    last_error = exc
                    done += 1
                    continue
                if cap is None:  # no camera delivered: trigger again (at most 2x the frames asked for)
                    dropped += 1
                    last_error = TrackingError("every camera dropped its frame")
                    continue
                used = cap.detections
                try:
                    try:
                        m = self.tracker.measure(used)
                    except TrackingError:
                        if not self.images:
                            raise
                        # tracking mode may have locked on wrong blobs (a prediction a few mm off
                        # among the holder's dense markers): search the whole frame, as a real system would
                        used = self.detect_images(full=True)
                        m = self.tracker.measure(used)
                except TrackingError as exc:
                    last_error = exc
                    if len(cap.stamps) < len(self.rig_est):  # a camera dropped its frame: trigger again
                        dropped += 1
                    else:
                        done += 1
                    continue
                done += 1
                if self._recording is not None:
                    self._recording.append((used.for_rig(self.rig_est), m.marker_ids, m.tracks))
                poses.append(m.T_rig_sample)
                covs.append(m.covariance)
                counts.append(m.n_markers)
                jacs.append(m.calibration_jacobian)
                covs_img.append(m.covariance - m.covariance_reference)
                rjacs.append(m.reference_jacobian)
                stamps.extend(cap.stamps)
                fit[0] += m.chi2
                fit[1] += max(3 * m.n_markers - 6, 0)
        finally:
            if self.faults is not None:
                self.faults.measured()
        if not poses:
            raise TrackingError(f"no frame gave a pose: {last_error}")
        k = len(poses)
        T = np.stack(poses)
        R = chordal_mean(T[:, :3, :3]) if k > 1 else T[0, :3, :3]
        t = T[:, :3, 3].mean(axis=0)
        cov = np.mean(covs, axis=0) / k
        # The calibration's error is the same in every frame: its Jacobian averages, its share
        # does not shrink with k. Image noise is independent between frames.
        jac = np.mean(jacs, axis=0) if all(j is not None for j in jacs) else None
        return PoseMeasurement(transform_from(R, t), cov, int(min(counts)), k, stamps=tuple(stamps),
                               fit_chi2=float(fit[0]), fit_dof=int(fit[1]),
                               calibration_jacobian=jac, covariance_image=np.mean(covs_img, axis=0) / k,
                               reference_jacobian=np.mean(rjacs, axis=0))

    def _capture(self):
        """Trigger every camera once: a :class:`~finepose.sim.faults.Capture` (detections and one
        ``FrameStamp`` per camera), or ``None`` when no camera delivered. Each trigger takes
        ``frame_interval_s`` of simulated time (the robot's clock, so stamps compare with
        ``robot.still_since_s``)."""
        from ..servo import FrameStamp
        from .faults import Capture

        if self.faults is not None:
            self.faults.before_capture()
        self.robot.advance(self.frame_interval_s)
        self.frame_count += 1
        det = self.detect_images() if self.images else self.detect().detections
        t = self.robot.time_s
        cap = Capture(det, tuple(FrameStamp(name, self.frame_count, t) for name in det.camera_names))
        previous, self._last_capture = self._last_capture, cap
        return cap if self.faults is None else self.faults.after_capture(cap, previous)

    def inject_fault(self, kind: str, **options):
        """Switch on one fault of the twin (:mod:`finepose.sim.faults`); returns the
        :class:`~finepose.sim.faults.Faults` object (its ``fired`` counts how often it acted)."""
        from .faults import Faults

        self.clear_faults()
        self.faults = Faults(kind, scene=self, **options)
        self.robot.fault_hook = self.faults
        return self.faults

    def clear_faults(self) -> None:
        """Switch injected faults off (a bump that happened stays: the sample has moved)."""
        self.faults = None
        self.robot.fault_hook = None

    # ------------------------------------------------------------------ calibration in the twin
    def calibrate(self, *, rng=None, method: str = "refine"):
        """Robot-world/hand-eye calibration as on the real instrument (seed 000 §2.3.1).

        The robot visits ``calibration.poses`` poses around the workspace centre, planned from
        CAD-nominal transforms (the truth perturbed by ``cad_error``); at each the tracker
        measures ``B_j = T_rig_sample`` and the controller reports ``A_j = T_base_flange``;
        ``A_j X = Y B_j`` gives ``X = T_flange_sample`` and ``Y = T_base_rig``.
        """
        from ..calibration import solve_axyb

        c = self.config["calibration"]
        g = as_rng(self._rng if rng is None else rng)
        cad_pos, cad_ang = float(c["cad_error_mm"]) * 1e-3, np.radians(float(c["cad_error_deg"]))
        T_base_rig_cad = transform_from_rotvec(g.normal(scale=cad_ang / np.sqrt(3), size=3),
                                               g.normal(scale=cad_pos / np.sqrt(3), size=3)) @ self.T_base_rig_true
        T_flange_sample_cad = self.T_flange_sample_true @ transform_from_rotvec(
            g.normal(scale=cad_ang / np.sqrt(3), size=3), g.normal(scale=cad_pos / np.sqrt(3), size=3))
        n = int(c["poses"])
        A, B, views = [], [], []
        q_centre = self.robot.joints()
        ang, tr = np.radians(float(c["rotation_deg"])), float(c["translation_mm"]) * 1e-3
        for j in range(n):
            axis = g.normal(size=3)
            axis /= np.linalg.norm(axis)
            Rj = matrix_from_rotvec(axis * ang * g.uniform(0.5, 1.0))
            Tj = self.desired_pose(g.uniform(-tr, tr, 3))
            Tj = transform_from(Rj @ Tj[:3, :3], Tj[:3, 3])
            # every pose on the arm's configuration at the workspace centre (the branch the measurements
            # use): a wrist that flips on the way has other joint errors and pulls the hand-eye solution
            self.robot.move_pose(T_base_rig_cad @ Tj @ invert(T_flange_sample_cad), near=q_centre)
            got = self._measure_recording(Tj, int(c["frames"]))
            if got is None:
                continue
            m, frames = got
            self._plan_error = m.T_rig_sample @ invert(Tj)
            A.append(self.robot.pose())
            B.append(m.T_rig_sample)
            views.append(_marker_view(m.T_rig_sample, frames))
        if len(A) < 3:
            raise TrackingError(f"calibration: only {len(A)} of {n} poses could be measured")
        self.rig_refinement = None
        if c["rig_refinement"] == "markers":
            extra = self._refinement_views(g, T_base_rig_cad, T_flange_sample_cad, q_centre)
            B = self.refine_rig(views + extra)[: len(views)]
        X, Y, info = solve_axyb(np.stack(A), np.stack(B), method=method)
        self.T_flange_sample_est, self.T_base_rig_est, self.calibration_info = X, Y, info
        return X, Y, info

    def _measure_recording(self, T_rig_sample_plan, frames: int):
        """A calibration measurement at the planned pose ``T_rig_sample_plan`` (the tracking-mode prediction)
        with every frame's labelled detections recorded: ``(measurement, recorded frames)``, or None
        where the sample could not be tracked."""
        self._T_rig_sample_plan = T_rig_sample_plan
        self._recording = []
        try:
            m = self.measure(frames)
        except TrackingError:
            return None
        finally:
            recorded, self._recording = self._recording, None
        return m, recorded

    def _refinement_views(self, g, T_base_rig_cad, T_flange_sample_cad, q_centre) -> list:
        """Extra calibration poses for the rig refinement: the sample turned as a measurement turns it.

        ``calibration.refinement_poses`` poses, tilted between the two ``refinement_tilt_deg`` angles
        (evenly) about axes evenly spread around the facing direction and twisted about the sample
        normal by a random angle, the target point within ±10 mm of the gauge volume; planned with
        the CAD-nominal transforms like the hand-eye poses. Poses the arm cannot reach or the tracker
        cannot measure are left out. Only the bundle adjustment uses them (the hand-eye data stay the
        ±``rotation_deg`` poses)."""
        from ..errors import FineposeError

        c = self.config["calibration"]
        k = int(c["refinement_poses"])
        lo, hi = np.radians(c["refinement_tilt_deg"])
        f = self.R_rig_sample_facing
        out = []
        for j in range(k):
            az = 2.0 * np.pi * j / max(k, 1) + g.uniform(0.0, 2.0 * np.pi / max(k, 1))
            axis = np.cos(az) * f[:, 0] + np.sin(az) * f[:, 1]
            psi = lo + (hi - lo) * ((j * 0.618034) % 1.0)
            R = matrix_from_rotvec(axis * psi) @ matrix_from_rotvec(f[:, 2] * g.uniform(0.0, 2.0 * np.pi)) @ f
            Tj = transform_from(R, g.uniform(-0.01, 0.01, 3) - R @ self.p_target_sample)
            try:
                self._move_in_steps(T_base_rig_cad @ Tj @ invert(T_flange_sample_cad), q_centre)
            except FineposeError:
                continue
            got = self._measure_recording(Tj, int(c["frames"]))
            if got is None:
                continue
            out.append(_marker_view(got[0].T_rig_sample, got[1]))
        self._step_joints(q_centre)  # back to the centre's configuration within the joint-step bound
        return out

    def _move_in_steps(self, T_base_flange, near, max_step_deg: float = 45.0) -> None:
        """Move to ``T_base_flange`` on the IK branch nearest ``near``, in joint-space steps of at most
        ``max_step_deg`` per joint (a real controller bounds one motion's joint step; the turned
        calibration poses differ by up to ~180° of wrist)."""
        from ..robot.kinematics import inverse_nearest

        q = inverse_nearest(self.robot.arm, T_base_flange, near)
        if not np.all(np.isfinite(q)):
            self.robot.move_pose(T_base_flange, near=near)  # raises the robot's own refusal
            return
        self._step_joints(q, max_step_deg, last=False)
        self.robot.move_pose(T_base_flange, near=q)

    def _step_joints(self, q, max_step_deg: float = 45.0, *, last: bool = True) -> None:
        """Joint-space moves towards ``q`` of at most ``max_step_deg`` per joint (``last``: to ``q`` itself)."""
        q0 = self.robot.joints()
        n = max(1, int(np.ceil(np.max(np.abs(q - q0)) / np.radians(max_step_deg))))
        for k in range(1, n + (1 if last else 0)):
            self.robot.move_joints(q0 + (q - q0) * (k / n))

    def refine_rig(self, views) -> np.ndarray:
        """Refine the rig calibration with the sample's own markers (:func:`~finepose.camera.calibrate.refine_rig_with_markers`).

        ``views`` are the labelled detections of the calibration poses (one
        :class:`~finepose.camera.calibrate.MarkerView` per pose). The reference scan is the
        calibration object; intrinsics of every camera, the extrinsics and the poses are adjusted
        together, and the tracker then works on the refined rig. Returns the views' poses (V, 4, 4)
        in the refined rig frame (the calibration's ``B_j``). A refinement that fails (too few
        views, no convergence) leaves the rig as it was and returns the tracker's poses.
        """
        from ..camera.calibrate import refine_rig_with_markers
        from ..errors import CalibrationError as CalibrationFailed

        try:
            # simulated detections are raw ellipse centres (the bundle models their perspective bias);
            # the image detector has corrected it already
            raw = not self.images
            ref = refine_rig_with_markers(self.rig_est, views, self.P_sample_ref,
                                          normals=self.normals_sample if raw else None,
                                          diameters=self.diameters if raw else None,
                                          points_sigma_m=self.reference_sigma_m)
        except CalibrationFailed:
            return np.stack([v.T_rig_sample for v in views])
        from ..camera.uncertainty import RigCovariance, marker_cross_covariance

        # the rig's uncertainty is now the bundle's posterior (moved to the refined rig's frame, plus
        # the frame's own rotation from the starting calibration, which no view constrains); the
        # markers were estimated with the cameras: their covariance and the cross-covariance with the
        # cameras go into the budget of differences against the gauge volume (target_uncertainty)
        prior = self.rig_covariance
        self.rig_refinement = ref
        self.P_sample_ref = ref.P_sample
        self.reference_sigma_m = float(np.sqrt(np.mean(np.diag(ref.points_covariance))))
        self.reference_covariance = ref.points_covariance
        self.calibration_reference_covariance = marker_cross_covariance(ref)
        self._set_rig_est(ref.rig, RigCovariance.from_marker_refinement(ref, prior=prior))
        return ref.T_rig_sample

    def tracker_state(self) -> dict:
        """What the calibration taught the servo side's tracker (JSON-ready, mm): the rig and the
        marker positions after :meth:`refine_rig`, or an empty dict when it did not run; with
        :meth:`restore_tracker_state` a resumed run measures with the same tracker."""
        if self.rig_refinement is None:
            return {}
        return {"rig": self.rig_est.to_dict(), "P_sample_ref_mm": (self.P_sample_ref * 1e3).tolist(),
                "reference_sigma_um": self.reference_sigma_m * 1e6}

    def restore_tracker_state(self, d: dict) -> None:
        """Use the tracker of :meth:`tracker_state` (``{}``: keep the scan and the rig as built)."""
        if not d:
            return
        from ..camera.rig import CameraRig

        P = np.asarray(d["P_sample_ref_mm"], dtype=float) * 1e-3
        if P.shape != self.P_sample_ref.shape:
            raise InputError(f"tracker state: {P.shape[0]} markers, the scene has {self.P_sample_ref.shape[0]}")
        self.P_sample_ref = P
        self.reference_sigma_m = float(d["reference_sigma_um"]) * 1e-6
        self._set_rig_est(CameraRig.from_dict(d["rig"], source="tracker state"))

    def calibrate_gauge_volume(self, *, uncertainty_m: float = 0.0, frames: int = 8, rng=None) -> np.ndarray:
        """Find the gauge volume in the tracker's (estimated) rig frame: ``T_rig_sample`` at the target.

        As on the instrument: the sample is brought near the gauge-volume centre, an
        independent alignment (neutron entry scans or a theodolite; here the truth plus
        ``uncertainty_m`` of isotropic error per axis) gives its offset from the centre, and
        the tracker measures it. The desired pose of the target point at the gauge volume is
        the measured pose shifted by that offset. Servo targets are then defined relative to
        this pose, so tracker errors common to the calibration and the servo cancel, as they do
        on the real instrument.
        """
        g = as_rng(self._rng if rng is None else rng)
        self.move_home()
        m = self.measure(frames)
        self.gauge_measurement = m
        self.gauge_alignment_sigma_m = float(uncertainty_m)
        T_true = self.true_T_rig_sample()
        p_true = apply(T_true, self.p_target_sample)
        offset = self.gauge_volume_rig - p_true + g.normal(scale=uncertainty_m, size=3)
        # Orientation: the desired orientation relative to the beam, seen through the tracker.
        R_des = m.T_rig_sample[:3, :3] @ T_true[:3, :3].T @ self.R_rig_sample_des_true
        p_meas = apply(m.T_rig_sample, self.p_target_sample)
        self.T_rig_sample_gauge = transform_from(R_des, p_meas + offset - R_des @ self.p_target_sample)
        return self.T_rig_sample_gauge

    def desired_from_gauge(self, offset_rig) -> np.ndarray:
        """Desired ``T_rig_sample`` (tracker frame) that puts the target point ``offset_rig`` (3,) m
        from the gauge-volume centre; needs :meth:`calibrate_gauge_volume`."""
        if self.T_rig_sample_gauge is None:
            raise InputError("calibrate_gauge_volume() must run before targets relative to the gauge volume")
        T = self.T_rig_sample_gauge.copy()
        T[:3, 3] += np.asarray(offset_rig, dtype=float)
        return T

    def true_error(self, offset_rig):
        """True position error (m) and angle error (rad) of the target point against the gauge
        volume centre + ``offset_rig``, and the true orientation wanted there."""
        from ..geometry import rotation_angle_between

        T = self.true_T_rig_sample()
        p = apply(T, self.p_target_sample)
        e = float(np.linalg.norm(p - (self.gauge_volume_rig + np.asarray(offset_rig, dtype=float))))
        a = float(rotation_angle_between(T[:3, :3], self.R_rig_sample_des_true))
        return e, a

    def true_error_vector(self, offset_rig):
        """True position error vector (3,) m and rotation vector (3,) rad (``R_true R_des_trueᵀ``)
        of the target point against the gauge-volume centre + ``offset_rig`` (simulator only)."""
        from ..geometry import rotvec_from_matrix

        T = self.true_T_rig_sample()
        p = apply(T, self.p_target_sample)
        e = p - (self.gauge_volume_rig + np.asarray(offset_rig, dtype=float))
        return e, rotvec_from_matrix(T[:3, :3] @ self.R_rig_sample_des_true.T)

    def target_uncertainty(self, m, T_des):
        """Budget of the achieved error at a target (finepose.servo.uncertainty.target_budget):
        ``m`` the accepting measurement, ``T_des`` the desired pose from the gauge volume (moved
        and/or turned about the target point). The arm holds still after acceptance in the twin
        (``arm_sigma_m = 0``)."""
        from ..servo.uncertainty import target_budget

        g = self.gauge_measurement
        rand = m.covariance_image if m.covariance_image is not None else m.covariance
        return target_budget(
            m.T_rig_sample, T_des, self.p_target_sample, random_cov=rand,
            systematic_jacobian=m.calibration_jacobian,
            gauge_T_meas=None if g is None else g.T_rig_sample,
            gauge_random_cov=None if g is None else (g.covariance_image if g.covariance_image is not None else g.covariance),
            gauge_systematic_jacobian=None if g is None else g.calibration_jacobian,
            calibration_covariance=self.rig_covariance.covariance,
            gauge_alignment_sigma_m=self.gauge_alignment_sigma_m,
            reference_jacobian=m.reference_jacobian,
            gauge_reference_jacobian=None if g is None else g.reference_jacobian,
            reference_sigma_m=self.tracker.reference_sigma_m,
            reference_covariance=self.reference_covariance,
            calibration_reference_covariance=self.calibration_reference_covariance,
            gauge_T_des=self.T_rig_sample_gauge,
        )

    def move_home(self) -> None:
        """Move to the workspace centre (nominal command from the calibrated transforms, if any)."""
        T_base_rig = self.T_base_rig_est if self.T_base_rig_est is not None else self.T_base_rig_true
        X = self.T_flange_sample_est if self.T_flange_sample_est is not None else self.T_flange_sample_true
        self.robot.move_pose(T_base_rig @ self.desired_pose(np.zeros(3)) @ invert(X))

