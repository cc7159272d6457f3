"""A synthetic SimRecording for I/O tests: a SURALP-like robot standing and swaying (no physics engine).

Constant loads plus sinusoids: total vertical force m g shared between the feet, each foot's load shared
between its four corners, joints and IMU swaying slowly. Enough to exercise sensor models, faults, writer
and reader; not a dynamics test.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from grf_audit.robot import suralp
from grf_audit.sim.signals import SIDES, SimRecording

G = 9.81


def standing_recording(duration_s: float = 2.0, seed: int = 0) -> SimRecording:
    rng = np.random.default_rng(seed)
    n = round(duration_s * 1000)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    t = t_ns * 1e-9
    sway = np.sin(2 * np.pi * 0.5 * t)  # lateral sway, 0.5 Hz
    names = tuple(suralp.joint_names())
    q = 0.1 * np.sin(
        2 * np.pi * rng.uniform(0.2, 1.0, len(names)) * t[:, None] + rng.uniform(0, 6, len(names))
    )
    qd = np.gradient(q, 1e-3, axis=0)
    tilt = 0.01 * sway  # rad about x
    quat = np.column_stack([np.sin(tilt / 2), np.zeros(n), np.zeros(n), np.cos(tilt / 2)])
    weight = suralp.TOTAL_MASS_KG * G
    share = {"left": 0.5 + 0.2 * sway, "right": 0.5 - 0.2 * sway}
    ft_force, ft_torque, wrench, cop, points, contact = {}, {}, {}, {}, {}, {}
    for side in SIDES:
        fz = weight * share[side]
        ft_force[side] = np.column_stack([2.0 * sway, 1.0 * sway, fz - 2.2 * G])
        ft_torque[side] = np.column_stack([3.0 * sway, -2.0 * sway, 0.1 * sway])
        wrench[side] = np.column_stack([2.0 * sway, 1.0 * sway, fz, 3.0 * sway, -2.0 * sway, 0.1 * sway])
        cop[side] = np.column_stack([2.0 * sway / fz, -3.0 * sway / fz])  # x = -my/fz, y = mx/fz
        w = np.array([0.22, 0.28, 0.22, 0.28])
        points[side] = fz[:, None] * w[None, :]
        contact[side] = np.ones(n, dtype=bool)
    return SimRecording(
        t_ns=t_ns,
        joint_names=names,
        joint_position=q,
        joint_velocity=qd,
        base_position_world=np.column_stack([np.zeros(n), 0.01 * sway, np.full(n, 0.75)]),
        base_orientation_xyzw=quat,
        imu_orientation_xyzw=quat,
        imu_angular_velocity_imu=np.column_stack([np.gradient(tilt, 1e-3), np.zeros(n), np.zeros(n)]),
        imu_specific_force_imu=np.column_stack([np.zeros(n), G * np.sin(tilt), G * np.cos(tilt)]),
        ft_force_sensor=ft_force,
        ft_torque_sensor=ft_torque,
        contact=contact,
        wrench_sole=wrench,
        cop_sole=cop,
        point_normal_force=points,
        com_world=np.column_stack([np.zeros(n), 0.01 * sway, np.full(n, 0.67)]),
        planned_phase=np.zeros(n, dtype=np.int8),
    )


def write_two_shape_mcap(path: Path, duration_s: float, seed: int) -> Path:
    """A standing trial written in small chunks (16 kB) whose IMU frame id changes length half-way, so that
    its IMU messages come in two shapes: for the readers' batch and split paths."""
    from dataclasses import replace

    from grf_audit.io.mcap_writer import sensor_channels, write_mcap
    from grf_audit.sim.sensors import apply_sensor_models

    streams = apply_sensor_models(standing_recording(duration_s), np.random.default_rng(seed))
    chans = sensor_channels(streams)
    imu = next(c for c in chans if c.topic == "/imu")
    half = imu.t_ns.size // 2
    second = sensor_channels(
        replace(streams, imu=replace(streams.imu, frame_id="imu_link_with_a_longer_name"))
    )[0]
    assert second.topic == "/imu"
    first = replace(imu, t_ns=imu.t_ns[:half], values={k: v[:half] for k, v in imu.values.items()})
    later = replace(second, t_ns=second.t_ns[half:], values={k: v[half:] for k, v in second.values.items()})
    write_mcap(path, [first, later, *[c for c in chans if c.topic != "/imu"]], {}, chunk_size=16 * 1024)
    return path


def spill_files(directory: Path) -> dict[str, bytes]:
    """Every raw column file under a spill directory, by its path there."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*.bin"))}
