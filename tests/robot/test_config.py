"""Robot configuration: the schema's extensions (URDF sensors, fixed joints, contact thresholds, F/T kinds),
errors that name the field, and the shipped iCub configuration against its real recording."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path

from grf_audit.errors import ConfigError, InputError
from grf_audit.estimate.align import align
from grf_audit.io.reader import read_log
from grf_audit.robot import suralp
from grf_audit.robot.config import load_config_file, parse_config
from grf_audit.robot.model import RobotModel

ICUB_CONFIG = REPO / "sample_logs" / "robots" / "icub.json"
WRISTS = {f"{s}_wrist_{j}" for s in "lr" for j in ("prosup", "pitch", "yaw")}


def _icub_doc() -> dict:
    return json.loads(ICUB_CONFIG.read_text())


def _parse(doc: dict):
    return parse_config(doc, suralp.urdf(), "cfg.json")


def test_icub_config_reads_its_urdf_and_sensor(tmp_path: Path) -> None:
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    c = load_config_file(ICUB_CONFIG)
    # The mount of <sensor name="root_link_imu_acc"> in the URDF: tilted 120 deg about x, -90 deg about z.
    assert c.imu.link == "root_link" and c.imu.sensor == "root_link_imu_acc"
    assert c.imu.xyz_link == pytest.approx((0.085155, -0.011, -0.112309))
    assert c.imu.rpy_link == pytest.approx((-2.09439521059, 0.0, -1.57079632679))
    assert not c.imu.use_orientation
    assert {s.kind for s in c.ft_sensors} == {"sole_wrench"}
    moving = set(RobotModel.from_config(c).moving_joints)
    assert len(moving) == 26 and not moving & WRISTS
    RobotModel.from_config(c)  # Pinocchio loads the URDF with the wrists fixed
    # Copied elsewhere with an absolute URDF path, or given the URDF explicitly, it is the same robot.
    doc = _icub_doc()
    doc["urdf"] = str(urdf)
    (tmp_path / "icub.json").write_text(json.dumps(doc))
    assert load_config_file(tmp_path / "icub.json").urdf_xml == c.urdf_xml
    shutil.copy(ICUB_CONFIG, tmp_path / "rel.json")  # its relative URDF path now leads nowhere
    with pytest.raises(ConfigError, match="cannot read the URDF named by"):
        load_config_file(tmp_path / "rel.json")
    assert load_config_file(tmp_path / "rel.json", urdf=urdf).urdf_xml == c.urdf_xml


def test_round_trip_and_defaults() -> None:
    c = _parse(suralp.config_document())
    assert all(s.kind == "ankle" for s in c.ft_sensors) and c.contact is None and c.use_header_stamps
    again = _parse(c.to_json_dict())
    assert again.to_json_dict() == c.to_json_dict()
    doc = suralp.config_document()
    doc["contact"] = {"touchdown_height_m": 0.008, "feet": {"left": {"min_duration_s": 0.05}}}
    doc["stamps"] = "log_time"
    c = _parse(doc)
    assert c.contact == doc["contact"] and not c.use_header_stamps
    assert _parse(c.to_json_dict()).contact == doc["contact"]


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (
            lambda d: d["feet"]["left"]["contact_points"][0].update(xyz=[0.0, 0.1]),
            "feet/left/contact_points/0/xyz",
        ),
        (lambda d: d["ft_sensors"][0].update(kind="wrist"), "ft_sensors/0/kind"),
        (lambda d: d["imu"].update(sensor="imu_acc"), "imu"),
        (lambda d: d["imu"].pop("link"), "imu"),
        (lambda d: d.update(contact={"touchdown_height": 0.01}), "contact"),
        (
            lambda d: d.update(contact={"feet": {"left": {"touchdown_height_m": -1}}}),
            "contact/feet/left/touchdown_height_m",
        ),
        (lambda d: d.update(contact={"feet": {"middle": {}}}), "contact/feet names foot 'middle'"),
        (lambda d: d.update(fixed_joints=["l_wrist"]), "fixed_joints: 'l_wrist' is not a moving joint"),
        (lambda d: d.update(stamps="receive"), "stamps"),
        (
            lambda d: d["ft_sensors"][1].update(frame="r_ankle_ft"),
            "ft_sensors/1/frame: 'r_ankle_ft' is not a link",
        ),
        (lambda d: d.update(base_link="pelvis"), "base_link: 'pelvis'"),
    ],
)
def test_invalid_configuration_names_the_field(edit, field: str) -> None:
    doc = suralp.config_document()
    edit(doc)
    with pytest.raises(ConfigError, match="cfg.json") as err:
        _parse(doc)
    assert field in str(err.value)


def test_imu_sensor_must_exist_in_the_urdf() -> None:
    doc = suralp.config_document()
    doc["imu"] = {"topic": "/imu", "sensor": "root_link_imu_acc"}
    with pytest.raises(ConfigError, match=r"imu/sensor: no <sensor name='root_link_imu_acc'>"):
        _parse(doc)


def test_urdf_that_does_not_load() -> None:
    with pytest.raises(ConfigError, match="URDF is not valid XML"):
        parse_config(suralp.config_document(), "<robot name='x'><link name='a'></robot>", "cfg.json")
    with pytest.raises(ConfigError, match="root element is <sdf>"):
        parse_config(suralp.config_document(), "<sdf/>", "cfg.json")
    # Valid XML with every frame present, but a joint whose parent link does not exist: Pinocchio refuses it.
    broken = suralp.urdf().replace('<parent link="trunk"/>', '<parent link="nowhere"/>', 1)
    assert broken != suralp.urdf()
    c = parse_config(suralp.config_document(), broken, "cfg.json")
    with pytest.raises(ConfigError, match="cfg.json"):
        RobotModel.from_config(c)


def test_icub_log_reads_with_its_config_and_joint_names_are_checked() -> None:
    log_path = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    shared_path("real_logs", "icub", "iCubGenova04.urdf")
    c = load_config_file(ICUB_CONFIG)
    log = read_log(log_path, c)
    assert log.issues == ()
    assert log.imu is not None and log.imu.orientation_xyzw is None
    a = align(log, RobotModel.from_config(c))
    assert a.n == 1188 and not set(a.joint_names) & WRISTS and a.missing_joints == ()
    # This recorder stamped each message's log time with its header stamp: both clocks read the same.
    lt = read_log(log_path, c, stamps="log_time")
    assert lt.imu is not None and np.array_equal(lt.imu.t_ns, log.imu.t_ns)
    doc = _icub_doc()
    doc["urdf"] = str(shared_path("real_logs", "icub", "iCubGenova04.urdf"))
    doc["joint_states"]["joint_map"] = {"l_knee": "left_knee"}
    bad = parse_config(doc, None, "icub_renamed.json")
    with pytest.raises(ConfigError, match=r"joints \['l_knee'\] of the URDF are not in /joint_states") as err:
        align(read_log(log_path, bad), RobotModel.from_config(bad))
    assert isinstance(err.value, InputError) and "icub_renamed.json" in str(err.value)
    doc["joint_states"]["joint_map"] = {}
    doc["fixed_joints"] = []
    with pytest.raises(ConfigError, match="wrist"):
        align(
            read_log(log_path, parse_config(doc, None, "x.json")),
            RobotModel.from_config(parse_config(doc, None, "x.json")),
        )


def test_ft_channels_and_response_parse_and_round_trip() -> None:
    doc = suralp.config_document()
    assert all(s.channels == ("fx", "fy", "fz", "tx", "ty", "tz") for s in _parse(doc).ft_sensors)
    assert all(s.response is None for s in _parse(doc).ft_sensors)
    doc["ft_sensors"][0]["channels"] = ["fz", "fx", "fy"]  # any order: kept in the message's order
    doc["ft_sensors"][1]["channels"] = ["fz"]
    doc["ft_sensors"][0]["response"] = {"lowpass_hz": 3, "delay_s": 0.004}
    doc["ft_sensors"][1]["response"] = {"order": 1}
    c = _parse(doc)
    left, right = c.ft_sensors
    assert left.channels == ("fx", "fy", "fz") and right.channels == ("fz",)
    assert left.measured == (True, True, True, False, False, False)
    assert right.measured == (False, False, True, False, False, False)
    assert left.response is not None and left.response.lowpass_hz == 3.0 and left.response.delay_s == 0.004
    assert right.response is not None and right.response.lowpass_hz is None and right.response.delay_s is None
    again = _parse(c.to_json_dict())
    assert again.ft_sensors == c.ft_sensors and again.to_json_dict() == c.to_json_dict()
    # All six is what leaving the field out means: the written document leaves it out.
    assert "channels" not in _parse(suralp.config_document()).to_json_dict()["ft_sensors"][0]


@pytest.mark.parametrize(
    ("ft", "message"),
    [
        ({"channels": ["fz", "mz"]}, "ft_sensors/0/channels/1: 'mz' is not one of"),
        ({"channels": ["fz", "fz"]}, "ft_sensors/0/channels: ['fz', 'fz'] has non-unique elements"),
        ({"channels": []}, "ft_sensors/0/channels"),
        ({"channels": "fz"}, "ft_sensors/0/channels: 'fz' is not of type 'array'"),
        ({"response": {"lowpass_hz": 0}}, "ft_sensors/0/response/lowpass_hz"),
        ({"response": {"lowpass_hz": -3}}, "ft_sensors/0/response/lowpass_hz"),
        ({"response": {"delay_s": -0.01}}, "ft_sensors/0/response/delay_s"),
        ({"response": {"order": 2}}, "ft_sensors/0/response/order: 2; only a first-order low-pass"),
        ({"response": {"cutoff": 3}}, "ft_sensors/0/response"),
        ({"response": 3}, "ft_sensors/0/response"),
    ],
)
def test_ft_channels_and_response_errors_name_file_and_field(ft: dict, message: str) -> None:
    doc = suralp.config_document()
    doc["ft_sensors"][0].update(ft)
    with pytest.raises(ConfigError, match="cfg.json") as err:
        _parse(doc)
    assert message in str(err.value)
