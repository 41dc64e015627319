"""The pose-measurement pipeline: per-camera detections -> 3D markers -> sample pose with covariance."""

from __future__ import annotations

from .tracker import PoseFit, PoseMeasurement, Tracker, fit_pose_weighted

__all__ = ["PoseFit", "PoseMeasurement", "Tracker", "fit_pose_weighted"]
