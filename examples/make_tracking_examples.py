"""Write examples/rig_two_camera.toml and examples/detections_two_camera.json (fixed seed).

The rig is seed 000's stereo pair (``finepose.camera.two_camera_rig``), written as the
*estimated* calibration (the true rig perturbed by ``CalibrationError()``); the detections
are simulated with the true rig for a 100 × 75 × 10 mm plate with 20 markers near the
workspace centre, including spurious blobs. Try::

    finepose rig show examples/rig_two_camera.toml
    finepose triangulate examples/rig_two_camera.toml examples/detections_two_camera.json --json

Run ``python examples/make_tracking_examples.py`` to regenerate them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from finepose.camera import CalibrationError, DetectionNoise, perturb_rig, plate_markers, simulate_detections, two_camera_rig
from finepose.geometry import apply, transform_from_rotvec

SEED = 20240604


def main() -> None:
    here = Path(__file__).resolve().parent
    rng = np.random.default_rng(SEED)
    true_rig = two_camera_rig()
    P_sample, normals, diameters = plate_markers(20, rng=rng)
    T_rig_sample = transform_from_rotvec([0.06, -0.04, 0.3], [0.004, -0.002, 0.003])
    sim = simulate_detections(
        true_rig,
        apply(T_rig_sample, P_sample),
        normals @ T_rig_sample[:3, :3].T,
        diameters,
        rng=rng,
        noise=DetectionNoise(spurious_per_image=2.0),
    )
    est_rig = perturb_rig(true_rig, CalibrationError(), rng=rng)
    est_rig.save(here / "rig_two_camera.toml")
    sim.detections.save(here / "detections_two_camera.json", rig_name=est_rig.name)
    print(f"wrote rig_two_camera.toml and detections_two_camera.json ({sim.detections.counts} detections per camera)")


if __name__ == "__main__":
    main()
