"""Contact phase from kinematics and IMU only: heights above the lower foot, hysteresis, minimum duration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.estimate.contact import (
    PHASE_DOUBLE,
    PHASE_LEFT,
    PHASE_NONE,
    PHASE_RIGHT,
    ContactDetector,
    ContactParams,
    detect_contact,
    support_phase,
)
from grf_audit.estimate.kinematics import FramePoses, KinematicsResult
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.stream import take_frames

DT = 1e-3


@pytest.fixture(scope="module")
def cfg():
    return parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")


def _kin(
    z: dict[str, np.ndarray], pitch: dict[str, np.ndarray] | None = None, spec: np.ndarray | None = None
):
    """A KinematicsResult with only what contact detection reads: sole poses, specific force, validity."""
    n = next(iter(z.values())).shape[0]
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    nan3 = np.full((n, 3), np.nan)
    sole = {}
    for foot, y in (("left", 0.09), ("right", -0.09)):
        p = np.column_stack([np.zeros(n), np.full(n, y), z[foot]])
        ang = np.zeros(n) if pitch is None or foot not in pitch else pitch[foot]
        sole[foot] = FramePoses(
            f"{foot[0]}_sole", p, Rotation.from_rotvec(np.outer(ang, [0, 1, 0])).as_matrix()
        )
    spec_world = np.tile([0.0, 0.0, 9.81], (n, 1)) if spec is None else spec
    return KinematicsResult(
        t_ns=t_ns,
        total_mass_kg=114.0,
        base_position_world=np.zeros((n, 3)),
        base_rotation_world=np.tile(np.eye(3), (n, 1, 1)),
        com_world=nan3,
        com_velocity_world=None,
        com_acceleration_world=nan3,
        angular_momentum_world=nan3,
        angular_momentum_rate_world=nan3,
        imu_position_world=nan3,
        imu_rotation_world=np.tile(np.eye(3), (n, 1, 1)),
        specific_force_world=spec_world,
        sole=sole,
        ft_frame={},
        below_ft={},
        valid=np.ones(n, bool),
        anchored=False,
        orientation_source="log",
        loop_frames_per_s=0.0,
    )


def _step(n: int, start: int, length: int, height: float = 0.05) -> np.ndarray:
    """A cycloid-like swing: 0 -> height -> 0 over ``length`` frames from ``start``."""
    z = np.zeros(n)
    s = np.arange(length) / (length - 1)
    z[start : start + length] = height * 0.5 * (1 - np.cos(2 * np.pi * s))
    return z


def test_walking_phases_and_edges(cfg) -> None:
    n = 2000
    right = _step(n, 300, 500)  # right foot swings: left single support
    left = _step(n, 1100, 500)  # then the left foot
    z = {"left": left, "right": right}
    cr = detect_contact(_kin(z), cfg)
    assert cr.phase[100] == PHASE_DOUBLE and cr.phase[550] == PHASE_LEFT and cr.phase[1350] == PHASE_RIGHT
    assert cr.phase[1000] == PHASE_DOUBLE and cr.phase[1900] == PHASE_DOUBLE
    # Lift-off and touchdown within a few frames of the height crossing the thresholds.
    p = ContactParams()
    off = np.flatnonzero(np.diff(cr.contact["right"].astype(int)) == -1)
    on = np.flatnonzero(np.diff(cr.contact["right"].astype(int)) == 1)
    assert off.size == 1 and on.size == 1
    assert right[off[0]] <= p.liftoff_height_m < right[off[0] + 1]
    # Touchdown: the first frame both low and slow (the frame before fails one of the two).
    v = cr.vertical_speed_m_s["right"]
    k = on[0] + 1
    assert right[k] < p.touchdown_height_m and abs(v[k]) < p.touchdown_speed_m_s
    assert not (right[k - 1] < p.touchdown_height_m and abs(v[k - 1]) < p.touchdown_speed_m_s)
    # The stance foot is the lower one: always on the ground.
    assert cr.contact["left"][300:800].all()
    assert np.all(cr.height_m["left"][300:800] == 0.0)


def test_hysteresis_and_minimum_duration(cfg) -> None:
    n = 1500
    rng = np.random.default_rng(3)
    p = ContactParams()
    t = np.arange(n) * 1e-3
    # A landed foot resting a few millimetres above the lower one (orientation error times the stride), with
    # slow sub-millimetre wander: it stays on the ground, because lifting off needs upward motion.
    rest = 0.5 * (p.liftoff_height_m + p.touchdown_height_m)
    hover = rest + 0.0003 * np.sin(2 * np.pi * 1.5 * t) + rng.normal(0, 2e-5, n)
    cr = detect_contact(_kin({"left": np.zeros(n), "right": hover}), cfg)
    assert cr.contact["right"].all()
    # The same foot rising at 5 cm/s leaves the ground once above the lift-off height.
    rise = hover.copy()
    rise[800:] = rest + 0.05 * (t[800:] - t[800])
    cr = detect_contact(_kin({"left": np.zeros(n), "right": rise}), cfg)
    assert cr.contact["right"][:790].all() and not cr.contact["right"][850:].any()
    # A 5 ms touch inside a swing is a blip (shorter than min_duration_s): removed.
    z = np.full(n, 0.03)
    z[:100] = 0.0
    z[700:705] = 0.0
    cr = detect_contact(_kin({"left": np.zeros(n), "right": z}), cfg)
    assert not cr.contact["right"][150:].any()


def test_liftoff_is_measured_from_the_resting_height(cfg) -> None:
    """A foot that rested 2 mm above the lower foot's estimate lifts off as soon as it rises a fraction of a
    millimetre from there, moving up; once rising it does not touch down again while still low and slow."""
    n = 1200
    p = ContactParams()
    t = np.arange(n) * 1e-3
    z = np.full(n, 0.002)
    # From frame 600 it accelerates upwards at 4 m/s^2 (a lift-off as the simulator's feet do it).
    z[600:] += 0.5 * 4.0 * (t[600:] - t[600]) ** 2
    cr = detect_contact(_kin({"left": np.zeros(n), "right": z}), cfg)
    off = np.flatnonzero(np.diff(cr.contact["right"].astype(int)) == -1)
    assert cr.contact["right"][:600].all() and off.size == 1
    rise = z[off[0] + 1] - 0.002
    assert p.liftoff_height_m < rise < 0.0005  # well before it climbs the 2 mm offset again
    assert 5 <= off[0] - 600 <= 20  # within 20 ms of leaving, not after the ground estimate's uncertainty
    assert not cr.contact["right"][off[0] + 1 :].any()


def test_tilted_foot_touches_with_its_heel(cfg) -> None:
    n = 600
    # Right sole origin 1 cm up, toe raised by 10 deg: the heel corner (x = -0.11) is 1 cm - 1.9 cm < 0.
    pitch = np.full(n, -np.radians(10.0))
    z = np.full(n, 0.0191)
    cr = detect_contact(_kin({"left": np.zeros(n), "right": z}, pitch={"right": pitch}), cfg)
    assert cr.contact["right"].all()
    cr = detect_contact(_kin({"left": np.zeros(n), "right": z}), cfg)  # flat foot 19 mm up: no contact
    assert not cr.contact["right"].any()


def test_free_fall_means_no_contact(cfg) -> None:
    n = 800
    spec = np.tile([0.0, 0.0, 9.81], (n, 1))
    spec[300:500] = 0.0  # the accelerometer reads nothing: nothing holds the robot
    cr = detect_contact(_kin({"left": np.zeros(n), "right": np.zeros(n)}, spec=spec), cfg)
    assert cr.phase[400] == PHASE_NONE and cr.phase[200] == PHASE_DOUBLE and cr.phase[600] == PHASE_DOUBLE


def test_support_phase_codes() -> None:
    left = np.array([True, True, False, False])
    right = np.array([True, False, True, False])
    np.testing.assert_array_equal(
        support_phase(left, right), [PHASE_DOUBLE, PHASE_LEFT, PHASE_RIGHT, PHASE_NONE]
    )


def test_contact_parameters_from_the_configuration() -> None:
    from grf_audit.errors import ConfigError
    from grf_audit.estimate.contact import contact_params_from_config
    from grf_audit.robot import suralp
    from grf_audit.robot.config import parse_config

    doc = suralp.config_document()
    assert contact_params_from_config(parse_config(doc, suralp.urdf(), "x")) is None
    doc["contact"] = {"touchdown_height_m": 0.008, "feet": {"right": {"liftoff_height_m": 0.003}}}
    per_foot = contact_params_from_config(parse_config(doc, suralp.urdf(), "x"))
    assert per_foot["left"].touchdown_height_m == per_foot["right"].touchdown_height_m == 0.008
    assert per_foot["right"].liftoff_height_m == 0.003
    assert per_foot["left"].liftoff_height_m == ContactParams().liftoff_height_m
    doc["contact"] = {"touchdown_hight_m": 0.008}
    try:
        contact_params_from_config(parse_config(doc, suralp.urdf(), "robot.json"))
    except ConfigError as err:
        assert "touchdown_hight_m" in str(err) and "robot.json" in str(err)
    else:
        raise AssertionError("an unknown contact parameter must be a ConfigError")


def _hysteresis_frame_by_frame(h, v, h_on, h_off, v_on, v_off, h_max, start=0, state=None, capture=None):
    """The rule of ``contact._hysteresis`` applied one frame at a time: the reference for its event loop."""
    n = h.shape[0]
    out = np.zeros(n, dtype=bool)
    if state is None:
        on = bool(np.isfinite(h[start]) and h[start] < h_on)
        rest = float(h[start]) if on else np.inf
    else:
        on, rest = state
    captured = (on, rest)
    for k in range(start, n):
        if k == capture:
            captured = (on, rest)
        hk, vk = float(h[k]), float(v[k])
        if not np.isfinite(hk):
            on = False
        elif on:
            rest = min(rest, hk)
            on = not ((hk - rest > h_off and vk > v_off) or hk > h_max)
        else:
            on = hk < h_on and -v_on < vk <= v_off
            rest = hk
        out[k] = on
    return out, (captured if capture is not None and capture < n else (on, rest))


def test_hysteresis_event_loop_equals_the_frame_by_frame_rule() -> None:
    from grf_audit.estimate.contact import _hysteresis

    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(2, 4000))
        t = np.arange(n) * 1e-3
        h = np.maximum(0.03 * np.sin(2 * np.pi * rng.uniform(0.3, 3.0) * t), 0.0)
        h += 2e-4 * rng.standard_normal(n)
        v = np.gradient(h, 1e-3)
        for arr in (h, v):
            bad = rng.random(n) < 0.005
            arr[bad] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
        start = int(rng.integers(0, n))
        capture = int(rng.integers(start, n)) if rng.random() < 0.7 else None
        state = None if rng.random() < 0.5 else (bool(rng.random() < 0.5), float(rng.uniform(0, 0.01)))
        args = (h, v, 0.004, 0.0001, 0.1, 0.02, 0.01)
        got = np.zeros(n, dtype=bool)
        got_state = _hysteresis(*args, got, start, state, capture)
        want, want_state = _hysteresis_frame_by_frame(*args, start=start, state=state, capture=capture)
        np.testing.assert_array_equal(got, want)
        assert got_state == want_state
    assert want.any() and not want.all()  # the last case has both contact and flight


def test_advanced_window_by_window_is_one_run(cfg) -> None:
    """Overlapping windows, each committing up to where the next one's kept span starts: every kept frame's
    contact as one run over the whole trial gives it."""
    n = 3000
    z = sum(_step(n, s, 250) for s in range(100, n - 300, 600))
    kin = _kin({"left": np.roll(z, 300), "right": z})
    whole = ContactDetector(cfg).advance(kin)
    detector = ContactDetector(cfg)
    cuts = [0, 180, 1100, 1900, n]
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        rows = slice(max(lo - 150, 0), min(hi + 150, n))
        commit = int(kin.t_ns[hi]) if hi < n else None
        got = detector.advance(take_frames(kin, rows, n), commit)
        for f in ("left", "right"):
            np.testing.assert_array_equal(
                got.contact[f][lo - rows.start : hi - rows.start], whole.contact[f][lo:hi]
            )
    assert whole.contact["right"].any() and not whole.contact["right"].all()
