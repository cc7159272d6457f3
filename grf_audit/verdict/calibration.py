"""In-situ calibration and model consistency, from the same observable comparisons the detectors use.

Calibration: per F/T channel, the offset and gain that best explain the readings by the estimate,
``measured = offset + gain * expected``, fitted on the observable frames (swing, where the expected load is
only the foot's inertia, pins the offset; single-support stance pins the gain). The residuals are correlated
in time (the model error follows the gait), so confidence intervals come from batch means: the fit is repeated
on independent blocks of CALIBRATION_BLOCK_S and the spread of the block estimates gives the interval.

Model consistency: a URDF whose mass is off (cables, batteries, covers) shows in every force sensor at once. The
sum of all feet's measured vertical ground forces is observable in every phase (NOTES.md); its ratio to the
estimated total is the mass ratio the sensors see. Only a ratio that all F/T sensors share points at the model
rather than at one sensor.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from grf_audit.robot.config import RobotConfig
from grf_audit.verdict.findings import Finding
from grf_audit.verdict.floors import FLOORS
from grf_audit.verdict.residuals import FRAME_BLOCK, ChannelResidual, EstimateArrays

CALIBRATION_BLOCK_S = 2.0
START_UP_S = 0.3  # the first frames carry the smoothers' start-up; not used for model checks
T_95 = 2.0  # two-sided 95 % for the block counts we see (a Student t with >= 5 blocks is within 15 % of it)
MASS_RATIO_TOLERANCE = 0.005  # beyond this, with a 95 % interval that excludes 1, the model's mass is off
MIN_GAIN_RANGE = 0.1  # a gain is fitted only where the expected value spans this much of the load scale


@dataclass(frozen=True)
class ChannelCalibration:
    sensor: str
    channel: str
    unit: str
    offset: float  # in the channel's unit
    offset_ci95: float  # half-width
    gain: float | None  # None where the channel's load does not vary enough to pin a gain
    gain_ci95: float | None
    blocks: int  # independent blocks the interval rests on
    load_scale: float  # the channel's typical load, for the practical threshold
    from_s: float  # fitted from this time (s from the first frame): the onset of a finding, or 0

    def needs_recalibration(self, model: str) -> bool:
        """Offset or gain off beyond its own interval and beyond what the estimate can vouch for.

        The intervals measure noise only; the estimate's own systematic error (about the detectors' trust floors:
        the swing floor of the load scale for an offset, the model's stance floor for a gain) comes on top, so that
        an estimator artefact is not sent to the workshop as a sensor calibration.
        """
        off_bad = abs(self.offset) > 2 * self.offset_ci95 + FLOORS.swing * self.load_scale
        gain_trust = FLOORS.stance(model)
        gain_bad = self.gain is not None and abs(self.gain - 1.0) > 2 * (self.gain_ci95 or 0.0) + gain_trust
        return off_bad or gain_bad


@dataclass(frozen=True)
class MassConsistency:
    ratio: float  # measured total vertical force / estimated, observable frames
    ratio_ci95: float
    blocks: int

    @property
    def model_mass_off(self) -> bool:
        return abs(self.ratio - 1.0) > max(MASS_RATIO_TOLERANCE, 2 * self.ratio_ci95)


def _fit(m: np.ndarray, e: np.ndarray, with_gain: bool) -> tuple[float, float]:
    """Least-squares offset and gain of m = o + g e (g fixed to 1 without ``with_gain``)."""
    if not with_gain:
        return float(np.mean(m - e)), 1.0
    return _fit_gain(_design(e), m)


def _design(e: np.ndarray) -> np.ndarray:
    """The columns [1, e] of the fit (as ``np.column_stack([np.ones_like(e), e])``)."""
    x = np.empty((e.shape[0], 2))
    x[:, 0] = 1.0
    x[:, 1] = e
    return x


def _fit_gain(x: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    (o, g), *_ = np.linalg.lstsq(x, m, rcond=None)
    return float(o), float(g)


def _blocks(t_ns: np.ndarray, use: np.ndarray) -> list[np.ndarray]:
    """Indices of the ``use`` frames, per CALIBRATION_BLOCK_S block of the (sorted) clock, in order."""
    idx = np.flatnonzero(use)
    if not idx.size:
        return []
    # Each frame's block and the cuts between blocks, FRAME_BLOCK frames at a time (the whole trial's block
    # numbers were five temporaries of its length).
    cuts, last = [], None
    for a in range(0, idx.size, FRAME_BLOCK):
        block = ((t_ns[idx[a : a + FRAME_BLOCK]] - t_ns[0]) * 1e-9 // CALIBRATION_BLOCK_S).astype(np.int64)
        if last is not None and block[0] != last:
            cuts.append(np.array([a]))
        cuts.append(a + np.flatnonzero(np.diff(block)) + 1)
        last = block[-1]
    return np.split(idx, np.concatenate(cuts))


def calibrate_channel(
    ch: ChannelResidual, since_ns: int | None = None, min_frames: int = 200
) -> ChannelCalibration | None:
    """Offset and gain of one channel with 95 % intervals, or None when too little is observable.

    ``since_ns``: fit only from then on (the onset of a finding), so that the numbers describe the sensor as it
    is now rather than an average over before and after a fault.
    """
    use = (ch.swing | ch.stance) & np.isfinite(ch.measured) & np.isfinite(ch.expected)
    if since_ns is not None:
        use &= ch.t_ns >= since_ns
    if use.sum() < min_frames:
        return None
    with_gain = bool(np.ptp(ch.expected[use]) > MIN_GAIN_RANGE * ch.load_scale)
    # The whole fit's design matrix made straight from the channel (no copy of its expected values held
    # beside it through the solve: a long trial's fit is the calibration's largest step).
    if with_gain:
        o, g = _fit_gain(_design(ch.expected[use]), ch.measured[use])
    else:
        o, g = _fit(ch.measured[use], ch.expected[use], False)
    ests = []
    for sel in _blocks(ch.t_ns, use):
        # With a gain, a block needs both a low and a loaded part for its gain to mean anything.
        if sel.size >= 50 and (
            not with_gain or np.ptp(ch.expected[sel]) > 0.5 * MIN_GAIN_RANGE * ch.load_scale
        ):
            ests.append(_fit(ch.measured[sel], ch.expected[sel], with_gain))
    if len(ests) >= 3:
        arr = np.array(ests)
        o_ci, g_ci = (T_95 * arr.std(axis=0, ddof=1) / np.sqrt(len(arr))).tolist()
    else:
        o_ci, g_ci = float("inf"), float("inf")
    from_s = 0.0 if since_ns is None else round((since_ns - int(ch.t_ns[0])) * 1e-9, 3)
    return ChannelCalibration(
        ch.sensor,
        ch.channel,
        ch.unit,
        o,
        o_ci,
        g if with_gain else None,
        g_ci if with_gain else None,
        len(ests),
        ch.load_scale,
        from_s,
    )


def calibrate(
    channels: Iterable[ChannelResidual], onsets_ns: dict[tuple[str, str], int]
) -> list[ChannelCalibration]:
    """Calibration of every F/T channel (pressure points are judged through combinations, not calibrated).

    ``onsets_ns``: (sensor, channel) -> onset of the latest offset/gain finding on it, if any.
    """
    out = []
    for ch in channels:
        if ch.kind == "force_torque":
            c = calibrate_channel(ch, onsets_ns.get((ch.sensor, ch.channel)))
            if c is not None:
                out.append(c)
        del ch  # before the next channel is read (a streamed audit reads each from disk)
    return out


def mass_consistency(
    t_ns: np.ndarray, measured_fz_sum: np.ndarray, estimated_fz_sum: np.ndarray, valid: np.ndarray
) -> MassConsistency | None:
    """Ratio of the measured to the estimated total vertical ground force (all feet), with a 95 % interval."""
    use = valid & np.isfinite(measured_fz_sum) & np.isfinite(estimated_fz_sum) & (estimated_fz_sum > 0)
    if use.sum() < 200:
        return None
    ratio = float(np.sum(measured_fz_sum[use]) / np.sum(estimated_fz_sum[use]))
    per = [
        np.sum(measured_fz_sum[sel]) / np.sum(estimated_fz_sum[sel])
        for sel in _blocks(t_ns, use)
        if sel.size >= 50
    ]
    ci = float(T_95 * np.std(per, ddof=1) / np.sqrt(len(per))) if len(per) >= 3 else float("inf")
    return MassConsistency(ratio, ci, len(per))


def calibrate_trial(
    start_ns: int,
    end_ns: int,
    config: RobotConfig,
    est: EstimateArrays,
    channels: Iterable[ChannelResidual],
    findings: list[Finding],
) -> tuple[list[ChannelCalibration], MassConsistency | None]:
    """Per-channel offset/gain (fitted since the latest offset finding on that channel) and the model's mass
    consistency (on frames where no F/T sensor is under suspicion). ``start_ns`` / ``end_ns``: the log's span,
    the origin and the open end of the findings' times."""
    onsets: dict[tuple[str, str], int] = {}
    ft_names = {s.name for s in config.ft_sensors}
    suspicious = np.zeros(est.t_ns.shape, dtype=bool)
    for f in findings:
        f_start = start_ns + int(round(f.start_s * 1e9))
        if f.type in ("bias", "drift", "gain"):
            onsets[(f.sensor, f.channel)] = max(onsets.get((f.sensor, f.channel), f_start), f_start)
        if f.sensor in ft_names:
            f_end = end_ns if f.end_s is None else start_ns + int(round(f.end_s * 1e9))
            suspicious |= (est.t_ns >= f_start) & (est.t_ns <= f_end)
    calibration = calibrate(channels, onsets)
    ft_present = set(est.measured_ft_wrench_sole)
    if {s.foot for s in config.ft_sensors if s.name in ft_present} != set(config.feet):
        return calibration, None  # the sum over all feet needs a sensor on every foot
    measured = np.zeros(est.t_ns.shape)  # the sensors' Fz summed as sum() adds them (0 + the first, ...)
    for s in config.ft_sensors:
        if s.name in ft_present:
            measured += est.measured_ft_wrench_sole[s.name][:, 2]
    settled = est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)
    valid = settled & ~suspicious
    return calibration, mass_consistency(est.t_ns, measured, est.total_force_world[:, 2], valid)
