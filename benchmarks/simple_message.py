"""What the simple_message link adds per robot command: in-process SimulatedRobot vs the same arm over TCP.

The baseline calls ``SimulatedRobot.move_joints`` directly. The link sends the same commands through
:class:`finepose.robot.simple_message.SimpleMessageRobot` over 127.0.0.1 (real sockets) to a
controller simulator with the motion time scaled to zero, so the difference is the link: framing,
the ACK round trip, the state stream and "wait until still" (a STATUS with in_motion 0 after the
feedback reached the target). The simulator runs either

* ``thread``: as :class:`~finepose.robot.controller_sim.ControllerSimulator` threads in this process,
  around the very arm of the baseline (its threads share this process's GIL with the client's), or
* ``process``: as ``finepose robot serve-sim`` in its own process — as the controller is a machine of
  its own; the twin's arm here follows the joints it reports (:class:`finepose.hardware.MirroredRobot`,
  what ``finepose demo/run --hardware`` do), so its cost is inside the timed call as in the baseline.

Two measurements, side by side, per simulator mode:

1. single joint moves (small steps, as the servo loop makes), per command;
2. the finepose servo loop on the twin (seed 0) to 25 targets, wall time inside each robot call,

each ``--rounds`` times, in-process and TCP alternating (a burst of load on a shared machine then
hits both), pooled. Reported: median, mean, p95 and max per command, and what the link adds (TCP minus in-process).

    python benchmarks/simple_message.py [--quick] [--rounds 3] [--state-period-ms 10] [--sim thread|process|both]
"""

from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import re  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from finepose.robot import SimulatedRobot  # noqa: E402
from finepose.robot.controller_sim import ControllerSimulator  # noqa: E402
from finepose.robot.simple_message import SimpleMessageRobot  # noqa: E402


class _ServeSim:
    """``finepose robot serve-sim`` in its own process (free ports, motion time 0)."""

    def __init__(self, period_s: float):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "finepose", "robot", "serve-sim", "--port", "0", "--state-port", "0",
             "--time-scale", "0", "--state-period-ms", f"{period_s * 1e3:g}"],
            stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        m = re.search(r"motion port (\d+), state port (\d+)", line)
        if not m:
            self.proc.kill()
            raise SystemExit(f"serve-sim did not start: {line!r}")
        self.motion_port, self.state_port = int(m[1]), int(m[2])

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=20)


def _simulator(mode: str, robot, period_s: float):
    if mode == "thread":
        return ControllerSimulator(robot, time_scale=0.0, state_period_s=period_s).start()
    return _ServeSim(period_s)


def single_moves(n: int, period_s: float, mode: str) -> tuple[np.ndarray, np.ndarray]:
    from finepose.hardware import MirroredRobot

    steps = np.radians(0.01) * np.array([[1, -1, 1, -1, 1, -1], [0, 0, 0, 0, 0, 0]])
    base = SimulatedRobot("tx2-60l", rng=0)
    q0 = base.joints()
    t_in = np.empty(n)
    for k in range(n):
        t = time.perf_counter()
        base.move_joints(q0 + steps[k % 2])
        t_in[k] = time.perf_counter() - t
    robot = SimulatedRobot("tx2-60l", rng=0)
    t_tcp = np.empty(n)
    sim = _simulator(mode, robot, period_s)
    try:
        with SimpleMessageRobot("127.0.0.1", motion_port=sim.motion_port, state_port=sim.state_port) as c:
            r = c if mode == "thread" else MirroredRobot(c, robot)
            q1 = c.joints()
            for k in range(n):
                t = time.perf_counter()
                r.move_joints(q1 + steps[k % 2])
                t_tcp[k] = time.perf_counter() - t
    finally:
        sim.stop()
    return t_in, t_tcp


class _Counting:
    def __init__(self, robot):
        self.robot, self.n, self.t, self.times = robot, 0, 0.0, []

    arm = property(lambda self: self.robot.arm)

    def joints(self):
        return self.robot.joints()

    def pose(self):
        return self.robot.pose()

    def move_joints(self, q):
        t = time.perf_counter()
        out = self.robot.move_joints(q)
        self.times.append(time.perf_counter() - t)
        self.t += self.times[-1]
        self.n += 1
        return out

    def move_pose(self, T, *, near=None):
        t = time.perf_counter()
        out = self.robot.move_pose(T, near=near)
        self.times.append(time.perf_counter() - t)
        self.t += self.times[-1]
        self.n += 1
        return out


def servo_run(mode: str | None, period_s: float, n_targets: int) -> tuple[float, np.ndarray]:
    """The servo loop in-process (``mode`` None) or over TCP to a ``thread``/``process`` simulator."""
    from finepose.hardware import MirroredRobot
    from finepose.servo import ServoConfig, servo_to
    from finepose.sim.scene import Scene

    scene = Scene(seed=0)
    sim = client = None
    robot = scene.robot
    if mode is not None:
        sim = _simulator(mode, scene.robot, period_s)
        client = SimpleMessageRobot("127.0.0.1", motion_port=sim.motion_port, state_port=sim.state_port)
        robot = client if mode == "thread" else MirroredRobot(client, scene.robot)
    robot = _Counting(robot)
    try:
        t0 = time.perf_counter()
        offsets = np.random.default_rng(5).uniform(-5.0, 5.0, (n_targets, 3))  # mm around the workspace centre
        for o in offsets:
            servo_to(robot, scene.measure, scene.desired_pose(np.array(o) * 1e-3), T_base_rig=scene.T_base_rig_true,
                     T_flange_sample=scene.T_flange_sample_true, p_target_sample=scene.p_target_sample,
                     config=ServoConfig())
        total = time.perf_counter() - t0
    finally:
        if client is not None:
            client.close()
            sim.stop()
    return total, np.array(robot.times)


def _row(name, t) -> str:
    t = 1e3 * np.asarray(t)
    return (f"{name:<24} {t.size:>8d} {np.median(t):>10.3f} {t.mean():>9.3f} {np.percentile(t, 95):>8.3f} "
            f"{t.max():>8.2f}")


def _added(t_tcp, t_in) -> tuple[float, float]:
    return 1e3 * (np.median(t_tcp) - np.median(t_in)), 1e3 * (np.mean(t_tcp) - np.mean(t_in))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer commands")
    ap.add_argument("--state-period-ms", type=float, default=10.0,
                    help="JOINT_POSITION period of the simulator (default 10 ms; STATUS every 5th)")
    ap.add_argument("--sim", choices=("thread", "process", "both"), default="both",
                    help="where the simulator runs (default both, side by side)")
    ap.add_argument("--rounds", type=int, default=None,
                    help="in-process and TCP runs alternate this many times, pooled (default 3; --quick 1)")
    args = ap.parse_args()
    n = 100 if args.quick else 500
    k = 3 if args.quick else 25
    rounds = args.rounds or (1 if args.quick else 3)
    period = args.state_period_ms * 1e-3
    modes = ("thread", "process") if args.sim == "both" else (args.sim,)
    head = f"{'':<24} {'commands':>8} {'median ms':>10} {'mean ms':>9} {'p95 ms':>8} {'max ms':>8}"
    print(f"single joint moves, {rounds} x {n} commands, state period {args.state_period_ms:g} ms (motion time 0)")
    print(head)
    summary = []
    for mode in modes:
        runs = [single_moves(n, period, mode) for _ in range(rounds)]  # in-process and TCP alternate
        t_in, t_tcp = np.concatenate([r[0] for r in runs]), np.concatenate([r[1] for r in runs])
        print(_row("in-process", t_in))
        print(_row(f"TCP, simulator {mode}", t_tcp))
        summary.append((f"single moves, simulator {mode}", *_added(t_tcp, t_in)))

    servo_run(None, period, 1)  # warm-up (first measurement, compiled kernels)
    print(f"\nservo loop (finepose controller, twin seed 0, {rounds} x {k} targets), time inside the robot calls")
    print(head + f" {'loop s':>7}")
    for mode in modes:
        a_runs, b_runs = [], []
        for _ in range(rounds):  # alternate, so that a burst of load on the machine hits both
            a_runs.append(servo_run(None, period, k))
            b_runs.append(servo_run(mode, period, k))
        a = sum(r[0] for r in a_runs), np.concatenate([r[1] for r in a_runs])
        b = sum(r[0] for r in b_runs), np.concatenate([r[1] for r in b_runs])
        print(_row("in-process", a[1]) + f" {a[0]:>7.2f}")
        print(_row(f"TCP, simulator {mode}", b[1]) + f" {b[0]:>7.2f}")
        summary.append((f"servo loop, simulator {mode}", *_added(b[1], a[1])))
    print("\nwhat the link adds per command (TCP minus in-process); goal <= 2 ms")
    for name, med, mean in summary:
        print(f"  {name:<32} median {med:6.3f} ms   mean {mean:6.3f} ms   "
              f"{'met' if mean <= 2.0 and med <= 2.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
