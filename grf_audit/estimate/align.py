"""Stage 2 of the pipeline: put every stream of a trial on one timeline, the joint-state stamps.

The estimator works frame by frame on synchronous samples: joint positions and velocities (URDF order), the
IMU (interpolated: linear for vectors, normalised lerp for the orientation quaternion), and the sensors being
audited (F/T wrenches and foot pressures, resampled linearly). The other streams are taken at the encoders'
sampling instants, the regularised clock behind the joint-state stamps (``sample_instants``): the stamps
themselves on a steady clock. A sensor sample is NaN where its stream has a
gap longer than a few of its periods or where the timeline runs outside its span: an audit must not invent
data a sensor never sent.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from grf_audit.errors import ConfigError, InputError
from grf_audit.numerics import regular_sample_times
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.model import RobotModel
from grf_audit.robot.tree_kinematics import row_norms
from grf_audit.types import F64, I64, TrialLog

# A stream counts as interrupted where two consecutive samples are more than this many median periods apart.
MAX_GAP_PERIODS = 3.0


@dataclass(frozen=True)
class AlignedTrial:
    """All streams of one trial sampled at the joint-state stamps ``t_ns`` (n frames)."""

    t_ns: I64  # (n,) the timeline: joint_states stamps, strictly increasing
    joint_names: tuple[str, ...]  # URDF names of the moving joints, columns of q_joints / dq_joints
    q_joints: F64  # (n, j) rad (m for prismatic joints)
    dq_joints: F64  # (n, j) rad/s
    joint_velocity_source: str  # "log" | "finite_difference" | "mixed" (per joint: log where finite)
    imu_angular_velocity_imu: F64  # (n, 3) rad/s, IMU frame; NaN outside the IMU stream
    imu_specific_force_imu: F64  # (n, 3) m/s², IMU frame (a - g)
    imu_orientation_xyzw: F64 | None  # (n, 4) IMU frame in the world, None when the log has none
    ft: dict[str, F64]  # sensor name -> (n, 6) fx fy fz tx ty tz, raw reading in its sensor frame
    pressure: dict[str, F64]  # sensor name -> (n, k) N per contact point
    pressure_point_names: dict[str, tuple[str, ...]]  # sensor name -> columns of ``pressure``
    missing_topics: tuple[str, ...] = ()  # configured sensor topics the log lacks (all-NaN above)
    missing_joints: tuple[str, ...] = ()  # URDF joints the log lacks, held at 0 (allow_missing_joints=True)
    source: str = ""  # the log's path, for error messages
    notes: tuple[str, ...] = field(default_factory=tuple)
    # The trial's clock (``TrialClock``): a window of a streaming audit shares the whole trial's. None (an
    # AlignedTrial made by hand): derived from ``t_ns`` alone.
    clock: TrialClock | None = None

    @property
    def n(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t0_ns(self) -> int:
        return int(self.t_ns[0]) if self.clock is None else self.clock.t0_ns

    @property
    def t_s(self) -> F64:
        """Seconds from the trial's first frame (float64 keeps ns precision over days)."""
        return _seconds(self.t_ns, np.int64(self.t0_ns))

    def sampling_clock(self) -> tuple[F64, float]:
        """The frames' regularised sampling times (s from ``t0_ns``) and the nominal step (s): what derivatives
        are taken against (``grf_audit.numerics.regular_sample_times``)."""

        if self.clock is None:
            t = regular_sample_times(self.t_s)
            return t, float(np.median(np.diff(t))) if t.shape[0] > 1 else 1e-3
        k = np.searchsorted(self.clock.frame_t_ns, self.t_ns)
        return self.clock.regular_s[k], self.clock.period_s


@dataclass(frozen=True)
class TrialClock:
    """What every window of a trial must share with the whole trial for its frames to come out exactly as a
    whole-trial run computes them: the time origin, the regularised sampling clock of the timeline and its
    nominal step, and each stream's nominal period (what counts as a gap)."""

    t0_ns: int
    frame_t_ns: I64  # (n,) the whole timeline: sorted, distinct joint-state stamps
    regular_s: F64  # (n,) its regularised sampling times, s from t0_ns
    period_s: float  # median step of regular_s
    stream_period_ns: dict[str, float]  # topic -> median spacing of its stamps

    @classmethod
    def of(cls, frame_t_ns: I64, stream_stamps: dict[str, I64]) -> TrialClock:
        """The clock of a trial from its timeline and its streams' sorted stamps."""
        return cls.with_periods(frame_t_ns, {t: nominal_period_ns(ts) for t, ts in stream_stamps.items()})

    @classmethod
    def with_periods(cls, frame_t_ns: I64, stream_period_ns: dict[str, float]) -> TrialClock:
        """The clock of a trial from its timeline and its streams' ``nominal_period_ns`` (a caller that reads
        the streams one at a time computes those in turn)."""

        t0 = int(frame_t_ns[0])
        regular = regular_sample_times(_seconds(frame_t_ns, np.int64(t0)))
        period = float(np.median(np.diff(regular))) if regular.shape[0] > 1 else 1e-3
        return cls(t0, frame_t_ns, regular, period, dict(stream_period_ns))


def nominal_period_ns(sorted_stamps_ns: I64) -> float:
    """A stream's nominal period: the median spacing of its distinct sorted stamps (0 with fewer than two)."""
    return _median_step(distinct_sorted(sorted_stamps_ns))


def distinct_sorted(ts: I64) -> I64:
    """The distinct values of a sorted array (np.unique without its sort)."""
    if ts.shape[0] < 2:
        return ts
    keep = np.ones(ts.shape[0], dtype=bool)
    keep[1:] = ts[1:] != ts[:-1]
    return ts[keep]


def _median_step(ts: I64) -> float:
    return float(np.median(np.diff(ts))) if ts.shape[0] > 1 else 0.0


def trial_clock(log: TrialLog) -> TrialClock:
    """The clock of a whole trial read into memory."""
    if log.joints is None or log.joints.t_ns.shape[0] == 0:
        raise InputError(log.path, "no joint states: the audit's timeline is the joint-state stamps")
    stamps = {s.topic: np.sort(s.t_ns) for s in _streams(log)}
    return TrialClock.of(np.unique(log.joints.t_ns), stamps)


def _streams(log: TrialLog) -> list:
    out: list = [s for s in (log.imu, log.joints) if s is not None]
    return out + list(log.wrenches.values()) + list(log.pressures.values())


def align(
    log: TrialLog,
    robot: RobotModel,
    *,
    allow_missing_joints: bool = False,
    clock: TrialClock | None = None,
) -> AlignedTrial:
    """Resample a trial onto its joint-state stamps and map joint names to the URDF.

    URDF joints absent from the log raise ConfigError (naming them and the log's names), unless
    ``allow_missing_joints``: then they are held at 0 rad and listed in ``missing_joints`` (e.g. the wrists of
    a humanoid whose log only carries legs, arms and torso: they barely move the CoM).
    """
    config = robot.config
    if log.joints is None:
        raise InputError(
            log.path, f"no joint states (topic {config.joint_topic!r}): cannot compute kinematics"
        )
    if log.imu is None:
        raise InputError(
            log.path, f"no IMU stream (topic {config.imu.topic!r}): cannot estimate contact forces"
        )
    js = log.joints
    t_ns, order = _timeline(js.t_ns, log.path, js.topic)
    if clock is None:
        if t_ns.shape[0] < 3:
            raise InputError(
                log.path, f"{js.topic}: {t_ns.shape[0]} joint-state samples, at least 3 are needed"
            )
        clock = trial_clock(log)
    t0 = np.int64(clock.t0_ns)
    t = _seconds(t_ns, t0)
    periods = clock.stream_period_ns
    # The other streams are taken at the encoders' sampling instants (the regularised clock behind jittered
    # joint-state stamps), not at the stamps themselves: ``sample_instants``.
    ts = sample_instants(t_ns, t, clock)

    names, q, dq, vel_source, missing = _map_joints(
        log, config, robot.moving_joints, order, t, allow_missing_joints
    )

    imu = log.imu
    it_ns, iorder = _timeline(imu.t_ns, log.path, imu.topic, allow_empty=True)
    ti = _seconds(it_ns, t0)
    ip = periods.get(imu.topic, 0.0)
    gyro = _resample(ti, imu.angular_velocity_imu[iorder], ts, ip)
    acc = _resample(ti, imu.specific_force_imu[iorder], ts, ip)
    quat = None
    if imu.orientation_xyzw is not None:
        quat = _resample_quaternion(ti, imu.orientation_xyzw[iorder], ts, ip)

    missing_topics: list[str] = []
    ft: dict[str, F64] = {}
    for s in config.ft_sensors:
        w = log.wrenches.get(s.topic)
        if w is None:
            missing_topics.append(s.topic)
            ft[s.name] = np.full((t.shape[0], 6), np.nan)
            continue
        wt_ns, worder = _timeline(w.t_ns, log.path, w.topic, allow_empty=True)
        vals = np.hstack([w.force_sensor, w.torque_sensor])[worder]
        ft[s.name] = _resample(_seconds(wt_ns, t0), vals, ts, periods.get(w.topic, 0.0))
    pressure: dict[str, F64] = {}
    pnames: dict[str, tuple[str, ...]] = {}
    for p in config.pressure_sensors:
        ps = log.pressures.get(p.topic)
        foot_points = config.feet[p.foot].point_names
        if ps is None:
            missing_topics.append(p.topic)
            pressure[p.name] = np.full((t.shape[0], len(foot_points)), np.nan)
            pnames[p.name] = foot_points
            continue
        pt_ns, porder = _timeline(ps.t_ns, log.path, ps.topic, allow_empty=True)
        vals = ps.normal_force[porder]
        cols = ps.point_names
        if set(cols) == set(foot_points) and len(cols) == len(foot_points):
            # Same cells as the foot's contact points: put them in the configuration's order.
            idx = [cols.index(n) for n in foot_points]
            vals, cols = vals[:, idx], foot_points
        pressure[p.name] = _resample(_seconds(pt_ns, t0), vals, ts, periods.get(ps.topic, 0.0))
        pnames[p.name] = tuple(cols)

    return AlignedTrial(
        t_ns=t_ns,
        joint_names=names,
        q_joints=q,
        dq_joints=dq,
        joint_velocity_source=vel_source,
        imu_angular_velocity_imu=gyro,
        imu_specific_force_imu=acc,
        imu_orientation_xyzw=quat,
        ft=ft,
        pressure=pressure,
        pressure_point_names=pnames,
        missing_topics=tuple(missing_topics),
        missing_joints=missing,
        source=log.path,
        clock=clock,
    )


def sample_instants(t_ns: I64, t: F64, clock: TrialClock) -> F64:
    """The instants (s from the trial's origin) the encoders sampled the frames ``t_ns`` (``t``: their stamps in
    s): the trial's regularised sampling clock there. A robot stamps its joint states when they arrive
    (iCub: 0.2-27 ms apart around a steady 10.1 ms), not when they were sampled; taking the IMU and the force
    sensors at the stamps pairs each encoder sample with an IMU sample up to a jitter away (at 1 ms and
    10-50 Hz of vibration, an error of the vibration's size times 2 pi f 1 ms). On a steady clock (a simulator,
    a hardware-timed bus) the stamps are returned as they are, bit for bit."""
    k = np.searchsorted(clock.frame_t_ns, t_ns)
    reg = clock.regular_s[np.minimum(k, clock.regular_s.shape[0] - 1)]
    if reg.shape != t.shape or np.max(np.abs(reg - t), initial=0.0) < STEADY_CLOCK_S:
        return t
    return reg


STEADY_CLOCK_S = 1e-6  # stamps within this of the regularised clock are its own (rounding of a line fit)


def _map_joints(
    log: TrialLog,
    config: RobotConfig,
    urdf_names: tuple[str, ...],
    order: I64 | slice,
    t: F64,
    allow_missing: bool,
) -> tuple[tuple[str, ...], F64, F64, str, tuple[str, ...]]:
    js = log.joints
    assert js is not None
    mapped = [config.joint_map.get(n, n) for n in js.names]
    col: dict[str, int] = {}
    for i, n in enumerate(mapped):
        col.setdefault(n, i)  # a duplicated name: the first column wins
    missing = tuple(n for n in urdf_names if n not in col)
    if missing and not allow_missing:
        raise ConfigError(
            config.source,
            f"joints {list(missing)} of the URDF are not in {js.topic} of {log.path}; the log names "
            f"(after joint_map) are {mapped}; URDF joints are {list(urdf_names)}",
        )
    n = t.shape[0]
    # One gather of the columns the URDF uses, rows in timeline order.
    have = [j for j, name in enumerate(urdf_names) if name in col]
    src = [col[urdf_names[j]] for j in have]

    def columns(a: F64) -> F64:
        a = np.asarray(a, dtype=np.float64)
        if isinstance(order, np.ndarray):
            a = np.take(a, order, axis=0)
        out = np.take(a, src, axis=1)
        if len(have) == len(urdf_names):
            return out
        full = np.zeros((n, len(urdf_names)))
        full[:, have] = out
        return full

    q = columns(js.position)
    vel_ok = np.zeros(len(urdf_names), dtype=bool)  # read at the columns in ``have`` only
    if js.velocity is not None and have:
        dq = columns(js.velocity)
        vel_ok = np.asarray(np.isfinite(dq).all(axis=0), dtype=bool)
    else:
        dq = np.zeros((n, len(urdf_names)))
    used_log = used_fd = False
    for j in have:
        if vel_ok[j]:
            used_log = True
        else:
            # Central differences on the (possibly uneven) stamps: second order inside, first at the ends.
            dq[:, j] = np.gradient(q[:, j], t)
            used_fd = True
    if not np.all(np.isfinite(q)):
        bad = [urdf_names[j] for j in range(q.shape[1]) if not np.all(np.isfinite(q[:, j]))]
        raise InputError(log.path, f"{js.topic}: non-finite joint positions for {bad}")
    source = "mixed" if used_log and used_fd else ("log" if used_log else "finite_difference")
    return urdf_names, q, dq, source, missing


def _timeline(t_ns: I64, path: str, topic: str, allow_empty: bool = False) -> tuple[I64, I64 | slice]:
    """Sorted, duplicate-free stamps of a stream and the row order giving them (last duplicate wins): rows
    to take, or ``slice(None)`` when the stamps already are strictly increasing (the usual case: no copy). A
    window of a streaming audit may hold no sample of a stream (``allow_empty``): its frames are NaN."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if t_ns.ndim != 1 or (t_ns.shape[0] == 0 and not allow_empty):
        raise InputError(path, f"{topic}: no samples")
    if t_ns.shape[0] < 2 or bool(np.all(t_ns[1:] > t_ns[:-1])):
        return t_ns, slice(None)
    order = np.argsort(t_ns, kind="stable")
    ts = t_ns[order]
    keep = np.ones(ts.shape[0], dtype=bool)
    keep[:-1] = ts[1:] != ts[:-1]
    return ts[keep], order[keep]


def _seconds(t_ns: I64, t0_ns: np.int64) -> F64:
    return (t_ns - t0_ns).astype(np.float64) * 1e-9


def _gap_mask(ts: F64, t: F64, period_ns: float) -> np.ndarray:
    """True where ``t`` lies inside the stream's span and not inside one of its gaps (steps of more than
    MAX_GAP_PERIODS of the stream's nominal period ``period_ns``, the whole trial's median). The span reaches
    half a period beyond the first and last samples (where the nearest sample stands for the stream, as a
    sample does for the half period around it): a frame's sampling instant may fall a few milliseconds before
    the IMU's first stamp when the joint-state stamps jitter (``sample_instants``)."""
    if ts.shape[0] == 0:
        return np.zeros(t.shape[0], dtype=bool)
    half = 0.5 * period_ns * 1e-9
    inside = (t >= ts[0] - half) & (t <= ts[-1] + half)
    if ts.shape[0] < 2:
        return inside & (t == ts[0])
    dt = np.diff(ts)
    gaps = np.flatnonzero(dt > MAX_GAP_PERIODS * period_ns * 1e-9)
    if gaps.size:
        k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
        in_gap = np.isin(k, gaps) & (t > ts[k]) & (t < ts[k + 1])
        inside &= ~in_gap
    return inside


def _resample(ts: F64, values: F64, t: F64, period_ns: float) -> F64:
    """Linear interpolation of the columns of ``values`` (m, c) from ``ts`` onto ``t``; NaN if unsupported."""
    values = np.asarray(values, dtype=np.float64)
    if ts.shape == t.shape and np.array_equal(ts, t):
        # Sampled at the timeline's stamps (a simulator, a robot that stamps all sensors with one clock):
        # np.interp returns the samples themselves there, and no frame is outside the span or in a gap.
        return np.array(values, dtype=np.float64, order="C", copy=True)
    ok = _gap_mask(ts, t, period_ns)
    if ts.shape[0] == 1:
        out = np.full((t.shape[0], values.shape[1]), np.nan)
        out[ok] = values[0]
        return out
    # Column by column on contiguous copies (np.interp copies a strided column itself), the frames outside
    # the stream's support chosen once.
    every = bool(ok.all())
    tt = t if every else t[ok]
    cols = np.ascontiguousarray(values.T)
    out_t = np.full((values.shape[1], t.shape[0]), np.nan)
    for c in range(values.shape[1]):
        if every:
            out_t[c] = np.interp(tt, ts, cols[c])
        else:
            out_t[c, ok] = np.interp(tt, ts, cols[c])
    return np.ascontiguousarray(out_t.T)


def _resample_quaternion(ts: F64, quat_xyzw: F64, t: F64, period_ns: float) -> F64:
    """Normalised lerp between neighbouring samples after making the sequence sign-continuous.

    q and -q are the same rotation; flipping each sample into the hemisphere of its predecessor makes linear
    interpolation follow the short arc. Between samples 1 ms apart nlerp and slerp differ by far less than the
    IMU's own noise.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64).copy()
    norms = row_norms(q)
    if np.any(~np.isfinite(norms)) or np.any(norms < 1e-6):
        q[~(norms >= 1e-6)] = np.nan
    q /= norms[:, None]
    flips = np.ones(q.shape[0])
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    flips[1:] = np.cumprod(np.where(dots < 0, -1.0, 1.0))
    q *= flips[:, None]
    out = _resample(ts, q, t, period_ns)
    return out / row_norms(out)[:, None]
