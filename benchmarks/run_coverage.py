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
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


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
    a = ap.parse_args(argv)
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

        with tempfile.TemporaryDirectory() as tmp:
            plan = a.plan
            if plan is None:
                plan = Path(tmp) / "plan.json"
                scene = Scene(twin_scene_config(a.scene), seed=0)
                plan.write_text(json.dumps(make_twin_plan(scene, a.points, rng=1)))
            for seed in range(a.first_seed, a.first_seed + a.seeds):
                db = Path(tmp) / f"run-{seed}.db"
                t0 = time.perf_counter()
                out, j = start_run(plan, db, scene_path=a.scene, seed=seed, twin_state_path=str(Path(tmp) / f"t{seed}"))
                j.close()
                pts = _rows(db)
                pooled += pts
                print(_line(f"seed {seed} ({time.perf_counter() - t0:.0f} s)", pts), flush=True)
    print(_line("pooled", pooled))
    print("in: true error vector (hold mean) within U95 of the measured one (goal 93-97 %); z rms: (true - measured) "
          "/ σ per tracker axis")
    return 0


if __name__ == "__main__":
    sys.exit(main())
