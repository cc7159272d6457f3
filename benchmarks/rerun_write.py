"""Time to write the Rerun recording of a long trial, as ``grf-audit audit`` writes it.

    python benchmarks/rerun_write.py [--minutes 10 60] [--series-rate HZ] [--rate-3d 50]
                                     [--log sample_logs/walk_ft_right_bias.mcap]

The sample trial (10.6 s at 1 kHz) is audited once; the exact inputs the pipeline hands to
``grf_audit.viz.write_recording`` (every series, gait phases, findings, the 3-D scene with the URDF robot) are
captured and tiled to each ``--minutes`` of 1 kHz frames, then written to a ``.rrd`` file. Printed per trial:
the Scalars entities the series become, the rows per entity (every frame, or the min/max envelope of a long
trial: automatic unless ``--series-rate``), the time of the whole write, of the time series alone and of the
3-D scene alone (decimated to ``--rate-3d`` Hz), and the file size. An hour needs ~7 GB of RAM for the tiled
inputs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")

import numpy as np  # noqa: E402

from grf_audit import viz  # noqa: E402
from grf_audit.pipeline import run_audit  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def capture(log: Path, out_dir: Path) -> dict[str, Any]:
    """Run the audit, keeping the arguments of its one write_recording call."""
    captured: dict[str, Any] = {}
    real = viz.write_recording

    def keep(target: viz.RerunTarget, **kwargs: Any) -> None:
        captured.update(kwargs)
        real(target, **kwargs)

    viz.write_recording = keep  # the pipeline imports it from the module at call time
    try:
        run_audit(log, out_dir)
    finally:
        viz.write_recording = real
    return captured


def tile(kwargs: dict[str, Any], n_out: int) -> dict[str, Any]:
    """The same trial repeated to ``n_out`` frames on a continued clock."""
    t = np.asarray(kwargs["t_ns"], dtype=np.int64)
    n = t.size
    reps = -(-n_out // n)
    period = int(t[-1] - t[0]) + int(np.median(np.diff(t)))
    t_out = (t[None, :] + period * np.arange(reps)[:, None]).reshape(-1)[:n_out]

    def rows(a: Any) -> Any:
        a = np.asarray(a)
        return np.resize(a, (n_out, *a.shape[1:])) if a.ndim and a.shape[0] == n else a

    def per_key(d: Any) -> Any:
        return {k: rows(v) for k, v in d.items()}

    robot = kwargs["robot"]
    if robot is not None:
        robot = replace(
            robot,
            sole_position_world=per_key(robot.sole_position_world),
            sole_rotation_world=per_key(robot.sole_rotation_world),
            com_world=rows(robot.com_world),
            point_force_estimated=per_key(robot.point_force_estimated),
            point_force_measured=per_key(robot.point_force_measured),
            cop_estimated_sole=per_key(robot.cop_estimated_sole),
            cop_measured_sole=per_key(robot.cop_measured_sole),
            base_position_world=rows(robot.base_position_world),
            base_rotation_world=rows(robot.base_rotation_world),
            joint_positions=per_key(robot.joint_positions),
            friction_active=per_key(robot.friction_active),
            force_estimated_sole=per_key(robot.force_estimated_sole),
        )
    return {
        **kwargs,
        "t_ns": t_out,
        "series": [replace(s, values=rows(s.values)) for s in kwargs["series"]],
        "phases": rows(kwargs["phases"]),
        "robot": robot,
    }


def timed_write(kwargs: dict[str, Any], path: Path, series_rate_hz: float | None) -> dict[str, float]:
    """Time of the whole write, of the series alone and of the 3-D scene alone (each measured: on a shared
    machine a difference of two runs can come out negative); size of the whole file."""
    result: dict[str, float] = {}
    parts = (("total_s", {}), ("series_s", {"robot": None}), ("scene_s", {"series": []}))
    for key, change in parts:
        started = time.perf_counter()
        viz.write_recording(
            viz.RerunTarget(save_path=path, series_rate_hz=series_rate_hz), **{**kwargs, **change}
        )
        result[key] = time.perf_counter() - started
        if key == "total_s":
            result["size_mb"] = path.stat().st_size / 1e6
        path.unlink()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[10.0, 60.0])
    parser.add_argument(
        "--series-rate", type=float, default=None, help="rows per second (default: automatic)"
    )
    parser.add_argument("--log", type=Path, default=REPO / "sample_logs" / "walk_ft_right_bias.mcap")
    parser.add_argument("--rate-3d", type=float, default=50.0, help="frames per second of the 3-D scene")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="grf_audit_bench_") as tmp:
        tmp_path = Path(tmp)
        base = capture(args.log, tmp_path / "audit")
        if base["robot"] is not None:
            base["robot"] = replace(base["robot"], rate_hz=args.rate_3d)
        rows = []
        trials = [("sample trial", base)] + [(f"{m:g} min", round(m * 60 * 1000)) for m in args.minutes]
        for label, trial in trials:
            kwargs = trial if isinstance(trial, dict) else tile(base, trial)
            t = kwargs["t_ns"]
            bins = viz.series_bin_frames(t, args.series_rate)
            n_rows = t.size if bins == 1 else int(viz._envelope_rows(t, bins)[0].size)
            result = timed_write(kwargs, tmp_path / "bench.rrd", args.series_rate)
            rows.append(
                (
                    label,
                    t.size,
                    len(kwargs["series"]),
                    len(viz.plot_entities(kwargs["series"])),
                    n_rows,
                    result,
                )
            )
            del kwargs, trial
    rate = "automatic" if args.series_rate is None else f"{args.series_rate:g} Hz"
    print(
        f"Rerun recording write (rerun-sdk {viz.rr.__version__}; series rate {rate}; "
        f"3-D scene at {args.rate_3d:g} Hz)"
    )
    header = (
        f"{'trial':<14}{'frames':>9}{'series':>8}{'entities':>10}{'rows/entity':>13}"
        f"{'total s':>9}{'series s':>10}{'3-D s':>8}{'MB':>8}"
    )
    print(header)
    print("-" * len(header))
    for label, n, n_series, n_entities, n_rows, r in rows:
        print(
            f"{label:<14}{n:>9}{n_series:>8}{n_entities:>10}{n_rows:>13}{r['total_s']:>9.2f}"
            f"{r['series_s']:>10.2f}{r['scene_s']:>8.2f}{r['size_mb']:>8.0f}"
        )


if __name__ == "__main__":
    main()
