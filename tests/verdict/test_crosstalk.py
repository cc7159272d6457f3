"""Cross-talk (issue 14): a shear channel's error proportional to its sensor's fz is found with its
coefficient and onset, and told apart from an offset (present in swing) and from a gain (following the
channel's own load) by the swing/stance contrast."""

import numpy as np
import pytest

from grf_audit.verdict.crosstalk import (
    CROSSTALK_MIN,
    biases_as_crosstalk,
    crosstalk_findings,
    explain_by_crosstalk,
    fit_crosstalk,
)
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual

RATE = 1000
DUR = 16.0
WEIGHT = 114 * 9.81


def _gait(seed: int):
    rng = np.random.default_rng(seed)
    t_ns = np.arange(int(DUR * RATE), dtype=np.int64) * 1_000_000 + 7_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    phase = (t % 1.0) / 1.0
    stance = phase < 0.55
    swing = (phase > 0.7) & (phase < 0.95)
    load = np.where(stance, WEIGHT * (1.0 + 0.1 * np.sin(2 * np.pi * phase / 0.55)), 0.0)
    fz = load + rng.normal(0, 1.0, t.size)
    fx_expected = np.where(stance, 0.15 * WEIGHT * np.sin(2 * np.pi * phase / 0.55 + 0.7), 0.0)
    # The estimate's own error on fx: slow, gait-correlated, a few newtons.
    fx_error = 4.0 * np.sin(2 * np.pi * t / 3.1) + rng.normal(0, 1.5, t.size)
    return t_ns, t, stance, swing, fz, fx_expected, fx_error


def _channels(t_ns, stance, swing, fz, fx_measured, fx_expected):
    def ch(name, measured, expected):
        return ChannelResidual(
            "ft_left",
            "force_torque",
            name,
            "N",
            t_ns,
            measured,
            expected,
            measured - expected,
            swing,
            stance,
            WEIGHT,
        )

    return ch("fx", fx_measured, fx_expected), ch("fz", fz, fz)


@pytest.mark.parametrize(
    ("k", "onset_s", "end_s"),
    [
        (0.1, None, None),
        (-0.06, 6.0, None),
        (0.04, 3.0, None),
        (0.08, 4.0, 10.0),
        # Over the trial's first half: searched onset first, its end read as an onset of the other sign.
        (-0.15, 3.0, 8.0),
        (0.12, 2.0, 9.0),
    ],
)
def test_crosstalk_is_found_with_its_coefficient_onset_and_end(k, onset_s, end_s):
    t_ns, t, stance, swing, fz, fx_e, err = _gait(3)
    on = (t >= (onset_s or 0.0)) & (t < (end_s or DUR + 1))
    fx_m = fx_e + err + np.where(on, k * fz, 0.0)
    fx, load = _channels(t_ns, stance, swing, fz, fx_m, fx_e)
    fit = fit_crosstalk(fx, load)
    assert fit is not None and fit.significant
    assert abs(fit.coefficient - k) <= max(fit.half_width, 0.005), fit
    ctx = DetectionContext(int(t_ns[0]), int(t_ns[-1]), "centroidal")
    (f,) = crosstalk_findings([fx, load], ctx)
    assert f.type == FindingType.CROSSTALK and f.channel == "fx" and f.unit == "N/N"
    assert f.magnitude == pytest.approx(k, abs=0.01)
    assert "cross-talk" in f.text and "recalibrate" in f.text
    if onset_s is None:
        assert f.start_s == 0.0  # there from the start
    else:
        assert abs(f.start_s - onset_s) <= 0.6, f
    if end_s is None:
        assert f.end_s is None
    else:
        assert f.end_s is not None and abs(f.end_s - end_s) <= 0.6, f


def test_an_offset_or_a_gain_is_not_crosstalk():
    t_ns, t, stance, swing, fz, fx_e, err = _gait(4)
    ctx = DetectionContext(int(t_ns[0]), int(t_ns[-1]), "centroidal")
    late_bias = np.where(t >= 5.0, -40.0, 0.0)  # an offset from 5 s on: read in swing as well
    for fx_m in (fx_e + err + 25.0, fx_e + err + 0.3 * fx_e, fx_e + err + late_bias):  # offsets; a gain
        fx, load = _channels(t_ns, stance, swing, fz, fx_m, fx_e)
        fit = fit_crosstalk(fx, load)
        assert fit is not None and abs(fit.coefficient) < CROSSTALK_MIN, fit
        assert crosstalk_findings([fx, load], ctx) == []


def test_healthy_shear_has_no_crosstalk():
    for seed in range(3):
        t_ns, t, stance, swing, fz, fx_e, err = _gait(10 + seed)
        fx, load = _channels(t_ns, stance, swing, fz, fx_e + err, fx_e)
        ctx = DetectionContext(int(t_ns[0]), int(t_ns[-1]), "centroidal")
        assert crosstalk_findings([fx, load], ctx) == []


def test_the_crosstalk_finding_replaces_its_symptoms_on_that_channel_only():
    def f(channel, ftype, start, end=None):
        return Finding("ft_left", channel, ftype, start, end, 1.0, "N", 1.0, "")

    xt = f("fx", FindingType.CROSSTALK, 0.0)
    found = [
        f("fx", FindingType.BIAS, 5.0, 8.0),
        f("fx", FindingType.GAIN, 9.0),
        f("fy", FindingType.BIAS, 5.0),
    ]
    found.append(f("fx", FindingType.STUCK, 3.0, 4.0))
    out = explain_by_crosstalk(found, [xt], 16.0)
    assert [(g.channel, g.type) for g in out] == [("fy", "bias"), ("fx", "stuck"), ("fx", "crosstalk")]


def test_a_crosstalk_inside_a_stuck_reading_is_its_symptom():
    """A shear channel stuck through a stance reads a share of the load it misses: a coupling fitted over the
    stuck span goes, the stuck reading stays; a coupling that outlasts it stays too."""

    def f(ftype, start, end=None):
        return Finding("ft_left", "fy", ftype, start, end, 1.0, "N", 1.0, "")

    stuck = f(FindingType.STUCK, 4.6, 6.1)
    inside = f(FindingType.CROSSTALK, 4.2, 6.1)
    assert explain_by_crosstalk([stuck], [inside], 10.6) == [stuck]
    longer = f(FindingType.CROSSTALK, 2.0)
    assert explain_by_crosstalk([stuck], [longer], 10.6) == [stuck, longer]


def test_a_crosstalk_and_a_gain_that_cancel_are_no_finding():
    # A lateral force follows the load in single support (an inverted pendulum's does): where a shear
    # channel's expected value is a share of fz, a fit can read a healthy channel as a cross-talk and a gain
    # that cancel. What the sensor would carry of the two together is what must exceed the floor.
    from grf_audit.verdict.crosstalk import CrosstalkFit, _load_following_error

    t_ns, t, stance, swing, fz, _, _ = _gait(3)
    fy_expected = 0.059 * fz  # the lateral load in stance, a share of the vertical one
    shear, load = _channels(t_ns, stance, swing, fz, fy_expected, fy_expected)
    cancelling = CrosstalkFit("ft_left", "fy", 0.036, 0.02, 0.0, 0.1, 0.39, int(t_ns[0]), t.size)
    assert _load_following_error(cancelling, shear, load) < 0.01 * WEIGHT
    alone = CrosstalkFit("ft_left", "fy", 0.036, 0.02, 0.0, 0.1, 1.0, int(t_ns[0]), t.size)
    assert _load_following_error(alone, shear, load) == pytest.approx(0.036 * np.median(fz[stance]), rel=0.02)


def test_an_onset_after_a_standing_start_is_split_off():
    # The robot stands for 1.5 s (nothing observable per foot), walks, and the cross-talk starts at 3 s: 1.2 s
    # of observable frames before it, too few for the 2 s the split once needed, enough for a stance and a
    # swing of each foot.
    t_ns, t, stance, swing, fz, fx_e, err = _gait(3)
    walking = t >= 1.5
    fx_m = fx_e + err + np.where(t >= 3.0, -0.1 * fz, 0.0)
    fx, load = _channels(t_ns, stance & walking, swing & walking, fz, fx_m, fx_e)
    fit = fit_crosstalk(fx, load)
    assert fit is not None and fit.significant
    assert fit.coefficient == pytest.approx(-0.1, abs=0.01)
    assert (fit.onset_ns - t_ns[0]) * 1e-9 == pytest.approx(3.0, abs=0.5)


def _late_coupling(kind: str):
    """A shear channel whose error over 12.6-14.9 s of 16 s is a coupling to fz (kind "crosstalk") or a
    constant (kind "bias"), and the bias finding the offset detector reads there."""
    t_ns, t, stance, swing, fz, fx_e, err = _gait(5)
    on = (t >= 12.6) & (t < 14.9)
    fault = 0.1 * fz if kind == "crosstalk" else np.full(t.size, 0.1 * WEIGHT)
    fx, load = _channels(t_ns, stance, swing, fz, fx_e + err + np.where(on, fault, 0.0), fx_e)
    ctx = DetectionContext(int(t_ns[0]), int(t_ns[-1]), "centroidal")
    bias = Finding("ft_left", "fx", FindingType.BIAS, 12.9, 14.7, 0.1 * WEIGHT, "N", 0.9, "")
    return fx, load, ctx, bias


def test_a_bias_that_follows_the_load_over_its_span_is_a_crosstalk():
    # A coupling that ends too near the trial's end for the trial-wide search reads as a bias of its stance
    # level: over the bias's span the residual follows fz and the swing frames read nothing.
    fx, load, ctx, bias = _late_coupling("crosstalk")
    (c,) = biases_as_crosstalk([bias], [], [fx, load], ctx)
    assert c.type == FindingType.CROSSTALK and (c.sensor, c.channel) == ("ft_left", "fx")
    assert c.magnitude == pytest.approx(0.1, abs=0.01)
    assert abs(c.magnitude - 0.1) <= c.ci95 + 0.005
    # Its span is the coupling's, not the bias's windows' (12.9-14.7 s): from 12.6 s, and ending between the
    # last loaded frame of the coupling (a stance ends at 14.55 s) and the next stance (15.0 s).
    assert abs(c.start_s - 12.6) <= 0.15, c
    assert c.end_s is not None and 14.5 <= c.end_s <= 15.05, c
    assert explain_by_crosstalk([bias], [c], 16.0) == [c]


def test_a_bias_present_in_swing_stays_a_bias():
    fx, load, ctx, bias = _late_coupling("bias")
    assert biases_as_crosstalk([bias], [], [fx, load], ctx) == []


def test_a_bias_under_a_crosstalk_finding_is_left_to_it():
    fx, load, ctx, bias = _late_coupling("crosstalk")
    xt = Finding("ft_left", "fx", FindingType.CROSSTALK, 12.0, None, 0.1, "N/N", 1.0, "")
    assert biases_as_crosstalk([bias], [xt], [fx, load], ctx) == []
