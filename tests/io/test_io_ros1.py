"""ROS 1 bags as a ROS 1 robot records them, and rosbag2 sqlite3 copies, read right.

A ROS 1 bag carries ROS 1 definitions: std_msgs/Header has ``uint32 seq``, ``time`` is its own type, and
the serialisation has no alignment and no CDR header. Every value our decoder reads from a bag is compared
with rosbags' ``deserialize`` of the same message (``deserialize_ros1`` with the bag's own definitions):
bags written by rosbags with its ROS 1 Noetic typestore, bags of rosbags' converter (``rosbags-convert
--dst-typestore ros1_noetic``) from a simulated trial and from the bundled samples, and every bag fixture
of ../shared (skipped where absent). A converted trial reads and audits as its MCAP.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import grf_audit_schemas
import numpy as np
import pandas as pd
import pytest
from conftest import SAMPLES, shared_path
from grf_audit_cli.main import main as cli_main
from rosbags.convert.commands import command as rosbags_convert
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Nodetype
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore
from test_bag_formats import _assert_same, _streams

from grf_audit.errors import InputError
from grf_audit.io import ros1_bag
from grf_audit.io.decode import ChannelDecoder
from grf_audit.io.reader import read_log
from grf_audit.io.typestore import FOOT_PRESSURE, IMU, JOINT_STATE, WRENCH_STAMPED

ROS1_FIXTURES = [
    "evo_tf_example.bag",
    "rosbagjs_example.bag",
    "rosbagjs_example-bz2.bag",
    "rosbagjs_example-lz4.bag",
    "rosbagjs_example-unsorted-chunks.bag",
    "rosbagjs_no-messages.bag",
]


def noetic_store() -> Typestore:
    """ROS 1 Noetic's types and our FootPressure, as a ROS 1 robot defines them (Header with seq)."""
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(grf_audit_schemas.message_definition(FOOT_PRESSURE), FOOT_PRESSURE))
    return store


def _flatten(store: Typestore, typ: str, msg: Any, prefix: str, out: tuple[dict, dict]) -> tuple[dict, dict]:
    """A deserialised message as (numeric fields, string fields) by dotted path, as our layouts name them."""
    nums, strs = out
    for name, desc in store.fielddefs[typ][1]:
        key, value = prefix + name, getattr(msg, name)
        if desc[0] == Nodetype.NAME:
            _flatten(store, desc[1], value, key + ".", out)
        elif desc[0] == Nodetype.BASE:
            (strs if desc[1][0] == "string" else nums)[key] = value
        else:
            sub = desc[1][0]
            if sub[0] == Nodetype.BASE:
                if sub[1][0] == "string":
                    strs[key] = tuple(value)
                else:
                    nums[key] = np.asarray(value)
            else:
                for i, item in enumerate(value):
                    _flatten(store, sub[1], item, f"{key}[{i}].", out)
    return out


def assert_decodes_as_rosbags(path: Path) -> int:
    """Every numeric and string field of every message of every topic of the bag, as our decoder reads it
    (a ROS 1 bag's messages located by ``grf_audit.io.ros1_bag``), equals rosbags' ``deserialize`` of the
    message with the bag's own definitions, bit for bit. Returns the number of messages compared."""
    with AnyReader([path]) as reader:
        ref: dict[str, list[tuple[int, Any]]] = defaultdict(list)
        raws: dict[str, list[bytes]] = defaultdict(list)
        for conn, t, raw in reader.messages():
            ref[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
            raws[conn.topic].append(raw)
        types: dict[str, str] = {}
        for c in reader.connections:
            assert types.setdefault(c.topic, c.msgtype) == c.msgtype
        store, ros1 = reader.typestore, not reader.is2
    if ros1:
        bag = ros1_bag.Bag(path)
        store = bag.typestore([c.id for c in bag.connections])  # ours: the same definitions
        ids: dict[str, list[int]] = defaultdict(list)
        for c in bag.connections:
            ids[c.topic].append(c.id)
        decoders = {t: ChannelDecoder(store, typ, t, ros1=True) for t, typ in types.items()}
        for batch in bag.batches(ids):
            for topic, dec in decoders.items():
                batch.add_to(topic, dec)
    else:
        decoders = {t: ChannelDecoder(store, typ, t) for t, typ in types.items()}
        for topic, dec in decoders.items():
            dec.add_bytes(raws[topic], np.array([t for t, _ in ref[topic]], dtype=np.int64))
    compared = 0
    for topic, dec in decoders.items():
        msgs = ref[topic]
        log = dec.log_time()
        order = np.argsort(log, kind="stable")  # batches follow the file's chunks, rosbags the log times
        np.testing.assert_array_equal(log[order], [t for t, _ in msgs])
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        flat = [_flatten(store, types[topic], m, "", ({}, {})) for _, m in msgs]
        for g in dec.groups:
            which = rank[g.position()]
            names = {f.name for f in g.layout.fields}
            for f in g.layout.fields:
                col = g.column(f.name)
                want = np.array([flat[i][0][f.name] for i in which], dtype=col.dtype).reshape(col.shape)
                assert col.tobytes() == want.tobytes(), f"{path.name} {topic} {f.name}"
            for i in which.tolist():
                assert flat[i][0].keys() == names and flat[i][1] == g.layout.strings, f"{path.name} {topic}"
            compared += which.size
        assert sum(g.position().size for g in dec.groups) == len(msgs)
    return compared


def _header(store: Typestore, seq: int, t_ns: int, frame: str) -> Any:
    time = store.types["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    return store.types["std_msgs/msg/Header"](seq=seq, stamp=time, frame_id=frame)


def _write_noetic_bag(path: Path, n: int, varied: bool, compression: str | None = None) -> None:
    """A bag of the audit's four message types in ROS 1 definitions, ``n`` messages each at 1 kHz.
    ``varied``: frame ids, joint name lists and point names change from message to message (many shapes:
    empty and non-ASCII strings, no velocities), as a log read by the generic test; else one shape per topic."""
    store = noetic_store()
    rng = np.random.default_rng(5)
    ty = store.types
    vec = ty["geometry_msgs/msg/Vector3"]
    w = Writer(path)
    if compression:
        w.set_compression(Writer.CompressionFormat[compression])
    w.chunk_threshold = 16 * 1024  # many chunks
    with w:
        conns = {
            topic: w.add_connection(topic, typ, typestore=store)
            for topic, typ in [
                ("/imu", IMU),
                ("/joint_states", JOINT_STATE),
                ("/ft/left", WRENCH_STAMPED),
                ("/foot_pressure/left", FOOT_PRESSURE),
            ]
        }
        for i in range(n):
            t = 1_700_000_000 * 10**9 + i * 1_000_000 + int(rng.integers(0, 1000))
            frame = ["imu", "", "fuß_links", "imu"][i % 4] if varied else "imu"
            cov = rng.normal(size=9)
            cov[0] = -1.0 if varied and i % 3 == 0 else cov[0]  # REP 145: no orientation estimate
            imu = ty[IMU](
                _header(store, i, t, frame),
                ty["geometry_msgs/msg/Quaternion"](*rng.normal(size=4)),
                cov,
                vec(*rng.normal(size=3)),
                rng.normal(size=9),
                vec(*rng.normal(size=3)),
                rng.normal(size=9),
            )
            names = ["hip", "knee", "ankle"][: (i % 3) + 1] if varied else ["hip", "knee", "ankle"]
            k = len(names)
            vel = rng.normal(size=0 if varied and i % 2 else k)
            joints = ty[JOINT_STATE](_header(store, i, t, ""), names, rng.normal(size=k), vel, np.zeros(0))
            wrench = ty[WRENCH_STAMPED](
                _header(store, i, t, "l_sole"),
                ty["geometry_msgs/msg/Wrench"](vec(*rng.normal(size=3)), vec(*rng.normal(size=3))),
            )
            points = [] if varied and i % 5 == 0 else ["p1", "p2", "p3", "p4"]
            pressure = ty[FOOT_PRESSURE](_header(store, i, t, "l_sole"), points, rng.normal(size=4))
            for topic, msg in [
                ("/imu", imu),
                ("/joint_states", joints),
                ("/ft/left", wrench),
                ("/foot_pressure/left", pressure),
            ]:
                w.write(conns[topic], t, bytes(store.serialize_ros1(msg, conns[topic].msgtype)))


@pytest.mark.parametrize("compression", [None, "LZ4", "BZ2"])
def test_bag_of_ros1_definitions_decodes_as_rosbags(tmp_path: Path, compression: str | None) -> None:
    bag = tmp_path / "varied.bag"
    _write_noetic_bag(bag, 300, varied=True, compression=compression)
    assert f"compression={(compression or 'none').lower()}".encode() in bag.read_bytes()
    with AnyReader([bag]) as r:
        assert r.typestore.fielddefs["std_msgs/msg/Header"][1][0][0] == "seq"  # ROS 1's Header
    assert assert_decodes_as_rosbags(bag) == 4 * 300


def test_bag_of_ros1_definitions_reads_its_streams(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """read_log's streams hold rosbags' values (header stamps, by joint name), in batches of few chunks."""
    bag = tmp_path / "plain.bag"
    _write_noetic_bag(bag, 400, varied=False)
    monkeypatch.setattr(ros1_bag, "_BATCH_BYTES", 40_000)
    log = read_log(bag)
    ref: dict[str, list] = defaultdict(list)
    with AnyReader([bag]) as r:
        for conn, _, raw in r.messages():
            ref[conn.topic].append(r.deserialize(raw, conn.msgtype))

    def stamps(msgs: list) -> np.ndarray:
        return np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs])

    assert log.imu is not None and log.joints is not None
    np.testing.assert_array_equal(log.imu.t_ns, stamps(ref["/imu"]))
    np.testing.assert_array_equal(
        log.imu.specific_force_imu,
        [[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in ref["/imu"]],
    )
    np.testing.assert_array_equal(
        log.imu.orientation_xyzw,
        [[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in ref["/imu"]],
    )
    assert log.joints.names == ("hip", "knee", "ankle")
    np.testing.assert_array_equal(log.joints.position, [m.position for m in ref["/joint_states"]])
    np.testing.assert_array_equal(log.joints.velocity, [m.velocity for m in ref["/joint_states"]])
    w = log.wrenches["/ft/left"]
    assert w.frame_id == "l_sole"
    np.testing.assert_array_equal(
        w.force_sensor, [[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in ref["/ft/left"]]
    )
    np.testing.assert_array_equal(
        w.torque_sensor, [[m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z] for m in ref["/ft/left"]]
    )
    p = log.pressures["/foot_pressure/left"]
    assert p.point_names == ("p1", "p2", "p3", "p4")
    np.testing.assert_array_equal(p.normal_force, [m.normal_force for m in ref["/foot_pressure/left"]])
    assert {t.topic: t.count for t in log.topics} == {t: 400 for t in ref}


def test_ros1_bag_with_ros2_header_definition_is_one_line_error(tmp_path: Path) -> None:
    """A bag whose Header definition lacks ``seq`` while its messages carry one (rosbags' writer given ROS 2
    definitions) contradicts itself; rosbags cannot deserialize it either: an InputError, not garbage."""
    humble = get_typestore(Stores.ROS2_HUMBLE)
    ty = humble.types
    msg = ty[WRENCH_STAMPED](
        ty["std_msgs/msg/Header"](ty["builtin_interfaces/msg/Time"](1, 2), "l_sole"),
        ty["geometry_msgs/msg/Wrench"](
            ty["geometry_msgs/msg/Vector3"](1, 2, 3), ty["geometry_msgs/msg/Vector3"](4, 5, 6)
        ),
    )
    bag = tmp_path / "ros2defs.bag"
    with Writer(bag) as w:
        conn = w.add_connection("/ft/left", WRENCH_STAMPED, typestore=humble)
        w.write(conn, 1, bytes(humble.cdr_to_ros1(humble.serialize_cdr(msg, WRENCH_STAMPED), WRENCH_STAMPED)))
    with pytest.raises(InputError) as err:
        read_log(bag)
    assert str(bag) in str(err.value) and "\n" not in str(err.value)


# --- rosbags' converter -------------------------------------------------------------------------------------


def _convert(mcap: Path, out: Path, compress: str = "none") -> dict[str, Path]:
    """``mcap`` as rosbags-convert writes it: a ROS 1 bag (Noetic definitions; ``compress``: its chunks)
    and a rosbag2 sqlite3 directory."""
    paths = {"ros1": out / f"{mcap.stem}.bag", "db3": out / f"{mcap.stem}_db3"}
    assert (
        rosbags_convert(srcs=[mcap], dst=paths["ros1"], dst_typestore="ros1_noetic", compress=compress) == 0
    )
    assert rosbags_convert(srcs=[mcap], dst=paths["db3"], dst_storage="sqlite3") == 0
    return paths


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A short simulated trial with a fault, its converted copies, and its configuration as files."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    d = tmp_path_factory.mktemp("ros1")
    mcap = d / "walk.mcap"
    res = simulate_trial(mcap, duration_s=3.0, seed=8, faults=[parse_fault("ft_left.fz:bias:+100@1.0")])
    # The configuration simulate writes beside the log (the copies lose the MCAP's metadata record).
    return {"mcap": mcap, "dir": d, "robot": res.robot_path, "copies": _convert(mcap, d)}


@pytest.mark.parametrize("copy", ["ros1", "db3"])
def test_converted_trial_reads_as_its_mcap(trial: dict[str, Any], copy: str) -> None:
    path = trial["copies"][copy]
    ref = read_log(trial["mcap"])
    assert (
        ref.imu is not None and ref.joints is not None and len(ref.wrenches) == 2 and len(ref.pressures) == 2
    )
    _assert_same(_streams(read_log(path)), _streams(ref), copy)
    _assert_same(
        _streams(read_log(path, stamps="log_time")),
        _streams(read_log(trial["mcap"], stamps="log_time")),
        copy,
    )
    assert assert_decodes_as_rosbags(path) == sum(t.count for t in ref.topics)


@pytest.mark.parametrize("sample", sorted(p.name for p in SAMPLES.glob("*.mcap")))
def test_converted_samples_read_as_their_mcap(tmp_path: Path, sample: str) -> None:
    """The bundled trials through the converter (lz4 chunks): the same streams as their MCAP; one of them
    also message by message against rosbags (the simulated trial above is, too)."""
    mcap = SAMPLES / sample
    copies = _convert(mcap, tmp_path, compress="lz4")
    assert b"compression=lz4" in copies["ros1"].read_bytes()
    ref = _streams(read_log(mcap))
    for name in ("ros1", "db3"):
        _assert_same(_streams(read_log(copies[name])), ref, f"{sample} {name}")
    if sample == "walk_healthy.mcap":
        assert assert_decodes_as_rosbags(copies["ros1"]) == sum(t.count for t in read_log(mcap).topics)


@pytest.mark.parametrize("name", [*ROS1_FIXTURES, "evo_tf_example_ros2"])
def test_fixture_bags_decode_as_rosbags(name: str) -> None:
    path = shared_path("fixtures", "formats", name)
    n = assert_decodes_as_rosbags(path)
    assert n == sum(t.count for t in read_log(path).topics)


def _audit(log: Path, out: Path, *robot: str) -> tuple[dict[str, Any], pd.DataFrame]:
    code = cli_main(["audit", str(log), "--out", str(out), "--format", "json", *robot])
    assert code in (0, 1)
    report = json.loads((out / "report.json").read_text())
    return report, pd.read_parquet(out / "estimates.parquet")


def test_converted_trial_audits_as_its_mcap(
    trial: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    d = trial["dir"]
    ref, ref_est = _audit(trial["mcap"], d / "audit_mcap")
    by_sensor = {s["sensor"]: s for s in ref["sensors"]}
    assert any(f["channel"] == "fz" and f["type"] == "bias" for f in by_sensor["ft_left"]["findings"])
    robot = ("--robot", str(trial["robot"]))
    for copy in ("ros1", "db3"):
        got, est = _audit(trial["copies"][copy], d / f"audit_{copy}", *robot)
        for key in ("sensors", "stream_issues", "calibration", "model", "estimator", "verdict"):
            assert got[key] == ref[key], (copy, key)
        assert (got["log"]["start_ns"], got["log"]["end_ns"]) == (
            ref["log"]["start_ns"],
            ref["log"]["end_ns"],
        )
        pd.testing.assert_frame_equal(est, ref_est, check_exact=True)
    capsys.readouterr()


def test_bad_ros1_bags_are_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Truncated, unindexed and corrupted bags: an InputError naming the file; the CLI exits 2 on one line."""
    good = tmp_path / "good.bag"
    _write_noetic_bag(good, 200, varied=False)
    data = good.read_bytes()
    bag = ros1_bag.Bag(good)
    first = bag.chunks[0].datapos + int(bag.index[bag.connections[0].id][0, 2])  # a message data record
    header_len = int.from_bytes(data[first : first + 4], "little")
    index_pos = data.index(b"index_pos=") + len(b"index_pos=")
    cases = {
        "truncated": (data[: len(data) // 2], "cannot open ROS bag"),
        "unindexed": (data[:index_pos] + bytes(8) + data[index_pos + 8 :], "no index"),
        "message longer than its chunk": (
            data[: first + 4 + header_len] + b"\xf0\xff\xff\xff" + data[first + 8 + header_len :],
            "past the end of its chunk",
        ),
    }
    lz4 = tmp_path / "lz4.bag"
    _write_noetic_bag(lz4, 200, varied=False, compression="LZ4")
    raw = bytearray(lz4.read_bytes())
    chunk = ros1_bag.Bag(lz4).chunks[0]
    raw[chunk.datapos] ^= 0xFF  # the lz4 frame's magic number (its blocks carry no checksum)
    cases["broken lz4 chunk"] = (bytes(raw), "corrupt ROS bag")
    for name, (content, problem) in cases.items():
        p = tmp_path / f"{name.replace(' ', '_')}.bag"
        p.write_bytes(content)
        with pytest.raises(InputError, match=problem) as err:
            read_log(p)
        assert err.value.path == str(p) and "\n" not in str(err.value), name
        assert cli_main(["inspect", str(p)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and str(p) in lines[0], name
