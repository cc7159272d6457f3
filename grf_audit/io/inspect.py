"""``grf-audit inspect``: what a recording holds, which of its signals an audit would use, and their defects.

Two passes. The topic list (types, counts, log-time rates and spans) comes from indexes and timestamps only.
Then the streams an audit would use are read exactly as an audit reads them (same reader, same topic choice,
same stamps), so that their gaps, NaN runs and stamp problems are the ``StreamIssue`` list the audit's report
would carry. Topics an audit does not read are listed but not checked (their messages are never decoded).
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from grf_audit.errors import ConfigError, InputError
from grf_audit.io.checks import MAX_LISTED, median_period_ns
from grf_audit.io.reader import Selection, list_topics, read_log, select_topics
from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED
from grf_audit.robot.config import METADATA_NAME, RobotConfig, config_from_metadata
from grf_audit.types import I64, StreamIssue, TrialLog

# checks._capped folds the occurrences of a kind past MAX_LISTED into one issue "N more ... events".
_MORE = re.compile(r"^(\d+) more ")


def inspect_log(path: str | Path) -> dict[str, Any]:
    """A JSON-able summary: format, span, topics (type, count, rates, gaps, issues) and the audit's choice."""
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
    if config is not None:
        # An audit stops on any topic of its configuration that the log lacks, not only on a missing kind.
        missing += [f"{t} (robot configuration: {what})" for t, what in _configured(config) if t not in types]
    if sel.imu is None and config is None:
        missing.append(f"IMU ({IMU})")
    if sel.joints is None and config is None:
        missing.append(f"joint states ({JOINT_STATE})")
    if not sel.wrenches and not sel.pressures and (config is None or not missing):
        missing.append(f"foot force sensors ({WRENCH_STAMPED} or {FOOT_PRESSURE})")
    stamps = "header" if config is None or config.use_header_stamps else "log_time"
    checked, issues, streams_error = _check_streams(path, config, sel, types, stamps)
    stamp_rates = {}
    if checked is not None:
        stamp_rates = {topic: _rate_hz(t_ns) for topic, t_ns in _stream_stamps(checked).items()}
    issue_rows = [
        {
            "topic": i.topic,
            "kind": i.kind,
            "start_s": round((i.start_ns - start) * 1e-9, 6),
            "end_s": round((i.end_ns - start) * 1e-9, 6),
            "detail": i.detail,
        }
        for i in issues
    ]
    topic_rows = []
    for t in topics:
        row: dict[str, Any] = {
            "topic": t.topic,
            "type": t.msgtype,
            "count": t.count,
            "rate_hz": round(t.rate_hz, 3),
            "duration_s": round((t.last_ns - t.first_ns) * 1e-9, 6) if t.count else None,
            "first_s": (t.first_ns - start) * 1e-9 if t.count else None,
            "last_s": (t.last_ns - start) * 1e-9 if t.count else None,
            "checked": t.topic in stamp_rates,
            "stamp_rate_hz": None,
            "gaps": None,
            "issues": None,
        }
        if t.topic in stamp_rates:
            kinds = _kind_counts([i for i in issues if i.topic == t.topic])
            row["stamp_rate_hz"] = round(stamp_rates[t.topic], 3)
            row["gaps"] = kinds.pop("gap", 0)
            row["issues"] = dict(sorted(kinds.items()))
        topic_rows.append(row)
    ready = not missing and streams_error is None
    return {
        "path": str(path),
        "format": kind,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9,
        "message_count": sum(t.count for t in topics),
        "stamps": stamps,
        "topics": topic_rows,
        "stream_issues": issue_rows,
        "streams_error": streams_error,
        "metadata": sorted(metadata),
        "robot_config": f"log metadata ({METADATA_NAME})" if config is not None else None,
        "robot_config_error": config_error,
        "audit": {
            "imu": sel.imu,
            "joints": sel.joints,
            "wrenches": sel.wrenches,
            "pressures": sel.pressures,
            "mocap": sel.mocap,
            "missing": missing,
            "ready": ready,
        },
    }


def _check_streams(
    path: str | Path, config: RobotConfig | None, sel: Selection, types: dict[str, str], stamps: str
) -> tuple[TrialLog | None, list[StreamIssue], str | None]:
    """The audit's streams as the audit reads them, their issues, and the reader's error (else None)."""
    wanted = sel.wanted()
    if not wanted:
        return None, [], None  # nothing an audit reads: decoding would only cost time
    try:
        if config is not None and all(t in types for t, _ in _configured(config)):
            log = read_log(path, config, stamps=stamps)
        else:
            # An audit with this configuration stops on its absent topics (listed as missing signals);
            # the ones present are still worth checking, read by type with the same stamps.
            log = read_log(path, None, stamps=stamps)
    except InputError as err:
        return None, [], err.problem
    return log, [i for i in log.issues if i.topic in wanted or i.topic in sel.unusable], None


def _configured(config: RobotConfig) -> list[tuple[str, str]]:
    """(topic, what it is) of every stream the configuration names."""
    return [
        (config.imu.topic, "imu"),
        (config.joint_topic, "joint_states"),
        *((s.topic, f"ft_sensors {s.name}") for s in config.ft_sensors),
        *((s.topic, f"pressure_sensors {s.name}") for s in config.pressure_sensors),
    ]


def _stream_stamps(log: TrialLog) -> dict[str, I64]:
    out = {}
    if log.imu is not None:
        out[log.imu.topic] = log.imu.t_ns
    if log.joints is not None:
        out[log.joints.topic] = log.joints.t_ns
    out.update({t: w.t_ns for t, w in log.wrenches.items()})
    out.update({t: p.t_ns for t, p in log.pressures.items()})
    if log.mocap is not None:
        out[log.mocap.topic] = log.mocap.t_ns
    return out


def _rate_hz(t_ns: I64) -> float:
    """The stream's own rate, from its median sampling period: unlike count over span, gaps do not lower it."""
    period = median_period_ns(np.sort(t_ns))
    return 1e9 / period if period > 0 else 0.0


def _kind_counts(issues: list[StreamIssue]) -> Counter[str]:
    """Occurrences per kind, the ones checks folded into a last "N more" issue included."""
    by_kind: dict[str, list[StreamIssue]] = {}
    for i in issues:
        by_kind.setdefault(i.kind, []).append(i)
    out: Counter[str] = Counter()
    for k, items in by_kind.items():
        out[k] = len(items)
        more = _MORE.match(items[-1].detail) if len(items) == MAX_LISTED else None
        if more:
            out[k] += int(more.group(1)) - 1
    return out


def _cells(t: dict[str, Any]) -> tuple[str, ...]:
    first = "" if t["first_s"] is None else f"{t['first_s']:.3f}"
    span = "" if t["duration_s"] is None else f"{t['duration_s']:.3f}"
    if t["checked"]:
        gaps = str(t["gaps"])
        issues = ", ".join(f"{k} {n}" for k, n in t["issues"].items()) or "none"
    else:
        gaps = issues = "-"
    return (t["topic"], t["type"], str(t["count"]), f"{t['rate_hz']:.1f}", first, span, gaps, issues)


def format_inspect(d: dict[str, Any]) -> str:
    """A terminal table of ``inspect_log``'s result."""
    lines = [
        f"{d['path']}  ({d['format']})",
        f"  {d['message_count']} messages over {d['duration_s']:.3f} s",
    ]
    rows: list[tuple[str, ...]] = [
        ("topic", "type", "count", "rate Hz", "first s", "span s", "gaps", "other issues")
    ]
    rows += [_cells(t) for t in d["topics"]]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    left = {0, 1, 7}
    for k, r in enumerate(rows):
        cells = [r[i].ljust(widths[i]) if i in left else r[i].rjust(widths[i]) for i in range(len(r))]
        lines.append("  " + "  ".join(cells).rstrip())
        if k == 0:
            lines.append("  " + "  ".join("-" * w for w in widths))
    checked = [t for t in d["topics"] if t["checked"]]
    if len(checked) < len(rows) - 1:
        lines.append("  (-: a topic an audit does not read; its messages are not decoded, nor checked)")
    lines.append("")
    if d["streams_error"]:
        lines.append(f"  the audit's streams do not read: {d['streams_error']}")
    elif checked:
        # A stream with gaps has a count-over-span rate below its sampling rate: show the latter where so.
        for t in checked:
            if t["rate_hz"] and abs(t["stamp_rate_hz"] - t["rate_hz"]) > 0.01 * t["stamp_rate_hz"]:
                lines.append(
                    f"  {t['topic']}: samples at {t['stamp_rate_hz']:.1f} Hz ({d['stamps']} stamps), "
                    f"{t['rate_hz']:.1f} Hz on average"
                )
        issues = d["stream_issues"]
        lines.append(
            f"  stream issues ({d['stamps']} stamps, the audit's streams only): {len(issues) or 'none'}"
        )
        for i in issues:
            lines.append(
                f"    {i['topic']}  {i['kind']}  {i['start_s']:.3f}-{i['end_s']:.3f} s  {i['detail']}"
            )
    a = d["audit"]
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
    if a.get("mocap"):
        lines.append(f"    motion capture {a['mocap']}")
    if a["missing"]:
        lines.append(f"  missing signals: {'; '.join(a['missing'])}")
    elif d["streams_error"]:
        lines.append("  an audit would stop on the error above")
    elif not d["robot_config"]:
        lines.append("  signals present; an audit needs a robot configuration (--robot CONFIG)")
    else:
        lines.append("  ready for an audit")
    return "\n".join(lines)
