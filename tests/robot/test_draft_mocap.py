"""``grf-audit init`` drafts the motion capture entry from a PoseStamped topic (iCub log: skipped without
../shared), and none from a log without one."""

from __future__ import annotations

import json

from conftest import REPO, shared_path

from grf_audit.robot.draft import draft_config


def test_init_drafts_the_icub_logs_motion_capture(tmp_path):
    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    draft = draft_config(log, urdf, tmp_path / "icub.json")
    shipped = json.loads((REPO / "sample_logs" / "robots" / "icub.json").read_text())
    assert draft.document["mocap"] == shipped["mocap"] == {"topic": "/vicon/root_link", "body": "root_link"}
    assert draft.config is not None and draft.config.mocap is not None
    assert draft.config.mocap.body == "root_link"
    assert any("/vicon/root_link" in g for g in draft.guessed)


def test_init_drafts_no_motion_capture_without_a_pose_topic(tmp_path, sim_trials):
    log = sim_trials["healthy"]
    draft = draft_config(log, log.with_name(log.stem + ".urdf"), tmp_path / "sim.json")
    assert "mocap" not in draft.document and draft.config is not None and draft.config.mocap is None
