"""The per-frame results of a streaming audit, kept on disk column by column until the trial is complete.

A streaming audit estimates a trial window by window (``grf_audit.stream``); what the later stages need of
every frame (each sensor channel's measured and expected values, the feet's estimated wrenches and point
forces, the sensors' readings in the sole frame, the total force) is appended here, one raw file per column.
Those stages then load one column, or one channel, at a time (``load``, ``LazyArray``), so that memory holds a
window and a column, not the trial. Small per-frame arrays (stamps, contact flags, phases) stay in memory.
"""

from __future__ import annotations

import ctypes
import os
import shutil
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

_BLOCK_ROWS = 65_536  # rows a column gathers in memory before it is written (0.5 MB of float64)


@dataclass
class Column:
    """One raw column file appended in blocks (callers hand it small pieces: an MCAP chunk's ~100 samples,
    or a window's kept frames), read back whole, by row range, or by rows. Shared by the spilled log
    (``grf_audit.io.spill``) and the results store below."""

    path: Path
    dtype: np.dtype
    rows: int = 0
    pending: list[np.ndarray] = field(default_factory=list)  # rows not yet on disk
    pending_rows: int = 0

    def write(self, values: np.ndarray) -> None:
        # A copy: a slice of a window's array must not keep the whole window alive until the block is written.
        self.pending.append(np.array(values, dtype=self.dtype))
        self.pending_rows += values.shape[0]
        self.rows += values.shape[0]
        if self.pending_rows >= _BLOCK_ROWS:
            self.flush()

    def flush(self) -> None:
        if self.pending:
            with open(self.path, "ab") as fh:
                np.concatenate(self.pending).tofile(fh)
            self.pending, self.pending_rows = [], 0

    def memmap(self) -> np.ndarray:
        self.flush()
        return mapped(self.path, self.dtype, (self.rows,))

    def load(self) -> np.ndarray:
        return self.read(0, self.rows)

    def read(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b), copied from disk."""
        return np.array(self.memmap()[a : max(a, b)])

    def take(self, rows: np.ndarray) -> np.ndarray:
        """The given rows (mostly one contiguous stretch): their span is read, then indexed."""
        if rows.size == 0:
            return np.zeros(0, dtype=self.dtype)
        lo, hi = int(rows.min()), int(rows.max()) + 1
        return self.read(lo, hi)[rows - lo]


class ColumnStore:
    """Named per-frame arrays of a trial whose frame count is known, (rows,) or (rows, k), each one raw file
    in column order (the k columns one after the other, each a ``Column`` file's format), written a window
    of rows at a time and read back as a read-only ``np.memmap``: ``array(name)[:, j]`` is one contiguous
    column, so reading a wrench's Fz maps one column's pages, not six. A fresh map on each ``array`` call:
    its pages leave the process's resident memory when the caller drops it (a map held for the whole
    verdict would keep every page it ever touched)."""

    def __init__(self, directory: Path, rows: int) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.rows = rows
        self._arrays: dict[str, tuple[Path, np.dtype, tuple[int, ...]]] = {}

    def write(self, name: str, a: int, values: np.ndarray) -> None:
        """Rows [a, a + len(values)) of array ``name`` (made, zero-filled, on its first write)."""
        v = np.asarray(values)
        entry = self._arrays.get(name)
        if entry is None:
            path = self.directory / f"{len(self._arrays)}.bin"
            entry = self._arrays[name] = (path, v.dtype, (self.rows, *v.shape[1:]))
            with open(path, "wb") as fh:
                fh.truncate(self.rows * int(np.prod(v.shape[1:], dtype=np.int64)) * v.dtype.itemsize)
        path, dtype, shape = entry
        if v.shape[1:] != shape[1:]:
            raise ValueError(f"{name}: rows of shape {v.shape[1:]}, earlier windows had {shape[1:]}")
        cols = v.reshape(v.shape[0], -1, order="F")  # the trailing axes in the file's (column) order
        with open(path, "r+b") as fh:
            for j in range(cols.shape[1]):
                os.pwrite(
                    fh.fileno(),
                    np.ascontiguousarray(cols[:, j], dtype=dtype).tobytes(),
                    (j * self.rows + a) * dtype.itemsize,
                )

    def __contains__(self, name: str) -> bool:
        return name in self._arrays

    def array(self, name: str) -> np.ndarray:
        """The whole array, mapped (read-only; rows not yet written read as zeros)."""
        path, dtype, shape = self._arrays[name]
        return mapped(path, dtype, shape)

    def lazy(self, name: str, *at: int) -> LazyArray:
        """The array, or its part ``array(name)[:, *at]`` (a column), as a stand-in that maps it only when
        NumPy asks for its values, or a block of rows (``read(a, b)``): for a reader that must not keep it
        mapped."""
        _, dtype, shape = self._arrays[name]

        def read(a: int, b: int) -> np.ndarray:
            key: tuple[slice | int, ...] = (slice(a, b), *at)
            return np.array(self.array(name)[key])

        return LazyArray(lambda: read(0, self.rows), shape[:1] + shape[1 + len(at) :], dtype, read)

    def close(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)


def mapped(path: Path, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """The raw file at ``path`` as a read-only array of ``shape``, in column order (Fortran): the store's
    one format, a column after the other. An empty array for no rows (``np.memmap`` cannot map 0 bytes)."""
    if 0 in shape:
        return np.zeros(shape, dtype=dtype)
    return np.memmap(path, dtype=dtype, mode="r", shape=shape, order="F").view(np.ndarray)


def release_memory() -> None:
    """Give the heap's free pages back to the system (glibc's ``malloc_trim``; a no-op elsewhere).

    A window's arrays are freed when the next window starts, but glibc keeps the freed pages mapped; without
    this the process's resident size keeps the high-water mark of every stage (measured on a 10-minute trial:
    170 MB after reading the log alone)."""
    global _TRIM
    if _TRIM is None:
        try:
            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)
    import pyarrow as pa  # Arrow's own pool (mimalloc) keeps freed Parquet buffers until asked

    pa.default_memory_pool().release_unused()


_TRIM: Any = None


class LazyArray:
    """An array on disk: shape and dtype known, values read on ``np.asarray`` (and dropped after use)."""

    def __init__(
        self,
        loader: Callable[[], np.ndarray],
        shape: tuple[int, ...],
        dtype: Any,
        ranged: Callable[[int, int], np.ndarray] | None = None,
    ) -> None:
        self._loader = loader
        self._ranged = ranged
        self.shape = shape
        self.dtype = np.dtype(dtype)

    def read(self, a: int, b: int) -> np.ndarray:
        """Rows [a, b) (only those are read where the source allows it)."""
        return self._ranged(a, b) if self._ranged is not None else np.asarray(self)[a:b]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self._loader()
        return a if dtype is None else a.astype(dtype)

    def __getitem__(self, key: Any) -> Any:
        # ``a[:, j]`` of a 2-D array stays lazy (a column); anything else reads the array.
        if (
            self.ndim == 2
            and isinstance(key, tuple)
            and len(key) == 2
            and key[0] == slice(None)
            and isinstance(key[1], int | np.integer)
        ):
            j = int(key[1])
            return LazyArray(lambda: np.asarray(self)[:, j], (self.shape[0],), self.dtype)
        return np.asarray(self)[key]


class LazyMapping(Mapping[str, np.ndarray]):
    """name -> array, each read (``load(key)``) when looked up, never held."""

    def __init__(self, keys: dict[str, str], load: Callable[[str], np.ndarray]) -> None:
        self._keys, self._load = keys, load

    def __getitem__(self, name: str) -> np.ndarray:
        return self._load(self._keys[name])

    def __contains__(self, name: object) -> bool:
        return name in self._keys  # a name, not a read of the array (Mapping's default looks it up)

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


class ParquetSink:
    """A Parquet file written table by table in a thread of its own: Arrow encodes and compresses without
    holding the GIL, so a window's table is written while the next window is estimated (0.6 s of a
    10-minute audit's critical path). One table is in flight at a time, so memory stays one table's."""

    def __init__(self, path: Path) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.path = path
        self._writer: Any = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="grf_audit-parquet")
        self._pending: Any = None

    def write(self, columns: dict[str, np.ndarray]) -> None:
        import pyarrow as pa

        # Here: the copy of strided columns, before the caller reuses them.
        table = pa.Table.from_arrays([arrow_array(v) for v in columns.values()], names=list(columns))
        self._wait()
        self._pending = self._pool.submit(self._write, table)

    def _write(self, table: Any) -> None:
        import pyarrow.parquet as pq

        if self._writer is None:
            # No dictionary encoding: float columns never repeat, and trying it was 3/4 of the write time.
            self._writer = pq.ParquetWriter(self.path, table.schema, use_dictionary=False)
        self._writer.write_table(table)

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # a failed write raises here, in the caller's thread

    def close(self) -> None:
        """Waits for the last table and closes the file (raises what a write raised)."""
        try:
            self._wait()
        finally:
            self._pool.shutdown(wait=True)
            if self._writer is not None:
                self._writer.close()
                self._writer = None

    def close_quietly(self) -> None:
        """``close`` on the way out of an audit that failed: its own error is the one to report."""
        try:
            self.close()
        except Exception:  # noqa: BLE001 - the audit's error is already propagating
            pass


def arrow_array(values: np.ndarray) -> Any:
    """A 1-D float64, int64 or bool array as an Arrow array, built from its buffers: ``pyarrow.array`` would
    import pandas (0.3 s) to check whether it was handed a pandas object. Other dtypes: ``pyarrow.array``."""
    import pyarrow as pa

    v = np.asarray(values)
    types = {np.dtype(np.float64): pa.float64(), np.dtype(np.int64): pa.int64()}
    if v.ndim != 1 or (v.dtype not in types and v.dtype != np.bool_):
        return pa.array(v)
    if v.dtype == np.bool_:  # Arrow's booleans are bits, least significant first
        bits = np.packbits(v, bitorder="little")
        return pa.Array.from_buffers(pa.bool_(), v.size, [None, pa.py_buffer(bits)])
    return pa.Array.from_buffers(types[v.dtype], v.size, [None, pa.py_buffer(np.ascontiguousarray(v))])
