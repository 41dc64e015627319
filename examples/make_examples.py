"""Generate the example sample files in this folder (fixed seed, so reruns give the same files).

    python examples/make_examples.py [--out DIR]

Files written:

* ``plate_reference.txt`` — reference marker set of a 100 x 75 x 10 mm welded
  plate: 15 markers in an irregular layout, 12 on the top face and 3 on side
  faces, as a structured-light scan would export them (``id x y z``, mm,
  rounded to 1 um). Sample frame: origin at a plate corner, x along the 100 mm
  edge, y along the 75 mm edge, z through the 10 mm thickness (top face z = 10 mm).
* ``plate_measured.txt`` — the same plate seen by the camera rig: points in
  the ``cam`` frame (OpenCV axes, ~1 m in front of the camera), 3 markers
  missing (occluded), 2 spurious points (reflections near the plate), rows
  shuffled, isotropic Gaussian localisation noise of 10 um standard deviation
  per axis (the scale of the reference-scan error that DESIGN.md quotes,
  5-15 um; it is an example, not a calibrated error model). The header
  comments record the true ``T_cam_sample`` and which row is which marker.
* ``plate.fiducial``, ``plate.measurement``, ``plate.vecs`` — the same plate
  as a SScanSS 2 task: the markers as fiducials (marker M15 disabled), five
  measurement points along the weld line at mid-thickness, and strain
  directions for a two-detector instrument in two alignments (+X/-Z, then +Y/-Z).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from finepose.geometry import apply, matrix_from_rotvec, transform_from
from finepose.sample import (
    MarkerSet,
    MeasurementPoints,
    write_fiducials,
    write_measurement_points,
    write_points,
    write_vectors,
)
from finepose.utils import as_rng

SEED = 20240611
PLATE_MM = (100.0, 75.0, 10.0)
NOISE_SIGMA_M = 10e-6  # per-axis standard deviation of the measured points
N_TOP, N_SIDE = 12, 3
N_MISSING, N_SPURIOUS = 3, 2


def _plate_markers(rng) -> MarkerSet:
    """15 markers with >= 8 mm spacing, 1.5 mm from edges, rounded to 1 um (as the scanner export)."""
    Lx, Ly, Lz = (v / 1000.0 for v in PLATE_MM)
    margin, spacing = 1.5e-3, 8e-3
    pts, normals = [], []

    def far_enough(p):
        return all(np.linalg.norm(p - q) >= spacing for q in pts)

    while len(pts) < N_TOP:  # top face z = Lz
        p = np.array([rng.uniform(margin, Lx - margin), rng.uniform(margin, Ly - margin), Lz])
        if far_enough(p):
            pts.append(p)
            normals.append([0.0, 0.0, 1.0])
    side_faces = [  # (fixed coordinate index, value, normal)
        (1, 0.0, [0.0, -1.0, 0.0]),  # front face y = 0
        (1, 0.0, [0.0, -1.0, 0.0]),
        (0, Lx, [1.0, 0.0, 0.0]),  # right face x = 100 mm
    ]
    for axis, value, n in side_faces:
        while True:
            p = np.array([rng.uniform(margin, Lx - margin), rng.uniform(margin, Ly - margin), 0.0])
            p[axis] = value
            p[2] = rng.uniform(2.5e-3, Lz - 2.5e-3)
            if far_enough(p):
                pts.append(p)
                normals.append(n)
                break
    P = np.round(np.array(pts), 6)  # 1 um
    ids = np.array([f"M{i + 1:02d}" for i in range(len(P))])
    return MarkerSet(P, ids=ids, normals=np.array(normals))


def _camera_pose() -> np.ndarray:
    """T_cam_sample: plate ~1 m in front of the camera, top face tilted ~25 deg towards it."""
    # Flip the sample so that its +z (top-face normal) points back at the camera (-z_cam), then tilt.
    R_flip = matrix_from_rotvec([np.pi, 0.0, 0.0])
    R_tilt = matrix_from_rotvec([np.deg2rad(25.0), np.deg2rad(-10.0), np.deg2rad(35.0)])
    centre_sample = np.array(PLATE_MM) / 2000.0
    R = R_tilt @ R_flip
    t = np.array([0.020, -0.015, 1.000]) - R @ centre_sample
    return transform_from(R, t)


def make_plate_example(rng=SEED) -> dict:
    """Build the example data in memory.

    Returns
    -------
    dict with keys
        ``reference`` (MarkerSet, sample frame, m), ``measured`` ((M, 3) cam frame, m),
        ``T_cam_sample`` ((4, 4)), ``truth`` ((M,) str: the marker id of each measured
        row, or ``"spurious"``), ``measurement`` (MeasurementPoints with vectors).
    """
    rng = as_rng(rng)
    ref = _plate_markers(rng)
    T_cam_sample = _camera_pose()
    seen = np.sort(rng.choice(len(ref), size=len(ref) - N_MISSING, replace=False))
    Lx, Ly, Lz = (v / 1000.0 for v in PLATE_MM)
    spurious_sample = rng.uniform([-0.01, -0.01, Lz], [Lx + 0.01, Ly + 0.01, Lz + 0.005], (N_SPURIOUS, 3))
    P_cam = apply(T_cam_sample, ref.P_sample[seen]) + rng.normal(0.0, NOISE_SIGMA_M, (len(seen), 3))
    Q = np.vstack([P_cam, apply(T_cam_sample, spurious_sample)])
    truth = np.array(list(ref.ids[seen]) + ["spurious"] * N_SPURIOUS)
    order = rng.permutation(len(Q))
    Q = np.round(Q[order], 7)  # 0.1 um
    truth = truth[order]

    x_mm = np.linspace(20.0, 80.0, 5)
    points = np.stack([x_mm, np.full(5, 37.5), np.full(5, 5.0)], axis=1) / 1000.0
    a1 = np.tile([1.0, 0.0, 0.0, 0.0, 0.0, -1.0], (5, 1))  # detector 1 +X, detector 2 -Z
    a2 = np.tile([0.0, 1.0, 0.0, 0.0, 0.0, -1.0], (5, 1))  # secondary alignment: +Y, -Z
    task = MeasurementPoints(points, vectors=np.stack([a1, a2]))
    return {"reference": ref, "measured": Q, "T_cam_sample": T_cam_sample, "truth": truth, "measurement": task}


def write_examples(out_dir) -> list[Path]:
    """Write every example file into ``out_dir``; returns the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ex = make_plate_example()
    ref, T = ex["reference"], ex["T_cam_sample"]
    paths = [out / n for n in ("plate_reference.txt", "plate_measured.txt", "plate.fiducial", "plate.measurement", "plate.vecs")]
    write_points(
        paths[0],
        MarkerSet(ref.P_sample, ids=ref.ids),
        comments=[
            f"example: {PLATE_MM[0]:g} x {PLATE_MM[1]:g} x {PLATE_MM[2]:g} mm plate, top face z = {PLATE_MM[2]:g} mm,",
            "rounded to 1 um; generated by examples/make_examples.py",
        ],
    )
    rows = [" ".join(f"{v:.12f}" for v in T[i, :3]) + f" {T[i, 3] * 1000:.9f}" for i in range(3)]
    write_points(
        paths[1],
        ex["measured"],
        frame="cam",
        comments=[
            f"example measurement of plate_reference.txt: {N_MISSING} markers missing, {N_SPURIOUS} spurious points,",
            f"Gaussian noise {NOISE_SIGMA_M * 1e6:g} um per axis, rows shuffled; generated by examples/make_examples.py",
            "truth T_cam_sample (rotation | translation_mm):",
            *[f"  {r}" for r in rows],
            "truth rows: " + " ".join(ex["truth"].tolist()),
        ],
    )
    enabled = np.ones(len(ref), dtype=bool)
    enabled[-1] = False
    write_fiducials(paths[2], ref, enabled=enabled)
    write_measurement_points(paths[3], ex["measurement"])
    write_vectors(paths[4], ex["measurement"])
    return paths


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent), help="output folder (default: examples/)")
    args = parser.parse_args(argv)
    for p in write_examples(args.out):
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
