"""How the total contact wrench is shared between the feet in double support: the weights of W in QP (13).

In double support the data determine only the sum of the feet's wrenches (NOTES.md); the split is whatever
W prefers. The paper's ``W = 0.01 I`` (and its null-space form) prefers the minimum-norm split, about half
each, whatever the robot does: a foot that is about to lift off, or that the contact detection still holds
down a few frames after it has, gets half the weight. Physics says more: the whole-body ZMP (the CoP of the
total wrench on the ground) lies in the convex hull of the loaded soles, and a foot far from it carries
little. Kajita's distribution (Kajita et al., "Introduction to Humanoid Robotics", ZMP-based force
distribution) gives each foot a share falling with its distance from the ZMP:

    share_L = dist(ZMP, sole_R) / (dist(ZMP, sole_L) + dist(ZMP, sole_R)),   share_R = 1 - share_L,

with dist the distance in the ground plane from the ZMP to the foot's contact box (zero inside it), so a
ZMP inside one sole puts (almost) all the load on it, and one midway splits it evenly. The shares enter QP
(13) as a per-frame diagonal W (wrench_qp module): they only choose among the splits that fit the data, the
observable sum is untouched. ``min_share`` keeps every foot in contact a little load, so that a ZMP error
near a sole's edge does not switch a foot off outright.
"""

from __future__ import annotations

import numpy as np

from grf_audit.types import F64

DEFAULT_MIN_SHARE = 0.02  # no foot in contact is given less than this fraction of the load
# Below this total normal force (N) the ZMP is not defined: split evenly.
_MIN_FZ_N = 1.0


def zmp_world(com_world: F64, d: F64, ground_z: F64) -> F64:
    """ZMP (n, 2) in world x, y on the plane z = ``ground_z`` (n,), from d = [F; M about the CoM] (eq. (4)).

    The moment about p = c - r is M_c + r x F; its horizontal part vanishes at the ZMP:
    r_x = (M_y + r_z F_x) / F_z, r_y = (r_z F_y - M_x) / F_z with r_z = c_z - ground_z. NaN where F_z is too
    small for a ZMP."""
    f, m = d[:, :3], d[:, 3:]
    rz = com_world[:, 2] - ground_z
    ok = f[:, 2] > _MIN_FZ_N
    fz = np.where(ok, f[:, 2], np.nan)
    rx = (m[:, 1] + rz * f[:, 0]) / fz
    ry = (rz * f[:, 1] - m[:, 0]) / fz
    return np.column_stack([com_world[:, 0] - rx, com_world[:, 1] - ry])


def distance_to_sole_box(
    point_world: F64,
    sole_position_world: F64,
    sole_rotation_world: F64,
    bounds: tuple[float, float, float, float],
) -> F64:
    """Ground-plane distance (n,) from a world point (n, 2) to a sole's contact box (sole frame bounds
    x_min, x_max, y_min, y_max), zero inside it. The point is taken at the sole's height."""
    rel = np.column_stack([point_world - sole_position_world[:, :2], np.zeros(point_world.shape[0])])
    local = np.einsum("nji,nj->ni", sole_rotation_world, rel)  # R^T (p - o)
    x_min, x_max, y_min, y_max = bounds
    dx = np.maximum.reduce([x_min - local[:, 0], np.zeros(local.shape[0]), local[:, 0] - x_max])
    dy = np.maximum.reduce([y_min - local[:, 1], np.zeros(local.shape[0]), local[:, 1] - y_max])
    return np.asarray(np.hypot(dx, dy), np.float64)


def zmp_foot_shares(
    com_world: F64,
    sole_position_world: list[F64],
    sole_rotation_world: list[F64],
    bounds: list[tuple[float, float, float, float]],
    d: F64,
    min_share: float = DEFAULT_MIN_SHARE,
) -> F64:
    """Each foot's share (n, k) of the load, for k feet all in contact (module docstring); rows sum to 1.

    Shares go as the product of the other feet's distances to the ZMP (for two feet: Kajita's ratio), are
    even where the ZMP is undefined or on every sole at once, and are at least ``min_share``."""
    k = len(sole_position_world)
    n = d.shape[0]
    if k == 1:
        return np.ones((n, 1))
    ground_z = np.mean(np.stack([p[:, 2] for p in sole_position_world]), axis=0)
    zmp = zmp_world(com_world, d, ground_z)
    dist = np.stack(
        [
            distance_to_sole_box(zmp, p, r, b)
            for p, r, b in zip(sole_position_world, sole_rotation_world, bounds, strict=True)
        ],
        axis=1,
    )
    raw = np.stack([np.prod(np.delete(dist, i, axis=1), axis=1) for i in range(k)], axis=1)
    total = raw.sum(axis=1, keepdims=True)
    even = ~np.isfinite(total[:, 0]) | (total[:, 0] <= 0.0)
    share = np.where(even[:, None], 1.0 / k, raw / np.where(even[:, None], 1.0, total))
    floor = min(min_share, 1.0 / k)
    # Lift every share to the floor, taking the difference from the others in proportion to their excess.
    low = share < floor
    excess = np.where(low, 0.0, share - floor)
    need = np.sum(np.where(low, floor - share, 0.0), axis=1, keepdims=True)
    ex_sum = np.sum(excess, axis=1, keepdims=True)
    share = np.where(low, floor, share - need * excess / np.where(ex_sum > 0, ex_sum, 1.0))
    return np.asarray(share, np.float64)
