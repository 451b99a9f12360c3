"""End to end with real processes: the launch script flies the default demo (lockstep, test
stand) with the simulator's motors on DroneCAN, and fails over between CAN and MAVLink.

Each run is the launcher as a user runs it (``tools/sitl_launch.py``, CAN on its default: the
hub-less UDP loopback bus ``udploop`` here, since this kernel has no SocketCAN; one run goes
through the python-can-remote hub, ``--can hub``, which stays an option). What is checked:
every step settles
(exit 0), the simulator's log shows which source flew and each switch, and the flight
controller's CAN log (.asc next to the tlog) decodes into exactly the motor commands of its
HIL_ACTUATOR_CONTROLS, one RawCommand per control step.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from protocol import canbus
from protocol import dronecan as dc
from protocol.tlog import read_tlog

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "tools" / "sitl_launch.py"
SWITCH = re.compile(r"actuators \((\w+)\): source (\w+) -> (\w+) at t=([\d.]+) s")
FC_NODE = 10


@dataclass
class Run:
    code: int
    stdout: str
    stderr: str
    tlog: Path

    @property
    def switches(self) -> list[tuple[str, str, float]]:
        return [(m[2], m[3], float(m[4])) for m in SWITCH.finditer(self.stderr)]

    def sim_summary(self) -> str:
        lines = [ln for ln in self.stderr.splitlines() if "[sitl]" in ln and "periods (" in ln]
        assert lines, self.stderr[-3000:]
        return lines[-1]


def launch(tmp_path: Path, *args: str) -> Run:
    proc = subprocess.run(
        [sys.executable, str(LAUNCH), "--log-dir", str(tmp_path), "-v", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=150,
    )
    tlogs = sorted(tmp_path.glob("*_fc.tlog"))
    assert len(tlogs) == 1, (proc.returncode, proc.stderr[-3000:])
    return Run(proc.returncode, proc.stdout, proc.stderr, tlogs[0])


def assert_can_log_matches_tlog(tlog: Path, min_steps: int = 10_000) -> int:
    """The RawCommands the FC sent (its .asc) are its HIL_ACTUATOR_CONTROLS motor values,
    scaled to 0..8191 (zero while disarmed), one per control step, in order."""
    data = read_tlog(tlog, {"HIL_ACTUATOR_CONTROLS"})
    hil = data["HIL_ACTUATOR_CONTROLS"]
    mine = hil["compid"] == 1
    t_us = hil["time_usec"][mine]
    # lockstep resends repeat the packet of a period: one command per distinct period
    _, first = np.unique(t_us, return_index=True)
    first.sort()
    controls = hil["controls"][mine][first, :4].astype(np.float64)
    armed = (hil["mode"][mine][first] & 128) != 0
    expected = [dc.RawCommand.from_unit(c if a else (0.0,) * 4) for c, a in zip(controls, armed,
                                                                                 strict=True)]
    r = dc.Reassembler()
    sent = []
    for frame in canbus.read_can_log(tlog.with_suffix(".asc")):
        if frame.is_rx:
            continue
        t = r.feed(frame.arbitration_id, frame.data, frame.timestamp)
        if t is not None and isinstance(t.message, dc.RawCommand):
            assert t.source_node_id == FC_NODE
            sent.append(t.message)
    assert r.counters.rejected_frames == 0 and r.counters.rejected_transfers == 0
    assert len(sent) == len(expected) > min_steps
    got = np.array([m.cmd for m in sent], dtype=np.int64)
    want = np.array([m.cmd for m in expected], dtype=np.int64)
    # The tlog holds float32 (the wire type) of the float64 commands the FC scaled: the two
    # round differently only where the scaled value sits on a half count.
    differ = got != want
    assert np.abs(got - want).max() <= 1
    scaled = np.where(armed[:, None], np.clip(controls, 0.0, 1.0), 0.0) * dc.RAW_COMMAND_FULL_SCALE
    assert np.all(np.abs(scaled[differ] % 1.0 - 0.5) < 1e-3)
    assert differ.mean() < 0.01
    assert any(armed)
    return len(sent)


#: the hub run flies the demo's first three steps (8 s of sim time; the relay makes it the
#: slowest run), the default bus the whole demo (23 s)
HUB_DEMO = """name = "demo, first steps"
settle_s = 2.5
thrust = 0.52
[[event]]
t = 0.2
arm = true
[[event]]
t = 0.5
euler_deg = [30, 0, 0]
[[event]]
t = 3.0
euler_deg = [0, 0, 0]
[[event]]
t = 5.5
euler_deg = [0, 0, 90]
"""


@pytest.mark.parametrize("bus", ["auto", "hub"])
def test_demo_flies_on_can_actuators(tmp_path: Path, bus: str) -> None:
    extra: list[str] = []
    if bus == "hub":
        (tmp_path / "hub_demo.toml").write_text(HUB_DEMO)
        extra = ["--scenario", str(tmp_path / "hub_demo.toml")]
    run = launch(tmp_path, "--can", bus, "--actuators", "can", *extra)
    assert run.code == 0, run.stdout + run.stderr[-3000:]
    assert "every step settled" in run.stdout
    # CAN from the start, and never lost: one switch, before the first step (t = 0.5 s; the
    # first ESC command arrives within 10 ms when quiet, later under load, most with the hub)
    assert [s[:2] for s in run.switches] == [("none", "can")] and run.switches[0][2] < 0.5
    summary = run.sim_summary()
    assert "actuators can: source can, switches 1" in summary
    assert_can_log_matches_tlog(run.tlog, 10_000 if bus == "auto" else 3_500)
    # the ESC nodes were seen by the flight controller, which reported them to the GCS
    for node in (21, 22, 23, 24):
        assert f"CAN node {node} online" in run.stderr
    assert "offline" not in run.stderr
    stats = read_tlog(run.tlog, {"HIL_ACTUATOR_CONTROLS"}).stats
    # every message decodes with pymavlink's bundled common (ESC_STATUS 291 only on --esc-status)
    assert stats.unknown_message_ids == 0, stats.unknown_ids


@pytest.mark.parametrize("bus", ["auto", "hub"])
def test_auto_fails_over_and_keeps_flying_on_can_with_mavlink_cut(tmp_path: Path,
                                                                   bus: str) -> None:
    """CAN silenced for 1 s (auto falls back to MAVLink and returns), then the MAVLink motor
    values cut for the rest of the flight from 9 s (auto stays on CAN): every step settles.
    On the default bus and through the hub."""
    run = launch(tmp_path, "--can", bus, "--actuators", "auto", "--cut-can-actuators",
                 "6.0:7.0", "--cut-mavlink-actuators-at", "9.0")
    assert run.code == 0, run.stdout + run.stderr[-3000:]
    assert "every step settled" in run.stdout
    switches = [(a, b) for a, b, _ in run.switches]
    times = [t for _, _, t in run.switches]
    assert switches[-2:] == [("can", "mavlink"), ("mavlink", "can")]
    assert switches[0][0] == "none"  # then on CAN within the first periods
    # on CAN before the first step (t = 0.5 s); how many periods the first ESC command takes
    # depends on the machine's load: < 10 ms when quiet, about 0.2 s with both cores busy (as
    # measured on the hub, a third process; the default UDP loopback bus has no relay)
    assert min(t for (_, b), t in zip(switches, times, strict=True) if b == "can") < 0.5
    assert 6.0 < times[-2] <= 6.1 + 0.005  # stale after the 100 ms ESC timeout
    # picked up again once CAN commands count again: within a few periods on a quiet machine,
    # 0.14 s of simulation time with both cores busy (measured on the hub, whose relay lags)
    assert 7.0 <= times[-1] < 7.5
    assert all(t < 9.0 for t in times)  # the MAVLink cut changed nothing: already on CAN
    summary = run.sim_summary()
    assert re.search(r"actuators auto: source can, switches \d+, MAVLink cut periods [1-9]",
                     summary), summary
    assert_can_log_matches_tlog(run.tlog)


def test_mavlink_cut_without_can_does_not_settle(tmp_path: Path) -> None:
    """The control for the test above: the same cut with the vehicle on MAVLink only stops the
    rotors, and the remaining steps do not settle (exit 1). A short scenario keeps it quick."""
    scenario = tmp_path / "short.toml"
    scenario.write_text('name = "short"\nsettle_s = 2.0\nthrust = 0.52\n'
                        '[[event]]\nt = 0.2\narm = true\n'
                        '[[event]]\nt = 0.5\neuler_deg = [30, 0, 0]\n'
                        '[[event]]\nt = 3.0\neuler_deg = [0, 0, 0]\n'
                        '[[event]]\nt = 5.5\ndisarm = true\n')
    run = launch(tmp_path, "--scenario", str(scenario), "--actuators", "mavlink",
                 "--cut-mavlink-actuators-at", "2.5")
    assert run.code == 1, run.stdout + run.stderr[-3000:]
    assert "NOT every step settled" in run.stdout
    assert ("mavlink", "none") in [(a, b) for a, b, _ in run.switches]


def _make_vcan0() -> str | None:
    """Create vcan0 if possible; None when it exists and works, else the reason it cannot."""
    if canbus.vcan0_available():
        return None
    if not canbus._af_can_available():
        return "this kernel has no SocketCAN (AF_CAN sockets cannot be created)"
    ip = shutil.which("ip")
    if ip is None:
        return "no 'ip' command to create vcan0"
    steps = [["modprobe", "vcan"], [ip, "link", "add", "dev", "vcan0", "type", "vcan"],
             [ip, "link", "set", "up", "vcan0"]]
    for cmd in steps:
        if shutil.which(cmd[0]) is None and cmd[0] == "modprobe":
            continue
        p = subprocess.run(cmd, capture_output=True, text=True)
        if p.returncode != 0 and "File exists" not in p.stderr:
            return f"cannot create vcan0 ({' '.join(cmd)}: {p.stderr.strip() or p.returncode})"
    return None if canbus.vcan0_available() else "vcan0 was created but is not usable"


def test_demo_flies_on_socketcan_vcan0(tmp_path: Path) -> None:
    reason = _make_vcan0()
    if reason is not None:
        pytest.skip(reason)
    run = launch(tmp_path, "--can", "socketcan:vcan0", "--actuators", "can")
    assert run.code == 0, run.stdout + run.stderr[-3000:]
    assert run.switches[0][:2] == ("none", "can")
    assert_can_log_matches_tlog(run.tlog)
