"""Smoothing of the estimated wrenches over time: offline zero-lag, or the paper's causal Kalman filter.

Both are first-order low-pass filters with a steady gain ``K = 1 - exp(-2 pi f_c dt)`` (cut-off ``f_c``):
- "zero_lag": forward then backward exponential smoothing (no phase lag), each pass initialised from the data
  at its start, so there is no start-up transient (NOTES.md erratum 8), on each interval of a boolean mask
  separately (the estimator smooths the total wrench d of eq. (4) while a foot is on the ground, before
  QP (13), which then still enforces the constraints). Every output is a convex combination of inputs.
- "kalman": the paper's filter (Section IV): state = the signal, zero input, identity process and measurement
  matrices, zero initial state and covariance, over the whole trial (through the contact switches, as in its
  Figs. 6-7). The ratio of process to measurement noise is set so that its steady gain is the same K; it
  lags by about 1/(2 pi f_c) and starts from zero.
"""

from __future__ import annotations

import numpy as np

from grf_audit.types import F64

SMOOTHING_MODES = ("none", "zero_lag", "kalman")
DEFAULT_CUTOFF_HZ = 25.0


def smoothing_gain(cutoff_hz: float, dt_s: float) -> float:
    return float(1.0 - np.exp(-2.0 * np.pi * cutoff_hz * dt_s))


def zero_lag_smooth(x: F64, on: np.ndarray, gain: float) -> F64:
    """Forward-backward exponential smoothing of x (n, m) on each run of ``on`` (others are left as they are)."""
    from scipy.signal import lfilter  # here: importing it takes 0.5 s, and most audits smooth nothing

    out = x.copy()
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    b, a = [gain], [1.0, gain - 1.0]
    for s, e in zip(edges[::2], edges[1::2], strict=True):
        seg = x[s:e]
        if e - s < 2 or not np.all(np.isfinite(seg)):
            continue
        fwd, _ = lfilter(b, a, seg, axis=0, zi=(1.0 - gain) * seg[:1])
        bwd, _ = lfilter(b, a, fwd[::-1], axis=0, zi=(1.0 - gain) * fwd[-1:])
        out[s:e] = bwd[::-1]
    return out


def kalman_smooth(x: F64, gain: float) -> F64:
    """The paper's causal Kalman filter (module docstring), NaN inputs skipped (the state is held)."""
    # Random walk x_k = x_{k-1} + w (Q = q I), y_k = x_k + v (R = I): steady gain K = (-q + sqrt(q^2 + 4q))/2,
    # so q = K^2 / (1 - K). Zero initial state and covariance.
    q = gain * gain / (1.0 - gain)
    out = np.empty_like(x)
    state = np.zeros(x.shape[1])
    p = 0.0
    for k in range(x.shape[0]):
        p += q
        kk = p / (p + 1.0)
        ok = np.isfinite(x[k])
        state[ok] += kk * (x[k, ok] - state[ok])
        p *= 1.0 - kk
        out[k] = state
    return out
