"""``estimates.mcap``: the audit's estimates as ROS 2 messages, to overlay on the robot's own log in Foxglove
or PlotJuggler (open both files; the times are the log's clock).

Topics, per foot ``left`` / ``right``:
- ``/grf_audit/<foot>/wrench`` (``geometry_msgs/msg/WrenchStamped``): the estimated ground-on-foot wrench,
  frame_id the foot's sole frame, about its origin (N, N·m), every frame of ``estimates.parquet``;
- ``/grf_audit/<foot>/contact`` (``std_msgs/msg/Bool``): the estimated contact state, every frame;
and ``/diagnostics`` (``diagnostic_msgs/msg/DiagnosticArray``, what ROS tools' diagnostics panels read): one
status per audited sensor at the log's start and at each finding's start and end: level OK, WARN (suspect:
findings below the faulty confidence) or ERROR (faulty), the active findings' texts as the message, one
key-value per active finding.

The per-frame topics are serialised as arrays (``grf_audit.io.mcap_writer``): no Python per message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from grf_audit.io.mcap_writer import ChannelData, WriteStats, _header, _stamp, _template, write_mcap
from grf_audit.io.typestore import WRENCH_STAMPED, default_typestore

BOOL = "std_msgs/msg/Bool"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")
WRENCH_FIELDS = tuple(f"wrench.{v}.{a}" for v in ("force", "torque") for a in "xyz")
FAULTY_CONFIDENCE = 0.7  # README: a finding of this confidence or more makes its sensor faulty
OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/msg/DiagnosticStatus levels


def write_estimates_mcap(
    parquet_path: str | Path, out_path: str | Path, report: dict[str, Any]
) -> WriteStats:
    """Write ``out_path`` from the audit's ``estimates.parquet`` and its report (sole frames, findings)."""
    feet = report["robot"]["config"]["feet"]
    columns = ["t_ns"] + [f"{foot}.{c}" for foot in feet for c in ("contact", *WRENCH_COLUMNS)]
    table = pq.read_table(parquet_path, columns=columns)
    t_ns = table.column("t_ns").to_numpy().astype(np.int64)
    channels = []
    for foot, spec in feet.items():
        channels.append(_wrench_channel(foot, spec["sole_frame"], t_ns, table))
        channels.append(_contact_channel(foot, t_ns, table.column(f"{foot}.contact").to_numpy()))
    start_ns = int(report["log"]["start_ns"])
    channels.append(_diagnostics_channel(report, t_ns[0] if t_ns.size else start_ns))
    return write_mcap(out_path, channels)


def _wrench_channel(foot: str, sole_frame: str, t_ns: np.ndarray, table: Any) -> ChannelData:
    T = default_typestore().types
    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = T[WRENCH_STAMPED](
        header=_header(int(t_ns[0]) if t_ns.size else 0, sole_frame),
        wrench=T["geometry_msgs/msg/Wrench"](force=zero, torque=zero),
    )
    values = _stamp(t_ns)
    for c, field in zip(WRENCH_COLUMNS, WRENCH_FIELDS, strict=True):
        values[field] = table.column(f"{foot}.{c}").to_numpy().astype(np.float64)
    return ChannelData(
        f"/grf_audit/{foot}/wrench", WRENCH_STAMPED, t_ns, _template(WRENCH_STAMPED, msg), values
    )


def _contact_channel(foot: str, t_ns: np.ndarray, contact: np.ndarray) -> ChannelData:
    msg = default_typestore().types[BOOL](data=False)
    values = {"data": contact.astype(bool)}
    return ChannelData(f"/grf_audit/{foot}/contact", BOOL, t_ns, _template(BOOL, msg), values)


def _diagnostics_channel(report: dict[str, Any], first_ns: int) -> ChannelData:
    """One DiagnosticArray at the first frame and at each finding's start and end (statuses as they stand)."""
    start_ns = int(report["log"]["start_ns"])
    end_s = float(report["log"]["duration_s"])
    sensors = report["sensors"]
    events = {0.0}
    for s in sensors:
        for f in s["findings"]:
            events.add(float(f["start_s"]))
            if f["end_s"] is not None:
                events.add(float(f["end_s"]))
    times = sorted(t for t in events if t <= end_s)
    store = default_typestore()
    T = store.types
    payloads, stamps = [], []
    for t_s in times:
        stamp_ns = max(first_ns, start_ns + round(t_s * 1e9))
        statuses = [_status(T, s, t_s) for s in sensors]
        msg = T[DIAGNOSTIC_ARRAY](header=_header(stamp_ns, ""), status=statuses)
        payloads.append(bytes(store.serialize_cdr(msg, DIAGNOSTIC_ARRAY)))
        stamps.append(stamp_ns)
    return ChannelData(
        "/diagnostics", DIAGNOSTIC_ARRAY, np.array(stamps, dtype=np.int64), None, {}, tuple(payloads)
    )


def _status(T: Any, sensor: dict[str, Any], t_s: float) -> Any:
    """A sensor's DiagnosticStatus at ``t_s``: the findings that have begun and not ended by then."""
    active = [
        f for f in sensor["findings"] if f["start_s"] <= t_s and (f["end_s"] is None or t_s < f["end_s"])
    ]
    if not active:
        level, text = OK, "ok"
    else:
        level = ERROR if any(f["confidence"] >= FAULTY_CONFIDENCE for f in active) else WARN
        text = "; ".join(f["text"] for f in active)
    kv = T["diagnostic_msgs/msg/KeyValue"]
    values = [
        kv(
            key=f"{f['channel']} {f['type']}",
            value=f"{f['magnitude']:.6g} {f['unit']} (confidence {f['confidence']:.2f})",
        )
        for f in active
    ]
    return T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level,
        name=f"grf_audit: {sensor['sensor']}",
        message=text,
        hardware_id=sensor["topic"],
        values=values,
    )
