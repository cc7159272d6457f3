"""The messages of a ROS 1 bag (format 2.0) in batches of whole chunks, located with NumPy.

rosbags' rosbag1 ``Reader`` opens the bag: its connections (each with the message definition it was recorded
with) and the index of every message (log time, chunk, offset in the decompressed chunk). Its message
iterator parses each record header in Python; here a batch of chunks is decompressed once and the data of all
the batch's indexed messages are found as arrays. A message data record is a uint32 header length, the
header's fields (``op=0x02``, ``conn``, ``time``, each a uint32 length then ``name=value``), a uint32 data
length and the data. A writer lays every message header out alike, so where a record has the first
message's header length and its ``op=0x02`` field at the same place it is a message record; any other
(an index entry that points at a connection record before its message, as rosbags allows) is walked
record by record.

Within a batch each topic's messages are in log time order (stable: a topic's connections merged), as
rosbags' iterator yields them; batches follow the chunks' order in the file.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from grf_audit.io.decode import ChannelDecoder
from grf_audit.types import I64

_BATCH_BYTES = 4 << 20  # decompressed bytes decoded at a time (as the MCAP reader's batches)
_OP_FIELD = b"\x04\x00\x00\x00op="
_OP_MESSAGE, _OP_CONNECTION = 2, 7


class BagError(ValueError):
    """The bag's records do not fit its index (one line, for InputError)."""


@dataclass(frozen=True)
class Batch:
    """Messages of whole chunks: per topic, data offsets and lengths into ``buf`` and log times."""

    buf: NDArray[np.uint8]  # decompressed chunks, 8 zero bytes after the last (rows read 8 bytes wide)
    messages: dict[str, tuple[I64, I64, I64]]  # topic -> (offsets, lengths, log times ns)

    def add_to(self, topic: str, decoder: ChannelDecoder) -> None:
        decoder.add(self.buf, *self.messages[topic])


def index(reader: Any) -> dict[int, NDArray[np.int64]]:
    """Connection id -> (n, 3) array of its messages' (log time ns, chunk position, offset in the chunk),
    from rosbags' index (sorted by time) of an open rosbag1 ``Reader``."""
    out = {}
    for c in reader.connections:
        entries = reader.indexes.get(c.id, ())
        flat = itertools.chain.from_iterable(entries)
        out[c.id] = np.fromiter(flat, dtype=np.int64, count=3 * len(entries)).reshape(-1, 3)
    return out


def batches(reader: Any, path: Path, topics: dict[str, list[NDArray[np.int64]]]) -> Iterator[Batch]:
    """The messages of ``topics`` (topic -> the ``index`` of each of its connections) of an open rosbags
    rosbag1 ``Reader``."""
    index = {t: np.concatenate([np.zeros((0, 3), np.int64), *rows]) for t, rows in topics.items()}
    chunks = np.unique(np.concatenate([np.zeros(0, np.int64), *(e[:, 1] for e in index.values())]))
    # Batches of consecutive chunks, cut at every _BATCH_BYTES of compressed data.
    sizes = np.array([reader.chunks[int(p)].datasize for p in chunks], dtype=np.int64)
    batch_of = (np.cumsum(sizes) - sizes) // _BATCH_BYTES
    ids = np.unique(batch_of)
    cuts = {}
    for topic, e in index.items():
        bid = batch_of[np.searchsorted(chunks, e[:, 1])]
        by_time = np.argsort(e[:, 0], kind="stable")
        order = by_time[np.argsort(bid[by_time], kind="stable")]  # by batch, then time
        index[topic] = e[order]
        cuts[topic] = np.searchsorted(bid[order], np.append(ids, ids[-1] + 1 if ids.size else 0))
    with open(path, "rb") as f:
        for k, b in enumerate(ids.tolist()):
            pos = chunks[batch_of == b]
            parts, base, end, total = [], [], [], 0
            for p in pos.tolist():
                chunk = reader.chunks[p]
                f.seek(chunk.datapos)
                parts.append(chunk.decompressor(f.read(chunk.datasize)))
                base.append(total)
                total += len(parts[-1])
                end.append(total)
            buf = np.frombuffer(b"".join([*parts, bytes(8)]), dtype=np.uint8)
            bounds = (pos, np.array(base, dtype=np.int64), np.array(end, dtype=np.int64))
            yield Batch(
                buf,
                {t: _locate(buf, e[cuts[t][k] : cuts[t][k + 1]], bounds) for t, e in index.items()},
            )


def _locate(
    buf: NDArray[np.uint8], entries: NDArray[np.int64], chunks: tuple[I64, I64, I64]
) -> tuple[I64, I64, I64]:
    """Data offsets into ``buf``, data lengths and log times of index entries of the batch's chunks
    (``chunks``: their positions in the file, sorted, and where each begins and ends in ``buf``)."""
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
        hl, op_at = _header(buf, first, int(chunk_end[0]))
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
        hl, _ = _header(buf, msg, int(chunk_end[i]))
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
    """The header fields of the record at ``rec`` (name -> value, offset in the header) and where its
    header ends (its data length follows, inside the chunk)."""
    hl = _u32_at(buf, rec)
    stop = rec + 4 + hl
    if stop + 4 > end:
        raise BagError("a record header runs past the end of its chunk")
    out, at = {}, rec + 4
    while at < stop:
        n = _u32_at(buf, at)
        if at + 4 + n > stop:
            raise BagError("a record header field runs past its header")
        name, sep, value = bytes(buf[at + 4 : at + 4 + n]).partition(b"=")
        if not sep:
            raise BagError("a record header field has no '='")
        out[name] = (value, at - rec - 4)
        at += 4 + n
    return out, stop


def _message_record(buf: NDArray[np.uint8], rec: int, end: int) -> int:
    """The message data record at ``rec``, or after the connection records that precede it there."""
    while True:
        fields, stop = _fields(buf, rec, end)
        op = fields.get(b"op", (b"", 0))[0]
        if op == bytes([_OP_MESSAGE]):
            return rec
        if op != bytes([_OP_CONNECTION]):
            raise BagError("an index entry points at neither a message nor a connection record")
        n = _u32_at(buf, stop)
        rec = stop + 4 + n
        if rec + 4 > end:
            raise BagError("a connection record runs past the end of its chunk")


def _header(buf: NDArray[np.uint8], rec: int, end: int) -> tuple[int, int]:
    """The header length of the message record at ``rec`` and where its ``op`` field is in the header."""
    fields, stop = _fields(buf, rec, end)
    return stop - rec - 4, fields[b"op"][1]
