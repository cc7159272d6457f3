"""Savitzky-Golay filtering and differentiation, and the sampling clock behind jittered stamps."""

from __future__ import annotations

import functools

import numpy as np
from scipy.ndimage import convolve1d

from grf_audit.types import F64


def savgol_filter(
    x: F64, window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0, axis: int = -1
) -> F64:
    """``x`` filtered (or differentiated) along ``axis`` by the least-squares polynomial of degree
    ``polyorder`` through ``window_length`` samples (odd), ``delta`` apart: scipy.signal's
    ``savgol_filter(mode="interp")`` to rounding (``tests/test_numerics.py``). Inside, the convolution; within
    ``window_length // 2`` of each end, the derivative of the polynomial fitted to the first or last window.
    Each end is one precomputed linear map: scipy fits the end polynomials on every call (1.2-1.7 times this
    on the estimator's arrays), and importing ``scipy.signal`` costs ~0.5 s."""
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, -1)
    m = x.shape[-1]
    if window_length > m:
        raise ValueError("window_length must be at most the signal's length")
    coeffs, left, right = _savgol_maps(window_length, polyorder, deriv, float(delta))
    y = convolve1d(x, coeffs, axis=-1, mode="constant")
    half = window_length // 2
    y[..., :half] = x[..., :window_length] @ left.T
    y[..., m - half :] = x[..., m - window_length :] @ right.T
    return np.moveaxis(y, -1, axis)


@functools.lru_cache(maxsize=64)
def _savgol_maps(window: int, polyorder: int, deriv: int, delta: float) -> tuple[F64, F64, F64]:
    """The convolution coefficients and the two end maps (half, window): row i of the window's map gives the
    ``deriv``-th derivative, at its sample i, of the polynomial through its samples. The fit is done on
    positions centred and scaled to [-1, 1] (well conditioned)."""
    if window % 2 == 0 or not 0 <= polyorder < window:
        raise ValueError("window_length must be odd and greater than polyorder")
    half = window // 2
    u = (np.arange(window) - half) / max(half, 1)
    fit = np.linalg.pinv(np.vander(u, polyorder + 1, increasing=True))  # samples -> coefficients in u
    # d^deriv/dk^deriv of u^p at u = (k - half) / half: p!/(p-deriv)! u^(p-deriv) / half^deriv.
    at = np.zeros((window, polyorder + 1))
    for p in range(deriv, polyorder + 1):
        at[:, p] = np.prod(np.arange(p - deriv + 1, p + 1)) * u ** (p - deriv) / max(half, 1) ** deriv
    full = at @ fit / delta**deriv  # (window, window): the derivative at every sample of the window
    # A convolution reverses its weights: the centre row, reversed.
    return full[half, ::-1].copy(), full[:half].copy(), full[window - half :].copy()


def regular_sample_times(t: F64, window_s: float = 1.0) -> F64:
    """The sampling clock behind jittered stamps: a local straight line through the stamps against the sample
    index (a first-order Savitzky-Golay fit over ``window_s``). Stamps of a uniform clock come back unchanged
    (a line is fitted exactly); stamps that scatter around a steady rate (a receiver's time of arrival) come
    back evenly spaced; a slow drift of the rate is kept. A stamp step above 3 median periods is taken for a
    real gap (dropped samples) and each side of it is regularised on its own."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape[0] < 5:
        return t.copy()
    d = np.diff(t)
    med = float(np.median(d))
    if med <= 0:
        return t.copy()
    out = t.copy()
    cuts = np.concatenate([[0], np.flatnonzero(d > 3.0 * med) + 1, [t.shape[0]]])
    win = max(5, int(round(window_s / med)) | 1)
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        w = min(win, b - a if (b - a) % 2 else b - a - 1)  # odd, at most the run's length
        if w >= 3:
            out[a:b] = savgol_filter(t[a:b], w, 1)
    # Keep it strictly increasing (a fit never reorders a steady clock; this guards degenerate input).
    if np.any(np.diff(out) <= 0):
        return t.copy()
    return out
