"""Reading a run journal back: ``finepose runs show`` and ``finepose runs export``.

:func:`run_summary` gives ``{"run": {...}, "points": [...]}`` (stable keys: per point ``index``,
``status`` in pending/done/skipped/failed, ``attempts``, ``completed_measurements``); the per-point
columns of :data:`COLUMNS` are what the CSV and HDF5 exports hold.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..utils import atomic_write
from .journal import Journal

__all__ = ["run_summary", "export_csv", "export_hdf5", "COLUMNS", "TEXT_COLUMNS"]

# (column, unit/description) of the per-point table; T_rig_sample is exported as 16 columns in CSV.
COLUMNS = (
    ("index", "plan point index"),
    ("status", "pending / done / skipped / failed"),
    ("attempts", "positioning attempts"),
    ("completed_measurements", "instrument measurements recorded complete"),
    ("reason", "why skipped or failed"),
    ("position_error_um", "measurement point vs gauge centre, as the tracker measured it (hold mean)"),
    ("angle_error_deg", "orientation vs planned, as the tracker measured it"),
    ("position_uncertainty_k2_um", "expanded uncertainty (k=2) of the position, largest axis, full budget"),
    ("angle_uncertainty_k2_deg", "expanded uncertainty (k=2) of the orientation, largest axis, full budget"),
    ("servo_steps", "correction steps"),
    ("initial_error_um", "error after the initial move, before any correction"),
    ("initial_angle_error_deg", "angle error after the initial move"),
    ("hold_drift_um", "largest drift of the point during the hold"),
    ("hold_drift_deg", "largest drift of the orientation during the hold"),
    ("path_length_mm", "neutron path length (plan), summed over detectors"),
    ("measurement_id", "instrument measurement id"),
    ("measurement_status", "instrument status"),
    ("true_position_error_um", "twin only: true error, worst during the hold"),
    ("true_angle_error_deg", "twin only: true angle error, worst during the hold"),
    ("time_motion_s", "world time moving between points"),
    ("time_servo_s", "world time servoing"),
    ("time_measurement_s", "world time holding while the instrument measured"),
    ("position_U95_um", "radius around the measured error vector holding the true one with 95 % (3-D), full budget"),
    ("angle_U95_deg", "the same for the orientation's rotation vector"),
    ("position_bound95_um", "95 % upper bound on the length of the position error"),
    ("angle_bound95_deg", "95 % upper bound on the angle error"),
    *((f"position_k2_{a}_um", f"expanded uncertainty (k=2) of the position error's {a} component (tracker axes)")
      for a in "xyz"),
    *((f"angle_k2_{a}_deg", f"expanded uncertainty (k=2) of the rotation vector's {a} component") for a in "xyz"),
    ("n_markers", "fewest markers used by a hold sample"),
    ("marker_ids", "reference markers the hold's measurements used (IDs, space-separated)"),
    ("true_position_in_U95", "twin only: the true error vector (hold mean) within position_U95_um of the measured"),
    ("true_angle_in_U95", "twin only: the same for the orientation"),
)
# columns held as text (CSV and HDF5 strings)
TEXT_COLUMNS = ("status", "reason", "measurement_id", "measurement_status", "marker_ids")


def _state(sessions) -> str:
    if not sessions:
        return "created"
    last = sessions[-1]
    if last["ended_wall"] is None:
        return "running or killed"
    return last["end_state"] or "unknown"


def _flat(p: dict) -> dict:
    r = p.get("result") or {}
    out = {"index": p["index"], "status": p["status"], "attempts": p["attempts"],
           "completed_measurements": p["completed_measurements"], "reason": p["reason"]}
    u = r.get("uncertainty") or {}
    for key, _ in COLUMNS[5:]:
        if key.startswith("time_"):
            out[key] = (r.get("time_s") or {}).get(key[5:-2])
        elif key.startswith(("position_k2_", "angle_k2_")):
            kind, axis = key.split("_k2_")
            v = u.get(f"{kind}_k2_{'um' if kind == 'position' else 'deg'}")
            out[key] = v["xyz".index(axis[0])] if v else None
        elif key == "marker_ids":
            ids = r.get("marker_ids")
            out[key] = None if ids is None else " ".join(str(int(i)) for i in ids)
        elif key == "path_length_mm":
            pl = r.get("path_length_mm")
            out[key] = float(sum(v for v in pl.values() if v is not None)) if pl else None
        else:
            out[key] = r.get(key)
    out["T_rig_sample_mm"] = r.get("T_rig_sample_mm")
    out["uncertainty"] = u or None
    for key in ("true_error_vector_um", "true_angle_vector_deg", "rig_drift_predicted_um", "rig_drift_correction_um",
                "rig_drift_correction_deg", "rig_drift_prior", "at_measurement"):
        if key in r:
            out[key] = r[key]
    return out


def run_summary(path) -> dict:
    """The run and its points, read from the journal (read-only; works while the run goes on)."""
    j = Journal.read(path)
    try:
        meta, sessions, pts = j.meta(), j.sessions(), j.points()
        inputs = j.inputs()
        counts = {s: sum(1 for p in pts if p["status"] == s) for s in ("pending", "done", "skipped", "failed")}
        done = [p["result"] for p in pts if p["status"] == "done" and p["result"]]
        checks = j.events("gauge_check")
        revised = j.events("results_revised")

        def stat(key, f):
            v = [d[key] for d in done if d.get(key) is not None]
            return float(f(v)) if v else None

        world = j.input("world") or {}
        run = {
            "journal": str(path), "run_id": meta.get("run_id"), "finepose_version": meta.get("finepose_version"),
            "state": _state(sessions), "sessions": len(sessions),
            "points": len(pts), "counts": counts,
            "progress": (len(pts) - counts["pending"]) / len(pts) if pts else 0.0,
            "world": world.get("kind"), "seed": world.get("seed"),
            "inputs_sha256": {k: v["sha256"] for k, v in inputs.items()},
            "mean_position_error_um": stat("position_error_um", np.mean),
            "max_position_error_um": stat("position_error_um", np.max),
            "max_angle_error_deg": stat("angle_error_deg", np.max),
            "max_true_position_error_um": stat("true_position_error_um", np.max),
            "max_true_angle_error_deg": stat("true_angle_error_deg", np.max),
            "max_hold_drift_um": stat("hold_drift_um", np.max),
            "median_position_U95_um": stat("position_U95_um", np.median),
            "max_position_U95_um": stat("position_U95_um", np.max),
            # twin only: the share of done points whose true error lies within U95 of the measured one
            "true_position_in_U95": stat("true_position_in_U95", np.mean),
            "true_angle_in_U95": stat("true_angle_in_U95", np.mean),
            "world_time_s": max((d.get("world_time_s") or 0.0) for d in done) if done else 0.0,
            "wall_time_s": float(sum((s["ended_wall"] or s["started_wall"]) - s["started_wall"] for s in sessions)),
            "gauge_checks": [{"point": e["point"], "shift_um": e["data"].get("shift_um"),
                              "shift_deg": e["data"].get("shift_deg"), "world_time_s": e["world"]} for e in checks],
            "commands": j.conn.execute("SELECT COUNT(*) FROM commands").fetchone()[0],
            "interrupted_commands": j.conn.execute("SELECT COUNT(*) FROM commands WHERE state='interrupted'").fetchone()[0],
            "partial_measurements": j.conn.execute("SELECT COUNT(*) FROM instrument WHERE state='partial'").fetchone()[0],
            "last_message": sessions[-1]["message"] if sessions else None,
            # the last revision of the done points' budgets with every gauge check (points, checks,
            # the stated stability's state per kind), None if none was made
            "results_revised": revised[-1]["data"] if revised else None,
        }
        return {"run": run, "points": [_flat(p) for p in pts]}
    finally:
        j.close()


def export_csv(path, csv_path) -> Path:
    """Per-point table (:data:`COLUMNS` plus ``T_rig_sample`` as 16 columns ``T00_mm`` … ``T33_mm``)."""
    s = run_summary(path)
    buf = io.StringIO()
    w = csv.writer(buf)
    names = [c for c, _ in COLUMNS]
    tcols = [f"T{r}{c}_mm" for r in range(4) for c in range(4)]
    w.writerow(names + tcols)
    for p in s["points"]:
        T = p["T_rig_sample_mm"]
        w.writerow([("" if p[c] is None else p[c]) for c in names]
                   + ([f"{v:.9g}" for v in np.ravel(T)] if T is not None else [""] * 16))
    return atomic_write(csv_path, buf.getvalue())


def export_hdf5(path, h5_path) -> Path:
    """HDF5: one dataset per column under ``/points``, ``/points/T_rig_sample_mm`` (n, 4, 4), the run in
    attributes of ``/run`` and the journal's inputs (JSON text) under ``/inputs``."""
    try:
        import h5py
    except ImportError:
        raise InputError("--hdf5 needs h5py: pip install 'finepose[hdf5]'") from None
    import json
    import os
    import tempfile

    s = run_summary(path)
    pts = s["points"]
    h5_path = Path(h5_path)
    fd, tmp = tempfile.mkstemp(prefix=f".{h5_path.name}.", suffix=".tmp", dir=h5_path.parent or ".")
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("points")
            for c, desc in COLUMNS:
                vals = [p[c] for p in pts]
                if c in TEXT_COLUMNS:
                    d = g.create_dataset(c, data=np.array(["" if v is None else str(v) for v in vals], dtype=object),
                                         dtype=h5py.string_dtype())
                else:
                    d = g.create_dataset(c, data=np.array([np.nan if v is None else float(v) for v in vals]))
                d.attrs["description"] = desc
            T = np.array([p["T_rig_sample_mm"] if p["T_rig_sample_mm"] is not None else np.full((4, 4), np.nan)
                          for p in pts], dtype=float)
            d = g.create_dataset("T_rig_sample_mm", data=T)
            d.attrs["description"] = "achieved sample pose in the plan frame (hold mean), translation in mm"
            r = f.create_group("run")
            for k, v in s["run"].items():
                r.attrs[k] = json.dumps(v) if isinstance(v, (dict, list)) or v is None else v
            j = Journal.read(path)
            try:
                ig = f.create_group("inputs")
                for name, v in j.inputs().items():
                    ds = ig.create_dataset(name, data=v["content"], dtype=h5py.string_dtype())
                    ds.attrs["sha256"] = v["sha256"]
            finally:
                j.close()
        os.replace(tmp, h5_path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return h5_path
