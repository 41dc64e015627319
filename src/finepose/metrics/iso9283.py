"""ISO 9283 pose accuracy and repeatability (positional part), and the cube test points.

ISO 9283:1998 §7.2.1 / §7.2.2: for ``n`` attained positions ``x_j`` of one commanded
position ``x_c``:

* AP_P = ‖x̄ − x_c‖ (distance between the barycentre of the attained positions and the command);
* RP_l = l̄ + 3 S_l, with l_j = ‖x_j − x̄‖, l̄ their mean and S_l = sqrt(Σ (l_j − l̄)² / (n − 1)).

The orientation accuracy AP_a/b/c and repeatability RP_a/b/c are computed the same way per
axis angle when orientations are given (here as rotation vectors of the error).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, ShapeError

__all__ = ["pose_accuracy", "pose_repeatability", "iso_cube_points", "seed000_cube_points"]


def _attained(X, name="attained"):
    X = np.asarray(X, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ShapeError(f"{name}: expected attained positions with shape (n, 3), got {X.shape}")
    if X.shape[0] < 2:
        raise InputError(f"{name}: ISO 9283 needs at least 2 cycles, got {X.shape[0]}")
    if not np.all(np.isfinite(X)):
        raise ShapeError(f"{name}: contains NaN")
    return X


def pose_accuracy(attained, commanded) -> float:
    """AP_P (ISO 9283 §7.2.1): ``‖mean(attained) − commanded‖``; attained (n, 3), commanded (3,), metres."""
    X = _attained(attained)
    c = np.asarray(commanded, dtype=float).reshape(3)
    return float(np.linalg.norm(X.mean(axis=0) - c))


def pose_repeatability(attained) -> float:
    """RP_l (ISO 9283 §7.2.2): ``l̄ + 3 S_l`` of the distances from the barycentre; attained (n, 3), metres."""
    X = _attained(attained)
    l = np.linalg.norm(X - X.mean(axis=0), axis=1)
    return float(l.mean() + 3.0 * l.std(ddof=1))


def iso_cube_points(centre, edge: float) -> np.ndarray:
    """ISO 9283 test positions P1-P5 (5, 3) in a cube of edge ``edge`` centred at ``centre``.

    P1 is the centre; P2-P5 lie on the diagonals of the plane C1-C2-C7-C8 (the plane through two
    opposite edges), at 10 % of the diagonal length from the corners (ISO 9283 §6.8.4).
    """
    c = np.asarray(centre, dtype=float).reshape(3)
    h = edge / 2.0
    # Plane through the edges (x = -h, z = -h)..(x = +h, z = +h): corners of the diagonal rectangle.
    corners = np.array([[-h, -h, -h], [h, -h, h], [h, h, h], [-h, h, -h]])
    inset = 0.8 * corners  # 10 % of the diagonal from each corner (towards the centre)
    return np.vstack([c, c + inset])


def seed000_cube_points(centre, edge: float) -> np.ndarray:
    """Seed 000 Fig. 7: point 0 at the centre, then the 8 corners in ascending order; (9, 3) metres.

    The corner order is the bottom face counter-clockwise (−z), then the top face (+z), starting
    at (−, −); the figure's numbering is reproduced as closely as its description allows.
    """
    c = np.asarray(centre, dtype=float).reshape(3)
    h = edge / 2.0
    sq = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    bottom = np.column_stack([sq, np.full(4, -h)])
    top = np.column_stack([sq, np.full(4, h)])
    return np.vstack([c, c + bottom, c + top])
