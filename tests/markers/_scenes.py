"""Small rendered scenes shared by the marker tests (a 600×600 crop of a seed-000-like camera)."""

import numpy as np

from finepose.camera import Intrinsics, Optics, unproject
from finepose.geometry import matrix_from_rotvec

F_PX = 20833.33
OPTICS = Optics(0.050, 2.4e-6, 5.6, 1.1916)


def crop_camera(offset_px=0.0, *, size=600, distorted=False):
    """Intrinsics of a size×size window whose centre lies ``offset_px`` from the principal point."""
    c = (size - 1) / 2
    return Intrinsics(fx=F_PX, fy=F_PX, cx=c - offset_px, cy=c - 0.66 * offset_px, width=size, height=size,
                      dist=(-0.05, 0.1, 0, 0, 0) if distorted else (0.0,) * 5)


def markers_at(intr, uv, size_px, tilt_deg, *, dz=0.0, rng=None, axes=None):
    """Markers whose centres project to ``uv`` (n, 2), disk diameter ``size_px`` px, tilted ``tilt_deg``."""
    rng = np.random.default_rng(rng)
    uv = np.asarray(uv, float).reshape(-1, 2)
    n = len(uv)
    xy = unproject(intr, uv)
    d = np.c_[xy, np.ones(n)]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = OPTICS.focus_distance_m + dz
    P = d * R
    nrm = -d.copy()
    for i in range(n):
        ax = np.cross(nrm[i], rng.normal(size=3) if axes is None else axes[i])
        ax /= np.linalg.norm(ax)
        nrm[i] = matrix_from_rotvec(ax * np.deg2rad(tilt_deg)) @ nrm[i]
    D = np.full(n, size_px * OPTICS.pixel_size_m * R / OPTICS.focal_length_m)
    return P, nrm, D
