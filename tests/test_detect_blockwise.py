"""The detectors' blockwise and compact computations give the numbers of the whole-array ones they replace, to
the bit, whatever the block size; and a re-readable channel sequence is read again for the leak test instead of
held."""

import numpy as np
import pytest

import grf_audit.verdict.detect as detect
from grf_audit.verdict.detect import (
    _grouped_median,
    _most_repeated,
    _running_sums,
    _runs,
    _segment_lagged_mse,
    detect_all,
)
from grf_audit.verdict.residuals import ChannelResidual

WEIGHT = 114 * 9.81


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
        assert [(int(a), int(b)) for a, b in _runs(flags)] == _runs_loop(flags.tolist())
    assert _runs(np.ones(5, bool)) == [(0, 5)] and _runs(np.zeros(5, bool)) == []


def test_grouped_median_is_the_same_across_blocks(monkeypatch):
    rng = np.random.default_rng(3)
    groups = np.sort(rng.integers(0, 300, 20_000))
    groups[groups == 7] = 8  # an empty group
    x = rng.normal(0, 1, groups.size)
    whole = _grouped_median(x, groups, 310, 10)
    for block in (1, 37, 500):  # a group per block, groups cut at block edges, several groups per block
        monkeypatch.setattr(detect, "FRAME_BLOCK", block)
        np.testing.assert_array_equal(_grouped_median(x, groups, 310, 10), whole)
    for g in range(310):
        sel = groups == g
        assert whole[g] == np.median(x[sel]) if sel.sum() >= 10 else np.isnan(whole[g])


def test_most_repeated_is_uniques_most_counted():
    rng = np.random.default_rng(4)
    for _ in range(20):
        v = np.round(rng.normal(0, 3, 3000), 1)  # many repeats, ties among them
        vals, counts = np.unique(v, return_counts=True)
        assert _most_repeated(v.copy()) == (float(vals[np.argmax(counts)]), int(counts.max()))


def test_running_sums_are_cumsums_whatever_the_block(monkeypatch):
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1, 5000) * np.exp(rng.normal(0, 3, 5000))  # magnitudes that expose any reordering
    idx = np.sort(rng.choice(x.size, 3000, replace=False))
    for p in (0, 1, 1234, 2999):
        for block in (1, 7, 1 << 16):
            monkeypatch.setattr(detect, "FRAME_BLOCK", block)
            s1, s2 = _running_sums(x, idx, p)
            np.testing.assert_array_equal(s1, np.cumsum(x[idx])[p:])
            np.testing.assert_array_equal(s2, np.cumsum(x[idx] ** 2)[p:])


@pytest.mark.parametrize("with_nan", [False, True])
def test_lag_search_does_not_depend_on_its_block(monkeypatch, with_nan):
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
    for lag in lags:
        monkeypatch.setattr(detect, "LAG_BLOCK", 1 << 30)  # every chunk in one block
        whole = _segment_lagged_mse(expected, measured, idx, seg, 40, lag)
        for block in (1, 900, 5000):
            monkeypatch.setattr(detect, "LAG_BLOCK", block)
            np.testing.assert_array_equal(_segment_lagged_mse(expected, measured, idx, seg, 40, lag), whole)
        assert np.isfinite(whole).any()


class _Reread:
    """Channels read by position, a fresh copy each time (as the stored channels of a streaming audit)."""

    def __init__(self, chans):
        self.chans, self.reads = chans, 0

    def __len__(self):
        return len(self.chans)

    def __getitem__(self, i):
        self.reads += 1
        c = self.chans[i]
        return ChannelResidual(
            c.sensor,
            c.kind,
            c.channel,
            c.unit,
            c.t_ns,
            c.measured.copy(),
            c.expected.copy(),
            c.residual.copy(),
            c.swing,
            c.stance,
            c.load_scale,
        )

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def test_leak_test_reads_a_sequence_again_with_the_same_verdict():
    """A third of one point's gain error leaks onto another point, large enough to be flagged there: the leak
    test drops that finding, whether the residuals were held (a generator's channels) or read again (a
    sequence's)."""
    from test_detect_localise import _array, _ctx, _points

    t_ns, t, stance, swing, expected, measured = _points(4)
    m = [x.copy() for x in measured]
    fault = np.where(t >= 3.0, 1.2 * expected[1], 0.0)
    m[1] = m[1] + fault
    m[0] = m[0] + np.where(stance, fault / 3.0, 0.0)
    chans = _array(m, expected, t_ns, swing, stance)
    held = detect_all((c for c in chans), _ctx(t_ns))
    seq = _Reread(chans)
    again = detect_all(seq, _ctx(t_ns))
    assert again == held == detect_all(chans, _ctx(t_ns))
    assert [(f.channel, f.type) for f in held] == [("p2", "gain")]
    assert seq.reads > len(chans)  # p1's finding was judged a leak on residuals read again
