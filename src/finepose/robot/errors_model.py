"""How a real arm differs from its nominal model.

An :class:`ErrorModel` holds one arm's realised errors (drawn once, seeded):

- joint zero offsets ``dtheta0`` (per joint, rad);
- a small rigid error transform ``E_i`` after each joint (link-length and axis-misalignment
  errors, MDH-style: three translations and three rotations per joint);
- joint compliance under gravity and payload: ``dq = K^-1 tau_gravity(q)``;
- backlash: the link lags its motor by half the dead band against the last motion direction;
- repeatability noise: a fresh small flange-frame perturbation per move (simulator side);
- optional slow thermal drift: all OPW lengths grow by ``alpha dT(t)``,
  ``dT(t) = dT_max (1 - exp(-t / tau))`` (warm-up).

The true chain is the nominal OPW chain (kinematics module docstring) with the true joint
angles and the error transforms inserted::

    T_base_flange_true = Rz(th1) E1 Tr(a1, b, c1) Ry(th2) E2 Tr(0, 0, c2) Ry(th3) E3
                         Tr(a2, 0, c3) Rz(th4) E4 Ry(th5) E5 Rz(th6) E6 Tr(0, 0, c4) T_link6_flange

The default magnitudes and their sources are listed in docs/robot.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import matrix_from_rotvec, transform_from, transform_from_rotvec
from ..utils import as_rng, readonly
from .kinematics import OPWArm, _as_joints

__all__ = ["ErrorMagnitudes", "ErrorModel", "gravity_torques", "iso9283_rp_sigma_factor"]

# ISO 9283 RP = mean(l) + 3 std(l), l = distance from the barycentre. For isotropic Gaussian
# position noise of sigma per axis, l is Maxwell distributed: mean 2 sqrt(2/pi) sigma, std
# sqrt(3 - 8/pi) sigma, so RP = (2 sqrt(2/pi) + 3 sqrt(3 - 8/pi)) sigma = 3.6161 sigma.
iso9283_rp_sigma_factor = 2.0 * np.sqrt(2.0 / np.pi) + 3.0 * np.sqrt(3.0 - 8.0 / np.pi)


@dataclass(frozen=True)
class ErrorMagnitudes:
    """Sizes of the error sources from which :meth:`ErrorModel.sample` draws one arm (SI units).

    Attributes
    ----------
    joint_offset_rad : float
        1-sigma of each joint's zero offset (default 0.02 deg).
    link_translation_m : float
        1-sigma of the two length errors of each joint's error transform (along the joint axis
        and along the common normal to the next axis, as MDH d and a; default 0.05 mm).
    link_rotation_rad : float
        1-sigma of the two rotation components perpendicular to each joint axis (axis
        misalignment) of those transforms (default 0.01 deg); the component about the axis is
        zero because it would only repeat the zero offset.
    backlash_rad : float
        Typical dead band per joint (full width); each joint draws ``U(0.5, 1.5)`` times it
        (default 0.005 deg).
    compliance : float
        Multiplier of the arm's joint compliance ``1 / stiffness`` (1 = the preset's stiffness,
        0 = rigid joints).
    repeatability_m : float or None
        ISO 9283 RP of the flange position in metres; ``None`` takes ``arm.repeatability_m``.
    repeatability_lever_m : float
        Orientation noise 1-sigma = position noise 1-sigma / this lever (default 0.5 m).
    thermal_delta_k : float
        Warm-up temperature rise of the arm structure in kelvin (default 0: no drift).
    thermal_tau_s : float
        Warm-up time constant in seconds (default 1 h).
    thermal_expansion_per_k : float
        Linear expansion coefficient of the links, 1/K (default aluminium, 23e-6).
    """

    joint_offset_rad: float = float(np.radians(0.02))
    link_translation_m: float = 0.05e-3
    link_rotation_rad: float = float(np.radians(0.01))
    backlash_rad: float = float(np.radians(0.005))
    compliance: float = 1.0
    repeatability_m: float | None = None
    repeatability_lever_m: float = 0.5
    thermal_delta_k: float = 0.0
    thermal_tau_s: float = 3600.0
    thermal_expansion_per_k: float = 23e-6

    def __post_init__(self):
        for k in (
            "joint_offset_rad",
            "link_translation_m",
            "link_rotation_rad",
            "backlash_rad",
            "compliance",
            "thermal_delta_k",
            "thermal_expansion_per_k",
        ):
            v = getattr(self, k)
            if not np.isfinite(v) or v < 0:
                raise InputError(f"ErrorMagnitudes.{k}: expected a finite non-negative number, got {v}")
        if self.repeatability_m is not None and (not np.isfinite(self.repeatability_m) or self.repeatability_m < 0):
            raise InputError(
                f"ErrorMagnitudes.repeatability_m: expected >= 0 metres or None, got {self.repeatability_m}"
            )
        for k in ("repeatability_lever_m", "thermal_tau_s"):
            v = getattr(self, k)
            if not np.isfinite(v) or v <= 0:
                raise InputError(f"ErrorMagnitudes.{k}: expected a positive number, got {v}")


def _frozen(a) -> np.ndarray:
    return readonly(a, np.float64)


@dataclass(frozen=True, eq=False)
class ErrorModel:
    """The realised errors of one arm (value object; SI units).

    Attributes
    ----------
    arm : OPWArm
        The nominal model these errors belong to.
    joint_offsets : (6,) float
        Zero-offset error of each joint in rad, added to the OPW angle ``theta``.
    link_errors : (6, 6) float
        Per joint the error transform ``E_i`` as (rotation vector rad (3), translation m (3)).
    compliance : (6,) float
        Joint compliance in rad/(N m) (``1 / stiffness``; 0 = rigid).
    backlash : (6,) float
        Dead band of each joint in rad (full width).
    noise_position_m : float
        1-sigma per axis of the flange position noise of each move (repeatability).
    noise_rotation_rad : float
        1-sigma per axis of the flange rotation noise of each move.
    thermal_delta_k, thermal_tau_s, thermal_expansion_per_k : float
        Warm-up drift: lengths scale by ``1 + alpha dT (1 - exp(-t / tau))``.
    """

    arm: OPWArm
    joint_offsets: np.ndarray = field(default_factory=lambda: np.zeros(6))
    link_errors: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    compliance: np.ndarray = field(default_factory=lambda: np.zeros(6))
    backlash: np.ndarray = field(default_factory=lambda: np.zeros(6))
    noise_position_m: float = 0.0
    noise_rotation_rad: float = 0.0
    thermal_delta_k: float = 0.0
    thermal_tau_s: float = 3600.0
    thermal_expansion_per_k: float = 23e-6

    def __post_init__(self):
        if not isinstance(self.arm, OPWArm):
            raise InputError(f"ErrorModel.arm: expected an OPWArm, got {type(self.arm).__name__}")
        shapes = {"joint_offsets": (6,), "link_errors": (6, 6), "compliance": (6,), "backlash": (6,)}
        for k, shp in shapes.items():
            a = np.array(getattr(self, k), dtype=np.float64)
            if a.shape != shp or not np.all(np.isfinite(a)):
                raise ShapeError(f"ErrorModel.{k}: expected finite values with shape {shp}, got {a.shape}")
            object.__setattr__(self, k, _frozen(a))
        if np.any(self.compliance < 0) or np.any(self.backlash < 0):
            raise InputError("ErrorModel: compliance and backlash must be non-negative")
        for k in ("noise_position_m", "noise_rotation_rad", "thermal_delta_k", "thermal_expansion_per_k"):
            v = float(getattr(self, k))
            if not np.isfinite(v) or v < 0:
                raise InputError(f"ErrorModel.{k}: expected a finite non-negative number, got {v}")
            object.__setattr__(self, k, v)
        if not self.thermal_tau_s > 0:
            raise InputError(f"ErrorModel.thermal_tau_s: expected a positive time in s, got {self.thermal_tau_s}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def ideal(cls, arm: OPWArm) -> "ErrorModel":
        """No errors at all: the true arm is its nominal model."""
        return cls(arm=arm)

    @classmethod
    def sample(
        cls,
        arm: OPWArm,
        *,
        rng=None,
        scale: float = 1.0,
        magnitudes: ErrorMagnitudes | None = None,
    ) -> "ErrorModel":
        """Draw the errors of one arm.

        Parameters
        ----------
        arm : OPWArm
            Nominal model (its stiffness and repeatability are used).
        rng : numpy Generator, int or None
            Random source; the same seed gives the same arm.
        scale : float
            Multiplies every systematic error (offsets, link errors, compliance, backlash);
            repeatability noise and thermal drift are not scaled. On ``preset("lwr4-j3-locked")``
            a scale of about 6 gives the ~9 mm / ~0.95 deg median uncorrected errors of seed
            001's simulation (Table 1, A-sim: 9.128 mm, 0.952 deg); see docs/robot.md.
        magnitudes : ErrorMagnitudes, optional
            Source sizes; defaults to ``ErrorMagnitudes()`` (docs/robot.md gives the sources).
        """
        if not isinstance(arm, OPWArm):
            raise InputError(f"arm: expected an OPWArm (e.g. preset('tx2-60l')), got {type(arm).__name__}")
        scale = float(scale)
        if not np.isfinite(scale) or scale < 0:
            raise InputError(f"scale: expected a finite non-negative factor, got {scale}")
        m = ErrorMagnitudes() if magnitudes is None else magnitudes
        if not isinstance(m, ErrorMagnitudes):
            raise InputError(f"magnitudes: expected ErrorMagnitudes, got {type(m).__name__}")
        g = as_rng(rng)
        offsets = g.normal(0.0, m.joint_offset_rad, 6) * scale
        # MDH-style: per joint two misalignment angles perpendicular to its axis (alpha, beta; a
        # rotation about the axis would only repeat the zero offset) and two length errors, along
        # the axis (d) and along the common normal to the next axis (a).
        link = np.concatenate(
            [g.normal(0.0, m.link_rotation_rad, (6, 3)), g.normal(0.0, m.link_translation_m, (6, 3))], axis=1
        )
        link *= _LINK_ERROR_MASK * scale
        backlash = m.backlash_rad * g.uniform(0.5, 1.5, 6) * scale
        compliance = np.where(np.isfinite(arm.stiffness), 1.0 / arm.stiffness, 0.0) * m.compliance * scale
        rp = arm.repeatability_m if m.repeatability_m is None else m.repeatability_m
        sigma_p = rp / iso9283_rp_sigma_factor
        return cls(
            arm=arm,
            joint_offsets=offsets,
            link_errors=link,
            compliance=compliance,
            backlash=backlash,
            noise_position_m=sigma_p,
            noise_rotation_rad=sigma_p / m.repeatability_lever_m,
            thermal_delta_k=m.thermal_delta_k,
            thermal_tau_s=m.thermal_tau_s,
            thermal_expansion_per_k=m.thermal_expansion_per_k,
        )

    def replace(self, **changes) -> "ErrorModel":
        """A copy with some fields changed (``dataclasses.replace``), validated again."""
        return replace(self, **changes)

    # ------------------------------------------------------------------ the true arm
    def deflection(self, q, *, payload_kg=None, payload_com=None) -> np.ndarray:
        """Gravity deflection of the joints ``dq = K^-1 tau_gravity(q)`` ``(..., 6)`` rad (joint space).

        ``payload_kg`` / ``payload_com`` (flange frame, m) default to the arm's.
        """
        tau = gravity_torques(self.arm, q, payload_kg=payload_kg, payload_com=payload_com)  # about +theta axes
        return tau * self.compliance * self.arm.signs

    def true_joints(self, q, *, approach=None, payload_kg=None, payload_com=None) -> np.ndarray:
        """Link-side joint angles ``(..., 6)`` rad that the commanded joints ``q`` really give.

        ``q_true = q + sign * dtheta0 - backlash / 2 * approach + K^-1 tau_gravity``, with
        ``approach`` ``(..., 6)`` the sign (-1, 0, +1) of each joint's last motion.
        """
        q = _as_joints(q)
        out = q + self.arm.signs * self.joint_offsets
        if approach is not None:
            out = out - 0.5 * self.backlash * np.sign(np.asarray(approach, dtype=np.float64))
        if np.any(self.compliance > 0):
            out = out + self.deflection(q, payload_kg=payload_kg, payload_com=payload_com)
        return out

    def true_forward(self, q, *, approach=None, payload_kg=None, payload_com=None, time_s: float = 0.0) -> np.ndarray:
        """True flange poses ``T_base_flange`` ``(..., 4, 4)`` for commanded joints ``q`` ``(..., 6)``.

        Deterministic: everything except the per-move repeatability noise (see :meth:`sample_noise`).
        ``time_s`` is the time since the arm was switched on (thermal drift).
        """
        qt = self.true_joints(q, approach=approach, payload_kg=payload_kg, payload_com=payload_com)
        th = qt * self.arm.signs - self.arm.offsets
        warm = 1.0 - np.exp(-float(time_s) / self.thermal_tau_s)
        grow = 1.0 + self.thermal_expansion_per_k * self.thermal_delta_k * warm
        frames = _chain(self.arm, th, link_errors=self.link_errors, length_scale=grow)
        return frames[-1]

    def sample_noise(self, rng=None, shape=()) -> np.ndarray:
        """Repeatability perturbations ``T_flange_true_flange`` ``shape + (4, 4)``: apply on the right.

        Translation and rotation vector components are independent Gaussians with
        ``noise_position_m`` and ``noise_rotation_rad``.
        """
        g = as_rng(rng)
        shape = (int(shape),) if isinstance(shape, (int, np.integer)) else tuple(int(n) for n in shape)
        rv = g.normal(0.0, self.noise_rotation_rad, shape + (3,))
        t = g.normal(0.0, self.noise_position_m, shape + (3,))
        return transform_from_rotvec(rv, t)


# --------------------------------------------------------------------------- chain and gravity
def _rot(axis: str, th: np.ndarray) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    R = np.zeros(th.shape + (4, 4))
    R[..., 3, 3] = 1.0
    if axis == "z":
        R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    else:  # y
        R[..., 0, 0], R[..., 0, 2], R[..., 2, 0], R[..., 2, 2], R[..., 1, 1] = c, s, -s, c, 1.0
    return R


def _trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


_AXES = ("z", "y", "y", "z", "y", "z")
# Which of (rx, ry, rz, tx, ty, tz) of each joint's error transform are free (MDH-style).
# Rotations: the two axes perpendicular to the joint axis. Translations: along the joint axis
# and along the common normal to the next axis (x, except J2 -> J3, parallel, where it is the
# upper-arm direction z).
_LINK_ERROR_MASK = np.array(
    [
        [1, 1, 0, 1, 0, 1],  # J1 (z): normal to J2 along x
        [1, 0, 1, 0, 1, 1],  # J2 (y): parallel to J3, normal along the upper arm (z)
        [1, 0, 1, 1, 1, 0],  # J3 (y): normal to J4 along x
        [1, 1, 0, 1, 0, 1],  # J4 (z): normal to J5 along x
        [1, 0, 1, 1, 1, 0],  # J5 (y): normal to J6 along x
        [1, 1, 0, 1, 0, 1],  # J6 (z): flange
    ],
    dtype=np.float64,
)


def _chain(arm: OPWArm, theta: np.ndarray, *, link_errors=None, length_scale=1.0) -> list[np.ndarray]:
    """Frames along the (possibly perturbed) OPW chain.

    Returns 13 stacks ``(..., 4, 4)``: for each joint the frame just before its rotation (the joint
    axis is that frame's z or y axis, its origin on the axis), then the frame just after it
    (with its error transform), ..., and last ``T_base_flange``.
    """
    a1, a2, b, c1, c2, c3, c4 = (v * length_scale for v in arm.opw)
    pre_offsets = (None, (a1, b, c1), (0.0, 0.0, c2), (a2, 0.0, c3), None, None)
    E = None if link_errors is None else transform_from(matrix_from_rotvec(link_errors[:, :3]), link_errors[:, 3:])
    frames = []
    F = np.broadcast_to(np.eye(4), theta.shape[:-1] + (4, 4))
    for j in range(6):
        if pre_offsets[j] is not None:
            F = F @ _trans(*pre_offsets[j])
        frames.append(F)
        F = F @ _rot(_AXES[j], theta[..., j])
        if E is not None:
            F = F @ E[j]
        frames.append(F)
    frames.append(F @ _trans(0.0, 0.0, c4) @ arm.T_link6_flange)
    return frames


def gravity_torques(arm: OPWArm, q, *, payload_kg=None, payload_com=None) -> np.ndarray:
    """Static gravity torques about the joint axes ``(..., 6)`` in N m (nominal geometry).

    ``tau_j = z_j . sum_{i >= j} (p_i - o_j) x m_i g`` over the link masses moved by joint ``j``
    and the payload; ``z_j`` is the joint axis in the direction of positive ``theta``, so a
    joint of stiffness ``k_j`` deflects by ``tau_j / k_j`` in ``theta``.

    Parameters
    ----------
    arm : OPWArm
    q : (..., 6) float
        Joint vectors, rad.
    payload_kg : float, optional
        Payload mass (default ``arm.payload_kg``).
    payload_com : (3,) float, optional
        Payload centre of mass in the flange frame, m (default ``arm.payload_com``).
    """
    q = _as_joints(q)
    mp = arm.payload_kg if payload_kg is None else float(payload_kg)
    if not np.isfinite(mp) or mp < 0:
        raise InputError(f"payload_kg: expected a finite non-negative mass, got {payload_kg}")
    cp = arm.payload_com if payload_com is None else np.asarray(payload_com, dtype=np.float64)
    if cp.shape != (3,) or not np.all(np.isfinite(cp)):
        raise ShapeError(f"payload_com: expected 3 finite metres in the flange frame, got {np.shape(payload_com)}")
    th = q * arm.signs - arm.offsets
    frames = _chain(arm, th)
    g = arm.gravity
    lead = th.shape[:-1]
    # Mass moments accumulated from the flange inwards: S_j = sum_{i >= j} m_i p_i, M_j = sum m_i.
    S = mp * (frames[-1][..., :3, :3] @ cp + frames[-1][..., :3, 3])
    M = mp
    tau = np.empty(lead + (6,))
    for j in range(5, -1, -1):
        F_after = frames[2 * j + 1]
        p_i = F_after[..., :3, :3] @ arm.link_coms[j] + F_after[..., :3, 3]
        S = S + arm.link_masses[j] * p_i
        M = M + arm.link_masses[j]
        F_before = frames[2 * j]
        axis = F_before[..., :3, 2] if _AXES[j] == "z" else F_before[..., :3, 1]
        o = F_before[..., :3, 3]
        moment = np.cross(S - M * o, np.broadcast_to(g, S.shape))
        tau[..., j] = np.sum(axis * moment, axis=-1)
    return tau
