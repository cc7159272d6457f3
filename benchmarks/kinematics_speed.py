"""Speed of the whole-body kinematics stage: the former per-frame Pinocchio loop against tree_kinematics.

    python benchmarks/kinematics_speed.py [--frames 100000] [--robot suralp|talos|icub] [--loop-frames N]

Both compute what ``compute_kinematics`` needs on the same frames (a 1 kHz motion: every joint on its own
sinusoid, the base tumbling): CoM, centroidal angular momentum, the IMU pose (with its mount), the soles' and
F/T frames' poses and the F/T frames' angular velocities. The loop is the one ``compute_kinematics`` ran
before (``computeCentroidalMomentum`` + ``updateFramePlacements`` + ``getFrameVelocity`` per frame), on the
first ``--loop-frames`` frames (default: all); tree_kinematics runs on all frames, best of 3. The deviation is
the largest absolute difference over every output on the loop's frames. TALOS needs example-robot-data; iCub
its URDF under ../shared. One core (BLAS threads pinned to 1 before NumPy loads, although neither path uses
BLAS).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib.metadata  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from grf_audit.robot import suralp  # noqa: E402
from grf_audit.robot.config import RobotConfig, load_config_file, parse_config  # noqa: E402
from grf_audit.robot.model import RobotModel, frame_id  # noqa: E402
from grf_audit.robot.tree_kinematics import TreeKinematics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def _config(robot: str) -> RobotConfig:
    if robot == "suralp":
        return parse_config(suralp.config_document(), suralp.urdf(), "suralp")
    if robot == "talos":
        dist = importlib.metadata.distribution("example-robot-data")
        urdf = dist.locate_file(
            "cmeel.prefix/share/example-robot-data/robots/talos_data/robots/talos_reduced.urdf"
        )
        return load_config_file(REPO / "sample_logs" / "robots" / "talos.json", urdf=Path(str(urdf)))
    return load_config_file(
        REPO / "sample_logs" / "robots" / "icub.json",
        urdf=REPO.parent / "shared" / "real_logs" / "icub" / "iCubGenova04.urdf",
    )


def _motion(model: pin.Model, n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    nj = model.njoints - 2
    t = np.arange(n) * 1e-3
    w = 2 * np.pi * rng.uniform(0.3, 1.5, nj)
    ph = rng.uniform(0, 2 * np.pi, nj)
    q = 0.4 * np.sin(w * t[:, None] + ph)
    dq = 0.4 * w * np.cos(w * t[:, None] + ph)
    rate = np.array([0.3, -0.2, 0.5])
    r_base = Rotation.from_rotvec(np.outer(t, rate) + [0.05, -0.08, 0.0]).as_matrix()
    w_base = np.einsum("nji,j->ni", r_base, rate) + 0.01 * rng.normal(size=(n, 3))
    return q, dq, w_base, r_base


def _frames(model: pin.Model, cfg: RobotConfig) -> tuple[dict[str, int], pin.SE3]:
    src = cfg.source
    frames = {"imu": frame_id(model, cfg.imu.link, "imu.link", src)}
    frames |= {f"sole/{f}": frame_id(model, fc.sole_frame, "sole", src) for f, fc in cfg.feet.items()}
    frames |= {f"ft/{s.name}": frame_id(model, s.frame, "ft", src) for s in cfg.ft_sensors}
    mount = pin.SE3(Rotation.from_euler("xyz", cfg.imu.rpy_link).as_matrix(), np.array(cfg.imu.xyz_link))
    return frames, mount


def _pinocchio_loop(model: pin.Model, frames: dict[str, int], mount: pin.SE3, q, dq, w, r) -> dict:
    """The loop compute_kinematics ran per frame before tree_kinematics."""
    data = model.createData()
    n = q.shape[0]
    out = {"com": np.empty((n, 3)), "h": np.empty((n, 3))}
    for key in frames:
        out[f"pos {key}"] = np.empty((n, 3))
        out[f"rot {key}"] = np.empty((n, 3, 3))
        if key.startswith("ft/"):
            out[f"w {key}"] = np.empty((n, 3))
    quat = Rotation.from_matrix(r).as_quat()
    qq = pin.neutral(model)
    v = np.zeros(model.nv)
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    for k in range(n):
        qq[3:7] = quat[k]
        qq[7:] = q[k]
        v[3:6] = w[k]
        v[6:] = dq[k]
        pin.computeCentroidalMomentum(model, data, qq, v)
        pin.updateFramePlacements(model, data)
        out["com"][k] = data.com[0]
        out["h"][k] = data.hg.angular
        for key, fid in frames.items():
            m = data.oMf[fid] * mount if key == "imu" else data.oMf[fid]
            out[f"pos {key}"][k] = m.translation
            out[f"rot {key}"][k] = m.rotation
            if key.startswith("ft/"):
                out[f"w {key}"][k] = pin.getFrameVelocity(model, data, fid, lwa).angular
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--robot", choices=("suralp", "talos", "icub"), default="suralp")
    ap.add_argument(
        "--loop-frames", type=int, default=None, help="frames for the Pinocchio loop (default all)"
    )
    args = ap.parse_args()

    cfg = _config(args.robot)
    model = RobotModel.from_config(cfg).model
    frames, mount = _frames(model, cfg)
    q, dq, w, r = _motion(model, args.frames)
    n_loop = min(args.loop_frames or args.frames, args.frames)
    print(
        f"{args.robot}: {model.njoints - 2} joints, {len(frames)} frames of interest, {args.frames} samples"
    )

    t0 = time.perf_counter()
    spec = {k: (fid, mount) if k == "imu" else fid for k, fid in frames.items()}
    tree = TreeKinematics(model, spec, angular_velocity=[k for k in frames if k.startswith("ft/")])
    tree.compute(q[:1], dq[:1], w[:1], r[:1])  # traces the program once
    t_build = time.perf_counter() - t0
    t_tree = np.inf
    for _ in range(3):  # best of 3: the machine may be shared
        t0 = time.perf_counter()
        res = tree.compute(q, dq, w, r)
        t_tree = min(t_tree, time.perf_counter() - t0)

    t0 = time.perf_counter()
    ref = _pinocchio_loop(model, frames, mount, q[:n_loop], dq[:n_loop], w[:n_loop], r[:n_loop])
    t_loop = time.perf_counter() - t0

    got = {"com": res.com, "h": res.angular_momentum}
    for key in frames:
        got[f"pos {key}"] = res.position[key]
        got[f"rot {key}"] = res.rotation[key]
    for key in tree.velocity_names:
        got[f"w {key}"] = res.angular_velocity[key]
    dev = {key: float(np.max(np.abs(got[key][:n_loop] - value))) for key, value in ref.items()}
    worst = max(dev, key=dev.__getitem__)

    fps_loop, fps_tree = n_loop / t_loop, args.frames / t_tree
    print(f"pinocchio per-frame loop: {fps_loop:12,.0f} frames/s  ({n_loop} frames in {t_loop:.2f} s)")
    print(f"tree_kinematics (NumPy):  {fps_tree:12,.0f} frames/s  ({args.frames} frames in {t_tree:.3f} s)")
    print(f"speed-up {fps_tree / fps_loop:.1f}x; model compilation {t_build * 1e3:.0f} ms (once per trial)")
    print(f"600,000 frames (10 min at 1 kHz): {6e5 / fps_tree:.2f} s")
    print(f"max deviation from Pinocchio: {dev[worst]:.2e} ({worst})")


if __name__ == "__main__":
    main()
