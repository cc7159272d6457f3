"""The audit's one helper process: a job that handles messages in order, beside the audit.

The job (the Rerun recording's writer, ``grf_audit.viz.writer``) runs in a new Python process, never a fork:
a fork would copy the audit's threads' locks (BLAS, Arrow and progress-bar threads run by then) but not the
threads. It is started as ``python -c`` rather than by ``multiprocessing``'s spawn, which would run the
caller's main script again in it (a script without an ``if __name__ == "__main__"`` guard would fail). The
job is pickled to it once over a socket; each message follows, its large arrays through files (a socket
buffer holds some 200 kB: a large message would stop the audit until the busy helper reads it). Errors come
back and are raised in the audit as they were. No helper in a daemonic process (a Dask worker may have no
children) or with ``GRF_AUDIT_PARALLEL=0``: the job then runs in the audit's process, between its steps, with
the same result.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import subprocess
import sys
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from grf_audit.errors import GrfAuditError, InputError

# A trial shorter than this is audited sooner with the writer inline: the helper's start (a new Python and its
# imports, about a second of wall time) is not won back (README: the sample 1.5x, a 60 s trial 1.3x slower
# with it; 180 s about even; 600 s 15 % faster).
HELPER_MIN_SPAN_S = 150.0


def helper_wanted(span_s: float) -> bool:
    """Whether the audit of a trial ``span_s`` long starts its helper process: never where ``parallel_allowed``
    says no; always with ``GRF_AUDIT_PARALLEL=1``; otherwise from HELPER_MIN_SPAN_S on."""
    if not parallel_allowed():
        return False
    return os.environ.get("GRF_AUDIT_PARALLEL") == "1" or span_s >= HELPER_MIN_SPAN_S


def parallel_allowed() -> bool:
    """Whether the audit may start a helper process (not in a daemonic process such as a Dask worker, which
    may not have children; not with ``GRF_AUDIT_PARALLEL=0``)."""
    return os.environ.get("GRF_AUDIT_PARALLEL", "1") != "0" and not mp.current_process().daemon


class Job(Protocol):
    def handle(self, kind: str, *args: Any) -> None: ...

    def abort(self, err: BaseException) -> None:
        """Clean up after an error (the audit's or the job's own)."""


class Worker:
    """``job.handle(kind, *args)`` for each ``send``, in order, in a spawned process (``spawn`` True and
    ``parallel_allowed()``) or here. A job's first message is ``start``, sent by the worker itself.
    ``wait`` returns once every message is handled; ``close`` stops the job after an error."""

    def __init__(self, job: Job, scratch: Path, spawn: bool = True) -> None:
        self._job: Job | None = job
        self._scratch = scratch
        self._sent = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._conn: Any = None
        if spawn and parallel_allowed():
            mine, theirs = socket.socketpair()
            code = "import sys; sys.path[:0] = sys.argv[2:]; from grf_audit.parallel import _worker_main; "
            code += "_worker_main(int(sys.argv[1]))"
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, str(theirs.fileno()), *sys.path], pass_fds=[theirs.fileno()]
            )
            theirs.close()
            self._conn = Connection(mine.detach())
            self._conn.send(job)
            self._job = None
        else:
            self.send("start")

    def send(self, kind: str, *args: Any) -> None:
        if self._job is not None:
            try:
                self._job.handle(kind, *args)
            except BaseException as err:
                self._job.abort(err)
                self._job = None
                raise
            return
        if self._proc is None:
            raise RuntimeError("the helper process has stopped")
        self._raise_if_failed(block=False)
        self._sent += 1
        args = _arrays_to_files(args, self._scratch / f"message{self._sent}")
        try:
            self._conn.send((kind, args))
        except (BrokenPipeError, OSError):
            self._raise_if_failed(block=True)
            raise GrfAuditError("a helper process of the audit stopped") from None

    def wait(self) -> None:
        """Block until the job has handled every message."""
        if self._proc is not None:
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass  # it stopped: its last word says why
            self._raise_if_failed(block=True, expect_done=True)
            self.close()

    def _raise_if_failed(self, block: bool, expect_done: bool = False) -> None:
        if not block and not self._conn.poll():
            return
        try:
            status, payload = self._conn.recv()
        except (EOFError, OSError):
            self.close()
            raise GrfAuditError("a helper process of the audit ended without a word (killed?)") from None
        if status == "done" and expect_done:
            return
        self.close()
        if status == "input_error":
            raise InputError(*payload)
        if status == "error":
            raise GrfAuditError(payload)
        raise RuntimeError(f"a helper process of the audit failed:\n{payload}")

    def close(self) -> None:
        if self._proc is not None:
            self._conn.close()  # the job sees the end of its messages and aborts, unless it is done
            try:
                self._proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        if self._job is not None:
            job, self._job = self._job, None
            job.abort(GrfAuditError("the audit stopped"))


def _worker_main(fd: int) -> None:
    """The helper process: the job, then its messages until None (done) or the end of the socket."""
    conn = Connection(fd)
    job: Job | None = None
    try:
        job = conn.recv()
        assert job is not None
        job.handle("start")
        while True:
            try:
                message = conn.recv()
            except EOFError:  # the audit stopped (an error of its own)
                job.abort(GrfAuditError("the audit stopped"))
                return
            if message is None:
                conn.send(("done", None))
                return
            kind, args = message
            job.handle(kind, *_files_to_arrays(args))
    except BaseException as err:  # noqa: BLE001 - every failure goes back to the audit
        if job is not None:
            job.abort(err)
        if isinstance(err, InputError):
            conn.send(("input_error", (err.path, err.problem)))
        elif isinstance(err, GrfAuditError):
            conn.send(("error", str(err)))
        else:  # a bug: its traceback goes back to the audit
            conn.send(("bug", traceback.format_exc()))
    finally:
        conn.close()


_PIPE_MAX_BYTES = 1 << 16  # larger arrays go as files


@dataclass(frozen=True)
class _ArrayFile:
    path: Path


def _map_leaves(obj: Any, leaf: Callable[[Any], Any]) -> Any:
    """``obj`` (tuples, lists and dicts of values) with ``leaf`` applied to every value in it."""
    if isinstance(obj, tuple):
        return tuple(_map_leaves(v, leaf) for v in obj)
    if isinstance(obj, list):
        return [_map_leaves(v, leaf) for v in obj]
    if isinstance(obj, dict):
        return {k: _map_leaves(v, leaf) for k, v in obj.items()}
    return leaf(obj)


def _arrays_to_files(obj: Any, stem: Path) -> Any:
    """``obj`` with each large array in it saved to a file next to ``stem``."""
    count = [0]

    def to_file(x: Any) -> Any:
        if not (isinstance(x, np.ndarray) and x.nbytes > _PIPE_MAX_BYTES and x.dtype != object):
            return x
        count[0] += 1
        path = stem.with_name(f"{stem.name}_{count[0]}.npy")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, x, allow_pickle=False)
        return _ArrayFile(path)

    return _map_leaves(obj, to_file)


def _files_to_arrays(obj: Any) -> Any:
    """The inverse of ``_arrays_to_files`` (each file read once, then removed)."""

    def from_file(x: Any) -> Any:
        if not isinstance(x, _ArrayFile):
            return x
        array = np.load(x.path, allow_pickle=False)
        x.path.unlink(missing_ok=True)
        return array

    return _map_leaves(obj, from_file)
