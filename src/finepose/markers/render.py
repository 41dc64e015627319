"""Synthetic grey-scale camera images of CCC markers on a metal sample (and of calibration boards).

Image formation, in the order it is applied (docs/images.md gives the sources):

1. **Scene radiance** in expected photo-electrons per pixel, ``μ_e``: a matt metal
   background whose reflectance is multi-octave value noise (generated at
   1/8 resolution and upsampled, so a 20 MP frame costs one resize), specular
   highlights (anisotropic Gaussian and flat-topped spots, some saturating),
   and the markers. Illumination is uniform: a perfect white diffuser gives
   ``SceneModel.white_level × full well``.
2. **Markers** (concentric contrasting circles): a bright disk of diameter ``D``
   (the circle whose centre is measured) inside a dark ring of outer diameter
   ``ring_ratio × D``, both on the marker plane. Only a window around each marker
   is rendered, at ``supersample²`` sub-pixels: every sub-pixel's ray is
   intersected with the marker plane (the ray comes from the exact inverse lens
   model, evaluated on a coarse node grid and interpolated bilinearly, which is
   exact for the pinhole part), the plane radius is compared with the two circle
   radii with an analytic linear-edge coverage, and the scene of the window (the
   metal around the marker, the ring, the disk) is blurred with the PSF and
   box-integrated to pixels (100 % fill factor): the marker hides the metal, and the
   metal around it, at the marker's depth, is blurred as much as the marker.
3. **PSF**: a uniform disk of the thin-lens defocus blur-circle diameter
   (:func:`finepose.camera.simulate.blur_diameter_px`, the same optics as the
   point-level twin) convolved with a Gaussian approximation of the Airy
   pattern, ``σ = 0.42 λ N`` (Zhang, Zerubia & Olivo-Marin 2007, Applied Optics
   46(10), Table 1, with NA = 1/(2N)).
4. **Sensor** (EMVA 1288 Release 3.1 linear model, section 2): photon shot noise
   ``σ_e² = μ_e`` (Gaussian approximation of the Poisson law, the darkest
   marker pixel holds several hundred electrons), temporal dark (read) noise
   ``σ_d``, saturation at the full-well capacity, system gain
   ``K = (2^bits - 1 - offset) / full_well`` DN/e-, dark offset, and
   quantisation to ``bit_depth`` bits stored as uint16 (or uint8, the top 8 bits).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera.calibrate import CharucoBoardSpec
from ..camera.model import Intrinsics, project, project_normalized, unproject
from ..camera.rig import Camera, Optics
from ..camera.simulate import blur_diameter_px, ellipse_centres
from ..errors import InputError, ShapeError
from ..geometry import as_points, as_transform
from ..utils import as_rng

__all__ = [
    "CCCMarker",
    "MarkerTruth",
    "RenderedFrame",
    "SceneModel",
    "SensorModel",
    "background_frame",
    "expose",
    "psf_kernel",
    "render_frame",
    "render_markers",
    "render_windows",
    "RenderedBoard",
    "render_board",
]

AIRY_SIGMA_PER_LAMBDA_N = 0.42  # Gaussian fit to the Airy disk: σ = 0.42 λ N (Zhang et al. 2007)


# --------------------------------------------------------------------------- models
@dataclass(frozen=True)
class SensorModel:
    """EMVA 1288 linear camera model of a 20 MP 1" CMOS sensor (Sony IMX183 class; docs/images.md).

    Attributes
    ----------
    full_well_e : float
        Saturation capacity, electrons (IMX183: about 15 000 e-).
    read_noise_e : float
        Temporal dark noise σ_d, electrons (IMX183: about 2-3 e-).
    bit_depth : int
        ADC resolution, bits (12).
    dark_offset_dn : float
        Mean dark signal μ_y.dark, DN.
    quantum_efficiency : float
        η at the illumination wavelength (only converts electrons to photons in reports).
    """

    full_well_e: float = 15000.0
    read_noise_e: float = 2.5
    bit_depth: int = 12
    dark_offset_dn: float = 16.0
    quantum_efficiency: float = 0.8

    def __post_init__(self):
        if not (self.full_well_e > 0 and self.read_noise_e >= 0 and 1 <= self.bit_depth <= 16):
            raise InputError("SensorModel: full_well_e > 0, read_noise_e >= 0 and 1 <= bit_depth <= 16 are required")
        if not (0 <= self.dark_offset_dn < 2**self.bit_depth - 1):
            raise InputError("SensorModel.dark_offset_dn must lie inside the ADC range")

    @property
    def gain_dn_per_e(self) -> float:
        """System gain K in DN per electron (full well maps to the top of the ADC range)."""
        return (2**self.bit_depth - 1 - self.dark_offset_dn) / self.full_well_e

    @property
    def max_dn(self) -> int:
        return 2**self.bit_depth - 1


@dataclass(frozen=True)
class SceneModel:
    """Illumination, background and highlights of a rendered frame.

    Attributes
    ----------
    white_level : float
        Expected signal of a perfect white diffuser as a fraction of full well
        (the exposure; the marker dot, reflectance 0.85, then sits at ~64 %).
    background_reflectance : float
        Mean reflectance of the (matt-sprayed) metal.
    texture_contrast : float
        Relative standard deviation of the background reflectance.
    texture_scales_px : tuple of float
        Correlation lengths of the value-noise octaves, pixels.
    highlights : float
        Mean number (Poisson) of specular highlights per frame.
    highlight_size_px : (float, float)
        Range of highlight σ (or flat-top radius), pixels, log-uniform.
    highlight_peak : (float, float)
        Range of highlight peak signal in units of ``white_level`` (above 1.33 saturates).
    wavelength_m : float
        Illumination wavelength for the diffraction PSF.
    """

    white_level: float = 0.75
    background_reflectance: float = 0.35
    texture_contrast: float = 0.12
    texture_scales_px: tuple = (400.0, 100.0, 25.0)
    highlights: float = 25.0
    highlight_size_px: tuple = (3.0, 40.0)
    highlight_peak: tuple = (0.3, 3.0)
    wavelength_m: float = 550e-9


@dataclass(frozen=True)
class CCCMarker:
    """A concentric-contrasting-circle marker: bright disk inside a dark ring.

    Attributes
    ----------
    ring_ratio : float
        Outer diameter of the dark ring / diameter of the bright disk.
    dot_reflectance, ring_reflectance : float
        Diffuse reflectances of the disk and the ring.
    """

    ring_ratio: float = 2.0
    dot_reflectance: float = 0.85
    ring_reflectance: float = 0.04

    def __post_init__(self):
        if not self.ring_ratio > 1.05:
            raise InputError(f"CCCMarker.ring_ratio must exceed 1.05, got {self.ring_ratio}")


@dataclass(frozen=True)
class MarkerTruth:
    """What the renderer knows about each marker of a frame (arrays of length N).

    Attributes
    ----------
    uv : (N, 2) float
        Exact projection of the circle centre (true lens), px.
    ellipse_uv : (N, 2) float
        Centre of the image ellipse of the bright disk (perspective-biased), px.
    diameter_px : (N,) float
        Apparent diameter of the bright disk (geometric mean of the ellipse axes), px.
    blur_px : (N,) float
        Defocus blur-circle diameter, px.
    inside : (N,) bool
        The whole marker (ring and blur) lies inside the frame.
    rendered : (N,) bool
        Any part of the marker was drawn.
    """

    uv: np.ndarray
    ellipse_uv: np.ndarray
    diameter_px: np.ndarray
    blur_px: np.ndarray
    inside: np.ndarray
    rendered: np.ndarray


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered image and its truth.

    Attributes
    ----------
    image : (H, W) uint16 or uint8
        Digital numbers.
    truth : MarkerTruth
    signal_e : (H, W) float32 or None
        The noise-free expected signal in electrons (only if asked for).
    """

    image: np.ndarray
    truth: MarkerTruth
    signal_e: np.ndarray | None = None


# --------------------------------------------------------------------------- helpers
def _camera_parts(camera, optics):
    if isinstance(camera, Camera):
        return camera.intrinsics, optics if optics is not None else camera.optics
    if isinstance(camera, Intrinsics):
        return camera, optics
    raise InputError(f"camera: expected a finepose Camera or Intrinsics, got {type(camera).__name__}")


def _interp_matrix(nodes: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left node index and weight for linear interpolation of equispaced ``nodes`` at ``x``."""
    step = nodes[1] - nodes[0]
    s = (x - nodes[0]) / step
    i = np.clip(np.floor(s).astype(int), 0, nodes.size - 2)
    return i, s - i


def normalised_grid(intr: Intrinsics, us: np.ndarray, vs: np.ndarray, *, node_step_px: float = 8.0):
    """Undistorted normalised coordinates of the pixel grid ``us × vs``.

    The inverse lens model is solved exactly on nodes every ``node_step_px``
    and interpolated bilinearly (exact for the pinhole part; the distortion
    residual is smooth, its error is < 1e-5 px at 8 px spacing for the presets).

    Parameters
    ----------
    us : (w,) float
        Increasing column coordinates, px.
    vs : (h,) float
        Increasing row coordinates, px.

    Returns
    -------
    x, y : (h, w) float64
    """
    us = np.asarray(us, dtype=np.float64)
    vs = np.asarray(vs, dtype=np.float64)
    nu = max(2, int(np.ceil((us[-1] - us[0]) / node_step_px)) + 1)
    nv = max(2, int(np.ceil((vs[-1] - vs[0]) / node_step_px)) + 1)
    nodes_u = np.linspace(us[0], us[-1] if us[-1] > us[0] else us[0] + 1, nu)
    nodes_v = np.linspace(vs[0], vs[-1] if vs[-1] > vs[0] else vs[0] + 1, nv)
    if not any(intr.dist):
        x = (us[None, :] - intr.cx - intr.skew * ((vs[:, None] - intr.cy) / intr.fy)) / intr.fx
        y = np.broadcast_to((vs[:, None] - intr.cy) / intr.fy, x.shape)
        return x, np.array(y)
    UU, VV = np.meshgrid(nodes_u, nodes_v)
    xy = unproject(intr, np.stack([UU, VV], -1))  # (nv, nu, 2)
    iu, wu = _interp_matrix(nodes_u, us)
    iv, wv = _interp_matrix(nodes_v, vs)
    out = []
    for k in range(2):
        G = xy[..., k]
        Gu = G[:, iu] * (1 - wu) + G[:, iu + 1] * wu  # (nv, w)
        out.append(Gu[iv] * (1 - wv)[:, None] + Gu[iv + 1] * wv[:, None])
    return out[0], out[1]


def psf_kernel(blur_px: float, sigma_px: float, *, supersample: int = 1) -> np.ndarray:
    """Normalised PSF kernel: uniform disk of diameter ``blur_px`` convolved with a Gaussian of σ ``sigma_px``.

    Sampled on a grid of ``1/supersample`` px; the disk edge is antialiased by
    its exact area on 4×4 sub-samples of each kernel cell.

    Returns
    -------
    (k, k) float32, sums to 1, k odd.
    """
    ss = int(supersample)
    R = 0.5 * blur_px * ss
    sg = sigma_px * ss
    half = int(np.ceil(R + 4.0 * sg)) + 1
    t = np.arange(-half, half + 1, dtype=np.float64)
    if R > 0.5:
        o = (np.arange(4) + 0.5) / 4 - 0.5
        X = t[:, None, None, None] + o[None, None, :, None]
        Y = t[None, :, None, None] + o[None, None, None, :]
        disk = ((X**2 + Y**2) <= R * R).mean(axis=(2, 3))
    else:
        disk = np.zeros((t.size, t.size))
        disk[half, half] = 1.0
    if sg > 1e-3:
        g = np.exp(-0.5 * (t / sg) ** 2)
        g /= g.sum()
        disk = cv2.sepFilter2D(disk.astype(np.float64), -1, g, g, borderType=cv2.BORDER_CONSTANT)
    k = disk / disk.sum()
    nz = np.nonzero(k.max(axis=0) > 1e-7 * k.max())[0]
    lo = min(nz[0], t.size - 1 - nz[-1])
    k = k[lo : t.size - lo, lo : t.size - lo]
    return (k / k.sum()).astype(np.float32)


def _diffraction_sigma_px(optics: Optics | None, scene: SceneModel) -> float:
    if optics is None:
        return 0.5
    return AIRY_SIGMA_PER_LAMBDA_N * scene.wavelength_m * optics.f_number / optics.pixel_size_m


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


# --------------------------------------------------------------------------- background
def background_frame(width: int, height: int, *, scene: SceneModel = SceneModel(), sensor: SensorModel = SensorModel(),
                     rng=None, avoid=None) -> np.ndarray:
    """Expected signal (electrons) of the textured metal background with specular highlights.

    Parameters
    ----------
    avoid : ((n, 2) float, (n,) float), optional
        Circles (centre px, radius px) that highlights must not touch (the markers,
        so that the benchmark's truth is not corrupted by a reflection on a marker).

    Returns
    -------
    (height, width) float32
    """
    rng = as_rng(rng)
    W, H = int(width), int(height)
    white = scene.white_level * sensor.full_well_e
    # Value-noise octaves generated at 1/8 resolution, summed, upsampled once.
    f = 8
    w8, h8 = max(2, -(-W // f)), max(2, -(-H // f))
    acc = np.zeros((h8, w8), np.float32)
    for s in scene.texture_scales_px:
        nw, nh = max(2, int(np.ceil(W / s)) + 1), max(2, int(np.ceil(H / s)) + 1)
        g = rng.standard_normal((nh, nw)).astype(np.float32)
        acc += cv2.resize(g, (w8, h8), interpolation=cv2.INTER_CUBIC)
    acc *= scene.texture_contrast / max(float(acc.std()), 1e-6)
    refl = cv2.resize(acc, (W, H), interpolation=cv2.INTER_LINEAR)
    refl += 1.0
    refl *= scene.background_reflectance * white
    np.maximum(refl, 0.0, out=refl)
    _add_highlights(refl, scene=scene, white=white, rng=rng, avoid=avoid)
    return refl


def _add_highlights(frame: np.ndarray, *, scene: SceneModel, white: float, rng, avoid=None) -> None:
    H, W = frame.shape
    n = int(rng.poisson(scene.highlights)) if scene.highlights > 0 else 0
    lo, hi = np.log(scene.highlight_size_px[0]), np.log(scene.highlight_size_px[1])
    for _ in range(n):
        s = float(np.exp(rng.uniform(lo, hi)))
        elong = float(rng.uniform(1.0, 4.0)) if rng.random() < 0.6 else 1.0
        th = float(rng.uniform(0, np.pi))
        peak = float(rng.uniform(*scene.highlight_peak)) * white
        flat = rng.random() < 0.4  # flat-topped (saturating disk-like) or Gaussian
        a, b = s * elong, s
        for _try in range(20):
            u, v = rng.uniform(0, W - 1), rng.uniform(0, H - 1)
            if avoid is None or not np.any(np.hypot(avoid[0][:, 0] - u, avoid[0][:, 1] - v) < avoid[1] + 3.5 * a):
                break
        else:
            continue
        half = int(np.ceil(3.5 * a)) + 2
        x0, x1 = max(0, int(u) - half), min(W, int(u) + half + 1)
        y0, y1 = max(0, int(v) - half), min(H, int(v) + half + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        X, Y = np.meshgrid(np.arange(x0, x1) - u, np.arange(y0, y1) - v)
        p = (np.cos(th) * X + np.sin(th) * Y) / a
        q = (-np.sin(th) * X + np.cos(th) * Y) / b
        r2 = p * p + q * q
        prof = np.exp(-0.5 * r2**3) if flat else np.exp(-0.5 * r2)
        frame[y0:y1, x0:x1] += (peak * prof).astype(np.float32)


# --------------------------------------------------------------------------- markers
def render_markers(frame_e: np.ndarray, camera, P_cam, normals_cam, diameters, *, optics: Optics | None = None,
                   marker: CCCMarker = CCCMarker(), scene: SceneModel = SceneModel(),
                   sensor: SensorModel = SensorModel(), supersample: int = 4) -> MarkerTruth:
    """Draw CCC markers into an expected-signal frame (electrons), in place, window by window.

    Parameters
    ----------
    frame_e : (H, W) float32
        Expected signal in electrons, modified in place (e.g. from :func:`background_frame`).
    camera : Camera or Intrinsics
        The *true* camera; a :class:`~finepose.camera.Camera` brings its optics.
    P_cam : (N, 3) float
        Marker centres in the camera frame, metres.
    normals_cam : (N, 3) float
        Marker normals (out of the surface) in the camera frame; markers facing
        away from the camera are not drawn.
    diameters : (N,) float
        Diameters of the bright disks, metres (the ring is ``marker.ring_ratio`` times larger).
    optics : Optics, optional
        Overrides the camera's optics; without optics there is no defocus and the
        diffraction σ is 0.5 px.
    supersample : int
        Sub-pixels per pixel along each axis.

    Returns
    -------
    MarkerTruth
    """
    intr, optics = _camera_parts(camera, optics)
    P = as_points(P_cam, "P_cam")
    Nrm = as_points(normals_cam, "normals_cam")
    D = np.asarray(diameters, dtype=np.float64).reshape(-1)
    if Nrm.shape != P.shape or D.shape != (P.shape[0],) or np.any(D <= 0):
        raise ShapeError(f"P_cam, normals_cam, diameters must be (N, 3), (N, 3), (N,) positive; got {P.shape}, {Nrm.shape}, {D.shape}")
    if frame_e.shape != (intr.height, intr.width):
        raise ShapeError(f"frame_e: expected shape {(intr.height, intr.width)} of the camera, got {frame_e.shape}")
    if np.any(P[:, 2] <= 0):
        raise InputError("render_markers: every marker must be in front of the camera (Z > 0)")
    Nrm = Nrm / np.linalg.norm(Nrm, axis=1, keepdims=True)
    n = P.shape[0]
    ss = int(supersample)
    white = scene.white_level * sensor.full_well_e
    L_dot, L_ring = marker.dot_reflectance * white, marker.ring_reflectance * white
    sig_d = _diffraction_sigma_px(optics, scene)
    H, W = frame_e.shape
    uv_true = project(intr, P)
    xe, _ = ellipse_centres(P, Nrm, 0.5 * D)
    uv_ell = project_normalized(intr, xe)
    blur = blur_diameter_px(optics, np.linalg.norm(P, axis=1)) if optics is not None else np.zeros(n)
    diam = np.zeros(n)
    inside = np.zeros(n, bool)
    rendered = np.zeros(n, bool)
    kernels = {}
    for i in range(n):
        c, nn, r1 = P[i], Nrm[i], 0.5 * D[i]
        if nn @ c >= 0:  # facing away
            continue
        r2 = marker.ring_ratio * r1
        e1, e2 = _plane_basis(nn)
        t = np.linspace(0, 2 * np.pi, 73)[:-1]
        ring = c + r2 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
        if np.any(ring[:, 2] <= 0):
            continue
        uv_ring = project(intr, ring)
        dot_uv = project(intr, c + r1 * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2))
        area = 0.5 * abs(np.sum(dot_uv[:, 0] * np.roll(dot_uv[:, 1], -1) - np.roll(dot_uv[:, 0], -1) * dot_uv[:, 1]))
        diam[i] = 2.0 * np.sqrt(area / np.pi)
        key = round(float(blur[i]), 2)
        if key not in kernels:
            kernels[key] = psf_kernel(blur[i], sig_d, supersample=ss)
        K = kernels[key]
        pad = K.shape[0] // (2 * ss) + 2
        u_lo, v_lo = uv_ring.min(axis=0) - pad
        u_hi, v_hi = uv_ring.max(axis=0) + pad
        inside[i] = u_lo >= -0.5 and v_lo >= -0.5 and u_hi <= W - 0.5 and v_hi <= H - 0.5
        x0, y0 = int(np.floor(u_lo)), int(np.floor(v_lo))
        x1, y1 = int(np.ceil(u_hi)) + 1, int(np.ceil(v_hi)) + 1
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if cx1 <= cx0 or cy1 <= cy0:
            continue
        if (x1 - x0) * (y1 - y0) * ss * ss > 6e7:
            raise InputError(f"render_markers: marker {i} is {x1 - x0}×{y1 - y0} px in the image; too large to render")
        w, h = x1 - x0, y1 - y0
        us = x0 - 0.5 + (np.arange(w * ss) + 0.5) / ss
        vs = y0 - 0.5 + (np.arange(h * ss) + 0.5) / ss
        gx, gy = normalised_grid(intr, us, vs, node_step_px=4.0)
        den = nn[0] * gx + nn[1] * gy + nn[2]
        tt = (nn @ c) / den
        dX, dY, dZ = tt * gx - c[0], tt * gy - c[1], tt - c[2]
        a = e1[0] * dX + e1[1] * dY + e1[2] * dZ
        b = e2[0] * dX + e2[1] * dY + e2[2] * dZ
        rho = np.hypot(a, b)
        gr_v, gr_u = np.gradient(rho)
        grad = np.maximum(np.hypot(gr_u, gr_v), 1e-30)  # metres per sub-pixel
        m_in = np.clip(0.5 - (rho - r1) / grad, 0.0, 1.0)
        m_out = np.clip(0.5 - (rho - r2) / grad, 0.0, 1.0)
        # The image is the blurred scene, PSF ∗ scene, scene = metal outside the ring, ring, disk: the marker
        # hides the metal, and the metal around it lies at its depth, so its texture is blurred too. (A sharp
        # background minus PSF ∗ (bg - marker) would leave bg - PSF ∗ bg inside the marker: texture seen through
        # it, 1-2 DN at 40 px with a 5 px blur, which moved centres by ~0.001 px.) The background is taken at
        # sub-pixels (bilinear from pixels) over the window plus the PSF's reach, so the window's edge sees its
        # real neighbours; beyond the window the metal stays as it was.
        e = K.shape[0] // (2 * ss) + 1
        X0, Y0, X1, Y1 = x0 - e, y0 - e, x1 + e, y1 + e
        bx0, by0, bx1, by1 = max(X0, 0), max(Y0, 0), min(X1, W), min(Y1, H)
        sub = frame_e[by0:by1, bx0:bx1]
        bg = cv2.resize(sub, ((bx1 - bx0) * ss, (by1 - by0) * ss), interpolation=cv2.INTER_LINEAR).astype(np.float64)
        scene_sub = np.full(((Y1 - Y0) * ss, (X1 - X0) * ss), float(np.mean(sub)))
        oy, ox = (by0 - Y0) * ss, (bx0 - X0) * ss
        scene_sub[oy : oy + bg.shape[0], ox : ox + bg.shape[1]] = bg
        core = scene_sub[e * ss : (e + h) * ss, e * ss : (e + w) * ss]  # the window's sub-pixels (a view)
        core -= (core - L_ring) * m_out - (L_dot - L_ring) * m_in
        img_sub = cv2.filter2D(scene_sub.astype(np.float32), -1, K, borderType=cv2.BORDER_REPLICATE)
        img_px = img_sub.reshape(Y1 - Y0, ss, X1 - X0, ss).mean(axis=(1, 3))[e : e + h, e : e + w]
        frame_e[cy0:cy1, cx0:cx1] = img_px[cy0 - y0 : cy1 - y0, cx0 - x0 : cx1 - x0]
        rendered[i] = True
    return MarkerTruth(uv_true, uv_ell, diam, blur, inside, rendered)


# --------------------------------------------------------------------------- sensor
def expose(signal_e: np.ndarray, *, sensor: SensorModel = SensorModel(), rng=None, noise: bool = True,
           dtype=np.uint16) -> np.ndarray:
    """Digital image from the expected signal (EMVA 1288 linear model, Release 3.1 Eq. (1)-(6)).

    ``y = K (μ_e + n) + μ_y.dark`` with ``n ~ N(0, μ_e + σ_d²)`` (shot noise plus
    read noise), the electrons clipped at the full well, rounded and clipped to
    the ADC range (quantisation noise σ_q² = 1/12 DN² follows).

    Parameters
    ----------
    signal_e : (H, W) float
        Expected photo-electrons per pixel.
    noise : bool
        False: the noise-free quantised image.
    dtype : numpy.uint16 or numpy.uint8
        uint16 stores the ``bit_depth``-bit numbers; uint8 keeps their top 8 bits.

    Returns
    -------
    (H, W) ``dtype``
    """
    rng = as_rng(rng)
    e = np.ascontiguousarray(signal_e, dtype=np.float32)
    if np.dtype(dtype) not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise InputError(f"expose: dtype must be uint16 or uint8, got {np.dtype(dtype)}")
    e = cv2.max(e, 0.0)
    if noise:
        s = cv2.add(e, float(sensor.read_noise_e**2))
        cv2.sqrt(s, s)
        n = rng.standard_normal(e.shape, dtype=np.float32)
        cv2.multiply(n, s, s)
        cv2.add(s, e, s)
        e = s
    cv2.min(e, float(sensor.full_well_e), e)
    cv2.max(e, 0.0, e)
    # y = K e + offset, rounded and saturated (saturate_cast rounds to nearest).
    y = cv2.addWeighted(e, sensor.gain_dn_per_e, e, 0.0, sensor.dark_offset_dn, dtype=cv2.CV_16U)
    cv2.min(y, sensor.max_dn, y)
    if np.dtype(dtype) == np.uint8:
        return (y >> max(sensor.bit_depth - 8, 0)).astype(np.uint8)
    return y


def render_frame(camera, P_cam, normals_cam, diameters, *, rng=None, optics: Optics | None = None,
                 marker: CCCMarker = CCCMarker(), scene: SceneModel = SceneModel(),
                 sensor: SensorModel = SensorModel(), noise: bool = True, supersample: int = 4,
                 dtype=np.uint16, keep_signal: bool = False) -> RenderedFrame:
    """Render a full camera frame of CCC markers on a textured metal background.

    Parameters
    ----------
    camera : Camera or Intrinsics
        The *true* camera (a Camera brings its optics for the depth of field).
    P_cam, normals_cam : (N, 3) float
        Marker centres (m) and normals in the camera frame.
    diameters : (N,) float
        Bright-disk diameters, metres.
    rng : Generator, int or None
    noise : bool
        Sensor noise on (False: expected signal, quantised).

    Returns
    -------
    RenderedFrame
    """
    rng = as_rng(rng)
    intr, optics = _camera_parts(camera, optics)
    P = as_points(P_cam, "P_cam")
    D = np.asarray(diameters, dtype=np.float64).reshape(-1)
    avoid = None
    if P.shape[0] and np.all(P[:, 2] > 0) and D.shape == (P.shape[0],):
        r_px = 0.5 * marker.ring_ratio * D * intr.fx / P[:, 2] * 1.2 + 10.0
        if optics is not None:
            r_px = r_px + blur_diameter_px(optics, np.linalg.norm(P, axis=1))
        avoid = (project(intr, P), r_px)
    sig = background_frame(intr.width, intr.height, scene=scene, sensor=sensor, rng=rng, avoid=avoid)
    truth = render_markers(sig, intr, P_cam, normals_cam, diameters, optics=optics, marker=marker, scene=scene,
                           sensor=sensor, supersample=supersample)
    img = expose(sig, sensor=sensor, rng=rng, noise=noise, dtype=dtype)
    return RenderedFrame(img, truth, sig if keep_signal else None)


def render_windows(camera, P_cam, normals_cam, diameters, windows, *, rng=None, optics: Optics | None = None,
                   marker: CCCMarker = CCCMarker(), scene: SceneModel = SceneModel(),
                   sensor: SensorModel = SensorModel(), noise: bool = True, supersample: int = 4,
                   dtype=np.uint16) -> RenderedFrame:
    """Render only rectangular windows of a frame (the servo loop's tracking mode); the rest is 0.

    Each window gets its own textured background (same statistics as :func:`background_frame`,
    highlights kept off the markers) and the markers inside it, then the sensor model. A detector
    in tracking mode (:func:`finepose.markers.track_markers`) looks only inside these windows, so
    the result is what it would see in a full frame, for a fraction of the cost.

    Parameters
    ----------
    windows : (k, 4) int
        ``(x0, y0, x1, y1)`` pixel bounds (x1, y1 exclusive); clipped to the image.
    Other parameters as :func:`render_frame`.
    """
    rng = as_rng(rng)
    intr, optics = _camera_parts(camera, optics)
    H, W = intr.height, intr.width
    P = as_points(P_cam, "P_cam")
    D = np.asarray(diameters, dtype=np.float64).reshape(-1)
    win = np.asarray(windows, dtype=np.int64).reshape(-1, 4)
    win[:, [0, 2]] = np.clip(win[:, [0, 2]], 0, W)
    win[:, [1, 3]] = np.clip(win[:, [1, 3]], 0, H)
    win = win[(win[:, 2] > win[:, 0]) & (win[:, 3] > win[:, 1])]
    avoid = None
    if P.shape[0] and np.all(P[:, 2] > 0) and D.shape == (P.shape[0],):
        r_px = 0.5 * marker.ring_ratio * D * intr.fx / P[:, 2] * 1.2 + 10.0
        if optics is not None:
            r_px = r_px + blur_diameter_px(optics, np.linalg.norm(P, axis=1))
        avoid = (project(intr, P), r_px)
    sig = np.zeros((H, W), np.float32)
    for x0, y0, x1, y1 in win:
        local = None if avoid is None else (avoid[0] - [x0, y0], avoid[1])
        # the frame's expected number of highlights, shared out by area
        sc = replace(scene, highlights=scene.highlights * (x1 - x0) * (y1 - y0) / (W * H))
        sig[y0:y1, x0:x1] = background_frame(x1 - x0, y1 - y0, scene=sc, sensor=sensor, rng=rng, avoid=local)
    front = P[:, 2] > 0
    truth = render_markers(sig, intr, P[front], as_points(normals_cam, "normals_cam")[front], D[front],
                           optics=optics, marker=marker, scene=scene, sensor=sensor, supersample=supersample)
    img = np.zeros((H, W), dtype=dtype)
    for x0, y0, x1, y1 in win:
        img[y0:y1, x0:x1] = expose(sig[y0:y1, x0:x1], sensor=sensor, rng=rng, noise=noise, dtype=dtype)
    return RenderedFrame(img, truth, None)


# --------------------------------------------------------------------------- calibration boards
@dataclass(frozen=True)
class RenderedBoard:
    """A rendered board image: ``image`` (H, W) uint16, true corner pixels ``corners_uv`` (N, 2), ``visible`` (N,) bool."""

    image: np.ndarray
    corners_uv: np.ndarray
    visible: np.ndarray


def render_board(camera, T_cam_board, board: CharucoBoardSpec, *, rng=None, optics: Optics | None = None,
                 sensor=None, noise: bool = True, white_level: float = 0.75, surround_reflectance: float = 0.3,
                 texels_per_px: float = 2.0) -> RenderedBoard:
    """Render a ChArUco board seen by a camera.

    The board image (``generateImage``) is the texture; every pixel centre's
    ray (exact inverse lens model on a node grid, :func:`finepose.markers.render.normalised_grid`)
    is intersected with the board plane and the texture, pre-blurred by a box
    of one image pixel (pixel integration), is sampled bilinearly. The frame is
    then blurred with the PSF at the board centre's distance (defocus disk and
    diffraction, as the markers) and exposed with the EMVA 1288 model.

    Parameters
    ----------
    camera : Camera or Intrinsics
        The *true* camera.
    T_cam_board : (4, 4) float
        Board pose, metres. The printed side faces the camera when the board's z
        axis points away from it (OpenCV's convention; ``R ≈ I`` fronto-parallel).
    board : CharucoBoardSpec
    rng : Generator, int or None
    sensor : SensorModel, optional
    noise : bool
    white_level : float
        Signal of the white squares' paper (reflectance 1) as a fraction of full well.

    Returns
    -------
    RenderedBoard
    """

    rng = as_rng(rng)
    if isinstance(camera, Camera):
        intr, optics = camera.intrinsics, optics if optics is not None else camera.optics
    elif isinstance(camera, Intrinsics):
        intr = camera
    else:
        raise InputError(f"camera: expected a Camera or Intrinsics, got {type(camera).__name__}")
    sensor = sensor if sensor is not None else SensorModel()
    T = as_transform(T_cam_board, "T_cam_board")
    W, H = intr.width, intr.height
    full = white_level * sensor.full_well_e
    obj = board.corners_board
    Pc = obj @ T[:3, :3].T + T[:3, 3]
    if np.any(Pc[:, 2] <= 0):
        raise InputError("render_board: the board must be in front of the camera")
    uv = project(intr, Pc)
    # Board outline in the image -> region to render.
    bw, bh = board.size_m
    outline = np.array([[x, y, 0.0] for x in np.linspace(0, bw, 9) for y in np.linspace(0, bh, 9)])
    Po = outline @ T[:3, :3].T + T[:3, 3]
    sig = np.full((H, W), surround_reflectance * full, np.float32)
    if np.all(Po[:, 2] > 0):
        uo = project(intr, Po)
        x0, y0 = np.clip(np.floor(uo.min(axis=0)).astype(int) - 2, 0, [W, H])
        x1, y1 = np.clip(np.ceil(uo.max(axis=0)).astype(int) + 3, 0, [W, H])
        if x1 > x0 and y1 > y0:
            # Texture resolution: texels_per_px texels per image pixel at the finest sampling.
            px_per_m = float(np.max(np.linalg.norm(np.diff(uo.reshape(9, 9, 2), axis=0), axis=-1))) / (bw / 8)
            pps = int(np.clip(np.ceil(texels_per_px * px_per_m * board.square_length_m), 16, 600))  # texels per square
            tw, th = board.squares_x * pps, board.squares_y * pps  # exact multiples: no letterboxing by OpenCV
            if tw * th > 1.5e8:
                raise InputError("render_board: board texture too large; move the board away or lower texels_per_px")
            tex = None
            for _ in range(16):  # OpenCV 5.1 rejects a few sizes (marker rounding); the next size works
                try:
                    tex = board.cv_board().generateImage((tw, th), marginSize=0, borderBits=1)
                    break
                except cv2.error:
                    pps += 1
                    tw, th = board.squares_x * pps, board.squares_y * pps
            if tex is None:
                raise InputError(f"render_board: OpenCV cannot draw the board at {pps} px per square")
            tex = tex.astype(np.float32) / 255.0
            k = max(1, int(round(texels_per_px)))
            # One image pixel of box integration: a centred box of k texels (k + 1 taps, half-weight ends).
            box = np.ones(k + 1, np.float32)
            box[0] = box[-1] = 0.5
            box /= box.sum()
            tex = cv2.sepFilter2D(tex, -1, box, box, borderType=cv2.BORDER_REPLICATE)
            gx, gy = normalised_grid(intr, np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
            Hm = np.column_stack([T[:3, 0], T[:3, 1], T[:3, 3]])  # board plane -> camera rays, [r1 r2 t]
            Hi = np.linalg.inv(Hm)
            Xb = Hi[0, 0] * gx + Hi[0, 1] * gy + Hi[0, 2]
            Yb = Hi[1, 0] * gx + Hi[1, 1] * gy + Hi[1, 2]
            Wb = Hi[2, 0] * gx + Hi[2, 1] * gy + Hi[2, 2]
            mx = (Xb / Wb * (tw / bw) - 0.5).astype(np.float32)
            my = (Yb / Wb * (th / bh) - 0.5).astype(np.float32)
            val = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            inside = val >= 0
            refl = 0.05 + 0.83 * np.clip(val, 0, 1)  # printed black ~5 %, paper white ~88 %
            if T[:3, 2] @ T[:3, 3] <= 0:  # board z points at the camera: its blank back is seen
                refl[:] = 0.6
            region = sig[y0:y1, x0:x1]
            region[inside] = (refl[inside] * full).astype(np.float32)
    if optics is not None:
        b = float(blur_diameter_px(optics, np.linalg.norm(T[:3, 3] + T[:3, :3] @ np.array([bw / 2, bh / 2, 0]))))
    else:
        b = 0.0
    K = psf_kernel(b, _diffraction_sigma_px(optics, SceneModel()), supersample=1)
    sig = cv2.filter2D(sig, -1, K, borderType=cv2.BORDER_REPLICATE)
    img = expose(sig, sensor=sensor, rng=rng, noise=noise)
    vis = (uv[:, 0] > 2) & (uv[:, 1] > 2) & (uv[:, 0] < W - 3) & (uv[:, 1] < H - 3)
    return RenderedBoard(img, uv, vis)


# --------------------------------------------------------------------------- detection
