"""The fused single-frame receive path (UdpLoopbackBus.recv_extended -> DroneCanPort
._poll_single) gives the same transfers and counters as the general path (recv_frames ->
_poll_frames), on real UDP sockets; the unrolled 4-command RawCommand decode is the bit reader's;
the flight controller's prepared RawCommand datagram is send_extended's."""

from __future__ import annotations

import random
import socket
from collections.abc import Iterator

import pytest

from protocol import canbus, canloop
from protocol import dronecan as dc
from sitl.can_escs import _is_raw_command


@pytest.fixture
def bus_trio() -> Iterator[tuple[canloop.UdpLoopbackBus, ...]]:
    base = canbus.free_udploop_base()
    opened = [canloop.UdpLoopbackBus(f"127.0.0.1:{base}") for _ in range(3)]
    yield tuple(opened)
    for b in opened:
        b.shutdown()


def _traffic(rng: random.Random) -> list[list[dc.Frame]]:
    """Datagrams of frames: mostly single-frame RawCommands (some repeating the last transfer
    ID: a duplicate to reject), batches of multi-frame esc.Status, NodeStatus, a service frame,
    another node's RawCommand."""
    out: list[list[dc.Frame]] = []
    tid = 0
    for _ in range(300):
        r = rng.random()
        if r < 0.6:
            cmd = tuple(rng.randrange(-8192, 8192) for _ in range(rng.choice((4, 4, 4, 2, 8))))
            if rng.random() > 0.1:
                tid = (tid + 1) & 31
            out.append(dc.encode_transfer(dc.RawCommand(cmd), 16, 10, tid))
        elif r < 0.75:
            frames: list[dc.Frame] = []
            for i in range(rng.randrange(1, 4)):
                st = dc.EscStatus.saturated(rpm=rng.uniform(-9e3, 9e3), voltage=15.2,
                                            current=rng.uniform(0, 20), temperature=300.0,
                                            esc_index=i)
                frames += dc.encode_transfer(st, 16, 21 + i, rng.randrange(32))
            out.append(frames)
        elif r < 0.85:
            out.append(dc.encode_transfer(dc.NodeStatus(rng.randrange(100), 0, 0), 24, 10,
                                          rng.randrange(32)))
        elif r < 0.92:
            can_id, data = dc.encode_transfer(dc.RawCommand((1, 2, 3, 4)), 16, 11,
                                              rng.randrange(32))[0]
            out.append([(can_id | 0x80, data)])  # a service frame: rejected
        else:
            out.append(dc.encode_transfer(dc.RawCommand((5, 6, 7, 8)), 16, 12,
                                          rng.randrange(32)))
    return out


def _drain(port: canbus.DroneCanPort) -> list[tuple[object, int, int, int]]:
    """Poll (stopping after each RawCommand datagram, as the ESC nodes do) until the queue is
    empty (the bus's counters then say nothing more came in)."""
    got = []
    for _ in range(10_000):
        before = (port.bus.counters.rx_frames, port.bus.counters.rx_invalid,
                  port.bus.counters.rx_foreign)
        transfers = port.poll(0.0, stop_after=_is_raw_command)
        got += [(t.message, t.priority, t.source_node_id, t.transfer_id) for t in transfers]
        after = (port.bus.counters.rx_frames, port.bus.counters.rx_invalid,
                 port.bus.counters.rx_foreign)
        if not transfers and after == before and not port.bus.pending:
            break
    return got


@pytest.mark.parametrize("seed", [1, 2])
def test_fused_path_gives_the_general_paths_transfers_and_counters(
        bus_trio: tuple[canloop.UdpLoopbackBus, ...], seed: int) -> None:
    sender, fast_bus, slow_bus = bus_trio
    fast = canbus.DroneCanPort(fast_bus, 21)
    slow = canbus.DroneCanPort(slow_bus, 21)
    slow._recv_extended = None  # the general path only
    assert fast._recv_extended is not None
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rng = random.Random(seed)
        for k, frames in enumerate(_traffic(rng)):
            sender.send_extended(frames)
            if k % 50 == 7:  # a bad datagram from a port of the bus, and a foreign one
                for b in (fast_bus, slow_bus):
                    sender._sock.sendto(b"CL\x01\x01garbage-garbage", ("127.0.0.1", b.port))
                    junk.sendto(b"CL\x01\x01garbage", ("127.0.0.1", b.port))
            if k % 40 == 0:  # read part way, so both paths see queues of every length
                assert _drain(fast) == _drain(slow)
        a, b = _drain(fast), _drain(slow)
    finally:
        junk.close()
    assert a == b
    assert any(isinstance(m, dc.RawCommand) for m, *_ in a)
    assert fast.counters.rx == slow.counters.rx
    assert fast.counters.rx.transfer_id_errors > 0 and fast.counters.rx.service > 0
    fc, sc = fast_bus.counters, slow_bus.counters
    assert (fc.rx_frames, fc.rx_invalid, fc.rx_foreign) == (sc.rx_frames, sc.rx_invalid,
                                                            sc.rx_foreign)
    assert fc.rx_foreign > 0 and fc.rx_invalid > 0


def test_unrolled_raw_command_decode_is_the_bit_readers() -> None:
    rng = random.Random(3)
    for _ in range(20_000):
        payload = rng.randbytes(7)
        r = dc._BitReader(payload)
        assert dc.RawCommand.decode(payload).cmd == tuple(r.int(14) for _ in range(4))


def test_prepared_raw_command_datagram_is_send_extendeds(
        bus_trio: tuple[canloop.UdpLoopbackBus, ...]) -> None:
    from fc.link.can_output import CanOutput

    sender, rx, _ = bus_trio
    out = CanOutput(f"udploop:127.0.0.1:{sender.base}")
    out.open()
    try:
        assert out._bus_send_prepared is not None
        can_id = out._raw_can_id
        rx.recv_frames()  # rx reads the FC bus's JOIN and answers: the FC's bus learns of it
        for motors in ((0.1, 0.5, 0.99, 0.0), (1.2, -0.1, 0.25, 0.75)):
            out.send_motors(motors, True, 0.0)
        got = [f for f, _ in rx.recv_frames() if f.arbitration_id == can_id]
    finally:
        out.close()
    want = [dc.RawCommand(tuple(dc.unit_to_raw(u) for u in m)).encode() for m in
            ((0.1, 0.5, 0.99, 0.0), (1.2, -0.1, 0.25, 0.75))]
    assert [f.data[:-1] for f in got[-2:]] == want
    assert [f.data[-1] for f in got[-2:]] == [0xC0 | 0, 0xC0 | 1]
