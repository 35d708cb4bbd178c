"""The command line: help, argument errors (one line, exit 2), and the plan command's output."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import numpy as np
import pytest

from app.planner import NeedleSpec


def run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "app", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize("args", [["--help"], ["serve", "--help"], ["plan", "--help"], ["bench", "--help"]])  # fmt: skip
def test_help_exits_zero(args):
    result = run(*args)
    assert result.returncode == 0, result.stderr
    assert "usage:" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["plan", "--entry", "0", "0"], "--entry"),
        (["plan", "--entry", "0", "0", "x", "--normal", "0", "0", "-1"], "expected a number"),
        (["plan", "--entry", "0", "0", "nan", "--normal", "0", "0", "-1"], "finite"),
        (["plan", "--entry", "0", "0", "0.08"], "--normal"),
        (["plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "0"], "non-zero"),
        (["plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "-1", "--radius", "0"], "radius"),
        (["plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "-1", "--height-fraction", "1.5"], "height fraction"),
        (["plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "-1", "--n-yaw", "0"], "n-yaw"),
        (["--port", "99999"], "port"),
        (["--bogus"], "unrecognized"),
        (["bench", "nope"], "unknown benchmark"),
    ],
)  # fmt: skip
def test_bad_arguments_give_one_line_and_exit_2(args, message):
    result = run(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]
    assert "Traceback" not in result.stderr


def test_plan_json_lists_every_exit_with_the_documented_fields():
    result = run("plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "-1", "--json")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    exits = out["exits"]
    assert len(exits) == 72
    for e in exits:
        assert set(e) >= {"point", "viable", "arm", "score"}
        assert (e["arm"] is None) == (not e["viable"])
        assert 0.0 <= e["score"] <= 1.0
        dist = np.linalg.norm(np.array(e["point"]) - [0, 0, 0.08])
        assert dist == pytest.approx(NeedleSpec().bite, abs=1e-9)
    viable = sum(e["viable"] for e in exits)
    assert 0 < viable < len(exits)  # the default scene's map is informative


def test_plan_table_names_the_counts():
    result = run("plan", "--entry", "0", "0", "0.08", "--normal", "0", "0", "-1", "--n-yaw", "12")
    assert result.returncode == 0, result.stderr
    assert "exits viable" in result.stdout
    assert len(result.stdout.strip().splitlines()) == 3 + 12


def test_busy_port_fails_clearly_instead_of_moving():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        result = run("--port", str(port), timeout=30)
    assert result.returncode == 1
    assert f"port {port}" in result.stderr and "in use" in result.stderr


def test_serve_binds_loopback_unless_asked():
    from app.cli import _with_default_command, build_parser

    parser = build_parser()
    assert parser.parse_args(_with_default_command([])).host == "127.0.0.1"
    assert parser.parse_args(_with_default_command(["--port", "9000"])).host == "127.0.0.1"
    assert parser.parse_args(["serve", "--host", "0.0.0.0"]).host == "0.0.0.0"


def test_unusable_session_log_fails_clearly(tmp_path):
    result = run("--port", "0", "--session-log", str(tmp_path), timeout=60)  # a directory
    assert result.returncode == 1
    assert "error:" in result.stderr and str(tmp_path) in result.stderr
    assert "Traceback" not in result.stderr
