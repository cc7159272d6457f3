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

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from grf_audit.errors import ConfigError
from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import FtSensorConfig, RobotConfig
from grf_audit.robot.model import RobotModel
from grf_audit.types import F64, I64
from grf_audit.verdict.floors import FLOORS
from grf_audit.verdict.inputs import EstimatesInput

if TYPE_CHECKING:
    from grf_audit.estimate.estimator import Estimates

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


def _guarded(mask: NDArray[np.bool_], contact: NDArray[np.bool_], t_ns: I64) -> NDArray[np.bool_]:
    """``mask`` minus every frame within TRANSITION_GUARD_S of a change of ``contact``."""
    near = _near_change(contact, t_ns)
    return mask if near is None else mask & ~near


def _near_change(contact: NDArray[np.bool_], t_ns: I64) -> NDArray[np.bool_] | None:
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


def _masks(est: EstimatesInput, foot: str) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    contact = np.asarray(est.feet[foot].contact, dtype=bool)
    other = [f for f in est.feet if f != foot]
    others_down = np.zeros_like(contact)
    for f in other:
        others_down |= np.asarray(est.feet[f].contact, dtype=bool)
    near_own = _near_change(contact, est.t_ns)
    swing = ~contact & others_down
    stance = contact & ~others_down
    for f in other:
        near = _near_change(np.asarray(est.feet[f].contact, dtype=bool), est.t_ns)
        if near is not None:
            stance &= ~near
    if near_own is not None:
        swing &= ~near_own
        stance &= ~near_own
    return swing, stance


# Per-frame (n, k) arrays of the estimates, a column or a block of rows at a time. ``Estimates`` holds them in
# memory; a streaming audit's stored view (``pipeline.EstimatesView``) reads from disk only the column and rows
# asked for, so that a 6-column wrench costs one column's memory (or a block's), not six plus their stacking.
# Rows [a, b); b None: to the end.


def sole_wrench_column(est: EstimatesInput, foot: str, j: int, a: int = 0, b: int | None = None) -> F64:
    """Column j (fx fy fz mx my mz) of foot ``foot``'s estimated ground wrench at the sole."""
    fe = est.feet[foot]
    read = getattr(fe, "wrench_column", None)
    return read(j, a, b) if read is not None else np.asarray(fe.wrench_sole)[a:b, j]


def ft_sole_column(est: EstimatesInput, sensor: str, j: int, a: int = 0, b: int | None = None) -> F64:
    """Column j of F/T sensor ``sensor``'s measured ground wrench at the sole."""
    read = getattr(est, "measured_ft_column", None)
    if read is not None:
        return read(sensor, j, a, b)
    return np.asarray(est.measured_ft_wrench_sole[sensor])[a:b, j]


def pressure_block(est: EstimatesInput, sensor: str, a: int, b: int) -> F64:
    """Rows [a, b) of pressure array ``sensor``'s readings, (b - a, points), C order."""
    read = getattr(est, "measured_pressure_block", None)
    return read(sensor, a, b) if read is not None else np.asarray(est.measured_pressure[sensor])[a:b]


def pressure_sum(est: EstimatesInput, sensor: str) -> F64:
    """Per frame, the sum of pressure array ``sensor``'s points: ``np.sum(p, axis=1)`` to the bit, computed
    over blocks of FRAME_BLOCK frames (each frame's sum is its own), so that a stored view never holds more
    of the array than a block."""
    n = int(np.shape(est.t_ns)[0])
    out = np.empty(n)
    for a in range(0, n, FRAME_BLOCK):
        b = min(n, a + FRAME_BLOCK)
        out[a:b] = np.sum(pressure_block(est, sensor, a, b), axis=1)
    return out


def total_force_column(est: EstimatesInput, j: int) -> F64:
    """Column j of the estimated total ground force (world frame)."""
    read = getattr(est, "total_force_column", None)
    return read(j) if read is not None else np.asarray(est.total_force_world)[:, j]


def ft_residuals(est: Estimates, robot: RobotModel, total_mass_kg: float) -> list[ChannelResidual]:
    """Residuals of every F/T sensor, per channel of the sensor's own frame."""
    config = robot.config
    out: list[ChannelResidual] = []
    weight = total_mass_kg * GRAVITY_M_S2
    for s in config.ft_sensors:
        if s.name not in est.measured_ft_wrench_sole:
            continue
        foot = config.feet[s.foot]
        x_sole_sensor = robot.sensor_in_sole[s.name]
        meas_sole = np.asarray(est.measured_ft_wrench_sole[s.name], dtype=np.float64)
        est_sole = np.asarray(est.feet[s.foot].wrench_sole, dtype=np.float64)
        # residual = T (measured - estimated) at the sole, T the linear map into sensor channels, so the
        # foot-inertia compensation cancels; expected = raw reading - residual is what a healthy sensor reads.
        raw = np.asarray(est.measured_ft_raw[s.name], dtype=np.float64)
        resid = _sole_to_sensor_channels(meas_sole - est_sole, x_sole_sensor, s)
        swing, stance = _masks(est, s.foot)
        foot_len = float(np.ptp(foot.contact_points_sole[:, 0]))
        for j, ch in enumerate(FT_CHANNELS):
            scale = weight if j < 3 else weight * foot_len / 2
            out.append(
                ChannelResidual(
                    sensor=s.name,
                    kind="force_torque",
                    channel=ch,
                    unit="N" if j < 3 else "N*m",
                    t_ns=est.t_ns,
                    measured=raw[:, j],
                    expected=raw[:, j] - resid[:, j],
                    residual=resid[:, j],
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
        swing, stance = _masks(est, s.foot)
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
        "swing_floor": round(FLOORS.swing * ch.load_scale, 4),
        "stance_floor": round(FLOORS.stance(model) * ch.load_scale, 4),
    }
