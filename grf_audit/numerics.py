"""Savitzky-Golay coefficients and filter exactly as ``scipy.signal`` computes them, without importing it.

Importing ``scipy.signal`` takes 0.5-0.7 s (it pulls in ``scipy.stats``), more than a whole 10-minute trial's
derivatives cost. These are the same operations in the same order as scipy 1.17's ``savgol_coeffs`` and
``savgol_filter(mode="interp")`` (the same LAPACK least-squares driver, the same polynomial fit at the edges),
so the results are bit-identical (``tests/test_savgol.py`` checks them against scipy's).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lstsq
from scipy.ndimage import convolve1d

from grf_audit.types import F64


def savgol_coeffs(window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> F64:
    """Convolution coefficients of the least-squares polynomial of degree ``polyorder`` through
    ``window_length`` samples, giving its ``deriv``-th derivative at the window's centre (samples ``delta``
    apart)."""
    if polyorder >= window_length:
        raise ValueError("polyorder must be less than window_length")
    if deriv > polyorder:
        return np.zeros(window_length)
    halflen, rem = divmod(window_length, 2)
    pos = halflen - 0.5 if rem == 0 else halflen
    x = np.arange(-pos, window_length - pos, dtype=np.float64)[::-1]  # reversed: for a convolution
    order = np.arange(polyorder + 1, dtype=np.float64).reshape(-1, 1)
    a = x**order
    y = np.zeros(polyorder + 1)
    y[deriv] = float(np.prod(np.arange(1, deriv + 1, dtype=np.float64))) / (delta**deriv)
    coeffs, _, _, _ = lstsq(a, y, cond=np.finfo(np.float64).eps * max(a.shape))
    return np.asarray(coeffs)


def savgol_filter(x: F64, window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> F64:
    """A 1-D signal filtered (or differentiated): the convolution inside, and within ``window_length // 2``
    of each end the polynomial fitted to the first or last ``window_length`` samples (scipy's "interp")."""
    x = np.asarray(x, dtype=np.float64)
    if window_length > x.shape[0]:
        raise ValueError("window_length must be at most the signal's length")
    y = convolve1d(x, savgol_coeffs(window_length, polyorder, deriv, delta), mode="constant")
    half = window_length // 2
    n = x.shape[0]
    _fit_edge(x, 0, window_length, 0, half, polyorder, deriv, delta, y)
    _fit_edge(x, n - window_length, n, n - half, n, polyorder, deriv, delta, y)
    return y


def _fit_edge(
    x: F64,
    start: int,
    stop: int,
    at_start: int,
    at_stop: int,
    polyorder: int,
    deriv: int,
    delta: float,
    y: F64,
) -> None:
    """y[at_start:at_stop] from the polynomial through x[start:stop] (scipy's ``_fit_edge`` and ``polyfit``)."""
    edge = x[start:stop].reshape(-1, 1)
    k = np.arange(0, stop - start, dtype=np.float64)
    powers = np.arange(polyorder + 1, dtype=np.float64)[::-1]
    lhs = k[:, None] ** powers[None, :]
    scale = np.sqrt(np.sum(lhs * lhs, axis=0))
    lhs /= scale
    c, _, _, _ = lstsq(lhs, edge, cond=k.shape[0] * np.finfo(np.float64).eps)
    c = (c.T / scale).T
    if deriv > 0:  # the derivative's coefficients, highest power first (scipy's ``_polyder``)
        n = c.shape[0]
        if n <= deriv:
            c = np.zeros_like(c[:1])
        else:
            dc = c[:-deriv].copy()
            for j in range(deriv):
                dc *= np.arange(n - j - 1, deriv - j - 1, -1, dtype=np.float64).reshape(-1, 1)
            c = dc
    i = np.arange(at_start - start, at_stop - start, dtype=np.float64).reshape(-1, 1)
    values = np.zeros_like(i)
    for j in range(c.shape[0]):
        values = values * i + c[j]
    y[at_start:at_stop] = (values / (delta**deriv)).reshape(-1)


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
