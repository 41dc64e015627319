"""``finepose demo``: the main job, end to end in the digital twin (seed 000's cube test)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the visual-servoing cube test in the digital twin and write a report",
        description=(
            "Build the STRESS-SPEC digital twin, calibrate it (robot-world/hand-eye, gauge volume), "
            "run seed 000's cube test (10-40 mm cubes, centre and 8 corners) with three controllers "
            "(open loop, the paper's Eq. 3 loop, finepose) and ISO 9283 accuracy/repeatability, print a "
            "summary and write results.json, report.html and the figures into --out."
        ),
    )
    p.add_argument("--out", default="finepose-demo", metavar="DIR", help="output folder (default finepose-demo)")
    p.add_argument("--rig", choices=("two-camera", "six-camera"), default=None,
                   help="camera rig (default: the scene file's rig.preset, two-camera)")
    p.add_argument("--quick", action="store_true", help="10 and 40 mm cubes and 3 ISO cycles only "
                   "(with --images: the 10 mm cube, 2 ISO cycles)")
    p.add_argument("--images", action="store_true",
                   help="measure from rendered camera images with the real marker detector in the loop")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the simulated world (default: the scene file's scene.seed, 0)")
    p.add_argument("--scene", default=None, metavar="TOML", help="scene file (default: the shipped stress-spec.toml)")
    p.add_argument("--hardware", default=None, metavar="FILE",
                   help="hardware.toml: send the robot's moves to its device (the twin follows the reported joints "
                        "and scores them; cameras must be the twin's); default: all twin (docs/hardware.md)")
    p.add_argument("--directions", action="store_true",
                   help="run the multi-direction experiment instead of the cube test: the target point held at "
                        "the gauge volume while the sample turns (psi tilts 0-90 deg, phi rotations 0-360 deg "
                        "about the scattering vector, random axes); --quick: 16 targets instead of 68")
    p.add_argument("--gauge-orientations", choices=("single", "multi"), default="single",
                   help="with --directions: calibrate the gauge volume at one orientation (default, as the cube "
                        "test) or at 20 (docs/servo.md, 'Turned samples')")
    p.add_argument("--json", action="store_true", help="print results.json to stdout instead of the table")
    p.add_argument("--no-report", action="store_true", help="write results.json only (no figures, no HTML)")
    p.set_defaults(func=_demo)


class _Progress:
    """A one-line progress bar on stderr (silent when stderr is not a terminal and --json is used)."""

    def __init__(self, total: int, *, enabled: bool):
        self.total, self.done, self.enabled = max(total, 1), 0, enabled
        self.t0 = time.perf_counter()

    def __call__(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = min(self.done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        elapsed = time.perf_counter() - self.t0
        sys.stderr.write(f"\r  [{bar:<30}] {100 * frac:3.0f} %  {elapsed:5.1f} s")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def _demo(args) -> int:
    from ..experiments.iso_cube import demo_work_units, run_demo
    from ..outputs import OutputFolder, config_hash
    from ..report.servo_report import summary_rows
    from ..sim.scene import load_scene_config

    if args.seed is not None and not 0 <= args.seed < 2**63:
        raise InputError(f"--seed must be an integer in [0, 2**63), got {args.seed}")
    if args.scene is not None and not Path(args.scene).is_file():
        raise InputError(f"--scene {args.scene}: no such file")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    # Precedence: a flag overrides the scene file only when it was given; the file overrides the defaults.
    flags = {}
    if args.rig is not None:
        flags.setdefault("rig", {})["preset"] = args.rig
    if args.seed is not None:
        flags.setdefault("scene", {})["seed"] = args.seed
    cfg = load_scene_config(args.scene, overrides=flags or None)  # checked before the folder is locked
    command = " ".join(["finepose"] + sys.argv[1:])
    if args.directions:
        if args.hardware is not None:
            raise InputError("--hardware: not supported with --directions yet (the turned-sample experiment runs in the twin)")
        return _directions(args, out, cfg, command)
    robot_from_scene, opened = None, []
    if args.hardware is not None:
        from ..hardware import load_hardware_config, open_hardware

        hw_config = load_hardware_config(args.hardware)
        if hw_config.cameras["backend"] != "twin":
            raise InputError(f"--hardware {args.hardware}: the demo scores every position with the twin's truth, so "
                             "cameras.backend must be 'twin' (check real cameras with 'finepose hw check')")

        def _device_robot(scene):
            hw = open_hardware(hw_config, scene=scene, mirror_twin=True)
            opened.append(hw)
            return hw.robot

        robot_from_scene = _device_robot
    with OutputFolder(out, command=command, config=cfg.data) as folder:
        progress = _Progress(demo_work_units(args.quick, args.images), enabled=not args.json and sys.stderr.isatty())
        if not args.json:
            mode = ", rendered images" if args.images else ""
            print(f"finepose demo: {cfg['rig']['preset']} rig{mode}, seed {cfg['scene']['seed']}"
                  f"{' (quick)' if args.quick else ''} -> {out}/")
        try:
            results = run_demo(quick=args.quick, scene_path=args.scene, progress=progress, images=args.images,
                               overrides=flags, robot_from_scene=robot_from_scene)
        finally:
            progress.close()
            for hw in opened:
                hw.close()
        results["command"] = command
        results["run_id"] = folder.run_id
        folder.config_sha256 = results["config_sha256"] = config_hash(results["config"])
        _write_outputs(folder, results, report=not args.no_report)
    # the manifest (written last, on leaving the block) lists every file with its SHA-256
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"{'controller':<10} {'cube':>5} {'mean um':>8} {'max um':>8} {'mean deg':>9} {'converged':>9} "
          f"{'<=1 corr.':>9} {'max steps':>9} {'tracker um':>10} {'U95 um':>7}")
    for r in summary_rows(results):
        cube = next(c for c in results["controllers"][r["controller"]]["cubes"] if c["edge_mm"] == r["edge_mm"])
        print(f"{r['controller']:<10} {r['edge_mm']:>3.0f}mm {r['mean_error_um']:>8.1f} {r['max_error_um']:>8.1f} "
              f"{r['mean_angle_error_deg']:>9.4f} {100 * r['converged_fraction']:>8.0f}% "
              f"{100 * r['within_one_correction']:>8.0f}% {r['max_steps']:>9d} {r['mean_tracker_error_um']:>10.1f} "
              f"{_mean_u95(cube['points']):>7.1f}")
    print("U95 um: mean over the targets of the radius that holds the true error vector with 95 % around the "
          "servo's estimate (docs/uncertainty.md)")
    for k, v in results["iso9283"].items():
        print(f"ISO 9283 {k:<10} AP_P {v['AP_um']:6.1f} um   RP_l {v['RP_um']:6.1f} um  (worst of P1-P5, "
              f"{v['cycles']} cycles, {v['edge_mm']:.0f} mm cube)")
    print(f"done in {results['elapsed_s']:.1f} s; wrote {out / 'results.json'}"
          + ("" if args.no_report else f", {out / 'report.html'}, the figures") + f" and {out / 'manifest.json'}")
    return 0


def _directions(args, out: Path, cfg, command: str) -> int:
    """``finepose demo --directions``: the multi-direction experiment (results.json key ``directions``)."""
    from ..experiments.directions import directions_work_units, run_directions_demo
    from ..outputs import OutputFolder, config_hash
    from ..report.directions_report import directions_rows, write_directions_figures, write_directions_report

    if args.images:
        raise InputError("--directions runs on simulated detections; --images is not supported with it")
    progress = _Progress(directions_work_units(args.quick), enabled=not args.json and sys.stderr.isatty())
    rig, seed = cfg["rig"]["preset"], int(cfg["scene"]["seed"])
    if not args.json:
        print(f"finepose demo --directions: {rig} rig, seed {seed}{' (quick)' if args.quick else ''}, "
              f"gauge volume calibrated at {'several orientations' if args.gauge_orientations == 'multi' else 'one'}"
              f" -> {out}/")
    with OutputFolder(out, command=command, config=cfg.data) as folder:
        try:
            results = run_directions_demo(rig=rig, seed=seed, quick=args.quick, scene_path=args.scene,
                                          gauge_orientations=args.gauge_orientations, progress=progress)
        finally:
            progress.close()
        results["command"] = command
        results["run_id"] = folder.run_id
        folder.config_sha256 = results["config_sha256"] = config_hash(cfg.data)
        _write_outputs(folder, results, report=not args.no_report,
                       writers=(write_directions_figures, write_directions_report))
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"{'controller':<10} {'tracked':>8} {'in tol':>7} {'mean um':>8} {'max um':>7} {'max deg':>8} "
          f"{'corr.':>6} {'max':>4} {'<=1 corr.':>9} {'U95 um':>7}")
    for r in directions_rows(results):
        print(f"{r['controller']:<10} {r['tracked']:>3d}/{r['targets']:<4d} {100 * r['within_tolerance']:>6.0f}% "
              f"{r['mean_error_um']:>8.1f} {r['max_error_um']:>7.1f} {r['max_angle_error_deg']:>8.4f} "
              f"{r['corrections']:>6d} {r['max_steps']:>4d} {100 * r['within_one_correction']:>8.0f}% "
              f"{_mean_u95(results['directions']['controllers'][r['controller']]['targets']):>7.1f}")
    print(f"done in {results['elapsed_s']:.1f} s; wrote {out / 'results.json'}"
          + ("" if args.no_report else f", {out / 'report.html'} and the figures"))
    return 0


def _mean_u95(points) -> float:
    """Mean ``position_U95_um`` of the points that carry an uncertainty (NaN if none does)."""
    u = [p["uncertainty"]["position_U95_um"] for p in points if p.get("uncertainty")]
    return float(np.mean(u)) if u else float("nan")


def _write_outputs(folder, results: dict, *, report: bool, writers=None) -> None:
    """results.json, then the figures and report.html, each atomically through ``folder``.

    ``writers`` = ``(write_figures(results, dir) -> {name: path}, write_report(results, dir,
    figures) -> path)``, the cube test's by default. The report module writes into a private
    staging folder inside the output folder; each file is then moved in through the folder
    (temp + rename, listed in the manifest).
    """
    folder.write_json("results.json", results)
    if not report:
        return
    if writers is None:
        from ..report.servo_report import write_demo_figures, write_demo_report

        writers = (write_demo_figures, write_demo_report)
    staging = folder.staging()
    figs = writers[0](results, staging)
    page = writers[1](results, staging, figs)
    for p in list(figs.values()) + [page]:
        folder.write_bytes(Path(p).name, Path(p).read_bytes())
