"""CSV files of robot joints and per-pose marker positions, and RRBC model files.

Pose CSV (one row per robot pose; lines starting with ``#`` are comments)::

    pose,role,group,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg,m1_x_mm,m1_y_mm,m1_z_mm,m2_x_mm,...

* ``pose`` — any integer id;
* ``role`` — ``target``, ``fiducial`` or ``branch``;
* ``group`` — integer: a target and the fiducials that surround it share a group (seed 001
  Experiment 1); ``branch`` rows of one Cartesian pose reached by different IK branches share a
  group (Experiment 2);
* ``q1_deg..q6_deg`` — the joint vector commanded, degrees (the robot's own pose is the forward
  kinematics of the nominal model);
* ``m<i>_{x,y,z}_mm`` — marker ``i`` as measured by the sensor, millimetres, sensor frame, in any
  order per row (markers are identified by their centroid distances).

Model JSON (written by ``finepose rrbc fit``): ``X`` = ``T_flange_target`` and ``Y`` =
``T_base_sensor`` as 4x4 lists with translations in mm, the fiducials' joints in degrees and
their corrections ``Lambda`` (3x3) and ``lambda_mm``, plus the command line and version.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import FileFormatError
from .rrbc import RRBC

__all__ = ["PoseTable", "ROLES", "read_model", "read_pose_csv", "write_model", "write_pose_csv"]

ROLES = ("target", "fiducial", "branch")


@dataclass(frozen=True)
class PoseTable:
    """Rows of a pose CSV in SI units.

    ``pose`` ``(n,)`` int, ``role`` ``(n,)`` str, ``group`` ``(n,)`` int, ``q`` ``(n, 6)`` rad,
    ``markers`` ``(n, N, 3)`` m (sensor frame, as measured).
    """

    pose: np.ndarray
    role: np.ndarray
    group: np.ndarray
    q: np.ndarray
    markers: np.ndarray

    def select(self, role: str) -> "PoseTable":
        """The rows with one role."""
        m = self.role == role
        return PoseTable(self.pose[m], self.role[m], self.group[m], self.q[m], self.markers[m])


def read_pose_csv(path) -> PoseTable:
    """Read a pose CSV (format in the module docstring); errors name the file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read ({exc.strerror})") from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise FileFormatError(f"{path}: no header line")
    header = next(csv.reader([lines[0][1]]))
    header = [h.strip() for h in header]
    need = ["pose", "role", "group"] + [f"q{i}_deg" for i in range(1, 7)]
    if header[:9] != need:
        raise FileFormatError(f"{path}, line {lines[0][0]}: header must start with {','.join(need)}, got {','.join(header[:9])}")
    mcols = header[9:]
    if len(mcols) < 9 or len(mcols) % 3:
        raise FileFormatError(f"{path}: expected at least 3 markers as m<i>_x_mm,m<i>_y_mm,m<i>_z_mm columns, got {len(mcols)} columns")
    for i in range(len(mcols) // 3):
        want = [f"m{i + 1}_{a}_mm" for a in "xyz"]
        if mcols[3 * i: 3 * i + 3] != want:
            raise FileFormatError(f"{path}: marker columns {i + 1} must be {','.join(want)}, got {','.join(mcols[3 * i: 3 * i + 3])}")
    pose, role, group, vals = [], [], [], []
    for lineno, ln in lines[1:]:
        row = [c.strip() for c in next(csv.reader([ln]))]
        if len(row) != len(header):
            raise FileFormatError(f"{path}, line {lineno}: expected {len(header)} values, got {len(row)}")
        if row[1] not in ROLES:
            raise FileFormatError(f"{path}, line {lineno}: role must be one of {', '.join(ROLES)}, got {row[1]!r}")
        try:
            pose.append(int(row[0]))
            group.append(int(row[2]))
            v = [float(x) for x in row[3:]]
        except ValueError as exc:
            raise FileFormatError(f"{path}, line {lineno}: {exc}") from None
        if not np.all(np.isfinite(v)):
            raise FileFormatError(f"{path}, line {lineno}: NaN or infinite value")
        role.append(row[1])
        vals.append(v)
    if not vals:
        raise FileFormatError(f"{path}: no data rows")
    V = np.array(vals)
    return PoseTable(
        pose=np.array(pose), role=np.array(role), group=np.array(group),
        q=np.deg2rad(V[:, :6]), markers=V[:, 6:].reshape(len(V), -1, 3) * 1e-3,
    )


def write_pose_csv(path, table: PoseTable, *, comment: str = "") -> None:
    """Write a :class:`PoseTable` in the pose-CSV format (degrees, millimetres)."""
    n_mk = table.markers.shape[1]
    header = ["pose", "role", "group"] + [f"q{i}_deg" for i in range(1, 7)]
    header += [f"m{i + 1}_{a}_mm" for i in range(n_mk) for a in "xyz"]
    with open(path, "w", newline="") as fh:
        for ln in comment.splitlines():
            fh.write(f"# {ln}\n")
        w = csv.writer(fh)
        w.writerow(header)
        qd = np.rad2deg(table.q)
        mm = table.markers.reshape(len(table.q), -1) * 1e3
        for k in range(len(table.q)):
            w.writerow([int(table.pose[k]), table.role[k], int(table.group[k])]
                       + [f"{v:.9f}" for v in qd[k]] + [f"{v:.6f}" for v in mm[k]])


def _mm(T) -> list:
    T = np.array(T, dtype=float)
    T[:3, 3] *= 1e3
    return T.tolist()


def write_model(path, model: RRBC, groups, *, robot: str, command: str, version: str) -> None:
    """Write a fitted RRBC model as JSON (translations in mm, joints in degrees)."""
    data = {
        "format": "finepose-rrbc-model 1",
        "finepose_version": version,
        "command": command,
        "robot": robot,
        "X_T_flange_target_mm": _mm(model.X),
        "Y_T_base_sensor_mm": _mm(model.Y),
        "fiducial_q_deg": np.rad2deg(model.q_fiducial).tolist(),
        "fiducial_group": [int(g) for g in groups],
        "Lambda": model.Lam.tolist(),
        "lambda_mm": (model.lam * 1e3).tolist(),
    }
    Path(path).write_text(json.dumps(data, indent=1))


def read_model(path) -> tuple[RRBC, np.ndarray, str]:
    """Read a model JSON: the :class:`RRBC`, the fiducial groups and the robot name."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}, line {exc.lineno}: not JSON ({exc.msg})") from None
    if d.get("format") != "finepose-rrbc-model 1":
        raise FileFormatError(f"{path}: not a finepose RRBC model (format {d.get('format')!r})")
    try:
        X = np.array(d["X_T_flange_target_mm"], float)
        Y = np.array(d["Y_T_base_sensor_mm"], float)
        X[:3, 3] *= 1e-3
        Y[:3, 3] *= 1e-3
        model = RRBC(X=X, Y=Y, q_fiducial=np.deg2rad(np.array(d["fiducial_q_deg"], float)),
                     Lam=np.array(d["Lambda"], float), lam=np.array(d["lambda_mm"], float) * 1e-3)
        groups = np.array(d["fiducial_group"], int)
    except (KeyError, TypeError, ValueError) as exc:
        raise FileFormatError(f"{path}: missing or malformed field ({exc})") from None
    return model, groups, str(d.get("robot", "lwr4-j3-locked"))
