"""Cross-talk: a shear channel whose error is proportional to the sensor's own normal load (issue 14).

An F/T sensor's calibration matrix couples its channels; a wrong one makes fx (or fy) read a share of fz.
That error is absent in swing (no load), grows with the load in stance, and does not follow the channel's
own expected value. One regression per shear channel tells the three persistent faults apart by that
contrast, over the observable frames (swing and single-support stance, NOTES.md):

    residual = offset + (gain - 1) * expected + crosstalk * fz_measured       (after an onset t0)

an offset shows in swing, a gain scales the channel's own load, cross-talk follows fz. Intervals are 95 %
from batch means (standing._regression95: contiguous batches, a sandwich estimate robust to the residual's
autocorrelation). The onset is the window boundary that best splits the trial into "without" and "with"
cross-talk (least squares over window sums).

A channel with significant cross-talk gets one finding that names the cause; the bias, drift or gain
findings the offset detector raised on that channel over the same span are its symptoms and go
(``explain_by_crosstalk``). A coupling whose span the search cannot place (an end too near the trial's end)
reads as a bias of its stance level; such a bias is typed cross-talk from its own span where the residual
there follows fz and shows no offset in swing (``biases_as_crosstalk``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.windows import windows
from grf_audit.verdict.findings import (
    CAUSES,
    OFFSET_TYPES,
    DetectionContext,
    Finding,
    FindingType,
    overlaps_any,
)
from grf_audit.verdict.floors import FLOORS, channel_floors
from grf_audit.verdict.residuals import ChannelResidual
from grf_audit.verdict.standing import _regression95

SHEAR_CHANNELS = ("fx", "fy")
LOAD_CHANNEL = "fz"
# |coefficient| below this is not reported, whatever its interval: a sensor mounted 1 deg off its sole, or an
# orientation estimate 1 deg off, couples 0.017 of the load into the shear.
CROSSTALK_MIN = 0.02
# The coupled error under a typical load must also exceed the channel's swing trust floor, as share of
# the load: 1.5 % of the body weight (floors.py) at a load of half the body weight.
TYPICAL_LOAD_SHARE = 0.5
MIN_FRAMES = 200
# The coefficient's interval also holds what the estimate's own tilt couples into the shear: an orientation
# off by 1 deg reads sin(1 deg) of the load as horizontal force (the orientation filter's accuracy; the log's
# orientation is used only within 2 deg, estimate/orientation.py).
ORIENTATION_COUPLING = float(np.sin(np.radians(1.0)))
# An onset leaves at least this much of observable frames on each side to fit: a second holds a stance and a
# swing of the foot, what the contrast between load and no load needs. (2 s kept a fault from 3 s, after a
# second of standing, from being split off: the fit then read it from 4.6 s, and its gain term took the rest.)
MIN_ONSET_S = 1.0
ONSET_GAIN = 0.05  # a split must lower the squared error by this share to place an onset after the start


@dataclass(frozen=True)
class CrosstalkFit:
    sensor: str
    channel: str
    coefficient: float  # N of the channel per N of fz
    half_width: float  # 95 %
    offset: float  # N, the channel's own offset (read in swing)
    offset_half_width: float
    gain: float  # the channel's own gain, 1 when healthy
    onset_ns: int
    frames: int
    end_ns: int | None = None  # None: lasts to the end of the trial

    @property
    def significant(self) -> bool:
        return bool(np.isfinite(self.half_width) and abs(self.coefficient) > self.half_width)

    @property
    def confidence(self) -> float:
        """0..1 from the coefficient in units of its interval (1 at two half-widths: the interval holds the
        estimate's own tilt coupling besides the statistics, ORIENTATION_COUPLING)."""
        if not self.significant:
            return 0.0
        return float(min(1.0, 0.5 * abs(self.coefficient) / self.half_width))


def fit_crosstalk(ch: ChannelResidual, load: ChannelResidual) -> CrosstalkFit | None:
    """The regression of the module docstring for shear channel ``ch`` on its sensor's ``load`` (fz)."""
    fr = _observable(ch, load)
    if fr is None:
        return None
    onset, end = _span(fr.t_ns, fr.y, fr.e, fr.fz)
    return _fit(ch, fr, onset, end)


@dataclass(frozen=True)
class _Frames:
    """The regression's frames (swing and single-support stance, where the residual, the expected value and
    fz are finite): their stamps, the shear residual, its expected value and the sensor's fz."""

    t_ns: I64
    y: F64
    e: F64
    fz: F64


def _observable(ch: ChannelResidual, load: ChannelResidual) -> _Frames | None:
    """``ch``'s regression frames (None: fewer than MIN_FRAMES)."""
    use = (ch.swing | ch.stance) & np.isfinite(ch.residual) & np.isfinite(load.measured)
    use &= np.isfinite(ch.expected)
    idx = np.flatnonzero(use)
    if idx.size < MIN_FRAMES:
        return None
    return _Frames(ch.t_ns[idx], ch.residual[idx], ch.expected[idx], load.measured[idx])


def _design(fr: _Frames, onset_ns: int, end_ns: int | None) -> F64:
    """The regressors [1, e, during, fz * during] of the frames, "during" the span [onset_ns, end_ns). The offset
    may step at the onset (and back at the end) too: a bias over the same span is read in swing as well, which
    the step takes and the load-proportional term cannot."""
    last = fr.t_ns[-1] + 1
    during = ((fr.t_ns >= onset_ns) & (fr.t_ns < (end_ns if end_ns is not None else last))).astype(np.float64)
    return np.column_stack([np.ones(fr.t_ns.size), fr.e, during, fr.fz * during])


def _fit(ch: ChannelResidual, fr: _Frames, onset_ns: int, end_ns: int | None) -> CrosstalkFit | None:
    """The regression over frames ``fr`` of ``ch`` with its span given, and its 95 % intervals."""
    x = _design(fr, onset_ns, end_ns)
    if onset_ns <= fr.t_ns[0] and end_ns is None:
        x = x[:, [0, 1, 3]]  # the whole trial: the step is the offset
    coef, half = _regression95(x, fr.y, (fr.t_ns - fr.t_ns[0]) * 1e-9)
    if not np.all(np.isfinite(coef)):
        return None
    return CrosstalkFit(
        ch.sensor,
        ch.channel,
        float(coef[-1]),
        float(half[-1]) + ORIENTATION_COUPLING,
        float(coef[0]),
        float(half[0]),
        1.0 + float(coef[1]),
        int(onset_ns),
        int(fr.t_ns.size),
        end_ns,
    )


def _span(t_ns: np.ndarray, y: F64, e: F64, fz: F64) -> tuple[int, int | None]:
    """The window boundaries [t0, t1) minimising the squared error of y = o + g e + (s + k fz) [t0 <= t < t1],
    with at least MIN_ONSET_S of observable frames on each side of a boundary and between them: each boundary
    searched given the other, from the onset and from the end, each kept only where it lowers the error by
    ONSET_GAIN (else the first frame, and no end: the fault was there from the start, or lasts to the end, as
    far as the observable frames tell)."""
    win = windows(t_ns)
    n_win = int(win[-1]) + 1
    cols = [np.ones_like(y), e, fz]
    # Per window: sums of the products of the regressors and of y (3x3 and 3).
    xx = np.zeros((n_win, 3, 3))
    xy = np.zeros((n_win, 3))
    for i in range(3):
        xy[:, i] = np.bincount(win, cols[i] * y, n_win)
        for j in range(i, 3):
            xx[:, i, j] = xx[:, j, i] = np.bincount(win, cols[i] * cols[j], n_win)
    yy = float(y @ y)
    cxx = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(xx, axis=0)])  # sums over windows before w
    cxy = np.concatenate([np.zeros((1, 3)), np.cumsum(xy, axis=0)])
    frames_before = np.concatenate([[0], np.cumsum(np.bincount(win, minlength=n_win))])
    dt_s = float(np.median(np.diff(t_ns))) * 1e-9 if t_ns.size > 1 else 1e-3
    min_frames = MIN_ONSET_S / dt_s

    def sse(w0: int, w1: int) -> float:
        # Regressors [1, e, fz] over all frames, else [1, e, during, fz * during]: the sums of the columns
        # with "during" run over windows [w0, w1) (during² = during).
        total_xx, total_xy = cxx[-1], cxy[-1]
        if w0 == 0 and w1 == n_win:
            a, b = total_xx, total_xy
        else:
            in_xx, in_xy = cxx[w1] - cxx[w0], cxy[w1] - cxy[w0]
            a = np.empty((4, 4))
            a[:2, :2] = total_xx[:2, :2]
            a[:2, 2], a[:2, 3] = in_xx[:2, 0], in_xx[:2, 2]
            a[2, 2], a[2, 3], a[3, 3] = in_xx[0, 0], in_xx[0, 2], in_xx[2, 2]
            a[2:, :2] = a[:2, 2:].T
            a[3, 2] = a[2, 3]
            b = np.array([total_xy[0], total_xy[1], in_xy[0], in_xy[2]])
        try:
            beta = np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            return np.inf
        return yy - float(beta @ b)

    def enough(w: int) -> bool:  # a boundary before window w leaves MIN_ONSET_S on both sides
        return frames_before[w] >= min_frames and frames_before[-1] - frames_before[w] >= min_frames

    def best_onset(w1: int) -> int:  # the onset before the end w1 (0: from the start)
        cands = [0] + [
            w for w in range(1, w1) if enough(w) and frames_before[w1] - frames_before[w] >= min_frames
        ]
        return min(cands, key=lambda w: sse(w, w1))

    def best_end(w0: int) -> int:  # the end after the onset w0 (n_win: to the end)
        cands = [n_win] + [
            w
            for w in range(w0 + 1, n_win)
            if enough(w) and frames_before[w] - frames_before[w0] >= min_frames
        ]
        return min(cands, key=lambda w: sse(w0, w))

    # Both boundaries by coordinate descent from either side: onset first (then its end), and end first
    # (then its onset), each refined once. Searching the onset alone first read a fault that ends mid-trial
    # from its end, as a coupling of the other sign over the healthy rest (an Fy cross-talk of -0.15 x fz
    # over 2.8-6.8 s of 10.6 s: +0.083 from 7.0 s, and the fault itself a -160 N bias).
    paths = []
    w0 = best_onset(n_win)
    w1 = best_end(w0)
    w0 = best_onset(w1)
    paths.append((w0, best_end(w0)))
    w1 = best_end(0)
    w0 = best_onset(w1)
    w1 = best_end(w0)
    paths.append((best_onset(w1), w1))
    w0, w1 = min(paths, key=lambda p: sse(*p))
    # Each boundary is kept only where it lowers the error by ONSET_GAIN.
    if sse(w0, w1) > (1.0 - ONSET_GAIN) * sse(w0, n_win):
        w1 = n_win
    if sse(w0, w1) > (1.0 - ONSET_GAIN) * sse(0, w1):
        w0 = 0
    t0 = int(t_ns[0]) if w0 == 0 else int(t_ns[np.searchsorted(win, w0)])
    t1 = None if w1 == n_win else int(t_ns[np.searchsorted(win, w1)])
    return t0, t1


def _start_s(fit: CrosstalkFit, ctx: DetectionContext, first_ns: int) -> float:
    """The finding's start: its onset, or the log's start when the fit found none after the first observable
    frame (the coupling was there as far back as the data can tell)."""
    return 0.0 if fit.onset_ns <= first_ns else ctx.to_s(fit.onset_ns)


def crosstalk_findings(channels: Sequence[ChannelResidual], ctx: DetectionContext) -> list[Finding]:
    """One finding per F/T shear channel whose error follows its sensor's fz (module docstring). Channels
    are read two at a time (a stored channel's pages stay resident while it is held)."""
    where: dict[tuple[str, str], int] = {}
    for i in range(len(channels)):
        ch = channels[i]
        if ch.kind == "force_torque" and ch.channel in (*SHEAR_CHANNELS, LOAD_CHANNEL):
            where[(ch.sensor, ch.channel)] = i
        del ch
    out = []
    for sensor in dict.fromkeys(s for s, _ in where):
        if (sensor, LOAD_CHANNEL) not in where:
            continue
        for name in SHEAR_CHANNELS:
            if (sensor, name) not in where:
                continue
            load, shear = channels[where[(sensor, LOAD_CHANNEL)]], channels[where[(sensor, name)]]
            fit = fit_crosstalk(shear, load)
            if fit is None or not fit.significant or abs(fit.coefficient) < CROSSTALK_MIN:
                continue
            # The coupled error must matter next to what the estimate can vouch for in swing.
            swing_floor = channel_floors(shear, FLOORS, ctx.model)[0]
            if abs(fit.coefficient) * TYPICAL_LOAD_SHARE * load.load_scale < swing_floor:
                continue
            # And so must the whole load-following error the fit reads, gain term included: a lateral force
            # follows the load in single support (an inverted pendulum's does), and a fit can split a healthy
            # channel's nothing into a cross-talk and a gain that cancel.
            if _load_following_error(fit, shear, load) < swing_floor:
                continue
            out.append(_finding(fit, ctx, _first_observable_ns(shear)))
            del load, shear
    return out


# A bias found on a shear channel is a cross-talk over its span where, on the span's observable frames, the
# residual following the sensor's fz leaves under this share of what a constant leaves (a coupling's bias
# reads its stance level: 0.02 of it on a simulated Fy cross-talk of 0.1 x fz, 0.52 on iCub's right Fy,
# whose +5 N is there in swing too)...
BIAS_AS_CROSSTALK_SSE = 0.25
# ... and the fit of both leaves an offset within the swing floor (a coupling reads nothing in swing).


def biases_as_crosstalk(
    findings: Sequence[Finding],
    crosstalk: Sequence[Finding],
    channels: Sequence[ChannelResidual],
    ctx: DetectionContext,
) -> list[Finding]:
    """Cross-talk findings for the F/T shear channels' bias findings that are one (module docstring), over
    the bias's span: a coupling whose span the trial-wide search cannot place (an end with less than
    MIN_ONSET_S of observable frames after it: a fast gait's Fy coupling that ends 2.7 s before the trial
    does, beside 100 Hz encoders) reads as a bias of its stance level, where the swing frames read nothing.
    The coefficient and its interval come from the regression of the module docstring over the whole trial
    with that span. Biases that one of the ``crosstalk`` findings already overlaps are left to
    ``explain_by_crosstalk``."""
    biases = [
        f
        for f in findings
        if f.type == FindingType.BIAS
        and f.channel in SHEAR_CHANNELS
        and not overlaps_any(f, [c for c in crosstalk if (c.sensor, c.channel) == (f.sensor, f.channel)])
    ]
    if not biases:
        return []
    where = {(ch.sensor, ch.channel): i for i, ch in enumerate(channels) if ch.kind == "force_torque"}
    out = []
    for f in biases:
        if (f.sensor, f.channel) not in where or (f.sensor, LOAD_CHANNEL) not in where:
            continue
        shear, load = channels[where[(f.sensor, f.channel)]], channels[where[(f.sensor, LOAD_CHANNEL)]]
        onset_ns = ctx.start_ns + int(round(f.start_s * 1e9))
        end_ns = None if f.end_s is None else ctx.start_ns + int(round(f.end_s * 1e9))
        if not _follows_load(shear, load, onset_ns, end_ns, channel_floors(shear, FLOORS, ctx.model)[0]):
            continue
        fr = _observable(shear, load)
        if fr is None:
            continue
        onset_ns, end_ns = _refine_span(fr, onset_ns, end_ns)
        fit = _fit(shear, fr, onset_ns, end_ns)
        if fit is None or not fit.significant or abs(fit.coefficient) < CROSSTALK_MIN:
            continue
        out.append(_finding(fit, ctx, _first_observable_ns(shear)))
    return out


# The bias's span is the offset detector's, whose windows judge the stance level only where it exceeds the
# floor: the coupling's onset and end are searched up to this far outside it (and a little inside), on this
# grid.
REFINE_OUT_S = 2.0
REFINE_IN_S = 0.5
REFINE_STEP_S = 0.1


def _refine_span(fr: _Frames, onset_ns: int, end_ns: int | None) -> tuple[int, int | None]:
    """The coupling's onset and end near a bias's [onset_ns, end_ns): each boundary in turn, given the other,
    where the regression of the module docstring leaves the least squared error over the frames ``fr`` from
    REFINE_OUT_S before the onset on (a boundary only within REFINE_OUT_S outside the bias's and REFINE_IN_S
    inside it; an end past the last frame: none)."""
    near = fr.t_ns >= onset_ns - int((REFINE_OUT_S + 1.0) * 1e9)
    if np.count_nonzero(near) < MIN_FRAMES:
        return onset_ns, end_ns
    local = _Frames(fr.t_ns[near], fr.y[near], fr.e[near], fr.fz[near])
    t_ns, last = local.t_ns, int(local.t_ns[-1])

    def sse(t0: int, t1: int | None) -> float:
        x = _design(local, t0, t1)
        coef, *_ = np.linalg.lstsq(x, local.y, rcond=None)
        return float(np.sum((local.y - x @ coef) ** 2))

    def grid(t: int, before_s: float, after_s: float) -> list[int]:
        steps = np.arange(-before_s, after_s + 1e-9, REFINE_STEP_S)
        return [int(t + k * 1e9) for k in steps]

    onsets = [t for t in grid(onset_ns, REFINE_OUT_S, REFINE_IN_S) if t >= int(t_ns[0])]
    ends: list[int | None] = [None]
    if end_ns is not None:
        ends += [t for t in grid(end_ns, REFINE_IN_S, REFINE_OUT_S) if t <= last]
    t0, t1 = onset_ns, end_ns
    for _ in range(2):
        t0 = min(onsets, key=lambda t: sse(t, t1))
        valid = [t for t in ends if t is None or t > t0]
        t1 = min(valid, key=lambda t: sse(t0, t))
    return t0, t1


def _follows_load(
    shear: ChannelResidual, load: ChannelResidual, onset_ns: int, end_ns: int | None, swing_floor: float
) -> bool:
    """Whether over [onset_ns, end_ns) the shear residual follows fz (BIAS_AS_CROSSTALK_SSE) with no offset
    beyond ``swing_floor``."""
    end = end_ns if end_ns is not None else int(shear.t_ns[-1]) + 1
    use = (shear.swing | shear.stance) & (shear.t_ns >= onset_ns) & (shear.t_ns < end)
    use &= np.isfinite(shear.residual) & np.isfinite(load.measured)
    if np.count_nonzero(use & shear.swing) < 10 or np.count_nonzero(use & shear.stance) < 10:
        return False  # the contrast needs both
    y, fz = shear.residual[use], load.measured[use]
    sse_bias = float(np.sum((y - y.mean()) ** 2))
    sse_load = float(np.sum((y - fz * (fz @ y) / (fz @ fz)) ** 2))
    both, *_ = np.linalg.lstsq(np.column_stack([np.ones(y.size), fz]), y, rcond=None)
    return sse_load < BIAS_AS_CROSSTALK_SSE * sse_bias and abs(float(both[0])) < swing_floor


def _load_following_error(fit: CrosstalkFit, shear: ChannelResidual, load: ChannelResidual) -> float:
    """Median |(gain - 1) e + k fz| of ``fit`` over its span's single-support stance frames (0: none)."""
    end = fit.end_ns if fit.end_ns is not None else int(shear.t_ns[-1]) + 1
    on = shear.stance & (shear.t_ns >= fit.onset_ns) & (shear.t_ns < end)
    on &= np.isfinite(shear.expected) & np.isfinite(load.measured)
    if not on.any():
        return 0.0
    err = (fit.gain - 1.0) * shear.expected[on] + fit.coefficient * load.measured[on]
    return float(np.median(np.abs(err)))


def _first_observable_ns(ch: ChannelResidual) -> int:
    use = np.flatnonzero((ch.swing | ch.stance) & np.isfinite(ch.residual))
    return int(ch.t_ns[use[0]]) if use.size else int(ch.t_ns[0])


def _finding(fit: CrosstalkFit, ctx: DetectionContext, first_ns: int) -> Finding:
    k = fit.coefficient
    axis = fit.channel[1].upper()
    return Finding(
        sensor=fit.sensor,
        channel=fit.channel,
        type=FindingType.CROSSTALK,
        start_s=_start_s(fit, ctx, first_ns),
        end_s=None if fit.end_ns is None else ctx.to_s(fit.end_ns),
        magnitude=round(k, 4),
        unit="N/N",
        confidence=round(fit.confidence, 3),
        text=(
            f"{fit.channel} reads {k:+.3f} × fz (± {fit.half_width:.3f}, 95 %): Fz-to-F{axis} cross-talk; "
            "recalibrate the F/T matrix"
        ),
        evidence=abs(k),
        ci95=round(fit.half_width, 4),
    )


def explain_by_crosstalk(findings: list[Finding], crosstalk: list[Finding], end_s: float) -> list[Finding]:
    """The findings with each cross-talk finding in place of the offset-family findings (bias, drift, gain)
    of its channel that overlap it: one root cause, one finding. A cross-talk mostly inside a stuck, clipped,
    missing or late reading of its channel is that fault's symptom and goes instead (a shear channel stuck at
    -150 N through a stance reads a share of the load it misses: +0.10 x fz over the stuck span). ``end_s``:
    the log's end, s from its start (a finding's end where it lasts to the end)."""

    def span(f: Finding) -> tuple[float, float]:
        return f.start_s, end_s if f.end_s is None else f.end_s

    def inside_a_cause(c: Finding) -> bool:
        a, b = span(c)
        for f in findings:
            if f.type in CAUSES and (f.sensor, f.channel) in ((c.sensor, c.channel), (c.sensor, "all")):
                fa, fb = span(f)
                if max(0.0, min(b, fb) - max(a, fa)) >= 0.5 * (b - a):
                    return True
        return False

    crosstalk = [c for c in crosstalk if not inside_a_cause(c)]
    out = []
    for f in findings:
        same = [c for c in crosstalk if c.sensor == f.sensor and c.channel == f.channel]
        if f.type in OFFSET_TYPES and same and overlaps_any(f, same):
            continue
        out.append(f)
    return out + crosstalk
