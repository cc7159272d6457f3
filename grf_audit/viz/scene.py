"""The 3-D scene of a window of estimates: the robot posed by the floating base and the encoders, its soles,
point forces, CoPs, CoM and the friction pyramids where a constraint binds, at SCENE_RATE_HZ on the whole
trial's tick grid (``scene_rows``), so that the scene does not depend on the windows."""

from __future__ import annotations

import numpy as np

from grf_audit.estimate.estimator import Estimates, cop_from_wrench
from grf_audit.estimate.kinematics import GRAVITY_M_S2
from grf_audit.estimate.wrench_qp import sole_constraint_matrix
from grf_audit.robot.config import RobotConfig
from grf_audit.types import TrialLog
from grf_audit.viz.data import RobotScene

SCENE_RATE_HZ = 50.0  # frames per second of the 3-D scene (viz.RobotScene.rate_hz)


def scene_rows(t_ns: np.ndarray, t0_ns: int, k0: int, k1: int, first: bool) -> np.ndarray:
    """The frames of [k0, k1) of a window's stamps ``t_ns`` that the scene shows: the first frame at or after
    each tick of SCENE_RATE_HZ counted from the trial's first frame ``t0_ns`` (as ``viz.decimate`` picks
    them), and the trial's first frame in its ``first`` window."""
    step = max(1, round(1e9 / SCENE_RATE_HZ))
    ticks_passed = (t_ns - t0_ns) // step
    j = np.arange(max(k0, 1), k1)
    rows = j[ticks_passed[j] > ticks_passed[j - 1]]
    return np.concatenate([[0], rows]).astype(np.intp) if first else rows


# Measured CoP only where the foot carries this fraction of the body weight (below, the ratio is noise).
_MEASURED_COP_MIN_LOAD = 0.02


def robot_scene(log: TrialLog, config: RobotConfig, est: Estimates, rows: np.ndarray) -> RobotScene:
    """The 3-D scene at the frames ``rows`` of the window's estimates: robot posed by the floating base and the
    encoders, soles, point forces (estimated and the pressure sensors'), CoPs (estimated; measured from the
    F/T sensor, else the pressure array), CoM, and the friction pyramid where one of the foot's QP (13)
    constraints binds. Only the arrays the scene shows are indexed (1/20 of the frames at 50 Hz)."""

    kin = est.kinematics
    t_ns = est.t_ns[rows]
    n = t_ns.shape[0]
    weight = est.total_mass_kg * GRAVITY_M_S2
    joints: dict[str, np.ndarray] = {}
    if log.joints is not None and log.joints.t_ns.size:
        jt = log.joints.t_ns
        for c, name in enumerate(log.joints.names):
            q = log.joints.position[:, c]
            ok = np.isfinite(q)
            if ok.any():
                joints[config.joint_map.get(name, name)] = np.interp(t_ns, jt[ok], q[ok])
    measured_points: dict[str, np.ndarray] = {}
    cop_measured: dict[str, np.ndarray] = {}
    active: dict[str, np.ndarray] = {}
    wrench = {f: est.feet[f].wrench_sole[rows] for f in config.feet}
    for foot, fc in config.feet.items():
        fe = est.feet[foot]
        for s, f in est.measured_pressure_foot.items():
            if f == foot and s in est.measured_pressure and foot not in measured_points:
                measured_points[foot] = est.measured_pressure[s][rows]
        ft = [s for s in config.ft_sensors if s.foot == foot and s.name in est.measured_ft_wrench_sole]
        w = est.measured_ft_wrench_sole[ft[0].name][rows] if ft else None
        # A force-only sensor's sole moments are NaN (not measured): its foot's CoP is then the pressures'.
        moments = w is not None and (all(ft[0].measured) or bool(np.isfinite(w[:, 2:5]).all(axis=1).any()))
        if w is not None and (moments or foot not in measured_points):
            cop_measured[foot] = cop_from_wrench(w, np.ones(n, dtype=bool), _MEASURED_COP_MIN_LOAD * weight)
        elif foot in measured_points:
            p = measured_points[foot]
            total = p.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                cop = (p @ fc.contact_points_sole[:, :2]) / total[:, None]
            cop[~(total > _MEASURED_COP_MIN_LOAD * weight)] = np.nan
            cop_measured[foot] = cop
        # A constraint binds where G w reaches 0 (to a relative 1e-4 of the wrench: the solvers are exact).
        g = sole_constraint_matrix(config.friction_coefficient, fc.sole_polygon_bounds)
        w = np.nan_to_num(wrench[foot])
        slack = w @ g.T  # (n, 9) <= 0
        tol = 1e-4 * np.linalg.norm(g, axis=1)[None, :] * np.linalg.norm(w, axis=1)[:, None]
        contact = np.asarray(fe.contact, dtype=bool)[rows]
        active[foot] = contact & (w[:, 2] > 0) & np.any(slack > -tol, axis=1)

    def at(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else a[rows]

    return RobotScene(
        rate_hz=SCENE_RATE_HZ,
        sole_position_world={f: kin.sole[f].position_world[rows] for f in config.feet},
        sole_rotation_world={f: kin.sole[f].rotation_world[rows] for f in config.feet},
        contact_points_sole={f: fc.contact_points_sole for f, fc in config.feet.items()},
        com_world=est.com_world[rows],
        point_force_estimated={f: est.feet[f].point_normal_force[rows] for f in config.feet},
        point_force_measured=measured_points,
        cop_estimated_sole={f: est.feet[f].cop_sole[rows] for f in config.feet},
        cop_measured_sole=cop_measured,
        urdf_xml=config.urdf_xml,
        base_position_world=at(kin.base_position_world),
        base_rotation_world=at(kin.base_rotation_world),
        joint_positions=joints,
        friction_coefficient=config.friction_coefficient,
        friction_active=active,
        force_estimated_sole={f: wrench[f][:, :3] for f in config.feet},
    )
