"""Injected faults × both servo controllers × several targets (issue 18): the fault table.

Prints, per fault class and controller, the trials, how they ended, false "converged"
(true error beyond the tolerance while reporting success), escaped exceptions, unsafe
commands, mean/max correction steps, re-measurements and the true final error; then, per class
and scenario, both step comparisons of finepose against the paper's loop with a verdict each
(raw mean steps, and fault-induced extra steps: the class's steps minus the same controller's
no-fault steps on the same seed and target; class ``none`` is always run for this); then the
acceptance checks.

    python benchmarks/servo_faults.py [--seeds 3] [--first-seed 0] [--targets 5] [--rig two-camera|six-camera] [--json FILE]
                                      [--scenarios learned fresh_model] [--faults ...] [--unchecked]
                                      [--markdown] [--lag-fractions 0.3 0.8 ...]

``--markdown`` also prints the per-scenario tables of docs/servo.md ("The fault experiment");
``--lag-fractions`` adds a ``robot_lag_N%`` class per covered fraction (from the first correction
on, like ``robot_lag_50%``) to the classes run.
"""

from __future__ import annotations

import argparse
import json
import time

from finepose.experiments.faults import FAULT_CLASSES, SCENARIOS, run_fault_experiment


def _error_cell(d) -> str:
    if d["mean_error_um"] > 1000.0:  # the first move failed: the arm still stands at the previous target
        return f"{d['mean_error_um'] / 1e3:.1f} mm (arm not moved)"
    return f"{d['mean_error_um']:.1f} ({d['max_error_um']:.1f})"


def markdown_tables(summary) -> str:
    """The fault tables of docs/servo.md, one per scenario."""
    lines = []
    for scenario, faults in summary.items():
        lines += ["", f"Scenario `{scenario}`:", "",
                  "| fault | controller | false conv. | steps mean (max) | re-meas. | true µm mean (max) | statuses |",
                  "| --- | --- | ---: | ---: | ---: | ---: | --- |"]
        for fault, per in faults.items():
            for i, c in enumerate(("paper", "finepose")):
                d = per[c]
                st = ", ".join(f"{k} {v}" for k, v in sorted(d["statuses"].items(), key=lambda kv: -kv[1]))
                lines.append(f"| {fault if i == 0 else ''} | {c} | {d['false_converged']} | "
                             f"{d['mean_steps']:.2f} ({d['max_steps']}) | {d['remeasurements']} | {_error_cell(d)} | {st} |")
    return "\n".join(lines)


def _x(v) -> str:
    return "n/a" if v is None else f"{v:+.2f}"


def steps_markdown(steps) -> str:
    """The step comparisons of docs/servo.md, one table per scenario."""
    lines = []
    for scenario, faults in steps.items():
        lines += ["", f"Scenario `{scenario}`, correction steps per target:", "",
                  "| fault | paper | finepose | finepose ≤ paper | paper extra | finepose extra | finepose ≤ paper |",
                  "| --- | ---: | ---: | :---: | ---: | ---: | :---: |"]
        for fault, d in faults.items():
            ok = "n/a" if d["extra_ok"] is None else ("yes" if d["extra_ok"] else "**no**")
            lines.append(f"| {fault} | {d['paper_steps']:.2f} | {d['finepose_steps']:.2f} | "
                         f"{'yes' if d['steps_ok'] else '**no**'} | {_x(d['paper_extra'])} | "
                         f"{_x(d['finepose_extra'])} | {ok} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="number of seeds")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    ap.add_argument("--targets", type=int, default=5)
    ap.add_argument("--rig", default="two-camera", choices=("two-camera", "six-camera"))
    ap.add_argument("--faults", nargs="*", default=None, choices=list(FAULT_CLASSES))
    ap.add_argument("--scenarios", nargs="*", default=None, choices=list(SCENARIOS))
    ap.add_argument("--unchecked", action="store_true",
                    help="run the loop without the issue-18 checks (stamps, motion test, change detection)")
    ap.add_argument("--json", default=None, help="write every trial to this file")
    ap.add_argument("--markdown", action="store_true", help="also print the tables of docs/servo.md")
    ap.add_argument("--lag-fractions", nargs="*", type=float, default=(),
                    help="also run a robot_lag class per covered fraction (0 < f < 1)")
    args = ap.parse_args()
    faults = list(FAULT_CLASSES) if args.faults is None else list(args.faults)
    if "none" not in faults:  # the fault-induced extra steps are counted against the no-fault trials
        faults.insert(0, "none")
    for f in args.lag_fractions:
        if not 0.0 < f < 1.0:
            ap.error(f"--lag-fractions: {f} is not a fraction between 0 and 1")
        name = f"robot_lag_{f * 100:g}%"
        FAULT_CLASSES.setdefault(name, {"kind": "robot_lag", "lag_fraction": f, "after_measurements": 1})
        if name not in faults:
            faults.append(name)
    t0 = time.perf_counter()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    out = run_fault_experiment(seeds=seeds, rig=args.rig, targets=args.targets, faults=faults,
                               scenarios=tuple(args.scenarios or SCENARIOS), checks=not args.unchecked)
    print(("UNCHECKED loop (no stamps, no motion test, no change detection); " if args.unchecked else "")
          + f"{args.rig}: seeds {seeds[0]}-{seeds[-1]}, {args.targets} targets of the 20 mm cube, "
          f"{len(out['trials'])} trials, {time.perf_counter() - t0:.0f} s")
    print(f"{'fault':<24} {'controller':<9} {'n':>3} {'false conv':>10} {'escaped':>7} {'unsafe':>6} "
          f"{'mean steps':>10} {'max':>4} {'remeas':>6} {'mean um':>8} {'max um':>8}  statuses")
    for scenario, faults in out["summary"].items():
        print(f"-- scenario {scenario}")
        for fault, per in faults.items():
            for c in ("paper", "finepose"):
                d = per[c]
                st = ", ".join(f"{k} {v}" for k, v in sorted(d["statuses"].items(), key=lambda kv: -kv[1]))
                print(f"{fault:<24} {c:<9} {d['trials']:>3} {d['false_converged']:>10} {d['escaped']:>7} "
                      f"{d['unsafe_commands']:>6} {d['mean_steps']:>10.2f} {d['max_steps']:>4} "
                      f"{d['remeasurements']:>6} {d['mean_error_um']:>8.1f} {d['max_error_um']:>8.1f}  {st}")
    print("\nCorrection steps per target, finepose against paper: raw means, and fault-induced extra steps "
          "(the class's steps minus the same controller's no-fault steps, paired by seed and target; "
          "a negative mean extra counts as none in the verdict)")
    print(f"{'scenario':<12} {'fault':<24} {'paper':>6} {'finep.':>6} {'ok':>3}  "
          f"{'paper+':>7} {'finep.+':>7} {'ok':>3}")
    worse, worse_x = [], []
    for scenario, faults in out["steps"].items():
        for fault, d in faults.items():
            ok_x = "n/a" if d["extra_ok"] is None else ("yes" if d["extra_ok"] else "NO")
            print(f"{scenario:<12} {fault:<24} {d['paper_steps']:>6.2f} {d['finepose_steps']:>6.2f} "
                  f"{'yes' if d['steps_ok'] else 'NO':>3}  {_x(d['paper_extra']):>7} {_x(d['finepose_extra']):>7} "
                  f"{ok_x:>3}")
            if not d["steps_ok"]:
                worse.append(f"{scenario}/{fault} ({d['finepose_steps']:.2f} > {d['paper_steps']:.2f})")
            if d["extra_ok"] is False:
                worse_x.append(f"{scenario}/{fault} ({d['finepose_extra']:+.2f} > {d['paper_extra']:+.2f})")
    tr = out["trials"]
    fc = sum(r["false_converged"] for r in tr)
    esc = sum(bool(r["escaped"]) for r in tr)
    uns = sum(r["unsafe_commands"] for r in tr)
    print(f"false converged: {fc}   escaped exceptions: {esc}   unsafe commands: {uns} "
          f"(of {sum(r['commands'] for r in tr)} commands)")
    steps: dict = {}
    for r in tr:
        steps.setdefault((r["scenario"], r["fault"], r["seed"], r["target"]), {})[r["controller"]] = r["steps"]
    more: dict = {}
    for (sc, f, _, _), v in steps.items():
        if sc == "learned" and v["finepose"] > v["paper"]:
            more[f] = more.get(f, 0) + 1
    if "learned" in out["steps"]:
        print("scenario learned, trials where finepose made more corrections than paper on the same target: "
              + (", ".join(f"{f} {n}" for f, n in more.items()) or "none"))
    for sc in out["steps"]:
        bad = [w for w in worse if w.startswith(sc + "/")]
        bad_x = [w for w in worse_x if w.startswith(sc + "/")]
        print(f"scenario {sc}: finepose needs no more mean steps than paper on every class: "
              + ("yes" if not bad else "NO: " + "; ".join(bad)))
        print(f"scenario {sc}: finepose needs no more fault-induced extra steps than paper on every class: "
              + ("yes" if not bad_x else "NO: " + "; ".join(bad_x)))
    if args.markdown:
        print(markdown_tables(out["summary"]))
        print(steps_markdown(out["steps"]))
    if args.json:
        from finepose.utils import atomic_write

        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
