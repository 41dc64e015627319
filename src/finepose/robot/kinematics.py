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
    "inverse_kinematics",
    "inverse_nearest",
    "joints_from_theta",
    "theta_from_joints",
]

# Branch order of the 8 solutions (shoulder, elbow, wrist), the order of opw_kinematics.
# shoulder 'front': the arm plane contains the wrist centre on the side J1 points to;
# 'back': J1 turned by ~180 deg, the arm reaches backwards over its base.
# elbow 'up'/'down': the elbow lies above/below the shoulder-to-wrist-centre line
# (for a2 = 0; for a2 != 0 the same two families, continuously).
# wrist 'noflip': theta5 >= 0; 'flip': theta5 < 0 (J4 turned by 180 deg, J6 by 180 deg).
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
_REACH_TOL = 1e-10  # relative slack in the acos arguments before a pose counts as out of reach
_LIMIT_TOL = 1e-12  # rad; a joint this close outside a limit still counts as inside


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.array(x, dtype=np.float64).reshape(-1)
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected {n} values, got array with shape {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    a.setflags(write=False)
    return a


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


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
        Point masses in kg that move with joint ``i`` (index 0 = the J1 turret).
    link_coms : (6, 3) float
        Centre of mass of each link in metres, in the frame just after joint ``i``
        (origin on the joint axis, see ``docs/robot.md``).
    payload_kg : float
        Rated (nominal) payload in kg; the default load of a simulated arm.
    payload_com : (3,) float
        Payload centre of mass in the flange frame, metres.
    max_payload_kg : float
        Maximum payload in kg.
    stiffness : (6,) float
        Joint stiffness in N m/rad used for gravity compliance; ``inf`` for a rigid joint.
    repeatability_m : float
        ISO 9283 pose repeatability RP of the arm in metres (datasheet "±" value).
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
        for k in ("a1", "a2", "b", "c1", "c2", "c3", "c4"):
            v = float(getattr(self, k))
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
            bad = np.nonzero(lim[:, 0] >= lim[:, 1])[0] + 1
            raise InputError(f"arm {self.name!r}: lower limit must be below the upper limit for joints {bad.tolist()}")
        set_(self, "limits", _frozen(lim))
        for k in ("T_link6_flange", "T_flange_tool"):
            set_(self, k, _frozen(as_transform(getattr(self, k), k)))
        set_(self, "link_masses", _vec(self.link_masses, 6, "link_masses"))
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
        if np.any(self.link_masses < 0):
            raise InputError(f"arm {self.name!r}: link_masses must be non-negative")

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
        return inverse_kinematics(self, T_base_flange).q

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
        """Validate one joint vector ``(6,)``: finite and inside the limits, else raise.

        Raises
        ------
        ShapeError
            Wrong shape, NaN or infinite entries.
        JointLimitError
            A joint is outside its limits; the message names the joints and the limits in degrees.
        """
        q = np.asarray(q, dtype=np.float64)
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


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.array_equal(T, np.eye(4)))


# --------------------------------------------------------------------------- inverse
@dataclass(frozen=True)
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
        Bit flags ``SINGULAR_WRIST`` / ``SINGULAR_SHOULDER`` / ``SINGULAR_ELBOW``; a singular
        branch is still a valid, exact solution (one of infinitely many there).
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


def _acos_clamped(x, unreachable):
    """acos of x, clamped where |x| exceeds 1 by rounding; marks |x| > 1 + tol as unreachable."""
    bad = np.abs(x) > 1.0 + _REACH_TOL
    unreachable |= bad
    return np.arccos(np.clip(x, -1.0, 1.0))


def _wrist(R, co1, s1, c23, s23, out6, b, flip_base):
    """Wrist angles of one arm solution; writes th4, th5, th6 of the noflip and flip branches.

    R is the tuple of the nine elements r_ij of R_base_link6; out6 is the (6, 8, N) theta array,
    b the arm-solution index 0..3, flip_base the index offset of the flipped branch (4).
    """
    r11, r12, r13, r21, r22, r23, r31, r32, r33 = R
    # Rows of R_03^T with R_03 = Rz(th1) Ry(th23): e1, e2, e3.
    e1x, e1y, e1z = co1 * c23, s1 * c23, -s23
    e2x, e2y = -s1, co1
    e3x, e3y, e3z = co1 * s23, s1 * s23, c23
    # Third and first columns of R_36 = R_03^T R_06 (= Rz(th4) Ry(th5) Rz(th6)).
    x = e1x * r13 + e1y * r23 + e1z * r33
    y = e2x * r13 + e2y * r23
    z = e3x * r13 + e3y * r23 + e3z * r33
    u1 = e1x * r11 + e1y * r21 + e1z * r31
    u2 = e2x * r11 + e2y * r21
    u3 = e3x * r11 + e3y * r21 + e3z * r31
    s5 = np.hypot(x, y)  # = sin(th5) >= 0, accurate near 0 (unlike sqrt(1 - z^2))
    th5 = np.arctan2(s5, z)
    tiny = s5 < 1e-12
    # At an exact wrist singularity th4 is free: take 0 (th6 then carries th4 + th6).
    th4 = np.where(tiny, 0.0, np.arctan2(y, x))
    safe = np.where(tiny, 1.0, s5)
    c4 = np.where(tiny, 1.0, x / safe)
    s4 = np.where(tiny, 0.0, y / safe)
    # th6 from the exact remainder Rz(th6) = Ry(th5)^T Rz(th4)^T R_36, first column; stays exact
    # near the wrist singularity where atan2(r32, -r31) loses all precision.
    A1 = c4 * u1 + s4 * u2
    A2 = c4 * u2 - s4 * u1
    th6 = np.arctan2(A2, z * A1 - s5 * u3)
    out6[3, b], out6[4, b], out6[5, b] = th4, th5, th6
    # Flipped wrist: Rz(th4 + pi) Ry(-th5) Rz(th6 + pi) is the same rotation.
    out6[3, b + flip_base], out6[4, b + flip_base], out6[5, b + flip_base] = th4 + np.pi, -th5, th6 + np.pi
    return s5


def inverse_kinematics(arm: OPWArm, T_base_flange, *, singular_tol: float = 1e-6) -> IKSolutions:
    """Closed-form inverse kinematics: all 8 branches of each pose.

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
    T = as_transform(T_base_flange, "T_base_flange")
    lead = T.shape[:-2]
    T = T.reshape(-1, 4, 4)
    if not _is_identity(arm.T_link6_flange):
        T = T @ invert(arm.T_link6_flange)
    a1, a2, b, c1, c2, c3, c4 = arm.opw
    n = T.shape[0]
    # Structure of arrays: nine rotation elements and the position, each (N,) contiguous.
    r11, r12, r13 = (np.ascontiguousarray(T[:, 0, j]) for j in range(3))
    r21, r22, r23 = (np.ascontiguousarray(T[:, 1, j]) for j in range(3))
    r31, r32, r33 = (np.ascontiguousarray(T[:, 2, j]) for j in range(3))
    px, py, pz = (np.ascontiguousarray(T[:, i, 3]) for i in range(3))

    # Wrist centre C = u0 - c4 R e_z.
    cx = px - c4 * r13
    cy = py - c4 * r23
    cz = pz - c4 * r33
    rho2 = cx * cx + cy * cy
    nx1_sq = rho2 - b * b
    unreach_all = nx1_sq < -_REACH_TOL * max(b * b, 1e-300) - 1e-18  # inside the b-cylinder
    nx1_abs = np.sqrt(np.maximum(nx1_sq, 0.0))  # distance from the J1 axis beyond the b offset
    shoulder_sing = nx1_abs < singular_tol
    nx1 = nx1_abs - a1

    tmp1 = np.arctan2(cy, cx)
    tmp2 = np.arctan2(b, nx1 + a1)
    th1_i = tmp1 - tmp2
    th1_ii = tmp1 + tmp2 - np.pi

    dz = cz - c1
    s1_2 = nx1 * nx1 + dz * dz
    nx2 = nx1 + 2.0 * a1
    s2_2 = nx2 * nx2 + dz * dz
    k_2 = a2 * a2 + c3 * c3
    k = np.sqrt(k_2)
    s1 = np.sqrt(s1_2)
    s2 = np.sqrt(s2_2)
    psi3 = np.arctan2(a2, c3)

    unreach_i = unreach_all.copy()
    unreach_ii = unreach_all.copy()
    # Law of cosines at shoulder and elbow (Brandstötter et al. 2014, th2 and th3).
    with np.errstate(divide="ignore", invalid="ignore"):
        arg2_i = (s1_2 + c2 * c2 - k_2) / (2.0 * np.where(s1 > 0, s1, 1.0) * c2)
        arg2_ii = (s2_2 + c2 * c2 - k_2) / (2.0 * np.where(s2 > 0, s2, 1.0) * c2)
    arg3_i = (s1_2 - c2 * c2 - k_2) / (2.0 * c2 * k)
    arg3_ii = (s2_2 - c2 * c2 - k_2) / (2.0 * c2 * k)
    acos2_i = _acos_clamped(arg2_i, unreach_i)
    acos2_ii = _acos_clamped(arg2_ii, unreach_ii)
    acos3_i = _acos_clamped(arg3_i, unreach_i)
    acos3_ii = _acos_clamped(arg3_ii, unreach_ii)
    elbow_sing_i = np.sin(acos3_i) < singular_tol
    elbow_sing_ii = np.sin(acos3_ii) < singular_tol

    at_i = np.arctan2(nx1, dz)
    at_ii = np.arctan2(nx2, dz)
    th2 = (-acos2_i + at_i, acos2_i + at_i, -acos2_ii - at_ii, acos2_ii - at_ii)
    th3 = (acos3_i - psi3, -acos3_i - psi3, acos3_ii - psi3, -acos3_ii - psi3)
    th1 = (th1_i, th1_i, th1_ii, th1_ii)

    theta = np.empty((6, 8, n))  # joint-major layout: (joint, branch, pose)
    Rel = (r11, r12, r13, r21, r22, r23, r31, r32, r33)
    wrist_sing = np.empty((4, n), dtype=bool)
    for j in range(4):
        co1, sn1 = (np.cos(th1_i), np.sin(th1_i)) if j < 2 else (np.cos(th1_ii), np.sin(th1_ii))
        t23 = th2[j] + th3[j]
        s5 = _wrist(Rel, co1, sn1, np.cos(t23), np.sin(t23), theta, j, 4)
        theta[0, j] = theta[0, j + 4] = th1[j]
        theta[1, j] = theta[1, j + 4] = th2[j]
        theta[2, j] = theta[2, j + 4] = th3[j]
        wrist_sing[j] = s5 < singular_tol

    # Joint values, then wrap each joint by 2 pi k into its limits where one fits.
    q = (theta + arm.offsets[:, None, None]) * arm.signs[:, None, None]
    q, out = _wrap_into_limits(q, arm.limits)

    unreach = np.empty((8, n), dtype=bool)
    unreach[[0, 1, 4, 5]] = unreach_i
    unreach[[2, 3, 6, 7]] = unreach_ii
    out &= ~unreach[None]
    limit_bad = np.any(out, axis=0)
    reason = np.where(unreach, REASON_UNREACHABLE, np.uint8(0)) | np.where(limit_bad, REASON_JOINT_LIMIT, np.uint8(0))
    valid = reason == 0

    sing = np.zeros((8, n), dtype=np.uint8)
    ws = np.concatenate([wrist_sing, wrist_sing], axis=0)
    sing |= np.where(ws, SINGULAR_WRIST, np.uint8(0))
    sing |= np.where(shoulder_sing[None], SINGULAR_SHOULDER, np.uint8(0))
    es = np.stack([elbow_sing_i, elbow_sing_i, elbow_sing_ii, elbow_sing_ii] * 2)
    sing |= np.where(es, SINGULAR_ELBOW, np.uint8(0))
    sing = np.where(unreach, np.uint8(0), sing)

    q_raw = np.where(unreach[None], np.nan, q)
    q_valid = np.where(valid[None], q, np.nan)
    # (6, 8, N) -> (..., 8, 6)
    q_valid = np.ascontiguousarray(q_valid.transpose(2, 1, 0)).reshape(lead + (8, 6))
    q_raw = np.ascontiguousarray(q_raw.transpose(2, 1, 0)).reshape(lead + (8, 6))
    out = np.ascontiguousarray(out.transpose(2, 1, 0)).reshape(lead + (8, 6))
    return IKSolutions(
        q=q_valid,
        q_raw=q_raw,
        valid=valid.T.reshape(lead + (8,)),
        reason=reason.T.reshape(lead + (8,)),
        out_of_limits=out,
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
        base = np.remainder(q[j] + np.pi, _TWO_PI) - np.pi  # in [-pi, pi)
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


def inverse_nearest(arm: OPWArm, T_base_flange, q_near, *, weights=None) -> np.ndarray:
    """The valid IK solution nearest to a reference joint vector.

    Among the valid branches (and, for joints whose range exceeds 2 pi, every 2 pi shift inside
    the limits) it returns the one with the smallest weighted Euclidean joint distance
    ``sqrt(sum_j w_j (q_j - q_near_j)^2)``. At a wrist singularity the free J4 is set to the
    reference J4 (and J6 takes up the rest) when that stays inside the limits.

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
    sol = inverse_kinematics(arm, T_base_flange)
    q_near = _as_joints(q_near)
    if not np.all(np.isfinite(q_near)):
        raise ShapeError("q_near: contains NaN or infinite values")
    w = np.ones(6) if weights is None else _vec(weights, 6, "weights")
    if np.any(w < 0):
        raise InputError(f"weights: expected 6 non-negative values, got {w.tolist()}")
    Q = sol.q  # (..., 8, 6)
    lead = np.broadcast_shapes(Q.shape[:-2], q_near.shape[:-1])
    Q = np.broadcast_to(Q, lead + (8, 6)).copy()
    ref = np.broadcast_to(q_near, lead + (6,))[..., None, :]
    sing = np.broadcast_to(sol.singular, lead + (8,))
    # Wrist singularity: move the free J4 to the reference, keep J4 (+/-) J6 fixed.
    ws = (sing & SINGULAR_WRIST) != 0
    if np.any(ws):
        Q = _resolve_wrist_singularity(arm, Q, ref, ws)
    # Joints with more than one 2 pi representative inside the limits: take the nearest.
    lo, hi = arm.limits[:, 0], arm.limits[:, 1]
    for j in np.nonzero(hi - lo > np.pi)[0]:
        qj = Q[..., j]
        shift = np.round((ref[..., j] - qj) / _TWO_PI) * _TWO_PI
        for cand in (qj + shift, qj + shift - _TWO_PI, qj + shift + _TWO_PI):
            ok = (cand >= lo[j] - _LIMIT_TOL) & (cand <= hi[j] + _LIMIT_TOL)
            better = ok & (np.abs(cand - ref[..., j]) < np.abs(qj - ref[..., j]))
            qj = np.where(better, cand, qj)
        Q[..., j] = qj
    d2 = np.sum(w * (Q - ref) ** 2, axis=-1)  # (..., 8); NaN for invalid
    d2 = np.where(np.isnan(d2), np.inf, d2)
    best = np.argmin(d2, axis=-1)
    q = np.take_along_axis(Q, best[..., None, None], axis=-2)[..., 0, :]
    none = ~np.isfinite(np.take_along_axis(d2, best[..., None], axis=-1)[..., 0])
    return np.where(none[..., None], np.nan, q)


def _resolve_wrist_singularity(arm: OPWArm, Q, ref, ws):
    """Redistribute J4/J6 of wrist-singular branches so that J4 equals the reference J4.

    Only where ``|sin th5| < 1e-10``: there the pose depends on ``th4 + th6`` (``th5 ~ 0``) or
    ``th4 - th6`` (``th5 ~ pi``) alone, and moving J4 changes the flange rotation by at most
    ``|th5| * |dth4| < 4e-10`` rad. Between that and the flag threshold the pose still fixes J4.
    """
    th = Q * arm.signs - arm.offsets
    th_ref = np.broadcast_to(ref * arm.signs - arm.offsets, th.shape)
    exact = ws & (np.abs(np.sin(th[..., 4])) < 1e-10)
    c5 = np.cos(th[..., 4])
    keep = np.where(c5 >= 0, th[..., 3] + th[..., 5], th[..., 3] - th[..., 5])
    new4 = th_ref[..., 3]
    new6 = np.where(c5 >= 0, keep - new4, new4 - keep)
    cand = th.copy()
    cand[..., 3] = new4
    cand[..., 5] = new6
    qc = (cand + arm.offsets) * arm.signs
    qc_w, outside = _wrap_into_limits(np.moveaxis(qc, -1, 0), arm.limits)
    qc_w = np.moveaxis(qc_w, 0, -1)
    ok = exact & ~np.any(outside, axis=0)
    return np.where(ok[..., None], qc_w, Q)
