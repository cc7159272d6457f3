"""Fault-detection benchmark on simulated trials, against a naive baseline, in one run.

    python benchmarks/detection.py [--seeds 2] [--duration 10.6] [--model centroidal] [--jobs 2]
                                   [--profile ideal] [--profile real,icub] [--verbose]

The documented detectable size of each fault type comes from the magnitude sweep, ``detection_sweep.py``.

A suite of trials with one injected fault each (every type, on F/T and pressure channels, several magnitudes,
onsets and seeds) and healthy trials. An event is found when the right sensor and channel are flagged with an
interval overlapping the injected one (see ``score``). Prints per fault type: events, recall, precision, type
accuracy, median onset error and median relative magnitude error; and false alarms per hour on healthy
trials. The
naive baseline flags |measured - expected| > 10 % of body weight (forces, pressure) or 10 % of body weight x
half a foot length (torques) for 0.5 s on the same residuals, with no notion of observability.

``--profile`` (repeatable or comma-separated; default ideal) runs the whole suite, healthy and faulty trials,
on each sensor profile of the simulator (``grf_audit.sim.sensors.PROFILES``) and prints one table per profile.
A profile's own sensor defects (those it lists in OUT.faults.json: the icub profile's Fx cross-talk) are
expected findings, not false alarms, and are scored on a line of their own; an event on a channel that carries
one moves to a free channel of the same sensor (``bench_profiles``). Cross-talk events are scored by strict
type ("crosstalk"); the "found as" column says what type each event's earliest finding had.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_profiles import (  # noqa: E402
    add_profile_argument,
    built_in_faults,
    built_in_summary,
    fmt_counter,
    found_as,
    free_channel,
    matches,
    overlaps,
    profiles_from_args,
    split_expected,
)

# (spec template, magnitudes): {m} is the magnitude, {t0} the onset.
SUITE: list[tuple[str, list[float | None]]] = [
    ("ft_right.fz:bias:{m}@{t0}", [25.0, 60.0]),
    ("ft_left.fx:bias:{m}@{t0}", [-25.0]),
    ("ft_left.ty:bias:{m}@{t0}", [4.0]),
    ("ft_left.fz:drift:{m}@{t0}", [8.0]),
    ("ft_right.fz:gain:{m}@{t0}", [1.15, 0.8]),
    ("ft_right.fy:stuck@{t0}", [None]),
    ("ft_left:dropout@{t0}-{t1}", [None]),
    ("ft_right.fz:noise:{m}@{t0}", [20.0]),
    ("ft_left.fz:saturation:{m}@{t0}", [600.0]),
    ("ft_right.fx:spikes:{m}@{t0}", [120.0]),
    ("ft_left.fz:delay:{m}@{t0}", [0.03]),
    ("pressure_left.p2:bias:{m}@{t0}", [30.0]),
    ("pressure_right.p3:stuck@{t0}", [None]),
    ("pressure_left.p1:gain:{m}@{t0}", [1.3]),
    # Last, so that the cases above keep their seeds. Fx and Fy read a share of the sensor's Fz.
    ("ft_left.fx:crosstalk:{m}@{t0}", [-0.1]),
    ("ft_right.fy:crosstalk:{m}@{t0}", [0.08]),
    # A gross lag, beyond the fine lag search (a reading buffered or stamped on receipt).
    ("ft_right.ty:delay:{m}@{t0}", [0.2]),
]
ONSETS = [3.0, 5.0]
# Healthy trials with harder gaits (no fault): the detectors must stay quiet on them too.
HARD_GAITS = {
    "fast": {"single_support_s": 0.45, "double_support_s": 0.15},
    "long": {"step_length_m": 0.2},
    "fast-long": {"single_support_s": 0.45, "double_support_s": 0.15, "step_length_m": 0.2},
}


def _cases(seeds: int, profile: str = "ideal") -> list[tuple[str, int, str | None]]:
    """(name, seed, injected spec or None) of the suite on one profile. The seeds do not depend on the
    profile: a profile changes the sensors (and the payload's physics), not the draw of the trial."""
    cases: list[tuple[str, int, str | None]] = [(f"healthy-{s}", 1000 + s, None) for s in range(seeds * 2)]
    cases += [
        (f"healthy-{g}-{s}", 1100 + 10 * i + s, None) for i, g in enumerate(HARD_GAITS) for s in range(seeds)
    ]
    k = 0
    for tmpl, mags in SUITE:
        for m in mags:
            for s in range(seeds):
                t0 = ONSETS[s % len(ONSETS)]
                spec = _free(tmpl.format(m=m, t0=t0, t1=t0 + 1.0), profile)
                cases.append((spec, 2000 + k, spec))
                k += 1
    return cases


def _free(spec: str, profile: str) -> str:
    """The spec, moved off a channel that carries one of the profile's own faults (``free_channel``)."""
    head, rest = spec.split(":", 1)
    if "." not in head:
        return spec
    sensor, channel = head.split(".")
    return f"{sensor}.{free_channel(sensor, channel, profile)}:{rest}"


def _run_case(args: tuple[str, int, str | None, float, str, str, str]) -> dict:
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    name, seed, spec, duration, model, tmp, profile = args
    log_path = Path(tmp) / f"{profile}-{seed}.mcap"
    gait = next((g for key, g in HARD_GAITS.items() if name.rsplit("-", 1)[0] == f"healthy-{key}"), None)
    res = simulate_trial(
        log_path,
        duration_s=duration,
        seed=seed,
        faults=[parse_fault(spec)] if spec else [],
        gait=gait,
        profile=profile,
    )
    expected = built_in_faults(res.faults_path, [spec] if spec else [])
    found, naive, _ = audit_log(log_path, model)
    for p in Path(tmp).glob(f"{profile}-{seed}.*"):
        p.unlink()
    return {
        "name": name,
        "spec": spec,
        "profile": profile,
        "expected": expected,
        "found": found,
        "naive": naive,
        "duration": duration,
    }


def audit_log(log_path: Path, model: str) -> tuple[list[tuple], list[tuple], list]:
    """The audit's findings on one log (the verdict's ``judge``, as the pipeline runs it, on the trial
    estimated in memory), the naive baseline's, and the residual channels; findings as (sensor, channel, type,
    start_s, end_s, magnitude)."""
    import os

    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
    from grf_audit.audit import load_trial
    from grf_audit.estimate.estimator import estimate
    from grf_audit.robot.model import RobotModel
    from grf_audit.verdict.residuals import ft_residuals, pressure_residuals
    from grf_audit.verdict.run import judge

    log, cfg = load_trial(log_path, None)
    est = estimate(log, cfg, model=model)
    robot = RobotModel.from_config(cfg)
    chans = ft_residuals(est, robot, est.total_mass_kg) + pressure_residuals(est, cfg, est.total_mass_kg)
    findings = judge(log, cfg, model, est, chans, sensor_in_sole=robot.sensor_in_sole).findings
    found = [(f.sensor, f.channel, str(f.type), f.start_s, f.end_s, f.magnitude) for f in findings]
    return found, _naive(chans, log.start_ns), chans


def _naive(chans, start_ns: int) -> list[tuple]:
    out = []
    for ch in chans:
        # 10 % of the channel's load scale: body weight (forces, pressure), body weight x half a foot length
        # (torques).
        thr = 0.1 * ch.load_scale
        bad = np.abs(np.nan_to_num(ch.residual)) > thr
        # 0.5 s of consecutive exceedance
        d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
        for i0, i1 in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True):
            if (ch.t_ns[i1 - 1] - ch.t_ns[i0]) * 1e-9 >= 0.5:
                out.append(
                    (
                        ch.sensor,
                        ch.channel,
                        "offset",
                        (ch.t_ns[i0] - start_ns) * 1e-9,
                        (ch.t_ns[i1 - 1] - start_ns) * 1e-9,
                        0.0,
                    )
                )
    return out


def score(results: list[dict], key: str = "found") -> dict:
    """Per-event figures of trials with one injected fault each (``spec``) and their findings (``key``):
    tuples (sensor, channel, type, start_s, end_s, magnitude).

    An event is found when a finding on its sensor and channel (or ``all``) overlaps its interval
    (``bench_profiles.matches``). A finding on one of the profile's own faults (``expected``, on its very
    channel: ``bench_profiles.on_own``) is neither found nor false; every other finding of the trial is
    false, except a cross-check finding on a faulty pressure array's ``sum``, which names the right sensor but
    no point. Type accuracy is strict: the earliest finding of the injected type (a cross-talk found as a gain
    is found, not typed); ``found_as`` counts the type of each event's earliest finding. Onset error: |start
    of the first such finding - the injected start|. Magnitude error, of the earliest finding of the right
    type, relative: gain of the factor's deviation from 1, saturation of the clip level (either sign),
    dropout of its duration, cross-talk of its coefficient.
    """
    from grf_audit.sim.faults import parse_fault

    n = hit = typed = fp = 0
    onset, mag = [], []
    misses, false = [], []
    how: Counter[str] = Counter()
    for r in results:
        f = parse_fault(r["spec"])
        n += 1
        found = r[key]
        # A finding on a channel the profile itself has faulted is that fault's, not this event's.
        rest, _ = split_expected(found, r.get("expected", []))
        hits = [x for x in rest if matches(x, r["spec"])]
        rest = [x for x in rest if x not in hits]
        others = [
            x
            for x in rest
            if not (x[0] == f.sensor and x[1] == "sum" and overlaps(x[3], x[4], f.start_s, f.end_s))
        ]
        fp += len(others)
        false += [(r["spec"], x) for x in others]
        how[found_as(hits)] += 1
        if not hits:
            misses.append(r["spec"])
            continue
        hit += 1
        onset.append(abs(min(h[3] for h in hits) - f.start_s))
        right = [h for h in hits if h[2] == f.type]
        if not right:
            continue
        typed += 1
        h = min(right, key=lambda h: h[3])
        m = f.magnitude or 0.0  # stuck and dropout have none
        if f.type == "gain":
            mag.append(abs((h[5] - 1.0) - (m - 1.0)) / abs(m - 1.0))
        elif f.type == "dropout" and f.end_s is not None:
            mag.append(abs(h[5] - (f.end_s - f.start_s)) / (f.end_s - f.start_s))
        elif f.type == "saturation":  # clips at +-M: either sign's finding is the level
            mag.append(abs(abs(h[5]) - m) / m)
        elif m and f.type != "stuck":
            mag.append(abs(h[5] - m) / abs(m))
    return {
        "events": n,
        "recall": hit / max(n, 1),
        "precision": hit / max(hit + fp, 1),
        "type_accuracy": typed / max(hit, 1),
        "onset_error_s": float(np.median(onset)) if onset else None,
        "magnitude_error": float(np.median(mag)) if mag else None,
        "magnitude_error_p90": float(np.percentile(mag, 90)) if mag else None,
        "found_as": how,
        "misses": misses,
        "false": false,
    }


def healthy_false(results: list[dict], key: str = "found") -> tuple[list[tuple], float]:
    """False findings on the healthy trials (every finding but the profile's own faults'), and their
    duration, s."""
    false = [(r["name"], x) for r in results for x in split_expected(r[key], r.get("expected", []))[0]]
    return false, sum(r["duration"] for r in results)


def _table(results: list[dict], key: str, profile: str, verbose: bool = False) -> None:
    from grf_audit.sim.faults import parse_fault

    by_type: dict[str, list[dict]] = defaultdict(list)
    healthy = [r for r in results if r["spec"] is None]
    for r in results:
        if r["spec"] is not None:
            by_type[parse_fault(r["spec"]).type].append(r)
    print(f"\n## {key}, profile {profile}\n")
    print(
        "| fault type | events | recall | precision | type accuracy | median onset error s "
        "| median magnitude error | found as |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for t, rs in sorted(by_type.items()):
        s = score(rs, key)
        onset = f"{s['onset_error_s']:.2f}" if s["onset_error_s"] is not None else "-"
        mag = f"{100 * s['magnitude_error']:.0f} %" if s["magnitude_error"] is not None else "-"
        print(
            f"| {t} | {s['events']} | {s['recall']:.2f} | {s['precision']:.2f} | {s['type_accuracy']:.2f} "
            f"| {onset} | {mag} | {fmt_counter(s['found_as'])} |"
        )
        if verbose:
            for m in s["misses"]:
                print(f"    missed {m}")
            for spec, x in s["false"]:
                print(f"    false  {spec}: {x}")
    false, seconds = healthy_false(healthy, key)
    print(
        f"\nfalse findings on healthy trials: {len(false)} in {seconds:.0f} s "
        f"({len(false) / max(seconds / 3600, 1e-9):.0f} per hour)"
    )
    if verbose:
        for name, x in false:
            print(f"    false  {name}: {x}")
    b = built_in_summary(results, key)
    if b["faults"]:
        print(
            f"the profile's own faults (OUT.faults.json, every trial): {b['found']} of {b['faults']} found, "
            f"{b['typed']} of the right type; found as: {fmt_counter(b['found_as'])}"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=10.6)
    ap.add_argument("--model", default="centroidal")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--verbose", action="store_true", help="list the misses and false findings")
    ap.add_argument(
        "--only",
        metavar="TEXT[,TEXT]",
        help="run only the cases whose name contains one of these (e.g. 'drift,healthy'); the others keep "
        "their seeds",
    )
    add_profile_argument(ap)
    args = ap.parse_args()
    try:
        profiles = profiles_from_args(args.profile)
    except ValueError as err:
        ap.error(str(err))
    tmp = tempfile.mkdtemp()
    tasks = [
        (n, s, sp, args.duration, args.model, tmp, p) for p in profiles for n, s, sp in _cases(args.seeds, p)
    ]
    if args.only:
        keys = [k.strip() for k in args.only.split(",") if k.strip()]
        tasks = [t for t in tasks if any(k in t[0] for k in keys)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_run_case, tasks))
    print(
        f"{len(tasks)} trials of {args.duration} s, model {args.model}, profiles {', '.join(profiles)}, "
        f"in {time.perf_counter() - t0:.0f} s"
    )
    for p in profiles:
        mine = [r for r in results if r["profile"] == p]
        _table(mine, "found", p, args.verbose)
        _table(mine, "naive", p)


if __name__ == "__main__":
    main()
