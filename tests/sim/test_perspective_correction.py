"""The run's twin removes the perspective (ellipse-centre) bias of its simulated detections: the tracker
against the exact conic model of the detections, at turned orientations, with nothing else in error."""

import numpy as np
import pytest

from finepose.camera.simulate import DetectionNoise, simulate_detections
from finepose.geometry import apply, matrix_from_rotvec, rotvec_from_matrix, transform_from
from finepose.run.twin import TwinWorld, twin_scene_config
from finepose.sim.scene import Scene, load_scene_config


def _errors(scene, T):
    """Position error at the target point (m) and angle error (rad) of the scene's tracker on exact raw
    ellipse centres (no noise, no spurious blobs) of the sample at ``T``."""
    exact = DetectionNoise(noise=False, spurious_per_image=0.0, perspective_bias=True)
    d = simulate_detections(scene.rig_true, apply(T, scene.P_sample_true), scene.normals_sample @ T[:3, :3].T,
                            scene.diameters, rng=0, noise=exact).detections
    M = scene.tracker.measure(d).T_rig_sample
    p = scene.p_target_sample
    return np.linalg.norm(apply(M, p) - apply(T, p)), np.linalg.norm(rotvec_from_matrix(M[:3, :3] @ T[:3, :3].T))


def test_the_tracker_removes_the_perspective_bias_at_turned_orientations():
    # true rig, true markers: the bias is the only error
    cfg = load_scene_config(overrides={"rig": {"calibration_error": "none"}, "sample": {"scan_error_um": 0.0}})
    sc = Scene(cfg, seed=0)
    f = sc.R_rig_sample_facing
    turned = [transform_from(matrix_from_rotvec(np.radians(a) * np.array(ax) / np.linalg.norm(ax)) @ f, [0.0, 0.0, 0.0])
              for a, ax in ((0.0, (1, 0, 0)), (30.0, (1, 0, 0)), (50.0, (0, 1, 0)), (60.0, (1, 1, 0)))]
    raw = np.array([_errors(sc, T) for T in turned])
    sc.use_perspective_correction()
    assert sc.tracker.correct_perspective
    corrected = np.array([_errors(sc, T) for T in turned])
    # uncorrected: the bias moves the pose by a fraction of a µm and several µrad
    assert raw[:, 0].max() > 0.1e-6 and raw[:, 1].max() > 3e-6
    # corrected (first order in the bias, itself ~1e-3 of a marker's radius): what is left is tiny
    assert corrected[:, 0].max() < 0.02 * raw[:, 0].max()
    assert corrected[:, 1].max() < 0.02 * raw[:, 1].max()
    # the correction stays on through a new rig (the calibration's refinement replaces it)
    sc._set_rig_est(sc.rig_est, sc.rig_covariance)
    assert sc.tracker.correct_perspective


def test_the_run_twin_corrects_the_image_detector_does_not_twice():
    w = TwinWorld(twin_scene_config(), seed=0)
    assert w.scene.tracker.correct_perspective and w.scene.tracker.diameters is not None
    # the demo's scene keeps its behaviour (raw centres uncorrected)
    assert not Scene(twin_scene_config(), seed=0).tracker.correct_perspective
    # with rendered images the detector corrects the centres: the tracker must not
    s = Scene(twin_scene_config(), seed=0, images=True)
    s.use_perspective_correction()
    assert not s.tracker.correct_perspective


@pytest.mark.parametrize("flag", [True, False])
def test_perspective_flag_round_trips_through_the_tracker_state(flag):
    s = Scene(twin_scene_config(), seed=0)
    s.use_perspective_correction(flag)
    s.restore_tracker_state({"rig": s.rig_est.to_dict(), "P_sample_ref_mm": (s.P_sample_ref * 1e3).tolist(),
                             "reference_sigma_um": s.reference_sigma_m * 1e6})
    assert s.tracker.correct_perspective is flag
