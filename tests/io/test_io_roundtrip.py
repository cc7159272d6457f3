"""Write a synthetic trial as MCAP, read it back: same arrays, readable by rosbags and mcap, atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import grf_audit_schemas
import jsonschema
import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from synthetic_trial import standing_recording
from test_io_ros1 import noetic_store

from grf_audit.errors import MissingExtraError
from grf_audit.io import mcap_writer
from grf_audit.io.mcap_writer import write_sensor_streams
from grf_audit.io.reader import read_log
from grf_audit.robot.config import config_from_metadata
from grf_audit.sim.faults import parse_fault
from grf_audit.sim.sensors import apply_sensor_models
from grf_audit.sim.simulate import output_paths, simulate_trial, truth_table, write_trial

REC = standing_recording(1.5, seed=4)


def _assert_streams_equal(log, streams) -> None:
    np.testing.assert_array_equal(log.imu.t_ns, streams.imu.t_ns)
    np.testing.assert_array_equal(log.imu.angular_velocity_imu, streams.imu.angular_velocity_imu)
    np.testing.assert_array_equal(log.imu.specific_force_imu, streams.imu.specific_force_imu)
    np.testing.assert_array_equal(log.imu.orientation_xyzw, streams.imu.orientation_xyzw)
    assert log.imu.frame_id == "imu"
    assert log.joints.names == streams.joints.names
    np.testing.assert_array_equal(log.joints.position, streams.joints.position)
    np.testing.assert_array_equal(log.joints.velocity, streams.joints.velocity)
    for s in streams.ft.values():
        w = log.wrenches[s.topic]
        assert w.frame_id == s.frame_id
        np.testing.assert_array_equal(w.t_ns, s.t_ns)
        np.testing.assert_array_equal(w.force_sensor, s.force_sensor)
        np.testing.assert_array_equal(w.torque_sensor, s.torque_sensor)
    for s in streams.pressure.values():
        p = log.pressures[s.topic]
        assert (p.frame_id, p.point_names) == (s.frame_id, s.point_names)
        np.testing.assert_array_equal(p.t_ns, s.t_ns)
        np.testing.assert_array_equal(p.normal_force, s.normal_force)


@pytest.mark.parametrize("chunk_size", [mcap_writer.CHUNK_SIZE, 20_000])
def test_round_trip_is_exact(tmp_path: Path, chunk_size: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mcap_writer, "CHUNK_SIZE", chunk_size)
    streams = apply_sensor_models(REC, np.random.default_rng(0))
    path = tmp_path / "t.mcap"
    stats = mcap_writer.write_mcap(
        path, mcap_writer.sensor_channels(streams), mcap_writer.robot_metadata(), chunk_size=chunk_size
    )
    assert stats.messages == 6 * REC.n and (stats.chunks > 10) == (chunk_size < 100_000)
    log = read_log(path)
    _assert_streams_equal(log, streams)
    assert log.start_ns == streams.start_ns and log.end_ns == int(streams.imu.t_ns[-1])
    assert {t.topic: (t.msgtype, t.count) for t in log.topics} == {
        "/imu": ("sensor_msgs/msg/Imu", REC.n),
        "/joint_states": ("sensor_msgs/msg/JointState", REC.n),
        "/ft/left": ("geometry_msgs/msg/WrenchStamped", REC.n),
        "/ft/right": ("geometry_msgs/msg/WrenchStamped", REC.n),
        "/foot_pressure/left": ("grf_audit_msgs/msg/FootPressure", REC.n),
        "/foot_pressure/right": ("grf_audit_msgs/msg/FootPressure", REC.n),
    }
    assert all(abs(t.rate_hz - 1000.0) < 1e-6 for t in log.topics)
    config = config_from_metadata(log.metadata, str(path))
    assert config is not None and config.name == "suralp_like" and "<robot" in config.urdf_xml
    # With the configuration the same topics are chosen.
    _assert_streams_equal(read_log(path, config), streams)


def test_other_readers_agree(tmp_path: Path) -> None:
    streams = apply_sensor_models(REC, np.random.default_rng(5))
    path = tmp_path / "t.mcap"
    write_sensor_streams(path, streams)
    with open(path, "rb") as f:  # mcap's own reader, every CRC checked
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        assert sum(1 for _ in reader.iter_messages()) == 6 * REC.n
        assert [m.name for m in reader.iter_metadata()] == ["grf_audit.robot"]
    with AnyReader([path]) as r:
        conn = [c for c in r.connections if c.topic == "/ft/right"]
        fz = [r.deserialize(raw, c.msgtype).wrench.force.z for c, _, raw in r.messages(connections=conn)]
        conn = [c for c in r.connections if c.topic == "/foot_pressure/left"]
        p = [r.deserialize(raw, c.msgtype).normal_force for c, _, raw in r.messages(connections=conn)]
    np.testing.assert_array_equal(fz, streams.ft["ft_right"].force_sensor[:, 2])
    np.testing.assert_array_equal(np.array(p), streams.pressure["pressure_left"].normal_force)


def test_write_trial_outputs(tmp_path: Path) -> None:
    faults = [parse_fault("ft_right.fz:bias:+80@0.2-0.9"), parse_fault("pressure_left:dropout@1.0-1.2")]
    res = write_trial(tmp_path / "trial.mcap", REC, seed=3, faults=faults)
    assert res.files == output_paths(tmp_path / "trial")
    doc = json.loads(res.faults_path.read_text())
    jsonschema.validate(doc, grf_audit_schemas.load("faults"))
    assert doc[0]["magnitude"] == 80.0 and doc[1]["type"] == "dropout"
    log = read_log(res.mcap_path)
    assert log.pressures["/foot_pressure/left"].t_ns.size == REC.n - 200
    truth = pd.read_parquet(res.truth_path)
    assert truth["t_ns"].dtype == np.int64 and len(truth) == REC.n
    np.testing.assert_array_equal(truth["t_ns"].to_numpy(), log.imu.t_ns)
    schema = grf_audit_schemas.load("truth")
    assert list(truth.columns) == ["t_ns", *[c for c in schema["required"] if c != "t_ns"]]
    for row in truth.iloc[[0, 700, -1]].to_dict("records"):
        row = {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in row.items()}
        row = {k: (bool(v) if isinstance(v, np.bool_) else v) for k, v in row.items()}
        jsonschema.validate(row, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({k: v for k, v in row.items() if k != "left.fz"}, schema)
    np.testing.assert_allclose(truth["left.fz"] + truth["right.fz"], 114.0 * 9.81)
    healthy = write_trial(tmp_path / "healthy", REC, seed=3)
    assert json.loads(healthy.faults_path.read_text()) == []
    # Same seed: the noise is the same with or without faults (separate generators).
    a = read_log(healthy.mcap_path).wrenches["/ft/left"].force_sensor
    np.testing.assert_array_equal(a, log.wrenches["/ft/left"].force_sensor)
    assert truth_table(REC, apply_sensor_models(REC, np.random.default_rng(0))).shape == truth.shape


def test_failed_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", broken)
    with pytest.raises(OSError, match="disk full"):
        write_trial(tmp_path / "trial", REC)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    monkeypatch.setattr(mcap_writer.zstandard.ZstdCompressor, "compress", broken)
    with pytest.raises(OSError):
        write_trial(tmp_path / "trial", REC)
    assert list(tmp_path.iterdir()) == []


def test_simulate_without_mujoco_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(__import__("sys").modules, "mujoco", None)
    with pytest.raises(MissingExtraError, match=r"grf-audit\[sim\]"):
        simulate_trial(tmp_path / "t", duration_s=0.1)


@pytest.mark.parametrize("layout", ["unchunked", "chunks_without_message_index", "mcap_default"])
def test_files_of_mcaps_own_writer(tmp_path: Path, layout: str) -> None:
    """Valid MCAP without summary or message indexes is read record by record, to the same arrays."""
    from mcap.writer import IndexType, Writer

    from grf_audit.io.cdr import encode_rows
    from grf_audit.io.typestore import ros2msg_schema

    streams = apply_sensor_models(standing_recording(0.3), np.random.default_rng(6))
    channels = mcap_writer.sensor_channels(streams)
    path = tmp_path / f"{layout}.mcap"
    with open(path, "wb") as f:
        if layout == "unchunked":
            w = Writer(
                f,
                use_chunking=False,
                index_types=IndexType.NONE,
                use_statistics=False,
                use_summary_offsets=False,
                repeat_channels=False,
                repeat_schemas=False,
            )
        elif layout == "chunks_without_message_index":
            w = Writer(f, index_types=IndexType.CHUNK)
        else:
            w = Writer(f)
        w.start("ros2", "test")
        ids = []
        for ch in channels:
            sid = w.register_schema(ch.type_name, "ros2msg", ros2msg_schema(ch.type_name))
            ids.append(w.register_channel(ch.topic, "cdr", sid))
        rows = [encode_rows(ch.layout, ch.values, ch.t_ns.size) for ch in channels]
        for i in range(channels[0].t_ns.size):
            for cid, ch, r in zip(ids, channels, rows, strict=True):
                w.add_message(cid, int(ch.t_ns[i]), r[i].tobytes(), int(ch.t_ns[i]))
        w.finish()
    log = read_log(path)
    _assert_streams_equal(log, streams)
    assert sum(t.count for t in log.topics) == 6 * streams.imu.t_ns.size


@pytest.mark.parametrize("kind", ["rosbag2", "ros1"])
def test_bags_read_to_the_same_arrays(tmp_path: Path, kind: str) -> None:
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    from grf_audit.io.cdr import encode_rows
    from grf_audit.io.typestore import default_typestore

    store = default_typestore()
    streams = apply_sensor_models(standing_recording(0.2), np.random.default_rng(7))
    channels = mcap_writer.sensor_channels(streams)
    path = tmp_path / ("trial" if kind == "rosbag2" else "trial.bag")
    writer = Writer2(path, version=9) if kind == "rosbag2" else Writer1(path)
    # A ROS 1 bag holds ROS 1 definitions (Header with seq), which rosbags' cdr_to_ros1 bytes fit.
    defs = store if kind == "rosbag2" else noetic_store()
    with writer:
        conns = [writer.add_connection(ch.topic, ch.type_name, typestore=defs) for ch in channels]
        rows = [encode_rows(ch.layout, ch.values, ch.t_ns.size) for ch in channels]
        for i in range(channels[0].t_ns.size):
            for conn, ch, r in zip(conns, channels, rows, strict=True):
                data = r[i].tobytes()
                if kind == "ros1":
                    data = bytes(store.cdr_to_ros1(data, ch.type_name))
                writer.write(conn, int(ch.t_ns[i]), data)
    log = read_log(path)
    _assert_streams_equal(log, streams)
    assert log.start_ns == streams.start_ns
