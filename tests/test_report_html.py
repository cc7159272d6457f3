"""report.html: self-contained, escaped, one plot per finding."""

import numpy as np

from grf_audit.report.build import build_report
from grf_audit.report.html import render_html
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config
from grf_audit.types import TrialLog
from grf_audit.verdict.findings import Finding
from grf_audit.verdict.residuals import ChannelResidual


def test_html_is_self_contained_and_escaped():
    doc = suralp.config_document()
    doc["ft_sensors"][1]["topic"] = "/ft/<script>alert(1)</script>"
    cfg = parse_config(doc, suralp.urdf(), "robot<b>.json")
    log = TrialLog("trial<img src=x>.mcap", 0, 5_000_000_000, (), None, None)
    f = Finding("ft_right", "fz", "bias", 1.0, None, 90.0, "N", 1.0, "offset <b>90</b>")
    report = build_report(
        log, cfg, 114.0, "centroidal", np.zeros(10, np.int8), 0, [f], {"ft_left", "ft_right"}
    )
    t_ns = np.arange(5000, dtype=np.int64) * 1_000_000
    e = 500 + 100 * np.sin(t_ns * 1e-9)
    ch = ChannelResidual(
        "ft_right",
        "force_torque",
        "fz",
        "N",
        t_ns,
        e + 90,
        e,
        np.full(5000, 90.0),
        np.ones(5000, bool),
        np.zeros(5000, bool),
        1118.0,
    )
    html = render_html(report, [ch])
    assert "<script>" not in html and "&lt;script&gt;" in html
    assert "<img src=x>" not in html and "<b>90</b>" not in html
    assert html.count("data:image/png;base64,") == 1
    assert "http://" not in html and "https://" not in html
    assert "Faulty:" in html and "ft_right" in html
