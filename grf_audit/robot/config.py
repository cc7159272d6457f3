"""The robot configuration: what maps a log onto a robot model.

Stored as JSON (schema: ``schemas/robot_config.schema.json``). It names the URDF, the floating base, the IMU
and its mount, the feet (sole frames and contact points in the sole frame), each F/T sensor and each pressure
array with their topics, and the friction coefficient. A simulated log carries its configuration and URDF in an
MCAP metadata record (``grf_audit.robot``) so that its audit needs no flags.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grf_audit_schemas
import jsonschema
import numpy as np

from grf_audit.errors import ConfigError
from grf_audit.types import F64

METADATA_NAME = "grf_audit.robot"  # MCAP metadata record holding {"config": json, "urdf": xml}
# An F/T message's six fields, in the order of the reading's columns (force then torque, sensor frame).
FT_CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")


@dataclass(frozen=True)
class ImuConfig:
    topic: str
    link: str  # URDF link the IMU is bolted to
    xyz_link: tuple[float, float, float]  # IMU origin in the link frame, m
    rpy_link: tuple[float, float, float]  # IMU orientation in the link frame (URDF convention), rad
    use_orientation: bool  # trust the log's orientation estimate (else: estimate it)
    sensor: str | None = None  # URDF <sensor> element the mount was read from, when the config named one


@dataclass(frozen=True)
class FootConfig:
    name: str  # "left" | "right"
    sole_frame: str  # URDF frame: origin on the sole, x forward, z up (out of the ground)
    contact_points_sole: F64  # (k, 3) m, in the sole frame
    point_names: tuple[str, ...]

    @property
    def sole_polygon_bounds(self) -> tuple[float, float, float, float]:
        """x_min, x_max, y_min, y_max of the contact points (the CoP's box in the sole frame)."""
        p = self.contact_points_sole
        return float(p[:, 0].min()), float(p[:, 0].max()), float(p[:, 1].min()), float(p[:, 1].max())


@dataclass(frozen=True)
class ResponseConfig:
    """How a sensor's reading was produced from the load (``ft_sensors[].response``): a robot may log its own
    estimator's output through a low-pass, late. None fields: not declared (the verdict identifies them)."""

    lowpass_hz: float | None = None  # cut-off of the low-pass, Hz (> 0); None: not declared
    order: int = 1  # order of that low-pass: first order only
    delay_s: float | None = None  # pure delay of the reading, s (>= 0); None: not declared

    def to_json_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {"order": self.order}
        if self.lowpass_hz is not None:
            doc["lowpass_hz"] = self.lowpass_hz
        if self.delay_s is not None:
            doc["delay_s"] = self.delay_s
        return doc


@dataclass(frozen=True)
class FtSensorConfig:
    name: str
    topic: str
    foot: str
    frame: str  # URDF frame the reading is expressed in (about its origin)
    # +1: the reading is the wrench the foot exerts on the leg (ground load seen through the foot; +Fz
    # when standing). -1: the reading is the wrench of the leg on the foot (MuJoCo's convention).
    # For kind "sole_wrench", +1: the reading is the ground's wrench on the foot (+Fz when standing).
    sign: float
    # "ankle": a load cell between leg and foot (the foot's weight and inertia must be compensated);
    # "sole_wrench": the reading already is the ground's wrench on the foot (e.g. an estimate at the sole).
    kind: str = "ankle"
    # The channels the sensor measures (a subset of FT_CHANNELS, in that order): a load cell gives only fz,
    # some feet three forces. The message's other fields are never read, whatever they hold.
    channels: tuple[str, ...] = FT_CHANNELS
    response: ResponseConfig | None = None  # declared response of the reading; None: not declared

    @property
    def measured(self) -> tuple[bool, ...]:
        """Per column of the reading (FT_CHANNELS order): whether the sensor measures it."""
        return tuple(c in self.channels for c in FT_CHANNELS)


@dataclass(frozen=True)
class PressureConfig:
    name: str
    topic: str
    foot: str


@dataclass(frozen=True)
class MocapConfig:
    """Motion capture of the robot (``mocap``): a marker body tracked in the capture system's world frame,
    read for the standing-still check (the base must not travel)."""

    topic: str  # geometry_msgs/msg/PoseStamped, geometry_msgs/msg/TransformStamped or nav_msgs/msg/Odometry
    body: str  # URDF link the marker body is fixed to

    def to_json_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "body": self.body}


@dataclass(frozen=True)
class RobotConfig:
    name: str
    urdf_xml: str
    base_link: str
    imu: ImuConfig
    joint_topic: str
    joint_map: dict[str, str]  # log joint name -> URDF joint name (identity where absent)
    feet: dict[str, FootConfig]
    ft_sensors: tuple[FtSensorConfig, ...]
    pressure_sensors: tuple[PressureConfig, ...]
    friction_coefficient: float
    source: str  # where the configuration came from (a path or "log metadata"), for error messages
    # Contact-detection parameters (names of estimate.contact.ContactParams fields), global, with per-foot
    # overrides under "feet": {"touchdown_height_m": 0.006, "feet": {"left": {...}}}. None: the defaults.
    contact: dict[str, Any] | None = None
    # URDF joints the log does not carry, held at 0 rad: ``urdf_xml`` has them turned into fixed joints.
    fixed_joints: tuple[str, ...] = ()
    use_header_stamps: bool = True  # stamp samples with their header stamps (else: the log times)
    mocap: MocapConfig | None = None  # motion capture, where the robot was tracked; None: none

    def to_json_dict(self) -> dict[str, Any]:
        """The configuration as the JSON document it was read from (URDF not included)."""
        doc: dict[str, Any] = {
            "name": self.name,
            "base_link": self.base_link,
            "imu": {
                "topic": self.imu.topic,
                "link": self.imu.link,
                "xyz": list(self.imu.xyz_link),
                "rpy": list(self.imu.rpy_link),
                "use_orientation": self.imu.use_orientation,
            },
            "joint_states": {"topic": self.joint_topic, "joint_map": dict(self.joint_map)},
            "feet": {
                n: {
                    "sole_frame": f.sole_frame,
                    "contact_points": [
                        {"name": pn, "xyz": [float(v) for v in p]}
                        for pn, p in zip(f.point_names, f.contact_points_sole, strict=True)
                    ],
                }
                for n, f in self.feet.items()
            },
            "ft_sensors": [_ft_json(s) for s in self.ft_sensors],
            "pressure_sensors": [
                {"name": s.name, "topic": s.topic, "foot": s.foot} for s in self.pressure_sensors
            ],
            "friction_coefficient": self.friction_coefficient,
            "stamps": "header" if self.use_header_stamps else "log_time",
        }
        if self.contact is not None:
            doc["contact"] = self.contact
        if self.fixed_joints:
            doc["fixed_joints"] = list(self.fixed_joints)
        if self.mocap is not None:
            doc["mocap"] = self.mocap.to_json_dict()
        return doc


def _ft_json(s: FtSensorConfig) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "name": s.name,
        "topic": s.topic,
        "foot": s.foot,
        "frame": s.frame,
        "sign": s.sign,
        "kind": s.kind,
    }
    if s.channels != FT_CHANNELS:  # left out: all six (what a configuration without the field means)
        doc["channels"] = list(s.channels)
    if s.response is not None:
        doc["response"] = s.response.to_json_dict()
    return doc


def _ft_channels(s: dict[str, Any]) -> tuple[str, ...]:
    """``ft_sensors[k].channels`` (the schema has checked the names, repeats and emptiness), in FT_CHANNELS
    order; all six when left out."""
    given = s.get("channels", FT_CHANNELS)
    return tuple(c for c in FT_CHANNELS if c in given)


def _ft_response(s: dict[str, Any], where: str, source: str) -> ResponseConfig | None:
    """``ft_sensors[k].response`` (the schema has checked lowpass_hz > 0 and delay_s >= 0); the order is
    checked here, so that the error says what is supported."""
    r = s.get("response")
    if r is None:
        return None
    order = r.get("order", 1)
    if order != 1:
        raise ConfigError(
            source,
            f"invalid robot configuration at {where}/order: {order!r}; only a first-order low-pass "
            "(order 1) is supported",
        )
    lowpass, delay = r.get("lowpass_hz"), r.get("delay_s")
    return ResponseConfig(
        lowpass_hz=None if lowpass is None else float(lowpass),
        order=1,
        delay_s=None if delay is None else float(delay),
    )


def parse_config(doc: Any, urdf_xml: str | None, source: str, base_dir: Path | None = None) -> RobotConfig:
    """Validate a configuration document against its schema and build a RobotConfig.

    ``urdf_xml`` is used when given (log metadata); otherwise the document's ``urdf`` path is read, relative to
    ``base_dir``.
    """
    try:
        jsonschema.validate(doc, grf_audit_schemas.load("robot_config"))
    except jsonschema.ValidationError as err:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        raise ConfigError(source, f"invalid robot configuration at {where}: {err.message}") from err
    if urdf_xml is None:
        if "urdf" not in doc:
            raise ConfigError(source, "robot configuration has no 'urdf' and the log carries no URDF")
        urdf_path = Path(doc["urdf"])
        if not urdf_path.is_absolute() and base_dir is not None:
            urdf_path = base_dir / urdf_path
        try:
            urdf_xml = urdf_path.read_text(encoding="utf-8")
        except OSError as err:
            raise ConfigError(urdf_path, f"cannot read the URDF named by {source}: {err.strerror}") from err
    root = _parse_urdf(urdf_xml, source)
    fixed = tuple(doc.get("fixed_joints", []))
    if fixed:
        urdf_xml = _fix_joints(root, fixed, source)
    imu = doc["imu"]
    imu_link, xyz, rpy = _imu_mount(root, imu, source)
    feet = {}
    for name, f in doc["feet"].items():
        pts = np.array([p["xyz"] for p in f["contact_points"]], dtype=np.float64)
        names = tuple(p.get("name", f"p{i + 1}") for i, p in enumerate(f["contact_points"]))
        feet[name] = FootConfig(name, f["sole_frame"], pts, names)
    for s in doc.get("ft_sensors", []) + doc.get("pressure_sensors", []):
        if s["foot"] not in feet:
            raise ConfigError(
                source, f"sensor {s['name']!r} names foot {s['foot']!r}; feet are {sorted(feet)}"
            )
    for foot in doc.get("contact", {}).get("feet", {}):
        if foot not in feet:
            raise ConfigError(source, f"contact/feet names foot {foot!r}; feet are {sorted(feet)}")
    frames = _urdf_frames(root)
    frame_refs = [("base_link", doc["base_link"]), ("imu/link", imu_link)]
    frame_refs += [(f"feet/{n}/sole_frame", f.sole_frame) for n, f in feet.items()]
    frame_refs += [(f"ft_sensors/{k}/frame", s["frame"]) for k, s in enumerate(doc.get("ft_sensors", []))]
    for field_name, frame in frame_refs:
        if frame not in frames:
            raise ConfigError(
                source,
                f"invalid robot configuration at {field_name}: {frame!r} is not a link or joint of the URDF",
            )
    mocap = doc.get("mocap")
    links = {str(e.get("name")) for e in root.findall("link")}
    if mocap is not None and mocap["body"] not in links:
        raise ConfigError(
            source, f"invalid robot configuration at mocap/body: {mocap['body']!r} is not a link of the URDF"
        )
    js = doc.get("joint_states", {})
    return RobotConfig(
        name=doc["name"],
        urdf_xml=urdf_xml,
        base_link=doc["base_link"],
        imu=ImuConfig(
            topic=imu.get("topic", "/imu"),
            link=imu_link,
            xyz_link=xyz,
            rpy_link=rpy,
            use_orientation=bool(imu.get("use_orientation", True)),
            sensor=imu.get("sensor"),
        ),
        joint_topic=js.get("topic", "/joint_states"),
        joint_map=dict(js.get("joint_map", {})),
        feet=feet,
        ft_sensors=tuple(
            FtSensorConfig(
                s["name"],
                s["topic"],
                s["foot"],
                s["frame"],
                float(s.get("sign", 1.0)),
                s.get("kind", "ankle"),
                channels=_ft_channels(s),
                response=_ft_response(s, f"ft_sensors/{k}/response", source),
            )
            for k, s in enumerate(doc.get("ft_sensors", []))
        ),
        pressure_sensors=tuple(
            PressureConfig(s["name"], s["topic"], s["foot"]) for s in doc.get("pressure_sensors", [])
        ),
        friction_coefficient=float(doc.get("friction_coefficient", 0.8)),
        source=source,
        contact=doc.get("contact"),
        fixed_joints=fixed,
        use_header_stamps=doc.get("stamps", "header") == "header",
        mocap=None if mocap is None else MocapConfig(mocap["topic"], mocap["body"]),
    )


def _parse_urdf(urdf_xml: str, source: str) -> ET.Element:
    try:
        root = ET.fromstring(urdf_xml)
    except ET.ParseError as err:
        raise ConfigError(source, f"URDF is not valid XML: {err}") from err
    if root.tag != "robot":
        raise ConfigError(source, f"URDF root element is <{root.tag}>, expected <robot>")
    return root


def _urdf_frames(root: ET.Element) -> set[str]:
    return {str(e.get("name")) for e in root.findall("link")} | {
        str(e.get("name")) for e in root.findall("joint")
    }


def _fix_joints(root: ET.Element, names: tuple[str, ...], source: str) -> str:
    """The URDF with the joints ``names`` made fixed at q = 0 (their origin transform is kept)."""
    joints = {str(j.get("name")): j for j in root.findall("joint")}
    for n in names:
        j = joints.get(n)
        if j is None or j.get("type") in ("fixed", "floating", "planar"):
            movable = sorted(
                k for k, v in joints.items() if v.get("type") not in ("fixed", "floating", "planar")
            )
            raise ConfigError(
                source,
                f"invalid robot configuration at fixed_joints: {n!r} is not a moving joint of the URDF "
                f"(moving joints: {movable})",
            )
        j.set("type", "fixed")
        for tag in ("axis", "limit", "dynamics", "safety_controller", "calibration", "mimic"):
            for e in j.findall(tag):
                j.remove(e)
    return ET.tostring(root, encoding="unicode")


def _imu_mount(
    root: ET.Element, imu: dict[str, Any], source: str
) -> tuple[str, tuple[float, float, float], tuple[float, float, float]]:
    """IMU link, xyz and rpy in it: from the document, or from the URDF ``<sensor>`` element it names."""
    if "sensor" not in imu:
        if "link" not in imu:
            raise ConfigError(
                source, "invalid robot configuration at imu: give 'link' (with xyz/rpy) or 'sensor'"
            )
        xyz = tuple(float(v) for v in imu.get("xyz", [0.0, 0.0, 0.0]))
        rpy = tuple(float(v) for v in imu.get("rpy", [0.0, 0.0, 0.0]))
        return imu["link"], xyz, rpy  # type: ignore[return-value]
    if any(k in imu for k in ("link", "xyz", "rpy")):
        raise ConfigError(
            source, "invalid robot configuration at imu: 'sensor' excludes 'link', 'xyz' and 'rpy'"
        )
    name = imu["sensor"]
    # Top-level <sensor> elements only (the URDF sensor extension); Gazebo's copies under <gazebo> use <pose>.
    found = [e for e in root.findall("sensor") if e.get("name") == name]
    if not found:
        names = sorted({str(e.get("name")) for e in root.findall("sensor")})
        raise ConfigError(
            source,
            f"invalid robot configuration at imu/sensor: no <sensor name={name!r}> in the URDF "
            f"(sensors: {names[:20]}{' ...' if len(names) > 20 else ''})",
        )
    parent = found[0].find("parent")
    if parent is None or parent.get("link") is None:
        raise ConfigError(source, f"URDF <sensor name={name!r}> has no <parent link=...>")
    origin = found[0].find("origin")
    try:
        xyz_s = (origin.get("xyz") if origin is not None else None) or "0 0 0"
        rpy_s = (origin.get("rpy") if origin is not None else None) or "0 0 0"
        xyz = tuple(float(v) for v in xyz_s.split())
        rpy = tuple(float(v) for v in rpy_s.split())
    except ValueError as err:
        raise ConfigError(source, f"URDF <sensor name={name!r}> has a malformed <origin>: {err}") from err
    if len(xyz) != 3 or len(rpy) != 3:
        raise ConfigError(source, f"URDF <sensor name={name!r}> origin needs 3 values in xyz and in rpy")
    return str(parent.get("link")), xyz, rpy  # type: ignore[return-value]


def load_config_file(path: str | Path, urdf: str | Path | None = None) -> RobotConfig:
    """Read a configuration file; its ``urdf`` is relative to the file. ``urdf`` given here overrides it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(path, f"cannot read robot configuration: {err.strerror}") from err
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as err:
        raise ConfigError(path, f"robot configuration is not JSON: {err.msg} at line {err.lineno}") from err
    if urdf is not None:
        if not isinstance(doc, dict):
            raise ConfigError(path, "invalid robot configuration at (top level): not a JSON object")
        doc = {**doc, "urdf": str(Path(urdf).absolute())}
    return parse_config(doc, None, str(path), path.parent)


def config_from_metadata(metadata: dict[str, dict[str, str]], log_path: str) -> RobotConfig | None:
    """The configuration a simulated log carries, or None when the log has none."""
    rec = metadata.get(METADATA_NAME)
    if rec is None:
        return None
    try:
        doc = json.loads(rec["config"])
        urdf = rec["urdf"]
    except (KeyError, json.JSONDecodeError) as err:
        raise ConfigError(log_path, f"metadata record {METADATA_NAME!r} is malformed") from err
    return parse_config(doc, urdf, f"{log_path} (metadata {METADATA_NAME})")
