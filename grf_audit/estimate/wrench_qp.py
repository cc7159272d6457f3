"""QP (13): the feet's contact wrenches that best explain the whole-body Newton-Euler equation (1)-(4).

Departures from the print (NOTES.md errata):
- objective ``||C N - d||^2 + N^T W N`` (erratum 1) with ``w = 0.01`` as in Section IV, but by default W acts
  only where the data say nothing: ``W = w P``, P the projector onto the null space of C (the double-support
  split). The print's ``W = w I`` (``regularize="identity"``) also shrinks the directions the data determine:
  with SI units it is not negligible against C^T C, and a single-support F_z comes out 1.0 % of the body
  weight low (11 N on SURALP against the simulator; 0.02 % with the projector). Where no constraint binds, the
  projector makes the optimum the minimum-norm exact fit, the limit of the paper's W = w I as w -> 0;
- double support (split "zmp", default): W's blocks are weighted per frame by each foot's share of the load
  from the whole-body ZMP (distribution module): W = S^-1 W_0(C S) S^-1 with S = sqrt(k share) per foot, so
  the optimum is the S^-2-weighted minimum-norm fit, and an even share is the plain W. The fast path solves
  it as y = S^-1 N with C S (the constraints are per foot and homogeneous, so unchanged). Against the
  simulator this cut the single-support stance F_z error from 7.1 to 0.4 % of the body weight: a foot the
  contact detection still holds down after lift-off no longer takes half the weight (split "even": the print);
- a foot not in contact has its whole wrench zeroed (erratum 2): its variables are simply absent;
- the friction pyramid (10) and the CoP bounds (9) are written directly per foot in that foot's SOLE frame
  with moments about the sole origin, the CoP box being the contact polygon's bounds, not +-delta/2
  (errata 3, 4).

Layout: per foot (not the paper's [F_R, F_L, M_R, M_L]): N = [w_1, w_2, ...] over the feet in contact, in
configuration order, each ``w = [F; M]`` the ground's wrench on the foot **in its sole frame** about the sole
origin. The rotations then sit in C instead of in the constraints, which become constant:

    C_i = [[R_i, 0], [[f_i]x R_i, R_i]],   f_i = sole origin - CoM (world),   d = [m (c_dd - g); H_dot].

``||N||`` is rotation-invariant, so W = w I is the paper's. All constraints are homogeneous (G w <= 0), so
N = 0 is always feasible: the QP always has a solution.

Solving: the problem is built once per set of feet in contact (``build_wrench_qp``), as a CVXPY problem with
Parameters C, d and W's square root, and as the matrices it stands for (P = 2 (C^T C + W), q = -2 C^T d,
G x <= 0) in a Clarabel solver whose data are updated per frame; ``solve_wrench_qp`` then solves every frame:
- method "auto" (default): the unconstrained minimiser of every frame at once (vectorised; with the null-space
  W the minimum-norm fit ``C^T (C C^T)^-1 d``, ``unconstrained_optimum``, which ``solve_wrench_qp`` evaluates
  in closed form from the poses without forming C: ``_solve_closed``); where it satisfies all
  constraints it *is* the QP's optimum (a convex problem); the other frames (about 20 % while walking) go
  to a vectorised active-set iteration in the multipliers' space (``active_set_reduced``, exact: it stops
  on the KKT conditions), and what it leaves (singular or cycling active sets) to Clarabel directly. About
  700,000 frames/s on one core, objective within 1e-11 of the CVXPY reference (benchmarks/qp_speed.py);
  tests/estimate/test_estimate_fast_path.py checks the fast path's matrices against the CVXPY model and the closed
  form against the path through the matrices;
- method "cvxpy": CVXPY + Clarabel on every frame with a foot in contact: the reference (about 2 ms a frame).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from itertools import combinations
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from grf_audit.estimate.distribution import DEFAULT_MIN_SHARE, zmp_foot_shares
from grf_audit.estimate.kinematics import all_rows, cross3, finite_rows
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.tree_kinematics import row_norms
from grf_audit.types import F64

DEFAULT_REGULARIZATION = 0.01  # w of W (Section IV: W = 0.01 I)
REGULARIZE_MODES = ("null_space", "identity")  # W = w P (default) | W = w I (the print)
# Double-support split: "zmp" (default) weights each foot's block of W by its share of the load from the
# whole-body ZMP (distribution module); "even" leaves W as above, the print's equal-weight split.
SPLIT_MODES = ("zmp", "even")

STATUS_EXACT = 0  # the unconstrained optimum satisfies every constraint, so it is the QP's optimum
STATUS_SOLVED = 1  # a constraint is active: solved by Clarabel
STATUS_INACCURATE = 2  # Clarabel returned "almost solved" (solution kept)
STATUS_NO_CONTACT = 3  # no foot on the ground: every wrench is zero by erratum 2, nothing to solve
STATUS_NO_DATA = 4  # C or d not finite (no IMU / kinematics at this frame): NaN wrenches
STATUS_FAILED = 5  # the solver failed (NaN wrenches)
STATUS_NAMES = ("exact", "solved", "inaccurate", "no_contact", "no_data", "failed")

# Least-squares optima are near zero, so Clarabel's default absolute gap (1e-8, on data scaled to order 1)
# would leave residuals of ~1e-4 relative: ask for 1e-11.
CLARABEL_TOLERANCES = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-10, "tol_ktratio": 1e-9}

# Feasibility tolerance of the closed form, relative to |d|: far below any physical resolution.
_FEASIBILITY_RTOL = 1e-9


def sole_constraint_matrix(mu: float, bounds: tuple[float, float, float, float]) -> F64:
    """G (9 x 6) with G w <= 0 for w = [Fx Fy Fz Mx My Mz] in the sole frame about its origin:
    Fz >= 0; |Fx|, |Fy| <= mu Fz (pyramid, eq. (10)); x_min <= -My/Fz <= x_max, y_min <= Mx/Fz <= y_max
    (eq. (9), multiplied by Fz >= 0 to be linear)."""
    x_min, x_max, y_min, y_max = bounds
    return np.array(
        [
            [0, 0, -1, 0, 0, 0],
            [1, 0, -mu, 0, 0, 0],
            [-1, 0, -mu, 0, 0, 0],
            [0, 1, -mu, 0, 0, 0],
            [0, -1, -mu, 0, 0, 0],
            [0, 0, x_min, 0, 1, 0],  # x_min Fz <= -My
            [0, 0, -x_max, 0, -1, 0],  # -My <= x_max Fz
            [0, 0, y_min, -1, 0, 0],  # y_min Fz <= Mx
            [0, 0, -y_max, 1, 0, 0],  # Mx <= y_max Fz
        ],
        dtype=np.float64,
    )


class DirectQp:
    """Clarabel on ``min 1/2 x^T P x + q^T x`` with ``A x + s = b, s in cones``, P's values updated per frame.

    The QPs here are tiny (up to 12 variables); building CVXPY's canonical form per frame would cost ten times
    the solve. P keeps a dense upper-triangular pattern so that ``update`` is allowed (presolve off).
    """

    def __init__(self, k: int, a: F64, cones: list) -> None:
        self.k = k
        pattern = sp.triu(sp.csc_matrix(np.ones((k, k)))).tocsc()
        self._indptr = pattern.indptr
        self._rows = pattern.indices
        self._cols = np.repeat(np.arange(k), np.diff(pattern.indptr))
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.presolve_enable = False
        for name, value in CLARABEL_TOLERANCES.items():
            setattr(settings, name, value)
        eye = np.eye(k)
        p0 = sp.csc_matrix((eye[self._rows, self._cols], self._rows, self._indptr), shape=(k, k))
        self._solver = clarabel.DefaultSolver(
            p0, np.zeros(k), sp.csc_matrix(a), np.zeros(a.shape[0]), cones, settings
        )

    def solve(self, p: F64, q: F64, b: F64 | None = None) -> tuple[F64, int]:
        if b is None:
            self._solver.update(P=p[self._rows, self._cols], q=q)
        else:
            self._solver.update(P=p[self._rows, self._cols], q=q, b=b)
        sol = self._solver.solve()
        status = str(sol.status)
        if status == "Solved":
            return np.asarray(sol.x), STATUS_SOLVED
        if status == "AlmostSolved":
            return np.asarray(sol.x), STATUS_INACCURATE
        return np.full(self.k, np.nan), STATUS_FAILED


@dataclass(frozen=True)
class CvxpyQp:
    """QP (13) for one set of feet as a parametrised CVXPY model: the reference (``method="cvxpy"``)."""

    problem: Any  # cvxpy.Problem
    x: Any  # Variable (6k,)
    c: Any  # Parameter (6, 6k)
    d: Any  # Parameter (6,)
    w_sqrt: Any  # Parameter (6k, 6k): W = w_sqrt^T w_sqrt


@dataclass(frozen=True)
class _Problem:
    feet: tuple[str, ...]
    g: F64  # block-diagonal constraint matrix of these feet
    direct: DirectQp
    _built: dict[str, CvxpyQp] = field(default_factory=dict, compare=False, repr=False)

    def cvxpy(self) -> CvxpyQp:
        """The CVXPY model, built on first use: importing CVXPY alone takes ~0.5 s, which an audit whose
        frames all take the closed form or the active-set solve never needs."""
        model = self._built.get("model")
        if model is None:
            import cvxpy as cp

            nv = self.g.shape[1]
            x = cp.Variable(nv)
            c = cp.Parameter((6, nv))
            d = cp.Parameter(6)
            w_sqrt = cp.Parameter((nv, nv))
            prob = cp.Problem(
                cp.Minimize(cp.sum_squares(c @ x - d) + cp.sum_squares(w_sqrt @ x)), [self.g @ x <= 0]
            )
            model = self._built["model"] = CvxpyQp(prob, x, c, d, w_sqrt)
        return model


@dataclass(frozen=True)
class WrenchQp:
    """QP (13) as data: one parametrised problem per non-empty set of feet in contact."""

    feet: tuple[str, ...]
    friction_coefficient: float
    regularization: float
    regularize: str
    constraint_sole: dict[str, F64]  # foot -> G (9, 6)
    problems: dict[tuple[str, ...], _Problem]
    split: str = "zmp"  # SPLIT_MODES
    min_share: float = DEFAULT_MIN_SHARE  # floor of a foot's share of the load ("zmp" split)
    sole_bounds: dict[str, tuple[float, float, float, float]] | None = None  # foot -> CoP box (sole frame)


@dataclass(frozen=True)
class WrenchQpResult:
    feet: tuple[str, ...]
    wrench_sole: dict[str, F64]  # foot -> (n, 6) ground on foot, sole frame, about the sole origin
    status: np.ndarray  # (n,) int8, STATUS_*
    residual: F64  # (n,) ||C N - d|| (N and N m mixed, as in the objective)
    solver_frames: int  # frames that needed Clarabel
    frames_per_s: float
    share: dict[str, F64] | None = None  # foot -> (n,) its weight in W's split (1 / 0 in single support)

    def status_counts(self) -> dict[str, int]:
        return {name: int(np.sum(self.status == i)) for i, name in enumerate(STATUS_NAMES)}


def build_wrench_qp(
    config: RobotConfig,
    regularization: float = DEFAULT_REGULARIZATION,
    regularize: str = "null_space",
    split: str = "zmp",
    min_share: float = DEFAULT_MIN_SHARE,
) -> WrenchQp:
    """QP (13) for ``config``'s feet; ``regularize`` and ``split`` choose W (module docstring)."""
    if regularize not in REGULARIZE_MODES:
        raise ValueError(f"regularize must be one of {REGULARIZE_MODES}, not {regularize!r}")
    if split not in SPLIT_MODES:
        raise ValueError(f"split must be one of {SPLIT_MODES}, not {split!r}")
    if not 0.0 < min_share <= 0.5:
        raise ValueError(f"min_share must be in (0, 0.5], not {min_share!r}")
    feet = tuple(config.feet)
    mu = config.friction_coefficient
    bounds = {f: config.feet[f].sole_polygon_bounds for f in feet}
    return _build_wrench_qp(feet, mu, bounds, regularization, regularize, split, min_share)


def _build_wrench_qp(
    feet: tuple[str, ...],
    mu: float,
    bounds: dict[str, tuple[float, float, float, float]],
    regularization: float,
    regularize: str,
    split: str,
    min_share: float,
) -> WrenchQp:
    g_sole = {f: sole_constraint_matrix(mu, bounds[f]) for f in feet}
    problems = {}
    for k in range(1, len(feet) + 1):
        for subset in combinations(feet, k):
            g = _block_diag([g_sole[f] for f in subset])
            direct = DirectQp(6 * len(subset), g, [clarabel.NonnegativeConeT(g.shape[0])])
            problems[subset] = _Problem(subset, g, direct)
    return WrenchQp(feet, mu, regularization, regularize, g_sole, problems, split, min_share, bounds)


def newton_euler_matrix(com_world: F64, sole_position_world: F64, sole_rotation_world: F64) -> F64:
    """C_i (n, 6, 6) of one foot for sole-frame wrench variables (module docstring; eq. (3))."""
    r = sole_rotation_world
    f = sole_position_world - com_world
    n = r.shape[0]
    out = np.zeros((n, 6, 6))
    out[:, :3, :3] = r
    out[:, 3:, 3:] = r
    for j in range(3):  # [f]x R, column by column: f x R e_j
        out[:, 3:, j] = cross3(f, r[:, :, j])
    return out


def column_scale(foot_scale: F64 | None, k: int) -> F64 | None:
    """The diagonal of S (m, k) from per-foot scales (m, feet): each foot's six variables share its scale."""
    if foot_scale is None:
        return None
    return np.repeat(np.asarray(foot_scale, np.float64), k // foot_scale.shape[1], axis=1)


def _solve_batch(a: F64, b: F64) -> F64:
    """Solve a batch of linear systems a x = b; a frame whose system is singular (an active set with dependent
    rows) gets NaN and is left to Clarabel."""
    try:
        return np.asarray(np.linalg.solve(a, b[..., None])[..., 0], dtype=np.float64)
    except np.linalg.LinAlgError:
        x = np.full_like(b, np.nan)
        for j in range(b.shape[0]):
            try:
                x[j] = np.linalg.solve(a[j], b[j])
            except np.linalg.LinAlgError:
                pass
        return x


def regularization_matrix(c: F64, w: float, regularize: str, foot_scale: F64 | None = None) -> F64:
    """W (m, k, k) for a batch of C (m, 6, k): w I, or w times the projector onto null(C).

    With per-foot scales s (m, feet) (the "zmp" split, module docstring): W = S^-1 W_0(C S) S^-1, S the
    diagonal of the scales, W_0 the unscaled W of the scaled C. For W = w I that is the diagonal w S^-2; in
    the null-space form it still vanishes on the fitted directions (on range(S^2 C^T)), so the optimum is the
    S^-2-weighted minimum-norm fit instead of the plain one."""
    cols = column_scale(foot_scale, c.shape[2])
    if cols is None:
        return _regularization_matrix(c, w, regularize)
    w0 = _regularization_matrix(c * cols[:, None, :], w, regularize)
    return w0 / (cols[:, :, None] * cols[:, None, :])


def _regularization_matrix(c: F64, w: float, regularize: str) -> F64:
    k = c.shape[2]
    if regularize == "identity":
        return np.broadcast_to(w * np.eye(k), (c.shape[0], k, k)).copy()
    # I - C^+ C: zero in single support (C square and invertible: no freedom), rank 6 in double support where
    # C has full row rank and C^+ = C^T (C C^T)^-1 (pinv's SVD is 4x slower and only needed if C is singular).
    m = c.shape[0]
    if c.shape[1] == c.shape[2]:
        return np.zeros((m, k, k))
    try:
        cp_c = np.einsum("mri,mrj->mij", c, np.linalg.solve(np.einsum("mik,mjk->mij", c, c), c))
    except np.linalg.LinAlgError:
        cp_c = np.einsum("mij,mjk->mik", np.linalg.pinv(c, rcond=1e-10), c)
    proj = np.eye(k) - cp_c
    return w * 0.5 * (proj + np.transpose(proj, (0, 2, 1)))


def kkt_step(
    active: np.ndarray, todo: np.ndarray, lam: F64, viol: F64, finite: np.ndarray, t: F64, last: bool
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the active-set rule shared by ``active_set_qp``, ``active_set_reduced`` and QP (20)'s
    ``point_qp._active_set_points``, for the frames ``todo`` with multipliers ``lam`` and inactive-row
    violations ``viol`` (-inf on active rows), within ``t`` (len(todo), 1): the frames whose KKT conditions
    hold (``ok``); elsewhere, unless ``last``, the most negative multiplier leaves ``active`` or else the most
    violated row joins it. Returns ``ok`` and the frames still to solve."""
    dual_bad = np.any(lam < -t, axis=1)
    primal_bad = np.any(viol > t, axis=1)
    ok = finite & ~dual_bad & ~primal_bad
    if last:
        return ok, todo[:0]
    drop = finite & dual_bad
    active[todo[drop], np.argmin(lam[drop], axis=1)] = False
    add = finite & ~dual_bad & primal_bad
    active[todo[add], np.argmax(viol[add], axis=1)] = True
    return ok, todo[drop | add]


def active_set_qp(
    p: F64,
    q: F64,
    g: F64,
    h: F64,
    tol: F64,
    a_eq: F64 | None = None,
    b_eq: F64 | None = None,
    max_iter: int = 30,
) -> tuple[F64, np.ndarray]:
    """Exact solution of a batch of small convex QPs ``min 1/2 x^T P x + q^T x``, ``G x <= h``, ``A x = b``.

    P (m, n, n) positive definite and q (m, n) per frame; G (r, n) and A (e, n) shared, h (m, r), b (m, e).
    A dual active-set iteration, vectorised over frames: start from the unconstrained optimum's violated rows,
    solve the KKT system of the active rows (one fixed-size system per frame: inactive rows are identity rows
    with zero multiplier), then drop the most negative multiplier or add the most violated row, until the KKT
    conditions hold (primal feasible, multipliers >= 0 within ``tol`` (m,)): for a convex QP that certifies
    the optimum. Returns x (m, n) and the frames that converged; the others are for a general solver.
    """
    m, n = q.shape
    r = g.shape[0]
    e = 0 if a_eq is None else a_eq.shape[0]
    size = n + e + r
    kkt = np.zeros((m, size, size))
    kkt[:, :n, :n] = p
    if a_eq is not None:
        kkt[:, :n, n : n + e] = a_eq.T
        kkt[:, n : n + e, :n] = a_eq
    rhs = np.zeros((m, size))
    rhs[:, :n] = -q
    if b_eq is not None:
        rhs[:, n : n + e] = b_eq
    x = np.zeros((m, n))
    done = np.zeros(m, dtype=bool)
    active = np.zeros((m, r), dtype=bool)
    diag = np.arange(n + e, size)
    todo = np.arange(m)
    for it in range(max_iter + 1):
        k = kkt[todo].copy()
        act = active[todo]
        k[:, :n, n + e :] = np.where(act[:, None, :], g.T[None], 0.0)
        k[:, n + e :, :n] = np.where(act[:, :, None], g[None], 0.0)
        k[:, diag, diag] = np.where(act, 0.0, 1.0)
        b = rhs[todo].copy()
        b[:, n + e :] = np.where(act, h[todo], 0.0)
        sol = _solve_batch(k, b)
        xs = sol[:, :n]
        lam = np.where(act, sol[:, n + e :], 0.0)
        viol = np.where(act, -np.inf, xs @ g.T - h[todo])
        t = tol[todo][:, None]
        finite = np.all(np.isfinite(sol), axis=1)
        ok, after = kkt_step(active, todo, lam, viol, finite, t, last=it == max_iter)
        x[todo[ok]] = xs[ok]
        done[todo[ok]] = True
        todo = after
        if todo.size == 0:
            break
    return x, done


def unconstrained_optimum(c: F64, d: F64, w: float, regularize: str, foot_scale: F64 | None = None) -> F64:
    """argmin ||C x - d||^2 + x^T W x for a batch (C (m, 6, k), d (m, 6)), without forming W.

    Null-space W: the minimum-norm exact fit C^+ d = C^T (C C^T)^-1 d (it lies in range(C^T), where W is
    zero, and fits exactly, so (C^T C + W) x = C^T d); in single support C is square: C^-1 d. Identity W: the
    ridge solution. With ``foot_scale`` (``regularization_matrix``): x = S y, y the unscaled optimum for C S.
    Raises LinAlgError for a singular C (the caller falls back per frame)."""
    cols = column_scale(foot_scale, c.shape[2])
    if cols is None:
        return _unconstrained_optimum(c, d, w, regularize)
    return cols * _unconstrained_optimum(c * cols[:, None, :], d, w, regularize)


def _unconstrained_optimum(c: F64, d: F64, w: float, regularize: str) -> F64:
    if regularize == "identity":
        ct = np.swapaxes(c, 1, 2)
        return np.asarray(
            np.linalg.solve(ct @ c + w * np.eye(c.shape[2]), ct @ d[..., None])[..., 0], np.float64
        )
    if c.shape[1] == c.shape[2]:
        return np.asarray(np.linalg.solve(c, d[..., None])[..., 0], np.float64)
    ct = np.swapaxes(c, 1, 2)
    return (ct @ np.linalg.solve(c @ ct, d[..., None]))[..., 0]


def hessian_inverse(c: F64, w: float, regularize: str, foot_scale: F64 | None = None) -> F64:
    """(C^T C + W)^-1 (m, k, k) for a batch, W as in ``regularization_matrix``.

    Null-space W: on range(C^T) the Hessian is C^T C, on null(C) it is w I, so its inverse is
    C^+ C^+^T + P / w with P = I - C^+ C (C^-1 C^-T in single support). With ``foot_scale``: the Hessian is
    S^-1 H_0(C S) S^-1, so its inverse is S H_0(C S)^-1 S."""
    cols = column_scale(foot_scale, c.shape[2])
    if cols is None:
        return _hessian_inverse(c, w, regularize)
    h0 = _hessian_inverse(c * cols[:, None, :], w, regularize)
    return h0 * (cols[:, :, None] * cols[:, None, :])


def _hessian_inverse(c: F64, w: float, regularize: str) -> F64:
    k = c.shape[2]
    if regularize == "identity":
        return np.asarray(np.linalg.inv(np.swapaxes(c, 1, 2) @ c + w * np.eye(k)), np.float64)
    if c.shape[1] == k:
        ci = np.asarray(np.linalg.inv(c), np.float64)
        return ci @ np.swapaxes(ci, 1, 2)
    ct = np.swapaxes(c, 1, 2)
    cp_ = ct @ np.linalg.inv(c @ ct)  # C^+ (m, k, 6)
    return cp_ @ np.swapaxes(cp_, 1, 2) + (np.eye(k) - cp_ @ c) / w


def active_set_reduced(x_u: F64, hinv: F64, g: F64, tol: F64, max_iter: int = 30) -> tuple[F64, np.ndarray]:
    """Exact solution of a batch of ``min x^T H x - 2 b^T x`` s.t. ``G x <= 0`` from the unconstrained optimum
    x_u = H^-1 b (m, n) and H^-1 (m, n, n); G (r, n) shared.

    The same KKT iteration as ``active_set_qp`` in the space of the multipliers: with M = G H^-1 G^T and
    v = G x_u, the active rows A have multipliers lam_A = M_AA^-1 v_A >= 0, x = x_u - H^-1 G_A^T lam_A, and the
    slacks are v - M lam. One r x r system per frame and iteration instead of (n + r)^2, and the first
    iteration starts from the most violated row (x_u is known to violate one). Returns x (m, n) and the
    frames that met the KKT conditions within ``tol`` (m,); the others are for a general solver.
    """
    m, _ = x_u.shape
    r = g.shape[0]
    hg = hinv @ g.T  # H^-1 G^T (m, n, r)
    mm = g @ hg  # (m, r, r)
    v = x_u @ g.T  # (m, r)
    lam_all = np.zeros((m, r))
    done = np.zeros(m, dtype=bool)
    active = np.zeros((m, r), dtype=bool)
    active[np.arange(m), np.argmax(v, axis=1)] = True
    eye = np.eye(r, dtype=bool)
    todo = np.arange(m)
    for it in range(max_iter):
        act = active[todo]
        rhs = np.where(act, v[todo], 0.0)
        # One active row (the first iteration's, mostly): lam_j = v_j / M_jj, no system to factorise.
        single = np.count_nonzero(act, axis=1) == 1
        lam = np.zeros_like(rhs)
        if single.any():
            rows = np.flatnonzero(single)
            j = np.argmax(act[rows], axis=1)
            lam[rows, j] = rhs[rows, j] / mm[todo[rows], j, j]
        if not single.all():
            rows = np.flatnonzero(~single)
            a = act[rows]
            s = np.where(a[:, :, None] & a[:, None, :], mm[todo[rows]], 0.0)
            s += np.where(eye & ~a[:, None, :], 1.0, 0.0)
            lam[rows] = _solve_batch(s, rhs[rows])
        slack = v[todo] - (mm[todo] @ lam[..., None])[..., 0]
        viol = np.where(act, -np.inf, slack)
        t = tol[todo][:, None]
        finite = np.all(np.isfinite(lam), axis=1)
        ok, after = kkt_step(active, todo, lam, viol, finite, t, last=it == max_iter - 1)
        lam_all[todo[ok]] = lam[ok]
        done[todo[ok]] = True
        todo = after
        if todo.size == 0:
            break
    x = x_u - (hg @ lam_all[..., None])[..., 0]
    return x, done


def _solve_auto(
    prob: _Problem, cmat: F64, dd: F64, w: float, regularize: str
) -> tuple[F64, np.ndarray, np.ndarray]:
    """The fast exact path of one set of feet: closed form, reduced active set, Clarabel for the rest.
    Returns x (m, 6k), status (m,) and the indices solved by Clarabel."""
    m, _, k = cmat.shape
    st = np.full(m, STATUS_SOLVED, dtype=np.int8)
    try:
        x = unconstrained_optimum(cmat, dd, w, regularize)
    except np.linalg.LinAlgError:
        x = np.full((m, k), np.nan)  # a singular C somewhere: everything to the general solver below
    tol = _FEASIBILITY_RTOL * np.maximum(1.0, np.linalg.norm(dd, axis=1))
    ok = np.all(np.isfinite(x), axis=1) & np.all(x @ prob.g.T <= tol[:, None], axis=1)
    st[ok] = STATUS_EXACT
    bad = np.flatnonzero(~ok & np.all(np.isfinite(x), axis=1))
    conv = np.zeros(bad.size, dtype=bool)
    if bad.size:
        try:
            hinv = hessian_inverse(cmat[bad], w, regularize)
            xa, conv = active_set_reduced(x[bad], hinv, prob.g, tol[bad])
            x[bad[conv]] = xa[conv]
        except np.linalg.LinAlgError:
            conv[:] = False
    todo = np.concatenate([bad[~conv], np.flatnonzero(~np.all(np.isfinite(x), axis=1))])
    todo = np.unique(todo)
    if todo.size:
        wmat = regularization_matrix(cmat[todo], w, regularize)
        for jj, j in enumerate(todo):
            hess = cmat[j].T @ cmat[j] + wmat[jj]
            # d scaled to order 1 for Clarabel's tolerances (homogeneous constraints: x scales with d).
            scale = max(1.0, float(np.linalg.norm(dd[j])))
            xj, st[j] = prob.direct.solve(2.0 * hess, -2.0 * cmat[j].T @ (dd[j] / scale))
            x[j] = xj * scale
    return x, st, todo


def _solve_closed(
    prob: _Problem,
    rot: list[F64],
    lever: list[F64],
    dd: F64,
    foot_scale: F64 | None,
    w: float,
) -> tuple[F64, np.ndarray, np.ndarray, F64]:
    """``_solve_auto`` for the null-space W without forming C where no constraint binds: the minimum-norm fit
    in closed form from C_i = [[R_i, 0], [[f_i]x R_i, R_i]] with R_i a rotation (module docstring).

    Per foot i with scale s_i (1 without a split), the scaled C S has (C S)(C S)^T = sum s_i^2 C_i C_i^T =
    [[a I, -[g]x], [[g]x, a I - sum s_i^2 [f_i]x^2]] with a = sum s_i^2, g = sum s_i^2 f_i. Eliminating the
    force rows leaves a 3x3 system in the moment part, K y_m = d_M - c x d_F with c = g / a and
    K = a I + sum s_i^2 (|u_i|^2 I - u_i u_i^T), u_i = f_i - c (positive definite, K >= a I); then
    y_f = d_F / a + c x y_m, and y_i = s_i C_i^T y = s_i [R_i^T (y_f - f_i x y_m); R_i^T y_m]. In single
    support C^-1 d = [R^T d_F; R^T (d_M - f x d_F)]. The frames a constraint binds go on as in ``_solve_auto``
    (C of those frames only). Returns x (m, 6k), status (m,), the Clarabel frames and C x (m, 6)."""
    m = dd.shape[0]
    k = len(rot)
    d_f, d_m = dd[:, :3], dd[:, 3:]
    scale = np.ones((m, k)) if foot_scale is None else np.asarray(foot_scale, np.float64)
    y = np.empty((m, 6 * k))
    if k == 1:
        y[:, :3] = np.einsum("nji,nj->ni", rot[0], d_f)
        y[:, 3:] = np.einsum("nji,nj->ni", rot[0], d_m - cross3(lever[0], d_f))
    else:
        s2 = scale * scale
        a = s2[:, 0].copy()
        for i in range(1, k):
            a += s2[:, i]
        g = s2[:, 0:1] * lever[0]
        for i in range(1, k):
            g = g + s2[:, i : i + 1] * lever[i]
        c = g / a[:, None]
        # K = (a + sum s^2 |u|^2) I - sum s^2 u u^T, by its six distinct entries.
        diag = a.copy()
        off = np.zeros((6, m))  # xx yy zz xy xz yz of sum s^2 u u^T
        for i in range(k):
            u = lever[i] - c
            w_u = s2[:, i, None] * u
            ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
            off[0] += w_u[:, 0] * ux
            off[1] += w_u[:, 1] * uy
            off[2] += w_u[:, 2] * uz
            off[3] += w_u[:, 0] * uy
            off[4] += w_u[:, 0] * uz
            off[5] += w_u[:, 1] * uz
        diag += off[0] + off[1] + off[2]
        y_m = _solve_sym3(
            (diag - off[0], -off[3], -off[4], diag - off[1], -off[5], diag - off[2]),
            d_m - cross3(c, d_f),
        )
        y_f = d_f / a[:, None] + cross3(c, y_m)
        for i in range(k):
            si = scale[:, i, None]
            y[:, 6 * i : 6 * i + 3] = si * np.einsum("nji,nj->ni", rot[i], y_f - cross3(lever[i], y_m))
            y[:, 6 * i + 3 : 6 * i + 6] = si * np.einsum("nji,nj->ni", rot[i], y_m)
    st = np.full(m, STATUS_SOLVED, dtype=np.int8)
    tol = _FEASIBILITY_RTOL * np.maximum(1.0, row_norms(dd))
    fin = finite_rows(y)
    ok = fin & _satisfied(prob.g, y, tol)
    st[ok] = STATUS_EXACT
    bad = np.flatnonzero(~ok & fin)
    todo = np.flatnonzero(~fin)
    if bad.size or todo.size:
        rows = np.union1d(bad, todo)
        cols = np.repeat(scale[rows], 6, axis=1)
        cs = (
            np.concatenate(
                [
                    newton_euler_matrix(np.zeros((rows.size, 3)), lever[i][rows], rot[i][rows])
                    for i in range(k)
                ],
                axis=2,
            )
            * cols[:, None, :]
        )
        conv = np.zeros(bad.size, dtype=bool)
        if bad.size:
            sel = np.searchsorted(rows, bad)  # rows: sorted, holds bad
            try:
                hinv = hessian_inverse(cs[sel], w, "null_space")
                ya, conv = active_set_reduced(y[bad], hinv, prob.g, tol[bad])
                y[bad[conv]] = ya[conv]
            except np.linalg.LinAlgError:
                conv[:] = False
        todo = np.unique(np.concatenate([bad[~conv], todo]))
        if todo.size:
            sel = np.searchsorted(rows, todo)
            wmat = regularization_matrix(cs[sel], w, "null_space")
            for jj, j in enumerate(todo):
                cj = cs[sel[jj]]
                hess = cj.T @ cj + wmat[jj]
                # d scaled to order 1 for Clarabel's tolerances (homogeneous constraints: x scales with d).
                sc = max(1.0, float(np.linalg.norm(dd[j])))
                yj, st[j] = prob.direct.solve(2.0 * hess, -2.0 * cj.T @ (dd[j] / sc))
                y[j] = yj * sc
    x = y * np.repeat(scale, 6, axis=1)
    # C x = sum_i [R_i F_i; f_i x (R_i F_i) + R_i M_i] (the wrenches in the world, moments about the CoM).
    cx = np.zeros((m, 6))
    for i in range(k):
        f_w = np.einsum("nij,nj->ni", rot[i], x[:, 6 * i : 6 * i + 3])
        m_w = np.einsum("nij,nj->ni", rot[i], x[:, 6 * i + 3 : 6 * i + 6])
        cx[:, :3] += f_w
        cx[:, 3:] += cross3(lever[i], f_w) + m_w
    return x, st, todo, cx


def _solve_sym3(k: tuple[F64, F64, F64, F64, F64, F64], b: F64) -> F64:
    """Solve K y = b for stacked symmetric positive definite 3x3 K given by its entries (k00, k01, k02, k11,
    k12, k22), each (m,), and b (m, 3), by the adjugate (K here is well conditioned: its eigenvalues lie in
    [a, a + sum s_i^2 |u_i|^2])."""
    k00, k01, k02, k11, k12, k22 = k
    c00 = k11 * k22 - k12 * k12
    c01 = k02 * k12 - k01 * k22
    c02 = k01 * k12 - k02 * k11
    c11 = k00 * k22 - k02 * k02
    c12 = k01 * k02 - k00 * k12
    c22 = k00 * k11 - k01 * k01
    det = k00 * c00 + k01 * c01 + k02 * c02
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    out = np.empty_like(b)
    out[:, 0] = (c00 * b0 + c01 * b1 + c02 * b2) / det
    out[:, 1] = (c01 * b0 + c11 * b1 + c12 * b2) / det
    out[:, 2] = (c02 * b0 + c12 * b1 + c22 * b2) / det
    return out


def _satisfied(g: F64, x: F64, tol: F64) -> np.ndarray:
    """(m,) bool: G x <= tol row by row, each row's sum over its non-zero entries only (G is sparse: one or
    two per row), in order (so a frame's verdict does not depend on the batch)."""
    ok = np.ones(x.shape[0], dtype=bool)
    for row in g:
        nz = np.flatnonzero(row)
        if nz.size == 0:
            ok &= tol >= 0.0
            continue
        v = row[nz[0]] * x[:, nz[0]]
        for j in nz[1:]:
            v = v + row[j] * x[:, j]
        ok &= v <= tol
    return ok


def solve_wrench_qp(
    qp: WrenchQp,
    com_world: F64,
    sole_position_world: dict[str, F64],
    sole_rotation_world: dict[str, F64],
    d: F64,
    contact: dict[str, np.ndarray],
    method: str = "auto",
) -> WrenchQpResult:
    """Solve QP (13) at every frame. ``d`` (n, 6) = [m (c_dd - g); H_dot] in the world, about the CoM.
    ``sole_rotation_world``: rotation matrices (orthonormal to rounding, as the kinematics give them: the
    closed form of method "auto" relies on R R^T = I)."""
    if method not in ("auto", "cvxpy"):
        raise ValueError(f"method must be 'auto' or 'cvxpy', not {method!r}")
    started = time.perf_counter()
    n = d.shape[0]
    feet = qp.feet
    lever = {f: sole_position_world[f] - com_world for f in feet}  # f_i: sole origin about the CoM
    closed = method == "auto" and qp.regularize == "null_space"
    on = np.stack([np.asarray(contact[f], dtype=bool) for f in feet], axis=1)  # (n, feet)
    finite = finite_rows(d)
    for f in feet:  # C_i is finite where its rotation and lever are
        finite &= finite_rows(sole_rotation_world[f])
        finite &= finite_rows(lever[f])
    wrench = {f: np.zeros((n, 6)) for f in feet}
    share = {f: np.zeros(n) for f in feet}
    status = np.full(n, STATUS_NO_CONTACT, dtype=np.int8)
    residual = row_norms(np.where(finite[:, None], d, np.nan))
    solver_frames = 0
    for subset, prob in qp.problems.items():
        mask = finite & all_rows(on == np.array([f in subset for f in feet]))
        idx = np.flatnonzero(mask)
        if idx.size == 0:
            continue
        dd = d[idx]
        st = np.full(idx.size, STATUS_SOLVED, dtype=np.int8)
        scale = None
        if len(subset) > 1 and qp.split == "zmp":
            bounds = qp.sole_bounds or {}
            sh = zmp_foot_shares(
                com_world[idx],
                [sole_position_world[f][idx] for f in subset],
                [sole_rotation_world[f][idx] for f in subset],
                [bounds[f] for f in subset],
                dd,
                qp.min_share,
            )
            for i, f in enumerate(subset):
                share[f][idx] = sh[:, i]
            # S = sqrt(k share): W = S^-1 W_0(C S) S^-1 (regularization_matrix); an even split is S = I.
            scale = np.sqrt(len(subset) * sh)
        else:
            for f in subset:
                share[f][idx] = 1.0 / len(subset)
        if closed:
            x, st, todo, cx = _solve_closed(
                prob,
                [sole_rotation_world[f][idx] for f in subset],
                [lever[f][idx] for f in subset],
                dd,
                scale,
                qp.regularization,
            )
        else:
            cmat = np.concatenate(
                [
                    newton_euler_matrix(
                        com_world[idx], sole_position_world[f][idx], sole_rotation_world[f][idx]
                    )
                    for f in subset
                ],
                axis=2,
            )  # (m, 6, 6k)
            if method == "auto":
                cols = column_scale(scale, cmat.shape[2])
                if cols is None:
                    x, st, todo = _solve_auto(prob, cmat, dd, qp.regularization, qp.regularize)
                else:
                    # Solved for y = S^-1 x with C S and the unscaled W: the same QP, since G's rows are per
                    # foot and homogeneous, so G S y <= 0 exactly when G y <= 0.
                    y, st, todo = _solve_auto(
                        prob, cmat * cols[:, None, :], dd, qp.regularization, qp.regularize
                    )
                    x = y * cols
            else:
                wmat = regularization_matrix(cmat, qp.regularization, qp.regularize, scale)
                x = np.full((idx.size, cmat.shape[2]), np.nan)
                todo = np.arange(idx.size)
                for j in todo:
                    x[j], st[j] = _solve_cvxpy(prob, cmat[j], dd[j], wmat[j])
            cx = (cmat @ x[..., None])[..., 0]
        solver_frames += int(todo.size)
        for i, f in enumerate(subset):
            wrench[f][idx] = x[:, 6 * i : 6 * i + 6]
        status[idx] = st
        residual[idx] = row_norms(cx - dd)
    for f in feet:
        wrench[f][~finite] = np.nan
        share[f][~finite] = np.nan
    status[~finite] = STATUS_NO_DATA
    elapsed = time.perf_counter() - started
    return WrenchQpResult(
        feet=feet,
        wrench_sole=wrench,
        status=status,
        residual=residual,
        solver_frames=solver_frames,
        frames_per_s=float(n / elapsed) if elapsed > 0 else float("inf"),
        share=share,
    )


def _solve_cvxpy(problem: _Problem, c: F64, d: F64, w: F64) -> tuple[F64, int]:
    prob = problem.cvxpy()
    # W is PSD (w I or w times a projector): its symmetric square root through an eigendecomposition.
    lam, vec = np.linalg.eigh(w)
    prob.w_sqrt.value = (vec * np.sqrt(np.clip(lam, 0.0, None))) @ vec.T
    scale = max(1.0, float(np.linalg.norm(d)))
    prob.c.value = c
    prob.d.value = d / scale
    return clarabel_solve(prob.problem, prob.x, scale, c.shape[1])


def clarabel_solve(problem: Any, x: Any, scale: float, n: int) -> tuple[F64, int]:
    """Solve a parametrised CVXPY problem whose data were divided by ``scale`` with Clarabel: its variable
    ``x`` (n values) times ``scale`` and the STATUS_* of the solve (NaN where it failed)."""
    import cvxpy as cp

    try:
        problem.solve(solver=cp.CLARABEL, **CLARABEL_TOLERANCES)
    except cp.error.SolverError:
        return np.full(n, np.nan), STATUS_FAILED
    if problem.status == cp.OPTIMAL:
        return np.asarray(x.value, dtype=np.float64) * scale, STATUS_SOLVED
    if problem.status == cp.OPTIMAL_INACCURATE and x.value is not None:
        return np.asarray(x.value, dtype=np.float64) * scale, STATUS_INACCURATE
    return np.full(n, np.nan), STATUS_FAILED


def skew(v: F64) -> F64:
    """[v]x for a batch of vectors (..., 3) -> (..., 3, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _block_diag(blocks: list[F64]) -> F64:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out
