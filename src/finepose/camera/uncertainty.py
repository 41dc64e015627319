"""Uncertainty of a rig calibration: one covariance over every camera's parameters.

A calibrated rig is never exact; its error is *systematic* for every measurement made
with it (the same for every frame until the rig is calibrated again). :class:`RigCovariance`
holds the covariance of the stacked camera parameters so that the tracker can propagate
it into each pose (``finepose.tracking.Tracker``, docs/uncertainty.md).

Parameters of camera ``c`` (``N_CAMERA_PARAMS = 23``), in this order:

* the 17 intrinsics in ``INTRINSIC_NAMES`` order (fx, fy, cx, cy, skew, k1 ... s4; px and unitless);
* ``φ`` (3, rad): orientation error on the camera side, ``R_cam_rig = exp([φ]×) R̂_cam_rig``;
* ``δc`` (3, m): error of the camera centre in the rig frame, ``c = ĉ + δc``.

The covariance comes from

* :meth:`RigCovariance.from_calibration_error`: the twin's calibration-error model
  (:func:`finepose.camera.perturb_rig`) linearised by central differences in its standard-normal
  draws, boresight compensation included, so the correlations between principal point and
  orientation that a bundle adjustment leaves are kept;
* :meth:`RigCovariance.from_rig_calibration`: the bundle adjustment's covariance
  (:func:`finepose.camera.calibrate_rig`, ``σ̂² (JᵀJ)⁻¹``, its camera block with every correlation);
* :meth:`RigCovariance.from_marker_refinement`: the posterior of the refinement with the sample's
  own markers (:func:`finepose.camera.calibrate.refine_rig_with_markers`), moved from the bundle's
  datum (one camera held) to the refined rig's frame (:func:`datum_projection`), plus the frame's
  own uncertainty, which the bundle cannot see; :func:`marker_cross_covariance` is its
  cross-covariance with the refined marker positions (estimated jointly with the cameras).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import matrix_from_rotvec, rotvec_from_matrix, skew, transform_from
from ..utils import as_rng
from .rig import Camera, CameraRig

__all__ = ["N_CAMERA_PARAMS", "PARAM_NAMES", "RigCovariance", "apply_camera_deltas", "camera_deltas",
           "datum_projection", "marker_cross_covariance"]

N_CAMERA_PARAMS = 23
_INTR = ("fx", "fy", "cx", "cy", "skew", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")
PARAM_NAMES = _INTR + ("phi_x", "phi_y", "phi_z", "centre_x", "centre_y", "centre_z")


def apply_camera_deltas(rig: CameraRig, delta) -> CameraRig:
    """The rig with parameter changes ``delta`` ``(C, 23)`` (layout of the module docstring) applied."""
    d = np.asarray(delta, dtype=np.float64)
    if d.shape != (len(rig), N_CAMERA_PARAMS):
        raise ShapeError(f"delta: expected shape ({len(rig)}, {N_CAMERA_PARAMS}), got {d.shape}")
    cams = []
    for cam, dc in zip(rig, d):
        k = cam.intrinsics.with_params(cam.intrinsics.params() + dc[:17])
        R = matrix_from_rotvec(dc[17:20]) @ cam.T_cam_rig[:3, :3]
        centre = cam.centre_rig + dc[20:23]
        cams.append(Camera(cam.name, k, transform_from(R, -R @ centre), cam.optics))
    return CameraRig(cams, name=rig.name)


def camera_deltas(rig_from: CameraRig, rig_to: CameraRig) -> np.ndarray:
    """Parameter changes ``(C, 23)`` that turn ``rig_from`` into ``rig_to`` (same cameras)."""
    if len(rig_from) != len(rig_to):
        raise ShapeError(f"rigs differ in size: {len(rig_from)} and {len(rig_to)} cameras")
    out = np.zeros((len(rig_from), N_CAMERA_PARAMS))
    for c, (a, b) in enumerate(zip(rig_from, rig_to)):
        out[c, :17] = b.intrinsics.params() - a.intrinsics.params()
        out[c, 17:20] = rotvec_from_matrix(b.T_cam_rig[:3, :3] @ a.T_cam_rig[:3, :3].T)
        out[c, 20:23] = b.centre_rig - a.centre_rig
    return out


@dataclass(frozen=True)
class RigCovariance:
    """Covariance of a rig's camera parameters (systematic calibration uncertainty).

    Attributes
    ----------
    names : tuple of str
        Camera names, in the order of the blocks.
    covariance : (23 C, 23 C) float
        Covariance of the stacked per-camera parameter errors (module docstring), SI / px units.
    source : str
        Where it came from (``"calibration-error model"``, ``"bundle adjustment"``, ...).
    """

    names: tuple
    covariance: np.ndarray
    source: str = ""

    def __post_init__(self):
        C = len(self.names)
        S = np.asarray(self.covariance, dtype=np.float64)
        if S.shape != (N_CAMERA_PARAMS * C, N_CAMERA_PARAMS * C):
            raise ShapeError(f"RigCovariance.covariance: expected ({N_CAMERA_PARAMS * C}, {N_CAMERA_PARAMS * C}), got {S.shape}")
        if not np.all(np.isfinite(S)):
            raise InputError("RigCovariance.covariance: must be finite")
        S = 0.5 * (S + S.T)
        S.setflags(write=False)
        object.__setattr__(self, "covariance", S)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def n_cameras(self) -> int:
        return len(self.names)

    def block(self, i: int, j: int | None = None) -> np.ndarray:
        """(23, 23) covariance between cameras ``i`` and ``j`` (``j = i`` by default)."""
        j = i if j is None else j
        n = N_CAMERA_PARAMS
        return self.covariance[n * i : n * (i + 1), n * j : n * (j + 1)].copy()

    def for_rig(self, rig: CameraRig) -> "RigCovariance":
        """This covariance reordered (or subset) to the cameras of ``rig``, matched by name."""
        try:
            idx = [self.names.index(n) for n in rig.names]
        except ValueError:
            raise InputError(f"RigCovariance: cameras {list(self.names)} do not cover the rig's {rig.names}") from None
        cols = np.concatenate([np.arange(N_CAMERA_PARAMS) + N_CAMERA_PARAMS * i for i in idx])
        return RigCovariance(tuple(rig.names), self.covariance[np.ix_(cols, cols)], self.source)

    def scaled(self, factor: float) -> "RigCovariance":
        """Covariance times ``factor`` (e.g. a variance factor from a validation)."""
        return RigCovariance(self.names, self.covariance * float(factor), self.source)

    def sample(self, rig: CameraRig, *, rng=None) -> CameraRig:
        """``rig`` with one parameter error drawn from this covariance (Monte Carlo)."""
        g = as_rng(rng)
        cov = self.for_rig(rig).covariance
        w, V = np.linalg.eigh(cov)
        d = V @ (np.sqrt(np.clip(w, 0.0, None)) * g.normal(size=w.size))
        return apply_camera_deltas(rig, d.reshape(len(rig), N_CAMERA_PARAMS))

    # ----------------------------------------------------------------- sources
    @classmethod
    def none(cls, rig: CameraRig) -> "RigCovariance":
        """No calibration uncertainty."""
        n = N_CAMERA_PARAMS * len(rig)
        return cls(tuple(rig.names), np.zeros((n, n)), "none")

    @classmethod
    def from_calibration_error(cls, rig: CameraRig, error, *, target_rig=(0.0, 0.0, 0.0), step: float = 0.05) -> "RigCovariance":
        """Linearise the twin's calibration-error model (:func:`perturb_rig`) about ``rig``.

        Each camera's 10 standard-normal draws map to its 23 parameters; the map is taken by
        central differences of step ``step`` (in σ) and ``Σ_c = G_c G_cᵀ``. Cameras are
        independent in that model.
        """
        from .simulate import N_CALIBRATION_DRAWS, CalibrationError, _perturb_camera

        if not isinstance(error, CalibrationError):
            raise InputError(f"error: expected a CalibrationError, got {type(error).__name__}")
        if not step > 0:
            raise InputError(f"step: must be positive, got {step}")
        target = np.asarray(target_rig, dtype=np.float64)
        n = N_CAMERA_PARAMS
        S = np.zeros((n * len(rig), n * len(rig)))
        for c, cam in enumerate(rig):
            G = np.zeros((n, N_CALIBRATION_DRAWS))
            one = CameraRig([cam])
            for j in range(N_CALIBRATION_DRAWS):
                z = np.zeros(N_CALIBRATION_DRAWS)
                z[j] = step
                plus = CameraRig([_perturb_camera(cam, z, error, target)])
                minus = CameraRig([_perturb_camera(cam, -z, error, target)])
                G[:, j] = (camera_deltas(one, plus)[0] - camera_deltas(one, minus)[0]) / (2 * step)
            S[n * c : n * (c + 1), n * c : n * (c + 1)] = G @ G.T
        return cls(tuple(rig.names), S, "calibration-error model")

    @classmethod
    def from_rig_calibration(cls, calibration) -> "RigCovariance":
        """The bundle adjustment's covariance (:class:`finepose.camera.calibrate.RigCalibration`)."""
        S = getattr(calibration, "camera_covariance", None)
        if S is None:
            raise InputError("from_rig_calibration: the calibration carries no camera_covariance (rerun calibrate_rig)")
        return cls(tuple(calibration.rig.names), S, "bundle adjustment")

    @classmethod
    def from_marker_refinement(cls, refinement, *, prior: "RigCovariance | None" = None) -> "RigCovariance":
        """The posterior of the rig refinement with the sample's markers, in the refined rig's frame.

        ``refinement`` is a :class:`finepose.camera.calibrate.MarkerRigRefinement`. Its camera
        covariance is the bundle's ``σ̂² (JᵀJ)⁻¹`` with the ``reference`` camera's extrinsics held (the
        bundle's datum); the refined rig's frame is instead put where the cameras fit the starting
        rig best (the refinement's datum alignment). To first order the refined cameras' error in
        the true frame is ``M δ_b + (I − M) ε₀`` (:func:`datum_projection` ``M``): the bundle's error
        with its rigid part removed, plus the rigid part of the starting calibration's error ``ε₀``,
        which no view constrains (every view's pose is free). ``prior`` is the starting rig's
        covariance (``ε₀``, e.g. :meth:`from_calibration_error`); without it the frame is taken as
        exact (the rig frame's rotation then is missing from the budget).
        """
        S_b = getattr(refinement, "camera_covariance", None)
        if S_b is None:
            raise InputError("from_marker_refinement: the refinement carries no camera_covariance")
        rig = refinement.rig
        M = datum_projection(rig)
        S = M @ np.asarray(S_b, dtype=np.float64) @ M.T
        if prior is not None:
            if not isinstance(prior, RigCovariance):
                raise InputError(f"prior: expected a RigCovariance, got {type(prior).__name__}")
            K = np.eye(M.shape[0]) - M
            S = S + K @ prior.for_rig(rig).covariance @ K.T
        return cls(tuple(rig.names), S, "marker refinement (bundle posterior)")


def datum_projection(rig: CameraRig, *, step: float = 1e-6) -> np.ndarray:
    """``M`` (23 C, 23 C): a change of the camera parameters with its rigid part removed.

    The rigid part is what the marker refinement's datum alignment takes out
    (:func:`finepose.camera.calibrate._align_datum`: Kabsch on the cameras' centres and points on
    their lines of sight through five fixed pixels): ``M δ`` is the change ``δ`` followed by the
    rigid motion of the rig frame that moves the changed cameras back onto ``rig`` best. ``M`` is idempotent, ``I − M`` the
    projection onto rigid motions of the whole rig. Taken by central differences of ``step``
    (rad, m) in the extrinsics and the distortion coefficients, ``step · 10⁴`` px in the pixel
    intrinsics: the datum is on the cameras' lines of sight, which the principal point and the
    focal length move too (a principal point shift turns the frame by ``δc / f``).
    """
    from .calibrate import _align_datum

    if not isinstance(rig, CameraRig):
        raise InputError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    n, C = N_CAMERA_PARAMS, len(rig)
    M = np.eye(n * C)

    def realigned(delta):
        moved = apply_camera_deltas(rig, delta)
        Di = np.linalg.inv(_align_datum(moved, rig))
        back = CameraRig([Camera(c.name, c.intrinsics, c.T_cam_rig @ Di, c.optics) for c in moved], name=rig.name)
        return camera_deltas(rig, back).reshape(-1)

    for c in range(C):
        for k in range(n):
            h = step * 1e4 if k < 5 else step  # fx, fy, cx, cy, skew in px
            d = np.zeros((C, n))
            d[c, k] = h
            M[:, n * c + k] = (realigned(d) - realigned(-d)) / (2.0 * h)
    return M


def marker_cross_covariance(refinement) -> np.ndarray | None:
    """``Cov(θ, P)`` (23 C, 3 N) of the refined cameras (in the refined rig's frame, as
    :meth:`RigCovariance.from_marker_refinement`) and the refined marker positions (sample frame);
    None when the refinement held the markers at their scan."""
    X = getattr(refinement, "camera_points_covariance", None)
    if X is None:
        return None
    return datum_projection(refinement.rig) @ np.asarray(X, dtype=np.float64)


def _bundle_to_camera_params(rig: CameraRig, q: int, reference: int, cov_cams: np.ndarray) -> np.ndarray:
    """Map the bundle adjustment's camera block (intrinsics q per camera, then (δθ, δt) of
    ``T_cam_rig`` per non-reference camera) to the 23-parameter layout, full correlations kept."""
    C = len(rig)
    others = [c for c in range(C) if c != reference]
    n_in = cov_cams.shape[0]
    L = np.zeros((N_CAMERA_PARAMS * C, n_in))
    for c in range(C):
        base = N_CAMERA_PARAMS * c
        for j in range(q):  # fx fy cx cy k1 k2 p1 p2 (k3)
            L[base + (j if j < 4 else j + 1), q * c + j] = 1.0
    for i, c in enumerate(others):
        base = N_CAMERA_PARAMS * c
        o = q * C + 6 * i
        T = rig[c].T_cam_rig
        R, t = T[:3, :3], T[:3, 3]
        L[base + 17 : base + 20, o : o + 3] = np.eye(3)
        # centre = -Rᵀ t: δc = -Rᵀ [t]× δθ ... see calibrate_rig
        L[base + 20 : base + 23, o : o + 3] = -R.T @ skew(t)
        L[base + 20 : base + 23, o + 3 : o + 6] = -R.T
    return L @ cov_cams @ L.T

