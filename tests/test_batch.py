"""Fleets of logs: finding the logs, up-to-date reports, a batch on a local Dask cluster on loopback, and the
fleet page (each log linked to its report; per sensor channel the offset and findings across the logs)."""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import needs_chromium, pixels_near, screenshot, verify_rrd

from grf_audit import __version__
from grf_audit.batch import LogOutcome, find_logs, fleet_table, output_names, run_batch, up_to_date_report
from grf_audit.errors import InputError
from grf_audit.progress import Progress, progress_enabled

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
HOSTILE = "<script>.mcap"


def _touch(p: Path, data: bytes = b"x") -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(data)
    return p


def test_find_logs_directories_globs_and_list_files(tmp_path):
    a = _touch(tmp_path / "fleet" / "day1" / "a.mcap")
    b = _touch(tmp_path / "fleet" / "day2" / "b.bag")
    bag2 = tmp_path / "fleet" / "day2" / "c"
    _touch(bag2 / "metadata.yaml")
    _touch(bag2 / "c_0.mcap")  # part of the rosbag2 recording, not a log of its own
    _touch(tmp_path / "fleet" / "notes.txt")
    _touch(tmp_path / "fleet" / "out" / "old.mcap")  # inside the output folder: excluded
    assert find_logs(tmp_path / "fleet", exclude=tmp_path / "fleet" / "out") == [a, b, bag2]
    assert find_logs(str(tmp_path / "fleet" / "*" / "*.mcap"), exclude=tmp_path / "fleet" / "out") == [a]
    listing = tmp_path / "logs.txt"
    listing.write_text(
        "# the fleet of the day\nfleet/day2/b.bag\n\nfleet/day1/a.mcap  # again below\n" + str(a)
    )
    assert find_logs([listing, b]) == [b, a]  # relative to the list file; duplicates once, first place kept
    with pytest.raises(InputError, match="no such file"):
        find_logs(tmp_path / "missing.mcap")
    with pytest.raises(InputError, match="matches no file"):
        find_logs(str(tmp_path / "*.nothing"))
    listing.write_text("fleet/day1/missing.mcap\n")
    with pytest.raises(InputError, match="line 1"):
        find_logs(listing)


def test_output_names_disambiguate_equal_stems(tmp_path):
    x, y, z = tmp_path / "d1" / "walk.mcap", tmp_path / "d2" / "walk.mcap", tmp_path / "run.orig.bag"
    names = output_names([x, y, z])
    assert names[z] == "run"
    assert names[x] != names[y] and names[x].startswith("walk-") and names[y].startswith("walk-")
    assert output_names([x, y]) == {x: names[x], y: names[y]}  # stable: a hash of the path, not an order


def test_report_up_to_date_needs_newer_report_same_model_config_and_version(tmp_path):
    log = _touch(tmp_path / "walk.mcap")
    config = _touch(tmp_path / "robot.json", b"{}")
    sub = tmp_path / "out" / "walk"
    sub.mkdir(parents=True)
    report = sub / "report.json"
    report.write_text(json.dumps({"tool": {"version": __version__}, "estimator": {"model": "centroidal"}}))
    entry = {"log": str(log), "config": str(config), "model": "centroidal", "tool": __version__}
    t = log.stat().st_mtime_ns
    os.utime(config, ns=(t, t))
    os.utime(report, ns=(t + 10**9, t + 10**9))
    assert up_to_date_report(log, sub, config, "centroidal", entry) is not None
    assert up_to_date_report(log, sub, config, "paper", entry) is None  # another model
    assert up_to_date_report(log, sub, None, "centroidal", entry) is None  # run with another config before
    assert up_to_date_report(log, sub, config, "centroidal", None) is None  # no record of a finished run
    os.utime(config, ns=(t + 2 * 10**9, t + 2 * 10**9))
    assert up_to_date_report(log, sub, config, "centroidal", entry) is None  # config edited since
    os.utime(config, ns=(t, t))
    os.utime(log, ns=(t + 3 * 10**9, t + 3 * 10**9))
    assert up_to_date_report(log, sub, config, "centroidal", entry) is None  # log rewritten since


def test_progress_off_unless_a_terminal():
    assert not progress_enabled(io.StringIO())
    with Progress(stream=io.StringIO()) as off:
        assert not off.enabled
        off.add_task("audit", total=3, unit="log").advance()  # a no-op, not an error
    pytest.importorskip("rich")
    buf = io.StringIO()
    with Progress(enabled=True, stream=buf) as on:
        task = on.add_task("audit", total=4, unit="log")
        task.advance(2)
    text = buf.getvalue()
    assert "audit" in text and "2/4" in text and "log/s" in text


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        scheduler_kwargs={"dashboard": False},
        silence_logs=50,
    ) as c:
        yield c


def test_batch_on_local_cluster(tmp_path, cluster):
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in ("walk_healthy.mcap", "walk_ft_right_bias.mcap"):
        shutil.copy(SAMPLES / name, logs / name)
    (logs / HOSTILE).write_bytes(b"not a recording at all\n")
    out = tmp_path / "out"
    address = cluster.scheduler_address
    assert address.startswith("tcp://127.0.0.1:")

    res = run_batch(logs, out, scheduler=address, progress=False)
    by = {o.name: o for o in res.logs}
    assert {n: o.status for n, o in by.items()} == {
        "walk_healthy": "audited",
        "walk_ft_right_bias": "audited",
        "<script>": "error",
    }
    assert "not an MCAP file" in by["<script>"].message and "\n" not in by["<script>"].message
    assert by["walk_ft_right_bias"].faulty == ("ft_right",) and by["walk_healthy"].faulty == ()
    assert (out / "walk_healthy" / "report.json").is_file()
    verify_rrd(out / "walk_healthy" / "walk_healthy.rrd")
    assert res.exit_code == 2

    fleet = pd.read_parquet(out / "fleet.parquet")
    assert list(fleet.columns) == list(pd.read_csv(out / "fleet.csv").columns)
    assert len(fleet) == 4 + 4 + 1  # four sensors per audited log, one row for the failed one
    starts = fleet["log_start_ns"].dropna().tolist()
    assert starts == sorted(starts) and fleet["status"].iloc[-1] == "error"  # by start time, failures last
    report = json.loads((out / "walk_ft_right_bias" / "report.json").read_text())
    right = fleet[(fleet["name"] == "walk_ft_right_bias") & (fleet["sensor"] == "ft_right")].iloc[0]
    assert right["log_start_ns"] == report["log"]["start_ns"]  # exact to the nanosecond
    assert right["status"] == "faulty" and right["finding_types"] == "bias" and right["first_onset_s"] > 0
    page = (out / "fleet.html").read_text()
    assert "<script" not in page and "&lt;script&gt;" in page
    # Each audited log links to its own report (relative: the folder can move); the failed one to nothing.
    assert '<a href="walk_healthy/report.html">walk_healthy</a>' in page
    assert '<a href="walk_ft_right_bias/report.html">' in page and page.count("<a href=") == 2
    assert page.index("walk_healthy/report.html") < page.index(
        "&lt;script&gt;"
    )  # by start time, failure last
    assert "first_onset_s" not in page  # no dump of the table: it is in fleet.csv
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary file left

    mtime = (out / "walk_healthy" / "report.json").stat().st_mtime_ns
    again = run_batch(logs, out, scheduler=address, progress=False)
    assert {o.name: o.status for o in again.logs} == {
        "walk_healthy": "skipped",
        "walk_ft_right_bias": "skipped",
        "<script>": "error",  # a failed log is tried again
    }
    assert (out / "walk_healthy" / "report.json").stat().st_mtime_ns == mtime
    same = [c for c in res.fleet.columns if c != "batch_status"]
    assert again.fleet[same].equals(res.fleet[same])  # the summary does not depend on what was skipped

    # A rewritten log is audited again; the batch takes it from a list file this time.
    future = mtime + 5 * 10**9
    os.utime(logs / "walk_healthy.mcap", ns=(future, future))
    listing = tmp_path / "list.txt"
    listing.write_text("# healthy only\nlogs/walk_healthy.mcap\n")
    third = run_batch(listing, out, scheduler=address, progress=False)
    assert [(o.name, o.status) for o in third.logs] == [("walk_healthy", "audited")]
    assert third.exit_code == 0
    state = json.loads((out / "batch_state.json").read_text())
    assert set(state["logs"]) == {"walk_healthy", "walk_ft_right_bias"}  # an earlier log is not forgotten


def test_batch_default_local_cluster_reports_a_broken_log(tmp_path):
    pytest.importorskip("distributed")
    broken = _touch(tmp_path / "empty.mcap", b"")
    res = run_batch([broken], tmp_path / "out", n_workers=1, progress=False)
    assert [(o.status, o.message) for o in res.logs] == [("error", f"{broken}: empty file")]
    assert res.exit_code == 2 and (tmp_path / "out" / "fleet.html").is_file()


DAY_NS = 86_400 * 10**9


def _fleet_report(day: int, offset_n: float, bias: bool) -> dict:
    """A report as the audit writes it, reduced to what the fleet reads: ft_right's Fz offset of the day and,
    past some day, a bias finding of that size."""
    finding = {
        "channel": "fz",
        "type": "bias",
        "start_s": 0.5,
        "end_s": None,
        "magnitude": offset_n,
        "unit": "N",
    }
    cal = [{"sensor": "ft_right", "channel": ch, "unit": "N", "offset": offset_n if ch == "fz" else 1.0,
            "offset_ci95": 2.0} for ch in ("fx", "fy", "fz")]  # fmt: skip
    return {
        "log": {"start_ns": 1_760_000_000 * 10**9 + day * DAY_NS, "duration_s": 60.0},
        "sensors": [
            {
                "sensor": "ft_right",
                "kind": "force_torque",
                "status": "faulty" if bias else "ok",
                "findings": [finding] if bias else [],
            },
            {"sensor": "pressure_left", "kind": "pressure", "status": "ok", "findings": []},
        ],  # fmt: skip
        "calibration": cal,
        "verdict": {"faulty": ["ft_right"] if bias else [], "suspect": []},
    }


def _degrading_fleet(out: Path) -> tuple[pd.DataFrame, list[LogOutcome]]:
    """Eight days of one robot, its right F/T sensor's Fz offset growing 6 N a day, found from day 5; the
    logs listed out of order (as workers finish)."""
    outcomes = []
    for day in (3, 0, 7, 1, 5, 2, 6, 4):
        sub = out / f"day{day}"
        sub.mkdir(parents=True)
        (sub / "report.html").write_text("<p>one log</p>")
        rep = _fleet_report(day, 6.0 * day, bias=day >= 5)
        outcomes.append(LogOutcome(sub / "log.mcap", sub.name, "audited", sub, report=rep))
    return fleet_table(outcomes), outcomes


def test_fleet_page_links_reports_and_plots_each_sensor_across_logs(tmp_path):
    from grf_audit.report.fleet import fleet_html, sensor_trends

    fleet, outcomes = _degrading_fleet(tmp_path)
    page = fleet_html(fleet, outcomes, tmp_path)
    links = [page.index(f'<a href="day{d}/report.html">day{d}</a>') for d in range(8)]
    assert links == sorted(links)  # by start time
    assert page.count("data:image/png;base64,") == 1  # ft_right's plots; pressure_left has nothing to plot
    assert "pressure_left</h3><p>No offset fitted and no finding in any log." in page
    reports = [o.report for o in sorted(outcomes, key=lambda o: o.name)]
    trends = sensor_trends("ft_right", reports)
    assert list(trends) == ["fx", "fy", "fz"]
    np.testing.assert_array_equal(trends["fz"]["offset"], 6.0 * np.arange(8))  # the degradation, in order
    assert [(i, m) for i, m, _ in trends["fz"]["findings"]] == [(d, 6.0 * d) for d in (5, 6, 7)]


@needs_chromium
def test_fleet_plots_are_drawn_in_chromium(tmp_path):
    """Headless Chromium draws the fleet's plots: the offset's line rising across ft_right's Fz plot, with the
    findings marked on it, and flat on the other channels."""
    pytest.importorskip("PIL")
    from grf_audit.report import fleet as F

    fleet, outcomes = _degrading_fleet(tmp_path)
    page = tmp_path / "fleet.html"
    page.write_text(F.fleet_html(fleet, outcomes, tmp_path), encoding="utf-8")
    img = screenshot(page, height=1600)
    offset, finding = pixels_near(img, F.OFFSET, 30), pixels_near(img, F.FINDING, 30)
    rows, cols = np.nonzero(offset)
    assert rows.size > 2000
    # Three plots side by side (fx, fy, fz); in the right-hand one (fz) the line climbs from left to right.
    right = cols > 2 * img.shape[1] // 3
    fz_rows, fz_cols = rows[right], cols[right]
    left_end = fz_rows[fz_cols < np.percentile(fz_cols, 10)].mean()
    right_end = fz_rows[fz_cols > np.percentile(fz_cols, 90)].mean()
    assert right_end < left_end - 80  # screen rows grow downwards: higher on the right
    f_cols = np.nonzero(finding)[1]
    on_fz = f_cols > 2 * img.shape[1] // 3
    assert on_fz.sum() > 100 and (~on_fz).sum() < 80  # on the Fz plot only (and the legend's one marker)
