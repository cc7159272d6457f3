"""The audit's Rerun recording, written while the trial is still being estimated.

The recording is owned by a writer, ``grf_audit.parallel.Worker``'s job: a process of its own, started when
the audit starts (or the audit's process, between windows, where a process may not have children or with
``GRF_AUDIT_PARALLEL=0``; the recording is the same). The audit hands it what it needs in this order:

    open        the plots' layout (sensor channels, feet, the first window's 3-D scene), the column store
    window      after each window: that window's frames of the per-foot plots (``feet/...``) and its 3-D scene
    end         once the whole trial is estimated: the sensor channels' plots (``sensors/...``; their estimate
                band needs the whole trial's residual spread), the gait phases
    conclude    the findings and the summary; the writer finishes the recording

so that the estimation and then the verdict (in the audit's process) overlap the Rerun encoder (in the
writer's). The two share files only: the column store (``grf_audit.io.store``: every value is read from disk by
block of rows, so neither process holds a whole-trial plot) and one scene file per window.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from grf_audit.io.store import ChannelMeta, Column, ColumnStore, LazyArray
from grf_audit.parallel import Worker, helper_wanted
from grf_audit.robot.config import RobotConfig

if TYPE_CHECKING:
    from grf_audit.viz.data import RerunTarget, RobotScene, Series
    from grf_audit.viz.rerun import RecordingWriter

# Half-width of an estimate's band: this many robust standard deviations of the residual (about 95 %).
BAND_SIGMAS = 2.0
BAND_MIN_FRAMES = 20


# ----------------------------------------------------------------------------------------------------------
# Band of an estimate


def residual_band_widths(residual: np.ndarray, swing: np.ndarray, stance: np.ndarray) -> tuple[float, float]:
    """Band half-widths in swing and in single-support stance: 2 robust std (1.4826 MAD about the median, so
    a fault's offset does not widen it) of the residual over those frames; NaN with too few frames."""
    out = []
    for mask in (swing, stance):
        sel = np.asarray(mask, dtype=bool) & np.isfinite(residual)
        width = np.nan
        if sel.sum() >= BAND_MIN_FRAMES:
            r = residual[sel]  # a copy, worked on in place: a median's value does not depend on the order
            med = np.median(r, overwrite_input=True)
            np.abs(np.subtract(r, med, out=r), out=r)
            width = BAND_SIGMAS * 1.4826 * float(np.median(r, overwrite_input=True))
        out.append(width)
    return out[0], out[1]


def band_per_frame(widths: tuple[float, float], swing: np.ndarray, stance: np.ndarray) -> np.ndarray:
    """The band half-width at each frame: the swing width where the foot swings, the stance width in
    single-support stance, NaN where the channel is not observable (double support, transitions)."""
    band = np.full(swing.shape, np.nan)
    band[swing] = widths[0]
    band[stance] = widths[1]
    return band


# ----------------------------------------------------------------------------------------------------------
# Where each plotted line's values come from, by block of frames


class _Truth:
    """The simulator's ground-truth sidecar (``<log>.truth.parquet``), its columns on the audit's frames.

    The columns the plots use are copied once, a record batch at a time, to raw files (the sidecar holds tens
    of columns: in memory they would be a whole-trial table), and then interpolated block by block:
    ``np.interp`` over the sidecar samples that bracket a block gives the values an interpolation over the
    whole column gives. An unreadable sidecar gives no truth lines, not a failed recording."""

    _BATCH_ROWS = 65_536

    def __init__(self, path: Path | None, frame_t_ns: np.ndarray, scratch: Path) -> None:
        self.path, self.frame_t_ns, self.scratch = path, frame_t_ns, scratch
        self.columns: set[str] = set()
        self._files: dict[str, Column] = {}
        if path is not None:
            try:
                self.columns = (
                    set(pq.read_schema(path).names) if "t_ns" in pq.read_schema(path).names else set()
                )
            except (OSError, ValueError, pa.ArrowException):
                self.columns = set()

    def copy(self, names: Sequence[str]) -> None:
        """Copy these columns (and the sidecar's times) to raw files."""
        names = [c for c in dict.fromkeys(names) if c in self.columns and c != "t_ns"]
        if self.path is None or not names:
            return
        files = {c: Column(self.scratch / f"truth{i}.bin", np.dtype(np.float64)) for i, c in enumerate(names)}
        files["t_ns"] = Column(self.scratch / "truth_t.bin", np.dtype(np.int64))
        try:
            for batch in pq.ParquetFile(self.path).iter_batches(self._BATCH_ROWS, columns=list(files)):
                for c, col in files.items():
                    col.write(batch.column(c).to_numpy(zero_copy_only=False).astype(col.dtype))
            for col in files.values():
                col.flush()
        except (OSError, ValueError, pa.ArrowException):
            self.columns = set()
            return
        self._files = files

    def read(self, name: str, a: int, b: int) -> np.ndarray:
        x = self.frame_t_ns[a:b]
        col, t = self._files.get(name), self._files.get("t_ns")
        if col is None or t is None or x.size == 0 or t.rows == 0:
            return np.full(x.shape, np.nan)
        xp = t.memmap()  # searched, not read: a few pages
        j0 = max(int(np.searchsorted(xp, x[0], side="right")) - 1, 0)
        j1 = min(int(np.searchsorted(xp, x[-1], side="left")) + 1, xp.size)
        del xp
        return np.interp(x, t.read(j0, j1), col.read(j0, j1))


class _TruthLine(LazyArray):
    """One truth column as a plotted line's values."""

    def __init__(self, truth: _Truth, column: str, n: int) -> None:
        super().__init__(
            lambda: truth.read(column, 0, n), (n,), np.float64, lambda a, b: truth.read(column, a, b)
        )
        self.column = column


@dataclass
class _Bands:
    """Per channel the band's two half-widths and per foot its swing / stance masks, known at ``end``."""

    widths: dict[tuple[str, str], tuple[float, float]]  # (sensor, channel) ->
    masks: dict[str, tuple[np.ndarray, np.ndarray]]


def audit_series(
    config: RobotConfig,
    meta: Sequence[ChannelMeta],
    measured_ft: Mapping[str, tuple[int, ...]],
    store: ColumnStore,
    truth: _Truth,
    bands: _Bands,
) -> list[Series]:
    """The recording's plots: per sensor channel measured, estimated with its band (and the truth of a
    pressure point) as the lines of ``sensors/<sensor>/<channel>``, the sensor's residuals as the lines of
    ``sensors/<sensor>/residual``; per foot the sole-frame wrench and point forces against the F/T and
    pressure sensors and the simulator's truth (``feet/<foot>/<channel>``). ``measured_ft``: each F/T sensor
    read, with the sole-wrench columns its measured channels form (``Results.measured_ft``)."""
    from grf_audit.estimate.estimator import WRENCH_COLUMNS
    from grf_audit.viz.data import Series

    n = int(truth.frame_t_ns.shape[0])
    series: list[Series] = []

    def truth_series(entity: str, column: str, unit: str) -> None:
        if column in truth.columns:

            def read(a: int, b: int) -> np.ndarray:
                return truth.read(column, a, b)

            series.append(
                Series(entity, "truth", LazyArray(lambda: read(0, n), (n,), np.float64, read), unit)
            )

    def banded(m: ChannelMeta, sign: float) -> LazyArray:
        expected = store.lazy(m.key, 1, m.index)

        def read(a: int, b: int) -> np.ndarray:
            swing, stance = bands.masks[m.foot]
            return expected.read(a, b) + sign * band_per_frame(
                bands.widths[(m.sensor, m.channel)], swing[a:b], stance[a:b]
            )

        return LazyArray(lambda: read(0, n), (n,), np.float64, read)

    pressure_foot = {p.name: p.foot for p in config.pressure_sensors}
    for m in meta:
        entity = f"sensors/{m.sensor}/{m.channel}"
        series.append(Series(entity, "measured", store.lazy(m.key, 0, m.index), m.unit))
        series.append(Series(entity, "estimated", store.lazy(m.key, 1, m.index), m.unit))
        series.append(Series(entity, "estimated_lo", banded(m, -1.0), m.unit))
        series.append(Series(entity, "estimated_hi", banded(m, 1.0), m.unit))
        if m.kind == "pressure":  # a pressure channel reads the point's normal force itself
            truth_series(entity, f"{pressure_foot[m.sensor]}.{m.channel}.fz", m.unit)
        series.append(Series(entity, "residual", store.lazy(m.key, 2, m.index), m.unit))

    for foot in config.feet:
        ft_here = [s.name for s in config.ft_sensors if s.foot == foot and s.name in measured_ft]
        for j, name in enumerate(WRENCH_COLUMNS):
            entity, unit = f"feet/{foot}/{name}", ("N" if j < 3 else "N*m")
            # The band is on the sensor tabs; here it would add 24 lines to 168 (+14 % to the file).
            series.append(Series(entity, "estimated", store.lazy(f"feet/{foot}/wrench", j), unit))
            for s in ft_here:
                if j in measured_ft[s]:  # a force-only sensor forms only some sole components
                    series.append(Series(entity, f"measured_{s}", store.lazy(f"ft/{s}", j), unit))
            truth_series(entity, f"{foot}.{name}", unit)
        for i, point in enumerate(config.feet[foot].point_names):
            entity = f"feet/{foot}/{point}"
            series.append(Series(entity, "estimated", store.lazy(f"feet/{foot}/points", i), "N"))
            for m in meta:
                if m.kind == "pressure" and m.foot == foot and m.channel == point:
                    series.append(Series(entity, f"measured_{m.sensor}", store.lazy(m.key, 0, m.index), "N"))
            truth_series(entity, f"{foot}.{point}.fz", "N")
    truth.copy([s.values.column for s in series if isinstance(s.values, _TruthLine)])
    return series


# ----------------------------------------------------------------------------------------------------------
# The writer


class _Job:
    """The writer's side: handles the messages in order (in the writer process, or in the audit's)."""

    def __init__(self, target: RerunTarget, stem: str, start_ns: int, truth_path: Path | None, scratch: Path):
        self.target, self.stem, self.start_ns = target, stem, start_ns
        self.truth_path, self.scratch = truth_path, scratch
        self.writer: RecordingWriter | None = None
        self.store: ColumnStore | None = None
        self.meta: Sequence[ChannelMeta] = ()
        self.bands = _Bands({}, {})
        self.feet_paths: list[str] = []
        self.sensor_paths: list[str] = []
        self.sent = 0  # frames of the per-foot plots sent so far

    def handle(self, kind: str, *args: Any) -> None:
        getattr(self, f"_{kind}")(*args)

    def _start(self) -> None:
        # Rerun is imported now, while the audit estimates its first window.
        from grf_audit.viz import rerun  # noqa: F401

    def _open(
        self,
        config: RobotConfig,
        frame_t_ns: np.ndarray,
        store: ColumnStore,
        meta: Sequence[ChannelMeta],
        measured_ft: Mapping[str, tuple[int, ...]],
        first_scene: Path | None,
    ) -> None:
        from grf_audit.viz.rerun import RecordingWriter

        self.scratch.mkdir(parents=True, exist_ok=True)
        self.store, self.meta = store, meta
        truth = _Truth(self.truth_path, frame_t_ns, self.scratch)
        series = audit_series(config, meta, measured_ft, store, truth, self.bands)
        scene = _load_scene(first_scene)[0] if first_scene is not None else None
        self.writer = RecordingWriter(
            self.target,
            recording_name=self.stem,
            t_ns=frame_t_ns,
            series=series,
            start_ns=self.start_ns,
            robot=scene,
        )
        self.writer.__enter__()
        # The sensor channels' plots wait for the whole trial: the band of their estimate (instances of the
        # same entity: one time column) needs the whole trial's residual spread. (A band entity of its own,
        # sent apart, made the file 25 % larger: a time and a row-id column more per channel.)
        self.feet_paths = [p for p in self.writer.lines if p.startswith("feet/")]
        self.sensor_paths = [p for p in self.writer.lines if not p.startswith("feet/")]

    def _window(self, b: int, scene_file: Path | None) -> None:
        w = self._writer()
        end = w.series_end(b)
        if end > self.sent:
            w.send_series(self.sent, end, self.feet_paths)
            self.sent = end
        if scene_file is not None:
            scene, t_scene = _load_scene(scene_file)
            scene_file.unlink(missing_ok=True)
            w.send_robot(scene, t_scene)

    def _end(self, masks: dict[str, tuple[np.ndarray, np.ndarray]], phases: np.ndarray) -> None:
        w, store = self._writer(), self.store
        assert store is not None
        n = w.t.size
        if self.sent < n:
            w.send_series(self.sent, n, self.feet_paths)
            self.sent = n
        self.bands.masks.update(masks)
        for m in self.meta:
            swing, stance = masks[m.foot]
            residual = np.asarray(store.lazy(m.key, 2, m.index))
            self.bands.widths[(m.sensor, m.channel)] = residual_band_widths(residual, swing, stance)
        w.send_series(0, n, self.sensor_paths)
        w.send_phases(phases)

    def _conclude(self, findings: list[dict[str, Any]], summary_markdown: str) -> None:
        w = self._writer()
        w.send_conclusion(findings, summary_markdown)
        self.writer = None
        w.__exit__(None, None, None)  # finishes the recording (a file is renamed into place)

    def _writer(self) -> RecordingWriter:
        if self.writer is None:
            raise RuntimeError("the recording was not opened")
        return self.writer

    def abort(self, err: BaseException) -> None:
        """Closes the sink after an error, removing a partial file (its own error, if any, is not the
        one to report)."""
        if self.writer is not None:
            w, self.writer = self.writer, None
            try:
                w.__exit__(type(err), err, err.__traceback__)
            except BaseException:  # noqa: BLE001, S110
                pass


def save_scene(path: Path, scene: RobotScene, t_ns: np.ndarray) -> Path:
    with open(path, "wb") as fh:
        pickle.dump((scene, t_ns), fh, protocol=pickle.HIGHEST_PROTOCOL)
    return path


def _load_scene(path: Path) -> tuple[RobotScene, np.ndarray]:
    with open(path, "rb") as fh:
        scene, t = pickle.load(fh)
    return scene, t


def recording_worker(
    target: RerunTarget, stem: str, start_ns: int, truth_path: Path | None, scratch: Path, span_s: float
) -> Worker:
    """The writer of ``target``: in a helper process of its own for a file of a long enough trial
    (``parallel.helper_wanted``); fed from the audit's process otherwise, and for a viewer (spawned, or at a
    URL), which is watched, not waited for."""
    job = _Job(target, stem, start_ns, truth_path, scratch)
    return Worker(job, scratch, spawn=target.save_path is not None and helper_wanted(span_s))
