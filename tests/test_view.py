"""The view's telemetry model, the console progress, the reports and the export, on real
packets (pymavlink's codec) and on one short real lockstep flight.

The flight (the launcher: simulator and flight controller as real processes, lockstep, a
three-step scenario) also checks what standard tools read in its tlog: the stamps carry the
simulated time (mavsummarize shows the flight's own duration) and every record decodes with
pymavlink's bundled dialect (no UNKNOWN_ messages).
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from geometry import quaternion as qm
from view.telemetry import COLUMNS, RecordSplitter, TelemetryModel, mode_name

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"
IX = {c: i for i, c in enumerate(COLUMNS)}


def _packet(msg: Any, sysid: int = 1, compid: int = 1) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return bytes(msg.pack(mav))


# -- the record splitter ---------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=30_000), max_size=25),
       junk=st.binary(max_size=40))
def test_splitter_gives_the_same_records_however_the_bytes_arrive(
    cuts: list[int], junk: bytes
) -> None:
    from tools.make_test_tlog import generate_records

    records = list(generate_records(300, seed=3))
    blob = b"".join(ts.to_bytes(8, "big") + pkt for ts, pkt in records)
    # junk before the log: skipped, nothing after it lost
    data = (junk.replace(b"\xfd", b"").replace(b"\xfe", b"")) + blob
    bounds = sorted({0, len(data), *[c % (len(data) + 1) for c in cuts]})
    sp = RecordSplitter()
    got = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        got += sp.feed(data[a:b])
    assert got[-len(records):] == records
    assert len(got) == len(records)


# -- the model ----------------------------------------------------------------------------------


def test_model_samples_attitude_target_rates_and_error() -> None:
    model = TelemetryModel()
    q_t = qm.from_euler(math.radians(30), 0.0, 0.0)
    w_sp = (1.5, -0.25, 0.5)
    hb = mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, 0, mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 7 << 16, 4, 3)
    model.feed(0, _packet(hb))
    tgt = mavlink.MAVLink_attitude_target_message(0, 0, list(q_t), *w_sp, 0.52)
    model.feed(1, _packet(tgt))
    for k in range(100):  # 1 s at 500 Hz from the simulator: 50 samples
        t_ms = 2 * k
        ang = math.radians(30) * k / 100
        q = qm.from_euler(ang, 0.0, 0.0)
        aq = mavlink.MAVLink_attitude_quaternion_message(t_ms, *q, 0.1, 0.2, 0.3, [0.0] * 4)
        model.feed(t_ms * 1000, _packet(aq, compid=51))
    rows = np.array(model.samples)
    assert len(rows) == pytest.approx(10, abs=1)  # 0.2 s of attitude at 50 samples per second
    assert model.frame.mode == "STABILIZED" and model.frame.armed
    for row in rows:
        k = round(row[IX["t"]] * 1000) // 2  # the attitude fed at that time: 30 deg * k / 100
        q_fed = qm.from_euler(math.radians(30) * k / 100, 0.0, 0.0)
        expect = math.degrees(qm.angle_between(q_fed, q_t))
        assert row[IX["err_deg"]] == pytest.approx(expect, abs=1e-3)
        assert tuple(row[IX["sp_p"]: IX["sp_r"] + 1]) == pytest.approx(w_sp, abs=1e-5)
    assert model.link_health() == "ok"


def test_model_names_ground_stations_and_px4_modes() -> None:
    model = TelemetryModel()
    gcs = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
    model.feed(0, _packet(gcs, sysid=255, compid=190), t_wall=100.0)
    assert model.ground_stations(101.0) == ["255/190 (GCS)"]
    assert model.ground_stations(110.0) == []  # not heard for longer than the timeout
    assert mode_name(6 << 16) == "OFFBOARD"
    assert mode_name((3 << 24) | (4 << 16)) == "AUTO.HOLD"


# -- one short real flight ------------------------------------------------------------------------

STEPS = [(25.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, -30.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 60.0)]
NAMES = ["roll+", "roll-", "pitch-", "pitch+", "yaw+"]  # each about one body axis


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("viewflight")
    lines = ['name = "five steps"', "settle_s = 1.0", "thrust = 0.52", "",
             "[[event]]", "t = 0.2", "arm = true"]
    for k, (r, p, y) in enumerate(STEPS):
        lines += ["", "[[event]]", f"t = {0.5 + 1.2 * k:.1f}", f"euler_deg = [{r}, {p}, {y}]"]
    lines += ["", "[[event]]", f"t = {0.5 + 1.2 * len(STEPS):.1f}", "disarm = true"]
    scen = tmp / "three.toml"
    scen.write_text("\n".join(lines) + "\n")
    run = subprocess.run(
        [sys.executable, str(LAUNCH), "--scenario", str(scen), "--can", "none", "--log-dir",
         str(tmp / "logs"), "--param", "ATT_RATE_MAX=200"],
        capture_output=True, text=True, timeout=180, cwd=str(ROOT),
    )
    assert run.returncode == 0, run.stdout + run.stderr
    tlog = sorted((tmp / "logs").glob("*.tlog"))[-1]
    return {"run": run, "tlog": tlog, "tmp": tmp}


def test_console_prints_one_line_per_step_with_its_target(flight: dict[str, Any]) -> None:
    lines = [x for x in flight["run"].stderr.splitlines() if x.startswith("step ")]
    assert len(lines) == len(STEPS), flight["run"].stderr
    for line, (r, p, y), name in zip(lines, STEPS, NAMES, strict=True):
        assert f" {name} " in line and f"to r {r:.0f} p {p:.0f} y {y:.0f};" in line, line
        assert "within 2 deg after" in line


def _follow(data: bytes, cuts: list[int], fast: bool, console: bool = False
            ) -> tuple[TelemetryModel, list[str], int]:
    """Feed ``data`` in the pieces ``cuts`` gives, as the follower reads a growing tlog, with
    the console's step lines and ``--gcs`` status line read after each piece: ``fast``
    through ``RecordSplitter.feed_model`` (the follower's path), else the reference (every
    record of a wanted id split out and given to ``TelemetryModel.feed``); ``console``: the
    console's own model (``TelemetryModel(console=True)``, what the launcher follows with
    when no page is open)."""
    from view.console import StatusLine, StepAnnouncer

    model = TelemetryModel(console=console)
    steps = StepAnnouncer(model)
    status = StatusLine(model, tty=True)
    sp = RecordSplitter()
    bounds = sorted({0, len(data), *[c % (len(data) + 1) for c in cuts]})
    lines: list[str] = []
    fed = 0
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        t_wall = 100.0 + k  # when the piece was read (the ground stations' ages)
        if fast:
            fed += sp.feed_model(data[a:b], model, t_wall)
        else:
            records = sp.feed(data[a:b], model.wanted)
            fed += len(records)
            for stamp, pkt in records:
                model.feed(stamp, pkt, t_wall)
        lines += steps.poll()
        lines.append(status.text(t_wall))
    lines += steps.finish()
    return model, lines, fed


def _page_data(model: TelemetryModel) -> dict[str, Any]:
    """What the page gets from ``/data?since=0`` with ``model`` behind it (bar the two
    wall-clock fields)."""
    from view.server import ViewServer

    server = ViewServer("unused.tlog")
    server.model = model
    snap = server.snapshot(0)
    snap.pop("speed")
    return {**snap, "gcs_seen": model.gcs_seen, "skipped_undecodable": model.undecodable}


@settings(max_examples=8, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=2_000_000), max_size=12),
       damage=st.lists(st.tuples(st.integers(min_value=0, max_value=2_000_000),
                                 st.integers(min_value=0, max_value=255)), max_size=4))
def test_follower_skips_records_in_place_and_shows_the_same_flight(
    flight: dict[str, Any], cuts: list[int], damage: list[tuple[int, int]]
) -> None:
    """The follower's fast path (500 Hz records judged in the buffer, neither copied nor
    decoded when the model would drop them) gives the same samples, state, counters, console
    lines and page data as feeding every record, however the real flight's tlog arrives and
    with bytes of it damaged (CRC failures, a lost record boundary)."""
    data = bytearray(flight["tlog"].read_bytes())
    for pos, value in damage:
        data[pos % len(data)] = value
    ref, ref_lines, ref_fed = _follow(bytes(data), cuts, fast=False)
    got, got_lines, got_fed = _follow(bytes(data), cuts, fast=True)
    assert got_lines == ref_lines
    assert got_fed == ref_fed == ref.records
    assert _page_data(got) == _page_data(ref)
    assert ref.seq > 100 and len(ref_lines) >= len(STEPS) - len(damage)  # a real flight
    # the console's own model (no page open) reads less and shows the same
    lean, lean_lines, _ = _follow(bytes(data), cuts, fast=True, console=True)
    lean_ref, _, _ = _follow(bytes(data), cuts, fast=False, console=True)
    assert _page_data(lean) == _page_data(lean_ref)  # its fast path is its feed, too
    assert lean_lines == ref_lines
    assert lean.decoded < ref.decoded / 1.5
    shown = ("t", "qw", "qx", "qy", "qz", "tw", "tx", "ty", "tz", "err_deg", "armed")
    assert [[r[IX[c]] for c in shown] for r in lean.samples] == [
        [r[IX[c]] for c in shown] for r in ref.samples]


@settings(max_examples=20, deadline=None)
@given(bad=st.lists(st.tuples(st.integers(min_value=0, max_value=10_000),
                              st.sampled_from([math.nan, math.inf, -math.inf])), max_size=3))
def test_page_answer_is_the_finite_json_with_or_without_non_finite_values(
    flight: dict[str, Any], bad: list[tuple[int, float]]
) -> None:
    """``/data``'s text (``answer_json``) is what ``_finite`` then ``json.dumps`` give: the
    same text when every value is finite, null for a NaN or an infinity."""
    from view.server import _finite, answer_json

    model, _, _ = _follow(flight["tlog"].read_bytes(), [], fast=True)
    snap = _page_data(model)
    snap.pop("gcs_seen")  # tuple keys: not part of the answer
    rows = snap["samples"]
    for pos, value in bad:
        rows[pos % len(rows)][pos % len(COLUMNS)] = value
    text = answer_json(snap)
    assert text == json.dumps(_finite(snap), allow_nan=False)
    back = json.loads(text)
    assert sum(v is None for row in back["samples"] for v in row) == len(
        {(p % len(rows), p % len(COLUMNS)) for p, _ in bad})


def test_console_lines_of_the_flight_are_the_reference_followers(flight: dict[str, Any]) -> None:
    """The step lines the launcher printed live (its follower reading the growing tlog) are
    what feeding every record of the finished tlog gives."""
    printed = [x for x in flight["run"].stderr.splitlines() if x.startswith("step ")]
    _, ref_lines, _ = _follow(flight["tlog"].read_bytes(), [], fast=False)
    assert printed == [x for x in ref_lines if x.startswith("step ")]


def test_tlog_stamps_carry_the_simulated_time(flight: dict[str, Any]) -> None:
    from analysis.flightlog import load_flight
    from protocol.tlog import read_tlog

    f = load_flight(flight["tlog"])
    data = read_tlog(flight["tlog"], ["ATTITUDE_QUATERNION"])
    aq = data.get("ATTITUDE_QUATERNION")
    assert aq is not None
    stamps = aq.timestamp_us.astype(float) * 1e-6
    own = aq["time_boot_ms"].astype(float) * 1e-3
    # every record's stamp is the run's start plus its message's own (simulated) time
    offset = stamps - own
    assert offset.max() - offset.min() < 0.01
    assert stamps.max() - stamps.min() == pytest.approx(f.duration_s, abs=0.01)
    tool = shutil.which("mavsummarize.py", path=str(Path(sys.executable).parent))
    if tool is None:
        pytest.skip("pymavlink's mavsummarize.py is not installed beside this Python")
    out = subprocess.run([sys.executable, tool, str(flight["tlog"])], capture_output=True,
                         text=True, timeout=60).stdout
    m = re.search(r"Total time \(mm:ss\):\s+(\d+):(\d+)", out)
    assert m, out
    total = int(m.group(1)) * 60 + int(m.group(2))
    # mavsummarize spans the first to the last HEARTBEAT (1 Hz of wall time, and one at the
    # disarm): on the simulated axis that is the flight up to its disarm, not the few wall
    # seconds a lockstep run takes
    assert f.t_disarm is not None and len(f.t_disarm) == 1
    assert f.t_disarm[0] - 1.0 <= total <= f.duration_s + 1.0, (total, f.t_disarm, out)


def test_every_record_decodes_with_pymavlinks_dialect(flight: dict[str, Any]) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(flight["tlog"]), dialect="common")
    types: dict[str, int] = {}
    while (m := conn.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    conn.close()
    assert not [t for t in types if t.startswith("UNKNOWN") or t == "BAD_DATA"], types
    assert types.get("ATTITUDE_TARGET", 0) > 100 and types.get("HIL_ACTUATOR_CONTROLS", 0) > 1000


def test_report_names_axes_targets_params_and_verdict(flight: dict[str, Any]) -> None:
    from analysis.flightlog import load_flight
    from analysis.report import _COLUMNS, COLUMN_LEGEND, analyze, format_report, step_rows
    from fc.params.store import ParamStore
    from sitl.vehicle import default_vehicle

    f = load_flight(flight["tlog"])
    # the flight record at the head of the tlog (analysis/flight_record.py) holds every
    # parameter the flight controller flew with, so the log alone names the one changed
    assert f.params is not None and f.params["ATT_RATE_MAX"] == 200.0
    assert "ATT_RATE_MAX 200 (default" in format_report([analyze(f, "x")])
    # the launcher knows them: its report names the one it changed
    assert "parameters: ATT_RATE_MAX 200 (default 220)" in flight["run"].stdout
    flown = ParamStore(None).values() | {"ATT_RATE_MAX": 200.0}
    a = analyze(f, "five", vehicle=default_vehicle(), rate_max_rad_s=math.radians(200),
                params=flown)
    assert a.params_changed is not None and set(a.params_changed) == {"ATT_RATE_MAX"}
    rows = step_rows(a)
    assert [r["axis"] for r in rows] == NAMES
    assert all(r["pass"] for r in rows) and a.passed
    text = format_report([a])
    assert "ATT_RATE_MAX 200 (default" in text and f"PASS: {len(STEPS)} of {len(STEPS)}" in text
    # every column of the table is explained in the footnote
    headers = {h for _, h, _, _ in _COLUMNS} | {"#"}
    assert headers == {h for h, _ in COLUMN_LEGEND}
    for h, _ in COLUMN_LEGEND:
        assert re.search(rf"^  {re.escape(h)}\s", text, re.M), h


def test_analyze_log_writes_and_lists_plots_html_and_export(flight: dict[str, Any]) -> None:
    tmp = flight["tmp"]
    out = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "analyze_log.py"), str(flight["tlog"]), "-q",
         "--plots", str(tmp / "plots"), "--html", str(tmp / "r.html"), "--export",
         str(tmp / "t.csv")],
        capture_output=True, text=True, timeout=180, cwd=str(ROOT),
    )
    assert out.returncode == 0, out.stderr
    listed = [Path(x.strip()) for x in out.stdout.split("wrote:")[1].splitlines() if x.strip()]
    assert {p.name for p in listed} == {"attitude.png", "steps.png", "rates.png", "torque.png",
                                        "motors.png", "error.png", "r.html", "t.csv",
                                        "t.params.csv"}  # the flight record's parameters
    assert all(p.is_file() and p.stat().st_size > 0 for p in listed)
    html = (tmp / "r.html").read_text()
    assert "<dl class='legend'>" in html and "PASS" in html and "Vehicle: iris" in html


def test_export_csv_and_parquet_hold_the_same_aligned_table(flight: dict[str, Any]) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    from analysis.export import aligned_table, write_table
    from analysis.flightlog import load_flight

    f = load_flight(flight["tlog"])
    tmp = flight["tmp"]
    write_table(f, tmp / "x.csv")
    write_table(f, tmp / "x.parquet")
    cols = aligned_table(f)
    t = pq.read_table(tmp / "x.parquet")
    assert t.column_names == list(cols)
    assert json.loads(t.schema.metadata[b"slerp_sitl.params"]) == (f.params or {})
    with open(tmp / "x.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(cols) and len(rows) - 1 == len(f.t)
    for name in ("error_deg", "rate_sp_p_rad_s", "motor_1", "torque_x"):
        pqv = np.array(t.column(name).to_pylist(), dtype=float)
        csvv = np.array([float(r[rows[0].index(name)] or "nan") for r in rows[1:]])
        np.testing.assert_array_equal(np.isnan(pqv), np.isnan(csvv))
        np.testing.assert_allclose(pqv[~np.isnan(pqv)], csvv[~np.isnan(csvv)])
    # aligned: the error column is the angle between the attitude and the held target
    i = len(f.t) // 2
    q = f.q[i]
    k = np.searchsorted(f.t_target, f.t[i], side="right") - 1
    expect = math.degrees(qm.angle_between(tuple(q), tuple(f.q_target[k])))
    assert cols["error_deg"][i] == pytest.approx(expect, abs=1e-6)
    # parameters a ground station fetched are kept beside the table
    from dataclasses import replace

    fetched = {"ATT_RATE_MAX": 200.0, "MC_ROLL_P": 6.5}
    write_table(replace(f, params=fetched), tmp / "y.csv")
    with open(tmp / "y.params.csv") as fh:
        params = {r["name"]: float(r["value"]) for r in csv.DictReader(fh)}
    assert params == fetched


def test_gcs_mode_shows_a_status_line_with_the_ground_station_and_stops_on_ctrl_c(
    tmp_path: Path,
) -> None:
    """--gcs: the status line names the ground station that talks to the flight controller;
    Ctrl-C (SIGINT) gets a word and exit code 0 (the way --gcs is meant to end)."""
    import signal
    import socket
    import threading
    import time

    from tools.procs import free_udp_port

    gcs_rx, fc_rx, sim = free_udp_port(), free_udp_port(), free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, str(LAUNCH), "--gcs", "--can", "none", "--sim-port", str(sim),
         "--gcs-port", f"{gcs_rx}:{fc_rx}", "--log-dir", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
    )
    err: list[str] = []
    seen = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            err.append(line)
            # the flight controller's first SYS_STATUS (1 Hz) can predate its first
            # telemetry, so "sensors unhealthy" may show for up to a second at start
            if "ground stations: 255/190 (GCS)" in line and "link ok" in line:
                seen.set()

    threading.Thread(target=read, daemon=True).start()
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    hb = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, 8, 0, 0, 0, 3)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", gcs_rx))
            deadline = time.monotonic() + 40
            while not seen.is_set() and time.monotonic() < deadline:
                s.sendto(hb.pack(mav), ("127.0.0.1", fc_rx))
                time.sleep(0.5)
        assert seen.is_set(), "".join(err)
        status = next(x for x in err if "ground stations: 255/190" in x and "link ok" in x)
        assert "STABILIZED disarmed" in status, status
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    time.sleep(0.2)
    text = "".join(err)
    assert proc.returncode == 0, text
    assert "interrupted (Ctrl-C)" in text and "sitl_launch: stopped" in text
