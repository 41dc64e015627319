"""Monte Carlo check of the budget's calibration share of a target's error against the gauge volume.

    python benchmarks/uncertainty_calibration_mc.py [--rig two-camera|six-camera] [--seed 0] [--draws 80]
                                                    [--refine]

The twin's sample is placed exactly (its truth) at the gauge-volume pose and at the targets:
the four first corners of the 40 mm cube and turns of 30° and 60° about the tilt axis through the
target point. Detections are exact (no noise, no perspective bias, no spurious blobs), so the only
error left is the rig calibration. For ``--draws`` calibrations re-drawn from the twin's
calibration-error model (``perturb_rig``) the tracker (scanned markers, as the servo uses it)
measures every pose; the spread of ``(m_t - m_g)`` at the target point (position) and of
``m_t - R_turn m_g`` (angle) is compared with the budget's ``tracker_systematic`` share
(``target_budget`` from the first-order Jacobians of the scene's own tracker): RMS against the
prediction and the mean d² (3 if the first-order budget is right; its spread over 80 draws is ±0.3).

``--refine``: the same check for the rig as the demo calibrates it (``calibration.rig_refinement =
"markers"``, the default). Each draw builds the twin of ``--seed`` afresh and re-draws what the
refinement's result depends on: the a-priori calibration (``perturb_rig``), the reference scan of
the markers and every measurement's noise (the CAD errors of the calibration poses with it); then
``Scene.calibrate()`` runs the hand-eye poses and the refinement. The servo's tracker (refined rig,
refined markers) measures the exact detections; the spread is compared with the budget's joint
share of the rig and the markers (``tracker_systematic + reference_scan + calibration_reference``
from ``Scene.rig_covariance``, ``reference_covariance``, ``calibration_reference_covariance`` of
that draw). Also printed: the mean d² of the same errors under the a-priori model
(``from_calibration_error`` and the scan's σ), what the budget used before.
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
    ap.add_argument("--refine", action="store_true", help="re-drawn calibrations with the marker refinement")
    args = ap.parse_args(argv)
    if args.refine:
        return _refined(args)
    sc = Scene(rig=args.rig, seed=args.seed)
    p = sc.p_target_sample
    Tg, targets = _targets(sc)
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


def _targets(sc):
    p = sc.p_target_sample
    Tg = sc.desired_pose(np.zeros(3))
    targets = [(f"40 mm corner {i + 1}", np.eye(3), sc.desired_pose(o))
               for i, o in enumerate(seed000_cube_points(np.zeros(3), 40e-3)[1:5])]
    for deg in (30.0, 60.0):
        Rt = matrix_from_rotvec(np.radians(deg) * np.array([1.0, 0.0, 0.0]))
        R = Rt @ Tg[:3, :3]
        targets.append((f"turned {deg:.0f} deg", Rt, transform_from(R, apply(Tg, p) - R @ p)))
    return Tg, targets


def _refined(args) -> int:
    g = np.random.default_rng([args.seed, 78])
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=False)
    names = None
    X, A, d2 = [], [], {"pos": [], "ang": [], "pos_prior": [], "ang_prior": []}
    pred_p, pred_a, shares = [], [], []
    t0 = time.perf_counter()
    for i in range(args.draws):
        sc = Scene(rig=args.rig, seed=args.seed)
        scan = sc.scan_error_m / np.sqrt(3.0)
        sc.P_sample_ref = sc.P_sample_true + g.normal(scale=scan, size=sc.P_sample_true.shape)
        sc._rng = np.random.default_rng(g.integers(2**32))  # detection noise and the calibration poses' CAD error
        sc._set_rig_est(perturb_rig(sc.rig_true, sc.calibration_error, rng=g))
        prior = sc.rig_covariance
        sc.calibrate()
        if sc.rig_refinement is None:
            print(f"  draw {i}: the refinement failed; left out")
            continue
        p = sc.p_target_sample
        Tg, targets = _targets(sc)
        names = [t[0] for t in targets]
        poses = [Tg] + [t[2] for t in targets]
        dets = [simulate_detections(sc.rig_true, apply(T, sc.P_sample_true), sc.normals_sample @ T[:3, :3].T,
                                    sc.diameters, rng=0, noise=exact).detections for T in poses]
        ms = [sc.tracker.measure(d) for d in dets]
        mg = ms[0]
        ang_g = rotvec_from_matrix(mg.T_rig_sample[:3, :3] @ Tg[:3, :3].T)
        xs, as_, pp, pa, sh = [], [], [], [], []
        for k, (_, Rt, T) in enumerate(targets):
            m = ms[k + 1]
            x = (apply(m.T_rig_sample, p) - apply(T, p)) - (apply(mg.T_rig_sample, p) - apply(Tg, p))
            a = rotvec_from_matrix(m.T_rig_sample[:3, :3] @ T[:3, :3].T) - Rt @ ang_g
            kw = dict(random_cov=np.zeros((6, 6)), systematic_jacobian=m.calibration_jacobian,
                      gauge_T_meas=mg.T_rig_sample, gauge_systematic_jacobian=mg.calibration_jacobian,
                      reference_jacobian=m.reference_jacobian, gauge_reference_jacobian=mg.reference_jacobian,
                      gauge_T_des=Tg)
            b = target_budget(m.T_rig_sample, T, p, calibration_covariance=sc.rig_covariance.covariance,
                              reference_covariance=sc.reference_covariance,
                              calibration_reference_covariance=sc.calibration_reference_covariance, **kw)
            b0 = target_budget(m.T_rig_sample, T, p, calibration_covariance=prior.covariance,
                               reference_sigma_m=scan, **kw)
            d2["pos"].append(x @ np.linalg.solve(b.position_covariance, x))
            d2["ang"].append(a @ np.linalg.solve(b.angle_covariance, a))
            d2["pos_prior"].append(x @ np.linalg.solve(b0.position_covariance, x))
            d2["ang_prior"].append(a @ np.linalg.solve(b0.angle_covariance, a))
            xs.append(x)
            as_.append(a)
            pp.append(np.trace(b.position_covariance))
            pa.append(np.trace(b.angle_covariance))
            sh.append([np.trace(b.parts.get(f"position/{s}", np.zeros((3, 3))))
                       for s in ("tracker_systematic", "reference_scan", "calibration_reference")]
                      + [np.trace(b0.position_covariance)])
        X.append(xs)
        A.append(as_)
        pred_p.append(pp)
        pred_a.append(pa)
        shares.append(sh)
        print(f"  draw {i}: {time.perf_counter() - t0:.0f} s", flush=True)
    X, A = np.array(X), np.array(A)
    n = len(X)
    d = {k: np.array(v).reshape(n, -1) for k, v in d2.items()}
    pred_p, pred_a, shares = np.array(pred_p), np.array(pred_a), np.array(shares)
    print(f"{args.rig}, seed {args.seed}: {n} re-drawn calibrations with the marker refinement, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"{'target':<16} {'pos rms um':>10} {'pred':>6} {'d2':>5} {'prior d2':>8}   {'ang rms urad':>12} {'pred':>7} "
          f"{'d2':>5} {'prior d2':>8}   pred um: rig  markers  cross | a-priori")
    for k, name in enumerate(names):
        sp = np.sqrt(np.mean(shares[:, k], axis=0)[:3].clip(0)) * 1e6
        cr = np.mean(shares[:, k, 2])
        print(f"{name:<16} {1e6 * np.sqrt(np.mean(np.sum(X[:, k] ** 2, 1))):>10.2f} {1e6 * np.sqrt(pred_p[:, k].mean()):>6.2f} "
              f"{d['pos'][:, k].mean():>5.2f} {d['pos_prior'][:, k].mean():>8.2f}   "
              f"{1e6 * np.sqrt(np.mean(np.sum(A[:, k] ** 2, 1))):>12.2f} {1e6 * np.sqrt(pred_a[:, k].mean()):>7.2f} "
              f"{d['ang'][:, k].mean():>5.2f} {d['ang_prior'][:, k].mean():>8.2f}   "
              f"{sp[0]:8.2f} {sp[1]:8.2f} {np.sign(cr) * np.sqrt(abs(cr)) * 1e6:6.2f} | "
              f"{1e6 * np.sqrt(np.mean(shares[:, k, 3])):.2f}")
    print(f"all targets: mean d2 position {d['pos'].mean():.2f} (a-priori model {d['pos_prior'].mean():.2f}), "
          f"angle {d['ang'].mean():.2f} (a-priori {d['ang_prior'].mean():.2f})")
    print("d2: mean Mahalanobis distance under the budget's joint share of the refined rig and markers (3 if right); "
          "prior d2: under the a-priori model; cross: signed root of the cross term's trace.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
