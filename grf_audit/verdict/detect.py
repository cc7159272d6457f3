"""Sensor fault detection on the residuals of ``compare``.

Each detector looks at one sensor channel and returns findings (type, interval, magnitude, confidence). They
share one small interface and a registry (``DETECTORS``), so that a new fault type is a new class.

Thresholds come from the trial itself and from the estimate's claimed accuracy, never from one file:
- the residual's spread across windows (robust: median absolute deviation) measures how well the estimate
  follows a healthy channel on this trial;
- a floor, as a fraction of the channel's load scale (body weight for forces), says how far the estimate can be
  trusted at all in that condition: swing is exact up to the foot's inertia; single-support stance carries the
  model's error (the paper's model: 4-9 % of body weight RMS, feasibility notes).
A window is abnormal when its statistic (the median residual in swing and in stance, the relative residual
under load, the residual's projection on the expected load) exceeds both; runs of abnormal windows become
findings, placed frame by frame at their ends.
"""

from __future__ import annotations

import functools
import weakref
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter

from grf_audit.verdict.residuals import FRAME_BLOCK, ChannelResidual

WINDOW_S = 0.5
K_SIGMA = 6.0  # window medians beyond this many robust deviations of the trial's own spread
# Trust floors (fraction of the channel's load scale); see module docstring.
FLOOR_SWING = 0.015
# "cross_check": sensor against sensor (crosscheck.py), no estimate in between: limited by the two sensors'
# own accuracy (a pressure array is the coarser of the two), not by the estimate's.
FLOOR_CROSS_CHECK = 0.01
FLOOR_STANCE = {"paper": 0.10, "centroidal": 0.04, "cross_check": FLOOR_CROSS_CHECK}
MIN_WINDOWS_FOR_SPREAD = 6
MAX_CLIP_PASSES = 5  # re-estimations of the spread without the flagged windows (the set only grows: a cap)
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
FAST_MEDIAN_SIZE = 9  # samples of the running median that separates the fast part of a residual
# A noise level's typical value: a low percentile of the windows with enough frames for a steady robust
# estimate (MAD of 100 samples: about 10 %), not of every window (a short one can be quiet by chance).
TYPICAL_MIN_FRAMES = 100
TYPICAL_PERCENTILE = 2.0
LAG_CHUNK = 1 << 15  # frames of the lag search that share one way of computing it (see _segment_lagged_mse)
LAG_BLOCK = 1 << 13  # frames of the lag search computed at once: its (lags, frames) temporaries fit a cache
# Lag segments: one gait cycle or so, so that a delay of a few seconds spans two whole ones and a segment
# holds a single-support stance (100 frames at least).
DELAY_SEGMENT_S = 1.0
DELAY_MIN_SEGMENTS = 2
DELAY_MAX_S = 0.1  # lags searched up to this
DELAY_MIN_S = 0.015  # the estimate's own timing is good to a few ms (its derivative windows span 31 ms)
DELAY_MIN_IMPROVEMENT = 0.3


OFFSET_TYPES = ("bias", "drift", "gain")
# Faults whose wrong reading leaks into the other points of a pressure array like an offset does.
LEAKING_CAUSES = ("stuck", "saturation", "delay")
# A pressure point's offset finding is another point's leak when its stance residual is at most this share of
# that point's (a single-point fault leaks a third of itself on four corners; the other point's own estimate
# error follows the same load and adds to the fitted share, up to a half in simulation).
LEAK_MAX_SHARE = 0.75


@dataclass(frozen=True)
class _Kept:
    """What the leak test between pressure points needs of a channel (see ``_is_leak``)."""

    t_ns: NDArray[np.int64]
    residual: NDArray[np.float64]
    stance: NDArray[np.bool_]
    swing: NDArray[np.bool_]
    swing_floor: float
    stance_floor: float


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
    # Spikes only: the stamps of the spike frames (not in the report: for the cross-check of a foot's two
    # sensors, which tells an impact both see from a sensor's own glitches; crosscheck.drop_estimate_errors).
    spike_ns: tuple[int, ...] = ()


@dataclass(frozen=True)
class DetectionContext:
    start_ns: int  # the log's first message: origin of start_s / end_s
    end_ns: int
    model: str  # the estimator's model, which sets the stance trust floor


class Detector(Protocol):
    name: str

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]: ...


def _windows(t_ns: NDArray[np.int64]) -> NDArray[np.int32]:
    """Window index of every frame (fixed WINDOW_S windows from the first frame)."""
    return _bins(t_ns, int(WINDOW_S * 1e9))


def _median_step(t_ns: NDArray[np.int64]) -> np.float64:
    """``np.median(np.diff(t_ns))``, computed once per timeline: every channel of a trial shares its stamps,
    and two detectors per channel ask (the last timeline is remembered by reference, with its ends and length
    as a guard against one changed in place)."""
    key = (t_ns.shape, int(t_ns[0]), int(t_ns[-1])) if t_ns.size else None
    ref, known, step = _STEP
    if ref is not None and ref() is t_ns and known == key:
        return step
    step = np.median(np.diff(t_ns))
    _STEP[:] = [weakref.ref(t_ns), key, step]
    return step


_STEP: list = [None, None, None]  # weakref to the last timeline, its guard, its median step


def _bins(t_ns: NDArray[np.int64], width_ns: int) -> NDArray[np.int32]:
    """Index of every frame's bin of ``width_ns`` from the first frame: int32 (a trial of 0.5 s windows would
    need 34 years to overflow it), computed FRAME_BLOCK frames at a time (no int64 temporaries of the trial's
    length)."""
    out = np.empty(t_ns.shape, dtype=np.int32)
    t0 = t_ns[0] if t_ns.size else 0
    for a in range(0, t_ns.size, FRAME_BLOCK):
        out[a : a + FRAME_BLOCK] = (t_ns[a : a + FRAME_BLOCK] - t0) // width_ns
    return out


def _runs(flags: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of ``flags``."""
    f = np.asarray(flags, dtype=bool)
    if f.size == 0:
        return []
    # Edges from neighbouring flags (one byte a frame; a difference of int8 flags padded with ints was two
    # int64 arrays of the trial's length).
    starts = np.flatnonzero(f[1:] & ~f[:-1]) + 1
    ends = np.flatnonzero(f[:-1] & ~f[1:]) + 1
    if f[0]:
        starts = np.concatenate([np.zeros(1, dtype=starts.dtype), starts])
    if f[-1]:
        ends = np.concatenate([ends, np.full(1, f.size, dtype=ends.dtype)])
    return list(zip(starts, ends, strict=True))


def _to_s(t_ns: int, ctx: DetectionContext) -> float:
    return round((t_ns - ctx.start_ns) * 1e-9, 3)


def _end_s(t_ns: int, ctx: DetectionContext, last_t_ns: int) -> float | None:
    """None when the interval reaches the end of the trial (the fault has not ended)."""
    return None if t_ns >= last_t_ns else _to_s(t_ns, ctx)


@dataclass(frozen=True)
class _View:
    """One way of judging a channel's residual window by window (see ``OffsetDetector``)."""

    cond: NDArray[np.bool_]  # frames it looks at
    floor: float  # trust floor, in the statistic's unit
    kind: str = "median"  # "median": window median; "relative": median of residual / expected;
    # "projection": the residual's component along the expected value (see _window_stat)


def _window_stat(view: _View, r, e, win, n_win) -> NDArray[np.float64]:
    """Per window, the view's statistic of residual ``r`` against expected ``e`` (NaN: nothing to judge).

    "projection" is sum(r e) / sqrt(n sum(e^2)): the least-squares scale error of the window times the RMS of
    the expected value, i.e. the RMS of the part of the residual a gain error would explain, signed. A median
    averages a scale error away on a channel whose load changes sign within a window (the tipping torques); the
    projection does not, and on a channel of constant load it equals the window's mean residual.
    """
    if view.kind == "projection":
        ok = view.cond & np.isfinite(r) & np.isfinite(e)
        w, r_ok, e_ok = win[ok], r[ok], e[ok]
        n = np.bincount(w, minlength=n_win).astype(np.float64)
        re = np.bincount(w, weights=r_ok * e_ok, minlength=n_win)
        ee = np.bincount(w, weights=e_ok**2, minlength=n_win)
        with np.errstate(divide="ignore", invalid="ignore"):
            out = re / np.sqrt(n * ee)
        return np.where((n >= 10) & (ee > 0), out, np.nan)
    if view.kind == "relative":
        # Divided on the view's frames only (a whole-trial quotient is one more array of the trial's length).
        with np.errstate(divide="ignore", invalid="ignore"):
            q = r[view.cond] / e[view.cond]
        fin = np.isfinite(q)
        return _grouped_median(q[fin], win[view.cond][fin], n_win, 10)
    return _window_medians(r, win, view.cond & np.isfinite(r), n_win)


def _spread(stat: NDArray[np.float64], use: NDArray[np.bool_]) -> float:
    """Robust window-to-window spread of a view's statistic, from the successive differences of the windows
    that have one; only differences between two ``use`` windows count (a step or a fault is not spread)."""
    have = np.flatnonzero(np.isfinite(stat))
    d = np.diff(stat[have])
    d = d[use[have[:-1]] & use[have[1:]]]
    # Too few windows say nothing about the spread (a short trial): the trust floor alone decides.
    if d.size < MIN_WINDOWS_FOR_SPREAD - 1:
        return 0.0
    return 1.4826 * float(np.median(np.abs(d))) / np.sqrt(2.0)


def _excursions(stat: NDArray[np.float64], floor: float) -> NDArray[np.bool_]:
    """Windows in a run of at least two successive judged windows beyond the trust floor, all of one sign.

    Such a run is a candidate fault, not the trial's healthy spread: a scale error under a changing load
    steps from window to window and would otherwise inflate the spread that is to reveal it. An isolated
    window beyond the floor (an estimate's bad moment) stays in the spread.
    """
    have = np.flatnonzero(np.isfinite(stat))
    side = np.sign(stat[have]) * (np.abs(stat[have]) > floor)
    out = np.zeros(stat.shape, dtype=bool)
    for sgn in (1.0, -1.0):
        for i0, i1 in _runs(side == sgn):
            if i1 - i0 >= 2:
                out[have[i0:i1]] = True
    return out


class OffsetDetector:
    """Persistent mismatch between measured and expected: bias, drift or gain (scale) error.

    Per window and per view (median residual in swing and in stance, median relative residual under load,
    projection of the stance residual on the expected value), the statistic is compared with the trial's own
    window-to-window spread and the trust floor. The spread is taken from successive differences, so that a step
    (the onset of a bias) does not inflate it, and only between windows outside runs beyond the trust floor and
    not flagged: the spread is re-estimated without the flagged windows until the set stops growing (a fault
    that changes from window to window, a scale error under a changing load, would otherwise pass for the
    trial's healthy spread).
    Flagged windows are merged; the interval's residual is then explained by the best of three models: a
    constant (bias), a constant plus a linear trend (drift), or a multiple of the expected value (gain). A
    non-constant model must halve the squared error to be chosen.
    """

    name = "offset"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = _windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        stance_floor = FLOOR_STANCE.get(ctx.model, 0.1)
        # Views of one residual: absolute in swing and in stance; relative to the load in loaded stance (a gain
        # error is a constant fraction of the load, which the absolute view blurs across windows of light and
        # heavy load); and its projection on the load's shape in stance (see _window_stat).
        loaded = ch.stance & (np.abs(ch.expected) > MIN_RELATIVE_LOAD * ch.load_scale)
        swing_floor = FLOOR_CROSS_CHECK if ctx.model == "cross_check" else FLOOR_SWING
        views = [
            _View(ch.swing, swing_floor * ch.load_scale),
            _View(ch.stance, stance_floor * ch.load_scale),
        ]
        if ctx.model != "cross_check":
            # Sensor against sensor: the "expected" side is itself noisy, so selecting its loaded frames biases
            # the ratio; a scale mismatch under these loads shows in the absolute view anyway.
            views += [
                _View(loaded, stance_floor, "relative"),
                _View(ch.stance, stance_floor * ch.load_scale, "projection"),
            ]
        stats = [_window_stat(v, ch.residual, ch.expected, win, n_win) for v in views]
        judged = np.zeros(n_win, dtype=bool)  # windows with anything observable in them
        for st in stats:
            judged |= np.isfinite(st)
        # Windows where the exact view (swing) clearly sees nothing: evidence that a fault is absent there.
        clean = np.isfinite(stats[0]) & (np.abs(np.nan_to_num(stats[0])) < 0.5 * views[0].floor)
        flagged = np.zeros(n_win, dtype=bool)
        excursions = [_excursions(st, v.floor) for v, st in zip(views, stats, strict=True)]
        for _ in range(MAX_CLIP_PASSES):
            thrs = [
                max(K_SIGMA * _spread(st, ~flagged & ~exc), v.floor)
                for v, st, exc in zip(views, stats, excursions, strict=True)
            ]
            ratio = _ratio(stats, thrs, n_win)
            grown = flagged | (ratio > 1.0)
            if (grown == flagged).all():
                break
            flagged = grown
        # Bridge holes between flagged runs that hold no clean swing window (stance windows under the looser
        # stance floor say nothing against a small offset), up to MAX_BRIDGE_S.
        runs = _runs(flagged)
        for (_, a1), (b0, _) in zip(runs[:-1], runs[1:], strict=True):
            if (b0 - a1) * WINDOW_S <= MAX_BRIDGE_S and not clean[a1:b0].any():
                flagged[a1:b0] = True
        # A scale error is small where the load is (swing): its clean windows are what it predicts, not
        # evidence that it has ended. Runs one gain explains, gap included, are one finding.
        runs = _runs(flagged)
        k = 0
        while k + 1 < len(runs):
            (a0, a1), (b0, b1) = runs[k], runs[k + 1]
            if (b0 - a1) * WINDOW_S <= MAX_BRIDGE_S and _gain_explains(ch, win, a0, b1, views, thrs):
                runs[k : k + 2] = [(a0, b1)]
            else:
                k += 1
        # Nor has a scale error been seen to end while what follows the last run is what it predicts.
        if runs and runs[-1][1] < n_win and _gain_explains(ch, win, runs[-1][0], n_win, views, thrs):
            runs[-1] = (runs[-1][0], n_win)
        for a0, a1 in runs:
            flagged[a0:a1] = True
        out = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in _runs(flagged):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            # The run's observable frames, found within its own span of frames (a long faulty trial has many
            # runs: per-run work over the whole trial was most of its verdict's time).
            i0, i1 = _window_span(win, w0, w1)
            rows = _observable(ch, i0, i1 + 1)
            if rows.size < 10:
                continue
            beyond = ratio[w0:w1][flagged[w0:w1] & (ratio[w0:w1] > 0)]
            conf = float(np.clip(np.median(beyond) / 2.0, 0.0, 1.0))
            # Or as the view that sees the run most clearly does, over the run's windows it judged (two at
            # least): an offset as plain in swing (the exact view) is no less certain for the stance windows,
            # under their looser floor, that make up most of a walk.
            for st, thr in zip(stats, thrs, strict=True):
                seen = st[w0:w1][np.isfinite(st[w0:w1])]
                if seen.size >= 2:
                    conf = max(conf, float(np.clip(np.median(np.abs(seen)) / thr / 2.0, 0.0, 1.0)))
            # A drift grows: how far it has gone shows in its last windows, which the run's median
            # understates (a drift flagged from where it crossed the threshold is at half its size there).
            conf_grown = float(np.clip(np.median(beyond[-2:]) / 2.0, 0.0, 1.0))
            # Nothing observable after the interval (the robot stands at the end): the fault has not been
            # seen to end, so it is reported as lasting to the end of the log.
            end_t = last_t
            if judged[w1:].any():
                rows, i1 = _trim_end(ch, win, rows, w1)
                end_t = int(ch.t_ns[i1])
            out.append(self._classify(ch, rows, int(ch.t_ns[i0]), end_t, last_t, (conf, conf_grown), ctx))
        return out

    def _classify(
        self, ch: ChannelResidual, rows, t0: int, t1: int, last_t: int, confs: tuple[float, float], ctx
    ) -> Finding:
        """The run's type (bias, drift or gain), onset and size; ``confs``: its confidence as an offset, and
        as a drift (from its last windows)."""
        r = ch.residual[rows]
        a = float(np.median(r))
        ss_bias, ss_drift, ss_gain, b_gain, c_drift = _fits(ch, rows, t0, r)
        start_ns = t0
        conf = confs[0]
        if ss_gain < 0.5 * ss_bias and ss_gain <= ss_drift:
            ftype, mag, unit = "gain", 1.0 + b_gain, "1"
            text = f"{ch.sensor}.{ch.channel} reads {mag:.3f} x the estimate"
        elif ss_drift < 0.5 * ss_bias:
            ftype, mag, unit = "drift", float(c_drift[1]), f"{ch.unit}/s"
            # The drift began where its line crosses zero (it was too small to flag before).
            back = -float(c_drift[0]) / float(c_drift[1]) if c_drift[1] != 0 else 0.0
            start_ns = max(int(ch.t_ns[0]), t0 + int(min(back, 0.0) * 1e9))
            text = f"{ch.sensor}.{ch.channel} drifts {mag:+.3g} {unit}"
            conf = max(conf, confs[1])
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


def _window_span(win: NDArray[np.int32], w0: int, w1: int) -> tuple[int, int]:
    """First and last frame of windows [w0, w1) (``win`` ascending; the trial has frames past w0 and before
    w1)."""
    # Bounds of win's own type: a Python int would have the search cast all of win to int64 first.
    bounds = np.array([w0, w1], dtype=win.dtype)
    a, b = np.searchsorted(win, bounds, side="left")
    return int(a), int(b) - 1


def _observable(ch: ChannelResidual, a: int, b: int) -> NDArray[np.intp]:
    """Frames in [a, b) where the channel is observable (swing or single-support stance) and its residual
    finite, ascending."""
    part = slice(a, b)
    return a + np.flatnonzero((ch.swing[part] | ch.stance[part]) & np.isfinite(ch.residual[part]))


def _refine_onset(ch: ChannelResidual, t0: int, bias: float | None, gain_b: float) -> int:
    """Least-squares change point of an offset near the first flagged window's start ``t0``.

    The windows only say in which half second the fault became visible; among the observable frames from
    ONSET_SEARCH_S before ``t0`` to one window after it, the onset t* minimises
    sum_{t < t*} r^2 + sum_{t >= t*} (r - model)^2, the model being the fitted offset or ``gain_b * expected``.
    """
    lo, hi = t0 - int(ONSET_SEARCH_S * 1e9), t0 + int(WINDOW_S * 1e9)
    a, b = np.searchsorted(ch.t_ns, np.array([lo, hi], dtype=ch.t_ns.dtype), side="left")  # t in [lo, hi)
    idx = _observable(ch, int(a), int(b))
    if idx.size < 20:
        return t0
    r = ch.residual[idx]
    model = np.full(r.shape, bias) if bias is not None else gain_b * ch.expected[idx]
    gain_from = (r - model) ** 2 - r**2  # what starting the fault at each frame changes in the squared error
    suffix = np.cumsum(gain_from[::-1])[::-1]  # the change if the fault starts at idx[k]
    k = int(np.argmin(suffix))
    return int(ch.t_ns[idx[k]]) if suffix[k] < 0 else t0


def _trim_end(ch: ChannelResidual, win, rows, w1: int) -> tuple[NDArray[np.intp], int]:
    """The end of an offset that ends in its last flagged window (or the one after), frame by frame.

    The windows only say in which half second the fault was last visible; a window where it ended still
    carries part of it, and the frames after its end (zero residual) would pass for part of a drift or a bias
    that is not one. Among the observable frames of the run and of the next window, the end t* minimises
    sum_{t < t*} (r - mean)^2 + sum_{t >= t*} r^2, t* at or after the last window's start. ``rows``: the
    run's observable frames (ascending); returns those up to t* and the index of its last frame.
    """
    n0, n1 = _window_span(win, w1, w1 + 1)
    idx = np.concatenate([rows, _observable(ch, n0, n1 + 1)])  # the next window's frames come after the run's
    # The end is searched among the frames of the last two windows (a suffix of idx: windows ascend); the
    # running sums (np.cumsum's, in order) are carried to them block by block, not held for the whole run.
    p = int(np.searchsorted(idx, _window_span(win, w1 - 1, w1)[0], side="left"))
    if p == idx.size:
        k = idx.size - 1
    else:
        s1, s2 = _running_sums(ch.residual, idx, p)
        n = np.arange(p + 1, idx.size + 1)
        inside = s2 - s1**2 / n  # sum of squares about the mean of the first k+1 frames
        after = s2[-1] - s2  # sum of squares of the frames after k
        k = p + int(np.argmin(inside + after))
    return rows[: min(k + 1, rows.size)], int(idx[k])


def _running_sums(x: NDArray[np.float64], idx: NDArray[np.int64], p: int):
    """``np.cumsum(x[idx])`` and ``np.cumsum(x[idx] ** 2)`` from position p on, to the bit: the sums up to p
    are carried over blocks of FRAME_BLOCK positions (a cumulative sum adds in order, so a block continued
    from its carry gives the same numbers)."""
    c1 = c2 = None
    for a in range(0, p, FRAME_BLOCK):
        xb = x[idx[a : min(p, a + FRAME_BLOCK)]]
        c1, c2 = _cumsum_from(c1, xb)[-1], _cumsum_from(c2, xb**2)[-1]
    xb = x[idx[p:]]
    return _cumsum_from(c1, xb), _cumsum_from(c2, xb**2)


def _cumsum_from(carry: np.float64 | None, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The running sum of ``x`` continued from ``carry`` (None: from the start)."""
    if carry is None:
        return np.cumsum(x)
    return np.cumsum(np.concatenate([[carry], x]))[1:]


def _ratio(stats: list[NDArray[np.float64]], thrs: list[float], n_win: int) -> NDArray[np.float64]:
    """Per window, the largest |statistic| / threshold over the views (0 where no view judges)."""
    ratio = np.zeros(n_win)
    for st, thr in zip(stats, thrs, strict=True):
        ratio = np.maximum(ratio, np.abs(np.nan_to_num(st)) / thr)
    return ratio


def _fits(
    ch: ChannelResidual, rows, t0: int, r=None
) -> tuple[float, float, float, float, NDArray[np.float64]]:
    """Squared errors of the bias, drift and gain models of the residual r at frames ``rows`` (``r`` if given:
    ``ch.residual[rows]``; time in s from ``t0``), the gain model's scale error b (r = b e, e the expected
    value) and the drift model's coefficients.

    One model at a time, each reading what it needs of the frames and dropping it (an offset over most of a
    long trial has its frames' residual, and the drift's design matrix and solve, held at once; nothing
    more)."""
    if r is None:
        r = ch.residual[rows]
    tmp = r - np.mean(r)
    ss_bias = float(np.sum(np.square(tmp, out=tmp))) + 1e-12
    e = ch.expected[rows]
    b_gain = float(e @ r / (e @ e)) if e @ e > 0 else 0.0
    np.subtract(r, np.multiply(b_gain, e, out=tmp), out=tmp)
    ss_gain = float(np.sum(np.square(tmp, out=tmp)))
    del e, tmp
    x_drift = np.empty((r.shape[0], 2))  # np.column_stack([ones, t]), made in place
    x_drift[:, 0] = 1.0
    x_drift[:, 1] = (ch.t_ns[rows] - t0) * 1e-9
    c_drift, *_ = np.linalg.lstsq(x_drift, r, rcond=None)
    tmp = x_drift @ c_drift
    del x_drift
    ss_drift = float(np.sum(np.square(np.subtract(r, tmp, out=tmp), out=tmp)))
    return ss_bias, ss_drift, ss_gain, b_gain, c_drift


def _gain_explains(ch: ChannelResidual, win, w0: int, w1: int, views: list[_View], thrs: list[float]) -> bool:
    """Whether one scale error explains windows [w0, w1): it is the best model of their residual, and with it
    removed no window of any view is beyond that view's threshold (the gaps between flagged runs included)."""
    # Only windows [w0, w1) are judged: their frames alone, with the windows counted from w0.
    i0, i1 = _window_span(win, w0, w1)
    i1 += 1
    rows = _observable(ch, i0, i1)
    rows = rows[np.isfinite(ch.expected[rows])]
    if rows.size < 20:
        return False
    ss_bias, ss_drift, ss_gain, b, _ = _fits(ch, rows, int(ch.t_ns[rows[0]]))
    if not (ss_gain < 0.5 * ss_bias and ss_gain <= ss_drift):
        return False
    rest = ch.residual[i0:i1] - b * ch.expected[i0:i1]
    win_part = win[i0:i1] - w0
    for v, thr in zip(views, thrs, strict=True):
        part = _View(v.cond[i0:i1], v.floor, v.kind)
        st = _window_stat(part, rest, ch.expected[i0:i1], win_part, w1 - w0)
        if (np.abs(np.nan_to_num(st)) > thr).any():
            return False
    return True


def _window_medians(x, win, valid, n_win) -> NDArray[np.float64]:
    """Median of ``x`` over the ``valid`` frames of each window (NaN where fewer than 10)."""
    return _grouped_median(x[valid], win[valid], n_win, 10)


class DropoutDetector:
    """Runs of missing or non-finite readings (the aligner leaves NaN where a stream has a gap)."""

    name = "dropout"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        bad = ~np.isfinite(ch.measured)
        out = []
        last_t = int(ch.t_ns[-1])
        dt_ns = int(_median_step(ch.t_ns)) if ch.t_ns.size > 1 else 0
        for i0, i1 in _runs(bad):
            # From the first missing frame to the next valid one: n missing frames last n frame periods.
            dur = ((ch.t_ns[i1] if i1 < ch.t_ns.size else ch.t_ns[i1 - 1] + dt_ns) - ch.t_ns[i0]) * 1e-9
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
        starts = np.array([i0 for i0, _ in _segments(win)])
        m_lo, m_hi, m_n = _window_range(ch.measured, starts)
        e_lo, e_hi, e_n = _window_range(ch.expected, starts)
        # A live sensor's noise never repeats one value for a whole window; a constant reading is stuck
        # unless the expected value is itself constant (a pressure point reading 0 in swing).
        stuck = np.zeros(n_win, dtype=bool)
        stuck[win[starts]] = (m_n >= 10) & (m_hi == m_lo) & (e_n > 0) & (e_hi - e_lo > 0.005 * ch.load_scale)
        out = []
        last_t = int(ch.t_ns[-1])
        m = ch.measured
        last_i1 = -1
        for w0, w1 in _runs(stuck):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            i0, i1 = _window_span(win, w0, w1)
            value = float(m[i0])
            # The windows only say which half seconds were constant: the fault holds its value from the
            # first frame of that unbroken run to its last.
            before = m[:i0] != value
            after = m[i1 + 1 :] != value
            i0 = i0 - int(np.argmax(before[::-1])) if before.any() else 0
            i1 = i1 + int(np.argmax(after)) if after.any() else m.size - 1
            if i0 <= last_i1:
                # The previous finding's unbroken run (one value throughout): windows where the estimate
                # itself stood still (a pressure point in swing) split its windows in two runs.
                continue
            last_i1 = i1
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


def _window_range(x: NDArray[np.float64], starts: NDArray[np.int64]):
    """Per window (starting at frame indices ``starts``): min and max of the finite values, and their count."""
    ok = np.isfinite(x)
    lo = np.minimum.reduceat(np.where(ok, x, np.inf), starts)
    hi = np.maximum.reduceat(np.where(ok, x, -np.inf), starts)
    n = np.add.reduceat(ok.astype(np.int64), starts)
    return lo, hi, n


class NoiseDetector:
    """Noise increase and spikes: the residual's fast part, windowed, against the trial's own typical level.

    Swing and stance are judged apart: in swing the residual's fast part is the sensor's own noise, in stance it
    also carries the estimate's (differentiated encoders), so each has its own typical level. The quietest
    well-sampled windows set that level (TYPICAL_PERCENTILE of those with TYPICAL_MIN_FRAMES frames), so
    that a noise increase over most of the trial still shows.
    """

    name = "noise"
    MAX_SPIKE_SAMPLES = 3  # a spike is a short excursion; anything longer is an event, not a spike

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = _windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        floor = NOISE_FLOOR * ch.load_scale
        noisy = np.zeros(n_win, dtype=bool)
        spike_flags = np.zeros(ch.t_ns.shape, dtype=bool)
        fast_all = np.full(ch.t_ns.shape, np.nan)
        typicals = []
        for cond in (ch.swing, ch.stance):
            # The fast part on the condition's frames only (``_fast_part`` of the residual masked to them,
            # without the masked copy and its whole-trial output).
            idx = np.flatnonzero(cond & np.isfinite(ch.residual))
            fast = _fast_values(ch.residual[idx], idx)
            ok = np.isfinite(fast)
            at, fast_ok = (idx, fast) if ok.all() else (idx[ok], fast[ok])
            level = 1.4826 * _grouped_median(np.abs(fast_ok), win[at], n_win, 10)
            have = np.isfinite(level)
            if have.sum() < 3:
                continue
            # The typical level: the quietest well-sampled windows (a low percentile of those with at least
            # TYPICAL_MIN_FRAMES usable frames: a noise increase may cover most of a short trial).
            count = np.bincount(win[at], minlength=n_win)
            sampled = have & (count >= TYPICAL_MIN_FRAMES)
            typical = float(np.percentile(level[sampled if sampled.any() else have], TYPICAL_PERCENTILE))
            typicals.append(typical)
            noisy_here = have & (np.nan_to_num(level) > max(4.0 * typical, floor))
            # One noise episode split by windows that say nothing (no usable frames, or in between levels):
            # bridged unless a window between is clearly at this condition's typical level. Only this
            # condition's quiet windows count: the other's typical level may hide the noise (in stance the
            # estimate's own fast error is larger), which is no evidence that it stopped.
            quiet = have & (np.nan_to_num(level) < 2.0 * typical)
            runs = _runs(noisy_here)
            for (_, a1), (b0, _) in zip(runs[:-1], runs[1:], strict=True):
                if (b0 - a1) * WINDOW_S <= MAX_BRIDGE_S and not quiet[a1:b0].any():
                    noisy_here[a1:b0] = True
            noisy |= noisy_here
            big = np.zeros(ch.t_ns.shape, dtype=bool)
            big[idx] = np.abs(np.nan_to_num(fast)) > max(12.0 * typical, 5 * floor)
            for i0, i1 in _runs(big):
                if i1 - i0 <= self.MAX_SPIKE_SAMPLES:
                    spike_flags[i0:i1] = True
            fast_all[at] = fast_ok
            del idx, fast, ok, at, fast_ok, big
        out: list[Finding] = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in _runs(noisy):
            if (w1 - w0) * WINDOW_S < MIN_FINDING_S:
                continue
            i0, i1 = _window_span(win, w0, w1)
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
        # Not spikes: the big excursions of a noise episode, in its windows or the ones beside them (noise that
        # starts or ends inside a window leaves that window below the noisy level, its excursions as large).
        near_noisy = noisy.copy()
        near_noisy[1:] |= noisy[:-1]
        near_noisy[:-1] |= noisy[1:]
        spikes = np.flatnonzero(spike_flags & ~near_noisy[win])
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
                    spike_ns=tuple(ch.t_ns[spikes].tolist()),
                )
            )
        return out


def _fast_part(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """``r`` minus its 9-sample running median: removes the slow model error, keeps noise and spikes.

    Filtered run by run of finite samples (a condition's frames come in runs of a few hundred), so that no
    window mixes two stances and no NaN enters the median; each run's ends repeat its edge sample (the
    "nearest" mode of a median filter). One filter over all runs placed end to end, then the frames within
    half a filter of a run's edge (whose windows reached into the next run) are filtered again on their own.
    """
    out = np.full(r.shape, np.nan)
    idx = np.flatnonzero(np.isfinite(r))
    out[idx] = _fast_values(r[idx], idx)
    return out


def _fast_values(x: NDArray[np.float64], idx: NDArray[np.int64]) -> NDArray[np.float64]:
    """``_fast_part`` at the frames ``idx`` (ascending) of the finite samples ``x``, from those alone."""
    if idx.size == 0:
        return np.zeros(0)
    med = median_filter(x, size=FAST_MEDIAN_SIZE, mode="nearest")
    half = FAST_MEDIAN_SIZE // 2
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [idx.size]])
    # Frames of the joined array within half a filter of a run's start or end.
    near = np.zeros(idx.size, dtype=bool)
    for off in range(half):
        near[np.minimum(starts + off, idx.size - 1)] = True
        near[np.maximum(ends - 1 - off, 0)] = True
    k = np.flatnonzero(near)
    run = np.searchsorted(starts, k, side="right") - 1
    nb = np.clip(
        k[:, None] + np.arange(-half, half + 1)[None, :], starts[run][:, None], ends[run][:, None] - 1
    )
    med[k] = np.median(x[nb], axis=1)
    return np.subtract(x, med, out=med)


def _grouped_median(x: NDArray[np.float64], groups: NDArray[np.integer], n_groups: int, min_count: int):
    """Median of ``x`` (finite) per group index in [0, n_groups) (``groups`` ascending, as windows of frames in
    time order are), NaN where fewer than ``min_count``; the same numbers as ``np.median`` group by group.

    Many groups at once: one row per group (padded with +inf, which sorts last), sorted along the rows; whole
    groups of about FRAME_BLOCK values at a time, so that the padded rows stay that small.
    """
    out = np.full(n_groups, np.nan)
    if x.size == 0:
        return out
    counts = np.bincount(groups, minlength=n_groups)
    ends = np.cumsum(counts)
    starts = ends - counts
    g0 = 0
    while g0 < n_groups:
        g1 = min(n_groups, max(g0 + 1, int(np.searchsorted(ends, starts[g0] + FRAME_BLOCK, side="right"))))
        c = counts[g0:g1]
        f0, f1 = int(starts[g0]), int(ends[g1 - 1])
        ok = np.flatnonzero(c >= max(min_count, 1))
        if ok.size:
            g = groups[f0:f1] - g0
            rows = np.full((g1 - g0, int(c.max())), np.inf)
            rows[g, np.arange(f1 - f0) - (starts[g0:g1] - f0)[g]] = x[f0:f1]
            rows.sort(axis=1)
            out[g0 + ok] = 0.5 * (rows[ok, (c[ok] - 1) // 2] + rows[ok, c[ok] // 2])
        g0 = g1
    return out


def _segments(win: NDArray[np.int32]) -> list[tuple[int, int]]:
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
        swing_floor = FLOOR_SWING * ch.load_scale
        stance_floor = FLOOR_STANCE.get(ctx.model, 0.1) * ch.load_scale
        for sign in (1.0, -1.0):
            # sign * m and its comparisons, one sign at a time (-x is exact: v == level is m == -level).
            loaded = ok & (sign * m > 0.01 * ch.load_scale)
            if loaded.sum() < 20:
                continue
            level, repeats = _most_repeated(sign * m[loaded])
            if repeats < max(20, 0.01 * ok.sum()):
                continue  # at.sum() below is ``repeats``: no pile-up, no clip
            at = loaded & (m == sign * level)
            v_e = sign * ch.expected
            beyond = at & (v_e > level + margin)
            # A clipped sensor reads the truth below its ceiling: readings at the level where the load is
            # observed (swing, single-support stance) to be below it by more than the estimate's trust floor
            # there contradict a clip (a biased pressure point repeats its offset in the air).
            below = at & (
                (ch.swing & (v_e < level - swing_floor)) | (ch.stance & (v_e < level - stance_floor))
            )
            del v_e
            if (
                at.sum() >= max(20, 0.01 * ok.sum())
                and beyond.sum() >= 0.3 * at.sum()
                and below.sum() < beyond.sum()
            ):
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


def _most_repeated(v: NDArray[np.float64]) -> tuple[float, int]:
    """The value of ``v`` (finite) repeated most often and its count; of equally repeated ones the smallest,
    as ``np.unique(v, return_counts=True)`` and ``argmax`` give it, without their value and count arrays."""
    v.sort()
    first = np.flatnonzero(np.concatenate([[True], v[1:] != v[:-1]]))
    counts = np.diff(np.append(first, v.size))
    k = int(np.argmax(counts))
    return float(v[first[k]]), int(counts[k])


class DelayDetector:
    """A time offset: the sensor reads what the estimate said a little earlier.

    A channel that lags by tau reads x(t - tau). Per segment of DELAY_SEGMENT_S, the lag that best aligns the
    measured value with the expected one is searched on single-support stance frames, where the estimate is
    determined and varies with the gait; a segment is flagged when that lag is positive (sensors lag, they do
    not lead), at least DELAY_MIN_S and two samples, inside the searched range, and removes most of the mismatch
    (DELAY_MIN_IMPROVEMENT of the squared error). Channels that barely change in stance (Fz in single
    support) carry little timing information there and so are seldom flagged. DELAY_MIN_SEGMENTS successive
    flagged segments make a finding, at their median lag; its onset and end are then placed frame by frame
    (``_lag_change_points``).
    """

    name = "delay"

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        if ch.t_ns.size < 200:
            return []
        dt = float(_median_step(ch.t_ns)) * 1e-9
        max_lag = max(2, int(round(DELAY_MAX_S / dt)))
        seg = _bins(ch.t_ns, int(DELAY_SEGMENT_S * 1e9))
        n_seg = int(seg[-1]) + 1
        use = ch.stance & np.isfinite(ch.measured)
        count = np.bincount(seg[use], minlength=n_seg)
        idx = np.flatnonzero(use & (count >= 100)[seg])
        # Coarse search over non-negative lags, then refined around the best one; every segment at once.
        step = max(1, max_lag // 20)
        coarse = np.arange(0, max_lag + 1, step)
        mse = _segment_lagged_mse(ch.expected, ch.measured, idx, seg, n_seg, coarse[None, :])
        best_coarse = coarse[np.argmin(mse, axis=1)]
        lo = np.maximum(0, best_coarse - step)
        hi = np.minimum(max_lag, best_coarse + step)
        fine = lo[:, None] + np.arange(2 * step + 1)[None, :]  # per segment; beyond hi masked below
        fine_mse = _segment_lagged_mse(
            ch.expected, ch.measured, idx, seg, n_seg, np.minimum(fine, hi[:, None])
        )
        fine_mse = np.where(fine <= hi[:, None], fine_mse, np.inf)
        k_best = np.argmin(fine_mse, axis=1)
        lag_n = fine[np.arange(n_seg), k_best]
        best_sse = fine_mse[np.arange(n_seg), k_best]
        sse0 = mse[:, 0]
        judged = np.isfinite(sse0) & (sse0 > 0)
        # A lag at the edge of the searched range is no estimate (the fit would go on improving beyond it: a
        # scale error on a ramping load, not a shift).
        flagged = (
            judged
            & (lag_n >= 2)
            & (lag_n < max_lag)
            & (lag_n * dt >= DELAY_MIN_S)
            & (best_sse < (1.0 - DELAY_MIN_IMPROVEMENT) * sse0)
        )
        out = []
        last_t = int(ch.t_ns[-1])
        # Runs of flagged segments among the judged ones: a segment without stance frames says nothing.
        have = np.flatnonzero(judged)
        for r0, r1 in _runs(flagged[have]):
            if r1 - r0 < DELAY_MIN_SEGMENTS:
                continue  # a lag persists; one segment can be a step (a bias's onset) that a shift mimics
            s0, s1 = int(have[r0]), int(have[r1 - 1]) + 1
            lag = int(np.median(lag_n[have[r0:r1]]))
            i0, i1 = _window_span(seg, s0, s1)
            i1 += 1
            t0, t1 = _lag_change_points(ch, i0, i1, lag, int(DELAY_SEGMENT_S / dt))
            if not judged[s1:].any():
                t1 = last_t  # nothing judged after it: not seen to end
            mag = lag * dt
            out.append(
                Finding(
                    ch.sensor,
                    ch.channel,
                    "delay",
                    _to_s(t0, ctx),
                    _end_s(t1, ctx, last_t),
                    round(mag, 4),
                    "s",
                    0.8,
                    f"{ch.sensor}.{ch.channel} lags the estimate by {mag * 1e3:.0f} ms",
                )
            )
        return out


def _segment_lagged_mse(expected, measured, idx, seg, n_seg: int, lags) -> NDArray[np.float64]:
    """Per segment and lag, the variance of measured - expected(t - lag) over the frames ``idx`` of that
    segment where both are finite; ``lags`` (1, k) for all segments or (n_seg, k) per segment. inf where fewer
    than 100 frames count, or where the lag reaches before the first frame of the segment's frames.

    The offset is removed: a constant bias must not pass for a lag (a shifted gait-shaped signal can mimic a
    constant over a segment), and a biased sensor's lag is still found. Chunks of whole segments up to about
    LAG_CHUNK frames choose how (every shifted value finite: sums about the segment's mean reading; else the
    NaN-aware sums), and are computed LAG_BLOCK frames at a time (each segment's numbers are its own).
    """
    k = lags.shape[1]
    out = np.full((n_seg, k), np.inf)
    if idx.size == 0:
        return out
    s_of = seg[idx]
    bounds = np.flatnonzero(np.diff(s_of)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [idx.size]])
    lag_max = int(lags.max())
    c0 = 0
    while c0 < starts.size:
        c1 = _whole_segments(ends, c0, LAG_CHUNK, starts.size)
        lo_j = int(idx[starts[c0]]) - lag_max
        # Every shifted value exists: sums of d and d^2 about the segment's mean reading (the variance does not
        # change with a common shift, and the two sums cancel less).
        shifted = lo_j >= 0 and bool(np.isfinite(expected[lo_j : int(idx[ends[c1 - 1] - 1]) + 1]).all())
        b0 = c0
        while b0 < c1:
            b1 = min(c1, _whole_segments(ends, b0, LAG_BLOCK, starts.size))
            _lagged_mse_block(expected, measured, idx, s_of, starts, ends, b0, b1, lags, shifted, out)
            b0 = b1
        c0 = c1
    return out


def _whole_segments(ends: NDArray[np.int64], c0: int, frames: int, n: int) -> int:
    """End (exclusive) of the run of whole segments from c0 that holds about ``frames`` frames (one at
    least)."""
    c1 = int(np.searchsorted(ends, ends[c0 - 1] + frames if c0 else frames, side="right"))
    return min(n, max(c1, c0 + 1))


def _lagged_mse_block(expected, measured, idx, s_of, starts, ends, c0, c1, lags, shifted, out) -> None:
    """``_segment_lagged_mse`` of segments [c0, c1), into ``out``."""
    f0, f1 = int(starts[c0]), int(ends[c1 - 1])
    i = idx[f0:f1]
    g = s_of[f0:f1]
    rel = starts[c0:c1] - f0  # each segment's first row in the block
    segs = g[rel]
    if shifted:
        # Laid out (lags, frames): the elementwise steps run along the frames (a row of a few dozen lags per
        # frame made them loop overhead); a segment's sums over its frames are the same numbers in either
        # layout (reduceat adds a segment's values in one order whatever their strides).
        lag_t = lags.T if lags.shape[0] == 1 else np.take(lags.T, g, axis=1)
        n = np.diff(np.concatenate([rel, [i.size]])).astype(np.float64)[:, None]
        m = measured[i]
        ref = np.add.reduceat(m, rel) / n[:, 0]
        ref_at = ref[np.repeat(np.arange(rel.size), n[:, 0].astype(np.int64))]
        # d = (m - ref) - (expected(t - lag) - ref), in place.
        d = np.take(expected, i[None, :] - lag_t)
        d -= ref_at[None, :]
        m -= ref_at
        np.subtract(m[None, :], d, out=d)
        mean = np.add.reduceat(d, rel, axis=1).T / n
        np.multiply(d, d, out=d)
        var = np.maximum(np.add.reduceat(d, rel, axis=1).T / n - mean**2, 0.0)
        n = np.broadcast_to(n, var.shape)
    else:
        lag = lags if lags.shape[0] == 1 else lags[g]
        j = i[:, None] - lag
        d = measured[i][:, None] - np.where(j >= 0, expected[np.clip(j, 0, None)], np.nan)
        ok = np.isfinite(d)
        rows = np.repeat(np.arange(rel.size), np.diff(np.concatenate([rel, [i.size]])))
        n = np.add.reduceat(ok.astype(np.float64), rel, axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.add.reduceat(np.where(ok, d, 0.0), rel, axis=0) / n
            var = np.add.reduceat(np.where(ok, d - mean[rows], 0.0) ** 2, rel, axis=0) / n
    first = i[rel]
    reach = (first[:, None] - (lags if lags.shape[0] == 1 else lags[segs])) >= 0
    out[segs] = np.where((n >= 100) & reach, var, np.inf)


def _lag_change_points(ch: ChannelResidual, i0: int, i1: int, lag: int, reach: int) -> tuple[int, int]:
    """Onset and end (ns) of a lag found on frames [i0, i1), placed where the lagged fit starts and stops
    being the better one.

    The segments only say which of them carried the lag. On the observable frames (swing and stance), the
    improvement of each frame's squared mismatch when the expected value is shifted by ``lag`` is d(t)
    (negative where the sensor does not lag: shifting then hurts); the onset is the frame t* within ``reach``
    frames of i0 that maximises the sum of d over [t*, i0 + reach), the end the one within ``reach`` of i1 that
    maximises the sum over [i1 - reach, end). Each side's offset is removed first, as in the lag search.
    """
    n = ch.t_ns.size
    lo, hi = max(lag, i0 - reach), min(n, i1 + reach)
    obs = (ch.swing | ch.stance)[lo:hi] & np.isfinite(ch.measured[lo:hi])
    e_now, e_then = ch.expected[lo:hi], ch.expected[lo - lag : hi - lag]
    obs &= np.isfinite(e_now) & np.isfinite(e_then)
    m = ch.measured[lo:hi]
    if obs.sum() < 20:
        return int(ch.t_ns[i0]), int(ch.t_ns[i1 - 1])
    r0 = m - e_now
    r1 = m - e_then
    r0 = r0 - np.median(r0[obs])
    r1 = r1 - np.median(r1[obs])
    d = np.where(obs, r0**2 - r1**2, 0.0)
    # Onset: among frames [lo, i0 + reach), the start of the suffix with the largest sum.
    a_hi = min(hi, i0 + reach) - lo
    head = d[:a_hi]
    suffix = np.cumsum(head[::-1])[::-1]
    onset = lo + int(np.argmax(np.where(obs[:a_hi], suffix, -np.inf)))
    # End: among frames [i1 - reach, hi), the end of the prefix with the largest sum.
    b_lo = max(0, i1 - reach - lo)
    tail = d[b_lo:]
    prefix = np.cumsum(tail)
    end = lo + b_lo + int(np.argmax(np.where(obs[b_lo:], prefix, -np.inf)))
    return int(ch.t_ns[onset]), int(ch.t_ns[max(end, onset)])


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


@runtime_checkable
class ChannelSequence(Protocol):
    """Channels that can be read again by position (a list, or a streaming audit's stored channels)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> ChannelResidual: ...


@dataclass(frozen=True)
class ChannelFindings:
    """What the detectors found on one channel (before the verdict-level clean-ups of ``detect_all``)."""

    sensor: str
    channel: str
    kind: str
    findings: list[Finding]
    leak_candidate: bool  # a pressure channel with an offset finding: its residual joins the leak test


def channel_findings(ch: ChannelResidual, ctx: DetectionContext) -> ChannelFindings:
    """Every detector on one channel. Channels are independent here, so they may be run anywhere, in any
    order (``detect_all``'s ``done``)."""
    found = found0 = _stuck_or_clipped([f for d in DETECTORS.values() for f in d.detect(ch, ctx)], ch, ctx)
    # A stuck or saturated channel also disagrees with the estimate: report the cause, not the symptom.
    causes = [f for f in found if f.type in ("stuck", "saturation", "dropout", "delay")]
    if causes:
        found = [f for f in found if f.type not in ("bias", "drift", "gain") or not _overlaps_any(f, causes)]
    # For the leak test between the array's points (_keep_dominant): channels with an offset finding.
    leak = ch.kind == "pressure" and any(f.type in OFFSET_TYPES + LEAKING_CAUSES for f in found0)
    return ChannelFindings(ch.sensor, ch.channel, ch.kind, found, leak)


def _stuck_or_clipped(found: list[Finding], ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
    """One explanation where a stuck finding and a saturation finding of the channel share their value, and
    one finding for a clip seen at both ends of the channel's range.

    A reading stuck at v makes v its most repeated value, and the estimate soon goes beyond it: the
    saturation detector's evidence. A clip held through a long, steady load (standing on the foot) reads
    one value for seconds: the stuck detector's. Which it is shows outside the stuck runs: a clip also piles
    up at v there (each time the load passes it), a stuck reading does not. So the saturation finding is kept,
    and the stuck ones at its value dropped, when the readings at v outside those stuck runs alone are a
    pile-up (the saturation detector's count); else the saturation finding is dropped. A reading stuck at
    exactly -v beside a clip at v is the clip's other end (a range symmetric about zero), not a stuck
    sensor."""
    clips = [f for f in found if f.type == "saturation"]
    if not clips:
        return found
    drop: set[int] = set()
    for c in clips:
        if c.magnitude != 0:
            drop.update(id(f) for f in found if f.type == "stuck" and f.magnitude == -c.magnitude)
        stucks = [f for f in found if f.type == "stuck" and f.magnitude == c.magnitude]
        if not stucks:
            continue
        at = np.flatnonzero(ch.measured == c.magnitude)
        t_s = np.round((ch.t_ns[at] - ctx.start_ns) * 1e-9, 3)  # as findings place their ends (_to_s)
        inside = np.zeros(at.size, dtype=bool)
        for k in stucks:
            inside |= (t_s >= k.start_s) & (t_s <= until_s(k))
        pile_up = max(20, 0.01 * int(np.isfinite(ch.measured).sum()))
        explained = stucks if (~inside).sum() >= pile_up else [c]
        drop.update(id(f) for f in explained)
    kept = [f for f in found if id(f) not in drop]
    return _one_clip(kept)


def _one_clip(found: list[Finding]) -> list[Finding]:
    """A channel clipped at both ends of its range (one per sign, from ``SaturationDetector``) is one fault:
    one finding over both intervals, its magnitude the larger level."""
    clips = [f for f in found if f.type == "saturation"]
    if len(clips) < 2:
        return found
    lo, hi = sorted(clips, key=lambda f: f.magnitude)  # one per sign
    end = None if lo.end_s is None or hi.end_s is None else max(lo.end_s, hi.end_s)
    both = replace(
        hi if abs(hi.magnitude) >= abs(lo.magnitude) else lo,
        start_s=min(lo.start_s, hi.start_s),
        end_s=end,
        magnitude=max(abs(lo.magnitude), abs(hi.magnitude)),
        text=f"{hi.sensor}.{hi.channel} clips at {lo.magnitude:.4g} and {hi.magnitude:+.4g} {hi.unit}",
    )
    first = found.index(clips[0])
    rest = [f for f in found if f.type != "saturation"]
    return rest[:first] + [both] + rest[first:]


def detect_all(
    channels: Iterable[ChannelResidual],
    ctx: DetectionContext,
    done: Mapping[int, ChannelFindings] | None = None,
) -> list[Finding]:
    """Every detector on every channel, then the verdict-level clean-ups (see ``_consolidate``). Channels
    are visited once, in order (a streaming audit reads each from disk when it is reached); a
    ``ChannelSequence`` is read again where the leak test needs a residual, instead of holding it.
    ``done``: ``channel_findings`` of some channels (by position) computed elsewhere, e.g. by another process
    (channels must then be a ``ChannelSequence``; those channels are not read here)."""
    findings: list[Finding] = []
    kinds: dict[str, str] = {}
    n_channels: Counter[str] = Counter()
    residuals = _Residuals()
    again = channels if isinstance(channels, ChannelSequence) else None
    if done and again is None:
        raise ValueError("detect_all: results computed elsewhere need channels readable by position")
    if again is not None:
        visits: Iterable[tuple[int, ChannelResidual | None]] = (
            (i, None if done and i in done else again[i]) for i in range(len(again))
        )
    else:
        visits = enumerate(channels)
    for i, ch in visits:
        if ch is None:  # found elsewhere
            assert done is not None
            res = done[i]
        else:
            res = channel_findings(ch, ctx)
        kinds[res.sensor] = res.kind
        n_channels[res.sensor] += 1
        findings.extend(res.findings)
        if res.leak_candidate:
            key = (res.sensor, res.channel)
            if again is None:
                assert ch is not None
                residuals.keep(key, _kept(ch, ctx.model))
            else:
                residuals.read_again(key, functools.partial(_kept_at, again, i, ctx.model))
        del ch  # before the next channel is read
    return _consolidate(findings, kinds, n_channels, residuals, ctx.start_ns)


def _kept(ch: ChannelResidual, model: str) -> _Kept:
    return _Kept(
        ch.t_ns,
        ch.residual,
        ch.stance,
        ch.swing,
        FLOOR_SWING * ch.load_scale,
        FLOOR_STANCE.get(model, 0.1) * ch.load_scale,
    )


def _kept_at(channels: ChannelSequence, i: int, model: str) -> _Kept:
    return _kept(channels[i], model)


class _Residuals:
    """What the leak test needs of the channels with an offset finding, by (sensor, channel): held, or read
    again when asked and only the last two so read kept (a streamed audit of a long trial then holds two
    residuals, not one per such channel)."""

    RECENT = 2  # the leak test compares two channels at a time

    def __init__(self) -> None:
        self._held: dict[tuple[str, str], _Kept] = {}
        self._loaders: dict[tuple[str, str], Callable[[], _Kept]] = {}
        self._recent: dict[tuple[str, str], _Kept] = {}  # least recently used first

    def keep(self, key: tuple[str, str], kept: _Kept) -> None:
        self._held[key] = kept

    def read_again(self, key: tuple[str, str], loader: Callable[[], _Kept]) -> None:
        self._loaders[key] = loader

    def get(self, key: tuple[str, str]) -> _Kept | None:
        if key in self._held:
            return self._held[key]
        if key not in self._loaders:
            return None
        kept = self._recent.pop(key, None)
        if kept is None:
            while len(self._recent) >= self.RECENT:
                self._recent.pop(next(iter(self._recent)))
            kept = self._loaders[key]()
        self._recent[key] = kept
        return kept


def until_s(f: Finding) -> float:
    """The finding's end, s: ``end_s``, or infinity while it lasts to the end of the log (None)."""
    return float("inf") if f.end_s is None else f.end_s


def _overlaps_any(f: Finding, others: list[Finding]) -> bool:
    return any(f.start_s <= until_s(o) and o.start_s <= until_s(f) for o in others)


def _consolidate(
    findings: list[Finding],
    kinds: dict[str, str],
    n_channels: dict[str, int],
    residuals: _Residuals | None = None,
    start_ns: int = 0,
) -> list[Finding]:
    """Merge what is one fault seen several times.

    - A dropout on every channel of a sensor at once (its messages are missing) is one finding on ``all``.
    - One fault split in two by a stretch without evidence (windows with nothing observable, or stance windows
      under the looser stance floor; a segment whose lag is not significant) is one finding when the pieces
      agree in type, sign and size (offsets, delays).
    - Offset findings of one channel that overlap in time are one offset: the longest is kept.
    - Pressure arrays: a single-point fault leaks a share of its size (a third, four corners) into the other
      points' observable estimates: an offset finding whose stance residual is mostly a fraction of an
      overlapping finding's residual is that finding's leak (``_is_leak``); for the other types, keep per
      overlapping group of one type the channel with the largest magnitude when the others are at most half
      of it, and drop a delay inside another point's clearly longer one (``_is_delay_leak``).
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
        merged = _one_offset_at_a_time(_merge_split(merged))
        if kinds.get(sensor) == "pressure":
            merged = _keep_dominant(merged, residuals or _Residuals(), start_ns)
        out.extend(merged)
    out.sort(key=lambda f: (f.sensor, f.start_s, f.channel, f.type))
    return out


def _one_offset_at_a_time(fs: list[Finding]) -> list[Finding]:
    """Of the offset findings (bias, drift, gain) of one channel that overlap in time, the longest: one channel
    reads one offset at a time, and a fault's onset inside a window can leave a short piece of it that fits
    another model (a gain on a rising load looks like a steep drift over half a second)."""
    drop: set[int] = set()
    offsets = [f for f in fs if f.type in OFFSET_TYPES]
    for f in offsets:
        for g in offsets:
            longer = until_s(g) - g.start_s > until_s(f) - f.start_s
            if g is not f and g.channel == f.channel and _overlaps_any(f, [g]) and longer:
                drop.add(id(f))
    return [f for f in fs if id(f) not in drop]


def _merge_split(fs: list[Finding]) -> list[Finding]:
    fs = sorted(fs, key=lambda f: (f.channel, f.type, f.start_s))
    out: list[Finding] = []
    for f in fs:
        prev = out[-1] if out else None
        if (
            prev is not None
            and prev.type in OFFSET_TYPES + ("delay",)
            and (prev.channel, prev.type) == (f.channel, f.type)
            and prev.end_s is not None
            and f.start_s - prev.end_s <= MERGE_GAP_S
            and prev.magnitude * f.magnitude > 0
            and max(abs(prev.magnitude), abs(f.magnitude)) <= 1.5 * min(abs(prev.magnitude), abs(f.magnitude))
        ):
            out[-1] = replace(
                prev,
                end_s=None if f.end_s is None else max(prev.end_s, f.end_s),
                magnitude=0.5 * (prev.magnitude + f.magnitude),
                confidence=max(prev.confidence, f.confidence),
            )
        else:
            out.append(f)
    return out


def _keep_dominant(fs: list[Finding], residuals: _Residuals, start_ns: int) -> list[Finding]:
    """Drop the leaks of a single-point pressure fault onto the other points (see ``_consolidate``)."""
    keep = []
    for f in fs:
        if f.type in OFFSET_TYPES:
            rivals = [
                g
                for g in fs
                if g is not f
                and g.channel != f.channel
                and g.type in OFFSET_TYPES + LEAKING_CAUSES
                and _overlaps_any(g, [f])
            ]
            if any(_is_leak(f, g, residuals, start_ns) for g in rivals):
                continue
        else:
            rivals = [g for g in fs if g is not f and g.type == f.type and _overlaps_any(g, [f])]
            if any(abs(g.magnitude) > 2.0 * abs(f.magnitude) for g in rivals):
                continue
            if f.type == "delay" and any(_is_delay_leak(f, g) for g in rivals):
                continue
        keep.append(f)
    return keep


# A leaked lag is a blend of the late point's and the other point's own zero lag: this much shorter at least.
DELAY_LEAK_RATIO = 1.25


def _is_delay_leak(f: Finding, g: Finding) -> bool:
    """Whether delay finding ``f`` is the leak of another point's delay ``g``: a late point's reading mixes into
    the other points' observable estimates in stance, where their lag search finds a shorter lag, only within
    the late point's own interval (a whole array that lags shows one lag on every point, and is kept)."""
    inside = g.start_s <= f.start_s and until_s(g) >= until_s(f)
    return inside and abs(g.magnitude) >= DELAY_LEAK_RATIO * abs(f.magnitude)


def _is_leak(f: Finding, g: Finding, residuals: _Residuals, start_ns: int) -> bool:
    """Whether offset finding ``f`` is the leak of ``g`` (an offset, or a stuck, clipped or late point) onto
    another point of the same array.

    A fault on one point shows on another point's observable residual in stance as a fixed multiple of its
    own (the projection's off-diagonal share), and not at all in swing, where each point is compared directly.
    So, over their common interval: in stance ``f``'s residual is a least-squares multiple c of ``g``'s with
    |c| <= LEAK_MAX_SHARE, and what remains of it once that multiple is removed is within the stance trust
    floor in every window (nothing of its own would have been flagged); and in swing ``f`` shows nothing (its
    median within half the swing floor; a real fault on that point, a bias, would show there). Without the
    residuals, the larger evidence wins (twice as large).
    """
    a = residuals.get((f.sensor, f.channel))
    b = residuals.get((g.sensor, g.channel))
    if a is None or b is None:
        return g.evidence > 2.0 * f.evidence
    lo = max(f.start_s, g.start_s)
    hi = min(until_s(f), until_s(g))
    t = (a.t_ns - start_ns) * 1e-9
    during = (t >= lo) & (t <= hi) & np.isfinite(a.residual) & np.isfinite(b.residual)
    sel = during & a.stance
    if sel.sum() < 50:
        return g.evidence > 2.0 * f.evidence
    x, y = b.residual[sel], a.residual[sel]
    if x @ x <= 0:
        return False
    c = float(x @ y / (x @ x))
    if abs(c) > LEAK_MAX_SHARE:
        return False
    win = _windows(a.t_ns)[sel]
    rest = _grouped_median(y - c * x, win - win[0], int(win[-1] - win[0]) + 1, 10)
    if (np.abs(np.nan_to_num(rest)) >= a.stance_floor).any():
        return False
    swing = during & a.swing
    return swing.sum() < 10 or abs(float(np.median(a.residual[swing]))) < 0.5 * a.swing_floor


def sensor_status(findings: list[Finding]) -> str:
    """ok | suspect | faulty for one sensor's findings."""
    if not findings:
        return "ok"
    if any(f.confidence >= 0.7 for f in findings):
        return "faulty"
    return "suspect"
