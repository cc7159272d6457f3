"""A trial estimated window by window, with every frame as one run over the whole trial gives it.

Windows cut the timeline (the joint-state stamps) into consecutive kept spans of ``window_s`` seconds. Each
window also reads ``margin_s`` before and after its kept span, so that every windowed
operation (Savitzky-Golay derivatives, the transition guards of the comparisons, the short-run clean-up of
the contact flags) sees at each kept frame the same samples as over the whole trial. The recursive stages
(orientation filter, contact hysteresis, leg odometry) are the same objects for every window (one
``Estimator``): each commits the frames before the end of a window's kept span, where its inputs are the
whole trial's, and the next window goes on from there (``estimate.advance``). The trial's clock (time origin,
regularised sampling times, nominal periods: ``TrialClock``) is the whole trial's, never a window's, and a
window's samples are chosen by stamp from the whole log's sorted index (``SpilledLog``), so late or
out-of-order messages land where a whole-trial read puts them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Any

import numpy as np

from grf_audit.estimate.align import TrialClock, distinct_sorted, nominal_period_ns
from grf_audit.estimate.estimator import Estimates, Estimator
from grf_audit.estimate.orientation import CHECK_SPAN_S
from grf_audit.io.store import SpilledLog
from grf_audit.robot.model import RobotModel
from grf_audit.types import I64, TrialLog

DEFAULT_WINDOW_S = 20.0  # kept seconds per window: ~160 MB of working memory at 1 kHz (8 kB a frame)
DEFAULT_MARGIN_S = 0.25  # read before and after a kept span: 4x the widest window of any stage (the 0.06 s
# transition guard), and more than the 0.2 s the orientation filter averages to start


@dataclass(frozen=True)
class WindowPlan:
    """One window, in global frame indices of the trial's timeline."""

    lo_ns: int  # stamps read: [lo_ns, hi_ns]
    hi_ns: int
    first: int  # the window's frames: [first, end)
    end: int
    keep: tuple[int, int]  # frames kept from this window: [a, b)


def plan_windows(
    frame_t_ns: I64, window_s: float = DEFAULT_WINDOW_S, margin_s: float = DEFAULT_MARGIN_S
) -> list[WindowPlan]:
    """The windows of a timeline (sorted, distinct stamps)."""
    n = frame_t_ns.shape[0]
    if n == 0:
        return []
    t0 = int(frame_t_ns[0])
    w_ns = max(int(round(window_s * 1e9)), 1)
    pad_ns = int(round(margin_s * 1e9))
    bounds = [0]
    while bounds[-1] < n:
        nxt = int(np.searchsorted(frame_t_ns, t0 + len(bounds) * w_ns, side="left"))
        bounds.append(max(nxt, bounds[-1] + 1))
    bounds[-1] = n
    plans = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        # The first window reads a margin too: a frame stands for its sampling instant (align.sample_instants),
        # which may fall before the first joint-state stamp, and the other streams must be read there as a
        # whole-trial run reads them.
        lo = int(frame_t_ns[a]) - pad_ns
        hi = int(frame_t_ns[b - 1]) + pad_ns
        first = int(np.searchsorted(frame_t_ns, lo, side="left"))
        end = int(np.searchsorted(frame_t_ns, hi, side="right"))
        plans.append(WindowPlan(lo, hi, first, end, (a, b)))
    return plans


def spilled_clock(spilled: SpilledLog, joint_topic: str) -> TrialClock:
    """The trial's clock from a spilled log (as ``align.trial_clock`` gives it for the log in memory)."""
    # One stream's stamps in memory at a time (all of them at once grew with the trial: 8 B per message).
    periods = {t: nominal_period_ns(spilled.usable_sorted_stamps(t)) for t in spilled.streams}
    return TrialClock.with_periods(distinct_sorted(spilled.usable_sorted_stamps(joint_topic)), periods)


def trial_timeline(spilled: SpilledLog) -> TrialClock | None:
    """The trial's clock, its frames at the joint-state stamps (None: the log has no joint states)."""
    joints = spilled.topic_of("joints")
    return spilled_clock(spilled, joints[0]) if joints else None


def estimate_windows(
    spilled: SpilledLog,
    robot: RobotModel,
    model: str,
    *,
    window_s: float = DEFAULT_WINDOW_S,
    margin_s: float = DEFAULT_MARGIN_S,
    allow_missing_joints: bool = False,
    clock: TrialClock | None = None,
) -> Iterator[tuple[WindowPlan, Estimates, TrialLog]]:
    """Estimate each window in turn; yields its plan, its estimates (all its frames) and its log.
    ``clock``: the trial's (``trial_timeline``), when the caller has it already."""
    clock = clock or trial_timeline(spilled)
    if clock is None:
        return
    estimator = Estimator(robot, model)
    t = clock.frame_t_ns
    # What is decided once a trial (the log's IMU orientation used or not, the IMU's vibration lines) is
    # decided on its first seconds, whatever the windows.
    span_ns = int(round(CHECK_SPAN_S * 1e9))
    estimator.prepare(spilled.window(clock.t0_ns, clock.t0_ns + span_ns), clock.t0_ns)
    for p in plan_windows(t, window_s, margin_s):
        log = spilled.window(p.lo_ns, p.hi_ns + 1)
        commit_ns = int(t[p.keep[1]]) if p.keep[1] < t.shape[0] else None
        est = estimator.advance(
            log, clock=clock, commit_ns=commit_ns, allow_missing_joints=allow_missing_joints
        )
        if est.n != p.end - p.first:  # the window's frames are a slice of the trial's timeline
            raise RuntimeError(f"window of {est.n} frames, {p.end - p.first} planned")
        yield p, est, log


# Arrays whose first axis is not the frame axis.
_NOT_PER_FRAME = frozenset({"point_null_space", "com_sensor", "inertia_com_sensor", "sample_period_s"})


def slice_frames(obj: Any, a: int, b: int, n: int) -> Any:
    """``obj`` (estimates, kinematics, ... : dataclasses, dicts and arrays) restricted to frames [a, b) of n."""
    return take_frames(obj, slice(a, b), n)


def take_frames(obj: Any, rows: slice | np.ndarray, n: int) -> Any:
    """``obj`` restricted to the frames ``rows`` (a slice or indices) of its n frames."""
    if isinstance(obj, np.ndarray):
        return obj[rows] if obj.ndim >= 1 and obj.shape[0] == n else obj
    if isinstance(obj, dict):
        return {k: take_frames(v, rows, n) for k, v in obj.items()}
    if is_dataclass(obj) and not isinstance(obj, type):
        changes = {
            f.name: take_frames(getattr(obj, f.name), rows, n)
            for f in fields(obj)
            if f.name not in _NOT_PER_FRAME and f.init
        }
        return replace(obj, **changes)
    return obj
