"""Small frozen dataclasses of NumPy arrays passed between the pipeline's stages.

Time is int64 nanoseconds of the log's clock (``t_ns``); every quantity is SI; frames are named in fields.
No per-sample Python objects: each stream is a handful of arrays with one row per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True)
class ImuStream:
    """sensor_msgs/msg/Imu samples, in the sensor frame ``frame_id``."""

    topic: str
    frame_id: str
    t_ns: I64  # (n,)
    angular_velocity_imu: F64  # (n, 3) rad/s
    specific_force_imu: F64  # (n, 3) m/s², what an accelerometer measures: a - g
    orientation_xyzw: F64 | None  # (n, 4) sensor frame in the world, or None when the log has no estimate


@dataclass(frozen=True)
class JointStream:
    """sensor_msgs/msg/JointState samples; columns follow ``names``."""

    topic: str
    names: tuple[str, ...]
    t_ns: I64  # (n,)
    position: F64  # (n, j) rad (or m for prismatic)
    velocity: F64 | None  # (n, j) rad/s, None when the log has none


@dataclass(frozen=True)
class WrenchStream:
    """geometry_msgs/msg/WrenchStamped samples, in the sensor frame ``frame_id`` about its origin."""

    topic: str
    frame_id: str
    t_ns: I64
    force_sensor: F64  # (n, 3) N
    torque_sensor: F64  # (n, 3) N·m


@dataclass(frozen=True)
class PressureStream:
    """grf_audit_msgs/msg/FootPressure samples: one normal force per contact point."""

    topic: str
    frame_id: str
    point_names: tuple[str, ...]
    t_ns: I64
    normal_force: F64  # (n, k) N, positive when the ground pushes the sole up


@dataclass(frozen=True)
class PoseStream:
    """Motion capture of one body: geometry_msgs/msg/PoseStamped (or TransformStamped, nav_msgs/msg/Odometry)
    samples, the body's pose in the capture system's world frame ``frame_id``."""

    topic: str
    frame_id: str
    t_ns: I64  # (n,)
    position_world: F64  # (n, 3) m
    orientation_xyzw: F64  # (n, 4) body frame in the world


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) * 1e-9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@dataclass(frozen=True)
class StreamIssue:
    """Something wrong with a stream that the audit works around and reports (the reader's findings).

    kind: "non_finite" | "gap" | "duplicate_stamps" | "non_monotonic" | "clock_jump" | "out_of_order" |
    "started_late" | "stopped_early" | "unusable" (an optional stream the audit leaves out: motion capture absent,
    of another type or undecodable). Times are the log's clock, ns; ``detail`` is one line for the report.
    """

    topic: str
    kind: str
    start_ns: int
    end_ns: int
    detail: str


@dataclass(frozen=True)
class TrialLog:
    """Everything an audit reads from one recording."""

    path: str
    start_ns: int  # time of the first message of the log: the origin of every ``*_s`` in reports
    end_ns: int
    topics: tuple[TopicInfo, ...]
    imu: ImuStream | None
    joints: JointStream | None
    wrenches: dict[str, WrenchStream] = field(default_factory=dict)  # keyed by topic
    pressures: dict[str, PressureStream] = field(default_factory=dict)  # keyed by topic
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # MCAP metadata records by name
    issues: tuple[StreamIssue, ...] = ()  # problems found in the audit's streams (``grf_audit.io.checks``)
    mocap: PoseStream | None = None  # motion capture of the configured body, where the log has it
