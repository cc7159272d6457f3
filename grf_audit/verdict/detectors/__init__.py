"""The detectors, one module per fault family; importing this package registers them all (``REGISTRY``)."""

from grf_audit.verdict.detectors import delay, dropout, noise, offset, saturation, stuck  # noqa: F401 (registers)
from grf_audit.verdict.detectors.base import REGISTRY, Detector


def default_detectors() -> tuple[Detector, ...]:
    """One of every registered detector, with its default thresholds."""
    return tuple(cls() for cls in dict.fromkeys(REGISTRY.values()))
