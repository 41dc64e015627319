"""Registration benchmark: finepose vs a networkx max-clique matcher vs seed 000's Appendix A.

For n = 10, 20, 30 reference markers on a 100 x 75 x 10 mm plate, 20 % missing,
5 spurious points, 15 µm RMS point noise and a 50 µm tolerance, each method runs
on the same trials in the same process. A trial is correct when the returned
correspondences are exactly the true ones (every seen marker, no spurious point)
— for the baselines, when every returned pair is true and the pose error at the
markers is below 4x the noise. Layouts that finepose reports as ambiguous are
counted separately (they are the layouts where any answer would be a guess).

    python benchmarks/registration.py [--trials 200] [--quick]
"""

from __future__ import annotations

import argparse
import time

import networkx as nx
import numpy as np
from scipy.spatial.distance import pdist, squareform

from finepose.errors import AmbiguousRegistrationError, RegistrationError
from finepose.geometry import apply, kabsch, transform_from_rotvec
from finepose.registration import register_markers, register_markers_appendix_a
from finepose.sim.layouts import observe_points, plate_layout

TOL = 5e-5
NOISE = 1.5e-5


def networkx_max_clique(P, Q, tol):
    """Baseline: the full correspondence graph (every (i, k) node) and networkx's exact max clique."""
    DQ, DP = squareform(pdist(Q)), squareform(pdist(P))
    m, n = DQ.shape[0], DP.shape[0]
    ia, ka = np.divmod(np.arange(m * n), n)
    A = np.abs(DQ[ia[:, None], ia[None, :]] - DP[ka[:, None], ka[None, :]]) < tol
    A &= (ia[:, None] != ia[None, :]) & (ka[:, None] != ka[None, :])
    G = nx.Graph()
    G.add_nodes_from(range(m * n))
    G.add_edges_from(zip(*np.nonzero(np.triu(A))))
    clique, _ = nx.max_weight_clique(G, weight=None)
    pairs = np.column_stack([ia[clique], ka[clique]])
    fit = kabsch(Q[pairs[:, 0]], P[pairs[:, 1]])
    return fit.T, pairs


def _correct(pairs, T_ref_meas, truth, P, T_true, exact: bool) -> bool:
    got = {int(i): int(k) for i, k in pairs}
    if any(truth[i] != k for i, k in got.items()):
        return False
    if exact and len(got) != int(np.sum(truth >= 0)):
        return False
    err = np.linalg.norm(apply(T_ref_meas @ T_true, P) - P, axis=1).max()
    return bool(err < 4 * NOISE)


def run(n: int, trials: int, rng, *, n_spurious: int = 5, missing: float = 0.2) -> dict:
    stats = {k: {"ok": 0, "times": [], "errors": 0} for k in ("finepose", "networkx", "appendix_a")}
    ambiguous = 0
    done = 0
    for _ in range(trials):
        P, _ = plate_layout(n, rng=rng)
        T_meas_sample = transform_from_rotvec(rng.normal(size=3), rng.uniform(-0.3, 0.3, 3) + [0, 0, 1.0])
        Q, truth = observe_points(P, T_meas_sample, missing=missing, n_spurious=n_spurious, noise=NOISE, rng=rng)
        t0 = time.perf_counter()
        try:
            r = register_markers(P, Q, TOL)
            stats["finepose"]["times"].append(time.perf_counter() - t0)
            stats["finepose"]["ok"] += _correct(r.pairs, r.T_ref_meas, truth, P, T_meas_sample, True)
        except AmbiguousRegistrationError:
            ambiguous += 1
            continue
        except RegistrationError:
            stats["finepose"]["times"].append(time.perf_counter() - t0)
            stats["finepose"]["errors"] += 1
        done += 1
        for name, fn in (("networkx", networkx_max_clique), ("appendix_a", register_markers_appendix_a)):
            t0 = time.perf_counter()
            try:
                out = fn(P, Q, TOL)
                T, pairs = (out.T_ref_meas, out.pairs) if name == "appendix_a" else out
                stats[name]["times"].append(time.perf_counter() - t0)
                stats[name]["ok"] += _correct(pairs, T, truth, P, T_meas_sample, name == "networkx")
            except Exception:  # noqa: BLE001 - a baseline failing counts as a miss
                stats[name]["times"].append(time.perf_counter() - t0)
                stats[name]["errors"] += 1
    return {"n": n, "trials": done, "ambiguous": ambiguous, "stats": stats}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--quick", action="store_true", help="20 trials per size")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    trials = 20 if args.quick else args.trials
    rng = np.random.default_rng(args.seed)
    for title, n_spurious in (("5 spurious points", 5), ("stress: 15 spurious points", 15)):
        print(f"\nregistration benchmark ({title}): 20 % missing, noise {NOISE * 1e6:.0f} um RMS, tolerance "
              f"{TOL * 1e6:.0f} um, {trials} trials per n")
        _table(trials, rng, n_spurious)


def _table(trials, rng, n_spurious) -> None:
    print(f"{'n':>3} {'method':<11} {'correct':>9} {'errors':>6} {'median ms':>10} {'p95 ms':>8} {'time ratio':>10}")
    for n in (10, 20, 30):
        res = run(n, trials, rng, n_spurious=n_spurious)
        med = {k: np.median(v["times"]) * 1e3 for k, v in res["stats"].items()}
        for name, s in res["stats"].items():
            rate = 100.0 * s["ok"] / max(res["trials"], 1)
            p95 = np.percentile(s["times"], 95) * 1e3
            print(f"{n:>3} {name:<11} {rate:>8.1f}% {s['errors']:>6} {med[name]:>10.3f} {p95:>8.3f} "
                  f"{med[name] / med['finepose']:>9.1f}x")
        print(f"{'':>3} ({res['ambiguous']} of {trials} layouts reported ambiguous by finepose, excluded)")


if __name__ == "__main__":
    main()
