"""A log read by two processes (the chunks before and after the half-way batch, the later half by a forked
child, appended afterwards) is spilled exactly as one process spills it: the same files, names, flags and
issues; errors are the ones one process meets, in file order."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from synthetic_trial import spill_files, write_two_shape_mcap

from grf_audit.errors import InputError
from grf_audit.io import mcap_reader, reader
from grf_audit.io.decode import JointBatch, WrenchBatch
from grf_audit.io.mcap_reader import McapFile
from grf_audit.io.reader import spill_log
from grf_audit.io.spill import SpilledLog, SpillWriter

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
ICUB = Path(__file__).resolve().parents[2] / "shared" / "real_logs" / "icub" / "icub_walk_12s.mcap"


@pytest.fixture(scope="module")
def two_shapes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A trial in small chunks whose IMU frame id changes length half-way (two message shapes)."""
    return write_two_shape_mcap(tmp_path_factory.mktemp("two") / "t.mcap", 1.5, 7)


def _spill(path: Path, out: Path, two: bool, monkeypatch: pytest.MonkeyPatch) -> SpilledLog:
    monkeypatch.setenv("GRF_AUDIT_PARALLEL", "1" if two else "0")
    return spill_log(path, out)


@pytest.mark.parametrize("log", ["two_shapes", "healthy", "bias", "icub"])
def test_two_processes_spill_what_one_does(
    tmp_path: Path, log: str, two_shapes: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = {
        "two_shapes": two_shapes,
        "healthy": SAMPLES / "walk_healthy.mcap",
        "bias": SAMPLES / "walk_ft_right_bias.mcap",
        "icub": ICUB,
    }[log]
    if not path.exists():
        pytest.skip(f"{path} is not here (../shared absent)")
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", 64 * 1024)  # many batches from a short log
    monkeypatch.setattr(reader, "_TWO_PROCESS_MIN_BATCHES", 2)
    with McapFile(path) as mf:
        channels = set(mf.channels)
        assert mf.halfway(channels, 2) is not None  # it is read in two
    one = _spill(path, tmp_path / "one", False, monkeypatch)
    two = _spill(path, tmp_path / "two", True, monkeypatch)
    assert spill_files(tmp_path / "one") == spill_files(tmp_path / "two")
    assert not (tmp_path / "two" / "later").exists()  # the child's directory is gone
    assert one.issues == two.issues and one.topics == two.topics and list(one.streams) == list(two.streams)
    for topic, s in one.streams.items():
        t = two.streams[topic]
        assert (s.names, s.frame_id, s.has_velocity, s.has_orientation, s.rows, list(s.columns)) == (
            t.names,
            t.frame_id,
            t.has_velocity,
            t.has_orientation,
            t.rows,
            list(t.columns),
        )


def test_halfway_cuts_where_one_read_cuts_a_batch(two_shapes: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", 64 * 1024)
    with McapFile(two_shapes) as mf:
        channels = set(mf.channels)
        todo = mf._todo(channels)
        cut = mf.halfway(channels, 2)
        assert cut is not None and 0 < cut < len(todo)
        sizes = np.cumsum([c.uncompressed_size for c in todo])
        # Batches end where the running size first reaches _BATCH_BYTES; one of them ends at the cut.
        ends, total = [], 0
        for i, c in enumerate(todo):
            total += c.uncompressed_size
            if total >= mcap_reader._BATCH_BYTES:
                ends.append(i + 1)
                total = 0
        assert cut in ends
        assert abs(sizes[cut - 1] - sizes[-1] / 2) <= 2 * mcap_reader._BATCH_BYTES
        assert mf.halfway(channels, len(ends) + 1) is None  # too few batches: one process


def test_error_in_the_later_half_is_the_one_a_single_read_raises(
    tmp_path: Path, two_shapes: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mcap_reader, "_BATCH_BYTES", 64 * 1024)
    monkeypatch.setattr(reader, "_TWO_PROCESS_MIN_BATCHES", 2)
    data = bytearray(two_shapes.read_bytes())
    with McapFile(two_shapes) as mf:
        cut = mf.halfway(set(mf.channels), 2)
        assert cut is not None
        ci = mf._todo(set(mf.channels))[-1]  # in the child's half
        first = mf._todo(set(mf.channels))[0]  # in this process's half
    messages = []
    for target in (ci, first):
        bad = bytearray(data)
        bad[target.chunk_start_offset + target.chunk_length - 40] ^= 0xFF  # inside its compressed records
        path = tmp_path / f"bad{target.chunk_start_offset}.mcap"
        path.write_bytes(bytes(bad))
        for two in (False, True):
            out = tmp_path / f"s{target.chunk_start_offset}{two}"
            with pytest.raises(InputError) as err:
                _spill(path, out, two, monkeypatch)
            messages.append(str(err.value))
    assert messages[0] == messages[1] and messages[2] == messages[3]
    assert f"chunk at byte {ci.chunk_start_offset}" in messages[0]
    assert f"chunk at byte {first.chunk_start_offset}" in messages[2]
    assert not (tmp_path / f"s{ci.chunk_start_offset}True" / "later").exists()  # the child's files are gone


def _joints(names: tuple[str, ...], t0: int, n: int, velocity: bool) -> JointBatch:
    t = np.arange(t0, t0 + n, dtype=np.int64)
    pos = [np.full(n, float(i)) for i in range(len(names))]
    return JointBatch("/joints", t, names, pos, [p * 2 for p in pos] if velocity else None)


def _wrench(topic: str, t0: int, n: int) -> WrenchBatch:
    t = np.arange(t0, t0 + n, dtype=np.int64)
    return WrenchBatch(topic, "sole", t, [np.full(n, 1.0)] * 3, [np.full(n, np.nan)] * 3)


def test_extend_fills_columns_and_streams_one_side_lacks(tmp_path: Path) -> None:
    """Joint names new in the later half, velocities only there, a stream only there: NaN (not bad) before,
    columns and streams in order of first appearance, as one writer fed every batch writes them."""
    batches = [
        ("j", _joints(("a", "b"), 0, 5, False)),
        ("w", _wrench("/ft_left", 0, 5)),
        ("j", _joints(("b", "c"), 5, 4, True)),  # the later half from here
        ("w", _wrench("/ft_right", 5, 3)),
        ("j", _joints(("a",), 9, 2, False)),
    ]

    def feed(w: SpillWriter, part: list[tuple[str, object]]) -> None:
        for kind, b in part:
            log = np.asarray(b.t_ns) + 7  # type: ignore[attr-defined]
            w.add_joints(b, log) if kind == "j" else w.add_wrench(b, log)  # type: ignore[arg-type]

    whole = SpillWriter(tmp_path / "whole")
    feed(whole, batches)
    whole.flush()
    first, later = SpillWriter(tmp_path / "split"), SpillWriter(tmp_path / "later")
    feed(first, batches[:2])
    feed(later, batches[2:])
    first.extend(later)
    assert list(first.streams) == list(whole.streams) == ["/joints", "/ft_left", "/ft_right"]
    for topic, s in whole.streams.items():
        t = first.streams[topic]
        assert (t.names, t.rows, t.has_velocity, list(t.columns)) == (
            s.names,
            s.rows,
            s.has_velocity,
            list(s.columns),
        )
        for name, col in s.columns.items():
            assert t.columns[name].path.name == col.path.name
            np.testing.assert_array_equal(t.columns[name].load(), col.load())
    assert spill_files(tmp_path / "whole") == spill_files(tmp_path / "split")


def test_a_helper_killed_from_outside_is_a_one_line_error() -> None:
    """A helper that dies without a word (out of memory, a signal) is reported as such, not as a traceback."""
    import signal

    from grf_audit.errors import GrfAuditError
    from grf_audit.parallel import Forked

    def die() -> None:
        os.kill(os.getpid(), signal.SIGKILL)

    child = Forked(die, lambda err: None, RuntimeError)
    with pytest.raises(GrfAuditError, match="ended without a result"):
        child.result()


def test_a_helper_bug_comes_back_with_its_traceback() -> None:
    from grf_audit.parallel import Forked

    def bug() -> None:
        raise ZeroDivisionError("in the helper")

    with pytest.raises(RuntimeError, match="ZeroDivisionError: in the helper"):
        Forked(bug, lambda err: None, RuntimeError).result()
