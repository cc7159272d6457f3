"""rosbag2 recordings of a simulated trial — MCAP or sqlite3 storage, one file or split — read as one trial.

Each bag holds exactly the messages of the simulator's MCAP (same CDR bytes, same log times), written with
rosbags' rosbag2 writer. ``ros2 bag record --max-bag-size`` splits a recording into ``<name>_0``, ``<name>_1``
… storage files listed in one ``metadata.yaml``; rosbags' writer writes one file, so a split bag is made the
way the recorder makes it: one storage file per consecutive run of messages, every topic's connection in each,
and the metadata of the parts merged.
"""

from __future__ import annotations

import dataclasses
import shutil
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from ruamel.yaml import YAML

from grf_audit.audit import run_audit
from grf_audit.io.reader import read_log
from grf_audit.io.typestore import default_typestore
from grf_audit.robot.config import METADATA_NAME
from grf_audit.types import TrialLog

# name -> (storage plugin, storage files, file compression)
BAGS = {
    "mcap": (StoragePlugin.MCAP, 1, False),
    "mcap_split": (StoragePlugin.MCAP, 3, False),
    "mcap_split_zstd": (StoragePlugin.MCAP, 3, True),
    "db3": (StoragePlugin.SQLITE3, 1, False),
    "db3_split": (StoragePlugin.SQLITE3, 3, False),
}
# The F/T dropout puts a gap (a stream issue) in the trial, so a split that added or hid one would show.
FAULTS = ("ft_right.fz:bias:+120@1.0", "ft_left:dropout@2.0-2.1")


@dataclasses.dataclass(frozen=True)
class Recorded:
    """The messages of an MCAP in file order, and what a rosbag2 connection needs of each topic."""

    messages: list[tuple[str, int, bytes]]  # topic, log time ns, CDR bytes
    types: dict[str, tuple[str, str]]  # topic -> (message type, ros2msg definition)


def _recorded(mcap: Path) -> Recorded:
    messages = []
    types = {}
    with open(mcap, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "ros2msg"
            types[channel.topic] = (schema.name, schema.data.decode())
            messages.append((channel.topic, msg.log_time, msg.data))
    return Recorded(messages, types)


def write_rosbag2(rec: Recorded, bag: Path, storage: StoragePlugin, parts: int, zstd_files: bool) -> None:
    """``rec`` as the rosbag2 directory ``bag`` with ``parts`` storage files ``<bag name>_<k>.<ext>``."""
    store = default_typestore()
    yaml = YAML(typ="safe")
    work = bag.parent / f".{bag.name}.parts"
    bounds = np.linspace(0, len(rec.messages), parts + 1).astype(int)
    infos = []
    bag.mkdir()
    for k in range(parts):
        part = work / f"{bag.name}_{k}"  # the writer names its storage file after its directory
        w = Writer(part, version=9, storage_plugin=storage)
        if zstd_files:
            w.set_compression(CompressionMode.FILE, CompressionFormat.ZSTD)
        with w:
            conns = {
                topic: w.add_connection(topic, typ, msgdef=text, rihs01=store.hash_rihs01(typ))
                for topic, (typ, text) in rec.types.items()
            }
            for topic, t_ns, data in rec.messages[bounds[k] : bounds[k + 1]]:
                w.write(conns[topic], t_ns, data)
        info = yaml.load((part / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        for name in info["relative_file_paths"]:
            (part / name).rename(bag / name)
        infos.append(info)
    shutil.rmtree(work)
    merged = dict(infos[0])
    start = min(i["starting_time"]["nanoseconds_since_epoch"] for i in infos)
    end = max(i["starting_time"]["nanoseconds_since_epoch"] + i["duration"]["nanoseconds"] for i in infos)
    counts: dict[str, int] = {}
    for i in infos:
        for t in i["topics_with_message_count"]:
            counts[t["topic_metadata"]["name"]] = (
                counts.get(t["topic_metadata"]["name"], 0) + t["message_count"]
            )
    merged["relative_file_paths"] = [p for i in infos for p in i["relative_file_paths"]]
    merged["files"] = [f for i in infos for f in i["files"]]
    merged["starting_time"] = {"nanoseconds_since_epoch": start}
    merged["duration"] = {"nanoseconds": end - start}
    merged["message_count"] = sum(i["message_count"] for i in infos)
    merged["topics_with_message_count"] = [
        {**t, "message_count": counts[t["topic_metadata"]["name"]]}
        for t in infos[0]["topics_with_message_count"]
    ]
    out = StringIO()
    yaml.dump({"rosbag2_bagfile_information": merged}, out)
    (bag / "metadata.yaml").write_text(out.getvalue())


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A short faulty simulated trial, its robot configuration as files, and its rosbag2 copies."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    d = tmp_path_factory.mktemp("bags")
    mcap = d / "walk.mcap"
    simulate_trial(mcap, duration_s=3.0, seed=21, faults=[parse_fault(f) for f in FAULTS])
    with open(mcap, "rb") as f:
        robot = {m.name: m.metadata for m in make_reader(f).iter_metadata()}[METADATA_NAME]
    (d / "robot.urdf").write_text(robot["urdf"])
    (d / "robot.json").write_text(robot["config"])
    rec = _recorded(mcap)
    bags = {}
    for name, (storage, parts, zstd_files) in BAGS.items():
        bags[name] = d / name
        write_rosbag2(rec, bags[name], storage, parts, zstd_files)
    return {"mcap": mcap, "bags": bags, "robot": d / "robot.json", "urdf": d / "robot.urdf", "dir": d}


def _assert_same(a: Any, b: Any, where: str) -> None:
    """Equal values; arrays equal bit for bit (dtype, shape and bytes, so NaN payloads count)."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert (a.dtype, a.shape) == (b.dtype, b.shape), where
        assert np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes(), where
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            _assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{k}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _streams(log: TrialLog) -> dict[str, Any]:
    """Everything read from the log but its path and its MCAP metadata records (a bag has none)."""
    return {
        f.name: getattr(log, f.name) for f in dataclasses.fields(log) if f.name not in ("path", "metadata")
    }


def test_bags_are_what_they_claim(trial: dict[str, Any]) -> None:
    """The layouts under test really are split, and really of their storage (else the reads prove little)."""
    for name, (storage, parts, zstd_files) in BAGS.items():
        bag = trial["bags"][name]
        meta = YAML(typ="safe").load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        ext = {StoragePlugin.MCAP: ".mcap", StoragePlugin.SQLITE3: ".db3"}[storage]
        files = sorted(p.name for p in bag.iterdir() if p.name != "metadata.yaml")
        assert files == [f"{name}_{k}{ext}{'.zstd' if zstd_files else ''}" for k in range(parts)]
        assert meta["relative_file_paths"] == files and len(meta["files"]) == parts
        assert meta["compression_mode"] == ("file" if zstd_files else "")


@pytest.mark.parametrize("name", sorted(BAGS))
def test_rosbag2_reads_as_the_mcap(trial: dict[str, Any], name: str) -> None:
    ref = read_log(trial["mcap"])
    log = read_log(trial["bags"][name])
    assert (
        ref.imu is not None and ref.joints is not None and len(ref.wrenches) == 2 and len(ref.pressures) == 2
    )
    assert any(i.kind == "gap" and i.topic == "/ft/left" for i in ref.issues)  # the dropout
    _assert_same(_streams(log), _streams(ref), name)
    # Header stamps or log times: either clock reads the same from the bag.
    _assert_same(
        _streams(read_log(trial["bags"][name], stamps="log_time")),
        _streams(read_log(trial["mcap"], stamps="log_time")),
        name,
    )


@pytest.fixture(scope="module")
def mcap_report(trial: dict[str, Any]) -> dict[str, Any]:
    """The audit of the simulator's own MCAP (robot configuration from its metadata record)."""
    return run_audit(trial["mcap"], trial["dir"] / "audit_mcap").report


@pytest.mark.parametrize("name", ["mcap_split", "db3_split"])
def test_audit_of_a_split_bag_finds_the_same(
    trial: dict[str, Any], mcap_report: dict[str, Any], name: str
) -> None:
    ref = mcap_report
    got = run_audit(
        trial["bags"][name], trial["dir"] / f"audit_{name}", robot_config=trial["robot"], urdf=trial["urdf"]
    ).report
    by_sensor = {s["sensor"]: s for s in ref["sensors"]}
    assert by_sensor["ft_right"]["status"] == "faulty"
    assert any(f["channel"] == "fz" and f["type"] == "bias" for f in by_sensor["ft_right"]["findings"])
    assert any(i["kind"] == "gap" for i in ref["stream_issues"])
    for key in ("sensors", "stream_issues", "calibration", "model", "estimator", "verdict"):
        assert got[key] == ref[key], key
    assert (got["log"]["start_ns"], got["log"]["end_ns"]) == (ref["log"]["start_ns"], ref["log"]["end_ns"])
