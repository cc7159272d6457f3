"""Motion capture: a tracked body's pose (PoseStamped, TransformStamped, Odometry) read as ``TrialLog.mocap``.

Every value is compared with rosbags' ``deserialize`` of the same messages; a ROS 1 bag and a rosbag2
directory converted from the MCAP (rosbags' converter) read the same stream. Motion capture is optional: a
configured topic that is absent, of another type or that does not decode is an "unusable" stream issue, and
the read goes on without it.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from rosbags.convert.commands import command as rosbags_convert
from rosbags.highlevel import AnyReader
from synthetic_trial import standing_recording

from grf_audit.errors import ConfigError
from grf_audit.io.decode import ODOMETRY, POSE_FIELDS, POSE_STAMPED, TRANSFORM_STAMPED
from grf_audit.io.inspect import format_inspect, inspect_log
from grf_audit.io.mcap_writer import ChannelData, header_msg, sensor_channels, write_mcap
from grf_audit.io.reader import read_log, spill_log
from grf_audit.io.typestore import default_typestore
from grf_audit.robot import suralp
from grf_audit.robot.config import MocapConfig, RobotConfig, load_config_file, parse_config
from grf_audit.sim.sensors import SensorStreams, apply_sensor_models
from grf_audit.types import TrialLog

TOPIC = "/vicon/base"
MOCAP_HZ = 100  # a capture system's rate, below the robot's 1 kHz


@pytest.fixture(scope="module")
def streams() -> SensorStreams:
    return apply_sensor_models(standing_recording(1.0), np.random.default_rng(0))


def _config(topic: str = TOPIC, body: str | None = None) -> RobotConfig:
    doc = suralp.config_document()
    doc["mocap"] = {"topic": topic, "body": body or doc["base_link"]}
    return parse_config(doc, suralp.urdf(), "robot.json")


def _poses(t_ns: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    p = np.column_stack([0.01 * np.sin(t_ns * 1e-9), rng.normal(0, 1e-3, t_ns.size), np.full(t_ns.size, 0.9)])
    q = rng.normal(size=(t_ns.size, 4))
    return p, q / np.linalg.norm(q, axis=1, keepdims=True)


def _message(typ: str, t: int, frame: str, p: np.ndarray, q: np.ndarray) -> object:
    """One message of ``typ`` holding the pose (p, q), the other fields filled with something non-zero."""
    T = default_typestore().types
    point = T["geometry_msgs/msg/Point"](*p)
    quat = T["geometry_msgs/msg/Quaternion"](*q)
    if typ == POSE_STAMPED:
        return T[typ](header_msg(t, frame), T["geometry_msgs/msg/Pose"](point, quat))
    if typ == TRANSFORM_STAMPED:
        vec = T["geometry_msgs/msg/Vector3"](*p)
        return T[typ](header_msg(t, frame), "base", T["geometry_msgs/msg/Transform"](vec, quat))
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        T["geometry_msgs/msg/Pose"](point, quat), np.arange(36.0)
    )
    zero = T["geometry_msgs/msg/Vector3"](0.1, 0.2, 0.3)
    twist = T["geometry_msgs/msg/TwistWithCovariance"](T["geometry_msgs/msg/Twist"](zero, zero), np.ones(36))
    return T[typ](header_msg(t, frame), "base", pose, twist)


def _pose_channel(
    typ: str, t_ns: np.ndarray, p: np.ndarray, q: np.ndarray, topic: str = TOPIC, cut: int = 0
) -> ChannelData:
    """Messages serialised one by one; the world frame's name changes midway (two message shapes). ``cut``
    bytes taken off the end of every message from the second half on (messages that do not decode)."""
    store = default_typestore()
    payloads = []
    for k, t in enumerate(t_ns):
        frame = "world" if k < t_ns.size // 2 else "vicon_world_frame"
        data = bytes(store.serialize_cdr(_message(typ, int(t), frame, p[k], q[k]), typ))
        payloads.append(data[: len(data) - cut] if cut and k >= t_ns.size // 2 else data)
    return ChannelData(topic, typ, t_ns, None, {}, tuple(payloads))


def _write(
    path: Path, streams: SensorStreams, typ: str = POSE_STAMPED, nan_rows: slice | None = None, cut: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t0 = int(streams.joints.t_ns[0])
    t_ns = t0 + np.arange(0, int(streams.joints.t_ns[-1]) - t0, 10**9 // MOCAP_HZ, dtype=np.int64)
    p, q = _poses(t_ns, np.random.default_rng(1))
    if nan_rows is not None:
        p[nan_rows] = np.nan  # a marker body out of view
    write_mcap(path, [*sensor_channels(streams), _pose_channel(typ, t_ns, p, q, cut=cut)], {})
    return t_ns, p, q


def _reference(path: Path, topic: str = TOPIC) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Stamps, positions, orientations and frame ids of ``topic`` by rosbags' deserialisation."""
    t, p, q, frames = [], [], [], []
    with AnyReader([path], default_typestore=default_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        for c, _, raw in r.messages(conns):
            m = r.deserialize(raw, c.msgtype)
            pos_path, rot_path = POSE_FIELDS[c.msgtype]
            pos, rot = m, m
            for name in pos_path.split("."):
                pos = getattr(pos, name)
            for name in rot_path.split("."):
                rot = getattr(rot, name)
            t.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            p.append((pos.x, pos.y, pos.z))
            q.append((rot.x, rot.y, rot.z, rot.w))
            frames.append(m.header.frame_id)
    return np.array(t, dtype=np.int64), np.array(p), np.array(q), frames


@pytest.mark.parametrize("typ", [POSE_STAMPED, TRANSFORM_STAMPED, ODOMETRY])
def test_pose_decodes_as_rosbags(tmp_path: Path, streams: SensorStreams, typ: str) -> None:
    path = tmp_path / "mocap.mcap"
    t_ns, p, _ = _write(path, streams, typ)
    log = read_log(path, _config())
    ref_t, ref_p, ref_q, frames = _reference(path)
    assert log.mocap is not None and log.mocap.topic == TOPIC
    np.testing.assert_array_equal(log.mocap.t_ns, ref_t)
    np.testing.assert_array_equal(log.mocap.position_world, ref_p)
    np.testing.assert_array_equal(log.mocap.orientation_xyzw, ref_q)
    assert log.mocap.frame_id == frames[0] == "world"
    np.testing.assert_array_equal(ref_p, p)  # and rosbags reads what was written
    assert log.issues == ()  # a clean stream: no issue, none added to the others'
    assert log.imu is not None and log.joints is not None  # the audit's streams are still read


def test_no_mocap_without_the_configuration_entry(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "mocap.mcap"
    _write(path, streams)
    cfg = _config()
    assert read_log(path, replace(cfg, mocap=None)).mocap is None
    assert read_log(path).mocap is None  # no configuration, none in the log's metadata


def test_the_logs_own_configuration_declares_mocap(tmp_path: Path, streams: SensorStreams) -> None:
    from grf_audit.robot.config import METADATA_NAME

    t0 = int(streams.joints.t_ns[0])
    t_ns = t0 + np.arange(0, 10**9, 10**7, dtype=np.int64)
    p, q = _poses(t_ns, np.random.default_rng(2))
    doc = {
        **suralp.config_document(),
        "mocap": {"topic": TOPIC, "body": suralp.config_document()["base_link"]},
    }
    meta = {METADATA_NAME: {"config": json.dumps(doc), "urdf": suralp.urdf()}}
    path = tmp_path / "self.mcap"
    write_mcap(path, [*sensor_channels(streams), _pose_channel(POSE_STAMPED, t_ns, p, q)], meta)
    log = read_log(path)
    assert log.mocap is not None
    np.testing.assert_array_equal(log.mocap.position_world, p)
    d = inspect_log(path)  # inspect reads what the audit reads, and checks it
    assert d["audit"]["mocap"] == TOPIC and f"motion capture {TOPIC}" in format_inspect(d)
    (row,) = [r for r in d["topics"] if r["topic"] == TOPIC]
    assert row["checked"] and row["stamp_rate_hz"] == pytest.approx(MOCAP_HZ, rel=1e-3)


def test_bags_converted_from_the_mcap_read_the_same_stream(tmp_path: Path, streams: SensorStreams) -> None:
    mcap = tmp_path / "mocap.mcap"
    _write(mcap, streams)
    cfg = _config()
    whole = read_log(mcap, cfg).mocap
    assert whole is not None
    ros1, db3 = tmp_path / "mocap.bag", tmp_path / "mocap_db3"
    assert rosbags_convert(srcs=[mcap], dst=ros1, dst_typestore="ros1_noetic") == 0
    assert rosbags_convert(srcs=[mcap], dst=db3, dst_storage="sqlite3") == 0
    for bag in (ros1, db3):
        got = read_log(bag, cfg).mocap
        assert got is not None, bag
        np.testing.assert_array_equal(got.t_ns, whole.t_ns)
        np.testing.assert_array_equal(got.position_world, whole.position_world)
        np.testing.assert_array_equal(got.orientation_xyzw, whole.orientation_xyzw)
        assert got.frame_id == whole.frame_id


def test_lost_marker_rows_are_reported_and_dropped(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "nan.mcap"
    t_ns, p, _ = _write(path, streams, nan_rows=slice(20, 25))
    log = read_log(path, _config())
    assert log.mocap is not None
    assert np.isfinite(log.mocap.position_world).all() and log.mocap.t_ns.size == t_ns.size - 5
    bad = [i for i in log.issues if i.topic == TOPIC and i.kind == "non_finite"]
    assert [(i.start_ns, i.end_ns) for i in bad] == [(int(t_ns[20]), int(t_ns[24]))]
    # The gap the dropped rows leave is the stream's own, not a gap of its stamps.
    assert not [i for i in log.issues if i.topic != TOPIC]


def _unusable(log: TrialLog, topic: str) -> str:
    found = [i for i in log.issues if i.topic == topic and i.kind == "unusable"]
    assert len(found) == 1, log.issues
    return found[0].detail


def test_absent_or_wrong_type_mocap_is_reported_not_an_error(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "mocap.mcap"
    _write(path, streams)
    log = read_log(path, _config("/vicon/nothing"))
    assert log.mocap is None and "absent" in _unusable(log, "/vicon/nothing")
    assert log.imu is not None and log.joints is not None and log.wrenches
    imu_topic = streams.imu.topic
    log = read_log(path, _config(imu_topic))
    assert log.mocap is None and "sensor_msgs/msg/Imu" in _unusable(log, imu_topic)
    assert log.imu is not None and log.imu.t_ns.size == streams.imu.t_ns.size  # the IMU is still the IMU


def test_undecodable_mocap_is_reported_and_left_out(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "cut.mcap"
    _write(path, streams, cut=5)  # the second half of the messages lose their last bytes
    cfg = _config()
    log = read_log(path, cfg)
    assert log.mocap is None and "not used" in _unusable(log, TOPIC)
    healthy = read_log(path, replace(cfg, mocap=None))
    assert log.joints is not None and healthy.joints is not None
    np.testing.assert_array_equal(log.joints.position, healthy.joints.position)
    assert [i for i in log.issues if i.topic != TOPIC] == list(healthy.issues)


def test_windows_slice_the_mocap_stream(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "mocap.mcap"
    t_ns, _, _ = _write(path, streams)
    spilled = spill_log(path, tmp_path / "spill", _config())
    try:
        lo, hi = int(t_ns[10]) + 1, int(t_ns[40])
        window = spilled.window(lo, hi).mocap
        whole = spilled.window().mocap
        assert window is not None and whole is not None
        inside = (whole.t_ns >= lo) & (whole.t_ns < hi)
        np.testing.assert_array_equal(window.t_ns, whole.t_ns[inside])
        np.testing.assert_array_equal(window.position_world, whole.position_world[inside])
        assert spilled.summary().mocap is None  # the summary holds no stream
    finally:
        spilled.close()


def test_mocap_config_round_trip_and_validation(tmp_path: Path) -> None:
    cfg = _config()
    doc = cfg.to_json_dict()
    assert doc["mocap"] == {"topic": TOPIC, "body": cfg.base_link}
    again = parse_config(doc, suralp.urdf(), "again.json")
    assert again.mocap == cfg.mocap == MocapConfig(TOPIC, cfg.base_link)
    assert again.to_json_dict() == doc
    assert "mocap" not in replace(cfg, mocap=None).to_json_dict()
    bad = {**doc, "mocap": {"topic": TOPIC, "body": "no_such_link"}}
    (tmp_path / "robot.urdf").write_text(suralp.urdf())
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({**bad, "urdf": "robot.urdf"}))
    with pytest.raises(ConfigError, match="mocap/body") as err:
        load_config_file(path)
    assert str(path) in str(err.value)
    for broken in ({"topic": TOPIC}, {"topic": "", "body": cfg.base_link}, {**doc["mocap"], "rate": 100}):
        path.write_text(json.dumps({**doc, "mocap": broken, "urdf": "robot.urdf"}))
        with pytest.raises(ConfigError, match="mocap"):
            load_config_file(path)
