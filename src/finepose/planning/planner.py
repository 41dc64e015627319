"""Planning a measurement task: one robot pose per point and direction, and the moves between them.

For each measurement point ``p`` (sample frame) and alignment (its directions ``d_j``, one per
detector, zero = skip that detector) the planner looks for the sample pose ``T_rig_sample`` with

    R d_j = ±q_j   (each direction along its detector's scattering vector, sign free: strain is axial)
    R p + t = g    (the point at the gauge-volume centre)

With one direction a rotation about ``q`` is free (the *free angle* φ): ``R(φ) = Rot(q, φ) R0``;
it is searched on a grid (default 10°) and refined (2° grid, then a parabola), for both signs,
with all 8 IK branches at every candidate. With two directions the rotation is fixed (Kabsch fit
of ±d_j onto q_j; the directions must be as far apart as the scattering vectors).

A candidate is feasible when the nominal IK branch is inside the joint limits by a margin, the
markers are visible (:mod:`.visibility`), the predicted TRE is below its bound and nothing comes
within the clearance (:mod:`.world`). Among the feasible candidates the planner minimises the
neutron path length through the sample (the longest over the active detectors; incident +
diffracted, at the gauge centre for ranking, averaged over the gauge volume for the reported
value), then the predicted TRE, then the joint motion from the previous point (``path_tie_mm``
and ``tre_tie_um`` set what counts as equal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from ..geometry import invert, rotation_between_vectors
from .pathlength import beam_path_lengths
from .visibility import Visibility, VisibilityConfig
from .world import CollisionWorld, _node

__all__ = ["PlanConfig", "PlanSetup", "PlanTask", "PlannedPoint", "Plan", "Planner", "plan_task"]


@dataclass(frozen=True)
class PlanConfig:
    """Planner settings (units in the names).

    ``free_angle_step_deg`` coarse grid of the free angle; ``refine`` the 2° grid + parabola after
    it; ``allow_flip`` align ``-d`` as well as ``d`` (strain is axial); ``joint_margin_deg`` distance
    kept from every joint limit; ``clearance_mm`` collision clearance at poses and along moves;
    ``gauge_samples`` midpoint nodes per axis of the gauge volume for the reported path length;
    ``path_tie_mm`` / ``tre_tie_um`` what counts as equal in the objective; ``max_checks`` full
    feasibility checks per entry; ``max_tied`` feasible candidates compared inside the path tie
    window (TRE, then joint motion, decide among them); ``visibility`` marker rules
    (:class:`~finepose.planning.VisibilityConfig`); ``transitions`` check the moves;
    ``retreat_mm`` retreat distances tried for blocked moves; ``holder_radius_mm`` the holder post.
    """

    free_angle_step_deg: float = 10.0
    refine: bool = True
    allow_flip: bool = True
    joint_margin_deg: float = 2.0
    clearance_mm: float = 5.0
    gauge_samples: int = 3
    path_tie_mm: float = 0.5
    tre_tie_um: float = 1.0
    max_checks: int = 48
    max_tied: int = 3
    visibility: VisibilityConfig = field(default_factory=VisibilityConfig)
    transitions: bool = True
    retreat_mm: tuple = (100.0, 200.0, 300.0)
    holder_radius_mm: float = 15.0

    def __post_init__(self):
        for k in ("free_angle_step_deg", "clearance_mm", "path_tie_mm", "tre_tie_um", "holder_radius_mm"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise InputError(f"plan config: {k} must be a positive number, got {v!r}")
        if not (np.isfinite(self.joint_margin_deg) and self.joint_margin_deg >= 0):
            raise InputError(f"plan config: joint_margin_deg must be >= 0, got {self.joint_margin_deg!r}")
        if not (isinstance(self.gauge_samples, int) and 1 <= self.gauge_samples <= 9):
            raise InputError(f"plan config: gauge_samples must be an integer 1..9, got {self.gauge_samples!r}")


@dataclass
class PlanSetup:
    """The fixed set-up: arm (nominal), base and sample frames, cameras, start joints.

    ``T_base_rig`` places the plan (rig) frame in the robot base; ``T_flange_sample`` the sample
    in the flange. :meth:`from_scene` takes them from the twin's scene file (CAD-nominal values,
    the ones the twin is built from), so a plan runs unchanged on ``finepose run``.
    ``robot_urdf``: a vendor URDF whose collision meshes replace the arm's capsules in the
    collision world (:class:`~finepose.planning.CollisionWorld`); its flange must follow ``arm``.
    """

    arm: object
    T_base_rig: np.ndarray
    T_flange_sample: np.ndarray
    rig: object
    q_start: np.ndarray
    source: str = ""
    robot_urdf: object = None  # URDF path or UrdfCollisionModel: the links' collision meshes (else capsules)

    @classmethod
    def from_scene(cls, scene=None, *, robot_urdf=None) -> "PlanSetup":
        from ..sim.scene import Scene

        sc = scene if isinstance(scene, Scene) else Scene(scene)
        return cls(sc.robot.arm, sc.T_base_rig_true.copy(), sc.T_flange_sample_true.copy(), sc.rig_true,
                   sc.robot.joints().copy(), source=sc.config.source, robot_urdf=robot_urdf)


@dataclass
class PlanTask:
    """What to measure: the sample solid, its markers and the points with their directions."""

    sample: object  # SampleSolid
    markers: object  # MarkerSet
    points: object  # MeasurementPoints with vectors
    instrument: object  # Instrument
    notes: list = field(default_factory=list)


@dataclass
class PlannedPoint:
    index: int
    point: int
    alignment: int
    enabled: bool
    status: str
    reason: str | None
    directions: dict  # detector name -> (3,) sample-frame direction
    T_rig_sample: np.ndarray | None = None
    joints: np.ndarray | None = None
    branch: int | None = None
    free_angle_deg: float | None = None
    flip: list | None = None
    path_length_mm: dict | None = None
    clearance_mm: float | None = None
    clearance_pair: str | None = None
    markers_visible: int | None = None
    predicted_tre_um: float | None = None
    point_sample: np.ndarray | None = None


@dataclass
class Transition:
    from_index: int | None
    to_index: int
    status: str
    reason: str | None
    waypoints: list  # joint vectors (rad)
    clearance_mm: float | None
    joint_motion_deg: float


@dataclass
class Plan:
    task: PlanTask
    setup: PlanSetup
    config: PlanConfig
    points: list
    order: list
    transitions: list
    notes: list
    timing_s: dict


def _rot_about(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(len(angles), 3, 3) rotations about the unit ``axis``."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _kabsch_dirs(D_sample: np.ndarray, Q_rig: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum |R d_j - q_j|^2 for two or more direction pairs (rows)."""
    a = np.vstack([D_sample, np.cross(D_sample[0], D_sample[1])])
    b = np.vstack([Q_rig, np.cross(Q_rig[0], Q_rig[1])])
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ S @ U.T


class Planner:
    """Plans a :class:`PlanTask` on a :class:`PlanSetup` (see the module docstring)."""

    def __init__(self, task: PlanTask, setup: PlanSetup, config: PlanConfig = PlanConfig(), *, obstacles=()):
        self.task, self.setup, self.cfg = task, setup, config
        inst = task.instrument
        if task.points.vectors is None:
            raise InputError("the measurement points have no directions; give a .vecs file")
        if task.points.n_detectors > len(inst.detectors):
            raise InputError(f"the .vecs file has {task.points.n_detectors} detector column(s) but instrument "
                             f"{inst.name} has {len(inst.detectors)} detector(s) ({', '.join(inst.detector_names)})")
        self.world = CollisionWorld(setup.arm, setup.T_base_rig, setup.T_flange_sample, task.sample, inst,
                                    rig=setup.rig, holder_radius=config.holder_radius_mm * 1e-3, obstacles=obstacles,
                                    robot_urdf=setup.robot_urdf)
        normals = task.markers.normals
        if normals is None:
            normals = task.sample.surface_normals(task.markers.P_sample)
        boxes = [(h.T_rig_part, h.size) for h in inst.hardware if h.kind == "box"]
        self.vis = Visibility(setup.rig, task.markers.P_sample, normals, task.sample.mesh, config=config.visibility,
                              hardware_boxes=boxes)
        self.T_sample_flange = invert(setup.T_flange_sample)
        lim = setup.arm.limits
        m = np.radians(config.joint_margin_deg)
        self.lo, self.hi = lim[:, 0] + m, lim[:, 1] - m
        self.gauge_centre_offsets = [np.zeros((1, 3)) for _ in inst.detectors]
        self.gauge_offsets = [inst.gauge_points(j, n=config.gauge_samples) - inst.gauge_centre
                              for j in range(len(inst.detectors))]
        self.clearance = config.clearance_mm * 1e-3

    # ------------------------------------------------------------------ candidates
    def orientations(self, dirs: dict):
        """Candidate rotations (C, 3, 3), free angles (C,) deg or None, and flips for one alignment.

        ``dirs``: {detector index: unit direction (3,) in the sample frame}.
        """
        inst = self.task.instrument
        js = sorted(dirs)
        signs = (1.0, -1.0) if self.cfg.allow_flip else (1.0,)
        if len(js) == 1:
            j = js[0]
            q = inst.detectors[j].scattering_vector
            step = np.radians(self.cfg.free_angle_step_deg)
            phis = np.arange(0.0, 2 * np.pi - 1e-9, step)
            Rs, angles, flips = [], [], []
            for s in signs:
                R0 = rotation_between_vectors(s * dirs[j], q)
                Rs.append(_rot_about(q, phis) @ R0)
                angles.append(np.degrees(phis))
                flips += [[s < 0]] * len(phis)
            return np.concatenate(Rs), np.concatenate(angles), flips, None
        D = np.array([dirs[j] for j in js])
        Q = np.array([inst.detectors[j].scattering_vector for j in js])
        ang_d = math.degrees(math.acos(np.clip(D[0] @ D[1], -1, 1)))
        ang_q = math.degrees(math.acos(np.clip(Q[0] @ Q[1], -1, 1)))
        Rs, flips = [], []
        import itertools

        for ss in itertools.product(signs, repeat=len(js)):
            Ds = D * np.array(ss)[:, None]
            a = math.degrees(math.acos(np.clip(Ds[0] @ Ds[1], -1, 1)))
            if abs(a - ang_q) > 1e-3:
                continue
            R = _kabsch_dirs(Ds, Q)
            if np.max(np.linalg.norm(Ds @ R.T - Q, axis=1)) > 1e-9 * 10:
                continue
            Rs.append(R)
            flips.append([s < 0 for s in ss])
        if not Rs:
            return None, None, None, (f"directions {ang_d:.3f} deg apart but the detectors' scattering vectors "
                                      f"{ang_q:.3f} deg apart")
        return np.array(Rs), None, flips, None

    def _poses(self, R: np.ndarray, p: np.ndarray):
        g = self.task.instrument.gauge_centre
        T = np.zeros((len(R), 4, 4))
        T[:, :3, :3] = R
        T[:, :3, 3] = g - R @ p
        T[:, 3, 3] = 1.0
        T_bf = self.setup.T_base_rig @ T @ self.T_sample_flange
        return T, T_bf

    def _ik(self, T_bf):
        sol = self.setup.arm.inverse_solutions(T_bf)
        q = sol.q_raw
        reach = np.all(np.isfinite(q), axis=-1)
        inlim = reach & np.all((q >= self.lo) & (q <= self.hi), axis=-1)
        return q, reach, inlim

    def _path(self, R, p, dets, n_full=False):
        """Objective path length (m): max over active detectors; (C,) or NaN if not watertight."""
        if not self.task.sample.watertight:
            return np.full(len(R), np.nan), {}
        inst = self.task.instrument
        per = {}
        for j in dets:
            G = self.gauge_offsets[j] if n_full else self.gauge_centre_offsets[j]
            per[inst.detectors[j].name] = beam_path_lengths(self.task.sample.mesh, R, p, G, inst.beam_direction,
                                                            inst.detectors[j].diffracted_beam)
        return np.max(np.stack(list(per.values())), axis=0), per

    def _motion(self, q, q_prev):
        return np.sum(np.abs(q - q_prev) * self.world.sweep_radii, axis=-1)

    def _check(self, T_rs, q, p, seen=None, bodies=None, fail_floor=-1):
        """Feasibility of one (pose, joints): (ok, stage, reason, markers, tre, clearance, pair).

        ``seen``: the sample-only sightlines (cameras, markers) of this pose, if already known.
        ``fail_floor``: the caller ignores failures of a stage at or below it; when it is 4 or more
        a collision is looked for first (with an early exit, before the ray casts) and reported
        as ``(False, 4, None, ...)`` without its details.
        """
        cfg = self.cfg.visibility
        if seen is None:
            seen = self.vis.seen_by_sample(T_rs)
        n0 = int(np.count_nonzero(np.count_nonzero(seen, axis=0) >= cfg.min_cameras))
        if n0 < cfg.min_markers:
            return False, 2, f"markers_visible {n0} < {cfg.min_markers}", n0, None, None, None
        bodies = self.world.bodies(q) if bodies is None else bodies
        dists = None
        if fail_floor >= 4:
            dd, names = self.world.distances(q, cutoff=self.clearance, bodies=bodies, stop_below=self.clearance)
            if float(np.min(dd)) < self.clearance:
                return False, 4, None, None, None, None, None
            dists = (dd, names)  # no early exit: the same distances as the full query
        caps = np.vstack([bodies.seg, bodies.hold[None]])
        radii = np.append(self.world.links.radii, self.world.holder_radius)
        seen = self.vis.occluded_by_robot(seen, T_rs, caps, radii)
        n, tre = self.vis.summary(seen, p)
        if n < cfg.min_markers:
            return False, 2, f"markers_visible {n} < {cfg.min_markers}", n, None, None, None
        if not tre <= cfg.max_tre_um:
            return False, 3, f"predicted_tre {tre:.1f} um > {cfg.max_tre_um:g} um", n, tre, None, None
        dd, names = self.world.distances(q, cutoff=self.clearance, bodies=bodies) if dists is None else dists
        k = int(np.argmin(dd))
        d, pair = float(dd[k]), names[k]
        if d < self.clearance:
            what = f"{d * 1e3:.1f} mm" if d > 0 else "overlap"
            return False, 4, f"collision: {pair} {what}", n, tre, d, pair
        return True, 5, None, n, tre, d, pair

    # ------------------------------------------------------------------ one task entry
    def plan_entry(self, entry: PlannedPoint, q_prev: np.ndarray) -> PlannedPoint:
        p = entry.point_sample
        dets = {self.task.instrument.detector_names.index(k): v for k, v in entry.directions.items()}
        R, angles, flips, why = self.orientations(dets)
        if R is None:
            entry.status, entry.reason = "directions", why
            return entry
        T, T_bf = self._poses(R, p)
        q, reach, inlim = self._ik(T_bf)
        if not reach.any():
            entry.status, entry.reason = "unreachable", "unreachable: no IK branch reaches the pose at any free angle"
            return entry
        if not inlim.any():
            entry.status = "joint_limit"
            entry.reason = f"joint_limit: every reachable branch is within {self.cfg.joint_margin_deg:g} deg of a limit"
            return entry
        cand = np.nonzero(inlim.any(axis=1))[0]
        path, _ = self._path(R[cand], p, list(dets))
        key = np.nan_to_num(path, nan=0.0)
        order = cand[np.argsort(key, kind="stable")]
        pathd = dict(zip(cand.tolist(), key.tolist()))
        best = None  # (score, c, b, n, tre, d, pair)
        best_fail = (-1, None)
        checks = 0
        tie = self.cfg.path_tie_mm * 1e-3
        first_ok_path = None
        n_feasible = 0
        vcfg = self.cfg.visibility
        seen_all, n_vis = {}, {}
        chunk = 12  # sample-only visibility, computed for the candidates in path order as needed
        for kk, c in enumerate(order):
            if kk not in seen_all:
                ks = list(range(kk, min(kk + chunk, len(order))))
                sb = self.vis.seen_by_sample_batch(T[order[ks]])
                nb = np.count_nonzero(np.count_nonzero(sb, axis=1) >= vcfg.min_cameras, axis=1)
                for j, k2 in enumerate(ks):
                    seen_all[k2], n_vis[k2] = sb[j], int(nb[j])
            if first_ok_path is not None and pathd[c] > first_ok_path + tie:
                break
            if checks >= self.cfg.max_checks:
                break
            if n_vis[kk] < vcfg.min_markers:
                if best_fail[0] < 2:
                    best_fail = (2, f"markers_visible {int(n_vis[kk])} < {vcfg.min_markers}")
                continue
            # the TRE bound on the sightlines the sample alone allows (the arm can only take some away)
            _, tre0 = self.vis.summary(seen_all[kk], p)
            if not tre0 <= vcfg.max_tre_um:
                if best_fail[0] < 3:
                    best_fail = (3, f"predicted_tre {tre0:.1f} um > {vcfg.max_tre_um:g} um")
                continue
            bs = np.nonzero(inlim[c])[0]
            mots = self._motion(q[c, bs], q_prev)
            bs = bs[np.argsort(mots)]
            if best is not None:
                # branch and bound: the arm only removes sightlines, so the sample's own TRE and the
                # smallest joint motion give the best score this candidate could reach
                opt = (round((pathd[c] - first_ok_path) / tie), round(tre0 / self.cfg.tre_tie_um), float(np.min(mots)))
                if not opt < best[0]:
                    continue
            b_all = self.world.bodies(q[c, bs])
            for ib, b in enumerate(bs):
                checks += 1
                ok, stage, reason, n, tre, d, pair = self._check(T[c], q[c, b], p, seen_all[kk],
                                                                 _node(b_all, ib),
                                                                 fail_floor=best_fail[0])
                if not ok:
                    if stage > best_fail[0]:
                        best_fail = (stage, reason)
                    continue
                if first_ok_path is None:
                    first_ok_path = pathd[c]
                mot = float(self._motion(q[c, b], q_prev))
                score = (round((pathd[c] - first_ok_path) / tie), round(tre / self.cfg.tre_tie_um), mot)
                if best is None or score < best[0]:
                    best = (score, c, b, n, tre, d, pair)
                n_feasible += 1
                break
            if n_feasible >= self.cfg.max_tied:
                break
        if best is None:
            stage, reason = best_fail
            entry.status = reason.split(" ")[0].rstrip(":") if reason else "infeasible"
            entry.reason = reason or "no feasible candidate"
            return entry
        _, c, b, n, tre, d, pair = best
        Rc, qc, Tc = R[c], q[c, b], T[c]
        ang = None if angles is None else float(angles[c])
        if angles is not None and self.cfg.refine and self.task.sample.watertight and not self._flat(c, len(R), pathd):
            Rc, qc, Tc, ang, n, tre, d, pair = self._refine(dets, p, flips[c], ang, b, (Rc, qc, Tc, n, tre, d, pair),
                                                            pathd[c])
        entry.status, entry.reason = "ok", None
        entry.T_rig_sample, entry.joints, entry.branch = Tc, qc, int(b)
        entry.free_angle_deg = None if ang is None else float(ang % 360.0)
        entry.flip = flips[c]
        entry.markers_visible, entry.predicted_tre_um = int(n), float(tre)
        dd, names = self.world.distances(qc, cutoff=0.2, min_only=True)  # exact below 200 mm, a lower bound above
        k = int(np.argmin(dd))
        entry.clearance_mm, entry.clearance_pair = float(dd[k]) * 1e3, names[k]
        if self.task.sample.watertight:
            _, per = self._path(Rc[None], p, list(dets), n_full=True)
            entry.path_length_mm = {k: float(v[0]) * 1e3 for k, v in per.items()}
        return entry

    def _flat(self, c, n_cand, pathd) -> bool:
        """The path is the same (to 1e-12 m) at both coarse neighbours of candidate c: nothing to refine."""
        n_sign = 2 if self.cfg.allow_flip else 1
        n_phi = n_cand // n_sign
        base, i = (c // n_phi) * n_phi, c % n_phi
        nb = [base + (i - 1) % n_phi, base + (i + 1) % n_phi]
        return all(k in pathd and abs(pathd[k] - pathd[c]) < 1e-12 for k in nb)

    def _refine(self, dets, p, flip, ang, b, current, cur_path):
        """2° grid around the coarse free angle, a parabola through the best three; keep if feasible."""
        (j,) = list(dets)
        inst = self.task.instrument
        q_vec = inst.detectors[j].scattering_vector
        s = -1.0 if flip[0] else 1.0
        R0 = rotation_between_vectors(s * dets[j], q_vec)
        step = self.cfg.free_angle_step_deg
        fine = np.radians(ang + np.arange(-step, step + 1e-9, min(2.0, step / 4)))
        Rf = _rot_about(q_vec, fine) @ R0
        path, _ = self._path(Rf, p, [j])
        k = int(np.argmin(path))
        phi = fine[k]
        if 0 < k < len(fine) - 1:
            y0, y1, y2 = path[k - 1], path[k], path[k + 1]
            den = y0 - 2 * y1 + y2
            if den > 1e-15:
                h = fine[1] - fine[0]
                phi = fine[k] + 0.5 * h * (y0 - y2) / den
        Rp = _rot_about(q_vec, np.array([phi])) @ R0
        new_path, _ = self._path(Rp, p, [j])  # cur_path: the coarse candidate's, computed the same way
        if not new_path[0] < cur_path - 1e-9:
            Rc, qc, Tc, n, tre, d, pair = current
            return Rc, qc, Tc, ang, n, tre, d, pair
        T, T_bf = self._poses(Rp, p)
        q, reach, inlim = self._ik(T_bf)
        if not inlim[0, b]:
            Rc, qc, Tc, n, tre, d, pair = current
            return Rc, qc, Tc, ang, n, tre, d, pair
        ok, _, _, n, tre, d, pair = self._check(T[0], q[0, b], p, fail_floor=5)
        if not ok:
            Rc, qc, Tc, n, tre, d, pair = current
            return Rc, qc, Tc, ang, n, tre, d, pair
        return Rp[0], q[0, b], T[0], float(np.degrees(phi)), n, tre, d, pair

    # ------------------------------------------------------------------ entries of a task
    def entries(self) -> list:
        pts = self.task.points
        names = self.task.instrument.detector_names
        inside = self.task.sample.contains(pts.points) if self.task.sample.watertight else None
        out = []
        A = pts.n_alignments
        for m in range(len(pts)):
            for a in range(A):
                V = pts.vectors[a, m].reshape(-1, 3)
                dirs = {names[j]: V[j].copy() for j in range(V.shape[0]) if np.linalg.norm(V[j]) > 0.5}
                e = PlannedPoint(index=len(out), point=m, alignment=a, enabled=bool(pts.enabled[m]), status="pending",
                                 reason=None, directions=dirs, point_sample=pts.points[m].copy())
                if not e.enabled:
                    e.status, e.reason = "disabled", "disabled in the .measurement file"
                elif not dirs:
                    e.status, e.reason = "no_direction", "every detector's vector is zero for this alignment"
                elif inside is not None and not inside[m]:
                    e.status = "outside_sample"
                    e.reason = f"outside_sample: the point is {self.task.sample.surface_distance(pts.points[m:m + 1])[0] * 1e3:.2f} mm outside the solid"
                out.append(e)
        return out

    # ------------------------------------------------------------------ transitions
    def transition(self, qa, qb, a_idx, b_idx, T_a=None, T_b=None) -> Transition:
        mot = float(np.degrees(np.max(np.abs(qb - qa))))
        ok, d, pair, s = self.world.check_segment(qa, qb, self.clearance)
        if ok:
            return Transition(a_idx, b_idx, "ok", None, [], d * 1e3, mot)
        direct = f"direct move blocked: {pair} {d * 1e3:.1f} mm at {s * 100:.0f}% of the move"
        wp = self._retreat_route(qa, qb, T_a, T_b)
        if wp is not None:
            route, dmin = wp
            return Transition(a_idx, b_idx, "ok", f"{direct}; retreat-and-approach waypoints", route, dmin * 1e3, mot)
        return Transition(a_idx, b_idx, "blocked", f"{direct}; no retreat-and-approach route found", [], d * 1e3, mot)

    def _retreat_dirs(self):
        inst = self.task.instrument
        # away from the fixed hardware: opposite the mean direction to the hardware parts, then
        # up, then towards the robot base, then the other axes
        cs = [h.trimesh().centroid - inst.gauge_centre for h in inst.hardware]
        dirs = []
        if cs:
            v = -np.sum([c / np.linalg.norm(c) for c in cs if np.linalg.norm(c) > 0], axis=0)
            v -= (v @ inst.beam_direction) * inst.beam_direction  # beam-free: across the beam
            if np.linalg.norm(v) > 1e-6:
                dirs.append(v / np.linalg.norm(v))
        base = self.world.T_rig_base[:3, 3] - inst.gauge_centre
        base -= (base @ inst.up) * inst.up
        dirs += [inst.up, base / max(np.linalg.norm(base), 1e-9), -inst.up]
        e_h = np.cross(inst.up, inst.beam_direction)
        dirs += [e_h, -e_h, -inst.beam_direction, inst.beam_direction]
        out = []
        for d in dirs:
            if all(abs(d @ o) < 0.999 for o in out):
                out.append(d)
        return out

    def _retreat_route(self, qa, qb, T_a, T_b):
        if T_a is None or T_b is None:
            return None
        arm = self.setup.arm
        for dist in self.cfg.retreat_mm:
            for u in self._retreat_dirs():
                Ta, Tb = T_a.copy(), T_b.copy()
                Ta[:3, 3] += u * dist * 1e-3
                Tb[:3, 3] += u * dist * 1e-3
                wa = arm.inverse_nearest(self.setup.T_base_rig @ Ta @ self.T_sample_flange, qa)
                wb = arm.inverse_nearest(self.setup.T_base_rig @ Tb @ self.T_sample_flange, qb)
                if not (np.all(np.isfinite(wa)) and np.all(np.isfinite(wb))):
                    continue
                if not (np.all((wa >= self.lo) & (wa <= self.hi)) and np.all((wb >= self.lo) & (wb <= self.hi))):
                    continue
                dmin = np.inf
                good = True
                for x, y in ((qa, wa), (wa, wb), (wb, qb)):
                    ok, d, _, _ = self.world.check_segment(x, y, self.clearance)
                    if not ok:
                        good = False
                        break
                    dmin = min(dmin, d)
                if good:
                    return [wa, wb], dmin
        return None

    # ------------------------------------------------------------------ whole plan
    def plan(self, *, order: str = "keep", progress=None) -> Plan:
        import time

        if order not in ("keep", "shortest"):
            raise InputError(f"order must be 'keep' or 'shortest', got {order!r}")
        t0, c0 = time.perf_counter(), time.process_time()
        entries = self.entries()
        q_prev = self.setup.q_start
        for e in entries:
            if e.status == "pending":
                self.plan_entry(e, q_prev)
                if e.status == "ok":
                    q_prev = e.joints
            if progress is not None:
                progress(1)
        t1, c1 = time.perf_counter(), time.process_time()
        ok = [e.index for e in entries if e.status == "ok"]
        seq = ok if order == "keep" else self.shortest_order(entries, ok)
        transitions = []
        if self.cfg.transitions:
            qa, Ta, ia = self.setup.q_start, self._start_pose(), None
            for i in seq:
                e = entries[i]
                transitions.append(self.transition(qa, e.joints, ia, i, Ta, e.T_rig_sample))
                qa, Ta, ia = e.joints, e.T_rig_sample, i
                if progress is not None:
                    progress(1)
        if progress is not None and self.cfg.transitions:
            progress(len(entries) - len(seq))  # entries without a transition: the bar ends at 100 %
        t2, c2 = time.perf_counter(), time.process_time()
        notes = list(self.task.notes) + list(self.task.sample.notes) + list(self.task.instrument.notes)
        return Plan(self.task, self.setup, self.cfg, entries, seq, transitions, notes,
                    {"points_s": t1 - t0, "transitions_s": t2 - t1, "points_cpu_s": c1 - c0,
                     "transitions_cpu_s": c2 - c1})

    def _start_pose(self):
        T_bf = self.setup.arm.forward(self.setup.q_start)
        return invert(self.setup.T_base_rig) @ T_bf @ self.setup.T_flange_sample

    def shortest_order(self, entries, ok) -> list:
        """Nearest-neighbour tour from the start joints, improved by 2-opt (joint-motion metric)."""
        if len(ok) < 3:
            return list(ok)
        Q = np.array([entries[i].joints for i in ok])
        w = self.world.sweep_radii
        Dm = np.sum(np.abs(Q[:, None, :] - Q[None, :, :]) * w, axis=-1)
        d0 = np.sum(np.abs(Q - self.setup.q_start) * w, axis=-1)
        n = len(ok)
        tour = [int(np.argmin(d0))]
        left = np.ones(n, dtype=bool)
        left[tour[0]] = False
        for _ in range(n - 1):
            row = np.where(left, Dm[tour[-1]], np.inf)
            k = int(np.argmin(row))
            tour.append(k)
            left[k] = False
        tour = np.array(tour)
        # 2-opt on the open path starting at the start pose (virtual node -1)
        improved = True
        passes = 0
        while improved and passes < 20:
            improved = False
            passes += 1
            for i in range(0, n - 1):
                a = tour[i - 1] if i > 0 else None
                b = tour[i]
                da_b = d0[b] if a is None else Dm[a, b]
                c = tour[i + 1:]
                d = np.append(tour[i + 2:], -1)
                dd = np.where(d >= 0, Dm[c, np.maximum(d, 0)], 0.0)
                dac = d0[c] if a is None else Dm[a, c]
                dbd = np.where(d >= 0, Dm[b, np.maximum(d, 0)], 0.0)
                gain = (da_b + dd) - (dac + dbd)
                k = int(np.argmax(gain))
                if gain[k] > 1e-12:
                    j = i + 1 + k
                    tour[i:j + 1] = tour[i:j + 1][::-1]
                    improved = True
        return [ok[k] for k in tour]


def plan_task(task: PlanTask, setup: PlanSetup | None = None, config: PlanConfig = PlanConfig(), *,
              order: str = "keep", progress=None, obstacles=()) -> Plan:
    """Plan a task on a set-up (default: the twin's default scene). See :class:`Planner`."""
    setup = PlanSetup.from_scene() if setup is None else setup
    return Planner(task, setup, config, obstacles=obstacles).plan(order=order, progress=progress)
