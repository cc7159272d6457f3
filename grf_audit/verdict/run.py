"""The verdict over a whole trial, in order: detectors, estimate errors dropped, cross-checks, calibration and
mass consistency, and the accuracy the estimate claims per channel.

The same code judges a trial estimated in memory (``estimator.Estimates``) and one streamed window by window
into the column store (``results.StoredEstimates``): both are ``EstimateArrays``, and the channels a sequence
of ``ChannelResidual`` read one at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from grf_audit.io.store import release_memory
from grf_audit.robot.config import RobotConfig
from grf_audit.types import TrialLog
from grf_audit.verdict.calibration import ChannelCalibration, MassConsistency, calibrate_trial
from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.crosscheck import add_cross_check, cross_check, drop_estimate_errors
from grf_audit.verdict.findings import DetectionContext, Finding
from grf_audit.verdict.residuals import ChannelResidual, EstimateArrays, claimed_accuracy


@dataclass(frozen=True)
class Verdict:
    findings: list[Finding]
    calibration: list[ChannelCalibration]
    mass_check: MassConsistency | None
    accuracy: list[dict[str, Any]]  # per channel, ``residuals.claimed_accuracy``


def judge(
    log: TrialLog,
    config: RobotConfig,
    model: str,
    est: EstimateArrays,
    channels: Sequence[ChannelResidual],
) -> Verdict:
    """Findings (detectors, estimate errors dropped, cross-checks), calibration, mass consistency, and the
    accuracy the estimate claims per channel outside its findings."""
    ctx = DetectionContext(start_ns=log.start_ns, end_ns=log.end_ns, model=model)
    # Each stage reads what it needs of the whole trial and drops it; the heap's freed pages go back between
    # stages, so that one stage's high-water mark is not the next one's floor.
    findings = detect_all(channels, ctx)
    release_memory()
    findings = drop_estimate_errors(findings, est, config, ctx)
    release_memory()
    findings = add_cross_check(findings, cross_check(est, config, ctx, findings))
    release_memory()
    calibration, mass_check = calibrate_trial(
        log.start_ns, log.end_ns, config, est, channels, findings, model=model
    )
    release_memory()
    spans: dict[tuple[str, str], list[tuple[int, int]]] = {}
    for f in findings:
        a = log.start_ns + int(round(f.start_s * 1e9))
        b = log.end_ns if f.end_s is None else log.start_ns + int(round(f.end_s * 1e9))
        spans.setdefault((f.sensor, "*" if f.channel == "all" else f.channel), []).append((a, b))
    accuracy = [
        claimed_accuracy(ch, model, spans.get((ch.sensor, ch.channel), []) + spans.get((ch.sensor, "*"), []))
        for ch in channels
    ]
    return Verdict(findings, calibration, mass_check, accuracy)
