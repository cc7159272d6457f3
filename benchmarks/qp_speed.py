"""Speed of the QP stage (QP (13), then QP (20)) and its agreement with the CVXPY reference, in one run.

    python benchmarks/qp_speed.py [--log sample_logs/walk_healthy.mcap] [--reference-frames 1500]

The frames are a real estimate's: every frame of a (simulated) walking trial, after kinematics and contact
detection. Methods, each on the same frames:
- cvxpy (no parameters): a new CVXPY problem per frame, constants baked in, solved by Clarabel;
- cvxpy (parameters): the estimator's CVXPY model (``build_wrench_qp``), parameters set per frame: the reference;
- daqp / osqp loop: a dedicated QP solver per frame on the same matrices (skipped if not installed);
- ours: ``solve_wrench_qp(method="auto")`` / ``solve_point_qp``: vectorised closed form + active set, on all
  frames (tiled to at least 100,000), timed including building the matrices from the poses.
The per-frame loops run on a random subset of frames (``--reference-frames``; the unparametrised CVXPY on a
fifth of it); deviations are taken on that subset against the parametrised CVXPY solution:
objective relative to its scale ``||d||^2`` (the objective at N = 0), constraint violation ``max(G N)+``
relative to ``||d||``, and the largest wrench difference in % of the body weight.
Runs on one core (BLAS threads pinned to 1 before NumPy loads).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import contextlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

import cvxpy as cp  # noqa: E402
import numpy as np  # noqa: E402

from grf_audit.audit import load_trial  # noqa: E402
from grf_audit.estimate.align import align  # noqa: E402
from grf_audit.estimate.contact import detect_contact  # noqa: E402
from grf_audit.estimate.estimator import newton_euler_rhs  # noqa: E402
from grf_audit.estimate.kinematics import GRAVITY_M_S2, compute_kinematics  # noqa: E402
from grf_audit.estimate.odometry import LegOdometry  # noqa: E402
from grf_audit.estimate.point_qp import build_point_qp, solve_point_qp  # noqa: E402
from grf_audit.estimate.wrench_qp import (  # noqa: E402
    CLARABEL_TOLERANCES,
    build_wrench_qp,
    newton_euler_matrix,
    regularization_matrix,
    solve_wrench_qp,
)
from grf_audit.robot.model import RobotModel  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", default=str(REPO / "sample_logs" / "walk_healthy.mcap"))
    ap.add_argument("--reference-frames", type=int, default=1500)
    ap.add_argument("--model", default="centroidal")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    log, cfg = load_trial(args.log, None)
    robot = RobotModel.from_config(cfg)
    aligned = align(log, robot)
    kin = compute_kinematics(aligned, robot)
    contact = detect_contact(kin, cfg)
    kin = LegOdometry().advance(kin, contact.contact)
    d = newton_euler_rhs(kin, args.model)
    on = contact.contact
    feet = tuple(cfg.feet)
    com = kin.com_world
    pos = {f: kin.sole[f].position_world for f in feet}
    rot = {f: kin.sole[f].rotation_world for f in feet}
    weight = kin.total_mass_kg * GRAVITY_M_S2
    qp = build_wrench_qp(cfg)
    n = d.shape[0]
    loaded = np.flatnonzero(np.any(np.stack([on[f] for f in feet]), axis=0) & np.all(np.isfinite(d), axis=1))
    rng = np.random.default_rng(args.seed)
    ref_idx = np.sort(rng.choice(loaded, min(args.reference_frames, loaded.size), replace=False))

    def sub(idx: np.ndarray) -> tuple:
        return (com[idx], {f: pos[f][idx] for f in feet}, {f: rot[f][idx] for f in feet}, d[idx])

    print(f"{Path(args.log).name}: {n} frames, {loaded.size} with a foot in contact; model {args.model}")
    print(f"reference: CVXPY with parameters on {ref_idx.size} random loaded frames\n")

    # Reference: the estimator's own CVXPY model.
    t0 = time.perf_counter()
    ref = solve_wrench_qp(qp, *sub(ref_idx), {f: on[f][ref_idx] for f in feet}, method="cvxpy")
    ref_fps = ref_idx.size / (time.perf_counter() - t0)

    # Per-frame matrices of QP (13) on the reference subset: C, W (with the reference's per-frame ZMP split,
    # S = sqrt(k share), as the estimator builds it), G, and the feet in contact.
    frames = []
    for j, k in enumerate(ref_idx):
        subset = tuple(f for f in feet if on[f][k])
        c = np.concatenate(
            [newton_euler_matrix(com[k : k + 1], pos[f][k : k + 1], rot[f][k : k + 1])[0] for f in subset],
            axis=1,
        )
        scale = None
        if ref.share is not None and len(subset) > 1:
            scale = np.sqrt(len(subset) * np.array([[ref.share[f][j] for f in subset]]))
        w = regularization_matrix(c[None], qp.regularization, qp.regularize, scale)[0]
        frames.append((subset, c, d[k], w, qp.problems[subset].g))
    x_ref = [np.concatenate([ref.wrench_sole[f][j] for f in fr[0]]) for j, fr in enumerate(frames)]

    rows: list[tuple[str, int, float, list[np.ndarray]]] = [
        ("cvxpy, parameters (reference)", ref_idx.size, ref_fps, x_ref)
    ]

    m_np = max(1, ref_idx.size // 5)
    t0 = time.perf_counter()
    xs = [_cvxpy_constants(*fr[1:]) for fr in frames[:m_np]]
    rows.append(("cvxpy, no parameters", m_np, m_np / (time.perf_counter() - t0), xs))

    for name, solver in (("daqp loop", _daqp_solver()), ("osqp loop", _osqp_solver())):
        if solver is None:
            print(f"{name}: not installed, skipped")
            continue
        with _quiet_stdout():  # OSQP's C code prints "Polishing not needed" whatever its verbosity
            t0 = time.perf_counter()
            xs = [solver(*fr[1:]) for fr in frames]
            elapsed = time.perf_counter() - t0
        rows.append((name, len(frames), len(frames) / elapsed, xs))

    # Ours on every frame of the trial, tiled to >= 100,000 frames; best of 3.
    reps = max(1, -(-100_000 // n))
    tiled = (
        np.tile(com, (reps, 1)),
        {f: np.tile(pos[f], (reps, 1)) for f in feet},
        {f: np.tile(rot[f], (reps, 1, 1)) for f in feet},
        np.tile(d, (reps, 1)),
    )
    on_t = {f: np.tile(on[f], reps) for f in feet}
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        solve_wrench_qp(qp, *tiled, on_t)
        best = min(best, time.perf_counter() - t0)
    ours = solve_wrench_qp(qp, *sub(ref_idx), {f: on[f][ref_idx] for f in feet})
    xs = [np.concatenate([ours.wrench_sole[f][j] for f in fr[0]]) for j, fr in enumerate(frames)]
    rows.append(('ours (method="auto")', reps * n, reps * n / best, xs))

    print("QP (13), both feet's wrenches")
    print(
        "| method | frames | frames/s | max obj. dev. (rel.) | max constr. viol. (rel.) | max |dN| (% BW) |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    for name, count, fps, xs in rows:
        obj, viol, dn = _deviation(frames[: len(xs)], xs, x_ref)
        print(f"| {name} | {count} | {fps:,.0f} | {obj:.1e} | {viol:.1e} | {100 * dn / weight:.1e} |")

    # QP (20) per foot, from our wrenches: CVXPY reference loop against ours.
    res = solve_wrench_qp(qp, com, pos, rot, d, on)
    print("\nQP (20), contact-point normal forces (per foot)")
    print("| method | frames | frames/s | max |f - f_ref| observable (N) | min f (N) |")
    print("|---|---:|---:|---:|---:|")
    for f in feet:
        pqp = build_point_qp(cfg.feet[f])
        idx = np.intersect1d(ref_idx, np.flatnonzero(on[f]))
        t0 = time.perf_counter()
        pref = solve_point_qp(pqp, res.wrench_sole[f][idx], on[f][idx], method="cvxpy")
        fps_ref = idx.size / (time.perf_counter() - t0)
        wt = np.tile(res.wrench_sole[f], (reps, 1))
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            solve_point_qp(pqp, wt, on_t[f])
            best = min(best, time.perf_counter() - t0)
        mine = solve_point_qp(pqp, res.wrench_sole[f][idx], on[f][idx])
        # Compare what the data determine (F_z, M_x, M_y); the twist is set by a tiny W (point_qp docstring).
        obs = np.vstack([np.ones(pqp.points_sole.shape[0]), pqp.points_sole[:, 1], -pqp.points_sole[:, 0]])
        dev = float(np.max(np.abs((mine.normal_force - pref.normal_force) @ obs[:1].T)))
        print(
            f"| {f}: cvxpy, parameters | {idx.size} | {fps_ref:,.0f} | (reference) | {pref.normal_force.min():.1e} |"
        )
        print(
            f"| {f}: ours | {reps * n} | {reps * n / best:,.0f} | {dev:.1e} | {mine.normal_force.min():.1e} |"
        )


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _objective(c: np.ndarray, d: np.ndarray, w: np.ndarray, x: np.ndarray) -> float:
    r = c @ x - d
    return float(r @ r + x @ w @ x)


def _deviation(frames: list, xs: list[np.ndarray], x_ref: list[np.ndarray]) -> tuple[float, float, float]:
    obj = viol = dn = 0.0
    for (_, c, d, w, g), x, xr in zip(frames, xs, x_ref, strict=False):
        if not np.all(np.isfinite(x)):
            return np.inf, np.inf, np.inf
        scale = float(d @ d)
        obj = max(obj, abs(_objective(c, d, w, x) - _objective(c, d, w, xr)) / scale)
        viol = max(viol, float(np.max(g @ x, initial=0.0)) / np.sqrt(scale))
        dn = max(dn, float(np.max(np.abs(x - xr))))
    return obj, viol, dn


def _cvxpy_constants(c: np.ndarray, d: np.ndarray, w: np.ndarray, g: np.ndarray) -> np.ndarray:
    """QP (13) as a fresh CVXPY problem with constants (what a naive per-frame loop does)."""
    lam, vec = np.linalg.eigh(w)
    w_sqrt = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T
    scale = max(1.0, float(np.linalg.norm(d)))
    x = cp.Variable(c.shape[1])
    prob = cp.Problem(
        cp.Minimize(cp.sum_squares(c @ x - d / scale) + cp.sum_squares(w_sqrt @ x)), [g @ x <= 0]
    )
    prob.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
    return np.asarray(x.value, dtype=np.float64) * scale


def _daqp_solver() -> Callable | None:
    try:
        import daqp
    except ImportError:
        return None

    def solve(c: np.ndarray, d: np.ndarray, w: np.ndarray, g: np.ndarray) -> np.ndarray:
        h = np.ascontiguousarray(2.0 * (c.T @ c + w))
        q = np.ascontiguousarray(-2.0 * c.T @ d)
        r = g.shape[0]
        x, _, flag, _ = daqp.solve(
            h, q, np.ascontiguousarray(g), np.zeros(r), np.full(r, -1e30), np.zeros(r, dtype=np.int32)
        )
        return np.asarray(x) if flag > 0 else np.full(c.shape[1], np.nan)

    return solve


def _osqp_solver() -> Callable | None:
    try:
        import osqp
        import scipy.sparse as sp
    except ImportError:
        return None

    def solve(c: np.ndarray, d: np.ndarray, w: np.ndarray, g: np.ndarray) -> np.ndarray:
        scale = max(1.0, float(np.linalg.norm(d)))
        p = sp.triu(sp.csc_matrix(2.0 * (c.T @ c + w))).tocsc()
        solver = osqp.OSQP()
        solver.setup(
            p,
            -2.0 * c.T @ (d / scale),
            sp.csc_matrix(g),
            np.full(g.shape[0], -np.inf),
            np.zeros(g.shape[0]),
            verbose=False,
            eps_abs=1e-10,
            eps_rel=1e-10,
            polishing=True,
            max_iter=20000,
        )
        return np.asarray(solver.solve().x) * scale

    return solve


if __name__ == "__main__":
    main()
