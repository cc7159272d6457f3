"""When the audit may use a second process, and a forked helper that hands back one result.

An audit forks helpers for work that would otherwise wait its turn on one core (half of a log's chunks, the
recording). A fork starts with this process's memory, so a helper needs no inputs sent; its result comes
back pickled through a pipe. Not allowed in a daemonic process (a Dask worker may have no children), with
``GRF_AUDIT_PARALLEL=0``, or where ``fork`` does not exist: callers then do the same work themselves.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from collections.abc import Callable
from typing import Any

from grf_audit.errors import GrfAuditError


def parallel_allowed() -> bool:
    """Whether the audit may fork a helper process (not in a daemonic process such as a Dask worker, which
    may not have children; not with ``GRF_AUDIT_PARALLEL=0``; not where ``fork`` does not exist)."""
    return (
        os.environ.get("GRF_AUDIT_PARALLEL", "1") != "0"
        and "fork" in mp.get_all_start_methods()
        and not mp.current_process().daemon
    )


class Forked:
    """``fn()`` run in a forked child. ``result()`` is its return value; an exception it raised is turned by
    ``describe`` (in the child) into a picklable value that ``result`` hands to ``rebuild`` (in this process),
    so that the error raised here is the one the same call raises in this process (``describe`` returns None
    for an error it does not know: a RuntimeError with the child's traceback). A fork copies only the calling
    thread, not the locks other threads hold: ``fn`` must need none that they use (the audit's helpers read
    files and compute; a progress bar's or a file-deleting thread may run), and the child leaves with
    ``os._exit``, never flushing a stream such a thread may have locked."""

    def __init__(
        self,
        fn: Callable[[], Any],
        describe: Callable[[BaseException], Any],
        rebuild: Callable[[Any], BaseException],
    ) -> None:
        self._rebuild = rebuild
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe(duplex=False)
        self._proc: Any = ctx.Process(target=_child, args=(fn, describe, child), daemon=True)
        self._proc.start()
        child.close()

    def result(self) -> Any:
        try:
            status, payload = self._conn.recv()
        except (EOFError, OSError):
            # Killed from outside (out of memory, a signal): nothing of ours to show but that.
            raise GrfAuditError("a helper process of the audit ended without a result (killed?)") from None
        finally:
            self.close()
        if status == "ok":
            return payload
        if status == "error":
            raise self._rebuild(payload)
        raise RuntimeError(f"a helper process failed:\n{payload}")

    def close(self) -> None:
        """Stop the child (if it still runs) and reap it."""
        if self._proc is not None:
            self._conn.close()
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join()
            self._proc = None


def _child(fn: Callable[[], Any], describe: Callable[[BaseException], Any], conn: Any) -> None:
    try:
        out: tuple[str, Any] = ("ok", fn())
    except BaseException as err:  # noqa: BLE001 - every failure goes back to the parent
        described = describe(err)
        out = ("error", described) if described is not None else ("crash", traceback.format_exc())
    try:
        conn.send(out)
    except BaseException:  # noqa: BLE001 - e.g. a result that does not pickle
        conn.send(("crash", traceback.format_exc()))
    finally:
        conn.close()
        # Out now, without the interpreter's clean-up: it would flush streams whose locks another thread of the
        # parent (a progress bar) may have held at the fork, and the parent owns every file and directory.
        os._exit(0)
