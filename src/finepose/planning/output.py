"""Plan outputs: ``plan.json`` (stable keys, docs/planning.md), ``plan.csv`` and figures."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..utils import atomic_write

__all__ = ["plan_to_dict", "plan_to_csv", "write_plan", "PLAN_FORMAT"]

PLAN_FORMAT = "finepose-plan"
FRAME = ("plan frame = the twin's rig frame: origin at the gauge-volume centre, x along the camera baseline, "
         "y up, z from the gauge volume towards the cameras; mm. T_rig_sample maps sample-frame points "
         "(the .measurement/.fiducial/mesh frame) into it. joints_deg are the nominal-model joints of the "
         "robot for T_base_rig and T_flange_sample below.")


def _f(x, nd=9):
    if x is None:
        return None
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, nd)


def _T_mm(T) -> list | None:
    if T is None:
        return None
    M = np.array(T, dtype=float).copy()
    M[:3, 3] *= 1e3
    return [[_f(v, 12) for v in row] for row in M]


def plan_to_dict(plan) -> dict:
    """The JSON-ready plan (see docs/planning.md for every key)."""
    inst = plan.task.instrument
    setup = plan.setup
    urdf = plan_world_urdf(setup)
    pts = []
    for e in plan.points:
        pts.append({
            "index": e.index,
            "point": e.point,
            "alignment": e.alignment,
            "enabled": e.enabled,
            "status": e.status,
            "reason": e.reason,
            "point_mm": [_f(v * 1e3) for v in e.point_sample],
            "directions": {k: [_f(x, 12) for x in v] for k, v in e.directions.items()},
            "T_rig_sample": _T_mm(e.T_rig_sample),
            "joints_deg": None if e.joints is None else [_f(v, 9) for v in np.degrees(e.joints)],
            "branch": e.branch,
            "free_angle_deg": _f(e.free_angle_deg, 6),
            "path_length_mm": None if e.path_length_mm is None else {k: _f(v, 9) for k, v in e.path_length_mm.items()},
            "clearance_mm": _f(e.clearance_mm, 4),
            "clearance_pair": e.clearance_pair,
            "markers_visible": e.markers_visible,
            "predicted_tre_um": _f(e.predicted_tre_um, 4),
        })
    trans = []
    for t in plan.transitions:
        trans.append({
            "from": t.from_index,
            "to": t.to_index,
            "status": t.status,
            "reason": t.reason,
            "waypoints_deg": [[_f(v, 9) for v in np.degrees(w)] for w in t.waypoints],
            "clearance_mm": _f(t.clearance_mm, 4),
            "joint_motion_deg": _f(t.joint_motion_deg, 4),
        })
    ok = [e for e in plan.points if e.status == "ok"]
    return {
        "format": PLAN_FORMAT,
        "version": 1,
        "finepose": __version__,
        "frame": FRAME,
        "gauge_centre_mm": [_f(v * 1e3) for v in inst.gauge_centre],
        "beam_direction": [_f(v, 12) for v in inst.beam_direction],
        "detectors": {d.name: {"diffracted_beam": [_f(v, 12) for v in d.diffracted_beam],
                               "scattering_vector": [_f(v, 12) for v in d.scattering_vector]}
                      for d in inst.detectors},
        "instrument": inst.name,
        "robot": setup.arm.name,
        "robot_collision": "capsules" if urdf is None else f"urdf {urdf}",
        "scene": setup.source,
        "T_base_rig": _T_mm(setup.T_base_rig),
        "T_flange_sample": _T_mm(setup.T_flange_sample),
        "start_joints_deg": [_f(v, 9) for v in np.degrees(setup.q_start)],
        "settings": {
            "clearance_mm": plan.config.clearance_mm,
            "joint_margin_deg": plan.config.joint_margin_deg,
            "free_angle_step_deg": plan.config.free_angle_step_deg,
            "min_markers": plan.config.visibility.min_markers,
            "min_cameras": plan.config.visibility.min_cameras,
            "max_tre_um": plan.config.visibility.max_tre_um,
            "gauge_samples": plan.config.gauge_samples ** 3,
        },
        "order": list(plan.order),
        "summary": {"entries": len(plan.points), "ok": len(ok),
                    "failed": {s: sum(1 for e in plan.points if e.status == s)
                               for s in sorted({e.status for e in plan.points} - {"ok"})},
                    "transitions_blocked": sum(1 for t in plan.transitions if t.status != "ok"),
                    "transitions_with_waypoints": sum(1 for t in plan.transitions if t.waypoints),
                    "time_s": {k: round(v, 3) for k, v in plan.timing_s.items()}},
        "notes": list(plan.notes),
        "points": pts,
        "transitions": trans,
    }


def plan_to_csv(plan) -> str:
    """One row per plan entry (mm, deg)."""
    names = [d.name for d in plan.task.instrument.detectors]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["index", "point", "alignment", "status", "x_mm", "y_mm", "z_mm", "branch", "free_angle_deg"]
               + [f"path_length_mm_{n}" for n in names]
               + ["clearance_mm", "markers_visible", "predicted_tre_um"] + [f"j{i}_deg" for i in range(1, 7)] + ["reason"])
    for e in plan.points:
        q = [""] * 6 if e.joints is None else [f"{v:.6f}" for v in np.degrees(e.joints)]
        pl = [("" if e.path_length_mm is None or n not in e.path_length_mm else f"{e.path_length_mm[n]:.4f}")
              for n in names]
        w.writerow([e.index, e.point, e.alignment, e.status] + [f"{v * 1e3:.4f}" for v in e.point_sample]
                   + ["" if e.branch is None else e.branch,
                      "" if e.free_angle_deg is None else f"{e.free_angle_deg:.3f}"] + pl
                   + ["" if e.clearance_mm is None else f"{e.clearance_mm:.2f}",
                      "" if e.markers_visible is None else e.markers_visible,
                      "" if e.predicted_tre_um is None else f"{e.predicted_tre_um:.2f}"] + q + [e.reason or ""])
    return buf.getvalue()


def write_plan(plan, out_dir, *, figures: bool = True) -> dict:
    """Write ``plan.json`` and ``plan.csv`` (and figures) into ``out_dir`` atomically; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = plan_to_dict(plan)
    paths = {"plan.json": atomic_write(out / "plan.json", json.dumps(d, indent=1) + "\n"),
             "plan.csv": atomic_write(out / "plan.csv", plan_to_csv(plan))}
    if figures:
        from .figures import plan_figures

        paths.update(plan_figures(plan, out))
    return paths


def plan_world_urdf(setup):
    """The URDF path the set-up's collision world uses, or None (capsules)."""
    u = getattr(setup, "robot_urdf", None)
    return None if u is None else str(getattr(u, "path", u))
