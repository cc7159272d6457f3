"""A quick subset of benchmarks/fuzz_readers.py: mutated real files never raise anything but InputError."""

from __future__ import annotations

import importlib.util
import sys

from conftest import REPO

_spec = importlib.util.spec_from_file_location("fuzz_readers", REPO / "benchmarks" / "fuzz_readers.py")
assert _spec is not None and _spec.loader is not None
fuzz_readers = importlib.util.module_from_spec(_spec)
sys.modules["fuzz_readers"] = fuzz_readers  # its dataclasses look their module up
_spec.loader.exec_module(fuzz_readers)

# The seeds that read in milliseconds (the slower ROS 1 bags are left to the full run of the script).
FAST = {
    "walk_healthy",
    "lib_lz4",
    "lib_noindex",
    "ros1_converted",
    "icub",
    "evo_tf_example_ros2",
    "rosbagjs_no-messages.bag",
}


def test_mutated_logs_raise_only_input_errors() -> None:
    counts, failures, _ = fuzz_readers.fuzz(240, seed=2024, only=FAST)
    assert not failures, "\n".join(f"{f.seed}: {f.mutation}: {f.error}\n{f.trace}" for f in failures[:3])
    total = sum(sum(c.values()) for c in counts.values())
    assert total == 240
    # Both outcomes occur: the mutations are neither all harmless nor all fatal.
    assert sum(c["ok"] for c in counts.values()) > 0 and sum(c["InputError"] for c in counts.values()) > 100
