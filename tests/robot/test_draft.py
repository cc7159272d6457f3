"""``grf-audit init``: a draft robot configuration from a log and a URDF, checked against known ones."""

from __future__ import annotations

import json

import numpy as np
from conftest import REPO, shared_path
from grf_audit_cli.main import main


def _points(doc, foot):
    return np.array([p["xyz"] for p in doc["feet"][foot]["contact_points"]])


def _run(capsys, *argv):
    code = main(list(argv))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_init_on_the_real_icub_log_matches_the_shipped_configuration(capsys, tmp_path):
    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    out = tmp_path / "icub.json"
    code, text, err = _run(capsys, "init", str(log), "--urdf", str(urdf), "--out", str(out))
    assert code == 0, err
    assert "fixed_joints" in text and "check" in text  # what it guessed and what to check
    draft = json.loads(out.read_text())
    shipped = json.loads((REPO / "sample_logs" / "robots" / "icub.json").read_text())
    assert draft["base_link"] == shipped["base_link"] == "root_link"
    assert draft["imu"] == shipped["imu"]  # the <sensor> mount, no orientation estimate
    assert sorted(draft["fixed_joints"]) == sorted(shipped["fixed_joints"])
    for foot in ("left", "right"):
        assert draft["feet"][foot]["sole_frame"] == shipped["feet"][foot]["sole_frame"]
        # The sole's outline from the skin taxels fixed to the foot: the shipped box within 6 mm.
        a, b = _points(draft, foot), _points(shipped, foot)
        assert np.allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=0.006)
    keys = ("topic", "foot", "frame", "sign", "kind")
    assert [{k: s[k] for k in keys} for s in draft["ft_sensors"]] == [
        {k: s[k] for k in keys} for s in shipped["ft_sensors"]
    ]
    code, _, err = _run(capsys, "audit", str(log), "--robot", str(out), "--out", str(tmp_path / "audit"))
    assert code in (0, 1), err


def test_init_reproduces_a_simulated_trials_configuration(capsys, tmp_path, sim_trials):
    log = sim_trials["healthy"]
    written = json.loads(log.with_name(log.stem + ".robot.json").read_text())
    out = tmp_path / "draft.json"
    code, _, err = _run(
        capsys, "init", str(log), "--urdf", str(log.with_name(log.stem + ".urdf")), "--out", str(out)
    )
    assert code == 0, err
    draft = json.loads(out.read_text())
    for key in ("name", "base_link", "imu", "joint_states", "pressure_sensors", "friction_coefficient"):
        assert draft[key] == written[key], key
    assert draft["ft_sensors"] == [{**s, "kind": "ankle"} for s in written["ft_sensors"]]
    for foot in ("left", "right"):
        assert draft["feet"][foot]["sole_frame"] == written["feet"][foot]["sole_frame"]
        assert [p["name"] for p in draft["feet"][foot]["contact_points"]] == ["p1", "p2", "p3", "p4"]
        # The foot's box (the URDF has no collision geometry, its visual box is the foot) against the
        # simulator's contact points: the same corners within 8 mm.
        assert np.allclose(_points(draft, foot), _points(written, foot), atol=0.008)
    code, _, err = _run(capsys, "audit", str(log), "--robot", str(out), "--out", str(tmp_path / "audit"))
    assert code == 0, err


def test_init_says_in_one_line_when_the_log_does_not_match_the_urdf(capsys, tmp_path, sim_trials):
    log = sim_trials["healthy"]
    urdf = log.with_name(log.stem + ".urdf").read_text()
    other = tmp_path / "other.urdf"
    other.write_text(urdf.replace('<joint name="', '<joint name="other_'))  # no joint name in common
    code, out, err = _run(capsys, "init", str(log), "--urdf", str(other), "--out", str(tmp_path / "x.json"))
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and str(log) in lines[0] and "joint" in lines[0], err
    assert not (tmp_path / "x.json").exists()


def test_init_places_pressure_cells_by_the_load_not_by_their_order(capsys, tmp_path, monkeypatch):
    """A log whose pressure cells come in another order than the corners (here reversed: the cell named
    p4 is the rear-left one): the F/T sensor of the same foot tells where each cell sits."""
    import dataclasses

    import grf_audit.sim.simulate as simulate

    real = simulate.write_sensor_streams

    def reversed_cells(path, streams, metadata=None):
        renamed = {
            k: dataclasses.replace(p, point_names=tuple(reversed(p.point_names)))
            for k, p in streams.pressure.items()
        }
        return real(path, dataclasses.replace(streams, pressure=renamed), metadata)

    monkeypatch.setattr(simulate, "write_sensor_streams", reversed_cells)
    res = simulate.simulate_trial(tmp_path / "t.mcap", duration_s=3.0, seed=5)
    out = tmp_path / "draft.json"
    code, text, err = _run(
        capsys, "init", str(res.mcap_path), "--urdf", str(res.urdf_path), "--out", str(out)
    )
    assert code == 0, err
    assert "placed on the corners by the load" in text
    draft = json.loads(out.read_text())
    for foot in ("left", "right"):
        assert [p["name"] for p in draft["feet"][foot]["contact_points"]] == ["p4", "p3", "p2", "p1"]


def test_init_takes_the_contact_points_from_a_collision_mesh(capsys, tmp_path, sim_trials):
    """A foot whose collision geometry is a binary STL beside the URDF: its bounding box at the sole."""
    log = sim_trials["healthy"]
    # A 0.20 x 0.10 m slab, 2 cm thick, across the sole plane (z = -0.124 m in l_foot), in mm as meshes often are.
    lo, hi = np.array([-60.0, -50.0, -134.0]), np.array([140.0, 50.0, -114.0])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    triangles = corners[np.array([[0, 1, 2], [1, 3, 2], [4, 5, 6], [5, 7, 6], [0, 4, 1], [1, 4, 5]])]
    rec = np.zeros(len(triangles), dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["v"] = triangles
    (tmp_path / "foot.stl").write_bytes(b"\0" * 80 + np.uint32(len(rec)).tobytes() + rec.tobytes())
    urdf = log.with_name(log.stem + ".urdf").read_text()
    collision = (
        '<collision><origin xyz="0 0 0" rpy="0 0 0"/>'
        '<geometry><mesh filename="foot.stl" scale="0.001 0.001 0.001"/></geometry></collision>'
    )
    head, sep, rest = urdf.partition('<link name="l_foot">')
    (tmp_path / "robot.urdf").write_text(head + sep + collision + rest)
    out = tmp_path / "draft.json"
    code, text, err = _run(
        capsys, "init", str(log), "--urdf", str(tmp_path / "robot.urdf"), "--out", str(out)
    )
    assert code == 0, err
    assert "left foot: sole frame l_sole, contact points from the collision geometry" in text
    draft = json.loads(out.read_text())
    # l_sole is 0.124 m below l_foot's origin, axes aligned: the slab's outline in x and y.
    assert np.allclose(
        _points(draft, "left")[:, :2], [[-0.06, 0.05], [0.14, 0.05], [-0.06, -0.05], [0.14, -0.05]]
    )
    assert "visual geometry" in text  # the right foot, without the mesh, keeps its visual box
