"""Bad input never gives a traceback: InputError naming the file and the problem."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_trial import standing_recording

from grf_audit.errors import InputError
from grf_audit.io.inspect import inspect_log
from grf_audit.io.mcap_writer import write_sensor_streams
from grf_audit.io.reader import read_log
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.sim.sensors import apply_sensor_models


@pytest.fixture(scope="module")
def good_mcap(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("good") / "good.mcap"
    write_sensor_streams(path, apply_sensor_models(standing_recording(1.0), np.random.default_rng(0)))
    return path.read_bytes()


def _expect(path: Path, problem: str) -> None:
    for fn in (read_log, inspect_log):
        with pytest.raises(InputError, match=problem) as err:
            fn(path)
        assert str(path) in str(err.value) and err.value.path == str(path)


def test_missing_empty_and_foreign_files(tmp_path: Path) -> None:
    _expect(tmp_path / "nope.mcap", "no such file")
    (tmp_path / "empty.mcap").write_bytes(b"")
    _expect(tmp_path / "empty.mcap", "empty file")
    (tmp_path / "text.mcap").write_text("hello, not a log\n")
    _expect(tmp_path / "text.mcap", "not an MCAP file or a ROS bag")
    (tmp_path / "dir").mkdir()
    _expect(tmp_path / "dir", "no metadata.yaml")
    (tmp_path / "fake.bag").write_bytes(b"#ROSBAG V2.0\n" + bytes(50))
    _expect(tmp_path / "fake.bag", "ROS bag")


def test_truncated_mcap(tmp_path: Path, good_mcap: bytes) -> None:
    for cut in (len(good_mcap) // 2, len(good_mcap) - 3, 12):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(good_mcap[:cut])
        _expect(p, "truncated")


def test_corrupted_chunk(tmp_path: Path, good_mcap: bytes) -> None:
    data = bytearray(good_mcap)
    first_chunk = data.index(b"zstd")  # compression string of the first chunk record
    mid = first_chunk + 4000
    data[mid : mid + 64] = bytes(64)
    p = tmp_path / "corrupt.mcap"
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match="chunk at byte") as err:
        read_log(p)
    assert str(p) in str(err.value)


def test_corrupted_summary(tmp_path: Path, good_mcap: bytes) -> None:
    data = bytearray(good_mcap)
    data[-60:-8] = b"\xff" * 52  # footer and the end of the summary
    p = tmp_path / "summary.mcap"
    p.write_bytes(bytes(data))
    _expect(p, "corrupt mcap file")


def test_topic_of_the_wrong_type(tmp_path: Path, good_mcap: bytes) -> None:
    doc = suralp.config_document()
    doc["imu"]["topic"] = "/ft/left"
    config = parse_config(doc, suralp.urdf(), "test")
    p = tmp_path / "good.mcap"
    p.write_bytes(good_mcap)
    with pytest.raises(InputError, match="/ft/left is geometry_msgs/msg/WrenchStamped"):
        read_log(p, config)


def test_flipped_byte_in_a_compressed_chunk(tmp_path: Path, good_mcap: bytes) -> None:
    first_chunk = good_mcap.index(b"zstd")
    for k, at in enumerate((first_chunk + 40, first_chunk + 1000, first_chunk + 3000)):
        data = bytearray(good_mcap)
        data[at] ^= 0x5A
        p = tmp_path / f"flip{k}.mcap"
        p.write_bytes(bytes(data))
        with pytest.raises(InputError, match="chunk at byte") as err:
            read_log(p)
        assert str(p) in str(err.value)


def test_unknown_message_type_on_a_configured_topic(tmp_path: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "vendor.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema("vendor_msgs/msg/Inertial", "ros2msg", b"float64 x\n")
        cid = w.register_channel("/imu", "cdr", sid)
        w.add_message(cid, log_time=1, data=b"\x00\x01\x00\x00" + bytes(8), publish_time=1)
        w.finish()
    config = parse_config(suralp.config_document(), suralp.urdf(), "cfg.json")
    with pytest.raises(InputError, match="/imu is vendor_msgs/msg/Inertial, the robot configuration expects"):
        read_log(p, config)
    assert read_log(p).imu is None  # without a configuration it is just another topic


def test_configured_topic_absent(tmp_path: Path, good_mcap: bytes) -> None:
    doc = suralp.config_document()
    doc["ft_sensors"][0]["topic"] = "/ft/left_ankle"
    config = parse_config(doc, suralp.urdf(), "cfg.json")
    p = tmp_path / "good.mcap"
    p.write_bytes(good_mcap)
    with pytest.raises(
        InputError, match=r"cfg.json absent: /ft/left_ankle \(ft_sensors .*WrenchStamped topics: /ft/l"
    ):
        read_log(p, config)
