"""The verdict of a streaming audit (detectors, estimate-error filter, cross-checks, calibration) reads the
trial's estimates mapped from the column store, and is the one the whole arrays in memory give."""

import pickle

from conftest import SAMPLES

import grf_audit.audit as audit
from grf_audit.estimate.estimator import estimate
from grf_audit.robot.model import RobotModel
from grf_audit.verdict.residuals import ft_residuals, pressure_residuals
from grf_audit.verdict.run import judge


def test_stored_verdict_is_the_in_memory_one(tmp_path, monkeypatch):
    calls = []

    def judging(*args):
        calls.append((args[:3], judge(*args)))
        return calls[-1][1]

    monkeypatch.setattr(audit, "judge", judging)
    report = audit.run_audit(SAMPLES / "walk_ft_right_bias.mcap", tmp_path / "out").report
    assert report["verdict"]["faulty"] == ["ft_right"]
    monkeypatch.undo()
    (((log, config, model), streamed),) = calls
    mem_log, _ = audit.load_trial(SAMPLES / "walk_ft_right_bias.mcap", None)
    est = estimate(mem_log, config, model=model)
    chans = ft_residuals(est, RobotModel.from_config(config), est.total_mass_kg) + pressure_residuals(
        est, config, est.total_mass_kg
    )
    before = pickle.dumps(est)
    in_memory = judge(mem_log, config, model, est, chans)  # its streams give the quiet frames
    assert pickle.dumps(in_memory) == pickle.dumps(streamed)
    assert any(f.sensor == "ft_right" and f.type == "bias" for f in in_memory.findings)
    assert pickle.dumps(est) == before  # the verdict computes on columns of the estimates, never into them
