"""Read a recorded trial into arrays: MCAP files (ROS 2, CDR), ROS 1 bags and rosbag2 recordings.

``read_log(path, config)`` picks the audit's topics — the configuration's when given, else by message type
(sensor_msgs/msg/Imu, sensor_msgs/msg/JointState, geometry_msgs/msg/WrenchStamped,
grf_audit_msgs/msg/FootPressure) — decodes them into the stream dataclasses, and lists every topic.

- MCAP: ``grf_audit.io.mcap_reader`` (message indexes, NumPy over chunks; CDR decoded by ``grf_audit.io.cdr``
  and ``grf_audit.io.decode``).
- ROS 1 bags: ``grf_audit.io.ros1_bag`` (the index and the chunks' messages located with NumPy), decoded
  with the bag's own definitions (Header with ``seq``, ROS 1 ``time``) under ROS 1's serialisation rules.
- rosbag2 directories (sqlite3 or mcap storage): rosbags' AnyReader yields the raw CDR messages.

Stamps: the header stamp of each message, or its log time where the stamp is zero. Streams are sorted by
stamp. ``TopicInfo`` counts and first/last times are log times. Every problem with the file — missing, empty,
not a recording, truncated, corrupted, a topic of the wrong type — raises ``InputError(path, problem)``.
"""

from __future__ import annotations

import functools
import json
import tempfile
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from numpy.typing import NDArray
from rosbags.typesys import Stores as _Stores
from rosbags.typesys import TypesysError, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from grf_audit.errors import InputError
from grf_audit.io import ros1_bag
from grf_audit.io.cdr import CdrError
from grf_audit.io.decode import (
    POSE_FIELDS,
    ChannelDecoder,
    imu_batch,
    joint_batch,
    pose_batch,
    pressure_batch,
    wrench_batch,
)
from grf_audit.io.mcap_reader import LIBRARY_ERRORS, MAGIC, McapFile, McapFormatError
from grf_audit.io.store import SpilledLog, SpillWriter
from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED, default_typestore
from grf_audit.robot.config import FT_CHANNELS, METADATA_NAME, RobotConfig
from grf_audit.types import TopicInfo, TrialLog

_BAG_BATCH_MESSAGES = 20_000  # raw bag messages decoded and spilled at a time
SQLITE_MAGIC = b"SQLite format 3\x00"


@dataclass
class Selection:
    """The topics an audit reads."""

    imu: str | None = None
    joints: str | None = None
    wrenches: list[str] = field(default_factory=list)
    pressures: list[str] = field(default_factory=list)
    point_names: dict[str, tuple[str, ...]] = field(default_factory=dict)  # pressure topic -> config's names
    # F/T topic -> which of fx fy fz tx ty tz the configured sensor measures (absent: all six)
    wrench_measured: dict[str, tuple[bool, ...]] = field(default_factory=dict)
    # Motion capture (optional): its topic and message type (one of decode.POSE_FIELDS), and the topics an
    # audit was asked to read but cannot, with why (reported as "unusable" stream issues, never an error).
    mocap: str | None = None
    mocap_type: str = ""
    unusable: dict[str, str] = field(default_factory=dict)

    def wanted(self) -> dict[str, str]:
        """topic -> expected message type."""
        out = {}
        if self.imu:
            out[self.imu] = IMU
        if self.joints:
            out[self.joints] = JOINT_STATE
        out.update({t: WRENCH_STAMPED for t in self.wrenches})
        out.update({t: FOOT_PRESSURE for t in self.pressures})
        if self.mocap:
            out[self.mocap] = self.mocap_type
        return out

    def select_mocap(self, topic: str | None, types: dict[str, str], source: str) -> None:
        """Read ``topic`` as motion capture when the log has it with a pose type; else say why not."""
        self.mocap, self.mocap_type = None, ""
        if topic is None:
            return
        typ = types.get(topic)
        if typ is None:
            self.unusable[topic] = f"motion capture topic of {source} absent from the log: not used"
        elif typ not in POSE_FIELDS:
            self.unusable[topic] = (
                f"motion capture topic of {source} is {typ}, not one of {', '.join(sorted(POSE_FIELDS))}: "
                "not used"
            )
        else:
            self.mocap, self.mocap_type = topic, typ

    def drop_mocap(self, why: str) -> None:
        """Give up the motion capture stream (it is optional: reported, the audit goes on without it)."""
        if self.mocap:
            self.unusable[self.mocap] = f"motion capture not used: {why}"
        self.mocap, self.mocap_type = None, ""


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
    if head.startswith(ros1_bag.MAGIC):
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
        for f in config.ft_sensors:
            if not all(f.measured):
                sel.wrench_measured[f.topic] = f.measured
        if config.mocap is not None:
            sel.select_mocap(config.mocap.topic, types, f"the robot configuration {config.source}")
        return sel

    def best(typ: str) -> str | None:
        cands = sorted((t for t, ty in types.items() if ty == typ), key=lambda t: (-counts.get(t, 0), t))
        return cands[0] if cands else None

    sel.imu = best(IMU)
    sel.joints = best(JOINT_STATE)
    sel.wrenches = sorted(t for t, ty in types.items() if ty == WRENCH_STAMPED)
    sel.pressures = sorted(t for t, ty in types.items() if ty == FOOT_PRESSURE)
    return sel


def _declared_channels(metadata: dict[str, dict[str, str]]) -> dict[str, tuple[bool, ...]]:
    """F/T topic -> measured channels, as the configuration the log carries declares them (none: {}). Read
    from the JSON alone: validating the whole configuration (80 ms) is the audit's, once it has the log, and
    reports what this leaves aside."""
    try:
        doc = json.loads(metadata[METADATA_NAME]["config"])
        sensors = doc.get("ft_sensors", [])
        declared = {s["topic"]: s["channels"] for s in sensors if isinstance(s, dict) and "channels" in s}
    except (KeyError, TypeError, AttributeError, ValueError):
        return {}
    return {
        t: tuple(c in chans for c in FT_CHANNELS)
        for t, chans in declared.items()
        if isinstance(t, str) and isinstance(chans, list) and any(c in chans for c in FT_CHANNELS)
    }


def _declared_mocap(metadata: dict[str, dict[str, str]]) -> str | None:
    """The motion capture topic the configuration the log carries declares (None: none). From the JSON
    alone, as ``_declared_channels``: the audit validates the configuration once it has the log."""
    try:
        topic = json.loads(metadata[METADATA_NAME]["config"])["mocap"]["topic"]
    except (KeyError, TypeError, ValueError):
        return None
    return topic if isinstance(topic, str) else None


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
    The whole trial in memory; ``spill_log`` reads it to disk for a windowed (streaming) audit.
    """
    with tempfile.TemporaryDirectory(prefix="grf_audit-read-") as scratch:
        spilled = spill_log(path, Path(scratch), config, stamps)
        return spilled.window()


def spill_log(
    path: str | Path, directory: Path, config: RobotConfig | None = None, stamps: str | None = None
) -> SpilledLog:
    """Read a recording batch by batch into ``directory`` (see ``grf_audit.io.store``); memory holds one
    batch (an MCAP chunk, or a few thousand bag messages) and the streams' stamps."""
    p = Path(path)
    kind = detect_format(p)
    if stamps is None:
        stamps = "header" if config is None or config.use_header_stamps else "log_time"
    if stamps not in ("header", "log_time"):
        raise ValueError(f"stamps must be 'header' or 'log_time', not {stamps!r}")
    use_header = stamps == "header"
    writer = SpillWriter(directory)
    try:
        if kind == "mcap":
            infos, metadata, sel = _read_mcap(p, config, writer, use_header)
        else:
            infos, metadata, sel = _read_bag(p, config, writer, use_header=use_header)
    except InputError:
        raise
    except BaseException as err:
        known = _input_error(p, kind, err)
        if known is None:
            raise
        raise known from None
    return SpilledLog(
        str(p), writer, tuple(sorted(infos, key=lambda i: i.topic)), metadata, sel.wanted(), sel.unusable
    )


def _input_error(path: Path, kind: str, err: BaseException) -> InputError | None:
    """The one-line error a reading error is reported as (None: not a problem of the file)."""
    if isinstance(err, InputError):
        return err
    if isinstance(err, McapFormatError | CdrError):
        return InputError(path, str(err))
    if isinstance(err, (*LIBRARY_ERRORS, zstandard.ZstdError, OSError)):
        return InputError(path, f"corrupt {kind} file: {type(err).__name__}: {err}")
    return None


def typestore_from_schemas(
    schemas: list[tuple[str, str, str]], needed: tuple[str, ...] | None = None
) -> Typestore:
    """A typestore of the file's definitions (name, encoding, text), then ours and Humble's for the rest.

    With ``needed`` (the message types to decode), ours and Humble's are added only when the file's
    definitions leave one of the types those messages are made of undefined: registering them costs more
    (~0.3 s) than reading a short log, and a file that carries its schemas does not need them. Cached by
    the arguments. Callers only read the store.
    """
    return _typestore_for(tuple(schemas), needed)


@functools.lru_cache(maxsize=16)
def _typestore_for(schemas: tuple[tuple[str, str, str], ...], needed: tuple[str, ...] | None) -> Typestore:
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
        try:
            store.register({k: v for k, v in types.items() if k not in store.fielddefs})
        except SyntaxError:  # rosbags writes a class per type: a type name no identifier can hold
            raise McapFormatError(f"schema {name!r} defines a type whose name is not valid") from None
    if needed is not None and _defined(store, needed):
        return store
    fallback = default_typestore().fielddefs
    store.register({k: v for k, v in fallback.items() if k not in store.fielddefs})
    return store


def _defined(store: Typestore, types: tuple[str, ...]) -> bool:
    """Whether ``types`` and every type their fields are made of have a definition in ``store``."""
    todo, seen = list(types), set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in store.fielddefs:
            return False
        descs: list[Any] = [desc for _, desc in store.fielddefs[name][1]]
        while descs:
            kind, arg = descs.pop()
            if kind == Nodetype.NAME:
                todo.append(str(arg))
            elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                descs.append(arg[0])
    return True


def _spill_batch(
    path: Path, sel: Selection, decoders: dict[str, ChannelDecoder], writer: SpillWriter, use_header: bool
) -> None:
    """Decode one batch's messages into streams (recording order) and append them to ``writer``."""
    try:
        for topic, dec in decoders.items():
            if dec.count == 0:
                continue
            log = dec.log_time()
            if topic == sel.imu:
                writer.add_imu(imu_batch(dec, use_header), log)
            elif topic == sel.joints:
                writer.add_joints(joint_batch(dec, use_header), log)
            elif topic == sel.mocap:
                continue  # below
            elif topic in sel.wrenches:
                writer.add_wrench(wrench_batch(dec, use_header), log, sel.wrench_measured.get(topic))
            elif topic in sel.pressures:
                writer.add_pressure(pressure_batch(dec, sel.point_names.get(topic), use_header), log)
    except (CdrError, KeyError) as err:
        raise InputError(path, f"message does not match its schema: {err}") from None
    mocap = decoders.get(sel.mocap) if sel.mocap else None
    if mocap is None or mocap.count == 0 or mocap.broken:
        return
    try:  # optional: a stream that does not decode is reported and left out, the audit goes on
        batch = pose_batch(mocap, use_header)
    except (CdrError, KeyError, ValueError) as err:
        assert mocap.errors is not None
        mocap.errors.append(f"message does not match its schema: {err}")
        return
    writer.add_pose(batch, mocap.log_time())


def _decoder(store: Typestore, typ: str, topic: str, sel: Selection, ros1: bool = False) -> ChannelDecoder:
    """A topic's decoder: a tolerant one for the optional motion capture (``ChannelDecoder.errors``)."""
    return ChannelDecoder(store, typ, topic, ros1=ros1, errors=[] if topic == sel.mocap else None)


def _mocap_errors(sel: Selection, decoders: dict[str, ChannelDecoder]) -> None:
    """Motion capture that failed to decode is dropped from the selection (its rows spilled so far with it)."""
    dec = decoders.get(sel.mocap) if sel.mocap else None
    if dec is not None and dec.errors:
        sel.drop_mocap(dec.errors[0])


def _read_mcap(
    path: Path, config: RobotConfig | None, writer: SpillWriter, use_header: bool = True
) -> tuple[list[TopicInfo], dict[str, dict[str, str]], Selection]:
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
        else:  # the audit will take the log's own configuration: its sensors' channels apply already
            sel.wrench_measured = _declared_channels(mf.metadata)
            sel.select_mocap(_declared_mocap(mf.metadata), topic_types, f"the log's metadata {METADATA_NAME}")
        if sel.mocap and any(mf.channels[c].message_encoding != "cdr" for c in topic_channels[sel.mocap]):
            sel.drop_mocap("its messages are not ROS 2 CDR")
        wanted = sel.wanted()
        store = typestore_from_schemas(
            [(s.name, s.encoding, s.data.decode("utf-8", errors="replace")) for s in mf.schemas.values()],
            tuple(sorted(set(wanted.values()))),
        )
        for topic in wanted:
            for cid in topic_channels[topic]:
                enc = mf.channels[cid].message_encoding
                if enc != "cdr":
                    raise InputError(path, f"topic {topic} is encoded as {enc!r}; grf_audit reads ROS 2 CDR")
        decoders = {t: _decoder(store, typ, t, sel) for t, typ in wanted.items()}

        def fresh() -> dict[int, ChannelDecoder]:
            decoders.update({t: d.fresh() for t, d in decoders.items()})
            return {cid: decoders[t] for t in wanted for cid in topic_channels[t]}

        channels = {cid for t in wanted for cid in topic_channels[t]}
        for _ in mf.read_batches(fresh, channels):
            _spill_batch(path, sel, decoders, writer, use_header)
        _mocap_errors(sel, decoders)
        return infos, mf.metadata, sel


def _read_bag(
    path: Path,
    config: RobotConfig | None,
    writer: SpillWriter | None,
    decode: bool = True,
    use_header: bool = True,
) -> tuple[list[TopicInfo], dict[str, dict[str, str]], Selection]:
    """A ROS 1 bag (``grf_audit.io.ros1_bag``) or a rosbag2 recording (rosbags' AnyReader)."""
    from rosbags.highlevel import AnyReader

    ros1 = detect_format(path) == "ros1"
    reader: Any = None
    try:
        if ros1:
            bag = ros1_bag.Bag(path)
            conns = [(c.topic, c.msgtype, bag.index[c.id].shape[0]) for c in bag.connections]
        else:
            reader = AnyReader([path], default_typestore=default_typestore())
            reader.open()
            conns = [(c.topic, c.msgtype, c.msgcount) for c in reader.connections]
    except Exception as err:  # rosbags raises a variety (ReaderError, sqlite, yaml, KeyError) for bad bags
        raise InputError(path, f"cannot open ROS bag: {err}") from None
    try:
        topic_types: dict[str, str] = {}
        counts: dict[str, int] = defaultdict(int)
        for topic, typ, count in conns:
            topic_types.setdefault(topic, typ)
            counts[topic] += count
        sel = select_topics(topic_types, counts, config, path)
        if config is not None and decode:
            require_configured_topics(topic_types, config, path)
        if sel.mocap and any(t == sel.mocap and ty != sel.mocap_type for t, ty, _ in conns):
            sel.drop_mocap("its connections carry more than one message type")
        wanted = sel.wanted() if decode and writer is not None else {}
        for topic, typ, _ in conns:
            if topic in wanted and typ != wanted[topic]:
                raise InputError(path, f"topic {topic} has a connection of type {typ}")
        decoders: dict[str, ChannelDecoder] = {}

        def spill(fill: Callable[[str, ChannelDecoder], None]) -> None:
            # One batch decoded and spilled: memory holds a batch, not the bag.
            assert writer is not None
            decoders.update({t: d.fresh() for t, d in decoders.items()})
            for topic, dec in decoders.items():
                fill(topic, dec)
            _spill_batch(path, sel, decoders, writer, use_header)

        try:
            if ros1:
                ids: dict[str, list[int]] = defaultdict(list)
                for c in bag.connections:
                    ids[c.topic].append(c.id)
                infos = [_topic_info(t, ty, [bag.index[c] for c in ids[t]]) for t, ty in topic_types.items()]
                if wanted:  # parsing the definitions costs: only to decode
                    store = bag.typestore([c for t in wanted for c in ids[t]])
                    decoders.update({t: _decoder(store, ty, t, sel, ros1=True) for t, ty in wanted.items()})
                for batch in bag.batches({t: ids[t] for t in wanted}):
                    spill(batch.add_to)
            else:
                decoders.update({t: _decoder(reader.typestore, ty, t, sel) for t, ty in wanted.items()})
                infos = _rosbag2_messages(reader, topic_types, wanted, spill)
            _mocap_errors(sel, decoders)
        except InputError:
            raise
        except Exception as err:
            raise InputError(path, f"corrupt ROS bag: {type(err).__name__}: {err}") from None
        return infos, {}, sel
    finally:
        if reader is not None:
            reader.close()


def _topic_info(topic: str, typ: str, entries: list[NDArray[np.int64]]) -> TopicInfo:
    """Count and log-time span of a ROS 1 bag's topic, from the index entries of its connections."""
    t = np.concatenate([np.zeros(0, np.int64), *(e[:, 0] for e in entries)])
    span = (int(t.min()), int(t.max())) if t.size else (0, 0)
    return TopicInfo(topic, typ, int(t.size), *span)


def _rosbag2_messages(
    reader: Any,
    topic_types: dict[str, str],
    wanted: dict[str, str],
    spill: Callable[[Callable[[str, ChannelDecoder], None]], None],
) -> list[TopicInfo]:
    """Every message of a rosbag2 recording, those of ``wanted`` spilled a batch at a time; the topics."""
    raw: dict[str, list[bytes]] = defaultdict(list)
    raw_t: dict[str, list[int]] = defaultdict(list)
    pending = 0

    def flush() -> None:
        spill(lambda t, dec: dec.add_bytes(raw[t], np.array(raw_t[t], dtype=np.int64)))
        raw.clear()
        raw_t.clear()

    first: dict[str, int] = {}
    last: dict[str, int] = {}
    n: dict[str, int] = defaultdict(int)
    for conn, t, data in reader.messages():
        topic = conn.topic
        n[topic] += 1
        first[topic] = min(first.get(topic, t), t)
        last[topic] = max(last.get(topic, t), t)
        if topic in wanted:
            raw[topic].append(data)
            raw_t[topic].append(t)
            pending += 1
            if pending >= _BAG_BATCH_MESSAGES:
                flush()
                pending = 0
    if pending:
        flush()
    return [TopicInfo(t, ty, n.get(t, 0), first.get(t, 0), last.get(t, 0)) for t, ty in topic_types.items()]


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
        infos, metadata, _ = _read_bag(p, None, None, decode=False)
        return kind, tuple(sorted(infos, key=lambda i: i.topic)), metadata
    except InputError:
        raise
    except (McapFormatError, CdrError) as err:
        raise InputError(p, str(err)) from None
    except (*LIBRARY_ERRORS, zstandard.ZstdError, OSError) as err:
        raise InputError(p, f"corrupt {kind} file: {type(err).__name__}: {err}") from None
