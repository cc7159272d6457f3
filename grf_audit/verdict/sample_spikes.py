"""Single-sample excursions of each force reading at its own sampling rate: the evidence for spikes on a
low-passed reading, and on a pressure point sampled faster than the encoders.

The residual channels live on the encoders' timeline (estimate/align.py). A reading sampled faster than the
encoders (a 1 kHz F/T stream beside 100-200 Hz encoders) is resampled onto it, and a spike one sample long
then reaches a frame only when a frame falls on it: one in five to ten of them. On a raw reading that is all
the detectors can use: a fast excursion there may also be an impact (a touchdown's, a toe-off's on one
pressure point), which only the estimate at that instant, on a frame, tells apart. On a low-passed reading
it is not: a first-order low-pass at f_c moves by at most 1 - exp(-2π f_c dt) of its input's jump per sample
(2 % at 3 Hz and 1 kHz), so a one-sample excursion of A needs an input step of A / (1 - exp(-2π f_c dt)), and
a walking robot's load makes none beyond that share of the channel's load scale. Such an excursion is the
sensor's (or its logging chain's) own, whatever the estimate says, and the spike test of a low-passed channel
is made on the reading's own samples (detectors/noise.py). At 100 Hz the share is 17 % at 3 Hz: a reading
logged that slowly keeps only the spikes no load could make.

A raw pressure point sampled faster than the encoders (1 kHz beside 100-200 Hz) has no low-pass to bound what
a load can do, but it has neighbours: the foot's other points, read at the same instants. Between observable
frames (away from every contact change) the fast loads a walking foot makes on one point are of two kinds,
measured on the simulator's fast long-step gait (the only healthy gait that made any, 60-160 N): the foot
rocking, whose load moves between points (the others' summed fast part 0.8-1.2 times the point's, opposite),
and a lightly loaded point losing its contact for 1-3 ms (the point reads its unloaded level). A sensor's
own spike is neither: the others read nothing of it (under 3 % of it on the simulated spike trains), and it
lands anywhere. The scan keeps a pressure point's excursion only where the foot's other points take up less
than ``ALONE_SHARE`` of it, and records its sample so that the detector can leave out a point reading its
unloaded level (detectors/noise.py).

The scan keeps, per F/T channel, the samples whose fast part (the sample minus its ``FAST_MEDIAN_SAMPLES``
running median, as the noise detector forms it on frames) exceeds ``SCAN_SHARE`` of the channel's load scale
and ``SPIKE_SIGMAS`` of its neighbourhood's, in runs of at most ``MAX_SPIKE_SAMPLES`` samples: a few stamps
and values, not the stream. A streamed audit scans each window's own samples (``scan_window``) and keeps
those in its kept span, so that every sample is scanned once, with its neighbours.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.ndimage import median_filter

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import RobotConfig
from grf_audit.types import F64, I64, TrialLog
from grf_audit.verdict.detectors.windows import runs
from grf_audit.verdict.findings import SAMPLES_PER_FRAME, SampleExcursions
from grf_audit.verdict.residuals import FT_CHANNELS, ft_load_scale

FAST_MEDIAN_SAMPLES = 9  # the noise detector's running median (NoiseDetector.fast_median_size)
MAX_SPIKE_SAMPLES = 3  # a spike is a short excursion (NoiseDetector.max_spike_samples)
# Kept above this share of the load scale: the lowest spike level the noise detector applies is 5 x its 1 %
# noise floor, so nothing it could count is lost.
SCAN_SHARE = 0.05

# An excursion must also stand out of its own neighbourhood: SPIKE_SIGMAS robust deviations (1.4826 MAD) of
# the fast part over the LOCAL_SAMPLES around it, the noise detector's 12 typical levels on the frames. Noise
# of any level crosses a fixed level all the time, a twelve-sigma excursion never.
SPIKE_SIGMAS = 12.0
LOCAL_SAMPLES = 101
# A pressure point's excursion is its own where the foot's other points, summed, move by less than this share
# of it at the same sample, either way: a rocking foot moves its load between points (0.8-1.2 of the
# excursion, opposite), a sensor's spike does not (under 0.03 on the simulated trains).
ALONE_SHARE = 0.25

Key = tuple[str, str]  # (sensor, channel)


Excursions = dict[Key, SampleExcursions]


def merge(into: Excursions, more: Mapping[Key, SampleExcursions]) -> None:
    """Adds ``more`` (a later window's excursions) to ``into``."""
    for key, x in more.items():
        if key in into:
            y = into[key]
            value = None if y.value is None or x.value is None else np.concatenate([y.value, x.value])
            x = SampleExcursions(
                np.concatenate([y.t_ns, x.t_ns]), np.concatenate([y.fast, x.fast]), y.period_ns, value
            )
        into[key] = x


def scan_window(
    log: TrialLog,
    config: RobotConfig,
    mass_kg: float,
    lo_ns: int | None = None,
    hi_ns: int | None = None,
    frame_period_ns: float | None = None,
) -> Excursions:
    """The short excursions of every configured force reading of ``log`` stamped in ``[lo_ns, hi_ns)`` (None:
    unbounded): the F/T channels the sensor measures, and each pressure point (those its foot's other points
    do not share) of a stream sampled SAMPLES_PER_FRAME times faster than the frames (``frame_period_ns``, the
    frames' median period; None: every stream), the only ones judged on their own samples. Every channel read
    has an entry (its period, even without an excursion)."""
    weight = mass_kg * GRAVITY_M_S2
    out: Excursions = {}
    for s in config.ft_sensors:
        w = log.wrenches.get(s.topic)
        if w is not None:
            values = np.hstack([w.force_sensor, w.torque_sensor])
            channels = [
                (n, j, ft_load_scale(config, s, j, weight))
                for j, n in enumerate(FT_CHANNELS)
                if n in s.channels
            ]
            out.update(_scan_stream(s.name, w.t_ns, values, channels, lo_ns, hi_ns))
    for p in config.pressure_sensors:
        ps = log.pressures.get(p.topic)
        names = config.feet[p.foot].point_names
        if ps is None or ps.normal_force.shape[1] != len(names):
            continue  # the audit refuses a stream of another size (residuals.pressure_residuals)
        if frame_period_ns is not None and ps.t_ns.size > 1:
            steps = np.diff(ps.t_ns[: 1 + min(ps.t_ns.size - 1, 1000)])
            if not SAMPLES_PER_FRAME * float(np.median(steps)) < frame_period_ns:
                continue  # no faster than the frames: its spikes are judged on them (detectors/noise.py)
        # The audit's channels: the foot's points, by name where the stream names the same points, else in the
        # stream's order (estimate/align.py).
        same = sorted(ps.point_names) == sorted(names)
        cols = [(n, ps.point_names.index(n) if same else j, weight) for j, n in enumerate(names)]
        out.update(_scan_stream(p.name, ps.t_ns, ps.normal_force, cols, lo_ns, hi_ns, alone=True))
    return out


def _scan_stream(
    sensor: str,
    t_ns: I64,
    values: F64,
    channels: list[tuple[str, int, float]],
    lo_ns: int | None,
    hi_ns: int | None,
    alone: bool = False,
) -> Excursions:
    """``scan_window`` on one stream: (n, c) ``values`` stamped ``t_ns``; ``channels`` (name, column, load
    scale) of the channels scanned. ``alone`` (a foot's pressure points): an excursion is kept only where the
    stream's other columns, summed, take up less than ALONE_SHARE of it, and its sample is kept with it."""
    out: Excursions = {}
    if t_ns.size == 0:
        return out
    order = np.argsort(t_ns, kind="stable")
    t = t_ns[order]
    keep = np.ones(t.shape, dtype=bool)
    if lo_ns is not None:
        keep &= t >= lo_ns
    if hi_ns is not None:
        keep &= t < hi_ns
    if not keep.any():
        return out
    values = values[order]
    steps = np.diff(t)
    period = float(np.median(steps[steps > 0])) if (steps > 0).any() else 0.0
    total_fast = None
    if alone:
        # The foot's summed fast part, each point's own where the stream gave it (a missing point adds nothing).
        total_fast = np.zeros(t.size)
        for _, j, _ in channels:
            x = values[:, j]
            ok = np.isfinite(x)
            if ok.sum() >= FAST_MEDIAN_SAMPLES:
                total_fast[ok] += x[ok] - median_filter(x[ok], size=FAST_MEDIAN_SAMPLES, mode="nearest")
    for name, j, load_scale in channels:
        x = values[:, j]
        ok = np.isfinite(x)
        xs, ts, ks = x[ok], t[ok], keep[ok]
        found = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
        if xs.size >= FAST_MEDIAN_SAMPLES:
            fast = xs - median_filter(xs, size=FAST_MEDIAN_SAMPLES, mode="nearest")
            big = np.abs(fast) > SCAN_SHARE * load_scale
            big[big] = np.abs(fast[big]) > SPIKE_SIGMAS * _local_sigma(fast, np.flatnonzero(big))
            short = np.zeros(big.shape, dtype=bool)
            for i0, i1 in runs(big):
                if i1 - i0 <= MAX_SPIKE_SAMPLES:
                    short[i0:i1] = True
            short &= ks
            if total_fast is not None:
                others = total_fast[ok][short] - fast[short]
                short[short] = np.abs(others) < ALONE_SHARE * np.abs(fast[short])
            found = ts[short].astype(np.int64), fast[short], xs[short]
        out[(sensor, name)] = SampleExcursions(found[0], found[1], period, found[2] if alone else None)
    return out


def _local_sigma(fast: F64, at: I64) -> F64:
    """Robust deviation (1.4826 MAD about 0) of ``fast`` over the LOCAL_SAMPLES around each index ``at`` (its
    ends' neighbourhoods cut short)."""
    half = LOCAL_SAMPLES // 2
    near = np.clip(at[:, None] + np.arange(-half, half + 1)[None, :], 0, fast.size - 1)
    return 1.4826 * np.median(np.abs(fast[near]), axis=1)
