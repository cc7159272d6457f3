"""What the detection benchmarks share: the sensor profiles they run on, and the scoring of findings against
the faults a trial really has.

A trial simulated on a profile (``grf_audit.sim.sensors.PROFILES``: ideal, filtered, real, icub) may carry
imperfections of its own besides the injected fault. The ones that are sensor defects (today: the icub
profile's Fz-to-Fx cross-talk on both F/T sensors) are listed by the simulator in ``OUT.faults.json`` together
with the injected faults (``sim.simulate.write_trial``). A finding on such a built-in fault is an expected
finding: it is neither a hit of the injected event nor a false alarm, and it is scored on its own
(``built_in_summary``). The other imperfections (a filtered F/T reading, slow encoders, IMU vibration, a payload
the URDF lacks) are not sensor faults: any finding they cause is false.

Findings are tuples ``(sensor, channel, type, start_s, end_s, magnitude)`` (``end_s`` None: to the end), as
``detection.audit_log`` returns them. A finding matches an injected fault when it is on the fault's sensor and
channel (or on ``all`` channels of that sensor, or the fault names no channel) and their intervals overlap
(``matches``). A finding is on a profile's own fault only when it is on that very channel (``on_own``): a
finding on ``all`` channels of the sensor (a dropout) says nothing of its cross-talk, and a finding on the
faulted channel is not the hit of an event on another channel or on the whole sensor.

An event whose channel already carries a built-in fault cannot be scored apart from it (a whole-trial
finding there would count as its hit), so the benchmarks move such events to a channel of the same sensor that
carries none (``free_channel``).
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path

Found = tuple  # (sensor, channel, type, start_s, end_s, magnitude)

DEFAULT_PROFILE = "ideal"
# Where an event moves when its channel carries a built-in fault (F/T channels; pressure points have none).
FT_FALLBACK = ("fy", "fx", "tx", "ty", "tz", "fz")


def add_profile_argument(ap: argparse.ArgumentParser) -> None:
    from grf_audit.sim.sensors import PROFILES

    ap.add_argument(
        "--profile",
        action="append",
        metavar="NAME",
        help=f"sensor profile(s) of the simulated robot, repeatable or comma-separated "
        f"({', '.join(PROFILES)}; default {DEFAULT_PROFILE})",
    )


def profiles_from_args(values: Sequence[str] | None) -> list[str]:
    """The profiles named by ``--profile`` (repeated and/or comma-separated), in order, once each; ValueError
    on an unknown one."""
    from grf_audit.sim.sensors import sensor_profile

    names = [p.strip() for v in (values or [DEFAULT_PROFILE]) for p in v.split(",") if p.strip()]
    for n in names:
        sensor_profile(n)  # raises, naming the valid ones
    return list(dict.fromkeys(names))


def built_in_channels(profile: str) -> set[tuple[str, str]]:
    """(sensor, channel) of the faults a profile builds in, as ``write_trial`` lists them in OUT.faults.json
    (a test checks that the two agree)."""
    from grf_audit.sim.sensors import sensor_profile

    prof = sensor_profile(profile)
    return {
        (sensor, ch)
        for sensor in ("ft_left", "ft_right")
        for ch, k in zip(("fx", "fy"), prof.ft_crosstalk, strict=True)
        if k != 0.0
    }


def free_channel(sensor: str, channel: str, profile: str) -> str:
    """``channel``, or the first channel of ``sensor`` (``FT_FALLBACK``) that carries no built-in fault of
    the profile."""
    taken = built_in_channels(profile)
    if (sensor, channel) not in taken or channel == "*":
        return channel
    return next(c for c in FT_FALLBACK if (sensor, c) not in taken)


def built_in_faults(faults_json: Path, injected: Iterable[str]) -> list[str]:
    """The specs in a trial's OUT.faults.json that were not injected: the profile's own faults."""
    from grf_audit.sim.faults import faults_from_json, parse_fault

    listed = faults_from_json(json.loads(Path(faults_json).read_text()))
    inj = [parse_fault(s) for s in injected]
    return [f.spec() for f in listed if f not in inj]


def overlaps(a0: float, a1: float | None, b0: float, b1: float | None) -> bool:
    a1_ = math.inf if a1 is None else a1
    b1_ = math.inf if b1 is None else b1
    return a0 <= b1_ and b0 <= a1_


def matches(x: Found, spec: str) -> bool:
    """Whether finding ``x`` is on the fault ``spec``'s sensor and channel and overlaps its interval."""
    from grf_audit.sim.faults import parse_fault

    f = parse_fault(spec)
    channel_ok = f.channel in ("*", None) or x[1] in (f.channel, "all")
    return x[0] == f.sensor and channel_ok and overlaps(x[3], x[4], f.start_s, f.end_s)


def on_own(x: Found, spec: str) -> bool:
    """Whether finding ``x`` is on the profile's own fault ``spec``: its very sensor and channel, overlapping."""
    from grf_audit.sim.faults import parse_fault

    f = parse_fault(spec)
    return x[0] == f.sensor and x[1] == f.channel and overlaps(x[3], x[4], f.start_s, f.end_s)


def split_expected(found: Sequence[Found], expected: Sequence[str]) -> tuple[list[Found], list[Found]]:
    """(findings on none of the profile's own faults, findings on one: ``on_own``)."""
    rest = [x for x in found if not any(on_own(x, e) for e in expected)]
    return rest, [x for x in found if x not in rest]


def found_as(hits: Sequence[Found]) -> str:
    """How an event was found: the type of its earliest finding ("missed" without one)."""
    return min(hits, key=lambda h: h[3])[2] if hits else "missed"


def built_in_summary(results: Sequence[dict], key: str = "found") -> dict:
    """How the trials' built-in faults (``r["expected"]``) were found by findings ``r[key]``: faults, found,
    of the right type, and the types they were found as."""
    from grf_audit.sim.faults import parse_fault

    n = hit = typed = 0
    how: Counter[str] = Counter()
    for r in results:
        for spec in r.get("expected", []):
            hits = [x for x in r[key] if on_own(x, spec)]
            n += 1
            hit += bool(hits)
            typed += any(h[2] == parse_fault(spec).type for h in hits)
            how[found_as(hits)] += 1
    return {"faults": n, "found": hit, "typed": typed, "found_as": how}


def fmt_counter(c: Counter[str]) -> str:
    return ", ".join(f"{k} {v}" for k, v in c.most_common()) or "-"
