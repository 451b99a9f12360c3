"""The lockstep hot paths against their references: the unrolled RawCommand decode against the
DSDL bit reader, the UDP loopback bus's frame encoder and multi-frame datagrams against the
one-frame codec, the fast .asc lines against python-can's ASCWriter, and the bus's member
tracking (a frame goes to the members only, a late member is sent to, a leaving one is not)."""

from __future__ import annotations

import select
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import canbus, canloop
from protocol import dronecan as dc
from tests.can_util import recv_all


def _generic_raw_decode(payload: bytes) -> tuple[int, ...]:
    r = dc._BitReader(payload)
    out = []
    while r.remaining >= 14:
        out.append(r.int(14))
    return tuple(out)


@given(st.binary(min_size=7, max_size=7))
def test_raw_command_fast_decode_matches_the_bit_reader(payload: bytes) -> None:
    msg = dc.RawCommand.decode(payload)
    assert msg.cmd == _generic_raw_decode(payload)
    assert msg == dc.RawCommand(msg.cmd)  # a valid message, equal to a checked one
    assert msg.encode() == payload[:6] + bytes((payload[6] & 0xFF,))  # 56 bits: all used


@given(st.lists(st.integers(-8192, 8191), min_size=4, max_size=4))
def test_raw_command_round_trip(cmds: list[int]) -> None:
    msg = dc.RawCommand(tuple(cmds))
    assert dc.RawCommand.decode(msg.encode()) == msg


@given(st.integers(0, (1 << 29) - 1), st.binary(max_size=8))
def test_encode_extended_is_byte_exact(can_id: int, data: bytes) -> None:
    ref = canloop.encode_frame(canloop.Frame(can_id, data, len(data), True))
    assert canloop.encode_extended(can_id, data) == ref


@given(st.lists(st.tuples(st.integers(0, (1 << 29) - 1), st.binary(max_size=8)), min_size=1,
                max_size=canloop.MAX_BATCH), st.integers(0, 10_000))
def test_multi_frame_datagrams_decode_to_the_frames(frames: list[tuple[int, bytes]],
                                                    corrupt_at: int) -> None:
    datagram = b"".join(canloop.encode_extended(i, d) for i, d in frames)
    assert canloop.decode_datagram(datagram) == [canloop.Frame(i, d, len(d), True)
                                                 for i, d in frames]
    bad = bytearray(datagram)
    bad[(corrupt_at % len(frames)) * canloop.FRAME_SIZE] ^= 0xFF  # a magic byte
    assert canloop.decode_datagram(bytes(bad)) is None
    assert canloop.decode_datagram(datagram + b"\0") is None


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.integers(0, (1 << 29) - 1), st.binary(min_size=1, max_size=8),
                          st.booleans(), st.sampled_from([None, "127.0.0.1:47000", 3])),
                min_size=1, max_size=30))
def test_fast_asc_lines_are_python_cans(tmp_path_factory: pytest.TempPathFactory,
                                        frames: list[tuple[int, bytes, bool, object]]) -> None:
    d = tmp_path_factory.mktemp("asc")
    t0 = 1.7e9
    ours = canbus.CanLogWriter(d / "ours.asc").open()
    ref = can.ASCWriter(str(d / "ref.asc"))
    for k, (can_id, data, tx, channel) in enumerate(frames):
        ts = t0 + 0.001 * k
        ours.write_frame(can_id, data, ts, tx=tx, channel=channel)  # type: ignore[arg-type]
        ref.on_message_received(can.Message(timestamp=ts, arbitration_id=can_id, data=data,
                                            is_extended_id=True, is_rx=not tx,
                                            channel=channel))  # type: ignore[arg-type]
    ours.close()
    ref.stop()
    a = (d / "ours.asc").read_text().splitlines()
    b = (d / "ref.asc").read_text().splitlines()
    assert a[0].startswith("date ") and b[0].startswith("date ")  # the wall clock of opening
    assert a[1:] == b[1:]
    assert ours.frames_written == len(frames)


# ---------------------------------------------------------------------------------------------
# Members of the UDP loopback bus


@pytest.fixture
def base(monkeypatch: pytest.MonkeyPatch) -> int:
    # no periodic full fan-out during a test: what reaches a port is what member tracking sent
    monkeypatch.setattr(canloop, "FULL_FANOUT_S", 3600.0)
    return canbus.free_udploop_base()


@pytest.fixture
def buses() -> Iterator[list[canloop.UdpLoopbackBus]]:
    opened: list[canloop.UdpLoopbackBus] = []
    yield opened
    for bus in opened:
        bus.shutdown()


def _open(opened: list[canloop.UdpLoopbackBus], base: int) -> canloop.UdpLoopbackBus:
    bus = canloop.UdpLoopbackBus(f"127.0.0.1:{base}")
    opened.append(bus)
    return bus


def _msg(k: int) -> can.Message:
    return can.Message(arbitration_id=0x100 + k, data=bytes([k]), is_extended_id=True)


def test_frames_go_to_members_only_and_a_late_member_is_sent_to(
        buses: list[canloop.UdpLoopbackBus], base: int) -> None:
    a, b = _open(buses, base), _open(buses, base)
    a.send(_msg(1))  # a reads b's JOIN first
    assert [m.arbitration_id for m in recv_all(b, 1)] == [0x101]
    assert a.members == [b.port] and b.members == [a.port]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as lurker:
        lurker.bind(("127.0.0.1", base + 5))  # a port of the range that never joined
        a.send(_msg(2))
        b.send(_msg(3))
        assert [m.arbitration_id for m in recv_all(b, 1)] == [0x102]
        assert [m.arbitration_id for m in recv_all(a, 1)] == [0x103]
        assert select.select([lurker], [], [], 0.3)[0] == []  # not a member: nothing sent to it
    c = _open(buses, base)  # joins late; nobody has read anything since
    a.send(_msg(4))
    b.send(_msg(5))
    assert sorted(m.arbitration_id for m in recv_all(c, 2)) == [0x104, 0x105]
    assert set(c.members) == {a.port, b.port}
    c.shutdown()
    a.send(_msg(6))  # a reads c's LEAVE before it sends
    assert a.members == [b.port]
    assert [m.arbitration_id for m in recv_all(b, 3)] == [0x104, 0x106]  # 4 went to b and c
    assert a.counters.rx_invalid == b.counters.rx_invalid == 0  # control datagrams are not junk


def test_batched_frames_arrive_in_order_through_recv_and_recv_frames(
        buses: list[canloop.UdpLoopbackBus], base: int) -> None:
    a, b = _open(buses, base), _open(buses, base)
    frames = [(0x1000 + k, bytes([k] * (k % 9))) for k in range(12)]
    a.send_extended(frames)
    got = recv_all(b, 12)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames
    assert all(m.is_extended_id and m.is_rx for m in got)
    a.send_extended(frames[:3])
    a.send_extended(frames[3:5])
    deadline = time.monotonic() + 3.0
    while not select.select([b.fileno()], [], [], 0.1)[0] and time.monotonic() < deadline:
        pass
    time.sleep(0.05)  # both datagrams queued
    first = b.recv_frames(stop_after=lambda can_id: can_id == 0x1001)
    assert [(f.arbitration_id, f.data) for f, _own in first] == frames[:3]
    assert select.select([b.fileno()], [], [], 0.0)[0]  # the second datagram is still queued
    rest = b.recv_frames()
    assert [(f.arbitration_id, f.data) for f, _own in rest] == frames[3:5]
    assert b.counters.rx_frames == 17 and a.counters.tx_frames == 17
    with pytest.raises(ValueError):
        a.send_extended([])
    with pytest.raises(ValueError):
        a.send_extended([(1 << 29, b"")])


def test_dronecan_multi_frame_transfer_is_one_datagram(base: int, tmp_path: Path) -> None:
    spec = f"udploop:127.0.0.1:{base}"
    esc = canbus.DroneCanPort.open(spec, node_id=21)
    fc = canbus.DroneCanPort.open(spec, node_id=10, log_path=tmp_path / "fc.asc")
    try:
        status = dc.EscStatus(2, 15.8, 2.5, 301.0, 8200, 45, 1)
        fc.poll(0.05)  # fc reads nothing yet; esc learns fc from its JOIN before it sends
        assert esc.send(status)
        got: list[dc.ReceivedTransfer] = []
        deadline = time.monotonic() + 3.0
        while not got and time.monotonic() < deadline:
            got = fc.poll(0.1)
        assert [t.message for t in got] == [dc.EscStatus.decode(status.encode())]
        bus = esc.bus
        assert isinstance(bus, canloop.UdpLoopbackBus)
        assert bus.counters.tx_frames == 3 and esc.counters.tx_frames == 3
    finally:
        fc.close()
        esc.close()
    logged = list(canbus.read_can_log(tmp_path / "fc.asc"))
    assert len(logged) == 3 and all(m.is_rx for m in logged)
