"""A hub-less CAN bus for processes on one machine: python-can over UDP unicast on 127.0.0.1.

``UdpLoopbackBus`` is registered as the python-can interface ``udploop`` (entry point in
pyproject.toml), so ``can.Bus(interface="udploop", channel="127.0.0.1:47000")`` and the
project's spec ``--can udploop:127.0.0.1:47000`` open it.

The bus is a range of ``slots`` UDP ports ``[BASE, BASE + slots)`` on 127.0.0.1 (default 8
slots). Opening a bus binds the first free port of the range (that is the member's slot);
every frame sent goes by ``sendto`` to every other port of the range, members or not (the
socket is unconnected, so a datagram to a port nobody has bound is simply dropped by the
kernel). So every member receives every other member's frames, in the order each sender sent
them, with no relay process in between; a sender gets its own frames back only with
``receive_own_messages=True`` (it then also sends to its own port, so the frame arrives
through the socket like any other and :meth:`UdpLoopbackBus.fileno` stays truthful).

Members: a frame goes only to the members a bus knows (plus its own port with
``receive_own_messages``), one ``sendto`` each, instead of to every port of the range: on this
kind of machine a ``sendto`` costs 10-20 us, to a port nobody bound (an ICMP reply) the most.
A bus learns the members from control datagrams (:data:`CONTROL_SIZE` = 4 bytes: magic
b"CJ", version 1, kind): on opening it sends JOIN to every other port of the range; a member
that reads a JOIN adds the sender and answers HERE (which adds it on the other side); LEAVE on
shutdown removes it; any valid frame from a port of the range adds that port too. Control
datagrams are read with the frames (:meth:`UdpLoopbackBus.recv`) and before each send (a
``poll``, and if something waits, the queue is read: its frames are kept for recv, see
:attr:`UdpLoopbackBus.pending`), so a member is known before it is sent to. So that nothing
depends on a control datagram arriving, a bus still sends every frame to every port of the
range after opening until it knows a member (at most for :data:`FULL_FANOUT_S`), and one frame
a second after that.

Several frames may travel in one datagram (:meth:`UdpLoopbackBus.send_extended`, used for
multi-frame DroneCAN transfers and batched ESC traffic): a datagram is one or more frames back to
back, at most :data:`MAX_BATCH`; a receiver hands them out one by one in order (the ones not yet
returned are :attr:`UdpLoopbackBus.pending`; :meth:`recv` returns them before reading the socket,
so drain with ``recv(0)`` until None rather than waiting on ``fileno()`` alone).

Unlike a real CAN bus there is no arbitration and no flow control: a receiver that does not
read fast enough loses datagrams when its socket buffer fills (the kernel drops them). At
DroneCAN ESC rates (about 1,000 frames/s) that is far away (docs/BENCHMARKS.md).

Wire format (one datagram per frame, :data:`FRAME_SIZE` = 17 bytes, network byte order)::

    offset size  field
    0      2     magic b"CL"
    2      1     version (1)
    3      1     flags: bit 0 extended ID, bit 1 remote frame, bit 2 error frame (others 0)
    4      4     arbitration ID (< 2**29 extended, < 2**11 standard)
    8      1     DLC 0..8
    9      8     data, zero-padded after DLC bytes (all zero for a remote frame)

(a datagram of several frames is these 17 bytes repeated; a control datagram is
``b"CJ" 0x01 KIND``, KIND 1 JOIN, 2 HERE, 3 LEAVE.)

Classic CAN only: sending a CAN FD message raises ValueError. A received datagram that is not
exactly a valid frame, or that comes from a port outside the range, is counted
(:attr:`UdpLoopbackBus.counters`) and dropped; reception never raises for bad input.
Reception timestamps are ``time.time()`` when the frame is read.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import select
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can

from protocol.canbus import UDPLOOP_SLOTS, parse_udploop_channel

__all__ = [
    "FRAME_SIZE",
    "Frame",
    "UdpLoopCounters",
    "UdpLoopbackBus",
    "decode_datagram",
    "decode_frame",
    "encode_extended",
    "encode_frame",
]

MAGIC = b"CL"
VERSION = 1
FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
_FLAGS_KNOWN = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR
_STRUCT = struct.Struct("!2sBBIB8s")
FRAME_SIZE = _STRUCT.size
_ZEROS = bytes(8)
MAX_BATCH = 32
"""Most frames in one datagram."""
_RECV_SIZE = MAX_BATCH * FRAME_SIZE + 1  # anything longer arrives truncated: still too long
CONTROL_MAGIC = b"CJ"
CONTROL_SIZE = 4
JOIN, HERE, LEAVE = 1, 2, 3
FULL_FANOUT_S = 1.0
"""After opening, every frame goes to every port of the range until a member is known, at most
this long (s, wall clock); after that one frame a second does (see the module docstring)."""
_EXT_DATA = struct.Struct("!2sBBIB")  # the header of an extended data frame (flags = 1)
_EXT_HEAD = MAGIC + bytes((VERSION, FLAG_EXTENDED))  # its first four bytes


# --------------------------------------------------------------------------------------------
# Pure core: frames <-> datagrams


@dataclass(frozen=True, slots=True)
class Frame:
    """One classic CAN frame as the wire carries it. ``data`` is empty for a remote frame
    (whose requested length is ``dlc``); for a data frame ``dlc == len(data)``."""

    arbitration_id: int
    data: bytes
    dlc: int
    is_extended_id: bool
    is_remote_frame: bool = False
    is_error_frame: bool = False


def encode_frame(frame: Frame) -> bytes:
    """The :data:`FRAME_SIZE`-byte datagram of ``frame``. Raises ValueError for an ID out of
    range for its kind, more than 8 data bytes, a DLC that does not match, or a remote frame
    with data."""
    ident = frame.arbitration_id
    limit = 1 << 29 if frame.is_extended_id else 1 << 11
    if not 0 <= ident < limit:
        kind = "extended (29-bit)" if frame.is_extended_id else "standard (11-bit)"
        raise ValueError(f"CAN ID 0x{ident:X} out of range for a {kind} ID")
    data = frame.data
    if frame.is_remote_frame:
        if data:
            raise ValueError("a remote frame carries no data")
        if not 0 <= frame.dlc <= 8:
            raise ValueError(f"DLC {frame.dlc} outside 0..8 (classic CAN)")
    elif len(data) > 8 or frame.dlc != len(data):
        raise ValueError(f"classic CAN data frame with {len(data)} data bytes and DLC "
                         f"{frame.dlc}: needs at most 8 bytes and DLC = their number")
    flags = ((FLAG_EXTENDED if frame.is_extended_id else 0)
             | (FLAG_REMOTE if frame.is_remote_frame else 0)
             | (FLAG_ERROR if frame.is_error_frame else 0))
    return _STRUCT.pack(MAGIC, VERSION, flags, ident, frame.dlc, data)  # "8s" zero-pads


def decode_frame(datagram: bytes) -> Frame | None:
    """The frame of a datagram, or None when it is not exactly a valid one (wrong size, magic,
    version, unknown flags, ID out of range, DLC > 8, non-zero padding). Never raises."""
    if len(datagram) != FRAME_SIZE:
        return None
    magic, version, flags, ident, dlc, payload = _STRUCT.unpack(datagram)
    if magic != MAGIC or version != VERSION or flags & ~_FLAGS_KNOWN or dlc > 8:
        return None
    extended = bool(flags & FLAG_EXTENDED)
    if ident >= (1 << 29 if extended else 1 << 11):
        return None
    remote = bool(flags & FLAG_REMOTE)
    used = 0 if remote else dlc
    if payload[used:] != _ZEROS[used:]:
        return None
    return Frame(ident, payload[:used], dlc, extended, remote, bool(flags & FLAG_ERROR))


def encode_extended(can_id: int, data: bytes) -> bytes:
    """The datagram of an extended-ID data frame (``can_id`` < 2**29, at most 8 data bytes),
    byte-identical to ``encode_frame(Frame(can_id, data, len(data), True))`` (tested), without
    the checks and the dataclass: for the hot path, whose IDs and lengths are built right.
    Raises struct.error for an ID out of 32 bits or more than 8 data bytes."""
    n = len(data)
    if n > 8:
        raise ValueError(f"classic CAN data frame with {n} data bytes")
    return _EXT_DATA.pack(MAGIC, VERSION, FLAG_EXTENDED, can_id, n) + data + _ZEROS[n:]


def decode_datagram(datagram: bytes) -> list[Frame] | None:
    """The frames of a datagram of one or more frames (at most :data:`MAX_BATCH`), or None
    when it is not exactly that (any frame invalid: see :func:`decode_frame`). Never raises."""
    n = len(datagram)
    if n == FRAME_SIZE:
        one = decode_frame(datagram)
        return None if one is None else [one]
    if n == 0 or n % FRAME_SIZE or n > MAX_BATCH * FRAME_SIZE:
        return None
    out = []
    for off in range(0, n, FRAME_SIZE):
        f = decode_frame(datagram[off:off + FRAME_SIZE])
        if f is None:
            return None
        out.append(f)
    return out


# --------------------------------------------------------------------------------------------
# The python-can bus


@dataclass(frozen=True, slots=True)
class UdpLoopCounters:
    """Counts of one :class:`UdpLoopbackBus`: frames sent (``tx_frames``) and sends that
    failed for at least one port (``tx_errors``); frames received (own echoes included),
    datagrams dropped because they were not a valid frame (``rx_invalid``) or came from a
    port outside the bus's range (``rx_foreign``)."""

    tx_frames: int
    tx_errors: int
    rx_frames: int
    rx_invalid: int
    rx_foreign: int


class UdpLoopbackBus(can.BusABC):
    """A member of a UDP loopback CAN bus (see the module docstring).

    Args:
        channel: ``"127.0.0.1:BASE"`` or ``"localhost:BASE"``; any other host is refused
            (ValueError).
        can_filters: python-can filters (applied in software by :meth:`recv`).
        slots: ports in the range, 2..256 (default 8): how many members the bus can have.
            Every member must use the same ``slots``.
        receive_own_messages: also deliver the frames this bus sends (``is_rx`` False).

    Raises ValueError for a bad channel or ``slots``, and ``can.CanInitializationError`` when
    every port of the range is taken (the message names the range) or the socket fails.
    Other keyword arguments (python-can's generic ones such as ``bitrate``) are ignored.
    """

    def __init__(self, channel: Any, can_filters: can.typechecking.CanFilters | None = None,
                 *, slots: int = UDPLOOP_SLOTS, receive_own_messages: bool = False,
                 **kwargs: object) -> None:
        host, base = parse_udploop_channel(str(channel))
        slots = int(slots)
        if not 2 <= slots <= 256:
            raise ValueError(f"udploop slots {slots} outside 2..256")
        if base + slots - 1 > 65535:
            raise ValueError(f"udploop channel {channel!r}: ports {base}..{base + slots - 1} "
                             "go past 65535")
        self.host = host
        self.base = base
        self.slots = slots
        self.receive_own_messages = bool(receive_own_messages)
        sock, port = self._bind(host, base, slots)
        self._sock = sock
        self.port = port
        self.channel = f"{host}:{base}"
        self.channel_info = (f"udploop {host}:{base} slot {port - base} of {slots} "
                             f"(ports {base}..{base + slots - 1})")
        targets = [p for p in range(base, base + slots) if p != port or receive_own_messages]
        self._targets = [(host, p) for p in targets]  # every port: the full fan-out
        self._own = [(host, port)] if receive_own_messages else []
        self._members: dict[int, None] = {}  # ports of the members we know (not our own)
        self._member_targets: list[tuple[str, int]] = list(self._own)
        self._poller = select.poll()
        self._poller.register(sock.fileno(), select.POLLIN)
        self._lock = threading.Lock()  # counters only; sockets are thread-safe
        self._tx_frames = 0
        self._tx_errors = 0
        self._rx_frames = 0
        self._rx_invalid = 0
        self._rx_foreign = 0
        self._pending: collections.deque[tuple[Frame, bool]] = collections.deque()
        #: look for control datagrams before each send (see _sync); an owner that reads the bus
        #: whenever its descriptor is readable (the flight controller's loop) turns it off
        self.sync_before_send = True
        self._fanout_until = time.monotonic() + FULL_FANOUT_S
        self._next_fanout = self._fanout_until
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)
        self._control(JOIN, [(host, p) for p in range(base, base + slots) if p != port])

    @staticmethod
    def _bind(host: str, base: int, slots: int) -> tuple[socket.socket, int]:
        for port in range(base, base + slots):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((host, port))  # no SO_REUSEADDR: UDP would then share the port
            except OSError as exc:
                sock.close()
                if exc.errno in (errno.EADDRINUSE, errno.EACCES):
                    continue
                raise can.CanInitializationError(
                    f"udploop {host}:{base}: cannot bind port {port}: {exc}") from exc
            sock.setblocking(False)
            # a 17-byte datagram takes about 1 KB of buffer: the default (212 KB) holds only a
            # few hundred frames, a burst of ESC traffic in fast lockstep more (best effort:
            # the kernel caps it at net.core.rmem_max)
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            return sock, port
        raise can.CanInitializationError(
            f"udploop {host}:{base}: all {slots} slots are taken (UDP ports "
            f"{base}..{base + slots - 1} on {host} are in use); use another base or more slots")

    # -- state -----------------------------------------------------------------------------------
    @property
    def counters(self) -> UdpLoopCounters:
        with self._lock:
            return UdpLoopCounters(self._tx_frames, self._tx_errors, self._rx_frames,
                                   self._rx_invalid, self._rx_foreign)

    @property
    def members(self) -> list[int]:
        """The UDP ports of the other members this bus knows (and sends to), sorted."""
        return sorted(self._members)

    @property
    def pending(self) -> int:
        """Frames already read from a multi-frame datagram and not yet returned by recv."""
        return len(self._pending)

    def fileno(self) -> int:
        """The UDP socket's descriptor: readable when a datagram (perhaps an invalid one,
        which :meth:`recv` drops) is waiting."""
        return self._sock.fileno()

    # -- sending ---------------------------------------------------------------------------------
    def _control(self, kind: int, dests: list[tuple[str, int]]) -> None:
        datagram = CONTROL_MAGIC + bytes((VERSION, kind))
        for addr in dests:
            with contextlib.suppress(OSError):
                self._sock.sendto(datagram, addr)

    def _add_member(self, port: int) -> None:
        if port not in self._members:
            self._members[port] = None
            self._member_targets = [*self._own, *((self.host, p) for p in sorted(self._members))]

    def _on_control(self, datagram: bytes, port: int) -> None:
        """A control datagram from ``port`` (in the range, not ours)."""
        kind = datagram[3]
        if datagram[2] != VERSION or kind not in (JOIN, HERE, LEAVE):
            with self._lock:
                self._rx_invalid += 1
            return
        if kind == LEAVE:
            if self._members.pop(port, 0) is None:
                self._member_targets = [*self._own,
                                        *((self.host, p) for p in sorted(self._members))]
            return
        self._add_member(port)
        if kind == JOIN:
            self._control(HERE, [(self.host, port)])

    def _sync(self) -> None:
        """Read what waits on the socket (a ``poll`` first, so an empty queue costs one system
        call): control datagrams update the members (one that has just joined is then sent
        to), frames are kept for recv (:attr:`pending`)."""
        if self._pending or not self._poller.poll(0):
            return
        while True:
            got = self._read_one()
            if got is None:
                return
            self._pending.extend(got)

    def _send_datagram(self, datagram: bytes, frames: int) -> None:
        if self.sync_before_send:
            self._sync()
        now = time.monotonic()
        if (now < self._fanout_until and not self._members) or now >= self._next_fanout:
            dests = self._targets
            if now >= self._fanout_until:
                self._next_fanout = now + FULL_FANOUT_S
        else:
            dests = self._member_targets
        sendto = self._sock.sendto
        failed: OSError | None = None
        for addr in dests:
            try:
                sendto(datagram, addr)
            except ConnectionRefusedError:
                pass  # an earlier datagram's ICMP "port unreachable": nobody there, harmless
            except OSError as exc:  # e.g. a full send buffer, or the bus was shut down
                failed = exc
        with self._lock:
            if failed is None:
                self._tx_frames += frames
            else:
                self._tx_errors += 1
        if failed is not None:
            raise can.CanOperationError(f"udploop {self.channel}: send failed: {failed}")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every member (and our own port with ``receive_own_messages``).
        Never blocks (``timeout`` is ignored). Raises ValueError for a CAN FD message or one
        classic CAN cannot carry, ``can.CanOperationError`` when a port could not be sent to
        (the others still got the frame)."""
        if msg.is_fd:
            raise ValueError("udploop carries classic CAN only: a CAN FD message (is_fd) "
                             "cannot be sent")
        data = bytes(msg.data) if msg.data is not None else b""
        dlc = msg.dlc if msg.is_remote_frame else len(data)
        datagram = encode_frame(Frame(msg.arbitration_id, b"" if msg.is_remote_frame else data,
                                      dlc, msg.is_extended_id, msg.is_remote_frame,
                                      msg.is_error_frame))
        self._send_datagram(datagram, 1)

    def send_extended(self, frames: list[tuple[int, bytes]]) -> None:
        """Send extended-ID data frames ``(can_id, data)`` in one datagram (in order; at most
        :data:`MAX_BATCH`), without building ``can.Message`` objects: the hot path of the
        DroneCAN ports. Raises ValueError for an ID out of 29 bits, more than 8 data bytes or
        too many frames, ``can.CanOperationError`` as :meth:`send`."""
        if not 1 <= len(frames) <= MAX_BATCH:
            raise ValueError(f"send_extended takes 1..{MAX_BATCH} frames, got {len(frames)}")
        parts = []
        for can_id, data in frames:
            if not 0 <= can_id < 1 << 29:
                raise ValueError(f"CAN ID 0x{can_id:X} out of range for an extended (29-bit) ID")
            parts.append(encode_extended(can_id, data))
        self._send_datagram(b"".join(parts), len(frames))

    def send_prepared(self, datagram: bytes, frames: int = 1) -> None:
        """Send a datagram already encoded (:func:`encode_extended` of each of its ``frames``
        frames, joined), as :meth:`send_extended` sends it: for a sender that sends the same
        CAN ID every period and builds its datagram from a fixed header (the flight
        controller's RawCommand). Not checked. Raises ``can.CanOperationError`` as :meth:`send`."""
        self._send_datagram(datagram, frames)

    # -- receiving -------------------------------------------------------------------------------
    def _message(self, frame: Frame, own: bool) -> can.Message:
        return can.Message(timestamp=time.time(), arbitration_id=frame.arbitration_id,
                           is_extended_id=frame.is_extended_id,
                           is_remote_frame=frame.is_remote_frame,
                           is_error_frame=frame.is_error_frame, dlc=frame.dlc,
                           data=frame.data, channel=self.channel, is_rx=not own, check=False)

    def recv_frames(self, stop_after: Callable[[int], bool] | None = None
                    ) -> list[tuple[Frame, bool]]:
        """The frames waiting (pending ones first, then the socket's queue, without blocking),
        as ``(frame, own)`` (``own``: our own frame echoed, ``receive_own_messages``): the hot
        path of the DroneCAN ports (no ``can.Message``, no filters). Counts and drops bad
        datagrams as :meth:`recv` does.

        Reads until the queue is empty, or, with ``stop_after``, also stops after a datagram
        holding a frame whose arbitration ID it accepts (a receiver that expects one such frame
        per period saves the receive call that would find the queue empty; the rest stays
        queued, the descriptor readable)."""
        out = list(self._pending)
        self._pending.clear()
        while True:
            got = self._read_one()
            if got is None:
                return out
            out += got
            if stop_after is not None and any(stop_after(f.arbitration_id) for f, _ in got):
                return out

    def recv_extended(self) -> tuple[int, bytes] | bool:
        """The hot path of a receiver that expects single-frame datagrams (the simulator's ESC
        nodes: one RawCommand per period): read one datagram; when it is exactly one valid
        extended-ID data frame from a member already known (not our own echo), return ``(can_id,
        data)``, counted as :meth:`recv_frames` counts it, without a :class:`Frame`. Anything
        else that was read (a control datagram, a batch, a bad or foreign datagram, an echo, a new
        member's first frame) is handled exactly as :meth:`recv_frames` handles it, its frames
        kept for the next :meth:`recv_frames` (:attr:`pending`), and the answer is True; also
        True, without reading, when frames are pending already. False: nothing was waiting."""
        if self._pending:
            return True
        try:
            datagram, addr = self._sock.recvfrom(_RECV_SIZE)
        except BlockingIOError:
            return False
        except (InterruptedError, ConnectionRefusedError):
            return True
        except OSError as exc:
            raise can.CanOperationError(f"udploop {self.channel}: receive failed: "
                                        f"{exc}") from exc
        port = addr[1]
        if len(datagram) == FRAME_SIZE and datagram[:4] == _EXT_HEAD and port in self._members:
            dlc = datagram[8]  # (a member's port is in range and never our own)
            if dlc <= 8 and datagram[4] < 0x20 and datagram[9 + dlc:] == _ZEROS[dlc:]:
                with self._lock:
                    self._rx_frames += 1
                return int.from_bytes(datagram[4:8], "big"), datagram[9:9 + dlc]
        self._pending.extend(self._frames_of(datagram, port))
        return True

    def _read_one(self) -> list[tuple[Frame, bool]] | None:
        """The frames of one datagram from the socket ([] for a control or bad one), or None
        when nothing is waiting."""
        try:
            datagram, addr = self._sock.recvfrom(_RECV_SIZE)
        except BlockingIOError:
            return None
        except (InterruptedError, ConnectionRefusedError):
            return []
        except OSError as exc:
            raise can.CanOperationError(f"udploop {self.channel}: receive failed: "
                                        f"{exc}") from exc
        return self._frames_of(datagram, addr[1])

    def _frames_of(self, datagram: bytes, port: int) -> list[tuple[Frame, bool]]:
        """The frames of a datagram read from ``port`` ([] for a control, foreign or bad one),
        the counters and members updated."""
        if not self.base <= port < self.base + self.slots:
            with self._lock:
                self._rx_foreign += 1
            return []
        if len(datagram) == CONTROL_SIZE and datagram[:2] == CONTROL_MAGIC:
            if port != self.port:
                self._on_control(datagram, port)
            return []
        frames = decode_datagram(datagram)
        if frames is None:
            with self._lock:
                self._rx_invalid += 1
            return []
        own = port == self.port
        if not own and port not in self._members:
            self._add_member(port)
        with self._lock:
            self._rx_frames += len(frames)
        return [(f, own) for f in frames]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        pending = self._pending
        if pending:
            frame, own = pending.popleft()
            return self._message(frame, own), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            got = self._read_one()
            if got is None:
                if deadline is None:
                    self._poller.poll(None)
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0.0 or not self._poller.poll(remaining * 1000.0):
                    return None, False
                continue
            if got:
                pending.extend(got[1:])
                frame, own = got[0]
                return self._message(frame, own), False

    # -- life cycle ------------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Close the socket (idempotent); the slot is free again."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._control(LEAVE, [(self.host, p) for p in self._members])
        self._sock.close()

    @staticmethod
    def _detect_available_configs() -> list[can.typechecking.AutoDetectedConfig]:
        return []
