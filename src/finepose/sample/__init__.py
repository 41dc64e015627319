"""The sample model: reference markers, measurement points and directions, file formats, layout quality.

* :mod:`.markerset` — :class:`MarkerSet` (reference markers ``P_sample``, metres) and
  :class:`MeasurementPoints` (strain measurement points and directions).
* :mod:`.io` — plain ASCII/CSV point files and the SScanSS 2 ``.fiducial``,
  ``.measurement`` and ``.vecs`` formats (millimetres in files, metres inside).
* :mod:`.tre` — predicted target registration error (Fitzpatrick-West and the
  general first-order covariance form) and layout conditioning.
"""

from __future__ import annotations

from .io import (
    load_markers,
    read_fiducials,
    read_measurement_points,
    read_points,
    read_vectors,
    write_fiducials,
    write_measurement_points,
    write_points,
    write_vectors,
)
from .markerset import MarkerSet, MeasurementPoints
from .tre import (
    LayoutConditioning,
    layout_conditioning,
    pose_covariance,
    predicted_fre_fw,
    predicted_tre,
    predicted_tre_fw,
    target_covariance,
)

__all__ = [
    "LayoutConditioning",
    "MarkerSet",
    "MeasurementPoints",
    "layout_conditioning",
    "load_markers",
    "pose_covariance",
    "predicted_fre_fw",
    "predicted_tre",
    "predicted_tre_fw",
    "read_fiducials",
    "read_measurement_points",
    "read_points",
    "read_vectors",
    "target_covariance",
    "write_fiducials",
    "write_measurement_points",
    "write_points",
    "write_vectors",
]
