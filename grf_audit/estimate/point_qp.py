"""QP (15)-(21): distribute a foot's normal force over its contact points.

Per foot in contact, with F_z and the CoP from QP (13): find normal forces f_k >= 0 (17) at the contact points
(x_k, y_k) of the sole frame that sum to F_z (16, 20-21) and reproduce the CoP moments in least squares,

    min ||C f - d||^2 + f^T W f,   C = [x_1 .. x_k; y_1 .. y_k],   d = [F_z x_CoP; F_z y_CoP] = [-M_y; M_x]

(objective as in erratum 1; the paper stacks both feet, erratum 6, but they decouple, so each foot is its own
problem). Moments are about the sole origin: a point force f_k at (x_k, y_k) gives M_x = y_k f_k and
M_y = -x_k f_k.

Observability (NOTES.md): the three equations (sum, M_x, M_y) leave ``k - 3`` directions free, with four
corners the twist pattern + - - + (Table I order); W alone sets them. ``PointQp.null_space`` returns their
basis so that an audit compares only the observable combinations.

W: by default ``W = w B B^T`` with B that basis, so W acts on the twist only and the optimum is the exact,
zero-twist (= minimum-norm) distribution wherever it is non-negative. The print's ``W = 0.01 I``
(``regularize="identity"``) is large against C^T C (lever arms ~0.1 m, C^T C ~0.02 m^2): it pulls the forces
towards uniform and they no longer reproduce the CoP (35 % short for a CoP 5 cm to the side). w is small
(1e-6 against C^T C ~ 0.02) so that where f >= 0 binds (CoP near a corner) the CoP is kept (to 1e-4) and the
twist gives way; an active f_k = 0 pins the twist, so a small w leaves nothing ill-determined.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import clarabel
import numpy as np
from scipy.linalg import null_space

from grf_audit.estimate.kinematics import all_rows, finite_rows
from grf_audit.estimate.wrench_qp import (
    REGULARIZE_MODES,
    STATUS_EXACT,
    STATUS_NO_CONTACT,
    STATUS_NO_DATA,
    STATUS_SOLVED,
    DirectQp,
    active_set_qp,
    clarabel_solve,
    kkt_step,
)
from grf_audit.robot.config import FootConfig
from grf_audit.robot.tree_kinematics import row_norms
from grf_audit.types import F64

DEFAULT_POINT_REGULARIZATION = 1e-6  # w of W = w B B^T (module docstring)
_FEASIBILITY_RTOL = 1e-9
_MAX_PATTERN_POINTS = 8  # up to 2^8 active sets precomputed; more contact points: the general active set


@dataclass(frozen=True)
class PointQp:
    foot: str
    point_names: tuple[str, ...]
    points_sole: F64  # (k, 3)
    regularization: float
    regularize: str
    hessian: F64  # (k, k) C^T C + W
    closed_form: F64  # (k, 3): f = closed_form @ [-My, Mx, Fz] solves the equality-constrained problem
    null_space: F64  # (k, k - rank) orthonormal basis of the unobservable point-force patterns
    w_sqrt: F64  # (k, k): W = w_sqrt^T w_sqrt
    direct: DirectQp
    # Per active set (index: bit j set when f_j = 0 is active), the forces and the multipliers of f >= 0 as
    # linear maps (2^k, k, 3) of [-M_y, M_x, F_z]; NaN where the set leaves no solution; None: many points.
    force_maps: F64 | None = None
    multiplier_maps: F64 | None = None
    _built: dict[str, CvxpyPointQp] = field(default_factory=dict, compare=False, repr=False)

    def cvxpy(self) -> CvxpyPointQp:
        """The CVXPY model of QP (20), built on first use (importing CVXPY alone takes ~0.5 s)."""
        model = self._built.get("model")
        if model is None:
            import cvxpy as cp

            k = self.points_sole.shape[0]
            c = np.vstack([self.points_sole[:, 0], self.points_sole[:, 1]])  # (2, k), eq. (18)
            f = cp.Variable(k)
            d = cp.Parameter(2)
            fz = cp.Parameter()
            prob = cp.Problem(
                cp.Minimize(cp.sum_squares(c @ f - d) + cp.sum_squares(self.w_sqrt @ f)),
                [f >= 0, cp.sum(f) == fz],
            )
            model = self._built["model"] = CvxpyPointQp(prob, f, d, fz)
        return model


@dataclass(frozen=True)
class CvxpyPointQp:
    """QP (20) for one foot as a parametrised CVXPY model: the reference (``method="cvxpy"``)."""

    problem: Any  # cvxpy.Problem
    f: Any  # Variable (k,)
    d: Any  # Parameter (2,): [x, y] moments over F_z
    fz: Any  # Parameter ()


@dataclass(frozen=True)
class PointQpResult:
    foot: str
    normal_force: F64  # (n, k) N, NaN where the wrench is NaN, 0 without contact
    status: np.ndarray  # (n,) int8 (wrench_qp.STATUS_*)
    residual: F64  # (n,) ||C f - d||, N m: how far the CoP is from the points' reach
    frames_per_s: float


def observation_matrix(points_sole: F64) -> F64:
    """(3, k): rows [1..1; y_k; -x_k] map point normal forces to [F_z, M_x, M_y] about the sole origin."""
    p = np.asarray(points_sole, dtype=np.float64)
    return np.vstack([np.ones(p.shape[0]), p[:, 1], -p[:, 0]])


def build_point_qp(
    foot: FootConfig, regularization: float = DEFAULT_POINT_REGULARIZATION, regularize: str = "null_space"
) -> PointQp:
    if regularize not in REGULARIZE_MODES:
        raise ValueError(f"regularize must be one of {REGULARIZE_MODES}, not {regularize!r}")
    pts = np.array(foot.contact_points_sole, dtype=np.float64)
    return _build_point_qp(foot, pts, regularization, regularize)


def _build_point_qp(foot: FootConfig, pts: F64, regularization: float, regularize: str) -> PointQp:
    k = pts.shape[0]
    c = np.vstack([pts[:, 0], pts[:, 1]])  # (2, k), eq. (18) for one foot
    ns = null_space(observation_matrix(pts))
    for j in range(ns.shape[1]):  # a sign convention: first non-zero entry positive
        nz = np.flatnonzero(np.abs(ns[:, j]) > 1e-9)
        if nz.size and ns[nz[0], j] < 0:
            ns[:, j] = -ns[:, j]
    w = regularization * (ns @ ns.T if regularize == "null_space" else np.eye(k))
    h = c.T @ c + w
    # KKT of min f^T H f - 2 d^T C f s.t. 1^T f = Fz: [[2H, 1], [1^T, 0]] [f; lam] = [2 C^T d; Fz].
    kkt = np.zeros((k + 1, k + 1))
    kkt[:k, :k] = 2.0 * h
    kkt[:k, k] = 1.0
    kkt[k, :k] = 1.0
    rhs = np.zeros((k + 1, 3))
    rhs[:k, :2] = 2.0 * c.T
    rhs[k, 2] = 1.0
    closed = np.linalg.solve(kkt, rhs)[:k]
    # Every active set's solution as a linear map of [-M_y, M_x, F_z] (``_active_set_points``).
    force_maps, multiplier_maps = _active_set_maps(h, c) if k <= _MAX_PATTERN_POINTS else (None, None)
    lam, vec = np.linalg.eigh(w)
    w_sqrt = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T
    a = np.vstack([np.ones((1, k)), -np.eye(k)])  # [1^T f = Fz (zero cone); -f <= 0]
    direct = DirectQp(k, a, [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(k)])
    return PointQp(
        foot.name,
        foot.point_names,
        pts,
        regularization,
        regularize,
        h,
        closed,
        ns,
        w_sqrt,
        direct,
        force_maps,
        multiplier_maps,
    )


def solve_point_qp(
    pqp: PointQp, wrench_sole: F64, contact: np.ndarray, method: str = "auto"
) -> PointQpResult:
    """Point normal forces at every frame from the foot's sole wrench (n, 6) and its contact flags (n,).

    method "auto": the closed form (vectorised) where it is non-negative, else the vectorised active-set
    iteration, Clarabel for what it leaves; "cvxpy": CVXPY on every frame in contact (the reference)."""
    if method not in ("auto", "cvxpy"):
        raise ValueError(f"method must be 'auto' or 'cvxpy', not {method!r}")
    started = time.perf_counter()
    n = wrench_sole.shape[0]
    k = pqp.points_sole.shape[0]
    c = np.vstack([pqp.points_sole[:, 0], pqp.points_sole[:, 1]])
    out = np.zeros((n, k))
    status = np.full(n, STATUS_NO_CONTACT, dtype=np.int8)
    finite = finite_rows(wrench_sole)
    on = np.asarray(contact, dtype=bool) & finite
    fz = np.maximum(wrench_sole[:, 2], 0.0)
    rhs = np.stack([-wrench_sole[:, 4], wrench_sole[:, 3], fz], axis=1)  # [F_z x_CoP, F_z y_CoP, F_z]
    idx = np.flatnonzero(on)
    if idx.size:
        st = np.full(idx.size, STATUS_SOLVED, dtype=np.int8)
        if method == "auto":
            x = rhs[idx] @ pqp.closed_form.T
            tol = _FEASIBILITY_RTOL * np.maximum(1.0, fz[idx])
            bad = ~all_rows(~(x < -tol[:, None]))  # np.any(x < -tol, axis=1), faster
            st[~bad] = STATUS_EXACT
            jb = np.flatnonzero(bad)
            # Exact vectorised active-set solve, Clarabel for what it leaves.
            if pqp.force_maps is not None and pqp.multiplier_maps is not None:
                xa, conv = _active_set_points(
                    x[jb], rhs[idx[jb]], pqp.force_maps, pqp.multiplier_maps, tol[jb]
                )
            else:
                xa, conv = active_set_qp(
                    np.broadcast_to(pqp.hessian, (jb.size, k, k)),
                    -(rhs[idx[jb], :2] @ c),
                    -np.eye(k),
                    np.zeros((jb.size, k)),
                    tol[jb],
                    a_eq=np.ones((1, k)),
                    b_eq=fz[idx[jb], None],
                )
            x[jb[conv]] = xa[conv]
            p2 = 2.0 * pqp.hessian
            for j in jb[~conv]:
                r = rhs[idx[j]]
                scale = max(1.0, float(r[2]))
                b = np.zeros(k + 1)
                b[0] = r[2] / scale
                xj, st[j] = pqp.direct.solve(p2, -2.0 * c.T @ (r[:2] / scale), b)
                x[j] = xj * scale
        else:
            x = np.full((idx.size, k), np.nan)
            for jj in range(idx.size):
                x[jj], st[jj] = _solve_cvxpy(pqp, rhs[idx[jj]])
        out[idx] = x
        status[idx] = st
    out[~finite] = np.nan
    status[~finite] = STATUS_NO_DATA
    residual = row_norms(out @ c.T - rhs[:, :2])
    residual[~on] = 0.0
    residual[~finite] = np.nan
    elapsed = time.perf_counter() - started
    return PointQpResult(pqp.foot, out, status, residual, float(n / elapsed) if elapsed > 0 else float("inf"))


def _active_set_maps(h: F64, c: F64) -> tuple[F64, F64]:
    """The solution of QP (20) with each active set A held at f_A = 0, as maps of r = [-M_y, M_x, F_z].

    With F the other points, the equality-constrained least squares on F, [[H_FF, 1], [1^T, 0]] [f_F; nu] =
    [C_F^T r_xy; F_z], is linear in r (the closed form of ``build_point_qp`` restricted to F), and so are the
    multipliers of f_A >= 0, lam = H f - C^T r_xy + nu 1 on A (the KKT conditions of
    min 1/2 f^T H f - r_xy^T C f, as ``wrench_qp.active_set_qp`` states them). Solved once per set and foot
    with LU, as the iteration per frame did (the sum constraint holds to rounding)."""
    k = h.shape[0]
    forces = np.full((1 << k, k, 3), np.nan)
    multipliers = np.full((1 << k, k, 3), np.nan)
    ct = np.zeros((k, 3))
    ct[:, :2] = c.T  # C^T r_xy as a map of r
    for p in range(1 << k):
        act = np.array([(p >> j) & 1 == 1 for j in range(k)])
        free = np.flatnonzero(~act)
        m = free.size
        if m == 0:
            continue
        kkt = np.zeros((m + 1, m + 1))
        kkt[:m, :m] = h[np.ix_(free, free)]
        kkt[:m, m] = 1.0
        kkt[m, :m] = 1.0
        if np.linalg.cond(kkt) > 1e12:
            continue
        rhs = np.zeros((m + 1, 3))
        rhs[:m] = ct[free]
        rhs[m, 2] = 1.0
        sol = np.linalg.solve(kkt, rhs)
        f_map = np.zeros((k, 3))
        f_map[free] = sol[:m]
        lam = h @ f_map - ct + sol[m][None, :]
        lam[free] = 0.0
        forces[p], multipliers[p] = f_map, lam
    return forces, multipliers


def _active_set_points(
    f_eq: F64, r: F64, force_maps: F64, multiplier_maps: F64, tol: F64, max_iter: int = 30
) -> tuple[F64, np.ndarray]:
    """``wrench_qp.active_set_qp`` for QP (20) (f >= 0, sum f = F_z) without a linear solve per frame: an
    active set's forces and multipliers are precomputed maps of r = [-M_y, M_x, F_z] (``_active_set_maps``).
    The same iteration from the equality-constrained optimum ``f_eq`` (m, k): start from its most negative
    point, drop the most negative multiplier or add the most negative force until the KKT conditions hold
    within ``tol`` (m,). Returns f (m, k) (exact zeros on the active points) and the frames that converged."""
    m, k = f_eq.shape
    bits = 1 << np.arange(k)
    f_all = np.zeros((m, k))
    done = np.zeros(m, dtype=bool)
    active = np.zeros((m, k), dtype=bool)
    active[np.arange(m), np.argmin(f_eq, axis=1)] = True
    todo = np.arange(m)
    for it in range(max_iter):
        act = active[todo]
        pattern = act @ bits
        rt = r[todo]
        f = np.einsum("mij,mj->mi", force_maps[pattern], rt)
        lam = np.einsum("mij,mj->mi", multiplier_maps[pattern], rt)
        viol = np.where(act, -np.inf, -f)
        t = tol[todo][:, None]
        finite = np.all(np.isfinite(lam), axis=1) & np.all(np.isfinite(f), axis=1)
        ok, after = kkt_step(active, todo, lam, viol, finite, t, last=it == max_iter - 1)
        f_all[todo[ok]] = f[ok]
        done[todo[ok]] = True
        todo = after
        if todo.size == 0:
            break
    return f_all, done


def _solve_cvxpy(point_qp: PointQp, rhs: F64) -> tuple[F64, int]:
    pqp = point_qp.cvxpy()
    scale = max(1.0, float(rhs[2]))
    pqp.d.value = rhs[:2] / scale
    pqp.fz.value = rhs[2] / scale
    return clarabel_solve(pqp.problem, pqp.f, scale, point_qp.points_sole.shape[0])
