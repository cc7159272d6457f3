"""A lagging pressure point, told from its foot's F/T sensor: the two redundant sensors' timing, no estimate.

A foot's pressure array and its ankle F/T sensor measure the same three normal-load combinations (Fz, Mx and
My about the sole origin). When point j reads τ late, the array's side differs from the F/T's by
(p_j(t − τ) − p_j(t)) · (1, y_j, −x_j): largest at heel strike and toe-off, where a point's load changes
fastest, double support included (where the estimate is blind and the delay detector judges nothing). The
estimate-based lag search (detectors/delay.py) needs 100 single-support stance frames per segment, which 100-200
Hz encoders never give; this check needs no estimate and reads every frame.

Per segment of ``segment_s``, each hypothesis is the lag k ≥ 0 (frames) that best aligns the two sides, its
offsets removed (a bias is not a lag):
- point j reads k late: the array's side with p_j read k frames ahead;
- the F/T sensor's Fz, Mx or My at the sole reads k late: that component against the array's side k frames
  before.
The array's side goes through the F/T sensor's response first (``matching.response_of``: a robot's low-passed
estimate of the sole wrench), and point j's shift is that of its filtered reading (the filter is linear and
time-invariant on the regularised timeline). A segment is flagged for a hypothesis when it is the best of
all, its lag at least ``min_s`` and two frames and inside the searched range, it removes
``min_improvement`` of the mismatch, and what it removes is at least ``min_removed_share`` of the body weight
(RMS over the three normalised components): on the simulator's healthy trials (every profile) the two sides
agree within 0.2-4 % of the body weight per segment and the best shift of any point by 15 ms or more raises
that mismatch in every segment, while a 30 ms lag of one point leaves 6-20 % that the right shift removes
(49-83 % of it on the 3 Hz icub profile, 94-99 % on the others).
When the F/T side's shift wins, it is the F/T sensor's lag: a delay finding on the sensor's own channel behind
that sole component (``lagging_channels``: the sole's Fz, Mx and My are the sensor's fz, tx and ty on a sensor
mounted along the sole, other channels on one turned about its z axis), unless the delay detector already has
that channel (it judges Fz on every profile; a low-passed torque beside slow encoders it does not: too few
single-support frames, and in swing a torque barely varies). Fx, Fy and Mz have no counterpart in the array.
A finding's confidence is half the median, over its segments, of the weaker of its two margins (the share
removed against ``min_improvement``, the RMS removed against ``min_removed_share``): 0.5 at the thresholds, as
the offset detectors' (detectors/offset.py).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from grf_audit.robot.config import FT_CHANNELS, FtSensorConfig, RobotConfig
from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.windows import bins, median_step, runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType, overlaps_any
from grf_audit.verdict.footpair import foot_pairs
from grf_audit.verdict.matched import Matching
from grf_audit.verdict.residuals import EstimateArrays

# The sole components both sides give, (Fz, Mx, My), as (block, sole axis) of the F/T's reading-to-sole map
# (``estimator.ft_channel_map``): the force block's z row, the moment block's x and y rows.
_SOLE_COMPONENTS = ((0, 2, "Fz"), (3, 0, "Mx"), (3, 1, "My"))
# A sole axis within 18 degrees of one of the sensor's axes (cosine 0.95) is that channel's: the others then
# carry under a third of it. Otherwise the component mixes channels and a shift of it names none.
MIN_AXIS_COSINE = 0.95


def lagging_channels(x_sole_sensor: Any, sensor: FtSensorConfig) -> tuple[str | None, str | None, str | None]:
    """The sensor's own channel behind each of its sole-frame Fz, Mx and My (None where the component is not
    one measured channel's): the rows of the rotation from the sensor's axes to the sole's
    (``x_sole_sensor.rotation``, as in ``estimator.ft_channel_map``). The lever arm of the sensor's origin adds
    a share of its forces to the sole's moments; a shift of those is not the moment channel's lag, and the
    moment block alone names the channel."""
    r = np.asarray(x_sole_sensor.rotation, dtype=np.float64)  # sensor axes in sole coordinates
    out: list[str | None] = []
    for block, row, _ in _SOLE_COMPONENTS:
        j = int(np.argmax(np.abs(r[row])))
        name = FT_CHANNELS[block + j]
        out.append(name if abs(r[row, j]) >= MIN_AXIS_COSINE and name in sensor.channels else None)
    return out[0], out[1], out[2]


@dataclass(frozen=True)
class _Lag:
    """A run of segments that one hypothesis explains (``PairLagCheck._lags``)."""

    hypothesis: int  # 0..k-1: that pressure point reads late; k..k+2: the F/T's Fz, Mx, My reads late
    lag: int  # frames
    first: int  # first and last frame of the lag
    last: int
    confidence: float


@dataclass(frozen=True, kw_only=True)
class PairLagCheck:
    """Thresholds of the check (module docstring)."""

    segment_s: float = 1.0  # about a gait cycle: every segment holds a heel strike and a toe-off of the foot
    min_segments: int = 2  # a lag persists; one segment can be a step that a shift mimics (delay.py)
    max_s: float = 0.1  # lags searched up to this (delay.py's range)
    min_s: float = 0.015  # as delay.py: the shortest lag reported
    min_improvement: float = 0.3  # as delay.py
    min_removed_share: float = 0.01
    # The search reads every frame's shift but sums the mismatch on one frame in this many seconds: 5 ms is
    # a third of ``min_s``, and a 1 kHz timeline costs what a 200 Hz one does.
    eval_step_s: float = 0.005

    def check(
        self,
        est: EstimateArrays,
        config: RobotConfig,
        ctx: DetectionContext,
        known: list[Finding] | None = None,
        matching: Matching | None = None,
        sensor_in_sole: Mapping[str, Any] | None = None,
    ) -> list[Finding]:
        """Delay findings on pressure points and on F/T channels, for every foot with both a pressure array
        and an F/T sensor. An F/T channel is named from the sensor's placement in its sole
        (``sensor_in_sole``, ``RobotModel.sensor_in_sole``; without it an F/T lag only keeps the points from
        being blamed). A lag on a channel that ``known`` already has a delay finding on (overlapping in time;
        for a pressure array, on any of its points) is not reported again."""
        out: list[Finding] = []
        if est.t_ns.size < 200:
            return out
        known_delays = [k for k in known or [] if k.type == "delay"]
        for pair in foot_pairs(est, config, matching):
            p, ft_sensor, foot = pair.pressure, pair.ft, pair.foot
            placement = None if sensor_in_sole is None else sensor_in_sole.get(ft_sensor.name)
            ft_channels = (None, None, None) if placement is None else lagging_channels(placement, ft_sensor)
            step_s = median_step(est.t_ns) * 1e-9
            for lag in self._lags(est.t_ns, pair.points, pair.to_wrench, pair.ft_wrench):
                t0, t1 = int(est.t_ns[lag.first]), int(est.t_ns[lag.last])
                lag_s = round(lag.lag * step_s, 4)
                end_s = ctx.end_s(t1, int(est.t_ns[-1]))
                h = lag.hypothesis - pair.to_wrench.shape[0]
                if h < 0:
                    sensor, channel = p.name, foot.point_names[lag.hypothesis]
                    text = (
                        f"{p.name}.{channel} lags by {lag_s * 1e3:.0f} ms against the other points and "
                        f"{ft_sensor.name} (Fz, Mx, My at the sole)"
                    )
                    same = [k for k in known_delays if k.sensor == sensor]
                else:
                    sensor, found = ft_sensor.name, ft_channels[h]
                    if found is None:
                        continue  # not one channel's shift: it only kept the points from being blamed
                    channel = found
                    text = (
                        f"{sensor}.{channel} lags by {lag_s * 1e3:.0f} ms against {p.name} "
                        f"(its {_SOLE_COMPONENTS[h][2]} at the sole)"
                    )
                    same = [k for k in known_delays if k.sensor == sensor and k.channel == channel]
                f = Finding(
                    sensor, channel, FindingType.DELAY, ctx.to_s(t0), end_s, lag_s, "s", lag.confidence, text
                )
                if not overlaps_any(f, same):
                    out.append(f)
        return out

    def _lags(self, t_ns: I64, points: F64, to_wrench: F64, ft: F64) -> list[_Lag]:
        """Every lag found; ``points`` (n, k) through the F/T's response, ``to_wrench`` (k, 3) and ``ft``
        (n, 3) normalised."""
        n, k_points = points.shape
        dt_ns = median_step(t_ns)
        max_lag = max(2, int(round(self.max_s / (dt_ns * 1e-9))))
        if n <= 2 * max_lag + 10:
            return []
        side = points @ to_wrench  # (n, 3): the array's Fz, Mx, My
        mismatch = side - ft
        finite = np.all(np.isfinite(mismatch), axis=1) & np.all(np.isfinite(points), axis=1)
        # Frames whose whole searched neighbourhood is finite (a dropout's frames and those a lag reaches).
        bad = np.concatenate([[0], np.cumsum(~finite)])
        j = np.arange(max_lag, n - max_lag)
        whole = (bad[j + max_lag + 1] - bad[j - max_lag]) == 0
        stride = max(1, int(round(self.eval_step_s / (dt_ns * 1e-9))))
        idx = j[whole][::stride]
        if idx.size < 10:
            return []
        seg = bins(t_ns, int(self.segment_s * 1e9))[idx]
        n_seg = int(seg[-1]) + 1
        starts = np.flatnonzero(np.concatenate([[True], seg[1:] != seg[:-1]]))
        count = np.diff(np.concatenate([starts, [idx.size]])).astype(np.float64)
        seg_ids = seg[starts]
        # Hypothesis h moves the mismatch e by d_h(lag) · a_h: point j read ahead (d its reading's change over
        # the lag, a its (Fz, Mx, My) row), or the F/T's component c compared with the array's side lag frames
        # before (a the unit vector of c).
        directions = np.vstack([to_wrench, np.eye(3)])
        # Each hypothesis's series as one contiguous column (a gather from it costs a sixth of one from a
        # column of the (n, k) array), and which way its lag reads it: ahead (a point) or behind (the F/T).
        series = [np.ascontiguousarray(points[:, h]) for h in range(k_points)]
        series += [np.ascontiguousarray(side[:, c]) for c in range(3)]
        ahead = np.arange(k_points + 3) < k_points

        def shift(h: int, rows: I64, lag: int) -> F64:
            x = series[h]
            return x[rows + lag if ahead[h] else rows - lag] - x[rows]

        e = mismatch[idx]
        # Each segment's mismatch about its own mean (a bias is not a lag), once: a hypothesis's mean square
        # per segment is then sse0 + 2 a·mean(d e) + |a|² var(d), three sums of one column per lag where
        # shifting the three columns and taking their variance was six.
        row_seg = np.repeat(np.arange(starts.size), np.diff(np.concatenate([starts, [idx.size]])))
        ec = e - (np.add.reduceat(e, starts, axis=0) / count[:, None])[row_seg]
        sse0 = np.add.reduceat(np.einsum("ij,ij->i", ec, ec), starts) / count
        # Lags on a grid of the evaluation's step (5 ms), a found lag refined frame by frame afterwards: a 1 kHz
        # timeline's 101 lags cost what a 200 Hz one's 21 do.
        lags = np.arange(0, max_lag + 1, stride)
        n_hyp = k_points + 3
        sse = np.empty((n_hyp, lags.size, starts.size))  # (hypothesis, lag, segment)
        # Frame idx + k as frame idx - max_lag of the series from max_lag + k on: a view, not an index array.
        idx_low = idx - max_lag
        for h in range(n_hyp):
            a = directions[h]
            ea = ec @ a
            aa = float(a @ a)
            x, base = series[h], series[h][idx]
            for i, k in enumerate(lags.tolist()):
                d = x[max_lag + k if ahead[h] else max_lag - k :][idx_low] - base
                mean_d = np.add.reduceat(d, starts) / count
                cross = np.add.reduceat(d * ea, starts) / count
                sq = np.add.reduceat(d * d, starts) / count
                sse[h, i] = sse0 + 2.0 * cross + aa * (sq - mean_d**2)
        best_i = np.argmin(sse, axis=1)  # (hyp, segment)
        best = np.take_along_axis(sse, best_i[:, None, :], axis=1)[:, 0, :]
        winner = np.argmin(best, axis=0)
        lag_w = lags[best_i[winner, np.arange(starts.size)]]
        sse_w = best[winner, np.arange(starts.size)]
        # A segment whose two sides already agree within what a lag must remove says nothing: it neither flags
        # nor breaks a run.
        judged = sse0 > self.min_removed_share**2
        removed = sse0 - sse_w
        flagged = (
            judged
            & (lag_w >= 2)
            & (lag_w < lags[-1])
            & (lag_w * dt_ns * 1e-9 >= self.min_s)
            & (sse_w <= (1.0 - self.min_improvement) * sse0)
            & (removed >= self.min_removed_share**2)
        )
        # How far the segment clears the weaker of its two gates: the share of the mismatch removed against
        # ``min_improvement``, and the RMS removed against ``min_removed_share`` (1 at a threshold).
        with np.errstate(divide="ignore", invalid="ignore"):
            margin = np.minimum(
                removed / np.maximum(sse0, 1e-300) / self.min_improvement,
                np.sqrt(np.maximum(removed, 0.0)) / self.min_removed_share,
            )
        full_flag = np.zeros(n_seg, dtype=bool)
        full_flag[seg_ids] = flagged
        full_judged = np.zeros(n_seg, dtype=bool)
        full_judged[seg_ids] = judged
        full_winner = np.full(n_seg, -1)
        full_winner[seg_ids] = winner
        full_lag = np.zeros(n_seg, dtype=np.int64)
        full_lag[seg_ids] = lag_w
        full_margin = np.zeros(n_seg)
        full_margin[seg_ids] = margin
        have = np.flatnonzero(full_judged)
        out = []
        for h in range(n_hyp):
            mine = full_flag[have] & (full_winner[have] == h)
            for r0, r1 in runs(mine):
                if r1 - r0 < self.min_segments:
                    continue
                s0, s1 = int(have[r0]), int(have[r1 - 1])
                lag = int(np.median(full_lag[have[r0:r1]]))
                if stride > 1:
                    rows = (seg >= s0) & (seg <= s1)
                    fine = np.arange(max(0, lag - stride + 1), min(max_lag, lag + stride - 1) + 1)
                    cost = [self._run_sse(e[rows], shift(h, idx[rows], int(x)), directions[h]) for x in fine]
                    lag = int(fine[int(np.argmin(cost))])
                i0, i1 = self._change_points(idx, seg, e, shift, h, lag, directions[h], s0, s1)
                if not full_judged[s1 + 1 :].any():
                    i1 = n - 1  # nothing judged after it: not seen to end
                # As the offset detectors' confidences: half the run's median margin (0.5 at the thresholds).
                confidence = float(np.clip(np.median(full_margin[have[r0:r1]]) / 2.0, 0.0, 1.0))
                out.append(_Lag(h, lag, i0, i1, round(confidence, 3)))
        return out

    @staticmethod
    def _run_sse(e: F64, d: F64, a: F64) -> float:
        """The mismatch ``e`` (rows of a run of segments) moved by ``d`` · ``a`` (a hypothesis's shift), its
        offset removed (one over the run: a refinement, not a segment's judgement)."""
        r = e + d[:, None] * a[None, :]
        return float(np.sum((r - r.mean(axis=0)) ** 2))

    @staticmethod
    def _change_points(
        idx: I64,
        seg: I64,
        e: F64,
        shift: Callable[[int, I64, int], F64],
        h: int,
        lag: int,
        a: F64,
        s0: int,
        s1: int,
    ) -> tuple[int, int]:
        """First and last frame of hypothesis h's lag flagged on segments s0..s1 (``shift(h, frames, lag)``:
        its d on those frames, ``a`` its direction): where, frame by frame, the shift starts and stops fitting
        better (the improvement of each frame's squared mismatch, offsets removed per segment; the onset starts
        the largest suffix sum from a segment before s0 to the end of s0, the end closes the largest prefix sum
        from the start of s1 to a segment after it). Only those segments' frames are read."""

        def gain(rows: I64) -> F64:
            r0 = e[rows]
            r1 = r0 + shift(h, idx[rows], lag)[:, None] * a[None, :]
            out = np.zeros(rows.size)
            for g in np.unique(seg[rows]):
                m = seg[rows] == g
                r0g = r0[m] - r0[m].mean(axis=0)
                r1g = r1[m] - r1[m].mean(axis=0)
                out[m] = (r0g**2).sum(axis=1) - (r1g**2).sum(axis=1)
            return out

        head = _rows_between(seg, s0 - 1, s0)
        suffix = np.cumsum(gain(head)[::-1])[::-1]
        onset = int(head[int(np.argmax(suffix))])
        tail = _rows_between(seg, s1, s1 + 1)
        prefix = np.cumsum(gain(tail))
        end = int(tail[int(np.argmax(prefix))])
        return int(idx[onset]), int(idx[max(end, onset)])


def _rows_between(seg: I64, lo: int, hi: int) -> I64:
    """Indices of ``seg`` (ascending) with lo <= seg <= hi, found by bisection."""
    a = int(np.searchsorted(seg, lo, side="left"))
    b = int(np.searchsorted(seg, hi, side="right"))
    return np.arange(a, b)


def cross_check_lags(
    est: EstimateArrays,
    config: RobotConfig,
    ctx: DetectionContext,
    known: list[Finding] | None = None,
    matching: Matching | None = None,
    sensor_in_sole: Mapping[str, Any] | None = None,
) -> list[Finding]:
    """``PairLagCheck().check`` with the default thresholds."""
    return PairLagCheck().check(est, config, ctx, known, matching, sensor_in_sole)
