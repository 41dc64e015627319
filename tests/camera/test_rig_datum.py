"""The refined rig's datum (``camera.calibrate._align_datum``) sits on what the cameras see.

A calibration fixes where a camera looks far better than how that splits into the principal
point and the orientation; the datum must not turn the rig's measuring frame by that split.
The measuring frame is checked independently: the points the rig triangulates from the true
rig's images of a grid around the gauge volume, fitted (Kabsch) onto the grid.
"""

import itertools

import numpy as np
import pytest

from finepose.camera import CameraRig
from finepose.camera.calibrate import _align_datum
from finepose.camera.model import project
from finepose.camera.rig import Camera
from finepose.camera.simulate import CalibrationError, perturb_rig
from finepose.camera.triangulation import triangulate
from finepose.camera.uncertainty import apply_camera_deltas, datum_projection
from finepose.geometry import apply, invert, kabsch, matrix_from_rotvec, rotvec_from_matrix, transform_from

GRID = np.array(list(itertools.product([-0.02, 0.0, 0.02], repeat=3)))


def _measuring_frame(rig_est, rig_true):
    """Rotation vector (rad) of the frame ``rig_est`` measures in, against ``rig_true``'s: Kabsch of
    the points it triangulates from the true images of GRID onto GRID."""
    uv = np.stack([project(c.intrinsics, apply(c.T_cam_rig, GRID)) for c in rig_true], axis=1)
    X = triangulate(rig_est, uv).points
    return rotvec_from_matrix(kabsch(GRID, X).T[:3, :3])


def _moved(rig, D):
    """``rig`` with its frame changed by ``D`` (``p_old = D p_new``), as the refinement applies it."""
    Di = invert(D)
    return CameraRig([Camera(c.name, c.intrinsics, c.T_cam_rig @ Di, c.optics) for c in rig], name=rig.name)


@pytest.mark.parametrize("preset", ["seed000-pair", "six-camera"])
def test_datum_keeps_the_measuring_frame_of_a_principal_point_split(preset):
    rig = CameraRig.preset(preset)
    g = np.random.default_rng(3)
    # principal points 2 px off, each camera turned to keep its view of the workspace centre (the
    # boresight compensation of a calibration): the cameras' axes turn by ~2 px / f = 1e-4 rad
    split = perturb_rig(rig, CalibrationError(0.0, 2.0, 0.0, 0.0, 0.0), rng=g)
    axes = max(np.linalg.norm(rotvec_from_matrix(a.T_cam_rig[:3, :3] @ b.T_cam_rig[:3, :3].T))
               for a, b in zip(split, rig))
    assert axes > 3e-5
    before = _measuring_frame(split, rig)
    assert np.linalg.norm(before) < 0.1 * axes  # the split rig still measures in (nearly) the true frame
    # the datum moves the split rig onto the true one: its measuring frame must not turn
    after = _measuring_frame(_moved(split, _align_datum(split, rig)), rig)
    assert np.linalg.norm(after - before) < 0.01 * axes  # measured: 0.1 µrad of the axes' 250 µrad
    # a datum on the camera axes alone turns it by about the axes' turn (what the old datum did)
    def axis_points(r):  # each camera's centre and points 1 m along its axes
        return np.array([invert(c.T_cam_rig)[:3, :3] @ np.array(q) + invert(c.T_cam_rig)[:3, 3]
                         for c in r for q in ([0, 0, 0], [0, 0, 1.0], [0.2, 0, 1.0], [0, 0.2, 1.0])])

    turned = _measuring_frame(_moved(split, kabsch(axis_points(split), axis_points(rig)).T), rig)
    assert np.linalg.norm(turned - before) > 0.1 * axes  # measured: 45 µrad (pair), 53 µrad (six cameras)


def test_datum_recovers_a_rigid_motion_of_the_rig():
    rig = CameraRig.preset("seed000-pair")
    est = perturb_rig(rig, CalibrationError(), rng=np.random.default_rng(1))
    D = transform_from(matrix_from_rotvec([2e-4, -1e-4, 3e-4]), np.array([1e-4, -2e-4, 5e-5]))
    moved = _moved(est, invert(D))  # est moved by D⁻¹: the datum must give D back
    np.testing.assert_allclose(_align_datum(moved, est), D, atol=1e-10)


def test_datum_projection_of_a_principal_point_shift_against_the_datum():
    # M's column of cy: the shift kept, plus the rigid re-alignment that _align_datum itself makes
    rig = CameraRig.preset("seed000-pair")
    M = datum_projection(rig)
    d = np.zeros((2, 23))
    d[1, 3] = 0.5  # camera 1's cy, px
    moved = apply_camera_deltas(rig, d)
    back = _moved(moved, _align_datum(moved, rig))
    from finepose.camera.uncertainty import camera_deltas

    np.testing.assert_allclose((M @ d.reshape(-1)).reshape(2, 23), camera_deltas(rig, back), atol=1e-9, rtol=1e-4)
    assert np.abs((M @ d.reshape(-1)).reshape(2, 23)[:, 17:]).max() > 1e-6  # the shift does move the datum
