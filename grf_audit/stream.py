"""A trial estimated window by window, with every frame exactly as one run over the whole trial gives it.

Windows cut the timeline (the joint-state stamps) into consecutive kept spans of ``window_s`` seconds. Each
window also reads ``PAD_MARGINS * margin_s`` before and after its kept span, so that every windowed
operation (Savitzky-Golay derivatives, the transition guards of the comparisons, the short-run clean-up of
the contact flags) sees at each kept frame the same samples as over the whole trial. The recursive filters
cannot be padded that way; each starts from the state the previous window handed on (``StageWindows``):

    window start --E-- orientation (complementary filter) --E-- contact (hysteresis) --E-- odometry --E-- kept

each a margin E after the one it depends on, so that its inputs are exact where it starts. The trial's clock
(time origin, regularised sampling times, nominal periods: ``TrialClock``) is the whole trial's, never a
window's, and a window's samples are chosen by stamp from the whole log's sorted index (``SpilledLog``), so
late or out-of-order messages land where a whole-trial read puts them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Any

import numpy as np

from grf_audit.estimate.align import TrialClock, _distinct_sorted, nominal_period_ns
from grf_audit.estimate.estimator import Estimates, StageWindows, estimate
from grf_audit.estimate.kinematics import Window
from grf_audit.io.store import SpilledLog
from grf_audit.robot.config import RobotConfig
from grf_audit.types import I64, TrialLog

DEFAULT_WINDOW_S = 20.0  # kept seconds per window: ~160 MB of working memory at 1 kHz (8 kB a frame)
DEFAULT_MARGIN_S = 0.25  # E above: 4x the widest window of any stage (the 0.06 s transition guard)
PAD_MARGINS = 4  # a window reads 4 E before and after its kept span


@dataclass(frozen=True)
class WindowPlan:
    """One window, in global frame indices of the trial's timeline."""

    lo_ns: int  # stamps read: [lo_ns, hi_ns]
    hi_ns: int
    first: int  # the window's frames: [first, end)
    end: int
    keep: tuple[int, int]  # frames kept from this window: [a, b)
    starts: tuple[int, int, int]  # where orientation, contact and odometry start
    captures: tuple[int, int, int] | None  # the next window's starts (None: last window)


def plan_windows(
    frame_t_ns: I64, window_s: float = DEFAULT_WINDOW_S, margin_s: float = DEFAULT_MARGIN_S
) -> list[WindowPlan]:
    """The windows of a timeline (sorted, distinct stamps)."""
    n = frame_t_ns.shape[0]
    if n == 0:
        return []
    t0 = int(frame_t_ns[0])
    w_ns = max(int(round(window_s * 1e9)), 1)
    e_ns = int(round(margin_s * 1e9))
    bounds = [0]
    while bounds[-1] < n:
        nxt = int(np.searchsorted(frame_t_ns, t0 + len(bounds) * w_ns, side="left"))
        bounds.append(max(nxt, bounds[-1] + 1))
    bounds[-1] = n
    starts_of: list[tuple[int, int, int]] = []
    spans: list[tuple[int, int]] = []
    for a in bounds[:-1]:
        if a == 0:
            lo = int(frame_t_ns[0])
            starts = (0, 0, 0)
        else:
            lo = int(frame_t_ns[a]) - PAD_MARGINS * e_ns
            s1, s2, s3 = (int(np.searchsorted(frame_t_ns, lo + k * e_ns, side="left")) for k in (1, 2, 3))
            starts = (s1, s2, s3)
        starts_of.append(starts)
        spans.append((lo, a))
    plans = []
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        lo = spans[i][0]
        hi = int(frame_t_ns[b - 1]) + PAD_MARGINS * e_ns
        first = int(np.searchsorted(frame_t_ns, lo, side="left"))
        end = int(np.searchsorted(frame_t_ns, hi, side="right"))
        captures = starts_of[i + 1] if i + 1 < len(starts_of) else None
        plans.append(WindowPlan(lo, hi, first, end, (a, b), starts_of[i], captures))
    return plans


def spilled_clock(spilled: SpilledLog, joint_topic: str) -> TrialClock:
    """The trial's clock from a spilled log (as ``align.trial_clock`` gives it for the log in memory)."""
    # One stream's stamps in memory at a time (all of them at once grew with the trial: 8 B per message).
    periods = {t: nominal_period_ns(spilled.usable_sorted_stamps(t)) for t in spilled.streams}
    return TrialClock.with_periods(_distinct_sorted(spilled.usable_sorted_stamps(joint_topic)), periods)


def trial_timeline(spilled: SpilledLog) -> TrialClock | None:
    """The trial's clock, its frames at the joint-state stamps (None: the log has no joint states)."""
    joints = spilled.topic_of("joints")
    return spilled_clock(spilled, joints[0]) if joints else None


def estimate_windows(
    spilled: SpilledLog,
    config: RobotConfig,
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
    plans = plan_windows(clock.frame_t_ns, window_s, margin_s)
    carry = None
    for p in plans:
        log = spilled.window(p.lo_ns, p.hi_ns + 1)
        local = [s - p.first for s in p.starts]
        caps: list[int | None] = (
            [None, None, None] if p.captures is None else [c - p.first for c in p.captures]
        )
        windows = StageWindows(
            Window(local[0], None if carry is None else carry.orientation, caps[0]),
            Window(local[1], None if carry is None else carry.contact, caps[1]),
            Window(local[2], None if carry is None else carry.odometry, caps[2]),
        )
        est = estimate(
            log,
            config,
            model=model,
            clock=clock,
            windows=windows,
            allow_missing_joints=allow_missing_joints,
        )
        if est.n != p.end - p.first:  # the window's frames are a slice of the trial's timeline
            raise RuntimeError(f"window of {est.n} frames, {p.end - p.first} planned")
        carry = est.carry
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
