"""The audit, end to end: read -> align -> kinematics -> estimate -> compare -> detect -> report / Rerun.

I/O happens here and in the readers and writers only; every stage in between is a pure function of arrays.
Outputs are written into a temporary folder beside ``out_dir`` and moved in place at the end, so that an error
never leaves half-written files behind.
"""

from __future__ import annotations

import functools
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from grf_audit.errors import InputError
from grf_audit.estimate.estimator import Estimates, estimate_columns
from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.io.estimates_mcap import write_estimates_mcap
from grf_audit.io.reader import spill_log
from grf_audit.io.spill import SpilledLog
from grf_audit.io.store import ColumnStore, LazyMapping, ParquetSink, release_memory
from grf_audit.parallel import Forked, parallel_allowed
from grf_audit.progress import Progress
from grf_audit.report.build import build_report, report_json, summary_text
from grf_audit.report.html import render_html
from grf_audit.robot.config import RobotConfig, config_from_metadata, load_config_file
from grf_audit.robot.model import RobotModel
from grf_audit.stream import (
    DEFAULT_WINDOW_S,
    WindowPlan,
    estimate_windows,
    slice_frames,
    trial_timeline,
)
from grf_audit.types import TrialLog
from grf_audit.verdict.calibration import (
    ChannelCalibration,
    MassConsistency,
    calibrate_channel,
    mass_consistency,
)
from grf_audit.verdict.consolidate import channel_findings, detect_all
from grf_audit.verdict.crosscheck import add_cross_check, cross_check, drop_estimate_errors
from grf_audit.verdict.findings import DetectionContext, Finding
from grf_audit.verdict.residuals import (
    ChannelResidual,
    _masks,
    claimed_accuracy,
    ft_residuals,
    pressure_residuals,
)
from grf_audit.viz.writer import RecordingProcess, save_scene

_T = TypeVar("_T")

START_UP_S = 0.3  # the first frames carry the smoothers' start-up; not used for model checks
SCENE_RATE_HZ = 50.0  # frames per second of the 3-D scene (viz.RobotScene.rate_hz)


@dataclass(frozen=True)
class AuditResult:
    report: dict[str, Any]
    summary: str
    out_dir: Path
    files: tuple[Path, ...]

    @property
    def exit_code(self) -> int:
        """0: no sensor faulty; 1: at least one faulty (2 is for errors, raised as GrfAuditError)."""
        return 1 if self.report["verdict"]["faulty"] else 0


def open_trial(
    log_path: str | Path,
    robot_config: str | Path | None,
    urdf: str | Path | None,
    scratch: Path,
) -> tuple[SpilledLog, RobotConfig]:
    """Read a log into ``scratch`` (``grf_audit.io.spill``) and find its robot configuration (the given
    file, else the one the log carries). ``urdf`` overrides the configuration's URDF path."""
    if urdf is not None and robot_config is None:
        raise InputError(urdf, "--urdf needs --robot CONFIG (the configuration it belongs to)")
    config = load_config_file(robot_config, urdf=urdf) if robot_config is not None else None
    spilled = spill_log(log_path, scratch, config)
    if config is None:
        config = config_from_metadata(spilled.metadata, str(log_path))
    if config is None:
        raise InputError(log_path, "the log carries no robot configuration: pass one with --robot CONFIG")
    kinds = {s.kind for s in spilled.streams.values()}
    missing = []
    if "imu" not in kinds:
        missing.append(f"IMU ({config.imu.topic}, sensor_msgs/msg/Imu)")
    if "joints" not in kinds:
        missing.append(f"joint states ({config.joint_topic}, sensor_msgs/msg/JointState)")
    if not kinds & {"wrench", "pressure"}:
        missing.append("any F/T (geometry_msgs/msg/WrenchStamped) or pressure sensor to audit")
    if missing:
        raise InputError(log_path, "missing signals: " + "; ".join(missing))
    return spilled, config


def load_trial(
    log_path: str | Path, robot_config: str | Path | None, urdf: str | Path | None = None
) -> tuple[TrialLog, RobotConfig]:
    """Read a whole log into memory and find its robot configuration (see ``open_trial``)."""
    with tempfile.TemporaryDirectory(prefix="grf_audit-read-") as scratch:
        spilled, config = open_trial(log_path, robot_config, urdf, Path(scratch))
        return spilled.window(), config


def run_audit(
    log_path: str | Path,
    out_dir: str | Path,
    robot_config: str | Path | None = None,
    model: str = "centroidal",
    rerun: Any | None = None,
    urdf: str | Path | None = None,
    rerun_rate_hz: float | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    show_progress: bool | None = None,
) -> AuditResult:
    """Audit one log. ``rerun`` is a ``grf_audit.viz.rerun.RerunTarget``; None writes ``out_dir/<log stem>.rrd``.

    The trial is estimated ``window_s`` seconds at a time (``grf_audit.stream``: every frame as one
    whole-trial run gives it, so the report does not depend on ``window_s``); what the detectors and the
    recording need of every frame waits on disk (``grf_audit.io.store``), so memory does not grow with the
    trial's length. The recording is written meanwhile by a process of its own (``grf_audit.viz.writer``).
    ``show_progress``: a bar with rate and time left (None: when stdout is a terminal)."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    scratch = Path(tempfile.mkdtemp(prefix="grf_audit-"))
    created = False
    done = False
    staging: Path | None = None
    writer: RecordingProcess | None = None
    acc: _Accumulator | None = None
    try:
        spilled, config = open_trial(log_path, robot_config, urdf, scratch / "log")
        created = not out_dir.exists()
        out_dir.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".grf_audit-", dir=out_dir))
        stem = log_path.name.split(".")[0] if log_path.is_file() else log_path.name
        from grf_audit.viz.data import (
            RerunTarget,  # Rerun itself: only in the process that writes the recording
        )

        target = rerun or RerunTarget(save_path=staging / f"{stem}.rrd", series_rate_hz=rerun_rate_hz)
        release_memory()
        # A file's writer is forked now, while this process is small (its resident size starts from this one's).
        writer = RecordingProcess(target, stem, spilled.start_ns, _truth_beside(log_path), scratch / "writer")
        clock = trial_timeline(spilled)
        frame_t_ns = np.zeros(0, dtype=np.int64) if clock is None else clock.frame_t_ns
        robot = RobotModel.from_config(config)  # the one model of this audit, passed to who needs it
        acc = _Accumulator(robot, ColumnStore(scratch / "record"), scratch / "estimates.parquet", frame_t_ns)
        span_s = (spilled.end_ns - spilled.start_ns) * 1e-9
        with Progress(enabled=show_progress) as bars:
            task = bars.add_task(f"audit {log_path.name}", total=span_s, unit="s")
            for i, (plan, est, wlog) in enumerate(
                estimate_windows(spilled, robot, model, window_s=window_s, clock=clock)
            ):
                scene, scene_t = acc.add(plan, est, wlog)
                acc.store.flush()  # the writer reads the window's rows from disk
                scene_file = save_scene(scratch / f"scene{i}.pkl", scene, scene_t) if scene_t.size else None
                if i == 0:
                    assert clock is not None
                    writer.send(
                        "open",
                        config,
                        clock.frame_t_ns,
                        acc.store.reader(clock.frame_t_ns.size),
                        acc.channels,
                        acc.measured_ft,
                        scene_file,
                    )
                writer.send("window", plan.keep[1], scene_file)
                done_ns = int(est.t_ns[plan.keep[1] - plan.first - 1]) - spilled.start_ns
                task.update(completed=done_ns * 1e-9)
                # No malloc_trim here: the next window reuses these pages (trimming them cost ~800k page faults
                # per 10-minute trial, 2 s of kernel time; the peak is one window's either way).
                del est, wlog, scene
            # The clock's regularised times were the estimation's (8 B a frame); its timeline stays in acc.
            del clock
            log = spilled.summary()
            deleting = spilled.close_in_background()  # while the verdict runs
            est_view, channels = acc.finish()
            writer.send("end", channels.masks, est_view.phase)
            # The verdict here while the writer sends the bands: a bar of its own (no rate to show).
            verdict_task = bars.add_task("verdict and report", total=None)
            result = _conclude(log_path, log, config, model, est_view, channels)
            verdict_task.update(total=1, completed=1)
        findings_json = [
            {
                "sensor": f.sensor,
                "channel": f.channel,
                "type": f.type,
                "start_s": f.start_s,
                "end_s": f.end_s,
                "magnitude": f.magnitude,
                "text": f.text,
            }
            for f in result.findings
        ]
        writer.send("conclude", findings_json, "```\n" + result.summary + "\n```")
        (staging / "report.json").write_text(report_json(result.report), encoding="utf-8")
        (staging / "report.html").write_text(render_html(result.report, iter(channels)), encoding="utf-8")
        # The scratch directory may be on another file system (a tmpfs /tmp): move, not rename.
        shutil.move(acc.parquet_path, staging / "estimates.parquet")
        write_estimates_mcap(staging / "estimates.parquet", staging / "estimates.mcap", result.report)
        writer.wait()
        deleting.join()
        files = []
        for f in sorted(staging.iterdir()):
            dest = out_dir / f.name
            f.replace(dest)
            files.append(dest)
        done = True
        return AuditResult(result.report, result.summary, out_dir, tuple(files))
    finally:
        if acc is not None:
            acc.parquet.close_quietly()
        if writer is not None:
            writer.close()
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if not done and created:  # an error: leave no trace, not even the directory made for the outputs
            shutil.rmtree(out_dir, ignore_errors=True)
        shutil.rmtree(scratch, ignore_errors=True)


@dataclass(frozen=True)
class _Conclusion:
    findings: list[Finding]
    report: dict[str, Any]
    summary: str


def _conclude(
    log_path: Path,
    log: TrialLog,
    config: RobotConfig,
    model: str,
    est: EstimatesView,
    channels: StoredChannels,
) -> _Conclusion:
    """The verdict over the whole trial (from the stored per-frame results) and the report."""
    mass = float(est.total_mass_kg)
    present = set(est.measured_ft_wrench_sole) | set(est.measured_pressure)
    findings, calibration, mass_check, accuracy = _verdict(log, config, model, est, channels)
    report = build_report(
        log,
        config,
        mass,
        model,
        est.phase,
        int(np.sum(est.qp_failed)),
        findings,
        present,
        calibration=calibration,
        mass_check=mass_check,
        accuracy=accuracy,
    )
    return _Conclusion(findings, report, summary_text(report))


def _verdict(
    log: TrialLog, config: RobotConfig, model: str, est: EstimatesView, channels: StoredChannels
) -> tuple[list[Finding], list[ChannelCalibration], MassConsistency | None, list[dict[str, Any]]]:
    """Findings (detectors, estimate errors dropped, cross-checks), calibration, mass consistency, and the
    accuracy the estimate claims per channel (``compare.claimed_accuracy``)."""
    ctx = DetectionContext(start_ns=log.start_ns, end_ns=log.end_ns, model=model)
    # Each stage reads what it needs of the whole trial one column at a time and drops it; the heap's freed
    # pages go back between stages, so that one stage's high-water mark is not the next one's floor.
    found = _each_channel(len(channels), lambda i: channel_findings(channels[i], ctx))
    findings = detect_all(channels, ctx, dict(enumerate(found)))
    release_memory()
    findings = drop_estimate_errors(findings, est, config, ctx)
    release_memory()
    findings = add_cross_check(findings, cross_check(est, config, ctx, findings))
    release_memory()
    calibration, mass_check = _calibration(log, config, est, channels, findings)
    release_memory()
    spans: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for f in findings:
        a = log.start_ns + int(round(f.start_s * 1e9))
        b = log.end_ns if f.end_s is None else log.start_ns + int(round(f.end_s * 1e9))
        for ch in (f.channel,) if f.channel != "all" else ():
            spans.setdefault((f.sensor, ch), []).append((a, b))
        if f.channel == "all":
            spans.setdefault((f.sensor, "*"), []).append((a, b))

    def accuracy_of(i: int) -> dict[str, Any]:
        m = _about(channels, i)
        flagged = spans.get((m.sensor, m.channel), []) + spans.get((m.sensor, "*"), [])
        return claimed_accuracy(channels[i], model, flagged)

    return findings, calibration, mass_check, _each_channel(len(channels), accuracy_of)


def _about(channels: Any, i: int) -> Any:
    """Channel ``i``'s sensor, channel and kind: a stored channel's without reading its arrays, a channel in
    memory itself."""
    return channels.meta[i] if isinstance(channels, StoredChannels) else channels[i]


def _each_channel(n: int, fn: Callable[[int], _T]) -> list[_T]:
    """``[fn(i) for i in range(n)]``, each channel read by ``fn`` from the store: the odd ones in a forked
    child, the even ones here, when a child may be forked (the channels are independent at each stage that
    uses this, so the results are the same, in the same order)."""
    if n < 2 or not parallel_allowed():
        return [fn(i) for i in range(n)]
    child = Forked(lambda: [fn(i) for i in range(1, n, 2)], lambda err: None, RuntimeError)
    try:
        even = [fn(i) for i in range(0, n, 2)]
        odd = child.result()
    finally:
        child.close()
    out: list[_T] = []
    for k, value in enumerate(even):
        out.append(value)
        if k < len(odd):
            out.append(odd[k])
    return out


class _Accumulator:
    """Collects each window's kept frames: small per-frame arrays in memory, the rest in the column store,
    the estimates table in a Parquet file, the 3-D scene at its own rate."""

    def __init__(
        self, robot: RobotModel, store: ColumnStore, parquet_path: Path, frame_t_ns: np.ndarray
    ) -> None:
        self.robot, self.config = robot, robot.config
        self.frame_t_ns = frame_t_ns  # the trial's timeline: the kept frames' stamps, window after window
        self.n_frames = frame_t_ns.size
        self.store = store
        self.parquet_path = parquet_path
        self.parquet = ParquetSink(parquet_path)
        self.small: dict[str, np.ndarray] = {}
        self.channels: list[_ChannelMeta] = []
        self.mass = float("nan")
        self.model = ""
        self.measured_ft: tuple[str, ...] = ()
        self._t0_ns = 0

    def _small(self, name: str, a: int, values: np.ndarray) -> None:
        """Frames [a, a + len(values)) of a per-frame array kept in memory. Each is allocated once for the whole
        trial: pieces appended per window would sit between the windows' freed working memory, which then
        could not be reused and stayed resident (peak RSS +50 MiB at 30 minutes)."""
        values = np.asarray(values)
        whole = self.small.get(name)
        if whole is None:
            whole = self.small[name] = np.zeros(self.n_frames, dtype=values.dtype)
        whole[a : a + values.shape[0]] = values

    def add(self, plan: WindowPlan, est: Estimates, wlog: TrialLog) -> tuple[Any, np.ndarray]:
        """Keeps the window's frames; returns its 3-D scene and the scene's times."""
        k0, k1 = plan.keep[0] - plan.first, plan.keep[1] - plan.first
        a = plan.keep[0]
        config, store = self.config, self.store
        self.mass, self.model = float(est.total_mass_kg), est.model
        self.measured_ft = tuple(est.measured_ft_wrench_sole)
        # Channels on the whole window (their transition guards look past the kept span), then kept.
        chans = ft_residuals(est, self.robot, self.mass) + pressure_residuals(est, config, self.mass)
        first = not self.channels and not self.small
        for ch in chans:
            key = f"ch/{ch.sensor}/{ch.channel}"
            if first:
                foot = _foot_of(config, ch.sensor)
                self.channels.append(
                    _ChannelMeta(key, ch.sensor, ch.kind, ch.channel, ch.unit, ch.load_scale, foot)
                )
            for part in ("measured", "expected", "residual"):
                store.append(f"{key}/{part}", getattr(ch, part)[k0:k1])
        kept = slice_frames(est, k0, k1, est.n)
        if not np.array_equal(kept.t_ns, self.frame_t_ns[a : a + kept.t_ns.size]):
            raise RuntimeError(
                f"window of frames [{a}, {a + kept.t_ns.size}) is not the trial's timeline there"
            )
        self._small("phase", a, kept.phase)
        self._small("qp_failed", a, kept.qp_failed)
        for foot, fe in kept.feet.items():
            self._small(f"contact/{foot}", a, fe.contact)
            store.append(f"feet/{foot}/wrench", fe.wrench_sole)
            store.append(f"feet/{foot}/points", fe.point_normal_force)
        for foot in config.feet:
            swing, stance = _masks(est, foot)
            self._small(f"swing/{foot}", a, swing[k0:k1])
            self._small(f"stance/{foot}", a, stance[k0:k1])
        for s, w in kept.measured_ft_wrench_sole.items():
            store.append(f"ft/{s}/sole", w)
        store.append("total_force_world", kept.total_force_world)
        self.parquet.write(estimate_columns(kept, config))
        # The 3-D scene at its rate, on the whole trial's tick grid (as ``viz.decimate`` picks frames: the
        # first frame at or after each tick), so that it does not depend on the windows.
        if plan.keep[0] == 0:
            self._t0_ns = int(est.t_ns[0])
        step = max(1, round(1e9 / SCENE_RATE_HZ))
        ticks_passed = (est.t_ns - self._t0_ns) // step
        j = np.arange(max(k0, 1), k1)
        rows = j[ticks_passed[j] > ticks_passed[j - 1]]
        if plan.keep[0] == 0:
            rows = np.concatenate([[0], rows]).astype(np.intp)
        # Only the scene's frames (kinematics, wrenches and sensors picked first: 1/20 of the work).
        return _robot_scene(wlog, config, est, rows), est.t_ns[rows]

    def finish(self) -> tuple[EstimatesView, StoredChannels]:
        self.parquet.close()
        small = {"t_ns": self.frame_t_ns, **self.small}  # the timeline itself, not a copy of it
        masks = {f: (small[f"swing/{f}"], small[f"stance/{f}"]) for f in self.config.feet}
        channels = StoredChannels(self.store, self.channels, small["t_ns"], masks)
        view = EstimatesView(
            self.config, self.store, small, self.mass, self.model, self.measured_ft, channels
        )
        return view, channels


def _foot_of(config: RobotConfig, sensor: str) -> str:
    for s in config.ft_sensors:
        if s.name == sensor:
            return s.foot
    for p in config.pressure_sensors:
        if p.name == sensor:
            return p.foot
    raise KeyError(sensor)


@dataclass(frozen=True)
class _ChannelMeta:
    key: str
    sensor: str
    kind: str
    channel: str
    unit: str
    load_scale: float
    foot: str


class StoredChannels:
    """The trial's channel residuals, each read from the column store when it is reached (a sequence of
    ``ChannelResidual``): the detectors, the calibration and the report visit them one at a time."""

    def __init__(
        self,
        store: ColumnStore,
        meta: list[_ChannelMeta],
        t_ns: np.ndarray,
        masks: dict[str, tuple[np.ndarray, np.ndarray]],
    ) -> None:
        self.store, self.meta, self.t_ns, self.masks = store, meta, t_ns, masks

    def __len__(self) -> int:
        return len(self.meta)

    def __iter__(self) -> Iterator[ChannelResidual]:
        for m in self.meta:  # one channel at a time: the next reuses the previous one's freed pages
            yield self._load(m)

    def __getitem__(self, i: int) -> ChannelResidual:
        return self._load(self.meta[i])

    def select(self, keys: set[tuple[str, str]]) -> Iterator[ChannelResidual]:
        for m in self.meta:
            if (m.sensor, m.channel) in keys:
                yield self._load(m)

    def _load(self, m: _ChannelMeta) -> ChannelResidual:
        swing, stance = self.masks[m.foot]
        return ChannelResidual(
            sensor=m.sensor,
            kind=m.kind,
            channel=m.channel,
            unit=m.unit,
            t_ns=self.t_ns,
            measured=self.store.load(f"{m.key}/measured"),
            expected=self.store.load(f"{m.key}/expected"),
            residual=self.store.load(f"{m.key}/residual"),
            swing=swing,
            stance=stance,
            load_scale=m.load_scale,
        )


@dataclass
class _FootView:
    name: str
    contact: np.ndarray
    _store: ColumnStore

    @property
    def wrench_sole(self) -> np.ndarray:
        return self._store.load(f"feet/{self.name}/wrench")

    @property
    def point_normal_force(self) -> np.ndarray:
        return self._store.load(f"feet/{self.name}/points")

    def wrench_column(self, j: int, a: int = 0, b: int | None = None) -> np.ndarray:
        """Rows [a, b) (b None: to the end) of column j of ``wrench_sole`` alone
        (``compare.sole_wrench_column``)."""
        name = f"feet/{self.name}/wrench"
        if a == 0 and b is None:
            return self._store.load(name, j)
        return self._store.read(name, a, self.contact.shape[0] if b is None else b, j)


class EstimatesView:
    """The parts of ``Estimates`` that detection, cross-checks and calibration read, over the whole trial:
    small arrays in memory, large ones read from the column store on each access."""

    def __init__(
        self,
        config: RobotConfig,
        store: ColumnStore,
        small: dict[str, np.ndarray],
        mass: float,
        model: str,
        measured_ft: tuple[str, ...],
        channels: StoredChannels,
    ) -> None:
        self.t_ns = small["t_ns"]
        self.phase = small["phase"]
        self.qp_failed = small["qp_failed"]
        self.total_mass_kg = mass
        self.model = model
        self.store = store
        self.feet = {f: _FootView(f, small[f"contact/{f}"], store) for f in config.feet}
        self.measured_ft_wrench_sole = LazyMapping(
            {s: functools.partial(store.load, f"ft/{s}/sole") for s in measured_ft}
        )
        self.measured_ft_foot = {s.name: s.foot for s in config.ft_sensors}
        by_sensor: dict[str, list[str]] = {}
        for m in channels.meta:
            if m.kind == "pressure":
                by_sensor.setdefault(m.sensor, []).append(f"{m.key}/measured")
        self.measured_pressure = LazyMapping(
            {s: functools.partial(_stack, store, keys) for s, keys in by_sensor.items()}
        )
        self.measured_pressure_foot = {p.name: p.foot for p in config.pressure_sensors}
        self._pressure_keys = by_sensor

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def total_force_world(self) -> np.ndarray:
        return self.store.load("total_force_world")

    # A column, or a block of rows, of an (n, k) array at a time (``compare.ft_sole_column`` and the like):
    # the verdict reads a wrench's Fz without its five other columns and their stacking.

    def measured_ft_column(self, sensor: str, j: int, a: int = 0, b: int | None = None) -> np.ndarray:
        if a == 0 and b is None:
            return self.store.load(f"ft/{sensor}/sole", j)
        return self.store.read(f"ft/{sensor}/sole", a, self.n if b is None else b, j)

    def measured_pressure_block(self, sensor: str, a: int, b: int) -> np.ndarray:
        return np.column_stack([self.store.read(k, a, b) for k in self._pressure_keys[sensor]])

    def total_force_column(self, j: int) -> np.ndarray:
        return self.store.load("total_force_world", j)


def _stack(store: ColumnStore, keys: list[str]) -> np.ndarray:
    return np.column_stack([store.load(k) for k in keys])


def _calibration(
    log: TrialLog,
    config: RobotConfig,
    est: Any,
    channels: Any,
    findings: list[Finding],
) -> tuple[list[ChannelCalibration], MassConsistency | None]:
    """Per-channel offset/gain (fitted since the latest offset finding on that channel) and the model's mass
    consistency (on frames where no F/T sensor is under suspicion)."""
    onsets: dict[tuple[str, str], int] = {}
    ft_names = {s.name for s in config.ft_sensors}
    suspicious = np.zeros(est.t_ns.shape, dtype=bool)
    for f in findings:
        start_ns = log.start_ns + int(round(f.start_s * 1e9))
        if f.type in ("bias", "drift", "gain"):
            onsets[(f.sensor, f.channel)] = max(onsets.get((f.sensor, f.channel), start_ns), start_ns)
        if f.sensor in ft_names:
            end_ns = log.end_ns if f.end_s is None else log.start_ns + int(round(f.end_s * 1e9))
            suspicious |= (est.t_ns >= start_ns) & (est.t_ns <= end_ns)
    from grf_audit.verdict.residuals import ft_sole_column, total_force_column

    # Only the F/T channels are calibrated (as ``calibrate`` does): read only those.
    ft = [i for i in range(len(channels)) if _about(channels, i).kind == "force_torque"]

    def calibrated(k: int) -> ChannelCalibration | None:
        ch = channels[ft[k]]
        return calibrate_channel(ch, onsets.get((ch.sensor, ch.channel)))

    calibration = [c for c in _each_channel(len(ft), calibrated) if c is not None]
    # Names only (a stored view's membership test would read the array); each Fz read alone, in turn.
    ft_present = set(est.measured_ft_wrench_sole)
    feet_with_ft = {s.foot for s in config.ft_sensors if s.name in ft_present}
    if feet_with_ft != set(config.feet):
        return calibration, None  # the sum over all feet needs a sensor on every foot
    measured = None  # the sensors' Fz summed as sum() adds them (0 + the first, then each), in place
    for s in config.ft_sensors:
        if s.name in ft_present:
            fz = ft_sole_column(est, s.name, 2)
            if measured is None:
                measured = np.add(0, fz)  # a new array: fz may be the estimates' own (in memory)
            else:
                measured += fz
            del fz
    settled = est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)
    mass_check = mass_consistency(
        est.t_ns, np.asarray(measured), total_force_column(est, 2), settled & ~suspicious
    )
    return calibration, mass_check


def _truth_beside(log_path: Path) -> Path | None:
    """The simulator's ground-truth sidecar ``<log>.truth.parquet``, when there is one."""
    cand = log_path.with_name(log_path.name.split(".")[0] + ".truth.parquet")
    return cand if cand.is_file() else None


# Measured CoP only where the foot carries this fraction of the body weight (below, the ratio is noise).
_MEASURED_COP_MIN_LOAD = 0.02


def _robot_scene(log: TrialLog, config: RobotConfig, est: Estimates, rows: np.ndarray) -> Any:
    """The 3-D scene at the frames ``rows`` of the window's estimates: robot posed by the floating base and the
    encoders, soles, point forces (estimated and the pressure sensors'), CoPs (estimated; measured from the
    F/T sensor, else the pressure array), CoM, and the friction pyramid where one of the foot's QP (13)
    constraints binds. Only the arrays the scene shows are indexed (1/20 of the frames at 50 Hz)."""
    from grf_audit.estimate.estimator import cop_from_wrench
    from grf_audit.estimate.wrench_qp import sole_constraint_matrix
    from grf_audit.viz.data import RobotScene

    kin = est.kinematics
    t_ns = est.t_ns[rows]
    n = t_ns.shape[0]
    weight = est.total_mass_kg * GRAVITY_M_S2
    joints: dict[str, np.ndarray] = {}
    if log.joints is not None and log.joints.t_ns.size:
        jt = log.joints.t_ns
        for c, name in enumerate(log.joints.names):
            q = log.joints.position[:, c]
            ok = np.isfinite(q)
            if ok.any():
                joints[config.joint_map.get(name, name)] = np.interp(t_ns, jt[ok], q[ok])
    measured_points: dict[str, np.ndarray] = {}
    cop_measured: dict[str, np.ndarray] = {}
    active: dict[str, np.ndarray] = {}
    wrench = {f: est.feet[f].wrench_sole[rows] for f in config.feet}
    for foot, fc in config.feet.items():
        fe = est.feet[foot]
        for s, f in est.measured_pressure_foot.items():
            if f == foot and s in est.measured_pressure and foot not in measured_points:
                measured_points[foot] = est.measured_pressure[s][rows]
        ft = [s.name for s in config.ft_sensors if s.foot == foot and s.name in est.measured_ft_wrench_sole]
        if ft:
            w = est.measured_ft_wrench_sole[ft[0]][rows]
            cop_measured[foot] = cop_from_wrench(w, np.ones(n, dtype=bool), _MEASURED_COP_MIN_LOAD * weight)
        elif foot in measured_points:
            p = measured_points[foot]
            total = p.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cop = (p @ fc.contact_points_sole[:, :2]) / total[:, None]
            cop[~(total > _MEASURED_COP_MIN_LOAD * weight)] = np.nan
            cop_measured[foot] = cop
        # A constraint binds where G w reaches 0 (to a relative 1e-4 of the wrench: the solvers are exact).
        g = sole_constraint_matrix(config.friction_coefficient, fc.sole_polygon_bounds)
        w = np.nan_to_num(wrench[foot])
        slack = w @ g.T  # (n, 9) <= 0
        tol = 1e-4 * np.linalg.norm(g, axis=1)[None, :] * np.linalg.norm(w, axis=1)[:, None]
        contact = np.asarray(fe.contact, dtype=bool)[rows]
        active[foot] = contact & (w[:, 2] > 0) & np.any(slack > -tol, axis=1)

    def at(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[rows]

    return RobotScene(
        rate_hz=SCENE_RATE_HZ,
        sole_position_world={f: kin.sole[f].position_world[rows] for f in config.feet},
        sole_rotation_world={f: kin.sole[f].rotation_world[rows] for f in config.feet},
        contact_points_sole={f: fc.contact_points_sole for f, fc in config.feet.items()},
        com_world=est.com_world[rows],
        point_force_estimated={f: est.feet[f].point_normal_force[rows] for f in config.feet},
        point_force_measured=measured_points,
        cop_estimated_sole={f: est.feet[f].cop_sole[rows] for f in config.feet},
        cop_measured_sole=cop_measured,
        urdf_xml=config.urdf_xml,
        base_position_world=at(kin.base_position_world),
        base_rotation_world=at(kin.base_rotation_world),
        joint_positions=joints,
        friction_coefficient=config.friction_coefficient,
        friction_active=active,
        force_estimated_sole={f: wrench[f][:, :3] for f in config.feet},
    )
