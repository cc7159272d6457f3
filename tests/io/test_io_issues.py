"""Streams with holes, NaNs and confused clocks read completely, each problem listed as a StreamIssue."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer
from synthetic_trial import standing_recording

from grf_audit.io.mcap_writer import sensor_channels, write_mcap
from grf_audit.io.reader import read_log
from grf_audit.io.typestore import IMU, WRENCH_STAMPED, default_typestore
from grf_audit.sim.sensors import SensorStreams, apply_sensor_models
from grf_audit.types import TrialLog

FT = "ft_left"


@pytest.fixture(scope="module")
def streams() -> SensorStreams:
    return apply_sensor_models(standing_recording(1.0), np.random.default_rng(0))


def _write(path: Path, s: SensorStreams, edit=None) -> TrialLog:
    chans = sensor_channels(s)
    if edit is not None:
        chans = [edit(c) for c in chans]
    write_mcap(path, chans, {})
    return read_log(path)


def _kinds(log: TrialLog, topic: str) -> dict[str, list]:
    out: dict[str, list] = {}
    for i in log.issues:
        if i.topic == topic:
            out.setdefault(i.kind, []).append(i)
    return out


def test_clean_stream_has_no_issue(tmp_path: Path, streams: SensorStreams) -> None:
    assert _write(tmp_path / "ok.mcap", streams).issues == ()


def test_nan_and_inf(tmp_path: Path, streams: SensorStreams) -> None:
    w = streams.ft[FT]
    force = w.force_sensor.copy()
    force[100:105, 2] = np.nan
    force[700, 0] = np.inf
    q = streams.joints.position.copy()
    q[300, 4] = np.nan
    gyro = streams.imu.angular_velocity_imu.copy()
    gyro[500:502] = np.nan
    s = replace(
        streams,
        ft={**streams.ft, FT: replace(w, force_sensor=force)},
        joints=replace(streams.joints, position=q),
        imu=replace(streams.imu, angular_velocity_imu=gyro),
    )
    log = _write(tmp_path / "nan.mcap", s)
    runs = _kinds(log, w.topic)["non_finite"]
    assert [(r.start_ns, r.end_ns) for r in runs] == [
        (int(w.t_ns[100]), int(w.t_ns[104])),
        (int(w.t_ns[700]),) * 2,
    ]
    assert "force" in runs[0].detail and "5 sample" in runs[0].detail
    # The audited sensor keeps its NaNs for the detectors; the estimator's references lose the bad samples.
    assert np.isnan(log.wrenches[w.topic].force_sensor[100:105, 2]).all()
    assert log.joints is not None and log.joints.t_ns.size == q.shape[0] - 1
    assert np.isfinite(log.joints.position).all()
    assert log.imu is not None and log.imu.t_ns.size == gyro.shape[0] - 2
    assert _kinds(log, streams.imu.topic)["non_finite"][0].start_ns == int(streams.imu.t_ns[500])


def test_gap_and_early_stop_and_late_start(tmp_path: Path, streams: SensorStreams) -> None:
    w = streams.ft[FT]
    keep = np.r_[0:300, 340:800]  # a 41 ms hole, and the last 200 ms missing
    cut = replace(
        w, t_ns=w.t_ns[keep], force_sensor=w.force_sensor[keep], torque_sensor=w.torque_sensor[keep]
    )
    p = streams.pressure["pressure_right"]
    late = replace(p, t_ns=p.t_ns[150:], normal_force=p.normal_force[150:])
    s = replace(streams, ft={**streams.ft, FT: cut}, pressure={**streams.pressure, "pressure_right": late})
    log = _write(tmp_path / "gap.mcap", s)
    k = _kinds(log, w.topic)
    assert [(g.start_ns, g.end_ns) for g in k["gap"]] == [(int(w.t_ns[299]), int(w.t_ns[340]))]
    assert "0.041 s" in k["gap"][0].detail
    (stop,) = k["stopped_early"]
    assert stop.start_ns == int(w.t_ns[799]) and stop.end_ns == log.end_ns
    (start,) = _kinds(log, p.topic)["started_late"]
    assert start.end_ns == int(p.t_ns[150])
    assert set(_kinds(log, streams.imu.topic)) == set()


def _restamp(topic: str, fn):
    """An edit of one channel's header stamps only (log times untouched)."""

    def edit(c):
        if c.topic != topic:
            return c
        t = fn(c.t_ns.copy())
        sec, nsec = np.divmod(t, 1_000_000_000)
        vals = {
            **c.values,
            "header.stamp.sec": sec.astype(np.int32),
            "header.stamp.nanosec": nsec.astype(np.uint32),
        }
        return replace(c, values=vals)

    return edit


def test_duplicate_and_backward_stamps(tmp_path: Path, streams: SensorStreams) -> None:
    topic = streams.ft[FT].topic

    def fn(t):
        t[200] = t[199]  # duplicated
        t[400], t[401] = t[401], t[400]  # swapped: one step back
        return t

    log = _write(tmp_path / "dup.mcap", streams, _restamp(topic, fn))
    k = _kinds(log, topic)
    assert "1 sample" in k["duplicate_stamps"][0].detail
    assert k["non_monotonic"][0].detail.startswith("1 stamp")
    assert "clock_jump" not in k and "out_of_order" not in k
    t = log.wrenches[topic].t_ns
    assert np.all(np.diff(t) >= 0)  # re-sorted by stamp


def test_clock_jump(tmp_path: Path, streams: SensorStreams) -> None:
    topic = streams.imu.topic

    def fn(t):
        t[600:] += 3_000_000_000
        return t

    log = _write(tmp_path / "jump.mcap", streams, _restamp(topic, fn))
    (j,) = _kinds(log, topic)["clock_jump"]
    assert "+3.000 s" in j.detail and j.start_ns == int(streams.imu.t_ns[599])
    # The log times do not jump: read with them, the stream is clean.
    clean = read_log(tmp_path / "jump.mcap", stamps="log_time")
    assert not [i for i in clean.issues if i.topic == topic]
    assert clean.imu is not None and np.array_equal(clean.imu.t_ns, streams.imu.t_ns)


def test_out_of_order_messages(tmp_path: Path) -> None:
    store = default_typestore()
    T = store.types
    path = tmp_path / "ooo.mcap"
    log_t = np.arange(50, dtype=np.int64) * 10_000_000 + 1_000_000_000
    log_t[[20, 21]] = log_t[[21, 20]]  # recorded in the wrong order
    vec = T["geometry_msgs/msg/Vector3"]
    with open(path, "wb") as f:
        w = Writer(f)
        w.start("ros2", "test")
        sid = w.register_schema(WRENCH_STAMPED, "ros2msg", b"")
        cid = w.register_channel("/ft", "cdr", sid)
        for i, t in enumerate(log_t.tolist()):
            sec, nsec = divmod(t, 1_000_000_000)
            hdr = T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="s"
            )
            msg = T[WRENCH_STAMPED](
                header=hdr,
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=vec(x=0.0, y=0.0, z=float(i)), torque=vec(x=0.0, y=0.0, z=0.0)
                ),
            )
            w.add_message(
                cid, log_time=t, data=bytes(store.serialize_cdr(msg, WRENCH_STAMPED)), publish_time=t
            )
        w.finish()
    log = read_log(path)
    k = _kinds(log, "/ft")
    assert k["out_of_order"][0].detail.startswith("1 message") and k["non_monotonic"]
    fz = log.wrenches["/ft"].force_sensor[:, 2]
    assert fz[20] == 21.0 and fz[21] == 20.0  # sorted by stamp: each value keeps its own time
    assert IMU not in {t.msgtype for t in log.topics}
