"""The IMU mount's vibration: its lines found and notched out of the accelerometer, the body's own motion
kept; on a simulated robot whose IMU vibrates, the total force against the engine's truth; the same frames
for a trial in memory and one streamed in short windows."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from grf_audit.audit import load_trial, open_trial
from grf_audit.estimate import Estimator, estimate
from grf_audit.estimate.vibration import NO_LINES, find_vibration_lines, notch_filter, notch_vibration
from grf_audit.robot.model import RobotModel
from grf_audit.stream import estimate_windows

LINES_HZ = (17.3, 33.1)


def _walking_accelerometer(n: int, dt: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(t, acc): gravity, a sway and a step rhythm with harmonics, broadband impacts' noise (no lines)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    acc = np.zeros((n, 3))
    acc[:, 2] = 9.81
    for k in range(1, 7):  # a 1.25 Hz step rhythm and its harmonics, up to 7.5 Hz
        acc += rng.normal(0.0, 0.3 / k, 3) * np.sin(2 * np.pi * 1.25 * k * t[:, None] + rng.uniform(0, 6, 3))
    acc += rng.normal(0.0, 0.3, (n, 3))
    return t, acc


def test_lines_found_and_removed_the_body_motion_kept() -> None:
    dt = 1e-3
    t, body = _walking_accelerometer(15_000, dt, seed=4)
    shake = 0.4 * np.sin(2 * np.pi * LINES_HZ[0] * t) + 0.3 * np.sin(2 * np.pi * LINES_HZ[1] * t + 1.0)
    acc = body.copy()
    acc[:, 0] += shake
    acc[:, 2] += shake
    t_ns = (t * 1e9).astype(np.int64)
    lines = find_vibration_lines(t_ns, acc, 0, 20.0)
    assert lines.hz[1] == ()  # the y axis does not vibrate
    for axis in (0, 2):
        assert len(lines.hz[axis]) == 2
        np.testing.assert_allclose(lines.hz[axis], LINES_HZ, atol=0.05)
    # Without the shake nothing stands out: the step rhythm's harmonics and the impacts are the body's.
    assert not find_vibration_lines(t_ns, body, 0, 20.0).any
    clean = notch_vibration(acc, lines, dt)
    h = notch_filter(LINES_HZ, dt).shape[0] // 2
    inner = slice(h, -h)
    err = clean[inner] - body[inner]
    # What is left is the body's own broadband content within the notches' width (about 1 / (2 x 0.15 s) on
    # either side of each line), which goes with the lines: a tenth of the shake here, against all of it.
    assert np.sqrt(np.mean(err[:, 0] ** 2)) < 0.15 * np.sqrt(np.mean(shake**2))
    np.testing.assert_array_equal(clean[:, 1], acc[:, 1])
    # The filter's response: zero at the lines, unity at the gait's frequencies.
    taps = notch_filter(LINES_HZ, dt)
    k = np.arange(taps.shape[0]) - h

    def gain(f: float) -> float:
        return float(abs(np.sum(taps * np.exp(-2j * np.pi * f * k * dt))))

    assert max(gain(f) for f in LINES_HZ) < 1e-9
    assert all(abs(gain(f) - 1.0) < 0.01 for f in (0.0, 1.25))  # the body's sway and step rate as they are
    assert all(
        abs(gain(f) - 1.0) < 0.15 for f in np.arange(0.0, 10.0, 0.1)
    )  # the fit's ripple below the lines
    assert notch_vibration(acc, NO_LINES, dt) is acc


@pytest.fixture(scope="module")
def vibrating(tmp_path_factory):
    """A trial of the simulator's "real" sensor profile (its IMU vibrates at 0.5 m/s² per axis)."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.simulate import simulate_trial

    res = simulate_trial(tmp_path_factory.mktemp("vib") / "real.mcap", duration_s=8.0, seed=5, profile="real")
    return res.mcap_path, pd.read_parquet(res.truth_path)


def _total_fz_error(est, truth: pd.DataFrame) -> float:
    """RMS of the total vertical force against the truth at the frames' instants, in % of the weight, its mean
    (the payload the URDF lacks) removed, over frames with a foot on the ground after the first 0.3 s."""
    tt = truth["t_ns"].to_numpy()
    inst = est.t_ns[0] + np.round(est.kinematics.sample_time_s * 1e9).astype(np.int64)
    x, xt = (inst - tt[0]).astype(float), (tt - tt[0]).astype(float)
    fz_true = sum(np.interp(x, xt, truth[f"{f}.fz"].to_numpy()) for f in ("left", "right"))
    on = np.interp(x, xt, (truth["left.contact"] | truth["right.contact"]).to_numpy().astype(float)) == 1.0
    keep = on & ((inst - inst[0]) * 1e-9 > 0.3)
    err = 100.0 * (est.total_force_world[:, 2] - fz_true)[keep] / (est.total_mass_kg * 9.81)
    return float(np.std(err))


def test_vibration_notched_out_of_the_total_force(vibrating) -> None:
    path, truth = vibrating
    log, cfg = load_trial(path, None)
    est = estimate(log, cfg)
    assert est.vibration is not None and est.vibration.any
    plain = Estimator(RobotModel.from_config(cfg))
    plain.prepare(log, int(np.min(log.joints.t_ns)))
    plain.vibration = NO_LINES  # the same trial with the accelerometer as logged
    raw = plain.advance(log)
    with_notch, without = _total_fz_error(est, truth), _total_fz_error(raw, truth)
    # As logged, the vibration (0.5 m/s² per axis: 5.1 % of the weight) dominates the error. The notch takes
    # out at least half of its power (what remains is the slow encoders' and the touchdowns' share, and the
    # lines of the vertical axis that the impacts' broadband content hides).
    share = 100.0 * 0.5 / 9.81
    assert without > 0.8 * share
    assert without**2 - with_notch**2 > 0.5 * share**2


def test_ideal_sensors_have_no_lines(sim_trials) -> None:
    log, cfg = load_trial(sim_trials["healthy"], None)
    est = estimate(log, cfg)
    assert est.vibration is not None and not est.vibration.any


def test_streamed_in_short_windows_as_in_memory(vibrating, tmp_path: Path) -> None:
    path, _ = vibrating
    log, cfg = load_trial(path, None)
    whole = estimate(log, cfg)
    spilled, config = open_trial(path, None, None, tmp_path)
    got = {f: np.full_like(whole.feet[f].wrench_sole, np.nan) for f in whole.feet}
    for plan, est, _ in estimate_windows(spilled, RobotModel.from_config(config), "centroidal", window_s=0.7):
        assert est.vibration == whole.vibration
        a, b = plan.keep[0] - plan.first, plan.keep[1] - plan.first
        for f in got:
            got[f][plan.keep[0] : plan.keep[1]] = est.feet[f].wrench_sole[a:b]
    for f in got:
        scale = np.nanmax(np.abs(whole.feet[f].wrench_sole))
        np.testing.assert_allclose(got[f], whole.feet[f].wrench_sole, rtol=1e-9, atol=1e-9 * scale)


def test_a_frame_outside_the_notch_half_width_of_a_gap_is_filtered() -> None:
    """A run of finite samples shorter than the filter is left as it is; a longer one is filtered inside."""
    dt = 5e-3
    t = np.arange(400) * dt
    acc = np.zeros((400, 3)) + np.sin(2 * np.pi * 20.0 * t)[:, None]
    acc[200:210] = np.nan
    lines = dataclasses.replace(NO_LINES, hz=((20.0,), (), ()))
    out = notch_vibration(acc, lines, dt)
    h = notch_filter((20.0,), dt).shape[0] // 2
    assert np.isnan(out[200:210]).all()
    assert np.abs(out[h : 200 - h, 0]).max() < 1e-9  # the line gone
    np.testing.assert_array_equal(out[:h, 0], acc[:h, 0])  # within the half-width of the run's end: as is


def test_no_line_is_taken_near_the_nyquist_frequency() -> None:
    """A converter's aliasing just under the Nyquist frequency is no structure's vibration, and a notch there
    is ill-conditioned (one at 499.6 Hz of a 1 kHz IMU multiplied an iCub-like trial's load estimate by 9)."""
    dt = 1e-3
    t, body = _walking_accelerometer(15_000, dt, seed=6)
    acc = body.copy()
    acc[:, 1] += 0.4 * np.sin(2 * np.pi * 499.6 * t) + 0.4 * np.sin(2 * np.pi * LINES_HZ[0] * t)
    lines = find_vibration_lines((t * 1e9).astype(np.int64), acc, 0, 20.0)
    np.testing.assert_allclose(lines.hz[1], [LINES_HZ[0]], atol=0.05)
