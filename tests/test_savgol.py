"""Our Savitzky-Golay coefficients and filter are scipy.signal's, bit for bit (grf_audit.numerics)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from grf_audit import numerics as savgol


def _cases(windows: list[int], orders: list[int], derivs: list[int]) -> list[tuple[int, int, int]]:
    return [(w, o, d) for w in windows for o in orders for d in derivs if o < w]


@pytest.mark.parametrize(
    ("window", "order", "deriv"), _cases([3, 5, 11, 31, 1001, 4, 10], [0, 1, 2, 3], [0, 1, 2, 4])
)
def test_coefficients_are_scipys(window: int, order: int, deriv: int) -> None:
    for delta in (1.0, 1e-3, 0.37):
        ours = savgol.savgol_coeffs(window, order, deriv=deriv, delta=delta)
        ref = signal.savgol_coeffs(window, order, deriv=deriv, delta=delta)
        assert np.array_equal(ours, ref)


@pytest.mark.parametrize(("window", "order", "deriv"), _cases([3, 5, 31, 1001], [1, 2, 3], [0, 1, 3]))
def test_filter_is_scipys_interp(window: int, order: int, deriv: int) -> None:
    rng = np.random.default_rng(window * 10 + order)
    for x in (
        np.cumsum(rng.uniform(0.9e6, 1.1e6, 5000)) + 1.7e18,  # jittered stamps, ns (regular_sample_times)
        rng.normal(0.0, 1.0, window),  # exactly one window long
        np.sin(np.linspace(0, 20, 3000)) + rng.normal(0, 0.01, 3000),
    ):
        ours = savgol.savgol_filter(x, window, order, deriv=deriv, delta=0.001)
        ref = signal.savgol_filter(x, window, order, deriv=deriv, delta=0.001, mode="interp")
        assert np.array_equal(ours, ref)


def test_too_short_or_too_high_order_is_refused() -> None:
    with pytest.raises(ValueError):
        savgol.savgol_filter(np.zeros(4), 5, 1)
    with pytest.raises(ValueError):
        savgol.savgol_coeffs(5, 5)
