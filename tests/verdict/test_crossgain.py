"""A pressure point's gain against its foot's F/T sensor (verdict/crossgain.py): found beside a low-passed F/T
sensor and 100 Hz encoders, where neither the estimate nor the array's sum tells it."""

import numpy as np
import pytest

from grf_audit.audit import run_audit
from grf_audit.verdict.crossgain import PairGainCheck

N_FRAMES = 20_000  # 20 s at 1 kHz
ONSET, END = 5_000, 15_000  # frames


def _synthetic_foot(
    point_gain: tuple[int, float] | None = None,
    ft_gain: tuple[int, float] | None = None,
    point_bias: tuple[int, float] | None = None,
    moment_per_fz: float = 0.0,
):
    """A 1 kHz, 20 s foot with four corner points loaded by a 1 s gait, the F/T side their (Fz, Mx, My) with
    noise (normalised as the check normalises them). From ONSET to END: point j reads g times its load
    (``point_gain``), the F/T's component c reads g times its own (``ft_gain``), or point j reads b newtons
    more (``point_bias``). ``moment_per_fz``: the F/T's sole My reads this many N·m per newton of Fz over the
    whole trial (a shear error through the sensor's height above the sole)."""
    rng = np.random.default_rng(5)
    t = np.arange(N_FRAMES) * 1e-3
    xy = np.array([[0.12, 0.06], [0.12, -0.06], [-0.1, 0.06], [-0.1, -0.06]])
    cycle = t % 1.0
    stance = np.sin(np.pi * cycle / 0.6) * (cycle < 0.6)
    heel, toe = stance * np.clip(1 - cycle / 0.6, 0, 1), stance * np.clip(cycle / 0.6, 0, 1)
    weight_n = 300.0
    load = np.column_stack([toe, 0.8 * toe, heel, 1.2 * heel]) * weight_n / 2
    to_wrench = np.column_stack([np.ones(4), xy[:, 1], -xy[:, 0]])
    ft = load @ to_wrench + rng.normal(0, [1.0, 0.05, 0.05], (N_FRAMES, 3))
    ft[:, 2] += moment_per_fz * ft[:, 0]
    points = load + rng.normal(0, 1.0, load.shape)
    span = slice(ONSET, END)
    if point_gain is not None:
        j, g = point_gain
        points[span, j] *= g
    if point_bias is not None:
        j, b = point_bias
        points[span, j] += b
    if ft_gain is not None:
        c, g = ft_gain
        ft[span, c] *= g
    norm = np.array([weight_n, weight_n * np.ptp(xy[:, 1]) / 2, weight_n * np.ptp(xy[:, 0]) / 2])
    return (t * 1e9).astype(np.int64), points, to_wrench / norm, ft / norm


def test_a_healthy_foot_flags_nothing():
    assert PairGainCheck()._gains(*_synthetic_foot()) == []


@pytest.mark.parametrize(("point", "factor"), [(0, 1.3), (3, 0.8), (2, 1.3)])
def test_a_points_gain_is_found_on_that_point_with_its_factor_and_span(point, factor):
    (found,) = PairGainCheck()._gains(*_synthetic_foot(point_gain=(point, factor)))
    j, c, first, last, confidence = found
    assert j == point
    assert 1.0 / (1.0 - c) == pytest.approx(factor, abs=0.01)
    # The point is unloaded or barely loaded for about half of every cycle (ONSET and END fall in such a
    # stretch): a gain's end is anywhere in the stretch it leaves unread.
    assert ONSET - 500 <= first <= ONSET + 500
    assert END - 500 <= last <= END + 500
    assert 0.5 < confidence <= 1.0


@pytest.mark.parametrize("component", [0, 1, 2])
def test_an_ft_gain_is_not_put_on_a_point(component):
    """The F/T's own Fz, Mx or My gain makes the array's side and the F/T's differ by a share of the side: a
    hypothesis of its own, which the points' do not beat."""
    assert PairGainCheck()._gains(*_synthetic_foot(ft_gain=(component, 1.3))) == []


def test_neither_a_points_offset_nor_a_moment_following_fz_is_a_gain():
    """A constant on a point is an offset (removed per segment), and a moment following the foot's Fz is an F/T
    shear error seen through the sensor's height (the cross-talk stage's): neither is a point's gain."""
    check = PairGainCheck()
    assert check._gains(*_synthetic_foot(point_bias=(1, 40.0))) == []
    assert check._gains(*_synthetic_foot(moment_per_fz=0.01)) == []


def test_a_weaker_gain_is_less_certain():
    check = PairGainCheck(min_removed_share=0.03)
    (weak,) = check._gains(*_synthetic_foot(point_gain=(0, 1.25)))
    (strong,) = check._gains(*_synthetic_foot(point_gain=(0, 1.5)))
    assert 0.5 <= weak[4] < strong[4]


def test_a_points_gain_that_ends_beside_a_low_passed_ft_sensor_is_found(tmp_path):
    """The icub profile (F/T low-passed at 3 Hz, 100 Hz encoders, payload, Fx cross-talk): a toe point's ×1.3
    that ends mid-trial, which neither the estimate nor the array's sum against the F/T's Fz had found."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = tmp_path / "trial.mcap"
    fault = "pressure_left.p4:gain:1.3@3.5-7"
    simulate_trial(log, duration_s=10.0, seed=9007, faults=[parse_fault(fault)], profile="icub")
    report = run_audit(log, tmp_path / "out", show_progress=False).report
    found = [(s["sensor"], f) for s in report["sensors"] for f in s["findings"] if f["type"] != "crosstalk"]
    assert [(s, f["channel"], f["type"]) for s, f in found] == [("pressure_left", "p4", "gain")], found
    (f,) = [f for _, f in found]
    assert f["magnitude"] == pytest.approx(1.3, abs=0.05)
    assert 3.0 <= f["start_s"] <= 4.5
    assert f["end_s"] is not None and 6.0 <= f["end_s"] <= 7.5
