"""report.html: self-contained, escaped, a plot of every sensor channel over the whole trial (measured against
expected, the residual with its trust band, findings shaded), the same size whatever the trial's length."""

from __future__ import annotations

import gc
import re
import weakref
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from conftest import needs_chromium, pixels_near, screenshot

from grf_audit.report import html as H
from grf_audit.report.build import build_report
from grf_audit.report.html import render_html
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.types import TrialLog
from grf_audit.verdict.findings import Finding
from grf_audit.verdict.residuals import ChannelResidual

LOAD_N = 1118.0


def channel(
    sensor: str, name: str, seconds: float, drift_n_per_s: float = 0.0, seed: int = 0
) -> ChannelResidual:
    """A walking F/T channel at 1 kHz: stance (1100 N) and swing (0 N) of 0.5 s each with 0.1 s contact
    changes between them (not judged), noise, and a sensor drift of ``drift_n_per_s`` from the start."""
    n = int(seconds * 1000)
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 1_000_000
    phase = (np.arange(n) // 100) % 12  # 1.2 s cycles of 100-frame steps
    stance = phase < 5
    swing = (phase >= 6) & (phase < 11)
    expected = np.where(stance, 1100.0, 0.0) + np.where(~(stance | swing), 550.0, 0.0)
    measured = expected + rng.normal(0.0, 8.0, n) + drift_n_per_s * t_ns * 1e-9
    return ChannelResidual(
        sensor,
        "force_torque",
        name,
        "N",
        t_ns,
        measured,
        expected,
        measured - expected,
        swing,
        stance,
        LOAD_N,
    )


def _report(seconds: float, findings: list[Finding], path: str = "trial.mcap") -> dict:
    doc = suralp.config_document()
    cfg = parse_config(doc, suralp.urdf(), "robot.json")
    log = TrialLog(path, 0, int(seconds * 1e9), (), None, None)
    accuracy = [
        {
            "sensor": s,
            "channel": c,
            "unit": "N",
            "swing_sigma": None,
            "stance_sigma": None,
            "swing_frames": 0,
            "stance_frames": 0,
            "swing_floor": 0.015 * LOAD_N,
            "stance_floor": 0.04 * LOAD_N,
        }  # fmt: skip
        for s in ("ft_left", "ft_right")
        for c in ("fz", "fx")
    ]
    return build_report(
        log, cfg, 114.0, "centroidal", np.zeros(10, np.int8), 0, findings, {"ft_left", "ft_right"},
        accuracy=accuracy,
    )  # fmt: skip


def test_html_is_self_contained_escaped_and_plots_every_channel():
    doc = suralp.config_document()
    doc["ft_sensors"][1]["topic"] = "/ft/<script>alert(1)</script>"
    cfg = parse_config(doc, suralp.urdf(), "robot<b>.json")
    log = TrialLog("trial<img src=x>.mcap", 0, 5_000_000_000, (), None, None)
    f = Finding("ft_right", "fz", "bias", 1.0, None, 90.0, "N", 1.0, "offset <b>90</b>")
    report = build_report(
        log, cfg, 114.0, "centroidal", np.zeros(10, np.int8), 0, [f], {"ft_left", "ft_right"}
    )
    channels = [channel("ft_left", "fz", 5.0), channel("ft_right", "fx", 5.0), channel("ft_right", "fz", 5.0)]
    html = render_html(report, iter(channels))
    assert "<script>" not in html and "&lt;script&gt;" in html
    assert "<img src=x>" not in html and "<b>90</b>" not in html
    # Every channel, flagged or not, has its plot, headed by its name and reached from the finding.
    plots = _plots(html)
    assert len(plots) == 3  # inline SVG, each well-formed XML (nothing unescaped inside)
    for sensor, name in (("ft_left", "fz"), ("ft_right", "fx"), ("ft_right", "fz")):
        assert f"<h4 id='s-{sensor}-{name}'>{sensor}.{name}</h4>" in html
    assert "href='#s-ft_right-fz'" in html
    assert "http://" not in html and "https://" not in html
    assert "Faulty:" in html and "ft_right" in html


def _plots(html: str) -> list[ET.Element]:
    """Each channel's ``<svg class='plot'>`` in ``html``, parsed (a nested ``<svg>`` holds each panel's data)."""
    plots = []
    for m in re.finditer("<svg class='plot'", html):
        depth = 0
        for tag in re.finditer(r"<svg|</svg>", html[m.start() :]):
            depth += 1 if tag.group() == "<svg" else -1
            if depth == 0:
                plots.append(ET.fromstring(html[m.start() : m.start() + tag.end()]))
                break
    return plots


class _Panel:
    """One panel of a plot as a reader sees it: its data in px, the values its axes' tick labels give them."""

    def __init__(self, g: ET.Element) -> None:
        data = g.find("svg")
        assert data is not None
        self.data = data
        self.left, self.top, self.width, self.height = (
            float(data.get(k, "")) for k in ("x", "y", "width", "height")
        )
        self.sub = float(data.get("viewBox", "").split()[2]) / self.width  # data units per px
        self.legend_y = float(g.find("text[@class='legend']").get("y"))  # type: ignore[union-attr]
        self.value_of_y = self._axis(g, "yt", "y")
        self.second_of_x = self._axis(g, "xt", "x")

    @staticmethod
    def _axis(g: ET.Element, cls: str, coord: str) -> np.ndarray | None:
        ticks = g.findall(f"text[@class='{cls}']")
        if len(ticks) < 2:
            return None
        pos = [float(t.get(coord, "")) for t in ticks]
        return np.polyfit(pos, [float(t.text.replace("−", "-")) for t in ticks], 1)  # type: ignore[union-attr]

    def points(self, colour: str, tag: str = "polyline") -> list[np.ndarray]:
        """Per ``tag`` drawn in ``colour`` (stroke or fill), its points in the page's px, (k, 2)."""
        (group,) = [g for g in self.data.findall("g") if colour in (g.get("stroke"), g.get("fill"))]
        return [
            np.array(p.get("points", "").replace(",", " ").split(), float).reshape(-1, 2) / self.sub
            + (self.left, self.top)
            for p in group.findall(tag)
        ]

    def value(self, y_px: np.ndarray) -> np.ndarray:
        assert self.value_of_y is not None
        return np.polyval(self.value_of_y, y_px)

    def y_range(self) -> tuple[float, float]:
        """The values at the panel's bottom and top edge."""
        return tuple(self.value(np.array([self.top + self.height, self.top])).tolist())  # type: ignore[return-value]

    def shades_px(self) -> list[tuple[float, float]]:
        return [
            (
                self.left + float(r.get("x", "")) / self.sub,
                self.left + (float(r.get("x", "")) + float(r.get("width", ""))) / self.sub,
            )
            for r in self.data.findall("rect")
        ]


def test_a_drift_shows_on_the_residual_axis_with_the_trust_band_and_findings():
    """10 minutes with a 0.05 N/s drift (30 N at the end, under 3 % of the load): the residual's axis spans the
    drift and the band, not the load; lines are envelopes of ~PLOT_POINTS points with the extremes kept, across
    the whole width; the finding is shaded where it lasts; the legends do not cover the data. Read from the SVG
    as a reader reads the plot: positions against the axes' tick labels."""
    ch = channel("ft_left", "fz", 600.0, drift_n_per_s=0.05)
    f = {"channel": "fz", "type": "drift", "start_s": 200.0, "end_s": None}
    other = {"channel": "fx", "type": "bias", "start_s": 10.0, "end_s": 20.0}  # not this channel's
    accuracy = {"unit": "N", "swing_floor": 0.015 * LOAD_N, "stance_floor": 0.04 * LOAD_N}
    (svg,) = _plots(H.channel_svg(ch, [f, other], 0, accuracy))
    top, bottom = (_Panel(g) for g in svg.findall("g[@class='panel']"))
    assert svg.get("width") == "100%" and svg.get("viewBox")

    lo, hi = bottom.y_range()
    assert hi - lo < 150.0 and hi > 30.0 + 8.0 * 3 and lo < -0.04 * LOAD_N  # drift, noise and band in view
    assert top.y_range()[1] > 1100.0  # the load above, with its own axis
    assert bottom.second_of_x is not None and top.second_of_x is None  # one time axis, under the residual
    t_edges = np.polyval(bottom.second_of_x, [bottom.left, bottom.left + bottom.width])
    np.testing.assert_allclose(t_edges, (0.0, 599.999), atol=0.1)  # the axis spans the whole trial
    for panel, colour in ((top, H.MEASURED), (top, H.EXPECTED), (bottom, H.RESIDUAL_OTHER)):
        (line,) = panel.points(colour)  # no gap: one polyline
        assert len(line) <= H.PLOT_POINTS
        assert (
            line[0, 0] == panel.left and line[-1, 0] == panel.left + panel.width
        )  # the line spans the width
    (measured,) = top.points(H.MEASURED)
    px = (top.y_range()[1] - top.y_range()[0]) / top.height  # N per px
    assert top.value(measured[:, 1].min()) == pytest.approx(
        ch.measured.max(), abs=px / top.sub
    )  # the extremes kept
    late = np.concatenate(bottom.points(H.RESIDUAL))[
        -200:, 1
    ]  # the observable residual at the end: the drift
    assert np.median(bottom.value(late)) == pytest.approx(0.05 * 590, abs=6.0)
    # The trust band: +-1.5 % of the load in swing, +-4 % in stance (the polygon's upper edge, then its lower).
    px = (hi - lo) / bottom.height
    heights = set()
    for polygon in bottom.points(H.BAND, "polygon"):
        k = len(polygon) // 2
        heights |= set(np.round((polygon[::-1][:k, 1] - polygon[:k, 1]) * px, 1).tolist())
    assert heights and all(
        min(abs(h - 2 * 0.015 * LOAD_N), abs(h - 2 * 0.04 * LOAD_N)) < 2 * px / bottom.sub for h in heights
    )
    # The drift finding shaded from its start to the end, on both panels; the other channel's not at all.
    for panel in (top, bottom):
        (span,) = panel.shades_px()
        np.testing.assert_allclose(np.polyval(bottom.second_of_x, span), (200.0, 599.999), atol=0.5)
    # Legends above their panels, clear of the data.
    for panel in (top, bottom):
        assert panel.legend_y <= panel.top - 5


def test_page_size_does_not_grow_with_the_trial():
    """Lines of at most PLOT_POINTS points: twice the trial, the same page (a short trial's page is smaller: a
    level stretch of a line takes two points)."""
    pages = {}
    for seconds in (600.0, 1200.0):
        chans = (channel("ft_left", name, seconds, 0.05, seed=i) for i, name in enumerate(("fz", "fx")))
        pages[seconds] = len(render_html(_report(seconds, []), chans))
    assert pages[1200.0] < 1.05 * pages[600.0]
    assert pages[1200.0] < 2 * 150_000  # two plots


def test_channels_are_drawn_one_at_a_time():
    """render_html draws each channel before it reads the next (an audit's stored channels: one in memory)."""
    alive: list[weakref.ref] = []
    most = 0

    def stored():
        nonlocal most
        for name in ("fx", "fz"):
            gc.collect()
            most = max(most, sum(r() is not None for r in alive))
            ch = channel("ft_left", name, 20.0)
            alive.append(weakref.ref(ch))
            yield ch
            del ch

    render_html(_report(20.0, []), stored())
    assert most == 0  # the previous channel was gone when the next one was read


def _runs(mask: np.ndarray) -> list[int]:
    """Starts of the runs of True in ``mask``."""
    return np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8)))) == 1).tolist()


def _bands(rows: np.ndarray, gap: int = 40) -> list[tuple[int, int]]:
    """Runs of screen rows (indices, ascending) with gaps under ``gap`` px bridged: one run per plot panel."""
    if rows.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(rows) > gap)
    starts = np.concatenate(([rows[0]], rows[cuts + 1]))
    ends = np.concatenate((rows[cuts], [rows[-1]]))
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _blend(colour: str, alpha: float) -> tuple[int, int, int]:
    """``colour`` at ``alpha`` over white, as the page shows a translucent fill."""
    rgb = [int(colour[i : i + 2], 16) for i in (1, 3, 5)]
    return tuple(round(255 - alpha * (255 - c)) for c in rgb)  # type: ignore[return-value]


@needs_chromium
def test_the_plots_are_drawn_in_chromium(tmp_path):
    """Headless Chromium draws one plot per channel: the measured and expected lines in each upper panel, the
    residual and its trust band in each lower one, the finding shaded on its channel only, across the page."""
    pytest.importorskip("PIL")
    chans = [channel("ft_left", "fz", 30.0, 1.0, seed=1), channel("ft_right", "fx", 30.0, seed=2),
             channel("ft_right", "fz", 30.0, seed=3)]  # fmt: skip
    f = Finding("ft_left", "fz", "drift", 8.0, None, 1.0, "N/s", 1.0, "drifts")
    html = render_html(_report(30.0, [f]), iter(chans))
    plots = _plots(html)
    assert len(plots) == len(chans)
    for ch, svg in zip(
        chans, plots, strict=True
    ):  # a polyline per line, broken where the residual is not judged
        top, bottom = (_Panel(g) for g in svg.findall("g[@class='panel']"))
        assert (
            len(top.points(H.MEASURED))
            == len(top.points(H.EXPECTED))
            == len(bottom.points(H.RESIDUAL_OTHER))
            == 1
        )
        judged = len(_runs(ch.swing | ch.stance))
        assert len(bottom.points(H.RESIDUAL)) == len(bottom.points(H.BAND, "polygon")) == judged
    page = tmp_path / "report.html"
    page.write_text(html, encoding="utf-8")
    img = screenshot(page)

    def near(colour, tol=30):  # type: ignore[no-untyped-def]
        return pixels_near(img, colour, tol)

    # The panels: the expected line marks each upper one, the observable residual each lower one.
    upper = _bands(np.flatnonzero(near(H.EXPECTED).sum(axis=1) > 50))
    lower = _bands(np.flatnonzero(near(H.RESIDUAL).sum(axis=1) > 20))
    assert len(upper) == len(lower) == len(chans), (upper, lower)
    measured, band = near(H.MEASURED), near(_blend(H.BAND, 0.35), 10) | near(_blend(H.BAND, 0.35 * 0.65), 40)
    shaded = near(_blend(H.FINDING, 0.35), 12)
    for i, ((u0, u1), (l0, l1)) in enumerate(zip(upper, lower, strict=True)):
        assert u1 - u0 > 100 and u1 < l0 and l1 - l0 > 50  # a tall upper panel, the residual's below it
        assert measured[u0:u1].sum() > 500  # the measured line beside the expected one
        assert band[l0:l1].sum() > 2000  # the trust band behind the residual
        assert (shaded[u0 : l1 + 1].sum() > 20_000) == (i == 0)  # the drift finding, on its channel only
    # The lines run across the page's width, for the whole trial.
    cols = np.flatnonzero(near(H.EXPECTED).any(axis=0))
    assert cols[0] < 120 and cols[-1] > 1250
