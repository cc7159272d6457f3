"""Decode the raw CDR messages of one topic into arrays, and assemble the audit's streams from them.

``ChannelDecoder`` receives batches of messages as (buffer, data offsets, data lengths, log times) — a
decompressed MCAP chunk with offsets from its message index, or messages joined from a bag reader — and
decodes each batch group by group (``grf_audit.io.cdr``: one template walk per message shape, NumPy for the
rest). ``*_stream`` turn the decoded groups into the frozen stream dataclasses of ``grf_audit.types``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray
from rosbags.typesys.store import Typestore

from ..types import F64, I64, ImuStream, JointStream, PressureStream, WrenchStream
from .cdr import CdrError, Layout, decode_rows, layout_of


@dataclass
class Group:
    """Messages of one shape: their positions in the topic's message order and their numeric fields."""

    layout: Layout
    positions: list[NDArray[np.int64]] = field(default_factory=list)
    columns: list[dict[str, NDArray]] = field(default_factory=list)

    def position(self) -> NDArray[np.int64]:
        return np.concatenate(self.positions) if self.positions else np.zeros(0, dtype=np.int64)

    def column(self, name: str) -> NDArray:
        return np.concatenate([c[name] for c in self.columns])


class ChannelDecoder:
    """Accumulates one topic's messages, decoded into per-shape groups."""

    def __init__(
        self, store: Typestore, type_name: str, topic: str, layouts: list[Layout] | None = None
    ) -> None:
        self.store = store
        self.type_name = type_name
        self.topic = topic
        self.groups: list[Group] = []  # the shapes seen in this decoder's messages
        # Every shape seen so far, shared with the decoders of later batches (``fresh``): one template walk
        # per shape for the whole log, not per batch.
        self.layouts: list[Layout] = [] if layouts is None else layouts
        self.log_times: list[I64] = []
        self.count = 0

    def fresh(self) -> ChannelDecoder:
        """An empty decoder of the same topic that knows this one's message shapes."""
        return ChannelDecoder(self.store, self.type_name, self.topic, self.layouts)

    def add(self, buf: NDArray[np.uint8], offsets: I64, lengths: I64, log_times: I64) -> None:
        """Messages whose data are ``buf[offsets[i] : offsets[i] + lengths[i]]``, logged at ``log_times``."""
        n = offsets.shape[0]
        positions = np.arange(self.count, self.count + n, dtype=np.int64)
        self.count += n
        self.log_times.append(np.asarray(log_times, dtype=np.int64))
        for length in np.unique(lengths).tolist():
            sel = np.flatnonzero(lengths == length)
            if length == 0:
                raise CdrError(f"topic {self.topic}: empty message (no CDR header)")
            rows = sliding_window_view(buf, int(length))[offsets[sel]]
            self._add_rows(rows, positions[sel])

    def add_bytes(self, messages: list[bytes], log_times: I64) -> None:
        if not messages:
            return
        lengths = np.fromiter((len(m) for m in messages), dtype=np.int64, count=len(messages))
        offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self.add(np.frombuffer(b"".join(messages), dtype=np.uint8), offsets, lengths, log_times)

    def _add_rows(self, rows: NDArray[np.uint8], positions: NDArray[np.int64]) -> None:
        remaining = np.ones(rows.shape[0], dtype=bool)
        size = rows.shape[1]
        for layout in self.layouts:
            if layout.size != size:
                continue
            ok = remaining & layout.matches(rows)
            if ok.any():
                self._take(self._group(layout), rows, positions, ok)
                remaining &= ~ok
            if not remaining.any():
                return
        while remaining.any():
            first = int(np.flatnonzero(remaining)[0])
            layout = layout_of(self.store, self.type_name, rows[first].tobytes())
            self.layouts.append(layout)
            ok = remaining & layout.matches(rows)
            self._take(self._group(layout), rows, positions, ok)
            remaining &= ~ok

    def _group(self, layout: Layout) -> Group:
        for g in self.groups:
            if g.layout is layout:
                return g
        g = Group(layout)
        self.groups.append(g)
        return g

    @staticmethod
    def _take(g: Group, rows: NDArray[np.uint8], positions: NDArray[np.int64], ok: NDArray[np.bool_]) -> None:
        g.positions.append(positions[ok])
        g.columns.append(decode_rows(g.layout, rows[ok]))

    def log_time(self) -> I64:
        return np.concatenate(self.log_times) if self.log_times else np.zeros(0, dtype=np.int64)


# --- streams ------------------------------------------------------------------------------------------------


def _gather(dec: ChannelDecoder, fields: list[str]) -> F64:
    """(n, len(fields)) float array in message order: one scalar field per column."""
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


def pressure_stream(
    dec: ChannelDecoder,
    default_point_names: tuple[str, ...] | None = None,
    use_header: bool = True,
    sort: bool = True,
) -> PressureStream:
    t = stamps(dec, use_header)
    width = max((g.layout.field("normal_force").count for g in dec.groups), default=0)
    force = np.full((dec.count, width), np.nan)
    names: tuple[str, ...] = ()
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
