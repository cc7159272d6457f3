"""``report.html``: one self-contained page a person reads in a minute.

Verdict table and findings first; then, for every sensor channel and the whole trial, what the sensor measured
against what a healthy one would read (the expected, from IMU + kinematics) and, below, their residual with the
trust band the detectors judge it by (a drift shows there: its axis is the residual's, not the load's), each
finding's interval shaded on both; then stream issues, calibration and the trial's context.

Plots are PNG images embedded as data URIs: the page needs no network. A long trial's lines are min/max
envelopes of about :data:`PLOT_POINTS` points (every spike at its height), so the page's size does not grow
with the trial's length; channels are drawn as an iterator hands them over, one in memory at a time. Every
string that comes from the log or the configuration is escaped.
"""

from __future__ import annotations

import base64
import io
import re
from collections.abc import Iterable
from html import escape
from typing import Any

import numpy as np

from grf_audit.verdict.residuals import ChannelResidual
from grf_audit.viz.envelope import envelope_bin_frames, envelope_rows, min_max_envelope

PLOT_POINTS = 2000  # points per line of a plot: a 1400 px wide plot shows no more
STATUS_COLOUR = {"ok": "#2e7d32", "suspect": "#ef6c00", "faulty": "#c62828"}
# Line colours of the plots (the screenshot tests look for them).
MEASURED = "#c62828"
EXPECTED = "#1565c0"
RESIDUAL = "#6a1b9a"  # where the channel is observable (swing, single-support stance)
RESIDUAL_OTHER = "#d5d5d5"  # double support and contact changes: the detectors do not judge these frames
BAND = "#81c784"
FINDING = "#ffb74d"
_ID = re.compile(r"[^A-Za-z0-9_-]")


def render_html(report: dict[str, Any], channels: Iterable[ChannelResidual]) -> str:
    """The page for ``report`` (``report.build.build_report``) with a plot of each of ``channels`` (every
    sensor channel of the trial, in the report's order; each is drawn and dropped before the next is read)."""
    log = report["log"]
    status = {s["sensor"]: s["status"] for s in report["sensors"]}
    findings = {s["sensor"]: s["findings"] for s in report["sensors"]}
    floors = {(a["sensor"], a["channel"]): a for a in report["estimator"].get("accuracy", [])}
    parts = [
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
        f"<title>grf_audit: {escape(log['path'])}</title>",
        "<style>body{font-family:system-ui,sans-serif;max-width:1400px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}"
        "th{background:#f4f4f4}.st{color:#fff;font-weight:bold;padding:2px 6px;border-radius:3px}"
        "h4{margin:1em 0 0}img.plot{display:block;width:100%;height:auto}"
        "code{background:#f4f4f4;padding:1px 3px}</style></head><body>",
        f"<h1>Sensor audit of <code>{escape(log['path'])}</code></h1>",
        _verdict_line(report),
        "<h2>Verdict</h2>",
        _verdict_table(report),
    ]
    listed = [(s, f) for s in report["sensors"] for f in s["findings"]]
    if listed:
        parts.append("<h2>Findings</h2><ul>")
        for s, f in listed:
            target = _anchor(s["sensor"], "" if f["channel"] == "all" else f["channel"])
            parts.append(
                f"<li><a href='#{target}'>{escape(s['sensor'])}.{escape(f['channel'])}</a>: "
                f"{escape(f['type'])}, {escape(f.get('text', ''))}</li>"
            )
        parts.append("</ul>")
    parts.append(
        "<h2>Sensors</h2><p>Per channel, over the whole trial: measured against expected (what a healthy sensor "
        "reads, from IMU and kinematics), and their residual with the trust band (the least offset the "
        "detectors call a fault, in swing and in single-support stance; grey frames are not judged). Findings "
        "are shaded.</p>"
    )
    sensor = None
    for ch in channels:
        if ch.sensor != sensor:
            sensor = ch.sensor
            colour = STATUS_COLOUR.get(status.get(sensor, ""), "#555")
            parts.append(
                f"<h3 id='{_anchor(sensor, '')}'>{escape(sensor)} "
                f"<span class='st' style='background:{colour}'>{escape(status.get(sensor, 'not judged'))}</span>"
                "</h3>"
            )
        label = f"{ch.sensor}.{ch.channel}"
        png = png_data(channel_figure(ch, findings.get(ch.sensor, []), log["start_ns"], floors.get(_key(ch))))
        parts.append(
            f"<h4 id='{_anchor(ch.sensor, ch.channel)}'>{escape(label)}</h4><img class='plot' "
            f"alt='{escape(label)}: measured, expected, residual' src='data:image/png;base64,{png}'>"
        )
        del ch  # before the next channel is read: one in memory at a time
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


def _key(ch: ChannelResidual) -> tuple[str, str]:
    return ch.sensor, ch.channel


def _anchor(sensor: str, channel: str) -> str:
    return _ID.sub("_", f"s-{sensor}" + (f"-{channel}" if channel else ""))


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
            f"<tr><td><a href='#{_anchor(s['sensor'], '')}'>{escape(s['sensor'])}</a></td>"
            f"<td><code>{escape(s['topic'])}</code></td>"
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


# ----------------------------------------------------------------------------------------------------------
# Plots


def channel_figure(
    ch: ChannelResidual, findings: list[dict[str, Any]], start_ns: int, accuracy: dict[str, Any] | None
) -> Any:
    """The matplotlib Figure of one channel over the whole trial: measured and expected above; the residual
    below, in colour where the channel is observable, with the trust band (``accuracy``'s swing and stance
    floors, from ``report.json``'s ``estimator.accuracy``); the intervals of the sensor's ``findings`` on this
    channel (or on all of its channels) shaded on both; legends above the axes, off the data."""
    from matplotlib.figure import Figure

    t = (ch.t_ns - start_ns) * 1e-9
    bins = envelope_bin_frames(t.size, PLOT_POINTS)
    keep = None
    t_rows = t
    if bins > 1:
        rows_ns, keep = envelope_rows(ch.t_ns, bins)
        t_rows = (rows_ns - start_ns) * 1e-9

    def rows(values: np.ndarray) -> np.ndarray:
        return values if keep is None else min_max_envelope(values, bins)[keep]

    observable = ch.swing | ch.stance
    residual_seen = np.where(observable, ch.residual, np.nan)
    # Fixed axes (a layout engine would take half the drawing time) with room above each for its legend;
    # lines without anti-aliasing: PNGs a quarter the size, the same picture at this density.
    fig = Figure(figsize=(14, 4.6), dpi=100)
    top = fig.add_axes((0.055, 0.47, 0.935, 0.44))
    bottom = fig.add_axes((0.055, 0.11, 0.935, 0.28), sharex=top)
    top.tick_params(labelbottom=False)
    unit = f" ({ch.unit})" if ch.unit else ""
    lines = (
        (top, ch.measured, MEASURED, "measured"),
        (top, ch.expected, EXPECTED, "expected from IMU + kinematics"),
        (bottom, ch.residual, RESIDUAL_OTHER, "residual, not judged"),
        (bottom, residual_seen, RESIDUAL, "residual (measured − expected)"),
    )
    for ax, values, colour, label in lines:
        ax.plot(t_rows, rows(values), lw=1.0, color=colour, label=label, antialiased=False)
    top.set_ylabel(f"{ch.channel}{unit}")
    limit = 0.0
    if accuracy is not None:
        half = np.full(t.size, np.nan)
        half[ch.swing] = accuracy["swing_floor"]
        half[ch.stance] = accuracy["stance_floor"]
        band = rows(half)
        bottom.fill_between(
            t_rows,
            -band,
            band,
            color=BAND,
            alpha=0.35,
            lw=0,
            label=_band_label(accuracy),
            zorder=0,
            antialiased=False,
        )
        limit = float(max(accuracy["swing_floor"], accuracy["stance_floor"]))
    bottom.axhline(0.0, color="#555", lw=0.6)
    bottom.set_ylim(*_residual_limits(residual_seen if observable.any() else ch.residual, limit))
    bottom.set_ylabel(f"residual{unit}")
    bottom.set_xlabel("time since the first message (s)")
    end_s = float(t[-1]) if t.size else 0.0
    for f in findings:
        if f["channel"] not in (ch.channel, "all"):
            continue
        a, b = float(f["start_s"]), end_s if f["end_s"] is None else float(f["end_s"])
        until = "the end" if f["end_s"] is None else f"{b:.1f} s"
        for ax, label in ((top, f"{f['type']} finding, {a:.1f} s to {until}"), (bottom, "_nolegend_")):
            ax.axvspan(a, max(b, a + 1e-3 * max(end_s, 1.0)), color=FINDING, alpha=0.35, lw=0, label=label)
    top.set_xlim(float(t[0]) if t.size else 0.0, end_s)
    for ax in (top, bottom):
        ax.grid(True, color="#eee", lw=0.6)
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, fontsize=8, frameon=False)
    return fig


def _band_label(accuracy: dict[str, Any]) -> str:
    unit = accuracy.get("unit", "")
    return (
        f"trust band: ±{accuracy['swing_floor']:.3g} {unit} in swing, "
        f"±{accuracy['stance_floor']:.3g} {unit} in stance"
    )


def _residual_limits(residual: np.ndarray, band: float) -> tuple[float, float]:
    """The residual axis: the data's range (0.1 to 99.9 percentile: a handful of wild frames do not squash
    it) and the trust band, with a margin; never a range of zero."""
    finite = residual[np.isfinite(residual)]
    lo, hi = (float(v) for v in np.percentile(finite, [0.1, 99.9])) if finite.size else (0.0, 0.0)
    lo, hi = min(lo, -band), max(hi, band)
    pad = 0.08 * (hi - lo) or 1.0
    return lo - pad, hi + pad


def png_data(fig: Any) -> str:
    """A matplotlib figure as base64 PNG, for a data URI."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")
