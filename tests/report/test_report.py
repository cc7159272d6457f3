"""report.json against its schema, and the verdict logic."""

import copy

import grf_audit_schemas
import jsonschema
import numpy as np
import pytest

from grf_audit.report.build import build_report, summary_text, validate_report
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.types import TrialLog
from grf_audit.verdict.findings import Finding


def _report(findings):
    cfg = parse_config(suralp.config_document(), suralp.urdf(), "test")
    log = TrialLog("trial.mcap", 10, 10 + 5_000_000_000, (), None, None)
    phase = np.array([0, 1, 1, 2, 0], dtype=np.int8)
    present = {"ft_left", "ft_right", "pressure_left", "pressure_right"}
    return build_report(log, cfg, 114.0, "paper", phase, 0, findings, present)


def test_healthy_report_validates_and_says_ok():
    r = _report([])
    validate_report(r)
    assert r["verdict"] == {"faulty": [], "suspect": []}
    assert {s["status"] for s in r["sensors"]} == {"ok"}
    assert r["estimator"]["gait"]["left_single_support"] == pytest.approx(0.4)
    assert "no faulty sensor" in summary_text(r)


def test_faulty_report_names_sensor_and_channel():
    f = Finding("ft_right", "fz", "bias", 4.0, None, 90.0, "N", 1.0, "offset")
    r = _report([f])
    assert r["verdict"]["faulty"] == ["ft_right"]
    ft = next(s for s in r["sensors"] if s["sensor"] == "ft_right")
    assert ft["findings"][0] == {
        "channel": "fz",
        "type": "bias",
        "start_s": 4.0,
        "end_s": None,
        "magnitude": 90.0,
        "unit": "N",
        "confidence": 1.0,
        "text": "offset",
    }
    assert "FAULTY: ft_right" in summary_text(r)


def test_schema_rejects_a_bad_report():
    r = _report([])
    bad = copy.deepcopy(r)
    bad["sensors"][0]["status"] = "broken"
    with pytest.raises(jsonschema.ValidationError):
        validate_report(bad)
    bad = copy.deepcopy(r)
    del bad["verdict"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, grf_audit_schemas.load("report"))


def test_summary_writes_the_units_out():
    """A gain is a factor (× 0.798, not "0.7984 1"), moments are N·m, drifts N/s."""
    findings = [
        Finding("ft_right", "fz", "gain", 4.0, None, 0.7984, "1", 1.0, "gain"),
        Finding("ft_left", "tx", "bias", 2.0, 6.0, 4.2, "N*m", 1.0, "offset"),
        Finding("ft_left", "fz", "drift", 1.0, None, 8.1, "N/s", 1.0, "drift"),
    ]
    text = summary_text(_report(findings))
    assert "gain       × 0.798" in text
    assert "+4.2 N·m" in text and "+8.1 N/s" in text
    assert " 1 " not in text.replace("× 0.798", "")
