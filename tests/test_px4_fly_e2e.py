"""The launcher's PX4 path and the offboard driver against the real PX4 v1.16.1 SITL binary.

Needs a PX4 SITL build named by ``$PX4_BUILD_DIR`` (../shared/px4sitl/build.sh makes one;
docs/PX4_SITL.md), as tests/px4_util.py does: no path on this machine is guessed, so a clone
that happens to sit beside a build runs what CI runs. Where there is none (CI) the PX4 tests
skip, saying so; the error paths that need no PX4 always run. PX4 instances 7 and 8 (ports
4567/4568, 14547/14548), so a developer's PX4 on 0 is left alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools.procs import ROOT
from tools.px4_fly import build_problem, ports_in_use

_DIR = os.environ.get("PX4_BUILD_DIR", "")
BUILD = Path(_DIR) if _DIR and build_problem(Path(_DIR)) is None else None
needs_px4 = pytest.mark.skipif(
    BUILD is None, reason="no PX4 SITL build: set PX4_BUILD_DIR to a px4_sitl_default build of "
    "PX4 v1.16.1 (docs/PX4_SITL.md; CI has none)")


def _launch(tmp: Path, *args: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(ROOT / "tools" / "sitl_launch.py"), "--log-dir", str(tmp / "logs"),
         "--no-progress", *args],
        capture_output=True, text=True, timeout=timeout, cwd=str(ROOT),
    )


def test_missing_build_dir_is_a_clear_usage_error(tmp_path: Path) -> None:
    r = _launch(tmp_path, "--px4", str(tmp_path / "nowhere"))
    assert r.returncode == 2, r.stderr
    assert "does not exist" in r.stderr and "Traceback" not in r.stderr


def test_a_directory_that_is_no_px4_build_is_refused(tmp_path: Path) -> None:
    (tmp_path / "bin").mkdir()
    r = _launch(tmp_path, "--px4", str(tmp_path))
    assert r.returncode == 2, r.stderr
    assert "not a PX4 SITL build" in r.stderr and "Traceback" not in r.stderr


def _short_scenario(tmp: Path) -> Path:
    p = tmp / "short.toml"
    p.write_text(
        'name = "px4 short"\nsettle_s = 2.0\n'
        "[[event]]\nt = 0.2\narm = true\n"
        "[[event]]\nt = 1.0\neuler_deg = [20, 0, 0]\n"
        "[[event]]\nt = 3.0\neuler_deg = [0, -15, 30]\n")
    return p


@needs_px4
def test_px4_flies_the_default_demo_in_our_simulator_on_the_test_stand(tmp_path: Path) -> None:
    """`fly.sh --px4 BUILD`: PX4 v1.16.1 on our simulator's PX4 link (lockstep, the stand)
    flies every step of the default demo through OFFBOARD; the table is judged on the
    simulator's truth with PX4's estimate beside it, and PX4's working files stay in the run's
    log folder."""
    assert BUILD is not None
    if ports_in_use(7):
        pytest.skip("PX4 instance 7's ports are in use on this machine")
    r = _launch(tmp_path, "--px4", str(BUILD), "-i", "7", "--json")
    # exit 1 = a step did not settle within 2 deg of the simulator's truth (checked below)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    out = json.loads(r.stdout)
    steps = out["steps"]
    from fc.scenario import load_scenario
    from tools.compare_px4_firmware import on_estimate, same_steps

    expected = len(load_scenario(ROOT / "scenarios" / "default.toml").targets())
    assert len(steps) == expected
    assert out["not_flown"] == []
    # every step flown to its target: within 5 % of the step on the truth (PX4's slow yaw can
    # end a combined step along the 2-deg band's edge, and its EKF2 heading can drift 2-5 deg
    # from the truth after the fast yaw steps: docs/PX4_SITL.md), and the exit code says
    # whether every step settled within 2 deg of the truth
    assert all(s["settling_time_5pct_s"] is not None for s in steps), r.stderr[-3000:]
    assert all(s["final_error_deg"] < 5.0 for s in steps), r.stderr[-3000:]
    assert (r.returncode == 0) == all(s["settling_time_s"] is not None for s in steps)
    # the same steps judged on PX4's estimate, paired by start time; the estimate's analysis
    # leaves out a step with no estimate sample at its start (seen: 1 of 8 in 1 of 10 runs)
    on_est = same_steps(dict(enumerate(steps)), on_estimate(out["logs"][0]["path"]))
    est_rows = [row for row in on_est.values() if row.get("log") == "PX4 (its estimate)"]
    assert len(est_rows) >= expected - 1, [row["t_start_s"] for row in est_rows]
    assert all(row["settling_time_5pct_s"] is not None for row in est_rows), r.stderr[-3000:]
    # no failsafe on the way (the launcher's flight_params: offboard-loss timeout scaled for
    # lockstep, the failure detector off for the deliberate big tilts)
    px4_log = next((tmp_path / "logs").glob("*.px4/px4.log")).read_text(errors="replace")
    assert "Failsafe activated" not in px4_log, px4_log[-3000:]
    # judged on the truth, PX4's EKF2 estimate kept beside it and close to it
    assert "HIL_STATE_QUATERNION" in out["logs"][0]["attitude_source"]
    assert out["estimator"]["rms_deg"] < 2.0
    assert list((tmp_path / "logs").glob("*.px4/px4.log"))
    assert not ports_in_use(7), "PX4 or the simulator was left running"


@needs_px4
def test_mavsdk_offboard_attitude_example_flies_px4_in_our_simulator(tmp_path: Path) -> None:
    """`fly.sh --px4 BUILD --gcs`: PX4 and our simulator in real time for ground stations;
    MAVSDK's classic offboard-attitude example (tools/mavsdk_offboard_attitude.py) arms PX4,
    flies roll, pitch, yaw and level, and PX4 holds each within 2 deg."""
    assert BUILD is not None
    pytest.importorskip("mavsdk", reason="MAVSDK (mavsdk 4.x) is not installed")
    if ports_in_use(8):
        pytest.skip("PX4 instance 8's ports are in use on this machine")
    launcher = subprocess.Popen(
        [sys.executable, str(ROOT / "tools" / "sitl_launch.py"), "--px4", str(BUILD), "-i", "8",
         "--gcs", "--duration", "60", "--log-dir", str(tmp_path / "logs")],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=str(ROOT))
    try:
        r = subprocess.run(
            [sys.executable, str(ROOT / "tools" / "mavsdk_offboard_attitude.py"), "-i", "8",
             "--hold", "2.5"], capture_output=True, text=True, timeout=90, cwd=str(ROOT))
    finally:
        launcher.terminate()
        _, err = launcher.communicate(timeout=30)
    assert r.returncode == 0, r.stderr[-3000:] + "\n--- launcher:\n" + err[-2000:]
    assert r.stderr.count("deg from the target") == 4
    assert launcher.returncode == 0, err[-2000:]
    assert not ports_in_use(8), "PX4 or the simulator was left running"


@needs_px4
def test_px4_gated_steps_start_on_the_simulation_time_grid(tmp_path: Path) -> None:
    """`--px4-gate`: every setpoint is sent while the simulator holds, on a 20-ms grid of
    simulated time, so PX4 stamps each new target (ATTITUDE_TARGET) on that grid; short
    scenario, free flight."""
    assert BUILD is not None
    if ports_in_use(7):
        pytest.skip("PX4 instance 7's ports are in use on this machine")
    r = _launch(tmp_path, "--px4", str(BUILD), "-i", "7", "--px4-gate", "--free-flight",
                "--altitude", "3", "--scenario", str(_short_scenario(tmp_path)), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    steps = json.loads(r.stdout)["steps"]
    assert len(steps) == 2 and all(s["settling_time_s"] is not None for s in steps)
    # PX4 stamps a setpoint with its clock while held (one 4-ms period before the hold):
    # both targets on the same 20-ms phase, exactly the scenario's 2.0 s apart
    ms = [round(s["t_start_s"] * 1000) for s in steps]
    assert len({m % 20 for m in ms}) == 1, ms
    assert ms[1] - ms[0] == 2000, ms
    assert not ports_in_use(7)
