"""Sensor faults injected into simulated streams: the ground truth an audit is scored against.

Syntax of one ``--fault SPEC``::

    SENSOR[.CHANNEL]:TYPE[:MAGNITUDE][@START[-END]]

- SENSOR: ``ft_left``, ``ft_right`` (channels ``fx fy fz`` in N, ``tx ty tz`` in N·m, sensor frame) or
  ``pressure_left``, ``pressure_right`` (channels ``p1 p2 p3 p4``, N). CHANNEL ``*`` or no channel means every
  channel of the sensor.
- TYPE and MAGNITUDE (in the channel's unit unless said otherwise):

  ============  ==========================================================================================
  bias M        adds M
  drift M       adds M·(t − START): M is a rate, unit per second
  gain M        multiplies by M (a factor, e.g. 0.7)
  stuck         holds the value of the first sample at or after START (no magnitude)
  dropout       the sensor's messages are missing (whole messages: no channel, no magnitude)
  noise M       adds white Gaussian noise of standard deviation M (> 0)
  saturation M  clips at ±M (> 0)
  spikes M      adds single-sample spikes of amplitude M, random sign, ``SPIKE_RATE_HZ`` per second on
                average (at least one), at seeded random samples
  delay M       the channel lags by M seconds (> 0): each sample shows the value logged M s earlier
                (zero-order hold; the first value before the stream begins); stamps are unchanged
  crosstalk M   adds M × the sensor's fz (F/T channels other than fz; M a share, non-zero): a
                miscalibrated F/T matrix, e.g. ``ft_left.fx:crosstalk:0.1``
  ============  ==========================================================================================

- START, END: seconds from the first message of the log; the fault acts on samples with
  START ≤ t < END. Without ``@`` the fault lasts the whole trial; without END it lasts until the end.

Examples: ``ft_right.fz:bias:+80@3.0-8.0``, ``pressure_left.p2:stuck@4``, ``ft_left:dropout@5-5.5``,
``ft_left.tx:spikes:30``, ``ft_right.fx:drift:2.5@2``.

Faults apply in the order given. ``faults_to_json`` gives the list written to ``OUT.faults.json``
(schema ``schemas/faults.schema.json``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from grf_audit.sim.sensors import SensorStreams
from grf_audit.types import F64, I64, PressureStream, WrenchStream

FT_CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
PRESSURE_CHANNELS = ("p1", "p2", "p3", "p4")
SENSOR_CHANNELS: dict[str, tuple[str, ...]] = {
    "ft_left": FT_CHANNELS,
    "ft_right": FT_CHANNELS,
    "pressure_left": PRESSURE_CHANNELS,
    "pressure_right": PRESSURE_CHANNELS,
}
ALL_CHANNELS = "*"
# Types that take no magnitude, and the constraint on the magnitude of the others.
NO_MAGNITUDE = ("stuck", "dropout")
FAULT_TYPES = (
    "bias",
    "drift",
    "gain",
    "stuck",
    "dropout",
    "noise",
    "saturation",
    "spikes",
    "delay",
    "crosstalk",
)
CROSSTALK_SOURCE = "fz"  # the channel whose load a cross-talk fault leaks into another
POSITIVE_MAGNITUDE = ("noise", "saturation", "delay")
SPIKE_RATE_HZ = 5.0

_SPEC = re.compile(
    r"^(?P<sensor>[a-z_]+)(?:\.(?P<channel>[a-z0-9*]+))?:(?P<type>[a-z]+)(?::(?P<mag>[^@]+))?"
    r"(?:@(?P<start>[^-]+)(?:-(?P<end>.+))?)?$"
)


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault (times in s from the first message; ``end_s`` None = until the end)."""

    sensor: str
    channel: str  # a channel name, or "*" for all channels of the sensor
    type: str
    magnitude: float | None
    start_s: float = 0.0
    end_s: float | None = None

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def channels(self) -> tuple[str, ...]:
        all_ = SENSOR_CHANNELS[self.sensor]
        return all_ if self.channel == ALL_CHANNELS else (self.channel,)

    def spec(self) -> str:
        """The canonical ``--fault`` text of this fault (parses back to an equal FaultSpec)."""
        out = self.sensor + ("" if self.channel == ALL_CHANNELS else f".{self.channel}") + f":{self.type}"
        if self.magnitude is not None:
            out += f":{self.magnitude:+g}"
        out += f"@{self.start_s:g}"
        if self.end_s is not None:
            out += f"-{self.end_s:g}"
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "sensor": self.sensor,
            "channel": self.channel,
            "type": self.type,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "magnitude": self.magnitude,
        }


def parse_fault(text: str) -> FaultSpec:
    """Parse one ``--fault`` SPEC; raises ValueError naming the problem and the valid choices."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise ValueError(
            f"fault {text!r}: expected SENSOR[.CHANNEL]:TYPE[:MAGNITUDE][@START[-END]], "
            "e.g. ft_right.fz:bias:+80@3.0-8.0"
        )
    sensor = m["sensor"]
    if sensor not in SENSOR_CHANNELS:
        raise ValueError(
            f"fault {text!r}: unknown sensor {sensor!r}; sensors are {', '.join(SENSOR_CHANNELS)}"
        )
    kind = m["type"]
    if kind not in FAULT_TYPES:
        raise ValueError(f"fault {text!r}: unknown type {kind!r}; types are {', '.join(FAULT_TYPES)}")
    magnitude = None if m["mag"] is None else _number(text, "magnitude", m["mag"])
    start = 0.0 if m["start"] is None else _number(text, "start", m["start"])
    end = None if m["end"] is None else _number(text, "end", m["end"])
    try:
        return FaultSpec(sensor, m["channel"] or ALL_CHANNELS, kind, magnitude, start, end)
    except ValueError as err:
        raise ValueError(f"fault {text!r}: {err}") from None


def parse_faults(texts: list[str] | tuple[str, ...]) -> tuple[FaultSpec, ...]:
    return tuple(parse_fault(t) for t in texts)


def faults_to_json(faults: list[FaultSpec] | tuple[FaultSpec, ...]) -> list[dict[str, Any]]:
    """The list written to OUT.faults.json: one object per fault (``[]`` for a healthy trial)."""
    return [f.to_json() for f in faults]


def faults_from_json(doc: list[dict[str, Any]]) -> tuple[FaultSpec, ...]:
    return tuple(
        FaultSpec(d["sensor"], d["channel"], d["type"], d["magnitude"], float(d["start_s"]), d["end_s"])
        for d in doc
    )


def inject_faults(
    streams: SensorStreams, faults: list[FaultSpec] | tuple[FaultSpec, ...], rng: np.random.Generator
) -> SensorStreams:
    """The streams with the faults applied, in order (times from ``streams.start_ns``)."""
    t0 = streams.start_ns
    ft = dict(streams.ft)
    pressure = dict(streams.pressure)
    for fault in faults:
        if fault.sensor in ft:
            ft[fault.sensor] = _inject_wrench(ft[fault.sensor], fault, t0, rng)
        else:
            pressure[fault.sensor] = _inject_pressure(pressure[fault.sensor], fault, t0, rng)
    return replace(streams, ft=ft, pressure=pressure)


def _inject_wrench(s: WrenchStream, fault: FaultSpec, t0: int, rng: np.random.Generator) -> WrenchStream:
    values = np.hstack([s.force_sensor, s.torque_sensor])
    cols = [FT_CHANNELS.index(c) for c in fault.channels]
    t_ns, values = _apply(s.t_ns, values, cols, fault, t0, rng)
    return replace(s, t_ns=t_ns, force_sensor=values[:, :3].copy(), torque_sensor=values[:, 3:].copy())


def _inject_pressure(
    s: PressureStream, fault: FaultSpec, t0: int, rng: np.random.Generator
) -> PressureStream:
    cols = [PRESSURE_CHANNELS.index(c) for c in fault.channels]
    t_ns, values = _apply(s.t_ns, s.normal_force, cols, fault, t0, rng)
    return replace(s, t_ns=t_ns, normal_force=values)


def _apply(
    t_ns: I64, values: F64, cols: list[int], fault: FaultSpec, t0: int, rng: np.random.Generator
) -> tuple[I64, F64]:
    """Apply one fault to the columns ``cols`` of ``values`` (n, c) sampled at ``t_ns``."""
    t_s = (t_ns - t0) * 1e-9  # relative seconds: exact enough in float64 for any trial length
    end = math.inf if fault.end_s is None else fault.end_s
    active = (t_s >= fault.start_s) & (t_s < end)
    if fault.type == "dropout":
        return t_ns[~active].copy(), values[~active].copy()
    out = values.copy()
    idx = np.flatnonzero(active)
    if idx.size == 0:
        return t_ns, out
    cols_a = np.asarray(cols, dtype=np.int64)
    sub = np.ix_(idx, cols_a)
    m = 0.0 if fault.magnitude is None else fault.magnitude  # stuck takes none; the others always have one
    kind = fault.type
    if kind == "bias":
        out[sub] += m
    elif kind == "drift":
        out[sub] += (m * (t_s[idx] - fault.start_s))[:, None]
    elif kind == "gain":
        out[sub] *= m
    elif kind == "stuck":
        out[sub] = values[idx[0], cols]
    elif kind == "noise":
        out[sub] += rng.normal(0.0, m, (idx.size, len(cols)))
    elif kind == "saturation":
        out[sub] = np.clip(values[sub], -m, m)
    elif kind == "spikes":
        duration = float(min(end, t_s[-1]) - fault.start_s)
        count = min(idx.size, max(1, round(SPIKE_RATE_HZ * duration)))
        at = np.sort(rng.choice(idx, size=count, replace=False))
        sign = rng.choice(np.array([-1.0, 1.0]), size=(count, len(cols)))
        out[np.ix_(at, cols_a)] += sign * m
    elif kind == "crosstalk":
        out[sub] += m * values[idx, FT_CHANNELS.index(CROSSTALK_SOURCE)][:, None]
    elif kind == "delay":
        # Zero-order hold: the last sample logged at or before t - delay (the first one before the stream).
        delayed_ns = t_ns[idx] - int(round(m * 1e9))
        src = np.clip(np.searchsorted(t_ns, delayed_ns, side="right") - 1, 0, None)
        out[sub] = values[np.ix_(src, cols_a)]
    else:  # pragma: no cover - _validate rejects unknown types
        raise AssertionError(kind)
    return t_ns, out


def _number(text: str, what: str, raw: str) -> float:
    try:
        v = float(raw)
    except ValueError:
        raise ValueError(f"fault {text!r}: {what} {raw!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"fault {text!r}: {what} {raw!r} is not finite")
    return v


def _validate(f: FaultSpec) -> None:
    if f.sensor not in SENSOR_CHANNELS:
        raise ValueError(f"unknown sensor {f.sensor!r}; sensors are {', '.join(SENSOR_CHANNELS)}")
    valid = SENSOR_CHANNELS[f.sensor]
    if f.channel != ALL_CHANNELS and f.channel not in valid:
        raise ValueError(
            f"sensor {f.sensor} has no channel {f.channel!r}; channels are {', '.join(valid)} or *"
        )
    if f.type not in FAULT_TYPES:
        raise ValueError(f"unknown type {f.type!r}; types are {', '.join(FAULT_TYPES)}")
    if f.type == "dropout" and f.channel != ALL_CHANNELS:
        raise ValueError(f"dropout removes whole messages: write {f.sensor}:dropout, without a channel")
    if f.type in NO_MAGNITUDE:
        if f.magnitude is not None:
            raise ValueError(f"{f.type} takes no magnitude")
    elif f.magnitude is None:
        raise ValueError(f"{f.type} needs a magnitude, e.g. {f.sensor}.{valid[2]}:{f.type}:10")
    elif not math.isfinite(f.magnitude):
        raise ValueError(f"magnitude {f.magnitude} is not finite")
    elif f.type in POSITIVE_MAGNITUDE and f.magnitude <= 0:
        raise ValueError(f"{f.type} needs a positive magnitude, got {f.magnitude:g}")
    elif f.type == "spikes" and f.magnitude == 0:
        raise ValueError("spikes need a non-zero amplitude")
    elif f.type == "crosstalk" and f.magnitude == 0:
        raise ValueError("crosstalk needs a non-zero share of fz")
    if f.type == "crosstalk" and (valid != FT_CHANNELS or f.channel in (CROSSTALK_SOURCE, ALL_CHANNELS)):
        raise ValueError(
            f"crosstalk adds a share of an F/T sensor's fz to one of its other channels, e.g. "
            f"ft_left.fx:crosstalk:0.1 (got {f.sensor}.{f.channel})"
        )
    if not math.isfinite(f.start_s) or f.start_s < 0:
        raise ValueError(f"start {f.start_s:g} s must be >= 0 (seconds from the first message)")
    if f.end_s is not None and not (math.isfinite(f.end_s) and f.end_s > f.start_s):
        raise ValueError(f"end {f.end_s:g} s must be after start {f.start_s:g} s")
