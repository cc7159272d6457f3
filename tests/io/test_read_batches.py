"""The MCAP reader's fast paths give what the plain ones give: read-ahead thread or not, batch-wide record
checks or chunk by chunk, rows compared a word at a time or a byte range at a time, with or without room
after the last message; errors stop the read-ahead thread and surface in file order."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from synthetic_trial import spill_files, standing_recording, write_two_shape_mcap

from grf_audit.errors import InputError
from grf_audit.io import mcap_reader
from grf_audit.io.cdr import layout_of
from grf_audit.io.decode import ChannelDecoder
from grf_audit.io.mcap_reader import McapFile, McapFormatError, _Prefetch
from grf_audit.io.mcap_writer import sensor_channels
from grf_audit.io.reader import spill_log, typestore_from_schemas
from grf_audit.io.store import bad_rows
from grf_audit.io.typestore import IMU, default_typestore, ros2msg_schema
from grf_audit.sim.sensors import apply_sensor_models


@pytest.fixture(scope="module")
def many_chunks(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trial in small chunks whose IMU frame id changes length half-way (two message shapes)."""
    return write_two_shape_mcap(tmp_path_factory.mktemp("chunks") / "t.mcap", 1.2, 4)


@pytest.mark.parametrize("batch_bytes", [1, 50_000, 4 << 20])
def test_threaded_and_inline_reads_are_identical(
    tmp_path: Path, many_chunks: Path, monkeypatch: pytest.MonkeyPatch, batch_bytes: int
) -> None:
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", batch_bytes)
    monkeypatch.setattr(mcap_reader, "_THREADED", True)
    threaded = spill_log(many_chunks, tmp_path / "threaded")
    monkeypatch.setattr(mcap_reader, "_THREADED", False)
    inline = spill_log(many_chunks, tmp_path / "inline")
    assert spill_files(tmp_path / "threaded") == spill_files(tmp_path / "inline")
    assert threaded.issues == inline.issues and threaded.topics == inline.topics
    imu = threaded.window().imu
    assert imu is not None and imu.frame_id == "imu"  # the first batch's shape names the stream's frame


def test_batch_record_checks_equal_chunk_by_chunk(many_chunks: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", 100_000)
    with McapFile(many_chunks) as mf:
        channels = set(mf.channels)
        with _Prefetch(mf, mf.chunk_indexes, threaded=False) as batches:
            n = 0
            for batch in batches:
                fast = mf._locate_batch(batch, channels)
                slow = mf._locate_by_chunk(batch, channels)
                assert fast.keys() == slow.keys()
                for cid in fast:
                    for a, b in zip(fast[cid], slow[cid], strict=True):
                        assert a.dtype == b.dtype and np.array_equal(a, b)
                n += 1
            assert n > 2


def test_bad_record_raises_the_chunk_by_chunk_error(tmp_path: Path, many_chunks: Path) -> None:
    """A message index pointing into another channel's record: the batch check hands over to _locate."""
    with McapFile(many_chunks) as mf:
        ci = mf.chunk_indexes[3]
        idx = mf._read_message_index(ci)
        cid = next(iter(idx))
        other = next(c for c in idx if c != cid)
        wrong = {**idx, cid: (idx[cid][0], idx[other][1].copy())}
        buf = mf.chunk_data(ci)
        batch = mcap_reader._Batch(
            [ci], [0], [buf.size], [wrong], np.concatenate([buf, np.zeros(8, np.uint8)])
        )
        with pytest.raises(McapFormatError, match=f"no valid message of channel {cid} at offset"):
            mf._locate_batch(batch, {cid})
        batch.indexes[0] = {cid: (idx[cid][0], idx[cid][1] + buf.size)}
        with pytest.raises(McapFormatError, match="message index points outside the chunk"):
            mf._locate_batch(batch, {cid})


def test_corrupt_chunk_stops_the_thread(tmp_path: Path, many_chunks: Path) -> None:
    data = bytearray(many_chunks.read_bytes())
    with McapFile(many_chunks) as mf:
        ci = mf.chunk_indexes[len(mf.chunk_indexes) // 2]
    data[ci.chunk_start_offset + ci.chunk_length - 40] ^= 0xFF  # inside its compressed records
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    before = threading.active_count()
    with pytest.raises(InputError, match=f"chunk at byte {ci.chunk_start_offset}"):
        spill_log(bad, tmp_path / "s")
    assert threading.active_count() == before


def test_consumer_leaving_early_stops_the_thread(many_chunks: Path) -> None:
    store = default_typestore()
    before = threading.active_count()
    with McapFile(many_chunks) as mf:
        decoders = {
            cid: ChannelDecoder(store, mf.schemas[ch.schema_id].name, ch.topic)
            for cid, ch in mf.channels.items()
        }
        batches = mf.read_batches(lambda: {c: d.fresh() for c, d in decoders.items()}, set(decoders))
        first = next(batches)
        assert sum(d.count for d in first.values()) > 0
        batches.close()
    assert threading.active_count() == before


def test_a_buffer_still_referred_to_is_not_reused(many_chunks: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", 20_000)
    with McapFile(many_chunks) as mf, _Prefetch(mf, mf.chunk_indexes) as batches:
        first = next(batches)
        kept = first.buf[: first.sizes[0]]  # a view, as a careless decoder might keep
        expected = mf.chunk_data(first.chunks[0]).copy()
        for _ in batches:
            pass
        assert np.array_equal(kept, expected)


def test_message_index_in_time_order_is_put_in_file_order(
    many_chunks: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with McapFile(many_chunks) as mf:
        ci = mf.chunk_indexes[0]
        records = list(mf._message_index_records(ci))
        shuffled = [(cid, pairs[::-1].copy()) for cid, pairs in records]
        monkeypatch.setattr(mf, "_message_index_records", lambda ci: iter(shuffled))
        got = mf._read_message_index(ci)
    for cid, pairs in records:
        assert np.array_equal(got[cid][1], pairs[:, 1].astype(np.int64))
        assert np.array_equal(got[cid][0], pairs[:, 0].astype(np.int64))


def test_word_matching_equals_byte_ranges() -> None:
    store = default_typestore()
    streams = apply_sensor_models(standing_recording(0.1), np.random.default_rng(1))
    rng = np.random.default_rng(2)
    from grf_audit.io.cdr import encode_rows

    for ch in sensor_channels(streams):
        rows = encode_rows(ch.layout, ch.values, ch.t_ns.size)
        lay = layout_of(store, ch.type_name, rows[0].tobytes())
        # Flip random bytes (structural or not) in some rows.
        flipped = rows.copy()
        for r in rng.integers(0, rows.shape[0], 30):
            flipped[r, rng.integers(0, rows.shape[1])] ^= 1 << int(rng.integers(8))
        wide = np.zeros((rows.shape[0], lay.padded_size), dtype=np.uint8)
        wide[:, : lay.size] = flipped
        wide[:, lay.size :] = rng.integers(
            0, 256, (rows.shape[0], lay.padded_size - lay.size)
        )  # not looked at
        expected = lay.matches(flipped)
        assert not expected.all() and expected.any()
        assert np.array_equal(lay.matches_padded(wide), expected)


def test_decoding_with_and_without_room_after_the_last_message() -> None:
    """Rows read 8-byte wide (room after the last message) or exactly (none): the same fields."""
    store = default_typestore()
    streams = apply_sensor_models(standing_recording(0.1), np.random.default_rng(1))
    from grf_audit.io.cdr import encode_rows

    ch = next(c for c in sensor_channels(streams) if c.type_name == IMU)
    rows = encode_rows(ch.layout, ch.values, ch.t_ns.size)
    size = rows.shape[1]
    assert size % 8  # else both read the same rows
    offsets = np.arange(rows.shape[0], dtype=np.int64) * size
    lengths = np.full(rows.shape[0], size, dtype=np.int64)
    tight, roomy = ChannelDecoder(store, IMU, "/imu"), ChannelDecoder(store, IMU, "/imu")
    tight.add(rows.reshape(-1), offsets, lengths, ch.t_ns)
    roomy.add(np.concatenate([rows.reshape(-1), np.zeros(8, np.uint8)]), offsets, lengths, ch.t_ns)
    (gt,), (gr,) = tight.groups, roomy.groups
    assert gt.rows[0].shape[1] == size and gr.rows[0].shape[1] == gr.layout.padded_size
    for f in gt.layout.fields:
        a, b = gt.column(f.name), gr.column(f.name)
        assert a.dtype == b.dtype and np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes()


def test_bad_rows_is_any_non_finite() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 5))
    a[rng.random(a.shape) < 0.02] = np.nan
    a[rng.random(a.shape) < 0.01] = -np.inf
    for k in range(6):
        assert np.array_equal(bad_rows([a[:, c] for c in range(k)], 500), ~np.isfinite(a[:, :k]).all(axis=1))


def test_typestore_adds_humble_only_for_what_the_file_lacks() -> None:
    text = ros2msg_schema(IMU).decode()
    full = typestore_from_schemas([(IMU, "ros2msg", text)], (IMU,))
    assert "sensor_msgs/msg/Imu" in full.fielddefs and "nav_msgs/msg/Odometry" not in full.fielddefs
    # Without its dependencies' definitions, Humble's fill in.
    own = text.split("=" * 80)[0]
    partial = typestore_from_schemas([(IMU, "ros2msg", own)], (IMU,))
    assert "std_msgs/msg/Header" in partial.fielddefs and "nav_msgs/msg/Odometry" in partial.fielddefs
    # A type name no Python class can carry is a bad file, not a crash.
    broken = text.replace("MSG: std_msgs/Header", "MSG: 3td_msgs/Header")  # a bit flip seen by the fuzzer
    with pytest.raises(McapFormatError, match="defines a type whose name is not valid"):
        typestore_from_schemas([(IMU, "ros2msg", broken)], (IMU,))
