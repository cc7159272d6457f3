"""A time offset: the sensor reads what the estimate said a little earlier."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import bins, median_step, runs, window_span
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType, overlaps_any
from grf_audit.verdict.floors import FLOORS, channel_floors
from grf_audit.verdict.residuals import ChannelResidual
from grf_audit.verdict.response import lowpass

Lags = NDArray[np.int64]
Seg = NDArray[np.integer]
# A lagging reading varies as the shifted estimate does; where it varies less than this share of it (in
# variance), no gross lag is judged.
VARYING_SHARE = 0.25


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

    A low-passed reading (its sensor's response has a filter: ``ch.bandwidth_hz``) remembers what the foot
    carried a few time constants before, and the expected value, passed through the same filter, remembers the
    estimate's split of the load between the feet in double support, which nothing observes. Its stance
    frames after a touchdown, and its swing frames after a lift-off, are as far off as that split is (on a
    healthy simulated trial at 5 Hz they align best 50 ms late; a 30 ms lag then fits 70-80 ms). So on such a
    reading only the frames whose filter memory, over the whole searched lag range before them, holds less
    than ``memory_share`` of frames where the foot's wrench is not determined are searched
    (``settled_frames``), in stance (with the mismatch gate) and in swing. In swing the sensor, above the
    foot, reads the foot's own weight and inertial force, which the kinematics determine: a lagging reading
    follows the swing foot's motion late (a healthy one aligns within 0-5 ms on the simulator's profiles and
    on iCub's log), where the swing foot's force varies enough (``min_swing_signal``).

    Beside slow encoders a segment holds few settled stance frames (a 3 Hz filter at 100 Hz: 7-11). Where
    they are too few, the segment's one stance is searched on its frames past the lag range after the
    touchdown (the offset the segment's search removes takes that stance's memory of the split), and such a
    segment, like one of few frames, counts only where its mismatch stands well above the trial's quieter
    segments' (a lag sets in; the estimate's own timing error is there throughout).
    """

    emits = (FindingType.DELAY,)

    # Segments: one gait cycle or so, so that a delay of a few seconds spans two whole ones and a segment
    # holds a single-support stance (100 frames at least).
    segment_s: float = 1.0
    min_segments: int = 2
    max_s: float = 0.1  # lags searched up to this
    min_s: float = 0.015  # the estimate's own timing is good to a few ms (its derivative windows span 31 ms)
    min_improvement: float = 0.3
    # Frames a segment's stance search needs. A count, not a duration: its gates were set on 1 kHz trials,
    # and beside slower encoders a segment's fewer stance frames fit a lag to the estimate's own error (iCub's
    # log at 100 Hz: torque mismatches of 1.5-5 N·m, 60-70 ms "lags" that remove 40 % of them; a healthy Fz of
    # the real profile at 200 Hz aligns 55-60 ms late in every segment of 53-68 frames, 12-15 N of mismatch,
    # above a quarter of the floor), so a raw reading's slower timeline is not judged in stance...
    min_stance_frames: int = 100
    # ... and a low-passed reading's segment of fewer frames, down to ``min_stance_s`` of them and
    # ``min_stance_frames_smooth`` at least (a fast gait's single support beside 200 Hz encoders holds 20-30
    # settled ones, a nominal one 40-55), only by the gate against the trial's quieter segments (below), its
    # factor raised by the square root of the missing share of ``few_frames`` (x 1.41 at 20 frames). So is a
    # segment whose settled frames are fewer than that (a 3 Hz filter beside 100 Hz encoders leaves 7-11 a
    # single support: the icub profile, iCub's log), searched on its stance's frames past the lag reach
    # instead: on healthy trials of the icub profile (four gaits) and on iCub's log such segments' lags stand
    # at most 1.8 times the quieter segments' spread; a 30-50 ms lag of a low-passed Fy or My 2.8-13 times, of
    # an Fz 2.8-3.1 at 50 ms, of an Mz 1.0-1.7 (not found). At 200 Hz a healthy low-passed Fx aligns best
    # within 0-10 ms, removing at most 11 % of the mismatch, an 80 ms lag of it 80-85 ms, removing 96 %.
    min_stance_s: float = 0.1
    min_stance_frames_smooth: int = 20
    few_frames: int = 40
    # Frames a segment's settled swing search needs (low-passed readings): a duration, 0.1 s, so that a 100 Hz
    # timeline is judged as a 1 kHz one, and never fewer than ``min_frames`` (a variance of a few frames says
    # nothing).
    min_frames_s: float = 0.1
    min_frames: int = 10
    # Share of a low-passed reading's filter memory that may lie on frames where the foot's wrench is not
    # determined (double support, transitions): e^-4, four time constants after the last such frame.
    memory_share: float = 0.02
    # In settled swing, the foot's inertial force (the expected value's spread over the segment's frames) must
    # stand this many times above the mismatch the best lag leaves: a shear force or a torque that the swing
    # foot's motion barely changes is at the level of what the foot's model leaves there, which a shift fits as
    # well as any other (1-3 times on the simulator's healthy profiles; a lagging Fz: 6-55).
    min_swing_signal: float = 4.0
    # ... and the lag's mismatch there within this factor (RMS) of what the best offset, gain and drift of
    # the foot's force leave (a lag of the simulator's profiles: 0.5-1.7; a gain or a drift: 2-5).
    max_scale_fit: float = 1.5
    # On a low-passed reading, segments are judged only where the residual's spread exceeds this share of the
    # stance trust floor, or this many times the trial's quieter stance segments' spread (the lower quartile
    # over its judged segments, ``min_typical_segments`` of them at least): a lag that sets in stands out from
    # the segments before it. The floor is what the estimate vouches for on any trial; where this trial's
    # stance estimate does much better (a low-passed Fx beside 200 Hz encoders: 3-4 N against a 45 N floor),
    # a 50 ms lag's 10-11 N stays under the floor's share. On healthy trials of the real profile (200 Hz
    # encoders, 8 Hz filter; five recordings, four gaits) a segment whose lag passes every other test stands
    # at most 1.7 times that spread with 40 frames or more, 2.0 with 20-25; a 50 ms lag from mid-trial stands
    # 2.4-4.3 times it (Fx, Fy) and 6.6 (Mz, 22-27 frames). The estimate's own timing error is the same
    # throughout a trial (a healthy Fz there aligns 40-60 ms late in every segment) and does not stand out.
    min_mismatch_floors: float = 0.25
    min_mismatch_typical: float = 2.2
    typical_quantile: float = 0.25
    min_typical_segments: int = 4
    # A gross lag, beyond the fine search's reach (a reading buffered, or stamped on receipt), leaves errors of
    # the load's own size at every contact change (a 0.2 s Fz lag: 350 N RMS), which the fine search, its best
    # lag at its edge, and the other detectors (a clip, spikes, or nothing) had misread. It is searched on its
    # own (``_gross_lags``), up to ``gross_max_s``, first on every frame and then on the determined ones alone,
    # in the segments whose unshifted mismatch exceeds ``gross_min_mismatch_floors`` stance trust floors: a
    # segment is flagged where a lag of ``gross_min_share`` x ``max_s`` or more removes ``gross_improvement``
    # of its squared mismatch, and ``min_segments`` successive flagged ones make a finding (a segment between
    # them that the lag helps by ``gross_weak_improvement``, or that cannot judge it, neither flags nor breaks
    # the run). Searched to 0.4 s, healthy icub-profile Fx readings, which carry their own cross-talk, aligned
    # 0.27-0.31 s late in a few segments (half a step: one foot's load pattern onto the other's); to 0.3 s, no
    # healthy trial of four gaits on the real-robot profiles nor iCub's log has a gross lag, and 0.12-0.25 s
    # lags are found (synthetic low-passed Fz; simulated Fz, Mx, Mz beside 100-200 Hz encoders).
    gross_max_s: float = 0.3
    # The coarse search's lag step, and the spacing of the frames it compares (a segment's variance over 20 ms
    # samples is as telling: a lag's dip is 40-60 ms wide), refined frame by frame where it found one.
    gross_step_s: float = 0.02
    gross_min_share: float = 0.75
    gross_improvement: float = 0.75
    gross_min_frames_s: float = 0.2
    gross_min_mismatch_floors: float = 0.5
    gross_weak_improvement: float = 0.5
    # Frames of the lag search that share one way of computing it, and computed at once (its (lags, frames)
    # temporaries fit a cache); see _segment_lagged_mse.
    chunk: int = 1 << 15
    block: int = 1 << 13

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        if ch.t_ns.size < 200:
            return []
        dt = median_step(ch.t_ns) * 1e-9
        max_lag = max(2, int(round(self.max_s / dt)))
        min_swing = max(self.min_frames, int(round(self.min_frames_s / dt)))
        smooth = ch.bandwidth_hz is not None  # a low-passed reading (its sensor's response, matched.py)
        min_stance = self.min_stance_frames
        min_searched = (
            max(self.min_stance_frames_smooth, int(round(self.min_stance_s / dt))) if smooth else min_stance
        )
        seg = bins(ch.t_ns, int(self.segment_s * 1e9))
        n_seg = int(seg[-1]) + 1
        finite = np.isfinite(ch.measured)
        # Of a low-passed reading, only the frames whose filter memory is of determined frames (class
        # docstring).
        settled = settled_frames(ch, max_lag, self.memory_share) if smooth else np.ones_like(finite)
        stance_frames = ch.stance & finite & settled
        unsettled_seg = np.zeros(n_seg, dtype=bool)
        if smooth:
            # Where a segment's settled frames are too few, its stance frames past the lag search's reach after
            # the touchdown, those of one stance (each stance carries its own share of the double support's
            # memory, which the segment's offset takes), judged only against the trial's quieter segments.
            unsettled_seg = np.bincount(seg[stance_frames], minlength=n_seg) < min_searched
            reach = _one_stance_per_segment(ch.stance & finite & reach_frames(ch, max_lag), ch.stance, seg)
            stance_frames = np.where(unsettled_seg[seg], reach, stance_frames)
        stance = self._segment_lags(ch, stance_frames, seg, n_seg, max_lag, min_searched)
        n_stance = np.bincount(seg[stance_frames], minlength=n_seg)
        # On a low-passed reading, a segment whose mismatch is already within what the estimate vouches for in
        # stance says nothing of timing: the smooth reading's small residual is lowered by a lag that follows
        # the estimate's own error, not the sensor's clock. (A raw reading's small lag on a slowly varying
        # single-support Fz is still one: 30 ms there leaves a few newtons.)
        stance_floor = channel_floors(ch, FLOORS, ctx.model)[1]
        typical = np.inf
        if np.count_nonzero(stance.judged) >= self.min_typical_segments:
            typical = float(np.quantile(np.sqrt(stance.sse0[stance.judged]), self.typical_quantile))
        few = np.maximum(1.0, self.few_frames / np.maximum(n_stance, 1))  # > 1: judged on fewer frames
        floor_judged = (n_stance >= min_stance) & ~unsettled_seg
        mismatched = (
            np.logical_not(smooth)
            | (floor_judged & (stance.sse0 > (self.min_mismatch_floors * stance_floor) ** 2))
            | (stance.sse0 > few * (self.min_mismatch_typical * typical) ** 2)
        )
        flagged = stance.judged & mismatched & self._lagging(stance, dt, max_lag)
        # A stance segment the gate leaves out says nothing either way: it neither flags nor breaks a run.
        lag_n, judged = stance.lag_n, stance.judged & mismatched
        usable = ch.swing | ch.stance
        telling = judged.copy()  # the segments that can break a run of flagged ones
        if smooth:
            swing = self._segment_lags(ch, ch.swing & settled & finite, seg, n_seg, max_lag, min_swing)
            informative = swing.signal > self.min_swing_signal**2 * swing.best_sse
            # Over a settled stretch of swing, a shift of the foot's force and a scale or a ramp of it look
            # alike: a lag must fit about as well as the best offset, gain and drift do (it does, within
            # ``max_scale_fit`` of their mismatch's RMS), where a gain or a drift fits 2-5 times better.
            frames = ch.swing & settled & finite
            scaled = _scaled_ramp_mse(ch, frames, seg, n_seg, min_swing)
            not_scale = swing.best_sse <= self.max_scale_fit**2 * scaled
            swing_flagged = swing.judged & informative & not_scale & self._lagging(swing, dt, max_lag)
            lag_n = np.where(swing_flagged | ~judged, swing.lag_n, lag_n)
            flagged |= swing_flagged
            judged = judged | swing.judged
            # A swing whose foot's force a shift barely moves, or moves as a scale or a ramp does, says
            # nothing of a lag either way: it does not break a run (a 50 ms My lag beside 100 Hz encoders,
            # flagged in two stances, had such a swing between them), though it still tells that the
            # reading was seen after a run.
            telling |= swing.judged & informative & not_scale
            usable = usable & settled
        # Runs of flagged segments among the judged ones: a segment without stance frames says nothing.
        out = self._run_findings(ch, ctx, dt, seg, flagged, telling, judged, lag_n, usable, 0)
        # Gross lags: on every frame first (a contact change's mismatch, the load's own size, is what a shift
        # removes; the estimate's split of the double support is within a share of it), then on the
        # determined frames alone (where the double support's split is as large as the mismatch: Mz).
        # A lag the fine search found stands; one that both gross searches found is one finding over both
        # spans (a 0.2 s My lag from 5 s: 5-10 s on the determined frames, 7.9 s on every frame, where a
        # segment with few determined frames broke the run).
        every = finite & np.isfinite(ch.expected)
        fine = list(out)
        gross: list[Finding] = []
        for frames in (every, every & (ch.stance | ch.swing)):
            for g in self._gross_lags(ch, ctx, dt, seg, n_seg, frames, stance_floor):
                if overlaps_any(g, fine):
                    continue
                same = [f for f in gross if overlaps_any(g, [f])]
                gross = [f for f in gross if not any(f is o for o in same)] + [_joined([g, *same])]
        return fine + gross

    def _gross_lags(
        self,
        ch: ChannelResidual,
        ctx: DetectionContext,
        dt: float,
        seg: NDArray[np.int32],
        n_seg: int,
        frames: NDArray[np.bool_],
        stance_floor: float,
    ) -> list[Finding]:
        """Lags from ``gross_min_share`` x ``max_s`` to ``gross_max_s`` (class docstring: ``gross_max_s``),
        searched per segment on ``frames``, only in segments whose unshifted mismatch there exceeds
        ``gross_min_mismatch_floors`` stance trust floors; ``min_segments`` successive flagged segments make a
        finding, placed as the fine search's are."""
        min_frames = max(self.min_frames, int(round(self.gross_min_frames_s / dt)))
        zero = np.zeros((1, 1), dtype=np.int64)
        sse0 = self._lagged_mse(ch, np.flatnonzero(frames), seg, n_seg, zero, min_frames)[:, 0]
        judged = np.isfinite(sse0)
        gate = (self.gross_min_mismatch_floors * stance_floor) ** 2
        candidate = judged & (sse0 > gate)
        if np.count_nonzero(candidate) < self.min_segments:
            return []
        top = int(round(self.gross_max_s / dt))
        low = int(np.ceil(self.gross_min_share * self.max_s / dt))
        step = max(1, int(round(self.gross_step_s / dt)))
        idx = np.flatnonzero(frames & candidate[seg])
        # The coarse search on one frame in ``step`` (``gross_step_s``: at 1 kHz a twentieth of the cost, and
        # on a healthy channel all there is), the fine one frame by frame where the coarse one found a lag.
        coarse = np.arange(0, top + 1, step)
        coarse_ratio = _gross_lag_ratios(
            ch,
            idx[::step],
            frames,
            seg,
            n_seg,
            coarse[None, :],
            max(self.min_frames, min_frames // step),
            gate,
        )
        best = coarse[np.argmin(coarse_ratio, axis=1)]
        lag_n, ratio = best, coarse_ratio.min(axis=1)
        promising = ratio < 1.0 - self.gross_weak_improvement
        if promising.any():
            fine = np.clip(best[:, None] + np.arange(-step, step + 1)[None, :], 0, top)
            fine_ratio = _gross_lag_ratios(
                ch, idx[promising[seg[idx]]], frames, seg, n_seg, fine, min_frames, gate
            )
            k = np.argmin(fine_ratio, axis=1)
            lag_n = np.where(promising, fine[np.arange(n_seg), k], lag_n)
            ratio = np.where(promising, fine_ratio[np.arange(n_seg), k], ratio)
        shifted = candidate & (lag_n >= max(2, low)) & (lag_n < top)
        flagged = shifted & (ratio < 1.0 - self.gross_improvement)
        # A segment the shift helps less (a low-passed reading's stance remembers the double support, which
        # no shift aligns) neither flags nor breaks a run.
        weak = shifted & ~flagged & (ratio < 1.0 - self.gross_weak_improvement)
        # Nor does one that cannot judge the lag the flagged segments found: shifted by it, too few of its
        # frames meet others of ``frames``, or those do not mismatch unshifted (a swing whose contact changes,
        # where a lag shows, are compared with undetermined frames: a 0.2 s Mx lag's middle segment).
        if not flagged.any():
            return []
        at = int(np.argmin(np.abs(coarse - np.median(lag_n[flagged]))))
        blind = candidate & ~flagged & ~np.isfinite(coarse_ratio[:, at])
        # Placed frame by frame, a shift that helps over less than a segment is no lag of the sensor's clock.
        telling = judged & ~weak & ~blind
        min_span_ns = int(self.segment_s * 1e9)
        return self._run_findings(ch, ctx, dt, seg, flagged, telling, judged, lag_n, frames, min_span_ns)

    def _run_findings(
        self,
        ch: ChannelResidual,
        ctx: DetectionContext,
        dt: float,
        seg: NDArray[np.int32],
        flagged: NDArray[np.bool_],
        telling: NDArray[np.bool_],
        judged: NDArray[np.bool_],
        lag_n: Lags,
        usable: NDArray[np.bool_],
        min_span_ns: int,
    ) -> list[Finding]:
        """A lag finding per run of ``min_segments`` or more flagged segments among the ``telling`` ones, at
        the run's median lag, placed frame by frame on the ``usable`` frames (``_lag_change_points``); one
        that nothing judged follows lasts to the end, and one placed shorter than ``min_span_ns`` is none."""
        out = []
        last_t = int(ch.t_ns[-1])
        have = np.flatnonzero(telling)
        for r0, r1 in runs(flagged[have]):
            if r1 - r0 < self.min_segments:
                continue  # a lag persists; one segment can be a step (a bias's onset) that a shift mimics
            s0, s1 = int(have[r0]), int(have[r1 - 1]) + 1
            lag = int(np.median(lag_n[have[r0:r1]]))
            i0, i1 = window_span(seg, s0, s1)
            t0, t1 = _lag_change_points(ch, i0, i1 + 1, lag, int(self.segment_s / dt), usable)
            if not judged[s1:].any():
                t1 = last_t  # nothing judged after it: not seen to end
            elif t1 - t0 < min_span_ns:
                continue
            mag = lag * dt
            text = f"{ch.sensor}.{ch.channel} lags the estimate by {mag * 1e3:.0f} ms"
            out.append(finding(ch, ctx, FindingType.DELAY, t0, t1, round(mag, 4), "s", 0.8, text))
        return out

    def _segment_lags(
        self,
        ch: ChannelResidual,
        frames: NDArray[np.bool_],
        seg: Seg,
        n_seg: int,
        max_lag: int,
        min_frames: int,
    ) -> SegmentLags:
        """Per segment, the lag (frames) that best aligns the measured value with the expected one on
        ``frames``: a coarse search over non-negative lags, then refined around the best one; every segment at
        once."""
        count = np.bincount(seg[frames], minlength=n_seg)
        idx = np.flatnonzero(frames & (count >= min_frames)[seg])
        step = max(1, max_lag // 20)
        coarse = np.arange(0, max_lag + 1, step)
        mse = self._lagged_mse(ch, idx, seg, n_seg, coarse[None, :], min_frames)
        best_coarse = coarse[np.argmin(mse, axis=1)]
        lo = np.maximum(0, best_coarse - step)
        hi = np.minimum(max_lag, best_coarse + step)
        fine = lo[:, None] + np.arange(2 * step + 1)[None, :]  # per segment; beyond hi masked below
        fine_mse = self._lagged_mse(ch, idx, seg, n_seg, np.minimum(fine, hi[:, None]), min_frames)
        fine_mse = np.where(fine <= hi[:, None], fine_mse, np.inf)
        k_best = np.argmin(fine_mse, axis=1)
        sse0 = mse[:, 0]
        return SegmentLags(
            lag_n=fine[np.arange(n_seg), k_best],
            best_sse=fine_mse[np.arange(n_seg), k_best],
            sse0=sse0,
            judged=np.isfinite(sse0) & (sse0 > 0),
            signal=_segment_variance(ch.expected, idx, seg, n_seg),
        )

    def _lagging(self, s: SegmentLags, dt: float, max_lag: int) -> NDArray[np.bool_]:
        """Segments whose best lag is a sensor's: positive, at least ``min_s`` and two samples, and removing
        ``min_improvement`` of the squared mismatch. A lag at the edge of the searched range is no estimate
        (the fit would go on improving beyond it: a scale error on a ramping load, not a shift)."""
        return (
            (s.lag_n >= 2)
            & (s.lag_n < max_lag)
            & (s.lag_n * dt >= self.min_s)
            & (s.best_sse < (1.0 - self.min_improvement) * s.sse0)
        )

    def _lagged_mse(
        self, ch: ChannelResidual, idx: I64, seg: Seg, n_seg: int, lags: Lags, min_frames: int
    ) -> F64:
        return _segment_lagged_mse(
            ch.expected, ch.measured, idx, seg, n_seg, lags, self.chunk, self.block, min_frames
        )


@dataclass(frozen=True)
class SegmentLags:
    """Per segment: the best lag (frames), the mismatch's variance at it and at no lag, and whether the
    segment had enough frames to be judged."""

    lag_n: Lags
    best_sse: F64
    sse0: F64
    judged: NDArray[np.bool_]
    signal: F64  # the expected value's variance over the segment's frames: what a shift can move


def _joined(found: list[Finding]) -> Finding:
    """One lag finding over the spans of ``found`` (a channel's overlapping ones), sized as the longest."""
    end = None if any(f.end_s is None for f in found) else max(f.end_s for f in found if f.end_s is not None)
    longest = max(found, key=lambda f: (np.inf if f.end_s is None else f.end_s) - f.start_s)
    return replace(longest, start_s=min(f.start_s for f in found), end_s=end)


def _gross_lag_ratios(
    ch: ChannelResidual,
    idx: I64,
    frames: NDArray[np.bool_],
    seg: Seg,
    n_seg: int,
    lags: Lags,
    min_frames: int,
    gate: float,
) -> F64:
    """Per segment and lag L ((1, k) for all segments or (n_seg, k) per segment), var(measured - expected(t -
    L)) / var(measured - expected(t)), both over the frames among ``idx`` whose frame L earlier is among
    ``frames`` too, each about its own mean (an offset is no lag): the frames differ from lag to lag, so each
    lag's ratio is taken on its own frames. inf where fewer than ``min_frames`` count, or where the unshifted
    mismatch's variance there is within ``gate`` (nothing for a shift to remove), or the reading's own is
    under ``VARYING_SHARE`` of the shifted estimate's (a reading that does not vary has nothing to shift: a
    stuck one's mismatch with the shifted estimate is the estimate's spread over other frames, which can be a
    quarter of its spread over these)."""
    out = np.full((n_seg, lags.shape[1]), np.inf)
    g_all = seg[idx]
    for k in range(lags.shape[1]):
        lag = lags[g_all, k] if lags.shape[0] > 1 else np.full(idx.size, lags[0, k])
        j = idx - lag
        ok = (j >= 0) & frames[np.maximum(j, 0)]
        i, jj, g = idx[ok], j[ok], g_all[ok]
        n = np.bincount(g, minlength=n_seg).astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            var = []
            m = ch.measured[i]
            for d in (m - ch.expected[jj], m - ch.expected[i], m, ch.expected[jj]):
                mean = np.bincount(g, d, minlength=n_seg) / n
                var.append(np.bincount(g, d * d, minlength=n_seg) / n - mean**2)
            judged = (n >= min_frames) & (var[1] > gate) & (var[2] > VARYING_SHARE * var[3])
            out[:, k] = np.where(judged, var[0] / var[1], np.inf)
    return out


def _scaled_ramp_mse(
    ch: ChannelResidual, frames: NDArray[np.bool_], seg: Seg, n_seg: int, min_frames: int
) -> F64:
    """Per segment, the mean squared mismatch left on ``frames`` by the best ``measured ≈ a + b·expected +
    c·t`` (an offset, a gain, a drift; no shift): inf where fewer than ``min_frames`` frames count."""
    out = np.full(n_seg, np.inf)
    ok = frames & np.isfinite(ch.expected) & np.isfinite(ch.measured)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    s_of = seg[idx]
    bounds = np.flatnonzero(np.diff(s_of)) + 1
    for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [idx.size]]), strict=True):
        if b - a < min_frames:
            continue
        i = idx[a:b]
        t = (ch.t_ns[i] - ch.t_ns[i[0]]) * 1e-9
        x = np.column_stack([np.ones(i.size), ch.expected[i], t])
        coef, *_ = np.linalg.lstsq(x, ch.measured[i], rcond=None)
        out[s_of[a]] = float(np.mean((ch.measured[i] - x @ coef) ** 2))
    return out


def _segment_variance(x: F64, idx: I64, seg: Seg, n_seg: int) -> F64:
    """Per segment, the variance of ``x`` over its frames among ``idx`` where it is finite (NaN: none)."""
    v = x[idx]
    ok = np.isfinite(v)
    g = seg[idx][ok]
    n = np.bincount(g, minlength=n_seg).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(g, v[ok], minlength=n_seg) / n
        return np.bincount(g, v[ok] ** 2, minlength=n_seg) / n - mean**2


def settled_frames(ch: ChannelResidual, reach: int, share: float) -> NDArray[np.bool_]:
    """Frames of a low-passed channel whose filter memory, at them and at every frame up to ``reach`` frames
    before, holds less than ``share`` of frames where the foot's wrench is not determined (neither swing nor
    single-support stance): the undetermined frames' indicator passed through the channel's filter."""
    undetermined = (~(ch.swing | ch.stance)).astype(np.float64)
    memory = lowpass(ch.t_ns, undetermined, ch.bandwidth_hz)
    return _none_within(memory >= share, reach)


def reach_frames(ch: ChannelResidual, reach: int) -> NDArray[np.bool_]:
    """Frames none of whose ``reach`` frames before (itself included) is one where the foot's wrench is not
    determined (neither swing nor single-support stance): a lag search's shifted expected value stays on
    determined frames, whatever the filter remembers."""
    return _none_within(~(ch.swing | ch.stance), reach)


def _none_within(bad: NDArray[np.bool_], reach: int) -> NDArray[np.bool_]:
    """Frames none of whose ``reach`` frames before (itself included) is ``bad``."""
    count = np.concatenate([[0], np.cumsum(bad)])
    j = np.arange(bad.size)
    return (count[j + 1] - count[np.maximum(0, j - reach)]) == 0


def _one_stance_per_segment(
    frames: NDArray[np.bool_], stance: NDArray[np.bool_], seg: Seg
) -> NDArray[np.bool_]:
    """``frames`` less, in each segment, those outside the stance run that holds most of them."""
    run = np.cumsum(np.diff(stance.astype(np.int8), prepend=np.int8(0)) == 1)  # each stance run's number
    idx = np.flatnonzero(frames)
    out = np.zeros_like(frames)
    if idx.size == 0:
        return out
    key = seg[idx].astype(np.int64) * (int(run[-1]) + 2) + run[idx]
    keys, first, counts = np.unique(key, return_index=True, return_counts=True)
    seg_of = seg[idx[first]]
    # Per segment the key with most frames (np.unique sorts keys, so a segment's keys are contiguous).
    order = np.lexsort((-counts, seg_of))
    best = keys[order[np.r_[True, np.diff(seg_of[order]) != 0]]]
    out[idx[np.isin(key, best)]] = True
    return out


def _segment_lagged_mse(
    expected: F64,
    measured: F64,
    idx: I64,
    seg: Seg,
    n_seg: int,
    lags: Lags,
    chunk: int,
    block: int,
    min_frames: int = 100,
) -> F64:
    """Per segment and lag, the variance of measured - expected(t - lag) over the frames ``idx`` of that
    segment where both are finite; ``lags`` (1, k) for all segments or (n_seg, k) per segment. inf where fewer
    than ``min_frames`` frames count, or where the lag reaches before the first frame of the segment's frames.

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
            out[s_of[f0 + rel]] = _block_mse(
                expected, measured, idx[f0:f1], s_of[f0:f1], rel, lags, shifted, min_frames
            )
            b0 = b1
        c0 = c1
    return out


def _whole_segments(ends: I64, c0: int, frames: int, n: int) -> int:
    """End (exclusive) of the run of whole segments from c0 that holds about ``frames`` frames (one at
    least)."""
    c1 = int(np.searchsorted(ends, ends[c0 - 1] + frames if c0 else frames, side="right"))
    return min(n, max(c1, c0 + 1))


def _block_mse(
    expected: F64, measured: F64, i: I64, g: Seg, rel: I64, lags: Lags, shifted: bool, min_frames: int
) -> F64:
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
    return np.where((n >= min_frames) & reach, var, np.inf)


def _lag_change_points(
    ch: ChannelResidual, i0: int, i1: int, lag: int, reach: int, usable: NDArray[np.bool_]
) -> tuple[int, int]:
    """Onset and end (ns) of a lag found on frames [i0, i1), placed where the lagged fit starts and stops
    being the better one.

    The segments only say which of them carried the lag. On the ``usable`` frames (swing and stance; of a
    low-passed reading, those whose expected value is determined: ``settled_frames``), the
    improvement of each frame's squared mismatch when the expected value is shifted by ``lag`` is d(t)
    (negative where the sensor does not lag: shifting then hurts); the onset is the frame t* within ``reach``
    frames of i0 that maximises the sum of d over [t*, i0 + reach), the end the one within ``reach`` of i1 that
    maximises the sum over [i1 - reach, end). Each side's offset is removed first, as in the lag search.
    """
    n = ch.t_ns.size
    lo, hi = max(lag, i0 - reach), min(n, i1 + reach)
    obs = usable[lo:hi] & np.isfinite(ch.measured[lo:hi])
    e_now, e_then = ch.expected[lo:hi], ch.expected[lo - lag : hi - lag]
    obs &= np.isfinite(e_now) & np.isfinite(e_then)
    m = ch.measured[lo:hi]
    if obs.sum() < 20:
        return int(ch.t_ns[i0]), int(ch.t_ns[i1 - 1])
    # Each stretch's offset on its own: stretches sit at different levels (the estimate's error in stance, a
    # swing foot's inertia; a lag leaves a level of its own on a stance of a low-passed reading), and one
    # median over the healthy and the lagging ones would make a healthy stretch prefer the shift.
    r0 = _without_stretch_offsets(m - e_now, obs)
    r1 = _without_stretch_offsets(m - e_then, obs)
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


def _without_stretch_offsets(r: F64, obs: NDArray[np.bool_]) -> F64:
    """``r`` less, on each run of ``obs`` frames, the median of that run."""
    out = r.copy()
    for a, b in runs(obs):
        out[a:b] -= np.median(r[a:b])
    return out
