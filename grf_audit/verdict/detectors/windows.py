"""The detectors' time grid and run helpers: fixed windows from a channel's first frame, runs of flags, and
per-window medians, computed without temporaries of the trial's length where one would do."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import I64
from grf_audit.verdict.residuals import FRAME_BLOCK

WINDOW_S = 0.5  # the windows every window-by-window judgement uses (offsets, stuck readings, noise, leaks)


def windows(t_ns: I64) -> NDArray[np.int32]:
    """Window index of every frame (fixed WINDOW_S windows from the first frame)."""
    return bins(t_ns, int(WINDOW_S * 1e9))


def bins(t_ns: I64, width_ns: int, block: int = FRAME_BLOCK) -> NDArray[np.int32]:
    """Index of every frame's bin of ``width_ns`` from the first frame: int32 (a trial of 0.5 s windows would
    need 34 years to overflow it), computed ``block`` frames at a time (no int64 temporaries of the trial's
    length)."""
    out = np.empty(t_ns.shape, dtype=np.int32)
    t0 = t_ns[0] if t_ns.size else 0
    for a in range(0, t_ns.size, block):
        out[a : a + block] = (t_ns[a : a + block] - t0) // width_ns
    return out


def median_step(t_ns: I64) -> float:
    """The timeline's median frame period, ns."""
    return float(np.median(np.diff(t_ns)))


def runs(flags: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of ``flags``."""
    f = np.asarray(flags, dtype=bool)
    if f.size == 0:
        return []
    # Edges from neighbouring flags (one byte a frame; a difference of int8 flags padded with ints was two
    # int64 arrays of the trial's length).
    starts = np.flatnonzero(f[1:] & ~f[:-1]) + 1
    ends = np.flatnonzero(f[:-1] & ~f[1:]) + 1
    if f[0]:
        starts = np.concatenate([np.zeros(1, dtype=starts.dtype), starts])
    if f[-1]:
        ends = np.concatenate([ends, np.full(1, f.size, dtype=ends.dtype)])
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def bridge(flags: NDArray[np.bool_], max_gap_s: float, evidence: NDArray[np.bool_]) -> None:
    """Set, in place, the gaps of at most ``max_gap_s`` between runs of window ``flags`` that hold no
    ``evidence`` (a window clearly without the fault): one fault split by windows that say nothing is one run."""
    rs = runs(flags)
    for (_, a1), (b0, _) in zip(rs[:-1], rs[1:], strict=True):
        if (b0 - a1) * WINDOW_S <= max_gap_s and not evidence[a1:b0].any():
            flags[a1:b0] = True


def window_span(win: NDArray[np.int32], w0: int, w1: int) -> tuple[int, int]:
    """First and last frame of windows [w0, w1) (``win`` ascending; the trial has frames past w0 and before
    w1)."""
    # Bounds of win's own type: a Python int would have the search cast all of win to int64 first.
    bounds = np.array([w0, w1], dtype=win.dtype)
    a, b = np.searchsorted(win, bounds, side="left")
    return int(a), int(b) - 1


def grouped_median(
    x: NDArray[np.float64],
    groups: NDArray[np.integer],
    n_groups: int,
    min_count: int,
    block: int = FRAME_BLOCK,
) -> NDArray[np.float64]:
    """Median of ``x`` (finite) per group index in [0, n_groups) (``groups`` ascending, as windows of frames in
    time order are), NaN where fewer than ``min_count``; the same numbers as ``np.median`` group by group.

    Many groups at once: one row per group (padded with +inf, which sorts last), sorted along the rows; whole
    groups of about ``block`` values at a time, so that the padded rows stay that small.
    """
    out = np.full(n_groups, np.nan)
    if x.size == 0:
        return out
    counts = np.bincount(groups, minlength=n_groups)
    ends = np.cumsum(counts)
    starts = ends - counts
    g0 = 0
    while g0 < n_groups:
        g1 = min(n_groups, max(g0 + 1, int(np.searchsorted(ends, starts[g0] + block, side="right"))))
        c = counts[g0:g1]
        f0, f1 = int(starts[g0]), int(ends[g1 - 1])
        ok = np.flatnonzero(c >= max(min_count, 1))
        if ok.size:
            g = groups[f0:f1] - g0
            rows = np.full((g1 - g0, int(c.max())), np.inf)
            rows[g, np.arange(f1 - f0) - (starts[g0:g1] - f0)[g]] = x[f0:f1]
            rows.sort(axis=1)
            out[g0 + ok] = 0.5 * (rows[ok, (c[ok] - 1) // 2] + rows[ok, c[ok] // 2])
        g0 = g1
    return out
