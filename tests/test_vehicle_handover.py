"""The vehicle file as the single source of truth, and what the launcher checks before anything
starts: real files, the real launcher and processes (lockstep), the FC's own messages."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from analysis.flight_record import RecordError, read_flight_record, vehicle_for
from fc.airframe import AirframeError, parse_record_text, read_airframe
from fc.params.table import params_from_mapping
from sitl.vehicle import VEHICLES_DIR, load_vehicle
from tools import sitl_launch
from tools.log_limits import LogLimits, enforce
from tools.procs import ROOT

VEHICLES = sorted(VEHICLES_DIR.glob("*.toml"))


@pytest.mark.parametrize("path", VEHICLES, ids=lambda p: p.stem)
def test_fc_reads_the_airframe_the_simulator_flies(path: Path) -> None:
    """fc/airframe.py reads the simulator's vehicle files to the same numbers as sitl/vehicle.py
    (the FC does not import the simulator), and they make a valid parameter table."""
    v = load_vehicle(path)
    rec = read_airframe(path)
    want = {"VEH_MASS": v.mass, "VEH_IXX": v.inertia[0][0], "VEH_IYY": v.inertia[1][1],
            "VEH_IZZ": v.inertia[2][2], "MOT_K_F": v.k_f, "MOT_K_M": v.moment_constant,
            "MOT_W_IDLE": v.omega_idle, "MOT_W_MAX": v.omega_max, "MOT_TAU_UP": v.tau_up,
            "MOT_TAU_DN": v.tau_down}
    for i, (x, y, _z) in enumerate(v.rotor_positions):
        want[f"VEH_R{i + 1}_X"], want[f"VEH_R{i + 1}_Y"] = x, y
    assert rec.values.keys() == want.keys()
    for k, val in want.items():
        assert rec.values[k] == pytest.approx(val, rel=1e-12), k
    params_from_mapping(rec.values)  # in range
    assert rec.name == v.name
    assert parse_record_text(rec.text()) == rec  # the tlog record reads back


def test_rotor_order_the_mixer_cannot_fly_is_refused(tmp_path: Path) -> None:
    text = (VEHICLES_DIR / "iris.toml").read_text()
    bad = tmp_path / "swapped.toml"
    bad.write_text(text.replace('direction = "ccw"', 'direction = "CW_"', 1)
                   .replace('direction = "CW_"', 'direction = "cw"'))
    with pytest.raises(AirframeError, match=r"rotor\[0\].direction.*PX4 quad-X"):
        read_airframe(bad)


def test_changed_vehicle_file_is_not_taken_for_the_one_that_flew(tmp_path: Path) -> None:
    src = tmp_path / "mine.toml"
    src.write_text((VEHICLES_DIR / "iris.toml").read_text().replace('name = "iris"',
                                                                    'name = "mine"'))
    rec = read_airframe(src)
    assert vehicle_for(rec) == src
    src.write_text(src.read_text().replace("mass = 1.5", "mass = 1.6"))
    with pytest.raises(RecordError, match="not found as it flew.*pass --vehicle"):
        vehicle_for(rec)


def launch(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run(
        [sys.executable, str(ROOT / "tools" / "sitl_launch.py"), *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=str(ROOT),
    )


# the Iris-class default flies the demo in tests/test_launcher.py
@pytest.mark.parametrize("path", [p for p in VEHICLES if p.stem != "iris"], ids=lambda p: p.stem)
def test_every_vehicle_flies_the_default_demo_on_its_own_estimates(
    tmp_path: Path, path: Path
) -> None:
    """The launcher hands the vehicle (the racer) to both processes: the FC's estimates are its
    own, the tlog records it, the bound is its own, and every step of the demo settles."""
    name = load_vehicle(path).name
    r = launch("--vehicle", path.stem, "--log-dir", str(tmp_path), "--json", "--can", "none")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["settled"] and out["vehicle"] == name and not out["not_flown"]
    (tlog,) = tmp_path.glob("*.tlog")
    rec = read_flight_record(tlog)
    assert rec.vehicle is not None and rec.vehicle.name == name
    assert vehicle_for(rec.vehicle) == path
    for pname, value in read_airframe(path).values.items():
        assert rec.params[pname] == pytest.approx(value, rel=1e-6), pname  # float32 on the wire


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--param", "NOPE=1"], "--param 'NOPE=1': unknown parameter 'NOPE'"),
        (["--param", "ATT_RATE_MAX=1e9"], "ATT_RATE_MAX = 1e+09 is out of range; must be in"),
        (["--param", "ATT_RATE_MAX"], "expected NAME=VALUE"),
        (["--param", "MIX_SAT_MODE=1.5"], "is not an integer"),
        (["--vehicle", "nosuch"], "vehicle file not found"),
        (["--altitude", "10"], "--altitude needs --free-flight"),
        (["--instance", "300"], "--instance must be 0..254"),
        (["--log-max-runs", "-1"], "--log-max-runs must be >= 0"),
    ],
)
def test_bad_launcher_input_is_refused_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    """The launcher's own main(), in this process: it returns before starting anything."""
    code = sitl_launch.main([*args, "--log-dir", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err, err
    assert not list(tmp_path.rglob("*.tlog")), "nothing started, no log"


@pytest.mark.parametrize(
    ("events", "message"),
    [
        ("[[event]]\nt = 0.2\narm = true\n[[event]]\nt = 1.0\neuler_deg = [400, 0, 0]\n",
         "euler_deg roll 400 is out of range; must be in [-180, 180] deg"),
        ("[[event]]\nt = 1.0\neuler_deg = [0, 95, 0]\n",
         "euler_deg pitch 95 is out of range; must be in [-90, 90] deg"),
        ("[[event]]\nt = 2.0\narm = true\n[[event]]\nt = 1.0\neuler_deg = [10, 0, 0]\n",
         "event 2: t = 1 s comes before event 1 (t = 2 s); events must be in time order"),
    ],
)
def test_bad_scenarios_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], events: str, message: str
) -> None:
    sc = tmp_path / "bad.toml"
    sc.write_text('name = "bad"\n' + events)
    code = sitl_launch.main(["--scenario", str(sc), "--log-dir", str(tmp_path / "logs")])
    err = capsys.readouterr().err
    assert code == 2 and message in err, err
    assert not list(tmp_path.rglob("*.tlog"))


def test_a_step_while_disarmed_is_not_flown_and_fails_the_run(tmp_path: Path) -> None:
    sc = tmp_path / "late_arm.toml"
    sc.write_text(
        'name = "late arm"\nthrust = 0.52\nsettle_s = 1.0\n'
        "[[event]]\nt = 0.2\neuler_deg = [20, 0, 0]\n"
        "[[event]]\nt = 1.5\narm = true\n"
        "[[event]]\nt = 2.0\neuler_deg = [0, 0, 0]\n"
    )
    r = launch("--scenario", str(sc), "--log-dir", str(tmp_path), "--can", "none")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "NOT FLOWN: Scenario step at 0.20 s not flown: disarmed" in r.stdout, r.stdout
    assert "NOT every step settled" in r.stdout


def test_failed_start_leaves_no_log(tmp_path: Path) -> None:
    """The simulator cannot bind its port (taken): nothing flies, no tlog is left behind."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = launch("--sim-port", str(port), "--log-dir", str(tmp_path), "--can", "none",
                   timeout=60.0)
    assert r.returncode == 3, r.stderr
    assert "did not link" in r.stderr
    assert not list(tmp_path.glob("*.tlog")) and not list(tmp_path.glob("*.asc"))


def test_log_folder_keeps_the_newest_runs_within_count_and_size(tmp_path: Path) -> None:
    names = [f"2026-01-0{d}_10-00-00_fc.tlog" for d in range(1, 8)]
    for i, n in enumerate(names):
        p = tmp_path / n
        p.write_bytes(b"x" * 1000)
        p.with_suffix(".asc").write_bytes(b"y" * 500)
        os.utime(p, (1_000_000 + i, 1_000_000 + i))
    (tmp_path / "notes.txt").write_text("not a run: never deleted")
    deleted = enforce(tmp_path, LogLimits(max_runs=5, max_mb=0))
    assert [d.name for d in deleted] == names[:3]  # room for the new run: 4 kept
    assert sorted(p.name for p in tmp_path.glob("*.tlog")) == names[3:]
    assert not (tmp_path / names[0]).with_suffix(".asc").exists()
    deleted = enforce(tmp_path, LogLimits(max_runs=0, max_mb=0.0031))  # 3.1 kB: two runs
    assert [d.name for d in deleted] == names[3:5]
    assert (tmp_path / "notes.txt").exists()
    assert math.isfinite(LogLimits().max_mb)
