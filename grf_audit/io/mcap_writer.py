"""Write sensor streams as an MCAP file: ROS 2 profile, CDR messages, ros2msg schemas, zstd chunks, indexed.

A 1-hour trial at 1 kHz is ~22 million messages, so nothing here runs Python per message. Each topic's
messages share one CDR layout (fixed frame ids, names and array lengths): one message is serialised by
rosbags (the reference serialiser), its layout taken as a template (``grf_audit.io.cdr``) and every message's
numbers laid into a copy of it by NumPy (bit-identical to rosbags, tested). Messages of all topics are merged
in log-time order, cut into chunks of ~1 MiB, each chunk assembled with its MessageIndex records by array
operations, compressed, and the summary (schemas, channels, statistics, chunk and metadata indexes, summary
offsets) written after the data, as the MCAP specification lays out. The record encodings themselves are
``mcap``'s (``mcap.records``).

The file is written under a temporary name beside the target and renamed at the end: a failure leaves no
half-written output.
"""

from __future__ import annotations

import itertools
import json
import os
import struct
import time
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from numpy.typing import NDArray

from grf_audit.io.cdr import Layout, encode_rows, layout_of
from grf_audit.io.typestore import (
    FOOT_PRESSURE,
    IMU,
    JOINT_STATE,
    WRENCH_STAMPED,
    default_typestore,
    ros2msg_schema,
)
from grf_audit.robot import suralp
from grf_audit.robot.config import METADATA_NAME
from grf_audit.sim.sensors import SensorStreams
from grf_audit.types import I64, ImuStream, JointStream, PressureStream, WrenchStream

MAGIC = b"\x89MCAP0\r\n"
CHUNK_SIZE = 1 << 20  # uncompressed bytes per chunk, as mcap's own writer
ZSTD_LEVEL = 3
LIBRARY = "grf_audit mcap_writer (numpy CDR)"
# A Message record: opcode u8, record length u64, channel id u16, sequence u32, log and publish time u64.
_MSG_HEADER = np.dtype(
    [("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)
_MSG_HEADER_SIZE = _MSG_HEADER.itemsize  # 31


@dataclass(frozen=True)
class ChannelData:
    """One topic ready to write: every message shares ``layout``; ``values`` fills its numeric fields.
    A topic of a few messages of varying size (status texts) gives them serialised in ``payloads`` instead."""

    topic: str
    type_name: str
    t_ns: I64  # (n,) log time = publish time = header stamp
    layout: Layout | None
    values: dict[str, NDArray]  # numeric field path -> (n,) or (n, count)
    payloads: tuple[bytes, ...] | None = None  # (n,) CDR messages, when ``layout`` is None

    def record_sizes(self) -> I64:
        """Bytes of each message's Message record."""
        if self.payloads is not None:
            return _MSG_HEADER_SIZE + np.array([len(p) for p in self.payloads], dtype=np.int64)
        assert self.layout is not None
        return np.full(self.t_ns.shape[0], _MSG_HEADER_SIZE + self.layout.size, dtype=np.int64)


@dataclass(frozen=True)
class WriteStats:
    path: str
    messages: int
    chunks: int
    bytes: int
    seconds: float

    @property
    def messages_per_s(self) -> float:
        return self.messages / self.seconds if self.seconds > 0 else float("inf")


def robot_metadata() -> dict[str, dict[str, str]]:
    """The metadata record that makes a simulated log self-describing (config + URDF)."""
    return {METADATA_NAME: {"config": json.dumps(suralp.config_document()), "urdf": suralp.urdf()}}


def write_mcap(
    path: str | Path,
    channels: list[ChannelData],
    metadata: dict[str, dict[str, str]] | None = None,
    chunk_size: int = CHUNK_SIZE,
    more: Iterable[list[ChannelData]] = (),
) -> WriteStats:
    """Write the channels (and metadata records) to ``path`` atomically. ``more``: later blocks of the same
    channels in the same order, each written when it comes (a long log's messages need not all be in memory)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    start = time.perf_counter()
    try:
        with open(tmp, "wb") as f:
            n_msgs, n_chunks = _McapFile(f).write(channels, metadata or {}, chunk_size, more)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return WriteStats(str(path), n_msgs, n_chunks, path.stat().st_size, time.perf_counter() - start)


# --- streams -> channels ------------------------------------------------------------------------------------


def stamp_values(t_ns: I64) -> dict[str, NDArray]:
    sec, nsec = np.divmod(t_ns.astype(np.int64), 1_000_000_000)
    if sec.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        raise ValueError("stamps beyond the int32 seconds of builtin_interfaces/msg/Time")
    return {"header.stamp.sec": sec.astype(np.int32), "header.stamp.nanosec": nsec.astype(np.uint32)}


def message_layout(type_name: str, msg: Any) -> Layout:
    store = default_typestore()
    return layout_of(store, type_name, bytes(store.serialize_cdr(msg, type_name)))


def header_msg(t_ns: int, frame_id: str) -> Any:
    T = default_typestore().types
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
    )


def imu_channel(
    s: ImuStream,
    cov_orientation: tuple[float, float, float],
    cov_gyro: tuple[float, float, float],
    cov_accel: tuple[float, float, float],
) -> ChannelData:
    """sensor_msgs/msg/Imu; without an orientation estimate orientation_covariance[0] = -1 (REP 145)."""
    T = default_typestore().types
    n = s.t_ns.shape[0]
    have_q = s.orientation_xyzw is not None
    q = s.orientation_xyzw if s.orientation_xyzw is not None else np.zeros((n, 4))
    cov_q = np.diag(cov_orientation).ravel() if have_q else np.r_[-1.0, np.zeros(8)]
    vec, quat = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    msg = T[IMU](
        header=header_msg(s.t_ns[0] if n else 0, s.frame_id),
        orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=cov_q,
        angular_velocity=vec(x=0.0, y=0.0, z=0.0),
        angular_velocity_covariance=np.diag(cov_gyro).ravel(),
        linear_acceleration=vec(x=0.0, y=0.0, z=0.0),
        linear_acceleration_covariance=np.diag(cov_accel).ravel(),
    )
    values = stamp_values(s.t_ns)
    for i, a in enumerate("xyzw"):
        values[f"orientation.{a}"] = q[:, i]
    for i, a in enumerate("xyz"):
        values[f"angular_velocity.{a}"] = s.angular_velocity_imu[:, i]
        values[f"linear_acceleration.{a}"] = s.specific_force_imu[:, i]
    return ChannelData(s.topic, IMU, s.t_ns, message_layout(IMU, msg), values)


def joint_channel(s: JointStream) -> ChannelData:
    T = default_typestore().types
    j = len(s.names)
    nvel = j if s.velocity is not None else 0
    msg = T[JOINT_STATE](
        header=header_msg(s.t_ns[0] if s.t_ns.size else 0, ""),
        name=list(s.names),
        position=np.zeros(j),
        velocity=np.zeros(nvel),
        effort=np.zeros(0),
    )
    values = stamp_values(s.t_ns)
    values["position"] = s.position
    if s.velocity is not None:
        values["velocity"] = s.velocity
    return ChannelData(s.topic, JOINT_STATE, s.t_ns, message_layout(JOINT_STATE, msg), values)


def wrench_channel(s: WrenchStream) -> ChannelData:
    T = default_typestore().types
    vec = T["geometry_msgs/msg/Vector3"]
    zero = vec(x=0.0, y=0.0, z=0.0)
    msg = T[WRENCH_STAMPED](
        header=header_msg(s.t_ns[0] if s.t_ns.size else 0, s.frame_id),
        wrench=T["geometry_msgs/msg/Wrench"](force=zero, torque=zero),
    )
    values = stamp_values(s.t_ns)
    for i, a in enumerate("xyz"):
        values[f"wrench.force.{a}"] = s.force_sensor[:, i]
        values[f"wrench.torque.{a}"] = s.torque_sensor[:, i]
    return ChannelData(s.topic, WRENCH_STAMPED, s.t_ns, message_layout(WRENCH_STAMPED, msg), values)


def pressure_channel(s: PressureStream) -> ChannelData:
    T = default_typestore().types
    msg = T[FOOT_PRESSURE](
        header=header_msg(s.t_ns[0] if s.t_ns.size else 0, s.frame_id),
        point_names=list(s.point_names),
        normal_force=np.zeros(len(s.point_names)),
    )
    values = stamp_values(s.t_ns)
    values["normal_force"] = s.normal_force
    return ChannelData(s.topic, FOOT_PRESSURE, s.t_ns, message_layout(FOOT_PRESSURE, msg), values)


# --- the file -----------------------------------------------------------------------------------------------


class _McapFile:
    """Writes one MCAP file to an open binary stream (data section CRC kept as it goes)."""

    def __init__(self, f: Any) -> None:
        self.f = f
        self.pos = 0
        self.crc = 0
        self.rb = RecordBuilder()

    def _emit(self, data: bytes | memoryview) -> int:
        """Write bytes of the data section; returns the offset they start at."""
        at = self.pos
        self.f.write(data)
        self.crc = zlib.crc32(data, self.crc)
        self.pos += len(data)
        return at

    def _record(self, rec: Any) -> tuple[int, int]:
        rec.write(self.rb)
        data = self.rb.end()
        return self._emit(data), len(data)

    def write(
        self,
        channels: list[ChannelData],
        metadata: dict[str, dict[str, str]],
        chunk_size: int,
        more: Iterable[list[ChannelData]] = (),
    ) -> tuple[int, int]:
        self._emit(MAGIC)
        self._record(Header(profile="ros2", library=LIBRARY))
        schemas: dict[str, Schema] = {}
        for ch in channels:
            if ch.type_name not in schemas:
                schemas[ch.type_name] = Schema(
                    id=len(schemas) + 1,
                    name=ch.type_name,
                    encoding="ros2msg",
                    data=ros2msg_schema(ch.type_name),
                )
        chans = [
            Channel(
                id=i + 1,
                topic=ch.topic,
                message_encoding="cdr",
                schema_id=schemas[ch.type_name].id,
                metadata={},
            )
            for i, ch in enumerate(channels)
        ]
        for s in schemas.values():
            self._record(s)
        for c in chans:
            self._record(c)
        metadata_indexes = []
        for name, data in metadata.items():
            offset, length = self._record(Metadata(name=name, metadata=dict(data)))
            metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

        chunk_indexes = []
        counts = dict.fromkeys(range(1, len(channels) + 1), 0)
        all_t: list[int] = []
        for block in itertools.chain([channels], more):
            chunk_indexes += self._write_chunks(block, chunk_size)
            for i, ch in enumerate(block):
                counts[i + 1] += int(ch.t_ns.shape[0])
            all_t += [int(f(ch.t_ns)) for ch in block if ch.t_ns.size for f in (np.min, np.max)]

        self._record(DataEnd(data_section_crc=self.crc))
        stats = Statistics(
            attachment_count=0,
            channel_count=len(chans),
            channel_message_counts=counts,
            chunk_count=len(chunk_indexes),
            message_count=sum(counts.values()),
            message_end_time=max(all_t, default=0),
            message_start_time=min(all_t, default=0),
            metadata_count=len(metadata_indexes),
            schema_count=len(schemas),
        )
        self._write_summary(list(schemas.values()), chans, stats, chunk_indexes, metadata_indexes)
        return stats.message_count, stats.chunk_count

    def _write_chunks(self, channels: list[ChannelData], chunk_size: int) -> list[ChunkIndex]:
        if not channels:
            return []
        all_size = np.concatenate([ch.record_sizes() for ch in channels])
        all_t = np.concatenate([ch.t_ns.astype(np.int64) for ch in channels])
        all_ch = np.concatenate(
            [np.full(ch.t_ns.shape[0], i, dtype=np.int16) for i, ch in enumerate(channels)]
        )
        all_idx = np.concatenate([np.arange(ch.t_ns.shape[0], dtype=np.int64) for ch in channels])
        # Log-time order; channels in their given order at equal times (each topic keeps its own order).
        order = np.lexsort((all_ch, all_t))
        all_t, all_ch, all_idx, all_size = all_t[order], all_ch[order], all_idx[order], all_size[order]
        ends = np.cumsum(all_size)
        cuts = np.searchsorted(
            ends, np.arange(chunk_size, int(ends[-1]) if ends.size else 0, chunk_size), side="right"
        )
        bounds = np.unique(np.concatenate([[0], cuts, [all_t.size]]))
        compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        indexes = []
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            indexes.append(
                self._write_chunk(channels, all_size[a:b], all_t[a:b], all_ch[a:b], all_idx[a:b], compressor)
            )
        return indexes

    def _write_chunk(
        self,
        channels: list[ChannelData],
        sizes: I64,
        t: I64,
        ch: NDArray[np.int16],
        idx: I64,
        compressor: zstandard.ZstdCompressor,
    ) -> ChunkIndex:
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        total = int(sizes.sum())
        buf = np.empty(total, dtype=np.uint8)
        present = np.unique(ch)
        index_blobs: list[tuple[int, bytes]] = []
        for c in present.tolist():
            sel = np.flatnonzero(ch == c)
            rows = idx[sel]
            lo, hi = int(rows[0]), int(rows[-1]) + 1  # a topic's messages in one chunk are consecutive
            cd = channels[c]
            head = np.empty(hi - lo, dtype=_MSG_HEADER)
            head["op"] = Opcode.MESSAGE
            head["len"] = sizes[sel] - 9
            head["channel"] = c + 1
            head["seq"] = (np.arange(lo, hi) & 0xFFFFFFFF).astype(np.uint32)
            head["log"] = cd.t_ns[lo:hi]
            head["pub"] = cd.t_ns[lo:hi]
            head_bytes = head.view(np.uint8).reshape(hi - lo, _MSG_HEADER_SIZE)
            if cd.payloads is not None:  # a few messages of their own sizes: one by one
                for k, at in enumerate(offsets[sel].tolist()):
                    payload = np.frombuffer(cd.payloads[lo + k], dtype=np.uint8)
                    buf[at : at + _MSG_HEADER_SIZE] = head_bytes[k]
                    buf[at + _MSG_HEADER_SIZE : at + _MSG_HEADER_SIZE + payload.size] = payload
            else:
                assert cd.layout is not None
                data = encode_rows(cd.layout, {k: v[lo:hi] for k, v in cd.values.items()}, hi - lo)
                recs = np.empty((hi - lo, _MSG_HEADER_SIZE + cd.layout.size), dtype=np.uint8)
                recs[:, :_MSG_HEADER_SIZE] = head_bytes
                recs[:, _MSG_HEADER_SIZE:] = data
                _scatter_rows(buf, offsets[sel], recs)
            pairs = np.empty((hi - lo, 2), dtype="<u8")
            pairs[:, 0] = t[sel]
            pairs[:, 1] = offsets[sel]
            blob = pairs.tobytes()
            index_blobs.append(
                (c + 1, struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(blob), c + 1, len(blob)) + blob)
            )
        raw = buf.tobytes()
        compressed = compressor.compress(raw)
        start_t, end_t = int(t.min()), int(t.max())
        chunk_offset, chunk_length = self._record(
            Chunk(
                compression="zstd",
                data=compressed,
                message_start_time=start_t,
                message_end_time=end_t,
                uncompressed_crc=zlib.crc32(raw),
                uncompressed_size=len(raw),
            )
        )
        mi_offsets: dict[int, int] = {}
        mi_start = self.pos
        for cid, blob in index_blobs:
            mi_offsets[cid] = self._emit(blob)
        return ChunkIndex(
            chunk_length=chunk_length,
            chunk_start_offset=chunk_offset,
            compression="zstd",
            compressed_size=len(compressed),
            message_end_time=end_t,
            message_index_length=self.pos - mi_start,
            message_index_offsets=mi_offsets,
            message_start_time=start_t,
            uncompressed_size=len(raw),
        )

    def _write_summary(
        self,
        schemas: list[Schema],
        chans: list[Channel],
        stats: Statistics,
        chunk_indexes: list[ChunkIndex],
        metadata_indexes: list[MetadataIndex],
    ) -> None:
        summary_start = self.pos
        rb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: int, records: list[Any]) -> None:
            if not records:
                return
            begin = rb.count
            for r in records:
                r.write(rb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=summary_start + begin, group_length=rb.count - begin
                )
            )

        group(Opcode.SCHEMA, schemas)
        group(Opcode.CHANNEL, chans)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, chunk_indexes)
        group(Opcode.METADATA_INDEX, metadata_indexes)
        summary_offset_start = summary_start + rb.count
        for o in offsets:
            o.write(rb)
        summary = rb.end()
        # Footer CRC: the summary section and the footer's fields before the CRC (MCAP spec, Footer).
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc
        )
        self.f.write(summary)
        self.pos += len(summary)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(
            self.rb
        )
        self.f.write(self.rb.end())
        self.f.write(MAGIC)


def _scatter_rows(buf: NDArray[np.uint8], offsets: I64, rows: NDArray[np.uint8]) -> None:
    """buf[offsets[i] : offsets[i] + width] = rows[i] for every i, without a Python loop."""
    width = rows.shape[1]
    if offsets.size > 1 and np.all(np.diff(offsets) == offsets[1] - offsets[0]):
        # Evenly spaced records (one message per topic per control step): a strided view does it in one copy.
        stride = int(offsets[1] - offsets[0])
        start = int(offsets[0])
        view = np.lib.stride_tricks.as_strided(
            buf[start:], shape=rows.shape, strides=(stride, 1), writeable=True
        )
        view[:] = rows
        return
    buf[offsets[:, None] + np.arange(width)] = rows


def sensor_channels(streams: SensorStreams) -> list[ChannelData]:
    """The channels of a simulated trial, in the order the robot publishes them each control step."""
    cov = streams.imu_covariance
    return [
        imu_channel(streams.imu, cov.orientation, cov.angular_velocity, cov.linear_acceleration),
        joint_channel(streams.joints),
        *(wrench_channel(s) for s in streams.ft.values()),
        *(pressure_channel(s) for s in streams.pressure.values()),
    ]


def write_sensor_streams(
    path: str | Path, streams: SensorStreams, metadata: dict[str, dict[str, str]] | None = None
) -> WriteStats:
    """Write a simulated trial's streams; ``metadata`` defaults to the robot record (config + URDF)."""
    return write_mcap(path, sensor_channels(streams), robot_metadata() if metadata is None else metadata)
