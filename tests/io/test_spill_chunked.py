"""The stream checks, read a chunk at a time (``checks.check_stream``) so that memory does not grow with the
log, are those of the whole stream in memory, for any chunk size: they are held here to a plain whole-array
version of the checks on random streams built to hit every check, every chunk boundary case and both ways of
selecting the median period, with stamps that never decrease or that go backwards; and a spilled log's files
and issues do not depend on the chunk size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from synthetic_trial import standing_recording

from grf_audit.io import checks, store
from grf_audit.io.checks import (
    CLOCK_JUMP_NS,
    GAP_PERIODS,
    MAX_LISTED,
    _coverage,
    check_stream,
    median_period_ns,
)
from grf_audit.io.mcap_writer import sensor_channels, write_mcap
from grf_audit.io.reader import spill_log
from grf_audit.sim.sensors import apply_sensor_models
from grf_audit.types import F64, I64, StreamIssue

SPAN = (0, 10**12)


# The checks on whole arrays, as they were written before they were read a chunk at a time.


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) indices of the runs of True in ``mask``."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _capped(issues: list[StreamIssue], topic: str, kind: str) -> list[StreamIssue]:
    if len(issues) <= MAX_LISTED:
        return issues
    rest = issues[MAX_LISTED - 1 :]
    more = StreamIssue(
        topic, kind, rest[0].start_ns, rest[-1].end_ns, f"{len(rest)} more {kind.replace('_', ' ')} events"
    )
    return issues[: MAX_LISTED - 1] + [more]


def _whole_stream_checks(
    topic: str,
    stamp_ns: I64,
    log_ns: I64,
    values: dict[str, F64],
    log_span_ns: tuple[int, int],
) -> list[StreamIssue]:
    """Every issue of one stream. ``stamp_ns`` (the stamps the audit uses), ``log_ns`` and ``values`` (field ->
    (n, c) array) are in the order the messages were recorded; ``log_span_ns`` is the log's first and last
    log time over the audit's streams."""
    issues: list[StreamIssue] = []
    n = int(stamp_ns.shape[0])
    if n == 0:
        return issues
    t = np.sort(stamp_ns)
    period = median_period_ns(t)

    # Values: NaN and inf, per run of consecutive bad samples (recording order).
    bad = np.zeros(n, dtype=bool)
    bad_fields: list[str] = []
    for name, v in values.items():
        b = ~np.isfinite(v).reshape(n, -1).all(axis=1)
        if b.any():
            bad_fields.append(name)
            bad |= b
    runs = _runs(bad)
    issues += _capped(
        [
            StreamIssue(
                topic,
                "non_finite",
                int(stamp_ns[a : b + 1].min()),
                int(stamp_ns[a : b + 1].max()),
                f"{b - a + 1} sample(s) with NaN or infinite values in {', '.join(bad_fields)}",
            )
            for a, b in runs
        ],
        topic,
        "non_finite",
    )

    # Clock jumps: steps of the stamp - log time offset (only meaningful where the two clocks differ).
    offset = stamp_ns - log_ns
    jump = np.abs(np.diff(offset)) > CLOCK_JUMP_NS
    jumps = np.flatnonzero(jump)
    issues += _capped(
        [
            StreamIssue(
                topic,
                "clock_jump",
                int(log_ns[k]),
                int(log_ns[k + 1]),
                f"header stamps jump by {(offset[k + 1] - offset[k]) * 1e-9:+.3f} s against the log time",
            )
            for k in jumps.tolist()
        ],
        topic,
        "clock_jump",
    )

    # Stamps going backwards in recording order (a clock jump back is already reported as such).
    back = np.diff(stamp_ns) < 0
    back &= ~jump
    if back.any():
        k = np.flatnonzero(back)
        issues.append(
            StreamIssue(
                topic,
                "non_monotonic",
                int(stamp_ns[k].min()),
                int(stamp_ns[k].max()),
                f"{k.size} stamp(s) earlier than the one recorded before them (samples re-sorted by stamp)",
            )
        )
    dup = np.diff(t) == 0
    if dup.any():
        k = np.flatnonzero(dup)
        issues.append(
            StreamIssue(
                topic,
                "duplicate_stamps",
                int(t[k].min()),
                int(t[k].max()),
                f"{k.size} sample(s) with the stamp of another (the last one recorded is used)",
            )
        )
    late = np.diff(log_ns) < 0
    if late.any():
        k = np.flatnonzero(late)
        issues.append(
            StreamIssue(
                topic,
                "out_of_order",
                int(log_ns[k + 1].min()),
                int(log_ns[k].max()),
                f"{k.size} message(s) recorded after later ones (log times go backwards)",
            )
        )

    # Gaps in the sorted stamps.
    if period > 0:
        dt = np.diff(t)
        g = np.flatnonzero(dt > GAP_PERIODS * period)
        issues += _capped(
            [
                StreamIssue(
                    topic,
                    "gap",
                    int(t[k]),
                    int(t[k + 1]),
                    f"no sample for {dt[k] * 1e-9:.3f} s ({dt[k] / period:.0f} periods of {period * 1e-6:.3g} ms)",
                )
                for k in g.tolist()
            ],
            topic,
            "gap",
        )

    # Coverage of the log, on the common clock (log times).
    return issues + _coverage(topic, int(log_ns.min()), int(log_ns.max()), period, log_span_ns)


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


def _chunked(n, stamp, log, flags, span, chunk):
    t = np.sort(stamp, kind="stable")
    return check_stream("/t", n, _reader(stamp, log, flags), lambda a, b: t[a:b].copy(), span, chunk)


@pytest.mark.parametrize("seed", range(24))
def test_chunked_checks_equal_whole_stream_checks(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 200 if seed % 4 == 0 else 1500))
    stamp, log, flags = _random_stream(rng, n, wide_steps=seed % 3 == 0)
    if seed % 2:  # some samples recorded out of stamp order
        swap = rng.integers(1, n, 1 + n // 100)
        stamp[swap - 1], stamp[swap] = stamp[swap].copy(), stamp[swap - 1].copy()
    span = (int(log.min()) - int(rng.integers(0, 10**9)), int(log.max()) + int(rng.integers(0, 10**9)))
    values = {k: np.where(b, np.nan, 0.0) for k, b in flags.items()}
    whole = _whole_stream_checks("/t", stamp, log, values, span)
    assert seed % 2 == 0 or any(i.kind == "non_monotonic" for i in whole)
    smallest = 2 if n < 200 else 11
    for chunk in (smallest, 17, int(rng.integers(2, n + 2)), n + 5):
        assert _chunked(n, stamp, log, flags, span, chunk) == whole, chunk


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
    values = {k: np.where(v, np.nan, 0.0) for k, v in flags.items()}
    whole = _whole_stream_checks("/t", stamp, log, values, SPAN)
    kinds = [i.kind for i in whole]
    assert kinds.count("non_finite") == MAX_LISTED and kinds.count("gap") == MAX_LISTED
    assert kinds.count("clock_jump") == MAX_LISTED
    for chunk in (2, 6, 7, 64, 1000):
        assert _chunked(n, stamp, log, flags, SPAN, chunk) == whole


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
    expected = median_period_ns(t)
    for chunk in (7, n + 1):
        stats = checks._StepStats()
        for a0, b in checks._overlapping(n, chunk):
            stats.add(np.diff(t[a0:b]))
        got = stats.median(lambda chunk=chunk: (np.diff(t[a0:b]) for a0, b in checks._overlapping(n, chunk)))
        assert got == expected and type(got) is type(expected)


def _spilled_files(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*.bin"))}


def test_spilled_log_does_not_depend_on_the_chunk_size(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log with NaN runs, an IMU without orientation in places, a joint never reported: the same
    files (columns, order, sorted stamps, keep lists) and issues in small chunks as in one."""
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
    whole = spill_log(path, tmp_path / "whole")
    monkeypatch.setattr(store, "CHUNK_ROWS", 97)
    monkeypatch.setattr(checks, "CHUNK_ROWS", 97)
    chunked = spill_log(path, tmp_path / "chunked")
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
