"""A time offset: the sensor reads what the estimate said a little earlier."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import bins, median_step, runs, window_span
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.floors import FLOORS, channel_floors
from grf_audit.verdict.residuals import ChannelResidual

Lags = NDArray[np.int64]
Seg = NDArray[np.integer]


@dataclass(frozen=True, kw_only=True)
class DelayDetector(Detector):
    """A channel that lags by tau reads x(t - tau). Per segment of ``segment_s``, the lag that best aligns the
    measured value with the expected one is searched on single-support stance frames, where the estimate is
    determined and varies with the gait; a segment is flagged when that lag is positive (sensors lag, they do
    not lead), at least ``min_s`` and two samples, inside the searched range, and removes most of the mismatch
    (``min_improvement`` of the squared error). Channels that barely change in stance (Fz in single support)
    carry little timing information there and so are seldom flagged. ``min_segments`` successive flagged
    segments make a finding, at their median lag; its onset and end are then placed frame by frame
    (``_lag_change_points``).
    """

    emits = (FindingType.DELAY,)

    # Segments: one gait cycle or so, so that a delay of a few seconds spans two whole ones and a segment
    # holds a single-support stance (100 frames at least).
    segment_s: float = 1.0
    min_segments: int = 2
    max_s: float = 0.1  # lags searched up to this
    min_s: float = 0.015  # the estimate's own timing is good to a few ms (its derivative windows span 31 ms)
    min_improvement: float = 0.3
    # On a low-passed reading, segments are judged only where the residual's spread exceeds this share of the
    # stance trust floor.
    min_mismatch_floors: float = 0.25
    # Frames of the lag search that share one way of computing it, and computed at once (its (lags, frames)
    # temporaries fit a cache); see _segment_lagged_mse.
    chunk: int = 1 << 15
    block: int = 1 << 13

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        if ch.t_ns.size < 200:
            return []
        dt = median_step(ch.t_ns) * 1e-9
        max_lag = max(2, int(round(self.max_s / dt)))
        seg = bins(ch.t_ns, int(self.segment_s * 1e9))
        n_seg = int(seg[-1]) + 1
        use = ch.stance & np.isfinite(ch.measured)
        count = np.bincount(seg[use], minlength=n_seg)
        idx = np.flatnonzero(use & (count >= 100)[seg])
        # Coarse search over non-negative lags, then refined around the best one; every segment at once.
        step = max(1, max_lag // 20)
        coarse = np.arange(0, max_lag + 1, step)
        mse = self._lagged_mse(ch, idx, seg, n_seg, coarse[None, :])
        best_coarse = coarse[np.argmin(mse, axis=1)]
        lo = np.maximum(0, best_coarse - step)
        hi = np.minimum(max_lag, best_coarse + step)
        fine = lo[:, None] + np.arange(2 * step + 1)[None, :]  # per segment; beyond hi masked below
        fine_mse = self._lagged_mse(ch, idx, seg, n_seg, np.minimum(fine, hi[:, None]))
        fine_mse = np.where(fine <= hi[:, None], fine_mse, np.inf)
        k_best = np.argmin(fine_mse, axis=1)
        lag_n = fine[np.arange(n_seg), k_best]
        best_sse = fine_mse[np.arange(n_seg), k_best]
        sse0 = mse[:, 0]
        # On a low-passed reading, a segment whose mismatch is already within what the estimate vouches for in
        # stance says nothing of timing: the smooth reading's small residual is lowered by a lag that follows
        # the estimate's own error, not the sensor's clock. (A raw reading's small lag on a slowly varying
        # single-support Fz is still one: 30 ms there leaves a few newtons.)
        stance_floor = channel_floors(ch, FLOORS, ctx.model)[1]
        judged = np.isfinite(sse0) & (sse0 > 0)
        smooth = ch.bandwidth_hz is not None  # a low-passed reading (its sensor's response, matched.py)
        mismatched = ~smooth | (sse0 > (self.min_mismatch_floors * stance_floor) ** 2)
        # A lag at the edge of the searched range is no estimate (the fit would go on improving beyond it: a
        # scale error on a ramping load, not a shift).
        flagged = (
            judged
            & mismatched
            & (lag_n >= 2)
            & (lag_n < max_lag)
            & (lag_n * dt >= self.min_s)
            & (best_sse < (1.0 - self.min_improvement) * sse0)
        )
        out = []
        last_t = int(ch.t_ns[-1])
        # Runs of flagged segments among the judged ones: a segment without stance frames says nothing.
        have = np.flatnonzero(judged)
        for r0, r1 in runs(flagged[have]):
            if r1 - r0 < self.min_segments:
                continue  # a lag persists; one segment can be a step (a bias's onset) that a shift mimics
            s0, s1 = int(have[r0]), int(have[r1 - 1]) + 1
            lag = int(np.median(lag_n[have[r0:r1]]))
            i0, i1 = window_span(seg, s0, s1)
            i1 += 1
            t0, t1 = _lag_change_points(ch, i0, i1, lag, int(self.segment_s / dt))
            if not judged[s1:].any():
                t1 = last_t  # nothing judged after it: not seen to end
            mag = lag * dt
            text = f"{ch.sensor}.{ch.channel} lags the estimate by {mag * 1e3:.0f} ms"
            out.append(finding(ch, ctx, FindingType.DELAY, t0, t1, round(mag, 4), "s", 0.8, text))
        return out

    def _lagged_mse(self, ch: ChannelResidual, idx: I64, seg: Seg, n_seg: int, lags: Lags) -> F64:
        return _segment_lagged_mse(ch.expected, ch.measured, idx, seg, n_seg, lags, self.chunk, self.block)


def _segment_lagged_mse(
    expected: F64, measured: F64, idx: I64, seg: Seg, n_seg: int, lags: Lags, chunk: int, block: int
) -> F64:
    """Per segment and lag, the variance of measured - expected(t - lag) over the frames ``idx`` of that
    segment where both are finite; ``lags`` (1, k) for all segments or (n_seg, k) per segment. inf where fewer
    than 100 frames count, or where the lag reaches before the first frame of the segment's frames.

    The offset is removed: a constant bias must not pass for a lag (a shifted gait-shaped signal can mimic a
    constant over a segment), and a biased sensor's lag is still found. Chunks of whole segments up to about
    ``chunk`` frames choose how (every shifted value finite: sums about the segment's mean reading; else the
    NaN-aware sums), and are computed ``block`` frames at a time (each segment's numbers are its own).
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
        c1 = _whole_segments(ends, c0, chunk, starts.size)
        lo_j = int(idx[starts[c0]]) - lag_max
        # Every shifted value exists: sums of d and d^2 about the segment's mean reading (the variance does not
        # change with a common shift, and the two sums cancel less).
        shifted = lo_j >= 0 and bool(np.isfinite(expected[lo_j : int(idx[ends[c1 - 1] - 1]) + 1]).all())
        b0 = c0
        while b0 < c1:
            b1 = min(c1, _whole_segments(ends, b0, block, starts.size))
            f0, f1 = int(starts[b0]), int(ends[b1 - 1])
            rel = starts[b0:b1] - f0  # each segment's first row in the block
            out[s_of[f0 + rel]] = _block_mse(expected, measured, idx[f0:f1], s_of[f0:f1], rel, lags, shifted)
            b0 = b1
        c0 = c1
    return out


def _whole_segments(ends: I64, c0: int, frames: int, n: int) -> int:
    """End (exclusive) of the run of whole segments from c0 that holds about ``frames`` frames (one at
    least)."""
    c1 = int(np.searchsorted(ends, ends[c0 - 1] + frames if c0 else frames, side="right"))
    return min(n, max(c1, c0 + 1))


def _block_mse(expected: F64, measured: F64, i: I64, g: Seg, rel: I64, lags: Lags, shifted: bool) -> F64:
    """``_segment_lagged_mse`` of the segments of one block: frames ``i``, their segments ``g``, each segment's
    first row ``rel``."""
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
    reach = (i[rel][:, None] - (lags if lags.shape[0] == 1 else lags[segs])) >= 0
    return np.where((n >= 100) & reach, var, np.inf)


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
