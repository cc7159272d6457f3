"""Sensor fault detection on the residuals of ``compare``.

Each detector looks at one sensor channel and returns findings (type, interval, magnitude, confidence). They
share one small interface and a registry (``DETECTORS``), so that a new fault type is a new class.

Thresholds come from the trial itself and from the estimate's claimed accuracy, never from one file:
- the residual's spread across windows (robust: median absolute deviation) measures how well the estimate
  follows a healthy channel on this trial;
- a floor, as a fraction of the channel's load scale (body weight for forces), says how far the estimate can be
  trusted at all in that condition: swing is exact up to the foot's inertia; single-support stance carries the
  model's error (the paper's model: 4-9 % of body weight RMS, feasibility notes).
A window is abnormal when its median residual exceeds both; runs of abnormal windows become findings.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter

from .compare import ChannelResidual

WINDOW_S = 0.5
K_SIGMA = 6.0  # window medians beyond this many robust deviations of the trial's own spread
# Trust floors (fraction of the channel's load scale); see module docstring.
FLOOR_SWING = 0.015
# "cross_check": sensor against sensor (crosscheck.py), no estimate in between: limited by the two sensors'
# own accuracy (a pressure array is the coarser of the two), not by the estimate's.
FLOOR_CROSS_CHECK = 0.01
FLOOR_STANCE = {"paper": 0.10, "centroidal": 0.04, "cross_check": FLOOR_CROSS_CHECK}
MIN_WINDOWS_FOR_SPREAD = 6
MIN_RELATIVE_LOAD = 0.5  # relative residuals only under at least half the load scale (the stance trust
# floor is a fraction of the load scale: at lighter loads a relative error says less than an absolute one)
MIN_FINDING_S = 1.0  # an offset must persist this long to be a finding (two windows)
ONSET_SEARCH_S = 1.5  # an offset's onset is searched this far before its first flagged window
MAX_BRIDGE_S = 4.0  # longest stretch without clean evidence bridged inside one offset finding
MERGE_GAP_S = 2.0  # two pieces of one offset this close, alike in size, are one finding
MIN_DROPOUT_S = 0.05
# A noise level or spike must also exceed this share of the load scale: the estimate's own fast error varies
# with the gait (impacts, harder gaits), and the trial's quiet windows alone understate it.
NOISE_FLOOR = 0.01
DELAY_SEGMENT_S = 2.0
DELAY_MIN_SEGMENTS = 2
DELAY_MAX_S = 0.1  # lags searched up to this
DELAY_MIN_S = 0.015  # the estimate's own timing is good to a few ms (its derivative windows span 31 ms)
DELAY_MIN_IMPROVEMENT = 0.3


@dataclass(frozen=True)
class Finding:
    sensor: str
    channel: str
    type: str  # bias | drift | gain | stuck | dropout | noise | spikes | saturation
    start_s: float  # seconds from the first message of the log
    end_s: float | None  # None: lasts to the end of the log
    magnitude: float
    unit: str
    confidence: float  # 0..1
    text: str
    # Median |residual| over the finding's observable frames, in the channel's unit: how much of the mismatch
    # this channel carries (compares findings of different types on one sensor). 0 where not applicable.
    evidence: float = 0.0


@dataclass(frozen=True)
class DetectionContext:
    start_ns: int  # the log's first message: origin of start_s / end_s
    end_ns: int
    model: str  # the estimator's model, which sets the stance trust floor


class Detector(Protocol):
    name: str

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]: ...


def _windows(t_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """Window index of every frame (fixed WINDOW_S windows from the first frame)."""
    return ((t_ns - t_ns[0]) // int(WINDOW_S * 1e9)).astype(np.int64)


def _runs(flags: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of ``flags``."""
    d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _to_s(t_ns: int, ctx: DetectionContext) -> float:
    return round((t_ns - ctx.start_ns) * 1e-9, 3)


def _end_s(t_ns: int, ctx: DetectionContext, last_t_ns: int) -> float | None:
    """None when the interval reaches the end of the trial (the fault has not ended)."""
    return None if t_ns >= last_t_ns else _to_s(t_ns, ctx)


class OffsetDetector:
    """Persistent mismatch between measured and expected: bias, drift or gain (scale) error.

    Per window and per condition (swing, stance), the median residual is compared with the trial's own
    window-to-window spread and the trust floor. The spread is taken from successive differences of the window
    medians, so that a step (the onset of a bias) does not inflate it. Flagged windows are merged; the
    interval's residual is then explained by the best of three models: a constant (bias), a constant plus a
    linear trend (drift), or a multiple of the expected value (gain). A non-constant model must halve the
    squared error to be chosen.
    """

    name = "offset"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = _windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        ratio = np.zeros(n_win)
        judged = np.zeros(n_win, dtype=bool)  # windows with anything observable in them
        stance_floor = FLOOR_STANCE.get(ctx.model, 0.1)
        # Three views of one residual: absolute in swing and in stance, and relative to the load in loaded
        # stance (a gain error is a constant fraction of the load, which the absolute view blurs across windows
        # of light and heavy load).
        with np.errstate(divide="ignore", invalid="ignore"):
            relative = ch.residual / ch.expected
        loaded = ch.stance & (np.abs(ch.expected) > MIN_RELATIVE_LOAD * ch.load_scale)
        swing_floor = FLOOR_CROSS_CHECK if ctx.model == "cross_check" else FLOOR_SWING
        views: tuple[tuple[NDArray[np.float64], NDArray[np.bool_], float], ...] = (
            (ch.residual, ch.swing, swing_floor * ch.load_scale),
            (ch.residual, ch.stance, stance_floor * ch.load_scale),
            (relative, loaded, stance_floor),
        )
        if ctx.model == "cross_check":
            # Sensor against sensor: the "expected" side is itself noisy, so selecting its loaded frames biases
            # the ratio; a scale mismatch under these loads shows in the absolute view anyway.
            views = views[:2]
        # Windows where the exact view (swing) clearly sees nothing: evidence that a fault is absent there.
        clean = np.zeros(n_win, dtype=bool)
        for k, (values, cond, floor) in enumerate(views):
            valid = cond & np.isfinite(values)
            med = _window_medians(values, win, valid, n_win)
            have = np.isfinite(med)
            judged |= have
            if not have.any():
                continue
            if k == 0:
                clean = have & (np.abs(np.nan_to_num(med)) < 0.5 * floor)
            # Too few windows say nothing about the spread (a short trial): the trust floor alone decides.
            spread = 0.0
            if have.sum() >= MIN_WINDOWS_FOR_SPREAD:
                spread = 1.4826 * float(np.median(np.abs(np.diff(med[have])))) / np.sqrt(2.0)
            thr = max(K_SIGMA * spread, floor)
            ratio = np.maximum(ratio, np.abs(np.nan_to_num(med)) / thr)
        flagged = ratio > 1.0
        # Bridge holes between flagged runs that hold no clean swing window (stance windows under the looser
        # stance floor say nothing against a small offset), up to MAX_BRIDGE_S.
        runs = _runs(flagged)
        for (_, a1), (b0, _) in zip(runs[:-1], runs[1:], strict=True):
            if (b0 - a1) * WINDOW_S <= MAX_BRIDGE_S and not clean[a1:b0].any():
                flagged[a1:b0] = True
        out = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in _runs(flagged):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            sel = (win >= w0) & (win < w1) & (ch.swing | ch.stance) & np.isfinite(ch.residual)
            if sel.sum() < 10:
                continue
            i0 = int(np.flatnonzero(win >= w0)[0])
            i1 = int(np.flatnonzero(win < w1)[-1])
            conf = float(
                np.clip(np.median(ratio[w0:w1][flagged[w0:w1] & (ratio[w0:w1] > 0)]) / 2.0, 0.0, 1.0)
            )
            # Nothing observable after the interval (the robot stands at the end): the fault has not been
            # seen to end, so it is reported as lasting to the end of the log.
            end_t = int(ch.t_ns[i1]) if judged[w1:].any() else last_t
            out.append(self._classify(ch, sel, int(ch.t_ns[i0]), end_t, last_t, conf, ctx))
        return out

    def _classify(self, ch: ChannelResidual, sel, t0: int, t1: int, last_t: int, conf: float, ctx) -> Finding:
        r = ch.residual[sel]
        e = ch.expected[sel]
        t = (ch.t_ns[sel] - t0) * 1e-9
        a = float(np.median(r))
        ss_bias = float(np.sum((r - np.mean(r)) ** 2)) + 1e-12
        x_drift = np.column_stack([np.ones_like(t), t])
        c_drift, *_ = np.linalg.lstsq(x_drift, r, rcond=None)
        ss_drift = float(np.sum((r - x_drift @ c_drift) ** 2))
        b_gain = float(e @ r / (e @ e)) if e @ e > 0 else 0.0
        ss_gain = float(np.sum((r - b_gain * e) ** 2))
        start_ns = t0
        if ss_gain < 0.5 * ss_bias and ss_gain <= ss_drift:
            ftype, mag, unit = "gain", 1.0 + b_gain, "1"
            text = f"{ch.sensor}.{ch.channel} reads {mag:.3f} x the estimate"
        elif ss_drift < 0.5 * ss_bias:
            ftype, mag, unit = "drift", float(c_drift[1]), f"{ch.unit}/s"
            # The drift began where its line crosses zero (it was too small to flag before).
            back = -float(c_drift[0]) / float(c_drift[1]) if c_drift[1] != 0 else 0.0
            start_ns = max(int(ch.t_ns[0]), t0 + int(min(back, 0.0) * 1e9))
            text = f"{ch.sensor}.{ch.channel} drifts {mag:+.3g} {unit}"
        else:
            ftype, mag, unit = "bias", a, ch.unit
            text = f"{ch.sensor}.{ch.channel} offset {a:+.3g} {ch.unit}"
        if ftype in ("bias", "gain"):
            start_ns = _refine_onset(ch, t0, a if ftype == "bias" else None, b_gain)
        return Finding(
            ch.sensor,
            ch.channel,
            ftype,
            _to_s(start_ns, ctx),
            _end_s(t1, ctx, last_t),
            float(mag),
            unit,
            round(conf, 3),
            text,
            float(np.median(np.abs(r))),
        )


def _refine_onset(ch: ChannelResidual, t0: int, bias: float | None, gain_b: float) -> int:
    """Least-squares change point of an offset near the first flagged window's start ``t0``.

    The windows only say in which half second the fault became visible; among the observable frames from
    ONSET_SEARCH_S before ``t0`` to one window after it, the onset t* minimises
    sum_{t < t*} r^2 + sum_{t >= t*} (r - model)^2, the model being the fitted offset or ``gain_b * expected``.
    """
    lo, hi = t0 - int(ONSET_SEARCH_S * 1e9), t0 + int(WINDOW_S * 1e9)
    idx = np.flatnonzero((ch.t_ns >= lo) & (ch.t_ns < hi) & (ch.swing | ch.stance) & np.isfinite(ch.residual))
    if idx.size < 20:
        return t0
    r = ch.residual[idx]
    model = np.full(r.shape, bias) if bias is not None else gain_b * ch.expected[idx]
    gain_from = (r - model) ** 2 - r**2  # what starting the fault at each frame changes in the squared error
    suffix = np.cumsum(gain_from[::-1])[::-1]  # the change if the fault starts at idx[k]
    k = int(np.argmin(suffix))
    return int(ch.t_ns[idx[k]]) if suffix[k] < 0 else t0


def _window_medians(x, win, valid, n_win) -> NDArray[np.float64]:
    med = np.full(n_win, np.nan)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return med
    w = win[idx]
    bounds = np.flatnonzero(np.diff(w)) + 1
    for seg in np.split(idx, bounds):
        if seg.size >= 10:
            med[win[seg[0]]] = np.median(x[seg])
    return med


class DropoutDetector:
    """Runs of missing or non-finite readings (the aligner leaves NaN where a stream has a gap)."""

    name = "dropout"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        bad = ~np.isfinite(ch.measured)
        out = []
        last_t = int(ch.t_ns[-1])
        for i0, i1 in _runs(bad):
            dur = (ch.t_ns[i1 - 1] - ch.t_ns[i0]) * 1e-9
            if dur < MIN_DROPOUT_S:
                continue
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "dropout",
                    _to_s(int(ch.t_ns[i0]), ctx),
                    _end_s(int(ch.t_ns[i1 - 1]), ctx, last_t),
                    round(float(dur), 3),
                    "s",
                    1.0,
                    f"{ch.sensor}.{ch.channel} gave no valid reading for {dur:.2f} s",
                )
            )
        return out


class StuckDetector:
    """A reading that stops changing while the estimate says it should change."""

    name = "stuck"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = _windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        stuck = np.zeros(n_win, dtype=bool)
        for i0, i1 in _segments(win):
            ok = np.isfinite(ch.measured[i0:i1])
            if ok.sum() < 10:
                continue
            m = ch.measured[i0:i1][ok]
            e = ch.expected[i0:i1]
            e = e[np.isfinite(e)]
            # A live sensor's noise never repeats one value for a whole window; a constant reading is stuck
            # unless the expected value is itself constant (a pressure point reading 0 in swing).
            stuck[win[i0]] = np.ptp(m) == 0.0 and e.size > 0 and np.ptp(e) > 0.005 * ch.load_scale
        out = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in _runs(stuck):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            i0 = int(np.flatnonzero(win >= w0)[0])
            i1 = int(np.flatnonzero(win < w1)[-1])
            value = float(ch.measured[i0])
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "stuck",
                    _to_s(int(ch.t_ns[i0]), ctx),
                    _end_s(int(ch.t_ns[i1]), ctx, last_t),
                    value,
                    ch.unit,
                    1.0,
                    f"{ch.sensor}.{ch.channel} stuck at {value:.4g} {ch.unit}",
                )
            )
        return out


class NoiseDetector:
    """Noise increase and spikes: the residual's fast part, windowed, against the trial's own typical level.

    Swing and stance are judged apart: in swing the residual's fast part is the sensor's own noise, in stance it
    also carries the estimate's (differentiated encoders), so each has its own typical level. The quiet fifth
    of the windows sets that level, so that a noise increase over most of the trial still shows.
    """

    name = "noise"
    MAX_SPIKE_SAMPLES = 3  # a spike is a short excursion; anything longer is an event, not a spike

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = _windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        floor = NOISE_FLOOR * ch.load_scale
        noisy = np.zeros(n_win, dtype=bool)
        quiet = np.zeros(n_win, dtype=bool)  # windows clearly at the typical level: evidence of no noise
        spike_flags = np.zeros(ch.t_ns.shape, dtype=bool)
        fast_all = np.full(ch.t_ns.shape, np.nan)
        typicals = []
        for cond in (ch.swing, ch.stance):
            fast = _fast_part(np.where(cond, ch.residual, np.nan))
            level = np.full(n_win, np.nan)
            for w0, w1 in _segments(win):
                v = fast[w0:w1]
                v = v[np.isfinite(v)]
                if v.size >= 10:
                    level[win[w0]] = 1.4826 * np.median(np.abs(v))
            have = np.isfinite(level)
            if have.sum() < 3:
                continue
            typical = float(np.percentile(level[have], 20))
            typicals.append(typical)
            noisy |= have & (np.nan_to_num(level) > max(4.0 * typical, floor))
            quiet |= have & (np.nan_to_num(level) < 2.0 * typical)
            big = np.abs(np.nan_to_num(fast)) > max(12.0 * typical, 5 * floor)
            for i0, i1 in _runs(big):
                if i1 - i0 <= self.MAX_SPIKE_SAMPLES:
                    spike_flags[i0:i1] = True
            fast_all = np.where(np.isfinite(fast), fast, fast_all)
        # One noise episode split by windows that say nothing (no usable frames, or in between levels).
        runs = _runs(noisy)
        for (_, a1), (b0, _) in zip(runs[:-1], runs[1:], strict=True):
            if (b0 - a1) * WINDOW_S <= MAX_BRIDGE_S and not quiet[a1:b0].any():
                noisy[a1:b0] = True
        out: list[Finding] = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in _runs(noisy):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            i0 = int(np.flatnonzero(win >= w0)[0])
            i1 = int(np.flatnonzero(win < w1)[-1])
            std = float(np.nanstd(fast_all[i0 : i1 + 1]))
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "noise",
                    _to_s(int(ch.t_ns[i0]), ctx),
                    _end_s(int(ch.t_ns[i1]), ctx, last_t),
                    round(std, 4),
                    ch.unit,
                    0.8,
                    f"{ch.sensor}.{ch.channel} noise {std:.3g} {ch.unit} (typical {min(typicals):.3g})",
                )
            )
        spikes = np.flatnonzero(spike_flags & ~noisy[win])
        if spikes.size >= 3:
            amp = float(np.median(np.abs(fast_all[spikes])))
            t0, t1 = int(ch.t_ns[spikes[0]]), int(ch.t_ns[spikes[-1]])
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "spikes",
                    _to_s(t0, ctx),
                    _end_s(t1, ctx, last_t),
                    round(amp, 3),
                    ch.unit,
                    0.7,
                    f"{ch.sensor}.{ch.channel}: {spikes.size} spikes of about {amp:.3g} {ch.unit}",
                )
            )
        return out


def _fast_part(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """``r`` minus its 9-sample running median: removes the slow model error, keeps noise and spikes.

    Filtered run by run of finite samples (a condition's frames come in runs of a few hundred), so that no
    window mixes two stances and no NaN enters the median.
    """
    out = np.full(r.shape, np.nan)
    for i0, i1 in _runs(np.isfinite(r)):
        seg = r[i0:i1]
        out[i0:i1] = seg - median_filter(seg, size=9, mode="nearest")
    return out


def _segments(win: NDArray[np.int64]) -> list[tuple[int, int]]:
    """[start, end) index ranges of each window (frames are in time order)."""
    bounds = np.flatnonzero(np.diff(win)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [win.size]])
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


class SaturationDetector:
    """Clipping: readings pile up on one exact value while the estimate goes beyond it.

    A clipped sensor outputs its extreme code over and over; a live one never repeats a value that often
    while the load it should see keeps rising past it. The candidate level is, per sign, the most repeated
    value among readings carrying load.
    """

    name = "saturation"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        m = ch.measured
        ok = np.isfinite(m)
        if ok.sum() < 50:
            return []
        out = []
        margin = 0.02 * ch.load_scale
        for sign in (1.0, -1.0):
            v = sign * m
            loaded = ok & (v > 0.01 * ch.load_scale)
            if loaded.sum() < 20:
                continue
            vals, counts = np.unique(v[loaded], return_counts=True)
            level = float(vals[np.argmax(counts)])
            at = loaded & (v == level)
            beyond = at & (sign * ch.expected > level + margin)
            if at.sum() >= max(20, 0.01 * ok.sum()) and beyond.sum() >= 0.3 * at.sum():
                idx = np.flatnonzero(at)
                out.append(
                    Finding(
                        ch.sensor,
                        ch.channel,
                        "saturation",
                        _to_s(int(ch.t_ns[idx[0]]), ctx),
                        _end_s(int(ch.t_ns[idx[-1]]), ctx, int(ch.t_ns[-1])),
                        sign * level,
                        ch.unit,
                        0.9,
                        f"{ch.sensor}.{ch.channel} clips at {sign * level:.4g} {ch.unit}",
                    )
                )
        return out


class DelayDetector:
    """A time offset: the sensor reads what the estimate said a little earlier.

    A channel that lags by tau reads x(t - tau). Per segment of DELAY_SEGMENT_S, the lag that best aligns the
    measured value with the expected one is searched on single-support stance frames, where the estimate is
    determined and varies with the gait; a segment is flagged when that lag is positive (sensors lag, they do
    not lead), at least DELAY_MIN_S and two samples, and removes most of the mismatch
    (DELAY_MIN_IMPROVEMENT of the squared error). Channels that barely change in stance (Fz in single
    support) carry little timing information there and are not judged.
    """

    name = "delay"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        if ch.t_ns.size < 200:
            return []
        dt = float(np.median(np.diff(ch.t_ns))) * 1e-9
        max_lag = max(2, int(round(DELAY_MAX_S / dt)))
        t = (ch.t_ns - ch.t_ns[0]) * 1e-9
        seg = (t // DELAY_SEGMENT_S).astype(np.int64)
        flagged = np.zeros(int(seg[-1]) + 1, dtype=bool)
        lag_s = np.full(flagged.size, np.nan)
        for i0, i1 in _segments(seg):
            use = ch.stance[i0:i1] & np.isfinite(ch.measured[i0:i1])
            if use.sum() < 100:
                continue
            m = ch.measured[i0:i1]

            def mse(lag: int, i0: int = i0, i1: int = i1, use=use, m=m) -> float:
                return _lagged_mse(ch.expected, m, use, i0, i1, lag)

            # Coarse search over non-negative lags, then refined around the best one.
            step = max(1, max_lag // 20)
            coarse = {lag: mse(lag) for lag in range(0, max_lag + 1, step)}
            best = min(coarse, key=lambda k: coarse[k])
            fine = {lag: mse(lag) for lag in range(max(0, best - step), min(max_lag, best + step) + 1)}
            best = min(fine, key=lambda k: fine[k])
            sse0, best_sse = coarse[0], fine[best]
            if not np.isfinite(sse0) or sse0 <= 0:
                continue
            k = seg[i0]
            lag_s[k] = best * dt
            flagged[k] = (
                best >= 2 and best * dt >= DELAY_MIN_S and best_sse < (1.0 - DELAY_MIN_IMPROVEMENT) * sse0
            )
        out = []
        last_t = int(ch.t_ns[-1])
        for s0, s1 in _runs(flagged):
            if s1 - s0 < DELAY_MIN_SEGMENTS:
                continue  # a lag persists; one segment can be a step (a bias's onset) that a shift mimics
            i0 = int(np.flatnonzero(seg >= s0)[0])
            i1 = int(np.flatnonzero(seg < s1)[-1])
            mag = float(np.nanmedian(lag_s[s0:s1]))
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "delay",
                    _to_s(int(ch.t_ns[i0]), ctx),
                    _end_s(int(ch.t_ns[i1]), ctx, last_t),
                    round(mag, 4),
                    "s",
                    0.8,
                    f"{ch.sensor}.{ch.channel} lags the estimate by {mag * 1e3:.0f} ms",
                )
            )
        return out


def _lagged_mse(expected, measured_seg, use, i0: int, i1: int, lag: int) -> float:
    """Variance of the mismatch of measured[i0:i1] against expected(t - lag), on ``use`` frames."""
    j0 = i0 - lag
    if j0 < 0:
        return float("inf")
    e = expected[j0 : i1 - lag]
    ok = use & np.isfinite(e)
    # Offset removed: a constant bias must not pass for a lag (a shifted gait-shaped signal can mimic a
    # constant over a segment), and a biased sensor's lag is still found.
    return float(np.var(measured_seg[ok] - e[ok])) if ok.sum() >= 100 else float("inf")


DETECTORS: dict[str, Detector] = {
    d.name: d
    for d in (
        OffsetDetector(),
        DelayDetector(),
        DropoutDetector(),
        StuckDetector(),
        NoiseDetector(),
        SaturationDetector(),
    )
}


def detect_all(channels: list[ChannelResidual], ctx: DetectionContext) -> list[Finding]:
    """Every detector on every channel, then the verdict-level clean-ups (see ``_consolidate``)."""
    findings: list[Finding] = []
    for ch in channels:
        found = [f for d in DETECTORS.values() for f in d.detect(ch, ctx)]
        # A stuck or saturated channel also disagrees with the estimate: report the cause, not the symptom.
        causes = [f for f in found if f.type in ("stuck", "saturation", "dropout", "delay")]
        if causes:
            found = [
                f for f in found if f.type not in ("bias", "drift", "gain") or not _overlaps_any(f, causes)
            ]
        findings.extend(found)
    kinds = {ch.sensor: ch.kind for ch in channels}
    n_channels = Counter(ch.sensor for ch in channels)
    return _consolidate(findings, kinds, n_channels)


def _overlaps_any(f: Finding, others: list[Finding]) -> bool:
    inf = float("inf")
    return any(
        f.start_s <= (o.end_s if o.end_s is not None else inf) and o.start_s <= (f.end_s or inf)
        for o in others
    )


def _consolidate(findings: list[Finding], kinds: dict[str, str], n_channels: dict[str, int]) -> list[Finding]:
    """Merge what is one fault seen several times.

    - A dropout on every channel of a sensor at once (its messages are missing) is one finding on ``all``.
    - One fault split in two by a stretch without evidence (windows with nothing observable, or stance windows
      under the looser stance floor) is one finding when the pieces agree in type, sign and size.
    - Pressure arrays: a single-point fault leaks a third of its size into the other points' observable
      estimates (four corners); keep, per overlapping group of one type, the channel with the largest magnitude
      when the others are at most half of it.
    """
    out: list[Finding] = []
    by_sensor: dict[str, list[Finding]] = {}
    for f in findings:
        by_sensor.setdefault(f.sensor, []).append(f)
    for sensor, fs in by_sensor.items():
        drops: dict[tuple[float, float | None], list[Finding]] = {}
        for f in fs:
            if f.type == "dropout":
                drops.setdefault((f.start_s, f.end_s), []).append(f)
        merged = [f for f in fs if f.type != "dropout"]
        for same in drops.values():
            if len({f.channel for f in same}) == n_channels[sensor] > 1:
                text = f"{sensor}: no valid reading for {same[0].magnitude:.2f} s"
                merged.append(replace(same[0], channel="all", text=text))
            else:
                merged.extend(same)
        merged = _merge_split(merged)
        if kinds.get(sensor) == "pressure":
            merged = _keep_dominant(merged)
        out.extend(merged)
    out.sort(key=lambda f: (f.sensor, f.start_s, f.channel, f.type))
    return out


def _merge_split(fs: list[Finding]) -> list[Finding]:
    fs = sorted(fs, key=lambda f: (f.channel, f.type, f.start_s))
    out: list[Finding] = []
    for f in fs:
        prev = out[-1] if out else None
        if (
            prev is not None
            and prev.type in ("bias", "gain", "drift")
            and (prev.channel, prev.type) == (f.channel, f.type)
            and prev.end_s is not None
            and f.start_s - prev.end_s <= MERGE_GAP_S
            and prev.magnitude * f.magnitude > 0
            and max(abs(prev.magnitude), abs(f.magnitude)) <= 1.5 * min(abs(prev.magnitude), abs(f.magnitude))
        ):
            out[-1] = replace(
                prev,
                end_s=f.end_s,
                magnitude=0.5 * (prev.magnitude + f.magnitude),
                confidence=max(prev.confidence, f.confidence),
            )
        else:
            out.append(f)
    return out


def _keep_dominant(fs: list[Finding]) -> list[Finding]:
    """Drop the leaks of a single-point pressure fault onto the other points (see ``_consolidate``)."""
    offsets = ("bias", "drift", "gain")
    keep = []
    for f in fs:
        if f.type in offsets:
            rivals = [g for g in fs if g is not f and g.type in offsets and _overlaps_any(g, [f])]
            if any(g.evidence > 2.0 * f.evidence for g in rivals):
                continue
        else:
            rivals = [g for g in fs if g is not f and g.type == f.type and _overlaps_any(g, [f])]
            if any(abs(g.magnitude) > 2.0 * abs(f.magnitude) for g in rivals):
                continue
        keep.append(f)
    return keep


def sensor_status(findings: list[Finding]) -> str:
    """ok | suspect | faulty for one sensor's findings."""
    if not findings:
        return "ok"
    if any(f.confidence >= 0.7 for f in findings):
        return "faulty"
    return "suspect"
