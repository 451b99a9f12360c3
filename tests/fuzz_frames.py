"""Seeded generators of hostile MAVLink datagrams for the fuzz tests (no sockets here).

Every generator takes an explicit ``numpy.random.Generator``; the same seed gives the same bytes.
Each datagram comes with its kind, and whether it is malformed (the receiver must count it as
bad) or a valid frame (it must decode it, and refuse it if it is hostile).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import crc16

_HDR = struct.Struct("<BBBBBBBHB")
KNOWN_IDS = sorted(mavlink.mavlink_map)
#: message types the flight controller acts on: random payloads of these are never sent to it
#: (a random COMMAND_LONG could be a legitimate disarm); hostile ones are built field by field.
FC_HANDLED = {
    mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
    mavlink.MAVLINK_MSG_ID_COMMAND_INT,
    mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_PARAM_SET,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
    mavlink.MAVLINK_MSG_ID_PING,
    mavlink.MAVLINK_MSG_ID_MANUAL_CONTROL,  # random sticks in range are real sticks
    mavlink.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
}
HARMLESS_IDS = [i for i in KNOWN_IDS if i not in FC_HANDLED]
UNKNOWN_IDS = [i for i in range(1, 20000) if i not in mavlink.mavlink_map]

MALFORMED_KINDS = (
    "random_bytes",
    "bit_flip",
    "truncated",
    "bad_length",
    "bad_crc",
    "unknown_id",
    "mavlink1_garbage",
    "bytes_between",
)


@dataclass(frozen=True)
class Datagram:
    kind: str
    data: bytes
    malformed: bool  # contains bytes that are not a valid frame (the receiver counts them bad)
    valid_frames: int  # valid frames inside (decoded by the receiver)


def frame(msg_id: int, payload: bytes, sysid: int, compid: int, seq: int,
          crc_extra: int | None = None) -> bytes:
    """A MAVLink 2 frame with a correct CRC (``crc_extra`` for IDs the dialect lacks)."""
    cls = mavlink.mavlink_map.get(msg_id)
    extra = cls.crc_extra if cls is not None else (crc_extra or 0)
    hdr = _HDR.pack(0xFD, len(payload), 0, 0, seq & 255, sysid, compid, msg_id & 0xFFFF,
                    msg_id >> 16)
    crc = crc16(hdr[1:] + payload + bytes([extra]))
    return hdr + payload + struct.pack("<H", crc)


def _identity(rng: np.random.Generator) -> tuple[int, int]:
    """A sender that is neither the FC (1, 1) nor the simulator (1, 51)."""
    sysid = int(rng.integers(2, 255))
    return sysid, int(rng.integers(0, 256))


def random_valid(rng: np.random.Generator, ids: list[int], seq: int) -> bytes:
    """A valid frame of a random known type with random payload bytes (absurd field values:
    random bits make NaNs, infinities and huge integers), from a foreign sender."""
    msg_id = ids[int(rng.integers(0, len(ids)))]
    size = mavlink.mavlink_map[msg_id].unpacker.size
    n = int(rng.integers(1, size + 1))
    payload = rng.bytes(n)
    sysid, compid = _identity(rng)
    return frame(msg_id, payload, sysid, compid, seq)


def _no_magic(b: bytes) -> bytes:
    return b.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x01")


def malformed(rng: np.random.Generator, kind: str, ids: list[int], seq: int) -> Datagram:
    base = random_valid(rng, ids, seq)
    if kind == "random_bytes":
        data = rng.bytes(int(rng.integers(1, 300)))
        if data[0] in (0xFD, 0xFE):
            data = b"\x00" + data
        return Datagram(kind, data, True, 0)
    if kind == "bit_flip":
        b = bytearray(base)
        # 1..3 distinct bits after the magic byte: CRC-16/X.25 detects every such error
        k = int(rng.integers(1, 4))
        for bit in rng.choice(8 * (len(b) - 1), size=k, replace=False).tolist():
            b[1 + bit // 8] ^= 1 << (bit % 8)
        return Datagram(kind, bytes(b), True, 0)
    if kind == "truncated":
        return Datagram(kind, base[: int(rng.integers(1, len(base)))], True, 0)
    if kind == "bad_length":
        b = bytearray(base)
        old = b[1]
        new = int(rng.integers(0, 256))
        b[1] = new if new != old else (old + 1) & 255
        return Datagram(kind, bytes(b), True, 0)
    if kind == "bad_crc":
        b = bytearray(base)
        b[-1 - int(rng.integers(0, 2))] ^= int(rng.integers(1, 256))
        return Datagram(kind, bytes(b), True, 0)
    if kind == "unknown_id":
        msg_id = UNKNOWN_IDS[int(rng.integers(0, len(UNKNOWN_IDS)))]
        sysid, compid = _identity(rng)
        data = frame(msg_id, rng.bytes(int(rng.integers(1, 64))), sysid, compid, seq,
                     crc_extra=int(rng.integers(0, 256)))
        return Datagram(kind, data, True, 0)
    if kind == "mavlink1_garbage":
        n = int(rng.integers(0, 40))
        data = bytes([0xFE, n]) + rng.bytes(n + 6)
        return Datagram(kind, data, True, 0)
    if kind == "bytes_between":
        gap, tail = (_no_magic(rng.bytes(int(rng.integers(1, 20)))) for _ in range(2))
        second = random_valid(rng, ids, seq + 1)
        return Datagram(kind, gap + base + tail + second, True, 2)
    raise ValueError(kind)


_NAN = float("nan")
_INF = float("inf")


def hostile_for_fc(rng: np.random.Generator, seq: int, sysid: int = 1) -> bytes:
    """A valid frame addressed to the FC (system ``sysid``) whose values must be refused:
    non-finite, zero or non-unit quaternions, thrust outside [0, 1], unknown or out-of-range
    parameters, non-finite command parameters, absurd modes; or a command for another system.
    """
    mav = mavlink.MAVLink(None, srcSystem=int(rng.integers(2, 255)), srcComponent=190)
    mav.seq = seq & 255
    choice = int(rng.integers(0, 8))
    bad_q = [
        [_NAN, 0.0, 0.0, 0.0], [_INF, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0], [-_INF, _NAN, 1.0, 0.0],
    ]
    if choice == 0:
        q = bad_q[int(rng.integers(0, len(bad_q)))]
        m = mavlink.MAVLink_set_attitude_target_message(0, sysid, 1, 7, q, 0, 0, 0, 0.5)
    elif choice == 1:
        thrust = [-0.1, 1.5, _NAN, _INF, -_INF, 1e30][int(rng.integers(0, 6))]
        m = mavlink.MAVLink_set_attitude_target_message(0, sysid, 1, 7, [1, 0, 0, 0], 0, 0, 0,
                                                        thrust)
    elif choice == 2:
        rates = [_NAN, _INF, 1e6][int(rng.integers(0, 3))]
        m = mavlink.MAVLink_set_attitude_target_message(0, sysid, 1, 0, [1, 0, 0, 0], rates, 0,
                                                        0, 0.5)
    elif choice == 3:
        name = [b"COM_OF_LOSS_T", b"COM_TEL_LOSS_T", b"NO_SUCH_PARAM", b"\xff\xfe\x00x",
                b"MPC_THR_TILT"][int(rng.integers(0, 5))]
        value = [_NAN, _INF, -_INF, 1e30, -1e30][int(rng.integers(0, 5))]
        m = mavlink.MAVLink_param_set_message(sysid, 1, name, value,
                                              mavlink.MAV_PARAM_TYPE_REAL32)
    elif choice == 4:
        # ARM/DISARM with a non-finite or meaningless param1, mode with absurd numbers
        cmd = [mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE,
               mavlink.MAV_CMD_SET_MESSAGE_INTERVAL][int(rng.integers(0, 3))]
        p = [_NAN, _INF, 1e30, -1e30, 7.5][int(rng.integers(0, 5))]
        m = mavlink.MAVLink_command_long_message(sysid, 1, cmd, 0, p, p, p, p, p, p, p)
    elif choice == 5:
        # a real disarm, a real mode change: but for another system
        other = (sysid % 254) + 2
        cmd, p1, p2 = [(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0),
                       (mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0)][int(rng.integers(0, 2))]
        m = mavlink.MAVLink_command_long_message(other, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
    elif choice == 6:
        m = mavlink.MAVLink_param_request_read_message(sysid, 1, b"NOPE",
                                                       int(rng.integers(1000, 30000)))
    else:
        m = mavlink.MAVLink_command_long_message(sysid, 1, int(rng.integers(40000, 65535)), 0,
                                                 _NAN, 0, 0, 0, 0, 0, 0)
    data: bytes = m.pack(mav)
    return data


def datagrams(rng: np.random.Generator, n: int, for_fc: bool) -> Iterator[Datagram]:
    """``n`` datagrams: about 70 % malformed (all kinds evenly), 15 % valid frames with random
    payloads (absurd values) from foreign senders, 15 % hostile valid frames addressed to the FC
    (for the simulator port: more foreign valid frames instead)."""
    ids = HARMLESS_IDS if for_fc else KNOWN_IDS
    for i in range(n):
        u = rng.random()
        seq = i & 255
        if u < 0.70:
            kind = MALFORMED_KINDS[int(rng.integers(0, len(MALFORMED_KINDS)))]
            yield malformed(rng, kind, ids, seq)
        elif u < 0.85 or not for_fc:
            yield Datagram("random_payload", random_valid(rng, ids, seq), False, 1)
        else:
            yield Datagram("hostile_values", hostile_for_fc(rng, seq), False, 1)


def is_finite_unit(q: tuple[float, float, float, float]) -> bool:
    return all(math.isfinite(c) for c in q) and abs(math.sqrt(sum(c * c for c in q)) - 1) < 1e-3
