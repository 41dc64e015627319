"""Multi-view correspondence over seeded random scenes (20 markers, spurious blobs, one-camera markers)."""

import numpy as np
import pytest

from finepose.camera import (
    CalibrationError,
    DetectionNoise,
    Detections,
    epipolar_distances,
    match_detections,
    perturb_rig,
    plate_markers,
    simulate_detections,
    six_camera_rig,
    two_camera_rig,
)
from finepose.camera.triangulation import normalized_observations
from finepose.geometry import apply, transform_from_rotvec

N_SINGLE, N_SPURIOUS = 3, 2


def plate_pose(rng, n_cameras):
    """A plate near the workspace centre facing the pair (2 cameras) or the (1, 1, 1) diagonal (6)."""
    if n_cameras == 2:
        rv = rng.normal(0, 0.15, 3)
    else:
        n = np.ones(3) / np.sqrt(3)
        ax = np.cross([0, 0, 1.0], n)
        rv = ax / np.linalg.norm(ax) * np.arccos(n[2]) + rng.normal(0, 0.1, 3)
    return transform_from_rotvec(rv, rng.uniform(-0.03, 0.03, 3))


def scene(seed, rig):
    """Detections with N_SINGLE markers kept in one camera only and N_SPURIOUS blobs per image."""
    rng = np.random.default_rng(seed)
    P_s, N_s, D = plate_markers(20, rng=rng)
    C = len(rig)
    T = plate_pose(rng, C)
    sim = simulate_detections(rig, apply(T, P_s), N_s @ T[:3, :3].T, D, rng=rng, noise=DetectionNoise(spurious_per_image=0))
    vis = sim.visible
    single = rng.choice(np.nonzero(vis.sum(0) >= 2)[0], N_SINGLE, replace=False)
    uvs, dias, marks = [], [], []
    for c in range(C):
        keep = np.ones(len(sim.marker[c]), bool)
        for s in single:
            if c != np.nonzero(vis[:, s])[0][0]:
                keep &= sim.marker[c] != s
        uv, d, m = sim.detections.uv[c][keep], sim.detections.diameter_px[c][keep], sim.marker[c][keep]
        if len(uv):
            sp = rng.uniform(uv.min(0), uv.max(0), (N_SPURIOUS, 2))
            sd = np.exp(rng.uniform(np.log(d.min()), np.log(d.max()), N_SPURIOUS))
            uv, d, m = np.r_[uv, sp], np.r_[d, sd], np.r_[m, -np.ones(N_SPURIOUS, int)]
        uvs.append(uv), dias.append(d), marks.append(m)
    det = Detections.from_arrays(rig.names, uvs, sigma_px=0.05, diameter_px=dias)
    est = perturb_rig(rig, CalibrationError(), rng=rng)
    truth = set(np.nonzero(vis.sum(0) >= 2)[0].tolist()) - set(single.tolist())
    return est, det, marks, truth, (T, P_s, N_s, D)


def score(corr, marks, truth):
    """(true markers missed, false tracks) of a correspondence."""
    got, false = set(), 0
    for tr in corr.tracks:
        ms = {int(marks[c][tr[c]]) for c in range(len(tr)) if tr[c] >= 0}
        if len(ms) == 1 and -1 not in ms:
            got |= ms
        else:
            false += 1
    return len(truth - got), false


def test_six_camera_rig_over_seeded_trials():
    rig = six_camera_rig()
    misses = falses = multi_false = 0
    for seed in range(40):
        est, det, marks, truth, _ = scene(seed, rig)
        corr = match_detections(est, det)
        miss, false = score(corr, marks, truth)
        misses += miss
        falses += false
        multi = corr.n_views >= 3
        _, mf = score(type(corr)(corr.tracks[multi], corr.n_views[multi], corr.cost[multi], corr.ambiguous[multi], ()), marks, set())
        multi_false += mf
        # Every rejected detection has a reason; one-camera markers and blobs are among them.
        assert all(r for _, _, r in corr.rejected)
    assert misses == 0
    assert multi_false == 0  # every track confirmed by >= 3 views is a true marker
    # Two-view tracks between a spurious blob and a one-camera marker cannot be told from
    # true ones by geometry; over 100 trials 2 had one (the tracker's registration removes them).
    assert falses <= 2


def test_two_camera_rig_over_seeded_trials():
    rig = two_camera_rig()
    bad_trials = 0
    for seed in range(40):
        est, det, marks, truth, _ = scene(seed, rig)
        corr = match_detections(est, det)
        miss, false = score(corr, marks, truth)
        bad_trials += (miss > 0) or (false > 0)
        # every one-camera marker and blob is rejected unless it found an accidental partner
        assert len(corr.rejected) >= N_SINGLE + 2 * N_SPURIOUS - 2 * false
    # Two views cannot resolve a detection near two epipolar lines when the markers'
    # sizes also agree; measured over 200 trials: 1.5 % lose a marker, 4.5 % keep a false
    # pair (docs/tracking.md). The tracker's registration removes the false pairs.
    assert bad_trials <= 4


def test_third_view_resolves_epipolar_ambiguity():
    # Two markers on the same epipolar line of the z pair: the z pair alone is ambiguous,
    # a third camera (x0) decides.
    rig = six_camera_rig()
    P = np.array([[-0.02, 0.0, 0.0], [0.02, 0.0, 0.01]])
    uv, vis = rig.project(P)
    assert vis.all()
    d_epi = epipolar_distances(rig, 0, 1, *[normalized_observations(rig, uv.transpose(1, 0, 2), np.ones((2, 6), bool))[0][:, c] for c in (0, 1)])
    assert d_epi[0, 1] < 0.5 and d_epi[1, 0] < 0.5  # cross pairs are within the epipolar gate
    sub = [0, 1, 2]
    det = Detections.from_arrays([rig.names[c] for c in sub], [uv[c][::-1] if c == 1 else uv[c] for c in sub], sigma_px=0.05)
    corr = match_detections(rig, det)
    assert corr.tracks.shape == (2, 6)
    for tr in corr.tracks:
        # camera 1 lists the markers in reverse order
        assert tr[0] == 1 - tr[1] and tr[2] == tr[0]
    # the pair alone: both assignments fit, the result is flagged ambiguous
    det2 = Detections.from_arrays(rig.names[:2], [uv[0], uv[1][::-1]], sigma_px=0.05)
    corr2 = match_detections(rig, det2)
    assert corr2.ambiguous.all()


def test_label_matching_and_errors():
    rig = two_camera_rig()
    P = np.array([[0.0, 0.0, 0.0], [0.01, 0.02, 0.0], [0.03, -0.01, 0.0]])
    uv, _ = rig.project(P)
    det = Detections.from_arrays(rig.names, [uv[0], uv[1][[2, 0]]], labels=[[5, 6, 7], [7, 5]])
    corr = match_detections(rig, det)
    np.testing.assert_array_equal(corr.tracks, [[0, 1], [2, 0]])
    assert corr.rejected == ((0, 1, "label seen by one camera only"),)
    with pytest.raises(Exception, match="does not have"):
        match_detections(rig, Detections.from_arrays(["camX"], [uv[0]]))
