"""hardware.toml: schema, validation, building devices."""

from __future__ import annotations

import numpy as np
import pytest

from finepose.errors import FileFormatError
from finepose.hardware import load_hardware_config, open_hardware, validate_address


@pytest.mark.parametrize("a", ["127.0.0.1", "192.168.0.254", "::1", "fe80::1", "cs9-controller", "robot.lab.example"])
def test_valid_addresses(a):
    assert validate_address(a)


@pytest.mark.parametrize("a", ["", "300.1.1.1", "192.168.0", "bad host", "-robot", "a" * 64 + ".lab", "robot_1"])
def test_invalid_addresses(a):
    with pytest.raises(FileFormatError):
        validate_address(a)


def _cfg(**sections):
    return load_hardware_config(data=sections)


def test_defaults_are_the_twin_and_the_driver_ports():
    c = _cfg()
    assert c.robot["backend"] == "twin" and c.cameras["backend"] == "twin"
    assert (c.robot["motion_port"], c.robot["state_port"]) == (11000, 11002)


@pytest.mark.parametrize("data,words", [
    ({"robot": {"backend": "simple_message"}}, "robot.address: an address is required"),
    ({"robot": {"backend": "simple_message", "address": "300.0.0.1"}}, "not a valid IPv4 address"),
    ({"robot": {"backend": "kuka"}}, "robot.backend must be one of twin, simple_message"),
    ({"robot": {"motion_port": 70000}}, "robot.motion_port must be a TCP port"),
    ({"robot": {"state_port": 11000}}, "must differ from robot.motion_port"),
    ({"robot": {"speed_fraction": 0.5}}, "robot.speed_fraction must be in"),
    ({"robot": {"adress": "x"}}, "unknown key 'adress'"),
    ({"robot": {"motion_port": "11000"}}, "robot].motion_port must be an integer"),
    ({"camera": {}}, "unknown section [camera]"),
    ({"cameras": {"backend": "genicam", "rig_calibration": "r.json"}}, "needs at least one [[cameras.camera]]"),
    ({"cameras": {"backend": "genicam", "rig_calibration": "r.json", "camera": [{"name": "cam0"}]}},
     "serial is required"),
    ({"cameras": {"backend": "genicam", "producer": "viky", "rig_calibration": "r.json",
                  "camera": [{"name": "cam0", "serial": "1"}, {"name": "cam0", "serial": "2"}]}}, "names repeat"),
    ({"cameras": {"backend": "folder", "rig_calibration": "r.json", "camera": [{"name": "cam0", "sn": "1"}]}},
     "unknown key 'sn'"),
])
def test_bad_files_name_the_key(data, words):
    with pytest.raises(FileFormatError) as e:
        _cfg(**data)
    assert words in str(e.value)


def test_relative_paths_are_relative_to_the_file(tmp_path):
    p = tmp_path / "hw.toml"
    p.write_text('[cameras]\nbackend = "folder"\nrig_calibration = "rig.json"\n[[cameras.camera]]\n'
                 'name = "cam0"\npath = "rec/cam0"\n')
    c = load_hardware_config(p)
    assert c.path(c.cameras["rig_calibration"]) == tmp_path / "rig.json"
    with pytest.raises(FileFormatError, match="does not exist"):
        load_hardware_config(tmp_path / "none.toml")
    p.write_text("[robot\n")
    with pytest.raises(FileFormatError, match="not valid TOML"):
        load_hardware_config(p)


def test_open_hardware_with_the_twin():
    with open_hardware(_cfg(hardware={"seed": 2})) as hw:
        assert hw.robot is hw.scene.robot and hw.cameras is None
        m = hw.measure(1)
        assert m.n_markers >= 4


@pytest.mark.slow  # two quick demos, ~40 s
def test_demo_over_the_link_matches_in_process():
    """`finepose demo --quick` in-process vs its robot over TCP (the twin follows the reported joints)."""
    from finepose.experiments.iso_cube import run_demo
    from finepose.robot.controller_sim import ControllerSimulator
    from finepose.sim.scene import Scene

    a = run_demo(quick=True)
    controller = Scene(seed=0)  # the controller's own twin, as `finepose robot serve-sim` builds it
    opened = []
    with ControllerSimulator(controller.robot, time_scale=0.0) as sim:
        cfg = load_hardware_config(data={"robot": {"backend": "simple_message", "address": "127.0.0.1",
                                                   "motion_port": sim.motion_port, "state_port": sim.state_port}})

        def robot_from_scene(scene):
            hw = open_hardware(cfg, scene=scene, mirror_twin=True)
            opened.append(hw)
            return hw.robot

        b = run_demo(quick=True, robot_from_scene=robot_from_scene)
        for hw in opened:
            hw.close()
    worst = 0.0
    for c in a["controllers"]:
        for ca, cb in zip(a["controllers"][c]["cubes"], b["controllers"][c]["cubes"]):
            for pa, pb in zip(ca["points"], cb["points"]):
                assert (pa["status"], pa["steps"]) == (pb["status"], pb["steps"])
                worst = max(worst, abs(pa["error_um"] - pb["error_um"]))
    assert worst < 0.5  # float32 joints on the wire: measured 0.07 µm


@pytest.mark.slow  # ~6-14 s: builds the default scene and runs its full calibration
def test_the_twin_calibration_passes_the_clients_default_step_bound():
    """finepose run/demo --hardware calibrate through the device client: every move of the twin's default
    20-pose calibration (largest 93.6 deg, on J6, for seed 0) must pass the client's default bound on the
    joint step, which still refuses an IK branch flip (~180 deg on J4 and J6)."""
    from finepose.robot.simple_message import SimpleMessageRobot
    from finepose.robot.simulated import SimulatedRobot
    from finepose.run.twin import twin_scene_config
    from finepose.sim.scene import Scene

    bound = SimpleMessageRobot("127.0.0.1", connect=False).max_joint_step_rad
    scene = Scene(twin_scene_config(None), seed=0)
    steps = []
    move = SimulatedRobot.move_joints

    class Log:
        def __init__(self, r):
            self.r = r

        def move_joints(self, q):
            steps.append(np.max(np.abs(np.asarray(q) - self.r.joints())))
            return move(self.r, q)

        def move_pose(self, T, *, near=None):
            from finepose.robot.kinematics import inverse_nearest

            return self.move_joints(inverse_nearest(self.r.arm, T, self.r.joints() if near is None else near))

        def __getattr__(self, name):
            return getattr(self.r, name)

    scene.robot = Log(scene.robot)
    scene.calibrate()
    assert len(steps) >= 20
    assert np.degrees(max(steps)) > 90.0  # the case the earlier 90 deg bound refused
    assert max(steps) < bound < np.radians(180.0) - np.radians(30.0)
