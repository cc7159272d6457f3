"""Kinematics against Pinocchio's own analytic algorithms on seeded motions (base rotating, joints moving)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.errors import ConfigError
from grf_audit.estimate.align import AlignedTrial
from grf_audit.estimate.kinematics import GRAVITY_WORLD, anchor_to_feet, compute_kinematics
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config

DT = 1e-3
MOUNT_RPY = (np.pi, 0.0, np.pi / 2)  # IMU upside down and turned: the mount must be undone


@pytest.fixture(scope="module")
def cfg():
    c = parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, rpy_link=MOUNT_RPY))


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())


def _motion(n: int, yaw_rate: float, seed: int = 0):
    """Base fixed in place, tilted and yawing at a constant rate; every joint on its own sinusoid."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    f = rng.uniform(0.3, 1.5, 12)
    ph = rng.uniform(0, 2 * np.pi, 12)
    amp = 0.2
    w = 2 * np.pi * f
    q = amp * np.sin(w * t[:, None] + ph)
    dq = amp * w * np.cos(w * t[:, None] + ph)
    ddq = -amp * w**2 * np.sin(w * t[:, None] + ph)
    q[:, 3] += 0.6  # knees bent
    q[:, 9] += 0.6
    tilt = Rotation.from_rotvec([0.05, -0.08, 0.0])
    r_base = (Rotation.from_rotvec(np.outer(t, [0, 0, yaw_rate])) * tilt).as_matrix()
    return t, q, dq, ddq, r_base


def _aligned(cfg, t, q, dq, r_base, yaw_rate: float, with_orientation: bool = True) -> AlignedTrial:
    r_mount = Rotation.from_euler("xyz", MOUNT_RPY).as_matrix()
    r_imu = np.einsum("nij,jk->nik", r_base, r_mount)
    w_world = np.array([0.0, 0.0, yaw_rate])
    p_imu = np.einsum("nij,j->ni", r_base, np.array(suralp.IMU_XYZ_TRUNK))
    a_imu = np.cross(w_world, np.cross(w_world, p_imu))  # base origin fixed, constant rate: centripetal only
    gyro = np.einsum("nji,j->ni", r_imu, w_world)
    spec = np.einsum("nji,nj->ni", r_imu, a_imu - GRAVITY_WORLD)
    quat = Rotation.from_matrix(r_imu).as_quat() if with_orientation else None
    return AlignedTrial(
        t_ns=np.round(t * 1e9).astype(np.int64),
        joint_names=tuple(suralp.joint_names()),
        q_joints=q,
        dq_joints=dq,
        joint_velocity_source="log",
        imu_angular_velocity_imu=gyro,
        imu_specific_force_imu=spec,
        imu_orientation_xyzw=quat,
        ft={},
        pressure={},
        pressure_point_names={},
    )


def test_com_acceleration_and_momentum_rate_match_pinocchio(cfg, model) -> None:
    yaw_rate = 0.7
    t, q, dq, ddq, r_base = _motion(600, yaw_rate)
    # An 11 ms derivative window: this checks the algebra on smooth motions (the default's 31 ms is a noise
    # trade-off measured on the simulator).
    kin = compute_kinematics(_aligned(cfg, t, q, dq, r_base, yaw_rate), cfg, derivative_window_s=0.011)
    assert kin.total_mass_kg == pytest.approx(suralp.TOTAL_MASS_KG)
    np.testing.assert_allclose(kin.base_rotation_world, r_base, atol=1e-12)
    data = model.createData()
    sole = model.getFrameId("l_sole")
    for k in range(20, 580, 37):  # away from the ends of the derivative windows
        quat = Rotation.from_matrix(r_base[k]).as_quat()
        qk = np.concatenate([[0, 0, 0], quat, q[k]])
        vk = np.concatenate([[0, 0, 0], r_base[k].T @ [0, 0, yaw_rate], dq[k]])
        ak = np.concatenate([np.zeros(6), ddq[k]])  # the base's spatial acceleration is zero (module _motion)
        pin.centerOfMass(model, data, qk, vk, ak)
        np.testing.assert_allclose(kin.com_world[k], data.com[0], atol=1e-12)
        np.testing.assert_allclose(kin.com_acceleration_world[k], data.acom[0], atol=2e-4)
        pin.computeCentroidalMomentumTimeVariation(model, data, qk, vk, ak)
        np.testing.assert_allclose(kin.angular_momentum_world[k], data.hg.angular, atol=1e-10)
        np.testing.assert_allclose(kin.angular_momentum_rate_world[k], data.dhg.angular, atol=1e-4)
        pin.framesForwardKinematics(model, data, qk)
        np.testing.assert_allclose(kin.sole["left"].position_world[k], data.oMf[sole].translation, atol=1e-12)
    # The paper's model takes the accelerometer for the CoM: here (base fixed) it misses the legs' motion.
    spec_err = np.abs(kin.specific_force_world + GRAVITY_WORLD - kin.com_acceleration_world).max()
    assert spec_err > 0.05


def test_body_below_ft_sensor_is_the_foot(cfg) -> None:
    t, q, dq, _, r_base = _motion(50, 0.0)
    kin = compute_kinematics(_aligned(cfg, t, q, dq, r_base, 0.0), cfg)
    body = kin.below_ft["ft_left"]
    assert body.mass_kg == pytest.approx(2.2)
    assert set(body.links) == {"l_foot", "l_ft_sensor", "l_sole"}
    # Foot CoM (0.006, 0, -0.09) in the foot frame; the sensor sits 0.05 m below the ankle axis.
    np.testing.assert_allclose(body.com_sensor, [0.006, 0.0, -0.04], atol=1e-12)
    box = [b for b in suralp.bodies() if b.name == "l_foot"][0]
    np.testing.assert_allclose(np.diag(body.inertia_com_sensor), box.inertia_diag(), rtol=1e-5)


def test_leg_odometry_keeps_feet_still_while_squatting(cfg) -> None:
    n = 800
    t = np.arange(n) * DT
    theta = 0.3 + 0.25 * np.sin(2 * np.pi * 1.0 * t)  # squat: feet flat and fixed, base moves
    dtheta = 0.25 * 2 * np.pi * np.cos(2 * np.pi * 1.0 * t)
    q = np.zeros((n, 12))
    dq = np.zeros((n, 12))
    for leg in (0, 6):
        for j, s in ((2, -1.0), (3, 2.0), (4, -1.0)):  # hip pitch, knee, ankle pitch
            q[:, leg + j] = s * theta
            dq[:, leg + j] = s * dtheta
    r_base = np.tile(np.eye(3), (n, 1, 1))
    kin_rel = compute_kinematics(_aligned(cfg, t, q, dq, r_base, 0.0), cfg)
    kin = anchor_to_feet(kin_rel, {"left": np.ones(n, bool), "right": np.ones(n, bool)})
    for foot in ("left", "right"):
        p = kin.sole[foot].position_world
        np.testing.assert_allclose(p, np.broadcast_to(p[0], p.shape), atol=1e-9)
    mid = 0.5 * (kin.sole["left"].position_world[0] + kin.sole["right"].position_world[0])
    np.testing.assert_allclose(mid, 0.0, atol=1e-12)
    # The base really moved (about 3 cm up and down) and the CoM is above the feet.
    assert np.ptp(kin.base_position_world[:, 2]) > 0.02
    assert np.all(kin.com_world[:, 2] > 0.5)
    assert kin.com_velocity_world is not None


def test_orientation_without_log_estimate(cfg) -> None:
    yaw_rate = 0.5
    t, q, dq, _, r_base = _motion(3000, yaw_rate, seed=1)
    cfg_no = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, use_orientation=False))
    kin = compute_kinematics(_aligned(cfg, t, q, dq, r_base, yaw_rate, with_orientation=False), cfg_no)
    assert kin.orientation_source == "complementary_filter"
    # Tilt (the world's z axis seen in the base) is recovered from the first frame on; yaw is free.
    up_true = r_base[:, 2, :]
    up_est = kin.base_rotation_world[:, 2, :]
    angle = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", up_true, up_est), -1, 1)))
    assert angle.max() < 0.5


def test_unknown_frame_lists_valid_frames(cfg) -> None:
    t, q, dq, _, r_base = _motion(20, 0.0)
    bad = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, link="imu_link_typo"))
    with pytest.raises(ConfigError, match=r"imu_link_typo.*frames are \[.*'l_sole'"):
        compute_kinematics(_aligned(cfg, t, q, dq, r_base, 0.0), bad)


def test_savgol_inside_is_scipys_and_its_ends_differentiate_the_fitted_cubic() -> None:
    """The derivative filter: inside, exactly scipy's Savitzky-Golay convolution; in the first and last half
    windows, the derivative of the cubic fitted there (exact on a cubic), column by column whatever the
    number of columns (one filter pass serves several signals: streaming needs a frame's value not to depend
    on what is filtered with it)."""
    from scipy.signal import savgol_filter

    from grf_audit.estimate.kinematics import _savgol

    rng = np.random.default_rng(2)
    t = np.arange(400) * DT
    x = np.column_stack([np.sin(3 * t), t**3 - 2 * t**2 + 0.5, rng.normal(size=t.size)])
    for order in (1, 2):
        ref = savgol_filter(x, 31, 3, deriv=order, delta=DT, axis=0, mode="interp")
        got = _savgol(np.ascontiguousarray(x.T), 31, order, DT).T
        assert np.array_equal(got[15:-15], ref[15:-15])
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        exact = 3 * t**2 - 4 * t if order == 1 else 6 * t - 4
        np.testing.assert_allclose(got[:, 1], exact, atol=1e-6)
        one = _savgol(np.ascontiguousarray(x[:, 2:].T), 31, order, DT).T
        assert np.array_equal(one[:, 0], got[:, 2])


def test_smooth_derivatives_together_are_each_on_its_own() -> None:
    """Several signals differentiated in one pass get exactly their separate derivatives, also when their
    NaN rows differ (they then go through the filter apart, each run of finite rows on its own)."""
    from grf_audit.estimate.kinematics import smooth_derivative, smooth_derivatives

    rng = np.random.default_rng(3)
    t = np.arange(300) * DT
    a = rng.normal(size=(300, 3))
    b = rng.normal(size=(300, 3))
    c = rng.normal(size=300)
    b[40:45] = np.nan
    c[3:5] = np.nan  # leaves a 3-row run at the start, shorter than the window: central differences
    for order in (1, 2):
        together = smooth_derivatives([a, b, c, a], t, order, 0.011, DT)
        for x, got in zip([a, b, c, a], together, strict=True):
            assert got.shape == x.shape
            assert np.array_equal(got, smooth_derivative(x, t, order, 0.011, DT), equal_nan=True)
        assert np.isnan(together[1][40:45]).all() and np.isfinite(together[1][:40]).all()


def test_the_model_is_read_once_per_urdf(cfg, monkeypatch) -> None:
    """A streaming audit computes kinematics window after window: the URDF is loaded by Pinocchio once, not
    once per window."""
    t, q, dq, _, r_base = _motion(60, 0.0)
    aligned = _aligned(cfg, t, q, dq, r_base, 0.0)
    fresh = dataclasses.replace(cfg, source="suralp test config (model cache)")  # not cached yet
    builds = []
    real = pin.buildModelFromXML

    def counting(*args, **kwargs):
        builds.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(pin, "buildModelFromXML", counting)
    first = compute_kinematics(aligned, fresh)
    assert len(builds) <= 2  # the shared model (and, if not cached yet, the compiled tree's)
    builds.clear()
    second = compute_kinematics(aligned, fresh)
    assert builds == []
    np.testing.assert_array_equal(first.com_acceleration_world, second.com_acceleration_world)
    assert first.below_ft["ft_left"].mass_kg == second.below_ft["ft_left"].mass_kg
