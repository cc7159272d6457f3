"""The estimation pipeline: align -> kinematics -> contact phase -> QP (13) -> QP (20), and the sensors' side.

``estimate`` re-estimates every foot's contact wrench, CoP and contact-point normal forces from the IMU and
the joint encoders alone, and puts the sensors being audited on the same timeline and in the same terms (the
ground's wrench on the foot, sole frame, about the sole origin), with masks of what is observable.

Newton-Euler right-hand side ``d`` of eq. (4), two models:
- "paper": ``m (c_dd - g) = m R_world_imu f_imu`` (accelerometer taken for the CoM, H_dot = 0), as printed;
- "centroidal": the CoM's own acceleration (IMU + lever arm + joint motion, kinematics module) and H_dot from
  the centroidal angular momentum: the paper's Note 1 carried out.
Against the simulator's truth (SURALP walking, ideal signals) the total F_z errs by 1.3 % of the body weight
RMS with "paper" and 0.3 % with "centroidal" (single-support stance foot: 1.7 % and 0.02 %), so "centroidal"
is the default.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.errors import ConfigError
from grf_audit.estimate.align import AlignedTrial, TrialClock, align
from grf_audit.estimate.contact import (
    PHASE_LEFT,
    PHASE_NONE,
    PHASE_RIGHT,
    ContactDetector,
    ContactParams,
    ContactResult,
    contact_params_from_config,
)
from grf_audit.estimate.kinematics import (
    DEFAULT_DERIVATIVE_WINDOW_S,
    GRAVITY_WORLD,
    KinematicsResult,
    compute_kinematics,
    cross3,
)
from grf_audit.estimate.odometry import LegOdometry
from grf_audit.estimate.orientation import (
    CHECK_SPAN_S,
    OrientationCheck,
    OrientationFilter,
    check_log_orientation,
)
from grf_audit.estimate.point_qp import DEFAULT_POINT_REGULARIZATION, build_point_qp, solve_point_qp
from grf_audit.estimate.smoothing import (
    DEFAULT_CUTOFF_HZ,
    SMOOTHING_MODES,
    kalman_smooth,
    smoothing_gain,
    zero_lag_smooth,
)
from grf_audit.estimate.vibration import VibrationLines, find_vibration_lines, notch_vibration
from grf_audit.estimate.wrench_qp import (
    DEFAULT_REGULARIZATION,
    STATUS_FAILED,
    STATUS_NO_DATA,
    build_wrench_qp,
    solve_wrench_qp,
)
from grf_audit.robot.config import FtSensorConfig, RobotConfig
from grf_audit.robot.model import RobotModel
from grf_audit.types import F64, I64, TrialLog

if TYPE_CHECKING:
    import pandas as pd

MODELS = ("paper", "centroidal")
WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")
DEFAULT_MODEL = "centroidal"
# Below this normal force (fraction of the body weight) a CoP is not defined.
_COP_MIN_FZ_FRACTION = 1e-6


@dataclass(frozen=True)
class FootEstimate:
    """One foot's estimate at every frame."""

    name: str
    contact: np.ndarray  # (n,) bool, from kinematics + IMU only
    wrench_sole: F64  # (n, 6) fx fy fz mx my mz: ground on foot, sole frame, about the sole origin
    cop_sole: F64  # (n, 2) x y in the sole frame, NaN without contact
    point_names: tuple[str, ...]
    point_normal_force: F64  # (n, k) N (QP 20)
    point_null_space: F64  # (k, k-3) unobservable point-force patterns (QP 20)
    point_qp_status: np.ndarray  # (n,) int8 wrench_qp.STATUS_*
    observable: np.ndarray  # (n,) bool: this foot's wrench is determined by the data (single support/none)


@dataclass(frozen=True)
class Estimates:
    """Estimated contact quantities, and the audited sensors on the same timeline and in the same terms."""

    t_ns: I64  # (n,)
    model: str  # "paper" | "centroidal"
    total_mass_kg: float
    phase: np.ndarray  # (n,) int8: 0 double, 1 left single, 2 right single, 3 none (contact module)
    feet: dict[str, FootEstimate]  # "left" / "right"
    com_world: F64  # (n, 3) leg odometry, first-frame sole midpoint at the origin
    total_force_world: F64  # (n, 3) the force part of d in QP (13): what the feet must push in all
    total_moment_com_world: F64  # (n, 3) the moment part of d (H_dot; zero in the "paper" model)
    wrench_qp_status: np.ndarray  # (n,) int8 wrench_qp.STATUS_*
    wrench_qp_residual: F64  # (n,) ||C N - d||
    observable: dict[str, np.ndarray]  # "left"/"right" (each foot) and "sum" -> (n,) bool
    measured_ft_wrench_sole: dict[
        str, F64
    ]  # F/T sensor -> (n, 6) ground on its foot, sole frame, sole origin; NaN where unmeasured channels count
    measured_ft_foot: dict[str, str]  # F/T sensor -> foot
    measured_ft_raw: dict[
        str, F64
    ]  # F/T sensor -> (n, 6) the reading as logged (sensor frame), on this timeline; unmeasured channels NaN
    measured_pressure: dict[str, F64]  # pressure sensor -> (n, k) N
    measured_pressure_foot: dict[str, str]
    measured_pressure_point_names: dict[str, tuple[str, ...]]
    kinematics: KinematicsResult
    frames_per_s: dict[str, float]  # stage -> speed
    # The log's IMU orientation against gravity, and whether the kinematics used it (decided once a trial).
    orientation_check: OrientationCheck | None = None
    # The accelerometer's vibration lines, notched out before the kinematics (decided once a trial).
    vibration: VibrationLines | None = None

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def contact(self) -> dict[str, np.ndarray]:
        return {f: fe.contact for f, fe in self.feet.items()}

    @property
    def wrench_sole(self) -> dict[str, F64]:
        return {f: fe.wrench_sole for f, fe in self.feet.items()}

    @property
    def cop_sole(self) -> dict[str, F64]:
        return {f: fe.cop_sole for f, fe in self.feet.items()}

    @property
    def point_normal_force(self) -> dict[str, F64]:
        return {f: fe.point_normal_force for f, fe in self.feet.items()}

    @property
    def qp_failed(self) -> np.ndarray:
        """(n,) bool: a QP could not be solved at this frame (its outputs are NaN)."""
        bad = self.wrench_qp_status == STATUS_FAILED
        for fe in self.feet.values():
            bad = bad | (fe.point_qp_status == STATUS_FAILED)
        return bad


class Estimator:
    """The pipeline over one trial, advanced window by window: the recursive stages (orientation filter,
    contact hysteresis, leg odometry) are its members and carry their state from one window to the next
    (``estimate.advance``); the QPs are built once.

    model: "paper" | "centroidal" (module docstring); regularization, point_regularization: w of W in QP (13)
    and QP (20); regularize: "null_space" (W acts on the unobservable directions only) | "identity" (W = w I,
    the print; wrench_qp and point_qp docstrings); split: "zmp" (double-support weights of W from the
    whole-body ZMP, distribution module) | "even" (the print's equal weights); method: "auto" (closed form
    where no constraint binds, an exact vectorised active-set solve where one does, Clarabel for what that
    leaves) | "cvxpy" (CVXPY + Clarabel on every frame: the reference); smoothing: "none" | "zero_lag"
    (offline, of the total wrench d over each interval with a foot on the ground, before QP (13)) | "kalman"
    (the paper's causal filter, of QP (13)'s wrenches before QP (20) and the CoP), with cut-off
    ``smoothing_cutoff_hz`` (smoothing module; both smoothers run over a whole trial, not window by window).
    """

    def __init__(
        self,
        robot: RobotModel,
        model: str = DEFAULT_MODEL,
        *,
        regularization: float = DEFAULT_REGULARIZATION,
        point_regularization: float = DEFAULT_POINT_REGULARIZATION,
        regularize: str = "null_space",
        split: str = "zmp",
        method: str = "auto",
        contact_params: ContactParams | dict[str, ContactParams] | None = None,
        derivative_window_s: float = DEFAULT_DERIVATIVE_WINDOW_S,
        smoothing: str = "none",
        smoothing_cutoff_hz: float = DEFAULT_CUTOFF_HZ,
    ) -> None:
        config = robot.config
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, not {model!r}")
        if smoothing not in SMOOTHING_MODES:
            raise ValueError(f"smoothing must be one of {SMOOTHING_MODES}, not {smoothing!r}")
        if set(config.feet) != {"left", "right"}:
            raise ConfigError(
                config.source,
                f"the estimator handles bipeds with feet 'left' and 'right', not {sorted(config.feet)}",
            )
        self.robot, self.model, self.method = robot, model, method
        self.derivative_window_s = derivative_window_s
        self.smoothing, self.smoothing_cutoff_hz = smoothing, smoothing_cutoff_hz
        self.orientation = OrientationFilter()
        self.orientation_check: OrientationCheck | None = None  # decided on the trial's first frames, kept
        self.vibration: VibrationLines | None = None  # likewise
        params = contact_params if contact_params is not None else contact_params_from_config(config)
        self.contact = ContactDetector(config, params)
        self.odometry = LegOdometry(derivative_window_s)
        self.wrench_qp = build_wrench_qp(config, regularization, regularize, split)
        self.point_qps = {
            f: build_point_qp(fc, point_regularization, regularize) for f, fc in config.feet.items()
        }

    def advance(
        self,
        log: TrialLog,
        *,
        clock: TrialClock | None = None,
        commit_ns: int | None = None,
        allow_missing_joints: bool = False,
    ) -> Estimates:
        """Estimate every frame of a trial or of a window of it (``clock``: the whole trial's); the recursive
        stages commit the frames before ``commit_ns`` (None: the trial's last or only window)."""
        started = time.perf_counter()
        aligned = align(log, self.robot, allow_missing_joints=allow_missing_joints, clock=clock)
        align_s = time.perf_counter() - started
        if self.orientation_check is None:  # a trial in memory, or a streamed one not prepared beforehand
            self.prepare(log, aligned.t0_ns)
        est = self.advance_aligned(aligned, commit_ns)
        est.frames_per_s["align"] = aligned.n / align_s if align_s > 0 else float("inf")
        return est

    def prepare(self, log: TrialLog, t0_ns: int) -> OrientationCheck:
        """What is decided once a trial from its first ``orientation.CHECK_SPAN_S`` (IMU samples of ``log``
        from the trial's first frame ``t0_ns``): whether the log's IMU orientation is used
        (``check_log_orientation``) and the accelerometer's vibration lines (``find_vibration_lines``). A
        streamed audit calls it before its first window with those seconds (``stream.estimate_windows``), so
        that nothing depends on the window size; otherwise the first window decides."""
        if self.orientation_check is None:
            requested = self.robot.config.imu.use_orientation
            imu = log.imu
            if imu is None:
                empty = np.empty((0, 3))
                self.orientation_check = check_log_orientation(
                    np.empty(0, np.int64), None, empty, empty, requested=requested
                )
                self.vibration = find_vibration_lines(np.empty(0, np.int64), empty, t0_ns, CHECK_SPAN_S)
            else:
                self.orientation_check = check_log_orientation(
                    imu.t_ns,
                    imu.orientation_xyzw,
                    imu.angular_velocity_imu,
                    imu.specific_force_imu,
                    requested=requested,
                    t0_ns=t0_ns,
                )
                self.vibration = find_vibration_lines(imu.t_ns, imu.specific_force_imu, t0_ns, CHECK_SPAN_S)
        return self.orientation_check

    def advance_aligned(self, aligned: AlignedTrial, commit_ns: int | None = None) -> Estimates:
        """The pipeline after alignment."""
        if self.orientation_check is None:  # aligned by the caller: its IMU samples at the frames
            self.orientation_check = check_log_orientation(
                aligned.t_ns,
                aligned.imu_orientation_xyzw,
                aligned.imu_angular_velocity_imu,
                aligned.imu_specific_force_imu,
                requested=self.robot.config.imu.use_orientation,
                t0_ns=aligned.t0_ns,
            )
            self.vibration = find_vibration_lines(
                aligned.t_ns, aligned.imu_specific_force_imu, aligned.t0_ns, CHECK_SPAN_S
            )
        if self.vibration is not None and self.vibration.any and aligned.n > 1:
            # The mount's vibration out of the accelerometer before anything uses it (vibration module).
            acc = notch_vibration(aligned.imu_specific_force_imu, self.vibration, aligned.sampling_clock()[1])
            aligned = replace(aligned, imu_specific_force_imu=acc)
        if commit_ns is not None and self.smoothing != "none":
            raise ValueError(
                "a streaming window needs smoothing 'none' (the smoothers run over whole intervals)"
            )
        fps: dict[str, float] = {}
        n = aligned.n

        def timed(stage: str, t0: float) -> None:
            dt = time.perf_counter() - t0
            fps[stage] = n / dt if dt > 0 else float("inf")

        t0 = time.perf_counter()
        kin_rel = compute_kinematics(
            aligned,
            self.robot,
            derivative_window_s=self.derivative_window_s,
            orientation=self.orientation,
            commit_ns=commit_ns,
            log_orientation=self.orientation_check.used,
        )
        timed("kinematics", t0)
        t0 = time.perf_counter()
        contact = self.contact.advance(kin_rel, commit_ns)
        kin = self.odometry.advance(kin_rel, contact.contact, commit_ns)
        timed("contact", t0)
        return self._solve(aligned, kin, contact, fps, timed)

    def _solve(
        self,
        aligned: AlignedTrial,
        kin: KinematicsResult,
        contact: ContactResult,
        fps: dict[str, float],
        timed: Callable[[str, float], None],
    ) -> Estimates:
        """Newton-Euler, QP (13), QP (20) and the sensors' side, once kinematics and contact are known."""
        config, model, method, smoothing = self.robot.config, self.model, self.method, self.smoothing
        n = aligned.n
        d = newton_euler_rhs(kin, model)
        gain = smoothing_gain(self.smoothing_cutoff_hz, aligned.sampling_clock()[1]) if n > 1 else 1.0
        if smoothing == "zero_lag":
            # Smooth what the data say (the total wrench), not each foot's share: the double-support split jumps
            # at every touchdown by construction, and smoothing the feet apart would break their sum.
            loaded = np.any(np.stack(list(contact.contact.values())), axis=0) & np.all(np.isfinite(d), axis=1)
            d = zero_lag_smooth(d, loaded, gain)
        t0 = time.perf_counter()
        res = solve_wrench_qp(
            self.wrench_qp,
            kin.com_world,
            {f: kin.sole[f].position_world for f in config.feet},
            {f: kin.sole[f].rotation_world for f in config.feet},
            d,
            contact.contact,
            method=method,
        )
        timed("wrench_qp", t0)
        wrench_sole = dict(res.wrench_sole)
        if smoothing == "kalman":  # the paper's: on the estimated forces, through the contact switches
            for f in config.feet:
                wrench_sole[f] = kalman_smooth(wrench_sole[f], gain)

        t0 = time.perf_counter()
        points: dict[str, F64] = {}
        point_status: dict[str, np.ndarray] = {}
        null: dict[str, F64] = {}
        for f, pqp in self.point_qps.items():
            pr = solve_point_qp(pqp, wrench_sole[f], contact.contact[f], method=method)
            points[f], point_status[f], null[f] = pr.normal_force, pr.status, pqp.null_space
        timed("point_qp", t0)

        min_fz = _COP_MIN_FZ_FRACTION * kin.total_mass_kg * abs(GRAVITY_WORLD[2])
        cop = {f: cop_from_wrench(wrench_sole[f], contact.contact[f], min_fz) for f in config.feet}

        placement = self.robot.sensor_in_sole
        ft = {s.name: ft_to_ground_wrench_sole(aligned, kin, s, placement[s.name]) for s in config.ft_sensors}
        valid = res.status != STATUS_NO_DATA
        phase = contact.phase
        left_obs = valid & ((phase == PHASE_LEFT) | (phase == PHASE_RIGHT) | (phase == PHASE_NONE))
        # Single support: the stance foot's wrench is determined and the swing foot's is known zero; in double
        # support (PHASE_DOUBLE) only the sum is observable, the split being set by W (NOTES.md).
        observable = {"left": left_obs, "right": left_obs.copy(), "sum": valid.copy()}

        feet = {
            f: FootEstimate(
                name=f,
                contact=contact.contact[f],
                wrench_sole=wrench_sole[f],
                cop_sole=cop[f],
                point_names=fc.point_names,
                point_normal_force=points[f],
                point_null_space=null[f],
                point_qp_status=point_status[f],
                observable=observable[f],
            )
            for f, fc in config.feet.items()
        }
        return Estimates(
            t_ns=aligned.t_ns,
            model=model,
            total_mass_kg=kin.total_mass_kg,
            phase=phase,
            feet=feet,
            com_world=kin.com_world,
            total_force_world=d[:, :3],
            total_moment_com_world=d[:, 3:],
            wrench_qp_status=res.status,
            wrench_qp_residual=res.residual,
            observable=observable,
            measured_ft_wrench_sole=ft,
            measured_ft_foot={s.name: s.foot for s in config.ft_sensors},
            measured_ft_raw={
                s.name: measured_reading(aligned.ft[s.name], s) for s in config.ft_sensors if s.name in ft
            },
            measured_pressure=dict(aligned.pressure),
            measured_pressure_foot={p.name: p.foot for p in config.pressure_sensors},
            measured_pressure_point_names=dict(aligned.pressure_point_names),
            kinematics=kin,
            frames_per_s=fps,
            orientation_check=self.orientation_check,
            vibration=self.vibration,
        )


def estimate(
    log: TrialLog,
    config: RobotConfig,
    model: str = DEFAULT_MODEL,
    *,
    allow_missing_joints: bool = False,
    **options: Any,
) -> Estimates:
    """Estimate every frame of a whole trial (``options``: ``Estimator``'s)."""
    estimator = Estimator(RobotModel.from_config(config), model, **options)
    return estimator.advance(log, allow_missing_joints=allow_missing_joints)


def estimate_aligned(
    aligned: AlignedTrial, config: RobotConfig, model: str = DEFAULT_MODEL, **options: Any
) -> Estimates:
    """``estimate`` of a trial already aligned."""
    return Estimator(RobotModel.from_config(config), model, **options).advance_aligned(aligned)


def newton_euler_rhs(kin: KinematicsResult, model: str) -> F64:
    """d (n, 6) of eq. (4): [m (c_dd - g); H_dot], world axes, moments about the CoM."""
    m = kin.total_mass_kg
    if model == "paper":
        # As printed: c_dd - g is the accelerometer's specific force in the world, H_dot = 0 (eq. (4)).
        return np.hstack([m * kin.specific_force_world, np.zeros((kin.n, 3))])
    if model == "centroidal":
        force = m * (kin.com_acceleration_world - GRAVITY_WORLD)
        return np.hstack([force, kin.angular_momentum_rate_world])
    raise ValueError(f"model must be one of {MODELS}, not {model!r}")


def cop_from_wrench(wrench_sole: F64, contact: np.ndarray, min_fz: float) -> F64:
    """CoP (n, 2) in the sole frame from a wrench about the sole origin: x = -M_y/F_z, y = M_x/F_z (eq. (14)
    in the sole's x-forward, z-up axes; the print's signs are those of its own foot frame). NaN without
    contact."""
    fz = wrench_sole[:, 2]
    ok = np.asarray(contact, dtype=bool) & (fz > min_fz)
    out = np.full((wrench_sole.shape[0], 2), np.nan)
    out[ok, 0] = -wrench_sole[ok, 4] / fz[ok]
    out[ok, 1] = wrench_sole[ok, 3] / fz[ok]
    return out


# A coefficient of the reading-to-sole map below this is a rounding of the URDF's angles (rpy 3.14159 leaves
# 2.7e-6), not a coupling: an unmeasured channel that large in N or N*m moves a sole component by far less than
# any floor. Above it the sole component needs that channel and is not formed (NaN).
_COUPLING_TOL = 1e-4


def ft_channel_map(x_sole_sensor: Any, sign: float) -> F64:
    """The (6, 6) linear map from an F/T reading (fx fy fz tx ty tz, sensor frame) to the ground's wrench on
    the foot at the sole (fx fy fz mx my mz): rotation into the sole and the lever arm of the sensor's origin.
    The foot's own weight and inertia add to it (``ft_foot_compensation_sole``)."""
    r = np.asarray(x_sole_sensor.rotation, dtype=np.float64)  # sensor axes in sole coordinates
    p = np.asarray(x_sole_sensor.translation, dtype=np.float64)  # sensor origin in sole coordinates
    px = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    a = np.zeros((6, 6))
    a[:3, :3] = r
    a[3:, 3:] = r
    a[3:, :3] = px @ r
    return sign * a


def sole_components_formed(x_sole_sensor: Any, sensor: FtSensorConfig) -> NDArray[np.bool_]:
    """(6,) which components of the sole wrench (fx fy fz mx my mz) the sensor's measured channels determine
    alone: those that need none of its unmeasured channels."""
    unmeasured = ~np.asarray(sensor.measured, dtype=bool)
    a = np.abs(ft_channel_map(x_sole_sensor, 1.0))
    return ~np.any(a[:, unmeasured] > _COUPLING_TOL, axis=1)


def measured_reading(raw: F64, sensor: FtSensorConfig) -> F64:
    """The reading with the channels the sensor does not measure NaN: what the message holds there (zeros,
    NaN, garbage) is never used."""
    if all(sensor.measured):
        return raw
    out = np.array(raw, dtype=np.float64, copy=True)
    out[:, ~np.asarray(sensor.measured, dtype=bool)] = np.nan
    return out


def ft_to_ground_wrench_sole(
    aligned: AlignedTrial, kin: KinematicsResult, sensor: FtSensorConfig, x_sole_sensor: Any = None
) -> F64:
    """The ground's wrench on the foot (n, 6), sole frame about the sole origin, from an ankle F/T reading.

    The sensor measures the wrench between leg and foot; the ground's differs from it by the foot's weight and
    inertia (the rigid body below the sensor, kinematics.BodyBelowSensor). Newton-Euler of that body (world):
        F_ground = m (a_c - g) - F_leg,   M_ground(c) = L_dot(c) - M_leg(c),
    with the leg's wrench on the foot ``-sign * reading`` (sign +1: the reading is the foot's wrench on the
    leg), moved from the sensor origin to the foot's CoM; the result is moved to the sole origin and rotated
    into the sole frame. Ignoring the foot (m = 0) would read as a bias of m g (~20 N for a 2 kg foot) on a
    healthy sensor.

    A sensor that measures only some channels (``sensor.channels``) forms the components its channels
    determine; the others, which would need an unmeasured channel, are NaN (``x_sole_sensor``, the sensor's
    placement in its sole, ``RobotModel.sensor_in_sole``, says which: required then).
    """
    raw = aligned.ft[sensor.name]
    if all(sensor.measured):
        return _ground_wrench_sole(raw, kin, sensor)
    if x_sole_sensor is None:
        raise ValueError(f"{sensor.name} measures {sensor.channels} only: give its placement in the sole")
    unmeasured = ~np.asarray(sensor.measured, dtype=bool)
    known = np.array(raw, dtype=np.float64, copy=True)
    known[:, unmeasured] = 0.0  # contributes nothing to the components kept below
    out = _ground_wrench_sole(known, kin, sensor)
    out[:, ~sole_components_formed(x_sole_sensor, sensor)] = np.nan
    return out


def ft_foot_compensation_sole(kin: KinematicsResult, sensor: FtSensorConfig) -> F64:
    """(n, 6) the part of the sole wrench that the reading does not explain: the foot's weight and inertia
    below the sensor (zero for a reading that already is the sole wrench). Sole wrench = ``ft_channel_map``
    @ reading + this, so a healthy sensor reads ``ft_channel_map^-1 (estimate - this)``."""
    n = kin.sole[sensor.foot].position_world.shape[0]
    if sensor.kind == "sole_wrench":
        return np.zeros((n, 6))
    return _ground_wrench_sole(np.zeros((n, 6)), kin, sensor)


def _ground_wrench_sole(raw: F64, kin: KinematicsResult, sensor: FtSensorConfig) -> F64:
    frame = kin.ft_frame[sensor.name]
    sole = kin.sole[sensor.foot]
    rt = np.transpose(sole.rotation_world, (0, 2, 1))
    if sensor.kind == "sole_wrench":
        # The robot already turned its F/T reading into the contact wrench (iCub's /wrench/*_sole): no foot to
        # compensate, only a change of frame from the reading's frame to the sole about the sole origin.
        f_w = np.einsum("nij,nj->ni", frame.rotation_world, sensor.sign * raw[:, :3])
        m_w = np.einsum("nij,nj->ni", frame.rotation_world, sensor.sign * raw[:, 3:])
        m_w = m_w + cross3(frame.position_world - sole.position_world, f_w)
        return np.hstack([np.einsum("nij,nj->ni", rt, f_w), np.einsum("nij,nj->ni", rt, m_w)])
    body = kin.below_ft[sensor.name]
    leg_on_foot = -sensor.sign * raw
    f_leg = np.einsum("nij,nj->ni", frame.rotation_world, leg_on_foot[:, :3])
    m_leg_s = np.einsum("nij,nj->ni", frame.rotation_world, leg_on_foot[:, 3:])
    c = body.com_position_world
    m_leg_c = m_leg_s + cross3(frame.position_world - c, f_leg)
    f_ground = body.mass_kg * (body.com_acceleration_world - GRAVITY_WORLD) - f_leg
    m_ground_c = body.angular_momentum_rate_world - m_leg_c
    m_ground_sole = m_ground_c + cross3(c - sole.position_world, f_ground)
    out = np.empty((raw.shape[0], 6))
    # R^T x as "nji" on the rotations themselves: the same sums as "nij" on their transposed view, faster.
    out[:, :3] = np.einsum("nji,nj->ni", sole.rotation_world, f_ground)
    out[:, 3:] = np.einsum("nji,nj->ni", sole.rotation_world, m_ground_sole)
    return out


def to_dataframe(est: Estimates, config: RobotConfig | None = None) -> pd.DataFrame:
    """The estimates as a table with exactly the simulator's truth parquet columns: t_ns; per foot (left,
    right) contact, fx fy fz mx my mz, cop_x cop_y, <point>.fz; then com.x com.y com.z. Point names are the
    configuration's (``config``, when given, must be the one the estimates were made with)."""
    import pandas as pd  # here: 0.3 s to import, and an audit writes its table without it

    return pd.DataFrame(estimate_columns(est, config))


def estimate_columns(est: Estimates, config: RobotConfig | None = None) -> dict[str, np.ndarray]:
    """``to_dataframe``'s columns, in its order, as arrays (for writing Parquet without pandas)."""
    cols: dict[str, np.ndarray] = {"t_ns": est.t_ns.astype(np.int64)}
    for foot in ("left", "right"):
        fe = est.feet[foot]
        names = fe.point_names if config is None else config.feet[foot].point_names
        cols[f"{foot}.contact"] = fe.contact.astype(bool)
        for i, name in enumerate(WRENCH_COLUMNS):
            cols[f"{foot}.{name}"] = fe.wrench_sole[:, i]
        cols[f"{foot}.cop_x"] = fe.cop_sole[:, 0]
        cols[f"{foot}.cop_y"] = fe.cop_sole[:, 1]
        for i, p in enumerate(names):
            cols[f"{foot}.{p}.fz"] = fe.point_normal_force[:, i]
    for i, axis in enumerate("xyz"):
        cols[f"com.{axis}"] = est.com_world[:, i]
    return cols
