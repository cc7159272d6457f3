"""Stage 3: whole-body kinematics of every frame from the joint encoders and the IMU (Pinocchio).

World frame: gravity-aligned, z up, yaw as the IMU's orientation estimate has it (or as integrated from the
gyro when the log has no orientation). The base's *orientation* comes from the IMU and its mount; its
*position* is unobservable from IMU and encoders alone. ``compute_kinematics`` puts the base at the origin
(every quantity the QPs need is relative: sole positions about the CoM, accelerations), and leg odometry
(``estimate.odometry``) adds the base position. The orientation, when the log has none, is the
``estimate.orientation`` filter's.

Absolute accelerations come from the accelerometer plus the second derivative of a relative vector: for any
point P, ``a_P = a_imu + d²/dt² (p_P - p_imu)``, where ``p_P - p_imu`` does not depend on the unknown base
position. This gives the CoM acceleration of the paper's Note 1 (its eq. (1) takes the IMU's acceleration for
the CoM's: NOTES.md erratum 7) and the acceleration of each foot below its F/T sensor.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from grf_audit.errors import ConfigError
from grf_audit.estimate.align import AlignedTrial
from grf_audit.estimate.orientation import GRAVITY_M_S2, OrientationFilter
from grf_audit.numerics import savgol_filter
from grf_audit.robot.model import RobotModel, SensorBody
from grf_audit.types import F64, I64

GRAVITY_WORLD = np.array([0.0, 0.0, -GRAVITY_M_S2])
DEFAULT_DERIVATIVE_WINDOW_S = 0.031  # Savitzky-Golay window of the numerical derivatives (cubic fit):
# measured on the simulator with its sensor noise, 11 ms lets encoder and gyro noise through H_dot and the CoM
# acceleration (7 N m RMS stance moment error), 31 ms brings it to 2.3 N m and costs ~0.5 N m without noise.


@dataclass(frozen=True)
class FramePoses:
    """A URDF frame's pose at every frame of the trial."""

    name: str
    position_world: F64  # (n, 3) m
    rotation_world: F64  # (n, 3, 3) frame axes in the world (columns)


@dataclass(frozen=True)
class BodyBelowSensor(SensorBody):
    """The rigid body distal to an F/T sensor and its motion, for the sensor's compensation."""

    com_position_world: F64  # (n, 3)
    com_acceleration_world: F64  # (n, 3) absolute, m/s²
    angular_momentum_rate_world: F64  # (n, 3) about its CoM, N m


@dataclass(frozen=True)
class KinematicsResult:
    t_ns: I64
    total_mass_kg: float
    base_position_world: F64  # (n, 3) zeros until leg odometry (odometry.LegOdometry)
    base_rotation_world: F64  # (n, 3, 3)
    com_world: F64  # (n, 3) whole-body CoM
    com_velocity_world: F64 | None  # (n, 3) after leg odometry (its derivative), else None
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

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])


def compute_kinematics(
    aligned: AlignedTrial,
    robot: RobotModel,
    *,
    derivative_window_s: float = DEFAULT_DERIVATIVE_WINDOW_S,
    orientation: OrientationFilter | None = None,
    commit_ns: int | None = None,
    log_orientation: bool | None = None,
) -> KinematicsResult:
    """Forward kinematics, CoM and centroidal momentum of every frame, with the base at the world origin.

    ``orientation``: the filter that estimates the IMU's orientation when the log has none (a new one when
    None), advanced over this window with ``commit_ns`` (``estimate.advance``). ``log_orientation``: whether
    to take the log's orientation where it has one (the estimator's ``OrientationCheck.used``); None: as the
    configuration's ``imu.use_orientation`` says."""
    config, model, src = robot.config, robot.model, robot.config.source
    urdf_joint_names = [model.names[j] for j in range(2, model.njoints)]
    if set(urdf_joint_names) != set(aligned.joint_names):
        raise ConfigError(
            src, f"aligned joints {list(aligned.joint_names)} differ from the model's {urdf_joint_names}"
        )
    cols = [aligned.joint_names.index(n) for n in urdf_joint_names]  # aligned columns in model joint order
    in_order = cols == list(range(len(cols)))
    qj = aligned.q_joints if in_order else aligned.q_joints[:, cols]
    dqj = aligned.dq_joints if in_order else aligned.dq_joints[:, cols]
    n = aligned.n
    # Derivatives and the gyro integration run on the sampling clock, not on the stamps' jitter (iCub's
    # stamps jump 0.2-27 ms around a steady 10.1 ms: differentiating its encoders against them errs by 6.5x
    # the joint speeds, against the regularised clock by 0.33x).
    t, dt = aligned.sampling_clock()
    sole_fid, ft_fid, bodies = robot.sole_fid, robot.ft_fid, robot.bodies
    r_link_imu = robot.r_link_imu

    gyro = aligned.imu_angular_velocity_imu
    acc = aligned.imu_specific_force_imu
    use_log = config.imu.use_orientation if log_orientation is None else log_orientation
    if use_log and aligned.imu_orientation_xyzw is not None:
        quat = aligned.imu_orientation_xyzw
        valid = finite_rows(quat) & finite_rows(gyro) & finite_rows(acc)
        if valid.all():
            r_world_imu = Rotation.from_quat(quat).as_matrix()
        else:
            r_world_imu = np.full((n, 3, 3), np.nan)
            if valid.any():
                r_world_imu[valid] = Rotation.from_quat(quat[valid]).as_matrix()
        orientation_source = "log"
    else:
        valid = finite_rows(gyro) & finite_rows(acc)
        r_world_imu = (orientation or OrientationFilter()).advance(
            aligned.t_ns, t, gyro, acc, valid, commit_ns
        )
        valid &= finite_rows(r_world_imu[:, :, 0])  # before the filter's first frame: no orientation
        orientation_source = "complementary_filter"

    # Base orientation and angular velocity (root joint, LOCAL axes) of every frame. With the IMU rigid on the
    # base this is a constant transform (vectorised); on a moving link the joints' share is removed per frame.
    r_world_link = _times_constant_transpose(r_world_imu, r_link_imu)
    w_link = _constant_times(r_link_imu, gyro)
    if robot.imu_tree is None:
        r_root_link = model.frames[robot.imu_fid].placement.rotation
        base_rot = _times_constant_transpose(r_world_link, r_root_link)
        w_base = _constant_times(r_root_link, w_link)
    else:
        base_rot = np.full((n, 3, 3), np.nan)
        w_base = np.full((n, 3), np.nan)
        rows = np.flatnonzero(valid)
        # The IMU link relative to the base (base at identity and at rest): its rotation in the base and its
        # angular velocity relative to the base, base axes.
        rel = robot.imu_tree.compute(qj[rows], dqj[rows], momentum=False)
        r_bl = rel.rotation["imu_link"]
        base_rot[rows] = r_world_link[rows] @ np.swapaxes(r_bl, 1, 2)
        w_base[rows] = np.einsum("nij,nj->ni", r_bl, w_link[rows]) - rel.angular_velocity["imu_link"]

    # Every frame at once (tree_kinematics: the NumPy counterpart of Pinocchio's computeCentroidalMomentum,
    # updateFramePlacements and getFrameVelocity(LOCAL_WORLD_ALIGNED), base at the origin with zero linear
    # velocity: the centroidal angular momentum does not depend on it). Invalid frames stay NaN.
    tree = robot.tree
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
    c_world = {s: ft_pos[s] + np.einsum("nij,j->ni", ft_rot[s], bodies[s].com_sensor) for s in bodies}
    # Angular momentum of each rigid foot about its CoM: R I R^T w (world), as R (I (R^T w)).
    l_world = {
        s: np.einsum(
            "nij,nj->ni",
            ft_rot[s],
            _constant_times(bodies[s].inertia_com_sensor, _transpose_times(ft_rot[s], ft_omega[s])),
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
        below[s] = BodyBelowSensor(
            b.sensor,
            b.links,
            b.mass_kg,
            b.com_sensor,
            b.inertia_com_sensor,
            com_position_world=c_world[s],
            com_acceleration_world=a_imu + rel_acc[1 + i],
            angular_momentum_rate_world=rates[1 + i],
        )

    return KinematicsResult(
        t_ns=aligned.t_ns,
        total_mass_kg=robot.total_mass_kg,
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
    )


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
    """``smooth_derivative`` of each array of ``xs`` (all (n, ...)), to rounding: arrays whose rows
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
            return savgol_filter(x, win, 3, order, dt)
    out = x
    for _ in range(order):
        out = np.gradient(out, t, axis=1)
    return out
