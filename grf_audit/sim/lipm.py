"""Centre-of-mass motion of the linear inverted pendulum that realises a ZMP reference exactly.

The pendulum's ZMP is ``p = x - x'' / omega²`` (omega² = g / z_c). Discretised with the 1 ms central second
difference this is the tridiagonal system ``x_k - c (x_{k+1} - 2 x_k + x_{k-1}) = p_k``, c = 1 / (omega dt)².
Its bounded solution over the whole plan, which is what infinite-horizon preview control converges to, is a
two-sided geometric filter: with ``a`` the stable root of ``c a² - (1 + 2c) a + c = 0``,
``u_k = p_k + a u_{k-1}`` (forward), ``v_k = u_k + a v_{k+1}`` (backward), ``x_k = (a / c) v_k``.
That is O(n), needs no matrix, and can be run in windows: the forward state is carried over exactly, and the
backward pass started a few seconds past the window end errs by about exp(-omega * margin).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from grf_audit.types import F64


def stable_root(omega: float, dt: float) -> tuple[float, float]:
    """The filter pole ``a`` (0 < a < 1) and the coefficient ``c`` of the discrete pendulum."""
    c = 1.0 / (omega * dt) ** 2
    b = 1.0 + 2.0 * c
    # The smaller root of c a² - b a + c = 0, written to avoid cancellation (a = c / larger root).
    a = 2.0 * c / (b + np.sqrt(b * b - 4.0 * c * c))
    return float(a), float(c)


def forward_pass(zmp: F64, a: float, state: F64 | None) -> tuple[F64, F64]:
    """Causal half ``u_k = p_k + a u_{k-1}`` along axis 0; ``state`` is u before the first row.

    ``state`` None means the ZMP was constant at ``zmp[0]`` forever before (the robot stood still).
    Returns (u, state after the last row).
    """
    u0 = zmp[0] / (1.0 - a) if state is None else state
    u, _ = lfilter([1.0], [1.0, -a], zmp, axis=0, zi=(a * u0)[None, ...])
    return u, u[-1]


def backward_pass(u: F64, a: float, c: float, end_zmp: F64) -> F64:
    """Anticausal half ``v_k = u_k + a v_{k+1}`` and the CoM ``x = (a / c) v``.

    The ZMP is taken as constant at ``end_zmp`` after the last row (start the pass far enough ahead).
    """
    # After the last row the ZMP is end_zmp, so u relaxes geometrically to base = end_zmp / (1 - a):
    # u_{N-1+j} = base + a^j (u_{N-1} - base), and v_N = sum_j a^j u_{N+j} sums in closed form.
    base = end_zmp / (1.0 - a)
    v_after = base / (1.0 - a) + a * (u[-1] - base) / (1.0 - a * a)
    v_rev, _ = lfilter([1.0], [1.0, -a], u[::-1], axis=0, zi=(a * v_after)[None, ...])
    return (a / c) * v_rev[::-1]


def lipm_com(zmp: F64, omega: float, dt: float) -> F64:
    """CoM (n, d) of the pendulum for a ZMP reference (n, d) held constant before and after it."""
    a, c = stable_root(omega, dt)
    u, _ = forward_pass(zmp, a, None)
    return backward_pass(u, a, c, zmp[-1])
