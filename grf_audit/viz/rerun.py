"""The Rerun recording of an audit: every Rerun call of grf_audit lives in this module.

One call, :func:`write_recording`, sends a whole trial to a ``.rrd`` file (written atomically), a newly
spawned viewer or a running one; :class:`RecordingWriter` sends it in pieces (a streaming audit's windows).
Time series go out as whole columns (``send_columns``, one Arrow chunk per block of rows, never one ``log``
per sample) on the timeline ``log_time``, whose values are the log's own clock (``t_ns``): a timestamp
timeline when that clock is Unix time, a duration timeline when it counts from zero as a simulation's does.
Rerun's own wall-clock ``log_time`` and ``log_tick`` are switched off so they never mix with it.

Entity tree::

    forces/left/fz                                       Scalars, one instance per Series of the channel
                                                         (estimated, measured, truth, band, ...)
    forces/left/residual                                 Scalars, one instance per channel of the group
    gait/phase                                           StateChange band: double / left / right / no support
    findings/log                                         TextLog, one entry per finding at its start
    findings/<sensor>/<channel>                          StateChange band: the finding's type while it lasts
    summary                                              TextDocument (markdown)
    world/...                                            3-D scene, when a RobotScene is given

The lines of a plot are instances of one entity, so that they share one time column and one row id per
frame (an hour at 1 kHz of a 40-channel audit is 5x smaller and faster than with an entity per line). Values
are Rerun's Scalars (float64) holding float32 values (a 24-bit mantissa, 6e-8 relative: far below a pixel;
the audit's numbers are in report.json and estimates.parquet), which compress better. A NaN is drawn as a
gap. Long trials are decimated to a min/max envelope (see :func:`series_bin_frames`) so that the file and the
viewer stay responsive while every spike stays visible.

Styling (colours, names) is static; the viewer layout is a blueprint declared in :func:`build_blueprint`
and sent with the data. Rerun's Python API and file format change between minor releases: this module is
written for rerun-sdk 0.46 (pyproject.toml pins the minor version; tests check every file with
``rerun rrd verify``).
"""

from __future__ import annotations

import math
import os
import tempfile
import uuid
import xml.etree.ElementTree as ET
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# No usage data leaves the machine unless the user asked for it; read by rerun when it is imported.
os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
os.environ.setdefault("TELEMETRY_ENABLED", "false")  # rerun 0.41's OpenTelemetry switch (SDK and viewer)
# Rerun's URDF loader warns once per mesh it cannot resolve (a URDF whose meshes are not installed, as iCub's
# here): dozens of lines that bury our one-line summary. Errors still show; RUST_LOG set by the user wins.
os.environ.setdefault("RUST_LOG", "error")

import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402
from numpy.typing import NDArray  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from grf_audit.errors import GrfAuditError, InputError  # noqa: E402
from grf_audit.types import F64, I64  # noqa: E402
from grf_audit.viz.data import PATH_PART as _PATH_PART  # noqa: E402
from grf_audit.viz.data import RerunTarget, RobotScene, Series  # noqa: E402
from grf_audit.viz.envelope import envelope_bin_frames, envelope_rows, min_max_envelope  # noqa: E402

APPLICATION_ID = "grf_audit"
TIMELINE = "log_time"
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"

# Gait phase codes of the pipeline (int8 per frame) and how the band shows them.
PHASE_NAMES = {0: "double support", 1: "left single support", 2: "right single support", 3: "no support"}
_PHASE_COLORS = {0: (148, 103, 189), 1: (31, 119, 180), 2: (255, 127, 14), 3: (127, 127, 127)}

_LABEL_COLORS = {"estimated": (31, 119, 180), "measured": (255, 127, 14), "truth": (44, 160, 44)}
# Residuals of one group share a plot, so each channel gets its own colour there.
_PALETTE = (
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
)

# Rows per Arrow chunk. A 10-minute 1 kHz series is ~10 chunks: large enough that per-call overhead vanishes,
# small enough for the viewer to page and for the writer not to hold the whole column twice.
_BLOCK_ROWS = 65_536
# Rows per time series kept at the log's full rate; a longer trial becomes a min/max envelope of this many rows
# (10 minutes at 1 kHz: what the viewer still shows fluidly).
FULL_RATE_MAX_ROWS = 600_000
# A log clock that starts after 2000-01-01 is Unix time; before that it counts from zero (simulation).
_UNIX_TIME_FROM_NS = 946_684_800 * 10**9
_FINDING_KEYS = ("sensor", "channel", "type", "start_s", "end_s", "magnitude", "text")
_FLUSH_TIMEOUT_S = 120.0
_RRD_FOOTER_MAGIC = b"RRF2FOOT"  # an RRD file (format 2, rerun 0.2x-0.4x) ends with this and a u32 version


# ----------------------------------------------------------------------------------------------------------
# Entry point


def write_recording(
    target: RerunTarget,
    *,
    recording_name: str,
    t_ns: NDArray[np.int64],
    series: Sequence[Series],
    phases: NDArray[np.int8] | None,
    findings: Sequence[Mapping[str, Any]] | Callable[[], tuple[Sequence[Mapping[str, Any]], str]],
    summary_markdown: str = "",
    start_ns: int = 0,
    robot: RobotScene | None = None,
    robot_t_ns: NDArray[np.int64] | None = None,
) -> None:
    """Send one audited trial to ``target``.

    ``t_ns`` (int64, non-decreasing) is the log clock of every per-frame array: ``series`` values, ``phases``
    (int8: 0 double support, 1 left single, 2 right single, 3 none) and the ``robot`` scene. ``findings`` are
    dicts with keys sensor, channel, type, start_s, end_s, magnitude, text, times in seconds from
    ``start_ns``; or a function returning them and the summary, called once the series and the scene are
    sent. ``robot_t_ns``: the ``robot`` scene is on this clock of its own, already decimated to its rate;
    None: on ``t_ns``. Series values may be any array-like with ``shape`` that NumPy can read
    (``grf_audit.io.store.LazyArray``; with a ``read(a, b)`` method, a block of frames at a time). The series
    are sent at the rate ``target.series_rate_hz`` asks for (automatic: every frame up to
    :data:`FULL_RATE_MAX_ROWS` frames, else a min/max envelope; see :func:`series_bin_frames`). A ``.rrd``
    file appears complete or not at all: it is written under a temporary name in the same directory and
    renamed when finished. (A streaming audit sends its trial in pieces through :class:`RecordingWriter`.)
    """
    t = _check_clock(t_ns)
    _check_inputs(t, series, phases, robot if robot_t_ns is None else None)
    robot_t = t if robot_t_ns is None else _check_clock(robot_t_ns)
    if not callable(findings):
        for i, f in enumerate(findings):
            _check_finding(i, f)  # before anything is written
    with RecordingWriter(
        target, recording_name=recording_name, t_ns=t, series=series, start_ns=start_ns, robot=robot
    ) as writer:
        writer.send_series(0, t.size)
        if phases is not None:
            writer.send_phases(np.asarray(phases))
        if robot is not None:
            writer.send_robot(robot, robot_t, decimated=robot_t_ns is not None)
        if callable(findings):  # known only now (computed while the series were sent)
            findings, summary_markdown = findings()
        writer.send_conclusion(findings, summary_markdown)


class RecordingWriter:
    """An open recording that a trial is sent to in pieces: frame ranges of its series, blocks of its 3-D
    scene, the gait phases, then the findings and the summary. Entered, it opens the sink (see
    :func:`write_recording`); left without an error, it finishes it (a ``.rrd`` file is renamed into place).

    ``series`` fixes the recording's plots and layout up front (their values are read only when a range is
    sent); ``robot``, when given, is a scene whose static parts (URDF, soles) describe the layout too. Static
    data (styling, geometry) is sent once however many pieces follow."""

    def __init__(
        self,
        target: RerunTarget,
        *,
        recording_name: str,
        t_ns: NDArray[np.int64],
        series: Sequence[Series],
        start_ns: int = 0,
        robot: RobotScene | None = None,
    ) -> None:
        self.target = target
        self.t = _check_clock(t_ns)
        self.lines = _plot_lines(series)
        self._styled: set[str] = set()  # plots whose (static) line styles are sent
        self.bin_frames = series_bin_frames(self.t, target.series_rate_hz)
        self._blueprint = build_blueprint(series, robot=robot)
        self._name = recording_name
        self._start_ns = int(start_ns)
        self.clock = _Clock(is_unix_time=self.t.size > 0 and int(self.t[0]) >= _UNIX_TIME_FROM_NS)
        self._stack = ExitStack()
        self.rec: _Recording | None = None

    def __enter__(self) -> RecordingWriter:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        if not rr.is_enabled(rec):  # Rerun's own switch would drop every call and leave no file, silently
            raise GrfAuditError(f"{self.target.describe()}: Rerun is switched off here (RERUN=off): unset it")
        # Our "log_time" is the log's clock: Rerun's wall-clock "log_time" and "log_tick" must not mix with it.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        self._stack.enter_context(_sink(self.target, rec, self._blueprint))
        self.rec = _Recording(rec)
        rec.send_recording_name(self._name)
        if self._start_ns > 0:
            rec.send_recording_start_time_nanos(self._start_ns)
        return self

    def __exit__(self, *exc: Any) -> bool:
        return bool(self._stack.__exit__(*exc))

    def flush(self) -> None:
        """Wait for the encoder (bounds its queue; raises if the sink failed)."""
        _flush(self._open(), self.target)

    def _open(self) -> _Recording:
        if self.rec is None:
            raise RuntimeError("RecordingWriter used outside its with block")
        return self.rec

    def series_end(self, b: int) -> int:
        """The largest frame index <= ``b`` that a range of :meth:`send_series` may end at (an envelope
        bin is sent whole)."""
        return b if b >= self.t.size else b - b % self.bin_frames

    def send_series(self, a: int, b: int, paths: Sequence[str] | None = None) -> None:
        """Frames [a, b) of the plots at ``paths`` (None: all). ``a`` must start an envelope bin and ``b`` end
        one (see :meth:`series_end`), so that pieces give the rows the whole trial gives."""
        if a % self.bin_frames or self.series_end(b) != b or not 0 <= a <= b <= self.t.size:
            raise ValueError(f"series range [{a}, {b}) does not fall on bins of {self.bin_frames} frames")
        rec = self._open()
        step = _BLOCK_ROWS if self.bin_frames == 1 else self.bin_frames * (_BLOCK_ROWS // 2)
        # Each block's rows and time column, made once for every plot rather than once per plot.
        blocks = [
            (lo, min(lo + step, b), *_block_rows(self.clock, self.t[lo : min(lo + step, b)], self.bin_frames))
            for lo in range(a, b, step)
        ]
        for path in self.lines if paths is None else paths:
            lines = self.lines[path]
            if path not in self._styled:  # static: once, not with every piece
                self._styled.add(path)
                rec.log(
                    path,
                    rr.SeriesLines(
                        colors=[line.color for line in lines],
                        names=[line.name for line in lines],
                        widths=[line.width for line in lines],
                    ),
                    static=True,
                )
            for lo, hi, times, keep in blocks:
                _send_series_rows(rec, path, times, keep, lines, lo, hi, self.bin_frames)
            if b - a > _BLOCK_ROWS:
                # The encoder is slower than send_columns: waiting for it after each long entity bounds the
                # queue to one entity, so that memory does not grow with the trial's length.
                self.flush()

    def send_phases(self, phases: NDArray[np.integer]) -> None:
        """The gait phase of every frame of the trial (codes of :data:`PHASE_NAMES`)."""
        _log_phases(self._open(), self.clock, self.t, np.asarray(phases))

    def send_robot(self, robot: RobotScene, t_ns: NDArray[np.int64], *, decimated: bool = True) -> None:
        """A block of the 3-D scene: its frames at ``t_ns`` (``decimated``: already at the scene's rate)."""
        t = _check_clock(t_ns)
        _check_robot(t.size, robot)
        if t.size:
            _log_robot(self._open(), self.clock, t, robot, decimated=decimated, flush=self.flush)

    def send_conclusion(self, findings: Sequence[Mapping[str, Any]], summary_markdown: str) -> None:
        """The findings (dicts as :func:`write_recording` takes them) and the summary (markdown)."""
        checked = [_check_finding(i, f) for i, f in enumerate(findings)]
        rec = self._open()
        rec.log("summary", rr.TextDocument(summary_markdown, media_type="text/markdown"), static=True)
        _log_findings(rec, self.clock, checked, self._start_ns)


class _Recording:
    """A recording stream that sends each static entry (entity path and archetype) once: a scene sent in
    blocks repeats none of its geometry or styling."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.stream = rec
        self._sent: set[tuple[str, str]] = set()
        self.urdf_tree: Any = None  # the robot's URDF as Rerun loaded it (its geometry is sent once)

    def log(self, path: str, entry: Any, *, static: bool = False) -> None:
        if static:
            key = (path, type(entry).__name__)
            if key in self._sent:
                return
            self._sent.add(key)
        self.stream.log(path, entry, static=static)

    def send_columns(self, path: str, **kwargs: Any) -> None:
        self.stream.send_columns(path, **kwargs)

    def send_chunks(self, chunks: Any) -> None:
        self.stream.send_chunks(chunks)

    def flush(self, timeout_sec: float) -> None:
        self.stream.flush(timeout_sec=timeout_sec)


# ----------------------------------------------------------------------------------------------------------
# Sinks


@contextmanager
def _sink(target: RerunTarget, rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> Iterator[None]:
    if target.save_path is not None:
        with _atomic_rrd(target, rec, blueprint):
            yield
        return
    if target.spawn:
        rec.spawn(connect=True, default_blueprint=blueprint)
    else:
        url = str(target.connect_url)
        if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise InputError(None, f"Rerun URL {url!r} must look like {DEFAULT_CONNECT_URL}")
        # The blueprint goes below, once connected: handed to connect_grpc, a large one blocks forever when
        # nobody listens (rerun 0.41).
        rec.connect_grpc(url)
    # A live viewer may hold a layout from an earlier run of the app: show this one.
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
    try:
        yield
        _flush(rec, target)
    finally:
        rec.disconnect()


def _flush(rec: rr.RecordingStream | _Recording, target: RerunTarget) -> None:
    """Wait until everything sent so far is written or delivered (rerun raises RuntimeError if it cannot)."""
    try:
        rec.flush(timeout_sec=_FLUSH_TIMEOUT_S)
    except RuntimeError as err:
        raise GrfAuditError(f"could not send the recording to {target.describe()}: {err}") from err


@contextmanager
def _atomic_rrd(target: RerunTarget, rec: rr.RecordingStream, blueprint: rrb.Blueprint) -> Iterator[None]:
    path = Path(str(target.save_path))
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(path, f"cannot write the recording: directory {directory} does not exist")
    if path.is_dir():
        raise InputError(path, "cannot write the recording: this is a directory")
    # Same directory, so the final rename is atomic; hidden and unique, so nothing mistakes it for a result.
    tmp = directory / f".{path.name}.{uuid.uuid4().hex[:12]}.part"
    try:
        rec.save(tmp, default_blueprint=blueprint)
        yield
        _flush(rec, target)
        rec.disconnect()  # closes the file and writes its footer (the chunk manifest)
        if not _has_rrd_footer(tmp):
            raise GrfAuditError(f"{path}: the recording was not written completely (no RRD footer)")
        os.replace(tmp, path)
    except OSError as err:
        raise InputError(path, f"cannot write the recording: {err.strerror or err}") from err
    finally:
        rec.disconnect()
        tmp.unlink(missing_ok=True)


def _has_rrd_footer(path: Path) -> bool:
    """Whether the file ends in an RRD footer, i.e. the writer finished it (the file sink reports I/O errors
    only in its log). Reads the last bytes only: ``rerun_bindings.check_for_rrd_footer`` reads the whole file
    (1.6 s for 0.5 GB)."""
    with open(path, "rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() < len(_RRD_FOOTER_MAGIC) + 4:
            return False
        fh.seek(-(len(_RRD_FOOTER_MAGIC) + 4), os.SEEK_END)
        return fh.read(len(_RRD_FOOTER_MAGIC)) == _RRD_FOOTER_MAGIC


# ----------------------------------------------------------------------------------------------------------
# Checks


def _check_clock(t_ns: NDArray[np.int64]) -> I64:
    t = np.asarray(t_ns)
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"t_ns must be a 1-D integer array of nanoseconds, got {t.dtype} {t.shape}")
    t = t.astype(np.int64, copy=False)
    if t.size > 1 and np.any(np.diff(t) < 0):
        raise ValueError("t_ns must be non-decreasing")
    return t


def _check_inputs(
    t: I64, series: Sequence[Series], phases: NDArray[np.int8] | None, robot: RobotScene | None
) -> None:
    n = t.size
    seen: set[str] = set()
    for s in series:
        if np.shape(s.values) != (n,):
            raise ValueError(f"Series {s.path}: {np.shape(s.values)[0]} values for {n} timestamps")
        if s.path in seen:
            raise ValueError(f"Series {s.path} given twice")
        seen.add(s.path)
    channels = {s.channel_path for s in series}
    clash = sorted(channels & {residual_entity(s.channel_path) for s in series if s.label == "residual"})
    if clash:
        raise ValueError(f"Series entity {clash[0]!r} is also the residual plot of its group: rename it")
    if phases is not None:
        p = np.asarray(phases)
        if p.shape != (n,):
            raise ValueError(f"phases: shape {p.shape}, expected ({n},)")
        if p.size and (p.min() < 0 or p.max() > 3):
            raise ValueError("phases must hold codes 0..3")
    if robot is not None:
        _check_robot(n, robot)


def _check_robot(n: int, robot: RobotScene) -> None:
    def expect(name: str, a: Any, shape: tuple[int, ...]) -> None:
        if np.shape(a) != shape:
            raise ValueError(f"RobotScene.{name}: shape {np.shape(a)}, expected {shape}")

    expect("com_world", robot.com_world, (n, 3))
    if robot.rate_hz <= 0:
        raise ValueError("RobotScene.rate_hz must be positive")
    for foot in robot.feet:
        if foot not in robot.sole_rotation_world or foot not in robot.contact_points_sole:
            raise ValueError(f"RobotScene: foot {foot!r} lacks a rotation or contact points")
        if not _PATH_PART.match(foot):
            raise ValueError(f"RobotScene: foot name {foot!r} must be one path part of [A-Za-z0-9_.-]+")
        k = np.shape(robot.contact_points_sole[foot])[0]
        expect(f"sole_position_world[{foot!r}]", robot.sole_position_world[foot], (n, 3))
        expect(f"sole_rotation_world[{foot!r}]", robot.sole_rotation_world[foot], (n, 3, 3))
        expect(f"contact_points_sole[{foot!r}]", robot.contact_points_sole[foot], (k, 3))
        for name in ("point_force_estimated", "point_force_measured"):
            forces = getattr(robot, name)
            if foot in forces:
                expect(f"{name}[{foot!r}]", forces[foot], (n, k))
        for name in ("cop_estimated_sole", "cop_measured_sole"):
            cops = getattr(robot, name)
            if foot in cops and np.shape(cops[foot]) not in ((n, 2), (n, 3)):
                raise ValueError(
                    f"RobotScene.{name}[{foot!r}]: shape {np.shape(cops[foot])}, expected ({n}, 2|3)"
                )
        if foot in robot.friction_active:
            expect(f"friction_active[{foot!r}]", robot.friction_active[foot], (n,))
        if foot in robot.force_estimated_sole:
            expect(f"force_estimated_sole[{foot!r}]", robot.force_estimated_sole[foot], (n, 3))
    if robot.urdf_xml is not None:
        if robot.base_position_world is None or robot.base_rotation_world is None:
            raise ValueError("RobotScene: urdf_xml needs base_position_world and base_rotation_world")
        expect("base_position_world", robot.base_position_world, (n, 3))
        expect("base_rotation_world", robot.base_rotation_world, (n, 3, 3))
        for joint, q in robot.joint_positions.items():
            expect(f"joint_positions[{joint!r}]", q, (n,))


@dataclass(frozen=True)
class _Finding:
    sensor: str
    channel: str
    type: str
    start_s: float
    end_s: float | None
    magnitude: float | None
    text: str


def _check_finding(i: int, f: Mapping[str, Any]) -> _Finding:
    missing = [k for k in _FINDING_KEYS if k not in f]
    if missing:
        raise ValueError(f"finding {i}: missing keys {missing}")
    end = f["end_s"]
    magnitude = f["magnitude"]
    return _Finding(
        sensor=str(f["sensor"]),
        channel=str(f["channel"]),
        type=str(f["type"]),
        start_s=float(f["start_s"]),
        end_s=None if end is None or not math.isfinite(float(end)) else float(end),
        magnitude=None if magnitude is None else float(magnitude),
        text=str(f["text"]),
    )


# ----------------------------------------------------------------------------------------------------------
# Time


@dataclass(frozen=True)
class _Clock:
    """Turns log-clock nanoseconds into the ``log_time`` index column (one kind per recording)."""

    is_unix_time: bool

    def column(self, t_ns: I64) -> rr.TimeColumn:
        t = np.ascontiguousarray(t_ns, dtype=np.int64)
        if self.is_unix_time:
            return rr.TimeColumn(TIMELINE, timestamp=t.view("datetime64[ns]"))
        return rr.TimeColumn(TIMELINE, duration=t.view("timedelta64[ns]"))


# ----------------------------------------------------------------------------------------------------------
# Time series


def _rgb(c: tuple[int, int, int]) -> list[int]:
    return [c[0], c[1], c[2]]


# The uncertainty band of an estimate: two thin lines in its colour, translucent (Rerun draws no filled areas).
BAND_LABELS = ("estimated_lo", "estimated_hi")


def residual_entity(channel_path: str) -> str:
    """Where a channel's residual goes: its group's residual entity, one instance per channel (a channel at the
    top level has a group of its own)."""
    parent = channel_path.rpartition("/")[0]
    return f"{parent or channel_path}/residual"


@dataclass(frozen=True)
class _Line:
    series: Series
    name: str
    color: list[int]  # RGB or RGBA
    width: float


def _line(s: Series, channel_index: int) -> _Line:
    unit = f" [{s.unit}]" if s.unit else ""
    if s.label == "residual":
        # Shown with the group's other residuals, so the name carries the channel.
        color = _PALETTE[channel_index % len(_PALETTE)]
        return _Line(s, f"{s.channel_path.rsplit('/', 1)[-1]} residual{unit}", _rgb(color), 1.5)
    if s.label in BAND_LABELS:
        c = _LABEL_COLORS["estimated"]
        side = "lower" if s.label == "estimated_lo" else "upper"
        return _Line(s, f"estimated, {side} bound{unit}", [c[0], c[1], c[2], 110], 0.8)
    if s.label.startswith("measured_"):
        # A second measurement of the same quantity (e.g. one per sensor): measured's colour family.
        return _Line(s, f"{s.label.replace('_', ' ', 1)}{unit}", _rgb(_LABEL_COLORS["measured"]), 1.5)
    color = _LABEL_COLORS.get(s.label, _PALETTE[(channel_index + 3) % len(_PALETTE)])
    return _Line(s, f"{s.label}{unit}", _rgb(color), 1.5)


def plot_entities(series: Sequence[Series]) -> dict[str, list[str]]:
    """Entity path -> the instance names of its lines, in instance order (what the viewer's legend shows)."""
    return {path: [line.name for line in lines] for path, lines in _plot_lines(series).items()}


def _plot_lines(series: Sequence[Series]) -> dict[str, list[_Line]]:
    channel_index = {ch: i for i, ch in enumerate(dict.fromkeys(s.channel_path for s in series))}
    entities: dict[str, list[_Line]] = {}
    for s in series:
        path = residual_entity(s.channel_path) if s.label == "residual" else s.channel_path
        entities.setdefault(path, []).append(_line(s, channel_index[s.channel_path]))
    return entities


# ----------------------------------------------------------------------------------------------------------
# Decimation of long time series


def series_bin_frames(t_ns: NDArray[np.int64], rate_hz: float | None = None) -> int:
    """Frames per bin of the min/max envelope that the time series are sent as (1: every frame).

    Automatic (``rate_hz`` None): every frame up to :data:`FULL_RATE_MAX_ROWS` frames, else the smallest bin
    whose two rows per bin fit that budget (an hour at 1 kHz: bins of 12 ms). With ``rate_hz``, bins of
    ``2 / rate_hz`` seconds at the log's mean frame rate; a rate at or above the frame rate keeps
    every frame (bins of two frames would give as many rows)."""
    t = np.asarray(t_ns, dtype=np.int64)
    n = t.size
    if rate_hz is None:
        return envelope_bin_frames(n, FULL_RATE_MAX_ROWS)
    duration_s = (int(t[-1]) - int(t[0])) * 1e-9 if n > 1 else 0.0
    if duration_s <= 0 or math.isinf(rate_hz):
        return 1
    bin_frames = math.floor(2 * ((n - 1) / duration_s) / rate_hz + 1e-6)  # 19.9999... is 20
    return bin_frames if bin_frames > 2 else 1


def _scalar_column(values: NDArray[np.float32]) -> rr.ComponentColumn:
    """One row per frame with one scalar per line (NaN included: the viewer draws it as a gap), as Rerun's
    Scalars, which are float64. The values are float32 widened (exactly): their 29 zero low bits are what the
    file's LZ4 squeezes, so the file grows by a seventh, not by the third that full float64 values cost."""
    m, k = values.shape
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1).astype(np.float64)
    # Rows of k by offsets (``Scalars.columns(...).partition`` takes 100x longer to say the same).
    offsets = np.arange(m + 1, dtype=np.int32) * k
    return rr.ComponentColumn(
        rr.Scalars.descriptor_scalars(), rr.components.ScalarBatch(flat), offsets=offsets
    )


def _read_range(values: Any, a: int, b: int) -> np.ndarray:
    """Frames [a, b) of a series' values: ``read(a, b)`` where the values offer it (a column on disk reads just
    those rows), else a slice."""
    read = getattr(values, "read", None)
    return np.asarray(read(a, b) if read is not None else np.asarray(values)[a:b])


def _block_rows(clock: _Clock, t: I64, bin_frames: int) -> tuple[rr.TimeColumn, NDArray[np.bool_] | None]:
    """The time column of a block of frames ``t`` (whole envelope bins when ``bin_frames`` > 1), and which of
    the envelope's rows are kept (None: every frame is a row)."""
    if bin_frames > 1:
        row_t, keep = envelope_rows(t, bin_frames)
        return clock.column(row_t), keep
    return clock.column(t), None


def _send_series_rows(
    rec: _Recording,
    path: str,
    times: rr.TimeColumn,
    keep: NDArray[np.bool_] | None,
    lines: Sequence[_Line],
    a: int,
    b: int,
    bin_frames: int,
) -> None:
    """Frames [a, b) of the entity at ``path`` (whole envelope bins when ``bin_frames`` > 1) as one chunk,
    at ``times`` (``_block_rows``)."""
    # float32 first: half the memory traffic, and the envelope's extremes are the same values.
    columns = []
    for line in lines:
        c = _read_range(line.series.values, a, b).astype(np.float32)
        columns.append(c if keep is None else min_max_envelope(c, bin_frames)[keep])
    rec.send_columns(path, indexes=[times], columns=[_scalar_column(np.column_stack(columns))])


# ----------------------------------------------------------------------------------------------------------
# Gait phases and findings


def _log_phases(rec: _Recording, clock: _Clock, t: I64, phases: NDArray[np.integer]) -> None:
    codes = sorted(PHASE_NAMES)
    rec.log(
        "gait/phase",
        rr.StateConfiguration(
            values=[PHASE_NAMES[c] for c in codes], colors=[_rgb(_PHASE_COLORS[c]) for c in codes]
        ),
        static=True,
    )
    if phases.size == 0:
        return
    # The band needs only the transitions.
    starts = np.concatenate(([0], np.flatnonzero(np.diff(phases)) + 1))
    states = [PHASE_NAMES[int(c)] for c in phases[starts]]
    rec.send_columns(
        "gait/phase", indexes=[clock.column(t[starts])], columns=rr.StateChange.columns(state=states)
    )


def _fmt(x: float | None, spec: str) -> str:
    return "?" if x is None or not math.isfinite(x) else format(x, spec)


def finding_text(f: Mapping[str, Any]) -> str:
    """The one-line text a finding gets in the recording's log."""
    return _finding_line(_check_finding(0, f))


def _finding_line(c: _Finding) -> str:
    return (
        f"{c.sensor} {c.channel}: {c.type} from {_fmt(c.start_s, '.3f')} s to {_fmt(c.end_s, '.3f')} s, "
        f"magnitude {_fmt(c.magnitude, '.4g')}: {c.text}"
    )


def finding_lane(sensor: str, channel: str) -> str:
    """Entity path of the band that marks the findings of one sensor channel."""
    # A topic name such as "/pressure/left" becomes the path findings/pressure/left/<channel>.
    parts = [p for p in sensor.split("/") if p] or ["unnamed"]
    return "/".join(
        ["findings", *map(rr.escape_entity_path_part, parts), rr.escape_entity_path_part(channel)]
    )


def _log_findings(rec: _Recording, clock: _Clock, findings: Sequence[_Finding], start_ns: int) -> None:
    if not findings:
        return

    def ns(s: float) -> int:
        return start_ns + round(s * 1e9)

    order = sorted(range(len(findings)), key=lambda i: findings[i].start_s)
    texts = [_finding_line(findings[i]) for i in order]
    rec.send_columns(
        "findings/log",
        indexes=[clock.column(np.array([ns(findings[i].start_s) for i in order], dtype=np.int64))],
        columns=rr.TextLog.columns(text=texts, level=["WARN"] * len(texts)),
    )
    # One band per sensor channel; overlapping findings on a channel show as "type1 + type2".
    events: dict[str, list[tuple[int, int, str]]] = {}
    for f in findings:
        lane = events.setdefault(finding_lane(f.sensor, f.channel), [])
        lane.append((ns(f.start_s), +1, f.type))
        if f.end_s is not None:
            lane.append((ns(max(f.end_s, f.start_s)), -1, f.type))
    for lane_path, lane_events in events.items():
        times, states = _sweep(lane_events)
        rec.send_columns(
            lane_path, indexes=[clock.column(times)], columns=rr.StateChange.columns(state=states)
        )


def _sweep(events: list[tuple[int, int, str]]) -> tuple[I64, list[str]]:
    """The band's state at each event time: the active finding types joined, "" (a reset) when none."""
    active: Counter[str] = Counter()
    times: list[int] = []
    states: list[str] = []
    events = sorted(events, key=lambda e: (e[0], -e[1]))
    i = 0
    while i < len(events):
        t = events[i][0]
        while i < len(events) and events[i][0] == t:
            active[events[i][2]] += events[i][1]
            i += 1
        state = " + ".join(sorted(k for k, v in active.items() if v > 0))
        if not states or state != states[-1]:
            times.append(t)
            states.append(state)
    return np.array(times, dtype=np.int64), states


# ----------------------------------------------------------------------------------------------------------
# 3-D scene


_FRICTION_CONE_HEIGHT_M = 0.12  # drawn size of the friction pyramid (its shape, not a force)
_SKELETON_COLOR = (70, 70, 70)
_BODY_ENTITY = "world/body"  # our transforms and skeleton; the loader's geometry is world/<robot name>


def decimate(t: I64, rate_hz: float) -> NDArray[np.intp]:
    """Indices of the frames closest after each tick of a ``rate_hz`` grid (robust to an irregular clock)."""
    if t.size == 0:
        return np.zeros(0, dtype=np.intp)
    step = max(1, round(1e9 / rate_hz))
    ticks = np.arange(int(t[0]), int(t[-1]) + 1, step, dtype=np.int64)
    return np.unique(np.searchsorted(t, ticks, side="left").clip(0, t.size - 1))


def _polygon(points_sole: F64) -> F64:
    """The contact points as a closed outline (sorted by angle about their centroid in the sole plane)."""
    p = np.asarray(points_sole, dtype=np.float64)
    c = p.mean(axis=0)
    order = np.argsort(np.arctan2(p[:, 1] - c[1], p[:, 0] - c[0]))
    return np.vstack((p[order], p[order[:1]]))


def _finite_rows(*arrays: F64) -> NDArray[np.bool_]:
    """Rows where every array is finite (kinematics is NaN where the IMU gave nothing)."""
    ok = np.ones(arrays[0].shape[0], dtype=bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
    return ok


def _transform_columns(
    translation: F64, quat_xyzw: F64, frames: tuple[str, str] | None = None
) -> rr.ComponentColumnList:
    m = translation.shape[0]
    if frames is None:
        return rr.Transform3D.columns(translation=translation, quaternion=quat_xyzw)
    return rr.Transform3D.columns(
        translation=translation,
        quaternion=quat_xyzw,
        parent_frame=_frame_ids(frames[0], m),
        child_frame=_frame_ids(frames[1], m),
    )


def _frame_ids(name: str, m: int) -> pa.Array:
    """``m`` times one transform frame name, as the Arrow array of Rerun's TransformFrameId component (which
    Rerun takes as it is; its conversion of a list of 30,000 strings took 0.1 s, this 0.2 ms: test)."""
    dt = rr.components.TransformFrameIdBatch._ARROW_DATATYPE
    return pa.DictionaryArray.from_arrays(pa.array(np.zeros(m, dtype=np.int32)), pa.array([name])).cast(dt)


def _log_robot(
    rec: _Recording,
    clock: _Clock,
    t: I64,
    robot: RobotScene,
    decimated: bool = False,
    flush: Callable[[], None] | None = None,
) -> None:
    """The 3-D scene; ``flush`` (waiting for the encoder) after each part of a long one bounds its queue."""
    idx = np.arange(t.size) if decimated else decimate(t, robot.rate_hz)
    times = [clock.column(t[idx])]
    m = idx.size
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    long_scene = flush is not None and idx.size > _BLOCK_ROWS // 10
    _log_com(rec, times, np.asarray(robot.com_world, dtype=np.float64)[idx], robot.ground_height_m)
    if robot.has_body:
        _log_body(rec, clock, t[idx], robot, idx)
    if long_scene:
        flush()  # type: ignore[misc]
    for foot in robot.feet:
        sole = f"world/{foot}/sole"
        pos = np.asarray(robot.sole_position_world[foot], dtype=np.float64)[idx]
        rot = np.asarray(robot.sole_rotation_world[foot], dtype=np.float64)[idx]
        ok = _finite_rows(pos, rot)  # no pose, no row: the viewer keeps the last one
        quat_xyzw = Rotation.from_matrix(rot[ok]).as_quat() if ok.any() else np.zeros((0, 4))
        rec.send_columns(
            sole, indexes=[clock.column(t[idx][ok])], columns=_transform_columns(pos[ok], quat_xyzw)
        )
        points = np.asarray(robot.contact_points_sole[foot], dtype=np.float64)
        k = points.shape[0]
        rec.log(f"{sole}/outline", rr.LineStrips3D([_polygon(points)], colors=[[90, 90, 90]]), static=True)
        rec.log(
            f"{sole}/contact_points", rr.Points3D(points, radii=0.006, colors=[[60, 60, 60]]), static=True
        )
        force_sets = (("estimated", robot.point_force_estimated), ("measured", robot.point_force_measured))
        for label, forces in force_sets:
            if foot not in forces:
                continue
            fz = np.nan_to_num(np.asarray(forces[foot], dtype=np.float64)[idx], nan=0.0)
            vectors = np.zeros((m * k, 3))
            vectors[:, 2] = fz.reshape(-1) * robot.force_scale_m_per_n
            path = f"{sole}/force/{label}"
            # The origins never change: static; the vectors are k per frame.
            rec.log(
                path,
                rr.Arrows3D.from_fields(
                    origins=points,
                    colors=[_rgb(_LABEL_COLORS[label])],
                    radii=[0.008 if label == "estimated" else 0.004],
                ),
                static=True,
            )
            rec.send_columns(
                path, indexes=times, columns=rr.Arrows3D.columns(vectors=vectors).partition(np.full(m, k))
            )
        for label, cops in (("estimated", robot.cop_estimated_sole), ("measured", robot.cop_measured_sole)):
            if foot not in cops:
                continue
            cop = np.asarray(cops[foot], dtype=np.float64)[idx]
            xyz = np.zeros((m, 3))
            xyz[:, : cop.shape[1]] = cop
            present = np.all(np.isfinite(xyz), axis=1)  # no CoP without contact: an empty frame
            path = f"{sole}/cop/{label}"
            rec.log(
                path, rr.Points3D.from_fields(colors=[_rgb(_LABEL_COLORS[label])], radii=[0.012]), static=True
            )
            rec.send_columns(
                path,
                indexes=times,
                columns=rr.Points3D.columns(positions=xyz[present]).partition(present.astype(np.int32)),
            )
        if robot.friction_coefficient is not None and foot in robot.friction_active:
            _log_friction_cone(rec, times, robot, foot, idx)
        if long_scene:
            flush()  # type: ignore[misc]


def _log_com(rec: _Recording, times: list[rr.TimeColumn], com: F64, ground_z: float) -> None:
    """The CoM, its vertical projection on the ground and the plumb line between them."""
    ok = _finite_rows(com)
    rows = ok.astype(np.int32)
    ground = com.copy()
    ground[:, 2] = ground_z
    rec.log("world/com", rr.Points3D.from_fields(colors=[[0, 0, 0]], radii=[0.02]), static=True)
    rec.send_columns(
        "world/com", indexes=times, columns=rr.Points3D.columns(positions=com[ok]).partition(rows)
    )
    rec.log("world/com/ground", rr.Points3D.from_fields(colors=[[0, 0, 0]], radii=[0.012]), static=True)
    rec.send_columns(
        "world/com/ground", indexes=times, columns=rr.Points3D.columns(positions=ground[ok]).partition(rows)
    )
    rec.log("world/com/plumb", rr.LineStrips3D.from_fields(colors=[[0, 0, 0]], radii=[0.002]), static=True)
    strips = np.stack((com[ok], ground[ok]), axis=1)  # (frames, 2, 3)
    rec.send_columns(
        "world/com/plumb",
        indexes=times,
        columns=rr.LineStrips3D.columns(
            strips=_strips_array(strips.reshape(-1, 3), np.full(len(strips), 2))
        ).partition(rows),
    )


def _strips_array(points: F64, lengths: NDArray[np.integer]) -> pa.Array:
    """Line strips (their points (N, 3) one strip after the other, ``lengths`` points each) as the Arrow
    array of Rerun's LineStrip3D component, which Rerun takes as it is: its own conversion of a list of
    30,000 small arrays (a 10-minute scene's CoM line) took 0.7 s, this 1 ms (the same array: test)."""
    dt = rr.components.LineStrip3DBatch._ARROW_DATATYPE
    offsets = np.concatenate(([0], np.cumsum(lengths))).astype(np.int32)
    vec = dt.value_type
    flat = pa.FixedSizeListArray.from_arrays(
        pa.array(np.ascontiguousarray(points, dtype=np.float32).reshape(-1), type=vec.value_type), type=vec
    )
    return pa.ListArray.from_arrays(pa.array(offsets), flat, type=dt)


def friction_pyramid(mu: float, apex_sole: F64, height_m: float = _FRICTION_CONE_HEIGHT_M) -> list[F64]:
    """Line strips of the friction pyramid |Fx|, |Fy| <= mu Fz (eq. (10)) with its apex at ``apex_sole``: the
    four edges and the rim, in the sole frame."""
    a = np.asarray(apex_sole, dtype=np.float64)
    rim = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=np.float64) * mu * height_m
    rim3 = a + np.column_stack((rim, np.full(5, height_m)))
    return [np.vstack((a, rim3[i])) for i in range(4)] + [rim3]


def _log_friction_cone(
    rec: _Recording, times: list[rr.TimeColumn], robot: RobotScene, foot: str, idx: NDArray[np.intp]
) -> None:
    """The pyramid at the estimated CoP on the frames where the friction constraint binds (empty elsewhere),
    with the foot's estimated force from the same apex: when it binds the force lies on a face."""
    mu = float(robot.friction_coefficient or 0.0)
    active = np.asarray(robot.friction_active[foot], dtype=bool)[idx]
    cop = np.zeros((idx.size, 3))
    if foot in robot.cop_estimated_sole:
        c = np.asarray(robot.cop_estimated_sole[foot], dtype=np.float64)[idx]
        cop[:, : c.shape[1]] = np.nan_to_num(c, nan=0.0)
    # friction_pyramid's strips at every active frame at once: its points less the apex are the same each time.
    shape = friction_pyramid(mu, np.zeros(3))
    pattern = np.concatenate(shape)  # (points, 3)
    points = (cop[active][:, None, :] + pattern[None, :, :]).reshape(-1, 3)
    lengths = np.tile([len(p) for p in shape], int(active.sum()))
    path = f"world/{foot}/sole/friction_cone"
    rec.log(path, rr.LineStrips3D.from_fields(colors=[[214, 39, 40]], radii=[0.002]), static=True)
    rec.send_columns(
        path,
        indexes=times,
        columns=rr.LineStrips3D.columns(strips=_strips_array(points, lengths)).partition(
            active.astype(np.int32) * len(shape)
        ),
    )
    if foot in robot.force_estimated_sole:
        f = np.asarray(robot.force_estimated_sole[foot], dtype=np.float64)[idx][active]
        force_path = f"{path}/force"
        rec.log(force_path, rr.Arrows3D.from_fields(colors=[[214, 39, 40]], radii=[0.006]), static=True)
        rec.send_columns(
            force_path,
            indexes=times,
            columns=rr.Arrows3D.columns(origins=cop[active], vectors=f * robot.force_scale_m_per_n).partition(
                active.astype(np.int32)
            ),
        )


def _joint_motion(joint: Any, q: F64) -> tuple[F64, F64]:
    """Translation (m, 3) and quaternion xyzw (m, 4) of a URDF joint's child frame in its parent link frame at
    values ``q``: the joint's origin, then the motion about or along its axis (URDF semantics)."""
    r_origin = Rotation.from_euler("xyz", joint.origin_rpy)
    xyz = np.asarray(joint.origin_xyz, dtype=np.float64)
    axis = np.asarray(joint.axis, dtype=np.float64)
    axis = axis / (np.linalg.norm(axis) or 1.0)
    m = q.shape[0]
    if joint.joint_type in ("revolute", "continuous"):
        # origin * rotation(q about axis), as the Hamilton product of their quaternions (vectorised: scipy's
        # Rotation product and conversions are several times slower per frame).
        o = r_origin.as_quat()
        v1, w1 = o[:3], o[3]
        v2 = np.sin(0.5 * q)[:, None] * axis
        w2 = np.cos(0.5 * q)
        quat = np.empty((m, 4))
        quat[:, :3] = w1 * v2 + w2[:, None] * v1 + np.cross(v1, v2)
        quat[:, 3] = w1 * w2 - v2 @ v1
        return np.tile(xyz, (m, 1)), quat
    if joint.joint_type == "prismatic":
        return xyz + q[:, None] * r_origin.apply(axis), np.tile(r_origin.as_quat(), (m, 1))
    return np.tile(xyz, (m, 1)), np.tile(r_origin.as_quat(), (m, 1))  # fixed (and anything immobile)


def _log_body(rec: _Recording, clock: _Clock, t_sel: I64, robot: RobotScene, idx: NDArray[np.intp]) -> None:
    """The robot from its URDF: geometry by Rerun's loader, posed through named transform frames (the root
    link's frame in the world from the floating base; each joint's child in its parent from the encoders)."""
    from rerun.urdf import UrdfTree

    tree = rec.urdf_tree
    if tree is None:  # the first block of the scene: the robot's geometry, once
        with tempfile.TemporaryDirectory(prefix="grf_audit_urdf_") as tmp:
            path = Path(tmp) / "robot.urdf"
            path.write_text(str(robot.urdf_xml), encoding="utf-8")
            try:
                # Meshes the URDF names but the machine lacks are skipped by the loader (with a warning).
                tree = UrdfTree.from_file_path(path, entity_path_prefix=_BODY_ENTITY.split("/")[0])
                rec.send_chunks(tree.stream(include_joint_transforms=False))
            except (RuntimeError, ValueError, OSError) as err:
                raise InputError(None, f"Rerun cannot load the robot's URDF: {err}") from err
        rec.urdf_tree = tree
    root = tree.root_link().name
    base_pos = np.asarray(robot.base_position_world, dtype=np.float64)[idx]
    base_rot = np.asarray(robot.base_rotation_world, dtype=np.float64)[idx]
    ok = _finite_rows(base_pos, base_rot)
    base_quat = Rotation.from_matrix(base_rot[ok]).as_quat() if ok.any() else np.zeros((0, 4))
    rec.send_columns(
        f"{_BODY_ENTITY}/base",
        indexes=[clock.column(t_sel[ok])],
        columns=_transform_columns(base_pos[ok], base_quat, ("tf#/world", root)),
    )
    skeleton: dict[str, list[F64]] = {}
    for joint in tree.joints():
        entity = f"{_BODY_ENTITY}/joints/{rr.escape_entity_path_part(joint.name)}"
        frames = (joint.parent_link, joint.child_link)
        values = robot.joint_positions.get(joint.name)
        skeleton.setdefault(joint.parent_link, []).append(
            np.vstack((np.zeros(3), np.asarray(joint.origin_xyz, dtype=np.float64)))
        )
        if joint.joint_type == "fixed" or values is None:
            # Immobile, or not in the log: at its zero (URDF origin), for the whole trial.
            xyz, quat = _joint_motion(joint, np.zeros(1))
            rec.log(
                entity,
                rr.Transform3D(
                    translation=xyz[0], quaternion=quat[0], parent_frame=frames[0], child_frame=frames[1]
                ),
                static=True,
            )
            continue
        q = np.asarray(values, dtype=np.float64)[idx]
        good = np.isfinite(q)
        xyz, quat = _joint_motion(joint, q[good])
        rec.send_columns(
            entity, indexes=[clock.column(t_sel[good])], columns=_transform_columns(xyz, quat, frames)
        )
    for link, strips in skeleton.items():
        entity = f"{_BODY_ENTITY}/skeleton/{rr.escape_entity_path_part(link)}"
        rec.log(entity, rr.CoordinateFrame(link), static=True)
        rec.log(entity, rr.LineStrips3D(strips, colors=[_rgb(_SKELETON_COLOR)], radii=0.006), static=True)


# ----------------------------------------------------------------------------------------------------------
# Layout


def build_blueprint(series: Sequence[Series], *, robot: RobotScene | None = None) -> rrb.Blueprint:
    """The viewer layout: a tab per series group (e.g. ``forces/left``) with a plot per channel (estimated,
    measured, truth and band overlaid: the channel entity's instances) and one of the group's residuals; gait
    phases and findings as bands below; the 3-D scene, findings log and summary on the right."""
    groups: dict[str, dict[str, list[str]]] = {}
    for s in series:
        parent, _, _channel = s.channel_path.rpartition("/")
        groups.setdefault(parent or s.channel_path, {}).setdefault(s.channel_path, []).append(s.label)
    linked = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)
    legend = rrb.PlotLegend(corner=rrb.components.Corner2D.LeftTop)
    tabs: list[rrb.Container] = []
    for group, channels in groups.items():
        views: list[rrb.View] = []
        for channel, labels in channels.items():
            if any(lab != "residual" for lab in labels):
                views.append(
                    rrb.TimeSeriesView(
                        origin=channel,
                        contents=["+ $origin"],  # the channel's lines, not the entities below it
                        name=" ".join(channel.split("/")[-2:]),  # e.g. "ft_left fz": the tab names the rest
                        axis_x=linked,
                        plot_legend=legend,
                    )
                )
        residuals = sorted({residual_entity(ch) for ch, labels in channels.items() if "residual" in labels})
        for path in residuals:
            views.append(
                rrb.TimeSeriesView(contents=[f"+ /{path}"], name=f"{group} residuals", axis_x=linked)
            )
        tabs.append(rrb.Grid(*views, name=group))
    bands = rrb.StateTimelineView(contents=["+ /gait/**", "+ /findings/**"], name="gait phases and findings")
    left = rrb.Vertical(rrb.Tabs(*tabs) if tabs else rrb.Tabs(), bands, row_shares=[4, 1])
    right_views: list[rrb.View] = []
    if robot is not None:
        contents = ["+ $origin/**"]
        name = _urdf_robot_name(robot.urdf_xml) if robot.urdf_xml is not None else None
        if name is not None:
            contents.append(f"- /world/{rr.escape_entity_path_part(name)}/collision_geometries/**")
        right_views.append(rrb.Spatial3DView(origin="world", contents=contents, name="robot"))
    right_views.append(rrb.TextLogView(origin="findings/log", name="findings"))
    right_views.append(rrb.TextDocumentView(origin="summary", name="summary"))
    return rrb.Blueprint(
        rrb.Horizontal(
            left, rrb.Vertical(*right_views, row_shares=[3, 1, 1][-len(right_views) :]), column_shares=[3, 2]
        ),
        # Room for the views: the blueprint and selection panels start folded, the time panel open.
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="expanded"),
        auto_views=False,
    )


def _urdf_robot_name(urdf_xml: str) -> str | None:
    try:
        return ET.fromstring(urdf_xml).get("name")
    except ET.ParseError:
        return None
