"""The MuJoCo model of the SURALP-like biped, built from the same ``Body`` list as the estimator's URDF.

``grf_audit.robot.suralp.bodies()`` is the one source of truth: masses, centres of mass, inertias, joint
axes, origins and ranges go into the MJCF unchanged, so the simulated robot and the estimator's model can only
differ where a caller asks for it explicitly (``ModelErrors``).

Contact is modelled so that the engine's contact forces *are* the ground truth the audit needs: each foot
carries four small spheres whose lowest points lie exactly on the sole plane at the four Table I corners
(NOTES.md erratum 5), and only those spheres can touch the floor. One sphere-plane contact per corner means
the engine's per-contact normal force is the per-point normal force of the paper's contact model (eqs. 2-4).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from grf_audit.errors import MissingExtraError
from grf_audit.robot import suralp

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

TIMESTEP_S = 0.001
GRAVITY_M_S2 = 9.81
CONTACT_SPHERE_RADIUS_M = 0.005  # small, so a tilted foot's contact point stays within ~1 mm of its corner
ACTUATOR_KP = (
    20000.0  # N·m/rad: stiff position servos (a softer kp = 8000 without feedback fell in the study)
)
ACTUATOR_KV = 300.0  # N·m·s/rad
JOINT_ARMATURE = 0.1  # kg·m², reflected rotor inertia; also keeps the stiff servos stable at 1 ms
JOINT_DAMPING = 1.0  # N·m·s/rad, passive joint friction
# Stiff, critically damped contacts (time constant 5 ms >= 2 timesteps); solimp reaches full impedance
# within 1 mm of penetration.
CONTACT_SOLREF = (0.005, 1.0)
CONTACT_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
SIDE_PREFIX = {"left": "l", "right": "r"}


def import_mujoco() -> Any:
    """Import MuJoCo, or raise ``MissingExtraError`` naming the ``sim`` extra."""
    try:
        import mujoco
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise MissingExtraError("mujoco", "sim") from err
    return mujoco


@dataclass(frozen=True)
class ModelErrors:
    """Deliberate differences between the simulated robot and ``suralp.bodies()`` (off by default).

    With any of these set, the estimator's URDF no longer describes the simulated robot exactly: use them
    only to study the audit's sensitivity to model error.
    """

    mass_scale: dict[str, float] = field(default_factory=dict)  # body name -> factor on its mass and inertia
    com_offset_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # body -> CoM shift

    @staticmethod
    def random(rng: np.random.Generator, mass_rel_sd: float = 0.01, com_sd_m: float = 0.0) -> ModelErrors:
        """Independent Gaussian relative mass errors (and optionally CoM shifts) on every body."""
        names = [b.name for b in suralp.bodies()]
        scale = {n: float(1.0 + mass_rel_sd * rng.standard_normal()) for n in names}
        offs = (
            {n: tuple(float(v) for v in com_sd_m * rng.standard_normal(3)) for n in names} if com_sd_m else {}
        )
        return ModelErrors(mass_scale=scale, com_offset_m=offs)  # type: ignore[arg-type]

    def is_exact(self) -> bool:
        """True when the model equals ``suralp.bodies()``."""
        return all(v == 1.0 for v in self.mass_scale.values()) and all(
            not any(o) for o in self.com_offset_m.values()
        )


def contact_geom_name(side: str, point: str) -> str:
    """Name of the collision sphere under contact point ``point`` (p1..p4) of foot ``side``."""
    return f"{SIDE_PREFIX[side]}_contact_{point}"


def mjcf_xml(errors: ModelErrors | None = None) -> str:
    """MJCF text of the biped: free trunk, 12 position-servoed leg joints, sensors, contact spheres."""
    errors = errors or ModelErrors()
    bodies = suralp.bodies()
    children: dict[str | None, list[suralp.Body]] = {}
    for b in bodies:
        children.setdefault(b.parent, []).append(b)

    def vec(x: Any) -> str:
        return " ".join(f"{float(c):.9g}" for c in x)

    out: list[str] = []

    def emit_body(b: suralp.Body, depth: int) -> None:
        pad = "  " * depth
        scale = errors.mass_scale.get(b.name, 1.0)
        com = np.add(b.com_link, errors.com_offset_m.get(b.name, (0.0, 0.0, 0.0)))
        inertia = np.multiply(b.inertia_diag(), scale)
        pos = (0.0, 0.0, 0.0) if b.parent is None else b.origin_parent
        out.append(f'{pad}<body name="{b.name}" pos="{vec(pos)}">')
        out.append(
            f'{pad}  <inertial pos="{vec(com)}" mass="{b.mass_kg * scale:.9g}" diaginertia="{vec(inertia)}"/>'
        )
        if b.joint is None:
            out.append(f'{pad}  <freejoint name="root"/>')
        else:
            lo, hi = b.joint_range
            out.append(
                f'{pad}  <joint name="{b.joint}" type="hinge" axis="{vec(b.joint_axis)}" '
                f'range="{lo:.9g} {hi:.9g}" '
                f'limited="true" armature="{JOINT_ARMATURE}" damping="{JOINT_DAMPING}"/>'
            )
        # The visual box has no mass (inertiafromgeom="false") and no collisions.
        out.append(
            f'{pad}  <geom name="{b.name}_visual" type="box" pos="{vec(b.com_link)}" '
            f'size="{vec(np.asarray(b.box_link) / 2.0)}" contype="0" conaffinity="0" group="1" '
            'rgba="0.6 0.6 0.7 1"/>'
        )
        for fname, xyz in b.frames.items():
            out.append(f'{pad}  <site name="{fname}" pos="{vec(xyz)}" size="0.01"/>')
        if b.name.endswith("_foot"):
            side = "left" if b.name.startswith("l_") else "right"
            for pname, p in zip(suralp.CONTACT_POINT_NAMES, suralp.CONTACT_POINTS_SOLE, strict=True):
                # Sphere centre one radius above the corner, so its lowest point is the corner itself.
                centre = (p[0], p[1], -suralp.SOLE_ANKLE_M + CONTACT_SPHERE_RADIUS_M)
                out.append(
                    f'{pad}  <geom name="{contact_geom_name(side, pname)}" type="sphere" '
                    f'size="{CONTACT_SPHERE_RADIUS_M}" pos="{vec(centre)}" contype="1" conaffinity="0" '
                    f'condim="3" friction="{suralp.FRICTION_COEFFICIENT} 0 0" solref="{vec(CONTACT_SOLREF)}" '
                    f'solimp="{vec(CONTACT_SOLIMP)}" rgba="0.9 0.2 0.2 1"/>'
                )
        for c in children.get(b.name, []):
            emit_body(c, depth + 1)
        out.append(f"{pad}</body>")

    out.append(f'<mujoco model="{suralp.NAME}">')
    # Radians everywhere: MJCF defaults to degrees, which once turned a knee range of 2.4 rad into 2.4 deg.
    out.append('  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>')
    out.append(
        f'  <option timestep="{TIMESTEP_S}" gravity="0 0 {-GRAVITY_M_S2}" integrator="implicitfast" '
        'cone="elliptic" solver="Newton" iterations="100" tolerance="1e-10"/>'
    )
    out.append("  <worldbody>")
    out.append(
        f'    <geom name="floor" type="plane" size="0 0 1" contype="0" conaffinity="1" condim="3" '
        f'friction="{suralp.FRICTION_COEFFICIENT} 0 0" solref="{vec(CONTACT_SOLREF)}" '
        f'solimp="{vec(CONTACT_SOLIMP)}" rgba="0.8 0.8 0.8 1"/>'
    )
    for root in children[None]:
        emit_body(root, 2)
    out.append("  </worldbody>")
    out.append("  <actuator>")
    for j in suralp.joint_names():
        out.append(f'    <position name="{j}" joint="{j}" kp="{ACTUATOR_KP}" kv="{ACTUATOR_KV}"/>')
    out.append("  </actuator>")
    out.append("  <sensor>")
    out.append('    <gyro name="imu_gyro" site="imu"/>')
    out.append('    <accelerometer name="imu_accel" site="imu"/>')
    out.append('    <framequat name="imu_quat" objtype="site" objname="imu"/>')
    for side, p in SIDE_PREFIX.items():
        del side
        out.append(f'    <force name="{p}_ft_force" site="{p}_ft_sensor"/>')
        out.append(f'    <torque name="{p}_ft_torque" site="{p}_ft_sensor"/>')
    out.append("  </sensor>")
    out.append("</mujoco>\n")
    return "\n".join(out)


def build_model(errors: ModelErrors | None = None) -> mujoco.MjModel:
    """Compile the biped's MuJoCo model (``errors``: deliberate model errors, none by default)."""
    mj = import_mujoco()
    return mj.MjModel.from_xml_string(mjcf_xml(errors))


@dataclass(frozen=True)
class ModelIndex:
    """Ids and addresses into a compiled model that the simulator reads every step."""

    trunk_body: int
    foot_body: dict[str, int]  # side -> body id
    sole_site: dict[str, int]
    ft_site: dict[str, int]
    imu_site: int
    qpos_joints: np.ndarray  # (12,) qpos addresses in suralp.joint_names() order
    qvel_joints: np.ndarray  # (12,) dof addresses
    actuator_of_joint: np.ndarray  # (12,) actuator ids in joint_names() order
    contact_slot_of_geom: dict[int, tuple[int, int]]  # geom id -> (side index, point index)
    gyro_adr: int
    accel_adr: int
    quat_adr: int
    ft_force_adr: dict[str, int]
    ft_torque_adr: dict[str, int]


def model_index(model: mujoco.MjModel) -> ModelIndex:
    """Look up the ids the simulator needs by name (fails loudly if the model lacks any)."""
    mj = import_mujoco()

    def oid(kind: Any, name: str) -> int:
        i = int(mj.mj_name2id(model, kind, name))
        if i < 0:
            raise KeyError(f"model has no {kind.name} named {name!r}")
        return i

    ob = mj.mjtObj
    names = suralp.joint_names()
    jids = [oid(ob.mjOBJ_JOINT, n) for n in names]
    slots: dict[int, tuple[int, int]] = {}
    for si, side in enumerate(("left", "right")):
        for pi, pname in enumerate(suralp.CONTACT_POINT_NAMES):
            slots[oid(ob.mjOBJ_GEOM, contact_geom_name(side, pname))] = (si, pi)

    def sadr(name: str) -> int:
        return int(model.sensor_adr[oid(ob.mjOBJ_SENSOR, name)])

    return ModelIndex(
        trunk_body=oid(ob.mjOBJ_BODY, "trunk"),
        foot_body={s: oid(ob.mjOBJ_BODY, f"{p}_foot") for s, p in SIDE_PREFIX.items()},
        sole_site={s: oid(ob.mjOBJ_SITE, f"{p}_sole") for s, p in SIDE_PREFIX.items()},
        ft_site={s: oid(ob.mjOBJ_SITE, f"{p}_ft_sensor") for s, p in SIDE_PREFIX.items()},
        imu_site=oid(ob.mjOBJ_SITE, "imu"),
        qpos_joints=np.array([model.jnt_qposadr[j] for j in jids], dtype=np.int64),
        qvel_joints=np.array([model.jnt_dofadr[j] for j in jids], dtype=np.int64),
        actuator_of_joint=np.array([oid(ob.mjOBJ_ACTUATOR, n) for n in names], dtype=np.int64),
        contact_slot_of_geom=slots,
        gyro_adr=sadr("imu_gyro"),
        accel_adr=sadr("imu_accel"),
        quat_adr=sadr("imu_quat"),
        ft_force_adr={s: sadr(f"{p}_ft_force") for s, p in SIDE_PREFIX.items()},
        ft_torque_adr={s: sadr(f"{p}_ft_torque") for s, p in SIDE_PREFIX.items()},
    )
