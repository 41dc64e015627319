"""ISO 9283 AP_P and RP_l against their closed forms, and the test-point layouts."""

import numpy as np
import pytest

from finepose.errors import InputError, ShapeError
from finepose.metrics.iso9283 import iso_cube_points, pose_accuracy, pose_repeatability, seed000_cube_points
from finepose.robot import iso9283_rp_sigma_factor


def test_accuracy_and_repeatability_closed_form():
    X = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]) * 1e-5 + [0.1, 0.2, 0.3]
    assert pose_accuracy(X, [0.1, 0.2, 0.3]) == pytest.approx(0.0, abs=1e-15)
    assert pose_accuracy(X, [0.1, 0.2, 0.3 + 2e-5]) == pytest.approx(2e-5)
    # all four lie 10 um from the barycentre: l_bar = 10 um, S_l = 0
    assert pose_repeatability(X) == pytest.approx(1e-5)


def test_repeatability_of_gaussian_noise_matches_the_maxwell_factor():
    rng = np.random.default_rng(0)
    sigma = 8e-6
    X = rng.normal(scale=sigma, size=(200000, 3))
    assert pose_repeatability(X) == pytest.approx(iso9283_rp_sigma_factor * sigma, rel=0.01)


def test_points():
    P = iso_cube_points([0, 0, 0], 0.04)
    assert P.shape == (5, 3) and np.allclose(P[0], 0)
    # P2-P5 at 10 % of the diagonal from the corners of the diagonal plane
    diag = np.linalg.norm([0.04, 0.04, 0.04])
    assert np.allclose(np.linalg.norm(P[1:], axis=1), 0.4 * diag)
    C = seed000_cube_points([0.1, 0, 0], 0.01)
    assert C.shape == (9, 3) and np.allclose(np.abs(C[1:] - [0.1, 0, 0]), 0.005)
    with pytest.raises(InputError, match="at least 2"):
        pose_repeatability(P[:1])
    with pytest.raises(ShapeError, match=r"\(n, 3\)"):
        pose_accuracy(np.zeros((3, 2)), [0, 0, 0])
