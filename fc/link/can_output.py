"""The flight controller's CAN side: DroneCAN ESC commands out, ESC health and telemetry in.

`CanOutput` is driven by `fc.process.FlightController`:

- :meth:`CanOutput.send_motors` on every control step (the hot path): one
  ``uavcan.equipment.esc.RawCommand`` with the same four motor commands as the MAVLink
  HIL_ACTUATOR_CONTROLS, scaled 0..8191 (all zero while disarmed), at priority
  :data:`RAW_COMMAND_PRIORITY` (7, as ArduPilot sends it; PX4 uses 5), and our
  ``uavcan.protocol.NodeStatus`` once per second of simulation time.
- :meth:`CanOutput.service` after every control step and on idle ticks: reads the bus without
  blocking, tracks every ESC node's NodeStatus and every ESC index's ``esc.Status``, and returns
  ``(MAV_SEVERITY, text)`` events for STATUSTEXT when an ESC node comes online, goes offline
  or comes back.
- :meth:`CanOutput.esc_status_message`: a MAVLink ESC_STATUS (common, id 291) with the rpm,
  voltage and current of ESC indices 0..3, at most at :data:`ESC_STATUS_RATE_HZ` of simulation
  time.

Offline rule (DroneCAN: a node is offline after 3 s without its NodeStatus), on two clocks:
the simulation clock while telemetry flows (so lockstep at any speed behaves the same: a node
publishing at 1 Hz of simulation time is never declared offline because the simulation runs
slowly), and the wall clock only while the simulation clock stands still (a dead or frozen
simulator takes its ESC nodes with it; its clock stops, so the simulation-time rule alone would
never fire). Precisely: offline when ``t_sim - t_sim_last > 3 s``, or when
``t_wall - t_wall_last > 3 s`` and the simulation time has not advanced for
:data:`SIM_FROZEN_S` of wall time.

Bus failures never raise out of the hot path (:class:`protocol.canbus.DroneCanPort` counts them).
"""

from __future__ import annotations

import logging
import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mavlink

from protocol import dronecan as dc

if TYPE_CHECKING:
    from protocol.canbus import DroneCanPort

__all__ = [
    "ESC_STATUS_RATE_HZ",
    "NODE_STATUS_PRIORITY",
    "RAW_COMMAND_PRIORITY",
    "CanOutput",
    "CanOutputError",
    "EscNode",
    "EscTelemetry",
    "MAVLink_esc_status_message",
    "encode_raw_command_payload",
]

log = logging.getLogger(__name__)

RAW_COMMAND_PRIORITY = 7
"""DroneCAN priority of RawCommand: 7, as ArduPilot sends it (PX4's UAVCAN v0 driver uses 5).
Both are well above NodeStatus and esc.Status, so commands win arbitration."""
NODE_STATUS_PRIORITY = 24
"""Priority of our NodeStatus: libcanard's ``LOW`` (24), as node status is usually sent."""
NODE_STATUS_PERIOD_S = 1.0
ESC_OFFLINE_S = dc.NodeStatus.OFFLINE_TIMEOUT_S
SIM_FROZEN_S = 1.0
"""Wall-clock seconds without the simulation time advancing after which the wall-clock
offline rule applies (see the module docstring)."""
ESC_STATUS_RATE_HZ = 10.0
MAX_ESCS = 4

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6

_HEALTH_NAMES = ("OK", "WARNING", "ERROR", "CRITICAL")


class CanOutputError(ValueError):
    """The CAN bus could not be opened (bad spec, no such interface, hub not reachable)."""


# ---------------------------------------------------------------------------------------------
# MAVLink ESC_STATUS (common.xml id 291; missing from pymavlink 2.4.50's generated common)


class MAVLink_esc_status_message(mavlink.MAVLink_message):  # noqa: N801 - pymavlink's naming
    """ESC_STATUS (291): ``index`` of the first ESC, ``time_usec`` (us, simulation time),
    ``rpm`` int32[4] (rev/min), ``voltage`` float[4] (V), ``current`` float[4] (A).

    Laid out as pymavlink's generator would (wire order by field size, CRC extra 10, computed
    with ``pymavlink.generator.mavparse`` from the common.xml definition).
    """

    id = 291
    msgname = "ESC_STATUS"
    fieldnames = ["index", "time_usec", "rpm", "voltage", "current"]
    ordered_fieldnames = ["time_usec", "rpm", "voltage", "current", "index"]
    fieldtypes = ["uint8_t", "uint64_t", "int32_t", "float", "float"]
    fielddisplays_by_name: dict[str, str] = {}
    fieldenums_by_name: dict[str, str] = {}
    fieldunits_by_name: dict[str, str] = {"time_usec": "us", "rpm": "rpm", "voltage": "V",
                                          "current": "A"}
    native_format = bytearray(b"<QiffB")
    orders = [4, 0, 1, 2, 3]
    lengths = [1, 4, 4, 4, 1]
    array_lengths = [0, 4, 4, 4, 0]
    crc_extra = 10
    unpacker = struct.Struct("<Q4i4f4fB")
    instance_field = None
    instance_offset = -1

    def __init__(self, index: int, time_usec: int, rpm: list[int], voltage: list[float],
                 current: list[float]) -> None:
        mavlink.MAVLink_message.__init__(self, self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self._instance_field = None
        self._instance_offset = -1
        self.index = index
        self.time_usec = time_usec
        self.rpm = rpm
        self.voltage = voltage
        self.current = current

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.time_usec, *self.rpm, *self.voltage, *self.current,
                                     self.index)
        packed: bytes = self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)
        return packed

    @classmethod
    def decode_payload(cls, payload: bytes) -> MAVLink_esc_status_message:
        """From a (possibly zero-trimmed MAVLink 2) payload; for tests and tools."""
        raw = payload + bytes(cls.unpacker.size - len(payload))
        v = cls.unpacker.unpack(raw)
        return cls(v[16], v[0], list(v[1:5]), list(v[5:9]), list(v[9:13]))


# ---------------------------------------------------------------------------------------------
# State


@dataclass(frozen=True, slots=True)
class EscTelemetry:
    """The last esc.Status of one ESC index: ``rpm`` rev/min, ``voltage`` V, ``current`` A,
    ``temperature`` K, ``error_count``; ``node_id`` that sent it; ``t_sim`` s when received."""

    esc_index: int
    node_id: int
    rpm: int
    voltage: float
    current: float
    temperature: float
    error_count: int
    power_rating_pct: int
    t_sim: float


@dataclass(slots=True)
class EscNode:
    """What we know of one node that sends esc.Status or NodeStatus (an ESC node)."""

    node_id: int
    online: bool
    last_sim: float  # s, simulation time of its last NodeStatus
    last_wall: float  # s, monotonic wall clock of its last NodeStatus
    uptime_sec: int = 0
    health: int = 0
    mode: int = 0
    offline_events: int = 0


def encode_raw_command_payload(raw: tuple[int, int, int, int]) -> bytes:
    """The 7-byte DroneCAN payload of a four-command RawCommand (values 0..8191, not checked).

    Same bytes as ``RawCommand(raw).encode()`` (tested), without the dataclass and bit writer:
    each int14 is its low 8 bits then its top 6 bits, MSB-first, 56 bits in all.
    """
    a, b, c, d = raw
    acc = (
        ((a & 0xFF) << 48) | (((a >> 8) & 0x3F) << 42)
        | ((b & 0xFF) << 34) | (((b >> 8) & 0x3F) << 28)
        | ((c & 0xFF) << 20) | (((c >> 8) & 0x3F) << 14)
        | ((d & 0xFF) << 6) | ((d >> 8) & 0x3F)
    )
    return acc.to_bytes(7, "big")


def _to_raw(u: float) -> int:
    # unit_to_raw inlined: clamp to [0, 1] (NaN -> 0), scale, round
    if u > 0.0:
        return 8191 if u >= 1.0 else round(u * 8191)
    return 0


class CanOutput:
    """DroneCAN ESC commands, ESC health and telemetry for the flight-controller process.

    Args:
        spec: the bus, ``INTERFACE:CHANNEL`` (see :func:`protocol.canbus.parse_can_spec`).
        node_id: our DroneCAN node ID, 1..127 (default 10).
        log_path: log every CAN frame sent and received to this ``.asc``/``.blf`` file.
        raw_command_priority: DroneCAN priority of RawCommand (default 7, ArduPilot's).

    No I/O here; :meth:`open` opens the bus. Raises ValueError for a node ID out of range.
    """

    def __init__(self, spec: str, node_id: int = 10, log_path: Path | None = None, *,
                 raw_command_priority: int = RAW_COMMAND_PRIORITY) -> None:
        if not 1 <= node_id <= dc.NODE_ID_MAX:
            raise CanOutputError(f"--can-node-id {node_id} outside 1..{dc.NODE_ID_MAX}")
        self.spec = spec
        self.node_id = node_id
        self.log_path = log_path
        self.port: DroneCanPort | None = None
        self._raw_can_id = dc.make_can_id(raw_command_priority, dc.RawCommand.DATA_TYPE_ID,
                                          node_id)
        self._raw_tid = 0
        self._message_cls: Any = None
        self._bus_send: Any = None
        self._bus_send_frames: Any = None
        self._bus_send_prepared: Any = None
        self._raw_head = b""
        self._log_write: Any = None
        self._log_frame: Any = None
        self._next_node_status = 0.0
        self.commands_sent = 0
        self.command_errors = 0
        self.nodes: dict[int, EscNode] = {}
        self.escs: dict[int, EscTelemetry] = {}
        self._next_esc_status = 0.0
        self._last_t_sim = -math.inf
        self._t_sim_advanced_wall: float | None = None

    # -- life cycle ----------------------------------------------------------------------------
    def open(self) -> CanOutput:
        """Open the bus (and the log file).

        Raises:
            CanOutputError (a ValueError): bad spec, ``none``, or a bus that cannot open; the
                message says why.
            OSError: the log file cannot be created.
        """
        import can

        from protocol.canbus import CanBusError, DroneCanPort

        try:
            self.port = DroneCanPort.open(self.spec, self.node_id, log_path=self.log_path)
        except (CanBusError, ValueError) as exc:
            raise CanOutputError(f"--can: {exc}") from exc
        self._message_cls = can.Message
        self._bus_send = self.port.bus.send
        # the UDP loopback bus takes frames without can.Message objects (protocol/canloop.py)
        self._bus_send_frames = getattr(self.port.bus, "send_extended", None)
        # ... and the RawCommand's datagram as its fixed header + the 8 data bytes
        self._bus_send_prepared = getattr(self.port.bus, "send_prepared", None)
        if self._bus_send_prepared is not None:
            from protocol.canloop import encode_extended

            self._raw_head = encode_extended(self._raw_can_id, bytes(8))[:-8]
        self._log_write = self.port.log.write if self.port.log is not None else None
        self._log_frame = self.port.log.write_frame if self.port.log is not None else None
        log.info("CAN: node %d on %s%s", self.node_id, self.spec,
                 f", logging to {self.log_path}" if self.log_path else "")
        return self

    def close(self) -> None:
        """Close the bus and the log (idempotent)."""
        if self.port is not None:
            self.port.close()
            self.port = None
            self._bus_send = None
            self._bus_send_frames = None
            self._bus_send_prepared = None
            self._log_write = None
            self._log_frame = None

    def __enter__(self) -> CanOutput:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the hot path --------------------------------------------------------------------------
    def send_motors(self, motors: tuple[float, float, float, float], armed: bool,
                    t_sim: float) -> None:
        """Send one RawCommand (``motors`` in 0..1, PX4 order; zeros when not ``armed``) and,
        once per second of simulation time ``t_sim`` (s), our NodeStatus. Never raises for bus
        failures (counted in ``command_errors`` and the port's counters)."""
        send = self._bus_send
        if send is None:
            return
        if armed:
            m0, m1, m2, m3 = motors
            payload = encode_raw_command_payload((_to_raw(m0), _to_raw(m1), _to_raw(m2),
                                                  _to_raw(m3)))
        else:
            payload = b"\x00\x00\x00\x00\x00\x00\x00"
        tid = self._raw_tid
        self._raw_tid = (tid + 1) & 0x1F
        data = payload + bytes((0xC0 | tid,))
        frames = self._bus_send_frames
        try:
            if self._bus_send_prepared is not None:  # = send_extended([(can_id, data)])
                self._bus_send_prepared(self._raw_head + data, 1)
            elif frames is not None:
                frames([(self._raw_can_id, data)])
            else:
                msg = self._message_cls(timestamp=time.time(), arbitration_id=self._raw_can_id,
                                        data=data, is_extended_id=True, is_rx=False)
                send(msg)
        except Exception as exc:  # backends raise CanError, OSError, their own errors
            self.command_errors += 1
            if self.command_errors == 1 or self.command_errors % 1000 == 0:
                log.warning("CAN RawCommand send failed (%d so far): %s", self.command_errors,
                            exc)
        else:
            self.commands_sent += 1
            if self._log_frame is not None:
                self._log_frame(self._raw_can_id, data, time.time(), tx=True)
        if t_sim >= self._next_node_status or t_sim < self._next_node_status - 2.0:
            # (the second test: simulation time went backwards, e.g. a restarted simulator)
            self._next_node_status = math.floor(t_sim / NODE_STATUS_PERIOD_S + 1.0)
            self._send_node_status(t_sim)

    def _send_node_status(self, t_sim: float) -> None:
        if self.port is None:
            return
        uptime = min(max(int(t_sim), 0), 2**32 - 1)
        self.port.send(dc.NodeStatus(uptime, dc.NodeStatus.HEALTH_OK,
                                     dc.NodeStatus.MODE_OPERATIONAL), NODE_STATUS_PRIORITY)

    # -- receiving -----------------------------------------------------------------------------
    def receive_fd(self) -> int | None:
        """A descriptor that is readable whenever :meth:`service` has frames to read, where the
        bus has one that says so exactly (the UDP loopback bus, which :meth:`service` drains);
        None otherwise. A caller that waits on it passes ``read=False`` to :meth:`service`
        when the descriptor was not readable, saving a receive call per control step."""
        bus = getattr(self.port, "bus", None)
        if bus is None or not hasattr(bus, "recv_frames"):
            return None
        try:
            fd: int = bus.fileno()
        except Exception:  # python-can raises NotImplementedError where there is none
            return None
        # the caller reads whenever fd is readable, so the bus's membership news is read then;
        # the bus need not look for it before each send (a system call per RawCommand)
        bus.sync_before_send = False
        return fd

    def service(self, t_sim: float, t_wall: float, read: bool = True) -> list[tuple[int, str]]:
        """Read what the bus holds (non-blocking; not with ``read=False``), update the ESC nodes
        and telemetry, and return ``(MAV_SEVERITY, text)`` events: an ESC node online, offline
        (see the module docstring for the rule), back online, or reporting a non-OK health.

        ``t_sim``: simulation time, s; ``t_wall``: ``time.monotonic()``, s.
        """
        port = self.port
        if port is None:
            return []
        if t_sim != self._last_t_sim or self._t_sim_advanced_wall is None:
            if t_sim < self._last_t_sim - 1.0:  # a new simulation: forget the old clocks
                for node in self.nodes.values():
                    node.last_sim = t_sim
            self._last_t_sim = t_sim
            self._t_sim_advanced_wall = t_wall
        events: list[tuple[int, str]] = []
        for tr in port.poll(0.0) if read else ():
            msg = tr.message
            if isinstance(msg, dc.EscStatus):
                self._on_esc_status(msg, tr.source_node_id, t_sim)
            elif isinstance(msg, dc.NodeStatus):
                self._on_node_status(msg, tr.source_node_id, t_sim, t_wall, events)
        frozen = t_wall - self._t_sim_advanced_wall >= SIM_FROZEN_S
        for node in self.nodes.values():
            if not node.online:
                continue
            if t_sim - node.last_sim > ESC_OFFLINE_S or (
                frozen and t_wall - node.last_wall > ESC_OFFLINE_S
            ):
                node.online = False
                node.offline_events += 1
                events.append((MAV_SEVERITY_CRITICAL,
                               f"ESC node {node.node_id} offline{self._indices(node.node_id)}: "
                               f"no NodeStatus for {ESC_OFFLINE_S:g} s"))
        return events

    def _indices(self, node_id: int) -> str:
        idx = sorted(e.esc_index for e in self.escs.values() if e.node_id == node_id)
        return f" (ESC {','.join(str(i) for i in idx)})" if idx else ""

    def _on_esc_status(self, msg: dc.EscStatus, node_id: int, t_sim: float) -> None:
        self.escs[msg.esc_index] = EscTelemetry(
            msg.esc_index, node_id, msg.rpm, msg.voltage, msg.current, msg.temperature,
            msg.error_count, msg.power_rating_pct, t_sim)

    def _on_node_status(self, msg: dc.NodeStatus, node_id: int, t_sim: float, t_wall: float,
                        events: list[tuple[int, str]]) -> None:
        if node_id == self.node_id:
            return
        node = self.nodes.get(node_id)
        if node is None:
            node = self.nodes[node_id] = EscNode(node_id, True, t_sim, t_wall, msg.uptime_sec,
                                                 msg.health, msg.mode)
            events.append((MAV_SEVERITY_INFO, f"CAN node {node_id} online"))
        else:
            if not node.online:
                node.online = True
                events.append((MAV_SEVERITY_NOTICE,
                               f"ESC node {node_id} back online{self._indices(node_id)}"))
            node.last_sim = t_sim
            node.last_wall = t_wall
            node.uptime_sec = msg.uptime_sec
            node.mode = msg.mode
        if msg.health != node.health:
            if msg.health != dc.NodeStatus.HEALTH_OK:
                sev = MAV_SEVERITY_CRITICAL if msg.health >= 2 else MAV_SEVERITY_WARNING
                events.append((sev, f"CAN node {node_id} health {_HEALTH_NAMES[msg.health]}"))
            node.health = msg.health

    # -- telemetry to the ground station -------------------------------------------------------
    def esc_status_message(self, t_sim: float) -> MAVLink_esc_status_message | None:
        """ESC_STATUS for ESC indices 0..3 (zeros for an index never heard from), at most
        :data:`ESC_STATUS_RATE_HZ` per second of simulation time ``t_sim`` (s); None when not
        due or when no esc.Status has been received yet."""
        if not self.escs:
            return None
        if t_sim < self._next_esc_status:
            if t_sim >= self._next_esc_status - 1.0:
                return None
            # simulation time went backwards (a new simulation): restart the schedule
        period = 1.0 / ESC_STATUS_RATE_HZ
        self._next_esc_status = (math.floor(t_sim / period) + 1.0) * period
        rpm = [0, 0, 0, 0]
        volt = [0.0, 0.0, 0.0, 0.0]
        amp = [0.0, 0.0, 0.0, 0.0]
        for i in range(MAX_ESCS):
            e = self.escs.get(i)
            if e is not None:
                rpm[i], volt[i], amp[i] = e.rpm, e.voltage, e.current
        return MAVLink_esc_status_message(0, int(round(t_sim * 1e6)), rpm, volt, amp)

    @property
    def online_nodes(self) -> list[int]:
        return sorted(n.node_id for n in self.nodes.values() if n.online)
