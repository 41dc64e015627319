"""The refined markers' posterior against re-drawn refinements: the reference scan's share of a run's points.

Each draw builds the twin of a seed afresh (new reference scan, new a-priori calibration, new
noise), runs ``Scene.calibrate()`` (hand-eye poses and the marker refinement, the run's default) and
compares the refined markers with the truth in two ways:

* the markers themselves: ``δP = P_refined - P_true`` under ``Scene.reference_covariance`` (the
  bundle's ``points_covariance``): mean d² per marker (3 if right), over the whole set (3 N), and
  of its rigid part (the 6 motions of the whole set no pose difference sees: the scan's prior alone
  fixes them; 6 if right);
* the plan's points: each is measured on exact detections (no image noise, no perspective bias)
  with the true rig, once with the refined markers and once with the true ones, and likewise the
  gauge-volume pose; the point's error against the gauge measurement (position at the point at
  the gauge centre, rotation vector; as ``run_coverage.py --decompose`` splits it, a chain of the
  calibration's gauge measurement alone) is compared with the ``reference_scan`` share of
  ``target_budget(references=...)``: RMS, predicted RMS, mean d² (3 if right), in its own U95.

Per draw it also prints the marker images the bundle rejected as gross outliers, the scan's own
rigid part under its prior (the refined set inherits it: no view sees a rigid motion of the whole
set), the part the views see (3 N - 6 dof, d² per dof), the 7 prior-only directions (rigid + the
set's scale) and each point's d² expected given this draw's prior-only part — the points' scan share
is mostly that part, so a shortfall against 3 that the expected d² shares is the draws', not the
posterior's (docs/uncertainty.md, "The six-camera rig's refined markers").

The points of one draw share its markers' error, so a few draws say little (a run of 5 seeds is 5
draws); this draws many::

    PYTHONPATH=src python benchmarks/reference_scan_mc.py --plan examples/weld/plan-stress-spec/plan.json --draws 20
    PYTHONPATH=src python benchmarks/reference_scan_mc.py --plan examples/weld/plan-engin-x/plan.json --draws 10
    PYTHONPATH=src python benchmarks/reference_scan_mc.py --scan-only --draws 40   # the scan's rigid part and scale, per seed
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from finepose.geometry import apply, invert, rigid_motion_basis, rotvec_from_matrix


def draw(scene_path, seed: int, poses, max_points: int) -> dict:
    from finepose.camera.simulate import DetectionNoise, simulate_detections
    from finepose.run.twin import twin_scene_config
    from finepose.servo.uncertainty import target_budget, u95_radius
    from finepose.sim.scene import Scene
    from finepose.tracking import Tracker

    sc = Scene(twin_scene_config(scene_path), seed=seed)
    P_scan = sc.P_sample_ref.copy()  # the reference scan (calibrate() replaces it with the refined markers)
    sc.calibrate()
    S = np.asarray(sc.reference_covariance, float)
    dP = (sc.P_sample_ref - sc.P_sample_true).ravel()
    N = sc.P_sample_true.shape[0]
    per = [dP[3 * i:3 * i + 3] @ np.linalg.solve(S[3 * i:3 * i + 3, 3 * i:3 * i + 3], dP[3 * i:3 * i + 3])
           for i in range(N)]
    Q = rigid_motion_basis(sc.P_sample_true)
    c = Q.T @ dP
    # the draw's own luck: the scan's rigid part under its prior σ² I (what the refined set's rigid
    # part inherits: no view sees it), and δP in the posterior's eigen-directions (largest first)
    c_scan = Q.T @ (P_scan - sc.P_sample_true).ravel()
    lam, U = np.linalg.eigh(S)
    z2 = ((U.T @ dP) ** 2 / lam)[::-1]
    # the part of δP the views see: its complement of the rigid motions, 3 N - 6 dof
    B = np.linalg.svd(np.eye(3 * N) - Q @ Q.T)[0][:, : 3 * N - 6]
    e = B.T @ dP
    # the prior-only part: the rigid motions and the scale of the set (images are blind to a common
    # scale of the rig, the views and the markers: only the scan fixes it), 7 dof. Regressing δP on
    # its coordinates c = Q7ᵀ δP under the posterior, δP = K c + r with r independent of c: given this
    # draw's c, a point's error has mean A K c and covariance A S_r Aᵀ, so its expected d² is
    # tr(C⁻¹ A S_r Aᵀ) + |A K c|²_C (A the point's linear map, applied through the budget)
    sc_dir = sc.P_sample_true.ravel() - Q @ (Q.T @ sc.P_sample_true.ravel())
    Q7 = np.column_stack([Q, sc_dir / np.linalg.norm(sc_dir)])
    c7 = Q7.T @ dP
    K = S @ Q7 @ np.linalg.inv(Q7.T @ S @ Q7)
    S_r = S - K @ Q7.T @ S
    S_r = 0.5 * (S_r + S_r.T)
    m_c = K @ c7
    scale_dir = Q7[:, 6]
    out = {"marker_d2": float(np.mean(per)), "set_d2_per_dof": float(dP @ np.linalg.solve(S, dP)) / (3 * N),
           "rigid_d2": float(c @ np.linalg.solve(Q.T @ S @ Q, c)), "sigma0": sc.rig_refinement.sigma0,
           "n_rejected": int(getattr(sc.rig_refinement, "n_rejected", 0)),
           "scan_rigid_d2": float(c_scan @ c_scan) / sc.scan_error_m ** 2 * 3.0,
           "nonrigid_d2_per_dof": float(e @ np.linalg.solve(B.T @ S @ B, e)) / (3 * N - 6), "eig_z2": z2,
           "similarity_d2": float(c7 @ np.linalg.solve(Q7.T @ S @ Q7, c7)),
           "scan_scale_z2": float(scale_dir @ (P_scan - sc.P_sample_true).ravel()) ** 2 / sc.scan_error_m ** 2 * 3.0,
           "pos_cond": [], "ang_cond": [],
           "pos": [], "ang": [], "sys_pos": [], "sys_ang": []}
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=False)
    kw = dict(normals=sc.normals_sample, tolerance=sc.tolerance, reference_sigma_m=sc.tracker.reference_sigma_m)
    t_ref, t_true = Tracker(sc.rig_true, sc.P_sample_ref, **kw), Tracker(sc.rig_true, sc.P_sample_true, **kw)
    # the run's tracker (refined rig, refined markers) on the same exact detections: the whole
    # systematic error (calibration and scan, estimated together), against the budget's two shares
    # and their cross-covariance
    t_run = Tracker(sc.rig_est, sc.P_sample_ref, calibration_covariance=sc.rig_covariance, **kw)
    g = np.asarray(sc.gauge_volume_rig, float)

    def both(T):
        d = simulate_detections(sc.rig_true, apply(T, sc.P_sample_true), sc.normals_sample @ T[:3, :3].T,
                                sc.diameters, rng=0, noise=exact).detections
        m = t_ref.measure(d)
        return m, t_true.measure(d).T_rig_sample, t_run.measure(d)

    def d6(Ta, Tb, p):
        return np.concatenate([rotvec_from_matrix(Ta[:3, :3] @ Tb[:3, :3].T), apply(Ta, p) - apply(Tb, p)])

    Tg = sc.desired_pose(np.zeros(3))
    mg, Tg_true, rg = both(Tg)
    pg = apply(invert(Tg), g)
    eg = d6(mg.T_rig_sample, Tg_true, pg)
    ref = {"T_meas": mg.T_rig_sample, "p_target_sample": pg, "random_cov": np.zeros((6, 6)),
           "reference_jacobian": mg.reference_jacobian}
    eg_sys = d6(rg.T_rig_sample, Tg_true, pg)
    ref_sys = {"T_meas": rg.T_rig_sample, "p_target_sample": pg, "random_cov": np.zeros((6, 6)),
               "systematic_jacobian": rg.calibration_jacobian, "reference_jacobian": rg.reference_jacobian}
    rng = np.random.default_rng(seed)
    pick = poses if len(poses) <= max_points else [poses[i] for i in np.sort(rng.choice(len(poses), max_points, False))]
    for T in pick:
        try:
            m, T_true, mr = both(T)
        except Exception:  # noqa: BLE001 - a pose the tracker cannot measure is left out
            continue
        p = apply(invert(T), g)
        e = eg - d6(m.T_rig_sample, T_true, p)  # ε - ê of the chain {gauge: +1}: Σ w_k e_k - e_t
        b = target_budget(m.T_rig_sample, T, p, random_cov=np.zeros((6, 6)), reference_jacobian=m.reference_jacobian,
                          reference_sigma_m=sc.tracker.reference_sigma_m, references=[(1.0, ref)],
                          reference_covariance=S)
        for key, x, C in (("ang", e[:3], b.parts["angle/reference_scan"]), ("pos", e[3:], b.parts["position/reference_scan"])):
            out[key].append((x, C, np.linalg.norm(x) <= u95_radius(C)))
        # the same share's expected d² given this draw's prior-only part (see above)
        kw_b = dict(random_cov=np.zeros((6, 6)), reference_jacobian=m.reference_jacobian,
                    reference_sigma_m=sc.tracker.reference_sigma_m, references=[(1.0, ref)])
        b_r = target_budget(m.T_rig_sample, T, p, reference_covariance=S_r, **kw_b)
        b_m = target_budget(m.T_rig_sample, T, p, reference_covariance=np.outer(m_c, m_c), **kw_b)
        for key, k in (("ang_cond", "angle/reference_scan"), ("pos_cond", "position/reference_scan")):
            C = b.parts[k]
            out[key].append(float(np.trace(np.linalg.solve(C, b_r.parts[k] + b_m.parts[k]))))
        e = eg_sys - d6(mr.T_rig_sample, T_true, p)
        b = target_budget(mr.T_rig_sample, T, p, random_cov=np.zeros((6, 6)), systematic_jacobian=mr.calibration_jacobian,
                          calibration_covariance=sc.rig_covariance.covariance, reference_jacobian=mr.reference_jacobian,
                          reference_sigma_m=sc.tracker.reference_sigma_m, references=[(1.0, ref_sys)],
                          reference_covariance=S, calibration_reference_covariance=sc.calibration_reference_covariance)
        for key, x, C in (("sys_ang", e[:3], b.angle_covariance), ("sys_pos", e[3:], b.position_covariance)):
            out[key].append((x, C, np.linalg.norm(x) <= u95_radius(C)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plan", default="examples/weld/plan-stress-spec/plan.json")
    ap.add_argument("--scene", default=None, help="default: the plan's scene")
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--points", type=int, default=40, help="plan points measured per draw (a random subset)")
    ap.add_argument("--scan-only", action="store_true",
                    help="only the scan's rigid part per seed (no calibration; fast): d² under its prior σ² I (6 if right)")
    a = ap.parse_args(argv)
    plan = json.loads(Path(a.plan).read_text())
    scene = a.scene or plan.get("scene")
    if a.scan_only:
        from finepose.run.twin import twin_scene_config
        from finepose.sim.scene import Scene

        cfg = twin_scene_config(scene)
        d2, z2 = [], []
        for s in range(a.first_seed, a.first_seed + a.draws):
            sc = Scene(cfg, seed=s)
            Q = rigid_motion_basis(sc.P_sample_true)
            dP = (sc.P_sample_ref - sc.P_sample_true).ravel()
            c = Q.T @ dP
            u = sc.P_sample_true.ravel() - Q @ (Q.T @ sc.P_sample_true.ravel())  # the set's scale
            d2.append(float(c @ c) / sc.reference_sigma_m ** 2)
            z2.append(float(u @ dP) ** 2 / float(u @ u) / sc.reference_sigma_m ** 2)
            print(f"seed {s}: the scan's rigid part d2 {d2[-1]:.2f}, its scale z2 {z2[-1]:.2f}", flush=True)
        print(f"{a.draws} seeds: rigid part mean {np.mean(d2):.2f} (6 if right), first five {np.mean(d2[:5]):.2f}; "
              f"scale mean {np.mean(z2):.2f} (1 if right), first five {np.mean(z2[:5]):.2f}")
        return 0
    poses = []
    for pt in plan["points"]:
        if pt.get("T_rig_sample") is not None and pt.get("enabled", True):
            T = np.array(pt["T_rig_sample"], float)
            T[:3, 3] *= 1e-3
            poses.append(T)
    t0 = time.perf_counter()
    rows = []
    print(f"{'seed':>5} {'sigma0':>7} {'rej':>4} {'marker d2':>10} {'set d2/dof':>11} {'rigid d2':>9} {'scan rigid':>10} "
          f"{'seen d2/dof':>11} {'sim7':>6} {'E pos':>6} {'E ang':>6} "
          f"{'pos rms':>8} {'pred':>6} {'d2':>5} {'ang rms':>8} {'pred':>6} {'d2':>5}")

    def stats(items):
        e = np.array([x for x, _, _ in items])
        C = np.array([C for _, C, _ in items])
        d2 = [x @ np.linalg.solve(S, x) for x, S, _ in items]
        return (np.sqrt(np.mean(np.sum(e ** 2, 1))) * 1e6, np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2))) * 1e6,
                float(np.mean(d2)), 100 * float(np.mean([i for _, _, i in items])))

    for s in range(a.first_seed, a.first_seed + a.draws):
        r = draw(scene, s, poses, a.points)
        rows.append(r)
        ps, an = stats(r["pos"]), stats(r["ang"])
        sp, sa = stats(r["sys_pos"]), stats(r["sys_ang"])
        print(f"{s:5d} {r['sigma0']:7.3f} {r['n_rejected']:4d} {r['marker_d2']:10.2f} {r['set_d2_per_dof']:11.3f} "
              f"{r['rigid_d2']:9.2f} {r['scan_rigid_d2']:10.2f} {r['nonrigid_d2_per_dof']:11.3f} "
              f"{r['similarity_d2']:6.2f} {np.mean(r['pos_cond']):6.2f} {np.mean(r['ang_cond']):6.2f} "
              f"{ps[0]:8.2f} {ps[1]:6.2f} {ps[2]:5.2f} {an[0]:8.2f} {an[1]:6.2f} {an[2]:5.2f}   "
              f"systematic {sp[0]:6.2f} {sp[1]:6.2f} {sp[2]:5.2f} {sa[0]:7.2f} {sa[1]:7.2f} {sa[2]:5.2f}", flush=True)
    ps = stats([x for r in rows for x in r["pos"]])
    an = stats([x for r in rows for x in r["ang"]])
    print(f"\n{a.draws} draws, {len(rows[0]['pos'])} points each, {time.perf_counter() - t0:.0f} s ({Path(a.plan).name})")
    print(f"markers: mean d2 per marker {np.mean([r['marker_d2'] for r in rows]):.2f} (3 if right), "
          f"whole set per dof {np.mean([r['set_d2_per_dof'] for r in rows]):.3f} (1), "
          f"rigid part {np.mean([r['rigid_d2'] for r in rows]):.2f} (6)")
    print(f"  the scan's own rigid part on these seeds (under its prior; the refined set inherits it): "
          f"{np.mean([r['scan_rigid_d2'] for r in rows]):.2f} (6 over many seeds); the part the views see "
          f"(3 N - 6 dof) d2 per dof {np.mean([r['nonrigid_d2_per_dof'] for r in rows]):.3f} (1); "
          f"{sum(r['n_rejected'] for r in rows)} marker images rejected, sigma0 max {max(r['sigma0'] for r in rows):.3f}")
    z2 = np.array([r["eig_z2"] for r in rows if r["eig_z2"].size == rows[0]["eig_z2"].size])
    bins = np.array_split(np.arange(z2.shape[1]), 6)
    print("  deltaP in the posterior's eigen-directions (largest variance first; 1 if right): " + ", ".join(
        f"{'top 6' if k == 0 else f'{b[0]}-{b[-1]}'}: {z2[:, b].mean():.2f}" for k, b in enumerate([np.arange(6)] + [
            b[b >= 6] for b in bins])))
    print(f"points' reference_scan share, position: rms {ps[0]:.2f} um, predicted {ps[1]:.2f} um, mean d2 {ps[2]:.2f}, "
          f"in own U95 {ps[3]:.1f} %")
    print(f"points' reference_scan share, angle:    rms {an[0]:.2f} urad, predicted {an[1]:.2f} urad, mean d2 {an[2]:.2f}, "
          f"in own U95 {an[3]:.1f} %")
    print(f"  expected mean d2 given the draws' prior-only part (rigid + scale, mean d2 "
          f"{np.mean([r['similarity_d2'] for r in rows]):.2f} of 7; the scan's scale alone "
          f"{np.mean([r['scan_scale_z2'] for r in rows]):.2f} of 1): position "
          f"{np.mean([x for r in rows for x in r['pos_cond']]):.2f}, angle {np.mean([x for r in rows for x in r['ang_cond']]):.2f}")
    sp = stats([x for r in rows for x in r["sys_pos"]])
    sa = stats([x for r in rows for x in r["sys_ang"]])
    print(f"points' whole systematic error (calibration + scan + their cross-covariance), position: rms {sp[0]:.2f} um, "
          f"predicted {sp[1]:.2f} um, mean d2 {sp[2]:.2f}, in own U95 {sp[3]:.1f} %")
    print(f"points' whole systematic error, angle: rms {sa[0]:.2f} urad, predicted {sa[1]:.2f} urad, mean d2 {sa[2]:.2f}, "
          f"in own U95 {sa[3]:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
