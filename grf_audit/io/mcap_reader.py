"""Fast reading of MCAP files: message offsets from the chunks' MessageIndex records, NumPy over the chunks.

The summary section (schemas, channels, statistics, chunk and metadata indexes) is read with ``mcap``'s
reader, and every chunk's MessageIndex records are checked once, keeping only per-channel counts and spans.
Then a thread reads the chunks in order, decompresses them (CRC checked) into a few recycled batch buffers
(~4 MB of decompressed records each) and reads their message indexes again, a batch ahead of the decoding
(zstd and zlib release the GIL, so the two share the machine's cores). Per batch, the message record headers
of all wanted channels are checked as one array (opcode, channel, length inside the chunk), and each
channel's message data are handed to its ``ChannelDecoder`` as offsets into the batch buffer. Python runs per
batch and per message *shape*, not per message, and memory holds a few batches, not the file's index.

Files without a summary or without message indexes (valid MCAP, e.g. written by a streaming recorder) are
read record by record instead: slower, same result (and held in memory whole).
"""

from __future__ import annotations

import queue
import struct
import sys
import threading
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, ChunkIndex, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from grf_audit.io.decode import ChannelDecoder
from grf_audit.types import I64

MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK, _OP_MESSAGE, _OP_MESSAGE_INDEX = 0x06, 0x05, 0x07
_MSG_HEADER = np.dtype(
    [("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)
# Chunk record up to its compression string: opcode, length, start, end, uncompressed size, CRC, its length.
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_MSG_FIELDS = 22  # channel id, sequence, log time, publish time: the Message record before its data


class McapFormatError(ValueError):
    """The file breaks the MCAP format (one line, for InputError)."""


@dataclass(frozen=True)
class ChannelTimes:
    """Log times of one channel's messages, from the message indexes (no decompression needed)."""

    count: int
    first_ns: int
    last_ns: int


class McapFile:
    """An open MCAP file: its summary, channels and schemas, and fast access to messages by channel."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.f: IO[bytes] = open(self.path, "rb")  # noqa: SIM115 - closed by close()/__exit__
        try:
            self._open()
        except BaseException:
            self.f.close()
            raise

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.f.close()

    def _open(self) -> None:
        size = self.path.stat().st_size
        head = self.f.read(8)
        if head != MAGIC:
            raise McapFormatError("not an MCAP file (bad magic)")
        self.f.seek(max(0, size - 8))
        if size < 16 or self.f.read(8) != MAGIC:
            raise McapFormatError(f"truncated MCAP file: no footer magic at its end ({size} bytes)")
        self.f.seek(0)
        reader = make_reader(self.f)
        self.header = reader.get_header()
        summary = reader.get_summary()
        self.indexed = bool(summary is not None and summary.chunk_indexes and summary.statistics is not None)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunk_indexes: list[ChunkIndex] = []
        self._stream_messages: dict[int, list[Message]] | None = None
        if summary is not None:
            self.schemas = dict(summary.schemas)
            self.channels = dict(summary.channels)
            self.chunk_indexes = sorted(
                summary.chunk_indexes, key=lambda c: (c.message_start_time, c.chunk_start_offset)
            )
        if summary is not None and summary.metadata_indexes:
            self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        else:
            self.metadata = {}
        if self.indexed and all(
            c.message_index_offsets or c.uncompressed_size == 0 for c in self.chunk_indexes
        ):
            self._check_message_indexes()
        else:
            self._scan()

    # --- unindexed files: one pass over every record ------------------------------------------------------

    def _scan(self) -> None:
        self.indexed = False
        self.f.seek(0)
        messages: dict[int, list[Message]] = {}
        metadata: dict[str, dict[str, str]] = {}
        try:
            records = list(StreamReader(self.f, skip_magic=False, validate_crcs=True).records)
        except CRCValidationError as err:
            raise McapFormatError(f"corrupted MCAP record (CRC mismatch): {err}") from None
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Message):
                messages.setdefault(rec.channel_id, []).append(rec)
            elif isinstance(rec, Metadata):
                metadata[rec.name] = dict(rec.metadata)
        self.metadata = metadata
        for cid in messages:
            if cid not in self.channels:
                raise McapFormatError(f"messages on channel id {cid}, which no Channel record defines")
        self._stream_messages = messages

    # --- indexed files --------------------------------------------------------------------------------------

    def _check_message_indexes(self) -> None:
        """Check every chunk's message index once, keeping only what the summary needs of it: which channels
        each chunk holds, and per channel the count and first and last log time. The offsets themselves are
        read again chunk by chunk as the chunks are decoded, so that memory does not grow with the log
        (16 bytes per message for the whole file otherwise)."""
        times: dict[int, list[int]] = {}  # channel id -> [count, first, last] over its non-empty records
        self._chunk_channels: list[frozenset[int]] = []
        for ci in self.chunk_indexes:
            present = []
            for cid, pairs in self._message_index_records(ci):
                present.append(cid)
                if pairs.shape[0]:
                    t = pairs[:, 0].astype(np.int64)
                    lo, hi = int(t.min()), int(t.max())
                    acc = times.get(cid)
                    if acc is None:
                        times[cid] = [pairs.shape[0], lo, hi]
                    else:
                        acc[0] += pairs.shape[0]
                        acc[1], acc[2] = min(acc[1], lo), max(acc[2], hi)
            self._chunk_channels.append(frozenset(present))
        self._times = times

    def _message_index_records(self, ci: ChunkIndex) -> Iterator[tuple[int, NDArray[np.uint64]]]:
        """The MessageIndex records after one chunk, checked: (channel id, (n, 2) log time / offset pairs)."""
        if not ci.message_index_offsets:
            return
        start = min(ci.message_index_offsets.values())
        self.f.seek(start)
        region = self.f.read(ci.message_index_length)
        if len(region) != ci.message_index_length:
            raise McapFormatError(f"message index at byte {start} runs past the end of the file")
        pos = 0
        while pos + 9 <= len(region):
            op, length = struct.unpack_from("<BQ", region, pos)
            body = pos + 9
            if body + length > len(region):
                raise McapFormatError(f"message index record at byte {start + pos} runs past its region")
            if op == _OP_MESSAGE_INDEX:
                cid, nbytes = struct.unpack_from("<HI", region, body)
                if nbytes % 16 or 6 + nbytes > length:
                    raise McapFormatError(f"malformed message index for channel {cid} at byte {start + pos}")
                yield (
                    cid,
                    np.frombuffer(region, dtype="<u8", count=nbytes // 8, offset=body + 6).reshape(-1, 2),
                )
            pos = body + length

    def _read_message_index(self, ci: ChunkIndex) -> dict[int, tuple[I64, I64]]:
        """channel id -> (log times, offsets in the decompressed chunk) of one chunk."""
        out: dict[int, tuple[I64, I64]] = {}
        for cid, pairs in self._message_index_records(ci):
            # File order is recording order (the out-of-order check needs it); writers may index by time.
            offsets = pairs[:, 1]
            if offsets.size < 2 or (offsets[1:] >= offsets[:-1]).all():  # already in file order
                out[cid] = (pairs[:, 0].astype(np.int64), offsets.astype(np.int64))
                continue
            o = np.argsort(offsets, kind="stable")
            out[cid] = (pairs[o, 0].astype(np.int64), pairs[o, 1].astype(np.int64))
        return out

    def channel_times(self) -> dict[int, ChannelTimes]:
        """Count, first and last log time of every channel's messages."""
        out = {}
        if self._stream_messages is not None:
            acc: dict[int, list[I64]] = {}
            for cid, msgs in self._stream_messages.items():
                acc[cid] = [np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))]
            for cid in self.channels:
                ts = [t for t in acc.get(cid, []) if t.size]
                if ts:
                    out[cid] = ChannelTimes(
                        int(sum(t.size for t in ts)),
                        int(min(t.min() for t in ts)),
                        int(max(t.max() for t in ts)),
                    )
                else:
                    out[cid] = ChannelTimes(0, 0, 0)
            return out
        for cid in self.channels:
            agg = self._times.get(cid)
            out[cid] = ChannelTimes(*agg) if agg is not None else ChannelTimes(0, 0, 0)
        return out

    def chunk_data(self, ci: ChunkIndex) -> NDArray[np.uint8]:
        """The decompressed records of one chunk (CRC checked when the writer gave one)."""
        return np.frombuffer(self._chunk_bytes(self.f, ci), dtype=np.uint8)

    @staticmethod
    def _chunk_bytes(f: IO[bytes], ci: ChunkIndex) -> bytes:
        f.seek(ci.chunk_start_offset)
        raw = f.read(ci.chunk_length)
        at = ci.chunk_start_offset
        if len(raw) != ci.chunk_length or len(raw) < _CHUNK_HEAD.size:
            raise McapFormatError(f"chunk at byte {at} runs past the end of the file")
        op, _length, _t0, _t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(raw, 0)
        if op != _OP_CHUNK:
            raise McapFormatError(
                f"chunk index points at byte {at}, which holds no chunk (opcode 0x{op:02x})"
            )
        pos = _CHUNK_HEAD.size
        compression = raw[pos : pos + clen].decode("utf-8", errors="replace")
        pos += clen
        (dlen,) = struct.unpack_from("<Q", raw, pos)
        pos += 8
        data = raw[pos : pos + dlen]
        if len(data) != dlen:
            raise McapFormatError(f"chunk at byte {at} is truncated")
        try:
            if compression == "zstd":
                # The GIL is released while zstd decompresses: the prefetch thread runs beside the decoding.
                out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
            elif compression == "lz4":
                out = lz4.frame.decompress(data)
            elif compression == "":
                out = data
            else:
                raise McapFormatError(f"chunk at byte {at} uses unsupported compression {compression!r}")
        except (zstandard.ZstdError, RuntimeError) as err:
            raise McapFormatError(f"chunk at byte {at} does not decompress ({compression}): {err}") from None
        if len(out) != usize:
            raise McapFormatError(f"chunk at byte {at} decompresses to {len(out)} bytes, expected {usize}")
        if crc and zlib.crc32(out) != crc:
            raise McapFormatError(f"chunk at byte {at} is corrupted (CRC mismatch)")
        return out

    def read(self, decoders: dict[int, ChannelDecoder]) -> None:
        """Feed every message of the channels in ``decoders`` to its decoder, chunk by chunk in time order."""
        for _ in self.read_batches(lambda: decoders, set(decoders)):
            pass

    def _todo(self, channels: set[int]) -> list[ChunkIndex]:
        """The chunks that hold messages of ``channels``, in file order."""
        return [
            ci
            for ci, present in zip(self.chunk_indexes, self._chunk_channels, strict=True)
            if not present.isdisjoint(channels)
        ]

    def read_batches(
        self,
        new_decoders: Callable[[], dict[int, ChannelDecoder]],
        channels: set[int],
    ) -> Iterator[dict[int, ChannelDecoder]]:
        """Decode the messages of ``channels`` a few chunks at a time: for each batch of chunks, fresh decoders
        from ``new_decoders()`` receive its messages and are yielded (a file without chunk indexes: one batch)."""
        if not channels:
            return
        if self._stream_messages is not None:
            decoders = new_decoders()
            for cid in channels:
                msgs = self._stream_messages.get(cid, [])
                decoders[cid].add_bytes(
                    [m.data for m in msgs], np.array([m.log_time for m in msgs], dtype=np.int64)
                )
            yield decoders
            return
        todo = self._todo(channels)
        # A thread reads and decompresses the next batch while this one is decoded and spilled (zstd and
        # zlib release the GIL); its batches come in file order, so errors surface in the same order, after
        # the same earlier work, as when everything ran here.
        with _Prefetch(self, todo, _THREADED) as batches:
            for batch in batches:
                located = self._locate_batch(batch, channels)
                if batch.error is not None:
                    raise batch.error
                decoders = new_decoders()
                for cid, dec in decoders.items():
                    if cid in located:
                        dec.add(batch.buf, *located[cid])
                yield decoders

    def _locate_batch(self, batch: _Batch, channels: set[int]) -> dict[int, tuple[I64, I64, I64]]:
        """channel id -> data offsets (in the batch buffer), data lengths and log times of its messages in
        the batch's chunks, in file order. The Message records of all channels are checked as one array;
        where anything looks wrong, chunk by chunk (``_locate``) to raise the error the first bad chunk
        gives."""
        # Channel by channel, then chunk by chunk: each channel's messages end up in one stretch.
        pieces: dict[int, list[tuple[int, I64]]] = {}
        for k, ci_idx in enumerate(batch.indexes):
            for cid, (_, offsets) in ci_idx.items():
                if cid in channels and offsets.size:
                    pieces.setdefault(cid, []).append((k, offsets))
        if not pieces:
            return {}
        flat = [p for parts in pieces.values() for p in parts]
        counts = [p[1].size for p in flat]
        local = np.concatenate([p[1] for p in flat])
        chunk_of = np.repeat(np.array([p[0] for p in flat], dtype=np.intp), counts)
        limit = np.asarray(batch.sizes, dtype=np.int64)[chunk_of]
        at = local + np.asarray(batch.bases, dtype=np.int64)[chunk_of]
        # Stricter than _locate (no sum that could overflow): anything it flags is looked at again there.
        if ((local < 0) | (local > limit - _MSG_HEADER.itemsize)).any():
            return self._locate_by_chunk(batch, channels)
        heads = _gather_records(batch.buf, at, _MSG_HEADER)
        expect = np.repeat(
            np.array([c for c, parts in pieces.items() for _ in parts], dtype=np.uint16), counts
        )
        bad = heads["op"] != _OP_MESSAGE
        bad |= heads["channel"] != expect
        # length < 22 or local + 9 + length > chunk size, in one unsigned comparison: a length below 22
        # (or one past 2**63) wraps to a huge number; room (chunk size - local - 31) is never negative here.
        room = limit - local - _MSG_HEADER.itemsize
        bad |= (heads["len"] - np.uint64(_MSG_FIELDS)) > room.view(np.uint64)
        if bad.any():
            return self._locate_by_chunk(batch, channels)
        at += _MSG_HEADER.itemsize
        length = heads["len"].astype(np.int64) - _MSG_FIELDS
        log = heads["log"].astype(np.int64)
        out: dict[int, tuple[I64, I64, I64]] = {}
        start = 0
        for cid, parts in pieces.items():
            end = start + sum(p[1].size for p in parts)
            out[cid] = (at[start:end], length[start:end], log[start:end])
            start = end
        return out

    def _locate_by_chunk(self, batch: _Batch, channels: set[int]) -> dict[int, tuple[I64, I64, I64]]:
        located: dict[int, list[tuple[I64, I64, I64]]] = {}
        for ci, base, size, ci_idx in zip(batch.chunks, batch.bases, batch.sizes, batch.indexes, strict=True):
            chunk = batch.buf[base : base + size]
            for cid, (_, offsets) in ci_idx.items():
                if cid in channels and offsets.size:
                    offs, lens, logs = self._locate(chunk, offsets, cid, ci.chunk_start_offset)
                    located.setdefault(cid, []).append((base + offs, lens, logs))
        return {
            cid: tuple(np.concatenate(x) for x in zip(*parts, strict=True))  # type: ignore[misc]
            for cid, parts in located.items()
        }

    @staticmethod
    def _locate(buf: NDArray[np.uint8], offsets: I64, cid: int, chunk_at: int) -> tuple[I64, I64, I64]:
        """Check the Message records at ``offsets``; their data offsets, data lengths and log times."""
        if offsets.min() < 0 or offsets.max() + _MSG_HEADER.itemsize > buf.size:
            raise McapFormatError(f"chunk at byte {chunk_at}: message index points outside the chunk")
        heads = np.ascontiguousarray(sliding_window_view(buf, _MSG_HEADER.itemsize)[offsets]).view(
            _MSG_HEADER
        )[:, 0]
        length = heads["len"].astype(np.int64)
        bad = (heads["op"] != _OP_MESSAGE) | (heads["channel"] != cid) | (length < _MSG_FIELDS)
        bad |= offsets + 9 + length > buf.size
        if bad.any():
            at = int(offsets[np.flatnonzero(bad)[0]])
            raise McapFormatError(
                f"chunk at byte {chunk_at}: no valid message of channel {cid} at offset {at}"
            )
        return offsets + _MSG_HEADER.itemsize, length - _MSG_FIELDS, heads["log"].astype(np.int64)

    def iter_channel_ids(self) -> Iterator[int]:
        return iter(sorted(self.channels))


_BATCH_BYTES = 4 << 20  # decompressed bytes decoded at a time


def _gather_records(buf: NDArray[np.uint8], at: I64, dtype: np.dtype) -> NDArray[np.void]:
    """The records of ``dtype`` starting at the byte offsets ``at`` of ``buf`` (every one inside it), as one
    array: indexing a view with one item starting at every byte copies each record in one piece."""
    every_byte = np.ndarray(
        (buf.shape[0] - dtype.itemsize + 1,),
        dtype=np.dtype((np.void, dtype.itemsize)),
        buffer=buf,
        strides=(1,),
    )
    return every_byte[at].view(dtype)


_BUFFERS = 3  # batch buffers: one being decoded, one ready, one being filled
_THREADED = True  # read ahead in a thread (False: the same work inline, for comparison)
_PAD = 8  # zero bytes after a batch's data: room for reads rounded up to 8 bytes past the last message


@dataclass
class _Batch:
    """Consecutive decompressed chunks in one buffer (``bases``: where each starts), and their message
    indexes; ``error``: what stopped the reading at the next chunk (raised once these are checked)."""

    chunks: list[ChunkIndex] = field(default_factory=list)
    bases: list[int] = field(default_factory=list)
    sizes: list[int] = field(default_factory=list)
    indexes: list[dict[int, tuple[I64, I64]]] = field(default_factory=list)
    buf: NDArray[np.uint8] = field(default_factory=lambda: np.zeros(_PAD, dtype=np.uint8))
    error: BaseException | None = None


class _Stopped(Exception):
    """The consumer has gone: the prefetch thread ends."""


_END = object()


class _Prefetch:
    """Reads, decompresses and checks the chunks ``todo`` a batch ahead of the consumer, in a thread.

    Batches are cut exactly where the single-threaded reader cut them (at ``_BATCH_BYTES`` of decompressed
    data), since what a batch holds decides the order in which new message shapes are met. Buffers are
    recycled: a batch's buffer goes back to the pool when the consumer asks for the next batch, unless
    something still refers to it. ``threaded=False`` does the same work in the consumer's thread."""

    def __init__(self, mf: McapFile, todo: list[ChunkIndex], threaded: bool = True) -> None:
        self._mf = mf
        self._todo = todo
        self._ready: queue.Queue[object] = queue.Queue(maxsize=1)
        self._free: queue.Queue[NDArray[np.uint8]] = queue.Queue()
        for _ in range(_BUFFERS):
            self._free.put(np.zeros(0, dtype=np.uint8))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._inline: Iterator[_Batch] | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="grf_audit-mcap-prefetch", daemon=True)
        else:
            self._inline = self._batches()
        self._current: _Batch | None = None

    def __enter__(self) -> _Prefetch:
        if self._thread is not None:
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                try:
                    self._ready.get(timeout=0.05)
                except queue.Empty:
                    pass
            self._thread.join()
        self._current = None

    def __iter__(self) -> Iterator[_Batch]:
        return self

    def __next__(self) -> _Batch:
        self._recycle()
        if self._inline is not None:
            self._current = next(self._inline)
            return self._current
        while True:
            try:
                item = self._ready.get(timeout=0.5)
                break
            except queue.Empty:
                if self._thread is not None and not self._thread.is_alive() and self._ready.empty():
                    raise RuntimeError("the MCAP read-ahead thread ended without a word") from None
        if item is _END:
            raise StopIteration
        assert isinstance(item, _Batch)
        self._current = item
        return item

    def _recycle(self) -> None:
        if self._current is None:
            return
        buf, self._current.buf = self._current.buf, np.zeros(_PAD, dtype=np.uint8)
        self._current = None
        # Only a buffer nothing else refers to (no view of it kept by a decoder) is written over.
        self._free.put(buf if sys.getrefcount(buf) <= 2 else np.zeros(0, dtype=np.uint8))

    def _buffer(self) -> NDArray[np.uint8]:
        while not self._stop.is_set():
            try:
                return self._free.get(timeout=0.05)
            except queue.Empty:
                pass
        raise _Stopped

    def _run(self) -> None:
        try:
            for batch in self._batches():
                self._put(batch)
            self._put(_END)
        except _Stopped:
            pass
        except BaseException as err:  # noqa: BLE001 - e.g. MemoryError: raised in the consumer, not lost
            try:
                self._put(_Batch(error=err))
            except _Stopped:
                pass

    def _put(self, item: object) -> None:
        while not self._stop.is_set():
            try:
                self._ready.put(item, timeout=0.05)
                return
            except queue.Full:
                pass
        raise _Stopped

    def _batches(self) -> Iterator[_Batch]:
        batch = _Batch(buf=self._buffer())
        total = 0
        for ci in self._todo:
            try:
                data = McapFile._chunk_bytes(self._mf.f, ci)
                idx = self._mf._read_message_index(ci)
            except BaseException as err:  # noqa: BLE001 - handed to the consumer, raised there
                batch.error = err
                break
            need = total + len(data) + _PAD
            if need > batch.buf.size:
                grown = np.empty(max(need, 2 * _BATCH_BYTES, 2 * batch.buf.size), dtype=np.uint8)
                grown[:total] = batch.buf[:total]
                batch.buf = grown
            batch.buf[total : total + len(data)] = np.frombuffer(data, dtype=np.uint8)
            batch.chunks.append(ci)
            batch.bases.append(total)
            batch.sizes.append(len(data))
            batch.indexes.append(idx)
            total += len(data)
            del data
            if total >= _BATCH_BYTES:
                batch.buf[total : total + _PAD] = 0
                yield batch
                batch, total = _Batch(buf=self._buffer()), 0
        if batch.chunks or batch.error is not None:
            batch.buf[total : total + _PAD] = 0
            yield batch


LIBRARY_ERRORS = (
    McapError,
    CRCValidationError,
    struct.error,
    EOFError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
)
