"""The walking controller: ZMP-planned pendulum CoM, cycloid swing feet, analytic IK and a stabiliser.

Reference motion (computed a window at a time, vectorised):
1. the gait plan gives foot poses and the ZMP reference (``gait``);
2. the CoM follows the linear inverted pendulum solved exactly against that ZMP (``lipm``), with the ZMP
   reshaped during the first standing phase so that the CoM starts at rest;
3. the trunk (upright, yaw midway between the feet) is shifted until the *full multibody* CoM — the legs
   are about 30 % of the mass — lies on the pendulum's CoM at constant height (a few fixed-point iterations
   over IK + forward kinematics);
4. Kajita's IK gives the joint references, and finite differences their sensitivities to the trunk pose and
   to each foot's pose.

On line (``Walker.command``), corrections go through those sensitivities, so no IK runs in the loop:
- feet re-anchoring: a supporting foot that has slipped off its planned pose is taken where it is, which
  keeps the closed chain of double support consistent and lets the next footstep land at its planned place
  (slip never accumulates);
- CoM PID (Kajita's ZMP-CoM feedback): if the CoM is ahead of the reference, moving the trunk back relative
  to the feet pushes the ZMP forward under it; the integral removes the servos' sag under the body weight;
- trunk attitude PI: the stiff but finite servos let the robot lean towards the swing foot; a counter-
  rotation keeps the trunk upright.
The position servos do the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from grf_audit.robot import suralp
from grf_audit.sim import lipm
from grf_audit.sim.gait import GaitPlan
from grf_audit.sim.kinematics import ForwardKinematics, leg_geometry, leg_ik, rot_x, rot_y, rot_z
from grf_audit.sim.mjcf import GRAVITY_M_S2, TIMESTEP_S
from grf_audit.types import F64


@dataclass(frozen=True)
class WalkerParams:
    """Controller settings."""

    leg_height_m: float = 0.49  # hip-to-ankle height in the nominal posture (legs 0.55 m: knees bent)
    window_s: float = 2.0  # reference computed this much at a time
    lookahead_s: float = 3.0  # pendulum look-ahead past each window (error ~ exp(-omega * lookahead))
    pelvis_iterations: int = 4  # trunk shift -> multibody CoM iterations (each cuts the error ~5x)
    rest_start_s: float = 0.3  # ZMP reshaping at the start so the CoM starts at rest
    com_kp: float = 0.5  # trunk shift per metre of horizontal CoM error
    com_kd_s: float = 0.04  # ... per m/s of its rate: damps the whole-body sway on the ankles
    com_ki_per_s: float = 2.0  # ... integral, removes the servos' steady sag
    com_shift_max_m: float = 0.03  # clamp of the feedback shift
    height_kp: float = 0.5  # trunk lift per metre of CoM height error
    height_ki_per_s: float = 5.0
    tilt_kp: float = 0.5  # trunk counter-rotation per radian of roll / pitch
    tilt_ki_per_s: float = 5.0
    tilt_max_rad: float = 0.05


@dataclass(frozen=True)
class ReferenceWindow:
    """Reference motion for samples k0 .. k0 + n - 1."""

    k0: int
    q: F64  # (n, 12) joint references, suralp.joint_names() order
    # Sensitivity of q to, by column: the trunk position x, y, z (world axes); a trunk roll and pitch about
    # its own x and y axes; the left foot's x, y, z (world) and yaw; the right foot's.
    sensitivity: F64  # (n, 12, 13)
    com: F64  # (n, 3) whole-body CoM reference
    zmp: F64  # (n, 2) ZMP reference the pendulum realises
    support_weight: F64  # (n, 2) share of the left and right foot in the support (sums to 1)
    trunk_pos: F64  # (n, 3)
    trunk_yaw: F64  # (n,)
    sole_pos: F64  # (n, 2, 3) left, right
    foot_yaw: F64  # (n, 2)
    phase: NDArray[np.int8]  # (n,)

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @staticmethod
    def hold(ref: ReferenceWindow, i: int) -> ReferenceWindow:
        """A one-row window holding row ``i`` of ``ref``, e.g. to settle on."""
        sl = slice(i, i + 1)
        rows = {f.name: getattr(ref, f.name)[sl] for f in fields(ReferenceWindow) if f.name != "k0"}
        return ReferenceWindow(k0=ref.k0 + i, **rows)


class Walker:
    """Generates the reference motion of a plan window by window and turns it into servo targets."""

    def __init__(self, plan: GaitPlan, params: WalkerParams | None = None, dt: float = TIMESTEP_S) -> None:
        self.plan = plan
        self.params = params or WalkerParams()
        self.dt = dt
        self.fk = ForwardKinematics()
        self.geom = leg_geometry()
        self._hips = np.stack([self.geom.hip_offset_trunk["left"], self.geom.hip_offset_trunk["right"]])
        # Nominal posture: feet under the hips, knees bent; its CoM height is the pendulum's height.
        trunk_z = suralp.SOLE_ANKLE_M + self.params.leg_height_m - self._hips[0, 2]
        self.nominal_trunk = np.array([0.0, 0.0, trunk_z])
        sample = plan.sample(np.array([0.0]))
        q0 = self._ik(self.nominal_trunk[None], np.zeros(1), sample.foot_pose, sample.foot_height)
        com0 = self.fk.com(self.nominal_trunk[None], np.eye(3)[None], q0)[0]
        self.com_height_m = float(com0[2])
        self.omega = float(np.sqrt(GRAVITY_M_S2 / self.com_height_m))
        self._a, self._c = lipm.stable_root(self.omega, dt)
        self._fwd_state: F64 | None = None
        self._next_k = 0
        self._offset = com0 - self.nominal_trunk  # trunk -> CoM, the pelvis iterations' first guess
        self._bump_gain = self._rest_start_gain()
        self._prev_err: tuple[float, float] | None = None
        self._ix = self._iy = self._iz = 0.0  # CoM error integrals, m·s
        self._iroll = self._ipitch = 0.0  # trunk tilt integrals, rad·s

    # -- reference -------------------------------------------------------------------------------------

    def _ik(
        self, trunk_pos: F64, trunk_yaw: F64, foot_pose: F64, foot_height: F64, tilt: F64 | None = None
    ) -> F64:
        """Joint angles (n, 12) for trunk poses and flat feet (sole poses (n, 2, 3), heights (n, 2)).

        ``tilt`` (3, 3): an extra trunk rotation in its own frame (for the attitude sensitivity).
        """
        n = trunk_pos.shape[0]
        rt = rot_z(trunk_yaw) if tilt is None else rot_z(trunk_yaw) @ tilt
        q = np.empty((n, 12))
        for si in range(2):
            ankle = np.column_stack(
                [foot_pose[:, si, 0], foot_pose[:, si, 1], foot_height[:, si] + self.geom.sole_ankle_m]
            )
            q[:, 6 * si : 6 * si + 6] = leg_ik(
                trunk_pos,
                rt,
                ankle,
                rot_z(foot_pose[:, si, 2]),
                self._hips[si],
                self.geom.upper_leg_m,
                self.geom.lower_leg_m,
            )
        return q

    def _bump(self, t: F64) -> F64:
        tb = self.params.rest_start_s
        return np.where(t < tb, np.sin(np.pi * np.clip(t, 0.0, tb) / tb) ** 2, 0.0)

    def _rest_start_gain(self) -> F64:
        """Amplitude (2,) of the start-up ZMP bump that puts the pendulum's CoM at rest at t = 0.

        The bounded pendulum solution at t = 0 depends on the whole future ZMP; with the ZMP constant before
        t = 0, x(0) = p(0) implies x = p(0) at rest for all t <= 0. The solution is linear in the bump.
        """
        n = int(round((self.params.window_s + self.params.lookahead_s) / self.dt))
        t: F64 = np.arange(n, dtype=np.float64) * self.dt
        zmp = self.plan.sample(t).zmp
        a, c = self._a, self._c
        x_nom = lipm.backward_pass(lipm.forward_pass(zmp, a, None)[0], a, c, zmp[-1])[0]
        b = np.repeat(self._bump(t)[:, None], 2, axis=1)
        x_b = lipm.backward_pass(lipm.forward_pass(b, a, np.zeros(2))[0], a, c, np.zeros(2))[0]
        return (zmp[0] - x_nom) / x_b

    def next_window(self) -> ReferenceWindow:
        """Reference for the next ``window_s`` of samples (windows come strictly in order)."""
        p = self.params
        n = int(round(p.window_s / self.dt))
        m = int(round(p.lookahead_s / self.dt))
        k0 = self._next_k
        t: F64 = (k0 + np.arange(n + m, dtype=np.float64)) * self.dt
        g = self.plan.sample(t)
        zmp = g.zmp + self._bump(t)[:, None] * self._bump_gain
        u, _ = lipm.forward_pass(zmp, self._a, self._fwd_state)
        self._fwd_state = u[n - 1].copy()
        com_xy = lipm.backward_pass(u, self._a, self._c, zmp[-1])[:n]
        self._next_k = k0 + n
        pose, height = g.foot_pose[:n], g.foot_height[:n]
        # Trunk yaw midway between the feet (plan yaws are unwrapped, so the mean is safe).
        yaw = pose[:, :, 2].mean(axis=1)
        rt = rot_z(yaw)
        com = np.column_stack([com_xy, np.full(n, self.com_height_m)])
        trunk = com - self._offset
        for _ in range(p.pelvis_iterations):
            q = self._ik(trunk, yaw, pose, height)
            trunk = trunk + (com - self.fk.com(trunk, rt, q))
        q = self._ik(trunk, yaw, pose, height)
        self._offset = com[-1] - trunk[-1]
        sens = self._sensitivity(trunk, yaw, pose, height)
        sole = np.concatenate([pose[:, :, :2], height[:, :, None]], axis=2)
        return ReferenceWindow(
            k0,
            q,
            sens,
            com,
            zmp[:n],
            self._support_weight(pose, zmp[:n]),
            trunk,
            yaw,
            sole,
            pose[:, :, 2],
            g.phase[:n],
        )

    def _sensitivity(self, trunk: F64, yaw: F64, pose: F64, height: F64) -> F64:
        """Central differences of the IK: ``ReferenceWindow.sensitivity`` (n, 12, 13)."""
        n, h = trunk.shape[0], 1e-4
        out = np.zeros((n, 12, 13))
        for ax in range(3):
            dp = np.zeros(3)
            dp[ax] = h
            out[:, :, ax] = self._ik(trunk + dp, yaw, pose, height) - self._ik(trunk - dp, yaw, pose, height)
        for ax, rot in enumerate((rot_x, rot_y)):
            plus, minus = rot(np.array(h)), rot(np.array(-h))
            out[:, :, 3 + ax] = self._ik(trunk, yaw, pose, height, plus) - self._ik(
                trunk, yaw, pose, height, minus
            )
        # Each leg depends on its own foot only, so both feet are perturbed at once.
        for ax in range(4):
            dpose, dh = np.zeros(3), 0.0
            if ax == 2:
                dh = h
            else:
                dpose[min(ax, 2)] = h  # x, y, or (ax == 3) yaw
            d = self._ik(trunk, yaw, pose + dpose, height + dh) - self._ik(
                trunk, yaw, pose - dpose, height - dh
            )
            out[:, :6, 5 + ax] = d[:, :6]
            out[:, 6:, 9 + ax] = d[:, 6:]
        return out / (2 * h)

    def _support_weight(self, pose: F64, zmp: F64) -> F64:
        """Share (n, 2) of each foot in the support: where the ZMP lies between the feet's ZMP targets."""
        zx, zy = self.plan.params.zmp_sole_xy
        c, s = np.cos(pose[:, :, 2]), np.sin(pose[:, :, 2])
        target = np.stack([pose[:, :, 0] + c * zx - s * zy, pose[:, :, 1] + s * zx + c * zy], axis=2)
        seg = target[:, 0] - target[:, 1]
        w_left = np.einsum("ni,ni->n", zmp - target[:, 1], seg) / np.maximum(
            np.einsum("ni,ni->n", seg, seg), 1e-12
        )
        w_left = np.clip(w_left, 0.0, 1.0)
        return np.column_stack([w_left, 1.0 - w_left])

    # -- servo targets --------------------------------------------------------------------------------

    def command(
        self, ref: ReferenceWindow, i: int, com: F64, sole_pos: F64, sole_yaw: F64, trunk_rot: F64
    ) -> F64:
        """Servo targets (12,) for row ``i`` of ``ref`` (feedbacks described in the module docstring).

        Measured: whole-body CoM ``com`` (3,), sole origins ``sole_pos`` (2, 3) and yaws ``sole_yaw`` (2,)
        (left, right), trunk orientation ``trunk_rot`` (3, 3). Scalar arithmetic: this runs every millisecond.
        """
        p = self.params
        dt = self.dt
        # Supporting feet where they are (weighted by their share of the support, so a landing foot is
        # taken over smoothly and a swing foot follows its plan).
        foot = [0.0] * 8
        for s in range(2):
            w = float(ref.support_weight[i, s])
            if w > 0.0:
                foot[4 * s] = w * float(sole_pos[s, 0] - ref.sole_pos[i, s, 0])
                foot[4 * s + 1] = w * float(sole_pos[s, 1] - ref.sole_pos[i, s, 1])
                foot[4 * s + 2] = w * float(sole_pos[s, 2] - ref.sole_pos[i, s, 2])
                foot[4 * s + 3] = w * _wrap(float(sole_yaw[s]) - float(ref.foot_yaw[i, s]))
        ex, ey, ez = (float(v) for v in ref.com[i] - com)
        # Trunk roll and pitch (yaw does not change the third row of its rotation matrix).
        roll = math.atan2(float(trunk_rot[2, 1]), float(trunk_rot[2, 2]))
        pitch = -math.asin(max(-1.0, min(1.0, float(trunk_rot[2, 0]))))
        if self._prev_err is None:
            dex = dey = 0.0
            if p.com_ki_per_s > 0:
                # Start bumpless: the integral takes over what the proportional term would add at once.
                self._ix, self._iy = -p.com_kp * ex / p.com_ki_per_s, -p.com_kp * ey / p.com_ki_per_s
        else:
            dex, dey = (ex - self._prev_err[0]) / dt, (ey - self._prev_err[1]) / dt
        self._prev_err = (ex, ey)
        self._ix += ex * dt
        self._iy += ey * dt
        self._iz += ez * dt
        self._iroll += roll * dt
        self._ipitch += pitch * dt
        lim = p.com_shift_max_m
        sx = min(max(p.com_kp * ex + p.com_kd_s * dex + p.com_ki_per_s * self._ix, -lim), lim)
        sy = min(max(p.com_kp * ey + p.com_kd_s * dey + p.com_ki_per_s * self._iy, -lim), lim)
        sz = min(max(p.height_kp * ez + p.height_ki_per_s * self._iz, -lim), lim)
        alim = p.tilt_max_rad
        tr = min(max(-(p.tilt_kp * roll + p.tilt_ki_per_s * self._iroll), -alim), alim)
        tp = min(max(-(p.tilt_kp * pitch + p.tilt_ki_per_s * self._ipitch), -alim), alim)
        return ref.q[i] + ref.sensitivity[i] @ np.array([sx, sy, sz, tr, tp, *foot])

    def initial_qpos(self, ref: ReferenceWindow) -> F64:
        """Free-joint pose (xyz, wxyz) and joint angles (12,) of the window's first sample, concatenated."""
        yaw = float(ref.trunk_yaw[0])
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        return np.concatenate([ref.trunk_pos[0], quat, ref.q[0]])


def _wrap(a: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
