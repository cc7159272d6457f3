"""The detectors' blockwise and compact computations give the numbers of the whole-array ones they replace, to
the bit, whatever the block size (each is an argument)."""

import numpy as np
import pytest

from grf_audit.verdict.detectors.delay import DelayDetector, _segment_lagged_mse
from grf_audit.verdict.detectors.offset import _running_sums
from grf_audit.verdict.detectors.saturation import _most_repeated
from grf_audit.verdict.detectors.windows import grouped_median, runs


def _runs_loop(flags):
    out, start = [], None
    for i, f in enumerate(flags):
        if f and start is None:
            start = i
        if not f and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(flags)))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_runs_are_the_true_runs(seed):
    rng = np.random.default_rng(seed)
    for n in (0, 1, 2, 7, 500):
        flags = rng.random(n) < rng.random()
        assert [(int(a), int(b)) for a, b in runs(flags)] == _runs_loop(flags.tolist())
    assert runs(np.ones(5, bool)) == [(0, 5)] and runs(np.zeros(5, bool)) == []


def test_grouped_median_is_the_same_across_blocks():
    rng = np.random.default_rng(3)
    groups = np.sort(rng.integers(0, 300, 20_000))
    groups[groups == 7] = 8  # an empty group
    x = rng.normal(0, 1, groups.size)
    whole = grouped_median(x, groups, 310, 10)
    for block in (1, 37, 500):  # a group per block, groups cut at block edges, several groups per block
        np.testing.assert_array_equal(grouped_median(x, groups, 310, 10, block=block), whole)
    for g in range(310):
        sel = groups == g
        assert whole[g] == np.median(x[sel]) if sel.sum() >= 10 else np.isnan(whole[g])


def test_most_repeated_is_uniques_most_counted():
    rng = np.random.default_rng(4)
    for _ in range(20):
        v = np.round(rng.normal(0, 3, 3000), 1)  # many repeats, ties among them
        vals, counts = np.unique(v, return_counts=True)
        assert _most_repeated(v.copy()) == (float(vals[np.argmax(counts)]), int(counts.max()))


def test_running_sums_are_cumsums_whatever_the_block():
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1, 5000) * np.exp(rng.normal(0, 3, 5000))  # magnitudes that expose any reordering
    idx = np.sort(rng.choice(x.size, 3000, replace=False))
    for p in (0, 1, 1234, 2999):
        for block in (1, 7, 1 << 16):
            s1, s2 = _running_sums(x, idx, p, block=block)
            np.testing.assert_array_equal(s1, np.cumsum(x[idx])[p:])
            np.testing.assert_array_equal(s2, np.cumsum(x[idx] ** 2)[p:])


@pytest.mark.parametrize("with_nan", [False, True])
def test_lag_search_does_not_depend_on_its_block(with_nan):
    rng = np.random.default_rng(6)
    n = 40_000
    t = np.arange(n) * 1e-3
    expected = 500 + 200 * np.sin(2 * np.pi * t / 0.8) + rng.normal(0, 1, n)
    measured = np.roll(expected, 20) + rng.normal(0, 2, n) + 5.0
    if with_nan:  # some chunks take the NaN-aware sums
        expected[12_345:12_400] = np.nan
    seg = (np.arange(n) // 1000).astype(np.int64)
    idx = np.flatnonzero((t % 0.8) < 0.4)
    lags = [np.arange(0, 101, 5)[None, :], (np.arange(40)[:, None] % 7) + np.arange(11)[None, :]]
    chunk = DelayDetector().chunk
    for lag in lags:
        whole = _segment_lagged_mse(expected, measured, idx, seg, 40, lag, chunk, 1 << 30)  # a chunk a block
        for block in (1, 900, 5000):
            got = _segment_lagged_mse(expected, measured, idx, seg, 40, lag, chunk, block)
            np.testing.assert_array_equal(got, whole)
        assert np.isfinite(whole).any()
