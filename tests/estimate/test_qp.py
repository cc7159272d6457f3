"""QP (13) and QP (20): physical invariants, the closed form against CVXPY, the observability null space."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from grf_audit.estimate.point_qp import build_point_qp, observation_matrix, solve_point_qp
from grf_audit.estimate.wrench_qp import (
    STATUS_EXACT,
    STATUS_NO_CONTACT,
    STATUS_NO_DATA,
    STATUS_SOLVED,
    build_wrench_qp,
    newton_euler_matrix,
    regularization_matrix,
    solve_wrench_qp,
)
from grf_audit.robot import suralp
from grf_audit.robot.config import parse_config

MG = suralp.TOTAL_MASS_KG * 9.81
FEET = ("left", "right")


@pytest.fixture(scope="module")
def cfg():
    return parse_config(suralp.config_document(), suralp.urdf(), "suralp test config")


@pytest.fixture(scope="module")
def qp(cfg):
    return build_wrench_qp(cfg)


def _frames(n: int, seed: int, yaw: float = 0.0, tilt: float = 0.0):
    """Soles at y = +-0.09 (left, right), randomly yawed and tilted; CoM 0.75 m above, offset at random."""
    rng = np.random.default_rng(seed)
    pos = {
        "left": np.column_stack([rng.uniform(-0.1, 0.1, n), 0.09 + rng.uniform(-0.02, 0.02, n), np.zeros(n)]),
        "right": np.column_stack(
            [rng.uniform(-0.1, 0.1, n), -0.09 + rng.uniform(-0.02, 0.02, n), np.zeros(n)]
        ),
    }
    rot = {
        f: Rotation.from_euler(
            "zyx", np.column_stack([rng.uniform(-yaw, yaw, n), rng.uniform(-tilt, tilt, (n, 2))])
        ).as_matrix()
        for f in FEET
    }
    com = np.column_stack([rng.uniform(-0.06, 0.08, n), rng.uniform(-0.05, 0.05, n), np.full(n, 0.75)])
    return com, pos, rot


def _violation(cfg, qp, wrench_sole: dict[str, np.ndarray]) -> float:
    """Largest G w over the feet, relative to the body weight (<= 0 when every constraint holds)."""
    return max(float(np.max(wrench_sole[f] @ qp.constraint_sole[f].T)) for f in FEET) / MG


def test_standing_forces_sum_to_weight_and_cop_is_under_the_com(cfg, qp) -> None:
    n = 200
    com, pos, rot = _frames(n, 0)
    for f in FEET:
        pos[f][:, 0] = 0.0  # feet side by side: the CoM is always above the support polygon
    rot = {f: np.tile(np.eye(3), (n, 1, 1)) for f in FEET}
    d = np.tile([0.0, 0.0, MG, 0.0, 0.0, 0.0], (n, 1))
    both = {f: np.ones(n, bool) for f in FEET}
    res = solve_wrench_qp(qp, com, pos, rot, d, both)
    w = res.wrench_sole
    total = w["left"] + w["right"]
    np.testing.assert_allclose(total[:, 2], MG, rtol=1e-7)
    np.testing.assert_allclose(total[:, :2], 0.0, atol=1e-6)
    # The two feet's combined CoP (moments about the world origin on the ground) is the CoM's projection.
    m_origin = np.sum([np.cross(pos[f], w[f][:, :3]) + w[f][:, 3:] for f in FEET], axis=0)
    cop = np.column_stack([-m_origin[:, 1], m_origin[:, 0]]) / total[:, 2:3]
    inside = res.status == STATUS_EXACT  # where no CoP bound binds the fit is exact
    assert inside.mean() > 0.5
    np.testing.assert_allclose(cop[inside], com[inside, :2], atol=1e-6)
    assert _violation(cfg, qp, w) < 1e-9
    # The print's W = 0.01 I shrinks the fit: about 1 % of the weight missing (module docstring).
    paper = solve_wrench_qp(build_wrench_qp(cfg, 0.01, "identity"), com, pos, rot, d, both)
    short = 1.0 - (paper.wrench_sole["left"][:, 2] + paper.wrench_sole["right"][:, 2]) / MG
    assert np.all((short > 0.002) & (short < 0.012))


def test_constraints_hold_and_closed_form_matches_cvxpy(cfg, qp) -> None:
    n = 300
    rng = np.random.default_rng(1)
    com, pos, rot = _frames(n, 2, yaw=0.6, tilt=0.08)
    d = np.column_stack(
        [rng.normal(0, 0.15 * MG, (n, 2)), rng.uniform(0.5, 1.5, n) * MG, rng.normal(0, 40.0, (n, 3))]
    )
    code = rng.integers(0, 4, n)  # 0 both, 1 left only, 2 right only, 3 none
    contact = {"left": (code == 0) | (code == 1), "right": (code == 0) | (code == 2)}
    d[5] = np.nan
    auto = solve_wrench_qp(qp, com, pos, rot, d, contact, method="auto")
    ref = solve_wrench_qp(qp, com, pos, rot, d, contact, method="cvxpy")
    ok = auto.status != STATUS_NO_DATA
    assert auto.status[5] == STATUS_NO_DATA and np.all(np.isnan(auto.wrench_sole["left"][5]))
    assert np.all(auto.status[ok & (code == 3)] == STATUS_NO_CONTACT)
    solved = ok & (code != 3)
    assert (
        np.sum(auto.status[solved] == STATUS_EXACT) > 20 and np.sum(auto.status[solved] == STATUS_SOLVED) > 20
    )
    assert np.all(ref.status[solved] == STATUS_SOLVED)
    for f in FEET:
        np.testing.assert_allclose(auto.wrench_sole[f][ok], ref.wrench_sole[f][ok], atol=1e-5 * MG)
        assert np.all(auto.wrench_sole[f][ok & ~contact[f]] == 0.0)  # erratum 2: the whole wrench
    assert _violation(cfg, qp, {f: auto.wrench_sole[f][ok] for f in FEET}) < 1e-7
    np.testing.assert_allclose(auto.residual[ok], ref.residual[ok], atol=1e-4 * MG)


def test_closed_form_is_the_least_squares_solution(cfg, qp) -> None:
    """Where no constraint is active, the QP's optimum is the regularised least-squares solution (lstsq)."""
    n = 100
    com, pos, rot = _frames(n, 3, yaw=0.3, tilt=0.05)
    d = np.tile([0.0, 0.0, MG, 0.0, 0.0, 0.0], (n, 1))
    d[:, :2] += np.random.default_rng(3).normal(0, 20.0, (n, 2))
    contact = {"left": np.ones(n, bool), "right": np.r_[np.ones(50, bool), np.zeros(50, bool)]}
    res = solve_wrench_qp(qp, com, pos, rot, d, contact)
    even = solve_wrench_qp(build_wrench_qp(cfg, split="even"), com, pos, rot, d, contact)
    paper_qp = build_wrench_qp(cfg, 0.01, "identity", split="even")
    paper = solve_wrench_qp(paper_qp, com, pos, rot, d, contact)
    assert res.share is not None
    for k in np.flatnonzero((res.status == STATUS_EXACT) & (even.status == STATUS_EXACT)):
        feet = [f for f in FEET if contact[f][k]]
        blocks = [newton_euler_matrix(com[k : k + 1], pos[f][k : k + 1], rot[f][k : k + 1])[0] for f in feet]
        c = np.concatenate(blocks, axis=1)
        # Null-space W: the minimum-norm exact fit (lstsq) in double support, the exact solve in single; with
        # the ZMP split the S^-2-weighted one: x = S lstsq(C S, d), S = sqrt(2 share) per foot.
        x = np.linalg.lstsq(c, d[k], rcond=None)[0]
        np.testing.assert_allclose(np.concatenate([even.wrench_sole[f][k] for f in feet]), x, atol=1e-7 * MG)
        s = np.repeat([np.sqrt(len(feet) * res.share[f][k]) for f in feet], 6)
        x = s * np.linalg.lstsq(c * s, d[k], rcond=None)[0]
        got = np.concatenate([res.wrench_sole[f][k] for f in feet])
        np.testing.assert_allclose(got, x, atol=1e-7 * MG)
        # Either way the data's part, the total wrench, is fitted exactly: only the split differs.
        np.testing.assert_allclose(c @ got, d[k], atol=1e-7 * MG)
        if paper.status[k] == STATUS_EXACT:  # the print's W = w I: ridge regression, lstsq on [C; sqrt(w) I]
            a = np.vstack([c, np.sqrt(0.01) * np.eye(c.shape[1])])
            x = np.linalg.lstsq(a, np.concatenate([d[k], np.zeros(c.shape[1])]), rcond=None)[0]
            got = np.concatenate([paper.wrench_sole[f][k] for f in feet])
            np.testing.assert_allclose(got, x, atol=1e-7 * MG)
    assert np.sum(res.status == STATUS_EXACT) > 50


def test_single_support_cop_and_friction_bounds_bind(cfg, qp) -> None:
    n = 2
    com = np.array([[0.3, 0.09, 0.75], [0.0, 0.09, 0.75]])  # CoM 0.3 m ahead of the left sole
    pos = {"left": np.array([[0.0, 0.09, 0.0]] * n), "right": np.array([[0.0, -0.09, 0.0]] * n)}
    rot = {f: np.tile(np.eye(3), (n, 1, 1)) for f in FEET}
    d = np.array([[0.0, 0.0, MG, 0.0, 0.0, 0.0], [2.0 * MG, 0.0, MG, 0.0, 0.0, 0.0]])  # 2nd: slipping
    contact = {"left": np.ones(n, bool), "right": np.zeros(n, bool)}
    res = solve_wrench_qp(qp, com, pos, rot, d, contact)
    w = res.wrench_sole["left"]
    x_max = cfg.feet["left"].sole_polygon_bounds[1]
    assert res.status[0] == STATUS_SOLVED and -w[0, 4] / w[0, 2] == pytest.approx(x_max, abs=1e-6)
    mu = cfg.friction_coefficient
    assert res.status[1] == STATUS_SOLVED and w[1, 0] == pytest.approx(mu * w[1, 2], rel=1e-6)


def test_point_forces_sum_to_fz_and_reproduce_the_cop(cfg) -> None:
    foot = cfg.feet["left"]
    pqp = build_point_qp(foot)
    rng = np.random.default_rng(4)
    n = 400
    x_min, x_max, y_min, y_max = foot.sole_polygon_bounds
    fz = rng.uniform(0.0, 1.2 * MG, n)
    cop = np.column_stack([rng.uniform(x_min, x_max, n), rng.uniform(y_min, y_max, n)])
    cop[:10] = foot.contact_points_sole[rng.integers(0, 4, 10), :2]  # CoP on a corner: all load there
    wrench = np.zeros((n, 6))
    wrench[:, 2] = fz
    wrench[:, 3] = cop[:, 1] * fz
    wrench[:, 4] = -cop[:, 0] * fz
    contact = np.ones(n, bool)
    contact[-5:] = False
    res = solve_point_qp(pqp, wrench, contact)
    f = res.normal_force
    assert np.all(f >= -1e-9 * MG)
    np.testing.assert_allclose(f[:-5].sum(axis=1), fz[:-5], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(
        f[:-5] @ observation_matrix(foot.contact_points_sole).T, wrench[:-5, [2, 3, 4]], rtol=1e-4, atol=1e-6
    )  # CoP kept even on a corner
    assert np.all(f[-5:] == 0.0)
    for k in range(10):
        corner = int(np.argmax(f[k]))
        assert f[k, corner] == pytest.approx(fz[k], rel=2e-4)  # W trades 5e-5 of fit for the twist
    ref = solve_point_qp(pqp, wrench, contact, method="cvxpy")
    obs = observation_matrix(foot.contact_points_sole)
    np.testing.assert_allclose(f @ obs.T, ref.normal_force @ obs.T, atol=1e-6 * MG)
    # The twist costs only w = 1e-6: an interior-point solver pins it to ~1 N, the closed form exactly.
    np.testing.assert_allclose(f, ref.normal_force, atol=1.0)


def test_null_space_is_the_twist_and_is_left_at_zero(cfg) -> None:
    pqp = build_point_qp(cfg.feet["right"])
    assert pqp.null_space.shape == (4, 1)
    np.testing.assert_allclose(pqp.null_space[:, 0], [0.5, -0.5, -0.5, 0.5], atol=1e-12)  # Table I order
    # W picks the minimum-norm distribution: no twist in the estimate.
    wrench = np.array([[0.0, 0.0, 600.0, 600.0 * 0.02, -600.0 * 0.03, 0.0]])
    f = solve_point_qp(pqp, wrench, np.array([True])).normal_force
    assert abs(float(f[0] @ pqp.null_space[:, 0])) < 1e-6


def test_point_qp_with_an_unreachable_cop_stays_feasible(cfg) -> None:
    pqp = build_point_qp(cfg.feet["left"])
    wrench = np.array([[0.0, 0.0, 500.0, 0.0, -500.0 * 0.3, 0.0]])  # CoP 0.3 m ahead: beyond the toes
    res = solve_point_qp(pqp, wrench, np.array([True]))
    f = res.normal_force[0]
    assert res.status[0] == STATUS_SOLVED
    assert np.all(f >= -1e-9) and f.sum() == pytest.approx(500.0, rel=1e-7)
    np.testing.assert_allclose(f[[0, 2]], 0.0, atol=1e-5)  # everything on the toe corners


def test_clarabel_fallback_agrees_with_the_active_set(cfg, qp) -> None:
    """The direct Clarabel path (used where the active-set iteration gives up) solves the same problem."""
    n = 60
    rng = np.random.default_rng(7)
    com, pos, rot = _frames(n, 8, yaw=0.4, tilt=0.05)
    d = np.column_stack(
        [rng.normal(0, 0.3 * MG, (n, 2)), rng.uniform(0.5, 1.5, n) * MG, rng.normal(0, 60.0, (n, 3))]
    )
    both = {f: np.ones(n, bool) for f in FEET}
    res = solve_wrench_qp(qp, com, pos, rot, d, both)
    prob = qp.problems[FEET]
    c = np.concatenate([newton_euler_matrix(com, pos[f], rot[f]) for f in FEET], axis=2)
    assert res.share is not None
    scale = np.sqrt(2.0 * np.column_stack([res.share[f] for f in FEET]))
    w = regularization_matrix(c, qp.regularization, qp.regularize, scale)
    bound = np.flatnonzero(res.status == STATUS_SOLVED)
    assert bound.size > 10
    for k in bound:
        h = c[k].T @ c[k] + w[k]
        scale = float(np.linalg.norm(d[k]))
        x, st = prob.direct.solve(2.0 * h, -2.0 * c[k].T @ (d[k] / scale))
        assert st == STATUS_SOLVED
        np.testing.assert_allclose(
            x * scale, np.concatenate([res.wrench_sole[f][k] for f in FEET]), atol=1e-5 * MG
        )


def test_zmp_split_loads_the_foot_under_the_zmp_and_keeps_the_sum(cfg) -> None:
    """Double support, feet side by side: a ZMP midway splits evenly, a ZMP inside one sole puts all but the
    floor share on it (Kajita's distribution), in between the load follows the distances; the observable
    total is fitted, and the CVXPY reference agrees with the fast path."""
    n = 5
    pos = {"left": np.tile([0.0, 0.09, 0.0], (n, 1)), "right": np.tile([0.0, -0.09, 0.0], (n, 1))}
    rot = {f: np.tile(np.eye(3), (n, 1, 1)) for f in FEET}
    zmp_y = np.array([0.0, 0.09, -0.09, 0.01, -0.015])  # midway, on the left, on the right, two between
    com = np.column_stack([np.zeros(n), zmp_y, np.full(n, 0.75)])  # CoM over the ZMP, static: d = [0 0 mg 0]
    d = np.tile([0.0, 0.0, MG, 0.0, 0.0, 0.0], (n, 1))
    both = {f: np.ones(n, bool) for f in FEET}
    qp = build_wrench_qp(cfg)
    res = solve_wrench_qp(qp, com, pos, rot, d, both)
    ref = solve_wrench_qp(qp, com, pos, rot, d, both, method="cvxpy")
    even = solve_wrench_qp(build_wrench_qp(cfg, split="even"), com, pos, rot, d, both)
    assert res.share is not None
    fz = {f: res.wrench_sole[f][:, 2] for f in FEET}
    np.testing.assert_allclose(fz["left"][0], fz["right"][0], rtol=1e-9)
    floor = qp.min_share
    assert fz["left"][1] > (1 - 1.5 * floor) * MG and fz["right"][1] < 1.5 * floor * MG
    assert fz["right"][2] > (1 - 1.5 * floor) * MG and fz["left"][2] < 1.5 * floor * MG
    # The boxes' inner edges are at y = +-0.0225. ZMP at y = 0.01: 0.0125 m from the left box, 0.0325 m from the
    # right one, share 0.72 left; at -0.015: 0.0375 and 0.0075 m, share 0.83 right.
    np.testing.assert_allclose(res.share["left"][3], 0.0325 / 0.045)
    np.testing.assert_allclose(res.share["right"][4], 0.0375 / 0.045)
    assert 0.62 * MG < fz["left"][3] < 0.82 * MG
    assert 0.73 * MG < fz["right"][4] < 0.93 * MG
    for f in FEET:
        np.testing.assert_allclose(res.wrench_sole[f], ref.wrench_sole[f], atol=1e-5 * MG)
    # The data (the total) are fitted exactly. The even split cannot do that with the ZMP over one sole: it
    # loads the far foot, whose CoP bound then binds, and the fit gives way.
    assert np.all(res.residual < 1e-6 * MG)  # ||C N - d||: forces and moments about the CoM
    assert np.all(even.residual[1:3] > 1.0)
    np.testing.assert_allclose(res.share["left"] + res.share["right"], 1.0)
