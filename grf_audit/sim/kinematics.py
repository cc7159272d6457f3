"""Leg kinematics for the walking controller: batched forward kinematics and Kajita's analytic IK.

Both work on stacks of configurations (leading axis n) so that a whole window of the reference motion is
solved in a few NumPy calls. The forward kinematics walks ``suralp.bodies()`` (URDF semantics: a child frame
is its parent frame translated by ``origin_parent`` and rotated about ``joint_axis``), which is also how
``mjcf`` and the estimator's URDF build the robot; the IK is checked against MuJoCo's own kinematics in the
tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from grf_audit.robot import suralp
from grf_audit.types import F64


def rot_x(a: F64) -> F64:
    """Rotations about x by angles ``a`` (n,) -> (n, 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(*np.shape(a), 3, 3)


def rot_y(a: F64) -> F64:
    """Rotations about y by angles ``a`` (n,) -> (n, 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(*np.shape(a), 3, 3)


def rot_z(a: F64) -> F64:
    """Rotations about z by angles ``a`` (n,) -> (n, 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(*np.shape(a), 3, 3)


def _rot_axis(axis: tuple[float, float, float], a: F64) -> F64:
    if axis == (1, 0, 0):
        return rot_x(a)
    if axis == (0, 1, 0):
        return rot_y(a)
    if axis == (0, 0, 1):
        return rot_z(a)
    # Rodrigues for a general unit axis.
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(a)[..., None, None], np.cos(a)[..., None, None]
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


@dataclass(frozen=True)
class LegGeometry:
    """The numbers Kajita's IK needs, read from ``suralp.bodies()``."""

    hip_offset_trunk: dict[str, F64]  # side -> (3,) hip joint centre in the trunk frame
    upper_leg_m: float
    lower_leg_m: float
    sole_ankle_m: float


def leg_geometry() -> LegGeometry:
    """Leg dimensions from the body list, checking that the chain has the structure the IK assumes."""
    by_name = {b.name: b for b in suralp.bodies()}
    hips = {}
    for side, p in (("left", "l"), ("right", "r")):
        chain = [
            by_name[f"{p}_{n}"]
            for n in ("hip_yaw_link", "hip_roll_link", "thigh", "shank", "ankle_link", "foot")
        ]
        axes = [b.joint_axis for b in chain]
        if axes != [(0, 0, 1), (1, 0, 0), (0, 1, 0), (0, 1, 0), (0, 1, 0), (1, 0, 0)]:
            raise ValueError(f"{side} leg joint axes {axes} are not yaw-roll-pitch-pitch-pitch-roll")
        if any(np.any(chain[i].origin_parent) for i in (1, 2, 5)):
            raise ValueError(f"{side} leg: hip or ankle axes do not intersect")
        hips[side] = np.asarray(chain[0].origin_parent, dtype=float)
    thigh, shank = by_name["l_shank"].origin_parent, by_name["l_ankle_link"].origin_parent
    return LegGeometry(hips, float(-thigh[2]), float(-shank[2]), suralp.SOLE_ANKLE_M)


def leg_ik(
    trunk_pos: F64, trunk_rot: F64, ankle_pos: F64, foot_rot: F64, hip_offset: F64, upper: float, lower: float
) -> F64:
    """Kajita's analytic 6-DOF leg IK, batched: joint angles (n, 6) that put the ankle at ``ankle_pos``.

    Shapes: trunk_pos (n,3), trunk_rot (n,3,3), ankle_pos (n,3), foot_rot (n,3,3) world frame;
    hip_offset (3,) or (n,3) in the trunk frame. Columns: hip yaw, hip roll, hip pitch, knee, ankle pitch,
    ankle roll (``suralp.LEG_JOINTS``). Out-of-reach targets give a straight knee pointing at the target.
    (Kajita et al., Introduction to Humanoid Robotics, sec. 2.5.)
    """
    hip = trunk_pos + (trunk_rot @ np.asarray(hip_offset)[..., None])[..., 0]
    # Hip seen from the ankle, in the foot frame.
    r = np.einsum("nji,nj->ni", foot_rot, hip - ankle_pos)
    c = np.linalg.norm(r, axis=1)
    c5 = np.clip((c * c - upper * upper - lower * lower) / (2.0 * upper * lower), -1.0, 1.0)
    knee = np.arccos(c5)
    q6a = np.arcsin(np.clip(upper / c * np.sin(np.pi - knee), -1.0, 1.0))
    roll = np.arctan2(r[:, 1], r[:, 2])
    roll = np.where(roll > np.pi / 2, roll - np.pi, np.where(roll < -np.pi / 2, roll + np.pi, roll))
    pitch = -np.arctan2(r[:, 0], np.sign(r[:, 2]) * np.hypot(r[:, 1], r[:, 2])) - q6a
    # What the hip's yaw-roll-pitch must produce: R = R1^T R7 Rx(-q7) Ry(-q6-q5) = Rz(q2) Rx(q3) Ry(q4).
    rr = np.einsum("nji,njk->nik", trunk_rot, foot_rot) @ rot_x(-roll) @ rot_y(-pitch - knee)
    yaw = np.arctan2(-rr[:, 0, 1], rr[:, 1, 1])
    hroll = np.arctan2(rr[:, 2, 1], -rr[:, 0, 1] * np.sin(yaw) + rr[:, 1, 1] * np.cos(yaw))
    hpitch = np.arctan2(-rr[:, 2, 0], rr[:, 2, 2])
    return np.stack([yaw, hroll, hpitch, knee, pitch, roll], axis=1)


class ForwardKinematics:
    """Batched forward kinematics of the whole robot from ``suralp.bodies()``."""

    def __init__(self) -> None:
        self.bodies = suralp.bodies()
        self.names = [b.name for b in self.bodies]
        joints = suralp.joint_names()
        self._col = [None if b.joint is None else joints.index(b.joint) for b in self.bodies]
        self._parent = [None if b.parent is None else self.names.index(b.parent) for b in self.bodies]
        self.mass = np.array([b.mass_kg for b in self.bodies])
        self.total_mass = float(self.mass.sum())
        self._com_link = np.array([b.com_link for b in self.bodies], dtype=float)
        self._origin = np.array([b.origin_parent for b in self.bodies], dtype=float)

    def link_poses(self, trunk_pos: F64, trunk_rot: F64, q: F64) -> tuple[F64, F64]:
        """World positions (n, nb, 3) and rotations (n, nb, 3, 3) of every link frame; q (n, 12)."""
        n = q.shape[0]
        pos = np.empty((n, len(self.bodies), 3))
        rot = np.empty((n, len(self.bodies), 3, 3))
        for i, b in enumerate(self.bodies):
            pi, col = self._parent[i], self._col[i]
            if pi is None:
                pos[:, i], rot[:, i] = trunk_pos, trunk_rot
                continue
            assert col is not None and b.joint_axis is not None
            pos[:, i] = pos[:, pi] + rot[:, pi] @ self._origin[i]
            rot[:, i] = rot[:, pi] @ _rot_axis(b.joint_axis, q[:, col])
        return pos, rot

    def com(self, trunk_pos: F64, trunk_rot: F64, q: F64) -> F64:
        """Whole-body centre of mass (n, 3) in the world."""
        pos, rot = self.link_poses(trunk_pos, trunk_rot, q)
        com_links = pos + np.einsum("nbij,bj->nbi", rot, self._com_link)
        return np.einsum("nbi,b->ni", com_links, self.mass) / self.total_mass

    def frame(self, trunk_pos: F64, trunk_rot: F64, q: F64, name: str) -> tuple[F64, F64]:
        """World position (n,3) and rotation (n,3,3) of a fixed frame (e.g. ``l_sole``) or a link."""
        pos, rot = self.link_poses(trunk_pos, trunk_rot, q)
        for i, b in enumerate(self.bodies):
            if name == b.name:
                return pos[:, i], rot[:, i]
            if name in b.frames:
                return pos[:, i] + rot[:, i] @ np.asarray(b.frames[name], dtype=float), rot[:, i]
        raise KeyError(
            f"no frame {name!r}; frames: {self.names + [f for b in self.bodies for f in b.frames]}"
        )
