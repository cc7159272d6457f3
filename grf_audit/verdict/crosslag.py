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
- the F/T sensor's fz, tx or ty reads k late: that channel against the array's side k frames before.
The array's side goes through the F/T sensor's response first (``matching.response_of``: a robot's low-passed
estimate of the sole wrench), and point j's shift is that of its filtered reading (the filter is linear and
time-invariant on the regularised timeline). A segment is flagged for point j when its hypothesis is the best
of all, its lag at least ``min_s`` and two frames and inside the searched range, it removes
``min_improvement`` of the mismatch, and what it removes is at least ``min_removed_share`` of the body weight
(RMS over the three normalised components): on the simulator's healthy trials (every profile) the two sides
agree within 0.2-4 % of the body weight per segment and the best shift of any point by 15 ms or more raises
that mismatch in every segment, while a 30 ms lag of one point leaves 6-20 % that the right shift removes
(49-83 % of it on the 3 Hz icub profile, 94-99 % on the others).
An F/T channel's lag is left to the delay detector (its Fz is judged there on every profile); here it only
keeps a point from being blamed for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import RobotConfig
from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.windows import bins, median_step, runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType, overlaps_any
from grf_audit.verdict.matched import Matching, match_series
from grf_audit.verdict.residuals import EstimateArrays
from grf_audit.verdict.response import NO_RESPONSE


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
    ) -> list[Finding]:
        """Delay findings on pressure points, for every foot with both a pressure array and an F/T sensor. A
        lag on a point that ``known`` already has a delay finding on (overlapping in time) is not reported
        again."""
        out: list[Finding] = []
        if est.t_ns.size < 200:
            return out
        weight = est.total_mass_kg * GRAVITY_M_S2
        ft_present, p_present = set(est.measured_ft_wrench_sole), set(est.measured_pressure)
        for p in config.pressure_sensors:
            fts = [s for s in config.ft_sensors if s.foot == p.foot and s.name in ft_present]
            if not fts or p.name not in p_present:
                continue
            foot = config.feet[p.foot]
            response = NO_RESPONSE if matching is None else matching.response_of(fts[0].name)
            pts = foot.contact_points_sole
            # Point j's load as (Fz, Mx, My) about the sole origin, each normalised by its load scale.
            to_wrench = np.column_stack([np.ones(pts.shape[0]), pts[:, 1], -pts[:, 0]])
            norm = np.array([weight, weight * np.ptp(pts[:, 1]) / 2, weight * np.ptp(pts[:, 0]) / 2])
            points = match_series(est.t_ns, np.asarray(est.measured_pressure[p.name]), response, 1.0)
            ft = np.asarray(est.measured_ft_wrench_sole[fts[0].name])[:, 2:5] / norm
            for j, lag_n, i0, i1 in self._lags(est.t_ns, points, to_wrench / norm, ft):
                name = foot.point_names[j]
                t0, t1 = int(est.t_ns[i0]), int(est.t_ns[i1])
                lag_s = round(lag_n * median_step(est.t_ns) * 1e-9, 4)
                text = (
                    f"{p.name}.{name} lags by {lag_s * 1e3:.0f} ms against the other points and "
                    f"{fts[0].name} (Fz, Mx, My at the sole)"
                )
                end_s = ctx.end_s(t1, int(est.t_ns[-1]))
                f = Finding(p.name, name, FindingType.DELAY, ctx.to_s(t0), end_s, lag_s, "s", 0.8, text)
                if not overlaps_any(f, [k for k in known or [] if k.sensor == p.name and k.type == "delay"]):
                    out.append(f)
        return out

    def _lags(self, t_ns: I64, points: F64, to_wrench: F64, ft: F64) -> list[tuple[int, int, int, int]]:
        """(point, lag in frames, first frame, last frame) of every lag found; ``points`` (n, k) through the
        F/T's response, ``to_wrench`` (k, 3) and ``ft`` (n, 3) normalised."""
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

        def seg_var(x: F64) -> F64:
            """Per segment (those with frames), the summed variance of x's columns over its frames."""
            x2 = x if x.ndim == 2 else x[:, None]
            mean = np.add.reduceat(x2, starts, axis=0) / count[:, None]
            sq = np.add.reduceat(x2 * x2, starts, axis=0) / count[:, None]
            return np.maximum(sq - mean**2, 0.0).sum(axis=1)

        e = mismatch[idx]
        sse0 = seg_var(e)
        # Lags on a grid of the evaluation's step (5 ms), a found lag refined frame by frame afterwards: a 1 kHz
        # timeline's 101 lags cost what a 200 Hz one's 21 do.
        lags = np.arange(0, max_lag + 1, stride)
        # hyp: 0..k-1 a point read late, k..k+2 the F/T's fz, tx, ty read late; (hyp, lag, segment).
        sse = np.empty((k_points + 3, lags.size, starts.size))
        for h in range(k_points):
            a = to_wrench[h]
            for i, k in enumerate(lags):
                d = points[idx + k, h] - points[idx, h]
                sse[h, i] = seg_var(e + d[:, None] * a[None, :])
        for c in range(3):
            for i, k in enumerate(lags):
                shifted = e.copy()
                shifted[:, c] += side[idx - k, c] - side[idx, c]
                sse[k_points + c, i] = seg_var(shifted)
        best_i = np.argmin(sse, axis=1)  # (hyp, segment)
        best = np.take_along_axis(sse, best_i[:, None, :], axis=1)[:, 0, :]
        winner = np.argmin(best, axis=0)
        lag_w = lags[best_i[winner, np.arange(starts.size)]]
        sse_w = best[winner, np.arange(starts.size)]
        # A segment whose two sides already agree within what a lag must remove says nothing: it neither flags
        # nor breaks a run.
        judged = sse0 > self.min_removed_share**2
        flagged = (
            judged
            & (winner < k_points)
            & (lag_w >= 2)
            & (lag_w < lags[-1])
            & (lag_w * dt_ns * 1e-9 >= self.min_s)
            & (sse_w <= (1.0 - self.min_improvement) * sse0)
            & (sse0 - sse_w >= self.min_removed_share**2)
        )
        full_flag = np.zeros(n_seg, dtype=bool)
        full_flag[seg_ids] = flagged
        full_judged = np.zeros(n_seg, dtype=bool)
        full_judged[seg_ids] = judged
        full_winner = np.full(n_seg, -1)
        full_winner[seg_ids] = winner
        full_lag = np.zeros(n_seg, dtype=np.int64)
        full_lag[seg_ids] = lag_w
        have = np.flatnonzero(full_judged)
        out = []
        for h in range(k_points):
            mine = full_flag[have] & (full_winner[have] == h)
            for r0, r1 in runs(mine):
                if r1 - r0 < self.min_segments:
                    continue
                s0, s1 = int(have[r0]), int(have[r1 - 1])
                lag = int(np.median(full_lag[have[r0:r1]]))
                if stride > 1:
                    rows = (seg >= s0) & (seg <= s1)
                    fine = np.arange(max(0, lag - stride + 1), min(max_lag, lag + stride - 1) + 1)
                    cost = [self._run_sse(e[rows], points, idx[rows], h, to_wrench[h], int(x)) for x in fine]
                    lag = int(fine[int(np.argmin(cost))])
                i0, i1 = self._change_points(idx, seg, e, points, h, to_wrench[h], lag, s0, s1)
                if not full_judged[s1 + 1 :].any():
                    i1 = n - 1  # nothing judged after it: not seen to end
                out.append((h, lag, i0, i1))
        return out

    @staticmethod
    def _run_sse(e: F64, points: F64, rows: I64, h: int, a: F64, lag: int) -> float:
        """The mismatch ``e`` (rows of a run of segments) left with point h read ``lag`` frames ahead, its
        offset removed (one over the run: a refinement, not a segment's judgement)."""
        r = e + (points[rows + lag, h] - points[rows, h])[:, None] * a[None, :]
        return float(np.sum((r - r.mean(axis=0)) ** 2))

    def _change_points(
        self,
        idx: I64,
        seg: I64,
        e: F64,
        points: F64,
        h: int,
        a: F64,
        lag: int,
        s0: int,
        s1: int,
    ) -> tuple[int, int]:
        """First and last frame of point h's lag flagged on segments s0..s1: where, frame by frame, the shifted
        point starts and stops fitting better (the improvement of each frame's squared mismatch, offsets
        removed per segment; the onset starts the largest suffix sum from a segment before s0 to the end of
        s0, the end closes the largest prefix sum from the start of s1 to a segment after it)."""
        d = points[idx + lag, h] - points[idx, h]
        r1 = e + d[:, None] * a[None, :]
        gain = np.zeros(idx.size)
        for g in np.unique(seg):
            m = seg == g
            r0g = e[m] - e[m].mean(axis=0)
            r1g = r1[m] - r1[m].mean(axis=0)
            gain[m] = (r0g**2).sum(axis=1) - (r1g**2).sum(axis=1)
        head = np.flatnonzero((seg >= s0 - 1) & (seg <= s0))
        suffix = np.cumsum(gain[head][::-1])[::-1]
        onset = int(head[int(np.argmax(suffix))])
        tail = np.flatnonzero((seg >= s1) & (seg <= s1 + 1))
        prefix = np.cumsum(gain[tail])
        end = int(tail[int(np.argmax(prefix))])
        return int(idx[onset]), int(idx[max(end, onset)])


def cross_check_lags(
    est: EstimateArrays,
    config: RobotConfig,
    ctx: DetectionContext,
    known: list[Finding] | None = None,
    matching: Matching | None = None,
) -> list[Finding]:
    """``PairLagCheck().check`` with the default thresholds."""
    return PairLagCheck().check(est, config, ctx, known, matching)
