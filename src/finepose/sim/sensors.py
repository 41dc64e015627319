"""Point-measuring sensor models for the twin: ideal, laser-tracker-like, motion-capture-like.

A sensor reports marker positions ``P_sensor`` (rows, metres, sensor frame) as

    P_meas = P + scale * P + smooth(P) + ripple(P) + noise

* ``scale`` — anisotropic scale about the sensor origin, the line-of-sight axis (sensor z)
  differing from the two transverse ones (seed 001 section 4.2's non-homogeneous scaling);
* ``smooth`` — a smooth distortion field with a 1.5 m wavelength (residual instrument
  calibration error over the work volume);
* ``ripple`` — a short-wavelength position-dependent error (2.3 mm wavelength: the pixel
  footprint of a 640-pixel camera over a 1.5 m field, where sub-pixel centroid bias repeats; for
  the tracker, cyclic encoder/ADM errors). Unlike the smooth terms it does not stay constant
  between a target and its fiducials a few centimetres away, and averaging repeated readings
  does not remove it (seed 001 section 7: the spread is bias, not noise);
* ``noise`` — Gaussian, averaged over ``n_repeats`` readings (50 tracker, 12 motion capture,
  seed 001 section 5).

Where the parameters come from (see docs/rrbc.md)
-------------------------------------------------
From ``sigma_L / L_bar``, the rigid-body number seed 001 section 6 publishes for each pair of
markers (mean: tracker 0.03 %, motion capture 0.257 %), measured on the model's own marker layout
over random poses in a 1 m reference cube, not on the RRBC experiment (:func:`calibrate_bias`,
Monte Carlo). Its variance is split evenly between the smooth terms (scale and field, half each)
and the ripple: the other published number, the median ``psi``, cannot fix the split, because on
our layouts both kinds of bias give the same ``psi`` per ``sigma_L / L_bar`` (about 0.55 rad per
unit, against 0.18-0.24 in seed 001, whose layouts are not published). ``psi`` is therefore a
check, reported beside the published value in docs/rrbc.md. The noise comes from instrument specifications, not seed 001: tracker
single-reading standard deviation 7.5 µm (half the ±15 µm transverse MPE of ISO 10360-10
specifications of current trackers), motion capture 0.07 mm (upper end of the per-point noise that
Krumpek et al. 2025, arXiv:2502.21189, measured on OptiTrack cameras). None is tuned to the RRBC
outcome.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import apply, as_points, transform_from_rotvec
from ..utils import as_rng, choose

__all__ = ["MARKER_LAYOUTS", "PUBLISHED", "PointSensor", "SENSOR_NAMES", "calibrate_bias", "sensor_model"]

SENSOR_NAMES = ("ideal", "laser-tracker", "motion-capture")

# Seed 001 section 6: sigma_L / L_bar of the three marker pairs and the median psi (deg);
# section 5: readings averaged per point.
PUBLISHED = {
    "laser-tracker": {"sigma_L_over_L": (0.0003, 0.0004, 0.0002), "psi_median_deg": 0.003, "n_repeats": 50},
    "motion-capture": {"sigma_L_over_L": (0.0025, 0.0028, 0.0024), "psi_median_deg": 0.035, "n_repeats": 12},
}
# Marker layouts in the plate frame (metres). Seed 001 gives no dimensions: three SMR nests on
# the LWR flange (pairs 52, 75, 78 mm) and a hand-sized motion-capture plate (114, 170, 178 mm),
# centroid distances distinct by > 2 mm so the markers can be identified.
MARKER_LAYOUTS = {
    "laser-tracker": np.array([[-0.030, -0.01667, 0.0], [0.045, -0.01667, 0.0], [-0.015, 0.03333, 0.0]]),
    "motion-capture": np.array([[-0.06667, -0.03667, 0.0], [0.10333, -0.03667, 0.0], [-0.03667, 0.07333, 0.0]]),
}
MARKER_LAYOUTS["ideal"] = MARKER_LAYOUTS["motion-capture"]

_NOISE_STD = {"laser-tracker": 7.5e-6, "motion-capture": 7.0e-5}  # m, one reading, per axis
_SCALE_PATTERN = np.array([1.0, 1.0, -2.0])  # line of sight (z) differs from the transverse axes
_SMOOTH_MODES, _SMOOTH_WAVELENGTH = 6, 1.5  # -, m
_RIPPLE_MODES, _RIPPLE_WAVELENGTH = 32, 2.3e-3  # -, m


def _field(P, amplitude, k, d, ph):
    if not amplitude or len(ph) == 0:
        return np.zeros_like(P)
    # Random phases and directions: each axis has variance (1/2) sum_f d_fi^2 ~ F/6.
    return amplitude * np.sqrt(6.0 / len(ph)) * (np.sin(P @ k.T + ph) @ d)


@dataclass(frozen=True)
class PointSensor:
    """A 3D point sensor with position-dependent bias and averaged noise (SI units).

    Attributes
    ----------
    name : str
        Model name.
    noise_std : float
        Standard deviation per axis of one reading, m.
    n_repeats : int
        Readings averaged per reported point.
    scale : (3,) float
        Anisotropic scale error along the sensor axes: ``p -> p + scale * p``.
    smooth_amplitude, ripple_amplitude : float
        RMS per axis of the smooth and the ripple displacement fields, m.
    smooth_k, ripple_k : (F, 3) float
        Wave vectors of the field modes, rad/m.
    smooth_dir, ripple_dir : (F, 3) float
        Unit displacement directions of the modes.
    smooth_phase, ripple_phase : (F,) float
        Mode phases, rad.
    """

    name: str
    noise_std: float = 0.0
    n_repeats: int = 1
    scale: np.ndarray = field(default_factory=lambda: np.zeros(3))
    smooth_amplitude: float = 0.0
    smooth_k: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    smooth_dir: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    smooth_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))
    ripple_amplitude: float = 0.0
    ripple_k: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ripple_dir: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ripple_phase: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def bias(self, P) -> np.ndarray:
        """Systematic displacement ``(..., N, 3)`` in metres of true points ``P`` ``(..., N, 3)``."""
        P = as_points(P, "P")
        return (
            P * self.scale
            + _field(P, self.smooth_amplitude, self.smooth_k, self.smooth_dir, self.smooth_phase)
            + _field(P, self.ripple_amplitude, self.ripple_k, self.ripple_dir, self.ripple_phase)
        )

    @property
    def effective_noise_std(self) -> float:
        """Noise per axis of a reported (averaged) point, m."""
        return self.noise_std / np.sqrt(self.n_repeats)

    def measure(self, P, rng=None) -> np.ndarray:
        """Measured points ``(..., N, 3)``: true ``P`` plus bias plus averaged noise (metres)."""
        P = as_points(P, "P")
        out = P + self.bias(P)
        if self.noise_std > 0:
            out = out + as_rng(rng).normal(scale=self.effective_noise_std, size=P.shape)
        return out

    def with_(self, **changes) -> "PointSensor":
        """A copy with some fields changed."""
        from dataclasses import replace

        return replace(self, **changes)


def _modes(rng, n, wavelength):
    k = rng.normal(size=(n, 3))
    k *= (2 * np.pi / wavelength) / np.linalg.norm(k, axis=1, keepdims=True)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return k, d, rng.uniform(0, 2 * np.pi, n)


def _reference_metrics(sensor: PointSensor, layout: np.ndarray, n_poses: int, seed: int) -> tuple[float, float]:
    """Mean ``sigma_L / L_bar`` and median ``psi`` (rad) of ``layout`` seen by ``sensor`` (noise
    included) at random poses in a 1 m cube 1.8 m in front of the sensor."""
    from ..metrics import distance_metric, psi_metric  # local: metrics does not import sim

    rng = np.random.default_rng(seed)
    T = transform_from_rotvec(rng.normal(size=(n_poses, 3)), rng.uniform(-0.5, 0.5, (n_poses, 3)) + [0, 0, 1.8])
    P = sensor.measure(apply(T, layout), rng)
    return float(np.mean(distance_metric(P).ratio)), float(psi_metric(P).psi_median)


def calibrate_bias(
    sensor: PointSensor, layout, sigma_L_over_L: float, *, ripple_share: float = 0.5, n_poses: int = 600, seed: int = 7
) -> PointSensor:
    """Scale ``sensor``'s smooth bias (scale + smooth field) and ripple so that ``layout`` shows
    the given mean ``sigma_L / L_bar`` over random reference poses (noise included).

    The distance spreads of the parts add in quadrature, ``r^2 = a e^2 + b u^2 + r_n^2`` for smooth
    strain ``e`` and ripple amplitude ``u``; ``a``, ``b`` and the noise term ``r_n`` come from unit
    Monte Carlo runs. ``ripple_share`` is the part of ``r^2 - r_n^2`` given to the ripple.
    """
    layout = as_points(layout, "layout", min_points=3)
    if not 0.0 <= ripple_share <= 1.0:
        raise InputError(f"ripple_share must lie in [0, 1], got {ripple_share!r}")
    base = sensor.with_(scale=np.zeros(3), smooth_amplitude=0.0, ripple_amplitude=0.0)
    r_n, _ = _reference_metrics(base, layout, n_poses, seed)
    e0, u0 = 1e-3, 1e-4
    strain_now = _strain_std(base.with_(scale=sensor.scale, smooth_amplitude=sensor.smooth_amplitude))
    s_e = base.with_(scale=sensor.scale * e0 / strain_now, smooth_amplitude=sensor.smooth_amplitude * e0 / strain_now)
    r_e, _ = _reference_metrics(s_e, layout, n_poses, seed)
    r_u, _ = _reference_metrics(base.with_(ripple_amplitude=u0), layout, n_poses, seed)
    a = max(r_e**2 - r_n**2, 1e-30) / e0**2
    b = max(r_u**2 - r_n**2, 1e-30) / u0**2
    r2 = max(sigma_L_over_L**2 - r_n**2, 0.0)
    e, u = np.sqrt((1.0 - ripple_share) * r2 / a), np.sqrt(ripple_share * r2 / b)
    return sensor.with_(
        scale=s_e.scale * e / e0, smooth_amplitude=s_e.smooth_amplitude * e / e0, ripple_amplitude=float(u)
    )


def _strain_std(sensor: PointSensor, n: int = 4000, seed: int = 3) -> float:
    """Std of the relative length change ``u^T G u`` of short pairs (scale + smooth field only)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-_SMOOTH_WAVELENGTH, _SMOOTH_WAVELENGTH, size=(n, 3))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = 1e-4
    s = sensor.with_(ripple_amplitude=0.0)
    d = (s.bias(p + h * u) - s.bias(p - h * u)) / (2 * h)  # G u, (n, 3)
    return float(np.std(np.sum(u * d, axis=1)))


def sensor_model(
    name: str,
    *,
    layout=None,
    sigma_L_over_L: float | None = None,
    ripple_share: float = 0.5,
    noise_std: float | None = None,
    n_repeats: int | None = None,
    seed: int = 1,
) -> PointSensor:
    """A sensor model by name: ``"ideal"``, ``"laser-tracker"`` or ``"motion-capture"``.

    Parameters
    ----------
    name : str
        Model name, see :data:`SENSOR_NAMES`.
    layout : (N, 3) float, optional
        Marker layout the published numbers are matched on; :data:`MARKER_LAYOUTS` by default.
    sigma_L_over_L : float, optional
        Target mean distance spread; the mean of seed 001's three published ratios by default.
    ripple_share : float
        Part of the bias's distance-spread variance due to the short-wavelength ripple (the
        rest: anisotropic scale and smooth field, half each). Seed 001 does not say; 0.5 for both
        sensors, so that the two models differ only in the published magnitude.
    noise_std : float, optional
        Single-reading noise per axis, m; the specification value by default.
    n_repeats : int, optional
        Readings averaged per point; seed 001's count by default.
    seed : int
        Seed of the fixed random fields (mode directions and phases).
    """
    choose("sensor", name, SENSOR_NAMES)
    if name == "ideal":
        return PointSensor(name="ideal")
    pub = PUBLISHED[name]
    ratio = float(np.mean(pub["sigma_L_over_L"])) if sigma_L_over_L is None else float(sigma_L_over_L)
    if not (np.isfinite(ratio) and ratio >= 0):
        raise InputError(f"sigma_L_over_L must be finite and >= 0, got {ratio!r}")
    nrep = pub["n_repeats"] if n_repeats is None else int(n_repeats)
    if nrep < 1:
        raise InputError(f"n_repeats must be >= 1, got {n_repeats!r}")
    sig = _NOISE_STD[name] if noise_std is None else float(noise_std)
    rng = np.random.default_rng(seed)
    sk, sd, sp = _modes(rng, _SMOOTH_MODES, _SMOOTH_WAVELENGTH)
    rk, rd, rp = _modes(rng, _RIPPLE_MODES, _RIPPLE_WAVELENGTH)
    # Unit smooth part: scale and field of equal strain variance (Var(u^T diag(e) u) =
    # (2/45) sum_{i<j} (e_i - e_j)^2 for uniform u); the calibration rescales both together.
    pat_var = (2.0 / 45.0) * sum((_SCALE_PATTERN[i] - _SCALE_PATTERN[j]) ** 2 for i in range(3) for j in range(i + 1, 3))
    scale = _SCALE_PATTERN * np.sqrt(0.5e-6 / pat_var)
    s0 = PointSensor(name=name, noise_std=sig, n_repeats=nrep, smooth_amplitude=1.0, smooth_k=sk,
                     smooth_dir=sd, smooth_phase=sp, ripple_k=rk, ripple_dir=rd, ripple_phase=rp)
    s0 = s0.with_(smooth_amplitude=np.sqrt(0.5e-6) / _strain_std(s0))
    s0 = s0.with_(scale=scale)
    lay = MARKER_LAYOUTS[name] if layout is None else layout
    out = calibrate_bias(s0, lay, ratio, ripple_share=ripple_share)
    if not (np.all(np.isfinite(out.scale)) and np.isfinite(out.smooth_amplitude) and np.isfinite(out.ripple_amplitude)):
        raise ShapeError("sensor model: non-finite bias parameters")
    return out
