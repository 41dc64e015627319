"""Multi-view correspondence of unlabelled marker detections with epipolar geometry.

Given the 2D centres every camera saw, decide which detections are the same
marker. The method works over all views at once:

1. **Pair candidates.** For every camera pair ``(i, j)`` and detections ``a, b``
   the symmetric epipolar distance (Hartley & Zisserman 2004, ch. 9: ``x_jᵀ E x_i = 0`` on
   undistorted normalised coordinates, converted to pixels with each camera's
   focal length) must be below ``max_epipolar_px``; the closest points of the two
   rays must lie in front of both cameras (and inside ``workspace`` if given);
   if both detections carry an apparent diameter, the physical diameters they
   imply (``d_px · depth / f``) must agree within ``max_size_ratio``.
2. **Track hypotheses.** Each candidate pair is triangulated and projected into
   every other camera; the nearest detection within ``max_reprojection_px``
   joins the track. All hypotheses are refined at once by the batched
   Gauss-Newton of :func:`~finepose.camera.triangulation.triangulate`, views that
   reproject worse than ``max_reprojection_px`` are dropped and the rest refined again.
3. **Selection.** Tracks seen by three or more cameras are accepted greedily,
   most views first, then lowest reprojection cost, each detection used once: a
   detection near several epipolar lines is given to the track that a third view
   confirms. Detections left over are matched pairwise by a minimum-cost
   assignment (``scipy.optimize.linear_sum_assignment``, maximum cardinality,
   then least χ²); two-view tracks whose detections had another candidate
   are flagged ``ambiguous`` (two views cannot resolve it; registration can).
4. Detections in no track are rejected with a reason: no partner in any other
   camera ("seen by one camera only"), or lost to a better-supported track.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import InputError
from .detections import Detections
from .model import _from_pixels, _undistort_newton
from .rig import CameraRig
from .triangulation import triangulate

__all__ = ["Correspondence", "match_detections", "epipolar_distances", "tracks_to_arrays"]

REASON_SINGLE = "seen by one camera only (no epipolar partner in any other camera)"
REASON_LOST = "its epipolar partners belong to better-supported tracks"
REASON_UNDISTORT = "outside the invertible region of the lens model"
REASON_LABEL = "label seen by one camera only"


@dataclass(frozen=True)
class Correspondence:
    """Which detections are the same marker.

    Attributes
    ----------
    tracks : (M, C) int
        Detection index in each camera for each matched marker, -1 where the camera does not see it.
    n_views : (M,) int
    cost : (M,) float
        Unit-σ reprojection χ² of the refined track, px².
    ambiguous : (M,) bool
        Two-view tracks whose detections had another epipolar candidate.
    rejected : tuple of (camera index, detection index, reason)
        Detections in no track.
    """

    tracks: np.ndarray
    n_views: np.ndarray
    cost: np.ndarray
    ambiguous: np.ndarray
    rejected: tuple


def _normalised(rig: CameraRig, det: Detections):
    xs, oks = [], []
    for c, cam in enumerate(rig):
        uv = det.uv[c]
        if uv.shape[0] == 0:
            xs.append(np.zeros((0, 2)))
            oks.append(np.zeros(0, dtype=bool))
            continue
        k = cam.intrinsics
        x, ok, _ = _undistort_newton(k, _from_pixels(k, uv), tol_px=1e-6, max_iter=50)
        xs.append(x)
        oks.append(ok)
    return xs, oks


def epipolar_distances(rig: CameraRig, i: int, j: int, xy_i, xy_j) -> np.ndarray:
    """Symmetric epipolar distance in pixels ``(n_i, n_j)`` between undistorted normalised points.

    The larger of the two point-to-epipolar-line distances, each scaled by the
    focal length of the image it is measured in.
    """
    E = rig.essential(i, j)
    hi = np.concatenate([xy_i, np.ones((len(xy_i), 1))], axis=1)
    hj = np.concatenate([xy_j, np.ones((len(xy_j), 1))], axis=1)
    lj = hi @ E.T  # (n_i, 3) lines in image j
    li = hj @ E  # (n_j, 3) lines in image i
    alg = hj @ lj.T  # (n_j, n_i) = x_jᵀ E x_i
    fi = np.sqrt(rig[i].intrinsics.fx * rig[i].intrinsics.fy)
    fj = np.sqrt(rig[j].intrinsics.fx * rig[j].intrinsics.fy)
    dj = np.abs(alg) / np.linalg.norm(lj[:, :2], axis=1)[None, :] * fj
    di = np.abs(alg) / np.linalg.norm(li[:, :2], axis=1)[:, None] * fi
    return np.maximum(dj, di).T


def _ray_midpoints(oi, di, oj, dj):
    """Closest-approach parameters and midpoints of ray bundles (broadcast)."""
    w = oi - oj
    a = np.sum(di * di, -1)
    b = np.sum(di * dj, -1)
    c = np.sum(dj * dj, -1)
    d = np.sum(di * w, -1)
    e = np.sum(dj * w, -1)
    den = a * c - b * b
    den = np.where(np.abs(den) < 1e-15, 1e-15, den)
    s = (b * e - c * d) / den
    t = (a * e - b * d) / den
    X = 0.5 * ((oi + s[..., None] * di) + (oj + t[..., None] * dj))
    return s, t, X


def match_detections(
    rig: CameraRig,
    detections: Detections,
    *,
    max_epipolar_px: float = 2.0,
    max_reprojection_px: float | None = None,
    max_size_ratio: float = 1.5,
    workspace=None,
    use_labels: bool = True,
) -> Correspondence:
    """Match unlabelled detections across all cameras of ``rig``.

    Parameters
    ----------
    rig : CameraRig
        Estimated cameras.
    detections : Detections
        Per-camera centres (reordered to the rig by camera name).
    max_epipolar_px : float
        Gate on the symmetric epipolar distance, px. It must cover centre noise
        and the epipolar error that the calibration uncertainty causes.
    max_reprojection_px : float, optional
        Gate on the reprojection error in the refined track, px (default ``2 × max_epipolar_px``).
    max_size_ratio : float
        Largest accepted ratio of the physical diameters two views imply.
    workspace : ((3,), (3,)), optional
        ``(centre, half_extents)`` of an axis-aligned rig-frame box, metres, that holds every marker.
    use_labels : bool
        If every detection carries a label (``>= 0``), match by label instead of geometry.

    Returns
    -------
    Correspondence
    """
    if not isinstance(rig, CameraRig):
        raise InputError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    if not isinstance(detections, Detections):
        raise InputError(f"detections: expected a Detections, got {type(detections).__name__}")
    if max_epipolar_px <= 0:
        raise InputError(f"max_epipolar_px: must be positive, got {max_epipolar_px}")
    det = detections.for_rig(rig)
    C = len(rig)
    if use_labels and all(np.all(l >= 0) for l in det.labels) and sum(det.counts) > 0:
        return _match_by_label(det, C)
    rmax = 2.0 * max_epipolar_px if max_reprojection_px is None else float(max_reprojection_px)
    xs, oks = _normalised(rig, det)
    T = rig.T_cam_rig
    centres = rig.centres
    rays = []
    for c in range(C):
        h = np.concatenate([xs[c], np.ones((len(xs[c]), 1))], axis=1)
        rays.append(h @ T[c, :3, :3])  # rig-frame directions R_cᵀ h (rows)
    fpx = np.array([np.sqrt(cam.intrinsics.fx * cam.intrinsics.fy) for cam in rig])

    # 1. pair candidates ----------------------------------------------------------
    cand = {}  # (i, j) -> list of (a, b, dist)
    hyps = []  # seed pairs as (i, a, j, b)
    for i in range(C):
        for j in range(i + 1, C):
            ni, nj = len(xs[i]), len(xs[j])
            if ni == 0 or nj == 0:
                continue
            D = epipolar_distances(rig, i, j, xs[i], xs[j])
            D[~oks[i]] = np.inf
            D[:, ~oks[j]] = np.inf
            a, b = np.nonzero(D <= max_epipolar_px)
            if a.size == 0:
                continue
            s, t, X = _ray_midpoints(centres[i], rays[i][a], centres[j], rays[j][b])
            good = (s > 0) & (t > 0)
            if workspace is not None:
                wc, wh = (np.asarray(v, dtype=np.float64) for v in workspace)
                good &= np.all(np.abs(X - wc) <= wh, axis=1)
            di, dj = det.diameter_px[i][a], det.diameter_px[j][b]
            known = np.isfinite(di) & np.isfinite(dj) & (di > 0) & (dj > 0)
            if np.any(known):
                zi = (X @ T[i, :3, :3].T + T[i, :3, 3])[:, 2]
                zj = (X @ T[j, :3, :3].T + T[j, :3, 3])[:, 2]
                Di = di * zi / fpx[i]
                Dj = dj * zj / fpx[j]
                with np.errstate(invalid="ignore", divide="ignore"):
                    ratio = np.maximum(Di / Dj, Dj / Di)
                good &= ~known | (ratio <= max_size_ratio)
            a, b, X = a[good], b[good], X[good]
            cand[(i, j)] = list(zip(a.tolist(), b.tolist(), D[a, b].tolist()))
            for n in range(a.size):
                hyps.append((i, int(a[n]), j, int(b[n]), X[n]))

    # 2. extend every seed pair to a track over all cameras ------------------------
    tracks = []
    for i, a, j, b, X in hyps:
        tr = -np.ones(C, dtype=int)
        tr[i], tr[j] = a, b
        tracks.append(tr)
    if tracks and C > 2:
        Xs = np.array([h[4] for h in hyps])
        uv_pred, _ = rig.project(Xs)
        for k in range(C):
            if len(det.uv[k]) == 0:
                continue
            dd = np.linalg.norm(uv_pred[k][:, None, :] - det.uv[k][None, :, :], axis=2)  # (H, n_k)
            dd = np.where(np.isnan(dd), np.inf, dd)
            nearest = np.argmin(dd, axis=1)
            ok = dd[np.arange(len(tracks)), nearest] <= rmax
            for h in np.nonzero(ok)[0]:
                if tracks[h][k] < 0:
                    tracks[h][k] = nearest[h]
    # de-duplicate
    uniq = {}
    for tr in tracks:
        uniq.setdefault(tuple(tr.tolist()), tr)
    tracks = list(uniq.values())
    if tracks and C == 2:
        # Two cameras: the track is the seed pair; its cost is the squared epipolar distance.
        Tk = np.array(tracks)
        cost = np.array([d * d for lst in cand.values() for _, _, d in lst])
        nv = np.full(len(Tk), 2)
    elif tracks:
        Tk = np.array(tracks)
        Tk, cost = _refine_tracks(rig, det, Tk, rmax)
        nv = (Tk >= 0).sum(axis=1)
        keep = nv >= 2
        Tk, cost, nv = Tk[keep], cost[keep], nv[keep]
    else:
        Tk, cost, nv = np.zeros((0, C), dtype=int), np.zeros(0), np.zeros(0, dtype=int)

    # 3. selection ------------------------------------------------------------------
    used = [np.zeros(len(det.uv[c]), dtype=bool) for c in range(C)]
    accepted, acc_cost = [], []
    order = np.lexsort((cost / np.maximum(nv, 1), -nv))
    for h in order:
        if nv[h] < 3:
            break
        tr = Tk[h]
        if any(used[c][tr[c]] for c in range(C) if tr[c] >= 0):
            continue
        for c in range(C):
            if tr[c] >= 0:
                used[c][tr[c]] = True
        accepted.append(tr)
        acc_cost.append(cost[h])
    ambiguous = [False] * len(accepted)
    # Two-view leftovers: assignment per camera pair.
    two = nv == 2
    for (i, j), lst in cand.items():
        rows = [(h, Tk[h, i], Tk[h, j]) for h in np.nonzero(two)[0] if Tk[h, i] >= 0 and Tk[h, j] >= 0]
        rows = [r for r in rows if not used[i][r[1]] and not used[j][r[2]]]
        if not rows:
            continue
        ai = sorted({r[1] for r in rows})
        bj = sorted({r[2] for r in rows})
        pa = {v: n for n, v in enumerate(ai)}
        pb = {v: n for n, v in enumerate(bj)}
        BIG = 1e6
        Cm = np.full((len(ai), len(bj)), 2 * BIG)
        hid = -np.ones((len(ai), len(bj)), dtype=int)
        for h, a, b in rows:
            Cm[pa[a], pb[b]] = cost[h] - BIG  # maximum cardinality first, then least cost
            hid[pa[a], pb[b]] = h
        r_ind, c_ind = linear_sum_assignment(Cm)
        n_alt_a = (hid >= 0).sum(axis=1)
        n_alt_b = (hid >= 0).sum(axis=0)
        la = np.array([x[0] for x in lst], dtype=int)
        lb = np.array([x[1] for x in lst], dtype=int)
        cnt_a = np.bincount(la, minlength=len(det.uv[i]))
        cnt_b = np.bincount(lb, minlength=len(det.uv[j]))
        for r, cidx in zip(r_ind, c_ind):
            h = hid[r, cidx]
            if h < 0:
                continue
            a, b = ai[r], bj[cidx]
            used[i][a] = used[j][b] = True
            accepted.append(Tk[h])
            acc_cost.append(cost[h])
            ambiguous.append(bool(cnt_a[a] > 1 or cnt_b[b] > 1 or n_alt_a[r] > 1 or n_alt_b[cidx] > 1))

    # 4. rejected detections ------------------------------------------------------------
    partnered = [np.zeros(len(det.uv[c]), dtype=bool) for c in range(C)]
    for (i, j), lst in cand.items():
        for a, b, _ in lst:
            partnered[i][a] = True
            partnered[j][b] = True
    rejected = []
    for c in range(C):
        for n in range(len(det.uv[c])):
            if used[c][n]:
                continue
            if not oks[c][n]:
                reason = REASON_UNDISTORT
            elif partnered[c][n]:
                reason = REASON_LOST
            else:
                reason = REASON_SINGLE
            rejected.append((c, n, reason))
    tracks_arr = np.array(accepted, dtype=int).reshape(-1, C)
    return Correspondence(
        tracks=tracks_arr,
        n_views=(tracks_arr >= 0).sum(axis=1),
        cost=np.array(acc_cost, dtype=float),
        ambiguous=np.array(ambiguous, dtype=bool),
        rejected=tuple(rejected),
    )


def _refine_tracks(rig, det, Tk, rmax):
    """Triangulate all hypotheses at once; drop views beyond ``rmax`` px and refine again."""
    for _ in range(2):
        uv, _ = tracks_to_arrays(det, Tk)
        res = triangulate(rig, uv, sigma_px=1.0, min_ray_angle_rad=np.deg2rad(0.5), max_iter=8, tol_m=1e-10)
        cost = np.full(len(Tk), np.inf)
        Tk = Tk.copy()
        alive = np.zeros(len(Tk), dtype=bool)
        alive[res.index] = True
        Tk[~alive] = -1
        bad = res.reprojection_px > rmax
        rows = res.index
        for n, k in enumerate(rows):
            for c in np.nonzero(bad[n] & res.observed[n])[0]:
                Tk[k, c] = -1
        cost[rows] = res.chi2
        if not np.any(bad):
            break
    return Tk, cost


def tracks_to_arrays(detections: Detections, tracks) -> tuple[np.ndarray, np.ndarray]:
    """Gather per-track pixels and covariances for :func:`triangulate`.

    Parameters
    ----------
    detections : Detections, in rig camera order
    tracks : (M, C) int
        Detection indices, -1 where unseen.

    Returns
    -------
    uv : (M, C, 2) float, NaN where unseen
    cov : (M, C, 2, 2) float, px² (identity where unseen)
    """
    tracks = np.asarray(tracks, dtype=int)
    M, C = tracks.shape
    uv = np.full((M, C, 2), np.nan)
    cov = np.broadcast_to(np.eye(2), (M, C, 2, 2)).copy()
    for c in range(C):
        m = tracks[:, c] >= 0
        if np.any(m):
            uv[m, c] = detections.uv[c][tracks[m, c]]
            cov[m, c] = detections.cov[c][tracks[m, c]]
    return uv, cov


def _match_by_label(det: Detections, C: int) -> Correspondence:
    labels = sorted(set(np.concatenate([l for l in det.labels]).tolist()))
    rows, rejected = [], []
    for lab in labels:
        tr = -np.ones(C, dtype=int)
        for c in range(C):
            hit = np.nonzero(det.labels[c] == lab)[0]
            if hit.size > 1:
                raise InputError(f"detections: label {lab} appears {hit.size} times in camera {det.camera_names[c]!r}")
            if hit.size:
                tr[c] = hit[0]
        if (tr >= 0).sum() >= 2:
            rows.append(tr)
        else:
            c = int(np.nonzero(tr >= 0)[0][0])
            rejected.append((c, int(tr[c]), REASON_LABEL))
    T = np.array(rows, dtype=int).reshape(-1, C)
    return Correspondence(T, (T >= 0).sum(axis=1), np.zeros(len(T)), np.zeros(len(T), dtype=bool), tuple(rejected))
