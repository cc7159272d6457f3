"""Contact phase of each foot from kinematics and the IMU alone, never from the force sensors being audited.

A foot is on the ground when its lowest contact point is close to the ground and it is not moving vertically
relative to it. With IMU and encoders only, the ground's height is not measured: on flat ground the lower foot
is on it, so heights are taken above the lower foot's lowest point. Both feet are off the ground only in free
fall, which the accelerometer sees (|specific force| far below g).

Hysteresis and a minimum duration (short blips removed) keep the phase from chattering: a foot touches down
when low and slow (and not rising), and lifts off when it rises above the height it rested at in this
stance while moving up. The paper's on/off contact (Section IV) is this binary signal; the double-support
weights that soften it are the distribution module's.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from grf_audit.errors import ConfigError
from grf_audit.estimate.advance import Committed
from grf_audit.estimate.kinematics import GRAVITY_M_S2, KinematicsResult, smooth_derivative
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.tree_kinematics import row_norms
from grf_audit.types import F64, I64

PHASE_DOUBLE = 0  # both feet on the ground (or standing)
PHASE_LEFT = 1  # left single support: only the left foot on the ground
PHASE_RIGHT = 2  # right single support
PHASE_NONE = 3  # no foot on the ground


@dataclass(frozen=True)
class ContactParams:
    # Chosen on simulated SURALP trials (three gaits, seeds 0-2; checked on seeds 3-5; noisy sensors, 0.2 deg
    # orientation error): 98.3 % of frames agree with the engine's contacts, against 95.5 % when lift-off was
    # measured from the ground estimate (1.5 mm) and a just-lifted foot could "touch down" again. The rest is
    # the engine's own contact chatter and the ~10 ms a foot stays flat, unloaded, before it rises. A real
    # robot's compliant links and uneven floor may need a larger lift-off rise.
    touchdown_height_m: float = 0.004  # the lowest point must come within this of the ground to touch down
    liftoff_height_m: float = 0.0001  # ... and rise this far above its resting height, moving up, to lift off
    touchdown_speed_m_s: float = 0.1  # touch down only when slower than this vertically (relative to ground)
    liftoff_speed_m_s: float = 0.02  # upward speed that, with that rise, means the foot has left; a foot
    # rising faster than this does not touch down
    max_stance_height_m: float = 0.01  # above this a foot is in the air whatever its speed
    min_duration_s: float = 0.02  # contact or flight intervals shorter than this are removed
    free_fall_fraction: float = 0.3  # |specific force| < this * g: nothing holds the robot (no contact)
    speed_window_s: float = 0.011  # Savitzky-Golay window of the vertical speed


@dataclass(frozen=True)
class ContactResult:
    t_ns: I64
    contact: dict[str, np.ndarray]  # foot name -> (n,) bool
    phase: np.ndarray  # (n,) int8: PHASE_DOUBLE, PHASE_LEFT, PHASE_RIGHT, PHASE_NONE
    height_m: dict[str, F64]  # foot -> (n,) lowest contact point above the ground estimate
    vertical_speed_m_s: dict[str, F64]  # foot -> (n,) d/dt height


def contact_params_from_config(config: RobotConfig) -> dict[str, ContactParams] | None:
    """Per-foot parameters from the configuration's ``contact`` section (global fields, then ``feet`` overrides),
    or None when it has none. Unknown field names are a ConfigError naming them."""
    doc = config.contact
    if not doc:
        return None
    known = {f.name for f in fields(ContactParams)}
    glob = {k: v for k, v in doc.items() if k != "feet"}
    per_foot_docs = doc.get("feet", {})
    for name in [*glob, *(k for d in per_foot_docs.values() for k in d)]:
        if name not in known:
            raise ConfigError(
                config.source, f"contact/{name} is not a contact parameter; they are {sorted(known)}"
            )
    base = replace(ContactParams(), **glob)
    return {f: replace(base, **per_foot_docs.get(f, {})) for f in config.feet}


class ContactDetector:
    """Per-foot contact and the support phase (from the feet "left" and "right"), advanced window by window
    (the hysteresis is recursive: its state per foot is (on, resting height)).

    ``params``: one set for every foot, or one per foot name (a robot configuration's ``contact`` section, see
    ``contact_params_from_config``); the defaults when None."""

    def __init__(
        self, config: RobotConfig, params: ContactParams | dict[str, ContactParams] | None = None
    ) -> None:
        self.config = config
        self.per_foot = (
            params if isinstance(params, dict) else {f: params or ContactParams() for f in config.feet}
        )
        self.committed = Committed()

    def advance(self, kin: KinematicsResult, commit_ns: int | None = None) -> ContactResult:
        config, per_foot = self.config, self.per_foot
        p = next(iter(per_foot.values()))  # window, free-fall and duration settings are whole-robot
        t = kin.sample_time_s if kin.sample_time_s is not None else (kin.t_ns - kin.t_ns[0]) * 1e-9
        dt = kin.sample_period_s
        if dt is None:
            dt = float(np.median(np.diff(t))) if t.shape[0] > 1 else 1e-3
        feet = list(config.feet)
        lowest = {}
        for f in feet:
            pts = config.feet[f].contact_points_sole  # (k, 3)
            sole = kin.sole[f]
            z = sole.position_world[:, None, 2] + np.einsum("nj,kj->nk", sole.rotation_world[:, 2, :], pts)
            lowest[f] = np.minimum.reduce([z[:, j] for j in range(z.shape[1])])  # z.min(axis=1), faster
        ground = np.min(np.stack([lowest[f] for f in feet]), axis=0)
        heights = {f: lowest[f] - ground for f in feet}
        speeds = {f: smooth_derivative(heights[f], t, 1, p.speed_window_s, dt) for f in feet}

        spec = row_norms(kin.specific_force_world)
        min_len = max(1, int(round(p.min_duration_s / dt)))
        free_fall = _remove_short(spec < p.free_fall_fraction * GRAVITY_M_S2, min_len)

        raw = {f: np.zeros(kin.n, dtype=bool) for f in feet}
        start = self.committed.resume(kin.t_ns, raw)
        end = self.committed.end(kin.t_ns, commit_ns)
        states = self.committed.state or {}
        at_end = {}
        for f in feet:
            pf = per_foot[f]
            rule = (pf.touchdown_height_m, pf.liftoff_height_m, pf.touchdown_speed_m_s, pf.liftoff_speed_m_s)
            at_end[f] = _hysteresis(
                heights[f], speeds[f], *rule, pf.max_stance_height_m, raw[f], start, states.get(f), end
            )
        self.committed.commit(kin.t_ns, raw, end, at_end)
        contact = {}
        for f in feet:
            on = raw[f] & ~free_fall
            on[~kin.valid] = False
            contact[f] = _remove_short(on, min_len)
        phase = support_phase(contact.get("left"), contact.get("right"))
        return ContactResult(kin.t_ns, contact, phase, heights, speeds)


def detect_contact(
    kin: KinematicsResult,
    config: RobotConfig,
    params: ContactParams | dict[str, ContactParams] | None = None,
) -> ContactResult:
    """``ContactDetector`` over one whole trial."""
    return ContactDetector(config, params).advance(kin)


def support_phase(left: np.ndarray | None, right: np.ndarray | None) -> np.ndarray:
    """Phase code from the two feet's contact booleans."""
    if left is None or right is None:
        raise ValueError("the support phase needs feet named 'left' and 'right'")
    phase = np.full(left.shape[0], PHASE_NONE, dtype=np.int8)
    phase[left & right] = PHASE_DOUBLE
    phase[left & ~right] = PHASE_LEFT
    phase[~left & right] = PHASE_RIGHT
    return phase


def _hysteresis(
    h: F64,
    v: F64,
    h_on: float,
    h_off: float,
    v_on: float,
    v_off: float,
    h_max: float,
    out: np.ndarray,
    start: int = 0,
    state: tuple[bool, float] | None = None,
    end: int | None = None,
) -> tuple[bool, float]:
    """Touch down when low and slow; lift off when ``h_off`` above the height the foot rested at and rising,
    or above ``h_max``.

    A landed foot may rest a millimetre or two above the lower foot's estimate (orientation error times the
    stride, uneven sinkage): that must not read as swing, so lift-off is measured from the foot's own resting
    height in this stance (the lowest it has been since touchdown), not from the ground estimate, and asks for
    upward motion, not height alone. Measured so, a sub-millimetre rise is a clear signal (encoder noise moves
    the height by hundredths of a millimetre) and the lift-off is seen within a few milliseconds of the foot
    leaving, not after it has climbed the ground estimate's uncertainty.

    Writes ``out`` from frame ``start`` on, from ``state`` (on, resting height) or the first frame's;
    returns the state before frame ``end``.
    """
    n = h.shape[0]
    start = min(max(start, 0), n)
    if state is None:
        h0 = float(h[start]) if start < n else np.nan
        on = bool(np.isfinite(h0) and h0 < h_on)
        rest = h0 if on else np.inf
    else:
        on, rest = state
    finite = np.isfinite(h)
    # Frame by frame the rule is: not finite -> off; on -> rest = min(rest, h), off when risen and rising or
    # too high; off -> on when low and slow, rest = h. Run from event to event instead (a touchdown is found
    # by index, a stance's running minimum and its lift-off block by block): the same flags and states,
    # exactly, at about a hundredth of the loop's cost.
    land = np.flatnonzero(finite & (h < h_on) & (-v_on < v) & (v <= v_off))
    rule = (h_off, v_off, h_max)
    c = n if end is None else min(max(end, start), n)
    at_end = _hysteresis_span(h, v, finite, land, rule, on, rest, start, c, out)
    _hysteresis_span(h, v, finite, land, rule, *at_end, c, n, out)
    return at_end


def _hysteresis_span(
    h: F64,
    v: F64,
    finite: np.ndarray,
    land: np.ndarray,
    rule: tuple[float, float, float],
    on: bool,
    rest: float,
    a: int,
    b: int,
    out: np.ndarray,
) -> tuple[bool, float]:
    """``_hysteresis`` over frames [a, b) from state (on, rest); writes ``out`` and returns the state after."""
    h_off, v_off, h_max = rule
    k = a
    while k < b:
        if not on:
            i = int(np.searchsorted(land, k))
            j = int(land[i]) if i < land.size and land[i] < b else b
            if j > k:  # off frames: each finite one sets the resting height
                fin = np.flatnonzero(finite[k:j])
                if fin.size:
                    rest = float(h[k + fin[-1]])
            if j == b:
                return on, rest
            on, rest = True, float(h[j])
            out[j] = True
            k = j + 1
            continue
        block = 256
        while k < b:
            e = min(b, k + block)
            seg = h[k:e]
            low = np.minimum.accumulate(np.concatenate(([rest], seg)))[1:]
            with np.errstate(invalid="ignore"):
                stop = ~finite[k:e] | ((seg - low > h_off) & (v[k:e] > v_off)) | (seg > h_max)
            if stop.any():
                f = int(np.argmax(stop))
                out[k : k + f] = True
                if finite[k + f]:
                    rest = float(low[f])
                elif f > 0:
                    rest = float(low[f - 1])
                on, k = False, k + f + 1
                break
            out[k:e] = True
            rest, k = float(low[-1]), e
            block = min(block * 4, 65_536)
    return on, rest


def _remove_short(x: np.ndarray, min_len: int) -> np.ndarray:
    """Fill False runs shorter than ``min_len`` inside True (bounces), then drop True runs shorter than it."""
    y = _flip_short_runs(x, min_len, value=False)
    return _flip_short_runs(y, min_len, value=True)


def _flip_short_runs(x: np.ndarray, min_len: int, value: bool) -> np.ndarray:
    y = x.copy()
    n = y.shape[0]
    edges = np.flatnonzero(np.diff(y.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [n]])
    for s, e in zip(starts, ends, strict=True):
        # Runs touching the ends of the trial are not bounces: keep them.
        if y[s] == value and e - s < min_len and s > 0 and e < n:
            y[s:e] = not value
    return y
