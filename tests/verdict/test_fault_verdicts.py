"""Whole audits of simulated trials whose faults were not among those the detectors were tuned on: one
explanation per fault, and the verdict a robotics engineer would give.

Each case came from a sweep over new seeds, gaits, channels, sizes and onsets (session notes): a pressure
point stuck at a reading it had also given before, a clip held through the standing at the end of a walk, a
slow drift that grew well past the stance trust floor, and a fast walk whose hard touchdown both sensors of
the foot see as spikes (an impact, not a fault) beside a real pressure-point bias, and a gain whose onset
inside a window left a short piece that fitted a steep drift; on longer walks, a pressure point's lag that
leaked onto another point, and a pressure point's noise split around a pause."""

import pytest

from grf_audit.audit import run_audit

FAST = {"single_support_s": 0.45, "double_support_s": 0.15}
CASES = [
    # (seed, gait, fault, sensor, channel, the one finding's type, its onset (s) +- 0.15[, duration s: 12])
    (7016, None, "pressure_left.p2:stuck@5.4", "pressure_left", "p2", "stuck", 5.4),
    (7118, None, "ft_left.fz:saturation:400@3.3", "ft_left", "fz", "saturation", 3.5),
    (7209, None, "ft_right.fz:drift:-10@3.0", "ft_right", "fz", "drift", 3.3),
    (8003, FAST, "pressure_left.p3:bias:-35@4.0", "pressure_left", "p3", "bias", 4.15),
    (9008, None, "ft_right.fz:gain:1.35@6.38", "ft_right", "fz", "gain", 6.38),
    # a bias from the first frame: plain in swing, only "suspect" while stance windows set its confidence
    (9710, None, "ft_left.fz:bias:60", "ft_left", "fz", "bias", 0.6),
    # 20 s walks with a turn and a pause: a late point's lag leaked, shorter, onto another point; a pressure
    # point's noise was split in two around a pause, with "spikes" between. The lag's onset is placed at 4.62 s
    # since each stretch of frames has its own offset in the onset search (5.0 s before).
    (9001, None, "pressure_left.p2:delay:0.03@4.7", "pressure_left", "p2", "delay", 4.7, 20.0),
    (9018, None, "pressure_left.p1:noise:25.0@2.1", "pressure_left", "p1", "noise", 2.5, 20.0),
    # a 0.2 s lag from the first frame, beyond the fine lag search: it had read as a clip at 539 N and spikes
    (5, None, "ft_right.fz:delay:0.2", "ft_right", "fz", "delay", 0.2),
    # a 0.2 s My lag from 5 s: found on the determined frames from 5.4 s and on every frame from 7.9 s, where a
    # segment with few determined frames broke the run; the two are one finding
    (2037, None, "ft_right.ty:delay:0.2@5.0", "ft_right", "ty", "delay", 5.41, 10.6),
    # a stuck My, which a gross lag had also been fitted to (the shifted estimate's spread over other frames)
    (9002, None, "ft_right.ty:stuck@5.58", "ft_right", "ty", "stuck", 5.58),
]


@pytest.mark.parametrize("case", CASES, ids=[c[2] for c in CASES])
def test_one_fault_one_finding_and_a_faulty_sensor(tmp_path, case):
    seed, gait, fault, sensor, channel, ftype, onset, *duration = case
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "trial.mcap"
    simulate_trial(log, duration_s=(duration or [12.0])[0], seed=seed, faults=[parse_fault(fault)], gait=gait)
    res = run_audit(log, tmp_path / "out", show_progress=False)
    findings = [
        (s["sensor"], f["channel"], f["type"], f["start_s"])
        for s in res.report["sensors"]
        for f in s["findings"]
    ]
    assert [(s, c, t) for s, c, t, _ in findings] == [(sensor, channel, ftype)], findings
    # A noise onset is placed at its window (0.5 s), within a second where the first windows are stance only.
    assert findings[0][3] == pytest.approx(onset, abs=0.15 if ftype != "noise" else 1.0)
    assert res.report["verdict"]["faulty"] == [sensor] and res.exit_code == 1
