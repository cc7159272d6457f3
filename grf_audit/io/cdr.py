"""Vectorised decoding (and encoding) of many messages that share one layout: ROS 2 CDR (XCDR1, plain CDR)
and ROS 1 serialisation.

A message type's byte layout depends only on its string lengths and sequence lengths. ``layout_of`` walks one
message (the template) with the type's field definitions and records where every numeric field lies and
which bytes are *structural* (encapsulation header, length prefixes, string bytes, padding). Every other
message of the topic whose length and structural bytes equal the template's has exactly the same layout, so
its numeric fields are read for all messages at once through a NumPy structured dtype laid over the rows.
The result is bit-identical to a per-message deserialiser (numbers are copied, never converted), and a
message that does not match simply becomes the template of a new group.

CDR rules followed (OMG CDR as used by ROS 2 / Fast-CDR and rosbags): a 4-byte encapsulation header
(``00 01`` little endian, ``00 00`` big endian) after which alignment counts from zero; primitives aligned to
their size (8 at most); a string is a uint32 length (including the NUL) aligned to 4, then its bytes; a
sequence is a uint32 count aligned to 4, then its elements, and a primitive sequence's elements are aligned
only when the sequence is not empty (rosbags and Fast-CDR agree on that). XCDR2 encapsulations lay out
differently and are rejected.

ROS 1 rules (roscpp serialisation, rosbags' ``deserialize_ros1``): no encapsulation header and no alignment,
little endian; a string is a uint32 byte count (no NUL) then its bytes; a sequence a uint32 count then its
elements; a fixed array its elements. Types are the bag's own definitions (its Header has ``uint32 seq``;
``time`` and ``duration`` are two 32-bit integers, as builtin_interfaces' Time and Duration).
"""

from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

PRIMITIVE_DTYPES = {
    "bool": "?",
    "byte": "u1",
    "char": "u1",
    "int8": "i1",
    "uint8": "u1",
    "int16": "i2",
    "uint16": "u2",
    "int32": "i4",
    "uint32": "u4",
    "int64": "i8",
    "uint64": "u8",
    "float32": "f4",
    "float64": "f8",
}
ENCAPSULATION_HEADER = 4
# Trailing bytes tolerated after the last field: DDS writers may pad the payload to a multiple of 4.
MAX_TRAILING_PAD = 7


class CdrError(ValueError):
    """A message does not fit its type's CDR layout (bad length prefix, truncated, unsupported encoding)."""


@dataclass(frozen=True)
class NumericField:
    name: str  # dotted path of the field, e.g. "header.stamp.sec", "orientation_covariance", "position"
    offset: int  # byte offset from the start of the message data (encapsulation header included)
    dtype: str  # NumPy dtype with byte order, e.g. "<f8"
    count: int  # number of elements
    is_array: bool  # array or sequence field (decoded as (n, count)); scalar fields decode as (n,)


@dataclass(frozen=True)
class Layout:
    """Where the numeric fields of one message shape lie; the shape's strings; its structural bytes."""

    type_name: str
    size: int
    little_endian: bool
    fields: tuple[NumericField, ...]
    strings: dict[str, str | tuple[str, ...]]  # string fields and string sequences, by dotted path
    structural: tuple[tuple[int, int], ...]  # [start, end) byte ranges that every matching message shares
    template: bytes

    def dtype(self) -> np.dtype:
        formats: list[object] = [f.dtype if not f.is_array else (f.dtype, (f.count,)) for f in self.fields]
        return np.dtype(
            {
                "names": [f.name for f in self.fields],
                "formats": formats,
                "offsets": [f.offset for f in self.fields],
                "itemsize": self.size,
            }
        )

    def matches(self, rows: NDArray[np.uint8]) -> NDArray[np.bool_]:
        """Which rows (n, size) share this layout's structural bytes."""
        ok = np.ones(rows.shape[0], dtype=bool)
        tmpl = np.frombuffer(self.template, dtype=np.uint8)
        for a, b in self.structural:
            ok &= (rows[:, a:b] == tmpl[a:b]).all(axis=1)
        return ok

    @functools.cached_property
    def padded_size(self) -> int:
        """The row width rounded up to 8 bytes: rows read that wide are compared 8 bytes at a time."""
        return -(-self.size // 8) * 8

    @functools.cached_property
    def _words(self) -> tuple[NDArray[np.intp], NDArray[np.uint64], NDArray[np.uint64]]:
        """The 8-byte words of a padded row that hold structural bytes, their template values and masks."""
        width = self.padded_size
        mask = np.zeros(width, dtype=np.uint8)
        for a, b in self.structural:
            mask[a:b] = 0xFF
        tmpl = np.zeros(width, dtype=np.uint8)
        tmpl[: self.size] = np.frombuffer(self.template, dtype=np.uint8)
        m64, t64 = mask.view("<u8"), tmpl.view("<u8")
        words = np.flatnonzero(m64)
        return words, t64[words] & m64[words], m64[words]

    def matches_padded(self, rows: NDArray[np.uint8]) -> NDArray[np.bool_]:
        """``matches`` for C-contiguous rows (n, padded_size) (the bytes past ``size`` are not looked at),
        comparing whole 8-byte words under a mask of the structural bytes: the same answer, far faster than
        one comparison per byte range when a row has long strings."""
        words, t64, m64 = self._words
        if words.size == 0:
            return np.ones(rows.shape[0], dtype=bool)
        w = rows.view("<u8")[:, words]
        w &= m64
        return (w == t64).all(axis=1)

    @functools.cached_property
    def padded_dtype(self) -> np.dtype:
        """``dtype`` laid over rows of ``padded_size`` bytes."""
        formats: list[object] = [f.dtype if not f.is_array else (f.dtype, (f.count,)) for f in self.fields]
        return np.dtype(
            {
                "names": [f.name for f in self.fields],
                "formats": formats,
                "offsets": [f.offset for f in self.fields],
                "itemsize": self.padded_size,
            }
        )

    def field(self, name: str) -> NumericField:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)


def decode_rows(layout: Layout, rows: NDArray[np.uint8]) -> dict[str, NDArray]:
    """Numeric fields of matching messages (rows (n, size), C-contiguous) as native-endian arrays."""
    rows = np.ascontiguousarray(rows)
    view = rows.view(layout.dtype()).reshape(rows.shape[0])
    out: dict[str, NDArray] = {}
    for f in layout.fields:
        out[f.name] = np.ascontiguousarray(view[f.name]).astype(
            np.dtype(f.dtype).newbyteorder("="), copy=False
        )
    return out


def encode_rows(layout: Layout, values: dict[str, NDArray], n: int) -> NDArray[np.uint8]:
    """n messages of the template's shape with the numeric fields set from ``values`` (others as template)."""
    rows = np.empty((n, layout.size), dtype=np.uint8)
    rows[:] = np.frombuffer(layout.template, dtype=np.uint8)
    view = rows.view(layout.dtype()).reshape(n)
    for name, v in values.items():
        view[name] = v
    return rows


def layout_of(store: Typestore, type_name: str, data: bytes | memoryview, ros1: bool = False) -> Layout:
    """Walk one serialised message (CDR, or ROS 1 when ``ros1``) and describe its layout (raises CdrError
    when it does not fit)."""
    data = bytes(data)
    if not ros1:
        if len(data) < ENCAPSULATION_HEADER:
            raise CdrError(f"message of {len(data)} bytes is shorter than the CDR encapsulation header")
        if data[0] != 0 or data[1] not in (0, 1):
            kind = int.from_bytes(data[:2], "big")
            raise CdrError(
                f"unsupported CDR encapsulation 0x{kind:04x} (only plain CDR 0x0000/0x0001; XCDR2 is not)"
            )
    walker = _Walker(store, data, little=ros1 or data[1] == 1, ros1=ros1)
    walker.struct(type_name, "")
    end = walker.pos + walker.start
    if not 0 <= len(data) - end <= (0 if ros1 else MAX_TRAILING_PAD):
        raise CdrError(f"{type_name} message is {len(data)} bytes but its fields end at byte {end}")
    numeric = sorted(walker.fields, key=lambda f: f.offset)
    structural: list[tuple[int, int]] = []
    cursor = 0
    for f in numeric:
        if f.offset > cursor:
            structural.append((cursor, f.offset))
        cursor = f.offset + np.dtype(f.dtype).itemsize * f.count
    if cursor < len(data):
        structural.append((cursor, len(data)))
    return Layout(
        type_name=type_name,
        size=len(data),
        little_endian=walker.little,
        fields=tuple(walker.fields),
        strings=walker.strings,
        structural=tuple(structural),
        template=data,
    )


class _Walker:
    """Walks a message body once, recording numeric field offsets and string values."""

    def __init__(self, store: Typestore, data: bytes, little: bool, ros1: bool = False) -> None:
        self.store = store
        self.ros1 = ros1
        self.start = 0 if ros1 else ENCAPSULATION_HEADER  # where the body (and CDR's alignment) begins
        self.body = memoryview(data)[self.start :]
        self.little = little
        self.bo = "<" if little else ">"
        self.pos = 0
        self.fields: list[NumericField] = []
        self.strings: dict[str, str | tuple[str, ...]] = {}

    def _align(self, n: int) -> None:
        if not self.ros1:
            self.pos = (self.pos + n - 1) & -n

    def _need(self, nbytes: int, what: str) -> None:
        if self.pos + nbytes > len(self.body):
            raise CdrError(
                f"field {what!r} needs bytes up to {self.pos + nbytes + self.start}, "
                f"message has {len(self.body) + self.start}"
            )

    def _u32(self, what: str) -> int:
        self._align(4)
        self._need(4, what)
        (v,) = struct.unpack_from(self.bo + "I", self.body, self.pos)
        self.pos += 4
        return int(v)

    def _string(self, what: str) -> str:
        n = self._u32(what)
        if n == 0 and not self.ros1:
            raise CdrError(f"string {what!r} has length 0 (CDR strings count their NUL)")
        self._need(n, what)
        raw = bytes(self.body[self.pos : self.pos + n - (0 if self.ros1 else 1)])
        self.pos += n
        return raw.decode("utf-8", errors="replace")

    def _primitives(self, typ: str, count: int, name: str, is_array: bool) -> None:
        code = PRIMITIVE_DTYPES.get(typ)
        if code is None:
            raise CdrError(f"field {name!r} has unsupported type {typ!r}")
        size = np.dtype(code).itemsize
        if count:
            self._align(size)
        self._need(size * count, name)
        dtype = code if size == 1 else self.bo + code
        self.fields.append(NumericField(name, self.pos + self.start, dtype, count, is_array))
        self.pos += size * count

    def struct(self, type_name: str, prefix: str) -> None:
        try:
            fields = self.store.fielddefs[type_name][1]
        except KeyError as err:
            raise CdrError(f"message type {type_name!r} has no definition") from err
        for fname, desc in fields:
            if fname == "structure_needs_at_least_one_member":
                self._primitives("uint8", 1, prefix + fname, False)
                continue
            self.field(desc, prefix + fname)

    def field(self, desc: tuple, name: str) -> None:
        kind = desc[0]
        if kind == Nodetype.BASE:
            typ = desc[1][0]
            if typ == "string":
                self.strings[name] = self._string(name)
            else:
                self._primitives(typ, 1, name, False)
        elif kind == Nodetype.NAME:
            self.struct(desc[1], name + ".")
        elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            sub, length = desc[1]
            if kind == Nodetype.SEQUENCE:
                length = self._u32(name)
                # A count the message cannot hold is corruption, not a huge allocation.
                if length > len(self.body):
                    raise CdrError(
                        f"sequence {name!r} claims {length} elements in a {len(self.body)}-byte message"
                    )
            if sub[0] == Nodetype.BASE and sub[1][0] == "string":
                self.strings[name] = tuple(self._string(f"{name}[{i}]") for i in range(length))
            elif sub[0] == Nodetype.BASE:
                self._primitives(sub[1][0], length, name, True)
            else:
                for i in range(length):
                    self.field(sub, f"{name}[{i}]")
        else:
            raise CdrError(f"field {name!r} has an unsupported node type {kind!r}")
