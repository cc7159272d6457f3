"""The vectorised CDR codec against rosbags' serialiser: bit-identical both ways, and strict on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from grf_audit.io.cdr import CdrError, decode_rows, encode_rows, layout_of
from grf_audit.io.mcap_writer import imu_channel, joint_channel, pressure_channel, wrench_channel
from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED, default_typestore
from grf_audit.types import ImuStream, JointStream, PressureStream, WrenchStream

STORE = default_typestore()
T = STORE.types


def _header(t_ns: int, frame: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame
    )


def _rosbags_bytes(type_name: str, msg) -> bytes:
    return bytes(STORE.serialize_cdr(msg, type_name))


def _streams(rng: np.random.Generator, n: int, frame: str, names: tuple[str, ...]):
    t = np.sort(rng.integers(1_700_000_000 * 10**9, 1_800_000_000 * 10**9, n)).astype(np.int64)
    q = rng.normal(size=(n, 4))
    imu = ImuStream(
        "/imu",
        frame,
        t,
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 3)),
        q / np.linalg.norm(q, axis=1)[:, None],
    )
    joints = JointStream("/js", names, t, rng.normal(size=(n, len(names))), rng.normal(size=(n, len(names))))
    wrench = WrenchStream("/ft", frame, t, rng.normal(size=(n, 3)) * 500, rng.normal(size=(n, 3)))
    pressure = PressureStream("/p", frame, ("p1", "p2", "p3"), t, rng.uniform(0, 500, (n, 3)))
    return imu, joints, wrench, pressure


@pytest.mark.parametrize("frame", ["", "a", "imu", "l_ft_sensor", "a_much_longer_frame_name"])
@pytest.mark.parametrize("names", [(), ("j",), ("l_hip_yaw", "knee", "x")])
def test_encoder_is_bit_identical_to_rosbags(frame: str, names: tuple[str, ...]) -> None:
    rng = np.random.default_rng(len(frame) * 7 + len(names))
    n = 5
    imu, joints, wrench, pressure = _streams(rng, n, frame, names)
    cov = (1e-4, 2e-4, 3e-4)
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    for ch, make in [
        (
            imu_channel(imu, cov, cov, cov),
            lambda i: T[IMU](
                header=_header(int(imu.t_ns[i]), frame),
                orientation=Q(*imu.orientation_xyzw[i]),
                orientation_covariance=np.diag(cov).ravel(),
                angular_velocity=V(*imu.angular_velocity_imu[i]),
                angular_velocity_covariance=np.diag(cov).ravel(),
                linear_acceleration=V(*imu.specific_force_imu[i]),
                linear_acceleration_covariance=np.diag(cov).ravel(),
            ),
        ),
        (
            joint_channel(joints),
            lambda i: T[JOINT_STATE](
                header=_header(int(joints.t_ns[i]), ""),
                name=list(names),
                position=joints.position[i].copy(),
                velocity=joints.velocity[i].copy(),
                effort=np.zeros(0),
            ),
        ),
        (
            wrench_channel(wrench),
            lambda i: T[WRENCH_STAMPED](
                header=_header(int(wrench.t_ns[i]), frame),
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=V(*wrench.force_sensor[i]), torque=V(*wrench.torque_sensor[i])
                ),
            ),
        ),
        (
            pressure_channel(pressure),
            lambda i: T[FOOT_PRESSURE](
                header=_header(int(pressure.t_ns[i]), frame),
                point_names=["p1", "p2", "p3"],
                normal_force=pressure.normal_force[i].copy(),
            ),
        ),
    ]:
        rows = encode_rows(ch.layout, ch.values, n)
        for i in range(n):
            expected = _rosbags_bytes(ch.type_name, make(i))
            assert rows[i].tobytes() == expected, (ch.type_name, i)
            # ... and rosbags decodes our bytes back to the same numbers.
            back = STORE.deserialize_cdr(rows[i].tobytes(), ch.type_name)
            assert back.header.stamp.sec * 10**9 + back.header.stamp.nanosec == int(ch.t_ns[i])


def test_decoder_matches_rosbags_and_reports_strings() -> None:
    rng = np.random.default_rng(3)
    msgs = [
        T[JOINT_STATE](
            header=_header(10**18 + i, "base"),
            name=["a", "bb", "ccc"],
            position=rng.normal(size=3),
            velocity=np.zeros(0),
            effort=rng.normal(size=3),
        )
        for i in range(4)
    ]
    raw = [_rosbags_bytes(JOINT_STATE, m) for m in msgs]
    lay = layout_of(STORE, JOINT_STATE, raw[0])
    assert lay.strings == {"header.frame_id": "base", "name": ("a", "bb", "ccc")}
    rows = np.frombuffer(b"".join(raw), dtype=np.uint8).reshape(len(raw), -1)
    assert lay.matches(rows).all()
    out = decode_rows(lay, rows)
    np.testing.assert_array_equal(out["position"], np.array([m.position for m in msgs]))
    np.testing.assert_array_equal(out["effort"], np.array([m.effort for m in msgs]))
    assert out["velocity"].shape == (4, 0)
    # A message with another name differs in its structural bytes: it does not match this layout.
    other = _rosbags_bytes(
        JOINT_STATE,
        T[JOINT_STATE](
            header=_header(5, "base"),
            name=["a", "bx", "ccc"],
            position=np.zeros(3),
            velocity=np.zeros(0),
            effort=np.zeros(3),
        ),
    )
    assert len(other) == lay.size
    assert not lay.matches(np.frombuffer(other, dtype=np.uint8)[None, :]).any()


def test_big_endian_cdr_decodes() -> None:
    m = T[WRENCH_STAMPED](
        header=_header(123_456_789_012, "f"),
        wrench=T["geometry_msgs/msg/Wrench"](
            force=T["geometry_msgs/msg/Vector3"](x=1.5, y=-2.0, z=700.25),
            torque=T["geometry_msgs/msg/Vector3"](x=0.0, y=1e-3, z=-4.0),
        ),
    )
    be = bytes(STORE.serialize_cdr(m, WRENCH_STAMPED, little_endian=False))
    lay = layout_of(STORE, WRENCH_STAMPED, be)
    assert not lay.little_endian
    out = decode_rows(lay, np.frombuffer(be, dtype=np.uint8)[None, :])
    assert out["wrench.force.z"][0] == 700.25 and out["header.stamp.sec"][0] == 123


def test_bad_messages_raise_cdr_error() -> None:
    good = _rosbags_bytes(
        FOOT_PRESSURE,
        T[FOOT_PRESSURE](header=_header(1, "l_sole"), point_names=["p1"], normal_force=np.ones(1)),
    )
    with pytest.raises(CdrError, match="needs bytes"):
        layout_of(STORE, FOOT_PRESSURE, good[:-9])
    with pytest.raises(CdrError, match="XCDR2"):
        layout_of(STORE, FOOT_PRESSURE, b"\x00\x07\x00\x00" + good[4:])
    # A sequence count far beyond the message: corruption, not an allocation.
    bad = bytearray(good)
    bad[4 + 8 + 4 + 8 : 4 + 8 + 4 + 8 + 4] = (10**6).to_bytes(4, "little")
    with pytest.raises(CdrError):
        layout_of(STORE, FOOT_PRESSURE, bytes(bad))
    with pytest.raises(CdrError, match="fields end at byte"):
        layout_of(STORE, FOOT_PRESSURE, good + bytes(16))
