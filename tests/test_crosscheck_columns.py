"""The verdict of a streaming audit (detectors, estimate-error filter, cross-checks, calibration) reads the
stored wrenches, point forces and total force one column at a time: a whole (n, k) array of the trial is never
loaded, and the verdict is the one the whole arrays in memory give."""

import pickle

import pytest
from conftest import SAMPLES

import grf_audit.audit as pipeline
from grf_audit.estimate.estimator import estimate
from grf_audit.io.store import ColumnStore
from grf_audit.robot.model import RobotModel
from grf_audit.verdict.residuals import FRAME_BLOCK, ft_residuals, pressure_residuals

WIDE = ("feet/", "ft/", "total_force_world")  # the store's (n, k) arrays


def test_verdict_reads_columns_only(tmp_path, monkeypatch):
    monkeypatch.setenv("GRF_AUDIT_PARALLEL", "0")  # the verdict in this process, where the probe sees it
    inside = []
    real_verdict, real_load, real_read = pipeline._verdict, ColumnStore.load, ColumnStore.read
    seen, calls = [], []

    def verdict(*args):
        inside.append(True)
        try:
            calls.append((args, real_verdict(*args)))
            return calls[-1][1]
        finally:
            inside.pop()

    def load(self, name, column=None):
        if inside and name.startswith(WIDE):
            assert column is not None, f"the verdict loaded all of {name}"
            seen.append(name)
        return real_load(self, name, column)

    def read(self, name, a, b, column=None):
        if inside and name.startswith(WIDE):
            assert column is not None or b - a <= FRAME_BLOCK, f"the verdict read all of {name}"
            seen.append(name)
        return real_read(self, name, a, b, column)

    monkeypatch.setattr(pipeline, "_verdict", verdict)
    monkeypatch.setattr(ColumnStore, "load", load)
    monkeypatch.setattr(ColumnStore, "read", read)
    # Nor a stacked pressure array (the mapping's loader is bound when the view is made).
    monkeypatch.setattr(pipeline, "_stack", lambda *a: pytest.fail("the verdict stacked a pressure array"))
    report = pipeline.run_audit(SAMPLES / "walk_ft_right_bias.mcap", tmp_path / "out").report
    assert report["verdict"]["faulty"] == ["ft_right"]
    # The Fz bias was judged against the foot's sensor pair (F/T and estimated wrench columns read), and
    # the mass check read each sensor's Fz and the total force's z.
    assert {"ft/ft_right/sole", "feet/right/wrench", "total_force_world"} <= set(seen)
    monkeypatch.undo()
    # The same verdict from the whole trial's estimates in memory (whole (n, k) arrays, strided columns).
    (((log, config, model, _, _), streamed),) = calls
    mem_log, _ = pipeline.load_trial(SAMPLES / "walk_ft_right_bias.mcap", None)
    est = estimate(mem_log, config, model=model)
    chans = ft_residuals(est, RobotModel.from_config(config), est.total_mass_kg) + pressure_residuals(
        est, config, est.total_mass_kg
    )
    before = pickle.dumps(est)
    monkeypatch.setenv("GRF_AUDIT_PARALLEL", "0")  # like with like (helpers' results are equal values, but
    # unpickled strings are distinct objects, which pickling the results again would show as other bytes)
    in_memory = real_verdict(log, config, model, est, chans)
    assert [pickle.dumps(part) for part in in_memory] == [pickle.dumps(part) for part in streamed]
    assert pickle.dumps(est) == before  # the verdict computes on columns of the estimates, never into them
