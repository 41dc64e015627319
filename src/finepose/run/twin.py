"""The twin side of a run: the simulated world a plan is run in, and small twin plans.

:class:`TwinWorld` wraps a :class:`~finepose.sim.scene.Scene` with what a run needs from a world:
a robot, pose measurements, calibration, the gauge-volume reference, a clock and (twin only)
the truth. Twin time is the robot simulator's clock: a move takes ``move_time_s`` (2 s), a camera
frame :data:`FRAME_TIME_S`, an instrument count its duration — none of it takes wall time, so a
day-long run of the twin finishes in seconds. The camera stand drifts against the gauge volume
at the scene's ``rig.drift_um_per_h`` / ``rig.drift_deg_per_h``; a run of the default scene uses
:data:`RUN_TWIN_DRIFT` (docs/run.md).

The twin's physical state (where the arm is, its clock) outlives a killed process as a small
side file ``RUN.db.twin.json`` rewritten after every move — the simulator's stand-in for the
real robot staying where it was. A resumed run reads the joints from it like from a controller;
it never takes the position from the journal.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..geometry import apply, invert, matrix_from_rotvec, transform_from

__all__ = ["TwinWorld", "make_twin_plan", "RUN_TWIN_DRIFT", "FRAME_TIME_S", "twin_scene_config"]

FRAME_TIME_S = 0.05
# Camera-stand drift of a run in the default twin: ~5.4 µm/h and 0.001°/h (thermal drift of a
# 1 m aluminium stand at ~0.2 K/h is of this order: 23 µm/m/K × 0.2 K/h ≈ 5 µm/h).
RUN_TWIN_DRIFT = {"drift_um_per_h": [4.0, -3.0, 2.0], "drift_deg_per_h": [0.0, 0.0, 0.001]}


def twin_scene_config(scene_path=None, *, calibration: dict | None = None):
    """The scene a run uses: ``scene_path`` (default: the shipped scene), with the camera-stand drift
    of :data:`RUN_TWIN_DRIFT` unless the file sets ``rig.drift_um_per_h`` / ``rig.drift_deg_per_h``."""
    import tomllib

    from ..errors import FileFormatError
    from ..sim.scene import load_scene_config

    over = {}
    given = {}
    if scene_path is not None:
        try:
            given = tomllib.loads(Path(scene_path).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise FileFormatError(f"scene file {scene_path}: cannot read it ({exc})") from None
    rig = given.get("rig", {}) if isinstance(given.get("rig", {}), dict) else {}
    drift = {k: v for k, v in RUN_TWIN_DRIFT.items() if k not in rig}
    if drift:
        over["rig"] = drift
    if calibration:
        over["calibration"] = dict(calibration)
    return load_scene_config(scene_path, overrides=over or None)


def _mm(T) -> list:
    T = np.array(T, dtype=float)
    T[:3, 3] *= 1e3
    return T.tolist()


def _from_mm(L) -> np.ndarray:
    T = np.array(L, dtype=float)
    T[:3, 3] *= 1e-3
    return T


class TwinWorld:
    """The digital twin as a run's world (see the module docstring).

    Parameters
    ----------
    config : SceneConfig
    seed : int
    state_path : path or None
        Side file of the twin's physical state (``None``: kept in memory only).
    """

    kind = "twin"

    def __init__(self, config, *, seed: int = 0, state_path=None, alignment_uncertainty_m: float = 0.0):
        from ..sim.scene import Scene

        self.config = config
        self.seed = int(seed)
        self.scene = Scene(config, seed=self.seed)
        # the simulated detections are raw ellipse centres: the run's tracker removes their perspective
        # bias (it does not cancel against the gauge measurement at a turned orientation; docs/uncertainty.md)
        self.scene.use_perspective_correction()
        self.state_path = None if state_path is None else Path(state_path)
        self.alignment_uncertainty_m = float(alignment_uncertainty_m)
        self.T_trk_inst: np.ndarray | None = None
        self.gauge_inst = np.asarray(self.scene.gauge_volume_rig, dtype=float)
        self._rng = np.random.default_rng([self.seed, 97])
        self.last_marker_ids: list | None = None  # markers the last measure() used (any frame)
        self.gauge_measurement: dict | None = None  # the gauge-volume calibration's measurement (budget)

    # ------------------------------------------------------------------ physical state
    def load_state(self) -> bool:
        """Restore the twin's physical state from the side file, if there is one."""
        if self.state_path is None or not self.state_path.is_file():
            return False
        try:
            state = json.loads(self.state_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            return False
        self.scene.restore_twin_state(state)
        return True

    def save_state(self) -> None:
        if self.state_path is None:
            return
        tmp = self.state_path.with_name(f"{self.state_path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.scene.twin_state()), encoding="utf-8")
        os.replace(tmp, self.state_path)  # atomic; page cache survives a killed process

    def discard_state(self) -> None:
        """Forget the physical state (the run is complete: the twin is switched off)."""
        if self.state_path is not None:
            try:
                self.state_path.unlink()
            except FileNotFoundError:
                pass

    def install_robot(self, robot) -> None:
        """Put a (journaling) proxy of the simulator's robot where the scene reaches it."""
        self.scene.robot = robot

    @property
    def robot(self):
        return self.scene.robot

    # ------------------------------------------------------------------ clock
    def now(self) -> float:
        return float(self.scene.robot.time_s)

    def advance(self, seconds: float) -> None:
        self.scene.robot.advance(float(seconds))

    # ------------------------------------------------------------------ measurement
    def measure(self, frames: int):
        """Measure the pose (``frames`` frames); :attr:`last_marker_ids` says which reference
        markers the tracker used in them (sorted, the union over the frames)."""
        used: set = set()
        tracker = self.scene.tracker
        self.scene.tracker = _RecordingTracker(tracker, used)
        self.last_marker_ids = None
        try:
            m = self.scene.measure(frames)
            self.last_marker_ids = sorted(used)
            return m
        finally:
            self.scene.tracker = tracker
            self.advance(FRAME_TIME_S * max(1, int(frames)))

    @property
    def T_base_rig(self):
        return self.scene.T_base_rig_est

    @property
    def T_flange_sample(self):
        return self.scene.T_flange_sample_est

    # ------------------------------------------------------------------ calibration
    def calibrate(self) -> dict:
        """Robot-world/hand-eye calibration, then the gauge volume (moves the robot: journaled by the proxy)."""
        s = self.scene
        s.calibrate()
        s.calibrate_gauge_volume(uncertainty_m=self.alignment_uncertainty_m)
        R = s.R_rig_sample_des_true
        T_inst_gauge = transform_from(R, self.gauge_inst - R @ s.p_target_sample)
        self.T_trk_inst = s.T_rig_sample_gauge @ invert(T_inst_gauge)
        g = s.gauge_measurement
        self.gauge_measurement = {"T_rig_sample": g.T_rig_sample, "covariance_image": _image_cov(g),
                                  "calibration_jacobian": g.calibration_jacobian,
                                  "reference_jacobian": g.reference_jacobian,
                                  "p_target_sample": s.p_target_sample, "alignment_sigma_m": s.gauge_alignment_sigma_m}
        return self.calibration()

    def calibration(self) -> dict:
        s = self.scene
        g = self.gauge_measurement or {}
        return {"T_base_rig_mm": _mm(s.T_base_rig_est), "T_flange_sample_mm": _mm(s.T_flange_sample_est),
                "T_rig_sample_gauge_mm": _mm(s.T_rig_sample_gauge), "T_trk_inst_mm": _mm(self.T_trk_inst),
                "home_joints_deg": np.degrees(s.robot.joints()).tolist(),
                "R_inst_sample_reference": np.asarray(s.R_rig_sample_des_true).tolist(),
                # the gauge-volume calibration's measurement, for the per-point uncertainty budget
                # (SI: m, rad; Jacobians as the tracker returns them)
                "gauge_measurement": {k: (None if v is None else np.asarray(v, float).tolist()) for k, v in g.items()},
                "tracker": s.tracker_state(),  # the rig and markers refined by the calibration (sim.scene)
                # what the budget knows of the calibration's own uncertainty (the refinement's posterior,
                # sim.scene), so that a resumed run has the same budget
                "budget_covariances": {"rig": np.asarray(s.rig_covariance.covariance).tolist(),
                                       "rig_source": s.rig_covariance.source,
                                       "reference": _list_or_none(getattr(s, "reference_covariance", None)),
                                       "calibration_reference": _list_or_none(
                                           getattr(s, "calibration_reference_covariance", None))}}

    def restore_calibration(self, d: dict) -> None:
        s = self.scene
        s.T_base_rig_est = _from_mm(d["T_base_rig_mm"])
        s.T_flange_sample_est = _from_mm(d["T_flange_sample_mm"])
        s.T_rig_sample_gauge = _from_mm(d["T_rig_sample_gauge_mm"])
        self.T_trk_inst = _from_mm(d["T_trk_inst_mm"])
        s.restore_tracker_state(d.get("tracker", {}))
        bc = d.get("budget_covariances")
        if bc:
            from ..camera.uncertainty import RigCovariance

            cov = RigCovariance(s.rig_est.names, np.asarray(bc["rig"], float), bc.get("rig_source", ""))
            s._set_rig_est(s.rig_est, cov)
            s.reference_covariance = None if bc.get("reference") is None else np.asarray(bc["reference"], float)
            s.calibration_reference_covariance = None if bc.get("calibration_reference") is None else \
                np.asarray(bc["calibration_reference"], float)
        g = d.get("gauge_measurement")
        self.gauge_measurement = None if not g else {k: (None if v is None else np.asarray(v, float))
                                                     for k, v in g.items()}

    def calibration_reference(self) -> dict | None:
        """The gauge-volume calibration's measurement as a reference of the tracker-to-instrument
        transform (the form of :meth:`reference`'s ``measurement``), or None if unknown."""
        g = self.gauge_measurement
        if not g or g.get("T_rig_sample") is None:
            return None
        p = g.get("p_target_sample")
        a = g.get("alignment_sigma_m")
        return {"T_meas": g["T_rig_sample"], "random_cov": g["covariance_image"],
                "systematic_jacobian": g.get("calibration_jacobian"), "reference_jacobian": g.get("reference_jacobian"),
                "p_target_sample": self.scene.p_target_sample if p is None else p,
                "alignment_sigma_m": self.alignment_uncertainty_m if a is None else float(a)}

    # ------------------------------------------------------------------ uncertainty budget
    @staticmethod
    def hold_record(samples) -> dict:
        """What the budget needs of a hold's pose measurements (SI; all a budget of the hold needs,
        :meth:`budget` of ``[the record as one measurement]`` is the hold's): their mean pose
        ``T_meas`` (the estimate), the image-noise covariance of that mean ``random_cov`` (the samples
        independent: the mean over n), and the mean calibration and reference-scan Jacobians (None if
        a sample has none)."""
        from ..geometry import chordal_mean

        T = np.stack([m.T_rig_sample for m in samples])
        n = len(samples)
        T_mean = transform_from(chordal_mean(T[:, :3, :3]) if n > 1 else T[0, :3, :3], T[:, :3, 3].mean(axis=0))

        def mean_of(name):
            v = [getattr(m, name, None) for m in samples]
            return None if any(x is None for x in v) else np.mean(v, axis=0)

        return {"T_meas": T_mean, "random_cov": sum(_image_cov(m) for m in samples) / n ** 2,
                "systematic_jacobian": mean_of("calibration_jacobian"), "reference_jacobian": mean_of("reference_jacobian")}

    def budget(self, samples, T_des, p_target_sample, *, arm_sigma_m: float = 0.0, arm_sigma_rad: float = 0.0,
               references=None):
        """The per-point uncertainty budget (:func:`finepose.servo.uncertainty.target_budget`) of the
        hold: ``samples`` the hold's pose measurements (their mean is the estimate), ``T_des`` the
        desired pose (tracker frame). Random parts: the image noise of the hold samples (independent
        between samples: their mean's covariance is the mean over n) and of the gauge-volume
        measurement; systematic: the rig calibration and the reference scan, through the difference of
        their Jacobians between the point and the gauge-volume measurement (what both share cancels);
        the gauge alignment (``alignment_uncertainty_m``) and the arm after acceptance.

        ``references`` (the run's): the reference measurements the tracker-to-instrument transform in
        force rests on, ``[(weight, measurement dict of reference())]`` (``target_budget(references=)``);
        without it, the gauge-volume calibration's measurement alone (the transform as calibrated)."""
        from ..servo.uncertainty import target_budget

        h = self.hold_record(samples)
        T_mean, rand = h["T_meas"], h["random_cov"]
        g = self.gauge_measurement or {}
        s = self.scene
        if references is not None:
            return target_budget(
                T_mean, T_des, p_target_sample, random_cov=rand, systematic_jacobian=h["systematic_jacobian"],
                calibration_covariance=s.rig_covariance.covariance, arm_sigma_m=arm_sigma_m,
                arm_sigma_rad=arm_sigma_rad, reference_jacobian=h["reference_jacobian"],
                reference_sigma_m=s.tracker.reference_sigma_m, references=references,
                reference_covariance=getattr(s, "reference_covariance", None),
                calibration_reference_covariance=getattr(s, "calibration_reference_covariance", None))
        return target_budget(
            T_mean, T_des, p_target_sample, random_cov=rand,
            systematic_jacobian=h["systematic_jacobian"],
            gauge_T_meas=g.get("T_rig_sample"), gauge_random_cov=g.get("covariance_image"),
            gauge_systematic_jacobian=g.get("calibration_jacobian"),
            calibration_covariance=s.rig_covariance.covariance,
            gauge_alignment_sigma_m=self.alignment_uncertainty_m, arm_sigma_m=arm_sigma_m, arm_sigma_rad=arm_sigma_rad,
            reference_jacobian=h["reference_jacobian"], gauge_reference_jacobian=g.get("reference_jacobian"),
            reference_sigma_m=s.tracker.reference_sigma_m,
            reference_covariance=getattr(s, "reference_covariance", None),
            calibration_reference_covariance=getattr(s, "calibration_reference_covariance", None),
            gauge_p_target_sample=s.p_target_sample,  # the calibration's point at the gauge centre
            gauge_T_des=s.T_rig_sample_gauge)  # turned points carry the gauge's angle error turned with them

    def reference(self, T_inst_sample_des, p_target_sample, *, frames: int = 8) -> dict:
        """A reference measurement of the tracker against the gauge volume with the sample at a
        point (no motion): the tracker measures the sample (``frames`` frames), the instrument's
        independent alignment says where it really is (in the twin: the truth, plus
        ``alignment_uncertainty_m`` per axis, as :meth:`Scene.calibrate_gauge_volume`). Returns
        ``T_ref_mm``, the tracker-to-instrument transform this measurement implies (at this
        orientation of the sample); the run decides how to use it."""
        m = self.measure(frames)
        T_true = self.scene.true_T_rig_sample()
        T_ref = m.T_rig_sample @ invert(T_true)
        T_ref[:3, 3] += self._rng.normal(scale=self.alignment_uncertainty_m, size=3)
        # the measurement itself (SI), for the budget of the points measured against this reference
        meas = {"T_meas": m.T_rig_sample, "random_cov": _image_cov(m),
                "systematic_jacobian": getattr(m, "calibration_jacobian", None),
                "reference_jacobian": getattr(m, "reference_jacobian", None),
                "p_target_sample": np.asarray(p_target_sample, dtype=float),
                "alignment_sigma_m": self.alignment_uncertainty_m}
        return {"T_ref_mm": _mm(T_ref), "frames": int(m.frames), "n_markers": int(m.n_markers), "measurement": meas}

    def set_reference(self, T_trk_inst_mm) -> None:
        self.T_trk_inst = _from_mm(T_trk_inst_mm)

    # ------------------------------------------------------------------ truth (twin only, for scoring)
    def true_errors(self, T_inst_sample_des, p_target_sample):
        """True position error (m) of the measurement point against where the plan wants it and
        the true angle error (rad) of the sample's orientation."""
        e, a = self.true_error_vectors(T_inst_sample_des, p_target_sample)
        return float(np.linalg.norm(e)), float(np.linalg.norm(a))

    def true_error_vectors(self, T_inst_sample_des, p_target_sample):
        """The true errors as vectors in the tracker's axes (as the budget's estimate): position
        error (3,) m of the measurement point and rotation vector (3,) rad of ``R_true R_desᵀ``, turned
        by the tracker-to-instrument rotation in force."""
        from ..geometry import rotvec_from_matrix

        T = self.scene.true_T_rig_sample()
        p = np.asarray(p_target_sample, dtype=float)
        e = apply(T, p) - apply(T_inst_sample_des, p)
        a = rotvec_from_matrix(T[:3, :3] @ np.asarray(T_inst_sample_des, float)[:3, :3].T)
        R = self.T_trk_inst[:3, :3] if self.T_trk_inst is not None else np.eye(3)
        return R @ e, R @ a

    def describe(self) -> dict:
        return {"kind": "twin", "seed": self.seed, "scene_file": self.config.source, "scene": self.config.data,
                "alignment_uncertainty_m": self.alignment_uncertainty_m}


class _RecordingTracker:
    """The scene's tracker, noting which reference markers each of its measurements used."""

    def __init__(self, tracker, used: set):
        self._tracker, self._used = tracker, used

    def __getattr__(self, name):
        return getattr(self._tracker, name)

    def measure(self, *args, **kwargs):
        m = self._tracker.measure(*args, **kwargs)
        self._used.update(int(i) for i in np.asarray(m.marker_ids).ravel())
        return m


def _list_or_none(a):
    return None if a is None else np.asarray(a, dtype=float).tolist()


def _image_cov(m) -> np.ndarray:
    """The image-noise part of a measurement's covariance (the whole covariance if it does not say)."""
    c = getattr(m, "covariance_image", None)
    return np.asarray(m.covariance if c is None else c, dtype=float)


def make_twin_plan(scene, n_points: int = 6, *, rng=None, disabled=(), infeasible=(), waypoint_every: int = 3,
                   max_tilt_deg: float = 8.0) -> dict:
    """A small plan in the stable ``plan.json`` schema for a twin scene (tests and benchmarks).

    Measurement points are drawn inside the scene's plate (the middle half of its faces, ±3 mm
    in depth); each is put at the gauge centre with the sample facing the cameras, tilted by up to
    ``max_tilt_deg`` about a random axis. Joints are the nominal IK through the scene's *true*
    ``T_base_rig`` / ``T_flange_sample`` (a planner's CAD transforms), nearest the previous point.
    Every ``waypoint_every``-th transition gets one waypoint (the mid-joint configuration with
    joint 5 backed off by 2°). Points in ``disabled`` get ``enabled: false``; those in
    ``infeasible`` status ``"unreachable"`` and no joints. The plan frame is the twin's gauge
    (rig) frame.
    """
    g = np.random.default_rng(rng)
    arm = scene.robot.arm
    size = np.asarray(scene.sample_size, dtype=float)
    gauge = np.asarray(scene.gauge_volume_rig, dtype=float)
    R0 = scene.R_rig_sample_facing
    X_inv = invert(scene.T_flange_sample_true)
    points, q_prev = [], scene.robot.joints()
    for i in range(n_points):
        p = np.array([g.uniform(-0.25, 0.25) * size[0], g.uniform(-0.25, 0.25) * size[1], g.uniform(-3e-3, 3e-3)])
        axis = g.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = matrix_from_rotvec(axis * np.radians(g.uniform(0.0, max_tilt_deg))) @ R0
        T = transform_from(R, gauge - R @ p)
        q = arm.inverse_nearest(scene.T_base_rig_true @ T @ X_inv, q_prev)
        ok = bool(np.all(np.isfinite(q))) and i not in infeasible
        points.append({
            "index": i, "enabled": i not in disabled, "status": "ok" if ok else "unreachable",
            "reason": None if ok else "unreachable: no IK branch (twin plan)",
            "T_rig_sample": _mm(T), "joints_deg": np.degrees(q).tolist() if ok else None,
            "branch": 0 if ok else None, "free_angle_deg": 0.0,
            "path_length_mm": {"detector": float(g.uniform(5.0, 30.0))}, "clearance_mm": 25.0,
            "markers_visible": int(scene.P_sample_true.shape[0]), "predicted_tre_um": 5.0,
        })
        if ok:
            q_prev = q
    transitions, prev, prev_q, k = [], None, scene.robot.joints(), 0
    for pt in points:
        if pt["joints_deg"] is None:
            continue
        q = np.radians(pt["joints_deg"])
        wps = []
        if waypoint_every and k % waypoint_every == waypoint_every - 1:
            mid = 0.5 * (prev_q + q)
            mid[4] -= np.radians(2.0)
            wps.append(np.degrees(mid).tolist())
        transitions.append({"from": prev, "to": pt["index"], "waypoints_deg": wps})
        prev, prev_q, k = pt["index"], q, k + 1
    k_out = np.array([0.0, 1.0, 0.0])
    k_in = np.array([1.0, 0.0, 0.0])
    sv = (k_out - k_in) / np.linalg.norm(k_out - k_in)
    return {"frame": "twin gauge (rig) frame, mm", "gauge_centre_mm": (gauge * 1e3).tolist(),
            "beam_direction": k_in.tolist(),
            "detectors": {"detector": {"diffracted_beam": k_out.tolist(), "scattering_vector": sv.tolist()}},
            "points": points, "transitions": transitions}


def main(argv=None) -> int:
    """``python -m finepose.run.twin PLAN.json [--points N] [--seed S]``: write a twin plan (docs/run.md)."""
    import argparse

    from ..sim.scene import Scene
    from ..utils import atomic_write

    ap = argparse.ArgumentParser(prog="python -m finepose.run.twin", description="write a small twin plan.json")
    ap.add_argument("out")
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="seed of the twin (as finepose run --seed)")
    ap.add_argument("--plan-seed", type=int, default=1, help="seed of the point draw")
    ap.add_argument("--scene", default=None)
    a = ap.parse_args(argv)
    scene = Scene(twin_scene_config(a.scene), seed=a.seed)
    atomic_write(a.out, json.dumps(make_twin_plan(scene, a.points, rng=a.plan_seed), indent=1))
    print(f"wrote {a.out} ({a.points} points)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
