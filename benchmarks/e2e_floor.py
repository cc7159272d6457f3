"""Where the time of a 10-minute audit goes on this machine, and the floor its parts set.

    python benchmarks/e2e_floor.py [--duration 600] [--repeats 2]

Each run is a fresh Python process (imports included), and the kinds of run alternate, because the host's
load changes from minute to minute:

- ``full``: the audit as ``grf-audit audit`` runs it (read, estimate, detect, report, ``.rrd``);
- ``no_rrd``: the same audit with the recording's writer replaced by one that does nothing: what the audit
  costs without any recording at all (no Rerun, no scene, no plots);
- ``serial``: ``GRF_AUDIT_PARALLEL=0``, every stage in one process: its CPU time is the audit's work.

For each: the wall time, the CPU time of the process and of its helpers (user + system), and the wall time of
each stage in the audit's process (read, clock, windows, verdict, waiting for the writer). The ``serial`` run,
whose writer runs in the audit's process, also counts the rows the writer hands to Rerun (per entity, summed).

Then Rerun's own cost per row on this machine: one entity of 400,000 rows of 1 and of 5 lines sent with
``send_columns`` into an ``.rrd`` (the recording's own column builder, flushed: CPU time of every thread), so
that the recording's rows times that cost is the floor of any recording of this content.

The trial is the one ``benchmarks/e2e_speed.py`` simulates and caches (``--cache``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from e2e_speed import DEFAULT_CACHE, _cpu_name, trial  # noqa: E402

_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
import grf_audit.audit as P
import grf_audit.viz.rerun as V
t_import = time.perf_counter() - t0
log, out, mode, counts = sys.argv[1:5]
marks = {}

def timed(obj, name, key):
    f = getattr(obj, name)
    def g(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            marks[key] = marks.get(key, 0.0) + time.perf_counter() - t
    setattr(obj, name, g)

timed(P, "open_trial", "read")
timed(P, "trial_timeline", "clock")
timed(P, "judge", "verdict")
if mode == "no_rrd":
    class NoWriter:
        def __init__(self, *a, **k): pass
        def send(self, *a, **k): pass
        def wait(self): pass
        def close(self): pass
    P.recording_worker = lambda *a, **k: NoWriter()
else:
    real_worker = P.recording_worker
    def worker(*a, **k):
        w = real_worker(*a, **k)
        timed(w, "wait", "writer_wait")
        return w
    P.recording_worker = worker
    send = V._Recording.send_columns  # counted where the writer runs inline (the serial run)
    def counting(self, path, **kw):  # in the writer's process: appends "entity rows" per chunk
        n = len(kw["indexes"][0].as_arrow_array())
        with open(counts, "a") as fh:
            fh.write(f"{path} {n}\n")
        return send(self, path, **kw)
    V._Recording.send_columns = counting
t1 = time.perf_counter()
P.run_audit(log, out, show_progress=False)
audit = time.perf_counter() - t1
tm = os.times()
marks["windows"] = audit - sum(marks.get(k, 0.0) for k in ("read", "clock", "verdict", "writer_wait"))
print(json.dumps({"import_s": t_import, "audit_s": audit, "self_cpu_s": tm.user + tm.system,
                  "helpers_cpu_s": tm.children_user + tm.children_system, "stages": marks}))
"""

_RERUN_ROWS = r"""
import os, sys, time
import numpy as np
import rerun as rr
from grf_audit.viz import rerun as viz
rows, lines, entities, path = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
rec = rr.RecordingStream("grf_audit_floor")
rec.save(path)
t_ns = np.arange(rows, dtype=np.int64) * 1_000_000
values = np.random.default_rng(0).standard_normal((rows, lines)).astype(np.float32)
clock = viz._Clock(is_unix_time=False)
c0 = time.process_time()
for e in range(entities):
    for a in range(0, rows, viz._BLOCK_ROWS):
        b = min(rows, a + viz._BLOCK_ROWS)
        rec.send_columns(f"e{e}", indexes=[clock.column(t_ns[a:b])], columns=[viz._scalar_column(values[a:b])])
rec.flush()
print(time.process_time() - c0, os.path.getsize(path))
"""


def run_child(log: Path, mode: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="grf_floor_") as tmp:
        counts = Path(tmp) / "rows.txt"
        env = dict(os.environ, RERUN_TELEMETRY_ENABLED="no", GRF_AUDIT_PROGRESS="0")
        if mode == "serial":
            env["GRF_AUDIT_PARALLEL"] = "0"
        child_mode = "full" if mode == "serial" else mode
        t0 = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, str(log), str(Path(tmp) / "out"), child_mode, str(counts)],
            check=True,
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp,  # not the repository: ``python -c`` puts the working directory first on sys.path
        )
        wall = time.perf_counter() - t0
        res = json.loads(out.stdout.strip().splitlines()[-1])
        res["wall_s"] = wall
        if counts.exists():
            per_entity: dict[str, int] = {}
            for line in counts.read_text().splitlines():
                path, n = line.rsplit(" ", 1)
                per_entity[path] = per_entity.get(path, 0) + int(n)
            res["rows"] = per_entity
        return res


def rerun_cost(rows: int, lines: int, entities: int) -> tuple[float, int]:
    """CPU seconds (every thread) and file bytes of ``entities`` entities of ``rows`` rows of ``lines`` lines
    (the recording stream's start and flush included)."""
    with tempfile.TemporaryDirectory(prefix="grf_floor_rr_") as tmp:
        env = dict(os.environ, RERUN_TELEMETRY_ENABLED="no")
        out = subprocess.run(
            [
                sys.executable,
                "-c",
                _RERUN_ROWS,
                str(rows),
                str(lines),
                str(entities),
                str(Path(tmp) / "x.rrd"),
            ],
            check=True,
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp,
        )
        cpu, size = out.stdout.split()
        return float(cpu), int(size)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="trial length, s (default 600)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each kind, alternating (default 2)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="where simulated trials are kept")
    args = ap.parse_args()
    log = trial(args.cache, args.duration)
    modes = ("full", "no_rrd", "serial")
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for i in range(args.repeats):
        for m in modes:
            r = run_child(log, m)
            runs[m].append(r)
            print(
                f"run {i + 1} {m:7s}: {r['wall_s']:.2f} s wall, CPU {r['self_cpu_s']:.2f} s audit process "
                f"+ {r['helpers_cpu_s']:.2f} s helpers",
                flush=True,
            )
    print(f"\nmachine: {_cpu_name()}, {os.cpu_count()} cores; trial {args.duration:.0f} s at 1 kHz")
    print(
        "| run | wall (s), median | CPU, all processes (s) | read | clock | windows | verdict "
        "| waiting for the writer |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for m in modes:
        rs = runs[m]
        wall = statistics.median(r["wall_s"] for r in rs)
        cpu = statistics.median(r["self_cpu_s"] + r["helpers_cpu_s"] for r in rs)
        stage = [
            statistics.median(r["stages"].get(k, 0.0) for r in rs)
            for k in ("read", "clock", "windows", "verdict", "writer_wait")
        ]
        print(f"| {m} | {wall:.2f} | {cpu:.2f} | " + " | ".join(f"{s:.2f}" for s in stage) + " |")
    rows = runs["serial"][0].get("rows", {})
    plotted = [p for p in rows if p.startswith(("sensors/", "feet/"))]
    series = sum(rows[p] for p in plotted)
    scene = sum(rows.values()) - series
    print(
        f"\nrows handed to Rerun (serial run): {series:,} of time series ({len(plotted)} entities) and "
        f"{scene:,} of the 3-D scene and the rest"
    )
    # Per row: ten entities of n rows, less an empty recording (the stream's start and flush).
    n, entities = 600_000, 10
    base_cpu, base_size = rerun_cost(n, 1, 0)
    for lines in (1, 5):
        cpu, size = rerun_cost(n, lines, entities)
        per_row = (cpu - base_cpu) / (n * entities)
        print(
            f"Rerun, {entities} entities of {n:,} rows x {lines} line(s): {cpu - base_cpu:.2f} s CPU beyond an "
            f"empty recording ({1e9 * per_row:.0f} ns a row), {(size - base_size) / (n * entities):.1f} B a row"
        )
        if lines == 5:
            print(
                f"  -> the recording's time series alone: about {series * per_row:.1f} s of CPU in Rerun at this "
                "rate, whatever the code around it"
            )


if __name__ == "__main__":
    main()
