"""``finepose rrbc simulate|fit|correct``: seed 001's RRBC study on the twin, and on user data."""

from __future__ import annotations

import json
import shlex
import sys

import numpy as np

from .. import __version__
from ..errors import InputError

_ROW_KEYS = ("median_pos_unc_mm", "median_pos_cor_mm", "gamma_pos", "median_ang_unc_deg",
             "median_ang_cor_deg", "gamma_ang")


def add_parser(sub) -> None:
    p = sub.add_parser("rrbc", help="RRBC pose compensation (seed 001): simulate, fit, correct",
                       description="Restoration of Rigid Body Condition: correction maps from fiducial poses.")
    rs = p.add_subparsers(dest="rrbc_command", metavar="ACTION")

    s = rs.add_parser("simulate", help="seed 001 Experiments 1 and 2 on the twin; a Table-1 row per sensor")
    s.add_argument("--sensor", choices=("ideal", "laser-tracker", "motion-capture", "all"), default="all",
                   help="sensor model (default: all three)")
    s.add_argument("--seed", type=int, default=0, help="seed of poses and noise (default 0)")
    s.add_argument("--json", action="store_true", help="print JSON ({'rows': [...]})")
    s.add_argument("--figures", metavar="DIR", help="also write seed 001-style figures (PNG) into DIR")
    s.set_defaults(func=_simulate)

    f = rs.add_parser("fit", help="fit X, Y and the fiducial corrections from a pose CSV",
                      description="Reads the fiducial rows of a pose CSV (docs/rrbc.md), solves A X = Y B and "
                                  "writes the correction model; target rows, if any, are scored.")
    f.add_argument("poses", metavar="POSES_CSV")
    f.add_argument("--out", metavar="MODEL_JSON", required=True, help="model file to write")
    f.add_argument("--robot", default="lwr4-j3-locked", help="robot preset of the joints (default lwr4-j3-locked)")
    f.add_argument("--method", choices=("shah", "li", "refine"), default="shah",
                   help="A X = Y B solver (default shah, as seed 001)")
    f.add_argument("--min-gap-mm", type=float, default=1.0, help="marker identification gap in mm (default 1)")
    f.add_argument("--json", action="store_true", help="print JSON")
    f.set_defaults(func=_fit)

    c = rs.add_parser("correct", help="corrected robot poses of the target rows of a pose CSV")
    c.add_argument("model", metavar="MODEL_JSON")
    c.add_argument("poses", metavar="POSES_CSV")
    c.add_argument("--min-gap-mm", type=float, default=1.0, help="marker identification gap in mm (default 1)")
    c.add_argument("--json", action="store_true", help="print JSON")
    c.set_defaults(func=_correct)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def arm_for(name: str):
    """The nominal robot model named ``name`` (a ``finepose.robot`` preset)."""
    try:
        from ..robot import preset  # type: ignore[attr-defined]
    except ImportError:
        preset = None
    if preset is not None:
        return preset(name)
    if name != "lwr4-j3-locked":
        raise InputError(f"unknown robot {name!r}; available: 'lwr4-j3-locked'")
    from ..experiments.rrbc import nominal_arm

    return nominal_arm()


def _gap(args) -> float:
    if not np.isfinite(args.min_gap_mm) or args.min_gap_mm <= 0:
        raise InputError(f"--min-gap-mm must be a positive number, got {args.min_gap_mm}")
    return args.min_gap_mm * 1e-3


def _print_rows(rows) -> None:
    head = f"{'sensor':<16}{'d_unc mm':>10}{'d_cor mm':>10}{'g_pos':>7}{'r_unc deg':>11}{'r_cor deg':>11}{'g_ang':>7}"
    print(head)
    for r in rows:
        print(f"{r['sensor']:<16}{r['median_pos_unc_mm']:>10.3f}{r['median_pos_cor_mm']:>10.3f}{r['gamma_pos']:>7.1%}"
              f"{r['median_ang_unc_deg']:>11.3f}{r['median_ang_cor_deg']:>11.3f}{r['gamma_ang']:>7.1%}")
    if rows and "sigma_L_over_L" in rows[0]:
        print()
        print(f"{'sensor':<16}{'sigma_L/L %':>22}{'psi_med deg':>13}{'sigma_D deg':>13}{'sigma_phi deg':>15}")
        for r in rows:
            sl = "/".join(f"{v * 100:.3f}" for v in r["sigma_L_over_L"])
            print(f"{r['sensor']:<16}{sl:>22}{r['psi_median_deg']:>13.4f}{r['sigma_delta_deg']:>13.4f}"
                  f"{r['sigma_phi_median_deg']:>15.4f}")


def _simulate(args) -> int:
    from ..experiments.rrbc import run_rrbc_experiment

    sensors = ("ideal", "laser-tracker", "motion-capture") if args.sensor == "all" else (args.sensor,)
    exps = []
    for i, s in enumerate(sensors):
        print(f"[{i + 1}/{len(sensors)}] simulating {s} ...", file=sys.stderr)
        exps.append(run_rrbc_experiment(s, seed=args.seed))
    rows = [e.row() for e in exps]
    if args.figures:
        from ..report.rrbc_figures import write_figures

        paths = write_figures(exps, args.figures)
        print(f"wrote {len(paths)} figures to {args.figures}", file=sys.stderr)
    if args.json:
        print(json.dumps({"finepose_version": __version__, "seed": args.seed, "rows": rows}, indent=1))
    else:
        _print_rows(rows)
    return 0


def _load(args, path):
    from ..compensation.io import read_pose_csv
    from ..metrics import identify_markers, pose_from_markers

    table = read_pose_csv(path)
    P = identify_markers(table.markers, min_gap=_gap(args))
    return table, pose_from_markers(P)


def _neighbours(groups_fid, groups_tgt):
    """Indices of each target's fiducials (same group), or ``None`` for all fiducials."""
    idx = [np.nonzero(groups_fid == g)[0] for g in groups_tgt]
    if any(len(i) == 0 for i in idx) or len({len(i) for i in idx}) != 1:
        return None
    return np.stack(idx)


def _fit(args) -> int:
    from ..compensation import RRBC
    from ..compensation.io import write_model

    arm = arm_for(args.robot)
    table, B = _load(args, args.poses)
    fid = table.role == "fiducial"
    if fid.sum() < 3:
        raise InputError(f"{args.poses}: needs at least 3 fiducial rows, got {int(fid.sum())}")
    A = arm.forward(table.q)
    from ..calibration import solve_axyb

    X, Y, info = solve_axyb(A[fid], B[fid], method=args.method)
    model = RRBC.fit(A[fid], B[fid], table.q[fid], X=X, Y=Y)
    write_model(args.out, model, table.group[fid], robot=args.robot,
                command="finepose " + " ".join(shlex.quote(a) for a in sys.argv[1:]), version=__version__)
    out = {"fiducials": int(fid.sum()), "method": args.method,
           "axyb_rms_rotation_deg": float(np.rad2deg(info.rms_rotation)),
           "axyb_rms_translation_mm": float(info.rms_translation * 1e3), "model": args.out}
    tgt = table.role == "target"
    if tgt.any():
        nb = _neighbours(table.group[fid], table.group[tgt])
        res = model.evaluate(A[tgt], B[tgt], table.q[tgt], neighbours=nb)
        out["rows"] = [{"sensor": "user data",
                        "median_pos_unc_mm": float(np.median(res.delta_unc) * 1e3),
                        "median_pos_cor_mm": float(np.median(res.delta_cor) * 1e3),
                        "gamma_pos": float(res.gamma_pos),
                        "median_ang_unc_deg": float(np.rad2deg(np.median(res.rho_unc))),
                        "median_ang_cor_deg": float(np.rad2deg(np.median(res.rho_cor))),
                        "gamma_ang": float(res.gamma_ang)}]
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"fitted {out['fiducials']} fiducials ({args.method}): A X = Y B residual RMS "
              f"{out['axyb_rms_translation_mm']:.3f} mm, {out['axyb_rms_rotation_deg']:.4f} deg; model -> {args.out}")
        if "rows" in out:
            _print_rows(out["rows"])
    return 0


def _correct(args) -> int:
    from ..compensation import pose_errors
    from ..compensation.io import read_model
    from ..geometry import rotvec_from_matrix

    model, groups, robot = read_model(args.model)
    arm = arm_for(robot)
    table, B = _load(args, args.poses)
    tgt = table.role == "target"
    if not tgt.any():
        raise InputError(f"{args.poses}: no target rows")
    nb = _neighbours(groups, table.group[tgt])
    corr = model.correct(B[tgt], table.q[tgt], neighbours=nb)
    A = arm.forward(table.q[tgt])
    rho_u, d_u = pose_errors(corr.T_uncorrected, A)
    rho_c, d_c = pose_errors(corr.T_corrected, A)
    rv = np.rad2deg(rotvec_from_matrix(corr.T_corrected[:, :3, :3]))
    items = [{"pose": int(p), "T_base_flange_corrected_mm": (np.vstack([corr.T_corrected[k, :3], [0, 0, 0, 1]])
                                                                * np.array([1, 1, 1, 1e3])).tolist(),
              "position_mm": (corr.T_corrected[k, :3, 3] * 1e3).tolist(), "rotvec_deg": rv[k].tolist(),
              "pos_err_unc_mm": float(d_u[k] * 1e3), "pos_err_cor_mm": float(d_c[k] * 1e3),
              "ang_err_unc_deg": float(np.rad2deg(rho_u[k])), "ang_err_cor_deg": float(np.rad2deg(rho_c[k]))}
             for k, p in enumerate(table.pose[tgt])]
    if args.json:
        print(json.dumps({"targets": items}, indent=1))
    else:
        print(f"{'pose':>5}{'x mm':>11}{'y mm':>11}{'z mm':>11}{'d_unc mm':>10}{'d_cor mm':>10}{'r_unc deg':>11}{'r_cor deg':>11}")
        for it in items:
            x, y, z = it["position_mm"]
            print(f"{it['pose']:>5}{x:>11.3f}{y:>11.3f}{z:>11.3f}{it['pos_err_unc_mm']:>10.3f}{it['pos_err_cor_mm']:>10.3f}"
                  f"{it['ang_err_unc_deg']:>11.4f}{it['ang_err_cor_deg']:>11.4f}")
    return 0
