"""The verdict over a whole trial, in order: like with like (each sensor's response, the model's mass:
matched.py), the detectors with the default floors, the floors from the trial and the detectors again where
one widened (trial_floors.py), cross-talk in place of its symptoms (crosstalk.py), estimate errors dropped,
cross-checks, calibration and mass consistency, and the accuracy the estimate claims per channel.

The same code judges a trial estimated in memory (``estimator.Estimates``) and one streamed window by window
into the column store (``results.StoredEstimates``): both are ``EstimateArrays``, and the channels a sequence
of ``ChannelResidual`` read one at a time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from grf_audit.io.store import release_memory
from grf_audit.robot.config import RobotConfig
from grf_audit.types import TrialLog
from grf_audit.verdict.calibration import ChannelCalibration, MassConsistency, calibrate_trial
from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.crosscheck import add_cross_check, cross_check, drop_estimate_errors
from grf_audit.verdict.crossgain import cross_check_gains
from grf_audit.verdict.crosslag import cross_check_lags
from grf_audit.verdict.crosstalk import biases_as_crosstalk, crosstalk_findings, explain_by_crosstalk
from grf_audit.verdict.findings import DetectionContext, Finding
from grf_audit.verdict.matched import MappedChannels, Matching, match_sensors
from grf_audit.verdict.residuals import ChannelResidual, EstimateArrays, claimed_accuracy
from grf_audit.verdict.sample_spikes import scan_window
from grf_audit.verdict.standing import quiet_from_log, summed_force_world
from grf_audit.verdict.trial_floors import floor_scales


@dataclass(frozen=True)
class Verdict:
    findings: list[Finding]
    calibration: list[ChannelCalibration]
    mass_check: MassConsistency | None
    accuracy: list[dict[str, Any]]  # per channel, ``residuals.claimed_accuracy``
    matching: Matching  # the sensors' responses, the model's mass, the standing-still check
    floor_scales: dict[tuple[str, str], tuple[float, float]]  # per channel: trial_floors.floor_scales


def matching_of(
    log: TrialLog, config: RobotConfig, est: EstimateArrays, channels: Sequence[ChannelResidual]
) -> Matching:
    """The trial's ``matched.Matching``: quiet frames from the stored estimate (a streamed audit) or from the
    log's streams (in memory), the F/T sensors' summed world force likewise."""
    quiet = getattr(est, "quiet", None)
    if quiet is None:
        quiet = quiet_from_log(est.t_ns, log)
    feet_down = np.ones(est.t_ns.shape, dtype=bool)
    for f in est.feet.values():
        feet_down &= np.asarray(f.contact, dtype=bool)
    force_world = getattr(est, "measured_force_world", None)
    kin = getattr(est, "kinematics", None)
    if force_world is None and kin is not None and est.measured_ft_wrench_sole:
        rotations = {f: p.rotation_world for f, p in kin.sole.items()}
        force_world = summed_force_world(est.measured_ft_wrench_sole, est.measured_ft_foot, rotations)
    return match_sensors(config, est, channels, est.phase, quiet & feet_down, force_world)


def judge(
    log: TrialLog,
    config: RobotConfig,
    model: str,
    est: EstimateArrays,
    channels: Sequence[ChannelResidual],
    matching: Matching | None = None,
    sensor_in_sole: Mapping[str, Any] | None = None,
) -> Verdict:
    """Findings (detectors, estimate errors dropped, cross-checks), calibration, mass consistency, and the
    accuracy the estimate claims per channel outside its findings.

    The channels are compared like with like first (``matched.py``): with ``matching`` given, ``channels``
    already are (the streamed audit rewrote its store with it); without, it is found here and applied.
    ``sensor_in_sole`` (``RobotModel.sensor_in_sole``) names the F/T channel behind a sole-frame lag that the
    pressure cross-check finds; without it such a lag is not reported."""
    # The F/T readings' and pressure points' short excursions at their own rate: stored by a streamed audit,
    # else scanned here from the trial in memory (verdict/sample_spikes.py).
    excursions = getattr(est, "sample_excursions", None)
    if excursions is None:
        period = float(np.median(np.diff(est.t_ns))) if est.t_ns.size > 1 else None
        excursions = scan_window(log, config, est.total_mass_kg, frame_period_ns=period)
    ctx = DetectionContext(
        start_ns=log.start_ns, end_ns=log.end_ns, model=model, sample_excursions=excursions
    )
    if matching is None:
        matching = matching_of(log, config, est, channels)
        channels = MappedChannels(channels, matching.matched)
    else:
        bandwidth = {s: r.lowpass_hz for s, r in matching.responses.items()}
        channels = MappedChannels(
            channels, lambda ch: dataclasses.replace(ch, bandwidth_hz=bandwidth.get(ch.sensor))
        )
    release_memory()
    # Each stage reads what it needs of the whole trial and drops it; the heap's freed pages go back between
    # stages, so that one stage's high-water mark is not the next one's floor.
    first = detect_all(channels, ctx)
    release_memory()
    # The floors from the trial's own accuracy, outside the first pass's findings (trial_floors.py); the
    # detectors run again only where a floor widened.
    scales = floor_scales(channels, first, log.start_ns, model, matching.mass_uncertainty)
    if any(sc != (1.0, 1.0) for sc in scales.values()):
        inner = channels
        channels = MappedChannels(
            inner, lambda ch: dataclasses.replace(ch, floor_scale=scales[(ch.sensor, ch.channel)])
        )
        findings = detect_all(channels, ctx)
    else:
        findings = first
    release_memory()
    # Cross-talk in place of its symptoms; a shear bias that follows the load over its span is one too (a
    # coupling whose end the trial-wide search cannot place).
    crosstalk = crosstalk_findings(channels, ctx)
    crosstalk += biases_as_crosstalk(findings, crosstalk, channels, ctx)
    findings = explain_by_crosstalk(findings, crosstalk, ctx.to_s(ctx.end_ns))
    findings = drop_estimate_errors(findings, est, config, ctx, matching)
    release_memory()
    # A pressure point's gain, the array against its foot's F/T sensor on every frame (crossgain.py): beside a
    # low-passed F/T sensor and slow encoders neither the estimate nor the array's sum tells it. Before the
    # sum's cross-check, which it explains: the sum alone cannot say which point, and where the estimate does
    # not side with either sensor it blames both.
    findings = add_cross_check(findings, cross_check_gains(est, config, ctx, findings, matching))
    findings = add_cross_check(findings, cross_check(est, config, ctx, findings, matching))
    # A pressure point's or an F/T channel's lag, one of a foot's two sensors against the other, on every frame
    # (crosslag.py): beside 100-200 Hz encoders the estimate-based search has too few single-support frames to
    # judge it.
    lags = cross_check_lags(est, config, ctx, findings, matching, sensor_in_sole)
    findings = add_cross_check(findings, lags)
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
    return Verdict(findings, calibration, mass_check, accuracy, matching, scales)
