"""Detector: bias-corrected centres against the exact projected centre, covariance by Monte Carlo, rejections."""

import numpy as np
import pytest

from finepose.camera import Detections
from finepose.camera.model import project_normalized
from finepose.camera.simulate import ellipse_centres
from finepose.errors import InputError, ShapeError
from finepose.geometry import matrix_from_rotvec
from finepose.markers.detect import DetectorConfig, detect_markers, detections_from_results, track_markers
from finepose.markers.render import SceneModel, expose, render_frame

from ._scenes import OPTICS, crop_camera, markers_at

PLAIN = SceneModel(texture_contrast=0.0, highlights=0.0)


def _nearest(res, uv):
    d = np.linalg.norm(res.uv[:, None] - np.asarray(uv)[None], axis=2)
    return d.argmin(axis=0), d.min(axis=0)


@pytest.mark.parametrize("distorted", [False, True])
def test_perspective_bias_is_removed_at_45_degrees(distorted):
    """Noise-free 70 px markers tilted 45°: the inner ellipse centre carries the exact bias, the pole removes it."""
    intr = crop_camera(2000.0 if distorted else 0.0, distorted=distorted, size=700)
    uv = [[200.3, 210.6], [480.2, 470.9]]
    P, n, D = markers_at(intr, uv, 70.0, 45.0, rng=3)
    fr = render_frame(intr, P, n, D, rng=0, noise=False, scene=PLAIN, optics=OPTICS)
    res = detect_markers(fr.image, intrinsics=intr)
    assert len(res) == 2
    j, _ = _nearest(res, fr.truth.uv)
    e_ell, _ = ellipse_centres(P, n, D / 2)
    bias = project_normalized(intr, e_ell) - fr.truth.uv
    assert np.all(np.linalg.norm(bias, axis=1) > 0.015)  # the effect is real at this size
    # Uncorrected (inner ellipse) centre = projected centre + bias, to rendering accuracy.
    assert np.abs(res.inner_uv[j] - fr.truth.uv - bias).max() < 0.002
    # Corrected centre = projected centre.
    assert np.abs(res.uv[j] - fr.truth.uv).max() < 0.002


def test_centre_noise_matches_the_reported_covariance():
    """Monte Carlo over sensor noise on one rendered signal: empirical σ vs reported σ, and no bias."""
    intr = crop_camera(size=200)
    P, n, D = markers_at(intr, [[100.3, 99.6]], 20.0, 30.0, rng=4)
    fr = render_frame(intr, P, n, D, rng=0, noise=False, scene=PLAIN, optics=OPTICS, keep_signal=True)
    est, sig = [], []
    for s in range(60):
        r = detect_markers(expose(fr.signal_e, rng=100 + s))
        assert len(r) == 1
        est.append(r.uv[0]), sig.append(np.sqrt(np.diag(r.cov[0])))
    est, sig = np.array(est), np.array(sig)
    emp = est.std(axis=0, ddof=1)
    ratio = emp / sig.mean(axis=0)
    assert np.all((ratio > 0.65) & (ratio < 1.5)), ratio  # 60 samples: σ known to ±18 % (2σ)
    assert np.all(np.abs(est.mean(axis=0) - fr.truth.uv[0]) < 3 * emp / np.sqrt(60) + 0.002)
    assert sig.mean() < 0.01  # 20 px marker at nominal noise: a few thousandths of a pixel


def test_no_false_detections_on_texture_and_highlights():
    intr = crop_camera(size=800)
    scene = SceneModel(highlights=60.0, highlight_size_px=(2.0, 30.0))
    fr = render_frame(intr, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), rng=7, scene=scene, optics=OPTICS)
    res = detect_markers(fr.image)
    assert len(res) == 0


def test_border_merged_and_blurred_markers_are_rejected_with_a_reason():
    intr = crop_camera(size=600)
    # A marker cut by the left border and two touching markers.
    uv = [[12.0, 300.0], [300.0, 150.0], [338.0, 150.0], [300.0, 450.0]]
    P, n, D = markers_at(intr, uv, 20.0, 0.0, rng=5)
    fr = render_frame(intr, P, n, D, rng=1, optics=OPTICS)
    res = detect_markers(fr.image)
    assert len(res) == 1 and np.linalg.norm(res.uv[0] - fr.truth.uv[3]) < 0.05
    why = dict()
    for p, r in zip(res.rejected_uv, res.rejected_reason):
        k = int(np.argmin(np.linalg.norm(fr.truth.uv - p, axis=1)))
        why.setdefault(k, set()).add(r)
    assert "border" in why.get(0, set())
    assert "merged" in why.get(1, set()) | why.get(2, set())
    # 14 px disks 120 mm behind the focus: a 16 px blur circle, wider than the 7 px ring.
    P, n, D = markers_at(intr, [[300.0, 300.0]], 14.0, 0.0, dz=0.12, rng=6)
    fr = render_frame(intr, P, n, D, rng=2, optics=OPTICS)
    assert fr.truth.blur_px[0] > 10
    res = detect_markers(fr.image)
    assert len(res) == 0
    # ... and it is rejected as blurred, not missed silently (full frame and tracking mode)
    assert res.rejected_reason == ("blurred",) and np.linalg.norm(res.rejected_uv[0] - fr.truth.uv[0]) < 5
    tr = track_markers(fr.image, fr.truth.uv + 1.0, search_px=5.0, diameter_px=14.0)
    assert len(tr) == 0 and tr.rejected_reason == ("blurred",)
    assert detect_markers(fr.image, config=DetectorConfig(faint_fraction=None)).rejected_reason == ()


def test_tracking_mode_agrees_with_full_frame_and_feeds_detections():
    intr = crop_camera(size=600)
    uv = np.array([[150.0, 160.0], [420.0, 200.0], [300.0, 430.0]])
    P, n, D = markers_at(intr, uv, 25.0, 30.0, rng=8)
    fr = render_frame(intr, P, n, D, rng=3, optics=OPTICS)
    full = detect_markers(fr.image, intrinsics=intr)
    pred = fr.truth.uv + [[2.0, -1.5]]
    every = track_markers(fr.image, pred, search_px=6.0, diameter_px=25.0, intrinsics=intr,
                          config=DetectorConfig(track_sampling_px=None))
    assert len(full) == 3 and len(every) == 3
    j, _ = _nearest(full, every.uv)
    # Same refinement on every pixel; only the coarse candidate ellipse (band limits) differs: far below σ.
    np.testing.assert_allclose(full.uv[j], every.uv, atol=0.25 * every.sigma_px.max())
    # By default these ~24 px disks are measured on every 2nd row and column: an even subset of the
    # same pixels, so the centre moves by about its (larger) σ at most, and the reported σ grows: the
    # intensity fit's part doubles, and the outer edge, on a quarter of its pixels too, tells the two cone
    # solutions apart less surely (more of their spread enters). On the sparse lattice the edge model's
    # residuals cancel less well (an error beyond the pixel noise); the residual jackknife sees it and
    # inflates σ further (up to ~3.5× here), so the error stays within its σ.
    tr = track_markers(fr.image, pred, search_px=6.0, diameter_px=25.0, intrinsics=intr)
    assert len(tr) == 3
    assert np.all(np.linalg.norm(tr.uv - every.uv, axis=1) < 3 * np.sqrt(2) * tr.sigma_px)
    assert np.all((1.2 < tr.sigma_px / every.sigma_px) & (tr.sigma_px / every.sigma_px < 4.0))
    assert np.all(np.linalg.norm(tr.uv - fr.truth.uv, axis=1) < 3 * np.sqrt(2) * tr.sigma_px)
    assert np.abs(tr.uv - fr.truth.uv).max() < 0.03
    lost = track_markers(fr.image, [[50.0, 50.0]], search_px=5.0, diameter_px=25.0)
    assert len(lost) == 0 and len(lost.rejected_reason) == 1
    det = detections_from_results(["cam0", "cam1"], [full, tr])
    assert isinstance(det, Detections) and det.counts == [3, 3]
    np.testing.assert_allclose(det.cov[1], tr.cov)
    np.testing.assert_allclose(det.diameter_px[0], 2 * full.radius_px)
    d = full.to_dict()
    assert set(d) == {"markers", "rejected", "bias_correction"} and set(d["markers"][0]) == {"u", "v", "sigma_px", "radius_px"}


def test_input_errors():
    with pytest.raises(InputError, match="Choose from"):
        DetectorConfig(bias_correction="median")
    with pytest.raises(InputError, match="faint_fraction"):
        DetectorConfig(faint_fraction=0.3)  # below dark_fraction
    for bad in (-1, 2.5, True, 17):
        with pytest.raises(InputError, match="outer_fit_harmonics"):
            DetectorConfig(outer_fit_harmonics=bad)
    assert DetectorConfig(outer_fit_harmonics=np.int64(2)).outer_fit_harmonics == 2
    with pytest.raises(ShapeError, match="grey-scale"):
        detect_markers(np.zeros((4, 4, 4, 4), np.uint8))
    with pytest.raises(ShapeError, match="intrinsics are for"):
        detect_markers(np.zeros((100, 100), np.uint16), intrinsics=crop_camera(size=200))
    with pytest.raises(ShapeError, match="equal lengths"):
        detections_from_results(["a"], [])


def test_default_cone_centre_beats_the_pencil_on_defocused_textured_markers():
    """The default (inner cone + intensity fit) against the two-conic pencil: textured background leaks
    into the outer edge, which the pencil weights by -1/3; on the same frames the default is ≥1.5× better."""
    intr = crop_camera(1200.0, size=600)
    rng = np.random.default_rng(12)
    uv = np.array([[120.0 + 120 * i, 120.0 + 120 * j] for i in range(4) for j in range(4)]) + rng.uniform(-10, 10, (16, 2))
    e_cone, e_pole = [], []
    for s in range(3):
        P, n, D = markers_at(intr, uv, 20.0, 45.0, dz=0.04, rng=20 + s)
        fr = render_frame(intr, P, n, D, rng=30 + s, optics=OPTICS)
        for cfg, out in ((DetectorConfig(), e_cone), (DetectorConfig(bias_correction="pole"), e_pole)):
            res = detect_markers(fr.image, intrinsics=intr, config=cfg)
            j, d = _nearest(res, fr.truth.uv)
            assert np.all(d < 0.5)
            out.append(res.uv[j] - fr.truth.uv)
    rc, rp = (np.sqrt(np.mean(np.concatenate(e) ** 2)) for e in (e_cone, e_pole))
    assert rc < 0.0065 and rc < rp / 1.5, (rc, rp)


def test_default_centre_noise_matches_the_reported_covariance_with_intrinsics():
    """Monte Carlo of the default (cone + intensity fit) centre: empirical σ vs reported σ, bias within noise."""
    intr = crop_camera(800.0, size=200)
    P, n, D = markers_at(intr, [[100.3, 99.6]], 20.0, 30.0, dz=0.02, rng=4)
    fr = render_frame(intr, P, n, D, rng=0, noise=False, optics=OPTICS, keep_signal=True)
    est, sig = [], []
    for s in range(60):
        r = detect_markers(expose(fr.signal_e, rng=200 + s), intrinsics=intr)
        assert len(r) == 1
        est.append(r.uv[0]), sig.append(np.sqrt(np.diag(r.cov[0])))
    est, sig = np.array(est), np.array(sig)
    emp = est.std(axis=0, ddof=1)
    ratio = emp / sig.mean(axis=0)
    assert np.all((ratio > 0.7) & (ratio < 1.4)), ratio  # 60 samples: σ known to ±18 % (2σ); includes the branch spread
    # Where noise hides which plane solution is right, the centre leans to their mean, the ellipse
    # centre: a residual bias of at most the perspective bias (here ~0.002 px), never more.
    e_ell, _ = ellipse_centres(P, n, D / 2)
    bias = np.linalg.norm(project_normalized(intr, e_ell)[0] - fr.truth.uv[0])
    assert np.linalg.norm(est.mean(axis=0) - fr.truth.uv[0]) < 3 * emp.max() / np.sqrt(60) + bias


def test_tracking_with_normals_skips_the_outer_fit_without_changing_the_result():
    """With a normal for every window the outer edge is not fitted (its contour feeds the checks): the centres
    and covariances equal those of the path that fits both edges (forced by one window without a normal),
    and the rejections are the same, on sharp 20 px markers and on 10 px ones too blurred to measure."""
    intr = crop_camera(1500.0, size=700)
    uv = np.array([[130.0 + 145 * i, 130.0 + 145 * j] for i in range(4) for j in range(4)])
    for size, dz, n_found in ((20.0, 0.0, 16), (10.0, 0.04, 0)):
        P, n, D = markers_at(intr, uv, size, 40.0, dz=dz, rng=7)
        fr = render_frame(intr, P, n, D, rng=8, optics=OPTICS)
        pred = fr.truth.uv + np.random.default_rng(9).normal(0, 1.0, fr.truth.uv.shape)
        extra = np.vstack([pred, [[20.0, 20.0]]])  # a prediction on bare metal, with no normal: full path
        fast = track_markers(fr.image, pred, search_px=5.0, diameter_px=size, intrinsics=intr, normals=n)
        full = track_markers(fr.image, extra, search_px=5.0, diameter_px=size, intrinsics=intr,
                             normals=np.vstack([n, [[np.nan] * 3]]))
        assert len(fast) == len(full) == n_found
        np.testing.assert_allclose(fast.uv, full.uv, atol=1e-9)
        np.testing.assert_allclose(fast.cov, full.cov, rtol=1e-6, atol=1e-15)
        assert sorted(full.rejected_reason) == sorted(fast.rejected_reason + ("not found",))  # + the bare-metal one
        assert fast.rejected_reason == () if n_found else fast.rejected_reason == ("blurred",) * 16


def test_predicted_normals_pick_the_plane_solution_in_tracking_mode():
    """40 px, 45°, defocused, textured: the pencil cannot always tell the two plane solutions apart
    (they are 2 × 0.007 px apart); a predicted normal 3° off can. Tracking with it is unbiased."""
    intr = crop_camera(1500.0, size=700)
    rng = np.random.default_rng(40)
    uv = np.array([[130.0 + 145 * i, 130.0 + 145 * j] for i in range(4) for j in range(4)]) + rng.uniform(-8, 8, (16, 2))
    e_with, e_without, sig, e_lat, sig_lat = [], [], [], [], []
    for s in range(3):
        P, n, D = markers_at(intr, uv, 40.0, 45.0, dz=0.04, rng=50 + s)
        fr = render_frame(intr, P, n, D, rng=60 + s, optics=OPTICS)
        pred = fr.truth.uv + rng.normal(0, 1.5, fr.truth.uv.shape)
        off = np.array([matrix_from_rotvec(rng.normal(0, np.deg2rad(3.0) / np.sqrt(2), 3)) @ m for m in n])
        every = DetectorConfig(track_sampling_px=None)
        a = track_markers(fr.image, pred, search_px=5.0, diameter_px=40.0, intrinsics=intr, normals=off, config=every)
        b = track_markers(fr.image, pred, search_px=5.0, diameter_px=40.0, intrinsics=intr, config=every)
        c = track_markers(fr.image, pred, search_px=5.0, diameter_px=40.0, intrinsics=intr, normals=off)  # default
        assert len(a) == len(b) == len(c) == 16
        e_with.append(a.uv - fr.truth.uv), e_without.append(b.uv - fr.truth.uv), sig.append(a.sigma_px)
        e_lat.append(c.uv - fr.truth.uv), sig_lat.append(c.sigma_px)
    rw, ro, rl = (np.sqrt(np.mean(np.concatenate(e) ** 2)) for e in (e_with, e_without, e_lat))
    assert rw < 0.004 and rw < ro, (rw, ro)  # measured 0.0020 and 0.0041
    # reported σ consistent with the error: conservative here (measured 0.48), because the χ² of the Gaussian
    # edge model on the pill-box defocus inflates it; never optimistic beyond the 48-sample scatter
    assert 0.4 < rw / np.sqrt(np.mean(np.concatenate(sig) ** 2)) < 1.25
    # By default these disks (~34 px across) are measured on every 2nd row and column (a quarter of the
    # pixels): error and σ both about double (measured 0.0043 px, ratio 0.54), still unbiased.
    assert rl < 0.0065 and 1.5 < rl / rw < 2.6, (rl, rw)
    assert 0.4 < rl / np.sqrt(np.mean(np.concatenate(sig_lat) ** 2)) < 1.25
    assert abs(np.mean(np.concatenate(e_lat))) < 3 * rl / np.sqrt(96)
    with pytest.raises(ShapeError, match="normals"):
        track_markers(fr.image, pred, diameter_px=40.0, intrinsics=intr, normals=np.zeros((3, 3)))


def test_the_textured_outer_fit_chooses_the_plane_solution_in_full_frames():
    """40 px, 45°, defocused, on textured metal, no predicted normals: the gradient fit of the outer edge is
    pulled by the texture and picks the wrong plane solution of the inner cone for some markers (errors of
    ~2 × the 0.007 px bias); the outer intensity fit with the metal modelled (the default) picks the right
    one for all, as the markers' true normals do."""
    intr = crop_camera(1500.0, size=700)
    rng = np.random.default_rng(41)
    uv = np.array([[130.0 + 145 * i, 130.0 + 145 * j] for i in range(4) for j in range(4)]) + rng.uniform(-8, 8, (16, 2))
    err = {"default": [], "gradient": [], "normals": []}
    for s in range(3):
        P, n, D = markers_at(intr, uv, 40.0, 45.0, dz=0.04, rng=70 + s)
        fr = render_frame(intr, P, n, D, rng=80 + s, optics=OPTICS)
        for key, res in (("default", detect_markers(fr.image, intrinsics=intr)),
                         ("gradient", detect_markers(fr.image, intrinsics=intr, config=DetectorConfig(outer_fit_harmonics=None))),
                         ("normals", track_markers(fr.image, fr.truth.uv, search_px=3.0, diameter_px=40.0, intrinsics=intr,
                                                   normals=n, config=DetectorConfig(track_sampling_px=None)))):
            j, d = _nearest(res, fr.truth.uv)
            assert len(res) == 16 and np.all(d < 0.5)
            err[key].append(res.uv[j] - fr.truth.uv)
    e = {k: np.concatenate(v) for k, v in err.items()}
    r = {k: float(np.sqrt(np.mean(v**2))) for k, v in e.items()}
    # the same solution as the true normals (the other one is ~0.014 px away) for all markers but at most one
    # (measured: 47 of 48 within 2e-4 px, one leaning 0.006 px; the gradient fit: 5 off by more than 0.004
    # px), RMS 0.0024 px default, 0.0023 normals, 0.0045 gradient with errors up to 0.018 px
    off = {k: int(np.count_nonzero(np.linalg.norm(e[k] - e["normals"], axis=1) > 0.004)) for k in ("default", "gradient")}
    assert off["default"] <= 1 and off["gradient"] >= 3, off
    assert r["default"] < 1.15 * r["normals"] and r["gradient"] > 1.4 * r["default"], r
