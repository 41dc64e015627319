"""Rig presets, extrinsics geometry and the TOML/JSON file format."""

import json

import numpy as np
import pytest

from finepose.camera import CameraRig, look_at, project, six_camera_rig, two_camera_rig
from finepose.errors import FileFormatError, InputError


def test_seed000_pair_geometry():
    rig = two_camera_rig()
    c = rig.centres
    assert np.linalg.norm(c[1] - c[0]) == pytest.approx(1.3, abs=1e-12)  # baseline
    assert np.linalg.norm(c.mean(axis=0)) == pytest.approx(1.0, abs=1e-12)  # 1 m from the workspace
    for cam in rig:
        k = cam.intrinsics
        assert (k.width, k.height) == (5472, 3648)
        assert k.fx == pytest.approx(0.05 / 2.4e-6)
        # Both cameras look at the workspace centre: it projects to the principal point.
        np.testing.assert_allclose(project(k, cam.T_cam_rig[:3, 3][None]), [[k.cx, k.cy]], atol=1e-9)
        assert cam.optics.focus_distance_m == pytest.approx(np.hypot(0.65, 1.0))


def test_six_camera_pairs_are_perpendicular():
    rig = six_camera_rig()
    assert len(rig) == 6
    mids = rig.centres.reshape(3, 2, 3).mean(axis=1)
    np.testing.assert_allclose(mids @ mids.T, np.eye(3), atol=1e-12)  # unit distance, perpendicular directions
    for i in range(3):
        b = rig.centres[2 * i + 1] - rig.centres[2 * i]
        assert np.linalg.norm(b) == pytest.approx(1.3)
        assert abs(b @ mids[i]) < 1e-12


def test_look_at_is_a_rotation_pointing_at_target():
    T = look_at([0.3, -0.2, 1.0], [0.01, 0.02, -0.03], [0, 1, 0])
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    p = T[:3, :3] @ np.array([0.01, 0.02, -0.03]) + T[:3, 3]
    np.testing.assert_allclose(p[:2], 0, atol=1e-14)
    assert p[2] > 0
    with pytest.raises(InputError, match="parallel"):
        look_at([0, 0, 1], [0, 0, 0], [0, 0, 1])


def test_essential_matrix_constraint():
    rig = six_camera_rig()
    P = np.random.default_rng(0).uniform(-0.05, 0.05, (30, 3))
    Pc = rig.to_cameras(P)
    for i, j in [(0, 1), (0, 3), (2, 5)]:
        xi = Pc[i] / Pc[i][:, 2:]
        xj = Pc[j] / Pc[j][:, 2:]
        np.testing.assert_allclose(np.einsum("ni,ij,nj->n", xj, rig.essential(i, j), xi), 0, atol=1e-14)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_file_round_trip(tmp_path, suffix):
    rig = six_camera_rig()
    path = rig.save(tmp_path / f"rig{suffix}")
    back = CameraRig.load(path)
    assert back.names == rig.names and back.name == rig.name
    for a, b in zip(rig, back):
        np.testing.assert_allclose(b.T_cam_rig, a.T_cam_rig, atol=1e-15)
        np.testing.assert_array_equal(b.intrinsics.params(), a.intrinsics.params())
        assert b.optics.f_number == a.optics.f_number
        assert b.optics.focus_distance_m == pytest.approx(a.optics.focus_distance_m, rel=1e-15)


def test_preset_name_loads():
    assert CameraRig.load("preset:seed000-pair").names == ["cam0", "cam1"]
    with pytest.raises(InputError, match="Unknown rig preset 'nope'. Choose from: 'seed000-pair', 'six-camera'"):
        CameraRig.preset("nope")


def test_file_errors(tmp_path):
    d = two_camera_rig().to_dict()
    del d["cameras"][1]["fx_px"]
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(FileFormatError, match=r"cameras\[1\]: missing key 'fx_px'"):
        CameraRig.load(p)
    d = two_camera_rig().to_dict()
    d["cameras"][0]["R_cam_rig"] = [[1, 0, 0], [0, 1, 0], [0, 0, 2]]
    p.write_text(json.dumps(d))
    with pytest.raises(FileFormatError, match="not a rotation matrix"):
        CameraRig.load(p)
    with pytest.raises(FileFormatError, match="does not exist"):
        CameraRig.load(tmp_path / "missing.toml")
    with pytest.raises(InputError, match="unknown suffix"):
        two_camera_rig().save(tmp_path / "rig.yaml")
    (tmp_path / "x.toml").write_text("cameras = [")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        CameraRig.load(tmp_path / "x.toml")
