"""Leg odometry: the base's position from the feet in contact (a foot on the ground does not move), advanced
window by window."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from grf_audit.estimate.advance import Committed
from grf_audit.estimate.kinematics import (
    DEFAULT_DERIVATIVE_WINDOW_S,
    KinematicsResult,
    finite_rows,
    smooth_derivative,
)


class LegOdometry:
    """Adds the base position to a window's kinematics (``compute_kinematics`` puts the base at the origin)
    and translates every position into the anchored world.

    Between two frames the base moves opposite to the mean displacement (relative to the base) of the soles
    in contact at both frames. Without any foot in contact the base keeps its last step. At the trial's first
    frame with kinematics the midpoint between the soles is the world origin, which is how the simulator
    starts. State: the base's position before anchoring, its last step, and the anchor once known."""

    def __init__(self, derivative_window_s: float = DEFAULT_DERIVATIVE_WINDOW_S) -> None:
        self.derivative_window_s = derivative_window_s
        self.committed = Committed()

    def advance(
        self, kin: KinematicsResult, contact: dict[str, np.ndarray], commit_ns: int | None = None
    ) -> KinematicsResult:
        n = kin.n
        base = np.full((n, 3), np.nan)  # before anchoring
        s0 = self.committed.resume(kin.t_ns, {"base": base})
        end = self.committed.end(kin.t_ns, commit_ns)
        feet = list(kin.sole)
        rel = np.stack([kin.sole[f].position_world for f in feet])  # (feet, n, 3), base at origin
        on = np.stack([np.asarray(contact[f], dtype=bool) for f in feet])  # (feet, n)
        d_rel = np.diff(rel, axis=1)  # (feet, n-1, 3)
        both = on[:, 1:] & on[:, :-1] & np.stack([finite_rows(d) for d in d_rel])
        count = both.sum(axis=0)
        step = -np.where(both[..., None], d_rel, 0.0).sum(axis=0) / np.maximum(count, 1)[:, None]
        base0, last0, anchor = self.committed.state or (np.zeros(3), np.zeros(3), None)
        # base[k+1] = base[k] + last, last = the step of the latest frame with a foot down at both ends: a
        # forward fill, then a running sum.
        k = np.arange(s0, n - 1)
        src = np.where(count[s0:] > 0 if n > s0 else np.zeros(0, dtype=bool), k, -1)
        np.maximum.accumulate(src, out=src)
        last = np.where((src >= 0)[:, None], step[np.maximum(src, 0)], last0[None, :])
        if n > s0:
            base[s0:] = np.cumsum(np.vstack([base0[None, :], last]), axis=0)
        committed_anchor = anchor
        if anchor is None:  # the first frame with kinematics
            first = np.flatnonzero(kin.valid[s0:] & np.all(np.isfinite(rel[:, s0:]), axis=(0, 2)))
            if first.size:
                f0 = s0 + int(first[0])
                anchor = base[f0] + rel[:, f0, :].mean(axis=0)
                committed_anchor = anchor if f0 < end else None
        if s0 <= end < n:
            state = (base[end].copy(), last0 if end == s0 else last[end - s0 - 1].copy(), committed_anchor)
            self.committed.commit(kin.t_ns, {"base": base}, end, state)
        else:
            self.committed.commit(kin.t_ns, {"base": base}, end, None)
        if anchor is not None:
            base = base - anchor
        base[~kin.valid] = np.nan
        t = kin.sample_time_s if kin.sample_time_s is not None else (kin.t_ns - kin.t_ns[0]) * 1e-9
        com = kin.com_world + base
        return replace(
            kin,
            base_position_world=base,
            com_world=com,
            com_velocity_world=smooth_derivative(com, t, 1, self.derivative_window_s, kin.sample_period_s),
            imu_position_world=kin.imu_position_world + base,
            sole={f: replace(p, position_world=p.position_world + base) for f, p in kin.sole.items()},
            ft_frame={s: replace(p, position_world=p.position_world + base) for s, p in kin.ft_frame.items()},
            below_ft={
                s: replace(b, com_position_world=b.com_position_world + base) for s, b in kin.below_ft.items()
            },
            anchored=True,
        )
