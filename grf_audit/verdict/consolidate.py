"""The detectors on every channel (``channel_findings``, ``detect_all``), and one finding for what is one fault
seen several times: by several detectors on a channel, on several channels, or in pieces."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from grf_audit.verdict.detectors import Detector, default_detectors
from grf_audit.verdict.detectors.delay import DelayDetector
from grf_audit.verdict.detectors.saturation import SaturationDetector
from grf_audit.verdict.detectors.windows import grouped_median, windows
from grf_audit.verdict.findings import (
    CAUSES,
    LEAKING_CAUSES,
    OFFSET_TYPES,
    DetectionContext,
    Finding,
    FindingType,
    overlaps_any,
    until_s,
)
from grf_audit.verdict.floors import FLOORS, channel_floors
from grf_audit.verdict.residuals import ChannelResidual

MERGE_GAP_S = 2.0  # two pieces of one offset or delay this close, alike in size, are one finding
# A pressure point's offset finding is another point's leak when its stance residual is at most this share of
# that point's (a single-point fault leaks a third of itself on four corners; the other point's own estimate
# error follows the same load and adds to the fitted share, up to a half in simulation).
LEAK_MAX_SHARE = 0.75
# Stance frames the leak test fits its share on: one coefficient, so a score of frames (0.2 s of single support
# beside 100 Hz encoders, where a leak that grows late in a trial may overlap its source's finding for a
# second or two of mostly double support); fewer, and the larger evidence decides.
LEAK_MIN_STANCE_FRAMES = 20
# A lag inside an offset finding of its channel more than this many times as long is the offset's symptom.
LAG_IN_OFFSET_SHARE = 2.0
# A lag this long (75 ms: the delay detector's gross search, DelayDetector._gross_lags) leaves errors of the
# load's own size at every contact change, which read as a clip, spikes, noise or an offset: those are its
# symptoms (a 0.2 s Fz lag from the start had read as a clip at 539 N and spikes), and it is no symptom of
# theirs (the gross search judges no frames where the reading does not vary: a stuck stretch is its own).
GROSS_LAG_S = DelayDetector.gross_min_share * DelayDetector.max_s
_GROSS_SYMPTOMS = OFFSET_TYPES | {FindingType.SATURATION, FindingType.SPIKES, FindingType.NOISE}
# A leaked lag is a blend of the late point's and the other point's own zero lag: this much shorter at least.
DELAY_LEAK_RATIO = 1.25

_DETECTORS = default_detectors()
_MERGED_TYPES = OFFSET_TYPES | {FindingType.DELAY}
_LEAK_RIVALS = OFFSET_TYPES | LEAKING_CAUSES


class Channels(Protocol):
    """Channel residuals read by position, each when asked (a list, or a streaming audit's stored channels)."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int, /) -> ChannelResidual: ...


ResidualOf = Callable[[str, str], ChannelResidual | None]  # (sensor, channel) -> its residual, read again


@dataclass(frozen=True)
class ChannelFindings:
    """What the detectors found on one channel (before the verdict-level clean-ups of ``detect_all``)."""

    sensor: str
    channel: str
    kind: str
    findings: list[Finding]
    leak_candidate: bool  # a pressure channel with an offset finding: its residual joins the leak test


def channel_findings(
    ch: ChannelResidual, ctx: DetectionContext, detectors: Sequence[Detector] = _DETECTORS
) -> ChannelFindings:
    """Every detector on one channel. Channels are independent here, so they may be run anywhere, in any
    order (``detect_all``'s ``found``)."""
    clip = next((d for d in detectors if isinstance(d, SaturationDetector)), SaturationDetector())
    found0 = _stuck_or_clipped([f for d in detectors for f in d.detect(ch, ctx)], ch, ctx, clip)
    gross = [f for f in found0 if f.type == FindingType.DELAY and f.magnitude >= GROSS_LAG_S]
    found0 = [f for f in found0 if f.type not in _GROSS_SYMPTOMS or not overlaps_any(f, gross)]
    # A lag found inside an offset of the channel more than LAG_IN_OFFSET_SHARE times as long is that offset's
    # symptom: on a low-passed reading a drift's ramp fits a shift over a segment or two (a 22 N/s Fx drift of
    # 6 s, `real`: a 25 ms lag over 1.8 s of it), where a lag's own offset symptoms lie within the lag.
    offsets = [f for f in found0 if f.type in OFFSET_TYPES]
    span = ctx.to_s(ctx.end_ns)
    symptoms = [
        d
        for d in found0
        if d.type == FindingType.DELAY
        and d.magnitude < GROSS_LAG_S
        and any(
            overlaps_any(d, [f]) and _duration_s(f, span) > LAG_IN_OFFSET_SHARE * _duration_s(d, span)
            for f in offsets
        )
    ]
    found0 = [f for f in found0 if not any(f is d for d in symptoms)]
    # A stuck or saturated channel also disagrees with the estimate: report the cause, not the symptom.
    causes = [f for f in found0 if f.type in CAUSES]
    found = [f for f in found0 if f.type not in OFFSET_TYPES or not overlaps_any(f, causes)]
    # So is a lag over a stuck, clipped or missing stretch: a flat top fits a shifted gait signal (a low-passed
    # Mx clipped at 10 N·m, `filtered`: a 23 ms "lag" from half a second into the clip).
    held = [f for f in causes if f.type != FindingType.DELAY]
    found = [
        f
        for f in found
        if f.type != FindingType.DELAY or f.magnitude >= GROSS_LAG_S or not overlaps_any(f, held)
    ]
    # For the leak test between the array's points (_keep_dominant): channels with an offset finding.
    leak = ch.kind == "pressure" and any(f.type in _LEAK_RIVALS for f in found0)
    return ChannelFindings(ch.sensor, ch.channel, ch.kind, found, leak)


def _duration_s(f: Finding, end_s: float) -> float:
    """A finding's duration, s, up to ``end_s`` (the log's end) where it lasts to the end."""
    return (end_s if f.end_s is None else f.end_s) - f.start_s


def detect_all(channels: Channels, ctx: DetectionContext) -> list[Finding]:
    """Every detector on every channel, then the verdict-level clean-ups (see ``_consolidate``). Channels are
    read once each, in order (a streaming audit reads each from disk when it is reached), and again, two at a
    time, where the leak test needs their residuals; nothing of a channel is held past its turn."""
    findings: list[Finding] = []
    kinds: dict[str, str] = {}
    n_channels: Counter[str] = Counter()
    readable: dict[tuple[str, str], int] = {}  # the leak candidates' positions
    for i in range(len(channels)):
        res = channel_findings(channels[i], ctx)
        kinds[res.sensor] = res.kind
        n_channels[res.sensor] += 1
        findings.extend(res.findings)
        if res.leak_candidate:
            readable[(res.sensor, res.channel)] = i

    def residual_of(sensor: str, channel: str) -> ChannelResidual | None:
        i = readable.get((sensor, channel))
        return None if i is None else channels[i]

    return _consolidate(findings, kinds, n_channels, residual_of, ctx)


def _stuck_or_clipped(
    found: list[Finding], ch: ChannelResidual, ctx: DetectionContext, clip: SaturationDetector
) -> list[Finding]:
    """One explanation where a stuck finding and a saturation finding of the channel share their value, and
    one finding for a clip seen at both ends of the channel's range.

    A reading stuck at v makes v its most repeated value, and the estimate soon goes beyond it: the
    saturation detector's evidence. A clip held through a long, steady load (standing on the foot) reads
    one value for seconds: the stuck detector's. Which it is shows outside the stuck runs: a clip also piles
    up at v there (each time the load passes it), a stuck reading does not. So the saturation finding is kept,
    and the stuck ones at its value dropped, when the readings at v outside those stuck runs alone are a
    pile-up (``clip``'s count); else the saturation finding is dropped. A reading stuck at exactly -v beside
    a clip at v is the clip's other end (a range symmetric about zero), not a stuck sensor."""
    clips = [f for f in found if f.type == FindingType.SATURATION]
    if not clips:
        return found
    drop: set[int] = set()
    for c in clips:
        if c.magnitude != 0:
            drop.update(id(f) for f in found if f.type == FindingType.STUCK and f.magnitude == -c.magnitude)
        stucks = [f for f in found if f.type == FindingType.STUCK and f.magnitude == c.magnitude]
        if not stucks:
            continue
        at = np.flatnonzero(ch.measured == c.magnitude)
        t_s = np.round((ch.t_ns[at] - ctx.start_ns) * 1e-9, 3)  # as findings place their ends (ctx.to_s)
        inside = np.zeros(at.size, dtype=bool)
        for k in stucks:
            inside |= (t_s >= k.start_s) & (t_s <= until_s(k))
        pile_up = clip.pile_up(int(np.isfinite(ch.measured).sum()))
        explained = stucks if (~inside).sum() >= pile_up else [c]
        drop.update(id(f) for f in explained)
    kept = [f for f in found if id(f) not in drop]
    return _one_clip(kept)


def _one_clip(found: list[Finding]) -> list[Finding]:
    """A channel clipped at both ends of its range (one per sign, from ``SaturationDetector``) is one fault:
    one finding over both intervals, its magnitude the larger level."""
    clips = [f for f in found if f.type == FindingType.SATURATION]
    if len(clips) < 2:
        return found
    lo, hi = sorted(clips, key=lambda f: f.magnitude)  # one per sign
    end = None if lo.end_s is None or hi.end_s is None else max(lo.end_s, hi.end_s)
    both = replace(
        hi if abs(hi.magnitude) >= abs(lo.magnitude) else lo,
        start_s=min(lo.start_s, hi.start_s),
        end_s=end,
        magnitude=max(abs(lo.magnitude), abs(hi.magnitude)),
        text=f"{hi.sensor}.{hi.channel} clips at {lo.magnitude:.4g} and {hi.magnitude:+.4g} {hi.unit}",
    )
    first = found.index(clips[0])
    rest = [f for f in found if f.type != FindingType.SATURATION]
    return rest[:first] + [both] + rest[first:]


def _consolidate(
    findings: list[Finding],
    kinds: dict[str, str],
    n_channels: Mapping[str, int],
    residual_of: ResidualOf,
    ctx: DetectionContext,
) -> list[Finding]:
    """Merge what is one fault seen several times.

    - A dropout on every channel of a sensor at once (its messages are missing) is one finding on ``all``.
    - One fault split in two by a stretch without evidence (windows with nothing observable, or stance windows
      under the looser stance floor; a segment whose lag is not significant) is one finding when the pieces
      agree in type, sign and size (offsets, delays).
    - Offset findings of one channel that overlap in time are one offset: the longest is kept.
    - Pressure arrays: a single-point fault leaks a share of its size (a third, four corners) into the other
      points' observable estimates: an offset finding whose stance residual is mostly a fraction of an
      overlapping finding's residual is that finding's leak (``_is_leak``); for the other types, keep per
      overlapping group of one type the channel with the largest magnitude when the others are at most half
      of it, and drop a delay inside another point's clearly longer one (``_is_delay_leak``).
    """
    out: list[Finding] = []
    by_sensor: dict[str, list[Finding]] = {}
    for f in findings:
        by_sensor.setdefault(f.sensor, []).append(f)
    for sensor, fs in by_sensor.items():
        drops: dict[tuple[float, float | None], list[Finding]] = {}
        for f in fs:
            if f.type == FindingType.DROPOUT:
                drops.setdefault((f.start_s, f.end_s), []).append(f)
        merged = [f for f in fs if f.type != FindingType.DROPOUT]
        for same in drops.values():
            if len({f.channel for f in same}) == n_channels[sensor] > 1:
                text = f"{sensor}: no valid reading for {same[0].magnitude:.2f} s"
                merged.append(replace(same[0], channel="all", text=text))
            else:
                merged.extend(same)
        merged = _one_offset_at_a_time(_merge_split(merged))
        if kinds.get(sensor) == "pressure":
            merged = _keep_dominant(merged, residual_of, ctx)
        out.extend(merged)
    out.sort(key=lambda f: (f.sensor, f.start_s, f.channel, f.type))
    return out


def _one_offset_at_a_time(fs: list[Finding]) -> list[Finding]:
    """Of the offset findings (bias, drift, gain) of one channel that overlap in time, the longest: one channel
    reads one offset at a time, and a fault's onset inside a window can leave a short piece of it that fits
    another model (a gain on a rising load looks like a steep drift over half a second)."""
    drop: set[int] = set()
    offsets = [f for f in fs if f.type in OFFSET_TYPES]
    for f in offsets:
        for g in offsets:
            longer = until_s(g) - g.start_s > until_s(f) - f.start_s
            if g is not f and g.channel == f.channel and overlaps_any(f, [g]) and longer:
                drop.add(id(f))
    return [f for f in fs if id(f) not in drop]


def _merge_split(fs: list[Finding]) -> list[Finding]:
    fs = sorted(fs, key=lambda f: (f.channel, f.type, f.start_s))
    out: list[Finding] = []
    for f in fs:
        prev = out[-1] if out else None
        if (
            prev is not None
            and prev.type in _MERGED_TYPES
            and (prev.channel, prev.type) == (f.channel, f.type)
            and prev.end_s is not None
            and f.start_s - prev.end_s <= MERGE_GAP_S
            and prev.magnitude * f.magnitude > 0
            and max(abs(prev.magnitude), abs(f.magnitude)) <= 1.5 * min(abs(prev.magnitude), abs(f.magnitude))
        ):
            out[-1] = replace(
                prev,
                end_s=None if f.end_s is None else max(prev.end_s, f.end_s),
                magnitude=0.5 * (prev.magnitude + f.magnitude),
                confidence=max(prev.confidence, f.confidence),
            )
        else:
            out.append(f)
    return out


def _keep_dominant(fs: list[Finding], residual_of: ResidualOf, ctx: DetectionContext) -> list[Finding]:
    """Drop the leaks of a single-point pressure fault onto the other points (see ``_consolidate``)."""
    keep = []
    for f in fs:
        if f.type in OFFSET_TYPES:
            rivals = [
                g
                for g in fs
                if g is not f and g.channel != f.channel and g.type in _LEAK_RIVALS and overlaps_any(g, [f])
            ]
            if any(_is_leak(f, g, residual_of, ctx) for g in rivals):
                continue
        else:
            rivals = [g for g in fs if g is not f and g.type == f.type and overlaps_any(g, [f])]
            if any(abs(g.magnitude) > 2.0 * abs(f.magnitude) for g in rivals):
                continue
            if f.type == FindingType.DELAY and any(_is_delay_leak(f, g) for g in rivals):
                continue
        keep.append(f)
    return keep


def _is_delay_leak(f: Finding, g: Finding) -> bool:
    """Whether delay finding ``f`` is the leak of another point's delay ``g``: a late point's reading mixes into
    the other points' observable estimates in stance, where their lag search finds a shorter lag, only within
    the late point's own interval (a whole array that lags shows one lag on every point, and is kept)."""
    inside = g.start_s <= f.start_s and until_s(g) >= until_s(f)
    return inside and abs(g.magnitude) >= DELAY_LEAK_RATIO * abs(f.magnitude)


def _is_leak(f: Finding, g: Finding, residual_of: ResidualOf, ctx: DetectionContext) -> bool:
    """Whether offset finding ``f`` is the leak of ``g`` (an offset, or a stuck, clipped or late point) onto
    another point of the same array.

    A fault on one point shows on another point's observable residual in stance as a fixed multiple of its
    own (the projection's off-diagonal share), and not at all in swing, where each point is compared directly.
    So, over their common interval: in stance ``f``'s residual is a least-squares multiple c of ``g``'s with
    |c| <= LEAK_MAX_SHARE, and what remains of it once that multiple is removed is within the stance trust
    floor in every window (nothing of its own would have been flagged); and in swing ``f`` shows nothing (its
    median within half the swing floor; a real fault on that point, a bias, would show there). Without the
    residuals, the larger evidence wins (twice as large).
    """
    a = residual_of(f.sensor, f.channel)
    b = residual_of(g.sensor, g.channel)
    if a is None or b is None:
        return g.evidence > 2.0 * f.evidence
    lo = max(f.start_s, g.start_s)
    hi = min(until_s(f), until_s(g))
    t = (a.t_ns - ctx.start_ns) * 1e-9
    during = (t >= lo) & (t <= hi) & np.isfinite(a.residual) & np.isfinite(b.residual)
    sel = during & a.stance
    if sel.sum() < LEAK_MIN_STANCE_FRAMES:
        return g.evidence > 2.0 * f.evidence
    x, y = b.residual[sel], a.residual[sel]
    if x @ x <= 0:
        return False
    c = float(x @ y / (x @ x))
    if abs(c) > LEAK_MAX_SHARE:
        return False
    swing_floor, stance_floor = channel_floors(a, FLOORS, ctx.model)
    win = windows(a.t_ns)[sel]
    rest = grouped_median(y - c * x, win - win[0], int(win[-1] - win[0]) + 1, 10)
    if (np.abs(np.nan_to_num(rest)) >= stance_floor).any():
        return False
    swing = during & a.swing
    return swing.sum() < 10 or abs(float(np.median(a.residual[swing]))) < 0.5 * swing_floor
