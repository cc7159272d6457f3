"""Whole audits of simulated trials with one random fault each, drawn away from the suites the detectors were
tuned on (other seeds, any sensor and channel, random onsets and signs), and healthy trials.

    python benchmarks/unseen_faults.py [--cases 24] [--healthy 4] [--seed 42] [--duration 12] [--per-trial 1]
                                       [--crosstalk 4] [--profile ideal] [--profile real,icub] [--jobs 2]

A fault trial is right when the audit's findings are exactly one per injected fault, on its sensor and
channel, of its type, and its verdict names those sensors alone as faulty; a healthy trial is right with no
finding. ``--per-trial 2`` injects two faults per trial, on two different sensors.
Sizes are 1.3-2x the documented detectable sizes (README, ``detection_sweep.py``): bias 40 N / 5 N·m, drift
30 N/s / 4 N·m/s, gain x0.65 or x1.35 (F/T Fz, pressure points), stuck, noise 25 N / 3 N·m, saturation (F/T
Fz 500 N, Mx 10 N·m, My 15 N·m; pressure points 150 N), spikes 130 N / 15 N·m, delay 30 ms. Trial seeds start
at 9000 (the suites use 0-1200). Prints every trial that is not right with its findings, then the count.

``--crosstalk N`` adds N trials with one cross-talk fault each (``fx`` or ``fy`` of either F/T sensor reads
k x its ``fz``, |k| uniform in ``CROSSTALK_RANGE``, random sign and onset), drawn by a generator of their own
so that the draws above stay those of ``--seed`` (trial seeds from 9700), counted on a line of their own with
the types their injected channel was found as (cross-talk is scored by strict type).

``--profile`` (repeatable or comma-separated; default ideal) audits every trial on each sensor profile of the
simulator. A profile's own sensor defects (listed in OUT.faults.json: the icub profile's Fx cross-talk on both
F/T sensors) are faults the verdict must report too: a trial is right when its findings are the injected
faults and those, each of its type, and its faulty sensors theirs. A drawn fault on a channel that carries one
moves to a free channel of the same sensor (``bench_profiles.free_channel``).
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import tempfile
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_profiles import (  # noqa: E402
    add_profile_argument,
    built_in_faults,
    fmt_counter,
    free_channel,
    profiles_from_args,
)

FT = ("fx", "fy", "fz", "tx", "ty", "tz")
POINTS = ("p1", "p2", "p3", "p4")
SENSORS = ("ft_left", "ft_right", "pressure_left", "pressure_right")
TYPES = ("bias", "drift", "gain", "stuck", "noise", "saturation", "spikes", "delay")
# |k| of a drawn cross-talk: 1.3-2x its documented size in detection_sweep.py (README), 0.05 x fz.
CROSSTALK_RANGE = (0.065, 0.1)

Fault = tuple[str, str, str, str]  # spec, sensor, channel, type


def draw_fault(rnd: random.Random) -> Fault:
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


def draw_crosstalk(rnd: random.Random) -> Fault:
    """A cross-talk fault: a shear force of either F/T sensor reads k x its fz from a random onset."""
    sensor = rnd.choice(("ft_left", "ft_right"))
    ch = rnd.choice(("fx", "fy"))
    k = rnd.choice((-1.0, 1.0)) * round(rnd.uniform(*CROSSTALK_RANGE), 3)
    onset = round(rnd.uniform(2.0, 7.0), 2)
    return f"{sensor}.{ch}:crosstalk:{k}@{onset}", sensor, ch, "crosstalk"


def on_profile(fault: Fault, profile: str) -> Fault:
    """The fault moved off a channel that carries one of the profile's own faults."""
    spec, sensor, ch, kind = fault
    free = free_channel(sensor, ch, profile)
    if free == ch:
        return fault
    return spec.replace(f"{sensor}.{ch}:", f"{sensor}.{free}:", 1), sensor, free, kind


def run_case(case: tuple[str, int, float, list[Fault], str], tmp: str):
    name, seed, duration, faults, profile = case
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
    from grf_audit.audit import run_audit
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    log = Path(tmp) / profile / name / "trial.mcap"
    sim = simulate_trial(
        log, duration_s=duration, seed=seed, faults=[parse_fault(f[0]) for f in faults], profile=profile
    )
    # The profile's own defects are faults the audit must report as well (OUT.faults.json).
    own = [parse_fault(s) for s in built_in_faults(sim.faults_path, [f[0] for f in faults])]
    res = run_audit(log, log.parent / "out", show_progress=False)
    found = [
        (s["sensor"], f["channel"], str(f["type"]), f["start_s"], round(f["magnitude"], 3), f["confidence"])
        for s in res.report["sensors"]
        for f in s["findings"]
    ]
    want = sorted(
        [(sensor, ch, kind) for _, sensor, ch, kind in faults] + [(f.sensor, f.channel, f.type) for f in own]
    )
    right = sorted(f[:3] for f in found) == want and sorted(res.report["verdict"]["faulty"]) == sorted(
        {w[0] for w in want}
    )
    # How each injected fault was found: the types on its sensor and channel (cross-talk may show as another).
    how = [
        ",".join(sorted({f[2] for f in found if f[0] == sensor and f[1] == ch})) or "missed"
        for _, sensor, ch, _ in faults
    ]
    own_how = [
        ",".join(sorted({x[2] for x in found if x[0] == f.sensor and x[1] == f.channel})) or "missed"
        for f in own
    ]
    spec = " + ".join(f[0] for f in faults)
    return name, profile, spec, right, found, res.report["verdict"], how, own_how


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=24, help="trials with a fault")
    ap.add_argument("--healthy", type=int, default=4, help="trials without")
    ap.add_argument("--seed", type=int, default=42, help="draws the faults")
    ap.add_argument("--duration", type=float, default=12.0, help="trial length, s")
    ap.add_argument("--per-trial", type=int, default=1, help="faults per trial, on different sensors (1-4)")
    ap.add_argument("--crosstalk", type=int, default=4, help="trials with one cross-talk fault each")
    ap.add_argument("--jobs", type=int, default=2)
    add_profile_argument(ap)
    args = ap.parse_args()
    try:
        profiles = profiles_from_args(args.profile)
    except ValueError as err:
        ap.error(str(err))
    rnd = random.Random(args.seed)
    if not 1 <= args.per_trial <= len(SENSORS):
        ap.error(f"--per-trial must be 1 to {len(SENSORS)}")
    drawn: list[tuple[str, int, list[Fault]]] = []
    for i in range(args.cases):
        faults: list[Fault] = []
        while len(faults) < args.per_trial:
            f = draw_fault(rnd)
            if all(f[1] != g[1] for g in faults):
                faults.append(f)
        drawn.append((f"fault{i}", 9000 + i, faults))
    for i in range(args.healthy):
        drawn.append((f"healthy{i}", 9500 + i, []))
    # A generator of their own: adding cross-talk trials leaves the draws above as --seed gives them.
    rnd_xt = random.Random(f"crosstalk-{args.seed}")
    for i in range(args.crosstalk):
        drawn.append((f"crosstalk{i}", 9700 + i, [draw_crosstalk(rnd_xt)]))
    cases = [
        (name, seed, args.duration, [on_profile(f, p) for f in faults], p)
        for p in profiles
        for name, seed, faults in drawn
    ]
    right: Counter[tuple[str, str]] = Counter()
    total: Counter[tuple[str, str]] = Counter()
    how_xt: dict[str, Counter[str]] = {p: Counter() for p in profiles}
    how_own: dict[str, Counter[str]] = {p: Counter() for p in profiles}
    with tempfile.TemporaryDirectory(prefix="grf_unseen_") as tmp, ProcessPoolExecutor(args.jobs) as ex:
        for name, profile, spec, ok, found, verdict, how, own_how in ex.map(
            run_case, cases, [tmp] * len(cases)
        ):
            group = "crosstalk" if name.startswith("crosstalk") else "suite"
            right[profile, group] += ok
            total[profile, group] += 1
            if group == "crosstalk":
                how_xt[profile].update(how)
            how_own[profile].update(own_how)
            if not ok:
                print(
                    f"not right: {profile} {name} {spec or 'healthy'} -> faulty {verdict['faulty']}, "
                    f"suspect {verdict['suspect']}; injected found as {how}, the profile's own as {own_how}"
                )
                for f in found:
                    print("    ", f)
    for p in profiles:
        print(
            f"profile {p}: {right[p, 'suite']} of {total[p, 'suite']} trials right ({args.cases} with "
            f"{args.per_trial} fault(s) each, {args.healthy} healthy; {args.duration} s each)"
        )
        if total[p, "crosstalk"]:
            print(
                f"profile {p}: cross-talk {right[p, 'crosstalk']} of {total[p, 'crosstalk']} trials right "
                f"(|k| {CROSSTALK_RANGE[0]:g}-{CROSSTALK_RANGE[1]:g} x fz); injected channel found as "
                f"{fmt_counter(how_xt[p])}"
            )
        if how_own[p]:
            print(f"profile {p}: its own faults (every trial) found as {fmt_counter(how_own[p])}")


if __name__ == "__main__":
    main()
