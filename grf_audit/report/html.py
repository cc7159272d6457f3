"""``report.html``: one self-contained page a person reads in a minute.

Verdict table and findings first; then, for every sensor channel and the whole trial, what the sensor measured
against what a healthy one would read (the expected, from IMU + kinematics) and, below, their residual with the
trust band the detectors judge it by (a drift shows there: its axis is the residual's, not the load's), each
finding's interval shaded on both; then stream issues, calibration and the trial's context.

Plots are inline SVG, written here (a plotting library's axes cost ~0.2 s a channel): the page needs no
network. A long trial's lines are min/max envelopes of about :data:`PLOT_POINTS` points (every spike at its
height), so the page's size does not grow with the trial's length; channels are drawn as an iterator hands
them over, one in memory at a time. Every string that comes from the log or the configuration is escaped.
"""

from __future__ import annotations

import base64
import io
import math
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
        "h4{margin:1em 0 0}svg.plot{display:block;width:100%;height:auto}"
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
    responses = {s["sensor"]: s.get("response") for s in report["sensors"]}
    sensor = None
    for ch in channels:
        if ch.sensor != sensor:
            sensor = ch.sensor
            colour = STATUS_COLOUR.get(status.get(sensor, ""), "#555")
            parts.append(
                f"<h3 id='{_anchor(sensor, '')}'>{escape(sensor)} "
                f"<span class='st' style='background:{colour}'>{escape(status.get(sensor, 'not judged'))}</span>"
                "</h3>" + _response_note(responses.get(sensor))
            )
        label = f"{ch.sensor}.{ch.channel}"
        parts.append(
            f"<h4 id='{_anchor(ch.sensor, ch.channel)}'>{escape(label)}</h4>"
            + channel_svg(ch, findings.get(ch.sensor, []), log["start_ns"], floors.get(_key(ch)))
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
    rows = ["<table><tr><th>sensor</th><th>topic</th><th>channels</th><th>status</th><th>findings</th></tr>"]
    for s in report["sensors"]:
        colour = STATUS_COLOUR.get(s["status"], "#555")
        summary = "; ".join(
            f"{f['channel']} {f['type']} {f['magnitude']:+.4g} {f.get('unit', '')} from {f['start_s']:.2f} s"
            for f in s["findings"]
        )
        rows.append(
            f"<tr><td><a href='#{_anchor(s['sensor'], '')}'>{escape(s['sensor'])}</a></td>"
            f"<td><code>{escape(s['topic'])}</code></td>"
            # What the sensor measures and was judged on (a load cell: fz alone).
            f"<td>{escape(' '.join(s.get('channels', [])))}</td>"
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
# Plots: inline SVG written by hand (a matplotlib figure cost ~0.2 s of CPU a channel, in ticks and text)

# The drawing's px (the page is at most 1400 px wide): the plot area's left and right edge, and each panel's
# top and bottom, with room above each for its legend and below the residual's for the time axis.
_WIDTH, _HEIGHT = 1400, 460
_LEFT, _RIGHT = 76, 1388
_UPPER, _LOWER = (34, 236), (278, 406)
_TRANSLUCENT = " fill-opacity='0.35'"  # the band and the findings: what is behind shows through
_BOLD = " font-weight='bold'"  # a legend's line
_LIMIT_FRAMES = 100_000
_SUB = 4  # data coordinates are integers in 1/_SUB px: short numbers, finer places than a screen's pixels


def _response_note(r: dict[str, Any] | None) -> str:
    """One line on what the expected values went through before they were compared (report.json's
    per-sensor ``response``)."""
    if not r or (r.get("lowpass_hz") is None and not r.get("delay_s")):
        return ""
    parts = []
    if r.get("lowpass_hz") is not None:
        parts.append(f"a first-order low-pass of {float(r['lowpass_hz']):.2f} Hz")
    if r.get("delay_s"):
        parts.append(f"a delay of {1e3 * float(r['delay_s']):.0f} ms")
    how = "declared in the configuration" if r.get("source") == "config" else "identified from the trial"
    return f"<p>Expected values shown through the sensor's response, {' and '.join(parts)} ({how}).</p>"


def channel_svg(
    ch: ChannelResidual, findings: list[dict[str, Any]], start_ns: int, accuracy: dict[str, Any] | None
) -> str:
    """The SVG of one channel over the whole trial: measured and expected above; the residual below, in
    colour where the channel is observable, with the trust band (``accuracy``'s swing and stance floors, from
    ``report.json``'s ``estimator.accuracy``); the intervals of the sensor's ``findings`` on this channel (or
    on all of its channels) shaded on both; legends above the axes, off the data."""
    n = ch.t_ns.size
    bins = envelope_bin_frames(n, PLOT_POINTS)
    keep = None
    rows_ns = ch.t_ns
    if bins > 1:
        rows_ns, keep = envelope_rows(ch.t_ns, bins)
    t_rows = (rows_ns - start_ns) * 1e-9

    def rows(values: np.ndarray) -> np.ndarray:
        return values if keep is None else min_max_envelope(values, bins)[keep]

    observable = ch.swing | ch.stance
    residual_seen = np.where(observable, ch.residual, np.nan)
    t_lim = (float(t_rows[0]), float(t_rows[-1])) if n else (0.0, 1.0)
    if t_lim[1] <= t_lim[0]:
        t_lim = (t_lim[0], t_lim[0] + 1.0)
    unit = f" ({ch.unit})" if ch.unit else ""
    shades, shade_labels = [], []
    for f in findings:
        if f["channel"] not in (ch.channel, "all"):
            continue
        a, b = float(f["start_s"]), t_lim[1] if f["end_s"] is None else float(f["end_s"])
        shades.append((a, max(b, a + 1e-3 * max(t_lim[1], 1.0))))
        until = "the end" if f["end_s"] is None else f"{b:.1f} s"
        shade_labels.append((FINDING, "■", f"{f['type']} finding, {a:.1f} s to {until}"))
    measured, expected = rows(ch.measured), rows(ch.expected)
    upper = _Panel(_UPPER, t_lim, t_rows, _data_limits(measured, expected))
    upper.legend = [
        (MEASURED, "—", "measured"),
        (EXPECTED, "—", "expected from IMU + kinematics"),
        *shade_labels,
    ]
    upper.shade(shades)
    upper.polylines(measured, MEASURED)
    upper.polylines(expected, EXPECTED)
    limit, band, band_label = 0.0, None, ""
    if accuracy is not None:
        half = np.full(n, np.nan)
        half[ch.swing] = accuracy["swing_floor"]
        half[ch.stance] = accuracy["stance_floor"]
        band = rows(half)
        limit = float(max(accuracy["swing_floor"], accuracy["stance_floor"]))
        band_label = _band_label(accuracy)
    lower = _Panel(
        _LOWER, t_lim, t_rows, _residual_limits(residual_seen if observable.any() else ch.residual, limit)
    )
    lower.legend = [
        (RESIDUAL_OTHER, "—", "residual, not judged"),
        (RESIDUAL, "—", "residual (measured − expected)"),
    ]
    if band is not None:
        lower.band(band)
        lower.legend.append((BAND, "■", band_label))
    lower.shade(shades)
    lower.zero_line()
    lower.polylines(rows(ch.residual), RESIDUAL_OTHER)
    lower.polylines(rows(residual_seen), RESIDUAL)
    label = escape(f"{ch.sensor}.{ch.channel}")
    return (
        f"<svg class='plot' viewBox='0 0 {_WIDTH} {_HEIGHT}' width='100%' font-size='11' role='img' "
        f"aria-label='{label}: measured, expected, residual'>"
        + upper.svg(f"{ch.channel}{unit}", None)
        + lower.svg(f"residual{unit}", "time since the first message (s)")
        + "</svg>"
    )


class _Panel:
    """One panel of a channel's plot: its data drawn in a nested ``<svg>`` (which clips it to the axes), the
    axes' ticks, grid and labels around it."""

    def __init__(
        self, box: tuple[int, int], t_lim: tuple[float, float], t_rows: np.ndarray, y_lim: tuple[float, float]
    ) -> None:
        self.top, self.height = box[0], box[1] - box[0]
        self.t_lim, self.y_lim = t_lim, y_lim
        self.x = _scaled(t_rows, t_lim, _RIGHT - _LEFT)
        self.legend: list[tuple[str, str, str]] = []
        self.data: list[str] = []

    def y(self, values: np.ndarray) -> np.ndarray:
        return self.height * _SUB - _scaled(values, self.y_lim, self.height)

    def polylines(self, values: np.ndarray, colour: str) -> None:
        """``values`` (one per row) as a line; NaN breaks it."""
        y = self.y(values)
        lines = []
        for a, b in _runs(np.isfinite(values)):
            i = _corners(y[a:b]) + a
            lines.append(f"<polyline points='{_points(self.x[i].tolist(), y[i].tolist())}'/>")
        self.data.append(f"<g fill='none' stroke='{colour}' stroke-width='5'>{''.join(lines)}</g>")

    def band(self, half: np.ndarray) -> None:
        """The filled band of ±``half`` (one per row; NaN: none), a polygon per stretch of rows that has one."""
        up, down = self.y(half), self.y(-half)
        polygons = []
        for a, b in _runs(np.isfinite(half)):
            i = _corners(up[a:b]) + a
            xs = self.x[i].tolist()
            pts = _points(xs + xs[::-1], up[i].tolist() + down[i][::-1].tolist())
            polygons.append(f"<polygon points='{pts}'/>")
        self.data.append(f"<g fill='{BAND}'{_TRANSLUCENT}>{''.join(polygons)}</g>")

    def shade(self, intervals: list[tuple[float, float]]) -> None:
        """Each interval (s) shaded over the panel's height."""
        for a, b in intervals:
            x0, x1 = _scaled(np.array([a, b]), self.t_lim, _RIGHT - _LEFT).tolist()
            self.data.append(
                f"<rect x='{x0}' y='0' width='{max(x1 - x0, 1)}' height='{self.height * _SUB}' "
                f"fill='{FINDING}'{_TRANSLUCENT}/>"
            )

    def zero_line(self) -> None:
        (y0,) = self.y(np.zeros(1)).tolist()
        self.data.append(f"<path d='M0 {y0}H{(_RIGHT - _LEFT) * _SUB}' stroke='#555' stroke-width='3'/>")

    def svg(self, y_label: str, x_label: str | None) -> str:
        """The panel: legend, grid, data, frame, ticks and axis labels."""
        top, h, w = self.top, self.height, _RIGHT - _LEFT
        parts = [f"<g class='panel'><text class='legend' x='{_LEFT}' y='{top - 8}'>"]
        parts += [
            f"<tspan fill='{c}'{_BOLD if s == '—' else _TRANSLUCENT}>{s}</tspan>"
            f"<tspan fill='#222'>\u2002{escape(text)}\u2003\u2003</tspan>"
            for c, s, text in self.legend
        ]
        parts.append("</text>")
        grid, marks = [], []
        for v, text in _ticks(*self.y_lim, 5):
            y = round(top + h - (v - self.y_lim[0]) / (self.y_lim[1] - self.y_lim[0]) * h, 1)
            grid.append(f"M{_LEFT} {y}H{_RIGHT}")
            marks.append(f"M{_LEFT - 4} {y}h4")
            parts.append(
                f"<text class='yt' x='{_LEFT - 7}' y='{y}' text-anchor='end' dominant-baseline='central'>"
                f"{text}</text>"
            )
        for v, text in _ticks(*self.t_lim, 10):
            x = round(_LEFT + (v - self.t_lim[0]) / (self.t_lim[1] - self.t_lim[0]) * w, 1)
            grid.append(f"M{x} {top}V{top + h}")
            if x_label is not None:
                marks.append(f"M{x} {top + h}v4")
                parts.append(
                    f"<text class='xt' x='{x}' y='{top + h + 16}' text-anchor='middle'>{text}</text>"
                )
        parts.append(f"<path d='{''.join(grid)}' stroke='#eee' stroke-width='0.8'/>")
        parts.append(
            f"<svg x='{_LEFT}' y='{top}' width='{w}' height='{h}' viewBox='0 0 {w * _SUB} {h * _SUB}' "
            f"shape-rendering='crispEdges'>{''.join(self.data)}</svg>"
        )
        parts.append(
            f"<rect x='{_LEFT}' y='{top}' width='{w}' height='{h}' fill='none' stroke='#444' stroke-width='0.8'/>"
            f"<path d='{''.join(marks)}' stroke='#444' stroke-width='0.8'/>"
            f"<text transform='translate(16 {top + h / 2}) rotate(-90)' text-anchor='middle'>"
            f"{escape(y_label)}</text>"
        )
        if x_label is not None:
            parts.append(
                f"<text x='{(_LEFT + _RIGHT) / 2}' y='{top + h + 40}' text-anchor='middle'>{x_label}</text>"
            )
        parts.append("</g>")
        return "".join(parts)


def _scaled(values: np.ndarray, lim: tuple[float, float], size: int) -> np.ndarray:
    """``values`` from ``lim`` onto 0 to ``size`` px, in integer 1/_SUB px; far off the axes clamped (the
    nested SVG clips them) so that no number is long; NaN stays a number (its rows are not drawn)."""
    scaled = (np.asarray(values, dtype=np.float64) - lim[0]) * (size * _SUB / (lim[1] - lim[0]))
    return np.rint(np.clip(np.nan_to_num(scaled), -10 * size * _SUB, 11 * size * _SUB)).astype(np.int64)


def _corners(y: np.ndarray) -> np.ndarray:
    """Indices of the points of a line of heights ``y`` that it needs: not those inside a level stretch."""
    corner = np.ones(y.size, dtype=bool)
    corner[1:-1] = (y[1:-1] != y[:-2]) | (y[1:-1] != y[2:])
    return np.flatnonzero(corner)


def _points(x: list[int], y: list[int]) -> str:
    """An SVG ``points`` attribute."""
    return " ".join(map("{},{}".format, x, y))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) index ranges of the runs of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def _ticks(lo: float, hi: float, most: int) -> list[tuple[float, str]]:
    """Tick values in [lo, hi] at a 1-2-5 step making at most about ``most`` intervals, with their labels."""
    raw = (hi - lo) / most
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw * (1 - 1e-9))
    digits = max(0, -math.floor(math.log10(step) + 1e-9))
    ks = range(math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9) + 1)
    return [(k * step, f"{k * step:.{digits}f}".replace("-", "−")) for k in ks]


def _data_limits(*lines: np.ndarray) -> tuple[float, float]:
    """The axis of the measured and expected lines: their whole range with a margin; never a range of zero."""
    finite = np.concatenate([v[np.isfinite(v)] for v in lines])
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    pad = 0.05 * (hi - lo) or max(abs(hi), 1.0)
    return lo - pad, hi + pad


def _band_label(accuracy: dict[str, Any]) -> str:
    unit = accuracy.get("unit", "")
    return (
        f"trust band: ±{accuracy['swing_floor']:.3g} {unit} in swing, "
        f"±{accuracy['stance_floor']:.3g} {unit} in stance"
    )


def _residual_limits(residual: np.ndarray, band: float) -> tuple[float, float]:
    """The residual axis: the data's range (0.1 to 99.9 percentile: a handful of wild frames do not squash
    it) and the trust band, with a margin; never a range of zero. The percentiles of a long trial are those of
    every k-th frame (about _LIMIT_FRAMES of them): the same axis to a fraction of a pixel, in a tenth of the
    time of a sort of every frame."""
    sample = residual[:: max(1, residual.size // _LIMIT_FRAMES)]
    finite = sample[np.isfinite(sample)]
    lo, hi = (float(v) for v in np.percentile(finite, [0.1, 99.9])) if finite.size else (0.0, 0.0)
    lo, hi = min(lo, -band), max(hi, band)
    pad = 0.08 * (hi - lo) or 1.0
    return lo - pad, hi + pad


def png_data(fig: Any) -> str:
    """A matplotlib figure as base64 PNG, for a data URI (``report.fleet``'s plots)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")
