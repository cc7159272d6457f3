"""Run the walking biped in MuJoCo and record ideal sensor signals and ground truth (``SimRecording``).

Timing: ``mj_step`` first runs the forward dynamics of the current state (sensors, contacts and their forces
all computed there), then integrates. So after a step, ``sensordata``, ``d.contact``, ``efc_force``,
``subtree_com`` and the site poses describe the state *before* the step, while ``qpos``/``qvel`` already
describe the state after it. Each row of the recording is therefore ``qpos``/``qvel`` read just before
``mj_step`` together with everything else read just after it: one instant, consistent to machine precision.

The integrator applies the servo damping implicitly, so the acceleration it actually applies differs from the
explicit ``qacc`` the sensors were computed with; the acceleration-stage sensors (accelerometer, F/T) are
recomputed from the applied acceleration (``_actual_acceleration_sensors``), which makes them consistent with
the recorded trajectory and the contact forces.

Truth per foot comes from the engine's contact forces (never from a model the estimator shares): each of the
four corner spheres has one contact with the floor, whose force (contact frame, elliptic cone) is rotated
into the world and then into the sole frame; the sole wrench is taken about the sole origin.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.errors import InputError, SimulationError
from grf_audit.robot import suralp
from grf_audit.sim.gait import GaitParams, plan_gait
from grf_audit.sim.mjcf import ModelErrors, ModelIndex, build_model, import_mujoco, model_index
from grf_audit.sim.signals import SIDES, SimRecording
from grf_audit.sim.walker import ReferenceWindow, Walker, WalkerParams
from grf_audit.types import F64

CONTACT_FORCE_THRESHOLD_N = 1.0  # a foot "touches the ground" when its normal contact force exceeds this
N_POINTS = suralp.CONTACT_POINTS_SOLE.shape[0]
MAX_CONTACTS = 2 * N_POINTS  # sphere-plane pairs give one contact each


@dataclass(frozen=True)
class SimStats:
    """How a simulation went (filled by ``simulate_walk_chunks`` into the dict passed as ``stats``)."""

    wall_s: float
    simulated_s: float

    @property
    def real_time_factor(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.simulated_s / self.wall_s if self.wall_s > 0 else float("inf")


def simulate_walk(
    duration_s: float = 10.6,
    seed: int = 0,
    *,
    gait_params: GaitParams | None = None,
    walker_params: WalkerParams | None = None,
    model_errors: ModelErrors | None = None,
    settle_s: float = 0.5,
    stats: dict[str, SimStats] | None = None,
) -> SimRecording:
    """Simulate a walking trial of ``duration_s`` seconds at 1 kHz and return all of it in one recording.

    ``seed`` draws the plan's step lengths and timings; ``model_errors`` (off by default) makes the simulated
    robot differ from ``suralp.bodies()``. The robot first settles for ``settle_s`` (not recorded) so the
    recording starts standing still. For very long trials prefer ``simulate_walk_chunks``.
    """
    chunks = list(
        simulate_walk_chunks(
            duration_s,
            seed,
            gait_params=gait_params,
            walker_params=walker_params,
            model_errors=model_errors,
            settle_s=settle_s,
            stats=stats,
        )
    )
    return concatenate(chunks)


def simulate_walk_chunks(
    duration_s: float = 10.6,
    seed: int = 0,
    *,
    gait_params: GaitParams | None = None,
    walker_params: WalkerParams | None = None,
    model_errors: ModelErrors | None = None,
    settle_s: float = 0.5,
    stats: dict[str, SimStats] | None = None,
) -> Iterator[SimRecording]:
    """Like ``simulate_walk`` but yields the trial in consecutive pieces (one per reference window).

    Memory stays bounded whatever the duration; ``t_ns`` continues across pieces.
    """
    if not duration_s > 0:
        raise InputError(None, f"the simulated duration must be positive, got {duration_s} s")
    mj = import_mujoco()
    wall0 = time.perf_counter()
    model = build_model(model_errors)
    if model.opt.cone != mj.mjtCone.mjCONE_ELLIPTIC:
        raise RuntimeError("the contact readout assumes elliptic cones (efc_force in the contact frame)")
    data = mj.MjData(model)
    ix = model_index(model)
    plan = plan_gait(duration_s, np.random.default_rng(seed), gait_params)
    walker = Walker(plan, walker_params, float(model.opt.timestep))
    n_total = int(round(duration_s / model.opt.timestep))

    ref = walker.next_window()
    data.qpos[:7] = walker.initial_qpos(ref)[:7]
    data.qpos[ix.qpos_joints] = ref.q[0]
    data.ctrl[ix.actuator_of_joint] = ref.q[0]
    mj.mj_forward(model, data)
    # Settle on the first reference sample with the stabiliser on, so the recording starts at rest.
    hold = ReferenceWindow.hold(ref, 0)
    sole_sites = [ix.sole_site["left"], ix.sole_site["right"]]

    def command(r: ReferenceWindow, i: int) -> F64:
        # Measurements of the state before the previous step (a 1 ms sensing delay): the kinematics that
        # mj_step computed last.
        xm = data.site_xmat[sole_sites]
        return walker.command(
            r,
            i,
            data.subtree_com[ix.trunk_body],
            data.site_xpos[sole_sites],
            np.arctan2(xm[:, 3], xm[:, 0]),
            data.xmat[ix.trunk_body].reshape(3, 3),
        )

    for _ in range(int(round(settle_s / model.opt.timestep))):
        data.ctrl[ix.actuator_of_joint] = command(hold, 0)
        mj.mj_step(model, data)

    log = _StepLog(model, ix)
    com_height_m = float(data.subtree_com[ix.trunk_body][2])  # standing, after the settling
    k = 0
    while k < n_total:
        n = min(ref.n, n_total - k)
        log.start(n)
        for i in range(n):
            log.state(i, data)
            data.ctrl[ix.actuator_of_joint] = command(ref, i)
            mj.mj_step(model, data)
            # Everything from here on describes the state logged by log.state (see the module docstring).
            _actual_acceleration_sensors(mj, model, data, log.qvel[i])
            log.readouts(i, data)
        chunk = log.recording(k, ref.phase[:n])
        _check_upright(chunk, k, com_height_m, model.opt.timestep)
        yield chunk
        k += n
        if k < n_total:
            ref = walker.next_window()
    if stats is not None:
        stats["last"] = SimStats(wall_s=time.perf_counter() - wall0, simulated_s=n_total * model.opt.timestep)


# The walker keeps its centre of mass at its standing height within a centimetre or two; a tenth of a metre off
# means the robot is falling or the physics has diverged, and what follows is no walking trial.
FALL_HEIGHT_M = 0.10


def _check_upright(chunk: SimRecording, first_step: int, com_height_m: float, dt: float) -> None:
    """SimulationError at the first step of ``chunk`` whose centre of mass is not finite or is FALL_HEIGHT_M
    or more off its standing height: the trial would be a fall's (or a blow-up's), wrong ground truth for an
    audit that models a robot standing on its feet."""
    z = chunk.com_world[:, 2]
    bad = np.flatnonzero(~(np.abs(z - com_height_m) < FALL_HEIGHT_M))
    if bad.size:
        i = int(bad[0])
        raise SimulationError(
            f"the simulated robot stopped walking at {(first_step + i) * dt:.2f} s (its centre of mass "
            f"{z[i]:.3f} m high, {com_height_m:.3f} m standing: it fell or the physics diverged); the walker "
            "cannot follow this gait plan that long: try a shorter trial, another seed or a slower gait"
        )


def _actual_acceleration_sensors(mj: Any, model: Any, data: Any, v_old: F64) -> None:
    """Recompute the acceleration-stage sensors from the acceleration the integrator actually applied.

    With ``implicitfast`` the servo damping is integrated implicitly: the velocity change of the step,
    (v_new - v_old) / dt, differs from the explicit ``qacc`` that ``mj_step`` used for the sensors (by ~0.2
    m/s² RMS at the trunk and several N at the ankle F/T sensors while walking). The contact forces are the
    ones applied and the trajectory is the integrated one, so the accelerometer and F/T readings must follow
    the integrated acceleration to be consistent with both (Newton-Euler per body, exactly). The kinematics
    and contact data in ``data`` still describe the pre-step state; only qvel must be put back meanwhile.
    """
    v_new = data.qvel.copy()
    data.qacc[:] = (v_new - v_old) / model.opt.timestep
    data.qvel[:] = v_old
    mj.mj_rnePostConstraint(model, data)
    mj.mj_sensorAcc(model, data)
    data.qvel[:] = v_new


class _StepLog:
    """Preallocated raw readouts of one chunk, filled step by step and turned into a ``SimRecording``."""

    def __init__(self, model: Any, ix: ModelIndex) -> None:
        self.model, self.ix = model, ix
        self.dt = float(model.opt.timestep)
        self.sole_sites = [ix.sole_site["left"], ix.sole_site["right"]]
        # Contact geom id -> (foot, corner); -1 for geoms that are not contact spheres (the floor).
        self.slot_side = np.full(model.ngeom, -1, dtype=np.int64)
        self.slot_point = np.full(model.ngeom, -1, dtype=np.int64)
        for g, (si, pi) in ix.contact_slot_of_geom.items():
            self.slot_side[g], self.slot_point[g] = si, pi
        self.three = np.arange(3)

    def start(self, n: int) -> None:
        """Allocate buffers for ``n`` steps."""
        m = self.model
        self.n = n
        self.qpos = np.empty((n, m.nq))
        self.qvel = np.empty((n, m.nv))
        self.sens = np.empty((n, m.nsensordata))
        self.com = np.empty((n, 3))
        self.site_pos = np.empty((n, m.nsite, 3))
        self.site_rot = np.empty((n, m.nsite, 9))
        # Raw contacts (at most one per corner sphere), sorted into feet and corners in recording().
        self.c_geom = np.zeros((n, MAX_CONTACTS, 2), dtype=np.int64)
        self.c_force = np.zeros((n, MAX_CONTACTS, 3))  # contact frame, on geom2
        self.c_frame = np.zeros((n, MAX_CONTACTS, 9))
        self.c_pos = np.zeros((n, MAX_CONTACTS, 3))
        self.c_n = np.zeros(n, dtype=np.int64)

    def state(self, i: int, data: Any) -> None:
        """Log the state before ``mj_step``."""
        self.qpos[i] = data.qpos
        self.qvel[i] = data.qvel

    def readouts(self, i: int, data: Any) -> None:
        """Log sensors, CoM, sole poses and contacts after ``mj_step`` (they describe the pre-step state)."""
        self.sens[i] = data.sensordata
        self.com[i] = data.subtree_com[self.ix.trunk_body]
        self.site_pos[i] = data.site_xpos
        self.site_rot[i] = data.site_xmat
        nc = data.ncon
        if not nc:
            return
        if nc > MAX_CONTACTS:
            raise RuntimeError(f"{nc} contacts: only the {MAX_CONTACTS} corner spheres may touch the floor")
        c = data.contact
        self.c_n[i] = nc
        self.c_geom[i, :nc] = c.geom[:nc]
        self.c_force[i, :nc] = data.efc_force[c.efc_address[:nc, None] + self.three]
        self.c_frame[i, :nc] = c.frame[:nc]
        self.c_pos[i, :nc] = c.pos[:nc]

    def _sorted_contacts(self) -> tuple[F64, F64]:
        """World force on the robot and world position (n, 2, 4, 3) of each foot corner's contact."""
        n = self.n
        rows, cols = np.nonzero(np.arange(MAX_CONTACTS)[None, :] < self.c_n[:, None])
        geom = self.c_geom[rows, cols]
        # The contact force acts on geom2 along +normal (the floor is normally geom1).
        on_2 = self.slot_side[geom[:, 1]] >= 0
        g_robot = np.where(on_2, geom[:, 1], geom[:, 0])
        side, point = self.slot_side[g_robot], self.slot_point[g_robot]
        if (side < 0).any():
            raise RuntimeError(f"unexpected contact between geoms {geom[side < 0].tolist()}")
        # Contact frame rows are world axes (normal first): world force = frame^T f.
        fw = np.einsum("kji,kj->ki", self.c_frame[rows, cols].reshape(-1, 3, 3), self.c_force[rows, cols])
        fw[~on_2] *= -1.0
        f_world = np.zeros((n, 2, N_POINTS, 3))
        p_world = np.zeros((n, 2, N_POINTS, 3))
        f_world[rows, side, point] = fw
        p_world[rows, side, point] = self.c_pos[rows, cols]
        return f_world, p_world

    def recording(self, k0: int, phase: NDArray[np.int8]) -> SimRecording:
        """The chunk as a ``SimRecording`` whose first row is sample ``k0`` of the trial (vectorised)."""
        n, ix = self.n, self.ix
        wxyz_to_xyzw = [1, 2, 3, 0]
        f_world, p_world = self._sorted_contacts()
        sens = self.sens
        ft_f, ft_t, contact, wrench, cop, normal, point_force = {}, {}, {}, {}, {}, {}, {}
        for si, side in enumerate(SIDES):
            # MuJoCo's force/torque sensors give the wrench of the leg on the foot (about -m g / 2 in z when
            # standing) in the site frame about the site; the configuration's convention (sign +1) is the
            # wrench the foot exerts on the leg, so both change sign.
            fa, ta = ix.ft_force_adr[side], ix.ft_torque_adr[side]
            ft_f[side] = -sens[:, fa : fa + 3]
            ft_t[side] = -sens[:, ta : ta + 3]
            site = self.sole_sites[si]
            rot = self.site_rot[:, site].reshape(n, 3, 3)  # columns: sole axes in the world
            f_sole = np.einsum("nji,npj->npi", rot, f_world[:, si])
            r_sole = np.einsum("nji,npj->npi", rot, p_world[:, si] - self.site_pos[:, site, None, :])
            force = f_sole.sum(axis=1)
            moment = np.cross(r_sole, f_sole).sum(axis=1)
            wrench[side] = np.concatenate([force, moment], axis=1)
            point_force[side] = f_sole
            normal[side] = f_sole[:, :, 2].copy()
            touch = force[:, 2] > CONTACT_FORCE_THRESHOLD_N
            contact[side] = touch
            # CoP on the sole plane: the point about which the tangential moment vanishes.
            fz = np.where(touch, force[:, 2], 1.0)
            c = np.column_stack([-moment[:, 1] / fz, moment[:, 0] / fz])
            c[~touch] = np.nan
            cop[side] = c
        return SimRecording(
            t_ns=(k0 + np.arange(n, dtype=np.int64)) * int(round(self.dt * 1e9)),
            joint_names=tuple(suralp.joint_names()),
            joint_position=self.qpos[:, ix.qpos_joints],
            joint_velocity=self.qvel[:, ix.qvel_joints],
            base_position_world=self.qpos[:, 0:3].copy(),
            base_orientation_xyzw=self.qpos[:, 3:7][:, wxyz_to_xyzw],
            imu_orientation_xyzw=sens[:, ix.quat_adr : ix.quat_adr + 4][:, wxyz_to_xyzw],
            imu_angular_velocity_imu=sens[:, ix.gyro_adr : ix.gyro_adr + 3].copy(),
            # MuJoCo's accelerometer measures a - g in the site frame (+g upwards at rest).
            imu_specific_force_imu=sens[:, ix.accel_adr : ix.accel_adr + 3].copy(),
            ft_force_sensor=ft_f,
            ft_torque_sensor=ft_t,
            contact=contact,
            wrench_sole=wrench,
            cop_sole=cop,
            point_normal_force=normal,
            com_world=self.com.copy(),
            planned_phase=np.asarray(phase, dtype=np.int8).copy(),
            point_force_sole=point_force,
        )


def concatenate(chunks: list[SimRecording]) -> SimRecording:
    """Join consecutive recordings (as yielded by ``simulate_walk_chunks``) into one."""
    if not chunks:
        raise ValueError("no recordings to concatenate")
    out: dict[str, object] = {}
    for f in fields(SimRecording):
        vals = [getattr(c, f.name) for c in chunks]
        if f.name == "joint_names":
            out[f.name] = vals[0]
        elif isinstance(vals[0], dict):
            out[f.name] = {s: np.concatenate([v[s] for v in vals]) for s in vals[0]}
        else:
            out[f.name] = np.concatenate(vals)
    return SimRecording(**out)  # type: ignore[arg-type]


__all__ = ["SimStats", "concatenate", "simulate_walk", "simulate_walk_chunks"]
