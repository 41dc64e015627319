"""Coverage of the per-point uncertainty in `finepose demo` results over several seeds.

    python benchmarks/uncertainty_coverage.py [--rig two-camera|six-camera] [--seeds 5] [--first-seed 0]
                                              [--quick] [--experiment cube|directions] [--full-demo]
                                              [--decompose] [--json FILE]

For every target of every controller the demo reports the servo's own estimate of the error
against the gauge volume and its U95 radius (``finepose.servo.uncertainty.target_budget``); the
twin knows the true error. Reported per controller: the share of targets whose true error vector
lies within U95 of the estimate (position and angle; the acceptance asks 93-97 %), the share
whose true error length is inside the 95 % bound, the mean U95 and the RMS of the standardised
errors per axis (1 if the covariance is right).

``--experiment cube`` (default) runs the cube test of ``finepose demo`` (``--quick``: the 10 and
40 mm cubes, as ``finepose demo --quick``) — the same calls as ``run_demo`` up to the cube test,
without the ISO 9283 cycles after it, which carry no per-point uncertainty (``--full-demo`` runs
``run_demo`` itself). ``--experiment directions`` runs ``finepose demo --directions`` (single
gauge-volume orientation, its default).

``--decompose`` splits every target's true error ``ε = ê - (m_t - m_g) + a + r`` into its
sources with the twin's truth: the tracker is re-run on the same detections with
the true rig and the true markers (leaving image noise and perspective bias: "random"), with
the true rig and the scanned markers (adds the reference scan) and as the servo ran it (adds the
rig calibration); ``r`` is the true motion after the accepting measurement. Each source is
compared with its own share of the budget: RMS (µm), predicted RMS, mean d² (3 if right),
share inside its own U95 ball and the RMS of the standardised error along the budget's largest
axis.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from finepose.experiments.iso_cube import demo_plan, run_cube_test, run_demo
from finepose.geometry import apply, rotvec_from_matrix
from finepose.servo.uncertainty import u95_radius


def coverage(points) -> dict:
    """Coverage statistics of a list of result points (each with an ``uncertainty`` dict or None)."""
    pos_in, ang_in, pos_b, ang_b, zp, za, U, Ua = [], [], [], [], [], [], [], []
    for p in points:
        u = p.get("uncertainty")
        if u is None:
            continue
        ev, ee = np.array(u["true_error_vector_um"]), np.array(u["position_estimate_um"])
        av, ae = np.array(u["true_angle_vector_deg"]), np.array(u["angle_estimate_deg"])
        pos_in.append(np.linalg.norm(ev - ee) <= u["position_U95_um"])
        ang_in.append(np.linalg.norm(av - ae) <= u["angle_U95_deg"])
        pos_b.append(np.linalg.norm(ev) <= u["position_bound95_um"])
        ang_b.append(np.linalg.norm(av) <= u["angle_bound95_deg"])
        zp.append((ev - ee) / (0.5 * np.array(u["position_k2_um"])))
        za.append((av - ae) / (0.5 * np.array(u["angle_k2_deg"])))
        U.append(u["position_U95_um"])
        Ua.append(u["angle_U95_deg"])
    zp, za = np.array(zp).reshape(-1, 3), np.array(za).reshape(-1, 3)
    n = len(pos_in)
    mean = (lambda x: float(np.mean(x))) if n else (lambda x: float("nan"))
    return {
        "n": n,
        "position_inside_U95": mean(pos_in),
        "angle_inside_U95": mean(ang_in),
        "position_inside_bound95": mean(pos_b),
        "angle_inside_bound95": mean(ang_b),
        "position_z_rms": np.sqrt(np.mean(zp**2, axis=0)).tolist() if n else [float("nan")] * 3,
        "angle_z_rms": np.sqrt(np.mean(za**2, axis=0)).tolist() if n else [float("nan")] * 3,
        "mean_U95_um": mean(U),
        "mean_U95_deg": mean(Ua),
    }


# --------------------------------------------------------------------------- runs
def _cube_scene(rig: str, seed: int, quick: bool):
    """The scene of ``run_demo(rig=, seed=, quick=)``, calibrated as it does (same calls, same order)."""
    from finepose.sim.scene import Scene, load_scene_config

    plan = demo_plan(quick, False)
    ov = {"rig": {"preset": rig}, "scene": {"seed": seed}}
    if plan["calibration"]:
        ov["calibration"] = dict(plan["calibration"])
    return Scene(load_scene_config(None, overrides=ov)), plan["edges"]


def _cube_points(rig: str, seed: int, quick: bool, full_demo: bool, decompose: bool) -> tuple[dict, list]:
    """Per controller, the demo's cube-test points of one seed; and the per-source split if asked."""
    if full_demo:
        r = run_demo(rig=rig, seed=seed, quick=quick)
        return {c: [p for cube in d["cubes"] for p in cube["points"]] for c, d in r["controllers"].items()}, []
    scene, edges = _cube_scene(rig, seed, quick)
    split = _Decomposition(scene) if decompose else None
    scene.calibrate()
    scene.calibrate_gauge_volume(frames=8)
    res = run_cube_test(scene, edges_mm=edges)
    return {c: [p for cube in d["cubes"] for p in cube["points"]] for c, d in res.items()}, \
        ([] if split is None else split.records)


def _directions_points(rig: str, seed: int, quick: bool, decompose: bool) -> tuple[dict, list]:
    """Per controller, the targets of ``run_directions_demo(rig=, seed=, quick=)`` (single gauge
    orientation); with ``decompose`` the same calls made here, so the scene can be wrapped."""
    from finepose.experiments import directions as dx

    if not decompose:
        r = dx.run_directions_demo(rig=rig, seed=seed, quick=quick)
        return {c: d["targets"] for c, d in r["directions"]["controllers"].items()}, []
    from finepose.sim.scene import Scene, load_scene_config

    scene = Scene(load_scene_config(None), rig=rig, seed=seed)
    split = _Decomposition(scene)
    scene.calibrate()
    scene.calibrate_gauge_volume(frames=8)
    plan = dx.directions_plan(quick)
    targets = dx.direction_targets(scene, tilts_deg=plan["tilts_deg"], rotations_deg=plan["rotations_deg"],
                                   n_random=plan["n_random"], rng=np.random.default_rng([seed, 19]))
    res = dx.run_directions(scene, targets)
    return {c: d["targets"] for c, d in res["controllers"].items()}, split.records


class _Decomposition:
    """Wraps one scene's tracker and measurement to split each target's true error by source."""

    def __init__(self, scene):
        self.scene, self.records, self._frames, self._by_id = scene, [], [], {}
        self._measure, self._target_uncertainty, self._set_rig_est = (
            scene.measure, scene.target_uncertainty, scene._set_rig_est)
        self._wrap()
        scene.measure, scene.target_uncertainty, scene._set_rig_est = self.measure, self.budget, self.set_rig_est

    def set_rig_est(self, rig, covariance=None):
        """The scene's tracker is replaced by the rig refinement (new rig, refined markers): wrap the new one."""
        self._set_rig_est(rig, covariance)
        self._wrap()

    def _wrap(self):
        """Second trackers on the true rig, with the same weights as the servo's tracker: with the true
        markers ("exact") and with the servo's markers (the scan, or the refinement's markers after it)."""
        from finepose.tracking import Tracker

        s = self.scene
        kw = dict(normals=s.normals_sample, tolerance=s.tolerance, reference_sigma_m=s.tracker.reference_sigma_m)
        self._exact = Tracker(s.rig_true, s.P_sample_true, **kw)  # true rig, true markers
        self._scanned = Tracker(s.rig_true, s.P_sample_ref, **kw)  # true rig, the servo's markers
        self._tracker_measure = s.tracker.measure
        s.tracker.measure = self.tracker_measure

    def tracker_measure(self, det):
        m = self._tracker_measure(det)
        try:
            extra = (self._exact.measure(det).T_rig_sample, self._scanned.measure(det).T_rig_sample)
        except Exception:  # noqa: BLE001 - a second tracker failing only drops this frame from the split
            extra = None
        self._frames.append((extra, self.scene.true_T_rig_sample()))
        return m

    def measure(self, frames: int = 1):
        self._frames.clear()
        m = self._measure(frames)
        p = self.scene.p_target_sample
        ok = [f for f in self._frames if f[0] is not None]
        T_true = ok[-1][1]  # the sample is still while it is measured
        R0 = T_true[:3, :3]

        def rot(T):  # rotation vector of T's rotation against the true one (small)
            return rotvec_from_matrix(T[:3, :3] @ R0.T)

        self._by_id[id(m)] = {
            "true": apply(T_true, p), "exact": np.mean([apply(f[0][0], p) for f in ok], axis=0),
            "scanned": np.mean([apply(f[0][1], p) for f in ok], axis=0), "measured": apply(m.T_rig_sample, p),
            "R_true": R0, "exact_ang": np.mean([rot(f[0][0]) for f in ok], axis=0),
            "scanned_ang": np.mean([rot(f[0][1]) for f in ok], axis=0), "measured_ang": rot(m.T_rig_sample),
        }
        return m

    def budget(self, m, T_des):
        U = self._target_uncertainty(m, T_des)
        s = self.scene
        t, g = self._by_id.get(id(m)), self._by_id.get(id(s.gauge_measurement))
        if t is not None and g is not None:
            # the target's turn against the gauge-volume pose: the gauge's angle error turns with it
            Rt = np.asarray(T_des)[:3, :3] @ s.T_rig_sample_gauge[:3, :3].T
            d = {"random": (t["exact"] - t["true"]) - (g["exact"] - g["true"]),
                 "reference_scan": (t["scanned"] - t["exact"]) - (g["scanned"] - g["exact"]),
                 "calibration": (t["measured"] - t["scanned"]) - (g["measured"] - g["scanned"]),
                 "arm": s.true_target_rig() - t["true"],
                 # angle (rotation vectors): ε_ang - ê_ang = -(m_t - R_turn m_g)
                 "random_ang": t["exact_ang"] - Rt @ g["exact_ang"],
                 "reference_scan_ang": (t["scanned_ang"] - t["exact_ang"]) - Rt @ (g["scanned_ang"] - g["exact_ang"]),
                 "calibration_ang": (t["measured_ang"] - t["scanned_ang"]) - Rt @ (g["measured_ang"] - g["scanned_ang"]),
                 "arm_ang": rotvec_from_matrix(s.true_T_rig_sample()[:3, :3] @ t["R_true"].T)}
            # the rig and the markers are estimated together by the refinement: their sum against the
            # joint share (calibration, markers and the cross term)
            d["systematic"] = d["calibration"] + d["reference_scan"]
            d["systematic_ang"] = d["calibration_ang"] + d["reference_scan_ang"]
            from finepose.servo.uncertainty import _point_jacobian

            # what the budget's systematic share is made of, for the resampling of model_coverage()
            Pd = _point_jacobian(m.T_rig_sample, s.p_target_sample) @ m.calibration_jacobian - \
                _point_jacobian(s.gauge_measurement.T_rig_sample, s.p_target_sample) @ s.gauge_measurement.calibration_jacobian
            Ad = m.calibration_jacobian[:3] - Rt @ s.gauge_measurement.calibration_jacobian[:3]
            gm = s.gauge_measurement
            Pr = _point_jacobian(m.T_rig_sample, s.p_target_sample) @ m.reference_jacobian - \
                _point_jacobian(gm.T_rig_sample, s.p_target_sample) @ gm.reference_jacobian
            Ar = m.reference_jacobian[:3] - Rt @ gm.reference_jacobian[:3]
            # the gauge-volume measurement's image noise is one draw shared by every target of the seed
            Gp = _point_jacobian(gm.T_rig_sample, s.p_target_sample)
            Ga = Rt @ np.hstack([np.eye(3), np.zeros((3, 3))])
            Cg = gm.covariance_image if gm.covariance_image is not None else gm.covariance
            self.records.append({"errors": d, "parts": U.parts, "seed": s.seed, "Pd": Pd, "Ad": Ad,
                                 "Pr": Pr, "Ar": Ar, "joint_covariance": _joint_covariance(s),
                                 "Gp": Gp, "Ga": Ga, "gauge_covariance": Cg,
                                 "calibration_covariance": s.rig_covariance.covariance,
                                 "position_covariance": U.position_covariance,
                                 "angle_covariance": U.angle_covariance})
        return U


def _joint_covariance(scene) -> np.ndarray:
    """Covariance of the stacked (camera parameters, reference markers) errors the budget uses."""
    S = scene.rig_covariance.covariance
    n3 = scene.P_sample_ref.size
    SP = scene.reference_covariance if scene.reference_covariance is not None else \
        scene.tracker.reference_sigma_m**2 * np.eye(n3)
    X = scene.calibration_reference_covariance if scene.calibration_reference_covariance is not None else \
        np.zeros((S.shape[0], n3))
    return np.block([[S, X], [X.T, SP]])


_SOURCES = (  # (split key, budget parts that predict it)
    ("random", ("tracker_random", "gauge_measurement_random")),
    ("calibration", ("tracker_systematic",)),
    ("reference_scan", ("reference_scan",)),
    ("systematic", ("tracker_systematic", "reference_scan", "calibration_reference")),
    ("arm", ("arm_after_acceptance",)),
)
_SYSTEMATIC = ("tracker_systematic", "reference_scan", "calibration_reference")


def decomposition_table(records, kind: str = "position") -> list:
    """Per source: RMS and predicted RMS (µm or µrad), mean d², share inside own U95, z RMS along the largest axis."""
    rows = []
    for key, parts in _SOURCES:
        e = np.array([r["errors"][key if kind == "position" else key + "_ang"] for r in records])
        C = np.array([sum(r["parts"].get(f"{kind}/{k}", np.zeros((3, 3))) for k in parts) for r in records])
        rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
        pred = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2))))
        d2, inside, zl = [], [], []
        for x, S in zip(e, C):
            w, V = np.linalg.eigh(S)
            if w[0] <= 0:
                continue
            y = V.T @ x / np.sqrt(w)
            d2.append(float(y @ y))
            zl.append(y[-1])
            inside.append(np.linalg.norm(x) <= u95_radius(S))
        nan = float("nan")
        rows.append({"kind": kind, "source": key, "unit": "um" if kind == "position" else "urad",
                     "rms": rms * 1e6, "predicted_rms": pred * 1e6,
                     "mean_d2": float(np.mean(d2)) if d2 else nan,
                     "inside_own_U95": float(np.mean(inside)) if inside else nan,
                     "z_rms_largest_axis": float(np.sqrt(np.mean(np.square(zl)))) if zl else nan})
    return rows


def model_coverage(records, n_seeds: int, *, worlds: int = 2000, rng=0, kind: str = "position") -> np.ndarray:
    """Coverage of U95 that a budget which is *exactly right* would show on these targets.

    Resamples the twin's worlds: per seed one error of the rig calibration and the reference
    markers ``(δθ, δP) ~ N(0, Σ)`` (their joint covariance, with the refinement's cross term) shared
    by all its targets (``(J_t D_t - J_g D_g) δθ + (J_t G_t - J_g G_g) δP`` at each) and one image-noise
    error of the gauge-volume measurement (``J_g m_g``, ``R_turn m_g`` for the angle), plus each
    target's own random sources drawn independently from their shares of the budget; a target is
    inside if that error is within its U95. Returns the coverage over ``n_seeds`` randomly chosen
    seeds, one per world (worlds,).
    """
    g = np.random.default_rng(rng)
    seeds = sorted({r["seed"] for r in records})
    by_seed = {s: [r for r in records if r["seed"] == s] for s in seeds}
    prep = {}
    for s, rs in by_seed.items():
        S = rs[0]["joint_covariance"]
        w, V = np.linalg.eigh(S)
        L = V * np.sqrt(np.clip(w, 0.0, None))
        pos = kind == "position"
        Pd = np.array([np.hstack([r["Pd" if pos else "Ad"], r["Pr" if pos else "Ar"]]) for r in rs])  # (k, 3, n)
        shared = _SYSTEMATIC + ("gauge_measurement_random",)
        sysC = np.array([sum(r["parts"].get(f"{kind}/{k}", np.zeros((3, 3))) for k in shared) for r in rs])
        rest = np.array([r[f"{kind}_covariance"] for r in rs]) - sysC
        Lr = np.linalg.cholesky(rest + 1e-30 * np.eye(3))
        U = np.array([u95_radius(r[f"{kind}_covariance"]) for r in rs])
        Cg = rs[0]["gauge_covariance"]
        wg, Vg = np.linalg.eigh(Cg)
        Lg = Vg * np.sqrt(np.clip(wg, 0.0, None))
        Gm = np.array([r["Gp" if pos else "Ga"] for r in rs])  # (k, 3, 6)
        prep[s] = (L, Pd, Lr, U, Lg, Gm)
    out = np.zeros(worlds)
    for i in range(worlds):
        inside = []
        for s in g.choice(seeds, size=n_seeds, replace=len(seeds) < n_seeds):
            L, Pd, Lr, U, Lg, Gm = prep[s]
            dth = L @ g.normal(size=L.shape[1])
            mg = Lg @ g.normal(size=6)
            x = Pd @ dth + Gm @ mg + np.einsum("kij,kj->ki", Lr, g.normal(size=(len(U), 3)))
            inside.append(np.linalg.norm(x, axis=1) <= U)
        out[i] = np.mean(np.concatenate(inside))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="two-camera", choices=("two-camera", "six-camera"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="quick demos (10 and 40 mm cubes; quick directions)")
    ap.add_argument("--experiment", default="cube", choices=("cube", "directions"))
    ap.add_argument("--full-demo", action="store_true", help="cube: run run_demo itself (with the ISO 9283 cycles)")
    ap.add_argument("--decompose", action="store_true", help="split every true error by source (twin's truth)")
    ap.add_argument("--json", help="also write the per-seed statistics to this file")
    ap.add_argument("--records", help="with --decompose: also write the per-target split (pickle) to this file")
    args = ap.parse_args(argv)
    by_ctrl: dict = {}
    per_seed, split = [], []
    t0 = time.perf_counter()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    for seed in seeds:
        if args.experiment == "cube":
            pts, rec = _cube_points(args.rig, seed, args.quick, args.full_demo, args.decompose)
            split.extend(rec)
        else:
            pts, rec = _directions_points(args.rig, seed, args.quick, args.decompose)
            split.extend(rec)
        for c, p in pts.items():
            by_ctrl.setdefault(c, []).extend(p)
        s = coverage([q for p in pts.values() for q in p])
        per_seed.append({"seed": seed, **s})
        print(f"  seed {seed}: {s['n']} targets, position {100 * s['position_inside_U95']:.1f} %, "
              f"angle {100 * s['angle_inside_U95']:.1f} % inside U95 ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"{args.rig} {args.experiment}: seeds {seeds[0]}-{seeds[-1]}{' (quick)' if args.quick else ''}, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"{'controller':<10} {'targets':>7} {'pos in U95':>10} {'ang in U95':>10} {'pos bound':>9} {'ang bound':>9} "
          f"{'U95 um':>7} {'U95 mdeg':>8}  z rms pos (x y z)    z rms ang (x y z)")
    allp, table = [], {}
    for c, pts in list(by_ctrl.items()) + [("all", None)]:
        pts = pts if pts is not None else allp
        if c != "all":
            allp.extend(pts)
        s = table[c] = coverage(pts)
        print(f"{c:<10} {s['n']:>7d} {100 * s['position_inside_U95']:>9.1f}% {100 * s['angle_inside_U95']:>9.1f}% "
              f"{100 * s['position_inside_bound95']:>8.1f}% {100 * s['angle_inside_bound95']:>8.1f}% "
              f"{s['mean_U95_um']:>7.2f} {1e3 * s['mean_U95_deg']:>8.2f}  "
              + " ".join(f"{v:5.2f}" for v in s["position_z_rms"]) + "     "
              + " ".join(f"{v:5.2f}" for v in s["angle_z_rms"]))
    print("in U95: true error vector within U95 of the reported estimate (goal 93-97 %); bound: |true error| <= bound95.")
    if args.records and split:
        import pickle

        from finepose.utils import atomic_write

        atomic_write(args.records, pickle.dumps(split))
    rows = (decomposition_table(split) + decomposition_table(split, "angle")) if split else []
    if rows:
        for kind, unit in (("position", "um"), ("angle", "urad")):
            print(f"\n{kind} error by source, {len(split)} targets (target minus gauge-volume measurement; twin's truth)")
            print(f"{'source':<15} {'rms ' + unit:>9} {'pred ' + unit:>9} {'mean d2':>7} {'in own U95':>10} "
                  f"{'z rms largest axis':>18}")
            for r in rows:
                if r["kind"] == kind:
                    print(f"{r['source']:<15} {r['rms']:>9.2f} {r['predicted_rms']:>9.2f} {r['mean_d2']:>7.2f} "
                          f"{100 * r['inside_own_U95']:>9.1f}% {r['z_rms_largest_axis']:>18.2f}")
        print("mean d2: 3 if the share of the budget explains the source; nan where the budget's share is 0.")
        n = len(seeds)
        mc = model_coverage(split, n)
        lo, med, hi = np.percentile(mc, [5, 50, 95])
        meas = coverage(allp)["position_inside_U95"]
        mc5 = model_coverage(split, 5, rng=1)
        window = float(np.mean((mc5 >= 0.93) & (mc5 <= 0.97)))
        print(f"\nposition coverage an exactly right budget would give on these worlds (resampled calibration "
              f"and noise, 2000 draws):\n  over {n} seeds: mean {100 * mc.mean():.1f} %, median {100 * med:.1f} %, "
              f"5-95 % range {100 * lo:.1f}-{100 * hi:.1f} %; measured {100 * meas:.1f} %, "
              f"P(coverage <= measured) = {np.mean(mc <= meas):.2f}\n  over 5 seeds: "
              + ("" if n == 5 else "5-95 % range {:.1f}-{:.1f} %, ".format(*(100 * np.percentile(mc5, [5, 95]))))
              + f"inside the acceptance's 93-97 % with probability {window:.2f}")
        rows.append({"source": "model_coverage", "seeds": n, "mean": float(mc.mean()), "p5": lo, "median": med,
                     "p95": hi, "measured": meas, "p_le_measured": float(np.mean(mc <= meas)),
                     "p_window_5_seeds": window})
        mca = model_coverage(split, n, kind="angle")
        meas_a = coverage(allp)["angle_inside_U95"]
        print(f"angle, the same: over {n} seeds mean {100 * mca.mean():.1f} %, 5-95 % range "
              + "{:.1f}-{:.1f} %".format(*(100 * np.percentile(mca, [5, 95])))
              + f"; measured {100 * meas_a:.1f} %, P(coverage >= measured) = {np.mean(mca >= meas_a):.2f}")
        rows.append({"source": "model_coverage_angle", "seeds": n, "mean": float(mca.mean()),
                     "p5": float(np.percentile(mca, 5)), "p95": float(np.percentile(mca, 95)), "measured": meas_a,
                     "p_ge_measured": float(np.mean(mca >= meas_a))})
    if args.json:
        from finepose.utils import atomic_write

        atomic_write(args.json, json.dumps({"rig": args.rig, "experiment": args.experiment, "quick": args.quick,
                                            "per_seed": per_seed, "controllers": table, "sources": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
