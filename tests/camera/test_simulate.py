"""Simulated detections: exact ellipse centres, depth of field, noise model, calibration error."""

import numpy as np
import pytest

from finepose.camera import (
    CalibrationError,
    DetectionNoise,
    blur_diameter_px,
    ellipse_centres,
    perturb_rig,
    plate_markers,
    project,
    simulate_detections,
    two_camera_rig,
)
from finepose.geometry import apply, matrix_from_rotvec


def _fit_conic_centre(xy):
    """Least-squares conic through boundary points -> its centre (an independent route)."""
    x, y = xy[:, 0], xy[:, 1]
    A = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    _, _, Vt = np.linalg.svd(A)
    a, b, c, d, e, _ = Vt[-1]
    return np.linalg.solve([[2 * a, b], [b, 2 * c]], [-d, -e])


def test_ellipse_centre_matches_projected_boundary_fit():
    rng = np.random.default_rng(0)
    for _ in range(20):
        c = np.array([*rng.uniform(-0.2, 0.2, 2), rng.uniform(0.8, 1.5)])
        n = matrix_from_rotvec(rng.normal(0, 0.6, 3)) @ np.array([0, 0, -1.0])
        r = rng.uniform(0.5e-3, 8e-3)
        centre, proj = ellipse_centres(c[None], n[None], [r])
        # sample the circle and project its boundary (pinhole, normalised coordinates)
        e1 = np.cross(n, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        X = c + r * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
        xy = X[:, :2] / X[:, 2:]
        # work relative to the projected centre for conditioning
        ref = _fit_conic_centre((xy - proj[0]) * 1e3) / 1e3 + proj[0]
        np.testing.assert_allclose(centre[0], ref, atol=1e-12)
        np.testing.assert_allclose(proj[0], c[:2] / c[2], atol=1e-15)


def test_ellipse_centre_unbiased_for_fronto_parallel_circle():
    c = np.array([[0.05, -0.03, 1.2]])
    centre, proj = ellipse_centres(c, [[0, 0, -1.0]], [2e-3])
    np.testing.assert_allclose(centre, proj, atol=1e-16)


def test_blur_circle_thin_lens():
    o = two_camera_rig()[0].optics
    assert blur_diameter_px(o, o.focus_distance_m) == 0.0
    d = o.focus_distance_m + 0.04
    f, N, df = o.focal_length_m, o.f_number, o.focus_distance_m
    # image-side derivation: image distances v = f d / (d - f); blur = A |v_f - v| / v
    v, vf = f * d / (d - f), f * df / (df - f)
    assert blur_diameter_px(o, d) == pytest.approx((f / N) * abs(vf - v) / v / o.pixel_size_m, rel=1e-12)


def test_noise_and_visibility_model():
    rig = two_camera_rig()
    rng = np.random.default_rng(1)
    P, N, D = plate_markers(20, rng=rng)
    noise = DetectionNoise(spurious_per_image=0, perspective_bias=False)
    # exact centres without noise and bias
    sim = simulate_detections(rig, P, N, D, rng=2, noise=DetectionNoise(spurious_per_image=0, perspective_bias=False, noise=False))
    for c, cam in enumerate(rig):
        m = sim.marker[c]
        np.testing.assert_allclose(sim.detections.uv[c], project(cam.intrinsics, apply(cam.T_cam_rig, P[m])), atol=1e-9)
    # the noise has the σ the detections report (pooled z-scores)
    z = []
    for seed in range(30):
        s = simulate_detections(rig, P, N, D, rng=seed, noise=noise)
        for c in range(2):
            z.append((s.detections.uv[c] - s.true_uv[c]) / np.sqrt(s.detections.cov[c][:, 0, 0])[:, None])
    z = np.concatenate(z)
    assert np.std(z) == pytest.approx(1.0, abs=0.05)
    # a plate turned away from the cameras is not seen
    back = simulate_detections(rig, P, -N, D, rng=3, noise=noise)
    assert back.visible.sum() == 0
    # an occluding box between plate and cameras hides everything
    T_box = np.eye(4)
    T_box[2, 3] = 0.3
    occ = simulate_detections(rig, P, N, D, rng=3, noise=noise, occluders=[(T_box, [1.0, 1.0, 0.01])])
    assert occ.visible.sum() == 0


def test_perspective_bias_zero_facing_the_camera_and_grows_with_tilt():
    rig = two_camera_rig()
    c0 = rig[0].centre_rig
    face = c0 / np.linalg.norm(c0)  # marker at the origin, facing camera 0 exactly
    tilts = [0.0, 0.5, 1.0]  # rad away from the line of sight, about the rig y axis
    N = np.array([matrix_from_rotvec([0, t, 0]) @ face for t in tilts])
    P = np.zeros((3, 3))
    sim = simulate_detections(rig, P, N, np.full(3, 4e-3), rng=0, noise=DetectionNoise(spurious_per_image=0, noise=False))
    order = np.argsort(sim.marker[0])
    assert np.array_equal(sim.marker[0][order], [0, 1, 2])
    b = np.linalg.norm(sim.bias_px[0][order], axis=1)
    assert b[0] < 1e-9  # a circle facing the camera on its axis projects to a circle
    assert 1e-3 < b[1] < b[2]  # px: the ellipse centre moves away from the projected centre


def test_calibration_error_statistics_and_boresight():
    rig = two_camera_rig()
    err = CalibrationError()
    fx = []
    target = np.zeros((1, 3))
    for seed in range(400):
        est = perturb_rig(rig, err.intrinsics_only(), rng=seed)
        fx.append(est[0].intrinsics.fx / rig[0].intrinsics.fx - 1)
        if seed < 20:
            # intrinsic errors are absorbed at the workspace centre by the boresight compensation
            for c in range(2):
                u_true = project(rig[c].intrinsics, apply(rig[c].T_cam_rig, target))
                u_est = project(est[c].intrinsics, apply(est[c].T_cam_rig, target))
                np.testing.assert_allclose(u_est, u_true, atol=1e-6)
                np.testing.assert_allclose(est[c].centre_rig, rig[c].centre_rig, atol=1e-12)
    assert np.std(fx) == pytest.approx(err.focal_rel, rel=0.15)
    # extrinsic error: camera centre shifts with the stated σ
    sh = np.array([perturb_rig(rig, err.extrinsics_only(), rng=s)[1].centre_rig - rig[1].centre_rig for s in range(400)])
    assert np.std(sh) == pytest.approx(err.translation_m, rel=0.1)
