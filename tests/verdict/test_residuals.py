"""The observability masks (the same frames as a per-frame search), and the column store the verdict reads
the estimates from."""

from types import SimpleNamespace

import numpy as np
import pytest

from grf_audit.io.store import ColumnStore
from grf_audit.verdict.residuals import TRANSITION_GUARD_S, masks, near_change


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
        near = near_change(contact, t_ns)
        guarded = mask if near is None else mask & ~near
        np.testing.assert_array_equal(guarded, _guarded_per_frame(mask, contact, t_ns))


def test_masks_are_guarded_swing_and_single_support():
    t_ns = np.arange(4000, dtype=np.int64) * 1_000_000
    phase = (t_ns * 1e-9 % 1.0) / 1.0
    left, right = phase < 0.6, (phase > 0.5) | (phase < 0.1)
    est = SimpleNamespace(
        t_ns=t_ns, feet={"left": SimpleNamespace(contact=left), "right": SimpleNamespace(contact=right)}
    )
    swing, stance = masks(est, "left")
    want_swing = _guarded_per_frame(~left & right, left, t_ns)
    want_stance = _guarded_per_frame(_guarded_per_frame(left & ~right, right, t_ns), left, t_ns)
    np.testing.assert_array_equal(swing, want_swing)
    np.testing.assert_array_equal(stance, want_stance)
    assert swing.any() and stance.any()


def test_store_columns_are_contiguous_and_windows_land_in_place(tmp_path):
    """The column store's arrays read back as written window by window, in any window order, and a column
    of an (n, k) array (or of an (n, 3, c) channel array) is one contiguous stretch of its file."""
    rng = np.random.default_rng(1)
    wide, parts = rng.normal(size=(1000, 6)), rng.normal(size=(1000, 3, 4))
    store = ColumnStore(tmp_path, 1000)
    for a, b in ((600, 1000), (0, 250), (250, 600)):
        store.write("w", a, wide[a:b])
        store.write("ch", a, parts[a:b])
    np.testing.assert_array_equal(store.array("w"), wide)
    np.testing.assert_array_equal(store.array("ch"), parts)
    assert store.array("w")[:, 2].flags.c_contiguous and store.array("ch")[:, 1, 3].flags.c_contiguous
    np.testing.assert_array_equal(np.asarray(store.lazy("ch", 2, 1)), parts[:, 2, 1])
    np.testing.assert_array_equal(store.lazy("w", 4).read(10, 20), wide[10:20, 4])
