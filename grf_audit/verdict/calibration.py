"""In-situ calibration and model consistency, from the same observable comparisons the detectors use.

Calibration: per F/T channel, the offset and gain that best explain the readings by the estimate,
``measured = offset + gain * expected``. Swing pins the offset (the ground wrench is exactly zero there: the
expected reading is only the foot's own weight and inertia) and single-support stance pins the gain (the
whole load passes through the stance foot); the two conditions are solved together, so that a gain does not
leak into the offset through the foot's weight. Stance is not used for the offset: there the estimate carries
its model error, several newtons on the shear channels and the moments, which a joint fit over both phases
turned into offsets of that size with intervals a tenth of it.

Each 95 % interval is an error budget of two parts:
- statistical: batch means. The residuals are correlated in time (the model error follows the gait), so the
  fit is repeated on blocks of CALIBRATION_BLOCK_S and the spread of the block estimates, with a Student t on
  the number of blocks less one, gives the interval.
- systematic: how wrong the estimate's expected value itself may be on that channel, measured on the trial.
  Offset: the stance-pinned offset (the mean stance residual) disagrees with the swing-pinned one by the
  estimate's error under the body's load; the estimate's errors (a tilt of the base orientation, a mass or
  CoM error) grow with the vertical load they act on, so that disagreement, scaled by the ratio of the
  sensor's vertical load in swing (the foot's weight) to that in stance (the body's), bounds the estimate's
  error in swing; plus half the difference of the two halves of the trial's swing offsets (what does not stay
  put). A common tilt of the estimate moves both feet's swing offsets alike, so the two feet cannot be told
  apart from it; the stance disagreement sees it 50 times larger. Gain: the RMS of the stance residual around
  the fit relative to the RMS load it explains: the estimate's error on this channel could all be
  load-proportional, so the gain cannot be pinned more finely than that.
The parts add (a bound, not a spread). Where the interval is wider than the channel's trust floor (the swing
floor of its load scale for an offset, the model's stance floor for a gain) or too few blocks are observable,
the value is reported as not determined, with the reason, rather than as a narrow interval.

Drift: where a detector found a drift, or the swing offset changes linearly beyond its interval, the offset is
fitted as ``o0 + rate * (t - t0)`` from the block means of the swing residual (Student t on the blocks less
two), and the rate reported with its interval.

Model consistency: a URDF whose mass is off (cables, batteries, covers) shows in every force sensor at once. The
sum of all feet's measured vertical ground forces is observable in every phase (NOTES.md); its ratio to the
estimated total is the mass ratio the sensors see. Only a ratio that all F/T sensors share points at the model
rather than at one sensor.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from scipy import stats

from grf_audit.robot.config import RobotConfig
from grf_audit.verdict.findings import Finding
from grf_audit.verdict.floors import FLOORS
from grf_audit.verdict.residuals import FRAME_BLOCK, ChannelResidual, EstimateArrays

CALIBRATION_BLOCK_S = 2.0
DRIFT_BLOCK_S = 1.0  # a rate needs more points in time than an offset: about one swing per block
START_UP_S = 0.3  # the first frames carry the smoothers' start-up; not used for model checks
T_95 = 2.0  # two-sided 95 % for the mass ratio's block counts (within 15 % of a Student t from 5 blocks)
MASS_RATIO_TOLERANCE = 0.005  # beyond this, with a 95 % interval that excludes 1, the model's mass is off
MIN_GAIN_RANGE = 0.1  # a gain is fitted only where the expected value spans this much of the load scale
MIN_BLOCKS = 3  # fewer independent blocks give no interval at all
MIN_BLOCK_FRAMES = 50
MIN_DRIFT_BLOCK_FRAMES = 20


@dataclass(frozen=True)
class Drift:
    """A linearly changing offset: ``offset(t) = offset + rate * (t - since_s)``, times in s of the log."""

    rate: float  # channel unit per s
    rate_ci95: float | None  # half-width; None with too few blocks
    since_s: float
    blocks: int
    offset_at_since: float  # the line's value at since_s
    offset_at_since_ci95: float | None


@dataclass(frozen=True)
class ChannelCalibration:
    sensor: str
    channel: str
    unit: str
    offset: float  # in the channel's unit (with a drift: at ``from_s``)
    offset_ci95: float  # half-width of the whole budget (statistical + systematic); inf: no interval
    gain: float | None  # None where the channel's load does not vary enough to pin a gain
    gain_ci95: float | None
    blocks: int  # independent blocks the offset's interval rests on
    load_scale: float  # the channel's typical load, for the practical threshold
    from_s: float  # fitted from this time (s from the first frame): the onset of a finding, or 0
    offset_statistical_ci95: float = float("inf")
    offset_systematic: float = 0.0  # the estimate's own error bound in swing, channel unit
    gain_statistical_ci95: float | None = None
    gain_systematic: float | None = None
    offset_determined: bool = True
    gain_determined: bool = True
    reason: str | None = None  # why a value is not determined
    drift: Drift | None = None
    model: str = "centroidal"

    @property
    def determined(self) -> bool:
        return self.offset_determined and (self.gain is None or self.gain_determined)

    def needs_recalibration(self, model: str | None = None) -> bool:
        """Offset, gain or drift off beyond its whole interval (which holds the estimate's own error) and
        beyond what the estimate can vouch for (the trust floors), on a value the trial determines."""
        m = model or self.model
        off_bad = self.offset_determined and abs(self.offset) > (
            self.offset_ci95 + FLOORS.swing * self.load_scale
        )
        gain_bad = (
            self.gain is not None
            and self.gain_determined
            and abs(self.gain - 1.0) > (self.gain_ci95 or 0.0) + FLOORS.stance(m)
        )
        drift_bad = self.drift is not None and (
            self.drift.rate_ci95 is not None and abs(self.drift.rate) > self.drift.rate_ci95
        )
        return off_bad or gain_bad or drift_bad

    def advice(self, end_s: float | None = None) -> str | None:
        """What to do, in words, where something is off (None otherwise)."""
        u = self.unit.replace("*", "·")
        if (
            self.drift is not None
            and self.drift.rate_ci95 is not None
            and abs(self.drift.rate) > self.drift.rate_ci95
        ):
            return (
                f"recalibrate; drifting at {self.drift.rate:+.3g} ± {self.drift.rate_ci95:.2g} {u}/s "
                f"since {self.drift.since_s:.2f} s"
            )
        if not self.needs_recalibration():
            return None
        parts = []
        if self.offset_determined and abs(self.offset) > self.offset_ci95:
            parts.append(f"offset {self.offset:+.3g} ± {self.offset_ci95:.2g} {u}")
        if self.gain is not None and self.gain_determined and abs(self.gain - 1) > (self.gain_ci95 or 0.0):
            parts.append(f"gain × {self.gain:.3f} ± {self.gain_ci95:.2g}")
        return f"recalibrate {self.channel}: " + ", ".join(parts) + f" (since {self.from_s:.2f} s)"


@dataclass(frozen=True)
class MassConsistency:
    ratio: float  # measured total vertical force / estimated, observable frames
    ratio_ci95: float
    blocks: int

    @property
    def model_mass_off(self) -> bool:
        return abs(self.ratio - 1.0) > max(MASS_RATIO_TOLERANCE, 2 * self.ratio_ci95)


def _t95(k: int) -> float:
    """Two-sided 95 % Student t quantile for the mean of k block estimates (k - 1 degrees of freedom)."""
    return float(stats.t.ppf(0.975, k - 1))


def _solve(m_sw: float, e_sw: float, se: float, see: float, sm_e: float) -> tuple[float, float]:
    """Offset and gain from the swing mean condition ``mean_sw(m) = o + g mean_sw(e)`` and the stance
    orthogonality ``sum_st e (m - o - g e) = 0`` (sums over stance: se = sum e, see = sum e², sm_e = sum m e)."""
    # o = m_sw - g e_sw; sm_e - o se - g see = 0  ->  g (see - e_sw se) = sm_e - m_sw se
    den = see - e_sw * se
    g = (sm_e - m_sw * se) / den if den != 0 else 1.0
    return m_sw - g * e_sw, g


def _fit(
    m: np.ndarray, e: np.ndarray, sw: np.ndarray, st: np.ndarray, with_gain: bool
) -> tuple[float, float] | None:
    """Offset (swing-pinned) and gain (stance-pinned) of m = o + g e; g = 1 without ``with_gain``."""
    if sw.size == 0:
        return None
    m_sw, e_sw = float(np.mean(m[sw])), float(np.mean(e[sw]))
    if not with_gain or st.size == 0:
        return m_sw - e_sw, 1.0
    es = e[st]
    return _solve(m_sw, e_sw, float(np.sum(es)), float(np.dot(es, es)), float(np.dot(m[st], es)))


def _blocks(t_ns: np.ndarray, use: np.ndarray, block_s: float = CALIBRATION_BLOCK_S) -> list[np.ndarray]:
    """Indices of the ``use`` frames, per ``block_s`` block of the (sorted) clock, in order."""
    idx = np.flatnonzero(use)
    if not idx.size:
        return []
    # Each frame's block and the cuts between blocks, FRAME_BLOCK frames at a time (the whole trial's block
    # numbers were five temporaries of its length).
    cuts, last = [], None
    for a in range(0, idx.size, FRAME_BLOCK):
        block = ((t_ns[idx[a : a + FRAME_BLOCK]] - t_ns[0]) * 1e-9 // block_s).astype(np.int64)
        if last is not None and block[0] != last:
            cuts.append(np.array([a]))
        cuts.append(a + np.flatnonzero(np.diff(block)) + 1)
        last = block[-1]
    return np.split(idx, np.concatenate(cuts))


@dataclass(frozen=True)
class _Partial:
    """One channel's fit before the sensor's loads are known (``calibrate`` finishes it)."""

    cal: ChannelCalibration
    stance_disagreement: float  # |mean stance residual (gain 1) - swing-pinned offset|, channel unit
    halves: float  # half the difference of the two halves' swing offsets
    vertical_swing: float | None  # fz channel only: mean |expected| in swing and stance
    vertical_stance: float | None


def _fit_channel(
    ch: ChannelResidual, since_ns: int | None, drift_found: bool, min_frames: int, trend: bool = True
) -> _Partial | None:
    ok = np.isfinite(ch.measured) & np.isfinite(ch.expected)
    if since_ns is not None:
        ok &= ch.t_ns >= since_ns
    sw_mask, st_mask = ch.swing & ok, ch.stance & ok
    n_sw = int(sw_mask.sum())
    if n_sw + int(st_mask.sum()) < min_frames or n_sw == 0:
        return None
    m, e = ch.measured, ch.expected
    sw, st = np.flatnonzero(sw_mask), np.flatnonzero(st_mask)
    with_gain = bool(st.size) and bool(
        np.ptp(e[np.flatnonzero(sw_mask | st_mask)]) > MIN_GAIN_RANGE * ch.load_scale
    )
    fit = _fit(m, e, sw, st, with_gain)
    assert fit is not None
    o, g = fit
    # Batch means: each block's own fit (a block needs swing frames, and with a gain a loaded part too).
    ests = []
    for blk in _blocks(ch.t_ns, sw_mask | st_mask):
        bs = blk[sw_mask[blk]]
        bt = blk[st_mask[blk]]
        if bs.size < MIN_BLOCK_FRAMES or (with_gain and bt.size < MIN_BLOCK_FRAMES):
            continue
        f = _fit(m, e, bs, bt, with_gain)
        if f is not None:
            ests.append(f)
    k = len(ests)
    if k >= MIN_BLOCKS:
        arr = np.array(ests)
        o_stat, g_stat = (_t95(k) * arr.std(axis=0, ddof=1) / np.sqrt(k)).tolist()
    else:
        o_stat, g_stat = float("inf"), float("inf")
    # The stance-pinned offset with the gain at 1 (or at the fitted gain where one is fitted): its distance
    # from the swing-pinned one is the estimate's error under load.
    r_st = (m[st] - g * e[st]) if st.size else np.empty(0)
    disagreement = abs(float(np.mean(r_st)) - o) if r_st.size else 0.0
    half = sw.size // 2
    halves = (
        abs(float(np.mean(m[sw[:half]] - g * e[sw[:half]])) - float(np.mean(m[sw[half:]] - g * e[sw[half:]])))
        / 2
        if half >= MIN_BLOCK_FRAMES
        else 0.0
    )
    g_sys = None
    if with_gain:
        res = m[st] - o - g * e[st]
        g_sys = float(np.sqrt(np.mean(res * res)) / max(np.sqrt(np.mean(e[st] ** 2)), 1e-12))
    drift = _drift(ch, sw_mask, g, since_ns) if trend and (drift_found or k >= MIN_BLOCKS) else None
    from_s = 0.0 if since_ns is None else round((since_ns - int(ch.t_ns[0])) * 1e-9, 3)
    if not (drift_found or _significant_trend(drift, o_stat, ch, sw_mask)):
        drift = None
    elif drift is not None:
        # A drifting offset has no one value: the channel less its line is fitted again, so that the offset
        # (at the start of the fit) and its budget are those of the sensor without the drift.
        t_s = (ch.t_ns - ch.t_ns[0]) * 1e-9
        flat = replace(ch, measured=ch.measured - drift.rate * np.maximum(t_s - drift.since_s, 0.0))
        p = _fit_channel(flat, since_ns, False, min_frames, trend=False)
        if p is not None:
            return replace(p, cal=replace(p.cal, drift=drift))
    cal = ChannelCalibration(
        ch.sensor,
        ch.channel,
        ch.unit,
        o,
        o_stat,
        g if with_gain else None,
        None,
        k,
        ch.load_scale,
        from_s,
        offset_statistical_ci95=o_stat,
        gain_statistical_ci95=g_stat if with_gain else None,
        gain_systematic=g_sys,
        drift=drift,
    )
    v_sw = v_st = None
    if ch.channel == "fz":
        v_sw = float(np.mean(np.abs(e[sw])))
        v_st = float(np.mean(np.abs(e[st]))) if st.size else None
    return _Partial(cal, disagreement, halves, v_sw, v_st)


def _drift(ch: ChannelResidual, sw_mask: np.ndarray, g: float, since_ns: int | None) -> Drift | None:
    """Rate of the swing offset over time: a line through the DRIFT_BLOCK_S block means of the swing
    residual (each block one point: the residual is correlated within a swing), with a Student t on the
    blocks less two."""
    t, o = [], []
    for blk in _blocks(ch.t_ns, sw_mask, DRIFT_BLOCK_S):
        if blk.size >= MIN_DRIFT_BLOCK_FRAMES:
            t.append(float(np.mean((ch.t_ns[blk] - ch.t_ns[0]) * 1e-9)))
            o.append(float(np.mean(ch.measured[blk] - g * ch.expected[blk])))
    if len(t) < 3:
        return None
    tt, oo = np.array(t), np.array(o)
    t0 = 0.0 if since_ns is None else (since_ns - int(ch.t_ns[0])) * 1e-9
    x = tt - tt.mean()
    sxx = float(np.dot(x, x))
    if sxx <= 0:
        return None
    rate = float(np.dot(x, oo - oo.mean()) / sxx)
    k = len(t)
    o0 = float(oo.mean() + rate * (t0 - tt.mean()))
    ci = o0_ci = None
    if k >= 4:
        resid = oo - oo.mean() - rate * x
        s2 = float(np.dot(resid, resid) / (k - 2))
        tq = float(stats.t.ppf(0.975, k - 2))
        ci = tq * float(np.sqrt(s2 / sxx))
        o0_ci = tq * float(np.sqrt(s2 * (1.0 / k + (t0 - tt.mean()) ** 2 / sxx)))
    return Drift(rate, ci, round(t0, 3), k, o0, o0_ci)


def _significant_trend(d: Drift | None, o_ci: float, ch: ChannelResidual, sw_mask: np.ndarray) -> bool:
    """A trend the offset's interval cannot hold: the rate's interval excludes 0 and the change over the
    fitted span exceeds the offset's interval and the swing trust floor."""
    if d is None or d.rate_ci95 is None or not np.isfinite(o_ci):
        return False
    idx = np.flatnonzero(sw_mask)
    span = (int(ch.t_ns[idx[-1]]) - int(ch.t_ns[idx[0]])) * 1e-9
    change = abs(d.rate) * span
    return abs(d.rate) > d.rate_ci95 and change > max(2 * o_ci, FLOORS.swing * ch.load_scale)


def _finish(p: _Partial, share: float | None, model: str) -> ChannelCalibration:
    """The whole budget of one channel, ``share``: the estimate's error as a share of the vertical load it
    carries in swing (from its sensor's fz: stance disagreement scaled by the swing-to-stance load ratio)."""
    c = p.cal
    o_sys = p.halves + (p.stance_disagreement * share if share is not None else 0.0)
    o_ci = c.offset_statistical_ci95 + o_sys
    reasons = []
    off_det = True
    if c.blocks < MIN_BLOCKS:
        off_det = False
        reasons.append(f"only {c.blocks} blocks of {CALIBRATION_BLOCK_S:g} s with enough swing frames")
    elif o_ci > FLOORS.swing * c.load_scale:
        off_det = False
        reasons.append(
            f"offset interval ±{o_ci:.3g} wider than the swing trust floor {FLOORS.swing * c.load_scale:.3g}"
        )
    g_ci = None
    gain_det = True
    if c.gain is not None:
        g_ci = (c.gain_statistical_ci95 or 0.0) + (c.gain_systematic or 0.0)
        if not np.isfinite(g_ci) or g_ci > FLOORS.stance(model):
            gain_det = False
            reasons.append(
                f"the estimate's stance error is {100 * (c.gain_systematic or 0):.1f} % of the load it "
                f"explains: gain interval ±{g_ci:.3g} wider than the stance trust floor {FLOORS.stance(model):.3g}"
            )
    return replace(
        c,
        offset_ci95=o_ci,
        offset_systematic=o_sys,
        gain_ci95=g_ci,
        offset_determined=off_det,
        gain_determined=gain_det,
        reason="; ".join(reasons) or None,
        model=model,
    )


def calibrate_channel(
    ch: ChannelResidual,
    since_ns: int | None = None,
    min_frames: int = 200,
    drift_found: bool = False,
    model: str = "centroidal",
) -> ChannelCalibration | None:
    """One channel alone (without its sensor's fz for the systematic share: only the halves' part)."""
    p = _fit_channel(ch, since_ns, drift_found, min_frames)
    if p is None:
        return None
    share = None
    if p.vertical_swing is not None and p.vertical_stance:
        share = p.vertical_swing / p.vertical_stance
    return _finish(p, share, model)


def calibrate(
    channels: Iterable[ChannelResidual],
    onsets_ns: dict[tuple[str, str], int],
    drifts: set[tuple[str, str]] | None = None,
    model: str = "centroidal",
) -> list[ChannelCalibration]:
    """Calibration of every F/T channel (pressure points are judged through combinations, not calibrated).

    ``onsets_ns``: (sensor, channel) -> onset of the latest offset/gain finding on it, if any; ``drifts``:
    the channels with a drift finding. Each channel is fitted as it is read; the systematic part waits for
    its sensor's fz (the vertical loads in swing and stance).
    """
    parts: list[_Partial] = []
    drifts = drifts or set()
    for ch in channels:
        if ch.kind == "force_torque":
            key = (ch.sensor, ch.channel)
            p = _fit_channel(ch, onsets_ns.get(key), key in drifts, 200)
            if p is not None:
                parts.append(p)
        del ch  # before the next channel is read (a streamed audit reads each from disk)
    share: dict[str, float] = {}
    for p in parts:
        if p.vertical_swing is not None and p.vertical_stance:
            share[p.cal.sensor] = p.vertical_swing / p.vertical_stance
    return [_finish(p, share.get(p.cal.sensor), model) for p in parts]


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
    model: str = "centroidal",
) -> tuple[list[ChannelCalibration], MassConsistency | None]:
    """Per-channel offset/gain (fitted since the latest offset finding on that channel) and the model's mass
    consistency (on frames where no F/T sensor is under suspicion). ``start_ns`` / ``end_ns``: the log's span,
    the origin and the open end of the findings' times; ``model``: the estimator's (its stance trust floor
    decides whether a gain is determined)."""
    onsets: dict[tuple[str, str], int] = {}
    drifts: set[tuple[str, str]] = set()
    ft_names = {s.name for s in config.ft_sensors}
    suspicious = np.zeros(est.t_ns.shape, dtype=bool)
    for f in findings:
        f_start = start_ns + int(round(f.start_s * 1e9))
        if f.type in ("bias", "drift", "gain"):
            onsets[(f.sensor, f.channel)] = max(onsets.get((f.sensor, f.channel), f_start), f_start)
        if f.type == "drift":
            drifts.add((f.sensor, f.channel))
        if f.sensor in ft_names:
            f_end = end_ns if f.end_s is None else start_ns + int(round(f.end_s * 1e9))
            suspicious |= (est.t_ns >= f_start) & (est.t_ns <= f_end)
    calibration = calibrate(channels, onsets, drifts, model)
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
