"""What a recursive stage keeps between the windows of one trial (bipedal-locomotion-framework's
``Advanceable``: the window loop advances the same objects, nothing is handed on by hand).

A window's frames are a slice of the trial's timeline; consecutive windows overlap. A stage advanced over a
window *commits* the frames before ``commit_ns`` (the end of the window's kept span: its inputs there are the
whole trial's, the window reaching well beyond): it keeps their outputs and its state before the first frame
not committed. The next window takes its overlapping committed frames as they are and runs from that state,
so every frame is computed once, from the same inputs and state as one run over the whole trial.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from grf_audit.types import I64


class Committed:
    """A stage's committed frames (stamps and outputs), the state after them, and where to go on from."""

    def __init__(self) -> None:
        self.state: Any = None  # the stage's state before frame ``next_ns`` (None: start afresh)
        self.next_ns: int | None = None  # first frame not committed (None: nothing committed yet)
        self._t_ns: I64 = np.empty(0, np.int64)
        self._outputs: dict[str, np.ndarray] = {}

    def resume(self, t_ns: I64, outputs: dict[str, np.ndarray]) -> int:
        """Copy the committed frames of a new window into its ``outputs`` (arrays over its frames); the index
        of the window's first frame to compute."""
        if self.next_ns is None:
            return 0
        k0 = int(np.searchsorted(t_ns, self.next_ns))
        rows = np.searchsorted(self._t_ns, t_ns[:k0])
        if k0 and (rows[-1] >= self._t_ns.shape[0] or not np.array_equal(self._t_ns[rows], t_ns[:k0])):
            raise RuntimeError("a window starts before the frames its stages committed")
        for name, out in outputs.items():
            out[:k0] = self._outputs[name][rows]
        return k0

    @staticmethod
    def end(t_ns: I64, commit_ns: int | None) -> int:
        """Index of the first frame of a window not committed (its length: commit every frame)."""
        return t_ns.shape[0] if commit_ns is None else int(np.searchsorted(t_ns, commit_ns))

    def commit(self, t_ns: I64, outputs: dict[str, np.ndarray], end: int, state: Any) -> None:
        """Keep the window's frames before ``end`` and the state before frame ``end``."""
        self._t_ns = t_ns[:end].copy()
        self._outputs = {name: out[:end].copy() for name, out in outputs.items()}
        self.state = state
        self.next_ns = int(t_ns[end]) if end < t_ns.shape[0] else int(t_ns[-1]) + 1
