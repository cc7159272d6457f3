"""A streamed audit's per-frame results: collected window by window, read back as one trial's estimates.

Each window's kept frames go to the column store (``grf_audit.io.store``): every sensor channel's measured,
expected and residual values, the feet's estimated wrenches and point forces, the F/T sensors' readings at the
sole, the total force. Small per-frame arrays (stamps, phases, contact and observability masks) stay in
memory. Once the trial is complete, ``StoredEstimates`` and ``StoredChannels`` give the verdict the whole
trial as arrays mapped from the store (``residuals.EstimateArrays``, a sequence of ``ChannelResidual``): the
verdict is written once, on arrays, and memory holds only what it touches at a time.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from grf_audit.estimate.estimator import Estimates, estimate_columns, sole_components_formed
from grf_audit.estimate.orientation import OrientationCheck
from grf_audit.estimate.vibration import VibrationLines
from grf_audit.io.store import ChannelMeta, ColumnStore, LazyMapping, ParquetSink
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.model import RobotModel
from grf_audit.stream import WindowPlan, slice_frames
from grf_audit.types import TrialLog
from grf_audit.verdict.crosscheck import sensor_feet
from grf_audit.verdict.residuals import (
    ChannelResidual,
    ChannelSequence,
    ft_residuals,
    masks,
    pressure_residuals,
)
from grf_audit.verdict.sample_spikes import Excursions, merge, scan_window
from grf_audit.verdict.standing import quiet_from_log, summed_force_world


class StoredChannels(ChannelSequence):
    """The trial's channel residuals, each mapped from the column store when it is reached (a sequence of
    ``ChannelResidual``): the detectors, the calibration and the report visit them one at a time."""

    def __init__(
        self,
        store: ColumnStore,
        meta: list[ChannelMeta],
        t_ns: np.ndarray,
        masks: dict[str, tuple[np.ndarray, np.ndarray]],
    ) -> None:
        self.store, self.meta, self.t_ns, self.masks = store, meta, t_ns, masks

    def __len__(self) -> int:
        return len(self.meta)

    def channel(self, i: int) -> ChannelResidual:
        m = self.meta[i]
        swing, stance = self.masks[m.foot]
        parts = self.store.array(m.key)  # (n, 3, channels): measured, expected, residual
        return ChannelResidual(
            sensor=m.sensor,
            kind=m.kind,
            channel=m.channel,
            unit=m.unit,
            t_ns=self.t_ns,
            measured=parts[:, 0, m.index],
            expected=parts[:, 1, m.index],
            residual=parts[:, 2, m.index],
            swing=swing,
            stance=stance,
            load_scale=m.load_scale,
        )


class StoredFoot:
    """A foot's estimate over the trial (``residuals.FootArrays``): its contact in memory, the rest mapped."""

    def __init__(self, store: ColumnStore, name: str, contact: np.ndarray) -> None:
        self.store, self.name, self.contact = store, name, contact

    @property
    def wrench_sole(self) -> np.ndarray:
        return self.store.array(f"feet/{self.name}/wrench")


class StoredEstimates:
    """The trial's estimates that the verdict and the report read (``residuals.EstimateArrays``): small
    arrays in memory, the others mapped from the column store at each access."""

    def __init__(
        self,
        config: RobotConfig,
        store: ColumnStore,
        small: dict[str, np.ndarray],
        mass: float,
        model: str,
        measured_ft: Iterable[str],
        pressure: tuple[str, ...],
        orientation_check: OrientationCheck | None = None,
        vibration: VibrationLines | None = None,
        sample_excursions: Excursions | None = None,
    ) -> None:
        self.orientation_check = orientation_check  # the log's IMU orientation: checked, used or not
        # The F/T readings' and pressure points' short excursions at their own rate (verdict/sample_spikes.py)
        self.sample_excursions = {} if sample_excursions is None else sample_excursions
        self.vibration = vibration  # the accelerometer's vibration lines notched out
        self.t_ns = small["t_ns"]
        self.phase = small["phase"]
        self.qp_failed = small["qp_failed"]
        self.total_mass_kg = mass
        self.model = model
        self.store = store
        self.feet = {f: StoredFoot(store, f, small[f"contact/{f}"]) for f in config.feet}
        self.measured_ft_wrench_sole = LazyMapping({s: f"ft/{s}" for s in measured_ft}, store.array)
        self.measured_ft_foot = {s.name: s.foot for s in config.ft_sensors}
        # A pressure array's readings are its channels' measured values, (n, points).
        self.measured_pressure = LazyMapping({s: f"ch/{s}" for s in pressure}, lambda k: store.array(k)[:, 0])
        self.measured_pressure_foot = {p.name: p.foot for p in config.pressure_sensors}
        self.quiet = small.get("quiet")  # (n,) the robot is quiet (verdict/standing.py); None: not known

    @property
    def total_force_world(self) -> np.ndarray:
        return self.store.array("total_force_world")

    @property
    def measured_force_world(self) -> np.ndarray | None:
        """(n, 3) the F/T sensors' summed ground force in the world (None without F/T sensors)."""
        return self.store.array("measured_force_world") if self.store.has("measured_force_world") else None


class Results:
    """Collects each window's kept frames: small per-frame arrays in memory, the rest in the column store,
    the estimates table in a Parquet file."""

    def __init__(self, robot: RobotModel, scratch: Path, frame_t_ns: np.ndarray) -> None:
        self.robot, self.config = robot, robot.config
        self.frame_t_ns = frame_t_ns  # the trial's timeline: the kept frames' stamps, window after window
        # The frames' median period (ns; None with a single frame): which pressure streams the sample scan reads.
        self.frame_period_ns = float(np.median(np.diff(frame_t_ns))) if frame_t_ns.size > 1 else None
        self.store = ColumnStore(scratch / "record", frame_t_ns.size)
        self.parquet_path = scratch / "estimates.parquet"
        self.parquet = ParquetSink(self.parquet_path)
        self.small: dict[str, np.ndarray] = {}
        self.channels: list[ChannelMeta] = []
        self.mass = float("nan")
        self.model = ""
        # F/T sensor read -> the columns of its sole wrench (fx fy fz mx my mz) its measured channels form (a
        # force-only sensor's others are NaN)
        self.measured_ft: dict[str, tuple[int, ...]] = {}
        self.orientation_check: OrientationCheck | None = None
        self.vibration: VibrationLines | None = None
        self.sample_excursions: Excursions = {}  # verdict/sample_spikes.py

    def _small(self, name: str, a: int, values: np.ndarray) -> None:
        """Frames [a, a + len(values)) of a per-frame array kept in memory. Each is allocated once for the whole
        trial: pieces appended per window would sit between the windows' freed working memory, which then
        could not be reused and stayed resident."""
        values = np.asarray(values)
        whole = self.small.get(name)
        if whole is None:
            whole = self.small[name] = np.zeros(self.frame_t_ns.size, dtype=values.dtype)
        whole[a : a + values.shape[0]] = values

    def add(self, plan: WindowPlan, est: Estimates, log: TrialLog | None = None) -> None:
        """Keeps the window's frames (``plan.keep``) of its estimates; ``log``, the window's part of the log,
        gives the frames where the robot is quiet (the standing-still check, verdict/standing.py)."""
        k0, k1 = plan.keep[0] - plan.first, plan.keep[1] - plan.first
        a = plan.keep[0]
        config, store = self.config, self.store
        self.mass, self.model = float(est.total_mass_kg), est.model
        self.measured_ft = {
            s.name: tuple(
                np.flatnonzero(sole_components_formed(self.robot.sensor_in_sole[s.name], s)).tolist()
            )
            for s in config.ft_sensors
            if s.name in est.measured_ft_wrench_sole
        }
        # Decided once for the trial: every window's are the same.
        self.orientation_check, self.vibration = est.orientation_check, est.vibration
        # Channels on the whole window (their transition guards look past the kept span), then kept.
        chans = ft_residuals(est, self.robot, self.mass) + pressure_residuals(est, config, self.mass)
        by_sensor: dict[str, list[ChannelResidual]] = {}
        for ch in chans:
            by_sensor.setdefault(ch.sensor, []).append(ch)
        first = not self.small
        for sensor, sc in by_sensor.items():
            if first:
                foot = sensor_feet(config)[sensor]
                self.channels += [
                    ChannelMeta(sensor, ch.kind, ch.channel, ch.unit, ch.load_scale, foot, j)
                    for j, ch in enumerate(sc)
                ]
            parts = [
                np.stack([ch.measured[k0:k1], ch.expected[k0:k1], ch.residual[k0:k1]], axis=1) for ch in sc
            ]
            store.write(f"ch/{sensor}", a, np.stack(parts, axis=2))
        kept = slice_frames(est, k0, k1, est.n)
        if not np.array_equal(kept.t_ns, self.frame_t_ns[a : a + kept.t_ns.size]):
            raise RuntimeError(
                f"window of frames [{a}, {a + kept.t_ns.size}) is not the trial's timeline there"
            )
        self._small("phase", a, kept.phase)
        self._small("qp_failed", a, kept.qp_failed)
        for foot, fe in kept.feet.items():
            self._small(f"contact/{foot}", a, fe.contact)
            store.write(f"feet/{foot}/wrench", a, fe.wrench_sole)
            store.write(f"feet/{foot}/points", a, fe.point_normal_force)
        for foot in config.feet:
            swing, stance = masks(est, foot)
            self._small(f"swing/{foot}", a, swing[k0:k1])
            self._small(f"stance/{foot}", a, stance[k0:k1])
        for s, w in kept.measured_ft_wrench_sole.items():
            store.write(f"ft/{s}", a, w)
        if log is not None:
            self._small("quiet", a, quiet_from_log(est.t_ns, log)[k0:k1])
            # The F/T readings' and pressure points' own short excursions, on the samples of the kept span
            # (each sample once).
            n = self.frame_t_ns.size
            lo = int(self.frame_t_ns[plan.keep[0]]) if plan.keep[0] > 0 else None
            hi = int(self.frame_t_ns[plan.keep[1]]) if plan.keep[1] < n else None
            merge(self.sample_excursions, scan_window(log, config, self.mass, lo, hi, self.frame_period_ns))
        if kept.measured_ft_wrench_sole:
            # The F/T sensors' summed ground force in the world: standing still it must be (0, 0, m g).
            rotations = {f: p.rotation_world for f, p in kept.kinematics.sole.items()}
            force = summed_force_world(kept.measured_ft_wrench_sole, kept.measured_ft_foot, rotations)
            store.write("measured_force_world", a, force)
        store.write("total_force_world", a, kept.total_force_world)
        self.parquet.write(estimate_columns(kept, config))

    def finish(self) -> tuple[StoredEstimates, StoredChannels]:
        self.parquet.close()
        small = {"t_ns": self.frame_t_ns, **self.small}  # the timeline itself, not a copy of it
        foot_masks = {f: (small[f"swing/{f}"], small[f"stance/{f}"]) for f in self.config.feet}
        channels = StoredChannels(self.store, self.channels, small["t_ns"], foot_masks)
        pressure = tuple(dict.fromkeys(m.sensor for m in self.channels if m.kind == "pressure"))
        view = StoredEstimates(
            self.config,
            self.store,
            small,
            self.mass,
            self.model,
            self.measured_ft,
            pressure,
            self.orientation_check,
            self.vibration,
            self.sample_excursions,
        )
        return view, channels
