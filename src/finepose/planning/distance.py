"""Closed-form distances of segments to boxes and to segments, batched (numpy), metres.

A capsule is a segment grown by its radius, so capsule-box and capsule-capsule distances are
these minus the radii. They replace one fcl query per pair and node in the planner's collision
world (:mod:`.world`) where the bodies are capsules; fcl stays the reference (the tests compare).

* :func:`segment_box_distance`: the squared distance of ``p(t) = P0 + t D`` to an axis-aligned
  box ``[-h, h]`` is convex and piecewise quadratic in ``t``, with breakpoints where a coordinate
  crosses a face plane (at most 6). On each piece the set of violated faces is fixed, so its
  minimum is the clamped vertex of one quadratic; the smallest over the pieces and the
  breakpoints is the exact distance (0 when the segment enters the box).
* :func:`segment_segment_distance`: the closest points of two segments (Ericson, *Real-Time
  Collision Detection*, 5.1.9), and, for (near-)parallel segments where that is ill-conditioned,
  the four end-point-to-segment distances; the smallest.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["segment_box_distance", "segment_segment_distance", "point_segment_distance", "pair_bounds"]


def segment_box_distance(P0: np.ndarray, P1: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Distance (...,) of segments ``P0 -> P1`` (..., 3) to the boxes ``[-h, h]`` (..., 3) (box frame)."""
    P0, P1, h = np.broadcast_arrays(np.asarray(P0, float), np.asarray(P1, float), np.asarray(h, float))
    lead = P0.shape[:-1]
    P0, P1, h = P0.reshape(-1, 3), P1.reshape(-1, 3), h.reshape(-1, 3)
    D = P1 - P0
    with np.errstate(divide="ignore", invalid="ignore"):
        tb = np.concatenate([(h - P0) / D, (-h - P0) / D], axis=1)  # (N, 6) face-plane crossings
    tb = np.where(np.isfinite(tb), np.clip(tb, 0.0, 1.0), 0.0)
    N = len(P0)
    T = np.sort(np.concatenate([np.zeros((N, 1)), np.ones((N, 1)), tb], axis=1), axis=1)  # (N, 8)
    ta, tc = T[:, :-1], T[:, 1:]
    mid = 0.5 * (ta + tc)  # (N, 7): one point inside each piece
    Pm = P0[:, None] + mid[..., None] * D[:, None]
    hh = h[:, None]
    s = np.where(Pm > hh, 1.0, np.where(Pm < -hh, -1.0, 0.0))  # violated face per axis on the piece
    Da = np.where(s != 0, D[:, None], 0.0)
    A = np.sum(Da * Da, axis=-1)
    B = np.sum(Da * (P0[:, None] - s * hh), axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        tv = np.where(A > 0, -B / np.where(A > 0, A, 1.0), mid)
    tv = np.clip(tv, ta, tc)
    cand = np.concatenate([T, tv], axis=1)  # (N, 15)
    Pc = P0[:, None] + cand[..., None] * D[:, None]
    g = np.maximum(np.abs(Pc) - hh, 0.0)
    return np.sqrt(np.min(np.sum(g * g, axis=-1), axis=1)).reshape(lead)


def point_segment_distance(X: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance (...,) of points X (..., 3) to the segments A -> B (..., 3)."""
    d = B - A
    dd = np.sum(d * d, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dd > 0, np.sum((X - A) * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(X - (A + t[..., None] * d), axis=-1)


def segment_segment_distance(P1: np.ndarray, Q1: np.ndarray, P2: np.ndarray, Q2: np.ndarray) -> np.ndarray:
    """Distance (...,) between the segments ``P1 -> Q1`` and ``P2 -> Q2`` (..., 3)."""
    P1, Q1, P2, Q2 = np.broadcast_arrays(*(np.asarray(x, float) for x in (P1, Q1, P2, Q2)))
    d1, d2, r = Q1 - P1, Q2 - P2, P1 - P2
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    denom = a * e - b * b
    safe = lambda x: np.where(x > 0, x, 1.0)  # noqa: E731
    s = np.where(denom > 1e-12 * a * e, np.clip((b * f - c * e) / safe(denom), 0.0, 1.0), 0.0)
    t = np.where(e > 0, (b * s + f) / safe(e), 0.0)
    lo, hi = t < 0.0, t > 1.0
    t = np.clip(t, 0.0, 1.0)
    s = np.where(lo, np.clip(-c / safe(a), 0.0, 1.0), np.where(hi, np.clip((b - c) / safe(a), 0.0, 1.0), s))
    s = np.where(a > 0, s, 0.0)
    t = np.where((a > 0) | (e <= 0), t, np.clip(f / safe(e), 0.0, 1.0))
    d = np.linalg.norm((P1 + s[..., None] * d1) - (P2 + t[..., None] * d2), axis=-1)
    # the end points (exact for parallel segments, where the interior solution is ill-conditioned)
    ends = np.stack([point_segment_distance(P1, P2, Q2), point_segment_distance(Q1, P2, Q2),
                     point_segment_distance(P2, P1, Q1), point_segment_distance(Q2, P1, Q1)], axis=-1)
    return np.minimum(d, np.min(ends, axis=-1))


# --------------------------------------------------------------------------- compiled (numba)
# The same two distances, one pair at a time, and the collision world's batched pair bounds: the
# numpy versions above are the reference the tests compare with. Compiled on first use and cached
# on disk (numba's ``cache=True``).


@njit(cache=True, nogil=True)
def _seg_box(p0x, p0y, p0z, p1x, p1y, p1z, hx, hy, hz):
    """Distance of the segment p0 -> p1 to the box [-h, h] (see :func:`segment_box_distance`)."""
    return _seg_box_w(p0x, p0y, p0z, p1x, p1y, p1z, hx, hy, hz, np.empty(8))


@njit(cache=True, nogil=True)
def _seg_box_w(p0x, p0y, p0z, p1x, p1y, p1z, hx, hy, hz, Ts):
    """:func:`_seg_box` with a scratch array ``Ts`` (8,) for the sorted breakpoints."""
    P0 = (p0x, p0y, p0z)
    D = (p1x - p0x, p1y - p0y, p1z - p0z)
    h = (hx, hy, hz)
    Ts[0], Ts[1] = 0.0, 1.0
    m = 2
    for a in range(3):
        if D[a] != 0.0:
            for sgn in (1.0, -1.0):
                t = min(max((sgn * h[a] - P0[a]) / D[a], 0.0), 1.0)
                k = m  # insertion into the sorted prefix
                while k > 0 and Ts[k - 1] > t:
                    Ts[k] = Ts[k - 1]
                    k -= 1
                Ts[k] = t
                m += 1
    best = np.inf
    for i in range(m):  # the breakpoints
        g2 = 0.0
        for a in range(3):
            v = abs(P0[a] + Ts[i] * D[a]) - h[a]
            if v > 0.0:
                g2 += v * v
        best = min(best, g2)
    for i in range(m - 1):  # the vertex of each piece's quadratic
        ta, tc = Ts[i], Ts[i + 1]
        tm = 0.5 * (ta + tc)
        A = 0.0
        B = 0.0
        for a in range(3):
            pm = P0[a] + tm * D[a]
            s = 1.0 if pm > h[a] else (-1.0 if pm < -h[a] else 0.0)
            if s != 0.0:
                A += D[a] * D[a]
                B += D[a] * (P0[a] - s * h[a])
        tv = -B / A if A > 0.0 else tm
        tv = min(max(tv, ta), tc)
        g2 = 0.0
        for a in range(3):
            v = abs(P0[a] + tv * D[a]) - h[a]
            if v > 0.0:
                g2 += v * v
        best = min(best, g2)
    return math.sqrt(best)


@njit(cache=True, nogil=True)
def _pt_seg(x, y, z, ax, ay, az, bx, by, bz):
    dx, dy, dz = bx - ax, by - ay, bz - az
    dd = dx * dx + dy * dy + dz * dz
    t = 0.0
    if dd > 0.0:
        t = min(max(((x - ax) * dx + (y - ay) * dy + (z - az) * dz) / dd, 0.0), 1.0)
    ex, ey, ez = x - (ax + t * dx), y - (ay + t * dy), z - (az + t * dz)
    return math.sqrt(ex * ex + ey * ey + ez * ez)


@njit(cache=True, nogil=True)
def _seg_seg_s(px, py, pz, qx, qy, qz, ux, uy, uz, vx, vy, vz):
    """Distance of the segments p -> q and u -> v, scalar coordinates (no allocation)."""
    d1x, d1y, d1z = qx - px, qy - py, qz - pz
    d2x, d2y, d2z = vx - ux, vy - uy, vz - uz
    rx, ry, rz = px - ux, py - uy, pz - uz
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    c = d1x * rx + d1y * ry + d1z * rz
    b = d1x * d2x + d1y * d2y + d1z * d2z
    s = 0.0
    t = 0.0
    if a > 0.0 and e > 0.0:
        den = a * e - b * b
        if den > 1e-12 * a * e:
            s = min(max((b * f - c * e) / den, 0.0), 1.0)
        t = (b * s + f) / e
        if t < 0.0:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        elif t > 1.0:
            t = 1.0
            s = min(max((b - c) / a, 0.0), 1.0)
    elif a > 0.0:
        s = min(max(-c / a, 0.0), 1.0)
    elif e > 0.0:
        t = min(max(f / e, 0.0), 1.0)
    wx = (px + s * d1x) - (ux + t * d2x)
    wy = (py + s * d1y) - (uy + t * d2y)
    wz = (pz + s * d1z) - (uz + t * d2z)
    best = math.sqrt(wx * wx + wy * wy + wz * wz)
    # the end points (exact for parallel segments, where the interior solution is ill-conditioned)
    best = min(best, _pt_seg(px, py, pz, ux, uy, uz, vx, vy, vz))
    best = min(best, _pt_seg(qx, qy, qz, ux, uy, uz, vx, vy, vz))
    best = min(best, _pt_seg(ux, uy, uz, px, py, pz, qx, qy, qz))
    best = min(best, _pt_seg(vx, vy, vz, px, py, pz, qx, qy, qz))
    return best


@njit(cache=True, nogil=True)
def _seg_seg(p, q, u, v):
    """Distance of the segments p -> q and u -> v (3-arrays)."""
    return _seg_seg_s(p[0], p[1], p[2], q[0], q[1], q[2], u[0], u[1], u[2], v[0], v[1], v[2])


@njit(cache=True, nogil=True)
def _local(x, c, R, y):
    """y = R^T (x - c) for a 3-point x, box centre c, rotation R (columns: the box axes)."""
    x0, x1, x2 = x[0] - c[0], x[1] - c[1], x[2] - c[2]
    for j in range(3):
        y[j] = x0 * R[0, j] + x1 * R[1, j] + x2 * R[2, j]


@njit(cache=True, nogil=True)
def pair_bounds(seg, hold, rc, corners, T_rs, slo, shi, mi, si, ma, mb, cb, box_R, box_c, box_h, cc, sc, samp_c,
                samp_h, sb, exact, out):
    """Distance lower bounds ``out`` (n, P) of the collision world's pairs (see ``CollisionWorld._bounds``).

    seg (n, L, 2, 3) and hold (n, 2, 3): the capsule-like bodies (arm, holder; K = L + 1), radii
    rc (K,); corners (8, 3) of the sample's box (sample frame), T_rs (n, 4, 4); static AABBs slo/shi (S, 3); pairs: static (mi, si), moving (ma, mb);
    cb (3, ·) capsule-box (pair, capsule, box), cc (3, ·) capsule-capsule, sc (2, ·) sample-capsule,
    sb (2, ·) sample-box; ``exact[k]``: the closed form is the distance (else it raises the bound).
    """
    n, L = seg.shape[0], seg.shape[1]
    K = L + 1
    n1 = mi.shape[0]
    lo = np.empty((K + 1, 3))
    hi = np.empty((K + 1, 3))
    e0 = np.empty(3)
    e1 = np.empty(3)
    scratch = np.empty(8)
    y = np.empty(3)
    lq = np.empty(3)
    hq = np.empty(3)
    caps = np.empty((n, K, 2, 3))
    caps[:, :L] = seg
    caps[:, L] = hold
    C = np.empty((n, 8, 3))
    for i in range(n):
        for m in range(8):
            for j in range(3):
                C[i, m, j] = (T_rs[i, j, 0] * corners[m, 0] + T_rs[i, j, 1] * corners[m, 1]
                              + T_rs[i, j, 2] * corners[m, 2] + T_rs[i, j, 3])
    for i in range(n):
        for k in range(K):
            for j in range(3):
                lo[k, j] = min(caps[i, k, 0, j], caps[i, k, 1, j]) - rc[k]
                hi[k, j] = max(caps[i, k, 0, j], caps[i, k, 1, j]) + rc[k]
        for j in range(3):
            lo[K, j] = C[i, 0, j]
            hi[K, j] = C[i, 0, j]
            for m in range(1, 8):
                lo[K, j] = min(lo[K, j], C[i, m, j])
                hi[K, j] = max(hi[K, j], C[i, m, j])
        for k in range(n1):  # axis-aligned boxes
            a, s = mi[k], si[k]
            g2 = 0.0
            for j in range(3):
                g = max(0.0, max(slo[s, j] - hi[a, j], lo[a, j] - shi[s, j]))
                g2 += g * g
            out[i, k] = math.sqrt(g2)
        for m in range(ma.shape[0]):
            a, b = ma[m], mb[m]
            g2 = 0.0
            for j in range(3):
                g = max(0.0, max(lo[b, j] - hi[a, j], lo[a, j] - hi[b, j]))
                g2 += g * g
            out[i, n1 + m] = math.sqrt(g2)
        for m in range(cb.shape[1]):  # capsule against box, in the box frame
            k, a, j = cb[0, m], cb[1, m], cb[2, m]
            _local(caps[i, a, 0], box_c[j], box_R[j], e0)
            _local(caps[i, a, 1], box_c[j], box_R[j], e1)
            d = _seg_box_w(e0[0], e0[1], e0[2], e1[0], e1[1], e1[2], box_h[j, 0], box_h[j, 1], box_h[j, 2],
                           scratch) - rc[a]
            out[i, k] = d if exact[k] else max(out[i, k], d)
        for m in range(cc.shape[1]):
            k, a, b = cc[0, m], cc[1, m], cc[2, m]
            d = _seg_seg_s(caps[i, a, 0, 0], caps[i, a, 0, 1], caps[i, a, 0, 2], caps[i, a, 1, 0], caps[i, a, 1, 1],
                           caps[i, a, 1, 2], caps[i, b, 0, 0], caps[i, b, 0, 1], caps[i, b, 0, 2], caps[i, b, 1, 0],
                           caps[i, b, 1, 1], caps[i, b, 1, 2]) - rc[a] - rc[b]
            out[i, k] = d if exact[k] else max(out[i, k], d)
        R = T_rs[i, :3, :3]
        t = T_rs[i, :3, 3]
        for m in range(sc.shape[1]):  # capsule against the sample's box, in the sample frame
            k, b = sc[0, m], sc[1, m]
            _local(caps[i, b, 0], t, R, e0)
            _local(caps[i, b, 1], t, R, e1)
            d = _seg_box_w(e0[0] - samp_c[0], e0[1] - samp_c[1], e0[2] - samp_c[2], e1[0] - samp_c[0],
                           e1[1] - samp_c[1], e1[2] - samp_c[2], samp_h[0], samp_h[1], samp_h[2], scratch) - rc[b]
            out[i, k] = max(out[i, k], d)
        for m in range(sb.shape[1]):  # the sample's corners against a box, in the box frame
            k, j = sb[0, m], sb[1, m]
            lq[:] = np.inf
            hq[:] = -np.inf
            for c in range(8):
                _local(C[i, c], box_c[j], box_R[j], y)
                for a in range(3):
                    lq[a] = min(lq[a], y[a])
                    hq[a] = max(hq[a], y[a])
            g2 = 0.0
            for a in range(3):
                g = max(0.0, max(lq[a] - box_h[j, a], -box_h[j, a] - hq[a]))
                g2 += g * g
            out[i, k] = max(out[i, k], math.sqrt(g2))
    return out


@njit(cache=True, nogil=True)
def _mm(A, B):
    """A @ B for small matrices (explicit loops: no BLAS call to compile)."""
    n, k, m = A.shape[0], A.shape[1], B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for t in range(k):
                acc += A[i, t] * B[t, j]
            C[i, j] = acc
    return C


@njit(cache=True, nogil=True)
def opw_bodies(Q, opw, signs, offsets, T_l6f, T_rig_base, T_fs, holder_length, base_h):
    """The capsule model's bodies along the OPW chain (``robot.forward_kinematics`` and
    ``robot.collision.capsule_segments`` in one pass), plan frame.

    Q (n, 6) joints; opw (a1, a2, b, c1, c2, c3, c4); T_l6f ``T_link6_flange``; T_fs
    ``T_flange_sample``. Returns seg (n, 5, 2, 3), hold (n, 2, 3), T_rs (n, 4, 4) and points on
    the six joint axes (n, 6, 3): base origin, shoulder, elbow, wrist centre x 3.
    """
    a1, a2, b, c1, c2, c3, c4 = opw[0], opw[1], opw[2], opw[3], opw[4], opw[5], opw[6]
    n = Q.shape[0]
    seg = np.empty((n, 5, 2, 3))
    hold = np.empty((n, 2, 3))
    T_rs = np.empty((n, 4, 4))
    O = np.empty((n, 6, 3))
    P = np.empty((6, 3))  # base, shoulder, elbow, mid, wrist, flange (robot base frame)
    T = np.zeros((4, 4))
    Rc = np.empty((3, 3))
    Re = np.empty((3, 3))
    for i in range(n):
        t1 = Q[i, 0] * signs[0] - offsets[0]
        t2 = Q[i, 1] * signs[1] - offsets[1]
        t3 = Q[i, 2] * signs[2] - offsets[2]
        t4 = Q[i, 3] * signs[3] - offsets[3]
        t5 = Q[i, 4] * signs[4] - offsets[4]
        t6 = Q[i, 5] * signs[5] - offsets[5]
        s1, co1 = math.sin(t1), math.cos(t1)
        s2, co2 = math.sin(t2), math.cos(t2)
        t23 = t2 + t3
        s23, c23 = math.sin(t23), math.cos(t23)
        s4, co4 = math.sin(t4), math.cos(t4)
        s5, co5 = math.sin(t5), math.cos(t5)
        s6, co6 = math.sin(t6), math.cos(t6)
        # arm-plane x and z of the chain points, then Rz(t1) (y = b for all but the base)
        xs = (0.0, a1, a1 + c2 * s2, a1 + c2 * s2 + a2 * c23, a1 + c2 * s2 + a2 * c23 + c3 * s23)
        zs = (base_h, c1, c1 + c2 * co2, c1 + c2 * co2 - a2 * s23, c1 + c2 * co2 - a2 * s23 + c3 * c23)
        for k in range(5):
            y = 0.0 if k == 0 else b
            P[k, 0] = xs[k] * co1 - y * s1
            P[k, 1] = xs[k] * s1 + y * co1
            P[k, 2] = zs[k]
        Rc[0, 0], Rc[0, 1], Rc[0, 2] = co1 * c23, -s1, co1 * s23
        Rc[1, 0], Rc[1, 1], Rc[1, 2] = s1 * c23, co1, s1 * s23
        Rc[2, 0], Rc[2, 1], Rc[2, 2] = -s23, 0.0, c23
        Re[0, 0] = co4 * co5 * co6 - s4 * s6
        Re[0, 1] = -co4 * co5 * s6 - s4 * co6
        Re[0, 2] = co4 * s5
        Re[1, 0] = s4 * co5 * co6 + co4 * s6
        Re[1, 1] = -s4 * co5 * s6 + co4 * co6
        Re[1, 2] = s4 * s5
        Re[2, 0] = -s5 * co6
        Re[2, 1] = s5 * s6
        Re[2, 2] = co5
        R = _mm(Rc, Re)
        T[:3, :3] = R
        for j in range(3):
            T[j, 3] = P[4, j] + c4 * R[j, 2]
        T[3, 3] = 1.0
        T_bf = _mm(T, T_l6f)
        for j in range(3):
            P[5, j] = T_bf[j, 3]
        T_rf = _mm(T_rig_base, T_bf)
        T_rs[i] = _mm(T_rf, T_fs)
        Pr = _mm(P, T_rig_base[:3, :3].T.copy())
        for k in range(6):
            for j in range(3):
                Pr[k, j] += T_rig_base[j, 3]
        for k in range(5):
            seg[i, k, 0] = Pr[k]
            seg[i, k, 1] = Pr[k + 1]
        for j in range(3):
            hold[i, 0, j] = T_rf[j, 3]
            hold[i, 1, j] = T_rf[j, 3] + T_rf[j, 2] * holder_length
            O[i, 0, j] = T_rig_base[j, 3]
            O[i, 1, j] = Pr[1, j]
            O[i, 2, j] = Pr[2, j]
            O[i, 3, j] = Pr[4, j]
            O[i, 4, j] = Pr[4, j]
            O[i, 5, j] = Pr[4, j]
    return seg, hold, T_rs, O
