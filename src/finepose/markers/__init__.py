"""CCC markers: synthetic camera images (:mod:`.render`) and sub-pixel detection (:mod:`.detect`).

The names most code needs are re-exported here; see the submodules for the rest.
"""

from __future__ import annotations

from .conic import pencil_centre, r2_extrapolated_centre
from .detect import DetectorConfig, MarkerDetections, detect_markers, detections_from_results, track_markers
from .render import (
    CCCMarker,
    MarkerTruth,
    RenderedFrame,
    SceneModel,
    SensorModel,
    background_frame,
    expose,
    render_frame,
    render_markers,
    render_windows,
)

__all__ = [
    "CCCMarker",
    "DetectorConfig",
    "MarkerDetections",
    "MarkerTruth",
    "RenderedFrame",
    "SceneModel",
    "SensorModel",
    "background_frame",
    "detect_markers",
    "detections_from_results",
    "expose",
    "pencil_centre",
    "r2_extrapolated_centre",
    "render_frame",
    "render_markers",
    "render_windows",
    "track_markers",
]
