"""The whole estimation pipeline: synthetic statics, the F/T compensation against Pinocchio's RNEA, and the
MuJoCo walking simulator's ground truth (when the simulator is installed)."""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.estimate import PHASE_DOUBLE, estimate, to_dataframe
from grf_audit.estimate.estimator import ft_to_ground_wrench_sole
from grf_audit.estimate.wrench_qp import STATUS_FAILED, STATUS_NO_DATA, sole_constraint_matrix
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.types import ImuStream, JointStream, TrialLog, WrenchStream

G = 9.81
MG = suralp.TOTAL_MASS_KG * G
HAVE_SIM = importlib.util.find_spec("mujoco") is not None and importlib.util.find_spec(
    "grf_audit.sim.physics"
)


@pytest.fixture(scope="module")
def cfg():
    return parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")


@pytest.fixture(scope="module")
def model():
    return pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())


def _log(t_ns, q, dq, r_imu, spec_imu, gyro_imu, ft: dict[str, np.ndarray]) -> TrialLog:
    imu = ImuStream("/imu", "imu", t_ns, gyro_imu, spec_imu, Rotation.from_matrix(r_imu).as_quat())
    js = JointStream("/joint_states", tuple(suralp.joint_names()), t_ns, q, dq)
    wrenches = {
        f"/ft/{side}": WrenchStream(f"/ft/{side}", f"{side[0]}_ft_sensor", t_ns, w[:, :3], w[:, 3:])
        for side, w in ft.items()
    }
    return TrialLog("synthetic", int(t_ns[0]), int(t_ns[-1]), (), imu, js, wrenches)


def _squat_pose(n: int, theta: float = 0.3) -> np.ndarray:
    q = np.zeros((n, 12))
    for leg in (0, 6):
        q[:, leg + 2], q[:, leg + 3], q[:, leg + 4] = -theta, 2 * theta, -theta
    return q


def _reading_from_ground(model, q, r_base, foot: str, ground_sole: np.ndarray) -> np.ndarray:
    """Static F/T reading (foot on leg, sensor frame) when the ground pushes ``ground_sole`` on the foot."""
    data = model.createData()
    qf = np.concatenate([[0, 0, 0], Rotation.from_matrix(r_base).as_quat(), q])
    pin.framesForwardKinematics(model, data, qf)
    pin.centerOfMass(model, data, qf)
    p = foot[0]
    sole, ft = data.oMf[model.getFrameId(f"{p}_sole")], data.oMf[model.getFrameId(f"{p}_ft_sensor")]
    foot_body = [b for b in suralp.bodies() if b.name == f"{p}_foot"][0]
    joint = data.oMi[model.getJointId(f"{p}_ankle_roll")]
    c_foot = joint.act(np.array(foot_body.com_link))
    f_ground = sole.rotation @ ground_sole[:3]
    m_ground_sole = sole.rotation @ ground_sole[3:]
    weight = foot_body.mass_kg * np.array([0, 0, -G])
    # Foot at rest: what it passes to the leg is the ground's push plus its own weight, about the sensor.
    force = f_ground + weight
    torque = m_ground_sole + np.cross(sole.translation - ft.translation, f_ground)
    torque += np.cross(c_foot - ft.translation, weight)
    return np.concatenate([ft.rotation.T @ force, ft.rotation.T @ torque])


def test_standing_still_weight_split_and_sensor_side(cfg, model) -> None:
    n = 300
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    q = _squat_pose(n)
    r_base = np.tile(Rotation.from_euler("xyz", [0.0, -0.03, 0.4]).as_matrix(), (n, 1, 1))  # pitched, yawed
    spec = np.einsum(
        "nji,j->ni", r_base, [0.0, 0.0, G]
    )  # the IMU (on the trunk, no mount rotation) reads +g up
    ground = {
        "left": np.array([3.0, -2.0, 600.0, 5.0, -8.0, 0.5]),
        "right": np.array([-3.0, 2.0, 518.0, -4.0, 6.0, -0.2]),
    }
    ft = {s: np.tile(_reading_from_ground(model, q[0], r_base[0], s, ground[s]), (n, 1)) for s in ground}
    log = _log(t_ns, q, np.zeros((n, 12)), r_base, spec, np.zeros((n, 3)), ft)
    for model_name in ("paper", "centroidal"):
        est = estimate(log, cfg, model_name)
        assert np.all(est.phase == PHASE_DOUBLE)
        total = est.feet["left"].wrench_sole + est.feet["right"].wrench_sole
        sole_rot = est.kinematics.sole["left"].rotation_world
        total_world = np.einsum("nij,nj->ni", sole_rot, total[:, :3])  # both soles flat and parallel here
        np.testing.assert_allclose(total_world, np.tile([0, 0, MG], (n, 1)), atol=1e-6 * MG)
        assert est.observable["sum"].all() and not est.observable["left"].any()
        # Anchored world: soles' midpoint at the origin, CoM above it.
        mid = 0.5 * (
            est.kinematics.sole["left"].position_world[0] + est.kinematics.sole["right"].position_world[0]
        )
        np.testing.assert_allclose(mid, 0.0, atol=1e-12)
        assert 0.5 < est.com_world[0, 2] < 0.8
        for f in ("left", "right"):
            g = sole_constraint_matrix(cfg.friction_coefficient, cfg.feet[f].sole_polygon_bounds)
            assert np.all(est.feet[f].wrench_sole @ g.T <= 1e-9 * MG)
            np.testing.assert_allclose(
                est.feet[f].point_normal_force.sum(axis=1), est.feet[f].wrench_sole[:, 2]
            )
    # The sensors' side: the static reading turned back into the ground's wrench, exactly.
    for s, foot in (("ft_left", "left"), ("ft_right", "right")):
        np.testing.assert_allclose(est.measured_ft_wrench_sole[s], np.tile(ground[foot], (n, 1)), atol=1e-6)
    df = to_dataframe(est, cfg)
    points = [f"{foot}.{p}.fz" for p in suralp.CONTACT_POINT_NAMES]
    expected = ["t_ns"]
    for foot in ("left", "right"):
        expected += [f"{foot}.contact"] + [f"{foot}.{c}" for c in ("fx", "fy", "fz", "mx", "my", "mz")]
        expected += [f"{foot}.cop_x", f"{foot}.cop_y"] + [
            f"{foot}.{p}.fz" for p in suralp.CONTACT_POINT_NAMES
        ]
    assert list(df.columns) == expected + ["com.x", "com.y", "com.z"] and points
    assert df["t_ns"].dtype == np.int64 and df["left.contact"].dtype == bool


def test_frames_without_imu_are_not_estimated(cfg) -> None:
    n = 300
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    r = np.tile(np.eye(3), (n, 1, 1))
    log = _log(
        t_ns, _squat_pose(n), np.zeros((n, 12)), r, np.tile([0.0, 0.0, G], (n, 1)), np.zeros((n, 3)), {}
    )
    imu = log.imu
    assert imu is not None and imu.orientation_xyzw is not None
    late = dataclasses.replace(  # the IMU starts 50 ms after the encoders
        imu,
        t_ns=imu.t_ns[50:],
        angular_velocity_imu=imu.angular_velocity_imu[50:],
        specific_force_imu=imu.specific_force_imu[50:],
        orientation_xyzw=imu.orientation_xyzw[50:],
    )
    est = estimate(dataclasses.replace(log, imu=late), cfg)
    assert np.all(est.wrench_qp_status[:50] == STATUS_NO_DATA) and np.all(
        est.wrench_qp_status[50:] != STATUS_NO_DATA
    )
    assert np.all(np.isnan(est.feet["left"].wrench_sole[:50])) and not est.observable["sum"][:50].any()
    tot = est.feet["left"].wrench_sole[50:, 2] + est.feet["right"].wrench_sole[50:, 2]
    np.testing.assert_allclose(tot, MG, rtol=1e-7)
    assert np.all(np.isfinite(est.com_world[50:]))
    soles = est.kinematics.sole
    np.testing.assert_allclose(
        soles["left"].position_world[50] + soles["right"].position_world[50], 0.0, atol=1e-12
    )


def test_hanging_foot_compensated_wrench_is_zero(cfg, model) -> None:
    """Robot held in the air, left leg swinging: the ankle F/T sensor carries only the foot's weight and
    inertia (computed here by Pinocchio's RNEA), so the ground's wrench must come out as zero."""
    n = 1500
    dt = 1e-3
    t = np.arange(n) * dt
    rng = np.random.default_rng(5)
    w = 2 * np.pi * rng.uniform(0.8, 2.0, 6)
    amp = rng.uniform(0.1, 0.3, 6)
    q = _squat_pose(n, 0.2)
    dq = np.zeros((n, 12))
    ddq = np.zeros((n, 12))
    q[:, :6] += amp * np.sin(w * t[:, None])
    dq[:, :6] = amp * w * np.cos(w * t[:, None])
    ddq[:, :6] = -amp * w**2 * np.sin(w * t[:, None])
    r_base = np.tile(Rotation.from_euler("xyz", [0.1, 0.05, -0.3]).as_matrix(), (n, 1, 1))
    data = model.createData()
    jid = model.getJointId("l_ankle_roll")
    m_joint_sensor = model.frames[model.getFrameId("l_ft_sensor")].placement
    reading = np.zeros((n, 6))
    for k in range(n):
        qk = np.concatenate([[0, 0, 0], Rotation.from_matrix(r_base[k]).as_quat(), q[k]])
        pin.rnea(model, data, qk, np.concatenate([np.zeros(6), dq[k]]), np.concatenate([np.zeros(6), ddq[k]]))
        leg_on_foot = m_joint_sensor.actInv(data.f[jid])  # the parent's wrench on the foot, sensor frame
        reading[k] = -leg_on_foot.vector  # sign +1: the foot's wrench on the leg
    spec = np.einsum("nji,j->ni", r_base, [0.0, 0.0, G])
    log = _log(np.round(t * 1e9).astype(np.int64), q, dq, r_base, spec, np.zeros((n, 3)), {"left": reading})
    est = estimate(log, cfg, derivative_window_s=0.011)  # the algebra, not the noise trade-off of the default
    got = est.measured_ft_wrench_sole["ft_left"][10:-10]
    assert np.abs(got[:, :3]).max() < 0.05  # N, against a foot weight of 21.6 N and its inertia
    assert np.abs(got[:, 3:]).max() < 0.005  # N m
    assert np.all(np.isnan(est.measured_ft_wrench_sole["ft_right"]))  # no right sensor in this log
    # The reading itself is far from zero: without the compensation a healthy sensor would look biased.
    assert np.abs(reading[:, :3]).max() > 15.0
    # The other sign convention (reading = the leg's wrench on the foot) gives the same ground wrench.
    s_neg = dataclasses.replace(cfg.ft_sensors[0], sign=-1.0)
    al = dataclasses.replace(
        _aligned_like(est), ft={"ft_left": -reading, "ft_right": np.full((n, 6), np.nan)}
    )
    np.testing.assert_allclose(ft_to_ground_wrench_sole(al, est.kinematics, s_neg)[10:-10], got, atol=1e-9)


def _aligned_like(est):
    """A minimal AlignedTrial carrying the timeline, for ft_to_ground_wrench_sole (it reads only ``ft``)."""
    from grf_audit.estimate.align import AlignedTrial

    n = est.n
    return AlignedTrial(
        est.t_ns,
        (),
        np.zeros((n, 0)),
        np.zeros((n, 0)),
        "log",
        np.zeros((n, 3)),
        np.zeros((n, 3)),
        None,
        {},
        {},
        {},
    )


@pytest.fixture(scope="module")
def sim():
    if not HAVE_SIM:
        pytest.skip("MuJoCo simulator not available")
    from grf_audit.sim.physics import simulate_walk

    return simulate_walk(3.0, 0)


def _sim_log(rec) -> TrialLog:
    t = rec.t_ns.astype(np.int64)
    imu = ImuStream(
        "/imu", "imu", t, rec.imu_angular_velocity_imu, rec.imu_specific_force_imu, rec.imu_orientation_xyzw
    )
    js = JointStream("/joint_states", rec.joint_names, t, rec.joint_position, rec.joint_velocity)
    w = {
        f"/ft/{s}": WrenchStream(
            f"/ft/{s}", f"{s[0]}_ft_sensor", t, rec.ft_force_sensor[s], rec.ft_torque_sensor[s]
        )
        for s in ("left", "right")
    }
    return TrialLog("sim", int(t[0]), int(t[-1]), (), imu, js, w)


def test_walking_estimates_against_simulator_truth(cfg, sim) -> None:
    rec = sim
    log = _sim_log(rec)
    results = {}
    for model_name in ("paper", "centroidal"):
        est = estimate(log, cfg, model_name)
        assert not np.any(est.wrench_qp_status == STATUS_FAILED) and not np.any(
            est.wrench_qp_status == STATUS_NO_DATA
        )
        agree = np.mean([np.mean(est.feet[f].contact == rec.contact[f]) for f in ("left", "right")])
        assert agree >= 0.95
        tot = est.feet["left"].wrench_sole[:, 2] + est.feet["right"].wrench_sole[:, 2]
        tot_true = rec.wrench_sole["left"][:, 2] + rec.wrench_sole["right"][:, 2]
        rms_total = np.sqrt(np.mean((tot - tot_true) ** 2)) / MG
        stance = []
        for f, code in (("left", 1), ("right", 2)):
            m = est.phase == code
            stance.append(
                np.sqrt(np.mean((est.feet[f].wrench_sole[m, 2] - rec.wrench_sole[f][m, 2]) ** 2)) / MG
            )
            g = sole_constraint_matrix(cfg.friction_coefficient, cfg.feet[f].sole_polygon_bounds)
            assert np.all(est.feet[f].wrench_sole @ g.T <= 1e-7 * MG)  # friction cone and CoP in the sole
        results[model_name] = (rms_total, max(stance))
        assert rms_total < 0.03 and max(stance) < 0.03
    # Note 1 carried out: the CoM's acceleration and H_dot beat the accelerometer (measured 0.2 % vs 1.3 %).
    assert results["centroidal"][0] < 0.5 * results["paper"][0]
    assert results["centroidal"][1] < 0.01
    # The ankle sensors, compensated for the foot, agree with the engine's contact wrench.
    for s, f in est.measured_ft_foot.items():
        err = est.measured_ft_wrench_sole[s] - rec.wrench_sole[f]
        assert np.sqrt(np.mean(err[:, 2] ** 2)) < 2.0  # N (measured 0.3 N)
    np.testing.assert_allclose(est.com_world, rec.com_world, atol=0.02)
    if importlib.util.find_spec("grf_audit.sim.simulate"):
        from grf_audit.sim.sensors import apply_sensor_models
        from grf_audit.sim.simulate import truth_table

        truth = truth_table(rec, apply_sensor_models(rec, np.random.default_rng(0)))
        assert list(to_dataframe(est, cfg).columns) == list(truth.columns)
