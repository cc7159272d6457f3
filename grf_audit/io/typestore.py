"""The ROS message types grf_audit reads and writes: ROS 2 Humble's standard types plus our FootPressure.

One place registers ``grf_audit_msgs/msg/FootPressure`` (text in ``schemas/msg``) so that the writer, the
reader and the tests agree on it.
"""

from __future__ import annotations

from functools import cache

import grf_audit_schemas
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

IMU = "sensor_msgs/msg/Imu"
JOINT_STATE = "sensor_msgs/msg/JointState"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
FOOT_PRESSURE = "grf_audit_msgs/msg/FootPressure"
AUDIT_TYPES = (IMU, JOINT_STATE, WRENCH_STAMPED, FOOT_PRESSURE)


@cache
def default_typestore() -> Typestore:
    """ROS 2 Humble's types and ours. Cached: treat it as read-only."""
    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(grf_audit_schemas.message_definition(FOOT_PRESSURE), FOOT_PRESSURE))
    return store


@cache
def ros2msg_schema(type_name: str) -> bytes:
    """The MCAP ``ros2msg`` schema text of a type: its fields, then each dependency after a ``MSG:`` line."""
    text, _ = default_typestore().generate_msgdef(type_name, ros_version=2)
    return text.encode()
