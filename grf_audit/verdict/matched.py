"""Compare like with like (issue 14): before any residual is judged, the estimate goes through each force
sensor's response and is rescaled to the mass the force sensors agree on.

- **Response.** Many robots log not the raw F/T reading but their own estimate, low-passed (iCub's sole
  wrenches: a first-order filter of about 3 Hz). The configuration may declare it (``ft_sensors[].response``);
  otherwise it is identified from the trial (``response.identify_response``: the observable frames, all the
  sensor's channels together). Every channel's expected reading then goes through it, so that a residual
  holds only what the reference can carry.
- **Model mass.** A URDF that lacks a payload makes every force sensor read more than the estimate, by the
  same factor. The standing-still check (``standing.py``: filter-free statics) or, where the robot never
  stands, the summed vertical force over the walk (every phase observes the sum, NOTES.md) gives that common
  ratio. It is the model's error when it is within MODEL_MAX_ERROR of 1, the sensors' own single-support
  load ratios agree with one another within MODEL_AGREEMENT (one sensor's gain would show as a difference)
  and none reads an offset in swing (an offset adds to the sum as a heavier robot would): the F/T sensors'
  expected wrenches are then rescaled by it, and the sensors are not flagged for it.

The result, ``Matching``, turns a channel's comparison into the matched one (``matched``), for a channel
sequence in memory (``MappedChannels``) or in place in the audit's column store (``rewrite_store``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.estimate.contact import PHASE_DOUBLE
from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.io.store import ChannelMeta, ColumnStore
from grf_audit.robot.config import FtSensorConfig, RobotConfig
from grf_audit.types import F64, I64
from grf_audit.verdict.calibration import MASS_RATIO_TOLERANCE, START_UP_S, mass_consistency
from grf_audit.verdict.floors import FLOORS
from grf_audit.verdict.residuals import ChannelResidual, ChannelSequence, EstimateArrays, masks
from grf_audit.verdict.response import (
    NO_RESPONSE,
    SensorResponse,
    configured_response,
    identify_response,
    lowpass,
)
from grf_audit.verdict.standing import Estimate95, StandingCheck, long_runs, standing_check

# A long trial's response is identified on IDENTIFY_SEGMENTS segments of IDENTIFY_SEGMENT_S spread over it:
# a minute of walking pins a first-order filter down (iCub's 12 s do), and the grid search's working set
# (every candidate filter's output, six channels) grows with the frames, ~0.7 kB a frame.
IDENTIFY_SEGMENT_S = 15.0
IDENTIFY_SEGMENTS = 4
MODEL_MAX_ERROR = 0.06  # a common-mode weight error up to this share is the model's (cables, a battery)
# The sensors' single-support load ratios (measured / expected Fz) agree within this (or their intervals):
# one sensor's gain error shows as a difference between them.
MODEL_AGREEMENT = 0.03
STANCE_CONFIRMS = 0.01  # the single-support loads carry the common ratio within this (or their interval)
SWING_OFFSET_MAX = FLOORS.swing  # of the body weight: an offset beyond the swing trust floor is a sensor's


@dataclass(frozen=True)
class ModelMass:
    """What the force sensors together say of the model's mass."""

    urdf_mass_kg: float
    ratio: Estimate95  # measured weight / the model's: standing still, or over the walk
    source: str  # "standing" | "walk"
    sensor_ratios: dict[str, Estimate95]  # per F/T sensor: measured / expected Fz in single-support stance
    is_model_error: bool  # the sensors agree on an error of the model: the expected wrenches are rescaled

    @property
    def fitted_mass_kg(self) -> float:
        return self.urdf_mass_kg * self.ratio.value

    @property
    def walking_ratio(self) -> float | None:
        """The mean of the sensors' single-support load ratios (None without any)."""
        rs = [r.value for r in self.sensor_ratios.values() if np.isfinite(r.value)]
        return float(np.mean(rs)) if rs else None

    @property
    def walking_confirms(self) -> bool:
        """Whether the sensors' single-support loads carry the common ratio too (within the interval of their
        mean, at least STANCE_CONFIRMS): what a payload does. iCub's 12 s log does not: standing still the
        soles sum to 1.027 x the URDF's weight, alone in single support they carry 0.98 and 1.00 x the
        estimate (rescaled, its stance-foot Fz would fit 5.3 % of the body weight RMS instead of 3.1 %)."""
        walking = self.walking_ratio
        if walking is None:
            return True
        hws = [r.half_width for r in self.sensor_ratios.values() if np.isfinite(r.half_width)]
        interval = float(np.sqrt(np.sum(np.square(hws)))) / max(len(hws), 1)
        return abs(walking - self.ratio.value) <= max(STANCE_CONFIRMS, interval)

    @property
    def scale(self) -> float:
        """The factor on every expected F/T wrench: the common ratio when it is the model's error and the
        single-support loads carry it, else 1 (the disagreement then widens the force channels' floors:
        ``Matching.mass_uncertainty``). It also scales an ankle sensor's expected foot inertia, a few newtons:
        within the floors."""
        return self.ratio.value if self.is_model_error and self.walking_confirms else 1.0

    def to_json(self) -> dict[str, Any]:
        return {
            "urdf_mass_kg": round(self.urdf_mass_kg, 3),
            "fitted_mass_kg": round(self.fitted_mass_kg, 3),
            "ratio": self.ratio.to_json(),
            "source": self.source,
            "sensor_load_ratio": {s: r.to_json() for s, r in self.sensor_ratios.items()},
            "model_error": self.is_model_error,
            "walking_load_ratio": None if self.walking_ratio is None else round(self.walking_ratio, 5),
            "walking_confirms": self.walking_confirms,
            "expected_rescaled_by": round(self.scale, 5),
        }


@dataclass(frozen=True)
class Matching:
    """How each force sensor's expected reading is made comparable with its reading."""

    responses: dict[str, SensorResponse]  # per F/T sensor (pressure arrays are raw: none)
    mass: ModelMass | None
    standing: StandingCheck | None
    # RMS of the summed F/T sensors' Fz against the estimate's total, % of the model's weight: as estimated
    # ("raw") and after the responses and the rescale ("matched"); None without a sensor on every foot.
    total_fz_rms_pct_bw: dict[str, float | None]

    @property
    def scale(self) -> float:
        return 1.0 if self.mass is None else self.mass.scale

    @property
    def mass_uncertainty(self) -> float:
        """How far the mass the force channels are judged by may be off, as a share of the weight: the
        correction applied, or the standing and walking ratios' disagreement (0 when the mass is not off)."""
        m = self.mass
        if m is None or not m.is_model_error:
            return 0.0
        walking = m.ratio.value if m.walking_ratio is None else m.walking_ratio
        return max(abs(m.ratio.value - 1.0), abs(m.ratio.value - walking))

    def response_of(self, sensor: str) -> SensorResponse:
        return self.responses.get(sensor, NO_RESPONSE)

    def matched(self, ch: ChannelResidual) -> ChannelResidual:
        """``ch`` with its expected value through its sensor's response and the mass rescale."""
        r = self.response_of(ch.sensor)
        # A pressure array's stance comparison is a projection of its mismatch (residuals.py), not a reading
        # of the estimate that a factor would rescale: its floors widen by the correction instead
        # (trial_floors.py).
        if ch.kind != "force_torque" or (self.scale == 1.0 and r.lowpass_hz is None and r.delay_s == 0.0):
            return ch
        expected = match_series(ch.t_ns, ch.expected, r, self.scale)
        return dataclasses.replace(
            ch, expected=expected, residual=ch.measured - expected, bandwidth_hz=r.lowpass_hz
        )


def match_series(t_ns: I64, expected: F64, r: SensorResponse, scale: float) -> F64:
    """An expected series (n,) or (n, c) rescaled and passed through the response ``r``."""
    e = np.asarray(expected, dtype=np.float64)
    return lowpass(t_ns, e * scale if scale != 1.0 else e, r.lowpass_hz, r.delay_s)


class MappedChannels(ChannelSequence):
    """A channel sequence, each channel passed through ``fn`` when it is reached (``Matching.matched``, the
    trial's floors): one channel's arrays at a time, as the sequence it maps."""

    def __init__(
        self, channels: Sequence[ChannelResidual], fn: Callable[[ChannelResidual], ChannelResidual]
    ) -> None:
        self.channels, self.fn = channels, fn

    def __len__(self) -> int:
        return len(self.channels)

    def channel(self, i: int) -> ChannelResidual:
        return self.fn(self.channels[i])


def observable_frames(est: EstimateArrays, phase: NDArray[np.int8]) -> NDArray[np.bool_]:
    """Frames whose every foot's wrench is determined (not double support: only the feet's sum is observable
    there), after the start-up."""
    settled = est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)
    return settled & (np.asarray(phase) != PHASE_DOUBLE)


def identification_rows(t_ns: I64, use: NDArray[np.bool_]) -> NDArray[np.intp]:
    """The frames a response is identified on: all of a short trial, else IDENTIFY_SEGMENTS contiguous
    segments of IDENTIFY_SEGMENT_S spread evenly over it (the filter restarts at each: response.lowpass
    restarts after a stamp gap)."""
    n = t_ns.shape[0]
    span_s = (t_ns[-1] - t_ns[0]) * 1e-9 if n else 0.0
    if span_s <= IDENTIFY_SEGMENT_S * IDENTIFY_SEGMENTS * 1.5:
        return np.arange(n)
    starts_s = np.linspace(0.0, span_s - IDENTIFY_SEGMENT_S, IDENTIFY_SEGMENTS)
    t0 = t_ns[0]
    pieces = []
    for s in starts_s:
        lo, hi = np.searchsorted(t_ns, [t0 + int(s * 1e9), t0 + int((s + IDENTIFY_SEGMENT_S) * 1e9)])
        pieces.append(np.arange(lo, hi))
    return np.concatenate(pieces)


def sensor_responses(
    config: RobotConfig,
    channels: Sequence[ChannelResidual],
    observable: NDArray[np.bool_],
) -> dict[str, SensorResponse]:
    """Per F/T sensor, its response: the configured one, else identified from the trial's observable frames
    (all its channels together)."""
    by_sensor: dict[str, list[ChannelResidual]] = {}
    for ch in channels:
        if ch.kind == "force_torque":
            by_sensor.setdefault(ch.sensor, []).append(ch)
    out: dict[str, SensorResponse] = {}
    for s in config.ft_sensors:
        chans = by_sensor.get(s.name)
        if not chans:
            continue
        declared = s.response  # ft_sensors[].response: used as declared, a field left out is none of it
        if declared is not None:
            out[s.name] = configured_response(declared.lowpass_hz, declared.delay_s or 0.0)
            continue
        t_ns = chans[0].t_ns
        rows = identification_rows(t_ns, observable)
        expected = np.column_stack([np.asarray(c.expected)[rows] for c in chans])
        measured = np.column_stack([np.asarray(c.measured)[rows] for c in chans])
        out[s.name] = identify_response(t_ns[rows], expected, measured, observable[rows])
    return out


def model_mass(
    est: EstimateArrays,
    config: RobotConfig,
    responses: Mapping[str, SensorResponse],
    standing: NDArray[np.bool_] | None,
    measured_force_world: F64 | None,
) -> tuple[ModelMass | None, StandingCheck | None]:
    """The force sensors' common weight ratio and whether it is the model's (module docstring).
    ``standing`` (n,) the frames where the robot stands still; ``measured_force_world`` (n, 3) the F/T
    sensors' summed ground force in the world (None: not every foot has one)."""
    present = [s for s in config.ft_sensors if s.name in est.measured_ft_wrench_sole]
    if not present or {s.foot for s in present} != set(config.feet):
        return None, None  # the sum over all feet needs a sensor on every foot
    t_ns = est.t_ns
    wrench, expected, swing, stance = {}, {}, {}, {}
    for s in present:
        wrench[s.name] = np.asarray(est.measured_ft_wrench_sole[s.name])[:, :3]
        r = responses.get(s.name, NO_RESPONSE)
        expected[s.name] = match_series(t_ns, np.asarray(est.feet[s.foot].wrench_sole)[:, :3], r, 1.0)
        swing[s.name], stance[s.name] = masks(est, s.foot)
    still = long_runs(t_ns, standing) if standing is not None else np.zeros(t_ns.shape, dtype=bool)
    world = {"sum": measured_force_world} if measured_force_world is not None else {}
    check = standing_check(t_ns, still, est.total_mass_kg, world, wrench, expected, swing, stance)
    if check.weight_ratio is not None and np.isfinite(check.weight_ratio.half_width):
        ratio, source = check.weight_ratio, "standing"
    else:
        measured = _summed_fz(est, present)
        total = match_series(t_ns, np.asarray(est.total_force_world)[:, 2], _common(responses), 1.0)
        settled = t_ns >= t_ns[0] + int(START_UP_S * 1e9)
        mc = mass_consistency(t_ns, measured, total, settled & np.isfinite(measured))
        if mc is None:
            return None, check
        ratio, source = Estimate95(mc.ratio, mc.ratio_ci95), "walk"
    if not np.isfinite(ratio.value):
        return None, check
    off = abs(ratio.value - 1.0) > max(MASS_RATIO_TOLERANCE, ratio.half_width)
    loads = list(check.sensor_load_ratio.values())
    # The sensors agree with one another on the load they carry alone (a gain of one sensor shows as a
    # difference), and none reads an offset where its foot is in the air (an offset adds to the sum as a
    # heavier robot would).
    widest = sorted(_finite_hw(r) for r in loads)[-2:]  # the two loosest intervals, combined
    tolerance = max(MODEL_AGREEMENT, float(np.sqrt(sum(w * w for w in widest))))
    agree = (
        len(loads) == len(present) and max(r.value for r in loads) - min(r.value for r in loads) <= tolerance
    )
    weight = est.total_mass_kg * GRAVITY_M_S2
    level_in_swing = all(
        _swing_offset(wrench[s.name][:, 2], expected[s.name][:, 2], swing[s.name])
        <= SWING_OFFSET_MAX * weight
        for s in present
    )
    is_model = off and agree and level_in_swing and abs(ratio.value - 1.0) <= MODEL_MAX_ERROR
    return ModelMass(est.total_mass_kg, ratio, source, check.sensor_load_ratio, is_model), check


def _summed_fz(est: EstimateArrays, present: Sequence[FtSensorConfig]) -> F64:
    """(n,) the ``present`` F/T sensors' Fz at their soles, summed (the feet's total vertical load)."""
    measured = np.zeros(est.t_ns.shape)
    for s in present:
        measured += np.asarray(est.measured_ft_wrench_sole[s.name])[:, 2]
    return measured


def _finite_hw(r: Estimate95) -> float:
    return r.half_width if np.isfinite(r.half_width) else 0.0


def _swing_offset(measured: F64, expected: F64, swing: NDArray[np.bool_]) -> float:
    """|median| of a sensor's Fz residual in its foot's swing (0 without swing frames)."""
    r = (measured - expected)[swing]
    r = r[np.isfinite(r)]
    return abs(float(np.median(r))) if r.size else 0.0


def _common(responses: Mapping[str, SensorResponse]) -> SensorResponse:
    """The response of a sum of sensors: theirs where they all share it, else the slowest one's."""
    rs = list(responses.values())
    if not rs:
        return NO_RESPONSE
    filtered = [r for r in rs if r.lowpass_hz is not None]
    if not filtered:
        return max(rs, key=lambda r: r.delay_s)
    return min(filtered, key=lambda r: r.lowpass_hz or np.inf)


def total_fz_rms(est: EstimateArrays, config: RobotConfig, matching: Matching) -> dict[str, float | None]:
    """RMS of the F/T sensors' summed Fz against the estimate's total, % of the model's weight, after the
    start-up: as estimated, and matched (the sum's response, the mass rescale)."""
    present = [s for s in config.ft_sensors if s.name in est.measured_ft_wrench_sole]
    if not present or {s.foot for s in present} != set(config.feet):
        return {"raw": None, "matched": None}
    measured = _summed_fz(est, present)
    total = np.asarray(est.total_force_world)[:, 2]
    matched = match_series(est.t_ns, total, _common(matching.responses), matching.scale)
    use = (est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)) & np.isfinite(measured) & np.isfinite(total)
    weight = est.total_mass_kg * GRAVITY_M_S2
    if use.sum() < 10:
        return {"raw": None, "matched": None}

    def pct(x: F64) -> float:
        return round(100.0 * float(np.sqrt(np.mean((x[use] - measured[use]) ** 2))) / weight, 3)

    return {"raw": pct(total), "matched": pct(matched)}


def match_sensors(
    config: RobotConfig,
    est: EstimateArrays,
    channels: Sequence[ChannelResidual],
    phase: NDArray[np.int8],
    standing: NDArray[np.bool_] | None = None,
    measured_force_world: F64 | None = None,
) -> Matching:
    """The responses and the model's mass of a trial (module docstring)."""
    observable = observable_frames(est, phase)
    responses = sensor_responses(config, channels, observable)
    mass, check = model_mass(est, config, responses, standing, measured_force_world)
    matching = Matching(responses, mass, check, {})
    return dataclasses.replace(matching, total_fz_rms_pct_bw=total_fz_rms(est, config, matching))


def rewrite_store(store: ColumnStore, meta: Sequence[ChannelMeta], t_ns: I64, matching: Matching) -> None:
    """The stored channels' expected values and residuals replaced by the matched ones, one channel at a time
    (the recording and the report then show what the verdict judged)."""
    for m in meta:
        r = matching.response_of(m.sensor)
        if m.kind != "force_torque" or (matching.scale == 1.0 and r.lowpass_hz is None and r.delay_s == 0.0):
            continue
        parts = store.array(m.key)
        measured = np.array(parts[:, 0, m.index])
        expected = match_series(t_ns, parts[:, 1, m.index], r, matching.scale)
        del parts
        store.write_column(m.key, (1, m.index), expected)
        store.write_column(m.key, (2, m.index), measured - expected)
