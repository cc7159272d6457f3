"""Fast reading of MCAP files: message offsets from the chunks' MessageIndex records, NumPy over the chunks.

The summary section (schemas, channels, statistics, chunk and metadata indexes) is read with ``mcap``'s
reader. Then, per chunk, the MessageIndex records after it give every message's offset and log time; the
chunk is decompressed once (CRC checked), the message record headers at those offsets are checked as one
array (opcode, channel, length inside the chunk), and each wanted channel's message data are handed to its
``ChannelDecoder`` as offsets into the chunk. Python runs per chunk and per message *shape*, not per message.

Files without a summary or without message indexes (valid MCAP, e.g. written by a streaming recorder) are
read record by record instead: slower, same result.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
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

from ..types import I64
from .decode import ChannelDecoder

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
            self._indexes = [self._read_message_index(ci) for ci in self.chunk_indexes]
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

    def _read_message_index(self, ci: ChunkIndex) -> dict[int, tuple[I64, I64]]:
        """channel id -> (log times, offsets in the decompressed chunk) of one chunk."""
        if not ci.message_index_offsets:
            return {}
        start = min(ci.message_index_offsets.values())
        self.f.seek(start)
        region = self.f.read(ci.message_index_length)
        if len(region) != ci.message_index_length:
            raise McapFormatError(f"message index at byte {start} runs past the end of the file")
        out: dict[int, tuple[I64, I64]] = {}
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
                pairs = np.frombuffer(region, dtype="<u8", count=nbytes // 8, offset=body + 6).reshape(-1, 2)
                # File order is recording order (the out-of-order check needs it); writers may index by time.
                o = np.argsort(pairs[:, 1], kind="stable")
                out[cid] = (pairs[o, 0].astype(np.int64), pairs[o, 1].astype(np.int64))
            pos = body + length
        return out

    def channel_times(self) -> dict[int, ChannelTimes]:
        """Count, first and last log time of every channel's messages."""
        acc: dict[int, list[I64]] = {}
        if self._stream_messages is not None:
            for cid, msgs in self._stream_messages.items():
                acc[cid] = [np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))]
        else:
            for idx in self._indexes:
                for cid, (t, _) in idx.items():
                    acc.setdefault(cid, []).append(t)
        out = {}
        for cid in self.channels:
            ts = [t for t in acc.get(cid, []) if t.size]
            if ts:
                out[cid] = ChannelTimes(
                    int(sum(t.size for t in ts)), int(min(t.min() for t in ts)), int(max(t.max() for t in ts))
                )
            else:
                out[cid] = ChannelTimes(0, 0, 0)
        return out

    def chunk_data(self, ci: ChunkIndex) -> NDArray[np.uint8]:
        """The decompressed records of one chunk (CRC checked when the writer gave one)."""
        self.f.seek(ci.chunk_start_offset)
        raw = self.f.read(ci.chunk_length)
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
        return np.frombuffer(out, dtype=np.uint8)

    def read(self, decoders: dict[int, ChannelDecoder]) -> None:
        """Feed every message of the channels in ``decoders`` to its decoder, chunk by chunk in time order."""
        for _ in self.read_batches(lambda: decoders, set(decoders)):
            pass

    def read_batches(
        self, new_decoders: Callable[[], dict[int, ChannelDecoder]], channels: set[int]
    ) -> Iterator[dict[int, ChannelDecoder]]:
        """Decode the messages of ``channels`` one chunk at a time: for each chunk, fresh decoders from
        ``new_decoders()`` receive its messages and are yielded (a file without chunk indexes: one batch)."""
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
        # Chunks are decoded a few MB at a time: an MCAP chunk holds ~100 messages of a topic, and the
        # decoder's cost is per call (measured on a 10-minute trial: 2.4 -> 0.6 s).
        pending: list[tuple[NDArray[np.uint8], dict[int, tuple[I64, I64, I64]]]] = []
        size = 0
        for ci, idx in zip(self.chunk_indexes, self._indexes, strict=True):
            if not any(cid in idx for cid in channels):
                continue
            buf = self.chunk_data(ci)
            located = {
                cid: self._locate(buf, offsets, cid, ci.chunk_start_offset)
                for cid, (_, offsets) in idx.items()
                if cid in channels and offsets.size
            }
            pending.append((buf, located))
            size += buf.size
            if size >= _BATCH_BYTES:
                yield self._decode_batch(pending, new_decoders())
                pending, size = [], 0
        if pending:
            yield self._decode_batch(pending, new_decoders())

    @staticmethod
    def _decode_batch(
        parts: list[tuple[NDArray[np.uint8], dict[int, tuple[I64, I64, I64]]]],
        decoders: dict[int, ChannelDecoder],
    ) -> dict[int, ChannelDecoder]:
        """Feed the messages of several decompressed chunks (in file order) to the decoders in one call each."""
        buf = parts[0][0] if len(parts) == 1 else np.concatenate([p[0] for p in parts])
        starts = np.cumsum([0] + [p[0].size for p in parts[:-1]])
        for cid in decoders:
            pieces = [
                (b + loc[cid][0], loc[cid][1], loc[cid][2])
                for b, (_, loc) in zip(starts, parts, strict=True)
                if cid in loc
            ]
            if not pieces:
                continue
            offs, lens, logs = (np.concatenate(x) for x in zip(*pieces, strict=True))
            decoders[cid].add(buf, offs, lens, logs)
        return decoders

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


LIBRARY_ERRORS = (
    McapError,
    CRCValidationError,
    struct.error,
    EOFError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
)
