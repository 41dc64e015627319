"""Helpers of the robot tests (fixture ``rh``): an independent OPW chain and a batched numeric IK."""

from __future__ import annotations

import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from finepose.geometry import rotvec_from_matrix


def elementary_chain(arm, q, masses_out=None):
    """T_base_flange of one joint vector by multiplying elementary transforms built with scipy.

    An implementation independent of finepose.robot: Rz(th1) Tr(a1,b,c1) Ry(th2) Tr(0,0,c2)
    Ry(th3) Tr(a2,0,c3) Rz(th4) Ry(th5) Rz(th6) Tr(0,0,c4), th = sign*q - offset. If
    ``masses_out`` is a list, the centre of mass of each link (frame after joint i) is appended.
    """
    th = np.asarray(q) * arm.signs - arm.offsets

    def rot(axis, angle):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(angle * np.array({"y": [0, 1, 0], "z": [0, 0, 1]}[axis])).as_matrix()
        return T

    def tr(x, y, z):
        T = np.eye(4)
        T[:3, 3] = (x, y, z)
        return T

    steps = [
        (None, "z"),
        ((arm.a1, arm.b, arm.c1), "y"),
        ((0, 0, arm.c2), "y"),
        ((arm.a2, 0, arm.c3), "z"),
        (None, "y"),
        (None, "z"),
    ]
    T = np.eye(4)
    for j, (pre, axis) in enumerate(steps):
        if pre is not None:
            T = T @ tr(*pre)
        T = T @ rot(axis, th[j])
        if masses_out is not None:
            masses_out.append(T[:3, :3] @ arm.link_coms[j] + T[:3, 3])
    return T @ tr(0, 0, arm.c4) @ arm.T_link6_flange


def pose_residual(arm, q, T):
    """(rotation vector of R_T^T R(q), p(q) - p_T) for joint stacks ``q`` (..., 6)."""
    Tq = arm.forward(q)
    rv = rotvec_from_matrix(np.swapaxes(T[:3, :3], -1, -2) @ Tq[..., :3, :3])
    return np.concatenate([rv, Tq[..., :3, 3] - T[:3, 3]], axis=-1)


def numeric_ik_all(arm, T, seeds, *, iters=60, h=1e-7):
    """Levenberg-Marquardt from many seeds at once (numerical Jacobian); returns (q, residual norm)."""
    q = np.array(seeds, dtype=float)
    lam = np.full(len(q), 1e-2)
    r = pose_residual(arm, q, T)
    cost = np.sum(r * r, -1)
    E = np.eye(6) * h
    for _ in range(iters):
        J = (pose_residual(arm, q[:, None, :] + E, T) - pose_residual(arm, q[:, None, :] - E, T)) / (2 * h)
        J = np.swapaxes(J, 1, 2)  # (S, residual, parameter)
        JtJ = np.swapaxes(J, 1, 2) @ J
        g = np.einsum("sij,si->sj", J, r)
        dq = -np.linalg.solve(JtJ + lam[:, None, None] * np.eye(6), g[..., None])[..., 0]
        rn = pose_residual(arm, q + dq, T)
        cn = np.sum(rn * rn, -1)
        acc = cn < cost
        q = np.where(acc[:, None], q + dq, q)
        r = np.where(acc[:, None], rn, r)
        cost = np.where(acc, cn, cost)
        lam = np.clip(np.where(acc, lam / 3, lam * 3), 1e-12, 1e8)
    return q, np.sqrt(cost)


def angdiff(a, b):
    """Elementwise angle difference wrapped to [-pi, pi]."""
    return np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))


def distinct_in_limits(arm, q, res, *, tol=1e-10):
    """Distinct (modulo 2 pi per joint) converged solutions that fit the joint limits."""
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    sols = []
    for x, rr in zip(q, res):
        if rr > tol:
            continue
        x = x.copy()
        ok = True
        for j in range(6):
            cands = [x[j] + 2 * np.pi * k for k in range(-3, 4) if lo[j] <= x[j] + 2 * np.pi * k <= hi[j]]
            if not cands:
                ok = False
                break
            x[j] = cands[0]
        if ok and not any(np.max(np.abs(angdiff(x, s))) < 1e-6 for s in sols):
            sols.append(x)
    return sols


@pytest.fixture
def rh():
    """The helper functions of this file (tests run with --import-mode=importlib)."""
    return types.SimpleNamespace(
        elementary_chain=elementary_chain,
        pose_residual=pose_residual,
        numeric_ik_all=numeric_ik_all,
        angdiff=angdiff,
        distinct_in_limits=distinct_in_limits,
    )
