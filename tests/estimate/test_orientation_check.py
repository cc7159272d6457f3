"""The log's IMU orientation checked against gravity: a right one is used, a wrong one is not (and the trial
is then estimated as without it), the same decision for a trial in memory and one streamed window by window."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.audit import load_trial, open_trial
from grf_audit.estimate import estimate
from grf_audit.estimate.orientation import TILT_TOLERANCE_DEG, check_log_orientation
from grf_audit.robot.model import RobotModel
from grf_audit.stream import estimate_windows
from grf_audit.types import TrialLog


@pytest.fixture(scope="module")
def trial(sim_trials):
    return load_trial(sim_trials["healthy"], None)


def _with_orientation(log: TrialLog, quat_xyzw: np.ndarray) -> TrialLog:
    assert log.imu is not None
    return dataclasses.replace(log, imu=dataclasses.replace(log.imu, orientation_xyzw=quat_xyzw))


def _tilted(log: TrialLog, deg: float) -> TrialLog:
    """The log's orientation turned by ``deg`` about the IMU's x axis (R' = R Rx): a mount error."""
    assert log.imu is not None and log.imu.orientation_xyzw is not None
    r = Rotation.from_quat(log.imu.orientation_xyzw) * Rotation.from_rotvec([np.radians(deg), 0.0, 0.0])
    return _with_orientation(log, r.as_quat())


def _without_log_orientation(cfg):
    return dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, use_orientation=False))


def test_a_right_orientation_passes_and_is_used(trial) -> None:
    log, cfg = trial
    est = estimate(log, cfg)
    check = est.orientation_check
    assert check is not None and check.checked and check.used
    # The simulator's orientation is the truth turned by 0.2 deg RMS: well within what a filter achieves.
    assert check.tilt_median_deg is not None and check.tilt_median_deg < 1.0
    assert check.tilt_p95_deg is not None and check.tilt_p95_deg < TILT_TOLERANCE_DEG
    assert est.kinematics.orientation_source == "log"
    doc = check.to_json()
    assert json.loads(json.dumps(doc)) == doc and doc["source"] == "log" and doc["used"] is True


@pytest.mark.parametrize("deg", [10.0, -10.0])
def test_an_orientation_turned_10_deg_is_rejected_with_its_figure(trial, deg: float) -> None:
    log, cfg = trial
    est = estimate(_tilted(log, deg), cfg)
    check = est.orientation_check
    assert check is not None and check.checked and check.requested and not check.used
    assert check.tilt_median_deg == pytest.approx(10.0, abs=1.0)  # the turn itself, seen through gravity
    assert "not used" in check.text and f"{check.tilt_median_deg:.2f} deg" in check.text
    assert est.kinematics.orientation_source == "complementary_filter"
    assert check.to_json()["source"] == "estimated"
    # Not used at all: the trial is estimated exactly as when the configuration says not to use it.
    ref = estimate(log, _without_log_orientation(cfg))
    for f in ("left", "right"):
        np.testing.assert_array_equal(est.feet[f].contact, ref.feet[f].contact)
        np.testing.assert_allclose(est.feet[f].wrench_sole, ref.feet[f].wrench_sole, rtol=0, atol=1e-9)


def test_a_quaternion_in_the_wrong_order_is_rejected(trial) -> None:
    """wxyz read as xyzw: a wildly wrong rotation, far beyond the tolerance."""
    log, cfg = trial
    assert log.imu is not None and log.imu.orientation_xyzw is not None
    wxyz = np.roll(log.imu.orientation_xyzw, 1, axis=1)
    est = estimate(_with_orientation(log, wxyz), cfg)
    check = est.orientation_check
    assert check is not None and not check.used and check.tilt_median_deg is not None
    assert check.tilt_median_deg > 5 * TILT_TOLERANCE_DEG
    assert est.kinematics.orientation_source == "complementary_filter"


def test_no_orientation_or_no_quiet_frames_is_not_checked(trial) -> None:
    log, cfg = trial
    imu = log.imu
    assert imu is not None
    none = check_log_orientation(
        imu.t_ns, None, imu.angular_velocity_imu, imu.specific_force_imu, requested=True
    )
    assert not none.available and not none.checked and not none.used
    # Spinning at 2 rad/s the whole time: nothing quiet to compare, the configuration is followed.
    spinning = np.full_like(imu.angular_velocity_imu, 2.0)
    busy = check_log_orientation(
        imu.t_ns, imu.orientation_xyzw, spinning, imu.specific_force_imu, requested=True
    )
    assert busy.available and not busy.checked and busy.used and busy.tilt_median_deg is None
    # Not requested: still measured (and reported), never used.
    est = estimate(log, _without_log_orientation(cfg))
    check = est.orientation_check
    assert check is not None and check.checked and not check.used and check.tilt_median_deg is not None


def test_a_streamed_trial_decides_once_as_in_memory(sim_trials, tmp_path: Path) -> None:
    """Windows of 0.2 s: the decision is the whole trial's, the same in every window."""
    log, cfg = load_trial(sim_trials["healthy"], None)
    whole = estimate(log, cfg).orientation_check
    spilled, config = open_trial(sim_trials["healthy"], None, None, tmp_path)
    checks = [
        est.orientation_check
        for _, est, _ in estimate_windows(spilled, RobotModel.from_config(config), "centroidal", window_s=0.2)
    ]
    assert len(checks) > 10 and all(c == whole for c in checks)


def test_the_stored_estimates_carry_the_decision(sim_trials, tmp_path: Path) -> None:
    """What the verdict and the report read of a streamed trial (``results.StoredEstimates``) has the check."""
    from grf_audit.results import Results
    from grf_audit.stream import trial_timeline

    spilled, config = open_trial(sim_trials["healthy"], None, None, tmp_path / "read")
    robot = RobotModel.from_config(config)
    clock = trial_timeline(spilled)
    assert clock is not None
    results = Results(robot, tmp_path, clock.frame_t_ns)
    for plan, est, _ in estimate_windows(spilled, robot, "centroidal", window_s=1.0, clock=clock):
        results.add(plan, est)
    view, _ = results.finish()
    assert view.orientation_check is not None and view.orientation_check.used
    assert view.vibration is not None and not view.vibration.any
