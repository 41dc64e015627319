"""Presets (values from shared/DESIGN.md) and the TOML round trip."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.errors import FileFormatError, InputError
from finepose.geometry import transform_from_rotvec
from finepose.robot import arm_to_dict, load_arm, preset, preset_dict, preset_names, save_arm

# OPW lengths (m) and joint limits (deg) as written in shared/DESIGN.md and the issue.
DESIGN_OPW = {
    "tx2-60l": (0, 0, 0.02, 0.375, 0.40, 0.45, 0.07),
    "tx2-60": (0, 0, 0.02, 0.375, 0.29, 0.31, 0.07),
    "rx160": (0.15, 0, 0, 0.55, 0.825, 0.625, 0.11),
    "lwr4-j3-locked": (0, 0, 0, 0.3105, 0.40, 0.39, 0.078),
}


def test_preset_names_and_default():
    assert preset_names() == ["tx2-60l", "tx2-60", "rx160", "lwr4-j3-locked"]
    assert preset().name == "tx2-60l"
    assert preset("TX2-60L").name == "tx2-60l"


@pytest.mark.parametrize("name", list(DESIGN_OPW))
def test_preset_opw_lengths_match_design(name):
    np.testing.assert_allclose(preset(name).opw, DESIGN_OPW[name], atol=1e-15)


def test_tx2_60l_limits_match_design():
    arm = preset("tx2-60l")
    np.testing.assert_allclose(
        np.degrees(arm.limits),
        [[-180, 180], [-127.5, 127.5], [-152.5, 152.5], [-270, 270], [-121, 132.5], [-270, 270]],
        atol=1e-12,
    )
    assert arm.repeatability_m == pytest.approx(0.03e-3)


def test_lwr_limits_match_the_lwr4_datasheet():
    arm = preset("lwr4-j3-locked")
    np.testing.assert_allclose(np.degrees(arm.limits[:, 1]), [170, 120, 120, 170, 120, 170], atol=1e-12)
    np.testing.assert_allclose(np.degrees(arm.limits[:, 0]), [-170, -120, -120, -170, -120, -170], atol=1e-12)


@pytest.mark.parametrize("name", preset_names())
def test_home_is_inside_the_limits_and_reaches_forward(name):
    arm = preset(name)
    assert arm.within_limits(arm.home)
    T = arm.forward(arm.home)
    assert T[0, 3] > 0.2  # in front of the base
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)  # flange pointing down


def test_unknown_preset_lists_the_valid_names():
    with pytest.raises(InputError, match="Unknown robot preset 'ur5'. Choose from: 'tx2-60l'"):
        preset("ur5")


@pytest.mark.parametrize("name", preset_names())
def test_toml_round_trip_preserves_the_arm(tmp_path, name):
    arm = preset(name)
    path = save_arm(arm, tmp_path / f"{name}.toml")
    back = load_arm(path)
    assert back.name == arm.name
    for k in ("a1", "a2", "b", "c1", "c2", "c3", "c4", "payload_kg", "max_payload_kg", "repeatability_m"):
        assert getattr(back, k) == pytest.approx(getattr(arm, k), abs=1e-15)
    for k in ("offsets", "signs", "limits", "link_masses", "link_coms", "stiffness", "gravity", "home",
              "payload_com", "T_link6_flange", "T_flange_tool"):
        np.testing.assert_allclose(getattr(back, k), getattr(arm, k), atol=1e-14, err_msg=k)
    q = np.random.default_rng(0).uniform(arm.limits[:, 0], arm.limits[:, 1], (20, 6))
    np.testing.assert_allclose(back.forward(q), arm.forward(q), atol=1e-14)


def test_user_arm_from_toml_with_flange_tool_and_infinite_stiffness(tmp_path):
    d = preset_dict("tx2-60l")
    d["name"] = "my-arm"
    d["opw"]["c3_mm"] = 500.0
    d["flange"] = {"translation_mm": [0.0, 0.0, 10.0], "rotvec_deg": [0.0, 0.0, 90.0]}
    d["tool"] = {"translation_mm": [0.0, 0.0, 120.0], "rotvec_deg": [0.0, 0.0, 0.0]}
    d["dynamics"]["stiffness_nm_per_rad"] = ["inf"] * 6
    import tomli_w

    p = tmp_path / "my.toml"
    p.write_text(tomli_w.dumps(d))
    arm = load_arm(p)
    assert arm.name == "my-arm" and arm.c3 == pytest.approx(0.5)
    assert np.all(np.isinf(arm.stiffness))
    np.testing.assert_allclose(arm.T_link6_flange, transform_from_rotvec([0, 0, np.pi / 2], [0, 0, 0.01]), atol=1e-15)
    # The flange transform enters FK and IK consistently.
    q = np.radians([10, 20, 30, 40, 50, 60])
    T = arm.forward(q)
    assert np.nanmin(np.abs(arm.inverse(T) - q).max(axis=-1)) < 1e-10
    np.testing.assert_allclose(arm.tool_pose(q)[:3, 3], T[:3, 3] + 0.12 * T[:3, 2], atol=1e-15)
    # and survives a second round trip
    assert np.all(np.isinf(load_arm(save_arm(arm, tmp_path / "again.toml")).stiffness))


def test_bad_files_raise_file_format_errors(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = 'x'\n[opw\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        load_arm(p)
    d = arm_to_dict(preset("tx2-60"))
    del d["opw"]["c2_mm"]
    import tomli_w

    p.write_text(tomli_w.dumps(d))
    with pytest.raises(FileFormatError, match="missing key 'c2_mm'"):
        load_arm(p)
    d = arm_to_dict(preset("tx2-60"))
    d["limits"]["lower_deg"] = [0.0] * 5
    p.write_text(tomli_w.dumps(d))
    with pytest.raises(FileFormatError, match="lower_deg: expected 6 numbers"):
        load_arm(p)
    d = arm_to_dict(preset("tx2-60"))
    d["opw"]["signs"] = [1, 1, 0, 1, 1, 1]
    p.write_text(tomli_w.dumps(d))
    with pytest.raises(FileFormatError, match="signs must each be"):
        load_arm(p)
    with pytest.raises(InputError, match="does not exist"):
        load_arm(tmp_path / "missing.toml")
