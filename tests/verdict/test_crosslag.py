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


def test_lagging_ft_torque_beside_100hz_encoders_is_a_delay_on_that_channel(tmp_path):
    """A low-passed ty beside 100 Hz encoders, which the estimate-based search cannot judge: the array's My
    against the F/T's names the sensor's own ty, and nothing else is blamed."""
    found = _audit(tmp_path, "icub", ["ft_right.ty:delay:0.03@4"])
    others = [(s, f["channel"], f["type"]) for s, f in found if f["type"] != "crosstalk"]
    assert others == [("ft_right", "ty", "delay")], found
    (f,) = [f for s, f in found if f["type"] == "delay"]
    assert f["magnitude"] == pytest.approx(0.03, abs=0.006)
    assert 3.0 <= f["start_s"] <= 5.0
    assert 0.5 <= f["confidence"] <= 1.0


def _synthetic_foot(lag_point: int | None = None, lag_ft: int | None = None, lag_frames: int = 30):
    """A 1 kHz, 20 s foot with four corner points loaded by a 1 s gait, the F/T side their (Fz, Mx, My) with
    noise; point ``lag_point`` or the F/T's component ``lag_ft`` read ``lag_frames`` late from 5 s."""
    import numpy as np

    rng = np.random.default_rng(3)
    n = 20_000
    t = np.arange(n) * 1e-3
    xy = np.array([[0.12, 0.06], [0.12, -0.06], [-0.1, 0.06], [-0.1, -0.06]])
    cycle = t % 1.0
    stance = np.sin(np.pi * cycle / 0.6) * (cycle < 0.6)
    heel, toe = stance * np.clip(1 - cycle / 0.6, 0, 1), stance * np.clip(cycle / 0.6, 0, 1)
    weight_n = 300.0
    points = np.column_stack([toe, 0.8 * toe, heel, 1.2 * heel]) * weight_n / 2 + rng.normal(0, 1.0, (n, 4))
    to_wrench = np.column_stack([np.ones(4), xy[:, 1], -xy[:, 0]])
    ft = points @ to_wrench + rng.normal(0, [1.0, 0.05, 0.05], (n, 3))
    i0 = 5000
    if lag_point is not None:
        points[i0 + lag_frames :, lag_point] = points[i0 : n - lag_frames, lag_point].copy()
    if lag_ft is not None:
        ft[i0 + lag_frames :, lag_ft] = ft[i0 : n - lag_frames, lag_ft].copy()
    norm = np.array([weight_n, weight_n * np.ptp(xy[:, 1]) / 2, weight_n * np.ptp(xy[:, 0]) / 2])
    return (t * 1e9).astype(np.int64), points, to_wrench / norm, ft / norm


@pytest.mark.parametrize(
    ("lag_point", "lag_ft", "hypothesis"),
    [(None, None, None), (1, None, 1), (None, 0, 4), (None, 2, 6)],
)
def test_the_lagging_side_is_the_one_named(lag_point, lag_ft, hypothesis):
    """Hypotheses 0-3: a point; 4-6: the F/T's Fz, Mx, My. A healthy foot flags nothing; a lag is found on
    its own side from about its onset, with a confidence above the thresholds' 0.5."""
    from grf_audit.verdict.crosslag import PairLagCheck

    lags = PairLagCheck()._lags(*_synthetic_foot(lag_point, lag_ft))
    if hypothesis is None:
        assert lags == []
        return
    assert [(x.hypothesis, x.lag) for x in lags] == [(hypothesis, 30)]
    assert 4950 <= lags[0].first <= 5100
    assert 0.5 < lags[0].confidence <= 1.0


def test_a_weaker_lag_is_less_certain():
    """The confidence follows how much of the mismatch the lag removes: 20 ms of lag leaves less to remove
    than 40 ms (against a removed share raised so that neither saturates)."""
    from grf_audit.verdict.crosslag import PairLagCheck

    check = PairLagCheck(min_removed_share=0.02)
    (weak,) = check._lags(*_synthetic_foot(lag_point=1, lag_frames=20))
    (strong,) = check._lags(*_synthetic_foot(lag_point=1, lag_frames=40))
    assert 0.5 <= weak.confidence < strong.confidence


def test_the_channel_named_is_the_sensors_own():
    """Turned a quarter about its z axis, the sensor's tx and ty are the sole's My and Mx: a lag of the sole's
    Mx is the sensor's ty. A sensor tilted 45 degrees has no single channel behind Mx or My."""
    import numpy as np
    import pinocchio as pin

    from grf_audit.robot.config import FtSensorConfig
    from grf_audit.verdict.crosslag import lagging_channels

    sensor = FtSensorConfig(name="ft", topic="/ft", foot="left", frame="ft", sign=1.0)
    along = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.07]))
    assert lagging_channels(along, sensor) == ("fz", "tx", "ty")
    quarter = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, np.pi / 2), np.zeros(3))
    assert lagging_channels(quarter, sensor) == ("fz", "ty", "tx")
    tilted = pin.SE3(pin.rpy.rpyToMatrix(np.pi / 4, 0.0, np.pi / 4), np.zeros(3))
    assert lagging_channels(tilted, sensor)[1:] == (None, None)
