"""The SITL launch script, end to end: real processes, real sockets, the default demo."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from analysis.flightlog import load_flight
from fc.scenario import SCENARIOS_DIR, load_scenario

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"


def launch(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(LAUNCH), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=str(ROOT),
    )


def leftovers(marker: str) -> list[str]:
    out = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if marker in cmd and "pytest" not in cmd:
            out.append(cmd)
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess[str], Path]:
    logs = tmp_path_factory.mktemp("demo_logs")
    return launch("--json", "--can", "none", "--log-dir", str(logs)), logs


def test_default_demo_settles_every_step_in_lockstep(
    demo: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    result, logs = demo
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads(result.stdout)
    scenario = load_scenario(SCENARIOS_DIR / "default.toml")
    assert report["settled"] is True
    assert len(report["steps"]) == len(scenario.targets())
    for step in report["steps"]:
        assert step["settling_time_s"] is not None
        assert step["final_error_deg"] < 2.0
    # the tlog is where the report says, and the analysis of it agrees
    tlog = Path(report["tlog"])
    assert tlog.parent == logs and tlog.exists()
    flight = load_flight(tlog)
    assert flight.t[-1] - flight.t[0] >= scenario.duration_s - 0.1
    assert not leftovers(str(logs)), "a child process is still running"


def test_demo_table_is_printed(tmp_path: Path) -> None:
    scen = tmp_path / "short.toml"
    scen.write_text(
        'name = "short"\nthrust = 0.52\n'
        "[[event]]\nt = 0.1\narm = true\n"
        "[[event]]\nt = 0.3\neuler_deg = [20, 0, 0]\n"
        "[[event]]\nt = 1.5\ndisarm = true\n"
    )
    result = launch("--scenario", str(scen), "--can", "none", "--log-dir", str(tmp_path))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "settle s" in result.stdout and "tlog:" in result.stdout
    assert "every step settled" in result.stdout


def test_bad_scenario_is_a_clear_usage_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[[event]]\nt = 'soon'\narm = true\n")
    result = launch("--scenario", str(bad), "--log-dir", str(tmp_path))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert "bad.toml" in result.stderr
    missing = launch("--scenario", str(tmp_path / "nope.toml"), "--log-dir", str(tmp_path))
    assert missing.returncode == 2 and "not found" in missing.stderr


def test_a_child_that_dies_stops_everything(tmp_path: Path) -> None:
    # the simulator cannot bind a port that is taken, exits, and the launcher stops the rest
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        result = launch(
            "--sim-port", str(port), "--can", "none", "--log-dir", str(tmp_path), timeout=60
        )
    assert result.returncode == 3, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    assert not leftovers(str(tmp_path)), "a child process is still running"


def test_bad_vehicle_is_a_clear_usage_error(tmp_path: Path) -> None:
    result = launch("--vehicle", str(tmp_path / "nope.toml"), "--log-dir", str(tmp_path))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "nope.toml" in result.stderr
