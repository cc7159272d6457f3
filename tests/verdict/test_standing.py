"""The standing-still check (grf_audit.verdict.standing): still frames, the summed wrench against m g, the
model's mass, and a shear channel's offset told from Fz cross-talk; on synthetic arrays, on a simulated trial of
the "icub" sensor profile (payload, 3 Hz F/T, cross-talk) and on the iCub log (skipped without ../shared)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import REPO, shared_path

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.model import RobotModel
from grf_audit.verdict.standing import standing_check, standing_frames

RATE_HZ = 100.0


def _quiet_streams(n: int, rng: np.random.Generator):
    t_ns = np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
    dq = rng.normal(0.0, 0.01, (n, 12))
    gyro = rng.normal(0.0, 0.005, (n, 3))
    accel = np.tile([0.0, 0.0, GRAVITY_M_S2], (n, 1)) + rng.normal(0.0, 0.05, (n, 3))
    # Vibration at 25 Hz, 1 m/s²: a structure's, not motion; it must not hide standing.
    accel[:, 0] += np.sqrt(2.0) * np.sin(2 * np.pi * 25.0 * t_ns * 1e-9)
    return t_ns, dq, gyro, accel


def test_standing_frames_are_still_on_both_feet_for_long_enough() -> None:
    rng = np.random.default_rng(0)
    n = 1000
    t_ns, dq, gyro, accel = _quiet_streams(n, rng)
    dq[300:500] += 1.5 * np.sin(np.arange(200) / 10.0)[:, None]  # 2-5 s: walking joints
    gyro[700:720] += 0.8  # a 0.2 s turn at 7 s
    down = np.ones(n, dtype=bool)
    down[850:] = False  # a foot lifts at 8.5 s
    still = standing_frames(t_ns, dq, gyro, accel, down)
    t = t_ns * 1e-9
    assert np.all(still[(t < 2.7) | ((t > 5.3) & (t < 6.7)) | ((t > 7.5) & (t < 8.5))])
    assert not np.any(still[((t > 3.0) & (t < 5.0)) | ((t > 7.0) & (t < 7.2)) | (t >= 8.5)])
    # A quiet run shorter than MIN_STANDING_S is not standing.
    short = down.copy()
    short[:] = False
    short[100:140] = True
    assert not standing_frames(t_ns, dq, gyro, accel, short).any()
    # Motion capture, where the log has it: the base drifting 1 cm/s is not standing still.
    drift = np.column_stack([0.01 * t, 0 * t, 0 * t + 0.5])
    assert not standing_frames(t_ns, dq, gyro, accel, down, drift).any()


def _two_feet(rng: np.random.Generator, ratio: dict[str, float], crosstalk: float, offset_fy: float):
    """4 s standing, then single supports in turn: two sensors' readings (sole frame = world here) and the
    estimate; sensor "a" has Fz-to-Fx cross-talk, sensor "b" an Fy offset; AR(1) noise (0.2 s correlation
    time)."""
    mass = 30.0
    weight = mass * GRAVITY_M_S2
    n = 1600
    t_ns = np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64)
    t = t_ns * 1e-9
    walking = t >= 4.0
    phase = np.floor((t - 4.0) / 0.6).astype(int) % 2  # 0: a stands, 1: b stands
    share_a = np.where(walking, np.where(phase == 0, 1.0, 0.0), 0.45 + 0.03 * np.sin(t))
    fz_true = {"a": weight * share_a, "b": weight * (1.0 - share_a)}
    swing = {"a": walking & (phase == 1), "b": walking & (phase == 0)}
    stance = {"a": walking & (phase == 0), "b": walking & (phase == 1)}
    standing = ~walking & (t > 0.2)

    def ar1(sd: float) -> np.ndarray:
        e = rng.normal(0.0, sd * np.sqrt(1 - 0.9**2), n)
        out = np.empty(n)
        out[0] = rng.normal(0.0, sd)
        for k in range(1, n):
            out[k] = 0.9 * out[k - 1] + e[k]
        return out

    wrench, expected, force_world = {}, {}, {}
    for s in ("a", "b"):
        e = np.zeros((n, 6))
        e[:, 2] = fz_true[s] * np.where(walking, 1.0 + 0.1 * np.sin(2 * np.pi * 1.7 * t), 1.0)
        e[:, 0] = np.where(stance[s], 10.0 * np.sin(2 * np.pi * t / 0.6), 0.0)
        m = e.copy()
        m[:, 2] = ratio[s] * e[:, 2] + ar1(1.0)
        m[:, 0] += ar1(1.5) + (crosstalk * m[:, 2] if s == "a" else 0.0)
        m[:, 1] += ar1(1.5) + (offset_fy if s == "b" else 0.0)
        e[:, 0] = np.where(standing, np.where(s == "a", -crosstalk * m[:, 2], 0.0), e[:, 0])  # no net shear
        m[:, 0] = np.where(standing, ar1(0.5) + (0.0 if s == "b" else 0.0), m[:, 0])
        wrench[s], expected[s], force_world[s] = m, e, m[:, :3]
    return t_ns, standing, mass, force_world, wrench, expected, swing, stance


def test_the_common_weight_error_is_the_models_and_crosstalk_is_told_from_an_offset() -> None:
    rng = np.random.default_rng(1)
    ratio = {"a": 1.03, "b": 1.03}
    t_ns, standing, mass, fw, w, e, swing, stance = _two_feet(rng, ratio, -0.12, 10.0)
    c = standing_check(t_ns, standing, mass, fw, w, e, swing, stance)
    assert c.weight_ratio is not None and abs(c.weight_ratio.value - 1.03) <= c.weight_ratio.half_width + 1e-3
    assert c.model_mass_kg == pytest.approx(30.0 * 1.03, rel=0.003)
    assert c.intervals_s[0][0] == pytest.approx(0.21) and c.intervals_s[0][1] == pytest.approx(3.99)
    for s in ("a", "b"):
        assert abs(c.sensor_load_ratio[s].value - 1.03) <= c.sensor_load_ratio[s].half_width
    shear = {(s, x.channel): x for s, errs in c.shear.items() for x in errs}
    a_fx = shear[("a", "fx")]
    assert a_fx.kind == "crosstalk" and abs(a_fx.crosstalk.value + 0.12) <= a_fx.crosstalk.half_width
    assert a_fx.crosstalk.half_width < 0.02 and not a_fx.offset.excludes_zero
    b_fy = shear[("b", "fy")]
    assert b_fy.kind == "offset" and abs(b_fy.offset.value - 10.0) <= b_fy.offset.half_width
    assert shear[("b", "fx")].kind == shear[("a", "fy")].kind == "none"
    # A sensor that reads 12 % more than the other is not the model's error: no model mass.
    t_ns, standing, mass, fw, w, e, swing, stance = _two_feet(rng, {"a": 0.97, "b": 1.09}, 0.0, 0.0)
    c = standing_check(t_ns, standing, mass, fw, w, e, swing, stance)
    assert c.weight_ratio is not None and c.model_mass_kg is None


def test_the_intervals_cover_the_truth_with_autocorrelated_residuals() -> None:
    """Over 40 draws the 95 % intervals of the cross-talk coefficient, the offset and the load ratio contain
    the truth in at least 85 % of them (independent frames would have them 3× too narrow)."""
    hits = np.zeros(3)
    draws = 40
    for seed in range(draws):
        t_ns, standing, mass, fw, w, e, swing, stance = _two_feet(
            np.random.default_rng(100 + seed), {"a": 1.03, "b": 1.0}, -0.12, 10.0
        )
        c = standing_check(t_ns, standing, mass, fw, w, e, swing, stance)
        a_fx, b_fy = c.shear["a"][0], c.shear["b"][1]
        hits += [
            abs(a_fx.crosstalk.value + 0.12) <= a_fx.crosstalk.half_width,
            abs(b_fy.offset.value - 10.0) <= b_fy.offset.half_width,
            abs(c.sensor_load_ratio["a"].value - 1.03) <= c.sensor_load_ratio["a"].half_width,
        ]
    assert np.all(hits >= 0.85 * draws), hits  # measured 38, 36, 39 of 40


def test_without_standing_there_is_no_weight_ratio() -> None:
    rng = np.random.default_rng(2)
    t_ns, standing, mass, fw, w, e, swing, stance = _two_feet(rng, {"a": 1.0, "b": 1.0}, 0.0, 0.0)
    c = standing_check(t_ns, np.zeros_like(standing), mass, fw, w, e, swing, stance)
    assert c.weight_ratio is None and c.model_mass_kg is None and c.frames == 0 and c.intervals_s == ()
    assert c.to_json()["shear_world_n"] == [None, None]


@pytest.fixture(scope="module")
def icub_profile_trial(tmp_path_factory):
    """12 s on the "icub" sensor profile (3 Hz F/T, 100 Hz encoders, vibration, 3.1 kg payload, Fx reading
    -0.1 Fz), plus a cross-talk fault of +0.08 Fz into the right Fy; it ends standing (11.2-12 s)."""
    pytest.importorskip("mujoco")
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate
    from grf_audit.estimate.align import align
    from grf_audit.io.mcap_writer import write_sensor_streams
    from grf_audit.sim import physics
    from grf_audit.sim.faults import inject_faults, parse_fault
    from grf_audit.sim.sensors import apply_sensor_models, sensor_profile

    profile = sensor_profile("icub")
    rec = physics.simulate_walk(12.0, 5, model_errors=profile.model_errors())
    g_sensors, g_faults = np.random.default_rng(5).spawn(2)
    streams = apply_sensor_models(rec, g_sensors, profile=profile)
    streams = inject_faults(streams, [parse_fault("ft_right.fy:crosstalk:0.08")], g_faults)
    path = tmp_path_factory.mktemp("profile") / "icub_profile.mcap"
    write_sensor_streams(path, streams)
    log, cfg = load_trial(path, None)
    return rec, profile, estimate(log, cfg), align(log, RobotModel.from_config(cfg))


def test_a_simulated_icub_like_robot_shows_its_filter_payload_and_crosstalk(icub_profile_trial) -> None:
    from grf_audit.verdict.response import identify_response
    from grf_audit.verdict.standing import standing_from_estimate

    rec, profile, est, aligned = icub_profile_trial
    assert 1e9 / np.median(np.diff(aligned.t_ns)) == pytest.approx(100.0, rel=0.01)  # the encoders' rate
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    responses = {}
    for s, foot in est.measured_ft_foot.items():
        observable = est.feet[foot].observable & (t_s > 0.3)
        r = identify_response(
            est.t_ns, est.feet[foot].wrench_sole, est.measured_ft_wrench_sole[s], observable
        )
        assert r.source == "identified" and r.lowpass_hz is not None and 2.0 <= r.lowpass_hz <= 4.0, s
        assert r.lowpass_range_hz is not None and r.lowpass_range_hz[0] <= 3.0 <= r.lowpass_range_hz[1]
        responses[s] = r  # measured 2.7 Hz on both, range 2.2-3.7 Hz
    c = standing_from_estimate(est, aligned, responses)
    true_ratio = 1.0 + profile.payload_kg / est.total_mass_kg
    assert c.frames > 50 and c.weight_ratio is not None
    assert abs(c.weight_ratio.value - true_ratio) < 0.005  # 1.0291 against 1.0272 (sensor offsets: ~1 N each)
    assert c.model_mass_kg == pytest.approx(est.total_mass_kg + profile.payload_kg, rel=0.005)
    shear = {(s, x.channel): x for s, errs in c.shear.items() for x in errs}
    for s in ("ft_left", "ft_right"):
        fx = shear[(s, "fx")]
        assert (
            fx.kind == "crosstalk"
            and abs(fx.crosstalk.value - profile.ft_crosstalk[0]) <= fx.crosstalk.half_width
        )
    assert shear[("ft_left", "fy")].kind == "none"
    fy = shear[("ft_right", "fy")]
    assert fy.kind == "crosstalk" and abs(fy.crosstalk.value - 0.08) <= fy.crosstalk.half_width


def test_a_healthy_ideal_trial_has_no_shear_error(sim_trials) -> None:
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate
    from grf_audit.estimate.align import align
    from grf_audit.verdict.standing import standing_from_estimate

    log, cfg = load_trial(sim_trials["healthy"], None)
    c = standing_from_estimate(estimate(log, cfg), align(log, RobotModel.from_config(cfg)))
    assert {x.kind for errs in c.shear.values() for x in errs} == {"none"}
    assert all(abs(r.value - 1.0) < 0.02 for r in c.sensor_load_ratio.values())


def test_icub_stands_heavier_than_its_urdf_and_reads_fz_in_fx(icub_estimate_and_aligned) -> None:
    """Issue 14: standing still the soles sum to 1.026-1.027 × the URDF weight (the model is light, both
    sensors agree); Fx reads a share of Fz under load and about nothing in swing: cross-talk, on both soles."""
    from grf_audit.verdict.response import identify_response
    from grf_audit.verdict.standing import standing_from_estimate

    est, aligned = icub_estimate_and_aligned
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    responses = {
        s: identify_response(
            est.t_ns,
            est.feet[f].wrench_sole,
            est.measured_ft_wrench_sole[s],
            est.feet[f].observable & (t_s > 0.3),
        )
        for s, f in est.measured_ft_foot.items()
    }
    c = standing_from_estimate(est, aligned, responses)
    assert c.frames > 300 and c.intervals_s[0][0] == 0.0  # 0-2.9 s and 3.3-5.2 s
    assert c.weight_ratio is not None and 1.02 < c.weight_ratio.value < 1.035  # 1.0270 ± 0.0005
    assert c.model_mass_kg is not None and 33.7 < c.model_mass_kg < 34.2  # 33.97 kg (URDF 33.08 kg)
    assert np.hypot(*c.shear_world) > 40.0  # 52 N of summed shear where m a ~ 0
    shear = {(s, x.channel): x for s, errs in c.shear.items() for x in errs}
    for s in ("left_sole", "right_sole"):
        fx = shear[(s, "fx")]
        assert fx.kind == "crosstalk", s  # left -0.174 ± 0.012, right -0.139 ± 0.026
        assert -0.2 < fx.crosstalk.value < -0.1 and fx.crosstalk.half_width < 0.04, s
        assert abs(fx.offset.value) < 0.015 * est.total_mass_kg * GRAVITY_M_S2, s  # -0.7 N, 2.1 N in swing
    assert shear[("left_sole", "fy")].kind == "none"


@pytest.fixture(scope="module")
def icub_estimate_and_aligned():
    log_path = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate
    from grf_audit.estimate.align import align

    log, cfg = load_trial(log_path, REPO / "sample_logs" / "robots" / "icub.json", urdf=urdf)
    return estimate(log, cfg), align(log, RobotModel.from_config(cfg))
