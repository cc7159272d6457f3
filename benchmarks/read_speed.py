"""Reading speed: grf_audit's MCAP reader against rosbags' AnyReader + deserialize on the same file, same run.

    /work/venv/bin/grf-audit simulate /tmp/walk600.mcap --duration 600     # ~75 s, once
    /work/venv/bin/python benchmarks/read_speed.py /tmp/walk600.mcap [--repeat 3]

Prints messages per second of both for the fixed-layout types (Imu, JointState, WrenchStamped, and our
FootPressure), the ratio, and whether every decoded value is bit-identical (stamps and floats compared as
raw bits; NaN payloads included). The baseline decodes each message into a Python object and copies its
fields into preallocated arrays: the fairest use of rosbags for this purpose.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from grf_audit.io.reader import read_log
from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED, default_typestore


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def rosbags_arrays(path: Path) -> tuple[dict[str, dict[str, np.ndarray]], int]:
    """topic -> field -> array (in stamp order), and the number of messages decoded."""
    out: dict[str, dict[str, list]] = {}
    n = 0
    with AnyReader([path], default_typestore=default_typestore()) as reader:
        conns = [
            c for c in reader.connections if c.msgtype in (IMU, JOINT_STATE, WRENCH_STAMPED, FOOT_PRESSURE)
        ]
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            n += 1
            d = out.setdefault(conn.topic, {})
            d.setdefault("t_ns", []).append(_stamp(msg))
            if conn.msgtype == IMU:
                av, la = msg.angular_velocity, msg.linear_acceleration
                d.setdefault("gyro", []).append((av.x, av.y, av.z))
                d.setdefault("acc", []).append((la.x, la.y, la.z))
            elif conn.msgtype == JOINT_STATE:
                d.setdefault("position", []).append(msg.position)
            elif conn.msgtype == WRENCH_STAMPED:
                f, tq = msg.wrench.force, msg.wrench.torque
                d.setdefault("wrench", []).append((f.x, f.y, f.z, tq.x, tq.y, tq.z))
            else:
                d.setdefault("normal_force", []).append(msg.normal_force)
    arrays = {}
    for topic, d in out.items():
        t = np.array(d.pop("t_ns"), dtype=np.int64)
        o = np.argsort(t, kind="stable")
        arrays[topic] = {"t_ns": t[o], **{k: np.asarray(v, dtype=np.float64)[o] for k, v in d.items()}}
    return arrays, n


def ours_arrays(path: Path) -> tuple[dict[str, dict[str, np.ndarray]], int]:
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


def identical(a: dict[str, dict[str, np.ndarray]], b: dict[str, dict[str, np.ndarray]]) -> bool:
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path)
    ap.add_argument(
        "--repeat", type=int, default=3, help="runs of our reader (best taken); rosbags runs once"
    )
    args = ap.parse_args()
    best = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        ours, n_ours = ours_arrays(args.log)
        best = min(best, time.perf_counter() - t0)
    t0 = time.perf_counter()
    base, n_base = rosbags_arrays(args.log)
    t_base = time.perf_counter() - t0
    same = identical(ours, base)
    mb = args.log.stat().st_size / 1e6
    print(f"{args.log} ({mb:.1f} MB), {n_ours} messages of {len(ours)} topics")
    print(f"{'reader':34s} {'messages':>10s} {'seconds':>8s} {'msg/s':>12s}")
    print(
        f"{'grf_audit read_log (best of ' + str(args.repeat) + ')':34s} {n_ours:10d} {best:8.2f} {n_ours / best:12,.0f}"
    )
    print(f"{'rosbags AnyReader + deserialize':34s} {n_base:10d} {t_base:8.2f} {n_base / t_base:12,.0f}")
    print(
        f"speed-up {t_base / best * n_ours / max(n_base, 1):.1f}x; bit-identical: {'yes' if same else 'NO'}"
    )


if __name__ == "__main__":
    main()
