"""Persistent mismatch between measured and expected: bias, drift or gain (scale) error.

Thresholds come from the trial itself and from the estimate's claimed accuracy, never from one file:
- the residual's spread across windows (robust: median absolute deviation) measures how well the estimate
  follows a healthy channel on this trial;
- a trust floor (floors.py) says how far the estimate can be trusted at all in that condition.
A window is abnormal when its statistic (the median residual in swing and in stance, the relative residual
under load, the residual's projection on the expected load) exceeds both; runs of abnormal windows become
findings, placed frame by frame at their ends.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import WINDOW_S, bridge, grouped_median, runs, window_span, windows
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.floors import CROSS_CHECK_KIND, FLOORS, TrustFloors, channel_floors
from grf_audit.verdict.residuals import FRAME_BLOCK, ChannelResidual
from grf_audit.verdict.response import lowpass

Rows = NDArray[np.intp]
# Time constants of a low-passed reading's filter read before a run's first frame to follow what its memory
# carries into the run (exp(-10): under 1e-4 of it is left out; 0.53 s at 3 Hz).
MEMORY_TIME_CONSTANTS = 10.0
Mask = NDArray[np.bool_]
WinIndex = NDArray[np.int32]  # each frame's window


@dataclass(frozen=True)
class _View:
    """One way of judging a channel's residual window by window."""

    cond: Mask  # frames it looks at
    floor: float  # trust floor, in the statistic's unit
    kind: str = "median"  # "median": window median; "relative": median of residual / expected;
    # "projection": the residual's component along the expected value (see _window_stat)


@dataclass(frozen=True, kw_only=True)
class OffsetDetector(Detector):
    """Per window and per view (median residual in swing and in stance, median relative residual under load,
    projection of the stance residual on the expected value), the statistic is compared with the trial's own
    window-to-window spread and the trust floor. The spread is taken from successive differences, so that a step
    (the onset of a bias) does not inflate it, and only between windows outside runs beyond the trust floor and
    not flagged: the spread is re-estimated without the flagged windows until the set stops growing (a fault
    that changes from window to window, a scale error under a changing load, would otherwise pass for the
    trial's healthy spread). A window beyond its threshold also flags the successive windows of its view
    beyond the trust floor and of its sign around it (hysteresis: a drift is beyond the spread only at its end).
    Flagged windows are merged; the interval's residual is then explained by the best of three models: a
    constant (bias), a constant plus a linear trend (drift), or a multiple of the expected value (gain). A
    non-constant model must halve the squared error to be chosen; a drift, the error left beside the share of
    the load that the estimate misses (``_trend_explains``).
    """

    emits = (FindingType.BIAS, FindingType.DRIFT, FindingType.GAIN)

    floors: TrustFloors = FLOORS
    k_sigma: float = 6.0  # window statistics beyond this many robust deviations of the trial's own spread
    min_windows_for_spread: int = 6  # fewer judged windows say nothing about the spread: the floor decides
    max_clip_passes: int = 5  # re-estimations of the spread without the flagged windows (the set only grows)
    # Relative residuals only under at least this share of the load scale (the stance trust floor is a
    # fraction of the load scale: at lighter loads a relative error says less than an absolute one).
    min_relative_load: float = 0.5
    min_finding_s: float = 1.0  # an offset must persist this long to be a finding (two windows)
    onset_search_s: float = 1.5  # an offset's onset is searched this far before its first flagged window
    max_bridge_s: float = 4.0  # longest stretch without clean evidence bridged inside one finding

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        views = self._views(ch, ctx)
        stats = [_window_stat(v, ch.residual, ch.expected, win, n_win) for v in views]
        judged = np.zeros(n_win, dtype=bool)  # windows with anything observable in them
        for st in stats:
            judged |= np.isfinite(st)
        flagged, thrs, ratio = self._flag(stats, views, n_win)
        # Windows where the exact view (swing) clearly sees nothing: evidence that a fault is absent there.
        # Stance windows under the looser stance floor say nothing against a small offset.
        clean = np.isfinite(stats[0]) & (np.abs(np.nan_to_num(stats[0])) < 0.5 * views[0].floor)
        bridge(flagged, self.max_bridge_s, clean)
        self._join_one_gain(ch, win, flagged, views, thrs)
        out = []
        last_t = int(ch.t_ns[-1])
        for w0, w1 in runs(flagged):
            if (w1 - w0) * WINDOW_S < self.min_finding_s:
                continue
            # The run's observable frames, found within its own span of frames (a long faulty trial has many
            # runs: per-run work over the whole trial was most of its verdict's time).
            i0, i1 = window_span(win, w0, w1)
            rows = _observable(ch, i0, i1 + 1)
            if rows.size < 10:
                continue
            confs = _confidences(ratio[w0:w1], [st[w0:w1] for st in stats], thrs)
            # Nothing observable after the interval (the robot stands at the end): the fault has not been
            # seen to end, so it is reported as lasting to the end of the log.
            end_t = last_t
            if judged[w1:].any():
                rows, i1 = _trim_end(ch, win, rows, w1)
                end_t = int(ch.t_ns[i1])
            f = self._classify(ch, rows, int(ch.t_ns[i0]), end_t, confs, ctx)
            # An offset smaller than what the estimate vouches for even in swing is no finding, whichever
            # view's windows flagged it (a pressure point's stance projection around a contact change, its
            # swing frames reading 0 N).
            small = (
                f.type == FindingType.BIAS
                and abs(f.magnitude) < channel_floors(ch, self.floors, ctx.model)[0]
            )
            # Nor is a mismatch that persists less than ``min_finding_s`` once placed frame by frame: an event
            # (a contact change the estimate misplaces, a stance or two of the estimate's own error on a robot
            # less ideal than the simulated one), not a persistent offset; one lasting to the end stays.
            span_ns = end_t - (ctx.start_ns + int(round(f.start_s * 1e9)))
            brief = end_t != last_t and span_ns < self.min_finding_s * 1e9
            if not small and not brief:
                out.append(f)
        return out

    def _views(self, ch: ChannelResidual, ctx: DetectionContext) -> list[_View]:
        """Views of one residual: absolute in swing and in stance; relative to the load in loaded stance (a gain
        error is a constant fraction of the load, which the absolute view blurs across windows of light and
        heavy load); and its projection on the load's shape in stance (see _window_stat)."""
        swing_floor, stance_floor = channel_floors(ch, self.floors, ctx.model)
        views = [_View(ch.swing, swing_floor), _View(ch.stance, stance_floor)]
        if ch.kind != CROSS_CHECK_KIND:
            # Sensor against sensor: the "expected" side is itself noisy, so selecting its loaded frames biases
            # the ratio; a scale mismatch under these loads shows in the absolute view anyway.
            loaded = ch.stance & (np.abs(ch.expected) > self.min_relative_load * ch.load_scale)
            views += [
                _View(loaded, stance_floor / ch.load_scale, "relative"),
                _View(ch.stance, stance_floor, "projection"),
            ]
        return views

    def _flag(self, stats: list[F64], views: list[_View], n_win: int) -> tuple[Mask, list[float], F64]:
        """WinIndex beyond their views' thresholds, the thresholds, and each window's largest statistic over
        threshold (``_ratio``); the spread re-estimated without the flagged windows until they stop growing."""
        flagged = np.zeros(n_win, dtype=bool)
        excursions = [_excursions(st, v.floor) for v, st in zip(views, stats, strict=True)]
        thrs: list[float] = []
        ratio = np.zeros(n_win)
        for _ in range(self.max_clip_passes):
            thrs = [
                max(self.k_sigma * self._spread(st, ~flagged & ~exc), v.floor)
                for v, st, exc in zip(views, stats, excursions, strict=True)
            ]
            ratio = _ratio(stats, thrs, n_win)
            grown = flagged | (ratio > 1.0)
            if (grown == flagged).all():
                break
            flagged = grown
        # Hysteresis: a view's window beyond its threshold carries the same view's successive windows beyond
        # the trust floor, of its sign, around it (``_excursions``). A fault that grows (a drift) stands out of
        # the trial's spread only in its last windows; those before it, beyond the floor and of the same sign,
        # are its beginning, not the healthy spread (a -2.6 N*m/s My drift on a 3 Hz sensor beside 100 Hz
        # encoders: swing windows -2.7 and -6.7 N*m, floor 1.9, threshold 4.3: one window, no finding).
        for v, st, thr in zip(views, stats, thrs, strict=True):
            for run in _excursion_runs(st, v.floor):
                if (np.abs(st[run]) > thr).any():
                    flagged[run] = True
        return flagged, thrs, ratio

    def _spread(self, stat: F64, use: Mask) -> float:
        """Robust window-to-window spread of a view's statistic, from the successive differences of the windows
        that have one; only differences between two ``use`` windows count (a step or a fault is not spread)."""
        have = np.flatnonzero(np.isfinite(stat))
        d = np.diff(stat[have])
        d = d[use[have[:-1]] & use[have[1:]]]
        # Too few windows say nothing about the spread (a short trial): the trust floor alone decides.
        if d.size < self.min_windows_for_spread - 1:
            return 0.0
        return 1.4826 * float(np.median(np.abs(d))) / np.sqrt(2.0)

    def _join_one_gain(
        self, ch: ChannelResidual, win: WinIndex, flagged: Mask, views: list[_View], thrs: list[float]
    ) -> None:
        """A scale error is small where the load is (swing): its clean windows are what it predicts, not evidence
        that it has ended. Runs one gain explains, gap included, are one run (set in ``flagged``); nor has a scale
        error been seen to end while what follows the last run is what it predicts."""
        rs = runs(flagged)
        n_win = flagged.size
        k = 0
        while k + 1 < len(rs):
            (a0, a1), (b0, b1) = rs[k], rs[k + 1]
            if (b0 - a1) * WINDOW_S <= self.max_bridge_s and _gain_explains(ch, win, a0, b1, views, thrs):
                rs[k : k + 2] = [(a0, b1)]
            else:
                k += 1
        if rs and rs[-1][1] < n_win and _gain_explains(ch, win, rs[-1][0], n_win, views, thrs):
            rs[-1] = (rs[-1][0], n_win)
        for a0, a1 in rs:
            flagged[a0:a1] = True

    def _classify(
        self,
        ch: ChannelResidual,
        rows: Rows,
        t0: int,
        t1: int,
        confs: tuple[float, float],
        ctx: DetectionContext,
    ) -> Finding:
        """The run's type (bias, drift or gain), onset and size; ``confs``: its confidence as an offset, and
        as a drift (from its last windows)."""
        r = ch.residual[rows]
        a = float(np.median(r))
        floors = channel_floors(ch, self.floors, ctx.model)
        ss_bias, ss_drift, ss_gain, b_gain, c_drift = _fits(ch, rows, t0, floors, r)
        start_ns = t0
        conf = confs[0]
        if ss_gain < 0.5 * ss_bias and ss_gain <= ss_drift and self._gain_identifiable(ch, rows, ctx):
            ftype, mag, unit = FindingType.GAIN, 1.0 + b_gain, "1"
            text = f"{ch.sensor}.{ch.channel} reads {mag:.3f} x the estimate"
        elif _trend_explains(ch, rows, t0, floors, r):
            # The drift began before it was flagged (too small until then): first where its line crosses zero,
            # then placed with its slope as a ramp from zero (``_drift_onset``).
            back = -float(c_drift[0]) / float(c_drift[1]) if c_drift[1] != 0 else 0.0
            start_ns = max(int(ch.t_ns[0]), t0 + int(min(back, 0.0) * 1e9))
            start_ns, slope = self._drift_onset(ch, rows, start_ns, t0, floors, float(c_drift[1]))
            ftype, mag, unit = FindingType.DRIFT, slope, f"{ch.unit}/s"
            text = f"{ch.sensor}.{ch.channel} drifts {mag:+.3g} {unit}"
            conf = max(conf, confs[1])
        else:
            ftype, mag, unit = FindingType.BIAS, a, ch.unit
            text = f"{ch.sensor}.{ch.channel} offset {a:+.3g} {ch.unit}"
        if ftype != FindingType.DRIFT:
            start_ns = self._refine_onset(ch, t0, a if ftype == FindingType.BIAS else None, b_gain)
        evidence = float(np.median(np.abs(r)))
        return finding(ch, ctx, ftype, start_ns, t1, float(mag), unit, round(conf, 3), text, evidence)

    def _drift_onset(
        self,
        ch: ChannelResidual,
        rows: Rows,
        line_start: int,
        t0: int,
        floors: tuple[float, float],
        slope: float,
    ) -> tuple[int, float]:
        """A drift's onset and slope: the ramp from zero, c (t - t*) after t*, that fits the run's frames and
        those from ``onset_search_s`` before its line's zero crossing ``line_start`` best (phase-weighted least
        squares, c fitted for each t*), t* searched up to one window after the first flagged one (``t0``).

        The line through the run alone places the onset by extrapolation: its intercept carries whatever the
        stance frames add on a real robot's trial (a payload the model lacks), and its slope the run's ends.
        A ramp from zero is what a drift is; fitted with its own onset (beside the share of the load the estimate
        misses, as in ``_trend_explains``), the frames around that onset place it.
        Returns (``line_start``, ``slope``) unchanged where too few frames precede the search's end or the best
        ramp's slope has the other sign."""
        lo = line_start - int(self.onset_search_s * 1e9)
        a = int(np.searchsorted(ch.t_ns, np.array([lo], dtype=ch.t_ns.dtype), side="left")[0])
        idx = np.concatenate([_observable(ch, a, int(rows[0])), rows])
        t = (ch.t_ns[idx] - t0) * 1e-9
        n_search = int(np.searchsorted(t, WINDOW_S, side="left"))
        if n_search < 2:
            return line_start, slope
        r = ch.residual[idx]
        w = _phase_weights(ch, idx, floors)

        # Every frame up to one window after t0 is a candidate onset t_k, all at once from suffix sums over the
        # frames from k on (u = t - t_k there, 0 before): sum w u^2 = S2 - 2 t_k S1 + t_k^2 S0 and
        # sum w r u = R1 - t_k R0; the best c is their ratio, and the weighted squared error
        # sum w r^2 - (sum w r u)^2 / sum w u^2 (one pass over the frames, however long the run).
        def suffix(x: F64) -> F64:
            return np.cumsum(x[::-1])[::-1][:n_search]

        s0, s1, s2 = suffix(w), suffix(w * t), suffix(w * t * t)
        r0, r1 = suffix(w * r), suffix(w * r * t)
        tk = t[:n_search]
        uu = s2 - 2.0 * tk * s1 + tk * tk * s0
        ru = r1 - tk * r0
        # Beside the ramp, the share g of the expected load that the estimate misses (``_trend_explains``): a
        # payload's stance-only residual before the onset would otherwise pull the ramp's start early. With
        # the load e: sum w u e = E1 - t_k E0 from suffix sums, sum w e^2 and sum w e r over all the frames;
        # the 2x2 normal equations of (c, g) solved for every t_k at once.
        e = np.nan_to_num(ch.expected[idx])
        ue = suffix(w * e * t) - tk * suffix(w * e)
        ee, er = float(w @ (e * e)), float(w @ (e * r))
        det = uu * ee - ue * ue
        with np.errstate(divide="ignore", invalid="ignore"):
            ok = (uu > 0.0) & (det > 1e-9 * np.maximum(uu * ee, 1e-300))
            explained = np.where(ok, (ru * ru * ee - 2.0 * ru * er * ue + er * er * uu) / det, -np.inf)
            c = np.where(ok, (ru * ee - er * ue) / det, 0.0)
        k = int(np.argmax(explained))
        # Same sign as the run's line: a ramp of the other sign is no reading of this drift.
        if not np.isfinite(explained[k]) or c[k] * slope <= 0.0:
            return line_start, slope
        return int(ch.t_ns[idx[k]]), float(c[k])

    def _gain_identifiable(self, ch: ChannelResidual, rows: Rows, ctx: DetectionContext) -> bool:
        """A scale error can be told from the estimate's own error only where the channel's expected value
        varies by more than what the estimate vouches for in stance (its stance floor, scaled to the trial):
        a shear channel whose lateral load is smaller than the estimate's error there has a fitted "gain"
        that is the estimate's error regressed on itself (attenuated towards 0, even negative)."""
        e = ch.expected[rows]
        e = e[np.isfinite(e)]
        # Over swing and stance together: an ankle's Fz from the foot's weight to the body's pins a gain.
        return bool(e.size >= 20 and np.std(e) > channel_floors(ch, self.floors, ctx.model)[1])

    def _refine_onset(self, ch: ChannelResidual, t0: int, bias: float | None, gain_b: float) -> int:
        """Least-squares change point of an offset near the first flagged window's start ``t0``.

        The windows only say in which half second the fault became visible; among the observable frames from
        ``onset_search_s`` before ``t0`` to one window after it, the onset t* minimises
        sum_{t < t*} r^2 + sum_{t >= t*} (r - model)^2, the model being the fitted offset or
        ``gain_b * expected``.
        """
        lo, hi = t0 - int(self.onset_search_s * 1e9), t0 + int(WINDOW_S * 1e9)
        a, b = np.searchsorted(ch.t_ns, np.array([lo, hi], dtype=ch.t_ns.dtype), side="left")  # t in [lo, hi)
        idx = _observable(ch, int(a), int(b))
        if idx.size < 20:
            return t0
        r = ch.residual[idx]
        model = np.full(r.shape, bias) if bias is not None else gain_b * ch.expected[idx]
        gain_from = (
            r - model
        ) ** 2 - r**2  # what starting the fault at each frame changes in the squared error
        suffix = np.cumsum(gain_from[::-1])[::-1]  # the change if the fault starts at idx[k]
        k = int(np.argmin(suffix))
        return int(ch.t_ns[idx[k]]) if suffix[k] < 0 else t0


def _window_stat(view: _View, r: F64, e: F64, win: WinIndex, n_win: int) -> F64:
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
        return grouped_median(q[fin], win[view.cond][fin], n_win, 10)
    valid = view.cond & np.isfinite(r)
    return grouped_median(r[valid], win[valid], n_win, 10)


def _excursion_runs(stat: F64, floor: float) -> list[Rows]:
    """The windows of each run of at least two successive judged windows beyond the trust floor, all of one
    sign (``_excursions``), one array per run."""
    have = np.flatnonzero(np.isfinite(stat))
    side = np.sign(stat[have]) * (np.abs(stat[have]) > floor)
    return [have[i0:i1] for sgn in (1.0, -1.0) for i0, i1 in runs(side == sgn) if i1 - i0 >= 2]


def _excursions(stat: F64, floor: float) -> Mask:
    """WinIndex in a run of at least two successive judged windows beyond the trust floor, all of one sign.

    Such a run is a candidate fault, not the trial's healthy spread: a scale error under a changing load
    steps from window to window and would otherwise inflate the spread that is to reveal it. An isolated
    window beyond the floor (an estimate's bad moment) stays in the spread.
    """
    out = np.zeros(stat.shape, dtype=bool)
    for run in _excursion_runs(stat, floor):
        out[run] = True
    return out


def _ratio(stats: list[F64], thrs: list[float], n_win: int) -> F64:
    """Per window, the largest |statistic| / threshold over the views (0 where no view judges)."""
    ratio = np.zeros(n_win)
    for st, thr in zip(stats, thrs, strict=True):
        ratio = np.maximum(ratio, np.abs(np.nan_to_num(st)) / thr)
    return ratio


def _confidences(ratio: F64, stats: list[F64], thrs: list[float]) -> tuple[float, float]:
    """A flagged run's confidence as an offset and as a drift, from its windows' ``ratio`` and ``stats``.

    As an offset: half the median ratio of its windows beyond a threshold, or as the view that sees the run
    most clearly does, over the run's windows it judged (two at least): an offset as plain in swing (the exact
    view) is no less certain for the stance windows, under their looser floor, that make up most of a walk.
    A drift grows: how far it has gone shows in its last windows, which the run's median understates (a drift
    flagged from where it crossed the threshold is at half its size there).
    """
    beyond = ratio[ratio > 0]
    conf = float(np.clip(np.median(beyond) / 2.0, 0.0, 1.0))
    for st, thr in zip(stats, thrs, strict=True):
        seen = st[np.isfinite(st)]
        if seen.size >= 2:
            conf = max(conf, float(np.clip(np.median(np.abs(seen)) / thr / 2.0, 0.0, 1.0)))
    return conf, float(np.clip(np.median(beyond[-2:]) / 2.0, 0.0, 1.0))


def _observable(ch: ChannelResidual, a: int, b: int) -> Rows:
    """Frames in [a, b) where the channel is observable (swing or single-support stance) and its residual
    finite, ascending."""
    part = slice(a, b)
    return a + np.flatnonzero((ch.swing[part] | ch.stance[part]) & np.isfinite(ch.residual[part]))


def _trim_end(ch: ChannelResidual, win: WinIndex, rows: Rows, w1: int) -> tuple[Rows, int]:
    """The end of an offset that ends in its last flagged window (or the one after), frame by frame.

    The windows only say in which half second the fault was last visible; a window where it ended still
    carries part of it, and the frames after its end (zero residual) would pass for part of a drift or a bias
    that is not one. Among the observable frames of the run and of the next window, the end t* minimises
    sum_{t < t*} (r - mean)^2 + sum_{t >= t*} r^2, t* at or after the last window's start. ``rows``: the
    run's observable frames (ascending); returns those up to t* and the index of its last frame.
    """
    n0, n1 = window_span(win, w1, w1 + 1)
    idx = np.concatenate([rows, _observable(ch, n0, n1 + 1)])  # the next window's frames come after the run's
    # The end is searched among the frames of the last two windows (a suffix of idx: windows ascend); the
    # running sums (np.cumsum's, in order) are carried to them block by block, not held for the whole run.
    p = int(np.searchsorted(idx, window_span(win, w1 - 1, w1)[0], side="left"))
    if p == idx.size:
        k = idx.size - 1
    else:
        s1, s2 = _running_sums(ch.residual, idx, p)
        n = np.arange(p + 1, idx.size + 1)
        inside = s2 - s1**2 / n  # sum of squares about the mean of the first k+1 frames
        after = s2[-1] - s2  # sum of squares of the frames after k
        k = p + int(np.argmin(inside + after))
    return rows[: min(k + 1, rows.size)], int(idx[k])


def _running_sums(x: F64, idx: Rows, p: int, block: int = FRAME_BLOCK) -> tuple[F64, F64]:
    """``np.cumsum(x[idx])`` and ``np.cumsum(x[idx] ** 2)`` from position p on, to the bit: the sums up to p
    are carried over blocks of ``block`` positions (a cumulative sum adds in order, so a block continued from
    its carry gives the same numbers)."""
    c1 = c2 = None
    for a in range(0, p, block):
        xb = x[idx[a : min(p, a + block)]]
        c1, c2 = _cumsum_from(c1, xb)[-1], _cumsum_from(c2, xb**2)[-1]
    xb = x[idx[p:]]
    return _cumsum_from(c1, xb), _cumsum_from(c2, xb**2)


def _cumsum_from(carry: np.float64 | None, x: F64) -> F64:
    """The running sum of ``x`` continued from ``carry`` (None: from the start)."""
    if carry is None:
        return np.cumsum(x)
    return np.cumsum(np.concatenate([[carry], x]))[1:]


def _phase_weights(ch: ChannelResidual, rows: Rows, floors: tuple[float, float]) -> F64:
    """Per frame of ``rows``, the weight of its residual in the models' fits: 1 / floor^2 of its phase (swing,
    stance; ``floors`` in the channel's unit, as scaled to the trial).

    Each residual counts as far as the estimate vouches for it. Swing is exact (the ground wrench is zero
    there), single-support stance carries the estimate's error, on a real robot's trial several times the
    simulator's (its floor scaled to it): unweighted, the stance frames' scatter fills the squared errors of
    every model alike, and a ramp that swing shows plainly looks no better than a constant. A low-passed
    reading's frames also carry what its filter remembers of the undetermined frames before them (double
    support, contact changes; ``_carried_mismatch``), which adds to their variance: unweighted, the first
    frames of each swing after a stance, tens of N beside a 17 N floor on a 3 Hz Fz, weigh as much as the
    settled ones, and a 22 N/s Fz drift whose settled swing frames follow its ramp was read as a bias
    (`icub`, 3.3 s of it on a fast gait)."""
    swing = ch.swing[rows]
    var = np.full(rows.shape, max(floors[1], 1e-12) ** 2)
    var[swing] = max(floors[0], 1e-12) ** 2
    var += np.square(_carried_mismatch(ch, rows))
    w = 1.0 / var
    return w / float(np.mean(w))


def _carried_mismatch(ch: ChannelResidual, rows: Rows) -> F64:
    """Per frame of ``rows`` (ascending), the size of what a low-passed reading's filter carries into it from
    the frames where the foot's wrench is not determined (neither swing nor single-support stance), in the
    channel's unit; 0 for a reading without a low-pass.

    There the estimate's split of the load between the feet and its contact instants are not observed, and the
    mismatch they leave decays through the sensor's filter into the first frames of the next swing or stance:
    on a 3 Hz Fz beside 100 Hz encoders, 65 N, 6 % of the body weight, at the first swing frame, still 10 N
    0.1 s later. Its size is the residual's magnitude on those frames passed through the same filter, read
    from ``MEMORY_TIME_CONSTANTS`` time constants before the first frame: of the order of what is carried, not
    a bound (the residual there is already filtered: this rises and decays later than the free response from
    the last undetermined frame, a third of it just after a short double support, more some time constants
    on), and it counts a fault's own level on those frames as carried too."""
    if ch.bandwidth_hz is None or rows.size == 0:
        return np.zeros(rows.shape)
    lead = int(MEMORY_TIME_CONSTANTS / (2.0 * np.pi * ch.bandwidth_hz) * 1e9)
    a = int(np.searchsorted(ch.t_ns, ch.t_ns[rows[0]] - lead, side="left"))
    b = int(rows[-1]) + 1
    undetermined = ~(ch.swing[a:b] | ch.stance[a:b])
    size = np.where(undetermined, np.abs(np.nan_to_num(ch.residual[a:b])), 0.0)
    return lowpass(ch.t_ns[a:b], size, ch.bandwidth_hz)[rows - a]


def _fits(
    ch: ChannelResidual, rows: Rows, t0: int, floors: tuple[float, float], r: F64 | None = None
) -> tuple[float, float, float, float, NDArray[np.floating[Any]]]:
    """Weighted squared errors of the bias, drift and gain models of the residual r at frames ``rows`` (``r``
    if given: ``ch.residual[rows]``; time in s from ``t0``), the gain model's scale error b (r = b e, e the
    expected value) and the drift model's coefficients. Each frame weighs as its phase's trust floor says
    (``_phase_weights``; ``floors``: the channel's (swing, stance) floors).

    One model at a time, each reading what it needs of the frames and dropping it (an offset over most of a
    long trial has its frames' residual, and the drift's design matrix and solve, held at once; nothing
    more)."""
    if r is None:
        r = ch.residual[rows]
    w = _phase_weights(ch, rows, floors)
    tmp = r - float(w @ r) / float(np.sum(w))
    ss_bias = float(w @ np.square(tmp, out=tmp)) + 1e-12
    e = ch.expected[rows]
    ewe = float(e @ (w * e))
    b_gain = float(e @ (w * r)) / ewe if ewe > 0 else 0.0
    np.subtract(r, np.multiply(b_gain, e, out=tmp), out=tmp)
    ss_gain = float(w @ np.square(tmp, out=tmp))
    del e, tmp
    sw = np.sqrt(w)
    x_drift = np.empty((r.shape[0], 2))  # np.column_stack([ones, t]) * sqrt(w), made in place
    x_drift[:, 0] = sw
    x_drift[:, 1] = (ch.t_ns[rows] - t0) * 1e-9 * sw
    c_drift, *_ = np.linalg.lstsq(x_drift, r * sw, rcond=None)
    tmp = x_drift @ c_drift
    del x_drift
    ss_drift = float(np.sum(np.square(np.subtract(r * sw, tmp, out=tmp), out=tmp)))
    return ss_bias, ss_drift, ss_gain, b_gain, c_drift


def _trend_explains(ch: ChannelResidual, rows: Rows, t0: int, floors: tuple[float, float], r: F64) -> bool:
    """Whether a trend halves the weighted squared error that a constant leaves, both beside a share of the
    expected load: r = b + c t + g e against r = b + g e (``_phase_weights``; t in s from ``t0``).

    On a real robot's trial the estimate misses a share of every force channel's load: a payload the model
    lacks (the trial's model-mass check widens the floors by it, and does not rescale the expected wrenches
    unless the walk confirms it) adds some 2-3 % of the body's weight in stance and nothing in swing. Neither
    a constant nor a trend explains that phase contrast, so beside it a drift that swing shows plainly
    halves no squared error (a 3.1 kg payload and an 8 N/s Fz drift: 0.58 of the bias model's), and was read
    as a bias; with the share fitted in both models it is 0.41. Where the estimate carries the load, g is
    about 0 and the comparison is that of a trend against a constant alone."""
    w = _phase_weights(ch, rows, floors)
    e = ch.expected[rows]
    t = ((ch.t_ns[rows] - t0) * 1e-9).astype(np.float64)

    def centred(x: F64) -> F64:
        return x - float(w @ x) / float(np.sum(w))

    # Weighted least squares on centred columns (the constant is then implicit), by the normal equations: the
    # run's frames are read as a few (n,) vectors, never an (n, 3) design matrix.
    rc, ec, tc = centred(r), centred(e), centred(t)
    ss_total = float(rc @ (w * rc))

    def left(cols: list[F64]) -> float:
        g = np.array([[float(a @ (w * b)) for b in cols] for a in cols])
        h = np.array([float(a @ (w * rc)) for a in cols])
        # The pseudo-inverse where a column is empty (a load that does not vary over the run explains nothing).
        c = np.linalg.lstsq(g, h, rcond=None)[0]
        return max(ss_total - float(h @ c), 0.0)

    ss_bias = left([ec]) + 1e-12
    return left([ec, tc]) < 0.5 * ss_bias


def _gain_explains(
    ch: ChannelResidual, win: WinIndex, w0: int, w1: int, views: list[_View], thrs: list[float]
) -> bool:
    """Whether one scale error explains windows [w0, w1): it is the best model of their residual, and with it
    removed no window of any view is beyond that view's threshold (the gaps between flagged runs included)."""
    # Only windows [w0, w1) are judged: their frames alone, with the windows counted from w0.
    i0, i1 = window_span(win, w0, w1)
    i1 += 1
    rows = _observable(ch, i0, i1)
    rows = rows[np.isfinite(ch.expected[rows])]
    if rows.size < 20:
        return False
    floors = (views[0].floor, views[1].floor)
    ss_bias, ss_drift, ss_gain, b, _ = _fits(ch, rows, int(ch.t_ns[rows[0]]), floors)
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
