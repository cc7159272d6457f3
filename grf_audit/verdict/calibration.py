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
fitted as ``o0 + rate * max(t - since, 0)`` from the block means of the swing residual over the whole trial
(the onset where it fits best, a Student t on the blocks less three), kept where that ramp explains the blocks
better than a step, and the rate reported with its interval; the offset is then the level before the ramp.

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
# Observable time a block needs for its estimate to count (50 and 20 frames at 1 kHz; a log whose timeline is
# its 100 Hz encoders' has a tenth of the frames in the same time).
MIN_BLOCK_S = 0.05
MIN_DRIFT_BLOCK_S = 0.02


def _frames(t_ns: np.ndarray, seconds: float) -> int:
    """How many frames of this timeline make ``seconds`` (at least 5)."""
    head = t_ns[: min(t_ns.shape[0], 10_001)]
    dt = float(np.median(np.diff(head))) * 1e-9 if head.shape[0] > 1 else 1e-3
    return max(5, int(round(seconds / max(dt, 1e-6))))


@dataclass(frozen=True)
class Drift:
    """A linearly changing offset: ``offset(t) = offset + rate * (t - since_s)``, times in s of the log."""

    rate: float  # channel unit per s
    rate_ci95: float | None  # half-width; None with too few blocks
    since_s: float
    blocks: int
    since_ci95: float = 0.0  # s, the onsets the blocks do not tell apart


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
    swing_expected: float  # mean expected value in swing: how far a gain error moves the offset
    offset_unit_gain: float  # the swing-pinned offset at gain 1, for a gain the trial does not determine
    halves_unit_gain: float  # ``halves`` at gain 1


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
    n_min = _frames(ch.t_ns, MIN_BLOCK_S)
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
        if bs.size < n_min or (with_gain and bt.size < n_min):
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
    halves = _halves(sw, m, e, g, n_min) + _early_late(sw, m, e, g, n_min)
    halves_unit_gain = (
        _halves(sw, m, e, 1.0, n_min) + _early_late(sw, m, e, 1.0, n_min) if with_gain else halves
    )
    g_sys = None
    if with_gain:
        res = m[st] - o - g * e[st]
        g_sys = float(np.sqrt(np.mean(res * res)) / max(np.sqrt(np.mean(e[st] ** 2)), 1e-12))
    from_s = 0.0 if since_ns is None else round((since_ns - int(ch.t_ns[0])) * 1e-9, 3)
    sw_all = ch.swing & np.isfinite(ch.measured) & np.isfinite(ch.expected)
    ramp = _drift(ch, sw_all, g) if trend else None
    if ramp is not None and _significant_trend(ramp, ch, sw_all, drift_found):
        # A drifting offset has no one value: the channel less its ramp is fitted again over the whole
        # trial, so that the offset (the level before the ramp, its value at since_s) and its budget are
        # those of the sensor without the drift.
        drift = ramp[0]
        t_s = (ch.t_ns - ch.t_ns[0]) * 1e-9
        flat = replace(ch, measured=ch.measured - drift.rate * np.maximum(t_s - drift.since_s, 0.0))
        p = _fit_channel(flat, None, False, min_frames, trend=False)
        if p is not None:
            return replace(
                p, cal=replace(p.cal, drift=drift), halves=p.halves + abs(drift.rate) * drift.since_ci95
            )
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
        drift=None,
    )
    v_sw = v_st = None
    if ch.channel == "fz":
        v_sw = float(np.mean(np.abs(e[sw])))
        v_st = float(np.mean(np.abs(e[st]))) if st.size else None
    return _Partial(
        cal,
        disagreement,
        halves,
        v_sw,
        v_st,
        float(np.mean(e[sw])),
        float(np.mean(m[sw] - e[sw])),
        halves_unit_gain,
    )


def _halves(sw: np.ndarray, m: np.ndarray, e: np.ndarray, g: float, n_min: int) -> float:
    """Half the difference of the swing offsets of the trial's two halves (what does not stay put)."""
    half = sw.size // 2
    if half < n_min:
        return 0.0
    a, b = sw[:half], sw[half:]
    return abs(float(np.mean(m[a] - g * e[a])) - float(np.mean(m[b] - g * e[b]))) / 2


def _early_late(sw: np.ndarray, m: np.ndarray, e: np.ndarray, g: float, n_min: int) -> float:
    """Half the difference of the swing offset in the first and the second half of each swing: what the
    estimate gets wrong next to a contact change (a filtered reading's tail after lift-off, a touchdown seen
    early) biases the swing mean by about that much, where a sensor's offset is the same all through."""
    if sw.size < 2 * n_min:
        return 0.0
    starts = np.flatnonzero(np.diff(sw, prepend=sw[0] - 2) > 1)  # first frame of each run of swing frames
    ends = np.append(starts[1:], sw.size)
    pos = np.arange(sw.size) - np.repeat(starts, ends - starts)
    early = pos < np.repeat((ends - starts) / 2.0, ends - starts)
    if early.sum() < n_min or (~early).sum() < n_min:
        return 0.0
    r = m[sw] - g * e[sw]
    return abs(float(np.mean(r[early])) - float(np.mean(r[~early]))) / 2


def _drift(ch: ChannelResidual, sw_mask: np.ndarray, g: float) -> tuple[Drift, bool] | None:
    """The swing offset as a ramp ``o0 + rate * max(t - since, 0)`` through the DRIFT_BLOCK_S block means of
    the swing residual over the whole trial (each block one point: the residual is correlated within a
    swing), ``since`` the block time that fits best, the rate's interval a Student t on the blocks less three
    (level, rate, onset); and whether that ramp explains the blocks better than the best step does (a bias
    found late would otherwise pass for a drift, and a drift for a late bias)."""
    times, o = [], []
    n_min = _frames(ch.t_ns, MIN_DRIFT_BLOCK_S)
    for blk in _blocks(ch.t_ns, sw_mask, DRIFT_BLOCK_S):
        if blk.size >= n_min:
            times.append((ch.t_ns[blk] - ch.t_ns[0]) * 1e-9)
            o.append(float(np.mean(ch.measured[blk] - g * ch.expected[blk])))
    k = len(times)
    if k < 5:
        return None
    oo = np.array(o)
    tt = np.array([float(np.mean(ts)) for ts in times])
    t_first = np.array([float(ts[0]) for ts in times])  # each block's frames are in time order
    t_last = np.array([float(ts[-1]) for ts in times])

    def ramp_fit(since: float) -> tuple[float, float, float, float]:
        # Each block's mean of max(t - since, 0) over its own frames: a block that straddles the onset
        # holds part of the ramp, and the onset is found finer than a block. Only the straddling blocks are
        # averaged frame by frame (the others are 0, or their mean time less the onset): a long trial has
        # hundreds of blocks and candidate onsets, and frame by frame everywhere took 30 s for ten minutes.
        x = np.where(t_last <= since, 0.0, tt - since)
        for b in np.flatnonzero((t_first < since) & (t_last > since)):
            x[b] = float(np.mean(np.maximum(times[b] - since, 0.0)))
        (o0, rate), *_ = np.linalg.lstsq(np.column_stack([np.ones(k), x]), oo, rcond=None)
        xc = x - x.mean()
        return float(np.sum((oo - o0 - rate * x) ** 2)), float(o0), float(rate), float(np.dot(xc, xc))

    # Onsets at the block times (at least three blocks on the ramp), then refined around the best one.
    coarse = [0.0, *tt[: k - 4].tolist()]
    j = int(np.argmin([ramp_fit(c)[0] for c in coarse]))
    lo, hi = coarse[max(j - 1, 0)], coarse[min(j + 1, len(coarse) - 1)]
    fine = np.linspace(lo, hi, 21)
    profile = np.array([ramp_fit(float(c))[0] for c in fine])
    since = float(fine[int(np.argmin(profile))])
    rss, _, rate, sxx = ramp_fit(since)
    # The onsets the blocks do not tell apart (a profile within an F(1, k - 3) of ~4 of the best, widened
    # by a grid step): the level before the ramp is only known to the rate times this.
    near = fine[profile <= rss * (1.0 + 4.0 / (k - 3))]
    since_ci = float(max(since - near.min(), near.max() - since)) + float(fine[1] - fine[0])

    step_rss = min(
        float(np.sum((oo[:i] - oo[:i].mean()) ** 2) + np.sum((oo[i:] - oo[i:].mean()) ** 2))
        for i in range(1, k)
    )
    # The rate's interval given the onset, widened by how far the rate moves over the onsets the blocks do
    # not tell apart (and one grid step beyond them).
    step = float(fine[1] - fine[0])
    others = [ramp_fit(float(c))[2] for c in (near.min() - step, near.max() + step)]
    rate_sys = max(abs(r - rate) for r in others)
    tq = float(stats.t.ppf(0.975, k - 3))
    ci = tq * float(np.sqrt(rss / (k - 3) / sxx)) + rate_sys if sxx > 0 else None
    return Drift(rate, ci, round(since, 3), k, round(since_ci, 3)), rss < step_rss


def _significant_trend(
    d: tuple[Drift, bool] | None, ch: ChannelResidual, sw_mask: np.ndarray, found: bool
) -> bool:
    """A ramp the offset cannot hold: the rate's interval excludes 0 and a ramp explains the swing offsets
    better than a step; without a drift finding, also a change over the ramp beyond the swing trust floor
    (a healthy channel's slow wander is not a drift)."""
    if d is None or d[0].rate_ci95 is None or not d[1]:
        return False
    drift = d[0]
    if drift.rate_ci95 is None or abs(drift.rate) <= drift.rate_ci95:
        return False
    if found:
        return True
    # Not the offset's interval: a drift widens its own batch means, and would hide itself.
    idx = np.flatnonzero(sw_mask)
    change = abs(drift.rate) * ((int(ch.t_ns[idx[-1]]) - int(ch.t_ns[0])) * 1e-9 - drift.since_s)
    return change > FLOORS.swing * ch.load_scale


def _finish(
    p: _Partial, error_share: float | None, swing_load: float | None, common_gain: float, model: str
) -> ChannelCalibration:
    """The whole budget of one channel. ``error_share``: the estimate's error on this channel per newton of
    vertical load, the larger of the two feet's (stance disagreement over the stance load: a tilt or a mass
    error of the estimate is common to both feet, and each foot sees its own sample of it); ``swing_load``:
    the sensor's vertical load in swing (its foot's weight), to which the share applies; ``common_gain``:
    the gain that all force sensors share with the model's mass (|mass ratio - 1|), not one sensor's."""
    c = p.cal
    o_sys = p.halves
    if error_share is not None and swing_load is not None:
        o_sys += error_share * swing_load
    g_ci = None
    g_sys = None
    offset = c.offset
    gain_det = True
    if c.gain is not None:
        g_sys = (c.gain_systematic or 0.0) + common_gain
        g_ci = (c.gain_statistical_ci95 or 0.0) + g_sys
        gain_det = bool(np.isfinite(g_ci)) and g_ci <= FLOORS.stance(model)
        if gain_det or (np.isfinite(g_ci) and abs(c.gain - 1.0) > g_ci):
            # The offset is pinned at the fitted gain: the gain's own uncertainty moves it by the swing load.
            o_sys += g_ci * abs(p.swing_expected)
        else:
            # A gain the trial cannot tell from 1 is mostly the estimate's stance error: the offset is the one
            # a healthy gain (1) gives, not one pinned at that gain.
            offset = p.offset_unit_gain
            o_sys += p.halves_unit_gain - p.halves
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
    if g_ci is not None and not gain_det:
        reasons.append(
            f"the estimate's stance error is {100 * (c.gain_systematic or 0):.1f} % of the load it explains: "
            f"gain interval ±{g_ci:.3g} wider than the stance trust floor {FLOORS.stance(model):.3g}"
        )
    return replace(
        c,
        offset=offset,
        offset_ci95=o_ci,
        offset_systematic=o_sys,
        gain_ci95=g_ci,
        gain_systematic=g_sys,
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
        share = p.stance_disagreement / p.vertical_stance
    return _finish(p, share, p.vertical_swing, 0.0, model)


def calibrate(
    channels: Iterable[ChannelResidual],
    onsets_ns: dict[tuple[str, str], int],
    drifts: set[tuple[str, str]] | None = None,
    model: str = "centroidal",
    common_gain: float = 0.0,
) -> list[ChannelCalibration]:
    """Calibration of every F/T channel (pressure points are judged through combinations, not calibrated).

    ``onsets_ns``: (sensor, channel) -> onset of the latest offset/gain finding on it, if any; ``drifts``:
    the channels with a drift finding; ``common_gain``: |mass ratio - 1| (``_finish``). Each channel is
    fitted as it is read; the systematic part waits for every sensor's fz (the vertical loads in swing and
    stance) and for the same channel of the other feet (the estimate's error they share).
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
    loads = {p.cal.sensor: (p.vertical_swing, p.vertical_stance) for p in parts if p.cal.channel == "fz"}
    share: dict[str, float] = {}
    for p in parts:
        v_sw, v_st = loads.get(p.cal.sensor, (None, None))
        if v_st:
            share[p.cal.channel] = max(share.get(p.cal.channel, 0.0), p.stance_disagreement / v_st)
    return [
        _finish(p, share.get(p.cal.channel), loads.get(p.cal.sensor, (None, None))[0], common_gain, model)
        for p in parts
    ]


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
        consistency (on frames where no F/T sensor is under suspicion), computed first: a gain all sensors share
    with the model's mass is budgeted as the estimate's, not a sensor's. ``start_ns`` / ``end_ns``: the log's span,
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
    mass = _mass_check(config, est, suspicious)
    common = 0.0 if mass is None or not np.isfinite(mass.ratio) else abs(mass.ratio - 1.0)
    return calibrate(channels, onsets, drifts, model, common), mass


def _mass_check(config: RobotConfig, est: EstimateArrays, suspicious: np.ndarray) -> MassConsistency | None:
    ft_present = set(est.measured_ft_wrench_sole)
    if {s.foot for s in config.ft_sensors if s.name in ft_present} != set(config.feet):
        return None  # the sum over all feet needs a sensor on every foot
    measured = np.zeros(est.t_ns.shape)  # the sensors' Fz summed as sum() adds them (0 + the first, ...)
    for s in config.ft_sensors:
        if s.name in ft_present:
            measured += est.measured_ft_wrench_sole[s.name][:, 2]
    settled = est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)
    valid = settled & ~suspicious
    return mass_consistency(est.t_ns, measured, est.total_force_world[:, 2], valid)
