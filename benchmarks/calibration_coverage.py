"""Coverage of the calibration's 95 % intervals on simulated trials, against the simulator's own truth.

    python benchmarks/calibration_coverage.py [--seeds 4] [--profiles ideal,real] [--duration 10.6] [--jobs 2]

Per profile, ``2 * seeds`` healthy trials and ``seeds`` trials of each fault of FAULTS (one fault a trial, onsets
alternating between 3 and 5 s) are simulated, audited in memory (``grf_audit.verdict.run.judge``, what
``grf-audit audit`` computes) and each F/T channel's calibration scored against the truth:
- offset: the offset the sensor model drew for that channel (``OUT.truth.parquet``'s attrs,
  ``grf_audit.sim.simulate.sensor_offsets``), plus an injected bias active over the whole fit, times an injected
  gain (it scales the reading, offset included), plus an injected drift's growth up to the fit's start;
- gain: 1, or the injected factor;
- drift rate: the injected rate, where the calibration reports a drift.
A fit that starts before an injected fault's onset mixes two sensors (the truth is not one value): such channels
are counted apart ("mixed") and not scored. Channels under a profile's cross-talk (fx reading k * fz) are not
scored either: an offset-and-gain fit does not model it. Prints, per profile and channel (both sensors
pooled), how often the interval holds the truth, over all channels and over the determined ones, the share
determined and the determined ones' median half-width; the same for the gains; then the drift rates.
~3-5 s a trial on one core (the default, 64 trials on 2 jobs: 3-6 min).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
# (spec template, magnitude): {m} the magnitude, {t0} the onset. Sizes as in benchmarks/detection.py.
FAULTS = [
    ("ft_right.fz:bias:{m}@{t0}", 60.0),
    ("ft_left.fx:bias:{m}@{t0}", -25.0),
    ("ft_left.ty:bias:{m}@{t0}", 4.0),
    ("ft_left.fz:drift:{m}@{t0}", 8.0),
    ("ft_right.fx:drift:{m}@{t0}", 3.0),
    ("ft_right.fz:gain:{m}@{t0}", 0.8),
    ("ft_left.fx:crosstalk:{m}@{t0}", -0.1),
    ("ft_right.fy:crosstalk:{m}@{t0}", 0.06),
]
ONSETS = (3.0, 5.0)


def _cases(seeds: int, profiles: list[str]) -> list[tuple[str, int, str | None, str]]:
    cases: list[tuple[str, int, str | None, str]] = []
    for p, profile in enumerate(profiles):
        base = 5000 + 1000 * p
        cases += [(f"{profile}-healthy-{s}", base + s, None, profile) for s in range(2 * seeds)]
        for i, (tmpl, m) in enumerate(FAULTS):
            for s in range(seeds):
                spec = tmpl.format(m=m, t0=ONSETS[s % len(ONSETS)])
                cases.append((f"{profile}-{spec}", base + 100 + 10 * i + s, spec, profile))
    return cases


def _run_case(args: tuple[str, int, str | None, str, float, str]) -> dict[str, Any]:
    import os

    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")
    from grf_audit.audit import load_trial
    from grf_audit.estimate.estimator import estimate
    from grf_audit.robot.model import RobotModel
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.sensors import sensor_profile
    from grf_audit.sim.simulate import sensor_offsets, simulate_trial
    from grf_audit.verdict.residuals import ft_residuals, pressure_residuals
    from grf_audit.verdict.run import judge

    name, seed, spec, profile, duration, tmp = args
    log_path = Path(tmp) / f"{seed}.mcap"
    faults = [parse_fault(spec)] if spec else []
    res = simulate_trial(log_path, duration_s=duration, seed=seed, faults=faults, profile=profile)
    offsets = sensor_offsets(res.truth_path)
    log, cfg = load_trial(log_path, None)
    est = estimate(log, cfg, model="centroidal")
    chans = ft_residuals(est, RobotModel.from_config(cfg), est.total_mass_kg) + pressure_residuals(
        est, cfg, est.total_mass_kg
    )
    verdict = judge(log, cfg, "centroidal", est, chans)
    for p in Path(tmp).glob(f"{seed}.*"):
        p.unlink()
    crosstalk = {
        (s, c)
        for s in ("ft_left", "ft_right")
        for c, k in zip(("fx", "fy"), sensor_profile(profile).ft_crosstalk, strict=True)
        if k != 0.0
    }
    rows = []
    xt_faults = {(f.sensor, ch): f.magnitude for f in faults if f.type == "crosstalk" for ch in f.channels}
    for c in verdict.calibration:
        mixed = (c.sensor, c.channel) in crosstalk or (c.sensor, c.channel) in xt_faults
        rows.append(_score(c, offsets[c.sensor][c.channel], faults, mixed))
    # Cross-talk coefficients, the profile's own and the injected, against the cross-talk finding's interval.
    truth = {k: v for k, v in zip(("fx", "fy"), sensor_profile(profile).ft_crosstalk, strict=True) if v}
    expected = {(s, c): k for s in ("ft_left", "ft_right") for c, k in truth.items()} | xt_faults
    for (sensor, channel), k in expected.items():
        found = [f for f in verdict.findings if f.sensor == sensor and f.channel == channel and f.ci95]
        row = {"sensor": sensor, "channel": channel, "crosstalk_found": bool(found), "mixed": False}
        if found:
            row["crosstalk_in"] = bool(abs(found[0].magnitude - k) <= found[0].ci95)
            row["text"] = f"crosstalk {found[0].magnitude:+.4f} ± {found[0].ci95:.4f} (true {k:+.4f})"
        rows.append(row)
    return {"name": name, "profile": profile, "rows": rows}


def _score(c: Any, drawn: float, faults: list[Any], crosstalk: bool) -> dict[str, Any]:
    """One channel's calibration against the truth (module docstring)."""
    row: dict[str, Any] = {"sensor": c.sensor, "channel": c.channel, "determined": c.determined}
    fault = next((f for f in faults if f.sensor == c.sensor and c.channel in f.channels), None)
    true_offset, true_gain, true_rate = drawn, 1.0, None
    mixed = crosstalk
    if fault is not None:
        starts_before = c.from_s < fault.start_s - 0.05  # the fit runs over frames before the onset
        if fault.type == "bias":
            mixed |= starts_before
            true_offset += fault.magnitude
        elif fault.type == "gain":
            mixed |= starts_before
            true_offset *= fault.magnitude
            true_gain = fault.magnitude
        elif fault.type == "drift":
            true_rate = fault.magnitude
            if c.drift is None:
                mixed = True  # a drifting offset without a reported drift has no one true value
            else:
                mixed |= c.drift.since_s < fault.start_s - 0.05
                true_offset += fault.magnitude * max(c.drift.since_s - fault.start_s, 0.0)
    row["mixed"] = mixed
    row["text"] = (
        f"offset {c.offset:+.4g} ± {c.offset_ci95:.3g} (true {true_offset:+.4g}), gain {c.gain} ± {c.gain_ci95} "
        f"(true {true_gain}), drift {c.drift}"
    )
    row["offset_in"] = bool(abs(c.offset - true_offset) <= c.offset_ci95)
    row["offset_determined"] = c.offset_determined
    row["offset_halfwidth"] = c.offset_ci95
    if c.gain is not None:
        row["gain_in"] = bool(abs(c.gain - true_gain) <= (c.gain_ci95 or 0.0))
        row["gain_determined"] = c.gain_determined
    if true_rate is not None:
        row["rate_found"] = c.drift is not None and c.drift.rate_ci95 is not None
        row["rate_in"] = row["rate_found"] and bool(abs(c.drift.rate - true_rate) <= c.drift.rate_ci95)
    elif c.drift is not None:
        row["false_drift"] = True
    return row


def _pct(k: int, n: int) -> str:
    return f"{k}/{n} ({100.0 * k / n:.0f} %)" if n else "–"


def report(results: list[dict[str, Any]]) -> str:
    lines = []
    by: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        for row in r["rows"]:
            if "crosstalk_found" not in row:
                by[(r["profile"], row["channel"])].append(row)
    lines.append(
        "| profile | channel | offset in its 95 % interval | of the determined | offset determined | median ± "
        "| gain in its 95 % interval | of the determined | gain determined | not scored |"
    )
    lines.append("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for (profile, ch), rows in sorted(by.items(), key=lambda kv: (kv[0][0], CHANNELS.index(kv[0][1]))):
        scored = [r for r in rows if not r["mixed"]]
        det = [r for r in scored if r["offset_determined"]]
        gains = [r for r in scored if "gain_in" in r]
        gdet = [r for r in gains if r["gain_determined"]]
        unit = "N" if ch.startswith("f") else "N·m"
        hw = [r["offset_halfwidth"] for r in det]
        lines.append(
            f"| {profile} | {ch} | {_pct(sum(r['offset_in'] for r in scored), len(scored))} "
            f"| {_pct(sum(r['offset_in'] for r in det), len(det))} | {_pct(len(det), len(scored))} "
            f"| {f'{np.median(hw):.2g} {unit}' if hw else '–'} "
            f"| {_pct(sum(r['gain_in'] for r in gains), len(gains))} "
            f"| {_pct(sum(r['gain_in'] for r in gdet), len(gdet))} | {_pct(len(gdet), len(gains))} "
            f"| {len(rows) - len(scored)} |"
        )
    for profile in sorted({r["profile"] for r in results}):
        rates = [row for r in results if r["profile"] == profile for row in r["rows"] if "rate_found" in row]
        false = sum(
            1 for r in results if r["profile"] == profile for row in r["rows"] if row.get("false_drift")
        )
        n_ch = sum(
            1 for r in results if r["profile"] == profile for row in r["rows"] if "crosstalk_found" not in row
        )
        lines.append(
            f"\n{profile}: drift rate reported on {_pct(sum(r['rate_found'] for r in rates), len(rates))} of the "
            f"drifting channels, its interval holding the injected rate on "
            f"{_pct(sum(r['rate_in'] for r in rates), len(rates))}; a drift reported on {false} of the "
            f"{n_ch - len(rates)} other channels"
        )
        xt = [
            row for r in results if r["profile"] == profile for row in r["rows"] if "crosstalk_found" in row
        ]
        if xt:
            found = [row for row in xt if row["crosstalk_found"]]
            lines.append(
                f"{profile}: cross-talk found on {_pct(len(found), len(xt))} of the coupled channels, its "
                f"coefficient in its 95 % interval on {_pct(sum(row['crosstalk_in'] for row in found), len(found))}"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="seeds per fault (twice as many healthy trials)")
    ap.add_argument("--profiles", default="ideal,real", help="sensor profiles, comma-separated")
    ap.add_argument("--duration", type=float, default=10.6)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--misses", action="store_true", help="list every scored channel whose truth is outside")
    a = ap.parse_args()
    profiles = [p.strip() for p in a.profiles.split(",") if p.strip()]
    cases = _cases(a.seeds, profiles)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="calib-coverage-") as tmp:
        args = [(n, s, spec, prof, a.duration, tmp) for n, s, spec, prof in cases]
        if a.jobs > 1:
            with ProcessPoolExecutor(a.jobs) as pool:
                results = list(pool.map(_run_case, args))
        else:
            results = [_run_case(x) for x in args]
    print(report(results))
    if a.misses:
        for r in results:
            for row in r["rows"]:
                if "crosstalk_found" in row:
                    if not row.get("crosstalk_in", False):
                        print(
                            f"miss: {r['name']} {row['sensor']}.{row['channel']}: {row.get('text', 'not found')}"
                        )
                    continue
                out = not row["offset_in"] or not (row.get("gain_in", True) or not row["gain_determined"])
                if (out and not row["mixed"]) or not row.get("rate_in", True):
                    print(f"miss: {r['name']} {row['sensor']}.{row['channel']}: {row['text']}")
    print(f"\n{len(cases)} trials of {a.duration:g} s in {time.perf_counter() - t0:.0f} s ({a.jobs} jobs)")


if __name__ == "__main__":
    main()
