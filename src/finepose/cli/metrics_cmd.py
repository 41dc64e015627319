"""``finepose metrics``: seed 001's rigid-body metrics of a pose measuring system from a pose CSV."""

from __future__ import annotations

import json

import numpy as np

from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "metrics",
        help="rigid-body metrics (sigma_L/L, psi, sigma_Delta, sigma_phi) of marker data",
        description="Seed 001 section 4 metrics from a pose CSV (docs/rrbc.md): sigma_L/L_bar per marker pair "
                    "and the median psi from all rows; sigma_Delta from target-fiducial pairs (same group); "
                    "the median sigma_phi from 'branch' rows grouped by Cartesian pose (M >= 4).",
    )
    p.add_argument("poses", metavar="POSES_CSV")
    p.add_argument("--robot", default="lwr4-j3-locked", help="robot preset of the joints (default lwr4-j3-locked)")
    p.add_argument("--min-gap-mm", type=float, default=1.0, help="marker identification gap in mm (default 1)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_metrics)


def _metrics(args) -> int:
    from ..compensation.io import read_pose_csv
    from ..metrics import delta_metric, distance_metric, identify_markers, phi_metric, pose_from_markers, psi_metric
    from .rrbc_cmd import arm_for

    if not np.isfinite(args.min_gap_mm) or args.min_gap_mm <= 0:
        raise InputError(f"--min-gap-mm must be a positive number, got {args.min_gap_mm}")
    table = read_pose_csv(args.poses)
    P = identify_markers(table.markers, min_gap=args.min_gap_mm * 1e-3)
    out = {"poses": int(len(P)), "markers": int(P.shape[1])}
    d = distance_metric(P)
    out["pairs"] = d.pairs.tolist()
    out["sigma_L_over_L"] = d.ratio.tolist()
    out["mean_L_mm"] = (d.mean * 1e3).tolist()
    out["psi_median_deg"] = float(np.rad2deg(psi_metric(P).psi_median))
    B = pose_from_markers(P)
    tgt = np.nonzero(table.role == "target")[0]
    fid = np.nonzero(table.role == "fiducial")[0]
    pairs = [(t, f) for t in tgt for f in fid if table.group[f] == table.group[t]]
    if len(pairs) >= 2:
        A = arm_for(args.robot).forward(table.q)
        out["sigma_delta_deg"] = float(np.rad2deg(delta_metric(A, B, np.array(pairs)).sigma_delta))
    br = np.nonzero(table.role == "branch")[0]
    if br.size:
        groups = np.unique(table.group[br])
        M = max(int(np.sum(table.group[br] == g)) for g in groups)
        R = np.full((len(groups), M, 3, 3), np.nan)
        valid = np.zeros((len(groups), M), dtype=bool)
        for i, g in enumerate(groups):
            rows = br[table.group[br] == g]
            R[i, : len(rows)] = B[rows, :3, :3]
            valid[i, : len(rows)] = True
        if (valid.sum(axis=1) >= 4).any():
            out["sigma_phi_median_deg"] = float(np.rad2deg(phi_metric(R, valid).sigma_phi_median))
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{out['poses']} poses, {out['markers']} markers")
        for (a, b), r, L in zip(out["pairs"], out["sigma_L_over_L"], out["mean_L_mm"]):
            print(f"  sigma_L/L_bar markers {a + 1}-{b + 1}: {r * 100:.4f} %  (L_bar {L:.3f} mm)")
        print(f"  median psi:       {out['psi_median_deg']:.5f} deg")
        if "sigma_delta_deg" in out:
            print(f"  sigma_Delta:      {out['sigma_delta_deg']:.5f} deg")
        if "sigma_phi_median_deg" in out:
            print(f"  median sigma_phi: {out['sigma_phi_median_deg']:.5f} deg")
    return 0
