"""Residuals between what the sensors measured and what the estimator says they should have measured.

Only observable quantities are compared (NOTES.md, "What is and is not observable"):
- an F/T sensor is compared in swing (the ground wrench on the foot is exactly zero; the reading is the foot's
  own weight and inertia, which the measured side already compensates) and in single-support stance (the stance
  foot's wrench is fully determined by Newton-Euler). Double support only fixes the sum of both feet, which does
  not say which sensor is wrong, so it is not used per sensor.
- a pressure array is compared in swing (every point must read zero) and in single-support stance through the
  three observable combinations (sum, x- and y-moment); the four-corner "twist" null space is projected out.

Residuals are expressed in each sensor's own channels (F/T: fx fy fz tx ty tz in the sensor frame; pressure:
p1..pk), so that a finding names the channel that is actually wrong rather than the sole-frame quantity it
leaks into through the lever arm.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol, overload

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from grf_audit.errors import ConfigError
from grf_audit.estimate.estimator import Estimates, ft_channel_map, ft_foot_compensation_sole
from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import FtSensorConfig, RobotConfig
from grf_audit.robot.model import RobotModel
from grf_audit.types import F64, I64
from grf_audit.verdict.floors import FLOORS, channel_floors

FT_CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
# Frames this close to a contact change are not compared: the estimate's switch is binary and real
# touchdowns have impulses the paper model cannot see (Figs. 6-7).
TRANSITION_GUARD_S = 0.06
FRAME_BLOCK = 1 << 16  # frames at a time of a whole-trial computation done blockwise (bounds its temporaries)


@dataclass(frozen=True)
class ChannelResidual:
    """One sensor channel: measured, expected, and where the comparison is valid."""

    sensor: str
    kind: str  # "force_torque" | "pressure"
    channel: str
    unit: str
    t_ns: I64
    measured: F64  # (n,) in the sensor's channel, NaN where the sensor gave nothing
    expected: F64  # (n,) what a healthy sensor would read, from the estimate
    residual: F64  # (n,) measured - expected (the fault's own sign and unit)
    swing: NDArray[np.bool_]  # (n,) foot in the air, far from a transition: expected is exact
    stance: NDArray[np.bool_]  # (n,) single-support stance foot, far from a transition
    load_scale: float  # typical magnitude of the channel under load (for relative thresholds), unit as above
    # The reading's bandwidth, Hz: the low-pass its sensor's response passes it through (the estimate in
    # ``expected`` went through it too: verdict/matched.py); None: the raw reading, the full sampled band.
    bandwidth_hz: float | None = None
    # (swing, stance) factors >= 1 on the trust floors (floors.py): how much less accurate than on the
    # simulated trials the floors were set on the estimate is on this trial (floors.trial_floor_scale).
    floor_scale: tuple[float, float] = (1.0, 1.0)


class ChannelSequence(Sequence[ChannelResidual]):
    """A trial's channels, each built when it is reached (``channel``), one channel's arrays at a time: the
    stored ones (``results.StoredChannels``) and those passed through a function (``matched.MappedChannels``)."""

    def channel(self, i: int) -> ChannelResidual:
        raise NotImplementedError

    def __iter__(self) -> Iterator[ChannelResidual]:
        for i in range(len(self)):  # one channel at a time: the previous one's arrays are gone
            yield self.channel(i)

    @overload
    def __getitem__(self, i: int) -> ChannelResidual: ...

    @overload
    def __getitem__(self, i: slice) -> list[ChannelResidual]: ...

    def __getitem__(self, i: int | slice) -> ChannelResidual | list[ChannelResidual]:
        if isinstance(i, slice):
            return [self.channel(k) for k in range(len(self))[i]]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self.channel(i % len(self))


def near_change(contact: NDArray[np.bool_], t_ns: I64) -> NDArray[np.bool_] | None:
    """Frames within TRANSITION_GUARD_S of a change of ``contact`` (``t_ns`` ascending); None: no change.

    Each change marks the frames of [t - guard, t + guard] (two searches per change, not per frame): a
    whole-trial mask costs one byte a frame, where a search per frame took five int64 arrays."""
    c = np.asarray(contact, dtype=bool)
    change = np.flatnonzero(c[1:] != c[:-1])
    if change.size == 0:
        return None
    t_change = t_ns[change + 1]
    guard = int(TRANSITION_GUARD_S * 1e9)
    lo = np.searchsorted(t_ns, t_change - guard, side="left")
    hi = np.searchsorted(t_ns, t_change + guard, side="right")
    # Both bounds ascend with the changes: merge overlapping or touching intervals, then mark their edges.
    new = np.concatenate([[True], lo[1:] > hi[:-1]])
    starts = lo[new]
    ends = hi[np.concatenate([new[1:], [True]])]
    edges = np.zeros(t_ns.shape[0] + 1, dtype=np.int8)
    edges[starts] = 1
    edges[ends] -= 1
    return np.cumsum(edges[:-1], dtype=np.int8) > 0


class FootArrays(Protocol):
    """What the verdict reads of one foot's estimate (``estimator.FootEstimate``, or the stored one)."""

    @property
    def contact(self) -> NDArray[np.bool_]: ...  # (n,)

    @property
    def wrench_sole(self) -> F64: ...  # (n, 6) fx fy fz mx my mz, ground on foot, sole frame


class EstimateArrays(Protocol):
    """What the verdict reads of a trial's estimates, whole-trial arrays: ``estimator.Estimates`` in memory,
    or ``results.StoredEstimates`` mapped from the column store (the same arrays, read when touched)."""

    @property
    def t_ns(self) -> I64: ...

    @property
    def total_mass_kg(self) -> float: ...

    @property
    def feet(self) -> Mapping[str, FootArrays]: ...

    @property
    def measured_ft_wrench_sole(self) -> Mapping[str, F64]: ...  # sensor -> (n, 6), as wrench_sole

    @property
    def measured_pressure(self) -> Mapping[str, F64]: ...  # sensor -> (n, k) N

    @property
    def total_force_world(self) -> F64: ...  # (n, 3)

    @property
    def phase(self) -> NDArray[np.int8]: ...  # (n,) estimate.contact's phase codes

    @property
    def measured_ft_foot(self) -> Mapping[str, str]: ...  # F/T sensor -> its foot


def masks(est: EstimateArrays, foot: str) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """``foot``'s observable frames: swing (the others down) and single-support stance, far from a change."""
    contact = np.asarray(est.feet[foot].contact, dtype=bool)
    other = [f for f in est.feet if f != foot]
    others_down = np.zeros_like(contact)
    for f in other:
        others_down |= np.asarray(est.feet[f].contact, dtype=bool)
    near_own = near_change(contact, est.t_ns)
    swing = ~contact & others_down
    stance = contact & ~others_down
    for f in other:
        near = near_change(np.asarray(est.feet[f].contact, dtype=bool), est.t_ns)
        if near is not None:
            stance &= ~near
    if near_own is not None:
        swing &= ~near_own
        stance &= ~near_own
    return swing, stance


def ft_load_scale(config: RobotConfig, sensor: FtSensorConfig, j: int, weight_n: float) -> float:
    """Channel ``j``'s typical magnitude under load (``ChannelResidual.load_scale``): body weight for a force,
    body weight x half the foot's length for a torque."""
    if j < 3:
        return weight_n
    return weight_n * float(np.ptp(config.feet[sensor.foot].contact_points_sole[:, 0])) / 2


def ft_residuals(est: Estimates, robot: RobotModel, total_mass_kg: float) -> list[ChannelResidual]:
    """Residuals of every F/T sensor, per channel of the sensor's own frame that the sensor measures
    (``FtSensorConfig.channels``): the others are neither read nor judged."""
    config = robot.config
    out: list[ChannelResidual] = []
    weight = total_mass_kg * GRAVITY_M_S2
    for s in config.ft_sensors:
        if s.name not in est.measured_ft_wrench_sole:
            continue
        x_sole_sensor = robot.sensor_in_sole[s.name]
        est_sole = np.asarray(est.feet[s.foot].wrench_sole, dtype=np.float64)
        # What a healthy sensor reads: the estimated ground wrench less the foot's own weight and inertia,
        # mapped into the sensor's channels. Formed from the estimate alone, so that no channel's expected
        # value depends on another channel's reading (through the sensor-to-sole rotation, a residual taken at
        # the sole and mapped back would mix in the unmeasured ones), and a fault on one channel stays there.
        raw = np.asarray(est.measured_ft_raw[s.name], dtype=np.float64)
        if all(s.measured):
            # The compensation is what the measured sole wrench holds beyond the reading's own part (the
            # reading cancels out of it exactly): one 6 x 6 product a frame, where forming it from the
            # kinematics again would cost 0.18 s of a 600 s audit.
            meas_sole = np.asarray(est.measured_ft_wrench_sole[s.name], dtype=np.float64)
            compensation = meas_sole - raw @ ft_channel_map(x_sole_sensor, s.sign).T
        else:
            compensation = ft_foot_compensation_sole(est.kinematics, s)
        healthy = _sole_to_sensor_channels(est_sole - compensation, x_sole_sensor, s)
        swing, stance = masks(est, s.foot)
        for j, ch in enumerate(FT_CHANNELS):
            if ch not in s.channels:
                continue
            scale = ft_load_scale(config, s, j, weight)
            measured = raw[:, j]
            # Where the sensor gave nothing, nothing is expected of it either (the detectors see a gap).
            expected = np.where(np.isnan(measured), np.nan, healthy[:, j])
            out.append(
                ChannelResidual(
                    sensor=s.name,
                    kind="force_torque",
                    channel=ch,
                    unit="N" if j < 3 else "N*m",
                    t_ns=est.t_ns,
                    measured=measured,
                    expected=expected,
                    residual=measured - expected,
                    swing=swing,
                    stance=stance,
                    load_scale=scale,
                )
            )
    return out


def _sole_to_sensor_channels(w_sole: F64, x_sole_sensor: pin.SE3, s: FtSensorConfig) -> F64:
    """Ground-on-foot wrench at the sole (n,6) -> the part of the sensor reading it explains, sensor channels.

    Both sides of a comparison go through this same linear map, so the foot-inertia compensation cancels out of
    the residual and a fault on one raw channel stays on that channel.
    """
    r = x_sole_sensor.rotation  # sensor axes in sole coordinates
    p = x_sole_sensor.translation  # sensor origin in sole coordinates
    f_sole, m_sole = w_sole[:, :3], w_sole[:, 3:]
    f_s = f_sole @ r  # R^T f, row-wise
    m_s = (m_sole - np.cross(p, f_sole)) @ r
    return s.sign * np.hstack([f_s, m_s])


def pressure_residuals(est: Estimates, config: RobotConfig, total_mass_kg: float) -> list[ChannelResidual]:
    """Residuals of every pressure array: per point, the single-point fault that best explains the observable
    part of the mismatch (in stance) or the reading itself (in swing, where every point must read zero)."""
    out: list[ChannelResidual] = []
    weight = total_mass_kg * GRAVITY_M_S2
    for s in config.pressure_sensors:
        if s.name not in est.measured_pressure:
            continue
        foot = config.feet[s.foot]
        meas = np.asarray(est.measured_pressure[s.name], dtype=np.float64)
        exp = np.asarray(est.feet[s.foot].point_normal_force, dtype=np.float64)
        k = foot.contact_points_sole.shape[0]
        if meas.shape[1] != k:
            raise ConfigError(
                config.source, f"{s.topic} carries {meas.shape[1]} points, foot {s.foot} has {k}"
            )
        a = np.vstack([np.ones(k), foot.contact_points_sole[:, 0], foot.contact_points_sole[:, 1]])
        proj = np.linalg.pinv(a) @ a  # projector onto the observable combinations (QP 20's rows)
        diag = np.clip(np.diag(proj), 1e-9, None)
        diff = meas - exp
        obs = (diff @ proj.T) / diag  # least-squares single-point fault size, per point
        swing, stance = masks(est, s.foot)
        for j, name in enumerate(foot.point_names):
            # Swing: compare directly; stance: the observable projection.
            r = np.where(swing, diff[:, j], obs[:, j])
            e = np.where(swing, 0.0, meas[:, j] - obs[:, j])
            out.append(
                ChannelResidual(
                    sensor=s.name,
                    kind="pressure",
                    channel=name,
                    unit="N",
                    t_ns=est.t_ns,
                    measured=meas[:, j],
                    expected=e,
                    # Judged against the foot's full load: a point's estimate in stance is only as good as
                    # the foot's moments (3 N*m of error is 45 N at a corner 6.75 cm off the centre line).
                    residual=r,
                    swing=swing,
                    stance=stance,
                    load_scale=weight,
                )
            )
    return out


def claimed_accuracy(ch: ChannelResidual, model: str, flagged: list[tuple[int, int]]) -> dict[str, object]:
    """What the estimate vouches for on one channel of this trial: the robust spread (1.4826 MAD) of the
    residual in swing and in single-support stance, outside the intervals ``flagged`` (ns) of this channel's
    findings, next to the trust floors the detectors judge it by (NOTES.md: only these frames are observable)."""
    ok = np.isfinite(ch.residual)
    for a, b in flagged:
        ok &= (ch.t_ns < a) | (ch.t_ns > b)

    def spread(mask: NDArray[np.bool_]) -> tuple[float | None, int]:
        r = ch.residual[mask & ok]
        if r.size < 20:
            return None, int(r.size)
        return round(1.4826 * float(np.median(np.abs(r - np.median(r)))), 4), int(r.size)

    swing_floor, stance_floor = channel_floors(ch, FLOORS, model)
    sw, n_sw = spread(ch.swing)
    st, n_st = spread(ch.stance)
    return {
        "sensor": ch.sensor,
        "channel": ch.channel,
        "unit": ch.unit,
        "swing_sigma": sw,
        "stance_sigma": st,
        "swing_frames": n_sw,
        "stance_frames": n_st,
        "swing_floor": round(swing_floor, 4),
        "stance_floor": round(stance_floor, 4),
        "floor_scale": [round(x, 3) for x in ch.floor_scale],
    }
