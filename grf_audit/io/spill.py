"""A decoded recording kept on disk, column by column, and cut into time windows for a streaming audit.

Reading a log decodes it batch by batch (an MCAP chunk, or a few thousand messages of a bag) and appends
each stream's columns to raw files in a scratch directory (``SpillWriter``), so that memory holds one batch,
not the trial. ``SpilledLog`` keeps each stream's index (its stable order by stamp) on disk too, and hands
out any time window of the trial as an ordinary in-memory ``TrialLog`` (``window``): the messages whose stamps
fall in the window, sorted by stamp exactly as a whole-trial read sorts them (stable: equal stamps keep their
recording order), with the reference signals' non-finite samples dropped the same way. A window covering the
whole trial is the whole-trial read, so both paths are one code.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..record import Column
from ..types import (
    F64,
    I64,
    ImuStream,
    JointStream,
    PressureStream,
    StreamIssue,
    TopicInfo,
    TrialLog,
    WrenchStream,
)
from .checks import check_stream

KINDS = ("imu", "joints", "wrench", "pressure")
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

    def note_bad(self, name: str, values: np.ndarray, n: int) -> None:
        self.append(f"@bad:{name}", ~np.isfinite(values).reshape(n, -1).all(axis=1), _BOOL)

    def bad_fields(self) -> list[str]:
        return [k.split(":", 1)[1] for k in self.columns if k.startswith("@bad:")]


def _filler(dtype: np.dtype, n: int) -> np.ndarray:
    return np.full(n, np.nan) if dtype == _FLOAT else np.zeros(n, dtype=dtype)


class SpillWriter:
    """Receives each batch's streams (in recording order) and appends them to ``directory``."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.streams: dict[str, _SpilledStream] = {}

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

    def add_imu(self, imu: ImuStream, log_ns: I64) -> None:
        s = self._stream("imu", imu.topic)
        n = imu.t_ns.shape[0]
        self._stamps(s, imu.t_ns, log_ns, imu.frame_id)
        q = imu.orientation_xyzw if imu.orientation_xyzw is not None else np.full((n, 4), np.nan)
        s.has_orientation |= imu.orientation_xyzw is not None
        s.note_bad("orientation", q, n)  # counted only if the stream has an orientation at all
        for name, arr in (("gyro", imu.angular_velocity_imu), ("acc", imu.specific_force_imu), ("quat", q)):
            for c in range(arr.shape[1]):
                s.append(f"{name}{c}", arr[:, c])
        s.note_bad("angular_velocity", imu.angular_velocity_imu, n)
        s.note_bad("linear_acceleration", imu.specific_force_imu, n)
        s.finish_batch(n)

    def add_joints(self, js: JointStream, log_ns: I64) -> None:
        s = self._stream("joints", js.topic)
        n = js.t_ns.shape[0]
        self._stamps(s, js.t_ns, log_ns, "")
        for c, name in enumerate(js.names):
            if name not in s.names:
                s.names.append(name)
            s.append(f"q:{name}", js.position[:, c])
            if js.velocity is not None:
                s.has_velocity = True
                s.append(f"v:{name}", js.velocity[:, c])
        s.note_bad("position", js.position, n)
        s.finish_batch(n)

    def add_wrench(self, w: WrenchStream, log_ns: I64) -> None:
        s = self._stream("wrench", w.topic)
        n = w.t_ns.shape[0]
        self._stamps(s, w.t_ns, log_ns, w.frame_id)
        for c in range(3):
            s.append(f"f{c}", w.force_sensor[:, c])
            s.append(f"m{c}", w.torque_sensor[:, c])
        s.note_bad("force", w.force_sensor, n)
        s.note_bad("torque", w.torque_sensor, n)
        s.finish_batch(n)

    def add_pressure(self, p: PressureStream, log_ns: I64) -> None:
        s = self._stream("pressure", p.topic)
        n = p.t_ns.shape[0]
        self._stamps(s, p.t_ns, log_ns, p.frame_id)
        s.names = s.names or list(p.point_names)
        for c in range(p.normal_force.shape[1]):
            s.append(f"p{c}", p.normal_force[:, c])
        s.note_bad("normal_force", p.normal_force, n)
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
        # One stream at a time in memory: its stamps, log times and flags, for the checks and its index.
        spans = [
            (int(v.min()), int(v.max())) for v in (s.columns["@log"].load() for s in self.streams.values())
        ]
        span = (min(a for a, _ in spans), max(b for _, b in spans)) if spans else (0, 0)
        for topic, s in self.streams.items():
            t_rec = s.columns["@stamp"].load()
            bad = {
                k: s.columns[f"@bad:{k}"].load().astype(bool)
                for k in s.bad_fields()
                if k != "orientation" or s.has_orientation
            }
            # check_stream reads non-finite values: hand it the per-sample flags as NaN / 0.
            flags = {k: np.where(b, np.nan, 0.0) for k, b in bad.items()}
            issues += check_stream(topic, t_rec, s.columns["@log"].load(), flags, span)
            del flags
            keep = None
            if s.kind in ("imu", "joints"):
                # The estimator's reference signals cannot carry NaN: those samples are dropped (reported
                # above as non_finite); the audited sensors keep theirs for the detectors to judge. Joint
                # columns never reported at all stay NaN for the aligner to name.
                ok = np.ones(s.rows, dtype=bool)
                if s.kind == "imu":
                    for b in bad.values():
                        ok &= ~b
                else:
                    ok = self._joint_rows_finite(s)
                keep = ok if (not ok.all() and ok.any()) else None
            order = np.argsort(t_rec, kind="stable")
            d = s.directory
            ix = _Index(Column(d / "order.bin", _INT), Column(d / "sorted.bin", _INT), None)
            ix.order.write(order)
            ix.sorted_ns.write(t_rec[order])
            if keep is not None:
                ix.keep = Column(d / "keep.bin", _BOOL)
                ix.keep.write(keep)
            for c in (ix.order, ix.sorted_ns, ix.keep):
                if c is not None:
                    c.flush()
            self.index[topic] = ix
            del order, t_rec, bad
        self.issues = tuple(issues)

    def _joint_rows_finite(self, s: _SpilledStream) -> np.ndarray:
        ok = np.ones(s.rows, dtype=bool)
        for name in s.names:
            q = self._column(s, f"q:{name}")
            if np.isfinite(q).any():  # a joint never reported stays NaN: align names it
                ok &= np.isfinite(q)
        return ok

    @staticmethod
    def _column(s: _SpilledStream, name: str, rows: I64 | None = None) -> np.ndarray:
        col = s.columns[name]
        return col.load() if rows is None else col.take(rows)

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
        for topic, s in self.streams.items():
            ix = self.index[topic]
            a = 0 if lo_ns is None else ix.searchsorted(lo_ns)
            b = ix.sorted_ns.rows if hi_ns is None else ix.searchsorted(hi_ns)
            rows = ix.order.read(a, b)
            t = ix.sorted_ns.read(a, b)
            if ix.keep is not None:
                use = ix.keep.take(rows).astype(bool)
                rows, t = rows[use], t[use]

            def cols(prefix: str, k: int, s: _SpilledStream = s, rows: I64 = rows) -> F64:
                return (
                    np.column_stack([self._column(s, f"{prefix}{c}", rows) for c in range(k)])
                    if k
                    else np.zeros((rows.shape[0], 0))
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
                pos = np.column_stack([self._column(s, f"q:{n}", rows) for n in s.names])
                vel = None
                if s.has_velocity:
                    vel = np.column_stack(
                        [
                            self._column(s, f"v:{n}", rows)
                            if f"v:{n}" in s.columns
                            else np.full(rows.shape, np.nan)
                            for n in s.names
                        ]
                    )
                joints = JointStream(topic=topic, names=tuple(s.names), t_ns=t, position=pos, velocity=vel)
            elif s.kind == "wrench":
                wrenches[topic] = WrenchStream(
                    topic=topic,
                    frame_id=s.frame_id,
                    t_ns=t,
                    force_sensor=np.column_stack([self._column(s, f"f{c}", rows) for c in range(3)]),
                    torque_sensor=np.column_stack([self._column(s, f"m{c}", rows) for c in range(3)]),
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
        return self._trial_log(imu, joints, wrenches, pressures)

    def _trial_log(
        self,
        imu: ImuStream | None,
        joints: JointStream | None,
        wrenches: dict[str, WrenchStream],
        pressures: dict[str, PressureStream],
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
        )

    def close(self) -> None:
        self.streams, self.index = {}, {}
        shutil.rmtree(self.directory, ignore_errors=True)
