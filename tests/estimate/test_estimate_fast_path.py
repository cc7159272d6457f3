"""The fast QP path states the same problem as the CVXPY model, and the smoothing options behave as claimed."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.estimate.smoothing import kalman_smooth, smoothing_gain, zero_lag_smooth
from grf_audit.estimate.wrench_qp import (
    build_wrench_qp,
    hessian_inverse,
    newton_euler_matrix,
    regularization_matrix,
    unconstrained_optimum,
)
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config

MG = suralp.TOTAL_MASS_KG * 9.81


@pytest.fixture(scope="module")
def cfg():
    return parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")


def _c(subset: tuple[str, ...], n: int, rng: np.random.Generator) -> np.ndarray:
    com = np.column_stack([rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), np.full(n, 0.75)])
    blocks = []
    for f in subset:
        y = 0.09 if f == "left" else -0.09
        pos = np.column_stack([rng.uniform(-0.1, 0.1, n), np.full(n, y), np.zeros(n)])
        rot = Rotation.from_euler("zyx", rng.uniform(-0.3, 0.3, (n, 3))).as_matrix()
        blocks.append(newton_euler_matrix(com, pos, rot))
    return np.concatenate(blocks, axis=2)


@pytest.mark.parametrize("regularize", ["null_space", "identity"])
@pytest.mark.parametrize("scaled", [False, True])
def test_fast_path_matrices_are_the_cvxpy_models(cfg, regularize, scaled) -> None:
    """For every set of feet: the CVXPY objective at random N equals the fast path's quadratic
    N^T H N - 2 d^T C N + d^T d with H^-1 from ``hessian_inverse``, the CVXPY constraint is G N <= 0 with the
    fast path's G, and the closed form zeroes the objective's gradient; also with per-foot scales (the ZMP
    split's W = S^-1 W_0(C S) S^-1, which the fast path solves as y = S^-1 N with C S)."""
    qp = build_wrench_qp(cfg, regularize=regularize)
    rng = np.random.default_rng(5)
    for subset, prob in qp.problems.items():
        n = 5
        c = _c(subset, n, rng)
        d = np.column_stack(
            [rng.normal(0, 50, (n, 2)), rng.uniform(0.5, 1.5, n) * MG, rng.normal(0, 20, (n, 3))]
        )
        k = len(subset)
        share = rng.dirichlet(np.ones(k), n) if k > 1 else np.ones((n, 1))
        scale = np.sqrt(k * np.clip(share, 0.02, None)) if scaled else None
        w = regularization_matrix(c, qp.regularization, regularize, scale)
        hinv = hessian_inverse(c, qp.regularization, regularize, scale)
        x_u = unconstrained_optimum(c, d, qp.regularization, regularize, scale)
        for j in range(n):
            h = np.linalg.inv(hinv[j])
            np.testing.assert_allclose(h, c[j].T @ c[j] + w[j], rtol=1e-6, atol=1e-6 * np.abs(h).max())
            lam, vec = np.linalg.eigh(w[j])
            model = prob.cvxpy()
            model.w_sqrt.value = (vec * np.sqrt(np.clip(lam, 0, None))) @ vec.T
            model.c.value, model.d.value = c[j], d[j]
            for _ in range(3):
                x = rng.normal(0, 100, c.shape[2])
                model.x.value = x
                fast = x @ h @ x - 2 * d[j] @ c[j] @ x + d[j] @ d[j]
                assert model.problem.objective.value == pytest.approx(fast, rel=1e-8)
                (con,) = model.problem.constraints
                np.testing.assert_allclose(con.expr.value, prob.g @ x, rtol=1e-12, atol=1e-9)
            grad = 2 * h @ x_u[j] - 2 * c[j].T @ d[j]
            assert np.max(np.abs(grad)) < 1e-7 * MG


def test_zero_lag_smoothing_has_no_lag_no_transient_and_keeps_intervals_apart() -> None:
    dt = 1e-3
    t = np.arange(2000) * dt
    x = np.column_stack([500 + 100 * np.sin(2 * np.pi * 2.0 * t), np.full(t.size, 300.0)])
    on = np.ones(t.size, bool)
    on[1000:1100] = False
    x[1000:1100] = 0.0
    y = zero_lag_smooth(x, on, smoothing_gain(25.0, dt))
    np.testing.assert_allclose(y[:, 1][on], 300.0, rtol=1e-12)  # initialised from the data: no transient
    np.testing.assert_array_equal(y[1000:1100], 0.0)  # the gap is left alone and does not leak
    # A 2 Hz sine through a 25 Hz forward-backward filter: no phase lag, under 1 % amplitude loss.
    inner = slice(200, 800)
    lag = np.argmax(np.correlate(y[inner, 0] - 500, x[inner, 0] - 500, "full")) - (600 - 1)
    assert lag == 0
    assert np.max(np.abs(y[inner, 0] - x[inner, 0])) < 1.0


def test_paper_kalman_starts_from_zero_and_lags() -> None:
    dt = 1e-3
    x = np.full((300, 1), 600.0)
    y = kalman_smooth(x, smoothing_gain(25.0, dt))
    assert y[0, 0] < 0.5 * 600.0  # the start-up transient of the paper's Figs. 6-7
    assert y[-1, 0] == pytest.approx(600.0, rel=1e-6)
    step = np.r_[np.zeros(100), np.full(200, 1.0)][:, None]
    ys = kalman_smooth(step, smoothing_gain(25.0, dt))
    assert 0.3 < ys[106, 0] < 0.8  # causal: about 1 / (2 pi 25 Hz) = 6.4 ms to reach 1 - 1/e


def test_smoothing_options_on_a_simulated_trial(sim_trials) -> None:
    from grf_audit.audit import load_trial
    from grf_audit.estimate import estimate
    from grf_audit.estimate.wrench_qp import sole_constraint_matrix

    log, cfg = load_trial(sim_trials["healthy"], None)
    base = estimate(log, cfg)
    for mode in ("zero_lag", "kalman"):
        est = estimate(log, cfg, smoothing=mode)
        np.testing.assert_array_equal(est.phase, base.phase)
        tot = sum(est.wrench_sole[f][:, 2] for f in est.feet)
        tot0 = sum(base.wrench_sole[f][:, 2] for f in base.feet)
        late = (est.t_ns - est.t_ns[0]) * 1e-9 > 0.3
        assert np.sqrt(np.mean((tot - tot0)[late] ** 2)) < 0.06 * MG
        for f in est.feet:
            g = sole_constraint_matrix(cfg.friction_coefficient, cfg.feet[f].sole_polygon_bounds)
            assert np.all(
                est.wrench_sole[f] @ g.T <= 1e-7 * MG
            )  # still inside the cone (convex combinations)
    assert abs(tot[0]) < 0.5 * MG  # kalman: starts from zero as in the paper
    with pytest.raises(ValueError, match="smoothing"):
        estimate(log, cfg, smoothing="median")


def _poses(
    n: int, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    com = np.column_stack([rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), np.full(n, 0.75)])
    pos, rot = {}, {}
    for f, y in (("left", 0.09), ("right", -0.09)):
        pos[f] = np.column_stack([rng.uniform(-0.15, 0.15, n), np.full(n, y), rng.normal(0, 0.01, n)])
        rot[f] = Rotation.from_euler("zyx", rng.uniform(-0.4, 0.4, (n, 3))).as_matrix()
    return com, pos, rot


@pytest.mark.parametrize("split", ["zmp", "even"])
def test_closed_form_wrench_qp_is_the_matrix_fast_path(cfg, split) -> None:
    """QP (13) with the null-space W is solved without forming C where no constraint binds (the blocks of
    C C^T in closed form): the same wrenches and statuses as the path through the matrices C (``_solve_auto``
    on C S), in single and double support, with and without the ZMP split, bound frames included."""
    from grf_audit.estimate.wrench_qp import _solve_auto, column_scale, solve_wrench_qp

    qp = build_wrench_qp(cfg, split=split)
    rng = np.random.default_rng(11)
    n = 3000
    com, pos, rot = _poses(n, rng)
    d = np.column_stack(
        [rng.normal(0, 0.25 * MG, (n, 2)), rng.uniform(0.3, 1.5, n) * MG, rng.normal(0, 60.0, (n, 3))]
    )
    contact = {"left": rng.random(n) < 0.7, "right": rng.random(n) < 0.7}
    res = solve_wrench_qp(qp, com, pos, rot, d, contact)
    for subset, prob in qp.problems.items():
        idx = np.flatnonzero(
            (contact["left"] == ("left" in subset)) & (contact["right"] == ("right" in subset))
        )
        c = np.concatenate([newton_euler_matrix(com[idx], pos[f][idx], rot[f][idx]) for f in subset], axis=2)
        scale = None
        if len(subset) > 1 and split == "zmp":
            assert res.share is not None
            scale = np.sqrt(2.0 * np.column_stack([res.share[f][idx] for f in subset]))
        cols = column_scale(scale, c.shape[2])
        cs = c if cols is None else c * cols[:, None, :]
        y, st, _ = _solve_auto(prob, cs, d[idx], qp.regularization, "null_space")
        x = y if cols is None else y * cols
        got = np.concatenate([res.wrench_sole[f][idx] for f in subset], axis=1)
        np.testing.assert_allclose(got, x, rtol=0, atol=1e-9 * MG)
        np.testing.assert_array_equal(res.status[idx], st)
        assert np.count_nonzero(st == 0) > 20 and np.count_nonzero(st == 1) > 20  # free and bound frames
        cx = np.einsum("mij,mj->mi", c, got)
        np.testing.assert_allclose(res.residual[idx], np.linalg.norm(cx - d[idx], axis=1), atol=1e-9 * MG)


def test_point_qp_active_set_is_the_kkt_iteration(cfg) -> None:
    """QP (20)'s bound frames (a CoP near or past the sole's edge) go through the multipliers' iteration with
    the active sets' systems inverted once per foot: the same forces as the full KKT iteration
    (``active_set_qp``), exact zeros on the points that carry nothing."""
    from grf_audit.estimate.point_qp import build_point_qp, solve_point_qp
    from grf_audit.estimate.wrench_qp import active_set_qp

    foot = cfg.feet["left"]
    pqp = build_point_qp(foot)
    rng = np.random.default_rng(12)
    n = 4000
    fz = rng.uniform(10.0, 1200.0, n)
    cop = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.1, 0.1, n)])  # partly off the sole
    w = np.zeros((n, 6))
    w[:, 2], w[:, 3], w[:, 4] = fz, fz * cop[:, 1], -fz * cop[:, 0]
    res = solve_point_qp(pqp, w, np.ones(n, bool))
    bound = np.flatnonzero(res.status == 1)
    assert bound.size > 500
    k = pqp.points_sole.shape[0]
    c = np.vstack([pqp.points_sole[:, 0], pqp.points_sole[:, 1]])
    rhs = np.column_stack([-w[bound, 4], w[bound, 3]])
    ref, conv = active_set_qp(
        np.broadcast_to(pqp.hessian, (bound.size, k, k)),
        -(rhs @ c),
        -np.eye(k),
        np.zeros((bound.size, k)),
        1e-9 * fz[bound],
        a_eq=np.ones((1, k)),
        b_eq=fz[bound, None],
    )
    assert conv.all()
    assert np.all(np.abs(res.normal_force[bound] - ref) <= 1e-9 * fz[bound, None])
    assert np.min(res.normal_force) == 0.0  # active points: exactly zero, not a rounding residue below
    np.testing.assert_allclose(res.normal_force.sum(axis=1), fz, rtol=1e-12)
