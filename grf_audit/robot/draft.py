"""A draft robot configuration for a log never seen before (``grf-audit init LOG --urdf URDF``).

Everything is guessed from the log's messages and the URDF, then validated by the loader the audit uses:
- the IMU: the topic of type ``sensor_msgs/msg/Imu``; its mount from the URDF ``<sensor>`` element named by the
  messages' ``frame_id``, else the URDF link of that name (expressed in the rigid body it is fixed to); no
  orientation estimate when ``orientation_covariance[0] = -1`` (REP 145) or the quaternion is zero;
- the feet: per side (names beginning ``l_``/``left`` or ``r_``/``right``) the shortest link named ``*sole*``
  (else ``*foot*``); the contact points: the corners of the foot's collision box at the sole (else of a readable
  binary STL mesh's bounding box, else of its visual box, else the bounding box of the frames fixed to the foot
  on the sole plane, such as skin taxels), projected on the sole plane;
- the joints: ``sensor_msgs/msg/JointState`` names matched to the URDF's moving joints (exactly, else ignoring
  case and a ``_joint`` suffix); the moving joints the log lacks are held fixed (``fixed_joints``);
- F/T sensors: ``geometry_msgs/msg/WrenchStamped`` topics, foot and frame by their ``frame_id``: a wrench in
  the sole frame is the contact wrench itself (``sole_wrench``), any other an ankle load cell; the sign from
  the median vertical force in the sole frame (+ when the reading is the load of a standing robot);
- pressure arrays: ``grf_audit_msgs/msg/FootPressure`` topics, foot by ``frame_id``, point names from the message;
- motion capture: a ``geometry_msgs/msg/PoseStamped`` topic (one whose last name is a URDF link first, the base
  link's before any other), on the link its name ends with, else on the base link.
Poses are taken at q = 0 (the URDF's zero pose), which fixes only rigid transforms and the signs.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from grf_audit.errors import InputError
from grf_audit.robot.config import FT_CHANNELS, RobotConfig, parse_config

IMU_TYPE = "sensor_msgs/msg/Imu"
JOINT_TYPE = "sensor_msgs/msg/JointState"
WRENCH_TYPE = "geometry_msgs/msg/WrenchStamped"
PRESSURE_TYPE = "grf_audit_msgs/msg/FootPressure"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
MOVING = ("revolute", "continuous", "prismatic")
SIDES = {
    "left": re.compile(r"^(l|left)([_\W]|$)|^left", re.I),
    "right": re.compile(r"^(r|right)([_\W]|$)|^right", re.I),
}
SOLE_PLANE_M = 0.01  # frames within this of the sole plane outline the sole when the foot has no geometry
WRENCH_SAMPLES = 2000  # messages per wrench and pressure topic read for signs and the cells' places


@dataclass
class Draft:
    """The drafted document, its validated configuration, and the notes for the user."""

    document: dict[str, Any] = field(default_factory=dict)
    config: RobotConfig | None = None
    guessed: list[str] = field(default_factory=list)
    check: list[str] = field(default_factory=list)

    def notes_text(self) -> str:
        lines = ["guessed:"] + [f"  {g}" for g in self.guessed]
        if self.check:
            lines += ["check before trusting an audit:"] + [f"  {c}" for c in self.check]
        return "\n".join(lines)


def draft_config(log_path: str | Path, urdf_path: str | Path, out_path: str | Path) -> Draft:
    """Guess the configuration of ``log_path`` on the robot of ``urdf_path``, validate it, write ``out_path``."""
    log_path, urdf_path, out_path = Path(log_path), Path(urdf_path), Path(out_path)
    tree = _Tree(urdf_path)
    messages = _first_messages(log_path)
    notes = Draft()

    def one_topic(type_name: str, what: str) -> tuple[str, list[Any]]:
        topics = [t for t, (ty, _) in messages.items() if ty == type_name]
        if not topics:
            raise InputError(log_path, f"no {type_name} topic: cannot draft {what}")
        if len(topics) > 1:
            notes.check.append(f"{what}: {topics[0]} of {topics} taken")
        return topics[0], messages[topics[0]][1]

    imu_topic, imu_msgs = one_topic(IMU_TYPE, "the IMU")
    joint_topic, joint_msgs = one_topic(JOINT_TYPE, "the joint states")
    feet, bodies = _feet(tree, log_path, notes)
    doc: dict[str, Any] = {
        "name": tree.name,
        "urdf": _relative(urdf_path, out_path.parent),
        "base_link": tree.root,
        "imu": _imu(tree, imu_topic, imu_msgs[0], notes),
        "joint_states": {"topic": joint_topic},
    }
    joint_map, fixed = _joints(tree, log_path, list(joint_msgs[0].name), notes)
    if joint_map:
        doc["joint_states"]["joint_map"] = joint_map
    if fixed:
        doc["fixed_joints"] = fixed
    doc["feet"] = feet
    doc["ft_sensors"] = _wrenches(tree, messages, feet, bodies, notes)
    doc["pressure_sensors"] = _pressures(tree, messages, feet, bodies, doc["ft_sensors"], notes)
    if not doc["ft_sensors"] and not doc["pressure_sensors"]:
        raise InputError(log_path, f"no {WRENCH_TYPE} or {PRESSURE_TYPE} topic whose frame_id is on a foot")
    mocap = _mocap(tree, messages, notes)
    if mocap is not None:
        doc["mocap"] = mocap
    doc["friction_coefficient"] = 0.8
    notes.check.append("friction_coefficient 0.8 (a typical rubber sole on a hard floor)")
    config = parse_config(doc, None, str(out_path), out_path.parent)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    notes.document, notes.config = doc, config
    return notes


# --- the URDF ------------------------------------------------------------------------------------------------


class _Tree:
    """The URDF's kinematic tree at q = 0: each link's parent, joint type and origin transform."""

    def __init__(self, path: Path) -> None:
        try:
            self.xml = ET.fromstring(path.read_text(encoding="utf-8"))
        except (OSError, ET.ParseError, UnicodeDecodeError) as err:
            raise InputError(path, f"cannot read the URDF: {err}") from None
        self.path = path
        self.name = str(self.xml.get("name", path.stem))
        self.links = {str(e.get("name")): e for e in self.xml.findall("link")}
        self.parent: dict[
            str, tuple[str, str, np.ndarray]
        ] = {}  # child -> (parent, joint type, T_parent_child)
        self.joints: dict[str, str] = {}  # joint name -> type
        for j in self.xml.findall("joint"):
            parent, child = j.find("parent"), j.find("child")
            if parent is None or child is None:
                continue
            self.joints[str(j.get("name"))] = str(j.get("type"))
            self.parent[str(child.get("link"))] = (str(parent.get("link")), str(j.get("type")), _origin(j))
        roots = [n for n in self.links if n not in self.parent]
        if not roots:
            raise InputError(path, "the URDF has no root link")
        self.root = roots[0]
        # A massless root fixed to one link (``base_link`` over ``root_link``) is a name, not the floating base.
        while self.links[self.root].find("inertial") is None:
            children = [c for c, (p, _, _) in self.parent.items() if p == self.root]
            if len(children) != 1 or self.parent[children[0]][1] != "fixed":
                break
            self.root = children[0]

    def body(self, link: str) -> str:
        """The link a rigid group hangs from: up the fixed joints to a moving joint's child (or the root)."""
        while link in self.parent and self.parent[link][1] == "fixed":
            link = self.parent[link][0]
        return link

    def chain(self, link: str) -> list[str]:
        out = [link]
        while link in self.parent:
            link = self.parent[link][0]
            out.append(link)
        return out

    def pose(self, link: str) -> np.ndarray:
        """T_root_link at q = 0."""
        t = np.eye(4)
        for a in self.chain(link)[:-1]:
            t = self.parent[a][2] @ t
        return t

    def relative(self, frame: str, link: str) -> np.ndarray:
        """T_frame_link at q = 0."""
        return np.linalg.inv(self.pose(frame)) @ self.pose(link)

    def rigid_group(self, body: str) -> list[str]:
        return [n for n in self.links if self.body(n) == body]


def _origin(e: ET.Element) -> np.ndarray:
    o = e.find("origin")
    xyz = [float(v) for v in ((o.get("xyz") if o is not None else None) or "0 0 0").split()]
    rpy = [float(v) for v in ((o.get("rpy") if o is not None else None) or "0 0 0").split()]
    t = np.eye(4)
    t[:3, :3] = _rpy_matrix(*rpy)
    t[:3, 3] = xyz
    return t


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF's fixed-axis roll, pitch, yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _matrix_rpy(m: np.ndarray) -> list[float]:
    p = float(np.arcsin(-np.clip(m[2, 0], -1.0, 1.0)))
    if abs(m[2, 0]) < 1 - 1e-9:
        return [float(np.arctan2(m[2, 1], m[2, 2])), p, float(np.arctan2(m[1, 0], m[0, 0]))]
    return [float(np.arctan2(-m[1, 2], m[1, 1])), p, 0.0]  # gimbal lock: yaw folded into roll


def _relative(path: Path, base: Path) -> str:
    try:
        return os.path.relpath(path.resolve(), base.resolve())
    except ValueError:  # another drive
        return str(path.resolve())


# --- the log -------------------------------------------------------------------------------------------------


def _first_messages(log_path: Path) -> dict[str, tuple[str, list[Any]]]:
    """Per topic of the types a draft reads: its type and its first messages (up to WRENCH_SAMPLES)."""
    from rosbags.highlevel import AnyReader

    from grf_audit.io.typestore import default_typestore

    wanted = (IMU_TYPE, JOINT_TYPE, WRENCH_TYPE, PRESSURE_TYPE, POSE_TYPE)
    out: dict[str, tuple[str, list[Any]]] = {}
    try:
        with AnyReader([log_path], default_typestore=default_typestore()) as reader:
            conns = [c for c in reader.connections if c.msgtype in wanted]
            for c in conns:
                out.setdefault(c.topic, (c.msgtype, []))
            for c, _, raw in reader.messages(conns):
                msgs = out[c.topic][1]
                if len(msgs) < (WRENCH_SAMPLES if c.msgtype in (WRENCH_TYPE, PRESSURE_TYPE) else 1):
                    msgs.append(reader.deserialize(raw, c.msgtype))
    except Exception as err:  # rosbags' errors have no common base: any of them means an unreadable log
        raise InputError(log_path, f"cannot read the log: {type(err).__name__}: {err}") from None
    return out


# --- the parts -----------------------------------------------------------------------------------------------


def _feet(tree: _Tree, log_path: Path, notes: Draft) -> tuple[dict[str, Any], dict[str, str]]:
    feet: dict[str, Any] = {}
    bodies: dict[str, str] = {}
    for side, pattern in SIDES.items():
        named = [n for n in tree.links if pattern.search(n)]
        soles = sorted((n for n in named if "sole" in n.lower()), key=len) or sorted(
            (n for n in named if "foot" in n.lower()), key=len
        )
        if not soles:
            raise InputError(tree.path, f"no {side} sole or foot link (names like l_sole, left_foot)")
        sole = soles[0]
        if "sole" not in sole.lower():
            notes.check.append(
                f"{side} foot: no sole frame in the URDF, {sole} taken: its origin must be on the sole, z up"
            )
        bodies[side] = tree.body(sole)
        points, how = _sole_outline(tree, sole, bodies[side])
        notes.guessed.append(f"{side} foot: sole frame {sole}, contact points {how}")
        if "frames" in how or "placeholder" in how:
            notes.check.append(f"{side} foot contact points ({how}): the sole's outline in {sole}")
        feet[side] = {"sole_frame": sole, "contact_points": points}
    return feet, bodies


def _sole_outline(tree: _Tree, sole: str, body: str) -> tuple[list[dict[str, Any]], str]:
    """The contact points of a foot: its geometry's outline on the sole plane, and where it came from."""
    group = tree.rigid_group(body)
    unread = set()
    for tag in ("collision", "visual"):
        corners = []
        for link in group:
            for g in tree.links[link].findall(tag):
                c = _geometry_corners(g, tree.path.parent)
                if c is not None:
                    corners.append((tree.relative(sole, link) @ np.c_[c, np.ones(len(c))].T).T[:, :3])
                unread |= {str(m.get("filename")) for m in g.iter("mesh")} if c is None else set()
        if corners:
            return _corner_points(np.concatenate(corners)), f"from the {tag} geometry's bounding box"
    why = f"meshes not read: {sorted(unread)[:2]}" if unread else "no geometry"
    frames = np.array([tree.relative(sole, n)[:3, 3] for n in group if n != sole])
    on_plane = frames[np.abs(frames[:, 2]) < SOLE_PLANE_M] if frames.size else frames
    if len(on_plane) >= 3:
        return _corner_points(
            on_plane
        ), f"from the {len(on_plane)} frames fixed to the foot on the sole plane ({why})"
    box = np.array([[-0.1, -0.05, 0.0], [0.1, 0.05, 0.0]])
    return _corner_points(box), f"a placeholder 0.2 m x 0.1 m rectangle ({why})"


def _geometry_corners(g: ET.Element, urdf_dir: Path) -> np.ndarray | None:
    """Corners of a <collision>/<visual> element's box or binary STL mesh bounding box, in its link's frame."""
    geometry = g.find("geometry")
    if geometry is None:
        return None
    lo = hi = None
    box, mesh = geometry.find("box"), geometry.find("mesh")
    if box is not None:
        size = np.array([float(v) for v in str(box.get("size")).split()])
        lo, hi = -size / 2, size / 2
    elif mesh is not None:
        bounds = _stl_bounds(urdf_dir / str(mesh.get("filename", "")))
        if bounds is None:
            return None
        scale = np.array([float(v) for v in (mesh.get("scale") or "1 1 1").split()])
        lo, hi = np.sort(np.stack([bounds[0] * scale, bounds[1] * scale]), axis=0)
    if lo is None or hi is None:
        return None
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return (_origin(g) @ np.c_[corners, np.ones(8)].T).T[:, :3]


def _stl_bounds(path: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """The bounding box of a binary STL file (a path relative to the URDF; package:// URIs and ASCII STL are
    not read: the caller says so)."""
    try:
        data = path.read_bytes()
        n = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if len(data) != 84 + 50 * n or n == 0:
            return None
        rec = np.frombuffer(
            data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), offset=84
        )
        v = rec["v"].reshape(-1, 3).astype(np.float64)
        return v.min(axis=0), v.max(axis=0)
    except (OSError, ValueError, IndexError):
        return None


def _corner_points(p: np.ndarray) -> list[dict[str, Any]]:
    """The four corners of the x-y bounding box of ``p`` on the sole plane (z = 0): rear/front, left/right."""
    x0, x1, y0, y1 = p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()
    corners = (("rear_left", x0, y1), ("front_left", x1, y1), ("rear_right", x0, y0), ("front_right", x1, y0))
    return [{"name": n, "xyz": [round(float(x), 4), round(float(y), 4), 0.0]} for n, x, y in corners]


def _imu(tree: _Tree, topic: str, msg: Any, notes: Draft) -> dict[str, Any]:
    frame = str(msg.header.frame_id)
    q = np.array([msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w])
    use_orientation = bool(msg.orientation_covariance[0] != -1 and np.linalg.norm(q) > 0.5)
    imu: dict[str, Any] = {"topic": topic}
    sensors = {str(s.get("name")): s for s in tree.xml.findall("sensor")}
    if frame in sensors:
        imu["sensor"] = frame
        notes.guessed.append(f"IMU {topic}: mount from the URDF <sensor name={frame!r}>")
    elif frame in tree.links:
        body = tree.body(frame)
        t = tree.relative(body, frame)
        imu.update(
            link=body,
            xyz=[round(float(v), 6) for v in t[:3, 3]],
            rpy=[round(v, 6) for v in _matrix_rpy(t[:3, :3])],
        )
        notes.guessed.append(f"IMU {topic}: mount from the URDF frame {frame!r} on link {body}")
    else:
        imu.update(link=tree.root, xyz=[0.0, 0.0, 0.0], rpy=[0.0, 0.0, 0.0])
        notes.check.append(
            f"IMU {topic}: frame_id {frame!r} is no URDF sensor or link: mount taken at the origin of "
            f"{tree.root}; give imu.sensor or imu.link, xyz, rpy"
        )
    imu["use_orientation"] = use_orientation
    if not use_orientation:
        notes.guessed.append(
            "IMU: no orientation estimate in the log (estimated from gyro and accelerometer)"
        )
    return imu


def _joints(tree: _Tree, log_path: Path, names: list[str], notes: Draft) -> tuple[dict[str, str], list[str]]:
    moving = [n for n, ty in tree.joints.items() if ty in MOVING]

    def key(n: str) -> str:
        return re.sub(r"_joint$", "", n.lower())

    by_key = {key(n): n for n in moving}
    joint_map = {}
    matched = set()
    unknown = []
    for n in names:
        if n in tree.joints:
            matched.add(n)
        elif key(n) in by_key:
            joint_map[n] = by_key[key(n)]
            matched.add(by_key[key(n)])
        else:
            unknown.append(n)
    if not matched:
        raise InputError(
            log_path, f"no joint name of the log ({names[:4]}...) matches the URDF's joints ({moving[:4]}...)"
        )
    fixed = [n for n in moving if n not in matched]
    notes.guessed.append(
        f"joints: {len(matched)} of the log's {len(names)} matched to the URDF ({len(joint_map)} by a similar name)"
    )
    if unknown:
        notes.check.append(f"joints of the log not in the URDF (ignored): {unknown}")
    if fixed:
        notes.check.append(f"URDF joints the log lacks, held at 0 rad (fixed_joints): {fixed}")
    return joint_map, fixed


def _foot_of(tree: _Tree, frame: str, bodies: dict[str, str]) -> str | None:
    """The foot a frame belongs to: on the foot's rigid body or below it, or above it on its leg."""
    chain = tree.chain(frame)
    for side, body in bodies.items():
        if body in chain or tree.body(frame) in tree.chain(body):
            return side
    return None


def _on_feet(
    tree: _Tree,
    messages: dict[str, tuple[str, list[Any]]],
    type_name: str,
    bodies: dict[str, str],
    notes: Draft,
) -> Iterator[tuple[str, str, str, list[Any]]]:
    """(topic, foot, frame_id, messages) of each topic of ``type_name`` whose frame_id is on a foot."""
    for topic, (ty, msgs) in messages.items():
        if ty != type_name:
            continue
        frame = str(msgs[0].header.frame_id)
        side = _foot_of(tree, frame, bodies) if frame in tree.links else None
        if side is None:
            notes.check.append(f"{topic}: frame_id {frame!r} is on no foot of the URDF: left out")
            continue
        yield topic, side, frame, msgs


def _wrenches(
    tree: _Tree,
    messages: dict[str, tuple[str, list[Any]]],
    feet: dict[str, Any],
    bodies: dict[str, str],
    notes: Draft,
) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for topic, side, frame, msgs in _on_feet(tree, messages, WRENCH_TYPE, bodies, notes):
        sole = feet[side]["sole_frame"]
        kind = "sole_wrench" if frame == sole else "ankle"
        f_sole, _ = _sole_wrench(tree, sole, frame, 1, msgs)
        fz_sole = float(np.median(f_sole[:, 2]))
        sign = 1 if fz_sole >= 0 else -1
        notes.guessed.append(
            f"F/T {topic}: {side} foot, frame {frame}, {kind}, sign {sign:+d} (median Fz {fz_sole:+.0f} N in {sole})"
        )
        if abs(fz_sole) < 10:
            notes.check.append(
                f"F/T {topic}: sign {sign:+d} from a median vertical force of {fz_sole:+.1f} N only"
            )
        dead = _dead_channels(msgs)
        if dead:
            notes.check.append(
                f"F/T {topic}: {', '.join(dead)} read NaN or 0 throughout; if the sensor does not measure them "
                "(a load cell, a three-force sensor), list the channels it does measure in 'channels' "
                '(e.g. ["fz"]); left out, all six are audited'
            )
        name = f"ft_{side}" if not any(s["name"] == f"ft_{side}" for s in out) else f"ft_{side}_{len(out)}"
        out.append({"name": name, "topic": topic, "foot": side, "frame": frame, "sign": sign, "kind": kind})
    return out


def _dead_channels(msgs: list[Any]) -> list[str]:
    """The F/T channels (FT_CHANNELS) that carry nothing over the messages: never finite, or exactly 0."""
    raw = np.array([[*_xyz(m.wrench.force), *_xyz(m.wrench.torque)] for m in msgs], dtype=np.float64).reshape(
        -1, 6
    )
    return [c for j, c in enumerate(FT_CHANNELS) if not np.any(np.isfinite(raw[:, j]) & (raw[:, j] != 0.0))]


def _xyz(v: Any) -> tuple[float, float, float]:
    return float(v.x), float(v.y), float(v.z)


def _sole_wrench(
    tree: _Tree, sole: str, frame: str, sign: int, msgs: list[Any]
) -> tuple[np.ndarray, np.ndarray]:
    """Force and moment about the sole origin, in the sole frame (q = 0), of each wrench message (foot's own
    weight neglected: enough for a sign and for where the pressure cells sit)."""
    t = tree.relative(sole, frame)
    # A field the sensor does not fill (NaN: a load cell's torques) counts as 0 here, not as a NaN guess.
    f = np.nan_to_num(np.array([_xyz(m.wrench.force) for m in msgs]), nan=0.0) @ t[:3, :3].T
    m = np.nan_to_num(np.array([_xyz(m.wrench.torque) for m in msgs]), nan=0.0) @ t[:3, :3].T
    return sign * f, sign * (m + np.cross(t[:3, 3], f))


def _mocap(tree: _Tree, messages: dict[str, tuple[str, list[Any]]], notes: Draft) -> dict[str, str] | None:
    """The motion capture entry: a PoseStamped topic and the URDF link its marker body is on (None: no such
    topic). A capture system names a tracked body (``/vicon/root_link``), the message's frame_id is its world:
    the topic's last name is the body when the URDF has such a link."""
    topics = sorted(t for t, (ty, _) in messages.items() if ty == POSE_TYPE)
    if not topics:
        return None

    def body(topic: str) -> str | None:
        last = topic.rstrip("/").rsplit("/", 1)[-1]
        return last if last in tree.links else None

    topics.sort(key=lambda t: (body(t) is None, body(t) != tree.root))
    topic = topics[0]
    link = body(topic)
    if len(topics) > 1:
        notes.check.append(f"motion capture: {topic} of {topics} taken")
    if link is None:
        notes.check.append(
            f"motion capture {topic}: no URDF link of its name, its marker body taken on the base link "
            f"{tree.root}"
        )
        link = tree.root
    else:
        notes.guessed.append(f"motion capture {topic}: marker body on the URDF link {link}")
    return {"topic": topic, "body": link}


def _pressures(
    tree: _Tree,
    messages: dict[str, tuple[str, list[Any]]],
    feet: dict[str, Any],
    bodies: dict[str, str],
    ft: list[dict[str, Any]],
    notes: Draft,
) -> list[dict[str, Any]]:
    """Pressure arrays; each foot's contact points take the cells' names, matched to the corners by where the
    F/T sensor of the same foot puts the load (mx = sum y_i f_i, my = -sum x_i f_i about the sole origin)."""
    out: list[dict[str, Any]] = []
    for topic, side, _, msgs in _on_feet(tree, messages, PRESSURE_TYPE, bodies, notes):
        cells = [str(n) for n in msgs[0].point_names]
        out.append({"name": f"pressure_{side}", "topic": topic, "foot": side})
        points = feet[side]["contact_points"]
        if len(cells) != len(points):
            notes.check.append(
                f"{topic}: {len(cells)} cells {cells} on a foot of {len(points)} contact points"
            )
            continue
        wrench = next((s for s in ft if s["foot"] == side), None)
        order = None
        if wrench is not None:
            order = _match_cells(
                tree, feet[side]["sole_frame"], wrench, messages[wrench["topic"]][1], msgs, points
            )
            if order is not None:
                notes.guessed.append(
                    f"{topic}: cells placed on the corners by the load the F/T {wrench['topic']} sees"
                )
        if order is None:
            order = list(range(len(cells)))
            notes.check.append(
                f"{topic}: cells {cells} taken as the corners {[p['name'] for p in points]} in that order"
            )
        for point, k in zip(points, order, strict=True):
            point["name"] = cells[k]
        notes.guessed.append(f"pressure {topic}: {side} foot, cells {cells}")
    return out


def _match_cells(
    tree: _Tree, sole: str, wrench: dict[str, Any], wrench_msgs: list[Any], msgs: list[Any], points: list[Any]
) -> list[int] | None:
    """For each corner, the cell whose fitted position is nearest (None when the fit does not place them)."""
    stamp = lambda ms: np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in ms])  # noqa: E731
    tw, tp = stamp(wrench_msgs), stamp(msgs)
    if len(msgs) < 20 or not np.all(np.diff(tw) >= 0):
        return None
    near = np.clip(np.searchsorted(tw, tp), 0, len(tw) - 1)
    _, m = _sole_wrench(tree, sole, wrench["frame"], wrench["sign"], [wrench_msgs[i] for i in near])
    cells = np.array([np.asarray(x.normal_force, dtype=np.float64) for x in msgs])
    loaded = cells.sum(axis=1) > 0.3 * np.nanmax(cells.sum(axis=1))
    if loaded.sum() < 10:
        return None
    x = np.linalg.lstsq(cells[loaded], -m[loaded, 1], rcond=None)[0]
    y = np.linalg.lstsq(cells[loaded], m[loaded, 0], rcond=None)[0]
    fitted = np.c_[x, y]
    corners = np.array([p["xyz"][:2] for p in points])
    best = min(
        itertools.permutations(range(len(points))),
        key=lambda perm: float(np.sum((fitted[list(perm)] - corners) ** 2)),
    )
    size = float(np.ptp(corners, axis=0).max())
    if np.max(np.linalg.norm(fitted[list(best)] - corners, axis=1)) > 0.5 * size:
        return None
    return list(best)
