"""The complementary filter: tilt from the data, and the same orientation advanced window by window."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_kinematics import MOUNT_RPY, aligned_motion, motion

from grf_audit.estimate.kinematics import compute_kinematics
from grf_audit.estimate.orientation import OrientationFilter
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.robot.model import RobotModel


@pytest.fixture(scope="module")
def cfg():
    c = parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")
    return dataclasses.replace(c, imu=dataclasses.replace(c.imu, rpy_link=MOUNT_RPY, use_orientation=False))


def test_orientation_without_log_estimate(cfg) -> None:
    yaw_rate = 0.5
    t, q, dq, _, r_base = motion(3000, yaw_rate, seed=1)
    aligned = aligned_motion(cfg, t, q, dq, r_base, yaw_rate, with_orientation=False)
    kin = compute_kinematics(aligned, RobotModel.from_config(cfg))
    assert kin.orientation_source == "complementary_filter"
    # Tilt (the world's z axis seen in the base) is recovered from the first frame on; yaw is free.
    up_true = r_base[:, 2, :]
    up_est = kin.base_rotation_world[:, 2, :]
    angle = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", up_true, up_est), -1, 1)))
    assert angle.max() < 0.5


def test_advanced_window_by_window_is_one_run(cfg) -> None:
    """Overlapping windows, each committing up to where the next one's kept span starts: every frame as one
    run over the whole trial gives it (also where the IMU drops out, and when a window has no valid frame)."""
    t, q, dq, _, r_base = motion(2000, 0.5, seed=2)
    a = aligned_motion(cfg, t, q, dq, r_base, 0.5, with_orientation=False)
    gyro, acc = a.imu_angular_velocity_imu, a.imu_specific_force_imu
    valid = np.ones(t.size, dtype=bool)
    valid[:150] = False  # no IMU at first: the filter starts later, in the second window
    valid[900:960] = False
    whole = OrientationFilter().advance(a.t_ns, t, gyro, acc, valid)
    f = OrientationFilter()
    cuts = [0, 100, 400, 1000, 1500, 2000]
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        first, end = max(lo - 80, 0), min(hi + 80, t.size)
        commit = int(a.t_ns[hi]) if hi < t.size else None
        got = f.advance(
            a.t_ns[first:end], t[first:end], gyro[first:end], acc[first:end], valid[first:end], commit
        )
        np.testing.assert_array_equal(got[lo - first : hi - first], whole[lo:hi])
    assert np.isnan(whole[:150]).all() and np.isfinite(whole[150:900]).all()
