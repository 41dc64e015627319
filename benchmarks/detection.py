"""CCC marker detection on rendered 20 MP frames: finepose.markers against cv2.SimpleBlobDetector.

Run ``python benchmarks/detection.py [--quick] [--seed N] [--timing] [--baseline SRC]``. Every scene is a rendered
5472×3648 frame (seed-000 camera of ``two_camera_rig``: 50 mm lens, 2.4 µm pixels,
f/5.6, mild barrel distortion) with 20 markers of one apparent size on a textured
metal background with ~25 specular highlights, EMVA 1288 sensor noise at the
nominal IMX183-class parameters. Markers are flat (facing the camera) or tilted
45°; sharp (at the focus distance) or defocused (40 mm behind it: a 5.3 px blur
circle, seed 000's 40 mm cube). Errors are against the exact projected centre.

Both detectors run in this process on one core (``cv2.setNumThreads(1)``).

``--baseline SRC`` (with ``--timing``): also time the detector of another source tree (e.g. a checkout
of main: ``--baseline /path/to/main/src``), imported in this process under another name, in turns with
this tree's, and print the ratio; on a loaded machine only a same-process ratio means anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import os
import sys
import time

if "--baseline" in sys.argv and "NUMBA_CACHE_DIR" not in os.environ:
    # numba caches a kernel with the name of the module that compiled it: the baseline, imported under another
    # name than its own tree's, keeps its compiled kernels apart (set before numba is imported)
    import tempfile

    os.environ["NUMBA_CACHE_DIR"] = os.path.join(tempfile.gettempdir(), "finepose-baseline-numba")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from finepose.camera import two_camera_rig, unproject
from finepose.geometry import matrix_from_rotvec
from finepose.markers.detect import DetectorConfig, detect_markers, track_markers
from finepose.markers.render import SceneModel, render_frame

SIZES_PX = (10, 20, 40, 80)


def scene(cam, size_px, tilt_deg, dz_m, rng, n=20):
    intr = cam.intrinsics
    gu, gv = np.meshgrid(np.linspace(500, intr.width - 500, 5), np.linspace(450, intr.height - 450, 4))
    uv = np.c_[gu.ravel(), gv.ravel()][:n] + rng.uniform(-200, 200, (n, 2))
    xy = unproject(intr, uv)
    d = np.c_[xy, np.ones(n)]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = cam.optics.focus_distance_m + dz_m
    P = d * R
    nrm = -d.copy()
    for i in range(n):
        ax = np.cross(nrm[i], rng.normal(size=3))
        ax /= np.linalg.norm(ax)
        nrm[i] = matrix_from_rotvec(ax * np.deg2rad(tilt_deg)) @ nrm[i]
    D = np.full(n, size_px * cam.optics.pixel_size_m * R / cam.optics.focal_length_m)
    return P, nrm, D


def blob_detector(size_px):
    p = cv2.SimpleBlobDetector_Params()
    p.blobColor = 255  # the bright disk
    p.minThreshold, p.maxThreshold, p.thresholdStep = 20, 240, 10
    p.minRepeatability = 2
    p.minDistBetweenBlobs = max(3.0, 0.5 * size_px)
    p.filterByArea = True
    p.minArea = float(np.pi * (0.3 * size_px) ** 2)
    p.maxArea = float(np.pi * (0.8 * size_px) ** 2)
    p.filterByCircularity, p.minCircularity = True, 0.6
    p.filterByInertia, p.minInertiaRatio = True, 0.4
    p.filterByConvexity, p.minConvexity = True, 0.9
    return cv2.SimpleBlobDetector_create(p)


def match(found_uv, truth_uv, radius):
    """Nearest found point to each truth within radius -> (errors (k, 2), matched truth mask, false count)."""
    if len(found_uv) == 0:
        return np.zeros((0, 2)), np.zeros(len(truth_uv), bool), 0
    d = np.linalg.norm(found_uv[:, None] - truth_uv[None], axis=2)
    j = d.argmin(axis=0)
    ok = d[j, np.arange(len(truth_uv))] < radius
    used = np.zeros(len(found_uv), bool)
    used[j[ok]] = True
    near_any = d.min(axis=1) < radius
    return found_uv[j[ok]] - truth_uv[ok], ok, int(np.count_nonzero(~near_any))


def z_scores(res, truth_uv, radius):
    """(error / reported σ) per axis ``(k, 2)`` of the detections in ``res`` nearest each truth within radius."""
    if len(res) == 0:
        return np.zeros((0, 2))
    d = np.linalg.norm(res.uv[:, None] - truth_uv[None], axis=2)
    j = d.argmin(axis=0)
    ok = d[j, np.arange(len(truth_uv))] < radius
    sig = np.sqrt(np.diagonal(res.cov, axis1=1, axis2=2))[j[ok]]
    return (res.uv[j[ok]] - truth_uv[ok]) / sig


def zrms(z):
    return np.sqrt(np.mean(z**2, axis=0)) if len(z) else np.full(2, np.nan)


def rms(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)) / 2)) if len(e) else float("nan")


def load_baseline(src: str):
    """``markers.detect`` and ``camera.Intrinsics`` of the finepose package under ``src`` (a ``src`` directory),
    imported as ``finepose_baseline`` (its relative imports stay inside it)."""
    pkg = os.path.join(src, "finepose")
    if not os.path.isfile(os.path.join(pkg, "__init__.py")):
        raise SystemExit(f"--baseline: no finepose package under {src!r} (give the tree's src directory)")
    spec = importlib.util.spec_from_file_location("finepose_baseline", os.path.join(pkg, "__init__.py"),
                                                  submodule_search_locations=[pkg])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["finepose_baseline"] = mod
    spec.loader.exec_module(mod)
    return importlib.import_module("finepose_baseline.markers.detect"), importlib.import_module("finepose_baseline.camera").Intrinsics


def timing_vs_baseline(cam, rng, src: str, rounds: int = 15) -> int:
    """Minimum over ``rounds`` calls of this tree's detector and the baseline's, in turns on the same frame
    (45°, defocused, predicted normals; full frame: ``rounds // 5`` calls), and their ratio."""
    base, base_intr = load_baseline(src)
    intr = cam.intrinsics
    intr_b = base_intr(**{f.name: getattr(intr, f.name) for f in dataclasses.fields(intr)})
    warm = render_frame(cam, *scene(cam, 20, 45, 0.0, np.random.default_rng(123), n=2), rng=np.random.default_rng(124))
    base.detect_markers(warm.image, intrinsics=intr_b)
    base.track_markers(warm.image, warm.truth.uv, diameter_px=warm.truth.diameter_px, intrinsics=intr_b)
    print("# minimum time per call, ms (one core; 20 markers, 45 deg, 40 mm defocus, predicted normals): wall clock and")
    print("# CPU time of this process (steadier when other processes share the cores); ratio = this tree / baseline")
    print(f"# baseline {src}; in turns: tracking {rounds} rounds, full frame {max(1, rounds // 5)}")
    print(f"{'size':>5} | {'track':>7} {'base':>7} {'ratio':>6} | {'cpu':>7} {'base':>7} {'ratio':>6} | "
          f"{'full':>7} {'base':>7} {'ratio':>6} | {'cpu':>7} {'base':>7} {'ratio':>6}")
    for size in SIZES_PX:
        P, nrm, D = scene(cam, size, 45, 0.04 if size > 10 else 0.0, rng)
        fr = render_frame(cam, P, nrm, D, rng=rng)
        pred = fr.truth.uv + rng.normal(0, 2.0, fr.truth.uv.shape)
        t = {k: [] for k in ("tn", "tb", "fn", "fb")}
        c = {k: [] for k in t}

        def once(key, f):
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            t[key].append(1e3 * (time.perf_counter() - t0))
            c[key].append(1e3 * (time.process_time() - c0))

        ours = sys.modules[track_markers.__module__]
        for r in range(rounds):
            for key, mod, ii in (("tn", ours, intr), ("tb", base, intr_b)):
                once(key, lambda: mod.track_markers(fr.image, pred, search_px=8.0, diameter_px=fr.truth.diameter_px,
                                                    intrinsics=ii, normals=nrm))
            if r < max(1, rounds // 5):
                once("fn", lambda: detect_markers(fr.image, intrinsics=intr))
                once("fb", lambda: base.detect_markers(fr.image, intrinsics=intr_b))
        row = []
        for a, b in (("tn", "tb"), ("fn", "fb")):
            for d in (t, c):
                x, y = min(d[a]), min(d[b])
                row.append(f"{x:7.1f} {y:7.1f} {x / y:6.2f}")
        print(f"{size:>5} | " + " | ".join(row))
    return 0


def timing(cam, rng) -> int:
    """Minimum over repeated calls (15 tracking, 3 full-frame) on one frame per size, 45°, defocused: the
    default detector; tracking on every pixel (``track_sampling_px=None``); the pre-intensity-fit default
    (pencil centre, no intensity fit, every pixel); full frame without the outer edge's intensity fit
    (``outer_fit_harmonics=None``); the blob detector."""
    intr = cam.intrinsics
    every = DetectorConfig(track_sampling_px=None)
    prev = DetectorConfig(bias_correction="pole", intensity_fit=False, track_sampling_px=None)
    grad = DetectorConfig(outer_fit_harmonics=None)
    print("# minimum wall-clock time per call, ms (one core: OpenCV on 1 thread, no BLAS; 20 markers, 45 deg, 40 mm defocus;")
    print("# tracking with predicted normals, its three configurations in turns, 15 rounds; median: the default's median)")
    print("# track: default; all px: track_sampling_px=None; prev: pencil centre, no intensity fit, every pixel;")
    print("# full grad: full frame with the outer edge's gradient fit choosing the cone solution (outer_fit_harmonics=None)")
    print(f"{'size':>5} | {'track':>7} {'median':>6} {'all px':>7} {'ratio':>6} {'prev':>7} {'ratio':>6} | {'full':>7} {'prev':>7} {'ratio':>6} "
          f"{'grad':>7} {'ratio':>6} | {'blob':>7}")
    for size in SIZES_PX:
        P, nrm, D = scene(cam, size, 45, 0.04 if size > 10 else 0.0, rng)
        fr = render_frame(cam, P, nrm, D, rng=rng)
        pred = fr.truth.uv + rng.normal(0, 2.0, fr.truth.uv.shape)
        img8 = (fr.image >> 4).astype(np.uint8)
        bd = blob_detector(size)

        def best(f, k):
            ts = []
            for _ in range(k):
                t0 = time.perf_counter()
                f()
                ts.append(time.perf_counter() - t0)
            return 1e3 * min(ts)

        # the three tracking configurations in turns (15 rounds), so that load changes hit them alike
        cfgs, t_tr = (DetectorConfig(), every, prev), [[], [], []]
        for _ in range(15):
            for cfg, ts in zip(cfgs, t_tr):
                ts.append(best(lambda: track_markers(fr.image, pred, search_px=8.0, diameter_px=fr.truth.diameter_px,
                                                     intrinsics=intr, normals=nrm, config=cfg), 1))
        tr, ta, tp = (min(ts) for ts in t_tr)
        t_med = float(np.median(t_tr[0]))
        # the full-frame configurations in turns too (3 rounds)
        fcfg, t_ff = (DetectorConfig(), prev, grad), [[], [], []]
        for _ in range(3):
            for cfg, ts in zip(fcfg, t_ff):
                ts.append(best(lambda: detect_markers(fr.image, intrinsics=intr, config=cfg), 1))
        ff, fp, fg = (min(ts) for ts in t_ff)
        tb = best(lambda: bd.detect(img8), 3)
        print(f"{size:>5} | {tr:7.1f} {t_med:6.1f} {ta:7.1f} {tr / ta:6.2f} {tp:7.1f} {tr / tp:6.2f} | {ff:7.1f} {fp:7.1f} "
              f"{ff / fp:6.2f} {fg:7.1f} {ff / fg:6.2f} | {tb:7.0f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="one frame per scene, fewer bias markers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timing", action="store_true",
                    help="only times: minimum of repeated calls per marker size (steadier on a shared machine)")
    ap.add_argument("--baseline", metavar="SRC",
                    help="with --timing: time the finepose under SRC (a src directory, e.g. main's) in turns, print the ratio")
    ap.add_argument("--rounds", type=int, default=15, help="with --baseline: calls per detector and size (default 15)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    rng = np.random.default_rng(args.seed)
    cam = two_camera_rig()[0]
    intr = cam.intrinsics
    # Compile (or load from numba's disk cache) the detector's kernels before anything is timed.
    warm = render_frame(cam, *scene(cam, 20, 45, 0.0, np.random.default_rng(123), n=2), rng=np.random.default_rng(124))
    detect_markers(warm.image, intrinsics=intr)
    track_markers(warm.image, warm.truth.uv, diameter_px=warm.truth.diameter_px, intrinsics=intr)
    if args.timing and args.baseline:
        return timing_vs_baseline(cam, rng, args.baseline, args.rounds)
    if args.timing:
        return timing(cam, rng)
    frames = 1 if args.quick else 3
    print(f"# detection benchmark: {intr.width}x{intr.height} px, 20 markers per frame, {frames} frame(s) per scene, one core")
    print("# RMS = per-axis centre error RMS vs exact projected centre (px); det = detected/visible; false = detections on no marker")
    print("# z u/v = RMS of (error / reported σ) per axis, full frame (1 if the reported σ is right); z trk = the same, tracking")
    hdr = (f"{'size':>5} {'tilt':>4} {'focus':>8} | {'ours rms':>9} {'det':>6} {'false':>5} {'z u':>5} {'z v':>5} {'z trk':>5} "
           f"{'t_full ms':>9} {'t_track ms':>10} "
           f"| {'blob rms':>9} {'det':>6} {'false':>5} {'t ms':>7} | {'blob/ours':>9} | rejected")
    print(hdr)
    print("-" * len(hdr))
    summary = []
    all_o, all_b, all_z = [], [], []  # errors of every scene, for the pooled ratio; z-scores
    for size in SIZES_PX:
        for tilt in (0, 45):
            for focus, dz in (("sharp", 0.0), ("defocus", 0.04)):
                e_o, e_b, e_t, z_o, z_t = [], [], [], [], []
                det_o = det_b = vis = false_o = false_b = 0
                t_o = t_b = t_t = 0.0
                reasons = {}
                blur = 0.0
                for _ in range(frames):
                    P, nrm, D = scene(cam, size, tilt, dz, rng)
                    fr = render_frame(cam, P, nrm, D, rng=rng)
                    tr = fr.truth.uv
                    blur = float(np.median(fr.truth.blur_px))
                    vis += len(tr)
                    t0 = time.perf_counter()
                    res = detect_markers(fr.image, intrinsics=intr)
                    t_o += time.perf_counter() - t0
                    e, ok, fa = match(res.uv, tr, 0.5 * size)
                    e_o.append(e)
                    z_o.append(z_scores(res, tr, 0.5 * size))
                    for r in res.rejected_reason:
                        reasons[r] = reasons.get(r, 0) + 1
                    det_o += int(ok.sum())
                    false_o += fa
                    pred = tr + rng.normal(0, 2.0, tr.shape)
                    # the tracker's pose prediction gives the marker normals to a few degrees (here 3° RMS)
                    pn = np.array([matrix_from_rotvec(rng.normal(0, np.deg2rad(3.0) / np.sqrt(2), 3)) @ m for m in nrm])
                    t0 = time.perf_counter()
                    rt = track_markers(fr.image, pred, search_px=8.0, diameter_px=fr.truth.diameter_px, intrinsics=intr,
                                       normals=pn)
                    t_t += time.perf_counter() - t0
                    e_t.append(match(rt.uv, tr, 0.5 * size)[0])
                    z_t.append(z_scores(rt, tr, 0.5 * size))
                    img8 = (fr.image >> 4).astype(np.uint8)
                    bd = blob_detector(size)
                    t0 = time.perf_counter()
                    kps = bd.detect(img8)
                    t_b += time.perf_counter() - t0
                    buv = np.array([k.pt for k in kps]).reshape(-1, 2)
                    e, ok, fa = match(buv, tr, 0.5 * size)
                    e_b.append(e)
                    det_b += int(ok.sum())
                    false_b += fa
                ro, rb = rms(np.concatenate(e_o)), rms(np.concatenate(e_b))
                all_o.extend(e_o), all_b.extend(e_b)
                rs = ", ".join(f"{k}:{v}" for k, v in sorted(reasons.items()))
                zo, zt = zrms(np.concatenate(z_o)), zrms(np.concatenate(z_t))
                all_z.append(np.concatenate(z_o))
                print(f"{size:>5} {tilt:>4} {focus:>8} | {ro:9.4f} {det_o:>3}/{vis:<2} {false_o:>5} {zo[0]:5.2f} {zo[1]:5.2f} "
                      f"{np.sqrt(np.mean(zt**2)):5.2f} {1e3 * t_o / frames:9.1f} "
                      f"{1e3 * t_t / frames:10.1f} | {rb:9.4f} {det_b:>3}/{vis:<2} {false_b:>5} {1e3 * t_b / frames:7.0f} | "
                      f"{rb / ro if ro > 0 else float('nan'):9.1f} | {rs}")
                summary.append((size, tilt, focus, ro, rb, det_o, det_b, vis, false_o, false_b, t_o / frames, t_t / frames, blur,
                                rms(np.concatenate(e_t))))
    # Perspective bias: noise-free, plain background, 45° tilt, with and without the pencil-pole correction.
    print()
    print("# perspective bias at 45 deg tilt: noise-free frames, plain background (no texture, no highlights), sharp")
    print("# cone = the default (inner conic's calibrated cone, branch by the pencil, intensity fit); pole = pencil of both conics")
    print(f"{'size':>5} | {'uncorrected rms':>15} {'max':>7} | {'cone rms':>9} {'max':>7} | {'pole rms':>9} {'max':>7} | {'r2 rms':>9} | {'exact bias rms':>14}")
    plain = SceneModel(texture_contrast=0.0, highlights=0.0)
    for size in SIZES_PX:
        P, nrm, D = scene(cam, size, 45, 0.0, rng)
        fr = render_frame(cam, P, nrm, D, rng=rng, noise=False, scene=plain)
        tr = fr.truth.uv
        out = []
        for mode in ("none", "cone", "pole", "r2"):
            res = detect_markers(fr.image, intrinsics=intr, config=DetectorConfig(bias_correction=mode))
            e, ok, _ = match(res.uv, tr, 0.5 * size)
            out.append((rms(e), float(np.max(np.linalg.norm(e, axis=1))) if len(e) else float("nan")))
        eb = fr.truth.ellipse_uv - tr
        print(f"{size:>5} | {out[0][0]:15.4f} {out[0][1]:7.4f} | {out[1][0]:9.4f} {out[1][1]:7.4f} | {out[2][0]:9.4f} {out[2][1]:7.4f} | "
              f"{out[3][0]:9.4f} | {rms(eb):14.4f}")
    print()
    print("# summary (markers >= 20 px)")
    big = [s for s in summary if s[0] >= 20]
    worst = max(s[3] for s in big)
    ratios = [s[4] / s[3] for s in summary if np.isfinite(s[3]) and np.isfinite(s[4]) and s[3] > 0]
    print(f"worst ours rms (>= 20 px): {worst:.4f} px (goal <= 0.02)")
    print(f"blob/ours rms ratio: min {min(ratios):.1f}, median {np.median(ratios):.1f} (goal >= 3); "
          f"pooled over all scenes {rms(np.concatenate(all_b)) / rms(np.concatenate(all_o)):.1f}")
    print(f"full-frame time: max {1e3 * max(s[10] for s in summary):.0f} ms, median {1e3 * np.median([s[10] for s in summary]):.0f} ms (goal <= 200)")
    print(f"tracking time (20 markers): max {1e3 * max(s[11] for s in summary):.1f} ms, median {1e3 * np.median([s[11] for s in summary]):.1f} ms (goal <= 10)")
    per_size = ", ".join(f"{sz} px {1e3 * np.median([s[11] for s in summary if s[0] == sz]):.1f} ms" for sz in SIZES_PX)
    print(f"tracking time (20 markers) median per marker size: {per_size}")
    print(f"false detections: ours {sum(s[8] for s in summary)}, blob {sum(s[9] for s in summary)}")
    z = np.concatenate(all_z)
    print(f"z (error / reported σ) over every full-frame detection: RMS u {zrms(z)[0]:.2f}, v {zrms(z)[1]:.2f}, "
          f"|z| max {np.abs(z).max():.1f}, beyond 5σ {int(np.sum(np.any(np.abs(z) > 5, axis=1)))} of {len(z)}")
    print("tracking mode with predicted normals (3 deg RMS), centre rms px: "
          + ", ".join(f"{s[0]}/{s[1]}/{s[2]} {s[13]:.4f}" for s in summary if np.isfinite(s[13])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
