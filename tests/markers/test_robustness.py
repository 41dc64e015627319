"""Detector on the independent robustness set (finepose.markers.robustness): false detections,
centres outside their ellipses, accuracy against the exact image of the centre."""

import numpy as np
import pytest

from finepose.markers.detect import REASON_OUTSIDE, _centre_outside, detect_markers, to_grey
from finepose.markers.robustness import CONDITIONS, evaluate, intrinsics_of, make_case


def test_renderer_is_exact_enough_noise_free():
    """The independent renderer against its own truth: a noise-free facing marker at the image
    centre is found within 0.002 px (its sampling limit), so it can judge the detector."""
    from finepose.markers import robustness as rb

    H, W, ss = 160, 200, 8
    K = rb.camera_matrix((H, W))
    c = np.array([K[0, 2], K[1, 2]])
    canvas = rb._draw_markers(np.full((H * ss, W * ss), 0.85, np.float32), [(c, 14.0, 0.0, 0.0)], ss, K)
    img = (rb._blur(rb._area_average(canvas, ss), "gauss", 0.8) * 200).astype(np.float32)
    res = detect_markers(img)
    assert len(res) == 1 and np.linalg.norm(res.uv[0] - c) < 0.002


def test_halo_dots_give_no_false_markers():
    r = evaluate(make_case("halo_dots", rng=3))
    assert r["n_true"] == 0 and r["false"] == 0


def test_code_band_rings_never_report_a_centre_outside_their_ellipses():
    case = make_case("code_bands", rng=5)
    for intr in (None, intrinsics_of(case)):
        res = detect_markers(case.image, intrinsics=intr)
        r = evaluate(case, lambda im, i=intr: detect_markers(im, intrinsics=i))
        assert r["false"] == 0 and r["outside"] == 0
        # what is reported is near a true centre; the rest carries a reason
        for uv in res.uv:
            assert np.min(np.linalg.norm(case.true_uv - uv, axis=1)) < 0.5
        assert len(res) + len(res.rejected_reason) >= case.true_uv.shape[0]
        # the code arcs are candidates too: each is rejected with its reason, none is reported
        assert "no inner disk" in res.rejected_reason


def test_centre_outside_guard():
    """Direct check of the guard: a corrected centre 3 px from its inner ellipse's centre (the ellipse
    centres 0.1 px apart) or outside the image is rejected; one within the bias model is kept."""
    px = np.array([
        [[50.0, 50.0], [50.01, 50.0], [50.04, 50.0]],      # fine: 0.01 px correction
        [[53.0, 50.0], [50.0, 50.0], [50.1, 50.0]],        # 3 px away: beyond the model
        [[-40.0, 50.0], [50.0, 50.0], [50.1, 50.0]],       # outside the image
    ])
    cov = np.tile(1e-6 * np.eye(2), (3, 1, 1))
    axes = np.tile([10.0, 8.0], (3, 1))
    out = _centre_outside(px, cov, axes, np.ones(3), (100, 100), 2.0, False)
    assert out.tolist() == [False, True, True]
    assert REASON_OUTSIDE == "centre outside its ellipses"


def test_grey_rule_is_one_for_all_formats():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    y = to_grey(bgr)
    ref = np.round(0.114 * bgr[..., 0] + 0.587 * bgr[..., 1] + 0.299 * bgr[..., 2])
    assert y.shape == (20, 30) and np.abs(y.astype(float) - ref).max() <= 1
    bgra = np.concatenate([bgr, np.full((20, 30, 1), 7, np.uint8)], axis=2)
    assert np.array_equal(to_grey(bgra), y)  # alpha dropped
    ga = np.stack([bgr[..., 0], bgr[..., 1]], axis=2)
    assert np.array_equal(to_grey(ga), bgr[..., 0])  # grey + alpha: the grey channel
    assert np.array_equal(to_grey(bgr[..., :1]), bgr[..., 0])
    assert to_grey((bgr.astype(np.uint16) * 257)).dtype == np.uint16


def _pooled(name, images, intrinsics, seed=1):
    """Every image of a condition through the detector (``benchmarks/robustness.py``'s seeds), results pooled."""
    z, false, outside, n_found = [], 0, 0, 0
    for k in range(images):
        case = make_case(name, rng=seed * 1000 + k)
        intr = intrinsics_of(case) if intrinsics else None
        r = evaluate(case, lambda im, i=intr: detect_markers(im, intrinsics=i))
        z.append(r["z"])
        false += r["false"]
        outside += r["outside"]
        n_found += r["errors"].shape[0]
    z = np.concatenate(z)
    return z, false, outside, n_found


def _assert_honest(name, z, false, outside):
    zr = np.sqrt(np.mean(z**2, axis=0))
    print(name, len(z), "markers, z rms", zr.round(2), "|z| max", np.abs(z).max().round(1))
    assert false == 0 and outside == 0
    assert np.all((0.7 <= zr) & (zr <= 1.5)), (name, zr)  # the acceptance: RMS of error / σ per axis in 0.7-1.5
    assert np.abs(z).max() <= 5.0  # and no marker beyond 5σ


@pytest.mark.parametrize("name, intrinsics", [("texture", True), ("fixed_pattern", True), ("texture", False)])
def test_reported_sigma_holds_on_independent_renders(name, intrinsics):
    """The fast check of the acceptance: textured background (cone, with intrinsics), PRNU/DSNU with 40 %
    vignetting (the shading model), textured background without intrinsics (the pole from the intensity
    fits of both edges): z RMS per axis in 0.7-1.5, none beyond 5σ, no false detection, no centre outside
    its ellipses (2 images, 12 markers; the slow test and benchmarks/robustness.py pool 4)."""
    z, false, outside, n = _pooled(name, 2, intrinsics)
    assert n == 12
    _assert_honest(name, z, false, outside)


@pytest.mark.slow
@pytest.mark.parametrize("intrinsics", [True, False], ids=["cone", "pole"])
@pytest.mark.parametrize("name", [c for c in CONDITIONS if c != "halo_dots"])
def test_robustness_condition_statistics(name, intrinsics):
    """Every condition, with intrinsics (cone) and without (pole), 4 images as benchmarks/robustness.py:
    every marker found, the z-score acceptance, no false detections, no centre outside its ellipses."""
    z, false, outside, n = _pooled(name, 4, intrinsics)
    assert n == (140 if name == "printed_grid" else 24)
    _assert_honest(name, z, false, outside)


def test_image_shading_test_holds_its_false_alarm_rate_and_finds_a_weak_gradient():
    """_image_shaded pools the markers' Hausman d² (χ²₂ each without shading): on χ²₂ draws of 20 markers it
    fires at its 0.1 % rate (Monte Carlo, 20 000 images); where every marker's d² is doubled (a gradient each
    marker's own 99.9 % test finds in ~3 % of the markers) it fires in ~60 % of the images, tripled in nearly all."""
    from finepose.markers.detect import _SHADING_D2, _image_shaded

    rng = np.random.default_rng(0)
    d2 = rng.chisquare(2, (20000, 20))
    rate = np.mean([_image_shaded(d) for d in d2])
    assert rate < 0.002  # binomial: 0.1 % ± 0.045 % (2σ 0.19 %)
    weak = 2.0 * rng.chisquare(2, (2000, 20))
    assert np.mean(weak > _SHADING_D2) < 0.04
    assert np.mean([_image_shaded(d) for d in weak]) > 0.5
    assert np.mean([_image_shaded(d) for d in 1.5 * weak]) > 0.98
    assert not _image_shaded(np.array([np.inf, 3.0])) and not _image_shaded(np.array([40.0]))  # one finite marker: no pooling


def test_printed_grid_without_intrinsics_no_worse_than_the_gradient_pole():
    """Issue 17, "defaults that never hurt": on the printed ring grid (30 % vignetting, JPEG 90, 35°) the default
    pole (intensity fits of both edges, shading tested over the image) is at least as accurate as the pole of
    the two gradient fits (``outer_fit_harmonics=None``, the correction before the intensity fits), and its σ
    holds (2 images, 70 markers)."""
    from finepose.markers.detect import DetectorConfig

    e_def, e_grad, z = [], [], []
    for k in range(2):
        case = make_case("printed_grid", rng=1000 + k)
        r = evaluate(case)
        e_def.append(r["errors"]), z.append(r["z"])
        e_grad.append(evaluate(case, lambda im: detect_markers(im, config=DetectorConfig(outer_fit_harmonics=None)))["errors"])
    rms = [float(np.sqrt(np.mean(np.sum(np.concatenate(e) ** 2, axis=1)))) for e in (e_def, e_grad)]
    print("printed grid rms px: default", round(rms[0], 4), "gradient pole", round(rms[1], 4))
    assert len(np.concatenate(e_def)) == 70
    assert rms[0] <= rms[1]
    _assert_honest("printed_grid", np.concatenate(z), 0, 0)
