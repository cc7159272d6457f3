"""Streaming audits: windows partition the trial, and the report does not depend on the window size."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from conftest import shared_path

from grf_audit.audit import run_audit
from grf_audit.stream import plan_windows

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_logs" / "walk_ft_right_bias.mcap"


def test_windows_partition_the_timeline_and_read_their_margins() -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.integers(900_000, 1_100_000, size=20_000)).astype(np.int64)  # ~1 kHz, jittered
    t[5000:] += 2_000_000_000  # a 2 s gap
    plans = plan_windows(t, window_s=1.7, margin_s=0.1)
    kept = np.concatenate([np.arange(*p.keep) for p in plans])
    np.testing.assert_array_equal(kept, np.arange(t.size))  # every frame kept exactly once, in order
    for prev, p in zip(plans[:-1], plans[1:], strict=True):
        # The window reads a margin before and after what it keeps, and starts after the previous
        # one did (its stages go on from frames the previous window committed).
        assert t[p.keep[0]] - p.lo_ns == 100_000_000
        assert p.end >= p.keep[1] and t[p.end - 1] <= p.hi_ns
        assert prev.first <= p.first <= prev.keep[1] <= p.end
    assert plans[0].first == 0 and plans[-1].end == t.size


def _audit(log: Path, out: Path, window_s: float, **kw) -> tuple[bytes, pd.DataFrame]:
    run_audit(log, out, window_s=window_s, **kw)
    return (out / "report.json").read_bytes(), pd.read_parquet(out / "estimates.parquet")


def _assert_same(a: tuple[bytes, pd.DataFrame], b: tuple[bytes, pd.DataFrame]) -> None:
    """The determinism contract: report.json byte for byte, the estimates within 1e-9 relative."""
    assert a[0] == b[0]
    assert list(a[1].columns) == list(b[1].columns) and len(a[1]) == len(b[1])
    for c in a[1].columns:
        x, y = a[1][c].to_numpy(), b[1][c].to_numpy()
        if x.dtype.kind in "bi":
            np.testing.assert_array_equal(x, y, err_msg=c)
        else:  # relative to the column's scale: a force near zero is compared in newtons of the load
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9 * np.nanmax(np.abs(x)), err_msg=c)


def test_report_is_byte_identical_whatever_the_window_size(tmp_path: Path) -> None:
    whole = _audit(SAMPLE, tmp_path / "whole", 600.0)
    for w in (0.2, 3.0):
        _assert_same(whole, _audit(SAMPLE, tmp_path / f"w{w}", w))
    assert b"ft_right" in whole[0]  # the sample's fault is found in every run


def test_icub_report_is_identical_whatever_the_window_size(tmp_path: Path) -> None:
    """The iCub log has no IMU orientation (complementary filter) and jittered 100 Hz stamps."""
    log = shared_path("real_logs", "icub", "icub_walk_12s.mcap")
    shared_path("real_logs", "icub", "iCubGenova04.urdf")
    cfg = REPO / "sample_logs" / "robots" / "icub.json"
    whole = _audit(log, tmp_path / "whole", 600.0, robot_config=cfg)
    _assert_same(whole, _audit(log, tmp_path / "w", 2.3, robot_config=cfg))
