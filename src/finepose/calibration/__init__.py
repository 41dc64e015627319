"""Calibration: robot-world/hand-eye ``A X = Y B`` (and, later, the gauge volume).

    from finepose.calibration import solve_axyb
    X, Y, info = solve_axyb(A, B)          # A: T_base_flange, B: T_sensor_target
"""

from __future__ import annotations

from .axyb import AXYBInfo, check_motion_set, solve_axyb

__all__ = ["AXYBInfo", "check_motion_set", "solve_axyb"]
