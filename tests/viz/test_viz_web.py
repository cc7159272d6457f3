"""The recording in Rerun's web viewer, in headless Chromium: the screenshot must show the viewer, not a blank.

Skips without Chromium (Debian's ``chromium`` package; CI installs it). The viewer is served by a separate
Python process (Rerun's gRPC proxy + its bundled web viewer on localhost), the recording is sent to it with
the pipeline's own ``--connect`` sink, and Chromium is driven over the DevTools protocol: screenshots are taken
until one shows the loaded viewer, or a deadline passes (no fixed sleeps).
"""

from __future__ import annotations

import os

os.environ["RERUN_TELEMETRY_ENABLED"] = "no"

import base64
import io
import json
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import chromium_command, needs_chromium, pixels_near
from test_viz import _robot_with_body, _trial

from grf_audit.viz import rerun as viz
from grf_audit.viz.rerun import RerunTarget, write_recording

pytestmark = needs_chromium
# The residual plot's line (the first channel's residual colour): no part of Rerun's own UI uses it.
MARKER_COLOR = viz._PALETTE[0]
DEADLINE_S = 120.0  # the wasm viewer loads in ~7 s here; a loaded CI machine (software rendering) gets room

_SERVER = """
import os, sys, time
os.environ["RERUN_TELEMETRY_ENABLED"] = "no"
import rerun as rr
server = rr.RecordingStream("grf_audit_test_viewer")  # kept: the gRPC server lives as long as the stream
url = server.serve_grpc(grpc_port=int(sys.argv[1]))
rr.serve_web_viewer(web_port=int(sys.argv[2]), open_browser=False, connect_to=url)
print(url, flush=True)
sys.stdin.read()  # until the test closes our stdin
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for(predicate, what: str, deadline: float):  # type: ignore[no-untyped-def]
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return bool(r.status == 200)
    except OSError:
        return False


class _DevTools:
    """The smallest DevTools-protocol client: one page, request/response by id."""

    def __init__(self, ws: Any) -> None:
        self._ws = ws
        self._id = 0

    def call(self, method: str, timeout: float = 30.0, **params: object) -> dict:
        """Send one command and wait for its own reply (a late reply to an earlier command is skipped)."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self._ws.recv(timeout=timeout))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg["result"])


def _rgb(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def _loaded(img: np.ndarray) -> bool:
    """The recording is on screen: not the loading screen (one colour and a line of text) nor the welcome
    screen: the residual's line covers a patch of the plot (~9,000 pixels here), on a picture with contrast."""
    return bool(img.mean(axis=2).std() > 15.0 and int(pixels_near(img, MARKER_COLOR).sum()) > 1500)


def test_web_viewer_shows_the_recording(tmp_path: Path) -> None:
    pytest.importorskip("websockets")
    pytest.importorskip("PIL")
    deadline = time.monotonic() + DEADLINE_S
    grpc_port, web_port = _free_port(), _free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", _SERVER, str(grpc_port), str(web_port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    browser = None
    try:
        assert server.stdout is not None
        grpc_url = server.stdout.readline().strip()
        assert grpc_url.startswith("rerun+http://"), grpc_url
        _wait_for(lambda: _http_ok(f"http://127.0.0.1:{web_port}/"), "the web viewer's HTTP port", deadline)
        write_recording(RerunTarget(connect_url=grpc_url), robot=_robot_with_body(), **_trial())

        profile = tmp_path / "chromium-profile"
        browser = subprocess.Popen(
            chromium_command(
                profile,
                "--window-size=1280,800",
                "--remote-debugging-port=0",  # Chromium picks a free port and writes it to the profile
                "about:blank",
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        port_file = profile / "DevToolsActivePort"
        _wait_for(port_file.is_file, "Chromium's DevTools port", deadline)
        port = int(_wait_for(lambda: port_file.read_text().split()[:1], "the port number", deadline)[0])
        pages = _wait_for(
            lambda: [
                p
                for p in json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5))
                if p.get("type") == "page"
            ],
            "a page",
            deadline,
        )
        from websockets.sync.client import connect

        with connect(pages[0]["webSocketDebuggerUrl"], max_size=64 * 2**20, open_timeout=10) as ws:
            devtools = _DevTools(ws)
            viewer = f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"
            devtools.call("Page.navigate", url=viewer)

            def screenshot_if_loaded() -> bytes | None:
                left = max(1.0, deadline - time.monotonic())
                try:
                    reply = devtools.call("Page.captureScreenshot", timeout=min(30.0, left), format="png")
                    png = base64.b64decode(reply["data"])
                except RuntimeError:  # between navigation and the page's first frame
                    return None
                except TimeoutError:  # a software-rendered frame still being drawn: ask again
                    return None
                (tmp_path / "viewer.png").write_bytes(png)  # the last one stays for a look after a failure
                return png if _loaded(_rgb(png)) else None

            png = _wait_for(screenshot_if_loaded, "a non-blank screenshot of the viewer", deadline)
        img = _rgb(png)
        assert img.shape[1] == 1280
        assert img.mean(axis=2).var() > 200.0  # not blank
        assert int(pixels_near(img, MARKER_COLOR).sum()) > 1500  # and our recording, not the welcome screen
    finally:
        for proc in (browser, server):
            if proc is None:
                continue
            if proc is server and server.stdin is not None:
                server.stdin.close()
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
