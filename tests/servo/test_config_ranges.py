"""Every number of ServoConfig, DetectorConfig and the Tracker is range-checked: a finepose error
naming the key, never an OverflowError or a hang later (issue 18)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from finepose.camera import two_camera_rig
from finepose.errors import FineposeError, InputError
from finepose.markers.detect import DetectorConfig
from finepose.servo import ServoConfig
from finepose.tracking import Tracker

BAD = [1e300, -1e300, float("nan"), float("inf"), "1", True, None]


def _numeric_fields(cls):
    inst = cls()
    return [f.name for f in dataclasses.fields(cls)
            if isinstance(getattr(inst, f.name), (int, float)) and not isinstance(getattr(inst, f.name), bool)]


SERVO_OPTIONAL = ("approach_joint", "correction_approach_joint", "motion_slack_pos", "motion_slack_ang")
SERVO_KEYS = _numeric_fields(ServoConfig) + list(SERVO_OPTIONAL)
DETECTOR_KEYS = _numeric_fields(DetectorConfig) + ["max_refine_diameter_px"]


def test_field_lists_complete():
    assert {"tolerance_pos", "max_steps", "max_frames", "confidence_k", "suspect_k", "gain"} <= set(SERVO_KEYS)
    assert {"ring_ratio", "coarse", "dark_fraction", "min_diameter_px", "max_eccentricity_ratio"} <= set(DETECTOR_KEYS)


@pytest.mark.parametrize("key", sorted(set(SERVO_KEYS)))
def test_servo_config_numbers(key):
    optional = key in SERVO_OPTIONAL
    for bad in BAD:
        if bad is None and optional:
            continue
        with pytest.raises(InputError, match=key):
            ServoConfig(**{key: bad})


@pytest.mark.parametrize("key", DETECTOR_KEYS)
def test_detector_config_numbers(key):
    optional = key in ("faint_fraction", "track_sampling_px", "max_refine_diameter_px", "outer_fit_harmonics")
    for bad in BAD:
        if bad is None and optional:
            continue
        with pytest.raises(InputError, match=key):
            DetectorConfig(**{key: bad})


def test_ring_ratio_overflow_named():
    with pytest.raises(InputError, match=r"ring_ratio must be in \(1.05, 20\], got 1e\+300"):
        DetectorConfig(ring_ratio=1e300)


def test_units_mistakes_and_counts():
    with pytest.raises(InputError, match=r"tolerance_pos must be in \(0, 0.01\], got 50"):
        ServoConfig(tolerance_pos=50)  # µm given where metres are meant
    with pytest.raises(InputError, match="max_steps must be between 0 and 1000"):
        ServoConfig(max_steps=10**9)
    with pytest.raises(InputError, match="max_frames"):
        ServoConfig(frames=4, max_frames=2)
    with pytest.raises(InputError, match="min_diameter_px"):
        DetectorConfig(min_diameter_px=500.0, max_diameter_px=400.0)
    assert ServoConfig(max_steps=20.0).max_steps == 20 and isinstance(ServoConfig(max_steps=20.0).max_steps, int)
    assert DetectorConfig(coarse=4.0).coarse == 4 and isinstance(DetectorConfig(coarse=4.0).coarse, int)
    # the shipped configurations themselves pass
    ServoConfig(), ServoConfig.paper(), DetectorConfig()


@pytest.mark.parametrize("key", ["tolerance", "reference_sigma_m", "max_epipolar_px", "max_view_angle_rad",
                                 "max_size_ratio", "min_markers"])
def test_tracker_numbers(key):
    rig = two_camera_rig()
    P = np.array([[0, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [0.01, 0.01, 0.005]], float)
    for bad in BAD:
        if bad is None:
            continue
        with pytest.raises(FineposeError, match=key):
            Tracker(rig, P, **{key: bad})
