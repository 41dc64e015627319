"""The run in the twin: outcomes, truth, gauge re-checks against the twin's drift, stop and
resume, policies, the hook backend."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from finepose.run import Journal, RunConfig, check_journal, resume_run, start_run
from finepose.run.results import run_summary

DRIFT_UM_PER_H = float(np.linalg.norm([36.0, -30.0, 36.0]))


def _run(plan, tmp_path, scene_file, name="run.db", **kw):
    out, j = start_run(plan, tmp_path / name, scene_path=scene_file, **kw)
    pts = j.points()
    j.close()
    return out, pts


def test_run_measures_every_point_within_tolerance_and_rechecks_the_drifting_rig(tmp_path, plan_dict, scene_file,
                                                                                 twin_scene, monkeypatch):
    from finepose.run import twin

    # the points turned by at most 2° from the calibration's orientation: every check compares with
    # the previous one (one orientation cluster)
    plan_file = tmp_path / "plan.json"
    plan_file.write_text(json.dumps(twin.make_twin_plan(twin_scene, 7, rng=3, disabled=(2,), infeasible=(5,),
                                                        waypoint_every=2, max_tilt_deg=2.0)))

    worlds = []
    orig = twin.TwinWorld.__init__

    def keep(self, *a, **k):
        orig(self, *a, **k)
        worlds.append(self)

    monkeypatch.setattr(twin.TwinWorld, "__init__", keep)
    cfg = RunConfig(count_s=600.0, recheck_points=2, recheck_minutes=0.0)
    out, pts = _run(plan_file, tmp_path, scene_file, config=cfg)
    # the simulator counts its moves itself: the journal holds exactly as many done commands, and
    # the last one is where the robot is
    robot = worlds[0].scene.robot
    j = Journal.read(tmp_path / "run.db")
    done = j.conn.execute("SELECT COUNT(*) FROM commands WHERE state = 'done'").fetchone()[0]
    other = j.conn.execute("SELECT COUNT(*) FROM commands WHERE state NOT IN ('done', 'cancelled')").fetchone()[0]
    last = json.loads(j.conn.execute("SELECT result FROM commands WHERE state='done' ORDER BY id DESC").fetchone()[0])
    j.close()
    assert done == robot.n_moves and other == 0
    np.testing.assert_allclose(np.radians(last["joints_deg"]), robot.joints(), atol=1e-12)
    assert out.state == "completed"
    status = {p["index"]: p["status"] for p in pts}
    assert status == {0: "done", 1: "done", 2: "skipped", 3: "done", 4: "done", 5: "skipped", 6: "done"}
    assert "disabled" in pts[2]["reason"] and "unreachable" in pts[5]["reason"]
    for p in pts:
        if p["status"] == "done":
            r = p["result"]
            assert p["completed_measurements"] == 1 and p["attempts"] >= 1
            # the truth of the twin, worst sample during the 10-minute hold
            assert r["true_position_error_um"] <= 50.0 and r["true_angle_error_deg"] <= 0.05
            assert r["position_error_um"] <= 50.0 and r["hold_drift_um"] <= 25.0
            # the full budget, with the rig-drift term (up to 60 um/h x 20 min here)
            assert 0 < r["position_uncertainty_k2_um"] < 60.0
    assert check_journal(tmp_path / "run.db") == []
    rev = run_summary(tmp_path / "run.db")["run"]["results_revised"]  # at the end: every done point, both checks
    assert rev["points"] == 5 and rev["checks"] == 2 and rev["prior"]["position"] == "refuted"
    j = Journal.read(tmp_path / "run.db")
    checks = j.events("gauge_check")
    cal_t = j.events("calibration_done")[0]["world"]
    j.close()
    assert len(checks) == 2  # after points 1 and 4 (2 measured points each)
    # each re-reference finds the camera stand's drift since the previous reference (the rig's
    # rotation about the gauge centre does not move it): |v| Δt, within the tracker's noise
    prev = cal_t
    for c in checks:
        assert c["data"]["action"] == "re-referenced"
        expected = DRIFT_UM_PER_H * (c["world"] - prev) / 3600.0
        assert expected > 10.0
        assert c["data"]["shift_um"] == pytest.approx(expected, abs=6.0)
        prev = c["world"]
    # the budget's drift when the point was measured ("at_measurement"): the drift rate the
    # re-references measured, over the time since the last one (one orientation cluster: the
    # reference age), predicted (v Δt, the stand's velocity seen at the gauge centre) and corrected in
    # the estimate, its error in the chain's matrix weights (no rig_drift share left once the checks
    # measure it); before the first check the stated stability alone (RunConfig's default prior,
    # rate × reference age), nothing predicted. The results, revised at the end of the run with both
    # checks (the drift rate from checks before and after the point), predict the drift of every
    # point, the first ones' too; a point after the last check is revised to what it was.
    for p in pts:
        if p["status"] != "done":
            continue
        r = p["result"]
        m = r["at_measurement"]
        before = [c["world"] for c in checks if c["world"] <= r["world_time_s"]]
        drift = m["uncertainty"]["budget_sigma_um"]["rig_drift"]
        pred = np.asarray(m["rig_drift_predicted_um"])
        t_ref = before[-1] if before else cal_t
        expected = np.array([36.0, -30.0, 36.0]) * (r["world_time_s"] - t_ref) / 3600.0
        if not before:
            age_h = (r["world_time_s"] - cal_t) / 3600.0
            assert drift == pytest.approx(RunConfig().rig_drift_um_per_h * age_h, rel=1e-6) and np.all(pred == 0.0)
        else:
            np.testing.assert_allclose(pred, expected, atol=0.3 * np.linalg.norm(expected) + 2.0)
            np.testing.assert_allclose(m["rig_drift_correction_um"], -pred, rtol=1e-12)
            assert drift == 0.0
        assert np.linalg.norm(expected) > 5.0
        np.testing.assert_allclose(r["rig_drift_predicted_um"], expected, atol=0.3 * np.linalg.norm(expected) + 2.0)
        assert r["uncertainty"]["budget_sigma_um"]["rig_drift"] == 0.0 and r["rig_drift_prior"]["position"] == "refuted"
        if len(before) == len(checks):
            for k in ("position_U95_um", "angle_U95_deg", "rig_drift_predicted_um"):
                np.testing.assert_allclose(r[k], m[k], rtol=1e-9)
        else:
            assert r["position_U95_um"] != pytest.approx(m["position_U95_um"], rel=1e-6)


def test_without_gauge_checks_the_rig_drift_escapes_the_tracker(tmp_path, plan_file):
    """The control experiment: a stand drifting 200 µm/h, no re-reference, 15-minute counts (hold
    tolerance opened to 60 µm). The tracker keeps seeing the sample in place while the camera stand
    has moved it out of the gauge volume by the drift (plus the servo's residual and the tracker's
    own error, tens of µm)."""
    v = np.array([120.0, -100.0, 120.0]) * 200.0 / np.linalg.norm([120.0, -100.0, 120.0])
    scene = tmp_path / "drifting.toml"
    scene.write_text(f"[rig]\ndrift_um_per_h = {v.tolist()}\n[calibration]\nposes = 8\nframes = 1\n")
    cfg = RunConfig(count_s=900.0, recheck_points=0, recheck_minutes=0.0, hold_tolerance_um=60.0)
    out, pts = _run(plan_file, tmp_path, scene, config=cfg)
    last = [p for p in pts if p["status"] == "done"][-1]["result"]
    drifted = 200.0 * last["world_time_s"] / 3600.0
    assert drifted > 120.0
    assert last["position_error_um"] <= 50.0  # what the tracker says
    assert last["true_position_error_um"] == pytest.approx(drifted, abs=60.0)  # what is true
    assert last["true_position_error_um"] > 100.0


def test_stop_then_resume_measures_each_point_once(tmp_path, plan_file, scene_file):
    stop = threading.Event()

    def progress(done, total):
        if done >= 2:
            stop.set()

    out, j = start_run(plan_file, tmp_path / "run.db", scene_path=scene_file, stop=stop, progress=progress)
    j.close()
    assert out.state == "stopped" and "finepose run --resume" in out.message
    assert check_journal(tmp_path / "run.db") == []
    out2, j = resume_run(tmp_path / "run.db")
    pts = j.points()
    rows = j.instrument_rows()
    locate = j.events("resume_locate")
    j.close()
    assert out2.state == "completed"
    assert [p["status"] for p in pts] == ["done", "done", "skipped", "done", "done", "skipped", "done"]
    for p in pts:
        complete = [r for r in rows if r["point"] == p["index"] and r["state"] == "complete"]
        assert len(complete) == (1 if p["status"] == "done" else 0)
    # the resumed run located the robot at the point it stopped after, from its joints
    assert locate[0]["data"]["distance_deg"] < 0.5 and locate[0]["data"]["nearest"] == "point 1"
    assert check_journal(tmp_path / "run.db") == []


def test_results_are_revised_at_each_session_end_and_keep_what_was_measured(tmp_path, plan_file, scene_file):
    """A run stopped after two points (a gauge check after them), then resumed to the end (a second
    check): each session's end revises the done points' budgets with the checks made so far, and
    ``at_measurement`` keeps what the run had when it measured the point — for point 0, before any
    check, no predicted drift — through both revisions."""
    stop = threading.Event()

    def progress(done, total):
        if done >= 2:
            stop.set()

    cfg = RunConfig(recheck_points=2, recheck_minutes=0.0)
    out, j = start_run(plan_file, tmp_path / "run.db", scene_path=scene_file, stop=stop, progress=progress,
                       config=cfg)
    first = {p["index"]: p["result"] for p in j.points() if p["status"] == "done"}
    j.close()
    assert out.state == "stopped" and sorted(first) == [0, 1]
    out2, j = resume_run(tmp_path / "run.db")
    pts = {p["index"]: p["result"] for p in j.points() if p["status"] == "done"}
    revised = [e["data"] for e in j.events("results_revised")]
    j.close()
    assert out2.state == "completed" and sorted(pts) == [0, 1, 3, 4, 6]
    assert [(r["points"], r["checks"]) for r in revised] == [(2, 1), (5, 2)]
    for i in (0, 1):  # what the run had at the time survives the second revision unchanged
        assert pts[i]["at_measurement"] == first[i]["at_measurement"]
    assert np.all(np.asarray(pts[0]["at_measurement"]["rig_drift_predicted_um"]) == 0.0)
    assert np.linalg.norm(pts[0]["rig_drift_predicted_um"]) > 0.0
    assert pts[0]["position_U95_um"] != first[0]["position_U95_um"]  # the second check is in
    assert check_journal(tmp_path / "run.db") == []


def test_instrument_failures_are_retried_then_the_point_fails(tmp_path, plan_file, scene_file):
    cfg = RunConfig(instrument_retries=2, count_s=30.0)
    out, pts = _run(plan_file, tmp_path, scene_file, config=cfg, twin_instrument={"fail": {0: 1, 1: 5}})
    assert out.state == "completed"
    assert pts[0]["status"] == "done"
    assert pts[1]["status"] == "failed" and "instrument" in pts[1]["reason"] and "3 tries" in pts[1]["reason"]
    j = Journal.read(tmp_path / "run.db")
    states = [r["state"] for r in j.instrument_rows(point=1)]
    j.close()
    assert states == ["failed"] * 3


def _shifted_plan(plan_dict, index, dq_deg):
    d = json.loads(json.dumps(plan_dict))
    d["points"][index]["joints_deg"][0] += dq_deg
    return d


@pytest.mark.parametrize("policy", ["stop", "skip"])
def test_robot_trouble_stops_by_default_or_skips(tmp_path, plan_dict, scene_file, policy):
    """A plan whose joints disagree with the calibrated pose (here: 10° on joint 1 of point 3)."""
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(_shifted_plan(plan_dict, 3, 10.0)))
    out, pts = _run(p, tmp_path, scene_file, config=RunConfig(on_robot_error=policy))
    if policy == "stop":
        assert out.state == "halted" and "point 3" in out.message and "--resume" in out.message
        assert pts[3]["status"] == "pending"
        # the user decides to skip it and resumes with the other policy
        out2, j = resume_run(tmp_path / "run.db", changes={"on_robot_error": "skip"})
        pts = j.points()
        changed = j.events("settings_changed")
        j.close()
        assert out2.state == "completed" and pts[3]["status"] == "skipped" and pts[4]["status"] == "done"
        assert changed[0]["data"]["changes"] == {"on_robot_error": ["stop", "skip"]}
    else:
        assert out.state == "completed"
        assert pts[3]["status"] == "skipped" and "calibrated inverse kinematics" in pts[3]["reason"]
        assert pts[4]["status"] == "done"
    assert check_journal(tmp_path / "run.db") == []


def test_lost_tracking_is_skipped_with_its_reason(tmp_path, plan_dict, scene_file, twin_scene):
    """Point 0 turned 150° away from the cameras (and its joints re-planned): no markers seen."""
    from finepose.geometry import invert, matrix_from_rotvec, transform_from

    d = json.loads(json.dumps(plan_dict))
    T = np.array(d["points"][0]["T_rig_sample"])
    T[:3, 3] *= 1e-3
    g = np.zeros(3)
    p_s = (invert(T) @ np.r_[g, 1.0])[:3]
    R = matrix_from_rotvec([np.radians(150.0), 0, 0]) @ T[:3, :3]
    T2 = transform_from(R, g - R @ p_s)
    q = twin_scene.robot.arm.inverse_nearest(twin_scene.T_base_rig_true @ T2 @ invert(twin_scene.T_flange_sample_true),
                                             twin_scene.robot.joints())
    assert np.all(np.isfinite(q))
    T2[:3, 3] *= 1e3
    d["points"][0]["T_rig_sample"] = T2.tolist()
    d["points"][0]["joints_deg"] = np.degrees(q).tolist()
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(d))
    out, pts = _run(p, tmp_path, scene_file, config=RunConfig(locate_tolerance_deg=180.0))
    assert out.state == "completed"
    assert pts[0]["status"] == "skipped" and "tracking" in pts[0]["reason"]
    assert pts[1]["status"] == "done"


def test_hook_runs_once_per_measurement_with_the_point_in_its_environment(tmp_path, plan_file, scene_file):
    log = tmp_path / "hook.log"
    hook = (f'echo "$FINEPOSE_POINT_INDEX $FINEPOSE_MEASUREMENT_ID $FINEPOSE_DURATION_S '
            f'$FINEPOSE_POSITION_ERROR_UM" >> {log}; echo counts=123; '
            f'test "$FINEPOSE_POINT_INDEX" != 3 || {{ echo "detector busy" >&2; exit 4; }}')
    cfg = RunConfig(count_s=0.05, hold_samples=0, instrument_retries=1)
    out, pts = _run(plan_file, tmp_path, scene_file, hook=hook, config=cfg)
    lines = [ln.split() for ln in log.read_text().splitlines()]
    assert [int(x[0]) for x in lines] == [0, 1, 3, 3, 4, 6]  # point 3: one retry
    assert all(float(x[2]) == 0.05 and float(x[3]) < 50.0 for x in lines)
    assert pts[0]["result"]["measurement_data"]["stdout"] == "counts=123"
    assert pts[3]["status"] == "failed" and "status 4: detector busy" in pts[3]["reason"]
    assert pts[0]["result"]["measurement_id"] == lines[0][1]


def test_a_check_at_a_new_orientation_is_a_baseline_not_a_drift(tmp_path, plan_dict, scene_file):
    """Points turned 30° one after the other: the tracker's orientation-dependent error must not be
    taken for drift. The first check at each orientation is its baseline; the next one at the same
    orientation measures the drift since then."""
    from finepose.geometry import invert, matrix_from_rotvec, transform_from

    d = json.loads(json.dumps(plan_dict))
    # points 3 and 4: the sample of point 0/1 turned by 30° about the viewing axis (re-planned joints)
    from finepose.sim.scene import Scene, load_scene_config

    sc = Scene(load_scene_config(scene_file), seed=0)
    for i in (3, 4, 6):
        T = np.array(d["points"][i]["T_rig_sample"])
        T[:3, 3] *= 1e-3
        p_s = (invert(T) @ np.r_[0.0, 0.0, 0.0, 1.0])[:3]
        R = matrix_from_rotvec(T[:3, 2] * np.radians(30.0)) @ T[:3, :3]
        T2 = transform_from(R, -R @ p_s)
        q = sc.robot.arm.inverse_nearest(sc.T_base_rig_true @ T2 @ invert(sc.T_flange_sample_true),
                                         np.radians(d["points"][i]["joints_deg"]))
        T2[:3, 3] *= 1e3
        d["points"][i].update(T_rig_sample=T2.tolist(), joints_deg=np.degrees(q).tolist())
    d["transitions"] = []
    p = tmp_path / "plan.json"
    p.write_text(json.dumps(d))
    out, j = start_run(p, tmp_path / "run.db", scene_path=scene_file,
                       config=RunConfig(recheck_points=1, recheck_minutes=0.0, locate_tolerance_deg=60.0))
    checks = [e["data"] for e in j.events("gauge_check")]
    pts = j.points()
    j.close()
    assert out.state == "completed", out
    assert [c["action"] for c in checks] == ["re-referenced", "re-referenced", "baseline", "re-referenced",
                                             "re-referenced"], [c["action"] for c in checks]
    assert checks[2]["shift_um"] is None
    assert all(p["status"] in ("done", "skipped") for p in pts)
