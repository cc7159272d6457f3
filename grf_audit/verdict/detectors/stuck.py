"""A reading that stops changing while the estimate says it should change."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64
from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import WINDOW_S, runs, window_span, windows
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual


@dataclass(frozen=True, kw_only=True)
class StuckDetector(Detector):
    """A live sensor's noise never repeats one value for a whole window; a constant reading is stuck unless
    the expected value is itself constant (a pressure point reading 0 in swing)."""

    emits = (FindingType.STUCK,)

    min_finding_s: float = 1.0  # constant windows in a row for this long (two windows)
    min_frames: int = 10  # readings of a window that make it constant, not merely sparse
    min_expected_change: float = 0.005  # share of the load scale the estimate must move within the window

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        win = windows(ch.t_ns)
        n_win = int(win[-1]) + 1
        starts = np.concatenate([[0], np.flatnonzero(np.diff(win)) + 1])  # each window's first frame
        m_lo, m_hi, m_n = _window_range(ch.measured, starts)
        e_lo, e_hi, e_n = _window_range(ch.expected, starts)
        stuck = np.zeros(n_win, dtype=bool)
        stuck[win[starts]] = (
            (m_n >= self.min_frames)
            & (m_hi == m_lo)
            & (e_n > 0)
            & (e_hi - e_lo > self.min_expected_change * ch.load_scale)
        )
        out = []
        m = ch.measured
        last_i1 = -1
        for w0, w1 in runs(stuck):
            if (w1 - w0) * WINDOW_S < self.min_finding_s:
                continue
            i0, i1 = window_span(win, w0, w1)
            value = float(m[i0])
            # The windows only say which half seconds were constant: the fault holds its value from the
            # first frame of that unbroken run to its last.
            before = m[:i0] != value
            after = m[i1 + 1 :] != value
            i0 = i0 - int(np.argmax(before[::-1])) if before.any() else 0
            i1 = i1 + int(np.argmax(after)) if after.any() else m.size - 1
            if i0 <= last_i1:
                # The previous finding's unbroken run (one value throughout): windows where the estimate
                # itself stood still (a pressure point in swing) split its windows in two runs.
                continue
            last_i1 = i1
            text = f"{ch.sensor}.{ch.channel} stuck at {value:.4g} {ch.unit}"
            t0, t1 = int(ch.t_ns[i0]), int(ch.t_ns[i1])
            out.append(finding(ch, ctx, FindingType.STUCK, t0, t1, value, ch.unit, 1.0, text))
        return out


def _window_range(x: F64, starts: NDArray[np.intp]) -> tuple[F64, F64, NDArray[np.int64]]:
    """Per window (starting at frame indices ``starts``): min and max of the finite values, and their count."""
    ok = np.isfinite(x)
    lo = np.minimum.reduceat(np.where(ok, x, np.inf), starts)
    hi = np.maximum.reduceat(np.where(ok, x, -np.inf), starts)
    n = np.add.reduceat(ok.astype(np.int64), starts)
    return lo, hi, n
