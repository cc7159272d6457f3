"""Logs written by other people's tools (../shared; skipped when absent): topics listed, arrays exact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from grf_audit.io.inspect import format_inspect, inspect_log
from grf_audit.io.reader import read_log

SHARED = Path(__file__).parents[3] / "shared"
FORMATS = SHARED / "fixtures" / "formats"
ICUB = SHARED / "real_logs" / "icub" / "icub_walk_12s.mcap"

# file -> (message count, {topic: count} for some topics) from fixtures/README.md
EXPECTED = {
    "evo_nav2_turtlebot.mcap": (8197, {"/odom": 2639, "/tf": 5422, "/tf_static": 1, "/amcl_pose": 135}),
    "evo_tf_example.bag": (518, {"/tf": 517, "/tf_static": 1}),
    "evo_tf_example_ros2": (518, {"/tf": 517, "/tf_static": 1}),
    "rosbagjs_example.bag": (8647, {"/turtle1/pose": 1344, "/tf": 2688}),
    "rosbagjs_example-bz2.bag": (8647, {"/turtle1/pose": 1344, "/tf": 2688}),
    "rosbagjs_example-lz4.bag": (8647, {"/turtle1/pose": 1344, "/tf": 2688}),
    "rosbagjs_example-unsorted-chunks.bag": (None, {}),
    "rosbagjs_no-messages.bag": (0, {}),
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_fixtures_list_their_topics(name: str) -> None:
    path = FORMATS / name
    if not path.exists():
        pytest.skip(f"{path} absent")
    total, topics = EXPECTED[name]
    d = inspect_log(path)
    counts = {t["topic"]: t["count"] for t in d["topics"]}
    if total is not None:
        assert d["message_count"] == total
    for topic, n in topics.items():
        assert counts[topic] == n
    assert d["audit"]["missing"] and not d["audit"]["ready"]  # none of them holds a walking trial
    text = format_inspect(d)
    assert "missing signals" in text and all(t in text for t in topics)
    log = read_log(path)
    assert log.imu is None and log.joints is None and not log.wrenches
    assert {t.topic: t.count for t in log.topics} == counts


def test_ros1_and_ros2_parity_pair() -> None:
    a, b = FORMATS / "evo_tf_example.bag", FORMATS / "evo_tf_example_ros2"
    if not (a.exists() and b.exists()):
        pytest.skip("evo fixtures absent")
    ta, tb = read_log(a).topics, read_log(b).topics
    assert [(t.topic, t.count, t.first_ns, t.last_ns) for t in ta] == [
        (t.topic, t.count, t.first_ns, t.last_ns) for t in tb
    ]


def test_icub_log_decodes_bit_identical_to_rosbags() -> None:
    if not ICUB.exists():
        pytest.skip(f"{ICUB} absent")
    log = read_log(ICUB)
    assert log.imu is not None and log.imu.orientation_xyzw is None  # orientation_covariance[0] == -1
    assert log.joints is not None and len(log.joints.names) == 26 and log.joints.velocity is not None
    assert sorted(log.wrenches) == ["/wrench/l_sole", "/wrench/r_sole"]
    assert log.wrenches["/wrench/l_sole"].frame_id == "l_sole"
    ref: dict[str, list] = {"imu": [], "q": [], "f": [], "t": []}
    with AnyReader([ICUB]) as r:
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            if c.topic == "/imu":
                a = m.linear_acceleration
                ref["imu"].append((a.x, a.y, a.z))
                ref["t"].append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            elif c.topic == "/joint_states":
                ref["q"].append(m.position)
            elif c.topic == "/wrench/r_sole":
                ref["f"].append((m.wrench.force.x, m.wrench.force.y, m.wrench.force.z))
    order = np.argsort(ref["t"], kind="stable")
    np.testing.assert_array_equal(log.imu.specific_force_imu, np.array(ref["imu"])[order])
    np.testing.assert_array_equal(log.imu.t_ns, np.array(ref["t"])[order])
    np.testing.assert_array_equal(np.sort(log.joints.position, axis=0), np.sort(np.array(ref["q"]), axis=0))
    np.testing.assert_array_equal(
        np.sort(log.wrenches["/wrench/r_sole"].force_sensor, axis=0), np.sort(np.array(ref["f"]), axis=0)
    )
