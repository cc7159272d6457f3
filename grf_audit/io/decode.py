"""Decode the raw messages (CDR, or ROS 1's serialisation) of one topic into arrays, and assemble the audit's
streams from them.

``ChannelDecoder`` receives batches of messages as (buffer, data offsets, data lengths, log times) — a batch
of decompressed MCAP chunks with offsets from their message indexes, or messages joined from a bag reader —
and sorts each batch into groups by message shape (``grf_audit.io.cdr``: one template walk per shape for the
whole log; a message belongs to a shape when its structural bytes are the template's, compared 8 bytes at a
time). A group keeps its messages' raw rows and decodes a field only when asked, as a view where the bytes
are in native order. ``*_stream`` turn the groups into the frozen stream dataclasses of ``grf_audit.types``,
``*_batch`` into the columns the spill appends (views of the rows when a batch has one shape, in order).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from rosbags.typesys.store import Typestore

from grf_audit.io.cdr import CdrError, Layout, layout_of
from grf_audit.types import F64, I64, ImuStream, JointStream, PoseStream, PressureStream, WrenchStream

# Motion capture: the message types a body's pose is read from, and where each keeps its position and its
# orientation (the fields' dotted paths, as the layouts name them).
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_FIELDS = {
    POSE_STAMPED: ("pose.position", "pose.orientation"),
    TRANSFORM_STAMPED: ("transform.translation", "transform.rotation"),
    ODOMETRY: ("pose.pose.position", "pose.pose.orientation"),
}


@dataclass
class Group:
    """Messages of one shape: their positions in the topic's message order and their raw rows.

    Each piece is a block of C-contiguous rows (m, width) of the batch's messages, ``width`` the layout's
    size or its padded size; a field is decoded when asked for, as a view over the rows when the bytes are
    in native order (the spill copies what it keeps, so nothing is decoded twice and unused fields such as
    covariances never are)."""

    layout: Layout
    positions: list[NDArray[np.int64]] = field(default_factory=list)
    rows: list[NDArray[np.uint8]] = field(default_factory=list)

    def position(self) -> NDArray[np.int64]:
        if len(self.positions) == 1:
            return self.positions[0]
        return np.concatenate(self.positions) if self.positions else np.zeros(0, dtype=np.int64)

    def column(self, name: str) -> NDArray:
        parts = [self._decode(r, name) for r in self.rows]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def _decode(self, rows: NDArray[np.uint8], name: str) -> NDArray:
        lay = self.layout
        dtype = lay.padded_dtype if rows.shape[1] == lay.padded_size else lay.dtype()
        values = rows.view(dtype).reshape(rows.shape[0])[name]
        return values.astype(values.dtype.newbyteorder("="), copy=False)

    def take(
        self, rows: NDArray[np.uint8], positions: NDArray[np.int64], ok: NDArray[np.bool_] | None
    ) -> None:
        """Add the rows ``ok`` selects (None: all of them)."""
        if ok is None:
            self.positions.append(positions)
            self.rows.append(rows)
        else:
            self.positions.append(positions[ok])
            self.rows.append(rows[ok])

    def covers(self, count: int) -> bool:
        """Whether this group holds all ``count`` messages in their order (positions 0 .. count - 1)."""
        if len(self.positions) != 1:
            return False
        p = self.positions[0]
        # Positions only ever increase within a piece, so the ends and the size decide.
        return p.size == count and (count == 0 or (int(p[0]) == 0 and int(p[-1]) == count - 1))


class ChannelDecoder:
    """Accumulates one topic's messages, decoded into per-shape groups."""

    def __init__(
        self,
        store: Typestore,
        type_name: str,
        topic: str,
        layouts: list[Layout] | None = None,
        ros1: bool = False,
        errors: list[str] | None = None,
    ) -> None:
        self.store = store  # the definitions the messages were written with (a ROS 1 bag's own, for ROS 1)
        self.type_name = type_name
        self.topic = topic
        self.ros1 = ros1
        self.groups: list[Group] = []  # the shapes seen in this decoder's messages
        # Every shape seen so far, shared with the decoders of later batches (``fresh``): one template walk
        # per shape for the whole log, not per batch.
        self.layouts: list[Layout] = [] if layouts is None else layouts
        self.log_times: list[I64] = []
        self.count = 0
        # An optional stream's decoder (motion capture) is tolerant: a message that does not decode is noted
        # here (shared with the decoders of later batches) and the topic's messages are ignored from then on,
        # where a required stream's error stops the read. None: not tolerant.
        self.errors = errors

    def fresh(self) -> ChannelDecoder:
        """An empty decoder of the same topic that knows this one's message shapes."""
        return ChannelDecoder(self.store, self.type_name, self.topic, self.layouts, self.ros1, self.errors)

    @property
    def broken(self) -> bool:
        return bool(self.errors)

    def add(self, buf: NDArray[np.uint8], offsets: I64, lengths: I64, log_times: I64) -> None:
        """Messages whose data are ``buf[offsets[i] : offsets[i] + lengths[i]]``, logged at ``log_times``."""
        if self.errors is None:
            self._add(buf, offsets, lengths, log_times)
            return
        if self.errors:
            return
        try:
            self._add(buf, offsets, lengths, log_times)
        except CdrError as err:
            self.errors.append(str(err))

    def _add(self, buf: NDArray[np.uint8], offsets: I64, lengths: I64, log_times: I64) -> None:
        n = offsets.shape[0]
        positions = np.arange(self.count, self.count + n, dtype=np.int64)
        self.count += n
        self.log_times.append(np.asarray(log_times, dtype=np.int64))
        if n == 0:
            return
        first = int(lengths[0])
        if (lengths == first).all():  # the usual batch: one message length (np.unique would sort)
            by_length: list[tuple[int, NDArray[np.int64] | None]] = [(first, None)]
        else:
            by_length = [(int(k), np.flatnonzero(lengths == k)) for k in np.unique(lengths).tolist()]
        for length, sel in by_length:
            if length == 0:
                raise CdrError(f"topic {self.topic}: empty message")
            offs = offsets if sel is None else offsets[sel]
            pos = positions if sel is None else positions[sel]
            # Rows read 8-byte wide when the buffer has room after the last one (the batch buffers have):
            # the structural bytes are then compared a word at a time.
            wide = -(-length // 8) * 8
            if wide != length and int(offs.max()) + wide > buf.shape[0]:
                wide = length
            rows = sliding_window_view(buf, wide)[offs]
            self._add_rows(rows, pos, length)

    def add_bytes(self, messages: list[bytes], log_times: I64) -> None:
        if not messages:
            return
        lengths = np.fromiter((len(m) for m in messages), dtype=np.int64, count=len(messages))
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        # Zero bytes after the last message: room for the rows read 8-byte wide.
        data = np.frombuffer(b"".join([*messages, bytes(8)]), dtype=np.uint8)
        self.add(data, offsets, lengths, log_times)

    def _add_rows(self, rows: NDArray[np.uint8], positions: NDArray[np.int64], size: int) -> None:
        """Rows (n, width) of messages of ``size`` bytes (``width``: ``size`` or the layout's padded size)."""
        n = rows.shape[0]
        remaining: NDArray[np.bool_] | None = None  # None: all rows still to place
        for layout in self.layouts:
            if layout.size != size:
                continue
            ok = self._matches(layout, rows)
            if remaining is not None:
                ok &= remaining
            if remaining is None and ok.all():
                self._group(layout).take(rows, positions, None)
                return
            if ok.any():
                self._group(layout).take(rows, positions, ok)
                remaining = ~ok if remaining is None else remaining & ~ok
            if remaining is not None and not remaining.any():
                return
        if remaining is None:
            remaining = np.ones(n, dtype=bool)
        while remaining.any():
            first = int(np.flatnonzero(remaining)[0])
            layout = layout_of(self.store, self.type_name, rows[first, :size].tobytes(), self.ros1)
            self.layouts.append(layout)
            ok = remaining & self._matches(layout, rows)
            self._group(layout).take(rows, positions, None if ok.all() else ok)
            remaining &= ~ok

    @staticmethod
    def _matches(layout: Layout, rows: NDArray[np.uint8]) -> NDArray[np.bool_]:
        if rows.shape[1] == layout.padded_size:
            return layout.matches_padded(rows)
        return layout.matches(rows)

    def _group(self, layout: Layout) -> Group:
        for g in self.groups:
            if g.layout is layout:
                return g
        g = Group(layout)
        self.groups.append(g)
        return g

    def log_time(self) -> I64:
        if len(self.log_times) == 1:
            return self.log_times[0]
        return np.concatenate(self.log_times) if self.log_times else np.zeros(0, dtype=np.int64)


# --- streams ------------------------------------------------------------------------------------------------


def _single(dec: ChannelDecoder) -> Group | None:
    """The decoder's only group when it holds every message in order (then no scatter is needed)."""
    if len(dec.groups) == 1 and dec.groups[0].covers(dec.count):
        return dec.groups[0]
    return None


def _gather(dec: ChannelDecoder, fields: list[str]) -> F64:
    """(n, len(fields)) float array in message order: one scalar field per column."""
    only = _single(dec)
    if only is not None:
        out = np.empty((dec.count, len(fields)))
        for col, name in enumerate(fields):
            out[:, col] = only.column(name)
        return out
    out = np.full((dec.count, len(fields)), np.nan)
    for g in dec.groups:
        pos = g.position()
        for col, name in enumerate(fields):
            out[pos, col] = g.column(name)
    return out


def stamps(dec: ChannelDecoder, use_header: bool = True) -> I64:
    """Stamps in ns in recording order: the header stamps (the log time where a message's stamp is zero: its
    publisher never set it), or the log times when ``use_header`` is False."""
    if not use_header:
        return dec.log_time()
    only = _single(dec)
    if only is not None:
        t = only.column("header.stamp.sec").astype(np.int64) * 1_000_000_000
        t += only.column("header.stamp.nanosec").astype(np.int64)
        return np.where(t == 0, dec.log_time(), t)
    t = np.zeros(dec.count, dtype=np.int64)
    for g in dec.groups:
        pos = g.position()
        sec = g.column("header.stamp.sec").astype(np.int64)
        nsec = g.column("header.stamp.nanosec").astype(np.int64)
        t[pos] = sec * 1_000_000_000 + nsec
    log = dec.log_time()
    return np.where(t == 0, log, t)


def _frame(dec: ChannelDecoder) -> str:
    return str(dec.groups[0].layout.strings.get("header.frame_id", "")) if dec.groups else ""


def _order(t: I64, sort: bool) -> NDArray[np.int64] | slice:
    """Row order of a stream: by stamp (stable: equal stamps keep their recording order), or as recorded."""
    return np.argsort(t, kind="stable") if sort else slice(None)


def imu_stream(dec: ChannelDecoder, use_header: bool = True, sort: bool = True) -> ImuStream:
    t = stamps(dec, use_header)
    gyro = _gather(dec, [f"angular_velocity.{a}" for a in "xyz"])
    accel = _gather(dec, [f"linear_acceleration.{a}" for a in "xyz"])
    q = _gather(dec, [f"orientation.{a}" for a in "xyzw"])
    # REP 145 / sensor_msgs: orientation_covariance[0] == -1 means "no orientation estimate".
    missing = np.zeros(dec.count, dtype=bool)
    for g in dec.groups:
        missing[g.position()] = g.column("orientation_covariance")[:, 0] == -1.0
    q[missing] = np.nan
    o = _order(t, sort)
    return ImuStream(
        topic=dec.topic,
        frame_id=_frame(dec),
        t_ns=t[o],
        angular_velocity_imu=gyro[o],
        specific_force_imu=accel[o],
        orientation_xyzw=None if missing.all() else q[o],
    )


def joint_stream(dec: ChannelDecoder, use_header: bool = True, sort: bool = True) -> JointStream:
    """Joint positions by name; groups with other name lists fill their own columns (NaN elsewhere)."""
    t = stamps(dec, use_header)
    names: list[str] = []
    for g in dec.groups:
        for nm in g.layout.strings.get("name", ()):
            if nm not in names:
                names.append(nm)
    only = _single(dec)
    if only is not None and list(only.layout.strings.get("name", ())) == names:
        # One name list, no name twice: the decoded (n, joints) arrays are the stream's.
        position = only.column("position")
        velocity = only.column("velocity")
        if position.shape[1] != len(names):
            raise CdrError(f"topic {dec.topic}: {len(names)} joint names but {position.shape[1]} positions")
        o = _order(t, sort)
        vel = None
        if velocity.shape[1] == len(names) and len(names):
            vel = velocity.astype(np.float64, copy=False)[o]
        return JointStream(
            topic=dec.topic,
            names=tuple(names),
            t_ns=t[o],
            position=position.astype(np.float64, copy=False)[o],
            velocity=vel,
        )
    pos = np.full((dec.count, len(names)), np.nan)
    vel = np.full((dec.count, len(names)), np.nan)
    any_vel = False
    for g in dec.groups:
        gnames = list(g.layout.strings.get("name", ()))
        p = g.position()
        cols = np.array([names.index(nm) for nm in gnames], dtype=np.int64)
        position = g.column("position")
        velocity = g.column("velocity")
        if position.shape[1] != len(gnames):
            raise CdrError(f"topic {dec.topic}: {len(gnames)} joint names but {position.shape[1]} positions")
        pos[np.ix_(p, cols)] = position
        if velocity.shape[1] == len(gnames) and len(gnames):
            vel[np.ix_(p, cols)] = velocity
            any_vel = True
    o = _order(t, sort)
    return JointStream(
        topic=dec.topic, names=tuple(names), t_ns=t[o], position=pos[o], velocity=vel[o] if any_vel else None
    )


def wrench_stream(dec: ChannelDecoder, use_header: bool = True, sort: bool = True) -> WrenchStream:
    t = stamps(dec, use_header)
    force = _gather(dec, [f"wrench.force.{a}" for a in "xyz"])
    torque = _gather(dec, [f"wrench.torque.{a}" for a in "xyz"])
    o = _order(t, sort)
    return WrenchStream(
        topic=dec.topic, frame_id=_frame(dec), t_ns=t[o], force_sensor=force[o], torque_sensor=torque[o]
    )


def pose_stream(dec: ChannelDecoder, use_header: bool = True, sort: bool = True) -> PoseStream:
    """Motion capture samples of any type of ``POSE_FIELDS``."""
    position, orientation = POSE_FIELDS[dec.type_name]
    t = stamps(dec, use_header)
    p = _gather(dec, [f"{position}.{a}" for a in "xyz"])
    q = _gather(dec, [f"{orientation}.{a}" for a in "xyzw"])
    o = _order(t, sort)
    return PoseStream(
        topic=dec.topic, frame_id=_frame(dec), t_ns=t[o], position_world=p[o], orientation_xyzw=q[o]
    )


def pressure_stream(
    dec: ChannelDecoder,
    default_point_names: tuple[str, ...] | None = None,
    use_header: bool = True,
    sort: bool = True,
) -> PressureStream:
    t = stamps(dec, use_header)
    width = max((g.layout.field("normal_force").count for g in dec.groups), default=0)
    names: tuple[str, ...] = ()
    only = _single(dec)
    if only is not None:
        force = only.column("normal_force").astype(np.float64, copy=False)
        names = tuple(only.layout.strings.get("point_names", ()))
    else:
        force = np.full((dec.count, width), np.nan)
        for g in dec.groups:
            f = g.column("normal_force")
            force[g.position(), : f.shape[1]] = f
            names = names or tuple(g.layout.strings.get("point_names", ()))
    if not names:
        names = (
            default_point_names
            if default_point_names and len(default_point_names) == width
            else tuple(f"p{i + 1}" for i in range(width))
        )
    o = _order(t, sort)
    return PressureStream(
        topic=dec.topic, frame_id=_frame(dec), point_names=names, t_ns=t[o], normal_force=force[o]
    )


# --- one batch of a stream, column by column, for the spill ---------------------------------------------
#
# What ``SpillWriter`` appends: the (n,) columns of a batch in recording order. When a batch holds one
# message shape in order (nearly always), each column is a view of the decoded rows and the writer's copy is
# the only one; otherwise the columns are those of the stream the functions above assemble.


@dataclass(frozen=True)
class ImuBatch:
    topic: str
    frame_id: str
    t_ns: I64
    angular_velocity: list[NDArray]
    specific_force: list[NDArray]
    orientation: list[NDArray] | None  # x, y, z, w; None: no message of the batch has one


@dataclass(frozen=True)
class JointBatch:
    topic: str
    t_ns: I64
    names: tuple[str, ...]
    position: list[NDArray]  # one column per name
    velocity: list[NDArray] | None


@dataclass(frozen=True)
class WrenchBatch:
    topic: str
    frame_id: str
    t_ns: I64
    force: list[NDArray]
    torque: list[NDArray]


@dataclass(frozen=True)
class PoseBatch:
    topic: str
    frame_id: str
    t_ns: I64
    position: list[NDArray]  # x, y, z
    orientation: list[NDArray]  # x, y, z, w


@dataclass(frozen=True)
class PressureBatch:
    topic: str
    frame_id: str
    t_ns: I64
    point_names: tuple[str, ...]
    normal_force: list[NDArray]


def _cols(a: F64) -> list[NDArray]:
    return [a[:, c] for c in range(a.shape[1])]


def imu_batch(dec: ChannelDecoder, use_header: bool = True) -> ImuBatch:
    only = _single(dec)
    if only is None:
        s = imu_stream(dec, use_header, sort=False)
        quat = None if s.orientation_xyzw is None else _cols(s.orientation_xyzw)
        return ImuBatch(
            dec.topic, s.frame_id, s.t_ns, _cols(s.angular_velocity_imu), _cols(s.specific_force_imu), quat
        )
    t = stamps(dec, use_header)
    gyro = [only.column(f"angular_velocity.{a}") for a in "xyz"]
    accel = [only.column(f"linear_acceleration.{a}") for a in "xyz"]
    # REP 145 / sensor_msgs: orientation_covariance[0] == -1 means "no orientation estimate".
    missing = only.column("orientation_covariance")[:, 0] == -1.0
    q: list[NDArray] | None = None
    if not missing.all():
        q = [only.column(f"orientation.{a}") for a in "xyzw"]
        if missing.any():
            q = [np.where(missing, np.nan, c) for c in q]
    return ImuBatch(dec.topic, _frame(dec), t, gyro, accel, q)


def joint_batch(dec: ChannelDecoder, use_header: bool = True) -> JointBatch:
    s = joint_stream(dec, use_header, sort=False)
    return JointBatch(
        dec.topic, s.t_ns, s.names, _cols(s.position), None if s.velocity is None else _cols(s.velocity)
    )


def wrench_batch(dec: ChannelDecoder, use_header: bool = True) -> WrenchBatch:
    only = _single(dec)
    if only is None:
        s = wrench_stream(dec, use_header, sort=False)
        return WrenchBatch(dec.topic, s.frame_id, s.t_ns, _cols(s.force_sensor), _cols(s.torque_sensor))
    force = [only.column(f"wrench.force.{a}") for a in "xyz"]
    torque = [only.column(f"wrench.torque.{a}") for a in "xyz"]
    return WrenchBatch(dec.topic, _frame(dec), stamps(dec, use_header), force, torque)


def pose_batch(dec: ChannelDecoder, use_header: bool = True) -> PoseBatch:
    only = _single(dec)
    if only is None:
        s = pose_stream(dec, use_header, sort=False)
        return PoseBatch(dec.topic, s.frame_id, s.t_ns, _cols(s.position_world), _cols(s.orientation_xyzw))
    position, orientation = POSE_FIELDS[dec.type_name]
    p = [only.column(f"{position}.{a}") for a in "xyz"]
    q = [only.column(f"{orientation}.{a}") for a in "xyzw"]
    return PoseBatch(dec.topic, _frame(dec), stamps(dec, use_header), p, q)


def pressure_batch(
    dec: ChannelDecoder, default_point_names: tuple[str, ...] | None = None, use_header: bool = True
) -> PressureBatch:
    s = pressure_stream(dec, default_point_names, use_header, sort=False)
    return PressureBatch(dec.topic, s.frame_id, s.t_ns, s.point_names, _cols(s.normal_force))
