"""Vibration of the IMU's mount: narrowband lines in the accelerometer, found once a trial and notched out.

A real robot's IMU board shakes with its mount and its drives (structural modes, gear meshing): the
accelerometer then carries steady sinusoids of tens of hertz that the base does not perform, and the
estimate takes them for the CoM's acceleration (``m c_dd``: 0.5 m/s² of vibration is 5 % of the weight in
the total force, and its moment about the CoM's height tens of N m at the soles). A walking body's own
acceleration below ``LINE_MIN_HZ`` is the gait (harmonics of a 1-2 Hz step rate) and above it is broadband
(impacts), so a line that stands far above its spectral neighbourhood there is the mount's, not the body's.

``find_vibration_lines`` looks for such lines, per IMU axis, over the trial's first seconds (the same samples
the orientation check reads, so the decision is one per trial whatever the streaming windows);
``notch_vibration`` removes them from the accelerometer at the estimator's frames with a local
least-squares fit (a polynomial for the body's motion plus the lines' sinusoids, over ``NOTCH_HALF_S`` either
side of each frame: a fixed FIR filter whose response is exactly zero at each line, one within the streaming
margin). A
trial without lines (every simulated trial with ideal sensors) is left exactly as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.ndimage import correlate1d, median_filter

from grf_audit.types import F64, I64

LINE_MIN_HZ = 10.0  # lines are looked for above the gait's own band
LINE_RATIO = 100.0  # a line's power over the median of its +-LINE_FLOOR_HZ neighbourhood (20 dB)
LINE_FLOOR_HZ = 2.0
LINE_MERGE_HZ = 1.0  # peaks closer than this are one line
# Nor near the sampling's Nyquist frequency: a peak there is the converter's aliasing, and a notch so close to
# it is ill-conditioned (one at 499.6 Hz of a 1 kHz IMU multiplied an iCub-like trial's load estimate by 9).
LINE_MAX_NYQUIST_SHARE = 0.8
MAX_LINES_PER_AXIS = 8
MIN_SPAN_S = 4.0  # a shorter IMU record is not searched (its spectrum cannot tell a line from the floor)
NOTCH_HALF_S = 0.15  # half-width of the notch's fit: within the streaming margin (0.25 s) less the verdict's
# transition guards (0.06 s), so that every frame a window keeps or looks at is filtered as over the trial
NOTCH_POLY_DEGREE = 2  # the body's motion (and gravity's share as the IMU tilts) within the fit


@dataclass(frozen=True)
class VibrationLines:
    """The accelerometer's vibration lines found on a trial (Hz, per IMU axis x, y, z)."""

    hz: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]
    ratio: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]  # each line's power over its floor
    span_s: float  # the part of the trial searched

    @property
    def any(self) -> bool:
        return any(self.hz)

    def to_json(self) -> dict[str, Any]:
        return {
            "lines_hz": {a: [round(f, 2) for f in fs] for a, fs in zip("xyz", self.hz, strict=True)},
            "span_s": round(self.span_s, 3),
        }


NO_LINES = VibrationLines(((), (), ()), ((), (), ()), 0.0)


def find_vibration_lines(t_ns: I64, acc_imu: F64, t0_ns: int, span_s: float) -> VibrationLines:
    """Lines of the accelerometer (module docstring) over its samples stamped in [t0, t0 + span_s), in stamp
    order (last duplicate wins). Periodogram with a Hann window on the samples' median period; a line is a
    local maximum above ``LINE_MIN_HZ`` whose power is ``LINE_RATIO`` times the median of its
    ``LINE_FLOOR_HZ`` neighbourhood, its frequency refined by a parabola through the log powers."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_ns.shape[0] < 16:
        return NO_LINES
    order = np.argsort(t_ns, kind="stable")
    ts = t_ns[order]
    last = np.ones(ts.shape[0], dtype=bool)
    last[:-1] = ts[1:] != ts[:-1]
    order, ts = order[last], ts[last]
    inside = (ts >= t0_ns) & (ts < t0_ns + int(round(span_s * 1e9)))
    x = np.asarray(acc_imu, dtype=np.float64)[order[inside]]
    ts = ts[inside]
    ok = np.all(np.isfinite(x), axis=1)
    x, ts = x[ok], ts[ok]
    if ts.shape[0] < 16:
        return NO_LINES
    dt = float(np.median(np.diff(ts))) * 1e-9
    read_s = float(ts[-1] - ts[0]) * 1e-9
    if dt <= 0 or read_s < MIN_SPAN_S:
        return NO_LINES
    # Samples on a steady clock (an IMU's own): the periodogram is taken on them as they come.
    n = x.shape[0]
    freq = np.fft.rfftfreq(n, dt)
    spec = np.abs(np.fft.rfft((x - x.mean(axis=0)) * np.hanning(n)[:, None], axis=0)) ** 2
    half = max(1, int(round(LINE_FLOOR_HZ / freq[1])))
    hz: list[tuple[float, ...]] = []
    ratios: list[tuple[float, ...]] = []
    for axis in range(3):
        p = spec[:, axis]
        floor = median_filter(p, size=2 * half + 1, mode="nearest")
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(floor > 0, p / floor, 0.0)
        peak = np.zeros(p.shape[0], dtype=bool)
        peak[1:-1] = (p[1:-1] >= p[:-2]) & (p[1:-1] > p[2:])
        band = (freq >= LINE_MIN_HZ) & (freq <= LINE_MAX_NYQUIST_SHARE * 0.5 / dt)
        cand = np.flatnonzero(peak & band & (r > LINE_RATIO))
        cand = cand[np.argsort(-r[cand])]
        found: list[tuple[float, float]] = []
        for k in cand:
            lp = np.log(p[k - 1 : k + 2])
            den = lp[0] - 2 * lp[1] + lp[2]
            shift = 0.5 * (lp[0] - lp[2]) / den if den < 0 else 0.0
            f = float(freq[k] + np.clip(shift, -0.5, 0.5) * freq[1])
            if all(abs(f - g) >= LINE_MERGE_HZ for g, _ in found):
                found.append((f, float(r[k])))
            if len(found) == MAX_LINES_PER_AXIS:
                break
        found.sort()
        hz.append(tuple(f for f, _ in found))
        ratios.append(tuple(q for _, q in found))
    return VibrationLines((hz[0], hz[1], hz[2]), (ratios[0], ratios[1], ratios[2]), read_s)


def notch_filter(lines_hz: tuple[float, ...], dt_s: float, half_s: float = NOTCH_HALF_S) -> F64:
    """The FIR (2h + 1 taps, centred) that removes the sinusoids at ``lines_hz`` from samples ``dt_s`` apart:
    the fitted lines' value at the centre of a local least-squares fit (polynomial + lines), subtracted."""
    h = max(1, int(round(half_s / dt_s)))
    tau = (np.arange(-h, h + 1) * dt_s)[:, None]
    poly = (tau / (h * dt_s)) ** np.arange(NOTCH_POLY_DEGREE + 1)[None, :]
    w = 2.0 * np.pi * np.asarray(lines_hz, dtype=np.float64)[None, :]
    design = np.hstack([poly, np.cos(w * tau), np.sin(w * tau)])
    # Unweighted: narrow notches (about 1 / (2 half_s) wide). A tapered fit ripples less below the lines (an
    # unweighted one gains up to 10-30 % around 5 Hz with several lines at 12-44 Hz) but its notches are twice
    # as wide and take more of the touchdowns' broadband content with them: against the simulator's truth the
    # total Fz near contact changes erred by 4.7 % of the weight (Hann taper), 4.1 % (its square root) and
    # 3.6 % (unweighted) on the "real" profile's nominal walk (benchmarks/accuracy.py).
    coef = np.linalg.pinv(design)  # (columns, taps)
    k = len(lines_hz)
    p = NOTCH_POLY_DEGREE + 1
    taps = -coef[p : p + k].sum(axis=0)  # cos(0) = 1, sin(0) = 0: the lines at the centre
    taps[h] += 1.0
    return taps


def notch_vibration(acc_imu: F64, lines: VibrationLines, dt_s: float) -> F64:
    """``acc_imu`` (n, 3) at frames ``dt_s`` apart with each axis's lines removed; the array itself when there
    are none. Each run of finite rows is filtered on its own; within the filter's half-width of a run's ends
    (where the fit would reach past the data) the samples are left as they are."""
    if not lines.any:
        return acc_imu
    out = np.array(acc_imu, dtype=np.float64, copy=True)
    finite = np.all(np.isfinite(out), axis=1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
    for axis, hz in enumerate(lines.hz):
        if not hz:
            continue
        taps = notch_filter(hz, dt_s)
        h = taps.shape[0] // 2
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a <= 2 * h:
                continue
            seg = out[a:b, axis]
            filtered = correlate1d(seg, taps, mode="nearest")
            seg[h : b - a - h] = filtered[h : b - a - h]
    return out
