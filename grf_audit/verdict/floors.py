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
