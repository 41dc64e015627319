"""Cameras: OpenCV-compatible lens model, multi-camera rig, epipolar matching, triangulation, simulation.

The names most code needs are re-exported here; see the submodules for the rest.
"""

from __future__ import annotations

from .detections import Detections
from .epipolar import Correspondence, epipolar_distances, match_detections, tracks_to_arrays
from .model import (
    DIST_NAMES,
    INTRINSIC_NAMES,
    Intrinsics,
    distort,
    distort_jacobian,
    field_of_view,
    in_image,
    project,
    project_intrinsics_jacobian,
    project_jacobian,
    project_normalized,
    rays_from_pixels,
    undistort,
    unproject,
    unproject_jacobian,
)
from .rig import PRESETS, Camera, CameraRig, Optics, look_at, six_camera_rig, two_camera_rig
from .simulate import (
    CalibrationError,
    DetectionNoise,
    SimulatedDetections,
    blur_diameter_px,
    ellipse_centres,
    perturb_rig,
    plate_markers,
    simulate_detections,
)
from .triangulation import TriangulationResult, triangulate, two_view_optimal

__all__ = [
    "CalibrationError",
    "Camera",
    "CameraRig",
    "Correspondence",
    "DIST_NAMES",
    "DetectionNoise",
    "Detections",
    "INTRINSIC_NAMES",
    "Intrinsics",
    "Optics",
    "PRESETS",
    "SimulatedDetections",
    "TriangulationResult",
    "blur_diameter_px",
    "distort",
    "distort_jacobian",
    "ellipse_centres",
    "epipolar_distances",
    "field_of_view",
    "in_image",
    "look_at",
    "match_detections",
    "perturb_rig",
    "plate_markers",
    "project",
    "project_intrinsics_jacobian",
    "project_jacobian",
    "project_normalized",
    "rays_from_pixels",
    "simulate_detections",
    "six_camera_rig",
    "tracks_to_arrays",
    "triangulate",
    "two_camera_rig",
    "two_view_optimal",
    "undistort",
    "unproject",
    "unproject_jacobian",
]
