"""Error budget of a turned sample: what the rig calibration error does when the markers are seen from elsewhere.

    python benchmarks/directions_budget.py [--seeds 5] [--quick]

The servo converges where the tracker says the target point is at the gauge volume. The gauge
volume was calibrated at one orientation (ψ = 0, φ = 0), so the tracker's bias there cancels;
at another orientation the markers sit elsewhere in the cameras' images and the bias is a
different one. With the sample placed exactly (the twin's truth, noise-free detections, so only
bias remains) at each orientation of the multi-direction experiment, this script computes the
true error the loop would converge to, ``|b(R) − b(R0)|`` for the target point and the
corresponding angle, for

* the default two-camera rig and calibration error, and its intrinsic / extrinsic parts alone;
* a better rig calibration (every calibration σ halved), and none at all;
* the gauge volume calibrated at several orientations (ψ ∈ {0, 45, 90}° × φ ∈ {0, 90, 180,
  270}°) and the bias interpolated between them (Gaussian weights, 20° scale);
* the six-camera rig with the default calibration error;
* the servo side's own markers (the reference scan, 8 µm RMS) instead of the true ones, with the
  scene's calibrated rig as calibrated before and after the calibration's bundle adjustment
  (``Scene.calibrate``: rig and marker set refined over the hand-eye poses and 16 turned poses,
  docs/servo.md).

Prints, per configuration, the mean / 95th percentile / max over targets and seeds.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

from finepose.camera.simulate import CalibrationError, DetectionNoise, perturb_rig, simulate_detections
from finepose.errors import TrackingError
from finepose.experiments.directions import direction_targets
from finepose.geometry import apply, matrix_from_rotvec, rotation_angle_between, rotvec_from_matrix, transform_from
from finepose.sim.scene import Scene
from finepose.tracking import Tracker


def _scaled(e: CalibrationError, f: float) -> CalibrationError:
    return replace(e, focal_rel=e.focal_rel * f, principal_px=e.principal_px * f, distortion_px=e.distortion_px * f,
                   rotation_rad=e.rotation_rad * f, translation_m=e.translation_m * f)


def _bias(scene, tracker, R_true):
    """Tracker error at the true pose with orientation ``R_true``, target point at the gauge centre."""
    T = transform_from(R_true, scene.gauge_volume_rig - R_true @ scene.p_target_sample)
    P = apply(T, scene.P_sample_true)
    N = scene.normals_sample @ R_true.T
    det = simulate_detections(scene.rig_true, P, N, scene.diameters, rng=0,
                              noise=DetectionNoise(noise=False, spurious_per_image=0.0)).detections
    m = tracker.measure(det)
    b = apply(m.T_rig_sample, scene.p_target_sample) - scene.gauge_volume_rig
    dR = m.T_rig_sample[:3, :3] @ R_true.T  # measured = dR · true
    return b, dR


def budget(seed: int, rig: str, error: CalibrationError, *, multi: bool = False, quick: bool = False,
           servo_side: str | None = None):
    """``servo_side``: None (a rig perturbed by ``error``, the true markers), ``"scan"`` (the scene's
    calibrated rig and scanned markers before the bundle adjustment) or ``"refined"`` (after it)."""
    scene = Scene(seed=seed, rig=rig)
    if servo_side is None:
        rig_est, P = perturb_rig(scene.rig_true, error, rng=np.random.default_rng([seed, 41])), scene.P_sample_true
    elif servo_side == "scan":
        rig_est, P = scene.rig_est, scene.P_sample_ref
    else:
        scene.calibrate()
        rig_est, P = scene.rig_est, scene.P_sample_ref
    tracker = Tracker(rig_est, P, normals=scene.normals_sample, tolerance=scene.tolerance)
    # the gauge pose and the experiment's turns, defined on the true facing pose
    scene.T_rig_sample_gauge = scene.desired_pose(np.zeros(3))
    tilts = (0, 30, 60, 90) if quick else (0, 15, 30, 45, 60, 75, 90)
    rots = (0, 120, 240) if quick else tuple(range(0, 360, 45))
    targets = direction_targets(scene, tilts_deg=tilts, rotations_deg=rots, n_random=4 if quick else 12,
                                rng=np.random.default_rng([seed, 19]))
    R0 = scene.R_rig_sample_des_true
    b0, d0 = _bias(scene, tracker, R0)
    cal = []
    if multi:
        Q, a = scene.T_rig_sample_gauge[:3, 2], np.array([1.0, 0.0, 0.0])
        for psi in (0, 45, 90):
            for phi in (0, 90, 180, 270):
                Rt = matrix_from_rotvec(a * np.radians(psi)) @ matrix_from_rotvec(Q * np.radians(phi))
                try:
                    cal.append((Rt, *_bias(scene, tracker, Rt @ R0)))
                except TrackingError:
                    pass
    pos, ang, tilt = [], [], []
    for t in targets:
        try:
            b, dR = _bias(scene, tracker, t.R_turn @ R0)
        except TrackingError:
            continue
        if cal:
            w = np.array([np.exp(-0.5 * (rotation_angle_between(t.R_turn, c[0]) / np.radians(20.0)) ** 2) for c in cal])
            w = w / w.sum() if w.sum() > 1e-12 else np.eye(len(cal))[int(np.argmax(w))]
            b_ref = np.sum(w[:, None] * np.array([c[1] for c in cal]), axis=0)
            # interpolate the rotation bias as rotation vectors (they are microradians)
            d_ref = matrix_from_rotvec(np.sum(w[:, None] * np.array([rotvec_from_matrix(c[2]) for c in cal]), axis=0))
        else:
            b_ref, d_ref = b0, d0
        pos.append(np.linalg.norm(b - b_ref))
        tilt.append(t.tilt_deg)
        # converged true orientation: dR⁻¹ · R_turn · d_ref · R0, wanted R_turn · R0
        ang.append(np.degrees(rotation_angle_between(dR.T @ t.R_turn @ d_ref, t.R_turn)))
    return np.array(pos), np.array(ang), np.array(tilt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="the quick experiment's 16 targets per seed")
    args = ap.parse_args()
    e = CalibrationError()
    configs = [
        ("two-camera, default calibration error", "two-camera", e, False),
        ("  intrinsic part only", "two-camera", e.intrinsics_only(), False),
        ("  extrinsic part only", "two-camera", e.extrinsics_only(), False),
        ("two-camera, calibration sigmas halved", "two-camera", _scaled(e, 0.5), False),
        ("two-camera, perfect rig calibration", "two-camera", CalibrationError.none(), False),
        ("two-camera, gauge volume at 12 orientations", "two-camera", e, True),
        ("six-camera, default calibration error", "six-camera", e, False),
        ("six-camera, gauge volume at 12 orientations", "six-camera", e, True),
        ("two-camera, scanned markers, calibrated rig", "two-camera", e, False, "scan"),
        ("  after the calibration's bundle adjustment", "two-camera", e, False, "refined"),
        ("six-camera, scanned markers, calibrated rig", "six-camera", e, False, "scan"),
        ("  after the calibration's bundle adjustment", "six-camera", e, False, "refined"),
    ]
    print(f"converged true error from the tracker's bias alone, seeds 0-{args.seeds - 1}"
          f"{' (quick targets)' if args.quick else ''}")
    print(f"{'configuration':<46} {'mean um':>8} {'p95 um':>7} {'max um':>7} {'mean deg':>9} {'max deg':>8}")
    by_tilt = {}
    for name, rig, err, multi, *side in configs:
        P, A, T = [], [], []
        for seed in range(args.seeds):
            p, a, t = budget(seed, rig, err, multi=multi, quick=args.quick, servo_side=side[0] if side else None)
            P.append(p)
            A.append(a)
            T.append(t)
        P, A, T = np.concatenate(P) * 1e6, np.concatenate(A), np.concatenate(T)
        by_tilt[(name, rig)] = (P, T)
        print(f"{name:<46} {P.mean():>8.1f} {np.percentile(P, 95):>7.1f} {P.max():>7.1f} {A.mean():>9.4f} {A.max():>8.4f}")
    print()
    print("position part by tilt of the sample normal (mean / max um):")
    bins = ((0, 35), (35, 65), (65, 91))
    print(f"{'configuration':<46} " + " ".join(f"{f'psi {a}-{min(b, 90)}':>14}" for a, b in bins))
    for (name, _), (P, T) in by_tilt.items():
        cells = []
        for a, b in bins:
            sel = (T >= a) & (T < b)
            cells.append(f"{P[sel].mean():>6.1f} / {P[sel].max():>5.1f}" if sel.any() else f"{'-':>14}")
        print(f"{name:<46} " + " ".join(f"{c:>14}" for c in cells))


if __name__ == "__main__":
    main()
