"""The SURALP-like biped of the paper's Table II: the one source of truth for the simulated robot.

Two 6-DOF legs (hip yaw, roll, pitch; knee; ankle pitch, roll) under a trunk; 114 kg in all with heavy legs
(about 30 % of the mass); upper leg 0.28 m, lower leg 0.27 m, sole-ankle 0.124 m, foot 0.24 x 0.15 m; four
contact points per foot at Table I's corners (NOTES.md erratum 5: x in {-0.11, 0.122}, y in {+-0.0675}).

``urdf()`` gives the URDF the estimator loads through Pinocchio; the simulator builds its MuJoCo model from the
same ``Body`` list (``grf_audit.sim.mjcf``), so the two can never disagree. Link frames sit on the joint axes;
with all joints at zero the legs hang straight down.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

NAME = "suralp_like"
TOTAL_MASS_KG = 114.0
UPPER_LEG_M = 0.28
LOWER_LEG_M = 0.27
SOLE_ANKLE_M = 0.124
FOOT_LENGTH_M = 0.24
FOOT_WIDTH_M = 0.15
HIP_HALF_WIDTH_M = 0.09  # lateral offset of each hip from the trunk origin
HIP_DROP_M = 0.10  # hips below the trunk origin
FT_ABOVE_SOLE_M = 0.074  # the ankle F/T sensor sits between ankle and foot, 50 mm below the ankle axis
IMU_XYZ_TRUNK = (0.05, 0.0, 0.12)
# Table I corners in the sole frame (x forward, y left, z up), in Table I's order.
CONTACT_POINTS_SOLE = np.array(
    [[-0.11, 0.0675, 0.0], [0.122, 0.0675, 0.0], [-0.11, -0.0675, 0.0], [0.122, -0.0675, 0.0]]
)
CONTACT_POINT_NAMES = ("p1", "p2", "p3", "p4")
FRICTION_COEFFICIENT = 0.8
LEG_JOINTS = ("hip_yaw", "hip_roll", "hip_pitch", "knee", "ankle_pitch", "ankle_roll")


@dataclass(frozen=True)
class Body:
    """A rigid link and the joint that carries it (``joint_axis`` None for the floating base)."""

    name: str
    parent: str | None
    joint: str | None
    joint_axis: tuple[float, float, float] | None
    origin_parent: tuple[float, float, float]  # joint origin in the parent link frame, m
    mass_kg: float
    com_link: tuple[float, float, float]  # centre of mass in the link frame, m
    box_link: tuple[float, float, float]  # the box whose inertia the link gets (and the visual), m
    joint_range: tuple[float, float] = (-np.pi, np.pi)
    frames: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # fixed frames on the link

    def inertia_diag(self) -> tuple[float, float, float]:
        """Principal moments of a uniform box of this mass (kg m²)."""
        a, b, c = self.box_link
        m = self.mass_kg
        return (m * (b * b + c * c) / 12.0, m * (a * a + c * c) / 12.0, m * (a * a + b * b) / 12.0)


def _leg(side: str) -> list[Body]:
    s = 1.0 if side == "left" else -1.0
    p = side[0]  # "l" | "r"
    return [
        Body(
            f"{p}_hip_yaw_link",
            "trunk",
            f"{p}_hip_yaw",
            (0, 0, 1),
            (0.0, s * HIP_HALF_WIDTH_M, -HIP_DROP_M),
            1.2,
            (0.0, 0.0, 0.03),
            (0.08, 0.08, 0.06),
            (-0.8, 0.8),
        ),
        Body(
            f"{p}_hip_roll_link",
            f"{p}_hip_yaw_link",
            f"{p}_hip_roll",
            (1, 0, 0),
            (0.0, 0.0, 0.0),
            2.0,
            (0.0, 0.0, 0.0),
            (0.1, 0.08, 0.08),
            (-0.6, 0.6),
        ),
        Body(
            f"{p}_thigh",
            f"{p}_hip_roll_link",
            f"{p}_hip_pitch",
            (0, 1, 0),
            (0.0, 0.0, 0.0),
            6.0,
            (0.0, 0.0, -0.11),
            (0.1, 0.1, UPPER_LEG_M),
            (-1.8, 1.0),
        ),
        Body(
            f"{p}_shank",
            f"{p}_thigh",
            f"{p}_knee",
            (0, 1, 0),
            (0.0, 0.0, -UPPER_LEG_M),
            4.5,
            (0.0, 0.0, -0.10),
            (0.09, 0.09, LOWER_LEG_M),
            (0.0, 2.4),
        ),
        Body(
            f"{p}_ankle_link",
            f"{p}_shank",
            f"{p}_ankle_pitch",
            (0, 1, 0),
            (0.0, 0.0, -LOWER_LEG_M),
            0.8,
            (0.0, 0.0, 0.0),
            (0.06, 0.06, 0.06),
            (-1.2, 1.2),
        ),
        Body(
            f"{p}_foot",
            f"{p}_ankle_link",
            f"{p}_ankle_roll",
            (1, 0, 0),
            (0.0, 0.0, 0.0),
            2.2,
            (0.006, 0.0, -0.09),
            (FOOT_LENGTH_M, FOOT_WIDTH_M, 0.04),
            (-0.8, 0.8),
            frames={
                f"{p}_sole": (0.0, 0.0, -SOLE_ANKLE_M),
                f"{p}_ft_sensor": (0.0, 0.0, -(SOLE_ANKLE_M - FT_ABOVE_SOLE_M)),
            },
        ),
    ]


def bodies() -> list[Body]:
    legs = _leg("left") + _leg("right")
    trunk_mass = TOTAL_MASS_KG - sum(b.mass_kg for b in legs)
    trunk = Body(
        "trunk",
        None,
        None,
        None,
        (0.0, 0.0, 0.0),
        trunk_mass,
        (0.0, 0.0, 0.16),
        (0.25, 0.34, 0.5),
        frames={"imu": IMU_XYZ_TRUNK},
    )
    return [trunk, *legs]


def joint_names() -> list[str]:
    return [f"{p}_{j}" for p in ("l", "r") for j in LEG_JOINTS]


def urdf() -> str:
    """URDF text of the robot (link frames on the joint axes, fixed frames for soles, F/T sensors, IMU)."""
    out = [f'<?xml version="1.0"?>\n<robot name="{NAME}">']

    def link(
        name: str,
        mass: float,
        com: tuple[float, ...],
        inertia: tuple[float, ...],
        box: tuple[float, ...] | None,
    ) -> None:
        out.append(f'  <link name="{name}">')
        out.append(
            f'    <inertial><origin xyz="{_v(com)}" rpy="0 0 0"/><mass value="{mass:.6g}"/>'
            f'<inertia ixx="{inertia[0]:.6g}" ixy="0" ixz="0" iyy="{inertia[1]:.6g}" iyz="0" '
            f'izz="{inertia[2]:.6g}"/></inertial>'
        )
        if box is not None:
            out.append(
                f'    <visual><origin xyz="{_v(com)}" rpy="0 0 0"/><geometry><box size="{_v(box)}"/>'
                f"</geometry></visual>"
            )
        out.append("  </link>")

    for b in bodies():
        link(b.name, b.mass_kg, b.com_link, b.inertia_diag(), b.box_link)
        if b.parent is not None:
            lo, hi = b.joint_range
            out.append(
                f'  <joint name="{b.joint}" type="revolute"><parent link="{b.parent}"/>'
                f'<child link="{b.name}"/><origin xyz="{_v(b.origin_parent)}" rpy="0 0 0"/>'
                f'<axis xyz="{_v(b.joint_axis or (0, 0, 1))}"/>'
                f'<limit lower="{lo}" upper="{hi}" effort="400" velocity="20"/></joint>'
            )
        for fname, xyz in b.frames.items():
            # Massless fixed frames: Pinocchio keeps them as frames, they do not change the dynamics.
            out.append(f'  <link name="{fname}"/>')
            out.append(
                f'  <joint name="{fname}_fixed" type="fixed"><parent link="{b.name}"/>'
                f'<child link="{fname}"/><origin xyz="{_v(xyz)}" rpy="0 0 0"/></joint>'
            )
    out.append("</robot>\n")
    return "\n".join(out)


def config_document() -> dict[str, Any]:
    """The robot configuration (schema: robot_config) of the simulated robot and its simulated sensors."""
    feet = {
        side: {
            "sole_frame": f"{side[0]}_sole",
            "contact_points": [
                {"name": n, "xyz": [float(v) for v in p]}
                for n, p in zip(CONTACT_POINT_NAMES, CONTACT_POINTS_SOLE, strict=True)
            ],
        }
        for side in ("left", "right")
    }
    return {
        "name": NAME,
        "base_link": "trunk",
        "imu": {
            "topic": "/imu",
            "link": "trunk",
            "xyz": list(IMU_XYZ_TRUNK),
            "rpy": [0.0, 0.0, 0.0],
            "use_orientation": True,
        },
        "joint_states": {"topic": "/joint_states"},
        "feet": feet,
        "ft_sensors": [
            {
                "name": f"ft_{side}",
                "topic": f"/ft/{side}",
                "foot": side,
                "frame": f"{side[0]}_ft_sensor",
                "sign": 1,
            }
            for side in ("left", "right")
        ],
        "pressure_sensors": [
            {"name": f"pressure_{side}", "topic": f"/foot_pressure/{side}", "foot": side}
            for side in ("left", "right")
        ],
        "friction_coefficient": FRICTION_COEFFICIENT,
    }


def _v(x: Any) -> str:
    return " ".join(f"{float(c):.6g}" for c in x)
