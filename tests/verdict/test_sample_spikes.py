"""Spikes on a low-passed F/T reading (verdict/sample_spikes.py): judged on the reading's own samples, which a
frame of the encoders' slower timeline seldom falls on, and only beyond what the low-pass itself can do in
one sample."""

import numpy as np
import pytest

from grf_audit.audit import load_trial, run_audit
from grf_audit.estimate.estimator import estimate
from grf_audit.robot.model import RobotModel
from grf_audit.verdict.detectors.noise import NoiseDetector
from grf_audit.verdict.findings import DetectionContext, FindingType, SampleExcursions
from grf_audit.verdict.residuals import ChannelResidual, ft_residuals
from grf_audit.verdict.run import judge

SPIKE_N = 120.0


@pytest.fixture(scope="module")
def spiky_icub_like(tmp_path_factory):
    """An icub-profile trial (F/T at 1 kHz through a 3 Hz low-pass, encoders at 100 Hz) whose right ankle's
    fy gets single-sample spikes of 120 N from 3 s."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    path = tmp_path_factory.mktemp("spiky") / "spiky.mcap"
    simulate_trial(
        path,
        duration_s=8.0,
        seed=2022,
        profile="icub",
        faults=[parse_fault(f"ft_right.fy:spikes:{SPIKE_N}@3")],
    )
    return path


def _spikes(findings):
    return [f for f in findings if f.type == FindingType.SPIKES]


def test_spikes_between_the_frames_are_found_in_memory_and_streamed_alike(spiky_icub_like, tmp_path):
    path = spiky_icub_like
    log, config = load_trial(path, None)
    est = estimate(log, config)
    chans = ft_residuals(est, RobotModel.from_config(config), est.total_mass_kg)
    frame_s = np.median(np.diff(est.t_ns)) * 1e-9
    wrench = log.wrenches[next(s.topic for s in config.ft_sensors if s.name == "ft_right")]
    assert frame_s > 5 * np.median(np.diff(np.sort(wrench.t_ns))) * 1e-9  # frames 10x sparser than samples

    (f,) = _spikes(judge(log, config, "centroidal", est, chans).findings)
    assert (f.sensor, f.channel) == ("ft_right", "fy")
    assert f.magnitude == pytest.approx(SPIKE_N, rel=0.1)  # each sample's own excursion, not an interpolation
    assert f.start_s >= 3.0
    # ~5 spikes a second over 5 s; a frame falls on one in ten: the frames alone would hold 2-3.
    assert len(f.spike_ns) >= 10

    # Streamed in 3 s windows, each sample is scanned once, with its neighbours: the same spikes.
    res = run_audit(path, tmp_path / "out", window_s=3.0, show_progress=False)
    (streamed,) = [
        g
        for s in res.report["sensors"]
        if s["sensor"] == "ft_right"
        for g in s["findings"]
        if g["type"] == "spikes"
    ]
    assert streamed["channel"] == "fy" and streamed["magnitude"] == pytest.approx(f.magnitude)
    assert streamed["start_s"] == pytest.approx(f.start_s)


def _lowpassed_channel(rate_hz: float, cutoff_hz: float):
    """A 12 s Fz under a walking load that shakes at 10 Hz in stance (±30 % of body weight, a hard gait's
    vibration) through a first-order low-pass, sampled at ``rate_hz``: frames and samples alike."""
    from grf_audit.verdict.response import lowpass

    weight = 114 * 9.81
    t_ns = np.arange(int(12 * rate_hz), dtype=np.int64) * int(1e9 / rate_hz)
    t = t_ns * 1e-9
    load = np.where((t % 0.8) < 0.4, weight * (1 + 0.3 * np.sin(2 * np.pi * 10 * t)), 0.0)
    reading = lowpass(t_ns, load, cutoff_hz)
    expected = reading + np.random.default_rng(1).normal(0, 2.0, t.size)  # the estimate, like with like
    phase = (t % 0.8) / 0.8
    ch = ChannelResidual(
        "ft_right", "force_torque", "fz", "N", t_ns, reading, expected, reading - expected,
        (phase > 0.6) & (phase < 0.9), (phase > 0.1) & (phase < 0.4), weight, bandwidth_hz=cutoff_hz,
    )  # fmt: skip
    return ch, reading


def _ctx(ch, at, fast, period_ns):
    return DetectionContext(
        int(ch.t_ns[0]),
        int(ch.t_ns[-1]),
        "paper",
        {("ft_right", "fz"): SampleExcursions(at, fast, period_ns)},
    )


def test_a_low_passed_load_at_a_slow_rate_makes_no_spike():
    # At 100 Hz, a 3 Hz low-pass passes a 10 Hz load at a third of its size and moves 17 % of a step in one
    # sample: its peaks stand two samples out of a running median by 90 N (8 % of body weight; the real iCub
    # soles' by up to 8 % of theirs), which no spike level of the frames would pass, and are no spike.
    from scipy.ndimage import median_filter

    from grf_audit.verdict.detectors.windows import runs
    from grf_audit.verdict.sample_spikes import FAST_MEDIAN_SAMPLES, MAX_SPIKE_SAMPLES, SCAN_SHARE

    ch, reading = _lowpassed_channel(100.0, 3.0)
    fast = reading - median_filter(reading, size=FAST_MEDIAN_SAMPLES, mode="nearest")
    big = np.abs(fast) > SCAN_SHARE * ch.load_scale
    assert big.sum() >= 100 and max(b - a for a, b in runs(big)) <= MAX_SPIKE_SAMPLES  # what the scan keeps
    assert _spikes(NoiseDetector().detect(ch, _ctx(ch, ch.t_ns[big], fast[big], 1e7))) == []
    # The same excursions, were the reading sampled at 1 kHz, are beyond what the filter can do: spikes.
    assert len(_spikes(NoiseDetector().detect(ch, _ctx(ch, ch.t_ns[big], fast[big], 1e6)))) == 1


FAST_LONG = {"single_support_s": 0.45, "double_support_s": 0.15, "step_length_m": 0.2}


def _icub_trial(tmp_path_factory, name, seed, duration_s, faults=(), gait=None):
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    path = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    simulate_trial(
        path,
        duration_s=duration_s,
        seed=seed,
        profile="icub",
        faults=[parse_fault(f) for f in faults],
        gait=gait,
    )
    return path


def _pressure_spikes(path, tmp_path):
    res = run_audit(path, tmp_path / "out", show_progress=False)
    return [
        (s["sensor"], f["channel"], f)
        for s in res.report["sensors"]
        if s["sensor"].startswith("pressure")
        for f in s["findings"]
        if f["type"] == "spikes"
    ]


def test_a_raw_pressure_spike_train_beside_slow_encoders_is_found(tmp_path_factory, tmp_path):
    # A 1 kHz pressure point beside 100 Hz encoders: a frame falls on one spike in ten, too few for a train on
    # the frames (the unseen-faults run on icub missed both such trials); on the point's own samples every
    # spike shows, and the foot's other points show none of it.
    path = _icub_trial(tmp_path_factory, "pspikes", 2031, 8.0, [f"pressure_right.p3:spikes:{SPIKE_N}@2.5"])
    found = _pressure_spikes(path, tmp_path)
    assert [(s, c) for s, c, _ in found] == [("pressure_right", "p3")]
    f = found[0][2]
    assert f["magnitude"] == pytest.approx(SPIKE_N, rel=0.1)
    assert f["start_s"] >= 2.5
    count = int(f["text"].split(": ")[1].split(" spikes")[0])  # "<sensor>.<channel>: N spikes of about ..."
    assert count >= 6  # ~5 a second over 5.5 s, those between observable frames; the frames would hold 2-3


def test_a_fast_long_step_walk_loads_its_points_fast_without_spikes(tmp_path_factory, tmp_path, monkeypatch):
    # The fast long-step gait rocks its feet: between observable frames a lightly loaded point loses its
    # contact for 1-3 ms (60-85 N down to its unloaded level) and the load moves between points (the others
    # take it up). Neither is a spike; without the unloaded-level rule the contact losses make a train.
    path = _icub_trial(tmp_path_factory, "fastlong", 1120, 10.6, gait=FAST_LONG)
    assert _pressure_spikes(path, tmp_path) == []
    monkeypatch.setattr(NoiseDetector, "_unloaded", lambda self, ch, fast, value: np.zeros(fast.shape, bool))
    assert _pressure_spikes(path, tmp_path / "without") != []
