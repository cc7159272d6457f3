"""What a detector is, and the registry of detectors by the finding types they emit.

A detector looks at one sensor channel's residual and returns findings (type, interval, magnitude,
confidence); its thresholds are its constructor's keyword arguments. A subclass declares the types it emits
(``emits``) and is registered under each of them when its module is imported (``detectors/__init__.py``
imports them all), as ruptures' cost factory finds its costs: a new fault type is one new module.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual


class Detector(ABC):
    emits: ClassVar[tuple[FindingType, ...]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for t in cls.emits:
            if t in REGISTRY:
                raise TypeError(f"{cls.__name__} emits {t}, already emitted by {REGISTRY[t].__name__}")
            REGISTRY[t] = cls

    @abstractmethod
    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        """The channel's findings of the types this detector emits."""


REGISTRY: dict[FindingType, type[Detector]] = {}


def finding(
    ch: ChannelResidual, ctx: DetectionContext, ftype: FindingType, t0_ns: int, t1_ns: int, *fields: Any
) -> Finding:
    """A finding on ``ch`` from stamp ``t0_ns`` to ``t1_ns`` (the channel's last: lasting to the end), then
    ``Finding``'s fields from ``magnitude`` on."""
    end_s = ctx.end_s(t1_ns, int(ch.t_ns[-1]))
    return Finding(ch.sensor, ch.channel, ftype, ctx.to_s(t0_ns), end_s, *fields)


def detector_for(ftype: str, **thresholds: Any) -> Detector:
    """The detector that emits findings of type ``ftype``, with ``thresholds`` (its keyword arguments) set."""
    return REGISTRY[FindingType(ftype)](**thresholds)
