"""``grf-audit inspect``: what a recording holds and which of its signals an audit would use.

Reads only indexes and timestamps (no message is decoded), so it is quick on any file the readers accept.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import ConfigError
from ..robots.config import METADATA_NAME, RobotConfig, config_from_metadata
from .reader import list_topics, select_topics
from .typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED


def inspect_log(path: str | Path) -> dict[str, Any]:
    """A JSON-able summary: format, span, topics (type, count, rate) and the audit's signal choice."""
    kind, topics, metadata = list_topics(path)
    counted = [t for t in topics if t.count]
    start = min((t.first_ns for t in counted), default=0)
    end = max((t.last_ns for t in counted), default=0)
    config: RobotConfig | None = None
    config_error = None
    try:
        config = config_from_metadata(metadata, str(path))
    except ConfigError as err:
        config_error = err.problem
    types = {t.topic: t.msgtype for t in topics}
    counts = {t.topic: t.count for t in topics}
    sel = select_topics(types, counts, config, path)
    missing = []
    if sel.imu is None:
        missing.append(f"IMU ({IMU})")
    if sel.joints is None:
        missing.append(f"joint states ({JOINT_STATE})")
    if not sel.wrenches and not sel.pressures:
        missing.append(f"foot force sensors ({WRENCH_STAMPED} or {FOOT_PRESSURE})")
    return {
        "path": str(path),
        "format": kind,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9,
        "message_count": sum(t.count for t in topics),
        "topics": [
            {
                "topic": t.topic,
                "type": t.msgtype,
                "count": t.count,
                "rate_hz": round(t.rate_hz, 3),
                "first_s": (t.first_ns - start) * 1e-9 if t.count else None,
                "last_s": (t.last_ns - start) * 1e-9 if t.count else None,
            }
            for t in topics
        ],
        "metadata": sorted(metadata),
        "robot_config": f"log metadata ({METADATA_NAME})" if config is not None else None,
        "robot_config_error": config_error,
        "audit": {
            "imu": sel.imu,
            "joints": sel.joints,
            "wrenches": sel.wrenches,
            "pressures": sel.pressures,
            "missing": missing,
            "ready": not missing,
        },
    }


def format_inspect(d: dict[str, Any]) -> str:
    """A terminal table of ``inspect_log``'s result."""
    lines = [
        f"{d['path']}  ({d['format']})",
        f"  {d['message_count']} messages over {d['duration_s']:.3f} s",
    ]
    rows = [("topic", "type", "count", "rate Hz", "first s", "last s")]
    for t in d["topics"]:
        first = "" if t["first_s"] is None else f"{t['first_s']:.3f}"
        last = "" if t["last_s"] is None else f"{t['last_s']:.3f}"
        rows.append((t["topic"], t["type"], str(t["count"]), f"{t['rate_hz']:.1f}", first, last))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for k, r in enumerate(rows):
        cells = [r[i].ljust(widths[i]) if i < 2 else r[i].rjust(widths[i]) for i in range(len(r))]
        lines.append("  " + "  ".join(cells).rstrip())
        if k == 0:
            lines.append("  " + "  ".join("-" * w for w in widths))
    a = d["audit"]
    lines.append("")
    lines.append(
        f"  robot configuration: {d['robot_config'] or 'none in the log (give one with --robot CONFIG)'}"
    )
    if d.get("robot_config_error"):
        lines.append(f"  robot configuration error: {d['robot_config_error']}")
    lines.append("  an audit would use:")
    lines.append(f"    IMU            {a['imu'] or '-'}")
    lines.append(f"    joint states   {a['joints'] or '-'}")
    lines.append(f"    F/T sensors    {', '.join(a['wrenches']) or '-'}")
    lines.append(f"    foot pressure  {', '.join(a['pressures']) or '-'}")
    if a["missing"]:
        lines.append(f"  missing signals: {'; '.join(a['missing'])}")
    elif not d["robot_config"]:
        lines.append("  signals present; an audit needs a robot configuration (--robot CONFIG)")
    else:
        lines.append("  ready for an audit")
    return "\n".join(lines)
