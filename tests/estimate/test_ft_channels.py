"""Which components of the ground's wrench at the sole an F/T sensor's measured channels determine, and the
linear map behind it (``estimator.ft_channel_map``) against the estimator's own sole wrench."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from grf_audit.estimate.estimator import ft_channel_map, sole_components_formed
from grf_audit.robot.config import FtSensorConfig

SOLE = ("fx", "fy", "fz", "mx", "my", "mz")


def _sensor(channels: tuple[str, ...]) -> FtSensorConfig:
    return FtSensorConfig("ft", "/ft", "left", "ft_frame", 1.0, channels=channels)


def _formed(placement: pin.SE3, channels: tuple[str, ...]) -> set[str]:
    return {c for c, ok in zip(SOLE, sole_components_formed(placement, _sensor(channels)), strict=True) if ok}


def _rx(angle: float) -> np.ndarray:
    return pin.utils.rotate("x", angle)


@pytest.mark.parametrize(
    ("rotation", "origin", "channels", "formed"),
    [
        # Level, 7.4 cm above the sole (SURALP's ankle sensor): a moment at the sole needs the shear forces'
        # lever arm and the sensor's torques.
        (np.eye(3), (0, 0, 0.074), ("fz",), {"fz"}),
        (np.eye(3), (0, 0, 0.074), ("fx", "fy", "fz"), {"fx", "fy", "fz"}),
        (np.eye(3), (0, 0, 0.074), ("fz", "tx", "ty"), {"fz"}),
        (np.eye(3), (0, 0, 0.074), ("fx", "fy", "fz", "tx", "ty", "tz"), set(SOLE)),
        # At the sole's origin, Fz and the tipping torques give the CoP's wrench (a pressure-plate foot).
        (np.eye(3), (0, 0, 0), ("fz", "tx", "ty"), {"fz", "mx", "my"}),
        # Tilted 11.5 deg about x: sole Fz is cos Fz + sin Fy, so a load cell alone determines nothing.
        (_rx(0.2), (0, 0, 0.074), ("fz",), set()),
        (_rx(0.2), (0, 0, 0.074), ("fx", "fy", "fz"), {"fx", "fy", "fz"}),
        # Mounted upside down, with the URDF's rpy rounded (3.14159): still Fz alone, not a coupling.
        (_rx(3.14159), (0, 0, 0.05), ("fz",), {"fz"}),
    ],
)
def test_sole_components_formed(rotation, origin, channels, formed) -> None:
    placement = pin.SE3(np.asarray(rotation, dtype=np.float64), np.asarray(origin, dtype=np.float64))
    assert _formed(placement, channels) == formed


def test_channel_map_is_rigid_body_statics() -> None:
    """A pure force through the sensor's origin gives at the sole the same force and its lever-arm moment;
    a pure torque stays a torque; sign -1 flips both."""
    rng = np.random.default_rng(3)
    placement = pin.SE3(pin.utils.rpyToMatrix(*rng.uniform(-1, 1, 3)), rng.uniform(-0.1, 0.1, 3))
    a = ft_channel_map(placement, 1.0)
    f_s, m_s = rng.normal(size=3), rng.normal(size=3)
    w = a @ np.r_[f_s, m_s]
    f = placement.rotation @ f_s
    np.testing.assert_allclose(w[:3], f, atol=1e-12)
    np.testing.assert_allclose(
        w[3:], placement.rotation @ m_s + np.cross(placement.translation, f), atol=1e-12
    )
    np.testing.assert_allclose(ft_channel_map(placement, -1.0), -a, atol=0)
    # Pinocchio's own action matrix of the placement on a (force, moment) wrench is the same map.
    np.testing.assert_allclose(a, placement.toActionMatrixInverse().T, atol=1e-12)


def test_map_and_compensation_give_the_estimators_sole_wrench(sim_trials) -> None:
    """Sole wrench = map @ reading + the foot's own weight and inertia, on a simulated trial: what the
    expected reading of each channel is built from (``residuals.ft_residuals``)."""
    from grf_audit.audit import load_trial
    from grf_audit.estimate.estimator import estimate, ft_foot_compensation_sole
    from grf_audit.robot.model import RobotModel

    log, config = load_trial(sim_trials["healthy"], None)
    est = estimate(log, config)
    robot = RobotModel.from_config(config)
    for s in config.ft_sensors:
        a = ft_channel_map(robot.sensor_in_sole[s.name], s.sign)
        got = est.measured_ft_raw[s.name] @ a.T + ft_foot_compensation_sole(est.kinematics, s)
        ok = np.all(np.isfinite(got), axis=1)
        assert ok.mean() > 0.95
        np.testing.assert_allclose(got[ok], est.measured_ft_wrench_sole[s.name][ok], atol=1e-6)
