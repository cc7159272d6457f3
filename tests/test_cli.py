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
    # With the writer's helper process (a trial this short would otherwise write inline).
    env = dict(os.environ, TMPDIR=str(scratch), GRF_AUDIT_PROGRESS="0", GRF_AUDIT_PARALLEL="1")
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


def test_json_stays_json_with_progress_forced(capsys, monkeypatch, tmp_path, sim_trials):
    """The bar goes to stderr: stdout is the report and nothing else, even when the bar is forced on."""
    monkeypatch.setenv("GRF_AUDIT_PROGRESS", "1")
    code, out, err = _run(
        capsys, "audit", str(sim_trials["faulty"]), "--out", str(tmp_path / "o"), "--format", "json"
    )
    assert code == 1
    assert json.loads(out)["verdict"]["faulty"] == ["ft_right"]
    assert "verdict and report" in err  # the bar was drawn, on stderr


def test_closed_pipe_ends_quietly_with_sigpipe_status():
    """``inspect --json LOG | head -1``: the reader has gone; no message, and the status a process killed by
    SIGPIPE has (141), so that a pipeline's status does not claim success for output nobody read."""
    sample = Path(__file__).resolve().parents[1] / "sample_logs" / "walk_healthy.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "grf_audit_cli", "inspect", "--json", str(sample)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the command has loaded, let alone printed
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141
    assert err == b""


def test_help_documents_every_argument_the_exit_codes_and_the_fault_grammar():
    from grf_audit_cli.main import _parser

    parser = _parser()
    subparsers = next(a for a in parser._actions if a.dest == "command").choices
    for name, sub in subparsers.items():
        for action in sub._actions:
            assert action.help, f"{name} {action.dest} has no help"
        assert "1  at least one faulty sensor" in sub.format_help(), name
    simulate = subparsers["simulate"].format_help()
    assert "SENSOR[.CHANNEL]:TYPE[:MAGNITUDE][@START[-END]]" in simulate
    assert "saturation M" in simulate and "ft_right.fz:bias:+80@3.0-8.0" in simulate


_HEAVY = ("numpy", "pinocchio", "cvxpy", "rerun")


@pytest.mark.parametrize(
    "argv, names",
    [
        (["audit", "{tmp}/nope.mcap"], "nope.mcap: no such file"),
        (["audit", "{sample}", "--robot", "{tmp}/robot.json"], "robot.json: no such file"),
        (["audit", "{sample}", "--urdf", "{tmp}"], "is a directory"),
        (["audit", "{tmp}/empty.mcap"], "empty.mcap: empty file"),
        (["inspect", "{tmp}/nope.bag"], "nope.bag: no such file"),
        (["init", "{sample}", "--urdf", "{tmp}/robot.urdf"], "robot.urdf: no such file"),
    ],
)
def test_bad_input_file_is_reported_before_the_heavy_imports(tmp_path, argv, names):
    """A mistyped path is reported by the CLI itself, before the numerical stack is imported."""
    (tmp_path / "empty.mcap").write_bytes(b"")
    sample = Path(__file__).resolve().parents[1] / "sample_logs" / "walk_healthy.mcap"
    argv = [a.format(tmp=tmp_path, sample=sample) for a in argv]
    code = (
        "import json, sys\n"
        "from grf_audit_cli.main import main\n"
        "code = main(sys.argv[1:])\n"
        f"print(json.dumps([code, [m for m in {_HEAVY!r} if m in sys.modules]]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True)
    assert json.loads(r.stdout) == [2, []], r.stderr
    _one_line_error(r.stderr, names)


def test_missing_extra_hint_fits_a_checkout_and_an_installed_package(tmp_path):
    import importlib.util

    from grf_audit.errors import MissingExtraError

    # From this checkout: the editable install's command, and the index name for an installed package.
    msg = str(MissingExtraError("dask.distributed", "fleet"))
    assert "pip install -e '.[fleet]' in " in msg and "pip install 'grf-audit[fleet]'" in msg
    # The same module installed in site-packages (no pyproject.toml above it): the index name alone.
    site = tmp_path / "site-packages" / "grf_audit"
    site.mkdir(parents=True)
    source = Path(__file__).resolve().parents[1] / "grf_audit" / "errors.py"
    (site / "errors.py").write_text(source.read_text())
    spec = importlib.util.spec_from_file_location("installed_errors", site / "errors.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    msg = str(module.MissingExtraError("dask.distributed", "fleet"))
    assert msg == "dask.distributed is not installed: pip install 'grf-audit[fleet]'"


def test_simulated_trial_audits_the_same_with_its_written_configuration(capsys, tmp_path, sim_trials):
    """OUT.robot.json and OUT.urdf beside the MCAP are the configuration its metadata carries: a converted
    copy (which loses the metadata) audits with --robot to the same report."""
    log = sim_trials["faulty"]
    robot = log.with_name(log.stem + ".robot.json")
    assert json.loads(robot.read_text())["urdf"] == log.stem + ".urdf"  # relative, beside it
    assert (log.parent / (log.stem + ".urdf")).is_file()
    code_meta, _, _ = _run(capsys, "audit", str(log), "--out", str(tmp_path / "meta"))
    code_file, _, _ = _run(capsys, "audit", str(log), "--robot", str(robot), "--out", str(tmp_path / "file"))
    assert code_meta == code_file == 1
    meta = json.loads((tmp_path / "meta" / "report.json").read_text())
    file = json.loads((tmp_path / "file" / "report.json").read_text())
    assert meta["robot"].pop("config_source") != file["robot"].pop("config_source")
    assert meta == file
