"""The simulator's DroneCAN ESC nodes and the choice of motor-command source.

Node layout: one DroneCAN node per motor, as real CAN ESCs are. ESC ``i`` (PX4 rotor order,
0-based) is node :data:`ESC_NODE_BASE` ``+ i`` (21..24), takes ``cmd[i]`` of every
``uavcan.equipment.esc.RawCommand`` (its array position is its ESC index), and publishes its own
``uavcan.equipment.esc.Status`` (``esc_index = i``, rpm from the simulated rotor speed) at
:data:`ESC_STATUS_RATE_HZ` and its own ``uavcan.protocol.NodeStatus`` at 1 Hz, both of
simulation time. On the wire that is exactly four ESC nodes; in the process the four nodes share
one bus connection (one :class:`protocol.canbus.DroneCanPort` per node for the node ID and its
transfer IDs, one receive path), so a RawCommand is read and decoded once, not four times.

:class:`ActuatorSelector` (pure: no bus, no clock) decides what the rotors get each period:

- ``mavlink``: the HIL_ACTUATOR_CONTROLS values only;
- ``can``: the RawCommand values only;
- ``auto``: CAN while the last RawCommand is at most the ESC timeout old (simulation time),
  MAVLink otherwise; every change of source is logged and counted.

Whichever source is chosen, it times out as an ESC does: no command for ``esc_timeout_s`` of
simulation time and the rotors spin down. RawCommand carries no arming flag: the ESCs run while
any command is above zero (the flight controller sends zeros when disarmed).

Lockstep pacing with CAN: HIL_ACTUATOR_CONTROLS still paces the clock (its ``time_usec`` says
which period it answers; RawCommand carries no time). The flight controller sends exactly one
RawCommand per control step, right after the HIL_ACTUATOR_CONTROLS, so when the clock message
for period ``k`` has arrived, :meth:`CanEscs.wait_command` waits (a bounded wall-clock time, and
only while CAN commands are fresh) for the RawCommand of that step, recognised by its transfer
ID: ``(k + offset) mod 32``, the offset learnt from the first RawCommand and re-learnt when the
expected one does not come. ``cut_mavlink_at_s`` (the ``--cut-mavlink-actuators-at`` test hook)
ignores the MAVLink motor values from that simulation time on while the messages keep pacing.
"""

from __future__ import annotations

import logging
import math
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from protocol import dronecan as dc

if TYPE_CHECKING:
    import can

    from protocol.canbus import CanLogWriter, DroneCanPort
    from sitl.vehicle import Vehicle

__all__ = [
    "ACTUATOR_MODES",
    "ESC_NODE_BASE",
    "ESC_STATUS_RATE_HZ",
    "ActuatorSelector",
    "CanEscs",
    "EscModel",
    "LOCKSTEP_WAIT_S",
]

log = logging.getLogger(__name__)

ACTUATOR_MODES = ("mavlink", "can", "auto")
ESC_NODE_BASE = 21
"""ESC ``i`` is DroneCAN node ``ESC_NODE_BASE + i`` (21..24)."""
ESC_COUNT = 4
ESC_STATUS_RATE_HZ = 10.0
"""esc.Status per ESC per second of simulation time."""
NODE_STATUS_PERIOD_S = 1.0
ESC_STATUS_PRIORITY = 16
NODE_STATUS_PRIORITY = 24
LOCKSTEP_WAIT_S = 0.02
"""Lockstep: the longest wall-clock wait for the RawCommand of a period, s."""

RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)


def _is_raw_command(can_id: int) -> bool:
    return (can_id >> 8) & 0xFFFF == dc.RawCommand.DATA_TYPE_ID

Command4 = tuple[float, float, float, float]
ZERO4: Command4 = (0.0, 0.0, 0.0, 0.0)


# ---------------------------------------------------------------------------------------------
# The source of the motor commands (pure)


class ActuatorSelector:
    """Chooses the rotor commands each period from the MAVLink and CAN sources.

    Args:
        mode: ``mavlink``, ``can`` or ``auto`` (see the module docstring).
        esc_timeout_s: simulation seconds without a command after which a source is stale
            (and, with no fresh source left, the rotors spin down).
        cut_mavlink_at_s: from this simulation time on, MAVLink motor values are ignored (a
            test hook; None = never).
        cut_can_s: ``(start, end)`` simulation seconds during which RawCommands are ignored
            (a test hook for failover to MAVLink and back; None = never).

    ``source`` is the source in use (``mavlink``, ``can`` or ``none``), ``switches`` counts
    changes of it, ``switch_log`` lists ``(t_us, from, to)``, ``applied`` is what the last
    :meth:`select` returned. Raises ValueError for a bad mode
    or timeout.
    """

    def __init__(self, mode: str = "mavlink", esc_timeout_s: float = 0.1,
                 cut_mavlink_at_s: float | None = None,
                 cut_can_s: tuple[float, float] | None = None) -> None:
        if mode not in ACTUATOR_MODES:
            raise ValueError(f"--actuators must be one of {', '.join(ACTUATOR_MODES)}, "
                             f"got {mode!r}")
        if not (math.isfinite(esc_timeout_s) and esc_timeout_s > 0):
            raise ValueError(f"ESC timeout must be positive, got {esc_timeout_s!r}")
        if cut_mavlink_at_s is not None and not (cut_mavlink_at_s >= 0
                                                 and math.isfinite(cut_mavlink_at_s)):
            raise ValueError(f"--cut-mavlink-actuators-at must be >= 0 s, got "
                             f"{cut_mavlink_at_s!r}")
        if cut_can_s is not None and not (0 <= cut_can_s[0] < cut_can_s[1]
                                          and math.isfinite(cut_can_s[1])):
            raise ValueError(f"--cut-can-actuators needs 0 <= START < END, got {cut_can_s!r}")
        self._cut_can_us = None if cut_can_s is None else (int(round(cut_can_s[0] * 1e6)),
                                                           int(round(cut_can_s[1] * 1e6)))
        self.can_cut_commands = 0  # RawCommands ignored (the CAN cut)
        self.mode = mode
        self._timeout_us = int(round(esc_timeout_s * 1e6))
        self._cut_us = None if cut_mavlink_at_s is None else int(round(cut_mavlink_at_s * 1e6))
        self.source = "none"
        self.switches = 0
        self.switch_log: list[tuple[int, str, str]] = []
        self.mavlink_cut_periods = 0  # periods in which MAVLink values were ignored (the cut)
        self._mav_held: tuple[Command4, bool] = (ZERO4, False)
        self._mav_last_us: int | None = None
        self.can_command: Command4 = ZERO4
        self.can_last_us: int | None = None
        self.applied: tuple[Command4, bool] = (ZERO4, False)  # what the last select returned

    def on_can_command(self, command: Sequence[float], t_us: int) -> None:
        """A RawCommand (already in 0..1, ESC order) taken at simulation time ``t_us``."""
        cut = self._cut_can_us
        if cut is not None and cut[0] <= t_us < cut[1]:
            self.can_cut_commands += 1
            return
        self.can_command = (float(command[0]), float(command[1]), float(command[2]),
                            float(command[3]))
        self.can_last_us = t_us

    def can_fresh(self, t_us: int) -> bool:
        last = self.can_last_us
        return last is not None and t_us - last <= self._timeout_us

    def select(self, t_us: int, mav_command: Command4, mav_armed: bool,
               mav_last_us: int | None) -> tuple[Command4, bool]:
        """The ``(commands, armed)`` the rotors get in the period starting at ``t_us`` (us).

        ``mav_command``/``mav_armed``: the last HIL_ACTUATOR_CONTROLS values; ``mav_last_us``:
        the simulation time it was accepted (None: never).
        """
        cut = self._cut_us
        if cut is not None and t_us >= cut:
            self.mavlink_cut_periods += 1
        elif mav_last_us is not None:
            self._mav_held = (mav_command, mav_armed)
            self._mav_last_us = mav_last_us
        mav_fresh = self._mav_last_us is not None and t_us - self._mav_last_us <= self._timeout_us
        mode = self.mode
        if mode == "mavlink":
            source = "mavlink" if mav_fresh else "none"
        elif mode == "can":
            source = "can" if self.can_fresh(t_us) else "none"
        else:
            source = "can" if self.can_fresh(t_us) else "mavlink" if mav_fresh else "none"
        if source != self.source:
            self.switches += 1
            self.switch_log.append((t_us, self.source, source))
            log.info("actuators (%s): source %s -> %s at t=%.3f s (switch %d)", mode,
                     self.source, source, t_us * 1e-6, self.switches)
            self.source = source
        if source == "mavlink":
            applied = self._mav_held
        elif source == "can":
            c = self.can_command
            applied = (c, c[0] > 0.0 or c[1] > 0.0 or c[2] > 0.0 or c[3] > 0.0)
        else:
            applied = (ZERO4, False)
        self.applied = applied
        return applied


# ---------------------------------------------------------------------------------------------
# What an ESC reports (pure)


@dataclass(frozen=True, slots=True)
class EscModel:
    """A simple electrical model for esc.Status: battery ``voltage_v`` V (constant, 4S nominal),
    ``temperature_k`` K (constant), current from shaft power ``k_m * omega^3`` over
    ``efficiency`` at the battery voltage."""

    voltage_v: float = 15.2
    temperature_k: float = 308.15
    efficiency: float = 0.8

    def status(self, vehicle: Vehicle, esc_index: int, omega_rad_s: float, command: float,
               error_count: int = 0) -> dc.EscStatus:
        """esc.Status of ESC ``esc_index`` with its rotor at ``omega_rad_s`` (rad/s, >= 0) and
        its command ``command`` (0..1, reported as the power rating in percent)."""
        w = max(omega_rad_s, 0.0)
        power_w = vehicle.k_m * w * w * w
        current = power_w / (self.efficiency * self.voltage_v)
        return dc.EscStatus.saturated(rpm=w * RAD_S_TO_RPM, voltage=self.voltage_v,
                                      current=current, temperature=self.temperature_k,
                                      power_rating_pct=100.0 * command, esc_index=esc_index,
                                      error_count=error_count)


# ---------------------------------------------------------------------------------------------
# The ESC nodes on a bus (I/O)


@dataclass
class CanEscStats:
    """Counters of :class:`CanEscs`."""

    raw_commands: int = 0  # RawCommand transfers received
    raw_short: int = 0  # RawCommands with fewer than four commands (missing ones read 0)
    lockstep_waits: int = 0  # periods that waited for their RawCommand
    lockstep_timeouts: int = 0  # ... and did not get the expected one in time
    lockstep_resyncs: int = 0  # transfer-ID offset re-learnt
    status_sent: int = 0
    node_status_sent: int = 0
    #: lockstep: wall-clock s from the period's HIL_ACTUATOR_CONTROLS being handled to its
    #: RawCommand being read (0 when it was already there); the first 200,000 periods
    lags_s: array[float] = field(default_factory=lambda: array("d"))

    def lag_percentiles(self) -> tuple[float, float] | None:
        """(median, p90) of ``lags_s``, s; None without samples."""
        if not self.lags_s:
            return None
        xs = sorted(self.lags_s)
        return xs[len(xs) // 2], xs[min(len(xs) - 1, (9 * len(xs)) // 10)]


class CanEscs:
    """Four simulated DroneCAN ESC nodes on one bus connection.

    Args:
        spec: ``INTERFACE:CHANNEL`` (see :func:`protocol.canbus.parse_can_spec`).
        vehicle: for the electrical model (``k_m``).
        node_base: node ID of ESC 0; ESC ``i`` is ``node_base + i``.
        status_rate_hz: esc.Status per ESC per simulated second.
        log_path: log every frame to this ``.asc``/``.blf`` file.
        bus: an already opened python-can bus to use instead of ``spec`` (tests); not closed.

    No I/O until :meth:`open`. Bus failures are counted by the ports, never raised.
    """

    def __init__(self, spec: str, vehicle: Vehicle, *, node_base: int = ESC_NODE_BASE,
                 status_rate_hz: float = ESC_STATUS_RATE_HZ, log_path: str | None = None,
                 model: EscModel | None = None, bus: can.BusABC | None = None) -> None:
        if not 1 <= node_base <= dc.NODE_ID_MAX - ESC_COUNT + 1:
            raise ValueError(f"ESC node IDs {node_base}..{node_base + ESC_COUNT - 1} outside "
                             f"1..{dc.NODE_ID_MAX}")
        if not (math.isfinite(status_rate_hz) and status_rate_hz > 0):
            raise ValueError(f"esc.Status rate must be positive, got {status_rate_hz!r}")
        self.spec = spec
        self.vehicle = vehicle
        self.node_ids = tuple(node_base + i for i in range(ESC_COUNT))
        self.model = model or EscModel()
        self.stats = CanEscStats()
        self._status_period_us = int(round(1e6 / status_rate_hz))
        self._log_path = log_path
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._log: CanLogWriter | None = None
        self.ports: list[DroneCanPort] = []
        self.command: tuple[float, float, float, float] = ZERO4
        self.last_tid: int | None = None
        self._offset: int | None = None
        self._next_status_us = 0
        self._next_node_status_us = 0

    # -- life cycle ----------------------------------------------------------------------------
    def open(self) -> CanEscs:
        """Open the bus (unless one was given) and the log.

        Raises:
            ValueError: a bad spec, or a bus that cannot open (the message says why).
            OSError: the log file cannot be created.
        """
        from protocol.canbus import CanBusError, CanLogWriter, DroneCanPort, open_bus

        if self._given_bus is not None:
            bus = self._given_bus
        else:
            try:
                bus = open_bus(self.spec)
            except CanBusError as exc:
                raise ValueError(str(exc)) from exc
        self._bus = bus
        if self._log_path is not None:
            self._log = CanLogWriter(self._log_path).open()
        # One port per node (its node ID and transfer IDs); the first one also receives.
        self.ports = [DroneCanPort(bus, nid, log=self._log) for nid in self.node_ids]
        return self

    def close(self) -> None:
        """Shut the bus down (if we opened it) and close the log (idempotent)."""
        bus, self._bus = self._bus, None
        self.ports = []
        if bus is not None and self._given_bus is None:
            try:
                bus.shutdown()
            except Exception as exc:  # a remote bus whose hub is gone fails to say goodbye
                log.info("CAN bus shutdown: %s", exc)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> CanEscs:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- receiving -----------------------------------------------------------------------------
    def _take(self, transfers: list[dc.ReceivedTransfer], expect: int | None
              ) -> tuple[bool, dc.ReceivedTransfer | None]:
        """(found the expected transfer ID, the transfer to apply) among ``transfers``."""
        chosen: dc.ReceivedTransfer | None = None
        for tr in transfers:
            if isinstance(tr.message, dc.RawCommand):
                self.stats.raw_commands += 1
                if expect is not None and tr.transfer_id == expect:
                    return True, tr
                chosen = tr
        return False, chosen

    def _apply(self, tr: dc.ReceivedTransfer) -> None:
        assert isinstance(tr.message, dc.RawCommand)
        cmd = tr.message.cmd
        if len(cmd) < ESC_COUNT:
            self.stats.raw_short += 1
            cmd = cmd + (0,) * (ESC_COUNT - len(cmd))
        full = dc.RAW_COMMAND_FULL_SCALE  # dc.raw_to_unit, inlined: negative (reverse) reads 0
        c0, c1, c2, c3 = cmd[:4]
        self.command = (0.0 if c0 <= 0 else 1.0 if c0 >= full else c0 / full,
                        0.0 if c1 <= 0 else 1.0 if c1 >= full else c1 / full,
                        0.0 if c2 <= 0 else 1.0 if c2 >= full else c2 / full,
                        0.0 if c3 <= 0 else 1.0 if c3 >= full else c3 / full)
        self.last_tid = tr.transfer_id

    def poll(self) -> bool:
        """Read what the bus holds (non-blocking); True when a RawCommand came (the newest is
        in ``command``)."""
        if not self.ports:
            return False
        # the FC sends one RawCommand datagram per step: stop reading after it (no receive
        # call spent on finding the queue empty); anything after it is read next period
        _, tr = self._take(self.ports[0].poll(0.0, stop_after=_is_raw_command), None)
        if tr is None:
            return False
        self._apply(tr)
        return True

    def wait_command(self, period_index: int, timeout_s: float = LOCKSTEP_WAIT_S) -> bool:
        """Lockstep: the RawCommand of period ``period_index`` (see the module docstring), read
        within ``timeout_s`` of wall clock; True when one came (then it is in ``command``).

        On a timeout the newest RawCommand that did come (if any) is applied and the
        transfer-ID offset re-learnt from it.
        """
        if not self.ports:
            return False
        port = self.ports[0]
        t0 = time.monotonic()
        self.stats.lockstep_waits += 1
        expect = None if self._offset is None else (period_index + self._offset) & 0x1F
        # stop after a RawCommand datagram (the fused single-frame path of the UDP loopback
        # bus; the rest stays queued for the loop below or the next period)
        found, newest = self._take(port.poll(0.0, stop_after=_is_raw_command), expect)
        if not found:
            deadline = time.monotonic() + timeout_s
            while True:
                if newest is not None and expect is None:
                    found = True  # nothing to match against yet: the first one is ours
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                hit, tr = self._take(port.poll(remaining, stop_after=_is_raw_command), expect)
                if tr is not None:
                    newest = tr
                if hit:
                    found = True
                    break
        if newest is None:
            self.stats.lockstep_timeouts += 1
            return False
        if not found:
            self.stats.lockstep_timeouts += 1
        elif len(self.stats.lags_s) < 200_000:
            self.stats.lags_s.append(time.monotonic() - t0)
        if not found or self._offset is None:
            if self._offset is not None:
                self.stats.lockstep_resyncs += 1
            self._offset = (newest.transfer_id - period_index) & 0x1F
        self._apply(newest)
        return True

    # -- publishing ----------------------------------------------------------------------------
    def publish(self, t_us: int, rotor_speed: Sequence[float], commands: Sequence[float]) -> None:
        """Send what is due at simulation time ``t_us`` (us): each ESC's NodeStatus (1 Hz) and
        esc.Status (``status_rate_hz``) with its rotor speed ``rotor_speed[i]`` (rad/s) and its
        command ``commands[i]`` (0..1)."""
        ports = self.ports
        if not ports:
            return
        if t_us < self._next_node_status_us - 2_000_000:  # time went backwards: restart
            self._next_node_status_us = self._next_status_us = 0
        # what is due goes out together: on the UDP loopback bus one datagram for all four
        # nodes (a real bus would carry the same frames back to back)
        frames: list[dc.Frame] = []
        if t_us >= self._next_node_status_us:
            self._next_node_status_us = (t_us // 1_000_000 + 1) * 1_000_000
            uptime = t_us // 1_000_000
            for port in ports:
                frames += port.encode(dc.NodeStatus(uptime, dc.NodeStatus.HEALTH_OK,
                                                    dc.NodeStatus.MODE_OPERATIONAL),
                                      NODE_STATUS_PRIORITY)
                self.stats.node_status_sent += 1
        if t_us >= self._next_status_us:
            p = self._status_period_us
            self._next_status_us = (t_us // p + 1) * p
            model, vehicle = self.model, self.vehicle
            for i, port in enumerate(ports):
                frames += port.encode(model.status(vehicle, i, rotor_speed[i], commands[i]),
                                      ESC_STATUS_PRIORITY)
                self.stats.status_sent += 1
        if frames:
            ports[0].send_frames(frames)

    def summary(self) -> str:
        s = self.stats
        lag = s.lag_percentiles()
        lag_text = "" if lag is None else (f", RawCommand after HIL_ACTUATOR_CONTROLS: median "
                                           f"{lag[0] * 1e6:.0f} us, p90 {lag[1] * 1e6:.0f} us")
        return (f"CAN ESC nodes {self.node_ids[0]}..{self.node_ids[-1]}: RawCommands "
                f"{s.raw_commands}, lockstep waits {s.lockstep_waits} (timeouts "
                f"{s.lockstep_timeouts}, resyncs {s.lockstep_resyncs}){lag_text}, esc.Status "
                f"sent {s.status_sent}")
