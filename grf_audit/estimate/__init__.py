"""Estimation of the feet's contact forces from IMU and kinematics: contact phase, QP (13), QP (20)."""

from grf_audit.estimate.contact import (
    PHASE_DOUBLE,
    PHASE_LEFT,
    PHASE_NONE,
    PHASE_RIGHT,
    ContactParams,
    ContactResult,
    detect_contact,
)
from grf_audit.estimate.estimator import (
    DEFAULT_MODEL,
    MODELS,
    Estimates,
    Estimator,
    FootEstimate,
    estimate,
    estimate_aligned,
    ft_to_ground_wrench_sole,
    to_dataframe,
)
from grf_audit.estimate.point_qp import PointQp, PointQpResult, build_point_qp, solve_point_qp
from grf_audit.estimate.wrench_qp import (
    STATUS_NAMES,
    WrenchQp,
    WrenchQpResult,
    build_wrench_qp,
    solve_wrench_qp,
)

__all__ = [
    "DEFAULT_MODEL",
    "MODELS",
    "PHASE_DOUBLE",
    "PHASE_LEFT",
    "PHASE_NONE",
    "PHASE_RIGHT",
    "STATUS_NAMES",
    "ContactParams",
    "ContactResult",
    "Estimates",
    "Estimator",
    "FootEstimate",
    "PointQp",
    "PointQpResult",
    "WrenchQp",
    "WrenchQpResult",
    "build_point_qp",
    "build_wrench_qp",
    "detect_contact",
    "estimate",
    "estimate_aligned",
    "ft_to_ground_wrench_sole",
    "solve_point_qp",
    "solve_wrench_qp",
    "to_dataframe",
]
