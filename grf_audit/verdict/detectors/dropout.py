"""Runs of missing or non-finite readings (the aligner leaves NaN where a stream has a gap)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.verdict.detectors.base import Detector, finding
from grf_audit.verdict.detectors.windows import median_step, runs
from grf_audit.verdict.findings import DetectionContext, Finding, FindingType
from grf_audit.verdict.residuals import ChannelResidual


@dataclass(frozen=True, kw_only=True)
class DropoutDetector(Detector):
    emits = (FindingType.DROPOUT,)

    min_dropout_s: float = 0.05

    def detect(self, ch: ChannelResidual, ctx: DetectionContext) -> list[Finding]:
        bad = ~np.isfinite(ch.measured)
        out = []
        n = ch.t_ns.size
        for i0, i1 in runs(bad):
            # From the first missing frame to the next valid one: n missing frames last n frame periods (at
            # the end of the channel, the last one's period is the timeline's median).
            if i1 < n:
                after = int(ch.t_ns[i1])
            else:
                after = int(ch.t_ns[i1 - 1]) + (int(median_step(ch.t_ns)) if n > 1 else 0)
            dur = (after - int(ch.t_ns[i0])) * 1e-9
            if dur < self.min_dropout_s:
                continue
            text = f"{ch.sensor}.{ch.channel} gave no valid reading for {dur:.2f} s"
            t0, t1 = int(ch.t_ns[i0]), int(ch.t_ns[i1 - 1])
            out.append(finding(ch, ctx, FindingType.DROPOUT, t0, t1, round(float(dur), 3), "s", 1.0, text))
        return out
