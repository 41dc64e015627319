"""The visual-servoing loop (seed 000 Eqs. 2-3), its stopping rules and safety bounds."""

from .loop import (
    CONTROLLERS,
    PoseMeasurement,
    ServoConfig,
    ServoResult,
    StepRecord,
    initial_command,
    servo_to,
)

__all__ = [
    "CONTROLLERS",
    "PoseMeasurement",
    "ServoConfig",
    "ServoResult",
    "StepRecord",
    "initial_command",
    "servo_to",
]
