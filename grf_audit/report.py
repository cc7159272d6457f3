"""The audit's verdict as ``report.json`` (schema: ``schemas/report.schema.json``) and as a terminal summary."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import grf_audit_schemas
import jsonschema
import numpy as np

from . import __version__
from .detect import Finding, sensor_status
from .robots.config import RobotConfig
from .types import TrialLog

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
) -> dict[str, Any]:
    verdicts = sensor_verdicts(config, findings, sensors_present)
    counts = np.bincount(np.asarray(phase, dtype=np.int64), minlength=4) if len(phase) else np.zeros(4)
    n = int(len(phase))
    report = {
        "report_version": 1,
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
        },
        "sensors": [
            {
                "sensor": v.sensor,
                "kind": v.kind,
                "topic": v.topic,
                "status": v.status,
                "findings": [_finding_json(f) for f in v.findings],
            }
            for v in verdicts
        ],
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
    return {
        "channel": f.channel,
        "type": f.type,
        "start_s": f.start_s,
        "end_s": f.end_s,
        "magnitude": round(float(f.magnitude), 6),
        "unit": f.unit,
        "confidence": f.confidence,
        "text": f.text,
    }


def validate_report(report: dict[str, Any]) -> None:
    """Raise jsonschema.ValidationError when the report breaks its own schema (a bug, not a user error)."""
    jsonschema.validate(report, grf_audit_schemas.load("report"))


def report_json(report: dict[str, Any]) -> str:
    return json.dumps(report, indent=2, sort_keys=False) + "\n"


def summary_text(report: dict[str, Any]) -> str:
    """A few lines for the terminal: one per sensor, then one per finding."""
    log = report["log"]
    lines = [
        f"grf_audit {report['tool']['version']}: {log['path']} ({log['duration_s']:.1f} s, "
        f"robot {report['robot']['name']}, model {report['estimator']['model']})"
    ]
    for s in report["sensors"]:
        lines.append(f"  {s['sensor']:<18} {s['status'].upper():<8} {s['topic']}")
        for f in s["findings"]:
            end = "end" if f["end_s"] is None else f"{f['end_s']:.2f} s"
            lines.append(
                f"      {f['channel']:<4} {f['type']:<10} {f['magnitude']:+.4g} {f['unit']:<6} "
                f"from {f['start_s']:.2f} s to {end}"
            )
    faulty = report["verdict"]["faulty"]
    lines.append("verdict: " + ("FAULTY: " + ", ".join(faulty) if faulty else "no faulty sensor"))
    return "\n".join(lines)
