"""The directions experiment's per-target uncertainty (docs/uncertainty.md): the same budget as the cube test."""

import numpy as np
import pytest

from finepose.experiments.directions import direction_targets, run_directions
from finepose.geometry import matrix_from_rotvec


def test_turned_targets_carry_the_budget_with_the_truth_beside_it():
    from finepose.sim.scene import Scene

    scene = Scene(seed=1)
    scene.calibrate()
    scene.calibrate_gauge_volume(frames=8)
    targets = [t for t in direction_targets(scene, tilts_deg=(0, 60), rotations_deg=(0, 120), n_random=0)
               if t.tilt_deg > 1][:2]
    rows = run_directions(scene, targets, controllers=("finepose",))["controllers"]["finepose"]["targets"]
    for r in rows:
        u = r["uncertainty"]
        assert np.linalg.norm(u["true_error_vector_um"]) == pytest.approx(r["error_um"], rel=1e-9)
        assert np.linalg.norm(u["true_angle_vector_deg"]) == pytest.approx(r["angle_error_deg"], rel=1e-6)
        # the estimate is the servo's measured error; the reported U95 is the budget's
        assert np.linalg.norm(u["position_estimate_um"]) == pytest.approx(r["measured_error_um"], rel=1e-6)
        assert u["position_U95_um"] > 0 and u["angle_U95_deg"] > 0
        # a turned target carries a calibration share in its angle budget (a few µrad for an untilted one: the
        # gauge measurement's rig error nearly cancels), as large as the image noise's (26.7 µrad against 32 µrad
        # at the first target; it dominated while the refined rig's frame was turned by the principal
        # point's split, docs/uncertainty.md); its position share is small since the rig refinement
        # calibrates with turned poses (docs/uncertainty.md, the refined rig's covariance)
        b = u["budget_sigma_deg"]
        assert 0.3 < b["tracker_systematic"] / b["tracker_random"] < 3.0
    # with a multi-orientation gauge calibration the budget does not apply: no uncertainty is reported
    from finepose.experiments.directions import GaugeCalibration

    gauge = GaugeCalibration(np.stack([np.eye(3), matrix_from_rotvec([0.0, 0.0, 0.5])]), np.zeros((2, 3)))
    rows = run_directions(scene, targets[:1], controllers=("finepose",), gauge=gauge)["controllers"]["finepose"]["targets"]
    assert rows[0]["uncertainty"] is None
