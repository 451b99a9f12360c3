"""CAN bus I/O: bus specs, opening a python-can bus, the loopback hub, CAN log files, and a
DroneCAN port that ties a bus to the pure codecs of :mod:`protocol.dronecan`.

- ``--can INTERFACE:CHANNEL`` specs: :func:`parse_can_spec`, :func:`open_bus`,
  :func:`default_can_spec` (``socketcan:vcan0`` where vcan0 exists, else the hub-less UDP
  loopback bus ``udploop:127.0.0.1:BASE`` of :mod:`protocol.canloop` on a free base from
  :func:`free_udploop_base`).
- :func:`start_hub` (an option, no longer the default): python-can-remote's server on the
  ``virtual`` interface, bound to 127.0.0.1, as a subprocess; processes join it with the spec
  ``remote:ws://127.0.0.1:PORT/``.
  Each client gets its own virtual bus on the hub's channel 0, so every frame one client sends
  reaches every other client. A sender does NOT get its own frames back unless it opens the
  bus with ``receive_own_messages=True`` (the option is forwarded to the hub).
- :class:`CanLogWriter` / :func:`read_can_log`: python-can ``.asc`` / ``.blf`` files.
- :class:`DroneCanPort`: send messages (transfer IDs kept per data type), poll for decoded
  transfers, optionally logging every frame both ways.

python-can is imported lazily, so importing this module is cheap.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import random
import re
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any

from protocol import dronecan

if TYPE_CHECKING:
    import can

__all__ = [
    "CanBusError",
    "CanHub",
    "CanLogWriter",
    "bus_has_relay_process",
    "DroneCanPort",
    "PortCounters",
    "UDPLOOP_SLOTS",
    "default_can_spec",
    "free_udploop_base",
    "open_bus",
    "parse_can_spec",
    "parse_udploop_channel",
    "read_can_log",
    "start_hub",
    "vcan0_available",
]

log = logging.getLogger(__name__)

_INTERFACE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
LOG_SUFFIXES = (".asc", ".blf")


class CanBusError(RuntimeError):
    """A CAN bus or hub could not be opened or started; the message says why (for users)."""


# --------------------------------------------------------------------------------------------
# Specs and buses


def parse_can_spec(spec: str, *, allow_multicast: bool = False) -> tuple[str, str] | None:
    """``"INTERFACE:CHANNEL"`` -> ``(interface, channel)``; ``"none"`` -> None.

    Splits at the first colon, so ``remote:ws://127.0.0.1:54701/`` gives
    ``("remote", "ws://127.0.0.1:54701/")``. The interface must be one python-can knows.
    ``udp_multicast`` is refused unless ``allow_multicast`` (its traffic leaves the machine
    outside a private network namespace). Raises ValueError with the reason on a bad spec.
    """
    text = spec.strip()
    if text.lower() == "none":
        return None
    interface, sep, channel = text.partition(":")
    interface = interface.strip().lower()
    channel = channel.strip()
    if not sep or not interface or not channel:
        raise ValueError(f"bad CAN spec {spec!r}: expected INTERFACE:CHANNEL (for example "
                         "socketcan:vcan0, udploop:127.0.0.1:47000, "
                         "remote:ws://127.0.0.1:54701/, virtual:sim) or none")
    if not _INTERFACE_RE.match(interface):
        raise ValueError(f"bad CAN spec {spec!r}: {interface!r} is not an interface name")
    import can

    if interface not in can.VALID_INTERFACES and interface != UDPLOOP_INTERFACE:
        # (udploop is ours: open_bus opens it even where the entry point is not installed)
        raise ValueError(f"bad CAN spec {spec!r}: python-can has no interface {interface!r} "
                         f"(known: {', '.join(sorted(can.VALID_INTERFACES))})")
    if interface == "udp_multicast" and not allow_multicast:
        raise ValueError(f"CAN spec {spec!r} refused: udp_multicast sends to a multicast group "
                         "on the default route and leaves this machine; use "
                         "udploop:127.0.0.1:BASE, a hub (remote:ws://127.0.0.1:PORT/) or "
                         "socketcan:vcan0, or pass the allow flag inside a private network "
                         "namespace")
    if interface == UDPLOOP_INTERFACE:
        try:
            parse_udploop_channel(channel)
        except ValueError as exc:
            raise ValueError(f"bad CAN spec {spec!r}: {exc}") from exc
    return interface, channel


def open_bus(spec: str | tuple[str, str], *, receive_own_messages: bool = False,
             allow_multicast: bool = False) -> can.BusABC:
    """Open the python-can bus of a spec (see :func:`parse_can_spec`).

    ``receive_own_messages`` makes the bus hand back the frames it sent (virtual, socketcan,
    udploop and the hub honour it). Raises ValueError on a bad spec or ``none``, and
    CanBusError with the reason when the interface cannot open (socketcan without AF_CAN, vcan0
    missing, no hub listening, every udploop slot taken...). The caller owns the bus: call
    ``bus.shutdown()``.
    """
    parsed = parse_can_spec(spec, allow_multicast=allow_multicast) if isinstance(spec, str) \
        else spec
    if parsed is None:
        raise ValueError("CAN spec is 'none': there is no bus to open")
    interface, channel = parsed
    if interface == "udp_multicast" and not allow_multicast:
        raise ValueError("udp_multicast refused (leaves the machine); see parse_can_spec")
    import can

    text = f"{interface}:{channel}"
    if interface == "socketcan" and not _af_can_available():
        raise CanBusError(f"cannot open CAN bus {text}: this kernel has no SocketCAN (AF_CAN "
                          "sockets cannot be created); use udploop:127.0.0.1:BASE or a hub instead "
                          "(see tools/vcan_setup.md)")
    try:
        if interface == UDPLOOP_INTERFACE:  # directly: works without the entry point too
            from protocol.canloop import UdpLoopbackBus

            bus: can.BusABC = UdpLoopbackBus(channel,
                                             receive_own_messages=receive_own_messages)
        else:
            bus = can.Bus(channel=channel, interface=interface,
                          receive_own_messages=receive_own_messages)
    except Exception as exc:  # python-can raises CanError, OSError, ValueError, ImportError...
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise CanBusError(f"cannot open CAN bus {text}: {reason}") from exc
    return bus


def _af_can_available() -> bool:
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False
    try:
        socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


def vcan0_available(name: str = "vcan0") -> bool:
    """True when the network interface ``name`` exists and AF_CAN raw sockets can be created."""
    return Path("/sys/class/net", name).exists() and _af_can_available()


def default_can_spec() -> str:
    """``"socketcan:vcan0"`` where vcan0 is usable, else ``"udploop:127.0.0.1:BASE"``: the
    hub-less UDP loopback bus (:mod:`protocol.canloop`) on a base whose ports are all free now
    (:func:`free_udploop_base`). Pass the same spec to every process of the bus. Raises
    CanBusError when no free base is found."""
    if vcan0_available():
        return "socketcan:vcan0"
    return f"{UDPLOOP_INTERFACE}:127.0.0.1:{free_udploop_base()}"


_RELAYED_INTERFACES = frozenset({"remote", "socketcand"})


def bus_has_relay_process(spec: str) -> bool:
    """True when the bus of ``spec`` runs through a relay process of its own (the hub,
    ``remote:``; ``socketcand:``), which needs CPU time on every frame: the lockstep
    processes then must not spin-wait. False for ``none``, the UDP loopback bus, socketcan,
    virtual. Never raises (a bad spec is reported where it is opened)."""
    interface = spec.strip().partition(":")[0].strip().lower()
    return interface in _RELAYED_INTERFACES


# --------------------------------------------------------------------------------------------
# UDP loopback bus (protocol.canloop): channel syntax and a free base

UDPLOOP_INTERFACE = "udploop"
"""The python-can interface name of :class:`protocol.canloop.UdpLoopbackBus` (entry point)."""
UDPLOOP_SLOTS = 8
"""Default number of slots (UDP ports, i.e. bus members) of a UDP loopback bus."""
UDPLOOP_HOSTS = ("127.0.0.1", "localhost")
_UDPLOOP_MIN_BASE = 20000  # keeps clear of the MAVLink ports (4560, 14540, 14550, 18570...)


def parse_udploop_channel(channel: str) -> tuple[str, int]:
    """``"127.0.0.1:BASE"`` or ``"localhost:BASE"`` -> ``("127.0.0.1", BASE)``.

    Only 127.0.0.1 is accepted (the project's traffic stays on it); raises ValueError with the
    reason for any other host (``0.0.0.0``, a LAN address, ``::1``, ``127.0.0.2``...) or a base
    that is not a port number 1..65535.
    """
    host, sep, port_text = channel.strip().rpartition(":")
    host = host.strip().strip("[]").lower()
    if not sep or not host:
        raise ValueError(f"udploop channel {channel!r}: expected 127.0.0.1:BASE")
    if host not in UDPLOOP_HOSTS:
        kind = "a loopback address, but" if _is_loopback(host) else "not loopback:"
        raise ValueError(f"udploop channel {channel!r} refused: host {host!r} is {kind} the "
                         "UDP loopback CAN bus only runs on 127.0.0.1 (or localhost)")
    try:
        base = int(port_text)
    except ValueError:
        raise ValueError(f"udploop channel {channel!r}: base {port_text!r} is not a port "
                         "number") from None
    if not 1 <= base <= 65535:
        raise ValueError(f"udploop channel {channel!r}: base {base} outside 1..65535")
    return "127.0.0.1", base


def _ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for port-0 binds (Linux ``ip_local_port_range``; 32768..60999 if
    unreadable)."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[:2]
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


def _udp_ports_free(host: str, ports: range) -> bool:
    socks: list[socket.socket] = []
    try:
        for port in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((host, port))  # no SO_REUSEADDR: with it UDP would share the port
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()
    return True


def free_udploop_base(slots: int = UDPLOOP_SLOTS, *, rng: random.Random | None = None,
                      attempts: int = 200) -> int:
    """A base port for ``udploop:127.0.0.1:BASE`` whose ``slots`` UDP ports on 127.0.0.1 are
    all free right now.

    Bases are drawn (``rng``, default a fresh unseeded one) from outside the kernel's
    ephemeral range, so that no socket bound to port 0 later (a MAVLink link, a test's free
    port) lands inside the bus's range and receives its frames; and from 20000 up, clear of
    the fixed MAVLink ports. Free *now* only: another program may take a port before the bus
    members bind (a member then takes the next free slot, see :class:`UdpLoopbackBus`).
    Raises ValueError for ``slots`` outside 2..256, CanBusError when no free base turns up
    in ``attempts`` draws.
    """
    if not 2 <= slots <= 256:
        raise ValueError(f"udploop slots {slots} outside 2..256")
    rng = rng or random.Random()
    lo, hi = _ephemeral_ports()
    windows = [(a, b - slots + 1) for a, b in ((_UDPLOOP_MIN_BASE, lo - 1), (hi + 1, 65535))
               if b - slots + 1 >= a]
    if not windows:  # an unusual ephemeral range covering everything: take any base
        windows = [(1024, 65535 - slots + 1)]
    sizes = [b - a + 1 for a, b in windows]
    for _ in range(attempts):
        pick = rng.randrange(sum(sizes))
        for (a, _b), size in zip(windows, sizes, strict=True):
            if pick < size:
                base = a + pick
                break
            pick -= size
        if _udp_ports_free("127.0.0.1", range(base, base + slots)):
            return base
    raise CanBusError(f"no free udploop base: {attempts} draws of {slots} consecutive UDP "
                      "ports on 127.0.0.1 all had a port in use")


# --------------------------------------------------------------------------------------------
# Loopback hub


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port: int = s.getsockname()[1]
        return port


class CanHub:
    """A running python-can-remote server (virtual interface) that processes join as a bus.

    Made by :func:`start_hub`. ``spec`` is what to pass as ``--can``. ``stop()`` ends the
    server (idempotent); also a context manager.
    """

    def __init__(self, process: subprocess.Popen[bytes], host: str, port: int,
                 log_file: IO[bytes] | None) -> None:
        self._process = process
        self.host = host
        self.port = port
        self._log_file = log_file

    @property
    def spec(self) -> str:
        """``remote:ws://HOST:PORT/``: the ``--can`` spec that joins this hub."""
        return f"remote:ws://{self.host}:{self.port}/"

    @property
    def pid(self) -> int:
        return self._process.pid

    def running(self) -> bool:
        return self._process.poll() is None

    def stop(self, timeout_s: float = 5.0) -> None:
        """Terminate the server (SIGTERM, then SIGKILL after ``timeout_s``)."""
        if self._process.poll() is None:
            self._process.terminate()
            try:
                self._process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait(timeout_s)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def __enter__(self) -> CanHub:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"CanHub(spec={self.spec!r}, pid={self.pid}, running={self.running()})"


def start_hub(port: int = 0, host: str = "127.0.0.1", *, timeout_s: float = 10.0,
              log_path: str | os.PathLike[str] | None = None) -> CanHub:
    """Start a loopback CAN hub and wait until it accepts connections.

    ``port=0`` picks a free port. ``host`` must be a loopback address. The server's own log
    (one line per client connecting) goes to ``log_path`` or is discarded. Raises ValueError
    for a non-loopback host and CanBusError when the server exits or does not listen within
    ``timeout_s`` (for example a port in use).
    """
    if not _is_loopback(host):
        raise ValueError(f"the CAN hub binds to loopback only, not {host!r}")
    attempts = 3 if port == 0 else 1
    last_error = ""
    for _ in range(attempts):
        chosen = port or _free_port(host)
        if not _port_free(host, chosen):
            # Checked first: otherwise the readiness probe below would find the other listener.
            last_error = f"port {host}:{chosen} is already in use"
            continue
        log_file: IO[bytes] | None = open(log_path, "ab") if log_path is not None else None
        cmd = [sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
               "--host", host, "--port", str(chosen)]
        process = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                   stderr=log_file if log_file is not None else subprocess.PIPE)
        hub = CanHub(process, host, chosen, log_file)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if process.poll() is not None:
                err = b""
                if process.stderr is not None:
                    err = process.stderr.read()
                last_error = (f"hub exited with code {process.returncode}: "
                              f"{err.decode(errors='replace').strip().splitlines()[-1:]}")
                break
            try:
                socket.create_connection((host, chosen), timeout=0.5).close()
            except OSError:
                time.sleep(0.02)
                continue
            if process.stderr is not None:
                # Nobody reads the pipe from here on: drain it so the server never blocks.
                threading.Thread(target=_drain, args=(process.stderr,), daemon=True).start()
            log.info("CAN hub listening on %s (pid %d)", hub.spec, process.pid)
            return hub
        else:
            last_error = f"hub did not accept connections on {host}:{chosen} in {timeout_s} s"
        hub.stop()
    raise CanBusError(f"cannot start the CAN hub: {last_error}")


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def _drain(stream: IO[bytes]) -> None:
    with contextlib.suppress(OSError, ValueError):
        while stream.read(65536):
            pass


# --------------------------------------------------------------------------------------------
# Log files


class CanLogWriter:
    """Writes CAN frames to a python-can log file, the format chosen by the suffix (.asc, .blf).

    Thread-safe. ``write(msg)`` logs a received or sent :class:`can.Message` (set
    ``msg.is_rx = False`` for sent ones; .asc shows the direction). Open it with
    :meth:`open` (or as a context manager); close it with :meth:`close` so the file is complete
    (a .blf is unreadable until closed). Raises ValueError for another suffix.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if self.path.suffix.lower() not in LOG_SUFFIXES:
            raise ValueError(f"CAN log {self.path}: suffix must be one of {LOG_SUFFIXES}")
        self._writer: Any = None
        self._lock = threading.Lock()
        self.frames_written = 0
        self._asc = False
        self._asc_channels: dict[str | int | None, str] = {}
        self._asc_middles: dict[tuple[str | int | None, int, bool, int], str] = {}

    def open(self) -> CanLogWriter:
        import can

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = can.Logger(str(self.path))
        self._asc = type(self._writer) is can.ASCWriter
        return self

    def write(self, msg: can.Message) -> None:
        with self._lock:
            if self._writer is None:
                return
            self._writer.on_message_received(msg)
            self.frames_written += 1

    def write_frame(self, can_id: int, data: bytes, timestamp: float, *, tx: bool,
                    channel: str | int | None = None) -> None:
        """Log a DroneCAN frame (extended ID, a data frame); ``timestamp`` in seconds (Unix
        epoch is what log viewers expect); ``channel`` as ``can.Message.channel``.

        The same bytes as :meth:`write` of the equivalent ``can.Message`` (tested against
        python-can's writer), but for .asc, once the writer has its header, the line is
        formatted here without building the message: the CAN log is on the control loop's
        path (a frame each way per period)."""
        with self._lock:
            writer = self._writer
            if writer is None:
                return
            if self._asc and writer.header_written:
                key = (channel, can_id, tx, len(data))
                middle = self._asc_middles.get(key)
                if middle is None:
                    ch = self._asc_channels.get(channel)
                    if ch is None:
                        ch = self._asc_channels[channel] = self._asc_channel(channel, writer)
                    # everything between the time and the data bytes, made once per key
                    middle = self._asc_middles[key] = (
                        f" {ch}  {f'{can_id:X}x':<15} {'Tx' if tx else 'Rx':<4} "
                        f"d {len(data):x} ")
                started = writer.started
                rel = timestamp - started if timestamp >= started else timestamp
                writer.file.write(f"{rel: 9.6f}{middle}{data.hex(' ').upper()}\n")
                self.frames_written += 1
                return
        import can

        self.write(can.Message(timestamp=timestamp, arbitration_id=can_id, data=data,
                               is_extended_id=True, is_rx=not tx, channel=channel))

    @staticmethod
    def _asc_channel(channel: str | int | None, writer: Any) -> str:
        from can.util import channel2int

        n = channel2int(channel)
        return str(writer.channel if n is None else n + 1)  # as python-can's ASCWriter

    def close(self) -> None:
        with self._lock:
            if self._writer is not None:
                self._writer.stop()
                self._writer = None

    def __enter__(self) -> CanLogWriter:
        if self._writer is None:
            self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def read_can_log(path: str | os.PathLike[str]) -> Iterator[can.Message]:
    """The frames of a python-can log file (.asc, .blf, ...), in file order."""
    import can

    reader: Any = can.LogReader(str(path))
    try:
        yield from reader
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


# --------------------------------------------------------------------------------------------
# DroneCAN port


@dataclass(frozen=True, slots=True)
class PortCounters:
    """Counts of a :class:`DroneCanPort`: frames and transfers sent, send failures, and the
    receive side's :class:`protocol.dronecan.RxCounters`; ``rx_errors`` counts polls that
    the bus failed (for example a hub that went away)."""

    tx_transfers: int
    tx_frames: int
    tx_errors: int
    rx_errors: int
    rx: dronecan.RxCounters


class DroneCanPort:
    """One DroneCAN node's view of a bus: send broadcasts, poll decoded transfers.

    ``bus`` is any python-can bus (the port does not open it; :meth:`open` does both).
    ``node_id`` 1..127 is the source of everything sent; frames from that node coming back
    (a bus with ``receive_own_messages``) are dropped. Transfer IDs are kept per data type.
    ``log``, if given, gets every frame sent and received. Send and receive failures (a hub
    gone away, a full queue: whatever the backend raises) are counted and logged, never raised;
    bad frames received are counted in ``counters.rx``. Not thread-safe: use it from one thread.
    """

    def __init__(self, bus: can.BusABC, node_id: int, *, log: CanLogWriter | None = None,
                 owns_bus: bool = False, transfer_timeout_s: float = 1.0) -> None:
        if not 1 <= node_id <= dronecan.NODE_ID_MAX:
            raise ValueError(f"node ID {node_id} outside 1..{dronecan.NODE_ID_MAX}")
        self.bus = bus
        self.node_id = node_id
        self.log = log
        self._owns_bus = owns_bus
        self._rx = dronecan.Reassembler(local_node_id=node_id,
                                        transfer_timeout_s=transfer_timeout_s)
        self._tids: dict[int, int] = {}
        self._tx_transfers = 0
        self._tx_frames = 0
        self._tx_errors = 0
        self._rx_errors = 0
        # the UDP loopback bus's frame paths (batched sends, no can.Message) where it is the bus
        # and no python-can filters are set (recv_frames does not apply them)
        self._send_extended: Callable[[list[dronecan.Frame]], None] | None = getattr(
            bus, "send_extended", None)
        self._recv_frames: Callable[..., list[Any]] | None = (
            getattr(bus, "recv_frames", None) if not getattr(bus, "filters", None) else None)
        self._recv_extended: Callable[[], tuple[int, bytes] | bool] | None = (
            getattr(bus, "recv_extended", None) if self._recv_frames is not None else None)

    @classmethod
    def open(cls, spec: str, node_id: int, *, log_path: str | os.PathLike[str] | None = None,
             transfer_timeout_s: float = 1.0) -> DroneCanPort:
        """Open the bus of ``spec`` (and the log file) and make a port that owns both.
        Raises ValueError / CanBusError as :func:`open_bus`."""
        bus = open_bus(spec)
        writer = CanLogWriter(log_path).open() if log_path is not None else None
        return cls(bus, node_id, log=writer, owns_bus=True,
                   transfer_timeout_s=transfer_timeout_s)

    @property
    def counters(self) -> PortCounters:
        return PortCounters(self._tx_transfers, self._tx_frames, self._tx_errors,
                            self._rx_errors, self._rx.counters)

    def send(self, message: dronecan.AnyMessage,
             priority: int = dronecan.DEFAULT_PRIORITY) -> bool:
        """Broadcast ``message``; True when every frame was handed to the bus.

        Raises ValueError only for a priority outside 0..31 (a programming error)."""
        import can

        dtid = message.DATA_TYPE_ID
        tid = self._tids.get(dtid, 0)
        self._tids[dtid] = dronecan.next_transfer_id(tid)
        frames = dronecan.encode_transfer(message, priority, self.node_id, tid)
        if self._send_extended is not None:
            ok = self.send_frames(frames)
            if ok:
                self._tx_transfers += 1
            return ok
        for can_id, data in frames:
            msg = can.Message(timestamp=time.time(), arbitration_id=can_id, data=data,
                              is_extended_id=True, is_rx=False)
            try:
                self.bus.send(msg)
            except Exception as exc:  # backends raise CanError, OSError, their own errors...
                self._tx_errors += 1
                if self._tx_errors == 1 or self._tx_errors % 1000 == 0:
                    log.warning("CAN send failed (%d so far): %s", self._tx_errors, exc)
                return False
            self._tx_frames += 1
            if self.log is not None:
                self.log.write(msg)
        self._tx_transfers += 1
        return True

    def encode(self, message: dronecan.AnyMessage,
               priority: int = dronecan.DEFAULT_PRIORITY) -> list[dronecan.Frame]:
        """The frames of the next transfer of ``message`` (its transfer ID is used up), for
        :meth:`send_frames`, which can batch the frames of several messages and ports."""
        dtid = message.DATA_TYPE_ID
        tid = self._tids.get(dtid, 0)
        self._tids[dtid] = dronecan.next_transfer_id(tid)
        self._tx_transfers += 1
        return dronecan.encode_transfer(message, priority, self.node_id, tid)

    def send_frames(self, frames: list[dronecan.Frame]) -> bool:
        """Send extended data frames ``(can_id, data)`` in order; on the UDP loopback bus in
        one datagram (up to its batch size). True when every frame was handed to the bus;
        failures are counted and logged as :meth:`send`'s."""
        batch = self._send_extended
        if batch is None:
            import can

            for can_id, data in frames:
                try:
                    self.bus.send(can.Message(timestamp=time.time(), arbitration_id=can_id,
                                              data=data, is_extended_id=True, is_rx=False))
                except Exception as exc:  # backends raise CanError, OSError, their own errors
                    self._count_tx_error(exc)
                    return False
                self._tx_frames += 1
                if self.log is not None:
                    self.log.write_frame(can_id, data, time.time(), tx=True)
            return True
        from protocol.canloop import MAX_BATCH

        for k in range(0, len(frames), MAX_BATCH):
            chunk = frames[k:k + MAX_BATCH]
            try:
                batch(chunk)
            except Exception as exc:
                self._count_tx_error(exc)
                return False
            self._tx_frames += len(chunk)
            if self.log is not None:
                now = time.time()
                for can_id, data in chunk:
                    self.log.write_frame(can_id, data, now, tx=True)
        return True

    def _count_tx_error(self, exc: BaseException) -> None:
        self._tx_errors += 1
        if self._tx_errors == 1 or self._tx_errors % 1000 == 0:
            log.warning("CAN send failed (%d so far): %s", self._tx_errors, exc)

    def poll(self, timeout_s: float = 0.0, max_frames: int = 1000, *,
             stop_after: Callable[[int], bool] | None = None
             ) -> list[dronecan.ReceivedTransfer]:
        """Read the frames waiting on the bus (waiting up to ``timeout_s`` for the first one),
        at most ``max_frames``, and return the transfers they complete. Transfer timestamps
        are ``time.monotonic()`` at reception. Receive errors are counted, not raised.
        ``stop_after``: on the UDP loopback bus, stop reading after a datagram holding a frame
        whose CAN ID it accepts (see ``UdpLoopbackBus.recv_frames``); ignored elsewhere."""
        if self._recv_extended is not None and stop_after is not None:
            return self._poll_single(timeout_s, stop_after)
        if self._recv_frames is not None:
            return self._poll_frames(timeout_s, stop_after)
        done: list[dronecan.ReceivedTransfer] = []
        wait = timeout_s
        for _ in range(max_frames):
            try:
                msg = self.bus.recv(wait)
            except Exception as exc:  # e.g. can_remote's WebsocketClosed when the hub is gone
                self._count_rx_error(exc)
                break
            if msg is None:
                break
            wait = 0.0
            if self.log is not None:
                self.log.write(msg)
            transfer = self._rx.feed(msg.arbitration_id, msg.data, time.monotonic(),
                                     is_extended=msg.is_extended_id,
                                     is_data_frame=not (msg.is_remote_frame
                                                        or msg.is_error_frame))
            if transfer is not None:
                done.append(transfer)
        return done

    def _poll_single(self, timeout_s: float, stop_after: Callable[[int], bool]
                     ) -> list[dronecan.ReceivedTransfer]:
        """:meth:`poll` with ``stop_after`` on the UDP loopback bus, fused for single-frame
        datagrams (a RawCommand per period): each datagram that is one extended data frame goes
        straight from the socket to the reassembler (``UdpLoopbackBus.recv_extended``: no
        :class:`Frame`, no list of frames); anything else takes :meth:`_poll_frames`. The same
        frames are read and fed in the same order as there, so the same transfers come out."""
        recv = self._recv_extended
        assert recv is not None
        done: list[dronecan.ReceivedTransfer] = []
        try:
            got = recv()
            if got is False and timeout_s > 0.0:
                import select

                if select.select([self.bus.fileno()], [], [], timeout_s)[0]:
                    got = recv()
        except Exception as exc:
            self._count_rx_error(exc)
            return done
        feed = self._rx.feed
        logger = self.log
        while True:
            if got is False:
                return done
            if got is True:  # something else: the general path takes it from here
                return done + self._poll_frames(0.0, stop_after)
            can_id, data = got
            if logger is not None:
                logger.write_frame(can_id, data, time.time(), tx=False,
                                   channel=getattr(self.bus, "channel", None))
            transfer = feed(can_id, data, time.monotonic())
            if transfer is not None:
                done.append(transfer)
            if stop_after(can_id):
                return done
            try:
                got = recv()
            except Exception as exc:
                self._count_rx_error(exc)
                return done

    def _count_rx_error(self, exc: Exception) -> None:
        """Count a failed receive (e.g. can_remote's WebsocketClosed when the hub is gone); log
        the first and every 1000th."""
        self._rx_errors += 1
        if self._rx_errors == 1 or self._rx_errors % 1000 == 0:
            log.warning("CAN receive failed (%d so far): %s", self._rx_errors, exc)

    def _poll_frames(self, timeout_s: float, stop_after: Callable[[int], bool] | None
                     ) -> list[dronecan.ReceivedTransfer]:
        """:meth:`poll` on the UDP loopback bus: its frames without ``can.Message`` objects."""
        recv = self._recv_frames
        assert recv is not None
        try:
            frames = recv(stop_after)
            if not frames and timeout_s > 0.0:
                import select

                if select.select([self.bus.fileno()], [], [], timeout_s)[0] or \
                        getattr(self.bus, "pending", False):
                    frames = recv(stop_after)
        except Exception as exc:
            self._count_rx_error(exc)
            return []
        if not frames:
            return []
        done: list[dronecan.ReceivedTransfer] = []
        now = time.monotonic()
        feed = self._rx.feed
        logger = self.log
        wall = time.time() if logger is not None else 0.0
        channel = getattr(self.bus, "channel", None)
        for frame, own in frames:
            data_frame = not (frame.is_remote_frame or frame.is_error_frame)
            if logger is not None:
                if data_frame and frame.is_extended_id:
                    logger.write_frame(frame.arbitration_id, frame.data, wall, tx=own,
                                       channel=channel)
                else:
                    import can

                    logger.write(can.Message(
                        timestamp=wall, arbitration_id=frame.arbitration_id,
                        is_extended_id=frame.is_extended_id,
                        is_remote_frame=frame.is_remote_frame,
                        is_error_frame=frame.is_error_frame, dlc=frame.dlc, data=frame.data,
                        channel=channel, is_rx=not own, check=False))
            transfer = feed(frame.arbitration_id, frame.data, now,
                            is_extended=frame.is_extended_id, is_data_frame=data_frame)
            if transfer is not None:
                done.append(transfer)
        return done

    def close(self) -> None:
        """Shut the bus down (if the port opened it) and close the log (idempotent)."""
        if self._owns_bus:
            self._owns_bus = False
            try:
                self.bus.shutdown()
            except Exception as exc:  # a remote bus whose hub is gone fails to say goodbye
                log.info("CAN bus shutdown: %s", exc)
                import can

                with contextlib.suppress(Exception):
                    can.BusABC.shutdown(self.bus)  # mark it shut down (no retry in __del__)
        if self.log is not None:
            self.log.close()

    def __enter__(self) -> DroneCanPort:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
