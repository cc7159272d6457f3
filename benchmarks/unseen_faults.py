"""Whole audits of simulated trials with one random fault each, drawn away from the suites the detectors were
tuned on (other seeds, any sensor and channel, random onsets and signs), and healthy trials.

    python benchmarks/unseen_faults.py [--cases 24] [--healthy 4] [--seed 42] [--duration 12] [--per-trial 1]
                                       [--jobs 2]

A fault trial is right when the audit's findings are exactly one per injected fault, on its sensor and
channel, of its type, and its verdict names those sensors alone as faulty; a healthy trial is right with no
finding. ``--per-trial 2`` injects two faults per trial, on two different sensors.
Sizes are 1.3-2x the documented detectable sizes (README, ``detection_sweep.py``): bias 40 N / 5 N·m, drift
30 N/s / 4 N·m/s, gain x0.65 or x1.35 (F/T Fz, pressure points), stuck, noise 25 N / 3 N·m, saturation (F/T
Fz 500 N, Mx 10 N·m, My 15 N·m; pressure points 150 N), spikes 130 N / 15 N·m, delay 30 ms. Trial seeds start
at 9000 (the suites use 0-1200). Prints every trial that is not right with its findings, then the count.
"""

from __future__ import annotations

import argparse
import os
import random
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

FT = ("fx", "fy", "fz", "tx", "ty", "tz")
POINTS = ("p1", "p2", "p3", "p4")
SENSORS = ("ft_left", "ft_right", "pressure_left", "pressure_right")
TYPES = ("bias", "drift", "gain", "stuck", "noise", "saturation", "spikes", "delay")


def draw_fault(rnd: random.Random) -> tuple[str, str, str, str]:
    """A fault spec and its sensor, channel and type."""
    kind = rnd.choice(TYPES)
    sensor = rnd.choice(SENSORS)
    ch = rnd.choice(FT if sensor.startswith("ft") else POINTS)
    if kind == "gain" and sensor.startswith("ft"):
        ch = "fz"  # documented for F/T Fz and pressure points
    if kind == "saturation" and sensor.startswith("ft"):
        ch = rnd.choice(("fz", "tx", "ty"))
    torque = ch.startswith("t")
    sign = rnd.choice((-1.0, 1.0))
    size = {
        "bias": sign * (5.0 if torque else 40.0),
        "drift": sign * (4.0 if torque else 30.0),
        "gain": rnd.choice((0.65, 1.35)),
        "noise": 3.0 if torque else 25.0,
        "saturation": {"fz": 500.0, "tx": 10.0, "ty": 15.0}.get(ch, 150.0),
        "spikes": 15.0 if torque else 130.0,
        "delay": 0.03,
    }.get(kind)
    onset = round(rnd.uniform(2.0, 7.0), 2)
    spec = f"{sensor}.{ch}:{kind}" + ("" if size is None else f":{size}") + f"@{onset}"
    return spec, sensor, ch, kind


def run_case(case: tuple[str, int, float, list[tuple[str, str, str, str]]], tmp: str):
    name, seed, duration, faults = case
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
    from grf_audit.audit import run_audit
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = Path(tmp) / name / "trial.mcap"
    simulate_trial(log, duration_s=duration, seed=seed, faults=[parse_fault(f[0]) for f in faults])
    res = run_audit(log, log.parent / "out", show_progress=False)
    found = [
        (s["sensor"], f["channel"], f["type"], f["start_s"], round(f["magnitude"], 3), f["confidence"])
        for s in res.report["sensors"]
        for f in s["findings"]
    ]
    want = sorted((sensor, ch, kind) for _, sensor, ch, kind in faults)
    right = sorted(f[:3] for f in found) == want and sorted(res.report["verdict"]["faulty"]) == sorted(
        {w[0] for w in want}
    )
    return name, " + ".join(f[0] for f in faults), right, found, res.report["verdict"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=24, help="trials with a fault")
    ap.add_argument("--healthy", type=int, default=4, help="trials without")
    ap.add_argument("--seed", type=int, default=42, help="draws the faults")
    ap.add_argument("--duration", type=float, default=12.0, help="trial length, s")
    ap.add_argument("--per-trial", type=int, default=1, help="faults per trial, on different sensors (1-4)")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    rnd = random.Random(args.seed)
    if not 1 <= args.per_trial <= len(SENSORS):
        ap.error(f"--per-trial must be 1 to {len(SENSORS)}")
    cases: list[tuple[str, int, float, list[tuple[str, str, str, str]]]] = []
    for i in range(args.cases):
        faults: list[tuple[str, str, str, str]] = []
        while len(faults) < args.per_trial:
            f = draw_fault(rnd)
            if all(f[1] != g[1] for g in faults):
                faults.append(f)
        cases.append((f"fault{i}", 9000 + i, args.duration, faults))
    for i in range(args.healthy):
        cases.append((f"healthy{i}", 9500 + i, args.duration, []))
    right = 0
    with tempfile.TemporaryDirectory(prefix="grf_unseen_") as tmp, ProcessPoolExecutor(args.jobs) as ex:
        for name, spec, ok, found, verdict in ex.map(run_case, cases, [tmp] * len(cases)):
            right += ok
            if not ok:
                print(
                    f"not right: {name} {spec or 'healthy'} -> faulty {verdict['faulty']}, suspect {verdict['suspect']}"
                )
                for f in found:
                    print("    ", f)
    print(
        f"{right} of {len(cases)} trials right ({args.cases} with {args.per_trial} fault(s) each, "
        f"{args.healthy} healthy; {args.duration} s each)"
    )


if __name__ == "__main__":
    main()
