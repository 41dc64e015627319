"""Markers in view on rendered images: tracked fraction of the multi-direction orientations (issue 19).

    python benchmarks/directions_images.py [--seeds 1] [--quick]

Renders the cameras' views of the default sample and its holder (``Scene(images=True)``: textured
metal, defocus, sensor noise; the real detector in tracking mode, with its full-frame search when
a camera loses the markers) with the sample placed at each orientation of `finepose demo
--directions` (``--quick``: ψ = 0, 30, 60, 90° × φ = 0, 120, 240° and 4 random turns; default ψ =
0-90° in 15° × φ in 45° and 12 random turns), the target point at the gauge volume, and measures
once. The sample is placed through the true transforms (this measures what the cameras see and the
detector finds, not the calibration); the tracker's predictions come from the servo side. Prints per
orientation the markers used and the tracker's error against the truth, and the tracked fraction
by tilt.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from finepose.errors import FineposeError
from finepose.experiments.directions import direction_targets, directions_plan
from finepose.geometry import apply, invert, transform_from
from finepose.sim.scene import Scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    plan = directions_plan(args.quick)
    rows = []
    print(f"{'seed':>4} {'kind':<8} {'psi':>5} {'phi':>5} {'status':<14} {'markers':>7} {'err um':>7} {'s':>5}")
    for seed in range(args.seeds):
        scene = Scene(seed=seed, images=True)
        scene.T_rig_sample_gauge = scene.desired_pose(np.zeros(3))  # the orientations, on the true facing pose
        targets = direction_targets(scene, tilts_deg=plan["tilts_deg"], rotations_deg=plan["rotations_deg"],
                                    n_random=plan["n_random"], rng=np.random.default_rng([seed, 19]))
        R0 = scene.R_rig_sample_des_true
        for t in targets:
            R = t.R_turn @ R0
            T = transform_from(R, scene.gauge_volume_rig - R @ scene.p_target_sample)
            t0 = time.perf_counter()
            status, n, err = "tracked", 0, float("nan")
            try:
                scene.robot.move_pose(scene.T_base_rig_true @ T @ invert(scene.T_flange_sample_true))
            except FineposeError:
                status = "unreachable"
            else:
                try:
                    m = scene.measure(1)
                    n = m.n_markers
                    err = float(np.linalg.norm(apply(m.T_rig_sample, scene.p_target_sample) - scene.true_target_rig()) * 1e6)
                    if n < 6:
                        status = "few_markers"
                except FineposeError as exc:
                    status = "lost_tracking"
                    print(f"     {type(exc).__name__}: {exc}"[:200])
            rows.append((t.tilt_deg, status, n))
            print(f"{seed:>4} {t.kind:<8} {t.tilt_deg:>5.1f} {t.rotation_deg:>5.0f} {status:<14} {n:>7d} {err:>7.1f} "
                  f"{time.perf_counter() - t0:>5.1f}", flush=True)
    tilts = np.array([r[0] for r in rows])
    reach = np.array([r[1] != "unreachable" for r in rows])
    ok = np.array([r[1] == "tracked" for r in rows])
    print()
    for lo, hi in ((0, 35), (35, 65), (65, 90.01)):
        sel = (tilts >= lo) & (tilts < hi) & reach
        if sel.any():
            print(f"tilt {lo:>2}-{min(hi, 90):>2.0f} deg: tracked with >= 6 markers {ok[sel].sum()}/{sel.sum()}, "
                  f"markers {min(r[2] for r, s in zip(rows, sel) if s)}-{max(r[2] for r, s in zip(rows, sel) if s)}")
    print(f"all reachable orientations up to 90 deg: {100 * ok[reach].mean():.1f} % tracked with >= 6 markers "
          f"({ok[reach].sum()}/{reach.sum()}; {int((~reach).sum())} unreachable)")


if __name__ == "__main__":
    main()
