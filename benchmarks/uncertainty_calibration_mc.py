"""Monte Carlo check of the budget's calibration share of a target's error against the gauge volume.

    python benchmarks/uncertainty_calibration_mc.py [--rig two-camera|six-camera] [--seed 0] [--draws 80]

The twin's sample is placed exactly (its truth) at the gauge-volume pose and at the targets:
the four first corners of the 40 mm cube and turns of 30° and 60° about the tilt axis through the
target point. Detections are exact (no noise, no perspective bias, no spurious blobs), so the only
error left is the rig calibration. For ``--draws`` calibrations re-drawn from the twin's
calibration-error model (``perturb_rig``) the tracker (scanned markers, as the servo uses it)
measures every pose; the spread of ``(m_t - m_g)`` at the target point (position) and of
``m_t - R_turn m_g`` (angle) is compared with the budget's ``tracker_systematic`` share
(``target_budget`` from the first-order Jacobians of the scene's own tracker): RMS against the
prediction and the mean d² (3 if the first-order budget is right; its spread over 80 draws is ±0.3).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from finepose.camera.simulate import DetectionNoise, perturb_rig, simulate_detections
from finepose.geometry import apply, matrix_from_rotvec, rotvec_from_matrix, transform_from
from finepose.metrics.iso9283 import seed000_cube_points
from finepose.servo.uncertainty import target_budget
from finepose.sim.scene import Scene
from finepose.tracking import Tracker


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="two-camera", choices=("two-camera", "six-camera"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--draws", type=int, default=80)
    args = ap.parse_args(argv)
    sc = Scene(rig=args.rig, seed=args.seed)
    p = sc.p_target_sample
    Tg = sc.desired_pose(np.zeros(3))
    targets = [(f"40 mm corner {i + 1}", np.eye(3), sc.desired_pose(o))
               for i, o in enumerate(seed000_cube_points(np.zeros(3), 40e-3)[1:5])]
    for deg in (30.0, 60.0):
        Rt = matrix_from_rotvec(np.radians(deg) * np.array([1.0, 0.0, 0.0]))
        R = Rt @ Tg[:3, :3]
        targets.append((f"turned {deg:.0f} deg", Rt, transform_from(R, apply(Tg, p) - R @ p)))
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=False)
    poses = [Tg] + [t[2] for t in targets]
    dets = [simulate_detections(sc.rig_true, apply(T, sc.P_sample_true), sc.normals_sample @ T[:3, :3].T,
                                sc.diameters, rng=0, noise=exact).detections for T in poses]
    ms = [sc.tracker.measure(d) for d in dets]
    S = sc.rig_covariance.covariance
    pred = []
    for k in range(1, len(poses)):
        b = target_budget(ms[k].T_rig_sample, poses[k], p, random_cov=np.zeros((6, 6)),
                          systematic_jacobian=ms[k].calibration_jacobian, gauge_T_meas=ms[0].T_rig_sample,
                          gauge_systematic_jacobian=ms[0].calibration_jacobian, calibration_covariance=S,
                          gauge_T_des=Tg)  # R_turn = R_target R_gaugeᵀ exactly
        pred.append((b.parts["position/tracker_systematic"], b.parts["angle/tracker_systematic"]))
    g = np.random.default_rng([args.seed, 77])
    X = np.zeros((args.draws, len(targets), 3))
    A = np.zeros_like(X)
    t0 = time.perf_counter()
    for i in range(args.draws):
        tr = Tracker(perturb_rig(sc.rig_true, sc.calibration_error, rng=g), sc.P_sample_ref, normals=sc.normals_sample,
                     tolerance=sc.tolerance, reference_sigma_m=sc.tracker.reference_sigma_m)
        M = [tr.measure(d).T_rig_sample for d in dets]
        ang_g = rotvec_from_matrix(M[0][:3, :3] @ Tg[:3, :3].T)
        for k, (_, Rt, T) in enumerate(targets):
            X[i, k] = (apply(M[k + 1], p) - apply(T, p)) - (apply(M[0], p) - apply(Tg, p))
            A[i, k] = rotvec_from_matrix(M[k + 1][:3, :3] @ T[:3, :3].T) - Rt @ ang_g
    X -= X.mean(axis=0)  # the reference scan's constant share (one scan)
    A -= A.mean(axis=0)
    print(f"{args.rig}, seed {args.seed}: {args.draws} calibrations, {time.perf_counter() - t0:.0f} s")
    print(f"{'target':<16} {'pos rms um':>10} {'pred':>6} {'d2':>5}   {'ang rms urad':>12} {'pred':>6} {'d2':>5}")
    for k, (name, _, _) in enumerate(targets):
        Cp, Ca = pred[k]
        d2p = float(np.mean(np.einsum("ki,ij,kj->k", X[:, k], np.linalg.inv(Cp), X[:, k])))
        d2a = float(np.mean(np.einsum("ki,ij,kj->k", A[:, k], np.linalg.inv(Ca), A[:, k])))
        print(f"{name:<16} {1e6 * np.sqrt(np.mean(np.sum(X[:, k] ** 2, 1))):>10.2f} {1e6 * np.sqrt(np.trace(Cp)):>6.2f} "
              f"{d2p:>5.2f}   {1e6 * np.sqrt(np.mean(np.sum(A[:, k] ** 2, 1))):>12.2f} {1e6 * np.sqrt(np.trace(Ca)):>6.2f} "
              f"{d2a:>5.2f}")
    print("d2: mean Mahalanobis distance under the budget's calibration share (3 if right).")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
