"""Standing still with motion capture (``standing.quiet_from_log``): quiet joints and IMU are not enough when
the tracked base travels; on the iCub log (skipped without ../shared) motion capture confirms the standing
found from the joints and the IMU, and leaves the verdict as it was."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.types import ImuStream, JointStream, PoseStream, TrialLog
from grf_audit.verdict.standing import QUIET_TRAVEL_M, QUIET_WINDOW_S, long_runs, quiet_from_log

DURATION_S = 5.0
MOVE_S = (2.0, 2.5)  # the base slides 1 cm over this span


def _log(base_move_m: float | None, rng: np.random.Generator) -> tuple[np.ndarray, TrialLog]:
    """A robot standing still for 5 s: joints at 200 Hz without velocities, IMU at 200 Hz (noise, gravity),
    and (unless ``base_move_m`` is None) a capture system at 100 Hz on its own stamps, its base sliding
    ``base_move_m`` forward over MOVE_S (smoothly: a half cosine) with 0.2 mm of marker noise."""
    t_ns = np.arange(0, int(DURATION_S * 1e9), 5_000_000, dtype=np.int64)
    n = t_ns.size
    joints = JointStream("/joint_states", ("a", "b"), t_ns, np.tile([0.1, -0.2], (n, 1)), None)
    accel = np.tile([0.0, 0.0, GRAVITY_M_S2], (n, 1)) + rng.normal(0.0, 0.05, (n, 3))
    imu = ImuStream("/imu", "imu", t_ns, rng.normal(0.0, 0.005, (n, 3)), accel, None)
    mocap = None
    if base_move_m is not None:
        tm = np.arange(3_000_000, int(DURATION_S * 1e9), 10_000_000, dtype=np.int64)
        s = np.clip((tm * 1e-9 - MOVE_S[0]) / (MOVE_S[1] - MOVE_S[0]), 0.0, 1.0)
        p = np.column_stack(
            [base_move_m * (1 - np.cos(np.pi * s)) / 2, np.zeros(tm.size), np.full(tm.size, 0.6)]
        )
        p += rng.normal(0.0, 2e-4, p.shape)
        q = np.tile([0.0, 0.0, 0.0, 1.0], (tm.size, 1))
        mocap = PoseStream("/vicon/root_link", "world", tm, p, q)
    log = TrialLog("synthetic", int(t_ns[0]), int(t_ns[-1]), (), imu, joints, mocap=mocap)
    return t_ns, log


def test_a_base_moving_1_cm_is_not_standing_still() -> None:
    rng = np.random.default_rng(3)
    t_ns, still_log = _log(0.0, rng)
    t = t_ns * 1e-9
    interior = (t > QUIET_WINDOW_S) & (t < DURATION_S - QUIET_WINDOW_S)
    assert quiet_from_log(t_ns, _log(None, rng)[1])[interior].all()  # joints and IMU: quiet throughout
    assert quiet_from_log(t_ns, still_log)[interior].all()  # the base still too
    _, moved = _log(0.01, rng)
    quiet = quiet_from_log(t_ns, moved)
    # The slide is seen wherever the travel within the half-second window exceeds QUIET_TRAVEL_M: all
    # frames within the move, none a whole window away from it.
    assert 0.01 > 3 * QUIET_TRAVEL_M
    assert not quiet[(t > MOVE_S[0]) & (t < MOVE_S[1])].any()
    away = (t < MOVE_S[0] - QUIET_WINDOW_S) | (t > MOVE_S[1] + QUIET_WINDOW_S)
    assert quiet[away & interior].all()
    # Standing (runs of MIN_STANDING_S): two spells, before and after the slide.
    runs = np.flatnonzero(np.diff(np.r_[0, long_runs(t_ns, quiet).astype(int), 0]))
    assert runs.size == 4


def test_a_stream_of_lost_markers_changes_nothing() -> None:
    rng = np.random.default_rng(4)
    t_ns, log = _log(0.01, rng)
    assert log.mocap is not None
    lost = PoseStream(
        log.mocap.topic,
        "world",
        log.mocap.t_ns,
        np.full_like(log.mocap.position_world, np.nan),
        log.mocap.orientation_xyzw,
    )
    without = quiet_from_log(t_ns, replace(log, mocap=None))
    assert not np.array_equal(quiet_from_log(t_ns, log), without)  # the slide, when the markers are seen
    np.testing.assert_array_equal(quiet_from_log(t_ns, replace(log, mocap=lost)), without)


def _verdict(report: dict) -> list:
    return [
        (s["sensor"], s["status"], sorted((f["type"], f["channel"]) for f in s["findings"]))
        for s in report["sensors"]
    ]


@pytest.fixture(scope="module")
def icub_reports(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    from grf_audit.audit import run_audit

    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    d = tmp_path_factory.mktemp("icub_mocap")
    shipped = REPO / "sample_logs" / "robots" / "icub.json"
    doc = json.loads(shipped.read_text())
    assert doc["mocap"]["topic"] == "/vicon/root_link"
    doc.pop("mocap")
    doc["urdf"] = str(urdf)
    plain = d / "icub_without_mocap.json"
    plain.write_text(json.dumps(doc))
    with_mocap = run_audit(log, d / "with", shipped, urdf=urdf).report
    without = run_audit(log, d / "without", plain).report
    return with_mocap, without


def test_icub_standing_with_mocap_matches_kinematics_and_imu(icub_reports: tuple[dict, dict]) -> None:
    with_mocap, without = icub_reports
    assert with_mocap["robot"]["config"]["mocap"] == {"topic": "/vicon/root_link", "body": "root_link"}
    assert not [i for i in with_mocap["stream_issues"] if i["topic"] == "/vicon/root_link"]
    a = np.array(with_mocap["model"]["standing"]["intervals_s"])
    b = np.array(without["model"]["standing"]["intervals_s"])
    # Measured: 0-2.90 s and 3.38-5.21 s with motion capture, 0-2.90 s and 3.33-5.22 s without.
    assert a.shape == b.shape == (2, 2)
    assert np.abs(a - b).max() <= 0.3

    # The verdict is the same: sensors, findings and the model's mass.
    assert _verdict(with_mocap) == _verdict(without)
    assert with_mocap["model"]["fitted"]["model_error"] == without["model"]["fitted"]["model_error"]
    assert (
        abs(with_mocap["model"]["fitted"]["fitted_mass_kg"] - without["model"]["fitted"]["fitted_mass_kg"])
        < 0.1
    )


def test_icub_audit_goes_on_when_its_motion_capture_is_unusable(
    tmp_path: Path, icub_reports: tuple[dict, dict]
) -> None:
    from grf_audit.audit import run_audit

    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    doc = json.loads((REPO / "sample_logs" / "robots" / "icub.json").read_text())
    doc["mocap"]["topic"] = "/imu"  # a topic of another type
    doc["urdf"] = str(urdf)
    cfg = tmp_path / "icub_bad_mocap.json"
    cfg.write_text(json.dumps(doc))
    report = run_audit(log, tmp_path / "out", cfg).report  # validated against its schema
    (issue,) = [i for i in report["stream_issues"] if i["kind"] == "unusable"]
    assert issue["topic"] == "/imu" and "sensor_msgs/msg/Imu" in issue["detail"]
    _, without = icub_reports
    assert report["model"]["standing"]["intervals_s"] == without["model"]["standing"]["intervals_s"]
    assert _verdict(report) == _verdict(without)
