"""Cross-check of redundant sensors: a foot's pressure array against its ankle F/T sensor.

Both measure the same foot's normal load, so the sum of the pressure points must equal the F/T sensor's
ground Fz at the sole (foot inertia removed) in every phase, double support included, with no estimate in
between: a mismatch between them is seen far below the estimate's trust floors. It does not say which of the
two is wrong; the estimate does, where it is observable (single-support stance): the sensor that disagrees
with the estimate is blamed. When the estimate cannot tell them apart, both are reported as suspects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import RobotConfig
from grf_audit.types import F64, I64
from grf_audit.verdict.detectors.offset import OffsetDetector
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType, overlaps_any
from grf_audit.verdict.footpair import sensor_pairs
from grf_audit.verdict.matched import Matching, match_series
from grf_audit.verdict.residuals import ChannelResidual, EstimateArrays, masks, near_change
from grf_audit.verdict.response import NO_RESPONSE, SensorResponse

# The estimate sides with one sensor when the other's mismatch with it is this many times larger.
BLAME_RATIO = 2.0
# The two sensors of a foot "agree" when their mutual mismatch is under this share of their mismatch with the
# estimate.
SENSORS_AGREE_RATIO = 0.3


def cross_check(
    est: EstimateArrays,
    config: RobotConfig,
    ctx: DetectionContext,
    known: list[Finding] | None = None,
    matching: Matching | None = None,
) -> list[Finding]:
    """Findings from the pressure-sum vs F/T-Fz comparison of every foot that has both sensors.

    A mismatch already explained by a ``known`` finding (on the F/T sensor's Fz, or on any point or all of the
    pressure array, overlapping in time) is not reported again.

    A foot holds the pressure sum, the F/T Fz and their difference while the detector runs, and reads the
    estimate's Fz only for a finding's blame.
    """
    out: list[Finding] = []
    weight = est.total_mass_kg * GRAVITY_M_S2
    for p, ft in sensor_pairs(est, config):
        # One foot at a time: its arrays are gone before the next foot's are read.
        response = NO_RESPONSE if matching is None else matching.response_of(ft.name)
        scale = 1.0 if matching is None else matching.scale
        found = _cross_check_foot(est, p.name, ft.name, p.foot, weight, ctx, known or [], response, scale)
        if any(f.sensor == p.name and f.channel == "sum" for f in found):
            points = match_series(est.t_ns, np.asarray(est.measured_pressure[p.name]), response, 1.0)
            names = config.feet[p.foot].point_names
            found = [_one_point_gain(f, points, names, ft.name, est, ctx) for f in found]
        out.extend(found)
    return out


def _cross_check_foot(
    est: EstimateArrays,
    p_name: str,
    ft_name: str,
    foot: str,
    weight: float,
    ctx: DetectionContext,
    known: list[Finding],
    response: SensorResponse = NO_RESPONSE,
    scale: float = 1.0,
) -> list[Finding]:
    # Like with like: the raw pressure sum through the F/T sensor's response (a robot's low-passed estimate).
    p_sum = match_series(est.t_ns, np.sum(est.measured_pressure[p_name], axis=1), response, 1.0)
    ft_fz = est.measured_ft_wrench_sole[ft_name][:, 2]
    contact = np.asarray(est.feet[foot].contact, dtype=bool)
    # Swing: both must read zero; contact (any phase): both read the same load.
    near = near_change(contact, est.t_ns)
    swing, loaded = (~contact, contact) if near is None else (~contact & ~near, contact & ~near)
    del near
    ch = ChannelResidual(
        sensor=f"{p_name}~{ft_name}",
        kind="cross_check",
        channel="fz",
        unit="N",
        t_ns=est.t_ns,
        measured=p_sum,
        expected=ft_fz,
        residual=p_sum - ft_fz,
        swing=swing,
        stance=loaded,
        load_scale=weight,
    )
    explains = [
        k for k in known if (k.sensor == ft_name and k.channel in ("fz", "all")) or k.sensor == p_name
    ]
    found = [f for f in OffsetDetector().detect(ch, ctx) if not overlaps_any(f, explains)]
    del ch, swing, loaded
    out: list[Finding] = []
    if found:
        _, stance = masks(est, foot)
        est_fz = match_series(est.t_ns, est.feet[foot].wrench_sole[:, 2], response, scale)
        for f in found:
            out.extend(_blame(f, p_name, ft_name, p_sum, ft_fz, est_fz, stance, est.t_ns, ctx))
    return out


def _blame(
    f: Finding,
    p_name: str,
    ft_name: str,
    p_sum: F64,
    ft_fz: F64,
    est_fz: F64,
    stance: NDArray[np.bool_],
    t_ns: I64,
    ctx: DetectionContext,
) -> list[Finding]:
    sel = _frames_during(stance, t_ns, *_span_ns(f, ctx))
    sel = sel[np.isfinite(p_sum[sel]) & np.isfinite(ft_fz[sel])]
    what = {"bias": "offset", "drift": "drift", "gain": "scale"}.get(f.type, f.type)
    if sel.size >= 50:
        dev_p = float(np.median(np.abs(p_sum[sel] - est_fz[sel])))
        dev_ft = float(np.median(np.abs(ft_fz[sel] - est_fz[sel])))
    else:
        dev_p = dev_ft = 0.0

    def finding(sensor: str, channel: str, magnitude: float, confidence: float, text: str) -> Finding:
        return Finding(
            sensor, channel, f.type, f.start_s, f.end_s, magnitude, f.unit, confidence, text, f.evidence
        )

    if dev_ft > BLAME_RATIO * max(dev_p, 1e-9):
        mag = -f.magnitude if f.type == "bias" else f.magnitude  # the residual is pressure minus F/T
        text = f"{ft_name}.fz {what} {mag:+.3g} {f.unit} against {p_name}; the estimate sides with {p_name}"
        return [finding(ft_name, "fz", mag, f.confidence, text)]
    if dev_p > BLAME_RATIO * max(dev_ft, 1e-9):
        text = (
            f"{p_name} sum {what} {f.magnitude:+.3g} {f.unit} against {ft_name}.fz; "
            f"the estimate sides with {ft_name}"
        )
        return [finding(p_name, "sum", f.magnitude, f.confidence, text)]
    text = f"{p_name} sum and {ft_name}.fz disagree by {f.magnitude:+.3g} {f.unit}; the estimate cannot tell which"
    return [finding(ft_name, "fz", f.magnitude, 0.5, text), finding(p_name, "sum", f.magnitude, 0.5, text)]


# A pressure array's sum that disagrees with its F/T sensor by a share of one point's own reading is that
# point's gain: the share's model must leave under this fraction of the squared error a constant leaves (as the
# offset detector's models), and of what the next-best point's share leaves (the point is told apart).
POINT_GAIN_SHARE = 0.5


def _one_point_gain(
    f: Finding,
    points: F64,
    names: tuple[str, ...] | list[str],
    ft_name: str,
    est: EstimateArrays,
    ctx: DetectionContext,
) -> Finding:
    """``f`` (the array's ``sum`` found off against its F/T sensor, the estimate siding with the F/T) as a gain
    of the one point whose reading the mismatch follows, or ``f`` itself.

    A point reading g times its load makes the sum differ from the F/T's Fz by (1 - 1/g) of that point's own
    reading, in every phase and nothing where it is unloaded, which a point's bias (a constant, in swing too)
    does not; no estimate is needed. Over the finding's span, the mismatch r is fitted as c p_j for each point
    j (``points``: the readings through the F/T's response) against a constant; g = 1 / (1 - c)."""
    if f.channel != "sum" or points.ndim != 2:
        return f
    a, b = _index_range(est.t_ns, *_span_ns(f, ctx))
    ft_fz = np.asarray(est.measured_ft_wrench_sole[ft_name][a:b, 2])
    p = points[a:b]
    r = np.sum(p, axis=1) - ft_fz
    ok = np.isfinite(r) & np.all(np.isfinite(p), axis=1)
    if ok.sum() < 50:
        return f
    r, p = r[ok], p[ok]
    ss_const = float(np.sum((r - r.mean()) ** 2))
    pp = np.einsum("ij,ij->j", p, p)
    c = np.where(pp > 0, p.T @ r / np.where(pp > 0, pp, 1.0), 0.0)
    ss = np.array([float(np.sum((r - c[j] * p[:, j]) ** 2)) for j in range(p.shape[1])])
    order = np.argsort(ss)
    j = int(order[0])
    second = float(ss[order[1]]) if ss.size > 1 else np.inf
    if not (ss[j] < POINT_GAIN_SHARE * ss_const and ss[j] < POINT_GAIN_SHARE * second and c[j] < 1.0):
        return f
    g = 1.0 / (1.0 - float(c[j]))
    text = (
        f"{f.sensor}.{names[j]} reads {g:.3f} x its load: the array's sum follows that point's reading against "
        f"{ft_name}.fz"
    )
    return Finding(
        f.sensor, names[j], FindingType.GAIN, f.start_s, f.end_s, g, "1", f.confidence, text, f.evidence
    )


def _span_ns(f: Finding, ctx: DetectionContext) -> tuple[int, int]:
    """A finding's interval as stamps of the log's clock (its end the log's where it lasts to the end)."""
    t0 = ctx.start_ns + int(f.start_s * 1e9)
    return t0, ctx.end_ns if f.end_s is None else ctx.start_ns + int(f.end_s * 1e9)


def _index_range(t_ns: np.ndarray, t0: int, t1: int) -> tuple[int, int]:
    """[a, b): the frames with t0 <= t <= t1 (``t_ns`` ascending), by bisection."""
    a = int(np.searchsorted(t_ns, np.array(t0, dtype=t_ns.dtype), side="left"))
    return a, int(np.searchsorted(t_ns, np.array(t1, dtype=t_ns.dtype), side="right"))


def _frames_during(mask: np.ndarray, t_ns: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """Frames of ``mask`` with t0 <= t <= t1 (``t_ns`` ascending), found within that span only."""
    a, b = _index_range(t_ns, t0, t1)
    return a + np.flatnonzero(mask[a:b])


def add_cross_check(findings: list[Finding], extra: list[Finding]) -> list[Finding]:
    """``findings`` plus the cross-check's, minus those that repeat a finding already on that sensor/channel."""
    new = [
        x
        for x in extra
        if not any(
            (f.sensor, f.channel) in ((x.sensor, x.channel), (x.sensor, "all")) and overlaps_any(f, [x])
            for f in findings
        )
    ]
    return sorted(findings + new, key=lambda f: (f.sensor, f.start_s, f.channel, f.type))


# F/T channels (sensor frame, aligned with the sole on the feet we know) that a pressure array also measures.
_PAIR_CHANNELS = ("fz", "tx", "ty")


# Two sensors' spikes this close in time are one event (the frames of both are on the trial's timeline).
IMPACT_COINCIDENCE_NS = 5_000_000
MIN_SPIKES = 3  # as the noise detector: fewer spike frames are no spikes finding


def drop_estimate_errors(
    findings: list[Finding],
    est: EstimateArrays,
    config: RobotConfig,
    ctx: DetectionContext,
    matching: Matching | None = None,
) -> list[Finding]:
    """Drop the findings that the foot's two redundant sensors contradict.

    Where a foot has both a pressure array and an F/T sensor, the array gives the same three observable
    combinations as the F/T sensor (Fz, Mx, My about the sole origin). When, over a finding's interval, the two
    sensors agree with each other far better than either agrees with the estimate, it is the estimate that is
    off there (a misjudged contact, a slip), not a sensor: its bias/drift/gain findings on that foot are
    dropped. Spikes that both sensors of a foot show at the same instants are an impact (a hard touchdown, a
    stumble) that the estimate, differentiated over 31 ms, cannot follow: two sensors do not glitch together,
    so a spikes finding left with fewer than MIN_SPIKES spike frames of its own is dropped. The other
    sensor-level findings (stuck, dropout, noise, saturation, delay) are kept.
    """
    findings = _drop_impacts(findings, sensor_feet(config))
    weight = est.total_mass_kg * GRAVITY_M_S2
    pairs = {p.foot: (p.name, ft.name) for p, ft in sensor_pairs(est, config)}
    if not pairs:
        return findings
    ft_names = {s.name for s in config.ft_sensors}
    foot_of = sensor_feet(config)
    stances: dict[str, NDArray[np.bool_]] = {}
    matched: dict[str, _FootPair] = {}
    keep = []
    for f in findings:
        foot = foot_of.get(f.sensor)
        # The pair compares Fz, Mx, My only: it says nothing about an F/T sensor's Fx, Fy or Mz.
        unjudged = f.sensor in ft_names and f.channel not in _PAIR_CHANNELS
        if f.type not in ("bias", "drift", "gain") or foot not in pairs or unjudged:
            keep.append(f)
            continue
        if foot not in stances:
            stances[foot] = masks(est, foot)[1]
        p_name, ft_name = pairs[foot]
        if foot not in matched:
            matched[foot] = _matched_pair(est, config, foot, p_name, ft_name, matching)
        if not _sensors_agree_estimate_off(f, est, matched[foot], ft_names, weight, ctx, stances[foot]):
            keep.append(f)
    return keep


# Per finding's channel, the components of the foot's (Fz, Mx, My) at the sole that judge it: an F/T channel its
# own; a pressure point all three (a point's fault moves the sum and both moments).
_PAIR_COMPONENT = {"fz": [0], "tx": [1], "ty": [2]}


@dataclass(frozen=True)
class _FootPair:
    """A foot's (Fz, Mx, My) at the sole, (n, 3) each, and its sole's half sizes (m)."""

    from_pressure: F64
    from_ft: F64
    estimated: F64
    half_x: float
    half_y: float


def _matched_pair(
    est: EstimateArrays, config: RobotConfig, foot: str, p_name: str, ft_name: str, matching: Matching | None
) -> _FootPair:
    """The foot's (Fz, Mx, My) at the sole over the trial: from the pressure array, from the F/T sensor, and
    from the estimate, the first and the last through the F/T sensor's response (and the estimate rescaled to
    the model's mass: matched.py), so that all three are compared like with like."""
    pts = config.feet[foot].contact_points_sole
    p = np.asarray(est.measured_pressure[p_name])
    from_p = np.column_stack([p.sum(axis=1), p @ pts[:, 1], -(p @ pts[:, 0])])
    del p
    ft = np.array(est.measured_ft_wrench_sole[ft_name][:, 2:5])
    e = np.array(est.feet[foot].wrench_sole[:, 2:5])
    if matching is not None:
        r = matching.response_of(ft_name)
        from_p = match_series(est.t_ns, from_p, r, 1.0)
        e = match_series(est.t_ns, e, r, matching.scale)
    return _FootPair(from_p, ft, e, float(np.ptp(pts[:, 0])) / 2, float(np.ptp(pts[:, 1])) / 2)


def sensor_feet(config: RobotConfig) -> dict[str, str]:
    """Each F/T and pressure sensor's foot, by sensor name."""
    feet = {s.name: s.foot for s in config.ft_sensors}
    feet.update({p.name: p.foot for p in config.pressure_sensors})
    return feet


def _drop_impacts(findings: list[Finding], foot_of: dict[str, str]) -> list[Finding]:
    """The spikes findings of feet with both sensors, less the spikes the foot's other sensor shares (see
    ``drop_estimate_errors``); ``foot_of``: each sensor's foot (``_sensor_feet``)."""
    spikes: dict[str, list[int]] = {}  # sensor -> stamps of its spike frames, over its channels
    for f in findings:
        if f.type == "spikes":
            spikes.setdefault(f.sensor, []).extend(f.spike_ns)
    keep = []
    for f in findings:
        foot = foot_of.get(f.sensor)
        others = [s for s in spikes if s != f.sensor and foot is not None and foot_of.get(s) == foot]
        if f.type != "spikes" or not others:
            keep.append(f)
            continue
        theirs = np.unique(np.concatenate([np.asarray(spikes[s], dtype=np.int64) for s in others]))
        own = np.asarray(f.spike_ns, dtype=np.int64)
        i = np.searchsorted(theirs, own)
        before = theirs[np.clip(i - 1, 0, theirs.size - 1)]
        after = theirs[np.clip(i, 0, theirs.size - 1)]
        shared = np.minimum(np.abs(own - before), np.abs(own - after)) <= IMPACT_COINCIDENCE_NS
        if int((~shared).sum()) >= MIN_SPIKES:
            keep.append(f)
    return keep


def _sensors_agree_estimate_off(
    f: Finding,
    est: EstimateArrays,
    pair: _FootPair,
    ft_names: set[str],
    weight: float,
    ctx: DetectionContext,
    stance: NDArray[np.bool_],
) -> bool:
    """Over the single-support stance frames of ``f``'s interval: the pressure array's wrench (Fz, Mx, My;
    ``pair``, from ``_matched_pair``) against the F/T sensor's, and the F/T sensor's against the estimate's
    (see ``drop_estimate_errors``), on the components that judge ``f``'s channel only: the estimate's error
    on a moment says nothing of a sensor's Fz."""
    rows = _frames_during(stance, est.t_ns, *_span_ns(f, ctx))
    if rows.size < 50:
        return False  # finiteness below only removes frames
    cols = _PAIR_COMPONENT[f.channel] if f.sensor in ft_names else [0, 1, 2]
    from_p, ft, e = (x[rows][:, cols] for x in (pair.from_pressure, pair.from_ft, pair.estimated))
    sel = (
        np.all(np.isfinite(from_p), axis=1) & np.all(np.isfinite(ft), axis=1) & np.all(np.isfinite(e), axis=1)
    )
    if sel.sum() < 50:
        return False
    norm = np.array([weight, weight * pair.half_y, weight * pair.half_x])[cols]
    d_pair = float(np.median(np.linalg.norm((from_p[sel] - ft[sel]) / norm, axis=1)))
    d_est = float(np.median(np.linalg.norm((ft[sel] - e[sel]) / norm, axis=1)))
    return d_pair < SENSORS_AGREE_RATIO * d_est
