"""align(): one timeline (joint stamps), interpolated IMU, sensors resampled with honest gaps, URDF names."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from grf_audit.errors import ConfigError, InputError
from grf_audit.estimate.align import align
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.robot.model import RobotModel
from grf_audit.types import ImuStream, JointStream, PressureStream, TrialLog, WrenchStream

MS = 1_000_000


@pytest.fixture(scope="module")
def cfg():
    return parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")


def _log(
    joint_t: np.ndarray,
    names: tuple[str, ...] | None = None,
    velocity: bool = False,
    imu_t: np.ndarray | None = None,
    quat: np.ndarray | None = None,
    wrenches: dict[str, WrenchStream] | None = None,
    pressures: dict[str, PressureStream] | None = None,
) -> TrialLog:
    names = names or tuple(suralp.joint_names())
    t = joint_t.astype(np.float64) * 1e-9
    q = np.sin(t[:, None] * (1.0 + np.arange(len(names)))[None, :])
    dq = (
        np.cos(t[:, None] * (1.0 + np.arange(len(names)))) * (1.0 + np.arange(len(names)))
        if velocity
        else None
    )
    it = joint_t if imu_t is None else imu_t
    ti = it.astype(np.float64) * 1e-9
    gyro = np.column_stack([ti, 2 * ti, -ti])  # linear in time: interpolation must be exact
    acc = np.column_stack([0.1 * ti, np.zeros_like(ti), 9.81 + ti])
    imu = ImuStream("/imu", "imu", it.astype(np.int64), gyro, acc, quat)
    js = JointStream("/joint_states", names, joint_t.astype(np.int64), q, dq)
    return TrialLog(
        "test.mcap", int(joint_t[0]), int(joint_t[-1]), (), imu, js, wrenches or {}, pressures or {}
    )


def test_imu_is_interpolated_onto_the_joint_stamps(cfg) -> None:
    jt = np.arange(200, dtype=np.int64) * MS
    it = np.arange(-2, 110, dtype=np.int64) * 2 * MS + 300_000  # 500 Hz, offset by 0.3 ms
    # A rotation at 1 rad/s about a tilted axis, with every other sample's quaternion sign flipped (q ~ -q).
    axis = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    rot = Rotation.from_rotvec(np.outer(it * 1e-9, axis))
    quat = rot.as_quat() * np.where(np.arange(it.size) % 2 == 0, 1.0, -1.0)[:, None]
    al = align(_log(jt, imu_t=it, quat=quat), RobotModel.from_config(cfg))
    t = jt * 1e-9
    np.testing.assert_allclose(al.imu_angular_velocity_imu, np.column_stack([t, 2 * t, -t]), atol=1e-12)
    np.testing.assert_allclose(al.imu_specific_force_imu[:, 2], 9.81 + t, atol=1e-12)
    expected = Slerp(it * 1e-9, rot)(t)
    got = Rotation.from_quat(al.imu_orientation_xyzw)
    err = (got * expected.inv()).magnitude()
    assert err.max() < 1e-6  # nlerp over 2 ms at 1 rad/s is slerp to well below a microradian
    assert al.t_ns.dtype == np.int64 and np.array_equal(al.t_ns, jt)


def test_sensor_gaps_and_outside_span_are_nan(cfg) -> None:
    jt = np.arange(300, dtype=np.int64) * MS
    wt = np.arange(20, 300, dtype=np.int64) * MS  # starts 20 ms late
    wt = wt[(wt < 100 * MS) | (wt > 130 * MS)]  # a 31 ms dropout
    force = np.column_stack([wt * 1e-9, np.ones(wt.size), 500.0 + wt * 1e-6])
    torque = np.zeros((wt.size, 3))
    ws = WrenchStream("/ft/left", "l_ft_sensor", wt, force, torque)
    pt = np.arange(0, 300, 2, dtype=np.int64) * MS  # 500 Hz pressure, cells in another order
    cells = ("p4", "p3", "p2", "p1")
    ps = PressureStream(
        "/foot_pressure/left", "l_sole", cells, pt, np.tile([4.0, 3.0, 2.0, 1.0], (pt.size, 1))
    )
    al = align(
        _log(jt, wrenches={"/ft/left": ws}, pressures={"/foot_pressure/left": ps}),
        RobotModel.from_config(cfg),
    )
    f = al.ft["ft_left"]
    assert f.shape == (300, 6)
    assert np.all(np.isnan(f[:20])) and np.all(np.isnan(f[100:131]))
    ok = np.r_[20:100, 131:300]
    np.testing.assert_allclose(f[ok, 2], 500.0 + jt[ok] * 1e-6, rtol=1e-12)
    # The right sensor and pressure array are configured but absent: all NaN, and said so.
    assert np.all(np.isnan(al.ft["ft_right"]))
    assert set(al.missing_topics) == {"/ft/right", "/foot_pressure/right"}
    # Pressure cells put in the configuration's point order.
    assert al.pressure_point_names["pressure_left"] == ("p1", "p2", "p3", "p4")
    np.testing.assert_allclose(al.pressure["pressure_left"][:299], np.tile([1.0, 2.0, 3.0, 4.0], (299, 1)))


def test_missing_joint_names_it_and_the_valid_names(cfg) -> None:
    names = tuple(n for n in suralp.joint_names() if n != "r_knee")
    log = _log(np.arange(50, dtype=np.int64) * MS, names=names)
    with pytest.raises(ConfigError) as err:
        align(log, RobotModel.from_config(cfg))
    msg = str(err.value)
    assert "r_knee" in msg.split("are not in")[0] and "l_hip_yaw" in msg
    al = align(log, RobotModel.from_config(cfg), allow_missing_joints=True)
    assert al.missing_joints == ("r_knee",)
    assert np.all(al.q_joints[:, al.joint_names.index("r_knee")] == 0.0)


def test_joint_map_and_finite_difference_velocity(cfg) -> None:
    urdf_names = suralp.joint_names()
    log_names = tuple(f"J{i}" for i in range(len(urdf_names)))
    cfg_mapped = dataclasses.replace(cfg, joint_map=dict(zip(log_names, urdf_names, strict=True)))
    jt = np.arange(2000, dtype=np.int64) * MS
    al = align(
        _log(jt, names=log_names[::-1]), RobotModel.from_config(cfg_mapped)
    )  # columns in another order too
    assert al.joint_names == RobotModel.from_config(cfg).moving_joints
    assert al.joint_velocity_source == "finite_difference"
    t = jt * 1e-9
    # The log's column i (reversed names) holds sin((i+1) t) and is URDF joint 11 - i.
    j = al.joint_names.index(urdf_names[11])
    np.testing.assert_allclose(al.q_joints[:, j], np.sin(t), atol=1e-12)
    np.testing.assert_allclose(al.dq_joints[1:-1, j], np.cos(t[1:-1]), atol=1e-6)
    al_v = align(_log(jt, velocity=True), RobotModel.from_config(cfg))
    assert al_v.joint_velocity_source == "log"
    np.testing.assert_allclose(al_v.dq_joints[:, 0], np.cos(t), atol=1e-12)


def test_unsorted_duplicate_stamps_and_missing_streams(cfg) -> None:
    jt = np.array([0, 2, 1, 3, 3, 4, 5], dtype=np.int64) * MS
    al = align(_log(jt), RobotModel.from_config(cfg))
    np.testing.assert_array_equal(al.t_ns, np.arange(6) * MS)
    log = _log(np.arange(10, dtype=np.int64) * MS)
    with pytest.raises(InputError, match="no IMU"):
        align(dataclasses.replace(log, imu=None), RobotModel.from_config(cfg))
    with pytest.raises(InputError, match="no joint states"):
        align(dataclasses.replace(log, joints=None), RobotModel.from_config(cfg))


def test_streams_stamped_on_the_timeline_are_taken_as_interpolation_gives_them() -> None:
    """A stream sampled at the timeline's own stamps is copied, not interpolated: the same values as
    np.interp (which returns the samples at their stamps), NaN samples included, and no alias of the log."""
    from grf_audit.estimate.align import _resample

    rng = np.random.default_rng(4)
    t = np.cumsum(rng.uniform(0.5e-3, 1.5e-3, 500))
    values = rng.normal(size=(500, 4))
    values[100:103, 1] = np.nan
    got = _resample(t, values, t, 1e6)
    want = np.column_stack([np.interp(t, t, values[:, c]) for c in range(4)])
    assert np.array_equal(got, want, equal_nan=True)
    got[0, 0] = 123.0
    assert values[0, 0] != 123.0
    # Off the stamps (half-way): the interpolating path, with the stream's gaps NaN.
    mid = 0.5 * (t[1:] + t[:-1])
    half = _resample(t, values, mid, 1e6)
    np.testing.assert_allclose(half[:, 0], 0.5 * (values[1:, 0] + values[:-1, 0]), rtol=1e-12, atol=1e-12)


def test_jittered_joint_stamps_take_the_imu_at_the_encoders_instants(cfg) -> None:
    """Encoders sampled every 5 ms and stamped up to a few ms off (as on arrival): the IMU (1 kHz, its own
    steady clock) is taken where the encoders sampled, the regularised clock, not at the stamps."""
    rng = np.random.default_rng(8)
    true_ns = np.arange(0, 4000, 5, dtype=np.int64) * MS  # 200 Hz for 4 s
    jt = true_ns + np.round(np.clip(rng.normal(0.0, 1.0, true_ns.size), -2.0, 2.0) * MS).astype(np.int64)
    it = np.arange(-10, 4010, dtype=np.int64) * MS
    log = _log(jt, imu_t=it)
    f = 20.0  # a 20 Hz gyro signal: 1 ms of timing error is 0.13 of its amplitude
    gyro = np.sin(2 * np.pi * f * it * 1e-9)[:, None] * np.ones(3)
    assert log.imu is not None
    log = dataclasses.replace(log, imu=dataclasses.replace(log.imu, angular_velocity_imu=gyro))
    al = align(log, RobotModel.from_config(cfg))
    assert np.array_equal(al.t_ns, jt)  # the frames keep their stamps
    at_true = np.sin(2 * np.pi * f * true_ns * 1e-9)
    at_stamps = np.sin(2 * np.pi * f * jt * 1e-9)
    err = np.sqrt(np.mean((al.imu_angular_velocity_imu[:, 0] - at_true) ** 2))
    stamp_err = np.sqrt(np.mean((at_stamps - at_true) ** 2))
    assert stamp_err > 0.08 and err < 0.2 * stamp_err
