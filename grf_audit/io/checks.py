"""Checks of one decoded stream's timing and values: what an audit works around and must report.

A recording that has holes, NaNs or a confused clock is still audited: these checks list each problem as a
``StreamIssue`` (topic, kind, time span, one line) for the report, and the reader then keeps only what the
estimator can use (sorted, finite reference samples). Two clocks are compared: the header stamp (when the
sample was measured, by the robot) and the log time (when the recorder wrote it).

- gap: consecutive stamps more than ``GAP_PERIODS`` median periods apart (the aligner's own limit, beyond
  which it leaves the frames NaN rather than interpolate);
- duplicate_stamps / non_monotonic: equal stamps, or stamps going backwards in the order of recording;
- clock_jump: the stamp-minus-log-time offset steps by more than ``CLOCK_JUMP_NS`` (the robot's clock was
  reset or resynchronised); transport latency jitters by milliseconds, not by this;
- out_of_order: log times going backwards in the file (a recorder that wrote late messages late);
- started_late / stopped_early: the stream's log times cover less of the log than the other streams, by more
  than ``EDGE_PERIODS`` of its periods and at least ``EDGE_MIN_NS``;
- non_finite: samples with NaN or infinite values.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import I64, StreamIssue

GAP_PERIODS = (
    3.0  # same as grf_audit.estimate.align.MAX_GAP_PERIODS: what the aligner treats as an interruption
)
CLOCK_JUMP_NS = 100_000_000  # 0.1 s step of (stamp - log time)
EDGE_PERIODS = 10.0
EDGE_MIN_NS = 50_000_000  # 50 ms
MAX_LISTED = 20  # per topic and kind: further occurrences are summed up in one last issue


def median_period_ns(t_sorted: I64) -> float:
    dt = np.diff(t_sorted)
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else 0.0


CHUNK_ROWS = 1 << 18

# read(a, b): the stamps, log times and per-field bad flags (True: NaN or infinite) of samples [a, b), in the
# order the messages were recorded.
ChunkReader = Callable[[int, int], tuple[I64, I64, dict[str, NDArray[np.bool_]]]]


def check_stream(
    topic: str,
    n: int,
    read: ChunkReader,
    read_sorted: Callable[[int, int], I64],
    log_span_ns: tuple[int, int],
    chunk: int = CHUNK_ROWS,
) -> list[StreamIssue]:
    """Every issue of one stream of ``n`` samples, read ``chunk`` samples at a time, so that memory does not
    grow with the log: ``read`` gives them in recording order, ``read_sorted(a, b)`` the stamps sorted (the
    gaps, repeats and the median period are those of the sorted stamps). ``log_span_ns`` is the log's first
    and last log time over the audit's streams. Every check is a scan with one sample of overlap between
    chunks, and the median period is selected exactly from histograms of the stamp steps, so the issues do
    not depend on ``chunk``."""
    if n == 0:
        return []
    chunk = max(chunk, 2)
    non_finite, jumps, gaps = _Capped(), _Capped(), _Capped()
    fields: list[str] = []  # every flagged field, in the order ``read`` gives them
    bad_fields: set[str] = set()
    open_run: tuple[int, int, int] | None = None  # (first sample, lowest, highest stamp) of a run going on
    back, late, dup = _Span(), _Span(), _Span()
    first_log, last_log = 0, 0
    for a0, b in _overlapping(n, chunk):
        stamp, log, flags = read(a0, b)

        # Runs of bad samples, over the samples this chunk owns (the overlap one is the previous chunk's).
        own = 0 if a0 == 0 else 1
        a = a0 + own
        bad = np.zeros(b - a, dtype=bool)
        for name, f in flags.items():
            if name not in fields:
                fields.append(name)
            if f[own:].any():
                bad_fields.add(name)
                bad |= f[own:]
        edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        starts, ends = np.flatnonzero(edges == 1).tolist(), (np.flatnonzero(edges == -1) - 1).tolist()
        if open_run is not None and not (bad.size and bad[0]):
            non_finite.add(open_run[1], open_run[2], (open_run[0], a - 1))
            open_run = None
        for s, e in zip(starts, ends, strict=True):
            run = stamp[own + s : own + e + 1]
            first, lo, hi = a + s, int(run.min()), int(run.max())
            if s == 0 and open_run is not None:
                first, lo, hi = open_run[0], min(lo, open_run[1]), max(hi, open_run[2])
            if a + e == b - 1 and b < n:  # reaches the end of the chunk: may go on in the next one
                open_run = (first, lo, hi)
            else:
                open_run = None
                non_finite.add(lo, hi, (first, a + e))

        # Clock jumps: steps of the stamp - log time offset; stamps going backwards in recording order (a
        # clock jump back is already reported as such); log times going backwards.
        step = np.diff(stamp - log)
        jump = np.abs(step) > CLOCK_JUMP_NS
        for j in np.flatnonzero(jump).tolist():
            jumps.add(int(log[j]), int(log[j + 1]), step[j])
        at = np.flatnonzero((np.diff(stamp) < 0) & ~jump)
        back.add(at.size, stamp[at], stamp[at])
        at = np.flatnonzero(np.diff(log) < 0)
        late.add(at.size, log[at + 1], log[at])
        lmin, lmax = int(log.min()), int(log.max())
        first_log = lmin if a0 == 0 else min(first_log, lmin)
        last_log = lmax if a0 == 0 else max(last_log, lmax)

    steps = _StepStats()
    for a0, b in _overlapping(n, chunk):
        t = read_sorted(a0, b)
        d = np.diff(t)
        steps.add(d)
        z = np.flatnonzero(d == 0)
        dup.add(z.size, t[z], t[z])
    period = steps.median(lambda: (np.diff(read_sorted(a0, b)) for a0, b in _overlapping(n, chunk)))
    if period > 0:
        for a0, b in _overlapping(n, chunk):
            t = read_sorted(a0, b)
            dt = np.diff(t)
            for j in np.flatnonzero(dt > GAP_PERIODS * period).tolist():
                gaps.add(int(t[j]), int(t[j + 1]), dt[j])

    listed = ", ".join(f for f in fields if f in bad_fields)
    issues = non_finite.issues(
        topic, "non_finite", lambda r: f"{r[1] - r[0] + 1} sample(s) with NaN or infinite values in {listed}"
    )
    issues += jumps.issues(
        topic, "clock_jump", lambda s: f"header stamps jump by {s * 1e-9:+.3f} s against the log time"
    )
    for span, kind, detail in (
        (
            back,
            "non_monotonic",
            "stamp(s) earlier than the one recorded before them (samples re-sorted by stamp)",
        ),
        (dup, "duplicate_stamps", "sample(s) with the stamp of another (the last one recorded is used)"),
        (late, "out_of_order", "message(s) recorded after later ones (log times go backwards)"),
    ):
        if span.count:
            issues.append(StreamIssue(topic, kind, span.lo, span.hi, f"{span.count} {detail}"))
    issues += gaps.issues(
        topic,
        "gap",
        lambda g: f"no sample for {g * 1e-9:.3f} s ({g / period:.0f} periods of {period * 1e-6:.3g} ms)",
    )
    return issues + _coverage(topic, first_log, last_log, period, log_span_ns)


class _Capped:
    """What ``_capped`` keeps of a kind's issues, gathered one occurrence at a time: the first MAX_LISTED,
    the number of them, and the end of the last one."""

    def __init__(self) -> None:
        self.first: list[tuple[int, int, Any]] = []  # start, end, what the detail is made from
        self.count = 0
        self.last_end = 0

    def add(self, start: int, end: int, what: Any) -> None:
        if len(self.first) < MAX_LISTED:
            self.first.append((start, end, what))
        self.count += 1
        self.last_end = end

    def issues(self, topic: str, kind: str, detail: Callable[[Any], str]) -> list[StreamIssue]:
        listed = [StreamIssue(topic, kind, a, b, detail(w)) for a, b, w in self.first[: MAX_LISTED - 1]]
        if self.count <= MAX_LISTED:
            return listed + [
                StreamIssue(topic, kind, a, b, detail(w)) for a, b, w in self.first[MAX_LISTED - 1 :]
            ]
        rest = self.count - (MAX_LISTED - 1)
        start = self.first[MAX_LISTED - 1][0]
        return listed + [
            StreamIssue(topic, kind, start, self.last_end, f"{rest} more {kind.replace('_', ' ')} events")
        ]


def _overlapping(n: int, chunk: int) -> Iterator[tuple[int, int]]:
    """[a, b) ranges covering [0, n), each after the first starting one sample before the previous end, so
    that every pair of consecutive samples lies in exactly one range."""
    a = 0
    while True:
        b = min(n, a + chunk)
        yield max(a - 1, 0), b
        if b >= n:
            return
        a = b


class _Span:
    """How many occurrences of a kind of issue, and the lowest and highest of their stamps."""

    def __init__(self) -> None:
        self.count, self.lo, self.hi = 0, 0, 0

    def add(self, count: int, lows: I64, highs: I64) -> None:
        if count:
            lo, hi = int(lows.min()), int(highs.max())
            self.lo = lo if self.count == 0 else min(self.lo, lo)
            self.hi = hi if self.count == 0 else max(self.hi, hi)
            self.count += count


def _coverage(
    topic: str, first: int, last: int, period: float, log_span_ns: tuple[int, int]
) -> list[StreamIssue]:
    issues = []
    edge = max(EDGE_PERIODS * period, EDGE_MIN_NS)
    if first - log_span_ns[0] > edge:
        issues.append(
            StreamIssue(
                topic,
                "started_late",
                log_span_ns[0],
                first,
                f"first message {(first - log_span_ns[0]) * 1e-9:.3f} s after the log starts",
            )
        )
    if log_span_ns[1] - last > edge:
        issues.append(
            StreamIssue(
                topic,
                "stopped_early",
                last,
                log_span_ns[1],
                f"last message {(log_span_ns[1] - last) * 1e-9:.3f} s before the log ends",
            )
        )
    return issues


class _StepStats:
    """The positive steps between consecutive stamps, summed up chunk by chunk, and their exact median."""

    def __init__(self) -> None:
        self.count = 0
        self.lo = 0
        self.hi = 0

    def add(self, d: I64) -> None:
        p = d[d > 0]
        if p.size:
            lo, hi = int(p.min()), int(p.max())
            self.lo = lo if self.count == 0 else min(self.lo, lo)
            self.hi = hi if self.count == 0 else max(self.hi, hi)
            self.count += p.size

    def median(self, chunks: Callable[[], Iterator[I64]]) -> float:
        """``median_period_ns`` of the stream: np.median of the positive steps, which ``chunks()`` yields
        again (as arrays of steps, non-positive ones included) for each pass of the selection."""
        m = self.count
        if m == 0:
            return 0.0
        lo_rank, hi_rank = (m - 1) // 2, m // 2
        a = self._select(chunks, lo_rank)
        b = a if hi_rank == lo_rank else self._next(chunks, a, hi_rank)
        # np.median: the mean of the middle one or two, as np.mean takes it (float64 sum, then divided).
        if hi_rank == lo_rank:
            return float(np.float64(a) / 1.0)
        return float((np.float64(a) + np.float64(b)) / 2.0)

    def _positive(self, chunks: Callable[[], Iterator[I64]]) -> Iterator[I64]:
        for d in chunks():
            p = d[d > 0]
            if p.size:
                yield p - self.lo  # in [0, hi - lo]

    def _select(self, chunks: Callable[[], Iterator[I64]], rank: int) -> int:
        """The value of the given rank (0: the smallest) among the positive steps: one counting pass when
        they span less than 2**20, else radix selection on (step - smallest), 16 bits a pass, highest
        first."""
        span = self.hi - self.lo
        if span < 1 << 20:
            counts = np.zeros(span + 1, dtype=np.int64)
            for p in self._positive(chunks):
                counts += np.bincount(p, minlength=span + 1)
            return self.lo + int(np.searchsorted(np.cumsum(counts), rank, side="right"))
        prefix, above = 0, span.bit_length()  # the bits above ``above`` are ``prefix``
        while above > 0:
            shift = max(above - 16, 0)
            width = above - shift
            counts = np.zeros(1 << width, dtype=np.int64)
            for p in self._positive(chunks):
                p = p[(p >> above) == prefix]
                counts += np.bincount((p >> shift) & ((1 << width) - 1), minlength=1 << width)
            cum = np.cumsum(counts)
            digit = int(np.searchsorted(cum, rank, side="right"))
            rank -= int(cum[digit - 1]) if digit else 0
            prefix, above = (prefix << width) | digit, shift
        return self.lo + prefix

    def _next(self, chunks: Callable[[], Iterator[I64]], a: int, rank: int) -> int:
        """The value of ``rank`` given that of ``rank - 1`` is ``a``: ``a`` again if enough steps equal it,
        else the smallest step above it."""
        at_most, above = 0, None
        for p in self._positive(chunks):
            v = p + self.lo
            at_most += int((v <= a).sum())
            bigger = v[v > a]
            if bigger.size:
                m = int(bigger.min())
                above = m if above is None else min(above, m)
        if at_most > rank or above is None:
            return a
        return above
