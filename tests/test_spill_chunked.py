"""The spilled log's chunked checks and index are those of the whole stream in memory, to the bit.

``SpilledLog`` checks and indexes a stream whose stamps never decrease a chunk at a time
(``checks.check_stream_chunked``), so that memory does not grow with the log; these tests hold it to
``checks.check_stream`` and to the in-memory index on random streams built to hit every check, every chunk
boundary case and both ways of selecting the median period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_trial import standing_recording

from grf_audit.io import checks, spill
from grf_audit.io.checks import MAX_LISTED, check_stream, check_stream_chunked, median_period_ns
from grf_audit.io.mcap_writer import sensor_channels, write_mcap
from grf_audit.io.reader import spill_log
from grf_audit.sim.sensors import apply_sensor_models

SPAN = (0, 10**12)


def _random_stream(rng: np.random.Generator, n: int, wide_steps: bool) -> tuple:
    """Non-decreasing stamps with gaps and repeats, log times with jumps and late messages, bad flags in
    more than MAX_LISTED runs (some at chunk edges)."""
    period = int(rng.choice([1_000_000, 2_500_000, 10_000_000]))
    steps = np.full(n - 1, period, dtype=np.int64)
    steps += rng.integers(-period // 50, period // 50 + 1, n - 1)
    steps[rng.random(n - 1) < 0.03] = 0  # duplicate stamps
    steps[rng.random(n - 1) < 0.01] *= int(rng.integers(4, 30))  # gaps
    if wide_steps:  # steps spanning more than 2**20 ns: the radix selection of the median
        steps[rng.random(n - 1) < 0.4] += int(rng.integers(1 << 21, 1 << 40))
    stamp = np.concatenate([[int(rng.integers(0, 10**15))], steps]).cumsum()
    log = stamp + int(rng.integers(-(10**6), 10**6)) + rng.integers(0, 300_000, n)
    for k in rng.integers(1, n, 3):  # clock jumps of the header stamps against the log time
        log[k:] -= int(rng.choice([-1, 1]) * rng.integers(200_000_000, 2_000_000_000))
    late = rng.integers(1, n, 4)
    log[late] -= 50_000_000  # recorded late
    flags = {}
    for name in ("force", "torque", "orientation"):
        b = np.zeros(n, dtype=bool)
        for _ in range(int(rng.integers(0, 20))):
            a = int(rng.integers(0, n))
            b[a : a + int(rng.integers(1, 6))] = True
        flags[name] = b
    return stamp, log, flags


def _reader(stamp, log, flags):
    def read(a: int, b: int):
        return stamp[a:b].copy(), log[a:b].copy(), {k: v[a:b].copy() for k, v in flags.items()}

    return read


@pytest.mark.parametrize("seed", range(24))
def test_chunked_checks_equal_whole_stream_checks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 200 if seed % 4 == 0 else 1500))
    stamp, log, flags = _random_stream(rng, n, wide_steps=seed % 3 == 0)
    span = (int(log.min()) - int(rng.integers(0, 10**9)), int(log.max()) + int(rng.integers(0, 10**9)))
    values = {k: np.where(b, np.nan, 0.0) for k, b in flags.items()}
    whole = check_stream("/t", stamp, log, values, span)
    smallest = 2 if n < 200 else 11
    for chunk in (smallest, 17, int(rng.integers(2, n + 2)), n + 5):
        assert check_stream_chunked("/t", n, _reader(stamp, log, flags), span, chunk) == whole, chunk


def test_capped_kinds_and_runs_across_chunks() -> None:
    """More than MAX_LISTED runs, gaps and jumps, runs running over chunk boundaries and to the end."""
    n = 400
    stamp = np.arange(n, dtype=np.int64) * 1_000_000
    extra = np.zeros(n, dtype=np.int64)
    extra[100::10] = 50_000_000  # 30 gaps
    stamp += np.cumsum(extra)
    log = stamp.copy()
    log[::7] += 300_000_000  # clock jumps
    bad = np.zeros(n, dtype=bool)
    bad[5:9] = True  # over the boundary of 6-sample chunks
    bad[11:13] = True
    bad[20::4] = True
    bad[-3:] = True  # to the end
    flags = {"a": bad, "b": np.roll(bad, 1) & False}
    whole = check_stream("/t", stamp, log, {k: np.where(v, np.nan, 0.0) for k, v in flags.items()}, SPAN)
    kinds = [i.kind for i in whole]
    assert kinds.count("non_finite") == MAX_LISTED and kinds.count("gap") == MAX_LISTED
    assert kinds.count("clock_jump") == MAX_LISTED
    for chunk in (2, 6, 7, 64, 1000):
        assert check_stream_chunked("/t", n, _reader(stamp, log, flags), SPAN, chunk) == whole


def test_decreasing_stamps_are_left_to_the_whole_stream() -> None:
    stamp = np.arange(100, dtype=np.int64) * 1000
    stamp[[60, 61]] = stamp[[61, 60]]
    read = _reader(stamp, stamp.copy(), {})
    for chunk in (2, 10, 61, 200):
        assert check_stream_chunked("/t", 100, read, SPAN, chunk) is None


@pytest.mark.parametrize("seed", range(18))
def test_median_period_is_numpys(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(2, 2000))
    kind = seed % 3
    if kind == 0:  # narrow: counted in one pass
        steps = rng.integers(0, 5000, n - 1)
    elif kind == 1:  # wide: radix selection, values past 2**53 (rounded when averaged)
        steps = rng.integers(0, 1 << 62, n - 1) // n
    else:  # few distinct values, many ties at the middle
        steps = rng.choice([0, 7, 7, 7, 1 << 30, 5 << 40], n - 1)
    t = np.concatenate([[0], np.cumsum(steps)]).astype(np.int64)
    read = _reader(t, t.copy(), {})
    expected = median_period_ns(t)
    for chunk in (7, n + 1):
        issues = check_stream_chunked("/t", n, read, SPAN, chunk)
        assert issues is not None
        stats = checks._StepStats()
        for a0, b in checks._overlapping(n, chunk):
            stats.add(np.diff(t[a0:b]))
        got = stats.median(lambda chunk=chunk: (np.diff(t[a0:b]) for a0, b in checks._overlapping(n, chunk)))
        assert got == expected and type(got) is type(expected)


def _spilled_files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*.bin"))}


def test_spilled_log_chunked_equals_in_memory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A log with NaN runs, an IMU without orientation in places, a joint never reported: the same
    files (columns, order, sorted stamps, keep lists) and issues either way."""
    streams = apply_sensor_models(standing_recording(1.5), np.random.default_rng(3))
    chans = sensor_channels(streams)
    for c in chans:
        for name, v in c.values.items():
            if v.dtype.kind == "f" and v.ndim >= 1 and name != "orientation_covariance":
                v = v.copy()
                v[100:104] = np.nan
                v[[300, 900]] = np.inf
                c.values[name] = v
    path = tmp_path / "t.mcap"
    write_mcap(path, chans, {})
    monkeypatch.setattr(spill, "CHUNK_ROWS", 97)
    monkeypatch.setattr(checks, "CHUNK_ROWS", 97)
    chunked = spill_log(path, tmp_path / "chunked")
    with monkeypatch.context() as m:
        m.setattr(spill, "check_stream_chunked", lambda *args, **kw: None)
        whole = spill_log(path, tmp_path / "whole")
    assert chunked.issues == whole.issues and any(i.kind == "non_finite" for i in whole.issues)
    assert _spilled_files(tmp_path / "chunked") == _spilled_files(tmp_path / "whole")
    assert any(ix.keep is not None for ix in chunked.index.values())
    a, b = chunked.window(), whole.window()
    assert a.imu is not None and b.imu is not None
    assert np.array_equal(a.imu.t_ns, b.imu.t_ns)
    assert a.imu.angular_velocity_imu.tobytes() == b.imu.angular_velocity_imu.tobytes()


@pytest.mark.parametrize("seed", range(6))
def test_radix_selection_finds_every_rank(seed: int) -> None:
    """Steps spanning 52 bits whose digits, at the positions the selection takes them (bits 36-51, 20-35,
    4-19, 0-3), are small: ranks fall in the first buckets at every level."""
    rng = np.random.default_rng(500 + seed)
    d = rng.integers(0, 4, (80, 4))
    d[0, 0], d[1] = 0x8000, 0  # the largest step sets bit 51 above the smallest
    steps = (d[:, 0] << 36) | (d[:, 1] << 20) | (d[:, 2] << 4) | d[:, 3]
    steps = steps.astype(np.int64) + 1 + int(rng.integers(0, 1000))
    stats = checks._StepStats()
    stats.add(steps)
    assert (stats.hi - stats.lo).bit_length() == 52
    expected = np.sort(steps)
    for rank in range(steps.size):
        assert stats._select(lambda: iter([steps]), rank) == expected[rank]


def test_windows_are_the_whole_trial_cut_by_stamp(tmp_path: Path) -> None:
    """Windows read as one stretch (rows in recording order) or row by row (IMU samples dropped for NaN):
    each is the whole-trial read restricted to its stamps."""
    streams = apply_sensor_models(standing_recording(1.0), np.random.default_rng(8))
    chans = sensor_channels(streams)
    imu = next(c for c in chans if c.topic == streams.imu.topic)
    gyro = imu.values["angular_velocity.x"].copy()
    gyro[[50, 51, 400]] = np.nan
    imu.values["angular_velocity.x"] = gyro
    path = tmp_path / "w.mcap"
    write_mcap(path, chans, {})
    log = spill_log(path, tmp_path / "s")
    whole = log.window()
    rng = np.random.default_rng(0)
    for _ in range(10):
        lo, hi = sorted(int(x) for x in rng.integers(log.start_ns - 10**8, log.end_ns + 10**8, 2))
        part = log.window(lo, hi)
        for a, b in [
            (part.imu, whole.imu),
            (part.joints, whole.joints),
            *zip(part.wrenches.values(), whole.wrenches.values(), strict=True),
        ]:
            assert a is not None and b is not None
            keep = (b.t_ns >= lo) & (b.t_ns < hi)
            assert np.array_equal(a.t_ns, b.t_ns[keep])
            for name in ("angular_velocity_imu", "position", "force_sensor"):
                if hasattr(a, name):
                    assert getattr(a, name).tobytes() == getattr(b, name)[keep].tobytes()
