"""Read a recorded trial into arrays: MCAP files (ROS 2, CDR), ROS 1 bags and rosbag2 recordings.

``read_log(path, config)`` picks the audit's topics — the configuration's when given, else by message type
(sensor_msgs/msg/Imu, sensor_msgs/msg/JointState, geometry_msgs/msg/WrenchStamped,
grf_audit_msgs/msg/FootPressure) — decodes them into the stream dataclasses, and lists every topic.

- MCAP: ``grf_audit.io.mcap_reader`` (message indexes, NumPy over chunks; CDR decoded by ``grf_audit.io.cdr``
  and ``grf_audit.io.decode``).
- ROS 1 bags and rosbag2 directories (sqlite3 or mcap storage): rosbags' AnyReader yields the raw messages;
  ROS 1 messages are converted to CDR by rosbags, then everything goes through the same CDR decoder.

Stamps: the header stamp of each message, or its log time where the stamp is zero. Streams are sorted by
stamp. ``TopicInfo`` counts and first/last times are log times. Every problem with the file — missing, empty,
not a recording, truncated, corrupted, a topic of the wrong type — raises ``InputError(path, problem)``.
"""

from __future__ import annotations

import functools
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zstandard
from rosbags.typesys import Stores as _Stores
from rosbags.typesys import TypesysError, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from ..errors import InputError
from ..robots.config import RobotConfig
from ..types import (
    F64,
    ImuStream,
    JointStream,
    PressureStream,
    StreamIssue,
    TopicInfo,
    TrialLog,
    WrenchStream,
)
from .cdr import CdrError
from .checks import check_stream
from .decode import ChannelDecoder, imu_stream, joint_stream, pressure_stream, wrench_stream
from .decode import stamps as recorded_stamps
from .mcap_reader import LIBRARY_ERRORS, MAGIC, McapFile, McapFormatError
from .typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED, default_typestore

ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass
class Selection:
    """The topics an audit reads."""

    imu: str | None = None
    joints: str | None = None
    wrenches: list[str] = field(default_factory=list)
    pressures: list[str] = field(default_factory=list)
    point_names: dict[str, tuple[str, ...]] = field(default_factory=dict)  # pressure topic -> config's names

    def wanted(self) -> dict[str, str]:
        """topic -> expected message type."""
        out = {}
        if self.imu:
            out[self.imu] = IMU
        if self.joints:
            out[self.joints] = JOINT_STATE
        out.update({t: WRENCH_STAMPED for t in self.wrenches})
        out.update({t: FOOT_PRESSURE for t in self.pressures})
        return out


def detect_format(path: str | Path) -> str:
    """ "mcap", "ros1" or "rosbag2"; InputError for anything else."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or directory")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return "rosbag2"
        raise InputError(p, "directory is not a rosbag2 recording (no metadata.yaml)")
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from None
    if not head:
        raise InputError(p, "empty file")
    if head.startswith(MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC) and p.suffix == ".db3":
        return "rosbag2"
    raise InputError(p, "not an MCAP file or a ROS bag (unrecognised first bytes)")


def select_topics(
    types: dict[str, str], counts: dict[str, int], config: RobotConfig | None, path: str | Path
) -> Selection:
    """The audit's topics among ``types`` (topic -> message type)."""
    sel = Selection()
    if config is not None:
        want: list[tuple[str, str]] = [(config.imu.topic, IMU), (config.joint_topic, JOINT_STATE)]
        want += [(s.topic, WRENCH_STAMPED) for s in config.ft_sensors]
        want += [(s.topic, FOOT_PRESSURE) for s in config.pressure_sensors]
        for topic, typ in want:
            if topic in types and types[topic] != typ:
                raise InputError(
                    path, f"topic {topic} is {types[topic]}, the robot configuration expects {typ}"
                )
        present = [t for t, _ in want if t in types]
        sel.imu = config.imu.topic if config.imu.topic in present else None
        sel.joints = config.joint_topic if config.joint_topic in present else None
        sel.wrenches = [s.topic for s in config.ft_sensors if s.topic in present]
        sel.pressures = [s.topic for s in config.pressure_sensors if s.topic in present]
        for s in config.pressure_sensors:
            sel.point_names[s.topic] = config.feet[s.foot].point_names
        return sel

    def best(typ: str) -> str | None:
        cands = sorted((t for t, ty in types.items() if ty == typ), key=lambda t: (-counts.get(t, 0), t))
        return cands[0] if cands else None

    sel.imu = best(IMU)
    sel.joints = best(JOINT_STATE)
    sel.wrenches = sorted(t for t, ty in types.items() if ty == WRENCH_STAMPED)
    sel.pressures = sorted(t for t, ty in types.items() if ty == FOOT_PRESSURE)
    return sel


def require_configured_topics(types: dict[str, str], config: RobotConfig, path: str | Path) -> None:
    """InputError naming every topic of the configuration the log lacks (and what it has of that type)."""
    want = [(config.imu.topic, IMU, "imu")]
    want.append((config.joint_topic, JOINT_STATE, "joint_states"))
    want += [(s.topic, WRENCH_STAMPED, f"ft_sensors {s.name}") for s in config.ft_sensors]
    want += [(s.topic, FOOT_PRESSURE, f"pressure_sensors {s.name}") for s in config.pressure_sensors]
    absent = []
    for topic, typ, what in want:
        if topic not in types:
            have = sorted(t for t, ty in types.items() if ty == typ)
            absent.append(f"{topic} ({what}; the log's {typ} topics: {', '.join(have) or 'none'})")
    if absent:
        raise InputError(
            path, f"topics of the robot configuration {config.source} absent: " + "; ".join(absent)
        )


def read_log(path: str | Path, config: RobotConfig | None = None, stamps: str | None = None) -> TrialLog:
    """Read the audit's streams and the topic list of a recording (MCAP file, ROS 1 bag, rosbag2).

    stamps: "header" (each sample's header stamp; the default) or "log_time" (when the recorder wrote it);
    None takes the configuration's choice. Problems the audit can work around are in ``TrialLog.issues``.
    """
    p = Path(path)
    kind = detect_format(p)
    if stamps is None:
        stamps = "header" if config is None or config.use_header_stamps else "log_time"
    if stamps not in ("header", "log_time"):
        raise ValueError(f"stamps must be 'header' or 'log_time', not {stamps!r}")
    use_header = stamps == "header"
    try:
        if kind == "mcap":
            return _read_mcap(p, config, use_header)
        return _read_bag(p, config, use_header=use_header)
    except InputError:
        raise
    except (McapFormatError, CdrError) as err:
        raise InputError(p, str(err)) from None
    except (*LIBRARY_ERRORS, zstandard.ZstdError, OSError) as err:
        raise InputError(p, f"corrupt {kind} file: {type(err).__name__}: {err}") from None


def typestore_from_schemas(schemas: list[tuple[str, str, str]]) -> Typestore:
    """A typestore of the file's definitions (name, encoding, text), then ours and Humble's for the rest.

    Cached by the definitions: building one registers ~150 types (0.3-0.6 s), more than reading a short log.
    Callers only read the store.
    """
    return _typestore_for(tuple(schemas))


@functools.lru_cache(maxsize=16)
def _typestore_for(schemas: tuple[tuple[str, str, str], ...]) -> Typestore:
    store = get_typestore(_Stores.EMPTY)
    for name, encoding, text in schemas:
        if not text.strip():
            continue
        try:
            if encoding == "ros2msg":
                types = get_types_from_msg(text, name)
            elif encoding == "ros2idl":
                types = get_types_from_idl(text)
            else:
                continue
        except TypesysError as err:
            raise McapFormatError(f"schema {name!r} is not a valid {encoding} definition: {err}") from None
        store.register({k: v for k, v in types.items() if k not in store.fielddefs})
    fallback = default_typestore().fielddefs
    store.register({k: v for k, v in fallback.items() if k not in store.fielddefs})
    return store


def _build(
    path: Path,
    sel: Selection,
    decoders: dict[str, ChannelDecoder],
    infos: list[TopicInfo],
    metadata: dict[str, dict[str, str]],
    use_header: bool = True,
) -> TrialLog:
    def has(topic: str | None) -> bool:
        return topic is not None and topic in decoders and decoders[topic].count > 0

    try:
        imu: ImuStream | None = (
            imu_stream(decoders[sel.imu], use_header) if has(sel.imu) else None  # type: ignore[index]
        )
        joints: JointStream | None = (
            joint_stream(decoders[sel.joints], use_header) if has(sel.joints) else None  # type: ignore[index]
        )
        wrenches: dict[str, WrenchStream] = {
            t: wrench_stream(decoders[t], use_header) for t in sel.wrenches if has(t)
        }
        pressures: dict[str, PressureStream] = {
            t: pressure_stream(decoders[t], sel.point_names.get(t), use_header)
            for t in sel.pressures
            if has(t)
        }
    except (CdrError, KeyError) as err:
        raise InputError(path, f"message does not match its schema: {err}") from None
    counted = [i for i in infos if i.count]
    streams: dict[str, dict[str, F64]] = {}
    if imu is not None:
        streams[imu.topic] = {
            "angular_velocity": imu.angular_velocity_imu,
            "linear_acceleration": imu.specific_force_imu,
        }
        if imu.orientation_xyzw is not None:
            streams[imu.topic]["orientation"] = imu.orientation_xyzw
    if joints is not None:
        streams[joints.topic] = {"position": joints.position}
    for w in wrenches.values():
        streams[w.topic] = {"force": w.force_sensor, "torque": w.torque_sensor}
    for ps in pressures.values():
        streams[ps.topic] = {"normal_force": ps.normal_force}
    issues: list[StreamIssue] = []
    if streams:
        logs = {t: decoders[t].log_time() for t in streams}
        span = (min(int(v.min()) for v in logs.values()), max(int(v.max()) for v in logs.values()))
        for topic, values in streams.items():
            t_rec = recorded_stamps(decoders[topic], use_header)
            order = np.argsort(t_rec, kind="stable")  # the streams' row order (decode._order)
            unsorted = {}
            for k, v in values.items():
                u = np.empty_like(v)
                u[order] = v
                unsorted[k] = u
            issues += check_stream(topic, t_rec, logs[topic], unsorted, span)
    # The estimator's reference signals cannot carry NaN: drop those samples (reported above as non_finite);
    # the audited sensors keep theirs for the detectors to judge.
    if imu is not None:
        ok = np.isfinite(imu.angular_velocity_imu).all(1) & np.isfinite(imu.specific_force_imu).all(1)
        if imu.orientation_xyzw is not None:
            ok &= np.isfinite(imu.orientation_xyzw).all(1)
        if not ok.all() and ok.any():
            q = None if imu.orientation_xyzw is None else imu.orientation_xyzw[ok]
            imu = replace(
                imu,
                t_ns=imu.t_ns[ok],
                angular_velocity_imu=imu.angular_velocity_imu[ok],
                specific_force_imu=imu.specific_force_imu[ok],
                orientation_xyzw=q,
            )
    if joints is not None:
        cols = np.isfinite(joints.position).any(0)  # a joint never reported stays NaN: align names it
        ok = np.isfinite(joints.position[:, cols]).all(1)
        if not ok.all() and ok.any():
            vel = None if joints.velocity is None else joints.velocity[ok]
            joints = replace(joints, t_ns=joints.t_ns[ok], position=joints.position[ok], velocity=vel)
    return TrialLog(
        path=str(path),
        start_ns=min((i.first_ns for i in counted), default=0),
        end_ns=max((i.last_ns for i in counted), default=0),
        topics=tuple(sorted(infos, key=lambda i: i.topic)),
        imu=imu,
        joints=joints,
        wrenches=wrenches,
        pressures=pressures,
        metadata=metadata,
        issues=tuple(issues),
    )


def _read_mcap(path: Path, config: RobotConfig | None, use_header: bool = True) -> TrialLog:
    with McapFile(path) as mf:
        times = mf.channel_times()
        topic_types: dict[str, str] = {}
        topic_channels: dict[str, list[int]] = defaultdict(list)
        for cid, ch in mf.channels.items():
            schema = mf.schemas.get(ch.schema_id)
            typ = schema.name if schema is not None else ""
            if ch.topic in topic_types and topic_types[ch.topic] != typ:
                raise InputError(
                    path, f"topic {ch.topic} carries two message types: {topic_types[ch.topic]}, {typ}"
                )
            topic_types[ch.topic] = typ
            topic_channels[ch.topic].append(cid)
        infos = []
        counts = {}
        for topic, cids in topic_channels.items():
            ts = [times[c] for c in cids if times[c].count]
            count = sum(t.count for t in ts)
            counts[topic] = count
            first = min((t.first_ns for t in ts), default=0)
            last = max((t.last_ns for t in ts), default=0)
            infos.append(TopicInfo(topic, topic_types[topic], count, first, last))
        sel = select_topics(topic_types, counts, config, path)
        if config is not None:
            require_configured_topics(topic_types, config, path)
        wanted = sel.wanted()
        store = typestore_from_schemas(
            [(s.name, s.encoding, s.data.decode("utf-8", errors="replace")) for s in mf.schemas.values()]
        )
        decoders: dict[str, ChannelDecoder] = {}
        by_channel: dict[int, ChannelDecoder] = {}
        for topic, typ in wanted.items():
            dec = decoders[topic] = ChannelDecoder(store, typ, topic)
            for cid in topic_channels[topic]:
                enc = mf.channels[cid].message_encoding
                if enc != "cdr":
                    raise InputError(path, f"topic {topic} is encoded as {enc!r}; grf_audit reads ROS 2 CDR")
                by_channel[cid] = dec
        mf.read(by_channel)
        return _build(path, sel, decoders, infos, mf.metadata, use_header)


def _read_bag(
    path: Path, config: RobotConfig | None, decode: bool = True, use_header: bool = True
) -> TrialLog:
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path], default_typestore=default_typestore())
        reader.open()
    except Exception as err:  # rosbags raises a variety (ReaderError, sqlite, yaml, KeyError) for bad bags
        raise InputError(path, f"cannot open ROS bag: {err}") from None
    try:
        topic_types: dict[str, str] = {}
        counts: dict[str, int] = defaultdict(int)
        for c in reader.connections:
            topic_types.setdefault(c.topic, c.msgtype)
            counts[c.topic] += c.msgcount
        sel = select_topics(topic_types, counts, config, path)
        if config is not None and decode:
            require_configured_topics(topic_types, config, path)
        wanted = sel.wanted() if decode else {}
        decoders = {t: ChannelDecoder(reader.typestore, typ, t) for t, typ in wanted.items()}
        raw: dict[str, list[bytes]] = defaultdict(list)
        raw_t: dict[str, list[int]] = defaultdict(list)
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        n: dict[str, int] = defaultdict(int)
        ros1 = not reader.is2
        try:
            for conn, t, data in reader.messages():
                topic = conn.topic
                n[topic] += 1
                first.setdefault(topic, t)
                first[topic] = min(first[topic], t)
                last[topic] = max(last.get(topic, t), t)
                if topic in wanted:
                    if conn.msgtype != wanted[topic]:
                        raise InputError(path, f"topic {topic} has a connection of type {conn.msgtype}")
                    raw[topic].append(
                        bytes(reader.typestore.ros1_to_cdr(data, conn.msgtype)) if ros1 else data
                    )
                    raw_t[topic].append(t)
        except InputError:
            raise
        except Exception as err:
            raise InputError(path, f"corrupt ROS bag: {type(err).__name__}: {err}") from None
        for topic, dec in decoders.items():
            dec.add_bytes(raw[topic], np.array(raw_t[topic], dtype=np.int64))
        infos = [
            TopicInfo(t, ty, n.get(t, 0), first.get(t, 0), last.get(t, 0)) for t, ty in topic_types.items()
        ]
        return _build(path, sel, decoders, infos, {}, use_header)
    finally:
        reader.close()


def list_topics(path: str | Path) -> tuple[str, tuple[TopicInfo, ...], dict[str, dict[str, str]]]:
    """Format, topics (log-time counts and spans) and metadata records, without decoding any message."""
    p = Path(path)
    kind = detect_format(p)
    try:
        if kind == "mcap":
            with McapFile(p) as mf:
                times = mf.channel_times()
                acc: dict[str, list] = {}
                for cid, ch in mf.channels.items():
                    schema = mf.schemas.get(ch.schema_id)
                    typ = schema.name if schema is not None else ""
                    t = times[cid]
                    a = acc.setdefault(ch.topic, [typ, 0, None, None])
                    if t.count:
                        a[1] += t.count
                        a[2] = t.first_ns if a[2] is None else min(a[2], t.first_ns)
                        a[3] = t.last_ns if a[3] is None else max(a[3], t.last_ns)
                infos = [TopicInfo(k, v[0], v[1], v[2] or 0, v[3] or 0) for k, v in acc.items()]
                return kind, tuple(sorted(infos, key=lambda i: i.topic)), mf.metadata
        log = _read_bag(p, None, decode=False)
        return kind, log.topics, log.metadata
    except InputError:
        raise
    except (McapFormatError, CdrError) as err:
        raise InputError(p, str(err)) from None
    except (*LIBRARY_ERRORS, zstandard.ZstdError, OSError) as err:
        raise InputError(p, f"corrupt {kind} file: {type(err).__name__}: {err}") from None
