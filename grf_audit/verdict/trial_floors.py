"""Trust floors from the trial (issue 14): the floors of floors.py were set on simulated trials; a real trial's
estimate is less accurate, and judging it by them turns the estimate's own error into sensor findings.

Per channel and phase (swing, single-support stance), the trial's accuracy is the robust spread of the
residual's window medians (the statistic the offset detector judges) over the windows outside the channel's
findings of a first pass with the default floors. The estimate's error is the robot's, not a sensor's, so it
shows alike on every sensor of that kind and channel: the smallest spread among them is the estimate's (a
faulty sensor only adds to its own). The floor becomes FLOOR_SPREADS of that spread where this is wider than
today's, never narrower (floors.trial_floor_scale). Where the expected wrenches were rescaled to the mass the
sensors agree on (matched.py), that mass is known only to the size of the correction: the force channels'
stance floor widens by it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from grf_audit.verdict.detectors.windows import grouped_median, windows
from grf_audit.verdict.findings import Finding
from grf_audit.verdict.floors import FLOORS, TrustFloors, trial_floor_scale, window_spread
from grf_audit.verdict.residuals import ChannelResidual

Key = tuple[str, str]  # (sensor, channel)
FORCE_CHANNELS = ("fz",)  # the channels that carry the body's weight in stance (pressure points: all)


def channel_spreads(
    ch: ChannelResidual, findings: Sequence[Finding], start_ns: int
) -> tuple[float | None, float | None]:
    """(swing, stance) robust spread of ``ch``'s window medians outside its findings (None: too few)."""
    win = windows(ch.t_ns)
    n_win = int(win[-1]) + 1 if win.size else 0
    ok = np.isfinite(ch.residual)
    for f in findings:
        if f.sensor == ch.sensor and f.channel in (ch.channel, "all"):
            a = start_ns + int(round(f.start_s * 1e9))
            b = ch.t_ns[-1] if f.end_s is None else start_ns + int(round(f.end_s * 1e9))
            ok &= (ch.t_ns < a) | (ch.t_ns > b)
    out = []
    for cond in (ch.swing, ch.stance):
        idx = np.flatnonzero(cond & ok)
        out.append(window_spread(grouped_median(ch.residual[idx], win[idx], n_win, 10)) if idx.size else None)
    return out[0], out[1]


def stance_load_share(ch: ChannelResidual) -> float:
    """The share of its load scale (the body weight for forces) that ``ch`` carries in single-support stance,
    the share of a model-mass error it can show there.

    An ankle's Fz carries the whole body in single support: 1. A pressure point carries its part of the sole's
    load (its expected value is not rescaled to the fitted mass, matched.py): a mass error of d of the body
    weight shows on it as d times its own load, not d times the body weight. Its load here is the 95th
    percentile of its expected value in stance (its heaviest moments, not one impact)."""
    if ch.kind != "pressure":
        return 1.0
    e = np.abs(ch.expected[ch.stance])
    e = e[np.isfinite(e)]
    if e.size == 0 or not ch.load_scale > 0:
        return 1.0
    return float(min(1.0, np.percentile(e, 95) / ch.load_scale))


def floor_scales(
    channels: Sequence[ChannelResidual],
    findings: Sequence[Finding],
    start_ns: int,
    model: str,
    mass_correction: float = 0.0,
    floors: TrustFloors = FLOORS,
) -> dict[Key, tuple[float, float]]:
    """Per channel, the (swing, stance) factors on its trust floors (module docstring). ``mass_correction``:
    |scale - 1| of the model-mass rescale (0: none)."""
    spreads: dict[Key, tuple[float | None, float | None]] = {}
    group: dict[Key, tuple[str, str]] = {}  # channel -> (kind, channel name): the channels compared
    base: dict[Key, tuple[float, float]] = {}
    load_share: dict[Key, float] = {}
    for ch in channels:
        key = (ch.sensor, ch.channel)
        spreads[key] = channel_spreads(ch, findings, start_ns)
        load_share[key] = stance_load_share(ch)
        group[key] = (ch.kind, ch.channel)
        sw, st = floors.of(ch.kind, model)
        base[key] = (sw * ch.load_scale, st * ch.load_scale)
    best: dict[tuple[tuple[str, str], int], float] = {}
    for key, sp in spreads.items():
        for phase in (0, 1):
            if sp[phase] is not None:
                g = (group[key], phase)
                best[g] = min(best.get(g, np.inf), float(sp[phase]))  # type: ignore[arg-type]
    out: dict[Key, tuple[float, float]] = {}
    for key, (kind, name) in group.items():
        scale = [trial_floor_scale(best.get(((kind, name), p)), base[key][p]) for p in (0, 1)]
        if mass_correction > 0 and (name in FORCE_CHANNELS or kind == "pressure"):
            stance_frac = floors.of(kind, model)[1]
            widening = mass_correction * load_share[key]
            scale[1] = max(scale[1], (stance_frac + widening) / stance_frac)
        out[key] = (round(scale[0], 4), round(scale[1], 4))
    return out
