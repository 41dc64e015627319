"""Camera calibration from ChArUco board images: intrinsics per camera, and a whole rig in one bundle adjustment.

* :class:`CharucoBoardSpec` describes a board (TOML file, millimetres) and builds
  OpenCV's ``cv2.aruco.CharucoBoard``; :func:`finepose.markers.render_board` renders it through a
  true camera with the image model of :mod:`finepose.markers.render` (lens
  distortion, defocus and diffraction PSF, EMVA 1288 noise).
* :func:`detect_board` finds the chessboard corners (OpenCV ``CharucoDetector``).
* :func:`calibrate_intrinsics` runs ``cv2.calibrateCameraExtended`` (Zhang 2000;
  Levenberg-Marquardt on the reprojection error) and returns the intrinsics, the
  per-parameter standard deviations and per-view RMS errors.
* :func:`calibrate_rig` solves one bundle adjustment over every board view of
  every camera (``scipy.optimize.least_squares``): the intrinsics of all cameras
  (fx, fy, cx, cy, k1, k2, p1, p2, k3), each camera's ``T_cam_rig`` (the rig
  frame is the reference camera's frame) and each board pose ``T_rig_board``.
  Its covariance is ``σ̂² (JᵀJ)⁻¹`` at the solution with ``σ̂² = 2 cost / (m - n)``.

Board file (TOML)::

    format = "finepose-board"
    version = 1
    type = "charuco"
    squares_x = 12            # squares along the board's x (image columns of the printed board)
    squares_y = 9
    square_mm = 15.0
    marker_mm = 11.0
    dictionary = "DICT_5X5_100"
    legacy_pattern = false    # OpenCV < 4.6 layout
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import CalibrationError, FileFormatError, InputError, ShapeError
from ..geometry import (
    chordal_mean,
    invert,
    matrix_from_rotvec,
    skew,
    transform_from,
)
from ..validate import bounded_int, check_keys, check_length_scale, number, parse_toml, read_text, short
from .model import Intrinsics, project
from .rig import Camera, CameraRig

__all__ = [
    "BOARD_FORMAT",
    "BoardView",
    "CharucoBoardSpec",
    "IntrinsicCalibration",
    "MARKER_REFINE_INTRINSICS",
    "MarkerRigRefinement",
    "MarkerView",
    "RigCalibration",
    "calibrate_intrinsics",
    "calibrate_rig",
    "detect_board",
    "refine_rig_with_markers",
]

BOARD_FORMAT = "finepose-board"


class CalibrationWarning(UserWarning):
    """Calibration input that was repaired (duplicate views merged), not refused."""

MAX_SQUARES = 100  # per side; OpenCV's largest dictionaries hold 1000 markers
_BOARD_KEYS = ("format", "version", "type", "squares_x", "squares_y", "square_mm", "marker_mm", "dictionary",
               "legacy_pattern")
_MODEL = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


# --------------------------------------------------------------------------- board
@dataclass(frozen=True)
class CharucoBoardSpec:
    """A ChArUco calibration board.

    Attributes
    ----------
    squares_x, squares_y : int
        Chessboard squares along the board's x and y.
    square_length_m, marker_length_m : float
        Square side and ArUco marker side, metres.
    dictionary : str
        OpenCV predefined dictionary name, e.g. ``"DICT_5X5_100"``.
    legacy_pattern : bool
        OpenCV's pre-4.6 layout (for even ``squares_y``).

    The board frame has its origin at the outer corner of the top-left square,
    x along the rows, y down the columns, z into the board (OpenCV's convention).
    """

    squares_x: int = 12
    squares_y: int = 9
    square_length_m: float = 0.015
    marker_length_m: float = 0.011
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    def __post_init__(self):
        if self.squares_x < 3 or self.squares_y < 3:
            raise InputError(f"board: needs at least 3×3 squares, got {self.squares_x}×{self.squares_y}")
        if not (0 < self.marker_length_m < self.square_length_m):
            raise InputError("board: the marker must be smaller than the square (0 < marker_mm < square_mm)")
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            names = [n for n in dir(cv2.aruco) if n.startswith("DICT_")]
            raise InputError(f"Unknown ArUco dictionary {self.dictionary!r}. Choose from: " + ", ".join(names))
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        n_markers = (self.squares_x * self.squares_y) // 2
        if n_markers > size:
            raise InputError(f"board: a {self.squares_x}×{self.squares_y} board needs {n_markers} ArUco markers, "
                             f"but {self.dictionary} has only {size}")

    def cv_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length_m, self.marker_length_m, d)
        b.setLegacyPattern(bool(self.legacy_pattern))
        return b

    @property
    def corners_board(self) -> np.ndarray:
        """(N, 3) chessboard inner corners in the board frame, metres (index = ChArUco corner id)."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_length_m, self.squares_y * self.square_length_m)

    @classmethod
    def from_dict(cls, data: dict, *, source: str = "<dict>") -> "CharucoBoardSpec":
        def fail(msg):
            raise FileFormatError(f"{source}: {msg}")

        if not isinstance(data, dict) or data.get("format") != BOARD_FORMAT:
            fail(f'not a board file (expected format = "{BOARD_FORMAT}")')
        check_keys(data, _BOARD_KEYS, source)
        if data.get("version", 1) != 1 or isinstance(data.get("version", 1), bool):
            fail(f"unsupported version {short(data.get('version'))} (this finepose reads version 1)")
        if data.get("type", "charuco") != "charuco":
            fail(f"unsupported board type {short(data.get('type'))}. Choose from: 'charuco'")
        for key in ("squares_x", "squares_y", "square_mm", "marker_mm"):
            if key not in data:
                fail(f"missing key {key!r}")
        sx = bounded_int(data["squares_x"], "squares_x", 3, MAX_SQUARES, source)
        sy = bounded_int(data["squares_y"], "squares_y", 3, MAX_SQUARES, source)
        square = number(data["square_mm"], "square_mm", source, lo=0, lo_open=True, hi=1e4) * 1e-3
        marker = number(data["marker_mm"], "marker_mm", source, lo=0, lo_open=True, hi=1e4) * 1e-3
        # Unit plausibility: printed squares are 1 mm to 1 m (a board file in metres has 0.015 mm squares).
        check_length_scale(square, "square_mm", 1e-3, 1.0, source)
        dictionary = data.get("dictionary", "DICT_5X5_100")
        if not isinstance(dictionary, str):
            fail(f"dictionary must be a string, got {short(dictionary)}")
        legacy = data.get("legacy_pattern", False)
        if not isinstance(legacy, bool):
            fail(f"legacy_pattern must be true or false, got {short(legacy)}")
        try:
            spec = cls(squares_x=sx, squares_y=sy, square_length_m=square, marker_length_m=marker,
                       dictionary=dictionary, legacy_pattern=legacy)
            spec.cv_board()
        except InputError as exc:
            fail(str(exc))
        except (cv2.error, SystemError) as exc:  # OpenCV refuses the board: say so in one line
            fail(f"OpenCV cannot build this board ({str(exc).strip().splitlines()[-1][:120]})")
        return spec

    @classmethod
    def load(cls, path) -> "CharucoBoardSpec":
        path = Path(path)
        where = f"board file {path}"
        return cls.from_dict(parse_toml(read_text(path, "board file"), where), source=where)


@dataclass(frozen=True)
class BoardView:
    """ChArUco corners found in one image: ``ids`` (n,) int and ``uv`` (n, 2) float px."""

    ids: np.ndarray
    uv: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def _to8(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ShapeError(f"image: expected a (H, W) grey-scale array, got shape {img.shape}")
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        top = max(int(img.max()), 1)
        shift = max(0, int(np.ceil(np.log2(top + 1))) - 8)
        return (img >> shift).astype(np.uint8)
    if np.issubdtype(img.dtype, np.floating):
        m = float(np.nanmax(img)) or 1.0
        return np.clip(img / m * 255.0, 0, 255).astype(np.uint8)
    raise InputError(f"image: unsupported pixel type {img.dtype}")


def detect_board(image, board: CharucoBoardSpec, *, refine: bool = True) -> BoardView:
    """ChArUco corners of ``board`` in a grey-scale image (OpenCV ``CharucoDetector``).

    With ``refine`` the corners are re-refined with ``cv2.cornerSubPix`` on the
    full-depth image (float32), not the 8-bit copy the ArUco search needs.
    """
    img8 = _to8(image)
    det = cv2.aruco.CharucoDetector(board.cv_board())
    cc, ci, _, _ = det.detectBoard(img8)
    if ci is None or len(ci) == 0:
        return BoardView(np.zeros(0, int), np.zeros((0, 2)))
    uv = cc.reshape(-1, 2).astype(np.float32)
    if refine and len(uv):
        f = np.asarray(image, dtype=np.float32)
        if f.ndim == 2:
            # Search window: a quarter of the smallest corner spacing, at least 2 px.
            crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
            # Half-window inside the white margin between a square's edge and its ArUco marker.
            d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9 if len(uv) > 1 else np.array([[40.0]])
            margin = 0.5 * (board.square_length_m - board.marker_length_m) / board.square_length_m
            win = int(np.clip(0.8 * margin * np.min(d), 2, 15))
            uv = cv2.cornerSubPix(f, uv.reshape(-1, 1, 2), (win, win), (-1, -1), crit).reshape(-1, 2)
    return BoardView(ci.reshape(-1).astype(int), uv.astype(np.float64))


# --------------------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class IntrinsicCalibration:
    """Result of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    intrinsics : Intrinsics
    std : dict
        One-sigma standard deviation of each estimated parameter (``fx, fy, cx, cy`` px; ``k1 ... k3``).
    rms_px : float
        Overall reprojection RMS (OpenCV's definition, per point), px.
    per_view_rms_px : (V,) float
    T_cam_board : (V, 4, 4) float
        Board pose of every view, metres.
    n_points : (V,) int
    views : tuple of BoardView
    """

    intrinsics: Intrinsics
    std: dict
    rms_px: float
    per_view_rms_px: np.ndarray
    T_cam_board: np.ndarray
    n_points: np.ndarray
    views: tuple
    used: tuple = ()  # indices (into the input) of the views used, in order
    duplicates: tuple = ()  # (dropped, kept) input indices of near-duplicate views merged into one


# A board pose photographed twice gives the same corners to the detector's noise (~0.05 px);
# any real new pose moves them by pixels. Views closer than this are the same view.
DUPLICATE_VIEW_PX = 0.5


def same_view(a: BoardView, b: BoardView, *, tol_px: float = DUPLICATE_VIEW_PX) -> bool:
    """True when two views show the board in the same place: at least 90 % of the corners of
    the smaller view are in both and none of those moved by more than ``tol_px``."""
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) == 0 or len(common) < 0.9 * min(len(a), len(b)):
        return False
    return float(np.max(np.linalg.norm(a.uv[ia] - b.uv[ib], axis=1))) <= tol_px


def duplicate_views(views, *, tol_px: float = DUPLICATE_VIEW_PX) -> list[tuple[int, int]]:
    """``(later, earlier)`` index pairs of near-duplicate views (see :func:`same_view`); each
    later view is paired with the first earlier view it repeats. None entries are skipped."""
    out, kept = [], []
    for i, v in enumerate(views):
        if v is None or len(v) == 0:
            continue
        first = next((k for k in kept if same_view(v, views[k], tol_px=tol_px)), None)
        if first is None:
            kept.append(i)
        else:
            out.append((i, first))
    return out


def _views_from(images_or_views, board, image_size=None):
    views = []
    for n, x in enumerate(images_or_views):
        if isinstance(x, BoardView):
            views.append(x)
            continue
        shape = np.shape(x)
        if image_size is not None and len(shape) >= 2 and (shape[1], shape[0]) != tuple(int(v) for v in image_size):
            raise CalibrationError(f"image {n} is {shape[1]}x{shape[0]} px but image_size is "
                                   f"{int(image_size[0])}x{int(image_size[1])}; one camera has one image size")
        views.append(detect_board(x, board))
    return views


def calibrate_intrinsics(images_or_views, board: CharucoBoardSpec, image_size, *, min_corners: int = 8,
                         fix_k3: bool = True) -> IntrinsicCalibration:
    """Calibrate one camera from ChArUco views (``cv2.calibrateCameraExtended``, model k1 k2 p1 p2 k3).

    Parameters
    ----------
    images_or_views : sequence of (H, W) arrays or BoardView
    board : CharucoBoardSpec
    image_size : (width, height)
    min_corners : int
        Views with fewer corners are skipped.
    fix_k3 : bool
        Keep k3 = 0 and estimate k1, k2, p1, p2 (default: with the narrow field of
        a 50 mm lens on a 1" sensor, r⁶ reaches only ~1.5e-5 and k3 is not
        identifiable; OpenCV then also reports a meaningless σ for it).

    Raises
    ------
    CalibrationError
        Fewer than 3 usable views.
    """
    all_views = _views_from(images_or_views, board, image_size)
    dups = duplicate_views([v if len(v) >= min_corners else None for v in all_views])
    if dups:
        warnings.warn(
            f"calibrate_intrinsics: {len(dups)} view(s) repeat an earlier view (same corners within "
            f"{DUPLICATE_VIEW_PX} px): " + ", ".join(f"{i} = {k}" for i, k in dups)
            + "; each is used once (repeating a view only makes the σ look smaller)", CalibrationWarning, stacklevel=2)
    dropped = {i for i, _ in dups}
    used = [i for i, v in enumerate(all_views) if len(v) >= min_corners and i not in dropped]
    views = [all_views[i] for i in used]
    if len(views) < 3:
        raise CalibrationError(f"calibrate_intrinsics: need at least 3 views with >= {min_corners} corners, got {len(views)}")
    obj_all = board.corners_board.astype(np.float32)
    obj = [obj_all[v.ids] for v in views]
    img = [v.uv.astype(np.float32).reshape(-1, 1, 2) for v in views]
    W, H = int(image_size[0]), int(image_size[1])
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs, std_i, _std_e, per_view = cv2.calibrateCameraExtended(
        obj, img, (W, H), None, None, flags=flags, criteria=crit
    )
    d = np.asarray(dist).ravel()[:5]
    intr = Intrinsics(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], width=W, height=H, dist=tuple(d))
    s = np.asarray(std_i).ravel()
    std = {"fx": s[0], "fy": s[1], "cx": s[2], "cy": s[3], "k1": s[4], "k2": s[5], "p1": s[6], "p2": s[7]}
    if not fix_k3:
        std["k3"] = s[8]
    Ts = np.stack([transform_from(matrix_from_rotvec(np.ravel(r)), np.ravel(t)) for r, t in zip(rvecs, tvecs)])
    return IntrinsicCalibration(intr, {k: float(v) for k, v in std.items()}, float(rms), np.asarray(per_view).ravel(),
                                Ts, np.array([len(v) for v in views]), tuple(views), tuple(used), tuple(dups))


# --------------------------------------------------------------------------- rig bundle adjustment
@dataclass(frozen=True)
class RigCalibration:
    """Result of :func:`calibrate_rig`.

    Attributes
    ----------
    rig : CameraRig
        Estimated cameras; the rig frame is the reference camera's frame.
    T_cam_rig_cov : (C, 6, 6) float
        Covariance of each ``T_cam_rig`` as ``(δθ, δt)``: ``R = exp([δθ]) R̂``,
        ``t = t̂ + δt`` (rad, m); zero for the reference camera.
    intrinsics_std : (C, 9) float
        σ of ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` per camera (0 for a fixed k3).
    centre_cov : (C, 3, 3) float
        Covariance of each camera centre in the rig frame, m².
    T_rig_board : (V, 4, 4) float
        Board poses of the views, metres.
    rms_px : float
        Reprojection RMS per coordinate, px.
    per_camera_rms_px : (C,) float
    n_observations : (C,) int
        Corners used per camera.
    sigma0 : float
        A-posteriori σ of a corner coordinate, px (``sqrt(2 cost / (m - n))``).
    camera_covariance : (23 C, 23 C) float or None
        Full covariance of every camera's parameters with all correlations, in the layout of
        :mod:`finepose.camera.uncertainty` (17 intrinsics, camera-side orientation, centre);
        ``RigCovariance.from_rig_calibration`` wraps it for the tracker.
    """

    rig: CameraRig
    T_cam_rig_cov: np.ndarray
    intrinsics_std: np.ndarray
    centre_cov: np.ndarray
    T_rig_board: np.ndarray
    rms_px: float
    per_camera_rms_px: np.ndarray
    n_observations: np.ndarray
    sigma0: float
    camera_covariance: np.ndarray | None = None


def _intr_from(p, W, H):
    d = tuple(p[4:9]) + (0.0,) * (9 - len(p))
    return Intrinsics(fx=p[0], fy=p[1], cx=p[2], cy=p[3], width=W, height=H, dist=d)


def calibrate_rig(observations, image_sizes, board: CharucoBoardSpec, *, camera_names=None, reference: int = 0,
                  initial=None, optics=None, min_corners: int = 8, fix_k3: bool = True) -> RigCalibration:
    """Calibrate intrinsics and extrinsics of a camera rig in one bundle adjustment.

    Parameters
    ----------
    observations : sequence (C) of sequence (V) of BoardView or None
        ``observations[c][v]`` is camera ``c``'s view of board pose ``v`` (None or
        too few corners: not seen). The same ``v`` means the same board pose in
        every camera (images taken at the same time).
    image_sizes : sequence (C) of (width, height)
    board : CharucoBoardSpec
    camera_names : sequence of str, optional
    reference : int
        Camera whose frame is the rig frame.
    initial : sequence (C) of IntrinsicCalibration, optional
        Per-camera starting values (computed from the same views when absent).
    optics : sequence (C) of Optics or None, optional
        Copied into the returned cameras.
    fix_k3 : bool
        Keep k3 = 0 (see :func:`calibrate_intrinsics`).

    Returns
    -------
    RigCalibration

    Raises
    ------
    CalibrationError
        A camera shares no view with the others, or a camera has too few views.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    C = len(observations)
    if C < 1 or len(image_sizes) != C:
        raise ShapeError(f"observations and image_sizes: expected one entry per camera, got {C} and {len(image_sizes)}")
    V = max(len(o) for o in observations)
    names = list(camera_names) if camera_names is not None else [f"cam{i}" for i in range(C)]
    if not 0 <= reference < C:
        raise InputError(f"reference: expected a camera index in [0, {C}), got {reference}")
    obs = [[(o[v] if v < len(o) and o[v] is not None and len(o[v]) >= min_corners else None) for v in range(V)] for o in observations]
    # A board pose repeated (the same images twice): a view v that every camera seeing it sees
    # exactly as in an earlier view u (same_view) adds nothing but false confidence; drop it.
    dropped = []
    for v in range(V):
        seen = [c for c in range(C) if obs[c][v] is not None]
        if not seen:
            continue
        for u in range(v):
            if [c for c in range(C) if obs[c][u] is not None] == seen and all(same_view(obs[c][v], obs[c][u])
                                                                              for c in seen):
                dropped.append((v, u))
                for c in seen:
                    obs[c][v] = None
                break
    if dropped:
        warnings.warn(f"calibrate_rig: {len(dropped)} board pose(s) repeat an earlier one in every camera: "
                      + ", ".join(f"{v} = {u}" for v, u in dropped) + "; each is used once", CalibrationWarning,
                      stacklevel=2)
    init = list(initial) if initial is not None else [None] * C
    for c in range(C):
        if init[c] is None:
            vs = [x for x in obs[c] if x is not None]
            init[c] = calibrate_intrinsics(vs, board, image_sizes[c], min_corners=min_corners, fix_k3=fix_k3)
    # Per-camera board poses from PnP with the initial intrinsics.
    T_cb = [[None] * V for _ in range(C)]
    obj_all = board.corners_board
    for c in range(C):
        k = init[c].intrinsics
        for v in range(V):
            if obs[c][v] is None:
                continue
            ok, rv, tv = cv2.solvePnP(obj_all[obs[c][v].ids], obs[c][v].uv, k.K, k.dist_coeffs[:5])
            if ok:
                T_cb[c][v] = transform_from(matrix_from_rotvec(rv.ravel()), tv.ravel())
    # Camera poses relative to the reference by breadth-first search over shared views.
    T_cr = [None] * C
    T_cr[reference] = np.eye(4)
    changed = True
    while changed:
        changed = False
        for c in range(C):
            if T_cr[c] is not None:
                continue
            cands = []
            for d in range(C):
                if T_cr[d] is None:
                    continue
                for v in range(V):
                    if T_cb[c][v] is not None and T_cb[d][v] is not None:
                        # T_c_rig = T_c_board T_board_d T_d_rig
                        cands.append(T_cb[c][v] @ invert(T_cb[d][v]) @ T_cr[d])
            if cands:
                Rs = np.stack([t[:3, :3] for t in cands])
                ts = np.stack([t[:3, 3] for t in cands])
                T_cr[c] = transform_from(chordal_mean(Rs), np.median(ts, axis=0))
                changed = True
    missing = [names[c] for c in range(C) if T_cr[c] is None]
    if missing:
        raise CalibrationError(f"calibrate_rig: camera(s) {missing} share no board view with the reference camera {names[reference]!r}")
    T_rb = [None] * V
    for v in range(V):
        for c in range(C):
            if T_cb[c][v] is not None:
                T_rb[v] = invert(T_cr[c]) @ T_cb[c][v]
                break
    used_views = [v for v in range(V) if T_rb[v] is not None]
    vidx = {v: i for i, v in enumerate(used_views)}
    others = [c for c in range(C) if c != reference]
    # Parameter layout: [intrinsics q C][camera deltas 6 (C-1)][board deltas 6 Vu], q = 8 (k3 fixed) or 9
    q = 8 if fix_k3 else 9
    ni, no, nv = q * C, 6 * len(others), 6 * len(used_views)
    cpos = {c: ni + 6 * i for i, c in enumerate(others)}
    p0 = np.zeros(ni + no + nv)
    for c in range(C):
        k = init[c].intrinsics
        p0[q * c : q * c + q] = [k.fx, k.fy, k.cx, k.cy, *k.dist[:q - 4]]
    rows = []  # (camera, view, ids, uv)
    for c in range(C):
        for v in used_views:
            if obs[c][v] is not None:
                rows.append((c, v, obs[c][v].ids, obs[c][v].uv))
    m = 2 * sum(len(r[2]) for r in rows)
    R0c = [T_cr[c][:3, :3] for c in range(C)]
    t0c = [T_cr[c][:3, 3] for c in range(C)]
    R0v = {v: T_rb[v][:3, :3] for v in used_views}
    t0v = {v: T_rb[v][:3, 3] for v in used_views}

    def poses(p):
        Rc, tc = list(R0c), list(t0c)
        for c in others:
            d = p[cpos[c] : cpos[c] + 6]
            Rc[c] = matrix_from_rotvec(d[:3]) @ R0c[c]
            tc[c] = t0c[c] + d[3:]
        Rv, tv = {}, {}
        for v in used_views:
            o = ni + no + 6 * vidx[v]
            d = p[o : o + 6]
            Rv[v] = matrix_from_rotvec(d[:3]) @ R0v[v]
            tv[v] = t0v[v] + d[3:]
        return Rc, tc, Rv, tv

    W_H = [(int(s[0]), int(s[1])) for s in image_sizes]

    def resid(p):
        Rc, tc, Rv, tv = poses(p)
        intrs = [_intr_from(p[q * c : q * c + q], *W_H[c]) for c in range(C)]
        out = []
        for c, v, ids, uv in rows:
            X = obj_all[ids] @ Rv[v].T + tv[v]
            Pc = X @ Rc[c].T + tc[c]
            if np.any(Pc[:, 2] <= 0):
                out.append(np.full(2 * len(ids), 1e3))
                continue
            out.append((project(intrs[c], Pc) - uv).ravel())
        return np.concatenate(out)

    S = lil_matrix((m, p0.size), dtype=int)
    r0 = 0
    for c, v, ids, uv in rows:
        r1 = r0 + 2 * len(ids)
        S[r0:r1, q * c : q * c + q] = 1
        if c in cpos:
            S[r0:r1, cpos[c] : cpos[c] + 6] = 1
        o = ni + no + 6 * vidx[v]
        S[r0:r1, o : o + 6] = 1
        r0 = r1
    sol = least_squares(resid, p0, jac=_sparse_jac(resid, S), method="trf", tr_solver="exact", x_scale="jac",
                        xtol=1e-10, ftol=1e-10, gtol=1e-10,
                        max_nfev=500, verbose=int(__import__("os").environ.get("BA_VERBOSE", "0")))
    if sol.status <= 0:
        raise CalibrationError(f"calibrate_rig: the bundle adjustment did not converge ({sol.message})")
    r = sol.fun
    dof = m - p0.size
    if dof <= 0:
        raise CalibrationError(f"calibrate_rig: {m} residuals do not determine {p0.size} parameters")
    sigma0 = float(np.sqrt(r @ r / dof))
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
    try:
        cov = np.linalg.inv(J.T @ J) * sigma0**2
    except np.linalg.LinAlgError:
        raise CalibrationError("calibrate_rig: singular normal matrix (the views do not determine every parameter)") from None
    Rc, tc, Rv, tv = poses(sol.x)
    cams, covs, istd, ccov, per_cam, nobs = [], [], [], [], [], []
    r0 = 0
    res_by_cam = [[] for _ in range(C)]
    for c, v, ids, uv in rows:
        res_by_cam[c].append(r[r0 : r0 + 2 * len(ids)])
        r0 += 2 * len(ids)
    for c in range(C):
        k = _intr_from(sol.x[q * c : q * c + q], *W_H[c])
        T = transform_from(Rc[c], tc[c])
        o = optics[c] if optics is not None else None
        cams.append(Camera(names[c], k, T, o))
        sd = np.zeros(9)
        sd[:q] = np.sqrt(np.diag(cov)[q * c : q * c + q])
        istd.append(sd)
        if c in cpos:
            Sc = cov[cpos[c] : cpos[c] + 6, cpos[c] : cpos[c] + 6]
            # centre = -Rᵀ t = -R̂ᵀ exp(-[δθ]) (t̂ + δt) ≈ centrê - R̂ᵀ [t̂]× δθ - R̂ᵀ δt
            Jc = np.hstack([-Rc[c].T @ skew(tc[c]), -Rc[c].T])
            ccov.append(Jc @ Sc @ Jc.T)
        else:
            Sc = np.zeros((6, 6))
            ccov.append(np.zeros((3, 3)))
        covs.append(Sc)
        rr = np.concatenate(res_by_cam[c]) if res_by_cam[c] else np.zeros(0)
        per_cam.append(float(np.sqrt(np.mean(rr**2))) if rr.size else float("nan"))
        nobs.append(rr.size // 2)
    T_rb_out = np.stack([transform_from(Rv[v], tv[v]) for v in used_views])
    from .uncertainty import _bundle_to_camera_params

    rig_out = CameraRig(cams, name="calibrated")
    cam_cov = _bundle_to_camera_params(rig_out, q, reference, cov[: ni + no, : ni + no])
    return RigCalibration(rig_out, np.stack(covs), np.stack(istd), np.stack(ccov), T_rb_out,
                          float(np.sqrt(np.mean(r**2))), np.array(per_cam), np.array(nobs), sigma0, cam_cov)


def _sparse_jac(fun, S):
    """Forward-difference Jacobian (dense array) using a 0/1 sparsity pattern to group columns (Curtis-Powell-Reid)."""
    S = S.tocsc()
    n = S.shape[1]
    # Greedy column grouping: columns whose row sets do not overlap share one evaluation.
    groups, rows_of = [], [set(S.indices[S.indptr[j]:S.indptr[j + 1]]) for j in range(n)]
    used = []
    for j in range(n):
        for g, occ in zip(groups, used):
            if not (rows_of[j] & occ):
                g.append(j)
                occ |= rows_of[j]
                break
        else:
            groups.append([j])
            used.append(set(rows_of[j]))

    rows_arr = [np.fromiter(sorted(r), dtype=int, count=len(r)) for r in rows_of]

    def jac(x, *args):
        f0 = fun(x)
        J = np.zeros((f0.size, n))
        for g in groups:
            h = 1e-6 * np.maximum(1.0, np.abs(x[g]))
            x1 = x.copy()
            x1[g] += h
            df = fun(x1) - f0
            for j, hj in zip(g, h):
                r = rows_arr[j]
                J[r, j] = df[r] / hj
        return J

    return jac


# --------------------------------------------------------------------------- rig refinement with the sample's markers
MARKER_REFINE_INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")
_INTRINSIC_INDEX = {"fx": 0, "fy": 1, "cx": 2, "cy": 3, "k1": 5, "k2": 6, "p1": 7, "p2": 8, "k3": 9}


@dataclass(frozen=True)
class MarkerView:
    """One pose of a rigid marker set seen by the rig (:func:`refine_rig_with_markers`).

    ``T_rig_sample`` (4, 4) is the starting pose (the tracker's measurement); ``cameras`` has one
    ``(marker_ids (k,) int, uv (k, 2) px, sigma_px (k,))`` per camera of the rig (k may be 0).
    Several frames of one pose may be stacked in one view (repeated ids are independent frames).
    """

    T_rig_sample: np.ndarray
    cameras: tuple


@dataclass(frozen=True)
class MarkerRigRefinement:
    """Result of :func:`refine_rig_with_markers`.

    ``rig`` the refined cameras (datum: the rigid transform that keeps the cameras closest to the
    starting rig, so the rig frame does not move); ``T_rig_sample`` (V, 4, 4) the views' poses in
    it; ``rms_px`` the weighted reprojection RMS before and after (per coordinate, in units of each
    detection's σ); ``n_observations`` the marker images used and ``n_rejected`` those rejected as
    gross outliers (``reject_chi2``); ``camera_covariance`` the refined
    cameras' covariance in the :mod:`finepose.camera.uncertainty` layout (23 per camera),
    ``(JᵀJ)⁻¹`` scaled by the a-posteriori variance factor ``sigma0²`` (at least 1); ``P_sample``
    the adjusted marker positions (sample frame; the scan when they were held) and
    ``points_covariance`` (3N, 3N) theirs (None when held); ``camera_points_covariance``
    (23 C, 3N) the cross-covariance of the cameras and the markers, estimated jointly (None when
    held). The camera blocks are in the bundle's datum (the ``reference`` camera's extrinsics held):
    :meth:`finepose.camera.uncertainty.RigCovariance.from_marker_refinement` moves them to the
    refined rig's frame.
    """

    rig: CameraRig
    T_rig_sample: np.ndarray
    rms_before: float
    rms_after: float
    n_observations: int
    n_views: int
    sigma0: float
    camera_covariance: np.ndarray
    free: tuple
    P_sample: np.ndarray | None = None
    points_covariance: np.ndarray | None = None
    camera_points_covariance: np.ndarray | None = None
    reference: int = 0
    n_rejected: int = 0


def _align_datum(rig_from: CameraRig, rig_to: CameraRig) -> np.ndarray:
    """``T`` (4, 4) with ``rig_to`` ≈ ``rig_from`` moved by ``T`` (rig frame change ``p_old = T p_new``):
    Kabsch on each camera's centre and on points along its lines of sight (its rays into the
    workspace) through five fixed pixels — the image centre and four points halfway to the
    borders — at ``rig_to``'s distance of the camera from the rig origin.

    The lines of sight, not the camera axes: a calibration fixes where a camera looks (the image
    of the workspace) far better than how that splits into the principal point and the
    orientation (a principal point 2 px off with the camera turned by 2 px / f, ~100 µrad, sees the
    same workspace; :func:`~finepose.camera.simulate.perturb_rig`'s boresight compensation). A
    datum on the axes turned the refined rig's measuring frame by that split of the starting
    calibration (docs/uncertainty.md, "What limited the rig's share in the cube test")."""
    from ..geometry import kabsch
    from .model import rays_from_pixels

    def pts(rig):
        out = []
        for cam, ref in zip(rig, rig_to):
            k = ref.intrinsics
            cx, cy, du, dv = 0.5 * (k.width - 1), 0.5 * (k.height - 1), 0.25 * k.width, 0.25 * k.height
            uv = np.array([[cx, cy], [cx - du, cy], [cx + du, cy], [cx, cy - dv], [cx, cy + dv]])
            depth = float(np.linalg.norm(ref.centre_rig))
            Ti = invert(cam.T_cam_rig)
            d = rays_from_pixels(cam.intrinsics, uv, tol_px=1e-9) * depth
            out.append(Ti[:3, 3])
            out.extend(d @ Ti[:3, :3].T + Ti[:3, 3])
        return np.array(out)

    return kabsch(pts(rig_from), pts(rig_to)).T


def refine_rig_with_markers(rig: CameraRig, views, P_sample, *, normals=None, diameters=None,
                            free=MARKER_REFINE_INTRINSICS, reference: int = 0, points_sigma_m: float | None = None,
                            min_views: int = 6, max_iter: int = 30,
                            reject_chi2: float | None = None) -> MarkerRigRefinement:
    """Refine a calibrated rig with the sample's own markers seen at many poses (a bundle adjustment).

    The sample's marker set is the calibration object. Over every view (:class:`MarkerView`: the
    detections the tracker labelled with reference markers) the reprojection error, weighted by
    each detection's σ, is minimised in the intrinsics named by ``free`` of every camera, every
    camera's ``T_cam_rig`` except the ``reference`` camera's and every view's ``T_rig_sample``;
    with ``points_sigma_m`` (the reference scan's σ per axis) the marker positions too, tied to
    their scan ``P_sample`` (N, 3) by that prior (a self-calibrating bundle: a scan 8 µm off is
    0.17 px at 1 m, more than a marker centre's noise), else they are held at the scan. With
    ``normals`` and ``diameters`` (sample frame, metres) the model point is the exact image-ellipse
    centre (the perspective bias of a circle's centre), as a detector without that correction
    reports it. Levenberg-Marquardt on the analytic Jacobian.

    The result's rig frame is moved back onto the starting rig's by the rigid transform that keeps
    the cameras closest to it (:func:`_align_datum`), so transforms calibrated in the old frame
    stay nearly valid.

    Gross outliers are rejected: after convergence every marker image whose weighted residual
    ``χ² = |r / σ|²`` (2 dof) exceeds ``reject_chi2`` is dropped and the bundle solved again, until
    none is left (at most 5 rounds). A mislabelled detection (a spurious blob taken for a marker in
    one frame of a view: 2.6 px, 110 σ, on seed 8 of the six-camera twin) otherwise stays in the fit
    and raises ``sigma0`` (1.39 there), which scales the whole posterior by ``sigma0²``. Default
    ``2 ln(100 n)`` for ``n`` marker images: the 2-dof χ² that a clean set of ``n`` exceeds with
    probability ~1 % (``P(χ²₂ > t) = e^{-t/2}``); ``inf`` keeps every image. ``n_rejected`` counts them.

    Raises :class:`CalibrationError` with fewer than ``min_views`` views or a singular problem;
    :class:`InputError` for an unknown ``free`` name or a ``reject_chi2`` that is not positive.
    """
    from .model import _to_pixels, distort, project_intrinsics_jacobian, project_jacobian
    from .simulate import ellipse_centres

    if not isinstance(rig, CameraRig):
        raise InputError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    bad = [f for f in free if f not in _INTRINSIC_INDEX]
    if bad:
        raise InputError(f"free: unknown intrinsic(s) {bad}; choose from {', '.join(_INTRINSIC_INDEX)}")
    P_scan = np.asarray(P_sample, dtype=np.float64)
    N = P_scan.shape[0]
    views = [v for v in views if sum(len(c[0]) for c in v.cameras) > 0]
    if len(views) < min_views:
        raise CalibrationError(f"refine_rig_with_markers: {len(views)} views with detections (need {min_views})")
    C = len(rig)
    if not 0 <= reference < C:
        raise InputError(f"reference: expected a camera index in [0, {C}), got {reference}")
    Nrm = None if normals is None else np.asarray(normals, float) / np.linalg.norm(normals, axis=1, keepdims=True)
    rad = None if diameters is None else 0.5 * np.asarray(diameters, float)
    fidx = [_INTRINSIC_INDEX[f] for f in free]
    q, V = len(fidx), len(views)
    others = [c for c in range(C) if c != reference]
    ni, no, nv = q * C, 6 * len(others), 6 * V
    npnt = 3 * N if points_sigma_m else 0
    n = ni + no + nv + npnt
    cpos = {c: ni + 6 * i for i, c in enumerate(others)}
    # observations, flattened per camera
    obs = []
    for c in range(C):
        vi, ids, uv, w = [], [], [], []
        for k, v in enumerate(views):
            if len(v.cameras) != C:
                raise ShapeError(f"views[{k}]: expected {C} cameras, got {len(v.cameras)}")
            i_, uv_, s_ = v.cameras[c]
            i_ = np.asarray(i_, dtype=int)
            vi.append(np.full(i_.size, k))
            ids.append(i_)
            uv.append(np.asarray(uv_, float).reshape(-1, 2))
            w.append(1.0 / np.asarray(s_, float).reshape(-1))
        obs.append((np.concatenate(vi), np.concatenate(ids), np.concatenate(uv), np.concatenate(w)))
    m = 2 * sum(o[0].size for o in obs)
    if reject_chi2 is None:
        reject_chi2 = 2.0 * np.log(100.0 * max(m // 2, 1))
    reject_chi2 = float(reject_chi2)
    if not reject_chi2 > 0:
        raise InputError(f"reject_chi2: expected a positive χ² threshold (or inf), got {reject_chi2}")
    intr = [cam.intrinsics for cam in rig]
    Rc = [cam.T_cam_rig[:3, :3].copy() for cam in rig]
    tc = [cam.T_cam_rig[:3, 3].copy() for cam in rig]
    Rv = np.stack([np.asarray(v.T_rig_sample, float)[:3, :3] for v in views])
    tv = np.stack([np.asarray(v.T_rig_sample, float)[:3, 3] for v in views])
    Pm = P_scan.copy()

    def evaluate(intr, Rc, tc, Rv, tv, Pm, with_jac):
        res, jac = [], []
        for c in range(C):
            vi, ids, uv, w = obs[c]
            if not vi.size:
                continue
            RP = np.einsum("kij,kj->ki", Rv[vi], Pm[ids])
            X = RP + tv[vi]
            RX = X @ Rc[c].T
            Pc = RX + tc[c]
            if np.any(Pc[:, 2] <= 0):
                raise CalibrationError("refine_rig_with_markers: a marker fell behind a camera")
            up, Jp = project_jacobian(intr[c], Pc)
            if Nrm is not None and rad is not None:
                R = np.einsum("ij,kjl->kil", Rc[c], Rv[vi])
                xe, _ = ellipse_centres(Pc, np.einsum("kij,kj->ki", R, Nrm[ids]), rad[ids])
                up = up + (_to_pixels(intr[c], distort(intr[c], xe)) - _to_pixels(intr[c], distort(intr[c], Pc[:, :2] / Pc[:, 2:3])))
            res.append(((up - uv) * w[:, None]).ravel())
            if not with_jac:
                continue
            J = np.zeros((vi.size, 2, n))
            J[:, :, q * c : q * c + q] = project_intrinsics_jacobian(intr[c], Pc)[:, :, fidx]
            if c in cpos:
                o = cpos[c]
                J[:, :, o : o + 3] = -Jp @ skew_batch(RX)
                J[:, :, o + 3 : o + 6] = Jp
            JR = Jp @ Rc[c]  # d uv / d X
            JRs = -JR @ skew_batch(RP)
            for k in range(V):
                sel = vi == k
                o = ni + no + 6 * k
                J[sel, :, o : o + 3] = JRs[sel]
                J[sel, :, o + 3 : o + 6] = JR[sel]
            if npnt:
                JP = JR @ Rv[vi]
                cols = ni + no + nv + 3 * ids[:, None] + np.arange(3)
                for a in range(3):
                    J[np.arange(vi.size), :, cols[:, a]] = JP[:, :, a]
            jac.append((J * w[:, None, None]).reshape(-1, n))
        if npnt:
            res.append(((Pm - P_scan) / points_sigma_m).ravel())
            if with_jac:
                Jp_ = np.zeros((3 * N, n))
                Jp_[:, ni + no + nv:] = np.eye(3 * N) / points_sigma_m
                jac.append(Jp_)
        r = np.concatenate(res)
        return r, (np.vstack(jac) if with_jac else None)

    def step(state, d):
        intr, Rc, tc, Rv, tv, Pm = state
        intr = [_intr_plus(intr[c], fidx, d[q * c : q * c + q]) for c in range(C)]
        Rc, tc = list(Rc), list(tc)
        for c in others:
            o = cpos[c]
            Rc[c] = matrix_from_rotvec(d[o : o + 3]) @ Rc[c]
            tc[c] = tc[c] + d[o + 3 : o + 6]
        dv = d[ni + no : ni + no + nv].reshape(V, 6)
        Rv = np.stack([matrix_from_rotvec(dv[k, :3]) @ Rv[k] for k in range(V)])
        tv = tv + dv[:, 3:]
        if npnt:
            Pm = Pm + d[ni + no + nv:].reshape(N, 3)
        return intr, Rc, tc, Rv, tv, Pm

    def solve(state):
        """Levenberg-Marquardt from ``state`` on the current observations: (state, r, J, cost)."""
        r, J = evaluate(*state, True)
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(int(max_iter)):
            H = J.T @ J
            g = J.T @ r
            dH = np.diag(H).copy()
            dH[dH <= 0] = 1.0
            improved = False
            for _ in range(10):
                try:
                    d = -np.linalg.solve(H + lam * np.diag(dH), g)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                cand = step(state, d)
                try:
                    r1, _ = evaluate(*cand, False)
                except CalibrationError:
                    lam *= 10.0
                    continue
                c1 = float(r1 @ r1)
                if c1 < cost:
                    state, lam, improved = cand, max(lam / 10.0, 1e-9), True
                    done = cost - c1 < 1e-7 * cost or c1 < 1e-12 * m
                    cost = c1
                    break
                lam *= 10.0
            if not improved:
                break
            r, J = evaluate(*state, True)
            if done:
                break
        return state, r, J, cost

    state = (intr, Rc, tc, Rv, tv, Pm)
    r0, _ = evaluate(*state, False)
    cost0, m0 = float(r0 @ r0), m
    n_rejected = 0
    for rnd in range(6):
        state, r, J, cost = solve(state)
        # each marker image's χ² (its two weighted residuals), camera by camera as ``r`` lists them
        chi2 = r[:m].reshape(-1, 2) ** 2
        chi2 = chi2.sum(axis=1)
        bad = chi2 > reject_chi2
        if not bad.any() or rnd == 5:
            break
        k0 = 0
        for c in range(C):
            sz = obs[c][0].size
            keep = ~bad[k0 : k0 + sz]
            obs[c] = tuple(a[keep] for a in obs[c])
            k0 += sz
        n_rejected += int(bad.sum())
        m = 2 * sum(o[0].size for o in obs)
    dof = m + npnt - n
    if dof <= 0:
        raise CalibrationError(f"refine_rig_with_markers: {m} residuals do not determine {n} parameters")
    sigma0 = float(np.sqrt(cost / dof))
    try:
        cov = np.linalg.inv(J.T @ J) * max(sigma0, 1.0) ** 2
    except np.linalg.LinAlgError:
        raise CalibrationError("refine_rig_with_markers: singular normal matrix (the views do not determine "
                               "every free parameter)") from None
    intr, Rc, tc, Rv, tv, Pm = state
    refined = CameraRig([Camera(rig[c].name, intr[c], transform_from(Rc[c], tc[c]), rig[c].optics) for c in range(C)],
                        name=rig.name)
    D = _align_datum(refined, rig)  # p_old = D p_new
    Di = invert(D)
    out_rig = CameraRig([Camera(cam.name, cam.intrinsics, cam.T_cam_rig @ Di, cam.optics) for cam in refined],
                        name=rig.name)
    T_views = np.stack([D @ transform_from(Rv[k], tv[k]) for k in range(V)])
    L = _marker_bundle_camera_map(out_rig, fidx, reference)
    cam_cov = L @ cov[: ni + no, : ni + no] @ L.T
    cross = L @ cov[: ni + no, ni + no + nv:] if npnt else None
    return MarkerRigRefinement(out_rig, T_views, float(np.sqrt(cost0 / (m0 + npnt))), float(np.sqrt(cost / (m + npnt))),
                               m // 2, V, sigma0, cam_cov, tuple(free), Pm, cov[ni + no + nv:, ni + no + nv:] if npnt else None,
                               cross, int(reference), n_rejected)


def skew_batch(v) -> np.ndarray:
    """(k, 3, 3) cross-product matrices of the rows of ``v`` (k, 3)."""
    v = np.asarray(v, float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def _intr_plus(intr: Intrinsics, fidx, d) -> Intrinsics:
    p = intr.params()
    p[fidx] = p[fidx] + d
    return intr.with_params(p)


def _marker_bundle_camera_map(rig: CameraRig, fidx, reference: int) -> np.ndarray:
    """``L`` (23 C, q C + 6 (C - 1)): the camera parameters of :func:`refine_rig_with_markers` to the
    23-parameter layout of :mod:`finepose.camera.uncertainty` (intrinsics at their
    ``INTRINSIC_NAMES`` index, then the camera-side orientation and the centre); a covariance maps
    as ``L Σ Lᵀ``, a cross-covariance with other parameters as ``L Σ_x``."""
    from .uncertainty import N_CAMERA_PARAMS

    C = len(rig)
    q = len(fidx)
    others = [c for c in range(C) if c != reference]
    L = np.zeros((N_CAMERA_PARAMS * C, q * C + 6 * len(others)))
    for c in range(C):
        b = N_CAMERA_PARAMS * c
        for j, k in enumerate(fidx):
            L[b + k, q * c + j] = 1.0
    for i, c in enumerate(others):
        b = N_CAMERA_PARAMS * c
        o = q * C + 6 * i
        R, t = rig[c].T_cam_rig[:3, :3], rig[c].T_cam_rig[:3, 3]
        L[b + 17 : b + 20, o : o + 3] = np.eye(3)
        L[b + 20 : b + 23, o : o + 3] = -R.T @ skew(t)
        L[b + 20 : b + 23, o + 3 : o + 6] = -R.T
    return L
