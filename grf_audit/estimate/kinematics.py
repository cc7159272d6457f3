"""Stage 3: whole-body kinematics of every frame from the joint encoders and the IMU (Pinocchio).

World frame: gravity-aligned, z up, yaw as the IMU's orientation estimate has it (or as integrated from the
gyro when the log has no orientation). The base's *orientation* comes from the IMU and its mount; its
*position* is unobservable from IMU and encoders alone. ``compute_kinematics`` puts the base at the origin
(every quantity the QPs need is relative: sole positions about the CoM, accelerations), and
``anchor_to_feet`` adds the base position by leg odometry (a foot in contact does not move; the mean of the
feet in double support), anchored so that at the first frame the midpoint between the soles is the world
origin, which is how the simulator starts.

Absolute accelerations come from the accelerometer plus the second derivative of a relative vector: for any
point P, ``a_P = a_imu + d²/dt² (p_P - p_imu)``, where ``p_P - p_imu`` does not depend on the unknown base
position. This gives the CoM acceleration of the paper's Note 1 (its eq. (1) takes the IMU's acceleration for
the CoM's: NOTES.md erratum 7) and the acceleration of each foot below its F/T sensor.
"""

from __future__ import annotations

import functools
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pinocchio as pin
from scipy.ndimage import convolve1d
from scipy.spatial.transform import Rotation

from grf_audit.errors import ConfigError
from grf_audit.estimate.align import AlignedTrial
from grf_audit.numerics import savgol_coeffs, savgol_filter
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.tree_kinematics import TreeKinematics, matmul_stacked, matvec_stacked
from grf_audit.types import F64, I64

GRAVITY_M_S2 = 9.81  # MuJoCo's default and the simulator's
GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
DEFAULT_DERIVATIVE_WINDOW_S = 0.031  # Savitzky-Golay window of the numerical derivatives (cubic fit):
# measured on the simulator with its sensor noise, 11 ms lets encoder and gyro noise through H_dot and the CoM
# acceleration (7 N m RMS stance moment error), 31 ms brings it to 2.3 N m and costs ~0.5 N m without noise.
DEFAULT_TILT_TIME_CONSTANT_S = 1.0  # complementary filter: how slowly the accelerometer corrects the gyro


@dataclass(frozen=True)
class FramePoses:
    """A URDF frame's pose at every frame of the trial."""

    name: str
    position_world: F64  # (n, 3) m
    rotation_world: F64  # (n, 3, 3) frame axes in the world (columns)


@dataclass(frozen=True)
class BodyBelowSensor:
    """The rigid body distal to an F/T sensor (the foot it weighs), for the sensor's compensation."""

    sensor: str
    links: tuple[str, ...]  # URDF links of the body
    mass_kg: float
    com_sensor: F64  # (3,) its centre of mass in the sensor frame, m
    inertia_com_sensor: F64  # (3, 3) rotational inertia about its CoM, sensor axes, kg m²
    com_position_world: F64  # (n, 3)
    com_acceleration_world: F64  # (n, 3) absolute, m/s²
    angular_momentum_rate_world: F64  # (n, 3) about its CoM, N m


@dataclass(frozen=True)
class KinematicsResult:
    t_ns: I64
    total_mass_kg: float
    base_position_world: F64  # (n, 3) zeros until anchor_to_feet
    base_rotation_world: F64  # (n, 3, 3)
    com_world: F64  # (n, 3) whole-body CoM
    com_velocity_world: F64 | None  # (n, 3) after anchor_to_feet (derivative of the odometry), else None
    com_acceleration_world: F64  # (n, 3) absolute: IMU acceleration + relative motion (paper's Note 1)
    angular_momentum_world: F64  # (n, 3) centroidal angular momentum about the CoM, N m s
    angular_momentum_rate_world: F64  # (n, 3) its time derivative, the H_dot of eq. (1)
    imu_position_world: F64  # (n, 3)
    imu_rotation_world: F64  # (n, 3, 3)
    specific_force_world: F64  # (n, 3) accelerometer rotated to the world: c_dd - g of eq. (4) as printed
    sole: dict[str, FramePoses]  # foot name -> sole frame
    ft_frame: dict[str, FramePoses]  # F/T sensor name -> its frame
    below_ft: dict[str, BodyBelowSensor]  # F/T sensor name -> the foot body it carries
    valid: np.ndarray  # (n,) bool: IMU and orientation available (else every output row is NaN)
    anchored: bool
    orientation_source: str  # "log" | "complementary_filter"
    loop_frames_per_s: float  # speed of the batched tree kinematics, frames/s (diagnostic)
    # The sampling clock derivatives are taken against (s from the trial's first frame) and its nominal step.
    sample_time_s: F64 | None = None
    sample_period_s: float | None = None
    # State of the recursive filters at the frame a streaming audit's next window starts them from
    # (``Window``); None outside a streaming audit.
    orientation_state: OrientationState | None = None
    odometry_state: OdometryState | None = None

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


@dataclass(frozen=True)
class Window:
    """Where a streaming audit's window starts each recursive filter and where it reads their state for the
    next window (frame indices in this window). A filter started at frame ``start`` with ``state`` computes
    every frame from there exactly as one run over the whole trial does, provided its inputs are exact there:
    each stage starts a margin after the one it depends on (``grf_audit.stream``). Frames before a filter's
    start are NaN (not contact) in its outputs. ``capture`` None: nothing to hand on (the last window)."""

    start: int = 0
    state: Any = None
    capture: int | None = None


@dataclass(frozen=True)
class OrientationState:
    """The complementary filter before a frame: orientation (world <- IMU) and the last sample it used."""

    r_world_imu: F64
    t_prev_s: float
    gyro_prev: F64


@dataclass(frozen=True)
class OdometryState:
    """Leg odometry before a frame: the base's position (before anchoring), its last step, and the anchor
    (the offset that puts the first frame's sole midpoint at the origin), once known."""

    base_raw: F64
    last_step: F64
    anchor: F64 | None


def build_model(config: RobotConfig) -> pin.Model:
    """A new Pinocchio model of the configuration's URDF (free-flyer root); ConfigError if it cannot load."""
    return _load_model(config.urdf_xml, config.source)


def _load_model(urdf_xml: str, source: str) -> pin.Model:
    try:
        return pin.buildModelFromXML(urdf_xml, pin.JointModelFreeFlyer())
    except (RuntimeError, ValueError) as err:
        raise ConfigError(source, f"Pinocchio cannot load the URDF: {err}") from err


@functools.lru_cache(maxsize=8)
def _shared_model(urdf_xml: str, source: str) -> pin.Model:
    """The model of a URDF, built once per URDF (content and where it came from) and shared by every window
    of a streaming audit: only read, never modified (a failed load is not cached: it raises every time)."""
    return _load_model(urdf_xml, source)


@dataclass(frozen=True)
class _RobotModel:
    """What ``compute_kinematics`` reads from the URDF and the configuration, the same for every window."""

    model: pin.Model
    imu_fid: int
    sole_fid: dict[str, int]
    ft_fid: dict[str, int]
    bodies: dict[str, tuple[str, tuple[str, ...], float, F64, F64]]  # _body_below per F/T sensor
    total_mass_kg: float
    r_link_imu: F64  # the IMU sensor frame in its link
    p_link_imu: F64


_ROBOT_MODELS: dict[tuple[Any, ...], _RobotModel] = {}
_ROBOT_MODELS_MAX = 8
_ROBOT_MODELS_LOCK = threading.Lock()


def _robot_model(config: RobotConfig, model: pin.Model) -> _RobotModel:
    """``_RobotModel`` of a configuration (``model``: its ``_shared_model``), built once per URDF (content
    and source) and the configuration fields it reads, and shared by every window of a streaming audit (only
    read, never modified). What fails to build is not cached: it raises every time."""
    key = (
        config.urdf_xml,
        config.source,
        config.base_link,
        config.imu.link,
        tuple(config.imu.rpy_link),
        tuple(config.imu.xyz_link),
        tuple((f, fc.sole_frame) for f, fc in config.feet.items()),
        tuple((s.name, s.frame) for s in config.ft_sensors),
    )
    found = _ROBOT_MODELS.get(key)
    if found is not None:
        return found
    src = config.source
    frame_id(model, config.base_link, "base_link", src)
    imu_fid = frame_id(model, config.imu.link, "imu.link", src)
    sole_fid = {
        f: frame_id(model, fc.sole_frame, f"foot {f!r} sole_frame", src) for f, fc in config.feet.items()
    }
    ft_fid = {s.name: frame_id(model, s.frame, f"ft_sensor {s.name!r} frame", src) for s in config.ft_sensors}
    bodies = {s.name: _body_below(model, config, s.frame, s.name) for s in config.ft_sensors}
    # The IMU sensor frame in its link (URDF rpy = extrinsic x-y-z).
    r_link_imu = Rotation.from_euler("xyz", config.imu.rpy_link).as_matrix()
    p_link_imu = np.asarray(config.imu.xyz_link, dtype=np.float64)
    total_mass = float(pin.computeTotalMass(model))
    built = _RobotModel(model, imu_fid, sole_fid, ft_fid, bodies, total_mass, r_link_imu, p_link_imu)
    with _ROBOT_MODELS_LOCK:
        while len(_ROBOT_MODELS) >= _ROBOT_MODELS_MAX:
            _ROBOT_MODELS.pop(next(iter(_ROBOT_MODELS)))  # the oldest
        _ROBOT_MODELS[key] = built
    return built


def frame_id(model: pin.Model, name: str, what: str, source: str) -> int:
    """Id of a URDF frame, or ConfigError naming the valid ones (cf. pink's FrameNotFound)."""
    if not model.existFrame(name):
        valid = sorted(
            {f.name for f in model.frames if f.type in (pin.FrameType.BODY, pin.FrameType.FIXED_JOINT)}
        )
        raise ConfigError(source, f"{what} names frame {name!r}, not in the URDF; frames are {valid}")
    fid = model.getFrameId(name)
    # Prefer the BODY frame of a link over a same-named joint frame.
    for i, f in enumerate(model.frames):
        if f.name == name and f.type == pin.FrameType.BODY:
            return i
    return int(fid)


def compute_kinematics(
    aligned: AlignedTrial,
    config: RobotConfig,
    *,
    derivative_window_s: float = DEFAULT_DERIVATIVE_WINDOW_S,
    tilt_time_constant_s: float = DEFAULT_TILT_TIME_CONSTANT_S,
    orientation_window: Window | None = None,
) -> KinematicsResult:
    """Forward kinematics, CoM and centroidal momentum of every frame, with the base at the world origin.

    ``orientation_window``: where the complementary filter (a log without orientation) starts and hands on
    its state, in a streaming audit."""
    model = _shared_model(config.urdf_xml, config.source)
    src = config.source
    urdf_joint_names = [model.names[j] for j in range(2, model.njoints)]
    if set(urdf_joint_names) != set(aligned.joint_names):
        raise ConfigError(
            src, f"aligned joints {list(aligned.joint_names)} differ from the model's {urdf_joint_names}"
        )
    if any(model.joints[j].nq != 1 for j in range(2, model.njoints)):
        raise ConfigError(
            src, "only 1-DOF (revolute or prismatic) joints are supported below the floating base"
        )
    robot = _robot_model(config, model)
    cols = [aligned.joint_names.index(n) for n in urdf_joint_names]  # aligned columns in model joint order
    in_order = cols == list(range(len(cols)))
    qj = aligned.q_joints if in_order else aligned.q_joints[:, cols]
    dqj = aligned.dq_joints if in_order else aligned.dq_joints[:, cols]
    n = aligned.n
    # Derivatives and the gyro integration run on the sampling clock, not on the stamps' jitter (iCub's
    # stamps jump 0.2-27 ms around a steady 10.1 ms: differentiating its encoders against them errs by 6.5x
    # the joint speeds, against the regularised clock by 0.33x).
    t, dt = aligned.sampling_clock()

    imu_fid, sole_fid, ft_fid, bodies = robot.imu_fid, robot.sole_fid, robot.ft_fid, robot.bodies
    r_link_imu, p_link_imu = robot.r_link_imu, robot.p_link_imu

    gyro = aligned.imu_angular_velocity_imu
    acc = aligned.imu_specific_force_imu
    if config.imu.use_orientation and aligned.imu_orientation_xyzw is not None:
        quat = aligned.imu_orientation_xyzw
        valid = finite_rows(quat) & finite_rows(gyro) & finite_rows(acc)
        if valid.all():
            r_world_imu = Rotation.from_quat(quat).as_matrix()
        else:
            r_world_imu = np.full((n, 3, 3), np.nan)
            if valid.any():
                r_world_imu[valid] = Rotation.from_quat(quat[valid]).as_matrix()
        orientation_source = "log"
        orientation_state = None
    else:
        valid = finite_rows(gyro) & finite_rows(acc)
        ow = orientation_window or Window()
        r_world_imu, orientation_state = complementary_filter(
            t, gyro, acc, valid, tilt_time_constant_s, start=ow.start, state=ow.state, capture=ow.capture
        )
        valid &= np.all(
            np.isfinite(r_world_imu[:, :, 0]), axis=1
        )  # before the filter's start: no orientation
        orientation_source = "complementary_filter"

    # Base orientation and angular velocity (root joint, LOCAL axes) of every frame. With the IMU rigid on the
    # base this is a constant transform (vectorised); on a moving link the joints' share is removed per frame.
    r_world_link = _times_constant_transpose(r_world_imu, r_link_imu)
    w_link = _constant_times(r_link_imu, gyro)
    imu_on_base = model.frames[imu_fid].parentJoint == 1
    if imu_on_base:
        r_root_link = model.frames[imu_fid].placement.rotation
        base_rot = _times_constant_transpose(r_world_link, r_root_link)
        w_base = _constant_times(r_root_link, w_link)
    else:
        try:
            base_rot, w_base = _base_from_moving_imu(
                config.urdf_xml, imu_fid, qj, dqj, r_world_link, w_link, valid
            )
        except ValueError as err:  # a joint type or tree shape tree_kinematics does not handle
            raise ConfigError(src, str(err)) from err

    total_mass = robot.total_mass_kg
    # Every frame at once (tree_kinematics: the NumPy counterpart of Pinocchio's computeCentroidalMomentum,
    # updateFramePlacements and getFrameVelocity(LOCAL_WORLD_ALIGNED), base at the origin with zero linear
    # velocity: the centroidal angular momentum does not depend on it). Invalid frames stay NaN.
    m_link_imu = np.eye(4)
    m_link_imu[:3, :3], m_link_imu[:3, 3] = r_link_imu, p_link_imu
    frames = (
        ("imu", imu_fid, m_link_imu),
        *((f"sole/{f}", fid, np.eye(4)) for f, fid in sole_fid.items()),
        *((f"ft/{s}", fid, np.eye(4)) for s, fid in ft_fid.items()),
    )
    try:
        tree = _tree_kinematics(
            config.urdf_xml,
            tuple((name, fid, tuple(m.ravel())) for name, fid, m in frames),
            tuple(f"ft/{s}" for s in ft_fid),
        )
    except ValueError as err:  # a joint type or tree shape it does not handle
        raise ConfigError(src, str(err)) from err
    rows = np.flatnonzero(valid)
    every = rows.size == n  # the usual case: no row gather, no scatter
    started = time.perf_counter()
    if every:
        kin = tree.compute(qj, dqj, w_base, base_rot)
    else:
        kin = tree.compute(qj[rows], dqj[rows], w_base[rows], base_rot[rows])
    elapsed = time.perf_counter() - started
    fps = float(rows.size / elapsed) if elapsed > 0 else float("inf")

    def at_valid(x: F64) -> F64:
        if every:
            return x
        full = np.full((n, *x.shape[1:]), np.nan)
        full[rows] = x
        return full

    assert kin.com is not None and kin.angular_momentum is not None
    com = at_valid(kin.com)
    h_ang = at_valid(kin.angular_momentum)
    imu_pos = at_valid(kin.position["imu"])
    imu_rot = at_valid(kin.rotation["imu"])
    sole_pos = {f: at_valid(kin.position[f"sole/{f}"]) for f in sole_fid}
    sole_rot = {f: at_valid(kin.rotation[f"sole/{f}"]) for f in sole_fid}
    ft_pos = {s: at_valid(kin.position[f"ft/{s}"]) for s in ft_fid}
    ft_rot = {s: at_valid(kin.rotation[f"ft/{s}"]) for s in ft_fid}
    ft_omega = {s: at_valid(kin.angular_velocity[f"ft/{s}"]) for s in ft_fid}

    # Accelerations: accelerometer + relative motion (module docstring). The relative motion is taken in the
    # base frame (encoders only) and carried to the world with the gyro's rates (rotating-frame kinematics),
    # never by differentiating the estimated orientation: its step-to-step noise (accelerometer corrections,
    # stamp jitter) would be amplified by 1/dt^2 (on the iCub log that alone made the total F_z err by ~10 %
    # of the weight RMS).
    spec_world = np.einsum("nij,nj->ni", imu_rot, acc)
    a_imu = spec_world + GRAVITY_WORLD
    c_world = {s: ft_pos[s] + np.einsum("nij,j->ni", ft_rot[s], bodies[s][3]) for s in bodies}
    # Angular momentum of each rigid foot about its CoM: R I R^T w (world), as R (I (R^T w)).
    l_world = {
        s: np.einsum(
            "nij,nj->ni", ft_rot[s], _constant_times(bodies[s][4], _transpose_times(ft_rot[s], ft_omega[s]))
        )
        for s in bodies
    }
    # relative_acceleration of the CoM and of each foot's CoM, rotating_rate of the centroidal momentum and
    # of each foot's: every vector in the base frame, each derivative order in one filter pass.
    r_b = [_transpose_times(base_rot, com - imu_pos)]
    r_b += [_transpose_times(base_rot, c_world[s] - imu_pos) for s in bodies]
    x_b = [_transpose_times(base_rot, h_ang)] + [_transpose_times(base_rot, l_world[s]) for s in bodies]
    first = smooth_derivatives([w_base, *r_b, *x_b], t, 1, derivative_window_s, dt)
    second = smooth_derivatives(r_b, t, 2, derivative_window_s, dt)
    w_dot_base, v_b, x_b_dot = first[0], first[1 : 1 + len(r_b)], first[1 + len(r_b) :]
    rel_acc = [
        _carried_acceleration(base_rot, r, v, a, w_base, w_dot_base)
        for r, v, a in zip(r_b, v_b, second, strict=True)
    ]
    rates = [_carried_rate(base_rot, x, xd, w_base) for x, xd in zip(x_b, x_b_dot, strict=True)]
    com_acc = a_imu + rel_acc[0]
    h_rate = rates[0]

    below: dict[str, BodyBelowSensor] = {}
    for i, (s, b) in enumerate(bodies.items()):
        name, links, mass, c_s, i_s = b
        below[s] = BodyBelowSensor(
            sensor=name,
            links=links,
            mass_kg=mass,
            com_sensor=c_s,
            inertia_com_sensor=i_s,
            com_position_world=c_world[s],
            com_acceleration_world=a_imu + rel_acc[1 + i],
            angular_momentum_rate_world=rates[1 + i],
        )

    return KinematicsResult(
        t_ns=aligned.t_ns,
        total_mass_kg=total_mass,
        base_position_world=np.where(valid[:, None], 0.0, np.nan),
        base_rotation_world=base_rot,
        com_world=com,
        com_velocity_world=None,
        com_acceleration_world=com_acc,
        angular_momentum_world=h_ang,
        angular_momentum_rate_world=h_rate,
        imu_position_world=imu_pos,
        imu_rotation_world=imu_rot,
        specific_force_world=spec_world,
        sole={f: FramePoses(config.feet[f].sole_frame, sole_pos[f], sole_rot[f]) for f in sole_fid},
        ft_frame={s.name: FramePoses(s.frame, ft_pos[s.name], ft_rot[s.name]) for s in config.ft_sensors},
        below_ft=below,
        valid=valid,
        anchored=False,
        orientation_source=orientation_source,
        loop_frames_per_s=fps,
        sample_time_s=t,
        sample_period_s=dt,
        orientation_state=orientation_state,
    )


def anchor_to_feet(
    kin: KinematicsResult,
    contact: dict[str, np.ndarray],
    *,
    derivative_window_s: float = DEFAULT_DERIVATIVE_WINDOW_S,
    window: Window | None = None,
) -> KinematicsResult:
    """Add the base position by leg odometry and translate every position into the anchored world.

    Between two frames the base moves opposite to the mean displacement (relative to the base) of the soles
    in contact at both frames: a foot on the ground does not move. Without any foot in contact the base keeps
    its last velocity. At the first frame (with data) the midpoint between the soles is the origin.
    ``window``: where the odometry starts and hands on its state (``OdometryState``), in a streaming audit.
    """
    w = window or Window()
    n = kin.n
    s0 = min(max(w.start, 0), n)
    feet = list(kin.sole)
    rel = np.stack([kin.sole[f].position_world for f in feet])  # (feet, n, 3), base at origin
    on = np.stack([np.asarray(contact[f], dtype=bool) for f in feet])  # (feet, n)
    d_rel = np.diff(rel, axis=1)  # (feet, n-1, 3)
    both = on[:, 1:] & on[:, :-1] & np.stack([finite_rows(d) for d in d_rel])
    count = both.sum(axis=0)
    step = -np.where(both[..., None], d_rel, 0.0).sum(axis=0) / np.maximum(count, 1)[:, None]
    state: OdometryState | None = w.state
    base0 = np.zeros(3) if state is None else state.base_raw
    last0 = np.zeros(3) if state is None else state.last_step
    # base[k+1] = base[k] + last, last = the step of the latest frame with a foot down at both ends: a forward
    # fill, then a running sum (np.cumsum adds in order, as the frame-by-frame loop does).
    k = np.arange(s0, n - 1)
    have = count[s0:] > 0 if n > s0 else np.zeros(0, dtype=bool)
    src = np.where(have, k, -1)
    np.maximum.accumulate(src, out=src)
    last = np.where((src >= 0)[:, None], step[np.maximum(src, 0)], last0[None, :])
    base = np.full((n, 3), np.nan)
    if n > s0:
        base[s0:] = np.cumsum(np.vstack([base0[None, :], last]), axis=0)
    # Anchor at the first frame with kinematics: the soles' midpoint there is the world origin.
    anchor = None if state is None else state.anchor
    if anchor is None:
        first = np.flatnonzero(kin.valid[s0:] & np.all(np.isfinite(rel[:, s0:]), axis=(0, 2)))
        if first.size:
            f0 = s0 + int(first[0])
            anchor = base[f0] + rel[:, f0, :].mean(axis=0)
    raw = base.copy()
    if anchor is not None:
        base -= anchor
    base[~kin.valid] = np.nan
    odometry_state = None
    if w.capture is not None and s0 <= w.capture < n:
        c = w.capture
        last_c = last0 if c == s0 else last[c - s0 - 1]
        known = anchor is not None and (
            state is not None and state.anchor is not None or _anchored_before(kin, rel, s0, c)
        )
        odometry_state = OdometryState(raw[c].copy(), np.array(last_c), anchor if known else None)
    t = kin.sample_time_s if kin.sample_time_s is not None else (kin.t_ns - kin.t_ns[0]) * 1e-9
    com = kin.com_world + base
    return replace(
        kin,
        base_position_world=base,
        com_world=com,
        com_velocity_world=smooth_derivative(com, t, 1, derivative_window_s, kin.sample_period_s),
        imu_position_world=kin.imu_position_world + base,
        sole={f: replace(p, position_world=p.position_world + base) for f, p in kin.sole.items()},
        ft_frame={s: replace(p, position_world=p.position_world + base) for s, p in kin.ft_frame.items()},
        below_ft={
            s: replace(b, com_position_world=b.com_position_world + base) for s, b in kin.below_ft.items()
        },
        anchored=True,
        odometry_state=odometry_state,
    )


def _anchored_before(kin: KinematicsResult, rel: F64, s0: int, c: int) -> bool:
    """Whether the anchor frame (the first with kinematics from ``s0``) lies before frame ``c``."""
    first = np.flatnonzero(kin.valid[s0:c] & np.all(np.isfinite(rel[:, s0:c]), axis=(0, 2)))
    return bool(first.size)


@functools.lru_cache(maxsize=4)
def _tree_kinematics(
    urdf_xml: str, frames: tuple[tuple[str, int, tuple[float, ...]], ...], angular_velocity: tuple[str, ...]
) -> TreeKinematics:
    """The compiled kinematics of a URDF for these frames (name, Pinocchio frame id, 4x4 offset in the frame,
    flattened), shared by the calls on one trial's windows: compiling costs 20-60 ms."""
    model = pin.buildModelFromXML(urdf_xml, pin.JointModelFreeFlyer())
    spec = {name: (fid, pin.SE3(np.reshape(m, (4, 4)))) for name, fid, m in frames}
    return TreeKinematics(model, spec, angular_velocity)


def _base_from_moving_imu(
    urdf_xml: str,
    imu_fid: int,
    qj: F64,
    dqj: F64,
    r_world_link: F64,
    w_link: F64,
    valid: np.ndarray,
) -> tuple[F64, F64]:
    """Base orientation and angular velocity (root axes) when the IMU link moves relative to the base."""
    n = qj.shape[0]
    base_rot = np.full((n, 3, 3), np.nan)
    w_base = np.full((n, 3), np.nan)
    rows = np.flatnonzero(valid)
    # The IMU link relative to the base (base at identity and at rest): its rotation in the base and its
    # angular velocity relative to the base, base axes.
    tree = _tree_kinematics(urdf_xml, (("imu_link", imu_fid, tuple(np.eye(4).ravel())),), ("imu_link",))
    rel = tree.compute(qj[rows], dqj[rows], momentum=False)
    r_bl = rel.rotation["imu_link"]
    base_rot[rows] = matmul_stacked(r_world_link[rows], np.swapaxes(r_bl, 1, 2))
    w_base[rows] = matvec_stacked(r_bl, w_link[rows]) - rel.angular_velocity["imu_link"]
    return base_rot, w_base


def finite_rows(x: np.ndarray) -> np.ndarray:
    """(n,) bool: every entry of row i of ``x`` (n, ...) is finite; ``np.all(np.isfinite(x), axis=1)``
    column by column (a reduction along a short axis costs ten times as much)."""
    flat = x.reshape(x.shape[0], -1)
    if flat.shape[1] == 0:
        return np.ones(x.shape[0], dtype=bool)
    out = np.isfinite(flat[:, 0])
    for j in range(1, flat.shape[1]):
        out &= np.isfinite(flat[:, j])
    return out


def all_rows(mask: np.ndarray) -> np.ndarray:
    """(n,) bool: ``np.all(mask, axis=1)`` for a boolean (n, k), column by column (see ``finite_rows``)."""
    if mask.shape[1] == 0:
        return np.ones(mask.shape[0], dtype=bool)
    out = mask[:, 0].copy()
    for j in range(1, mask.shape[1]):
        out &= mask[:, j]
    return out


def _times_constant_transpose(r: F64, k: F64) -> F64:
    """``r K^T`` for stacked matrices r (n, 3, 3) and a constant K; r itself when K is the identity (the usual
    mount: a product with exact zeros and ones changes no value)."""
    if np.array_equal(k, np.eye(3)):
        return r
    return np.einsum("nij,kj->nik", r, k)


def _constant_times(k: F64, v: F64) -> F64:
    """``K v`` for stacked vectors v (n, 3) and a constant K; v itself when K is the identity."""
    if np.array_equal(k, np.eye(3)):
        return v
    return np.einsum("ij,nj->ni", k, v)


def regular_sample_times(t: F64, window_s: float = 1.0) -> F64:
    """The sampling clock behind jittered stamps: a local straight line through the stamps against the sample
    index (a first-order Savitzky-Golay fit over ``window_s``). Stamps of a uniform clock come back unchanged
    (a line is fitted exactly); stamps that scatter around a steady rate (a receiver's time of arrival) come
    back evenly spaced; a slow drift of the rate is kept. A stamp step above 3 median periods is taken for a
    real gap (dropped samples) and each side of it is regularised on its own."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape[0] < 5:
        return t.copy()
    d = np.diff(t)
    med = float(np.median(d))
    if med <= 0:
        return t.copy()
    out = t.copy()
    cuts = np.concatenate([[0], np.flatnonzero(d > 3.0 * med) + 1, [t.shape[0]]])
    win = max(5, int(round(window_s / med)) | 1)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        w = min(win, b - a if (b - a) % 2 else b - a - 1)  # odd, at most the run's length
        if w >= 3:
            out[a:b] = savgol_filter(t[a:b], w, 1)
    # Keep it strictly increasing (a fit never reorders a steady clock; this guards degenerate input).
    if np.any(np.diff(out) <= 0):
        return t.copy()
    return out


def relative_acceleration(
    r_world_base: F64,
    rel_world: F64,
    w_base: F64,
    w_dot_base: F64,
    t: F64,
    window_s: float,
    dt: float | None = None,
) -> F64:
    """d^2/dt^2 of a vector ``rel_world`` (n, 3) fixed to the robot's kinematic tree, differentiated in the
    base frame (where it depends on the encoders only) and carried to the world with the base's angular
    velocity ``w_base`` and its rate (base axes):
    ``R (r'' + 2 w x r' + w' x r + w x (w x r))`` with ``r = R^T rel`` (rotating-frame kinematics)."""
    r_b = _transpose_times(r_world_base, rel_world)
    v_b, a_b = (smooth_derivatives([r_b], t, k, window_s, dt)[0] for k in (1, 2))
    return _carried_acceleration(r_world_base, r_b, v_b, a_b, w_base, w_dot_base)


def rotating_rate(
    r_world_base: F64, x_world: F64, w_base: F64, t: F64, window_s: float, dt: float | None = None
) -> F64:
    """d/dt of a world vector (n, 3) through the base frame: ``R (x_b' + w x x_b)``, ``x_b = R^T x``."""
    x_b = _transpose_times(r_world_base, x_world)
    return _carried_rate(r_world_base, x_b, smooth_derivatives([x_b], t, 1, window_s, dt)[0], w_base)


def _carried_acceleration(r: F64, r_b: F64, v_b: F64, a_b: F64, w: F64, w_dot: F64) -> F64:
    """``R (r'' + 2 w x r' + w' x r + w x (w x r))`` from r, r', r'' (base axes): ``relative_acceleration``."""
    a = a_b + 2.0 * cross3(w, v_b) + cross3(w_dot, r_b) + cross3(w, cross3(w, r_b))
    return np.einsum("nij,nj->ni", r, a)


def _carried_rate(r: F64, x_b: F64, x_b_dot: F64, w: F64) -> F64:
    """``R (x_b' + w x x_b)``: ``rotating_rate``."""
    return np.einsum("nij,nj->ni", r, x_b_dot + cross3(w, x_b))


def _transpose_times(r: F64, x: F64) -> F64:
    """``R^T x`` for stacked matrices (n, 3, 3) and vectors (n, 3)."""
    return np.einsum("nji,nj->ni", r, x)


def cross3(a: F64, b: F64) -> F64:
    """``a x b`` for stacked 3-vectors (..., 3): ``np.cross``'s arithmetic (the same values) without its
    generic-axis overhead (a third of its time on a window's columns)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def smooth_derivative(x: F64, t: F64, order: int, window_s: float, dt: float | None = None) -> F64:
    """d^order x / dt^order along axis 0: a cubic Savitzky-Golay fit over ``window_s`` (zero lag), at least 5
    samples wide (at 100 Hz central differences of encoder data make H_dot useless: 120 % of the weight RMS on
    the iCub log); ``window_s <= 0``: central differences. Assumes near-uniform stamps (median step). Each run
    of finite rows is differentiated on its own; non-finite rows stay NaN."""
    return smooth_derivatives([x], t, order, window_s, dt)[0]


def smooth_derivatives(
    xs: list[F64], t: F64, order: int, window_s: float, dt: float | None = None
) -> list[F64]:
    """``smooth_derivative`` of each array of ``xs`` (all (n, ...)), with the same values: arrays whose rows
    are finite at the same frames go through the filter as the columns of one array (a column's result does
    not depend on the others: the filter works column by column)."""
    n = t.shape[0]
    if n < 3:
        return [np.full_like(x, np.nan, dtype=np.float64) for x in xs]
    # The nominal step: the whole trial's (``dt``) in a streaming audit, so that every window differentiates
    # with the same filter; else the median step of ``t``.
    dt = float(np.median(np.diff(t))) if dt is None else dt
    flat = [np.asarray(x, dtype=np.float64).reshape(n, -1) for x in xs]
    groups: list[tuple[np.ndarray, list[int]]] = []
    for i, x in enumerate(flat):
        finite = finite_rows(x)
        for mask, members in groups:
            if np.array_equal(mask, finite):
                members.append(i)
                break
        else:
            groups.append((finite, [i]))
    outs: list[F64] = [np.empty(0)] * len(xs)
    for finite, members in groups:
        widths = [flat[i].shape[1] for i in members]
        # Component-major (one contiguous row per column): the filter runs along rows, twice as fast.
        stacked = np.empty((sum(widths), n))
        row = 0
        for i, w in zip(members, widths, strict=True):
            stacked[row : row + w] = flat[i].T
            row += w
        edges = np.flatnonzero(np.diff(np.concatenate([[0], finite.astype(np.int8), [0]])))
        if edges.size == 2 and edges[0] == 0 and edges[1] == n:  # every row finite: one run
            result = _derivative_run(stacked, t, order, window_s, dt)
        else:
            result = np.full_like(stacked, np.nan)
            for a, b in zip(edges[::2], edges[1::2], strict=True):
                result[:, a:b] = _derivative_run(stacked[:, a:b], t[a:b], order, window_s, dt)
        row = 0
        for i, w in zip(members, widths, strict=True):
            outs[i] = np.ascontiguousarray(result[row : row + w].T).reshape(np.shape(xs[i]))
            row += w
    return outs


def _derivative_run(x: F64, t: F64, order: int, window_s: float, dt: float) -> F64:
    """The derivative of one run of finite samples, x (columns, m) along its rows."""
    m = x.shape[1]
    if m < 3:
        return np.full_like(x, np.nan)
    if window_s > 0:
        win = max(5, int(round(window_s / dt)) | 1)
        if m >= win:
            return _savgol(x, win, order, dt)
    out = x
    for _ in range(order):
        out = np.gradient(out, t, axis=1)
    return out


def _savgol(x: F64, win: int, order: int, delta: float) -> F64:
    """``savgol_filter(x, win, 3, deriv=order, delta=delta, axis=1, mode="interp")``: the same convolution
    inside (the same values), and at each end the derivative of the cubic fitted to the first / last ``win``
    samples, as scipy's, but as one precomputed linear map per end instead of a polynomial fit per call."""
    coeffs, left, right = _savgol_operators(win, order, delta)
    y = convolve1d(x, coeffs, axis=1, mode="constant")
    half = win // 2
    m = x.shape[1]
    y[:, :half] = _apply_edge(left, x[:, :win])
    y[:, m - half :] = _apply_edge(right, x[:, m - win :])
    return y


def _apply_edge(op: F64, x: F64) -> F64:
    """``x @ op.T`` (columns of x: samples) summed sample by sample, so that a column's result does not
    depend on how many columns there are (a BLAS product's blocking may)."""
    out = x[:, 0:1] * op[:, 0]
    for k in range(1, op.shape[1]):
        out += x[:, k : k + 1] * op[:, k]
    return out


@functools.lru_cache(maxsize=64)
def _savgol_operators(win: int, order: int, delta: float) -> tuple[F64, F64, F64]:
    """Savitzky-Golay (cubic) convolution coefficients (scipy's) and the edge maps (half, win): row i gives
    the order-th derivative at sample i (left) or win - half + i (right) of the least-squares cubic through
    the window's samples. The fit is done on positions centred and scaled to [-1, 1] (well conditioned)."""
    coeffs = savgol_coeffs(win, 3, deriv=order, delta=delta)
    half = win // 2
    pos = np.arange(win, dtype=np.float64)
    u = (pos - half) / half
    vander = np.vander(u, 4, increasing=True)  # (win, 4): 1, u, u^2, u^3
    fit = np.linalg.pinv(vander)  # (4, win): polynomial coefficients in u from the samples
    # d^order/dk^order of u^p at u = (k - half) / half: p!/(p-order)! u^(p-order) / half^order.
    deriv = np.zeros((win, 4))
    for p in range(order, 4):
        deriv[:, p] = np.prod(np.arange(p - order + 1, p + 1)) * u ** (p - order) / half**order
    full = deriv @ fit / delta**order  # (win, win): derivative at every sample of the window
    return coeffs, np.ascontiguousarray(full[:half]), np.ascontiguousarray(full[win - half :])


def complementary_filter(
    t: F64,
    gyro_imu: F64,
    acc_imu: F64,
    valid: np.ndarray,
    time_constant_s: float,
    *,
    start: int = 0,
    state: OrientationState | None = None,
    capture: int | None = None,
) -> tuple[F64, OrientationState | None]:
    """IMU orientation in a gravity-aligned world when the log has no estimate: gyro integration corrected
    towards the accelerometer's "up" with time constant ``time_constant_s`` (only while |f| is within 20 %
    of g, i.e. not during impacts). Initialised from the data (the mean accelerometer direction of the first
    0.2 s), so there is no start-up transient (NOTES.md erratum 8). Yaw starts at 0 and follows the gyro; it
    does not matter for the estimate (every constraint is in a sole frame, and Newton-Euler is
    rotation-invariant).

    Streaming (``Window``): the filter runs from frame ``start`` on, from ``state`` (None: initialised at the
    first valid frame), and returns its state before frame ``capture`` (None when not asked or not started).
    """
    n = t.shape[0]
    out = np.full((n, 3, 3), np.nan)
    idx = np.flatnonzero(valid)
    idx = idx[idx >= start]
    captured: OrientationState | None = None
    if state is None:
        if idx.size == 0:
            return out, None
        first = idx[t[idx] <= t[idx[0]] + 0.2]
        up = acc_imu[first].mean(axis=0)
        r = _rotation_taking(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))  # world <- imu
        out[idx[0]] = r
        t_prev, w_prev = float(t[idx[0]]), gyro_imu[idx[0]]
        rest = idx[1:]
        pending = capture is not None and capture > idx[0]  # before the first frame: nothing to hand on
    else:
        r, t_prev, w_prev = state.r_world_imu, state.t_prev_s, state.gyro_prev
        rest = idx
        pending = capture is not None
    for k in rest:
        if pending and k >= capture:
            captured, pending = OrientationState(r, t_prev, w_prev), False
        dt = t[k] - t_prev
        w = 0.5 * (gyro_imu[k] + w_prev)
        r = r @ Rotation.from_rotvec(w * dt).as_matrix()
        f = acc_imu[k]
        nf = float(np.linalg.norm(f))
        if abs(nf - GRAVITY_M_S2) < 0.2 * GRAVITY_M_S2:
            u_meas = f / nf
            u_pred = r[2, :]  # world z in the IMU frame: R^T e_z
            theta = min(dt / time_constant_s, 1.0) * np.cross(u_meas, u_pred)
            r = r @ Rotation.from_rotvec(theta).as_matrix()
        u, _, vt = np.linalg.svd(r)  # keep it a rotation
        r = u @ vt
        out[k] = r
        t_prev, w_prev = float(t[k]), gyro_imu[k]
    if pending:
        captured = OrientationState(r, t_prev, w_prev)
    return out, captured


def _rotation_taking(a: F64, b: F64) -> F64:
    """The smallest rotation R with R a = b (unit vectors)."""
    v = np.cross(a, b)
    s = float(np.linalg.norm(v))
    c = float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3) if c > 0 else Rotation.from_rotvec(np.pi * _any_perpendicular(a)).as_matrix()
    return Rotation.from_rotvec(v / s * np.arctan2(s, c)).as_matrix()


def _any_perpendicular(a: F64) -> F64:
    p = np.cross(a, [1.0, 0.0, 0.0])
    if np.linalg.norm(p) < 1e-6:
        p = np.cross(a, [0.0, 1.0, 0.0])
    return p / np.linalg.norm(p)


def _body_below(
    model: pin.Model, config: RobotConfig, frame: str, sensor: str
) -> tuple[str, tuple[str, ...], float, F64, F64]:
    """Mass, CoM and inertia (in the sensor frame) of the rigid body distal to an F/T sensor frame.

    The distal root is the frame's link (or, for a fixed joint, its child link). A massless leaf marker link
    (e.g. ``l_ft_sensor`` bolted to ``l_foot``) has nothing below it: the cut is then above the link that
    carries it, so we climb fixed joints until the subtree has mass. The body is every link hanging from that
    root by fixed joints; a moving joint below the sensor (toes) is not supported.
    """
    src = config.source
    root = ET.fromstring(config.urdf_xml)
    links = {str(e.get("name")): e for e in root.findall("link")}
    joints = root.findall("joint")
    parent_of: dict[str, tuple[str, str, str]] = {}  # child -> (parent link, joint name, type)
    children: dict[str, list[tuple[str, str]]] = {}  # parent -> [(child, type)]
    joint_child: dict[str, str] = {}
    for j in joints:
        p = j.find("parent")
        c = j.find("child")
        if p is None or c is None:
            continue
        pl, cl, jt = str(p.get("link")), str(c.get("link")), str(j.get("type"))
        parent_of[cl] = (pl, str(j.get("name")), jt)
        children.setdefault(pl, []).append((cl, jt))
        joint_child[str(j.get("name"))] = cl
    if frame in links:
        link = frame
    elif frame in joint_child:
        link = joint_child[frame]
    else:
        raise ConfigError(src, f"ft_sensor {sensor!r} frame {frame!r} is neither a URDF link nor a joint")

    def subtree(top: str) -> list[str]:
        out, stack = [], [top]
        while stack:
            cur = stack.pop()
            out.append(cur)
            for ch, jt in children.get(cur, []):
                if jt != "fixed":
                    raise ConfigError(
                        src,
                        f"ft_sensor {sensor!r}: the body below {frame!r} has a moving joint to {ch!r}; "
                        "only a rigid foot below the sensor is supported",
                    )
                stack.append(ch)
        return out

    def mass_of(names: list[str]) -> float:
        return sum(_link_mass(links[nm]) for nm in names)

    body = subtree(link)
    while mass_of(body) <= 0.0 and link in parent_of and parent_of[link][2] == "fixed":
        link = parent_of[link][0]
        body = subtree(link)
    if mass_of(body) <= 0.0:
        raise ConfigError(src, f"ft_sensor {sensor!r}: no massive body below frame {frame!r}")

    # Sum the links' inertias in their common Pinocchio joint frame, then express them in the sensor frame.
    total = pin.Inertia.Zero()
    for nm in body:
        inert = links[nm].find("inertial")
        if inert is None:
            continue
        m_joint_link = model.frames[frame_id(model, nm, "link", src)].placement
        total += (m_joint_link * _inertial_origin(inert)).act(_inertia_at_origin(inert))
    m_joint_sensor = model.frames[frame_id(model, frame, f"ft_sensor {sensor!r} frame", src)].placement
    local = m_joint_sensor.actInv(total)
    return sensor, tuple(body), float(local.mass), np.array(local.lever), np.array(local.inertia)


def _link_mass(link: ET.Element) -> float:
    m = link.find("inertial/mass")
    return float(m.get("value", 0.0)) if m is not None else 0.0


def _inertial_origin(inertial: ET.Element) -> pin.SE3:
    o = inertial.find("origin")
    xyz = [0.0, 0.0, 0.0] if o is None else [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [0.0, 0.0, 0.0] if o is None else [float(v) for v in o.get("rpy", "0 0 0").split()]
    return pin.SE3(Rotation.from_euler("xyz", rpy).as_matrix(), np.array(xyz))


def _inertia_at_origin(inertial: ET.Element) -> pin.Inertia:
    mass = _link_mass_el(inertial)
    i = inertial.find("inertia")
    g = (lambda k: float(i.get(k, 0.0))) if i is not None else (lambda k: 0.0)
    tensor = np.array(
        [[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")], [g("ixz"), g("iyz"), g("izz")]]
    )
    return pin.Inertia(mass, np.zeros(3), tensor)


def _link_mass_el(inertial: ET.Element) -> float:
    m = inertial.find("mass")
    return float(m.get("value", 0.0)) if m is not None else 0.0
