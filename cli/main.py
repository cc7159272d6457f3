"""``grf-audit``: the command-line front end. Thin: it parses, calls the library, prints, and maps errors to
exit codes (0 no faulty sensor, 1 at least one faulty sensor, 2 any error). No estimation logic lives here.

Data goes to stdout, progress and messages to stderr. Only argparse and pathlib are loaded until the input
files have been checked, so that a mistyped path is reported at once, not after the numerical stack loads."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from grf_audit import __version__
from grf_audit.errors import GrfAuditError, InputError

EXIT_OK, EXIT_FAULTY, EXIT_ERROR = 0, 1, 2
# A closed stdout (``grf-audit inspect --json LOG | head -1``) ends as a process killed by SIGPIPE does,
# 128 + 13, quietly: not 0, which would claim "no faulty sensor" for a verdict nobody read.
EXIT_BROKEN_PIPE = 128 + 13

EXIT_CODES = """exit status:
  0  no faulty sensor (audit, batch), or done (simulate, inspect, init)
  1  at least one faulty sensor
  2  any error: one line on stderr naming the file and the problem (also when stopped by Ctrl-C or SIGTERM)
  141  stdout closed before all was printed (| head): quietly, as a process ended by SIGPIPE
"""

FAULT_GRAMMAR = """fault grammar (--fault SENSOR[.CHANNEL]:TYPE[:MAGNITUDE][@START[-END]]):
  SENSOR   ft_left, ft_right (channels fx fy fz in N, tx ty tz in N·m, sensor frame),
           pressure_left, pressure_right (channels p1 p2 p3 p4, N); no channel or * means all
  TYPE     bias M (adds M), drift M (M per s), gain M (factor), stuck (holds the value at START),
           dropout (whole messages missing), noise M (added standard deviation), saturation M (clips at ±M),
           spikes M (single-sample spikes of amplitude M), delay M (lags by M s)
  START-END  s from the first message; without @ the whole trial, without END until the end
  examples: ft_right.fz:bias:+80@3.0-8.0  pressure_left.p2:stuck@4  ft_left:dropout@5-5.5
"""


def _parser() -> argparse.ArgumentParser:
    raw = argparse.RawDescriptionHelpFormatter
    p = argparse.ArgumentParser(
        prog="grf-audit",
        description="Audit the foot force sensors of a walking robot log.",
        epilog=EXIT_CODES + "\n" + "Each command's --help says more (simulate's: the fault grammar).",
        formatter_class=raw,
    )
    p.add_argument("--version", action="version", version=f"grf-audit {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    log_help = "the log: an MCAP file, a ROS 2 bag directory or a ROS 1 .bag"
    models: dict[str, Any] = {
        "choices": ("paper", "centroidal"),
        "default": "centroidal",
        "help": "whole-body force model: centroidal (default; Note 1 done) or paper (eq. 1 as printed)",
    }

    a = sub.add_parser(
        "audit",
        help="audit a recorded walking trial (MCAP, ROS 2 bag directory or ROS 1 .bag)",
        epilog=EXIT_CODES,
        formatter_class=raw,
    )
    a.add_argument("log", type=Path, help=log_help)
    a.add_argument("--robot", type=Path, help="robot configuration (JSON); default: the one the log carries")
    a.add_argument("--urdf", type=Path, help="URDF to use instead of the one the configuration names")
    a.add_argument("--out", type=Path, default=None, help="output folder (default: ./audit-<log stem>)")
    a.add_argument("--model", **models)
    a.add_argument(
        "--format",
        choices=("text", "json"),
        default="text",
        help="what to print on stdout: a summary (default) or report.json",
    )
    a.add_argument(
        "--mcap-out",
        action="store_true",
        help="also write estimates.mcap: the estimated wrench (geometry_msgs/msg/WrenchStamped) and contact "
        "(std_msgs/msg/Bool) per foot and the findings (diagnostic_msgs/msg/DiagnosticArray), to overlay on the "
        "log in Foxglove or PlotJuggler",
    )
    a.add_argument(
        "--rerun-rate",
        type=float,
        metavar="HZ",
        help="rows per second of the recording's time series (default: every frame up to 10 min, "
        "then a min/max envelope that keeps spikes)",
    )
    rr = a.add_mutually_exclusive_group()
    rr.add_argument("--spawn", action="store_true", help="stream the recording to a new Rerun viewer")
    rr.add_argument("--connect", metavar="URL", help="stream the recording to a running Rerun viewer")

    s = sub.add_parser(
        "simulate",
        help="simulate a walking trial in MuJoCo and write it as MCAP (+ truth, faults, configuration, URDF)",
        epilog=FAULT_GRAMMAR + "\n" + EXIT_CODES,
        formatter_class=raw,
    )
    s.add_argument(
        "out",
        type=Path,
        help="output .mcap; OUT.truth.parquet, OUT.faults.json, OUT.robot.json and OUT.urdf go beside it",
    )
    s.add_argument("--duration", type=float, default=10.6, help="trial length, s (default 10.6)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the sensors' noise and offsets")
    s.add_argument(
        "--profile",
        default="ideal",
        help="how far the sensors are from ideal ones: ideal (default); filtered (F/T through a 5 Hz first-order "
        "low-pass, as a robot's estimator logs them); real (8 Hz F/T, 200 Hz jittered encoders, IMU vibration, "
        "a 2.3 kg payload the URDF lacks); icub (3 Hz F/T, 100 Hz encoders, vibration, 3.1 kg payload and Fx "
        "reading -0.1 Fz on both F/T sensors, listed in OUT.faults.json)",
    )
    s.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a sensor fault, e.g. ft_right.fz:bias:+80@3.0-8.0 (repeatable; grammar below)",
    )

    b = sub.add_parser(
        "batch",
        help="audit many logs in parallel on Dask and write a fleet summary",
        epilog=EXIT_CODES,
        formatter_class=raw,
    )
    b.add_argument("logs", nargs="+", help="log files, directories, globs, or list files (one path per line)")
    b.add_argument(
        "--out", type=Path, required=True, help="output folder (one sub-folder per log + fleet files)"
    )
    b.add_argument("--robot", type=Path, help="robot configuration for every log (default: each log's own)")
    b.add_argument("--model", **models)
    b.add_argument(
        "--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (default: a local cluster)"
    )
    b.add_argument("--workers", type=int, help="local cluster size (default: one per core)")

    i = sub.add_parser(
        "inspect",
        help="list a log's topics, types, counts, rates, gaps and stream issues, and the signals an audit uses",
        epilog=EXIT_CODES,
        formatter_class=raw,
    )
    i.add_argument("log", type=Path, help=log_help)
    i.add_argument("--json", action="store_true", help="print JSON instead of a table")

    n = sub.add_parser(
        "init",
        help="draft a robot configuration for a log from its messages and the robot's URDF",
        description="Draft a robot configuration (schemas/robot_config.schema.json) for a log: the IMU,\n"
        "joints, F/T sensors, feet, soles and contact points guessed from the log's messages and the URDF,\n"
        "validated as the audit loads it. Prints what it guessed and what to check.",
        epilog=EXIT_CODES,
        formatter_class=raw,
    )
    n.add_argument("log", type=Path, help=log_help)
    n.add_argument("--urdf", type=Path, required=True, help="the robot's URDF")
    n.add_argument(
        "--out", type=Path, default=None, help="configuration to write (default: ./<log stem>.robot.json)"
    )
    return p


def _check_inputs(args: argparse.Namespace) -> None:
    """The named input files exist and can be read (the library checks them again, later and slower)."""
    for name in ("log", "robot", "urdf"):
        path = getattr(args, name, None)
        if path is None:
            continue
        if not path.exists():
            raise InputError(path, "no such file or directory")
        if path.is_dir() and name == "log":  # a ROS 2 bag directory: the reader checks its contents
            if not os.access(path, os.R_OK | os.X_OK):
                raise InputError(path, "permission denied")
            continue
        if path.is_dir():
            raise InputError(path, "is a directory, not a file")
        try:
            with path.open("rb") as f:
                empty = not f.read(1)
        except OSError as err:
            raise InputError(path, err.strerror or type(err).__name__) from None
        if empty:
            raise InputError(path, "empty file")


def _audit(args: argparse.Namespace) -> int:
    from grf_audit.audit import run_audit
    from grf_audit.report.build import summary_text
    from grf_audit.viz.rerun import RerunTarget

    out = args.out if args.out is not None else Path(f"audit-{args.log.name.split('.')[0]}")
    target = None
    if args.spawn:
        target = RerunTarget(spawn=True, series_rate_hz=args.rerun_rate)
    elif args.connect:
        target = RerunTarget(connect_url=args.connect, series_rate_hz=args.rerun_rate)
    if args.rerun_rate is not None and not args.rerun_rate > 0:
        raise GrfAuditError(f"--rerun-rate must be a positive rate in Hz, got {args.rerun_rate}")
    result = run_audit(
        args.log,
        out,
        robot_config=args.robot,
        model=args.model,
        rerun=target,
        urdf=args.urdf,
        rerun_rate_hz=args.rerun_rate,
        mcap_out=args.mcap_out,
    )
    if args.format == "json":
        print(json.dumps(result.report, indent=2))
    else:
        colour = sys.stdout.isatty() and not os.environ.get("NO_COLOR") and os.environ.get("TERM") != "dumb"
        print(summary_text(result.report, colour=colour))
        print("wrote " + ", ".join(str(f) for f in result.files))
    return EXIT_FAULTY if result.exit_code else EXIT_OK


def _simulate(args: argparse.Namespace) -> int:
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    try:
        faults = [parse_fault(spec) for spec in args.fault]
    except ValueError as err:
        raise GrfAuditError(f"--fault: {err}") from err
    if args.duration <= 0 or args.duration > 3600 * 4:
        raise GrfAuditError(f"--duration must be in (0, 14400] s, got {args.duration}")
    from grf_audit.sim.sensors import sensor_profile

    try:
        sensor_profile(args.profile)
    except ValueError as err:
        raise GrfAuditError(f"--profile: {err}") from err
    res = simulate_trial(
        args.out, duration_s=args.duration, seed=args.seed, faults=faults, profile=args.profile
    )
    print(f"wrote {', '.join(str(p) for p in res.files)}")
    return EXIT_OK


def _batch(args: argparse.Namespace) -> int:
    from grf_audit.batch import run_batch

    logs = args.logs[0] if len(args.logs) == 1 else args.logs
    result = run_batch(
        logs,
        args.out,
        robot_config=args.robot,
        model=args.model,
        scheduler=args.scheduler,
        n_workers=args.workers,
    )
    print(result.summary)
    return result.exit_code


def _inspect(args: argparse.Namespace) -> int:
    from grf_audit.io.inspect import format_inspect, inspect_log

    info = inspect_log(args.log)
    print(json.dumps(info, indent=2) if args.json else format_inspect(info))
    if info["streams_error"]:
        # What could be listed is shown; the streams an audit needs do not read: that is bad input (exit 2).
        raise InputError(args.log, info["streams_error"])
    return EXIT_OK


def _init(args: argparse.Namespace) -> int:
    from grf_audit.robot.draft import draft_config

    out = args.out if args.out is not None else Path(f"{args.log.name.split('.')[0]}.robot.json")
    draft = draft_config(args.log, args.urdf, out)
    print(draft.notes_text())
    print(f"wrote {out}")
    return EXIT_OK


def _terminated(signum: int, frame: object) -> None:
    # As Ctrl-C: the audit's clean-up runs (no scratch files, helper processes or half-written outputs left).
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")  # Rerun collects usage data unless told not to
    args = _parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        _check_inputs(args)
        commands = {
            "audit": _audit,
            "simulate": _simulate,
            "batch": _batch,
            "inspect": _inspect,
            "init": _init,
        }
        code = commands[args.command](args)
        sys.stdout.flush()  # a closed pipe shows here, inside the handler, not at the interpreter's exit
        return code
    except BrokenPipeError:
        # Python's documented remedy: point stdout at devnull so that the final flush at exit cannot fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except GrfAuditError as err:
        print(f"grf-audit: error: {err}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("grf-audit: interrupted", file=sys.stderr)
        return EXIT_ERROR
    except Exception as err:  # a bug of ours: still one line and exit 2, full traceback on request
        if os.environ.get("GRF_AUDIT_DEBUG"):
            raise
        where = getattr(args, "log", None) or getattr(args, "out", None)
        print(
            f"grf-audit: internal error on {where}: {type(err).__name__}: {err} "
            "(set GRF_AUDIT_DEBUG=1 for a traceback)",
            file=sys.stderr,
        )
        return EXIT_ERROR
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
