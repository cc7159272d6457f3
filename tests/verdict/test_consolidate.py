"""The verdict's clean-ups across detectors and channels: one explanation per fault (a stuck reading or a clip,
a dropout of a whole sensor, a clip at both ends of the range) and a pressure point's fault told from its
leaks onto the other points, whether the channels' residuals are held or read again."""

import numpy as np
import pytest
from test_detectors import WEIGHT, _channel, _ctx, _gait
from test_detectors_localise import _array, _points
from test_detectors_localise import _ctx as _ctx_centroidal

from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.residuals import ChannelResidual


def test_dropout_of_a_whole_sensor_is_one_finding():
    t_ns, t, stance, swing, expected, measured = _gait(6)
    m = measured.copy()
    m[(t >= 4.0) & (t < 5.0)] = np.nan
    chans = [
        ChannelResidual(
            "ft_left", "force_torque", c, "N", t_ns, m, expected, m - expected, swing, stance, WEIGHT
        )
        for c in ("fx", "fy", "fz", "tx", "ty", "tz")
    ]
    found = detect_all(chans, _ctx(t_ns))
    assert [(f.channel, f.type) for f in found] == [("all", "dropout")]
    assert found[0].start_s == pytest.approx(4.0, abs=0.01) and found[0].end_s == pytest.approx(5.0, abs=0.01)


def test_a_stuck_reading_is_not_also_taken_for_a_clip():
    # Stuck from about 4 s at a reading below most of the stance load (the estimate goes beyond it, as it
    # would beyond a clip); a quantised sensor had read that exact value a few times before.
    t_ns, t, stance, swing, expected, measured = _gait(11)
    i_on = np.flatnonzero((t >= 4.0) & (np.abs(measured - 0.9 * WEIGHT) < 0.02 * WEIGHT))[0]
    on = np.arange(t.size) >= i_on
    m = measured.copy()
    value = m[i_on]
    m[on] = value
    near = np.flatnonzero(~on & (np.abs(m - value) < 2.0))
    assert near.size >= 3
    m[near[:: max(1, near.size // 3)][:3]] = value  # earlier readings within 2 N of it, spread out
    found = detect_all([_channel(t_ns, stance, swing, expected, m)], _ctx(t_ns))
    assert [f.type for f in found] == ["stuck"], [(f.type, f.start_s) for f in found]
    assert found[0].start_s == pytest.approx(t[i_on], abs=0.001)


def test_a_clip_held_through_a_long_steady_load_is_one_saturation():
    # The robot stands on the foot for the last 4 s (a steady load above the clip): the clipped reading is
    # constant there, which alone would read as stuck.
    t_ns, t, stance, swing, expected, measured = _gait(12)
    standing = t >= 8.0
    e = np.where(standing, 1.05 * WEIGHT + 20.0 * np.sin(2 * np.pi * 0.5 * t), expected)
    m = np.where(standing, e + np.random.default_rng(1).normal(0, 0.5, t.size), measured)
    stance, swing = stance | standing, swing & ~standing
    m = np.minimum(m, 900.0)
    found = detect_all([_channel(t_ns, stance, swing, e, m)], _ctx(t_ns))
    assert [f.type for f in found] == ["saturation"], [(f.type, f.start_s) for f in found]
    assert found[0].magnitude == 900.0


def test_a_clip_at_both_ends_of_the_range_is_one_finding():
    # A tipping torque's load changes sign; the sensor clips it at +-L from 4 s (one fault, its range).
    t_ns, t, stance, swing, _, _ = _gait(14)
    e = 0.3 * WEIGHT * np.sin(2 * np.pi * t / 0.8)
    m = e + np.random.default_rng(2).normal(0, 0.5, t.size)
    level = 0.2 * WEIGHT
    m = np.where(t >= 4.0, np.clip(m, -level, level), m)
    found = detect_all([_channel(t_ns, stance | swing, np.zeros_like(swing), e, m)], _ctx(t_ns))
    assert [f.type for f in found] == ["saturation"], [(f.type, f.start_s, f.magnitude) for f in found]
    assert found[0].magnitude == pytest.approx(level) and 4.0 <= found[0].start_s <= 4.3


def _tipping_torque(clip_everywhere: bool):
    """A tipping torque at 100 Hz that peaks at each contact change, where the estimate cannot split the load
    between the feet: it misses 80 % of the peak on three steps in four, 10 % on the fourth. From 4 s the
    reading is clipped at half the peak (``clip_everywhere``), or held at that value on the first frames past
    it while every fourth step still reads its top (a reading that repeats one value but exceeds it)."""
    rate, scale = 100, 0.1 * WEIGHT  # body weight x half a foot length
    t_ns = np.arange(int(12.0 * rate), dtype=np.int64) * 10_000_000 + 5_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    step, phase = np.floor(t / 0.8).astype(int), (t % 0.8) / 0.8
    stance, swing = phase < 0.55, (phase > 0.7) & (phase < 0.95)
    peak = 0.4 * scale
    bump = np.exp(-0.5 * ((phase - 0.62) / 0.04) ** 2)
    truth = peak * bump + 0.05 * scale * np.sin(2 * np.pi * phase) * stance
    missed = np.where(step % 4 == 3, 0.1, 0.8)
    expected = truth - missed * peak * bump
    m = truth + np.random.default_rng(3).normal(0, 0.002 * scale, t.size)
    level = 0.5 * peak
    clipped = (t >= 4.0) & (m > level)
    if not clip_everywhere:
        clipped &= (step % 4 != 3) | (np.abs(phase - 0.62) > 0.015)
    m = np.where(clipped, level, m)
    ch = ChannelResidual(
        "ft_left", "force_torque", "tx", "N*m", t_ns, m, expected, m - expected, swing, stance, scale
    )
    return ch, level, _ctx(t_ns)


def test_a_flat_top_the_estimate_goes_beyond_only_at_some_steps_is_a_clip():
    # The estimate is beyond the level on fewer than 30 % of the readings at it (the steps it misses most
    # of): the flat top, reached at every step and never exceeded while clipped, tells the clip.
    ch, level, ctx = _tipping_torque(clip_everywhere=True)
    found = detect_all([ch], ctx)
    assert [f.type for f in found] == ["saturation"], [(f.type, f.start_s, f.magnitude) for f in found]
    assert found[0].magnitude == pytest.approx(level) and 4.0 <= found[0].start_s <= 4.8


def test_a_repeated_value_the_reading_exceeds_is_no_flat_top():
    # The same repeated value, but every fourth step reads beyond it: no clip's flat top, and the estimate
    # is beyond it on too few of the readings at it to say more.
    ch, _, ctx = _tipping_torque(clip_everywhere=False)
    assert not any(f.type == "saturation" for f in detect_all([ch], ctx))


def test_a_clip_at_both_ends_too_short_for_either_alone_is_one_finding():
    # A tipping torque that peaks at +P at one contact change and -P at the other, where the estimate misses
    # most of the peak but on one step in four; clipped at +-P/2 for the last 2.5 s: each end reads its level
    # fewer times than a pile-up, both ends together more.
    rate, scale = 100, 0.1 * WEIGHT
    t_ns = np.arange(int(12.0 * rate), dtype=np.int64) * 10_000_000 + 5_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    step, phase = np.floor(t / 0.8).astype(int), (t % 0.8) / 0.8
    stance, swing = (phase > 0.2) & (phase < 0.55), (phase > 0.7) & (phase < 0.95)
    peak = 0.4 * scale
    bump = np.exp(-0.5 * ((phase - 0.62) / 0.03) ** 2) - np.exp(-0.5 * ((phase - 0.12) / 0.03) ** 2)
    truth = peak * bump
    expected = truth - np.where(step % 4 == 0, 0.1, 0.8) * truth
    m = truth + np.random.default_rng(4).normal(0, 0.002 * scale, t.size)
    level = 0.5 * peak
    m = np.where(t >= 9.5, np.clip(m, -level, level), m)
    assert 3 <= (m == level).sum() < 20 and 3 <= (m == -level).sum() < 20 <= (np.abs(m) == level).sum()
    ch = ChannelResidual(
        "ft_left", "force_torque", "ty", "N*m", t_ns, m, expected, m - expected, swing, stance, scale
    )
    found = detect_all([ch], _ctx(t_ns))
    assert [f.type for f in found] == ["saturation"], [(f.type, f.start_s, f.magnitude) for f in found]
    assert found[0].magnitude == pytest.approx(level) and 9.5 <= found[0].start_s <= 10.3


def test_a_points_leak_onto_another_point_is_not_a_finding():
    """A third of a point's fault shows on the others' observable residuals in stance, none in swing."""
    t_ns, t, stance, swing, expected, measured = _points(4)
    m = [x.copy() for x in measured]
    fault = np.where(t >= 3.0, 0.4 * expected[1], 0.0)
    m[1] = m[1] + fault
    m[0] = m[0] + np.where(stance, fault / 3.0, 0.0)  # the leak: measured - expected carries it in stance
    found = detect_all(_array(m, expected, t_ns, swing, stance), _ctx_centroidal(t_ns))
    assert [(f.channel, f.type) for f in found] == [("p2", "gain")], found


def test_two_faulty_points_are_both_reported():
    """A bias shows in swing, where each point is compared directly: not a leak."""
    t_ns, t, stance, swing, expected, measured = _points(5)
    m = [x.copy() for x in measured]
    fault = np.where(t >= 3.0, 0.4 * expected[1], 0.0)
    m[1] = m[1] + fault
    m[0] = m[0] + np.where(stance, fault / 3.0, 0.0) + np.where(t >= 3.0, 60.0, 0.0)
    found = detect_all(_array(m, expected, t_ns, swing, stance), _ctx_centroidal(t_ns))
    assert {(f.channel, f.type) for f in found} == {("p1", "bias"), ("p2", "gain")}, found


class _Reread:
    """Channels read by position, a fresh copy each time (as the stored channels of a streaming audit)."""

    def __init__(self, chans):
        self.chans, self.read_at = chans, []

    def __len__(self):
        return len(self.chans)

    def __getitem__(self, i):
        self.read_at.append(i)
        c = self.chans[i]
        return ChannelResidual(
            c.sensor,
            c.kind,
            c.channel,
            c.unit,
            c.t_ns,
            c.measured.copy(),
            c.expected.copy(),
            c.residual.copy(),
            c.swing,
            c.stance,
            c.load_scale,
        )


def test_leak_test_reads_the_sequence_again_with_the_same_verdict():
    """A third of one point's gain error leaks onto another point, large enough to be flagged there: the leak
    test drops that finding on residuals read again from the channel sequence (a fresh copy each time, as a
    streaming audit's stored channels), as on channels held in a list."""
    t_ns, t, stance, swing, expected, measured = _points(4)
    m = [x.copy() for x in measured]
    fault = np.where(t >= 3.0, 1.2 * expected[1], 0.0)
    m[1] = m[1] + fault
    m[0] = m[0] + np.where(stance, fault / 3.0, 0.0)
    chans = _array(m, expected, t_ns, swing, stance)
    ctx = _ctx_centroidal(t_ns)
    held = detect_all(chans, ctx)
    seq = _Reread(chans)
    assert detect_all(seq, ctx) == held
    assert [(f.channel, f.type) for f in held] == [("p2", "gain")]
    assert len(seq.read_at) > len(chans)  # p1's finding was judged a leak on residuals read again
    assert set(seq.read_at[len(chans) :]) == {0, 1}  # read again: only the leak test's channels, p1 and p2


def test_a_late_leak_beside_slow_encoders_is_still_a_leak():
    """A point's drift leaks onto another point in stance, growing until it is flagged there late in the
    trial, when the robot is mostly in double support: on a 100 Hz timeline the two findings overlap on a few
    dozen single-support frames (30 here), which the leak share is fitted on, as on a 1 kHz one."""
    from grf_audit.verdict.consolidate import _keep_dominant
    from grf_audit.verdict.findings import Finding

    rng = np.random.default_rng(3)
    t_ns = np.arange(1200, dtype=np.int64) * 10_000_000 + 5_000_000_000  # 12 s at 100 Hz
    t = (t_ns - t_ns[0]) * 1e-9
    phase = (t % 0.8) / 0.8
    walking = t < 10.0
    stance = np.where(walking, phase < 0.5, (t % 0.5) < 0.1)  # then mostly double support
    swing = walking & (phase > 0.7) & (phase < 0.95)
    drift = np.where(t >= 4.2, -30.0 * (t - 4.2), 0.0)  # p3's own residual, N
    res3 = np.where(stance | swing, drift, np.nan) + rng.normal(0, 5.0, t.size)
    res2 = np.where(stance, -drift / 3.0 + rng.normal(0, 15.0, t.size), rng.normal(0, 2.0, t.size))
    zero = np.zeros_like(t)
    chans = {
        c: ChannelResidual("pressure_left", "pressure", c, "N", t_ns, r, zero, r, swing, stance, WEIGHT)
        for c, r in (("p2", res2), ("p3", res3))
    }
    on = t >= 10.26
    assert 20 <= (on & stance).sum() < 50
    p3 = Finding("pressure_left", "p3", "drift", 4.2, None, -30.0, "N/s", 1.0, "", evidence=120.0)
    p2 = Finding("pressure_left", "p2", "bias", 10.26, None, 85.0, "N", 0.5, "", evidence=80.0)
    kept = _keep_dominant([p3, p2], lambda s, c: chans[c], _ctx_centroidal(t_ns))
    assert kept == [p3]


class _Fixed:
    """A stand-in detector that returns the findings it was given (the consolidation rules alone)."""

    def __init__(self, findings):
        self.findings = findings

    def detect(self, ch, ctx):
        return list(self.findings)


@pytest.mark.parametrize(
    ("offset", "lag", "kept"),
    [
        # A drift over 6 s with a 1.8 s "lag" inside it (a ramp on a low-passed reading fits a shift): the
        # drift is the fault, the lag its symptom.
        (("drift", 4.6, None), ("delay", 6.3, 8.2), "drift"),
        # A lag from 3 s with a bias inside it: the lag is the cause, the bias its symptom.
        (("bias", 4.0, 7.0), ("delay", 3.0, None), "delay"),
    ],
)
def test_a_lag_and_an_offset_on_one_channel_keep_the_longer_cause(offset, lag, kept):
    from grf_audit.verdict.consolidate import channel_findings
    from grf_audit.verdict.findings import Finding

    t_ns, t, stance, swing, expected, measured = _gait(6)
    ch = _channel(t_ns, stance, swing, expected, measured)
    found = [
        Finding(
            ch.sensor, ch.channel, typ, a, b, 0.025 if typ == "delay" else 1.0, "N", 1.0, typ, evidence=10.0
        )
        for typ, a, b in (offset, lag)
    ]
    res = channel_findings(ch, _ctx(t_ns), detectors=[_Fixed(found)])
    assert [f.type for f in res.findings] == [kept]


def test_a_gross_lag_is_the_cause_of_the_clip_spikes_and_offsets_it_leaves():
    # A 0.2 s Fz lag from the start (seed 5, ideal profile) had read as a clip at 539 N and spikes: a lag this
    # long leaves errors of the load's own size at every contact change. A stuck stretch is no symptom of it.
    from grf_audit.verdict.consolidate import GROSS_LAG_S, channel_findings
    from grf_audit.verdict.findings import Finding

    t_ns, t, stance, swing, expected, measured = _gait(6)
    ch = _channel(t_ns, stance, swing, expected, measured)
    lag = Finding(ch.sensor, ch.channel, "delay", 0.6, None, 0.2, "s", 0.8, "delay", evidence=300.0)
    others = [
        Finding(ch.sensor, ch.channel, typ, a, b, 50.0, "N", 0.9, typ, evidence=100.0)
        for typ, a, b in (("saturation", 0.0, None), ("spikes", 2.3, 10.0), ("bias", 4.0, 7.0))
    ]
    stuck = Finding(ch.sensor, ch.channel, "stuck", 3.0, 4.5, 50.0, "N", 0.9, "stuck", evidence=100.0)
    res = channel_findings(ch, _ctx(t_ns), detectors=[_Fixed([lag, *others, stuck])])
    assert sorted(f.type for f in res.findings) == ["delay", "stuck"]
    # A lag within the fine search's range keeps the old precedence: over a stuck stretch it is its symptom.
    short = Finding(
        ch.sensor, ch.channel, "delay", 3.2, None, GROSS_LAG_S / 2, "s", 0.8, "delay", evidence=9.0
    )
    res = channel_findings(ch, _ctx(t_ns), detectors=[_Fixed([short, stuck])])
    assert [f.type for f in res.findings] == ["stuck"]


@pytest.mark.parametrize("cause", ["saturation", "stuck", "dropout"])
def test_a_lag_over_a_held_or_missing_stretch_is_its_symptom(cause):
    # A flat top fits a shifted gait signal: a low-passed Mx clipped at 10 N*m read a 23 ms lag from half a
    # second into the clip.
    from grf_audit.verdict.consolidate import channel_findings
    from grf_audit.verdict.findings import Finding

    t_ns, t, stance, swing, expected, measured = _gait(6)
    ch = _channel(t_ns, stance, swing, expected, measured)
    found = [
        Finding(ch.sensor, ch.channel, cause, 5.9, 8.0, 1.0, "N", 0.9, cause, evidence=10.0),
        Finding(ch.sensor, ch.channel, "delay", 6.45, None, 0.023, "s", 0.8, "delay", evidence=10.0),
    ]
    res = channel_findings(ch, _ctx(t_ns), detectors=[_Fixed(found)])
    assert [f.type for f in res.findings] == [cause]
