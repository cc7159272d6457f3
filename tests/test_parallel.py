"""The audit's helper process: a job's messages handled in order in a new process (or inline), its errors
raised in the audit as they were, a helper that dies reported in one line."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from grf_audit.errors import GrfAuditError, InputError
from grf_audit.parallel import Worker


class _Job:
    """Appends each message to a file; ``fail`` raises the error it is given; ``die`` kills its process."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.aborted: list[str] = []

    def handle(self, kind: str, *args: object) -> None:
        if kind == "fail":  # made here: an InputError does not pickle
            raise {"input": InputError, "bug": ZeroDivisionError}[str(args[0])](*args[1:])
        if kind == "die":
            os.kill(os.getpid(), signal.SIGKILL)
        with open(self.out, "a") as fh:
            fh.write(f"{kind} {os.getpid()} {args}\n")

    def abort(self, err: BaseException) -> None:
        self.aborted.append(type(err).__name__)


@pytest.mark.parametrize("parallel", ["1", "0"])
def test_messages_are_handled_in_order(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, parallel: str
) -> None:
    import numpy as np

    monkeypatch.setenv("GRF_AUDIT_PARALLEL", parallel)
    out = tmp_path / "out.txt"
    w = Worker(_Job(out), tmp_path)
    for i in range(5):
        w.send("m", i)
    w.send("big", np.arange(3).tolist(), int(np.arange(100_000).sum()))  # a large array goes as a file
    w.wait()
    lines = out.read_text().splitlines()
    assert [line.split()[0] for line in lines] == ["start", "m", "m", "m", "m", "m", "big"]
    assert [line.split(" ", 2)[2] for line in lines[1:6]] == [f"({i},)" for i in range(5)]
    pids = {int(line.split()[1]) for line in lines}
    assert (pids == {os.getpid()}) == (parallel == "0")
    assert not list(tmp_path.glob("message*"))  # the files that carried arrays are gone


@pytest.mark.parametrize("parallel", ["1", "0"])
def test_errors_come_back_as_they_were(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, parallel: str
) -> None:
    monkeypatch.setenv("GRF_AUDIT_PARALLEL", parallel)
    w = Worker(_Job(tmp_path / "out.txt"), tmp_path)
    with pytest.raises(InputError, match="x.mcap: bad chunk"):
        w.send("fail", "input", "x.mcap", "bad chunk")
        w.wait()
    w.close()
    w = Worker(_Job(tmp_path / "out.txt"), tmp_path)
    with pytest.raises((RuntimeError, ZeroDivisionError), match="ZeroDivisionError|boom"):
        w.send("fail", "bug", "boom")
        w.wait()
    w.close()


def test_a_killed_helper_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GRF_AUDIT_PARALLEL", "1")
    w = Worker(_Job(tmp_path / "out.txt"), tmp_path)
    w.send("die")
    with pytest.raises(GrfAuditError, match="ended without a word"):
        w.wait()
    w.close()


@pytest.mark.parametrize(
    ("setting", "span_s", "wanted"),
    [(None, 10.0, False), (None, 600.0, True), ("1", 10.0, True), ("0", 600.0, False)],
)
def test_the_helper_is_started_for_long_trials_or_when_asked(
    monkeypatch: pytest.MonkeyPatch, setting: str | None, span_s: float, wanted: bool
) -> None:
    from grf_audit.parallel import HELPER_MIN_SPAN_S, helper_wanted

    if setting is None:
        monkeypatch.delenv("GRF_AUDIT_PARALLEL", raising=False)
    else:
        monkeypatch.setenv("GRF_AUDIT_PARALLEL", setting)
    assert 10.0 < HELPER_MIN_SPAN_S < 600.0
    assert helper_wanted(span_s) is wanted
