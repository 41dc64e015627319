"""Simulated marker detections for the digital twin, and the calibration-error model.

The simulated world uses the *true* rig; the tracker only ever sees an
*estimated* rig, :func:`perturb_rig` of the true one. Every magnitude below is
an assumption documented with its source in docs/tracking.md; none is tuned to
a result.

Model of one detection of a circular marker (centre ``c``, unit normal ``n``,
radius ``r``) by one camera:

* visible if in front of the camera, the whole image of the marker inside the
  image, the viewing angle ``acos(n · (o - c)/|o - c|)`` below a limit, and
  (optionally) the line of sight not blocked by a box (the sample body);
* the detected centre is the centre of the *ellipse* that the circle projects
  to, not the projection of ``c``: the perspective bias, computed exactly from
  the image conic (below), then distorted with the true lens;
* plus Gaussian noise with ``σ = σ_ref · sqrt(d_ref / d) · sqrt(s / s0)``: ``d``
  the apparent diameter in pixels (the edge is sampled along a perimeter ∝ d),
  ``s = sqrt(s0² + (b/4)²)`` the edge spread, ``b`` the defocus blur-circle
  diameter from thin-lens depth of field (``b/4`` is the σ of a uniform disc);
* plus occasional spurious blobs (reflections) near the sample's image.

Ellipse centre (exact): a point on the circle is ``X = M (a, b, 1)ᵀ`` with
``M = [r e1, r e2, c]`` (``e1, e2`` spanning the circle plane, camera frame),
``a² + b² = 1``, i.e. the conic ``C0 = diag(1, 1, -1)``. Its image is the conic
``C = M⁻ᵀ C0 M⁻¹`` (Hartley & Zisserman 2004, Result 2.13), whose
centre is the pole of the line at infinity, ``C⁻¹ (0, 0, 1)ᵀ = M C0⁻¹ Mᵀ (0, 0, 1)ᵀ
= r² (e1 e1_z + e2 e2_z) - c c_z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import apply, as_points, as_transform, invert, matrix_from_rotvec, rotation_between_vectors, transform_from
from ..utils import as_rng
from .detections import Detections
from .model import Intrinsics, _project_unchecked, _to_pixels, distort, rays_from_pixels
from .rig import Camera, CameraRig

__all__ = [
    "CalibrationError",
    "DetectionNoise",
    "SimulatedDetections",
    "blur_diameter_px",
    "ellipse_centres",
    "perturb_rig",
    "plate_markers",
    "simulate_detections",
    "simulate_marker_views",
]


# --------------------------------------------------------------------------- calibration error
@dataclass(frozen=True)
class CalibrationError:
    """One-sigma calibration uncertainty of a good photogrammetric calibration (docs/tracking.md).

    Attributes
    ----------
    focal_rel : float
        Relative σ of the focal length (same factor for fx and fy). 1.5e-4 = 0.015 %.
    principal_px : float
        σ of each principal-point coordinate, px.
    distortion_px : float
        σ of the residual radial distortion at the image corner, px (a k1 error).
    rotation_rad : float
        σ per axis of each camera's orientation error, rad.
    translation_m : float
        σ per axis of each camera's centre position error, m.
    compensate_boresight : bool
        Rotate each camera so that the ray to ``target_rig`` keeps its true pixel
        after the intrinsic perturbation. A bundle adjustment observes rays into
        the calibrated volume, so principal-point and orientation errors are
        strongly anti-correlated there; perturbing them independently would
        overstate the error (see docs/tracking.md). The independent extrinsic
        error is added afterwards.
    """

    focal_rel: float = 1.5e-4
    principal_px: float = 2.0
    distortion_px: float = 0.07
    rotation_rad: float = 10e-6
    translation_m: float = 10e-6
    compensate_boresight: bool = True

    def __post_init__(self):
        for k in ("focal_rel", "principal_px", "distortion_px", "rotation_rad", "translation_m"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"CalibrationError.{k}: must be a non-negative number, got {v}")

    @classmethod
    def none(cls) -> "CalibrationError":
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    def intrinsics_only(self) -> "CalibrationError":
        return CalibrationError(self.focal_rel, self.principal_px, self.distortion_px, 0.0, 0.0, self.compensate_boresight)

    def extrinsics_only(self) -> "CalibrationError":
        return CalibrationError(0.0, 0.0, 0.0, self.rotation_rad, self.translation_m, self.compensate_boresight)


def perturb_rig(rig: CameraRig, error: CalibrationError, *, rng=None, target_rig=(0.0, 0.0, 0.0)) -> CameraRig:
    """An *estimated* rig: the true ``rig`` with calibration errors drawn from ``error``.

    Parameters
    ----------
    rig : CameraRig
        True cameras.
    error : CalibrationError
    rng : Generator, int or None
    target_rig : (3,) float
        Rig-frame point (metres) at which the boresight compensation keeps the
        true image position (the workspace centre).
    """
    if not isinstance(error, CalibrationError):
        raise InputError(f"error: expected a CalibrationError, got {type(error).__name__}")
    rng = as_rng(rng)
    target = np.asarray(target_rig, dtype=np.float64)
    cams = [_perturb_camera(cam, rng.normal(size=N_CALIBRATION_DRAWS), error, target) for cam in rig]
    return CameraRig(cams, name=rig.name)


# Standard-normal draws per camera in :func:`perturb_rig`: focal, principal point (2), k1,
# orientation (3), centre (3). :mod:`finepose.camera.uncertainty` linearises the same map.
N_CALIBRATION_DRAWS = 10


def _perturb_camera(cam: Camera, z, error: CalibrationError, target) -> Camera:
    """Camera ``cam`` with the calibration error given by 10 standard-normal numbers ``z``."""
    z = np.asarray(z, dtype=np.float64)
    k = cam.intrinsics
    ef = error.focal_rel * z[0]
    dcx, dcy = error.principal_px * z[1], error.principal_px * z[2]
    # A k1 error that moves the image corner by `distortion_px` (one sigma).
    r_corner = np.hypot(max(k.cx + 0.5, k.width - 0.5 - k.cx) / k.fx, max(k.cy + 0.5, k.height - 0.5 - k.cy) / k.fy)
    dk1 = error.distortion_px * z[3] / (k.fx * r_corner**3)
    dist = np.array(k.dist)
    dist[0] += dk1
    k_est = Intrinsics(
        fx=k.fx * (1 + ef), fy=k.fy * (1 + ef), cx=k.cx + dcx, cy=k.cy + dcy,
        width=k.width, height=k.height, skew=k.skew, dist=tuple(dist),
    )
    T = cam.T_cam_rig.copy()
    if error.compensate_boresight:
        p = apply(T, target)
        if p[2] > 0:
            uv0 = _project_unchecked(k, p[None])
            d_est = rays_from_pixels(k_est, uv0)[0]
            Q = rotation_between_vectors(p / np.linalg.norm(p), d_est)
            T = transform_from(Q @ T[:3, :3], Q @ T[:3, 3])
    dR = matrix_from_rotvec(error.rotation_rad * z[4:7])
    centre = invert(T)[:3, 3] + error.translation_m * z[7:10]
    R = dR @ T[:3, :3]
    return Camera(cam.name, k_est, transform_from(R, -R @ centre), cam.optics)


# --------------------------------------------------------------------------- detection model
@dataclass(frozen=True)
class DetectionNoise:
    """Parameters of simulated detections (docs/tracking.md gives the sources).

    Attributes
    ----------
    sigma_ref_px : float
        Centre σ of an in-focus marker of ``diameter_ref_px`` (px).
    diameter_ref_px : float
        Reference apparent diameter, px.
    edge_spread_px : float
        σ of the in-focus edge spread ``s0`` (lens + pixel), px.
    max_view_angle_rad : float
        Markers seen more obliquely than this (angle between normal and line of sight) are not detected.
    margin_px : float
        The marker image must lie this far inside the image border, px.
    spurious_per_image : float
        Mean number (Poisson) of spurious blobs per image.
    spurious_spread : float
        Spurious blobs fall in the bounding box of the marker images grown by this fraction on each side.
    perspective_bias : bool
        Detect the ellipse centre (True, the physics) or the projected circle centre (False).
    defocus : bool
        Let the noise grow with the defocus blur (needs camera optics).
    noise : bool
        Add the random centre noise (False: exact centres, bias only).
    """

    sigma_ref_px: float = 0.05
    diameter_ref_px: float = 20.0
    edge_spread_px: float = 0.7
    max_view_angle_rad: float = np.deg2rad(70.0)
    margin_px: float = 2.0
    spurious_per_image: float = 1.0
    spurious_spread: float = 0.25
    perspective_bias: bool = True
    defocus: bool = True
    noise: bool = True


@dataclass(frozen=True)
class SimulatedDetections:
    """Simulated detections plus the truth behind them.

    Attributes
    ----------
    detections : Detections
        What a detector would report (unlabelled).
    marker : tuple of (n_c,) int
        True marker index of each detection, -1 for a spurious blob.
    true_uv : tuple of (n_c, 2) float
        Projection of the true marker centre (NaN for spurious blobs), px.
    bias_px : tuple of (n_c, 2) float
        Perspective bias (ellipse centre - projected centre) of each detection, px.
    visible : (C, N) bool
        Which camera detected which marker.
    blur_px : (C, N) float
        Defocus blur-circle diameter, px (0 where not visible).
    """

    detections: Detections
    marker: tuple
    true_uv: tuple
    bias_px: tuple
    visible: np.ndarray
    blur_px: np.ndarray


def ellipse_centres(P_cam, normals_cam, radii) -> tuple[np.ndarray, np.ndarray]:
    """Exact image-ellipse centres of circles, in undistorted normalised coordinates.

    Parameters
    ----------
    P_cam : (N, 3) float
        Circle centres in the camera frame, metres (Z > 0).
    normals_cam : (N, 3) float
        Unit normals of the circle planes, camera frame.
    radii : (N,) float
        Circle radii, metres.

    Returns
    -------
    centre : (N, 2) float
        Normalised coordinates of the ellipse centres.
    projected : (N, 2) float
        Normalised coordinates of the projected circle centres (``X/Z, Y/Z``).
    """
    c = as_points(P_cam, "P_cam")
    n = as_points(normals_cam, "normals_cam")
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    if n.shape != c.shape or r.shape != (c.shape[0],):
        raise ShapeError(f"P_cam, normals_cam and radii must be (N, 3), (N, 3), (N,); got {c.shape}, {n.shape}, {r.shape}")
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    # An orthonormal basis (e1, e2) of each circle plane.
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    h = (r**2)[:, None] * (e1 * e1[:, 2:3] + e2 * e2[:, 2:3]) - c * c[:, 2:3]  # pole of the line at infinity
    return h[:, :2] / h[:, 2:3], c[:, :2] / c[:, 2:3]


def blur_diameter_px(optics, distance_m) -> np.ndarray:
    """Thin-lens defocus blur-circle diameter in pixels at object distances ``distance_m`` (any shape).

    ``b = A f |d - d_f| / (d (d_f - f))`` with aperture ``A = f/N`` (e.g. Ray 2002,
    *Applied Photographic Optics*, ch. 8, depth of field).
    """
    d = np.asarray(distance_m, dtype=np.float64)
    f, N, df = optics.focal_length_m, optics.f_number, optics.focus_distance_m
    return (f / N) * f * np.abs(d - df) / (d * (df - f)) / optics.pixel_size_m


def segments_hit_boxes(P0, P1, T_box_rig, half) -> np.ndarray:
    """(N,) bool: segment P0->P1 (N, 3) crosses any of the boxes (B, 4, 4) / half extents (B, 3) (slab test)."""
    R, t = T_box_rig[:, :3, :3], T_box_rig[:, :3, 3]
    a = np.einsum("bij,nj->bni", R, P0) + t[:, None]
    b = np.einsum("bij,nj->bni", R, P1) + t[:, None]
    d = b - a
    h = half[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-h - a) * inv
        t2 = (h - a) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    tmin = np.max(np.minimum(t1, t2), axis=2)
    tmax = np.min(np.maximum(t1, t2), axis=2)
    return np.any((tmax >= np.maximum(tmin, 0.0)) & (tmin <= 1.0), axis=0)



def _segment_hits_box(P0, P1, T_box_rig, half) -> np.ndarray:
    """Which segments P0->P1 (N,3), rig frame, cross the box (slab test)."""
    return segments_hit_boxes(P0, P1, np.asarray(T_box_rig)[None], np.asarray(half)[None])


def simulate_detections(
    rig: CameraRig,
    P_rig,
    normals_rig,
    diameters,
    *,
    rng=None,
    noise: DetectionNoise = DetectionNoise(),
    occluders=(),
) -> SimulatedDetections:
    """Simulate what a marker detector reports in every camera of the *true* rig.

    Parameters
    ----------
    rig : CameraRig
        True cameras (with optics for the depth of field).
    P_rig : (N, 3) float
        Marker centres in the rig frame, metres.
    normals_rig : (N, 3) float
        Marker normals (pointing out of the surface), rig frame.
    diameters : (N,) float
        Marker diameters, metres.
    rng : Generator, int or None
    noise : DetectionNoise
    occluders : sequence of (T_rig_box (4, 4), half_extents (3,))
        Boxes (e.g. the sample body) that block lines of sight.

    Returns
    -------
    SimulatedDetections
    """
    rng = as_rng(rng)
    P = as_points(P_rig, "P_rig")
    Nrm = as_points(normals_rig, "normals_rig")
    D = np.asarray(diameters, dtype=np.float64).reshape(-1)
    if Nrm.shape != P.shape or D.shape != (P.shape[0],) or np.any(D <= 0):
        raise ShapeError(f"P_rig, normals_rig, diameters must be (N, 3), (N, 3), (N,) positive; got {P.shape}, {Nrm.shape}, {D.shape}")
    Nrm = Nrm / np.linalg.norm(Nrm, axis=1, keepdims=True)
    boxes = [(invert(as_transform(T, "occluder T_rig_box")), np.asarray(h, dtype=np.float64)) for T, h in occluders]
    C, N = len(rig), P.shape[0]
    visible = np.zeros((C, N), dtype=bool)
    blur = np.zeros((C, N))
    uvs, covs, dias, marks, trues, biases = [], [], [], [], [], []
    for ci, cam in enumerate(rig):
        k = cam.intrinsics
        R, t = cam.T_cam_rig[:3, :3], cam.T_cam_rig[:3, 3]
        Pc = P @ R.T + t
        nc = Nrm @ R.T
        o = cam.centre_rig
        los = o - P
        dist = np.linalg.norm(los, axis=1)
        cosv = np.einsum("ij,ij->i", Nrm, los) / dist
        front = Pc[:, 2] > 0
        vis = front & (cosv > np.cos(noise.max_view_angle_rad))
        d_px = np.where(front, D * k.fx / np.maximum(Pc[:, 2], 1e-9) * 0.5 * (1.0 + np.clip(cosv, 0, 1)), 0.0)
        uv_true = np.full((N, 2), np.nan)
        if np.any(front):
            uv_true[front] = _project_unchecked(k, Pc[front])
        m = noise.margin_px + 0.5 * d_px  # the whole marker image must be inside
        with np.errstate(invalid="ignore"):
            vis &= (
                (uv_true[:, 0] >= -0.5 + m) & (uv_true[:, 1] >= -0.5 + m)
                & (uv_true[:, 0] <= k.width - 0.5 - m) & (uv_true[:, 1] <= k.height - 0.5 - m)
            )
        for Tbr, half in boxes:
            if np.any(vis):
                idx = np.nonzero(vis)[0]
                start = P[idx] + 1e-5 * Nrm[idx]
                hit = _segment_hits_box(start, np.broadcast_to(o, start.shape), Tbr, half)
                vis[idx[hit]] = False
        visible[ci] = vis
        idx = np.nonzero(vis)[0]
        if noise.perspective_bias and idx.size:
            xe, _ = ellipse_centres(Pc[idx], nc[idx], 0.5 * D[idx])
            uv_det = _to_pixels(k, distort(k, xe))
        else:
            uv_det = uv_true[idx].copy()
        bias = uv_det - uv_true[idx]
        b = np.zeros(idx.size)
        if noise.defocus and cam.optics is not None and idx.size:
            b = blur_diameter_px(cam.optics, dist[idx])
        blur[ci, idx] = b
        s0 = noise.edge_spread_px
        spread = np.sqrt(s0**2 + (b / 4.0) ** 2)
        sig = noise.sigma_ref_px * np.sqrt(noise.diameter_ref_px / d_px[idx]) * np.sqrt(spread / s0)
        if noise.noise:
            uv_det = uv_det + rng.normal(size=uv_det.shape) * sig[:, None]
        # Spurious blobs near the sample's image.
        n_sp = int(rng.poisson(noise.spurious_per_image)) if noise.spurious_per_image > 0 else 0
        if idx.size:
            lo, hi = uv_true[idx].min(axis=0), uv_true[idx].max(axis=0)
            pad = noise.spurious_spread * np.maximum(hi - lo, 50.0)
            lo, hi = lo - pad, hi + pad
            dmin, dmax = d_px[idx].min(), d_px[idx].max()
        else:
            lo, hi = np.array([0.0, 0.0]), np.array([k.width - 1.0, k.height - 1.0])
            dmin, dmax = 5.0, 50.0
        lo = np.maximum(lo, noise.margin_px)
        hi = np.minimum(hi, [k.width - 1 - noise.margin_px, k.height - 1 - noise.margin_px])
        sp_uv = rng.uniform(lo, hi, size=(n_sp, 2))
        sp_d = np.exp(rng.uniform(np.log(dmin), np.log(dmax) + 1e-12, size=n_sp))
        sp_sig = noise.sigma_ref_px * np.sqrt(noise.diameter_ref_px / sp_d)
        order = rng.permutation(idx.size + n_sp)  # a detector reports blobs in no particular order
        uv_all = np.concatenate([uv_det, sp_uv])[order]
        sig_all = np.concatenate([sig, sp_sig])[order]
        uvs.append(uv_all)
        covs.append((sig_all**2)[:, None, None] * np.eye(2))
        dias.append(np.concatenate([d_px[idx], sp_d])[order])
        marks.append(np.concatenate([idx, -np.ones(n_sp, dtype=int)])[order])
        trues.append(np.concatenate([uv_true[idx], np.full((n_sp, 2), np.nan)])[order])
        biases.append(np.concatenate([bias, np.zeros((n_sp, 2))])[order])
    det = Detections.from_arrays(rig.names, uvs, cov=covs, diameter_px=dias)
    return SimulatedDetections(det, tuple(marks), tuple(trues), tuple(biases), visible, blur)


def plate_markers(
    n: int = 20,
    *,
    rng=None,
    size_m=(0.100, 0.075, 0.010),
    diameter_range_m=(0.5e-3, 4e-3),
    min_gap_m: float = 2e-3,
    edge_m: float = 3e-3,
):
    """An irregular layout of circular markers on the top face of a plate (the seed-000 sample).

    The sample frame has its origin at the plate centre, z along the top-face
    normal; markers lie on ``z = thickness / 2``. Diameters are log-uniform.
    This is a stand-in for ``finepose.sample`` layouts, for tests and examples.

    Returns
    -------
    P_sample : (n, 3) float, metres
    normals : (n, 3) float (all +z)
    diameters : (n,) float, metres
    """
    rng = as_rng(rng)
    L, W, H = size_m
    dlo, dhi = diameter_range_m
    P, D = [], []
    for _ in range(200 * n):
        if len(P) == n:
            break
        d = float(np.exp(rng.uniform(np.log(dlo), np.log(dhi))))
        half = np.array([L / 2 - edge_m - d / 2, W / 2 - edge_m - d / 2])
        p = rng.uniform(-half, half)
        if all(np.hypot(*(p - q)) > (d + e) / 2 + min_gap_m for q, e in zip(P, D)):
            P.append(p)
            D.append(d)
    if len(P) < n:
        raise InputError(f"plate_markers: could not place {n} markers on a {L*1e3:g}×{W*1e3:g} mm face")
    P = np.column_stack([np.array(P), np.full(n, H / 2)])
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    return P, normals, np.array(D)


def simulate_marker_views(rig, P_sample, normals_sample, diameters, poses, *, rng, noise=None) -> list:
    """Labelled calibration views of a marker set (:class:`~finepose.camera.calibrate.MarkerView`,
    the input of :func:`~finepose.camera.calibrate.refine_rig_with_markers`): per pose ``T_rig_sample``
    of ``poses``, :func:`simulate_detections` of the markers (sample frame ``P_sample``, ``normals_sample``,
    ``diameters``) and, per camera, the true labels of the detections that have one (spurious ones
    dropped), their pixel centres and σ (the detections' own, x axis). ``noise``: the
    :class:`DetectionNoise` (default: the default model without spurious detections)."""
    from .calibrate import MarkerView

    noise = DetectionNoise(spurious_per_image=0.0) if noise is None else noise
    P, N = np.asarray(P_sample, float), np.asarray(normals_sample, float)
    views = []
    for T in poses:
        T = np.asarray(T, float)
        sd = simulate_detections(rig, apply(T, P), N @ T[:3, :3].T, diameters, rng=rng, noise=noise)
        cams = []
        for c in range(len(rig)):
            ok = sd.marker[c] >= 0
            cams.append((sd.marker[c][ok], sd.detections.uv[c][ok], np.sqrt(sd.detections.cov[c][ok, 0, 0])))
        views.append(MarkerView(T, tuple(cams)))
    return views
