"""What the verdict stage says about a sensor: findings, their types and intervals, and a sensor's status."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import NamedTuple

from grf_audit.types import F64, I64


class FindingType(StrEnum):
    """A finding's type; a ``str`` (report.json writes the value)."""

    BIAS = "bias"
    DRIFT = "drift"
    GAIN = "gain"
    STUCK = "stuck"
    DROPOUT = "dropout"
    NOISE = "noise"
    SPIKES = "spikes"
    SATURATION = "saturation"
    DELAY = "delay"
    CROSSTALK = "crosstalk"  # a shear channel reads a share of the sensor's fz (crosstalk.py)


# Found from several channels of a sensor together (crosstalk.py), not by one channel's registered detector.
SENSOR_TYPES = frozenset({FindingType.CROSSTALK})
# A persistent mismatch with the estimate, explained by the best of three models (detectors/offset.py).
OFFSET_TYPES = frozenset({FindingType.BIAS, FindingType.DRIFT, FindingType.GAIN})
# Sensor faults that also make the reading disagree with the estimate: where one is found, an overlapping
# offset finding on that channel is its symptom, not a second fault.
CAUSES = frozenset({FindingType.STUCK, FindingType.SATURATION, FindingType.DROPOUT, FindingType.DELAY})
# Faults whose wrong reading leaks into the other points of a pressure array like an offset does.
LEAKING_CAUSES = frozenset({FindingType.STUCK, FindingType.SATURATION, FindingType.DELAY})


@dataclass(frozen=True)
class Finding:
    sensor: str
    channel: str
    type: FindingType
    start_s: float  # seconds from the first message of the log
    end_s: float | None  # None: lasts to the end of the log
    magnitude: float
    unit: str
    confidence: float  # 0..1
    text: str
    # Median |residual| over the finding's observable frames, in the channel's unit: how much of the mismatch
    # this channel carries (compares findings of different types on one sensor). 0 where not applicable.
    evidence: float = 0.0
    # Spikes only: the stamps of the spike frames (not in the report: for the cross-check of a foot's two
    # sensors, which tells an impact both see from a sensor's own glitches; crosscheck.drop_estimate_errors).
    spike_ns: tuple[int, ...] = ()
    # Half-width of the magnitude's 95 % interval where the finding's fit gives one (cross-talk), else None.
    ci95: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "type", FindingType(self.type))  # a misspelt type fails here


# A pressure point's spikes are judged on its own samples where it has at least this many per frame: on the
# frames only one spike in SAMPLES_PER_FRAME would show (detectors/noise.py; verdict/sample_spikes.py scans
# no other pressure stream).
SAMPLES_PER_FRAME = 1.5


class SampleExcursions(NamedTuple):
    """One force channel's short excursions at its own sampling rate (verdict/sample_spikes.py)."""

    t_ns: I64  # their stamps
    fast: F64  # each sample less its running median, the channel's unit
    period_ns: float  # the stream's median sampling period
    # Each excursion's sample itself, the channel's unit (a pressure point's: whether it read an unloaded
    # point); None where the scan kept no values (an F/T channel).
    value: F64 | None = None


@dataclass(frozen=True)
class DetectionContext:
    start_ns: int  # the log's first message: origin of start_s / end_s
    end_ns: int
    model: str  # the estimator's model, which sets the stance trust floor (floors.py)
    # Per F/T channel and pressure point (sensor, channel), the short excursions of its reading at its own
    # sampling rate: stamps (int64 ns) and fast parts (verdict/sample_spikes.py); the spike evidence of a
    # low-passed reading, and of a pressure point sampled faster than the frames.
    sample_excursions: Mapping[tuple[str, str], SampleExcursions] = field(default_factory=dict)

    def to_s(self, t_ns: int) -> float:
        """A stamp as a finding's time: seconds from the log's first message, to the millisecond."""
        return round((t_ns - self.start_ns) * 1e-9, 3)

    def end_s(self, t_ns: int, last_t_ns: int) -> float | None:
        """A finding's end: None when it reaches the channel's last frame ``last_t_ns`` (not seen to end)."""
        return None if t_ns >= last_t_ns else self.to_s(t_ns)


def until_s(f: Finding) -> float:
    """The finding's end, s: ``end_s``, or infinity while it lasts to the end of the log (None)."""
    return float("inf") if f.end_s is None else f.end_s


def overlaps_any(f: Finding, others: list[Finding]) -> bool:
    """Whether ``f``'s interval meets any of ``others``' (ends included)."""
    return any(f.start_s <= until_s(o) and o.start_s <= until_s(f) for o in others)


def sensor_status(findings: list[Finding]) -> str:
    """ok | suspect | faulty for one sensor's findings."""
    if not findings:
        return "ok"
    if any(f.confidence >= 0.7 for f in findings):
        return "faulty"
    return "suspect"
