"""Tests of the seed 001 RRBC experiment on the twin, the sensor models, CSV I/O and the CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

from finepose.cli import main
from finepose.compensation.io import read_pose_csv, write_pose_csv
from finepose.errors import FileFormatError
from finepose.experiments.rrbc import ExperimentConfig, run_rrbc_experiment, simulate_pose_table
from finepose.sim.sensors import MARKER_LAYOUTS, PUBLISHED, _reference_metrics, sensor_model

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "rrbc"


def test_ideal_sensor_reaches_the_paper_simulation():
    # Seed 001 Table 1 A-sim: 97 % position, 99 % angle reduction.
    e = run_rrbc_experiment("ideal", seed=3, config=ExperimentConfig(n_targets=30, n_fiducials=48, n_cartesian=50))
    row = e.row()
    assert row["median_pos_unc_mm"] > 2.0  # several millimetres uncorrected
    assert row["gamma_pos"] >= 0.97
    assert row["gamma_ang"] >= 0.99
    assert max(row["sigma_L_over_L"]) < 1e-12 and row["psi_median_deg"] < 1e-9


def test_motion_capture_reduces_orientation_far_less_than_laser_tracker():
    cfg = ExperimentConfig(n_targets=30, n_fiducials=16, n_cartesian=30)
    lt = run_rrbc_experiment("laser-tracker", seed=4, config=cfg).row()
    mc = run_rrbc_experiment("motion-capture", seed=4, config=cfg).row()
    assert lt["gamma_pos"] > 0.9 and mc["gamma_pos"] > 0.9
    assert mc["gamma_ang"] < lt["gamma_ang"] - 0.1
    # metrics an order of magnitude apart, as seed 001 section 6
    assert np.mean(mc["sigma_L_over_L"]) > 4 * np.mean(lt["sigma_L_over_L"])
    assert mc["psi_median_deg"] > 4 * lt["psi_median_deg"]


@pytest.mark.parametrize("name", ["laser-tracker", "motion-capture"])
def test_sensor_model_matches_published_distance_spread(name):
    s = sensor_model(name)
    r, _ = _reference_metrics(s, MARKER_LAYOUTS[name], 800, seed=99)  # independent poses
    assert r == pytest.approx(np.mean(PUBLISHED[name]["sigma_L_over_L"]), rel=0.15)
    assert np.all(sensor_model("ideal").bias(np.ones((2, 3))) == 0)


def test_pose_csv_round_trip(tmp_path):
    t = simulate_pose_table("laser-tracker", seed=1, n_targets=2, n_fiducials=16, n_cartesian=2)
    p = tmp_path / "poses.csv"
    write_pose_csv(p, t, comment="test")
    u = read_pose_csv(p)
    np.testing.assert_allclose(u.q, t.q, atol=1e-10)
    np.testing.assert_allclose(u.markers, t.markers, atol=1e-9)
    assert list(u.role) == list(t.role) and list(u.group) == list(t.group)


def test_pose_csv_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("pose,role,group,q1_deg,q2_deg,q3_deg,q4_deg,q5_deg,q6_deg,m1_x_mm,m1_y_mm,m1_z_mm\n")
    with pytest.raises(FileFormatError, match="at least 3 markers"):
        read_pose_csv(p)
    t = simulate_pose_table("ideal", seed=1, n_targets=1, n_fiducials=16, n_cartesian=1)
    write_pose_csv(p, t)
    lines = p.read_text().splitlines()
    lines[3] = lines[3].replace("fiducial", "reference", 1)
    p.write_text("\n".join(lines))
    with pytest.raises(FileFormatError, match="line 4: role must be"):
        read_pose_csv(p)


def test_cli_simulate_json(capsys):
    assert main(["rrbc", "simulate", "--sensor", "ideal", "--seed", "1", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    keys = {"sensor", "median_pos_unc_mm", "median_pos_cor_mm", "gamma_pos", "median_ang_unc_deg",
            "median_ang_cor_deg", "gamma_ang", "sigma_L_over_L", "psi_median_deg", "sigma_delta_deg",
            "sigma_phi_median_deg"}
    assert rows[0]["sensor"] == "ideal" and keys <= set(rows[0])
    assert rows[0]["gamma_pos"] >= 0.97


def test_cli_fit_correct_metrics_on_example(tmp_path, capsys):
    csv = EXAMPLES / "poses_laser_tracker.csv"
    model = tmp_path / "model.json"
    assert main(["rrbc", "fit", str(csv), "--out", str(model), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert fit["rows"][0]["gamma_pos"] > 0.9
    assert main(["rrbc", "correct", str(model), str(csv), "--json"]) == 0
    items = json.loads(capsys.readouterr().out)["targets"]
    d_cor = np.median([it["pos_err_cor_mm"] for it in items])
    assert d_cor == pytest.approx(fit["rows"][0]["median_pos_cor_mm"], rel=1e-6)
    assert main(["metrics", str(EXAMPLES / "poses_motion_capture.csv"), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert len(m["sigma_L_over_L"]) == 3 and "sigma_delta_deg" in m and "sigma_phi_median_deg" in m


def test_cli_errors(tmp_path, capsys):
    assert main(["rrbc", "fit", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "m.json")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert main(["metrics", str(EXAMPLES / "poses_laser_tracker.csv"), "--min-gap-mm", "50"]) == 2
    assert "cannot be told apart" in capsys.readouterr().err
