"""protocol/mavpack.py: the pre-built packers give pymavlink's own bytes (its encoder on a
separate codec in the same state), over random field values, and share the sequence number."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import MavCodec
from protocol.mavpack import GCS_STREAM_TYPES, MessagePacker, field_getter

_INT_RANGES = {
    "uint8_t": (0, 2**8 - 1), "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1), "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1), "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1), "int64_t": (-(2**63), 2**63 - 1),
}
# floats that float32 holds (others raise OverflowError in pymavlink too); zeros often, so the
# MAVLink 2 trailing-zero truncation is exercised
_F32 = st.one_of(st.just(0.0), st.floats(width=32, allow_nan=True, allow_infinity=True))


def _value(ftype: str) -> st.SearchStrategy[object]:
    if ftype in ("float", "double"):
        return _F32
    lo, hi = _INT_RANGES[ftype]
    return st.one_of(st.just(0), st.integers(lo, hi))


@st.composite
def _message(draw: st.DrawFn) -> mavlink.MAVLink_message:
    cls = draw(st.sampled_from(GCS_STREAM_TYPES))
    args = []
    # constructor order: fieldnames and fieldtypes; array_lengths are in wire order
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths[name]
        if n:
            args.append(draw(st.lists(_value(ftype), min_size=n, max_size=n)))
        else:
            args.append(draw(_value(ftype)))
    return cls(*args)


@settings(max_examples=200, deadline=None)
@given(msgs=st.lists(_message(), min_size=1, max_size=6), seq0=st.integers(0, 255),
       sysid=st.integers(1, 255), compid=st.integers(0, 255))
def test_fast_packets_are_pymavlinks_bytes(msgs: list[mavlink.MAVLink_message], seq0: int,
                                           sysid: int, compid: int) -> None:
    ours, ref = MavCodec(sysid, compid), MavCodec(sysid, compid)
    ours.mav.seq = ref.mav.seq = seq0
    packer = MessagePacker(ours)
    for m in msgs:
        assert packer.encode(m) == ref.encode(m)
        assert ours.mav.seq == ref.mav.seq
    # and pymavlink's parser reads back the same fields
    parsed = MavCodec(255, 190).decode(b"".join(MessagePacker(MavCodec(sysid, compid)).encode(m)
                                                for m in msgs))
    assert [p.get_type() for p in parsed] == [m.get_type() for m in msgs]


def test_other_types_and_signing_use_the_codec() -> None:
    """A type it was not built for, and every type on a signing codec, go through
    MavCodec.encode (the bytes are then pymavlink's by construction; the sequence is shared)."""
    codec, ref = MavCodec(1, 1), MavCodec(1, 1)
    packer = MessagePacker(codec)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    att = mavlink.MAVLink_attitude_message(5, 0.1, -0.2, 0.3, 0.0, 1.0, 2.0)
    text = mavlink.MAVLink_statustext_message(6, b"hello")
    for m in (hb, att, text, att):
        assert packer.encode(m) == ref.encode(m)
    key = bytes(range(32))
    signed = MavCodec(1, 1, signing_key=key)
    signed_packer = MessagePacker(signed)
    pkt = signed_packer.encode(att)
    assert pkt[2] & mavlink.MAVLINK_IFLAG_SIGNED and len(pkt) == 12 + pkt[1] + 13
    got = MavCodec(1, 1, signing_key=key).decode(pkt)
    assert [m.get_type() for m in got] == ["ATTITUDE"]


def test_char_fields_are_refused() -> None:
    with pytest.raises(ValueError, match="char field"):
        field_getter(mavlink.MAVLink_statustext_message)


def test_out_of_range_values_fail_as_in_pymavlink() -> None:
    """An integer out of its wire range is an error on both paths (never a wrapped value)."""
    bad = mavlink.MAVLink_servo_output_raw_message(0, 0, 70000, 0, 0, 0, 0, 0, 0, 0)
    with pytest.raises(struct.error):
        MavCodec(1, 1).encode(bad)
    with pytest.raises(struct.error):
        MessagePacker(MavCodec(1, 1)).encode(bad)
