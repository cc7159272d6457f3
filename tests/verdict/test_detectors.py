"""Detectors on synthetic residual channels: each fault type is found on its channel by the detector
registered for it; a healthy channel gives no detector anything."""

import dataclasses

import numpy as np
import pytest

from grf_audit.verdict.consolidate import detect_all
from grf_audit.verdict.detectors.base import REGISTRY, detector_for
from grf_audit.verdict.detectors.dropout import DropoutDetector
from grf_audit.verdict.findings import SENSOR_TYPES, DetectionContext, FindingType, sensor_status
from grf_audit.verdict.residuals import ChannelResidual

RATE = 1000
DUR = 12.0
WEIGHT = 114 * 9.81


def _gait(seed: int):
    """A stance/swing pattern (0.8 s cycle per foot: 0.5 s stance, 0.3 s swing) and a healthy expected Fz."""
    rng = np.random.default_rng(seed)
    t_ns = np.arange(int(DUR * RATE), dtype=np.int64) * 1_000_000 + 5_000_000_000
    t = (t_ns - t_ns[0]) * 1e-9
    phase = (t % 0.8) / 0.8
    stance = phase < 0.55
    swing = (phase > 0.7) & (phase < 0.95)
    expected = np.where(phase < 0.625, WEIGHT * (1 + 0.15 * np.sin(2 * np.pi * phase / 0.625)), 0.0)
    # Healthy measured: expected + gait-tied model error (5 % BW in stance) + sensor noise.
    model_err = np.where(phase < 0.625, 0.05 * WEIGHT * np.sin(4 * np.pi * phase / 0.625), 0.0)
    measured = expected + model_err + rng.normal(0, 0.5, t.size)
    return t_ns, t, stance, swing, expected, measured


def _channel(t_ns, stance, swing, expected, measured):
    return ChannelResidual(
        "ft_right",
        "force_torque",
        "fz",
        "N",
        t_ns,
        measured,
        expected,
        measured - expected,
        swing,
        stance,
        WEIGHT,
    )


def _ctx(t_ns):
    return DetectionContext(int(t_ns[0]), int(t_ns[-1]), "paper")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_healthy_channel_has_no_findings(seed):
    t_ns, t, stance, swing, expected, measured = _gait(seed)
    assert detect_all([_channel(t_ns, stance, swing, expected, measured)], _ctx(t_ns)) == []


def _with_fault(kind: str):
    t_ns, t, stance, swing, expected, measured = _gait(7)
    on = t >= 4.0
    m = measured.copy()
    if kind == "bias":
        m[on] += 60.0
    elif kind == "gain":
        m[on] = expected[on] * 1.4 + (m[on] - expected[on])
    elif kind == "drift":
        m[on] += 25.0 * (t[on] - 4.0)
    elif kind == "stuck":
        m[on] = m[np.flatnonzero(on)[0]]
    elif kind == "dropout":
        m[(t >= 4.0) & (t < 6.0)] = np.nan
    elif kind == "noise":
        m[on] += np.random.default_rng(3).normal(0, 40.0, on.sum())
    elif kind == "saturation":
        m = np.minimum(m, 900.0)
    elif kind == "delay":
        lag = 30  # samples at 1 kHz
        m[lag:] = np.where(on[lag:], measured[:-lag], m[lag:])
    elif kind == "spikes":
        at = np.random.default_rng(4).choice(np.flatnonzero(on), 12, replace=False)
        m[at] += 0.3 * WEIGHT  # single samples
    return t_ns, _channel(t_ns, stance, swing, expected, m)


@pytest.mark.parametrize(
    "kind", ["bias", "gain", "drift", "stuck", "dropout", "noise", "saturation", "delay"]
)
def test_fault_is_found_with_its_type_and_onset(kind):
    t_ns, ch = _with_fault(kind)
    found = detect_all([ch], _ctx(t_ns))
    assert found, kind
    assert any(f.type == kind for f in found), [(f.type, f.start_s) for f in found]
    f = next(f for f in found if f.type == kind)
    assert f.sensor == "ft_right"
    if kind not in ("saturation",):
        assert 3.0 <= f.start_s <= 5.1, f
    if kind == "delay":
        assert f.magnitude == pytest.approx(0.03, abs=0.005)
    assert sensor_status(found) == "faulty"


def test_bias_magnitude_is_measured():
    t_ns, ch = _with_fault("bias")
    f = next(f for f in detect_all([ch], _ctx(t_ns)) if f.type == "bias")
    assert f.magnitude == pytest.approx(60.0, rel=0.15)
    assert f.end_s is None  # lasts to the end of the log


def test_one_offset_split_by_a_blind_stretch_is_one_finding():
    t_ns, t, stance, swing, expected, measured = _gait(5)
    blind = (t > 6.0) & (t < 7.2)  # nothing observable here (e.g. a long double support)
    ch = _channel(t_ns, stance & ~blind, swing & ~blind, expected, measured + np.where(t >= 3.0, 50.0, 0.0))
    found = [f for f in detect_all([ch], _ctx(t_ns)) if f.type == "bias"]
    assert len(found) == 1, found
    assert found[0].end_s is None and 2.5 <= found[0].start_s <= 4.0


def test_a_stuck_run_split_by_a_still_estimate_is_one_finding():
    # Stuck from 3 s; from 7 to 8.2 s the estimate itself stands still (those windows say nothing), which
    # splits the stuck windows in two runs of one unbroken constant reading.
    t_ns, t, stance, swing, expected, measured = _gait(13)
    e = np.where((t >= 7.0) & (t < 8.2), expected[np.searchsorted(t, 7.0)], expected)
    m = np.where(t >= 3.0, measured[np.searchsorted(t, 3.0)], measured)
    found = detect_all([_channel(t_ns, stance, swing, e, m)], _ctx(t_ns))
    stuck = [f for f in found if f.type == "stuck"]
    assert len(stuck) == 1, [(f.type, f.start_s, f.end_s) for f in found]
    assert stuck[0].start_s == pytest.approx(3.0, abs=0.01) and stuck[0].end_s is None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_that_starts_inside_a_window_is_not_also_spikes(seed):
    # The window it starts in is mostly quiet, so not flagged noisy; its large excursions are the noise's.
    t_ns, t, stance, swing, expected, measured = _gait(30 + seed)
    m = measured + np.where(t >= 4.33, np.random.default_rng(seed).normal(0, 40.0, t.size), 0.0)
    found = detect_all([_channel(t_ns, stance, swing, expected, m)], _ctx(t_ns))
    assert [f.type for f in found] == ["noise"], [(f.type, f.start_s, f.end_s) for f in found]


DETECTOR_CLASSES = list(dict.fromkeys(REGISTRY.values()))


def test_every_finding_type_has_one_registered_detector():
    assert set(REGISTRY) == set(FindingType) - SENSOR_TYPES  # those: verdict/crosstalk.py
    for ftype, cls in REGISTRY.items():
        assert ftype in cls.emits and isinstance(detector_for(ftype.value), cls)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("cls", DETECTOR_CLASSES, ids=lambda c: c.__name__)
def test_no_registered_detector_flags_a_healthy_channel(cls, seed):
    t_ns, t, stance, swing, expected, measured = _gait(seed)
    assert cls().detect(_channel(t_ns, stance, swing, expected, measured), _ctx(t_ns)) == []


@pytest.mark.parametrize("ftype", sorted(set(FindingType) - SENSOR_TYPES), ids=str)
def test_the_registered_detector_finds_its_injected_type(ftype):
    t_ns, ch = _with_fault(ftype.value)
    found = detector_for(ftype).detect(ch, _ctx(t_ns))
    assert ftype in [f.type for f in found], [(f.type, f.start_s) for f in found]
    assert all(f.type in REGISTRY[ftype].emits for f in found)
    f = next(f for f in found if f.type == ftype)
    assert f.sensor == "ft_right" and f.channel == "fz"
    assert f.start_s >= 3.0 or ftype == FindingType.SATURATION  # the clip is there from the first frame


def test_thresholds_are_the_detectors_arguments():
    t_ns, t, stance, swing, expected, measured = _gait(8)
    m = measured.copy()
    m[(t >= 4.0) & (t < 4.08)] = np.nan  # 80 ms without a reading
    ch = _channel(t_ns, stance, swing, expected, m)
    assert [f.type for f in DropoutDetector().detect(ch, _ctx(t_ns))] == ["dropout"]
    assert DropoutDetector(min_dropout_s=0.1).detect(ch, _ctx(t_ns)) == []
    _, biased = _with_fault("bias")
    assert detector_for("bias").detect(biased, _ctx(t_ns))
    assert detector_for("bias", min_finding_s=DUR).detect(biased, _ctx(t_ns)) == []  # longer than the trial


@pytest.mark.parametrize("start_s", [3.75, 4.0, 4.2])
@pytest.mark.parametrize("duration_s", [0.6, 0.8, 0.95, 1.6])
def test_an_offset_finding_persists_a_second_once_placed_frame_by_frame(start_s, duration_s):
    # Two flagged windows can hold an offset of under a second once its frames are placed: an event (as a
    # stance or two of the estimate's own error on a real robot is), not a persistent offset.
    t_ns, t, stance, swing, expected, measured = _gait(7)
    m = measured + np.where((t >= start_s) & (t < start_s + duration_s), 80.0, 0.0)
    found = detect_all([_channel(t_ns, stance, swing, expected, m)], _ctx(t_ns))
    bias = [f for f in found if f.type == "bias"]
    assert all(f.end_s - f.start_s >= 1.0 for f in bias), bias
    if duration_s > 1.5:
        (f,) = bias
        assert f.start_s == pytest.approx(start_s, abs=0.1) and f.end_s == pytest.approx(
            start_s + duration_s, abs=0.2
        )


def test_a_drift_under_a_noisy_stance_is_typed_drift_from_where_it_began():
    # A real robot's trial: the stance estimate errs by a payload the model lacks (+3 % BW) and scatters
    # (8 % BW, per step), its floor scaled to it; swing stays exact. The sensor drifts 8 N/s from 3 s. The run
    # is flagged only once the ramp crosses the floors, seconds late, and over it the stance scatter outweighs
    # the ramp: unweighted, a constant fitted the run almost as well as a line did and the drift was a bias.
    t_ns, t, stance, swing, expected, _ = _gait(11)
    rng = np.random.default_rng(12)
    step = np.floor(t / 0.8).astype(int)
    stance_err = 0.03 * WEIGHT + 0.08 * WEIGHT * rng.normal(0, 1, step.max() + 1)[step]
    stance_err = stance_err + rng.normal(0, 0.03 * WEIGHT, t.size)
    measured = expected + np.where(t % 0.8 < 0.5, stance_err, 0.0) + rng.normal(0, 0.5, t.size)
    measured = measured + np.where(t >= 3.0, 8.0 * (t - 3.0), 0.0)
    ch = dataclasses.replace(_channel(t_ns, stance, swing, expected, measured), floor_scale=(1.0, 2.0))
    found = [f for f in detect_all([ch], _ctx(t_ns)) if f.channel == "fz"]
    assert [f.type for f in found] == ["drift"], [(f.type, f.start_s, f.magnitude) for f in found]
    assert found[0].magnitude == pytest.approx(8.0, rel=0.2)
    assert abs(found[0].start_s - 3.0) < 1.0


def test_a_drift_onset_is_where_a_ramp_from_zero_fits_not_where_its_line_crosses_zero():
    # Flagged from 5 s, a drift of 8 N/s from 3 s; the stance frames carry a payload the model lacks (+3 % BW)
    # and scatter. The line through the run extrapolates its onset by its intercept and slope (on the real
    # profile's trial 2008: 2.0 s and 7.3 N/s, a second early); the ramp from zero fitted with its own
    # onset, from such a first guess, finds where the drift began (within the stance scatter's pull on it)
    # and its rate.
    t_ns, t, stance, swing, expected, _ = _gait(13)
    rng = np.random.default_rng(14)
    step = np.floor(t / 0.8).astype(int)
    stance_err = 0.03 * WEIGHT + 0.05 * WEIGHT * rng.normal(0, 1, step.max() + 1)[step]
    ramp = np.where(t >= 3.0, 8.0 * (t - 3.0), 0.0)
    measured = expected + np.where(stance, stance_err, 0.0) + rng.normal(0, 2.0, t.size) + ramp
    ch = _channel(t_ns, stance, swing, expected, measured)
    rows = np.flatnonzero((swing | stance) & (t >= 5.0))
    t0 = int(t_ns[rows[0]])
    det = detector_for(FindingType.DRIFT)
    floors = (0.015 * WEIGHT, 0.1 * WEIGHT)
    start, slope = det._drift_onset(ch, rows, int(t_ns[0]) + 2_000_000_000, t0, floors, 7.3)
    onset = (start - t_ns[0]) * 1e-9
    assert abs(onset - 3.0) < 0.3
    assert slope == pytest.approx(8.0, rel=0.03)


@pytest.mark.parametrize("load_share", [0.0, 0.03])
def test_a_trend_is_told_from_a_constant_beside_the_share_of_the_load_the_estimate_misses(load_share):
    """A ramp that swing shows plainly is a drift whatever share of the stance load the estimate misses (a
    payload the model lacks: 3 % of the body weight in stance, nothing in swing), and a constant beside that
    share is no drift; a run whose expected value does not vary (no load to fit) is judged on the trend alone."""
    from grf_audit.verdict.detectors.offset import _trend_explains

    t_ns, t, stance, swing, expected, measured = _gait(21)
    rows = np.flatnonzero((swing | stance) & (t >= 3.0))
    floors = (0.015 * WEIGHT, 0.04 * WEIGHT)
    rng = np.random.default_rng(4)
    missed = load_share * expected
    for e in (expected, np.zeros_like(expected)):
        ch = _channel(t_ns, stance, swing, e, e)
        ramp = np.where(t >= 3.0, 8.0 * (t - 3.0), 0.0) + missed + rng.normal(0, 3.0, t.size)
        constant = np.where(t >= 3.0, 40.0, 0.0) + missed + rng.normal(0, 3.0, t.size)
        assert _trend_explains(ch, rows, int(t_ns[rows[0]]), floors, ramp[rows])
        assert not _trend_explains(ch, rows, int(t_ns[rows[0]]), floors, constant[rows])


def test_a_lowpassed_readings_frames_after_undetermined_ones_weigh_less_in_the_fits():
    # A mismatch seen only on undetermined frames (double support, contact changes) decays through a 3 Hz
    # filter into the next swing or stance: those first frames weigh less than settled ones in the bias, drift
    # and gain fits, as much as settled ones six time constants on; a raw reading's frames weigh by phase only.
    from grf_audit.verdict.detectors.offset import _carried_mismatch, _phase_weights
    from grf_audit.verdict.response import lowpass

    t_ns, t, stance, swing, expected, _ = _gait(3)
    undetermined = ~(stance | swing)
    residual = lowpass(t_ns, np.where(undetermined, 200.0, 0.0), 3.0)
    ch = dataclasses.replace(_channel(t_ns, stance, swing, expected, expected + residual), bandwidth_hz=3.0)
    rows = np.flatnonzero(stance & (t >= 2.0))
    # Time since the last undetermined frame, s.
    last = np.maximum.accumulate(np.where(undetermined, np.arange(t.size), 0))
    since = t - t[last]
    floors = (16.8, 45.0)
    w = _phase_weights(ch, rows, floors)
    first = since[rows] < 0.01
    settled = since[rows] > 6.0 / (2 * np.pi * 3.0)
    assert first.any() and settled.any()
    assert w[first].max() < 0.7 * w[settled].min()
    np.testing.assert_allclose(w[settled], w[settled].max(), rtol=0.01)
    raw = dataclasses.replace(ch, bandwidth_hz=None)
    assert not _carried_mismatch(raw, rows).any()
    np.testing.assert_allclose(_phase_weights(raw, rows, floors), 1.0)


def test_a_growing_offset_is_flagged_from_the_windows_beyond_the_floor_that_lead_to_its_threshold():
    # Hysteresis: a drift stands out of a trial's window-to-window spread only in its last windows; the
    # successive windows of its view beyond the trust floor and of its sign before them are its beginning (a
    # 3 Hz My drift beside 100 Hz encoders: swing windows -2.7 and -6.7 N*m, floor 1.9, threshold 4.3). A
    # window beyond the floor alone, or one of the other sign, is not carried.
    from grf_audit.verdict.detectors.offset import OffsetDetector, _View

    rng = np.random.default_rng(5)
    stat = rng.normal(0.0, 0.7, 22)
    stat[[4, 5]] = [-2.4, 0.1]  # beyond the floor alone: healthy spread
    stat[[12, 14, 15]] = [2.5, -2.7, -6.7]  # a window of the other sign, then the drift's two
    stat[[13]] = np.nan  # a window the view does not judge
    view = _View(np.ones(1, dtype=bool), 1.9)
    flagged, thrs, _ = OffsetDetector()._flag([stat], [view], stat.size)
    assert thrs[0] > 2.7  # the spread alone leaves the drift's first window below the threshold
    assert sorted(np.flatnonzero(flagged)) == [14, 15]
