"""fc/link/can_output.py over python-can's virtual bus: RawCommand frames byte-exact with the codec,
NodeStatus on simulation time, ESC health events on both clocks, ESC_STATUS packing."""

from __future__ import annotations

import math
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from fc.link.can_output import (
    ESC_OFFLINE_S,
    ESC_STATUS_RATE_HZ,
    MAV_SEVERITY_CRITICAL,
    RAW_COMMAND_PRIORITY,
    CanOutput,
    CanOutputError,
    MAVLink_esc_status_message,
    encode_raw_command_payload,
)
from protocol import canbus
from protocol import dronecan as dc
from protocol.mavlink import MavCodec
from tests.can_util import BrokenBus


def _spec() -> str:
    return f"virtual:fc-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[tuple[CanOutput, canbus.DroneCanPort]]:
    spec = _spec()
    out = CanOutput(spec, node_id=10, log_path=tmp_path / "fc.asc").open()
    esc = canbus.DroneCanPort.open(spec, node_id=21)
    try:
        yield out, esc
    finally:
        out.close()
        esc.close()


def _drain(port: canbus.DroneCanPort, n: int, timeout_s: float = 3.0) -> list[dc.ReceivedTransfer]:
    got: list[dc.ReceivedTransfer] = []
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        got += port.poll(0.05)
    return got


def test_payload_encoder_is_byte_exact_with_the_codec() -> None:
    rng = np.random.default_rng(5)
    cases: list[tuple[int, int, int, int]] = [
        (0, 2048, 4096, 8191), (0, 0, 0, 0), (8191, 8191, 8191, 8191), (1, 255, 256, 8190)]
    for _ in range(500):
        a, b, c, d = (int(v) for v in rng.integers(0, 8192, 4))
        cases.append((a, b, c, d))
    for raw in cases:
        assert encode_raw_command_payload(raw) == dc.RawCommand(raw).encode(), raw
    # the INTEROP test vector (payload without its tail byte)
    assert encode_raw_command_payload((0, 2048, 4096, 8191)).hex() == "00000080043fdf"


def test_init_does_no_io_and_bad_specs_are_value_errors() -> None:
    out = CanOutput("virtual:never-opened")
    assert out.port is None
    out.send_motors((0.5, 0.5, 0.5, 0.5), True, 0.0)  # not open: a no-op, no exception
    assert out.service(0.0, 0.0) == []
    with pytest.raises(ValueError, match="CAN spec"):
        CanOutput("vcan0").open()
    with pytest.raises(ValueError, match="none"):
        CanOutput("none").open()
    if not canbus._af_can_available():
        with pytest.raises(CanOutputError, match="no SocketCAN"):
            CanOutput("socketcan:vcan0").open()
    with pytest.raises(ValueError):
        CanOutput("virtual:x", node_id=0)


def test_send_motors_is_raw_command_scaled_and_zero_when_disarmed(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    rng = np.random.default_rng(1)
    sent = []
    for k in range(60):
        m = tuple(float(x) for x in rng.uniform(-0.1, 1.1, 4))  # out-of-range values clamp
        armed = k % 7 != 3
        out.send_motors(m, armed, 0.0005 + k * 0.002)  # type: ignore[arg-type]
        sent.append(dc.RawCommand.from_unit(m if armed else (0.0,) * 4))
    got = _drain(esc, len(sent) + 1)
    raws = [t for t in got if isinstance(t.message, dc.RawCommand)]
    assert [t.message for t in raws] == sent
    assert [t.transfer_id for t in raws] == [k % 32 for k in range(len(sent))]
    assert {(t.priority, t.source_node_id) for t in raws} == {(RAW_COMMAND_PRIORITY, 10)}
    assert out.commands_sent == len(sent) and out.command_errors == 0
    assert esc.counters.rx.rejected_frames == 0


def test_node_status_once_per_second_of_simulation_time(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    period = 0.002
    n = 1750  # 3.5 s of simulation time at 500 Hz
    for k in range(n):
        out.send_motors((0.0,) * 4, False, k * period)  # type: ignore[arg-type]
    got = _drain(esc, n + 4)
    status = [t.message for t in got if isinstance(t.message, dc.NodeStatus)]
    expected_count = math.floor((n - 1) * period) + 1  # at t = 0, 1, 2, 3
    assert len(status) == expected_count
    assert [s.uptime_sec for s in status] == list(range(expected_count))
    assert all(s.health == dc.NodeStatus.HEALTH_OK and s.mode == 0 for s in status)


def test_can_log_holds_every_frame_sent(pair: tuple[CanOutput, canbus.DroneCanPort],
                                        tmp_path: Path) -> None:
    out, _esc = pair
    cmds = [(0.1 * k, 0.2, 0.3, 0.4) for k in range(10)]
    for k, m in enumerate(cmds):
        out.send_motors(m, True, 0.002 * k)  # type: ignore[arg-type]
    out.close()
    r = dc.Reassembler()
    frames = list(canbus.read_can_log(tmp_path / "fc.asc"))
    done = [t for f in frames if (t := r.feed(f.arbitration_id, f.data, f.timestamp))]
    raw = [t.message for t in done if isinstance(t.message, dc.RawCommand)]
    assert raw == [dc.RawCommand.from_unit(m) for m in cmds]
    assert all(not f.is_rx for f in frames)


def _esc_report(esc: canbus.DroneCanPort, uptime: int, index: int, rpm: int,
                health: int = 0) -> None:
    assert esc.send(dc.NodeStatus(uptime, health))
    assert esc.send(dc.EscStatus(0, 15.2, 3.5, 308.0, rpm, 40, index))


def _service_until(out: CanOutput, t_sim: float, t_wall: float, want_escs: int = 1
                   ) -> list[tuple[int, str]]:
    events: list[tuple[int, str]] = []
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        events += out.service(t_sim, t_wall)
        if len(out.escs) >= want_escs and out.nodes:
            break
        time.sleep(0.005)
    return events


def test_esc_online_offline_and_back_on_simulation_time(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    _esc_report(esc, 0, 2, 5000)
    events = _service_until(out, 0.0, 100.0)
    assert [text for _, text in events] == ["CAN node 21 online"]
    assert out.escs[2].rpm == 5000 and out.escs[2].node_id == 21
    # the simulation runs on (the wall clock too, in step) without its NodeStatus
    assert out.service(ESC_OFFLINE_S - 0.01, 100.0 + ESC_OFFLINE_S - 0.01) == []
    events = out.service(ESC_OFFLINE_S + 0.01, 100.0 + ESC_OFFLINE_S + 0.01)
    assert len(events) == 1 and events[0][0] == MAV_SEVERITY_CRITICAL
    assert "ESC node 21 offline (ESC 2)" in events[0][1]
    assert out.online_nodes == []
    assert out.service(ESC_OFFLINE_S + 0.5, 104.0) == []  # said once
    _esc_report(esc, 4, 2, 5100)
    events = _service_until(out, 4.0, 104.1)
    assert [text for _, text in events] == ["ESC node 21 back online (ESC 2)"]
    assert out.online_nodes == [21]


def test_slow_simulation_is_not_an_offline_esc(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    """NodeStatus at 1 Hz of simulation time, the simulation at 0.25x real time: 4 s of wall
    clock between reports, never offline."""
    out, esc = pair
    events: list[tuple[int, str]] = []
    for sec in range(4):
        _esc_report(esc, sec, 0, 4000)
        for j in range(50):  # the steps between reports: sim time and wall time both advance
            t_sim = sec + j * 0.02
            events += out.service(t_sim, 10.0 + 4.0 * t_sim)
            time.sleep(0.0005)
    assert [text for _, text in events] == ["CAN node 21 online"]


def test_frozen_simulation_makes_escs_offline_on_the_wall_clock(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    _esc_report(esc, 7, 1, 4000)
    _service_until(out, 7.0, 50.0)
    assert out.service(7.0, 50.0 + ESC_OFFLINE_S - 0.1) == []  # sim time stopped, < 3 s wall
    events = out.service(7.0, 50.0 + ESC_OFFLINE_S + 0.1)
    assert [sev for sev, _ in events] == [MAV_SEVERITY_CRITICAL]
    assert "offline" in events[0][1]


def test_non_ok_health_is_reported(pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    _esc_report(esc, 0, 0, 1000)
    _service_until(out, 0.0, 1.0)
    _esc_report(esc, 1, 0, 1000, health=dc.NodeStatus.HEALTH_ERROR)
    events: list[tuple[int, str]] = []
    deadline = time.monotonic() + 3.0
    while not events and time.monotonic() < deadline:
        events = out.service(1.0, 2.0)
    assert events == [(MAV_SEVERITY_CRITICAL, "CAN node 21 health ERROR")]


def test_esc_status_message_rate_and_content(
        pair: tuple[CanOutput, canbus.DroneCanPort]) -> None:
    out, esc = pair
    assert out.esc_status_message(0.0) is None  # nothing heard yet
    _esc_report(esc, 0, 1, 6543)
    _service_until(out, 0.0, 0.0)
    msgs = [m for k in range(1000) if (m := out.esc_status_message(k * 0.002)) is not None]
    assert len(msgs) == pytest.approx(2.0 * ESC_STATUS_RATE_HZ, abs=1)  # 2 s of sim time
    m = msgs[0]
    assert m.index == 0 and m.rpm == [0, 6543, 0, 0]
    assert m.voltage[1] == pytest.approx(15.2, rel=1e-3) and m.current[1] == pytest.approx(3.5)
    assert [x.time_usec for x in msgs] == sorted(x.time_usec for x in msgs)


def test_esc_status_packs_as_common_291(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The CRC extra is what pymavlink's generator computes from the common.xml definition, and
    a parser that knows the message decodes our packet field by field."""
    from pymavlink.generator import mavparse

    xml = tmp_path / "esc.xml"
    xml.write_text("""<?xml version="1.0"?><mavlink><version>3</version><messages>
      <message id="291" name="ESC_STATUS"><description>x</description>
        <field type="uint8_t" name="index">i</field>
        <field type="uint64_t" name="time_usec" units="us">t</field>
        <field type="int32_t[4]" name="rpm" units="rpm">r</field>
        <field type="float[4]" name="voltage" units="V">v</field>
        <field type="float[4]" name="current" units="A">c</field>
      </message></messages></mavlink>""")
    spec = mavparse.MAVXML(str(xml), "2.0").message[0]
    assert spec.crc_extra == MAVLink_esc_status_message.crc_extra
    assert [f.name for f in spec.ordered_fields] == MAVLink_esc_status_message.ordered_fieldnames
    msg = MAVLink_esc_status_message(0, 123_456_789, [1, -2, 3, 40000], [15.0, 15.1, 15.2, 15.3],
                                     [1.0, 2.0, 3.0, 4.5])
    buf = MavCodec(1, 1).encode(msg)
    monkeypatch.setitem(mavlink.mavlink_map, 291, MAVLink_esc_status_message)
    parser = mavlink.MAVLink(None)
    (got,) = parser.parse_buffer(buf)
    assert got.get_type() == "ESC_STATUS"
    assert (got.index, got.time_usec, list(got.rpm)) == (0, 123_456_789, [1, -2, 3, 40000])
    assert list(got.voltage) == pytest.approx(msg.voltage)
    assert list(got.current) == pytest.approx(msg.current)


def test_send_motors_survives_a_broken_bus() -> None:
    import can

    out = CanOutput("virtual:unused")
    out.port = canbus.DroneCanPort(BrokenBus(), node_id=10)
    out._bus_send = out.port.bus.send
    out._message_cls = can.Message
    for k in range(5):
        out.send_motors((0.5,) * 4, True, k * 0.002)  # type: ignore[arg-type]
    assert out.command_errors == 5 and out.commands_sent == 0
    assert out.service(0.01, 0.0) == []
