"""The recording written in pieces while a trial is estimated (``grf_audit.viz.writer``, ``viz.RecordingWriter``)
holds what one whole-trial ``write_recording`` gives; the writer process's errors come back as one line."""

from __future__ import annotations

import os

os.environ["RERUN_TELEMETRY_ENABLED"] = "no"  # before rerun is imported anywhere

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import test_viz as tv
from conftest import verify_rrd

from grf_audit.errors import InputError
from grf_audit.stream import take_frames
from grf_audit.viz import rerun as viz
from grf_audit.viz.rerun import RecordingWriter, RerunTarget, write_recording
from grf_audit.viz.writer import _Truth

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"


def _rows(path: Path) -> tuple[dict[str, dict[str, list]], dict[str, dict[str, list]]]:
    tables, static = tv._read(path)
    return {e: t.to_pydict() for e, t in tables.items()}, static


@pytest.mark.parametrize("full_rate_rows", [None, 1000])  # every frame; bins of 6 frames
def test_pieces_give_the_whole_recording(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, full_rate_rows: int | None
) -> None:
    if full_rate_rows is not None:
        monkeypatch.setattr(viz, "FULL_RATE_MAX_ROWS", full_rate_rows)
    trial = tv._trial()
    robot = tv._robot_with_body()
    whole = tmp_path / "whole.rrd"
    write_recording(RerunTarget(save_path=whole), robot=robot, **trial)

    t = trial["t_ns"]
    n = t.size
    idx = viz.decimate(t, robot.rate_hz)  # the scene's frames, as the whole call picks them
    pieces = tmp_path / "pieces.rrd"
    with RecordingWriter(
        RerunTarget(save_path=pieces),
        recording_name=trial["recording_name"],
        t_ns=t,
        series=trial["series"],
        start_ns=trial["start_ns"],
        robot=robot,
    ) as w:
        sent = 0
        paths = list(w.lines)
        for b in (700, 1301, 2222, n):  # window ends that are not bin ends: the writer keeps the rest
            end = w.series_end(b)
            w.send_series(sent, end, paths[:1])
            sent = end
        w.send_series(0, n, paths[1:])
        for lo, hi in ((0, 10), (10, 41), (41, idx.size)):  # the scene in blocks of decimated frames
            w.send_robot(take_frames(robot, idx[lo:hi], n), t[idx[lo:hi]])
        w.send_phases(trial["phases"])
        w.send_conclusion(trial["findings"], trial["summary_markdown"])

    got, got_static = _rows(pieces)
    want, want_static = _rows(whole)
    assert set(got) == set(want)
    for entity, columns in want.items():
        assert got[entity].keys() == columns.keys(), entity
        for name, values in columns.items():
            if "RowId" not in name:
                assert repr(got[entity][name]) == repr(values), (entity, name)  # NaN included
    assert got_static.keys() == want_static.keys()


def test_a_series_range_falls_on_bins(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(viz, "FULL_RATE_MAX_ROWS", 1000)
    trial = tv._trial()
    with RecordingWriter(
        RerunTarget(save_path=tmp_path / "a.rrd"),
        recording_name="x",
        t_ns=trial["t_ns"],
        series=trial["series"],
    ) as w:
        assert w.bin_frames == 6
        assert w.series_end(700) == 696 and w.series_end(tv.N) == tv.N
        with pytest.raises(ValueError, match="bins of 6"):
            w.send_series(0, 700)
        with pytest.raises(ValueError, match="bins of 6"):
            w.send_series(5, 696)
    verify_rrd(tmp_path / "a.rrd")  # a recording left with its layout only is still one Rerun reads


def test_truth_by_block_is_the_whole_interpolation(tmp_path: Path) -> None:
    path = SAMPLES / "walk_healthy.truth.parquet"
    table = pq.read_table(path)
    tt = table.column("t_ns").to_numpy()
    rng = np.random.default_rng(0)
    # Frames before, inside and after the sidecar's span, on a clock of their own.
    t = np.sort(rng.integers(int(tt[0]) - 10**8, int(tt[-1]) + 10**8, 20_000))
    truth = _Truth(path, t, tmp_path)
    names = ["left.fz", "right.mx", "left.p1.fz"]
    truth.copy(names)
    for name in names:
        whole = np.interp(t, tt, table.column(name).to_numpy().astype(np.float64))
        blocks = np.concatenate([truth.read(name, a, min(a + 997, t.size)) for a in range(0, t.size, 997)])
        np.testing.assert_array_equal(blocks, whole)
    assert np.isnan(truth.read("not.a.column", 0, 3)).all()
    assert _Truth(tmp_path / "missing.parquet", t, tmp_path).columns == set()


@pytest.mark.parametrize("parallel", ["1", "0"])
def test_writer_errors_are_one_line_and_leave_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, parallel: str
) -> None:
    from grf_audit.audit import run_audit

    monkeypatch.setenv("GRF_AUDIT_PARALLEL", parallel)
    out = tmp_path / "out"
    bad = RerunTarget(save_path=tmp_path / "no_such_dir" / "x.rrd")
    with pytest.raises(InputError, match="no_such_dir.*does not exist"):
        run_audit(SAMPLES / "walk_healthy.mcap", out, rerun=bad, show_progress=False)
    assert not out.exists()


def test_parallel_and_inline_writers_give_the_same_recording(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The writer in a helper process or in the audit's: the same recording, report and estimates."""
    import pyarrow.parquet as pq

    from grf_audit.audit import run_audit

    results = {}
    for parallel in ("1", "0"):
        monkeypatch.setenv("GRF_AUDIT_PARALLEL", parallel)
        out = tmp_path / parallel
        run_audit(SAMPLES / "walk_ft_right_bias.mcap", out, show_progress=False, window_s=3.0)
        estimates = pq.read_table(out / "estimates.parquet")
        results[parallel] = (
            _rows(out / "walk_ft_right_bias.rrd"),
            (out / "report.json").read_bytes(),
            estimates,
        )
    (a, a_static), report_a, est_a = results["1"]
    (b, b_static), report_b, est_b = results["0"]
    assert report_a == report_b
    assert est_a.schema.equals(est_b.schema) and est_a.to_pandas().equals(est_b.to_pandas())  # NaN == NaN
    assert a.keys() == b.keys() and a_static.keys() == b_static.keys()
    for entity in a:
        for name in a[entity]:
            if "RowId" not in name:
                assert repr(a[entity][name]) == repr(b[entity][name]), (entity, name)


def test_rerun_switched_off_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from grf_audit.errors import GrfAuditError

    monkeypatch.setenv("RERUN", "off")  # Rerun's kill switch: it would write nothing without a word
    trial = tv._trial()
    with pytest.raises(GrfAuditError, match=r"RERUN=off"):
        write_recording(RerunTarget(save_path=tmp_path / "a.rrd"), **trial)
    assert not list(tmp_path.iterdir())


def test_a_viewer_that_is_not_there_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A live viewer is fed from the audit's own process (Rerun's network client hangs in a forked child):
    nobody listening gives Rerun's give-up after a few seconds as one line, and no outputs."""
    import socket

    from grf_audit.audit import run_audit
    from grf_audit.errors import GrfAuditError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(viz, "_FLUSH_TIMEOUT_S", 5.0)  # how long the audit waits for an absent viewer
    out = tmp_path / "out"
    target = RerunTarget(connect_url=f"rerun+http://127.0.0.1:{port}/proxy")
    with pytest.raises(GrfAuditError, match="could not send the recording to the Rerun viewer at"):
        run_audit(SAMPLES / "walk_healthy.mcap", out, rerun=target, show_progress=False)
    assert not out.exists()
