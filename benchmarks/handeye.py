"""A X = Y B accuracy and speed: finepose.solve_axyb against cv2.calibrateRobotWorldHandEye.

Many seeded trials of noisy robot (A) and sensor (B) poses; errors of X and Y against truth in
rotation (deg) and translation (mm), the median over trials, and the ratio finepose / OpenCV
(< 1: finepose more accurate). Run ``python benchmarks/handeye.py [--quick]``.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from finepose.calibration import solve_axyb
from finepose.geometry import invert, matrix_from_rotvec, rotation_angle_between, transform_from, transform_from_rotvec


def trial(rng, J, rot_sigma, t_sigma):
    X = transform_from_rotvec(rng.normal(size=3), rng.normal(scale=0.1, size=3))  # T_flange_target
    Y = transform_from_rotvec(rng.normal(size=3), rng.normal(scale=1.0, size=3))  # T_base_sensor
    A = transform_from_rotvec(rng.normal(scale=0.8, size=(J, 3)), rng.normal(scale=0.4, size=(J, 3)))
    B = invert(Y) @ A @ X

    def noisy(T):
        return transform_from(matrix_from_rotvec(rng.normal(scale=rot_sigma, size=(J, 3))) @ T[:, :3, :3],
                              T[:, :3, 3] + rng.normal(scale=t_sigma, size=(J, 3)))

    return noisy(A), noisy(B), X, Y


def errors(Xh, Yh, X, Y):
    return (np.rad2deg(rotation_angle_between(Xh, X)), np.linalg.norm(Xh[:3, 3] - X[:3, 3]) * 1e3,
            np.rad2deg(rotation_angle_between(Yh, Y)), np.linalg.norm(Yh[:3, 3] - Y[:3, 3]) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    n_trials = 40 if args.quick else 300
    J, rot_sigma, t_sigma = 20, np.deg2rad(0.05), 0.2e-3
    rng = np.random.default_rng(12345)
    solvers = {
        "finepose refine": lambda A, B: solve_axyb(A, B, method="refine")[:2],
        "finepose shah": lambda A, B: solve_axyb(A, B, method="shah")[:2],
        "finepose li": lambda A, B: solve_axyb(A, B, method="li")[:2],
    }
    for name, flag in (("opencv shah", cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH), ("opencv li", cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI)):
        def cv(A, B, flag=flag):
            R1, t1, R2, t2 = cv2.calibrateRobotWorldHandEye(
                list(A[:, :3, :3]), [t.reshape(3, 1) for t in A[:, :3, 3]],
                list(B[:, :3, :3]), [t.reshape(3, 1) for t in B[:, :3, 3]], method=flag)
            return transform_from(R1, t1.ravel()), transform_from(R2, t2.ravel())  # base2world = X, gripper2cam = Y
        solvers[name] = cv
    errs = {k: [] for k in solvers}
    times = {k: 0.0 for k in solvers}
    for _ in range(n_trials):
        A, B, X, Y = trial(rng, J, rot_sigma, t_sigma)
        for k, f in solvers.items():
            t0 = time.perf_counter()
            Xh, Yh = f(A, B)
            times[k] += time.perf_counter() - t0
            errs[k].append(errors(Xh, Yh, X, Y))
    med = {k: np.median(np.array(v), axis=0) for k, v in errs.items()}
    print(f"{n_trials} trials, J = {J} poses, noise on A and B: {np.rad2deg(rot_sigma):.3f} deg, {t_sigma * 1e3:.2f} mm per axis")
    print(f"{'solver':<18}{'X rot deg':>11}{'X t mm':>9}{'Y rot deg':>11}{'Y t mm':>9}{'ms/solve':>10}")
    for k in solvers:
        m = med[k]
        print(f"{k:<18}{m[0]:>11.5f}{m[1]:>9.4f}{m[2]:>11.5f}{m[3]:>9.4f}{times[k] / n_trials * 1e3:>10.2f}")
    print()
    print("ratio of median errors finepose refine / OpenCV (<= 1: at least as accurate)")
    print(f"{'baseline':<18}{'X rot':>9}{'X t':>9}{'Y rot':>9}{'Y t':>9}{'time':>9}")
    for base in ("opencv shah", "opencv li"):
        r = med["finepose refine"] / med[base]
        print(f"{base:<18}{r[0]:>9.3f}{r[1]:>9.3f}{r[2]:>9.3f}{r[3]:>9.3f}{times['finepose refine'] / times[base]:>9.1f}")


if __name__ == "__main__":
    main()
