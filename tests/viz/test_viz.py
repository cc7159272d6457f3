"""The Rerun stage: write a synthetic trial, check it with ``rerun rrd verify``, read the .rrd back with Rerun's
chunk reader, compare."""

from __future__ import annotations

import os

os.environ["RERUN_TELEMETRY_ENABLED"] = "no"  # before rerun is imported anywhere

import math
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from conftest import verify_rrd
from rerun.chunk import RrdReader
from scipy.spatial.transform import Rotation

from grf_audit.errors import GrfAuditError, InputError
from grf_audit.robot.suralp import CONTACT_POINTS_SOLE
from grf_audit.viz import rerun as viz
from grf_audit.viz.rerun import RerunTarget, RobotScene, Series, write_recording

N = 3000  # 3 s at 1 kHz
DT_NS = 1_000_000
UNIX_START_NS = 1_760_000_000_000_000_000  # 2025-10-09


def _trial(t0_ns: int = 0) -> dict:
    rng = np.random.default_rng(3)
    t_ns = t0_ns + np.arange(N, dtype=np.int64) * DT_NS
    s = np.arange(N) * 1e-3
    truth = 400.0 + 250.0 * np.sin(2 * np.pi * 1.25 * s)
    measured = truth + rng.normal(0.0, 5.0, N)
    measured[1200:1350] = np.nan  # a dropout of the sensor
    estimated = truth + 12.0
    series = [
        Series("forces/left/fz", "estimated", estimated, "N"),
        Series("forces/left/fz", "measured", measured, "N"),
        Series("forces/left/fz", "truth", truth, "N"),
        Series("forces/left/fz", "residual", estimated - measured, "N"),
        Series("forces/right/fz", "estimated", 800.0 - estimated, "N"),
        Series("forces/right/fz", "measured", 800.0 - truth, "N"),
        Series("cop/left/x", "estimated", 0.01 * np.cos(s), "m"),
    ]
    phases = np.full(N, 0, dtype=np.int8)
    phases[400:1000] = 1
    phases[1200:1800] = 2
    phases[2900:] = 3
    findings = [
        {
            "sensor": "ft_right",
            "channel": "fz",
            "type": "bias",
            "start_s": 0.5,
            "end_s": 1.5,
            "magnitude": 120.0,
            "text": "offset of +120 N",
        },  # fmt: skip
        {
            "sensor": "ft_right",
            "channel": "fz",
            "type": "drift",
            "start_s": 1.0,
            "end_s": 2.0,
            "magnitude": 3.5,
            "text": "slow drift",
        },  # fmt: skip
        {
            "sensor": "/pressure/left",
            "channel": "p1",
            "type": "dead",
            "start_s": 0.2,
            "end_s": None,
            "magnitude": None,
            "text": "reads zero",
        },  # fmt: skip
    ]
    return {
        "recording_name": "synthetic walk",
        "t_ns": t_ns,
        "series": series,
        "phases": phases,
        "findings": findings,
        "summary_markdown": "# Audit\n\n* `ft_right` **fz**: bias +120 N\n",
        "start_ns": int(t0_ns),
    }


def _robot() -> RobotScene:
    s = np.arange(N) * 1e-3
    yaw = 0.3 * np.sin(s)
    rot = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    left = np.column_stack((0.1 * s, np.full(N, 0.1), np.zeros(N)))
    right = left - [0.0, 0.2, 0.0]
    f_left = np.column_stack([np.linspace(0, 300, N) + 10 * i for i in range(4)])
    cop = np.column_stack((0.02 * np.cos(s), 0.01 * np.sin(s)))
    cop[:500] = np.nan  # no contact
    return RobotScene(
        sole_position_world={"left": left, "right": right},
        sole_rotation_world={"left": rot, "right": rot},
        contact_points_sole={"left": CONTACT_POINTS_SOLE, "right": CONTACT_POINTS_SOLE},
        com_world=np.column_stack((0.1 * s, np.zeros(N), np.full(N, 0.67))),
        point_force_estimated={"left": f_left, "right": 400.0 - f_left},
        point_force_measured={"left": f_left + 5.0},
        cop_estimated_sole={"left": cop},
        rate_hz=25.0,
        force_scale_m_per_n=2e-3,
    )


def _read(path: Path) -> tuple[dict[str, pa.Table], dict[str, dict[str, list]]]:
    """Temporal rows per entity (sorted by log_time) and static components per entity, of a file that
    Rerun itself accepts."""
    verify_rrd(path)
    temporal: dict[str, list[pa.RecordBatch]] = {}
    static: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        rb = chunk.to_record_batch()
        data = {f.name: rb.column(f.name) for f in rb.schema if not f.name.startswith("rerun.controls")}
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update({k: v.to_pylist() for k, v in data.items()})
        else:
            temporal.setdefault(chunk.entity_path, []).append(pa.RecordBatch.from_pydict(data))
    tables = {}
    for entity, batches in temporal.items():
        table = pa.Table.from_batches(batches)
        tables[entity] = table.sort_by("log_time")
    return tables, static


def _times_ns(table: pa.Table) -> np.ndarray:
    return table.column("log_time").combine_chunks().cast(pa.int64()).to_numpy()


def _scalars(table: pa.Table) -> np.ndarray:
    """A Scalars entity's rows as a (rows, instances) array."""
    return np.array(table.column("Scalars:scalars").to_pylist(), dtype=np.float64)


def test_time_series_round_trip(tmp_path: Path) -> None:
    trial = _trial()
    out = tmp_path / "trial.rrd"
    write_recording(RerunTarget(save_path=out), **trial)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial.rrd"]  # no temporary file left behind

    reader = RrdReader(out)
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1  # the layout travels in the file
    tables, static = _read(out)
    # One entity per channel (its lines are instances), one per group for the residuals.
    layout = {"/forces/left/fz": ["estimated", "measured", "truth"], "/forces/left/residual": ["residual"],
              "/forces/right/fz": ["estimated", "measured"], "/cop/left/x": ["estimated"]}  # fmt: skip
    assert {e for e in tables if not e.startswith(("/gait", "/findings"))} == set(layout)
    by_path = {s.path: s for s in trial["series"]}
    for entity, labels in layout.items():
        table = tables[entity]
        assert table.num_rows == N  # one row per frame, gaps included
        assert pa.types.is_duration(table.schema.field("log_time").type)  # a clock from zero: durations
        assert table.schema.field("Scalars:scalars").type.value_type == pa.float64()  # Rerun's Scalar
        np.testing.assert_array_equal(_times_ns(table), trial["t_ns"])
        values = _scalars(table)
        channel = "/forces/left/fz" if entity == "/forces/left/residual" else entity
        for i, label in enumerate(labels):
            want = by_path[f"{channel[1:]}/{label}"].values
            # float32 values (Rerun's float64 holding them); a NaN stays a NaN (the viewer draws a gap).
            np.testing.assert_array_equal(values[:, i], want.astype(np.float32))
        names = static[entity]["SeriesLines:names"][0]
        unit = " [m]" if entity.startswith("/cop") else " [N]"
        assert names == [("fz residual" if lab == "residual" else lab) + unit for lab in labels]
    assert np.isnan(_scalars(tables["/forces/left/fz"])[1200:1350, 1]).all()  # the sensor's dropout
    colors = static["/forces/left/fz"]["SeriesLines:colors"][0]
    assert len(set(colors)) == 3  # estimated, measured and truth: three colours
    assert static["/summary"]["TextDocument:text"] == [[trial["summary_markdown"]]]
    assert static["/summary"]["TextDocument:media_type"] == [["text/markdown"]]
    assert static["/__properties"]["RecordingInfo:name"] == [["synthetic walk"]]
    # Only our log_time: Rerun's wall-clock log_time / log_tick were switched off.
    for table in tables.values():
        assert [n for n in table.column_names if n in ("log_tick",)] == []


def test_long_trial_becomes_a_min_max_envelope(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Past the full-rate budget each bin sends its minimum and maximum: spikes and gaps survive."""
    monkeypatch.setattr(viz, "FULL_RATE_MAX_ROWS", 1000)  # 3000 frames -> bins of 6 frames, 2 rows each
    trial = _trial()
    estimated = trial["series"][0].values.copy()
    estimated[1777] += 900.0  # a one-frame spike
    estimated[2000:2003] = np.nan  # a gap shorter than a bin: bridged
    trial["series"][0] = replace(trial["series"][0], values=estimated)
    out = tmp_path / "trial.rrd"
    write_recording(RerunTarget(save_path=out), **trial)
    tables, _ = _read(out)

    table = tables["/forces/left/fz"]
    assert table.num_rows == 1000
    t = trial["t_ns"]
    np.testing.assert_array_equal(_times_ns(table), np.column_stack((t[0::6], t[5::6])).reshape(-1))
    values = _scalars(table)
    est_rows = values[:, 0].reshape(-1, 2)
    assert np.nanmax(values[:, 0]) == np.float32(estimated[1777])  # the spike at its exact height
    assert est_rows[1777 // 6].max() == np.float32(estimated[1777])  # in its own bin
    bins = estimated.reshape(-1, 6)
    np.testing.assert_array_equal(est_rows.min(axis=1), np.nanmin(bins, axis=1).astype(np.float32))
    np.testing.assert_array_equal(est_rows.max(axis=1), np.nanmax(bins, axis=1).astype(np.float32))
    measured = values[:, 1].reshape(-1, 2)
    gap = np.isnan(measured).all(axis=1)
    assert np.flatnonzero(gap).tolist() == list(range(200, 225))  # frames 1200-1349 are bins 200-224
    assert not np.isnan(est_rows).any()
    # The residual group's entity shares the rows' times.
    np.testing.assert_array_equal(_times_ns(tables["/forces/left/residual"]), _times_ns(table))


def test_series_rate() -> None:
    hour = np.arange(3_600_000, dtype=np.int64) * DT_NS
    assert viz.series_bin_frames(hour) == 12  # automatic: 2 rows per 12 ms bin -> 600,000 rows
    assert viz.series_bin_frames(hour[: viz.FULL_RATE_MAX_ROWS]) == 1  # 10 minutes: every frame
    assert viz.series_bin_frames(hour, 100.0) == 20
    assert viz.series_bin_frames(hour, 500.0) == 4
    assert viz.series_bin_frames(hour, 1000.0) == 1  # bins of two frames would save nothing
    assert viz.series_bin_frames(hour, math.inf) == 1
    times, keep = viz.envelope_rows(np.array([0, 1, 2, 3, 4, 5, 6], dtype=np.int64) * DT_NS, 3)
    np.testing.assert_array_equal(times // DT_NS, [0, 2, 3, 5, 6])  # a one-frame last bin: one row
    rows = viz.min_max_envelope(np.array([3.0, 1.0, 2.0, 5.0, 9.0, 4.0, 7.0]), 3)[keep]
    np.testing.assert_array_equal(rows, [3.0, 1.0, 9.0, 4.0, 7.0])  # the extremes in their order
    gaps = viz.min_max_envelope(np.array([np.nan, 2.0, 1.0, np.nan, np.nan, np.nan], dtype=np.float32), 3)
    np.testing.assert_array_equal(gaps, [2.0, 1.0, np.nan, np.nan])  # NaN ignored unless the whole bin is


def test_phases_and_findings(tmp_path: Path) -> None:
    trial = _trial(UNIX_START_NS)
    out = tmp_path / "trial.rrd"
    write_recording(RerunTarget(save_path=out), **trial)
    tables, static = _read(out)
    t0 = UNIX_START_NS

    phase = tables["/gait/phase"]
    assert pa.types.is_timestamp(phase.schema.field("log_time").type)  # a Unix clock: timestamps
    np.testing.assert_array_equal(_times_ns(phase) - t0, np.array([0, 400, 1000, 1200, 1800, 2900]) * DT_NS)
    states = [r[0] for r in phase.column("StateChange:state").to_pylist()]
    assert states == ["double support", "left single support", "double support", "right single support",
                      "double support", "no support"]  # fmt: skip
    assert len(static["/gait/phase"]["StateConfiguration:values"][0]) == 4

    log = tables["/findings/log"]
    np.testing.assert_array_equal(_times_ns(log) - t0, [200_000_000, 500_000_000, 1_000_000_000])
    texts = [r[0] for r in log.column("TextLog:text").to_pylist()]
    assert texts[0].startswith("/pressure/left p1: dead from 0.200 s to ? s")
    assert "bias" in texts[1] and "+120 N" in texts[1] and "magnitude 120" in texts[1]
    assert {r[0] for r in log.column("TextLog:level").to_pylist()} == {"WARN"}

    lane = tables["/findings/ft_right/fz"]  # overlapping findings on one channel
    np.testing.assert_array_equal(_times_ns(lane) - t0, np.array([0.5, 1.0, 1.5, 2.0]) * 1e9)
    assert [r[0] for r in lane.column("StateChange:state").to_pylist()] == [
        "bias",
        "bias + drift",
        "drift",
        "",
    ]
    open_ended = tables["/findings/pressure/left/p1"]  # the topic's parts become path parts
    assert [r[0] for r in open_ended.column("StateChange:state").to_pylist()] == ["dead"]


def test_robot_scene(tmp_path: Path) -> None:
    trial = _trial()
    robot = _robot()
    out = tmp_path / "trial.rrd"
    write_recording(RerunTarget(save_path=out), robot=robot, **trial)
    tables, static = _read(out)

    sole = tables["/world/left/sole"]
    t_frames = _times_ns(sole)
    assert sole.num_rows == 75  # 3 s at 25 Hz: the 1 kHz log decimated
    assert np.all(np.diff(t_frames) == 40 * DT_NS)
    idx = (t_frames // DT_NS).astype(int)
    np.testing.assert_allclose(
        np.array(sole.column("Transform3D:translation").to_pylist())[:, 0],
        robot.sole_position_world["left"][idx],
    )
    quat = np.array([r[0] for r in sole.column("Transform3D:quaternion").to_pylist()])
    rot_back = Rotation.from_quat(quat).as_matrix()
    np.testing.assert_allclose(rot_back, robot.sole_rotation_world["left"][idx], atol=1e-6)

    arrows = tables["/world/left/sole/force/estimated"]
    vectors = np.array(arrows.column("Arrows3D:vectors").to_pylist())  # (frames, 4 points, 3)
    assert vectors.shape == (75, 4, 3)
    np.testing.assert_allclose(vectors[:, :, 2], robot.point_force_estimated["left"][idx] * 2e-3, rtol=1e-6)
    np.testing.assert_array_equal(vectors[:, :, :2], 0.0)  # normal forces: along the sole's z
    origins = np.array(static["/world/left/sole/force/estimated"]["Arrows3D:origins"][0])
    np.testing.assert_allclose(origins, CONTACT_POINTS_SOLE)
    assert "/world/right/sole/force/measured" not in tables  # no pressure sensors on that foot

    cop_rows = tables["/world/left/sole/cop/estimated"].column("Points3D:positions").to_pylist()
    assert [len(r) for r in cop_rows] == [0 if i < 500 else 1 for i in idx]  # no contact, no CoP
    outline = np.array(static["/world/left/sole/outline"]["LineStrips3D:strips"][0][0])
    assert outline.shape == (5, 3) and np.allclose(outline[0], outline[-1])  # a closed quadrilateral
    np.testing.assert_allclose(np.sort(outline[:4], axis=0), np.sort(CONTACT_POINTS_SOLE, axis=0), atol=1e-6)
    x, y = outline[:, 0], outline[:, 1]
    area = 0.5 * abs(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))  # shoelace: not a bow-tie
    assert area == pytest.approx(0.232 * 0.135, rel=1e-5)
    assert tables["/world/com"].num_rows == 75


def test_long_series_are_sent_as_columns(tmp_path: Path) -> None:
    """Whole columns, a few Arrow chunks per series, never a row per sample."""
    n = 200_000
    t_ns = np.arange(n, dtype=np.int64) * DT_NS
    values = np.sin(np.arange(n) * 1e-3)
    out = tmp_path / "long.rrd"
    write_recording(
        RerunTarget(save_path=out), recording_name="long", t_ns=t_ns,
        series=[Series("forces/left/fz", "estimated", values, "N")], phases=None, findings=[],
        summary_markdown="", start_ns=0,
    )  # fmt: skip
    verify_rrd(out)
    chunks = [c for c in RrdReader(out).stream() if c.entity_path == "/forces/left/fz" and not c.is_static]
    rows = sorted((c.num_rows for c in chunks), reverse=True)
    assert rows == [viz._BLOCK_ROWS] * 3 + [n - 3 * viz._BLOCK_ROWS]


def test_failure_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "trial.rrd"
    out.write_bytes(b"an earlier recording")

    def fail(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(viz, "_log_findings", fail)  # after the series were written, before the end
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_recording(RerunTarget(save_path=out), **_trial())
    assert out.read_bytes() == b"an earlier recording"  # untouched, not half-overwritten
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial.rrd"]

    fresh = tmp_path / "fresh.rrd"
    with pytest.raises(RuntimeError):
        write_recording(RerunTarget(save_path=fresh), **_trial())
    assert not fresh.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial.rrd"]


def test_targets_and_inputs_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="exactly one"):
        RerunTarget()
    with pytest.raises(ValueError, match="exactly one"):
        RerunTarget(save_path=tmp_path / "a.rrd", spawn=True)
    with pytest.raises(InputError, match="does not exist"):
        write_recording(RerunTarget(save_path=tmp_path / "missing" / "a.rrd"), **_trial())
    with pytest.raises(InputError, match="must look like"):
        write_recording(RerunTarget(connect_url="http://localhost:9876"), **_trial())

    trial = _trial()
    short = [Series("forces/left/fz", "estimated", np.zeros(N - 1), "N")]
    with pytest.raises(ValueError, match="2999 values for 3000 timestamps"):
        write_recording(RerunTarget(save_path=tmp_path / "a.rrd"), **{**trial, "series": short})
    with pytest.raises(ValueError, match="given twice"):
        write_recording(
            RerunTarget(save_path=tmp_path / "a.rrd"), **{**trial, "series": trial["series"][:1] * 2}
        )
    with pytest.raises(ValueError, match="codes 0..3"):
        write_recording(
            RerunTarget(save_path=tmp_path / "a.rrd"), **{**trial, "phases": np.full(N, 4, dtype=np.int8)}
        )
    with pytest.raises(ValueError, match="parts must be"):
        Series("forces/left fz", "estimated", np.zeros(3), "N")
    clash = [*trial["series"], Series("forces/left/residual", "estimated", np.zeros(N), "N")]
    with pytest.raises(ValueError, match="also the residual plot"):
        write_recording(RerunTarget(save_path=tmp_path / "a.rrd"), **{**trial, "series": clash})
    with pytest.raises(ValueError, match="must be positive"):
        RerunTarget(save_path=tmp_path / "a.rrd", series_rate_hz=0.0)
    assert not any(tmp_path.iterdir())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_connect_to_a_running_server_and_fail_cleanly() -> None:
    import rerun as rr

    server = rr.RecordingStream("grf_audit_test_server")
    url = server.serve_grpc(grpc_port=_free_port())
    write_recording(RerunTarget(connect_url=url), **_trial())  # delivered and flushed without error
    server.disconnect()
    # Nobody listening: an error naming the target, not a hang (rerun retries for ~6 s, then gives up).
    with pytest.raises(GrfAuditError, match="could not send the recording to the Rerun viewer at"):
        write_recording(RerunTarget(connect_url=f"rerun+http://127.0.0.1:{_free_port()}/proxy"), **_trial())


def _robot_with_body() -> RobotScene:
    from grf_audit.robot import suralp

    s = np.arange(N) * 1e-3
    base_rot = Rotation.from_euler("z", 0.2 * s[:, None]).as_matrix()
    knee = 0.3 + 0.2 * np.sin(2 * np.pi * s)
    active = np.zeros(N, dtype=bool)
    active[1000:1400] = True
    return replace(
        _robot(),
        urdf_xml=suralp.urdf(),
        base_position_world=np.column_stack((0.1 * s, np.zeros(N), np.full(N, 0.8))),
        base_rotation_world=base_rot,
        joint_positions={"l_knee": knee, "r_knee": knee[::-1].copy()},
        friction_coefficient=0.8,
        friction_active={"left": active},
        force_estimated_sole={"left": np.column_stack((np.full(N, 80.0), np.zeros(N), np.full(N, 100.0)))},
    )


def test_robot_body_from_urdf(tmp_path: Path) -> None:
    from rerun.urdf import UrdfTree

    from grf_audit.robot import suralp

    robot = _robot_with_body()
    out = tmp_path / "trial.rrd"
    write_recording(RerunTarget(save_path=out), robot=robot, **_trial())
    tables, static = _read(out)

    # Rerun's loader gave the URDF's box visuals; our transforms pose them.
    assert "/world/suralp_like/visual_geometries/trunk/visual_0" in static
    base = tables["/world/body/base"]
    assert base.num_rows == 75
    assert base.column("Transform3D:child_frame").to_pylist()[0] == ["trunk"]
    assert base.column("Transform3D:parent_frame").to_pylist()[0] == ["tf#/world"]
    idx = (_times_ns(base) // DT_NS).astype(int)
    np.testing.assert_allclose(
        np.array(base.column("Transform3D:translation").to_pylist())[:, 0], robot.base_position_world[idx]
    )

    # A joint from the encoders, checked against Rerun's own URDF joint transform.
    knee = tables["/world/body/joints/l_knee"]
    assert knee.num_rows == 75
    path = tmp_path / "robot.urdf"
    path.write_text(suralp.urdf(), encoding="utf-8")
    joint = UrdfTree.from_file_path(path).get_joint_by_name("l_knee")
    assert joint is not None
    k = 30
    expected = joint.compute_transform(float(robot.joint_positions["l_knee"][idx[k]]))
    got_q = np.array(knee.column("Transform3D:quaternion").to_pylist()[k][0])
    want_q = np.array(expected.quaternion.as_arrow_array().to_pylist()[0])
    assert min(np.abs(got_q - want_q).max(), np.abs(got_q + want_q).max()) < 1e-6
    np.testing.assert_allclose(
        knee.column("Transform3D:translation").to_pylist()[k][0],
        expected.translation.as_arrow_array().to_pylist()[0],
        atol=1e-7,
    )
    assert "/world/body/joints/l_hip_pitch" in static  # not in the log: held at its zero
    assert "/world/body/joints/l_sole_fixed" in static
    assert static["/world/body/skeleton/trunk"]["CoordinateFrame:frame"] == [["trunk"]]

    # CoM, its ground projection and the plumb line between them.
    com = np.array([r[0] for r in tables["/world/com"].column("Points3D:positions").to_pylist()])
    ground = np.array([r[0] for r in tables["/world/com/ground"].column("Points3D:positions").to_pylist()])
    np.testing.assert_allclose(ground[:, :2], com[:, :2])
    np.testing.assert_array_equal(ground[:, 2], 0.0)

    # The friction pyramid only while the constraint binds: 5 strips (4 edges and the rim) per such frame.
    cone = tables["/world/left/sole/friction_cone"].column("LineStrips3D:strips").to_pylist()
    counts = [len(r) for r in cone]
    assert counts == [5 if 1000 <= i < 1400 else 0 for i in idx]
    rim = np.array(cone[counts.index(5)][4])
    apex = np.array(cone[counts.index(5)][0][0])
    height = rim[0, 2] - apex[2]
    np.testing.assert_allclose(np.abs(rim[:, :2] - apex[:2]), 0.8 * height, rtol=1e-6)  # |Fx| = mu Fz


def test_pipeline_recording(tmp_path: Path) -> None:
    import pandas as pd

    from grf_audit.audit import run_audit

    samples = Path(__file__).resolve().parents[2] / "sample_logs"
    result = run_audit(samples / "walk_ft_right_bias.mcap", tmp_path)
    rrd = tmp_path / "walk_ft_right_bias.rrd"
    assert rrd in result.files
    est = pd.read_parquet(tmp_path / "estimates.parquet")
    n = len(est)
    tables, static = _read(rrd)

    labels = ["measured", "estimated", "estimated_lo", "estimated_hi"]
    names = static["/sensors/ft_right/fz"]["SeriesLines:names"][0]
    assert [n.split(",")[0].split(" [")[0] for n in names] == [
        "measured",
        "estimated",
        "estimated",
        "estimated",
    ]
    sensor = tables["/sensors/ft_right/fz"]
    assert sensor.num_rows == n and _scalars(sensor).shape == (n, len(labels))
    residuals = tables["/sensors/ft_right/residual"]  # the sensor's six channels in one entity
    assert _scalars(residuals).shape == (n, 6)
    assert static["/sensors/ft_right/residual"]["SeriesLines:names"][0][2] == "fz residual [N]"
    fz = tables["/feet/left/fz"]
    np.testing.assert_array_equal(_times_ns(fz), est["t_ns"].to_numpy())
    np.testing.assert_allclose(_scalars(fz)[:, 0], est["left.fz"].to_numpy(), rtol=1e-6, equal_nan=True)
    truth_names = static["/feet/left/fz"]["SeriesLines:names"][0]
    assert (
        truth_names[-1] == "truth [N]" and static["/feet/left/p1"]["SeriesLines:names"][0][-1] == "truth [N]"
    )

    # The band: symmetric about the estimate, where the channel is observable (swing or single stance).
    mid, lo, hi = _scalars(sensor)[:, 1:4].T
    has = np.isfinite(lo)
    assert 0.3 * n < has.sum() < n
    np.testing.assert_allclose(
        hi[has] - mid[has], mid[has] - lo[has], rtol=1e-3, atol=2e-4 * np.abs(mid).max()
    )
    assert np.all(hi[has] > lo[has])

    assert any(t.startswith("ft_right fz: bias") for r in tables["/findings/log"].column("TextLog:text").to_pylist()
               for t in r)  # fmt: skip
    assert tables["/world/left/sole"].num_rows == pytest.approx(n / 20, abs=2)  # 1 kHz -> 50 Hz
    assert len([e for e in tables if e.startswith("/world/body/joints/")]) == 12
    assert "/summary" in static


def test_strips_array_is_rerun_own_conversion() -> None:
    """viz._strips_array (the fast path for long scenes) gives the LineStrip3D array Rerun builds from a list
    of strips, for strips of one length and of mixed lengths."""
    from rerun.components import LineStrip3DBatch

    rng = np.random.default_rng(3)
    for lengths in (np.full(40, 2), rng.integers(2, 6, 25)):
        points = rng.normal(size=(int(lengths.sum()), 3))
        strips = np.split(points, np.cumsum(lengths)[:-1])
        ref = LineStrip3DBatch(strips).as_arrow_array()
        assert viz._strips_array(points, lengths).equals(ref)


def test_joint_motion_is_origin_then_axis_rotation() -> None:
    """A revolute joint's child frame: URDF origin rotation, then the rotation about the axis (as scipy's
    Rotation product gives it), for random origins, axes and angles."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(8)
    for _ in range(10):
        joint = SimpleNamespace(
            origin_rpy=rng.normal(size=3),
            origin_xyz=rng.normal(size=3),
            axis=rng.normal(size=3),
            joint_type="revolute",
        )
        q = rng.normal(size=30) * 3
        xyz, quat = viz._joint_motion(joint, q)
        axis = joint.axis / np.linalg.norm(joint.axis)
        ref = Rotation.from_euler("xyz", joint.origin_rpy) * Rotation.from_rotvec(q[:, None] * axis)
        np.testing.assert_allclose(Rotation.from_quat(quat).as_matrix(), ref.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
        np.testing.assert_array_equal(xyz, np.tile(joint.origin_xyz, (30, 1)))


def test_frame_ids_are_rerun_own_conversion() -> None:
    from rerun.components import TransformFrameIdBatch

    for m in (0, 1, 1000):
        ref = TransformFrameIdBatch(["tf#/world"] * m).as_arrow_array()
        assert viz._frame_ids("tf#/world", m).equals(ref)
