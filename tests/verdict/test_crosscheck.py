"""Pressure array against ankle F/T on the same foot: small faults below the estimate's trust floors are found,
and the estimate says which of the two sensors is wrong."""

import pytest

from grf_audit.audit import load_trial
from grf_audit.estimate.estimator import estimate
from grf_audit.robot.model import RobotModel
from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.crosscheck import add_cross_check, cross_check
from grf_audit.verdict.findings import DetectionContext
from grf_audit.verdict.residuals import ft_residuals, pressure_residuals


@pytest.fixture(scope="module")
def small_faults(tmp_path_factory):
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path_factory.mktemp("xc") / "small.mcap"
    faults = [parse_fault("ft_left.fz:bias:+13@2"), parse_fault("pressure_right.p2:bias:+14@2")]
    simulate_trial(log, duration_s=6.0, seed=8, faults=faults)
    return log


def test_cross_check_blames_the_right_sensor(small_faults):
    log, cfg = load_trial(small_faults, None)
    est = estimate(log, cfg)
    ctx = DetectionContext(log.start_ns, log.end_ns, "centroidal")
    extra = cross_check(est, cfg, ctx)
    assert {(f.sensor, f.channel) for f in extra} == {("ft_left", "fz"), ("pressure_right", "sum")}
    ft = next(f for f in extra if f.sensor == "ft_left")
    assert ft.type == "bias" and ft.magnitude == pytest.approx(13.0, rel=0.3) and 1.5 <= ft.start_s <= 3.0
    p = next(f for f in extra if f.sensor == "pressure_right")
    assert p.magnitude == pytest.approx(14.0, rel=0.3)
    # Merged with the per-sensor findings without repeating what they already say.
    chans = ft_residuals(est, RobotModel.from_config(cfg), est.total_mass_kg) + pressure_residuals(
        est, cfg, est.total_mass_kg
    )
    merged = add_cross_check(detect_all(chans, ctx), extra)
    assert len([f for f in merged if f.sensor == "ft_left" and f.channel == "fz"]) == 1


def test_healthy_sample_has_no_cross_check_finding():
    from conftest import SAMPLES

    log, cfg = load_trial(SAMPLES / "walk_healthy.mcap", None)
    est = estimate(log, cfg)
    assert cross_check(est, cfg, DetectionContext(log.start_ns, log.end_ns, "centroidal")) == []


def test_estimate_error_seen_by_both_sensors_is_not_a_sensor_fault(tmp_path):
    """A fast, long-step walk where the estimate errs for a moment on one foot (both of that foot's sensors
    disagree with it, and agree with each other): no sensor is blamed. With a real bias on the same trial,
    the sensor still is."""
    pytest.importorskip("mujoco")
    from grf_audit.audit import run_audit
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    gait = {"single_support_s": 0.45, "double_support_s": 0.15, "step_length_m": 0.2}
    log = tmp_path / "hard.mcap"
    simulate_trial(log, duration_s=10.6, seed=1120, gait=gait)
    assert run_audit(log, tmp_path / "o").report["verdict"] == {"faulty": [], "suspect": []}
    simulate_trial(log, duration_s=10.6, seed=1120, gait=gait, faults=[parse_fault("ft_right.tx:bias:-8@3")])
    report = run_audit(log, tmp_path / "o2").report
    assert report["verdict"]["faulty"] == ["ft_right"]


def test_spikes_both_sensors_of_a_foot_see_are_an_impact_not_a_fault():
    from conftest import SAMPLES

    from grf_audit.verdict.crosscheck import _drop_impacts, sensor_feet
    from grf_audit.verdict.findings import Finding

    _, cfg = load_trial(SAMPLES / "walk_healthy.mcap", None)
    ms = 1_000_000

    def spikes(sensor, channel, at_ms):
        return Finding(
            sensor, channel, "spikes", 7.0, 9.0, 100.0, "N", 0.7, "", spike_ns=tuple(a * ms for a in at_ms)
        )

    impact = [7000, 7001, 7002, 8500]  # a touchdown's burst and one more, on both sensors of the left foot
    glitches = [7100 + 250 * k for k in range(8)]  # the right F/T's own spikes; one falls on a right impact
    found = [
        spikes("ft_left", "fz", impact),
        spikes("pressure_left", "p2", [a + 2 for a in impact]),  # 2 ms apart: the same event
        spikes("ft_right", "fx", glitches),
        spikes("pressure_right", "p1", [7100, 7101, 7102, 9900]),  # three of its four frames are shared
        Finding("ft_left", "fx", "bias", 1.0, None, 30.0, "N", 1.0, ""),  # not spikes: untouched
    ]
    kept = _drop_impacts(found, sensor_feet(cfg))
    assert [(f.sensor, f.channel) for f in kept] == [("ft_right", "fx"), ("ft_left", "fx")]


def test_a_points_gain_is_named_from_its_foot_s_f_t_sensor(tmp_path):
    """Beside 100 Hz encoders on a fast gait the estimate cannot tell a pressure point's scale error from its
    own (the icub profile), but the array's sum against the ankle F/T follows that point's reading alone: the
    cross-check names the point and its factor, where it had said only "the sum is off"."""
    pytest.importorskip("mujoco")
    from grf_audit.audit import run_audit
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "gain.mcap"
    gait = {"single_support_s": 0.45, "double_support_s": 0.15}
    fault = parse_fault("pressure_right.p2:gain:0.7@4.82-8.23")
    simulate_trial(log, duration_s=10.6, seed=1010, faults=[fault], gait=gait, profile="icub")
    res = run_audit(log, tmp_path / "out", show_progress=False)
    mine = [f for s in res.report["sensors"] if s["sensor"] == "pressure_right" for f in s["findings"]]
    assert [(f["channel"], f["type"]) for f in mine] == [("p2", "gain")], mine
    assert mine[0]["magnitude"] == pytest.approx(0.7, abs=0.03)
