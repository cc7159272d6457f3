"""Sensor models: noise levels, quantisation, clocks and configuration-driven names."""

from __future__ import annotations

import numpy as np
from synthetic_trial import standing_recording

from grf_audit.robot import suralp
from grf_audit.sim.sensors import EPOCH_BASE_S, SensorNoise, apply_sensor_models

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
