"""IK throughput: closed-form OPW (all 8 branches, vectorised) against a numeric IK baseline.

The baseline is what a generic optimisation-based solver does (SScanSS 2's IK, for instance):
``scipy.optimize.least_squares`` on the 6-vector (rotation-vector error, position error) from the
nominal seed (the arm's home joints), bounded by the joint limits; it returns one solution per
pose, or none when it does not converge. Both run in this process on one core.

    python benchmarks/kinematics.py [--quick] [--arm tx2-60l] [--error-model]

``--error-model`` also prints what the default error model gives on every preset (the numbers
quoted in docs/robot.md): absolute position/orientation error over poses uniform in the joint
ranges, each source alone, and the ISO 9283 repeatability measured on the simulator.
"""

from __future__ import annotations

import os

# One core: pin the BLAS/OpenMP pools before numpy loads (OPENBLAS_CORETYPE is left alone).
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from finepose.geometry import rotation_angle_between, rotvec_from_matrix  # noqa: E402
from finepose.robot import preset  # noqa: E402


def random_reachable_poses(arm, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``(n, 4, 4)`` from joints drawn uniformly inside the limits, and those joints."""
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    q = rng.uniform(lo, hi, (n, 6))
    return arm.forward(q), q


def numeric_ik(arm, T_target: np.ndarray, q_seed: np.ndarray):
    """One numeric IK solve (baseline). Returns (q, position error m, angle error rad)."""
    R_t, p_t = T_target[:3, :3], T_target[:3, 3]

    def residual(q):
        T = arm.forward(q)
        return np.concatenate([rotvec_from_matrix(R_t.T @ T[:3, :3]), T[:3, 3] - p_t])

    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    x0 = np.clip(q_seed, lo + 1e-9, hi - 1e-9)
    res = least_squares(residual, x0, bounds=(lo, hi), xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=200)
    T = arm.forward(res.x)
    return res.x, float(np.linalg.norm(T[:3, 3] - p_t)), float(rotation_angle_between(T, T_target))


def time_best(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def error_model_table(n_arms: int, n_poses: int) -> None:
    """Absolute error and repeatability of the default error model, measured, per preset."""
    from finepose.robot import ErrorModel, SimulatedRobot, preset_names

    zero = dict(joint_offsets=np.zeros(6), link_errors=np.zeros((6, 6)), compliance=np.zeros(6), backlash=np.zeros(6))
    print(f"default ErrorModel, {n_arms} sampled arms x {n_poses} poses uniform in the joint ranges")
    print(f"{'arm':<16} {'mean mm':>8} {'median':>8} {'p95':>7} {'angle deg':>9} | {'offsets':>7} {'links':>6} "
          f"{'gravity':>7} {'backlash':>8} | {'ISO RP mm':>9}")
    for name in preset_names():
        arm = preset(name)
        q = np.random.default_rng(0).uniform(arm.limits[:, 0], arm.limits[:, 1], (n_poses, 6))
        T = arm.forward(q)
        stats, parts = [], {k: [] for k in zero}
        for seed in range(n_arms):
            em = ErrorModel.sample(arm, rng=seed)
            Tt = em.true_forward(q, approach=np.ones(6))
            e = np.linalg.norm(Tt[:, :3, 3] - T[:, :3, 3], axis=1)
            ang = np.degrees(np.median(rotation_angle_between(Tt, T)))
            stats.append((e.mean(), np.median(e), np.percentile(e, 95), ang))
            for key in zero:
                only = em.replace(**{k: v for k, v in zero.items() if k != key})
                Tk = only.true_forward(q, approach=np.ones(6))
                parts[key].append(np.mean(np.linalg.norm(Tk[:, :3, 3] - T[:, :3, 3], axis=1)))
        s = np.median(np.array(stats), axis=0)
        # ISO 9283 RP: 5 poses around home (160 mm cube diagonal plane), 30 unidirectional cycles.
        robot = SimulatedRobot(arm, rng=1)
        T0 = arm.forward(arm.home)
        rps = []
        for d in ([0, 0, 0], [0.08, 0.08, 0.08], [0.08, -0.08, -0.08], [-0.08, -0.08, 0.08], [-0.08, 0.08, -0.08]):
            Tp = T0.copy()
            Tp[:3, 3] += d
            Ts = Tp.copy()
            Ts[:3, 3] += [0, 0, 0.05]
            P = []
            for _ in range(30):
                robot.move_pose(Ts)
                robot.move_pose(Tp)
                P.append(robot.true_pose()[:3, 3])
            ell = np.linalg.norm(np.array(P) - np.mean(P, axis=0), axis=1)
            rps.append(ell.mean() + 3 * ell.std(ddof=1))
        pm = {k: np.median(v) * 1e3 for k, v in parts.items()}
        print(f"{name:<16} {s[0] * 1e3:>8.3f} {s[1] * 1e3:>8.3f} {s[2] * 1e3:>7.3f} {s[3]:>9.4f} | "
              f"{pm['joint_offsets']:>7.3f} {pm['link_errors']:>6.3f} {pm['compliance']:>7.3f} "
              f"{pm['backlash']:>8.3f} | "
              f"{np.mean(rps) * 1e3:>9.4f}")
    arm = preset("lwr4-j3-locked")
    q = np.random.default_rng(0).uniform(arm.limits[:, 0], arm.limits[:, 1], (n_poses, 6))
    T = arm.forward(q)
    for scale in (1.0, 6.0):
        pe, ae = [], []
        for seed in range(n_arms):
            Tt = ErrorModel.sample(arm, rng=seed, scale=scale).true_forward(q, approach=np.ones(6))
            pe.append(np.median(np.linalg.norm(Tt[:, :3, 3] - T[:, :3, 3], axis=1)))
            ae.append(np.degrees(np.median(rotation_angle_between(Tt, T))))
        print(f"lwr4-j3-locked scale={scale:g}: median position error {np.median(pe) * 1e3:.3f} mm, "
              f"median angle error {np.median(ae):.3f} deg (seed 001 Table 1 A-sim: 9.128 mm, 0.952 deg)")
    print()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer poses (CI smoke run)")
    ap.add_argument("--arm", default="tx2-60l", help="preset (default tx2-60l)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--error-model", action="store_true", help="also print the error-model table")
    args = ap.parse_args(argv)
    if args.error_model:
        error_model_table(5 if args.quick else 20, 300 if args.quick else 2000)

    arm = preset(args.arm)
    rng = np.random.default_rng(args.seed)
    n_fast = 10_000 if args.quick else 100_000
    n_base = 30 if args.quick else 200
    repeats = 3 if args.quick else 5

    T, _ = random_reachable_poses(arm, n_fast, rng)
    arm.inverse(T[:100])  # warm-up
    t_fast = time_best(lambda: arm.inverse(T), repeats)
    Q = arm.inverse(T)
    valid = ~np.isnan(Q[..., 0])
    Tq = arm.forward(np.where(np.isnan(Q), 0.0, Q))
    pos_err = np.linalg.norm(Tq[..., :3, 3] - T[:, None, :3, 3], axis=-1)[valid]
    ang_err = rotation_angle_between(Tq, T[:, None])[valid]
    t_full = time_best(lambda: arm.inverse_solutions(T), max(1, repeats - 2))

    # Per-call latency of one pose (Python overhead dominates here).
    n_single = 200 if args.quick else 1000
    t_single = time_best(lambda: [arm.inverse(T[i]) for i in range(n_single)], 2) / n_single

    # Baseline: numeric least squares from the nominal seed, one pose at a time.
    Tb = T[:n_base]
    t0 = time.perf_counter()
    errs = [numeric_ik(arm, Tb[i], arm.home) for i in range(n_base)]
    t_base = time.perf_counter() - t0
    pe = np.array([e[1] for e in errs])
    ae = np.array([e[2] for e in errs])
    conv_tight = np.mean((pe < 1e-9) & (ae < 1e-9))
    conv_loose = np.mean((pe < 1e-6) & (ae < 1e-6))

    rate_fast = n_fast / t_fast
    rate_full = n_fast / t_full
    rate_base = n_base / t_base
    print(f"arm {arm.name}; {n_fast} random reachable poses (joints uniform in the limits); one core")
    print(f"{'method':<52} {'poses/s':>12} {'ratio':>10}")
    print(f"{'numeric least_squares from home seed (1 branch)':<52} {rate_base:>12,.0f} {1.0:>10.1f}")
    print(f"{'OPW closed form, all 8 branches: arm.inverse':<52} {rate_fast:>12,.0f} {rate_fast / rate_base:>10.0f}")
    print(f"{'OPW with flags: arm.inverse_solutions':<52} {rate_full:>12,.0f} {rate_full / rate_base:>10.0f}")
    print(f"{'OPW one pose per call (latency {:.1f} us)'.format(t_single * 1e6):<52} {1 / t_single:>12,.0f} "
          f"{(1 / t_single) / rate_base:>10.0f}")
    print()
    print(f"closed form: {valid.sum()} valid branches ({valid.sum() / n_fast:.2f} per pose), "
          f"max FK(IK) error {pos_err.max():.2e} m, {ang_err.max():.2e} rad")
    print(f"baseline ({n_base} poses): converged to 1e-9 m/rad {conv_tight:.1%}, to 1e-6 {conv_loose:.1%}; "
          f"median error {np.median(pe):.2e} m, {np.median(ae):.2e} rad; {t_base / n_base * 1e3:.1f} ms per pose")
    goal_rate = rate_fast >= 200_000
    goal_ratio = rate_fast / rate_base >= 1000
    print(f"goal >= 200000 poses/s: {'met' if goal_rate else 'MISSED'} ({rate_fast:,.0f}); "
          f">= 1000x baseline: {'met' if goal_ratio else 'MISSED'} ({rate_fast / rate_base:,.0f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
