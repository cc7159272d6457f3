"""Trust floors from the trial (issue 14): never below the simulated trials' floors, widened where every
sensor of a channel scatters more than they allow, and kept where only one sensor does (a fault's own)."""

import dataclasses

import numpy as np
import pytest

from grf_audit.verdict.findings import Finding
from grf_audit.verdict.floors import FLOOR_SPREADS, FLOORS, channel_floors
from grf_audit.verdict.residuals import ChannelResidual
from grf_audit.verdict.trial_floors import floor_scales

WEIGHT = 114 * 9.81


def _channel(sensor, wobble_n, seed):
    rng = np.random.default_rng(seed)
    t_ns = np.arange(20_000, dtype=np.int64) * 1_000_000
    t = t_ns * 1e-9
    stance = (t % 1.0) < 0.55
    swing = (t % 1.0) > 0.7
    # Each half-second window's residual sits at its own level: the window medians scatter by ``wobble_n``.
    level = np.repeat(rng.normal(0, wobble_n, 40), 500)
    residual = level + rng.normal(0, 1.0, t.size)
    return ChannelResidual(
        sensor, "force_torque", "fz", "N", t_ns, residual, np.zeros_like(t), residual, swing, stance, WEIGHT
    )


def test_an_accurate_trial_keeps_the_default_floors():
    chans = [_channel("ft_left", 1.0, 1), _channel("ft_right", 1.0, 2)]
    assert set(floor_scales(chans, [], 0, "centroidal").values()) == {(1.0, 1.0)}


def test_a_trial_whose_every_sensor_scatters_widens_the_floors_by_the_least_scattered():
    stance_floor = FLOORS.stance("centroidal") * WEIGHT
    chans = [_channel("ft_left", stance_floor, 3), _channel("ft_right", 2 * stance_floor, 4)]
    scales = floor_scales(chans, [], 0, "centroidal")
    left, right = scales[("ft_left", "fz")], scales[("ft_right", "fz")]
    assert left == right  # one estimate, one accuracy: the least scattered sensor's
    assert 0.6 * FLOOR_SPREADS <= left[1] <= 1.5 * FLOOR_SPREADS
    widened = channel_floors(dataclasses.replace(chans[0], floor_scale=left), FLOORS, "centroidal")
    assert widened[1] == left[1] * stance_floor


def test_one_scattering_sensor_does_not_widen_the_floors():
    stance_floor = FLOORS.stance("centroidal") * WEIGHT
    chans = [_channel("ft_left", 1.0, 5), _channel("ft_right", 3 * stance_floor, 6)]
    assert set(floor_scales(chans, [], 0, "centroidal").values()) == {(1.0, 1.0)}


def test_frames_under_a_finding_do_not_count_and_a_mass_correction_widens_the_force_floor():
    stance_floor = FLOORS.stance("centroidal") * WEIGHT
    chans = [_channel("ft_left", 1.0, 7), _channel("ft_right", 1.0, 8)]
    wobbly = _channel("ft_left", 3 * stance_floor, 9)
    # The scatter is all under a finding that covers the whole of the left sensor: the right one decides.
    whole = Finding("ft_left", "fz", "gain", 0.0, None, 1.1, "1", 1.0, "")
    assert floor_scales([wobbly, chans[1]], [whole], 0, "centroidal")[("ft_left", "fz")] == (1.0, 1.0)
    scales = floor_scales(chans, [], 0, "centroidal", mass_correction=0.03)
    expected = (FLOORS.stance("centroidal") + 0.03) / FLOORS.stance("centroidal")
    assert scales[("ft_left", "fz")] == (1.0, round(expected, 4))


def test_a_mass_correction_widens_a_pressure_point_by_its_own_share_of_the_load():
    # A pressure point's expected value is not rescaled to the fitted mass: a 3 % mass error shows on it as 3 %
    # of its own load. A point carrying at most a quarter of the body weight widens by a quarter of what the
    # ankle's Fz (the whole body in single support) widens by.
    t_ns = np.arange(20_000, dtype=np.int64) * 1_000_000
    t = t_ns * 1e-9
    stance, swing = (t % 1.0) < 0.55, (t % 1.0) > 0.7
    load = np.where(stance, 0.25 * WEIGHT * np.sin(np.pi * (t % 1.0) / 0.55) ** 2, 0.0)
    residual = np.random.default_rng(10).normal(0, 1.0, t.size)
    point = [
        ChannelResidual(
            s, "pressure", "p1", "N", t_ns, load + residual, load, residual, swing, stance, WEIGHT
        )
        for s in ("pressure_left", "pressure_right")
    ]
    ankles = [_channel("ft_left", 1.0, 11), _channel("ft_right", 1.0, 12)]
    scales = floor_scales(ankles + point, [], 0, "centroidal", mass_correction=0.03)
    stance_frac = FLOORS.stance("centroidal")
    assert scales[("ft_left", "fz")][1] == round((stance_frac + 0.03) / stance_frac, 4)
    share = scales[("pressure_left", "p1")][1] - 1.0
    assert share == pytest.approx(0.25 * (scales[("ft_left", "fz")][1] - 1.0), rel=0.05)
