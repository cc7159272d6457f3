"""Shared fixtures: simulated trials are generated once per session into a temporary folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "no")  # no usage data from tests or CI

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SAMPLES = REPO / "sample_logs"


def shared_path(*parts: str) -> Path:
    """A file under ../shared, or skip the test cleanly where it is absent (a user's clone has none)."""
    p = SHARED.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is not available")
    return p


def verify_rrd(*paths: Path) -> None:
    """Rerun's own check of recordings (``rerun rrd verify``): each file loads in the installed Rerun and every
    column has its component's declared type. Our reader (``test_viz._read``) would take a column of any type."""
    bindir = Path(sys.executable).parent  # the venv's, where rerun-sdk installs the command
    exe = shutil.which("rerun", path=os.pathsep.join([str(bindir), os.environ.get("PATH", "")]))
    if exe is None:
        pytest.skip("the `rerun` command (from rerun-sdk) is not installed")
    done = subprocess.run([exe, "rrd", "verify", *map(str, paths)], capture_output=True, text=True)
    assert done.returncode == 0, f"rerun rrd verify {' '.join(map(str, paths))}:\n{done.stderr[-3000:]}"


@pytest.fixture(scope="session")
def sim_trials(tmp_path_factory):
    """Two short simulated trials (healthy, and with a right-ankle Fz bias), generated once."""
    pytest.importorskip("mujoco")
    from grf_audit.sim.faults import parse_fault
    from grf_audit.sim.simulate import simulate_trial

    d = tmp_path_factory.mktemp("sim")
    healthy = d / "healthy.mcap"
    faulty = d / "faulty.mcap"
    simulate_trial(healthy, duration_s=4.5, seed=11)
    simulate_trial(faulty, duration_s=4.5, seed=12, faults=[parse_fault("ft_right.fz:bias:+120@1.5")])
    return {"healthy": healthy, "faulty": faulty}
