"""Cross-check of redundant sensors: a foot's pressure array against its ankle F/T sensor.

Both measure the same foot's normal load, so the sum of the pressure points must equal the F/T sensor's
ground Fz at the sole (foot inertia removed) in every phase, double support included, with no estimate in
between: a mismatch between them is seen far below the estimate's trust floors. It does not say which of the
two is wrong; the estimate does, where it is observable (single-support stance): the sensor that disagrees
with the estimate is blamed. When the estimate cannot tell them apart, both are reported as suspects.
"""

from __future__ import annotations

import numpy as np

from .compare import ChannelResidual, _guarded, _masks
from .detect import DetectionContext, Finding, OffsetDetector
from .kinematics import GRAVITY_M_S2
from .robots.config import RobotConfig

# The estimate sides with one sensor when the other's mismatch with it is this many times larger.
BLAME_RATIO = 2.0
# The two sensors of a foot "agree" when their mutual mismatch is under this share of their mismatch with the
# estimate.
SENSORS_AGREE_RATIO = 0.3


def cross_check(
    est, config: RobotConfig, ctx: DetectionContext, known: list[Finding] | None = None
) -> list[Finding]:
    """Findings from the pressure-sum vs F/T-Fz comparison of every foot that has both sensors.

    A mismatch already explained by a ``known`` finding (on the F/T sensor's Fz, or on any point or all of the
    pressure array, overlapping in time) is not reported again.
    """
    out: list[Finding] = []
    weight = est.total_mass_kg * GRAVITY_M_S2
    for p in config.pressure_sensors:
        fts = [s for s in config.ft_sensors if s.foot == p.foot and s.name in est.measured_ft_wrench_sole]
        if not fts or p.name not in est.measured_pressure:
            continue
        ft = fts[0]
        p_sum = np.sum(est.measured_pressure[p.name], axis=1)
        ft_fz = est.measured_ft_wrench_sole[ft.name][:, 2]
        contact = np.asarray(est.feet[p.foot].contact, dtype=bool)
        # Swing: both must read zero; contact (any phase): both read the same load.
        swing = _guarded(~contact, contact, est.t_ns)
        loaded = _guarded(contact, contact, est.t_ns)
        ch = ChannelResidual(
            sensor=f"{p.name}~{ft.name}",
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
        est_fz = est.feet[p.foot].wrench_sole[:, 2]
        _, stance = _masks(est, p.foot)
        explains = [
            k
            for k in (known or [])
            if (k.sensor == ft.name and k.channel in ("fz", "all")) or k.sensor == p.name
        ]
        for f in OffsetDetector().detect(ch, DetectionContext(ctx.start_ns, ctx.end_ns, "cross_check")):
            if any(_overlap(f, k) for k in explains):
                continue
            out.extend(_blame(f, p.name, ft.name, p_sum, ft_fz, est_fz, stance, est.t_ns, ctx))
    return out


def _blame(f: Finding, p_name: str, ft_name: str, p_sum, ft_fz, est_fz, stance, t_ns, ctx) -> list[Finding]:
    t0 = ctx.start_ns + int(f.start_s * 1e9)
    t1 = ctx.end_ns if f.end_s is None else ctx.start_ns + int(f.end_s * 1e9)
    sel = stance & (t_ns >= t0) & (t_ns <= t1)
    sel &= np.isfinite(p_sum) & np.isfinite(ft_fz)
    what = {"bias": "offset", "drift": "drift", "gain": "scale"}.get(f.type, f.type)
    if sel.sum() >= 50:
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


def _overlap(a: Finding, b: Finding) -> bool:
    inf = float("inf")
    return a.start_s <= (b.end_s if b.end_s is not None else inf) and b.start_s <= (
        a.end_s if a.end_s is not None else inf
    )


def add_cross_check(findings: list[Finding], extra: list[Finding]) -> list[Finding]:
    """``findings`` plus the cross-check's, minus those that repeat a finding already on that sensor/channel."""
    new = [
        x
        for x in extra
        if not any(
            (f.sensor, f.channel) in ((x.sensor, x.channel), (x.sensor, "all")) and _overlap(f, x)
            for f in findings
        )
    ]
    return sorted(findings + new, key=lambda f: (f.sensor, f.start_s, f.channel, f.type))


# F/T channels (sensor frame, aligned with the sole on the feet we know) that a pressure array also measures.
_PAIR_CHANNELS = ("fz", "tx", "ty")


def drop_estimate_errors(
    findings: list[Finding], est, config: RobotConfig, ctx: DetectionContext
) -> list[Finding]:
    """Drop offset-type findings that the foot's two redundant sensors contradict.

    Where a foot has both a pressure array and an F/T sensor, the array gives the same three observable
    combinations as the F/T sensor (Fz, Mx, My about the sole origin). When, over a finding's interval, the two
    sensors agree with each other far better than either agrees with the estimate, it is the estimate that is
    off there (a misjudged contact, a slip), not a sensor: its bias/drift/gain findings on that foot are
    dropped. Sensor-level findings (stuck, dropout, noise, spikes, saturation, delay) are kept.
    """
    weight = est.total_mass_kg * GRAVITY_M_S2
    pairs = {}
    for p in config.pressure_sensors:
        fts = [s for s in config.ft_sensors if s.foot == p.foot and s.name in est.measured_ft_wrench_sole]
        if fts and p.name in est.measured_pressure:
            pairs[p.foot] = (p.name, fts[0].name)
    if not pairs:
        return findings
    ft_names = {s.name for s in config.ft_sensors}
    foot_of = {s.name: s.foot for s in config.ft_sensors}
    foot_of.update({s.name: s.foot for s in config.pressure_sensors})
    keep = []
    for f in findings:
        foot = foot_of.get(f.sensor)
        # The pair compares Fz, Mx, My only: it says nothing about an F/T sensor's Fx, Fy or Mz.
        unjudged = f.sensor in ft_names and f.channel not in _PAIR_CHANNELS
        if f.type not in ("bias", "drift", "gain") or foot not in pairs or unjudged:
            keep.append(f)
            continue
        p_name, ft_name = pairs[foot]
        if not _sensors_agree_estimate_off(f, est, config, foot, p_name, ft_name, weight, ctx):
            keep.append(f)
    return keep


def _sensors_agree_estimate_off(f, est, config, foot, p_name, ft_name, weight, ctx) -> bool:
    pts = config.feet[foot].contact_points_sole
    p = est.measured_pressure[p_name]
    # The array's wrench about the sole origin: Fz = sum p, Mx = sum y p, My = -sum x p.
    from_p = np.column_stack([p.sum(axis=1), p @ pts[:, 1], -(p @ pts[:, 0])])
    ft = est.measured_ft_wrench_sole[ft_name][:, [2, 3, 4]]
    e = est.feet[foot].wrench_sole[:, [2, 3, 4]]
    half_x = float(np.ptp(pts[:, 0])) / 2
    half_y = float(np.ptp(pts[:, 1])) / 2
    norm = np.array([weight, weight * half_y, weight * half_x])
    t0 = ctx.start_ns + int(f.start_s * 1e9)
    t1 = ctx.end_ns if f.end_s is None else ctx.start_ns + int(f.end_s * 1e9)
    _, stance = _masks(est, foot)
    sel = stance & (est.t_ns >= t0) & (est.t_ns <= t1)
    sel &= np.all(np.isfinite(from_p), axis=1) & np.all(np.isfinite(ft), axis=1)
    if sel.sum() < 50:
        return False
    d_pair = float(np.median(np.linalg.norm((from_p[sel] - ft[sel]) / norm, axis=1)))
    d_est = float(np.median(np.linalg.norm((ft[sel] - e[sel]) / norm, axis=1)))
    return d_pair < SENSORS_AGREE_RATIO * d_est
