"""``grf-audit inspect`` shows each audit stream's rate, span, gaps and other issues (table and --json)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from grf_audit_cli.main import main
from synthetic_trial import standing_recording

from grf_audit.io.checks import MAX_LISTED
from grf_audit.io.inspect import format_inspect, inspect_log
from grf_audit.io.mcap_writer import write_sensor_streams
from grf_audit.io.reader import read_log
from grf_audit.sim.faults import inject_faults, parse_fault
from grf_audit.sim.sensors import SensorStreams, apply_sensor_models

FT = "/ft/left"
PRESSURE = "/foot_pressure/right"


@pytest.fixture(scope="module")
def streams() -> SensorStreams:
    return apply_sensor_models(standing_recording(1.0), np.random.default_rng(3))


def _topic(d: dict, topic: str) -> dict:
    (row,) = [t for t in d["topics"] if t["topic"] == topic]
    return row


def _faulty(streams: SensorStreams) -> SensorStreams:
    """A 100 ms F/T dropout (the simulator's own fault) and a run of NaN in a pressure stream."""
    s = inject_faults(streams, [parse_fault("ft_left:dropout@0.3-0.4")], np.random.default_rng(0))
    p = s.pressure["pressure_right"]
    nf = p.normal_force.copy()
    nf[500:504, 1] = np.nan
    return replace(s, pressure={**s.pressure, "pressure_right": replace(p, normal_force=nf)})


def test_clean_log_checked_and_clean(tmp_path: Path, streams: SensorStreams) -> None:
    path = tmp_path / "clean.mcap"
    write_sensor_streams(path, streams)
    d = inspect_log(path)
    assert d["stream_issues"] == [] and d["streams_error"] is None and d["audit"]["ready"]
    assert d["stamps"] == "header"
    for t in d["topics"]:
        assert t["checked"] and t["gaps"] == 0 and t["issues"] == {}
        assert t["stamp_rate_hz"] == pytest.approx(1000.0)
        assert t["duration_s"] == pytest.approx(0.999)
    assert "stream issues (header stamps, the audit's streams only): none" in format_inspect(d)


def test_dropout_and_nan_are_shown(tmp_path: Path, streams: SensorStreams) -> None:
    s = _faulty(streams)
    path = tmp_path / "faulty.mcap"
    write_sensor_streams(path, s)
    d = inspect_log(path)
    ft = _topic(d, FT)
    kept = s.ft["ft_left"].t_ns
    assert ft["count"] == kept.size < streams.ft["ft_left"].t_ns.size
    assert ft["gaps"] == 1 and ft["issues"] == {}
    # Count over span is diluted by the hole; the sampling rate is not.
    assert ft["rate_hz"] < 950 and ft["stamp_rate_hz"] == pytest.approx(1000.0)
    assert _topic(d, PRESSURE)["gaps"] == 0 and _topic(d, PRESSURE)["issues"] == {"non_finite": 1}
    (gap,) = [i for i in d["stream_issues"] if i["kind"] == "gap"]
    hole = int(np.flatnonzero(np.diff(kept) > 2_000_000)[0])
    assert gap["topic"] == FT
    assert gap["start_s"] == pytest.approx((kept[hole] - d["start_ns"]) * 1e-9, abs=1e-6)
    assert gap["end_s"] == pytest.approx((kept[hole + 1] - d["start_ns"]) * 1e-9, abs=1e-6)
    # Exactly the issues the audit's reader finds (and its report lists), on the same time origin.
    log = read_log(path)
    assert d["start_ns"] == log.start_ns
    assert [(i["topic"], i["kind"], i["detail"]) for i in d["stream_issues"]] == [
        (i.topic, i.kind, i.detail) for i in log.issues
    ]
    text = format_inspect(d)
    assert f"{FT}  gap  {gap['start_s']:.3f}-{gap['end_s']:.3f} s  no sample for" in text
    assert f"{PRESSURE}  non_finite" in text
    assert f"{FT}: samples at 1000.0 Hz (header stamps)" in text
    row = next(line for line in text.splitlines() if line.strip().startswith(FT))
    assert row.split()[-2:] == ["1", "none"]  # gaps, other issues
    prow = next(line for line in text.splitlines() if line.strip().startswith(PRESSURE))
    assert prow.split()[-3:] == ["0", "non_finite", "1"]


def test_gap_count_includes_the_ones_not_listed(tmp_path: Path, streams: SensorStreams) -> None:
    n_holes = MAX_LISTED + 7
    faults = [
        parse_fault(f"ft_left:dropout@{0.1 + 0.03 * k:.3f}-{0.11 + 0.03 * k:.3f}") for k in range(n_holes)
    ]
    s = inject_faults(streams, faults, np.random.default_rng(0))
    path = tmp_path / "holes.mcap"
    write_sensor_streams(path, s)
    d = inspect_log(path)
    assert _topic(d, FT)["gaps"] == n_holes
    assert sum(i["topic"] == FT for i in d["stream_issues"]) == MAX_LISTED  # the reader lists up to this


def test_cli_json_and_table(tmp_path: Path, streams: SensorStreams, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "faulty.mcap"
    write_sensor_streams(path, _faulty(streams))
    assert main(["inspect", "--json", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == json.loads(json.dumps(inspect_log(path)))
    assert _topic(out, FT)["gaps"] == 1 and {i["kind"] for i in out["stream_issues"]} == {"gap", "non_finite"}
    assert main(["inspect", str(path)]) == 0
    text = capsys.readouterr().out
    assert "gaps" in text and f"{FT}  gap" in text


def test_configured_topic_absent(tmp_path: Path, streams: SensorStreams) -> None:
    """The log's configuration names a pressure topic the log lacks: missing, and the rest still checked."""
    s = _faulty(streams)
    s = replace(s, pressure={k: v for k, v in s.pressure.items() if k != "pressure_right"})
    path = tmp_path / "no_right_pressure.mcap"
    write_sensor_streams(path, s)  # carries the simulated robot's configuration, which names it
    d = inspect_log(path)
    assert d["robot_config"] and not d["audit"]["ready"]
    assert any(PRESSURE in m for m in d["audit"]["missing"])
    assert _topic(d, FT)["checked"] and _topic(d, FT)["gaps"] == 1
    assert "missing signals" in format_inspect(d)


def test_undecodable_streams(tmp_path: Path, streams: SensorStreams, capsys: pytest.CaptureFixture) -> None:
    """Indexes read, a chunk does not: the topics are listed, the error is said, exit 2 (bad input)."""
    good = tmp_path / "good.mcap"
    write_sensor_streams(good, streams)
    data = bytearray(good.read_bytes())
    at = data.index(b"zstd") + 4000  # inside the first chunk's compressed records
    data[at : at + 64] = bytes(64)
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    d = inspect_log(path)
    assert d["streams_error"] and "chunk at byte" in d["streams_error"] and not d["audit"]["ready"]
    assert d["stream_issues"] == [] and not any(t["checked"] for t in d["topics"])
    assert main(["inspect", str(path)]) == 2
    cap = capsys.readouterr()
    assert FT in cap.out and "do not read" in cap.out
    (line,) = cap.err.strip().splitlines()
    assert str(path) in line and "chunk at byte" in line
