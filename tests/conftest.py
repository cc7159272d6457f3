"""Shared fixtures: simulated trials are generated once per session into a temporary folder."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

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


@pytest.fixture(scope="session", autouse=True)
def every_recording_verified(tmp_path_factory: pytest.TempPathFactory):
    """After the session, ``rerun rrd verify`` of every recording any test wrote under its temporary folders
    (each xdist worker checks its own): none that Rerun would reject goes unnoticed. A recording is a file
    that starts with Rerun's FourCC; a test's own stand-in (e.g. an "earlier file" a failed write must leave
    alone) is not one."""
    yield
    files = [f for f in sorted(tmp_path_factory.getbasetemp().rglob("*.rrd")) if _starts_with(f, b"RRF2")]
    if files:
        verify_rrd(*files)


def _starts_with(path: Path, magic: bytes) -> bool:
    with open(path, "rb") as f:
        return f.read(len(magic)) == magic


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="needs Chromium (apt-get install -y chromium)")


def chromium_command(profile: Path, *args: str) -> list[str]:
    """Headless Chromium on a new profile that reaches for nothing on the network by itself (no updates,
    sync, QUIC or first-run pages); ``args``: what to do (a page, ``--screenshot``, a DevTools port)."""
    return [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        *args,
    ]


def screenshot(page: Path, width: int = 1400, height: int = 3000) -> Any:
    """The page as Chromium draws it in a ``width`` x ``height`` window: an (height, width, 3) RGB array.
    The PNG stays beside the page (``<page>.png``), to look at after a failure."""
    import numpy as np
    from PIL import Image

    png = page.with_suffix(".png")
    args = (f"--screenshot={png}", f"--window-size={width},{height}", page.resolve().as_uri())
    done = subprocess.run(chromium_command(page.parent / "chromium-profile", *args), capture_output=True)
    assert done.returncode == 0 and png.is_file(), done.stderr.decode(errors="replace")[-2000:]
    return np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)


def pixels_near(img: Any, color: tuple[int, int, int] | str, tol: float = 14.0) -> Any:
    """Where an RGB image (``screenshot``) is within ``tol`` of ``color`` (RGB or "#rrggbb") in every channel:
    a boolean (height, width) mask."""
    import numpy as np

    if isinstance(color, str):
        color = (int(color[1:3], 16), int(color[3:5], 16), int(color[5:7], 16))
    return np.all(np.abs(img - np.array(color, dtype=np.float64)) <= tol, axis=2)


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
