"""Kinematics against Pinocchio's own analytic algorithms on seeded motions (base rotating, joints moving)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.estimate.align import AlignedTrial
from grf_audit.estimate.kinematics import GRAVITY_WORLD, compute_kinematics
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.robot.model import RobotModel

DT = 1e-3
MOUNT_RPY = (np.pi, 0.0, np.pi / 2)  # IMU upside down and turned: the mount must be undone


@pytest.fixture(scope="module")
def cfg():
    c = parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, rpy_link=MOUNT_RPY))


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())


def motion(n: int, yaw_rate: float, seed: int = 0):
    """(test helper) Base fixed in place, tilted and yawing at a constant rate; every joint on its own sinusoid."""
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


def aligned_motion(cfg, t, q, dq, r_base, yaw_rate: float, with_orientation: bool = True) -> AlignedTrial:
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
    t, q, dq, ddq, r_base = motion(600, yaw_rate)
    # An 11 ms derivative window: this checks the algebra on smooth motions (the default's 31 ms is a noise
    # trade-off measured on the simulator).
    kin = compute_kinematics(
        aligned_motion(cfg, t, q, dq, r_base, yaw_rate),
        RobotModel.from_config(cfg),
        derivative_window_s=0.011,
    )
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


def test_smooth_derivatives_together_are_each_on_its_own() -> None:
    """Several signals differentiated in one pass get their separate derivatives (to rounding), also when
    their NaN rows differ (they then go through the filter apart, each run of finite rows on its own)."""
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
            alone = smooth_derivative(x, t, order, 0.011, DT)
            np.testing.assert_allclose(got, alone, rtol=1e-12, atol=1e-12 * np.nanmax(np.abs(alone)))
        assert np.isnan(together[1][40:45]).all() and np.isfinite(together[1][:40]).all()
