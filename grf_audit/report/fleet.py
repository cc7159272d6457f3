"""``fleet.html``: the logs of a batch on one self-contained page.

A log x sensor status matrix (logs by start time, each linked to its own ``report.html``), then per sensor a
figure with a plot per channel of what changes from one log to the next: the calibration offset (with its 95 %
interval) and the magnitude of each finding, against the logs in start-time order, so that a sensor degrading
over days is one glance. Plots are PNG images embedded as data URIs (no network, no script); every string from
a log, a file name or an error message is escaped.
"""

from __future__ import annotations

from collections.abc import Sequence
from html import escape
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pandas as pd

from grf_audit import __version__
from grf_audit.report.html import png_data

OFFSET = "#1565c0"  # the calibration offset's line (the screenshot tests look for it)
FINDING = "#c62828"
_MARKERS = "oXsD^v<>Pp*h"

_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1400px; margin: 1.5em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; position: sticky; top: 0; }
td.ok { background: #e6f4ea; } td.suspect { background: #fff4d6; }
td.faulty { background: #fbd9d6; font-weight: bold; } td.error { background: #e4e4e4; color: #800; }
td.none { color: #999; }
img.plot { display: block; width: 100%; height: auto; }
"""


def fleet_html(fleet: pd.DataFrame, outcomes: Sequence[Any], out_dir: Path) -> str:
    """The page for ``fleet`` (``batch.fleet_table``: a row per log and sensor, by log start time) and the
    logs' ``outcomes`` (``batch.LogOutcome``: name, status, out_dir, report); links to each log's report are
    relative to ``out_dir``, where the page goes."""
    e = _esc
    sensors = sorted(s for s in fleet["sensor"].unique() if s)
    logs = fleet.drop_duplicates("log")
    n = {s: sum(o.status == s for o in outcomes) for s in ("audited", "skipped", "error")}
    by_name = {o.name: o for o in outcomes}
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>grf_audit fleet summary</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>grf_audit fleet summary</h1>",
        f"<p>{len(outcomes)} logs: {n['audited']} audited, {n['skipped']} up to date, {n['error']} failed. "
        f"grf_audit {e(__version__)}. Logs in order of their start time (UTC): a sensor that degrades from one "
        "trial to the next reads down its column, and rises or falls across its plots below.</p>",
        "<h2>Sensor status per log</h2>",
        "<table><thead><tr><th>log start</th><th>log</th>"
        + "".join(f"<th>{e(s)}</th>" for s in sensors)
        + "</tr></thead><tbody>",
    ]
    by_key = {(r.log, r.sensor): r for r in fleet.itertuples(index=False)}
    for r in logs.itertuples(index=False):
        cells = []
        if r.batch_status == "error":
            cells.append(f'<td class="error" colspan="{max(len(sensors), 1)}">error: {e(r.message)}</td>')
        else:
            for s in sensors:
                c = by_key.get((r.log, s))
                if c is None:
                    cells.append('<td class="none">-</td>')
                    continue
                detail = f" ({e(c.finding_types.replace(';', ', '))})" if c.finding_types else ""
                cells.append(f'<td class="{e(c.status)}">{e(c.status)}{detail}</td>')
        name = e(r.name)
        o = by_name.get(r.name)
        page = None if o is None else o.out_dir / "report.html"
        if page is not None and page.is_file():
            href = "/".join(quote(part) for part in page.relative_to(out_dir).parts)
            name = f'<a href="{e(href)}">{name}</a>'
        out.append(f'<tr><td>{e(r.log_start)}</td><td title="{e(r.log)}">{name}</td>{"".join(cells)}</tr>')
    out.append("</tbody></table>")
    reports = [(r.name, r.log_start, by_name[r.name].report) for r in logs.itertuples(index=False)]
    audited = [(name, start, rep) for name, start, rep in reports if rep is not None]
    out.append("<h2>Across the logs</h2>")
    if not audited:
        out.append("<p>No log was audited.</p>")
    else:
        out.append(
            "<p>Per sensor channel and log: the calibration offset that explains its readings (with its 95 % "
            "interval; F/T sensors) and the magnitude of each finding, marked by type.</p>"
        )
    for sensor in sensors:
        trends = sensor_trends(sensor, [rep for _, _, rep in audited])
        if not trends:
            out.append(f"<h3>{e(sensor)}</h3><p>No offset fitted and no finding in any log.</p>")
            continue
        labels = [
            f"{name[:14]}\n{start[5:10]}" for name, start, _ in audited
        ]  # MM-DD: the table has the year
        png = png_data(trend_figure(sensor, trends, labels))
        out.append(
            f'<h3>{e(sensor)}</h3><img class="plot" alt="{e(sensor)}: offset and findings per log" '
            f'src="data:image/png;base64,{png}">'
        )
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def sensor_trends(sensor: str, reports: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per channel of ``sensor`` (in the order the reports name them): its unit, the calibration offset and
    its 95 % interval per log (NaN where not fitted), and the findings as (log index, magnitude, label: the
    type and the magnitude's unit, which differs by type: N for a bias, N/s for a drift)."""
    channels: dict[str, dict[str, Any]] = {}

    def of(channel: str, unit: str) -> dict[str, Any]:
        if channel not in channels:
            nan = np.full(len(reports), np.nan)
            channels[channel] = {"unit": unit, "offset": nan, "ci95": nan.copy(), "findings": []}
        return channels[channel]

    for i, rep in enumerate(reports):
        for c in rep.get("calibration", []):
            if c["sensor"] == sensor:
                ch = of(c["channel"], c["unit"])
                ch["offset"][i] = c["offset"]
                ch["ci95"][i] = np.nan if c["offset_ci95"] is None else c["offset_ci95"]
        for s in rep["sensors"]:
            if s["sensor"] == sensor:
                for f in s["findings"]:
                    if f.get("magnitude") is not None:
                        found = (i, f["magnitude"], f"{f['type']} finding ({f.get('unit', '')})")
                        of(f["channel"], f.get("unit", ""))["findings"].append(found)
    return channels


def trend_figure(sensor: str, trends: dict[str, dict[str, Any]], labels: Sequence[str]) -> Any:
    """One sensor's figure: a plot per channel (three to a row) of its offset and finding magnitudes against
    the logs (x: the logs in start-time order, labelled by name and date); one legend above, off the data."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ncols = min(3, len(trends))
    nrows = -(-len(trends) // ncols)
    fig = Figure(figsize=(14, 0.6 + 2.6 * nrows), dpi=100, layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, sharex=True, squeeze=False)).ravel()
    x = np.arange(len(labels))
    types = sorted({t for tr in trends.values() for _, _, t in tr["findings"]})
    marker = {t: _MARKERS[k % len(_MARKERS)] for k, t in enumerate(types)}
    handles: dict[str, Any] = {}
    for ax, (channel, tr) in zip(axes, trends.items(), strict=False):
        if np.isfinite(tr["offset"]).any():
            h = ax.errorbar(
                x, tr["offset"], yerr=np.nan_to_num(tr["ci95"]), color=OFFSET, marker="o", ms=4, lw=1.5,
                capsize=2, label="calibration offset (95 % interval)",
            )  # fmt: skip
            handles.setdefault("offset", h)
        for t in types:
            pts = [(i, m) for i, m, ft in tr["findings"] if ft == t]
            if pts:
                xi, mag = zip(*pts, strict=True)
                h = ax.scatter(xi, mag, color=FINDING, marker=marker[t], s=36, zorder=3, label=t)
                handles.setdefault(t, h)
        ax.axhline(0.0, color="#777", lw=0.6)
        ax.set_title(f"{channel} ({tr['unit']})" if tr["unit"] else channel, loc="left", fontsize=10)
        ax.grid(True, color="#eee", lw=0.6)
        ax.xaxis.set_major_locator(MaxNLocator(nbins=6, integer=True))
        ax.xaxis.set_major_formatter(
            FuncFormatter(lambda v, _pos: labels[int(v)] if 0 <= v < len(labels) and v == int(v) else "")
        )
        ax.tick_params(axis="x", labelsize=7)
        ax.set_xlim(-0.5, len(labels) - 0.5)
    for ax in axes[len(trends) :]:
        ax.set_visible(False)
    fig.legend(
        list(handles.values()), [h.get_label() for h in handles.values()], loc="outside upper left",
        ncol=6, fontsize=9, frameon=False,
    )  # fmt: skip
    return fig


def _esc(v: Any) -> str:
    return escape(str(v), quote=True)
