"""Rig refinement with the sample's own markers (`refine_rig_with_markers`) against the simulation's truth."""

import numpy as np
import pytest

from finepose.camera import CameraRig
from finepose.camera.calibrate import MarkerView, refine_rig_with_markers
from finepose.camera.simulate import CalibrationError, DetectionNoise, perturb_rig, simulate_marker_views
from finepose.errors import CalibrationError as CalibrationFailed
from finepose.errors import InputError
from finepose.geometry import apply, invert, kabsch, matrix_from_rotvec, transform_from
from finepose.sim.layouts import holder_ring_layout, plate_layout
from finepose.sim.scene import facing_rotation


def _world(n_views=10, seed=0):
    rng = np.random.default_rng(seed)
    rig_true = CameraRig.preset("seed000-pair")
    P, N = plate_layout(20, size=(0.1, 0.075, 0.01), side_fraction=0.15, min_separation=6e-3, rng=rng)
    Ph, Nh, Dh = holder_ring_layout()
    P, N = np.vstack([P, Ph]), np.vstack([N, Nh])
    D = np.concatenate([np.exp(rng.uniform(np.log(5e-4), np.log(4e-3), 20)), Dh])
    f = facing_rotation(rig_true)
    poses = []
    for k in range(n_views):
        ax = rng.normal(size=3)
        R = matrix_from_rotvec(ax / np.linalg.norm(ax) * np.radians(rng.uniform(0, 70))) @ f
        poses.append(transform_from(R, rng.uniform(-0.02, 0.02, 3)))
    return rig_true, P, N, D, poses


def _views(rig_true, P, N, D, poses, noise, rng):
    return simulate_marker_views(rig_true, P, N, D, poses, rng=rng, noise=noise)


def _relative_poses(Ts):
    return [invert(Ts[0]) @ T for T in Ts[1:]]


def test_noise_free_views_give_back_the_true_cameras_up_to_the_datum():
    rig_true, P, N, D, poses = _world()
    rig_est = perturb_rig(rig_true, CalibrationError(), rng=3)
    noise = DetectionNoise(noise=False, spurious_per_image=0.0)
    views = _views(rig_true, P, N, D, poses, noise, 0)
    # start the views from slightly wrong poses, as the tracker on the perturbed rig measures them
    start = [MarkerView(transform_from(matrix_from_rotvec([1e-4, 0, 0]) @ v.T_rig_sample[:3, :3],
                                       v.T_rig_sample[:3, 3] + 2e-5), v.cameras) for v in views]
    r = refine_rig_with_markers(rig_est, start, P, normals=N, diameters=D)
    assert r.rms_after < 1e-3 < r.rms_before  # residuals in units of the detections' sigma
    for c_ref, c_true in zip(r.rig, rig_true):
        # intrinsics are frame-free: back to the truth to well below the calibration error
        # (focal 0.015 % = 3 px, principal point 2 px, distortion 0.07 px at the corner)
        assert abs(c_ref.intrinsics.fx - c_true.intrinsics.fx) < 0.02
        assert abs(c_ref.intrinsics.cx - c_true.intrinsics.cx) < 0.02
        assert abs(c_ref.intrinsics.cy - c_true.intrinsics.cy) < 0.02
    # the views' poses relative to each other (datum-free) are the true ones
    for Ta, Tb in zip(_relative_poses(list(r.T_rig_sample)), _relative_poses(poses)):
        np.testing.assert_allclose(Ta[:3, 3], Tb[:3, 3], atol=1e-7)
        np.testing.assert_allclose(Ta[:3, :3], Tb[:3, :3], atol=1e-7)
    # the datum keeps the rig frame where the starting rig had it (camera centres within the calibration error)
    for c_ref, c_est in zip(r.rig, rig_est):
        assert np.linalg.norm(c_ref.centre_rig - c_est.centre_rig) < 5e-4


def test_noisy_views_with_a_scanned_marker_set_refine_the_markers_below_the_scan_error():
    rig_true, P, N, D, poses = _world(n_views=14, seed=1)
    rng = np.random.default_rng(7)
    sigma = 8e-6 / np.sqrt(3.0)
    P_scan = P + rng.normal(scale=sigma, size=P.shape)
    rig_est = perturb_rig(rig_true, CalibrationError(), rng=4)
    views = _views(rig_true, P, N, D, poses, DetectionNoise(spurious_per_image=0.0), rng)
    r = refine_rig_with_markers(rig_est, views, P_scan, normals=N, diameters=D, points_sigma_m=sigma)
    assert 0.8 < r.sigma0 < 1.2  # the model explains the data to its noise
    seen = np.unique(np.concatenate([c[0] for v in views for c in v.cameras]))

    def rms_after_fit(Q):  # the marker set's frame is free to a rigid motion: compare shapes
        k = kabsch(Q[seen], P[seen])
        return float(np.sqrt(np.mean(np.sum((apply(k.T, Q[seen]) - P[seen]) ** 2, axis=1))))

    before, after = rms_after_fit(P_scan), rms_after_fit(r.P_sample)
    assert after < 0.5 * before
    # the reported uncertainty of the markers matches their actual error (within a factor 1.6)
    s_rep = np.sqrt(np.mean(np.diag(r.points_covariance).reshape(-1, 3)[seen].sum(axis=1)))
    assert 1 / 1.6 < after / s_rep < 1.6


def test_refinement_refuses_too_few_views_and_unknown_parameters():
    rig_true, P, N, D, poses = _world(n_views=3)
    views = _views(rig_true, P, N, D, poses, DetectionNoise(noise=False, spurious_per_image=0.0), 0)
    with pytest.raises(CalibrationFailed, match="need 6"):
        refine_rig_with_markers(rig_true, views, P)
    with pytest.raises(InputError, match="unknown intrinsic"):
        refine_rig_with_markers(rig_true, views, P, free=("fx", "focal"))
