"""A lag on a low-passed F/T reading (the robot logs its own filtered estimate of the sole wrench): the
expected value goes through the same filter, which then remembers the estimate's split of the load between
the feet in double support, where nothing observes it. A lag that starts mid-trial must be found with its
onset and size, and a healthy reading whose estimate splits the double support wrongly must stay quiet."""

import numpy as np
import pytest

from grf_audit.verdict.detectors.delay import DelayDetector, settled_frames
from grf_audit.verdict.findings import DetectionContext, FindingType
from grf_audit.verdict.residuals import ChannelResidual
from grf_audit.verdict.response import lowpass

WEIGHT = 114 * 9.81
CUTOFF_HZ = 5.0
DUR_S = 10.6
# One foot's gait, the simulator's nominal one: 0.6 s of single-support stance, 0.2 s of double support
# (unloading), 0.6 s of swing, 0.2 s of double support (loading), with 60 ms guards around every change of
# contact (residuals.TRANSITION_GUARD_S).
CYCLE_S = 1.6
STANCE, UNLOAD, SWING = (0.0, 0.6), (0.6, 0.8), (0.8, 1.4)
DOUBLE_S = 0.2
GUARD_S = 0.06
FOOT_KG, FOOT_LIFT_M = 1.5, 0.05
SPLIT_LEAD_S = 0.04


def _foot(rate_hz: float):
    t_ns = np.arange(int(DUR_S * rate_hz), dtype=np.int64) * int(round(1e9 / rate_hz)) + 2_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    p = t % CYCLE_S
    # The ground's vertical force on the foot: its share of the weight, with the single support's bounce;
    # released linearly over the unloading double support and taken up again over the loading one.
    load = np.where(p < UNLOAD[0], WEIGHT * (1.0 + 0.02 * np.sin(2 * np.pi * p / STANCE[1])), 0.0)
    load = np.where((p >= UNLOAD[0]) & (p < UNLOAD[1]), WEIGHT * (UNLOAD[1] - p) / DOUBLE_S, load)
    load = np.where(p >= SWING[1], WEIGHT * (p - SWING[1]) / DOUBLE_S, load)
    double = ((p >= UNLOAD[0]) & (p < UNLOAD[1])) | (p >= SWING[1])
    # The estimate's split of the double support is off (nothing observes it): it hands the load over
    # SPLIT_LEAD_S earlier than the robot does; where the foot's wrench is determined the estimate is right.
    lead = p + SPLIT_LEAD_S
    early = np.where(
        p >= SWING[1],
        WEIGHT * np.clip((lead - SWING[1]) / DOUBLE_S, 0.0, 1.0),
        WEIGHT * np.clip((UNLOAD[1] - lead) / DOUBLE_S, 0.0, 1.0),
    )
    estimate = np.where(double, early, load)
    # The sensor sits above the foot: it reads the ground's force less the foot's weight and inertial force,
    # which in swing are all there is to read (the foot lifted and lowered 5 cm; the kinematics determine
    # them, the estimate has them right).
    s_swing = np.clip((p - SWING[0]) / (SWING[1] - SWING[0]), 0.0, 1.0)
    lift = FOOT_LIFT_M * 0.5 * (2.0 * np.pi / (SWING[1] - SWING[0])) ** 2 * np.cos(2.0 * np.pi * s_swing)
    a_z = np.where((p >= SWING[0]) & (p < SWING[1]), lift, 0.0)
    foot = FOOT_KG * (9.81 + a_z)
    load, estimate = load - foot, estimate - foot
    stance = (p >= STANCE[0] + GUARD_S) & (p < STANCE[1] - GUARD_S) & (t > 0.5)
    swing = (p >= SWING[0] + GUARD_S) & (p < SWING[1] - GUARD_S)
    return t_ns, t, load, estimate, stance, swing


def _channel(
    rate_hz: float,
    lag_s: float | None,
    onset_s: float = 3.0,
    seed: int = 0,
    gain: float = 1.0,
    drift_n_s: float = 0.0,
) -> ChannelResidual:
    t_ns, t, load, estimate, stance, swing = _foot(rate_hz)
    rng = np.random.default_rng(seed)
    reading = lowpass(t_ns, load, CUTOFF_HZ) + rng.normal(0.0, 0.05, t.size)  # the robot's filtered estimate
    after = t >= onset_s
    reading = np.where(after, gain * reading + drift_n_s * (t - onset_s), reading)
    if lag_s is not None:
        # The logged, already low-passed stream lags from the onset: each sample shows the one logged lag_s
        # earlier (as the simulator's fault does).
        src = np.clip(np.searchsorted(t_ns, t_ns - int(round(lag_s * 1e9)), side="right") - 1, 0, None)
        reading = np.where(after, reading[src], reading)
    expected = lowpass(t_ns, estimate, CUTOFF_HZ)  # through the sensor's (identified) response
    return ChannelResidual(
        "ft_left", "force_torque", "fz", "N", t_ns, reading, expected, reading - expected, swing, stance,
        WEIGHT, bandwidth_hz=CUTOFF_HZ,
    )  # fmt: skip


def _delays(ch: ChannelResidual):
    ctx = DetectionContext(int(ch.t_ns[0]), int(ch.t_ns[-1]), "centroidal")
    return [f for f in DelayDetector().detect(ch, ctx) if f.type == FindingType.DELAY]


@pytest.mark.parametrize("rate_hz", [1000.0, 200.0, 100.0])
@pytest.mark.parametrize("onset_s", [3.0, 5.0])
def test_a_lag_from_mid_trial_on_a_lowpassed_fz_is_found_with_its_onset_and_size(rate_hz, onset_s):
    found = _delays(_channel(rate_hz, 0.03, onset_s))
    assert len(found) == 1, [(f.start_s, f.end_s, f.magnitude) for f in found]
    f = found[0]
    assert f.magnitude == pytest.approx(0.03, abs=max(0.004, 1.0 / rate_hz))
    assert abs(f.start_s - onset_s) <= 0.6, f
    assert f.end_s is None or f.end_s >= DUR_S - 1.5, f


@pytest.mark.parametrize("rate_hz", [1000.0, 100.0])
@pytest.mark.parametrize("lag_s", [0.12, 0.2, 0.25])
def test_a_gross_lag_beyond_the_fine_search_is_found_with_its_onset_and_size(rate_hz, lag_s):
    # A reading buffered or stamped on receipt lags by a tenth of a second or more: every contact change then
    # mismatches by the load's own size, and the fine search (to 0.1 s) sees its best lag at its edge.
    found = _delays(_channel(rate_hz, lag_s, 3.0))
    assert len(found) == 1, [(f.start_s, f.end_s, f.magnitude) for f in found]
    f = found[0]
    # The estimate hands the double support over SPLIT_LEAD_S early: the contact changes align a little
    # later than the lag.
    assert lag_s <= f.magnitude <= lag_s + SPLIT_LEAD_S, f
    assert abs(f.start_s - 3.0) <= 0.6, f
    assert f.end_s is None, f


@pytest.mark.parametrize("rate_hz", [1000.0, 200.0, 100.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_a_healthy_lowpassed_fz_with_a_wrong_double_support_split_has_no_lag(rate_hz, seed):
    assert _delays(_channel(rate_hz, None, seed=seed)) == []


@pytest.mark.parametrize("rate_hz", [1000.0, 100.0])
@pytest.mark.parametrize(("gain", "drift_n_s"), [(0.8, 0.0), (1.15, 0.0), (1.0, 8.0)])
def test_a_gain_or_a_drift_of_a_lowpassed_fz_is_not_a_lag(rate_hz, gain, drift_n_s):
    # In swing a scale or a ramp of the foot's force fits a shift too; the lag must fit as well as they do.
    assert _delays(_channel(rate_hz, None, gain=gain, drift_n_s=drift_n_s)) == []


def test_the_split_the_filter_remembers_is_what_a_lag_would_fit():
    # Why the settled frames: on every observable frame, the healthy reading with a wrong double-support
    # split aligns best a few tens of ms late; on the settled swing frames it aligns at no lag.
    ch = _channel(1000.0, None)
    obs = ch.swing | ch.stance
    settled = ch.swing & settled_frames(ch, 100, DelayDetector().memory_share)

    def best_lag(frames):
        i = np.flatnonzero(frames)
        i = i[i >= 100]
        var = [np.var(ch.measured[i] - ch.expected[i - k]) for k in range(101)]
        return int(np.argmin(var))

    assert best_lag(obs) >= 15
    assert best_lag(settled) <= 3
    assert settled.sum() > 0.2 * ch.swing.sum()  # the settled frames are a good share of the swing


# A shear force beside slow encoders: a fast gait's at 200 Hz through an 8 Hz filter (the real profile), 0.45 s
# single supports whose settled stance frames (four time constants and the 100 ms lag reach after each
# touchdown) are 20-40 a segment; the nominal gait's at 100 Hz through a 3 Hz filter (the icub profile), 0.6 s
# single supports with fewer than 20 settled frames. The stance estimate is far better than the floor (1 N
# against 4 % of the body weight).
SHEAR_GAITS = {
    "fast-200Hz": dict(rate_hz=200.0, cutoff_hz=8.0, cycle_s=1.2, stance_s=0.45, double_s=0.15),
    "nominal-100Hz": dict(rate_hz=100.0, cutoff_hz=3.0, cycle_s=1.6, stance_s=0.6, double_s=0.2),
}


def _shear(gait: str, lag_s: float | None, seed: int, onset_s: float = 5.0) -> ChannelResidual:
    g = SHEAR_GAITS[gait]
    rate_hz, stance_s, cycle_s = g["rate_hz"], g["stance_s"], g["cycle_s"]
    t_ns = np.arange(int(DUR_S * rate_hz), dtype=np.int64) * int(round(1e9 / rate_hz)) + 2_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    p = t % cycle_s
    in_stance = p < stance_s
    swing_start = stance_s + g["double_s"]
    in_swing = (p >= swing_start) & (p < cycle_s - g["double_s"])
    # Braking then propulsion over the single support, handed over in double support (the estimate's split
    # there is off by 20 N, which nothing observes).
    shear = np.where(in_stance, -0.1 * WEIGHT * np.sin(2 * np.pi * p / stance_s), 0.0)
    double = ~in_stance & ~in_swing
    rng = np.random.default_rng(seed)
    estimate = shear + rng.normal(0.0, 1.0, t.size) + np.where(double, 20.0, 0.0)
    reading = lowpass(t_ns, shear, g["cutoff_hz"]) + rng.normal(0.0, 0.2, t.size)
    if lag_s is not None:
        src = np.clip(np.searchsorted(t_ns, t_ns - int(round(lag_s * 1e9)), side="right") - 1, 0, None)
        reading = np.where(t >= onset_s, reading[src], reading)
    expected = lowpass(t_ns, estimate, g["cutoff_hz"])
    stance = in_stance & (p >= GUARD_S) & (p < stance_s - GUARD_S) & (t > 0.5)
    swing = in_swing & (p >= swing_start + GUARD_S) & (p < cycle_s - g["double_s"] - GUARD_S)
    return ChannelResidual(
        "ft_left", "force_torque", "fx", "N", t_ns, reading, expected, reading - expected, swing, stance,
        WEIGHT, bandwidth_hz=g["cutoff_hz"],
    )  # fmt: skip


def _settled_stance_per_segment(ch: ChannelResidual) -> np.ndarray:
    dt = float(np.median(np.diff(ch.t_ns))) * 1e-9
    settled = ch.stance & settled_frames(ch, int(round(0.1 / dt)), DelayDetector().memory_share)
    sec = ((ch.t_ns - ch.t_ns[0]) // 1_000_000_000).astype(int)
    return np.bincount(sec[ch.stance], minlength=sec[-1] + 1), np.bincount(
        sec[settled], minlength=sec[-1] + 1
    )


@pytest.mark.parametrize("gait", list(SHEAR_GAITS))
def test_a_lag_of_a_lowpassed_shear_force_beside_slow_encoders_is_found_on_short_single_supports(gait):
    ch = _shear(gait, 0.05, seed=0)
    # Fewer settled stance frames a segment than the floor's test asks for (100; at 200 Hz under 40 too, at
    # 100 Hz under the 20 that a low-passed reading's segment may be judged on): judged against this trial's
    # quieter segments instead, which the lag's mismatch stands far above, where the floor does not.
    stance, settled = _settled_stance_per_segment(ch)
    assert settled[stance > 0].max() < DelayDetector().few_frames
    found = _delays(ch)
    assert len(found) == 1, [(f.start_s, f.end_s, f.magnitude) for f in found]
    assert found[0].magnitude == pytest.approx(0.05, abs=0.01)
    assert abs(found[0].start_s - 5.0) <= 1.0


@pytest.mark.parametrize("gait", list(SHEAR_GAITS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_healthy_lowpassed_shear_force_beside_slow_encoders_has_no_lag(gait, seed):
    assert _delays(_shear(gait, None, seed=seed)) == []


def test_the_segments_of_a_3_hz_reading_beside_100_hz_encoders_hold_too_few_settled_frames():
    stance, settled = _settled_stance_per_segment(_shear("nominal-100Hz", None, seed=0))
    assert settled[stance > 0].max() < DelayDetector().min_stance_frames_smooth
