"""Physics of the simulated biped: ground truth obeys Newton-Euler, the gait is the paper's, IK is exact.

One short trial (3.5 s: standing, weight shift, four steps) is simulated once for the module.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("mujoco")

import mujoco  # noqa: E402

from grf_audit.robot import suralp  # noqa: E402
from grf_audit.sim import gait, kinematics, lipm, mjcf, physics, walker  # noqa: E402
from grf_audit.sim.signals import SIDES, SimRecording  # noqa: E402

G = 9.81
DT = 1e-3
DURATION_S = 3.5
FOOT = next(b for b in suralp.bodies() if b.name == "l_foot")
STANDING = slice(20, 450)  # rows before the first lift-off at 0.5 s


@pytest.fixture(scope="module")
def rec() -> SimRecording:
    return physics.simulate_walk(DURATION_S, seed=0)


@pytest.fixture(scope="module")
def fk_frames(rec: SimRecording) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """World poses of the frames the checks need, from the recorded base pose and joint angles."""
    fk = kinematics.ForwardKinematics()
    rb = Rotation.from_quat(rec.base_orientation_xyzw).as_matrix()
    names = ["imu", "l_sole", "r_sole", "l_ft_sensor", "r_ft_sensor", "l_foot", "r_foot"]
    return {n: fk.frame(rec.base_position_world, rb, rec.joint_position, n) for n in names}


def _second_difference(x: np.ndarray) -> np.ndarray:
    return (x[2:] - 2.0 * x[1:-1] + x[:-2]) / DT**2


def test_time_base_and_shapes(rec: SimRecording) -> None:
    assert rec.n == int(round(DURATION_S / DT))
    np.testing.assert_array_equal(np.diff(rec.t_ns), 1_000_000)
    assert rec.t_ns[0] == 0
    assert rec.joint_names == tuple(suralp.joint_names())
    for side in SIDES:
        assert rec.point_force_sole[side].shape == (rec.n, 4, 3)
        np.testing.assert_array_equal(rec.point_force_sole[side][..., 2], rec.point_normal_force[side])


def test_standing_total_vertical_force_is_body_weight(rec: SimRecording) -> None:
    fz = rec.wrench_sole["left"][STANDING, 2] + rec.wrench_sole["right"][STANDING, 2]
    weight = suralp.TOTAL_MASS_KG * G
    assert np.abs(fz / weight - 1.0).max() < 0.005
    assert abs(fz.mean() / weight - 1.0) < 1e-3


def test_whole_body_newton(rec: SimRecording, fk_frames: dict) -> None:
    """m * CoM acceleration (finite differences of the recorded CoM) = contact forces + m g, every row."""
    force = np.zeros((rec.n, 3))
    for side in SIDES:
        rot = fk_frames[f"{side[0]}_sole"][1]
        force += np.einsum("nij,nj->ni", rot, rec.wrench_sole[side][:, :3])
    m = suralp.TOTAL_MASS_KG
    resid = m * _second_difference(rec.com_world) - (force[1:-1] + m * np.array([0.0, 0.0, -G]))
    assert np.abs(resid).max() < 0.5  # N, against ~1100 N of weight and ~400 N touchdown transients


def test_ft_sensor_static_reads_ground_force_minus_foot_weight(rec: SimRecording) -> None:
    for side in SIDES:
        ft_z = rec.ft_force_sensor[side][STANDING, 2]
        assert ft_z.min() > 250.0  # foot on leg: positive, about half the weight (shifting to the left)
        np.testing.assert_allclose(ft_z, rec.wrench_sole[side][STANDING, 2] - FOOT.mass_kg * G, atol=0.5)


def test_ft_sensor_obeys_newton_euler_of_the_foot(rec: SimRecording, fk_frames: dict) -> None:
    """Force: F_ft = F_ground + m g - m a (a from the recorded motion), every row, walking included.

    Moment, standing: M_ft = moment of ground wrench and foot weight about the sensor.
    """
    com_link = np.asarray(FOOT.com_link)
    g = np.array([0.0, 0.0, -G * FOOT.mass_kg])
    for side in SIDES:
        p = side[0]
        sole_p, sole_r = fk_frames[f"{p}_sole"]
        ft_p, ft_r = fk_frames[f"{p}_ft_sensor"]
        foot_p, foot_r = fk_frames[f"{p}_foot"]
        com = foot_p + foot_r @ com_link
        f_ground = np.einsum("nij,nj->ni", sole_r, rec.wrench_sole[side][:, :3])
        m_ground = np.einsum("nij,nj->ni", sole_r, rec.wrench_sole[side][:, 3:])
        f_expect = f_ground[1:-1] + g - FOOT.mass_kg * _second_difference(com)
        f_expect_sensor = np.einsum("nji,nj->ni", ft_r[1:-1], f_expect)
        assert np.abs(f_expect_sensor - rec.ft_force_sensor[side][1:-1]).max() < 0.2
        # The check is not vacuous: ignoring the foot's inertia is off by newtons while walking.
        static = np.einsum("nji,nj->ni", ft_r[1:-1], f_ground[1:-1] + g)
        assert np.abs(static - rec.ft_force_sensor[side][1:-1]).max() > 5.0
        m_ft = m_ground + np.cross(sole_p - ft_p, f_ground) + np.cross(com - ft_p, g)
        m_ft_sensor = np.einsum("nji,nj->ni", ft_r, m_ft)
        np.testing.assert_allclose(m_ft_sensor[STANDING], rec.ft_torque_sensor[side][STANDING], atol=0.02)


def test_imu_signals_match_the_trajectory(rec: SimRecording, fk_frames: dict) -> None:
    pos, rot = fk_frames["imu"]
    specific = np.einsum("nji,nj->ni", rot[1:-1], _second_difference(pos) - np.array([0.0, 0.0, -G]))
    assert np.abs(specific - rec.imu_specific_force_imu[1:-1]).max() < 2e-3
    assert np.abs(rec.imu_specific_force_imu[STANDING, 2] - G).max() < 0.05  # a - g: +g up at rest
    np.testing.assert_allclose(Rotation.from_quat(rec.imu_orientation_xyzw).as_matrix(), rot, atol=1e-12)
    # Semi-implicit Euler: R_{k+1} = R_k exp(h w_{k+1}), w in the body (= IMU) frame.
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", rot[:-1], rot[1:])).as_rotvec() / DT
    np.testing.assert_allclose(rel, rec.imu_angular_velocity_imu[1:], atol=1e-9)


def test_friction_cone_holds_at_every_point(rec: SimRecording, fk_frames: dict) -> None:
    mu = suralp.FRICTION_COEFFICIENT
    worst = 0.0
    for side in SIDES:
        rot = fk_frames[f"{side[0]}_sole"][1]
        f_world = np.einsum("nij,npj->npi", rot, rec.point_force_sole[side])
        fn, ft = f_world[..., 2], np.linalg.norm(f_world[..., :2], axis=-1)
        assert (fn >= -1e-9).all()
        assert (ft <= mu * fn + 1e-6).all()
        loaded = fn > 10.0
        worst = max(worst, float((ft[loaded] / fn[loaded]).max()))
    assert worst > 0.05  # there is friction to check


def test_cop_inside_the_contact_polygon(rec: SimRecording) -> None:
    pts = suralp.CONTACT_POINTS_SOLE
    for side in SIDES:
        cop, touch = rec.cop_sole[side], rec.contact[side]
        assert np.isnan(cop[~touch]).all() and not np.isnan(cop[touch]).any()
        tol = 1e-3  # the corner spheres' contact point moves by r sin(tilt) when the foot tilts
        lo, hi = pts[:, :2].min(axis=0) - tol, pts[:, :2].max(axis=0) + tol
        assert ((cop[touch] >= lo) & (cop[touch] <= hi)).all()
        np.testing.assert_array_equal(touch, rec.wrench_sole[side][:, 2] > physics.CONTACT_FORCE_THRESHOLD_N)


def test_point_forces_add_up_to_the_foot_wrench(rec: SimRecording) -> None:
    pts = suralp.CONTACT_POINTS_SOLE
    for side in SIDES:
        fn, w = rec.point_normal_force[side], rec.wrench_sole[side]
        np.testing.assert_allclose(fn.sum(axis=1), w[:, 2], atol=1e-6)
        # Normal forces at the corners carry the tangential moments (eq. 2-4 of the paper).
        tol = 2e-3 * np.abs(w[:, 2]) + 0.05
        assert (np.abs(fn @ pts[:, 1] - w[:, 3]) <= tol).all()
        assert (np.abs(-(fn @ pts[:, 0]) - w[:, 4]) <= tol).all()


def test_robot_does_not_fall(rec: SimRecording) -> None:
    up = Rotation.from_quat(rec.base_orientation_xyzw).apply([0.0, 0.0, 1.0])
    tilt_deg = np.degrees(np.arccos(np.clip(up[:, 2], -1.0, 1.0)))
    assert tilt_deg.max() < 5.0
    z = rec.base_position_world[:, 2]
    assert 0.65 < z.min() and z.max() < 0.80
    assert rec.base_position_world[-1, 0] > 0.3  # and it walked forward


def test_gait_starts_with_left_single_support_after_half_a_second(rec: SimRecording) -> None:
    t = rec.t_ns * 1e-9
    first = int(np.argmax(rec.planned_phase != gait.DOUBLE_SUPPORT))
    assert rec.planned_phase[first] == gait.LEFT_SUPPORT
    assert abs(t[first] - 0.5) < 1.5e-3
    assert (rec.planned_phase[:first] == gait.DOUBLE_SUPPORT).all()
    # Both feet down while standing, the right foot lifts within ~50 ms of the plan, the left one holds.
    assert rec.contact["left"][: first + 500].all()
    assert rec.contact["right"][:first].all()
    lift = int(np.argmax(~rec.contact["right"]))
    assert 0.5 <= t[lift] < 0.56
    assert not rec.contact["right"][int(round(0.8 / DT))]  # mid-swing
    phases = set(np.unique(rec.planned_phase).tolist())
    assert phases == {gait.DOUBLE_SUPPORT, gait.LEFT_SUPPORT, gait.RIGHT_SUPPORT}


def test_ik_inverts_mujoco_forward_kinematics() -> None:
    model = mjcf.build_model()
    data = mujoco.MjData(model)
    ix = mjcf.model_index(model)
    geo = kinematics.leg_geometry()
    fk = kinematics.ForwardKinematics()
    rng = np.random.default_rng(7)
    lo = np.array([-0.6, -0.4, -1.2, 0.2, -0.8, -0.5])
    hi = np.array([0.6, 0.4, 0.6, 2.0, 0.8, 0.5])
    for _ in range(25):
        q = rng.uniform(np.tile(lo, 2), np.tile(hi, 2))
        base = rng.normal(size=3)
        quat = Rotation.from_rotvec(rng.normal(scale=0.5, size=3)).as_quat(scalar_first=True)
        data.qpos[:3], data.qpos[3:7] = base, quat
        data.qpos[ix.qpos_joints] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        trunk_r = data.xmat[ix.trunk_body].reshape(1, 3, 3)
        for si, side in enumerate(SIDES):
            sole = ix.sole_site[side]
            foot_r = data.site_xmat[sole].reshape(1, 3, 3)
            ankle = data.site_xpos[sole] + foot_r[0] @ np.array([0.0, 0.0, suralp.SOLE_ANKLE_M])
            q_ik = kinematics.leg_ik(
                data.xpos[ix.trunk_body][None], trunk_r, ankle[None], foot_r,
                geo.hip_offset_trunk[side], geo.upper_leg_m, geo.lower_leg_m,
            )  # fmt: skip
            np.testing.assert_allclose(q_ik[0], q[6 * si : 6 * si + 6], atol=1e-9)
            pos, rot = fk.frame(base[None], trunk_r, q[None], f"{side[0]}_sole")
            np.testing.assert_allclose(pos[0], data.site_xpos[sole], atol=1e-12)
            np.testing.assert_allclose(rot[0], foot_r[0], atol=1e-12)
        com = fk.com(base[None], trunk_r, q[None])[0]
        np.testing.assert_allclose(com, data.subtree_com[ix.trunk_body], atol=1e-12)


def test_mjcf_matches_the_body_list() -> None:
    model = mjcf.build_model()
    assert mujoco.mj_getTotalmass(model) == pytest.approx(suralp.TOTAL_MASS_KG, rel=1e-12)
    for b in suralp.bodies():
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b.name)
        assert model.body_mass[bid] == pytest.approx(b.mass_kg)
        np.testing.assert_allclose(model.body_ipos[bid], b.com_link, atol=1e-12)
        if b.joint is not None:
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, b.joint)
            np.testing.assert_allclose(model.jnt_range[jid], b.joint_range)  # radians, not degrees
    for side in SIDES:
        for name, p in zip(suralp.CONTACT_POINT_NAMES, suralp.CONTACT_POINTS_SOLE, strict=True):
            gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, mjcf.contact_geom_name(side, name))
            bottom = model.geom_pos[gid] - np.array([0.0, 0.0, model.geom_size[gid, 0]])
            np.testing.assert_allclose(bottom, p + np.array([0.0, 0.0, -suralp.SOLE_ANKLE_M]), atol=1e-12)
    heavier = mjcf.build_model(mjcf.ModelErrors(mass_scale={"trunk": 1.01}))
    trunk = next(b for b in suralp.bodies() if b.name == "trunk")
    assert mujoco.mj_getTotalmass(heavier) == pytest.approx(suralp.TOTAL_MASS_KG + 0.01 * trunk.mass_kg)


def test_pendulum_solution_is_exact_and_starts_at_rest() -> None:
    omega = np.sqrt(G / 0.73)
    zmp = np.zeros((4000, 2))
    zmp[1000:2500, 0] = 0.1
    zmp[1800:, 1] = -0.05
    x = lipm.lipm_com(zmp, omega, DT)
    a, c = lipm.stable_root(omega, DT)
    resid = x[1:-1] - c * (x[2:] - 2.0 * x[1:-1] + x[:-2]) - zmp[1:-1]
    assert np.abs(resid).max() < 1e-9
    assert x[:, 0].max() < 0.1 and x[1500, 0] > 0.09  # follows the ZMP without overshooting it
    w = walker.Walker(gait.plan_gait(6.0, np.random.default_rng(0)))
    ref = w.next_window()
    np.testing.assert_allclose(ref.com[0, :2], ref.zmp[0], atol=1e-9)
    assert np.abs(ref.com[1, :2] - ref.com[0, :2]).max() < 1e-8  # at rest: standing still at t = 0
    assert np.abs(ref.com[400, 1] - ref.com[0, 1]) > 0.01  # ... then shifting onto the left foot


def test_default_plan_is_the_papers_trial() -> None:
    plan = gait.plan_gait(10.6, np.random.default_rng(0))
    swings = np.flatnonzero(plan.kind != gait.DOUBLE_SUPPORT)
    assert plan.kind[swings[0]] == gait.LEFT_SUPPORT and plan.t_start[swings[0]] == pytest.approx(0.5)
    assert list(plan.kind[swings]) == [gait.LEFT_SUPPORT, gait.RIGHT_SUPPORT] * (swings.size // 2)
    stop = plan.t_start[swings[-1] + 1] + plan.duration[swings[-1] + 1]  # end of the last double support
    assert 9.7 < stop < 10.3
    end = plan.sample(np.array([10.5]))
    np.testing.assert_allclose(end.foot_pose[0, 0, :2] - end.foot_pose[0, 1, :2], [0.0, 0.18], atol=1e-9)


def test_long_plan_walks_bouts_with_turns_and_pauses() -> None:
    plan = gait.plan_gait(300.0, np.random.default_rng(3))
    np.testing.assert_allclose(plan.t_start[1:], plan.t_start[:-1] + plan.duration[:-1], atol=1e-9)
    assert plan.end_s > 300.0
    yaw = plan.foot_to[:, 0, 2]
    assert yaw.max() > 2.0 * np.pi  # went round the oval at least once
    pauses = (plan.kind == gait.DOUBLE_SUPPORT) & (plan.duration >= 1.0) & (plan.t_start > 1.0)
    assert pauses.sum() >= 3
    # Seeds vary the steps a little, not the gait.
    other = gait.plan_gait(300.0, np.random.default_rng(4))
    ss = plan.duration[plan.kind != gait.DOUBLE_SUPPORT]
    assert 0.55 < ss.min() and ss.max() < 0.65
    assert not np.allclose(ss[:10], other.duration[other.kind != gait.DOUBLE_SUPPORT][:10])


def test_non_positive_duration_is_an_input_error() -> None:
    from grf_audit.errors import InputError

    with pytest.raises(InputError, match="positive"):
        physics.simulate_walk(0.0)
    with pytest.raises(InputError, match="positive"):
        gait.plan_gait(-1.0, np.random.default_rng(0))


def test_a_fall_is_an_error_not_a_trial(rec: SimRecording) -> None:
    from dataclasses import replace

    from grf_audit.errors import SimulationError

    z0 = float(rec.com_world[0, 2])
    physics._check_upright(rec, 0, z0, DT)  # walking: the CoM stays within a centimetre of standing
    fallen = rec.com_world.copy()
    fallen[2500:, 2] = z0 - 0.3
    with pytest.raises(SimulationError, match=r"stopped walking at 2\.50 s"):
        physics._check_upright(replace(rec, com_world=fallen), 0, z0, DT)
    diverged = rec.com_world.copy()
    diverged[1200, 2] = np.nan
    with pytest.raises(SimulationError, match=r"at 3\.20 s"):  # a later chunk: its first step counts
        physics._check_upright(replace(rec, com_world=diverged), 2000, z0, DT)


def test_a_gait_the_walker_cannot_hold_writes_no_trial(tmp_path) -> None:
    # A fast gait over this 12 s plan (its turn) makes the simulated robot fall at about 9 s.
    from grf_audit.errors import SimulationError
    from grf_audit.sim.simulate import simulate_trial

    out = tmp_path / "fast.mcap"
    with pytest.raises(SimulationError, match="stopped walking"):
        simulate_trial(
            out, duration_s=12.0, seed=8000, gait={"single_support_s": 0.45, "double_support_s": 0.15}
        )
    assert list(tmp_path.iterdir()) == []
