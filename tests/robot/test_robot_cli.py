"""``finepose robot``: presets, fk, ik, export."""

from __future__ import annotations

import json

import numpy as np

from finepose.cli import main
from finepose.geometry import rotvec_from_matrix
from finepose.robot import load_arm, preset


def test_presets_json(capsys):
    assert main(["robot", "presets", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["tx2-60l", "tx2-60", "rx160", "lwr4-j3-locked"]
    assert rows[0]["opw_mm"] == [0.0, 0.0, 20.0, 375.0, 400.0, 450.0, 70.0]


def test_fk_then_ik_round_trip_in_mm_and_degrees(capsys):
    q_deg = [10.0, -20.0, 100.0, 5.0, 60.0, -30.0]
    assert main(["robot", "fk", *map(str, q_deg), "--json"]) == 0
    fk = json.loads(capsys.readouterr().out)
    T = preset("tx2-60l").forward(np.radians(q_deg))
    np.testing.assert_allclose(fk["position_mm"], T[:3, 3] * 1e3, atol=1e-5)
    np.testing.assert_allclose(fk["rotvec_deg"], np.degrees(rotvec_from_matrix(T[:3, :3])), atol=1e-7)
    pose = [*fk["position_mm"], *fk["rotvec_deg"]]
    assert main(["robot", "ik", *map(str, pose), "--near-deg", *map(str, q_deg), "--json"]) == 0
    ik = json.loads(capsys.readouterr().out)
    assert len(ik["branches"]) == 8
    np.testing.assert_allclose(ik["nearest_deg"], q_deg, atol=1e-5)
    valid = [b for b in ik["branches"] if b["valid"]]
    assert any(np.allclose(b["joints_deg"], q_deg, atol=1e-5) for b in valid)


def test_ik_text_table_and_unreachable(capsys):
    assert main(["robot", "ik", "3000", "0", "0", "0", "0", "0"]) == 0
    out = capsys.readouterr().out
    assert "0 valid branches" in out and out.count("unreachable") == 8


def test_errors_print_one_line_and_exit_2(capsys):
    assert main(["robot", "fk", "0", "0", "200", "0", "0", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("finepose robot: error: joints: outside the joint limits") and err.count("\n") == 1
    assert main(["robot", "fk", "0", "0", "0", "0", "0", "0", "--arm", "ur5"]) == 2
    assert "Choose from: 'tx2-60l'" in capsys.readouterr().err


def test_export_writes_a_loadable_toml(tmp_path, capsys):
    out = tmp_path / "lwr.toml"
    assert main(["robot", "export", str(out), "--arm", "lwr4-j3-locked"]) == 0
    arm = load_arm(out)
    assert arm.name == "lwr4-j3-locked"
    np.testing.assert_allclose(arm.forward(arm.home), preset("lwr4-j3-locked").forward(arm.home), atol=1e-14)
    assert main(["robot", "fk", "0", "0", "90", "0", "-90", "0", "--arm", str(out)]) == 0
    assert "lwr4-j3-locked" in capsys.readouterr().out
