"""Planning speed and completeness: finepose's planner vs a numeric IK baseline (the SScanSS 2 approach).

    PYTHONPATH=src python benchmarks/planning.py [--points 1000] [--subset 50] [--no-transitions]

The task is the welded plate of examples/weld (mesh, markers, scene.toml) with ``--points`` random
points inside the plate (seeded), three directions each (x, y, z: one alignment each) on the
stress-spec preset: ``3 * points`` entries with full checks (IK over the free angle and 8 branches,
joint limits, marker visibility and TRE, collision with clearance, path length averaged over the
gauge volume) and, unless ``--no-transitions``, every move between consecutive entries checked.

Baseline, in the same run on the first ``--subset`` points (x 3 directions): scipy least-squares IK
(``scipy.optimize.least_squares``, trust-region reflective, joint-limit bounds) from the nearest
known pose (the previous solution, the start joints for the first) on the residual "point at the
gauge centre (mm) and direction along the scattering vector (cross product)", converged when the
point is within 0.01 mm and the direction within 0.01 deg; then a collision check at the final pose
only (the same collision world and clearance). Printed: time per entry and feasible entries of
each, and the ratios. Wall time and CPU time (process time) are both printed: the machine may be
shared.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from finepose.geometry import invert
from finepose.instrument import instrument_preset
from finepose.planning import PlanConfig, Planner, PlanSetup, PlanTask, load_sample_mesh
from finepose.sample import MeasurementPoints, read_fiducials

EX = Path(__file__).resolve().parents[1] / "examples" / "weld"


def make_task(n: int, seed: int = 0) -> PlanTask:
    rng = np.random.default_rng(seed)
    P = np.column_stack([rng.uniform(-45, 45, n), rng.uniform(-33, 33, n), rng.uniform(-4, 4, n)]) * 1e-3
    E = np.eye(3)
    V = np.stack([np.tile(E[i], (n, 1)) for i in range(3)])
    solid = load_sample_mesh(EX / "weld_plate.stl")
    return PlanTask(solid, read_fiducials(EX / "weld_plate.fiducial"), MeasurementPoints(P, vectors=V),
                    instrument_preset("stress-spec"))


def baseline(planner: Planner, task: PlanTask, n_points: int):
    """Numeric IK per entry + final-pose collision. Returns (entries, feasible, wall s, cpu s, converged)."""
    setup = planner.setup
    arm = setup.arm
    T_rig_base = invert(setup.T_base_rig)
    inst = task.instrument
    q_vec = inst.detectors[0].scattering_vector
    g = inst.gauge_centre
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    q_prev = setup.q_start.copy()
    feasible = converged = n = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for m in range(n_points):
        p = task.points.points[m]
        for a in range(task.points.n_alignments):
            d = task.points.vectors[a, m, :3]
            n += 1

            def resid(q):
                T = T_rig_base @ arm.forward(q) @ setup.T_flange_sample
                e_pos = (T[:3, :3] @ p + T[:3, 3] - g) * 1e3  # mm
                e_dir = np.cross(T[:3, :3] @ d, q_vec)
                return np.concatenate([e_pos, e_dir])

            x0 = np.clip(q_prev, lo + 1e-9, hi - 1e-9)
            r = least_squares(resid, x0, bounds=(lo, hi), method="trf", xtol=1e-12, ftol=1e-12, max_nfev=200)
            res = resid(r.x)
            ok = np.linalg.norm(res[:3]) < 0.01 and np.degrees(np.arcsin(min(1.0, np.linalg.norm(res[3:])))) < 0.01
            if ok:
                converged += 1
                dist, _ = planner.world.distances(r.x, cutoff=planner.clearance)
                if float(np.min(dist)) >= planner.clearance:
                    feasible += 1
                    q_prev = r.x
    return n, feasible, time.perf_counter() - w0, time.process_time() - c0, converged


def run_planner(task, setup, cfg):
    pl = Planner(task, setup, cfg)
    w0, c0 = time.perf_counter(), time.process_time()
    plan = pl.plan()
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    ok = sum(e.status == "ok" for e in plan.points)
    return pl, plan, ok, wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--subset", type=int, default=50)
    ap.add_argument("--no-transitions", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    setup = PlanSetup.from_scene(EX / "scene.toml")
    cfg = PlanConfig(transitions=not args.no_transitions)

    task = make_task(args.points, args.seed)
    pl, plan, ok, wall, cpu = run_planner(task, setup, cfg)
    n = len(plan.points)
    t_pts, t_tr = plan.timing_s["points_s"], plan.timing_s["transitions_s"]
    from collections import Counter

    print(f"finepose plan: {args.points} points x 3 directions = {n} entries on the weld plate (stress-spec, "
          f"two-camera scene)")
    nan = float("nan")  # (older code without the CPU split)
    c_pts, c_tr = plan.timing_s.get("points_cpu_s", nan), plan.timing_s.get("transitions_cpu_s", nan)
    print(f"  wall {wall:.1f} s (points {t_pts:.1f} s, transitions {t_tr:.1f} s), cpu {cpu:.1f} s (points "
          f"{c_pts:.1f} s, transitions {c_tr:.1f} s); {1e3 * t_pts / n:.1f} ms wall, {1e3 * c_pts / n:.1f} ms cpu "
          "per entry for the poses")
    try:
        import os

        print(f"  load average at the end: {os.getloadavg()[0]:.1f} (2 cores shared: wall > cpu when loaded)")
    except OSError:
        pass
    print(f"  feasible {ok}/{n}; not: {dict(Counter(e.status for e in plan.points if e.status != 'ok'))}")
    if plan.transitions:
        tc = Counter(t.status for t in plan.transitions)
        print(f"  transitions {len(plan.transitions)}: {dict(tc)}, "
              f"{sum(1 for t in plan.transitions if t.waypoints)} with waypoints")
    print(f"  target <= 60 s wall: {'met' if wall <= 60 else 'NOT met'} ({wall:.1f} s)")

    sub = make_task(args.subset, args.seed)
    cfg_sub = PlanConfig(transitions=False)
    pl_s, plan_s, ok_s, wall_s, cpu_s = run_planner(sub, setup, cfg_sub)
    n_s = len(plan_s.points)
    nb, fb, wall_b, cpu_b, conv_b = baseline(pl_s, sub, args.subset)
    print(f"\nsubset: {args.subset} points x 3 = {n_s} entries, poses only (no transitions) for both")
    print(f"  finepose : {1e3 * wall_s / n_s:7.1f} ms/entry wall ({1e3 * cpu_s / n_s:.1f} cpu), feasible {ok_s}/{n_s} "
          "(joint limits, visibility + TRE, collision, shortest path)")
    print(f"  baseline : {1e3 * wall_b / nb:7.1f} ms/entry wall ({1e3 * cpu_b / nb:.1f} cpu), converged {conv_b}/{nb}, "
          f"feasible {fb}/{nb} (final-pose collision only)")
    print(f"  ratio    : baseline/finepose time per entry {wall_b / nb / (wall_s / n_s):.1f}x wall, "
          f"{cpu_b / nb / (cpu_s / n_s):.1f}x cpu; feasible finepose/baseline "
          f"{ok_s / max(fb, 1):.2f} ({ok_s} vs {fb})")


if __name__ == "__main__":
    main()
