"""A rig of N calibrated cameras sharing one frame, its presets and its TOML/JSON file format.

Each camera has intrinsics and an extrinsic ``T_cam_rig`` (``p_cam = T_cam_rig @ p_rig``).

Rig file (TOML or JSON, same keys; lengths in millimetres, as every finepose file)::

    format = "finepose-rig"
    version = 1
    name = "seed000-pair"

    [[cameras]]
    name = "cam0"
    width_px = 5472
    height_px = 3648
    fx_px = 20833.33
    fy_px = 20833.33
    cx_px = 2735.5
    cy_px = 1823.5
    skew_px = 0.0                       # optional
    distortion = [-0.05, 0.1, 0, 0, 0]  # OpenCV order k1 k2 p1 p2 k3 [k4 k5 k6 [s1 s2 s3 s4]]
    R_cam_rig = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    t_cam_rig_mm = [0, 0, 1000]
    [cameras.optics]                    # optional, used by the simulator (depth of field)
    focal_length_mm = 50.0
    pixel_size_um = 2.4
    f_number = 5.6
    focus_distance_mm = 1191.6
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, InputError, ShapeError
from ..geometry import apply, as_rotation, as_transform, invert, skew, transform_from
from .model import Intrinsics, _project_unchecked, in_image

__all__ = [
    "Camera",
    "CameraRig",
    "Optics",
    "PRESETS",
    "look_at",
    "six_camera_rig",
    "two_camera_rig",
]

FORMAT = "finepose-rig"


@dataclass(frozen=True)
class Optics:
    """Physical lens and sensor data, for depth of field (the simulator) and reports.

    Attributes
    ----------
    focal_length_m : float
        Lens focal length, metres.
    pixel_size_m : float
        Pixel pitch, metres.
    f_number : float
        Working aperture N (entrance pupil diameter = f / N).
    focus_distance_m : float
        Distance from the camera centre at which the lens is focused, metres.
    """

    focal_length_m: float
    pixel_size_m: float
    f_number: float
    focus_distance_m: float

    def __post_init__(self):
        for k in ("focal_length_m", "pixel_size_m", "f_number", "focus_distance_m"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"Optics.{k}: must be a positive number, got {v}")
        if self.focus_distance_m <= self.focal_length_m:
            raise InputError("Optics: the focus distance must exceed the focal length")


@dataclass(frozen=True)
class Camera:
    """One camera of a rig: a name, intrinsics, ``T_cam_rig`` ``(4, 4)`` (metres) and optional optics."""

    name: str
    intrinsics: Intrinsics
    T_cam_rig: np.ndarray
    optics: Optics | None = None

    def __post_init__(self):
        if not isinstance(self.intrinsics, Intrinsics):
            raise InputError(f"Camera {self.name!r}: intrinsics must be an Intrinsics, got {type(self.intrinsics).__name__}")
        T = as_transform(self.T_cam_rig, f"Camera {self.name!r} T_cam_rig", tol=1e-9).copy()
        T.setflags(write=False)
        object.__setattr__(self, "T_cam_rig", T)

    @property
    def centre_rig(self) -> np.ndarray:
        """(3,) camera centre in the rig frame, metres."""
        return invert(self.T_cam_rig)[:3, 3]

    @property
    def axis_rig(self) -> np.ndarray:
        """(3,) optical axis (camera +z) in the rig frame."""
        return self.T_cam_rig[2, :3].copy()


def look_at(centre, target, up) -> np.ndarray:
    """``T_cam_rig`` ``(4, 4)`` of a camera at ``centre`` looking at ``target``, image-up along ``up``.

    Parameters
    ----------
    centre, target, up : (3,) float
        Rig-frame camera centre and target (metres) and the rig direction that
        should point up in the image (towards -v).
    """
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    if np.linalg.norm(z) == 0:
        raise InputError("look_at: centre and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(-np.asarray(up, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:
        raise InputError("look_at: 'up' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_rig_cam = np.stack([x, y, z], axis=1)
    return invert(transform_from(R_rig_cam, c))


class CameraRig:
    """N cameras in a common ``rig`` frame.

    The rig holds immutable :class:`Camera` objects; methods hand out arrays,
    never internal state. Build one from cameras, a preset
    (:meth:`preset`) or a file (:meth:`load`).
    """

    def __init__(self, cameras, *, name: str = "rig"):
        cams = tuple(cameras)
        if len(cams) < 1:
            raise InputError("CameraRig: needs at least one camera")
        for c in cams:
            if not isinstance(c, Camera):
                raise InputError(f"CameraRig: expected Camera objects, got {type(c).__name__}")
        names = [c.name for c in cams]
        if len(set(names)) != len(names):
            raise InputError(f"CameraRig: camera names must be unique, got {names}")
        self._cameras = cams
        self.name = str(name)
        self._T = np.stack([c.T_cam_rig for c in cams])
        self._T.setflags(write=False)

    # ----------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self._cameras)

    def __getitem__(self, i) -> Camera:
        if isinstance(i, str):
            return self._cameras[self.index(i)]
        return self._cameras[i]

    def __iter__(self):
        return iter(self._cameras)

    def __repr__(self) -> str:
        return f"CameraRig({self.name!r}, cameras={self.names})"

    @property
    def cameras(self) -> tuple[Camera, ...]:
        return self._cameras

    @property
    def names(self) -> list[str]:
        return [c.name for c in self._cameras]

    def index(self, name: str) -> int:
        """Index of the camera called ``name``."""
        for i, c in enumerate(self._cameras):
            if c.name == name:
                return i
        raise InputError(f"Unknown camera {name!r}. Choose from: " + ", ".join(repr(n) for n in self.names))

    @property
    def T_cam_rig(self) -> np.ndarray:
        """(C, 4, 4) stacked extrinsics (a copy)."""
        return self._T.copy()

    @property
    def centres(self) -> np.ndarray:
        """(C, 3) camera centres in the rig frame, metres."""
        return invert(self._T)[:, :3, 3]

    def replace_camera(self, i: int, **changes) -> "CameraRig":
        """A new rig with camera ``i`` changed (``intrinsics=``, ``T_cam_rig=``, ``optics=``)."""
        cams = list(self._cameras)
        cams[i] = replace(cams[i], **changes)
        return CameraRig(cams, name=self.name)

    @property
    def stacked(self) -> dict:
        """Per-camera parameters as arrays for vectorised code (read-only, cached).

        Keys: ``fx, fy, cx, cy, skew`` (C,) px; ``dist`` tuple of 12 arrays (C,);
        ``R`` (C, 3, 3); ``t`` (C, 3) m (from ``T_cam_rig``).
        """
        if getattr(self, "_stack", None) is None:
            ks = [c.intrinsics for c in self._cameras]
            st = {name: np.array([getattr(k, name) for k in ks]) for name in ("fx", "fy", "cx", "cy", "skew")}
            D = np.array([k.dist for k in ks])
            st["dist"] = tuple(D[:, n].copy() for n in range(12))
            st["R"] = self._T[:, :3, :3].copy()
            st["t"] = self._T[:, :3, 3].copy()
            for v in list(st.values()) + list(st["dist"]):
                if isinstance(v, np.ndarray):
                    v.setflags(write=False)
            self._stack = st
        return self._stack

    # ----------------------------------------------------------------- geometry
    def to_cameras(self, P_rig) -> np.ndarray:
        """Points ``(N, 3)`` in the rig frame -> ``(C, N, 3)`` in each camera frame."""
        P = np.asarray(P_rig, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise ShapeError(f"P_rig: expected shape (N, 3), got {P.shape}")
        return apply(self._T, P[None])

    def project(self, P_rig, *, margin_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Project rig-frame points ``(N, 3)`` into every camera.

        Returns
        -------
        uv : (C, N, 2) float
            Pixels; NaN where the point is behind the camera.
        visible : (C, N) bool
            In front of the camera and inside the image (with ``margin_px``).
        """
        P_cam = self.to_cameras(P_rig)
        front = P_cam[..., 2] > 0
        uv = np.full(P_cam.shape[:-1] + (2,), np.nan)
        vis = np.zeros(front.shape, dtype=bool)
        for i, c in enumerate(self._cameras):
            if np.any(front[i]):
                uv[i, front[i]] = _project_unchecked(c.intrinsics, P_cam[i, front[i]])
                vis[i] = front[i] & in_image(c.intrinsics, uv[i], margin_px=margin_px)
        return uv, vis

    def relative(self, i: int, j: int) -> np.ndarray:
        """``T_camj_cami`` ``(4, 4)``."""
        return self._T[j] @ invert(self._T[i])

    def essential(self, i: int, j: int) -> np.ndarray:
        """Essential matrix ``(3, 3)`` with ``x_j^T E x_i = 0`` for undistorted normalised homogeneous points."""
        T = self.relative(i, j)
        return skew(T[:3, 3]) @ T[:3, :3]

    # ----------------------------------------------------------------- I/O
    def to_dict(self) -> dict:
        """The rig as a plain dict in the file format (millimetres)."""
        cams = []
        for c in self._cameras:
            k = c.intrinsics
            d = {
                "name": c.name,
                "width_px": k.width,
                "height_px": k.height,
                "fx_px": k.fx,
                "fy_px": k.fy,
                "cx_px": k.cx,
                "cy_px": k.cy,
                "skew_px": k.skew,
                "distortion": list(k.dist),
                "R_cam_rig": c.T_cam_rig[:3, :3].tolist(),
                "t_cam_rig_mm": (c.T_cam_rig[:3, 3] * 1e3).tolist(),
            }
            if c.optics is not None:
                o = c.optics
                d["optics"] = {
                    "focal_length_mm": o.focal_length_m * 1e3,
                    "pixel_size_um": o.pixel_size_m * 1e6,
                    "f_number": o.f_number,
                    "focus_distance_mm": o.focus_distance_m * 1e3,
                }
            cams.append(d)
        return {"format": FORMAT, "version": 1, "name": self.name, "cameras": cams}

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<dict>") -> "CameraRig":
        """Build a rig from the file-format dict; errors name ``source`` and the offending key."""

        def fail(msg):
            raise FileFormatError(f"{source}: {msg}")

        if not isinstance(data, dict):
            fail("expected a table/object at the top level")
        if data.get("format", FORMAT) != FORMAT:
            fail(f"format is {data.get('format')!r}, expected {FORMAT!r}")
        if data.get("version", 1) != 1:
            fail(f"unsupported version {data.get('version')!r} (this finepose reads version 1)")
        raw = data.get("cameras")
        if not isinstance(raw, list) or not raw:
            fail("needs a non-empty list 'cameras' ([[cameras]] tables in TOML)")
        cams = []
        for n, c in enumerate(raw):
            where = f"cameras[{n}]"
            if not isinstance(c, dict):
                fail(f"{where}: expected a table")
            for key in ("name", "width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "R_cam_rig", "t_cam_rig_mm"):
                if key not in c:
                    fail(f"{where}: missing key {key!r}")
            try:
                intr = Intrinsics(
                    fx=float(c["fx_px"]),
                    fy=float(c["fy_px"]),
                    cx=float(c["cx_px"]),
                    cy=float(c["cy_px"]),
                    width=int(c["width_px"]),
                    height=int(c["height_px"]),
                    skew=float(c.get("skew_px", 0.0)),
                    dist=tuple(float(v) for v in c.get("distortion", ())),
                )
                R = np.asarray(c["R_cam_rig"], dtype=np.float64)
                t = np.asarray(c["t_cam_rig_mm"], dtype=np.float64) * 1e-3
                if R.shape != (3, 3) or t.shape != (3,):
                    fail(f"{where}: R_cam_rig must be 3×3 and t_cam_rig_mm 3 numbers, got {R.shape} and {t.shape}")
                R = as_rotation(R, f"{where}.R_cam_rig", tol=1e-9)
                optics = None
                if "optics" in c:
                    o = c["optics"]
                    optics = Optics(
                        focal_length_m=float(o["focal_length_mm"]) * 1e-3,
                        pixel_size_m=float(o["pixel_size_um"]) * 1e-6,
                        f_number=float(o["f_number"]),
                        focus_distance_m=float(o["focus_distance_mm"]) * 1e-3,
                    )
                cams.append(Camera(str(c["name"]), intr, transform_from(R, t), optics))
            except FileFormatError:
                raise
            except KeyError as exc:
                fail(f"{where}: missing key {exc.args[0]!r}")
            except (TypeError, ValueError) as exc:
                fail(f"{where}: {exc}")
        try:
            return cls(cams, name=str(data.get("name", "rig")))
        except InputError as exc:
            fail(str(exc))

    def save(self, path) -> Path:
        """Write the rig to ``path``; ``.toml`` or ``.json`` by suffix."""
        path = Path(path)
        d = self.to_dict()
        if path.suffix.lower() == ".toml":
            import tomli_w

            path.write_text(tomli_w.dumps(d))
        elif path.suffix.lower() == ".json":
            path.write_text(json.dumps(d, indent=2) + "\n")
        else:
            raise InputError(f"rig file {path}: unknown suffix {path.suffix!r}. Choose from: '.toml', '.json'")
        return path

    @classmethod
    def load(cls, path) -> "CameraRig":
        """Read a rig file (``.toml`` or ``.json``) or a preset name (``preset:seed000-pair``)."""
        s = str(path)
        if s.startswith("preset:"):
            return cls.preset(s[len("preset:") :])
        path = Path(path)
        if not path.exists():
            raise FileFormatError(f"rig file {path}: does not exist")
        text = path.read_text()
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(text)
            else:
                data = tomllib.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            raise FileFormatError(f"rig file {path}: not valid {path.suffix[1:].upper()}: {exc}") from None
        return cls.from_dict(data, source=f"rig file {path}")

    @classmethod
    def preset(cls, name: str) -> "CameraRig":
        """A preset rig by name (see ``PRESETS``)."""
        if name not in PRESETS:
            raise InputError(f"Unknown rig preset {name!r}. Choose from: " + ", ".join(repr(p) for p in PRESETS))
        return PRESETS[name]()


# --------------------------------------------------------------------------- presets
# Seed 000, section 2.2.1 and section 3: DMK 33GX183 (5472 × 3648 px, 2.4 µm pixels),
# Fujinon CF50ZA-1S (f = 50 mm), sample 1 m from the baseline, baseline 1.3 m.
SEED000_WIDTH, SEED000_HEIGHT = 5472, 3648
SEED000_PIXEL_M = 2.4e-6
SEED000_FOCAL_M = 0.050
SEED000_DISTANCE_M = 1.0  # sample to baseline (seed 000, section 3)
SEED000_BASELINE_M = 1.3
# Assumed (not given in seed 000): aperture and a mild barrel distortion typical of a
# 50 mm machine-vision lens (about 0.1 % at the image corner). See docs/tracking.md.
DEFAULT_F_NUMBER = 5.6
DEFAULT_DISTORTION = (-0.05, 0.1, 0.0, 0.0, 0.0)


def _seed000_camera(name: str, T_cam_rig, distance: float) -> Camera:
    intr = Intrinsics.from_sensor(
        focal_length_m=SEED000_FOCAL_M,
        pixel_size_m=SEED000_PIXEL_M,
        width=SEED000_WIDTH,
        height=SEED000_HEIGHT,
        dist=DEFAULT_DISTORTION,
    )
    optics = Optics(SEED000_FOCAL_M, SEED000_PIXEL_M, DEFAULT_F_NUMBER, distance)
    return Camera(name, intr, T_cam_rig, optics)


def _pair(direction, baseline_dir, up, names, *, distance, baseline) -> list[Camera]:
    d = np.asarray(direction, dtype=np.float64)
    b = np.asarray(baseline_dir, dtype=np.float64)
    cams = []
    for name, sgn in zip(names, (-1.0, 1.0)):
        c = distance * d + sgn * 0.5 * baseline * b
        cams.append(_seed000_camera(name, look_at(c, np.zeros(3), up), float(np.linalg.norm(c))))
    return cams


def two_camera_rig(*, distance: float = SEED000_DISTANCE_M, baseline: float = SEED000_BASELINE_M) -> CameraRig:
    """Seed 000's stereo pair.

    The rig frame has its origin at the workspace centre (where both cameras
    point), x along the baseline (cam0 -> cam1), z from the workspace towards
    the baseline midpoint, which is ``distance`` metres away; y = z × x.
    """
    cams = _pair((0, 0, 1), (1, 0, 0), (0, 1, 0), ("cam0", "cam1"), distance=distance, baseline=baseline)
    return CameraRig(cams, name="seed000-pair")


def six_camera_rig(*, distance: float = SEED000_DISTANCE_M, baseline: float = SEED000_BASELINE_M) -> CameraRig:
    """The planned STRESS-SPEC rig (seed 000, Fig. 3): a seed-000 pair on each of +z, +x and +y.

    Each pair's baseline midpoint is ``distance`` from the workspace centre (the
    rig origin); baselines run along x, y and z respectively.
    """
    cams = (
        _pair((0, 0, 1), (1, 0, 0), (0, 1, 0), ("z0", "z1"), distance=distance, baseline=baseline)
        + _pair((1, 0, 0), (0, 1, 0), (0, 0, 1), ("x0", "x1"), distance=distance, baseline=baseline)
        + _pair((0, 1, 0), (0, 0, 1), (1, 0, 0), ("y0", "y1"), distance=distance, baseline=baseline)
    )
    return CameraRig(cams, name="six-camera")


PRESETS = {"seed000-pair": two_camera_rig, "six-camera": six_camera_rig}
