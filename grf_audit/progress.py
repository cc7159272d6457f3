"""Progress bars for long audits: a bar per task with rate and time left, drawn with rich on a terminal only.

The bar goes to stderr (stdout carries the data: ``--format json`` stays JSON) and is drawn only when stderr
is a terminal, so that redirected output, CI logs and tests stay clean; ``GRF_AUDIT_PROGRESS=0`` turns it off
and ``=1`` forces it on. Without rich installed (or off) every call is a no-op: callers never test whether a
bar exists.

    with Progress() as progress:
        task = progress.add_task("estimate", total=n_frames, unit="frame")
        for chunk in chunks:
            ...
            task.advance(len(chunk))
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import IO, Any, TypeVar

T = TypeVar("T")

ENV_VAR = "GRF_AUDIT_PROGRESS"


def progress_enabled(stream: IO[str] | None = None) -> bool:
    """Whether a bar should be drawn on ``stream`` (default stderr): a terminal, unless the variable says."""
    forced = os.environ.get(ENV_VAR, "").strip().lower()
    if forced in ("0", "no", "false", "off"):
        return False
    if forced in ("1", "yes", "true", "on"):
        return True
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty()) and os.environ.get("TERM") != "dumb"
    except (AttributeError, ValueError):  # a closed or replaced stream
        return False


class ProgressTask:
    """One bar. ``advance`` by work done (frames, logs, seconds of trial); ``update`` to reset or rename."""

    def __init__(self, owner: Progress, task_id: Any | None) -> None:
        self._owner = owner
        self._id = task_id

    def advance(self, amount: float = 1.0) -> None:
        if self._id is not None and self._owner._bar is not None:
            self._owner._bar.advance(self._id, amount)

    def update(
        self, *, completed: float | None = None, total: float | None = None, description: str | None = None
    ) -> None:
        if self._id is not None and self._owner._bar is not None:
            self._owner._bar.update(self._id, completed=completed, total=total, description=description)


class Progress:
    """A set of progress bars on one stream; a context manager. ``enabled=None`` decides by the stream."""

    def __init__(self, *, enabled: bool | None = None, stream: IO[str] | None = None) -> None:
        self._stream = sys.stderr if stream is None else stream
        want = progress_enabled(self._stream) if enabled is None else enabled
        self._bar: Any | None = _rich_progress(self._stream) if want else None

    @property
    def enabled(self) -> bool:
        return self._bar is not None

    def __enter__(self) -> Progress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._bar is not None:
            self._bar.stop()

    def add_task(self, description: str, total: float | None, unit: str = "item") -> ProgressTask:
        """A new bar; ``total=None`` when the amount of work is not known yet (no time left shown)."""
        if self._bar is None:
            return ProgressTask(self, None)
        return ProgressTask(self, self._bar.add_task(description, total=total, unit=unit))

    def log(self, message: str) -> None:
        """A line printed above the bars (nothing when off: the caller reports results its own way)."""
        if self._bar is not None:
            self._bar.console.print(message, markup=False, highlight=False)

    def track(self, items: Iterable[T], description: str, total: float | None = None, unit: str = "item"):
        """Iterate over ``items``, advancing a new bar by one per item."""
        if total is None and hasattr(items, "__len__"):
            total = float(len(items))  # type: ignore[arg-type]
        task = self.add_task(description, total, unit)
        return _tracked(items, task)


def _tracked(items: Iterable[T], task: ProgressTask) -> Iterator[T]:
    for item in items:
        yield item
        task.advance(1.0)


def _rich_progress(stream: IO[str]) -> Any | None:
    try:
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            ProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )
        from rich.progress import Progress as RichProgress
        from rich.text import Text
    except ImportError:  # rich is small and listed as a dependency, but a bar is never worth an error
        return None

    class RateColumn(ProgressColumn):
        """Work per second in the task's own unit (rich's speed column assumes bytes)."""

        def render(self, task: Any) -> Text:
            speed = task.finished_speed or task.speed
            unit = task.fields.get("unit", "item")
            if speed is None:
                return Text(f"? {unit}/s", style="progress.data.speed")
            text = f"{speed:,.0f}" if speed >= 100 else f"{speed:.3g}"
            return Text(f"{text} {unit}/s", style="progress.data.speed")

    console = Console(file=stream, force_terminal=True)
    return RichProgress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        RateColumn(),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
        redirect_stdout=False,
        redirect_stderr=False,
    )
