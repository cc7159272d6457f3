"""Batched tree kinematics against Pinocchio's per-frame algorithms, and its chunk invariance.

Robots: the simulated SURALP, TALOS (example-robot-data), iCub (its real URDF under ../shared, wrists fixed as
the shipped configuration has them) and a synthetic tree with every supported joint type (aligned and
unaligned revolute and prismatic joints, random placements and inertias, branches). Random configurations,
joint velocities, base orientations and base angular velocities; Pinocchio's
``computeCentroidalMomentum`` + ``updateFramePlacements`` + ``getFrameVelocity(LOCAL_WORLD_ALIGNED)`` with the
base at the origin and a zero base linear velocity are the reference.
"""

from __future__ import annotations

import importlib.metadata
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import REPO, shared_path
from scipy.spatial.transform import Rotation

from grf_audit.estimate.align import AlignedTrial
from grf_audit.estimate.kinematics import GRAVITY_WORLD, compute_kinematics
from grf_audit.robot import suralp
from grf_audit.robot.config import load_config_file, parse_config
from grf_audit.robot.model import RobotModel
from grf_audit.robot.tree_kinematics import TreeKinematics, _sincos

TOL = 1e-10
N_FRAMES = 300


def _talos_model() -> pin.Model:
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        pytest.skip("example-robot-data is not installed")
    urdf = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots/talos_data/robots")))
    urdf = urdf / "talos_reduced.urdf"
    if not urdf.is_file():
        pytest.skip(f"example-robot-data has no {urdf}")
    return pin.buildModelFromUrdf(str(urdf), pin.JointModelFreeFlyer())


def _icub_model() -> pin.Model:
    urdf = shared_path("real_logs", "icub", "iCubGenova04.urdf")
    return RobotModel.from_config(
        load_config_file(REPO / "sample_logs" / "robots" / "icub.json", urdf=urdf)
    ).model


def _synthetic_model(seed: int = 3) -> pin.Model:
    """Every supported joint type, hung at random from earlier joints; random placements and inertias."""
    rng = np.random.default_rng(seed)
    pin.seed(seed)
    model = pin.Model()
    ids = [model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")]
    model.appendBodyToJoint(ids[0], pin.Inertia.Random(), pin.SE3.Identity())
    kinds = ["RX", "RY", "RZ", "PX", "PY", "PZ", "RU", "PU", "RU-", "RX"]
    for i, kind in enumerate(kinds * 2):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        joint = {
            "RX": pin.JointModelRX,
            "RY": pin.JointModelRY,
            "RZ": pin.JointModelRZ,
            "PX": pin.JointModelPX,
            "PY": pin.JointModelPY,
            "PZ": pin.JointModelPZ,
        }.get(kind)
        if kind == "RU":
            jm = pin.JointModelRevoluteUnaligned(axis)
        elif kind == "RU-":  # a coordinate axis given as unaligned, negative
            jm = pin.JointModelRevoluteUnaligned(np.array([0.0, -1.0, 0.0]))
        elif kind == "PU":
            jm = pin.JointModelPrismaticUnaligned(axis)
        else:
            assert joint is not None
            jm = joint()
        # Some placements pure translations (the aligned fast path), the others random rotations.
        place = pin.SE3.Random() if i % 3 else pin.SE3(np.eye(3), rng.normal(size=3))
        jid = model.addJoint(ids[int(rng.integers(len(ids)))], jm, place, f"j{i}_{kind}")
        model.appendBodyToJoint(jid, pin.Inertia.Random(), pin.SE3.Random())
        model.addFrame(pin.Frame(f"f{i}", jid, 0, pin.SE3.Random(), pin.FrameType.OP_FRAME))
        ids.append(jid)
    return model


MODELS = {
    "suralp": lambda: pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer()),
    "talos": _talos_model,
    "icub": _icub_model,
    "synthetic": _synthetic_model,
}


@pytest.fixture(scope="module", params=sorted(MODELS))
def model(request) -> pin.Model:
    return MODELS[request.param]()


def _frames(model: pin.Model) -> dict[str, int]:
    """Every frame below the root (joints, bodies, fixed frames), by name and id."""
    return {f"{i}:{f.name}": i for i, f in enumerate(model.frames) if f.parentJoint >= 1}


def _motion(model: pin.Model, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    nj = model.njoints - 2
    q = rng.uniform(-np.pi, np.pi, (n, nj))
    q[:5] *= 4.0  # a few angles beyond one turn: the sine's range reduction
    dq = rng.uniform(-5.0, 5.0, (n, nj))
    r = Rotation.random(n, random_state=seed).as_matrix()
    w = rng.uniform(-3.0, 3.0, (n, 3))
    return q, dq, w, r


def _pinocchio(model: pin.Model, frames: dict[str, int], q, dq, w, r):
    """The per-frame reference: what grf_audit's kinematics loop did before."""
    data = model.createData()
    n = q.shape[0]
    ref = {
        "com": np.empty((n, 3)),
        "h": np.empty((n, 3)),
        "pos": {k: np.empty((n, 3)) for k in frames},
        "rot": {k: np.empty((n, 3, 3)) for k in frames},
        "w": {k: np.empty((n, 3)) for k in frames},
    }
    qq = pin.neutral(model)
    v = np.zeros(model.nv)
    for k in range(n):
        qq[3:7] = Rotation.from_matrix(r[k]).as_quat()
        qq[7:] = q[k]
        v[3:6] = w[k]
        v[6:] = dq[k]
        pin.computeCentroidalMomentum(model, data, qq, v)
        pin.updateFramePlacements(model, data)
        ref["com"][k] = data.com[0]
        ref["h"][k] = data.hg.angular
        for name, fid in frames.items():
            ref["pos"][name][k] = data.oMf[fid].translation
            ref["rot"][name][k] = data.oMf[fid].rotation
            ref["w"][name][k] = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).angular
    return ref


def test_matches_pinocchio(model) -> None:
    frames = _frames(model)
    q, dq, w, r = _motion(model, N_FRAMES)
    tree = TreeKinematics(model, frames)
    got = tree.compute(q, dq, w, r)
    ref = _pinocchio(model, frames, q, dq, w, r)
    assert got.com is not None and got.angular_momentum is not None
    assert tree.total_mass == pytest.approx(pin.computeTotalMass(model), rel=1e-14)
    np.testing.assert_allclose(got.com, ref["com"], rtol=0, atol=TOL)
    np.testing.assert_allclose(got.angular_momentum, ref["h"], rtol=0, atol=TOL)
    assert np.abs(ref["h"]).max() > 1.0  # the momentum is exercised, not ~0
    for name in frames:
        np.testing.assert_allclose(got.position[name], ref["pos"][name], rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(got.rotation[name], ref["rot"][name], rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(got.angular_velocity[name], ref["w"][name], rtol=0, atol=TOL, err_msg=name)


def test_base_axes_and_frames_only(model) -> None:
    """No base rotation / angular velocity: the base at identity and at rest; ``momentum=False`` gives the
    same frames without the CoM and momentum."""
    frames = dict(list(_frames(model).items())[::5])
    q, dq, _, _ = _motion(model, 50, seed=1)
    n = q.shape[0]
    ref = _pinocchio(model, frames, q, dq, np.zeros((n, 3)), np.repeat(np.eye(3)[None], n, axis=0))
    tree = TreeKinematics(model, frames)
    full = tree.compute(q, dq)
    light = tree.compute(q, dq, momentum=False)
    assert light.com is None and light.angular_momentum is None
    assert full.com is not None and full.angular_momentum is not None
    np.testing.assert_allclose(full.com, ref["com"], rtol=0, atol=TOL)
    np.testing.assert_allclose(full.angular_momentum, ref["h"], rtol=0, atol=TOL)
    for name in frames:
        for res in (full, light):
            np.testing.assert_allclose(res.position[name], ref["pos"][name], rtol=0, atol=TOL)
            np.testing.assert_allclose(res.rotation[name], ref["rot"][name], rtol=0, atol=TOL)
            np.testing.assert_allclose(res.angular_velocity[name], ref["w"][name], rtol=0, atol=TOL)


def test_frame_offset_is_composed() -> None:
    model = pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())
    fid = model.getFrameId("l_foot")
    offset = pin.SE3(Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix(), np.array([0.01, -0.02, 0.05]))
    q, dq, w, r = _motion(model, 20, seed=2)
    got = TreeKinematics(model, {"p": (fid, offset)}).compute(q, dq, w, r)
    ref = _pinocchio(model, {"p": fid}, q, dq, w, r)
    rot = np.einsum("nij,jk->nik", ref["rot"]["p"], offset.rotation)
    pos = ref["pos"]["p"] + np.einsum("nij,j->ni", ref["rot"]["p"], offset.translation)
    np.testing.assert_allclose(got.rotation["p"], rot, rtol=0, atol=TOL)
    np.testing.assert_allclose(got.position["p"], pos, rtol=0, atol=TOL)
    np.testing.assert_allclose(got.angular_velocity["p"], ref["w"]["p"], rtol=0, atol=TOL)


def _flatten(res) -> dict[str, np.ndarray]:
    out = {"com": res.com, "h": res.angular_momentum}
    for name in res.position:
        out[f"pos {name}"] = res.position[name]
        out[f"rot {name}"] = res.rotation[name]
        out[f"w {name}"] = res.angular_velocity[name]
    return out


@pytest.mark.parametrize("robot", ["suralp", "synthetic"])
def test_chunks_and_layouts_change_no_result(robot: str) -> None:
    """Frames [i:j] computed alone, in other chunk sizes or from differently laid out arrays are the same
    rows of one computation over all frames, to rounding."""
    model = MODELS[robot]()
    frames = dict(list(_frames(model).items())[::3])
    n = 1200
    q, dq, w, r = _motion(model, n, seed=4)
    tree = TreeKinematics(model, frames)
    whole = _flatten(tree.compute(q, dq, w, r))
    cases = [(0, n, 4096), (0, n, 7), (0, n, 500), (5, 45, 1), (13, n - 100, 64), (2, n - 1, 999)]
    cases += [(i, j, 4096) for i, j in [(0, 1), (1, 2), (3, 10), (17, 1017), (999, n), (1111, 1112)]]
    for i, j, chunk in cases:
        part = _flatten(tree.compute(q[i:j], dq[i:j], w[i:j], r[i:j], chunk=chunk))
        for key, value in part.items():
            np.testing.assert_allclose(
                value, whole[key][i:j], rtol=1e-12, atol=1e-12, err_msg=f"{key} {i} {j}"
            )
    # Fortran order and strided views instead of C-contiguous rows.
    wide_q = np.zeros((n, 2 * q.shape[1]))
    wide_q[:, ::2] = q
    other = _flatten(
        tree.compute(wide_q[:, ::2], np.asfortranarray(dq), np.asfortranarray(w), np.asfortranarray(r))
    )
    for key, value in other.items():
        np.testing.assert_allclose(value, whole[key], rtol=1e-12, atol=1e-12, err_msg=key)


def test_sincos_accuracy_and_non_finite() -> None:
    x = np.concatenate(
        [
            np.random.default_rng(5).uniform(-50.0, 50.0, 20000),
            np.linspace(-1e-6, 1e-6, 101),
            [0.0, -0.0, np.pi, -np.pi / 2, 1e4, np.nan, np.inf, -np.inf],
        ]
    )
    s, c = _sincos(x, np.empty_like(x), np.empty_like(x))
    finite = np.isfinite(x)
    np.testing.assert_allclose(s[finite], np.sin(x[finite]), rtol=0, atol=2e-15)
    np.testing.assert_allclose(c[finite], np.cos(x[finite]), rtol=0, atol=2e-15)
    small = np.abs(x) < 1e-3
    np.testing.assert_allclose(s[small], np.sin(x[small]), rtol=1e-15, atol=0)
    assert np.all(np.isnan(s[~finite])) and np.all(np.isnan(c[~finite]))


def test_nan_inputs_stay_in_their_rows() -> None:
    model = pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())
    frames = {"sole": model.getFrameId("l_sole")}
    q, dq, w, r = _motion(model, 40, seed=6)
    q[7, 3] = np.nan
    w[20, 1] = np.nan
    res = TreeKinematics(model, frames).compute(q, dq, w, r)
    assert res.com is not None and res.angular_momentum is not None
    assert np.isnan(res.com[7]).all() and np.isnan(res.position["sole"][7]).all()
    assert np.isnan(res.angular_momentum[20]).any() and np.isfinite(res.com[20]).all()
    others = np.setdiff1d(np.arange(40), [7, 20])
    assert np.isfinite(res.angular_momentum[others]).all() and np.isfinite(res.position["sole"][others]).all()


def test_unsupported_models_are_refused() -> None:
    spherical = pin.Model()
    root = spherical.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root")
    spherical.addJoint(root, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    with pytest.raises(ValueError, match="only 1-DOF revolute or prismatic"):
        TreeKinematics(spherical, {})
    fixed_base = pin.Model()
    fixed_base.addJoint(0, pin.JointModelRX(), pin.SE3.Identity(), "hinge")
    with pytest.raises(ValueError, match="free flyer"):
        TreeKinematics(fixed_base, {})
    model = pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())
    with pytest.raises(ValueError, match=r"\(n, 12\)"):
        TreeKinematics(model, {}).compute(np.zeros((5, 11)), np.zeros((5, 11)))


def test_imu_on_a_moving_link_recovers_the_base() -> None:
    """An IMU on the left thigh: compute_kinematics removes the hip joints' share of its orientation and
    rate (``_base_from_moving_imu``) and recovers the base's, then the momentum and soles as Pinocchio."""
    doc = suralp.config_document()
    doc["imu"] = dict(doc["imu"], link="l_thigh", xyz=[0.02, 0.05, -0.1], rpy=[0.4, -0.2, 1.0])
    cfg = parse_config(doc, suralp.urdf(), "moving-imu test config")
    model = pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())
    data = model.createData()
    n = 200
    t = np.arange(n) * 1e-3
    q, dq, _, _ = _motion(model, n, seed=8)
    base_rot = Rotation.from_rotvec(np.outer(t, [0.3, -0.5, 0.8]) + [0.1, 0.2, -0.3]).as_matrix()
    w_base = np.einsum("nji,j->ni", base_rot, [0.3, -0.5, 0.8])  # constant world rate, in base axes
    r_mount = Rotation.from_euler("xyz", [0.4, -0.2, 1.0]).as_matrix()
    fid = model.getFrameId("l_thigh")
    quat = np.empty((n, 4))
    gyro = np.empty((n, 3))
    qq = pin.neutral(model)
    v = np.zeros(model.nv)
    for k in range(n):
        qq[3:7] = Rotation.from_matrix(base_rot[k]).as_quat()
        qq[7:] = q[k]
        v[3:6] = w_base[k]
        v[6:] = dq[k]
        pin.forwardKinematics(model, data, qq, v)
        pin.updateFramePlacements(model, data)
        r_imu = data.oMf[fid].rotation @ r_mount
        quat[k] = Rotation.from_matrix(r_imu).as_quat()
        gyro[k] = r_imu.T @ pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).angular
    gyro[50] = np.nan  # an IMU dropout: that frame has no kinematics
    aligned = AlignedTrial(
        t_ns=np.round(t * 1e9).astype(np.int64),
        joint_names=tuple(suralp.joint_names()),
        q_joints=q,
        dq_joints=dq,
        joint_velocity_source="log",
        imu_angular_velocity_imu=gyro,
        imu_specific_force_imu=np.einsum("nji,j->ni", base_rot, -GRAVITY_WORLD),
        imu_orientation_xyzw=quat,
        ft={},
        pressure={},
        pressure_point_names={},
    )
    kin = compute_kinematics(aligned, RobotModel.from_config(cfg))
    ok = np.arange(n) != 50
    assert not kin.valid[50] and kin.valid[ok].all()
    assert np.isnan(kin.com_world[50]).all() and np.isnan(kin.sole["left"].rotation_world[50]).all()
    np.testing.assert_allclose(kin.base_rotation_world[ok], base_rot[ok], rtol=0, atol=TOL)
    ref = _pinocchio(model, {"l_sole": model.getFrameId("l_sole")}, q[ok], dq[ok], w_base[ok], base_rot[ok])
    np.testing.assert_allclose(kin.angular_momentum_world[ok], ref["h"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(kin.com_world[ok], ref["com"], rtol=0, atol=TOL)
    np.testing.assert_allclose(kin.sole["left"].position_world[ok], ref["pos"]["l_sole"], rtol=0, atol=TOL)
    assert kin.loop_frames_per_s > 0


def test_selected_angular_velocities_and_threads() -> None:
    """Only the frames asked for get an angular velocity; one instance serves concurrent callers."""
    model = pin.buildModelFromXML(suralp.urdf(), pin.JointModelFreeFlyer())
    frames = {"l": model.getFrameId("l_sole"), "r": model.getFrameId("r_sole")}
    tree = TreeKinematics(model, frames, angular_velocity=["r"])
    q, dq, w, r = _motion(model, 3000, seed=9)
    alone = tree.compute(q, dq, w, r, chunk=512)
    assert set(alone.angular_velocity) == {"r"}
    every = TreeKinematics(model, frames).compute(q, dq, w, r)
    assert np.array_equal(alone.angular_velocity["r"], every.angular_velocity["r"])
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda _: tree.compute(q, dq, w, r, chunk=512), range(8)))
    for res in results:
        assert np.array_equal(res.angular_momentum, alone.angular_momentum)
        assert np.array_equal(res.rotation["l"], alone.rotation["l"])
    with pytest.raises(ValueError, match="not frames"):
        TreeKinematics(model, frames, angular_velocity=["x"])
