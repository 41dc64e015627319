"""Pose measurement: per-camera marker detections -> sample pose ``T_rig_sample`` with covariance.

Pipeline (seed 000, sections 2.2-2.3): multi-view epipolar correspondence ->
triangulation with 3×3 covariances -> correspondence-free registration against
the reference markers (``finepose.register_markers``, Appendix A) -> a weighted
least-squares pose fit that uses the point covariances.

Pose covariance convention (docs/conventions.md): ``(6, 6)`` ordered
(rotation vector, translation), with the rotation perturbed on the rig side and
the translation additive in the rig frame::

    R = exp([δθ]×) R̂,   t = t̂ + δt,   δ = (δθ, δt) ~ N(0, Σ)

The weighted fit minimises ``Σ_i e_iᵀ Σ_i⁻¹ e_i`` with ``e_i = q_i - (R p_i + t)``
and ``Σ_i = Σ_q,i + R Σ_p,i Rᵀ`` (triangulation covariance plus the reference
scan's). With ``J_i = ∂(R p_i + t)/∂δ = [-[R̂ p_i]×, I]`` Gauss-Newton gives
``Σ = (Σ_i J_iᵀ Σ_i⁻¹ J_i)⁻¹`` (first-order propagation, Hartley & Zisserman 2004, section 5.2).

Two parts of the pose covariance (docs/uncertainty.md):

* ``covariance`` — *random*, new in every frame: the detectors' centre noise (and the
  reference scan, through the point weights), the Gauss-Newton covariance above;
* ``covariance_systematic`` — the rig calibration's uncertainty (:class:`~finepose.camera.uncertainty.RigCovariance`),
  the same error in every frame until the rig is recalibrated. It is propagated to first
  order through triangulation and the weighted fit: with ``A_ic = ∂π_c/∂X`` and
  ``B_ic = ∂π_c/∂θ_c`` (camera parameters θ_c), a parameter change moves the point by
  ``δX_i = -Σ_X,i Σ_c A_icᵀ S_ic⁻¹ B_ic δθ_c`` and the pose by ``δ = H⁻¹ Σ_i J_iᵀ W_i δX_i``;
  ``covariance_systematic = D Σ_θ Dᵀ`` with ``D = ∂δ/∂θ``.

``covariance_total`` is their sum: the uncertainty of one pose in the rig frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..camera.detections import Detections
from ..camera.epipolar import match_detections, tracks_to_arrays
from ..camera.model import _project_jacobian_unchecked, _project_unchecked, _to_pixels, distort, project_intrinsics_jacobian
from ..camera.simulate import ellipse_centres
from ..camera.uncertainty import N_CAMERA_PARAMS, RigCovariance
from ..camera.rig import CameraRig
from ..camera.triangulation import triangulate
from ..errors import DegenerateError, InputError, RegistrationError, ShapeError, TrackingError
from ..geometry import apply, as_points, as_transform, invert, matrix_from_rotvec, skew, transform_from

__all__ = ["PoseFit", "PoseMeasurement", "Tracker", "fit_pose_weighted"]


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`fit_pose_weighted`.

    Attributes
    ----------
    T_meas_ref : (4, 4) float
        ``q ≈ T_meas_ref @ p`` (e.g. ``T_rig_sample``).
    covariance : (6, 6) float
        Pose covariance, (rad, m)², convention of the module docstring.
    mahalanobis2 : (k,) float
        ``e_iᵀ Σ_i⁻¹ e_i`` per point at the solution.
    residuals_m : (k,) float
        ``|e_i|`` per point, metres.
    chi2 : float
        Sum of ``mahalanobis2`` (χ² with ``3k - 6`` dof if the covariances are right).
    iterations : int
    """

    T_meas_ref: np.ndarray
    covariance: np.ndarray
    mahalanobis2: np.ndarray
    residuals_m: np.ndarray
    chi2: float
    iterations: int


def fit_pose_weighted(P_ref, Q_meas, cov_Q, T0=None, *, cov_P=None, max_iter: int = 20, tol: float = 1e-14) -> PoseFit:
    """Weighted rigid fit ``Q ≈ R P + t`` using full 3×3 point covariances.

    Parameters
    ----------
    P_ref : (k, 3) float
        Reference points (e.g. markers in the sample frame), metres.
    Q_meas : (k, 3) float
        Measured points (e.g. triangulated, rig frame), metres; row i matches row i of ``P_ref``.
    cov_Q : (k, 3, 3) float
        Covariances of the measured points, m².
    T0 : (4, 4) float, optional
        Start ``T_meas_ref`` (e.g. from registration); Kabsch if omitted.
    cov_P : (k, 3, 3) float or float, optional
        Covariances of the reference points (m²), or one isotropic σ (m).

    Raises
    ------
    DegenerateError
        Fewer than 3 points or a singular normal matrix (collinear points).
    """
    P = as_points(P_ref, "P_ref")
    Q = as_points(Q_meas, "Q_meas")
    if P.ndim != 2 or P.shape != Q.shape:
        raise ShapeError(f"P_ref and Q_meas must both be (k, 3), got {P.shape} and {Q.shape}")
    k = P.shape[0]
    if k < 3:
        raise DegenerateError(f"a pose needs at least 3 points, got {k}")
    SQ = np.asarray(cov_Q, dtype=np.float64)
    if SQ.shape != (k, 3, 3):
        raise ShapeError(f"cov_Q: expected shape ({k}, 3, 3), got {SQ.shape}")
    if cov_P is None:
        SP = np.zeros((k, 3, 3))
    elif np.ndim(cov_P) == 0:
        SP = np.broadcast_to(float(cov_P) ** 2 * np.eye(3), (k, 3, 3))
    else:
        SP = np.asarray(cov_P, dtype=np.float64)
        if SP.shape != (k, 3, 3):
            raise ShapeError(f"cov_P: expected shape ({k}, 3, 3) or a scalar σ, got {SP.shape}")
    if T0 is None:
        from ..geometry import kabsch

        T = kabsch(P, Q).T
    else:
        T = as_transform(T0, "T0", tol=1e-6).copy()
    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    ref_cov = bool(np.any(SP))
    # The weights depend on R only through the reference covariance; the start is close,
    # so they are evaluated at the start and (with a reference covariance) again at the end.
    Wi = np.linalg.inv(SQ + R @ SP @ R.T) if ref_cov else np.linalg.inv(SQ)  # (k, 3, 3)
    it = 0
    for it in range(1, max_iter + 1):
        H, g, _, _ = _pose_normal_equations(P, Q, Wi, R, t)
        try:
            d = np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            raise DegenerateError("the weighted pose fit is singular: the matched points are collinear") from None
        R = matrix_from_rotvec(d[:3]) @ R
        t = t + d[3:]
        if np.linalg.norm(d[:3]) < tol and np.linalg.norm(d[3:]) < tol:
            break
    if ref_cov:
        Wi = np.linalg.inv(SQ + R @ SP @ R.T)
    H, _, e, m2 = _pose_normal_equations(P, Q, Wi, R, t)
    cond = np.linalg.cond(H)
    if not np.isfinite(cond) or cond > 1e15:
        raise DegenerateError(f"the weighted pose fit is singular (condition {cond:.1e}): the matched points are collinear")
    cov = np.linalg.inv(H)
    cov = 0.5 * (cov + cov.T)
    return PoseFit(transform_from(R, t), cov, m2, np.linalg.norm(e, axis=1), float(m2.sum()), it)


def _pose_normal_equations(P, Q, Wi, R, t):
    """H (6, 6), g (6,), residuals e (k, 3) and e_iᵀ W_i e_i for the left-perturbed pose (R, t)."""
    RP = P @ R.T
    e = Q - (RP + t)
    k = P.shape[0]
    J = np.zeros((k, 3, 6))
    J[:, :, :3] = -skew(RP)
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    JtW = np.swapaxes(J, 1, 2) @ Wi  # (k, 6, 3)
    H = np.einsum("kij,kjl->il", JtW, J)
    g = np.einsum("kij,kj->i", JtW, e)
    m2 = np.einsum("ki,kij,kj->k", e, Wi, e)
    return H, g, e, m2


@dataclass(frozen=True)
class PoseMeasurement:
    """One pose measurement of the sample by the tracker.

    Attributes
    ----------
    T_rig_sample : (4, 4) float
        ``p_rig = T_rig_sample @ p_sample``, metres.
    covariance : (6, 6) float
        (rotation vector, translation) covariance in (rad, m)², rig-side rotation perturbation.
    marker_ids : (k,) int
        Reference markers used (rows of ``P_sample``).
    tracks : (k, C) int
        For each marker used, its detection index in each camera (-1: not seen).
    points_rig : (k, 3) float
        Their triangulated positions, metres.
    point_covariances : (k, 3, 3) float, m²
    residuals_m : (k,) float
        ``|q_i - T_rig_sample p_i|``, metres.
    chi2 : float
        Weighted fit χ² (``3k - 6`` dof).
    registration_rms_m : float
        RMS of the registration (unweighted Kabsch) residuals, metres.
    markers_per_camera : (C,) int
        How many used markers each camera saw.
    reprojection_rms_px : (C,) float
        RMS distance between each camera's detections of the used markers and the
        projection of the fitted model points ``T_rig_sample p_i`` (0 where none).
    rejected_detections : tuple of (camera name, detection index, reason)
    rejected_points : tuple of (position_rig (3,) tuple, reason)
    timings_s : dict
        Seconds spent in each stage.
    covariance_systematic : (6, 6) float
        Pose covariance from the rig calibration's uncertainty (zero without one), (rad, m)²;
        the same error for every frame measured with this calibration (module docstring).
    calibration_jacobian : (6, 23 C) float or None
        ``∂δ/∂θ`` of the pose with respect to the stacked camera parameters
        (:mod:`finepose.camera.uncertainty` layout); lets a caller combine the systematic
        parts of several poses with their correlation (``D_1 Σ_θ D_2ᵀ``).
    perspective_corrected : bool
        Whether the ellipse-centre (perspective) bias of the detections was corrected.
    reference_jacobian : (6, 3 N) float or None
        ``∂δ/∂p`` of the pose with respect to every reference marker position (sample frame, all N
        markers, zero columns for markers not used). With the scan's per-marker covariance it
        gives the scan's share of the difference of two poses (markers common to both cancel).
    covariance_reference : (6, 6) float or None
        The part of ``covariance`` due to the reference scan's marker error (``reference_sigma_m``):
        fixed on the sample, so it does not average over frames and cancels between poses of the
        same sample at the same orientation. ``covariance - covariance_reference`` is the image noise.
    """

    T_rig_sample: np.ndarray
    covariance: np.ndarray
    marker_ids: np.ndarray
    tracks: np.ndarray
    points_rig: np.ndarray
    point_covariances: np.ndarray
    residuals_m: np.ndarray
    chi2: float
    registration_rms_m: float
    markers_per_camera: np.ndarray
    reprojection_rms_px: np.ndarray
    rejected_detections: tuple
    rejected_points: tuple
    timings_s: dict
    covariance_systematic: np.ndarray | None = None
    calibration_jacobian: np.ndarray | None = None
    perspective_corrected: bool = False
    covariance_reference: np.ndarray | None = None
    reference_jacobian: np.ndarray | None = None

    def __post_init__(self):
        if self.covariance_systematic is None:
            object.__setattr__(self, "covariance_systematic", np.zeros((6, 6)))

    @property
    def covariance_total(self) -> np.ndarray:
        """(6, 6) random + systematic pose covariance (one pose, in the rig frame)."""
        return self.covariance + self.covariance_systematic

    @property
    def n_markers(self) -> int:
        return int(self.marker_ids.size)

    @property
    def angle_sigma_rad(self) -> np.ndarray:
        """(3,) σ of the rotation-vector components, rad."""
        return np.sqrt(np.diag(self.covariance)[:3])

    @property
    def position_sigma_m(self) -> np.ndarray:
        """(3,) σ of the translation components, m."""
        return np.sqrt(np.diag(self.covariance)[3:])


class Tracker:
    """Measures the sample pose from one set of per-camera detections.

    Parameters
    ----------
    rig : CameraRig
        The *estimated* (calibrated) rig.
    P_sample : (N, 3) float
        Reference marker centres in the sample frame, metres.
    normals : (N, 3) float, optional
        Marker normals (sample frame). Enables the check that every camera that
        used a marker sees its front face.
    diameters : (N,) float, optional
        Marker diameters, metres. With detection diameters, enables a size check.
    tolerance : float
        Registration distance tolerance, metres (``register_markers``), also the
        largest accepted fit residual of a point.
    reference_sigma_m : float
        Isotropic σ of the reference marker positions (scan error), metres; enters the point weights.
    max_epipolar_px : float
        Epipolar gate of the correspondence search, px.
    workspace : ((3,), (3,)) or None
        Rig-frame box ``(centre, half_extents)`` that holds every marker, metres.
    max_view_angle_rad : float
        With ``normals``: markers seen more obliquely by a camera that used them are rejected.
    max_size_ratio : float
        With ``diameters`` and detection diameters: the largest accepted ratio
        between the triangulated and the reference diameter.
    min_markers : int
        Fewest markers for a pose.
    calibration_covariance : RigCovariance, optional
        Uncertainty of the rig's calibration; propagated into ``covariance_systematic``.
    correct_perspective : bool
        With ``normals`` and ``diameters``: the detections are raw ellipse centres; subtract the
        perspective bias (ellipse centre minus projected circle centre, computed exactly from
        the fitted pose, :func:`finepose.camera.ellipse_centres`) and update the points and the
        pose to first order. Leave False when the detector has already corrected the bias
        (``finepose.markers`` with intrinsics and normals).
    """

    def __init__(
        self,
        rig: CameraRig,
        P_sample,
        *,
        normals=None,
        diameters=None,
        tolerance: float = 5e-5,
        reference_sigma_m: float = 0.0,
        max_epipolar_px: float = 2.0,
        workspace=((0.0, 0.0, 0.0), (0.25, 0.25, 0.25)),
        max_view_angle_rad: float = np.deg2rad(85.0),
        max_size_ratio: float = 1.5,
        min_markers: int = 4,
        calibration_covariance: RigCovariance | None = None,
        correct_perspective: bool = False,
    ):
        if not isinstance(rig, CameraRig):
            raise InputError(f"rig: expected a CameraRig, got {type(rig).__name__}")
        self.rig = rig
        self.P_sample = as_points(P_sample, "P_sample", min_points=3).copy()
        n = self.P_sample.shape[0]
        self.normals = None
        if normals is not None:
            nrm = as_points(normals, "normals")
            if nrm.shape != (n, 3):
                raise ShapeError(f"normals: expected shape ({n}, 3), got {nrm.shape}")
            self.normals = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        self.diameters = None
        if diameters is not None:
            d = np.asarray(diameters, dtype=np.float64)
            if d.shape != (n,) or np.any(~(d > 0)):
                raise ShapeError(f"diameters: expected {n} positive values (metres), got shape {d.shape}")
            self.diameters = d
        from ..validate import bounded_int, number

        # Every number in a physical range (metres, px, rad), every count bounded (issue 18).
        for key, v, lo, hi, lo_open in (("tolerance", tolerance, 0.0, 10e-3, True),
                                        ("reference_sigma_m", reference_sigma_m, 0.0, 1e-3, False),
                                        ("max_epipolar_px", max_epipolar_px, 0.0, 1000.0, True),
                                        ("max_view_angle_rad", max_view_angle_rad, 0.0, np.pi / 2, True),
                                        ("max_size_ratio", max_size_ratio, 1.0, 100.0, False)):
            number(v, key, "Tracker", lo=lo, hi=hi, lo_open=lo_open, error=InputError)
        if isinstance(min_markers, (int, np.integer)) and not isinstance(min_markers, bool) and min_markers < 3:
            raise InputError(f"min_markers: a pose needs at least 3 markers, got {min_markers}")
        min_markers = bounded_int(min_markers, "min_markers", 3, 100_000, "Tracker", error=InputError)
        self.tolerance = float(tolerance)
        self.reference_sigma_m = float(reference_sigma_m)
        self.max_epipolar_px = float(max_epipolar_px)
        self.workspace = workspace
        self.max_view_angle_rad = float(max_view_angle_rad)
        self.max_size_ratio = float(max_size_ratio)
        self.min_markers = int(min_markers)
        if calibration_covariance is not None:
            if not isinstance(calibration_covariance, RigCovariance):
                raise InputError(f"calibration_covariance: expected a RigCovariance, got {type(calibration_covariance).__name__}")
            calibration_covariance = calibration_covariance.for_rig(rig)
        self.calibration_covariance = calibration_covariance
        self.correct_perspective = bool(correct_perspective)
        if self.correct_perspective and (self.normals is None or self.diameters is None):
            raise InputError("correct_perspective needs the marker normals and diameters")

    def measure(self, detections: Detections) -> PoseMeasurement:
        """Measure ``T_rig_sample`` from one set of detections.

        Raises
        ------
        TrackingError
            Too few markers, or the registration failed (the message says why).
        """
        from ..registration import register_markers

        t0 = time.perf_counter()
        rig = self.rig
        det = detections.for_rig(rig)
        corr = match_detections(
            rig, det, max_epipolar_px=self.max_epipolar_px, workspace=self.workspace, max_size_ratio=self.max_size_ratio
        )
        t1 = time.perf_counter()
        rej_det = [(rig[c].name, n, r) for c, n, r in corr.rejected]
        uv, cov = tracks_to_arrays(det, corr.tracks)
        tri = triangulate(rig, uv, cov_uv=cov)
        t2 = time.perf_counter()
        rej_pts = []
        for row, reason in tri.rejected:
            for c in range(len(rig)):
                if corr.tracks[row, c] >= 0:
                    rej_det.append((rig[c].name, int(corr.tracks[row, c]), f"track not triangulated: {reason}"))
        tracks = corr.tracks[tri.index]
        Q, SQ = tri.points, tri.covariances
        if Q.shape[0] < self.min_markers:
            raise TrackingError(
                f"only {Q.shape[0]} markers were triangulated (need {self.min_markers}); "
                f"detections per camera: {det.counts}; check that the cameras see the sample and the rig calibration"
            )
        try:
            reg = register_markers(self.P_sample, Q, tolerance=self.tolerance)
        except RegistrationError as exc:
            raise TrackingError(f"registration of {Q.shape[0]} triangulated markers failed: {exc}") from exc
        t3 = time.perf_counter()
        pairs = np.asarray(reg.pairs, dtype=int)
        qi, pi = pairs[:, 0], pairs[:, 1]
        T = invert(reg.T_ref_meas)
        # Points the registration left out (its outlier test compares residuals with the
        # others' spread, which systematic calibration error inflates) come back if they
        # lie within the tolerance of a still unused marker under the registered pose.
        qi, pi = self._recover(T, Q, qi, pi)
        matched = np.zeros(Q.shape[0], dtype=bool)
        matched[qi] = True
        for q in np.nonzero(~matched)[0]:
            rej_pts.append((tuple(Q[q].tolist()), "matches no reference marker (registration)"))

        keep = self._plausible(T, Q, qi, pi, tracks, det, rej_pts)
        qi, pi = qi[keep], pi[keep]
        fit = None
        for _ in range(Q.shape[0]):
            if qi.size < self.min_markers:
                raise TrackingError(
                    f"only {qi.size} markers remain after registration and checks (need {self.min_markers})"
                )
            try:
                fit = fit_pose_weighted(
                    self.P_sample[pi], Q[qi], SQ[qi], T,
                    cov_P=self.reference_sigma_m if self.reference_sigma_m > 0 else None,
                )
            except DegenerateError as exc:
                raise TrackingError(f"pose fit failed: {exc}") from exc
            worst = int(np.argmax(fit.residuals_m))
            if fit.residuals_m[worst] <= self.tolerance:
                break
            rej_pts.append(
                (tuple(Q[qi[worst]].tolist()), f"fit residual {fit.residuals_m[worst] * 1e6:.1f} µm > tolerance {self.tolerance * 1e6:.1f} µm")
            )
            qi, pi = np.delete(qi, worst), np.delete(pi, worst)
            T = fit.T_meas_ref
        T = fit.T_meas_ref
        # Guided matching: with the pose known, markers still missing are looked for at their
        # predicted pixels among the detections no used track holds. This recovers a marker
        # whose detection a false two-view pair had taken (the registration drops that pair).
        add_tracks, add_p, add_Q, add_S = self._guided(T, det, tracks[qi], pi)
        if add_p.size:
            tracks = np.concatenate([tracks, add_tracks])
            new_q = np.arange(Q.shape[0], Q.shape[0] + add_p.size)
            Q, SQ = np.concatenate([Q, add_Q]), np.concatenate([SQ, add_S])
            qi, pi = np.r_[qi, new_q], np.r_[pi, add_p]
            fit = fit_pose_weighted(
                self.P_sample[pi], Q[qi], SQ[qi], T, cov_P=self.reference_sigma_m if self.reference_sigma_m > 0 else None
            )
            T = fit.T_meas_ref
            rej_det = [r for r in rej_det if not np.any(add_tracks[:, rig.index(r[0])] == r[1])]
        # Perspective correction and the calibration's share of the covariance, both first order.
        Q = Q.copy()
        T, cov_sys, D_cal, corrected, cov_ref, D_ref = self._first_order(T, fit, Q, SQ, qi, pi, tracks, det)
        t4 = time.perf_counter()

        # Per-camera reprojection of the fitted model points.
        C = len(rig)
        model = apply(T, self.P_sample[pi])
        per_cam = np.zeros(C, dtype=int)
        rms = np.zeros(C)
        for c, cam in enumerate(rig):
            sel = tracks[qi, c] >= 0
            per_cam[c] = int(sel.sum())
            if per_cam[c]:
                Pc = apply(cam.T_cam_rig, model[sel])
                if np.all(Pc[:, 2] > 0):
                    r = _project_unchecked(cam.intrinsics, Pc) - det.uv[c][tracks[qi[sel], c]]
                    rms[c] = float(np.sqrt(np.mean(np.sum(r * r, axis=1))))
        order = np.argsort(pi)
        qi, pi = qi[order], pi[order]
        res_m = np.linalg.norm(Q[qi] - apply(T, self.P_sample[pi]), axis=1)
        return PoseMeasurement(
            T_rig_sample=T,
            covariance=fit.covariance,
            marker_ids=pi.copy(),
            tracks=tracks[qi].copy(),
            points_rig=Q[qi].copy(),
            point_covariances=SQ[qi].copy(),
            residuals_m=res_m,
            chi2=fit.chi2,
            registration_rms_m=float(reg.rms),
            markers_per_camera=per_cam,
            reprojection_rms_px=rms,
            rejected_detections=tuple(rej_det),
            rejected_points=tuple(rej_pts),
            timings_s={
                "correspondence": t1 - t0,
                "triangulation": t2 - t1,
                "registration": t3 - t2,
                "pose_fit": t4 - t3,
                "total": time.perf_counter() - t0,
            },
            covariance_systematic=cov_sys,
            calibration_jacobian=D_cal,
            perspective_corrected=corrected,
            covariance_reference=cov_ref,
            reference_jacobian=D_ref,
        )

    def _first_order(self, T, fit, Q, SQ, qi, pi, tracks, det):
        """Perspective correction (optional) and the systematic covariance of the fitted pose.

        Updates ``Q[qi]`` in place when correcting; returns ``(T, covariance_systematic,
        calibration_jacobian, corrected, covariance_reference, reference_jacobian)``.
        """
        rig = self.rig
        C = len(rig)
        need_cal = self.calibration_covariance is not None
        k = qi.size
        R = T[:3, :3]
        SP = self.reference_sigma_m**2 * np.eye(3)
        W = np.linalg.inv(SQ[qi] + (R @ SP @ R.T)[None])  # (k, 3, 3) the fit's weights
        RP = self.P_sample[pi] @ R.T
        J = np.zeros((k, 3, 6))
        J[:, :, :3] = -skew(RP)
        J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
        M = np.swapaxes(J, 1, 2) @ W  # (k, 6, 3)
        Hinv = fit.covariance
        # H⁻¹ (Σ Mᵢ R Σ_P Rᵀ Mᵢᵀ) H⁻¹: the reference scan's share of H⁻¹ = H⁻¹ H H⁻¹
        cov_ref = Hinv @ np.einsum("kij,jl,kml->im", M, R @ SP @ R.T, M) @ Hinv
        cov_ref = 0.5 * (cov_ref + cov_ref.T)
        # e_i = q_i - (R p_i + t): a reference error δp_i moves the pose by H⁻¹ M_i (-R δp_i)... up to sign
        D_ref = np.zeros((6, 3 * self.P_sample.shape[0]))
        G = -Hinv @ M @ R  # (k, 6, 3) broadcast: Hinv (6,6) @ M (k,6,3) @ R (3,3)
        for j, m_id in enumerate(pi):
            D_ref[:, 3 * m_id : 3 * m_id + 3] = G[j]
        if not (need_cal or self.correct_perspective):
            return T, np.zeros((6, 6)), None, False, cov_ref, D_ref
        X = Q[qi]
        du_sum = np.zeros((k, 3))
        D = np.zeros((6, N_CAMERA_PARAMS * C)) if need_cal else None
        centres = apply(T, self.P_sample[pi]) if self.correct_perspective else None
        for c, cam in enumerate(rig):
            sel = np.nonzero(tracks[qi, c] >= 0)[0]
            if sel.size == 0:
                continue
            Rc, tc = cam.T_cam_rig[:3, :3], cam.T_cam_rig[:3, 3]
            Pc = X[sel] @ Rc.T + tc
            _, Jp = _project_jacobian_unchecked(cam.intrinsics, Pc)  # (n, 2, 3)
            A = Jp @ Rc  # d uv / d X (rig)
            Sinv = np.linalg.inv(det.cov[c][tracks[qi[sel], c]])  # (n, 2, 2)
            AtS = np.swapaxes(A, 1, 2) @ Sinv  # (n, 3, 2)
            if self.correct_perspective:
                Pm = centres[sel] @ Rc.T + tc
                nm = (self.normals[pi[sel]] @ R.T) @ Rc.T
                xe, xc = ellipse_centres(Pm, nm, 0.5 * self.diameters[pi[sel]])
                b = _pixels_of(cam.intrinsics, xe) - _pixels_of(cam.intrinsics, xc)  # (n, 2) bias, px
                du_sum[sel] -= np.einsum("nij,nj->ni", AtS, b)
            if need_cal:
                B = np.concatenate(
                    [project_intrinsics_jacobian(cam.intrinsics, Pc), Jp @ -skew(Pc), -Jp @ Rc], axis=2
                )  # (n, 2, 23)
                dX = -SQ[qi[sel]] @ (AtS @ B)  # (n, 3, 23)
                D[:, N_CAMERA_PARAMS * c : N_CAMERA_PARAMS * (c + 1)] = Hinv @ np.einsum("nij,njk->ik", M[sel], dX)
        corrected = False
        if self.correct_perspective:
            dQ = np.einsum("kij,kj->ki", SQ[qi], du_sum)
            Q[qi] = X + dQ
            d = Hinv @ np.einsum("kij,kj->i", M, dQ)
            T = transform_from(matrix_from_rotvec(d[:3]) @ R, T[:3, 3] + d[3:])
            corrected = True
        cov_sys = np.zeros((6, 6))
        if need_cal:
            cov_sys = D @ self.calibration_covariance.covariance @ D.T
            cov_sys = 0.5 * (cov_sys + cov_sys.T)
        return T, cov_sys, D, corrected, cov_ref, D_ref

    def _guided(self, T, det, used_tracks, pi):
        rig = self.rig
        C = len(rig)
        missing = np.setdiff1d(np.arange(self.P_sample.shape[0]), pi)
        empty = (np.zeros((0, C), dtype=int), np.zeros(0, dtype=int), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        if missing.size == 0:
            return empty
        uv_pred, vis = rig.project(apply(T, self.P_sample[missing]))
        cand = -np.ones((missing.size, C), dtype=int)
        for c in range(C):
            n = det.uv[c].shape[0]
            if n == 0:
                continue
            free = np.ones(n, dtype=bool)
            free[used_tracks[:, c][used_tracks[:, c] >= 0]] = False
            d = np.linalg.norm(uv_pred[c][:, None, :] - det.uv[c][None, :, :], axis=2)
            d = np.where(vis[c][:, None] & free[None, :], d, np.inf)
            best = np.argmin(d, axis=1)
            ok = d[np.arange(missing.size), best] <= self.max_epipolar_px
            # a detection claimed by two markers is given to neither
            claimed = np.bincount(best[ok], minlength=n)
            ok &= claimed[best] == 1
            cand[ok, c] = best[ok]
        rows = np.nonzero((cand >= 0).sum(axis=1) >= 2)[0]
        if rows.size == 0:
            return empty
        uv, cov = tracks_to_arrays(det, cand[rows])
        tri = triangulate(rig, uv, cov_uv=cov)
        if tri.index.size == 0:
            return empty
        rows = rows[tri.index]
        model = apply(T, self.P_sample[missing[rows]])
        good = np.linalg.norm(tri.points - model, axis=1) <= self.tolerance
        return cand[rows[good]], missing[rows[good]], tri.points[good], tri.covariances[good]

    def _recover(self, T, Q, qi, pi):
        free_q = np.setdiff1d(np.arange(Q.shape[0]), qi)
        free_p = np.setdiff1d(np.arange(self.P_sample.shape[0]), pi)
        if free_q.size == 0 or free_p.size == 0:
            return qi, pi
        model = apply(T, self.P_sample[free_p])
        d = np.linalg.norm(Q[free_q][:, None, :] - model[None, :, :], axis=2)
        add_q, add_p = [], []
        for n in np.argsort(d.min(axis=1)):
            m = int(np.argmin(d[n]))
            if d[n, m] <= self.tolerance and free_p[m] not in add_p:
                add_q.append(int(free_q[n]))
                add_p.append(int(free_p[m]))
        return np.r_[qi, np.array(add_q, dtype=int)], np.r_[pi, np.array(add_p, dtype=int)]

    def _plausible(self, T, Q, qi, pi, tracks, det, rej_pts) -> np.ndarray:
        """Physical checks of registered pairs: front face towards every camera used, size."""
        keep = np.ones(qi.size, dtype=bool)
        rig = self.rig
        if self.normals is not None:
            n_rig = self.normals[pi] @ T[:3, :3].T
            cmin = np.cos(self.max_view_angle_rad)
            for c in range(len(rig)):
                sel = tracks[qi, c] >= 0
                los = rig[c].centre_rig - Q[qi]
                cosv = np.einsum("ij,ij->i", n_rig, los) / np.linalg.norm(los, axis=1)
                bad = sel & (cosv < cmin) & keep
                for k in np.nonzero(bad)[0]:
                    rej_pts.append((tuple(Q[qi[k]].tolist()), f"marker {pi[k]} faces away from camera {rig[c].name}"))
                keep &= ~bad
        if self.diameters is not None:
            est = np.zeros(qi.size)
            for c, cam in enumerate(rig):
                sel = tracks[qi, c] >= 0
                if not np.any(sel):
                    continue
                d_px = det.diameter_px[c][tracks[qi[sel], c]]
                z = apply(cam.T_cam_rig, Q[qi[sel]])[:, 2]
                f = np.sqrt(cam.intrinsics.fx * cam.intrinsics.fy)
                D = np.where(np.isfinite(d_px), d_px * z / f, 0.0)
                est[sel] = np.maximum(est[sel], D)
            known = est > 0
            ratio = np.where(known, np.maximum(est, 1e-12) / self.diameters[pi], 1.0)
            ratio = np.maximum(ratio, 1.0 / ratio)
            bad = known & (ratio > self.max_size_ratio) & keep
            for k in np.nonzero(bad)[0]:
                rej_pts.append(
                    (tuple(Q[qi[k]].tolist()), f"apparent diameter {est[k] * 1e3:.2f} mm does not match marker {pi[k]} ({self.diameters[pi[k]] * 1e3:.2f} mm)")
                )
            keep &= ~bad
        return keep


def _pixels_of(intr, xy) -> np.ndarray:
    """Pixels of undistorted normalised coordinates ``(n, 2)`` (distortion applied)."""
    return _to_pixels(intr, distort(intr, xy))
