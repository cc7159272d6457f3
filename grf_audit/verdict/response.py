"""How a force sensor's reading was produced: a causal first-order low-pass and a pure delay, identified.

Many robots log not the raw F/T reading but their own estimator's output, filtered (iCub's sole wrenches: the
whole-body estimate through a first-order low-pass of a few hertz). An estimate compared with such a reading
must first go through the same response, or every detector judges content the reference cannot carry.

``identify_response`` fits ``measured ≈ H(expected) + b`` over the observable frames, H a causal first-order
low-pass of cut-off f_c followed by a delay D, on a grid of (f_c or no filter) × D refined around its best
node; the offset b absorbs a sensor's own offset. Both series are first band-limited (zero-phase) to
ANALYSIS_BAND_HZ, where a walk's loads live: an estimate's error above it (an accelerometer's vibration,
white noise at 1 kHz) is lowered by any low-pass and would otherwise pass for a filtered reading. Candidate
cut-offs still act on what is below that band. The gain is held at 1: a free gain shrinks an estimate's
wide-band error as a filter does, and chose 0.12 × m·g for iCub's nearly constant total load.
The cost is a clipped (Huber-like) squared residual with one clip level for every candidate, so impacts and
spikes do not choose the filter. A filter is reported only when it beats the best unfiltered fit by
``MARGIN``: a sensor logged raw (the simulator's) is "none".

``lowpass`` applies a response to a per-frame series: the filter runs on through contact switches (the robot's
filter runs on continuously, and a swing foot's estimate is zero as the robot's own is, so the lagging decay
after lift-off is part of the reading) and restarts, from the steady state of its first value, after a gap or
a run of invalid frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64, I64

# Grid of the identification. Cut-offs above GRID_TOP_SHARE of the Nyquist frequency attenuate nothing the
# sampling keeps: they are not candidates.
LOWPASS_RANGE_HZ = (0.5, 50.0)
DELAY_MAX_S = 0.1
COARSE_LOWPASS_STEPS = 25
COARSE_DELAY_STEP_S = 0.01
FINE_DELAY_STEP_S = 0.001
GRID_TOP_SHARE = 0.8
# A filter (or a delay) is identified when it lowers the clipped residual RMS by this share of the best fit
# without it.
MARGIN = 0.05
CLIP_MADS = 3.0  # clip level of the residual, in robust standard deviations of the unfiltered fit
GAP_SAMPLES = 5  # a stamp gap longer than this many sample intervals restarts the filter
COHERENCE_BAND_HZ = (0.5, 10.0)
ANALYSIS_BAND_HZ = 20.0
MAX_FIT_FRAMES = 50_000  # Butterworth order 2, forward and backward
# A trial that pins the cut-off down only loosely (few steps, a flat cost) says so: the range of cut-offs whose
# cost is within this share of the best one's.
RANGE_SHARE = 0.05

SOURCES = ("identified", "none", "config")


@dataclass(frozen=True)
class SensorResponse:
    """The response an estimate must pass through to be compared with a sensor's reading."""

    lowpass_hz: float | None  # first-order cut-off; None: no filter
    lowpass_range_hz: tuple[float, float] | None  # the cut-offs fitting within RANGE_SHARE of the best
    order: int  # 1 with a filter, 0 without
    delay_s: float
    source: str  # "identified" | "none" | "config"
    rms_with: float  # clipped residual RMS with this response (channel unit, or pooled: identify_response)
    rms_without: float  # the same with neither filter nor delay
    coherence: (
        float  # mean squared coherence of expected and measured over COHERENCE_BAND_HZ; NaN: not fitted
    )
    frames: int  # observable frames the fit used

    @property
    def improvement(self) -> float:
        """Share of the unfiltered fit's residual RMS that this response removes."""
        return 1.0 - self.rms_with / self.rms_without if self.rms_without > 0 else 0.0

    def to_json(self) -> dict[str, object]:
        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else float(x)

        return {
            "lowpass_hz": self.lowpass_hz,
            "lowpass_range_hz": None if self.lowpass_range_hz is None else list(self.lowpass_range_hz),
            "order": self.order,
            "delay_s": self.delay_s,
            "source": self.source,
            "rms_with": num(self.rms_with),
            "rms_without": num(self.rms_without),
            "coherence": num(self.coherence),
            "frames": self.frames,
        }


NO_RESPONSE = SensorResponse(None, None, 0, 0.0, "none", np.nan, np.nan, np.nan, 0)


def configured_response(lowpass_hz: float | None = None, delay_s: float = 0.0) -> SensorResponse:
    """A response the robot configuration declares (``ft_sensors[].response``): nothing fitted."""
    if lowpass_hz is not None and not lowpass_hz > 0:
        raise ValueError(f"lowpass_hz must be > 0, got {lowpass_hz}")
    if not delay_s >= 0:
        raise ValueError(f"delay_s must be >= 0, got {delay_s}")
    order = 0 if lowpass_hz is None else 1
    return SensorResponse(lowpass_hz, None, order, float(delay_s), "config", np.nan, np.nan, np.nan, 0)


def sample_interval_s(t_ns: I64) -> float:
    """The stream's nominal sample interval: the median stamp difference (robust to jitter and gaps)."""
    return float(np.median(np.diff(t_ns))) * 1e-9 if t_ns.shape[0] > 1 else 1e-3


def lowpass(t_ns: I64, x: F64, lowpass_hz: float | None, delay_s: float = 0.0) -> F64:
    """``x`` (n,) or (n, c) through a causal first-order low-pass of cut-off ``lowpass_hz`` (None: none), then
    delayed by ``delay_s`` (the value at t - delay, linearly interpolated; the first value before the start).

    The filter is the bilinear (Tustin) discretisation of 1 / (1 + s / (2π f_c)) at the stream's nominal
    rate, as robots' estimators implement it (a unit DC gain, the analog phase at low frequency); it restarts
    at the steady state of the first value of every run of finite frames not broken by a stamp gap."""
    x = np.asarray(x, dtype=np.float64)
    y = x.copy() if lowpass_hz is None else _first_order(t_ns, x, lowpass_hz)
    if delay_s > 0.0:
        y = _delayed(t_ns, y, delay_s)
    return y


def _first_order(t_ns: I64, x: F64, lowpass_hz: float) -> F64:
    from scipy.signal import lfilter  # scipy.signal takes 0.5 s or more to import: only where a filter runs

    dt = sample_interval_s(t_ns)
    k = 2.0 / (2.0 * np.pi * lowpass_hz * dt)  # 2 τ / T
    b = np.array([1.0, 1.0]) / (1.0 + k)
    a = np.array([1.0, (1.0 - k) / (1.0 + k)])
    zi_unit = b[1] - a[1] * 1.0  # lfilter's state for a steady input of 1 (output 1): z = b1 - a1
    two_d = x.ndim == 2
    cols = x if two_d else x[:, None]
    out = np.full_like(cols, np.nan)
    finite = np.all(np.isfinite(cols), axis=1)
    broken = np.concatenate([[True], np.diff(t_ns) > GAP_SAMPLES * dt * 1e9]) if t_ns.size else finite
    for lo, hi in _runs(finite, broken):
        seg = cols[lo:hi]
        zi = zi_unit * seg[:1]  # (1, c): start in steady state at the first value
        out[lo:hi], _ = lfilter(b, a, seg, axis=0, zi=zi)
    return out if two_d else out[:, 0]


def _runs(finite: NDArray[np.bool_], broken: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[lo, hi) of the runs of finite frames, split where ``broken`` marks a frame after a stamp gap."""
    starts = np.flatnonzero(finite & (broken | ~np.concatenate([[False], finite[:-1]])))
    ends = np.flatnonzero(finite & np.concatenate([~finite[1:] | broken[1:], [True]])) + 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _interpolation(t: F64, at: F64) -> tuple[NDArray[np.intp], F64]:
    """Linear interpolation of samples at ``t`` (ascending) to ``at``: the left sample and the right one's
    weight (held at the ends, as np.interp)."""
    at = np.clip(at, t[0], t[-1])
    lo = np.clip(np.searchsorted(t, at, side="right") - 1, 0, max(t.size - 2, 0))
    span = t[lo + 1] - t[lo] if t.size > 1 else np.ones_like(at)
    return lo, np.clip((at - t[lo]) / np.where(span > 0, span, 1.0), 0.0, 1.0)


def _delayed(t_ns: I64, y: F64, delay_s: float) -> F64:
    if delay_s <= 0.0:
        return y
    t = (t_ns - t_ns[0]).astype(np.float64) * 1e-9
    at = t - delay_s
    if y.ndim == 1:
        return np.interp(at, t, y)
    return np.column_stack([np.interp(at, t, y[:, j]) for j in range(y.shape[1])])


@dataclass(frozen=True)
class _Fit:
    lowpass_hz: float | None
    delay_s: float
    rms: float


def identify_response(
    t_ns: I64, expected: F64, measured: F64, observable: NDArray[np.bool_], max_delay_s: float = DELAY_MAX_S
) -> SensorResponse:
    """The first-order low-pass and delay that best turn ``expected`` into ``measured`` (module docstring),
    or "none" when neither beats the plain fit by MARGIN. Arrays (n,) for one channel, or (n, c) for the
    channels of one sensor, which share its response (a sensor's channels are filtered alike: together they
    pin it down where one channel's cost is flat); ``observable`` (n,) marks the frames where the expected
    values are determined by the data (frames with a NaN in either series are skipped). With several channels
    the cost is each channel's residual in robust standard deviations of its plain fit, pooled."""
    expected = np.asarray(expected, dtype=np.float64)
    measured = np.asarray(measured, dtype=np.float64)
    one = expected.ndim == 1
    expected = expected[:, None] if one else expected
    measured = measured[:, None] if one else measured
    finite = np.all(np.isfinite(measured) & np.isfinite(expected), axis=1)
    use = np.asarray(observable, dtype=bool) & finite
    if use.sum() < 20:
        return NO_RESPONSE
    fs = 1.0 / sample_interval_s(t_ns)
    # NaN frames of the expected series are held at their neighbour's value only to keep the filter running;
    # they are never fitted.
    filled = _band_limited(_fill(expected), fs)
    # The cost is read on at most MAX_FIT_FRAMES of them, evenly spread (a long trial's grid stays cheap).
    rows = np.flatnonzero(use)
    rows = rows[:: max(1, -(-rows.size // MAX_FIT_FRAMES))]
    m = _band_limited(_fill(measured), fs)[rows]
    clip = _clip_level(filled[rows], m)
    if np.any(clip == 0.0):
        return NO_RESPONSE
    # One channel: its own unit; several: each in its plain fit's robust standard deviations.
    unit = np.ones_like(clip) if one else clip / CLIP_MADS

    t_s = (t_ns - t_ns[0]).astype(np.float64) * 1e-9
    taps: dict[
        float, tuple[NDArray[np.intp], F64]
    ] = {}  # per delay: where the rows read, shared by all cut-offs
    # The grid's ~540 fits are the identification's whole cost: they run channel-major (each channel's rows
    # contiguous), where the rows' gather and the median's partition are several times faster than across
    # the channels of each frame.
    offset_fit = _OffsetFit(m, clip, unit)

    def fit(lowpass_hz: float | None, delays: F64) -> list[_Fit]:
        y = np.ascontiguousarray(lowpass(t_ns, filled, lowpass_hz).T)  # (c, n)
        out = []
        for d in delays:
            key = round(float(d), 9)
            if key not in taps:
                taps[key] = _interpolation(t_s, t_s[rows] - key)
            out.append(_Fit(lowpass_hz, float(d), offset_fit(y, *taps[key])))
        return out

    top = min(LOWPASS_RANGE_HZ[1], GRID_TOP_SHARE * fs / 2.0)
    coarse_hz = np.geomspace(LOWPASS_RANGE_HZ[0], top, COARSE_LOWPASS_STEPS)
    coarse_d = np.arange(0.0, max_delay_s + 1e-12, COARSE_DELAY_STEP_S)
    plain = fit(None, np.zeros(1))[0]
    no_filter = min(fit(None, coarse_d), key=lambda f: f.rms)
    no_filter = min(fit(None, _around(no_filter.delay_s, max_delay_s)), key=lambda f: f.rms)
    coarse = [f for hz in coarse_hz for f in fit(float(hz), coarse_d)]
    best = min(coarse, key=lambda f: f.rms)
    # Refine: the neighbouring cut-offs at five times the density, delays to the millisecond near the best.
    ratio = float(coarse_hz[1] / coarse_hz[0])
    assert best.lowpass_hz is not None
    fine_hz = best.lowpass_hz * ratio ** np.linspace(-1.0, 1.0, 11)
    fine_hz = fine_hz[(fine_hz >= LOWPASS_RANGE_HZ[0]) & (fine_hz <= top)]
    fine = [f for hz in fine_hz for f in fit(float(hz), _around(best.delay_s, max_delay_s))]
    best = min([best, *fine], key=lambda f: f.rms)
    near = [
        f.lowpass_hz for f in (*coarse, *fine) if f.rms <= (1.0 + RANGE_SHARE) * best.rms and f.lowpass_hz
    ]

    coherence = _coherence(_fill(expected), measured, fs)
    if best.rms <= (1.0 - MARGIN) * no_filter.rms:
        chosen, source = best, "identified"
    elif no_filter.rms <= (1.0 - MARGIN) * plain.rms:
        chosen, source = no_filter, "identified"
    else:
        chosen, source = plain, "none"
    return SensorResponse(
        lowpass_hz=None if chosen.lowpass_hz is None else round(chosen.lowpass_hz, 3),
        lowpass_range_hz=None if chosen.lowpass_hz is None else (round(min(near), 3), round(max(near), 3)),
        order=0 if chosen.lowpass_hz is None else 1,
        delay_s=round(chosen.delay_s, 4),
        source=source,
        rms_with=chosen.rms,
        rms_without=plain.rms,
        coherence=coherence,
        frames=int(use.sum()),
    )


def _band_limited(x: F64, fs: float) -> F64:
    from scipy.signal import butter, sosfiltfilt

    band = min(ANALYSIS_BAND_HZ, GRID_TOP_SHARE * fs / 2.0)
    return np.asarray(sosfiltfilt(butter(2, band, fs=fs, output="sos"), x, axis=0))


def _around(delay_s: float, max_delay_s: float) -> F64:
    lo = max(0.0, delay_s - COARSE_DELAY_STEP_S)
    hi = min(max_delay_s, delay_s + COARSE_DELAY_STEP_S)
    return np.arange(lo, hi + 1e-12, FINE_DELAY_STEP_S)


def _fill(x: F64) -> F64:
    """NaNs of each column replaced by the nearest earlier finite value (the first finite value before it)."""
    if x.ndim == 2:
        return np.column_stack([_fill(x[:, j]) for j in range(x.shape[1])])
    finite = np.isfinite(x)
    if finite.all() or not finite.any():
        return np.nan_to_num(x)
    idx = np.where(finite, np.arange(x.size), 0)
    np.maximum.accumulate(idx, out=idx)
    out = x[idx]
    out[: np.argmax(finite)] = x[np.argmax(finite)]
    return out


def _clip_level(e: F64, m: F64) -> F64:
    """(c,) CLIP_MADS robust standard deviations of each channel's plain residual (one level for every
    candidate)."""
    r = m - e
    return CLIP_MADS * 1.4826 * np.median(np.abs(r - np.median(r, axis=0)), axis=0)


def _offset_fit(y: F64, m: F64, clip: F64, unit: F64) -> float:
    """Clipped residual RMS (in ``unit`` per channel, pooled) of ``m ≈ y + b``: b the median per channel,
    then one Huber step. ``y``, ``m`` (rows, c)."""
    r = m - y
    b = np.median(r, axis=0)
    b = b + np.mean(np.clip(r - b, -clip, clip), axis=0)
    return float(np.sqrt(np.mean((np.minimum(np.abs(r - b), clip) / unit) ** 2)))


class _OffsetFit:
    """``_offset_fit`` of the rows ``m`` (rows, c) against a series read at the rows of one delay, channel-major
    and on buffers kept from one fit to the next: the same median (the same partition's middle values), the
    same Huber step and cost, its sums pairwise along each channel (numpy sums a frame-major column row after
    row, a far slower pass): within 1e-14 relative of ``_offset_fit``."""

    def __init__(self, m: F64, clip: F64, unit: F64) -> None:
        self.m = np.ascontiguousarray(m.T)  # (c, rows)
        self.clip = clip[:, None]
        self.unit_sq = unit**2
        self.r = np.empty_like(self.m)
        self.part = np.empty_like(self.m)
        self.tmp = np.empty_like(self.m)
        rows = self.m.shape[1]
        self.hi = np.empty(rows, dtype=np.intp)  # per fit, not per delay: the taps stay (lo, w) per delay
        self.w_left = np.empty(rows)
        half = rows // 2
        self.kth = [half - 1, half] if rows % 2 == 0 else [half]

    def __call__(self, y: F64, lo: NDArray[np.intp], w: F64) -> float:
        """``y`` (c, n) the filtered series; the rows read it at ``lo`` and ``lo + 1`` (both within it), the
        right one with weight ``w`` (``_interpolation``)."""
        r, tmp, rows = self.r, self.tmp, self.m.shape[1]
        hi = np.add(lo, 1, out=self.hi)
        w_left = np.subtract(1.0, w, out=self.w_left)
        # r = m - (y[lo] (1 - w) + y[lo + 1] w), as _offset_fit's caller reads the rows and forms the residual.
        # mode="clip" only because "raise" buffers ``out`` (a third of the gather's time): no index is out.
        np.take(y, lo, axis=1, out=r, mode="clip")
        np.multiply(r, w_left, out=r)
        np.take(y, hi, axis=1, out=tmp, mode="clip")
        np.multiply(tmp, w, out=tmp)
        np.add(r, tmp, out=r)
        np.subtract(self.m, r, out=r)
        np.copyto(self.part, r)
        self.part.partition(self.kth, axis=1)
        mid = self.part[:, self.kth]
        b = (mid[:, 0] + mid[:, 1]) / 2.0 if len(self.kth) == 2 else mid[:, 0]  # np.median's middle
        b = b[:, None]
        np.subtract(r, b, out=tmp)
        np.clip(tmp, -self.clip, self.clip, out=tmp)
        b = b + np.sum(tmp, axis=1, keepdims=True) / rows
        np.subtract(r, b, out=tmp)
        np.abs(tmp, out=tmp)
        np.minimum(tmp, self.clip, out=tmp)
        # Each channel's sum of squares in one pass, then its unit: the cost's last three passes in one.
        sum_sq = np.einsum("ij,ij->i", tmp, tmp) / self.unit_sq
        return float(np.sqrt(np.sum(sum_sq) / tmp.size))


def _coherence(e: F64, m: F64, fs: float) -> float:
    """Mean magnitude-squared coherence of expected and measured over COHERENCE_BAND_HZ and the channels
    (NaN: too short)."""
    from scipy.signal import coherence

    ok = np.all(np.isfinite(m), axis=1)
    nperseg = int(min(ok.sum() // 4, round(4.0 * fs)))
    if nperseg < 16:
        return float("nan")
    f, c = coherence(e[ok], m[ok], fs=fs, nperseg=nperseg, axis=0)
    band = (f >= COHERENCE_BAND_HZ[0]) & (f <= min(COHERENCE_BAND_HZ[1], fs / 2.0))
    return float(np.mean(c[band])) if band.any() else float("nan")
