"""A pressure point's lag against its foot's F/T sensor (verdict/crosslag.py): found beside 100 Hz encoders,
where the estimate-based lag search has too few single-support frames to judge one."""

import pytest

from grf_audit.audit import run_audit


def _audit(tmp_path, profile, faults, seed=9009, duration_s=8.0):
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "trial.mcap"
    simulate_trial(
        log, duration_s=duration_s, seed=seed, faults=[parse_fault(f) for f in faults], profile=profile
    )
    report = run_audit(log, tmp_path / "out", show_progress=False).report
    return [(s["sensor"], f) for s in report["sensors"] for f in s["findings"]]


def test_lagging_pressure_point_beside_100hz_encoders_is_a_delay_on_that_point(tmp_path):
    found = _audit(tmp_path, "icub", ["pressure_left.p1:delay:0.03@2.5"])
    pressure = [(s, f) for s, f in found if s.startswith("pressure")]
    assert len(pressure) == 1, found
    sensor, f = pressure[0]
    assert (sensor, f["channel"], f["type"]) == ("pressure_left", "p1", "delay")
    assert f["magnitude"] == pytest.approx(0.03, abs=0.006)
    assert 2.0 <= f["start_s"] <= 3.6
    # The F/T sensor of that foot is not blamed (the icub profile's own Fx cross-talk aside).
    assert all(f["type"] == "crosstalk" for s, f in found if s.startswith("ft_"))


def test_healthy_trial_of_the_same_profile_has_no_lag(tmp_path):
    found = _audit(tmp_path, "icub", [])
    assert [(s, f["channel"], f["type"]) for s, f in found if f["type"] != "crosstalk"] == []


def test_lagging_ft_fz_is_not_blamed_on_a_pressure_point(tmp_path):
    """The F/T side needing the shift is the F/T sensor's lag, which the check leaves to the delay detector."""
    found = _audit(tmp_path, "real", ["ft_left.fz:delay:0.03@2.5"])
    assert [f for s, f in found if s.startswith("pressure")] == []
