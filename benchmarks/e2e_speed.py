"""End-to-end speed and memory of an audit, next to the straightforward pipeline a user would write.

    python benchmarks/e2e_speed.py [--duration 600] [--long] [--naive-frames 1000] [--profile FILE]

The trial: a simulated 1 kHz walking trial of ``--duration`` seconds, simulated once with
``grf-audit simulate`` and cached in ``--cache`` (a 10-minute trial takes about 80 s to simulate, 30 minutes
about 4 min). ``--long`` adds a 30-minute trial (peak memory against trial length).

Ours: ``grf_audit.audit.run_audit`` (read, estimate, compare, detect, report, ``.rrd``) in a fresh Python
process; we report the process's wall time (interpreter start and imports included), the audit's own time,
and the process's peak RSS (``os.wait4``: that child's own figure, not the largest child's so far).

The straightforward pipeline: rosbags ``AnyReader`` + ``deserialize`` of every message into Python lists,
then per frame (the IMU's 1 kHz): Pinocchio forward kinematics of the floating-base model (base orientation
from the IMU), the paper's right-hand side d = [m R a_imu; 0] (eq. (1)-(4) as printed), and one solve of a
parametrised CVXPY QP (13) (both feet, W = w I, friction pyramid (10) and CoP box (9)) with Clarabel. No
comparison, detection or recording, so its figure is a lower bound. It is timed on part of the trial and
extrapolated linearly: reading on the messages of the first ``--naive-read-s`` seconds (scaled by the total
message count), the per-frame loop on the first ``--naive-frames`` frames (scaled by the IMU frame count).

``--profile FILE`` profiles our audit of the first trial once with pyinstrument (in the child process) and
writes the flat self-time listing to FILE; its top 10 entries are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = Path(tempfile.gettempdir()) / "grf_audit_bench"

# Run in the child: audit one log, print timings as JSON on the last line.
_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
from grf_audit.audit import run_audit
t_import = time.perf_counter() - t0
log, out, profile = sys.argv[1], sys.argv[2], sys.argv[3]
if profile:
    from pyinstrument import Profiler
    from pyinstrument.renderers import ConsoleRenderer
    prof = Profiler(interval=0.002)
    prof.start()
t1 = time.perf_counter()
res = run_audit(log, out)
t_audit = time.perf_counter() - t1
if profile:
    prof.stop()
    text = prof.output(ConsoleRenderer(unicode=False, color=False, flat=True, time="seconds"))
    open(profile, "w").write(text)
print(json.dumps({"import_s": t_import, "audit_s": t_audit, "frames": res.report["estimator"]["frames"],
                  "faulty": res.report["verdict"]["faulty"]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="trial length, s (default 600)")
    ap.add_argument("--long", action="store_true", help="also audit a 30-minute trial (peak RSS)")
    ap.add_argument("--cache", type=Path, default=DEFAULT_CACHE, help="where simulated trials are kept")
    ap.add_argument("--naive-frames", type=int, default=1000, help="frames the per-frame loop is timed on")
    ap.add_argument("--naive-read-s", type=float, default=30.0, help="seconds of log the reading is timed on")
    ap.add_argument("--skip-naive", action="store_true")
    ap.add_argument("--profile", type=Path, default=None, help="write a pyinstrument profile of our audit")
    args = ap.parse_args()

    durations = [args.duration] + ([1800.0] if args.long and args.duration != 1800.0 else [])
    rows = []
    for i, dur in enumerate(durations):
        log = trial(args.cache, dur)
        ours = audit_in_child(log, None)
        rows.append((dur, log, ours))
        print(
            f"ours, {dur:.0f} s trial: {ours['wall_s']:.2f} s wall ({ours['audit_s']:.2f} s audit, "
            f"{ours['import_s']:.2f} s imports), peak RSS {ours['rss_mib']:.0f} MiB, all processes "
            f"together {ours['tree_pss_mib']:.0f} MiB (PSS)",
            flush=True,
        )
        if i == 0 and args.profile is not None:
            audit_in_child(log, args.profile)
            print(f"\nprofile (pyinstrument, self time) in {args.profile}; top 10:")
            for line in top_entries(args.profile.read_text(), 10):
                print("  " + line)
            print()

    naive = None if args.skip_naive else naive_pipeline(rows[0][1], args.naive_frames, args.naive_read_s)

    cpu = _cpu_name()
    print(f"\nmachine: {cpu}, {os.cpu_count()} cores; Python {sys.version.split()[0]}")
    print(
        "| pipeline | trial | wall time (s) | CPU time (s) | x real time (wall) | peak RSS (MiB) "
        "| all processes, peak PSS (MiB) |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for dur, _, ours in rows:
        print(
            f"| grf_audit (process, imports included) | {dur:.0f} s | {ours['wall_s']:.2f} | "
            f"{ours['cpu_s']:.2f} | "
            f"{dur / ours['wall_s']:.0f} | {ours['rss_mib']:.0f} | {ours['tree_pss_mib']:.0f} |"
        )
        print(
            f"| grf_audit (run_audit only) | {dur:.0f} s | {ours['audit_s']:.2f} | | "
            f"{dur / ours['audit_s']:.0f} | | |"
        )
    if naive is not None:
        dur, _, ours = rows[0]
        print(
            f"| straightforward (extrapolated) | {dur:.0f} s | {naive['total_s']:.1f} | "
            f"{naive['total_cpu_s']:.1f} | "
            f"{dur / naive['total_s']:.2f} | | |"
        )
        print(
            f"\nstraightforward, measured parts: reading {naive['read_msgs']:,} of {naive['total_msgs']:,} messages "
            f"in {naive['read_s']:.2f} s ({naive['read_msgs'] / naive['read_s']:,.0f} msg/s); per-frame loop "
            f"{naive['loop_frames']} of {naive['n_frames']:,} frames in {naive['loop_s']:.2f} s "
            f"({1e3 * naive['loop_s'] / naive['loop_frames']:.2f} ms/frame, of which QP "
            f"{1e3 * naive['qp_s'] / naive['loop_frames']:.2f} ms)"
        )
        print(
            f"ratio straightforward / grf_audit: {naive['total_s'] / ours['wall_s']:.0f}x (process wall time), "
            f"{naive['total_s'] / ours['audit_s']:.0f}x (run_audit only), "
            f"{naive['total_cpu_s'] / ours['cpu_s']:.0f}x (CPU time)"
        )
    if len(rows) > 1:
        print(
            f"peak RSS 30 min / 10 min: {rows[1][2]['rss_mib'] / rows[0][2]['rss_mib']:.2f}; all processes "
            f"(PSS): {rows[1][2]['tree_pss_mib'] / rows[0][2]['tree_pss_mib']:.2f}"
        )


def trial(cache: Path, duration_s: float) -> Path:
    """The cached simulated trial of that length, simulated first if absent."""
    cache.mkdir(parents=True, exist_ok=True)
    log = cache / f"trial_{duration_s:.0f}s.mcap"
    if not log.is_file():
        print(f"simulating a {duration_s:.0f} s trial into {log} (once) ...", flush=True)
        t0 = time.perf_counter()
        tmp = log.with_name("tmp_" + log.name)
        subprocess.run(
            [sys.executable, "-m", "grf_audit_cli", "simulate", str(tmp), "--duration", str(duration_s)],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        for side in (".truth.parquet", ".faults.json"):
            src = tmp.with_name(tmp.name.split(".")[0] + side)
            if src.exists():
                src.replace(log.with_name(log.name.split(".")[0] + side))
        tmp.replace(log)  # last: a trial is in the cache only once complete
        print(f"  simulated in {time.perf_counter() - t0:.0f} s", flush=True)
    return log


def _tree_pss_mib(pid: int) -> float:
    """Proportional set size (MiB) of a process and its descendants: each shared page counted once across
    them, so that an audit's helper processes (forked, sharing pages with it) add what they really use."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/smaps_rollup") as fh:
                total += next(int(ln.split()[1]) for ln in fh if ln.startswith("Pss:")) / 1024
            with open(f"/proc/{p}/task/{p}/children") as fh:
                todo += [int(c) for c in fh.read().split()]
        except (OSError, StopIteration, ValueError):
            continue  # a helper that just ended
    return total


def _sample_tree_pss(pid: int, peak: list[float], stop: threading.Event) -> None:
    while not stop.wait(0.1):
        peak[0] = max(peak[0], _tree_pss_mib(pid))


def audit_in_child(log: Path, profile: Path | None) -> dict:
    """Audit ``log`` in a fresh process; its wall time, its own timings, its peak RSS (the largest of its
    process and its helpers, as the kernel counts it) and the peak memory of all of them together (the sum
    of their proportional set sizes, sampled every 0.1 s)."""
    with tempfile.TemporaryDirectory(prefix="grf_e2e_") as out:
        env = dict(os.environ, RERUN_TELEMETRY_ENABLED="no", GRF_AUDIT_PROGRESS="0")
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(log), out, "" if profile is None else str(profile)],
            stdout=subprocess.PIPE,
            env=env,
        )
        assert proc.stdout is not None
        peak, stop = [0.0], threading.Event()
        sampler = threading.Thread(target=_sample_tree_pss, args=(proc.pid, peak, stop), daemon=True)
        sampler.start()
        stdout = proc.stdout.read()
        stop.set()
        sampler.join()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise SystemExit(f"the audit of {log} failed (exit {proc.returncode})")
    res = json.loads(stdout.decode().strip().splitlines()[-1])
    res["wall_s"] = wall
    res["rss_mib"] = usage.ru_maxrss / 1024  # kilobytes on Linux
    res["tree_pss_mib"] = peak[0]
    res["cpu_s"] = usage.ru_utime + usage.ru_stime  # the figure to trust on a busy machine
    return res


def top_entries(profile_text: str, n: int) -> list[str]:
    """The first ``n`` function lines of pyinstrument's flat listing (sorted by self time)."""
    lines = [ln.rstrip() for ln in profile_text.splitlines()]
    entries = [ln for ln in lines if ln.strip() and ln.strip()[0].isdigit() and " " in ln.strip()]
    return entries[:n]


def naive_pipeline(log: Path, n_loop: int, read_s: float) -> dict:
    """Time the straightforward pipeline on part of ``log`` and extrapolate (module docstring)."""
    import cvxpy as cp
    import pinocchio as pin
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from grf_audit.estimate.wrench_qp import sole_constraint_matrix
    from grf_audit.robot.config import METADATA_NAME, config_from_metadata

    with open(log, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata() if m.name == METADATA_NAME}
    cfg = config_from_metadata(meta, str(log))
    assert cfg is not None, "the benchmark's trials carry their robot configuration"

    # 1. Read: every message of the audit's topics, deserialised, into lists, then arrays.
    t0, c0 = time.perf_counter(), time.process_time()
    with AnyReader([log]) as reader:
        total_msgs = sum(c.msgcount for c in reader.connections)
        n_frames = sum(c.msgcount for c in reader.connections if c.topic == cfg.imu.topic)
        stop = reader.start_time + int(read_s * 1e9)
        data: dict[str, list] = {}
        stamps: dict[str, list] = {}
        n_read = 0
        for conn, t_ns, raw in reader.messages(connections=reader.connections, stop=stop):
            msg = reader.deserialize(raw, conn.msgtype)
            n_read += 1
            stamps.setdefault(conn.topic, []).append(t_ns)
            if conn.msgtype == "sensor_msgs/msg/Imu":
                o, a = msg.orientation, msg.linear_acceleration
                row = [o.x, o.y, o.z, o.w, a.x, a.y, a.z, msg.angular_velocity.x]
            elif conn.msgtype == "sensor_msgs/msg/JointState":
                row = [list(msg.name), np.array(msg.position)]
            elif conn.msgtype == "geometry_msgs/msg/WrenchStamped":
                w = msg.wrench
                row = [w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z]
            else:
                row = list(getattr(msg, "normal_force", []))
            data.setdefault(conn.topic, []).append(row)
    imu = np.array(data[cfg.imu.topic], dtype=float)
    joints = data[cfg.joint_topic]
    t_read, c_read = time.perf_counter() - t0, time.process_time() - c0

    # 2. Per frame: kinematics, d, one parametrised CVXPY QP (13).
    model = pin.buildModelFromXML(cfg.urdf_xml, pin.JointModelFreeFlyer())
    pdata = model.createData()
    mass = float(sum(i.mass for i in model.inertias))
    sole_ids = [model.getFrameId(cfg.feet[f].sole_frame) for f in cfg.feet]
    names = joints[0][0]
    q_index = [model.joints[model.getJointId(cfg.joint_map.get(n, n))].idx_q for n in names]
    x = cp.Variable(12)
    c_par = cp.Parameter((6, 12))
    d_par = cp.Parameter(6)
    g = np.zeros((18, 12))
    for k, f in enumerate(cfg.feet):
        g[9 * k : 9 * k + 9, 6 * k : 6 * k + 6] = sole_constraint_matrix(
            cfg.friction_coefficient, cfg.feet[f].sole_polygon_bounds
        )
    prob = cp.Problem(cp.Minimize(cp.sum_squares(c_par @ x - d_par) + 0.01 * cp.sum_squares(x)), [g @ x <= 0])
    n_loop = min(n_loop, len(joints), imu.shape[0])
    q = pin.neutral(model)
    t_qp = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(n_loop):
        q[3:7] = imu[k, :4]  # base orientation from the IMU quaternion (x, y, z, w as Pinocchio's)
        for i, v in zip(q_index, joints[k][1], strict=True):
            q[i] = v
        pin.forwardKinematics(model, pdata, q)
        pin.updateFramePlacements(model, pdata)
        com = pin.centerOfMass(model, pdata, q)
        rot = pin.Quaternion(imu[k, 3], imu[k, 0], imu[k, 1], imu[k, 2]).toRotationMatrix()
        d = np.concatenate([mass * rot @ imu[k, 4:7], np.zeros(3)])
        c = np.zeros((6, 12))
        for j, fid in enumerate(sole_ids):
            placement = pdata.oMf[fid]
            r, p = placement.rotation, placement.translation - com
            skew = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
            c[:3, 6 * j : 6 * j + 3] = r
            c[3:, 6 * j + 3 : 6 * j + 6] = r
            c[3:, 6 * j : 6 * j + 3] = skew @ r
        c_par.value, d_par.value = c, d
        t1 = time.perf_counter()
        prob.solve(solver=cp.CLARABEL)
        t_qp += time.perf_counter() - t1
    t_loop, c_loop = time.perf_counter() - t0, time.process_time() - c0
    scale_read, scale_loop = total_msgs / max(n_read, 1), n_frames / max(n_loop, 1)
    total = t_read * scale_read + t_loop * scale_loop
    return {
        "read_s": t_read,
        "read_msgs": n_read,
        "total_msgs": total_msgs,
        "loop_s": t_loop,
        "qp_s": t_qp,
        "loop_frames": n_loop,
        "n_frames": n_frames,
        "total_s": total,
        "total_cpu_s": c_read * scale_read + c_loop * scale_loop,
    }


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


if __name__ == "__main__":
    main()
