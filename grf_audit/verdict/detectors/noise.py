"""Noise increase and spikes: the residual's fast part, windowed, against the trial's own typical level."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter

from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import (
    WINDOW_S,
    bridge,
    grouped_median,
    median_step,
    runs,
    window_span,
    windows,
)
from grf_audit.verdict.findings import SAMPLES_PER_FRAME, DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual

# A reading low-passed below this (its sensor's response, verdict/matched.py) has no fast content of its own:
# its spikes are judged on its samples, not on the frames.
FULL_BAND_MIN_HZ = 50.0
# A pressure point's excursion down to within this many robust deviations of its swing reading (its unloaded
# level) is a point losing its contact (a rocking foot's lightly loaded corner, 1-3 ms), not a spike.
UNLOADED_SIGMAS = 5.0


@dataclass(frozen=True, kw_only=True)
class NoiseDetector(Detector):
    """Swing and stance are judged apart: in swing the residual's fast part is the sensor's own noise, in stance it
    also carries the estimate's (differentiated encoders), so each has its own typical level. The quietest
    well-sampled windows set that level (``typical_percentile`` of those with ``typical_min_frames`` frames),
    so that a noise increase over most of the trial still shows.
    """

    emits = (FindingType.NOISE, FindingType.SPIKES)

    # A noise level or spike must also exceed this share of the load scale: the estimate's own fast error varies
    # with the gait (impacts, harder gaits), and the trial's quiet windows alone understate it.
    noise_floor: float = 0.01
    fast_median_size: int = 9  # samples of the running median that separates the fast part of a residual
    # A noise level's typical value: a low percentile of the windows with enough frames for a steady robust
    # estimate (MAD of 100 samples: about 10 %), not of every window (a short one can be quiet by chance).
    typical_min_frames: int = 100
    typical_percentile: float = 2.0
    max_spike_samples: int = 3  # a spike is a short excursion; anything longer is an event, not a spike
    min_spikes: int = 3  # fewer spike frames are no spikes finding
    min_finding_s: float = 1.0  # noisy windows in a row for this long (two windows)
    max_bridge_s: float = 4.0  # longest stretch without a quiet window bridged inside one noise finding

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        # A low-passed reading's spikes are judged on its own samples (verdict/sample_spikes.py): no load the
        # filter passes makes one, and on the frames only the few that a frame falls on would show. So are a
        # pressure point's sampled faster than the frames, whose foot's other points tell a load from a spike.
        own_samples = _on_own_samples(ch, ctx)
        win = windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        floor = self.noise_floor * ch.load_scale
        noisy = np.zeros(n_win, dtype=bool)
        levelled = np.zeros(n_win, dtype=bool)  # windows with a noise level in either condition
        spike_flags = np.zeros(ch.t_ns.shape, dtype=bool)
        fast_all = np.full(ch.t_ns.shape, np.nan)
        typicals = []
        for cond in (ch.swing, ch.stance):
            # The fast part on the condition's frames only (``fast_values`` of the residual masked to them,
            # without the masked copy and its whole-trial output).
            idx = np.flatnonzero(cond & np.isfinite(ch.residual))
            # Two fast parts: the residual's and the reading's own. A sensor's noise or spike is in both; the
            # estimate's own fast error (differentiated 100-200 Hz encoders give a point-force estimate 15-20 N
            # of it) only in the residual; the fast loads the estimate follows only in the reading. The sensor
            # is judged by the smaller of the two levels, and a spike must be in both.
            fast = fast_values(ch.residual[idx], idx, self.fast_median_size)
            reading = fast_values(ch.measured[idx], idx, self.fast_median_size)
            ok = np.isfinite(fast) & np.isfinite(reading)
            at, fast_ok = (idx, fast) if ok.all() else (idx[ok], fast[ok])
            reading_ok = reading if ok.all() else reading[ok]
            level = 1.4826 * np.fmin(
                grouped_median(np.abs(fast_ok), win[at], n_win, 10),
                grouped_median(np.abs(reading_ok), win[at], n_win, 10),
            )
            have = np.isfinite(level)
            levelled |= have
            if have.sum() < 3:
                continue
            # The typical level: the quietest well-sampled windows (a noise increase may cover most of a short
            # trial).
            count = np.bincount(win[at], minlength=n_win)
            sampled = have & (count >= self.typical_min_frames)
            typical = float(np.percentile(level[sampled if sampled.any() else have], self.typical_percentile))
            typicals.append(typical)
            noisy_here = have & (np.nan_to_num(level) > max(4.0 * typical, floor))
            # One noise episode split by windows that say nothing (no usable frames, or in between levels):
            # bridged unless a window between is clearly at this condition's typical level. Only this
            # condition's quiet windows count: the other's typical level may hide the noise (in stance the
            # estimate's own fast error is larger), which is no evidence that it stopped.
            bridge(noisy_here, self.max_bridge_s, have & (np.nan_to_num(level) < 2.0 * typical))
            noisy |= noisy_here
            big = np.zeros(ch.t_ns.shape, dtype=bool)
            spike_level = max(12.0 * typical, 5 * floor)
            big[idx] = (np.abs(np.nan_to_num(fast)) > spike_level) & (
                np.abs(np.nan_to_num(reading)) > spike_level
            )
            for i0, i1 in runs(big):
                if i1 - i0 <= self.max_spike_samples and not own_samples:
                    spike_flags[i0:i1] = True
            fast_all[at] = fast_ok
            del idx, fast, reading, ok, at, fast_ok, reading_ok, big
        out: list[Finding] = []
        for w0, w1 in runs(noisy):
            if (w1 - w0) * WINDOW_S < self.min_finding_s:
                continue
            i0, i1 = window_span(win, w0, w1)
            std = float(np.nanstd(fast_all[i0 : i1 + 1]))
            text = f"{ch.sensor}.{ch.channel} noise {std:.3g} {ch.unit} (typical {min(typicals):.3g})"
            t0, t1 = int(ch.t_ns[i0]), int(ch.t_ns[i1])
            out.append(finding(ch, ctx, FindingType.NOISE, t0, t1, round(std, 4), ch.unit, 0.8, text))
        # Not spikes: the big excursions of a noise episode, in its windows or the ones beside them (noise that
        # starts or ends inside a window leaves that window below the noisy level, its excursions as large).
        near_noisy = noisy.copy()
        near_noisy[1:] |= noisy[:-1]
        near_noisy[:-1] |= noisy[1:]
        if own_samples and typicals:
            judged = levelled & ~near_noisy
            out += self._sample_spikes(ch, ctx, win, judged, max(12.0 * max(typicals), 5 * floor))
            return out
        spikes = np.flatnonzero(spike_flags & ~near_noisy[win])
        if spikes.size >= self.min_spikes:
            out.append(_spikes_finding(ch, ctx, ch.t_ns[spikes], fast_all[spikes]))
        return out

    def _sample_spikes(
        self,
        ch: ChannelResidual,
        ctx: DetectionContext,
        win: np.ndarray,
        judged: np.ndarray,
        level: float,
    ) -> list[Finding]:
        """Spikes of a low-passed reading from its own samples' excursions above ``level``, in the ``judged``
        windows: those with a noise level (observable frames: where the robot stands in double support, the
        noise detector knows no level, and an excursion there is no more a spike than noise), outside the
        noise episodes."""
        ex = ctx.sample_excursions.get((ch.sensor, ch.channel))
        if ex is None:
            return []
        t_x, v_x = ex.t_ns, ex.fast
        if ch.bandwidth_hz is not None:
            # What the low-pass itself can do in one sample with a load step of the channel's load scale
            # (verdict/sample_spikes.py): an excursion must exceed it.
            filter_step = 1.0 - np.exp(-2.0 * np.pi * ch.bandwidth_hz * ex.period_ns * 1e-9)
            level = max(level, float(filter_step) * ch.load_scale)
        inside = (t_x >= ch.t_ns[0]) & (t_x <= ch.t_ns[-1]) & (np.abs(v_x) > level)
        if ch.kind == "pressure" and ex.value is not None:
            inside &= ~self._unloaded(ch, v_x, ex.value)
        t_x, v_x = t_x[inside], v_x[inside]
        # Between two observable frames only (swing or single-support stance, away from a contact change), as
        # the frames' own spikes are.
        at = np.clip(np.searchsorted(ch.t_ns, t_x, side="right") - 1, 0, ch.t_ns.size - 1)
        after = np.minimum(at + 1, ch.t_ns.size - 1)
        observable = ch.swing | ch.stance
        quiet = judged[win[at]] & observable[at] & observable[after]
        t_x, v_x = t_x[quiet], v_x[quiet]
        if t_x.size < self.min_spikes:
            return []
        if ch.kind == "pressure":
            # A train, as the frames count one: at the samples' rate one excursion of up to
            # ``max_spike_samples`` samples is one spike, and a finding needs ``min_spikes`` of them.
            events = 1 + int(np.count_nonzero(np.diff(t_x) > 1.5 * self.max_spike_samples * ex.period_ns))
            if events < self.min_spikes:
                return []
        return [_spikes_finding(ch, ctx, t_x, v_x)]

    def _unloaded(self, ch: ChannelResidual, fast: F64, value: F64) -> NDArray[np.bool_]:
        """Which of a pressure point's downward excursions (``fast``, their samples ``value``) read the point
        unloaded: within UNLOADED_SIGMAS robust deviations (at least the noise floor) of its swing reading."""
        swing = ch.measured[ch.swing & np.isfinite(ch.measured)]
        if swing.size == 0:
            return np.zeros(fast.shape, dtype=bool)
        zero = float(np.median(swing))
        sigma = 1.4826 * float(np.median(np.abs(swing - zero)))
        margin = max(UNLOADED_SIGMAS * sigma, self.noise_floor * ch.load_scale)
        return (fast < 0) & (value <= zero + margin)


def _on_own_samples(ch: ChannelResidual, ctx: DetectionContext) -> bool:
    """Whether ``ch``'s spikes are judged on its reading's own samples (``NoiseDetector.detect``): a
    low-passed reading's, or a pressure point's sampled faster than the frames."""
    ex = ctx.sample_excursions.get((ch.sensor, ch.channel))
    if ex is None:
        return False
    if ch.bandwidth_hz is not None and ch.bandwidth_hz < FULL_BAND_MIN_HZ:
        return True
    faster = ch.t_ns.size > 1 and 0 < SAMPLES_PER_FRAME * ex.period_ns < median_step(ch.t_ns)
    return ch.kind == "pressure" and ex.value is not None and faster


def _spikes_finding(ch: ChannelResidual, ctx: DetectionContext, t_ns: I64, fast: F64) -> Finding:
    """The spikes finding of ``ch`` from its spikes' stamps (frames' or samples') and fast parts."""
    amp = float(np.median(np.abs(fast)))
    text = f"{ch.sensor}.{ch.channel}: {t_ns.size} spikes of about {amp:.3g} {ch.unit}"
    stamps = tuple(int(t) for t in t_ns)
    t0, t1 = int(t_ns[0]), int(t_ns[-1])
    return finding(ch, ctx, FindingType.SPIKES, t0, t1, round(amp, 3), ch.unit, 0.7, text, 0.0, stamps)


def fast_values(x: F64, idx: I64, size: int) -> F64:
    """``x`` minus its ``size``-sample running median, at the frames ``idx`` (ascending) of the finite samples
    ``x``: removes the slow model error, keeps noise and spikes.

    Filtered run by run of consecutive frames (a condition's frames come in runs of a few hundred), so that no
    window mixes two stances and no NaN enters the median; each run's ends repeat its edge sample (the
    "nearest" mode of a median filter). One filter over all runs placed end to end, then the frames within
    half a filter of a run's edge (whose windows reached into the next run) are filtered again on their own.
    """
    if idx.size == 0:
        return np.zeros(0)
    med = median_filter(x, size=size, mode="nearest")
    half = size // 2
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    starts = np.concatenate([[0], breaks])
    ends = np.concatenate([breaks, [idx.size]])
    # Frames of the joined array within half a filter of a run's start or end.
    near = np.zeros(idx.size, dtype=bool)
    for off in range(half):
        near[np.minimum(starts + off, idx.size - 1)] = True
        near[np.maximum(ends - 1 - off, 0)] = True
    k = np.flatnonzero(near)
    run = np.searchsorted(starts, k, side="right") - 1
    nb = np.clip(
        k[:, None] + np.arange(-half, half + 1)[None, :], starts[run][:, None], ends[run][:, None] - 1
    )
    med[k] = np.median(x[nb], axis=1)
    return np.subtract(x, med, out=med)
