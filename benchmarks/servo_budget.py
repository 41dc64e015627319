"""Error budget of the servo loop: the cube test with one error source switched off at a time.

Runs seed 000's cube test (10 and 40 mm, centre + 8 corners) in the twin for the paper's
Eq. (3) loop and the finepose loop, over several seeds, and prints the mean and max true
error of the target point per configuration. The difference to the "all sources" row is
what each source costs.

    python benchmarks/servo_budget.py [--seeds 3] [--rig two-camera|six-camera] [--quick]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from finepose.camera.simulate import DetectionNoise
from finepose.experiments.iso_cube import run_cube_test
from finepose.sim.scene import Scene, load_scene_config

CONFIGS = [
    ("all sources", {}, None),
    ("no arm repeatability noise", {"robot": {"repeatability_scale": 0.0}}, None),
    ("no camera calibration error", {"rig": {"calibration_error": "none"}}, None),
    ("no reference-scan error", {"sample": {"scan_error_um": 0.0}}, None),
    ("no image noise / bias / blobs", {}, DetectionNoise(noise=False, perspective_bias=False, spurious_per_image=0.0)),
    ("arm systematic error only", {"robot": {"repeatability_scale": 0.0}, "rig": {"calibration_error": "none"},
                                   "sample": {"scan_error_um": 0.0}},
     DetectionNoise(noise=False, perspective_bias=False, spurious_per_image=0.0)),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--rig", default="two-camera", choices=("two-camera", "six-camera"))
    ap.add_argument("--quick", action="store_true", help="one seed")
    args = ap.parse_args()
    seeds = range(1 if args.quick else args.seeds)
    print(f"servo error budget, {args.rig} rig, seeds {list(seeds)}: true error of the target point [um]")
    print(f"{'configuration':<32} {'controller':<9} {'10mm mean':>9} {'10mm max':>9} {'40mm mean':>9} "
          f"{'40mm max':>9} {'steps':>6}")
    t0 = time.perf_counter()
    for name, overrides, noise in CONFIGS:
        acc = {}
        for seed in seeds:
            scene = Scene(load_scene_config(overrides=overrides), rig=args.rig, seed=seed)
            if noise is not None:
                scene.detection_noise = noise
            scene.calibrate()
            scene.calibrate_gauge_volume()
            res = run_cube_test(scene, edges_mm=(10.0, 40.0), controllers=("paper", "finepose"))
            for c, d in res.items():
                for cube in d["cubes"]:
                    a = acc.setdefault((c, cube["edge_mm"]), [])
                    a.extend(p["error_um"] for p in cube["points"])
                    acc.setdefault((c, "steps"), []).extend(p["steps"] for p in cube["points"])
        for c in ("paper", "finepose"):
            e10, e40 = np.array(acc[(c, 10.0)]), np.array(acc[(c, 40.0)])
            print(f"{name:<32} {c:<9} {e10.mean():>9.1f} {e10.max():>9.1f} {e40.mean():>9.1f} {e40.max():>9.1f} "
                  f"{np.mean(acc[(c, 'steps')]):>6.2f}")
    print(f"({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
