"""Fault-detection sweep on simulated trials: healthy trials over several seeds, and one trial per injected
fault. Prints, per case, whether the right sensor/channel/type was found and any false finding.

    python benchmarks/detection_sweep.py [--duration 10.6] [--seeds 3] [--model centroidal]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from grf_audit.pipeline import run_audit
from grf_audit.sim.faults import parse_fault
from grf_audit.sim.simulate import simulate_trial

FAULTS = [
    "ft_right.fz:bias:+45@4",
    "ft_left.fx:bias:-25@3-8",
    "ft_left.fz:drift:+12@2",
    "ft_right.fz:gain:1.25@3",
    "ft_left.ty:bias:+6@4",
    "ft_right.fy:stuck@5",
    "ft_left:dropout@5-6",
    "ft_right.fz:noise:40@4",
    "ft_left.fz:saturation:500@1",
    "ft_right.fx:spikes:150@2",
    "pressure_left.p2:bias:+40@3",
    "pressure_right.p3:stuck@4",
]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=10.6)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--model", default="centroidal")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    t0 = time.perf_counter()
    rows = []
    cases = [(f"healthy-{s}", s, None) for s in range(args.seeds)]
    cases += [(spec, 100 + i, spec) for i, spec in enumerate(FAULTS)]
    for name, seed, spec in cases:
        log = tmp / f"{seed}.mcap"
        simulate_trial(log, duration_s=args.duration, seed=seed, faults=[parse_fault(spec)] if spec else [])
        res = run_audit(log, tmp / f"out{seed}", model=args.model)
        found = [
            (s["sensor"], f["channel"], f["type"], f["start_s"])
            for s in res.report["sensors"]
            for f in s["findings"]
        ]
        if spec is None:
            ok = not found
            rows.append((name, "ok" if ok else "FALSE ALARM", found))
        else:
            f = parse_fault(spec)
            hit = [
                x
                for x in found
                if x[0] == f.sensor and (f.channel in ("*", None) or x[1] in (f.channel, "all"))
            ]
            typed = [x for x in hit if x[2] == f.type]
            other = [x for x in found if x not in hit]
            verdict = "found+type" if typed else ("found" if hit else "MISSED")
            rows.append((name, verdict + (" +false" if other else ""), found))
    for name, verdict, found in rows:
        print(f"{name:32s} {verdict:18s} {json.dumps(found)[:150]}")
    print(f"{len(rows)} cases in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
