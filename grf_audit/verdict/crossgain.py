"""A pressure point's gain, told from its foot's F/T sensor: the two redundant sensors' scale, no estimate.

A foot's pressure array and its ankle F/T sensor measure the same three normal-load combinations (Fz, Mx and
My about the sole origin). When point j reads g times its load, the array's side differs from the F/T's by
(1 − 1/g) · p_j · (1, y_j, −x_j), p_j the point's own reading: in every phase, double support included, where
the estimate is blind, and nothing where the point is unloaded. The estimate-based gain detector judges a
point only through the foot's observable combinations in single-support stance, where 100-200 Hz encoders
and a low-passed F/T leave few frames and a wide floor; the sum cross-check (crosscheck.py) judges the sum
alone, whose healthy mismatch beside a low-passed F/T sensor (the array's side through the identified
response against the sensor's own filter, around every contact change) is as large as a ×1.3 point's.

Per segment of ``segment_s``, the mismatch e = array − F/T (each component normalised by its load scale) is
first freed of what any healthy pair or an F/T fault other than a gain leaves in a segment: a constant per
component (an offset is not a gain), and each moment's share of the foot's Fz (an F/T shear error that follows
the load, cross-talk or a gain of Fx or Fy, reaches the sole's moments through the sensor's height above the
sole; the cross-talk stage judges the shear channel itself). Then each hypothesis is one coefficient c
fitted to what is left:
- point j's gain: c · p_j · (1, y_j, −x_j) (the point's reading through the F/T's response);
- a gain of the F/T's Fz, Mx or My at the sole: c times that component of the array's side.
A segment is flagged for point j when it is the best of all, removes ``min_share`` of the mismatch, leaves at
most ``max_left_ratio`` of what the next-best hypothesis leaves (the point is told apart) and what it removes
is at least ``min_removed_share`` of the body weight (RMS over the three normalised components). Runs of one
point's flagged segments are joined across segments that the run's own gain still improves (a step where the
point carries little load, or where another point's share passes for it), and a run of ``min_segments``
flagged segments is one finding, its factor g = 1 / (1 − c) with c fitted over the run's flagged segments,
each end placed frame by frame (``_best_split``) within ``edge_segments`` of the run; a run after which no
segment could show the gain lasts to the end of the trial.
On the simulator's 14 healthy recordings of each profile (308 foot-segments each) the best point removes at
most 0.13 (ideal), 0.58 (real) and 0.51 (icub) of the mismatch and at most 0.1, 0.9 and 1.4 % of the body
weight, no segment passing all three gates; a ×1.3 or ×0.7 point removes 0.6-0.97 of it and 2.4-8 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.robot.config import RobotConfig
from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.windows import bins, runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType, overlaps_any
from grf_audit.verdict.footpair import foot_pairs
from grf_audit.verdict.matched import Matching
from grf_audit.verdict.residuals import EstimateArrays

# The F/T channels a pressure array also measures (at the sole): a finding there explains the pair's mismatch.
_PAIR_CHANNELS = ("fz", "tx", "ty", "all")


@dataclass(frozen=True)
class _Segment:
    """One segment's fit: the frames it read, its mismatch and hypotheses freed of the nuisances."""

    rows: I64  # frames
    sse0: float  # mean over frames of |e|², e the mismatch left by the nuisance model
    removed: F64  # (h,) mean over frames of what each hypothesis's best c removes
    c: F64  # (h,)
    # (h,) sums over frames of x_h · e and x_h · x_h, x_h each hypothesis's column left by the nuisance model:
    # all that a run's fit and a segment's verdict on a given c need (not the columns themselves, which on
    # an hour at 1 kHz would hold 0.7 GB a foot).
    xe: F64
    xx: F64


@dataclass(frozen=True, kw_only=True)
class PairGainCheck:
    """Thresholds of the check (module docstring)."""

    segment_s: float = 1.0  # about a gait cycle: every segment holds a stance of the foot
    min_segments: int = 2  # a gain persists; one segment can be a step that a point's load mimics
    min_share: float = 0.5  # as the offset detector's models: a gain must halve the squared mismatch
    # and leave at most this share of what the next-best hypothesis leaves (the point is told apart; as
    # crosscheck.POINT_GAIN_SHARE)
    max_left_ratio: float = 0.5
    min_removed_share: float = 0.015  # of the body weight, RMS: the swing trust floor (floors.py)
    min_frames: int = 20  # a segment with fewer finite frames is not judged
    edge_segments: int = 2  # the onset is searched this many segments before the run, the end after it

    def check(
        self,
        est: EstimateArrays,
        config: RobotConfig,
        ctx: DetectionContext,
        known: list[Finding] | None = None,
        matching: Matching | None = None,
    ) -> list[Finding]:
        """Gain findings on pressure points, for every foot with both a pressure array and an F/T sensor. A run
        that overlaps a ``known`` finding on that array (any point, its sum) or on the F/T's Fz, Mx or My is
        not reported: that finding explains the pair's mismatch there."""
        out: list[Finding] = []
        if est.t_ns.size < 100:
            return out
        for pair in foot_pairs(est, config, matching):
            p, ft_name, foot = pair.pressure, pair.ft.name, pair.foot
            explains = [
                k
                for k in known or []
                if k.sensor == p.name or (k.sensor == ft_name and k.channel in _PAIR_CHANNELS)
            ]
            for j, c, i0, i1, conf in self._gains(est.t_ns, pair.points, pair.to_wrench, pair.ft_wrench):
                g = 1.0 / (1.0 - c)
                t0, t1 = int(est.t_ns[i0]), int(est.t_ns[i1])
                name = foot.point_names[j]
                text = (
                    f"{p.name}.{name} reads {g:.3f} x its load against the other points and {ft_name} "
                    "(Fz, Mx, My at the sole)"
                )
                f = Finding(
                    p.name,
                    name,
                    FindingType.GAIN,
                    ctx.to_s(t0),
                    ctx.end_s(t1, int(est.t_ns[-1])),
                    round(g, 4),
                    "1",
                    conf,
                    text,
                )
                if not overlaps_any(f, explains):
                    out.append(f)
        return out

    def _segments(self, t_ns: I64, points: F64, to_wrench: F64, ft: F64) -> list[_Segment | None]:
        """Every segment's fit (None: too few finite frames); ``points`` (n, k) through the F/T's response,
        ``to_wrench`` (k, 3) and ``ft`` (n, 3) normalised."""
        side = points @ to_wrench
        e_all = side - ft
        finite = np.all(np.isfinite(e_all), axis=1) & np.all(np.isfinite(points), axis=1)
        seg = bins(t_ns, int(self.segment_s * 1e9))
        n_seg = int(seg[-1]) + 1
        bounds = np.searchsorted(seg, np.arange(n_seg + 1))
        k = points.shape[1]
        out: list[_Segment | None] = []
        for s in range(n_seg):
            rows = np.arange(bounds[s], bounds[s + 1])
            rows = rows[finite[rows]]
            n = rows.size
            if n < self.min_frames:
                out.append(None)
                continue
            e = e_all[rows]
            # Hypotheses (h, n, 3): point j's load along its row of the map, then the side's own components.
            x = np.zeros((k + 3, n, 3))
            x[:k] = points[rows].T[:, :, None] * to_wrench[:, None, :]
            for c in range(3):
                x[k + c, :, c] = side[rows, c]
            q = _nuisance_basis(side[rows, 0])

            def free(v: F64, q: F64 = q) -> F64:
                flat = v.reshape(-1)
                return (flat - q @ (q.T @ flat)).reshape(v.shape)

            e_f = free(e)
            x_f = np.stack([free(x[h]) for h in range(k + 3)])
            xx = np.einsum("hij,hij->h", x_f, x_f)
            xe = np.einsum("hij,ij->h", x_f, e_f)
            c_h = np.where(xx > 0, xe / np.where(xx > 0, xx, 1.0), 0.0)
            removed = c_h * xe / n
            out.append(_Segment(rows, float(np.sum(e_f * e_f)) / n, removed, c_h, xe, xx))
        return out

    def _gains(
        self, t_ns: I64, points: F64, to_wrench: F64, ft: F64
    ) -> list[tuple[int, float, int, int, float]]:
        """(point, c, first frame, last frame, confidence) of every gain found."""
        segs = self._segments(t_ns, points, to_wrench, ft)
        data = (points, to_wrench, points @ to_wrench - ft)
        k = points.shape[1]
        n_seg = len(segs)
        winner = np.full(n_seg, -1)
        flagged = np.zeros(n_seg, dtype=bool)
        margin = np.zeros(n_seg)
        floor = self.min_removed_share**2
        for s, sg in enumerate(segs):
            if sg is None:
                continue
            order = np.argsort(sg.removed)[::-1]
            h, second = int(order[0]), float(sg.removed[order[1]])
            best = float(sg.removed[h])
            winner[s] = h
            left, left_second = max(sg.sse0 - best, 0.0), max(sg.sse0 - second, 0.0)
            flagged[s] = (
                h < k
                and best >= self.min_share * sg.sse0
                and left <= self.max_left_ratio * left_second
                and best >= floor
            )
            # The weakest of the three gates' margins (1 at a threshold), as crosslag's.
            margin[s] = min(
                best / max(self.min_share * sg.sse0, 1e-300),
                self.max_left_ratio * left_second / max(left, 1e-300),
                np.sqrt(max(best, 0.0)) / self.min_removed_share,
            )
        out = []
        for j in range(k):
            mine = flagged & (winner == j)
            # Runs of flagged segments, as segment ranges, joined across the segments between them that the
            # joined run's gain improves or cannot show on (``_says``).
            joined: list[tuple[int, int]] = []
            for r0, r1 in runs(mine):
                if joined:
                    pa, pb = joined[-1]
                    c = self._fit(segs, pa, r1 - 1, j, mine)
                    if all(self._says(sg, j, c) != -1 for sg in segs[pb + 1 : r0]):
                        joined[-1] = (pa, r1 - 1)
                        continue
                joined.append((r0, r1 - 1))
            for s0, s1 in joined:
                if int(mine[s0 : s1 + 1].sum()) < self.min_segments:
                    continue
                c = self._fit(segs, s0, s1, j, mine)
                if not c < 1.0:
                    continue
                # Each end placed over the run's edge segment and the ``edge_segments`` outside it: a point
                # unloaded for most of a step (a toe during a heel-to-heel stance) shows its gain only on
                # part of the steps, and the segments around the onset may hold too little of it to flag.
                e0, e1 = max(0, s0 - self.edge_segments), min(n_seg - 1, s1 + self.edge_segments)
                i0 = self._place(segs, e0, s0, j, c, data, onset=True)
                i1 = self._place(segs, s1, e1, j, c, data, onset=False)
                if all(self._says(sg, j, c) == 0 for sg in segs[s1 + 1 :]):
                    i1 = t_ns.size - 1  # nothing after it could show the gain: not seen to end
                confidence = float(np.clip(np.median(margin[s0 : s1 + 1][mine[s0 : s1 + 1]]) / 2.0, 0.0, 1.0))
                out.append((j, c, i0, max(i1, i0), round(confidence, 3)))
        return out

    def _says(self, sg: _Segment | None, j: int, c: float) -> int:
        """What segment ``sg`` says of point j's gain c: 0 nothing (no frames, or the gain would move its
        mismatch by less than what a flagged segment must remove: the point is barely loaded there), 1 that
        it is there (the gain lowers the segment's mismatch), -1 that it is not."""
        if sg is None or c * c * float(sg.xx[j]) / sg.rows.size < self.min_removed_share**2:
            return 0
        return 1 if self._improvement(sg, j, c) > 0.0 else -1

    @staticmethod
    def _fit(segs: list[_Segment | None], s0: int, s1: int, j: int, mine: np.ndarray) -> float:
        """Point j's c fitted over the flagged segments of s0..s1 (``mine``)."""
        run = [sg for s, sg in enumerate(segs[s0 : s1 + 1], start=s0) if sg is not None and mine[s]]
        xe = sum(float(sg.xe[j]) for sg in run)
        xx = sum(float(sg.xx[j]) for sg in run)
        return xe / xx if xx > 0 else 0.0

    @staticmethod
    def _improvement(sg: _Segment, j: int, c: float) -> float:
        """How much point j's gain c lowers the segment's squared mismatch (its nuisances fitted without it):
        |e|² − |e − c x_j|² = 2 c x_j·e − c² x_j·x_j, summed over its frames."""
        return 2.0 * c * float(sg.xe[j]) - c * c * float(sg.xx[j])

    @staticmethod
    def _place(
        segs: list[_Segment | None],
        lo: int,
        hi: int,
        j: int,
        c: float,
        data: tuple[F64, F64, F64],
        onset: bool,
    ) -> int:
        """The gain's first (``onset``) or last frame within segments lo..hi: ``_best_split`` over their frames,
        ``data`` the trial's (points, to_wrench, mismatch e) as in ``_segments``."""
        points, to_wrench, e_all = data
        rows = np.concatenate([sg.rows for sg in segs[lo : hi + 1] if sg is not None])
        side_fz = points[rows] @ to_wrench[:, 0]
        x = c * points[rows, j][:, None] * to_wrench[j][None, :]
        return int(rows[_best_split(e_all[rows], x, _nuisance_basis(side_fz), onset)])


def _nuisance_basis(fz: F64) -> F64:
    """Orthonormal columns (n * 3, 5) of the stacked (n, 3) mismatch that the nuisance model spans over n
    frames: a constant per component, and the foot's Fz (``fz``, normalised) on each moment."""
    n = fz.size
    nuis = np.zeros((5, n, 3))
    for c in range(3):
        nuis[c, :, c] = 1.0
    nuis[3, :, 1] = fz
    nuis[4, :, 2] = fz
    q, _ = np.linalg.qr(nuis.reshape(5, -1).T)
    return q


def _best_split(e: F64, x: F64, q: F64, onset: bool) -> int:
    """The frame k (of n) that best splits a window into healthy and gained frames: the gained ones (from k on
    for an ``onset``, up to k for an end) read e = x + nuisances, the others e = nuisances, the nuisances
    (``q``, ``_nuisance_basis``) fitted over the whole window; ``x`` is the gain's own column c · x_j. Its
    squared error for every k at once: with m the gained frames' mask and P the projection off the nuisances,
    |P(e − m x)|² = |P e|² − 2 (P e)·(m x) + |m x|² − |qᵀ (m x)|², each term a running sum over frames."""
    n = e.shape[0]
    pe = e.reshape(-1) - q @ (q.T @ e.reshape(-1))
    per_frame_cross = np.sum(pe.reshape(n, 3) * x, axis=1)
    per_frame_xx = np.sum(x * x, axis=1)
    per_frame_q = (q.reshape(n, 3, -1) * x[:, :, None]).sum(axis=1)  # (n, 5): each frame's share of qᵀ x
    if onset:
        cross, xx, qx = (
            np.cumsum(v[::-1], axis=0)[::-1] for v in (per_frame_cross, per_frame_xx, per_frame_q)
        )
    else:
        cross, xx, qx = (np.cumsum(v, axis=0) for v in (per_frame_cross, per_frame_xx, per_frame_q))
    sse = -2.0 * cross + xx - np.sum(qx * qx, axis=1)
    return int(np.argmin(sse))


def cross_check_gains(
    est: EstimateArrays,
    config: RobotConfig,
    ctx: DetectionContext,
    known: list[Finding] | None = None,
    matching: Matching | None = None,
) -> list[Finding]:
    """``PairGainCheck().check`` with the default thresholds."""
    return PairGainCheck().check(est, config, ctx, known, matching)
