"""What the physics simulation hands to the sensor models and the log writer: ideal signals and ground truth.

Every array has one row per control step (1 kHz) and all rows describe the same instant (MuJoCo's
``sensordata`` and ``d.contact`` after ``mj_step`` describe the state before the step: the simulator takes
care that state, sensors and contact forces are logged consistently).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64, I64

SIDES = ("left", "right")


@dataclass(frozen=True)
class SimRecording:
    """Ideal (noise-free) sensor signals and physics ground truth of one simulated trial."""

    t_ns: I64  # (n,) from 0, step 1 ms
    joint_names: tuple[str, ...]  # URDF joint names, columns of the joint arrays
    joint_position: F64  # (n, 12) rad, encoder truth
    joint_velocity: F64  # (n, 12) rad/s
    base_position_world: F64  # (n, 3) trunk origin in the world, m
    base_orientation_xyzw: F64  # (n, 4) trunk frame in the world
    imu_orientation_xyzw: F64  # (n, 4) IMU frame in the world (what an ideal orientation estimate gives)
    imu_angular_velocity_imu: F64  # (n, 3) rad/s, in the IMU frame
    imu_specific_force_imu: F64  # (n, 3) m/s², accelerometer: a_imu - g, in the IMU frame
    # Ankle F/T sensors, per side, in the sensor frame (l_ft_sensor / r_ft_sensor) about its origin, with
    # the robot configuration's sign +1: the wrench the foot exerts on the leg (about +m g / 2 in z standing).
    ft_force_sensor: dict[str, F64]  # side -> (n, 3) N
    ft_torque_sensor: dict[str, F64]  # side -> (n, 3) N·m
    # Ground truth from the engine's contact forces (never recomputed by the estimator):
    contact: dict[str, NDArray[np.bool_]]  # side -> (n,) foot touches the ground
    # side -> (n, 6) fx fy fz mx my mz, ground on foot, in the sole frame, about its origin
    wrench_sole: dict[str, F64]
    cop_sole: dict[str, F64]  # side -> (n, 2) x y in the sole frame, NaN without contact
    point_normal_force: dict[str, F64]  # side -> (n, 4) N, Table I order (p1..p4)
    com_world: F64  # (n, 3) whole-body centre of mass, m
    # (n,) 0 double support/standing, 1 left single support, 2 right single support
    planned_phase: NDArray[np.int8]
    # Per-point contact force (ground on foot) in the sole frame, Table I order; [..., 2] is
    # point_normal_force. Filled by the physics simulation; empty where individual contacts are not modelled.
    point_force_sole: dict[str, F64] = field(default_factory=dict)  # side -> (n, 4, 3) N

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])
