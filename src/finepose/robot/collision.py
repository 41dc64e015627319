"""Collision geometry of the arm: one capsule per link, derived from the OPW dimensions.

The links of an OPW arm (``finepose.robot.kinematics``) are straight segments between the joint
centres: the turret (base to shoulder), the upper arm (shoulder to elbow, length ``c2``), the
forearm (elbow, ``a2`` across, ``c3`` along, to the wrist centre) and the wrist (wrist centre
to flange, ``c4``). Each becomes a capsule (segment + radius). The radii are fractions of the
link lengths, sized to envelop the cast links of the presets (Stäubli TX2 datasheet drawings:
upper arm about 0.18 c2, forearm about 0.13 c3); they are conservative envelopes, not
the vendor's CAD. A vendor model replaces them: :func:`urdf_collision_model` reads a URDF with
collision meshes (yourdfpy).

Capsules are ``(..., L, 2, 3)`` end points plus ``(L,)`` radii, base frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FileFormatError, InputError
from .kinematics import OPWArm, _as_joints

__all__ = ["LinkCapsules", "link_capsules", "capsule_segments", "urdf_collision_model", "UrdfCollisionModel",
           "link_sweep_radii"]

LINK_NAMES = ("turret", "upper_arm", "forearm_offset", "forearm", "wrist")


@dataclass(frozen=True)
class LinkCapsules:
    """Capsule model of an arm's links: names, radii (m) and which joint moves each link last."""

    names: tuple
    radii: np.ndarray
    last_joint: np.ndarray  # index (0..5) of the last joint that moves the link

    def segments(self, arm: OPWArm, q) -> np.ndarray:
        """End points ``(..., L, 2, 3)`` of the capsules at joints ``q`` ``(..., 6)``."""
        return capsule_segments(arm, q)


def link_capsules(arm: OPWArm, *, scale: float = 1.0) -> LinkCapsules:
    """Default capsule radii from the arm's dimensions (see the module docstring)."""
    c1, c2, c3, c4 = arm.c1, arm.c2, np.hypot(arm.a2, arm.c3), arm.c4
    r = np.array([
        max(0.30 * c1, 0.06),  # turret
        max(0.18 * c2, 0.04),  # upper arm
        max(0.13 * c3, 0.035),  # forearm, elbow part (across a2)
        max(0.13 * c3, 0.035),  # forearm
        max(0.60 * c4, 0.035),  # wrist
    ]) * float(scale)
    return LinkCapsules(LINK_NAMES, r, np.array([0, 1, 2, 2, 4]))


def capsule_segments(arm: OPWArm, q, *, flange=None) -> np.ndarray:
    """Joint-centre segments ``(..., 5, 2, 3)`` of the links (base frame, m) at joints ``q``.

    The chain is the one of :func:`~finepose.robot.forward_kinematics`; the wrist segment ends at
    the flange origin (``T_link6_flange`` included), so ``capsule_segments(arm, q)[..., 4, 1]``
    equals ``arm.forward(q)[..., :3, 3]``. ``flange``: that position if the caller already has it
    (saves the forward kinematics).
    """
    q = _as_joints(q)
    a1, a2, b, c1, c2, c3, c4 = arm.opw
    th = q * arm.signs - arm.offsets
    t1, t2, t3 = th[..., 0], th[..., 1], th[..., 2]
    s1, co1 = np.sin(t1), np.cos(t1)
    lead = q.shape[:-1]

    def rot1(x, y, z):  # Rz(t1) @ (x, y, z)
        return np.stack([x * co1 - y * s1, x * s1 + y * co1, np.broadcast_to(z, t1.shape)], axis=-1)

    zero = np.zeros(lead)
    base = np.stack([zero, zero, np.full(lead, min(0.15 * c1, 0.1))], axis=-1)
    shoulder = rot1(np.full(lead, a1), np.full(lead, b), np.full(lead, c1))
    # elbow: shoulder + Rz(t1) Ry(t2) (0, 0, c2)
    elbow = shoulder + rot1(c2 * np.sin(t2), zero, c2 * np.cos(t2))
    t23 = t2 + t3
    mid = elbow + rot1(a2 * np.cos(t23), zero, -a2 * np.sin(t23))
    wrist = mid + rot1(c3 * np.sin(t23), zero, c3 * np.cos(t23))
    flange = arm.forward(q)[..., :3, 3] if flange is None else np.broadcast_to(flange, wrist.shape)
    seg = np.stack([
        np.stack([base, shoulder], axis=-2),
        np.stack([shoulder, elbow], axis=-2),
        np.stack([elbow, mid], axis=-2),
        np.stack([mid, wrist], axis=-2),
        np.stack([wrist, flange], axis=-2),
    ], axis=-3)
    return seg


def link_sweep_radii(arm: OPWArm, extra: float) -> np.ndarray:
    """Upper bounds (6,) m on the distance of any point of the moving bodies from each joint axis.

    Joint ``i`` moves links after it plus the tool/sample (``extra``: the largest distance of
    any tool or sample point from the flange, plus capsule radii). A joint step ``dq`` then moves
    no point by more than ``sum_i |dq_i| r_i`` — the bound used for swept collision checks.
    """
    c2, c3, c4 = arm.c2, np.hypot(arm.a2, arm.c3), arm.c4
    reach_wrist = c4 + float(extra)
    r6 = reach_wrist
    r5 = reach_wrist
    r4 = reach_wrist
    r3 = c3 + reach_wrist
    r2 = c2 + c3 + reach_wrist
    r1 = abs(arm.a1) + abs(arm.b) + c2 + c3 + reach_wrist
    return np.array([r1, r2, r3, r4, r5, r6])


# --------------------------------------------------------------------------- URDF
def _rot_axis(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(n, 4, 4) rotations by ``angles`` (n,) about the unit ``axis`` (3,)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    T = np.zeros((len(angles), 4, 4))
    T[:, :3, :3] = np.eye(3) + s * K + (1 - c) * (K @ K)
    T[:, 3, 3] = 1.0
    return T


class UrdfCollisionModel:
    """Collision meshes of a vendor URDF (yourdfpy), posed by our joint vector.

    The URDF's first six actuated joints are taken as J1..J6, in the file's order; joint values
    are passed through unchanged (the URDF and the OPW model must use the same zero and sign
    convention: :meth:`check_against` compares the flange link with ``arm.forward(q)``).

    For the planner's collision world each link with collision geometry becomes one body: its
    collision geometries merged into one mesh in the link frame (``link_meshes``), posed by
    :meth:`link_poses` (a vectorised forward kinematics of the URDF chain, revolute, continuous
    and fixed joints), plus an enclosing capsule in the link frame (``link_capsules_local``,
    radii ``capsule_radii``) that the world uses for its distance and motion bounds and the
    visibility for occlusion (conservative: every mesh point is inside it).
    """

    def __init__(self, path, *, flange_link: str | None = None):
        try:
            import yourdfpy
        except ImportError as exc:  # pragma: no cover - declared dependency
            raise InputError(f"URDF support needs yourdfpy: {exc}") from None
        self.path = str(path)
        if not __import__("pathlib").Path(path).is_file():
            raise InputError(f"URDF {path}: no such file")
        import logging
        import xml.etree.ElementTree as ET

        try:
            ET.parse(str(path))
        except ET.ParseError as exc:
            raise FileFormatError(f"URDF {path}: not valid XML ({exc})") from None
        log = logging.getLogger("yourdfpy")
        level = log.level
        log.setLevel(logging.CRITICAL)  # its own messages on stderr; problems become one error below
        try:
            self._load(yourdfpy, path, flange_link)
        finally:
            log.setLevel(level)

    def _load(self, yourdfpy, path, flange_link):
        try:
            self.urdf = yourdfpy.URDF.load(str(path), build_collision_scene_graph=True, load_collision_meshes=True)
        except Exception as exc:  # yourdfpy raises many types on bad files
            raise FileFormatError(f"URDF {path}: cannot read it ({type(exc).__name__}: {exc})".splitlines()[0]) from None
        joints = self.urdf.actuated_joint_names
        if len(joints) < 6:
            raise FileFormatError(f"URDF {path}: {len(joints)} actuated joints, need 6")
        self.joint_names = list(joints[:6])
        self.links = [name for name, link in self.urdf.link_map.items() if link.collisions]
        if not self.links:
            raise FileFormatError(f"URDF {path}: no link has collision geometry")
        self._build_chain(flange_link)
        self._build_link_meshes()

    # ---- kinematic chain (numpy, batched)
    def _build_chain(self, flange_link):
        u = self.urdf
        jmap = {j.child: j for j in u.robot.joints}
        self.base_link = u.base_link
        index = {n: i for i, n in enumerate(self.joint_names)}
        for j in u.robot.joints:
            if j.type not in ("revolute", "continuous", "fixed"):
                raise FileFormatError(f"URDF {self.path}: joint {j.name!r} is {j.type}; only revolute, continuous "
                                      "and fixed joints are supported")
            if getattr(j, "mimic", None) is not None:
                raise FileFormatError(f"URDF {self.path}: joint {j.name!r} mimics another joint; not supported")

        def chain(link):
            steps = []
            while link != self.base_link:
                j = jmap.get(link)
                if j is None:
                    raise FileFormatError(f"URDF {self.path}: link {link!r} is not connected to the base "
                                          f"{self.base_link!r}")
                origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
                k = index.get(j.name, -1)
                if j.type != "fixed" and k < 0:
                    raise FileFormatError(f"URDF {self.path}: joint {j.name!r} is actuated but not among the first "
                                          "six (a seventh axis is not supported)")
                axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
                steps.append((origin, k if j.type != "fixed" else -1, axis / np.linalg.norm(axis)))
                link = j.parent
            return steps[::-1]

        self._chains = {name: chain(name) for name in self.links}
        # the flange: the named link, else the end of the chain after J6 (through fixed joints)
        if flange_link is None:
            children = {}
            for j in u.robot.joints:
                children.setdefault(j.parent, []).append(j)
            link = next(j.child for j in u.robot.joints if j.name == self.joint_names[5])
            while len(children.get(link, [])) == 1 and children[link][0].type == "fixed":
                link = children[link][0].child
            flange_link = link
        if flange_link not in u.link_map:
            raise FileFormatError(f"URDF {self.path}: no link {flange_link!r} (the flange)")
        self.flange_link = flange_link
        self._flange_chain = chain(flange_link)
        # joint frames: the child link of each of J1..J6 (its origin lies on the joint axis)
        self._joint_chains = [chain(next(j.child for j in u.robot.joints if j.name == n)) for n in self.joint_names]
        self._joint_axes = [next(j for j in u.robot.joints if j.name == n).axis for n in self.joint_names]
        self.last_joint = np.array([max([k for _, k, _ in self._chains[n]], default=-1) for n in self.links])

    def _pose(self, steps, q):
        q = np.asarray(q, dtype=float).reshape(-1, 6)
        T = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        for origin, k, axis in steps:
            T = T @ origin
            if k >= 0:
                T = T @ _rot_axis(axis, q[:, k])
        return T

    def link_poses(self, q) -> np.ndarray:
        """``T_base_link`` (n, L, 4, 4) of the collision links (``links`` order) at joints ``q`` (n, 6)."""
        return np.stack([self._pose(self._chains[n], q) for n in self.links], axis=1)

    def flange_pose(self, q) -> np.ndarray:
        """``T_base_flange`` (n, 4, 4) of the flange link at joints ``q`` (n, 6)."""
        return self._pose(self._flange_chain, q)

    def joint_frames(self, q) -> tuple:
        """Points (n, 6, 3) on the six joint axes and the axes (n, 6, 3), base frame, at joints ``q``."""
        T = np.stack([self._pose(c, q) for c in self._joint_chains], axis=1)
        ax = np.einsum("nkij,kj->nki", T[..., :3, :3], np.asarray(self._joint_axes, dtype=float))
        return T[..., :3, 3], ax / np.linalg.norm(ax, axis=-1, keepdims=True)

    def check_against(self, arm, *, n: int = 24, tol_m: float = 1e-4, tol_rad: float = 1e-3) -> None:
        """Raise InputError unless the flange link follows ``arm.forward`` (same zeros, signs, base)."""
        rng = np.random.default_rng(0)
        q = rng.uniform(arm.limits[:, 0], arm.limits[:, 1], (n, 6))
        A, B = arm.forward(q), self.flange_pose(q)
        dp = float(np.max(np.linalg.norm(A[:, :3, 3] - B[:, :3, 3], axis=1)))
        c = np.clip((np.einsum("nij,nij->n", A[:, :3, :3], B[:, :3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        da = float(np.max(np.arccos(c)))
        if dp > tol_m or da > tol_rad:
            raise InputError(f"URDF {self.path}: its flange link {self.flange_link!r} is up to {dp * 1e3:.1f} mm and "
                             f"{np.degrees(da):.2f} deg from robot {arm.name}'s flange at the same joints; the URDF "
                             "must describe the scene's robot (same base, joint zeros and signs)")

    # ---- collision meshes per link
    def _build_link_meshes(self):
        meshes, caps, radii = [], [], []
        for name in self.links:
            parts = [self._collision_mesh(name, c) for c in self.urdf.link_map[name].collisions]
            import trimesh

            m = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
            if len(m.faces) == 0:
                raise FileFormatError(f"URDF {self.path}: link {name!r}: empty collision mesh")
            meshes.append(m)
            p0, p1, r = _enclosing_capsule(np.asarray(m.vertices, dtype=float))
            caps.append(np.stack([p0, p1]))
            radii.append(r)
        self.link_meshes = meshes
        self.link_capsules_local = np.array(caps)  # (L, 2, 3) link frames
        self.capsule_radii = np.array(radii)

    def _collision_mesh(self, link: str, c):
        """One collision element as a trimesh in the link frame (primitives circumscribed)."""
        import trimesh

        g = c.geometry
        if g.box is not None:
            m = trimesh.creation.box(extents=np.asarray(g.box.size, dtype=float))
        elif g.cylinder is not None:  # the polygon's faces touch the cylinder from outside
            n = 32
            m = trimesh.creation.cylinder(radius=g.cylinder.radius / np.cos(np.pi / n), height=g.cylinder.length,
                                          sections=n)
        elif g.sphere is not None:
            m = trimesh.creation.icosphere(subdivisions=3, radius=g.sphere.radius * 1.01)  # faces outside the sphere
        elif g.mesh is not None:
            fname = g.mesh.filename
            try:
                path = self.urdf._filename_handler(fname)
            except Exception:  # noqa: BLE001 - yourdfpy's handlers raise various types
                path = fname
            if not __import__("os").path.isfile(str(path)):
                raise FileFormatError(f"URDF {self.path}: link {link!r}: collision mesh {fname!r} not found")
            try:
                m = trimesh.load(str(path), force="mesh")
            except Exception as exc:  # noqa: BLE001 - trimesh raises various types on bad files
                raise FileFormatError(f"URDF {self.path}: link {link!r}: collision mesh {fname!r} unreadable "
                                      f"({type(exc).__name__})") from None
            if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
                raise FileFormatError(f"URDF {self.path}: link {link!r}: collision mesh {fname!r} has no triangles")
            if g.mesh.scale is not None:
                m.apply_scale(np.broadcast_to(np.asarray(g.mesh.scale, dtype=float), (3,)))
        else:
            raise FileFormatError(f"URDF {self.path}: link {link!r}: a collision element without geometry")
        if c.origin is not None:
            m.apply_transform(np.asarray(c.origin, dtype=float))
        return m

    def _update(self, q):
        q = np.asarray(q, dtype=float).reshape(6)
        self.urdf.update_cfg({n: float(v) for n, v in zip(self.joint_names, q)})

    def link_pose(self, q, link: str) -> np.ndarray:
        """``T_base_link`` (4, 4) of a URDF link at joints ``q`` (6,) rad (yourdfpy's own kinematics)."""
        self._update(q)
        return np.asarray(self.urdf.get_transform(link, self.urdf.base_link), dtype=float)

    def meshes(self, q) -> list:
        """``[(geometry name, trimesh in the base frame)]`` of every collision geometry at joints ``q``
        (yourdfpy's own scene graph)."""
        self._update(q)
        scene = self.urdf.collision_scene
        out = []
        for node in scene.graph.nodes_geometry:
            T, geom = scene.graph[node]
            m = scene.geometry[geom].copy()
            m.apply_transform(T)
            out.append((node, m))
        return out


def _enclosing_capsule(V: np.ndarray):
    """A capsule (p0, p1, r) containing the points V (k, 3): axis along their principal direction."""
    c = V.mean(axis=0)
    _, _, Wt = np.linalg.svd(V - c, full_matrices=False)
    a = Wt[0]
    t = (V - c) @ a
    radial = np.linalg.norm((V - c) - t[:, None] * a, axis=1)
    r = float(radial.max())
    # the shortest axis segment [t0, t1] that keeps every point within r (the end caps are spheres)
    s = np.sqrt(np.maximum(r * r - radial ** 2, 0.0))
    t0, t1 = float(np.min(t + s)), float(np.max(t - s))
    if t0 > t1:  # every point is within r of one axis point
        t0 = t1 = 0.5 * (t0 + t1)
    return c + t0 * a, c + t1 * a, r * (1.0 + 1e-9) + 1e-9  # grown so that rounding keeps every point inside


def urdf_collision_model(path, **kwargs) -> UrdfCollisionModel:
    """Load a URDF with collision meshes (see :class:`UrdfCollisionModel`)."""
    return UrdfCollisionModel(path, **kwargs)
