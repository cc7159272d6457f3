"""Sensor models: turn a simulation's ideal signals into what the robot's sensors would have logged.

Every stream is sampled at the control rate (1 kHz) with exact stamps (no latency is modelled; a ``delay``
fault adds one). Per sensor, seeded by the caller's generator:

- IMU gyroscope: white noise 0.002 rad/s, a constant bias of ~0.001 rad/s per axis, 1e-4 rad/s resolution.
- IMU accelerometer (specific force, a - g): white noise 0.02 m/s², constant bias ~0.02 m/s², 1e-3 m/s² LSB.
- IMU orientation estimate: the true orientation turned by a slowly varying error (a few sinusoids of 4-40 s
  period per axis, 0.2° RMS in all), as a filter fusing gyro and accelerometer would drift.
- Joint encoders: absolute encoders of 2^17 counts per revolution; velocity is what a driver computes, the
  difference of the quantised positions over 2 ms (causal; ~0.01 rad/s of quantisation noise, 1 ms lag).
- Ankle F/T sensors: white noise 0.5 N / 0.02 N·m, constant offsets ~1 N / 0.05 N·m per axis, 16-bit
  converters over ±2500 N / ±150 N·m (clipped at the range).
- Foot pressure sensors: white noise 1 N per point, 12-bit converter over 0-2000 N (never negative).

Topic names, frames and point names come from the robot configuration (``suralp.config_document()``).
Time on the log clock is ``rec.t_ns`` plus a start epoch near 1.75e9 s (varied by the seed), int64 ns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.robot import suralp
from grf_audit.sim.signals import SimRecording
from grf_audit.types import F64, I64, ImuStream, JointStream, PressureStream, WrenchStream

EPOCH_BASE_S = 1_750_000_000


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of the sensor models (SI units; std = standard deviation of white noise)."""

    gyro_noise_std: float = 0.002  # rad/s
    gyro_bias_std: float = 0.001  # rad/s, drawn once per axis
    gyro_lsb: float = 1e-4  # rad/s
    accel_noise_std: float = 0.02  # m/s²
    accel_bias_std: float = 0.02  # m/s²
    accel_lsb: float = 1e-3  # m/s²
    orientation_error_rms_deg: float = 0.2  # total angle of the estimate's error, RMS
    encoder_counts_per_rev: int = 2**17
    velocity_window_steps: int = 2  # finite difference span of the encoder velocity
    ft_force_noise_std: float = 0.5  # N
    ft_torque_noise_std: float = 0.02  # N·m
    ft_force_offset_std: float = 1.0  # N
    ft_torque_offset_std: float = 0.05  # N·m
    ft_force_range: float = 2500.0  # N, ± full scale of the 16-bit converter
    ft_torque_range: float = 150.0  # N·m
    ft_bits: int = 16
    pressure_noise_std: float = 1.0  # N
    pressure_range: float = 2000.0  # N, full scale of the converter
    pressure_bits: int = 12


@dataclass(frozen=True)
class ImuCovariance:
    """Diagonal variances the IMU driver reports in sensor_msgs/msg/Imu (rad², (rad/s)², (m/s²)²)."""

    orientation: tuple[float, float, float]
    angular_velocity: tuple[float, float, float]
    linear_acceleration: tuple[float, float, float]


@dataclass(frozen=True)
class SensorStreams:
    """Everything the log writer writes: one stream per sensor, keyed by the configuration's sensor names."""

    imu: ImuStream
    imu_covariance: ImuCovariance
    joints: JointStream
    ft: dict[str, WrenchStream]  # "ft_left" / "ft_right"
    pressure: dict[str, PressureStream]  # "pressure_left" / "pressure_right"
    epoch_ns: int = 0  # log clock minus simulation clock

    @property
    def start_ns(self) -> int:
        """Log time of the first message (the origin of fault times)."""
        return int(min(int(t[0]) for t in self._stamps() if t.size))

    def message_count(self) -> int:
        return int(sum(t.shape[0] for t in self._stamps()))

    def _stamps(self) -> list[I64]:
        return [
            self.imu.t_ns,
            self.joints.t_ns,
            *(s.t_ns for s in self.ft.values()),
            *(s.t_ns for s in self.pressure.values()),
        ]


def apply_sensor_models(
    rec: SimRecording, rng: np.random.Generator, noise: SensorNoise | None = None
) -> SensorStreams:
    """Noisy, biased, quantised sensor streams of a simulated trial, on the log clock."""
    p = noise or SensorNoise()
    doc = suralp.config_document()
    # One child generator per sensor: changing one model never changes another's noise.
    g_epoch, g_imu, g_joint, g_ft, g_pressure = rng.spawn(5)
    epoch_ns = (EPOCH_BASE_S + int(g_epoch.integers(0, 365 * 86400))) * 1_000_000_000 + int(
        g_epoch.integers(0, 1_000_000_000)
    )
    t_ns = rec.t_ns.astype(np.int64) + np.int64(epoch_ns)
    n = rec.n
    dt = float(np.median(np.diff(rec.t_ns))) * 1e-9 if n > 1 else 1e-3

    gyro = rec.imu_angular_velocity_imu + g_imu.normal(0.0, p.gyro_bias_std, 3)
    gyro = _quantise(gyro + g_imu.normal(0.0, p.gyro_noise_std, (n, 3)), p.gyro_lsb)
    accel = rec.imu_specific_force_imu + g_imu.normal(0.0, p.accel_bias_std, 3)
    accel = _quantise(accel + g_imu.normal(0.0, p.accel_noise_std, (n, 3)), p.accel_lsb)
    err_rms = np.deg2rad(p.orientation_error_rms_deg)
    err = _slow_error(g_imu, rec.t_ns.astype(np.float64) * 1e-9, float(err_rms / np.sqrt(3.0)))
    orientation = _quat_mul(rec.imu_orientation_xyzw, _quat_from_rotvec(err))
    imu = ImuStream(
        topic=doc["imu"]["topic"],
        frame_id="imu",
        t_ns=t_ns,
        angular_velocity_imu=gyro,
        specific_force_imu=accel,
        orientation_xyzw=orientation,
    )
    cov = ImuCovariance(
        orientation=(float(err_rms**2 / 3),) * 3,
        angular_velocity=(p.gyro_noise_std**2,) * 3,
        linear_acceleration=(p.accel_noise_std**2,) * 3,
    )

    lsb = 2.0 * np.pi / p.encoder_counts_per_rev
    position = _quantise(rec.joint_position, lsb)
    k = p.velocity_window_steps
    velocity = np.empty_like(position)
    if n > k:
        velocity[k:] = (position[k:] - position[:-k]) / (k * dt)
        velocity[:k] = velocity[k]
    else:
        velocity[:] = rec.joint_velocity
    joints = JointStream(
        topic=doc["joint_states"]["topic"],
        names=tuple(rec.joint_names),
        t_ns=t_ns,
        position=position,
        velocity=velocity,
    )

    ft: dict[str, WrenchStream] = {}
    f_lsb = 2.0 * p.ft_force_range / 2**p.ft_bits
    t_lsb = 2.0 * p.ft_torque_range / 2**p.ft_bits
    for s, g in zip(doc["ft_sensors"], g_ft.spawn(len(doc["ft_sensors"])), strict=True):
        side = s["foot"]
        force = rec.ft_force_sensor[side] + g.normal(0.0, p.ft_force_offset_std, 3)
        torque = rec.ft_torque_sensor[side] + g.normal(0.0, p.ft_torque_offset_std, 3)
        force = force + g.normal(0.0, p.ft_force_noise_std, (n, 3))
        torque = torque + g.normal(0.0, p.ft_torque_noise_std, (n, 3))
        ft[s["name"]] = WrenchStream(
            topic=s["topic"],
            frame_id=s["frame"],
            t_ns=t_ns,
            force_sensor=np.clip(_quantise(force, f_lsb), -p.ft_force_range, p.ft_force_range - f_lsb),
            torque_sensor=np.clip(_quantise(torque, t_lsb), -p.ft_torque_range, p.ft_torque_range - t_lsb),
        )

    pressure: dict[str, PressureStream] = {}
    p_lsb = p.pressure_range / 2**p.pressure_bits
    for s, g in zip(doc["pressure_sensors"], g_pressure.spawn(len(doc["pressure_sensors"])), strict=True):
        side = s["foot"]
        foot = doc["feet"][side]
        force = rec.point_normal_force[side] + g.normal(
            0.0, p.pressure_noise_std, rec.point_normal_force[side].shape
        )
        pressure[s["name"]] = PressureStream(
            topic=s["topic"],
            frame_id=foot["sole_frame"],
            point_names=tuple(cp["name"] for cp in foot["contact_points"]),
            t_ns=t_ns,
            normal_force=np.clip(_quantise(force, p_lsb), 0.0, p.pressure_range - p_lsb),
        )
    return SensorStreams(
        imu=imu, imu_covariance=cov, joints=joints, ft=ft, pressure=pressure, epoch_ns=epoch_ns
    )


def _quantise(x: F64, lsb: float) -> F64:
    return np.round(np.asarray(x, dtype=np.float64) / lsb) * lsb


def _slow_error(rng: np.random.Generator, t_s: F64, rms_per_axis: float) -> F64:
    """(n, 3) smooth error angles: three sinusoids per axis, periods 4-40 s, RMS ``rms_per_axis``."""
    periods = rng.uniform(4.0, 40.0, (3, 3))
    phases = rng.uniform(0.0, 2.0 * np.pi, (3, 3))
    weights = rng.uniform(0.5, 1.0, (3, 3))
    # A sum of sinusoids with amplitudes w has RMS sqrt(sum w²/2): scale to the wanted RMS per axis.
    amps = weights * (rms_per_axis / np.sqrt((weights**2).sum(axis=1, keepdims=True) / 2.0))
    arg = 2.0 * np.pi * t_s[:, None, None] / periods[None] + phases[None]
    return (amps[None] * np.sin(arg)).sum(axis=2)


def _quat_from_rotvec(v: F64) -> F64:
    angle = np.linalg.norm(v, axis=1)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 at zero angle.
    scale = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.column_stack([v * scale[:, None], np.cos(half)])


def _quat_mul(a: F64, b: F64) -> F64:
    """Hamilton product of (n, 4) xyzw quaternions."""
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.column_stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )
