"""Calibration estimates: a known offset and gain are recovered with honest intervals; a mass error in the
model shows as a common-mode ratio."""

import numpy as np
import pytest

from grf_audit.verdict.calibration import calibrate, mass_consistency
from grf_audit.verdict.residuals import ChannelResidual

W = 114 * 9.81


def _channel(offset: float, gain: float, seed: int = 0) -> ChannelResidual:
    rng = np.random.default_rng(seed)
    t_ns = np.arange(20_000, dtype=np.int64) * 1_000_000
    t = t_ns * 1e-9
    phase = (t % 0.8) / 0.8
    expected = np.where(phase < 0.6, W * (1 + 0.1 * np.sin(2 * np.pi * phase / 0.6)), 5.0)
    model_err = np.where(phase < 0.6, 0.01 * W * np.sin(4 * np.pi * phase / 0.6), 0.0)
    measured = offset + gain * (expected + model_err) + rng.normal(0, 0.5, t.size)
    stance, swing = phase < 0.55, (phase > 0.65) & (phase < 0.95)
    return ChannelResidual(
        "ft_right", "force_torque", "fz", "N", t_ns, measured, expected, measured - expected, swing, stance, W
    )


@pytest.mark.parametrize(("offset", "gain"), [(42.0, 1.0), (0.0, 1.1), (-20.0, 0.95)])
def test_offset_and_gain_recovered(offset, gain):
    (c,) = calibrate([_channel(offset, gain)], {})
    assert c.offset == pytest.approx(offset, abs=max(3 * c.offset_ci95, 2.0))
    assert c.gain == pytest.approx(gain, abs=max(3 * c.gain_ci95, 0.005))
    assert c.needs_recalibration("centroidal")


def test_healthy_channel_needs_no_recalibration():
    (c,) = calibrate([_channel(0.5, 1.0)], {})
    assert not c.needs_recalibration("centroidal")
    assert c.blocks >= 5


def test_fit_since_onset_describes_the_sensor_now():
    ch = _channel(0.0, 1.0)
    onset = int(ch.t_ns[10_000])
    m = ch.measured + np.where(ch.t_ns >= onset, 60.0, 0.0)
    ch2 = ChannelResidual(
        ch.sensor,
        ch.kind,
        ch.channel,
        ch.unit,
        ch.t_ns,
        m,
        ch.expected,
        m - ch.expected,
        ch.swing,
        ch.stance,
        ch.load_scale,
    )
    (c,) = calibrate([ch2], {("ft_right", "fz"): onset})
    assert c.offset == pytest.approx(60.0, abs=3.0) and c.from_s == pytest.approx(10.0)


def test_mass_ratio():
    t_ns = np.arange(20_000, dtype=np.int64) * 1_000_000
    est = W * (1 + 0.1 * np.sin(t_ns * 1e-9 * 8))
    m = mass_consistency(
        t_ns, 1.016 * est + np.random.default_rng(1).normal(0, 2, t_ns.size), est, np.ones(t_ns.size, bool)
    )
    assert m.ratio == pytest.approx(1.016, abs=0.001) and m.model_mass_off
    m = mass_consistency(t_ns, est, est, np.ones(t_ns.size, bool))
    assert not m.model_mass_off


def _with(ch: ChannelResidual, measured: np.ndarray) -> ChannelResidual:
    return ChannelResidual(
        ch.sensor,
        ch.kind,
        ch.channel,
        ch.unit,
        ch.t_ns,
        measured,
        ch.expected,
        measured - ch.expected,
        ch.swing,
        ch.stance,
        ch.load_scale,
    )


def test_stance_model_error_does_not_move_the_offset():
    """The estimate wrong by a constant 6 N in stance only (as on the shear channels): swing pins the offset,
    so the truth stays inside its interval, and the disagreement widens the interval as a systematic part."""
    ch = _channel(1.5, 1.0)
    m = ch.measured + np.where(ch.stance, -6.0, 0.0)
    (c,) = calibrate([_with(ch, m)], {})
    assert abs(c.offset - 1.5) <= c.offset_ci95
    assert c.offset_systematic > 0 and c.offset_ci95 > c.offset_statistical_ci95


def test_too_few_blocks_is_undetermined():
    ch = _channel(3.0, 1.0)
    short = ch.t_ns < 4_000_000_000  # 4 s: two blocks
    cut = ChannelResidual(
        ch.sensor,
        ch.kind,
        ch.channel,
        ch.unit,
        ch.t_ns[short],
        ch.measured[short],
        ch.expected[short],
        ch.residual[short],
        ch.swing[short],
        ch.stance[short],
        ch.load_scale,
    )
    (c,) = calibrate([cut], {})
    assert not c.offset_determined and not c.determined and "blocks" in c.reason
    assert not c.needs_recalibration("centroidal")


@pytest.mark.parametrize("rate", [4.0, -2.5])
def test_drift_rate_recovered_within_its_interval(rate):
    """A ramp from 6 s on: reported as a drift with its onset, the rate inside its 95 % interval, and the
    offset the level before the ramp."""
    ch = _channel(2.0, 1.0, seed=3)
    t = (ch.t_ns - ch.t_ns[0]) * 1e-9
    m = ch.measured + rate * np.maximum(t - 6.0, 0.0)
    (c,) = calibrate([_with(ch, m)], {("ft_right", "fz"): int(ch.t_ns[6_000])}, {("ft_right", "fz")})
    assert c.drift is not None and c.drift.rate_ci95 is not None
    assert abs(c.drift.rate - rate) <= c.drift.rate_ci95
    assert c.drift.since_s == pytest.approx(6.0, abs=0.3)
    assert abs(c.offset - 2.0) <= c.offset_ci95
    assert c.needs_recalibration("centroidal") and "drifting at" in c.advice()


def test_a_step_is_not_a_drift():
    """A bias that starts at 10 s is a step: no drift is reported for it, even without a finding."""
    ch = _channel(0.0, 1.0, seed=4)
    m = ch.measured + np.where(ch.t_ns >= ch.t_ns[10_000], 40.0, 0.0)
    (c,) = calibrate([_with(ch, m)], {})
    assert c.drift is None
