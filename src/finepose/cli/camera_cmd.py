"""``finepose rig show RIG`` and ``finepose triangulate RIG DETECTIONS``: camera rigs and triangulation.

RIG is a rig file (.toml or .json, format in ``finepose.camera.rig``) or a preset
``preset:seed000-pair`` / ``preset:six-camera``. DETECTIONS is a JSON detections
file (format in ``finepose.camera.detections``). Lengths are printed in mm.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from .. import __version__
from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser("rig", help="show a camera rig", description="Inspect camera rigs (files or presets).")
    rs = p.add_subparsers(dest="rig_command", metavar="ACTION")
    s = rs.add_parser(
        "show",
        help="print a rig's cameras",
        description="Print each camera's intrinsics, position, viewing direction and field of view.",
    )
    s.add_argument("rig", metavar="RIG", help="rig file (.toml/.json) or preset:seed000-pair / preset:six-camera")
    s.add_argument("--json", action="store_true", help="print the rig file contents as JSON")
    s.set_defaults(func=_rig_show)
    p.set_defaults(func=_rig_help(p))

    t = sub.add_parser(
        "triangulate",
        help="match and triangulate per-camera detections",
        description=(
            "Match unlabelled 2D detections across the cameras with epipolar geometry (or by their labels, "
            "if every detection has one) and triangulate them, with 3x3 covariances from the centre covariances."
        ),
    )
    t.add_argument("rig", metavar="RIG", help="rig file (.toml/.json) or preset:NAME")
    t.add_argument("detections", metavar="DETECTIONS", help="detections file (JSON, finepose-detections)")
    t.add_argument("--max-epipolar-px", type=float, default=2.0, help="epipolar gate in px (default 2)")
    t.add_argument("--sigma-px", type=float, default=0.1, help="centre sigma for detections that give none (default 0.1 px)")
    t.add_argument("--json", action="store_true", help="print JSON instead of a table")
    t.set_defaults(func=_triangulate)


def _rig_help(parser):
    def show_help(args) -> int:
        parser.print_help()
        return 2

    return show_help


def _rig_show(args) -> int:
    from ..camera import CameraRig, field_of_view

    rig = CameraRig.load(args.rig)
    if args.json:
        print(json.dumps(rig.to_dict(), indent=2))
        return 0
    print(f"rig {rig.name!r}: {len(rig)} cameras (rig frame; mm, deg)")
    head = f"{'camera':>8} {'W x H px':>11} {'fx px':>10} {'fy px':>10} {'cx px':>8} {'cy px':>8} {'centre mm':>26} {'axis':>22} {'dist mm':>8} {'FOV deg':>11}"
    print(head)
    for cam in rig:
        k = cam.intrinsics
        c = cam.centre_rig * 1e3
        a = cam.axis_rig
        h, v = np.rad2deg(field_of_view(k))
        print(
            f"{cam.name:>8} {k.width:>5}x{k.height:<5} {k.fx:10.2f} {k.fy:10.2f} {k.cx:8.2f} {k.cy:8.2f} "
            f"{c[0]:8.2f},{c[1]:8.2f},{c[2]:8.2f} {a[0]:6.3f},{a[1]:6.3f},{a[2]:6.3f} {np.linalg.norm(c):8.1f} {h:5.2f}x{v:<5.2f}"
        )
    for cam in rig:
        d = ", ".join(f"{v:.4g}" for v in cam.intrinsics.dist)
        extra = ""
        if cam.optics is not None:
            o = cam.optics
            extra = f"; f = {o.focal_length_m * 1e3:g} mm, f/{o.f_number:g}, focus {o.focus_distance_m * 1e3:.1f} mm"
        print(f"  {cam.name}: distortion (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4) = {d}{extra}")
    return 0


def _triangulate(args) -> int:
    from ..camera import CameraRig, Detections, match_detections, tracks_to_arrays, triangulate

    if not (np.isfinite(args.sigma_px) and args.sigma_px > 0):
        raise InputError(f"--sigma-px must be a positive number, got {args.sigma_px}")
    if not (np.isfinite(args.max_epipolar_px) and args.max_epipolar_px > 0):
        raise InputError(f"--max-epipolar-px must be a positive number, got {args.max_epipolar_px}")
    rig = CameraRig.load(args.rig)
    det = Detections.load(args.detections, default_sigma_px=args.sigma_px).for_rig(rig)
    corr = match_detections(rig, det, max_epipolar_px=args.max_epipolar_px)
    uv, cov = tracks_to_arrays(det, corr.tracks)
    tri = triangulate(rig, uv, cov_uv=cov)
    rejected = [
        {"camera": rig[c].name, "detection": int(n), "reason": r} for c, n, r in corr.rejected
    ]
    for row, reason in tri.rejected:
        for c in range(len(rig)):
            if corr.tracks[row, c] >= 0:
                rejected.append({"camera": rig[c].name, "detection": int(corr.tracks[row, c]), "reason": reason})
    points = []
    for n, row in enumerate(tri.index):
        tr = corr.tracks[row]
        S = tri.covariances[n]
        points.append(
            {
                "position_mm": (tri.points[n] * 1e3).tolist(),
                "sigma_um": (np.sqrt(np.diag(S)) * 1e6).tolist(),
                "covariance_mm2": (S * 1e6).tolist(),
                "detections": {rig[c].name: int(tr[c]) for c in range(len(rig)) if tr[c] >= 0},
                "reprojection_px": {rig[c].name: float(tri.reprojection_px[n, c]) for c in range(len(rig)) if tr[c] >= 0},
                "ambiguous": bool(corr.ambiguous[row]),
            }
        )
    if args.json:
        out = {
            "finepose_version": __version__,
            "command": " ".join(["finepose"] + sys.argv[1:]),
            "rig": rig.name,
            "frame": "rig",
            "points": points,
            "rejected": rejected,
        }
        print(json.dumps(out, indent=2))
        return 0
    print(f"{len(points)} points triangulated from {sum(det.counts)} detections in {len(rig)} cameras (rig frame)")
    print(f"{'#':>3} {'x mm':>10} {'y mm':>10} {'z mm':>10} {'sx um':>7} {'sy um':>7} {'sz um':>7} {'views':>5} {'reproj px':>9}")
    for n, p in enumerate(points):
        x, y, z = p["position_mm"]
        sx, sy, sz = p["sigma_um"]
        rp = max(p["reprojection_px"].values())
        flag = "  ambiguous" if p["ambiguous"] else ""
        print(f"{n:>3} {x:10.4f} {y:10.4f} {z:10.4f} {sx:7.2f} {sy:7.2f} {sz:7.2f} {len(p['detections']):>5} {rp:9.3f}{flag}")
    for r in rejected:
        print(f"rejected {r['camera']} detection {r['detection']}: {r['reason']}")
    return 0
