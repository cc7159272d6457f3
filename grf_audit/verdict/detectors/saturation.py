"""Clipping: readings pile up on one exact value while the estimate goes beyond it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.types import F64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.floors import FLOORS, TrustFloors, channel_floors
from grf_audit.verdict.residuals import ChannelResidual


@dataclass(frozen=True, kw_only=True)
class SaturationDetector(Detector):
    """A clipped sensor outputs its extreme code over and over; a live one never repeats a value that often
    while the load it should see keeps rising past it. The candidate level is, per sign, the most repeated
    value among readings carrying load.

    The estimate must go beyond the level on ``min_beyond_share`` of the readings at it, unless the level is
    a flat top: the channel's extreme while it is clipped (from the first reading at the level to the last),
    never exceeded there, and held in ``min_flat_runs`` separate runs or more. A tipping torque peaks around
    the contact changes, in double support, where the estimate cannot split the load between the feet: on
    the clipped frames of simulated 0.5-0.6 x peak clips of Mx and My (icub and real profiles) it is 14-30
    N*m below the healthy reading (median, 30-35 N*m RMS), where the clip cuts off 6-12 N*m (median). There
    the estimate going beyond the level on some of the readings at it, more often than it is observed below
    it, is enough: a live reading, noisy or low-passed, does not return to one exact value step after step."""

    emits = (FindingType.SATURATION,)

    floors: TrustFloors = FLOORS
    min_repeats: int = 20  # readings at the level, and at least ``min_repeat_share`` of the finite ones
    min_repeat_share: float = 0.01
    min_load: float = 0.01  # share of the load scale a reading must carry to count
    margin: float = 0.02  # share of the load scale the estimate must exceed the level by
    min_beyond_share: float = 0.3  # of the readings at the level, those where the estimate is beyond it
    # Separate runs at the channel's extreme that make a flat top (one run is a stuck reading's, stuck.py; a
    # clip is reached again at every step that loads the channel past it).
    min_flat_runs: int = 3

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        m = ch.measured
        ok = np.isfinite(m)
        if ok.sum() < 50:
            return []
        margin = self.margin * ch.load_scale
        swing_floor, stance_floor = channel_floors(ch, self.floors, ctx.model)
        pile_up = self.pile_up(int(ok.sum()))
        sides: dict[float, _Side] = {}
        for sign in (1.0, -1.0):
            # sign * m and its comparisons, one sign at a time (-x is exact: v == level is m == -level).
            loaded = ok & (sign * m > self.min_load * ch.load_scale)
            if loaded.sum() < 20:
                continue
            level, repeats = _most_repeated(sign * m[loaded])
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
            sides[sign] = _Side(sign, level, at, int(beyond.sum()), int(below.sum()))
        clipped = [sign for sign, side in sides.items() if self._clips(m, [side], pile_up)]
        both = list(sides.values())
        # A range symmetric about zero clips a tipping torque at both of its ends, at one |level|: the two ends'
        # readings are one clip's evidence (one finding, consolidate._one_clip), pooled where one end's alone
        # is too little.
        if len(both) == 2 and both[0].level == both[1].level and self._clips(m, both, pile_up):
            clipped = list(sides)
        out = []
        for sign in clipped:
            side = sides[sign]
            idx = np.flatnonzero(side.at)
            text = f"{ch.sensor}.{ch.channel} clips at {sign * side.level:.4g} {ch.unit}"
            t0, t1 = int(ch.t_ns[idx[0]]), int(ch.t_ns[idx[-1]])
            out.append(
                finding(ch, ctx, FindingType.SATURATION, t0, t1, sign * side.level, ch.unit, 0.9, text)
            )
        return out

    def _clips(self, m: F64, sides: list[_Side], pile_up: float) -> bool:
        """Whether the readings at the level of ``sides`` (one sign, or both ends of a symmetric range) are a
        clip: a pile-up, the estimate beyond the level on ``min_beyond_share`` of them or a flat top, and the
        estimate beyond it more often than it is observed below it."""
        at = np.logical_or.reduce([s.at for s in sides])
        repeats = int(at.sum())
        if repeats < pile_up:
            return False  # no pile-up, no clip
        beyond, below = sum(s.beyond for s in sides), sum(s.below for s in sides)
        # One end: its sign's readings; both ends pooled: |m| (a symmetric range), against the one level.
        v = sides[0].sign * m if len(sides) == 1 else np.abs(m)
        flat_top = len(runs(at)) >= self.min_flat_runs and _never_beyond(v, at, sides[0].level)
        enough = flat_top or beyond >= self.min_beyond_share * repeats
        return enough and below < beyond

    def pile_up(self, n_finite: int) -> float:
        """How many readings at one value make a pile-up, among ``n_finite`` finite ones."""
        return max(self.min_repeats, self.min_repeat_share * n_finite)


@dataclass(frozen=True)
class _Side:
    """One sign's candidate clip: its level (positive, in the sign's direction), the readings at it, and of
    those how many the estimate goes beyond by the margin and how many it observes below by the floor."""

    sign: float  # +1 or -1
    level: float
    at: np.ndarray
    beyond: int
    below: int


def _never_beyond(v: F64, at: np.ndarray, level: float) -> bool:
    """No reading of ``v`` beyond ``level`` from the first reading at it (``at``) to the last: while clipped a
    channel never exceeds its clip, before and after the fault it may."""
    idx = np.flatnonzero(at)
    span = v[idx[0] : idx[-1] + 1]
    return not (span[np.isfinite(span)] > level).any()


def _most_repeated(v: F64) -> tuple[float, int]:
    """The value of ``v`` (finite) repeated most often and its count; of equally repeated ones the smallest,
    as ``np.unique(v, return_counts=True)`` and ``argmax`` give it, without their value and count arrays."""
    v.sort()
    first = np.flatnonzero(np.concatenate([[True], v[1:] != v[:-1]]))
    counts = np.diff(np.append(first, v.size))
    k = int(np.argmax(counts))
    return float(v[first[k]]), int(counts[k])
