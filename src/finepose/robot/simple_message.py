"""A Stäubli CS8/CS9 controller over ROS-Industrial simple_message (the ``staubli_val3_driver`` server).

What goes over the wire (read from ``ros-industrial/industrial_core``,
``simple_message/include/simple_message/{simple_message,joint_traj_pt,robot_status,joint_feedback,joint_data}.h``
and their ``src/*.cpp`` load/unload order, and from ``ros-industrial/staubli_val3_driver``,
``staubli_val3_driver/val3/ros_server/*.pgx``)::

    prefix   int32  length        bytes that follow the prefix (header + body)
    header   int32  msg_type      10 JOINT_POSITION, 11 JOINT_TRAJ_PT, 13 STATUS, 15 JOINT_FEEDBACK, ...
             int32  comm_type     1 TOPIC, 2 SERVICE_REQUEST, 3 SERVICE_REPLY
             int32  reply_code    0 INVALID (unused), 1 SUCCESS, 2 FAILURE
    body     JOINT_TRAJ_PT (52 B):   int32 sequence, float32 joints[10] (rad), float32 velocity, float32 duration (s)
             JOINT_POSITION (44 B):  int32 sequence, float32 joints[10] (rad)
             STATUS (28 B):          int32 drives_powered, e_stopped, error_code, in_error, in_motion, mode,
                                     motion_possible  (tri-states: -1 unknown, 0 false, 1 true; mode -1/1 manual/2 auto)
             JOINT_FEEDBACK (132 B): int32 robot_id, int32 valid_fields, float32 time, float32 positions[10],
                                     velocities[10], accelerations[10]

**Byte order: little-endian.** The VAL3 server encodes and decodes every field with
``toBinary``/``fromBinary`` format ``"-4l"`` (signed 4-byte integer, little-endian) and ``"4.0l"``
(4-byte IEEE float, little-endian): ``encPrefixHeader.pgx``, ``decodeMsgHeader.pgx``,
``decTrajPt.pgx``, ``encodeJState.pgx``, ``encodeStatus.pgx``. (industrial_core itself writes host
order unless built with ``BYTE_SWAPPING``; on x86 that is little-endian too.)

How the VAL3 driver behaves, and what this client relies on:

* two TCP servers on the controller: **motion** (port 11000) receives JOINT_TRAJ_PT and, for
  SERVICE_REQUEST, answers a SERVICE_REPLY carrying the same sequence number and reply code 1
  (accepted into the buffer) or 2 (refused: outside the software joint limits, velocity <= 0, or
  undecodable) — ``pushMotion.pgx``, ``decTrajPt.pgx``; **state** (port 11002) streams
  JOINT_POSITION continuously and STATUS every fifth message — ``dataStreamer.pgx``;
* velocity is a fraction of the maximum joint speed (``vel% = 100 * velocity``, clipped to
  0-100); the duration field is ignored for JOINT_TRAJ_PT; the move is a ``movej`` (joint move);
* sequence number ``-4`` (``STOP_TRAJECTORY``) stops at once and clears the buffers
  (``motionControl.pgx``: ``resetMotion()``); losing either connection stops motion as well;
* the ACK means *accepted into the buffer*, not *arrived*: arrival is seen in the feedback and in
  STATUS ``in_motion`` (VAL3 ``isSettled()``).

Client-side safety, before anything is sent (:class:`SimpleMessageRobot`): finite values, joint
limits shrunk by a margin, the largest joint step per move, a speed ceiling. On a lost
connection, a timeout, garbage or a truncated message, an error or E-stop status, a refused or
out-of-order reply, the client sends the stop sequence if the motion link is still up, closes the
links, raises :class:`~finepose.errors.RobotDeviceError` and refuses every further motion command
until :meth:`SimpleMessageRobot.reset` (it never reconnects on its own).
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, JointLimitError, RobotDeviceError, SafetyError, ShapeError, UnreachableError
from ..geometry import as_transform
from .protocol import finite_joints
from .kinematics import OPWArm, inverse_nearest
from .presets import preset

__all__ = [
    "BYTE_ORDER",
    "COMM_REQUEST",
    "COMM_REPLY",
    "COMM_TOPIC",
    "MSG_JOINT_FEEDBACK",
    "MSG_JOINT_POSITION",
    "MSG_JOINT_TRAJ_PT",
    "MSG_STATUS",
    "REPLY_FAILURE",
    "REPLY_SUCCESS",
    "SEQ_STOP",
    "Message",
    "ProtocolError",
    "RobotStatus",
    "SimpleMessageRobot",
    "decode_body",
    "encode_joint_position",
    "encode_message",
    "encode_status",
    "encode_traj_pt",
    "read_message",
]

BYTE_ORDER = "<"  # little-endian, as the VAL3 driver's "-4l" / "4.0l" formats
MSG_PING, MSG_JOINT_POSITION, MSG_JOINT_TRAJ_PT, MSG_STATUS, MSG_JOINT_FEEDBACK = 1, 10, 11, 13, 15
COMM_TOPIC, COMM_REQUEST, COMM_REPLY = 1, 2, 3
REPLY_INVALID, REPLY_SUCCESS, REPLY_FAILURE = 0, 1, 2
SEQ_STOP = -4  # industrial::joint_traj_pt::SpecialSeqValues::STOP_TRAJECTORY
N_JOINTS_WIRE = 10  # industrial::joint_data::JointData::MAX_NUM_JOINTS

HEADER_BYTES = 12
_BODY_BYTES = {MSG_PING: 0, MSG_JOINT_POSITION: 44, MSG_JOINT_TRAJ_PT: 52, MSG_STATUS: 28, MSG_JOINT_FEEDBACK: 132}
MAX_BODY_BYTES = 4096  # sanity bound on a length prefix; the largest standard message is 148 B

_I = struct.Struct(BYTE_ORDER + "i")
_HDR = struct.Struct(BYTE_ORDER + "4i")  # length, msg_type, comm_type, reply_code
_TRAJ = struct.Struct(BYTE_ORDER + "i10fff")
_JPOS = struct.Struct(BYTE_ORDER + "i10f")
_STATUS = struct.Struct(BYTE_ORDER + "7i")
_FBK = struct.Struct(BYTE_ORDER + "iif30f")


class ProtocolError(RobotDeviceError):
    """The peer sent bytes that are not a valid simple_message (garbage, truncated, unexpected type)."""


@dataclass(frozen=True)
class Message:
    """One simple_message: header fields and the raw body."""

    msg_type: int
    comm_type: int
    reply_code: int
    body: bytes

    def to_bytes(self) -> bytes:
        return encode_message(self.msg_type, self.comm_type, self.reply_code, self.body)


@dataclass(frozen=True)
class RobotStatus:
    """A STATUS message (industrial::robot_status::RobotStatus; tri-states -1 unknown, 0 false, 1 true)."""

    drives_powered: int = 1
    e_stopped: int = 0
    error_code: int = 0
    in_error: int = 0
    in_motion: int = 0
    mode: int = 2
    motion_possible: int = 1

    def problem(self) -> str | None:
        """What forbids motion, in words, or ``None``."""
        if self.e_stopped == 1:
            return "the controller reports an emergency stop (E-stop pressed or safety chain open)"
        if self.in_error == 1:
            return f"the controller reports an error (error code {self.error_code})"
        if self.drives_powered == 0:
            return "the controller reports the drives are not powered (arm power off)"
        if self.motion_possible == 0:
            return "the controller reports motion is not possible (drives, mode or driver tasks)"
        return None


# ---------------------------------------------------------------------------------------- encoding
def encode_message(msg_type: int, comm_type: int, reply_code: int, body: bytes = b"") -> bytes:
    """Prefix + header + body, little-endian."""
    return _HDR.pack(HEADER_BYTES + len(body), int(msg_type), int(comm_type), int(reply_code)) + bytes(body)


def _joints10(q) -> list[float]:
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.size > N_JOINTS_WIRE:
        raise ShapeError(f"joints: at most {N_JOINTS_WIRE} values fit a simple_message, got {q.size}")
    out = np.zeros(N_JOINTS_WIRE)
    out[: q.size] = q
    return out.tolist()


def encode_traj_pt(seq: int, q, velocity: float, duration: float = 0.0, *, comm_type: int = COMM_REQUEST,
                   reply_code: int = REPLY_INVALID) -> bytes:
    """A JOINT_TRAJ_PT message (joints in rad, velocity as a fraction of the maximum joint speed)."""
    return encode_message(MSG_JOINT_TRAJ_PT, comm_type, reply_code,
                          _TRAJ.pack(int(seq), *_joints10(q), float(velocity), float(duration)))


def encode_joint_position(seq: int, q) -> bytes:
    """A JOINT_POSITION topic message (what the VAL3 driver streams on the state port)."""
    return encode_message(MSG_JOINT_POSITION, COMM_TOPIC, REPLY_INVALID, _JPOS.pack(int(seq), *_joints10(q)))


def encode_status(status: RobotStatus) -> bytes:
    """A STATUS topic message."""
    s = status
    return encode_message(MSG_STATUS, COMM_TOPIC, REPLY_INVALID,
                          _STATUS.pack(s.drives_powered, s.e_stopped, s.error_code, s.in_error, s.in_motion, s.mode,
                                       s.motion_possible))


def decode_body(msg: Message) -> dict:
    """Decode the body of a standard message into a dict (raises :class:`ProtocolError` on a size mismatch)."""
    want = _BODY_BYTES.get(msg.msg_type)
    if want is None:
        raise ProtocolError(f"unsupported simple_message type {msg.msg_type}")
    if len(msg.body) != want:
        raise ProtocolError(f"message type {msg.msg_type} has a {len(msg.body)}-byte body, expected {want}")
    if msg.msg_type == MSG_JOINT_TRAJ_PT:
        v = _TRAJ.unpack(msg.body)
        return {"sequence": v[0], "joints": np.array(v[1:11]), "velocity": v[11], "duration": v[12]}
    if msg.msg_type == MSG_JOINT_POSITION:
        v = _JPOS.unpack(msg.body)
        return {"sequence": v[0], "joints": np.array(v[1:11])}
    if msg.msg_type == MSG_STATUS:
        return {"status": RobotStatus(*_STATUS.unpack(msg.body))}
    if msg.msg_type == MSG_JOINT_FEEDBACK:
        v = _FBK.unpack(msg.body)
        return {"robot_id": v[0], "valid_fields": v[1], "time": v[2], "joints": np.array(v[3:13]),
                "velocities": np.array(v[13:23]), "accelerations": np.array(v[23:33])}
    return {}


def _recv_exact(sock: socket.socket, n: int, what: str) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        try:
            chunk = sock.recv(n - len(buf))
        except socket.timeout:
            if buf:
                raise ProtocolError(f"truncated {what}: {len(buf)} of {n} bytes arrived before the timeout") from None
            raise
        if not chunk:
            if buf:
                raise ProtocolError(f"truncated {what}: the connection closed after {len(buf)} of {n} bytes")
            raise ConnectionResetError("the controller closed the connection")
        buf += chunk
    return bytes(buf)


def read_message(sock: socket.socket, *, allowed_types=None) -> Message:
    """Read one framed message from ``sock`` (blocking up to the socket's timeout).

    Raises
    ------
    ProtocolError
        A length prefix out of range, an unknown comm type or message type, a body whose size
        does not match its type, or a message cut short.
    socket.timeout
        Nothing arrived in time (no partial message).
    ConnectionError
        The peer closed the connection between messages.
    """
    head = _recv_exact(sock, 16, "message header")
    length, mtype, ctype, rcode = _HDR.unpack(head)
    if not HEADER_BYTES <= length <= HEADER_BYTES + MAX_BODY_BYTES:
        raise ProtocolError(f"garbage on the link: length prefix {length} (valid {HEADER_BYTES}-"
                            f"{HEADER_BYTES + MAX_BODY_BYTES})")
    if ctype not in (COMM_TOPIC, COMM_REQUEST, COMM_REPLY):
        raise ProtocolError(f"garbage on the link: comm type {ctype} (valid 1-3)")
    if rcode not in (REPLY_INVALID, REPLY_SUCCESS, REPLY_FAILURE):
        raise ProtocolError(f"garbage on the link: reply code {rcode} (valid 0-2)")
    if allowed_types is not None and mtype not in allowed_types:
        raise ProtocolError(f"unexpected message type {mtype} on this connection (expected one of "
                            f"{sorted(allowed_types)})")
    try:
        body = _recv_exact(sock, length - HEADER_BYTES, f"message body (type {mtype})")
    except socket.timeout:  # the header came, the body did not: the stream is out of step from here
        raise ProtocolError(f"truncated message body (type {mtype}): the header arrived, the body did not "
                            "before the timeout") from None
    want = _BODY_BYTES.get(mtype)
    if want is not None and len(body) != want:
        raise ProtocolError(f"message type {mtype} has a {len(body)}-byte body, expected {want}")
    return Message(mtype, ctype, rcode, body)


# ---------------------------------------------------------------------------------------- client
class SimpleMessageRobot:
    """The :class:`~finepose.robot.protocol.Robot` protocol over simple_message (Stäubli VAL3 driver).

    Parameters
    ----------
    host : str
        Controller address (IPv4/IPv6 literal or host name).
    arm : OPWArm or str
        The nominal model (default ``"tx2-60l"``): IK for ``move_pose``, the joint limits.
    motion_port, state_port : int
        The driver's two TCP servers (11000 and 11002 by default).
    connect_timeout_s : float
        Bound on each TCP connect and on the first state message after it.
    reply_timeout_s : float
        Bound on the ACK of a trajectory point.
    feedback_timeout_s : float
        Longest accepted gap in the state stream while waiting, and the oldest feedback
        accepted by :meth:`joints`.
    move_timeout_s : float
        Bound on one move from ACK to still.
    joint_margin_rad : float
        Commands must lie this far inside the arm's joint limits.
    max_joint_step_rad : float
        Largest change of any joint in one move.
    speed_fraction : float
        Velocity sent with each point (fraction of the maximum joint speed, 0-1).
    max_speed_fraction : float
        Ceiling on ``speed_fraction``.
    settle_tolerance_rad : float
        Feedback must be this close to the command (float32 on the wire resolves ~2e-7 rad at π).
    connect : bool
        Connect now (default) or on :meth:`connect`.
    """

    def __init__(
        self,
        host: str,
        *,
        arm: OPWArm | str = "tx2-60l",
        motion_port: int = 11000,
        state_port: int = 11002,
        connect_timeout_s: float = 3.0,
        reply_timeout_s: float = 2.0,
        feedback_timeout_s: float = 1.0,
        move_timeout_s: float = 60.0,
        joint_margin_rad: float = float(np.radians(0.5)),
        max_joint_step_rad: float = float(np.radians(120.0)),
        speed_fraction: float = 0.05,
        max_speed_fraction: float = 0.25,
        settle_tolerance_rad: float = 2e-6,
        connect: bool = True,
    ):
        self._arm = preset(arm) if isinstance(arm, str) else arm
        if not isinstance(self._arm, OPWArm):
            raise InputError(f"arm: expected an OPWArm or a preset name, got {type(arm).__name__}")
        self.host = str(host)
        self.motion_port = _port(motion_port, "motion_port")
        self.state_port = _port(state_port, "state_port")
        for name, v in (("connect_timeout_s", connect_timeout_s), ("reply_timeout_s", reply_timeout_s),
                        ("feedback_timeout_s", feedback_timeout_s), ("move_timeout_s", move_timeout_s),
                        ("max_joint_step_rad", max_joint_step_rad), ("settle_tolerance_rad", settle_tolerance_rad)):
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name}: expected a positive number, got {v!r}")
        if not (np.isfinite(joint_margin_rad) and joint_margin_rad >= 0):
            raise InputError(f"joint_margin_rad: expected a non-negative angle, got {joint_margin_rad!r}")
        if not (0 < max_speed_fraction <= 1):
            raise InputError(f"max_speed_fraction: expected a fraction in (0, 1], got {max_speed_fraction!r}")
        if not (0 < speed_fraction <= max_speed_fraction):
            raise InputError(f"speed_fraction {speed_fraction!r} must lie in (0, max_speed_fraction="
                             f"{max_speed_fraction}]")
        self.connect_timeout_s = float(connect_timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.feedback_timeout_s = float(feedback_timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.joint_margin_rad = float(joint_margin_rad)
        self.max_joint_step_rad = float(max_joint_step_rad)
        self.speed_fraction = float(speed_fraction)
        self.max_speed_fraction = float(max_speed_fraction)
        self.settle_tolerance_rad = float(settle_tolerance_rad)

        self._motion: socket.socket | None = None
        self._state: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._cv = threading.Condition()
        self._q_fb: np.ndarray | None = None  # latest joint feedback (6,), rad
        self._t_fb = 0.0  # its arrival (time.monotonic)
        self._n_fb = 0  # feedback messages received
        self._status: RobotStatus | None = None
        self._t_status = 0.0
        self._n_status = 0
        self._q_at_status: np.ndarray | None = None  # the feedback that preceded the latest STATUS
        self._link_error: str | None = None  # set by the reader thread
        self._fault: str | None = None  # set when motion is refused until reset()
        self._seq = 0
        self._closing = False
        self.n_moves = 0
        self.last_move_s = 0.0
        if connect:
            self.connect()

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Open both connections and wait for the first joint feedback and status (bounded)."""
        self._close_sockets()
        self._closing = False
        with self._cv:
            self._q_fb, self._status, self._link_error, self._q_at_status = None, None, None, None
            self._n_fb = self._n_status = 0
        deadline = time.monotonic() + self.connect_timeout_s  # one bound for both connects and the first state
        where = f"{self.host}:{self.state_port}"
        try:
            self._state = self._open(self.state_port, deadline)
            where = f"{self.host}:{self.motion_port}"
            self._motion = self._open(self.motion_port, deadline)
        except (OSError, socket.timeout) as exc:
            self._close_sockets()
            raise RobotDeviceError(f"cannot connect to the robot controller at {where}: {_os_reason(exc)} "
                                   f"(is the VAL3 ros_server running and the address right?)") from None
        self._state.settimeout(min(0.2, self.feedback_timeout_s))
        self._reader = threading.Thread(target=self._read_state, name="simple_message-state", daemon=True)
        self._reader.start()
        with self._cv:
            while (self._q_fb is None or self._status is None) and self._link_error is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            err = self._link_error
            got_q, got_s = self._q_fb is not None, self._status is not None
        if err or not (got_q and got_s):
            self._close_sockets()
            what = err or (f"no {'joint feedback' if not got_q else 'STATUS message'} on "
                           f"{self.host}:{self.state_port} within {self.connect_timeout_s:g} s")
            raise RobotDeviceError(f"robot controller at {self.host}: {what}")
        self._fault = None

    def _open(self, port: int, deadline: float) -> socket.socket:
        left = deadline - time.monotonic()
        if left <= 0:
            raise socket.timeout("timed out")
        s = socket.create_connection((self.host, port), timeout=left)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return s

    def close(self) -> None:
        """Close both connections (no motion command is sent)."""
        self._close_sockets()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _close_sockets(self) -> None:
        self._closing = True
        for s in (self._motion, self._state):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        self._motion = self._state = None
        r, self._reader = self._reader, None
        if r is not None and r is not threading.current_thread():
            r.join(timeout=2.0)

    def reset(self) -> None:
        """Clear a fault: reconnect both links and accept motion again (the only way after a fault)."""
        self.connect()

    @property
    def fault(self) -> str | None:
        """Why motion is refused (``None`` when the client is ready)."""
        return self._fault

    @property
    def connected(self) -> bool:
        return self._motion is not None and self._state is not None and self._fault is None

    def _read_state(self) -> None:
        sock = self._state
        allowed = {MSG_JOINT_POSITION, MSG_STATUS, MSG_JOINT_FEEDBACK, MSG_PING}
        while not self._closing and sock is not None:
            try:
                msg = read_message(sock, allowed_types=allowed)
                data = decode_body(msg)
            except socket.timeout:
                continue
            except ProtocolError as exc:
                self._set_link_error(f"state link {self.host}:{self.state_port}: {exc}")
                return
            except OSError as exc:
                if not self._closing:
                    self._set_link_error(f"state link {self.host}:{self.state_port} lost: {_os_reason(exc)}")
                return
            now = time.monotonic()
            with self._cv:
                if msg.msg_type in (MSG_JOINT_POSITION, MSG_JOINT_FEEDBACK):
                    if msg.msg_type == MSG_JOINT_FEEDBACK and not data["valid_fields"] & 0x02:
                        continue
                    q = data["joints"][:6]
                    if not np.all(np.isfinite(q)):
                        self._link_error = (f"state link {self.host}:{self.state_port}: joint feedback "
                                            f"contains NaN or infinite values")
                        self._cv.notify_all()
                        return
                    self._q_fb, self._t_fb = q, now
                    self._n_fb += 1
                elif msg.msg_type == MSG_STATUS:
                    self._status, self._t_status = data["status"], now
                    self._q_at_status = self._q_fb
                    self._n_status += 1
                self._cv.notify_all()

    def _set_link_error(self, why: str) -> None:
        with self._cv:
            if self._link_error is None:
                self._link_error = why
            self._cv.notify_all()

    # ------------------------------------------------------------------ Robot protocol
    @property
    def arm(self) -> OPWArm:
        return self._arm

    def joints(self) -> np.ndarray:
        """Latest joint feedback ``(6,)`` rad (raises if the stream is stale or the link faulted)."""
        with self._cv:
            err, q, age = self._link_error, self._q_fb, time.monotonic() - self._t_fb
        if self._fault:
            raise RobotDeviceError(f"robot link faulted ({self._fault}); call reset() to reconnect")
        if err:
            self._on_fault(err)
        if q is None or age > self.feedback_timeout_s:
            self._on_fault(f"no joint feedback for {age:.2f} s (limit {self.feedback_timeout_s:g} s)")
        return q.astype(np.float64)

    def status(self) -> RobotStatus:
        """Latest STATUS message."""
        with self._cv:
            s, err = self._status, self._link_error
        if err:
            self._on_fault(err)
        if s is None:
            raise RobotDeviceError("no STATUS message received yet")
        return s

    def pose(self) -> np.ndarray:
        return self._arm.forward(self.joints())

    def move_pose(self, T_base_flange, *, near=None) -> np.ndarray:
        T = np.asarray(T_base_flange, dtype=np.float64)
        if T.shape != (4, 4):
            raise ShapeError(f"T_base_flange: expected one pose with shape (4, 4), got array with shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise SafetyError("T_base_flange contains NaN or infinite values; refusing to move")
        T = as_transform(T, "T_base_flange")
        ref = self.joints() if near is None else self._finite(near, "near")
        q = inverse_nearest(self._arm, T, ref)
        if np.any(np.isnan(q)):
            p = T[:3, 3] * 1e3
            raise UnreachableError(f"pose at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm has no inverse-kinematics "
                                   f"branch of {self._arm.name} within the joint limits")
        return self.move_joints(q)

    def move_joints(self, q) -> np.ndarray:
        """Send one joint move and wait until the arm is still; returns the joints sent (float32 on the wire).

        Raises
        ------
        SafetyError, JointLimitError
            The command is unsafe; nothing was sent.
        RobotDeviceError
            The link or the controller failed (the stop sequence was sent where possible);
            motion is refused until :meth:`reset`.
        """
        if self._fault:
            raise RobotDeviceError(f"refusing motion: the robot link faulted earlier ({self._fault}); "
                                   "check the controller, then call reset()")
        q = self._finite(q, "q")
        lo, hi = self._arm.limits[:, 0] + self.joint_margin_rad, self._arm.limits[:, 1] - self.joint_margin_rad
        bad = np.nonzero((q < lo) | (q > hi))[0]
        if bad.size:
            j = int(bad[0])
            raise JointLimitError(
                f"J{j + 1} = {np.degrees(q[j]):.3f} deg is outside the limits "
                f"[{np.degrees(lo[j]):.3f}, {np.degrees(hi[j]):.3f}] deg (arm limits minus a "
                f"{np.degrees(self.joint_margin_rad):.2f} deg margin); refusing to move")
        q_now = self.joints()
        dq = np.abs(q - q_now)
        j = int(np.argmax(dq))
        if dq[j] > self.max_joint_step_rad:
            raise SafetyError(f"joint step of J{j + 1} is {np.degrees(dq[j]):.3f} deg, beyond the bound "
                              f"{np.degrees(self.max_joint_step_rad):.3f} deg; refusing to move")
        why = self.status().problem()
        if why:
            self._on_fault(why)
        q_wire = np.asarray(q, dtype=np.float32).astype(np.float64)
        t0 = time.monotonic()
        self._seq += 1
        seq = self._seq
        with self._cv:
            n_status0 = self._n_status
        try:
            self._motion.sendall(encode_traj_pt(seq, q_wire, self.speed_fraction, 0.0))
        except OSError as exc:
            self._on_fault(f"motion link {self.host}:{self.motion_port} lost while sending: {_os_reason(exc)}",
                           link_up=False)
            raise AssertionError("unreachable") from exc
        self._await_ack(seq)
        self._await_still(q_wire, n_status0, t0)
        self.n_moves += 1
        self.last_move_s = time.monotonic() - t0
        return q_wire

    # ------------------------------------------------------------------ motion helpers
    def _await_ack(self, seq: int) -> None:
        sock = self._motion
        sock.settimeout(self.reply_timeout_s)
        try:
            msg = read_message(sock, allowed_types={MSG_JOINT_TRAJ_PT})
            data = decode_body(msg)
        except socket.timeout:
            self._on_fault(f"no reply to trajectory point {seq} within {self.reply_timeout_s:g} s")
        except ProtocolError as exc:
            self._on_fault(f"motion link {self.host}:{self.motion_port}: {exc}", link_up=False)
        except OSError as exc:
            self._on_fault(f"motion link {self.host}:{self.motion_port} lost: {_os_reason(exc)}", link_up=False)
        if msg.comm_type != COMM_REPLY:
            self._on_fault(f"expected a SERVICE_REPLY to point {seq}, got comm type {msg.comm_type}")
        if data["sequence"] != seq:
            self._on_fault(f"out-of-order reply: sent trajectory point {seq}, the controller answered "
                           f"{data['sequence']}")
        if msg.reply_code != REPLY_SUCCESS:
            self._on_fault(f"the controller refused trajectory point {seq} (reply code {msg.reply_code}: outside "
                           "its software joint limits, zero velocity or undecodable)")

    def _await_still(self, q_wire: np.ndarray, n_status0: int, t0: float) -> None:
        """Wait for a STATUS after the ACK with in_motion == 0 whose preceding feedback is at the target."""
        deadline = t0 + self.move_timeout_s
        with self._cv:
            while True:
                now = time.monotonic()
                err = self._link_error
                st = self._status
                if err is None:
                    gap = now - max(self._t_fb, t0)
                    if gap > self.feedback_timeout_s:
                        err = f"joint feedback stopped for {gap:.2f} s during a move (limit {self.feedback_timeout_s:g} s)"
                    elif self._n_status > n_status0 and st is not None and st.problem():
                        err = st.problem()
                    elif now > deadline:
                        err = f"the move did not finish within {self.move_timeout_s:g} s"
                if err is not None:
                    break
                if (self._n_status > n_status0 and st.in_motion == 0 and self._q_at_status is not None
                        and np.max(np.abs(self._q_at_status - q_wire)) <= self.settle_tolerance_rad):
                    return
                self._cv.wait(min(0.05, self.feedback_timeout_s / 4))
        self._on_fault(err)

    def _send_stop(self, *, read_ack: bool = True) -> str:
        """Send STOP_TRAJECTORY on the motion link: "acknowledged", "sent" or "failed"."""
        sock = self._motion
        if sock is None:
            return "failed"
        try:
            sock.sendall(encode_traj_pt(SEQ_STOP, np.zeros(6), 0.0, 0.0))
        except OSError:
            return "failed"
        if not read_ack:
            return "sent"
        try:
            sock.settimeout(min(self.reply_timeout_s, 1.0))
            msg = read_message(sock, allowed_types={MSG_JOINT_TRAJ_PT})
            ok = decode_body(msg)["sequence"] == SEQ_STOP and msg.reply_code == REPLY_SUCCESS
            return "acknowledged" if ok else "sent"
        except (OSError, RobotDeviceError):
            return "sent"

    def _still_moving(self, settle_s: float = 0.1, window_s: float = 0.2) -> bool | None:
        """After a stop: does the feedback still change between ``settle_s`` and ``settle_s + window_s``?

        ``None`` when there is no live feedback to tell.
        """
        def sample():
            with self._cv:
                if self._link_error or self._q_fb is None:
                    return None, 0
                return self._q_fb.copy(), self._n_fb

        time.sleep(settle_s)
        q1, n1 = sample()
        time.sleep(window_s)
        q2, n2 = sample()
        if q1 is None or q2 is None or n2 == n1:
            return None
        return bool(np.max(np.abs(q2 - q1)) > self.settle_tolerance_rad)

    def _on_fault(self, why: str, *, link_up: bool = True):
        """Stop (the stop sequence whenever the motion link takes it), close, remember the fault, raise."""
        stop = ""
        if self._motion is not None:
            sent = self._send_stop(read_ack=link_up)
            moving = self._still_moving() if sent != "failed" else None
            if sent == "failed":
                stop = "; the stop sequence could not be sent (the controller stops on link loss)"
            elif moving:
                stop = "; STOP sent but the arm is still moving: use the emergency stop"
            else:
                stop = "; stop sequence sent" + ("" if sent == "acknowledged" else " (not acknowledged)")
        self._fault = why
        self._close_sockets()
        raise RobotDeviceError(f"robot {self.host}: {why}{stop}; motion refused until reset()")

    _finite = staticmethod(finite_joints)


def _port(p, name: str) -> int:
    if isinstance(p, bool) or not isinstance(p, (int, np.integer)) or not 0 < int(p) < 65536:
        raise InputError(f"{name}: expected a TCP port 1-65535, got {p!r}")
    return int(p)


def _os_reason(exc: BaseException) -> str:
    if isinstance(exc, socket.timeout):
        return "timed out"
    return getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
