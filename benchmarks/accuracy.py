"""Accuracy of the contact-force estimate against the simulator's physics truth, by model and gait phase.

    python benchmarks/accuracy.py [--seeds 3] [--duration 10.6] [--smoothing none,zero_lag,kalman]
                                  [--profiles ideal,real,icub] [--models paper,centroidal]

Simulated trials (MuJoCo, noisy sensors as logged) of several seeds and gaits: the nominal gait (0.6 s single
+ 0.2 s double support, 0.15 m steps), a fast gait (0.45 + 0.15 s) and a long-step gait (0.2 m). Every trial
is written to an MCAP log and estimated from it, as ``grf-audit audit`` would. The first 0.3 s are excluded.
Phases are the simulator's true ones (single support: one foot in contact; double: both). Errors are RMS over
the pooled frames of all trials:
- total Fz: sum of both feet's normal force, % of body weight;
- single support: the stance foot's Fx Fy Fz (% BW), its CoP (mm), its contact-point normal forces (N; and
  "obs.": the part the data determine, the null-space twist removed from both);
- double support: the sum of both feet's Fx Fy Fz (% BW): the split is not observable (NOTES.md);
- contact: % of frames where both feet's estimated contact state matches the engine's (all frames).
A second table splits them by phase: total Fz in single and double support more than 50 ms from any true
contact change and within 50 ms of one, the bias part (mean) of the total Fz (a payload the URDF lacks), a
stance foot's Fz near contact changes, a swinging foot's Fz, the stance foot's moments (N m), and the contact
timing: per touchdown and lift-off (the engine's chatter, runs under 20 ms, removed) the nearest estimated
event of its kind, median signed and absolute error (ms; + late) and how many had none within 100 ms.
``--profiles`` simulates the sensors of a real robot (``grf_audit.sim.sensors.PROFILES``: slow jittered
encoders, IMU vibration, a payload, filtered F/T); each frame is then compared with the truth at the instant it
stands for (its regularised sampling time: the stamps themselves on a steady clock), interpolated from the
engine's 1 kHz steps.
Also printed: the iCub recording against its sole wrenches when sample_logs/robots/icub.json exists.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from grf_audit.audit import load_trial
from grf_audit.estimate import Estimates, estimate, to_dataframe

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SKIP_S = 0.3
POINTS = ("p1", "p2", "p3", "p4")
FEET = ("left", "right")
NEAR_S = 0.05  # "near a contact change": within this of a true touchdown or lift-off
MATCH_S = 0.1  # an estimated contact event this far from a true one of its kind does not match it
CHATTER_FRAMES = 20  # true contact runs shorter than this many 1 kHz steps are the engine's chatter


@dataclass
class Errors:
    sq: dict[str, float] = field(default_factory=dict)
    total: dict[str, float] = field(default_factory=dict)
    count: dict[str, int] = field(default_factory=dict)
    timing: dict[str, list[float]] = field(default_factory=dict)  # event kind -> signed errors (s)
    missed: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, err: np.ndarray) -> None:
        err = np.asarray(err, dtype=np.float64)
        err = err[np.isfinite(err)]
        self.sq[key] = self.sq.get(key, 0.0) + float(np.sum(err**2))
        self.total[key] = self.total.get(key, 0.0) + float(np.sum(err))
        self.count[key] = self.count.get(key, 0) + int(err.size)

    def rms(self, key: str) -> float:
        c = self.count.get(key, 0)
        return float(np.sqrt(self.sq[key] / c)) if c else float("nan")

    def mean(self, key: str) -> float:
        c = self.count.get(key, 0)
        return float(self.total[key] / c) if c else float("nan")


def gaits() -> dict[str, dict[str, float]]:
    return {
        "nominal": {},
        "fast": {"single_support_s": 0.45, "double_support_s": 0.15},
        "long-step": {"step_length_m": 0.2},
    }


def simulate(
    out: Path, gait: dict[str, float], seed: int, duration_s: float, profile: str = "ideal"
) -> tuple[Path, pd.DataFrame]:
    from grf_audit.sim import physics
    from grf_audit.sim.gait import GaitParams
    from grf_audit.sim.sensors import sensor_profile
    from grf_audit.sim.simulate import write_trial

    prof = sensor_profile(profile)
    rec = physics.simulate_walk(
        duration_s, seed, gait_params=GaitParams(**gait), model_errors=prof.model_errors()
    )
    res = write_trial(out, rec, seed, profile=prof)
    return res.mcap_path, pd.read_parquet(res.truth_path)


def frame_instants_ns(est: Estimates) -> np.ndarray:
    """The instant each frame of the estimate stands for (log clock, int64 ns): its regularised sampling time,
    the encoders' own instant behind jittered stamps (equal to the stamps on a steady clock)."""
    t = est.kinematics.sample_time_s
    if t is None:
        return est.t_ns.astype(np.int64)
    return np.int64(est.t_ns[0]) + np.round(np.asarray(t) * 1e9).astype(np.int64)


def truth_at(truth: pd.DataFrame, t_ns: np.ndarray) -> pd.DataFrame:
    """The truth (1 kHz) at the estimate's frames: forces linearly interpolated, contacts at the nearest
    control step (the frames of a slow-encoder log fall between them)."""
    tt = truth["t_ns"].to_numpy()
    x = (t_ns - tt[0]).astype(np.float64)
    xt = (tt - tt[0]).astype(np.float64)
    nearest = np.clip(np.searchsorted(tt, t_ns - (np.median(np.diff(tt)) // 2)), 0, tt.size - 1)
    cols: dict[str, np.ndarray] = {"t_ns": t_ns}
    for c in truth.columns:
        if c == "t_ns":
            continue
        v = truth[c].to_numpy()
        cols[c] = v[nearest] if v.dtype == bool else np.interp(x, xt, v.astype(np.float64))
    return pd.DataFrame(cols)


def without_chatter(contact: np.ndarray, min_frames: int) -> np.ndarray:
    """Contact flags with runs (on or off) shorter than ``min_frames`` inside the trial flipped: the engine's
    contacts chatter for a few milliseconds at touchdown, which is not a gait event to time."""
    c = np.asarray(contact, dtype=bool).copy()
    for value in (False, True):
        edges = np.flatnonzero(np.diff(c.astype(np.int8))) + 1
        starts, ends = np.concatenate([[0], edges]), np.concatenate([edges, [c.size]])
        for a, b in zip(starts, ends, strict=True):
            if c[a] == value and b - a < min_frames and a > 0 and b < c.size:
                c[a:b] = not value
    return c


def contact_events(t_ns: np.ndarray, contact: np.ndarray) -> dict[str, np.ndarray]:
    """Touchdown and lift-off instants (ns) of one foot's contact flags."""
    c = np.asarray(contact, dtype=np.int8)
    d = np.diff(c)
    mid = (t_ns[1:] + t_ns[:-1]) // 2  # the change happened between the two frames
    return {"touchdown": mid[d > 0], "liftoff": mid[d < 0]}


def accumulate(
    acc: Errors,
    est_df: pd.DataFrame,
    truth_1khz: pd.DataFrame,
    weight: float,
    null: np.ndarray,
    instants_ns: np.ndarray | None = None,
) -> None:
    """Add one trial's errors. ``instants_ns``: what each estimated frame stands for (``frame_instants_ns``;
    None: its ``t_ns``); the truth is taken there."""
    inst = est_df["t_ns"].to_numpy() if instants_ns is None else instants_ns
    est_df = est_df.assign(t_ns=inst)
    df = truth_at(truth_1khz, inst).merge(est_df, on="t_ns", suffixes=("_t", "_e"))
    df = df[(df.t_ns - df.t_ns.iloc[0]) * 1e-9 >= SKIP_S]
    cl, cr = df["left.contact_t"].to_numpy(), df["right.contact_t"].to_numpy()
    acc.add(
        "contact",
        1.0
        - (
            (df["left.contact_e"] == df["left.contact_t"]) & (df["right.contact_e"] == df["right.contact_t"])
        ).to_numpy(),
    )
    # Frames within NEAR_S of a true contact change (touchdown impacts, lift-off, the estimate's timing).
    tt = truth_1khz["t_ns"].to_numpy()
    changes = np.sort(
        np.concatenate(
            [
                np.concatenate(list(contact_events(tt, truth_1khz[f"{f}.contact"].to_numpy()).values()))
                for f in FEET
            ]
        )
    )
    t = df["t_ns"].to_numpy()
    if changes.size:
        k = (
            np.clip(np.searchsorted(changes, t), 1, changes.size - 1)
            if changes.size > 1
            else np.zeros_like(t)
        )
        gap = np.minimum(np.abs(t - changes[k]), np.abs(t - changes[np.maximum(k - 1, 0)]))
        near = gap < NEAR_S * 1e9
    else:
        near = np.zeros(t.shape[0], dtype=bool)
    phases = {"single": cl ^ cr, "double": cl & cr, "all": cl | cr}
    phases |= {"ss_away": (cl ^ cr) & ~near, "ds_away": cl & cr & ~near, "near": near}
    for ph, m in phases.items():
        sub = df[m]
        err = sum(sub[f"{f}.fz_e"].to_numpy() - sub[f"{f}.fz_t"].to_numpy() for f in FEET)
        acc.add(f"{ph}.total_fz", 100.0 * np.asarray(err) / weight)
    single = df[cl ^ cr]
    for foot in FEET:
        st = single[single[f"{foot}.contact_t"]]
        for c in ("fx", "fy", "fz"):
            acc.add(f"single.{c}", 100.0 * (st[f"{foot}.{c}_e"] - st[f"{foot}.{c}_t"]).to_numpy() / weight)
        for c in ("mx", "my", "mz"):
            acc.add(f"single.{c}", (st[f"{foot}.{c}_e"] - st[f"{foot}.{c}_t"]).to_numpy())
        cop = np.hypot(
            st[f"{foot}.cop_x_e"] - st[f"{foot}.cop_x_t"], st[f"{foot}.cop_y_e"] - st[f"{foot}.cop_y_t"]
        )
        acc.add("single.cop_mm", 1000.0 * cop.to_numpy())
        fe = st[[f"{foot}.{p}.fz_e" for p in POINTS]].to_numpy()
        ft = st[[f"{foot}.{p}.fz_t" for p in POINTS]].to_numpy()
        acc.add("single.points", (fe - ft).ravel())
        proj = np.eye(4) - null @ null.T  # remove the unobservable twist from both
        acc.add("single.points_obs", ((fe - ft) @ proj).ravel())
        # The foot in the air (truly): its ground wrench is zero, what the estimate gives it is its error.
        sw = df[~df[f"{foot}.contact_t"].to_numpy()]
        acc.add("swing.fz", 100.0 * (sw[f"{foot}.fz_e"] - sw[f"{foot}.fz_t"]).to_numpy() / weight)
        nr = df[near & df[f"{foot}.contact_t"].to_numpy()]
        acc.add("near.foot_fz", 100.0 * (nr[f"{foot}.fz_e"] - nr[f"{foot}.fz_t"]).to_numpy() / weight)
        # Contact timing: each true event against the nearest estimated one of the same kind and foot.
        steady = without_chatter(truth_1khz[f"{foot}.contact"].to_numpy(), CHATTER_FRAMES)
        true_ev = contact_events(tt, steady)
        est_ev = contact_events(inst, est_df[f"{foot}.contact"].to_numpy())
        lo = int(inst[0] + SKIP_S * 1e9)
        for kind in ("touchdown", "liftoff"):
            te, ee = true_ev[kind], est_ev[kind]
            for ev in te[(te >= lo) & (te <= inst[-1])]:
                j = int(np.argmin(np.abs(ee - ev))) if ee.size else -1
                if j < 0 or abs(int(ee[j]) - int(ev)) > MATCH_S * 1e9:
                    acc.missed[kind] = acc.missed.get(kind, 0) + 1
                else:
                    acc.timing.setdefault(kind, []).append((int(ee[j]) - int(ev)) * 1e-9)
    double = df[cl & cr]
    for c in ("fx", "fy", "fz"):
        err = sum(double[f"{f}.{c}_e"].to_numpy() - double[f"{f}.{c}_t"].to_numpy() for f in FEET)
        acc.add(f"double.{c}", 100.0 * np.asarray(err) / weight)


TABLE_KEYS = (
    "single.total_fz",
    "double.total_fz",
    "single.fx",
    "single.fy",
    "single.fz",
    "single.cop_mm",
    "single.points",
    "single.points_obs",
    "double.fx",
    "double.fy",
    "double.fz",
)


def timing_ms(e: Errors, kind: str) -> str:
    x = np.asarray(e.timing.get(kind, []), dtype=np.float64) * 1e3
    if x.size == 0:
        return "–"
    return f"{np.median(x):+.1f} / {np.median(np.abs(x)):.1f} ({e.missed.get(kind, 0)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=10.6)
    ap.add_argument("--smoothing", default="none,zero_lag,kalman")
    ap.add_argument("--models", default="paper,centroidal")
    ap.add_argument("--profiles", default="ideal", help="simulator sensor profiles (sim.sensors.PROFILES)")
    ap.add_argument("--no-icub", action="store_true", help="leave out the real iCub recording")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="grf_accuracy_"))
    profiles = args.profiles.split(",")
    variants = [
        (p, m, s) for p in profiles for m in args.models.split(",") for s in args.smoothing.split(",")
    ]
    acc = {v: Errors() for v in variants}
    t0 = time.perf_counter()
    trials = 0
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    for profile in profiles:
        for gname, gait in gaits().items():
            for seed in seeds:
                mcap, truth = simulate(
                    tmp / f"{profile}-{gname}-{seed}.mcap", gait, seed, args.duration, profile
                )
                log, cfg = load_trial(mcap, None)
                for model, smoothing in [(m, s) for p, m, s in variants if p == profile]:
                    est = estimate(log, cfg, model, smoothing=smoothing)
                    weight = est.total_mass_kg * 9.81
                    null = est.feet["left"].point_null_space
                    accumulate(
                        acc[(profile, model, smoothing)],
                        to_dataframe(est, cfg),
                        truth,
                        weight,
                        null,
                        frame_instants_ns(est),
                    )
                trials += 1
                mcap.unlink()
    print(
        f"{trials} simulated trials ({', '.join(gaits())}; profiles {', '.join(profiles)}; seeds "
        f"{seeds.start}..{seeds.stop - 1}; {args.duration} s each; first {SKIP_S} s excluded), "
        f"{time.perf_counter() - t0:.0f} s\n"
    )
    print(
        "| profile | model | smoothing | total Fz SS | total Fz DS | SS stance Fx | Fy | Fz | SS CoP (mm) | "
        "SS points (N) | SS points obs. (N) | DS sum Fx | Fy | Fz | contact (%) |"
    )
    print("|---|---|---|" + "---:|" * 12)
    for (profile, model, smoothing), e in acc.items():
        vals = [e.rms(k) for k in TABLE_KEYS]
        contact = 100.0 * (1.0 - e.sq["contact"] / e.count["contact"])
        print(
            f"| {profile} | {model} | {smoothing} | "
            + " | ".join(f"{v:.2f}" for v in vals)
            + f" | {contact:.2f} |"
        )
    print(
        "\nforces in % of body weight RMS unless stated; SS = single support, DS = double support (true phases)"
    )
    print(
        f"\nBy phase (total Fz: SS and DS more than {NEAR_S * 1e3:.0f} ms from any true contact change, and "
        f"within it; mean = the bias part, % BW; a foot truly in the air: its Fz; stance moments N·m RMS; "
        f"contact timing: median signed / median absolute error (ms), events missed within "
        f"{MATCH_S * 1e3:.0f} ms)"
    )
    print(
        "| profile | model | smoothing | total Fz SS away | DS away | near changes | SS mean | DS mean | "
        "foot Fz near | swing Fz | SS Mx | My | Mz | touchdown | lift-off |"
    )
    print("|---|---|---|" + "---:|" * 12)
    for (profile, model, smoothing), e in acc.items():
        vals = [
            e.rms("ss_away.total_fz"),
            e.rms("ds_away.total_fz"),
            e.rms("near.total_fz"),
            e.mean("single.total_fz"),
            e.mean("double.total_fz"),
            e.rms("near.foot_fz"),
            e.rms("swing.fz"),
            e.rms("single.mx"),
            e.rms("single.my"),
            e.rms("single.mz"),
        ]
        print(
            f"| {profile} | {model} | {smoothing} | "
            + " | ".join(f"{v:.2f}" for v in vals)
            + f" | {timing_ms(e, 'touchdown')} | {timing_ms(e, 'liftoff')} |"
        )
    if not args.no_icub:
        icub()


def icub() -> None:
    cfg_path = REPO / "sample_logs" / "robots" / "icub.json"
    log_path = SHARED / "real_logs" / "icub" / "icub_walk_12s.mcap"
    if not (cfg_path.exists() and log_path.exists()):
        print(f"\niCub: skipped ({cfg_path.relative_to(REPO)} or the recording is absent)")
        return
    log, cfg = load_trial(log_path, cfg_path)
    print(f"\niCub ({log_path.name}) against its own sole wrenches (F/T based: a reference, not truth)")
    print("| model | total Fz | SS stance Fx | Fy | Fz | SS CoP (mm) | DS sum Fz |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for model in ("paper", "centroidal"):
        est = estimate(log, cfg, model)
        weight = est.total_mass_kg * 9.81
        t = (est.t_ns - est.t_ns[0]) * 1e-9
        keep = t >= SKIP_S
        ref = {}
        for s, foot in est.measured_ft_foot.items():
            ref[foot] = est.measured_ft_wrench_sole[s]
        if set(ref) != set(est.feet):
            print(f"| {model} | (no sole wrench for every foot) |")
            continue
        w = est.wrench_sole
        tot = 100 * (w["left"][:, 2] + w["right"][:, 2] - ref["left"][:, 2] - ref["right"][:, 2]) / weight
        ss = keep & ((est.phase == 1) | (est.phase == 2))
        ds = keep & (est.phase == 0)
        cols = []
        for i in range(3):
            err = np.concatenate(
                [w[f][ss & est.feet[f].contact, i] - ref[f][ss & est.feet[f].contact, i] for f in w]
            )
            cols.append(100 * err / weight)
        cop_err = []
        for f in w:
            m = ss & est.feet[f].contact & (ref[f][:, 2] > 0.05 * weight)
            cref = np.column_stack([-ref[f][m, 4], ref[f][m, 3]]) / ref[f][m, 2:3]
            cop_err.append(np.hypot(*(est.feet[f].cop_sole[m] - cref).T))
        ds_fz = (
            100 * (w["left"][ds, 2] + w["right"][ds, 2] - ref["left"][ds, 2] - ref["right"][ds, 2]) / weight
        )
        rms = lambda x: float(np.sqrt(np.nanmean(np.asarray(x) ** 2)))  # noqa: E731
        print(
            f"| {model} | {rms(tot[keep]):.2f} | {rms(cols[0]):.2f} | {rms(cols[1]):.2f} | {rms(cols[2]):.2f} | "
            f"{1000 * rms(np.concatenate(cop_err)):.1f} | {rms(ds_fz):.2f} |"
        )


if __name__ == "__main__":
    main()
