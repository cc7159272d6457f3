"""The detectors, one module per fault family; importing this package registers them all (``REGISTRY``)."""

from grf_audit.verdict.detectors.base import REGISTRY, Detector, detector_for
from grf_audit.verdict.detectors.delay import DelayDetector
from grf_audit.verdict.detectors.dropout import DropoutDetector
from grf_audit.verdict.detectors.noise import NoiseDetector
from grf_audit.verdict.detectors.offset import OffsetDetector
from grf_audit.verdict.detectors.saturation import SaturationDetector
from grf_audit.verdict.detectors.stuck import StuckDetector

__all__ = [
    "REGISTRY",
    "DelayDetector",
    "Detector",
    "DropoutDetector",
    "NoiseDetector",
    "OffsetDetector",
    "SaturationDetector",
    "StuckDetector",
    "default_detectors",
    "detector_for",
]


def default_detectors() -> tuple[Detector, ...]:
    """One of every registered detector, with its default thresholds."""
    return tuple(cls() for cls in dict.fromkeys(REGISTRY.values()))
