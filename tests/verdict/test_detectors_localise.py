"""Detectors on synthetic residual channels: scale errors the median view cannot see, pressure leaks, onsets
placed within a window, fault sizes at the edge of the thresholds, and the vectorised helpers against the
plain loops they replace."""

import numpy as np
import pytest
from scipy.ndimage import median_filter

from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.detectors.dropout import DropoutDetector
from grf_audit.verdict.detectors.noise import fast_values
from grf_audit.verdict.detectors.saturation import SaturationDetector
from grf_audit.verdict.detectors.windows import grouped_median, runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual

RATE = 1000
DUR = 12.0
WEIGHT = 114 * 9.81
TORQUE_SCALE = WEIGHT * 0.116


def _timeline():
    t_ns = np.arange(int(DUR * RATE), dtype=np.int64) * 1_000_000 + 5_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    phase = (t % 0.8) / 0.8
    stance = phase < 0.55
    swing = (phase > 0.7) & (phase < 0.95)
    return t_ns, t, phase, stance, swing


def _ch(sensor, kind, channel, unit, t_ns, measured, expected, swing, stance, scale):
    return ChannelResidual(
        sensor, kind, channel, unit, t_ns, measured, expected, measured - expected, swing, stance, scale
    )


def _ctx(t_ns, model="centroidal"):
    return DetectionContext(int(t_ns[0]), int(t_ns[-1]), model)


def _fz(seed=0):
    """An ankle Fz: body weight in stance, the foot's own weight (negative, small) in swing."""
    rng = np.random.default_rng(seed)
    t_ns, t, phase, stance, swing = _timeline()
    expected = np.where(phase < 0.625, WEIGHT * (1 + 0.03 * np.sin(2 * np.pi * phase / 0.625)), -20.0)
    measured = expected + 0.01 * WEIGHT * np.sin(2 * np.pi * t / 7.0) + rng.normal(0, 0.5, t.size)
    return t_ns, t, stance, swing, expected, measured


def test_scale_error_on_a_constant_load_is_one_gain_finding_across_swing():
    """In swing a scale error predicts almost nothing (the foot's own weight): its clean swing windows are no
    evidence that it ended, and the pieces are not bias findings."""
    t_ns, t, stance, swing, expected, measured = _fz()
    on = t >= 4.0
    m = np.where(on, measured + 0.15 * expected, measured)
    found = detect_all(
        [_ch("ft_right", "force_torque", "fz", "N", t_ns, m, expected, swing, stance, WEIGHT)], _ctx(t_ns)
    )
    assert [f.type for f in found] == ["gain"], found
    assert found[0].magnitude == pytest.approx(1.15, abs=0.01)
    assert abs(found[0].start_s - 4.0) < 0.3 and found[0].end_s is None


def _torque(seed=0):
    """A tipping torque: changes sign twice within each stance (a window's median residual averages out)."""
    rng = np.random.default_rng(seed)
    t_ns, t, phase, stance, swing = _timeline()
    expected = np.where(phase < 0.625, 50.0 * np.sin(4 * np.pi * phase / 0.625), 0.0)
    measured = expected + 0.5 * np.sin(2 * np.pi * t / 5.0) + rng.normal(0, 0.05, t.size)
    return t_ns, t, stance, swing, expected, measured


@pytest.mark.parametrize("factor", [1.3, 0.7])
def test_scale_error_on_a_torque_that_changes_sign_is_found(factor):
    t_ns, t, stance, swing, expected, measured = _torque(1)
    m = np.where(t >= 3.0, measured + (factor - 1.0) * expected, measured)
    ch = _ch("ft_left", "force_torque", "ty", "N*m", t_ns, m, expected, swing, stance, TORQUE_SCALE)
    found = detect_all([ch], _ctx(t_ns))
    assert [f.type for f in found] == ["gain"], found
    assert found[0].magnitude == pytest.approx(factor, abs=0.02)
    assert abs(found[0].start_s - 3.0) < 0.5


def test_healthy_torque_has_no_findings():
    t_ns, t, stance, swing, expected, measured = _torque(2)
    ch = _ch("ft_left", "force_torque", "ty", "N*m", t_ns, measured, expected, swing, stance, TORQUE_SCALE)
    assert detect_all([ch], _ctx(t_ns)) == []


def _points(seed=0):
    """Four pressure points: each carries a share of the load that moves heel to toe within a stance."""
    rng = np.random.default_rng(seed)
    t_ns, t, phase, stance, swing = _timeline()
    s = np.clip(phase / 0.625, 0.0, 1.0)
    load = np.where(phase < 0.625, WEIGHT, 0.0)
    shares = [0.5 * (1 - s), 0.5 * s, 0.5 * (1 - s), 0.5 * s]
    expected = [load * sh * (1 + 0.2 * k) / 1.3 for k, sh in enumerate(shares)]
    measured = [e + rng.normal(0, 1.0, t.size) for e in expected]
    return t_ns, t, stance, swing, expected, measured


def test_scale_error_over_most_of_the_trial_is_found_from_its_onset():
    """The fault changes from window to window with the load: the windows beyond the trust floor in a row are
    no part of the healthy spread that is to reveal them."""
    t_ns, t, stance, swing, expected, measured = _points(3)
    m = np.where(t >= 2.5, 0.7 * measured[1], measured[1])
    ch = _ch("pressure_left", "pressure", "p2", "N", t_ns, m, expected[1], swing, stance, WEIGHT)
    found = detect_all([ch], _ctx(t_ns))
    assert [f.type for f in found] == ["gain"], found
    assert abs(found[0].start_s - 2.5) < 0.6


def _array(measured, expected, t_ns, swing, stance):
    return [
        _ch("pressure_left", "pressure", f"p{k + 1}", "N", t_ns, m, e, swing, stance, WEIGHT)
        for k, (m, e) in enumerate(zip(measured, expected, strict=True))
    ]


def test_a_biased_pressure_point_is_not_a_clip():
    """In the air a point reads 0 (never negative): with an offset it repeats the offset's value, where the
    load is observed to be far below it, which a clip never does."""
    t_ns, t, stance, swing, expected, measured = _points(6)
    m = np.clip(measured[0], 0.0, None)
    m = np.round(m / 0.5) * 0.5 + np.where(t >= 4.0, 22.4, 0.0)
    ch = _ch("pressure_left", "pressure", "p1", "N", t_ns, m, expected[0], swing, stance, WEIGHT)
    assert SaturationDetector().detect(ch, _ctx(t_ns)) == []
    assert [f.type for f in detect_all([ch], _ctx(t_ns))] == ["bias"]


def _lagged(measured, t, lag, start, end=None):
    m = measured.copy()
    on = (t >= start) & (t < (end if end is not None else np.inf))
    m[lag:][on[lag:]] = measured[:-lag][on[lag:]]
    return m


# Onsets and ends in stance: in swing a torque carries no timing (the placement goes to the next stance).
@pytest.mark.parametrize("start,end", [(4.3, None), (3.3, 7.5)])
def test_delay_onset_and_end_are_placed_within_the_segment(start, end):
    t_ns, t, stance, swing, expected, measured = _torque(7)
    m = _lagged(measured, t, 25, start, end)
    ch = _ch("ft_left", "force_torque", "tx", "N*m", t_ns, m, expected, swing, stance, TORQUE_SCALE)
    found = [f for f in detect_all([ch], _ctx(t_ns)) if f.type == "delay"]
    assert len(found) == 1, found
    assert found[0].magnitude == pytest.approx(0.025, abs=0.002)
    assert abs(found[0].start_s - start) <= 0.25
    if end is None:
        assert found[0].end_s is None or found[0].end_s > DUR - 0.6
    else:
        assert found[0].end_s is not None and abs(found[0].end_s - end) <= 0.25


def test_delay_across_a_second_without_stance_is_one_finding():
    t_ns, t, stance, swing, expected, measured = _torque(8)
    stance = stance & ~((t >= 6.0) & (t < 7.0))  # nothing observable for a second (a long double support)
    m = _lagged(measured, t, 30, 3.0)
    ch = _ch("ft_left", "force_torque", "tx", "N*m", t_ns, m, expected, swing, stance, TORQUE_SCALE)
    found = [f for f in detect_all([ch], _ctx(t_ns)) if f.type == "delay"]
    assert len(found) == 1 and found[0].start_s < 3.5, found


def test_healthy_torque_has_no_delay():
    t_ns, t, stance, swing, expected, measured = _torque(9)
    ch = _ch("ft_left", "force_torque", "tx", "N*m", t_ns, measured, expected, swing, stance, TORQUE_SCALE)
    assert not [f for f in detect_all([ch], _ctx(t_ns)) if f.type == "delay"]


def test_stuck_onset_is_the_first_held_frame():
    t_ns, t, stance, swing, expected, measured = _fz(10)
    i = int(np.searchsorted(t, 4.23))
    m = measured.copy()
    m[i : i + 2500] = m[i]
    ch = _ch("ft_right", "force_torque", "fz", "N", t_ns, m, expected, swing, stance, WEIGHT)
    f = next(f for f in detect_all([ch], _ctx(t_ns)) if f.type == "stuck")
    assert f.start_s == pytest.approx(4.23, abs=0.002) and f.end_s == pytest.approx(6.729, abs=0.002)


def test_dropout_lasts_its_missing_frames():
    t_ns, t, stance, swing, expected, measured = _fz(11)
    m = measured.copy()
    m[3000:3050] = np.nan  # 50 frames at 1 kHz
    ch = _ch("ft_right", "force_torque", "fz", "N", t_ns, m, expected, swing, stance, WEIGHT)
    (f,) = DropoutDetector().detect(ch, _ctx(t_ns))
    assert f.magnitude == pytest.approx(0.05) and f.start_s == pytest.approx(3.0)


def test_noise_over_most_of_a_short_trial_is_found():
    t_ns, t, stance, swing, expected, measured = _fz(12)
    on = t >= 1.6
    m = measured + np.where(on, np.random.default_rng(1).normal(0, 0.015 * WEIGHT, t.size), 0.0)
    ch = _ch("ft_right", "force_torque", "fz", "N", t_ns, m, expected, swing, stance, WEIGHT)
    found = [f for f in detect_all([ch], _ctx(t_ns)) if f.type == "noise"]
    assert found and found[0].start_s < 2.5, found


# --- the vectorised helpers against the loops they replace ---


def test_fast_part_is_the_run_by_run_median_filter():
    rng = np.random.default_rng(13)
    r = rng.normal(0, 1, 5000)
    r[rng.random(5000) < 0.2] = np.nan  # runs of every length, single samples included
    want = np.full(r.shape, np.nan)
    for i0, i1 in runs(np.isfinite(r)):
        want[i0:i1] = r[i0:i1] - median_filter(r[i0:i1], size=9, mode="nearest")
    idx = np.flatnonzero(np.isfinite(r))
    np.testing.assert_array_equal(fast_values(r[idx], idx, 9), want[idx])


def test_grouped_median_is_numpy_median_per_group():
    rng = np.random.default_rng(14)
    groups = np.sort(rng.integers(0, 40, 3000))
    x = rng.normal(0, 1, 3000)
    got = grouped_median(x, groups, 45, 10)
    for g in range(45):
        sel = groups == g
        if sel.sum() >= 10:
            assert got[g] == np.median(x[sel])
        else:
            assert np.isnan(got[g])


def test_finding_is_unchanged_by_the_interface():
    # The report and the cross-check build findings positionally: the field order is part of the interface.
    f = Finding("s", "c", "bias", 1.0, None, 2.0, "N", 0.5, "t")
    assert (f.sensor, f.channel, f.type, f.start_s, f.end_s, f.magnitude, f.evidence) == (
        "s",
        "c",
        "bias",
        1.0,
        None,
        2.0,
        0.0,
    )
    assert f.type is FindingType.BIAS  # a bare string is taken for its type
    with pytest.raises(ValueError):
        Finding("s", "c", "offset", 1.0, None, 2.0, "N", 0.5, "t")
