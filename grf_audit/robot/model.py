"""The robot model: what an audit reads from the configuration and its URDF, built once and passed explicitly.

This is the one place the URDF is parsed (as XML for the joint order and the links' inertial elements, by
Pinocchio for the model): the frames the estimator and the comparisons name, the moving joints, the rigid
body below each F/T sensor (what its compensation needs), each sensor's placement in its sole, and the
compiled tree kinematics. Construction errors are ConfigErrors naming the configuration's source and the
frame (with the valid names, as pink's ``FrameNotFound``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from grf_audit.errors import ConfigError
from grf_audit.robot.config import RobotConfig
from grf_audit.robot.tree_kinematics import TreeKinematics
from grf_audit.types import F64


@dataclass(frozen=True)
class SensorBody:
    """The rigid body distal to an F/T sensor (the foot it weighs), in the sensor frame."""

    sensor: str
    links: tuple[str, ...]  # URDF links of the body
    mass_kg: float
    com_sensor: F64  # (3,) its centre of mass in the sensor frame, m
    inertia_com_sensor: F64  # (3, 3) rotational inertia about its CoM, sensor axes, kg m²


@dataclass(frozen=True)
class RobotModel:
    """A configuration's robot, built by ``from_config``; only read once built (shared by every window)."""

    config: RobotConfig
    model: pin.Model
    moving_joints: tuple[str, ...]  # URDF non-fixed joints, in file order (the aligned trial's columns)
    imu_fid: int
    sole_fid: dict[str, int]  # foot -> Pinocchio frame id
    ft_fid: dict[str, int]  # F/T sensor -> frame id
    bodies: dict[str, SensorBody]  # F/T sensor -> the body it carries
    sensor_in_sole: dict[str, pin.SE3]  # F/T sensor -> its frame's constant placement in its foot's sole
    total_mass_kg: float
    r_link_imu: F64  # the IMU sensor frame in its link
    p_link_imu: F64
    imu_on_base: bool  # the IMU rides on the floating base (else its link moves relative to it)
    tree: TreeKinematics  # the IMU, soles and F/T frames (names "imu", "sole/<foot>", "ft/<sensor>")
    imu_tree: TreeKinematics | None  # the IMU link relative to the base, when it moves relative to it

    @classmethod
    def from_config(cls, config: RobotConfig) -> RobotModel:
        src = config.source
        root = _parse(config.urdf_xml, src)
        try:
            model = pin.buildModelFromXML(config.urdf_xml, pin.JointModelFreeFlyer())
        except (RuntimeError, ValueError) as err:
            raise ConfigError(src, f"Pinocchio cannot load the URDF: {err}") from err
        if any(model.joints[j].nq != 1 for j in range(2, model.njoints)):
            raise ConfigError(
                src, "only 1-DOF (revolute or prismatic) joints are supported below the floating base"
            )
        moving = tuple(
            str(j.get("name"))
            for j in root.findall("joint")
            if j.get("type") not in ("fixed", "floating", "planar")
        )
        frame_id(model, config.base_link, "base_link", src)
        imu_fid = frame_id(model, config.imu.link, "imu.link", src)
        sole_fid = {
            f: frame_id(model, fc.sole_frame, f"foot {f!r} sole_frame", src) for f, fc in config.feet.items()
        }
        ft_fid = {
            s.name: frame_id(model, s.frame, f"ft_sensor {s.name!r} frame", src) for s in config.ft_sensors
        }
        bodies = {s.name: _body_below(model, root, src, s.frame, s.name) for s in config.ft_sensors}
        in_sole = {}
        for s in config.ft_sensors:
            sole = model.frames[sole_fid[s.foot]]
            ft = model.frames[ft_fid[s.name]]
            if sole.parentJoint != ft.parentJoint:
                raise ConfigError(
                    src,
                    f"F/T frame {s.frame!r} and sole frame {config.feet[s.foot].sole_frame!r} are not on "
                    "one rigid body",
                )
            in_sole[s.name] = sole.placement.inverse() * ft.placement
        # The IMU sensor frame in its link (URDF rpy = extrinsic x-y-z).
        r_link_imu = Rotation.from_euler("xyz", config.imu.rpy_link).as_matrix()
        p_link_imu = np.asarray(config.imu.xyz_link, dtype=np.float64)
        m_link_imu = pin.SE3(r_link_imu, p_link_imu)
        frames = {
            "imu": (imu_fid, m_link_imu),
            **{f"sole/{f}": (fid, pin.SE3.Identity()) for f, fid in sole_fid.items()},
            **{f"ft/{s}": (fid, pin.SE3.Identity()) for s, fid in ft_fid.items()},
        }
        imu_on_base = model.frames[imu_fid].parentJoint == 1
        try:  # a joint type or tree shape tree_kinematics does not handle
            tree = TreeKinematics(model, frames, [f"ft/{s}" for s in ft_fid])
            imu_tree = None
            if not imu_on_base:
                imu_tree = TreeKinematics(model, {"imu_link": (imu_fid, pin.SE3.Identity())}, ["imu_link"])
        except ValueError as err:
            raise ConfigError(src, str(err)) from err
        return cls(
            config,
            model,
            moving,
            imu_fid,
            sole_fid,
            ft_fid,
            bodies,
            in_sole,
            float(pin.computeTotalMass(model)),
            r_link_imu,
            p_link_imu,
            imu_on_base,
            tree,
            imu_tree,
        )


def _parse(urdf_xml: str, source: str) -> ET.Element:
    try:
        return ET.fromstring(urdf_xml)
    except ET.ParseError as err:
        raise ConfigError(source, f"URDF is not valid XML: {err}") from err


def frame_id(model: pin.Model, name: str, what: str, source: str) -> int:
    """Id of a URDF frame, or ConfigError naming the valid ones (cf. pink's FrameNotFound)."""
    if not model.existFrame(name):
        valid = sorted(
            {f.name for f in model.frames if f.type in (pin.FrameType.BODY, pin.FrameType.FIXED_JOINT)}
        )
        raise ConfigError(source, f"{what} names frame {name!r}, not in the URDF; frames are {valid}")
    # Prefer the BODY frame of a link over a same-named joint frame.
    for i, f in enumerate(model.frames):
        if f.name == name and f.type == pin.FrameType.BODY:
            return i
    return int(model.getFrameId(name))


def _body_below(model: pin.Model, root: ET.Element, src: str, frame: str, sensor: str) -> SensorBody:
    """Mass, CoM and inertia (in the sensor frame) of the rigid body distal to an F/T sensor frame.

    The distal root is the frame's link (or, for a fixed joint, its child link). A massless leaf marker link
    (e.g. ``l_ft_sensor`` bolted to ``l_foot``) has nothing below it: the cut is then above the link that
    carries it, so we climb fixed joints until the subtree has mass. The body is every link hanging from that
    root by fixed joints; a moving joint below the sensor (toes) is not supported.
    """
    links = {str(e.get("name")): e for e in root.findall("link")}
    parent_of: dict[str, tuple[str, str, str]] = {}  # child -> (parent link, joint name, type)
    children: dict[str, list[tuple[str, str]]] = {}  # parent -> [(child, type)]
    joint_child: dict[str, str] = {}
    for j in root.findall("joint"):
        p = j.find("parent")
        c = j.find("child")
        if p is None or c is None:
            continue
        pl, cl, jt = str(p.get("link")), str(c.get("link")), str(j.get("type"))
        parent_of[cl] = (pl, str(j.get("name")), jt)
        children.setdefault(pl, []).append((cl, jt))
        joint_child[str(j.get("name"))] = cl
    if frame in links:
        link = frame
    elif frame in joint_child:
        link = joint_child[frame]
    else:
        raise ConfigError(src, f"ft_sensor {sensor!r} frame {frame!r} is neither a URDF link nor a joint")

    def subtree(top: str) -> list[str]:
        out, stack = [], [top]
        while stack:
            cur = stack.pop()
            out.append(cur)
            for ch, jt in children.get(cur, []):
                if jt != "fixed":
                    raise ConfigError(
                        src,
                        f"ft_sensor {sensor!r}: the body below {frame!r} has a moving joint to {ch!r}; "
                        "only a rigid foot below the sensor is supported",
                    )
                stack.append(ch)
        return out

    def mass_of(names: list[str]) -> float:
        return sum(_mass(links[nm].find("inertial")) for nm in names)

    body = subtree(link)
    while mass_of(body) <= 0.0 and link in parent_of and parent_of[link][2] == "fixed":
        link = parent_of[link][0]
        body = subtree(link)
    if mass_of(body) <= 0.0:
        raise ConfigError(src, f"ft_sensor {sensor!r}: no massive body below frame {frame!r}")

    # Sum the links' inertias in their common Pinocchio joint frame, then express them in the sensor frame.
    total = pin.Inertia.Zero()
    for nm in body:
        inert = links[nm].find("inertial")
        if inert is None:
            continue
        m_joint_link = model.frames[frame_id(model, nm, "link", src)].placement
        total += (m_joint_link * _inertial_origin(inert)).act(_inertia_at_origin(inert))
    m_joint_sensor = model.frames[frame_id(model, frame, f"ft_sensor {sensor!r} frame", src)].placement
    local = m_joint_sensor.actInv(total)
    return SensorBody(sensor, tuple(body), float(local.mass), np.array(local.lever), np.array(local.inertia))


def _mass(inertial: ET.Element | None) -> float:
    m = None if inertial is None else inertial.find("mass")
    return float(m.get("value", 0.0)) if m is not None else 0.0


def _inertial_origin(inertial: ET.Element) -> pin.SE3:
    o = inertial.find("origin")
    xyz = [0.0, 0.0, 0.0] if o is None else [float(v) for v in o.get("xyz", "0 0 0").split()]
    rpy = [0.0, 0.0, 0.0] if o is None else [float(v) for v in o.get("rpy", "0 0 0").split()]
    return pin.SE3(Rotation.from_euler("xyz", rpy).as_matrix(), np.array(xyz))


def _inertia_at_origin(inertial: ET.Element) -> pin.Inertia:
    i = inertial.find("inertia")
    g = (lambda k: float(i.get(k, 0.0))) if i is not None else (lambda k: 0.0)
    tensor = np.array(
        [[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")], [g("ixz"), g("iyz"), g("izz")]]
    )
    return pin.Inertia(_mass(inertial), np.zeros(3), tensor)
