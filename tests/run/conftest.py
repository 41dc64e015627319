"""Shared twin set-up of the run tests: a fast scene (8 single-frame calibration poses, a camera
stand drifting 60 µm/h so the gauge checks have something to see) and small plans built from it."""

from __future__ import annotations

import json

import pytest

SCENE_TOML = """
[rig]
drift_um_per_h = [36.0, -30.0, 36.0]
drift_deg_per_h = [0.0, 0.0, 0.002]
[calibration]
poses = 8
frames = 1
rig_refinement = "none"   # fast: no turned poses (their journal traffic moves where the disk-full test's limit bites)
"""


@pytest.fixture(autouse=True)
def _twin_state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FINEPOSE_TWIN_STATE_DIR", str(tmp_path))


@pytest.fixture(scope="session")
def scene_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("scene") / "fast.toml"
    p.write_text(SCENE_TOML, encoding="utf-8")
    return p


@pytest.fixture(scope="session")
def twin_scene(scene_file):
    from finepose.sim.scene import Scene, load_scene_config

    return Scene(load_scene_config(scene_file), seed=0)


@pytest.fixture(scope="session")
def plan_dict(twin_scene):
    """7 points: point 2 disabled, point 5 infeasible in the plan, 5 to measure; waypoints on
    every second transition."""
    from finepose.run.twin import make_twin_plan

    return make_twin_plan(twin_scene, 7, rng=3, disabled=(2,), infeasible=(5,), waypoint_every=2)


@pytest.fixture
def plan_file(tmp_path, plan_dict):
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(plan_dict), encoding="utf-8")
    return p
