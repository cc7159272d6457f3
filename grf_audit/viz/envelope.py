"""A long time series as a min/max envelope: per bin of frames its minimum and maximum, in the order they
occur, so that a plot of a few thousand points keeps every spike at its height and every gap longer than a
bin. Used by the Rerun recording (``grf_audit.viz.rerun``) and the report's plots (``grf_audit.report.html``);
NumPy only."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import I64


def envelope_bin_frames(n: int, max_rows: int) -> int:
    """Frames per bin so that ``n`` frames make at most ``max_rows`` rows (two per bin); 1: every frame."""
    return 1 if n <= max_rows else math.ceil(2 * n / max_rows)


def envelope_rows(t: I64, bin_frames: int) -> tuple[I64, NDArray[np.bool_]]:
    """Times of the envelope's rows (each bin's first and last frame) and which of the 2 per bin are kept (a
    bin whose first and last frame share a time gives one row: two values at one time would be aggregated)."""
    starts = np.arange(0, t.size, bin_frames)
    ends = np.minimum(starts + bin_frames - 1, t.size - 1)
    times = np.column_stack((t[starts], t[ends])).reshape(-1)
    keep = np.ones(times.size, dtype=bool)
    keep[1::2] = t[ends] != t[starts]
    return times[keep], keep


def min_max_envelope(values: NDArray[np.floating], bin_frames: int) -> NDArray[np.floating]:
    """Per bin of ``bin_frames`` frames of ``values`` (n,): the bin's minimum and maximum in the order they
    occur, two per bin, so that a spike keeps its exact height and lands in its bin; NaN where the whole bin is
    NaN (a gap shorter than a bin is bridged). Rows as :func:`envelope_rows` times them, before ``keep``."""
    v = np.asarray(values)
    full = v.size // bin_frames * bin_frames
    parts = [_bins_envelope(v[:full].reshape(-1, bin_frames))]  # a view: no copy of a long column
    if full < v.size:
        tail = np.full((1, bin_frames), np.nan, dtype=v.dtype)
        tail[0, : v.size - full] = v[full:]
        parts.append(_bins_envelope(tail))
    return np.concatenate(parts).reshape(-1)


def _bins_envelope(bins: NDArray[np.floating]) -> NDArray[np.floating]:
    """(bins, 2): first and second extreme of each row of ``bins``, NaN ignored unless the row is all NaN."""
    i_lo, i_hi = bins.argmin(axis=1), bins.argmax(axis=1)  # the first NaN's index where a bin has one
    rows = np.arange(bins.shape[0])
    with_nan = np.flatnonzero(np.isnan(bins[rows, i_lo]))  # the rare bins with a gap: NaN-aware, slower
    if with_nan.size:
        sub = bins[with_nan]
        finite = np.isfinite(sub)
        i_lo[with_nan] = np.where(finite, sub, np.inf).argmin(axis=1)  # all NaN: index 0, a NaN
        i_hi[with_nan] = np.where(finite, sub, -np.inf).argmax(axis=1)
    lo, hi = bins[rows, i_lo], bins[rows, i_hi]
    min_first = i_lo <= i_hi
    return np.column_stack((np.where(min_first, lo, hi), np.where(min_first, hi, lo)))
