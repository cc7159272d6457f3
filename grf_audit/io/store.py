"""Raw column files on disk: the audit's one store, for the decoded log and for the per-frame results.

One format: a raw file of one dtype holding an array column after column (``Column``: one column appended in
blocks; ``ColumnStore``: an (n,) or (n, k, ...) array of a known row count, written a window of rows at a
time), read back by one reader, ``mapped`` (a read-only ``np.memmap``), so that memory holds what is touched,
not the trial.

The decoded log: reading a log decodes it batch by batch (a few MCAP chunks, or a few thousand messages of a
bag) and appends each stream's columns to raw files in a scratch directory (``SpillWriter``), so that memory
holds one batch, not the trial. ``SpilledLog`` keeps each stream's index (its stable order by stamp) on disk
too, and hands out any time window of the trial as an ordinary in-memory ``TrialLog`` (``window``): the
messages whose stamps fall in the window, sorted by stamp exactly as a whole-trial read sorts them (stable:
equal stamps keep their recording order), with the reference signals' non-finite samples dropped the same
way. A window covering the whole trial is the whole-trial read, so both paths are one code. The stream checks
and the index are built a chunk at a time (``checks.check_stream``); only a stream whose stamps go backwards
in recording order is sorted whole in memory, one stream at a time.

The per-frame results of a streamed audit (``grf_audit.results``): what the verdict and the recording need
of every frame, in a ``ColumnStore``, read back one column or one channel at a time.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grf_audit.io.checks import CHUNK_ROWS, check_stream
from grf_audit.io.decode import ImuBatch, JointBatch, PoseBatch, PressureBatch, WrenchBatch
from grf_audit.types import (
    F64,
    I64,
    ImuStream,
    JointStream,
    PoseStream,
    PressureStream,
    StreamIssue,
    TopicInfo,
    TrialLog,
    WrenchStream,
)

_BLOCK_ROWS = 65_536  # rows a column gathers in memory before it is written (0.5 MB of float64)


@dataclass
class Column:
    """One raw column file appended in blocks (callers hand it small pieces: an MCAP chunk's ~100 samples,
    or a window's kept frames), read back whole, by row range, or by rows: the decoded log's columns."""

    path: Path
    dtype: np.dtype
    rows: int = 0
    pending: list[np.ndarray] = field(default_factory=list)  # rows not yet on disk
    pending_rows: int = 0

    def write(self, values: np.ndarray) -> None:
        # A copy: a slice of a window's array must not keep the whole window alive until the block is written.
        self.pending.append(np.array(values, dtype=self.dtype))
        self.pending_rows += values.shape[0]
        self.rows += values.shape[0]
        if self.pending_rows >= _BLOCK_ROWS:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            with open(self.path, "ab") as fh:
                np.concatenate(self.pending).tofile(fh)
            self.pending, self.pending_rows = [], 0

    def memmap(self) -> np.ndarray:
        self.flush()
        return mapped(self.path, self.dtype, (self.rows,))

    def load(self) -> np.ndarray:
        return self.read(0, self.rows)

    def read(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b), copied from disk."""
        return np.array(self.memmap()[a : max(a, b)])

    def take(self, rows: np.ndarray) -> np.ndarray:
        """The given rows (mostly one contiguous stretch): their span is read, then indexed."""
        if rows.size == 0:
            return np.zeros(0, dtype=self.dtype)
        lo, hi = int(rows.min()), int(rows.max()) + 1
        return self.read(lo, hi)[rows - lo]


class ColumnStore:
    """Named per-frame arrays of a trial whose frame count is known, (rows,) or (rows, k), each one raw file
    in column order (the k columns one after the other, each a ``Column`` file's format), written a window
    of rows at a time and read back as a read-only ``np.memmap``: ``array(name)[:, j]`` is one contiguous
    column, so reading a wrench's Fz maps one column's pages, not six. A fresh map on each ``array`` call:
    its pages leave the process's resident memory when the caller drops it (a map held for the whole
    verdict would keep every page it ever touched)."""

    def __init__(self, directory: Path, rows: int) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.rows = rows
        self._arrays: dict[str, tuple[Path, np.dtype, tuple[int, ...]]] = {}

    def write(self, name: str, a: int, values: np.ndarray) -> None:
        """Rows [a, a + len(values)) of array ``name`` (made, zero-filled, on its first write)."""
        v = np.asarray(values)
        entry = self._arrays.get(name)
        if entry is None:
            path = self.directory / f"{len(self._arrays)}.bin"
            entry = self._arrays[name] = (path, v.dtype, (self.rows, *v.shape[1:]))
            with open(path, "wb") as fh:
                fh.truncate(self.rows * int(np.prod(v.shape[1:], dtype=np.int64)) * v.dtype.itemsize)
        path, dtype, shape = entry
        if v.shape[1:] != shape[1:]:
            raise ValueError(f"{name}: rows of shape {v.shape[1:]}, earlier windows had {shape[1:]}")
        cols = v.reshape(v.shape[0], -1, order="F")  # the trailing axes in the file's (column) order
        with open(path, "r+b") as fh:
            for j in range(cols.shape[1]):
                os.pwrite(
                    fh.fileno(),
                    np.ascontiguousarray(cols[:, j], dtype=dtype).tobytes(),
                    (j * self.rows + a) * dtype.itemsize,
                )

    def has(self, name: str) -> bool:
        return name in self._arrays

    def write_column(self, name: str, at: tuple[int, ...], values: np.ndarray) -> None:
        """Replaces the whole column ``array(name)[:, *at]`` (an array written before) by ``values``."""
        path, dtype, shape = self._arrays[name]
        v = np.ascontiguousarray(values, dtype=dtype)
        if v.shape != (self.rows,):
            raise ValueError(f"{name}{list(at)}: {v.shape[0]} rows for a column of {self.rows}")
        j = int(np.ravel_multi_index(at, shape[1:], order="F")) if at else 0
        with open(path, "r+b") as fh:
            os.pwrite(fh.fileno(), v.tobytes(), j * self.rows * dtype.itemsize)

    def array(self, name: str) -> np.ndarray:
        """The whole array, mapped (read-only; rows not yet written read as zeros)."""
        path, dtype, shape = self._arrays[name]
        return mapped(path, dtype, shape)

    def lazy(self, name: str, *at: int) -> LazyArray:
        """The array, or its part ``array(name)[:, *at]`` (a column), as a stand-in that maps it only when
        NumPy asks for its values, or a block of rows (``read(a, b)``): for a reader that must not keep it
        mapped."""
        _, dtype, shape = self._arrays[name]

        def read(a: int, b: int) -> np.ndarray:
            key: tuple[slice | int, ...] = (slice(a, b), *at)
            return np.array(self.array(name)[key])

        return LazyArray(lambda: read(0, self.rows), shape[:1] + shape[1 + len(at) :], dtype, read)


@dataclass(frozen=True)
class ChannelMeta:
    """A sensor channel's place in the per-frame results (``grf_audit.results``), without its arrays:
    ``index`` is its column in its sensor's ``ch/<sensor>`` array (measured, expected, residual)."""

    sensor: str
    kind: str
    channel: str
    unit: str
    load_scale: float
    foot: str
    index: int

    @property
    def key(self) -> str:
        return f"ch/{self.sensor}"


def mapped(path: Path, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The raw file at ``path`` as a read-only array of ``shape``, in column order (Fortran): the store's
    one format, a column after the other. An empty array for no rows (``np.memmap`` cannot map 0 bytes)."""
    if 0 in shape:
        return np.zeros(shape, dtype=dtype)
    return np.memmap(path, dtype=dtype, mode="r", shape=shape, order="F").view(np.ndarray)


KINDS = ("imu", "joints", "wrench", "pressure", "mocap")
_FLOAT = np.dtype(np.float64)
_INT = np.dtype(np.int64)
_BOOL = np.dtype(np.uint8)


@dataclass
class _SpilledStream:
    """One stream on disk: 1-D columns of equal length in recording order, and its stamps in memory."""

    kind: str  # one of KINDS
    topic: str
    directory: Path
    frame_id: str = ""
    names: list[str] = field(default_factory=list)  # joint names / pressure point names (column order)
    has_velocity: bool = False
    has_orientation: bool = False
    # Columns, also the stamps ("@stamp"), log times ("@log") and per-field non-finite flags ("@bad:<field>").
    columns: dict[str, Column] = field(default_factory=dict)
    rows: int = 0

    def append(self, name: str, values: np.ndarray, dtype: np.dtype = _FLOAT) -> None:
        col = self.columns.get(name)
        if col is None:
            col = self.columns[name] = Column(self.directory / f"{len(self.columns)}.bin", dtype)
            if self.rows:  # a column first seen now (a joint name new in this batch): NaN (not bad) before
                col.write(_filler(dtype, self.rows))
        col.write(values)

    def finish_batch(self, n: int) -> None:
        self.rows += n
        for col in self.columns.values():  # a column this batch did not carry: NaN (not bad)
            if col.rows < self.rows:
                col.write(_filler(col.dtype, self.rows - col.rows))

    def note_bad(self, name: str, columns: list[np.ndarray], n: int) -> None:
        self.append(f"@bad:{name}", bad_rows(columns, n), _BOOL)

    def bad_fields(self) -> list[str]:
        return [k.split(":", 1)[1] for k in self.columns if k.startswith("@bad:")]


def bad_rows(columns: list[np.ndarray], n: int) -> np.ndarray:
    """Rows with a NaN or infinite value in any of the (n,) ``columns``: ``~np.isfinite(a).all(axis=1)`` of
    the (n, k) array they make (no column: no bad row), one column at a time, which is ~20x faster than
    reducing along a short last axis."""
    ok = np.ones(n, dtype=bool)
    for c in columns:
        ok &= np.isfinite(c)
    return ~ok


def _filler(dtype: np.dtype, n: int) -> np.ndarray:
    return np.full(n, np.nan) if dtype == _FLOAT else np.zeros(n, dtype=dtype)


class SpillWriter:
    """Receives each batch's streams (in recording order) and appends them to ``directory``."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.streams: dict[str, _SpilledStream] = {}

    def flush(self) -> None:
        for s in self.streams.values():
            for col in s.columns.values():
                col.flush()

    def _stream(self, kind: str, topic: str) -> _SpilledStream:
        s = self.streams.get(topic)
        if s is None:
            d = self.directory / f"s{len(self.streams)}"
            d.mkdir(parents=True, exist_ok=True)
            s = self.streams[topic] = _SpilledStream(kind, topic, d)
        return s

    def _stamps(self, s: _SpilledStream, t_ns: I64, log_ns: I64, frame_id: str) -> None:
        s.append("@stamp", t_ns, _INT)
        s.append("@log", log_ns, _INT)
        s.frame_id = s.frame_id or frame_id

    def add_imu(self, b: ImuBatch, log_ns: I64) -> None:
        s = self._stream("imu", b.topic)
        n = b.t_ns.shape[0]
        self._stamps(s, b.t_ns, log_ns, b.frame_id)
        q = b.orientation if b.orientation is not None else [np.full(n, np.nan)] * 4
        s.has_orientation |= b.orientation is not None
        s.note_bad("orientation", q, n)  # counted only if the stream has an orientation at all
        for name, cols in (("gyro", b.angular_velocity), ("acc", b.specific_force), ("quat", q)):
            for c, col in enumerate(cols):
                s.append(f"{name}{c}", col)
        s.note_bad("angular_velocity", b.angular_velocity, n)
        s.note_bad("linear_acceleration", b.specific_force, n)
        s.finish_batch(n)

    def add_joints(self, b: JointBatch, log_ns: I64) -> None:
        s = self._stream("joints", b.topic)
        n = b.t_ns.shape[0]
        self._stamps(s, b.t_ns, log_ns, "")
        for c, name in enumerate(b.names):
            if name not in s.names:
                s.names.append(name)
            s.append(f"q:{name}", b.position[c])
            if b.velocity is not None:
                s.has_velocity = True
                s.append(f"v:{name}", b.velocity[c])
        s.note_bad("position", b.position, n)
        s.finish_batch(n)

    def add_wrench(self, b: WrenchBatch, log_ns: I64, measured: tuple[bool, ...] | None = None) -> None:
        """``measured``: which of fx fy fz tx ty tz the sensor measures (None: all). The others are stored NaN
        and not checked: a load cell's message may hold anything there."""
        s = self._stream("wrench", b.topic)
        n = b.t_ns.shape[0]
        self._stamps(s, b.t_ns, log_ns, b.frame_id)
        keep = measured or (True,) * 6
        force = [b.force[c] if keep[c] else np.full(n, np.nan) for c in range(3)]
        torque = [b.torque[c] if keep[3 + c] else np.full(n, np.nan) for c in range(3)]
        for c in range(3):
            s.append(f"f{c}", force[c])
            s.append(f"m{c}", torque[c])
        for name, cols, part in (("force", force, keep[:3]), ("torque", torque, keep[3:])):
            if any(part):
                s.note_bad(name, [col for col, k in zip(cols, part, strict=True) if k], n)
        s.finish_batch(n)

    def add_pose(self, b: PoseBatch, log_ns: I64) -> None:
        s = self._stream("mocap", b.topic)
        n = b.t_ns.shape[0]
        self._stamps(s, b.t_ns, log_ns, b.frame_id)
        for name, cols in (("pos", b.position), ("quat", b.orientation)):
            for c, col in enumerate(cols):
                s.append(f"{name}{c}", col)
        # One flag for the pose: a marker body out of view is published as NaN by most capture drivers.
        s.note_bad("pose", [*b.position, *b.orientation], n)
        s.finish_batch(n)

    def add_pressure(self, b: PressureBatch, log_ns: I64) -> None:
        s = self._stream("pressure", b.topic)
        n = b.t_ns.shape[0]
        self._stamps(s, b.t_ns, log_ns, b.frame_id)
        s.names = s.names or list(b.point_names)
        for c, col in enumerate(b.normal_force):
            s.append(f"p{c}", col)
        s.note_bad("normal_force", b.normal_force, n)
        s.finish_batch(n)


@dataclass
class _Index:
    """A stream's stamps on disk: the stable order by stamp (recording positions), the sorted stamps, and
    which samples are usable (reference signals: all finite; None: all)."""

    order: Column
    sorted_ns: Column
    keep: Column | None

    def searchsorted(self, t_ns: int) -> int:
        mm = self.sorted_ns.memmap()
        try:
            return int(np.searchsorted(mm, t_ns, side="left"))
        finally:
            del mm


class SpilledLog:
    """A read recording: its summary (path, span, topics, metadata, stream issues) and its streams on disk."""

    def __init__(
        self,
        path: str,
        writer: SpillWriter,
        topics: tuple[TopicInfo, ...],
        metadata: dict[str, dict[str, str]],
        roles: dict[str, str],  # topic -> kind, for the streams the audit reads
        unusable: dict[str, str] | None = None,  # optional topic -> why it is not read (reported as issues)
    ) -> None:
        self.path = path
        self.directory = writer.directory
        self.topics = topics
        self.metadata = metadata
        for s in writer.streams.values():
            for col in s.columns.values():
                col.flush()
        self.streams = {t: s for t, s in writer.streams.items() if t in roles and s.rows > 0}
        counted = [i for i in topics if i.count]
        self.start_ns = min((i.first_ns for i in counted), default=0)
        self.end_ns = max((i.last_ns for i in counted), default=0)
        self.index: dict[str, _Index] = {}
        issues: list[StreamIssue] = []
        # The span the streams' late starts and early stops are judged against is the audit's required
        # streams': an optional motion capture stream is judged against it, and never changes their issues.
        spans = [self._log_span(s) for s in self.streams.values() if s.kind != "mocap"]
        spans = spans or [self._log_span(s) for s in self.streams.values()]
        span = (min(a for a, _ in spans), max(b for _, b in spans)) if spans else (0, 0)
        for topic, s in self.streams.items():
            issues += self._index_and_check(topic, s, span)
        issues += [
            StreamIssue(topic, "unusable", self.start_ns, self.end_ns, why)
            for topic, why in sorted((unusable or {}).items())
        ]
        self.issues = tuple(issues)

    @staticmethod
    def _log_span(s: _SpilledStream) -> tuple[int, int]:
        col = s.columns["@log"]
        lo, hi = None, None
        for a in range(0, s.rows, CHUNK_ROWS):
            v = col.read(a, min(s.rows, a + CHUNK_ROWS))
            vlo, vhi = int(v.min()), int(v.max())
            lo = vlo if lo is None else min(lo, vlo)
            hi = vhi if hi is None else max(hi, vhi)
        assert lo is not None and hi is not None  # a stream kept here has rows
        return lo, hi

    @staticmethod
    def _flag_fields(s: _SpilledStream) -> list[str]:
        return [k for k in s.bad_fields() if k != "orientation" or s.has_orientation]

    def _index_and_check(self, topic: str, s: _SpilledStream, span: tuple[int, int]) -> list[StreamIssue]:
        """The stream's index (its stable order by stamp, the sorted stamps, the usable rows) and its issues,
        a chunk at a time; a stream whose stamps go backwards somewhere is sorted whole in memory."""
        stamp, log = s.columns["@stamp"], s.columns["@log"]
        fields = self._flag_fields(s)
        flag_cols = [s.columns[f"@bad:{k}"] for k in fields]
        d = s.directory
        ix = _Index(Column(d / "order.bin", _INT), Column(d / "sorted.bin", _INT), None)
        chunks = [(a, min(s.rows, a + CHUNK_ROWS)) for a in range(0, s.rows, CHUNK_ROWS)]
        if all((np.diff(stamp.read(max(a - 1, 0), b)) >= 0).all() for a, b in chunks):
            for a, b in chunks:  # the stable order by stamp is the recording order
                ix.order.write(np.arange(a, b, dtype=np.int64))
                ix.sorted_ns.write(stamp.read(a, b))
        else:
            t_rec = stamp.load()
            order = np.argsort(t_rec, kind="stable")
            ix.order.write(order)
            ix.sorted_ns.write(t_rec[order])
            del t_rec, order
        keep_rows = self._keep_rows(s, fields)
        if keep_rows is not None:
            kept = sum(int(keep_rows(a, b).sum()) for a, b in chunks)
            if 0 < kept < s.rows:  # a keep list only when it drops some rows, not all
                ix.keep = Column(d / "keep.bin", _BOOL)
                for a, b in chunks:
                    ix.keep.write(keep_rows(a, b))
        for c in (ix.order, ix.sorted_ns, ix.keep):
            if c is not None:
                c.flush()
        self.index[topic] = ix

        def read(a: int, b: int) -> tuple[I64, I64, dict[str, np.ndarray]]:
            flags = {k: c.read(a, b).astype(bool) for k, c in zip(fields, flag_cols, strict=True)}
            return stamp.read(a, b), log.read(a, b), flags

        return check_stream(topic, s.rows, read, ix.sorted_ns.read, span)

    def _keep_rows(self, s: _SpilledStream, fields: list[str]) -> Callable[[int, int], np.ndarray] | None:
        """Which of the rows [a, b) the estimator can use (reference signals; None for the audited ones):
        the IMU's finite samples, the joint states' rows finite in every joint ever reported."""
        if s.kind in ("imu", "mocap"):
            cols = [s.columns[f"@bad:{k}"] for k in fields]

            def imu_ok(a: int, b: int) -> np.ndarray:
                ok = np.ones(b - a, dtype=bool)
                for c in cols:
                    ok &= ~c.read(a, b).astype(bool)
                return ok

            return imu_ok
        if s.kind == "joints":
            reported = [
                s.columns[f"q:{name}"]
                for name in s.names
                if any(
                    np.isfinite(s.columns[f"q:{name}"].read(a, min(s.rows, a + CHUNK_ROWS))).any()
                    for a in range(0, s.rows, CHUNK_ROWS)
                )
            ]

            def joints_ok(a: int, b: int) -> np.ndarray:
                ok = np.ones(b - a, dtype=bool)
                for c in reported:
                    ok &= np.isfinite(c.read(a, b))
                return ok

            return joints_ok
        return None

    @staticmethod
    def _column(s: _SpilledStream, name: str, rows: I64 | tuple[int, int] | None = None) -> np.ndarray:
        """A column whole, at the given rows, or over a (first, end) range of rows (read, not indexed)."""
        col = s.columns[name]
        if rows is None:
            return col.load()
        return col.read(*rows) if isinstance(rows, tuple) else col.take(rows)

    def topic_of(self, kind: str) -> list[str]:
        return [t for t, s in self.streams.items() if s.kind == kind]

    def usable_sorted_stamps(self, topic: str) -> I64:
        """The sorted stamps of the samples a window hands out (reference signals: finite ones only)."""
        ix = self.index[topic]
        if ix.keep is None:
            return ix.sorted_ns.load()
        return ix.sorted_ns.load()[ix.keep.load().astype(bool)[ix.order.load()]]

    def summary(self) -> TrialLog:
        """The log without its streams: path, span, topics, metadata and stream issues (for the report)."""
        return self._trial_log(None, None, {}, {})

    def window(self, lo_ns: int | None = None, hi_ns: int | None = None) -> TrialLog:
        """The trial restricted to the samples stamped in ``[lo_ns, hi_ns)`` (None: unbounded)."""
        imu: ImuStream | None = None
        joints: JointStream | None = None
        wrenches: dict[str, WrenchStream] = {}
        pressures: dict[str, PressureStream] = {}
        mocap: PoseStream | None = None
        for topic, s in self.streams.items():
            ix = self.index[topic]
            a = 0 if lo_ns is None else ix.searchsorted(lo_ns)
            b = ix.sorted_ns.rows if hi_ns is None else ix.searchsorted(hi_ns)
            rows = ix.order.read(a, b)
            t = ix.sorted_ns.read(a, b)
            if ix.keep is not None:
                use = ix.keep.take(rows).astype(bool)
                rows, t = rows[use], t[use]
            n = rows.shape[0]
            # Rows in recording order without a hole (stamps that never decrease): each column is read
            # as one stretch instead of read and indexed.
            run = n > 0 and int(rows[-1]) - int(rows[0]) == n - 1 and bool((np.diff(rows) == 1).all())
            at: I64 | tuple[int, int] = (int(rows[0]), int(rows[-1]) + 1) if run else rows

            def cols(
                prefix: str, k: int, s: _SpilledStream = s, at: I64 | tuple[int, int] = at, n: int = n
            ) -> F64:
                return (
                    np.column_stack([self._column(s, f"{prefix}{c}", at) for c in range(k)])
                    if k
                    else np.zeros((n, 0))
                )

            if s.kind == "imu":
                imu = ImuStream(
                    topic=topic,
                    frame_id=s.frame_id,
                    t_ns=t,
                    angular_velocity_imu=cols("gyro", 3),
                    specific_force_imu=cols("acc", 3),
                    orientation_xyzw=cols("quat", 4) if s.has_orientation else None,
                )
            elif s.kind == "joints":
                pos = np.column_stack([self._column(s, f"q:{name}", at) for name in s.names])
                vel = None
                if s.has_velocity:
                    vel = np.column_stack(
                        [
                            self._column(s, f"v:{name}", at)
                            if f"v:{name}" in s.columns
                            else np.full(rows.shape, np.nan)
                            for name in s.names
                        ]
                    )
                joints = JointStream(topic=topic, names=tuple(s.names), t_ns=t, position=pos, velocity=vel)
            elif s.kind == "mocap":
                mocap = PoseStream(
                    topic=topic,
                    frame_id=s.frame_id,
                    t_ns=t,
                    position_world=cols("pos", 3),
                    orientation_xyzw=cols("quat", 4),
                )
            elif s.kind == "wrench":
                wrenches[topic] = WrenchStream(
                    topic=topic,
                    frame_id=s.frame_id,
                    t_ns=t,
                    force_sensor=np.column_stack([self._column(s, f"f{c}", at) for c in range(3)]),
                    torque_sensor=np.column_stack([self._column(s, f"m{c}", at) for c in range(3)]),
                )
            else:
                k = sum(1 for c in s.columns if c.startswith("p"))
                pressures[topic] = PressureStream(
                    topic=topic,
                    frame_id=s.frame_id,
                    point_names=tuple(s.names),
                    t_ns=t,
                    normal_force=cols("p", k),
                )
        return self._trial_log(imu, joints, wrenches, pressures, mocap)

    def _trial_log(
        self,
        imu: ImuStream | None,
        joints: JointStream | None,
        wrenches: dict[str, WrenchStream],
        pressures: dict[str, PressureStream],
        mocap: PoseStream | None = None,
    ) -> TrialLog:
        return TrialLog(
            path=self.path,
            start_ns=self.start_ns,
            end_ns=self.end_ns,
            topics=self.topics,
            imu=imu,
            joints=joints,
            wrenches=wrenches,
            pressures=pressures,
            metadata=self.metadata,
            issues=self.issues,
            mocap=mocap,
        )

    def close(self) -> None:
        self.streams, self.index = {}, {}
        shutil.rmtree(self.directory, ignore_errors=True)

    def close_in_background(self) -> threading.Thread:
        """``close`` in a thread (hundreds of MB take a second to unlink), returned for the caller to join."""
        self.streams, self.index = {}, {}
        thread = threading.Thread(target=shutil.rmtree, args=(self.directory, True), daemon=True)
        thread.start()
        return thread


def release_memory() -> None:
    """Give the heap's free pages back to the system (glibc's ``malloc_trim``; a no-op elsewhere).

    A window's arrays are freed when the next window starts, but glibc keeps the freed pages mapped; without
    this the process's resident size keeps the high-water mark of every stage (measured on a 10-minute trial:
    170 MB after reading the log alone)."""
    global _TRIM
    if _TRIM is None:
        try:
            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)
    import pyarrow as pa  # Arrow's own pool (mimalloc) keeps freed Parquet buffers until asked

    pa.default_memory_pool().release_unused()


_TRIM: Any = None


class LazyArray:
    """An array on disk: shape and dtype known, values read on ``np.asarray`` (and dropped after use)."""

    def __init__(
        self,
        loader: Callable[[], np.ndarray],
        shape: tuple[int, ...],
        dtype: Any,
        ranged: Callable[[int, int], np.ndarray] | None = None,
    ) -> None:
        self._loader = loader
        self._ranged = ranged
        self.shape = shape
        self.dtype = np.dtype(dtype)

    def read(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b) (only those are read where the source allows it)."""
        return self._ranged(a, b) if self._ranged is not None else np.asarray(self)[a:b]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self._loader()
        return a if dtype is None else a.astype(dtype)

    def __getitem__(self, key: Any) -> Any:
        return np.asarray(self)[key]


class LazyMapping(Mapping[str, np.ndarray]):
    """name -> array, each read (``load(key)``) when looked up, never held."""

    def __init__(self, keys: dict[str, str], load: Callable[[str], np.ndarray]) -> None:
        self._keys, self._load = keys, load

    def __getitem__(self, name: str) -> np.ndarray:
        return self._load(self._keys[name])

    def __contains__(self, name: object) -> bool:
        return name in self._keys  # a name, not a read of the array (Mapping's default looks it up)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


class ParquetSink:
    """A Parquet file written table by table in a thread of its own: Arrow encodes and compresses without
    holding the GIL, so a window's table is written while the next window is estimated (0.6 s of a
    10-minute audit's critical path). One table is in flight at a time, so memory stays one table's."""

    def __init__(self, path: Path) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.path = path
        self._writer: Any = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="grf_audit-parquet")
        self._pending: Any = None

    def write(self, columns: dict[str, np.ndarray]) -> None:
        import pyarrow as pa

        # Here: the copy of strided columns, before the caller reuses them.
        table = pa.Table.from_arrays([arrow_array(v) for v in columns.values()], names=list(columns))
        self._wait()
        self._pending = self._pool.submit(self._write, table)

    def _write(self, table: Any) -> None:
        import pyarrow.parquet as pq

        if self._writer is None:
            # No dictionary encoding: float columns never repeat, and trying it was 3/4 of the write time.
            self._writer = pq.ParquetWriter(self.path, table.schema, use_dictionary=False)
        self._writer.write_table(table)

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # a failed write raises here, in the caller's thread

    def close(self) -> None:
        """Waits for the last table and closes the file (raises what a write raised)."""
        try:
            self._wait()
        finally:
            self._pool.shutdown(wait=True)
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    def close_quietly(self) -> None:
        """``close`` on the way out of an audit that failed: its own error is the one to report."""
        try:
            self.close()
        except Exception:  # noqa: BLE001 - the audit's error is already propagating
            pass


def arrow_array(values: np.ndarray) -> Any:
    """A 1-D float64, int64 or bool array as an Arrow array, built from its buffers: ``pyarrow.array`` would
    import pandas (0.3 s) to check whether it was handed a pandas object. Other dtypes: ``pyarrow.array``."""
    import pyarrow as pa

    v = np.asarray(values)
    types = {np.dtype(np.float64): pa.float64(), np.dtype(np.int64): pa.int64()}
    if v.ndim != 1 or (v.dtype not in types and v.dtype != np.bool_):
        return pa.array(v)
    if v.dtype == np.bool_:  # Arrow's booleans are bits, least significant first
        bits = np.packbits(v, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), v.size, [None, pa.py_buffer(bits)])
    return pa.Array.from_buffers(types[v.dtype], v.size, [None, pa.py_buffer(np.ascontiguousarray(v))])
