"""Real robots (issue 14): a simulated trial made as imperfect as iCub (F/T through a 3 Hz first-order
low-pass, 100 Hz encoders, IMU vibration, a 3.1 kg payload missing from the URDF, fx reading -0.1 fz on
both ankles), and the real iCub recording itself."""

import json

import numpy as np
import pytest
from conftest import REPO, shared_path

from grf_audit.audit import load_trial, run_audit
from grf_audit.estimate.estimator import estimate
from grf_audit.robot.model import RobotModel
from grf_audit.sim.sensors import sensor_profile
from grf_audit.verdict.matched import MappedChannels, Matching
from grf_audit.verdict.residuals import ft_residuals
from grf_audit.verdict.response import configured_response, lowpass
from grf_audit.verdict.run import judge, matching_of


@pytest.fixture(scope="module")
def icub_like(tmp_path_factory):
    pytest.importorskip("mujoco")
    from grf_audit.sim.simulate import simulate_trial

    path = tmp_path_factory.mktemp("icub_like") / "icub_like.mcap"
    simulate_trial(path, duration_s=9.0, seed=23, profile="icub")
    log, config = load_trial(path, path.with_suffix(".robot.json"))
    est = estimate(log, config)
    chans = ft_residuals(est, RobotModel.from_config(config), est.total_mass_kg)
    return path, log, config, est, chans


def test_the_response_is_identified_and_the_payload_is_the_models(icub_like):
    path, log, config, est, chans = icub_like
    m = matching_of(log, config, est, chans)
    for s, r in m.responses.items():
        assert r.source == "identified" and r.lowpass_hz is not None, s
        assert 2.4 <= r.lowpass_hz <= 3.8, (s, r)  # the profile's 3 Hz
    assert m.mass is not None and m.mass.is_model_error
    payload = sensor_profile("icub").payload_kg
    assert m.mass.fitted_mass_kg == pytest.approx(est.total_mass_kg + payload, abs=1.0)
    raw, matched = m.total_fz_rms_pct_bw["raw"], m.total_fz_rms_pct_bw["matched"]
    assert matched < 0.5 * raw  # like with like


def test_the_crosstalk_is_found_on_both_ankles_and_nothing_on_fz_tx_ty(icub_like):
    path, log, config, est, chans = icub_like
    v = judge(log, config, "centroidal", est, chans)
    ft = [f for f in v.findings if f.sensor.startswith("ft_")]
    truth = json.loads(path.with_suffix(".faults.json").read_text())
    for fault in truth:  # the profile's own cross-talk: -0.1 on fx of both ankles
        (f,) = [g for g in ft if g.sensor == fault["sensor"] and g.channel == fault["channel"]]
        assert f.type == "crosstalk" and f.magnitude == pytest.approx(fault["magnitude"], abs=0.02), f
    assert not [f for f in ft if f.channel in ("fz", "tx", "ty")], ft
    assert all(sum(f.sensor == s for f in ft) <= 3 for s in ("ft_left", "ft_right"))


def test_a_configured_response_is_used_as_declared():
    t_ns = np.arange(4000, dtype=np.int64) * 1_000_000
    expected = np.where((t_ns * 1e-9) % 1.0 < 0.5, 800.0, 0.0)
    r = configured_response(3.0, 0.01)
    m = Matching({"ft": r}, None, None, {})
    from grf_audit.verdict.residuals import ChannelResidual

    measured = lowpass(t_ns, expected, 3.0, 0.01)
    ch = ChannelResidual(
        "ft",
        "force_torque",
        "fz",
        "N",
        t_ns,
        measured,
        expected,
        measured - expected,
        np.ones(4000, bool),
        np.ones(4000, bool),
        1000.0,
    )
    (matched,) = MappedChannels([ch], m.matched)
    assert np.max(np.abs(matched.residual)) < 1e-9 < np.max(np.abs(ch.residual))
    assert matched.bandwidth_hz == 3.0


def test_icub_walk_audits_to_the_verdict_the_physics_supports(tmp_path):
    """Done when of issue 14, on the real 12 s recording with the shipped configuration."""
    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    shared_path("real_logs", "icub", "iCubGenova04.urdf")
    report = run_audit(log, tmp_path / "out", REPO / "sample_logs" / "robots" / "icub.json").report
    assert report["report_version"] == 3
    for s in report["sensors"]:
        r = s["response"]
        assert r["source"] == "identified" and 2.0 <= r["lowpass_hz"] <= 4.0, (s["sensor"], r)
        assert len(s["findings"]) <= 3, s["findings"]
        assert not [f for f in s["findings"] if f["channel"] in ("fz", "tx", "ty")], s["findings"]
        fx = [f for f in s["findings"] if f["channel"] == "fx"]
        assert [f["type"] for f in fx] == ["crosstalk"], fx
        assert -0.2 <= fx[0]["magnitude"] <= -0.08  # regressed over swing and stance
    assert report["model"]["total_fz_rms_pct_bw"]["matched"] <= 3.5  # 3.23 %, from 10.76 % as estimated
    fitted = report["model"]["fitted"]
    assert fitted["model_error"] and fitted["source"] == "standing"
    assert 33.5 <= fitted["fitted_mass_kg"] <= 34.5  # 33.97 kg against the URDF's 33.08 kg
