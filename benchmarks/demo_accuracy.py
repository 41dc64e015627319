"""Accuracy of `finepose demo` over several seeds: one table per rig, aggregated over all targets.

    python benchmarks/demo_accuracy.py [--rig two-camera|six-camera] [--seeds 5] [--images]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from finepose.experiments.iso_cube import run_demo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="two-camera", choices=("two-camera", "six-camera"))
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="quick demos (10 and 40 mm cubes, 3 ISO cycles)")
    args = ap.parse_args()
    rows, iso, times = {}, {}, []
    for seed in range(args.seeds):
        t0 = time.perf_counter()
        r = run_demo(rig=args.rig, seed=seed, quick=args.quick)
        times.append(time.perf_counter() - t0)
        for c, d in r["controllers"].items():
            for cube in d["cubes"]:
                rows.setdefault((c, cube["edge_mm"]), []).extend(cube["points"])
        for c, v in r["iso9283"].items():
            iso.setdefault(c, []).append((v["AP_um"], v["RP_um"]))
    print(f"{args.rig}: seeds 0-{args.seeds - 1}, demo wall time per run {np.mean(times):.1f} s (max {max(times):.1f})")
    print(f"{'controller':<10} {'cube':>4} {'mean um':>8} {'max um':>7} {'mean deg':>8} {'max deg':>8} {'conv':>5} "
          f"{'<=1 corr':>8} {'max steps':>9} {'robot own um':>12}")
    for (c, e), pts in rows.items():
        err = np.array([p["error_um"] for p in pts])
        ang = np.array([p["angle_error_deg"] for p in pts])
        conv = np.mean([p["converged"] for p in pts])
        one = np.mean([p["converged"] and p["steps"] <= 1 for p in pts])
        print(f"{c:<10} {e:>4.0f} {err.mean():>8.1f} {err.max():>7.1f} {ang.mean():>8.4f} {ang.max():>8.4f} "
              f"{100 * conv:>4.0f}% {100 * one:>7.0f}% {max(p['steps'] for p in pts):>9d} "
              f"{np.mean([p['robot_error_um'] for p in pts]):>12.0f}")
    for c, v in iso.items():
        v = np.array(v)
        print(f"ISO 9283 {c}: AP_P mean {v[:, 0].mean():.1f} um (max {v[:, 0].max():.1f}), "
              f"RP_l mean {v[:, 1].mean():.1f} um (max {v[:, 1].max():.1f})")


if __name__ == "__main__":
    main()
