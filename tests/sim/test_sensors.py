"""Sensor models: noise levels, quantisation, clocks and configuration-driven names."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_trial import standing_recording

from grf_audit.robot import suralp
from grf_audit.sim.sensors import (
    EPOCH_BASE_S,
    PROFILES,
    SensorNoise,
    SensorProfile,
    apply_sensor_models,
    sensor_profile,
)
from grf_audit.verdict.response import lowpass

REC = standing_recording(4.0, seed=1)


def test_streams_follow_the_configuration_and_log_clock() -> None:
    s = apply_sensor_models(REC, np.random.default_rng(0))
    doc = suralp.config_document()
    assert s.imu.topic == doc["imu"]["topic"] and s.imu.frame_id == "imu"
    assert s.joints.topic == "/joint_states" and s.joints.names == tuple(suralp.joint_names())
    assert {n: w.topic for n, w in s.ft.items()} == {"ft_left": "/ft/left", "ft_right": "/ft/right"}
    assert {n: w.frame_id for n, w in s.ft.items()} == {"ft_left": "l_ft_sensor", "ft_right": "r_ft_sensor"}
    assert {n: p.frame_id for n, p in s.pressure.items()} == {
        "pressure_left": "l_sole",
        "pressure_right": "r_sole",
    }
    assert all(p.point_names == ("p1", "p2", "p3", "p4") for p in s.pressure.values())
    for stream in (s.imu, s.joints, *s.ft.values(), *s.pressure.values()):
        assert stream.t_ns.dtype == np.int64
        np.testing.assert_array_equal(stream.t_ns - REC.t_ns, s.epoch_ns)
    assert EPOCH_BASE_S * 10**9 <= s.epoch_ns < (EPOCH_BASE_S + 366 * 86400) * 10**9
    assert s.start_ns == s.epoch_ns and s.message_count() == 6 * REC.n


def test_seed_varies_noise_and_epoch_and_repeats_exactly() -> None:
    a = apply_sensor_models(REC, np.random.default_rng(0))
    b = apply_sensor_models(REC, np.random.default_rng(0))
    c = apply_sensor_models(REC, np.random.default_rng(1))
    np.testing.assert_array_equal(a.ft["ft_left"].force_sensor, b.ft["ft_left"].force_sensor)
    assert a.epoch_ns == b.epoch_ns != c.epoch_ns
    assert not np.array_equal(a.ft["ft_left"].force_sensor, c.ft["ft_left"].force_sensor)


def test_noise_bias_and_quantisation_levels() -> None:
    p = SensorNoise()
    s = apply_sensor_models(REC, np.random.default_rng(2))
    gyro_err = s.imu.angular_velocity_imu - REC.imu_angular_velocity_imu
    assert np.all(np.abs(gyro_err.mean(axis=0)) < 5 * p.gyro_bias_std)
    np.testing.assert_allclose(gyro_err.std(axis=0), p.gyro_noise_std, rtol=0.15)
    acc_err = s.imu.specific_force_imu - REC.imu_specific_force_imu
    np.testing.assert_allclose(acc_err.std(axis=0), p.accel_noise_std, rtol=0.1)
    # Encoders: positions on the 2^17 counts/rev grid, within half a count of the truth.
    lsb = 2 * np.pi / p.encoder_counts_per_rev
    counts = s.joints.position / lsb
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    assert np.abs(s.joints.position - REC.joint_position).max() <= lsb / 2 + 1e-12
    vel_err = s.joints.velocity - REC.joint_velocity
    assert 0.002 < vel_err.std() < 0.05
    for side, name in (("left", "ft_left"), ("right", "ft_right")):
        f_err = s.ft[name].force_sensor - REC.ft_force_sensor[side]
        np.testing.assert_allclose(f_err.std(axis=0), p.ft_force_noise_std, rtol=0.1)
        assert np.all(np.abs(f_err.mean(axis=0)) < 5 * p.ft_force_offset_std)
        f_lsb = 2 * p.ft_force_range / 2**p.ft_bits
        np.testing.assert_allclose(
            s.ft[name].force_sensor / f_lsb, np.round(s.ft[name].force_sensor / f_lsb), atol=1e-6
        )
        pr = s.pressure[f"pressure_{side}"].normal_force
        assert pr.min() >= 0.0
        np.testing.assert_allclose((pr - REC.point_normal_force[side]).std(), p.pressure_noise_std, rtol=0.15)


def test_orientation_error_is_small_and_slow() -> None:
    s = apply_sensor_models(REC, np.random.default_rng(3))
    q, q0 = s.imu.orientation_xyzw, REC.imu_orientation_xyzw
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    angle = np.rad2deg(2 * np.arccos(np.clip(np.abs((q * q0).sum(axis=1)), 0, 1)))
    assert 0.0 < angle.max() < 1.0
    # Slowly varying: the error changes far less in 1 ms than its size.
    assert np.abs(np.diff(angle)).max() < 0.01


# --- real-robot profiles ---


def test_the_ideal_profile_is_the_default_and_profiles_are_named() -> None:
    a = apply_sensor_models(REC, np.random.default_rng(4))
    b = apply_sensor_models(REC, np.random.default_rng(4), profile=sensor_profile("ideal"))
    for name in a.ft:
        np.testing.assert_array_equal(a.ft[name].force_sensor, b.ft[name].force_sensor)
    np.testing.assert_array_equal(a.imu.specific_force_imu, b.imu.specific_force_imu)
    assert set(PROFILES) == {"ideal", "filtered", "real", "icub"}
    assert sensor_profile("ideal").model_errors() is None
    with pytest.raises(ValueError, match="profiles are ideal, filtered, real, icub"):
        sensor_profile("atlas")
    with pytest.raises(ValueError, match="encoder_rate_hz"):
        SensorProfile("x", encoder_rate_hz=2000.0)


def test_filtered_ft_is_the_raw_reading_through_a_first_order_lowpass() -> None:
    """The same noise drawn, the profile's F/T reading is the ideal profile's through the low-pass, every
    channel; the other streams are untouched."""
    raw = apply_sensor_models(REC, np.random.default_rng(5))
    prof = SensorProfile("f", ft_lowpass_hz=5.0)
    out = apply_sensor_models(REC, np.random.default_rng(5), profile=prof)
    for name, w in out.ft.items():
        np.testing.assert_allclose(w.force_sensor, lowpass(w.t_ns, raw.ft[name].force_sensor, 5.0), atol=1e-9)
        np.testing.assert_allclose(
            w.torque_sensor, lowpass(w.t_ns, raw.ft[name].torque_sensor, 5.0), atol=1e-9
        )
        # The sensor's white noise (0.5 N at 1 kHz) is cut to an eighth (a noise bandwidth of π/2 · 5 Hz).
        side = "left" if name == "ft_left" else "right"
        err = w.force_sensor - lowpass(w.t_ns, REC.ft_force_sensor[side], 5.0)
        assert np.all(np.std(err, axis=0) < 0.25 * SensorNoise().ft_force_noise_std)  # 0.07-0.10 N
    np.testing.assert_array_equal(out.joints.position, raw.joints.position)
    np.testing.assert_array_equal(
        out.pressure["pressure_left"].normal_force, raw.pressure["pressure_left"].normal_force
    )


@pytest.mark.parametrize(("rate_hz", "jitter_s"), [(100.0, 0.002), (200.0, 0.001)])
def test_slow_encoders_sample_at_their_rate_with_jittered_stamps(rate_hz: float, jitter_s: float) -> None:
    raw = apply_sensor_models(REC, np.random.default_rng(6))
    prof = SensorProfile("e", encoder_rate_hz=rate_hz, encoder_stamp_jitter_s=jitter_s)
    out = apply_sensor_models(REC, np.random.default_rng(6), profile=prof)
    j = out.joints
    step = round(1000 / rate_hz)
    assert j.t_ns.shape[0] == -(-REC.n // step)
    assert np.all(np.diff(j.t_ns) > 0)
    nominal = raw.joints.t_ns[::step]
    jitter = (j.t_ns - nominal) * 1e-9
    assert jitter_s * 0.85 < np.std(jitter) < jitter_s * 1.15
    assert np.abs(jitter).max() <= 0.4 * step * 1e-3
    np.testing.assert_array_equal(j.position, raw.joints.position[::step])  # sampled at the nominal instant
    np.testing.assert_allclose(j.velocity[1:], np.diff(j.position, axis=0) / (step * 1e-3))
    assert out.imu.t_ns.shape[0] == REC.n  # the other streams keep the control rate


def test_imu_vibration_has_its_size_and_band() -> None:
    raw = apply_sensor_models(REC, np.random.default_rng(7))
    out = apply_sensor_models(
        REC, np.random.default_rng(7), profile=SensorProfile("v", imu_vibration_rms=1.3)
    )
    shake = out.imu.specific_force_imu - raw.imu.specific_force_imu
    np.testing.assert_allclose(np.sqrt(np.mean(shake**2, axis=0)), 1.3, rtol=0.1)
    spectrum = np.abs(np.fft.rfft(shake, axis=0)) ** 2
    f = np.fft.rfftfreq(shake.shape[0], 1e-3)
    in_band = (f >= 10.0) & (f <= 50.0)
    assert spectrum[in_band].sum() > 0.99 * spectrum.sum()
    gyro = out.imu.angular_velocity_imu - raw.imu.angular_velocity_imu
    assert 0.01 < np.sqrt(np.mean(gyro**2)) < 0.05


def test_crosstalk_reads_a_share_of_fz_in_the_shear_channels() -> None:
    raw = apply_sensor_models(REC, np.random.default_rng(8))
    out = apply_sensor_models(
        REC, np.random.default_rng(8), profile=SensorProfile("c", ft_crosstalk=(-0.1, 0.05))
    )
    for side, name in (("left", "ft_left"), ("right", "ft_right")):
        d = out.ft[name].force_sensor - raw.ft[name].force_sensor
        fz = REC.ft_force_sensor[side][:, 2]
        f_lsb = 2 * 2500.0 / 2**16  # one converter step of rounding either way
        np.testing.assert_allclose(d[:, 0], -0.1 * fz, atol=f_lsb)
        np.testing.assert_allclose(d[:, 1], 0.05 * fz, atol=f_lsb)
        assert np.all(d[:, 2] == 0.0)


def test_a_payload_is_extra_trunk_mass_for_the_physics() -> None:
    from grf_audit.robot import suralp

    errors = SensorProfile("p", payload_kg=3.0).model_errors()
    assert errors is not None and set(errors.mass_scale) == {"trunk"}
    trunk = next(b for b in suralp.bodies() if b.name == "trunk")
    assert trunk.mass_kg * errors.mass_scale["trunk"] == pytest.approx(trunk.mass_kg + 3.0)
    # What the F/T sensors then weigh: test_standing.py (a simulated trial on the icub profile).


def test_a_profiles_crosstalk_is_listed_with_the_injected_faults(tmp_path) -> None:
    import json

    from grf_audit.sim.faults import FaultSpec
    from grf_audit.sim.sensors import sensor_profile
    from grf_audit.sim.simulate import write_trial

    bias = FaultSpec("ft_right", "fz", "bias", 50.0, 1.0)
    res = write_trial(tmp_path / "t.mcap", REC, seed=1, faults=[bias], profile=sensor_profile("icub"))
    listed = json.loads(res.faults_path.read_text())
    assert [(f["sensor"], f["channel"], f["type"], f["magnitude"]) for f in listed] == [
        ("ft_left", "fx", "crosstalk", -0.1),
        ("ft_right", "fx", "crosstalk", -0.1),
        ("ft_right", "fz", "bias", 50.0),
    ]
    ideal = write_trial(tmp_path / "i.mcap", REC, seed=1, faults=[bias])
    assert len(json.loads(ideal.faults_path.read_text())) == 1
