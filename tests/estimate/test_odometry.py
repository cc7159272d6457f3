"""Leg odometry: feet in contact stay still, the first frame's sole midpoint is the origin, and the same
positions advanced window by window."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_kinematics import MOUNT_RPY, aligned_motion

from grf_audit.estimate.kinematics import compute_kinematics
from grf_audit.estimate.odometry import LegOdometry
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.robot.model import RobotModel
from grf_audit.stream import take_frames

DT = 1e-3


@pytest.fixture(scope="module")
def cfg():
    c = parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, rpy_link=MOUNT_RPY))


def _squat(cfg, n: int = 800):
    """Feet flat and fixed, the base moving up and down (hip pitch, knee, ankle pitch)."""
    t = np.arange(n) * DT
    theta = 0.3 + 0.25 * np.sin(2 * np.pi * 1.0 * t)
    dtheta = 0.25 * 2 * np.pi * np.cos(2 * np.pi * 1.0 * t)
    q = np.zeros((n, 12))
    dq = np.zeros((n, 12))
    for leg in (0, 6):
        for j, s in ((2, -1.0), (3, 2.0), (4, -1.0)):
            q[:, leg + j] = s * theta
            dq[:, leg + j] = s * dtheta
    r_base = np.tile(np.eye(3), (n, 1, 1))
    return compute_kinematics(aligned_motion(cfg, t, q, dq, r_base, 0.0), RobotModel.from_config(cfg))


def test_leg_odometry_keeps_feet_still_while_squatting(cfg) -> None:
    kin_rel = _squat(cfg)
    n = kin_rel.n
    kin = LegOdometry().advance(kin_rel, {"left": np.ones(n, bool), "right": np.ones(n, bool)})
    for foot in ("left", "right"):
        p = kin.sole[foot].position_world
        np.testing.assert_allclose(p, np.broadcast_to(p[0], p.shape), atol=1e-9)
    mid = 0.5 * (kin.sole["left"].position_world[0] + kin.sole["right"].position_world[0])
    np.testing.assert_allclose(mid, 0.0, atol=1e-12)
    # The base really moved (about 3 cm up and down) and the CoM is above the feet.
    assert np.ptp(kin.base_position_world[:, 2]) > 0.02
    assert np.all(kin.com_world[:, 2] > 0.5)
    assert kin.com_velocity_world is not None


def test_advanced_window_by_window_is_one_run(cfg) -> None:
    """Alternating single supports (one foot lifted at a time, both in the air for a while): the base
    position of every kept frame as one run gives it, the anchor found in a later window included."""
    kin_rel = _squat(cfg)
    n = kin_rel.n
    left = (np.arange(n) // 90) % 2 == 0
    right = ~left | ((np.arange(n) % 90) < 10)
    right[500:540] = left[500:540] = False
    kin_rel = dataclasses.replace(kin_rel, valid=np.arange(n) >= 120)  # no kinematics at first
    contact = {"left": left, "right": right}
    whole = LegOdometry().advance(kin_rel, contact).base_position_world
    odo = LegOdometry()
    cuts = [0, 60, 300, 520, 800]
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        rows = slice(max(lo - 50, 0), min(hi + 50, n))
        commit = int(kin_rel.t_ns[hi]) if hi < n else None
        window = take_frames(kin_rel, rows, n)
        got = odo.advance(window, {f: c[rows] for f, c in contact.items()}, commit).base_position_world
        np.testing.assert_array_equal(got[lo - rows.start : hi - rows.start], whole[lo:hi])
    assert np.isnan(whole[:120]).all() and np.isfinite(whole[120:]).all()
