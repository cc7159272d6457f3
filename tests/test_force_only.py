"""Force-only F/T sensors (``ft_sensors[].channels``): a load cell that gives only Fz, a foot that gives three
forces. The unmeasured fields of their messages hold garbage (huge values, NaN); the audit must neither read
nor judge them, judge the measured ones as a six-axis sensor's, and still find an injected Fz offset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from grf_audit.robot import suralp
from grf_audit.robot.config import FT_CHANNELS, METADATA_NAME, parse_config

BIAS_N, BIAS_START_S = 80.0, 1.5
LOAD_CELL = ["fz"]
THREE_FORCES = ["fx", "fy", "fz"]


def _garbage(values: np.ndarray, channels: list[str], kind: str, rng: np.random.Generator) -> np.ndarray:
    """The (n, 6) reading with every unmeasured column replaced: "nan", "huge" (1e12-scale noise) or both
    (NaN on torques, huge on forces)."""
    out = values.copy()
    for j, c in enumerate(FT_CHANNELS):
        if c in channels:
            continue
        use_nan = kind == "nan" or (kind == "mixed" and j >= 3)
        out[:, j] = np.nan if use_nan else 1e12 * rng.standard_normal(out.shape[0])
    return out


@pytest.fixture(scope="module")
def streams():
    """A healthy 4 s walk whose right ankle F/T sensor has an Fz offset from BIAS_START_S on."""
    pytest.importorskip("mujoco")
    from grf_audit.sim import physics
    from grf_audit.sim.faults import inject_faults, parse_fault
    from grf_audit.sim.sensors import apply_sensor_models

    seed = 31
    rec = physics.simulate_walk(4.0, seed)
    g_sensors, g_faults = np.random.default_rng(seed).spawn(2)
    s = apply_sensor_models(rec, g_sensors)
    return inject_faults(s, (parse_fault(f"ft_right.fz:bias:+{BIAS_N}@{BIAS_START_S}"),), g_faults)


def _write_log(
    path: Path, streams, channels: dict[str, list[str]], kinds: dict[str, str], urdf: str | None = None
) -> Path:
    """The trial with each F/T sensor's unmeasured fields spoiled, and a configuration (in the log's
    metadata, with ``urdf``, default SURALP's) that lists the measured ``channels``."""
    from grf_audit.io.mcap_writer import write_sensor_streams

    rng = np.random.default_rng(5)
    ft = {}
    for name, w in streams.ft.items():
        bad = _garbage(
            np.hstack([w.force_sensor, w.torque_sensor]), channels[name], kinds.get(name, "huge"), rng
        )
        ft[name] = dataclasses.replace(w, force_sensor=bad[:, :3], torque_sensor=bad[:, 3:])
    doc = suralp.config_document()
    for s in doc["ft_sensors"]:
        s["channels"] = channels[s["name"]]
    meta = {METADATA_NAME: {"config": json.dumps(doc), "urdf": urdf or suralp.urdf()}}
    write_sensor_streams(path, dataclasses.replace(streams, ft=ft), meta)
    return path


@pytest.mark.parametrize(
    ("channels", "kinds"),
    [
        ({"ft_left": LOAD_CELL, "ft_right": LOAD_CELL}, {"ft_left": "nan", "ft_right": "huge"}),
        ({"ft_left": THREE_FORCES, "ft_right": THREE_FORCES}, {"ft_left": "huge", "ft_right": "mixed"}),
    ],
    ids=["fz", "fx_fy_fz"],
)
def test_force_only_audit_judges_the_measured_channels_only(
    tmp_path: Path, streams, channels: dict[str, list[str]], kinds: dict[str, str]
) -> None:
    from grf_audit.audit import run_audit

    log = _write_log(tmp_path / "force_only.mcap", streams, channels, kinds)
    out = tmp_path / "out"
    run_audit(log, out, mcap_out=True)  # no traceback: garbage fields are never used
    report = json.loads((out / "report.json").read_text())

    ft = {s["sensor"]: s for s in report["sensors"] if s["kind"] == "force_torque"}
    assert {k: v["channels"] for k, v in ft.items()} == channels
    assert report["robot"]["config"]["ft_sensors"][0]["channels"] == channels["ft_left"]
    for name, s in ft.items():
        for f in s["findings"]:
            assert f["channel"] in channels[name] or f["channel"] == "all", f
    # The offset is still found, on the right sensor's Fz, with about its size and onset (the simulator's
    # own drawn offset of a few N comes on top).
    fz = [f for f in ft["ft_right"]["findings"] if f["channel"] == "fz" and f["type"] == "bias"]
    assert fz, ft["ft_right"]["findings"]
    assert abs(fz[0]["magnitude"] - BIAS_N) < 0.15 * BIAS_N
    assert abs(fz[0]["start_s"] - BIAS_START_S) < 0.3
    assert ft["ft_left"]["status"] == "ok", ft["ft_left"]["findings"]

    # Judged, calibrated, reported: the measured channels and no others.
    got = {(a["sensor"], a["channel"]) for a in report["estimator"]["accuracy"] if a["sensor"] in ft}
    assert got == {(n, c) for n, cs in channels.items() for c in cs}
    acc = [a for a in report["estimator"]["accuracy"] if a["sensor"] == "ft_left"]
    assert all(a["swing_sigma"] is not None and np.isfinite(a["swing_sigma"]) for a in acc)
    cal = {(c["sensor"], c["channel"]) for c in report["calibration"]}
    assert cal <= {(n, c) for n, cs in channels.items() for c in cs} and ("ft_left", "fz") in cal
    # The model's mass is checked on the sole Fz, which the measured channels form here.
    assert report["model"]["mass_ratio"] is not None and abs(report["model"]["mass_ratio"] - 1) < 0.05
    # The fields the sensors do not measure are no stream defect of theirs.
    topics = {s["topic"] for s in ft.values()}
    assert not [i for i in report["stream_issues"] if i["topic"] in topics]

    # The estimates (what the estimate MCAP and Parquet carry) come from IMU and kinematics alone.
    import pyarrow.parquet as pq

    table = pq.read_table(out / "estimates.parquet", columns=["left.fz", "right.fz"])
    assert all(np.isfinite(table.column(c).to_numpy()).mean() > 0.95 for c in table.column_names)
    assert (out / "estimates.mcap").stat().st_size > 0

    html = (out / "report.html").read_text()
    assert f"<td>{' '.join(channels['ft_left'])}</td>" in html  # the verdict table says what is measured
    for name, cs in channels.items():
        for c in FT_CHANNELS:
            assert (f"id='s-{name}-{c}'" in html) == (c in cs), (name, c)

    from rerun.chunk import RrdReader

    lines: dict[str, int] = {}  # plot entity -> its lines (instances of its Scalars)
    for chunk in RrdReader(out / f"{log.stem}.rrd").stream():
        rb = chunk.to_record_batch()
        if not chunk.is_static and "Scalars:scalars" in rb.schema.names:
            rows = rb.column("Scalars:scalars").to_pylist()
            lines[chunk.entity_path] = max([lines.get(chunk.entity_path, 0)] + [len(r or []) for r in rows])
    for name, cs in channels.items():
        for c in FT_CHANNELS:
            assert (f"/sensors/{name}/{c}" in lines) == (c in cs), (name, c)
    # Per foot, the sensor's sole wrench is drawn beside the estimate where its channels form it: Fz from a
    # load cell, the three forces from a three-force sensor (the SURALP sensor is level in its foot), no
    # moment from either (they need the torques).
    sole = [c for c in ("fx", "fy", "fz") if c in channels["ft_left"]]
    for c in ("fx", "fy", "fz", "mx", "my", "mz"):
        assert lines[f"/feet/left/{c}"] == (2 if c in sole else 1), c


def test_expected_reading_does_not_depend_on_unmeasured_channels(tmp_path: Path, streams) -> None:
    """A channel's expected reading and residual are the same whether the sensor measures six channels or
    only that one with garbage in the others: it is formed from the estimate, not from the other readings."""
    from grf_audit.estimate.estimator import estimate
    from grf_audit.io.reader import read_log
    from grf_audit.robot.model import RobotModel
    from grf_audit.verdict.residuals import ft_residuals

    full = _write_log(tmp_path / "full.mcap", streams, dict.fromkeys(streams.ft, list(FT_CHANNELS)), {})
    cells = dict.fromkeys(streams.ft, LOAD_CELL)
    spoiled = _write_log(tmp_path / "cells.mcap", streams, cells, dict.fromkeys(streams.ft, "huge"))
    by_key = {}
    for path in (full, spoiled):
        log = read_log(path)
        doc = json.loads(log.metadata[METADATA_NAME]["config"])
        config = parse_config(doc, suralp.urdf(), str(path))
        est = estimate(log, config)
        chans = ft_residuals(est, RobotModel.from_config(config), est.total_mass_kg)
        by_key[path] = {(c.sensor, c.channel): c for c in chans}
        if path == spoiled:
            # Sole Fz is formed from Fz alone (the SURALP sensor is level in its foot); the moments need
            # the torques and the shear forces: NaN, never the garbage.
            for w in est.measured_ft_wrench_sole.values():
                assert np.isfinite(w[:, 2]).mean() > 0.95
                assert np.isnan(w[:, [0, 1, 3, 4, 5]]).all()
    assert set(by_key[spoiled]) == {(s, "fz") for s in streams.ft}
    for key, ch in by_key[spoiled].items():
        ref = by_key[full][key]
        np.testing.assert_allclose(ch.expected, ref.expected, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ch.residual, ref.residual, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(ch.measured, ref.measured)


def test_init_leaves_channels_out_and_names_the_empty_ones(tmp_path: Path, streams) -> None:
    """``grf-audit init`` cannot know what a sensor measures: it leaves ``channels`` out (all six) and says
    which fields carry nothing (a load cell's NaN torques); its sign guess is not spoiled by them."""
    from grf_audit.robot.draft import draft_config

    nan_cells = {"ft_left": LOAD_CELL, "ft_right": list(FT_CHANNELS)}
    log = _write_log(tmp_path / "cells.mcap", streams, nan_cells, {"ft_left": "nan"})
    urdf = tmp_path / "suralp.urdf"
    urdf.write_text(suralp.urdf())
    draft = draft_config(log, urdf, tmp_path / "draft.json")
    assert all("channels" not in s for s in draft.document["ft_sensors"])
    assert draft.config is not None
    assert all(s.channels == FT_CHANNELS for s in draft.config.ft_sensors)
    assert {s["topic"]: s["sign"] for s in draft.document["ft_sensors"]} == {
        s["topic"]: s.get("sign", 1) for s in suralp.config_document()["ft_sensors"]
    }
    empty = [c for c in draft.check if "read NaN or 0 throughout" in c]
    assert len(empty) == 1 and "/ft/left" in empty[0] and "fx, fy, tx, ty, tz" in empty[0], draft.check


def test_tilted_load_cell_is_judged_and_its_sole_wrench_left_out(tmp_path: Path, streams) -> None:
    """Load cells mounted 11.5 deg off the sole's normal: their Fz is judged (the expected reading is the
    estimate's force along the tilted axis) and the injected offset found, but no sole-frame component can be
    formed from Fz alone (sole Fz needs the unmeasured Fy too): the wrench at the sole is NaN, and the mass
    check and the pressure cross-check, which use it, skip it instead of using the garbage."""
    import re

    from grf_audit.audit import run_audit

    tilt = 0.2  # rad about the sensor's x axis
    c, s = np.cos(tilt), np.sin(tilt)
    r = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # tilted sensor axes in the foot's
    urdf = re.sub(r'(<joint name="[lr]_ft_sensor_fixed".*?rpy=")0 0 0"', rf'\g<1>{tilt} 0 0"', suralp.urdf())
    assert urdf.count(f'rpy="{tilt} 0 0"') == 2
    # The simulator's level sensors read the foot's axes; the tilted ones read the same load in theirs.
    ft = {
        n: dataclasses.replace(w, force_sensor=w.force_sensor @ r, torque_sensor=w.torque_sensor @ r)
        for n, w in streams.ft.items()
    }
    cells = dict.fromkeys(ft, LOAD_CELL)
    log = _write_log(tmp_path / "tilted.mcap", dataclasses.replace(streams, ft=ft), cells, {}, urdf)
    out = tmp_path / "out"
    run_audit(log, out)
    report = json.loads((out / "report.json").read_text())
    sensors = {v["sensor"]: v for v in report["sensors"]}
    assert sensors["ft_left"]["status"] == "ok", sensors["ft_left"]["findings"]
    fz = [f for f in sensors["ft_right"]["findings"] if f["channel"] == "fz" and f["type"] == "bias"]
    assert fz and abs(fz[0]["magnitude"] - BIAS_N * c) < 0.15 * BIAS_N, sensors["ft_right"]["findings"]
    assert all(f["channel"] == "fz" for f in sensors["ft_right"]["findings"])
    assert report["model"]["mass_ratio"] is None  # no sole Fz to sum
