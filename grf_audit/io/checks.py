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

from grf_audit.types import F64, I64, StreamIssue

GAP_PERIODS = (
    3.0  # same as grf_audit.estimate.align.MAX_GAP_PERIODS: what the aligner treats as an interruption
)
CLOCK_JUMP_NS = 100_000_000  # 0.1 s step of (stamp - log time)
EDGE_PERIODS = 10.0
EDGE_MIN_NS = 50_000_000  # 50 ms
MAX_LISTED = 20  # per topic and kind: further occurrences are summed up in one last issue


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


def median_period_ns(t_sorted: I64) -> float:
    dt = np.diff(t_sorted)
    dt = dt[dt > 0]
    return float(np.median(dt)) if dt.size else 0.0


def check_stream(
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


# --- the same checks over a stream read a chunk at a time ---------------------------------------------------
#
# A spilled stream is checked without holding it: when its stamps never decrease in recording order (nearly
# always), sorting it changes nothing, every check is a scan with one sample of overlap between chunks, and
# the median period is selected exactly from histograms of the stamp steps. The issues are those
# ``check_stream`` gives, to the bit (tests/test_spill_chunked.py compares them on random streams).

CHUNK_ROWS = 1 << 18

# read(a, b): the stamps, log times and per-field bad flags (True: NaN or infinite) of samples [a, b).
ChunkReader = Callable[[int, int], tuple[I64, I64, dict[str, NDArray[np.bool_]]]]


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


def check_stream_chunked(
    topic: str, n: int, read: ChunkReader, log_span_ns: tuple[int, int], chunk: int = CHUNK_ROWS
) -> list[StreamIssue] | None:
    """``check_stream`` of a stream of ``n`` samples read a chunk at a time, or None when its stamps decrease
    somewhere in recording order (only a sort of the whole stream answers then)."""
    if n == 0:
        return []
    chunk = max(chunk, 2)
    steps = _StepStats()
    non_finite, jumps, gaps = _Capped(), _Capped(), _Capped()
    fields: list[str] = []  # every flagged field, in the order ``read`` gives them
    bad_fields: set[str] = set()
    open_run: tuple[int, int] | None = None  # (first sample, its stamp) of a run going on past the chunk
    dup_count, dup_lo, dup_hi = 0, 0, 0
    late_count, late_lo, late_hi = 0, 0, 0
    first_log, last_log = 0, 0
    for a0, b in _overlapping(n, chunk):
        stamp, log, flags = read(a0, b)
        d = np.diff(stamp)
        if (d < 0).any():
            return None
        steps.add(d)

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
            non_finite.add(open_run[1], int(stamp[0]), (open_run[0], a - 1))  # stamp[0]: sample a - 1
            open_run = None
        for s, e in zip(starts, ends, strict=True):
            if s == 0 and open_run is not None:
                first, first_ns = open_run
            else:
                first, first_ns = a + s, int(stamp[own + s])
            if a + e == b - 1 and b < n:  # reaches the end of the chunk: may go on in the next one
                open_run = (first, first_ns)
            else:
                open_run = None
                non_finite.add(first_ns, int(stamp[own + e]), (first, a + e))

        step = np.diff(stamp - log)
        for k in np.flatnonzero(np.abs(step) > CLOCK_JUMP_NS).tolist():
            jumps.add(int(log[k]), int(log[k + 1]), step[k])
        z = np.flatnonzero(d == 0)
        if z.size:
            dup_lo = int(stamp[z[0]]) if dup_count == 0 else dup_lo  # stamps never decrease: first, last
            dup_hi = int(stamp[z[-1]])
            dup_count += z.size
        late = np.flatnonzero(np.diff(log) < 0)
        if late.size:
            lo, hi = int(log[late + 1].min()), int(log[late].max())
            late_lo = lo if late_count == 0 else min(late_lo, lo)
            late_hi = hi if late_count == 0 else max(late_hi, hi)
            late_count += late.size
        lmin, lmax = int(log.min()), int(log.max())
        first_log = lmin if a0 == 0 else min(first_log, lmin)
        last_log = lmax if a0 == 0 else max(last_log, lmax)

    period = steps.median(lambda: (np.diff(read(a0, b)[0]) for a0, b in _overlapping(n, chunk)))
    if period > 0:
        for a0, b in _overlapping(n, chunk):
            t = read(a0, b)[0]
            dt = np.diff(t)
            for k in np.flatnonzero(dt > GAP_PERIODS * period).tolist():
                gaps.add(int(t[k]), int(t[k + 1]), dt[k])

    listed = ", ".join(f for f in fields if f in bad_fields)
    issues = non_finite.issues(
        topic, "non_finite", lambda r: f"{r[1] - r[0] + 1} sample(s) with NaN or infinite values in {listed}"
    )
    issues += jumps.issues(
        topic, "clock_jump", lambda s: f"header stamps jump by {s * 1e-9:+.3f} s against the log time"
    )
    if dup_count:
        detail = f"{dup_count} sample(s) with the stamp of another (the last one recorded is used)"
        issues.append(StreamIssue(topic, "duplicate_stamps", dup_lo, dup_hi, detail))
    if late_count:
        detail = f"{late_count} message(s) recorded after later ones (log times go backwards)"
        issues.append(StreamIssue(topic, "out_of_order", late_lo, late_hi, detail))
    issues += gaps.issues(
        topic,
        "gap",
        lambda g: f"no sample for {g * 1e-9:.3f} s ({g / period:.0f} periods of {period * 1e-6:.3g} ms)",
    )
    return issues + _coverage(topic, first_log, last_log, period, log_span_ns)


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
