"""A log with recoverable defects audits to the end and reports them as findings, not crashes."""

import pytest

from grf_audit.audit import run_audit
from grf_audit.report.build import validate_report


def test_gap_in_a_force_sensor_is_a_stream_issue_and_a_dropout(tmp_path):
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "gap.mcap"
    simulate_trial(log, duration_s=4.5, seed=5, faults=[parse_fault("ft_left:dropout@2.0-2.6")])
    res = run_audit(log, tmp_path / "out")
    validate_report(res.report)
    gaps = [i for i in res.report["stream_issues"] if i["topic"] == "/ft/left" and i["kind"] == "gap"]
    assert gaps and gaps[0]["start_s"] == pytest.approx(2.0, abs=0.01)
    ft = next(s for s in res.report["sensors"] if s["sensor"] == "ft_left")
    drop = [f for f in ft["findings"] if f["type"] == "dropout"]
    assert drop and drop[0]["channel"] == "all" and drop[0]["start_s"] == pytest.approx(2.0, abs=0.01)
    assert res.exit_code == 1
    assert "stream /ft/left: gap" in res.summary
