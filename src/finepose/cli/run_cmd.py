"""``finepose run`` (measure a plan point by point, journaled, resumable) and ``finepose runs``
(show, export and check a run journal). docs/run.md."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from pathlib import Path

from ..errors import InputError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run a plan point by point in the twin, with a crash-safe journal (resume with --resume)",
        description=(
            "Measure every enabled point of PLAN.json: move along the planned transition, servo into the gauge "
            "volume, hold while the instrument measures (the pose measured during and after), record the outcome. "
            "Everything is journaled in RUN.db (SQLite) before it happens; a killed run continues with "
            "`finepose run --resume RUN.db`. Ctrl-C stops after the current motion; a second Ctrl-C at once."
        ),
    )
    p.add_argument("plan", nargs="?", metavar="PLAN.json", help="the plan (finepose plan's plan.json)")
    p.add_argument("--journal", metavar="RUN.db", help="run journal to create (refused if it exists)")
    p.add_argument("--resume", metavar="RUN.db", help="continue the run journaled in RUN.db")
    p.add_argument("--out", metavar="DIR", help="write results.json, points.csv and report.html here "
                   "(default: RUN_results next to the journal)")
    p.add_argument("--scene", metavar="FILE", help="twin scene file (default: the shipped one, with the run's "
                   "camera-stand drift, docs/run.md)")
    p.add_argument("--hook", metavar="CMD", help="instrument: run this shell command per point (point data in "
                   "FINEPOSE_* environment variables; exit status 0 = measured)")
    p.add_argument("--hardware", metavar="FILE", help="hardware.toml: send the robot's moves to its device (the twin "
                   "follows the reported joints, measures and scores; a resumed run reopens it; docs/hardware.md)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated world (default 0)")
    p.add_argument("--count-s", type=float, default=None, help="instrument measurement time per point, s (60)")
    p.add_argument("--on-lost-tracking", choices=("skip", "stop"), default=None, help="policy (default skip)")
    p.add_argument("--on-robot-error", choices=("stop", "skip"), default=None, help="policy (default stop)")
    p.add_argument("--instrument-retries", type=int, default=None, help="retries of a failed measurement (2)")
    p.add_argument("--max-attempts", type=int, default=None, help="positioning attempts per point (3)")
    p.add_argument("--recheck-points", type=int, default=None, help="gauge-volume re-check every N points (10; 0 off)")
    p.add_argument("--recheck-minutes", type=float, default=None, help="... or every M minutes (30; 0 off)")
    p.add_argument("--rig-drift-um-per-h", type=float, default=None, help="the camera stand's stated stability (RMS "
                   "drift rate), the prior of the budget's drift term (default 2.3: a 1 m aluminium stand, a hall "
                   "changing 0.1 K/h; 0: none, the re-checks alone; docs/run.md)")
    p.add_argument("--rig-drift-deg-per-h", type=float, default=None, help="... and of its rotation (default "
                   "5.3e-5)")
    p.add_argument("--no-uncertainty-gate", action="store_true", help="accept a point on its measured error alone, "
                   "not on the 95 %% bound of its full uncertainty budget (docs/run.md)")
    p.add_argument("--no-report", action="store_true", help="do not write the HTML report")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON (as `runs show --json`)")
    p.set_defaults(func=_run)

    r = sub.add_parser("runs", help="show, export or check a run journal",
                       description="Look at a run journal (also while the run goes on).")
    rs = r.add_subparsers(dest="runs_command", metavar="ACTION")
    s = rs.add_parser("show", help="progress, per-point status, achieved errors and times")
    s.add_argument("journal", metavar="RUN.db")
    s.add_argument("--json", action="store_true", help='print {"run": {...}, "points": [...]}')
    s.set_defaults(func=_show)
    e = rs.add_parser("export", help="per-point results as CSV or HDF5")
    e.add_argument("journal", metavar="RUN.db")
    g = e.add_mutually_exclusive_group(required=True)
    g.add_argument("--csv", metavar="FILE")
    g.add_argument("--hdf5", metavar="FILE")
    e.set_defaults(func=_export)
    c = rs.add_parser("check", help="PRAGMA integrity_check and the journal's consistency rules")
    c.add_argument("journal", metavar="RUN.db")
    c.set_defaults(func=_check)
    r.set_defaults(func=lambda a: (r.print_help(), 2)[1])


class _Progress:
    """Points done / total with elapsed time and ETA on stderr (only on a terminal)."""

    def __init__(self, enabled: bool):
        self.enabled, self.t0, self.first = enabled, time.perf_counter(), None

    def __call__(self, done: int, total: int) -> None:
        if self.first is None:
            self.first = (done - 1, time.perf_counter())
        if not self.enabled:
            return
        frac = done / max(total, 1)
        el = time.perf_counter() - self.t0
        d0, t0 = self.first
        rate = (time.perf_counter() - t0) / max(done - d0 - 1, 1) if done - d0 > 1 else el / max(done - d0, 1)
        eta = rate * (total - done)
        sys.stderr.write(f"\r  [{'#' * int(30 * frac):<30}] {done}/{total} points  {el:6.1f} s  ETA {eta:6.1f} s ")
        sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


class _Interrupts:
    """First Ctrl-C: stop after the current motion; second: stop at once (KeyboardInterrupt)."""

    def __init__(self):
        self.stop = threading.Event()

    def __enter__(self):
        self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.stop.is_set():
            raise KeyboardInterrupt
        self.stop.set()
        sys.stderr.write("\nfinepose run: stopping after the current motion (Ctrl-C again to stop at once)\n")

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)
        return False


def _config(args, base=None):
    from ..run import RunConfig

    d = (base or RunConfig()).to_dict()
    for flag, key in (("count_s", "count_s"), ("on_lost_tracking", "on_lost_tracking"),
                      ("on_robot_error", "on_robot_error"), ("instrument_retries", "instrument_retries"),
                      ("max_attempts", "max_attempts"), ("recheck_points", "recheck_points"),
                      ("recheck_minutes", "recheck_minutes"), ("rig_drift_um_per_h", "rig_drift_um_per_h"),
                      ("rig_drift_deg_per_h", "rig_drift_deg_per_h")):
        v = getattr(args, flag)
        if v is not None:
            d[key] = v
    if getattr(args, "no_uncertainty_gate", False):
        d["accept_on_bound95"] = False
    return RunConfig.from_dict(d)


def _default_out(journal_path) -> Path:
    p = Path(journal_path)
    return p.with_name(p.stem + "_results")


def _run(args) -> int:
    from ..run import resume_run, start_run
    from ..run.results import run_summary

    if args.resume:
        if args.plan or args.journal:
            raise InputError("--resume RUN.db continues a run: give no PLAN.json and no --journal")
        if args.scene or args.hook or args.hardware:
            raise InputError("--resume uses the scene, instrument and hardware recorded in the journal; "
                             "drop --scene/--hook/--hardware")
        if args.count_s is not None:
            raise InputError("--resume keeps the run's measurement time; drop --count-s")
        journal_path = args.resume
    else:
        if not args.plan or not args.journal:
            raise InputError("give PLAN.json and --journal RUN.db (or --resume RUN.db)")
        if args.scene is not None and not Path(args.scene).is_file():
            raise InputError(f"--scene {args.scene}: no such file")
        journal_path = args.journal
    out = Path(args.out) if args.out else _default_out(journal_path)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    tty = sys.stderr.isatty() and not args.json
    progress = _Progress(tty)
    argv = ["finepose"] + sys.argv[1:]
    if not args.json:
        what = f"--resume {journal_path}" if args.resume else f"{args.plan} -> journal {journal_path}"
        print(f"finepose run: {what}" + (f", hook {args.hook!r}" if args.hook else ", twin instrument"))
    with _Interrupts() as intr:
        try:
            if args.resume:
                changes = {k: getattr(args, k) for k in ("on_lost_tracking", "on_robot_error", "instrument_retries",
                                                         "max_attempts", "recheck_points", "recheck_minutes")
                           if getattr(args, k) is not None}
                if args.no_uncertainty_gate:
                    changes["accept_on_bound95"] = False
                outcome, journal = resume_run(journal_path, stop=intr.stop, progress=progress, argv=argv,
                                              changes=changes)
            else:
                outcome, journal = start_run(args.plan, journal_path, scene_path=args.scene, seed=args.seed,
                                             hook=args.hook, config=_config(args), stop=intr.stop,
                                             progress=progress, argv=argv, hardware=args.hardware)
            journal.close()
        except KeyboardInterrupt:
            progress.close()
            print(f"finepose run: stopped at once; the journal is consistent; continue with: "
                  f"finepose run --resume {journal_path}", file=sys.stderr)
            return 130
        finally:
            progress.close()
    summary = run_summary(journal_path)
    _write_outputs(summary, journal_path, out, report=not args.no_report)
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        _print_table(summary)
        print(f"wrote {out / 'results.json'}, {out / 'points.csv'}" + ("" if args.no_report else f", {out / 'report.html'}"))
    if outcome.state == "completed":
        c = outcome.counts
        if not args.json:
            print(f"completed: {c['done']} done, {c['skipped']} skipped, {c['failed']} failed")
        return 0
    print(f"finepose run: {outcome.message}", file=sys.stderr)
    return 130 if outcome.state == "stopped" else 3


def _write_outputs(summary, journal_path, out: Path, *, report: bool) -> None:
    from ..run.results import export_csv
    from ..utils import atomic_write

    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "results.json", json.dumps(summary, indent=1))
    export_csv(journal_path, out / "points.csv")
    if report:
        from ..report.run_report import write_run_report

        write_run_report(summary, out)


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_table(s) -> None:
    r = s["run"]
    c = r["counts"]
    print(f"run {r['run_id']}  {r['state']}  {r['points']} points: {c['done']} done, {c['skipped']} skipped, "
          f"{c['failed']} failed, {c['pending']} pending ({100 * r['progress']:.0f} %), {r['sessions']} session(s)")
    print(f"{'point':>5} {'status':<8} {'att':>3} {'meas':>4} {'err um':>7} {'U95 um':>6} {'b95 um':>6} "
          f"{'ang deg':>8} {'true um':>7} {'true deg':>8} {'steps':>5} {'drift um':>8}  reason")
    for p in s["points"]:
        print(f"{p['index']:>5} {p['status']:<8} {p['attempts']:>3} {p['completed_measurements']:>4} "
              f"{_fmt(p['position_error_um'], '7.1f')} {_fmt(p['position_U95_um'], '6.1f')} "
              f"{_fmt(p['position_bound95_um'], '6.1f')} {_fmt(p['angle_error_deg'], '8.4f')} {_fmt(p['true_position_error_um'], '7.1f')} "
              f"{_fmt(p['true_angle_error_deg'], '8.4f')} {_fmt(p['servo_steps'], '5d')} "
              f"{_fmt(p['hold_drift_um'], '8.1f')}  {p['reason'] or ''}")
    if r["gauge_checks"]:
        shifts = ", ".join("new orientation" if g["shift_um"] is None else f"{g['shift_um']:.1f}"
                           for g in r["gauge_checks"])
        print(f"gauge-volume checks: {len(r['gauge_checks'])} (re-referenced by {shifts} um)")
    print(f"world time {r['world_time_s'] / 60:.1f} min, wall time {r['wall_time_s']:.1f} s; "
          f"max error {_fmt(r['max_position_error_um'], '.1f')} um measured, "
          f"{_fmt(r['max_true_position_error_um'], '.1f')} um true")
    if r.get("median_position_U95_um") is not None:
        line = (f"U95 (full budget) {r['median_position_U95_um']:.1f} um median, {r['max_position_U95_um']:.1f} um "
                "largest")
        if r.get("true_position_in_U95") is not None:
            line += (f"; true error within U95: {100 * r['true_position_in_U95']:.1f} % (position), "
                     f"{100 * r['true_angle_in_U95']:.1f} % (angle)")
        print(line)
    rev = r.get("results_revised")
    if rev:
        prior = ", ".join(f"{k} {v}" for k, v in sorted((rev.get("prior") or {}).items()))
        print(f"uncertainty of {rev['points']} points revised with all {rev['checks']} gauge checks (those after "
              f"each point too); the stand's stated stability: {prior}")


def _show(args) -> int:
    from ..run.results import run_summary

    s = run_summary(args.journal)
    if args.json:
        print(json.dumps(s, indent=1))
    else:
        _print_table(s)
    return 0


def _export(args) -> int:
    from ..run.results import export_csv, export_hdf5

    if args.csv:
        path = export_csv(args.journal, args.csv)
    else:
        path = export_hdf5(args.journal, args.hdf5)
    print(f"wrote {path}")
    return 0


def _check(args) -> int:
    from ..run import check_journal

    problems = check_journal(args.journal)
    if problems:
        for p in problems:
            print(p)
        return 1
    print(f"{args.journal}: integrity ok, consistent")
    return 0
