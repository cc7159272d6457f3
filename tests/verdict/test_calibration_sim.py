"""Calibration against the simulator's truth: the offsets its sensor model drew (recorded in the truth table),
and an injected drift's rate."""

from __future__ import annotations

import pytest

from grf_audit.verdict.calibration import ChannelCalibration

pytest.importorskip("mujoco")


def _calibrate(path) -> list[ChannelCalibration]:
    from grf_audit.audit import load_trial
    from grf_audit.estimate.estimator import estimate
    from grf_audit.robot.model import RobotModel
    from grf_audit.verdict.residuals import ft_residuals, pressure_residuals
    from grf_audit.verdict.run import judge

    log, cfg = load_trial(path, None)
    est = estimate(log, cfg)
    chans = ft_residuals(est, RobotModel.from_config(cfg), est.total_mass_kg)
    chans += pressure_residuals(est, cfg, est.total_mass_kg)
    return judge(log, cfg, "centroidal", est, chans).calibration


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    """A healthy 10.6 s walk and one whose left ankle Fz drifts at 8 N/s from 3 s."""
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import sensor_offsets, simulate_trial

    d = tmp_path_factory.mktemp("calib")
    out = {}
    for name, seed, faults in (("healthy", 3, []), ("drift", 4, ["ft_left.fz:drift:8@3"])):
        res = simulate_trial(
            d / f"{name}.mcap", duration_s=10.6, seed=seed, faults=[parse_fault(f) for f in faults]
        )
        out[name] = (_calibrate(res.mcap_path), sensor_offsets(res.truth_path))
    return out


def test_healthy_offsets_inside_their_intervals(trials):
    cal, truth = trials["healthy"]
    assert len(cal) == 12
    for c in cal:
        assert c.offset_determined, c
        assert abs(c.offset - truth[c.sensor][c.channel]) <= c.offset_ci95, c
        if c.gain is not None:
            assert abs(c.gain - 1.0) <= c.gain_ci95, c
        assert c.drift is None and not c.needs_recalibration("centroidal"), c


def test_gains_the_estimate_cannot_pin_are_flagged(trials):
    """Fz's gain rests on the whole body's weight and is determined; a shear force's or a tipping moment's
    rests on a load the estimate follows to several per cent only: not determined, and said why."""
    cal, _ = trials["healthy"]
    by = {(c.sensor, c.channel): c for c in cal}
    for sensor in ("ft_left", "ft_right"):
        assert by[(sensor, "fz")].gain_determined and by[(sensor, "fz")].gain_ci95 < 0.01
        for ch in ("tx", "ty"):
            c = by[(sensor, ch)]
            assert c.gain is not None and not c.gain_determined and not c.determined
            assert "stance trust floor" in c.reason


def test_drift_rate_recovered(trials):
    cal, truth = trials["drift"]
    c = next(c for c in cal if (c.sensor, c.channel) == ("ft_left", "fz"))
    assert c.drift is not None and c.drift.rate_ci95 is not None
    assert abs(c.drift.rate - 8.0) <= c.drift.rate_ci95
    assert abs(c.drift.since_s - 3.0) <= c.drift.since_ci95
    assert abs(c.offset - truth["ft_left"]["fz"]) <= c.offset_ci95
    assert "drifting at +8" in (c.advice() or "")
    others = [x for x in cal if (x.sensor, x.channel) != ("ft_left", "fz")]
    assert all(x.drift is None for x in others)


def test_short_trial_is_undetermined(sim_trials):
    """The session's 4.5 s trial has two 2 s blocks: no interval, and the report says so."""
    cal = _calibrate(sim_trials["healthy"])
    assert cal and all(not c.offset_determined and "blocks" in (c.reason or "") for c in cal)
