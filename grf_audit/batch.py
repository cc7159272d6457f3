"""Fleets of logs: audit many recordings in parallel on Dask and summarise them per log and per sensor.

``run_batch`` finds the logs (directories, globs, list files), skips those whose report is up to date, sends
the rest to a Dask cluster (a local one on loopback by default, or an existing scheduler), one task per log,
and writes the fleet summary: ``fleet.csv``, ``fleet.parquet`` and ``fleet.html`` (``grf_audit.report.fleet``),
rows sorted by the logs' start time so that a sensor degrading from one trial to the next reads down a column.

Each log's outputs go to ``out_dir/<log stem>`` (the stem gets a short hash of the log's path when two logs
of the batch share it). A log that fails is reported with its one-line error and does not stop the others;
a failed log is tried again on the next run. With a remote scheduler, the logs and ``out_dir`` must be on a
file system the workers see under the same paths, and the workers need grf_audit installed.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from grf_audit import __version__
from grf_audit.errors import GrfAuditError, InputError, MissingExtraError
from grf_audit.progress import Progress

LOG_SUFFIXES = (".mcap", ".bag")
STATE_NAME = "batch_state.json"
STATE_VERSION = 1
FLEET_FILES = ("fleet.csv", "fleet.parquet", "fleet.html")
FLEET_COLUMNS = (
    "log",
    "name",
    "log_start",
    "log_start_ns",
    "duration_s",
    "batch_status",
    "sensor",
    "kind",
    "status",
    "n_findings",
    "finding_types",
    "first_onset_s",
    "message",
)
_MAGICS = (b"\x89MCAP0\r\n", b"#ROSBAG V2.0\n")
_GLOB_CHARS = frozenset("*?[")


@dataclass(frozen=True)
class LogOutcome:
    """One log of a batch. ``status``: audited | skipped (report up to date) | error (``message`` says why)."""

    log: Path
    name: str
    status: str
    out_dir: Path
    message: str = ""
    seconds: float = 0.0
    report: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def faulty(self) -> tuple[str, ...]:
        return tuple(self.report["verdict"]["faulty"]) if self.report else ()


@dataclass(frozen=True)
class BatchResult:
    out_dir: Path
    logs: tuple[LogOutcome, ...]
    fleet: pd.DataFrame = field(repr=False)
    files: tuple[Path, ...]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.logs)

    @property
    def exit_code(self) -> int:
        """2: at least one log failed; 1: at least one faulty sensor; 0: neither (as ``grf-audit audit``)."""
        if self.count("error"):
            return 2
        return 1 if any(o.faulty for o in self.logs) else 0

    @property
    def summary(self) -> str:
        lines = [
            f"{len(self.logs)} logs: {self.count('audited')} audited, {self.count('skipped')} up to date, "
            f"{self.count('error')} failed; faulty sensors in {sum(bool(o.faulty) for o in self.logs)}"
        ]
        for o in self.logs:
            if o.status == "error":
                lines.append(f"  ERROR {o.name}: {o.message}")
            elif o.faulty:
                lines.append(f"  faulty {o.name}: {', '.join(o.faulty)}")
        return "\n".join(lines)


def run_batch(
    logs: Sequence[str | Path] | str | Path,
    out_dir: str | Path,
    *,
    robot_config: str | Path | None = None,
    model: str = "centroidal",
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: bool | None = None,
) -> BatchResult:
    """Audit every log of ``logs`` into ``out_dir/<stem>`` on Dask and write the fleet summary there.

    ``logs``: paths of logs, directories (every ``*.mcap``, ``*.bag`` and rosbag2 folder inside, recursively),
    glob patterns, or list files (one of those per line, relative to the list file; ``#`` starts a comment).
    ``scheduler``: the address of a running Dask scheduler (``tcp://host:8786``); None starts a local cluster
    of ``n_workers`` processes (default: one per core, at most one per log) on 127.0.0.1.
    ``progress``: a bar per finished log; None draws it when stdout is a terminal.
    """
    if scheduler is not None and n_workers is not None:
        raise GrfAuditError(
            "--workers sets the size of the local cluster: it cannot be used with --scheduler"
        )
    if n_workers is not None and n_workers < 1:
        raise GrfAuditError(f"--workers must be at least 1, got {n_workers}")
    out_dir = Path(out_dir).resolve()
    config_path = None if robot_config is None else Path(robot_config).resolve()
    if config_path is not None and not config_path.is_file():
        raise InputError(config_path, "no such robot configuration file")
    found = find_logs(logs, exclude=out_dir)
    names = output_names(found)
    out_dir.mkdir(parents=True, exist_ok=True)
    state = _read_state(out_dir)

    outcomes: dict[Path, LogOutcome] = {}
    todo: list[Path] = []
    for log in found:
        sub = out_dir / names[log]
        report = up_to_date_report(log, sub, config_path, model, state.get(names[log]))
        if report is not None:
            outcomes[log] = LogOutcome(log, names[log], "skipped", sub, report=report)
        else:
            todo.append(log)

    if todo:
        with Progress(enabled=progress) as bar:
            task = bar.add_task("audit", total=len(todo), unit="log")
            task.advance(0)

            def done(outcome: LogOutcome) -> None:
                outcomes[outcome.log] = outcome
                task.advance(1)
                if outcome.status == "error":
                    bar.log(f"ERROR {outcome.log}: {outcome.message}")

            jobs = [(log, out_dir / names[log]) for log in todo]
            _run_on_dask(jobs, config_path, model, scheduler, n_workers, done)

    ordered = tuple(outcomes[log] for log in found)
    for o in ordered:
        if o.status == "audited":
            state[o.name] = _state_entry(o.log, config_path, model)
        elif o.status == "error":
            state.pop(o.name, None)  # a failed log is tried again next time
    _write_state(out_dir, state)
    fleet = fleet_table(ordered)
    files = write_fleet(fleet, out_dir, ordered)
    return BatchResult(out_dir, ordered, fleet, files)


# --- finding the logs ---------------------------------------------------------------------------------------


def find_logs(items: Sequence[str | Path] | str | Path, exclude: Path | None = None) -> list[Path]:
    """The logs named by ``items`` (see ``run_batch``), absolute, without duplicates, in a stable order."""
    if isinstance(items, (str, Path)):
        items = [items]
    out: dict[Path, None] = {}
    for item in items:
        for log in _expand(str(item), Path.cwd(), exclude, allow_list=True):
            out.setdefault(log, None)
    if not out:
        raise InputError(", ".join(str(i) for i in items) or None, "no logs found (*.mcap, *.bag, rosbag2)")
    return list(out)


def _expand(item: str, base: Path, exclude: Path | None, allow_list: bool) -> list[Path]:
    p = Path(item).expanduser()
    p = p if p.is_absolute() else base / p
    if p.exists():
        return _expand_path(p.resolve(), exclude, allow_list)
    if _GLOB_CHARS & set(item):
        matches = sorted(glob.glob(str(p), recursive=True))
        if not matches:
            raise InputError(item, "the pattern matches no file")
        logs: list[Path] = []
        for m in map(Path, matches):
            if exclude is None or not (m.resolve() == exclude or exclude in m.resolve().parents):
                logs.extend(_expand_path(m.resolve(), exclude, allow_list=False))
        return logs
    raise InputError(p, "no such file or directory")


def _expand_path(p: Path, exclude: Path | None, allow_list: bool) -> list[Path]:
    if p.is_dir():
        return [p] if (p / "metadata.yaml").is_file() else _scan_dir(p, exclude)
    if _is_log_file(p):
        return [p]
    if not allow_list:
        return []  # a glob may match other files beside the logs
    return _read_list_file(p, exclude)


def _scan_dir(root: Path, exclude: Path | None) -> list[Path]:
    """Every log under ``root``; a rosbag2 folder is one log (its own .mcap/.db3 files are not logs)."""
    logs: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if exclude is not None and (here == exclude or exclude in here.parents):
            dirnames[:] = []
            continue
        if (here / "metadata.yaml").is_file() and here != root:
            logs.append(here)
            dirnames[:] = []
            continue
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        logs.extend(here / f for f in sorted(filenames) if Path(f).suffix in LOG_SUFFIXES)
    return sorted(logs)


def _is_log_file(p: Path) -> bool:
    if p.suffix in LOG_SUFFIXES or p.suffix == ".db3":
        return True
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return head.startswith(_MAGICS)


def _read_list_file(p: Path, exclude: Path | None) -> list[Path]:
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError(p, "neither a log (MCAP, ROS bag) nor a list of logs (UTF-8 text)") from None
    except OSError as err:
        raise InputError(p, f"cannot read: {err.strerror}") from None
    logs: list[Path] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            logs.extend(_expand(line, p.parent, exclude, allow_list=False))
        except InputError as err:
            raise InputError(p, f"line {lineno}: {err}") from None
    return logs


def output_names(logs: Iterable[Path]) -> dict[Path, str]:
    """Each log's output folder name: its stem, plus a hash of its path where two logs share the stem."""
    logs = list(logs)
    stems = {log: _stem(log) for log in logs}
    counts: dict[str, int] = {}
    for s in stems.values():
        counts[s] = counts.get(s, 0) + 1
    return {
        log: s if counts[s] == 1 else f"{s}-{hashlib.sha1(str(log).encode()).hexdigest()[:8]}"
        for log, s in stems.items()
    }


def _stem(log: Path) -> str:
    # As the pipeline names the recording: the name up to its first dot (walk.mcap, walk.orig.bag -> walk).
    stem = log.name.split(".")[0] if not log.is_dir() else log.name
    return stem if stem not in ("", ".", "..") else log.name.lstrip(".") or "log"


# --- up-to-date reports -------------------------------------------------------------------------------------


def up_to_date_report(
    log: Path, sub: Path, config: Path | None, model: str, entry: dict[str, Any] | None
) -> dict[str, Any] | None:
    """The report in ``sub`` if it is still valid for this log, configuration, model and tool version."""
    if entry is None or entry != _state_entry(log, config, model):
        return None  # another log, config file, model or version wrote it (or a run that failed)
    report_path = sub / "report.json"
    try:
        report_mtime = report_path.stat().st_mtime_ns
        if report_mtime <= _mtime_ns(log) or (
            config is not None and report_mtime <= config.stat().st_mtime_ns
        ):
            return None
        report = json.loads(report_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (
        report.get("tool", {}).get("version") != __version__
        or report.get("estimator", {}).get("model") != model
    ):
        return None
    return report


def _mtime_ns(log: Path) -> int:
    """A log's modification time; a rosbag2 folder's is its newest file's."""
    if log.is_dir():
        return max((f.stat().st_mtime_ns for f in log.rglob("*") if f.is_file()), default=0)
    return log.stat().st_mtime_ns


def _state_entry(log: Path, config: Path | None, model: str) -> dict[str, Any]:
    return {
        "log": str(log),
        "config": None if config is None else str(config),
        "model": model,
        "tool": __version__,
    }


def _read_state(out_dir: Path) -> dict[str, Any]:
    try:
        doc = json.loads((out_dir / STATE_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if (
        not isinstance(doc, dict)
        or doc.get("version") != STATE_VERSION
        or not isinstance(doc.get("logs"), dict)
    ):
        return {}
    return dict(doc["logs"])


def _write_state(out_dir: Path, logs: dict[str, Any]) -> None:
    doc = {"version": STATE_VERSION, "logs": dict(sorted(logs.items()))}
    _atomic_write(out_dir / STATE_NAME, lambda p: p.write_text(json.dumps(doc, indent=1) + "\n", "utf-8"))


# --- the Dask side ------------------------------------------------------------------------------------------


def audit_one(log: str, out: str, robot_config: str | None, model: str) -> dict[str, Any]:
    """One task on a worker: audit ``log`` into ``out``; never raises (an error is the task's result)."""
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
    t0 = time.perf_counter()
    try:
        from grf_audit.audit import run_audit

        result = run_audit(log, out, robot_config=robot_config, model=model, rerun=None)
        return {"status": "audited", "report": result.report, "seconds": time.perf_counter() - t0}
    except GrfAuditError as err:
        message = str(err)
    except Exception as err:  # a bug of ours or a library's: still one line, and the batch goes on
        message = f"internal error: {type(err).__name__}: {err}"
    return {"status": "error", "message": _one_line(message), "seconds": time.perf_counter() - t0}


def _one_line(text: str) -> str:
    lines = [ln.strip() for ln in str(text).splitlines() if ln.strip()]
    return " / ".join(lines)[:500] if lines else "unknown error"


def _run_on_dask(
    jobs: list[tuple[Path, Path]],
    config: Path | None,
    model: str,
    scheduler: str | None,
    n_workers: int | None,
    done: Callable[[LogOutcome], None],
) -> None:
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise MissingExtraError("dask.distributed", "fleet") from None

    with contextlib.ExitStack() as stack:
        if scheduler is None:
            n = n_workers if n_workers is not None else max(1, min(os.cpu_count() or 1, len(jobs)))
            # Processes, not threads: the audit holds the GIL in Python stages. One thread each, and Dask's
            # nanny pins the BLAS threads to one, so n workers use n cores. Loopback only, no dashboard.
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address="127.0.0.1:0",  # its HTTP server on loopback, any free port
                    scheduler_kwargs={"dashboard": False},
                    silence_logs=logging.CRITICAL,  # a failed log is reported in its outcome
                )
            )
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout="10s"))
            except (OSError, TimeoutError, ValueError) as err:
                raise GrfAuditError(f"cannot reach the Dask scheduler at {scheduler}: {err}") from None
        cfg = None if config is None else str(config)
        futures = {}
        for log, sub in jobs:
            fut = client.submit(audit_one, str(log), str(sub), cfg, model, pure=False, retries=0)
            futures[fut.key] = (fut, log, sub)
        for fut in as_completed([f for f, _, _ in futures.values()]):
            _, log, sub = futures[fut.key]
            try:
                res = fut.result()
            except Exception as err:  # the worker died (KilledWorker) or the task could not run
                res = {
                    "status": "error",
                    "message": _one_line(f"{type(err).__name__}: {err}"),
                    "seconds": 0.0,
                }
            done(
                LogOutcome(
                    log,
                    sub.name,
                    res["status"],
                    sub,
                    message=res.get("message", ""),
                    seconds=float(res.get("seconds", 0.0)),
                    report=res.get("report"),
                )
            )


# --- the fleet summary --------------------------------------------------------------------------------------


def fleet_table(outcomes: Iterable[LogOutcome]) -> pd.DataFrame:
    """One row per log and sensor (one row with no sensor for a log that failed), by log start time."""
    rows: list[dict[str, Any]] = []
    for o in outcomes:
        base: dict[str, Any] = {
            "log": str(o.log),
            "name": o.name,
            "batch_status": o.status,
            "message": o.message,
        }
        if o.report is None:
            rows.append(
                {**base, "log_start": "", "log_start_ns": None, "duration_s": float("nan"), "sensor": "",
                 "kind": "", "status": "error", "n_findings": 0, "finding_types": "",
                 "first_onset_s": float("nan")}
            )  # fmt: skip
            continue
        start_ns = int(o.report["log"]["start_ns"])
        base |= {
            "log_start": _iso_utc(start_ns),
            "log_start_ns": start_ns,
            "duration_s": float(o.report["log"]["duration_s"]),
        }
        for s in o.report["sensors"] or [{"sensor": "", "kind": "", "status": "ok", "findings": []}]:
            onsets = [f["start_s"] for f in s["findings"] if f.get("start_s") is not None]
            rows.append(
                {
                    **base,
                    "sensor": s["sensor"],
                    "kind": s["kind"],
                    "status": s["status"],
                    "n_findings": len(s["findings"]),
                    "finding_types": ";".join(sorted({f["type"] for f in s["findings"]})),
                    "first_onset_s": float(min(onsets)) if onsets else float("nan"),
                }
            )
    df = pd.DataFrame(rows, columns=list(FLEET_COLUMNS))
    # From the Python ints, not from the frame's column: None among them would make it float64 and round
    # nanosecond timestamps (~1.8e18) to a multiple of 256 ns.
    df["log_start_ns"] = pd.array([r["log_start_ns"] for r in rows], dtype="Int64")
    df["n_findings"] = df["n_findings"].astype("int64")
    for col in ("duration_s", "first_onset_s"):
        df[col] = df[col].astype("float64")
    # Start time first (a failed log, whose start is unknown, last), then the log and the sensor: a stable
    # order whatever the order the workers finished in.
    df = df.sort_values(["log_start_ns", "log", "sensor"], na_position="last", kind="stable")
    return df.reset_index(drop=True)


def _iso_utc(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns // 1_000_000_000, tz=UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def write_fleet(fleet: pd.DataFrame, out_dir: Path, outcomes: Sequence[LogOutcome]) -> tuple[Path, ...]:
    """``fleet.csv``, ``fleet.parquet`` and ``fleet.html`` in ``out_dir``, each written atomically."""
    csv, parquet, page = (out_dir / name for name in FLEET_FILES)
    _atomic_write(csv, lambda p: fleet.to_csv(p, index=False))
    _atomic_write(parquet, lambda p: fleet.to_parquet(p, index=False))
    from grf_audit.report.fleet import fleet_html  # matplotlib: only once the logs are done

    text = fleet_html(fleet, outcomes, out_dir)
    _atomic_write(page, lambda p: p.write_text(text, encoding="utf-8"))
    return csv, parquet, page


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Write through a temporary file beside ``path`` and rename it: readers never see half a file."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # not mkstemp: its files are private (0600)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
