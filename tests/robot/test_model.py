"""RobotModel: what an audit reads from the configuration and its URDF, built once."""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from test_kinematics import MOUNT_RPY, aligned_motion, motion

from grf_audit.errors import ConfigError
from grf_audit.estimate.kinematics import compute_kinematics
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.robot.model import RobotModel


@pytest.fixture(scope="module")
def cfg():
    c = parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, rpy_link=MOUNT_RPY))


def test_body_below_ft_sensor_is_the_foot(cfg) -> None:
    robot = RobotModel.from_config(cfg)
    body = robot.bodies["ft_left"]
    assert body.mass_kg == pytest.approx(2.2)
    assert set(body.links) == {"l_foot", "l_ft_sensor", "l_sole"}
    # Foot CoM (0.006, 0, -0.09) in the foot frame; the sensor sits 0.05 m below the ankle axis.
    np.testing.assert_allclose(body.com_sensor, [0.006, 0.0, -0.04], atol=1e-12)
    box = [b for b in suralp.bodies() if b.name == "l_foot"][0]
    np.testing.assert_allclose(np.diag(body.inertia_com_sensor), box.inertia_diag(), rtol=1e-5)
    # The kinematics carries the same body, with its motion.
    t, q, dq, _, r_base = motion(50, 0.0)
    kin = compute_kinematics(aligned_motion(cfg, t, q, dq, r_base, 0.0), robot)
    assert kin.below_ft["ft_left"].mass_kg == body.mass_kg


def test_sensor_in_sole_is_the_urdf_placement(cfg) -> None:
    """The F/T frame in the sole frame: what Pinocchio's forward kinematics gives at any configuration."""
    robot = RobotModel.from_config(cfg)
    model = robot.model
    data = model.createData()
    pin.framesForwardKinematics(
        model, data, pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    )
    for s in cfg.ft_sensors:
        sole = data.oMf[model.getFrameId(cfg.feet[s.foot].sole_frame)]
        ft = data.oMf[model.getFrameId(s.frame)]
        np.testing.assert_allclose(
            (sole.inverse() * ft).homogeneous, robot.sensor_in_sole[s.name].homogeneous, atol=1e-12
        )


def test_moving_joints_in_file_order(cfg) -> None:
    assert RobotModel.from_config(cfg).moving_joints == tuple(suralp.joint_names())


def test_unknown_frame_lists_valid_frames(cfg) -> None:
    bad = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, link="imu_link_typo"))
    with pytest.raises(
        ConfigError,
        match=r"suralp test config: imu.link names frame 'imu_link_typo'.*frames are \[.*'l_sole'",
    ):
        RobotModel.from_config(bad)


def test_urdf_that_is_not_xml_names_the_source(cfg) -> None:
    with pytest.raises(ConfigError, match="suralp test config: URDF is not valid XML"):
        RobotModel.from_config(dataclasses.replace(cfg, urdf_xml="<robot"))
