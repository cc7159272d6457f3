"""``report.html``: one self-contained page a person reads in a minute.

Verdict table first, then one plot per finding (measured against expected, the fault interval shaded), the
calibration table and the trial's context. Plots are PNG images embedded as data URIs: the page needs no
network. Every string that comes from the log or the configuration is escaped.
"""

from __future__ import annotations

import base64
import io
from html import escape
from typing import Any

import numpy as np

from grf_audit.verdict.residuals import ChannelResidual

PLOT_MARGIN_S = 2.0
MAX_PLOT_POINTS = 4000
STATUS_COLOUR = {"ok": "#2e7d32", "suspect": "#ef6c00", "faulty": "#c62828"}


def render_html(report: dict[str, Any], channels: list[ChannelResidual]) -> str:
    log = report["log"]
    by_key = {(c.sensor, c.channel): c for c in channels}
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>grf_audit: {escape(log['path'])}</title>",
        "<style>body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}"
        "th{background:#f4f4f4}.st{color:#fff;font-weight:bold;padding:2px 6px;border-radius:3px}"
        "img{max-width:100%}code{background:#f4f4f4;padding:1px 3px}</style></head><body>",
        f"<h1>Sensor audit of <code>{escape(log['path'])}</code></h1>",
        _verdict_line(report),
        "<h2>Verdict</h2>",
        _verdict_table(report),
    ]
    findings = [(s, f) for s in report["sensors"] for f in s["findings"]]
    if findings:
        parts.append("<h2>Findings</h2>")
    for s, f in findings:
        parts.append(f"<h3>{escape(s['sensor'])}.{escape(f['channel'])}: {escape(f['type'])}</h3>")
        parts.append(f"<p>{escape(f.get('text', ''))}</p>")
        ch = by_key.get((s["sensor"], f["channel"]))
        if ch is not None:
            parts.append(
                f"<img alt='measured and expected {escape(s['sensor'])}.{escape(f['channel'])}' "
                f"src='data:image/png;base64,{_plot_finding(ch, f, log['start_ns'])}'>"
            )
    issues = report.get("stream_issues", [])
    if issues:
        parts.append(
            "<h2>Stream issues</h2><table><tr><th>topic</th><th>kind</th><th>from</th><th>to</th>"
            "<th>detail</th></tr>"
        )
        for i in issues:
            parts.append(
                f"<tr><td><code>{escape(i['topic'])}</code></td><td>{escape(i['kind'])}</td>"
                f"<td>{i['start_s']:.2f} s</td><td>{i['end_s']:.2f} s</td><td>{escape(i['detail'])}</td></tr>"
            )
        parts.append("</table>")
    parts.append("<h2>Calibration</h2>")
    parts.append(_calibration_table(report))
    parts.append("<h2>Trial</h2>")
    parts.append(_context(report))
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _verdict_line(report: dict[str, Any]) -> str:
    faulty = report["verdict"]["faulty"]
    if faulty:
        return f"<p><b>Faulty:</b> {escape(', '.join(faulty))}</p>"
    return "<p><b>No faulty sensor.</b></p>"


def _verdict_table(report: dict[str, Any]) -> str:
    rows = ["<table><tr><th>sensor</th><th>topic</th><th>status</th><th>findings</th></tr>"]
    for s in report["sensors"]:
        colour = STATUS_COLOUR.get(s["status"], "#555")
        summary = "; ".join(
            f"{f['channel']} {f['type']} {f['magnitude']:+.4g} {f.get('unit', '')} from {f['start_s']:.2f} s"
            for f in s["findings"]
        )
        rows.append(
            f"<tr><td>{escape(s['sensor'])}</td><td><code>{escape(s['topic'])}</code></td>"
            f"<td><span class='st' style='background:{colour}'>{escape(s['status'])}</span></td>"
            f"<td>{escape(summary) or '-'}</td></tr>"
        )
    rows.append("</table>")
    return "\n".join(rows)


def _calibration_table(report: dict[str, Any]) -> str:
    cal = report.get("calibration", [])
    if not cal:
        return "<p>No F/T channel could be calibrated on this trial.</p>"
    rows = [
        "<table><tr><th>sensor</th><th>channel</th><th>offset</th><th>gain</th><th>since</th>"
        "<th>recalibrate</th></tr>"
    ]
    for c in cal:
        off = f"{c['offset']:+.3g} {c['unit']}" + (
            "" if c["offset_ci95"] is None else f" ± {c['offset_ci95']:.2g}"
        )
        gain = (
            "-"
            if c["gain"] is None
            else f"{c['gain']:.4f}" + ("" if c["gain_ci95"] is None else f" ± {c['gain_ci95']:.2g}")
        )
        rows.append(
            f"<tr><td>{escape(c['sensor'])}</td><td>{escape(c['channel'])}</td><td>{escape(off)}</td>"
            f"<td>{escape(gain)}</td><td>{c['from_s']:.2f} s</td><td>{'yes' if c['recalibrate'] else ''}</td></tr>"
        )
    rows.append("</table>")
    model = report.get("model")
    if model:
        rows.append(f"<p>Model: {escape(model['text'])}</p>")
    return "\n".join(rows)


def _context(report: dict[str, Any]) -> str:
    log, est, robot = report["log"], report["estimator"], report["robot"]
    gait = ", ".join(
        f"{escape(k.replace('_', ' '))} {100 * v:.0f} %" for k, v in est["gait"].items() if v > 0
    )
    steps = est.get("steps")
    return (
        f"<p>Duration {log['duration_s']:.1f} s, {est['frames']} frames; robot <code>{escape(robot['name'])}</code> "
        f"({robot['mass_kg']:.2f} kg, configuration from <code>{escape(robot['config_source'])}</code>); "
        f"estimator model <code>{escape(est['model'])}</code>; QP failures {est.get('qp_failures', 0)}.</p>"
        f"<p>Gait phases (from kinematics and IMU): {gait}.{'' if steps is None else f' Steps: {steps}.'}</p>"
    )


def _plot_finding(ch: ChannelResidual, f: dict[str, Any], start_ns: int) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = (ch.t_ns - start_ns) * 1e-9
    t_end = t[-1] if f["end_s"] is None else f["end_s"]
    sel = (t >= f["start_s"] - PLOT_MARGIN_S) & (t <= t_end + PLOT_MARGIN_S)
    idx = np.flatnonzero(sel)
    if idx.size > MAX_PLOT_POINTS:
        idx = idx[:: int(np.ceil(idx.size / MAX_PLOT_POINTS))]
    fig, ax = plt.subplots(figsize=(10, 3.2), dpi=90)
    ax.plot(t[idx], ch.measured[idx], lw=0.8, label="measured", color="#c62828")
    ax.plot(t[idx], ch.expected[idx], lw=0.8, label="expected from IMU + kinematics", color="#1565c0")
    ax.axvspan(f["start_s"], t_end, color="#ffcc80", alpha=0.35, label=f"{f['type']} finding")
    ax.set_xlabel("time since the first message (s)")
    ax.set_ylabel(f"{ch.channel} ({ch.unit})")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")
