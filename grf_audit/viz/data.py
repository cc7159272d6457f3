"""What a recording is made of, as plain data: where it goes (``RerunTarget``), its time series (``Series``)
and its 3-D scene (``RobotScene``). Apart from ``grf_audit.viz.rerun`` so that the audit's process can describe a
recording without importing Rerun (0.4 s), which only the process that writes it needs."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.types import F64

PATH_PART = re.compile(r"^[A-Za-z0-9_.\-]+$")  # one part of an entity path


@dataclass(frozen=True)
class Series:
    """One time series on the recording's clock: ``values[i]`` belongs to ``t_ns[i]``; NaN marks a gap.

    The series of one ``entity`` (a channel, e.g. ``forces/left/fz``) are the instances of one Scalars entity
    at that path, in the order given, overlaid in one plot; a ``residual`` goes instead to the channel group's
    residual entity (``forces/left/residual``, one instance per channel), plotted with its siblings. ``path``
    (``forces/left/fz/estimated``) names the series in messages.
    """

    entity: str  # e.g. "forces/left/fz"
    label: str  # "estimated", "measured", "truth", "residual" or any other single path part
    values: Any  # (n,) array, or an array-like with ``shape`` that NumPy reads on demand (record.LazyArray)
    unit: str  # e.g. "N", "N·m", "m"; "" for none

    def __post_init__(self) -> None:
        parts = self.entity.strip("/").split("/")
        if not self.entity.strip("/") or not all(PATH_PART.match(p) for p in parts):
            raise ValueError(f"Series entity {self.entity!r}: parts must be [A-Za-z0-9_.-]+ separated by '/'")
        if not PATH_PART.match(self.label):
            raise ValueError(f"Series label {self.label!r} must be one path part of [A-Za-z0-9_.-]+")
        if np.ndim(self.values) != 1:
            raise ValueError(f"Series {self.path}: values must be 1-D, got shape {np.shape(self.values)}")

    @property
    def channel_path(self) -> str:
        return self.entity.strip("/")

    @property
    def path(self) -> str:
        return f"{self.channel_path}/{self.label}"


@dataclass(frozen=True)
class RerunTarget:
    """Where a recording goes: exactly one of a ``.rrd`` file, a new viewer, or a running viewer by URL.

    ``series_rate_hz`` is the time series' rows per second: None (automatic) keeps every frame of a trial up
    to :data:`grf_audit.viz.rerun.FULL_RATE_MAX_ROWS` frames and makes a longer one a min/max envelope of that many
    rows; a number asks for that many envelope rows per second (``math.inf``: every frame, however long).
    """

    save_path: Path | None = None
    spawn: bool = False
    connect_url: str | None = None  # e.g. DEFAULT_CONNECT_URL
    series_rate_hz: float | None = None

    def __post_init__(self) -> None:
        chosen = (self.save_path is not None) + bool(self.spawn) + (self.connect_url is not None)
        if chosen != 1:
            raise ValueError("RerunTarget needs exactly one of save_path, spawn=True or connect_url")
        if self.series_rate_hz is not None and not self.series_rate_hz > 0:
            raise ValueError(f"RerunTarget.series_rate_hz must be positive, got {self.series_rate_hz}")

    def describe(self) -> str:
        if self.save_path is not None:
            return str(self.save_path)
        if self.spawn:
            return "a new Rerun viewer"
        return f"the Rerun viewer at {self.connect_url}"


@dataclass(frozen=True)
class RobotScene:
    """The 3-D scene on the recording's clock (row ``i`` belongs to ``t_ns[i]``); dicts are keyed by foot.

    Frames: world (z up, as the robot configuration's gravity), and each foot's sole frame. Forces are the
    normal forces at the sole's contact points (Table I order), positive when the ground pushes the foot.
    With ``urdf_xml``, ``base_*_world`` and ``joint_positions`` the robot itself is drawn from its URDF
    (Rerun's URDF loader: visual geometry, plus a stick skeleton of the joint origins, which is all a URDF whose
    meshes are missing shows), posed at every frame by the floating base and the encoders.
    """

    sole_position_world: Mapping[str, F64]  # foot -> (n, 3) m, sole origin in the world
    sole_rotation_world: Mapping[str, F64]  # foot -> (n, 3, 3) sole axes in the world (columns)
    contact_points_sole: Mapping[str, F64]  # foot -> (k, 3) m, contact points in the sole frame
    com_world: F64  # (n, 3) m, whole-body centre of mass
    point_force_estimated: Mapping[str, F64]  # foot -> (n, k) N
    point_force_measured: Mapping[str, F64] = field(
        default_factory=dict
    )  # foot -> (n, k) N, pressure sensors
    # foot -> (n, 2) or (n, 3) m in the sole frame, NaN without contact
    cop_estimated_sole: Mapping[str, F64] = field(default_factory=dict)
    cop_measured_sole: Mapping[str, F64] = field(default_factory=dict)
    rate_hz: float = 50.0  # frames per second of the 3-D scene: the log's rate is decimated to this
    force_scale_m_per_n: float = 1e-3  # arrow length per newton
    # The robot body: URDF text, the pose of its root link (the floating base) and URDF joint -> (n,) values.
    urdf_xml: str | None = None
    base_position_world: F64 | None = None  # (n, 3) m
    base_rotation_world: F64 | None = None  # (n, 3, 3)
    joint_positions: Mapping[str, F64] = field(default_factory=dict)  # URDF joint name -> (n,) rad or m
    ground_height_m: float = 0.0  # world z of the ground, where the CoM is projected
    # Friction pyramid (10) of a foot, drawn at its estimated CoP at the frames where it binds.
    friction_coefficient: float | None = None
    friction_active: Mapping[str, NDArray[np.bool_]] = field(default_factory=dict)  # foot -> (n,) bool
    force_estimated_sole: Mapping[str, F64] = field(default_factory=dict)  # foot -> (n, 3) N, sole frame

    @property
    def feet(self) -> tuple[str, ...]:
        return tuple(self.sole_position_world)

    @property
    def has_body(self) -> bool:
        return self.urdf_xml is not None and self.base_position_world is not None
