"""Whole audits of simulated trials whose faults were not among those the detectors were tuned on: one
explanation per fault, and the verdict a robotics engineer would give.

Each case came from a sweep over new seeds, gaits, channels, sizes and onsets (session notes): a pressure
point stuck at a reading it had also given before, a clip held through the standing at the end of a walk, a
slow drift that grew well past the stance trust floor, and a fast walk whose hard touchdown both sensors of
the foot see as spikes (an impact, not a fault) beside a real pressure-point bias, and a gain whose onset
inside a window left a short piece that fitted a steep drift."""

import pytest

from grf_audit.pipeline import run_audit

FAST = {"single_support_s": 0.45, "double_support_s": 0.15}
CASES = [
    # (seed, gait, fault, sensor, channel, the one finding's type, its onset (s) +- 0.15); 12 s trials
    (7016, None, "pressure_left.p2:stuck@5.4", "pressure_left", "p2", "stuck", 5.4),
    (7118, None, "ft_left.fz:saturation:400@3.3", "ft_left", "fz", "saturation", 3.5),
    (7209, None, "ft_right.fz:drift:-10@3.0", "ft_right", "fz", "drift", 3.3),
    (8003, FAST, "pressure_left.p3:bias:-35@4.0", "pressure_left", "p3", "bias", 4.15),
    (9008, None, "ft_right.fz:gain:1.35@6.38", "ft_right", "fz", "gain", 6.38),
]


@pytest.mark.parametrize(("seed", "gait", "fault", "sensor", "channel", "ftype", "onset"), CASES)
def test_one_fault_one_finding_and_a_faulty_sensor(
    tmp_path, seed, gait, fault, sensor, channel, ftype, onset
):
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "trial.mcap"
    simulate_trial(log, duration_s=12.0, seed=seed, faults=[parse_fault(fault)], gait=gait)
    res = run_audit(log, tmp_path / "out", show_progress=False)
    findings = [
        (s["sensor"], f["channel"], f["type"], f["start_s"])
        for s in res.report["sensors"]
        for f in s["findings"]
    ]
    assert [(s, c, t) for s, c, t, _ in findings] == [(sensor, channel, ftype)], findings
    assert findings[0][3] == pytest.approx(onset, abs=0.15)
    assert res.report["verdict"]["faulty"] == [sensor] and res.exit_code == 1
