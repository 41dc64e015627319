"""A controller simulator that speaks the Stäubli VAL3 driver's simple_message protocol over TCP.

It stands in for the ``staubli_val3_driver`` ``ros_server`` on a CS9 so the whole stack runs over
real sockets on one machine (``finepose robot serve-sim``). Behind the sockets is a
:class:`~finepose.robot.SimulatedRobot` (the twin's arm with its error model), so the true flange
pose follows what the controller executes. What it copies from the VAL3 driver
(``ros_server/*.pgx``; see :mod:`finepose.robot.simple_message`):

* a motion server (JOINT_TRAJ_PT in, SERVICE_REPLY with the same sequence out, reply 1 if the
  point went into the buffer, 2 if it is outside the joint limits, has velocity <= 0 or cannot be
  decoded) and a state server (JOINT_POSITION every ``state_period_s``, STATUS every
  ``status_every``-th message);
* sequence -4 stops at once and clears the buffer; losing either connection stops motion;
* one buffered joint move at a time, at ``velocity`` × the maximum joint speeds.

Where it differs: a move's duration is a simple model (every joint at the commanded fraction
of its maximum speed with a ramp, the slowest joint sets the time, plus a settle time), scaled by
``time_scale`` for tests; and it also sends a JOINT_POSITION + STATUS pair as soon as a move ends
(the real driver only streams periodically, which adds up to one STATUS period, 20 ms at its rate,
to each "wait until still").

Fault switches (:meth:`ControllerSimulator.inject`) act on the next move, once it has run the
fraction ``at`` of its duration: ``"drop"`` (close both connections mid-move), ``"delay_feedback"``
(send no state for ``seconds``), ``"garbage"`` and ``"truncated"`` (on the ``"state"`` or
``"motion"`` channel), ``"error"`` (STATUS in_error with ``code``), ``"estop"``, ``"ignore_stop"``
(acknowledge stop requests without stopping) and ``"out_of_order"`` (reply with the wrong sequence).
Every message received is in :attr:`ControllerSimulator.log`.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import FineposeError, InputError
from .simple_message import (
    COMM_REPLY,
    COMM_REQUEST,
    MSG_JOINT_TRAJ_PT,
    REPLY_FAILURE,
    REPLY_SUCCESS,
    SEQ_STOP,
    ProtocolError,
    RobotStatus,
    decode_body,
    encode_joint_position,
    encode_status,
    encode_traj_pt,
    read_message,
)

__all__ = ["ControllerSimulator", "FAULTS", "LogEntry", "TX2_60L_MAX_JOINT_SPEED_RAD_S"]

FAULTS = ("drop", "delay_feedback", "garbage", "truncated", "error", "estop", "ignore_stop", "out_of_order")

# Assumed maximum joint speeds (deg/s) of a TX2-60L class arm, of the order Stäubli publishes for
# the TX2-60 family; only the move-duration model uses them. Set your arm's values.
TX2_60L_MAX_JOINT_SPEED_RAD_S = tuple(float(np.radians(v)) for v in (435.0, 410.0, 540.0, 995.0, 1065.0, 1445.0))


@dataclass(frozen=True)
class LogEntry:
    """One event on the simulator's motion link: a message received or a connection event.

    ``t`` is ``time.monotonic()``; for JOINT_TRAJ_PT ``seq``, ``joints`` (6,) rad and ``velocity``
    are filled in; ``event`` is ``"message"``, ``"garbage"``, ``"connect"``, ``"disconnect"``,
    ``"fault"`` or ``"move_end"``.
    """

    t: float
    channel: str
    event: str
    msg_type: int | None = None
    comm_type: int | None = None
    seq: int | None = None
    joints: tuple | None = None
    velocity: float | None = None
    note: str = ""


@dataclass
class _Move:
    number: int  # motion commands received up to and including this one
    seq: int
    q_from: np.ndarray
    q_to: np.ndarray
    t_start: float
    t_end: float


@dataclass
class _Fault:
    kind: str
    at: float = 0.5
    seconds: float = 2.0
    channel: str = "state"
    code: int = 1
    on_move: int = 0  # act only from the on_move-th motion command on (0: the next move)
    armed: bool = True
    params: dict = field(default_factory=dict)


class ControllerSimulator:
    """A TCP server pair speaking the VAL3 driver's simple_message, backed by a SimulatedRobot.

    Parameters
    ----------
    robot : SimulatedRobot
        The arm (its ``move_joints`` is called when a move ends or is stopped).
    host : str
        Address to bind (default loopback).
    motion_port, state_port : int
        0 picks free ports (see :attr:`motion_port` / :attr:`state_port` after :meth:`start`).
    time_scale : float
        Multiplies every move's modelled duration (1 = real time, 0 = instantaneous).
    state_period_s : float
        Period of the JOINT_POSITION stream.
    status_every : int
        A STATUS after every this many JOINT_POSITION messages (the driver's 5).
    stream_delay_s : float
        Delay between a state connection and the first message (the driver waits 1 s).
    max_joint_speed_rad_s : (6,) float
        Maximum joint speeds of the duration model.
    ramp_s, settle_s : float
        Acceleration ramp and settle time added to every move, s (before scaling).
    """

    def __init__(self, robot, *, host: str = "127.0.0.1", motion_port: int = 0, state_port: int = 0,
                 time_scale: float = 1.0, state_period_s: float = 0.01, status_every: int = 5,
                 stream_delay_s: float = 0.0, max_joint_speed_rad_s=TX2_60L_MAX_JOINT_SPEED_RAD_S,
                 ramp_s: float = 0.2, settle_s: float = 0.05):
        if not hasattr(robot, "move_joints") or not hasattr(robot, "arm"):
            raise InputError(f"robot: expected a SimulatedRobot, got {type(robot).__name__}")
        for name, v in (("time_scale", time_scale), ("stream_delay_s", stream_delay_s), ("ramp_s", ramp_s),
                        ("settle_s", settle_s)):
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name}: expected a non-negative number, got {v!r}")
        if not (np.isfinite(state_period_s) and state_period_s > 0) or int(status_every) < 1:
            raise InputError("state_period_s must be positive and status_every >= 1")
        vmax = np.asarray(max_joint_speed_rad_s, dtype=float)
        if vmax.shape != (6,) or np.any(~(vmax > 0)):
            raise InputError("max_joint_speed_rad_s: expected 6 positive speeds in rad/s")
        self.robot = robot
        self.host = host
        self._ports_wanted = (int(motion_port), int(state_port))
        self.time_scale = float(time_scale)
        self.state_period_s = float(state_period_s)
        self.status_every = int(status_every)
        self.stream_delay_s = float(stream_delay_s)
        self.vmax = vmax
        self.ramp_s, self.settle_s = float(ramp_s), float(settle_s)

        self.log: list[LogEntry] = []
        self._cv = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._servers: list[socket.socket] = []
        self._motion_client: socket.socket | None = None
        self._state_client: socket.socket | None = None
        self._state_ready_at = 0.0
        self._running = False
        self._move: _Move | None = None
        self._queue: list[tuple[int, int, np.ndarray, float]] = []
        self._q = np.asarray(robot.joints(), dtype=float)
        self._estop = False
        self._in_error = 0
        self._error_code = 0
        self._faults: list[_Fault] = []
        self._mute_until = 0.0
        self._push_now = False
        self._jseq = 0
        # State messages go out in the order they were built (under _cv, by the control loop or the
        # motion thread): built into this outbox, sent by whoever flushes it first (_flush_state).
        self._outbox: list[tuple[socket.socket, bytes]] = []
        self._outbox_lock = threading.Lock()  # a leaf lock: nothing else is taken while holding it
        self._n_cmds = 0  # motion commands received (sequence >= 0)
        self._send_lock = threading.Lock()  # one writer at a time on the state socket
        self.motion_port = self.state_port = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "ControllerSimulator":
        """Bind both servers and start the threads; returns ``self``."""
        self._running = True
        ports = []
        for p in self._ports_wanted:
            srv = socket.socket(socket.AF_INET6 if ":" in self.host else socket.AF_INET, socket.SOCK_STREAM)
            srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            srv.bind((self.host, p))
            srv.listen(1)
            srv.settimeout(0.1)
            self._servers.append(srv)
            ports.append(srv.getsockname()[1])
        self.motion_port, self.state_port = ports
        for target, name in ((self._accept_motion, "sim-motion-accept"), (self._accept_state, "sim-state-accept"),
                             (self._control_loop, "sim-controller")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        """Stop the threads and close every socket."""
        with self._cv:
            self._running = False
            self._cv.notify_all()
        self._drop_clients("simulator shut down")
        for s in self._servers:
            s.close()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        self._servers.clear()

    def __enter__(self):
        return self.start() if not self._running else self

    def __exit__(self, *exc):
        self.stop()

    def serve_forever(self) -> None:
        """Block until interrupted (the CLI's ``serve-sim``)."""
        try:
            while self._running:
                time.sleep(0.2)
        finally:
            self.stop()

    # ------------------------------------------------------------------ faults and inspection
    def inject(self, kind: str, *, at: float = 0.5, seconds: float = 2.0, channel: str = "state", code: int = 1,
               on_move: int = 0) -> None:
        """Arm a fault for the next move (see the module docstring); with ``on_move`` = N > 0, for the
        first move from the N-th motion command received since the simulator started (1-based; see
        :attr:`n_motion_commands`), so a test can place it in the middle of a run."""
        if kind not in FAULTS:
            raise InputError(f"Unknown fault {kind!r}. Choose from: " + ", ".join(repr(f) for f in FAULTS))
        if channel not in ("state", "motion"):
            raise InputError(f"Unknown channel {channel!r}. Choose from: 'state', 'motion'")
        if not 0 <= at <= 1:
            raise InputError(f"at: expected a fraction of the move in [0, 1], got {at}")
        if isinstance(on_move, bool) or not isinstance(on_move, (int, np.integer)) or on_move < 0:
            raise InputError(f"on_move: expected a motion command number >= 0, got {on_move!r}")
        with self._cv:
            self._faults.append(_Fault(kind, float(at), float(seconds), channel, int(code), int(on_move)))

    @property
    def n_motion_commands(self) -> int:
        """Motion commands (JOINT_TRAJ_PT with a sequence >= 0) received since the simulator started."""
        return self._n_cmds

    def clear_faults(self) -> None:
        """Disarm every fault and clear the E-stop and error state (the operator's reset)."""
        with self._cv:
            self._faults.clear()
            self._estop, self._in_error, self._error_code = False, 0, 0
            self._mute_until = 0.0

    def motion_commands(self) -> list[LogEntry]:
        """Every JOINT_TRAJ_PT received with a non-negative sequence (a motion command)."""
        return [e for e in list(self.log) if e.event == "message" and e.msg_type == MSG_JOINT_TRAJ_PT
                and e.seq is not None and e.seq >= 0]

    def stop_requests(self) -> list[LogEntry]:
        return [e for e in list(self.log) if e.event == "message" and e.seq == SEQ_STOP]

    @property
    def in_motion(self) -> bool:
        with self._cv:
            return self._move is not None

    def joints(self) -> np.ndarray:
        with self._cv:
            return self._joints_at(time.monotonic())

    def status(self) -> RobotStatus:
        with self._cv:
            return self._status()

    def _status(self) -> RobotStatus:
        moving = self._move is not None
        ok = not self._estop and not self._in_error
        return RobotStatus(drives_powered=0 if self._estop else 1, e_stopped=1 if self._estop else 0,
                           error_code=self._error_code, in_error=self._in_error, in_motion=1 if moving else 0,
                           mode=2, motion_possible=1 if ok else 0)

    def _log(self, **kw) -> None:
        self.log.append(LogEntry(t=time.monotonic(), **kw))

    def _due(self, f: _Fault, number: int) -> bool:
        return f.armed and number >= f.on_move

    def _take_fault(self, kind: str, channel: str | None = None):
        for f in self._faults:
            if f.kind == kind and self._due(f, self._n_cmds) and (channel is None or f.channel == channel):
                return f
        return None

    # ------------------------------------------------------------------ motion model
    def duration_s(self, q_from, q_to, velocity: float) -> float:
        """Modelled duration of a joint move at ``velocity`` (fraction of the maximum speed), s."""
        v = max(float(velocity), 1e-6) * self.vmax
        dq = np.abs(np.asarray(q_to) - np.asarray(q_from))
        t = float(np.max(dq / v))
        return (t + (self.ramp_s if t > 0 else 0.0) + self.settle_s) * self.time_scale

    def _joints_at(self, now: float) -> np.ndarray:
        m = self._move
        if m is None:
            return self._q.copy()
        span = max(m.t_end - m.t_start, 1e-12)
        f = min(max((now - m.t_start) / span, 0.0), 1.0)
        s = 0.5 - 0.5 * np.cos(np.pi * f)  # smooth start and stop
        return m.q_from + s * (m.q_to - m.q_from)

    def _begin_next(self, now: float) -> None:
        if self._move is not None or not self._queue:
            return
        number, seq, q_to, vel = self._queue.pop(0)
        q_from = self._q.copy()
        self._move = _Move(number, seq, q_from, q_to, now, now + self.duration_s(q_from, q_to, vel))

    def _finish(self, q: np.ndarray, note: str) -> None:
        """The arm comes to rest at ``q`` (target or where it was stopped)."""
        self._move = None
        try:
            self._q = np.asarray(self.robot.move_joints(q), dtype=float)
        except FineposeError as exc:
            self._in_error, self._error_code = 1, 1
            self._log(channel="controller", event="fault", note=f"arm refused the move: {exc}")
        self._log(channel="controller", event="move_end", joints=tuple(self._q.tolist()), note=note)
        self._push_now = True

    def _halt(self, now: float, note: str) -> None:
        self._queue.clear()
        if self._move is not None:
            self._finish(self._joints_at(now), note)

    # ------------------------------------------------------------------ threads
    def _control_loop(self) -> None:
        next_state = time.monotonic()
        count = 0
        while True:
            with self._cv:
                if not self._running:
                    return
                now = time.monotonic()
                self._begin_next(now)
                self._apply_faults(now)
                m = self._move
                if m is not None and now >= m.t_end:
                    self._finish(m.q_to, f"seq {m.seq} reached")
                    self._begin_next(now)
                due = self._push_now or now >= next_state
                payload = None
                if due and self._state_client is not None and now >= self._state_ready_at and now >= self._mute_until:
                    count += 1
                    self._jseq += 1
                    payload = encode_joint_position(self._jseq, self._joints_at(now))
                    if count % self.status_every == 0 or self._push_now:
                        payload += encode_status(self._status())
                    self._push_now = False
                    self._queue_state(self._state_client, payload)
                if due:
                    next_state = now + self.state_period_s
            if payload is not None:
                self._flush_state()
            with self._cv:
                # the wake-up time from the state *now* (a point may have arrived while sending)
                if self._move is None and self._queue:
                    continue
                wake = next_state
                if self._move is not None:
                    m = self._move
                    wake = min(wake, m.t_end, m.t_start + self._next_fault_time(m))
                left = wake - time.monotonic()
                if self._running and not self._push_now and left > 0:
                    self._cv.wait(left)

    def _queue_state(self, client, payload: bytes) -> None:
        """Queue a state message just built (call with ``_cv`` held, so the queue is in build order)."""
        with self._outbox_lock:
            self._outbox.append((client, payload))

    def _flush_state(self) -> None:
        """Send the queued state messages in order (call without ``_cv``). The control loop and the motion
        thread both build messages under the lock and send them after releasing it; sending one built
        earlier after one built later would put the stream back in time (a stale STATUS after the one that
        ended a move, which makes the client wait for the next STATUS)."""
        gone = []
        with self._send_lock:
            with self._outbox_lock:
                items, self._outbox = self._outbox, []
            for client, payload in items:
                if client in gone:
                    continue
                try:
                    client.sendall(payload)
                except OSError:
                    gone.append(client)
        for client in gone:  # outside _send_lock: _client_gone takes _cv
            self._client_gone("state", client, "send failed")

    def _state_payload(self, now: float) -> bytes:
        """JOINT_POSITION (+ STATUS) now; call with the lock held."""
        self._jseq += 1
        self._push_now = False
        return encode_joint_position(self._jseq, self._joints_at(now)) + encode_status(self._status())

    def _next_fault_time(self, m: _Move) -> float:
        ts = [f.at * (m.t_end - m.t_start) for f in self._faults if self._due(f, m.number)]
        return min(ts) if ts else np.inf

    def _apply_faults(self, now: float) -> None:
        m = self._move
        if m is None:
            return
        frac = (now - m.t_start) / max(m.t_end - m.t_start, 1e-12)
        for f in self._faults:
            if not self._due(f, m.number) or frac < f.at or f.kind in ("ignore_stop", "out_of_order") or \
                    (f.kind in ("garbage", "truncated") and f.channel == "motion"):
                continue
            f.armed = False
            self._log(channel="controller", event="fault", note=f"{f.kind} at {100 * f.at:.0f} % of seq {m.seq}")
            if f.kind == "drop":
                self._halt(now, "link dropped")
                self._drop_clients_locked("fault: drop")
            elif f.kind == "estop":
                self._estop = True
                self._halt(now, "E-stop")
            elif f.kind == "error":
                self._in_error, self._error_code = 1, f.code
                self._halt(now, f"error {f.code}")
            elif f.kind == "delay_feedback":
                self._mute_until = now + f.seconds
            elif f.kind in ("garbage", "truncated") and self._state_client is not None:
                msg = encode_joint_position(self._jseq + 1, self._joints_at(now))
                data = bytes(np.random.default_rng(0).integers(0, 256, 64, dtype=np.uint8)) \
                    if f.kind == "garbage" else msg[: len(msg) // 2]
                try:
                    with self._send_lock:
                        self._state_client.sendall(data)
                except OSError:
                    pass
                if f.kind == "truncated":
                    self._close(self._state_client)
                    self._state_client = None
                    self._halt(now, "state link closed")

    def _connections(self, srv: socket.socket):
        """Each client connecting to ``srv`` while the simulator runs (Nagle off), one at a time."""
        while self._running:
            try:
                conn, _ = srv.accept()
            except (socket.timeout, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            yield conn

    def _accept_motion(self) -> None:
        for conn in self._connections(self._servers[0]):
            with self._cv:
                old, self._motion_client = self._motion_client, conn
            if old is not None:
                self._close(old)
            self._log(channel="motion", event="connect")
            t = threading.Thread(target=self._serve_motion, args=(conn,), name="sim-motion", daemon=True)
            t.start()

    def _accept_state(self) -> None:
        for conn in self._connections(self._servers[1]):
            with self._cv:
                old, self._state_client = self._state_client, conn
                self._state_ready_at = time.monotonic() + self.stream_delay_s
                self._push_now = True
                self._cv.notify_all()
            if old is not None:
                self._close(old)
            self._log(channel="state", event="connect")

    def _serve_motion(self, conn: socket.socket) -> None:
        try:
            conn.settimeout(0.2)
        except OSError:  # closed before this thread ran (a newer client, or stop())
            return
        while self._running:
            try:
                msg = read_message(conn)
            except socket.timeout:
                with self._cv:
                    if self._motion_client is not conn:
                        return
                continue
            except ProtocolError as exc:
                self._log(channel="motion", event="garbage", note=str(exc))
                self._client_gone("motion", conn, f"protocol error: {exc}")
                return
            except OSError:
                self._client_gone("motion", conn, "closed by the client")
                return
            reply = self._handle(msg)
            if reply is None:
                continue
            try:
                conn.sendall(reply)
            except OSError:
                self._client_gone("motion", conn, "send failed")
                return
            with self._cv:
                if self._motion_client is None:
                    return

    def _handle(self, msg) -> bytes | None:
        try:
            d = decode_body(msg) if msg.msg_type == MSG_JOINT_TRAJ_PT else None
        except ProtocolError as exc:
            d = None
            self._log(channel="motion", event="garbage", msg_type=msg.msg_type, note=str(exc))
        if d is None:
            self._log(channel="motion", event="message", msg_type=msg.msg_type, comm_type=msg.comm_type,
                      note="not a JOINT_TRAJ_PT: ignored")
            return None
        seq, q, vel = int(d["sequence"]), np.asarray(d["joints"][:6], dtype=float), float(d["velocity"])
        self._log(channel="motion", event="message", msg_type=msg.msg_type, comm_type=msg.comm_type, seq=seq,
                  joints=tuple(q.tolist()), velocity=vel)
        ok = True
        with self._cv:
            now = time.monotonic()
            if seq >= 0:
                self._n_cmds += 1
            if seq == SEQ_STOP:
                if self._take_fault("ignore_stop") is None:
                    self._halt(now, "stop requested")
            elif self._estop or self._in_error:
                ok = False
            else:
                lim = self.robot.arm.limits
                ok = bool(np.all(np.isfinite(q)) and np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1]) and vel > 0)
                if ok:
                    self._queue.append((self._n_cmds, seq, q, min(vel, 1.0)))
                    self._begin_next(now)
            instant = None
            m = self._move
            if m is not None and m.t_end <= now and not any(self._due(f, m.number) for f in self._faults):
                # a zero-duration move (time_scale 0) ends here, and its state goes out at once
                self._finish(m.q_to, f"seq {m.seq} reached")
                self._begin_next(now)
                if self._state_client is not None and now >= self._state_ready_at and now >= self._mute_until:
                    self._queue_state(self._state_client, self._state_payload(now))
                    instant = True
            if instant is None or self._move is not None:
                self._cv.notify_all()  # the control loop has work (a move to run, a stop); not for an instant move
            f_order = self._take_fault("out_of_order") if seq != SEQ_STOP else None
            f_bad = None
            if seq != SEQ_STOP:
                f_bad = self._take_fault("garbage", "motion") or self._take_fault("truncated", "motion")
            for f in (f_order, f_bad):
                if f is not None:
                    f.armed = False
                    self._log(channel="controller", event="fault", note=f"{f.kind} on the reply to seq {seq}")
        if instant is not None:
            self._flush_state()
        if msg.comm_type != COMM_REQUEST:
            return None
        reply = encode_traj_pt(seq + (1 if f_order else 0), np.zeros(6), 0.0, 0.0, comm_type=COMM_REPLY,
                               reply_code=REPLY_SUCCESS if ok else REPLY_FAILURE)
        if f_bad is not None and f_bad.kind == "garbage":
            return bytes(np.random.default_rng(1).integers(0, 256, 40, dtype=np.uint8))
        if f_bad is not None:
            with self._cv:
                c = self._motion_client
            if c is not None:
                try:
                    c.sendall(reply[: len(reply) // 2])
                except OSError:
                    pass
                self._client_gone("motion", c, "fault: truncated reply")
            return None
        return reply

    # ------------------------------------------------------------------ connection loss
    def _client_gone(self, channel: str, conn, why: str) -> None:
        """A client left: like the VAL3 motionControl task, stop motion when either link is down."""
        with self._cv:
            if channel == "motion" and self._motion_client is conn:
                self._motion_client = None
            elif channel == "state" and self._state_client is conn:
                self._state_client = None
            else:
                return
            self._halt(time.monotonic(), f"{channel} link lost")
            self._cv.notify_all()
        self._close(conn)
        self._log(channel=channel, event="disconnect", note=why)

    def _drop_clients(self, why: str) -> None:
        with self._cv:
            self._drop_clients_locked(why)

    def _drop_clients_locked(self, why: str) -> None:
        for name in ("_motion_client", "_state_client"):
            c = getattr(self, name)
            if c is not None:
                self._close(c)
                setattr(self, name, None)
                self.log.append(LogEntry(time.monotonic(), name[1:].split("_")[0], "disconnect", note=why))

    @staticmethod
    def _close(s: socket.socket) -> None:
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        s.close()
