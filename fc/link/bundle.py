"""One datagram per control period for the ground-station link (pure: no socket, no clock).

MAVLink over UDP carries whole packets back to back in a datagram: pymavlink
(``parse_buffer``, MAVProxy), QGroundControl and MAVSDK parse every packet of the datagram they
receive. The flight controller therefore collects the ground-station packets one control
period produces (the streams due, ATTITUDE_TARGET on a change, STATUSTEXT, ESC status) and
sends them as one datagram per destination at the end of the period, instead of one system
call per packet and destination (a loopback ``sendto`` costs 13-20 us on this project's
machine; docs/BENCHMARKS.md). Packets are never split or reordered; a datagram holds at most
``limit`` bytes (a packet longer than that, which MAVLink 2's 280-byte maximum never is with
the default, goes alone).
"""

from __future__ import annotations

__all__ = ["MAX_DATAGRAM_BYTES", "PacketBundle"]

#: bytes per datagram at most: well inside any ground station's receive buffer (MAVSDK reads
#: datagrams into 2048 bytes) and a 1500-byte Ethernet MTU
MAX_DATAGRAM_BYTES = 1024


class PacketBundle:
    """Packets collected in order, taken as datagrams of at most ``limit`` bytes."""

    __slots__ = ("_datagrams", "_parts", "_size", "limit")

    def __init__(self, limit: int = MAX_DATAGRAM_BYTES) -> None:
        if limit < 1:
            raise ValueError(f"a datagram holds at least 1 byte, got limit {limit}")
        self.limit = limit
        self._parts: list[bytes] = []
        self._size = 0
        self._datagrams: list[bytes] = []

    def add(self, packet: bytes) -> None:
        """Append one whole packet (it is never split)."""
        n = len(packet)
        if self._parts and self._size + n > self.limit:
            self._datagrams.append(b"".join(self._parts))
            self._parts = []
            self._size = 0
        self._parts.append(packet)
        self._size += n

    def take(self) -> list[bytes]:
        """The datagrams of everything added since the last take, in order (empty when nothing
        was added); the bundle is empty afterwards."""
        out = self._datagrams
        if self._parts:
            out.append(self._parts[0] if len(self._parts) == 1 else b"".join(self._parts))
        self._datagrams = []
        self._parts = []
        self._size = 0
        return out
