"""simple_message over real sockets: the layout against an independent reference, client safety, wrong addresses.

The reference below is written from the ROS-Industrial headers and the VAL3 driver, not from
finepose.robot.simple_message: every message is a little-endian int32 length prefix (bytes after it),
then int32 msg_type, comm_type, reply_code, then the body (industrial_core simple_message.h,
joint_traj_pt.h, robot_status.h; staubli_val3_driver ros_server/decTrajPt.pgx, encodeJState.pgx,
encodeStatus.pgx, setupRosMsgs.pgx: lengths 64, 56 and 40; formats "-4l" and "4.0l" = little-endian).
It packs with int.to_bytes and numpy '<f4', so a shared misunderstanding cannot pass both.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from finepose.errors import JointLimitError, RobotDeviceError, SafetyError, InputError
from finepose.robot import SimulatedRobot
from finepose.robot.controller_sim import ControllerSimulator
from finepose.robot.simple_message import (
    Message,
    RobotStatus,
    decode_body,
    SimpleMessageRobot,
    encode_joint_position,
    encode_status,
    encode_traj_pt,
)


# ------------------------------------------------------------------ the independent reference
def ref_i32(v: int) -> bytes:
    return int(v).to_bytes(4, "little", signed=True)


def ref_f32(values) -> bytes:
    return np.asarray(values, dtype="<f4").tobytes()


def ref_message(msg_type: int, comm_type: int, reply: int, body: bytes) -> bytes:
    return ref_i32(12 + len(body)) + ref_i32(msg_type) + ref_i32(comm_type) + ref_i32(reply) + body


def ref_traj_pt(seq, joints10, velocity, duration, comm=2, reply=0) -> bytes:  # msg type 11
    return ref_message(11, comm, reply, ref_i32(seq) + ref_f32(joints10) + ref_f32([velocity, duration]))


def ref_joint_position(seq, joints10) -> bytes:  # msg type 10, topic
    return ref_message(10, 1, 0, ref_i32(seq) + ref_f32(joints10))


def ref_status(drives, estop, code, in_error, in_motion, mode, possible) -> bytes:  # msg type 13, topic
    return ref_message(13, 1, 0, b"".join(ref_i32(v) for v in (drives, estop, code, in_error, in_motion, mode, possible)))


def ref_read(sock) -> tuple[int, int, int, bytes]:
    def exact(n):
        b = b""
        while len(b) < n:
            c = sock.recv(n - len(b))
            if not c:
                raise ConnectionError("closed")
            b += c
        return b

    n = int.from_bytes(exact(4), "little", signed=True)
    raw = exact(n)
    t, c, r = (int.from_bytes(raw[i:i + 4], "little", signed=True) for i in (0, 4, 8))
    return t, c, r, raw[12:]


def ref_decode_traj(body: bytes):
    seq = int.from_bytes(body[:4], "little", signed=True)
    f = np.frombuffer(body[4:], dtype="<f4")
    return seq, f[:10].astype(float), float(f[10]), float(f[11])


# ------------------------------------------------------------------ layout
def test_layout_matches_the_reference_byte_for_byte():
    rng = np.random.default_rng(3)
    for _ in range(50):
        seq = int(rng.integers(-4, 2**31 - 1))
        q = rng.uniform(-3.2, 3.2, 6)
        v, d = float(rng.uniform(0, 1)), float(rng.uniform(0, 5))
        q10 = np.r_[q, np.zeros(4)]
        assert encode_traj_pt(seq, q, v, d) == ref_traj_pt(seq, q10, v, d)
        assert encode_joint_position(seq, q) == ref_joint_position(seq, q10)
    st = RobotStatus(drives_powered=1, e_stopped=0, error_code=42, in_error=1, in_motion=0, mode=2, motion_possible=0)
    assert encode_status(st) == ref_status(1, 0, 42, 1, 0, 2, 0)
    # JOINT_FEEDBACK (joint_feedback.h): robot_id, valid_fields, time, positions[10], velocities[10], accelerations[10]
    pos, vel, acc = rng.normal(size=10), rng.normal(size=10), rng.normal(size=10)
    raw = ref_message(15, 1, 0, ref_i32(0) + ref_i32(0x02 | 0x04) + ref_f32([1.25]) + ref_f32(pos) + ref_f32(vel)
                      + ref_f32(acc))
    d = decode_body(Message(15, 1, 0, raw[16:]))
    assert (d["robot_id"], d["valid_fields"], d["time"]) == (0, 6, 1.25)
    np.testing.assert_array_equal(d["joints"], pos.astype("<f4"))
    np.testing.assert_array_equal(d["accelerations"], acc.astype("<f4"))
    # the VAL3 driver's prefix lengths (setupRosMsgs.pgx): 64, 56, 40
    assert len(ref_traj_pt(0, np.zeros(10), 0, 0)) - 4 == 64
    assert len(encode_joint_position(0, np.zeros(6))) - 4 == 56
    assert len(encode_status(RobotStatus())) - 4 == 40
    # little-endian on the wire: seq 1 -> 01 00 00 00 after the 16-byte prefix+header
    assert encode_traj_pt(1, np.zeros(6), 0.5, 0.0)[:20] == bytes.fromhex("40000000" "0b000000" "02000000" "00000000"
                                                                          "01000000")


def _fake_val3_server(replies_wrong_seq=False):
    """A minimal VAL3-like server written with the reference: streams state, answers one point."""
    srv_m = socket.create_server(("127.0.0.1", 0))
    srv_s = socket.create_server(("127.0.0.1", 0))
    got = {}
    q0 = np.radians([0, 10, 120, 0, -40, 80])
    stop = threading.Event()

    def state():
        conn, _ = srv_s.accept()
        q = q0.copy()
        n = 0
        try:
            while not stop.is_set():
                if "target" in got:
                    q = got["target"][:6]
                conn.sendall(ref_joint_position(n, np.r_[q, np.zeros(4)]))
                if n % 2 == 0:
                    conn.sendall(ref_status(1, 0, 0, 0, 0, 2, 1))
                n += 1
                time.sleep(0.002)
        except OSError:
            pass
        conn.close()

    def motion():
        conn, _ = srv_m.accept()
        try:
            t, c, r, body = ref_read(conn)
            seq, joints, vel, dur = ref_decode_traj(body)
            got.update(type=t, comm=c, reply=r, length=len(body) + 12, seq=seq, vel=vel, dur=dur)
            got["target"] = joints
            conn.sendall(ref_traj_pt(seq + (1 if replies_wrong_seq else 0), np.zeros(10), 0, 0, comm=3, reply=1))
            t, c, r, body = ref_read(conn)  # a stop, if the client sends one
            got["after"] = ref_decode_traj(body)[0]
            conn.sendall(ref_traj_pt(-4, np.zeros(10), 0, 0, comm=3, reply=1))
            time.sleep(0.5)
        except (OSError, ConnectionError):
            pass
        conn.close()

    threads = [threading.Thread(target=f, daemon=True) for f in (state, motion)]
    for t in threads:
        t.start()
    return srv_m, srv_s, got, q0, stop


@pytest.mark.parametrize("wrong_seq", [False, True])
def test_client_against_the_reference_server(wrong_seq):
    srv_m, srv_s, got, q0, stop = _fake_val3_server(replies_wrong_seq=wrong_seq)
    try:
        c = SimpleMessageRobot("127.0.0.1", motion_port=srv_m.getsockname()[1], state_port=srv_s.getsockname()[1],
                               speed_fraction=0.1)
        np.testing.assert_allclose(c.joints(), q0, atol=1e-6)
        target = q0 + np.radians([1.0, -2.0, 0.5, 3.0, 1.0, -1.0])
        if wrong_seq:
            with pytest.raises(RobotDeviceError, match="out-of-order reply: sent trajectory point 1"):
                c.move_joints(target)
            assert got["after"] == -4  # the stop sequence followed the bad reply
        else:
            sent = c.move_joints(target)
            np.testing.assert_array_equal(sent, target.astype(np.float32).astype(float))
            c.close()
        assert (got["type"], got["comm"], got["reply"], got["length"]) == (11, 2, 0, 64)
        assert got["seq"] == 1
        np.testing.assert_allclose(got["target"][:6], target, atol=2e-7)
        np.testing.assert_array_equal(got["target"][6:], 0.0)
        assert got["vel"] == pytest.approx(0.1)
    finally:
        stop.set()
        srv_m.close()
        srv_s.close()


def test_simulator_against_the_reference_client():
    robot = SimulatedRobot("tx2-60l", rng=0)
    with ControllerSimulator(robot, time_scale=0.0, state_period_s=0.002) as sim:
        s_state = socket.create_connection(("127.0.0.1", sim.state_port), timeout=2)
        s_motion = socket.create_connection(("127.0.0.1", sim.motion_port), timeout=2)
        t, c, r, body = ref_read(s_state)
        assert (t, c, len(body)) == (10, 1, 44)
        q = robot.arm.home + np.radians([2, 1, -1, 3, 2, 1])
        s_motion.sendall(ref_traj_pt(7, np.r_[q, np.zeros(4)], 0.2, 0.0))
        t, c, r, body = ref_read(s_motion)
        assert (t, c, r) == (11, 3, 1)
        assert ref_decode_traj(body)[0] == 7
        # outside the joint limits: reply code 2 (FAILURE), nothing moves
        bad = q.copy()
        bad[1] = np.radians(150.0)
        s_motion.sendall(ref_traj_pt(8, np.r_[bad, np.zeros(4)], 0.2, 0.0))
        t, c, r, body = ref_read(s_motion)
        assert (r, ref_decode_traj(body)[0]) == (2, 8)
        deadline = time.monotonic() + 2
        seen_status = False
        while time.monotonic() < deadline:
            t, c, r, body = ref_read(s_state)
            if t == 13:
                vals = [int.from_bytes(body[i:i + 4], "little", signed=True) for i in range(0, 28, 4)]
                seen_status = vals[4] == 0 and vals[6] == 1  # in_motion 0, motion_possible 1
            if t == 10 and seen_status:
                joints = np.frombuffer(body[4:], dtype="<f4")[:6]
                if np.allclose(joints, q, atol=2e-7):
                    break
        else:
            pytest.fail("the simulator never reported the target joints with a still STATUS")
        np.testing.assert_array_equal(robot.joints(), q.astype(np.float32).astype(float))
        s_state.close()
        s_motion.close()
    assert [e.seq for e in sim.motion_commands()] == [7, 8]


# ------------------------------------------------------------------ client-side safety
@pytest.fixture
def sim_client():
    robot = SimulatedRobot("tx2-60l", rng=1)
    sim = ControllerSimulator(robot, time_scale=0.0).start()
    client = SimpleMessageRobot("127.0.0.1", motion_port=sim.motion_port, state_port=sim.state_port,
                                max_joint_step_rad=np.radians(10.0), joint_margin_rad=np.radians(1.0))
    yield sim, client, robot
    client.close()
    sim.stop()


def test_unsafe_commands_never_reach_the_wire(sim_client):
    sim, c, robot = sim_client
    q = c.joints()
    bad_nan = q.copy()
    bad_nan[2] = np.nan
    with pytest.raises(SafetyError, match="NaN"):
        c.move_joints(bad_nan)
    lim = robot.arm.limits
    near_limit = q.copy()
    near_limit[0] = lim[0, 1] - np.radians(0.5)  # inside the arm's limit, inside the 1 deg margin
    c.max_joint_step_rad = 10.0
    with pytest.raises(JointLimitError, match="J1 .* margin"):
        c.move_joints(near_limit)
    c.max_joint_step_rad = np.radians(10.0)
    with pytest.raises(SafetyError, match="joint step of J4 is 12.000 deg"):
        c.move_joints(q + np.radians([0, 0, 0, 12.0, 0, 0]))
    with pytest.raises(SafetyError, match="NaN"):
        c.move_pose(np.full((4, 4), np.nan))
    assert sim.motion_commands() == []
    # a safe command goes through and the simulator's arm is where the client says
    sent = c.move_joints(q + np.radians([1, 1, 1, 1, 1, 1]))
    np.testing.assert_array_equal(robot.joints(), sent)
    np.testing.assert_array_equal(c.joints(), sent)
    assert len(sim.motion_commands()) == 1


def test_speed_limit_is_checked():
    with pytest.raises(InputError, match="speed_fraction 0.5 must lie in"):
        SimpleMessageRobot("127.0.0.1", speed_fraction=0.5, max_speed_fraction=0.25, connect=False)


def test_wrong_address_fails_fast_in_one_line():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    t0 = time.monotonic()
    with pytest.raises(RobotDeviceError, match=r"cannot connect to the robot controller at 127.0.0.1:\d+") as e:
        SimpleMessageRobot("127.0.0.1", motion_port=port, state_port=port + 1 if port < 65535 else port - 1,
                           connect_timeout_s=1.0)
    assert "\n" not in str(e.value)
    assert time.monotonic() - t0 < 5.0
    t0 = time.monotonic()
    # unroutable: a connect timeout, "unreachable", or (behind a proxy that accepts every connection) no state
    with pytest.raises(RobotDeviceError, match="10.255.255.1") as e:
        SimpleMessageRobot("10.255.255.1", connect_timeout_s=1.0)
    assert "\n" not in str(e.value)
    assert time.monotonic() - t0 < 5.0


def test_a_server_that_never_streams_state_is_refused():
    srv_m = socket.create_server(("127.0.0.1", 0))
    srv_s = socket.create_server(("127.0.0.1", 0))
    try:
        t0 = time.monotonic()
        with pytest.raises(RobotDeviceError, match="no joint feedback .* within 0.5 s"):
            SimpleMessageRobot("127.0.0.1", motion_port=srv_m.getsockname()[1], state_port=srv_s.getsockname()[1],
                               connect_timeout_s=0.5)
        assert time.monotonic() - t0 < 2.0
    finally:
        srv_m.close()
        srv_s.close()


def test_an_e_stop_while_idle_refuses_the_next_move_before_sending(sim_client):
    sim, c, robot = sim_client
    q = c.joints()
    sim.inject("estop", at=0.0)
    with pytest.raises(RobotDeviceError, match="emergency stop"):
        c.move_joints(q + np.radians([0.5, 0, 0, 0, 0, 0]))
    n = len(sim.motion_commands())
    c.reset()  # the link comes back, but the controller still reports the E-stop
    with pytest.raises(RobotDeviceError, match="emergency stop") as e:
        c.move_joints(c.joints() + np.radians([0.5, 0, 0, 0, 0, 0]))
    assert len(sim.motion_commands()) == n  # refused before anything was sent
    assert "\n" not in str(e.value)


def test_a_header_without_its_body_is_a_truncated_message_not_a_quiet_timeout():
    from finepose.robot.simple_message import ProtocolError, read_message

    a, b = socket.socketpair()
    with a, b:
        b.settimeout(0.2)
        full = ref_joint_position(1, np.zeros(10))
        a.sendall(full[:16])  # prefix + header of a JOINT_POSITION, then nothing
        with pytest.raises(ProtocolError, match="truncated message body"):
            read_message(b)  # a reader that took this for "nothing yet" would read the body as a header
    c, d = socket.socketpair()
    with c, d:
        d.settimeout(0.05)
        with pytest.raises(socket.timeout):  # nothing at all: a plain timeout, the stream still in step
            read_message(d)
        c.sendall(ref_joint_position(2, np.arange(10)))
        m = read_message(d)
        assert m.msg_type == 10 and decode_body(m)["sequence"] == 2


def test_the_simulator_never_sends_the_state_stream_back_in_time(monkeypatch):
    """The control loop and the motion thread both build state payloads (under the lock) and send them
    outside it; one built before a newer one was sent must be dropped, or a stale STATUS arriving after
    the one that ends a move makes the client wait a whole STATUS period (seen as 50 ms outliers)."""
    import finepose.robot.simple_message as sm

    seen = []
    decode = sm.decode_body

    def spy(msg):
        d = decode(msg)
        if msg.msg_type == sm.MSG_JOINT_POSITION:
            seen.append(d["sequence"])
        return d

    monkeypatch.setattr(sm, "decode_body", spy)
    robot = SimulatedRobot("tx2-60l", rng=0)
    step = np.radians(0.01) * np.array([1, -1, 1, -1, 1, -1])
    with ControllerSimulator(robot, time_scale=0.0, state_period_s=0.001) as sim:
        with SimpleMessageRobot("127.0.0.1", motion_port=sim.motion_port, state_port=sim.state_port) as c:
            q0 = c.joints()
            for k in range(1500):
                c.move_joints(q0 + step * (k % 2))
    assert len(seen) > 1500
    assert all(b > a for a, b in zip(seen, seen[1:])), "JOINT_POSITION sequence went backwards"
