"""Metrics: rigid-body metrics of pose measuring systems (seed 001, section 4); ISO 9283 later.

    from finepose.metrics import identify_markers, distance_metric, psi_metric, delta_metric, phi_metric
"""

from __future__ import annotations

from .rigid import (
    DeltaMetric,
    DistanceMetric,
    PhiMetric,
    PsiMetric,
    delta_metric,
    distance_metric,
    identify_markers,
    orientation_from_markers,
    phi_metric,
    pose_from_markers,
    psi_metric,
)

__all__ = [
    "DeltaMetric",
    "DistanceMetric",
    "PhiMetric",
    "PsiMetric",
    "delta_metric",
    "distance_metric",
    "identify_markers",
    "orientation_from_markers",
    "phi_metric",
    "pose_from_markers",
    "psi_metric",
]
