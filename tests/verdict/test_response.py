"""Sensor response identification (grf_audit.verdict.response): a first-order low-pass and a delay recovered
from synthetic signals, none found on a simulated trial (the simulator logs raw F/T), and iCub's filtered sole
wrenches (skipped without ../shared)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO, shared_path

from grf_audit.verdict.response import configured_response, identify_response, lowpass


def _walk_like(rate_hz: float, duration_s: float, seed: int):
    """A foot's vertical load: stance plateaus with steps and a wide-band ripple, the truth (n,) and the
    estimate of it (truth plus an estimator's wide-band error)."""
    rng = np.random.default_rng(seed)
    n = int(rate_hz * duration_s)
    t_ns = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    t = t_ns * 1e-9
    phase = (t % 1.2) / 1.2
    load = np.where(phase < 0.55, 300.0 + 60.0 * np.sin(2 * np.pi * phase / 0.55), 0.0)
    truth = load + 15.0 * np.sin(2 * np.pi * 3.3 * t) + 8.0 * np.sin(2 * np.pi * 7.1 * t + 1.0)
    estimate = truth + rng.normal(0.0, 12.0, n)
    return t_ns, truth, estimate, rng


@pytest.mark.parametrize(
    ("rate_hz", "cutoff_hz", "delay_s"), [(100.0, 3.0, 0.0), (100.0, 6.0, 0.03), (1000.0, 3.0, 0.012)]
)
def test_a_known_lowpass_and_delay_are_recovered(rate_hz: float, cutoff_hz: float, delay_s: float) -> None:
    t_ns, truth, estimate, rng = _walk_like(rate_hz, 12.0, 1)
    measured = lowpass(t_ns, truth, cutoff_hz, delay_s) + rng.normal(0.0, 1.0, truth.size) + 4.0  # an offset
    r = identify_response(t_ns, estimate, measured, np.ones(truth.size, dtype=bool))
    assert r.source == "identified" and r.order == 1
    assert r.lowpass_hz is not None and abs(r.lowpass_hz / cutoff_hz - 1.0) < 0.15
    assert abs(r.delay_s - delay_s) <= 0.004
    assert r.lowpass_range_hz is not None and r.lowpass_range_hz[0] <= r.lowpass_hz <= r.lowpass_range_hz[1]
    assert r.rms_with < 0.5 * r.rms_without  # the estimate's 12 N error, low-passed, against its raw spread


def test_a_raw_reading_has_no_response_and_a_pure_delay_is_only_a_delay() -> None:
    t_ns, truth, estimate, rng = _walk_like(1000.0, 10.0, 2)
    raw = truth + rng.normal(0.0, 1.0, truth.size)
    r = identify_response(t_ns, estimate, raw, np.ones(truth.size, dtype=bool))
    assert (r.source, r.lowpass_hz, r.order, r.delay_s) == ("none", None, 0, 0.0)
    # A clean estimate and a 40 ms lag: a delay, no filter.
    late = lowpass(t_ns, truth, None, 0.04) + rng.normal(0.0, 1.0, truth.size)
    d = identify_response(
        t_ns, truth + rng.normal(0.0, 1.0, truth.size), late, np.ones(truth.size, dtype=bool)
    )
    assert d.source == "identified" and d.lowpass_hz is None and abs(d.delay_s - 0.04) <= 0.002


def test_only_observable_frames_are_fitted() -> None:
    t_ns, truth, estimate, rng = _walk_like(100.0, 12.0, 3)
    measured = lowpass(t_ns, truth, 4.0)
    wrong = estimate.copy()
    hidden = np.zeros(truth.size, dtype=bool)
    hidden[200:400] = True
    wrong[hidden] += 500.0  # what the data cannot determine, e.g. a double-support split
    observable = ~hidden
    observable[400:440] = False  # and the filter's memory of it
    r = identify_response(t_ns, wrong, measured, observable)
    assert r.lowpass_hz is not None and abs(r.lowpass_hz / 4.0 - 1.0) < 0.15
    assert r.frames == observable.sum()


def test_lowpass_is_the_first_order_step_response_and_restarts_after_gaps() -> None:
    rate = 1000.0
    t_ns = np.arange(3000, dtype=np.int64) * 1_000_000
    step = np.where(np.arange(3000) >= 1000, 100.0, 0.0)
    y = lowpass(t_ns, step, 2.0)
    tau_s = 1.0 / (2 * np.pi * 2.0)
    t_after = (np.arange(3000) - 1000) / rate
    analog = 100.0 * (1.0 - np.exp(-(t_after + 0.5 / rate) / tau_s))  # the bilinear map: half a sample early
    np.testing.assert_allclose(
        y[1000:], analog[1000:], atol=0.3
    )  # the bilinear map: within 0.3 % of the step
    assert np.all(y[:1000] == 0.0)
    # Through a switch the filter runs on: a load that drops to zero decays, as the robot's own filter does.
    drop = lowpass(t_ns, 100.0 - step, 2.0)
    assert drop[1000 + round(tau_s * rate)] == pytest.approx(100.0 * np.exp(-1.0), abs=0.5)
    # A run of NaN and a stamp gap each restart it at the steady state of their first value.
    x = np.full(3000, 50.0)
    x[1500:1600] = np.nan
    x[1600:] = 80.0
    y = lowpass(t_ns, x, 2.0)
    assert np.all(np.isnan(y[1500:1600])) and np.allclose(y[1600:], 80.0)
    gapped = np.concatenate([t_ns[:1500], t_ns[1500:] + 2_000_000_000])
    z = lowpass(gapped, np.where(np.arange(3000) < 1500, 50.0, 80.0), 2.0)
    assert np.allclose(z, np.where(np.arange(3000) < 1500, 50.0, 80.0))
    # Two columns at once, and a delay.
    both = lowpass(t_ns, np.column_stack([step, 2 * step]), 2.0, 0.05)
    np.testing.assert_allclose(both[:, 1], 2 * both[:, 0])
    np.testing.assert_allclose(both[1050:, 0], y_ := lowpass(t_ns, step, 2.0)[1000:-50], atol=1e-9)
    assert y_.size == 1950


def test_a_configured_response_is_validated() -> None:
    r = configured_response(3.0, 0.01)
    assert (r.source, r.lowpass_hz, r.order, r.delay_s) == ("config", 3.0, 1, 0.01)
    assert r.to_json()["rms_with"] is None
    with pytest.raises(ValueError, match="lowpass_hz"):
        configured_response(0.0)


def _sole_channels(est):
    """Per F/T sensor: (foot, expected (n, 6), measured (n, 6)) in the sole frame."""
    return {
        s: (f, est.feet[f].wrench_sole, est.measured_ft_wrench_sole[s])
        for s, f in est.measured_ft_foot.items()
    }


def test_a_simulated_trial_has_no_response(sim_trials) -> None:
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate

    est = estimate(*load_trial(sim_trials["healthy"], None))
    for foot, expected, measured in _sole_channels(est).values():
        observable = est.feet[foot].observable
        assert identify_response(est.t_ns, expected, measured, observable).source == "none", foot
        for j in range(6):
            r = identify_response(est.t_ns, expected[:, j], measured[:, j], observable)
            assert r.source == "none", (foot, j, r)


@pytest.fixture(scope="module")
def icub_estimate():
    log_path = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate

    return estimate(*load_trial(log_path, REPO / "sample_logs" / "robots" / "icub.json", urdf=urdf))


def test_icub_sole_wrenches_are_lowpassed_near_3_hz(icub_estimate) -> None:
    """The logged soles are the robot's estimate through a ~3 Hz first-order low-pass (issue 14). The total
    load of both soles is compared on every frame; each sole alone only in its single support and swing."""
    est = icub_estimate
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    settled = t_s > 0.3
    weight = est.total_mass_kg * 9.81
    total_measured = sum(m[:, 2] for _, _, m in _sole_channels(est).values())
    total = identify_response(est.t_ns, est.total_force_world[:, 2], total_measured, settled)
    assert total.source == "identified" and total.lowpass_hz is not None
    assert 2.0 <= total.lowpass_hz <= 4.0  # measured 3.21 Hz, no delay
    assert total.delay_s <= 0.02
    assert total.rms_with < 0.75 * total.rms_without  # 8.1 N against 12.1 N (below 20 Hz)
    filtered = lowpass(est.t_ns, est.total_force_world[:, 2], total.lowpass_hz, total.delay_s)
    rms = lambda x: float(np.sqrt(np.nanmean(x[settled] ** 2)))  # noqa: E731
    assert rms(est.total_force_world[:, 2] - total_measured) > 0.09 * weight  # 10.8 % of the weight
    assert rms(filtered - total_measured) < 0.036 * weight  # 3.50 %
    for foot, expected, measured in _sole_channels(est).values():
        # One sole alone: its six channels share one filter (Fz alone: a flat cost, best 2.9 and 4.6 Hz).
        sole = identify_response(est.t_ns, expected, measured, est.feet[foot].observable & settled)
        assert sole.source == "identified" and sole.lowpass_hz is not None, foot
        assert 2.0 <= sole.lowpass_hz <= 4.0, foot  # measured 2.88 Hz (left), 3.58 Hz (right), no delay
        assert sole.delay_s <= 0.02, foot


@pytest.mark.parametrize("rows", [1001, 1000])  # np.median's odd and even middles
def test_the_channel_major_fit_is_the_plain_offset_fit(rows: int) -> None:
    from grf_audit.verdict.response import _interpolation, _offset_fit, _OffsetFit

    rng = np.random.default_rng(rows)
    n, c = 3 * rows, 3
    t_s = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, n))  # jittered stamps: fractional interpolation weights
    y = rng.normal(0.0, 5.0, (n, c)) + np.array([0.0, 40.0, -300.0])
    at = np.sort(rng.choice(t_s[20:], rows, replace=False)) - 0.0123
    lo, w = _interpolation(t_s, at)
    y_rows = y[lo] * (1.0 - w)[:, None] + y[lo + 1] * w[:, None]
    m = y_rows + rng.normal(0.0, 1.0, (rows, c)) + 7.0
    m[rng.choice(rows, rows // 20, replace=False)] += 200.0  # impacts the clip must bound
    clip = np.array([2.0, 3.0, 4.0])
    unit = clip / 3.0
    plain = _offset_fit(y_rows, m, clip, unit)
    fast = _OffsetFit(m, clip, unit)
    yc = np.ascontiguousarray(y.T)
    assert fast(yc, lo, w) == pytest.approx(plain, rel=1e-12)
    # Its buffers carry nothing from one fit to the next.
    scaled = fast(yc * 1.1, lo, w)  # (a shift would be the offset b: the same cost)
    assert scaled != pytest.approx(plain, rel=1e-6)
    assert fast(yc, lo, w) == pytest.approx(plain, rel=1e-12)
