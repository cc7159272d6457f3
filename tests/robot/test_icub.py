"""The iCub recording (../shared/real_logs/icub: 100 Hz, jittered stamps, tilted IMU without orientation, sole
wrenches) through kinematics, contact detection and the estimate; plus the kinematics helpers it needs, on
synthetic signals. The real-log tests skip cleanly without ../shared."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, shared_path
from scipy.spatial.transform import Rotation

from grf_audit.estimate.kinematics import (
    GRAVITY_M_S2,
    compute_kinematics,
    relative_acceleration,
    rotating_rate,
)
from grf_audit.numerics import regular_sample_times
from grf_audit.robot.model import RobotModel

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


def _vicon(log_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion-capture stamps, positions (m, world) and orientations (xyzw) of root_link: a reference to check
    against only."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    t, p, q = [], [], []
    with open(log_path, "rb") as f:
        reader = make_reader(f)
        for schema, _, message in reader.iter_messages(topics=["/vicon/root_link"]):
            assert schema is not None
            m = store.deserialize_cdr(message.data, schema.name)
            o, x = m.pose.orientation, m.pose.position
            t.append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec)
            p.append([x.x, x.y, x.z])
            q.append([o.x, o.y, o.z, o.w])
    return np.array(t, dtype=np.int64), np.array(p), np.array(q)


def _header_frame_ids(log_path: Path, topics: list[str]) -> dict[str, set[str]]:
    """The header frame_id of every message on each of ``topics``."""
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    out: dict[str, set[str]] = {tp: set() for tp in topics}
    with open(log_path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=topics):
            assert schema is not None
            out[channel.topic].add(store.deserialize_cdr(message.data, schema.name).header.frame_id)
    return out


@pytest.fixture(scope="module")
def icub():
    log_path = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    shared_path("real_logs", "icub", "iCubGenova04.urdf")
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate
    from grf_audit.estimate.align import align

    log, cfg = load_trial(log_path, ICUB_CONFIG)
    robot = RobotModel.from_config(cfg)
    aligned = align(log, robot)
    return log_path, log, cfg, aligned, compute_kinematics(aligned, robot), estimate(log, cfg)


def test_icub_tilt_from_gyro_accelerometer_matches_motion_capture(icub) -> None:
    log_path, _, _, aligned, kin, _ = icub
    assert kin.orientation_source == "complementary_filter"
    vt, _, vq = _vicon(log_path)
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


# --- what the sole wrenches are: frame, conventions, and the shear they carry (motion capture as reference) ---


def _standstill(log_path: Path, t_ns: np.ndarray, half_window_s: float = 0.25, travel_m: float = 0.003):
    """(n,) bool: motion capture shows root_link within ``travel_m`` over +-``half_window_s``: m a ~ 0."""
    vt, vp, _ = _vicon(log_path)
    p = vp[np.clip(np.searchsorted(vt, t_ns), 0, vt.size - 1)]
    still = np.zeros(t_ns.size, dtype=bool)
    for k in range(t_ns.size):
        near = np.abs(t_ns - t_ns[k]) <= half_window_s * 1e9
        still[k] = np.all(np.ptp(p[near], axis=0) < travel_m)
    return still


def _frame_rotations_world(cfg, aligned, kin, rows: np.ndarray, names: list[str]) -> dict[str, np.ndarray]:
    """World orientation (k, 3, 3) of URDF frames at ``rows``: encoders and our base orientation."""
    import pinocchio as pin

    from grf_audit.robot.model import frame_id

    model = RobotModel.from_config(cfg).model
    data = model.createData()
    cols = [aligned.joint_names.index(model.names[j]) for j in range(2, model.njoints)]
    fids = {n: frame_id(model, n, "candidate frame", "test") for n in names}
    out = {n: np.empty((rows.size, 3, 3)) for n in names}
    for i, k in enumerate(rows):
        pin.framesForwardKinematics(
            model, data, np.concatenate([[0, 0, 0, 0, 0, 0, 1], aligned.q_joints[k, cols]])
        )
        for n, fid in fids.items():
            out[n][i] = kin.base_rotation_world[k] @ data.oMf[fid].rotation
    return out


def test_icub_configured_wrench_frames_are_the_logged_frame_ids(icub) -> None:
    log_path, _, cfg, _, _, _ = icub
    ids = _header_frame_ids(log_path, [s.topic for s in cfg.ft_sensors])
    for s in cfg.ft_sensors:
        assert ids[s.topic] == {s.frame}  # /wrench/l_sole: {"l_sole"}, /wrench/r_sole: {"r_sole"}
        assert s.frame == cfg.feet[s.foot].sole_frame and s.sign == 1


def test_icub_standstill_sole_forces_balance_in_no_foot_frame(icub) -> None:
    """Standing still (motion capture: m a ~ 0) both feet's forces must sum to m g, vertical. In the logged
    frames (l_sole, r_sole) they carry m g vertically but ~50 N horizontally, and no other frame of either
    foot (nor a flipped sign) removes that: the shear is in the readings, not in our frame choice."""
    log_path, _, cfg, aligned, kin, _ = icub
    rows = np.flatnonzero(_standstill(log_path, aligned.t_ns) & kin.valid)[::4]
    assert rows.size > 50  # it stands for ~5 s (0-3 s, 3.4-5.3 s)
    weight = kin.total_mass_kg * GRAVITY_M_S2
    sensor = {s.foot: s for s in cfg.ft_sensors}
    frames = {
        foot: [f"{p}_sole", f"{p}_foot", f"{p}_ankle_1", f"{p}_ankle_2", f"{p}_foot_dh_frame"]
        for foot, p in (("left", "l"), ("right", "r"))
    }
    rot = _frame_rotations_world(cfg, aligned, kin, rows, frames["left"] + frames["right"])
    # Each foot's mean world force for every (frame, sign): the sum is linear, so combine the means.
    mean_world = {
        (foot, name, sign): np.mean(
            np.einsum("nij,nj->ni", rot[name], sign * aligned.ft[sensor[foot].name][rows, :3]), 0
        )
        for foot, names in frames.items()
        for name in names
        for sign in (1, -1)
    }
    configured = sum(mean_world[(f, s.frame, s.sign)] for f, s in sensor.items())
    assert abs(configured[2] - weight) < 0.05 * weight  # 333 N against the URDF's 324 N
    assert np.hypot(*configured[:2]) > 0.10 * weight  # 52 N: 16 % of the weight
    plausible = 0
    for (fl, nl, sl), left in mean_world.items():
        for (fr, nr, sr), right in mean_world.items():
            if fl != "left" or fr != "right":
                continue
            total = left + right
            if abs(total[2] - weight) < 0.05 * weight:  # frames that carry the weight vertically
                plausible += 1
                assert np.hypot(*total[:2]) > 0.10 * weight, (nl, sl, nr, sr)  # least: 50 N
    assert plausible >= 8


def _static_cop_offset(aligned, kin, rows, convention: dict[str, tuple[np.ndarray, np.ndarray]]):
    """Horizontal distance (m) from under the CoM to the total CoP of both feet's vertical forces and moments
    (shear excluded) over ``rows``, each foot's reading mapped by its (force, moment) axis matrices."""
    m_com = np.zeros(3)
    fz = 0.0
    for foot in ("left", "right"):
        a_f, a_m = convention[foot]
        w = aligned.ft[f"{foot}_sole"][rows]
        r = kin.sole[foot].rotation_world[rows]
        f = np.einsum("nij,jk,nk->ni", r, a_f, w[:, :3])
        f[:, :2] = 0.0
        m = np.einsum("nij,jk,nk->ni", r, a_m, w[:, 3:])
        m_com += np.mean(m + np.cross(kin.sole[foot].position_world[rows] - kin.com_world[rows], f), 0)
        fz += float(np.mean(f[:, 2]))
    return float(np.hypot(m_com[0], m_com[1]) / fz)


def test_icub_sole_conventions_agree_and_the_shear_is_not_a_force_on_the_body(icub) -> None:
    """Standing still, the moment balance about the CoM tests the readings' axis conventions and the shear.
    As logged, the total CoP lies under the CoM; mirroring or turning the right foot's axes moves it by
    centimetres. An external pull (harness, cable) balancing the logged ~50 N shear would have to act at the
    soles' height, not on the body: the shear is not a force the robot feels."""
    log_path, _, _, aligned, kin, _ = icub
    rows = np.flatnonzero(_standstill(log_path, aligned.t_ns) & kin.valid)
    same = (np.eye(3), np.eye(3))
    logged = _static_cop_offset(aligned, kin, rows, {"left": same, "right": same})
    assert logged < 0.015  # 6.5 mm
    flips = {  # (force axes, moment axes): a mirror flips a pseudo-vector's other components
        "mirror y": (np.diag([1.0, -1, 1]), np.diag([-1.0, 1, -1])),
        "mirror x": (np.diag([-1.0, 1, 1]), np.diag([1.0, -1, -1])),
        "turned 180 deg": (np.diag([-1.0, -1, 1]), np.diag([-1.0, -1, 1])),
        "moments negated": (np.eye(3), -np.eye(3)),
    }
    for name, flip in flips.items():
        assert _static_cop_offset(aligned, kin, rows, {"left": same, "right": flip}) > 2 * logged, (
            name
        )  # 29-77 mm
    # Height at which the force cancelling the logged shear would balance the logged moments about the CoM.
    f_h = np.zeros(3)
    m_com = np.zeros(3)
    z_sole = np.zeros(rows.size)
    for foot in ("left", "right"):
        w = aligned.ft[f"{foot}_sole"][rows]
        r = kin.sole[foot].rotation_world[rows]
        f = np.einsum("nij,nj->ni", r, w[:, :3])
        m = np.einsum("nij,nj->ni", r, w[:, 3:])
        lever = kin.sole[foot].position_world[rows] - kin.com_world[rows]
        f_h += np.mean(f, 0)
        m_com += np.mean(m + np.cross(lever, f), 0)
        z_sole += 0.5 * lever[:, 2]
    f_ext = -f_h[:2]
    per_m = np.array([-f_ext[1], f_ext[0]])  # horizontal moment about the CoM of f_ext acting 1 m above it
    z_ext = -float(per_m @ m_com[:2]) / float(per_m @ per_m)
    assert np.hypot(*f_ext) > 0.1 * kin.total_mass_kg * GRAVITY_M_S2
    assert np.linalg.norm(m_com[:2]) > 10.0  # 28 N m that the shear's lever arm puts about the CoM
    assert abs(z_ext - float(np.mean(z_sole))) < 0.1  # 0.55 m below the CoM; soles at 0.53 m
    assert np.linalg.norm(m_com[:2] + z_ext * per_m) < 0.2 * np.linalg.norm(m_com[:2])  # 1.9 of 28 N m


def test_icub_shear_error_grows_with_load_on_both_feet(icub) -> None:
    """Where one foot's wrench is observable, both sole wrenches read a backward shear of ~15 % of the
    weight in single support and none in swing: a load-proportional error (tilt or cross-talk) on both feet,
    not an offset of one."""
    _, _, _, _, _, est = icub
    weight = est.total_mass_kg * GRAVITY_M_S2
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    for sensor, foot in est.measured_ft_foot.items():
        fe = est.feet[foot]
        other = est.feet["right" if foot == "left" else "left"]
        meas = est.measured_ft_wrench_sole[sensor]
        swing = ~fe.contact & other.contact & (t > 0.3)
        single = fe.observable & fe.contact & ~other.contact
        assert swing.sum() > 50 and single.sum() > 50
        assert abs(np.nanmean(meas[swing, 0])) < 0.02 * weight  # 0.9 N (left), 0.4 N (right)
        shear = np.nanmean(meas[single, 0] - fe.wrench_sole[single, 0])
        assert shear < -0.08 * weight, foot  # -51.5 N (left), -44.1 N (right)
