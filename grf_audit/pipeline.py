"""The audit, end to end: read -> align -> kinematics -> estimate -> compare -> detect -> report / Rerun.

I/O happens here and in the readers and writers only; every stage in between is a pure function of arrays.
Outputs are written into a temporary folder beside ``out_dir`` and moved in place at the end, so that an error
never leaves half-written files behind.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .calibrate import ChannelCalibration, MassConsistency, calibrate, mass_consistency
from .compare import ChannelResidual, ft_residuals, pressure_residuals
from .crosscheck import add_cross_check, cross_check, drop_estimate_errors
from .detect import DetectionContext, Finding, detect_all
from .errors import InputError
from .estimate.estimator import Estimates, estimate, to_dataframe
from .io.reader import read_log
from .kinematics import GRAVITY_M_S2
from .report import build_report, report_json, summary_text
from .report_html import render_html
from .robots.config import RobotConfig, config_from_metadata, load_config_file
from .types import TrialLog

START_UP_S = 0.3  # the first frames carry the smoothers' start-up; not used for model checks


@dataclass(frozen=True)
class AuditResult:
    report: dict[str, Any]
    summary: str
    out_dir: Path
    files: tuple[Path, ...]

    @property
    def exit_code(self) -> int:
        """0: no sensor faulty; 1: at least one faulty (2 is for errors, raised as GrfAuditError)."""
        return 1 if self.report["verdict"]["faulty"] else 0


def load_trial(
    log_path: str | Path, robot_config: str | Path | None, urdf: str | Path | None = None
) -> tuple[TrialLog, RobotConfig]:
    """Read a log and find its robot configuration (the given file, else the one the log carries).

    ``urdf`` overrides the configuration's URDF path (a URDF kept elsewhere than the configuration says).
    """
    if urdf is not None and robot_config is None:
        raise InputError(urdf, "--urdf needs --robot CONFIG (the configuration it belongs to)")
    config = load_config_file(robot_config, urdf=urdf) if robot_config is not None else None
    log = read_log(log_path, config)
    if config is None:
        config = config_from_metadata(log.metadata, str(log_path))
    if config is None:
        raise InputError(log_path, "the log carries no robot configuration: pass one with --robot CONFIG")
    missing = []
    if log.imu is None:
        missing.append(f"IMU ({config.imu.topic}, sensor_msgs/msg/Imu)")
    if log.joints is None:
        missing.append(f"joint states ({config.joint_topic}, sensor_msgs/msg/JointState)")
    if not log.wrenches and not log.pressures:
        missing.append("any F/T (geometry_msgs/msg/WrenchStamped) or pressure sensor to audit")
    if missing:
        raise InputError(log_path, "missing signals: " + "; ".join(missing))
    return log, config


def run_audit(
    log_path: str | Path,
    out_dir: str | Path,
    robot_config: str | Path | None = None,
    model: str = "centroidal",
    rerun: Any | None = None,
    urdf: str | Path | None = None,
    rerun_rate_hz: float | None = None,
) -> AuditResult:
    """Audit one log. ``rerun`` is a ``grf_audit.viz.RerunTarget``; None writes ``out_dir/<log stem>.rrd``."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    log, config = load_trial(log_path, robot_config, urdf)
    est = estimate(log, config, model=model)
    mass = float(est.total_mass_kg)
    channels = ft_residuals(est, config, mass) + pressure_residuals(est, config, mass)
    ctx = DetectionContext(start_ns=log.start_ns, end_ns=log.end_ns, model=model)
    findings = drop_estimate_errors(detect_all(channels, ctx), est, config, ctx)
    findings = add_cross_check(findings, cross_check(est, config, ctx, findings))
    calibration, mass_check = _calibration(log, config, est, channels, findings)
    present = set(est.measured_ft_wrench_sole) | set(est.measured_pressure)
    report = build_report(
        log,
        config,
        mass,
        model,
        est.phase,
        int(np.sum(est.qp_failed)),
        findings,
        present,
        calibration=calibration,
        mass_check=mass_check,
    )
    summary = summary_text(report)

    out_dir.mkdir(parents=True, exist_ok=True)
    stem = log_path.name.split(".")[0] if log_path.is_file() else log_path.name
    staging = Path(tempfile.mkdtemp(prefix=".grf_audit-", dir=out_dir))
    try:
        (staging / "report.json").write_text(report_json(report), encoding="utf-8")
        (staging / "report.html").write_text(render_html(report, channels), encoding="utf-8")
        to_dataframe(est, config).to_parquet(staging / "estimates.parquet", index=False)
        from .viz import RerunTarget  # Rerun is imported only when a recording is written

        target = rerun or RerunTarget(save_path=staging / f"{stem}.rrd", series_rate_hz=rerun_rate_hz)
        _write_rerun(target, stem, log, config, est, channels, findings, summary, _truth_beside(log_path))
        files = []
        for f in sorted(staging.iterdir()):
            dest = out_dir / f.name
            f.replace(dest)
            files.append(dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return AuditResult(report, summary, out_dir, tuple(files))


def _calibration(
    log: TrialLog,
    config: RobotConfig,
    est: Estimates,
    channels: list[ChannelResidual],
    findings: list[Finding],
) -> tuple[list[ChannelCalibration], MassConsistency | None]:
    """Per-channel offset/gain (fitted since the latest offset finding on that channel) and the model's mass
    consistency (on frames where no F/T sensor is under suspicion)."""
    onsets: dict[tuple[str, str], int] = {}
    ft_names = {s.name for s in config.ft_sensors}
    suspicious = np.zeros(est.t_ns.shape, dtype=bool)
    for f in findings:
        start_ns = log.start_ns + int(round(f.start_s * 1e9))
        if f.type in ("bias", "drift", "gain"):
            onsets[(f.sensor, f.channel)] = max(onsets.get((f.sensor, f.channel), start_ns), start_ns)
        if f.sensor in ft_names:
            end_ns = log.end_ns if f.end_s is None else log.start_ns + int(round(f.end_s * 1e9))
            suspicious |= (est.t_ns >= start_ns) & (est.t_ns <= end_ns)
    calibration = calibrate(channels, onsets)
    feet_with_ft = {s.foot for s in config.ft_sensors if s.name in est.measured_ft_wrench_sole}
    if feet_with_ft != set(config.feet):
        return calibration, None  # the sum over all feet needs a sensor on every foot
    measured = sum(
        est.measured_ft_wrench_sole[s.name][:, 2]
        for s in config.ft_sensors
        if s.name in est.measured_ft_wrench_sole
    )
    settled = est.t_ns >= est.t_ns[0] + int(START_UP_S * 1e9)
    mass_check = mass_consistency(
        est.t_ns, np.asarray(measured), est.total_force_world[:, 2], settled & ~suspicious
    )
    return calibration, mass_check


def _truth_beside(log_path: Path) -> pd.DataFrame | None:
    """The simulator's ground-truth sidecar ``<log>.truth.parquet``, when there is one."""
    cand = log_path.with_name(log_path.name.split(".")[0] + ".truth.parquet")
    if cand.is_file():
        try:
            return pd.read_parquet(cand)
        except (OSError, ValueError):
            return None
    return None


def _write_rerun(
    target,
    stem: str,
    log: TrialLog,
    config: RobotConfig,
    est: Estimates,
    channels: list[ChannelResidual],
    findings: list[Finding],
    summary: str,
    truth: pd.DataFrame | None,
) -> None:
    """The audit's Rerun recording: per sensor channel measured, estimated with its band (and the truth of a
    pressure point) as the lines of ``sensors/<sensor>/<channel>``, the sensor's residuals as the lines of
    ``sensors/<sensor>/residual``; per foot the sole-frame wrench and point forces against the F/T and
    pressure sensors and the simulator's truth (``feet/<foot>/<channel>``); the 3-D scene (``world/...``).
    ``target.series_rate_hz`` decides how long trials are decimated (see ``viz.series_bin_frames``)."""
    from .estimate.estimator import WRENCH_COLUMNS
    from .viz import Series, write_recording

    series: list[Series] = []
    truth_t = np.zeros(0, dtype=np.int64) if truth is None else truth["t_ns"].to_numpy()

    def truth_series(entity: str, column: str, unit: str) -> None:
        if truth is not None and column in truth:
            vals = np.interp(est.t_ns, truth_t, truth[column].to_numpy(dtype=np.float64))
            series.append(Series(entity, "truth", vals, unit))

    def with_band(entity: str, estimated: np.ndarray, band: np.ndarray, unit: str) -> None:
        series.append(Series(entity, "estimated", estimated, unit))
        series.append(Series(entity, "estimated_lo", estimated - band, unit))
        series.append(Series(entity, "estimated_hi", estimated + band, unit))

    pressure_foot = {p.name: p.foot for p in config.pressure_sensors}
    for ch in channels:
        entity = f"sensors/{ch.sensor}/{ch.channel}"
        series.append(Series(entity, "measured", ch.measured, ch.unit))
        with_band(entity, ch.expected, _residual_band(ch.residual, ch.swing, ch.stance), ch.unit)
        if ch.kind == "pressure":  # a pressure channel reads the point's normal force itself
            truth_series(entity, f"{pressure_foot[ch.sensor]}.{ch.channel}.fz", ch.unit)
        series.append(Series(entity, "residual", ch.residual, ch.unit))

    for foot, fe in est.feet.items():
        ft_here = [
            s.name for s in config.ft_sensors if s.foot == foot and s.name in est.measured_ft_wrench_sole
        ]
        for j, name in enumerate(WRENCH_COLUMNS):
            entity, unit = f"feet/{foot}/{name}", ("N" if j < 3 else "N*m")
            # The band is on the sensor tabs; here it would add 24 lines to 168 (+14 % to the file).
            series.append(Series(entity, "estimated", fe.wrench_sole[:, j], unit))
            for s in ft_here:
                series.append(Series(entity, f"measured_{s}", est.measured_ft_wrench_sole[s][:, j], unit))
            truth_series(entity, f"{foot}.{name}", unit)
        for i, point in enumerate(config.feet[foot].point_names):
            entity = f"feet/{foot}/{point}"
            series.append(Series(entity, "estimated", fe.point_normal_force[:, i], "N"))
            for s, f in est.measured_pressure_foot.items():
                if f == foot and s in est.measured_pressure:
                    series.append(Series(entity, f"measured_{s}", est.measured_pressure[s][:, i], "N"))
            truth_series(entity, f"{foot}.{point}.fz", "N")

    findings_json = [
        {
            "sensor": f.sensor,
            "channel": f.channel,
            "type": f.type,
            "start_s": f.start_s,
            "end_s": f.end_s,
            "magnitude": f.magnitude,
            "text": f.text,
        }
        for f in findings
    ]
    write_recording(
        target,
        recording_name=stem,
        t_ns=est.t_ns,
        series=series,
        phases=est.phase,
        findings=findings_json,
        summary_markdown="```\n" + summary + "\n```",
        start_ns=log.start_ns,
        robot=_robot_scene(log, config, est),
    )


# Half-width of an estimate's band: this many robust standard deviations of the residual (about 95 %).
_BAND_SIGMAS = 2.0
_BAND_MIN_FRAMES = 20
# Measured CoP only where the foot carries this fraction of the body weight (below, the ratio is noise).
_MEASURED_COP_MIN_LOAD = 0.02


def _residual_band(residual: np.ndarray, swing: np.ndarray, stance: np.ndarray) -> np.ndarray:
    """Band half-width per frame: 2 robust std (1.4826 MAD about the median, so a fault's offset does not widen
    it) of the residual over the swing frames where the foot swings, over the stance frames in single-support
    stance; NaN where the channel is not observable (double support, transitions) or too few frames."""
    band = np.full(residual.shape, np.nan)
    for mask in (swing, stance):
        sel = np.asarray(mask, dtype=bool) & np.isfinite(residual)
        if sel.sum() >= _BAND_MIN_FRAMES:
            r = residual[sel]
            band[mask] = _BAND_SIGMAS * 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return band


def _robot_scene(log: TrialLog, config: RobotConfig, est: Estimates) -> Any:
    """The 3-D scene: robot posed by the floating base and the encoders, soles, point forces (estimated and the
    pressure sensors'), CoPs (estimated; measured from the F/T sensor, else the pressure array), CoM, and the
    friction pyramid where one of the foot's QP (13) constraints binds."""
    from .estimate.estimator import cop_from_wrench
    from .estimate.wrench_qp import sole_constraint_matrix
    from .viz import RobotScene

    kin = est.kinematics
    n = est.n
    weight = est.total_mass_kg * GRAVITY_M_S2
    joints: dict[str, np.ndarray] = {}
    if log.joints is not None and log.joints.t_ns.size:
        jt = log.joints.t_ns
        for c, name in enumerate(log.joints.names):
            q = log.joints.position[:, c]
            ok = np.isfinite(q)
            if ok.any():
                joints[config.joint_map.get(name, name)] = np.interp(est.t_ns, jt[ok], q[ok])
    measured_points: dict[str, np.ndarray] = {}
    cop_measured: dict[str, np.ndarray] = {}
    active: dict[str, np.ndarray] = {}
    for foot, fc in config.feet.items():
        fe = est.feet[foot]
        for s, f in est.measured_pressure_foot.items():
            if f == foot and s in est.measured_pressure and foot not in measured_points:
                measured_points[foot] = est.measured_pressure[s]
        ft = [s.name for s in config.ft_sensors if s.foot == foot and s.name in est.measured_ft_wrench_sole]
        if ft:
            w = est.measured_ft_wrench_sole[ft[0]]
            cop_measured[foot] = cop_from_wrench(w, np.ones(n, dtype=bool), _MEASURED_COP_MIN_LOAD * weight)
        elif foot in measured_points:
            p = measured_points[foot]
            total = p.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cop = (p @ fc.contact_points_sole[:, :2]) / total[:, None]
            cop[~(total > _MEASURED_COP_MIN_LOAD * weight)] = np.nan
            cop_measured[foot] = cop
        # A constraint binds where G w reaches 0 (to a relative 1e-4 of the wrench: the solvers are exact).
        g = sole_constraint_matrix(config.friction_coefficient, fc.sole_polygon_bounds)
        w = np.nan_to_num(fe.wrench_sole)
        slack = w @ g.T  # (n, 9) <= 0
        tol = 1e-4 * np.linalg.norm(g, axis=1)[None, :] * np.linalg.norm(w, axis=1)[:, None]
        active[foot] = np.asarray(fe.contact, dtype=bool) & (w[:, 2] > 0) & np.any(slack > -tol, axis=1)
    return RobotScene(
        sole_position_world={f: kin.sole[f].position_world for f in config.feet},
        sole_rotation_world={f: kin.sole[f].rotation_world for f in config.feet},
        contact_points_sole={f: fc.contact_points_sole for f, fc in config.feet.items()},
        com_world=est.com_world,
        point_force_estimated={f: est.feet[f].point_normal_force for f in config.feet},
        point_force_measured=measured_points,
        cop_estimated_sole={f: est.feet[f].cop_sole for f in config.feet},
        cop_measured_sole=cop_measured,
        urdf_xml=config.urdf_xml,
        base_position_world=kin.base_position_world,
        base_rotation_world=kin.base_rotation_world,
        joint_positions=joints,
        friction_coefficient=config.friction_coefficient,
        friction_active=active,
        force_estimated_sole={f: est.feet[f].wrench_sole[:, :3] for f in config.feet},
    )
