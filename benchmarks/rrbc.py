"""RRBC speed on seed 001's 3 234 poses (66 targets x 49) and the Table-1 rows on the twin.

Baseline: a direct per-target, per-fiducial Python loop of Eqs. (4)-(15) on the same data (the
way the equations read). Acceptance: fit + correction of 3 234 poses in < 1 s.
Run ``python benchmarks/rrbc.py [--quick]`` (``--quick`` skips the sensor table).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from finepose.calibration import solve_axyb
from finepose.compensation import RRBC
from finepose.experiments import rrbc as ex
from finepose.experiments.rrbc import TABLE1, default_config, run_rrbc_experiment
from finepose.geometry import invert, project_to_so3, rotation_angle
from finepose.metrics import pose_from_markers
from finepose.sim.sensors import sensor_model


def data(seed=0):
    cfg = default_config("motion-capture")  # 66 targets x 48 fiducials
    rng = np.random.default_rng(seed)
    robot = ex.simulated_robot(cfg)
    sen = sensor_model("motion-capture")
    q_t = ex._sample_joints(robot, cfg.n_targets, rng, 10.0)
    q_f = (q_t[:, None, :] + ex._fiducial_offsets(cfg.n_fiducials)).reshape(-1, 6)
    A_t, P_t = ex._measure(robot, sen, q_t, ex._MARKERS["motion-capture"], rng)
    A_f, P_f = ex._measure(robot, sen, q_f, ex._MARKERS["motion-capture"], rng)
    nb = np.arange(len(q_f)).reshape(cfg.n_targets, cfg.n_fiducials)
    return A_t, pose_from_markers(P_t), q_t, A_f, pose_from_markers(P_f), q_f, nb


def loop_rrbc(A_t, B_t, q_t, A_f, B_f, q_f, nb):
    X, Y, _ = solve_axyb(A_f, B_f, method="shah")
    Xi = invert(X)
    rho, dlt = [], []
    for k in range(len(q_t)):
        Ls, ls, w = [], [], []
        for j in nb[k]:
            Tt = Y @ B_f[j] @ Xi
            Ls.append(A_f[j, :3, :3] @ Tt[:3, :3].T)
            ls.append(A_f[j, :3, 3] - Tt[:3, 3])
            w.append(1.0 / np.sqrt(np.sum((q_t[k] - q_f[j]) ** 2)))
        w = np.array(w) / np.sum(w)
        La = project_to_so3(sum(wi * L for wi, L in zip(w, Ls)))
        la = sum(wi * l for wi, l in zip(w, ls))
        Tt = Y @ B_t[k] @ Xi
        rho.append(rotation_angle(La @ Tt[:3, :3] @ A_t[k, :3, :3].T))
        dlt.append(np.linalg.norm(Tt[:3, 3] + la - A_t[k, :3, 3]))
    return np.array(rho), np.array(dlt)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    A_t, B_t, q_t, A_f, B_f, q_f, nb = data()
    n = len(A_t) + len(A_f)
    reps = 3 if args.quick else 10
    t_vec = []
    for _ in range(reps):
        t0 = time.perf_counter()
        res = RRBC.fit(A_f, B_f, q_f, method="shah").evaluate(A_t, B_t, q_t, neighbours=nb)
        t_vec.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    rho_l, dlt_l = loop_rrbc(A_t, B_t, q_t, A_f, B_f, q_f, nb)
    t_loop = time.perf_counter() - t0
    assert np.allclose(rho_l, res.rho_cor, atol=1e-9) and np.allclose(dlt_l, res.delta_cor, atol=1e-12)
    tv = min(t_vec)
    print(f"RRBC fit (Shah A X = Y B) + correction of {n} poses ({len(A_t)} targets x {nb.shape[1] + 1})")
    print(f"{'implementation':<26}{'time s':>10}{'ratio':>8}")
    print(f"{'finepose (vectorised)':<26}{tv:>10.4f}{1.0:>8.2f}")
    print(f"{'direct loop (baseline)':<26}{t_loop:>10.4f}{t_loop / tv:>8.1f}")
    print(f"acceptance < 1 s: {'PASS' if tv < 1.0 else 'FAIL'} ({tv:.3f} s); results identical to the loop")
    if args.quick:
        return
    print()
    print(f"{'source':<24}{'d_unc mm':>9}{'d_cor mm':>9}{'g_pos':>7}{'r_unc deg':>10}{'r_cor deg':>10}{'g_ang':>7}")
    for name, r in TABLE1.items():
        print(f"{'paper ' + name.split(' ')[0]:<24}{r['median_pos_unc_mm']:>9.3f}{r['median_pos_cor_mm']:>9.3f}"
              f"{r['gamma_pos']:>7.0%}{r['median_ang_unc_deg']:>10.3f}{r['median_ang_cor_deg']:>10.3f}{r['gamma_ang']:>7.0%}")
    for s in ("ideal", "laser-tracker", "motion-capture"):
        r = run_rrbc_experiment(s, seed=0).row()
        print(f"{'twin ' + s:<24}{r['median_pos_unc_mm']:>9.3f}{r['median_pos_cor_mm']:>9.3f}{r['gamma_pos']:>7.1%}"
              f"{r['median_ang_unc_deg']:>10.3f}{r['median_ang_cor_deg']:>10.3f}{r['gamma_ang']:>7.1%}")


if __name__ == "__main__":
    main()
