"""Renderer: EMVA 1288 statistics, PSF moments, marker geometry (centroid, energy), truth flags."""

import numpy as np
import pytest

from finepose.errors import InputError, ShapeError
from finepose.markers.render import (
    CCCMarker,
    SceneModel,
    SensorModel,
    background_frame,
    expose,
    psf_kernel,
    render_frame,
    render_markers,
)

from ._scenes import OPTICS, crop_camera, markers_at


def test_expose_follows_emva1288_mean_and_variance():
    s = SensorModel()
    mu_e = 4000.0
    y = expose(np.full((400, 500), mu_e, np.float32), sensor=s, rng=1).astype(float)
    K = s.gain_dn_per_e
    # EMVA 1288 Eq. (6): σ_y² = K² (σ_d² + μ_e) + σ_q², σ_q² = 1/12 DN².
    pred = K**2 * (s.read_noise_e**2 + mu_e) + 1 / 12
    assert abs(y.mean() - (K * mu_e + s.dark_offset_dn)) < 4 * np.sqrt(pred / y.size)
    assert abs(y.var() / pred - 1) < 0.02
    # Saturation and the ADC range.
    y = expose(np.full((10, 10), 10 * s.full_well_e, np.float32), sensor=s, rng=1)
    assert y.max() == s.max_dn and y.dtype == np.uint16
    assert expose(np.zeros((4, 4), np.float32), noise=False, dtype=np.uint8).dtype == np.uint8
    with pytest.raises(InputError, match="uint16 or uint8"):
        expose(np.zeros((4, 4), np.float32), dtype=np.float32)


@pytest.mark.parametrize("blur,sigma", [(0.0, 0.6), (6.0, 0.5), (11.0, 0.0)])
def test_psf_kernel_is_normalised_with_the_disk_plus_gaussian_second_moment(blur, sigma):
    ss = 4
    k = psf_kernel(blur, sigma, supersample=ss).astype(float)
    assert abs(k.sum() - 1) < 1e-5
    h = k.shape[0] // 2
    x = (np.arange(k.shape[0]) - h) / ss
    var_x = float((k.sum(axis=0) * x**2).sum())
    # A uniform disk of radius R has per-axis variance R²/4; the 4×4 cell sampling adds 1/(12 ss²).
    expect = (blur / 2) ** 2 / 4 + sigma**2 + (1 / (12 * ss * ss) if blur > 0 else 0)
    assert abs(var_x - expect) < 0.02 * expect + 0.01


def test_marker_signal_centroid_and_energy_match_geometry():
    intr = crop_camera()
    P, n, D = markers_at(intr, [[300.37, 299.81]], 30.0, 0.0, rng=0)
    scene = SceneModel(texture_contrast=0.0, highlights=0.0)
    bg = background_frame(600, 600, scene=scene, rng=0)
    sig = bg.copy()
    m = CCCMarker()
    truth = render_markers(sig, intr, P, n, D, optics=OPTICS, scene=scene, marker=m)
    delta = (bg - sig).astype(float)
    V, U = np.mgrid[0:600, 0:600]
    cu, cv = (delta * U).sum() / delta.sum(), (delta * V).sum() / delta.sum()
    # Fronto-parallel: the signal deficit is symmetric about the projected centre.
    assert abs(cu - truth.uv[0, 0]) < 0.01 and abs(cv - truth.uv[0, 1]) < 0.01
    white = scene.white_level * SensorModel().full_well_e
    r1 = truth.diameter_px[0] / 2
    expect = np.pi * r1**2 * (m.ring_ratio**2 * (scene.background_reflectance - m.ring_reflectance)
                              - (m.dot_reflectance - m.ring_reflectance)) * white
    assert abs(delta.sum() / expect - 1) < 2e-3
    assert truth.inside[0] and truth.rendered[0]
    assert abs(truth.diameter_px[0] - 30.0) < 0.1


def test_truth_flags_and_input_checks():
    intr = crop_camera()
    P, n, D = markers_at(intr, [[5.0, 300.0], [300.0, 300.0]], 20.0, 0.0, rng=1)
    fr = render_frame(intr, P, n, D, rng=2, optics=OPTICS)
    assert fr.image.shape == (600, 600)
    assert fr.truth.inside.tolist() == [False, True]
    assert fr.truth.rendered.tolist() == [True, True]
    with pytest.raises(ShapeError, match="must be"):
        render_frame(intr, P, n, D[:1], rng=0)
    with pytest.raises(InputError, match="in front"):
        render_frame(intr, -P, n, D, rng=0)
    with pytest.raises(InputError, match="ring_ratio"):
        CCCMarker(ring_ratio=1.0)


def test_the_marker_hides_the_textured_metal_and_is_blurred_with_it():
    """Defocused marker on textured metal: inside the disk and the ring the image is flat (the marker hides
    the metal; a sharp background minus the blurred marker would show the texture through it, ~4-6 e⁻ here),
    and far from the marker the metal is untouched."""
    intr = crop_camera(size=300)
    P, n, D = markers_at(intr, [[150.2, 149.7]], 40.0, 0.0, dz=0.04, rng=1)
    scene = SceneModel(highlights=0.0)
    bg = background_frame(300, 300, scene=scene, rng=3)
    sig = bg.copy()
    truth = render_markers(sig, intr, P, n, D, optics=OPTICS, scene=scene)
    assert truth.blur_px[0] > 5
    V, U = np.mgrid[0:300, 0:300]
    r = np.hypot(U - truth.uv[0, 0], V - truth.uv[0, 1])
    r1, blur = truth.diameter_px[0] / 2, truth.blur_px[0]
    dot, ring = sig[r < r1 - blur], sig[(r > r1 + blur) & (r < 2 * r1 - blur)]
    white = scene.white_level * SensorModel().full_well_e
    m = CCCMarker()
    np.testing.assert_allclose(dot, m.dot_reflectance * white, rtol=1e-5)
    np.testing.assert_allclose(ring, m.ring_reflectance * white, rtol=1e-4)
    # the texture, for scale: hundreds of e⁻ (a leak of a few e⁻ through the marker fails the checks above)
    assert np.std(bg) > 200
    far = r > np.sqrt(2) * (2 * r1 + blur) + 10  # beyond the rendered window (a square about the ring)
    np.testing.assert_array_equal(sig[far], bg[far])
