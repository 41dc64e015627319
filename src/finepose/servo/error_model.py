"""A local model of the robot's positioning error, learned from every camera measurement.

A robot's systematic error (kinematic errors, compliance, backlash taken up from one side)
varies slowly over the workspace, while every move adds fresh repeatability noise. Correcting
each measured error in full (the paper's Eq. 3) therefore corrects the noise of the last move
too, and the next move lands with the difference of two noise draws (√2 × the repeatability).
Averaging the errors observed near a target — across the steps at one target and across the
targets visited before — estimates the systematic part alone.

The model stores, for every measurement, the error of the measured sample pose against the
pose the command should have produced with the calibrated transforms (the "expected" pose
``A = T_rig_base · T_base_flange_cmd · T_flange_sample``): a rotation ``δθ`` (rig frame, about
the target point) and a displacement ``δp`` of the target point, together with where it was
made: the target point ``p`` and the sample orientation ``R`` of ``A``.

Where an error is valid
-----------------------
The arm's error is a function of its joints; at one inverse-kinematics branch the joints are a
smooth function of the sample pose, so nearness in *pose* — position of the target point and
orientation of the sample — is nearness in joints, without the model needing the joints (the
calibrated chain, the planner and the user all speak poses). Turning the sample moves the
wrist joints by about the turn, and in the twin the error at the target point changes by
~2-3 µm per degree at small turns and by 30-150 µm over 45° (docs/servo.md), against ~0.5 µm
per millimetre of translation: 1° of turn is worth ~5 mm of translation, and errors measured
30° away say nothing about this orientation.

The estimate is a Gaussian-process posterior per error component, zero prior mean, kernel

    k(x, x') = σ_f² · exp(−|p − p'|² / (2 L_p²) − θ(R, R')² / (2 L_θ²)),

with ``θ`` the rotation angle between the two orientations, prior amplitude ``σ_f``
(``prior_pos`` / ``prior_ang``: the size of the open-loop error) and observation noise
``σ_n`` (``noise_pos`` / ``noise_ang``: the arm's repeatability with the tracker's noise).
So

* with no data near the query (a new orientation, a far position) the prediction falls to the
  prior, zero: the command is the calibrated chain's, the paper's Eq. (2); after the first
  measurement at the new target that measurement dominates, and the next command is the plain
  measured correction (the paper's Eq. 3, to ``σ_f² / (σ_f² + σ_n²)`` = 99.9 %);
* repeated measurements at one target, and nearby targets, are averaged by their correlation;
* the posterior standard deviation (:meth:`LocalErrorModel.predict_full`) grows with the
  distance from the data, up to ``σ_f``.

The data live in plain arrays (``_p``, ``_R``, ``_dp``, ``_dth``) in the order observed;
:meth:`LocalErrorModel.keep` removes observations (for forgetting after a detected change).

Change detection (issue 18): :meth:`LocalErrorModel.update` first tests every new observation
against the model's prediction at its pose (:meth:`LocalErrorModel.innovation`, a χ² of the
innovation against the observation noise, the prediction's own uncertainty and a misfit floor).
An innovation beyond the test's limit means the world no longer matches what was learned (the
sample bumped or re-gripped, the arm lagging): the model forgets every earlier observation
(:meth:`LocalErrorModel.forget`) instead of averaging the new error in, and keeps the new one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.stats import chi2 as _chi2

from ..errors import InputError
from ..geometry import (
    apply,
    invert,
    matrix_from_rotvec,
    rotvec_from_matrix,
    skew,
    transform_from,
)

__all__ = ["ErrorPrediction", "Innovation", "LocalErrorModel"]


@dataclass(frozen=True)
class ErrorPrediction:
    """The model's estimate at one pose (metres, radians).

    Attributes
    ----------
    dp, dth : (3,) float
        Predicted displacement of the target point and rotation (rig frame).
    sigma_pos, sigma_ang : float
        Posterior standard deviation per axis of ``dp`` and ``dth`` (``prior_*`` with no data near).
    n_eff : float
        Effective number of observations behind the estimate: the number of repeated measurements
        at the query that would leave the same position variance (~0 far from any data).
    """

    dp: np.ndarray
    dth: np.ndarray
    sigma_pos: float
    sigma_ang: float
    n_eff: float


@dataclass(frozen=True)
class Innovation:
    """Result of the change test on one observation (:meth:`LocalErrorModel.innovation`).

    Attributes
    ----------
    nu_pos : (3,) float
        Observed minus predicted displacement of the target point, m (rig frame).
    nu_ang : (3,) float
        Observed minus predicted rotation vector, rad.
    chi2 : float
        ``νᵀ S⁻¹ ν`` over both (6 degrees of freedom); 0 when there was nothing to predict from.
    limit : float
        The χ² above which the world is taken to have changed.
    n_eff : float
        Effective number of observations behind the prediction.
    changed : bool
    forgotten : int
        Observations dropped because of the change (filled by :meth:`LocalErrorModel.update`).
    """

    nu_pos: np.ndarray
    nu_ang: np.ndarray
    chi2: float
    limit: float
    n_eff: float
    changed: bool
    forgotten: int = 0


def _angles_between(R_many: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation angles (n,) between each of ``R_many`` (n, 3, 3) and ``R`` (3, 3)."""
    tr = np.einsum("nij,ij->n", R_many, R)  # trace(R_many[k]ᵀ R)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


class LocalErrorModel:
    """Gaussian-process estimate of the robot's error at the target point, local in position and orientation.

    Parameters
    ----------
    length_scale : float
        Position length scale ``L_p``, metres.
    angle_scale : float
        Orientation length scale ``L_θ``, radians (default 10°).
    prior_pos, prior_ang : float
        Prior standard deviation per axis of the error, metres and radians (300 µm, 0.03°).
    noise_pos, noise_ang : float
        Observation noise per axis, metres and radians (10 µm, 0.002°).
    max_observations : int
        Oldest observations are forgotten beyond this number (slow drift).
    noise : float, optional
        Old name of ``noise_pos``.
    """

    def __init__(
        self,
        *,
        length_scale: float = 100e-3,
        angle_scale: float = float(np.radians(10.0)),
        prior_pos: float = 300e-6,
        prior_ang: float = float(np.radians(0.03)),
        noise_pos: float = 10e-6,
        noise_ang: float = float(np.radians(0.002)),
        max_observations: int = 400,
        noise: float | None = None,
    ):
        if noise is not None:
            noise_pos = noise
        for name, v in (("length_scale", length_scale), ("angle_scale", angle_scale), ("prior_pos", prior_pos),
                        ("prior_ang", prior_ang), ("noise_pos", noise_pos), ("noise_ang", noise_ang)):
            if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
                raise InputError(f"LocalErrorModel: {name} must be a positive number (SI units), got {v!r}")
        if int(max_observations) < 1:
            raise InputError(f"max_observations must be >= 1, got {max_observations}")
        self.length_scale = float(length_scale)
        self.angle_scale = float(angle_scale)
        self.prior_pos, self.prior_ang = float(prior_pos), float(prior_ang)
        self.noise_pos, self.noise_ang = float(noise_pos), float(noise_ang)
        self.max_observations = int(max_observations)
        self._p = np.zeros((0, 3))
        self._R = np.zeros((0, 3, 3))
        self._dp = np.zeros((0, 3))
        self._dth = np.zeros((0, 3))
        self._cache = None  # (n, Cholesky factors) of the current data

    def __len__(self) -> int:
        return self._p.shape[0]

    # ------------------------------------------------------------------ data
    def observe(self, T_rig_sample_expected, T_rig_sample_measured, p_target_sample) -> None:
        """Record one measurement: the pose the command should have produced and the measured one."""
        A = np.asarray(T_rig_sample_expected, dtype=float)
        M = np.asarray(T_rig_sample_measured, dtype=float)
        p_t = np.asarray(p_target_sample, dtype=float).reshape(1, 3)
        if A.shape != (4, 4) or M.shape != (4, 4) or not (np.all(np.isfinite(A)) and np.all(np.isfinite(M))):
            raise InputError("LocalErrorModel.observe: expected two finite (4, 4) poses")
        pa = apply(A, p_t)[0]
        dp = apply(M, p_t)[0] - pa
        dth = rotvec_from_matrix(M[:3, :3] @ A[:3, :3].T)
        if not (np.all(np.isfinite(dp)) and np.all(np.isfinite(dth))):
            raise InputError("LocalErrorModel.observe: non-finite pose")
        k = self.max_observations
        self._p = np.vstack([self._p, pa])[-k:]
        self._R = np.concatenate([self._R, A[None, :3, :3]])[-k:]
        self._dp = np.vstack([self._dp, dp])[-k:]
        self._dth = np.vstack([self._dth, dth])[-k:]
        self._cache = None

    def keep(self, mask) -> None:
        """Keep only the observations where ``mask`` (n,) bool is true (in observation order)."""
        m = np.asarray(mask, dtype=bool).reshape(-1)
        if m.shape != (len(self),):
            raise InputError(f"LocalErrorModel.keep: mask of {len(self)} booleans expected, got shape {m.shape}")
        self._p, self._R, self._dp, self._dth = self._p[m], self._R[m], self._dp[m], self._dth[m]
        self._cache = None

    # ------------------------------------------------------------------ estimate
    def _correlation(self, p, R) -> np.ndarray:
        """Kernel correlations (n,) of the stored observations with the pose (p, R); R None: position only."""
        d2 = np.sum((self._p - p) ** 2, axis=1) / self.length_scale**2
        if R is not None:
            d2 = d2 + (_angles_between(self._R, R) / self.angle_scale) ** 2
        return np.exp(-0.5 * d2)

    def _factors(self):
        n = len(self)
        if self._cache is None or self._cache[0] != n:
            d2 = np.sum((self._p[:, None] - self._p[None]) ** 2, axis=2) / self.length_scale**2
            tr = np.einsum("aij,bij->ab", self._R, self._R)
            th = np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
            C = np.exp(-0.5 * (d2 + (th / self.angle_scale) ** 2))
            L_pos = np.linalg.cholesky(C + (self.noise_pos / self.prior_pos) ** 2 * np.eye(n))
            L_ang = np.linalg.cholesky(C + (self.noise_ang / self.prior_ang) ** 2 * np.eye(n))
            self._cache = (n, L_pos, L_ang)
        return self._cache[1], self._cache[2]

    def predict_full(self, p_rig, R_rig=None) -> ErrorPrediction:
        """Estimate at the rig-frame target point ``p_rig`` (3,) and sample orientation ``R_rig`` (3, 3).

        Without ``R_rig`` the orientation is ignored (every observation counts as if made at the
        query's orientation).
        """
        p = np.asarray(p_rig, dtype=float).reshape(3)
        R = None if R_rig is None else np.asarray(R_rig, dtype=float).reshape(3, 3)
        if len(self) == 0:
            return ErrorPrediction(np.zeros(3), np.zeros(3), self.prior_pos, self.prior_ang, 0.0)
        c = self._correlation(p, R)
        if R is None:  # orientation ignored: the data's own correlations must ignore it too
            d2 = np.sum((self._p[:, None] - self._p[None]) ** 2, axis=2) / self.length_scale**2
            C = np.exp(-0.5 * d2)
            n = len(self)
            Ls = (np.linalg.cholesky(C + (self.noise_pos / self.prior_pos) ** 2 * np.eye(n)),
                  np.linalg.cholesky(C + (self.noise_ang / self.prior_ang) ** 2 * np.eye(n)))
        else:
            Ls = self._factors()
        out = []
        for L, Y in zip(Ls, (self._dp, self._dth)):
            a = np.linalg.solve(L, c)  # L⁻¹ k*
            mean = np.linalg.solve(L.T, a) @ Y  # k*ᵀ (C + λI)⁻¹ Y
            out.append((mean, max(1.0 - float(a @ a), 0.0)))
        (dp, v_pos), (dth, v_ang) = out
        # m repeated observations at the query leave v = λ / (m + λ) of the prior variance: m = λ (1 − v) / v
        lam = (self.noise_pos / self.prior_pos) ** 2
        n_eff = float(min(lam * (1.0 - v_pos) / max(v_pos, 1e-12), len(self)))
        return ErrorPrediction(dp, dth, self.prior_pos * np.sqrt(v_pos), self.prior_ang * np.sqrt(v_ang), n_eff)

    def predict(self, p_rig, R_rig=None):
        """Estimated ``(δp (3,), δθ (3,), n_eff)`` at the target point ``p_rig`` (and orientation ``R_rig``)."""
        e = self.predict_full(p_rig, R_rig)
        return e.dp, e.dth, e.n_eff

    def expected_pose_for(self, T_rig_sample_des, p_target_sample) -> np.ndarray:
        """The pose ``A`` to command so that, with the predicted error, the sample lands at the target.

        The error maps ``A`` to ``E(A)``: rotation by ``δθ`` about the target point, then ``δp``.
        Solving ``E(A) = T_des`` gives ``R_A = exp(δθ)ᵀ R_des`` and ``p_A = p_des − δp``. The error
        is evaluated at the desired pose (the data are at expected poses a correction away, far
        inside the length scales).
        """
        T_des = np.asarray(T_rig_sample_des, dtype=float)
        p_t = np.asarray(p_target_sample, dtype=float).reshape(3)
        p_des = T_des[:3, :3] @ p_t + T_des[:3, 3]
        dp, dth, _ = self.predict(p_des, T_des[:3, :3])
        R_A = matrix_from_rotvec(dth).T @ T_des[:3, :3]
        return transform_from(R_A, (p_des - dp) - R_A @ p_t)

    @staticmethod
    def expected_pose(T_base_rig, T_base_flange_cmd, T_flange_sample) -> np.ndarray:
        """``T_rig_sample`` a command should produce with the calibrated transforms."""
        return invert(T_base_rig) @ T_base_flange_cmd @ T_flange_sample

    # ------------------------------------------------------------------ change detection (issue 18)
    # Kept apart from the prediction above: it uses only ``predict(p_rig, R_rig)``, ``observe(...)``,
    # ``keep(...)`` and ``len(self)``.
    #: Observation noise of one observation, per axis: the arm's repeatability (TX2-60L σ ≈ 8.3 µm)
    #: and the tracker, m / rad (the measurement's own covariance is added when given).
    change_sigma_pos: float = 10e-6
    change_sigma_ang: float = 3e-5
    #: What the model cannot explain at a new point (the arm's error varies over the kernel's reach
    #: faster than a plane), per axis, m / rad.
    change_floor_pos: float = 10e-6
    change_floor_ang: float = 3e-5
    #: False-alarm probability of one test.
    change_p_false: float = 1e-5

    def innovation(self, T_rig_sample_expected, T_rig_sample_measured, p_target_sample, *,
                   covariance=None) -> Innovation:
        """Test one observation against the model's prediction at its point (nothing is stored).

        Parameters
        ----------
        T_rig_sample_expected, T_rig_sample_measured : (4, 4) float
            As for :meth:`observe`.
        p_target_sample : (3,) float
        covariance : (6, 6) float, optional
            The measurement's covariance of ``(δθ, δt)`` (rad, m), added to the noise.
        """
        A = np.asarray(T_rig_sample_expected, dtype=float)
        M = np.asarray(T_rig_sample_measured, dtype=float)
        p_t = np.asarray(p_target_sample, dtype=float).reshape(1, 3)
        pa = apply(A, p_t)[0]
        dp = apply(M, p_t)[0] - pa
        dth = rotvec_from_matrix(M[:3, :3] @ A[:3, :3].T)
        limit = float(_chi2.isf(self.change_p_false, 6))
        dp_hat, dth_hat, n_eff = self.predict(pa, A[:3, :3])
        nu_p, nu_a = dp - dp_hat, dth - dth_hat
        if n_eff <= 0:
            return Innovation(nu_p, nu_a, 0.0, limit, 0.0, False)
        Sp = (self.change_sigma_pos**2 * (1 + 1 / n_eff) + self.change_floor_pos**2) * np.eye(3)
        Sa = (self.change_sigma_ang**2 * (1 + 1 / n_eff) + self.change_floor_ang**2) * np.eye(3)
        if covariance is not None:
            C = np.asarray(covariance, dtype=float)
            p_m = apply(M, p_t)[0]
            J = np.hstack([-skew(p_m - M[:3, 3]), np.eye(3)])
            Sp = Sp + J @ C @ J.T
            Sa = Sa + C[:3, :3]
        chi2 = float(nu_p @ np.linalg.solve(Sp, nu_p) + nu_a @ np.linalg.solve(Sa, nu_a))
        return Innovation(nu_p, nu_a, chi2, limit, float(n_eff), chi2 > limit)

    def forget(self) -> int:
        """Drop every observation (the world they describe no longer holds); returns how many."""
        n = len(self)
        self.keep(np.zeros(n, dtype=bool))
        return n

    def update(self, T_rig_sample_expected, T_rig_sample_measured, p_target_sample, *,
               covariance=None) -> Innovation:
        """:meth:`innovation`, then :meth:`forget` if the world changed, then :meth:`observe`."""
        inn = self.innovation(T_rig_sample_expected, T_rig_sample_measured, p_target_sample, covariance=covariance)
        forgotten = self.forget() if inn.changed else 0
        self.observe(T_rig_sample_expected, T_rig_sample_measured, p_target_sample)
        return replace(inn, forgotten=forgotten)
