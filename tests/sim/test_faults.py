"""Fault syntax, injection (exactly the targeted channel, only in the interval) and faults.json."""

from __future__ import annotations

import grf_audit_schemas
import jsonschema
import numpy as np
import pytest
from synthetic_trial import standing_recording

from grf_audit.sim.faults import (
    FAULT_TYPES,
    FaultSpec,
    faults_from_json,
    faults_to_json,
    inject_faults,
    parse_fault,
)
from grf_audit.sim.sensors import apply_sensor_models

STREAMS = apply_sensor_models(standing_recording(2.0), np.random.default_rng(0))
T0 = STREAMS.start_ns


def test_parse_examples() -> None:
    f = parse_fault("ft_right.fz:bias:+80@3.0-8.0")
    assert f == FaultSpec("ft_right", "fz", "bias", 80.0, 3.0, 8.0)
    assert parse_fault("pressure_left.p2:stuck@4") == FaultSpec(
        "pressure_left", "p2", "stuck", None, 4.0, None
    )
    assert parse_fault("ft_left:dropout@5-5.5").channels == ("fx", "fy", "fz", "tx", "ty", "tz")
    assert parse_fault("ft_left.tx:spikes:30") == FaultSpec("ft_left", "tx", "spikes", 30.0, 0.0, None)
    for text in ["ft_right.fz:bias:+80@3-8", "pressure_right.*:gain:0.5@1", "ft_left.fx:drift:-2.5@2"]:
        f = parse_fault(text)
        assert parse_fault(f.spec()) == f


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("ft_right.fz", "expected SENSOR"),
        ("imu.x:bias:1", "unknown sensor 'imu'"),
        ("ft_right.p1:bias:1", "no channel 'p1'"),
        ("ft_right.fz:wobble:1", "unknown type 'wobble'"),
        ("ft_right.fz:bias", "needs a magnitude"),
        ("ft_right.fz:stuck:3", "takes no magnitude"),
        ("ft_right.fz:dropout@1-2", "without a channel"),
        ("ft_right.fz:bias:abc", "not a number"),
        ("ft_right.fz:noise:-1", "positive magnitude"),
        ("ft_right.fz:saturation:0", "positive magnitude"),
        ("ft_right.fz:bias:1@5-4", "must be after start"),
        ("ft_right.fz:bias:nan", "not finite"),
    ],
)
def test_bad_specs_raise_value_error(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        parse_fault(text)
    assert text in str(err.value)


MAGNITUDES = {
    "bias": 80.0,
    "drift": 50.0,
    "gain": 0.5,
    "noise": 20.0,
    "saturation": 300.0,
    "spikes": 200.0,
    "delay": 0.05,
}


def _matrix(streams, sensor):  # (t_ns, (n, c)) of a sensor's channels
    if sensor.startswith("ft"):
        w = streams.ft[sensor]
        return w.t_ns, np.hstack([w.force_sensor, w.torque_sensor])
    p = streams.pressure[sensor]
    return p.t_ns, p.normal_force


@pytest.mark.parametrize("kind", [k for k in FAULT_TYPES if k != "crosstalk"])  # fz's own: below
@pytest.mark.parametrize(("sensor", "channel", "col"), [("ft_right", "fz", 2), ("pressure_left", "p3", 2)])
def test_each_fault_changes_only_its_channel_in_its_interval(
    kind: str, sensor: str, channel: str, col: int
) -> None:
    ch = "*" if kind == "dropout" else channel
    magnitude = MAGNITUDES.get(kind)
    if kind == "saturation":  # clip below the signal's peak so that clipping shows
        t_all, v_all = _matrix(STREAMS, sensor)
        rel_all = (t_all - T0) * 1e-9
        magnitude = float(np.floor(0.9 * v_all[(rel_all >= 0.5) & (rel_all < 1.2), col].max()))
    fault = FaultSpec(sensor, ch, kind, magnitude, 0.5, 1.2)
    out = inject_faults(STREAMS, [fault], np.random.default_rng(1))
    for name in STREAMS.ft.keys() | STREAMS.pressure.keys():
        if name != sensor:
            t0, v0 = _matrix(STREAMS, name)
            t1, v1 = _matrix(out, name)
            np.testing.assert_array_equal(t0, t1)
            np.testing.assert_array_equal(v0, v1)
    np.testing.assert_array_equal(out.imu.specific_force_imu, STREAMS.imu.specific_force_imu)
    t0, v0 = _matrix(STREAMS, sensor)
    t1, v1 = _matrix(out, sensor)
    rel = (t0 - T0) * 1e-9
    inside = (rel >= 0.5) & (rel < 1.2)
    if kind == "dropout":
        np.testing.assert_array_equal(t1, t0[~inside])
        np.testing.assert_array_equal(v1, v0[~inside])
        return
    np.testing.assert_array_equal(t1, t0)
    others = [c for c in range(v0.shape[1]) if c != col]
    np.testing.assert_array_equal(v1[:, others], v0[:, others])
    np.testing.assert_array_equal(v1[~inside, col], v0[~inside, col])
    x0, x1 = v0[inside, col], v1[inside, col]
    m = fault.magnitude
    if kind == "bias":
        np.testing.assert_allclose(x1 - x0, m)
    elif kind == "drift":
        np.testing.assert_allclose(x1 - x0, m * (rel[inside] - 0.5), atol=1e-9)
    elif kind == "gain":
        np.testing.assert_allclose(x1, x0 * m)
    elif kind == "stuck":
        assert np.all(x1 == x0[0]) and np.ptp(x0) > 0
    elif kind == "noise":
        assert 0.8 * m < (x1 - x0).std() < 1.2 * m
    elif kind == "saturation":
        assert x1.max() <= m and np.any(x0 > m) and np.all(x1[x0 <= m] == x0[x0 <= m])
    elif kind == "spikes":
        hit = x1 != x0
        assert hit.sum() == round(5.0 * 0.7)
        np.testing.assert_allclose(np.abs(x1[hit] - x0[hit]), m)
    elif kind == "delay":
        lag = round(m * 1000)  # samples at 1 kHz
        idx = np.flatnonzero(inside)
        np.testing.assert_array_equal(x1, v0[idx - lag, col])


def test_crosstalk_adds_a_share_of_fz_to_its_channel_only() -> None:
    fault = parse_fault("ft_left.fx:crosstalk:0.1@0.5-1.2")
    out = inject_faults(STREAMS, [fault], np.random.default_rng(0))
    t0, v0 = _matrix(STREAMS, "ft_left")
    _, v1 = _matrix(out, "ft_left")
    inside = ((t0 - T0) * 1e-9 >= 0.5) & ((t0 - T0) * 1e-9 < 1.2)
    np.testing.assert_allclose(v1[inside, 0] - v0[inside, 0], 0.1 * v0[inside, 2])
    assert np.all(np.abs(v1[inside, 0] - v0[inside, 0]) > 10.0)  # standing: fz ~ +m g / 2 on each sensor
    np.testing.assert_array_equal(v1[~inside, 0], v0[~inside, 0])
    np.testing.assert_array_equal(v1[:, 1:], v0[:, 1:])
    np.testing.assert_array_equal(_matrix(out, "ft_right")[1], _matrix(STREAMS, "ft_right")[1])
    assert parse_fault(fault.spec()) == fault
    for bad, why in [
        ("ft_left.fz:crosstalk:0.1", "other channels"),
        ("ft_left:crosstalk:0.1", "other channels"),
        ("pressure_left.p1:crosstalk:0.1", "F/T sensor"),
        ("ft_left.fx:crosstalk:0", "non-zero"),
        ("ft_left.fx:crosstalk", "needs a magnitude"),
    ]:
        with pytest.raises(ValueError, match=why):
            parse_fault(bad)


def test_faults_apply_in_order_and_whole_sensor() -> None:
    out = inject_faults(
        STREAMS, [parse_fault("ft_left:gain:2"), parse_fault("ft_left.fz:bias:10")], np.random.default_rng(0)
    )
    np.testing.assert_allclose(out.ft["ft_left"].torque_sensor, 2 * STREAMS.ft["ft_left"].torque_sensor)
    np.testing.assert_allclose(
        out.ft["ft_left"].force_sensor[:, 2], 2 * STREAMS.ft["ft_left"].force_sensor[:, 2] + 10
    )


def test_faults_json_validates_against_its_schema() -> None:
    schema = grf_audit_schemas.load("faults")
    faults = [
        parse_fault(t)
        for t in [
            "ft_right.fz:bias:+80@3.0-8.0",
            "pressure_left.p2:stuck@4",
            "ft_left:dropout@5-5.5",
            "pressure_right.*:noise:3",
            "ft_left.fx:crosstalk:-0.1@2",
        ]
    ]
    doc = faults_to_json(faults)
    jsonschema.validate(doc, schema)
    jsonschema.validate([], schema)
    assert doc[1] == {
        "sensor": "pressure_left",
        "channel": "p2",
        "type": "stuck",
        "start_s": 4.0,
        "end_s": None,
        "magnitude": None,
    }
    assert faults_from_json(doc) == tuple(faults)
    for bad in [
        [{**doc[0], "channel": "p1"}],  # not an F/T channel
        [{**doc[2], "channel": "fz"}],  # dropout is whole messages
        [{**doc[1], "magnitude": 3.0}],  # stuck has no magnitude
        [{**doc[0], "magnitude": None}],
        [{k: v for k, v in doc[0].items() if k != "end_s"}],
        [{**doc[3], "magnitude": -1.0}],
        [{**doc[4], "channel": "fz"}],  # cross-talk of fz into itself is a gain
        [{**doc[4], "sensor": "pressure_left", "channel": "p1"}],
        [{**doc[4], "magnitude": 0}],
    ]:
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)
