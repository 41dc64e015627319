"""Find CCC markers in camera images and measure their centres to a few hundredths of a pixel.

Full-frame search (:func:`detect_markers`):

1. *Candidates at reduced resolution.* The frame is area-averaged by
   ``coarse`` (2 by default); a background level is estimated on 32-pixel blocks
   (block means, grey-dilated so that big dark rings do not pull it down) and a
   pixel is *dark* below ``dark_fraction`` of it. In the contour hierarchy of the
   dark mask a marker is a dark region with exactly one hole (the bright disk):
   the two must be concentric and their area ratio near ``ring_ratio²`` (area
   ratios of concentric circles are invariant under affine maps).
2. *Sub-pixel ellipses in full-resolution windows.* Image gradients (Scharr) in a
   window around each candidate are split into the inner edge (gradient
   pointing inwards, near the disk boundary) and the outer edge (pointing
   outwards, near the ring boundary); each set is fitted with a dual conic
   (Ouellet & Hébert 2009; :mod:`.conic`). With ``intrinsics`` the edge pixels and
   their normals are first mapped to undistorted normalised coordinates, where
   the edges are exact conics.
3. *Intensity fit of the inner edge* (:mod:`.edgefit`): the pixel values of a band
   about the inner edge are fitted with a Gaussian-blurred ellipse by weighted
   Gauss-Newton from the dual conic; near the Cramér-Rao bound also on defocused
   edges, where the gradient fit loses ~2×.
4. *Perspective-bias correction.* The image of the true centre is the pole of the
   plane's vanishing line, not the centre of either ellipse. Default (``"cone"``,
   with ``intrinsics``): the inner conic's cone of rays gives the plane normal up to
   two solutions (:func:`.conic.cone_centres`), one of which holds the exact centre;
   the pencil of the two conics (:func:`.conic.pencil_centre`) — or, in tracking
   mode, a predicted normal — weighs them (:func:`_cone_choice`). For the pencil the
   outer edge is refitted by intensity with the textured metal beyond it modelled
   (:func:`.edgefit.fit_textured_edges`, ``DetectorConfig.outer_fit_harmonics``): its
   gradient fit is pulled by the texture. The centre then carries the inner edge's
   noise only, not the texture-prone outer edge's.
   ``"pole"``: the pencil centre itself. With intrinsics the corrected centre is
   distorted back to pixels.
5. *Covariance*: the pixel noise propagated to the centre — the intensity fit's ``(Jᵀ W J)⁻¹``
   plus the spread of the two solutions; for the gradient fits, to first order from the pixel
   noise (its variance estimated in the window itself, linear in the signal as shot noise is)
   through the Scharr gradients, the weighted least squares of both fits jointly, the pole
   (finite-difference Jacobian) and the lens (checked by Monte Carlo in tests/markers/test_detect.py)
   — then made honest about what the model does not explain:

   * *the fits' own residuals*: a delete-a-group jackknife over antipodal pairs of 15° sectors of
     each edge (:func:`.edgefit.residual_centre_covariance`, :func:`_gradient_jackknife`); the
     variance is scaled by ``max(1, ½ tr(Σ_noise⁻¹ Σ_jackknife))`` (``MarkerDetections.misfit``).
     Sectors, not pixels, are the degrees of freedom (a texture edge, a JPEG block or a neighbour
     misfits many neighbouring pixels alike), and a pair of opposite sectors shares one group, so that
     a misfit that cancels in the centre (a profile that is not Gaussian) does not count;
   * *shading*: the inner edge is fitted also with a brightness gradient across the marker
     (vignetting moves a flat model's centre by up to 0.03 px unseen by its residuals; both models
     and both jackknifes for one pass more than the flat fit, :func:`.edgefit.fit_flat_and_shaded`);
     the shaded fit is kept where Hausman's test says the gradient is there — per marker, or over all
     markers of the image together (:func:`_image_shaded`: vignetting is smooth, most markers' own
     tests miss it) — else the flat one with what the test may have missed added to its covariance
     (:func:`_shading_matters`);
   * *a floor*: 5 % of the bias correction ``|c - c_inner|`` per axis, at most 0.004 px (what the
     corrected centres keep on noise-free independent renders, docs/uncertainty.md).

   Without intrinsics (``"pole"`` by default) both edges are measured by intensity, the outer one
   with the textured metal modelled and clear of neighbouring rings (:func:`_pole_by_intensity`):
   its gradient fit is pulled by texture, and the pole weighs the outer centre by ``1/(k² - 1)``.
6. *Rejections* carry a reason: ``border`` (window cut by the image border),
   ``merged`` (several holes or a non-elliptic dark region), ``blurred`` (edge
   spread too wide for the ring, or a ring found only at the looser
   ``faint_fraction`` threshold), ``no inner disk``, ``ratio``,
   ``not concentric``, ``fit``, ``centre outside its ellipses`` (a corrected centre farther from
   its ellipses than the bias model allows, or outside the image) and ``residual structure``
   (misfit correlated along the edge beyond ``MAX_MISFIT`` times the pixel-level χ²).

Tracking mode (:func:`track_markers`) skips step 1: it thresholds small windows
around predicted positions. With predicted normals for all of them (and the defaults)
the outer edge is not fitted either: the normals replace the pencil in step 4, and the
outer contour serves the shape checks.

Large markers are searched at the ``coarse`` resolution and measured on a lattice of
every ``t``-th row and column (``DetectorConfig.track_sampling_px``), so the time per
marker stays flat with its size.

Steps 2-5 run per window only for the pixel work (compiled loops, :mod:`._kernels`); the
fits, checks, poles and the mapping back to pixels are batched over all windows of an
image. Large markers can be refined on a Gaussian-pyramid reduction of their window
(``DetectorConfig.max_refine_diameter_px``, off by default).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.special import chdtri

from ..camera.detections import Detections
from ..camera.model import Intrinsics, distort_jacobian, project_normalized, unproject
from ..errors import InputError, ShapeError
from .conic import cone_centres, ellipses_from_conics, pencil_centres_jacobian, solve_dual_conics
from ._kernels import annulus_pixels, fit_points, window_stage
from .edgefit import (SECTORS, EdgeFits, dual_conic_params, fit_flat_and_shaded, fit_textured_edges, grouped_covariance,
                      point_conic_params, refine_shaded, residual_centre_covariance, sector_groups)

__all__ = [
    "MAX_MISFIT",
    "REASON_MISFIT",
    "REASON_OUTSIDE",
    "DetectorConfig",
    "MarkerDetections",
    "detect_markers",
    "detections_from_results",
    "effective_bias_correction",
    "to_grey",
    "track_markers",
]



#: ``(key, lo, hi, lo_open, hi_open, None allowed)`` of every real number of :class:`DetectorConfig`.
_DETECTOR_RANGES = (
    ("ring_ratio", 1.05, 20.0, True, False, False),
    ("dark_fraction", 0.0, 1.0, True, True, False),
    ("min_diameter_px", 1.0, 20000.0, False, False, False),
    ("max_diameter_px", 1.0, 20000.0, False, False, False),
    ("max_blur_fraction", 0.0, 10.0, True, False, False),
    ("max_eccentricity_ratio", 1.0, 100.0, False, False, False),
    ("max_refine_diameter_px", 8.0, 20000.0, False, False, True),
    ("faint_fraction", 0.0, 1.0, True, True, True),
    ("track_sampling_px", 0.0, 1000.0, True, False, True),
)


@dataclass(frozen=True)
class DetectorConfig:
    """Options of the CCC detector.

    Attributes
    ----------
    ring_ratio : float
        Expected outer-ring / inner-disk diameter ratio of the markers.
    coarse : int
        Downsampling factor of the candidate search (1 = full resolution).
    dark_fraction : float
        A pixel is dark below this fraction of the local background level.
    min_diameter_px, max_diameter_px : float
        Accepted inner-disk diameters, px.
    max_blur_fraction : float
        Reject when the measured edge spread exceeds this fraction of the ring width.
    max_eccentricity_ratio : float
        Reject ellipses whose axis ratio exceeds this (viewing angle ≈ 75°).
    bias_correction : str
        ``"cone"`` (default: pole of the vanishing line from the inner conic's calibrated cone, the
        plane solution chosen by the pencil; needs ``intrinsics``, else ``"pole"`` is used),
        ``"pole"`` (exact, pencil of the two conics), ``"r2"`` (first-order extrapolation of the
        two ellipse centres in r²) or ``"none"`` (inner ellipse centre).
    max_refine_diameter_px : float or None
        Markers whose coarse disk diameter exceeds this are refined on a window area-averaged by
        the smallest power of 2 that brings them below it (both modes; None: always full resolution).
    faint_fraction : float or None
        A second, looser dark threshold (fraction of the background): a ring-with-hole found only at
        this level is a marker whose blur keeps the ring above ``dark_fraction`` (its edges overlap),
        and is rejected as ``blurred`` rather than missed silently (None: off).
    intensity_fit : bool
        With ``bias_correction="cone"`` (and ``"pole"``, with ``outer_fit_harmonics``): refine the inner
        edge by a Gauss-Newton fit of a blurred ellipse to the pixel values (:mod:`.edgefit`; near the
        Cramér-Rao bound on defocused edges, where the gradient fit loses ~2×), with a brightness
        gradient across the marker where the data show one. Full-resolution windows only.
    track_sampling_px : float or None
        Tracking mode: a marker whose coarse inner disk is ``d`` px across is measured on every
        ``t``-th row and column of its window, ``t = ⌊√(d / track_sampling_px)⌋`` (1 below
        ``4 × track_sampling_px``; None: always 1). Its edge band then holds about as many pixels
        as a 10-30 px marker's, so tracking time stays flat with size. The centre's error grows by
        ``t`` or somewhat more: on a sparse lattice the Gaussian edge model's residuals against a
        defocused edge cancel less well (80 px, defocused, ``t = 3``: 0.006-0.008 px against 0.0016
        px; docs/images.md §4). The reported σ follows. Full-frame detection always uses every pixel.
    outer_fit_harmonics : int or None
        With the cone centre and the intensity fit, where no predicted normal decides: the outer edge
        that chooses the cone's plane solution is refitted by intensity (with the pole: the outer edge
        whose pencil with the inner one is the centre, on every window), the metal beyond it modelled
        as a level varying along the edge to this Fourier order plus a radial slope
        (:func:`.edgefit.fit_textured_edges`). The gradient fit of that edge is pulled by the texture
        (40 px, 45°, defocused: 0.0035 px RMS against 0.0024 px with this fit, the result with the true
        normals; docs/images.md §3.4b).
        Only where the two solutions differ by more than a quarter of the inner edge's σ.
        None: the gradient fit chooses.
    """

    ring_ratio: float = 2.0
    coarse: int = 2
    dark_fraction: float = 0.5
    min_diameter_px: float = 6.0
    max_diameter_px: float = 400.0
    max_blur_fraction: float = 0.6
    max_eccentricity_ratio: float = 4.0
    bias_correction: str = "cone"
    max_refine_diameter_px: float | None = None
    intensity_fit: bool = True
    faint_fraction: float | None = 0.7
    track_sampling_px: float | None = 6.0
    outer_fit_harmonics: int | None = 4

    def __post_init__(self):
        from ..validate import bounded_int, number

        # Every number in a physical range (issue 18: ring_ratio=1e300 overflowed in the detector).
        where = "DetectorConfig"
        object.__setattr__(self, "coarse", bounded_int(self.coarse, "coarse", 1, 16, where, error=InputError))
        for key, lo, hi, lo_open, hi_open, optional in _DETECTOR_RANGES:
            v = getattr(self, key)
            if not (optional and v is None):
                number(v, key, where, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, error=InputError)
        if not self.min_diameter_px < self.max_diameter_px:
            raise InputError(f"DetectorConfig: min_diameter_px ({self.min_diameter_px:g}) must be below "
                             f"max_diameter_px ({self.max_diameter_px:g})")
        if not isinstance(self.intensity_fit, (bool, np.bool_)):
            raise InputError(f"DetectorConfig: intensity_fit must be True or False, got {self.intensity_fit!r}")
        if self.bias_correction not in ("cone", "pole", "r2", "none"):
            raise InputError(f"Unknown bias_correction {self.bias_correction!r}. Choose from: 'cone', 'pole', 'r2', 'none'")
        if not (self.ring_ratio > 1.05 and self.coarse >= 1 and 0 < self.dark_fraction < 1):
            raise InputError("DetectorConfig: ring_ratio > 1.05, coarse >= 1 and 0 < dark_fraction < 1 are required")
        if self.faint_fraction is not None and not (self.dark_fraction < self.faint_fraction < 1):
            raise InputError(f"DetectorConfig: faint_fraction must lie between dark_fraction and 1 (or be None), got {self.faint_fraction}")
        if self.track_sampling_px is not None and not self.track_sampling_px > 0:
            raise InputError(f"DetectorConfig: track_sampling_px must be > 0 or None, got {self.track_sampling_px}")
        if self.outer_fit_harmonics is not None and not (isinstance(self.outer_fit_harmonics, (int, np.integer)) and not isinstance(self.outer_fit_harmonics, bool)
                                                       and 0 <= self.outer_fit_harmonics <= 16):
            raise InputError(f"DetectorConfig: outer_fit_harmonics must be an integer 0-16 or None, got {self.outer_fit_harmonics!r}")
        if self.max_refine_diameter_px is not None and not self.max_refine_diameter_px >= 8.0:
            raise InputError(f"DetectorConfig: max_refine_diameter_px must be >= 8 px or None, got {self.max_refine_diameter_px}")


@dataclass(frozen=True)
class MarkerDetections:
    """Markers found in one image.

    Attributes
    ----------
    uv : (n, 2) float
        Centres (image of the circle centre, bias-corrected), px.
    cov : (n, 2, 2) float
        Centre covariances, px².
    radius_px : (n,) float
        Apparent radius of the inner disk (geometric mean of the semi-axes), px.
    inner_uv, outer_uv : (n, 2) float
        Centres of the inner and outer ellipses (uncorrected), px.
    axes_px : (n, 2) float
        Semi-axes of the inner ellipse (a ≥ b), px.
    edge_spread_px : (n,) float
        Measured edge spread of the inner edge (step / peak gradient), px.
    rejected_uv : (m, 2) float
        Positions of rejected candidates, px.
    rejected_reason : tuple of str
        Why each was rejected.
    bias_correction : str
        The perspective-bias correction that ran (:func:`effective_bias_correction`).
    misfit : (n,) float
        How much the fits' own residuals inflated each centre's variance beyond the pixel noise's
        (``≥ 1``; :func:`.edgefit.residual_centre_covariance`). Where it exceeds the intensity fit's
        reduced χ² (noise the window's estimate missed, e.g. JPEG) by more than ``MAX_MISFIT``, the misfit
        is structured along the edge (a texture edge, a neighbour, a code band across it) and the marker is
        rejected as ``REASON_MISFIT``.
    """

    uv: np.ndarray
    cov: np.ndarray
    radius_px: np.ndarray
    inner_uv: np.ndarray
    outer_uv: np.ndarray
    axes_px: np.ndarray
    edge_spread_px: np.ndarray
    rejected_uv: np.ndarray
    rejected_reason: tuple = field(default=())
    bias_correction: str = ""
    misfit: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __len__(self) -> int:
        return self.uv.shape[0]

    @property
    def sigma_px(self) -> np.ndarray:
        """(n,) isotropic centre σ, ``sqrt(trace(cov)/2)``, px."""
        return np.sqrt(np.trace(self.cov, axis1=1, axis2=2) / 2.0) if len(self) else np.zeros(0)

    def to_dict(self) -> dict:
        """The stable JSON of ``finepose detect``: markers (u, v, sigma_px, radius_px) and rejected (u, v, reason)."""
        return {
            "markers": [
                {"u": float(u), "v": float(v), "sigma_px": float(s), "radius_px": float(r)}
                for (u, v), s, r in zip(self.uv, self.sigma_px, self.radius_px)
            ],
            "rejected": [
                {"u": float(u), "v": float(v), "reason": str(why)} for (u, v), why in zip(self.rejected_uv, self.rejected_reason)
            ],
            "bias_correction": self.bias_correction,
        }


class _Reject(Exception):
    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class _Found:
    uv: np.ndarray
    cov: np.ndarray
    radius: float
    inner: np.ndarray
    outer: np.ndarray
    axes: np.ndarray
    spread: float
    misfit: float = 1.0


# --------------------------------------------------------------------------- image helpers
def to_grey(image) -> np.ndarray:
    """The one grey conversion of finepose for every image format (files and arrays alike).

    * ``(H, W)``: unchanged; ``(H, W, 1)``: squeezed;
    * ``(H, W, 2)`` (grey + alpha): the grey channel;
    * ``(H, W, 3)`` / ``(H, W, 4)``: channels in OpenCV's order (B, G, R[, A]), as ``cv2.imread``
      returns them; ``Y = 0.299 R + 0.587 G + 0.114 B`` (ITU-R BT.601 luma, OpenCV's
      ``COLOR_BGR2GRAY``) on the stored values, no gamma linearisation; alpha dropped.

    The bit depth is kept (uint8, uint16, float32).
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim == 3 and img.shape[2] == 2:
        img = np.ascontiguousarray(img[:, :, 0])
    elif img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype == np.float64:
            img = img.astype(np.float32)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return img


def _as_image(image) -> np.ndarray:
    img = to_grey(image)
    if img.ndim != 2:
        raise ShapeError(f"image: expected a (H, W) grey-scale array, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.uint16, np.float32):
        if img.dtype == np.float64:
            img = img.astype(np.float32)
        else:
            raise InputError(f"image: expected uint8, uint16 or float32 pixels, got {img.dtype}")
    if min(img.shape) < 8:
        raise ShapeError(f"image: too small ({img.shape})")
    return img


def _background(small: np.ndarray, block: int) -> np.ndarray:
    """Local background level of ``small``: 5×5 median of block means, bilinearly upsampled (float32).

    The median ignores highlights and dark rings that cover fewer than half of
    the 25 blocks around a pixel.
    """
    h, w = small.shape
    bw, bh = max(1, w // block), max(1, h // block)
    src = small if small.dtype == np.float32 else small.astype(np.float32)
    means = cv2.resize(src, (bw, bh), interpolation=cv2.INTER_AREA)
    if min(bw, bh) >= 5:
        means = cv2.medianBlur(means, 5)
    elif min(bw, bh) >= 3:
        means = cv2.medianBlur(means, 3)
    return cv2.resize(means, (w, h), interpolation=cv2.INTER_LINEAR)


# --------------------------------------------------------------------------- candidates
def _moment_ellipse(M: dict) -> tuple[float, float, float]:
    """Semi-axes ``(a, b)`` and angle (rad, of ``a``) of the ellipse with the area moments ``M`` of a contour
    (``cv2.moments``): a uniform ellipse of semi-axes a, b has central moments ``m00 a²/4``, ``m00 b²/4``."""
    m00 = M["m00"]
    c20, c11, c02 = M["mu20"] / m00, M["mu11"] / m00, M["mu02"] / m00
    half_diff = 0.5 * np.hypot(c20 - c02, 2.0 * c11)
    mean = 0.5 * (c20 + c02)
    return (2.0 * np.sqrt(mean + half_diff), 2.0 * np.sqrt(max(mean - half_diff, 0.0)),
            0.5 * float(np.arctan2(2.0 * c11, c20 - c02)))


def _candidates(mask: np.ndarray, scale: float, cfg: DetectorConfig, offset=(0.0, 0.0), at_edge_ok: bool = False):
    """Ring-with-one-hole regions of a dark mask -> list of (centre_uv, hole ellipse, outer ellipse) or rejections.

    Coordinates returned in full-resolution pixels (``scale`` = coarse factor,
    ``offset`` = position of the mask's pixel (0, 0) in the image). A ring with a
    hole that touches the mask border is rejected as ``border`` unless
    ``at_edge_ok`` (tracking windows, where the window edge is not the image's).
    """
    contours, hier = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out, rej = [], []
    if hier is None:
        return out, rej
    hier = hier[0]
    ox, oy = offset
    min_hole_area = np.pi * (0.5 * cfg.min_diameter_px / scale) ** 2 * 0.35
    max_outer_area = np.pi * (0.5 * cfg.max_diameter_px * cfg.ring_ratio / scale) ** 2 * 2.0
    k2 = cfg.ring_ratio**2

    def to_full(p):
        return np.array([(p[0] + 0.5) * scale - 0.5 + ox, (p[1] + 0.5) * scale - 0.5 + oy])

    for i in range(len(contours)):
        if hier[i][3] != -1:
            continue  # holes are visited through their parent
        c_out = contours[i]
        if len(c_out) < 6:
            continue
        a_out = cv2.contourArea(c_out)
        if a_out < min_hole_area * k2 * 0.5 or a_out > max_outer_area:
            continue
        holes = []
        j = hier[i][2]
        while j != -1:
            a = cv2.contourArea(contours[j])
            if a >= 0.25 * min_hole_area:
                holes.append((a, j))
            j = hier[j][0]
        M = cv2.moments(c_out)
        if M["m00"] <= 0:
            continue
        c_o = np.array([M["m10"] / M["m00"], M["m01"] / M["m00"]])
        bx, by, bw, bh = cv2.boundingRect(c_out)
        if not at_edge_ok and (bx <= 0 or by <= 0 or bx + bw >= mask.shape[1] or by + bh >= mask.shape[0]):
            # Cut by the border (the disk too, if there is no hole): never measured.
            if holes or a_out >= np.pi * (0.25 * cfg.min_diameter_px * cfg.ring_ratio / scale) ** 2:
                rej.append((to_full(c_o), "border"))
            continue
        if not holes:
            # A compact dark blob of marker size without a bright disk: maybe a blurred marker.
            hull = cv2.convexHull(c_out)
            solidity = a_out / max(cv2.contourArea(hull), 1e-9)
            if solidity > 0.9 and a_out >= np.pi * (0.5 * cfg.min_diameter_px * cfg.ring_ratio / scale) ** 2:
                rej.append((to_full(c_o), "no inner disk"))
            continue
        holes.sort(reverse=True)
        if len(holes) > 1 and holes[1][0] > 0.2 * holes[0][0]:
            rej.append((to_full(c_o), "merged"))
            continue
        a_in, j = holes[0]
        c_in_pts = contours[j]
        if len(c_in_pts) < 5:
            continue
        Mi = cv2.moments(c_in_pts)
        if Mi["m00"] <= 0:
            continue
        c_i = np.array([Mi["m10"] / Mi["m00"], Mi["m01"] / Mi["m00"]])
        filled_out = a_out  # contourArea of the outer contour includes the hole
        ratio2 = filled_out / max(a_in, 1e-9)
        r_in = np.sqrt(a_in / np.pi)
        # Moment ellipses for the window geometry and shape checks (an ellipse of the same second moments;
        # any other shape covers less than it: area / ellipse area <= 1, so "fill" flags merged outlines).
        ea, eb, eang = _moment_ellipse(M)
        fill = filled_out / max(np.pi * ea * eb, 1e-9)
        if not (0.93 < fill < 1.05):  # markers: > 0.99 up to 60° tilt and 10 px
            rej.append((to_full(c_o), "merged"))
            continue
        if math.hypot(c_i[0] - c_o[0], c_i[1] - c_o[1]) > 0.25 * r_in + 1.0:
            rej.append((to_full(c_o), "not concentric"))
            continue
        if not ((0.45 * cfg.ring_ratio) ** 2 < ratio2 < (1.6 * cfg.ring_ratio) ** 2):
            rej.append((to_full(c_o), "ratio"))
            continue
        ia, ib, iang = _moment_ellipse(Mi)
        # The contours run through the centres of the dark pixels at the edges: the hole's ½ px outside
        # its edge, the outer one ½ px inside (the threshold crossing itself is near the edge's middle).
        out.append(
            dict(
                centre=to_full(c_i),
                outer_centre=to_full(c_o),
                inner_axes=np.maximum(np.array([ia, ib]) - 0.5, 0.5) * scale,
                inner_angle=iang,
                outer_axes=(np.array([ea, eb]) + 0.5) * scale,
                outer_angle=eang,
            )
        )
    return out, rej


# --------------------------------------------------------------------------- refinement
_SCHARR_X = np.array([[-3.0, 0.0, 3.0], [-10.0, 0.0, 10.0], [-3.0, 0.0, 3.0]], np.float32) / 32.0


def _pyramid_laplace_gain(scale: int) -> float:
    """``Σ h²`` of the full-resolution kernel ``h`` of the Laplacian difference filter applied after
    ``log2 scale`` ``cv2.pyrDown`` levels (36 for ``scale = 1``): the variance of its response to
    unit white noise of the full-resolution pixels."""
    g1 = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
    g = np.array([1.0])
    step = 1
    for _ in range(scale.bit_length() - 1):  # level kernels compose as g ∗ (g upsampled by the step so far)
        up = np.zeros(4 * step + 1)
        up[::step] = g1
        g = np.convolve(g, up)
        step *= 2
    n1 = np.zeros(2 * scale + 1)
    n1[[0, scale, 2 * scale]] = [1.0, -2.0, 1.0]
    h = np.convolve(n1, g)  # N = n1 n1ᵀ is separable, so is h
    return float(np.sum(h**2) ** 2)


def _centre_covariance(sens, edges, A, win, noise, scale=1, full=None) -> np.ndarray:
    """Covariance ``(2, 2)`` of a centre ``c = c(params)`` of the edge fits from pixel noise, to first order.

    ``sens`` holds, per edge, ``(tx, ty)`` ``(2, n)``: the derivatives of ``c`` (in fit units) with
    respect to the two components of each line normal, ``L G⁻¹ T`` (:meth:`.conic.DualConicBatch.sensitivity`
    with ``P = L G⁻¹``; the sign of ``-G⁻¹`` does not matter); ``edges`` the ``(rows, cols)`` in
    ``win`` of the lines, ``A`` ``(2, 2)`` the map of pixel gradients to line normals (``n = Aᵀ g``;
    None: identity) and ``noise = (a, b)`` the per-pixel noise variance ``a + b I``. The gradient
    at a pixel is the Scharr correlation of the image, so each pixel's noise reaches ``c`` through
    its 3×3 neighbourhood: the influence image is the coefficient image convolved with the Scharr
    kernel, computed on the bounding box of the lines plus one pixel. With ``scale > 1`` (``win`` is
    ``full`` reduced by ``log2 scale`` ``cv2.pyrDown`` levels) the influence image is carried back
    to the full-resolution pixels, whose noise is independent, through the transpose of each level
    (``cv2.pyrUp / 4``).
    """
    r0 = max(min(int(rows.min()) for rows, _ in edges) - 1, 0)
    c0 = max(min(int(cols.min()) for _, cols in edges) - 1, 0)
    r1 = min(max(int(rows.max()) for rows, _ in edges) + 2, win.shape[0])
    c1 = min(max(int(cols.max()) for _, cols in edges) + 2, win.shape[1])
    h, w = r1 - r0, c1 - c0
    cx = np.zeros((h, w, 2), np.float32)
    cy = np.zeros((h, w, 2), np.float32)
    for (tx, ty), (rows, cols) in zip(sens, edges):
        if A is not None:  # d/dg = d/dn Aᵀ (n = Aᵀ g)
            tx, ty = tx * A[0, 0] + ty * A[0, 1], tx * A[1, 0] + ty * A[1, 1]
        cx[rows - r0, cols - c0] = tx.T  # the edges' pixel sets are disjoint
        cy[rows - r0, cols - c0] = ty.T
    # convolution with K = correlation with the flipped kernel, and flip(K_x) = -K_x
    infl = cv2.filter2D(cx, cv2.CV_32F, -_SCHARR_X, borderType=cv2.BORDER_CONSTANT)
    infl += cv2.filter2D(cy, cv2.CV_32F, -_SCHARR_X.T, borderType=cv2.BORDER_CONSTANT)
    a, b = noise
    if scale > 1:
        big = np.zeros(win.shape + (2,), np.float32)
        big[r0:r1, c0:c1] = infl
        sizes = [full.shape]
        for _ in range(scale.bit_length() - 2):
            sizes.append(((sizes[-1][0] + 1) // 2, (sizes[-1][1] + 1) // 2))
        for hh, ww in reversed(sizes):
            big = cv2.pyrUp(big, dstsize=(ww, hh)) * np.float32(0.25)
        infl, win, r0, r1, c0, c1 = big, full, 0, full.shape[0], 0, full.shape[1]
    var = np.float32(a) + np.float32(b) * np.maximum(win[r0:r1, c0:c1], np.float32(0.0))
    i0, i1 = infl[..., 0].reshape(-1), infl[..., 1].reshape(-1)
    vi0, vi1 = (var.reshape(-1) * i0).astype(np.float64), (var.reshape(-1) * i1).astype(np.float64)
    # einsum, not ``@``: OpenBLAS would start a helper thread for long float64 dot products
    c00, c01, c11 = (float(np.einsum("i,i->", a_, b_)) for a_, b_ in ((vi0, i0), (vi0, i1), (vi1, i1)))
    return np.array([[c00, c01], [c01, c11]])


def _median(v: np.ndarray) -> float:
    """``np.median`` of a non-empty flat array by partial sorting (NaN if empty)."""
    n = v.size
    if n == 0:
        return np.nan
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    part = np.partition(v, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2)


class _LensPatch:
    """Pixel offsets around a window centre -> fit coordinates in undistorted normalised space.

    ``xy(c0 + d) ≈ xy_c + J d + ½ dᵀ H d`` (per coordinate), the derivatives taken
    by central differences of the exact :func:`unproject` on a 3×3 grid of nodes
    ``h`` apart. The neglected third-order term is ``~ |k1| |d|³ f`` px for a lens
    with radial coefficient ``k1`` (``|d|`` in normalised units): ≤ 1e-4 px at the
    edges of a 160 px ring with the seed-000 lens, far below the centre noise.
    Fit coordinates are ``q = (xy - xy_c) / unit``.

    Line normals are mapped with the Jacobian at the centre, ``n = Aᵀ g`` with
    ``A = (dq/duv)⁻¹``: a line through an edge pixel turned by a small angle δ
    changes its algebraic residual only at O(δ²) (the tangent is a double root
    among the lines through a point of the conic), and ``A`` varies by ~1e-4 over
    a window.
    """

    __slots__ = ("unit", "xy_c", "au", "av", "auu", "avv", "auv", "A", "poly")

    def __init__(self, unit, xy_c, au, av, auu, avv, auv, A, poly):
        self.unit, self.xy_c, self.au, self.av, self.auu, self.avv, self.auv, self.A = unit, xy_c, au, av, auu, avv, auv, A
        self.poly = poly  # (2, 5): fit coordinate i = poly[i] · (du, dv, du², du dv, dv²)

    @staticmethod
    def from_nodes(f: np.ndarray, h: np.ndarray, unit: np.ndarray) -> list:
        """Patches from ``f`` (n, 3, 3, 2): exact undistorted coordinates of the nodes ``c0 + h (j - 1, i - 1)``
        at ``[:, i, j]``, node spacings ``h`` (n,) and units ``unit`` (n,)."""
        s = (1.0 / unit)[:, None]
        h1, h2 = (2.0 * h)[:, None], (2.0 * h * h)[:, None]
        au = (f[:, 1, 2] - f[:, 1, 0]) / h1 * s
        av = (f[:, 2, 1] - f[:, 0, 1]) / h1 * s
        auu = (f[:, 1, 2] - 2 * f[:, 1, 1] + f[:, 1, 0]) / h2 * s
        avv = (f[:, 2, 1] - 2 * f[:, 1, 1] + f[:, 0, 1]) / h2 * s
        auv = (f[:, 2, 2] - f[:, 2, 0] - f[:, 0, 2] + f[:, 0, 0]) / (2.0 * h2) * s
        A = np.linalg.inv(np.stack([au, av], axis=-1))  # d uv / d q; [k, i, 0] = au[k, i], [k, i, 1] = av[k, i]
        poly = np.stack([au, av, auu, auv, avv], axis=-1)
        return [_LensPatch(float(unit[k]), f[k, 1, 1].copy(), au[k], av[k], auu[k], avv[k], auv[k], A[k], poly[k])
                for k in range(f.shape[0])]

    @staticmethod
    def for_candidates(intr: Intrinsics, cands, cfg: DetectorConfig) -> list:
        """One patch per candidate (None where the window size is rejected), with one :func:`unproject` call."""
        geo = []
        for cand in cands:
            try:
                geo.append(_window_half(cand, cfg))
            except _Reject:
                geo.append(None)
        ok = [i for i, g in enumerate(geo) if g is not None]
        out = [None] * len(cands)
        if not ok:
            return out
        g = np.array([-1.0, 0.0, 1.0])
        unit_grid = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)  # rows v, columns u
        h = np.array([geo[i][1] for i in ok])
        nodes = (np.array([cands[i]["centre"] for i in ok])[:, None] + h[:, None, None] * unit_grid).reshape(-1, 2)
        f = unproject(intr, nodes).reshape(len(ok), 3, 3, 2)
        for i, patch in zip(ok, _LensPatch.from_nodes(f, h, np.array([geo[i][0] for i in ok]) / intr.fx)):
            out[i] = patch
        return out

    def points(self, du, dv):
        """Fit coordinates ``(qx, qy)`` of pixel offsets ``(du, dv)`` (n,)."""
        au, av, auu, avv, auv = self.au, self.av, self.auu, self.avv, self.auv
        uu, vv, uv = du * du, dv * dv, du * dv
        qx = au[0] * du + av[0] * dv + auu[0] * uu + auv[0] * uv + avv[0] * vv
        qy = au[1] * du + av[1] * dv + auu[1] * uu + auv[1] * uv + avv[1] * vv
        return qx, qy


def _window_half(cand: dict, cfg: DetectorConfig) -> tuple[float, float]:
    """Coarse inner radius and half-size of the refinement window of a candidate, px (``_Reject("size")``)."""
    a_in = cand["inner_axes"]
    a_out = cand["outer_axes"]
    r_in_px = math.sqrt(float(a_in[0]) * float(a_in[1]))
    if 2 * r_in_px < 0.5 * cfg.min_diameter_px or 2 * r_in_px > 1.5 * cfg.max_diameter_px:
        raise _Reject("size")
    ring_w = max(math.sqrt(float(a_out[0]) * float(a_out[1])) - r_in_px, 1.0, 0.5 * (cfg.ring_ratio - 1.0) * r_in_px)
    return r_in_px, float(max(a_out)) + 0.75 * ring_w + 4.0


_NORMAL_PRIOR_SIGMA_RAD = np.deg2rad(10.0)  # predicted marker normals: a pose known to a few degrees
_BAND_SIGMAS, _BAND_PAD_PX = 2.0, 1.5  # half-width of the intensity-fit band: 2 σ of the edge blur + 1.5 px (wider: same σ, slower)
_MAX_BAND_PIXELS = 8000  # per window, for the intensity fit (a ±6 px band of a 200 px disk)
_OUTER_BAND_SIGMAS, _OUTER_BAND_PAD_PX = 2.5, 2.5  # the outer edge's band: its metal side carries the texture model
_MAX_OUTER_BAND_PIXELS = 1500  # per window (an even subset): the outer fit only chooses between the cone's solutions
_MAX_POLE_BAND_PIXELS = 8000  # per window, where the outer fit measures the (pole) centre


@dataclass
class _Window:
    """Pixel-stage result of one candidate: the analysed window and the lines of its edges (inner, then outer if fitted)."""

    c0: np.ndarray
    r_in_px: float
    unit: float
    origin: np.ndarray
    A: np.ndarray | None
    win: np.ndarray | None  # float32, at the refinement resolution (None: not needed, the kernel read the image)
    spread: float  # px (full resolution)
    noise: tuple
    lines: list  # [(rows, cols, qx, qy, nx, ny)] for the inner edge, then the outer one (unless outer=False)
    scale: int  # pyramid reduction of ``win`` (1: full resolution)
    full: np.ndarray | None  # the full-resolution window (float32; None with ``win``)
    levels: tuple  # (dot, ring, background) medians
    band: tuple | None  # (qx, qy, value) of the inner-edge band for the intensity fit, or None
    outer_coarse: tuple | None = None  # (centre (2,), radius) of the outer contour, fit units, where its edge is not fitted
    outer_band: tuple | None = None  # (qx, qy, value) of the outer-edge band (:func:`.edgefit.fit_textured_edges`), or None
    misfit: float = 1.0  # variance inflation of the centre from the fit's own residuals (:func:`_misfit_factor`)
    structure: float = 1.0  # the same over the intensity fit's reduced χ²: misfit correlated along the edge


def _refine_scale(r_in_px: float, cfg: DetectorConfig) -> int:
    """Area-downsampling factor of a refinement window: the smallest power of 2 that brings the disk to
    ``max_refine_diameter_px`` or below (1 when that option is None)."""
    s = 1
    if cfg.max_refine_diameter_px is not None:
        while 2.0 * r_in_px / s > cfg.max_refine_diameter_px:
            s *= 2
    return s


def _track_step(cand: dict, cfg: DetectorConfig) -> int:
    """Lattice step of a tracking window: ``⌊√(d / cfg.track_sampling_px)⌋`` for a coarse inner diameter ``d`` px
    (1 with the option None). The band of an edge ``d`` px across holds ``∝ d / step²`` lattice pixels, so the
    work per marker stays near that of a ``cfg.track_sampling_px``-to-``4 ×`` that px marker."""
    if cfg.track_sampling_px is None:
        return 1
    d = 2.0 * math.sqrt(float(cand["inner_axes"][0]) * float(cand["inner_axes"][1]))
    return max(1, int(math.sqrt(d / cfg.track_sampling_px)))


def _window_pixels(img: np.ndarray, cand: dict, cfg: DetectorConfig, outer: bool = True, step: int = 1) -> tuple:
    """Pixel stage of the refinement of one candidate (the compiled :func:`._kernels.window_stage`): levels,
    edge pixels and their gradients, noise model and band -> a tuple for :func:`_window_edges`
    (``_Reject`` for a window cut by the border, without usable edges or of the wrong size).

    ``outer=False``: lines of the inner edge only; the outer edge is described by its contour
    (``_Window.outer_coarse``), enough for the shape checks (tracking with predicted normals).
    ``step > 1``: only every ``step``-th row and column of the window is used (tracking large markers:
    :func:`_track_step`); an even subset of the pixels, whose σ, which the fits report from the pixels they
    used, grows by about ``step`` (the error by somewhat more on defocused edges, see ``DetectorConfig``).

    With ``s = _refine_scale(...) > 1`` the window is reduced by ``log2 s`` Gaussian pyramid levels
    (``cv2.pyrDown``: 5×5 binomial, σ = 1 px of its input, then every second pixel; a plain 2×2 area
    average leaves the edges under-sampled and moved the pole by 0.009 px RMS on the 80 px, 45° bias
    frames, the pyramid by 0.0012 px). Pixel ``i`` of the reduced window is centred on full-resolution
    pixel ``x0 + s i``, so positions stay exact; the gradients are per reduced pixel (a common scale,
    which the fit ignores) and the noise is propagated back through the pyramid to the
    full-resolution pixels (:func:`_centre_covariance`).
    """
    H, W = img.shape
    c0 = cand["centre"]
    a_in = cand["inner_axes"]
    a_out = cand["outer_axes"]
    r_in_px, half = _window_half(cand, cfg)
    s = _refine_scale(r_in_px, cfg)
    if s > 1:
        half += 2.0 * s  # the pyramid's border rows stay outside the edge bands
    cu, cv_ = float(c0[0]), float(c0[1])
    x0, y0 = math.floor(cu - half), math.floor(cv_ - half)
    x1, y1 = math.ceil(cu + half) + 1, math.ceil(cv_ + half) + 1
    nw, nh = -(-(x1 - x0) // s), -(-(y1 - y0) // s)
    x1, y1 = x0 + s * nw, y0 + s * nh
    if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
        raise _Reject("border")
    # The float32 window (and its pyramid reduction) only where something besides the kernel reads it:
    # the edge-noise propagation (:func:`_centre_covariance`) of the outer-edge path.
    full = win = None
    if outer or s > 1:
        full = win = img[y0:y1, x0:x1].astype(np.float32)
        for _ in range(s.bit_length() - 1):
            win = cv2.pyrDown(win)
    src, r0, c0_ = (img, y0, x0) if s == 1 else (win, 0, 0)
    du_cols = x0 + s * np.arange(nw, dtype=np.float64) - c0[0]  # pixel offsets from the coarse centre
    dv_rows = y0 + s * np.arange(nh, dtype=np.float64) - c0[1]
    # Regions by the squared normalised radius w.r.t. the coarse inner ellipse (1 on it; the outer boundary
    # near k): the dot, the ring and the background (levels: medians, for the contrast and spread checks),
    # the inner edge (inward gradients up to the ring's middle) and the outer one (outward gradients).
    co, si = math.cos(cand["inner_angle"]), math.sin(cand["inner_angle"])
    ia, ib = 1.0 / max(a_in[0], 1e-9), 1.0 / max(a_in[1], 1e-9)
    k = math.sqrt(float(a_out[0]) * float(a_out[1])) / max(r_in_px, 1e-9)
    thresholds = np.array([0.36, (1.0 + 0.3 * (k - 1.0)) ** 2, (1.0 + 0.7 * (k - 1.0)) ** 2, (k + 0.5 * (k - 1.0)) ** 2,
                           0.35**2, (0.5 * (1.0 + k)) ** 2, (k + (k - 1.0) * 0.75 + 2.0 / r_in_px) ** 2], np.float32)
    # Every region but the background lies within the box of its outermost bound (+1 px of rounding).
    # A lattice (step > 1) has a node on the pixel nearest the coarse centre: nearly symmetric about the
    # marker's centre, so the residuals of the edge model's profile cancel better between opposite sides
    # (80 px, defocused, step 3: 0.006 px RMS against 0.008 px with the window's corner as node).
    # (the bounding box of the ellipse rho² = T: half-widths √T √(a² cos² θ + b² sin² θ) and √T √(a² sin² θ + b² cos² θ))
    sq = math.sqrt(float(thresholds[6] if outer else max(thresholds[2], thresholds[5])))
    a2, b2 = float(a_in[0]) ** 2, float(a_in[1]) ** 2
    extent = np.array([sq * math.sqrt(a2 * co * co + b2 * si * si) + 1.0, sq * math.sqrt(a2 * si * si + b2 * co * co) + 1.0])
    with_band = s == 1 and cfg.intensity_fit
    # The band: pixels within ±(2 σ + 1.5) px of the inner edge for the intensity fit (:mod:`.edgefit`),
    # inside the middle of the ring.
    ell = np.array([co * ia, si * ia, -si * ib, co * ib], np.float32)
    phase = np.array([(round(cv_) - y0) % step, (round(cu) - x0) % step])
    dx32, dy32 = du_cols.astype(np.float32), dv_rows.astype(np.float32)
    status, values, idx_in, g_in, idx_out, g_out, idx_band, band_v = window_stage(
        src, r0, c0_, nh, nw, dx32, dy32, ell, thresholds, extent, step, phase, k, r_in_px, s,
        36.0 if s == 1 else _pyramid_laplace_gain(s), outer, with_band, _BAND_SIGMAS, _BAND_PAD_PX)
    if status:
        raise _Reject("fit")
    if not with_band:
        idx_band = band_v = None
    idx_ob = ob_v = None
    if outer and with_band and cfg.bias_correction in ("cone", "pole") and cfg.outer_fit_harmonics is not None:
        # the outer edge's band, ±(2.5 σ + 2.5) px from the ring's middle to the window's outermost region,
        # for the intensity fit on the textured metal that chooses the cone solution (:func:`_outer_pencils`)
        hw = (_OUTER_BAND_SIGMAS * float(values[3]) / math.sqrt(2.0 * math.pi) + _OUTER_BAND_PAD_PX) / r_in_px
        idx_ob, ob_v = annulus_pixels(src, r0, c0_, nh, nw, dx32, dy32, ell, max(0.5 * (1.0 + k), k - hw), min(sq, k + hw),
                                      extent, step, phase)
    return (s, r_in_px, k, nw, du_cols, dv_rows, win, full, values, idx_in, g_in, idx_out, g_out,
            idx_band, band_v, idx_ob, ob_v)


def _clear_of_neighbours(u, v, neighbours, pad_px) -> np.ndarray:
    """Which pixels ``(u, v)`` lie clear of the other markers nearby: farther than their outer radius plus
    ``pad_px`` from each centre (``neighbours`` ``(m, 3)``: u, v, outer radius, px; None or empty: all)."""
    keep = np.ones(np.shape(u), bool)
    if neighbours is not None:
        for nu, nv, r in neighbours:
            keep &= np.hypot(u - nu, v - nv) > r + pad_px
    return keep


def _outer_rings(cands) -> np.ndarray:
    """Every candidate's outer ring ``(n, 3)``: u, v, radius (px, geometric mean of the axes)."""
    if not cands:
        return np.zeros((0, 3))
    c = np.array([o["outer_centre"] for o in cands], dtype=np.float64).reshape(-1, 2)
    ax = np.array([o["outer_axes"] for o in cands], dtype=np.float64).reshape(-1, 2)
    return np.column_stack([c, np.sqrt(ax[:, 0] * ax[:, 1])])


def _neighbours_of(cands, j, half_px, rings: np.ndarray | None = None) -> np.ndarray | None:
    """Other candidates ``(m, 3)`` (u, v, outer radius px) whose ring reaches into the window of candidate ``j``
    (``rings``: :func:`_outer_rings` of ``cands``, computed once per frame by the caller)."""
    rings = _outer_rings(cands) if rings is None else rings
    c = cands[j]["centre"]
    near = np.hypot(rings[:, 0] - c[0], rings[:, 1] - c[1]) < half_px + rings[:, 2]
    near[j] = False
    return rings[near] if np.any(near) else None


def _window_edges(img: np.ndarray, cand: dict, cfg: DetectorConfig, intr: Intrinsics | None, lens,
                  outer: bool = True, step: int = 1, neighbours=None) -> _Window:
    """Refinement input of one candidate: :func:`_window_pixels`, its edge pixels mapped to fit coordinates
    with their line normals, and the band. The outer edge's band leaves out the pixels near other markers
    (``neighbours``, :func:`_neighbours_of`): their ring would be read as this ring's edge or texture."""
    (s, r_in_px, k, nw, du_cols, dv_rows, win, full, values, idx_in, g_in, idx_out, g_out, idx_band,
     band_v, idx_ob, ob_v) = _window_pixels(img, cand, cfg, outer, step)
    c0 = cand["centre"]
    with_band = idx_band is not None
    dot, ring, bg, spread, na, nb = values
    noise = (float(na), float(nb))
    if intr is not None:
        unit, origin, A = lens.unit, lens.xy_c, lens.A  # normalised units per fit unit (r_in_px / fx ≈ the disk radius)
    else:
        unit, origin, A = r_in_px, c0, None
    sel = [idx_in, idx_out] if outer else [idx_in]  # flat pixel indices: the lines of each edge, then the band
    grads = [g_in, g_out] if outer else [g_in]
    if with_band:
        if idx_band.size > _MAX_BAND_PIXELS:  # very big markers: an even subset (σ grows as 1/√pixels)
            sub = slice(None, None, -(-idx_band.size // _MAX_BAND_PIXELS))
            idx_band, band_v = idx_band[sub], band_v[sub]
        sel.append(idx_band)
    if idx_ob is not None:
        # the cone only chooses by this edge; the pole (no intrinsics) is measured by it: a raster-order subset
        # is not symmetric about the centre (0.005 px of pole error on a noise-free 28 px disk), so more pixels
        cap = _MAX_OUTER_BAND_PIXELS if intr is not None else _MAX_POLE_BAND_PIXELS
        if idx_ob.size > cap:
            sub = slice(None, None, -(-idx_ob.size // cap))
            idx_ob, ob_v = idx_ob[sub], ob_v[sub]
        sel.append(idx_ob)
    # Fit coordinates of all selected pixels in one call.
    poly = lens.poly if A is not None else np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0]]) / r_in_px
    rows, cols, qx, qy = fit_points(np.concatenate(sel), nw, du_cols, dv_rows, poly)
    ends = list(itertools.accumulate(len(i) for i in sel))
    lines = []
    for e in range(2 if outer else 1):
        sl = slice(ends[e] - len(sel[e]), ends[e])
        gu, gv = grads[e][:, 0].astype(np.float64), grads[e][:, 1].astype(np.float64)
        if A is not None:  # n = Aᵀ g: ∂I/∂q = (∂uv/∂q)ᵀ ∂I/∂uv
            nx, ny = A[0, 0] * gu + A[1, 0] * gv, A[0, 1] * gu + A[1, 1] * gv
        else:
            nx, ny = gu, gv
        lines.append((rows[sl], cols[sl], qx[sl], qy[sl], nx, ny))
    band = outer_band = None
    if with_band:
        b = ends[2 if outer else 1]
        band = (qx[b - len(idx_band):b], qy[b - len(idx_band):b], band_v)
    if idx_ob is not None:
        sl = slice(ends[-1] - len(idx_ob), None)
        keep = _clear_of_neighbours(c0[0] + du_cols[cols[sl]], c0[1] + dv_rows[rows[sl]], neighbours,
                                    _OUTER_BAND_SIGMAS * float(spread) / math.sqrt(2.0 * math.pi) + _OUTER_BAND_PAD_PX)
        outer_band = (qx[sl][keep], qy[sl][keep], ob_v[keep])
    outer_coarse = None
    if not outer:
        d_o = cand["outer_centre"] - c0
        q_o = lens.points(float(d_o[0]), float(d_o[1])) if A is not None else (d_o[0] / r_in_px, d_o[1] / r_in_px)
        outer_coarse = (np.array(q_o, dtype=np.float64), k)
    return _Window(c0, r_in_px, unit, origin, A, win, float(spread), noise, lines, s, full, (float(dot), float(ring), float(bg)),
                   band, outer_coarse, outer_band)


def _refine_all(img, cands, cfg: DetectorConfig, intr: Intrinsics | None, normals=None,
                tracking: bool = False) -> tuple[list, list]:
    """Sub-pixel ellipses, bias-corrected centres and covariances of candidates -> (found, [(uv, reason)]).

    The pixel stage runs per window (:func:`_window_edges`); the fits, ellipse checks, poles and the
    mapping back to pixels run once for all windows (batched arrays). ``normals`` ``(len(cands), 3)``:
    predicted plane normals in the camera frame (NaN rows: none), the prior of :func:`_cone_choice`.
    ``tracking``: large markers are sampled on a lattice (:func:`_track_step`).

    With a normal for every candidate, the default cone centre and the intensity fit, the outer edge is
    not fitted: the normals choose the cone solution without the pencil, and the shape checks use the
    outer contour (tracking mode, where time counts).
    """
    mode = effective_bias_correction(cfg, intr)
    prior_all = normals is not None and len(cands) > 0 and bool(np.all(np.isfinite(normals)))
    inner_only = prior_all and mode == "cone" and cfg.intensity_fit and cfg.max_refine_diameter_px is None
    lenses = _LensPatch.for_candidates(intr, cands, cfg) if intr is not None else [None] * len(cands)
    wins, rej, kept = [], [], []
    rings = None if inner_only else _outer_rings(cands)  # (only the outer edge's band keeps clear of neighbours)
    for j, (cand, lens) in enumerate(zip(cands, lenses)):
        try:
            wins.append(_window_edges(img, cand, cfg, intr, lens, outer=not inner_only,
                                      step=_track_step(cand, cfg) if tracking else 1,
                                      neighbours=None if inner_only else _neighbours_of(cands, j, _window_half(cand, cfg)[1], rings)))
            kept.append(j)
        except _Reject as r:
            rej.append((cand["centre"], r.reason))
    prior = None if normals is None else (np.asarray(normals, dtype=np.float64)[kept], _NORMAL_PRIOR_SIGMA_RAD)
    if not wins:
        return [], rej
    n = len(wins)
    per = 1 if inner_only else 2  # fits per window: fit per*i is the inner edge of window i, per*i + 1 the outer
    lines = [ln for w in wins for ln in w.lines]
    counts = np.array([ln[2].size for ln in lines])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    qx, qy, nx, ny = (np.concatenate([ln[j] for ln in lines]) for j in range(2, 6))
    fits = solve_dual_conics(qx, qy, nx, ny, nx * nx + ny * ny, starts)
    ce, axe, _, ok_e = ellipses_from_conics(fits.conic)
    ci = ce[0::per]
    if inner_only:
        co_ = np.array([w.outer_coarse[0] for w in wins])
        r_out = np.array([w.outer_coarse[1] for w in wins])
    else:
        co_ = ce[1::2]
        r_out = np.sqrt(axe[1::2, 0] * axe[1::2, 1])
    ok_fit = fits.ok & ok_e
    reason = [None] * n
    for i, w in enumerate(wins):
        a = per * i
        r_in = np.sqrt(axe[a, 0] * axe[a, 1])
        if not (ok_fit[a] and (inner_only or ok_fit[a + 1])):
            reason[i] = "fit"
        elif axe[a, 0] / axe[a, 1] > cfg.max_eccentricity_ratio:
            reason[i] = "fit"
        else:
            k_fit = float(r_out[i] / r_in)
            ring_w_fit = (r_out[i] - r_in) * w.r_in_px
            if not (0.7 * cfg.ring_ratio < k_fit < 1.4 * cfg.ring_ratio):
                reason[i] = "ratio"
            elif w.spread > cfg.max_blur_fraction * ring_w_fit:
                reason[i] = "blurred"
            elif math.hypot(*(ci[i] - co_[i])) > 0.05 + 0.02 * k_fit + (0.1 if inner_only else 0.0):
                # (a contour centre is good to ~0.1 px, the fits' to ~0.01 px)
                reason[i] = "not concentric"
    unit = np.array([w.unit for w in wins])
    origin = np.array([w.origin for w in wins])
    if inner_only:
        p_in, cov_in, _ = _intensity_fits(wins, fits.params[0::per], reason)
        # (the centres' derivatives are not needed here: the cone without its finite differences)
        c_n, _, mix = _cone_choice(p_in, origin, unit, np.zeros((n, 2)), np.full((n, 2, 2), np.inf), reason, prior,
                                   cone_centres(p_in, origin, unit, derivatives=False))
        cov_n = cov_in + mix
    elif mode == "cone":
        c_n, cov_n = _cone_centres(wins, fits, reason, origin, unit, starts, counts, prior, cfg.outer_fit_harmonics)
    elif mode == "pole" and cfg.intensity_fit and cfg.outer_fit_harmonics is not None and any(w.outer_band is not None for w in wins):
        c_n, cov_n = _pole_by_intensity(wins, fits, axe, ci, co_, reason, starts, counts, cfg.outer_fit_harmonics)
    else:
        c_n, L = _centres_and_derivatives(mode, fits, axe, ci, co_, reason)
        cov_n = _edge_covariances(wins, reason, fits, L, starts, counts)
    # Back to pixels (all centres, inner and outer ellipse centres in one call).
    pts = origin[:, None] + unit[:, None, None] * np.stack([c_n, ci, co_], axis=1)  # (n, 3, 2)
    if intr is not None:
        px = project_normalized(intr, pts.reshape(-1, 2)).reshape(n, 3, 2)
        Jp = np.array([[intr.fx, intr.skew], [0.0, intr.fy]]) @ distort_jacobian(intr, pts[:, 0])
        cov = (unit**2)[:, None, None] * Jp @ cov_n @ np.swapaxes(Jp, 1, 2)
        scale_px = unit * np.sqrt(np.abs(np.linalg.det(Jp)))
    else:
        px = pts
        cov = (unit**2)[:, None, None] * cov_n
        scale_px = unit
    if mode != "none":
        # the bias correction's own limit (a floor the fits' residuals cannot show): a share of the correction
        corr2 = np.sum((px[:, 0] - px[:, 1]) ** 2, axis=1)
        floor2 = np.minimum(_CORRECTION_FLOOR**2 * np.where(np.isfinite(corr2), corr2, 0.0), _CORRECTION_FLOOR_MAX_PX**2)
        cov = cov + floor2[:, None, None] * np.eye(2)
    finite = np.all(np.isfinite(px[:, 0]), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    outside = _centre_outside(px, cov, axe[0::per], scale_px, img.shape, cfg.ring_ratio, inner_only) & finite
    found = []
    for i, w in enumerate(wins):
        if reason[i] is None and not finite[i]:
            reason[i] = "fit"
        if reason[i] is None and outside[i]:
            reason[i] = REASON_OUTSIDE
        if reason[i] is None and w.structure > MAX_MISFIT:
            reason[i] = REASON_MISFIT
        if reason[i] is not None:
            rej.append((w.c0, reason[i]))
            continue
        ax_i = axe[per * i]
        found.append(_Found(px[i, 0], cov[i], float(np.sqrt(ax_i[0] * ax_i[1]) * scale_px[i]), px[i, 1], px[i, 2],
                            ax_i * scale_px[i], w.spread, w.misfit))
    return found, rej


REASON_OUTSIDE = "centre outside its ellipses"
REASON_MISFIT = "residual structure"
MAX_MISFIT = 25.0  # structured variance inflation (σ × 5 beyond the pixel-level χ²) beyond which a fit is rejected
# σ floor of a bias-corrected centre per axis: 5 % of the correction |c - c_inner|, at most 0.004 px. On
# noise-free independent renders (markers.robustness) the corrected centres are off by 0.002-0.006 px RMS per
# axis, an error the fits' residuals cannot show (on the twin's renders 0.0003-0.001 px). docs/uncertainty.md.
_CORRECTION_FLOOR, _CORRECTION_FLOOR_MAX_PX = 0.05, 0.004


def _centre_outside(px, cov, axes_fit, scale_px, shape, ring_ratio, contour_outer) -> np.ndarray:
    """Which corrected centres ``px[:, 0]`` leave their own ellipses (``px[:, 1]`` inner, ``px[:, 2]``
    outer centre, pixels) farther than the perspective-bias model allows, or the image.

    For concentric circles of radii ``r`` and ``k r`` the ellipse centres are displaced from the
    image of the true centre by ``b`` and (to first order) ``k² b``, so the correction
    ``|c - c_in|`` is about ``|c_out - c_in| / (k² - 1)``. Allowed: three times that, plus 5 σ
    of the centre, plus 0.05 px (0.1 px more when the outer centre is a contour's, tracking mode);
    and never beyond half the inner ellipse's minor semi-axis. A centre beyond is a fit that
    failed (e.g. a ring with extra code bands whose pencil is not the marker's).
    """
    n = px.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    c, ci, co = px[:, 0], px[:, 1], px[:, 2]
    H, W = shape[:2]
    d = np.linalg.norm(c - ci, axis=1)
    sig = np.sqrt(np.clip(np.trace(cov, axis1=1, axis2=2), 0.0, None))
    sep = np.linalg.norm(co - ci, axis=1)
    allowed = 3.0 * sep / (ring_ratio**2 - 1.0) + 5.0 * sig + 0.05 + (0.1 if contour_outer else 0.0)
    minor = axes_fit[:, 1] * scale_px
    out = (d > allowed) | (d > 0.5 * minor)
    out |= (c[:, 0] < -0.5) | (c[:, 1] < -0.5) | (c[:, 0] > W - 0.5) | (c[:, 1] > H - 0.5)
    return out


def _edge_covariances(wins, reason, fits, L, starts, counts, record: bool = True) -> np.ndarray:
    """Covariances ``(n, 2, 2)`` (fit units) of centres with derivatives ``L`` ``(n, 2, 10)`` w.r.t. the
    (inner, outer) fit parameters of each window (zero for rejected windows): the pixel noise propagated
    through the gradient fits, inflated where the fits' own residuals say more (:func:`_gradient_jackknife`,
    :func:`_misfit_factor`). ``record``: the inflation is the centre's (``_Window.misfit``); False where the
    covariance only weighs the cone's two solutions."""
    n = len(wins)
    # Sensitivities of every line, projected onto the centre: P = L_edge G⁻¹ per fit.
    P = np.einsum("skj,sji->ski", L.reshape(n, 2, 2, 5).transpose(0, 2, 1, 3).reshape(2 * n, 2, 5), fits.inv)
    tx_all, ty_all = fits.sensitivity(P)  # the sign of -G⁻¹ does not matter
    cov_n = np.zeros((n, 2, 2))
    for i, w in enumerate(wins):
        if reason[i] is None:
            sl = [slice(starts[j], starts[j] + counts[j]) for j in (2 * i, 2 * i + 1)]
            cov_n[i] = _centre_covariance([(tx_all[:, q], ty_all[:, q]) for q in sl],
                                          [ln[:2] for ln in w.lines], w.A, w.win, w.noise, w.scale, w.full)
    live = np.array([r is None for r in reason])
    if np.any(live):
        f = _misfit_factor(_gradient_jackknife(fits, L), cov_n)
        for i in np.flatnonzero(live):
            if record:
                wins[i].misfit = max(wins[i].misfit, float(f[i]))
            cov_n[i] *= f[i]
    return cov_n


def _misfit_factor(V, cov) -> np.ndarray:
    """Variance inflation ``(n,)`` of centres whose model covariance is ``cov`` and whose covariance from the
    fits' own residuals is ``V`` (both ``(n, 2, 2)``): ``max(1, ½ tr(cov⁻¹ V))``, 1 where either is unusable."""
    good = np.all(np.isfinite(V), axis=(1, 2)) & np.all(np.isfinite(cov), axis=(1, 2)) & (np.linalg.det(cov) > 0)
    f = np.ones(V.shape[0])
    if np.any(good):
        f[good] = np.maximum(1.0, 0.5 * np.einsum("nij,nji->n", np.linalg.inv(cov[good]), V[good]))
    return f


def _gradient_jackknife(fits, L, sectors: int = SECTORS) -> np.ndarray:
    """Covariances ``(n, 2, 2)`` of the centres with derivatives ``L`` ``(n, 2, 10)`` w.r.t. the (inner, outer)
    dual-conic fits ``2i, 2i + 1``, from the fits' own residuals: the delete-a-group jackknife over antipodal
    sector pairs of both edges (:func:`.edgefit.grouped_covariance`; why pairs and sectors:
    :func:`.edgefit.residual_centre_covariance`). Leaving the lines of group ``g`` out of a fit moves its
    parameters by ``(G - G_g)⁻¹ Σ_g w m e`` (``e`` the algebraic residuals, exact: the fit is linear)."""
    x, y, _, _, w, _, l1, l2, l3, m, e = fits.lines
    S = fits.params.shape[0]
    n, Gn = S // 2, sectors // 2
    cen, _, _, _ = ellipses_from_conics(fits.conic)
    # The lines of pixels off the edge are offset from its tangents by their distance to it: a residual of the
    # edge profile, not of the edge, which cancels across the profile but not within a sector of a pixel
    # lattice. Removed (regressed per fit on 2 (C* l)_3 × the pixel's distance to the fitted conic) first.
    p = np.repeat(fits.params.T, np.bincount(fits.seg, minlength=S), axis=1)
    f3 = 0.5 * (p[3] * l1 + p[4] * l2) + l3
    C = fits.conic[fits.seg]
    Qv = (C[:, 0, 0] * x * x + 2 * C[:, 0, 1] * x * y + C[:, 1, 1] * y * y + 2 * C[:, 0, 2] * x + 2 * C[:, 1, 2] * y + C[:, 2, 2])
    gx = 2 * (C[:, 0, 0] * x + C[:, 0, 1] * y + C[:, 0, 2])
    gy = 2 * (C[:, 0, 1] * x + C[:, 1, 1] * y + C[:, 1, 2])
    t = 2.0 * f3 * Qv / np.maximum(np.hypot(gx, gy), 1e-300)
    alpha = np.bincount(fits.seg, weights=w * e * t, minlength=S) / np.maximum(np.bincount(fits.seg, weights=w * t * t, minlength=S), 1e-300)
    e = e - alpha[fits.seg] * t
    key = fits.seg * Gn + sector_groups(x, y, cen, fits.seg, sectors)
    K = S * Gn
    mw = m * w
    Gs = np.empty((K, 5, 5))
    Ss = np.empty((K, 5))
    for a in range(5):
        Ss[:, a] = np.bincount(key, weights=mw[a] * e, minlength=K)
        for b in range(a, 5):
            Gs[:, a, b] = Gs[:, b, a] = np.bincount(key, weights=mw[a] * m[b], minlength=K)
    used = (np.bincount(key, minlength=K) > 0).reshape(S, Gn)
    Gs, Ss = Gs.reshape(S, Gn, 5, 5), Ss.reshape(S, Gn, 5)
    Gt = Gs.sum(axis=1)
    Gout = Gt[:, None] - Gs + 1e-12 * np.eye(5) * np.diagonal(Gt, axis1=1, axis2=2)[:, None, None, :]
    ok = np.all(np.isfinite(Gout), axis=(2, 3)) & (np.abs(np.linalg.det(Gout)) > 0) & used
    dp = np.zeros((S, Gn, 5))
    dp[ok] = np.linalg.solve(Gout[ok], Ss[ok][..., None])[..., 0]
    dp = dp.reshape(n, 2, Gn, 5)
    delta = np.einsum("nik,ngk->ngi", L[:, :, :5], dp[:, 0]) + np.einsum("nik,ngk->ngi", L[:, :, 5:], dp[:, 1])
    V, _ = grouped_covariance(delta, ok.reshape(n, 2, Gn)[:, 0] & ok.reshape(n, 2, Gn)[:, 1])
    return V


def _centres_and_derivatives(mode, fits, axe, ci, co_, reason):
    """Centres ``(n, 2)`` of the ``"pole"``, ``"r2"`` and ``"none"`` modes and their derivatives ``L``
    ``(n, 2, 10)`` w.r.t. the (inner, outer) dual-conic parameters of each window (fit units)."""
    n = ci.shape[0]
    L = np.zeros((n, 2, 10))
    if mode == "pole":
        c_n, L, ok_p = pencil_centres_jacobian(fits.params[0::2], fits.params[1::2])
        for i in np.flatnonzero(~ok_p):
            reason[i] = reason[i] or "fit"
    elif mode == "r2":
        a2, b2 = axe[0::2, 0] * axe[0::2, 1], axe[1::2, 0] * axe[1::2, 1]
        wi, wo = b2 / (b2 - a2), -a2 / (b2 - a2)
        c_n = wi[:, None] * ci + wo[:, None] * co_
        L[:, :, 3:5] = 0.5 * wi[:, None, None] * np.eye(2)  # ellipse centre = (p_4, p_5) / 2
        L[:, :, 8:10] = 0.5 * wo[:, None, None] * np.eye(2)
    else:
        c_n = ci
        L[:, :, 3:5] = 0.5 * np.eye(2)
    return c_n, L


def _intensity_fits(wins, params, reason):
    """The inner edge of every window with a band, refitted by :func:`.edgefit.fit_flat_and_shaded`
    from its gradient fit ``params`` ``(n, 5)``.

    Returns dual-conic parameters ``(n, 5)`` of the inner edges (the gradient fit where there was no
    intensity fit), their ellipse-centre covariances ``(n, 2, 2)`` (fit units; zero where not
    refitted) and ``(n,)`` whether the window was refitted. A failed fit rejects the window (``"fit"``).
    """
    n = len(wins)
    p = params.copy()
    cov = np.zeros((n, 2, 2))
    done = np.zeros(n, bool)
    use = [i for i, w in enumerate(wins) if w.band is not None and reason[i] is None]
    if not use:
        return p, cov, done
    conic0, ok0 = point_conic_params(p[use])
    bands = [wins[i].band for i in use]
    seg = np.repeat(np.arange(len(use)), [b[0].size for b in bands])
    x, y, val = (np.concatenate([b[j] for b in bands]) for j in range(3))
    noise = np.array([wins[i].noise for i in use])
    dot, ring = (np.array([wins[i].levels[j] for i in use]) for j in (0, 1))
    sigma = np.array([wins[i].spread / np.sqrt(2.0 * np.pi) / wins[i].r_in_px for i in use])
    # The flat model and the shaded one (a brightness gradient across the marker, e.g. vignetting): the flat
    # one is kept unless the data show the shading (:func:`_shading_matters`); the shading's two more
    # parameters cost ~30 % in σ where there is none, and an ignored one moves the centre unseen. Both, and
    # the residual covariance of both, from the flat fit and one more pass (:func:`.edgefit.fit_flat_and_shaded`).
    both = fit_flat_and_shaded(x, y, val, seg, noise, conic0, ring, dot - ring, sigma)
    ef_s, ef_f = both.shaded, both.flat
    shaded, bias, d2 = _shading_matters(ef_f, ef_s, np.maximum(ef_s.chi2, 1.0))
    if _image_shaded(d2):  # the image as a whole shows a brightness gradient: every marker takes the shaded fit
        shaded = ef_s.ok.copy()
    if np.any(shaded):  # the shaded model kept: a second Newton step (the first leaves ~6 % of its shift)
        both = refine_shaded(both, shaded, x, y, val, seg, noise)
        ef_s = both.shaded
        shaded &= ef_s.ok
    V = np.where(shaded[:, None, None], both.shaded_residual_cov, both.flat_residual_cov)
    cov_noise = np.where(shaded[:, None, None], ef_s.centre_cov, ef_f.centre_cov)
    flat = ~shaded
    V[flat] += bias[flat]
    cov_noise[flat] += bias[flat]
    ok = np.where(shaded, ef_s.ok, ef_f.ok) & ok0
    dual = np.where(shaded[:, None], ef_s.dual_params(), ef_f.dual_params())
    chi2 = np.where(np.isfinite(ef_s.chi2), ef_s.chi2, np.inf)
    # the covariance of the pixel noise, inflated where the fit's own residuals say more
    f = _misfit_factor(V, cov_noise)
    for j, i in enumerate(use):
        if ok[j]:
            p[i], cov[i], done[i] = dual[j], cov_noise[j] * f[j], True
            wins[i].misfit = float(f[j])
            wins[i].structure = float(f[j] / max(chi2[j], 1.0))
        else:
            reason[i] = "fit"
    return p, cov, done


_SHADING_D2 = 13.8  # χ²₂ at 99.9 %: the shading is kept where the two centres differ beyond this


def _shading_matters(flat, shaded, misfit) -> np.ndarray:
    """Which intensity fits need the shading ``(S,)`` bool: the centres of the flat and the shaded fit differ
    by ``Δ``, whose covariance where there is no shading is ``V_shaded - V_flat`` (the shaded estimate is
    efficient under either, the flat one only without shading: Hausman's test), times ``misfit`` ``(S,)``
    (the variance inflation the residuals show: a profile the model misfits moves both fits apart too);
    shading where ``d² = Δᵀ (V_shaded - V_flat)⁻¹ Δ / misfit > 13.8`` (χ²₂, 99.9 %). Returns that ``(S,)``,
    the covariance ``(S, 2, 2)`` to add to a flat centre for the shading the test may have missed, and ``d²``
    ``(S,)`` (inf where not computable; :func:`_image_shaded` pools them)."""
    d = flat.centre - shaded.centre
    Vd = (shaded.centre_cov - flat.centre_cov) * np.asarray(misfit)[:, None, None] + 1e-30 * np.eye(2)
    good = np.all(np.isfinite(Vd), axis=(1, 2)) & np.all(np.isfinite(d), axis=1) & (np.linalg.det(Vd) > 0)
    d2 = np.full(d.shape[0], np.inf)
    d2[good] = np.einsum("si,sij,sj->s", d[good], np.linalg.inv(Vd[good]), d[good])
    # below the threshold the flat centre may still carry some of Δ: its shrunk square (James-Stein,
    # max(0, 1 - 2/d²) Δ Δᵀ) joins the flat fit's covariance
    keep = np.where(good & (d2 > 2.0), 1.0 - 2.0 / np.where(good & (d2 > 2.0), d2, 1.0), 0.0)
    bias = keep[:, None, None] * np.einsum("si,sj->sij", np.where(good[:, None], d, 0.0), np.where(good[:, None], d, 0.0))
    return (d2 > _SHADING_D2) & shaded.ok, bias, d2


_IMAGE_SHADING_P = 1e-3  # the image-wide test's false-alarm rate (χ²₂ₘ at 99.9 %)


def _image_shaded(d2) -> bool:
    """Whether the markers of one image together show shading: the sum of their Hausman ``d²`` (:func:`_shading_matters`,
    each χ²₂ without shading) beyond χ²₂ₘ at 99.9 % for ``m`` markers (two or more).

    Vignetting and uneven light are smooth over the image: every marker sees a gradient, most too weak for its
    own test (a printed ring grid at 30 % vignetting: 13-21 of 35 beyond it, the rest a few σ short and left
    with a bias the flat fit cannot show — 0.0199 px RMS against 0.0171 px with the shaded fit everywhere,
    docs/uncertainty.md). Pooled, the markers' tests find it; where there is none (the twin's frames, every
    condition of the robustness set but the vignetted ones) the sum stays at its χ²₂ₘ (mean ``d²`` 0.4-2.8)."""
    d2 = np.asarray(d2)[np.isfinite(d2)]
    return d2.size >= 2 and float(d2.sum()) > float(chdtri(2.0 * d2.size, _IMAGE_SHADING_P))


def _cone_centres(wins, fits, reason, origin, unit, starts, counts, prior, harmonics=None):
    """Default centres (``bias_correction="cone"``): the inner cone's solutions weighted by the pencil.

    The inner conic is the intensity fit where there is one (:func:`_intensity_fits`), else the
    gradient fit. The pencil of that conic with the outer edge (:func:`_outer_pencils`) weighs the
    solutions (:func:`_cone_choice`), or the predicted normals alone do. The centre's covariance is the
    intensity fit's own, or the propagated one of the gradient fit, plus the solution spread.
    Returns centres ``(n, 2)`` and covariances ``(n, 2, 2)``, fit units.
    """
    p_in, cov_in, done = _intensity_fits(wins, fits.params[0::2], reason)
    cones = cone_centres(p_in, origin, unit)  # (the weighting and the outer fit's gate both use them)
    if prior is not None and np.all(done) and np.all(np.isfinite(prior[0])):
        # Predicted normals decide alone: the two solutions' normals are 2 × tilt apart, and where that is
        # below the prior's σ their centres differ by less than the bias of a nearly frontal view.
        c_p, cov_p = np.zeros((len(wins), 2)), np.full((len(wins), 2, 2), np.inf)
    else:
        c_p, cov_p = _outer_pencils(wins, fits, reason, p_in, cov_in, done, cones, starts, counts, harmonics)
    c_n, L, mix = _cone_choice(p_in, origin, unit, c_p, cov_p, reason, prior, cones)
    if not np.all(done):
        rest = [r if not d else "skip" for r, d in zip(reason, done)]  # windows left to the gradient fits
        cov_in = np.where(done[:, None, None], cov_in, _edge_covariances(wins, rest, fits, L, starts, counts))
    return c_n, cov_in + mix


def _outer_pencils(wins, fits, reason, p_in, cov_in, done, cones, starts, counts, harmonics, with_refit=False):
    """Pencil centres ``(n, 2)`` of the inner conics ``p_in`` with the outer edges, and the covariances
    ``(n, 2, 2)`` of the outer edges' part (fit units), for :func:`_cone_choice`. ``cones``: the result of
    :func:`.conic.cone_centres` for ``p_in``.

    The cone solutions are functions of ``p_in`` too, so its noise moves them and the pencil nearly alike
    (what separates them is ``(inner − outer centre) / (k² − 1)``); the choice is limited by the outer
    edge. That edge is the intensity fit with the textured-metal model (:func:`.edgefit.fit_textured_edges`)
    where its window has the band and the two solutions differ by more than a quarter of the inner σ,
    else its gradient fit (with that fit's propagated pixel noise).
    """
    n = len(wins)
    p_out = fits.params[1::2].copy()
    c_p, L_p, ok_p = pencil_centres_jacobian(p_in, p_out)
    L_o = L_p.copy()
    L_o[:, :, :5] = 0.0
    cov_p = np.zeros((n, 2, 2))
    refit = np.zeros(n, bool)
    has_band = [w.outer_band is not None for w in wins]
    if any(has_band):
        if cones is None:  # (the pole itself: every window with a band)
            sep2, sig2, ok_c = np.ones(n), np.zeros(n), np.ones(n, bool)
        else:
            cc, _, ok_c, _ = cones
            sep2 = np.sum((cc[:, 0] - cc[:, 1]) ** 2, axis=1)
            sig2 = np.trace(cov_in, axis1=1, axis2=2) / 2
        use = [i for i in range(n) if has_band[i] and reason[i] is None and ok_p[i] and ok_c[i] and done[i]
               and sep2[i] > 0.0625 * sig2[i]]
        if use:
            conic0, ok0 = point_conic_params(p_out[use])
            bands = [wins[i].outer_band for i in use]
            seg = np.repeat(np.arange(len(use)), [b[0].size for b in bands])
            x, y, val = (np.concatenate([b[j] for b in bands]) for j in range(3))
            ring, metal = (np.array([wins[i].levels[j] for i in use]) for j in (1, 2))
            sigma = np.array([wins[i].spread / np.sqrt(2.0 * np.pi) / wins[i].r_in_px for i in use])
            nz = np.array([wins[i].noise for i in use])
            ef = fit_textured_edges(x, y, val, seg, nz, conic0, ring, metal - ring,
                                    sigma, harmonics=harmonics, iterations=2)  # 1-6 steps: the same centres to 1e-5 px
            good = ef.ok & ok0
            if with_refit:  # (the pole: this edge's centre is in the result, so is what its residuals say)
                V, c0_ = residual_centre_covariance(ef, x, y, val, seg, nz, textured=(conic0, harmonics, 1))
                # its noise covariance times the jackknife's inflation, as the inner edge's (conic_cov is χ²-inflated:
                # undone). The χ² also counts misfits that cancel in the centre; with it kept as a floor the code-band
                # rings' σ was 1.4× too large (z 0.70 per axis).
                infl = _misfit_factor(V, c0_) / np.maximum(ef.chi2, 1.0)
                ef = EdgeFits(ef.params, ef.centre, ef.centre_cov, ef.chi2, ef.ok,
                              ef.conic_cov * infl[:, None, None], ef.normal_matrix)
            if np.any(good):
                gi = np.asarray(use)[good]
                dual, Dj = _dual_params_jacobian(ef.params[good, :5])
                c_g, L_g, ok_g = pencil_centres_jacobian(p_in[gi], dual)
                Lo = L_g[:, :, 5:] @ Dj  # d pencil / d outer point conic
                cov_g = Lo @ ef.conic_cov[good] @ np.swapaxes(Lo, 1, 2)
                fine = ok_g & np.all(np.isfinite(cov_g), axis=(1, 2))
                gi = gi[fine]
                c_p[gi], cov_p[gi], refit[gi] = c_g[fine], cov_g[fine], True
    for i in np.flatnonzero(~ok_p):
        reason[i] = reason[i] or "fit"
    rest = [r if not f else "skip" for r, f in zip(reason, refit)]
    if with_refit:
        return c_p, cov_p, refit
    if not np.all(refit):
        cov_p = np.where(refit[:, None, None], cov_p, _edge_covariances(wins, rest, fits, L_o, starts, counts, record=False))
    return c_p, cov_p


def _pole_by_intensity(wins, fits, axe, ci, co_, reason, starts, counts, harmonics):
    """Pole centres ``(n, 2)`` and covariances ``(n, 2, 2)`` (fit units) from the intensity fits of both edges:
    the inner edge by :func:`_intensity_fits`, the outer one with the textured metal beyond it modelled
    (:func:`_outer_pencils`). The gradient fit of the outer edge is pulled by a textured background, and the
    pole weighs the outer centre by ``1/(k² - 1)`` (a third for ``k = 2``). Where a window has no bands, the
    gradient fits' pole. The covariance: the outer edge's part through the pencil, plus the inner centre's
    ``(k²/(k² - 1))²`` times (the pencil moves with the inner centre by that gain, to first order)."""
    c_n, L = _centres_and_derivatives("pole", fits, axe, ci, co_, reason)
    p_in, cov_in, done = _intensity_fits(wins, fits.params[0::2], reason)
    c_p, cov_p, refit = _outer_pencils(wins, fits, reason, p_in, cov_in, done, None, starts, counts, harmonics,
                                       with_refit=True)
    use = refit & done
    k2 = (axe[1::2, 0] * axe[1::2, 1]) / np.maximum(axe[0::2, 0] * axe[0::2, 1], 1e-300)
    gain2 = (k2 / np.maximum(k2 - 1.0, 1e-9)) ** 2
    rest = [r if not u else "skip" for r, u in zip(reason, use)]
    cov_n = _edge_covariances(wins, rest, fits, L, starts, counts) if not np.all(use) else np.zeros((len(wins), 2, 2))
    c_n = np.where(use[:, None], c_p, c_n)
    cov_n = np.where(use[:, None, None], gain2[:, None, None] * cov_in + cov_p, cov_n)
    return c_n, cov_n


def _dual_params_jacobian(c5: np.ndarray, step: float = 1e-7):
    """Dual-conic parameters ``(n, 5)`` of point conics ``(n, 5)`` and their Jacobian ``(n, 5, 5)`` (central differences)."""
    n = c5.shape[0]
    h = step * np.maximum(1.0, np.abs(c5))
    Q = np.repeat(c5[:, None], 11, axis=1)
    Q[:, 1:6][:, np.arange(5), np.arange(5)] += h
    Q[:, 6:][:, np.arange(5), np.arange(5)] -= h
    d = dual_conic_params(Q.reshape(-1, 5)).reshape(n, 11, 5)
    return d[:, 0], np.swapaxes((d[:, 1:6] - d[:, 6:]) / (2 * h[..., None]), 1, 2)


def _cone_choice(p_in, origin, unit, c_pencil, cov_pencil, reason, prior=None, cones=None):
    """Centres from the inner conic's calibrated cone, the plane solution weighted by the pencil centre.

    Each of the two plane solutions of :func:`.conic.cone_centres` gives a centre
    ``c_s``; one is exact. The pencil centre ``c_p`` (covariance ``Σ_p``) says
    which: the weights are the posterior probabilities ``w_s ∝ exp(-½ |c_p - c_s|²_Σp)``
    and the centre is ``Σ w_s c_s``, whose covariance gains the spread of the two
    solutions, ``Σ w_s (c_s - c̄)(c_s - c̄)ᵀ``. Where the data cannot tell the
    solutions apart they are ``2 × bias`` apart at most, so the result stays
    within the bias of the better one; the noise is that of the inner ellipse.

    ``prior`` ``(normals (n, 3) camera frame or NaN rows, σ rad)``: predicted plane normals (the
    tracker knows the sample's pose); each solution's weight gains ``exp(-½ (angle to the prior / σ)²)``.
    At a 45° tilt the two solutions' normals are ~90° apart, so even a rough prior decides.
    ``cones``: :func:`.conic.cone_centres` of ``p_in`` where the caller has it already (its Jacobians None:
    ``L`` is left zero).

    Returns
    -------
    centres (n, 2), L (n, 2, 10) derivatives w.r.t. the (inner, outer) parameters, mix (n, 2, 2), all fit units.
    """
    n = p_in.shape[0]
    cc, Jc, ok, nrm = cone_centres(p_in, origin, unit) if cones is None else cones
    for i in np.flatnonzero(~ok):
        reason[i] = reason[i] or "fit"
    d = c_pencil[:, None] - cc  # (n, 2, 2)
    if np.all(np.isinf(cov_pencil)):  # no pencil (a prior alone decides)
        m2 = np.zeros(d.shape[:2])
    else:
        S = cov_pencil + 1e-18 * np.eye(2)
        m2 = np.einsum("nsi,nij,nsj->ns", d, np.linalg.inv(S), d)
    if prior is not None:
        pn, sig = prior
        pn = pn / np.linalg.norm(pn, axis=1, keepdims=True)
        ang = np.arccos(np.clip(np.einsum("nsi,ni->ns", nrm, pn), -1.0, 1.0))
        m2 = m2 + np.where(np.isfinite(ang), (ang / sig) ** 2, 0.0)
    m2 -= m2.min(axis=1, keepdims=True)
    wts = np.exp(-0.5 * m2)
    wts /= wts.sum(axis=1, keepdims=True)
    c = np.einsum("ns,nsi->ni", wts, cc)
    L = np.zeros((n, 2, 10))
    if Jc is not None:
        L[:, :, :5] = np.einsum("ns,nsij->nij", wts, Jc)
    dc = cc - c[:, None]
    mix = np.einsum("ns,nsi,nsj->nij", wts, dc, dc)
    bad = ~ok
    c[bad], L[bad], mix[bad] = c_pencil[bad], 0.0, 0.0
    return c, L, mix

def effective_bias_correction(cfg: DetectorConfig, intrinsics) -> str:
    """The correction that runs: ``cfg.bias_correction``, except that ``"cone"`` needs a calibrated
    camera and becomes ``"pole"`` without intrinsics. The pole (pencil of the two conics) is exact
    for an undistorted image: on a pinhole camera it removes the bias (80 px, 45°: 0.038 px ->
    0.003 px, docs/uncertainty.md); with lens distortion and no intrinsics the ellipses are not
    exact conics and it can hurt — pass the intrinsics or choose ``"none"``."""
    mode = cfg.bias_correction
    return "pole" if mode == "cone" and intrinsics is None else mode


def _collect(img, cands, rej, cfg, intr, normals=None, tracking=False) -> MarkerDetections:
    found, rej2 = _refine_all(img, cands, cfg, intr, normals, tracking)
    rej_uv = [r[0] for r in rej] + [r[0] for r in rej2]
    rej_why = [r[1] for r in rej] + [r[1] for r in rej2]
    # Two detections of one marker (from two thresholds or windows) -> keep the first.
    uv = np.array([f.uv for f in found]).reshape(-1, 2)
    radius = np.array([f.radius for f in found])
    close = np.hypot(*(uv[:, None] - uv[None]).transpose(2, 0, 1)) < 0.5 * np.minimum(radius[:, None], radius[None])
    kept = np.zeros(len(found), dtype=bool)
    for i in range(len(found)):
        kept[i] = not np.any(close[i] & kept)
    keep = [f for f, k in zip(found, kept) if k]
    n = len(keep)
    return MarkerDetections(
        uv=np.array([f.uv for f in keep]).reshape(n, 2),
        cov=np.array([f.cov for f in keep]).reshape(n, 2, 2),
        radius_px=np.array([f.radius for f in keep]).reshape(n),
        inner_uv=np.array([f.inner for f in keep]).reshape(n, 2),
        outer_uv=np.array([f.outer for f in keep]).reshape(n, 2),
        axes_px=np.array([f.axes for f in keep]).reshape(n, 2),
        edge_spread_px=np.array([f.spread for f in keep]).reshape(n),
        rejected_uv=np.array(rej_uv, dtype=np.float64).reshape(-1, 2),
        rejected_reason=tuple(rej_why),
        bias_correction=effective_bias_correction(cfg, intr),
        misfit=np.array([f.misfit for f in keep]).reshape(n),
    )


# --------------------------------------------------------------------------- public API
def detect_markers(image, *, intrinsics: Intrinsics | None = None, config: DetectorConfig = DetectorConfig()) -> MarkerDetections:
    """Find CCC markers in a full frame and measure their bias-corrected centres.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float32
        Grey-scale image (bright disk inside a dark ring on a brighter background).
    intrinsics : Intrinsics, optional
        Lens model of the camera; with it the ellipses are fitted in undistorted
        normalised coordinates (exact conics) and the centre is mapped back to pixels.
    config : DetectorConfig

    Returns
    -------
    MarkerDetections
    """
    img = _as_image(image)
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (img.shape[1], img.shape[0]):
        raise ShapeError(
            f"image is {img.shape[1]}×{img.shape[0]} px but the intrinsics are for {intrinsics.width}×{intrinsics.height}"
        )
    s = int(config.coarse)
    H, W = img.shape
    if s > 1:
        small = cv2.resize(img, (W // s, H // s), interpolation=cv2.INTER_AREA)
    else:
        small = img
    bg = _background(small, 32)
    thr = bg * np.float32(config.dark_fraction)
    small32 = small if small.dtype == np.float32 else small.astype(np.float32)
    cands, rej = _candidates((small32 < thr).astype(np.uint8), float(s), config)
    if config.faint_fraction is not None:
        # A ring that blur keeps above the dark threshold is marker-shaped only at the looser level: too
        # blurred to measure (its edges overlap), so it is rejected as such instead of silently missed.
        faint, _ = _candidates((small32 < bg * np.float32(config.faint_fraction)).astype(np.uint8), float(s), config)
        seen = np.array([c["centre"] for c in cands] + [r[0] for r in rej]).reshape(-1, 2)
        for c in faint:
            r = float(np.sqrt(np.prod(c["outer_axes"])))
            if seen.size == 0 or np.min(np.linalg.norm(seen - c["centre"], axis=1)) > r:
                rej.append((c["centre"], "blurred"))
    return _collect(img, cands, rej, config, intrinsics)


def track_markers(image, predicted_uv, *, search_px: float = 20.0, diameter_px=None,
                  intrinsics: Intrinsics | None = None, normals=None,
                  config: DetectorConfig = DetectorConfig()) -> MarkerDetections:
    """Tracking mode: look for one marker near each predicted position only.

    Markers of 24 px and more are measured on a lattice of their window's pixels
    (``config.track_sampling_px``; ``DetectorConfig(track_sampling_px=None)`` uses every pixel,
    as :func:`detect_markers` does), which keeps the time per marker near a 20 px marker's.

    Parameters
    ----------
    image : (H, W) uint8, uint16 or float32
    predicted_uv : (n, 2) float
        Predicted centres, px.
    search_px : float
        How far a marker may be from its prediction, px.
    diameter_px : float or (n,) float, optional
        Expected inner-disk diameters, px (sets the window; default ``config.max_diameter_px / 4``).
    intrinsics : Intrinsics, optional
    normals : (n, 3) float, optional
        Predicted plane normals of the markers in the camera frame (from the tracked pose; NaN rows:
        unknown). With intrinsics and the default ``bias_correction="cone"`` they pick which of the
        inner conic's two plane solutions holds the centre (σ = 10°), where pixel noise alone cannot.

    Returns
    -------
    MarkerDetections
        At most one marker per prediction, in prediction order among those found;
        predictions with no acceptable marker appear in ``rejected``.
    """
    img = _as_image(image)
    pred = np.asarray(predicted_uv, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(pred)):
        raise ShapeError("predicted_uv: contains NaN or infinite values")
    d = np.broadcast_to(np.asarray(config.max_diameter_px / 4 if diameter_px is None else diameter_px, float), (pred.shape[0],))
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != (pred.shape[0], 3):
            raise ShapeError(f"normals: expected shape ({pred.shape[0]}, 3) to match predicted_uv, got {normals.shape}")
    H, W = img.shape
    cands, rej, cand_normals = [], [], []
    for j, ((u, v), dd) in enumerate(zip(pred, d)):
        half = int(np.ceil(0.5 * dd * config.ring_ratio * 1.3 + search_px + 3))
        x0, y0 = max(0, int(u) - half), max(0, int(v) - half)
        x1, y1 = min(W, int(u) + half + 1), min(H, int(v) + half + 1)
        if x1 - x0 < 8 or y1 - y0 < 8:
            rej.append((np.array([u, v]), "border"))
            continue
        win = img[y0:y1, x0:x1]
        border = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]]).astype(np.float32)
        level = np.float32(_median(border))
        # The window is searched at the lowest resolution (powers of 2) at which the disk still spans >= 20 px.
        sc = 1
        while dd >= 40 * sc:
            sc *= 2
        if sc > 1:  # (a whole number of sc × sc blocks: OpenCV's fast path)
            nx, ny = (x1 - x0) // sc, (y1 - y0) // sc
            win = cv2.resize(win[: ny * sc, : nx * sc], (nx, ny), interpolation=cv2.INTER_AREA)
        cs, rs = _candidates((win < np.float32(config.dark_fraction) * level).view(np.uint8), sc, config, offset=(x0, y0))
        if not cs and config.faint_fraction is not None:  # a ring blurred above the dark level (detect_markers)
            thr = np.float32(config.faint_fraction) * level
            faint, _ = _candidates((win < thr).view(np.uint8), sc, config, offset=(x0, y0))
            if faint:
                rs = [(faint[0]["centre"], "blurred")]
        if not cs:
            rej.append((np.array([u, v]), rs[0][1] if rs else "not found"))
            continue
        best = min(cs, key=lambda c: math.hypot(c["centre"][0] - u, c["centre"][1] - v))
        if math.hypot(best["centre"][0] - u, best["centre"][1] - v) > search_px + 2:
            rej.append((np.array([u, v]), "not found"))
            continue
        cands.append(best)
        if normals is not None:
            cand_normals.append(normals[j])
    return _collect(img, cands, rej, config, intrinsics, None if normals is None else np.reshape(cand_normals, (-1, 3)),
                    tracking=True)


def detections_from_results(camera_names, results) -> Detections:
    """Per-camera :class:`MarkerDetections` -> the tracker's :class:`~finepose.camera.Detections`.

    Parameters
    ----------
    camera_names : sequence of str, length C
    results : sequence of MarkerDetections, length C

    Returns
    -------
    Detections
        Centres, covariances and apparent diameters (``2 × radius_px``), unlabelled.
    """
    names = list(camera_names)
    res = list(results)
    if len(names) != len(res):
        raise ShapeError(f"camera_names and results: expected equal lengths, got {len(names)} and {len(res)}")
    for r in res:
        if not isinstance(r, MarkerDetections):
            raise InputError(f"results: expected MarkerDetections, got {type(r).__name__}")
    return Detections.from_arrays(
        names, [r.uv for r in res], cov=[r.cov for r in res], diameter_px=[2.0 * r.radius_px for r in res]
    )
