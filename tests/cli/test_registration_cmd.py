"""`finepose register` and `finepose layout` on the shipped examples and on bad input."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from finepose.cli import main
from finepose.geometry import invert
from finepose.sample import read_points

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _truth_T_cam_sample():
    rows = []
    for line in (EXAMPLES / "plate_measured.txt").read_text().splitlines():
        parts = line.lstrip("#").split()
        if line.startswith("#   ") and len(parts) == 4:
            rows.append([float(v) for v in parts])
    T = np.eye(4)
    T[:3] = np.array(rows)
    T[:3, 3] *= 1e-3
    return T


def test_register_json_on_the_example(capsys):
    assert main(["register", str(EXAMPLES / "plate_reference.txt"), str(EXAMPLES / "plate_measured.txt"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"T_ref_meas", "pairs", "residuals_mm", "rms_mm"}
    T = np.array(out["T_ref_meas"])
    T[:3, 3] *= 1e-3
    T_true = invert(_truth_T_cam_sample())
    assert np.abs(T[:3, :3] - T_true[:3, :3]).max() < 1e-3
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 1e-3  # mm-level check, noise is 10 um
    ref = read_points(EXAMPLES / "plate_reference.txt")
    meas = read_points(EXAMPLES / "plate_measured.txt")
    assert len(out["pairs"]) == 12 and len(out["residuals_mm"]) == 12
    assert out["rms_mm"] < 0.03
    assert len(ref) == 15 and len(meas) == 14


def test_register_table_and_layout(capsys):
    assert main(["register", str(EXAMPLES / "plate_reference.txt"), str(EXAMPLES / "plate_measured.txt")]) == 0
    assert "matched 12 of 14" in capsys.readouterr().out
    assert main(["layout", str(EXAMPLES / "plate_reference.txt"), "--target", "0,0,5"]) == 0
    text = capsys.readouterr().out
    assert "predicted TRE at (0.00, 0.00, 5.00) mm" in text
    assert main(["layout", str(EXAMPLES / "plate_reference.txt"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_markers"] == 15


@pytest.mark.parametrize(
    "argv, message",
    [
        (["register", "missing.txt", "missing.txt"], "cannot open missing.txt"),
        (["register", "{ref}", "{ref}", "--tolerance-mm", "-1"], "tolerance"),
        (["register", "{bad}", "{ref}"], "line 2"),
        (["layout", "{ref}", "--target", "1,2"], "X,Y,Z"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, argv, message):
    bad = tmp_path / "bad.txt"
    bad.write_text("# x y z\n1.0 2.0 abc\n")
    argv = [a.format(ref=EXAMPLES / "plate_reference.txt", bad=bad) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "finepose", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "finepose" in out.stdout
