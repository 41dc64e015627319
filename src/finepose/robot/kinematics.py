"""OPW kinematics: forward and closed-form inverse kinematics of ortho-parallel-wrist arms.

The OPW parameterisation (Brandstötter, Angerer and Hofbaur, "An analytical solution of the
inverse kinematics problem of industrial serial manipulators with an ortho-parallel basis and a
spherical wrist", Austrian Robotics Workshop 2014) describes a six-axis arm by seven lengths
``a1, a2, b, c1, c2, c3, c4`` (metres). With internal angles ``theta`` (radians) the nominal chain
is, as a product of elementary transforms,

    T_base_link6 = Rz(th1) Tr(a1, b, c1) Ry(th2) Tr(0, 0, c2) Ry(th3) Tr(a2, 0, c3)
                   Rz(th4) Ry(th5) Rz(th6) Tr(0, 0, c4)

(at ``theta = 0`` the arm stands straight up). Joint values ``q`` of a real controller relate to
``theta`` through per-joint signs and offsets, as in the ROS-Industrial ``opw_kinematics`` package,
so parameter sets written for it can be used verbatim::

    theta = sign * q - offset        q = sign * (theta + offset)

and the flange frame is ``T_base_flange = T_base_link6 @ T_link6_flange``.

Every function broadcasts over leading axes: joints ``(..., 6)`` and poses ``(..., 4, 4)``.
See docs/robot.md for the branch numbering and the singularity flags.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError, JointLimitError, ShapeError
from ..geometry import as_transform, invert
from ..utils import readonly

__all__ = [
    "BRANCH_LABELS",
    "IKSolutions",
    "OPWArm",
    "REASON_JOINT_LIMIT",
    "REASON_UNREACHABLE",
    "SINGULAR_ELBOW",
    "SINGULAR_SHOULDER",
    "SINGULAR_WRIST",
    "forward_kinematics",
    "inverse_joints",
    "inverse_kinematics",
    "inverse_nearest",
    "joints_from_theta",
    "theta_from_joints",
]

# Branch order of the 8 solutions (shoulder, elbow, wrist), the order of opw_kinematics.
# shoulder 'front': the wrist centre lies on the side of the J1 axis that J1 points to;
# 'back': J1 turned by ~180 deg, the arm reaches backwards over its base.
# elbow 'up'/'down': the elbow lies above/below the shoulder-to-wrist-centre line (a2 = 0).
# wrist 'noflip': theta5 >= 0; 'flip': theta5 < 0 (J4 and J6 turned by 180 deg).
BRANCH_LABELS: tuple[tuple[str, str, str], ...] = (
    ("front", "up", "noflip"),
    ("front", "down", "noflip"),
    ("back", "down", "noflip"),
    ("back", "up", "noflip"),
    ("front", "up", "flip"),
    ("front", "down", "flip"),
    ("back", "down", "flip"),
    ("back", "up", "flip"),
)

# Bit flags of IKSolutions.reason (why a branch is invalid).
REASON_UNREACHABLE = np.uint8(1)  # the wrist centre is out of reach of the arm
REASON_JOINT_LIMIT = np.uint8(2)  # the branch exists but a joint is outside its limits

# Bit flags of IKSolutions.singular (the branch is valid but at a singularity).
SINGULAR_WRIST = np.uint8(1)  # sin(theta5) ~ 0: only th4 + th6 (or th4 - th6) is determined
SINGULAR_SHOULDER = np.uint8(2)  # wrist centre on the J1 axis (beyond the b offset): th1 free
SINGULAR_ELBOW = np.uint8(4)  # arm fully stretched or folded: the two elbow branches merge

_TWO_PI = 2.0 * np.pi
_REACH_TOL = 1e-10  # slack of the acos arguments before a pose counts as out of reach
_LIMIT_TOL = 1e-12  # rad; a joint this close outside a limit still counts as inside
_WRIST_FREE = 1e-10  # |sin th5| below which th4 is taken as free (exact wrist singularity)
_SHOULDER_FREE = 1e-12  # m; wrist centre this close to the J1 axis (b = 0): th1 is free


def _vec(x, n: int, name: str) -> np.ndarray:
    try:
        a = np.array(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected {n} numbers, got {type(x).__name__} ({exc})") from None
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected {n} values, got array with shape {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    a.setflags(write=False)
    return a


def _frozen(a) -> np.ndarray:
    return readonly(a, np.float64)


# --------------------------------------------------------------------------- the arm
@dataclass(frozen=True, eq=False)
class OPWArm:
    """Nominal model of an ortho-parallel-wrist six-axis arm (value object, SI units).

    Attributes
    ----------
    name : str
        Preset or user name, e.g. ``"tx2-60l"``.
    a1, a2, b, c1, c2, c3, c4 : float
        OPW lengths in metres (see the module docstring for the chain).
    offsets : (6,) float
        Joint offsets in radians, ``theta = sign * q - offset``.
    signs : (6,) float
        Joint sign corrections, each +1 or -1.
    limits : (6, 2) float
        Lower and upper joint limits in radians, in joint (``q``) space.
    T_link6_flange : (4, 4) float
        Fixed transform from the OPW end frame to the mechanical flange frame.
    T_flange_tool : (4, 4) float
        Default tool transform (tool centre point in the flange frame).
    link_masses : (6,) float
        Lumped mass in kg moved by joint ``i`` and no joint after it (index 0 = the J1 turret).
    link_coms : (6, 3) float
        Centre of mass of each link in metres, in the frame just after joint ``i``
        (see ``docs/robot.md`` for where each frame sits).
    payload_kg : float
        Default load in kg of a simulated arm (the datasheet's nominal payload for the Stäubli
        presets).
    payload_com : (3,) float
        Payload centre of mass in the flange frame, metres.
    max_payload_kg : float
        Maximum payload in kg.
    stiffness : (6,) float
        Joint stiffness in N m/rad for the gravity compliance; ``inf`` for a rigid joint.
    repeatability_m : float
        ISO 9283 pose repeatability RP of the arm in metres (the datasheet "±" value).
    gravity : (3,) float
        Gravity acceleration in the base frame, m/s^2 (floor mounting: ``(0, 0, -9.80665)``).
    home : (6,) float
        Home joint vector in radians (start pose of a simulated arm, seed of numeric IK).
    description : str
        Free text (manufacturer, model, sources).
    """

    name: str
    a1: float
    a2: float
    b: float
    c1: float
    c2: float
    c3: float
    c4: float
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(6))
    signs: np.ndarray = field(default_factory=lambda: np.ones(6))
    limits: np.ndarray = field(default_factory=lambda: np.tile([-np.pi, np.pi], (6, 1)))
    T_link6_flange: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_flange_tool: np.ndarray = field(default_factory=lambda: np.eye(4))
    link_masses: np.ndarray = field(default_factory=lambda: np.zeros(6))
    link_coms: np.ndarray = field(default_factory=lambda: np.zeros((6, 3)))
    payload_kg: float = 0.0
    payload_com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    max_payload_kg: float = 0.0
    stiffness: np.ndarray = field(default_factory=lambda: np.full(6, np.inf))
    repeatability_m: float = 0.0
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.80665]))
    home: np.ndarray = field(default_factory=lambda: np.zeros(6))
    description: str = ""

    def __post_init__(self):
        set_ = object.__setattr__
        if not isinstance(self.name, str) or not self.name:
            raise InputError(f"arm name: expected a non-empty string, got {self.name!r}")
        for k in ("a1", "a2", "b", "c1", "c2", "c3", "c4"):
            try:
                v = float(getattr(self, k))
            except (TypeError, ValueError):
                got = getattr(self, k)
                raise InputError(f"arm {self.name!r}: OPW length {k} must be a number, got {got!r}") from None
            if not np.isfinite(v):
                raise InputError(f"arm {self.name!r}: OPW length {k} must be finite, got {v}")
            set_(self, k, v)
        if self.c2 <= 0 or np.hypot(self.a2, self.c3) <= 0:
            raise InputError(f"arm {self.name!r}: c2 and hypot(a2, c3) must be positive lengths")
        set_(self, "offsets", _vec(self.offsets, 6, "offsets"))
        signs = _vec(self.signs, 6, "signs")
        if not np.all(np.abs(signs) == 1.0):
            raise InputError(f"arm {self.name!r}: signs must each be +1 or -1, got {signs.tolist()}")
        set_(self, "signs", signs)
        lim = np.array(self.limits, dtype=np.float64)
        if lim.shape != (6, 2) or np.any(np.isnan(lim)):
            raise ShapeError(f"limits: expected (6, 2) [lower, upper] radians, got shape {lim.shape}")
        if np.any(lim[:, 0] >= lim[:, 1]):
            bad = (np.nonzero(lim[:, 0] >= lim[:, 1])[0] + 1).tolist()
            raise InputError(f"arm {self.name!r}: the lower limit must be below the upper limit (joints {bad})")
        set_(self, "limits", _frozen(lim))
        for k in ("T_link6_flange", "T_flange_tool"):
            set_(self, k, _frozen(as_transform(getattr(self, k), k)))
        masses = _vec(self.link_masses, 6, "link_masses")
        if np.any(masses < 0):
            raise InputError(f"arm {self.name!r}: link_masses must be non-negative, got {masses.tolist()}")
        set_(self, "link_masses", masses)
        coms = np.array(self.link_coms, dtype=np.float64)
        if coms.shape != (6, 3) or not np.all(np.isfinite(coms)):
            raise ShapeError(f"link_coms: expected (6, 3) finite metres, got shape {coms.shape}")
        set_(self, "link_coms", _frozen(coms))
        set_(self, "payload_com", _vec(self.payload_com, 3, "payload_com"))
        stiff = np.array(self.stiffness, dtype=np.float64).reshape(-1)
        if stiff.shape != (6,) or np.any(np.isnan(stiff)) or np.any(stiff <= 0):
            raise InputError(f"stiffness: expected 6 positive values in N m/rad (inf = rigid), got {stiff.tolist()}")
        set_(self, "stiffness", _frozen(stiff))
        set_(self, "gravity", _vec(self.gravity, 3, "gravity"))
        set_(self, "home", _vec(self.home, 6, "home"))
        for k in ("payload_kg", "max_payload_kg", "repeatability_m"):
            v = float(getattr(self, k))
            if not np.isfinite(v) or v < 0:
                raise InputError(f"arm {self.name!r}: {k} must be a finite non-negative number, got {v}")
            set_(self, k, v)

    # ------------------------------------------------------------------ convenience
    @property
    def opw(self) -> tuple[float, float, float, float, float, float, float]:
        """The seven OPW lengths ``(a1, a2, b, c1, c2, c3, c4)`` in metres."""
        return (self.a1, self.a2, self.b, self.c1, self.c2, self.c3, self.c4)

    def replace(self, **changes) -> "OPWArm":
        """A copy with some fields changed (``dataclasses.replace``), validated again."""
        return dataclasses.replace(self, **changes)

    def forward(self, q) -> np.ndarray:
        """Flange poses ``T_base_flange`` ``(..., 4, 4)`` (m) of joint vectors ``q`` ``(..., 6)`` (rad)."""
        return forward_kinematics(self, q)

    def tool_pose(self, q, T_flange_tool=None) -> np.ndarray:
        """Tool poses ``T_base_tool`` ``(..., 4, 4)``; the arm's default tool unless one is given."""
        T_ft = self.T_flange_tool if T_flange_tool is None else as_transform(T_flange_tool, "T_flange_tool")
        return forward_kinematics(self, q) @ T_ft

    def inverse(self, T_base_flange) -> np.ndarray:
        """All 8 IK branches ``(..., 8, 6)`` rad; NaN rows where unreachable or outside limits."""
        return inverse_joints(self, T_base_flange)

    def inverse_solutions(self, T_base_flange, *, singular_tol: float = 1e-6) -> "IKSolutions":
        """All 8 IK branches with validity, reasons and singularity flags (see :class:`IKSolutions`)."""
        return inverse_kinematics(self, T_base_flange, singular_tol=singular_tol)

    def inverse_nearest(self, T_base_flange, q_near, *, weights=None) -> np.ndarray:
        """The valid IK solution ``(..., 6)`` nearest to ``q_near``; NaN rows where none is valid."""
        return inverse_nearest(self, T_base_flange, q_near, weights=weights)

    def within_limits(self, q) -> np.ndarray:
        """Boolean ``(...)``: every joint of ``q`` ``(..., 6)`` inside its limits (NaN counts as outside)."""
        q = _as_joints(q)
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        return np.all((q >= lo - _LIMIT_TOL) & (q <= hi + _LIMIT_TOL), axis=-1)

    def check_joints(self, q, name: str = "q") -> np.ndarray:
        """Validate one joint vector ``(6,)``: finite and inside the limits; return a copy.

        Raises
        ------
        ShapeError
            Wrong shape, NaN or infinite entries.
        JointLimitError
            A joint is outside its limits; the message names the joints and the limits in degrees.
        """
        try:
            q = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ShapeError(f"{name}: expected 6 joint angles in rad, got {type(q).__name__} ({exc})") from None
        if q.shape != (6,):
            raise ShapeError(f"{name}: expected a joint vector with shape (6,), got array with shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ShapeError(f"{name}: contains NaN or infinite values {q.tolist()}; refusing to use it")
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        bad = np.nonzero((q < lo - _LIMIT_TOL) | (q > hi + _LIMIT_TOL))[0]
        if bad.size:
            parts = [
                f"J{j + 1} = {np.degrees(q[j]):.3f} deg not in [{np.degrees(lo[j]):.1f}, {np.degrees(hi[j]):.1f}]"
                for j in bad
            ]
            raise JointLimitError(f"{name}: outside the joint limits of {self.name}: " + "; ".join(parts))
        return q.copy()


def _as_joints(q) -> np.ndarray:
    try:
        q = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"q: expected a numeric joint array (..., 6), got {type(q).__name__} ({exc})") from None
    if q.ndim < 1 or q.shape[-1] != 6:
        raise ShapeError(f"q: expected joint vectors with shape (..., 6), got array with shape {q.shape}")
    return q


def theta_from_joints(arm: OPWArm, q) -> np.ndarray:
    """OPW internal angles ``theta = sign * q - offset`` ``(..., 6)`` from joints ``q`` ``(..., 6)``, rad."""
    return _as_joints(q) * arm.signs - arm.offsets


def joints_from_theta(arm: OPWArm, theta) -> np.ndarray:
    """Joints ``q = sign * (theta + offset)`` ``(..., 6)`` from OPW angles ``theta`` ``(..., 6)``, rad."""
    return (np.asarray(theta, dtype=np.float64) + arm.offsets) * arm.signs


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.array_equal(T, np.eye(4)))


# --------------------------------------------------------------------------- forward
def forward_kinematics(arm: OPWArm, q) -> np.ndarray:
    """Nominal forward kinematics.

    Parameters
    ----------
    arm : OPWArm
    q : (..., 6) float
        Joint vectors, rad.

    Returns
    -------
    T_base_flange : (..., 4, 4) float
        Flange poses, metres.
    """
    q = _as_joints(q)
    a1, a2, b, c1, c2, c3, c4 = arm.opw
    th = q * arm.signs - arm.offsets
    t1, t2, t3, t4, t5, t6 = np.moveaxis(th, -1, 0)
    s1, co1 = np.sin(t1), np.cos(t1)
    s2, co2 = np.sin(t2), np.cos(t2)
    t23 = t2 + t3
    s23, c23 = np.sin(t23), np.cos(t23)
    s4, co4 = np.sin(t4), np.cos(t4)
    s5, co5 = np.sin(t5), np.cos(t5)
    s6, co6 = np.sin(t6), np.cos(t6)
    # Wrist centre in the arm plane, then in the base (Brandstötter et al. 2014, forward kinematics).
    cx1 = c2 * s2 + c3 * s23 + a2 * c23 + a1
    cz1 = c2 * co2 + c3 * c23 - a2 * s23 + c1
    cx0 = cx1 * co1 - b * s1
    cy0 = cx1 * s1 + b * co1
    # R_0c = Rz(t1) Ry(t23); R_ce = Rz(t4) Ry(t5) Rz(t6).
    Rc = np.empty(th.shape[:-1] + (3, 3))
    Rc[..., 0, 0], Rc[..., 0, 1], Rc[..., 0, 2] = co1 * c23, -s1, co1 * s23
    Rc[..., 1, 0], Rc[..., 1, 1], Rc[..., 1, 2] = s1 * c23, co1, s1 * s23
    Rc[..., 2, 0], Rc[..., 2, 1], Rc[..., 2, 2] = -s23, 0.0, c23
    Re = np.empty_like(Rc)
    Re[..., 0, 0] = co4 * co5 * co6 - s4 * s6
    Re[..., 0, 1] = -co4 * co5 * s6 - s4 * co6
    Re[..., 0, 2] = co4 * s5
    Re[..., 1, 0] = s4 * co5 * co6 + co4 * s6
    Re[..., 1, 1] = -s4 * co5 * s6 + co4 * co6
    Re[..., 1, 2] = s4 * s5
    Re[..., 2, 0] = -s5 * co6
    Re[..., 2, 1] = s5 * s6
    Re[..., 2, 2] = co5
    R = Rc @ Re
    T = np.zeros(th.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., 0, 3] = cx0 + c4 * R[..., 0, 2]
    T[..., 1, 3] = cy0 + c4 * R[..., 1, 2]
    T[..., 2, 3] = cz1 + c4 * R[..., 2, 2]
    T[..., 3, 3] = 1.0
    if not _is_identity(arm.T_link6_flange):
        T = T @ arm.T_link6_flange
    return T


# --------------------------------------------------------------------------- inverse
@dataclass(frozen=True, eq=False)
class IKSolutions:
    """All eight closed-form IK branches of a stack of poses.

    Attributes
    ----------
    q : (..., 8, 6) float
        Joint solutions in radians; rows of invalid branches are NaN.
    q_raw : (..., 8, 6) float
        The same before the joint-limit check: finite wherever the branch is reachable
        (NaN only for ``REASON_UNREACHABLE``), wrapped by multiples of 2 pi into the limits
        where possible.
    valid : (..., 8) bool
        Branch reachable and inside the joint limits.
    reason : (..., 8) uint8
        0 for a valid branch, else bit flags ``REASON_UNREACHABLE`` / ``REASON_JOINT_LIMIT``.
    out_of_limits : (..., 8, 6) bool
        Which joints of a reachable branch are outside their limits.
    singular : (..., 8) uint8
        Bit flags ``SINGULAR_WRIST`` / ``SINGULAR_SHOULDER`` / ``SINGULAR_ELBOW`` of reachable
        branches; a singular branch is still an exact solution (one of infinitely many there).
    labels : tuple of 8 (shoulder, elbow, wrist) str
        ``BRANCH_LABELS``, the meaning of each branch index.
    """

    q: np.ndarray
    q_raw: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    out_of_limits: np.ndarray
    singular: np.ndarray
    labels: tuple = BRANCH_LABELS

    @property
    def n_valid(self) -> np.ndarray:
        """Number of valid branches ``(...)``."""
        return np.count_nonzero(self.valid, axis=-1)


def inverse_kinematics(arm: OPWArm, T_base_flange, *, singular_tol: float = 1e-6) -> IKSolutions:
    """Closed-form inverse kinematics: all 8 branches of each pose, with diagnostics.

    Parameters
    ----------
    arm : OPWArm
    T_base_flange : (..., 4, 4) float
        Flange poses, metres.
    singular_tol : float
        Thresholds of the singularity flags: ``|sin th5|`` below it (wrist), wrist-centre distance
        from the J1 axis beyond ``b`` below it in metres (shoulder), ``|sin|`` of the elbow angle
        below it (elbow).

    Returns
    -------
    IKSolutions
        ``q`` ``(..., 8, 6)`` rad with NaN rows for invalid branches, validity, reasons, flags.
        Branch ``i`` has the labels ``BRANCH_LABELS[i]``.
    """
    return _solve(arm, T_base_flange, singular_tol=float(singular_tol), full=True)


def inverse_joints(arm: OPWArm, T_base_flange) -> np.ndarray:
    """All 8 IK branches ``(..., 8, 6)`` rad of poses ``(..., 4, 4)``; NaN rows for invalid branches.

    The fast path of :func:`inverse_kinematics`: the same numbers, without the flags.
    """
    return _solve(arm, T_base_flange, singular_tol=0.0, full=False)


def _acos_clamped(x, unreachable):
    """acos of x, clamped where |x| exceeds 1 by rounding; marks |x| > 1 + tol as unreachable."""
    unreachable |= np.abs(x) > 1.0 + _REACH_TOL
    return np.arccos(np.clip(x, -1.0, 1.0))


def _wrist(R, co1, s1, c23, s23, theta, j, th4_free):
    """Wrist angles of arm solution ``j`` (0..3); writes th4, th5, th6 of branches j and j + 4.

    ``R`` holds the nine elements r_ik of R_base_link6 as (N,) arrays, ``theta`` is the
    (6, 8, N) output, ``th4_free`` the th4 (N,) or scalar to take where the wrist is singular.
    Returns sin(th5) >= 0 (N,).
    """
    r11, r12, r13, r21, r22, r23, r31, r32, r33 = R
    # Rows of R_03^T with R_03 = Rz(th1) Ry(th23).
    e1x, e1y, e1z = co1 * c23, s1 * c23, -s23
    e2x, e2y = -s1, co1
    e3x, e3y, e3z = co1 * s23, s1 * s23, c23
    # Third and first columns of R_36 = R_03^T R_06 = Rz(th4) Ry(th5) Rz(th6).
    x = e1x * r13 + e1y * r23 + e1z * r33
    y = e2x * r13 + e2y * r23
    z = e3x * r13 + e3y * r23 + e3z * r33
    u1 = e1x * r11 + e1y * r21 + e1z * r31
    u2 = e2x * r11 + e2y * r21
    u3 = e3x * r11 + e3y * r21 + e3z * r31
    s5 = np.hypot(x, y)  # sin(th5) >= 0, accurate near 0 (unlike sqrt(1 - z^2))
    th5 = np.arctan2(s5, z)
    th4 = np.arctan2(y, x)
    # At a wrist singularity th4 is free: take th4_free. Below |sin th5| = 1e-10 this moves the
    # flange rotation by at most |sin th5| * pi < 4e-10 rad; th6 then carries th4 +/- th6.
    tiny = s5 < _WRIST_FREE
    if np.any(tiny):
        th4 = np.where(tiny, th4_free, th4)
    c4, s4 = np.cos(th4), np.sin(th4)
    # th6 from the exact remainder Rz(th6) = Ry(th5)^T Rz(th4)^T R_36 (first column); it stays
    # exact near the wrist singularity where atan2(r32, -r31) loses all precision.
    A1 = c4 * u1 + s4 * u2
    A2 = c4 * u2 - s4 * u1
    th6 = np.arctan2(A2, z * A1 - s5 * u3)
    theta[3, j], theta[4, j], theta[5, j] = th4, th5, th6
    # Flipped wrist: Rz(th4 + pi) Ry(-th5) Rz(th6 + pi) is the same rotation.
    theta[3, j + 4], theta[4, j + 4], theta[5, j + 4] = th4 + np.pi, -th5, th6 + np.pi
    return s5


def _solve(arm: OPWArm, T_base_flange, *, singular_tol: float, full: bool, theta_free=None):
    """All branches; ``theta_free`` (N, 6) or None gives th1 and th4 to use where they are free."""
    T = as_transform(T_base_flange, "T_base_flange")
    lead = T.shape[:-2]
    T = T.reshape(-1, 4, 4)
    if not _is_identity(arm.T_link6_flange):
        T = T @ invert(arm.T_link6_flange)
    a1, a2, b, c1, c2, c3, c4 = arm.opw
    n = T.shape[0]
    # Structure of arrays: nine rotation elements and the position, each (N,) contiguous.
    Tt = np.ascontiguousarray(T.reshape(n, 16).T)  # (16, N)
    r11, r12, r13, px, r21, r22, r23, py, r31, r32, r33, pz = Tt[:12]

    # Wrist centre C = u0 - c4 R e_z.
    cx = px - c4 * r13
    cy = py - c4 * r23
    cz = pz - c4 * r33
    nx1_sq = cx * cx + cy * cy - b * b
    unreach_all = nx1_sq < -_REACH_TOL * (b * b + 1e-6)  # inside the cylinder of radius b
    nx1_abs = np.sqrt(np.maximum(nx1_sq, 0.0))  # distance from the J1 axis beyond the b offset
    nx1 = nx1_abs - a1

    tmp1 = np.arctan2(cy, cx)
    if b == 0.0:
        # Wrist centre on the J1 axis: th1 is free. Default pi/2, so that th1 and th1 - pi
        # (front and back) both lie inside J1 ranges such as +-160 deg; or the given one.
        free = nx1_abs < _SHOULDER_FREE
        if np.any(free):
            th1_free = np.pi / 2 if theta_free is None else theta_free[:, 0]
            tmp1 = np.where(free, th1_free, tmp1)
    tmp2 = np.arctan2(b, nx1_abs)
    th1_i = tmp1 - tmp2
    th1_ii = tmp1 + tmp2 - np.pi

    dz = cz - c1
    dz2 = dz * dz
    s1_2 = nx1 * nx1 + dz2
    nx2 = nx1 + 2.0 * a1
    s2_2 = nx2 * nx2 + dz2
    k_2 = a2 * a2 + c3 * c3
    k = np.sqrt(k_2)
    psi3 = np.arctan2(a2, c3)

    unreach_i = unreach_all.copy()
    unreach_ii = unreach_all.copy()
    # Elbow bend by the law of cosines (Brandstötter et al. 2014, th3); |arg| > 1 means the
    # wrist centre is out of reach (the triangle inequality fails).
    inv3 = 1.0 / (2.0 * c2 * k)
    e22 = c2 * c2 + k_2
    acos3_i = _acos_clamped((s1_2 - e22) * inv3, unreach_i)
    acos3_ii = _acos_clamped((s2_2 - e22) * inv3, unreach_ii)
    # Shoulder angle from the same bend, atan2(k sin b, c2 + k cos b), instead of a second acos:
    # it equals the paper's acos((s^2 + c2^2 - k^2) / (2 s c2)) but stays consistent with the
    # elbow near full stretch, where both acos lose half their digits (FK(IK) error 1e-8 m).
    sin3_i, sin3_ii = np.sin(acos3_i), np.sin(acos3_ii)
    acos2_i = np.arctan2(k * sin3_i, c2 + k * np.cos(acos3_i))
    acos2_ii = np.arctan2(k * sin3_ii, c2 + k * np.cos(acos3_ii))

    at_i = np.arctan2(nx1, dz)
    at_ii = np.arctan2(nx2, dz)
    th2 = (at_i - acos2_i, at_i + acos2_i, -acos2_ii - at_ii, acos2_ii - at_ii)
    th3 = (acos3_i - psi3, -acos3_i - psi3, acos3_ii - psi3, -acos3_ii - psi3)

    theta = np.empty((6, 8, n))  # joint-major layout: (joint, branch, pose)
    theta[0, [0, 1, 4, 5]] = th1_i
    theta[0, [2, 3, 6, 7]] = th1_ii
    R = (r11, r12, r13, r21, r22, r23, r31, r32, r33)
    cs1 = (np.cos(th1_i), np.sin(th1_i))
    cs2 = (np.cos(th1_ii), np.sin(th1_ii))
    s5 = np.empty((4, n))
    th4_free = 0.0 if theta_free is None else theta_free[:, 3]
    for j in range(4):
        co1, sn1 = cs1 if j < 2 else cs2
        theta[1, j] = theta[1, j + 4] = th2[j]
        theta[2, j] = theta[2, j + 4] = th3[j]
        t23 = th2[j] + th3[j]
        s5[j] = _wrist(R, co1, sn1, np.cos(t23), np.sin(t23), theta, j, th4_free)

    # Joint values, then each joint shifted by 2 pi k into its limits where one fits.
    q = (theta + arm.offsets[:, None, None]) * arm.signs[:, None, None]
    q, out = _wrap_into_limits(q, arm.limits)

    unreach = np.empty((8, n), dtype=bool)
    unreach[[0, 1, 4, 5]] = unreach_i
    unreach[[2, 3, 6, 7]] = unreach_ii
    limit_bad = np.any(out, axis=0) & ~unreach

    def to_lead(a):  # (6, 8, N) -> (..., 8, 6)
        return np.ascontiguousarray(a.transpose(2, 1, 0)).reshape(lead + (8, 6))

    if not full:
        np.copyto(q, np.nan, where=(unreach | limit_bad)[None])
        return to_lead(q)

    out &= ~unreach[None]
    reason = np.where(unreach, REASON_UNREACHABLE, np.uint8(0)) | np.where(limit_bad, REASON_JOINT_LIMIT, np.uint8(0))
    sing = np.zeros((8, n), dtype=np.uint8)
    sing |= np.where(np.concatenate([s5, s5]) < singular_tol, SINGULAR_WRIST, np.uint8(0))
    sing |= np.where((nx1_abs < singular_tol)[None], SINGULAR_SHOULDER, np.uint8(0))
    el_i = sin3_i < singular_tol
    el_ii = sin3_ii < singular_tol
    sing |= np.where(np.stack([el_i, el_i, el_ii, el_ii] * 2), SINGULAR_ELBOW, np.uint8(0))
    sing = np.where(unreach, np.uint8(0), sing)
    np.copyto(q, np.nan, where=unreach[None])
    q_raw = to_lead(q)
    np.copyto(q, np.nan, where=limit_bad[None])
    return IKSolutions(
        q=to_lead(q),
        q_raw=q_raw,
        valid=(reason == 0).T.reshape(lead + (8,)),
        reason=reason.T.reshape(lead + (8,)),
        out_of_limits=to_lead(out),
        singular=sing.T.reshape(lead + (8,)),
    )


def _wrap_into_limits(q: np.ndarray, limits: np.ndarray):
    """Shift each joint of ``q`` (6, ...) by 2 pi k into its limits, the smallest |q| winning.

    Returns the wrapped joints and a (6, ...) bool array of joints that fit no shift.
    """
    out_q = np.empty_like(q)
    outside = np.empty(q.shape, dtype=bool)
    for j in range(6):
        lo, hi = limits[j]
        lo_t, hi_t = lo - _LIMIT_TOL, hi + _LIMIT_TOL
        base = np.remainder(q[j] + np.pi, _TWO_PI)
        base -= np.pi  # in [-pi, pi)
        if lo_t <= -np.pi and hi_t >= np.pi:
            # [-pi, pi) lies inside the limits and holds the representative of smallest |q|.
            out_q[j] = base
            outside[j] = False
            continue
        if lo_t >= -np.pi and hi_t < np.pi:
            # The limits lie inside [-pi, pi): no other representative can fit.
            out_q[j] = base
            outside[j] = (base < lo_t) | (base > hi_t)
            continue
        ks = range(int(np.ceil((lo_t - np.pi) / _TWO_PI)), int(np.floor((hi_t + np.pi) / _TWO_PI)) + 1)
        best = base.copy()
        best_abs = np.full(base.shape, np.inf)
        for kk in ks:
            cand = base + _TWO_PI * kk if kk else base
            ok = (cand >= lo_t) & (cand <= hi_t)
            better = ok & (np.abs(cand) < best_abs)
            best = np.where(better, cand, best)
            best_abs = np.where(better, np.abs(cand), best_abs)
        out_q[j] = best
        outside[j] = ~np.isfinite(best_abs)
    return out_q, outside


# --------------------------------------------------------------------------- nearest
def inverse_nearest(arm: OPWArm, T_base_flange, q_near, *, weights=None) -> np.ndarray:
    """The valid IK solution nearest to a reference joint vector.

    Among the valid branches (and, for joints whose range exceeds 2 pi, every 2 pi shift inside
    the limits) it returns the one with the smallest weighted Euclidean joint distance
    ``sqrt(sum_j w_j (q_j - q_near_j)^2)``. Where a joint is free (exact wrist singularity: J4;
    wrist centre on the J1 axis with ``b = 0``: J1) it takes the reference's value.

    Parameters
    ----------
    arm : OPWArm
    T_base_flange : (..., 4, 4) float
        Flange poses, metres.
    q_near : (..., 6) float
        Reference joints, rad; broadcasts against the poses.
    weights : (6,) float, optional
        Non-negative joint weights (default all 1).

    Returns
    -------
    q : (..., 6) float
        Nearest valid solution, rad; NaN rows where no branch is valid.
    """
    q_near = _as_joints(q_near)
    if not np.all(np.isfinite(q_near)):
        raise ShapeError("q_near: contains NaN or infinite values")
    w = np.ones(6) if weights is None else _vec(weights, 6, "weights")
    if np.any(w < 0):
        raise InputError(f"weights: expected 6 non-negative values, got {w.tolist()}")
    T = as_transform(T_base_flange, "T_base_flange")
    lead = np.broadcast_shapes(T.shape[:-2], q_near.shape[:-1])
    T = np.broadcast_to(T, lead + (4, 4))
    ref = np.broadcast_to(q_near, lead + (6,))
    theta_ref = (ref * arm.signs - arm.offsets).reshape(-1, 6)
    Q = _solve(arm, T, singular_tol=0.0, full=False, theta_free=theta_ref)  # (..., 8, 6)
    ref = ref[..., None, :]
    # Joints with more than one 2 pi representative inside the limits: take the nearest.
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    for j in np.nonzero(hi - lo > _TWO_PI - 1e-9)[0]:
        qj = Q[..., j]
        r = ref[..., j]
        shift = np.round((r - qj) / _TWO_PI) * _TWO_PI
        for cand in (qj + shift, qj + shift - _TWO_PI, qj + shift + _TWO_PI):
            ok = (cand >= lo[j] - _LIMIT_TOL) & (cand <= hi[j] + _LIMIT_TOL)
            qj = np.where(ok & (np.abs(cand - r) < np.abs(qj - r)), cand, qj)
        Q[..., j] = qj
    d2 = np.sum(w * (Q - ref) ** 2, axis=-1)  # (..., 8); NaN for invalid branches
    d2 = np.where(np.isnan(d2), np.inf, d2)
    best = np.argmin(d2, axis=-1)
    q = np.take_along_axis(Q, best[..., None, None], axis=-2)[..., 0, :]
    none = ~np.isfinite(np.take_along_axis(d2, best[..., None], axis=-1)[..., 0])
    return np.where(none[..., None], np.nan, q)
