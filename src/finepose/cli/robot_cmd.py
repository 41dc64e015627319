"""``finepose robot``: presets, forward and inverse kinematics at the command line (mm, deg)."""

from __future__ import annotations

import json

import numpy as np

from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "robot",
        help="robot presets and OPW kinematics (fk, ik, presets, export), controller simulator (serve-sim)",
        description="Robot presets and OPW forward/inverse kinematics. Lengths in mm, angles in degrees.",
    )
    rsub = p.add_subparsers(dest="robot_command", metavar="ACTION")

    pr = rsub.add_parser("presets", help="list the built-in arms")
    pr.add_argument("--json", action="store_true", help="print JSON instead of a table")
    pr.set_defaults(func=_presets)

    fk = rsub.add_parser("fk", help="flange pose of a joint vector")
    fk.add_argument("joints_deg", nargs=6, type=float, metavar="J", help="six joint angles in degrees")
    _arm_arg(fk)
    fk.add_argument("--json", action="store_true", help="print JSON instead of text")
    fk.set_defaults(func=_fk)

    ik = rsub.add_parser(
        "ik",
        help="all 8 inverse-kinematics branches of a flange pose",
        description="Pose as position (mm) and rotation vector (axis * angle, degrees) of T_base_flange.",
    )
    ik.add_argument("pose", nargs=6, type=float, metavar="V", help="x y z (mm) rx ry rz (rotation vector, deg)")
    _arm_arg(ik)
    ik.add_argument(
        "--near-deg", nargs=6, type=float, default=None, metavar="J", help="also report the branch nearest these joints"
    )
    ik.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ik.set_defaults(func=_ik)

    ex = rsub.add_parser("export", help="write a preset (or arm file) as TOML to edit into your own arm")
    ex.add_argument("output", metavar="OUTPUT", help="TOML file to write")
    _arm_arg(ex)
    ex.set_defaults(func=_export)

    sv = rsub.add_parser(
        "serve-sim",
        help="serve a simulated Stäubli controller (VAL3 driver, simple_message) over TCP",
        description="A TCP controller simulator speaking the staubli_val3_driver's simple_message protocol, "
                    "backed by the twin's robot (error model, motion time). Point a hardware.toml at it "
                    "(docs/hardware.md). Ctrl-C stops it.",
    )
    sv.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    sv.add_argument("--port", type=int, default=11000, help="motion port (default 11000)")
    sv.add_argument("--state-port", type=int, default=11002, help="state port (default 11002)")
    sv.add_argument("--scene", default=None, metavar="TOML", help="scene file (default: the shipped stress-spec.toml)")
    sv.add_argument("--seed", type=int, default=0, help="seed of the simulated world (default 0)")
    sv.add_argument("--time-scale", type=float, default=1.0, help="scale of the simulated motion time (default 1)")
    sv.add_argument("--state-period-ms", type=float, default=10.0,
                    help="period of the JOINT_POSITION stream, ms (default 10; a STATUS every 5th message)")
    sv.set_defaults(func=_serve_sim)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _serve_sim(args) -> int:
    from ..errors import DeviceError
    from ..robot.controller_sim import ControllerSimulator
    from ..sim.scene import Scene

    for name in ("port", "state_port"):
        v = getattr(args, name)
        if not 0 <= v < 65536:
            raise InputError(f"--{name.replace('_', '-')}: expected a TCP port 0-65535, got {v}")
    if not (np.isfinite(args.time_scale) and args.time_scale >= 0):
        raise InputError(f"--time-scale: expected a non-negative number, got {args.time_scale}")
    if not (np.isfinite(args.state_period_ms) and 0.5 <= args.state_period_ms <= 1000):
        raise InputError(f"--state-period-ms: expected 0.5-1000 ms, got {args.state_period_ms}")
    if args.scene is not None:
        from pathlib import Path

        if not Path(args.scene).is_file():
            raise InputError(f"--scene {args.scene}: no such file")
    scene = Scene(args.scene, seed=args.seed)
    sim = ControllerSimulator(scene.robot, host=args.host, motion_port=args.port, state_port=args.state_port,
                              time_scale=args.time_scale, state_period_s=args.state_period_ms * 1e-3)
    try:
        sim.start()
    except OSError as exc:
        sim.stop()
        raise DeviceError(f"cannot listen on {args.host} ports {args.port}/{args.state_port}: "
                          f"{exc.strerror or exc}") from None
    print(f"finepose robot serve-sim: {scene.robot.arm.name} (scene seed {args.seed}) on {args.host}, motion port "
          f"{sim.motion_port}, state port {sim.state_port}, time scale {args.time_scale:g}; Ctrl-C stops", flush=True)
    import signal

    def _stop(signum, frame):
        raise KeyboardInterrupt

    # Ctrl-C also when started in the background of a non-interactive shell (which ignores SIGINT), and
    # SIGTERM (kill, a service manager) stops it the same way: connections closed, the count printed
    old = signal.signal(signal.SIGINT, signal.default_int_handler), signal.signal(signal.SIGTERM, _stop)
    try:
        sim.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])
    print(f"stopped after {len(sim.motion_commands())} motion commands", flush=True)
    return 0


def _arm_arg(p) -> None:
    p.add_argument(
        "--arm", default="tx2-60l", help="preset name or robot .toml file (default tx2-60l; see 'robot presets')"
    )


def _presets(args) -> int:
    from ..robot import preset, preset_names

    rows = []
    for name in preset_names():
        a = preset(name)
        rows.append(
            {
                "name": name,
                "opw_mm": [round(v * 1e3, 3) for v in a.opw],
                "lower_deg": np.degrees(a.limits[:, 0]).round(3).tolist(),
                "upper_deg": np.degrees(a.limits[:, 1]).round(3).tolist(),
                "payload_kg": a.payload_kg,
                "repeatability_mm": a.repeatability_m * 1e3,
            }
        )
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<16} {'a1 a2 b c1 c2 c3 c4 (mm)':<40} {'payload kg':>10} {'RP mm':>6}")
    for r in rows:
        opw = " ".join(f"{v:g}" for v in r["opw_mm"])
        print(f"{r['name']:<16} {opw:<40} {r['payload_kg']:>10g} {r['repeatability_mm']:>6g}")
    return 0


def _pose_dict(T) -> dict:
    from ..geometry import rotvec_from_matrix

    return {
        "position_mm": (T[:3, 3] * 1e3).round(6).tolist(),
        "rotvec_deg": np.degrees(rotvec_from_matrix(T[:3, :3])).round(8).tolist(),
        "T_base_flange": T.round(12).tolist(),
    }


def _fk(args) -> int:
    from ..robot import load_arm

    arm = load_arm(args.arm)
    if not (np.all(np.isfinite(args.joints_deg)) and np.all(np.abs(args.joints_deg) <= 1e4)):
        raise InputError("joints: all six angles must be finite numbers of degrees within ±1e4")
    q = np.radians(np.array(args.joints_deg))
    arm.check_joints(q, "joints")
    d = _pose_dict(arm.forward(q))
    if args.json:
        print(json.dumps({"arm": arm.name, "joints_deg": list(args.joints_deg), **d}, indent=2))
        return 0
    print(f"arm {arm.name}")
    print("position mm  " + " ".join(f"{v:12.4f}" for v in d["position_mm"]))
    print("rotvec deg   " + " ".join(f"{v:12.6f}" for v in d["rotvec_deg"]))
    return 0


def _ik(args) -> int:
    from ..geometry import matrix_from_rotvec, transform_from
    from ..robot import BRANCH_LABELS, load_arm

    v = np.array(args.pose, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        raise InputError("pose: all six numbers must be finite")
    if np.any(np.abs(v[:3]) > 1e6) or np.linalg.norm(v[3:]) > 1e4:
        raise InputError("pose: the position must lie within ±1e6 mm and the rotation vector be at most 1e4 deg long")
    if args.near_deg is not None and not (np.all(np.isfinite(args.near_deg)) and np.all(np.abs(args.near_deg) <= 1e4)):
        raise InputError("--near-deg: six finite joint angles within ±1e4 deg")
    arm = load_arm(args.arm)
    T = transform_from(matrix_from_rotvec(np.radians(v[3:])), v[:3] * 1e-3)
    sol = arm.inverse_solutions(T)
    reasons = {0: "ok", 1: "unreachable", 2: "joint limit"}
    out = []
    for i in range(8):
        qd = np.degrees(sol.q_raw[i])
        out.append(
            {
                "branch": i,
                "labels": list(BRANCH_LABELS[i]),
                "valid": bool(sol.valid[i]),
                "reason": reasons.get(int(sol.reason[i]), str(int(sol.reason[i]))),
                "singular": int(sol.singular[i]),
                "joints_deg": None if np.any(np.isnan(qd)) else qd.round(9).tolist(),
            }
        )
    near = None
    if args.near_deg is not None:
        qn = arm.inverse_nearest(T, np.radians(args.near_deg))
        near = None if np.any(np.isnan(qn)) else np.degrees(qn).round(9).tolist()
    if args.json:
        print(json.dumps({"arm": arm.name, "branches": out, "nearest_deg": near}, indent=2))
        return 0
    print(f"arm {arm.name}: {int(sol.n_valid)} valid branches")
    for r in out:
        js = "" if r["joints_deg"] is None else " ".join(f"{x:10.4f}" for x in r["joints_deg"])
        flag = " singular" if r["singular"] else ""
        print(f"{r['branch']}  {'/'.join(r['labels']):<20} {r['reason']:<12}{js}{flag}")
    if args.near_deg is not None:
        print("nearest      " + ("none" if near is None else " ".join(f"{x:10.4f}" for x in near)))
    return 0


def _export(args) -> int:
    from ..robot import load_arm, save_arm

    path = save_arm(load_arm(args.arm), args.output)
    print(f"wrote {path}")
    return 0
