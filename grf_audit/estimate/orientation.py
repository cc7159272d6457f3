"""The IMU's orientation when the log has no estimate: a complementary filter, advanced window by window; and
the check of a log's own orientation estimate against the accelerometer's gravity (``check_log_orientation``),
which decides whether the kinematics may use it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from grf_audit.estimate.advance import Committed
from grf_audit.types import F64, I64

GRAVITY_M_S2 = 9.81  # MuJoCo's default and the simulator's
DEFAULT_TILT_TIME_CONSTANT_S = 1.0  # how slowly the accelerometer corrects the gyro


class OrientationFilter:
    """IMU orientation in a gravity-aligned world: gyro integration corrected towards the accelerometer's
    "up" with time constant ``time_constant_s`` (only while |f| is within 20 % of g, i.e. not during
    impacts). Initialised from the data (the mean accelerometer direction of the first 0.2 s), so there is no
    start-up transient (NOTES.md erratum 8). Yaw starts at 0 and follows the gyro; it does not matter for the
    estimate (every constraint is in a sole frame, and Newton-Euler is rotation-invariant)."""

    def __init__(self, time_constant_s: float = DEFAULT_TILT_TIME_CONSTANT_S) -> None:
        self.time_constant_s = time_constant_s
        self.committed = Committed()  # state: (R world <- imu, time and gyro of the last sample used)

    def advance(
        self, t_ns: I64, t: F64, gyro_imu: F64, acc_imu: F64, valid: np.ndarray, commit_ns: int | None = None
    ) -> F64:
        """(n, 3, 3) world <- IMU at a window's frames (NaN where not valid or before the first valid frame);
        ``t``: the trial's sampling clock (s); frames before ``commit_ns`` are committed (``advance``)."""
        n = t.shape[0]
        out = np.full((n, 3, 3), np.nan)
        k0 = self.committed.resume(t_ns, {"r": out})
        end = self.committed.end(t_ns, commit_ns)
        idx = np.flatnonzero(valid[k0:]) + k0
        state = self.committed.state
        pending = True  # the state before frame ``end`` is still to be taken
        if state is None:
            if idx.size == 0:
                self.committed.commit(t_ns, {"r": out}, end, None)
                return out
            first = idx[t[idx] <= t[idx[0]] + 0.2]
            up = acc_imu[first].mean(axis=0)
            r = _rotation_taking(up / np.linalg.norm(up), np.array([0.0, 0.0, 1.0]))  # world <- imu
            out[idx[0]] = r
            pending = idx[0] < end  # else: not started before ``end``, the next window starts afresh
            state = (r, float(t[idx[0]]), gyro_imu[idx[0]])
            idx = idx[1:]
        at_end = None
        r, t_prev, w_prev = state
        for k in idx:
            if pending and k >= end:
                at_end, pending = (r, t_prev, w_prev), False
            dt = t[k] - t_prev
            w = 0.5 * (gyro_imu[k] + w_prev)
            r = r @ Rotation.from_rotvec(w * dt).as_matrix()
            f = acc_imu[k]
            nf = float(np.linalg.norm(f))
            if abs(nf - GRAVITY_M_S2) < 0.2 * GRAVITY_M_S2:
                u_meas = f / nf
                u_pred = r[2, :]  # world z in the IMU frame: R^T e_z
                theta = min(dt / self.time_constant_s, 1.0) * np.cross(u_meas, u_pred)
                r = r @ Rotation.from_rotvec(theta).as_matrix()
            u, _, vt = np.linalg.svd(r)  # keep it a rotation
            r = u @ vt
            out[k] = r
            t_prev, w_prev = float(t[k]), gyro_imu[k]
        self.committed.commit(t_ns, {"r": out}, end, (r, t_prev, w_prev) if pending else at_end)
        return out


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


# The check of a log's own orientation estimate against gravity (``check_log_orientation``).
CHECK_SPAN_S = 20.0  # decided on the trial's first 20 s (the streamed audit's first window holds them)
CHECK_AVERAGE_S = 4.0  # both gravity directions averaged over this (zero-phase, quiet frames only)
CHECK_MAX_RATE_RAD_S = 0.5  # quiet: the IMU turns slower than this ...
CHECK_FORCE_TOLERANCE = 0.1  # ... and its specific force is within 10 % of g (no impact, no free fall)
CHECK_MIN_QUIET_S = 1.0  # fewer quiet samples than this many seconds' worth: not checked, used as configured
TILT_TOLERANCE_DEG = 2.0  # median disagreement above which the log's orientation is not used (and twice it
# at the 95th percentile): module notes at ``check_log_orientation``


@dataclass(frozen=True)
class OrientationCheck:
    """The log's IMU orientation against the accelerometer's gravity, and whether the kinematics use it."""

    requested: bool  # the configuration's imu.use_orientation
    available: bool  # the log's IMU carries an orientation
    checked: bool  # enough quiet frames to compare (else the configuration is followed unchecked)
    used: bool  # the kinematics take the log's orientation (else: the complementary filter's)
    quiet_frames: int  # IMU samples compared
    span_s: float  # the part of the trial read, from its first frame
    tilt_median_deg: float | None  # gravity direction: log orientation vs accelerometer, deg
    tilt_p95_deg: float | None
    tolerance_deg: float  # on the median; the 95th percentile's is twice it
    text: str

    def to_json(self) -> dict[str, Any]:
        def r(x: float | None) -> float | None:
            return None if x is None else round(float(x), 3)

        return {
            "source": "log" if self.used else "estimated",
            "requested": self.requested,
            "available": self.available,
            "checked": self.checked,
            "used": self.used,
            "quiet_frames": self.quiet_frames,
            "span_s": round(self.span_s, 3),
            "tilt_median_deg": r(self.tilt_median_deg),
            "tilt_p95_deg": r(self.tilt_p95_deg),
            "tolerance_deg": self.tolerance_deg,
            "text": self.text,
        }


def check_log_orientation(
    t_ns: I64,
    orientation_xyzw: F64 | None,
    gyro_imu: F64,
    acc_imu: F64,
    *,
    requested: bool,
    t0_ns: int | None = None,
    span_s: float = CHECK_SPAN_S,
    tolerance_deg: float = TILT_TOLERANCE_DEG,
) -> OrientationCheck:
    """Whether a log's orientation estimate is fit to use: over the quiet IMU samples (turning slower than
    ``CHECK_MAX_RATE_RAD_S``, specific force within ``CHECK_FORCE_TOLERANCE`` of g) of the trial's first
    ``span_s`` (from ``t0_ns``, the trial's first frame; default the first sample), the world's "up" in the IMU
    frame by the log's orientation (``R^T e_z``) against the accelerometer's direction, both averaged over
    ``CHECK_AVERAGE_S`` around each sample; the tilt between them, median and 95th percentile.

    The averaging is what makes a walking trial checkable: sample by sample the accelerometer leans with the
    body's own acceleration (5-10 deg on the simulated walks, whatever the orientation's quality), and its
    mean over a few strides is gravity. Measured so, a correct orientation reads 0.5 deg median, 1.1-1.3 deg
    at the 95th percentile on the simulator's walks (ideal, real and icub profiles). Tolerance: a working
    orientation filter is good to about 1 deg in tilt; 2 deg is twice that, and a tilt error puts
    m g sin(theta) into the horizontal total force, 3.5 % of the weight at 2 deg, just below the stance trust
    floor on shear (4 %): more would raise shear findings from the orientation alone. Above the tolerance
    (median, or twice it at the 95th percentile: an orientation that is right only part of the time), the
    log's orientation is not used for the trial. Samples are taken in stamp order, the last of duplicated
    stamps winning (as ``align`` does), so the check of a streamed trial, read from its store, is the same."""
    quat = orientation_xyzw
    if quat is None or t_ns.shape[0] == 0:
        return _unchecked(requested, False, 0, 0.0, tolerance_deg, "the log's IMU has no orientation")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    order = np.argsort(t_ns, kind="stable")
    ts = t_ns[order]
    last = np.ones(ts.shape[0], dtype=bool)
    last[:-1] = ts[1:] != ts[:-1]
    order, ts = order[last], ts[last]
    t0 = int(ts[0]) if t0_ns is None else int(t0_ns)
    inside = (ts >= t0) & (ts < t0 + int(round(span_s * 1e9)))
    rows = order[inside]
    t = (ts[inside] - t0).astype(np.float64) * 1e-9
    read_s = float(t[-1]) if t.size else 0.0
    q = np.asarray(quat, dtype=np.float64)[rows]
    f = np.asarray(acc_imu, dtype=np.float64)[rows]
    w = np.asarray(gyro_imu, dtype=np.float64)[rows]
    qn = np.sqrt(np.einsum("ij,ij->i", q, q))
    nf = np.sqrt(np.einsum("ij,ij->i", f, f))
    with np.errstate(invalid="ignore"):
        quiet = (
            np.isfinite(qn)
            & (qn > 0.5)
            & np.all(np.isfinite(f), axis=1)
            & np.all(np.isfinite(w), axis=1)
            & (np.sqrt(np.einsum("ij,ij->i", w, w)) < CHECK_MAX_RATE_RAD_S)
            & (np.abs(nf - GRAVITY_M_S2) < CHECK_FORCE_TOLERANCE * GRAVITY_M_S2)
        )
    k = int(quiet.sum())
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    if k < 2 or k * period < CHECK_MIN_QUIET_S:
        text = (
            f"too few quiet IMU samples in the first {read_s:.1f} s to check the log's orientation "
            f"({k * period:.2f} s of {CHECK_MIN_QUIET_S:g} s)"
        )
        text += ": used as configured" if requested else ""
        return _unchecked(requested, True, k, read_s, tolerance_deg, text)
    tq = t[quiet]
    up_log = Rotation.from_quat(q[quiet] / qn[quiet, None]).as_matrix()[:, 2, :]  # R^T e_z, IMU axes
    up_acc = f[quiet] / nf[quiet, None]  # at rest the accelerometer reads +g along "up"
    lo = np.searchsorted(tq, tq - 0.5 * CHECK_AVERAGE_S, side="left")
    hi = np.searchsorted(tq, tq + 0.5 * CHECK_AVERAGE_S, side="right")
    a = _window_sums(up_log, lo, hi)
    b = _window_sums(up_acc, lo, hi)
    cos = np.einsum("ij,ij->i", a, b) / (
        np.sqrt(np.einsum("ij,ij->i", a, a)) * np.sqrt(np.einsum("ij,ij->i", b, b))
    )
    tilt = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    med, p95 = float(np.median(tilt)), float(np.percentile(tilt, 95))
    ok = med <= tolerance_deg and p95 <= 2.0 * tolerance_deg
    figure = (
        f"the log's orientation and the accelerometer disagree on gravity by {med:.2f} deg (median; "
        f"95th percentile {p95:.2f} deg) over {k} quiet IMU samples of the first {read_s:.1f} s"
    )
    if not requested:
        text = f"{figure}; not used (imu.use_orientation is false): orientation estimated from gyro and accelerometer"
    elif ok:
        text = f"{figure}, within {tolerance_deg:g} deg: used"
    else:
        text = (
            f"{figure}, beyond {tolerance_deg:g} deg (or {2 * tolerance_deg:g} deg at the 95th percentile): "
            "not used for this trial, orientation estimated from gyro and accelerometer instead (check the "
            "IMU mount, the quaternion's order, xyzw or wxyz, and the robot's orientation filter)"
        )
    return OrientationCheck(
        requested=requested,
        available=True,
        checked=True,
        used=requested and ok,
        quiet_frames=k,
        span_s=read_s,
        tilt_median_deg=med,
        tilt_p95_deg=p95,
        tolerance_deg=tolerance_deg,
        text=text,
    )


def _window_sums(x: F64, lo: np.ndarray, hi: np.ndarray) -> F64:
    """Sums of the rows [lo[i], hi[i]) of x (n, 3), for every i (from cumulative sums)."""
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    return c[hi] - c[lo]


def _unchecked(
    requested: bool, available: bool, k: int, span_s: float, tolerance_deg: float, text: str
) -> OrientationCheck:
    return OrientationCheck(
        requested=requested,
        available=available,
        checked=False,
        used=requested and available,
        quiet_frames=k,
        span_s=span_s,
        tilt_median_deg=None,
        tilt_p95_deg=None,
        tolerance_deg=tolerance_deg,
        text=text,
    )
