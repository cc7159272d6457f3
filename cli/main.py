"""``grf-audit``: the command-line front end. Thin: it parses, calls the library, prints, and maps errors to
exit codes (0 no faulty sensor, 1 at least one faulty sensor, 2 any error). No estimation logic lives here."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from grf_audit import __version__
from grf_audit.errors import GrfAuditError

EXIT_OK, EXIT_FAULTY, EXIT_ERROR = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="grf-audit", description="Audit the foot force sensors of a walking robot log."
    )
    p.add_argument("--version", action="version", version=f"grf-audit {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    a = sub.add_parser(
        "audit", help="audit a recorded walking trial (MCAP, ROS 2 bag directory or ROS 1 .bag)"
    )
    a.add_argument("log", type=Path)
    a.add_argument("--robot", type=Path, help="robot configuration (JSON); default: the one the log carries")
    a.add_argument("--urdf", type=Path, help="URDF to use instead of the one the configuration names")
    a.add_argument("--out", type=Path, default=None, help="output folder (default: ./audit-<log stem>)")
    a.add_argument(
        "--model",
        choices=("paper", "centroidal"),
        default="centroidal",
        help="whole-body force model: centroidal (default; Note 1 done) or paper (eq. 1 as printed)",
    )
    a.add_argument("--format", choices=("text", "json"), default="text", help="what to print")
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

    s = sub.add_parser("simulate", help="simulate a walking trial in MuJoCo and write it as MCAP (+ truth)")
    s.add_argument("out", type=Path, help="output .mcap; OUT.truth.parquet and OUT.faults.json go beside it")
    s.add_argument("--duration", type=float, default=10.6, help="trial length, s (default 10.6)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a sensor fault, e.g. ft_right.fz:bias:+80@3.0-8.0 (repeatable; see README)",
    )

    b = sub.add_parser("batch", help="audit many logs in parallel on Dask and write a fleet summary")
    b.add_argument("logs", nargs="+", help="log files, directories, globs, or list files (one path per line)")
    b.add_argument(
        "--out", type=Path, required=True, help="output folder (one sub-folder per log + fleet files)"
    )
    b.add_argument("--robot", type=Path, help="robot configuration for every log (default: each log's own)")
    b.add_argument("--model", choices=("paper", "centroidal"), default="centroidal")
    b.add_argument(
        "--scheduler", metavar="ADDRESS", help="an existing Dask scheduler (default: a local cluster)"
    )
    b.add_argument("--workers", type=int, help="local cluster size (default: one per core)")

    i = sub.add_parser(
        "inspect",
        help="list a log's topics, types, counts, rates, gaps and stream issues, and the signals an audit uses",
    )
    i.add_argument("log", type=Path)
    i.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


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
    res = simulate_trial(args.out, duration_s=args.duration, seed=args.seed, faults=faults)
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
    from grf_audit.errors import InputError
    from grf_audit.io.inspect import format_inspect, inspect_log

    info = inspect_log(args.log)
    print(json.dumps(info, indent=2) if args.json else format_inspect(info))
    if info["streams_error"]:
        # What could be listed is shown; the streams an audit needs do not read: that is bad input (exit 2).
        raise InputError(args.log, info["streams_error"])
    return EXIT_OK


def _terminated(signum: int, frame: object) -> None:
    # As Ctrl-C: the audit's clean-up runs (no scratch files, helper processes or half-written outputs left).
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")  # Rerun collects usage data unless told not to
    args = _parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        commands = {"audit": _audit, "simulate": _simulate, "batch": _batch, "inspect": _inspect}
        return commands[args.command](args)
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
