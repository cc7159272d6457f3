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

A ``SensorProfile`` makes the robot's sensors like a real robot's (``PROFILES``, ``sensor_profile(name)``; all
off in "ideal", the default, which draws the very same noise as before profiles existed):
- F/T readings through a causal first-order low-pass (a robot's own estimator logged instead of the raw
  sensor, e.g. iCub's sole wrenches at 3 Hz; ``verdict.response.lowpass``, the filter the audit identifies),
- encoders sampled at 100-200 Hz with stamp jitter (the velocity differenced over the driver's own period),
- IMU vibration: sinusoids of 10-50 Hz in the accelerometer (and a share of it in the gyroscope),
- a payload on the trunk that the URDF lacks (``SensorProfile.model_errors`` for the physics),
- Fz-to-shear cross-talk: fx and fy read a fixed share of fz (the raw sensor's, before noise and filter).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grf_audit.robot import suralp
from grf_audit.sim.mjcf import ModelErrors
from grf_audit.sim.signals import SimRecording
from grf_audit.types import F64, I64, ImuStream, JointStream, PressureStream, WrenchStream
from grf_audit.verdict.response import lowpass

EPOCH_BASE_S = 1_750_000_000
VIBRATION_BAND_HZ = (10.0, 50.0)
VIBRATION_LINES = 6  # sinusoids per axis
GYRO_VIBRATION_SHARE = 0.02  # rad/s of gyroscope vibration per m/s² of accelerometer vibration
PAYLOAD_BODY = "trunk"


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
class SensorProfile:
    """How far the simulated robot's sensors are from ideal ones (module docstring); defaults: ideal."""

    name: str = "ideal"
    noise: SensorNoise = field(default_factory=SensorNoise)
    ft_lowpass_hz: float | None = None  # first-order cut-off of the logged F/T readings; None: raw
    encoder_rate_hz: float | None = None  # joint_states rate; None: every control step (1 kHz)
    encoder_stamp_jitter_s: float = 0.0  # standard deviation of the joint_states stamps' jitter
    imu_vibration_rms: float = 0.0  # m/s² per axis of accelerometer vibration in VIBRATION_BAND_HZ
    payload_kg: float = 0.0  # carried on the trunk, absent from the URDF
    ft_crosstalk: tuple[float, float] = (0.0, 0.0)  # fx, fy per N of fz, both F/T sensors

    def __post_init__(self) -> None:
        if self.ft_lowpass_hz is not None and not self.ft_lowpass_hz > 0:
            raise ValueError(f"profile {self.name}: ft_lowpass_hz must be > 0")
        if self.encoder_rate_hz is not None and not 0 < self.encoder_rate_hz <= 1000.0:
            raise ValueError(f"profile {self.name}: encoder_rate_hz must be in (0, 1000] (the control rate)")
        if self.encoder_stamp_jitter_s < 0 or self.imu_vibration_rms < 0 or self.payload_kg < 0:
            raise ValueError(f"profile {self.name}: jitter, vibration and payload must be >= 0")

    def model_errors(self) -> ModelErrors | None:
        """The physics' difference from the URDF: the payload, as extra mass (and inertia) of the trunk."""
        if self.payload_kg == 0.0:
            return None
        trunk = next(b for b in suralp.bodies() if b.name == PAYLOAD_BODY)
        return ModelErrors(mass_scale={PAYLOAD_BODY: 1.0 + self.payload_kg / trunk.mass_kg})


# Real-robot profiles: "filtered" is a robot logging its estimator's wrenches (first order, within the 3-10 Hz
# of issue 14); "real" adds slow encoders, vibration and a 2 % payload; "icub" is what iCub's log shows (3 Hz,
# 100 Hz encoders with jitter, 1.3 m/s² of vibration, a 2.7 % payload, Fx reading -0.1 Fz).
PROFILES: dict[str, SensorProfile] = {
    p.name: p
    for p in (
        SensorProfile(),
        SensorProfile("filtered", ft_lowpass_hz=5.0),
        SensorProfile(
            "real",
            ft_lowpass_hz=8.0,
            encoder_rate_hz=200.0,
            encoder_stamp_jitter_s=0.001,
            imu_vibration_rms=0.5,
            payload_kg=2.3,
        ),
        SensorProfile(
            "icub",
            ft_lowpass_hz=3.0,
            encoder_rate_hz=100.0,
            encoder_stamp_jitter_s=0.002,
            imu_vibration_rms=1.3,
            payload_kg=3.1,
            ft_crosstalk=(-0.1, 0.0),
        ),
    )
}


def sensor_profile(name: str) -> SensorProfile:
    """The profile called ``name``; ValueError naming the valid ones."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown sensor profile {name!r}; profiles are {', '.join(PROFILES)}") from None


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
    # The constant offset each F/T channel was given (sensor -> fx fy fz tx ty tz, N and N·m, sensor frame),
    # before faults: what a calibration of a healthy sensor must find (OUT.truth.parquet's metadata).
    ft_offsets: dict[str, tuple[float, ...]] = field(default_factory=dict)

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
    rec: SimRecording,
    rng: np.random.Generator,
    noise: SensorNoise | None = None,
    profile: SensorProfile | None = None,
) -> SensorStreams:
    """Noisy, biased, quantised sensor streams of a simulated trial, on the log clock, made like a real
    robot's by ``profile`` (default "ideal"; ``noise`` overrides its noise levels)."""
    prof = profile or SensorProfile()
    p = noise or prof.noise
    doc = suralp.config_document()
    # One child generator per sensor: changing one model never changes another's noise. The profile's draws
    # come from a sixth child (spawning it leaves the first five as they were).
    g_epoch, g_imu, g_joint, g_ft, g_pressure, g_profile = rng.spawn(6)
    g_vibration, g_jitter = g_profile.spawn(2)
    epoch_ns = (EPOCH_BASE_S + int(g_epoch.integers(0, 365 * 86400))) * 1_000_000_000 + int(
        g_epoch.integers(0, 1_000_000_000)
    )
    t_ns = rec.t_ns.astype(np.int64) + np.int64(epoch_ns)
    n = rec.n
    dt = float(np.median(np.diff(rec.t_ns))) * 1e-9 if n > 1 else 1e-3

    gyro = rec.imu_angular_velocity_imu + g_imu.normal(0.0, p.gyro_bias_std, 3)
    gyro = _quantise(gyro + g_imu.normal(0.0, p.gyro_noise_std, (n, 3)), p.gyro_lsb)
    accel = rec.imu_specific_force_imu + g_imu.normal(0.0, p.accel_bias_std, 3)
    if prof.imu_vibration_rms > 0:
        shake = _vibration(g_vibration, rec.t_ns.astype(np.float64) * 1e-9, prof.imu_vibration_rms)
        accel = accel + shake
        gyro = gyro + GYRO_VIBRATION_SHARE * shake[:, ::-1]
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
    if prof.encoder_rate_hz is not None and prof.encoder_rate_hz < 1.0 / dt:
        joints = _slow_encoders(joints, dt, prof.encoder_rate_hz, prof.encoder_stamp_jitter_s, g_jitter)

    ft: dict[str, WrenchStream] = {}
    ft_offsets: dict[str, tuple[float, ...]] = {}
    f_lsb = 2.0 * p.ft_force_range / 2**p.ft_bits
    t_lsb = 2.0 * p.ft_torque_range / 2**p.ft_bits
    for s, g in zip(doc["ft_sensors"], g_ft.spawn(len(doc["ft_sensors"])), strict=True):
        side = s["foot"]
        force_offset = g.normal(0.0, p.ft_force_offset_std, 3)
        force = rec.ft_force_sensor[side] + force_offset
        if any(prof.ft_crosstalk):
            force = force + rec.ft_force_sensor[side][:, 2:3] * np.array([*prof.ft_crosstalk, 0.0])
        torque_offset = g.normal(0.0, p.ft_torque_offset_std, 3)
        torque = rec.ft_torque_sensor[side] + torque_offset
        ft_offsets[s["name"]] = tuple(float(v) for v in (*force_offset, *torque_offset))
        force = force + g.normal(0.0, p.ft_force_noise_std, (n, 3))
        torque = torque + g.normal(0.0, p.ft_torque_noise_std, (n, 3))
        force = np.clip(_quantise(force, f_lsb), -p.ft_force_range, p.ft_force_range - f_lsb)
        torque = np.clip(_quantise(torque, t_lsb), -p.ft_torque_range, p.ft_torque_range - t_lsb)
        if prof.ft_lowpass_hz is not None:  # the robot's estimator filters the converter's output
            force = lowpass(t_ns, force, prof.ft_lowpass_hz)
            torque = lowpass(t_ns, torque, prof.ft_lowpass_hz)
        ft[s["name"]] = WrenchStream(
            topic=s["topic"], frame_id=s["frame"], t_ns=t_ns, force_sensor=force, torque_sensor=torque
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
        imu=imu,
        imu_covariance=cov,
        joints=joints,
        ft=ft,
        pressure=pressure,
        epoch_ns=epoch_ns,
        ft_offsets=ft_offsets,
    )


def _slow_encoders(
    joints: JointStream, dt: float, rate_hz: float, jitter_s: float, rng: np.random.Generator
) -> JointStream:
    """Every ``1 / rate_hz``-th sample of a 1 kHz joint stream, its velocity differenced over that period,
    its stamps jittered (kept within 40 % of a period, so that they stay in order)."""
    step = max(1, round(1.0 / (rate_hz * dt)))
    idx = np.arange(0, joints.t_ns.shape[0], step)
    position = joints.position[idx]
    velocity = np.empty_like(position)
    if idx.size > 1:
        velocity[1:] = np.diff(position, axis=0) / (step * dt)
        velocity[0] = velocity[1]
    else:
        velocity[:] = 0.0
    bound = 0.4 * step * dt
    jitter = np.clip(rng.normal(0.0, jitter_s, idx.size), -bound, bound) if jitter_s > 0 else 0.0
    t_ns = joints.t_ns[idx] + np.round(np.asarray(jitter) * 1e9).astype(np.int64)
    return JointStream(
        topic=joints.topic, names=joints.names, t_ns=t_ns, position=position, velocity=velocity
    )


def _vibration(rng: np.random.Generator, t_s: F64, rms_per_axis: float) -> F64:
    """(n, 3) sums of VIBRATION_LINES sinusoids per axis at frequencies in VIBRATION_BAND_HZ, RMS
    ``rms_per_axis``."""
    freq = rng.uniform(*VIBRATION_BAND_HZ, (VIBRATION_LINES, 3))
    phase = rng.uniform(0.0, 2.0 * np.pi, (VIBRATION_LINES, 3))
    amp = rms_per_axis * np.sqrt(2.0 / VIBRATION_LINES)  # each line's RMS is amp / sqrt 2
    return amp * np.sin(2.0 * np.pi * freq[None] * t_s[:, None, None] + phase[None]).sum(axis=1)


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
