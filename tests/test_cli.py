"""The command line: exit codes, one-line errors naming the file, no half-written outputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import shared_path, verify_rrd
from grf_audit_cli.main import main


def _run(capsys, *argv):
    code = main(list(argv))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _one_line_error(err: str, must_contain: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert must_contain in lines[0], lines[0]


def test_missing_file_is_exit_2_with_path(capsys, tmp_path):
    missing = tmp_path / "nope.mcap"
    code, _, err = _run(capsys, "audit", str(missing), "--out", str(tmp_path / "out"))
    assert code == 2
    _one_line_error(err, "nope.mcap")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.parametrize("content", [b"", b"this is not a log at all\n" * 10, b"\x89MCAP0\r\n" + b"\x00" * 5])
def test_bad_file_is_exit_2(capsys, tmp_path, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    out = tmp_path / "out"
    code, _, err = _run(capsys, "audit", str(bad), "--out", str(out))
    assert code == 2
    _one_line_error(err, "bad.mcap")
    assert not out.exists() or not any(out.iterdir())


def test_bad_fault_spec_is_exit_2(capsys, tmp_path):
    code, _, err = _run(capsys, "simulate", str(tmp_path / "x.mcap"), "--fault", "ft_nowhere.fz:bias:1@0")
    assert code == 2
    _one_line_error(err, "--fault")
    assert not (tmp_path / "x.mcap").exists()


def test_bad_robot_config_names_the_field(capsys, tmp_path, sim_trials):
    cfg = tmp_path / "robot.json"
    cfg.write_text(json.dumps({"name": "x", "base_link": "trunk", "imu": {"link": 3}, "feet": {}}))
    code, _, err = _run(
        capsys, "audit", str(sim_trials["healthy"]), "--robot", str(cfg), "--out", str(tmp_path / "o")
    )
    assert code == 2
    _one_line_error(err, "robot.json")
    assert "imu" in err or "feet" in err


def test_foreign_mcap_without_walking_signals(capsys, tmp_path):
    f = shared_path("fixtures", "formats", "evo_nav2_turtlebot.mcap")
    code, out, _ = _run(capsys, "inspect", str(f))
    assert code == 0
    assert "/tf" in out and "nav_msgs/msg/Odometry" in out
    robot = tmp_path / "robot.json"
    from grf_audit.robot import suralp

    doc = suralp.config_document()
    robot.write_text(json.dumps(doc))
    # no URDF path in the document -> the error names the configuration
    code, _, err = _run(capsys, "audit", str(f), "--robot", str(robot), "--out", str(tmp_path / "o"))
    assert code == 2
    _one_line_error(err, "robot.json")


def test_foreign_mcap_audit_reports_missing_signals(capsys, tmp_path):
    f = shared_path("fixtures", "formats", "evo_nav2_turtlebot.mcap")
    from grf_audit.robot import suralp

    (tmp_path / "r.urdf").write_text(suralp.urdf())
    doc = dict(suralp.config_document(), urdf="r.urdf")
    (tmp_path / "robot.json").write_text(json.dumps(doc))
    code, _, err = _run(
        capsys, "audit", str(f), "--robot", str(tmp_path / "robot.json"), "--out", str(tmp_path / "o")
    )
    assert code == 2
    _one_line_error(err, "evo_nav2_turtlebot.mcap")
    assert "missing signals" in err or "absent" in err


def test_audit_healthy_and_faulty_exit_codes(capsys, tmp_path, sim_trials):
    code, out, err = _run(capsys, "audit", str(sim_trials["healthy"]), "--out", str(tmp_path / "h"))
    assert code == 0, out + err
    assert (tmp_path / "h" / "report.json").is_file()
    assert (tmp_path / "h" / "estimates.parquet").is_file()
    verify_rrd(tmp_path / "h" / "healthy.rrd")
    code, out, err = _run(capsys, "audit", str(sim_trials["faulty"]), "--out", str(tmp_path / "f"))
    assert code == 1, out + err
    report = json.loads((tmp_path / "f" / "report.json").read_text())
    assert report["verdict"]["faulty"] == ["ft_right"]
    ft = next(s for s in report["sensors"] if s["sensor"] == "ft_right")
    assert any(f["channel"] == "fz" and f["type"] == "bias" for f in ft["findings"])


def test_console_script_and_no_bare_cli_module():
    r = subprocess.run([sys.executable, "-m", "grf_audit_cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "grf-audit" in r.stdout
    r = subprocess.run([sys.executable, "-c", "import cli"], capture_output=True, text=True, cwd="/")
    assert r.returncode != 0


def test_terminated_audit_leaves_nothing(tmp_path):
    """SIGTERM (a ``kill``, a batch system's time limit) stops an audit as Ctrl-C does: exit 2 with one line,
    and no scratch files, helper processes or outputs left behind."""
    import signal
    import time

    scratch, out = tmp_path / "tmp", tmp_path / "out"
    scratch.mkdir()
    # The audit, made slow in its window loop so that the signal surely lands mid-way.
    code = (
        "import sys, time\n"
        "import grf_audit.audit as p\n"
        "real = p.estimate_windows\n"
        "def slow(*a, **k):\n"
        "    for w in real(*a, **k):\n"
        "        time.sleep(0.5)\n"
        "        yield w\n"
        "p.estimate_windows = slow\n"
        "from grf_audit_cli.main import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = dict(os.environ, TMPDIR=str(scratch), GRF_AUDIT_PROGRESS="0")
    sample = Path(__file__).resolve().parents[1] / "sample_logs" / "walk_healthy.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, "audit", str(sample), "--out", str(out)],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not any(scratch.glob("grf_audit-*/record")) and time.monotonic() < deadline:
        time.sleep(0.05)  # until the audit has read the log and started its windows
    assert any(scratch.glob("grf_audit-*")), "the audit never started"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.strip().splitlines() == ["grf-audit: interrupted"]
    assert list(scratch.iterdir()) == []  # scratch removed
    assert not out.exists()  # the output directory it created is gone too
