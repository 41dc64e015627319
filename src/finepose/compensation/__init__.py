"""Offline pose compensation: RRBC correction maps (seed 001, section 3).

    from finepose.compensation import RRBC
    model = RRBC.fit(A_fid, B_fid, q_fid)            # solves A X = Y B, Eqs. (4)-(5)
    result = model.evaluate(A_tgt, B_tgt, q_tgt)     # Eqs. (6)-(15)
"""

from __future__ import annotations

from .rrbc import (
    RRBC,
    RRBCCorrection,
    RRBCResult,
    fiducial_corrections,
    interpolate_corrections,
    inverse_distance_weights,
    pose_errors,
    reduction,
    sensor_to_robot,
)

__all__ = [
    "RRBC",
    "RRBCCorrection",
    "RRBCResult",
    "fiducial_corrections",
    "interpolate_corrections",
    "inverse_distance_weights",
    "pose_errors",
    "reduction",
    "sensor_to_robot",
]
