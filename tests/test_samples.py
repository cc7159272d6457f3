"""The bundled sample trials audit as documented: the healthy one is healthy, the faulty one names the sensor,
channel, type, onset and size of its injected fault; the estimates obey the physics and follow the truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from conftest import SAMPLES

from grf_audit.audit import run_audit
from grf_audit.report.build import validate_report
from grf_audit.robot import suralp

MG = suralp.TOTAL_MASS_KG * 9.81


@pytest.fixture(scope="module")
def audits(tmp_path_factory):
    out = {}
    for name in ("walk_healthy", "walk_ft_right_bias"):
        d = tmp_path_factory.mktemp(name)
        out[name] = (run_audit(SAMPLES / f"{name}.mcap", d), d)
    return out


def test_healthy_sample_has_no_finding(audits):
    res, d = audits["walk_healthy"]
    validate_report(res.report)
    assert res.exit_code == 0
    assert all(s["status"] == "ok" and not s["findings"] for s in res.report["sensors"])
    assert {s["sensor"] for s in res.report["sensors"]} == {
        "ft_left",
        "ft_right",
        "pressure_left",
        "pressure_right",
    }


def test_faulty_sample_names_the_injected_fault(audits):
    res, d = audits["walk_ft_right_bias"]
    injected = json.loads((SAMPLES / "walk_ft_right_bias.faults.json").read_text())[0]
    assert res.exit_code == 1
    assert res.report["verdict"]["faulty"] == [injected["sensor"]]
    sensor = next(s for s in res.report["sensors"] if s["sensor"] == injected["sensor"])
    (f,) = sensor["findings"]
    assert (f["channel"], f["type"]) == (injected["channel"], injected["type"])
    assert f["magnitude"] == pytest.approx(injected["magnitude"], rel=0.15)
    assert abs(f["start_s"] - injected["start_s"]) <= 1.0
    assert f["end_s"] is None  # the injected bias lasts to the end
    for other in res.report["sensors"]:
        if other["sensor"] != injected["sensor"]:
            assert other["status"] == "ok", other


def test_outputs_and_estimates_against_truth(audits):
    res, d = audits["walk_healthy"]
    assert sorted(p.name for p in d.iterdir()) == [
        "estimates.parquet",
        "report.html",
        "report.json",
        "walk_healthy.rrd",
    ]
    est = pd.read_parquet(d / "estimates.parquet")
    truth = pd.read_parquet(SAMPLES / "walk_healthy.truth.parquet")
    assert list(est.columns) == list(truth.columns)
    t = (est["t_ns"].to_numpy() - est["t_ns"].iloc[0]) * 1e-9
    total = est["left.fz"] + est["right.fz"]
    # Standing still at the start: the feet carry the weight.
    standing = t < 0.4
    assert np.allclose(total[standing], MG, rtol=0.02)
    # Friction pyramid and CoP inside the sole on every estimated frame.
    b = suralp.CONTACT_POINTS_SOLE
    for foot in ("left", "right"):
        fz = est[f"{foot}.fz"].to_numpy()
        assert np.all(fz >= -1e-6)
        assert np.all(np.abs(est[f"{foot}.fx"]) <= suralp.FRICTION_COEFFICIENT * fz + 1e-6)
        assert np.all(np.abs(est[f"{foot}.fy"]) <= suralp.FRICTION_COEFFICIENT * fz + 1e-6)
        cop = est[[f"{foot}.cop_x", f"{foot}.cop_y"]].to_numpy()[fz > 20]
        assert np.all(cop[:, 0] >= b[:, 0].min() - 1e-6) and np.all(cop[:, 0] <= b[:, 0].max() + 1e-6)
        assert np.all(cop[:, 1] >= b[:, 1].min() - 1e-6) and np.all(cop[:, 1] <= b[:, 1].max() + 1e-6)
    # Against the engine's contact forces, after the start-up: total Fz within 2 % of body weight RMS.
    tt = np.interp(est["t_ns"], truth["t_ns"], truth["left.fz"] + truth["right.fz"])
    keep = t > 0.3
    assert np.sqrt(np.mean((total[keep] - tt[keep]) ** 2)) / MG < 0.02


def test_report_states_the_accuracy_the_estimate_claims(audits):
    """Per channel, the residual's spread where it is observable, next to the detectors' trust floors: on a
    healthy simulated trial the estimate must be well inside its floors, and the faulty channel's own fault
    interval must not inflate its figure."""
    healthy = audits["walk_healthy"][0].report["estimator"]["accuracy"]
    assert len(healthy) == 2 * 6 + 2 * 4  # every F/T axis and every pressure point
    for a in healthy:
        assert a["swing_frames"] > 500 and a["stance_frames"] > 500
        assert a["swing_sigma"] < 0.5 * a["swing_floor"], a
        assert a["stance_sigma"] < a["stance_floor"], a
    faulty = audits["walk_ft_right_bias"][0].report["estimator"]["accuracy"]
    fz = next(a for a in faulty if a["sensor"] == "ft_right" and a["channel"] == "fz")
    assert fz["swing_sigma"] < 0.5 * fz["swing_floor"]  # the +90 N offset is excluded, not averaged in
