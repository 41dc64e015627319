"""``finepose plan``: measurement points and directions -> robot poses (plan.json, plan.csv, figures)."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "plan",
        help="plan robot poses for SScanSS 2 measurement points and directions",
        description=(
            "For every measurement point and direction (SScanSS 2 .measurement + .vecs) find the sample pose "
            "that puts the point at the gauge-volume centre with the direction along a detector's scattering "
            "vector, searching the free angle and all 8 IK branches; keep poses inside the joint limits, free "
            "of collisions, with enough markers visible; minimise the neutron path through the sample. "
            "Writes plan.json, plan.csv and figures into --out (docs/planning.md)."
        ),
    )
    p.add_argument("--instrument", default="stress-spec", metavar="NAME|FILE.json",
                   help="'stress-spec' (default), 'engin-x', or a SScanSS 2 instrument.json")
    p.add_argument("--two-theta", type=float, default=None, metavar="DEG",
                   help="stress-spec only: the detector's scattering angle 2theta (default 90)")
    p.add_argument("--sample", required=True, metavar="MESH", help="sample surface mesh (STL/OBJ/PLY), mm")
    p.add_argument("--sample-units", choices=("mm", "m"), default="mm", help="units of the mesh file (default mm)")
    p.add_argument("--markers", required=True, metavar="FILE", help="reference markers (.fiducial, .txt, .csv)")
    p.add_argument("--points", required=True, metavar="FILE.measurement", help="SScanSS 2 measurement points")
    p.add_argument("--vectors", required=True, metavar="FILE.vecs", help="SScanSS 2 measurement vectors")
    p.add_argument("--scene", default=None, metavar="TOML",
                   help="twin scene file giving the robot, its base, the sample mount and the cameras "
                        "(default: the shipped stress-spec.toml)")
    p.add_argument("--hardware", default=None, metavar="FILE",
                   help="hardware.toml: plan for its scene, instrument, arm and rig calibration (docs/hardware.md)")
    p.add_argument("--robot-urdf", default=None, metavar="FILE.urdf",
                   help="the arm's collision meshes from a vendor URDF (yourdfpy) instead of the capsules; "
                        "it must describe the scene's robot (same base, joint zeros and signs)")
    p.add_argument("--order", choices=("keep", "shortest"), default="keep",
                   help="keep the file order (default) or a short joint-space tour")
    p.add_argument("--clearance-mm", type=float, default=5.0, help="collision clearance (default 5 mm)")
    p.add_argument("--min-markers", type=int, default=6, help="markers that must be visible (default 6)")
    p.add_argument("--max-tre-um", type=float, default=25.0, help="bound on the predicted pose TRE (default 25 um)")
    p.add_argument("--free-angle-step", type=float, default=10.0, metavar="DEG",
                   help="coarse grid of the free angle (default 10 deg)")
    p.add_argument("--no-transitions", action="store_true", help="do not check the moves between points")
    p.add_argument("--no-figures", action="store_true", help="write plan.json and plan.csv only")
    p.add_argument("--out", default="finepose-plan", metavar="DIR", help="output folder (default finepose-plan)")
    p.add_argument("--json", action="store_true", help="print plan.json to stdout instead of the summary")
    p.set_defaults(func=_plan)


class _Progress:
    def __init__(self, total: int, *, enabled: bool):
        self.total, self.done, self.enabled = max(total, 1), 0, enabled
        self.t0 = time.perf_counter()

    def __call__(self, n: int = 1) -> None:
        self.done += n
        if not self.enabled:
            return
        frac = min(self.done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r  [{bar:<30}] {100 * frac:3.0f} %  {time.perf_counter() - self.t0:5.1f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _need_file(path, flag):
    if not Path(path).is_file():
        raise InputError(f"{flag} {path}: no such file")


def _plan(args) -> int:
    import numpy as np

    from ..instrument import load_instrument
    from ..planning import PlanConfig, Planner, PlanSetup, PlanTask, load_sample_mesh, write_plan
    from ..planning.visibility import VisibilityConfig
    from ..sample import MeasurementPoints, load_markers, read_measurement_points, read_vectors

    for path, flag in ((args.sample, "--sample"), (args.markers, "--markers"), (args.points, "--points"),
                       (args.vectors, "--vectors")):
        _need_file(path, flag)
    if args.scene is not None:
        _need_file(args.scene, "--scene")
    if args.robot_urdf is not None:
        _need_file(args.robot_urdf, "--robot-urdf")
    for v, flag in ((args.clearance_mm, "--clearance-mm"), (args.max_tre_um, "--max-tre-um"),
                    (args.free_angle_step, "--free-angle-step")):
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"{flag} must be a positive number, got {v}")
    if args.min_markers < 3:
        raise InputError(f"--min-markers must be at least 3, got {args.min_markers}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    kw = {}
    if args.two_theta is not None:
        if args.instrument != "stress-spec":
            raise InputError("--two-theta applies to --instrument stress-spec only")
        kw["two_theta_deg"] = args.two_theta
    hw = None
    if args.hardware is not None:
        from ..hardware import plan_hardware

        hw = plan_hardware(args.hardware, scene=args.scene, instrument=args.instrument)
    inst = load_instrument(hw.instrument if hw else args.instrument, **kw)
    solid = load_sample_mesh(args.sample, units=args.sample_units)
    markers = load_markers(args.markers) if not args.markers.lower().endswith(".fiducial") else None
    if markers is None:
        from ..sample import read_fiducials

        markers = read_fiducials(args.markers)
    mp = read_measurement_points(args.points)
    V = read_vectors(args.vectors, n_points=len(mp))
    pts = MeasurementPoints(mp.points, vectors=V, enabled=mp.enabled)
    notes = []
    d_mark = solid.surface_distance(markers.P_sample)
    far = np.nonzero(d_mark > 2e-3)[0]
    if far.size:
        notes.append(f"{far.size} marker(s) more than 2 mm from the sample surface (worst {d_mark.max() * 1e3:.1f} mm): "
                     "check that markers and mesh share the sample frame")
    task = PlanTask(solid, markers, pts, inst, notes=notes)
    if hw:
        setup = dataclasses.replace(hw.setup, robot_urdf=args.robot_urdf)
    else:
        setup = PlanSetup.from_scene(args.scene, robot_urdf=args.robot_urdf)
    cfg = PlanConfig(free_angle_step_deg=args.free_angle_step, clearance_mm=args.clearance_mm,
                     transitions=not args.no_transitions,
                     visibility=VisibilityConfig(min_markers=args.min_markers, max_tre_um=args.max_tre_um))
    planner = Planner(task, setup, cfg)
    n = len(pts) * pts.n_alignments
    progress = _Progress(n * (1 if args.no_transitions else 2), enabled=not args.json and sys.stderr.isatty())
    if not args.json:
        links = "capsules" if planner.world.urdf is None else f"URDF meshes of {len(planner.world.links.names)} links"
        print(f"finepose plan: {inst.name}, {len(pts)} points x {pts.n_alignments} alignment(s), "
              f"{len(markers)} markers, robot {setup.arm.name} ({links}) -> {out}/")
        for line in inst.notes + tuple(solid.notes) + tuple(notes):
            print(f"  note: {line}")
    try:
        plan = planner.plan(order=args.order, progress=progress)
    finally:
        progress.close()
    paths = write_plan(plan, out, figures=not args.no_figures)
    if args.json:
        print(paths["plan.json"].read_text(encoding="utf-8"), end="")
        return 0
    d = json.loads(paths["plan.json"].read_text(encoding="utf-8"))
    s = d["summary"]
    fails = ", ".join(f"{k} {v}" for k, v in s["failed"].items()) or "none"
    print(f"  {s['ok']} of {s['entries']} entries planned; not planned: {fails}")
    if cfg.transitions:
        print(f"  transitions: {len(plan.transitions)}, {s['transitions_with_waypoints']} with retreat waypoints, "
              f"{s['transitions_blocked']} blocked")
    print(f"  time: {s['time_s']['points_s']:.1f} s points, {s['time_s']['transitions_s']:.1f} s transitions; "
          f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0
