"""A stage's committed frames: taken back by the next window, and refused where a window skips back."""

from __future__ import annotations

import numpy as np
import pytest

from grf_audit.estimate.advance import Committed


def test_next_window_takes_the_committed_frames_and_goes_on_from_the_state() -> None:
    t = np.arange(0, 100, dtype=np.int64) * 10
    c = Committed()
    out = np.arange(60.0)
    assert c.resume(t[:60], {"x": np.zeros(60)}) == 0  # nothing committed: start at the first frame
    end = c.end(t[:60], int(t[40]))
    c.commit(t[:60], {"x": out}, end, state="before frame 40")
    nxt = np.full(70, np.nan)
    k0 = c.resume(t[30:], {"x": nxt})
    assert k0 == 10 and c.state == "before frame 40"  # frames 30..39 committed, 40 on to compute
    np.testing.assert_array_equal(nxt[:k0], out[30:40])
    assert np.isnan(nxt[k0:]).all()


def test_a_window_before_the_committed_frames_is_refused() -> None:
    t = np.arange(0, 100, dtype=np.int64) * 10
    c = Committed()
    c.commit(t[50:80], {"x": np.zeros(30)}, 20, None)  # frames 50..69 committed
    with pytest.raises(RuntimeError, match="starts before the frames its stages committed"):
        c.resume(t[40:], {"x": np.zeros(60)})
