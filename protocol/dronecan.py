"""DroneCAN (UAVCAN v0) broadcast transfers on classic CAN: pure codecs, no bus, no socket.

What is here:

- CAN ID (29-bit, extended) of a message (broadcast) transfer: priority bits 28-24, data type ID
  bits 23-8, service bit 7 (= 0 for messages), source node ID bits 6-0. Service frames and
  anonymous frames (source node 0) are recognised only to be rejected.
- Tail byte (last data byte of every frame): start of transfer (bit 7), end of transfer (bit 6),
  toggle (bit 5, 0 in the first frame, alternating), transfer ID (bits 4-0).
- Multi-frame transfers (payload > 7 bytes): the first frame starts with the transfer CRC,
  CRC-16-CCITT-FALSE (poly 0x1021, no reflection, no xor-out), little-endian, computed over the
  data type signature (8 bytes little-endian, starting from 0xFFFF) and then the payload.
- DSDL bit layout: fields are packed most-significant-bit first into the byte stream; a field
  wider than 8 bits is written in little-endian byte order (lowest 8 bits first, the remaining
  top bits last). The last array of a message uses tail-array optimisation (no length prefix)
  when its element is at least 8 bits wide.
- Messages: :class:`RawCommand` (uavcan.equipment.esc.RawCommand, 1030), :class:`EscStatus`
  (uavcan.equipment.esc.Status, 1034), :class:`NodeStatus` (uavcan.protocol.NodeStatus, 341),
  frozen dataclasses with ``encode() -> bytes`` and ``decode(bytes)``.
- :func:`encode_transfer`: message -> list of ``(can_id, data)`` frames.
- :class:`Reassembler`: feed frames, get complete decoded transfers back; bad frames are counted
  (:class:`RxCounters`), never raised.
- :func:`unit_to_raw` / :func:`raw_to_unit`: motor command 0..1 <-> RawCommand 0..8191.

Signatures and data type IDs were taken from the ``dronecan`` package's DSDL (the reference
implementation) and are cross-checked against it in ``tests/test_dronecan.py``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

__all__ = [
    "CRC16_INITIAL",
    "DEFAULT_PRIORITY",
    "KNOWN_MESSAGES",
    "RAW_COMMAND_MAX",
    "RAW_COMMAND_MIN",
    "RAW_COMMAND_FULL_SCALE",
    "CanId",
    "DecodeError",
    "EscStatus",
    "Frame",
    "Message",
    "NodeStatus",
    "RawCommand",
    "Reassembler",
    "ReceivedTransfer",
    "RxCounters",
    "Tail",
    "crc16_ccitt",
    "encode_transfer",
    "make_can_id",
    "make_tail",
    "next_transfer_id",
    "parse_can_id",
    "parse_tail",
    "raw_to_unit",
    "signature_crc",
    "transfer_crc",
    "unit_to_raw",
]

Frame = tuple[int, bytes]
"""One CAN frame as ``(29-bit arbitration ID, data bytes)``."""

CRC16_INITIAL = 0xFFFF
DEFAULT_PRIORITY = 16
"""Priority used when the caller does not choose one (0 highest, 31 lowest; 16 is "medium")."""

PRIORITY_MAX = 31
NODE_ID_MAX = 127
TRANSFER_ID_MASK = 0x1F
CAN_EXT_ID_MASK = 0x1FFFFFFF
CLASSIC_CAN_MAX_DATA = 8
_FRAME_PAYLOAD = CLASSIC_CAN_MAX_DATA - 1  # payload bytes per frame (one byte is the tail)

RAW_COMMAND_MIN = -8192
RAW_COMMAND_MAX = 8191
RAW_COMMAND_FULL_SCALE = 8191
"""RawCommand value that means full throttle (``int14`` maximum)."""


class DecodeError(ValueError):
    """A payload does not decode as the given message type (wrong length or layout)."""


# --------------------------------------------------------------------------------------------
# CAN ID and tail byte


@dataclass(frozen=True, slots=True)
class CanId:
    """Fields of a message-transfer CAN ID."""

    priority: int  # 0 (highest) .. 31
    data_type_id: int  # 0 .. 65535
    source_node_id: int  # 1 .. 127


def make_can_id(priority: int, data_type_id: int, source_node_id: int) -> int:
    """29-bit CAN ID of a message (broadcast) transfer.

    Raises ValueError for priority outside 0..31, data type ID outside 0..65535 or a source node
    outside 1..127 (node 0 would make an anonymous frame, which has a different layout).
    """
    if not 0 <= priority <= PRIORITY_MAX:
        raise ValueError(f"priority {priority} outside 0..{PRIORITY_MAX}")
    if not 0 <= data_type_id <= 0xFFFF:
        raise ValueError(f"data type ID {data_type_id} outside 0..65535")
    if not 1 <= source_node_id <= NODE_ID_MAX:
        raise ValueError(f"source node ID {source_node_id} outside 1..{NODE_ID_MAX}")
    return (priority << 24) | (data_type_id << 8) | source_node_id


def parse_can_id(can_id: int) -> CanId | None:
    """Fields of a message-transfer CAN ID, or None for a service or anonymous frame."""
    can_id &= CAN_EXT_ID_MASK
    if can_id & 0x80:
        return None  # service transfer
    source = can_id & 0x7F
    if source == 0:
        return None  # anonymous message: 14-bit discriminator + 2-bit type ID, not handled here
    return CanId(priority=(can_id >> 24) & 0x1F, data_type_id=(can_id >> 8) & 0xFFFF,
                 source_node_id=source)


@dataclass(frozen=True, slots=True)
class Tail:
    """Fields of the tail byte (the last data byte of every frame)."""

    start: bool
    end: bool
    toggle: bool
    transfer_id: int  # 0..31


def make_tail(start: bool, end: bool, toggle: bool, transfer_id: int) -> int:
    """Tail byte: start (bit 7), end (bit 6), toggle (bit 5), transfer ID (bits 4-0)."""
    if not 0 <= transfer_id <= TRANSFER_ID_MASK:
        raise ValueError(f"transfer ID {transfer_id} outside 0..31")
    return (0x80 if start else 0) | (0x40 if end else 0) | (0x20 if toggle else 0) | transfer_id


def parse_tail(tail: int) -> Tail:
    """Fields of a tail byte."""
    return Tail(start=bool(tail & 0x80), end=bool(tail & 0x40), toggle=bool(tail & 0x20),
                transfer_id=tail & TRANSFER_ID_MASK)


def next_transfer_id(transfer_id: int) -> int:
    """The transfer ID after ``transfer_id`` (5 bits, wraps 31 -> 0)."""
    return (transfer_id + 1) & TRANSFER_ID_MASK


# --------------------------------------------------------------------------------------------
# CRC


def _crc16_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC16_TABLE = _crc16_table()


def crc16_ccitt(data: bytes | bytearray, initial: int = CRC16_INITIAL) -> int:
    """CRC-16-CCITT-FALSE (poly 0x1021, MSB first, no xor-out); ``b"123456789"`` -> 0x29B1."""
    crc = initial
    table = _CRC16_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[((crc >> 8) ^ byte) & 0xFF]
    return crc


def signature_crc(signature: int) -> int:
    """CRC over the 64-bit data type signature (little-endian): the seed of a transfer CRC."""
    return crc16_ccitt(struct.pack("<Q", signature))


def transfer_crc(signature: int, payload: bytes | bytearray) -> int:
    """Transfer CRC of a multi-frame transfer: seeded by the signature, then over the payload."""
    return crc16_ccitt(payload, signature_crc(signature))


# --------------------------------------------------------------------------------------------
# DSDL bit stream


class _BitWriter:
    """MSB-first bit stream; multi-byte fields little-endian, as DSDL (UAVCAN v0) lays them out."""

    __slots__ = ("_acc", "_nbits")

    def __init__(self) -> None:
        self._acc = 0
        self._nbits = 0

    def uint(self, value: int, bitlen: int) -> None:
        value &= (1 << bitlen) - 1
        acc = self._acc
        remaining = bitlen
        while remaining > 0:
            n = 8 if remaining >= 8 else remaining
            acc = (acc << n) | (value & ((1 << n) - 1))
            value >>= 8
            remaining -= n
        self._acc = acc
        self._nbits += bitlen

    def to_bytes(self) -> bytes:
        pad = (-self._nbits) % 8
        nbytes = (self._nbits + pad) // 8
        return (self._acc << pad).to_bytes(nbytes, "big")


class _BitReader:
    __slots__ = ("_value", "_nbits", "_pos")

    def __init__(self, data: bytes) -> None:
        self._value = int.from_bytes(data, "big")
        self._nbits = 8 * len(data)
        self._pos = 0

    @property
    def remaining(self) -> int:
        return self._nbits - self._pos

    def _take(self, n: int) -> int:
        shift = self._nbits - self._pos - n
        self._pos += n
        return (self._value >> shift) & ((1 << n) - 1)

    def uint(self, bitlen: int) -> int:
        if bitlen > self.remaining:
            raise DecodeError(f"payload too short: need {bitlen} more bits, have {self.remaining}")
        value = 0
        shift = 0
        remaining = bitlen
        while remaining > 0:
            n = 8 if remaining >= 8 else remaining
            value |= self._take(n) << shift
            shift += 8
            remaining -= n
        return value

    def int(self, bitlen: int) -> int:
        value = self.uint(bitlen)
        if value >= 1 << (bitlen - 1):
            value -= 1 << bitlen
        return value


_F16_MAX = 65504.0


def _f16_bits(value: float) -> int:
    """IEEE half-precision bits with DSDL's saturated cast (finite and infinite values clamp to
    +-65504, as the reference implementation does; NaN stays NaN)."""
    if not math.isnan(value):
        value = min(max(value, -_F16_MAX), _F16_MAX)
    bits: int = struct.unpack("<H", struct.pack("<e", value))[0]
    return bits


def _f16_value(bits: int) -> float:
    value: float = struct.unpack("<e", struct.pack("<H", bits))[0]
    return value


def _check_uint(name: str, value: int, bitlen: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if not 0 <= value < (1 << bitlen):
        raise ValueError(f"{name} = {value} outside uint{bitlen} range 0..{(1 << bitlen) - 1}")


def _check_int(name: str, value: int, bitlen: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    lo, hi = -(1 << (bitlen - 1)), (1 << (bitlen - 1)) - 1
    if not lo <= value <= hi:
        raise ValueError(f"{name} = {value} outside int{bitlen} range {lo}..{hi}")


# --------------------------------------------------------------------------------------------
# Messages


class Message(Protocol):
    """What every message class here provides."""

    NAME: ClassVar[str]
    DATA_TYPE_ID: ClassVar[int]
    SIGNATURE: ClassVar[int]
    MAX_PAYLOAD: ClassVar[int]

    def encode(self) -> bytes: ...


@dataclass(frozen=True, slots=True)
class RawCommand:
    """uavcan.equipment.esc.RawCommand: ``int14[<=20] cmd``.

    ``cmd[i]`` drives the ESC with index ``i``: -8192..8191, 8191 full throttle, 0 stop, negative
    reverse (where the ESC allows it). Four commands are 56 bits, 7 bytes: one frame.
    Raises ValueError/TypeError on construction for out-of-range values or more than 20.
    """

    NAME: ClassVar[str] = "uavcan.equipment.esc.RawCommand"
    DATA_TYPE_ID: ClassVar[int] = 1030
    SIGNATURE: ClassVar[int] = 0x217F5C87D7EC951D
    MAX_LENGTH: ClassVar[int] = 20
    MAX_PAYLOAD: ClassVar[int] = (14 * 20 + 7) // 8

    cmd: tuple[int, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.cmd, tuple):
            object.__setattr__(self, "cmd", tuple(self.cmd))
        if len(self.cmd) > self.MAX_LENGTH:
            raise ValueError(f"RawCommand holds at most {self.MAX_LENGTH} commands")
        for i, c in enumerate(self.cmd):
            _check_int(f"cmd[{i}]", c, 14)

    @classmethod
    def from_unit(cls, commands: Iterable[float]) -> RawCommand:
        """From motor commands in 0..1 (clamped, NaN -> 0), see :func:`unit_to_raw`."""
        return cls(tuple(unit_to_raw(u) for u in commands))

    def to_unit(self) -> tuple[float, ...]:
        """Motor commands in 0..1 (negative, i.e. reverse, reads as 0), see :func:`raw_to_unit`."""
        return tuple(raw_to_unit(c) for c in self.cmd)

    def encode(self) -> bytes:
        w = _BitWriter()
        for c in self.cmd:  # tail-array optimisation: no length prefix
            w.uint(c, 14)
        return w.to_bytes()

    @classmethod
    def decode(cls, payload: bytes) -> RawCommand:
        """Raises DecodeError when the length is not that of a whole number of commands."""
        if len(payload) == 7:  # four commands, the usual case: the same values, unrolled
            acc = int.from_bytes(payload, "big")
            # each int14 is its low 8 bits, then its top 6 bits (see RawCommand.encode)
            a = ((acc >> 34) & 0x3F00) | ((acc >> 48) & 0xFF)
            b = ((acc >> 20) & 0x3F00) | ((acc >> 34) & 0xFF)
            c = ((acc >> 6) & 0x3F00) | ((acc >> 20) & 0xFF)
            d = ((acc << 8) & 0x3F00) | ((acc >> 6) & 0xFF)
            msg = object.__new__(cls)
            object.__setattr__(msg, "cmd", (  # in range by construction
                a - 0x4000 if a & 0x2000 else a, b - 0x4000 if b & 0x2000 else b,
                c - 0x4000 if c & 0x2000 else c, d - 0x4000 if d & 0x2000 else d))
            return msg
        r = _BitReader(payload)
        cmds = []
        while r.remaining >= 14:
            cmds.append(r.int(14))
        if r.remaining >= 8 or len(cmds) > cls.MAX_LENGTH:
            raise DecodeError(f"RawCommand payload of {len(payload)} bytes is malformed")
        return cls(tuple(cmds))


@dataclass(frozen=True, slots=True)
class EscStatus:
    """uavcan.equipment.esc.Status: 110 bits, 14 bytes, a 3-frame transfer.

    Units as on the wire: ``voltage`` V, ``current`` A (negative when braking regeneratively),
    ``temperature`` K (float16, so about 3 significant digits), ``rpm`` rev/min (int18, signed;
    negative when spinning in reverse), ``power_rating_pct`` percent of max power (0..127),
    ``esc_index`` 0..31 (index into RawCommand.cmd), ``error_count`` (uint32).
    Raises ValueError/TypeError on construction for integers out of their range.
    """

    NAME: ClassVar[str] = "uavcan.equipment.esc.Status"
    DATA_TYPE_ID: ClassVar[int] = 1034
    SIGNATURE: ClassVar[int] = 0xA9AF28AEA2FBB254
    MAX_PAYLOAD: ClassVar[int] = 14

    error_count: int
    voltage: float
    current: float
    temperature: float
    rpm: int
    power_rating_pct: int
    esc_index: int

    def __post_init__(self) -> None:
        _check_uint("error_count", self.error_count, 32)
        _check_int("rpm", self.rpm, 18)
        _check_uint("power_rating_pct", self.power_rating_pct, 7)
        _check_uint("esc_index", self.esc_index, 5)

    @classmethod
    def saturated(cls, *, rpm: float, voltage: float = 0.0, current: float = 0.0,
                  temperature: float = 0.0, power_rating_pct: float = 0.0, esc_index: int = 0,
                  error_count: int = 0) -> EscStatus:
        """From simulated (float) values: ``rpm`` and ``power_rating_pct`` rounded, and every
        integer clamped to its wire range (DSDL's saturated cast); NaN integers read as 0."""
        def sat(x: float, lo: int, hi: int) -> int:
            return 0 if math.isnan(x) else round(min(max(x, lo), hi))

        return cls(error_count=sat(error_count, 0, 2**32 - 1), voltage=voltage, current=current,
                   temperature=temperature, rpm=sat(rpm, -(2**17), 2**17 - 1),
                   power_rating_pct=sat(power_rating_pct, 0, 127),
                   esc_index=sat(esc_index, 0, 31))

    def encode(self) -> bytes:
        w = _BitWriter()
        w.uint(self.error_count, 32)
        w.uint(_f16_bits(self.voltage), 16)
        w.uint(_f16_bits(self.current), 16)
        w.uint(_f16_bits(self.temperature), 16)
        w.uint(self.rpm, 18)
        w.uint(self.power_rating_pct, 7)
        w.uint(self.esc_index, 5)
        return w.to_bytes()

    @classmethod
    def decode(cls, payload: bytes) -> EscStatus:
        """Raises DecodeError when the payload is not 14 bytes."""
        if len(payload) != cls.MAX_PAYLOAD:
            raise DecodeError(f"esc.Status payload is {len(payload)} bytes, expected 14")
        r = _BitReader(payload)
        return cls(
            error_count=r.uint(32),
            voltage=_f16_value(r.uint(16)),
            current=_f16_value(r.uint(16)),
            temperature=_f16_value(r.uint(16)),
            rpm=r.int(18),
            power_rating_pct=r.uint(7),
            esc_index=r.uint(5),
        )


@dataclass(frozen=True, slots=True)
class NodeStatus:
    """uavcan.protocol.NodeStatus: 56 bits, 7 bytes, one frame; every node sends it at 1 Hz and
    is considered offline after :attr:`OFFLINE_TIMEOUT_S` without it.

    ``uptime_sec`` s (uint32), ``health`` (HEALTH_*), ``mode`` (MODE_*), ``sub_mode`` (0..7),
    ``vendor_specific_status_code`` (uint16). Raises ValueError/TypeError for out-of-range ints.
    """

    NAME: ClassVar[str] = "uavcan.protocol.NodeStatus"
    DATA_TYPE_ID: ClassVar[int] = 341
    SIGNATURE: ClassVar[int] = 0x0F0868D0C1A7C6F1
    MAX_PAYLOAD: ClassVar[int] = 7

    HEALTH_OK: ClassVar[int] = 0
    HEALTH_WARNING: ClassVar[int] = 1
    HEALTH_ERROR: ClassVar[int] = 2
    HEALTH_CRITICAL: ClassVar[int] = 3
    MODE_OPERATIONAL: ClassVar[int] = 0
    MODE_INITIALIZATION: ClassVar[int] = 1
    MODE_MAINTENANCE: ClassVar[int] = 2
    MODE_SOFTWARE_UPDATE: ClassVar[int] = 3
    MODE_OFFLINE: ClassVar[int] = 7
    MAX_BROADCASTING_PERIOD_S: ClassVar[float] = 1.0
    MIN_BROADCASTING_PERIOD_S: ClassVar[float] = 0.002
    OFFLINE_TIMEOUT_S: ClassVar[float] = 3.0

    uptime_sec: int
    health: int = 0
    mode: int = 0
    sub_mode: int = 0
    vendor_specific_status_code: int = 0

    def __post_init__(self) -> None:
        _check_uint("uptime_sec", self.uptime_sec, 32)
        _check_uint("health", self.health, 2)
        _check_uint("mode", self.mode, 3)
        _check_uint("sub_mode", self.sub_mode, 3)
        _check_uint("vendor_specific_status_code", self.vendor_specific_status_code, 16)

    def encode(self) -> bytes:
        w = _BitWriter()
        w.uint(self.uptime_sec, 32)
        w.uint(self.health, 2)
        w.uint(self.mode, 3)
        w.uint(self.sub_mode, 3)
        w.uint(self.vendor_specific_status_code, 16)
        return w.to_bytes()

    @classmethod
    def decode(cls, payload: bytes) -> NodeStatus:
        """Raises DecodeError when the payload is not 7 bytes."""
        if len(payload) != cls.MAX_PAYLOAD:
            raise DecodeError(f"NodeStatus payload is {len(payload)} bytes, expected 7")
        r = _BitReader(payload)
        return cls(uptime_sec=r.uint(32), health=r.uint(2), mode=r.uint(3), sub_mode=r.uint(3),
                   vendor_specific_status_code=r.uint(16))


AnyMessage = RawCommand | EscStatus | NodeStatus

KNOWN_MESSAGES: Mapping[int, type[RawCommand] | type[EscStatus] | type[NodeStatus]] = {
    cls.DATA_TYPE_ID: cls for cls in (RawCommand, EscStatus, NodeStatus)
}
"""Message classes by data type ID: what :class:`Reassembler` accepts by default."""


# --------------------------------------------------------------------------------------------
# Conversion


def unit_to_raw(u: float) -> int:
    """Motor command in 0..1 -> RawCommand value 0..8191 (rounded; clamped; NaN -> 0)."""
    if math.isnan(u):
        return 0
    return round(min(max(u, 0.0), 1.0) * RAW_COMMAND_FULL_SCALE)


def raw_to_unit(raw: int) -> float:
    """RawCommand value -> motor command in 0..1 (negative values, i.e. reverse, read as 0)."""
    return min(max(raw, 0), RAW_COMMAND_FULL_SCALE) / RAW_COMMAND_FULL_SCALE


# --------------------------------------------------------------------------------------------
# Transfers


def encode_transfer(message: AnyMessage, priority: int, source_node_id: int,
                    transfer_id: int) -> list[Frame]:
    """Frames of one broadcast transfer of ``message``, in sending order.

    A payload of up to 7 bytes is one frame; a longer one is split 7 bytes a frame after the
    little-endian transfer CRC. Raises ValueError for a priority, node ID or transfer ID out of
    range (0..31, 1..127, 0..31).
    """
    can_id = make_can_id(priority, message.DATA_TYPE_ID, source_node_id)
    if not 0 <= transfer_id <= TRANSFER_ID_MASK:
        raise ValueError(f"transfer ID {transfer_id} outside 0..31")
    payload = message.encode()
    if len(payload) <= _FRAME_PAYLOAD:
        return [(can_id, payload + bytes((0xC0 | transfer_id,)))]
    crc = transfer_crc(message.SIGNATURE, payload)
    stream = bytes((crc & 0xFF, crc >> 8)) + payload
    frames: list[Frame] = []
    toggle = False
    for offset in range(0, len(stream), _FRAME_PAYLOAD):
        chunk = stream[offset:offset + _FRAME_PAYLOAD]
        tail = make_tail(offset == 0, offset + _FRAME_PAYLOAD >= len(stream), toggle, transfer_id)
        frames.append((can_id, chunk + bytes((tail,))))
        toggle = not toggle
    return frames


@dataclass(frozen=True, slots=True)
class ReceivedTransfer:
    """A complete, decoded broadcast transfer. ``timestamp`` is that of its first frame, in the
    caller's time base (whatever was fed to :meth:`Reassembler.feed`)."""

    message: AnyMessage
    priority: int
    source_node_id: int
    transfer_id: int
    timestamp: float


@dataclass(frozen=True, slots=True)
class RxCounters:
    """Frame and transfer counts of a :class:`Reassembler` (a snapshot).

    ``frames`` counts every frame fed; each rejected frame is counted in exactly one reason:
    ``not_data`` (remote/error frame), ``not_extended`` (11-bit ID), ``service`` (service
    transfer), ``anonymous`` (source node 0), ``own`` (sent by the local node), ``unknown_type``
    (data type not accepted: a foreign ID), ``bad_length`` (no data, more than 8 bytes, or a
    non-last frame shorter than 8 bytes, or more payload than the type can hold),
    ``toggle_errors``, ``transfer_id_errors`` (a continuation frame of another transfer ID, or a
    repeat of the previous transfer ID), ``missed_start`` (a continuation frame with no transfer
    in progress). Transfers that reached their last frame and failed count in ``bad_crc`` or
    ``bad_payload`` (would not decode); ``timeouts`` counts transfers abandoned before their last
    frame (timed out or superseded by a new start).
    """

    frames: int = 0
    transfers: int = 0
    not_data: int = 0
    not_extended: int = 0
    service: int = 0
    anonymous: int = 0
    own: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    toggle_errors: int = 0
    transfer_id_errors: int = 0
    missed_start: int = 0
    bad_crc: int = 0
    bad_payload: int = 0
    timeouts: int = 0

    @property
    def rejected_frames(self) -> int:
        """Frames dropped for one of the per-frame reasons."""
        return (self.not_data + self.not_extended + self.service + self.anonymous + self.own
                + self.unknown_type + self.bad_length + self.toggle_errors
                + self.transfer_id_errors + self.missed_start)

    @property
    def rejected_transfers(self) -> int:
        """Transfers lost: bad CRC, payload that would not decode, or abandoned."""
        return self.bad_crc + self.bad_payload + self.timeouts

    @property
    def malformed(self) -> int:
        """Frames and transfers that break DroneCAN's transport rules (what a ground station
        should see as communication errors): bad length, toggle, transfer ID or missing start
        frames, and lost transfers. Frames that are merely not ours (11-bit IDs, remote frames,
        services, anonymous, our own echo, other data types) are legitimate traffic on a shared
        bus and are not counted here."""
        return (self.bad_length + self.toggle_errors + self.transfer_id_errors
                + self.missed_start + self.rejected_transfers)


@dataclass(slots=True)
class _Session:
    transfer_id: int
    toggle: bool
    first_timestamp: float
    last_timestamp: float
    priority: int
    buffer: bytearray = field(default_factory=bytearray)


_COUNTER_NAMES = tuple(RxCounters.__dataclass_fields__)


class Reassembler:
    """Reassembles and decodes broadcast transfers; stateful, pure (no clock, no I/O).

    One session per (data type ID, source node). ``transfer_timeout_s`` (in the time base of
    the timestamps fed) abandons a transfer whose next frame does not come in time and bounds
    the window in which a repeat of the previous transfer ID is treated as a duplicate.
    ``local_node_id``: frames from this node (our own, echoed back by a bus) are dropped and
    counted as ``own``. ``accept``: message classes by data type ID (default
    :data:`KNOWN_MESSAGES`); other data types count as ``unknown_type``.

    :meth:`feed` never raises for bad input; it counts it (see :class:`RxCounters`).
    """

    def __init__(self, accept: Mapping[int, type[RawCommand] | type[EscStatus] | type[NodeStatus]]
                 | None = None, *, local_node_id: int | None = None,
                 transfer_timeout_s: float = 1.0) -> None:
        self._accept = dict(KNOWN_MESSAGES if accept is None else accept)
        self._local = local_node_id
        self._timeout = transfer_timeout_s
        self._sessions: dict[tuple[int, int], _Session] = {}
        self._last_done: dict[tuple[int, int], tuple[int, float]] = {}
        self._count = dict.fromkeys(_COUNTER_NAMES, 0)

    @property
    def counters(self) -> RxCounters:
        return RxCounters(**self._count)

    def _reject(self, reason: str) -> None:
        self._count[reason] += 1

    def feed(self, can_id: int, data: bytes | bytearray | Sequence[int], timestamp: float, *,
             is_extended: bool = True, is_data_frame: bool = True) -> ReceivedTransfer | None:
        """Take one received frame; return the transfer it completes, if any.

        ``timestamp`` in seconds, any monotonic time base. ``is_data_frame=False`` for remote
        or error frames (they are counted and dropped).
        """
        count = self._count
        count["frames"] += 1
        if not is_data_frame:
            self._reject("not_data")
            return None
        if not is_extended:
            self._reject("not_extended")
            return None
        data = bytes(data)
        if can_id & 0x80:
            self._reject("service")
            return None
        source = can_id & 0x7F
        if source == 0:
            self._reject("anonymous")
            return None
        if source == self._local:
            self._reject("own")
            return None
        dtid = (can_id >> 8) & 0xFFFF
        cls = self._accept.get(dtid)
        if cls is None:
            self._reject("unknown_type")
            return None
        if not 1 <= len(data) <= CLASSIC_CAN_MAX_DATA:
            self._reject("bad_length")
            return None
        tail = data[-1]
        start, end, toggle, tid = bool(tail & 0x80), bool(tail & 0x40), bool(tail & 0x20), tail & 31
        key = (dtid, source)
        session = self._sessions.get(key)
        if session is not None and timestamp - session.last_timestamp > self._timeout:
            del self._sessions[key]
            count["timeouts"] += 1
            session = None
        priority = (can_id >> 24) & 0x1F

        if start:
            if toggle:
                self._reject("toggle_errors")
                return None
            last = self._last_done.get(key)
            if last is not None and last[0] == tid and timestamp - last[1] <= self._timeout:
                self._reject("transfer_id_errors")  # a repeat of the transfer just received
                return None
            if session is not None:
                del self._sessions[key]
                count["timeouts"] += 1  # superseded before its last frame
                session = None
            if end:  # single-frame transfer
                return self._finish(key, cls, data[:-1], priority, source, tid, timestamp,
                                    timestamp, multi=False)
            if len(data) != CLASSIC_CAN_MAX_DATA:
                self._reject("bad_length")
                return None
            self._sessions[key] = _Session(tid, True, timestamp, timestamp, priority,
                                           bytearray(data[:-1]))
            return None

        if session is None:
            self._reject("missed_start")
            return None
        if tid != session.transfer_id:
            self._reject("transfer_id_errors")
            return None
        if toggle != session.toggle:
            self._reject("toggle_errors")
            return None
        if not end and len(data) != CLASSIC_CAN_MAX_DATA:
            del self._sessions[key]
            self._reject("bad_length")
            return None
        session.buffer += data[:-1]
        session.toggle = not session.toggle
        session.last_timestamp = timestamp
        if len(session.buffer) > cls.MAX_PAYLOAD + 2:
            del self._sessions[key]
            self._reject("bad_length")
            return None
        if not end:
            return None
        del self._sessions[key]
        return self._finish(key, cls, bytes(session.buffer), session.priority, source, tid,
                            session.first_timestamp, timestamp, multi=True)

    def _finish(self, key: tuple[int, int],
                cls: type[RawCommand] | type[EscStatus] | type[NodeStatus], stream: bytes,
                priority: int, source: int, tid: int, first_ts: float, last_ts: float, *,
                multi: bool) -> ReceivedTransfer | None:
        if multi:
            if len(stream) < 2:
                self._count["bad_crc"] += 1
                return None
            payload = stream[2:]
            if stream[0] | (stream[1] << 8) != transfer_crc(cls.SIGNATURE, payload):
                self._count["bad_crc"] += 1
                return None
        else:
            payload = stream
        try:
            message = cls.decode(payload)
        except (DecodeError, ValueError):
            self._count["bad_payload"] += 1
            return None
        self._last_done[key] = (tid, last_ts)
        self._count["transfers"] += 1
        return ReceivedTransfer(message=message, priority=priority, source_node_id=source,
                                transfer_id=tid, timestamp=first_ts)
