"""Reading speed and memory: grf_audit's reader against rosbags' AnyReader + deserialize, same file (an
MCAP, a ROS 1 bag or a rosbag2 recording).

    grf-audit simulate /tmp/walk600.mcap --duration 600     # ~75 s, once
    python benchmarks/read_speed.py /tmp/walk600.mcap [--repeat 3] [--no-rosbags]
    rosbags-convert --src /tmp/walk600.mcap --dst /tmp/walk600.bag --dst-typestore ros1_noetic  # ROS 1
    python benchmarks/read_speed.py /tmp/walk600.bag

Prints messages per second of both for the fixed-layout types (Imu, JointState, WrenchStamped, and our
FootPressure), the ratio, and whether every decoded value is bit-identical (stamps and floats compared as
raw bits; NaN payloads included). The baseline decodes each message into a Python object and copies its
fields into preallocated arrays: the fairest use of rosbags for this purpose.

Memory: each reader runs in a fresh Python process, and its peak resident set size is the kernel's
``ru_maxrss`` of that process (``os.wait4``). A third process only imports the same modules: its peak is
the interpreter and libraries, so "above imports" is what reading costs. Decoding into arrays should cost
about the arrays themselves (their size is printed) and not grow with the number of decoded objects. The
children write their arrays as ``.npy`` files (``ndarray.tofile``: no copy) for the bit-for-bit comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

Arrays = dict[str, dict[str, np.ndarray]]
READERS = ("imports", "grf_audit", "rosbags")


def _stamp(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def rosbags_arrays(path: Path) -> tuple[Arrays, int]:
    """topic -> field -> array (in stamp order), and the number of messages decoded."""
    from rosbags.highlevel import AnyReader

    from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED, default_typestore

    width = {IMU: {"gyro": 3, "acc": 3}, WRENCH_STAMPED: {"wrench": 6}}
    out: dict[str, dict[str, np.ndarray]] = {}
    row: dict[str, int] = {}
    n = 0
    with AnyReader([path], default_typestore=default_typestore()) as reader:
        conns = [
            c for c in reader.connections if c.msgtype in (IMU, JOINT_STATE, WRENCH_STAMPED, FOOT_PRESSURE)
        ]
        counts: dict[str, int] = {}
        for c in conns:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        for conn, _t, raw in reader.messages(connections=conns):
            msg: Any = reader.deserialize(raw, conn.msgtype)  # a generated message class
            n += 1
            d = out.get(conn.topic)
            if d is None:  # arrays of the topic's message count, allocated once its row width is known
                m = counts[conn.topic]
                if conn.msgtype == JOINT_STATE:
                    cols = {"position": len(msg.position)}
                elif conn.msgtype == FOOT_PRESSURE:
                    cols = {"normal_force": len(msg.normal_force)}
                else:
                    cols = width[conn.msgtype]
                d = out[conn.topic] = {"t_ns": np.empty(m, np.int64)}
                d.update({k: np.empty((m, w)) for k, w in cols.items()})
                row[conn.topic] = 0
            i = row[conn.topic]
            row[conn.topic] = i + 1
            d["t_ns"][i] = _stamp(msg)
            if conn.msgtype == IMU:
                av, la = msg.angular_velocity, msg.linear_acceleration
                d["gyro"][i] = (av.x, av.y, av.z)
                d["acc"][i] = (la.x, la.y, la.z)
            elif conn.msgtype == JOINT_STATE:
                d["position"][i] = msg.position
            elif conn.msgtype == WRENCH_STAMPED:
                f, tq = msg.wrench.force, msg.wrench.torque
                d["wrench"][i] = (f.x, f.y, f.z, tq.x, tq.y, tq.z)
            else:
                d["normal_force"][i] = msg.normal_force
    arrays = {}
    for topic, d in out.items():
        o = np.argsort(d["t_ns"][: row[topic]], kind="stable")
        arrays[topic] = {k: v[: row[topic]][o] for k, v in d.items()}
    return arrays, n


def ours_arrays(path: Path) -> tuple[Arrays, int]:
    from grf_audit.io.reader import read_log

    log = read_log(path)
    out: dict[str, dict[str, np.ndarray]] = {}
    if log.imu is not None:
        i = log.imu
        out[i.topic] = {"t_ns": i.t_ns, "gyro": i.angular_velocity_imu, "acc": i.specific_force_imu}
    if log.joints is not None:
        out[log.joints.topic] = {"t_ns": log.joints.t_ns, "position": log.joints.position}
    for w in log.wrenches.values():
        out[w.topic] = {"t_ns": w.t_ns, "wrench": np.hstack([w.force_sensor, w.torque_sensor])}
    for p in log.pressures.values():
        out[p.topic] = {"t_ns": p.t_ns, "normal_force": p.normal_force}
    return out, sum(int(d["t_ns"].shape[0]) for d in out.values())


def identical(a: Arrays, b: Arrays) -> bool:
    if a.keys() != b.keys():
        return False
    for topic in a:
        if a[topic].keys() != b[topic].keys():
            return False
        for k in a[topic]:
            x, y = np.ascontiguousarray(a[topic][k]), np.ascontiguousarray(b[topic][k])
            if x.shape != y.shape or x.dtype != y.dtype or x.tobytes() != y.tobytes():
                return False
    return True


def _child(reader: str, log: Path, out: Path, repeat: int) -> None:
    """Run one reader (``repeat`` times, best time kept) in this fresh process; write arrays and timings."""
    # Every child imports what both readers need, so that the "imports" child is the common floor.
    import rosbags.highlevel  # noqa: F401

    import grf_audit.io.reader  # noqa: F401

    arrays: Arrays = {}
    n = 0
    best = float("inf")
    if reader != "imports":
        read = ours_arrays if reader == "grf_audit" else rosbags_arrays
        for _ in range(repeat):
            arrays = {}  # the previous run's arrays are freed before the next one allocates its own
            t0 = time.perf_counter()
            arrays, n = read(log)
            best = min(best, time.perf_counter() - t0)
    names = []
    for k, (topic, fields) in enumerate(sorted(arrays.items())):
        for field in sorted(fields):
            np.save(out / f"{k}_{field}.npy", fields[field])
            names.append((topic, field, f"{k}_{field}.npy"))
    nbytes = sum(a.nbytes for fields in arrays.values() for a in fields.values())
    doc = {"messages": n, "seconds": best if n else 0.0, "arrays_bytes": nbytes, "files": names}
    (out / "result.json").write_text(json.dumps(doc))


def run_child(reader: str, log: Path, repeat: int, work: Path) -> tuple[dict, Arrays, float]:
    """Result, arrays and peak RSS (MB) of one reader in a fresh process."""
    out = work / reader
    out.mkdir()
    cmd = [sys.executable, __file__, str(log), "--child", reader, "--out", str(out), "--repeat", str(repeat)]
    proc = subprocess.Popen(cmd)
    # wait4 reaps the child with its resource usage: ru_maxrss is that process's peak RSS, in KiB on Linux.
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{reader} reader failed (exit {proc.returncode})")
    doc = json.loads((out / "result.json").read_text())
    arrays: Arrays = {}
    for topic, field, name in doc["files"]:
        arrays.setdefault(topic, {})[field] = np.load(out / name)
    return doc, arrays, usage.ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path)
    ap.add_argument(
        "--repeat", type=int, default=3, help="runs of our reader (best taken); rosbags runs once"
    )
    ap.add_argument(
        "--no-rosbags", action="store_true", help="skip the baseline (a minute on a 10-minute trial)"
    )
    ap.add_argument("--child", choices=READERS, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.log, args.out, args.repeat if args.child == "grf_audit" else 1)
        return
    readers = READERS[:2] if args.no_rosbags else READERS
    with tempfile.TemporaryDirectory(prefix="read_speed-") as tmp:
        results = {r: run_child(r, args.log, args.repeat, Path(tmp)) for r in readers}
    (_, _, floor), (ours, ours_a, ours_rss) = results["imports"], results["grf_audit"]
    if args.no_rosbags:
        n = ours["messages"]
        print(
            f"{args.log}: grf_audit read_log (best of {args.repeat}) {ours['seconds']:.2f} s, "
            f"{n / ours['seconds']:,.0f} msg/s, peak RSS {ours_rss:.0f} MiB ({ours_rss - floor:.0f} above "
            f"imports; decoded arrays {ours['arrays_bytes'] / 2**20:.1f} MiB)"
        )
        return
    base, base_a, base_rss = results["rosbags"]
    same = identical(ours_a, base_a)
    mb = args.log.stat().st_size / 1e6
    n_ours, n_base, best, t_base = ours["messages"], base["messages"], ours["seconds"], base["seconds"]
    print(f"{args.log} ({mb:.1f} MB), {n_ours} messages of {len(ours_a)} topics")
    arrays_mib = ours["arrays_bytes"] / 2**20
    print(
        f"decoded arrays: {arrays_mib:.1f} MiB ({ours['arrays_bytes'] / max(n_ours, 1):.0f} B/message); "
        f"a process with the imports only peaks at {floor:.0f} MiB"
    )
    print(
        f"{'reader':34s} {'messages':>10s} {'seconds':>8s} {'msg/s':>12s} {'peak RSS MiB':>13s}"
        f" {'above imports':>14s} {'B/message':>10s}"
    )
    for name, n, t, rss in (
        (f"grf_audit read_log (best of {args.repeat})", n_ours, best, ours_rss),
        ("rosbags AnyReader + deserialize", n_base, t_base, base_rss),
    ):
        above = rss - floor
        print(
            f"{name:34s} {n:10d} {t:8.2f} {n / t:12,.0f} {rss:13.0f} {above:14.0f}"
            f" {above * 2**20 / max(n, 1):10.0f}"
        )
    print(
        f"speed-up {t_base / best * n_ours / max(n_base, 1):.1f}x; "
        f"peak above imports {(ours_rss - floor) / max(arrays_mib, 1e-9):.1f}x the arrays (rosbags "
        f"{(base_rss - floor) / max(arrays_mib, 1e-9):.1f}x); bit-identical: {'yes' if same else 'NO'}"
    )


if __name__ == "__main__":
    main()
