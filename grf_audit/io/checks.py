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

import numpy as np

from ..types import F64, I64, StreamIssue

GAP_PERIODS = 3.0  # same as grf_audit.align.MAX_GAP_PERIODS: what the aligner treats as an interruption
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
    first, last = int(log_ns.min()), int(log_ns.max())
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
