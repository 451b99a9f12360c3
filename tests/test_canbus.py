"""CAN bus layer: specs, opening buses, the loopback hub, log files, and one send/receive
contract run over every backend we use (python-can virtual, the hub, the UDP loopback bus
``udploop`` (more in tests/test_canloop.py), socketcan where vcan0 is)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from protocol import canbus
from protocol import dronecan as dc
from tests.can_util import BrokenBus, recv_all

HAVE_VCAN0 = canbus.vcan0_available()
NO_VCAN0 = "vcan0 is not available here (no SocketCAN / AF_CAN in this kernel, or no vcan0 link)"


@pytest.fixture(scope="module")
def hub() -> Iterator[canbus.CanHub]:
    with canbus.start_hub() as h:
        yield h


def _ext(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True)


# ---------------------------------------------------------------------------------------------
# Specs


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("socketcan:vcan0", ("socketcan", "vcan0")),
        ("remote:ws://127.0.0.1:54701/", ("remote", "ws://127.0.0.1:54701/")),
        ("virtual:foo", ("virtual", "foo")),
        ("udploop:127.0.0.1:47000", ("udploop", "127.0.0.1:47000")),
        ("  Virtual:foo ", ("virtual", "foo")),
        ("none", None),
        ("NONE", None),
    ],
)
def test_parse_can_spec(spec: str, expected: tuple[str, str] | None) -> None:
    assert canbus.parse_can_spec(spec) == expected


@pytest.mark.parametrize("spec", ["", "vcan0", "socketcan:", ":vcan0", "nosuchiface:x",
                                  "sock can:vcan0"])
def test_parse_can_spec_rejects_bad_specs(spec: str) -> None:
    with pytest.raises(ValueError, match="CAN spec"):
        canbus.parse_can_spec(spec)


def test_udp_multicast_needs_the_allow_flag() -> None:
    with pytest.raises(ValueError, match="leaves this machine"):
        canbus.parse_can_spec("udp_multicast:239.74.163.2")
    with pytest.raises(ValueError):
        canbus.open_bus("udp_multicast:239.74.163.2")
    assert canbus.parse_can_spec("udp_multicast:239.74.163.2", allow_multicast=True) == (
        "udp_multicast", "239.74.163.2")


def test_open_bus_none_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="none"):
        canbus.open_bus("none")


# ---------------------------------------------------------------------------------------------
# SocketCAN


def test_vcan0_detection_matches_the_system() -> None:
    has_link = os.path.exists("/sys/class/net/vcan0")
    assert canbus.vcan0_available() == (has_link and canbus._af_can_available())
    spec = canbus.default_can_spec()
    if HAVE_VCAN0:
        assert spec == "socketcan:vcan0"
    else:  # the hub-less UDP loopback bus on a base that is free now
        assert spec.startswith("udploop:127.0.0.1:")
        base = int(spec.rsplit(":", 1)[1])
        assert canbus._udp_ports_free("127.0.0.1", range(base, base + canbus.UDPLOOP_SLOTS))


@pytest.mark.skipif(canbus._af_can_available(), reason="this kernel has AF_CAN")
def test_socketcan_without_af_can_is_a_clear_error() -> None:
    with pytest.raises(canbus.CanBusError, match="no SocketCAN"):
        canbus.open_bus("socketcan:vcan0")


def test_unreachable_hub_is_a_clear_error() -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(canbus.CanBusError, match="cannot open CAN bus remote:"):
        canbus.open_bus(f"remote:ws://127.0.0.1:{port}/")


# ---------------------------------------------------------------------------------------------
# The hub


def test_hub_spec_and_refusals(hub: canbus.CanHub) -> None:
    assert hub.running()
    assert hub.spec == f"remote:ws://127.0.0.1:{hub.port}/"
    assert canbus.parse_can_spec(hub.spec) == ("remote", f"ws://127.0.0.1:{hub.port}/")
    with pytest.raises(ValueError, match="loopback"):
        canbus.start_hub(host="0.0.0.0")
    with pytest.raises(canbus.CanBusError, match="cannot start the CAN hub"):
        canbus.start_hub(port=hub.port, timeout_s=3.0)  # port in use
    assert hub.running()


def test_hub_clients_see_each_others_frames_but_not_their_own(hub: canbus.CanHub) -> None:
    a = canbus.open_bus(hub.spec)
    b = canbus.open_bus(hub.spec)
    echo = canbus.open_bus(hub.spec, receive_own_messages=True)
    try:
        a.send(_ext(0x1004060A, b"\x01\x02\xc0"))
        got_b = recv_all(b, 1)
        got_echo = recv_all(echo, 1)
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got_b + got_echo] \
            == [(0x1004060A, b"\x01\x02\xc0", True)] * 2
        assert a.recv(0.3) is None  # the hub does not echo a sender's frames by default
        echo.send(_ext(0x123, b"\x09"))
        assert [bytes(m.data) for m in recv_all(echo, 1)] == [b"\x09"]  # asked for: echoed
        assert [bytes(m.data) for m in recv_all(a, 1)] == [b"\x09"]
    finally:
        for bus in (a, b, echo):
            bus.shutdown()


def test_hub_joins_separate_processes(hub: canbus.CanHub) -> None:
    """A child process receives a frame from us and answers with its own."""
    child = textwrap.dedent(f"""
        import can
        from protocol import canbus
        bus = canbus.open_bus({hub.spec!r})
        print("ready", flush=True)
        msg = bus.recv(10.0)
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=bytes(msg.data)[::-1],
                             is_extended_id=True))
        bus.shutdown()
    """)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", child], cwd=root, stdout=subprocess.PIPE,
                            text=True)
    bus = canbus.open_bus(hub.spec)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        bus.send(_ext(0x1000, b"\x01\x02\x03"))
        got = recv_all(bus, 1, timeout_s=10.0)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x1001, b"\x03\x02\x01")]
        assert proc.wait(10.0) == 0
    finally:
        bus.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_hub_stop_is_idempotent() -> None:
    h = canbus.start_hub()
    h.stop()
    h.stop()
    assert not h.running()
    with pytest.raises(canbus.CanBusError):
        canbus.open_bus(h.spec)


# ---------------------------------------------------------------------------------------------
# One contract, every backend


BACKENDS = ["virtual", "hub", "udploop", pytest.param("socketcan", marks=pytest.mark.skipif(
    not HAVE_VCAN0, reason=NO_VCAN0))]


def _spec(backend: str, hub_spec: str) -> str:
    if backend == "virtual":
        return f"virtual:contract-{uuid.uuid4().hex[:8]}"
    if backend == "hub":
        return hub_spec
    if backend == "udploop":
        return f"udploop:127.0.0.1:{canbus.free_udploop_base()}"
    return "socketcan:vcan0"


@pytest.mark.parametrize("backend", BACKENDS)
def test_dronecan_round_trip_contract(backend: str, hub: canbus.CanHub, tmp_path: Path) -> None:
    spec = _spec(backend, hub.spec)
    fc = canbus.DroneCanPort.open(spec, node_id=10, log_path=tmp_path / "fc.asc")
    esc = canbus.DroneCanPort.open(spec, node_id=21)
    try:
        commands = [dc.RawCommand.from_unit([0.1 * k, 0.2, 0.3, 1.0]) for k in range(5)]
        status = dc.EscStatus(0, 15.8, 2.5, 301.0, 8200, 45, 1)
        for cmd in commands:
            assert fc.send(cmd, priority=7)
        assert esc.send(status)
        assert esc.send(dc.NodeStatus(3))
        got_esc: list[dc.ReceivedTransfer] = []
        got_fc: list[dc.ReceivedTransfer] = []
        deadline = time.monotonic() + 5.0
        while (len(got_esc) < len(commands) or len(got_fc) < 2) and time.monotonic() < deadline:
            got_esc += esc.poll(0.05)
            got_fc += fc.poll(0.05)
        assert [t.message for t in got_esc] == commands
        assert [t.transfer_id for t in got_esc] == list(range(len(commands)))
        assert {(t.priority, t.source_node_id) for t in got_esc} == {(7, 10)}
        assert [t.message for t in got_fc] == [dc.EscStatus.decode(status.encode()),  # float16
                                               dc.NodeStatus(3)]
        assert fc.counters.tx_frames == len(commands) and fc.counters.tx_errors == 0
        assert esc.counters.tx_frames == 3 + 1  # esc.Status is three frames
        assert fc.counters.rx.rejected_frames == 0 and esc.counters.rx.rejected_frames == 0
    finally:
        fc.close()
        esc.close()
    logged = list(canbus.read_can_log(tmp_path / "fc.asc"))
    assert len(logged) == len(commands) + 4  # every frame sent and received
    assert sum(not m.is_rx for m in logged) == len(commands)


def test_port_drops_its_own_echo(tmp_path: Path) -> None:
    channel = f"echo-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(channel, interface="virtual", receive_own_messages=True)
    port = canbus.DroneCanPort(bus, node_id=10)
    try:
        assert port.send(dc.NodeStatus(1))
        assert port.poll(0.5) == []
        assert port.counters.rx.own == 1
    finally:
        bus.shutdown()


def test_port_counts_send_failures() -> None:
    port = canbus.DroneCanPort(BrokenBus(), node_id=5)
    assert port.send(dc.EscStatus(0, 0.0, 0.0, 0.0, 0, 0, 0)) is False
    assert port.poll(0.0) == []
    assert port.counters.tx_errors == 1 and port.counters.tx_frames == 0
    assert port.counters.rx_errors == 1
    with pytest.raises(ValueError):
        canbus.DroneCanPort(BrokenBus(), node_id=0)


def test_port_survives_the_hub_going_away() -> None:
    h = canbus.start_hub()
    port = canbus.DroneCanPort.open(h.spec, node_id=10)
    try:
        assert port.send(dc.NodeStatus(1))
        h.stop()
        results = []
        for _ in range(3):  # the first send after the loss may still be buffered by the kernel
            results.append(port.send(dc.NodeStatus(2)))
            assert port.poll(0.05) == []
        assert results[-1] is False
        assert port.counters.tx_errors >= 1 and port.counters.rx_errors >= 1
    finally:
        port.close()  # does not raise either
        h.stop()


# ---------------------------------------------------------------------------------------------
# Log files


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_log_round_trip(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"can{suffix}"
    t0 = 1_700_000_000.0
    frames = dc.encode_transfer(dc.EscStatus(1, 15.0, 3.0, 300.0, 9000, 40, 2), 16, 21, 4)
    frames += dc.encode_transfer(dc.RawCommand((0, 2048, 4096, 8191)), 16, 10, 7)
    with canbus.CanLogWriter(path) as writer:
        for i, (cid, data) in enumerate(frames):
            writer.write_frame(cid, data, t0 + 0.001 * i, tx=i % 2 == 0, channel=0)
    read = list(canbus.read_can_log(path))
    assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in read] == [
        (cid, data, True) for cid, data in frames]
    assert [m.is_rx for m in read] == [i % 2 == 1 for i in range(len(frames))]
    # .asc stores times relative to its header, rounded to microseconds
    times = [m.timestamp - read[0].timestamp for m in read]
    assert times == pytest.approx([0.001 * i for i in range(len(frames))], abs=2e-6)
    # and the frames still decode as the transfers they were
    r = dc.Reassembler()
    done = [t for m in read if (t := r.feed(m.arbitration_id, m.data, m.timestamp)) is not None]
    assert [type(t.message) for t in done] == [dc.EscStatus, dc.RawCommand]


def test_log_suffix_is_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="suffix"):
        canbus.CanLogWriter(tmp_path / "can.txt")


@pytest.mark.parametrize(("spec", "relayed"), [
    ("remote:ws://127.0.0.1:54701/", True), (" Remote:ws://x/", True), ("socketcand:x", True),
    ("udploop:127.0.0.1:47000", False), ("socketcan:vcan0", False), ("virtual:x", False),
    ("none", False), ("", False)])
def test_bus_has_relay_process(spec: str, relayed: bool) -> None:
    """Decides whether the lockstep processes may spin-wait (not when a hub needs the CPU)."""
    assert canbus.bus_has_relay_process(spec) is relayed
