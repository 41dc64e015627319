"""The digital-twin scene: validation of the TOML file, calibration in the twin, truth vs servo side."""

import numpy as np
import pytest

from finepose.errors import FileFormatError, InputError
from finepose.geometry import apply, invert, rotation_angle_between
from finepose.sim.scene import Scene, default_scene_path, load_scene_config


def test_default_scene_ships_and_loads():
    assert default_scene_path().is_file()
    cfg = load_scene_config()
    assert cfg["robot"]["preset"] == "tx2-60l" and cfg["sample"]["size_mm"] == [100.0, 75.0, 10.0]


@pytest.mark.parametrize(
    "text, message",
    [
        ("[robot]\npreset = 3\n", "robot.preset must be a str"),
        ("[robot]\nspeed = 3\n", "unknown key robot.speed"),
        ("[camera]\n", "unknown section \\[camera\\]"),
        ("[sample]\nmarkers = 2\n", "sample.markers"),
        ("[sample]\nsize_mm = [1, 2]\n", "sample.size_mm must be a list of 3 numbers"),
        ("[rig]\npreset = \"four-camera\"\n", "rig.preset must be one of"),
        ("[robot\n", "not valid TOML"),
        ("[calibration]\nrig_refinement = \"bundle\"\n", "calibration.rig_refinement must be one of"),
        ("[calibration]\nrefinement_tilt_deg = [80, 40]\n", "calibration.refinement_tilt_deg must be"),
        ("[calibration]\nrefinement_poses = -1\n", "calibration.refinement_poses"),
    ],
)
def test_bad_scene_files_name_the_key(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(FileFormatError, match=message):
        load_scene_config(f)


def test_unknown_rig_override():
    with pytest.raises(InputError, match="Choose from"):
        Scene(rig="three-camera")


def test_calibration_in_the_twin_recovers_the_true_transforms():
    s = Scene(seed=3)
    X, Y, info = s.calibrate()
    # The robot's own absolute error (~0.2-0.6 mm) limits the hand-eye result; it must still be
    # far better than the CAD-nominal guess the poses were planned with (3 mm, 1 deg).
    assert np.linalg.norm(X[:3, 3] - s.T_flange_sample_true[:3, 3]) < 1e-3
    assert np.linalg.norm(Y[:3, 3] - s.T_base_rig_true[:3, 3]) < 1e-3
    assert np.degrees(rotation_angle_between(X, s.T_flange_sample_true)) < 0.2
    assert np.degrees(rotation_angle_between(Y, s.T_base_rig_true)) < 0.2


def test_servo_side_never_sees_truth():
    s = Scene(seed=1)
    # the tracker works on the estimated rig and the scanned markers, not the true ones
    assert s.tracker.rig is s.rig_est and s.rig_est is not s.rig_true
    assert not np.allclose(s.tracker.P_sample, s.P_sample_true)
    scan = np.linalg.norm(s.P_sample_ref - s.P_sample_true, axis=1)
    assert 2e-6 < np.sqrt(np.mean(scan**2)) < 20e-6  # 8 um RMS scan error by default
    # the controller believes the nominal model; the truth differs by the arm's error (0.1-1 mm)
    d = np.linalg.norm(s.robot.pose()[:3, 3] - s.robot.true_pose()[:3, 3])
    assert 5e-5 < d < 1.5e-3


def test_measurement_matches_truth_within_the_tracker_budget():
    s = Scene(seed=2)
    m = s.measure(2)
    T = s.true_T_rig_sample()
    e = np.linalg.norm(apply(m.T_rig_sample, s.p_target_sample[None]) - apply(T, s.p_target_sample[None]))
    assert e < 100e-6  # calibration error dominates (docs/tracking.md: ~20-30 um RMS)
    assert m.n_markers >= 10 and m.frames == 2


def test_calibration_keeps_one_arm_configuration_and_refines_rig_and_markers():
    """seed 0 flipped the wrist on 3 of the 20 hand-eye poses (open loop 220 um off at the gauge volume)."""
    s = Scene(seed=0)
    joints = []
    move = s.robot.move_pose

    def record(T, **kw):
        q = move(T, **kw)
        joints.append(np.degrees(s.robot.joints()))
        return q

    s.robot.move_pose = record
    scan_rms = np.sqrt(np.mean((s.P_sample_ref - s.P_sample_true) ** 2))
    s.calibrate()
    j5 = np.array(joints)[:20, 4]  # the 20 hand-eye poses (then the refinement's turned poses)
    assert np.all(j5 < 0) or np.all(j5 > 0)  # one wrist configuration for every hand-eye pose
    ref = s.rig_refinement
    assert ref is not None and ref.n_views >= 30 and 0.8 < ref.sigma0 < 1.2
    # the servo side's markers are now the bundle's: closer to the truth than the scan, as it says
    rms = np.sqrt(np.mean((s.P_sample_ref - s.P_sample_true) ** 2))
    assert rms < 0.6 * scan_rms
    assert 0.6 < rms / s.reference_sigma_m < 1.6
    assert s.tracker.rig is s.rig_est and s.tracker.P_sample is not None
    # the open loop at the gauge volume: the chain's error, relative to the gauge calibration
    s.calibrate_gauge_volume()
    s.robot.move_pose(s.T_base_rig_est @ s.desired_from_gauge(np.zeros(3)) @ invert(s.T_flange_sample_est))
    assert np.linalg.norm(s.true_target_rig() - s.gauge_volume_rig) < 100e-6


def test_usable_detections_drops_what_a_triangulation_cannot_use_with_a_reason():
    from finepose.markers.detect import MarkerDetections
    from finepose.sim.scene import usable_detections

    n = 5
    cov = np.stack([np.eye(2) * 1e-4] * n)
    cov[1] = [[1e-4, 2e-4], [2e-4, 1e-4]]  # not positive definite
    cov[2] = np.diag([1e-6, 1.0])  # sigma 0.001 and 1 px: ratio 1000
    cov[3] = np.eye(2) * 25.0  # sigma 5 px
    axes = np.array([[10.0, 9.0]] * n)
    axes[4] = [10.0, 1.5]  # grazing: axis ratio 0.15
    res = MarkerDetections(uv=np.arange(2 * n, dtype=float).reshape(n, 2), cov=cov, radius_px=np.full(n, 9.5),
                           inner_uv=np.zeros((n, 2)), outer_uv=np.zeros((n, 2)), axes_px=axes,
                           edge_spread_px=np.ones(n), rejected_uv=np.zeros((0, 2)))
    out = usable_detections(res)
    assert len(out) == 1 and np.allclose(out.uv, [[0.0, 1.0]])
    assert len(out.rejected_reason) == 4 and out.rejected_uv.shape == (4, 2)
    text = " | ".join(out.rejected_reason)
    for word in ("not positive definite", "sigma ratio", "outside", "grazing"):
        assert word in text


def test_tracker_state_round_trips_the_refined_rig_and_markers():
    import json

    s = Scene(seed=1)
    assert s.tracker_state() == {}
    s.calibrate()
    state = json.loads(json.dumps(s.tracker_state()))
    fresh = Scene(seed=1)
    fresh.restore_tracker_state(state)
    np.testing.assert_allclose(fresh.P_sample_ref, s.P_sample_ref, atol=1e-12)
    for a, b in zip(fresh.tracker.rig, s.tracker.rig):
        np.testing.assert_allclose(a.intrinsics.params(), b.intrinsics.params(), rtol=1e-12)
        np.testing.assert_allclose(a.T_cam_rig, b.T_cam_rig, atol=1e-12)
    assert fresh.tracker.reference_sigma_m == pytest.approx(s.tracker.reference_sigma_m)
