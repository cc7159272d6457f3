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

from .compare import ChannelResidual, ft_residuals, pressure_residuals
from .detect import DetectionContext, Finding, detect_all
from .errors import InputError
from .estimate.estimator import Estimates, estimate, to_dataframe
from .io.reader import read_log
from .report import build_report, report_json, summary_text
from .robots.config import RobotConfig, config_from_metadata, load_config_file
from .types import TrialLog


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


def load_trial(log_path: str | Path, robot_config: str | Path | None) -> tuple[TrialLog, RobotConfig]:
    """Read a log and find its robot configuration (the given file, else the one the log carries)."""
    config = load_config_file(robot_config) if robot_config is not None else None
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
) -> AuditResult:
    """Audit one log. ``rerun`` is a ``grf_audit.viz.RerunTarget``; None writes ``out_dir/<log stem>.rrd``."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    log, config = load_trial(log_path, robot_config)
    est = estimate(log, config, model=model)
    mass = float(est.total_mass_kg)
    channels = ft_residuals(est, config, mass) + pressure_residuals(est, config, mass)
    ctx = DetectionContext(start_ns=log.start_ns, end_ns=log.end_ns, model=model)
    findings = detect_all(channels, ctx)
    present = set(est.measured_ft_wrench_sole) | set(est.measured_pressure)
    report = build_report(log, config, mass, model, est.phase, int(np.sum(est.qp_failed)), findings, present)
    summary = summary_text(report)

    out_dir.mkdir(parents=True, exist_ok=True)
    stem = log_path.name.split(".")[0] if log_path.is_file() else log_path.name
    staging = Path(tempfile.mkdtemp(prefix=".grf_audit-", dir=out_dir))
    try:
        (staging / "report.json").write_text(report_json(report), encoding="utf-8")
        to_dataframe(est, config).to_parquet(staging / "estimates.parquet", index=False)
        from .viz import RerunTarget  # Rerun is imported only when a recording is written

        target = rerun if rerun is not None else RerunTarget(save_path=staging / f"{stem}.rrd")
        _write_rerun(target, stem, log, config, est, channels, findings, summary, _truth_beside(log_path))
        files = []
        for f in sorted(staging.iterdir()):
            dest = out_dir / f.name
            f.replace(dest)
            files.append(dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return AuditResult(report, summary, out_dir, tuple(files))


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
    from .viz import Series, write_recording

    series: list[Series] = []
    for ch in channels:
        base = f"sensors/{ch.sensor}/{ch.channel}"
        series.append(Series(f"{base}/measured", "measured", ch.measured, ch.unit))
        series.append(Series(f"{base}/estimated", "estimated", ch.expected, ch.unit))
        series.append(Series(f"{base}/residual", "residual", ch.residual, ch.unit))
    names = ("fx", "fy", "fz", "mx", "my", "mz")
    truth_t = np.zeros(0) if truth is None else truth["t_ns"].to_numpy()
    for foot, fe in est.feet.items():
        for j, name in enumerate(names):
            unit = "N" if j < 3 else "N*m"
            series.append(Series(f"feet/{foot}/{name}/estimated", "estimated", fe.wrench_sole[:, j], unit))
            for s in config.ft_sensors:
                if s.foot == foot and s.name in est.measured_ft_wrench_sole:
                    w = est.measured_ft_wrench_sole[s.name]
                    series.append(Series(f"feet/{foot}/{name}/measured_{s.name}", "measured", w[:, j], unit))
            if truth is not None and f"{foot}.{name}" in truth:
                vals = np.interp(est.t_ns, truth_t, truth[f"{foot}.{name}"].to_numpy())
                series.append(Series(f"feet/{foot}/{name}/truth", "truth", vals, unit))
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
    )
