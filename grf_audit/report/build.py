"""The audit's verdict as ``report.json`` (schema: ``schemas/report.schema.json``) and as a terminal summary."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import grf_audit_schemas
import jsonschema
import numpy as np

from grf_audit import __version__
from grf_audit.robot.config import RobotConfig
from grf_audit.types import TrialLog
from grf_audit.verdict.calibration import ChannelCalibration, MassConsistency
from grf_audit.verdict.findings import Finding, sensor_status
from grf_audit.verdict.matched import Matching
from grf_audit.verdict.response import NO_RESPONSE

PHASE_NAMES = {0: "double_support", 1: "left_single_support", 2: "right_single_support", 3: "no_contact"}


@dataclass(frozen=True)
class SensorVerdict:
    sensor: str
    kind: str  # force_torque | pressure
    topic: str
    status: str
    findings: tuple[Finding, ...]


def build_report(
    log: TrialLog,
    config: RobotConfig,
    mass_kg: float,
    model: str,
    phase: np.ndarray,
    qp_failures: int,
    findings: list[Finding],
    sensors_present: set[str],
    calibration: list[ChannelCalibration] | None = None,
    mass_check: MassConsistency | None = None,
    accuracy: list[dict[str, Any]] | None = None,
    matching: Matching | None = None,
    imu: dict[str, Any] | None = None,
) -> dict[str, Any]:
    verdicts = sensor_verdicts(config, findings, sensors_present)
    # Recalibration is advised only where a detector found an offset-type fault: the fit alone also absorbs
    # the estimate's own errors on channels it follows poorly, which is not the sensor's doing.
    flagged = {(f.sensor, f.channel) for f in findings if f.type in ("bias", "drift", "gain")}
    counts = np.bincount(np.asarray(phase, dtype=np.int64), minlength=4) if len(phase) else np.zeros(4)
    n = int(len(phase))
    # What each sensor measures: an F/T sensor's configured channels, a pressure array's points.
    channels = {s.name: list(s.channels) for s in config.ft_sensors}
    channels.update({p.name: list(config.feet[p.foot].point_names) for p in config.pressure_sensors})
    report = {
        "report_version": 3,
        "tool": {"name": "grf_audit", "version": __version__},
        "log": {
            "path": log.path,
            "start_ns": int(log.start_ns),
            "end_ns": int(log.end_ns),
            "duration_s": round((log.end_ns - log.start_ns) * 1e-9, 6),
        },
        "robot": {
            "name": config.name,
            "mass_kg": round(float(mass_kg), 6),
            "config_source": config.source,
            "config": config.to_json_dict(),
        },
        "estimator": {
            "model": model,
            "frames": n,
            "qp_failures": int(qp_failures),
            "gait": {PHASE_NAMES[i]: round(float(counts[i]) / max(n, 1), 4) for i in range(4)},
            # What the estimate vouches for on this trial, per channel (compare.claimed_accuracy).
            "accuracy": list(accuracy or []),
        },
        "sensors": [
            {
                "sensor": v.sensor,
                "kind": v.kind,
                "topic": v.topic,
                "channels": channels[v.sensor],
                "status": v.status,
                # How the reading was produced, which the estimate went through before it was compared
                # (verdict/matched.py); pressure arrays are read raw.
                "response": _response_json(matching, v.sensor, v.kind),
                "findings": [_finding_json(f) for f in v.findings],
            }
            for v in verdicts
        ],
        "stream_issues": [
            {
                "topic": i.topic,
                "kind": i.kind,
                "start_s": round((i.start_ns - log.start_ns) * 1e-9, 6),
                "end_s": round((i.end_ns - log.start_ns) * 1e-9, 6),
                "detail": i.detail,
            }
            for i in getattr(log, "issues", ())
        ],
        "calibration": [_calibration_json(c, model, flagged) for c in (calibration or [])],
        "model": {**_model_json(mass_check, mass_kg, matching), "imu": imu},
        "verdict": {
            "faulty": [v.sensor for v in verdicts if v.status == "faulty"],
            "suspect": [v.sensor for v in verdicts if v.status == "suspect"],
        },
    }
    validate_report(report)
    return report


def sensor_verdicts(
    config: RobotConfig, findings: list[Finding], sensors_present: set[str]
) -> list[SensorVerdict]:
    out = []
    sensors = [(s.name, "force_torque", s.topic) for s in config.ft_sensors]
    sensors += [(s.name, "pressure", s.topic) for s in config.pressure_sensors]
    for name, kind, topic in sensors:
        if name not in sensors_present:
            continue
        fs = tuple(f for f in findings if f.sensor == name)
        out.append(SensorVerdict(name, kind, topic, sensor_status(list(fs)), fs))
    return out


def _finding_json(f: Finding) -> dict[str, Any]:
    extra = {} if f.ci95 is None else {"ci95": f.ci95}
    return {
        **extra,
        "channel": f.channel,
        "type": f.type,
        "start_s": f.start_s,
        "end_s": f.end_s,
        "magnitude": round(float(f.magnitude), 6),
        "unit": f.unit,
        "confidence": f.confidence,
        "text": f.text,
    }


def _calibration_json(c: ChannelCalibration, model: str, flagged: set[tuple[str, str]]) -> dict[str, Any]:
    recalibrate = (c.sensor, c.channel) in flagged and c.needs_recalibration(model)
    return {
        "sensor": c.sensor,
        "channel": c.channel,
        "unit": c.unit,
        "offset": round(c.offset, 6),
        "offset_ci95": _finite(c.offset_ci95),
        "offset_ci95_statistical": _finite(c.offset_statistical_ci95),
        "offset_systematic": _finite(c.offset_systematic),
        "gain": None if c.gain is None else round(c.gain, 6),
        "gain_ci95": None if c.gain_ci95 is None else _finite(c.gain_ci95),
        "gain_ci95_statistical": None
        if c.gain_statistical_ci95 is None
        else _finite(c.gain_statistical_ci95),
        "gain_systematic": None if c.gain_systematic is None else _finite(c.gain_systematic),
        "blocks": c.blocks,
        "from_s": c.from_s,
        "determined": c.determined,
        "offset_determined": c.offset_determined,
        "gain_determined": None if c.gain is None else c.gain_determined,
        "reason": c.reason,
        "drift": None
        if c.drift is None
        else {
            "rate": round(c.drift.rate, 6),
            "rate_ci95": None if c.drift.rate_ci95 is None else _finite(c.drift.rate_ci95),
            "unit": f"{c.unit}/s",
            "since_s": c.drift.since_s,
            "since_ci95": c.drift.since_ci95,
            "blocks": c.drift.blocks,
        },
        "recalibrate": recalibrate,
        "advice": c.advice() if recalibrate else None,
    }


def _response_json(matching: Matching | None, sensor: str, kind: str) -> dict[str, Any] | None:
    if kind != "force_torque":
        return None
    r = NO_RESPONSE if matching is None else matching.response_of(sensor)
    return r.to_json()


def _model_json(m: MassConsistency | None, mass_kg: float, matching: Matching | None) -> dict[str, Any]:
    """The model's mass as the force sensors see it: over the walk (``mass_check``, against the estimate as
    the URDF gives it) and, where they agree on it, the mass fitted for the model (matched.ModelMass)."""
    fitted = None if matching is None else matching.mass
    extra: dict[str, Any] = {
        "fitted": None if fitted is None else fitted.to_json(),
        "standing": None if matching is None or matching.standing is None else matching.standing.to_json(),
        "total_fz_rms_pct_bw": None if matching is None else matching.total_fz_rms_pct_bw,
    }
    if m is None and fitted is None:
        return {
            "mass_ratio": None,
            "mass_ratio_ci95": None,
            "mass_off": False,
            "text": "not checked: needs an F/T sensor on every foot",
            **extra,
        }
    if fitted is not None and fitted.is_model_error:
        r = fitted.ratio
        how = "standing still" if fitted.source == "standing" else "over the walk"
        text = (
            f"the model's mass is off: the force sensors agree on {fitted.fitted_mass_kg:.2f} kg against the "
            f"URDF's {mass_kg:.2f} kg ({how}, ratio {r.value:.4f}{_pm(_finite(r.half_width))}); no sensor "
            "is flagged for it "
            + (
                "(the expected wrenches are rescaled to it)"
                if fitted.walking_confirms
                else f"(alone in single support the sensors carry {fitted.walking_ratio:.3f} × the estimate: "
                "the expected wrenches are not rescaled, the force channels' floors widen by the difference)"
            )
        )
        off = True
    elif m is not None:
        ci = f"± {m.ratio_ci95:.4f}" if np.isfinite(m.ratio_ci95) else "no interval: too few clean blocks"
        text = (
            f"the force sensors see {m.ratio * mass_kg:.2f} kg against the model's {mass_kg:.2f} kg "
            f"(ratio {m.ratio:.4f} {ci})"
        )
        off = m.model_mass_off
        if off:
            text = "model mass is off: " + text + "; the sensors disagree on it, so it is not rescaled"
    else:
        assert fitted is not None
        text = f"the force sensors see {fitted.fitted_mass_kg:.2f} kg against the model's {mass_kg:.2f} kg"
        off = False
    ratio = fitted.ratio.value if m is None and fitted is not None else (m.ratio if m is not None else None)
    ci95 = (
        _finite(fitted.ratio.half_width)
        if m is None and fitted is not None
        else (_finite(m.ratio_ci95) if m is not None else None)
    )
    return {
        "mass_ratio": None if ratio is None else round(ratio, 6),
        "mass_ratio_ci95": ci95,
        "mass_off": off,
        "text": text,
        **extra,
    }


def _finite(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def validate_report(report: dict[str, Any]) -> None:
    """Raise jsonschema.ValidationError when the report breaks its own schema (a bug, not a user error)."""
    jsonschema.validate(report, grf_audit_schemas.load("report"))


def report_json(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, sort_keys=False) + "\n"


ANSI = {"ok": "\033[32m", "suspect": "\033[33m", "faulty": "\033[1;31m", "reset": "\033[0m"}


def summary_text(report: dict[str, Any], colour: bool = False) -> str:
    """A few lines for the terminal: one per sensor, then one per finding (status in colour if asked)."""

    def paint(status: str, text: str) -> str:
        return f"{ANSI[status]}{text}{ANSI['reset']}" if colour else text

    log = report["log"]
    lines = [
        f"grf_audit {report['tool']['version']}: {log['path']} ({log['duration_s']:.1f} s, "
        f"robot {report['robot']['name']}, model {report['estimator']['model']})"
    ]
    for s in report["sensors"]:
        status = paint(s["status"], f"{s['status'].upper():<8}")
        lines.append(f"  {s['sensor']:<18} {status} {s['topic']}")
        for f in s["findings"]:
            end = "end" if f["end_s"] is None else f"{f['end_s']:.2f} s"
            lines.append(
                f"      {f['channel']:<4} {f['type']:<10} {_quantity(f['magnitude'], f['unit']):<14} "
                f"from {f['start_s']:.2f} s to {end}"
            )
    for i in report.get("stream_issues", []):
        lines.append(
            f"  stream {i['topic']}: {i['kind']} from {i['start_s']:.2f} s to {i['end_s']:.2f} s ({i['detail']})"
        )
    for c in report.get("calibration", []):
        if c["recalibrate"]:
            lines.append(f"  {c['sensor']}: {c['advice']}")
    model = report.get("model")
    if model and (model["mass_ratio"] is not None or model.get("fitted")):
        lines.append(f"  model: {model['text']}")
    orientation = ((model or {}).get("imu") or {}).get("orientation")
    if orientation and orientation.get("requested") and not orientation.get("used"):
        lines.append(f"  imu: {orientation['text']}")
    faulty = report["verdict"]["faulty"]
    verdict = paint("faulty", "FAULTY: " + ", ".join(faulty)) if faulty else paint("ok", "no faulty sensor")
    lines.append("verdict: " + verdict)
    return "\n".join(lines)


def _unit_text(unit: str) -> str:
    """A report unit as people write it: ``N*m`` is N·m (the JSON keeps ASCII units for scripts)."""
    return unit.replace("*", "·")


def _quantity(value: float, unit: str) -> str:
    """A finding's magnitude with its unit written out: a gain (unit ``1``) is a factor, ``× 0.798``."""
    if unit == "1":
        return f"× {value:.3f}"
    if unit == "N/N":  # cross-talk: a share of the sensor's fz
        return f"{value:+.3f} × fz"
    return f"{value:+.4g} {_unit_text(unit)}".rstrip()


def _pm(ci: float | None) -> str:
    return "" if ci is None else f" ± {ci:.2g}"
