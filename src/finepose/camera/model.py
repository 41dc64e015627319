"""Pinhole camera with OpenCV's Brown-Conrady lens model: project, unproject, Jacobians.

Conventions (docs/conventions.md): camera frame x right, y down, z forward;
pixels ``(u, v) = (column, row)`` with the centre of the top-left pixel at
``(0, 0)``. Distortion coefficients in OpenCV order
``(k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4)``. For a point with
normalised coordinates ``(x, y) = (X/Z, Y/Z)`` and ``r² = x² + y²``::

    radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
    x_d = x radial + 2 p1 x y + p2 (r² + 2 x²) + s1 r² + s2 r⁴
    y_d = y radial + p1 (r² + 2 y²) + 2 p2 x y + s3 r² + s4 r⁴
    u = fx x_d + skew y_d + cx,   v = fy y_d + cy

which is ``cv2.projectPoints`` (OpenCV ignores the skew; with ``skew = 0`` the
two agree to rounding). Jacobians are laid out ``(..., 2, n)``: rows (u, v),
columns the variables.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import DegenerateError, InputError, ShapeError

__all__ = [
    "DIST_NAMES",
    "INTRINSIC_NAMES",
    "Intrinsics",
    "distort",
    "distort_jacobian",
    "field_of_view",
    "in_image",
    "project",
    "project_jacobian",
    "project_intrinsics_jacobian",
    "project_normalized",
    "rays_from_pixels",
    "undistort",
    "unproject",
    "unproject_jacobian",
]

DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "skew") + DIST_NAMES


@dataclass(frozen=True)
class Intrinsics:
    """Camera intrinsics: pinhole, skew, OpenCV distortion and image size.

    Attributes
    ----------
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (top-left pixel centre is (0, 0)).
    width, height : int
        Image size in pixels; the image spans ``[-0.5, W-0.5] × [-0.5, H-0.5]``.
    skew : float
        Skew in pixels, ``u = fx x_d + skew y_d + cx`` (OpenCV has none).
    dist : tuple of 12 float
        Distortion coefficients in OpenCV order (see module docstring). Fewer
        may be given (4, 5, 8 or 12 like OpenCV); the rest are zero.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    skew: float = 0.0
    dist: tuple = field(default=(0.0,) * 12)

    def __post_init__(self):
        for name in ("fx", "fy", "cx", "cy", "skew"):
            val = getattr(self, name)
            if not np.isfinite(val):
                raise InputError(f"Intrinsics.{name}: must be finite, got {val}")
            object.__setattr__(self, name, float(val))
        if self.fx <= 0 or self.fy <= 0:
            raise InputError(f"Intrinsics: focal lengths must be positive pixels, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height or self.width < 1 or self.height < 1:
            raise InputError(f"Intrinsics: image size must be positive integers, got {self.width}×{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size not in (0, 4, 5, 8, 12):
            raise InputError(
                f"Intrinsics.dist: expected 4, 5, 8 or 12 coefficients in OpenCV order {DIST_NAMES}, got {d.size}"
            )
        if not np.all(np.isfinite(d)):
            raise InputError("Intrinsics.dist: coefficients must be finite")
        full = np.zeros(12)
        full[: d.size] = d
        object.__setattr__(self, "dist", tuple(float(v) for v in full))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``."""
        return np.array([[self.fx, self.skew, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(12,) distortion coefficients, OpenCV order."""
        return np.array(self.dist)

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return (self.width, self.height)

    def params(self) -> np.ndarray:
        """(17,) parameter vector in ``INTRINSIC_NAMES`` order (fx, fy, cx, cy, skew, k1 ... s4)."""
        return np.array([self.fx, self.fy, self.cx, self.cy, self.skew, *self.dist])

    def with_params(self, p) -> "Intrinsics":
        """A copy with the (17,) parameter vector ``p`` (``INTRINSIC_NAMES`` order)."""
        p = np.asarray(p, dtype=np.float64)
        if p.shape != (17,):
            raise ShapeError(f"params: expected shape (17,), got {p.shape}")
        return replace(self, fx=p[0], fy=p[1], cx=p[2], cy=p[3], skew=p[4], dist=tuple(p[5:]))

    @classmethod
    def from_sensor(
        cls, *, focal_length_m: float, pixel_size_m: float, width: int, height: int, dist=(0.0,) * 12
    ) -> "Intrinsics":
        """Ideal intrinsics of a lens of focal length ``focal_length_m`` on square pixels, centred principal point."""
        if focal_length_m <= 0 or pixel_size_m <= 0:
            raise InputError("from_sensor: focal length and pixel size must be positive (metres)")
        f = focal_length_m / pixel_size_m
        return cls(fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height, dist=dist)


# --------------------------------------------------------------------------- helpers
def _as_array(x, name: str, last: int) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ShapeError(f"{name}: expected a numeric array, got {type(x).__name__}") from None
    if a.ndim < 1 or a.shape[-1] != last:
        raise ShapeError(f"{name}: expected shape (N, {last}), got array with shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    return a


def _check_intrinsics(intr) -> Intrinsics:
    if not isinstance(intr, Intrinsics):
        raise InputError(f"intrinsics: expected finepose.camera.Intrinsics, got {type(intr).__name__}")
    return intr


def _distort_xy(d, x, y):
    """Core distortion; ``d`` is 12 coefficients (floats or arrays broadcasting with x, y)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    r2 = x * x + y * y
    r4 = r2 * r2
    rad = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) + s1 * r2 + s2 * r4
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y + s3 * r2 + s4 * r4
    return xd, yd


def _distort_jac(d, x, y):
    """Core distortion Jacobian entries (j00, j01, j10, j11) = d(xd, yd)/d(x, y)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    r2 = x * x + y * y
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    rad = a / b
    da = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    db = k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2)
    drad = (da * b - a * db) / (b * b)  # d radial / d r²
    sx = s1 + 2.0 * s2 * r2
    sy = s3 + 2.0 * s4 * r2
    xy2 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    j00 = rad + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * x * sx
    j01 = xy2 + 2.0 * y * sx
    j10 = xy2 + 2.0 * x * sy
    j11 = rad + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x + 2.0 * y * sy
    return j00, j01, j10, j11


def _radial_parts(intr: Intrinsics, x, y):
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = intr.dist
    r2 = x * x + y * y
    r4 = r2 * r2
    a = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    b = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    return r2, r4, a, b


# --------------------------------------------------------------------------- forward model
def distort(intr: Intrinsics, xy) -> np.ndarray:
    """Apply the lens distortion to normalised coordinates ``(..., 2)`` -> distorted normalised ``(..., 2)``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack(_distort_xy(intr.dist, xy[..., 0], xy[..., 1]), axis=-1)


def distort_jacobian(intr: Intrinsics, xy) -> np.ndarray:
    """Jacobian ``d(x_d, y_d)/d(x, y)`` of the distortion, ``(..., 2, 2)``."""
    xy = np.asarray(xy, dtype=np.float64)
    j00, j01, j10, j11 = _distort_jac(intr.dist, xy[..., 0], xy[..., 1])
    J = np.empty(xy.shape[:-1] + (2, 2))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = j00, j01, j10, j11
    return J


def _to_pixels(intr: Intrinsics, xyd: np.ndarray) -> np.ndarray:
    u = intr.fx * xyd[..., 0] + intr.skew * xyd[..., 1] + intr.cx
    v = intr.fy * xyd[..., 1] + intr.cy
    return np.stack([u, v], axis=-1)


def _from_pixels(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    yd = (uv[..., 1] - intr.cy) / intr.fy
    xd = (uv[..., 0] - intr.cx - intr.skew * yd) / intr.fx
    return np.stack([xd, yd], axis=-1)


def _pixel_matrix(intr: Intrinsics) -> np.ndarray:
    return np.array([[intr.fx, intr.skew], [0.0, intr.fy]])


def project_normalized(intr: Intrinsics, xy) -> np.ndarray:
    """Pixels ``(..., 2)`` of undistorted normalised coordinates ``(..., 2)`` (``x = X/Z``, ``y = Y/Z``)."""
    intr = _check_intrinsics(intr)
    return _to_pixels(intr, distort(intr, np.asarray(xy, dtype=np.float64)))


def _project_unchecked(intr: Intrinsics, P_cam: np.ndarray) -> np.ndarray:
    xy = P_cam[..., :2] / P_cam[..., 2:3]
    return _to_pixels(intr, distort(intr, xy))


def project(intr: Intrinsics, P_cam) -> np.ndarray:
    """Project points in the camera frame to pixels.

    Parameters
    ----------
    intr : Intrinsics
    P_cam : (..., N, 3) float
        Points in the camera frame, metres; every ``Z`` must be positive.

    Returns
    -------
    (..., N, 2) float
        Pixel coordinates ``(u, v)``.

    Raises
    ------
    InputError
        A point is on or behind the camera plane (``Z <= 0``).
    """
    intr = _check_intrinsics(intr)
    P = _as_array(P_cam, "P_cam", 3)
    bad = P[..., 2] <= 0
    if np.any(bad):
        raise InputError(
            f"project: {int(np.count_nonzero(bad))} point(s) have Z <= 0 (behind the camera); "
            "filter them with P_cam[..., 2] > 0 first"
        )
    return _project_unchecked(intr, P)


def project_jacobian(intr: Intrinsics, P_cam) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and their Jacobian with respect to the camera-frame point.

    Parameters
    ----------
    P_cam : (..., N, 3) float, metres, ``Z > 0``

    Returns
    -------
    uv : (..., N, 2) float, pixels
    J : (..., N, 2, 3) float
        ``d(u, v)/d(X, Y, Z)`` in pixels per metre.
    """
    intr = _check_intrinsics(intr)
    P = _as_array(P_cam, "P_cam", 3)
    return _project_jacobian_unchecked(intr, P)


def _project_jacobian_unchecked(intr: Intrinsics, P: np.ndarray):
    iz = 1.0 / P[..., 2]
    xy = P[..., :2] * iz[..., None]
    uv = _to_pixels(intr, distort(intr, xy))
    Jd = _pixel_matrix(intr) @ distort_jacobian(intr, xy)  # (..., 2, 2) d uv / d xy
    Jn = np.zeros(P.shape[:-1] + (2, 3))  # d xy / d P
    Jn[..., 0, 0] = iz
    Jn[..., 1, 1] = iz
    Jn[..., 0, 2] = -xy[..., 0] * iz
    Jn[..., 1, 2] = -xy[..., 1] * iz
    return uv, Jd @ Jn


def project_intrinsics_jacobian(intr: Intrinsics, P_cam) -> np.ndarray:
    """Jacobian of the pixels with respect to the 17 intrinsic parameters (``INTRINSIC_NAMES`` order).

    Parameters
    ----------
    P_cam : (..., N, 3) float, metres, ``Z > 0``

    Returns
    -------
    (..., N, 2, 17) float
        ``d(u, v)/d(fx, fy, cx, cy, skew, k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4)``.
    """
    intr = _check_intrinsics(intr)
    P = _as_array(P_cam, "P_cam", 3)
    xy = P[..., :2] / P[..., 2:3]
    x, y = xy[..., 0], xy[..., 1]
    xyd = distort(intr, xy)
    r2, r4, a, b = _radial_parts(intr, x, y)
    r6 = r4 * r2
    # d(xd, yd)/d(dist) as (..., 2, 12)
    Dd = np.zeros(xy.shape[:-1] + (2, 12))
    for col, rp in ((0, r2), (1, r4), (4, r6)):  # k1, k2, k3: numerator
        Dd[..., 0, col] = x * rp / b
        Dd[..., 1, col] = y * rp / b
    for col, rp in ((5, r2), (6, r4), (7, r6)):  # k4, k5, k6: denominator
        Dd[..., 0, col] = -x * a * rp / (b * b)
        Dd[..., 1, col] = -y * a * rp / (b * b)
    Dd[..., 0, 2] = 2.0 * x * y
    Dd[..., 1, 2] = r2 + 2.0 * y * y
    Dd[..., 0, 3] = r2 + 2.0 * x * x
    Dd[..., 1, 3] = 2.0 * x * y
    Dd[..., 0, 8], Dd[..., 0, 9] = r2, r4
    Dd[..., 1, 10], Dd[..., 1, 11] = r2, r4
    J = np.zeros(xy.shape[:-1] + (2, 17))
    J[..., 0, 0] = xyd[..., 0]
    J[..., 1, 1] = xyd[..., 1]
    J[..., 0, 2] = 1.0
    J[..., 1, 3] = 1.0
    J[..., 0, 4] = xyd[..., 1]
    J[..., :, 5:] = _pixel_matrix(intr) @ Dd
    return J


# --------------------------------------------------------------------------- inverse model
def _undistort_core(d, fx, fy, skew, xt, yt, *, tol_px: float, max_iter: int):
    """Newton solve of distort(x, y) = (xt, yt) for arrays; coefficients broadcast.

    Returns x, y, converged mask and the pixel residual norms.
    """
    x, y = xt.copy(), yt.copy()
    goal = tol_px * 1e-3
    for _ in range(max_iter):
        xd, yd = _distort_xy(d, x, y)
        rx, ry = xd - xt, yd - yt
        ru, rv = fx * rx + skew * ry, fy * ry
        res = np.sqrt(ru * ru + rv * rv)
        if not np.any(res > goal):  # NaN residuals also stop here and fail the check below
            break
        j00, j01, j10, j11 = _distort_jac(d, x, y)
        det = j00 * j11 - j01 * j10
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x = x - (j11 * rx - j01 * ry) / det
        y = y - (-j10 * rx + j00 * ry) / det
    xd, yd = _distort_xy(d, x, y)
    rx, ry = xd - xt, yd - yt
    res = np.hypot(fx * rx + skew * ry, fy * ry)
    # A solution on a folded branch of the model (Jacobian not positive, or the point
    # flipped through the centre) is not the physical ray.
    j00, j01, j10, j11 = _distort_jac(d, x, y)
    unfolded = (j00 * j11 - j01 * j10 > 0) & (xd * x + yd * y >= 0)
    ok = np.isfinite(res) & (res <= tol_px) & unfolded
    return x, y, ok, res


def _undistort_newton(intr: Intrinsics, xyd: np.ndarray, *, tol_px: float, max_iter: int):
    """Newton solve of distort(x) = xyd; returns (x, converged mask, max pixel residual)."""
    if not any(intr.dist):
        return xyd.copy(), np.ones(xyd.shape[:-1], dtype=bool), 0.0
    x, y, ok, res = _undistort_core(
        intr.dist, intr.fx, intr.fy, intr.skew, xyd[..., 0], xyd[..., 1], tol_px=tol_px, max_iter=max_iter
    )
    worst = float(np.nanmax(np.where(np.isfinite(res), res, np.inf), initial=0.0))
    return np.stack([x, y], axis=-1), ok, worst


def undistort(intr: Intrinsics, xyd, *, tol_px: float = 1e-6, max_iter: int = 50) -> np.ndarray:
    """Invert the distortion: distorted normalised ``(..., 2)`` -> undistorted normalised ``(..., 2)``.

    Newton's method with the analytic Jacobian, iterated until the re-distorted
    point is within ``tol_px`` pixels of the input (OpenCV's ``undistortPoints``
    stops after 5 fixed-point iterations, which is not enough at 20 MP).

    Raises
    ------
    DegenerateError
        Some points did not converge (outside the region where the distortion is invertible).
    """
    intr = _check_intrinsics(intr)
    xyd = _as_array(xyd, "xyd", 2)
    x, ok, worst = _undistort_newton(intr, xyd, tol_px=tol_px, max_iter=max_iter)
    if not np.all(ok):
        raise DegenerateError(
            f"undistort: {int(np.count_nonzero(~ok))} point(s) did not converge to {tol_px:g} px "
            f"(worst residual {worst:.3g} px); they lie where the distortion model folds over"
        )
    return x


def unproject(intr: Intrinsics, uv, *, tol_px: float = 1e-6, max_iter: int = 50) -> np.ndarray:
    """Pixels ``(..., 2)`` -> undistorted normalised coordinates ``(..., 2)`` (``X/Z``, ``Y/Z``).

    ``project_normalized(intr, unproject(intr, uv))`` reproduces ``uv`` to ``tol_px``.
    """
    intr = _check_intrinsics(intr)
    uv = _as_array(uv, "uv", 2)
    return undistort(intr, _from_pixels(intr, uv), tol_px=tol_px, max_iter=max_iter)


def unproject_jacobian(intr: Intrinsics, uv, *, tol_px: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates ``(..., 2)`` and ``d(x, y)/d(u, v)`` ``(..., 2, 2)`` (per pixel)."""
    xy = unproject(intr, uv, tol_px=tol_px)
    J = _pixel_matrix(intr) @ distort_jacobian(intr, xy)
    return xy, np.linalg.inv(J)


def rays_from_pixels(intr: Intrinsics, uv, *, tol_px: float = 1e-6) -> np.ndarray:
    """Unit viewing directions ``(..., 3)`` in the camera frame through pixels ``(..., 2)``."""
    xy = unproject(intr, uv, tol_px=tol_px)
    d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


# --------------------------------------------------------------------------- image checks
def in_image(intr: Intrinsics, uv, *, margin_px: float = 0.0) -> np.ndarray:
    """Boolean mask ``(...,)``: the pixel lies at least ``margin_px`` inside the image border."""
    intr = _check_intrinsics(intr)
    uv = np.asarray(uv, dtype=np.float64)
    lo = -0.5 + margin_px
    return (
        np.isfinite(uv).all(axis=-1)
        & (uv[..., 0] >= lo)
        & (uv[..., 1] >= lo)
        & (uv[..., 0] <= intr.width - 0.5 - margin_px)
        & (uv[..., 1] <= intr.height - 0.5 - margin_px)
    )


def field_of_view(intr: Intrinsics) -> tuple[float, float]:
    """Full horizontal and vertical field of view in radians, through the principal point, with distortion."""
    intr = _check_intrinsics(intr)
    w, h = intr.width, intr.height
    uv = np.array([[-0.5, intr.cy], [w - 0.5, intr.cy], [intr.cx, -0.5], [intr.cx, h - 0.5]])
    xy = unproject(intr, uv)
    hfov = np.arctan(-xy[0, 0]) + np.arctan(xy[1, 0])
    vfov = np.arctan(-xy[2, 1]) + np.arctan(xy[3, 1])
    return float(hfov), float(vfov)
