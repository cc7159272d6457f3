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

from grf_audit.errors import InputError
from grf_audit.io.estimates_mcap import write_estimates_mcap
from grf_audit.io.reader import spill_log
from grf_audit.io.store import SpilledLog, release_memory
from grf_audit.parallel import Worker
from grf_audit.progress import Progress
from grf_audit.report.build import build_report, report_json, summary_text
from grf_audit.report.html import render_html
from grf_audit.results import Results
from grf_audit.robot.config import RobotConfig, config_from_metadata, load_config_file
from grf_audit.robot.model import RobotModel
from grf_audit.stream import DEFAULT_WINDOW_S, estimate_windows, trial_timeline
from grf_audit.types import TrialLog
from grf_audit.verdict.matched import rewrite_store
from grf_audit.verdict.run import judge, matching_of
from grf_audit.viz.data import RerunTarget
from grf_audit.viz.scene import robot_scene, scene_rows
from grf_audit.viz.writer import recording_worker, save_scene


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


def open_trial(
    log_path: str | Path,
    robot_config: str | Path | None,
    urdf: str | Path | None,
    scratch: Path,
) -> tuple[SpilledLog, RobotConfig]:
    """Read a log into ``scratch`` (``grf_audit.io.store``) and find its robot configuration (the given
    file, else the one the log carries). ``urdf`` overrides the configuration's URDF path."""
    if urdf is not None and robot_config is None:
        raise InputError(urdf, "--urdf needs --robot CONFIG (the configuration it belongs to)")
    config = load_config_file(robot_config, urdf=urdf) if robot_config is not None else None
    spilled = spill_log(log_path, scratch, config)
    if config is None:
        config = config_from_metadata(spilled.metadata, str(log_path))
    if config is None:
        raise InputError(
            log_path,
            "the log carries no robot configuration: pass one with --robot CONFIG "
            "(`grf-audit init LOG --urdf URDF` drafts one)",
        )
    kinds = {s.kind for s in spilled.streams.values()}
    missing = []
    if "imu" not in kinds:
        missing.append(f"IMU ({config.imu.topic}, sensor_msgs/msg/Imu)")
    if "joints" not in kinds:
        missing.append(f"joint states ({config.joint_topic}, sensor_msgs/msg/JointState)")
    if not kinds & {"wrench", "pressure"}:
        missing.append("any F/T (geometry_msgs/msg/WrenchStamped) or pressure sensor to audit")
    if missing:
        raise InputError(log_path, "missing signals: " + "; ".join(missing))
    return spilled, config


def load_trial(
    log_path: str | Path, robot_config: str | Path | None, urdf: str | Path | None = None
) -> tuple[TrialLog, RobotConfig]:
    """Read a whole log into memory and find its robot configuration (see ``open_trial``)."""
    with tempfile.TemporaryDirectory(prefix="grf_audit-read-") as scratch:
        spilled, config = open_trial(log_path, robot_config, urdf, Path(scratch))
        return spilled.window(), config


def run_audit(
    log_path: str | Path,
    out_dir: str | Path,
    robot_config: str | Path | None = None,
    model: str = "centroidal",
    rerun: Any | None = None,
    urdf: str | Path | None = None,
    rerun_rate_hz: float | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    show_progress: bool | None = None,
    mcap_out: bool = False,
) -> AuditResult:
    """Audit one log. ``rerun`` is a ``grf_audit.viz.rerun.RerunTarget``; None writes ``out_dir/<log stem>.rrd``.

    The trial is estimated ``window_s`` seconds at a time (``grf_audit.stream``: every frame as one
    whole-trial run gives it, so the report does not depend on ``window_s``); what the detectors and the
    recording need of every frame waits on disk (``grf_audit.io.store``), so memory does not grow with the
    trial's length. The recording is written meanwhile by a process of its own (``grf_audit.viz.writer``).
    ``show_progress``: a bar with rate and time left (None: when stdout is a terminal)."""
    log_path = Path(log_path)
    out_dir = Path(out_dir)
    scratch = Path(tempfile.mkdtemp(prefix="grf_audit-"))
    created = False
    done = False
    staging: Path | None = None
    writer: Worker | None = None
    results: Results | None = None
    try:
        spilled, config = open_trial(log_path, robot_config, urdf, scratch / "log")
        created = not out_dir.exists()
        out_dir.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".grf_audit-", dir=out_dir))
        stem = log_path.name.split(".")[0] if log_path.is_file() else log_path.name
        target = rerun or RerunTarget(save_path=staging / f"{stem}.rrd", series_rate_hz=rerun_rate_hz)
        release_memory()  # the reading's freed heap, before the windows' working memory grows
        span_s = (spilled.end_ns - spilled.start_ns) * 1e-9
        writer = recording_worker(
            target, stem, spilled.start_ns, _truth_beside(log_path), scratch / "writer", span_s
        )
        clock = trial_timeline(spilled)
        frame_t_ns = np.zeros(0, dtype=np.int64) if clock is None else clock.frame_t_ns
        robot = RobotModel.from_config(config)  # the one model of this audit, passed to who needs it
        results = Results(robot, scratch, frame_t_ns)
        with Progress(enabled=show_progress) as bars:
            task = bars.add_task(f"audit {log_path.name}", total=span_s, unit="s")
            for i, (plan, est, wlog) in enumerate(
                estimate_windows(spilled, robot, model, window_s=window_s, clock=clock)
            ):
                results.add(plan, est, wlog)
                # The scene's frames only (kinematics, wrenches and sensors picked first: 1/20 of the work).
                k0, k1 = plan.keep[0] - plan.first, plan.keep[1] - plan.first
                rows = scene_rows(est.t_ns, int(frame_t_ns[0]), k0, k1, first=plan.keep[0] == 0)
                scene = robot_scene(wlog, config, est, rows)
                scene_file = (
                    save_scene(scratch / f"scene{i}.pkl", scene, est.t_ns[rows]) if rows.size else None
                )
                if i == 0:
                    writer.send(
                        "open",
                        config,
                        frame_t_ns,
                        results.store,
                        results.channels,
                        results.measured_ft,
                        scene_file,
                    )
                writer.send("window", plan.keep[1], scene_file)
                task.update(completed=(int(est.t_ns[k1 - 1]) - spilled.start_ns) * 1e-9)
                # No malloc_trim here: the next window reuses these pages (the peak is one window's either way).
                del est, wlog, scene
            del clock  # its regularised times were the estimation's; the timeline stays in results
            log = spilled.summary()
            deleting = spilled.close_in_background()  # while the verdict runs
            est_view, channels = results.finish()
            verdict_task = bars.add_task("verdict and report", total=None)
            # Like with like first (verdict/matched.py): the stored comparisons become the matched ones, which
            # the recording, the report and the verdict then all show.
            matching = matching_of(log, config, est_view, channels)
            rewrite_store(results.store, channels.meta, est_view.t_ns, matching)
            writer.send("end", channels.masks, est_view.phase)
            # The verdict here while the writer sends the bands: a bar of its own (no rate to show).
            verdict = judge(log, config, model, est_view, channels, matching, robot.sensor_in_sole)
            present = set(est_view.measured_ft_wrench_sole) | set(est_view.measured_pressure)
            report = build_report(
                log,
                config,
                est_view.total_mass_kg,
                model,
                est_view.phase,
                int(np.sum(est_view.qp_failed)),
                verdict.findings,
                present,
                calibration=verdict.calibration,
                mass_check=verdict.mass_check,
                accuracy=verdict.accuracy,
                matching=verdict.matching,
                imu={
                    "orientation": None
                    if est_view.orientation_check is None
                    else est_view.orientation_check.to_json(),
                    "vibration": None if est_view.vibration is None else est_view.vibration.to_json(),
                },
            )
            summary = summary_text(report)
            verdict_task.update(total=1, completed=1)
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
            for f in verdict.findings
        ]
        writer.send("conclude", findings_json, "```\n" + summary + "\n```")
        (staging / "report.json").write_text(report_json(report), encoding="utf-8")
        (staging / "report.html").write_text(render_html(report, iter(channels)), encoding="utf-8")
        # The scratch directory may be on another file system (a tmpfs /tmp): move, not rename.
        shutil.move(results.parquet_path, staging / "estimates.parquet")
        if mcap_out:  # opt-in: a 10-minute trial's is ~100 MB and ~2 s of work
            write_estimates_mcap(staging / "estimates.parquet", staging / "estimates.mcap", report)
        writer.wait()
        deleting.join()
        files = []
        for f in sorted(staging.iterdir()):
            dest = out_dir / f.name
            f.replace(dest)
            files.append(dest)
        done = True
        return AuditResult(report, summary, out_dir, tuple(files))
    finally:
        if results is not None:
            results.parquet.close_quietly()
        if writer is not None:
            writer.close()
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if not done and created:  # an error: leave no trace, not even the directory made for the outputs
            shutil.rmtree(out_dir, ignore_errors=True)
        shutil.rmtree(scratch, ignore_errors=True)


def _truth_beside(log_path: Path) -> Path | None:
    """The simulator's ground-truth sidecar ``<log>.truth.parquet``, when there is one."""
    cand = log_path.with_name(log_path.name.split(".")[0] + ".truth.parquet")
    return cand if cand.is_file() else None
