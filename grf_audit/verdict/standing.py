"""The standing-still check: where the robot stands still, the force sensors must sum to (0, 0, m·g).

Standing still on both feet, Newton–Euler reduces to statics (eq. 1 with c̈ = 0, Ḣ = 0): the ground pushes
the robot with m·g, vertically. This needs neither the estimator's dynamics nor the sensors' response, so it
separates what a walk's residuals mix:
- the **common-mode weight ratio** (summed vertical force / m·g while standing): when every sensor's own
  load ratio (single-support stance, measured against expected) agrees with it within MODEL_AGREEMENT, the
  error is the model's mass, not a sensor's;
- the **summed shear** while standing, which must be zero;
- per sensor and shear channel, an **offset** (what the channel reads in swing, where the foot's ground
  wrench is zero) told from a **load-proportional error** (Fz-to-shear cross-talk: the slope of the channel's
  residual on the measured Fz over swing and single-support stance, whose intercept is that offset).
Intervals are 95 % and account for the residuals' autocorrelation by batch means: contiguous batches of the
used frames, the regression's scores summed per batch (a sandwich estimate), Student's t with batches − 1
degrees of freedom.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import uniform_filter1d
from scipy.stats import t as student_t

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.types import F64, I64, TrialLog
from grf_audit.verdict.response import SensorResponse, lowpass

# A frame is still when, over QUIET_WINDOW_S around it, the RMS of every joint's velocity, the RMS of the IMU's
# angular rate and the standard deviation of its specific force's norm stay below these (iCub standing: 0.03
# rad/s, 0.02 rad/s, 0.15-0.25 m/s² of vibration; walking: 1.5-2 rad/s, 1 rad/s, 1-2 m/s²).
QUIET_WINDOW_S = 0.5
QUIET_JOINT_VELOCITY = 0.1  # rad/s
QUIET_ANGULAR_RATE = 0.05  # rad/s
QUIET_SPECIFIC_FORCE_STD = 0.4  # m/s²
VIBRATION_AVERAGE_S = 0.1  # a moving average's first null at 10 Hz
QUIET_TRAVEL_M = 0.003  # motion capture: the base's travel over the window
MIN_STANDING_S = 0.5
MODEL_AGREEMENT = 0.06  # every sensor's load ratio within this of the common one: the model's mass error
BATCHES = 10
BATCH_MIN_S = 1.0
CROSSTALK_MIN = 0.02  # |coefficient| below this is not reported as cross-talk, whatever its interval
SHEAR_CHANNELS = ("fx", "fy")


@dataclass(frozen=True)
class Estimate95:
    """A value and the half-width of its 95 % interval (NaN: too few batches)."""

    value: float
    half_width: float

    @property
    def excludes_zero(self) -> bool:
        return bool(abs(self.value) > self.half_width)

    def to_json(self) -> dict[str, float | None]:
        return {"value": _num(self.value), "half_width": _num(self.half_width)}


@dataclass(frozen=True)
class ShearError:
    """One sensor's shear channel: ``residual ≈ offset + crosstalk · measured fz``."""

    channel: str
    offset: Estimate95  # N, read in swing
    crosstalk: Estimate95  # N per N of Fz
    kind: str  # "crosstalk" | "offset" | "both" | "none"
    frames: int


@dataclass(frozen=True)
class StandingCheck:
    intervals_s: tuple[tuple[float, float], ...]  # seconds from the first frame
    frames: int
    weight_ratio: Estimate95 | None  # summed vertical force / m·g while standing; None: never stands
    shear_world: F64  # (2,) N, mean summed horizontal force while standing (NaN: never stands)
    sensor_load_ratio: dict[str, Estimate95]  # per sensor: measured / expected Fz in single-support stance
    model_mass_kg: float | None  # the mass the sensors agree on, when they agree within MODEL_AGREEMENT
    shear: dict[str, tuple[ShearError, ...]]  # per sensor

    def to_json(self) -> dict[str, object]:
        return {
            "intervals_s": [list(iv) for iv in self.intervals_s],
            "frames": self.frames,
            "weight_ratio": None if self.weight_ratio is None else self.weight_ratio.to_json(),
            "shear_world_n": [_num(x) for x in self.shear_world],
            "sensor_load_ratio": {s: r.to_json() for s, r in self.sensor_load_ratio.items()},
            "model_mass_kg": self.model_mass_kg,
            "shear": {
                s: [
                    {
                        "channel": e.channel,
                        "offset_n": e.offset.to_json(),
                        "crosstalk": e.crosstalk.to_json(),
                        "kind": e.kind,
                        "frames": e.frames,
                    }
                    for e in errs
                ]
                for s, errs in self.shear.items()
            },
        }


def standing_frames(
    t_ns: I64,
    joint_velocity: F64,
    angular_velocity_imu: F64,
    specific_force_imu: F64,
    feet_down: NDArray[np.bool_],
    base_position_world: F64 | None = None,
) -> NDArray[np.bool_]:
    """(n,) bool: the robot stands still (module constants) on all its feet (``feet_down``), in runs of at
    least MIN_STANDING_S. ``base_position_world`` (n, 3), from motion capture where the log has it, must also
    stay within QUIET_TRAVEL_M."""
    still = quiet_frames(t_ns, joint_velocity, angular_velocity_imu, specific_force_imu, base_position_world)
    return long_runs(t_ns, still & np.asarray(feet_down, dtype=bool))


def long_runs(t_ns: I64, still: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``still`` kept only in its runs of at least MIN_STANDING_S."""
    out = np.zeros(t_ns.shape[0], dtype=bool)
    for lo, hi in _runs(still):
        if (t_ns[hi - 1] - t_ns[lo]) * 1e-9 >= MIN_STANDING_S:
            out[lo:hi] = True
    return out


def quiet_frames(
    t_ns: I64,
    joint_velocity: F64,
    angular_velocity_imu: F64,
    specific_force_imu: F64,
    base_position_world: F64 | None = None,
) -> NDArray[np.bool_]:
    """(n,) bool: the joints, the IMU (and the base, with motion capture) are quiet over QUIET_WINDOW_S
    around the frame (module constants). A window of frames extended by QUIET_WINDOW_S / 2 on each side gives
    its kept frames exactly what the whole trial would (the streamed audit's windows are)."""
    n = t_ns.shape[0]
    if n < 2:
        return np.zeros(n, dtype=bool)
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    size = max(1, round(QUIET_WINDOW_S / dt))

    def mean(x: F64) -> F64:
        return uniform_filter1d(np.nan_to_num(np.asarray(x, dtype=np.float64)), size, axis=0, mode="nearest")

    def rms(x: F64) -> F64:  # the running sums can round a mean of squares to just below zero
        return np.sqrt(np.maximum(mean(x**2), 0.0))

    # The IMU's vibration (10-50 Hz: a structure's, not the body's motion) averaged out first.
    shake = max(1, round(VIBRATION_AVERAGE_S / dt))
    gyro = uniform_filter1d(np.nan_to_num(angular_velocity_imu), shake, axis=0, mode="nearest")
    joints = rms(joint_velocity).max(axis=1, initial=0.0)
    rate = rms(np.linalg.norm(gyro, axis=1))
    f = np.linalg.norm(
        uniform_filter1d(np.nan_to_num(specific_force_imu), shake, axis=0, mode="nearest"), axis=1
    )
    f_std = np.sqrt(np.maximum(mean(f**2) - mean(f) ** 2, 0.0))
    still = (joints < QUIET_JOINT_VELOCITY) & (rate < QUIET_ANGULAR_RATE) & (f_std < QUIET_SPECIFIC_FORCE_STD)
    if base_position_world is not None:
        from scipy.ndimage import maximum_filter1d, minimum_filter1d

        p = np.asarray(base_position_world, dtype=np.float64)
        travel = maximum_filter1d(p, size, axis=0) - minimum_filter1d(p, size, axis=0)
        still &= np.all(travel < QUIET_TRAVEL_M, axis=1)
    return np.asarray(still, dtype=bool)


def quiet_from_log(t_ns: I64, log: TrialLog) -> NDArray[np.bool_]:
    """``quiet_frames`` on the frames ``t_ns`` from a log's own joint and IMU streams (each interpolated to
    the frames; joint velocities differenced from the positions where the log has none), and from its motion
    capture where it has one (``TrialLog.mocap``: the tracked body's position interpolated to the frames, as
    ``base_position_world``). All False without both joint and IMU streams."""
    n = t_ns.shape[0]
    if log.imu is None or log.joints is None or log.imu.t_ns.size < 2 or log.joints.t_ns.size < 2:
        return np.zeros(n, dtype=bool)
    j = log.joints
    if j.velocity is not None:
        dq = j.velocity
    else:
        dq = np.gradient(j.position, (j.t_ns - j.t_ns[0]) * 1e-9, axis=0)
    imu = log.imu

    def at(src_t: I64, x: F64) -> F64:
        ts, tf = (src_t - t_ns[0]) * 1e-9, (t_ns - t_ns[0]) * 1e-9
        return np.column_stack([np.interp(tf, ts, x[:, k]) for k in range(x.shape[1])])

    base = None
    if log.mocap is not None:
        m = log.mocap
        # Samples with the whole position only (the reader drops a lost marker's NaN rows; a stream of
        # nothing but NaN comes through whole). Frames beyond the capture's span see its first or last
        # position, so there it vetoes nothing; across a gap the travel is the straight line's.
        ok = np.all(np.isfinite(m.position_world), axis=1)
        if int(ok.sum()) >= 2:
            base = at(m.t_ns[ok], m.position_world[ok])
    return quiet_frames(
        t_ns,
        at(j.t_ns, dq),
        at(imu.t_ns, imu.angular_velocity_imu),
        at(imu.t_ns, imu.specific_force_imu),
        base,
    )


def summed_force_world(
    wrench_sole: Mapping[str, F64], foot_of: Mapping[str, str], sole_rotation_world: Mapping[str, F64]
) -> F64:
    """(n, 3) the F/T sensors' ground forces (``wrench_sole``, each sensor's (n, 6) at its sole) summed in the
    world, through each foot's sole rotation (n, 3, 3): standing still it must be (0, 0, m g)."""
    total: F64 | None = None
    for s, w in wrench_sole.items():
        f = np.einsum("nij,nj->ni", sole_rotation_world[foot_of[s]], np.asarray(w)[:, :3])
        total = f if total is None else total + f
    assert total is not None, "no F/T sensor to sum"
    return total


def standing_check(
    t_ns: I64,
    standing: NDArray[np.bool_],
    mass_kg: float,
    force_world: dict[str, F64],
    wrench_sensor: dict[str, F64],
    expected_sensor: dict[str, F64],
    swing: dict[str, NDArray[np.bool_]],
    stance: dict[str, NDArray[np.bool_]],
) -> StandingCheck:
    """The check of the module docstring. Per force sensor: ``force_world`` (n, 3) its measured ground force
    in the world; ``wrench_sensor`` (n, 6) its reading and ``expected_sensor`` (n, 6) the estimate of it, in
    its own channels (fx fy fz first; the expected one through the sensor's response where it has one);
    ``swing`` and ``stance`` (n,) its foot's swing and single-support stance frames."""
    weight = mass_kg * GRAVITY_M_S2
    intervals = tuple(
        (float((t_ns[lo] - t_ns[0]) * 1e-9), float((t_ns[hi - 1] - t_ns[0]) * 1e-9))
        for lo, hi in _runs(standing)
    )
    total = np.full((t_ns.shape[0], 3), np.nan)  # no sensor's force in the world: nothing to sum
    for i, f in enumerate(force_world.values()):
        total = np.asarray(f, dtype=np.float64) if i == 0 else total + f
    rows = np.flatnonzero(standing & np.all(np.isfinite(total), axis=1))
    t_s = (t_ns - t_ns[0]) * 1e-9
    ratio = _mean95(total[rows, 2] / weight, t_s[rows]) if rows.size >= BATCHES else None
    shear_world = total[rows, :2].mean(axis=0) if rows.size else np.full(2, np.nan)

    load: dict[str, Estimate95] = {}
    shear: dict[str, tuple[ShearError, ...]] = {}
    for s, w in wrench_sensor.items():
        e = expected_sensor[s]
        on = stance[s] & np.isfinite(w[:, 2]) & np.isfinite(e[:, 2]) & (e[:, 2] > 0.2 * weight)
        if on.sum() >= BATCHES:
            # Ratio of means, the mean residual linearised: (m - r e) / mean(e) has mean zero at the ratio.
            r = float(np.sum(w[on, 2]) / np.sum(e[on, 2]))
            load[s] = Estimate95(
                r, _mean95((w[on, 2] - r * e[on, 2]) / np.mean(e[on, 2]), t_s[on]).half_width
            )
        errs = []
        for ch in SHEAR_CHANNELS:
            j = SHEAR_CHANNELS.index(ch)
            res = w[:, j] - e[:, j]  # in swing the estimate is zero, or the response's decay of the stance
            use = (swing[s] | stance[s]) & np.isfinite(res) & np.isfinite(w[:, 2])
            x = np.column_stack([np.ones(int(use.sum())), w[use, 2]])
            coef, half = _regression95(x, res[use], t_s[use])
            offset, crosstalk = Estimate95(coef[0], half[0]), Estimate95(coef[1], half[1])
            errs.append(ShearError(ch, offset, crosstalk, _kind(offset, crosstalk, weight), int(use.sum())))
        shear[s] = tuple(errs)

    model_mass = None
    if (
        ratio is not None
        and load
        and all(abs(r.value - ratio.value) <= MODEL_AGREEMENT for r in load.values())
    ):
        model_mass = float(mass_kg * ratio.value)
    return StandingCheck(intervals, int(rows.size), ratio, shear_world, load, model_mass, shear)


def standing_from_estimate(
    est: Any,
    aligned: Any,
    responses: dict[str, SensorResponse] | None = None,
    base_position_world: F64 | None = None,
) -> StandingCheck:
    """The check on an estimated trial (``estimate.Estimates`` and the ``AlignedTrial`` it came from): the
    F/T readings in their sole frames (``Estimates.measured_ft_wrench_sole``) against the estimate, passed
    through each sensor's response in ``responses`` (none where it has no entry)."""
    from grf_audit.verdict.residuals import masks

    feet_down = np.ones(est.t_ns.shape[0], dtype=bool)
    for f in est.feet.values():
        feet_down &= np.asarray(f.contact, dtype=bool)
    standing = standing_frames(
        est.t_ns,
        aligned.dq_joints,
        aligned.imu_angular_velocity_imu,
        aligned.imu_specific_force_imu,
        feet_down & est.kinematics.valid,
        base_position_world,
    )
    force_world, wrench, expected, swing, stance = {}, {}, {}, {}, {}
    for s, foot in est.measured_ft_foot.items():
        w = est.measured_ft_wrench_sole[s]
        rot = est.kinematics.sole[foot].rotation_world
        force_world[s] = np.einsum("nij,nj->ni", rot, w[:, :3])
        wrench[s] = w
        r = (responses or {}).get(s)
        e = est.feet[foot].wrench_sole
        expected[s] = e if r is None else lowpass(est.t_ns, e, r.lowpass_hz, r.delay_s)
        swing[s], stance[s] = masks(est, foot)
    return standing_check(est.t_ns, standing, est.total_mass_kg, force_world, wrench, expected, swing, stance)


def _kind(offset: Estimate95, crosstalk: Estimate95, weight: float) -> str:
    # An offset matters above the swing trust floor (README, Known limits: 1.5 % of body weight).
    has_offset = offset.excludes_zero and abs(offset.value) > 0.015 * weight
    has_crosstalk = crosstalk.excludes_zero and abs(crosstalk.value) > CROSSTALK_MIN
    return {(True, True): "both", (True, False): "crosstalk", (False, True): "offset"}.get(
        (has_crosstalk, has_offset), "none"
    )


def _batches(t_s: F64) -> list[NDArray[np.intp]]:
    """Indices of the frames (times ``t_s``, ascending) in each of up to BATCHES contiguous spans of the
    trial, each at least BATCH_MIN_S long: a batch must outlast the residual's memory."""
    span = float(t_s[-1] - t_s[0]) if t_s.size else 0.0
    length = max(BATCH_MIN_S, span / BATCHES)
    which = np.floor((t_s - t_s[0]) / length).astype(np.int64) if t_s.size else np.zeros(0, np.int64)
    edges = np.flatnonzero(np.diff(which)) + 1
    return [b for b in np.split(np.arange(t_s.size), edges) if b.size]


def _mean95(x: F64, t_s: F64) -> Estimate95:
    """Mean and 95 % half-width from batch means of contiguous batches."""
    means = np.array([np.mean(x[b]) for b in _batches(t_s)])
    k = means.size
    if k < 2:
        return Estimate95(float(np.mean(x)), float("nan"))
    half = float(student_t.ppf(0.975, k - 1) * np.std(means, ddof=1) / np.sqrt(k))
    return Estimate95(float(np.mean(x)), half)


def _regression95(x: F64, y: F64, t_s: F64) -> tuple[F64, F64]:
    """Least-squares coefficients and 95 % half-widths, the scores summed per contiguous batch (a sandwich
    estimate robust to autocorrelation within a batch)."""
    batches = _batches(t_s)
    k = len(batches)
    if y.shape[0] < 2 * BATCHES or k < 3:
        return np.full(x.shape[1], np.nan), np.full(x.shape[1], np.nan)
    bread = np.linalg.pinv(x.T @ x)
    coef = bread @ (x.T @ y)
    e = y - x @ coef
    scores = np.array([x[b].T @ e[b] for b in batches])
    cov = bread @ (scores.T @ scores) @ bread * k / (k - 1)
    return coef, student_t.ppf(0.975, k - 1) * np.sqrt(np.diag(cov))


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[lo, hi) of the runs of True."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _num(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
