"""``finepose run --hardware``: a plan run over the simulator's TCP link, and the link's faults during a run.

1. The same run (twin plan, seed 0) in-process and with ``--hardware`` pointing at ``finepose robot
   serve-sim`` in another process: every journaled command, pose measurement and point result is
   bit-identical to the in-process run whose joints pass through float32 (the wire's type:
   JOINT_TRAJ_PT carries float32 joints); against the plain float64 run the same decisions, and
   errors within the rounding.
2. One run, six faults one after the other (dropped link mid-move, feedback delayed past the
   timeout, garbage and a truncated message on the state link, error status, E-stop): each halts the
   run with one line naming the fault, the simulator's log shows no motion command after the faulted
   one (and a stop request after it while the link was up), the journal passes ``runs check``; the
   operator resets the controller (faults cleared; once, the simulator restarted) and ``finepose run
   --resume`` continues. The last resume completes every point.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from finepose.cli import main
from finepose.robot.controller_sim import ControllerSimulator
from finepose.robot.simulated import SimulatedRobot
from finepose.run import check_journal

SRC = str(Path(__file__).resolve().parents[2] / "src")

SCENE_TOML = """
[rig]
drift_um_per_h = [36.0, -30.0, 36.0]
drift_deg_per_h = [0.0, 0.0, 0.002]
[calibration]
poses = 8
frames = 1
"""


@pytest.fixture(autouse=True)
def _twin_state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FINEPOSE_TWIN_STATE_DIR", str(tmp_path))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from finepose.run.twin import make_twin_plan, twin_scene_config
    from finepose.sim.scene import Scene

    d = tmp_path_factory.mktemp("tcp-run")
    scene = d / "fast.toml"
    scene.write_text(SCENE_TOML, encoding="utf-8")
    plan = d / "plan.json"
    plan.write_text(json.dumps(make_twin_plan(Scene(twin_scene_config(scene), seed=0), 4, rng=1)), encoding="utf-8")
    return scene, plan


def _hardware(path: Path, motion_port: int, state_port: int, **extra) -> Path:
    lines = ["[robot]", 'backend = "simple_message"', 'address = "127.0.0.1"', f"motion_port = {motion_port}",
             f"state_port = {state_port}"] + [f"{k} = {v}" for k, v in extra.items()]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _commands(db):
    with sqlite3.connect(db) as c:
        return c.execute("SELECT point, attempt, phase, kind, target, state, result FROM commands ORDER BY id").fetchall()


def _events(db, kind):
    with sqlite3.connect(db) as c:
        return [json.loads(r[0]) for r in c.execute("SELECT data FROM events WHERE kind = ? ORDER BY seq", (kind,))]


def _results(db):
    with sqlite3.connect(db) as c:
        return [(r[0], r[1], json.loads(r[2]) if r[2] else None)
                for r in c.execute("SELECT idx, status, result FROM points ORDER BY idx")]


def _run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _f32(q):
    return np.asarray(q, dtype=np.float64).astype(np.float32).astype(np.float64)


def test_run_over_tcp_matches_in_process(setup, tmp_path, capsys, monkeypatch):
    scene, plan = setup
    base = ["run", str(plan), "--scene", str(scene), "--no-report", "--json"]
    # over TCP: finepose robot serve-sim in another process
    env = dict(os.environ, PYTHONPATH=SRC, PYTHONDONTWRITEBYTECODE="1")
    sim = subprocess.Popen([sys.executable, "-m", "finepose", "robot", "serve-sim", "--port", "0", "--state-port", "0",
                            "--time-scale", "0", "--scene", str(scene)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        line = sim.stdout.readline()
        m = re.search(r"motion port (\d+), state port (\d+)", line)
        assert m, line
        hw = _hardware(tmp_path / "hw.toml", int(m[1]), int(m[2]))
        rc, out, err = _run(base + ["--journal", str(tmp_path / "tcp.db"), "--hardware", str(hw)], capsys)
        assert rc == 0, err
    finally:
        sim.send_signal(signal.SIGTERM)  # serve-sim stops as on Ctrl-C and prints its count
        tail = sim.communicate(timeout=20)[0]
    n_wire = int(re.search(r"stopped after (\d+) motion commands", tail)[1])

    # in-process, the twin's joints passing through float32 as on the wire
    move, joints = SimulatedRobot.move_joints, SimulatedRobot.joints
    with monkeypatch.context() as mp:
        mp.setattr(SimulatedRobot, "move_joints", lambda self, q: move(self, _f32(q)))
        mp.setattr(SimulatedRobot, "joints", lambda self: _f32(joints(self)))
        assert _run(base + ["--journal", str(tmp_path / "f32.db")], capsys)[0] == 0
    assert _run(base + ["--journal", str(tmp_path / "plain.db")], capsys)[0] == 0

    tcp, f32, plain = (_commands(tmp_path / f"{n}.db") for n in ("tcp", "f32", "plain"))
    # every journaled command that was not refused went over the wire, once; a calibration pose out of
    # reach (the rig refinement's turned poses reach for the limits) is refused before anything is sent,
    # in-process and over TCP alike, each robot with its own words for it
    sent = [c for c in tcp if c[5] == "done"]
    refused = [c for c in tcp if c[5] != "done"]
    assert len(sent) == n_wire > 20
    assert all(c[2] == "calibration" and c[5] == "failed" and "inverse-kinematics" in c[6] for c in refused)
    assert [c[:6] for c in tcp] == [c[:6] for c in f32]  # bit-identical targets and states
    assert [c for c in tcp if c[5] == "done"] == [c for c in f32 if c[5] == "done"]  # and results
    assert _events(tmp_path / "tcp.db", "pose") == _events(tmp_path / "f32.db", "pose")
    r_tcp, r_f32, r_plain = (_results(tmp_path / f"{n}.db") for n in ("tcp", "f32", "plain"))
    assert r_tcp == r_f32
    assert [r[1] for r in r_tcp] == [r[1] for r in r_plain] == ["done"] * 4
    # against float64 joints: the same moves (same phases and count), joints within the rounding,
    # and the same achieved errors to a fraction of a micrometre
    assert [c[:4] for c in tcp] == [c[:4] for c in plain]
    dq = max(np.max(np.abs(np.array(json.loads(a[4])["joints_deg"]) - json.loads(b[4])["joints_deg"]))
             for a, b in zip(tcp, plain) if a[3] == "move_joints")
    assert dq < 1e-4  # deg; measured 6.4e-6: the float32 rounding carried through the measurements
    for (_, _, a), (_, _, b) in zip(r_tcp, r_plain):
        assert a["servo_steps"] == b["servo_steps"]
        assert abs(a["true_position_error_um"] - b["true_position_error_um"]) < 0.5
    assert check_journal(tmp_path / "tcp.db") == []


# (fault, inject keywords, words of the one-line error)
RUN_FAULTS = [
    ("drop", {}, "lost"),
    ("delay_feedback", {"seconds": 3.0}, "joint feedback stopped"),  # against a 0.5 s limit
    ("garbage", {"channel": "state"}, "garbage on the link"),
    ("truncated", {"channel": "state"}, "truncated message"),
    ("error", {"code": 17}, "error code 17"),
    ("estop", {}, "emergency stop"),
]


def test_each_fault_halts_the_run_and_resume_continues(setup, tmp_path, capsys):
    _, plan = setup
    from finepose.sim.scene import Scene

    # the faults are placed by command count: a calibration without the rig refinement's turned poses
    # (16 moves: 8 poses + gauge volume) puts the first one on a transition of point 0
    scene = tmp_path / "fast-no-refinement.toml"
    scene.write_text(SCENE_TOML + 'rig_refinement = "none"\n', encoding="utf-8")
    arm = Scene(scene, seed=0).robot  # the controller's arm (the run's twin follows it)
    sim = ControllerSimulator(arm, time_scale=0.05, state_period_s=0.005).start()
    ports = (sim.motion_port, sim.state_port)
    hw = _hardware(tmp_path / "hw.toml", *ports, feedback_timeout_s=0.5, reply_timeout_s=1.0)
    db = tmp_path / "run.db"
    argv = ["run", str(plan), "--journal", str(db), "--scene", str(scene), "--hardware", str(hw), "--no-report"]
    try:
        # the calibration makes 16 moves (8 poses + gauge volume); the first fault hits a transition of point 0
        start = 20
        for i, (kind, kw, words) in enumerate(RUN_FAULTS):
            n0 = sim.n_motion_commands
            sim.inject(kind, on_move=max(start, n0 + 3), **kw)
            rc, out, err = _run(argv if i == 0 else ["run", "--resume", str(db), "--no-report"], capsys)
            assert rc == 3, (kind, rc, err)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert len(lines) == 1 and words in lines[0] and "motion refused until reset()" in lines[0], (kind, err)
            assert "continue with: finepose run --resume" in lines[0]
            cmds = sim.motion_commands()
            faulted = max(start, n0 + 3)
            assert len(cmds) == faulted, (kind, len(cmds), faulted)  # nothing after the faulted command
            link_up = kind != "drop"
            if link_up:
                assert sim.stop_requests() and sim.stop_requests()[-1].t > cmds[-1].t, kind
            assert check_journal(db) == [], kind
            if i == 0:
                q_halt = arm.joints()  # where the controller's arm stopped (mid-move)
            failed = [c for c in _commands(db) if c[5] == "failed"]
            assert words in json.loads(failed[-1][6])["error"]
            # the operator's reset: faults cleared; after the second fault the controller is restarted
            sim.clear_faults()
            if i == 1:
                sim.stop()
                sim = ControllerSimulator(arm, motion_port=ports[0], state_port=ports[1], time_scale=0.05,
                                          state_period_s=0.005).start()
            start = 0
        rc, out, err = _run(["run", "--resume", str(db), "--no-report", "--json"], capsys)
        assert rc == 0, err
        summary = json.loads(out)
        assert summary["run"]["state"] == "completed"
        assert summary["run"]["counts"] == {"pending": 0, "done": 4, "skipped": 0, "failed": 0}
        assert summary["run"]["sessions"] == len(RUN_FAULTS) + 1
        assert check_journal(db) == []
        # each resume read the joints from the controller: after the drop, where its arm had stopped
        locs = _events(db, "resume_locate")
        assert len(locs) == len(RUN_FAULTS)
        np.testing.assert_allclose(locs[0]["joints_deg"], np.degrees(q_halt), atol=1e-4)  # float32 on the wire
        # every command the journal calls done was executed by the controller: the twin's truth
        # followed the controller's arm, so the achieved errors are those of a normal run
        for p in summary["points"]:
            assert p["true_position_error_um"] < 60.0
    finally:
        sim.stop()


def test_run_hardware_errors_are_one_line_and_create_no_journal(setup, tmp_path, capsys):
    scene, plan = setup
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    refused = _hardware(tmp_path / "refused.toml", free, free + 1 if free < 65535 else free - 1)
    viky = Path(__file__).resolve().parents[2] / "examples" / "hardware" / "viky.toml"
    for hw, words in ((refused, "cannot connect to the robot controller at 127.0.0.1"),
                      (viky, "cameras.backend must be 'twin'"),
                      (tmp_path / "missing.toml", "does not exist")):
        db = tmp_path / "x.db"
        rc, out, err = _run(["run", str(plan), "--journal", str(db), "--scene", str(scene), "--hardware", str(hw)],
                            capsys)
        assert rc == 2 and words in err and err.count("\n") == 1, err
        assert not db.exists()
    rc, out, err = _run(["run", "--resume", str(tmp_path / "x.db"), "--hardware", str(refused)], capsys)
    assert rc == 2 and "hardware recorded in the journal" in err


def test_the_twin_follows_the_controller_when_a_run_reopens_it(setup):
    """attach_run_hardware (a run's world, new or resumed): a twin arm away from the joints the controller
    reports is moved there first; one already there (float32 rounding apart) is left alone."""
    from finepose.hardware import MirroredRobot, attach_run_hardware
    from finepose.sim.scene import Scene

    scene_file, _ = setup
    twin_scene = Scene(scene_file, seed=0)
    twin = twin_scene.robot

    class World:
        scene = twin_scene

    for offset_deg, moves in (([0, 0, 0, 0, 0, 0], 0), ([5, -3, 2, 10, -4, 6], 1)):
        controller = SimulatedRobot(twin.arm, q0=twin.joints() + np.radians(offset_deg))
        with ControllerSimulator(controller, time_scale=0.0) as sim:
            data = {"robot": {"backend": "simple_message", "address": "127.0.0.1", "motion_port": sim.motion_port,
                              "state_port": sim.state_port}}
            world = World()
            n0 = twin.n_moves
            hw = attach_run_hardware(world, {"file": "", "data": data})
            try:
                assert isinstance(world.scene.robot, MirroredRobot) and world.hardware is hw
                assert twin.n_moves - n0 == moves
                np.testing.assert_allclose(twin.joints(), controller.joints(), atol=1e-6)
            finally:
                hw.close()
                world.scene.robot = twin
