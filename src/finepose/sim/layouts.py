"""Random marker layouts on simulated samples."""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..utils import as_rng

__all__ = ["plate_layout"]


def plate_layout(
    n: int,
    *,
    size=(0.100, 0.075, 0.010),
    side_fraction: float = 0.3,
    min_separation: float = 0.005,
    rng=None,
):
    """Irregular marker layout on a rectangular plate centred at the origin.

    Markers lie on the top face (``z = +size[2]/2``) and, with probability
    ``side_fraction`` each, on one of the four side faces, so the layout is not
    planar. Markers keep ``min_separation`` from each other (a marker is 0.5-4 mm).

    Parameters
    ----------
    n : int
        Number of markers.
    size : (3,) float
        Plate edge lengths (x, y, z), metres; default 100 x 75 x 10 mm.
    side_fraction : float
        Expected fraction of markers on the side faces.
    min_separation : float
        Smallest centre distance between two markers, metres.
    rng : Generator, int or None

    Returns
    -------
    P : (n, 3) float
        Marker centres in the sample frame, metres.
    normals : (n, 3) float
        Outward unit surface normals at the markers.
    """
    rng = as_rng(rng)
    sx, sy, sz = (float(v) / 2 for v in size)
    P = np.empty((n, 3))
    N = np.empty((n, 3))
    count, tries = 0, 0
    while count < n:
        tries += 1
        if tries > 200 * n + 1000:
            raise InputError(f"cannot place {n} markers {min_separation * 1e3:.1f} mm apart on a plate of {size} m")
        if rng.random() < side_fraction:
            face = rng.integers(4)
            z = rng.uniform(-0.6 * sz, 0.6 * sz)
            if face < 2:
                sign = 1.0 if face == 0 else -1.0
                p, nrm = (sign * sx, rng.uniform(-0.9 * sy, 0.9 * sy), z), (sign, 0.0, 0.0)
            else:
                sign = 1.0 if face == 2 else -1.0
                p, nrm = (rng.uniform(-0.9 * sx, 0.9 * sx), sign * sy, z), (0.0, sign, 0.0)
        else:
            p, nrm = (rng.uniform(-0.95 * sx, 0.95 * sx), rng.uniform(-0.95 * sy, 0.95 * sy), sz), (0.0, 0.0, 1.0)
        p = np.asarray(p)
        if count and np.min(np.linalg.norm(P[:count] - p, axis=1)) < min_separation:
            continue
        P[count], N[count] = p, nrm
        count += 1
    return P, N


def observe_points(
    P_sample,
    T_meas_sample,
    *,
    missing: float = 0.0,
    n_spurious: int = 0,
    noise: float = 0.0,
    spurious_box: float = 0.15,
    rng=None,
):
    """Simulate an unlabelled measurement of reference markers.

    Parameters
    ----------
    P_sample : (n, 3) float
        Reference markers, metres.
    T_meas_sample : (4, 4) float
        Pose of the sample in the measurement frame.
    missing : float
        Fraction of markers not seen (rounded down), chosen at random.
    n_spurious : int
        Spurious points (reflections, other objects) drawn uniformly in a cube of
        edge ``spurious_box`` metres around the sample.
    noise : float
        RMS 3D error of each measured point, metres (isotropic Gaussian,
        ``noise / sqrt(3)`` per axis).
    rng : Generator, int or None

    Returns
    -------
    Q : (m, 3) float
        Measured points in random order, metres.
    truth : (m,) int
        Index into ``P_sample`` of each measured point, ``-1`` for a spurious one.
    """
    from ..geometry import apply

    rng = as_rng(rng)
    P = np.asarray(P_sample, dtype=float)
    n = P.shape[0]
    seen = np.sort(rng.permutation(n)[: n - int(missing * n)])
    Q = apply(T_meas_sample, P[seen]) + rng.normal(scale=noise / np.sqrt(3.0), size=(seen.size, 3))
    centre = apply(T_meas_sample, P.mean(axis=0, keepdims=True))[0]
    S = centre + rng.uniform(-spurious_box / 2, spurious_box / 2, size=(n_spurious, 3))
    Q = np.vstack([Q, S])
    truth = np.concatenate([seen, -np.ones(n_spurious, dtype=int)])
    order = rng.permutation(Q.shape[0])
    return Q[order], truth[order]
