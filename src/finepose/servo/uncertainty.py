"""Expanded uncertainty of a 3-D error vector from its covariance (GUM), and the servo's budget.

For a measured 3-D quantity (position error at the target point, or the rotation vector of the
angle error) with covariance ``Σ``:

* per component, the GUM expanded uncertainty with coverage factor ``k = 2``: ``U_i = 2 σ_i``;
* for the *length* of the error, :func:`u95_radius`: the radius ``U95`` of the ball around the
  estimate that holds 95 % of ``N(0, Σ)``, i.e. ``P(|x - x̂| ≤ U95) = 0.95``. This is not
  ``2 σ``: for an isotropic 3-D error, ``|x - x̂| ≤ 2 σ`` holds only 73.9 % (χ²₃), ``U95 = 2.796 σ``;
* :func:`bound95`: the radius ``R`` with ``P(|x| ≤ R) = 0.95`` for ``x ~ N(x̂, Σ)`` — a 95 %
  upper bound on the error's length given the estimate ``x̂``.

Both solve ``P(Σ λ_i (z_i + δ_i)² ≤ r²) = 0.95`` for the eigenvalues ``λ_i`` of ``Σ`` (a
generalised χ², :func:`quadratic_form_cdf`) by bisection.

:func:`target_budget` assembles the servo's covariance of the achieved error against the gauge
volume (docs/uncertainty.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import skew

__all__ = ["TargetUncertainty", "bound95", "expanded_k2", "quadratic_form_cdf", "target_budget", "u95_radius"]


def _check_cov(cov) -> np.ndarray:
    S = np.asarray(cov, dtype=np.float64)
    if S.ndim != 2 or S.shape[0] != S.shape[1] or S.shape[0] < 1:
        raise ShapeError(f"covariance: expected a square (n, n) matrix, got shape {S.shape}")
    if not np.all(np.isfinite(S)):
        raise InputError("covariance: must be finite")
    S = 0.5 * (S + S.T)
    if np.linalg.eigvalsh(S)[0] < -1e-9 * max(np.abs(S).max(), 1e-300):
        raise InputError("covariance: must be positive semi-definite")
    return S


def quadratic_form_cdf(r2, eigenvalues, shifts=None):
    """``P(Σ λ_i (z_i + δ_i)² ≤ r2)`` for independent standard normal ``z_i`` (``r2`` scalar or array).

    Exact in the direction of the largest ``λ`` (the one-degree-of-freedom non-central χ²,
    ``Φ(√(t/λ) - δ) - Φ(-√(t/λ) - δ)``), averaged over the other directions on a fixed
    scrambled Sobol set of 2¹³ points (quasi-Monte Carlo; error ~1e-4, deterministic).
    """
    from scipy.special import ndtr

    r2a = np.atleast_1d(np.asarray(r2, dtype=np.float64))
    lam = np.asarray(eigenvalues, dtype=np.float64).reshape(-1)
    dl = np.zeros_like(lam) if shifts is None else np.asarray(shifts, dtype=np.float64).reshape(-1)
    keep = lam > 0
    if not np.any(keep):
        out = np.where(r2a >= 0, 1.0, 0.0)
    else:
        lam, dl = lam[keep], dl[keep]
        i = int(np.argmax(lam))
        rest = np.delete(np.arange(lam.size), i)
        base = np.sum(lam[rest] * (_sobol_normals(rest.size) + dl[rest]) ** 2, axis=1) if rest.size else np.zeros(1)
        t = r2a[None, :] - base[:, None]  # (points, radii)
        q = np.sqrt(np.clip(t, 0.0, None) / lam[i])
        out = np.mean(np.where(t > 0, ndtr(q - dl[i]) - ndtr(-q - dl[i]), 0.0), axis=0)
        out = np.where(r2a > 0, out, 0.0)
    return float(out[0]) if np.ndim(r2) == 0 else out


_SOBOL: dict = {}


def _sobol_normals(d: int) -> np.ndarray:
    if d not in _SOBOL:
        from scipy.stats import qmc
        from scipy.special import ndtri

        u = qmc.Sobol(d, scramble=True, seed=12345).random_base2(13)
        _SOBOL[d] = ndtri(np.clip(u, 1e-12, 1 - 1e-12))
    return _SOBOL[d]


def _radius(cov, mean, p: float) -> float:
    S = _check_cov(cov)
    if not 0 < p < 1:
        raise InputError(f"probability: must lie in (0, 1), got {p}")
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    if w.max() <= 0:
        return float(np.linalg.norm(mean))
    m = V.T @ np.asarray(mean, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(w > 0, m / np.sqrt(np.where(w > 0, w, 1.0)), 0.0)
    off = float(np.sum(np.where(w > 0, 0.0, m**2)))  # mean along null directions: a fixed length
    from scipy.optimize import brentq

    def g(r):
        return quadratic_form_cdf(r * r - off, w, delta) - p

    lo, hi = float(np.sqrt(off)), float(np.sqrt(np.sum(w) + np.sum(m**2)))
    while g(hi) < 0:
        hi *= 2.0
    return float(brentq(g, lo, hi, xtol=1e-12, rtol=1e-6))


def u95_radius(cov, p: float = 0.95) -> float:
    """Radius ``U`` with ``P(|x - x̂| ≤ U) = p`` for ``x - x̂ ~ N(0, cov)`` (same units as √cov)."""
    S = _check_cov(cov)
    return _radius(S, np.zeros(S.shape[0]), p)


def bound95(estimate, cov, p: float = 0.95) -> float:
    """Radius ``R`` with ``P(|x| ≤ R) = p`` for ``x ~ N(estimate, cov)``: a bound on the error's length."""
    S = _check_cov(cov)
    e = np.asarray(estimate, dtype=np.float64).reshape(-1)
    if e.shape != (S.shape[0],):
        raise ShapeError(f"estimate: expected {S.shape[0]} values, got shape {e.shape}")
    return _radius(S, e, p)


def expanded_k2(cov) -> np.ndarray:
    """Per-component expanded uncertainty ``2 σ_i`` (GUM, k = 2)."""
    return 2.0 * np.sqrt(np.clip(np.diag(_check_cov(cov)), 0.0, None))


# --------------------------------------------------------------------------- servo budget
@dataclass(frozen=True)
class TargetUncertainty:
    """Uncertainty of the achieved pose at one target, against the gauge volume (SI units).

    ``estimate`` is the servo's own (measured) error; the true error lies around it with the
    given covariances. ``parts`` holds each source's (3, 3) covariance of the position error
    (key ``"position/<source>"``) and of the angle error's rotation vector (``"angle/<source>"``).
    """

    position_estimate: np.ndarray
    position_covariance: np.ndarray
    angle_estimate: np.ndarray
    angle_covariance: np.ndarray
    parts: dict

    def to_dict(self) -> dict:
        """JSON-ready dictionary (µm and degrees), keys as in docs/uncertainty.md."""
        P, A = self.position_covariance, self.angle_covariance
        deg = np.degrees
        out = {
            "position_estimate_um": (self.position_estimate * 1e6).tolist(),
            "position_k2_um": (expanded_k2(P) * 1e6).tolist(),
            "position_U95_um": u95_radius(P) * 1e6,
            "position_bound95_um": bound95(self.position_estimate, P) * 1e6,
            "angle_estimate_deg": deg(self.angle_estimate).tolist(),
            "angle_k2_deg": deg(expanded_k2(A)).tolist(),
            "angle_U95_deg": float(deg(u95_radius(A))),
            "angle_bound95_deg": float(deg(bound95(self.angle_estimate, A))),
            "budget_sigma_um": {},
            "budget_sigma_deg": {},
        }
        for k, S in self.parts.items():
            kind, src = k.split("/", 1)
            tr = float(np.trace(S))
            # a cross-covariance share (calibration_reference) may be negative: signed root
            s = float(np.sign(tr) * np.sqrt(abs(tr))) if src == "calibration_reference" else float(np.sqrt(max(tr, 0.0)))
            if kind == "position":
                out["budget_sigma_um"][src] = s * 1e6
            else:
                out["budget_sigma_deg"][src] = float(deg(s))
        return out


def _point_jacobian(T_rig_sample, p_sample) -> np.ndarray:
    """(3, 6) ``∂p/∂δ`` of the rig-frame point ``T p_sample`` under the pose perturbation
    ``R = exp([δθ]×) R̂, t = t̂ + δt``: ``δp = -[R̂ p]× δθ + δt``."""
    Rp = T_rig_sample[:3, :3] @ np.asarray(p_sample, dtype=float)
    return np.hstack([-skew(Rp), np.eye(3)])


def target_budget(
    T_meas,
    T_des,
    p_target_sample,
    *,
    random_cov,
    systematic_jacobian=None,
    gauge_T_meas=None,
    gauge_random_cov=None,
    gauge_systematic_jacobian=None,
    calibration_covariance=None,
    gauge_alignment_sigma_m: float = 0.0,
    arm_sigma_m: float = 0.0,
    arm_sigma_rad: float = 0.0,
    reference_jacobian=None,
    gauge_reference_jacobian=None,
    reference_sigma_m: float = 0.0,
    gauge_p_target_sample=None,
    gauge_T_des=None,
    reference_covariance=None,
    calibration_reference_covariance=None,
    references=None,
) -> TargetUncertainty:
    """Covariance of the achieved error at a target defined against the gauge volume.

    The servo drives the *measured* pose ``T_meas`` to ``T_des``, which was set from the gauge
    volume's measurement ``gauge_T_meas`` plus an independent alignment. The true error is

        ε = ê - (m_t - m_g) + a + r

    with ``ê`` the measured error, ``m_t, m_g`` the tracker's errors at the target and at the
    gauge-volume measurement, ``a`` the alignment error and ``r`` the arm's motion after the
    last measurement. Random parts (image noise, averaged over the frames) are independent
    between the two measurements; the systematic part (rig calibration, ``D Δθ``) is the same
    ``Δθ`` at both, so only ``(J_t D_t - J_g D_g) Δθ`` remains: errors common to the gauge
    calibration and the target cancel. The reference scan's error of the markers is the same
    draw at both; only ``(J_t G_t - J_g G_g) δP`` remains (markers seen in one measurement and not
    in the other, changed weights, a turned sample).

    A target turned against the gauge-volume pose (``R_des = R_turn R_gauge_des``, the turn about
    the target point, e.g. ``finepose demo --directions``) inherits the gauge measurement's
    rotation error turned with it, ``R_turn m_g``: the angle parts of the gauge measurement are
    rotated by ``R_turn = R_des R_gauge_desᵀ`` (identity for the cube test's translations). The
    position of the target point is the gauge point's, whatever the turn.

    Parameters
    ----------
    T_meas, T_des : (4, 4) float
        Last measured and desired ``T_rig_sample``.
    p_target_sample : (3,) float
    random_cov : (6, 6) float
        Random (per-frame, averaged) covariance of the last measurement.
    systematic_jacobian, gauge_systematic_jacobian : (6, n) float, optional
        ``∂δ/∂θ`` of the two measurements (tracker ``calibration_jacobian``, averaged over frames).
    gauge_T_meas : (4, 4) float, optional
        Measured pose at the gauge-volume calibration (the same orientation if omitted).
    gauge_random_cov : (6, 6) float, optional
    calibration_covariance : (n, n) float, optional
        ``Σ_θ`` of the rig calibration.
    gauge_alignment_sigma_m : float
        σ per axis of the independent gauge-volume alignment.
    arm_sigma_m, arm_sigma_rad : float
        σ per axis of the arm's motion after the accepting measurement (0 if it holds still).
    reference_jacobian, gauge_reference_jacobian : (6, 3 N) float, optional
        ``∂δ/∂p`` of the two measurements with respect to the reference markers.
    reference_sigma_m : float
        σ per axis of each reference marker (scan error).
    gauge_p_target_sample : (3,) float, optional
        The sample point the gauge-volume measurement put at the gauge centre, if not
        ``p_target_sample`` (a run's points are other points of the sample than the calibration's).
    gauge_T_des : (4, 4) float, optional
        The gauge-volume pose the targets are defined from (``T_rig_sample`` at the gauge volume
        as calibrated); only its rotation is used, for ``R_turn``. Default: ``gauge_T_meas``
        (equal to first order: they differ by the arm's error at the gauge pose).
    reference_covariance : (3 N, 3 N) float, optional
        Full covariance of the reference markers' positions (sample frame), e.g. the rig
        refinement's posterior of the markers it adjusted; replaces ``reference_sigma_m²·I``.
    calibration_reference_covariance : (n, 3 N) float, optional
        Cross-covariance of the camera parameters and the reference markers where both were
        estimated jointly (the rig refinement); its share of the error is in ``parts`` under
        ``"<kind>/calibration_reference"`` (may have negative eigenvalues: the two errors partly
        compensate each other in the difference against the gauge volume).
    references : sequence of (weight, dict), optional
        Instead of the single gauge-volume measurement: the target is defined in a frame
        (``T_des = X T_inst``, the run's tracker-to-instrument transform ``X``) that several
        reference measurements made, as the signed sum ``Σ w_k e_k`` of their tracker errors at the
        gauge centre (a re-referenced run: ``X = E_n E_b⁻¹ X_b``, weights ±1). Each dict holds
        ``T_meas`` (4, 4), ``p_target_sample`` (3,) (the sample point at the gauge centre then),
        ``random_cov`` (6, 6), and optionally ``systematic_jacobian``, ``reference_jacobian`` and
        ``alignment_sigma_m`` (that reference's independent alignment). The turn of the target is
        inside ``X``'s argument, so no ``R_turn`` applies. Replaces every ``gauge_*`` argument. A
        weight may also be a (6, 6) matrix ``W_k`` on the reference's error as (rotation vector,
        shift of its point), e.g. ``w_k I + Δt G_k`` when a drift rate estimated from the same
        references is corrected in the estimate (``finepose.run.runner._Run.references``).

    Returns
    -------
    TargetUncertainty
        Estimate and covariance of the position error at ``p_target_sample`` (rig axes, m) and of
        the angle error's rotation vector (rad), with every source's share in ``parts``.
    """
    from ..geometry import as_transform, rotvec_from_matrix

    T_meas = as_transform(T_meas, "T_meas")
    T_des = as_transform(T_des, "T_des")
    p = np.asarray(p_target_sample, dtype=float).reshape(3)
    Tg_meas = T_meas if gauge_T_meas is None else as_transform(gauge_T_meas, "gauge_T_meas")
    Tg_des = Tg_meas if gauge_T_des is None else as_transform(gauge_T_des, "gauge_T_des")
    Rturn = T_des[:3, :3] @ Tg_des[:3, :3].T  # the target's turn against the gauge-volume pose
    Jt = _point_jacobian(T_meas, p)
    pg = p if gauge_p_target_sample is None else np.asarray(gauge_p_target_sample, dtype=float).reshape(3)
    Jg = _point_jacobian(Tg_meas, pg)
    e_pos = T_meas[:3, :3] @ p + T_meas[:3, 3] - (T_des[:3, :3] @ p + T_des[:3, 3])
    e_ang = rotvec_from_matrix(T_meas[:3, :3] @ T_des[:3, :3].T)
    parts = {}
    Ct = np.asarray(random_cov, dtype=float)
    parts["position/tracker_random"] = Jt @ Ct @ Jt.T
    parts["angle/tracker_random"] = Ct[:3, :3].copy()
    if references is not None:
        return _chain_budget(T_meas, p, Jt, e_pos, e_ang, Ct, parts, references, systematic_jacobian,
                             calibration_covariance, reference_jacobian, reference_sigma_m, arm_sigma_m, arm_sigma_rad,
                             reference_covariance, calibration_reference_covariance)
    if gauge_random_cov is not None:
        Cg = np.asarray(gauge_random_cov, dtype=float)
        parts["position/gauge_measurement_random"] = Jg @ Cg @ Jg.T
        parts["angle/gauge_measurement_random"] = Rturn @ Cg[:3, :3] @ Rturn.T
    cal = scan = None
    if systematic_jacobian is not None and calibration_covariance is not None:
        Dt = np.asarray(systematic_jacobian, dtype=float)
        Dg = np.zeros_like(Dt) if gauge_systematic_jacobian is None else np.asarray(gauge_systematic_jacobian, float)
        cal = (Jt @ Dt - Jg @ Dg, Dt[:3] - Rturn @ Dg[:3])
    if reference_jacobian is not None and (reference_sigma_m > 0 or reference_covariance is not None):
        Gt = np.asarray(reference_jacobian, dtype=float)
        Gg = np.zeros_like(Gt) if gauge_reference_jacobian is None else np.asarray(gauge_reference_jacobian, float)
        scan = (Jt @ Gt - Jg @ Gg, Gt[:3] - Rturn @ Gg[:3])
    _systematic_parts(parts, cal, scan, calibration_covariance, reference_covariance, reference_sigma_m,
                      calibration_reference_covariance)
    return _total(parts, e_pos, e_ang, float(gauge_alignment_sigma_m) ** 2, arm_sigma_m, arm_sigma_rad)


def _chain_budget(T_meas, p, Jt, e_pos, e_ang, Ct, parts, references, systematic_jacobian, calibration_covariance,
                  reference_jacobian, reference_sigma_m, arm_sigma_m, arm_sigma_rad, reference_covariance=None,
                  calibration_reference_covariance=None) -> TargetUncertainty:
    """:func:`target_budget` with ``references``: ``ε = ê + Σ w_k e_k - e_t + r`` (see there).

    A weight is a scalar ``w_k`` or a (6, 6) matrix ``W_k`` acting on the reference's error as the
    6-vector ``u_k = (δθ_k, J_k δ_k)`` (rotation vector, then the shift of its point, the gauge
    centre: the run's drift observations, ``run.runner._shift6``): a drift rate estimated from the
    same references and corrected in the estimate makes ``W_k = w_k I + Δt G_k`` (docs/run.md). The
    scalar path is the matrix path with ``W_k = w_k I`` and no angle-position cross terms."""
    Dt = None if systematic_jacobian is None else np.asarray(systematic_jacobian, dtype=float)
    Gt = None if reference_jacobian is None else np.asarray(reference_jacobian, dtype=float)
    Pd = None if Dt is None or calibration_covariance is None else Jt @ Dt
    Ad = None if Pd is None else Dt[:3].copy()
    Pg = None if Gt is None or (reference_sigma_m <= 0 and reference_covariance is None) else Jt @ Gt
    Ag = None if Pg is None else Gt[:3].copy()
    Pr, Ar, align = np.zeros((3, 3)), np.zeros((3, 3)), 0.0
    align_p, align_a = np.zeros((3, 3)), np.zeros((3, 3))  # alignments through matrix weights
    for w, ref in references:
        Jk = _point_jacobian(np.asarray(ref["T_meas"], float), np.asarray(ref["p_target_sample"], float).reshape(3))
        Ck = np.asarray(ref["random_cov"], dtype=float)
        sa = float(ref.get("alignment_sigma_m") or 0.0)
        if np.ndim(w) == 0:
            w = float(w)
            Lp, La = w * Jk, w * np.eye(3, 6)  # the reference's pose error into position, angle
            Pr += w * w * Jk @ Ck @ Jk.T
            Ar += w * w * Ck[:3, :3]
            align += w * w * sa ** 2
        else:
            W = np.asarray(w, dtype=float)
            if W.shape != (6, 6) or not np.all(np.isfinite(W)):
                raise ShapeError(f"references: a weight is a number or a finite (6, 6) matrix, got shape {W.shape}")
            L = W @ np.vstack([np.eye(3, 6), Jk])  # pose error δ_k -> (angle, position) through u_k
            Lp, La = L[3:], L[:3]
            Pr += Lp @ Ck @ Lp.T
            Ar += La @ Ck @ La.T
            align_p += sa ** 2 * W[3:, 3:] @ W[3:, 3:].T  # the alignment moves the shift of u_k only
            align_a += sa ** 2 * W[:3, 3:] @ W[:3, 3:].T
        Dk = ref.get("systematic_jacobian")
        if Pd is not None and Dk is not None:
            Dk = np.asarray(Dk, dtype=float)
            Pd = Pd - Lp @ Dk
            Ad = Ad - La @ Dk
        Gk = ref.get("reference_jacobian")
        if Pg is not None and Gk is not None:
            Gk = np.asarray(Gk, dtype=float)
            Pg = Pg - Lp @ Gk
            Ag = Ag - La @ Gk
    parts["position/gauge_measurement_random"] = Pr
    parts["angle/gauge_measurement_random"] = Ar
    _systematic_parts(parts, None if Pd is None else (Pd, Ad), None if Pg is None else (Pg, Ag), calibration_covariance,
                      reference_covariance, reference_sigma_m, calibration_reference_covariance)
    b = _total(parts, e_pos, e_ang, align, arm_sigma_m, arm_sigma_rad)
    if not (np.any(align_p) or np.any(align_a)):
        return b
    parts["position/gauge_alignment"] = parts["position/gauge_alignment"] + align_p
    parts["angle/gauge_alignment"] = align_a
    return TargetUncertainty(e_pos, b.position_covariance + align_p, e_ang, b.angle_covariance + align_a, parts)


def _systematic_parts(parts, cal, scan, calibration_covariance, reference_covariance, reference_sigma_m,
                      calibration_reference_covariance) -> None:
    """The systematic shares into ``parts``: ``cal`` / ``scan`` the (position (3, n), angle (3, n))
    Jacobians of the error against the gauge volume (target minus reference measurements) with
    respect to the camera parameters / the reference markers (None: no such share); the markers'
    covariance is ``reference_covariance`` or ``reference_sigma_m² I``, and their cross-covariance
    with the cameras (joint refinement) adds ``calibration_reference``."""
    if cal is not None:
        St = np.asarray(calibration_covariance, dtype=float)
        parts["position/tracker_systematic"] = cal[0] @ St @ cal[0].T
        parts["angle/tracker_systematic"] = cal[1] @ St @ cal[1].T
    if scan is None:
        return
    n3 = scan[0].shape[1]
    SP = float(reference_sigma_m) ** 2 * np.eye(n3) if reference_covariance is None else \
        np.asarray(reference_covariance, dtype=float)
    if SP.shape != (n3, n3):
        raise ShapeError(f"reference_covariance: expected ({n3}, {n3}), got {SP.shape}")
    parts["position/reference_scan"] = scan[0] @ SP @ scan[0].T
    parts["angle/reference_scan"] = scan[1] @ SP @ scan[1].T
    if calibration_reference_covariance is not None and cal is not None:
        X = np.asarray(calibration_reference_covariance, dtype=float)
        if X.shape != (cal[0].shape[1], n3):
            raise ShapeError(f"calibration_reference_covariance: expected ({cal[0].shape[1]}, {n3}), got {X.shape}")
        Pc, Ac = cal[0] @ X @ scan[0].T, cal[1] @ X @ scan[1].T
        parts["position/calibration_reference"] = Pc + Pc.T
        parts["angle/calibration_reference"] = Ac + Ac.T


def _total(parts, e_pos, e_ang, alignment_var, arm_sigma_m, arm_sigma_rad) -> TargetUncertainty:
    """Add the alignment (variance per axis, m²) and the arm's shares, and sum every share."""
    parts["position/gauge_alignment"] = float(alignment_var) * np.eye(3)
    parts["position/arm_after_acceptance"] = float(arm_sigma_m) ** 2 * np.eye(3)
    parts["angle/arm_after_acceptance"] = float(arm_sigma_rad) ** 2 * np.eye(3)
    P = sum(v for k, v in parts.items() if k.startswith("position/"))
    A = sum(v for k, v in parts.items() if k.startswith("angle/"))
    return TargetUncertainty(e_pos, P, e_ang, A, parts)
