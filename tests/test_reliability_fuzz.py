"""Fuzz: hostile MAVLink datagrams at both processes during a lockstep flight (real processes).

The simulator (lockstep, test stand) and the flight controller fly a held 20 degree roll. While
they fly, ``N_FRAMES`` (25,000) seeded datagrams go to the FC's ground-station port and as many
to the simulator's port (tests/fuzz_frames.py: bit flips, truncation, wrong length and CRC, unknown
IDs, MAVLink 1 garbage, bytes between frames, valid frames with random payloads, valid frames
with hostile values addressed to the FC). Asserted: neither process crashes or stalls, the true
attitude (the simulator's HIL_STATE_QUATERNION) stays within 2 degrees of the target
throughout, the vehicle stays armed, lockstep neither skips nor repeats a period, every
malformed datagram is counted, and the count is visible in SYS_STATUS ``errors_comm``.

The simulator obeys a valid HIL_ACTUATOR_CONTROLS from system 1 component 1 (the FC's identity;
an unsigned link cannot tell it apart), so the frames sent to the simulator come from other
identities or are invalid.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from geometry import quaternion as qm  # noqa: E402
from protocol.tlog import read_tlog  # noqa: E402
from tests.fuzz_frames import datagrams  # noqa: E402
from tests.reliability_util import (  # noqa: E402
    Sender,
    angle_deg,
    fc_argv,
    fc_summary,
    free_ports,
    processes,
    record,
    sim_argv,
    sim_summary,
    udp_drops,
    write_scenario,
)

ROOT = Path(__file__).resolve().parent.parent
#: datagrams to each process (MAVLink) and frames onto the bus (CAN): 25,000 gives every kind of
#: tests/fuzz_frames.py and of can_frames() some thousands of times in the suite; the figures in
#: docs/RELIABILITY.md are from RELIABILITY_FUZZ_FRAMES=100000
N_FRAMES = int(os.environ.get("RELIABILITY_FUZZ_FRAMES", "25000"))
TARGET_ROLL_DEG = 20.0
UINT16_MAX = 65535  # SYS_STATUS errors_comm and errors_count1 are uint16 (MAVLink common.xml)


@pytest.mark.parametrize("count", [0, 1, UINT16_MAX - 1, UINT16_MAX, UINT16_MAX + 1, 70_000,
                                   10**9])
def test_sys_status_error_counts_saturate_instead_of_wrapping(count: int) -> None:
    """A count past 65,535 shows as 65,535 (not wrapped, not an encoding error), as a ground
    station reads it off the wire. (The suite's fuzz sends too few frames to get there; a
    100,000-datagram run does, docs/RELIABILITY.md.)"""
    from pymavlink.dialects.v20 import common as mavlink

    from fc.core import FlightCore
    from fc.link.gcs import GcsProtocol
    from fc.params.store import ParamStore

    store = ParamStore(None)
    core = FlightCore(store.attitude, store.config)
    gcs = GcsProtocol(core, store, 1, bad_packet_count=lambda: count)
    gcs.counters.refused_setpoints = count
    msg = gcs.make_message(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 0.0)
    assert msg is not None
    codec = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    back = mavlink.MAVLink(None).decode(bytearray(msg.pack(codec)))
    assert back.errors_comm == min(count, UINT16_MAX)
    assert back.errors_count1 == min(count, UINT16_MAX)


def _recv(gcs, kind: str, timeout: float, cond=None):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = gcs.recv_match(type=kind, blocking=True, timeout=0.1)
        if m is not None and (cond is None or cond(m)):
            return m
    return None


@pytest.mark.slow
def test_mavlink_fuzz_during_lockstep_flight(tmp_path: Path) -> None:
    sim_port, gcs_port, fc_local = free_ports(3)
    scen = write_scenario(tmp_path / "hold.toml",
                          ["t = 0.2\narm = true",
                           f"t = 0.5\neuler_deg = [{TARGET_ROLL_DEG}, 0, 0]"],
                          duration_s=3600.0)
    target = qm.from_euler(np.radians(TARGET_ROLL_DEG), 0.0, 0.0)
    sent = {"fc": {"malformed": 0, "valid": 0, "hostile": 0}, "sim": {"malformed": 0, "valid": 0}}
    kinds: dict[str, int] = {}
    with processes(tmp_path) as procs:
        # wall-clock stamps: the checks below find the fuzz's wall-clock window in the log
        procs.start("sim", sim_argv(sim_port, "--tlog", str(tmp_path / "sim.tlog"),
                                    "--tlog-wall-clock"))
        time.sleep(0.3)
        procs.start("fc", fc_argv(sim_port, f"{gcs_port}:{fc_local}", tmp_path,
                                  "--scenario", str(scen)))
        gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255,
                                         source_component=190, dialect="common")
        try:
            assert gcs.wait_heartbeat(timeout=10) is not None, procs.logs()
            # settled on the target before the fuzz starts (sim time 2 s)
            assert _recv(gcs, "ATTITUDE", 20.0, lambda m: m.time_boot_ms >= 2000), procs.logs()
            before = _recv(gcs, "SYS_STATUS", 3.0)
            assert before is not None and before.errors_comm == 0
            rng = np.random.default_rng(20261213)
            tx = Sender()
            t_fuzz0 = time.time()
            try:
                gen_fc = datagrams(rng, N_FRAMES, for_fc=True)
                gen_sim = datagrams(rng, N_FRAMES, for_fc=False)
                for i, (d_fc, d_sim) in enumerate(zip(gen_fc, gen_sim, strict=True)):
                    for d, port, side in ((d_fc, fc_local, "fc"), (d_sim, sim_port, "sim")):
                        while not tx.send(d.data, port):
                            time.sleep(0.0005)
                        kinds[d.kind] = kinds.get(d.kind, 0) + 1
                        s = sent[side]
                        if d.malformed:
                            s["malformed"] += 1
                        elif d.kind == "hostile_values":
                            s["hostile"] += 1
                        else:
                            s["valid"] += 1
                    if i % 64 == 63:
                        time.sleep(0.001)  # let the receivers drain (a full buffer drops)
                        gcs.recv_match(blocking=False)
            finally:
                tx.close()
            t_fuzz1 = time.time()
            drops_fc, drops_sim = udp_drops(fc_local), udp_drops(sim_port)
            # still flying and talking: a fresh SYS_STATUS shows the bad packets
            time.sleep(0.5)
            while gcs.recv_match(blocking=False) is not None:
                pass
            after = _recv(gcs, "SYS_STATUS", 5.0)
            assert after is not None, procs.logs()
            t_end_ms = _recv(gcs, "ATTITUDE", 5.0)
            assert t_end_ms is not None
        finally:
            gcs.close()
        assert procs.procs["fc"].poll() is None, "the FC died under fuzz\n" + procs.logs()
        assert procs.procs["sim"].poll() is None, "the simulator died under fuzz\n" + procs.logs()
        assert procs.stop("fc") == 0, procs.logs()
        assert procs.stop("sim") == 0, procs.logs()
        fc_log, sim_log = procs.log("fc"), procs.log("sim")
    assert "Traceback" not in fc_log and "Traceback" not in sim_log
    fcs, sims = fc_summary(fc_log), sim_summary(sim_log)
    assert fcs is not None and sims is not None, fc_log + sim_log

    # every malformed datagram that reached a process was counted as bad at least once
    assert fcs.gcs_bad >= sent["fc"]["malformed"] - drops_fc
    assert sims.bad >= sent["sim"]["malformed"] - drops_sim
    # ... and a ground station sees it (errors_comm is uint16: it saturates at 65535)
    assert after.errors_comm >= min(65535, sent["fc"]["malformed"] - drops_fc)
    # the valid foreign frames at the simulator were recognised as foreign, none obeyed
    assert sims.foreign >= sent["sim"]["valid"] - drops_sim
    # lockstep: one period per applied command, nothing skipped or repeated
    assert sims.periods == sims.applied

    # ground truth: within 2 degrees of the target from settling (sim 2 s) to the end
    truth = read_tlog(tmp_path / "sim.tlog", {"HIL_STATE_QUATERNION"})["HIL_STATE_QUATERNION"]
    t_s = truth["time_usec"] * 1e-6
    q = truth["attitude_quaternion"].astype(float)
    hold = t_s >= 2.0
    errs = np.array([angle_deg(tuple(row), target) for row in q[hold]])
    wall = truth["timestamp_us"][hold] * 1e-6
    during = (wall >= t_fuzz0) & (wall <= t_fuzz1)
    assert during.sum() > 100, "the flight did not go on while the fuzz ran (a stall)"
    assert errs.max() < 2.0, f"max error {errs.max():.3f} deg"
    # armed throughout: every actuator message after arming says so (no failsafe disarm)
    fc_t = read_tlog(tmp_path / "fc.tlog", {"HIL_ACTUATOR_CONTROLS"})["HIL_ACTUATOR_CONTROLS"]
    ours = (fc_t["sysid"] == 1) & (fc_t["compid"] == 1)  # not the fuzz's own frames
    armed = (fc_t["mode"][ours] & 128) != 0
    first = int(np.argmax(armed))
    assert armed[first:].all(), "disarmed during the fuzz"
    gaps = np.diff(wall[during]) if during.sum() > 1 else np.array([0.0])
    record("fuzz_mavlink", {
        "datagrams_to_fc": N_FRAMES, "datagrams_to_sim": N_FRAMES, "sent": sent, "kinds": kinds,
        "fuzz_wall_s": t_fuzz1 - t_fuzz0, "kernel_drops_fc": drops_fc,
        "kernel_drops_sim": drops_sim, "fc_bad_counted": fcs.gcs_bad, "fc_ok": fcs.gcs_ok,
        "sim_bad_counted": sims.bad, "sim_foreign": sims.foreign,
        "errors_comm_before": before.errors_comm, "errors_comm_after": after.errors_comm,
        "drop_rate_comm_after": after.drop_rate_comm,
        "errors_count1_after (refused)": after.errors_count1,
        "sim_time_during_fuzz_s": float(t_s[hold][during][-1] - t_s[hold][during][0]),
        "max_error_deg": float(errs.max()), "max_truth_gap_wall_s": float(gaps.max()),
        "periods": sims.periods, "applied": sims.applied,
    })


RAW_COMMAND_ID = 1030  # uavcan.equipment.esc.RawCommand: obeyed from any node (no auth on CAN)


def can_frames(rng: np.random.Generator, n: int):  # type: ignore[no-untyped-def]
    """``n`` hostile CAN frames: random 29- and 11-bit IDs and data, remote frames, broken
    multi-frame transfers (start without end, end without start, wrong toggle), spoofed ESC
    Status / NodeStatus with random payloads. A RawCommand is only sent with broken framing
    (a well-formed one from any node is a valid motor command, as on a real bus)."""
    import can

    for _ in range(n):
        kind = int(rng.integers(0, 5))
        data = rng.bytes(int(rng.integers(0, 9)))
        if kind == 0:  # random extended ID, never a well-formed RawCommand
            ident = int(rng.integers(0, 1 << 29))
            if (ident >> 8) & 0xFFFF == RAW_COMMAND_ID and not ident & 0x80:
                ident ^= 1 << 8
            yield "random_29bit", can.Message(arbitration_id=ident, data=data,
                                              is_extended_id=True)
        elif kind == 1:
            yield "random_11bit", can.Message(arbitration_id=int(rng.integers(0, 1 << 11)),
                                              data=data, is_extended_id=False)
        elif kind == 2:
            yield "remote_frame", can.Message(arbitration_id=int(rng.integers(0, 1 << 29)),
                                              is_remote_frame=True, dlc=int(rng.integers(0, 9)),
                                              is_extended_id=True)
        elif kind == 3:  # RawCommand with broken transfer framing
            node = int(rng.integers(1, 128))
            ident = (16 << 24) | (RAW_COMMAND_ID << 8) | node
            body = rng.bytes(int(rng.integers(1, 8)))
            tail = [0x80 | 0x20, 0x40, 0x00, 0x20][int(rng.integers(0, 4))]  # start / end / mid
            tail |= int(rng.integers(0, 32))
            yield "raw_command_bad_framing", can.Message(arbitration_id=ident,
                                                         data=body + bytes([tail]),
                                                         is_extended_id=True)
        else:  # spoofed ESC Status (1034) or NodeStatus (341) from the ESC nodes, random bytes
            dtid = [1034, 341][int(rng.integers(0, 2))]
            node = int(rng.integers(21, 25))
            ident = (16 << 24) | (dtid << 8) | node
            yield "spoofed_status", can.Message(arbitration_id=ident, data=data or b"\xc0",
                                                is_extended_id=True)


N_JUNK_DATAGRAMS = 20_000  # udploop only: UDP datagrams that are not frames of a bus member


@pytest.mark.slow
@pytest.mark.parametrize("bus_kind", ["udploop", "hub"])
def test_can_fuzz_during_lockstep_flight(tmp_path: Path, bus_kind: str) -> None:
    """On the default bus (udploop) and through the hub. On udploop the fuzz also sends junk
    datagrams to every port of the bus from outside it (the bus drops and counts them)."""
    from protocol.canbus import free_udploop_base, open_bus, start_hub

    sim_port, gcs_port = free_ports(2)
    scen = write_scenario(tmp_path / "hold.toml",
                          ["t = 0.2\narm = true",
                           f"t = 0.5\neuler_deg = [{TARGET_ROLL_DEG}, 0, 0]"],
                          duration_s=3600.0)
    target = qm.from_euler(np.radians(TARGET_ROLL_DEG), 0.0, 0.0)
    hub = start_hub() if bus_kind == "hub" else None
    base = 0 if hub is not None else free_udploop_base()
    spec = hub.spec if hub is not None else f"udploop:127.0.0.1:{base}"
    kinds: dict[str, int] = {}
    junk = drops = 0
    try:
        with processes(tmp_path) as procs:
            procs.start("sim", sim_argv(sim_port, "--tlog", str(tmp_path / "sim.tlog"),
                                        "--tlog-wall-clock", "--can", spec, "--actuators",
                                        "can"))
            time.sleep(0.3)
            procs.start("fc", fc_argv(sim_port, f"{gcs_port}:0", tmp_path, "--scenario",
                                      str(scen), "--can", spec))
            gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255,
                                             source_component=190, dialect="common")
            # linked, armed, settled on the target (sim time 2 s: the checks below start there)
            assert _recv(gcs, "ATTITUDE", 30.0, lambda m: m.time_boot_ms >= 2000), procs.logs()
            assert procs.procs["fc"].poll() is None, procs.logs()
            before = _recv(gcs, "SYS_STATUS", 5.0)
            assert before is not None and before.errors_comm == 0, procs.logs()
            bus = open_bus(spec)
            outside = Sender()
            rng = np.random.default_rng(9)
            t0 = time.time()
            try:
                for i, (kind, frame) in enumerate(can_frames(rng, N_FRAMES)):
                    bus.send(frame)
                    kinds[kind] = kinds.get(kind, 0) + 1
                    if hub is None and i % 5 == 4 and junk < N_JUNK_DATAGRAMS:
                        data = rng.bytes(int(rng.integers(0, 40)))
                        for slot in range(8):
                            outside.send(data, base + slot)
                        junk += 1
                    if i % 200 == 199:
                        time.sleep(0.002)
            finally:
                bus.shutdown()
                outside.close()
            t1 = time.time()
            # a ground station sees the broken framing as errors_comm (every RawCommand with
            # bad framing breaks a transport rule), not the foreign traffic (other IDs, 11-bit,
            # remote frames): at most the spoofed status frames (each one frame and perhaps one
            # abandoned transfer) come on top; on udploop also every junk datagram the FC's
            # socket received (the kernel may drop some in the flood: counted per port)
            if hub is None:  # (the fuzzer's own bus is closed: only the FC's and the sim's)
                drops = sum(udp_drops(base + slot) for slot in range(8))
            floor = min(65535, kinds["raw_command_bad_framing"] + junk - drops)
            ceiling = kinds["raw_command_bad_framing"] + 2 * kinds["spoofed_status"] + junk
            after = _recv(gcs, "SYS_STATUS", 30.0, lambda m: m.errors_comm >= floor)
            gcs.close()
            assert after is not None, f"the broken CAN input is not in errors_comm ({floor})"
            assert after.errors_comm <= ceiling, (after.errors_comm, kinds, junk)
            time.sleep(0.5)
            assert procs.procs["fc"].poll() is None, "the FC died\n" + procs.logs()
            assert procs.procs["sim"].poll() is None, "the simulator died\n" + procs.logs()
            assert procs.stop("fc") == 0, procs.logs()
            assert procs.stop("sim") == 0, procs.logs()
            fc_log, sim_log = procs.log("fc"), procs.log("sim")
    finally:
        if hub is not None:
            hub.stop()
    assert "Traceback" not in fc_log + sim_log
    sims = sim_summary(sim_log)
    assert sims is not None and sims.periods == sims.applied
    truth = read_tlog(tmp_path / "sim.tlog", {"HIL_STATE_QUATERNION"})["HIL_STATE_QUATERNION"]
    t_s = truth["time_usec"] * 1e-6
    hold = t_s >= 2.0
    errs = np.array([angle_deg(tuple(r), target)
                     for r in truth["attitude_quaternion"].astype(float)[hold]])
    wall = truth["timestamp_us"][hold] * 1e-6
    during = (wall >= t0) & (wall <= t1)
    # Every junk frame reaches both processes, so the flight slows down during the fuzz (how
    # much depends on the bus and the machine's load); it must keep going, and go on afterwards.
    assert during.sum() >= 10, f"the flight stalled during the CAN fuzz ({during.sum()} samples)"
    assert (wall > t1).sum() >= 5, "the flight did not go on after the CAN fuzz"
    assert errs.max() < 2.0, f"max error {errs.max():.3f} deg"
    record(f"fuzz_can_{bus_kind}", {
        "frames": N_FRAMES, "kinds": kinds, "junk_datagrams_per_port": junk,
        "kernel_drops_on_bus_ports": drops, "fuzz_wall_s": t1 - t0,
        "errors_comm_after": after.errors_comm, "max_error_deg": float(errs.max()),
        "sim_time_during_fuzz_s": float(np.ptp(t_s[hold][during])),
        "periods": sims.periods, "applied": sims.applied})
