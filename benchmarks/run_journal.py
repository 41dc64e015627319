"""Journal overhead of ``finepose run``: the same twin run with the SQLite journal on disk (WAL,
synchronous=FULL, the lock, the twin's state file) and with an in-memory SQLite journal, side by
side in one process, alternating, same seed. Prints both times and the ratio (goal: overhead
≤ 5 % of the run's time, issue 15).

    PYTHONPATH=src python benchmarks/run_journal.py [--points 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from finepose.run import RunConfig, start_run, twin_state_path
from finepose.run.plan import plan_from_dict
from finepose.run.twin import make_twin_plan, twin_scene_config
from finepose.sim.scene import Scene


def _fsync_ms(folder) -> float:
    fd = os.open(os.path.join(folder, "fsync.probe"), os.O_RDWR | os.O_CREAT)
    t = time.perf_counter()
    for _ in range(20):
        os.write(fd, b"x" * 4096)
        os.fsync(fd)
    os.close(fd)
    return (time.perf_counter() - t) / 20 * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    plan = plan_from_dict(make_twin_plan(Scene(twin_scene_config(None), seed=args.seed), args.points, rng=1))
    cfg = RunConfig()
    times = {"disk": [], "memory": []}
    writes, commit_s = {}, {"disk": [], "memory": []}
    with tempfile.TemporaryDirectory() as d:
        print(f"fsync latency here: {_fsync_ms(d):.2f} ms")
        for k in range(args.repeats):
            for mode in ("memory", "disk"):
                path = ":memory:" if mode == "memory" else str(Path(d) / f"run{k}.db")
                t = time.perf_counter()
                # both modes keep the twin's physical state file (twin, not journal, cost)
                out, j = start_run(plan, path, seed=args.seed, config=cfg,
                                   twin_state_path=twin_state_path(str(Path(d) / f"twin{k}{mode}.db")))
                times[mode].append(time.perf_counter() - t)
                writes[mode] = j.writes
                commit_s[mode].append(j.commit_seconds)
                assert out.state == "completed", out
                j.close()
    med = {m: min(v) for m, v in times.items()}  # least disturbed by other load on the machine
    over = med["disk"] / med["memory"] - 1.0
    c = {m: statistics.median(v) for m, v in commit_s.items()}
    direct = (c["disk"] - c["memory"]) / med["memory"]
    print(json.dumps({"points": args.points, "repeats": args.repeats, "commits": writes,
                      "seconds": {m: [round(x, 3) for x in v] for m, v in times.items()},
                      "fastest_s": {m: round(v, 3) for m, v in med.items()},
                      "commit_seconds_median": {m: round(v, 3) for m, v in c.items()}}, indent=1))
    spread = max(times["memory"]) / min(times["memory"]) - 1.0
    print(f"time inside journal commits: disk {c['disk']:.3f} s vs memory {c['memory']:.3f} s -> "
          f"{100 * direct:.1f} % of the run (direct measure, insensitive to the machine's other load; "
          f"goal <= 5 %): {'met' if direct <= 0.05 else 'NOT met'}")
    print(f"journal on disk vs in memory (fastest of {args.repeats}): {med['disk']:.2f} s vs {med['memory']:.2f} s "
          f"-> {100 * over:+.1f} % end to end, {'within' if over <= 0.05 else 'beyond'} 5 %; the in-memory runs "
          f"alone spread by {100 * spread:.0f} % here, so this line resolves the overhead only on a quiet machine")


if __name__ == "__main__":
    main()
