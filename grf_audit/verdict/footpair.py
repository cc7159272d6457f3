"""A foot's two redundant sensors, side by side: its pressure array and its ankle F/T sensor, as the three
normal-load combinations both measure (Fz, Mx and My about the sole origin). The estimate-free pair checks
(crosslag.py, crossgain.py) read a foot this way."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.robot.config import FootConfig, FtSensorConfig, PressureConfig, RobotConfig
from grf_audit.types import F64
from grf_audit.verdict.matched import Matching, match_series
from grf_audit.verdict.residuals import EstimateArrays
from grf_audit.verdict.response import NO_RESPONSE


@dataclass(frozen=True)
class FootPair:
    """One foot's array and F/T sensor on the trial's frames, each component normalised by its load scale
    (body weight; body weight times half the sole's width for Mx, half its length for My)."""

    pressure: PressureConfig
    ft: FtSensorConfig
    foot: FootConfig
    points: F64  # (n, k) the array's points, through the F/T's response (compared like with like)
    to_wrench: F64  # (k, 3) point j's load as (Fz, Mx, My), normalised
    ft_wrench: F64  # (n, 3) the F/T's Fz, Mx, My at the sole, normalised


def sensor_pairs(est: EstimateArrays, config: RobotConfig) -> list[tuple[PressureConfig, FtSensorConfig]]:
    """(array, F/T sensor) of every foot with both in the log (the foot's first F/T sensor)."""
    # Names only: a stored view's membership test would read the array.
    ft_present, p_present = set(est.measured_ft_wrench_sole), set(est.measured_pressure)
    pairs = []
    for p in config.pressure_sensors:
        fts = [s for s in config.ft_sensors if s.foot == p.foot and s.name in ft_present]
        if fts and p.name in p_present:
            pairs.append((p, fts[0]))
    return pairs


def foot_pairs(
    est: EstimateArrays, config: RobotConfig, matching: Matching | None = None
) -> Iterator[FootPair]:
    """Every foot of ``sensor_pairs``, one at a time (its arrays are read when it is reached)."""
    weight = est.total_mass_kg * GRAVITY_M_S2
    for p, ft_sensor in sensor_pairs(est, config):
        foot = config.feet[p.foot]
        response = NO_RESPONSE if matching is None else matching.response_of(ft_sensor.name)
        pts = foot.contact_points_sole
        to_wrench = np.column_stack([np.ones(pts.shape[0]), pts[:, 1], -pts[:, 0]])
        norm = np.array([weight, weight * np.ptp(pts[:, 1]) / 2, weight * np.ptp(pts[:, 0]) / 2])
        points = match_series(est.t_ns, np.asarray(est.measured_pressure[p.name]), response, 1.0)
        ft = np.asarray(est.measured_ft_wrench_sole[ft_sensor.name])[:, 2:5] / norm
        yield FootPair(p, ft_sensor, foot, points, to_wrench / norm, ft)
