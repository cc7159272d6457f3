"""What the verdict stage reads of the estimates: ``Estimates`` in memory, or a streaming audit's stored view
of them (``audit.EstimatesView``), alike. Read-only members, so that attributes and properties both fit."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from grf_audit.types import F64, I64


class FootInput(Protocol):
    @property
    def contact(self) -> np.ndarray: ...  # (n,) bool

    @property
    def wrench_sole(self) -> F64: ...  # (n, 6) ground on foot, sole frame, about the sole origin

    @property
    def point_normal_force(self) -> F64: ...  # (n, k) N


class EstimatesInput(Protocol):
    @property
    def t_ns(self) -> I64: ...

    @property
    def total_mass_kg(self) -> float: ...

    @property
    def feet(self) -> Mapping[str, FootInput]: ...

    @property
    def measured_ft_wrench_sole(self) -> Mapping[str, F64]: ...  # F/T sensor -> (n, 6) at its sole

    @property
    def measured_pressure(self) -> Mapping[str, F64]: ...  # pressure sensor -> (n, k) N

    @property
    def total_force_world(self) -> F64: ...  # (n, 3)
