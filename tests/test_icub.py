"""The iCub recording (../shared/real_logs/icub: 100 Hz, jittered stamps, tilted IMU without orientation, sole
wrenches) through kinematics, contact detection and the estimate; plus the kinematics helpers it needs, on
synthetic signals. The real-log tests skip cleanly without ../shared."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path
from scipy.spatial.transform import Rotation

from grf_audit.kinematics import (
    compute_kinematics,
    regular_sample_times,
    relative_acceleration,
    rotating_rate,
)

ICUB_CONFIG = REPO / "sample_logs" / "robots" / "icub.json"


# --- kinematics helpers on synthetic signals (no ../shared needed) ---


def test_regular_sample_times_removes_jitter_keeps_uniform_and_gaps() -> None:
    rng = np.random.default_rng(0)
    k = np.arange(1200)
    clock = 0.0101 * k + 1e-4 * np.sin(k / 300.0)  # a steady 99 Hz clock with a slow wander
    stamps = clock + rng.uniform(-0.005, 0.005, k.size)  # arrival-time jitter of +-5 ms
    reg = regular_sample_times(stamps)
    assert np.all(np.diff(reg) > 0)
    assert np.max(np.abs(reg - clock)[20:-20]) < 0.0015  # within 1.5 ms of the true clock (jitter: 5 ms)
    uniform = 0.001 * np.arange(500)
    np.testing.assert_allclose(regular_sample_times(uniform), uniform, atol=1e-12)
    gapped = np.concatenate([uniform, uniform[-1] + 0.05 + uniform])  # 49 dropped samples
    np.testing.assert_allclose(regular_sample_times(gapped), gapped, atol=1e-12)


def _spinning_body(n: int = 2000, dt: float = 0.002):
    """A base tumbling about a varying axis, a point moving on it: exact world positions and accelerations."""
    t = dt * np.arange(n)
    rotvec = np.column_stack([0.3 * np.sin(2.1 * t), 0.2 * np.sin(3.3 * t + 1), 0.5 * np.sin(1.3 * t)])
    rot = Rotation.from_rotvec(rotvec)
    r_b = np.column_stack([0.1 + 0.02 * np.sin(4 * t), -0.05 + 0.01 * np.cos(5 * t), 0.3 + 0 * t])
    p_w = rot.apply(r_b)
    # Exact angular velocity (base axes) by differentiating the rotation finely.
    h = 1e-6
    rp = Rotation.from_rotvec(
        np.column_stack(
            [0.3 * np.sin(2.1 * (t + h)), 0.2 * np.sin(3.3 * (t + h) + 1), 0.5 * np.sin(1.3 * (t + h))]
        )
    )
    w_b = (rot.inv() * rp).as_rotvec() / h
    return t, rot.as_matrix(), r_b, p_w, w_b


def test_relative_acceleration_matches_the_exact_second_derivative() -> None:
    t, rmat, _, p_w, w_b = _spinning_body()
    dt = t[1] - t[0]
    exact = np.gradient(np.gradient(p_w, dt, axis=0), dt, axis=0)
    w_dot = np.gradient(w_b, dt, axis=0)
    got = relative_acceleration(rmat, p_w, w_b, w_dot, t, 0.02)
    err = (got - exact)[50:-50]
    assert np.sqrt(np.mean(err**2)) < 2e-3 * np.sqrt(np.mean(exact[50:-50] ** 2))
    # The orientation is never differentiated: 1 mrad of white noise on it leaves the result near exact
    # (differentiating the world vector twice makes it err by metres per second squared).
    rng = np.random.default_rng(1)
    noisy = Rotation.from_rotvec(1e-3 * rng.standard_normal((t.size, 3))).as_matrix() @ rmat
    p_noisy = np.einsum("nij,nj->ni", noisy, np.einsum("nji,nj->ni", rmat, p_w))
    got_noisy = relative_acceleration(noisy, p_noisy, w_b, w_dot, t, 0.02)
    assert np.sqrt(np.mean((got_noisy - exact)[50:-50] ** 2)) < 0.02
    h = rotating_rate(rmat, p_w, w_b, t, 0.02)
    np.testing.assert_allclose(h[50:-50], np.gradient(p_w, dt, axis=0)[50:-50], atol=1e-4)


# --- the iCub recording ---


def _vicon(log_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Motion-capture stamps and orientations (xyzw) of root_link: a reference to check against only."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    t, q = [], []
    with open(log_path, "rb") as f:
        reader = make_reader(f)
        for schema, _, message in reader.iter_messages(topics=["/vicon/root_link"]):
            assert schema is not None
            m = store.deserialize_cdr(message.data, schema.name)
            o = m.pose.orientation
            t.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            q.append([o.x, o.y, o.z, o.w])
    return np.array(t, dtype=np.int64), np.array(q)


@pytest.fixture(scope="module")
def icub():
    log_path = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    shared_path("real_logs", "icub", "iCubGenova04.urdf")
    from grf_audit.align import align
    from grf_audit.estimate import estimate
    from grf_audit.pipeline import load_trial

    log, cfg = load_trial(log_path, ICUB_CONFIG)
    aligned = align(log, cfg)
    return log_path, log, cfg, aligned, compute_kinematics(aligned, cfg), estimate(log, cfg)


def test_icub_tilt_from_gyro_accelerometer_matches_motion_capture(icub) -> None:
    log_path, _, _, aligned, kin, _ = icub
    assert kin.orientation_source == "complementary_filter"
    vt, vq = _vicon(log_path)
    idx = np.clip(np.searchsorted(vt, aligned.t_ns), 0, vt.size - 1)
    up_est = kin.base_rotation_world[:, 2, :]  # world z in root_link axes
    up_ref = Rotation.from_quat(vq[idx]).as_matrix()[:, 2, :]
    err = np.degrees(np.arccos(np.clip(np.sum(up_est * up_ref, axis=1), -1.0, 1.0)))
    assert np.sqrt(np.mean(err**2)) < 2.0  # measured 1.2 deg RMS; the base leans 7 deg
    assert np.median(err) < 1.0


def test_icub_contact_follows_the_sole_loads(icub) -> None:
    """The kinematic contact (no force sensor used) against the sole wrenches: a loaded foot is in contact."""
    _, _, cfg, aligned, _, est = icub
    for foot, sensor in (("left", "left_sole"), ("right", "right_sole")):
        fz = aligned.ft[sensor][:, 2]
        contact = est.feet[foot].contact
        assert np.mean(contact == (fz > 20.0)) > 0.93  # measured 96-97 % (default SURALP thresholds: 89-93 %)
        assert np.sum(~contact & (fz > 50.0)) <= 10  # measured 0-2 frames (defaults: 53 and 87)
        assert 0.10 < np.mean(~contact) < 0.25  # the README: under 20 N 15-17 % of the time


def test_icub_total_vertical_force_against_the_sole_wrenches(icub) -> None:
    _, _, _, _, _, est = icub
    weight = est.total_mass_kg * 9.81
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    keep = t >= 0.3
    measured = sum(est.measured_ft_wrench_sole[s][:, 2] for s in est.measured_ft_foot)
    err = 100.0 * (est.total_force_world[:, 2] - measured)[keep] / weight
    # 10.7 % measured (12.4 % when the orientation estimate was differentiated): the accelerometer's own
    # 10-50 Hz content (1.3 m/s^2 RMS, absent from the F/T-based sole wrenches) dominates it.
    assert np.sqrt(np.nanmean(err**2)) < 12.0
    assert abs(np.nanmean(err)) < 3.0  # the URDF mass is 1.6 % low (README)
