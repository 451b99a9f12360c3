"""Log analysis (analysis/*, tools/analyze_log.py): real lockstep flights, ground truth,
corruption, bad files, reports, comparison, CAN logs and analytic trajectories."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from analysis.flightlog import FlightLogError, load_flight
from analysis.steps import step_metrics
from geometry import quaternion as qm
from protocol.tlog import TlogWriter, iter_tlog_packets, read_tlog
from tests.sitl_pair import SitlPair, wait_for

ROOT = Path(__file__).resolve().parent.parent
TOOL = ROOT / "tools" / "analyze_log.py"
LAUNCH = ROOT / "tools" / "sitl_launch.py"

SCENARIO = """
name = "analysis test"
settle_s = 1.0
thrust = 0.52
[[event]]
t = 0.1
arm = true
[[event]]
t = 0.3
euler_deg = [40, 0, 0]
[[event]]
t = 1.5
euler_deg = [0, 0, 180]
[[event]]
t = 3.0
euler_deg = [0, -30, 180]
[[event]]
t = 4.0
disarm = true
"""
STEP_TIMES = (0.3, 1.5, 3.0)


def run_tool(*args: str | Path, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(TOOL), *map(str, args)], capture_output=True, text=True,
        timeout=timeout, cwd=str(ROOT),
    )


def launch(tmp: Path, *extra: str, ok: tuple[int, ...] = (0,)) -> tuple[Path, Path | None]:
    scen = tmp / "scenario.toml"
    scen.write_text(SCENARIO)
    logs = tmp / "logs"
    r = subprocess.run(
        [sys.executable, str(LAUNCH), "--scenario", str(scen), "--log-dir", str(logs), *extra],
        capture_output=True, text=True, timeout=120, cwd=str(ROOT),
    )
    assert r.returncode in ok, r.stdout + r.stderr
    tlog = next(logs.glob("*.tlog"))
    asc = tlog.with_suffix(".asc")
    return tlog, (asc if asc.exists() else None)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path | None]:
    """A real lockstep flight of the launcher (with the CAN bus, so there is a .asc too)."""
    return launch(tmp_path_factory.mktemp("flight"))


@pytest.fixture(scope="module")
def slow_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same scenario with a lower body-rate limit: the 'after' of a gain change."""
    return launch(tmp_path_factory.mktemp("slow"), "--can", "none",
                  "--param", "ATT_RATE_MAX=150", ok=(0, 1))[0]  # 1: a step did not settle


@pytest.fixture(scope="module")
def truth_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our own process start: the simulator sends ground truth every period."""
    tmp = tmp_path_factory.mktemp("truth")
    scen = tmp / "scenario.toml"
    scen.write_text(SCENARIO)
    pair = SitlPair(tmp, lockstep=True, sim_args=["--truth-divider", "1"],
                    fc_args=["--scenario", str(scen)])
    try:
        pair.start()
        assert pair.fc is not None
        fc = pair.fc
        assert wait_for(lambda: fc.poll() is not None, 60.0), pair.logs()
        assert fc.returncode == 0, pair.logs()
    finally:
        pair.stop()
    assert pair.tlog is not None
    return pair.tlog


def json_of(*args: str | Path) -> dict[str, Any]:
    r = run_tool("--json", *args)
    assert r.returncode == 0, r.stderr
    obj: dict[str, Any] = json.loads(r.stdout)
    return obj


# --------------------------------------------------------------------------------------------
# Ground truth: a direct computation on HIL_STATE_QUATERNION, sample by sample


def direct_metrics(t: np.ndarray, q: np.ndarray, w: np.ndarray, t0: float, t1: float,
                   goal: tuple[float, ...]) -> dict[str, float]:
    """Step metrics computed the plain way from samples (no interpolation)."""
    idx = [i for i in range(len(t)) if t0 - 1e-9 <= t[i] <= t1 + 1e-9]
    start = tuple(q[idx[0]])
    g = qm.normalize(goal)
    v, half = qm.axis_half_angle(qm.difference(start, g))
    step = math.degrees(2 * half)
    prev = start
    prog, err, gc = [], [], []
    q_step = qm.mul((0.0, *v), start)
    for i in idx:
        qi = tuple(q[i])
        if qm.dot(qi, prev) < 0:
            qi = tuple(-x for x in qi)
        prev = qi
        rel = qm.mul(qi, qm.conj(start))
        along = rel[1] * v[0] + rel[2] * v[1] + rel[3] * v[2]
        prog.append(math.degrees(2 * math.atan2(along, rel[0])))
        err.append(math.degrees(qm.angle_between(qi, g)))
        a, b = qm.dot(qi, start), qm.dot(qi, q_step)
        gc.append(math.degrees(2 * math.asin(min(1.0, math.sqrt(max(0.0, 1 - a * a - b * b))))))
    ts = [t[i] - t0 for i in idx]
    t10 = next(ts[k] for k, p in enumerate(prog) if p >= 0.1 * step)
    t90 = next(ts[k] for k, p in enumerate(prog) if p >= 0.9 * step)
    last_out = max(k for k, e in enumerate(err) if e > 2.0)
    return {
        "step_deg": step,
        "rise_time_s": t90 - t10,
        "settling_time_s": ts[last_out + 1],
        "overshoot_deg": max(0.0, max(prog) - step),
        "final_error_deg": err[-1],
        "max_great_circle_deviation_deg": max(gc),
        "peak_rate_dps": max(math.degrees(float(np.linalg.norm(w[i]))) for i in idx),
    }


@pytest.mark.parametrize("component", [51, 1])
def test_metrics_agree_with_ground_truth(truth_flight: Path, component: int) -> None:
    """The analysis of the logged attitude (the simulator's 500 Hz stream, or the flight
    controller's own 50 Hz stream as a ground station records it) agrees with a direct
    computation on the simulator's ground truth within one sample of the stream analysed."""
    f = load_flight(truth_flight, prefer_component=component)
    assert f"component {component}" in f.attitude_source
    assert f.t_truth is not None and f.q_truth is not None and f.w_truth is not None
    steps = step_metrics(f.t, f.q, f.t_target, f.q_target, f.w, t_stops=f.t_disarm)
    assert [round(s.t_start_s, 3) for s in steps] == list(STEP_TIMES)
    dt = float(np.median(np.diff(f.t)))
    assert dt == pytest.approx(0.002 if component == 51 else 0.02, rel=0.01)
    for s in steps:
        t1 = s.t_start_s + s.window_s
        d = direct_metrics(f.t_truth, f.q_truth, f.w_truth, s.t_start_s, t1, s.q_goal)
        # the angle (and rate) the vehicle moves in one sample of the stream analysed
        moved = s.peak_rate_dps * dt if s.peak_rate_dps else 0.0
        assert abs(s.step_deg - d["step_deg"]) <= moved + 1e-3
        for key in ("rise_time_s", "settling_time_s"):
            got = getattr(s, key)
            assert got is not None
            assert abs(got - d[key]) <= dt + 1e-6, (key, s.t_start_s, got, d[key])
        for key in ("overshoot_deg", "final_error_deg", "max_great_circle_deviation_deg"):
            assert abs(getattr(s, key) - d[key]) <= moved + 1e-3, (key, getattr(s, key), d[key])
        assert s.peak_rate_dps is not None
        # the peak rate sampled at the stream's times: within a sample's change of rate
        w_deg = np.degrees(np.linalg.norm(f.w_truth, axis=1))
        change = float(np.max(np.abs(np.diff(w_deg)))) * dt / 0.002
        assert abs(s.peak_rate_dps - d["peak_rate_dps"]) <= change + 1e-3


# --------------------------------------------------------------------------------------------
# The real flight through the CLI


def test_cli_table_json_csv_html_plots(flight: tuple[Path, Path | None], tmp_path: Path) -> None:
    tlog, _ = flight
    out_csv, out_html, plots = tmp_path / "s.csv", tmp_path / "r.html", tmp_path / "plots"
    r = run_tool(tlog, "--csv", out_csv, "--html", out_html, "--plots", plots)
    assert r.returncode == 0, r.stderr
    assert "settle s" in r.stdout and "bound s" in r.stdout and "Traceback" not in r.stderr
    obj = json_of(tlog)
    steps = obj["steps"]
    assert [round(s["t_start_s"], 3) for s in steps] == list(STEP_TIMES)
    required = ("t_start_s", "step_deg", "rise_time_s", "settling_time_s", "overshoot_deg",
                "final_error_deg", "max_great_circle_deviation_deg", "settling_time_5pct_s",
                "rms_error_deg", "peak_rate_dps", "saturation_time_s", "settling_ratio")
    for s in steps:
        assert set(required) <= set(s)
        assert s["settling_time_s"] is not None and s["settling_time_s"] > 0
        # the time-optimal bound is a lower bound of what the law achieves
        assert s["bound_settling_s"] > 0 and s["settling_ratio"] >= 1.0
        assert s["rise_time_s"] < s["settling_time_s"] < s["window_s"]
    assert steps[1]["step_deg"] == pytest.approx(180.0, abs=0.5)
    assert obj["logs"][0]["attitude_source"].endswith("component 51")
    rows = list(csv.DictReader(out_csv.open()))
    assert len(rows) == len(steps)
    for row, s in zip(rows, steps, strict=True):
        assert float(row["settling_time_s"]) == pytest.approx(s["settling_time_s"])
        assert float(row["step_deg"]) == pytest.approx(s["step_deg"])
    names = sorted(p.name for p in plots.glob("*.png"))
    assert names == ["attitude.png", "error.png", "motors.png", "rates.png", "steps.png",
                     "torque.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in plots.glob("*.png"))
    page = out_html.read_text()
    srcs = re.findall(r"src='([^']*)'", page)
    assert len(srcs) == len(names) and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "<link" not in page and "<script" not in page and "http" not in page
    assert page.count("<tr>") == len(steps) + 1


def test_compare_two_runs(flight: tuple[Path, Path | None], slow_flight: Path,
                          tmp_path: Path) -> None:
    """Before/after a gain change: both in one table and one JSON, and the lower rate limit
    shows as a slower settling of every large step."""
    tlog, _ = flight
    r = run_tool(tlog, slow_flight, "--label", "fast", "--label", "slow", "--plots",
                 tmp_path / "p")
    assert r.returncode == 0, r.stderr
    assert re.search(r"^\s+1 fast ", r.stdout, re.M) and re.search(r"^\s+1 slow ", r.stdout, re.M)
    assert "summary per log" in r.stdout
    obj = json_of(tlog, slow_flight)
    assert len(obj["logs"]) == 2
    fast = [s for s in obj["steps"] if s["log_index"] == 0]
    slow = [s for s in obj["steps"] if s["log_index"] == 1]
    assert len(fast) == len(slow) == 3
    for a, b in zip(fast, slow, strict=True):
        assert b["settling_time_s"] is None or b["settling_time_s"] > a["settling_time_s"]
        assert b["peak_rate_dps"] < a["peak_rate_dps"]


def test_ground_station_view_of_our_vehicle(flight: tuple[Path, Path | None],
                                            tmp_path: Path) -> None:
    """What MAVProxy or QGroundControl record from our flight controller: only component 1
    (ATTITUDE_QUATERNION at 50 Hz, ATTITUDE_TARGET, SERVO_OUTPUT_RAW), no HIL messages."""
    tlog, _ = flight
    gcs = tmp_path / "gcs.tlog"
    codec = mavlink.MAVLink(None)
    with TlogWriter(gcs) as w:
        for t_us, pkt in iter_tlog_packets(tlog):
            m = codec.decode(bytearray(pkt))
            if m.get_srcComponent() == 1 and not m.get_type().startswith("HIL_"):
                w.write(pkt, t_us)
    assert "HIL_ACTUATOR_CONTROLS" not in read_tlog(gcs).available_types
    obj = json_of(gcs)
    log = obj["logs"][0]
    assert log["attitude_source"].endswith("component 1")
    assert log["motor_source"] == "SERVO_OUTPUT_RAW"
    full = json_of(tlog)["steps"]
    assert len(obj["steps"]) == len(full)
    for a, b in zip(obj["steps"], full, strict=True):
        assert a["sample_period_s"] == pytest.approx(0.02, rel=0.01)
        assert abs(a["settling_time_s"] - b["settling_time_s"]) <= 0.02 + 1e-6


def test_corrupted_log_still_analysed(flight: tuple[Path, Path | None], tmp_path: Path) -> None:
    tlog, _ = flight
    data = bytearray(tlog.read_bytes())
    rng = np.random.default_rng(6)
    for pos in rng.integers(0, len(data), 40):  # bit flips
        data[pos] ^= 1 << int(rng.integers(0, 8))
    mid = len(data) // 2
    data[mid:mid] = rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()  # garbage
    data += b"\xfd\x09\x00"  # a truncated packet at the end
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data))
    r = run_tool(bad)
    assert r.returncode == 0, r.stderr
    assert "skipped" in r.stdout
    obj = json_of(bad)
    log = obj["logs"][0]
    assert log["bad_bytes_skipped"] >= 5000 and log["bad_regions"] >= 2
    clean = json_of(tlog)["steps"]
    assert len(obj["steps"]) == len(clean)
    for a, b in zip(obj["steps"], clean, strict=True):
        # a few records lost: the metrics stay within a couple of samples
        assert abs(a["settling_time_s"] - b["settling_time_s"]) <= 0.01
        assert a["step_deg"] == pytest.approx(b["step_deg"], abs=0.5)


@pytest.mark.parametrize("content", [None, b"", b"not a tlog at all " * 100])
def test_missing_empty_or_garbage_file_exit_2(tmp_path: Path, content: bytes | None) -> None:
    p = tmp_path / "x.tlog"
    if content is not None:
        p.write_bytes(content)
    for extra in ((), ("--json",)):
        r = run_tool(p, *extra)
        assert r.returncode == 2
        assert "Traceback" not in r.stderr and str(p) in r.stderr
        assert ("no such file" in r.stderr.lower() or "empty" in r.stderr.lower()
                or "no valid" in r.stderr.lower() or "mavlink" in r.stderr.lower())


def test_usage_errors_exit_2(tmp_path: Path) -> None:
    assert run_tool().returncode == 2
    assert run_tool("--no-such-flag").returncode == 2
    r = run_tool("--help")
    assert r.returncode == 0 and "--vehicle" in r.stdout and "--can" in r.stdout
    r = run_tool(tmp_path / "a.tlog", "--vehicle", tmp_path / "nope.toml")
    assert r.returncode == 2 and "Traceback" not in r.stderr


# --------------------------------------------------------------------------------------------
# Synthetic logs: known analytic trajectories


def rotation(axis: tuple[float, float, float], angle_deg: float) -> qm.Quat:
    return qm.from_axis_angle(axis, math.radians(angle_deg))


def write_synthetic(
    path: Path,
    steps: list[tuple[float, qm.Quat, Callable[[float], float], tuple[float, float, float]]],
    t_end: float,
    *,
    q_initial: qm.Quat = qm.IDENTITY,
    dt: float = 0.002,
    euler: bool = False,
    with_target: bool = True,
) -> None:
    """Attitude at ``dt`` and ATTITUDE_TARGET every 10 samples. Each step is (t0, q_goal,
    angle(t - t0) in degrees, world axis): the attitude is ``rotation(axis, angle) *
    q_before``; the target is ``q_goal`` from ``t0`` on."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    n = int(round(t_end / dt)) + 1
    with TlogWriter(path) as w:
        for i in range(n):
            t = i * dt
            q_before, target, q = q_initial, q_initial, q_initial
            omega = (0.0, 0.0, 0.0)
            for t0, goal, angle, axis in steps:
                if t >= t0 - 1e-12:
                    q_before = target
                    target = goal
                    a = angle(t - t0)
                    q = qm.mul(rotation(axis, a), q_before)
                    h = 1e-6
                    rate = math.radians(angle(t - t0 + h) - angle(max(t - t0 - h, 0.0))) / (
                        2 * h if t - t0 >= h else h + (t - t0))
                    omega = qm.rotate_inverse(q, tuple(rate * c for c in axis))
            ms = int(round(t * 1000))
            if euler:
                r, p, y = qm.to_euler(q)
                msg: Any = mavlink.MAVLink_attitude_message(ms, r, p, y, *omega)
            else:
                msg = mavlink.MAVLink_attitude_quaternion_message(ms, *q, *omega, [0, 0, 0, 0])
            w.write(msg.pack(mav), 1_700_000_000_000_000 + int(t * 1e6))
            if with_target and (i % 10 == 0 or any(abs(t - s[0]) < 1e-9 for s in steps)):
                tm = mavlink.MAVLink_attitude_target_message(ms, 0, list(target), 0, 0, 0, 0.5)
                w.write(tm.pack(mav), 1_700_000_000_000_000 + int(t * 1e6))


def analyse_json(path: Path) -> dict[str, Any]:
    return json_of(path, "--rate-max-dps", "0")


def test_first_order_exponential(tmp_path: Path) -> None:
    """angle(t) = step * (1 - exp(-t/tau)) about a fixed axis: rise = ln(9) tau, settling to
    2 deg = tau ln(step/2), to 5 % = tau ln(20), no overshoot, on the great circle."""
    tau, step = 0.08, 60.0
    axis = (0.6, 0.0, 0.8)
    goal = rotation(axis, step)
    p = tmp_path / "exp.tlog"
    write_synthetic(p, [(0.5, goal, lambda s: step * (1 - math.exp(-s / tau)), axis)], 2.0)
    for euler in (False, True):
        if euler:
            p = tmp_path / "exp_euler.tlog"
            write_synthetic(p, [(0.5, goal, lambda s: step * (1 - math.exp(-s / tau)), axis)],
                            2.0, euler=True)
        (s,) = analyse_json(p)["steps"]
        assert s["t_start_s"] == pytest.approx(0.5)
        assert s["step_deg"] == pytest.approx(step, abs=1e-3)
        assert s["rise_time_s"] == pytest.approx(math.log(9) * tau, abs=1e-4)
        assert s["settling_time_s"] == pytest.approx(tau * math.log(step / 2), abs=1e-4)
        assert s["settling_time_5pct_s"] == pytest.approx(tau * math.log(20), abs=1e-4)
        assert s["overshoot_deg"] == pytest.approx(0.0, abs=1e-3)
        assert s["max_great_circle_deviation_deg"] < 1e-2
        window = 1.5
        assert s["final_error_deg"] == pytest.approx(step * math.exp(-window / tau), abs=1e-3)
        rms = step * math.sqrt(tau / (2 * window) * (1 - math.exp(-2 * window / tau)))
        assert s["rms_error_deg"] == pytest.approx(rms, rel=0.01)
        assert s["peak_rate_dps"] == pytest.approx(step / tau, rel=0.03)
        assert s["saturation_time_s"] is None


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_half_turn_with_overshoot(tmp_path: Path, sign: float) -> None:
    """A 180-degree yaw step, either way round, with an underdamped approach that passes 180
    degrees: y = 1 - exp(-t/tau) (cos(w t) + sin(w t) / (w tau)); overshoot = 180 exp(-pi/(w
    tau)) although the shortest-path angle wraps past 180."""
    tau, om = 0.05, 25.0

    def angle(s: float) -> float:
        return sign * 180.0 * (1 - math.exp(-s / tau) * (math.cos(om * s)
                                                         + math.sin(om * s) / (om * tau)))

    goal = rotation((0.0, 0.0, 1.0), 180.0)
    p = tmp_path / "half.tlog"
    write_synthetic(p, [(0.2, goal, angle, (0.0, 0.0, 1.0))], 1.5)
    (s,) = analyse_json(p)["steps"]
    assert s["step_deg"] == pytest.approx(180.0, abs=1e-3)
    assert s["path_deg"] == pytest.approx(180.0, abs=1e-3)
    assert s["overshoot_deg"] == pytest.approx(180.0 * math.exp(-math.pi / (om * tau)), abs=0.01)
    assert s["max_great_circle_deviation_deg"] < 1e-2
    assert s["settling_time_s"] is not None and s["final_error_deg"] < 1e-3
    # settling: the last time the envelope-bounded error leaves 2 deg, found on a fine grid
    ts = np.arange(0, 1.3, 1e-5)
    err = np.array([abs(abs(angle(x)) - 180.0) for x in ts])
    assert s["settling_time_s"] == pytest.approx(ts[np.flatnonzero(err > 2.0)[-1]], abs=1e-3)


def test_window_ends_before_settling_and_first_target_not_a_step(tmp_path: Path) -> None:
    """The log starts mid-flight at a 30-degree roll with that target (not a step), steps to
    level, and ends before the slow second step settles: settling is null."""
    tau = 0.2
    roll30 = rotation((1.0, 0.0, 0.0), 30.0)
    yaw90 = rotation((0.0, 0.0, 1.0), 90.0)
    p = tmp_path / "short.tlog"
    write_synthetic(
        p,
        [(0.0, roll30, lambda s: 0.0, (1.0, 0.0, 0.0)),
         (0.4, qm.IDENTITY, lambda s: -30.0 * (1 - math.exp(-s / tau)), (1.0, 0.0, 0.0)),
         (2.0, yaw90, lambda s: 90.0 * (1 - math.exp(-s / tau)), (0.0, 0.0, 1.0))],
        2.3, q_initial=roll30,
    )
    steps = analyse_json(p)["steps"]
    assert [round(s["t_start_s"], 3) for s in steps] == [0.4, 2.0]
    assert steps[0]["step_deg"] == pytest.approx(30.0, abs=1e-3)
    assert steps[0]["settling_time_s"] == pytest.approx(tau * math.log(15), abs=1e-4)
    assert steps[1]["settling_time_s"] is None and steps[1]["settling_time_5pct_s"] is None
    assert steps[1]["final_error_deg"] == pytest.approx(90 * math.exp(-0.3 / tau), abs=1e-2)
    r = run_tool(p)
    assert r.returncode == 0 and "never" in r.stdout


def test_missing_messages_exit_1(tmp_path: Path) -> None:
    no_target = tmp_path / "no_target.tlog"
    write_synthetic(no_target, [], 1.0, with_target=False)
    r = run_tool(no_target)
    assert r.returncode == 1 and "ATTITUDE_TARGET" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(FlightLogError, match="ATTITUDE_TARGET"):
        load_flight(no_target)
    only_hb = tmp_path / "hb.tlog"
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(only_hb) as w:
        for i in range(5):
            w.write(mavlink.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(mav), 10**15 + i)
    r = run_tool(only_hb)
    assert r.returncode == 1
    assert "ATTITUDE_QUATERNION or ATTITUDE" in r.stderr and "HEARTBEAT" in r.stderr
    # a good log and a bad one: the good one is still reported, the exit code says 1
    good = tmp_path / "good.tlog"
    write_synthetic(good, [(0.2, rotation((1.0, 0, 0), 20.0),
                            lambda s: 20 * (1 - math.exp(-s / 0.05)), (1.0, 0, 0))], 1.0)
    r = run_tool(good, only_hb)
    assert r.returncode == 1 and "[good]" in r.stdout


# --------------------------------------------------------------------------------------------
# CAN


def test_can_log_summary(flight: tuple[Path, Path | None], tmp_path: Path) -> None:
    tlog, asc = flight
    assert asc is not None
    r = run_tool("--can", asc, "--plots", tmp_path / "p")
    assert r.returncode == 0, r.stderr
    assert "esc.RawCommand" in r.stdout and "NodeStatus per node" in r.stdout
    assert (tmp_path / "p" / "can.png").exists()
    obj = json_of(asc)  # detected by the extension
    (can,) = obj["can"]
    # one RawCommand per control period, like HIL_ACTUATOR_CONTROLS on the MAVLink side
    n_hil = read_tlog(tlog).stats.records_by_type["HIL_ACTUATOR_CONTROLS"]
    assert abs(can["raw_command_count"] - n_hil) <= 0.02 * n_hil
    assert sorted(can["esc"]) == ["0", "1", "2", "3"]
    assert all(e["rpm_max"] > e["rpm_min"] >= 0 for e in can["esc"].values())
    assert {"21", "22", "23", "24"} <= set(can["nodes"])
    assert can["rejected_transfers"] == 0
    assert run_tool("--can", tmp_path / "none.asc").returncode == 2


def test_progress_bar_only_when_asked(flight: tuple[Path, Path | None]) -> None:
    """stderr is not a terminal here: no bar unless --progress; the bar never touches stdout."""
    tlog, _ = flight
    quiet = run_tool("--json", tlog)
    assert quiet.returncode == 0 and quiet.stderr == ""
    shown = run_tool("--json", "--progress", tlog)
    assert shown.returncode == 0 and "[###" in shown.stderr and "100.0%" in shown.stderr
    assert json.loads(shown.stdout)["steps"] == json.loads(quiet.stdout)["steps"]
