"""Detector robustness set (finepose.markers.robustness): centre error, z-scores, false detections.

    python benchmarks/robustness.py [--images N] [--seed S] [--intrinsics] [--correction MODE]

Every condition is rendered independently of finepose.markers.render (see the module). Per
condition: markers found / present, false detections, RMS centre error (px), RMS of error / σ
per axis (1 if the reported σ is right; acceptance 0.7-1.5), the largest |z|, markers beyond 5σ,
centres outside their own ellipse, and the rejection reasons.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from finepose.markers.detect import DetectorConfig, detect_markers
from finepose.markers.robustness import CONDITIONS, evaluate, intrinsics_of, make_case


def run(images: int, seed: int, conditions=CONDITIONS, intrinsics: bool = False, correction: str = "cone") -> dict:
    out = {}
    cfg = DetectorConfig(bias_correction=correction)
    for name in conditions:
        errs, zs, false, missed, n, outside, why = [], [], 0, 0, 0, 0, Counter()
        for k in range(images):
            case = make_case(name, rng=seed * 1000 + k)
            det = lambda im, c=case: detect_markers(im, intrinsics=intrinsics_of(c) if intrinsics else None, config=cfg)
            r = evaluate(case, det)
            errs.append(r["errors"]), zs.append(r["z"])
            false += r["false"]
            missed += r["missed"]
            n += r["n_true"]
            outside += r["outside"]
            why.update(r["rejected"])
        e, z = np.concatenate(errs), np.concatenate(zs)
        out[name] = {
            "found": int(e.shape[0]), "present": n, "false": false, "outside": outside,
            "rms_px": float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if e.size else float("nan"),
            "z_rms": np.sqrt(np.mean(z**2, axis=0)).tolist() if z.size else [float("nan")] * 2,
            "z_max": float(np.abs(z).max()) if z.size else float("nan"),
            "beyond_5sigma": int(np.sum(np.any(np.abs(z) > 5, axis=1))),
            "rejected": dict(why),
        }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=4, help="images per condition (default 4)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--intrinsics", action="store_true", help="give the detector the test camera's intrinsics (cone centre)")
    ap.add_argument("--correction", default="cone", choices=("cone", "pole", "r2", "none"),
                    help="DetectorConfig.bias_correction (default cone: the pole without intrinsics)")
    args = ap.parse_args(argv)
    res = run(args.images, args.seed, intrinsics=args.intrinsics, correction=args.correction)
    ran = args.correction if args.intrinsics or args.correction != "cone" else "pole"
    print(f"bias correction: {ran} ({'with' if args.intrinsics else 'no'} intrinsics); "
          f"{args.images} image(s) per condition, seed {args.seed}")
    print(f"{'condition':<14} {'found':>9} {'false':>5} {'rms px':>7} {'z rms u':>7} {'z rms v':>7} {'|z| max':>7} "
          f"{'>5σ':>4} {'outside':>7}  rejected")
    for name, s in res.items():
        print(f"{name:<14} {s['found']:>4}/{s['present']:<4} {s['false']:>5} {s['rms_px']:>7.4f} {s['z_rms'][0]:>7.2f} "
              f"{s['z_rms'][1]:>7.2f} {s['z_max']:>7.1f} {s['beyond_5sigma']:>4} {s['outside']:>7}  "
              + ", ".join(f"{k} {v}" for k, v in sorted(s["rejected"].items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
