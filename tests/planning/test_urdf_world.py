"""The planner's collision world with a URDF's collision meshes in place of the capsules.

The URDF is written here for the default scene's arm (Stäubli TX2-60L OPW chain) with meshes made
by trimesh; its forearm carries a motor housing 120-300 mm off the link axis, which the capsule
model (forearm radius 58 mm) does not have. An obstacle on the housing is a collision for the
URDF world and not for the capsules — both checked against independent distances: points sampled
on the mesh posed by yourdfpy's own kinematics, and the numpy segment-box closed form.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from finepose.cli import main
from finepose.errors import FileFormatError, InputError
from finepose.planning import Box, CollisionWorld, Planner
from finepose.planning.distance import segment_box_distance
from finepose.robot.collision import urdf_collision_model

from .conftest import box_task

# link frame meshes: (link, parent, joint xyz, axis, [(extents, centre)])
_CHAIN = [
    ("base", None, None, None, [((0.2, 0.2, 0.2), (0, 0, 0.1))]),
    ("link1", "base", (0, 0, 0), (0, 0, 1), [((0.16, 0.16, 0.25), (0, 0, 0.24))]),
    ("link2", "link1", (0, 0.02, 0.375), (0, 1, 0), [((0.1, 0.1, 0.46), (0, 0, 0.2))]),
    ("link3", "link2", (0, 0, 0.4), (0, 1, 0), [((0.09, 0.09, 0.42), (0, 0, 0.21)),
                                                 ((0.08, 0.18, 0.08), (0, -0.21, 0.1))]),  # motor housing
    ("link4", "link3", (0, 0, 0.45), (0, 0, 1), [((0.06, 0.06, 0.04), (0, 0, -0.02))]),
    ("link5", "link4", (0, 0, 0), (0, 1, 0), [((0.05, 0.05, 0.05), (0, 0, 0.0))]),
    ("link6", "link5", (0, 0, 0), (0, 0, 1), [((0.05, 0.05, 0.03), (0, 0, 0.045))]),
]


def write_urdf(folder, *, missing=None, c4=0.07):
    links, joints = [], []
    for name, parent, xyz, axis, boxes in _CHAIN:
        cols = []
        for i, (ext, c) in enumerate(boxes):
            f = f"{name}_{i}.stl"
            if f != missing:
                m = trimesh.creation.box(extents=ext)
                m.apply_translation(c)
                m.export(folder / f)
            cols.append(f'<collision><geometry><mesh filename="{f}"/></geometry></collision>')
        links.append(f'<link name="{name}">{"".join(cols)}</link>')
        if parent is not None:
            j = name.replace("link", "j")
            joints.append(f'<joint name="{j}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
                          f'<origin xyz="{" ".join(map(str, xyz))}"/><axis xyz="{" ".join(map(str, axis))}"/>'
                          '<limit lower="-4.8" upper="4.8" effort="1" velocity="1"/></joint>')
    links.append('<link name="flange"/>')
    joints.append(f'<joint name="tool" type="fixed"><parent link="link6"/><child link="flange"/>'
                  f'<origin xyz="0 0 {c4}"/></joint>')
    p = folder / "tx2.urdf"
    p.write_text(f'<?xml version="1.0"?><robot name="tx2">{"".join(links)}{"".join(joints)}</robot>')
    return p


def _sampled_box_distance(mesh, box: Box, rng):
    """Smallest distance of points on the mesh surface (and its vertices) to the box: >= the true distance."""
    P = np.vstack([trimesh.sample.sample_surface_even(mesh, 20000, seed=rng)[0], mesh.vertices])
    L = (P - box.T_rig_box[:3, 3]) @ box.T_rig_box[:3, :3]
    g = np.maximum(np.abs(L) - 0.5 * box.size, 0.0)
    return float(np.min(np.linalg.norm(g, axis=1)))


def test_urdf_chain_follows_yourdfpy_and_the_arm(tmp_path, setup):
    u = urdf_collision_model(write_urdf(tmp_path))
    assert u.joint_names == ["j1", "j2", "j3", "j4", "j5", "j6"] and u.flange_link == "flange"
    assert list(u.last_joint) == [-1, 0, 1, 2, 3, 4, 5]
    rng = np.random.default_rng(0)
    Q = rng.uniform(-3, 3, (6, 6))
    T = u.link_poses(Q)
    for i, q in enumerate(Q):  # our batched chain against yourdfpy's own scene graph
        for k, name in enumerate(u.links):
            np.testing.assert_allclose(T[i, k], u.link_pose(q, name), atol=1e-12)
    np.testing.assert_allclose(u.flange_pose(Q), setup.arm.forward(Q), atol=1e-12)
    u.check_against(setup.arm)
    # every mesh vertex lies inside its link's enclosing capsule
    for m, (p0, p1), r in zip(u.link_meshes, u.link_capsules_local, u.capsule_radii):
        d = p1 - p0
        t = np.clip((m.vertices - p0) @ d / max(d @ d, 1e-30), 0, 1)
        assert np.all(np.linalg.norm(m.vertices - (p0 + t[:, None] * d), axis=1) <= r)


def test_urdf_meshes_find_a_collision_the_capsules_miss(tmp_path, setup, box_solid, box_markers):
    path = write_urdf(tmp_path)
    task = box_task(box_solid, box_markers, [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
    base = Planner(task, setup)  # the default world: capsules
    q = np.radians([20.0, 10.0, 80.0, 0.0, 60.0, 0.0])
    u = urdf_collision_model(path)
    T_rig_base = np.linalg.inv(setup.T_base_rig)
    # a 40 mm cube on the far end of the motor housing (posed by yourdfpy's own kinematics)
    housing = trimesh.creation.box(extents=(0.08, 0.18, 0.08))
    housing.apply_translation((0, -0.21, 0.1))
    housing.apply_transform(T_rig_base @ u.link_pose(q, "link3"))
    tip = T_rig_base @ u.link_pose(q, "link3") @ np.array([0.0, -0.31, 0.1, 1.0])
    T = np.eye(4)
    T[:3, 3] = tip[:3]
    ob = Box("obstacle", T, np.array([0.04, 0.04, 0.04]))
    rng = np.random.default_rng(1)
    d_true = _sampled_box_distance(housing, ob, rng)
    assert d_true < 0.005  # the housing really is within the clearance of the cube

    kw = dict(rig=setup.rig, holder_radius=0.015, obstacles=[ob])
    caps = CollisionWorld(setup.arm, setup.T_base_rig, setup.T_flange_sample, box_solid, task.instrument, **kw)
    mesh = CollisionWorld(setup.arm, setup.T_base_rig, setup.T_flange_sample, box_solid, task.instrument,
                          robot_urdf=path, **kw)
    d_c, names_c = caps.distances(q)
    d_m, names_m = mesh.distances(q)
    oc = {n: d for d, n in zip(d_c, names_c) if n.endswith("-obstacle")}
    om = {n: d for d, n in zip(d_m, names_m) if n.endswith("-obstacle")}
    # capsules: every link and the holder clear the cube by more than the clearance (numpy closed form)
    b = caps.bodies(q)
    L = (np.concatenate([b.seg, b.hold[None]]) - T[:3, 3]) @ T[:3, :3]
    ref = segment_box_distance(L[:, 0], L[:, 1], np.full(3, 0.02)) - np.append(caps.links.radii, caps.holder_radius)
    names = list(caps.links.names) + ["holder"]
    np.testing.assert_allclose([oc[f"{n}-obstacle"] for n in names], ref, atol=1e-12)
    assert min(oc.values()) > 0.005
    # URDF meshes: link3 (the housing) collides, within the sampled distance
    assert om["link3-obstacle"] < 0.005
    assert om["link3-obstacle"] <= d_true + 1e-6
    assert min(om, key=om.get) == "link3-obstacle"
    # the swept check sees it as well: a move through q is blocked for the URDF world only
    q0, q1 = q - np.radians([3, 0, 0, 0, 0, 0]), q + np.radians([3, 0, 0, 0, 0, 0])
    ok_m, _, pair_m, _ = mesh.check_segment(q0, q1, 0.005)
    ok_c, _, _, _ = caps.check_segment(q0, q1, 0.005)
    assert not ok_m and pair_m == "link3-obstacle" and ok_c
    assert base.world.urdf is None


def test_urdf_errors_are_one_line(tmp_path, setup):
    with pytest.raises(FileFormatError, match="link3_1.stl"):
        urdf_collision_model(write_urdf(tmp_path, missing="link3_1.stl"))
    (tmp_path / "b").mkdir()
    u = urdf_collision_model(write_urdf(tmp_path / "b", c4=0.1))
    with pytest.raises(InputError, match="30.0 mm"):
        u.check_against(setup.arm)
    with pytest.raises(InputError, match="no such file"):
        urdf_collision_model(tmp_path / "nope.urdf")


def test_plan_cli_with_robot_urdf(tmp_path, capsys):
    import shutil
    from pathlib import Path

    from .test_plan_cli import _args

    ex = Path(__file__).resolve().parents[2] / "examples" / "weld"
    for f in ("weld_plate.stl", "weld_plate.fiducial", "scene.toml"):
        shutil.copy(ex / f, tmp_path / f)
    (tmp_path / "p.measurement").write_text("0\t0\t0\n-20\t0\t0\n")
    (tmp_path / "p.vecs").write_text("1\t0\t0\n0\t1\t0\n")
    (tmp_path / "u").mkdir()
    urdf = write_urdf(tmp_path / "u")
    out = tmp_path / "out"
    assert main(_args(tmp_path, "--out", str(out), "--robot-urdf", str(urdf), "--no-figures")) == 0
    d = json.loads((out / "plan.json").read_text())
    assert d["robot_collision"] == f"urdf {urdf}"
    assert [p["status"] for p in d["points"]] == ["ok", "ok"]
    assert all(t["status"] == "ok" for t in d["transitions"])
    assert "URDF meshes of 7 links" in capsys.readouterr().out
    bad = write_urdf(tmp_path / "u", missing="link2_0.stl")
    (tmp_path / "u" / "link2_0.stl").unlink(missing_ok=True)
    assert main(_args(tmp_path, "--out", str(out), "--robot-urdf", str(bad))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "link2_0.stl" in err[0]
