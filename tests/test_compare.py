"""The observability masks and the column-at-a-time access to the estimates: the same numbers as the
per-frame search and the whole arrays, and a stored view is asked for columns, never for whole wrenches."""

from types import SimpleNamespace

import numpy as np
import pytest

from grf_audit.verdict.residuals import (
    FRAME_BLOCK,
    TRANSITION_GUARD_S,
    _guarded,
    _masks,
    ft_sole_column,
    pressure_sum,
    sole_wrench_column,
    total_force_column,
)


def _guarded_per_frame(mask, contact, t_ns):
    """Each frame against its nearest contact changes on either side (the search this replaced)."""
    change = np.flatnonzero(np.diff(contact.astype(np.int8)) != 0)
    if change.size == 0:
        return mask
    t_change = t_ns[change + 1]
    idx = np.searchsorted(t_change, t_ns)
    near = np.zeros(t_ns.shape, dtype=bool)
    for k in (idx - 1, idx):
        ok = (k >= 0) & (k < t_change.size)
        near[ok] |= np.abs(t_ns[ok] - t_change[k[ok]]) <= int(TRANSITION_GUARD_S * 1e9)
    return mask & ~near


@pytest.mark.parametrize("seed", range(8))
def test_guard_marks_the_frames_near_a_change(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 50, 3000):
        # Regular, jittered and repeated stamps; contact flags that chatter or hold for a while.
        dt = rng.integers(1, 40_000_000, n) if seed % 2 else np.full(n, 1_000_000)
        dt[rng.random(n) < 0.05] = 0
        t_ns = np.cumsum(dt).astype(np.int64)
        contact = rng.random(n) < 0.5 if seed % 3 == 0 else np.repeat(rng.random(n // 97 + 1) < 0.5, 97)[:n]
        mask = rng.random(n) < 0.8
        np.testing.assert_array_equal(_guarded(mask, contact, t_ns), _guarded_per_frame(mask, contact, t_ns))


def test_masks_are_guarded_swing_and_single_support():
    t_ns = np.arange(4000, dtype=np.int64) * 1_000_000
    phase = (t_ns * 1e-9 % 1.0) / 1.0
    left, right = phase < 0.6, (phase > 0.5) | (phase < 0.1)
    est = SimpleNamespace(
        t_ns=t_ns, feet={"left": SimpleNamespace(contact=left), "right": SimpleNamespace(contact=right)}
    )
    swing, stance = _masks(est, "left")
    want_swing = _guarded_per_frame(~left & right, left, t_ns)
    want_stance = _guarded_per_frame(_guarded_per_frame(left & ~right, right, t_ns), left, t_ns)
    np.testing.assert_array_equal(swing, want_swing)
    np.testing.assert_array_equal(stance, want_stance)
    assert swing.any() and stance.any()


class _Columns:
    """A stored view's interface: columns and blocks of rows on request; a whole wrench is never asked for (the
    mappings hold no arrays)."""

    def __init__(self, est):
        self._est, self.t_ns, self.reads = est, est.t_ns, []
        self.measured_ft_wrench_sole = {s: None for s in est.measured_ft_wrench_sole}
        self.measured_pressure = {s: None for s in est.measured_pressure}
        self.feet = {
            f: SimpleNamespace(
                contact=fe.contact, wrench_column=lambda j, a=0, b=None, f=f: self._read("feet", f, j, a, b)
            )
            for f, fe in est.feet.items()
        }

    def _read(self, kind, name, j, a=0, b=None):
        self.reads.append((kind, name, j, a, b))
        src = {
            "feet": lambda: self._est.feet[name].wrench_sole,
            "ft": lambda: self._est.measured_ft_wrench_sole[name],
            "p": lambda: self._est.measured_pressure[name],
            "total": lambda: self._est.total_force_world,
        }[kind]()
        block = src[a:b] if j is None else src[a:b, j]
        return np.ascontiguousarray(block)  # a fresh array, as read from disk

    def measured_ft_column(self, sensor, j, a=0, b=None):
        return self._read("ft", sensor, j, a, b)

    def measured_pressure_block(self, sensor, a, b):
        return self._read("p", sensor, None, a, b)

    def total_force_column(self, j):
        return self._read("total", None, j)


def _estimates(n=70_001, k=4, seed=0):
    rng = np.random.default_rng(seed)

    def wide(c):
        return rng.normal(0, 300, (n, c)) * np.exp(rng.normal(0, 2, (n, c)))

    return SimpleNamespace(
        t_ns=np.arange(n, dtype=np.int64),
        feet={"left": SimpleNamespace(contact=np.ones(n, bool), wrench_sole=wide(6))},
        measured_ft_wrench_sole={"ft_left": wide(6)},
        measured_pressure={"pressure_left": wide(k)},
        total_force_world=wide(3),
    )


@pytest.mark.parametrize("k", [1, 3, 4, 8, 11])
def test_pressure_sum_is_numpys_row_sum(k):
    est = _estimates(k=k)
    want = np.sum(est.measured_pressure["pressure_left"], axis=1)
    np.testing.assert_array_equal(pressure_sum(est, "pressure_left"), want)
    view = _Columns(est)
    np.testing.assert_array_equal(pressure_sum(view, "pressure_left"), want)
    # Read a block of rows at a time, never the whole array.
    assert all(kind == "p" and b - a <= FRAME_BLOCK for kind, _, _, a, b in view.reads)
    assert len(view.reads) == -(-est.t_ns.size // FRAME_BLOCK)


def test_columns_come_from_the_view_when_it_has_them():
    est = _estimates()
    view = _Columns(est)
    w = est.feet["left"].wrench_sole
    for j in range(6):
        np.testing.assert_array_equal(sole_wrench_column(view, "left", j), w[:, j])
        np.testing.assert_array_equal(sole_wrench_column(est, "left", j), w[:, j])
        np.testing.assert_array_equal(sole_wrench_column(view, "left", j, 100, 5000), w[100:5000, j])
        np.testing.assert_array_equal(ft_sole_column(view, "ft_left", j), ft_sole_column(est, "ft_left", j))
    np.testing.assert_array_equal(total_force_column(view, 2), est.total_force_world[:, 2])
    assert len(view.reads) == 19
