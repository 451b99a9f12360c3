"""Pre-built MAVLink 2 packers for message objects of a few types (the flight controller's
50 Hz ground-station streams), byte-identical to pymavlink's ``msg.pack(mav)`` followed by
:meth:`protocol.mavlink.MavCodec.encode`'s sequence increment.

pymavlink's generic path builds a ``MAVLink_header`` object, a bytearray and an ``x25crc``
object per packet (about 8 us here); :class:`protocol.mavlink.FastPacker` does the same work
from a fixed header, one ``struct`` pack of the payload and the CRC with the message's
``crc_extra`` (about 2 us). :class:`MessagePacker` puts a message object's fields through
it, in the dialect's wire order (``ordered_fieldnames``, arrays element by element, exactly the
arguments pymavlink's own ``pack`` gives its ``struct``), for the types it was built for;
any other message, and every message on a signing codec, goes through ``MavCodec.encode``.
Both paths share the codec's sequence number. ``tests/test_mavpack.py`` checks the bytes
against pymavlink's encoder over random field values.

Types with ``char`` fields (strings) are refused: pymavlink encodes those itself.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import FastPacker, MavCodec

__all__ = ["GCS_STREAM_TYPES", "MessagePacker", "field_getter"]

GCS_STREAM_TYPES: tuple[type[mavlink.MAVLink_message], ...] = (
    mavlink.MAVLink_attitude_message,
    mavlink.MAVLink_attitude_quaternion_message,
    mavlink.MAVLink_attitude_target_message,
    mavlink.MAVLink_actuator_control_target_message,
    mavlink.MAVLink_servo_output_raw_message,
)
"""The flight controller's ground-station streams at the control rate's fraction (50 Hz)."""


def field_getter(msg_cls: type[mavlink.MAVLink_message]) -> Callable[[Any], tuple[Any, ...]]:
    """A function from a message of ``msg_cls`` to its payload values in wire order, arrays
    element by element: the arguments pymavlink's ``msg_cls.pack`` gives ``unpacker.pack``.

    Raises ValueError for a type with ``char`` fields (strings) or a field name that is not
    an identifier (not a dialect class)."""
    parts = []
    # (the dialect lists fieldtypes in constructor order, array_lengths in wire order)
    types = dict(zip(msg_cls.fieldnames, msg_cls.fieldtypes, strict=True))
    for name, n in zip(msg_cls.ordered_fieldnames, msg_cls.array_lengths, strict=True):
        ftype = types[name]
        if not name.isidentifier():
            raise ValueError(f"{msg_cls.__name__}: field name {name!r} is not an identifier")
        if ftype == "char":
            raise ValueError(f"{msg_cls.__name__}: char field {name!r} (a string) is not "
                             "supported; use MavCodec.encode")
        parts += [f"m.{name}[{i}]" for i in range(n)] if n else [f"m.{name}"]
    # the same expressions as pymavlink's generated pack method, compiled once per type
    fn: Callable[[Any], tuple[Any, ...]] = eval(  # noqa: S307 - built from the dialect's names
        f"lambda m: ({', '.join(parts)},)", {})
    return fn


class MessagePacker:
    """Encodes message objects for one codec: the types in ``types`` through a pre-built
    :class:`protocol.mavlink.FastPacker`, everything else (and everything when the codec signs)
    through ``codec.encode``. ``encode(msg)`` returns the packet and advances the codec's
    sequence number, as ``codec.encode`` does.

    Unlike ``msg.pack``, the fast path does not store the header, buffer and CRC in the
    message object (``msg.get_seq()`` and ``msg.get_msgbuf()`` of an encoded stream message
    are not set): the caller must not need them.
    """

    def __init__(self, codec: MavCodec,
                 types: Iterable[type[mavlink.MAVLink_message]] = GCS_STREAM_TYPES) -> None:
        self.codec = codec
        self._fast: dict[type, tuple[Callable[..., bytes], Callable[[Any], tuple[Any, ...]]]] = {}
        if not codec.signing:
            for cls in types:
                self._fast[cls] = (FastPacker(codec, cls).pack, field_getter(cls))

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """The packet of ``msg`` with the codec's next sequence number."""
        fast = self._fast.get(type(msg))
        if fast is None:
            return self.codec.encode(msg)
        pack, values = fast
        return pack(*values(msg))
