"""Magnitude sweep: each fault type's documented detectable size, on simulated trials.

    python benchmarks/detection_sweep.py [--events 24] [--jobs 1] [--full] [--types bias,gain] [--json OUT]
                                         [--profile ideal] [--profile real,icub]

For every fault type, a ladder of magnitudes from large to small. At each magnitude, ``--events`` trials with
one injected fault each, spread over F/T and pressure channels, onsets (2-6 s), signs, ending and unending
faults, and recordings (8 seeds of the nominal gait, 2 seeds each of a fast, a long-step and a fast long-step
gait). The same events are replayed at every magnitude, so that two magnitudes differ only in size. A
magnitude passes when it meets the issue's targets (``_passes``: recall and precision >= 0.95, type accuracy
>= 0.9, median onset error <= 0.5 s, a bias's size within 15 %); the type's documented detectable size is the
smallest magnitude of the unbroken run of passing ones from the top. The search starts at each ladder's start
level and goes down while the magnitudes pass, up while they fail (``--full``: every magnitude); the start only
saves time. Every recording is also audited healthy: false findings there are false alarms. F/T Mz offsets
have rows of their own (see ``TZ``).

Magnitudes are relative to the channel's load scale (body weight for forces and pressure points, body weight
x half a foot length for torques), so one ladder serves forces and torques; saturation levels are fractions of
the channel's peak reading on that recording (a clip level above it clips nothing); gain is |factor - 1|;
stuck and dropout are durations. Scoring: ``detection.score`` (an event is found when its
sensor and channel, or ``all``, are flagged over an interval overlapping the injected one; any other finding in
the trial is false; onset error = |found start - injected start|; relative magnitude error). The naive
baseline of ``detection.py`` is scored on the same trials.

A trial's physics is simulated once per recording and reused with each injected fault (``write_trial``: the
same sensor noise whatever the fault, as ``simulate_trial`` with that seed gives).

``--profile`` (repeatable or comma-separated; default ideal) runs the sweep on each sensor profile of the
simulator (``grf_audit.sim.sensors.PROFILES``), recordings and faults alike, one table per profile. A
profile's own sensor defects (listed in OUT.faults.json: the icub profile's Fx cross-talk) are expected
findings, neither hits nor false alarms, and the events avoid the channels that carry them
(``bench_profiles``). Cross-talk (``fx`` or ``fy`` reads a share of the sensor's ``fz``) is scored by strict
type; the "found as" column counts each event's earliest finding's type at the size shown, and "any type"
is the smallest size that meets every target but the type accuracy.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_profiles import (  # noqa: E402
    add_profile_argument,
    built_in_channels,
    built_in_faults,
    built_in_summary,
    fmt_counter,
    profiles_from_args,
    split_expected,
)
from detection import HARD_GAITS, audit_log, score  # noqa: E402

SIDES = ("left", "right")
FT_ALL = [f"ft_{s}.{c}" for s in SIDES for c in ("fx", "fy", "fz", "tx", "ty", "tz")]
# Channels that carry the load: Fz (and the pressure points). A scale error elsewhere is a share of a reading
# that stays within a few percent of the channel's load scale (the tipping torques' RMS in stance is about 12 %
# of body weight x half a foot length), below the estimate's stance accuracy until the factor is far off.
FT_LOAD = [f"ft_{s}.fz" for s in SIDES]
# A clip level is a fraction of the channel's own peak: the tipping torques too.
FT_PEAKED = [f"ft_{s}.{c}" for s in SIDES for c in ("fz", "tx", "ty")]
PRESSURE = [f"pressure_{s}.p{k}" for s in SIDES for k in range(1, 5)]
# Cross-talk from Fz into the shear forces, as iCub's soles show (issue 14).
FT_SHEAR = [f"ft_{s}.{c}" for s in SIDES for c in ("fx", "fy")]
SENSORS = [f"ft_{s}" for s in SIDES] + [f"pressure_{s}" for s in SIDES]


@dataclass(frozen=True)
class Ladder:
    ftype: str
    levels: tuple[float, ...]  # large to small
    label: str  # what a level is
    channels: tuple[str, ...]
    start: int  # the level the search starts at (the expected documented size; only saves time)
    ends: bool = True  # half of the events end 2.5-4 s after their onset
    events: int | None = None  # events per level when not --events


# F/T Mz: an offset on it is found, then dropped by crosscheck.drop_estimate_errors (a foot's pressure array
# and F/T sensor agree on Fz, Mx, My, which say nothing about Mz). Its own rows show it until that is fixed.
FT_NO_TZ = [c for c in FT_ALL if not c.endswith(".tz")]
TZ = [c for c in FT_ALL if c.endswith(".tz")]
LADDERS: dict[str, Ladder] = {
    "bias": Ladder("bias", (0.05, 0.03, 0.02, 0.015, 0.01), "x load scale", tuple(FT_NO_TZ + PRESSURE), 2),
    "bias, F/T tz": Ladder("bias", (0.05, 0.02), "x load scale", tuple(TZ), 1, events=8),
    "drift": Ladder(
        "drift", (0.02, 0.01, 0.005, 0.0025), "x load scale per s", tuple(FT_NO_TZ + PRESSURE), 0
    ),
    "drift, F/T tz": Ladder("drift", (0.02,), "x load scale per s", tuple(TZ), 0, events=8),
    "gain": Ladder("gain", (0.3, 0.2, 0.15, 0.1), "|factor - 1|", tuple(FT_LOAD + PRESSURE), 0),
    "stuck": Ladder("stuck", (3.0, 2.0, 1.5, 1.0), "s stuck", tuple(FT_ALL + PRESSURE), 2, ends=False),
    "dropout": Ladder("dropout", (1.0, 0.5, 0.2, 0.1, 0.05), "s missing", tuple(SENSORS), 4, ends=False),
    "noise": Ladder("noise", (0.03, 0.02, 0.015, 0.01), "std x load scale", tuple(FT_ALL + PRESSURE), 2),
    "saturation": Ladder(
        "saturation", (0.5, 0.6, 0.7, 0.8), "clip level x peak", tuple(FT_PEAKED + PRESSURE), 0
    ),
    "spikes": Ladder("spikes", (0.2, 0.12, 0.08, 0.05), "x load scale", tuple(FT_ALL + PRESSURE), 2),
    "delay": Ladder("delay", (0.2, 0.1, 0.05, 0.03, 0.02, 0.015), "s", tuple(FT_ALL + PRESSURE), 4),
    # Last: each row's events are drawn by its index in LADDERS, so the rows above keep theirs.
    "crosstalk": Ladder("crosstalk", (0.15, 0.1, 0.07, 0.05, 0.03), "x fz", tuple(FT_SHEAR), 3),
}
RECORDINGS: list[tuple[str, int]] = [("nominal", s) for s in range(8)] + [
    (g, 10 + s) for g in HARD_GAITS for s in range(2)
]
TARGET = 0.95


@dataclass(frozen=True)
class Event:
    target: str  # "sensor.channel" or "sensor"
    rec: int  # index into RECORDINGS
    onset_s: float
    span_s: float | None  # duration of an ending fault, None: to the end
    sign: float


def _events(row: str, n: int, profile: str = "ideal") -> list[Event]:
    """The row's events; on a profile, none on a channel that carries one of its own faults."""
    lad = LADDERS[row]
    n = lad.events or n
    rng = np.random.default_rng(list(LADDERS).index(row))
    taken = {f"{s}.{c}" for s, c in built_in_channels(profile)}
    chans = [c for c in lad.channels if c not in taken]
    order = rng.permutation(len(RECORDINGS))
    out = []
    for e in range(n):
        span = float(rng.uniform(2.5, 4.0)) if lad.ends and e % 2 == 1 else None
        out.append(
            Event(
                target=chans[e % len(chans)],
                rec=int(order[e % len(order)]),
                onset_s=round(float(rng.uniform(2.0, 6.0)), 2),
                span_s=None if span is None else round(span, 2),
                sign=1.0 if (e // 2) % 2 == 0 else -1.0,
            )
        )
    return out


def _spec(ftype: str, level: float, ev: Event, scales: dict[str, float], peaks: dict[str, float]) -> str:
    t0 = ev.onset_s
    end = None if ev.span_s is None else t0 + ev.span_s
    if ftype in ("stuck", "dropout"):
        end = t0 + level
    scale = scales.get(ev.target, 0.0)
    mag: float | None
    if ftype in ("bias", "drift"):
        mag = ev.sign * level * scale
    elif ftype == "crosstalk":  # a share of fz: no unit, no scale
        mag = ev.sign * level
    elif ftype == "gain":
        mag = 1.0 + ev.sign * level
    elif ftype in ("noise", "spikes"):
        mag = level * scale
    elif ftype == "saturation":
        mag = level * peaks[ev.target]
    elif ftype == "delay":
        mag = level
    else:
        mag = None
    text = f"{ev.target}:{ftype}" + ("" if mag is None else f":{mag:.6g}") + f"@{t0:g}"
    return text + ("" if end is None else f"-{end:g}")


# --- trials (one worker process caches the physics of the recordings it has used) ---

_PHYSICS: dict[tuple[str, int], object] = {}
_TMP = Path(tempfile.mkdtemp(prefix="detection_sweep_"))


def _recording(k: int, profile: str):
    """The physics of recording ``k`` (a profile's payload changes it), simulated once per worker."""
    if (profile, k) not in _PHYSICS:
        from grf_audit.sim import physics
        from grf_audit.sim.gait import GaitParams
        from grf_audit.sim.sensors import sensor_profile

        gait, seed = RECORDINGS[k]
        params = GaitParams(**HARD_GAITS[gait]) if gait in HARD_GAITS else None
        errors = sensor_profile(profile).model_errors()
        _PHYSICS[profile, k] = physics.simulate_walk(
            10.6, 1000 + seed, gait_params=params, model_errors=errors
        )
    return _PHYSICS[profile, k]


Task = tuple[int, str | None, str, str]  # recording, injected spec (None: healthy), model, profile


def _trial(task: Task) -> dict:
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.sensors import sensor_profile
    from grf_audit.sim.simulate import write_trial

    k, spec, model, profile = task
    gait, seed = RECORDINGS[k]
    path = _TMP / f"r{k}-{profile}-{os.getpid()}.mcap"
    res = write_trial(
        path,
        _recording(k, profile),
        1000 + seed,
        [parse_fault(spec)] if spec else [],
        profile=sensor_profile(profile),
    )
    expected = built_in_faults(res.faults_path, [spec] if spec else [])
    found, naive, chans = audit_log(path, model)
    for p in _TMP.glob(f"r{k}-{profile}-{os.getpid()}.*"):
        p.unlink()
    out: dict = {"rec": k, "spec": spec, "found": found, "naive": naive, "expected": expected}
    if spec is None:
        out["scales"] = {f"{c.sensor}.{c.channel}": c.load_scale for c in chans}
        out["peaks"] = {f"{c.sensor}.{c.channel}": float(np.nanmax(np.abs(c.measured))) for c in chans}
    return out


def _run(tasks: list[Task], pool) -> list[dict]:
    if pool is None:
        return [_trial(t) for t in tasks]
    # Tasks of one recording together, so that a worker reuses its physics.
    chunk = max(1, len(tasks) // 8)
    return list(pool.map(_trial, sorted(tasks, key=lambda t: (t[3], t[0])), chunksize=chunk))


# --- scoring (detection.score) ---


def _passes(s: dict, ftype: str, typed: bool = True) -> bool:
    """The issue's targets at one magnitude: recall and precision >= 0.95, type accuracy >= 0.9, median onset
    error <= 0.5 s; a bias's magnitude within 15 % (median). ``typed=False``: all but the type accuracy (and
    the bias's magnitude, which is that of a finding of the right type)."""
    mag_ok = (
        not typed or ftype != "bias" or (s["magnitude_error"] is not None and s["magnitude_error"] <= 0.15)
    )
    return (
        s["recall"] >= TARGET
        and s["precision"] >= TARGET
        and (not typed or s["type_accuracy"] >= 0.9)
        and s["onset_error_s"] is not None
        and s["onset_error_s"] <= 0.5
        and mag_ok
    )


def _fmt(v, pct=False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.0f} %" if pct else f"{v:.2f}"


def _size(ftype: str, level: float, scales: dict[str, float]) -> str:
    """A level in the channels' own units."""
    force, torque = scales["ft_left.fz"], scales["ft_left.tx"]
    if ftype in ("bias", "noise", "spikes"):
        return f"{100 * level:g} % ({level * force:.0f} N, {level * torque:.1f} N*m)"
    if ftype == "drift":
        return f"{100 * level:g} %/s ({level * force:.0f} N/s, {level * torque:.1f} N*m/s)"
    if ftype == "gain":
        return f"factor 1 +- {level:g}"
    if ftype == "crosstalk":
        return f"{level:g} x fz ({level * force:.0f} N at body weight)"
    if ftype == "saturation":
        return f"clip at {level:g} x peak"
    if ftype == "delay":
        return f"{1e3 * level:.0f} ms"
    return f"{level:g} s"


def _smallest(res: dict[int, tuple[dict, dict]], ftype: str, typed: bool = True) -> int | None:
    """The index of the smallest passing level with every evaluated larger one passing too."""
    best = None
    for i in sorted(res):
        if not _passes(res[i][0], ftype, typed):
            break
        best = i
    return best


def _sweep(profile: str, args: argparse.Namespace, pool, t_start: float) -> dict:
    """Every requested row's ladder on one profile; prints its progress and table, returns its results."""
    healthy = _run([(k, None, args.model, profile) for k in range(len(RECORDINGS))], pool)
    scales = healthy[0]["scales"]
    peaks = {h["rec"]: h["peaks"] for h in healthy}
    n_trials = len(healthy)
    done: dict[str, dict[int, tuple[dict, dict]]] = defaultdict(dict)

    def evaluate(row: str, i: int, events: list[Event]) -> bool:
        nonlocal n_trials
        ftype, level = LADDERS[row].ftype, LADDERS[row].levels[i]
        tasks: list[Task] = [
            (ev.rec, _spec(ftype, level, ev, scales, peaks[ev.rec]), args.model, profile) for ev in events
        ]
        results = _run(tasks, pool)
        s = score(results)
        naive = score(results, "naive")
        n_trials += len(tasks)
        done[row][i] = (s, naive)
        print(
            f"{profile:8s} {row:14s} {level:<7g} recall {s['recall']:.2f} precision {s['precision']:.2f} "
            f"type {s['type_accuracy']:.2f} onset {_fmt(s['onset_error_s'])} s "
            f"magnitude {_fmt(s['magnitude_error'], True)} (p90 {_fmt(s['magnitude_error_p90'], True)}) "
            f"naive {naive['recall']:.2f}/{naive['precision']:.2f} found as {fmt_counter(s['found_as'])} "
            f"[{time.perf_counter() - t_start:.0f} s]",
            flush=True,
        )
        if args.verbose:
            for m in s["misses"]:
                print(f"    missed {m}")
            for spec, x in s["false"]:
                print(f"    false  {spec}: {x}")
        return _passes(s, ftype)

    rows = [r for r in LADDERS if LADDERS[r].ftype in args.types.split(",")]
    for row in rows:
        lad = LADDERS[row]
        events = _events(row, args.events, profile)
        if args.full:
            for i in range(len(lad.levels)):
                evaluate(row, i, events)
            continue
        # Down from the start level while the magnitudes pass; up from it while they fail.
        i = lad.start
        if evaluate(row, i, events):
            while i + 1 < len(lad.levels) and evaluate(row, i + 1, events):
                i += 1
        else:
            while i > 0 and not evaluate(row, i - 1, events):
                i -= 1
    # A profile's own faults are expected findings on every recording, not false alarms.
    false_healthy = [
        (RECORDINGS[h["rec"]], x) for h in healthy for x in split_expected(h["found"], h["expected"])[0]
    ]
    naive_healthy = sum(len(split_expected(h["naive"], h["expected"])[0]) for h in healthy)
    print(f"\n{n_trials} trials of 10.6 s, model {args.model}, profile {profile}\n")
    print(
        "| fault type | documented size | channels | events | recall | precision | type accuracy "
        "| median onset error (s) | median magnitude error | found as | any type "
        "| naive recall / precision | next size down: recall / precision / type / onset |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---|---|---|---|")
    for row, res in done.items():
        lad = LADDERS[row]
        ftype = lad.ftype
        best = _smallest(res, ftype)
        untyped = _smallest(res, ftype, typed=False)
        nxt = "-"
        if best is not None and best + 1 in res:
            s = res[best + 1][0]
            nxt = (
                f"{_size(ftype, lad.levels[best + 1], scales)}: {s['recall']:.2f} / {s['precision']:.2f}"
                f" / {_fmt(s['type_accuracy'])} / {_fmt(s['onset_error_s'])} s"
            )
        chans = f"{len(lad.channels)} on {len({c.split('.')[0] for c in lad.channels})} sensors"
        # Not reached: the figures at the largest magnitude tried.
        shown = best if best is not None else min(res)
        size = _size(ftype, lad.levels[shown], scales)
        s, naive = res[shown]
        any_type = "-" if untyped is None else f"{lad.levels[untyped]:g}"
        if untyped is not None and max(res) == untyped and untyped + 1 < len(lad.levels):
            any_type += " (smallest tried)"
        print(
            f"| {row} | {size if best is not None else 'not reached at ' + size} | {chans} | {s['events']} "
            f"| {s['recall']:.2f} | {s['precision']:.2f} | {s['type_accuracy']:.2f} "
            f"| {_fmt(s['onset_error_s'])} | {_fmt(s['magnitude_error'], True)} "
            f"| {fmt_counter(s['found_as'])} | {any_type} "
            f"| {naive['recall']:.2f} / {naive['precision']:.2f} | {nxt} |"
        )
    print(
        f"\nhealthy recordings, profile {profile}: {len(healthy)} ({10.6 * len(healthy):.0f} s): "
        f"{len(false_healthy)} false findings {false_healthy[:5]}; naive baseline: {naive_healthy}"
    )
    b = built_in_summary(healthy)
    if b["faults"]:
        print(
            f"the profile's own faults on the healthy recordings: {b['found']} of {b['faults']} found, "
            f"{b['typed']} of the right type; found as: {fmt_counter(b['found_as'])}"
        )
    if args.verbose:
        for rec, x in false_healthy:
            print(f"    false  {rec}: {x}")
    rows_out = {t: {LADDERS[t].levels[i]: v for i, v in r.items()} for t, r in done.items()}
    return {"trials": n_trials, "rows": rows_out, "false_healthy": false_healthy}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=24, help="events per magnitude")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--model", default="centroidal")
    ap.add_argument("--full", action="store_true", help="every magnitude (default: down from the start level")
    ap.add_argument("--types", default=",".join(dict.fromkeys(lad.ftype for lad in LADDERS.values())))
    ap.add_argument("--json", type=Path, help="write every result here")
    ap.add_argument("--verbose", action="store_true", help="list the misses and false findings")
    add_profile_argument(ap)
    args = ap.parse_args()
    try:
        profiles = profiles_from_args(args.profile)
    except ValueError as err:
        ap.error(str(err))
    t_start = time.perf_counter()
    pool = None
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(args.jobs)
    out = {p: _sweep(p, args, pool, t_start) for p in profiles}
    if pool is not None:
        pool.shutdown()
    trials = sum(o["trials"] for o in out.values())
    print(f"\n{trials} trials of 10.6 s in {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
