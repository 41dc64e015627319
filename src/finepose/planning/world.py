"""The collision world of a plan: the arm's links, the holder and the sample against the fixed
instrument hardware, the floor and the camera stands (python-fcl), plan frame, metres.

Distances: each pair of bodies is first bounded from below by the distance of their axis-aligned
bounding boxes (numpy, all pairs at once); only pairs closer than ``cutoff`` go to fcl for the
exact distance (signed: negative when they overlap). A pose is free when every distance is at
least the clearance.

Swept checks (joint interpolation ``q(s) = q0 + s (q1 - q0)``, what the controller does) are a
batched conservative advancement, :meth:`CollisionWorld.check_segment`: on an interval of the path
every pair's distance is bounded from below by its end-point distances and a bound on how fast its
bodies move; intervals are halved until every pair is certified to keep the clearance, or until
the points of an uncertified interval move less than 0.1 mm (the move is blocked there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import InputError
from ..geometry import invert
from ..robot.collision import LinkCapsules, capsule_segments, link_capsules, link_sweep_radii
from .distance import opw_bodies, pair_bounds

__all__ = ["CollisionWorld", "Box", "Bodies"]


@dataclass(frozen=True)
class Box:
    """A box obstacle: name, ``T_rig_box`` (4, 4) (centre and axes), full edge lengths ``size`` (3,) m."""

    name: str
    T_rig_box: np.ndarray
    size: np.ndarray


def _fcl():
    import fcl

    return fcl


def _frame_z_to(v: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is the unit of v (3,)."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n < 1e-12:
        return np.eye(3)
    z0, z1, z2 = v[0] / n, v[1] / n, v[2] / n
    if abs(z0) < 0.9:  # x = (1, 0, 0) x z
        x0, x1, x2 = 0.0, -z2, z1
    else:  # x = (0, 1, 0) x z
        x0, x1, x2 = z2, 0.0, -z0
    m = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    x0, x1, x2 = x0 / m, x1 / m, x2 / m
    y0, y1, y2 = z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0
    return np.array([[x0, y0, z0], [x1, y1, z1], [x2, y2, z2]])


def _box_aabb(T, size):
    half = 0.5 * np.asarray(size)
    ext = np.abs(T[:3, :3]) @ half
    return np.stack([T[:3, 3] - ext, T[:3, 3] + ext])


class Bodies(NamedTuple):
    """The moving bodies at some joints, plan frame, metres (leading axes as the joints'):
    ``seg`` (..., L, 2, 3) the arm bodies' capsules (the enclosing capsules of a URDF's links),
    ``hold`` (..., 2, 3) the holder axis, ``T_rs`` (..., 4, 4) ``T_rig_sample``, ``T_links``
    (..., L, 4, 4) the URDF links' poses (None for the capsule model)."""

    seg: np.ndarray
    hold: np.ndarray
    T_rs: np.ndarray
    T_links: np.ndarray | None = None


class CollisionWorld:
    """See the module docstring.

    Parameters
    ----------
    arm : OPWArm
        Nominal arm model.
    T_base_rig : (4, 4)
        Plan (rig) frame in the robot base frame.
    T_flange_sample : (4, 4)
        Sample frame in the flange frame.
    sample : SampleSolid
    instrument : Instrument
    rig : CameraRig, optional
        Cameras: each gets a body box and a stand down to the floor.
    holder_radius : float
        Radius (m) of the holder post from the flange to the sample.
    floor : bool
        Add the floor (robot base z = 0).
    obstacles : iterable of Box
        Extra fixed boxes (plan frame).
    link_radius_scale : float
        Scales the arm's capsule radii.
    robot_urdf : UrdfCollisionModel or path, optional
        The arm's links as the URDF's collision meshes (fcl BVH) instead of the capsules. The
        URDF's flange must follow ``arm.forward`` (checked: same base, zeros and signs).
    """

    def __init__(self, arm, T_base_rig, T_flange_sample, sample, instrument, *, rig=None, holder_radius=0.015,
                 floor=True, obstacles=(), link_radius_scale=1.0, robot_urdf=None):
        fcl = _fcl()
        self.arm = arm
        self.T_base_rig = np.asarray(T_base_rig, dtype=float)
        self.T_rig_base = invert(self.T_base_rig)
        self.T_flange_sample = np.asarray(T_flange_sample, dtype=float)
        self.sample = sample
        self.urdf = None
        if robot_urdf is not None:
            from ..robot.collision import UrdfCollisionModel, urdf_collision_model

            self.urdf = robot_urdf if isinstance(robot_urdf, UrdfCollisionModel) else urdf_collision_model(robot_urdf)
            self.urdf.check_against(arm)
            self.links = LinkCapsules(tuple(self.urdf.links), self.urdf.capsule_radii.copy(),
                                      self.urdf.last_joint.copy())
        else:
            self.links = link_capsules(arm, scale=link_radius_scale)
        # holder: a post from the flange to the sample's nearest point along the flange z axis
        V_f = sample.mesh.vertices @ self.T_flange_sample[:3, :3].T + self.T_flange_sample[:3, 3]
        z_attach = float(np.min(V_f[:, 2]))
        if z_attach <= 0:
            raise InputError("the sample reaches behind the flange plane (T_flange_sample puts it into the wrist)")
        self.holder_length = z_attach
        self.holder_radius = float(holder_radius)
        # distance of any sample/holder point from the flange, for the sweep bound
        tool_ext = max(float(np.max(np.linalg.norm(V_f, axis=1))), z_attach) + self.holder_radius
        if self.urdf is None:
            self.sweep_radii = link_sweep_radii(arm, tool_ext + float(np.max(self.links.radii)))
            self._j1 = (self.T_rig_base[:3, 3].copy(), self.T_rig_base[:3, 2].copy())  # J1 axis: point, direction
        else:
            self.sweep_radii = self._urdf_sweep_radii(tool_ext)
            o, ax = self.urdf.joint_frames(np.zeros((1, 6)))
            R, t = self.T_rig_base[:3, :3], self.T_rig_base[:3, 3]
            self._j1 = (R @ o[0, 0] + t, R @ ax[0, 0])

        # ---- static bodies
        self.static_names: list[str] = []
        self.static_objs = []
        aabbs = []

        boxes = []  # (static index, R_rig_box, centre, half extents) of the box obstacles

        def add_box(name, T, size):
            boxes.append((len(self.static_names), np.asarray(T, dtype=float)[:3, :3].copy(),
                          np.asarray(T, dtype=float)[:3, 3].copy(), 0.5 * np.asarray(size, dtype=float)))
            self.static_names.append(name)
            self.static_objs.append(fcl.CollisionObject(fcl.Box(*map(float, size)),
                                                        fcl.Transform(T[:3, :3], T[:3, 3])))
            aabbs.append(_box_aabb(T, size))

        def add_mesh(name, mesh):
            self.static_names.append(name)
            self.static_objs.append(fcl.CollisionObject(_bvh(mesh), fcl.Transform()))
            aabbs.append(np.asarray(mesh.bounds, dtype=float))

        for part in instrument.hardware:
            if part.kind == "box":
                add_box(part.name, part.T_rig_part, part.size)
            else:
                add_mesh(part.name, part.mesh)
        self.floor_index = None
        if floor:
            Tf = self.T_rig_base.copy()
            Tf = Tf @ np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.1], [0, 0, 0, 1.0]])
            self.floor_index = len(self.static_names)
            add_box("floor", Tf, (6.0, 6.0, 0.2))
        if rig is not None:
            up = self.T_rig_base[:3, 2]  # base z in the plan frame
            floor_h = float(self.T_rig_base[:3, 3] @ up)  # plan-frame height of the floor along 'up'
            for cam in rig:
                c = cam.centre_rig
                R = _frame_z_to(up)
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, c
                add_box(f"camera {cam.name}", T, (0.15, 0.15, 0.15))
                h = float(c @ up) - floor_h - 0.075
                if h > 0.01:
                    Tp = T.copy()
                    Tp[:3, 3] = c - up * (0.075 + 0.5 * h)
                    add_box(f"camera stand {cam.name}", Tp, (0.06, 0.06, h))
        for ob in obstacles:
            add_box(ob.name, np.asarray(ob.T_rig_box, dtype=float), np.asarray(ob.size, dtype=float))
        self.static_aabb = np.array(aabbs).reshape(-1, 2, 3)
        self._box_idx = np.array([b[0] for b in boxes], dtype=int)
        self._box_R = np.array([b[1] for b in boxes]).reshape(-1, 3, 3)
        self._box_c = np.array([b[2] for b in boxes]).reshape(-1, 3)
        self._box_h = np.array([b[3] for b in boxes]).reshape(-1, 3)

        # ---- moving bodies: arm links, holder, sample
        n_links = len(self.links.names)
        self.moving_names = list(self.links.names) + ["holder", "sample"]
        self._sample_geom = _bvh(sample.mesh)
        self._holder_geom = fcl.Capsule(self.holder_radius, max(self.holder_length, 1e-6))
        self._sample_corners = _corners(sample.mesh.bounds)
        lo_s, hi_s = np.asarray(sample.mesh.bounds, dtype=float)
        self._sample_box = (0.5 * (lo_s + hi_s), 0.5 * (hi_s - lo_s))  # centre, half extents (sample frame)
        mov = []
        if self.urdf is None:
            seg0 = capsule_segments(arm, arm.home)
            for r, (p0, p1) in zip(self.links.radii, seg0):
                L = float(np.linalg.norm(p1 - p0))  # link lengths do not depend on the joints
                mov.append(fcl.CollisionObject(fcl.Capsule(float(r), L) if L > 1e-9 else fcl.Sphere(float(r))))
        else:
            mov += [fcl.CollisionObject(_bvh(m)) for m in self.urdf.link_meshes]
        mov.append(fcl.CollisionObject(self._holder_geom))
        mov.append(fcl.CollisionObject(self._sample_geom))
        self._mov_objs = mov
        n_mov = len(self.moving_names)
        last = self.links.last_joint
        # which (moving, static) pairs are checked: all but the base and turret on the floor
        ms = np.ones((n_mov, len(self.static_names)), dtype=bool)
        if self.floor_index is not None:
            ms[:n_links][last <= 0, self.floor_index] = False
        self.pair_ms = ms
        name = {n: i for i, n in enumerate(self.moving_names)}
        if self.urdf is None:
            self.pair_mm = [(name[a], name[b]) for a, b in (
                ("sample", "turret"), ("sample", "upper_arm"), ("sample", "forearm_offset"), ("sample", "forearm"),
                ("holder", "turret"), ("holder", "upper_arm"), ("wrist", "turret"), ("forearm", "turret"),
            )]
        else:  # the same rule on the URDF's links: sample/holder against the links before the wrist
            # (up to J3 / J2), and links at least two joints apart against the base and J1 links
            hs, hh = name["sample"], name["holder"]
            self.pair_mm = ([(hs, k) for k in range(n_links) if last[k] <= 2]
                            + [(hh, k) for k in range(n_links) if last[k] <= 1]
                            + [(a, b) for a in range(n_links) for b in range(n_links)
                               if last[b] <= 0 and last[a] >= last[b] + 2])
        self._setup_pairs()
        a = self.arm
        self._opw_args = (np.array(a.opw, dtype=float), np.asarray(a.signs, dtype=float),
                          np.asarray(a.offsets, dtype=float), np.ascontiguousarray(a.T_link6_flange, dtype=float),
                          np.ascontiguousarray(self.T_rig_base), np.ascontiguousarray(self.T_flange_sample),
                          float(self.holder_length), float(min(0.15 * a.c1, 0.1)))
        self._req = fcl.DistanceRequest(enable_signed_distance=True)
        self._bounds(self._geometry(np.asarray(a.home, dtype=float)[None])[0])  # load the numba kernels now
        self.n_exact = 0  # fcl distance calls made (statistics)

    def _urdf_sweep_radii(self, tool_ext: float) -> np.ndarray:
        """Per joint, a bound on the distance of any moving point from the joint's axis point (URDF links).

        Body k (rigid behind joint L_k) keeps its distance e_k from that joint's point; joint points
        are a fixed distance apart along the chain, so ``|x - o_i| <= e_k + sum_{i<=j<L_k} |o_j+1 - o_j|``.
        """
        u = self.urdf
        o, _ = u.joint_frames(np.zeros((1, 6)))
        o = o[0]
        gaps = np.linalg.norm(np.diff(o, axis=0), axis=1)  # (5,) constant: o_j+1 is fixed behind joint j
        T_l = u.link_poses(np.zeros((1, 6)))[0]
        flange = u.flange_pose(np.zeros((1, 6)))[0][:3, 3]
        ext, last = [], []
        for k in range(len(u.links)):
            Lk = int(u.last_joint[k])
            if Lk < 0:
                continue
            ends = u.link_capsules_local[k] @ T_l[k][:3, :3].T + T_l[k][:3, 3]
            ext.append(float(np.max(np.linalg.norm(ends - o[Lk], axis=1))) + float(u.capsule_radii[k]))
            last.append(Lk)
        ext.append(float(np.linalg.norm(flange - o[5])) + tool_ext)  # holder and sample, behind J6
        last.append(5)
        r = np.zeros(6)
        for e, Lk in zip(ext, last):
            for i in range(Lk + 1):
                r[i] = max(r[i], e + float(np.sum(gaps[i:Lk])))
        return r

    def _setup_pairs(self):
        """Pair index arrays and which pairs have a closed-form distance (:mod:`.distance`)."""
        n_links = len(self.links.names)
        i_samp = n_links + 1
        mi, si = np.nonzero(self.pair_ms)
        self._ms_cache = (mi, si)
        a_idx = np.array([p[0] for p in self.pair_mm], dtype=int)
        b_idx = np.array([p[1] for p in self.pair_mm], dtype=int)
        self._mm_cache = (a_idx, b_idx)
        n1 = len(mi)
        box_of = {int(s_): j for j, s_ in enumerate(self._box_idx)}
        cap_exact = np.append(np.full(n_links, self.urdf is None), True)  # capsule-like body: exact capsule?
        exact = np.zeros(n1 + len(a_idx), dtype=bool)
        cb, sb, cc, sc = [], [], [], []
        for k in range(n1):
            a, s_ = int(mi[k]), int(si[k])
            if s_ not in box_of:
                continue
            if a == i_samp:
                sb.append((k, box_of[s_]))
            else:
                cb.append((k, a, box_of[s_]))
                exact[k] = cap_exact[a]
        for m, (a, b) in enumerate(zip(a_idx, b_idx)):
            k = n1 + m
            a, b = int(a), int(b)
            if a == i_samp or b == i_samp:
                sc.append((k, b if a == i_samp else a))
            else:
                cc.append((k, a, b))
                exact[k] = cap_exact[a] and cap_exact[b]
        arr = lambda rows, w: np.ascontiguousarray(np.array(rows, dtype=np.int64).reshape(-1, w).T)  # noqa: E731
        self._cb, self._sb, self._cc, self._sc = arr(cb, 3), arr(sb, 2), arr(cc, 3), arr(sc, 2)
        self._exact_mask = exact
        self._cap_radii = np.append(self.links.radii, self.holder_radius)
        self._slo = np.ascontiguousarray(self.static_aabb[:, 0])
        self._shi = np.ascontiguousarray(self.static_aabb[:, 1])
        mi, si = self._ms_cache
        self._ms_cache = (mi.astype(np.int64), si.astype(np.int64))

    # ------------------------------------------------------------------ geometry at q
    def _geometry(self, Q, with_joints=False):
        """Bodies at joints Q (n, 6), plan frame; with the joint-axis points (n, 6, 3) if asked."""
        R, t = self.T_rig_base[:3, :3], self.T_rig_base[:3, 3]
        if self.urdf is None:
            seg, hold, T_rs, O = opw_bodies(np.ascontiguousarray(Q, dtype=float), *self._opw_args)
            return Bodies(seg, hold, T_rs, None), (O if with_joints else None)
        T_bf = self.arm.forward(Q)
        T_rf = self.T_rig_base @ T_bf
        T_rs = T_rf @ self.T_flange_sample
        h0 = T_rf[:, :3, 3]
        hold = np.stack([h0, h0 + T_rf[:, :3, 2] * self.holder_length], axis=1)
        T_links = self.T_rig_base @ self.urdf.link_poses(Q)  # (n, L, 4, 4)
        caps = self.urdf.link_capsules_local  # (L, 2, 3)
        seg = np.einsum("nlij,lkj->nlki", T_links[..., :3, :3], caps) + T_links[:, :, None, :3, 3]
        O = self.urdf.joint_frames(Q)[0] @ R.T + t if with_joints else None
        return Bodies(seg, hold, T_rs, T_links), O

    def bodies(self, q) -> Bodies:
        """Moving bodies at joints ``q`` (..., 6), plan frame (:class:`Bodies`)."""
        q = np.asarray(q, dtype=float)
        lead = q.shape[:-1]
        b, _ = self._geometry(q.reshape(-1, 6))
        return Bodies(*(None if x is None else x.reshape(lead + x.shape[1:]) for x in b))

    def _bounds(self, b: Bodies) -> np.ndarray:
        """Distance lower bounds (n, P) of every pair for bodies with a leading axis n
        (:func:`.distance.pair_bounds`): bounding boxes, tightened by closed forms — capsule-like
        bodies (arm capsules, holder) against boxes and each other (exact for the pairs of
        ``_exact_mask``, the capsule model), against the sample's bounding box in the sample frame,
        and the sample's corners against each box in the box frame."""
        out = np.empty((b.seg.shape[0], len(self._exact_mask)))
        mi, si = self._ms_cache
        a_idx, b_idx = self._mm_cache
        cs, hs = self._sample_box
        return pair_bounds(np.ascontiguousarray(b.seg), np.ascontiguousarray(b.hold), self._cap_radii,
                           self._sample_corners, np.ascontiguousarray(b.T_rs), self._slo, self._shi, mi, si, a_idx,
                           b_idx, self._cb, self._box_R, self._box_c, self._box_h, self._cc, self._sc, cs, hs,
                           self._sb, self._exact_mask, out)

    def _moving_obj(self, i, b: Bodies):
        """The persistent fcl object of moving body i, placed for the bodies ``b`` (one configuration)."""
        fcl = _fcl()
        n_links = len(self.links.names)
        if i < n_links:
            if b.T_links is not None:
                T = b.T_links[i]
                tf = fcl.Transform(T[:3, :3], T[:3, 3])
            else:
                p0, p1 = b.seg[i]
                tf = fcl.Transform(_frame_z_to(p1 - p0), 0.5 * (p0 + p1))
        elif i == n_links:
            tf = fcl.Transform(_frame_z_to(b.hold[1] - b.hold[0]), 0.5 * (b.hold[0] + b.hold[1]))
        else:
            tf = fcl.Transform(b.T_rs[:3, :3], b.T_rs[:3, 3])
        obj = self._mov_objs[i]
        obj.setTransform(tf)
        return obj

    def distances(self, q, *, cutoff: float = 0.05, exact_all: bool = False, bodies=None, stop_below=None,
                  min_only: bool = False):
        """Lower bounds (exact below ``cutoff``) of every checked pair's distance at joints ``q``.

        Returns ``(d, names)``: (P,) float metres and the P pair names ``"<moving>-<static>"``.
        Capsule pairs (arm capsules and holder against boxes and each other) are exact in closed
        form; the others are fcl distances where their bound is below ``cutoff`` (``exact_all``:
        fcl for every pair, the reference). ``bodies``: the result of :meth:`bodies` for ``q`` if
        already computed. ``stop_below``: return as soon as one exact distance is below it (pairs
        taken closest bound first; the other pairs then keep their bounds) — a quick collision
        test. ``min_only``: only the smallest distance and its pair are wanted: pairs are taken
        closest bound first and the query stops when the next bound exceeds the smallest exact
        distance found (the minimum and its pair are the same as with every pair exact below
        ``cutoff``).
        """
        fcl = _fcl()
        b = self.bodies(q) if bodies is None else bodies
        d = self._bounds(Bodies(*(None if x is None else x[None] for x in b)))[0]
        names = self.pair_names()
        A, S, Bm = self._pair_lists
        ex = self._exact_mask
        if exact_all:
            near = np.arange(len(d))
        else:
            near = np.nonzero((d < cutoff) & ~ex)[0]
            best = float(np.min(d[ex])) if ex.any() else np.inf
            if stop_below is not None and best < stop_below:
                return d, names
        if stop_below is not None or min_only:
            near = near[np.argsort(d[near], kind="stable")]
        placed = set()
        if exact_all:
            best = np.inf
        for k in near:
            if min_only and d[k] > best:
                break
            a, other = A[k], S[k]
            if other is None:
                bm = Bm[k]
                if bm not in placed:
                    self._moving_obj(bm, b)
                    placed.add(bm)
                other = self._mov_objs[bm]
            if a not in placed:
                self._moving_obj(a, b)
                placed.add(a)
            d[k] = fcl.distance(self._mov_objs[a], other, self._req, fcl.DistanceResult())
            self.n_exact += 1
            best = min(best, d[k])
            if stop_below is not None and d[k] < stop_below:
                break
        return d, names

    def clearance(self, q, *, cutoff: float = 0.05):
        """Smallest pair distance (m, a lower bound when above ``cutoff``) and the pair's name."""
        d, names = self.distances(q, cutoff=cutoff)
        k = int(np.argmin(d))
        return float(d[k]), names[k]

    def exact_clearance(self, q):
        """Smallest exact pair distance (m) and its pair name (fcl for every pair)."""
        d, names = self.distances(q, exact_all=True)
        k = int(np.argmin(d))
        return float(d[k]), names[k]

    # ------------------------------------------------------------------ swept
    def sweep_bound(self, q0, q1) -> float:
        """Configuration-free B (m per unit path parameter) of the joint segment q0 -> q1."""
        return 2.0 * float(np.sum(np.abs(np.asarray(q1) - np.asarray(q0)) * self.sweep_radii))

    # ---- batched geometry along a joint segment
    def _along(self, q0, dq, S, with_bodies=False):
        """Distance bounds (n, P) and per-body speed terms (n, M, 6) at path parameters S (n,).

        Speed term ``[m, i]``: the largest distance of a point of body m from joint i's axis
        (J1: the fixed axis line; the others: a point on the axis).
        """
        Q = q0 + S[:, None] * dq
        b, O = self._geometry(Q, with_joints=True)
        C = b.T_rs[:, None, :3, :3] @ self._sample_corners[None, :, :, None]
        C = C[..., 0] + b.T_rs[:, None, :3, 3]  # (n, 8, 3)
        d = self._bounds(b)
        caps = np.concatenate([b.seg, b.hold[:, None]], axis=1)  # (n, L+1, 2, 3)
        X = np.concatenate([np.repeat(caps, 4, axis=2), C[:, None]], axis=1)  # (n, M, 8, 3)
        r = np.append(self._cap_radii, 0.0)
        V = X[:, :, None, :, :] - O[:, None, :, None, :]  # (n, M, 6, 8, 3)
        p1, a1 = self._j1
        V[:, :, 0] = X - p1
        V[:, :, 0] -= np.sum(V[:, :, 0] * a1, axis=-1, keepdims=True) * a1  # off the J1 axis line
        dist = np.sqrt(np.max(np.sum(V * V, axis=-1), axis=-1)) + r[None, :, None]
        if with_bodies:
            return d, dist, b
        return d, dist

    @property
    def _ms_idx(self):
        return self._ms_cache

    @property
    def _mm_idx(self):
        return self._mm_cache

    def pair_names(self) -> list:
        if not hasattr(self, "_names_cache"):
            mi, si = self._ms_idx
            self._names_cache = ([f"{self.moving_names[a]}-{self.static_names[b]}" for a, b in zip(mi, si)]
                                 + [f"{self.moving_names[a]}-{self.moving_names[b]}" for a, b in self.pair_mm])
        return self._names_cache

    @property
    def _pair_lists(self):
        """Per pair k: (moving body a, static fcl object or None, moving body b or -1), plain lists."""
        if not hasattr(self, "_pair_lists_cache"):
            mi, si = self._ms_idx
            a_idx, b_idx = self._mm_idx
            A = [int(a) for a in mi] + [int(a) for a in a_idx]
            S = [self.static_objs[int(s_)] for s_ in si] + [None] * len(a_idx)
            Bm = [-1] * len(mi) + [int(b) for b in b_idx]
            self._pair_lists_cache = (A, S, Bm)
        return self._pair_lists_cache

    def _exact_pair(self, q, k, bodies=None, placed=None, token=None):
        """Exact (fcl) distance of pair k at q. ``placed`` (dict body -> token), ``token``: skip
        re-placing a moving body already placed for the same geometry (the caller's token)."""
        fcl = _fcl()
        b = self.bodies(q) if bodies is None else bodies
        self.n_exact += 1
        A, S, Bm = self._pair_lists
        a = A[k]
        if placed is None or placed.get(a) != token:
            self._moving_obj(a, b)
            if placed is not None:
                placed[a] = token
        other = S[k]
        if other is None:
            bm = Bm[k]
            if placed is None or placed.get(bm) != token:
                self._moving_obj(bm, b)
                if placed is not None:
                    placed[bm] = token
            other = self._mov_objs[bm]
        return float(fcl.distance(self._mov_objs[a], other, self._req, fcl.DistanceResult()))

    def check_segment(self, q0, q1, clearance: float, *, min_motion: float = 1e-4, grid: int = 16,
                      max_rounds: int = 40):
        """Swept check of the joint-interpolated move q0 -> q1 (batched conservative advancement).

        The path ``q(s)`` is cut into intervals. On an interval of length h the distance of a pair
        cannot fall below ``(d(a) + d(b) - V h) / 2``, with ``d`` distance lower bounds at the ends
        (bounding boxes, or fcl where those are not enough) and ``V`` the pair's speed bound: the sum
        over the joints moving its bodies of ``|dq_i|`` times the largest distance of a body point from
        the joint centre (plus twice the most any point can move in the interval). An interval is
        certified when that bound is at least ``clearance`` for every pair, else it is halved (all
        failing intervals of a round together); an interval whose points move less than
        ``min_motion`` and still fails is where the move is blocked.

        Returns ``(ok, d_min, pair, s)``: whether every point keeps ``clearance``, the smallest
        end-point distance met (m), the pair that set it and its path parameter.
        """
        q0 = np.asarray(q0, dtype=float)
        dq = np.asarray(q1, dtype=float) - q0
        names = self.pair_names()
        mi, _ = self._ms_idx
        a_idx, b_idx = self._mm_idx
        pa = np.concatenate([mi, a_idx]).astype(int)
        pb = np.concatenate([np.full(len(mi), -1), b_idx]).astype(int)
        has_b = pb >= 0
        pb0 = np.maximum(pb, 0)
        last = np.append(self.links.last_joint, [5, 5])
        adq = np.abs(dq)
        jm = (np.arange(6)[None, :] <= last[:, None]) * adq[None, :]  # (M, 6) |dq_i| of the joints moving body m
        rmax = float(np.sum(adq * self.sweep_radii))

        S = list(np.linspace(0.0, 1.0, grid + 1))
        d0, dist0, b0 = self._along(q0, dq, np.array(S), with_bodies=True)
        D = [row.copy() for row in d0]
        DIST = [row for row in dist0]
        EX = [self._exact_mask.copy() for _ in S]
        BOD = [_node(b0, i) for i in range(len(S))]

        placed = {}  # moving body -> the path node it is placed at (fcl objects are shared)

        def exact(i, k):
            if not EX[i][k]:
                D[i][k] = self._exact_pair(None, k, BOD[i], placed, i)
                EX[i][k] = True

        def settle(ids):
            """Exact distances where the bound says the clearance may be violated; a violation blocks."""
            for i in ids:
                for k in np.nonzero(D[i] < clearance)[0]:
                    exact(i, int(k))
                bad = np.nonzero(EX[i] & (D[i] < clearance))[0]
                if bad.size:
                    k = int(bad[np.argmin(D[i][bad])])
                    return float(D[i][k]), names[k], S[i]
            return None

        hit = settle(range(len(S)))
        if hit:
            return False, *hit
        ia = np.arange(grid)
        ib = ia + 1
        for _ in range(max_rounds):
            if ia.size == 0:
                break
            Sa, Sb = np.array(S)[ia], np.array(S)[ib]
            h = Sb - Sa
            Da, Db = np.stack([D[i] for i in ia]), np.stack([D[i] for i in ib])
            va = np.einsum("nmj,mj->nm", np.stack([DIST[i] for i in ia]) + 2.0 * rmax * h[:, None, None], jm)
            vb = np.einsum("nmj,mj->nm", np.stack([DIST[i] for i in ib]) + 2.0 * rmax * h[:, None, None], jm)
            V = np.maximum(va[:, pa] + np.where(has_b, va[:, pb0], 0.0), vb[:, pa] + np.where(has_b, vb[:, pb0], 0.0))
            lb = 0.5 * (Da + Db - V * h[:, None])
            fj, fk = np.nonzero(lb < clearance)
            if fj.size:
                # node by node, so that each moving body is placed once per node
                for i, k in sorted({(int(ia[j]), int(k)) for j, k in zip(fj, fk)}
                                   | {(int(ib[j]), int(k)) for j, k in zip(fj, fk)}):
                    exact(i, k)
                Da, Db = np.stack([D[i] for i in ia]), np.stack([D[i] for i in ib])
                lb = 0.5 * (Da + Db - V * h[:, None])
            fail = np.any(lb < clearance, axis=1)
            if not fail.any():
                ia = ia[:0]
                break
            Vf = np.where(lb < clearance, V, 0.0).max(axis=1) * h
            stuck = fail & (Vf < min_motion)
            if stuck.any():
                j = int(np.nonzero(stuck)[0][0])
                k = int(np.argmin(lb[j]))
                return False, float(min(D[ia[j]][k], D[ib[j]][k])), names[k], S[ia[j]]
            ja, jb = ia[fail], ib[fail]
            mids = 0.5 * (np.array(S)[ja] + np.array(S)[jb])
            dm, distm, bm = self._along(q0, dq, mids, with_bodies=True)
            BOD.extend(_node(bm, i) for i in range(len(mids)))
            new = np.arange(len(S), len(S) + len(mids))
            S.extend(mids.tolist())
            D.extend(row.copy() for row in dm)
            DIST.extend(row for row in distm)
            EX.extend(self._exact_mask.copy() for _ in mids)
            hit = settle(new)
            if hit:
                return False, *hit
            ia = np.concatenate([ja, new])
            ib = np.concatenate([new, jb])
        if ia.size:
            return False, float("nan"), "too many subdivisions", 0.0
        dd = np.stack(D)
        i, k = np.unravel_index(int(np.argmin(dd)), dd.shape)
        return True, float(dd[i, k]), names[k], S[i]


def _node(b: Bodies, i: int) -> Bodies:
    return Bodies(b.seg[i], b.hold[i], b.T_rs[i], None if b.T_links is None else b.T_links[i])


def _bvh(mesh):
    fcl = _fcl()
    m = fcl.BVHModel()
    m.beginModel(len(mesh.vertices), len(mesh.faces))
    m.addSubModel(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int32))
    m.endModel()
    return m


def _corners(bounds) -> np.ndarray:
    lo, hi = np.asarray(bounds, dtype=float)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
