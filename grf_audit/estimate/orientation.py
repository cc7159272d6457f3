"""The IMU's orientation when the log has no estimate: a complementary filter, advanced window by window."""

from __future__ import annotations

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
