"""The hub-less UDP loopback CAN bus (protocol/canloop.py, python-can interface ``udploop``):
wire format, fan-out, own-message echo, bad input, refusals, and DroneCAN through it."""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Iterator

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import canbus, canloop
from protocol import dronecan as dc
from tests.can_util import recv_all


@pytest.fixture
def base() -> int:
    return canbus.free_udploop_base()


@pytest.fixture
def buses(base: int) -> Iterator[list[can.BusABC]]:
    opened: list[can.BusABC] = []
    yield opened
    for bus in opened:
        bus.shutdown()


def _open(opened: list[can.BusABC], base: int, **kw: object) -> canloop.UdpLoopbackBus:
    bus = can.Bus(interface="udploop", channel=f"127.0.0.1:{base}", **kw)
    assert isinstance(bus, canloop.UdpLoopbackBus)
    opened.append(bus)
    return bus


def _key(m: can.Message) -> tuple[int, bytes, int, bool, bool, bool]:
    return (m.arbitration_id, bytes(m.data), m.dlc, m.is_extended_id, m.is_remote_frame,
            m.is_error_frame)


# ---------------------------------------------------------------------------------------------
# Wire format


@st.composite
def frames(draw: st.DrawFn) -> canloop.Frame:
    extended = draw(st.booleans())
    ident = draw(st.integers(0, (1 << 29 if extended else 1 << 11) - 1))
    remote = draw(st.booleans())
    error = draw(st.booleans())
    if remote:
        return canloop.Frame(ident, b"", draw(st.integers(0, 8)), extended, True, error)
    data = draw(st.binary(max_size=8))
    return canloop.Frame(ident, data, len(data), extended, False, error)


@given(frames())
def test_frame_round_trip_is_exact(frame: canloop.Frame) -> None:
    wire = canloop.encode_frame(frame)
    assert len(wire) == canloop.FRAME_SIZE
    assert canloop.decode_frame(wire) == frame
    # the layout of the docstring, field by field
    magic, version, flags, ident, dlc, payload = struct.unpack("!2sBBIB8s", wire)
    assert (magic, version, ident, dlc) == (canloop.MAGIC, canloop.VERSION,
                                            frame.arbitration_id, frame.dlc)
    assert flags == (frame.is_extended_id | frame.is_remote_frame << 1
                     | frame.is_error_frame << 2)
    assert payload == frame.data + bytes(8 - len(frame.data))


@settings(max_examples=300)
@given(st.binary(max_size=40))
def test_decode_never_raises_and_accepts_only_canonical_datagrams(datagram: bytes) -> None:
    frame = canloop.decode_frame(datagram)
    if frame is not None:
        assert canloop.encode_frame(frame) == datagram  # one datagram per frame, no aliases


@given(frames(), st.integers(0, canloop.FRAME_SIZE - 1), st.integers(1, 255))
def test_corrupted_header_or_padding_is_rejected(frame: canloop.Frame, pos: int,
                                                 flip: int) -> None:
    wire = bytearray(canloop.encode_frame(frame))
    wire[pos] ^= flip
    got = canloop.decode_frame(bytes(wire))
    # either refused, or a different valid frame (an ID, flag, DLC or data byte changed)
    assert got is None or got != frame
    if pos < 3:  # magic or version
        assert got is None


@pytest.mark.parametrize("frame", [
    canloop.Frame(1 << 11, b"", 0, False),  # standard ID too large
    canloop.Frame(1 << 29, b"", 0, True),  # extended ID too large
    canloop.Frame(1, bytes(9), 9, True),  # 9 bytes
    canloop.Frame(1, b"ab", 3, True),  # DLC does not match
    canloop.Frame(1, b"a", 1, True, is_remote_frame=True),  # remote with data
    canloop.Frame(1, b"", 9, True, is_remote_frame=True),
])
def test_encode_refuses_what_classic_can_cannot_carry(frame: canloop.Frame) -> None:
    with pytest.raises(ValueError):
        canloop.encode_frame(frame)


# ---------------------------------------------------------------------------------------------
# Buses


def test_entry_point_and_spec() -> None:
    assert "udploop" in can.VALID_INTERFACES
    assert canbus.parse_can_spec("udploop:127.0.0.1:47000") == ("udploop", "127.0.0.1:47000")
    assert canbus.parse_can_spec("udploop:localhost:47000") == ("udploop", "localhost:47000")
    assert canbus.parse_udploop_channel("localhost:47000") == ("127.0.0.1", 47000)


@pytest.mark.parametrize("channel", ["0.0.0.0:47000", "192.168.1.5:47000", "example.com:47000",
                                     "[::1]:47000", "127.0.0.2:47000"])
def test_non_loopback_or_other_hosts_are_refused(channel: str) -> None:
    with pytest.raises(ValueError, match="127.0.0.1"):
        canbus.parse_udploop_channel(channel)
    with pytest.raises(ValueError, match="refused"):
        canbus.parse_can_spec(f"udploop:{channel}")
    with pytest.raises(ValueError, match="refused"):
        can.Bus(interface="udploop", channel=channel)


@pytest.mark.parametrize("channel", ["127.0.0.1", "127.0.0.1:x", "127.0.0.1:0", ":47000",
                                     "127.0.0.1:70000"])
def test_bad_channels(channel: str) -> None:
    with pytest.raises(ValueError, match="udploop channel"):
        canbus.parse_udploop_channel(channel)


def test_fan_out_among_three_buses_without_self_delivery(buses: list[can.BusABC],
                                                         base: int) -> None:
    a, b, c = (_open(buses, base) for _ in range(3))
    assert [x.port for x in (a, b, c)] == [base, base + 1, base + 2]
    sent = {a: can.Message(arbitration_id=0x1004060A, data=b"\x01\x02\xc0", is_extended_id=True),
            b: can.Message(arbitration_id=0x123, data=b"", is_extended_id=False),
            c: can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=4,
                           is_extended_id=False)}
    for bus, msg in sent.items():
        bus.send(msg)
    for bus in (a, b, c):
        got = recv_all(bus, 2)
        others = [_key(m) for sender, m in sent.items() if sender is not bus]
        assert sorted(_key(m) for m in got) == sorted(others)
        assert all(m.is_rx and m.channel == f"127.0.0.1:{base}" for m in got)
        assert bus.recv(0.2) is None  # not its own frame
        assert bus.counters.tx_frames == 1 and bus.counters.rx_frames == 2


def test_order_is_kept_per_sender(buses: list[can.BusABC], base: int) -> None:
    a, b = _open(buses, base), _open(buses, base)
    for k in range(200):
        a.send(can.Message(arbitration_id=k, data=bytes([k % 256]), is_extended_id=True))
    assert [m.arbitration_id for m in recv_all(b, 200)] == list(range(200))


def test_receive_own_messages(buses: list[can.BusABC], base: int) -> None:
    a = _open(buses, base, receive_own_messages=True)
    b = _open(buses, base)
    msg = can.Message(arbitration_id=0x42, data=b"\x09", is_extended_id=True)
    a.send(msg)
    echo = recv_all(a, 1)
    assert [_key(m) for m in echo] == [_key(msg)] and echo[0].is_rx is False
    assert [_key(m) for m in recv_all(b, 1)] == [_key(msg)]


def test_recv_zero_does_not_block_and_fileno_is_the_socket(buses: list[can.BusABC],
                                                           base: int) -> None:
    a, b = _open(buses, base), _open(buses, base)
    assert b.recv(0.0) is None
    import select

    assert select.select([b.fileno()], [], [], 0.0)[0] == []
    a.send(can.Message(arbitration_id=1, data=b"x", is_extended_id=True))
    assert select.select([b.fileno()], [], [], 2.0)[0] == [b.fileno()]
    assert b.recv(0.0) is not None


def test_bad_datagrams_are_counted_and_dropped(buses: list[can.BusABC], base: int) -> None:
    a, b = _open(buses, base), _open(buses, base)
    good = canloop.encode_frame(canloop.Frame(0x10, b"ok", 2, True))
    bad = [b"", b"x" * 200, good[:-1], b"XX" + good[2:], good[:2] + b"\x02" + good[3:],
           good[:-1] + b"\x01"]  # short, long, truncated, magic, version, padding
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.bind(("127.0.0.1", base + 5))  # a slot of the range: trusted, but sends junk
        for d in bad:
            raw.sendto(d, ("127.0.0.1", b.port))
        raw.sendto(good, ("127.0.0.1", b.port))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as outsider:
        outsider.bind(("127.0.0.1", 0))  # not in the range: dropped even when well formed
        outsider.sendto(good, ("127.0.0.1", b.port))
    a.send(can.Message(arbitration_id=0x20, data=b"hi", is_extended_id=True))
    got = recv_all(b, 2)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x10, b"ok"), (0x20, b"hi")]
    assert b.recv(0.2) is None
    counters = b.counters
    assert (counters.rx_invalid, counters.rx_foreign, counters.rx_frames) == (len(bad), 1, 2)


def test_slots_exhausted_is_a_clear_error(buses: list[can.BusABC], base: int) -> None:
    for _ in range(3):
        _open(buses, base, slots=3)
    with pytest.raises(can.CanInitializationError, match=f"{base}..{base + 2}"):
        can.Bus(interface="udploop", channel=f"127.0.0.1:{base}", slots=3)
    buses.pop().shutdown()  # a slot frees up again
    _open(buses, base, slots=3)


def test_open_bus_names_the_range_when_full(buses: list[can.BusABC], base: int) -> None:
    for _ in range(canbus.UDPLOOP_SLOTS):
        buses.append(canbus.open_bus(f"udploop:127.0.0.1:{base}"))
    last = base + canbus.UDPLOOP_SLOTS - 1
    with pytest.raises(canbus.CanBusError, match=f"cannot open CAN bus udploop:.*{base}..{last}"):
        canbus.open_bus(f"udploop:localhost:{base}")


def test_can_fd_is_refused(buses: list[can.BusABC], base: int) -> None:
    a = _open(buses, base)
    with pytest.raises(ValueError, match="classic CAN only"):
        a.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=True))


def test_filters_apply(buses: list[can.BusABC], base: int) -> None:
    a = _open(buses, base)
    b = _open(buses, base, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    a.send(can.Message(arbitration_id=0x101, data=b"n", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, data=b"y", is_extended_id=False))
    assert [bytes(m.data) for m in recv_all(b, 1)] == [b"y"]


def test_free_base_and_default_spec() -> None:
    b1 = canbus.free_udploop_base()
    lo, hi = canbus._ephemeral_ports()
    assert not (lo <= b1 <= hi) and not (lo <= b1 + canbus.UDPLOOP_SLOTS - 1 <= hi)
    spec = canbus.default_can_spec()
    if not canbus.vcan0_available():
        interface, channel = canbus.parse_can_spec(spec) or ("", "")
        assert interface == "udploop" and canbus.parse_udploop_channel(channel)[0] == "127.0.0.1"
    assert canloop.UdpLoopbackBus.__init__.__kwdefaults__["slots"] == canbus.UDPLOOP_SLOTS


def test_shutdown_is_idempotent_and_send_after_it_fails(base: int) -> None:
    a = canbus.open_bus(f"udploop:127.0.0.1:{base}")
    a.shutdown()
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=1, data=b"", is_extended_id=True))


# ---------------------------------------------------------------------------------------------
# DroneCAN through it


def test_dronecan_raw_command_through_the_bus(base: int) -> None:
    spec = f"udploop:127.0.0.1:{base}"
    fc = canbus.DroneCanPort.open(spec, node_id=10)
    esc = canbus.DroneCanPort.open(spec, node_id=21)
    try:
        commands = [dc.RawCommand.from_unit([0.1 * k, 0.2, 0.3, 1.0]) for k in range(5)]
        for cmd in commands:
            assert fc.send(cmd, priority=7)
        status = dc.EscStatus(0, 15.8, 2.5, 301.0, 8200, 45, 1)
        assert esc.send(status)  # three frames
        got_esc: list[dc.ReceivedTransfer] = []
        got_fc: list[dc.ReceivedTransfer] = []
        deadline = time.monotonic() + 5.0
        while (len(got_esc) < len(commands) or not got_fc) and time.monotonic() < deadline:
            got_esc += esc.poll(0.05)
            got_fc += fc.poll(0.05)
        assert [t.message for t in got_esc] == commands
        assert [(t.transfer_id, t.priority, t.source_node_id) for t in got_esc] == [
            (k, 7, 10) for k in range(len(commands))]
        assert [t.message for t in got_fc] == [dc.EscStatus.decode(status.encode())]
        assert fc.counters.rx.rejected_frames == 0 and esc.counters.rx.rejected_frames == 0
        assert fc.counters.tx_errors == 0 and esc.counters.tx_errors == 0
    finally:
        fc.close()
        esc.close()
