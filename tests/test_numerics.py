"""Our Savitzky-Golay filter is scipy.signal's to rounding, along any axis (grf_audit.numerics)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from grf_audit.numerics import savgol_filter


def _cases(windows: list[int], orders: list[int], derivs: list[int]) -> list[tuple[int, int, int]]:
    return [(w, o, d) for w in windows for o in orders for d in derivs if o < w]


def _close(ours: np.ndarray, ref: np.ndarray, rounding: float = 0.0) -> None:
    """Equal to 1e-9 relative, or to ``rounding``: what the input's own rounding leaves in a derivative."""
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max() + rounding)


@pytest.mark.parametrize(("window", "order", "deriv"), _cases([3, 5, 31, 1001], [1, 2, 3], [0, 1, 3]))
def test_filter_is_scipys_interp(window: int, order: int, deriv: int) -> None:
    rng = np.random.default_rng(window * 10 + order)
    for x in (
        np.cumsum(rng.uniform(0.9e-3, 1.1e-3, 5000)) + 600.0,  # jittered stamps, s (regular_sample_times)
        rng.normal(0.0, 1.0, window),  # exactly one window long
        np.sin(np.linspace(0, 20, 3000)) + rng.normal(0, 0.01, 3000),
    ):
        ours = savgol_filter(x, window, order, deriv=deriv, delta=0.001)
        ref = signal.savgol_filter(x, window, order, deriv=deriv, delta=0.001, mode="interp")
        _close(ours, ref, 1e-12 * np.abs(x).max() / 0.001**deriv if deriv else 0.0)


def test_ends_differentiate_the_fitted_polynomial_along_any_axis() -> None:
    """A cubic is differentiated exactly everywhere, the ends included; columns go through together."""
    t = np.arange(400) * 1e-3
    x = np.column_stack([t**3 - 2 * t**2 + 0.5, np.sin(3 * t)])
    for order, exact in ((1, 3 * t**2 - 4 * t), (2, 6 * t - 4)):
        got = savgol_filter(x, 31, 3, deriv=order, delta=1e-3, axis=0)
        np.testing.assert_allclose(got[:, 0], exact, atol=1e-6)
        _close(got, signal.savgol_filter(x, 31, 3, deriv=order, delta=1e-3, axis=0, mode="interp"))
        _close(savgol_filter(np.ascontiguousarray(x.T), 31, 3, deriv=order, delta=1e-3).T, got)


def test_too_short_even_or_too_high_order_is_refused() -> None:
    with pytest.raises(ValueError):
        savgol_filter(np.zeros(4), 5, 1)
    with pytest.raises(ValueError):
        savgol_filter(np.zeros(10), 5, 5)
    with pytest.raises(ValueError):
        savgol_filter(np.zeros(10), 4, 1)
