"""TALOS from example-robot-data: our configuration, kinematics and estimator against Pinocchio's own results.

The PyPI wheel ``example-robot-data`` ships URDF, SRDF and meshes under its cmeel prefix (the Python loaders
are a separate package, ``example-robot-data-loaders``), so the files are found through the installed
distribution; every test skips cleanly where it is not installed. The robot stands still in the SRDF's
``half_sitting`` pose (base level, the SRDF's root orientation), or takes seeded random leg configurations.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.errors import ConfigError
from grf_audit.estimate import PHASE_DOUBLE, estimate
from grf_audit.estimate.align import align
from grf_audit.estimate.kinematics import GRAVITY_M_S2, compute_kinematics
from grf_audit.estimate.wrench_qp import STATUS_FAILED, STATUS_NO_DATA, sole_constraint_matrix
from grf_audit.robot.config import RobotConfig, load_config_file
from grf_audit.robot.model import RobotModel
from grf_audit.types import ImuStream, JointStream, TrialLog, WrenchStream

CONFIG = Path(__file__).resolve().parents[2] / "sample_logs" / "robots" / "talos.json"
G_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
FEET = {"left": "left_sole_link", "right": "right_sole_link"}
FT = {
    "left": ("left_ankle_ft", "/left_ankle_ft", "leg_left_6_joint"),
    "right": ("right_ankle_ft", "/right_ankle_ft", "leg_right_6_joint"),
}
LEG_JOINTS = [f"leg_{s}_{i}_joint" for s in ("left", "right") for i in range(1, 7)]


def _talos_files() -> tuple[Path, Path]:
    """talos_reduced.urdf (what example-robot-data's loader ``load("talos")`` uses) and talos.srdf."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed")
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/talos_data")))
    urdf, srdf = root / "robots" / "talos_reduced.urdf", root / "srdf" / "talos.srdf"
    if not (urdf.is_file() and srdf.is_file()):
        pytest.skip(f"example-robot-data has no TALOS files under {root}")
    return urdf, srdf


@pytest.fixture(scope="module")
def talos() -> tuple[RobotConfig, pin.Model, np.ndarray]:
    """Our configuration (URDF from the override), Pinocchio's own model and its half-sitting q."""
    urdf, srdf = _talos_files()
    cfg = load_config_file(CONFIG, urdf=urdf)
    model = pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())
    pin.loadReferenceConfigurations(model, str(srdf), False)
    return cfg, model, np.array(model.referenceConfigurations["half_sitting"])


def _joint_values(model: pin.Model, q: np.ndarray) -> dict[str, float]:
    return {model.names[j]: float(q[model.joints[j].idx_q]) for j in range(2, model.njoints)}


def _log(
    cfg: RobotConfig,
    model: pin.Model,
    qs: np.ndarray,
    ft: dict[str, np.ndarray] | None = None,
    seed: int = 0,
) -> TrialLog:
    """A 1 kHz log of the configurations ``qs`` (n, nq): encoders (columns in a shuffled order: the names map
    them), an IMU whose orientation and specific force (+g up) are those of imu_link, optional F/T readings."""
    n = qs.shape[0]
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    names = list(RobotModel.from_config(cfg).moving_joints)
    np.random.default_rng(seed).shuffle(names)
    pos = np.array([[_joint_values(model, q)[nm] for nm in names] for q in qs])
    data = model.createData()
    r_imu = np.empty((n, 3, 3))
    for k, q in enumerate(qs):
        pin.framesForwardKinematics(model, data, q)
        r_imu[k] = data.oMf[model.getFrameId("imu_link")].rotation
    spec = np.einsum("nji,j->ni", r_imu, -G_WORLD)  # at rest: a - g = +g up, in the IMU frame
    imu = ImuStream(
        "/base_imu", "imu_link", t_ns, np.zeros((n, 3)), spec, Rotation.from_matrix(r_imu).as_quat()
    )
    js = JointStream("/joint_states", tuple(names), t_ns, pos, np.zeros_like(pos))
    wrenches = {}
    for side, reading in (ft or {}).items():
        _, topic, joint = FT[side]
        frame = joint.replace("joint", "link")
        w = np.tile(reading, (n, 1))
        wrenches[topic] = WrenchStream(topic, frame, t_ns, w[:, :3], w[:, 3:])
    return TrialLog("talos synthetic", int(t_ns[0]), int(t_ns[-1]), (), imu, js, wrenches)


def _standing_loads(model: pin.Model, q: np.ndarray) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """What standing still implies: each foot's ground wrench (sole frame, about the sole origin) and its
    ankle F/T reading (the foot's wrench on the leg, in leg_*_6_link, about its origin).

    Vertical forces at one point per sole, at the CoM's x, shared by the lever rule in y: the total is m g
    through the CoM, no moment about it (one statically admissible split of the many)."""
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    c = pin.centerOfMass(model, data, q)
    weight = pin.computeTotalMass(model) * GRAVITY_M_S2
    point = {}
    for side, frame in FEET.items():
        m = data.oMf[model.getFrameId(frame)]
        dx = (c[0] - m.translation[0]) / m.rotation[0, 0]  # along the sole's x, to the CoM's world x
        point[side] = m.translation + m.rotation[:, 0] * dx
    share_left = (c[1] - point["right"][1]) / (point["left"][1] - point["right"][1])
    ground, reading = {}, {}
    for side, frame in FEET.items():
        sole = data.oMf[model.getFrameId(frame)]
        f_w = np.array([0.0, 0.0, weight * (share_left if side == "left" else 1.0 - share_left)])
        m_sole_w = np.cross(point[side] - sole.translation, f_w)
        ground[side] = np.concatenate([sole.rotation.T @ f_w, sole.rotation.T @ m_sole_w])
        # The foot (the body of leg_*_6_joint, sole link merged in) at rest passes the ground's push plus its
        # own weight to the leg; the sensor frame is leg_*_6_link, the joint's frame.
        jid = model.getJointId(FT[side][2])
        o = data.oMi[jid]
        inertia = model.inertias[jid]
        c_foot = o.act(inertia.lever)
        w_foot = inertia.mass * G_WORLD
        force = f_w + w_foot
        torque = np.cross(point[side] - o.translation, f_w) + np.cross(c_foot - o.translation, w_foot)
        reading[side] = np.concatenate([o.rotation.T @ force, o.rotation.T @ torque])
    return ground, reading


def _pin_frames(model: pin.Model, q: np.ndarray) -> tuple[np.ndarray, dict[str, pin.SE3]]:
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    c = pin.centerOfMass(model, data, q).copy()
    names = [*FEET.values(), "leg_left_6_link", "leg_right_6_link", "imu_link"]
    return c, {nm: pin.SE3(data.oMf[model.getFrameId(nm)]) for nm in names}


def test_config_needs_the_urdf_override() -> None:
    """The URDF lives in site-packages: the configuration names none, and says so without the override."""
    with pytest.raises(ConfigError, match="no 'urdf'"):
        load_config_file(CONFIG)


def test_half_sitting_kinematics_match_pinocchio(talos) -> None:
    cfg, model, q0 = talos
    n = 50
    robot = RobotModel.from_config(cfg)
    kin = compute_kinematics(align(_log(cfg, model, np.tile(q0, (n, 1))), robot), robot)
    assert kin.valid.all()
    assert kin.total_mass_kg == pytest.approx(pin.computeTotalMass(model), rel=1e-12)
    c, frames = _pin_frames(model, q0)
    mid_pin = 0.5 * (frames[FEET["left"]].translation + frames[FEET["right"]].translation)
    mid = 0.5 * (kin.sole["left"].position_world + kin.sole["right"].position_world)
    np.testing.assert_allclose(kin.com_world - mid, np.tile(c - mid_pin, (n, 1)), atol=1e-9)
    # The IMU sits on torso_2_link, two joints above the base: the base orientation is recovered through them.
    np.testing.assert_allclose(kin.base_rotation_world, np.tile(np.eye(3), (n, 1, 1)), atol=1e-9)
    for side, frame in FEET.items():
        m = frames[frame]
        np.testing.assert_allclose(
            kin.sole[side].position_world - mid, np.tile(m.translation - mid_pin, (n, 1)), atol=1e-9
        )
        np.testing.assert_allclose(kin.sole[side].rotation_world, np.tile(m.rotation, (n, 1, 1)), atol=1e-9)
    np.testing.assert_allclose(kin.com_acceleration_world, 0.0, atol=1e-9)
    np.testing.assert_allclose(kin.angular_momentum_rate_world, 0.0, atol=1e-9)


def test_half_sitting_estimate_statics(talos) -> None:
    cfg, model, q0 = talos
    n = 300
    ground, reading = _standing_loads(model, q0)
    est = estimate(_log(cfg, model, np.tile(q0, (n, 1)), reading), cfg)
    mg = est.total_mass_kg * GRAVITY_M_S2
    assert not np.any(np.isin(est.wrench_qp_status, (STATUS_FAILED, STATUS_NO_DATA)))
    assert np.all(est.phase == PHASE_DOUBLE)
    kin = est.kinematics
    f_world = {
        f: np.einsum("nij,nj->ni", kin.sole[f].rotation_world, est.wrench_sole[f][:, :3]) for f in FEET
    }
    total = f_world["left"] + f_world["right"]
    assert np.max(np.abs(total[:, 2] / mg - 1.0)) < 0.005
    np.testing.assert_allclose(total[:, :2], 0.0, atol=1e-6 * mg)
    for f in FEET:
        g = sole_constraint_matrix(cfg.friction_coefficient, cfg.feet[f].sole_polygon_bounds)
        assert np.all(est.wrench_sole[f] @ g.T <= 1e-7 * mg)  # friction pyramid, CoP inside the sole
        assert np.all(est.wrench_sole[f][:, 2] > 0.2 * mg)  # both feet carry a real share
    # The two feet's CoP together (total moment about a point on the ground) is the CoM's ground projection.
    o = 0.5 * (kin.sole["left"].position_world + kin.sole["right"].position_world)
    moment = np.zeros((n, 3))
    for f in FEET:
        m_w = np.einsum("nij,nj->ni", kin.sole[f].rotation_world, est.wrench_sole[f][:, 3:])
        moment += m_w + np.cross(kin.sole[f].position_world - o, f_world[f])
    cop = o[:, :2] + np.column_stack([-moment[:, 1], moment[:, 0]]) / total[:, 2:3]
    assert np.max(np.linalg.norm(cop - est.com_world[:, :2], axis=1)) < 0.003
    # ... and that is Pinocchio's CoM, relative to the soles' midpoint.
    c, frames = _pin_frames(model, q0)
    mid_pin = 0.5 * (frames[FEET["left"]].translation + frames[FEET["right"]].translation)
    np.testing.assert_allclose(cop - o[:, :2], np.tile((c - mid_pin)[:2], (n, 1)), atol=0.003)
    # The ankle F/T readings (leg_*_6_link, 0.107 m above the sole) turned back into the ground's wrench.
    for f in FEET:
        np.testing.assert_allclose(
            est.measured_ft_wrench_sole[FT[f][0]], np.tile(ground[f], (n, 1)), atol=1e-6
        )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_leg_configurations_match_pinocchio(talos, seed: int) -> None:
    """Random legs within their limits, torso joints and base orientation: every frame's poses as Pinocchio's."""
    cfg, model, q0 = talos
    rng = np.random.default_rng(seed)
    n = 6
    qs = np.tile(q0, (n, 1))
    qs[:, :3] = 0.0  # our base sits at the origin before anchoring
    qs[:, 3:7] = Rotation.from_rotvec(rng.normal(0.0, 0.3, (n, 3))).as_quat()
    for name in [*LEG_JOINTS, "torso_1_joint", "torso_2_joint"]:
        jid = model.getJointId(name)
        i = model.joints[jid].idx_q
        lo, hi = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        qs[:, i] = rng.uniform(lo, hi, n)
    robot = RobotModel.from_config(cfg)
    kin = compute_kinematics(align(_log(cfg, model, qs, seed=seed), robot), robot)
    assert kin.valid.all()
    for k in range(n):
        c, frames = _pin_frames(model, qs[k])
        np.testing.assert_allclose(kin.com_world[k], c, atol=1e-9)
        np.testing.assert_allclose(kin.imu_position_world[k], frames["imu_link"].translation, atol=1e-9)
        for side, frame in FEET.items():
            np.testing.assert_allclose(kin.sole[side].position_world[k], frames[frame].translation, atol=1e-9)
            np.testing.assert_allclose(kin.sole[side].rotation_world[k], frames[frame].rotation, atol=1e-9)
            ft = kin.ft_frame[FT[side][0]]
            ft_pin = frames[f"leg_{side}_6_link"]
            np.testing.assert_allclose(ft.position_world[k], ft_pin.translation, atol=1e-9)
            np.testing.assert_allclose(ft.rotation_world[k], ft_pin.rotation, atol=1e-9)
