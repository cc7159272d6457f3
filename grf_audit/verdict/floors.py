"""Trust floors: how far a residual can be trusted at all, as a fraction of the channel's load scale (body
weight for forces).

Swing is exact up to the foot's inertia; single-support stance carries the estimator model's error (the
paper's model: 4-9 % of body weight RMS, feasibility notes; the centroidal model follows the CoM's own
acceleration and H_dot). The cross-check compares sensor against sensor (crosscheck.py), no estimate in
between: it is limited by the two sensors' own accuracy (a pressure array is the coarser of the two), not by
an estimate's, in every phase alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

CROSS_CHECK_KIND = "cross_check"  # ChannelResidual.kind of a sensor-against-sensor channel (crosscheck.py)


@dataclass(frozen=True)
class TrustFloors:
    swing: float = 0.015
    stance_paper: float = 0.10
    stance_centroidal: float = 0.04
    cross_check: float = 0.01

    def stance(self, model: str) -> float:
        """The stance floor of estimator ``model``; an unknown model has the paper model's (the looser)."""
        return self.stance_centroidal if model == "centroidal" else self.stance_paper

    def of(self, kind: str, model: str) -> tuple[float, float]:
        """(swing, stance) floors of a channel of ``kind`` (ChannelResidual.kind) judged with ``model``."""
        if kind == CROSS_CHECK_KIND:
            return self.cross_check, self.cross_check
        return self.swing, self.stance(model)


FLOORS = TrustFloors()


class _Judged(Protocol):
    """What the floors of a channel depend on (``residuals.ChannelResidual``)."""

    @property
    def kind(self) -> str: ...

    @property
    def load_scale(self) -> float: ...

    @property
    def floor_scale(self) -> tuple[float, float]: ...


def channel_floors(ch: _Judged, floors: TrustFloors, model: str) -> tuple[float, float]:
    """(swing, stance) trust floors of one channel, in its unit: ``floors`` of its kind and the estimator's
    model, times its load scale, times the trial's factors (``trial_floor_scales``; 1 where not scaled)."""
    swing, stance = floors.of(ch.kind, model)
    return (
        swing * ch.load_scale * ch.floor_scale[0],
        stance * ch.load_scale * ch.floor_scale[1],
    )


# The trial's own accuracy, against which the floors are scaled: the robust spread (1.4826 MAD) of the
# residual's window medians (the statistic the offset detector judges) about their median, per phase. On the
# simulated trials the floors were set on, FLOOR_SPREADS spreads stay below the floor (ideal sample trials:
# at most 0.3 of it on any F/T channel); a trial whose estimate scatters more is judged by a floor as many
# spreads wide. Spreads need MIN_SCALE_WINDOWS windows to say anything.
FLOOR_SPREADS = 3.0
MIN_SCALE_WINDOWS = 3


def window_spread(medians: NDArray[np.float64]) -> float | None:
    """Robust spread of a channel's window medians (NaN windows skipped); None: too few windows."""
    m = medians[np.isfinite(medians)]
    if m.size < MIN_SCALE_WINDOWS:
        return None
    return float(1.4826 * np.median(np.abs(m - np.median(m))))


def trial_floor_scale(spread: float | None, floor: float) -> float:
    """The factor (>= 1: never below the simulated trials' floor) that makes ``floor`` FLOOR_SPREADS of the
    trial's own ``spread``."""
    if spread is None or not floor > 0:
        return 1.0
    return max(1.0, FLOOR_SPREADS * spread / floor)
