"""DroneCAN codecs: byte-exact frames, the reassembler's rejections, and cross-tests against the
``dronecan`` package (the reference implementation) in both directions.

All but the last tests open no bus. The Node tests run dronecan's own node over a python-can
``virtual`` bus (in-process)."""

from __future__ import annotations

import math
import struct
import time
import uuid
from collections.abc import Callable, Iterator

import can
import dronecan as ref
import pytest
from dronecan import transport as ref_transport
from dronecan.driver.python_can import PythonCAN
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import dronecan as dc

# ---------------------------------------------------------------------------------------------
# Strategies

int14 = st.integers(dc.RAW_COMMAND_MIN, dc.RAW_COMMAND_MAX)
raw_commands = st.builds(dc.RawCommand, st.lists(int14, max_size=20).map(tuple))


def _f16_exact() -> st.SearchStrategy[float]:
    """Floats exactly representable in float16 (finite): both encoders must agree bit for bit."""
    return (st.integers(0, 0xFFFF)
            .map(lambda b: struct.unpack("<e", struct.pack("<H", b))[0])
            .filter(math.isfinite))


esc_statuses = st.builds(
    dc.EscStatus,
    error_count=st.integers(0, 2**32 - 1),
    voltage=_f16_exact(), current=_f16_exact(), temperature=_f16_exact(),
    rpm=st.integers(-(2**17), 2**17 - 1),
    power_rating_pct=st.integers(0, 127),
    esc_index=st.integers(0, 31),
)
node_statuses = st.builds(
    dc.NodeStatus,
    uptime_sec=st.integers(0, 2**32 - 1), health=st.integers(0, 3), mode=st.integers(0, 7),
    sub_mode=st.integers(0, 7), vendor_specific_status_code=st.integers(0, 0xFFFF),
)
messages = st.one_of(raw_commands, esc_statuses, node_statuses)
priorities = st.integers(0, 31)
node_ids = st.integers(1, 127)
transfer_ids = st.integers(0, 31)


# ---------------------------------------------------------------------------------------------
# Reference helpers

REF_TYPES = {
    dc.RawCommand: "uavcan.equipment.esc.RawCommand",
    dc.EscStatus: "uavcan.equipment.esc.Status",
    dc.NodeStatus: "uavcan.protocol.NodeStatus",
}


def to_ref(msg: dc.AnyMessage) -> object:
    """Our message as a ``dronecan`` DSDL object."""
    cls = ref.TYPENAMES[REF_TYPES[type(msg)]]
    if isinstance(msg, dc.RawCommand):
        return cls(cmd=list(msg.cmd))
    if isinstance(msg, dc.EscStatus):
        return cls(error_count=msg.error_count, voltage=msg.voltage, current=msg.current,
                   temperature=msg.temperature, rpm=msg.rpm,
                   power_rating_pct=msg.power_rating_pct, esc_index=msg.esc_index)
    return cls(uptime_sec=msg.uptime_sec, health=msg.health, mode=msg.mode,
               sub_mode=msg.sub_mode, vendor_specific_status_code=msg.vendor_specific_status_code)


def from_ref(obj: object) -> dc.AnyMessage:
    """A ``dronecan`` DSDL object as our message."""
    name = ref.get_dronecan_data_type(obj).full_name
    o: object = obj
    if name == "uavcan.equipment.esc.RawCommand":
        return dc.RawCommand(tuple(int(c) for c in o.cmd))  # type: ignore[attr-defined]
    if name == "uavcan.equipment.esc.Status":
        return dc.EscStatus(
            error_count=o.error_count, voltage=o.voltage, current=o.current,  # type: ignore[attr-defined]
            temperature=o.temperature, rpm=o.rpm,  # type: ignore[attr-defined]
            power_rating_pct=o.power_rating_pct, esc_index=o.esc_index)  # type: ignore[attr-defined]
    assert name == "uavcan.protocol.NodeStatus"
    return dc.NodeStatus(
        uptime_sec=o.uptime_sec, health=o.health, mode=o.mode,  # type: ignore[attr-defined]
        sub_mode=o.sub_mode, vendor_specific_status_code=o.vendor_specific_status_code)  # type: ignore[attr-defined]


def ref_frames(msg: dc.AnyMessage, priority: int, node: int, tid: int) -> list[dc.Frame]:
    t = ref_transport.Transfer(transfer_id=tid, source_node_id=node, payload=to_ref(msg),
                               transfer_priority=priority)
    return [(f.message_id, bytes(f.bytes)) for f in t.to_frames()]


def ref_decode(frames: list[dc.Frame]) -> ref_transport.Transfer:
    t = ref_transport.Transfer()
    t.from_frames([ref_transport.Frame(cid, data) for cid, data in frames])
    return t


def feed_all(r: dc.Reassembler, frames: list[dc.Frame], t0: float = 0.0,
             dt: float = 1e-4) -> list[dc.ReceivedTransfer]:
    out = []
    for i, (cid, data) in enumerate(frames):
        got = r.feed(cid, data, t0 + i * dt)
        if got is not None:
            out.append(got)
    return out


# ---------------------------------------------------------------------------------------------
# Constants against the reference DSDL


@pytest.mark.parametrize("cls", [dc.RawCommand, dc.EscStatus, dc.NodeStatus])
def test_ids_and_signatures_match_reference_dsdl(cls: type[dc.RawCommand]) -> None:
    t = ref.TYPENAMES[REF_TYPES[cls]]
    assert cls.NAME == REF_TYPES[cls]
    assert cls.DATA_TYPE_ID == t.default_dtid
    assert cls.SIGNATURE == t.get_data_type_signature()
    assert dc.signature_crc(cls.SIGNATURE) == t.base_crc
    # the DSDL maximum counts RawCommand's 5-bit array length, which tail-array optimisation drops
    tao_bits = t.get_max_bitlen() - (5 if cls is dc.RawCommand else 0)
    assert cls.MAX_PAYLOAD == (tao_bits + 7) // 8


def test_crc16_ccitt_false_check_value() -> None:
    # The catalogue check value of CRC-16/CCITT-FALSE (IBM-3740), and agreement with the reference.
    assert dc.crc16_ccitt(b"123456789") == 0x29B1
    data = bytes(range(256)) * 3
    assert dc.crc16_ccitt(data) == ref.dsdl.crc16_from_bytes(data)
    seed = dc.signature_crc(dc.EscStatus.SIGNATURE)
    assert dc.transfer_crc(dc.EscStatus.SIGNATURE, data) == ref.dsdl.crc16_from_bytes(data, seed)


# ---------------------------------------------------------------------------------------------
# Byte-exact frames


def test_interop_test_vector_raw_command() -> None:
    frames = dc.encode_transfer(dc.RawCommand((0, 2048, 4096, 8191)), priority=16,
                                source_node_id=10, transfer_id=7)
    assert frames == [(0x1004060A, bytes.fromhex("00 00 00 80 04 3f df c7"))]
    cid = dc.parse_can_id(0x1004060A)
    assert cid == dc.CanId(priority=16, data_type_id=1030, source_node_id=10)
    assert dc.parse_tail(0xC7) == dc.Tail(start=True, end=True, toggle=False, transfer_id=7)
    got = dc.Reassembler().feed(*frames[0], timestamp=0.0)
    assert got is not None and got.message == dc.RawCommand((0, 2048, 4096, 8191))
    assert (got.priority, got.source_node_id, got.transfer_id) == (16, 10, 7)


@given(priorities, st.integers(0, 0xFFFF), node_ids)
def test_can_id_round_trip(priority: int, dtid: int, node: int) -> None:
    cid = dc.make_can_id(priority, dtid, node)
    assert cid < 2**29 and not cid & 0x80
    assert dc.parse_can_id(cid) == dc.CanId(priority, dtid, node)


@given(st.booleans(), st.booleans(), st.booleans(), transfer_ids)
def test_tail_round_trip(start: bool, end: bool, toggle: bool, tid: int) -> None:
    tail = dc.make_tail(start, end, toggle, tid)
    assert 0 <= tail <= 0xFF
    assert dc.parse_tail(tail) == dc.Tail(start, end, toggle, tid)


def test_can_id_rejects_out_of_range_and_service_frames() -> None:
    for args in [(32, 1030, 10), (16, 0x10000, 10), (16, 1030, 0), (16, 1030, 128)]:
        with pytest.raises(ValueError):
            dc.make_can_id(*args)
    assert dc.parse_can_id(0x1004068A) is None  # service bit set
    assert dc.parse_can_id(0x10040600) is None  # anonymous


def test_frame_counts_and_lengths() -> None:
    four = dc.encode_transfer(dc.RawCommand((1, 2, 3, 4)), 16, 10, 0)
    assert len(four) == 1 and len(four[0][1]) == 8  # 4 x 14 bits = 7 bytes + tail
    status = dc.encode_transfer(dc.EscStatus(0, 16.0, 2.0, 300.0, 5000, 40, 1), 16, 10, 0)
    assert [len(d) for _, d in status] == [8, 8, 3]  # 2 CRC + 14 payload = 16 = 7 + 7 + 2
    assert [dc.parse_tail(d[-1]).toggle for _, d in status] == [False, True, False]
    assert [dc.parse_tail(d[-1]).start for _, d in status] == [True, False, False]
    assert [dc.parse_tail(d[-1]).end for _, d in status] == [False, False, True]
    node = dc.encode_transfer(dc.NodeStatus(12), 16, 10, 0)
    assert len(node) == 1 and len(node[0][1]) == 8
    empty = dc.encode_transfer(dc.RawCommand(()), 16, 10, 3)
    assert empty == [(dc.make_can_id(16, 1030, 10), bytes((0xC3,)))]


def test_raw_command_lengths_for_every_count() -> None:
    for n in range(21):
        cmd = dc.RawCommand(tuple(range(-n, n, 2)) if n else ())
        payload = cmd.encode()
        assert len(payload) == math.ceil(14 * n / 8)
        assert dc.RawCommand.decode(payload) == cmd


def test_message_validation() -> None:
    with pytest.raises(ValueError):
        dc.RawCommand((8192,))
    with pytest.raises(ValueError):
        dc.RawCommand(tuple([0] * 21))
    with pytest.raises(TypeError):
        dc.RawCommand((1.5,))  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        dc.EscStatus(0, 0.0, 0.0, 0.0, 2**17, 0, 0)
    with pytest.raises(ValueError):
        dc.NodeStatus(0, health=4)
    with pytest.raises(ValueError):
        dc.encode_transfer(dc.NodeStatus(0), 16, 10, 32)
    assert dc.RawCommand([1, 2]).cmd == (1, 2)  # type: ignore[arg-type]  # lists are frozen


def test_esc_status_saturated_constructor() -> None:
    s = dc.EscStatus.saturated(rpm=math.inf, power_rating_pct=140.4, esc_index=3, voltage=15.2)
    assert (s.rpm, s.power_rating_pct, s.esc_index) == (2**17 - 1, 127, 3)
    s = dc.EscStatus.saturated(rpm=-1234.6, power_rating_pct=math.nan, error_count=-1)
    assert (s.rpm, s.power_rating_pct, s.error_count) == (-1235, 0, 0)
    assert dc.EscStatus.decode(s.encode()) == s


def test_float16_saturates_like_dsdl() -> None:
    s = dc.EscStatus.decode(dc.EscStatus(0, 1e6, -math.inf, math.nan, 0, 0, 0).encode())
    assert s.voltage == 65504.0 and s.current == -65504.0 and math.isnan(s.temperature)
    s = dc.EscStatus.decode(dc.EscStatus(0, 12.34, 0.1, 293.15, 0, 0, 0).encode())
    for got, want in [(s.voltage, 12.34), (s.current, 0.1), (s.temperature, 293.15)]:
        assert abs(got - want) <= abs(want) * 2**-11  # half precision: 11 significant bits


@given(messages)
def test_payload_round_trip(msg: dc.AnyMessage) -> None:
    assert type(msg).decode(msg.encode()) == msg


@given(messages, priorities, node_ids, transfer_ids)
def test_transfer_round_trip_through_reassembler(msg: dc.AnyMessage, priority: int, node: int,
                                                 tid: int) -> None:
    got = feed_all(dc.Reassembler(), dc.encode_transfer(msg, priority, node, tid))
    assert len(got) == 1
    assert got[0].message == msg
    assert (got[0].priority, got[0].source_node_id, got[0].transfer_id) == (priority, node, tid)


# ---------------------------------------------------------------------------------------------
# Cross-tests with the reference implementation (no bus)


@settings(max_examples=150)
@given(messages, priorities, node_ids, transfer_ids)
def test_our_frames_equal_reference_frames(msg: dc.AnyMessage, priority: int, node: int,
                                           tid: int) -> None:
    assert dc.encode_transfer(msg, priority, node, tid) == ref_frames(msg, priority, node, tid)


@settings(max_examples=150)
@given(messages, priorities, node_ids, transfer_ids)
def test_reference_decodes_our_frames(msg: dc.AnyMessage, priority: int, node: int,
                                      tid: int) -> None:
    t = ref_decode(dc.encode_transfer(msg, priority, node, tid))
    assert from_ref(t.payload) == msg
    assert (t.transfer_priority, t.source_node_id, t.transfer_id) == (priority, node, tid)
    assert not t.service_not_message


@settings(max_examples=150)
@given(messages, priorities, node_ids, transfer_ids)
def test_we_decode_reference_frames(msg: dc.AnyMessage, priority: int, node: int,
                                    tid: int) -> None:
    got = feed_all(dc.Reassembler(), ref_frames(msg, priority, node, tid))
    assert len(got) == 1 and got[0].message == msg
    assert (got[0].priority, got[0].source_node_id, got[0].transfer_id) == (priority, node, tid)


# ---------------------------------------------------------------------------------------------
# Reassembler: rejections are counted, never raised


def _status_frames(tid: int = 0, node: int = 20) -> list[dc.Frame]:
    return dc.encode_transfer(dc.EscStatus(3, 15.0, 4.0, 310.0, 9000, 50, 2), 16, node, tid)


def _replace_tail(frame: dc.Frame, tail: int) -> dc.Frame:
    return frame[0], frame[1][:-1] + bytes((tail,))


def _only(counters: dc.RxCounters, **expected: int) -> None:
    """All rejection counters are zero except those given."""
    names = [n for n in dc.RxCounters.__dataclass_fields__ if n not in ("frames", "transfers")]
    got = {n: getattr(counters, n) for n in names if getattr(counters, n)}
    assert got == expected


RAW = dc.encode_transfer(dc.RawCommand((100, 200, 300, 400)), 16, 10, 1)[0]


@pytest.mark.parametrize(
    ("feed", "reason"),
    [
        (lambda r: r.feed(RAW[0], RAW[1], 0.0, is_extended=False), "not_extended"),
        (lambda r: r.feed(RAW[0], RAW[1], 0.0, is_data_frame=False), "not_data"),
        (lambda r: r.feed(RAW[0] | 0x80, RAW[1], 0.0), "service"),
        (lambda r: r.feed(RAW[0] & ~0x7F, RAW[1], 0.0), "anonymous"),
        (lambda r: r.feed(dc.make_can_id(16, 1031, 10), RAW[1], 0.0), "unknown_type"),
        (lambda r: r.feed(RAW[0], b"", 0.0), "bad_length"),
        (lambda r: r.feed(RAW[0], RAW[1] + b"\x00", 0.0), "bad_length"),
        (lambda r: r.feed(*_replace_tail(RAW, 0xE1), timestamp=0.0), "toggle_errors"),
        (lambda r: r.feed(*_status_frames()[1], timestamp=0.0), "missed_start"),
        # RawCommand of one byte: 8 bits are not a whole int14
        (lambda r: r.feed(RAW[0], b"\x12\xc1", 0.0), "bad_payload"),
        # NodeStatus of 6 bytes
        (lambda r: r.feed(dc.make_can_id(16, 341, 10), bytes(6) + b"\xc1", 0.0), "bad_payload"),
    ],
)
def test_single_bad_frame_is_counted_once(feed: Callable[[dc.Reassembler], object],
                                          reason: str) -> None:
    r = dc.Reassembler()
    assert feed(r) is None
    c = r.counters
    assert c.frames == 1 and c.transfers == 0
    _only(c, **{reason: 1})


def test_own_frames_are_dropped() -> None:
    r = dc.Reassembler(local_node_id=10)
    assert r.feed(*RAW, timestamp=0.0) is None
    _only(r.counters, own=1)


def test_bad_crc_is_counted() -> None:
    frames = _status_frames()
    cid, data = frames[1]
    frames[1] = (cid, bytes((data[0] ^ 0x01,)) + data[1:])
    r = dc.Reassembler()
    assert feed_all(r, frames) == []
    _only(r.counters, bad_crc=1)


def test_toggle_error_in_continuation_drops_frame() -> None:
    frames = _status_frames(tid=5)
    bad = _replace_tail(frames[1], frames[1][1][-1] ^ 0x20)
    r = dc.Reassembler()
    assert feed_all(r, [frames[0], bad, frames[2]]) == []
    # the bad frame is dropped; the next one then has the wrong toggle too
    _only(r.counters, toggle_errors=2)
    assert len(feed_all(r, frames, t0=1e-2)) == 1  # a fresh start succeeds (superseding none)


def test_transfer_id_mismatch_in_continuation() -> None:
    a = _status_frames(tid=5)
    b = _status_frames(tid=6)
    r = dc.Reassembler()
    assert feed_all(r, [a[0], b[1], a[1], a[2]]) == [
        dc.ReceivedTransfer(dc.EscStatus(3, 15.0, 4.0, 310.0, 9000, 50, 2), 16, 20, 5, 0.0)]
    _only(r.counters, transfer_id_errors=1)


def test_repeated_transfer_id_is_a_duplicate() -> None:
    r = dc.Reassembler(transfer_timeout_s=0.5)
    assert r.feed(*RAW, timestamp=0.0) is not None
    assert r.feed(*RAW, timestamp=0.1) is None  # same transfer ID again: a duplicate
    _only(r.counters, transfer_id_errors=1)
    assert r.feed(*RAW, timestamp=1.0) is not None  # beyond the window: a new transfer


def test_interrupted_transfer_times_out_or_is_superseded() -> None:
    a = _status_frames(tid=1)
    b = _status_frames(tid=2)
    r = dc.Reassembler(transfer_timeout_s=0.5)
    assert feed_all(r, [a[0], a[1], *b]) != []
    _only(r.counters, timeouts=1)
    r = dc.Reassembler(transfer_timeout_s=0.5)
    assert r.feed(*a[0], timestamp=0.0) is None
    assert r.feed(*a[1], timestamp=2.0) is None  # too late: the transfer was abandoned
    _only(r.counters, timeouts=1, missed_start=1)


def test_short_middle_frame_is_bad_length() -> None:
    frames = _status_frames()
    cid, data = frames[1]
    r = dc.Reassembler()
    assert feed_all(r, [frames[0], (cid, data[:4] + data[-1:]), frames[2]]) == []
    _only(r.counters, bad_length=1, missed_start=1)


def test_interleaved_sources_reassemble_independently() -> None:
    a = _status_frames(tid=1, node=21)
    b = _status_frames(tid=1, node=22)
    c = dc.encode_transfer(dc.NodeStatus(7, mode=1), 16, 21, 0)
    got = feed_all(dc.Reassembler(), [a[0], b[0], c[0], a[1], b[1], b[2], a[2]])
    assert sorted((t.source_node_id, type(t.message).__name__) for t in got) == [
        (21, "EscStatus"), (21, "NodeStatus"), (22, "EscStatus")]


def test_accept_filter_restricts_types() -> None:
    r = dc.Reassembler({dc.NodeStatus.DATA_TYPE_ID: dc.NodeStatus})
    assert r.feed(*RAW, timestamp=0.0) is None
    _only(r.counters, unknown_type=1)


@settings(max_examples=300)
@given(st.lists(st.tuples(st.integers(0, 2**29 - 1), st.binary(max_size=10), st.booleans()),
                max_size=40))
def test_garbage_never_raises_and_is_accounted(frames: list[tuple[int, bytes, bool]]) -> None:
    r = dc.Reassembler(local_node_id=3)
    for i, (cid, data, ext) in enumerate(frames):
        # steer some IDs onto known types so the session logic is exercised
        if i % 2:
            cid = (cid & ~0xFFFF00) | (dc.EscStatus.DATA_TYPE_ID << 8)
        r.feed(cid, data, i * 1e-3, is_extended=ext)
    c = r.counters
    assert c.frames == len(frames)
    # every frame is rejected, completes a transfer, or is part of a transfer (started or
    # continued): rejections can never exceed frames
    assert c.rejected_frames + c.transfers <= c.frames


def test_foreign_traffic_is_not_malformed_but_broken_framing_is() -> None:
    """``malformed`` (what the FC reports as errors_comm) counts broken transport, not the
    legitimate traffic of other nodes and types on a shared bus."""
    r = dc.Reassembler({dc.EscStatus.DATA_TYPE_ID: dc.EscStatus}, local_node_id=11)
    foreign = [(RAW[0], RAW[1], {}),  # another data type (RawCommand not accepted here)
               (RAW[0] & 0x7FF, RAW[1], {"is_extended": False}),
               (RAW[0], b"", {"is_data_frame": False}),
               (RAW[0] | 0x80, RAW[1], {}),  # a service transfer
               ((RAW[0] & ~0x7F) | 11, RAW[1], {})]  # our own echo
    for cid, data, kw in foreign:
        r.feed(cid, data, 0.0, **kw)
    c = r.counters
    assert (c.unknown_type, c.not_extended, c.not_data, c.service, c.own) == (1, 1, 1, 1, 1)
    assert c.malformed == 0
    frames = _status_frames()
    broken = [frames[1], _replace_tail(frames[0], frames[0][1][-1] | 0x20), frames[2]]
    for i, (cid, data) in enumerate(broken):
        r.feed(cid, data, 0.1 + i * 1e-3)
    assert r.counters.malformed == len(broken)


# ---------------------------------------------------------------------------------------------
# Conversion


def test_unit_raw_conversion() -> None:
    assert dc.unit_to_raw(0.0) == 0 and dc.unit_to_raw(1.0) == dc.RAW_COMMAND_FULL_SCALE
    assert dc.unit_to_raw(-0.5) == 0 and dc.unit_to_raw(7.0) == dc.RAW_COMMAND_FULL_SCALE
    assert dc.unit_to_raw(math.nan) == 0
    assert all(dc.unit_to_raw(dc.raw_to_unit(k)) == k for k in range(dc.RAW_COMMAND_FULL_SCALE + 1))
    assert dc.raw_to_unit(-100) == 0.0
    cmd = dc.RawCommand.from_unit([0.0, 0.25, 0.5, 1.0])
    assert cmd.to_unit() == pytest.approx([0.0, 0.25, 0.5, 1.0], abs=0.5 / 8191)


@given(st.floats(0, 1), st.floats(0, 1))
def test_unit_to_raw_is_monotone_and_within_half_step(a: float, b: float) -> None:
    lo, hi = sorted((a, b))
    assert dc.unit_to_raw(lo) <= dc.unit_to_raw(hi)
    assert abs(dc.raw_to_unit(dc.unit_to_raw(a)) - a) <= 0.5 / 8191 + 1e-12


# ---------------------------------------------------------------------------------------------
# The reference node over a python-can virtual bus


BUSTYPE_DEPRECATED = pytest.mark.filterwarnings(
    "ignore:The 'bustype' argument is deprecated:DeprecationWarning")


@pytest.fixture
def ref_node() -> Iterator[tuple[ref.node.Node, can.BusABC]]:
    """A dronecan Node (node ID 42) and a python-can bus of ours on the same virtual channel."""
    channel = f"dronecan-xtest-{uuid.uuid4().hex[:8]}"
    driver = PythonCAN(channel, bustype="virtual", bitrate=1_000_000)
    # python-can's virtual bus has no flush_tx_buffer (BusABC raises NotImplementedError),
    # which dronecan's writer thread calls after every send.
    driver._bus.flush_tx_buffer = lambda: None
    # dronecan 1.0.27's PythonCAN.receive(timeout) passes timeout * 1000 (milliseconds) to
    # python-can's recv, which takes seconds: Node.spin(0.05) would block 50 s. Scale it back.
    recv = driver._bus.recv
    driver._bus.recv = lambda timeout=None: recv(None if timeout is None or timeout < 0
                                                 else timeout / 1000.0)
    node = ref.node.Node(driver, node_id=42)
    ours = can.Bus(channel, interface="virtual")
    yield node, ours
    node.close()
    ours.shutdown()


@BUSTYPE_DEPRECATED
def test_reference_node_to_us(ref_node: tuple[ref.node.Node, can.BusABC]) -> None:
    node, bus = ref_node
    status = dc.EscStatus(1, 15.5, 3.0, 305.0, 7000, 33, 2)
    node.broadcast(to_ref(dc.RawCommand((0, 2048, 4096, 8191))), priority=7)
    node.broadcast(to_ref(status), priority=16)
    r = dc.Reassembler()
    got: list[dc.ReceivedTransfer] = []
    deadline = time.monotonic() + 5.0
    wanted = {dc.RawCommand, dc.EscStatus}
    while time.monotonic() < deadline and not wanted <= {type(t.message) for t in got}:
        node.spin(0.01)
        msg = bus.recv(0.05)
        if msg is not None:
            t = r.feed(msg.arbitration_id, msg.data, time.monotonic(),
                       is_extended=msg.is_extended_id)
            if t is not None:
                got.append(t)
    by_type = {type(t.message): t for t in got}
    assert by_type[dc.RawCommand].message == dc.RawCommand((0, 2048, 4096, 8191))
    assert (by_type[dc.RawCommand].priority, by_type[dc.RawCommand].source_node_id) == (7, 42)
    assert by_type[dc.EscStatus].message == status
    assert r.counters.rejected_frames == 0 and r.counters.rejected_transfers == 0


@BUSTYPE_DEPRECATED
def test_us_to_reference_node(ref_node: tuple[ref.node.Node, can.BusABC]) -> None:
    node, bus = ref_node
    received: list[tuple[dc.AnyMessage, int, int]] = []

    def on_message(event: object) -> None:
        e: object = event
        received.append((from_ref(e.message), e.transfer.source_node_id,  # type: ignore[attr-defined]
                         e.transfer.transfer_priority))  # type: ignore[attr-defined]

    for typename in REF_TYPES.values():
        node.add_handler(ref.TYPENAMES[typename], on_message)
    sent: list[dc.AnyMessage] = [dc.RawCommand((8191, 0, -8192, 4000)),
                                 dc.EscStatus(9, 16.0, 1.5, 300.0, -1200, 10, 3),
                                 dc.NodeStatus(55, health=1, mode=0, sub_mode=2,
                                               vendor_specific_status_code=0xBEEF)]
    for tid, msg in enumerate(sent):
        for cid, data in dc.encode_transfer(msg, 16, 10, tid):
            bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=True))
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and len(received) < len(sent):
        node.spin(0.05)
    assert received == [(m, 10, 16) for m in sent]
