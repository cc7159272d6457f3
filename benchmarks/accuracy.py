"""Accuracy of the contact-force estimate against the simulator's physics truth, by model and gait phase.

    python benchmarks/accuracy.py [--seeds 3] [--duration 10.6] [--smoothing none,zero_lag,kalman]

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
Also printed: the iCub recording against its sole wrenches when sample_logs/robots/icub.json exists.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from grf_audit.audit import load_trial
from grf_audit.estimate import estimate, to_dataframe

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SKIP_S = 0.3
POINTS = ("p1", "p2", "p3", "p4")


@dataclass
class Errors:
    sq: dict[str, float]
    count: dict[str, int]

    def add(self, key: str, err: np.ndarray) -> None:
        err = err[np.isfinite(err)]
        self.sq[key] = self.sq.get(key, 0.0) + float(np.sum(err**2))
        self.count[key] = self.count.get(key, 0) + int(err.size)

    def rms(self, key: str) -> float:
        c = self.count.get(key, 0)
        return float(np.sqrt(self.sq[key] / c)) if c else float("nan")


def gaits() -> dict[str, dict[str, float]]:
    return {
        "nominal": {},
        "fast": {"single_support_s": 0.45, "double_support_s": 0.15},
        "long-step": {"step_length_m": 0.2},
    }


def simulate(out: Path, gait: dict[str, float], seed: int, duration_s: float) -> tuple[Path, pd.DataFrame]:
    from grf_audit.sim import physics
    from grf_audit.sim.gait import GaitParams
    from grf_audit.sim.simulate import write_trial

    rec = physics.simulate_walk(duration_s, seed, gait_params=GaitParams(**gait))
    res = write_trial(out, rec, seed)
    return res.mcap_path, pd.read_parquet(res.truth_path)


def accumulate(
    acc: Errors, est_df: pd.DataFrame, truth: pd.DataFrame, weight: float, null: np.ndarray
) -> None:
    df = truth.merge(est_df, on="t_ns", suffixes=("_t", "_e"))
    df = df[(df.t_ns - df.t_ns.iloc[0]) * 1e-9 >= SKIP_S]
    cl, cr = df["left.contact_t"].to_numpy(), df["right.contact_t"].to_numpy()
    acc.add(
        "contact",
        1.0
        - (
            (df["left.contact_e"] == df["left.contact_t"]) & (df["right.contact_e"] == df["right.contact_t"])
        ).to_numpy(),
    )
    phases = {"single": cl ^ cr, "double": cl & cr, "all": cl | cr}
    for ph, m in phases.items():
        sub = df[m]
        err = sum(sub[f"{f}.fz_e"].to_numpy() - sub[f"{f}.fz_t"].to_numpy() for f in ("left", "right"))
        acc.add(f"{ph}.total_fz", 100.0 * np.asarray(err) / weight)
    single = df[cl ^ cr]
    for foot in ("left", "right"):
        st = single[single[f"{foot}.contact_t"]]
        for c in ("fx", "fy", "fz"):
            acc.add(f"single.{c}", 100.0 * (st[f"{foot}.{c}_e"] - st[f"{foot}.{c}_t"]).to_numpy() / weight)
        cop = np.hypot(
            st[f"{foot}.cop_x_e"] - st[f"{foot}.cop_x_t"], st[f"{foot}.cop_y_e"] - st[f"{foot}.cop_y_t"]
        )
        acc.add("single.cop_mm", 1000.0 * cop.to_numpy())
        fe = st[[f"{foot}.{p}.fz_e" for p in POINTS]].to_numpy()
        ft = st[[f"{foot}.{p}.fz_t" for p in POINTS]].to_numpy()
        acc.add("single.points", (fe - ft).ravel())
        proj = np.eye(4) - null @ null.T  # remove the unobservable twist from both
        acc.add("single.points_obs", ((fe - ft) @ proj).ravel())
    double = df[cl & cr]
    for c in ("fx", "fy", "fz"):
        err = sum(
            double[f"{f}.{c}_e"].to_numpy() - double[f"{f}.{c}_t"].to_numpy() for f in ("left", "right")
        )
        acc.add(f"double.{c}", 100.0 * np.asarray(err) / weight)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.6)
    ap.add_argument("--smoothing", default="none,zero_lag,kalman")
    ap.add_argument("--models", default="paper,centroidal")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="grf_accuracy_"))
    variants = [(m, s) for m in args.models.split(",") for s in args.smoothing.split(",")]
    acc = {v: Errors({}, {}) for v in variants}
    t0 = time.perf_counter()
    trials = 0
    for gname, gait in gaits().items():
        for seed in range(args.seeds):
            mcap, truth = simulate(tmp / f"{gname}-{seed}.mcap", gait, seed, args.duration)
            log, cfg = load_trial(mcap, None)
            for model, smoothing in variants:
                est = estimate(log, cfg, model, smoothing=smoothing)
                weight = est.total_mass_kg * 9.81
                null = est.feet["left"].point_null_space
                accumulate(acc[(model, smoothing)], to_dataframe(est, cfg), truth, weight, null)
            trials += 1
    print(
        f"{trials} simulated trials ({', '.join(gaits())}; seeds 0..{args.seeds - 1}; {args.duration} s each; "
        f"first {SKIP_S} s excluded), {time.perf_counter() - t0:.0f} s\n"
    )
    print(
        "| model | smoothing | total Fz SS | total Fz DS | SS stance Fx | Fy | Fz | SS CoP (mm) | SS points (N) | "
        "SS points obs. (N) | DS sum Fx | Fy | Fz | contact (%) |"
    )
    print("|---|---|" + "---:|" * 12)
    for (model, smoothing), e in acc.items():
        vals = [
            e.rms(k)
            for k in (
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
        ]
        contact = 100.0 * (1.0 - e.sq["contact"] / e.count["contact"])
        print(f"| {model} | {smoothing} | " + " | ".join(f"{v:.2f}" for v in vals) + f" | {contact:.2f} |")
    print(
        "\nforces in % of body weight RMS unless stated; SS = single support, DS = double support (true phases)"
    )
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
