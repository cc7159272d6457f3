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

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from grf_audit.io.mcap_writer import (
    ChannelData,
    WriteStats,
    header_msg,
    message_layout,
    stamp_values,
    write_mcap,
)
from grf_audit.io.typestore import WRENCH_STAMPED, default_typestore

BOOL = "std_msgs/msg/Bool"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
WRENCH_COLUMNS = ("fx", "fy", "fz", "mx", "my", "mz")
WRENCH_FIELDS = tuple(f"wrench.{v}.{a}" for v in ("force", "torque") for a in "xyz")
FAULTY_CONFIDENCE = 0.7  # README: a finding of this confidence or more makes its sensor faulty
OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/msg/DiagnosticStatus levels
BLOCK_ROWS = 50_000  # frames serialised at a time (~6 MB of messages)


def write_estimates_mcap(
    parquet_path: str | Path, out_path: str | Path, report: dict[str, Any]
) -> WriteStats:
    """Write ``out_path`` from the audit's ``estimates.parquet`` and its report (sole frames, findings), a block
    of BLOCK_ROWS frames at a time, so that memory does not grow with the trial's length."""
    feet = report["robot"]["config"]["feet"]
    columns = ["t_ns"] + [f"{foot}.{c}" for foot in feet for c in ("contact", *WRENCH_COLUMNS)]
    t_all = pq.read_table(parquet_path, columns=["t_ns"]).column(0).to_numpy().astype(np.int64)
    stamps, payloads = _diagnostics(report, int(t_all[0]) if t_all.size else int(report["log"]["start_ns"]))
    # Block k holds frames [k B, (k + 1) B) and the findings' messages up to the next block's first frame.
    bounds = np.r_[t_all[BLOCK_ROWS::BLOCK_ROWS], np.iinfo(np.int64).max]
    taken = np.asarray(np.searchsorted(stamps, bounds))

    def blocks() -> Iterator[list[ChannelData]]:
        batches = pq.ParquetFile(parquet_path).iter_batches(batch_size=BLOCK_ROWS, columns=columns)
        for k, batch in enumerate(batches):
            yield _block(feet, batch, stamps, payloads, int(taken[k - 1]) if k else 0, int(taken[k]))
        if not t_all.size:  # no frame: the findings' messages alone
            yield _block(feet, None, stamps, payloads, 0, len(payloads))

    it = blocks()
    return write_mcap(out_path, next(it), more=it)


def _block(
    feet: dict[str, Any], batch: Any, stamps: np.ndarray, payloads: list[bytes], a: int, b: int
) -> list[ChannelData]:
    def column(name: str) -> np.ndarray:
        return np.zeros(0) if batch is None else batch.column(name).to_numpy(zero_copy_only=False)

    t_ns = column("t_ns").astype(np.int64)
    channels = []
    for foot, spec in feet.items():
        wrench = np.stack([column(f"{foot}.{c}").astype(np.float64) for c in WRENCH_COLUMNS], axis=1)
        channels.append(_wrench_channel(foot, spec["sole_frame"], t_ns, wrench))
        channels.append(_contact_channel(foot, t_ns, column(f"{foot}.contact")))
    channels.append(
        ChannelData("/diagnostics", DIAGNOSTIC_ARRAY, stamps[a:b], None, {}, tuple(payloads[a:b]))
    )
    return channels


def _wrench_channel(foot: str, sole_frame: str, t_ns: np.ndarray, wrench: np.ndarray) -> ChannelData:
    T = default_typestore().types
    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    msg = T[WRENCH_STAMPED](
        header=header_msg(int(t_ns[0]) if t_ns.size else 0, sole_frame),
        wrench=T["geometry_msgs/msg/Wrench"](force=zero, torque=zero),
    )
    values = stamp_values(t_ns)
    for j, field in enumerate(WRENCH_FIELDS):
        values[field] = wrench[:, j]
    return ChannelData(
        f"/grf_audit/{foot}/wrench", WRENCH_STAMPED, t_ns, message_layout(WRENCH_STAMPED, msg), values
    )


def _contact_channel(foot: str, t_ns: np.ndarray, contact: np.ndarray) -> ChannelData:
    msg = default_typestore().types[BOOL](data=False)
    values = {"data": contact.astype(bool)}
    return ChannelData(f"/grf_audit/{foot}/contact", BOOL, t_ns, message_layout(BOOL, msg), values)


def _diagnostics(report: dict[str, Any], first_ns: int) -> tuple[np.ndarray, list[bytes]]:
    """One DiagnosticArray at the first frame and at each finding's start and end (statuses as they stand):
    the stamps (sorted) and the serialised messages."""
    start_ns = int(report["log"]["start_ns"])
    end_s = float(report["log"]["duration_s"])
    sensors = report["sensors"]
    events = {0.0}
    for s in sensors:
        for f in s["findings"]:
            events.add(float(f["start_s"]))
            if f["end_s"] is not None:
                events.add(float(f["end_s"]))
    store = default_typestore()
    T = store.types
    payloads, stamps = [], []
    for t_s in sorted(t for t in events if t <= end_s):
        stamp_ns = max(first_ns, start_ns + round(t_s * 1e9))
        statuses = [_status(T, s, t_s) for s in sensors]
        msg = T[DIAGNOSTIC_ARRAY](header=header_msg(stamp_ns, ""), status=statuses)
        payloads.append(bytes(store.serialize_cdr(msg, DIAGNOSTIC_ARRAY)))
        stamps.append(stamp_ns)
    return np.array(stamps, dtype=np.int64), payloads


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
