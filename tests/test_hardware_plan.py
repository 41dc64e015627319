"""``finepose plan --hardware FILE``: the hardware file supplies the scene, the instrument, the arm and the rig.

The reference is the same plan made from the command line's ``--scene``/``--instrument``: with a
hardware file naming the same scene, instrument and (as its rig calibration) the scene's own
cameras, the plan must be the same entry for entry; a rig calibration whose cameras look away
must make the planner's visibility check refuse every entry.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from finepose.cli import main
from finepose.hardware import plan_hardware

EX = Path(__file__).resolve().parents[1] / "examples" / "weld"


@pytest.fixture(scope="module")
def task(tmp_path_factory):
    from finepose.sim.scene import Scene

    d = tmp_path_factory.mktemp("plan-hw")
    for f in ("weld_plate.stl", "weld_plate.fiducial", "scene.toml"):
        shutil.copy(EX / f, d / f)
    (d / "p.measurement").write_text("0\t0\t0\n20\t5\t2.5\n")
    (d / "p.vecs").write_text("1\t0\t0\n0\t1\t0\n")
    rig = Scene(d / "scene.toml").rig_true
    rig.save(d / "rig.json")
    from finepose.geometry import transform_from

    flip = transform_from(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # each camera turned 180 deg about its x axis
    away = rig
    for i, c in enumerate(rig):
        away = away.replace_camera(i, T_cam_rig=flip @ c.T_cam_rig)
    away.save(d / "rig-away.json")
    return d, rig.names


def _hw(d: Path, name: str, rig: str, cams, **hardware) -> Path:
    lines = ["[hardware]"] + [f'{k} = "{v}"' for k, v in hardware.items()]
    lines += ["[robot]", 'backend = "simple_message"', 'address = "192.168.0.254"', 'arm = "tx2-60l"',
              "[cameras]", 'backend = "folder"', f'rig_calibration = "{rig}"']
    for c in cams:
        lines += ["[[cameras.camera]]", f'name = "{c}"', f'path = "rec/{c}"']
    p = d / name
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def _args(d, out, *extra):
    return ["plan", "--sample", str(d / "weld_plate.stl"), "--markers", str(d / "weld_plate.fiducial"),
            "--points", str(d / "p.measurement"), "--vectors", str(d / "p.vecs"), "--no-figures",
            "--no-transitions", "--out", str(out), *extra]


def test_plan_from_the_hardware_file_equals_the_command_line_plan(task, capsys):
    d, names = task
    hw = _hw(d, "hw.toml", "rig.json", names, scene="scene.toml", instrument="stress-spec")
    ph = plan_hardware(hw)
    assert ph.scene == str(d / "scene.toml") and ph.instrument == "stress-spec"
    assert ph.setup.rig.names == names
    assert main(_args(d, d / "ref", "--scene", str(d / "scene.toml"))) == 0
    assert main(_args(d, d / "hw", "--hardware", str(hw))) == 0
    ref = json.loads((d / "ref" / "plan.json").read_text())
    got = json.loads((d / "hw" / "plan.json").read_text())
    assert got["scene"] == ref["scene"]
    assert sum(p["status"] == "ok" for p in ref["points"]) >= 2
    assert got["points"] == ref["points"]

    # the rig of the hardware file is the one whose sightlines are checked
    away = _hw(d, "away.toml", "rig-away.json", names, scene="scene.toml")
    capsys.readouterr()
    assert main(_args(d, d / "away", "--hardware", str(away))) == 0
    bad = json.loads((d / "away" / "plan.json").read_text())
    assert not any(p["status"] == "ok" for p in bad["points"]), [p["status"] for p in bad["points"]]


@pytest.mark.parametrize("extra, words", [
    (["--scene", "other.toml"], "contradicts the hardware file's scene"),
    (["--instrument", "engin-x"], "contradicts the hardware file's instrument"),
])
def test_plan_hardware_conflicts_are_one_line(task, capsys, extra, words):
    d, names = task
    (d / "other.toml").write_text("", encoding="utf-8")
    hw = _hw(d, "hw2.toml", "rig.json", names, scene="scene.toml", instrument="stress-spec")
    extra = [str(d / e) if e.endswith(".toml") else e for e in extra]
    assert main(_args(d, d / "x", "--hardware", str(hw), *extra)) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err, err


def test_plan_hardware_bad_file_is_one_line(task, capsys):
    d, names = task
    hw = _hw(d, "hw3.toml", "missing-rig.json", names, scene="scene.toml")
    assert main(_args(d, d / "y", "--hardware", str(hw))) == 2
    err = capsys.readouterr().err.strip()
    assert "missing-rig.json" in err and "\n" not in err, err
