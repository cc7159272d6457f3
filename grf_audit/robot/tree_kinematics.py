"""Forward kinematics, CoM and centroidal angular momentum of a floating-base tree, vectorised over frames.

Pinocchio is read once, at construction (``model.parents``, ``jointPlacements``, the joint axes,
``model.inertias``, the frames' ``parentJoint`` and ``placement``); the per-frame work is NumPy arithmetic on
whole columns of frames. It reproduces, for a free-flyer root with the base at the origin and a zero base
linear velocity, what ``pin.computeCentroidalMomentum`` + ``pin.updateFramePlacements`` +
``pin.getFrameVelocity(..., LOCAL_WORLD_ALIGNED)`` give frame by frame (to ~1e-14), 30-45 times faster than
that per-frame loop (``benchmarks/kinematics_speed.py``).

Method. Every joint ``j`` gets a *working frame* W_j: its joint frame rotated by a constant Q_j chosen so that
its motion relative to the parent's working frame is ``P_j R_k(theta)`` (revolute) or ``P_j`` plus a
translation along ``P_j e_k`` (prismatic), with ``e_k`` a coordinate axis and ``P_j`` the identity whenever the
joint axis is a coordinate axis of the parent's working frame (the common URDF case; Q_j is then
``placement^T Q_parent``). Applying ``R_k(theta)`` then costs 4 products per vector instead of a 3x3 product.
A forward pass gives each body's angular and origin velocity in its own working axes; the body's momentum about
its origin uses constant inertia terms; a backward pass sums subtrees into the root (Featherstone's
recursions). World poses are only chained along the paths to the requested frames.

Execution. The recursion runs once, at the first call, on symbolic values: it records a straight-line program
of NumPy ufunc calls (``_Tape``), with constants folded (an exact 0 or +-1 in a placement, lever or inertia
costs no operation), common subexpressions merged and negations folded into their consumers. The program
(``_Program``) then runs on chunks of frames with every temporary in a small pool of preallocated buffers
reused as soon as a value is dead, so that the working set stays in cache and nothing is allocated per
operation. Its cost is about 90 ufunc calls per joint (12-joint SURALP: ~1,060 calls per chunk).

Chunk invariance: every per-frame result is built from elementwise ``+ - * rint take`` only (no reductions
across frames), so a frame's result does not depend on which other frames are in the batch (to rounding:
``tests/robot/test_tree_kinematics.py``).
"""

from __future__ import annotations

import threading
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np
import pinocchio as pin

from grf_audit.types import F64

# A per-frame scalar: a symbolic array over the frames of a chunk, or a Python float constant (folded while
# the program is traced).
Val: TypeAlias = "_Reg | float"
Vec: TypeAlias = "tuple[Val, Val, Val]"
Mat: TypeAlias = "tuple[Vec, Vec, Vec]"  # three columns

DEFAULT_CHUNK = 8192  # frames per batch: measured best for 12-32 joint robots (fewer calls vs cache)
_SNAP = 1e-15  # constants this close (relative) to 0 or +-1 are taken as exact (the rounding residue of URDF
# rotations, e.g. cos(pi/2) = 6e-17): saves array operations and moves results by ~1e-15 of their scale. A real
# small component (TALOS's rpy 3.14159265359 leaves 1e-11) is kept.

_REVOLUTE = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2, "JointModelRevoluteUnaligned": -1}
_PRISMATIC = {"JointModelPX": 0, "JointModelPY": 1, "JointModelPZ": 2, "JointModelPrismaticUnaligned": -1}


# ---- constant-folding scalar arithmetic ------------------------------------------------------------------


def _mul(a: Val, b: Val) -> Val:
    if isinstance(a, float):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
    if isinstance(b, float):
        if b == 0.0:
            return 0.0
        if b == 1.0:
            return a
        if b == -1.0:
            return -a
    return a * b


def _add(a: Val, b: Val) -> Val:
    if isinstance(a, float) and a == 0.0:
        return b
    if isinstance(b, float) and b == 0.0:
        return a
    return a + b


def _sub(a: Val, b: Val) -> Val:
    if isinstance(b, float) and b == 0.0:
        return a
    if isinstance(a, float) and a == 0.0:
        return -b
    return a - b


def _vadd(a: Vec, b: Vec) -> Vec:
    return (_add(a[0], b[0]), _add(a[1], b[1]), _add(a[2], b[2]))


def _vsub(a: Vec, b: Vec) -> Vec:
    return (_sub(a[0], b[0]), _sub(a[1], b[1]), _sub(a[2], b[2]))


def _vscale(s: Val, a: Vec) -> Vec:
    return (_mul(s, a[0]), _mul(s, a[1]), _mul(s, a[2]))


def _cross(a: Vec, b: Vec) -> Vec:
    return (
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    )


def _dot(a: Vec, b: Vec) -> Val:
    return _add(_add(_mul(a[0], b[0]), _mul(a[1], b[1])), _mul(a[2], b[2]))


def _matvec(m: Mat, x: Vec) -> Vec:
    """``M x`` with ``M`` given by its columns."""
    return _vadd(_vadd(_vscale(x[0], m[0]), _vscale(x[1], m[1])), _vscale(x[2], m[2]))


def _matTvec(m: Mat, x: Vec) -> Vec:
    """``M^T x`` with ``M`` given by its columns."""
    return (_dot(m[0], x), _dot(m[1], x), _dot(m[2], x))


def _matmat(a: Mat, b: Mat) -> Mat:
    return (_matvec(a, b[0]), _matvec(a, b[1]), _matvec(a, b[2]))


def _rot(k: int, c: Val, s: Val, x: Vec) -> Vec:
    """``R_k(theta) x``: rotation about coordinate axis ``k`` (cos ``c``, sin ``s``)."""
    i, j = (k + 1) % 3, (k + 2) % 3
    out: list[Val] = [0.0, 0.0, 0.0]
    out[k] = x[k]
    out[i] = _sub(_mul(c, x[i]), _mul(s, x[j]))
    out[j] = _add(_mul(s, x[i]), _mul(c, x[j]))
    return (out[0], out[1], out[2])


def _rotT(k: int, c: Val, s: Val, x: Vec) -> Vec:
    """``R_k(theta)^T x``."""
    i, j = (k + 1) % 3, (k + 2) % 3
    out: list[Val] = [0.0, 0.0, 0.0]
    out[k] = x[k]
    out[i] = _add(_mul(c, x[i]), _mul(s, x[j]))
    out[j] = _sub(_mul(c, x[j]), _mul(s, x[i]))
    return (out[0], out[1], out[2])


def _rot_columns(k: int, c: Val, s: Val, b: Mat) -> Mat:
    """``B R_k(theta)`` from the columns of ``B``."""
    i, j = (k + 1) % 3, (k + 2) % 3
    out: list[Vec] = [b[0], b[1], b[2]]
    out[i] = _vadd(_vscale(c, b[i]), _vscale(s, b[j]))
    out[j] = _vsub(_vscale(c, b[j]), _vscale(s, b[i]))
    return (out[0], out[1], out[2])


def _const_vec(x: np.ndarray) -> Vec:
    return (float(x[0]), float(x[1]), float(x[2]))


def _const_mat(m: np.ndarray) -> Mat:
    """Columns of a constant 3x3 matrix."""
    return (_const_vec(m[:, 0]), _const_vec(m[:, 1]), _const_vec(m[:, 2]))


def _snap(x: np.ndarray, unit: bool = False) -> np.ndarray:
    """Round entries within ``_SNAP`` (relative to the largest) to 0, and with ``unit`` to +-1."""
    x = np.array(x, dtype=np.float64)
    scale = float(np.max(np.abs(x))) if x.size else 0.0
    x[np.abs(x) <= _SNAP * scale] = 0.0
    if unit:
        x[np.abs(x - 1.0) <= _SNAP] = 1.0
        x[np.abs(x + 1.0) <= _SNAP] = -1.0
    return x


# ---- sine and cosine ---------------------------------------------------------------------------------------

_TABLE_BITS = 10
_TABLE_N = 1 << _TABLE_BITS
_TWO_PI_LO = 2.4492935982947064e-16  # 2 pi - float64(2 pi)
_STEP = 2.0 * np.pi / _TABLE_N  # exact: a power-of-2 division
_STEP_HI = float(np.float32(_STEP))  # 24 significant bits: k * _STEP_HI is exact for |k| < 2**29
_STEP_LO = (_STEP - _STEP_HI) + _TWO_PI_LO / _TABLE_N
_SIN_TABLE = np.sin(np.arange(_TABLE_N) * _STEP)
_COS_TABLE = np.cos(np.arange(_TABLE_N) * _STEP)


def _sincos(x: np.ndarray, sin_out: np.ndarray, cos_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin and cos of every element of ``x`` (1-D, or 2-D rows) into ``sin_out``, ``cos_out``, to ~1 ulp, in
    elementwise NumPy arithmetic: faster than ``np.sin`` and ``np.cos`` where NumPy's float64 sine is not
    vectorised (it is kept for speed, not for exactness).

    ``x = k h + d`` with ``h = 2 pi / 1024`` and ``|d| <= h / 2``; ``sin(k h), cos(k h)`` from a table,
    ``sin d, cos d - 1`` from their Taylor series (the first omitted terms, d^7/7! and d^6/6!, are < 2e-18).
    Rows are done a few at a time in preallocated scratch: whole-chunk temporaries would leave the cache.
    """
    if x.ndim == 1:
        _sincos(x[None], sin_out[None], cos_out[None])
        return sin_out, cos_out
    rows, m = x.shape
    block = max(1, min(rows, 16384 // max(m, 1)))
    kf, d, t, u, s0, c0, d2 = (np.empty((block, m)) for _ in range(7))
    ki = np.empty((block, m), dtype=np.int64)
    with np.errstate(invalid="ignore"):  # NaN / inf angles give NaN (through d), quietly
        for a in range(0, rows, block):
            b = min(a + block, rows)
            r = b - a
            xb, K, D, T, U, S0, C0, D2, KI = (
                x[a:b],
                kf[:r],
                d[:r],
                t[:r],
                u[:r],
                s0[:r],
                c0[:r],
                d2[:r],
                ki[:r],
            )
            np.multiply(xb, 1.0 / _STEP, out=K)
            np.rint(K, out=K)
            np.multiply(K, _STEP_HI, out=D)
            np.subtract(xb, D, out=D)  # exact (Sterbenz)
            np.multiply(K, _STEP_LO, out=T)
            np.subtract(D, T, out=D)
            np.copyto(KI, K, casting="unsafe")  # a NaN / inf angle: any index
            np.bitwise_and(
                KI, _TABLE_N - 1, out=KI
            )  # k modulo the table's period (not take's mode="wrap": it
            # loops once per period to bring a negative index into range, forever for a NaN's INT64_MIN)
            np.take(_SIN_TABLE, KI, out=S0, mode="clip")  # in range already: "clip" skips the check
            np.take(_COS_TABLE, KI, out=C0, mode="clip")
            np.multiply(D, D, out=D2)
            np.multiply(D2, 1.0 / 120.0, out=T)  # sin d = d + d d2 (d2 / 120 - 1 / 6)
            np.subtract(T, 1.0 / 6.0, out=T)
            np.multiply(T, D2, out=T)
            np.multiply(T, D, out=T)
            np.add(T, D, out=T)
            np.multiply(D2, 1.0 / 24.0, out=U)  # cos d - 1 = d2 (d2 / 24 - 1 / 2)
            np.subtract(U, 0.5, out=U)
            np.multiply(U, D2, out=U)
            np.multiply(S0, U, out=D)  # sin x = s0 + (s0 (cos d - 1) + c0 sin d)
            np.multiply(C0, T, out=D2)
            np.add(D, D2, out=D)
            np.add(S0, D, out=sin_out[a:b])
            np.multiply(C0, U, out=D)  # cos x = c0 + (c0 (cos d - 1) - s0 sin d)
            np.multiply(S0, T, out=D2)
            np.subtract(D, D2, out=D)
            np.add(C0, D, out=cos_out[a:b])
    return sin_out, cos_out


# ---- tracing: the recursion runs once on symbolic values, the chunks run the recorded ufunc calls ---------


class _Reg:
    """A symbolic per-frame array: the result of a recorded operation, or an input row."""

    __slots__ = ("tape", "index")

    def __init__(self, tape: _Tape, index: int) -> None:
        self.tape = tape
        self.index = index

    def __add__(self, other: Val) -> _Reg:
        return self.tape.emit(np.add, self, other)

    def __radd__(self, other: Val) -> _Reg:
        return self.tape.emit(np.add, other, self)

    def __sub__(self, other: Val) -> _Reg:
        return self.tape.emit(np.subtract, self, other)

    def __rsub__(self, other: Val) -> _Reg:
        return self.tape.emit(np.subtract, other, self)

    def __mul__(self, other: Val) -> _Reg:
        return self.tape.emit(np.multiply, self, other)

    def __rmul__(self, other: Val) -> _Reg:
        return self.tape.emit(np.multiply, other, self)

    def __neg__(self) -> _Reg:
        return self.tape.emit(np.multiply, self, -1.0)  # exact sign flip


class _Tape:
    """Recorded operations ``dst = fn(a, b)`` in order, with common subexpressions merged and negations folded
    into their consumers (``a + (-x)`` is ``a - x``, ``(-x) c`` is ``x (-c)``: the same IEEE results)."""

    def __init__(self) -> None:
        self.ops: list[tuple[Any, Val, Val, int]] = []  # (ufunc, a, b, index of the result)
        self.inputs: dict[int, tuple[str, int]] = {}  # register index -> (input block, row)
        self._input_regs: dict[tuple[str, int], _Reg] = {}
        self._seen: dict[tuple[Any, ...], _Reg] = {}
        self._negated: dict[int, _Reg] = {}  # register -x -> register x
        self.n_regs = 0

    def new(self) -> _Reg:
        self.n_regs += 1
        return _Reg(self, self.n_regs - 1)

    def input(self, block: str, row: int) -> _Reg:
        key = (block, row)
        if key not in self._input_regs:
            reg = self.new()
            self.inputs[reg.index] = key
            self._input_regs[key] = reg
        return self._input_regs[key]

    def emit(self, fn: Any, a: Val, b: Val) -> _Reg:
        na = self._negated.get(a.index) if isinstance(a, _Reg) else None
        nb = self._negated.get(b.index) if isinstance(b, _Reg) else None
        if fn is np.add and nb is not None:
            return self.emit(np.subtract, a, nb)
        if fn is np.add and na is not None:
            return self.emit(np.subtract, b, na)
        if fn is np.subtract and nb is not None:
            return self.emit(np.add, a, nb)
        if fn is np.multiply and na is not None and isinstance(b, float):
            return na if b == -1.0 else self.emit(np.multiply, na, -b)
        if fn is np.multiply and nb is not None and isinstance(a, float):
            return nb if a == -1.0 else self.emit(np.multiply, nb, -a)
        ka = ("r", a.index) if isinstance(a, _Reg) else ("c", a)
        kb = ("r", b.index) if isinstance(b, _Reg) else ("c", b)
        if fn is not np.subtract and kb < ka:  # add and multiply commute
            ka, kb = kb, ka
        key = (fn, ka, kb)
        if key not in self._seen:
            reg = self.new()
            self.ops.append((fn, a, b, reg.index))
            self._seen[key] = reg
            if fn is np.multiply and isinstance(b, float) and b == -1.0 and isinstance(a, _Reg):
                self._negated[reg.index] = a
        return self._seen[key]


@dataclass(frozen=True)
class _Slot:
    """Where a register lives: a row of an input block, of the buffer pool ("") or of the outputs ("out")."""

    block: str
    row: int


class _Program:
    """A tape without its dead operations. Results land straight in their output arrays (frame-major, one
    column per component: each output's chunk is a strided view); the other registers share as few reusable
    pool buffers as possible (one is free after its register's last use), so the working set stays in cache."""

    def __init__(self, tape: _Tape, outputs: dict[tuple[Any, ...], tuple[Val, ...]]) -> None:
        ops = list(tape.ops)
        out_of: dict[int, int] = {}  # register -> output row (a global index over the outputs' components)
        self.outputs: dict[tuple[Any, ...], int] = {}  # output -> its first row
        self.sizes: dict[tuple[Any, ...], int] = {}  # output -> its number of components
        self.constants: dict[int, float] = {}  # output row -> its value, when constant
        n_out = 0
        for key, vec in outputs.items():
            self.outputs[key], self.sizes[key] = n_out, len(vec)
            for v in vec:
                row, n_out = n_out, n_out + 1
                if isinstance(v, float):
                    self.constants[row] = v
                    continue
                if v.index in out_of or v.index in tape.inputs:  # already in another output, or an input
                    copy = tape.new()
                    ops.append((np.multiply, v, 1.0, copy.index))  # exact copy, -0.0 and NaN included
                    v = copy
                out_of[v.index] = row
        needed = set(out_of)
        live_ops = []
        for op in reversed(ops):
            if op[3] in needed:
                live_ops.append(op)
                needed.update(x.index for x in op[1:3] if isinstance(x, _Reg))
        live_ops.reverse()
        last_use: dict[int, int] = {}
        for i, (_, a, b, _dst) in enumerate(live_ops):
            for x in (a, b):
                if isinstance(x, _Reg):
                    last_use[x.index] = i
        where: dict[int, _Slot] = {r: _Slot(block, row) for r, (block, row) in tape.inputs.items()}
        free: list[int] = []
        n_buffers = 0
        self.ops: list[tuple[Any, _Slot | float, _Slot | float, _Slot]] = []
        for i, (fn, a, b, dst) in enumerate(live_ops):
            sa = a if isinstance(a, float) else where[a.index]
            sb = b if isinstance(b, float) else where[b.index]
            for x in {x.index for x in (a, b) if isinstance(x, _Reg)}:
                if last_use[x] == i and where[x].block == "":
                    free.append(where[x].row)  # elementwise ufuncs may write over their own input
            if dst in out_of:
                where[dst] = _Slot("out", out_of[dst])
            elif free:
                where[dst] = _Slot("", free.pop())
            else:
                where[dst] = _Slot("", n_buffers)
                n_buffers += 1
            self.ops.append((fn, sa, sb, where[dst]))
        self.n_buffers = n_buffers
        # Operations touching the outputs, with their output-row operands (None: bound once).
        self._patch_args: list[tuple[int, Any, int | None, int | None, int | None]] = [
            (i, op[0], *(x.row if _is_out(x) else None for x in op[1:]))  # type: ignore[union-attr,misc]
            for i, op in enumerate(self.ops)
            if any(_is_out(x) for x in op[1:])
        ]

    def bind(self, bufs: dict[str, np.ndarray], m: int) -> list[tuple[Any, Any, Any, Any]]:
        """The operations on views of the first ``m`` columns of the buffers (``bufs[""]`` is the pool; the
        outputs' views are placeholders, set per chunk by ``run``)."""

        def arg(x: _Slot | float) -> Any:
            if isinstance(x, float):
                return x
            return None if x.block == "out" else bufs[x.block][x.row, :m]

        return [(fn, arg(x), arg(y), arg(d)) for fn, x, y, d in self.ops]

    def run(self, bound: list[tuple[Any, Any, Any, Any]], out: list[np.ndarray]) -> None:
        """Execute the bound operations, the outputs into ``out`` (by output row: this chunk's views)."""
        ops = list(bound)
        for i, fn, x, y, d in self._patch_args:
            _, bx, by, bd = ops[i]
            ops[i] = (
                fn,
                bx if x is None else out[x],
                by if y is None else out[y],
                bd if d is None else out[d],
            )
        for fn, x, y, dst in ops:
            fn(x, y, dst)  # positional out: a ufunc parses it faster than the keyword


@dataclass
class _Workspace:
    """Input and pool buffers for chunks of ``m`` frames, and the program bound to them."""

    m: int
    bufs: dict[str, np.ndarray]
    bound: list[tuple[Any, Any, Any, Any]]


def _is_out(x: _Slot | float) -> bool:
    return isinstance(x, _Slot) and x.block == "out"


# ---- the compiled tree -------------------------------------------------------------------------------------


@dataclass
class _Node:
    joint: int  # Pinocchio joint id
    column: int  # column in q / dq (model joint order), -1 for the root
    prismatic: bool
    axis: int  # coordinate axis of the motion in the working frame
    sign: float  # axis = sign * e_axis in the working frame
    rot: Mat  # P: working axes at zero angle, in the parent's working frame (columns)
    trans: Vec  # working-frame origin in the parent's working frame at zero position
    axis_parent: Vec  # P e_axis (prismatic motion direction in the parent's working frame)
    mass: float
    mass_lever: Vec  # m c, body CoM c in the working frame
    inertia_origin: Mat  # rotational inertia about the working-frame origin, working axes
    subtree_mass: float = 0.0
    children: list[_Node] = field(default_factory=list)
    frames: list[tuple[str, Mat, Vec]] = field(default_factory=list)  # name, rotation, origin (working)
    on_path: bool = False  # a requested frame is in its subtree: its world pose is needed
    massive: bool = False  # its subtree has mass


@dataclass(frozen=True)
class TreeResult:
    """Per-frame results (rows as the inputs'), world axes with the base origin at the world origin."""

    position: dict[str, F64]  # (n, 3) requested frames' origins
    rotation: dict[str, F64]  # (n, 3, 3) their axes in the world (columns)
    angular_velocity: dict[str, F64]  # (n, 3) their angular velocity, world axes (LOCAL_WORLD_ALIGNED)
    com: F64 | None  # (n, 3) whole-body centre of mass
    angular_momentum: F64 | None  # (n, 3) centroidal angular momentum about the CoM, world axes, N m s


class TreeKinematics:
    """Batched kinematics of a Pinocchio model with a free-flyer root and 1-DOF joints below it.

    ``frames`` maps a result name to a Pinocchio frame id, or to ``(frame id, SE3)`` for a point rigidly
    offset from that frame (e.g. a sensor mounted on a link): the result is ``oMf[fid] * offset``.
    ``angular_velocity``: the frames whose angular velocity is wanted (default: all). An instance may be
    shared between threads.
    """

    def __init__(
        self,
        model: pin.Model,
        frames: Mapping[str, int | tuple[int, pin.SE3]],
        angular_velocity: Collection[str] | None = None,
    ) -> None:
        if model.njoints < 2 or model.joints[1].shortname() != "JointModelFreeFlyer" or model.parents[1] != 0:
            raise ValueError("the model's first joint must be a free flyer on the universe")
        if not np.allclose(model.jointPlacements[1].homogeneous, np.eye(4), atol=0.0):
            raise ValueError("the free flyer's placement must be the identity")
        self.n_joints = model.njoints - 2
        self.total_mass = float(sum(model.inertias[j].mass for j in range(1, model.njoints)))
        q_work: dict[int, np.ndarray] = {1: np.eye(3)}  # Q_j: working axes in the joint frame
        nodes: dict[int, _Node] = {
            1: self._node(model, 1, np.eye(3), np.eye(3), np.zeros(3), -1, 0, 1.0, False)
        }
        for j in range(2, model.njoints):
            jm = model.joints[j]
            short = jm.shortname()
            if jm.nq != 1 or jm.nv != 1 or (short not in _REVOLUTE and short not in _PRISMATIC):
                raise ValueError(
                    f"joint {model.names[j]!r} ({short}): only 1-DOF revolute or prismatic joints are supported"
                )
            parent = int(model.parents[j])
            if parent < 1:
                raise ValueError(f"joint {model.names[j]!r} hangs from the universe, not from the free flyer")
            prismatic = short in _PRISMATIC
            k_fixed = (_PRISMATIC if prismatic else _REVOLUTE)[short]
            axis_joint = np.eye(3)[k_fixed] if k_fixed >= 0 else np.asarray(jm.extract().axis, dtype=float)
            axis_joint = axis_joint / np.linalg.norm(axis_joint)
            place = model.jointPlacements[j]
            q_parent = q_work[parent]
            # The axis in the parent's working frame; if it is a coordinate axis, the working frame is the
            # parent's (P = I), else P turns e_z onto it.
            axis_parent = _snap(q_parent.T @ place.rotation @ axis_joint, unit=True)
            hits = np.flatnonzero(np.abs(axis_parent) == 1.0)
            if hits.size == 1 and np.count_nonzero(axis_parent) == 1:
                k, sign, p_rot = int(hits[0]), float(axis_parent[hits[0]]), np.eye(3)
            else:
                k, sign, p_rot = 2, 1.0, _snap(_rotation_taking_z_to(axis_parent), unit=True)
            q_j = place.rotation.T @ q_parent @ p_rot
            q_work[j] = q_j
            node = self._node(
                model, j, q_j, p_rot, q_parent.T @ place.translation, int(jm.idx_v) - 6, k, sign, prismatic
            )
            nodes[j] = node
            nodes[parent].children.append(node)
        self.frame_names = tuple(frames)
        self.velocity_names = self.frame_names if angular_velocity is None else tuple(angular_velocity)
        if not set(self.velocity_names) <= set(self.frame_names):
            raise ValueError(
                f"angular_velocity names {set(self.velocity_names) - set(self.frame_names)}, not frames"
            )
        for name, spec in frames.items():
            fid, offset = (spec, pin.SE3.Identity()) if isinstance(spec, int) else spec
            frame = model.frames[fid]
            j = int(frame.parentJoint)
            if j < 1:
                raise ValueError(f"frame {frame.name!r} is fixed to the universe")
            m_joint = frame.placement * offset
            q_j = q_work[j]
            nodes[j].frames.append(
                (
                    name,
                    _const_mat(_snap(q_j.T @ m_joint.rotation, unit=True)),
                    _const_vec(_snap(q_j.T @ m_joint.translation)),
                )
            )
        self._root = nodes[1]
        self._finish(self._root)
        self._signs = np.array([nodes[j].sign for j in range(2, model.njoints)])[:, None]
        self._programs: dict[tuple[bool, bool, bool], _Program] = {}
        self._spare: dict[tuple[bool, bool, bool], _Workspace] = {}
        self._lock = threading.Lock()

    @staticmethod
    def _node(
        model: pin.Model,
        j: int,
        q_j: np.ndarray,
        p_rot: np.ndarray,
        trans: np.ndarray,
        column: int,
        axis: int,
        sign: float,
        prismatic: bool,
    ) -> _Node:
        inertia = model.inertias[j]
        m = float(inertia.mass)
        lever = q_j.T @ inertia.lever
        i_com = q_j.T @ inertia.inertia @ q_j
        i_origin = i_com + m * (float(lever @ lever) * np.eye(3) - np.outer(lever, lever))
        return _Node(
            joint=j,
            column=column,
            prismatic=prismatic,
            axis=axis,
            sign=sign,
            rot=_const_mat(p_rot),
            trans=_const_vec(_snap(trans)),
            axis_parent=_const_vec(p_rot[:, axis]),
            mass=m,
            mass_lever=_const_vec(_snap(m * lever)),
            inertia_origin=_const_mat(_snap(0.5 * (i_origin + i_origin.T))),
        )

    def _finish(self, node: _Node) -> None:
        for c in node.children:
            self._finish(c)
        node.subtree_mass = node.mass + sum(c.subtree_mass for c in node.children)
        node.massive = node.subtree_mass > 0.0
        node.on_path = bool(node.frames) or any(c.on_path for c in node.children)

    def compute(
        self,
        q: F64,
        dq: F64,
        w_base: F64 | None = None,
        r_world_base: F64 | None = None,
        *,
        momentum: bool = True,
        chunk: int = DEFAULT_CHUNK,
    ) -> TreeResult:
        """Kinematics of every row: joint positions ``q`` and velocities ``dq`` (n, n_joints) in model joint
        order, base angular velocity ``w_base`` (n, 3) in base axes (None: at rest), base orientation
        ``r_world_base`` (n, 3, 3) (None: the identity, results in base axes). Base origin at the world origin,
        base linear velocity zero. ``momentum=False`` skips the CoM and the angular momentum. ``chunk``: frames
        per batch (a speed setting only: the results do not depend on it)."""
        q = np.asarray(q, dtype=np.float64)
        dq = np.asarray(dq, dtype=np.float64)
        n = q.shape[0]
        if q.shape != (n, self.n_joints) or dq.shape != q.shape:
            raise ValueError(f"q and dq must be (n, {self.n_joints}), got {q.shape} and {dq.shape}")
        if w_base is not None and np.shape(w_base) != (n, 3):
            raise ValueError(f"w_base must be ({n}, 3), got {np.shape(w_base)}")
        if r_world_base is not None and np.shape(r_world_base) != (n, 3, 3):
            raise ValueError(f"r_world_base must be ({n}, 3, 3), got {np.shape(r_world_base)}")
        key = (momentum, w_base is not None, r_world_base is not None)
        prog = self._program(*key)
        # Equal chunks, the last one padded: one binding of the program serves them all.
        n_chunks = max(1, -(-n // max(1, int(chunk))))
        m = max(1, -(-n // n_chunks))
        ws = self._acquire(key, prog, m)
        bufs = ws.bufs
        # Frame-major output arrays (C-contiguous results), padded to whole chunks.
        arrays = {key: np.empty((n_chunks * m, size)) for key, size in prog.sizes.items()}
        target = [(arrays[key], c) for key in prog.outputs for c in range(prog.sizes[key])]
        for row, value in prog.constants.items():
            arr, c = target[row]
            arr[:, c] = value
        w_in = None if w_base is None else np.asarray(w_base, dtype=np.float64)
        r_in = None if r_world_base is None else np.asarray(r_world_base, dtype=np.float64).reshape(n, 9)
        try:
            for a in range(0, n, m):
                b = min(a + m, n)
                k = b - a
                # Inputs as rows (one per joint / component), each chunk of a row contiguous; the axis signs
                # of the working frames applied on the way. Padding columns: zeros (results discarded).
                np.multiply(q[a:b].T, self._signs, out=bufs["q"][:, :k])
                np.multiply(dq[a:b].T, self._signs, out=bufs["dq"][:, :k])
                if w_in is not None:
                    np.copyto(bufs["w"][:, :k], w_in[a:b].T)
                if r_in is not None:
                    np.copyto(bufs["r"][:, :k], r_in[a:b].T)
                if k < m:
                    for block in ("q", "dq", "w", "r"):
                        bufs[block][:, k:m] = 0.0
                # A non-finite input makes its own row NaN; inf - inf and 0 * inf there are expected.
                with np.errstate(invalid="ignore"):
                    _sincos(bufs["q"][:, :m], bufs["sin"][:, :m], bufs["cos"][:, :m])
                    prog.run(ws.bound, [arr[a : a + m, c] for arr, c in target])
        finally:
            self._release(key, ws)

        def vec(key: tuple[Any, ...]) -> F64:
            return arrays[key][:n]

        return TreeResult(
            position={f: vec(("pos", f)) for f in self.frame_names},
            rotation={f: vec(("rot", f)).reshape(n, 3, 3) for f in self.frame_names},
            angular_velocity={f: vec(("w", f)) for f in self.velocity_names},
            com=vec(("com",)) if momentum else None,
            angular_momentum=vec(("h",)) if momentum else None,
        )

    def _acquire(self, key: tuple[bool, bool, bool], prog: _Program, m: int) -> _Workspace:
        """Buffers and bound program for chunks of ``m`` frames: the last call's if it fits (binding costs
        about a millisecond per thousand operations), else new ones. One workspace per caller at a time."""
        with self._lock:
            ws = self._spare.pop(key, None)
        if ws is not None and ws.m == m:
            return ws
        rows = {"sin": self.n_joints, "cos": self.n_joints, "q": self.n_joints, "dq": self.n_joints}
        bufs = {name: np.zeros((r, m)) for name, r in (rows | {"w": 3, "r": 9, "": prog.n_buffers}).items()}
        return _Workspace(m, bufs, prog.bind(bufs, m))

    def _release(self, key: tuple[bool, bool, bool], ws: _Workspace) -> None:
        with self._lock:
            self._spare[key] = ws

    def _program(self, momentum: bool, has_w: bool, has_r: bool) -> _Program:
        """The straight-line program of one chunk (traced once per combination of the options)."""
        key = (momentum, has_w, has_r)
        with self._lock:
            prog = self._programs.get(key)
        if prog is None:
            tape = _Tape()
            zero: Vec = (0.0, 0.0, 0.0)
            w0: Vec = (tape.input("w", 0), tape.input("w", 1), tape.input("w", 2)) if has_w else zero
            r0: Mat = (
                tuple(tuple(tape.input("r", 3 * i + col) for i in range(3)) for col in range(3))  # type: ignore[assignment]
                if has_r
                else _const_mat(np.eye(3))
            )
            walk = _Walk(tape, momentum)
            lin, ang, s = walk.visit(self._root, w0, zero, r0, zero)
            outputs: dict[tuple[Any, ...], tuple[Val, ...]] = {}
            for name in self.frame_names:
                p, r, w = walk.frames[name]
                outputs[("pos", name)] = p
                outputs[("rot", name)] = tuple(r[col][i] for i in range(3) for col in range(3))  # row-major
                if name in self.velocity_names:
                    outputs[("w", name)] = w
            if momentum:
                c_base = _vscale(1.0 / self.total_mass, s)
                h_base = _vsub(ang, _cross(c_base, lin))  # about the CoM instead of the base origin
                outputs[("com",)] = _matvec(r0, c_base)
                outputs[("h",)] = _matvec(r0, h_base)
            prog = _Program(tape, outputs)
            with self._lock:
                self._programs[key] = prog
        return prog


class _Walk:
    """The recursion over the tree, traced on symbolic per-frame values (``_Reg``) into a ``_Tape``."""

    def __init__(self, tape: _Tape, momentum: bool):
        self.tape = tape
        self.momentum = momentum
        self.frames: dict[str, tuple[Vec, Mat, Vec]] = {}

    def visit(self, node: _Node, w: Vec, v: Vec, r: Mat | None, p: Vec | None) -> tuple[Vec, Vec, Vec]:
        """Angular velocity ``w`` and origin velocity ``v`` of the node's working frame (its own axes), its
        world rotation ``r`` and origin ``p`` (None off the paths to requested frames). Returns the subtree's
        linear momentum, angular momentum about the node's origin and mass-weighted CoM, in the node's axes."""
        zero: Vec = (0.0, 0.0, 0.0)
        for name, f_rot, f_org in node.frames:
            assert r is not None and p is not None
            self.frames[name] = (_vadd(p, _matvec(r, f_org)), _matmat(r, f_rot), _matvec(r, w))
        lin, ang, s = zero, zero, zero
        for c in node.children:
            if not (c.on_path or (self.momentum and c.massive)):
                continue
            k, col = c.axis, c.column
            cs, sn, rate = (
                self.tape.input("cos", col),
                self.tape.input("sin", col),
                self.tape.input("dq", col),
            )
            trans = c.trans
            if c.prismatic:  # origin slides along P e_k
                trans = _vadd(trans, _vscale(self.tape.input("q", col), c.axis_parent))
            # Velocities in the child's working axes: R_c^T with R_c = P R_k(theta).
            w_c: Vec
            if c.prismatic:
                w_c = _matTvec(c.rot, w)
            else:
                w_c = _add_on_axis(_rotT(k, cs, sn, _matTvec(c.rot, w)), k, rate)
            v_c: Vec = zero
            if self.momentum:
                v_par = _vadd(v, _cross(w, trans))
                if c.prismatic:
                    v_par = _vadd(v_par, _vscale(rate, c.axis_parent))
                    v_c = _matTvec(c.rot, v_par)
                else:
                    v_c = _rotT(k, cs, sn, _matTvec(c.rot, v_par))
            r_c: Mat | None = None
            p_c: Vec | None = None
            if c.on_path:
                assert r is not None and p is not None
                b = _matmat(r, c.rot)
                r_c = b if c.prismatic else _rot_columns(k, cs, sn, b)
                p_c = _vadd(p, _matvec(r, trans))
            lin_c, ang_c, s_c = self.visit(c, w_c, v_c, r_c, p_c)
            if not self.momentum:
                continue
            # The child's subtree sums into this node's axes and origin.
            if c.prismatic:
                lin_p, ang_p, s_p = _matvec(c.rot, lin_c), _matvec(c.rot, ang_c), _matvec(c.rot, s_c)
            else:
                lin_p = _matvec(c.rot, _rot(k, cs, sn, lin_c))
                ang_p = _matvec(c.rot, _rot(k, cs, sn, ang_c))
                s_p = _matvec(c.rot, _rot(k, cs, sn, s_c))
            lin = _vadd(lin, lin_p)
            ang = _vadd(ang, _vadd(ang_p, _cross(trans, lin_p)))
            s = _vadd(s, _vadd(s_p, _vscale(c.subtree_mass, trans)))
        # The body's own momentum last: its velocities stay live through the children's recursion, but its
        # momentum (more values) does not, which keeps the program's working set small.
        if self.momentum and node.mass > 0.0:
            lin = _vadd(lin, _vadd(_vscale(node.mass, v), _cross(w, node.mass_lever)))
            ang = _vadd(ang, _vadd(_matvec(node.inertia_origin, w), _cross(node.mass_lever, v)))
            s = _vadd(s, node.mass_lever)
        return lin, ang, s


def _add_on_axis(x: Vec, k: int, value: Val) -> Vec:
    out = [x[0], x[1], x[2]]
    out[k] = _add(out[k], value)
    return (out[0], out[1], out[2])


def _rotation_taking_z_to(u: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector ``u`` (u not along +-z is handled by the caller's
    aligned case, but any u works)."""
    u = u / np.linalg.norm(u)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, u)
    x /= np.linalg.norm(x)
    y = np.cross(u, x)
    return np.column_stack([x, y, u])


# ---- stacked 3x3 helpers (elementwise, hence chunk-invariant) ----------------------------------------------


def row_norms(x: F64) -> F64:
    """``np.linalg.norm(x, axis=1)`` for x (n, k) with k < 8, at a fifth of the cost of a reduction along
    the short axis, with the same values: NumPy sums fewer than 8 terms one after the other, as here."""
    if x.shape[1] >= 8:
        return np.asarray(np.linalg.norm(x, axis=1), np.float64)
    sq = x * x
    total = sq[:, 0].copy()
    for j in range(1, x.shape[1]):
        total += sq[:, j]
    return np.sqrt(total)
