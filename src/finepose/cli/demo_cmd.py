"""``finepose demo``: the main job, run end to end in the digital twin."""

from __future__ import annotations

import json

import numpy as np

from .. import __version__
from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the digital-twin demonstration and print a summary",
        description=(
            "Run finepose end to end in the digital twin. Today this is the registration study: a "
            "simulated 100 x 75 x 10 mm plate with an irregular marker layout is measured from random "
            "poses with missing markers, spurious points and point noise; every measurement is "
            "registered without known correspondences and compared with the truth."
        ),
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--quick", action="store_true", help="fewer trials")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from ..errors import AmbiguousRegistrationError, RegistrationError
    from ..geometry import apply, rotation_angle_between, transform_from_rotvec
    from ..registration import register_markers
    from ..sample.layout import layout_quality
    from ..sample.tre import predicted_tre_fw
    from ..sim.layouts import observe_points, plate_layout

    if args.seed < 0:
        raise InputError(f"--seed must be non-negative, got {args.seed}")
    rng = np.random.default_rng(args.seed)
    tol, noise = 5e-5, 1.5e-5
    trials = 50 if args.quick else 500
    P, _ = plate_layout(15, rng=rng)
    rep = layout_quality(P, tol)
    rows = []
    for n_spurious in (0, 3, 8):
        ok = amb = fail = 0
        errs, preds, angs = [], [], []
        for _ in range(trials):
            T = transform_from_rotvec(rng.normal(size=3), rng.uniform(-0.05, 0.05, 3) + [0, 0, 1.0])
            Q, truth = observe_points(P, T, missing=0.3, n_spurious=n_spurious, noise=noise, rng=rng)
            try:
                r = register_markers(P, Q, tol)
            except AmbiguousRegistrationError:
                amb += 1
                continue
            except RegistrationError:
                fail += 1
                continue
            true = {i: int(k) for i, k in enumerate(truth) if k >= 0}
            ok += {int(i): int(k) for i, k in r.pairs} == true
            centre = P.mean(axis=0, keepdims=True)
            errs.append(float(np.linalg.norm(apply(r.T_ref_meas @ T, centre) - centre)))
            angs.append(float(np.degrees(rotation_angle_between(r.T_ref_meas @ T, np.eye(4)))))
            preds.append(float(predicted_tre_fw(P[r.pairs[:, 1]], centre, noise)[0]))
        rows.append(
            {
                "spurious_points": n_spurious,
                "trials": trials,
                "correct": ok,
                "ambiguous": amb,
                "failed": fail,
                "rms_error_um": float(np.sqrt(np.mean(np.square(errs))) * 1e6) if errs else None,
                "predicted_rms_error_um": float(np.sqrt(np.mean(np.square(preds))) * 1e6) if preds else None,
                "rms_angle_error_deg": float(np.sqrt(np.mean(np.square(angs)))) if angs else None,
            }
        )
    result = {"finepose_version": __version__, "seed": args.seed, "study": "registration",
              "layout": rep.to_dict(), "rows": rows}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"finepose {__version__} demo (seed {args.seed}): registration of a simulated 100 x 75 x 10 mm plate")
    print(f"  15 markers, 30 % missing, point noise {noise * 1e6:.0f} um RMS, tolerance {tol * 1e6:.0f} um; "
          f"layout {'OK' if rep.ok else 'NEEDS ATTENTION'} (largest ambiguous subset: "
          f"{rep.largest_ambiguous_size} markers)")
    print(f"  {'spurious':>8} {'trials':>6} {'correct':>8} {'ambig.':>6} {'failed':>6} "
          f"{'centre err um':>13} {'predicted um':>12} {'angle deg':>10}")
    for r in rows:
        print(f"  {r['spurious_points']:>8} {r['trials']:>6} {r['correct']:>8} {r['ambiguous']:>6} {r['failed']:>6} "
              f"{r['rms_error_um']:>13.2f} {r['predicted_rms_error_um']:>12.2f} {r['rms_angle_error_deg']:>10.5f}")
    return 0
