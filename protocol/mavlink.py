"""MAVLink 2 on pymavlink's generated codec, over our own UDP sockets.

Pure codec helpers (`MavCodec`) and a thin non-blocking UDP shell (`UdpLink`). Nothing here
knows about control or physics. Dialect: MAVLink ``common``.

Connection strings follow pymavlink's UDP forms:

- ``udpin:HOST:PORT`` (or ``udp:``): bind HOST:PORT and answer whoever talks to us;
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral local port.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import socket
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

log = logging.getLogger(__name__)

Address = tuple[str, int]

MAV_MODE_FLAG_SAFETY_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP = 1

MAVLink = mavlink.MAVLink
Message = mavlink.MAVLink_message


class LinkError(RuntimeError):
    """A link could not be opened or used (bad connection string, port in use, ...)."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed UDP connection string."""

    mode: str  # "in" (bind and answer peers) or "out" (send to a fixed address)
    host: str
    port: int

    @property
    def address(self) -> Address:
        return (self.host, self.port)


def parse_endpoint(spec: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` / ``udp:HOST:PORT`` / ``udpout:HOST:PORT``.

    Raises:
        LinkError: for any other form, naming what was expected.
    """
    parts = spec.strip().split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udp", "udpout"):
        raise LinkError(
            f"bad connection string {spec!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
        )
    kind, host, port_text = parts
    try:
        port = int(port_text)
    except ValueError:
        raise LinkError(f"bad port in connection string {spec!r}") from None
    if not 0 <= port <= 65535:
        raise LinkError(f"port out of range in connection string {spec!r}")
    if host == "":
        host = "127.0.0.1"
    return Endpoint("out" if kind == "udpout" else "in", host, port)


@dataclass
class DecodeStats:
    """Counts of what the receive path saw (bad = malformed, bad CRC, bad signature...)."""

    packets_ok: int = 0
    packets_bad: int = 0
    bad_signature: int = 0
    unknown_id: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)

    def count_bad(self, reason: str) -> None:
        self.packets_bad += 1
        key = reason.split(" ")[0:3]
        k = " ".join(key)
        self.by_reason[k] = self.by_reason.get(k, 0) + 1


class _SigningMAVLink(mavlink.MAVLink):  # type: ignore[misc]
    """pymavlink's codec with the signature checked before the replay timestamp is recorded.

    pymavlink 2.4.50 stores a stream's timestamp before it verifies the signature, so one
    forged packet (any key) carrying a sender's identity and a far-future timestamp makes every
    later genuine packet of that sender look replayed: a lock-out without the key. Here a
    packet must be authentic before its timestamp counts; the rules are otherwise the same
    (per (link, system, component) stream strictly increasing; a new stream at most one minute
    behind our clock).
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        signing = self.signing
        digest = hashlib.sha256(bytes(signing.secret_key) + bytes(msgbuf[:-6])).digest()
        if digest[:6] != bytes(msgbuf[-6:]):
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        key = (msgbuf[-13], srcSystem, srcComponent)
        last = signing.stream_timestamps.get(key)
        if last is not None and timestamp <= last:
            return False  # replayed (or reordered) packet
        if last is None and timestamp + 6000 * 1000 < signing.timestamp:
            return False  # a new stream from more than a minute ago
        signing.stream_timestamps[key] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)
        return True


class MavCodec:
    """pymavlink's generated codec for one local identity, used over raw byte buffers.

    Args:
        system_id: our MAVLink system ID (1..255).
        component_id: our component ID.
        signing_key: 32-byte secret for MAVLink 2 signing, or None.
        allow_unsigned: with signing on, called with the message ID of an unsigned (or badly
            signed) packet; return True to accept it anyway (e.g. HEARTBEAT).
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing_key: bytes | None = None,
        allow_unsigned: Callable[[int], bool] | None = None,
        link_id: int = 0,
    ) -> None:
        self.mav = _SigningMAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.stats = DecodeStats()
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError("a MAVLink signing key is 32 bytes")
            cb = None
            if allow_unsigned is not None:
                accept = allow_unsigned

                def cb(_mav: Any, msg_id: int) -> bool:
                    return accept(msg_id)

            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.allow_unsigned_callback = cb
            import time

            # MAVLink signing timestamp: 10 us units since 2015-01-01.
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100000)

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def encode(self, msg: mavlink.MAVLink_message) -> bytes:
        """Pack ``msg`` with our identity and the next sequence number."""
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def decode(self, data: bytes) -> list[mavlink.MAVLink_message]:
        """Decode every packet in one datagram; bad bytes are counted in ``stats``, not raised.

        Each datagram is parsed on its own, so a truncated one cannot spoil the next.
        """
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        out: list[mavlink.MAVLink_message] = []
        try:
            msgs = mav.parse_buffer(data)
        except Exception as exc:  # pymavlink raises assorted errors on hostile input
            self.stats.count_bad(f"parse error {type(exc).__name__}")
            return out
        if msgs is None:
            if len(data) > 0:
                self.stats.count_bad("incomplete packet")
            return out
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                reason = str(getattr(m, "reason", "bad data"))
                if "signature" in reason:
                    self.stats.bad_signature += 1
                self.stats.count_bad(reason)
            elif t == "UNKNOWN" or t.startswith("UNKNOWN"):
                self.stats.unknown_id += 1
                self.stats.count_bad("unknown message id")
            else:
                self.stats.packets_ok += 1
                out.append(m)
        if mav.buf_len() > 0:
            self.stats.count_bad("trailing bytes")
        return out


_V2_HEADER = struct.Struct("<BBBBBBBHB")
_HIL_ACTUATOR_CONTROLS = mavlink.MAVLink_hil_actuator_controls_message


def _crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum), via pymavlink (fastcrc-backed when present)."""
    return int(x25crc(data).crc)


crc16: Callable[[bytes], int] = _crc16
try:  # the same CRC without pymavlink's object, about 10x cheaper per call
    import fastcrc as _fastcrc

    _crc16_fast: Callable[[bytes], int] = _fastcrc.crc16.mcrf4xx
    if _crc16_fast(b"123456789") == _crc16(b"123456789"):
        crc16 = _crc16_fast
except ImportError:  # pragma: no cover - fastcrc is a dependency
    pass


class FastPacker:
    """Encode one message type from its field values in wire order, without a message object.

    Byte-identical to ``msg.pack(mav)`` followed by `MavCodec.encode`'s sequence increment for
    an unsigned link (MAVLink 2, trailing zero bytes of the payload stripped, at least one
    kept). Field values go in the dialect's wire order (``msg_cls.ordered_fieldnames``) with
    arrays flattened, e.g. ATTITUDE_QUATERNION: ``time_boot_ms, q1..q4, rollspeed, pitchspeed,
    yawspeed, repr_offset_q[0..3]``.

    Raises:
        ValueError: if the codec signs outgoing packets (use `MavCodec.encode` then).
    """

    def __init__(self, codec: MavCodec, msg_cls: type[mavlink.MAVLink_message]) -> None:
        if codec.mav.signing.sign_outgoing:
            raise ValueError("FastPacker does not sign; use MavCodec.encode on a signed link")
        self._mav = codec.mav
        self._pack = msg_cls.unpacker.pack
        self._crc_extra = bytes([msg_cls.crc_extra])
        self._id_lo = msg_cls.id & 0xFFFF
        self._id_hi = msg_cls.id >> 16
        self._sys = codec.mav.srcSystem
        self._comp = codec.mav.srcComponent

    def pack(self, *values: Any) -> bytes:
        """One packet with the codec's next sequence number."""
        payload = self._pack(*values).rstrip(b"\0") or b"\0"
        mav = self._mav
        seq = mav.seq
        mav.seq = (seq + 1) & 255
        header = _V2_HEADER.pack(
            253, len(payload), 0, 0, seq, self._sys, self._comp, self._id_lo, self._id_hi
        )
        body = header + payload
        crc = crc16(body[1:] + self._crc_extra)
        return body + bytes((crc & 0xFF, crc >> 8))


class FastUnpacker:
    """Fast path for a datagram holding exactly one unsigned MAVLink 2 packet of one type.

    `unpack(data)` returns ``(src_system, src_component, fields)`` with ``fields`` the payload
    values in wire order (``msg_cls.ordered_fieldnames``, arrays flattened) and counts the
    packet in ``codec.stats``; it returns None, counting nothing, for anything else (another
    type, several packets, a bad CRC, a signed packet or a signing codec): the caller then uses
    `MavCodec.decode`, which counts and explains it.
    """

    def __init__(self, codec: MavCodec, msg_cls: type[mavlink.MAVLink_message]) -> None:
        self._codec = codec
        self._unpack = msg_cls.unpacker.unpack
        self._size = msg_cls.unpacker.size
        self._crc_extra = bytes([msg_cls.crc_extra])
        self._id = msg_cls.id

    def unpack(self, data: bytes) -> tuple[int, int, tuple[Any, ...]] | None:
        n = len(data)
        msg_id = self._id
        if (
            n < 13
            or data[0] != 253
            or data[2] != 0
            or data[7] != msg_id & 0xFF
            or data[8] != (msg_id >> 8) & 0xFF
            or data[9] != msg_id >> 16
        ):
            return None
        plen = data[1]
        codec = self._codec
        if n != 12 + plen or plen > self._size or codec.mav.signing.secret_key is not None:
            return None
        end = 10 + plen
        if crc16(data[1:end] + self._crc_extra) != data[end] | (data[end + 1] << 8):
            return None
        payload = data[10:end]
        if plen < self._size:
            payload = payload + bytes(self._size - plen)
        codec.stats.packets_ok += 1
        return data[5], data[6], self._unpack(payload)


class UdpLink:
    """A non-blocking UDP socket for one endpoint.

    In ``in`` mode it binds the endpoint and sends to every peer that has talked to it (plus any
    fixed ``targets``); in ``out`` mode it sends to the endpoint from an ephemeral port and also
    answers peers. Opened by `open()`, never by the constructor.
    """

    def __init__(
        self,
        endpoint: Endpoint,
        targets: Iterable[Address] = (),
        max_peers: int = 16,
        auto_peers: bool = True,
    ):
        self.endpoint = endpoint
        # auto_peers=False: senders become peers only through add_peer() (after a valid packet)
        self.auto_peers = auto_peers
        self.targets: list[Address] = list(targets)
        if endpoint.mode == "out":
            self.targets.insert(0, endpoint.address)
        self.peers: dict[Address, None] = {}
        self.max_peers = max_peers
        self.sock: socket.socket | None = None
        self.send_errors = 0
        self._dests: list[Address] = list(dict.fromkeys(self.targets))

    def open(self) -> UdpLink:
        """Create and bind the socket.

        Raises:
            LinkError: if the address cannot be bound (in use, not local, ...).
        """
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self.endpoint.mode == "in":
                s.bind(self.endpoint.address)
            else:
                loopback = self.endpoint.host.startswith("127.") or self.endpoint.host in (
                    "localhost",
                    "::1",
                )
                s.bind(("127.0.0.1" if loopback else "", 0))
        except OSError as exc:
            s.close()
            where = f"{self.endpoint.host}:{self.endpoint.port}"
            raise LinkError(f"cannot bind {where}: {exc.strerror}") from None
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock = s
        return self

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self) -> UdpLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fileno(self) -> int:
        assert self.sock is not None
        return self.sock.fileno()

    @property
    def local_address(self) -> Address:
        assert self.sock is not None
        addr: Address = self.sock.getsockname()
        return addr

    def recv_all(self, limit: int = 256) -> list[tuple[bytes, Address]]:
        """Drain up to ``limit`` datagrams without blocking; remembers senders as peers."""
        sock = self.sock
        assert sock is not None
        out: list[tuple[bytes, Address]] = []
        for _ in range(limit):
            try:
                data, addr = sock.recvfrom(65535)
            except BlockingIOError:
                break
            except ConnectionRefusedError:
                continue  # ICMP port unreachable from an earlier send; not an input
            except OSError as exc:
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise
            if self.auto_peers and addr not in self.peers and len(self.peers) < self.max_peers:
                self.peers[addr] = None
                self._dests = list(dict.fromkeys([*self.targets, *self.peers]))
            out.append((data, addr))
        return out

    def add_peer(self, addr: Address) -> None:
        """Make ``addr`` a peer (it gets every broadcast). The table keeps the ``max_peers``
        most recently heard peers: a full table drops the one heard from longest ago."""
        if addr in self.peers:
            if next(reversed(self.peers)) != addr:
                del self.peers[addr]
                self.peers[addr] = None
            return
        if len(self.peers) >= self.max_peers:
            del self.peers[next(iter(self.peers))]
        self.peers[addr] = None
        self._dests = list(dict.fromkeys([*self.targets, *self.peers]))

    def recv_one(self) -> bytes | None:
        """One datagram without blocking, or None. For a socket a poller reported readable:
        unlike `recv_all` it does not pay for the final would-block call, and the poller
        (level-triggered) reports the socket again if more datagrams are queued."""
        sock = self.sock
        assert sock is not None
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, ConnectionRefusedError):
            return None
        if addr not in self.peers and len(self.peers) < self.max_peers:
            self.peers[addr] = None
            self._dests = list(dict.fromkeys([*self.targets, *self.peers]))
        data_bytes: bytes = data
        return data_bytes

    def send(self, data: bytes, addr: Address | None = None) -> None:
        """Send to ``addr``, or to every target and known peer. Errors are counted, not raised."""
        sock = self.sock
        assert sock is not None
        dests: Iterable[Address] = (addr,) if addr is not None else self._dests
        for d in dests:
            try:
                sock.sendto(data, d)
            except OSError:
                self.send_errors += 1


def split_v2_packets(data: bytes) -> list[tuple[int, int]]:
    """Where the MAVLink 2 packets of one datagram are, by framing alone (no CRC check):
    ``(message ID, offset)`` of each packet laid back to back from the start (a sender may put
    several in one datagram, as the flight controller does each control period); stops at the
    first byte that does not start a whole MAVLink 2 packet. For tools that only count or
    stamp packets; `MavCodec.decode` checks and decodes."""
    out: list[tuple[int, int]] = []
    i, n = 0, len(data)
    while i + 12 <= n and data[i] == 253:
        size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        if i + size > n:
            break
        out.append((data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16), i))
        i += size
    return out
