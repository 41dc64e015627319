"""The sample model: reference markers and strain measurement points.

A :class:`MarkerSet` holds the reference positions ``P_sample`` of the markers
glued to a sample, as given by a structured-light scan (seed 000, step S-II:
"the marker positions from this measurement represent the reference pointset
P"). A :class:`MeasurementPoints` holds the points and strain directions of a
measurement task (seed 000, step S-III, as defined in SScanSS 2).

Both are frozen value bundles in SI units (metres). Their arrays are
read-only copies, so a set can be shared without being changed behind the
owner's back; derived sets come from :meth:`MarkerSet.subset` and
:meth:`MarkerSet.transformed`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, ShapeError
from ..geometry import apply, as_points, as_transform
from ..utils import readonly

__all__ = ["MarkerSet", "MeasurementPoints"]

# An id must survive a round trip through a point file, whose fields are split
# at whitespace, commas and semicolons and whose comments start with '#'.
_BAD_ID_CHARS = re.compile(r"[\s,;#]")
_UNIT_TOL = 1e-6  # |‖v‖ - 1| below which a direction counts as unit (SScanSS 2 VECTOR_EPS)


def _frozen(a: np.ndarray) -> np.ndarray:
    return readonly(a, a.dtype)


def _as_vector(x, name: str, n: int) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected {n} numbers, got {type(x).__name__} ({exc})") from None
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got array with shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    return a


def _normalise_rows(V: np.ndarray, name: str) -> np.ndarray:
    n = np.linalg.norm(V, axis=-1, keepdims=True)
    bad = np.nonzero(n[..., 0] < 1e-12)[0]
    if bad.size:
        raise InputError(f"{name}: row {int(bad[0])} is a zero vector; a normal needs a direction")
    # Leave rows that are already unit untouched, so that normalising is idempotent bit for bit.
    return V / np.where(np.abs(n - 1.0) < 1e-15, 1.0, n)


def _as_index(indices, n: int) -> np.ndarray:
    """Turn a slice, a boolean mask or integer indices into integer indices into ``range(n)``."""
    if isinstance(indices, slice):
        return np.arange(n)[indices]
    idx = np.asarray(indices)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise ShapeError(f"indices: a boolean mask must have shape ({n},), got {idx.shape}")
        return np.nonzero(idx)[0]
    if idx.size == 0:
        return np.zeros(0, dtype=np.intp)
    if not np.issubdtype(idx.dtype, np.integer) or idx.ndim != 1:
        raise ShapeError(f"indices: expected a slice, a boolean mask or 1-D integer indices, got {idx.dtype} {idx.shape}")
    if np.any((idx < -n) | (idx >= n)):
        raise InputError(f"indices: out of range for a set of {n} points: {idx[(idx < -n) | (idx >= n)][:5].tolist()}")
    return np.where(idx < 0, idx + n, idx).astype(np.intp)


@dataclass(frozen=True, eq=False)
class MarkerSet:
    """Reference positions of the markers on a sample.

    Attributes
    ----------
    P_sample : (N, 3) float64, read-only
        Marker centres in metres, in the sample frame (the frame of the
        reference scan). A set produced by :meth:`transformed` holds the same
        markers expressed in another frame; a set read from a measured point
        file holds them in the file's frame (usually ``cam``).
    ids : (N,) str, read-only, optional
        Marker names, unique, non-empty, without whitespace, ``,`` ``;`` or ``#``
        (so that they survive a point file). Integers are converted to str.
    diameters : (N,) float64, read-only, optional
        Marker diameters in metres, positive.
    normals : (N, 3) float64, read-only, optional
        Outward surface normals at the markers, normalised to unit length on
        construction.

    Raises
    ------
    ShapeError
        Wrong shapes or NaN/inf entries.
    InputError
        Duplicate or unusable ids, non-positive diameters, zero normals.
    """

    P_sample: np.ndarray
    ids: np.ndarray | None = None
    diameters: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self):
        P = as_points(self.P_sample, "P_sample", min_points=1)
        if P.ndim != 2:
            raise ShapeError(f"P_sample: expected shape (N, 3), got array with shape {P.shape}")
        n = P.shape[0]
        object.__setattr__(self, "P_sample", _frozen(P))

        if self.ids is not None:
            raw = np.asarray(self.ids)
            if raw.shape != (n,):
                raise ShapeError(f"ids: expected shape ({n},) to match P_sample, got {raw.shape}")
            if raw.dtype.kind == "f":
                raise InputError("ids: expected strings or integers, got floats; pass e.g. [str(i) for i in ...]")
            ids = np.array([str(i) for i in raw.tolist()], dtype=str) if n else np.zeros(0, dtype=str)
            for i, s in enumerate(ids.tolist()):
                if not s or _BAD_ID_CHARS.search(s):
                    raise InputError(
                        f"ids: marker {i} has id {s!r}; ids must be non-empty and contain no whitespace, ',', ';' or '#'"
                    )
            uniq, first, counts = np.unique(ids, return_index=True, return_counts=True)
            if np.any(counts > 1):
                dup = uniq[counts > 1][0]
                rows = np.nonzero(ids == dup)[0].tolist()
                raise InputError(f"ids: duplicate id {str(dup)!r} at rows {rows}; every marker needs its own id")
            object.__setattr__(self, "ids", _frozen(ids))

        if self.diameters is not None:
            d = _as_vector(self.diameters, "diameters", n)
            if np.any(d <= 0):
                raise InputError(f"diameters: must be positive (metres), got minimum {d.min():.3g}")
            object.__setattr__(self, "diameters", _frozen(d))

        if self.normals is not None:
            N = as_points(self.normals, "normals")
            if N.shape != (n, 3):
                raise ShapeError(f"normals: expected shape ({n}, 3) to match P_sample, got {N.shape}")
            object.__setattr__(self, "normals", _frozen(_normalise_rows(N, "normals")))

    # ------------------------------------------------------------------ container protocol
    def __len__(self) -> int:
        return self.P_sample.shape[0]

    def __eq__(self, other) -> bool:
        if not isinstance(other, MarkerSet):
            return NotImplemented

        def same(a, b):
            if a is None or b is None:
                return a is None and b is None
            return a.shape == b.shape and bool(np.all(a == b))

        return (
            same(self.P_sample, other.P_sample)
            and same(self.ids, other.ids)
            and same(self.diameters, other.diameters)
            and same(self.normals, other.normals)
        )

    __hash__ = None  # arrays are not hashable; equality is by value

    def __repr__(self) -> str:
        extra = [name for name in ("ids", "diameters", "normals") if getattr(self, name) is not None]
        return f"MarkerSet(N={len(self)}" + (", with " + ", ".join(extra) if extra else "") + ")"

    # ------------------------------------------------------------------ derived sets
    @property
    def centroid(self) -> np.ndarray:
        """(3,) mean marker position, metres."""
        return self.P_sample.mean(axis=0)

    def index_of(self, marker_id) -> int:
        """Row of the marker with id ``marker_id``; ``InputError`` if there is none."""
        if self.ids is None:
            raise InputError("this marker set has no ids; look markers up by row instead")
        hit = np.nonzero(self.ids == str(marker_id))[0]
        if hit.size == 0:
            raise InputError(f"no marker with id {str(marker_id)!r}; known ids: {', '.join(self.ids[:10].tolist())}")
        return int(hit[0])

    def subset(self, indices) -> MarkerSet:
        """The markers at ``indices`` (integer indices, boolean mask or slice), in that order.

        Raises
        ------
        InputError
            An index is out of range, or an index repeats while the set has ids.
        """
        idx = _as_index(indices, len(self))
        if idx.size == 0:
            raise InputError("subset: no markers selected; a marker set needs at least one marker")

        def take(a):
            return None if a is None else a[idx]

        return MarkerSet(take(self.P_sample), ids=take(self.ids), diameters=take(self.diameters), normals=take(self.normals))

    def transformed(self, T_new_sample) -> MarkerSet:
        """The same markers expressed in another frame.

        Parameters
        ----------
        T_new_sample : (4, 4) float
            Rigid transform from this set's frame to the new frame.

        Returns
        -------
        MarkerSet
            ``P_sample`` becomes ``apply(T_new_sample, P_sample)``, normals are
            rotated, ids and diameters are kept.
        """
        T = as_transform(T_new_sample, "T_new_sample")
        if T.ndim != 2:
            raise ShapeError(f"T_new_sample: expected a single (4, 4) transform, got shape {T.shape}")
        normals = None if self.normals is None else self.normals @ T[:3, :3].T
        return MarkerSet(apply(T, self.P_sample), ids=self.ids, diameters=self.diameters, normals=normals)


@dataclass(frozen=True, eq=False)
class MeasurementPoints:
    """Strain measurement points and directions of a measurement task (SScanSS 2 model).

    Attributes
    ----------
    points : (M, 3) float64, read-only
        Measurement points (gauge-volume centres wanted) in metres, in the sample frame.
    vectors : (A, M, 3k) float64, read-only, optional
        Measurement (strain) directions: for alignment ``a``, point ``m`` and
        detector ``j``, ``vectors[a, m, 3j:3j+3]`` is a unit vector, or the zero
        vector where that detector measures nothing at that point (SScanSS 2
        convention). ``A`` is the number of alignments (SScanSS 2 "secondary
        vector alignments"), ``k`` the number of detectors. An ``(M, 3k)``
        array is accepted and stored as one alignment.
    enabled : (M,) bool, read-only
        Whether each point is to be measured (SScanSS 2 "enabled"); all True by default.

    Raises
    ------
    ShapeError
        Wrong shapes or NaN/inf entries.
    InputError
        A direction is neither unit length nor zero (tolerance 1e-6, as SScanSS 2).
    """

    points: np.ndarray
    vectors: np.ndarray | None = None
    enabled: np.ndarray | None = None

    def __post_init__(self):
        P = as_points(self.points, "points", min_points=1)
        if P.ndim != 2:
            raise ShapeError(f"points: expected shape (M, 3), got array with shape {P.shape}")
        m = P.shape[0]
        object.__setattr__(self, "points", _frozen(P))

        if self.enabled is None:
            en = np.ones(m, dtype=bool)
        else:
            en = np.asarray(self.enabled)
            if en.shape != (m,) or en.dtype != bool:
                raise ShapeError(f"enabled: expected a boolean array of shape ({m},), got {en.dtype} {en.shape}")
        object.__setattr__(self, "enabled", _frozen(en))

        if self.vectors is not None:
            try:
                V = np.asarray(self.vectors, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ShapeError(f"vectors: expected a numeric array ({exc})") from None
            if V.ndim == 2:
                V = V[None]
            if V.ndim != 3 or V.shape[1] != m or V.shape[2] == 0 or V.shape[2] % 3:
                raise ShapeError(
                    f"vectors: expected shape (M, 3k) or (A, M, 3k) with M = {m} points, got {np.shape(self.vectors)}"
                )
            if not np.all(np.isfinite(V)):
                raise ShapeError("vectors: contains NaN or infinite values")
            norms = np.linalg.norm(V.reshape(V.shape[0], m, -1, 3), axis=-1)  # (A, M, k)
            bad = (np.abs(norms - 1.0) > _UNIT_TOL) & (norms > _UNIT_TOL)
            if np.any(bad):
                a, i, j = (int(x[0]) for x in np.nonzero(bad))
                raise InputError(
                    f"vectors: alignment {a}, point {i}, detector {j} has length {norms[a, i, j]:.7f}; "
                    "measurement directions must be unit vectors (or zero for 'no measurement')"
                )
            object.__setattr__(self, "vectors", _frozen(V))

    def __len__(self) -> int:
        return self.points.shape[0]

    def __repr__(self) -> str:
        v = "" if self.vectors is None else f", {self.n_alignments} alignment(s) x {self.n_detectors} detector(s)"
        return f"MeasurementPoints(M={len(self)}{v})"

    @property
    def n_detectors(self) -> int:
        """Number of detectors ``k`` the directions are given for (0 without vectors)."""
        return 0 if self.vectors is None else self.vectors.shape[2] // 3

    @property
    def n_alignments(self) -> int:
        """Number of vector alignments ``A`` (0 without vectors)."""
        return 0 if self.vectors is None else self.vectors.shape[0]

    def directions(self, *, detector: int = 0, alignment: int = 0) -> np.ndarray:
        """(M, 3) measurement directions of one detector in one alignment (rows may be zero)."""
        if self.vectors is None:
            raise InputError("these measurement points have no vectors; read a .vecs file and pass vectors=")
        if not 0 <= detector < self.n_detectors or not 0 <= alignment < self.n_alignments:
            raise InputError(
                f"detector {detector}, alignment {alignment}: out of range "
                f"({self.n_detectors} detector(s), {self.n_alignments} alignment(s))"
            )
        return self.vectors[alignment, :, 3 * detector : 3 * detector + 3].copy()

    def transformed(self, T_new_sample) -> MeasurementPoints:
        """The same points and directions expressed in another frame (directions are rotated)."""
        T = as_transform(T_new_sample, "T_new_sample")
        if T.ndim != 2:
            raise ShapeError(f"T_new_sample: expected a single (4, 4) transform, got shape {T.shape}")
        V = None
        if self.vectors is not None:
            A, m, k3 = self.vectors.shape
            V = (self.vectors.reshape(A, m, k3 // 3, 3) @ T[:3, :3].T).reshape(A, m, k3)
        return MeasurementPoints(apply(T, self.points), vectors=V, enabled=self.enabled)
