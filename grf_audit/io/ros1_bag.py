"""ROS 1 bags (format 2.0): the index read with NumPy, the messages in batches of whole chunks.

A bag ends with its index: a connection record per connection (topic, type and the message definition it
was recorded with) and a chunk info record per chunk; after each chunk, one index data record per
connection in it lists that connection's messages as (log time, offset in the decompressed chunk), 12 bytes
each, read here as one array (rosbags' reader parses them, and later each message record, in Python).
Records are a uint32 header length, the header's fields (each a uint32 length then ``name=value``), a
uint32 data length and the data.

A batch of chunks is decompressed once and the data of all its indexed messages are found as arrays: a
message data record's header holds ``op=0x02``, ``conn`` and ``time``, and a writer lays every message
header out alike, so a record with the first message's header length and its ``op=0x02`` field at the same
place is a message record; any other (an index entry that points at a connection record before its
message, which rosbags allows) is walked record by record. Within a batch each topic's messages are in log
time order (stable: a topic's connections merged), as rosbags' iterator yields them; batches follow the
chunks' order in the index. Message types are named as in ROS 2 (``sensor_msgs/msg/Imu``), as rosbags does.
"""

from __future__ import annotations

import bz2
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import lz4.frame
import numpy as np
from numpy.typing import NDArray
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype
from rosbags.typesys.store import Typestore

from grf_audit.io.decode import ChannelDecoder
from grf_audit.types import I64

MAGIC = b"#ROSBAG V2.0\n"
_BATCH_BYTES = 4 << 20  # compressed chunk bytes decoded at a time (about the MCAP reader's batches)
_OP_FIELD = b"\x04\x00\x00\x00op="
_OP_MESSAGE, _OP_BAG, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONNECTION = 2, 3, 4, 5, 6, 7
_INDEX_ENTRY = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])
_DECOMPRESS: dict[bytes, Callable[[bytes], bytes]] = {
    b"none": bytes,
    b"bz2": bz2.decompress,
    b"lz4": lz4.frame.decompress,
}


class BagError(ValueError):
    """The file breaks the ROS bag format (one line, for InputError)."""


@dataclass(frozen=True)
class Connection:
    id: int
    topic: str
    msgtype: str  # ROS 2 style: sensor_msgs/msg/Imu
    msgdef: str  # the message definition the connection was recorded with


@dataclass(frozen=True)
class Chunk:
    datapos: int  # where its (compressed) records begin in the file
    datasize: int
    decompress: Callable[[bytes], bytes]


@dataclass(frozen=True)
class Batch:
    """Messages of whole chunks: per topic, data offsets and lengths into ``buf`` and log times."""

    buf: NDArray[np.uint8]  # decompressed chunks, 8 zero bytes after the last (rows read 8 bytes wide)
    messages: dict[str, tuple[I64, I64, I64]]  # topic -> (offsets, lengths, log times ns)

    def add_to(self, topic: str, decoder: ChannelDecoder) -> None:
        decoder.add(self.buf, *self.messages[topic])


class Bag:
    """The index of a ROS 1 bag: its connections and, per connection, the (n, 3) array ``index[id]`` of
    its messages' (log time ns, chunk number, offset in the decompressed chunk)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.connections: list[Connection] = []
        self.chunks: list[Chunk] = []
        with open(path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise BagError("not a ROS bag of format 2.0")
            bag, _ = _record(f, _OP_BAG)
            index_pos, conn_count, chunk_count = (
                _int(bag, b"index_pos", 8),
                _int(bag, b"conn_count", 4),
                _int(bag, b"chunk_count", 4),
            )
            if bag.get(b"encryptor"):
                raise BagError("the bag is encrypted")
            if index_pos == 0:
                raise BagError("the bag has no index (it was not closed; `rosbag reindex` writes one)")
            f.seek(index_pos)
            for _ in range(conn_count):
                conn, data = _record(f, _OP_CONNECTION)
                info = _header(data)
                self.connections.append(
                    Connection(
                        _int(conn, b"conn", 4),
                        _topic(conn.get(b"topic", b"").decode()),
                        normalize_msgtype(info.get(b"type", b"").decode()),
                        info.get(b"message_definition", b"").decode(),
                    )
                )
            infos = [_record(f, _OP_CHUNK_INFO) for _ in range(chunk_count)]
            entries: dict[int, list[NDArray[np.int64]]] = {c.id: [] for c in self.connections}
            for number, (info, data) in enumerate(infos):
                f.seek(_int(info, b"chunk_pos", 8))
                chunk, size = _record_header(f, _OP_CHUNK)
                compression = chunk.get(b"compression", b"")
                if compression not in _DECOMPRESS:
                    raise BagError(f"chunk compression {compression.decode(errors='replace')!r} is unknown")
                self.chunks.append(Chunk(f.tell(), size, _DECOMPRESS[compression]))
                f.seek(size, 1)
                for _ in range(len(data) // 8):  # one index data record per connection of the chunk
                    idx, rows = _record(f, _OP_INDEX)
                    conn_id = _int(idx, b"conn", 4)
                    if conn_id not in entries or len(rows) % 12:
                        raise BagError("an index data record does not fit the bag's connections")
                    e = np.frombuffer(rows, dtype=_INDEX_ENTRY)
                    block = np.empty((e.size, 3), dtype=np.int64)
                    block[:, 0] = e["sec"].astype(np.int64) * 1_000_000_000 + e["nsec"]
                    block[:, 1] = number
                    block[:, 2] = e["offset"]
                    entries[conn_id].append(block)
        self.index = {c: np.concatenate([np.zeros((0, 3), np.int64), *b]) for c, b in entries.items()}

    def typestore(self, ids: list[int]) -> Typestore:
        """The definitions the connections ``ids`` were recorded with (a ROS 1 robot's: Header with ``seq``,
        ``time`` and ``duration``); each connection's text defines its type and all it is made of."""
        types = {}
        for c in dict.fromkeys((c.msgdef, c.msgtype) for c in self.connections if c.id in ids):
            types.update(get_types_from_msg(*c))
        store = get_typestore(Stores.EMPTY)
        store.register(types)
        return store

    def batches(self, topics: dict[str, list[int]]) -> Iterator[Batch]:
        """The messages of ``topics`` (topic -> connection ids), a batch of consecutive chunks at a time."""
        empty = np.zeros((0, 3), np.int64)
        index = {t: np.concatenate([empty, *(self.index[c] for c in ids)]) for t, ids in topics.items()}
        used = np.unique(np.concatenate([np.zeros(0, np.int64), *(e[:, 1] for e in index.values())]))
        sizes = np.array([self.chunks[int(k)].datasize for k in used], dtype=np.int64)
        batch_of = np.full(len(self.chunks), -1, dtype=np.int64)
        batch_of[used] = (np.cumsum(sizes) - sizes) // _BATCH_BYTES
        ids = np.unique(batch_of[used])
        cuts = {}
        for topic, e in index.items():
            bid = batch_of[e[:, 1]]
            by_time = np.argsort(e[:, 0], kind="stable")
            order = by_time[np.argsort(bid[by_time], kind="stable")]  # by batch, then time
            index[topic] = e[order]
            cuts[topic] = np.searchsorted(bid[order], np.append(ids, ids[-1] + 1 if ids.size else 0))
        with open(self.path, "rb") as f:
            for k, b in enumerate(ids.tolist()):
                numbers = np.flatnonzero(batch_of == b)
                parts, base = [], [0]
                for n in numbers.tolist():
                    chunk = self.chunks[n]
                    f.seek(chunk.datapos)
                    raw = f.read(chunk.datasize)
                    if len(raw) != chunk.datasize:
                        raise BagError("a chunk runs past the end of the file")
                    parts.append(chunk.decompress(raw))
                    base.append(base[-1] + len(parts[-1]))
                buf = np.frombuffer(b"".join([*parts, bytes(8)]), dtype=np.uint8)
                bounds = (numbers, np.array(base[:-1], dtype=np.int64), np.array(base[1:], dtype=np.int64))
                yield Batch(
                    buf,
                    {t: _locate(buf, e[cuts[t][k] : cuts[t][k + 1]], bounds) for t, e in index.items()},
                )


def _record_header(f: BinaryIO, op: int) -> tuple[dict[bytes, bytes], int]:
    """The header fields of the record at the file position (its op must be ``op``) and its data length."""
    raw = f.read(4)
    size = int.from_bytes(raw, "little")
    head = f.read(size)
    length = f.read(4)
    if len(raw) < 4 or len(head) < size or len(length) < 4:
        raise BagError("the file ends inside a record")
    fields = _header(head)
    if fields.get(b"op") != bytes([op]):
        raise BagError(f"expected a record of op 0x{op:02x} at byte {f.tell() - 8 - size}")
    return fields, int.from_bytes(length, "little")


def _record(f: BinaryIO, op: int) -> tuple[dict[bytes, bytes], bytes]:
    """The header fields and the data of the record at the file position (its op must be ``op``)."""
    fields, size = _record_header(f, op)
    data = f.read(size)
    if len(data) < size:
        raise BagError("the file ends inside a record")
    return fields, data


def _header_fields(raw: bytes) -> list[tuple[bytes, bytes, int]]:
    """The ``name=value`` fields of a record header: name, value, offset of the field in the header."""
    out, at = [], 0
    while at < len(raw):
        n = int.from_bytes(raw[at : at + 4], "little")
        if at + 4 + n > len(raw):
            raise BagError("a record header field runs past its header")
        name, sep, value = raw[at + 4 : at + 4 + n].partition(b"=")
        if not sep:
            raise BagError("a record header field has no '='")
        out.append((name, value, at))
        at += 4 + n
    return out


def _header(raw: bytes) -> dict[bytes, bytes]:
    return {name: value for name, value, _ in _header_fields(raw)}


def _int(fields: dict[bytes, bytes], name: bytes, size: int) -> int:
    value = fields.get(name, b"")
    if len(value) != size:
        raise BagError(
            f"record header field {name.decode(errors='replace')!r} is missing or not {size} bytes"
        )
    return int.from_bytes(value, "little")


def _topic(name: str) -> str:
    """The topic name as rosbags normalises it (no empty segments)."""
    return "/" * name.startswith("/") + "/".join(x for x in name.split("/") if x)


def _locate(
    buf: NDArray[np.uint8], entries: NDArray[np.int64], chunks: tuple[I64, I64, I64]
) -> tuple[I64, I64, I64]:
    """Data offsets into ``buf``, data lengths and log times of index entries of the batch's chunks
    (``chunks``: their numbers, sorted, and where each begins and ends in ``buf``)."""
    pos, base, end = chunks
    k = np.searchsorted(pos, entries[:, 1])
    rec, chunk_end = base[k] + entries[:, 2], end[k]
    if (entries[:, 2] < 0).any() or (rec + 4 > chunk_end).any():
        raise BagError("an index entry points past the end of its chunk")
    data = np.empty_like(rec)
    length = np.empty_like(rec)
    odd = np.ones(rec.size, dtype=bool)
    if rec.size:
        first = _message_record(buf, int(rec[0]), int(chunk_end[0]))
        hl, op_at = _message_header(buf, first, int(chunk_end[0]))
        # The records laid out as the first: same header length, op=0x02 at the same place.
        cand = np.flatnonzero((_u32(buf, rec) == hl) & (rec + 4 + hl + 4 <= chunk_end))
        at = rec[cand] + 4 + op_at
        field = buf[at[:, None] + np.arange(len(_OP_FIELD) + 1)]
        good = cand[(field == np.frombuffer(_OP_FIELD + bytes([_OP_MESSAGE]), np.uint8)).all(axis=1)]
        odd[good] = False
        data[good] = rec[good] + 8 + hl
        length[good] = _u32(buf, rec[good] + 4 + hl)
    for i in np.flatnonzero(odd).tolist():
        msg = _message_record(buf, int(rec[i]), int(chunk_end[i]))
        hl, _ = _message_header(buf, msg, int(chunk_end[i]))
        data[i], length[i] = msg + 8 + hl, _u32_at(buf, msg + 4 + hl)
    if (data + length > chunk_end).any():
        raise BagError("a message's data run past the end of its chunk")
    return data, length, entries[:, 0].copy()


def _u32(buf: NDArray[np.uint8], at: I64) -> I64:
    """The little-endian uint32 at each of ``at`` (every ``at + 4`` inside ``buf``)."""
    return buf[at[:, None] + np.arange(4)].copy().view("<u4").reshape(-1).astype(np.int64)


def _u32_at(buf: NDArray[np.uint8], at: int) -> int:
    return int.from_bytes(buf[at : at + 4].tobytes(), "little")


def _fields(buf: NDArray[np.uint8], rec: int, end: int) -> tuple[dict[bytes, tuple[bytes, int]], int]:
    """The header fields of the record at ``rec`` in a chunk (name -> value, offset in the header) and where
    its header ends (its data length follows, inside the chunk)."""
    stop = rec + 4 + _u32_at(buf, rec)
    if stop + 4 > end:
        raise BagError("a record header runs past the end of its chunk")
    return {n: (v, at) for n, v, at in _header_fields(bytes(buf[rec + 4 : stop]))}, stop


def _message_record(buf: NDArray[np.uint8], rec: int, end: int) -> int:
    """The message data record at ``rec``, or after the connection records that precede it there."""
    while True:
        fields, stop = _fields(buf, rec, end)
        op = fields.get(b"op", (b"", 0))[0]
        if op == bytes([_OP_MESSAGE]):
            return rec
        if op != bytes([_OP_CONNECTION]):
            raise BagError("an index entry points at neither a message nor a connection record")
        rec = stop + 4 + _u32_at(buf, stop)
        if rec + 4 > end:
            raise BagError("a connection record runs past the end of its chunk")


def _message_header(buf: NDArray[np.uint8], rec: int, end: int) -> tuple[int, int]:
    """The header length of the message record at ``rec`` and where its ``op`` field is in the header."""
    fields, stop = _fields(buf, rec, end)
    return stop - rec - 4, fields[b"op"][1]
