"""estimates.mcap: the audit's estimates as ROS 2 messages, read back by the mcap library and by rosbags."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from grf_audit.audit import run_audit
from grf_audit.io.typestore import default_typestore


@pytest.fixture(scope="module")
def audited(tmp_path_factory, sim_trials):
    out = tmp_path_factory.mktemp("est")
    run_audit(sim_trials["faulty"], out, show_progress=False, mcap_out=True)
    return out


def test_estimates_mcap_holds_the_parquet_values_by_mcap_and_by_rosbags(audited):
    est = pd.read_parquet(audited / "estimates.parquet")
    report = json.loads((audited / "report.json").read_text())
    store = default_typestore()
    got: dict[str, list] = {}
    with open(audited / "estimates.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            msg = store.deserialize_cdr(message.data, schema.name)
            got.setdefault(channel.topic, []).append((message.log_time, msg))
    for foot in ("left", "right"):
        wrench = got[f"/grf_audit/{foot}/wrench"]
        t = np.array([m[0] for m in wrench])
        assert np.array_equal(t, est["t_ns"].to_numpy())
        stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in wrench])
        assert np.array_equal(stamps, t)
        assert {m.header.frame_id for _, m in wrench} == {
            report["robot"]["config"]["feet"][foot]["sole_frame"]
        }
        values = np.array(
            [
                [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]
                for w in (m.wrench for _, m in wrench)
            ]
        )
        cols = [f"{foot}.{c}" for c in ("fx", "fy", "fz", "mx", "my", "mz")]
        assert np.array_equal(values, est[cols].to_numpy(), equal_nan=True)
        contact = np.array([m.data for _, m in got[f"/grf_audit/{foot}/contact"]])
        assert np.array_equal(contact, est[f"{foot}.contact"].to_numpy())
        assert 0 < contact.mean() < 1  # a walk: each foot both on the ground and in the air

    # The findings: ft_right's Fz bias from 1.5 s is an ERROR from its onset on, the other sensors stay OK.
    diagnostics = got["/diagnostics"]
    start_ns = report["log"]["start_ns"]
    finding = next(s for s in report["sensors"] if s["sensor"] == "ft_right")["findings"][0]
    for t_ns, arr in diagnostics:
        levels = {s.name.removeprefix("grf_audit: "): s.level for s in arr.status}
        assert set(levels) == {s["sensor"] for s in report["sensors"]}
        active = (t_ns - start_ns) * 1e-9 >= finding["start_s"]
        assert levels["ft_right"] == (2 if active else 0)
        assert all(v == 0 for k, v in levels.items() if k != "ft_right")
    last = {s.name: s for s in diagnostics[-1][1].status}["grf_audit: ft_right"]
    assert last.message == finding["text"] and last.values[0].key == "fz bias"

    # rosbags' own reader sees the same messages.
    with AnyReader([audited / "estimates.mcap"], default_typestore=store) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {k: len(v) for k, v in got.items()}
        conn = [c for c in reader.connections if c.topic == "/grf_audit/right/wrench"]
        fz = np.array(
            [reader.deserialize(raw, c.msgtype).wrench.force.z for c, _, raw in reader.messages(conn)]
        )
        assert np.array_equal(fz, est["right.fz"].to_numpy())


def test_estimates_mcap_written_in_blocks_holds_the_same_messages(audited, tmp_path, monkeypatch):
    """A long trial is written a block of frames at a time: the same messages, in time order, whatever the block."""
    import grf_audit.io.estimates_mcap as em

    report = json.loads((audited / "report.json").read_text())
    monkeypatch.setattr(em, "BLOCK_ROWS", 700)
    stats = em.write_estimates_mcap(audited / "estimates.parquet", tmp_path / "blocks.mcap", report)
    assert stats.chunks > 4

    def messages(path):
        with open(path, "rb") as f:
            return [
                (c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(log_time_order=True)
            ]

    blocked = messages(tmp_path / "blocks.mcap")
    assert blocked == messages(audited / "estimates.mcap")
    with open(tmp_path / "blocks.mcap", "rb") as f:
        chunks = list(make_reader(f).get_summary().chunk_indexes)
    chunks.sort(key=lambda c: c.chunk_start_offset)
    # Chunks follow each other in time, none overlapping: the findings' messages went with their frames.
    assert all(a.message_end_time <= b.message_start_time for a, b in zip(chunks, chunks[1:], strict=False))
