"""Time to write the Rerun recording of a long trial, as ``grf-audit audit`` writes it.

    python benchmarks/rerun_write.py [--minutes 10 60] [--series-rate HZ] [--rate-3d 50]
                                     [--log sample_logs/walk_ft_right_bias.mcap]

The sample trial (10.6 s at 1 kHz) is audited once; the exact inputs the pipeline hands to
``grf_audit.viz.rerun.write_recording`` (every series, gait phases, findings, the 3-D scene with the URDF robot) are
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
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")

import numpy as np  # noqa: E402

from grf_audit.audit import run_audit  # noqa: E402
from grf_audit.viz import rerun as viz  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def capture(log: Path, out_dir: Path) -> dict[str, Any]:
    """Run the audit (its recording written in this process), keeping what it sends to the recording: the
    plots' series (read back in full once the trial is done), the 3-D scene's blocks joined, the phases, the
    findings and the summary, as ``write_recording``'s arguments."""
    captured: dict[str, Any] = {"scenes": [], "scene_t": []}
    real = viz.RecordingWriter

    class Keep(real):  # type: ignore[misc, valid-type]
        def __init__(self, target: viz.RerunTarget, **kwargs: Any) -> None:
            super().__init__(target, **kwargs)
            captured.update(kwargs)

        def send_robot(self, robot: viz.RobotScene, t_ns: Any, *, decimated: bool = True) -> None:
            super().send_robot(robot, t_ns, decimated=decimated)
            captured["scenes"].append(robot)
            captured["scene_t"].append(np.asarray(t_ns))

        def send_phases(self, phases: Any) -> None:
            super().send_phases(phases)
            captured["phases"] = np.asarray(phases)

        def send_conclusion(self, findings: Any, summary_markdown: str) -> None:
            super().send_conclusion(findings, summary_markdown)
            captured.update(findings=list(findings), summary_markdown=summary_markdown)
            # Every value while the audit's column store still exists.
            captured["series"] = [replace(s, values=np.asarray(s.values)) for s in captured["series"]]

    viz.RecordingWriter = Keep  # the audit's writer looks it up in the module when it opens the recording
    os.environ["GRF_AUDIT_PARALLEL"] = "0"  # ... in this process
    try:
        run_audit(log, out_dir)
    finally:
        viz.RecordingWriter = real
        del os.environ["GRF_AUDIT_PARALLEL"]
    scenes, scene_t = captured.pop("scenes"), captured.pop("scene_t")
    captured["robot"] = _join(scenes, [t.size for t in scene_t]) if scenes else None
    captured["robot_t_ns"] = np.concatenate(scene_t) if scenes else None
    return captured


def _join(scenes: list[viz.RobotScene], sizes: list[int]) -> viz.RobotScene:
    """Blocks of one scene as one (per-frame arrays joined; the rest, e.g. contact points, from the first)."""

    def join(values: list[Any]) -> Any:
        if isinstance(values[0], dict):
            return {k: join([v[k] for v in values]) for k in values[0]}
        if isinstance(values[0], np.ndarray) and all(
            v.shape[:1] == (m,) for v, m in zip(values, sizes, strict=True)
        ):
            return np.concatenate(values)
        return values[0]

    first = scenes[0]
    return replace(first, **{f.name: join([getattr(s, f.name) for s in scenes]) for f in fields(first)})


def tile(kwargs: dict[str, Any], n_out: int) -> dict[str, Any]:
    """The same trial repeated to ``n_out`` frames on a continued clock (the 3-D scene, on its own decimated
    clock, repeated as many times)."""
    t = np.asarray(kwargs["t_ns"], dtype=np.int64)
    n = t.size
    reps = -(-n_out // n)
    period = int(t[-1] - t[0]) + int(np.median(np.diff(t)))

    def repeat_clock(times: Any, m_out: int) -> np.ndarray:
        times = np.asarray(times, dtype=np.int64)
        return (times[None, :] + period * np.arange(reps)[:, None]).reshape(-1)[:m_out]

    def tiler(m: int, m_out: int) -> Any:
        def rows(a: Any) -> Any:
            if isinstance(a, dict):
                return {k: rows(v) for k, v in a.items()}
            if isinstance(a, np.ndarray) and a.ndim and a.shape[0] == m:
                return np.resize(a, (m_out, *a.shape[1:]))
            return a

        return rows

    rows = tiler(n, n_out)
    out = {
        **kwargs,
        "t_ns": repeat_clock(t, n_out),
        "series": [replace(s, values=rows(np.asarray(s.values))) for s in kwargs["series"]],
        "phases": rows(kwargs["phases"]),
    }
    robot = kwargs["robot"]
    if robot is not None:
        m = int(np.asarray(kwargs["robot_t_ns"]).size)
        m_out = -(-m * n_out // n)
        scene_rows = tiler(m, m_out)
        keep = {"contact_points_sole"}  # per contact point, not per frame
        out["robot"] = replace(
            robot,
            **{f.name: scene_rows(getattr(robot, f.name)) for f in fields(robot) if f.name not in keep},
        )
        out["robot_t_ns"] = repeat_clock(kwargs["robot_t_ns"], m_out)
    return out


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
            n_rows = t.size if bins == 1 else int(viz.envelope_rows(t, bins)[0].size)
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
