"""Fuzz the log readers with mutated real files: every outcome must be a TrialLog or an InputError.

Seeds: the bundled sample trials (their first 0.3 s rewritten, so that a case reads in milliseconds), the
real iCub recording and the format fixtures of ../shared (ROS 1 bags plain/bz2/lz4, a rosbag2 sqlite3
directory, a foreign MCAP writer's file), plus small MCAP files of the ``mcap`` library's writer (lz4, no
compression, no index) and the short sample as rosbags' converter writes a ROS 1 bag. Mutations: bit flips,
random bytes, truncation, zeroed or 0xff ranges, deleted or duplicated ranges, huge values written over 4-
or 8-byte fields (lengths, offsets, counts) and flips aimed inside compressed chunks. Each case runs
``read_log`` (with and without the robot configuration) and ``list_topics``.

    python benchmarks/fuzz_readers.py --cases 5000 [--seed 0]

prints a table of outcomes per seed and exits 1 if any case raised anything but InputError.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from grf_audit.errors import InputError
from grf_audit.io.mcap_writer import (
    imu_channel,
    joint_channel,
    pressure_channel,
    robot_metadata,
    wrench_channel,
    write_mcap,
)
from grf_audit.io.reader import list_topics, read_log
from grf_audit.robot import suralp
from grf_audit.robot.config import RobotConfig, parse_config

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
FIXTURES = SHARED / "fixtures" / "formats"


@dataclass(frozen=True)
class Seed:
    name: str
    path: Path  # a file, or a rosbag2 directory (its storage file is what gets mutated)
    config: RobotConfig | None = None


@dataclass(frozen=True)
class Failure:
    seed: str
    mutation: str
    error: str
    trace: str


def _short_sample(src: Path, dest: Path, seconds: float) -> Path:
    """The first ``seconds`` of a bundled trial, written again with our writer (same layout, fewer chunks)."""
    log = read_log(src)
    end = log.start_ns + int(seconds * 1e9)

    def cut(t):
        return t <= end

    chans = []
    imu = log.imu
    assert imu is not None and log.joints is not None
    k = cut(imu.t_ns)
    chans.append(
        imu_channel(
            type(imu)(
                imu.topic,
                imu.frame_id,
                imu.t_ns[k],
                imu.angular_velocity_imu[k],
                imu.specific_force_imu[k],
                None if imu.orientation_xyzw is None else imu.orientation_xyzw[k],
            ),
            (1e-4,) * 3,
            (1e-4,) * 3,
            (1e-3,) * 3,
        )
    )
    j = log.joints
    k = cut(j.t_ns)
    chans.append(
        joint_channel(
            type(j)(j.topic, j.names, j.t_ns[k], j.position[k], None if j.velocity is None else j.velocity[k])
        )
    )
    for w in log.wrenches.values():
        k = cut(w.t_ns)
        chans.append(
            wrench_channel(type(w)(w.topic, w.frame_id, w.t_ns[k], w.force_sensor[k], w.torque_sensor[k]))
        )
    for p in log.pressures.values():
        k = cut(p.t_ns)
        chans.append(
            pressure_channel(type(p)(p.topic, p.frame_id, p.point_names, p.t_ns[k], p.normal_force[k]))
        )
    write_mcap(dest, chans, log.metadata or robot_metadata(), chunk_size=64 * 1024)
    return dest


def _library_mcaps(src: Path, work: Path) -> list[Path]:
    """The short sample re-written by the ``mcap`` library's writer: lz4 chunks, no compression, no index."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, IndexType, Writer

    out = []
    variants = {
        "lib_lz4": {"compression": CompressionType.LZ4},
        "lib_plain": {"compression": CompressionType.NONE},
        "lib_noindex": {"compression": CompressionType.ZSTD, "index_types": IndexType.NONE},
    }
    for name, kw in variants.items():
        dest = work / f"{name}.mcap"
        with open(src, "rb") as f, open(dest, "wb") as g:
            reader = make_reader(f)
            w = Writer(g, chunk_size=16 * 1024, **kw)  # type: ignore[arg-type]
            w.start("ros2", "fuzz")
            schema_ids: dict[int, int] = {}
            chan_ids: dict[int, int] = {}
            for schema, channel, message in reader.iter_messages():
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in chan_ids:
                    chan_ids[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0)
                    )
                w.add_message(chan_ids[channel.id], message.log_time, message.data, message.publish_time)
            w.finish()
        out.append(dest)
    return out


def _ros1_copy(src: Path, dest: Path) -> Path:
    """The short sample as rosbags' converter writes it as a ROS 1 bag (Noetic definitions, lz4 chunks)."""
    from rosbags.convert.commands import command

    with contextlib.redirect_stdout(io.StringIO()):  # it reports the types it copies
        command(srcs=[src], dst=dest, dst_typestore="ros1_noetic", compress="lz4")
    return dest


def seeds(work: Path) -> list[Seed]:
    config = parse_config(suralp.config_document(), suralp.urdf(), "suralp (fuzz)")
    out: list[Seed] = []
    for name in ("walk_healthy", "walk_ft_right_bias"):
        src = REPO / "sample_logs" / f"{name}.mcap"
        if src.exists():
            out.append(Seed(name, _short_sample(src, work / f"{name}_0.3s.mcap", 0.3), config))
    if out:
        out += [Seed(p.stem, p, config) for p in _library_mcaps(out[0].path, work)]
        out.append(Seed("ros1_converted", _ros1_copy(out[0].path, work / "ros1_converted.bag"), config))
    icub = SHARED / "real_logs" / "icub" / "icub_walk_12s.mcap"
    if icub.exists():
        out.append(Seed("icub", icub))
    for name in (
        "evo_tf_example.bag",
        "evo_tf_example_ros2",
        "evo_nav2_turtlebot.mcap",
        "rosbagjs_example-lz4.bag",
        "rosbagjs_example-bz2.bag",
        "rosbagjs_example-unsorted-chunks.bag",
        "rosbagjs_no-messages.bag",
    ):
        if (FIXTURES / name).exists():
            out.append(Seed(name, FIXTURES / name))
    return out


def mutate(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    """One random mutation of ``data`` and its description."""
    b = bytearray(data)
    n = len(b)
    kind = int(rng.integers(9))
    if n == 0:
        return bytes(rng.integers(0, 256, 16, dtype=np.uint8)), "random 16 bytes"
    at = int(rng.integers(n))
    if kind == 0:
        k = int(rng.integers(1, 9))
        for pos in rng.integers(0, n, k).tolist():
            b[pos] ^= 1 << int(rng.integers(8))
        return bytes(b), f"{k} bit flips"
    if kind == 1:
        k = int(rng.integers(1, 17))
        b[at : at + k] = bytes(rng.integers(0, 256, len(b[at : at + k]), dtype=np.uint8))
        return bytes(b), f"random bytes at {at}"
    if kind == 2:
        return bytes(b[:at]), f"truncated at {at}"
    if kind == 3:
        k = int(rng.integers(1, 257))
        b[at : at + k] = (b"\x00" if rng.random() < 0.5 else b"\xff") * len(b[at : at + k])
        return bytes(b), f"{k} bytes blanked at {at}"
    if kind == 4:
        k = int(rng.integers(1, 513))
        del b[at : at + k]
        return bytes(b), f"{k} bytes deleted at {at}"
    if kind == 5:
        k = int(rng.integers(1, 513))
        b[at:at] = b[at : at + k]
        return bytes(b), f"{k} bytes duplicated at {at}"
    if kind == 6:
        width = 8 if rng.random() < 0.5 else 4
        val = int(rng.choice([0, 1, 2**31 - 1, 2**32 - 1, 2**62, 2**64 - 1]))
        b[at : at + width] = (val % (1 << (8 * width))).to_bytes(width, "little")[: len(b[at : at + width])]
        return bytes(b), f"{width}-byte field at {at} set to {val}"
    # Aimed inside a compressed chunk (MCAP zstd/lz4) or a bz2/lz4 ROS 1 chunk.
    for marker in (b"zstd", b"lz4", b"compression=bz2", b"compression=lz4"):
        hits = [i for i in range(min(n, 2_000_000)) if b.startswith(marker, i)][:50] if marker in b else []
        if hits:
            start = int(rng.choice(hits)) + len(marker) + int(rng.integers(0, 4096))
            if start < n:
                b[start] ^= 1 << int(rng.integers(8))
                return bytes(b), f"bit flip in a chunk at {start}"
    b[at] ^= 0xFF
    return bytes(b), f"byte inverted at {at}"


def run_case(path: Path, config: RobotConfig | None) -> str:
    """Outcome: "ok" or "InputError"; anything else propagates."""
    outcome = "ok"
    for cfg in (None, config) if config is not None else (None,):
        try:
            read_log(path, cfg)
        except InputError:
            outcome = "InputError"
    try:
        list_topics(path)
    except InputError:
        outcome = "InputError"
    return outcome


def fuzz(
    cases: int, seed: int = 0, log_every: int = 0, only: set[str] | None = None
) -> tuple[dict[str, Counter], list[Failure], float]:
    """Run ``cases`` mutated cases spread over the seeds (those named in ``only``, when given); outcome counts
    per seed, failures, seconds."""
    rng = np.random.default_rng(seed)
    failures: list[Failure] = []
    counts: dict[str, Counter] = {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="grf_fuzz-") as tmp:
        work = Path(tmp)
        all_seeds = [s for s in seeds(work) if only is None or s.name in only]
        if not all_seeds:
            raise SystemExit("no seed files found")
        blobs = {}
        for s in all_seeds:
            target = s.path
            if s.path.is_dir():
                target = next(s.path.glob("*.db3"), None) or next(s.path.glob("*.mcap"))
            blobs[s.name] = target.read_bytes()
        for i in range(cases):
            s = all_seeds[i % len(all_seeds)]
            data, what = mutate(blobs[s.name], rng)
            case_dir = work / f"case{i % 2}"
            shutil.rmtree(case_dir, ignore_errors=True)
            case_dir.mkdir()
            if s.path.is_dir():
                bag = case_dir / s.path.name
                shutil.copytree(s.path, bag)
                storage = next(bag.glob("*.db3"), None) or next(bag.glob("*.mcap"))
                if rng.random() < 0.2:  # sometimes the metadata instead of the storage
                    meta = bag / "metadata.yaml"
                    mdata, what = mutate(meta.read_bytes(), rng)
                    meta.write_bytes(mdata)
                    what = "metadata.yaml: " + what
                else:
                    storage.write_bytes(data)
                path = bag
            else:
                path = case_dir / s.path.name
                path.write_bytes(data)
            c = counts.setdefault(s.name, Counter())
            try:
                c[run_case(path, s.config)] += 1
            except Exception as err:  # noqa: BLE001 - what the fuzzer exists to catch
                c["UNCAUGHT"] += 1
                failures.append(
                    Failure(s.name, what, f"{type(err).__name__}: {err}"[:300], traceback.format_exc())
                )
            if log_every and (i + 1) % log_every == 0:
                print(f"  {i + 1} cases, {len(failures)} uncaught", file=sys.stderr)
    return counts, failures, time.perf_counter() - started


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the failures (with tracebacks) here")
    args = ap.parse_args()
    counts, failures, seconds = fuzz(args.cases, args.seed, log_every=500)
    print(f"{'seed file':40s} {'cases':>6s} {'read ok':>8s} {'InputError':>10s} {'uncaught':>8s}")
    for name, c in counts.items():
        total = sum(c.values())
        print(f"{name:40s} {total:6d} {c['ok']:8d} {c['InputError']:10d} {c['UNCAUGHT']:8d}")
    print(
        f"{args.cases} cases in {seconds:.1f} s ({args.cases / seconds:.0f} cases/s); {len(failures)} uncaught"
    )
    for f in failures[:10]:
        print(f"  {f.seed}: {f.mutation}: {f.error}")
    if args.json:
        args.json.write_text(json.dumps([f.__dict__ for f in failures], indent=1))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
