"""Servo steps journaled before the move they decide, the markers each pose used, the per-point
uncertainty budget against the twin's truth, and a journal that becomes unwritable mid-run."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from finepose.errors import JournalError
from finepose.run import Journal, RunConfig, check_journal, resume_run, start_run

EXPECTED = {0: "done", 1: "done", 2: "skipped", 3: "done", 4: "done", 5: "skipped", 6: "done"}


@pytest.fixture(scope="module")
def watched_run(tmp_path_factory, scene_file, plan_dict):
    """One run of the 7-point plan whose simulated robot, before every joint move it executes, reads
    the journal *from the file* (another connection) and notes which servo decisions are on disk."""
    from finepose.robot.simulated import SimulatedRobot

    tmp = tmp_path_factory.mktemp("watched")
    db = tmp / "run.db"
    plan = tmp / "plan.json"
    plan.write_text(json.dumps(plan_dict), encoding="utf-8")
    seen = []
    orig = SimulatedRobot.move_joints

    def watched(self, q):
        c = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            cmds = c.execute("SELECT id, point, attempt, phase, sent_wall, kind, target FROM commands "
                             "ORDER BY id").fetchall()
            steps = c.execute("SELECT point, attempt, data FROM events WHERE kind = 'servo_step'").fetchall()
        finally:
            c.close()
        # the journaled command this move executes: the last one with these joints
        row = None
        for cid, point, attempt, phase, wall, kind, target in cmds:
            t = json.loads(target)
            if kind == "move_joints" and np.allclose(np.radians(t["joints_deg"]), q, atol=1e-9, rtol=0):
                row = (cid, point, attempt, phase, wall)
            elif kind == "move_pose" and cid == cmds[-1][0]:
                row = row or (cid, point, attempt, phase, wall)  # a pose move executed as a joint move
        seen.append((row, [(p, a, json.loads(d)["decision"]) for p, a, d in steps]))
        return orig(self, q)

    mp = pytest.MonkeyPatch()
    mp.setattr(SimulatedRobot, "move_joints", watched)
    try:
        out, j = start_run(plan, db, scene_path=scene_file, config=RunConfig(count_s=60.0, recheck_points=2),
                           twin_state_path=str(tmp / "twin.json"))
        j.close()
    finally:
        mp.undo()
    return out, db, seen


def test_every_corrective_move_finds_its_decision_on_disk(watched_run):
    out, db, seen = watched_run
    assert out.state == "completed"
    j = Journal.read(db)
    pts = {p["index"]: p for p in j.points()}
    steps = j.events("servo_step")
    j.close()
    assert {i: p["status"] for i, p in pts.items()} == EXPECTED
    assert steps, "no servo step journaled"
    # per (point, attempt): the servo's moves in the order the robot executed them
    n_corrective = 0
    groups: dict = {}
    for row, on_disk in seen:
        assert row is not None, "a move was executed that is not journaled as sent"
        cid, point, attempt, phase, wall = row
        if phase != "servo":
            continue
        g = groups.setdefault((point, attempt), [])
        if not g or g[-1][0] != wall:
            g.append((wall, on_disk))
    for (point, attempt), moves in groups.items():
        for k, (_, on_disk) in enumerate(moves[1:], start=1):
            decided = [d for p, a, d in on_disk if (p, a) == (point, attempt) and d.startswith(("correct", "restart"))]
            assert len(decided) >= k, (point, attempt, k, decided)
            n_corrective += 1
    # the twin plan needs corrections (the learned model is still empty at the first points)
    assert n_corrective >= 3
    # every step of a converged servo run ends with its accepting decision, on disk with the point
    for i, p in pts.items():
        if p["status"] == "done":
            mine = [s for s in steps if s["point"] == i and s["attempt"] == p["result"]["attempt"]]
            assert [s["data"]["index"] for s in mine] == list(range(len(mine)))
            assert mine[-1]["data"]["decision"].startswith("accept")
            assert sum(1 for s in mine if s["data"]["decision"].startswith(("correct", "restart"))) == \
                p["result"]["servo_steps"]
    assert check_journal(db) == []


def test_the_check_finds_a_move_without_its_decision(watched_run, tmp_path):
    _, db, _ = watched_run
    bad = tmp_path / "bad.db"
    src = sqlite3.connect(db)
    dst = sqlite3.connect(bad)
    src.backup(dst)
    src.close()
    row = dst.execute("SELECT seq FROM events WHERE kind = 'servo_step' AND data LIKE '%\"decision\":\"correct%' "
                      "ORDER BY seq LIMIT 1").fetchone()
    assert row is not None
    dst.execute("DELETE FROM events WHERE seq = ?", row)
    dst.commit()
    dst.close()
    problems = check_journal(bad)
    assert any("step 1 where 0" in p or "corrective decision" in p or "is missing" in p for p in problems), problems


def test_markers_used_and_frame_stamps_are_journaled_and_exported(watched_run, tmp_path, twin_scene):
    from finepose.run.results import export_csv, run_summary

    _, db, _ = watched_run
    j = Journal.read(db)
    poses = [e["data"] for e in j.events("pose") if "T_rig_sample_mm" in e["data"]]
    j.close()
    assert poses
    for d in poses:
        ids = d["marker_ids"]
        assert ids == sorted(set(ids)) and len(ids) >= d["n_markers"] >= 4
        assert all(0 <= i < len(twin_scene.P_sample_ref) for i in ids)  # rows of the twin's marker table
        assert d["stamps"] and all(v[0] <= v[1] and v[2] <= v[3] for v in d["stamps"].values())
    s = run_summary(db)
    done = [p for p in s["points"] if p["status"] == "done"]
    for p in done:
        ids = [int(x) for x in p["marker_ids"].split()]
        assert len(ids) >= p["n_markers"]
    rows = export_csv(db, tmp_path / "p.csv").read_text().splitlines()
    head = rows[0].split(",")
    for col in ("marker_ids", "position_U95_um", "angle_U95_deg", "position_k2_x_um", "angle_k2_z_deg",
                "true_position_in_U95"):
        assert col in head


def test_the_per_point_budget_holds_the_true_error(watched_run):
    """The full budget against the twin's truth, and its internal arithmetic: the per-component k=2
    are twice the roots of the diagonal of the covariance whose trace is the sum of the parts' traces;
    U95 lies between the 95 % radius of the largest axis alone (1.96 σ) and that of three such axes
    (2.796 σ)."""
    from finepose.run.results import run_summary

    _, db, _ = watched_run
    s = run_summary(db)
    done = [p for p in s["points"] if p["status"] == "done"]
    inside = 0
    for p in done:
        u = p["uncertainty"]
        sig = u["budget_sigma_um"]
        assert set(sig) >= {"tracker_random", "gauge_measurement_random", "tracker_systematic", "reference_scan",
                            "gauge_alignment", "arm_after_acceptance"}
        total = float(np.sqrt(sum(v ** 2 for v in sig.values())))  # root of the trace of the covariance
        k2 = np.asarray(u["position_k2_um"])
        np.testing.assert_allclose(np.sqrt(np.sum((k2 / 2) ** 2)), total, rtol=1e-9)
        # a 3-D radius: at least the 95 % of the largest axis alone (1.96 σ_max), at most that of
        # three axes all as large (2.796 σ_max)
        smax = p["position_uncertainty_k2_um"] / 2
        assert 1.959 * smax <= p["position_U95_um"] <= 2.797 * smax
        # the systematic part (rig calibration) is in: larger than the image noise alone
        assert sig["tracker_systematic"] > sig["tracker_random"]
        ev = np.asarray(p["true_error_vector_um"])
        est = np.asarray(u["position_estimate_um"])
        assert p["true_position_in_U95"] == bool(np.linalg.norm(ev - est) <= p["position_U95_um"])
        inside += p["true_position_in_U95"]
        # the estimate is the measured error the table reports, corrected by the predicted rig drift
        c = np.asarray(p["rig_drift_correction_um"])
        assert np.linalg.norm(est - c) == pytest.approx(p["position_error_um"], rel=1e-6)
    assert inside >= len(done) - 1


def test_journal_unwritable_mid_run_stops_before_the_next_motion(tmp_path, twin_scene, scene_file, monkeypatch):
    """After the second finished point the journal may not grow by a single page (SQLite's
    max_page_count: the next write fails with 'database or disk is full')."""
    from finepose.robot.simulated import SimulatedRobot
    from finepose.run import journal as journal_mod
    from finepose.run.twin import make_twin_plan

    plan_file = tmp_path / "plan.json"
    plan_file.write_text(json.dumps(make_twin_plan(twin_scene, 4, rng=3, infeasible=(3,), waypoint_every=2)))
    db = tmp_path / "run.db"
    opened = []
    orig_create = journal_mod.Journal.create.__func__

    def create(cls, path, inputs):
        j = orig_create(cls, path, inputs)
        opened.append(j)
        return j

    monkeypatch.setattr(journal_mod.Journal, "create", classmethod(create))
    moves = []
    orig_move = SimulatedRobot.move_joints

    def counted(self, q):
        moves.append(np.array(q, dtype=float))
        return orig_move(self, q)

    monkeypatch.setattr(SimulatedRobot, "move_joints", counted)
    snapshot = {}

    def progress(done, total):
        if done >= 2 and not snapshot:
            j = opened[0]
            j.flush()
            snapshot["points"] = j.points()
            snapshot["moves"] = len(moves)
            pages = j.conn.execute("PRAGMA page_count").fetchone()[0]
            j.conn.execute(f"PRAGMA max_page_count = {pages}")

    with pytest.raises(JournalError) as ei:
        start_run(plan_file, db, scene_path=scene_file, progress=progress)
    msg = str(ei.value)
    assert "\n" not in msg and "cannot write" in msg and "full" in msg and "--resume" in msg
    assert snapshot, "the cap was never applied"
    # nothing moved after the failed write: every executed move is journaled, the last executed one
    # is the last journaled one that was sent
    c = sqlite3.connect(db)
    rows = c.execute("SELECT target, state FROM commands ORDER BY id").fetchall()
    c.close()
    sent = [np.radians(json.loads(t)["joints_deg"]) for t, st in rows
            if st in ("done", "sent", "interrupted") and "joints_deg" in json.loads(t)]
    assert len(moves) <= len([1 for _, st in rows if st != "cancelled"])
    np.testing.assert_allclose(moves[-1], sent[-1], atol=1e-12)
    # nothing recorded is lost: the points finished before the failure are there as they were
    after = {p["index"]: p for p in Journal.read(db).points()}
    for p in snapshot["points"]:
        if p["status"] == "pending":
            continue  # (a skipped point may still fit in the last page)
        assert after[p["index"]]["status"] == p["status"]
        assert after[p["index"]]["result"] == p["result"]
    assert sum(1 for p in after.values() if p["status"] == "done") >= 2
    assert check_journal(db) == []
    # the disk has room again: resume completes with an undisturbed run's statuses
    out, j = resume_run(db)
    pts = {p["index"]: p["status"] for p in j.points()}
    j.close()
    assert out.state == "completed" and pts == {0: "done", 1: "done", 2: "done", 3: "skipped"}
    assert check_journal(db) == []


def test_the_gate_shortcut_never_passes_a_point_the_exact_bound_would_not():
    """The uncertainty gate passes a point without the exact 95 % bound when |ê| + 2.7955 σ_max is
    within the tolerance; that must be an upper bound of ``bound95`` for any covariance."""
    from finepose.servo.uncertainty import bound95

    rng = np.random.default_rng(7)
    for _ in range(30):
        A = rng.normal(size=(3, 3)) * rng.uniform(0.1, 3.0, size=3)
        S = A @ A.T
        e = rng.normal(size=3) * rng.uniform(0.0, 5.0)
        quick = np.linalg.norm(e) + 2.7955 * np.sqrt(np.linalg.eigvalsh(S)[-1])
        assert bound95(e, S) <= quick * (1 + 1e-6)
