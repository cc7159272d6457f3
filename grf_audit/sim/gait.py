"""Footstep plan and ZMP reference of a simulated walking trial.

The default trial follows the paper (Sec. IV): the robot stands, starts walking after 0.5 s with left single
support (left foot supporting, right foot swinging), alternates double and single support and stops at about
10.1 s to stand again. Longer trials walk bouts of steps around an oval track (straights joined by U-turns of
a few turning steps), each bout ending with the feet together and a standing pause.

A plan is a short list of phases (one per single or double support); ``GaitPlan.sample`` turns it into
per-sample foot poses, swing heights, ZMP reference and planned phase for any window of time, so that an
hour-long trial never needs hour-long arrays at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grf_audit.errors import InputError
from grf_audit.robot import suralp
from grf_audit.types import F64

DOUBLE_SUPPORT = 0  # also standing
LEFT_SUPPORT = 1  # left foot supports, right foot swings
RIGHT_SUPPORT = 2
SIDES = ("left", "right")


@dataclass(frozen=True)
class GaitParams:
    """Nominal gait; the seed jitters step lengths and phase durations by the relative amounts given."""

    step_length_m: float = 0.15  # centreline advance per step on straights
    turn_step_length_m: float = 0.13  # ... and on the U-turns
    single_support_s: float = 0.6
    double_support_s: float = 0.2
    swing_height_m: float = 0.05
    foot_spacing_m: float = 2.0 * suralp.HIP_HALF_WIDTH_M  # lateral distance between the sole origins
    initial_stand_s: float = 0.5  # standing before the first step (includes the weight shift)
    weight_shift_s: float = 0.25  # ZMP moves from between the feet onto the first stance foot
    min_final_stand_s: float = 0.4  # the trial ends with at least this much standing
    straight_m: float = 2.1  # length of the oval track's straights
    turn_radius_m: float = 0.35  # radius of its U-turns (centreline)
    bout_steps: tuple[int, int] = (12, 36)  # swings per bout (the last closes the feet), drawn uniformly
    pause_s: tuple[float, float] = (1.0, 4.0)  # standing between bouts, drawn uniformly
    step_length_jitter: float = 0.05  # relative, uniform +-
    timing_jitter: float = 0.04  # relative, uniform +-
    zmp_sole_xy: tuple[float, float] = (
        0.5 * (suralp.CONTACT_POINTS_SOLE[:, 0].min() + suralp.CONTACT_POINTS_SOLE[:, 0].max()),
        0.0,
    )  # single-support ZMP target: the middle of the contact polygon (not the ankle, NOTES.md erratum 4)


@dataclass(frozen=True)
class GaitSample:
    """The plan evaluated at n instants."""

    t_s: F64  # (n,)
    foot_pose: F64  # (n, 2, 3) sole origin x, y (m) and yaw (rad, unwrapped) per side (left, right)
    foot_height: F64  # (n, 2) sole origin height above the floor, m (non-zero while swinging)
    zmp: F64  # (n, 2) ZMP reference in the world, m
    phase: NDArray[np.int8]  # (n,) DOUBLE_SUPPORT | LEFT_SUPPORT | RIGHT_SUPPORT


@dataclass(frozen=True)
class GaitPlan:
    """Phases of a trial; each moves at most one foot and moves the ZMP linearly."""

    params: GaitParams
    t_start: F64  # (m,) s
    duration: F64  # (m,) s
    kind: NDArray[np.int8]  # (m,) DOUBLE_SUPPORT | LEFT_SUPPORT | RIGHT_SUPPORT
    foot_from: F64  # (m, 2, 3) foot poses (x, y, yaw) at the phase start
    foot_to: F64  # (m, 2, 3) ... at its end (differs only for the swing foot)
    zmp_from: F64  # (m, 2)
    zmp_to: F64  # (m, 2)

    @property
    def end_s(self) -> float:
        """Time at which the last phase (standing) ends; the plan holds still after it."""
        return float(self.t_start[-1] + self.duration[-1])

    def n_steps(self) -> int:
        """Number of single-support phases (swings)."""
        return int(np.count_nonzero(self.kind != DOUBLE_SUPPORT))

    def sample(self, t_s: F64) -> GaitSample:
        """Foot poses, swing heights, ZMP and phase at times ``t_s`` (s, any order; clamped to the plan)."""
        t = np.asarray(t_s, dtype=float)
        i = np.clip(np.searchsorted(self.t_start, t, side="right") - 1, 0, self.t_start.size - 1)
        tau = np.clip((t - self.t_start[i]) / self.duration[i], 0.0, 1.0)
        # Cycloid: zero velocity and acceleration-continuous lift-off and touchdown.
        s = tau - np.sin(2.0 * np.pi * tau) / (2.0 * np.pi)
        pose = self.foot_from[i] + (self.foot_to[i] - self.foot_from[i]) * s[:, None, None]
        kind = self.kind[i]
        lift = 0.5 * self.params.swing_height_m * (1.0 - np.cos(2.0 * np.pi * tau))
        height = np.zeros((t.size, 2))
        height[:, 1] = np.where(kind == LEFT_SUPPORT, lift, 0.0)  # right foot swings
        height[:, 0] = np.where(kind == RIGHT_SUPPORT, lift, 0.0)
        zmp = self.zmp_from[i] + (self.zmp_to[i] - self.zmp_from[i]) * tau[:, None]
        return GaitSample(t, pose, height, zmp, kind.astype(np.int8))


def track_pose(s: F64 | float, p: GaitParams) -> F64:
    """Centreline pose (x, y, yaw) at arc length ``s`` along the oval track (yaw unwrapped), shape (..., 3).

    The track starts at the origin heading +x: straight, left U-turn, straight back, left U-turn.
    """
    s = np.asarray(s, dtype=float)
    L, R = p.straight_m, p.turn_radius_m
    period = 2.0 * L + 2.0 * np.pi * R
    lap, u = np.divmod(s, period)
    x = np.empty_like(u)
    y = np.empty_like(u)
    yaw = np.empty_like(u)
    a1, a2, a3 = L, L + np.pi * R, 2.0 * L + np.pi * R
    seg0, seg1, seg2 = u < a1, (u >= a1) & (u < a2), (u >= a2) & (u < a3)
    seg3 = u >= a3
    x[seg0], y[seg0], yaw[seg0] = u[seg0], 0.0, 0.0
    phi = (u[seg1] - a1) / R
    x[seg1], y[seg1], yaw[seg1] = L + R * np.sin(phi), R - R * np.cos(phi), phi
    x[seg2], y[seg2], yaw[seg2] = L - (u[seg2] - a2), 2.0 * R, np.pi
    phi = (u[seg3] - a3) / R
    x[seg3], y[seg3], yaw[seg3] = -R * np.sin(phi), R + R * np.cos(phi), np.pi + phi
    return np.stack([x, y, yaw + 2.0 * np.pi * lap], axis=-1)


def _on_turn(s: float, p: GaitParams) -> bool:
    L, R = p.straight_m, p.turn_radius_m
    u = s % (2.0 * L + 2.0 * np.pi * R)
    return bool((L <= u < L + np.pi * R) or u >= 2.0 * L + np.pi * R)


def foot_pose_on_track(s: float, side: str, p: GaitParams) -> F64:
    """Sole pose (x, y, yaw) of foot ``side`` standing at arc length ``s`` of the track."""
    x, y, yaw = track_pose(np.array([s]), p)[0]
    half = 0.5 * p.foot_spacing_m * (1.0 if side == "left" else -1.0)
    return np.array([x - np.sin(yaw) * half, y + np.cos(yaw) * half, yaw])


def zmp_point(foot: F64, p: GaitParams) -> F64:
    """World position of the single-support ZMP target of a foot at pose ``foot`` (x, y, yaw)."""
    c, s = np.cos(foot[2]), np.sin(foot[2])
    zx, zy = p.zmp_sole_xy
    return np.array([foot[0] + c * zx - s * zy, foot[1] + s * zx + c * zy])


def plan_gait(duration_s: float, rng: np.random.Generator, params: GaitParams | None = None) -> GaitPlan:
    """Plan a trial of ``duration_s`` seconds: standing, bouts of walking separated by pauses, standing.

    The first bout starts with left single support at ``initial_stand_s``; every bout ends with a closing
    step (feet together) and double support back to the middle of the feet. The plan's last phase is a
    standing phase reaching past ``duration_s``.
    """
    p = params or GaitParams()
    if not duration_s > 0:
        raise InputError(None, f"the planned duration must be positive, got {duration_s} s")
    rows: list[tuple[float, float, int, F64, F64, F64, F64]] = []
    feet = np.stack([foot_pose_on_track(0.0, "left", p), foot_pose_on_track(0.0, "right", p)])

    def mid(f: F64) -> F64:
        return 0.5 * (zmp_point(f[0], p) + zmp_point(f[1], p))

    t = 0.0

    def stand(dur: float) -> None:
        nonlocal t
        m = mid(feet)
        rows.append((t, dur, DOUBLE_SUPPORT, feet.copy(), feet.copy(), m, m))
        t += dur

    def jit(nominal: float, rel: float) -> float:
        return nominal * (1.0 + rel * rng.uniform(-1.0, 1.0))

    stand(max(p.initial_stand_s - p.weight_shift_s, 1e-3))
    s_track = 0.0
    first = True
    while True:
        k_max = p.bout_steps[1]
        ss = np.array([jit(p.single_support_s, p.timing_jitter) for _ in range(k_max)])
        ds = np.array([jit(p.double_support_s, p.timing_jitter) for _ in range(k_max)])
        need = p.weight_shift_s + np.cumsum(ss + ds)  # bout length for 1..k_max swings
        pause = 0.0 if first else float(rng.uniform(*p.pause_s))
        room = duration_s - p.min_final_stand_s - t - pause
        k_fit = int(np.searchsorted(need, room, side="right"))
        if k_fit < 2:
            break
        k = int(rng.integers(p.bout_steps[0], p.bout_steps[1] + 1))
        # Take all that fits when what would be left could not host another bout.
        leftover = room - need[min(k, k_fit) - 1] - p.pause_s[0]
        if k >= k_fit or leftover < p.weight_shift_s + p.bout_steps[0] * (
            p.single_support_s + p.double_support_s
        ):
            k = k_fit
        if not first:
            stand(pause)
        first = False
        # Weight shift onto the left foot, then swings: right first, so the bout starts in left support.
        stance = 0
        rows.append(
            (
                t,
                p.weight_shift_s,
                DOUBLE_SUPPORT,
                feet.copy(),
                feet.copy(),
                mid(feet),
                zmp_point(feet[stance], p),
            )
        )
        t += p.weight_shift_s
        for j in range(k):
            swing = 1 - stance
            closing = j == k - 1
            if not closing:
                length = p.turn_step_length_m if _on_turn(s_track, p) else p.step_length_m
                s_track += jit(length, p.step_length_jitter)
            target = foot_pose_on_track(s_track, SIDES[swing], p)
            before = feet.copy()
            feet[swing] = target
            z_st = zmp_point(feet[stance], p)
            rows.append(
                (
                    t,
                    float(ss[j]),
                    LEFT_SUPPORT if stance == 0 else RIGHT_SUPPORT,
                    before,
                    feet.copy(),
                    z_st,
                    z_st,
                )
            )
            t += float(ss[j])
            z_next = mid(feet) if closing else zmp_point(feet[swing], p)
            rows.append((t, float(ds[j]), DOUBLE_SUPPORT, feet.copy(), feet.copy(), z_st, z_next))
            t += float(ds[j])
            stance = swing
    # Final standing, long enough past the trial for the pendulum's look-ahead.
    stand(max(duration_s - t, 0.0) + 10.0)
    return GaitPlan(
        params=p,
        t_start=np.array([r[0] for r in rows]),
        duration=np.array([r[1] for r in rows]),
        kind=np.array([r[2] for r in rows], dtype=np.int8),
        foot_from=np.stack([r[3] for r in rows]),
        foot_to=np.stack([r[4] for r in rows]),
        zmp_from=np.stack([r[5] for r in rows]),
        zmp_to=np.stack([r[6] for r in rows]),
    )
