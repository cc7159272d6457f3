"""One simulated trial: physics -> sensor models -> faults -> OUT.mcap, OUT.truth.parquet, OUT.faults.json,
OUT.robot.json and OUT.urdf.

``OUT`` is the output path without its ``.mcap`` suffix. The truth table has one row per control step, on the
log clock (``t_ns`` as in the MCAP), and per foot (``left.`` / ``right.``): ``contact``, the ground-on-foot
wrench in the sole frame about its origin ``fx fy fz mx my mz`` (N, N·m), the CoP ``cop_x cop_y`` in the sole
frame (m, NaN without contact), the contact point normal forces ``p1.fz .. p4.fz`` (N); then the whole-body
centre of mass ``com.x com.y com.z`` (world, m). Column contract: ``schemas/truth.schema.json``. The table's
attrs (``pd.read_parquet(...).attrs``, kept in the Parquet metadata) hold under ``grf_audit.ft_offsets``
(sensor -> channel -> N or N·m, sensor frame) the constant offset the sensor model gave each F/T channel,
before any injected fault (``sensor_offsets`` reads it back): the truth a calibration is scored against.
The MCAP carries the robot configuration and URDF in a metadata record, which converters to other formats drop;
``OUT.robot.json`` (its ``urdf`` the relative path of ``OUT.urdf``) is the same configuration for ``--robot``.
Every file is written under a temporary name and renamed, so a failure leaves no partial output.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from grf_audit.errors import MissingExtraError
from grf_audit.io.mcap_writer import WriteStats, write_sensor_streams
from grf_audit.robot import suralp
from grf_audit.sim.faults import FaultSpec, faults_to_json, inject_faults
from grf_audit.sim.sensors import SensorProfile, SensorStreams, apply_sensor_models, sensor_profile
from grf_audit.sim.signals import SIDES, SimRecording

WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")
FT_CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
OFFSETS_KEY = "grf_audit.ft_offsets"  # in the table's attrs (pandas keeps them in the Parquet metadata)


@dataclass(frozen=True)
class SimulateResult:
    mcap_path: Path
    truth_path: Path
    faults_path: Path
    robot_path: Path
    urdf_path: Path
    duration_s: float
    seed: int
    messages: int
    faults: tuple[FaultSpec, ...]
    physics_s: float  # wall time of the physics simulation
    write_stats: WriteStats

    @property
    def files(self) -> tuple[Path, ...]:
        return (self.mcap_path, self.truth_path, self.faults_path, self.robot_path, self.urdf_path)


def output_paths(out_path: str | Path) -> tuple[Path, ...]:
    """OUT.mcap, OUT.truth.parquet, OUT.faults.json, OUT.robot.json, OUT.urdf for ``out_path`` given with or
    without ``.mcap``."""
    out = Path(out_path)
    base = out.with_suffix("") if out.suffix == ".mcap" else out
    suffixes = (".mcap", ".truth.parquet", ".faults.json", ".robot.json", ".urdf")
    return tuple(base.with_name(base.name + s) for s in suffixes)


def simulate_trial(
    out_path: str | Path,
    duration_s: float = 10.6,
    seed: int = 0,
    faults: tuple[FaultSpec, ...] | list[FaultSpec] = (),
    gait: dict[str, Any] | None = None,
    profile: str = "ideal",
) -> SimulateResult:
    """Simulate a walking trial with MuJoCo and write its log, ground truth and injected faults.

    ``gait``: GaitParams fields to change (e.g. ``{"single_support_s": 0.45, "step_length_m": 0.2}``).
    ``profile``: how far the sensors are from ideal ones (``sim.sensors.PROFILES``: filtered F/T, slow
    encoders, vibration, a payload the URDF lacks, cross-talk).
    """
    try:
        import mujoco  # noqa: F401 - the optional simulator; physics needs it
    except ImportError as err:
        raise MissingExtraError("mujoco", "sim") from err
    from grf_audit.sim import physics

    t0 = time.perf_counter()
    from grf_audit.sim.gait import GaitParams

    params = GaitParams(**gait) if gait else None
    prof = sensor_profile(profile)
    rec = physics.simulate_walk(duration_s, seed, gait_params=params, model_errors=prof.model_errors())
    physics_s = time.perf_counter() - t0
    return write_trial(out_path, rec, seed, faults, physics_s=physics_s, profile=prof)


def write_trial(
    out_path: str | Path,
    rec: SimRecording,
    seed: int = 0,
    faults: tuple[FaultSpec, ...] | list[FaultSpec] = (),
    physics_s: float = 0.0,
    profile: SensorProfile | None = None,
) -> SimulateResult:
    """Sensor models, faults and the five output files for a recording (the part after the physics). A
    profile's cross-talk is a sensor defect: it is listed in OUT.faults.json with the injected faults."""
    prof = profile or SensorProfile()
    built_in = tuple(
        FaultSpec(sensor, channel, "crosstalk", k)
        for sensor in ("ft_left", "ft_right")
        for channel, k in zip(("fx", "fy"), prof.ft_crosstalk, strict=True)
        if k != 0.0
    )
    mcap_path, truth_path, faults_path, robot_path, urdf_path = output_paths(out_path)
    mcap_path.parent.mkdir(parents=True, exist_ok=True)
    # Separate generators for sensor noise and fault randomness: adding a fault never changes the noise.
    g_sensors, g_faults = np.random.default_rng(seed).spawn(2)
    streams = apply_sensor_models(rec, g_sensors, profile=prof)
    streams = inject_faults(streams, tuple(faults), g_faults)
    stats = write_sensor_streams(mcap_path, streams)
    try:
        _atomic(truth_path, lambda p: write_truth(p, truth_table(rec, streams), streams.ft_offsets))
        _atomic(
            faults_path,
            lambda p: p.write_text(json.dumps(faults_to_json(built_in + tuple(faults)), indent=2) + "\n"),
        )
        config = {**suralp.config_document(), "urdf": urdf_path.name}  # relative to the configuration
        _atomic(urdf_path, lambda p: p.write_text(suralp.urdf(), encoding="utf-8"))
        _atomic(robot_path, lambda p: p.write_text(json.dumps(config, indent=2) + "\n", encoding="utf-8"))
    except BaseException:
        # The files are one result: none of them survives a failure.
        for p in (mcap_path, truth_path, faults_path, urdf_path):
            p.unlink(missing_ok=True)
        raise
    return SimulateResult(
        mcap_path=mcap_path,
        truth_path=truth_path,
        faults_path=faults_path,
        robot_path=robot_path,
        urdf_path=urdf_path,
        duration_s=rec.n * 1e-3,
        seed=seed,
        messages=stats.messages,
        faults=tuple(faults),
        physics_s=physics_s,
        write_stats=stats,
    )


def truth_table(rec: SimRecording, streams: SensorStreams) -> pd.DataFrame:
    """The ground truth on the log clock (columns: module docstring)."""
    cols: dict[str, Any] = {"t_ns": rec.t_ns.astype(np.int64) + np.int64(streams.epoch_ns)}
    names = suralp.CONTACT_POINT_NAMES
    for side in SIDES:
        cols[f"{side}.contact"] = rec.contact[side].astype(bool)
        for i, c in enumerate(WRENCH_COLUMNS):
            cols[f"{side}.{c}"] = rec.wrench_sole[side][:, i]
        cols[f"{side}.cop_x"] = rec.cop_sole[side][:, 0]
        cols[f"{side}.cop_y"] = rec.cop_sole[side][:, 1]
        for i, pn in enumerate(names):
            cols[f"{side}.{pn}.fz"] = rec.point_normal_force[side][:, i]
    for i, a in enumerate("xyz"):
        cols[f"com.{a}"] = rec.com_world[:, i]
    return pd.DataFrame(cols)


def write_truth(path: Path, table: pd.DataFrame, ft_offsets: dict[str, tuple[float, ...]]) -> None:
    """The truth table as Parquet, the F/T sensors' drawn offsets in its metadata (module docstring): pandas
    keeps ``DataFrame.attrs`` in the file and gives them back on reading."""
    table.attrs[OFFSETS_KEY] = {n: dict(zip(FT_CHANNELS, v, strict=True)) for n, v in ft_offsets.items()}
    table.to_parquet(path, index=False)


def sensor_offsets(truth_path: str | Path) -> dict[str, dict[str, float]]:
    """The drawn F/T offsets recorded in a truth table (sensor -> channel -> N or N·m); {} when absent."""
    meta = pq.read_schema(truth_path).metadata or {}
    raw = meta.get(b"PANDAS_ATTRS")
    return {} if raw is None else dict(json.loads(raw).get(OFFSETS_KEY, {}))


def _atomic(path: Path, write: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
