"""Coverage of the run's per-point U95 in the twin: how often the true error lies within U95.

Runs a plan (default: a 20-point twin plan, ``python -m finepose.run.twin``) in the twin for several
seeds (each seed: another calibration error, other image noise) and counts, over every done point,
the true error vector (hold mean, the twin's truth) within ``position_U95_um`` / ``angle_U95_deg`` of
the measured one — the goal is 93-97 %. Also reads existing journals (``--journals``), e.g. of the
examples::

    PYTHONPATH=src python benchmarks/run_coverage.py --points 20 --seeds 10
    PYTHONPATH=src python benchmarks/run_coverage.py --journals weld.db engin-x.db

Within one run every point shares one calibration draw, so one run's coverage moves by several
points from seed to seed; quote the pooled number over many seeds.

``--rig-drift-um-per-h`` / ``--rig-drift-deg-per-h`` give the runs another drift prior than
``RunConfig``'s default (the stand's stated stability); ``--twin-drift-scale F`` makes the twin's stand
drift F times ``RUN_TWIN_DRIFT`` (a stand less stable than stated); ``--keep DIR`` keeps their journals.

``--decompose`` splits every done point's deviation of the true error from the measured one with the
twin's truth. The run's tracker-to-instrument transform in force is a signed sum of reference
measurements (the gauge-volume calibration's, the gauge re-checks': ``_Run.chain``), and the estimate
is corrected by the drift predicted from the checks, itself a weighted sum of the same references
(``_Run.drift_gains``), so

    ε - ê_corr = Σ_k W_k (e_k + a_k) - ē_t,   W_k = w_k I + Δt G_k

with ``e_k`` the tracker's error (rotation vector, shift of the gauge centre) at reference ``k``, ``a_k``
its alignment error and ``ē_t`` the tracker's error at the point (mean over the hold samples). Each
tracker error is split by re-running the tracker on the same detections with the true rig and true
markers, perspective-corrected ("random": image noise), with the run tracker's treatment of the
perspective bias ("perspective": what it leaves of it; the run's twin corrects it, so ~0), with the
true rig and the scanned markers ("reference_scan"), as the run did ("calibration"), and the stand's
drift since the start ("rig_drift", ``Scene.rig_drift``: through the weights, what the correction
leaves of it). Each source is compared with its share of the budget: RMS, predicted RMS, mean d² (3 if
right), share inside its own U95 ball; "closure" is what the linear split leaves of ε - ê_corr (the arm
moving during the hold, second-order terms). It also prints the coverage of the same points with the
drift term recomputed offline: without a prior, with the stated stability kept as a prior after the
checks (Bayesian) and dropped at the first check (``_Run.PRIOR_AFTER_CHECKS``), with the prior of ``--alt-prior UM_PER_H DEG_PER_H``,
and main's way before this (the estimate uncorrected, the chain's scalar weights, the drift's mean
square ``Δt² (v̂ v̂ᵀ + Σ_v̂)``).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from finepose.geometry import apply, rotvec_from_matrix


def _rows(db) -> list[dict]:
    from finepose.run.results import run_summary

    s = run_summary(db)
    return [p for p in s["points"] if p["status"] == "done" and p.get("true_position_in_U95") is not None]


def _line(name, pts) -> str:
    if not pts:
        return f"{name:<28} no done points with a truth"
    pos = np.mean([p["true_position_in_U95"] for p in pts]) * 100
    ang = np.mean([p["true_angle_in_U95"] for p in pts]) * 100
    u = np.array([p["position_U95_um"] for p in pts])
    ua = np.array([p["angle_U95_deg"] for p in pts]) * 1e3
    # z: the deviation of the truth from the estimate over the budget's σ (largest axis), RMS
    z = []
    for p in pts:
        d = np.asarray(p["true_error_vector_um"]) - np.asarray(p["uncertainty"]["position_estimate_um"])
        k2 = np.asarray(p["uncertainty"]["position_k2_um"]) / 2
        z.append(d / np.where(k2 > 0, k2, np.nan))
    zr = np.sqrt(np.nanmean(np.square(z), axis=0))
    return (f"{name:<28} {len(pts):6d} {pos:8.1f}% {ang:8.1f}% {np.median(u):8.2f} {u.max():8.2f} "
            f"{np.median(ua):8.2f}  {zr[0]:5.2f} {zr[1]:5.2f} {zr[2]:5.2f}")


class _Split:
    """Records, for every tracker measurement of a twin run, its error split by source (see --decompose)."""

    def __init__(self):
        from finepose.run import runner, twin
        from finepose.sim.scene import Scene
        from finepose.tracking import Tracker

        self.frames, self.by_id, self.busy = [], {}, False
        self.scene = None
        self.refs = {}  # the run's reference key -> split of that reference (with its alignment error)
        self.points = []  # per done point: the split of ε - ê and the budget's parts
        self._last_ref = None
        self._cache = {}
        split = self
        o_track, o_scene, o_init = Tracker.measure, Scene.measure, twin.TwinWorld.__init__
        o_ref, o_use, o_result = twin.TwinWorld.reference, runner._Run._use_reference, runner._Run.result
        o_revise = runner._Run.revise_results

        def tracker_measure(tr, det, *a, **k):
            m = o_track(tr, det, *a, **k)
            sc = split.scene
            if not split.busy and sc is not None and tr is getattr(sc.tracker, "_tracker", sc.tracker):
                split.busy = True
                try:
                    extra = [t.measure(det).T_rig_sample for t in split._trackers(sc)]
                except Exception:  # noqa: BLE001 - a reference tracker failing drops this frame from the split
                    extra = None
                finally:
                    split.busy = False
                split.frames.append((m.T_rig_sample, extra, sc.true_T_rig_sample(), sc.rig_drift()))
            return m

        def scene_measure(sc, frames=1):
            split.frames = []
            m = o_scene(sc, frames)
            if sc is split.scene:
                split.by_id[id(m)] = split._aggregate(sc, split.frames)
            return m

        def init(w, *a, **k):
            o_init(w, *a, **k)
            split.scene = w.scene

        def reference(w, T_inst, p, **k):
            out = o_ref(w, T_inst, p, **k)
            m_split = split.by_id.get(split._last_id)
            if m_split is not None:
                # the alignment error the twin drew: the reference minus what the tracker alone implies
                T_ref = np.array(out["T_ref_mm"], float)
                T_ref[:3, 3] *= 1e-3
                e = {kk: v.copy() for kk, v in m_split.items()}
                M = np.asarray(out["measurement"]["T_meas"], float)
                from finepose.geometry import invert
                a = T_ref[:3, 3] - (M @ invert(w.scene.true_T_rig_sample()))[:3, 3]
                e["alignment"] = np.concatenate([np.zeros(3), a])
                split._last_ref = e
            return out

        def use_reference(run, R, T_ref, t=None, measurement=None):
            res = o_use(run, R, T_ref, t, measurement)
            if res["action"] == "re-referenced":
                split.last_reref = run.w.now() if t is None else float(t)
            key = list(run.ref_records)[-1]
            split.refs[key], split._last_ref = split._last_ref, None
            return res

        def result(run, pp, attempt, res, samples, truth, T_des, p_target, *a, **k):
            out = o_result(run, pp, attempt, res, samples, truth, T_des, p_target, *a, **k)
            split._pending.append((samples, truth, T_des, p_target, out, dict(run.chain), run.reference_age()))
            return out

        def revise_results(run):
            n = o_revise(run)
            # every point of the run with the budget of its revised result (all the checks)
            for args in split._pending:
                split._point(run, *args)
            split._pending = []
            return n

        Tracker.measure, Scene.measure, twin.TwinWorld.__init__ = tracker_measure, scene_measure, init
        twin.TwinWorld.reference, runner._Run._use_reference, runner._Run.result = reference, use_reference, result
        runner._Run.revise_results = revise_results
        self._pending = []
        self._last_id = None
        self.last_reref = None
        self.alternatives = {}  # name -> RunConfig: the drift term recomputed with it (offline)
        o_tw_measure = twin.TwinWorld.measure

        def tw_measure(w, frames):
            m = o_tw_measure(w, frames)
            split._last_id = id(m)
            return m

        twin.TwinWorld.measure = tw_measure

    def _trackers(self, sc):
        from finepose.tracking import Tracker

        key = (id(sc), id(sc.P_sample_ref))
        if key not in self._cache:
            kw = dict(normals=sc.normals_sample, tolerance=sc.tolerance, reference_sigma_m=sc.tracker.reference_sigma_m,
                      diameters=sc.diameters)
            # "perspective": what the run's tracker leaves of the bias (0 when it corrects it)
            cp = bool(getattr(sc.tracker, "correct_perspective", False))
            self._cache[key] = (Tracker(sc.rig_true, sc.P_sample_true, correct_perspective=True, **kw),
                                Tracker(sc.rig_true, sc.P_sample_true, correct_perspective=cp, **kw),
                                Tracker(sc.rig_true, sc.P_sample_ref, correct_perspective=cp, **kw))
        return self._cache[key]

    @staticmethod
    def _aggregate(sc, frames) -> dict | None:
        """Per source, the mean over the frames of (rotation vector, shift of the gauge centre) (6,)."""
        from finepose.geometry import invert

        ok = [f for f in frames if f[1] is not None]
        if not ok:
            return None
        g = np.asarray(sc.gauge_volume_rig, float)

        def d6(Ta, Tb, p):  # Ta against Tb at the sample point p: (rotation vector, shift)
            return np.concatenate([rotvec_from_matrix(Ta[:3, :3] @ Tb[:3, :3].T), apply(Ta, p) - apply(Tb, p)])

        out = {k: [] for k in ("random", "perspective", "reference_scan", "calibration", "rig_drift")}
        for T_m, (T_x, T_xb, T_s), T_true, D in ok:
            p = apply(invert(T_true), g)  # the sample point at the gauge centre
            DT = D @ T_true
            out["rig_drift"].append(d6(DT, T_true, p))
            out["random"].append(d6(T_x, DT, p))
            out["perspective"].append(d6(T_xb, T_x, p))
            out["reference_scan"].append(d6(T_s, T_xb, p))
            out["calibration"].append(d6(T_m, T_s, p))
        return {k: np.mean(v, axis=0) for k, v in out.items()}

    def _point(self, run, samples, truth, T_des, p_target, out, chain, age):
        """A done point's split at the end of its run (``chain``, ``age``: its transform in force and
        reference age; the drift estimate of every check, as the revised result)."""
        if not truth:
            return
        e_t = [self.by_id.get(id(m)) for m in samples]
        g = self.by_id.get(id(self.scene.gauge_measurement))
        # the corrected estimate's error is Σ_k W_k u_k - u_t with the budget's weights (the chain's
        # w_k I plus the drift correction's Δt G_k over every reference the drift estimate used)
        gains = run.drift_gains()
        W = {k: w * np.eye(6) for k, w in chain.items()}
        for k, G in gains.items():
            W[k] = W.get(k, np.zeros((6, 6))) + age * G
        refs = {k: (g if k == "g" else self.refs.get(k)) for k in W}
        if any(v is None for v in e_t) or any(v is None for v in refs.values()):
            return
        src = ("random", "perspective", "reference_scan", "calibration", "rig_drift", "alignment")
        split = {}
        for k in src:
            x = sum(Wk @ refs[r].get(k, np.zeros(6)) for r, Wk in W.items())
            split[k] = x - np.mean([e.get(k, np.zeros(6)) for e in e_t], axis=0)
        rec = run.hold_record(samples)
        b = run.budget_of(rec, T_des, p_target, dt=age, chain=chain)
        ev = np.mean([t[0] for t in truth], axis=0)
        av = np.mean([t[1] for t in truth], axis=0)
        dev = np.concatenate([av - b.angle_estimate, ev - b.position_estimate])  # against the corrected estimate
        c = np.concatenate(run.drift_correction(age)[::-1])
        alt = {}  # the same point with another drift term: (estimate shift, position cov, angle cov)
        for name, (cfg, keep) in self.alternatives.items():  # another prior: the whole budget again
            cfg0, run.cfg, run.PRIOR_AFTER_CHECKS = run.cfg, cfg, keep
            try:
                b2 = run.budget_of(rec, T_des, p_target, dt=age, chain=chain)
                c2 = np.concatenate(run.drift_correction(age)[::-1])
            finally:
                run.cfg = cfg0
                del run.PRIOR_AFTER_CHECKS
            alt[name] = (c2 - c, b2.position_covariance, b2.angle_covariance)
        # main's way: the estimate uncorrected, the chain with scalar weights and the drift's mean
        # square Δt² (v̂ v̂ᵀ + Σ_v̂) (a flat-prior posterior of the bias)
        (vp, Svp), (va, Sva) = run.drift_rate()
        refs0 = run.references(dt=age, chain=chain)
        b0 = run.w.budget(samples, T_des, p_target, **({} if refs0 is None else {"references": refs0}))
        alt["uncorrected, mean square (main)"] = (
            -c, b0.position_covariance + age ** 2 * (np.outer(vp, vp) + Svp),
            b0.angle_covariance + age ** 2 * (np.outer(va, va) + Sva))
        self.points.append({"seed": self.scene.seed, "alternatives": alt, "index": out["index"], "split": split,
                            "deviation": dev, "parts": b.parts, "chain": dict(chain), "age_s": age,
                            "P": b.position_covariance, "A": b.angle_covariance})


_BUDGET_OF = {"random": ("tracker_random", "gauge_measurement_random"), "perspective": (),
              "reference_scan": ("reference_scan",), "calibration": ("tracker_systematic",),
              "rig_drift": ("rig_drift",), "alignment": ("gauge_alignment",)}


def decomposition(points) -> str:
    """The per-source table of --decompose (position in µm, angle in µrad)."""
    from finepose.servo.uncertainty import u95_radius

    lines = [f"{'kind':<9}{'source':<16}{'rms':>8}{'pred rms':>9}{'mean d2':>9}{'in own U95':>11}"]
    for kind, sl in (("position", slice(3, 6)), ("angle", slice(0, 3))):
        rows = list(_BUDGET_OF.items()) + [("closure", None), ("total", None)]
        for key, parts in rows:
            if key == "closure":
                e = np.array([p["deviation"][sl] - sum(v[sl] for v in p["split"].values()) for p in points])
                C = None
            elif key == "total":
                e = np.array([p["deviation"][sl] for p in points])
                C = np.array([p[("P" if kind == "position" else "A")] for p in points])
            else:
                e = np.array([p["split"][key][sl] for p in points])
                C = np.array([sum((p["parts"].get(f"{kind}/{q}", np.zeros((3, 3))) for q in parts),
                                  np.zeros((3, 3))) for p in points])
            rms = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))) * 1e6
            if C is None:
                lines.append(f"{kind:<9}{key:<16}{rms:8.2f}")
                continue
            pred = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))) * 1e6
            d2, inside = [], []
            for x, S in zip(e, C):
                w = np.linalg.eigvalsh(S)
                if w[0] <= 1e-30:
                    continue
                d2.append(float(x @ np.linalg.solve(S, x)))
                inside.append(np.linalg.norm(x) <= u95_radius(S))
            nan = float("nan")
            lines.append(f"{kind:<9}{key:<16}{rms:8.2f}{pred:9.2f}{np.mean(d2) if d2 else nan:9.2f}"
                         f"{100 * np.mean(inside) if inside else nan:10.1f}%")
    return "\n".join(lines)


HEADER = (f"{'run':<28} {'points':>6} {'pos in':>9} {'ang in':>9} {'U95 um':>8} {'max um':>8} {'U95 mdeg':>8}"
          "  z rms (x y z)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--plan", default=None, help="a plan.json instead of the twin plan")
    ap.add_argument("--scene", default=None)
    ap.add_argument("--journals", nargs="*", default=None, help="only read these journals")
    ap.add_argument("--decompose", action="store_true", help="split every point's true error by source (twin)")
    ap.add_argument("--keep", default=None, help="keep the runs' journals in this folder")
    ap.add_argument("--rig-drift-um-per-h", type=float, default=None,
                    help="the runs' drift prior (RunConfig; default its default)")
    ap.add_argument("--rig-drift-deg-per-h", type=float, default=None)
    ap.add_argument("--twin-drift-scale", type=float, default=1.0, help="the twin's stand drift (RUN_TWIN_DRIFT, "
                    "where the scene sets none) times this: a stand drifting faster than its stated stability")
    ap.add_argument("--alt-prior", type=float, nargs=2, default=None, metavar=("UM_PER_H", "DEG_PER_H"),
                    help="with --decompose: also the coverage with this drift prior instead (offline, same runs)")
    a = ap.parse_args(argv)
    split = _Split() if a.decompose and not a.journals else None
    if a.twin_drift_scale != 1.0:
        from finepose.run import twin

        twin.RUN_TWIN_DRIFT = {k: [a.twin_drift_scale * x for x in v] for k, v in twin.RUN_TWIN_DRIFT.items()}
    from finepose.run import RunConfig

    config = RunConfig(**{k: v for k, v in (("rig_drift_um_per_h", a.rig_drift_um_per_h),
                                            ("rig_drift_deg_per_h", a.rig_drift_deg_per_h)) if v is not None})
    if split is not None:
        split.alternatives["no prior"] = (RunConfig(rig_drift_um_per_h=0.0, rig_drift_deg_per_h=0.0), "drop")
        split.alternatives["the prior kept after the checks (Bayesian)"] = (config, "keep")
        split.alternatives["the prior dropped at the first check"] = (config, "drop")
        if a.alt_prior:
            split.alternatives[f"prior {a.alt_prior[0]:g} um/h, {a.alt_prior[1]:g} deg/h"] = (RunConfig(
                rig_drift_um_per_h=a.alt_prior[0], rig_drift_deg_per_h=a.alt_prior[1]), "refuted")
    print(HEADER)
    pooled = []
    if a.journals:
        for db in a.journals:
            pts = _rows(db)
            pooled += pts
            print(_line(Path(db).name, pts))
    else:
        from finepose.run import start_run
        from finepose.run.twin import make_twin_plan, twin_scene_config
        from finepose.sim.scene import Scene

        with tempfile.TemporaryDirectory() as tmp_dir:
            tmp = a.keep or tmp_dir
            Path(tmp).mkdir(parents=True, exist_ok=True)
            plan = a.plan
            if plan is None:
                plan = Path(tmp) / "plan.json"
                scene = Scene(twin_scene_config(a.scene), seed=0)
                plan.write_text(json.dumps(make_twin_plan(scene, a.points, rng=1)))
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                db = Path(tmp) / f"run-{seed}.db"
                t0 = time.perf_counter()
                if db.exists():
                    db.unlink()
                out, j = start_run(plan, db, scene_path=a.scene, seed=seed, config=config,
                                   twin_state_path=str(Path(tmp) / f"t{seed}"))
                j.close()
                pts = _rows(db)
                pooled += pts
                print(_line(f"seed {seed} ({time.perf_counter() - t0:.0f} s)", pts), flush=True)
    print(_line("pooled", pooled))
    online = [p["at_measurement"] for p in pooled if p.get("at_measurement")]
    if online:  # the results revised at the end of the run: what they were when the points were measured
        print(f"{'at measurement (pooled)':<28} {len(online):6d} {100 * np.mean([p['true_position_in_U95'] for p in online]):8.1f}% "
              f"{100 * np.mean([p['true_angle_in_U95'] for p in online]):8.1f}% "
              f"{np.median([p['position_U95_um'] for p in online]):8.2f}  (the checks before each point only)")
    if split is not None and split.points:
        print(f"\nsplit of the true error's deviation from the measured one, {len(split.points)} points "
              "(position um, angle urad):")
        print(decomposition(split.points))
        for name, sel in (("transform as calibrated", lambda p: p["chain"] == {"g": 1.0}),
                          ("re-referenced", lambda p: p["chain"] != {"g": 1.0})):
            pts = [p for p in split.points if sel(p)]
            if pts:
                print(f"\n{name}: {len(pts)} points, reference age {np.median([p['age_s'] for p in pts]) / 60:.1f} min "
                      "median")
                print(decomposition(pts))
        from finepose.servo.uncertainty import u95_radius

        for name in split.points[0]["alternatives"]:
            print(f"\ncoverage with the drift term of {name!r} (offline, same runs): points, position, angle")
            for seed in sorted({p["seed"] for p in split.points}) + [None]:
                pts = [p for p in split.points if seed is None or p["seed"] == seed]
                ins = []
                for p in pts:
                    c, P, A = p["alternatives"][name]
                    d = p["deviation"] - c
                    try:
                        ins.append((np.linalg.norm(d[3:]) <= u95_radius(P), np.linalg.norm(d[:3]) <= u95_radius(A)))
                    except Exception as exc:  # noqa: BLE001 - report, do not lose the other numbers
                        ev = [np.linalg.eigvalsh(0.5 * (X + X.T)) for X in (P, A)]
                        print(f"  {name}: seed {p['seed']} point {p['index']}: {exc}; eigenvalues position "
                              f"{ev[0]}, angle {ev[1]}; parts " + ", ".join(
                                  f"{k} {np.linalg.eigvalsh(0.5 * (v + v.T))[0]:.3g}" for k, v in p["parts"].items()))
                        ins.append((np.nan, np.nan))
                ins = np.array(ins, float)
                label = "pooled" if seed is None else f"seed {seed}"
                print(f"  {label:<10} {len(pts):5d} {100 * np.nanmean(ins[:, 0]):7.1f}% {100 * np.nanmean(ins[:, 1]):7.1f}%")
    print("in: true error vector (hold mean) within U95 of the measured one (goal 93-97 %); z rms: (true - measured) "
          "/ σ per tracker axis")
    return 0


if __name__ == "__main__":
    sys.exit(main())
