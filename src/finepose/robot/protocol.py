"""The ``Robot`` protocol: what the servo loop and the experiments need from an arm.

:class:`~finepose.robot.simulated.SimulatedRobot` implements it; a hardware driver implements the
same five members and is then interchangeable with the simulator.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .kinematics import OPWArm

__all__ = ["Robot"]


@runtime_checkable
class Robot(Protocol):
    """A six-axis arm commanded in joint or flange space (SI units, ``T_base_flange``).

    Implementations must refuse unsafe commands with ``finepose.errors`` exceptions and never
    move on them: NaN or infinite values and steps beyond their bounds (``SafetyError``), joints
    outside the limits (``JointLimitError``), unreachable poses (``UnreachableError``).
    """

    @property
    def arm(self) -> OPWArm:
        """The nominal kinematic model the controller uses (FK, all IK branches, limits)."""
        ...

    def joints(self) -> np.ndarray:
        """Current joint vector ``(6,)``, rad, as the controller reports it."""
        ...

    def pose(self) -> np.ndarray:
        """Current flange pose ``T_base_flange`` ``(4, 4)``, m, as the controller believes it."""
        ...

    def move_joints(self, q) -> np.ndarray:
        """Move to the joint vector ``q`` ``(6,)`` rad and wait until still; return the commanded joints."""
        ...

    def move_pose(self, T_base_flange, *, near=None) -> np.ndarray:
        """Move the flange to ``T_base_flange`` ``(4, 4)``, choosing the IK branch nearest ``near``
        (default: the current joints); wait until still; return the commanded joints."""
        ...
