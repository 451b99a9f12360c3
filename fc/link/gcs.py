"""The ground-station side of the flight controller: what it answers and what it streams.

No sockets here: `GcsProtocol.handle()` takes a decoded message and returns the messages to send
back (to the sender, or to every ground station), and `GcsProtocol.streams()` returns the
periodic telemetry that is due. The process (fc/process.py) moves the bytes.

Notes on what ground stations send (see docs/INTEROP.md):

- SET_ATTITUDE_TARGET may carry the MAVLink 2 ``thrust_body`` extension (MAVSDK sends it);
  the installed common.xml lacks it and pymavlink drops the extra payload bytes, so it is
  ignored here, as PX4 ignores it for multicopters: the collective comes from ``thrust``.
- MAV_CMD_REQUEST_MESSAGE: a message we can build is sent after an ACCEPTED ACK; a message we
  know but cannot send now (HOME_POSITION: no position estimate, so no home; attitude before
  the first telemetry) is DENIED, as PX4 does; anything else is UNSUPPORTED.
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from fc.core import (
    AUTO_LAND,
    AUTO_TAKEOFF,
    MAV_SEVERITY_WARNING,
    FlightCore,
    MainMode,
    Sticks,
)
from fc.params.store import ParamStore
from fc.params.table import ParamError
from geometry import quaternion as qm

log = logging.getLogger(__name__)

Msg = Any  # a pymavlink MAVLink_message

# AUTOPILOT_VERSION capability bits (MAV_PROTOCOL_CAPABILITY)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
)

# SET_ATTITUDE_TARGET type_mask bits
ATT_IGNORE_ROLL_RATE = 1
ATT_IGNORE_PITCH_RATE = 2
ATT_IGNORE_YAW_RATE = 4
ATT_IGNORE_THRUST = 64
ATT_IGNORE_ATTITUDE = 128

DEFAULT_INTERVALS_US = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,  # PX4 streams it; MAVSDK asks for it
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20_000,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 20_000,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 100_000,
    # what the law asked for (normalized torques and thrust); 2000 us = every control step
    mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET: 20_000,
    # altitude AMSL and above home (the simulator's, see docs/FLIGHT_CONTROLLER.md): what a
    # ground station needs for MAV_CMD_NAV_TAKEOFF's AMSL param7; sent once there is one
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 200_000,
    # the simulator's battery (sitl/battery.py), once it has sent one
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1_000_000,
}
WALL_CLOCK_STREAMS = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
}
# Messages MAV_CMD_REQUEST_MESSAGE may name that we know but cannot always send: DENIED then.
# HOME_POSITION: there is no position estimate, so no home (PX4 denies it until home is set).
KNOWN_UNAVAILABLE = {
    mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
}
UINT16_MAX = 65535
INT16_MAX = 32767  # MANUAL_CONTROL: this axis is not used

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload): header offsets, the NAK opcode, error codes
FTP_OP_NAK = 129
FTP_ERR_FAIL = 1
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
FTP_OP_OPEN_FILE_RO = 4
FTP_OP_LIST_DIRECTORY = 3
FTP_OP_TERMINATE_SESSION = 1
FTP_OP_RESET_SESSIONS = 2
FTP_PAYLOAD_LEN = 251

# SYS_STATUS: what exists here. No geofence: its health bit is set (no fence, so no breach;
# MAVProxy says "fence breach" for a health bit that is clear) and never present or enabled.
SENSORS_PRESENT = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
)
SENSORS_ALTITUDE = (
    mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
)
SENSORS_RC = mavlink.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
HEALTHY_ABSENT = mavlink.MAV_SYS_STATUS_GEOFENCE
SENSOR_BATTERY = mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
STATUSTEXT_CHUNK = 50  # characters per STATUSTEXT

_INT_TYPES = {
    # MAV_PARAM_TYPE -> struct format of the value in the low bytes of the little-endian word
    mavlink.MAV_PARAM_TYPE_UINT8: "<Bxxx",
    mavlink.MAV_PARAM_TYPE_INT8: "<bxxx",
    mavlink.MAV_PARAM_TYPE_UINT16: "<Hxx",
    mavlink.MAV_PARAM_TYPE_INT16: "<hxx",
    mavlink.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink.MAV_PARAM_TYPE_INT32: "<i",
}


def encode_param_value(value: float, is_int: bool) -> tuple[float, int]:
    """PX4's bytewise encoding: integers travel as their int32 bits in the float field."""
    if is_int:
        bits = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        return bits, mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_REAL32


def float32_decimal(value: float) -> float:
    """The shortest decimal that is the same float32 as ``value`` (0.800000011920929 -> 0.8).

    A PARAM_SET carries a float32; keeping its exact binary value would put digits nobody
    typed into the parameter file. The result encodes to the very same float32 bits.
    Non-finite values and values outside the float32 range are returned unchanged.
    """
    if not math.isfinite(value):
        return value
    try:
        bits = struct.pack("<f", value)
    except OverflowError:
        return value
    for digits in range(1, 10):
        candidate = float(f"{value:.{digits}g}")
        if struct.pack("<f", candidate) == bits:
            return candidate
    return float(struct.unpack("<f", bits)[0])


def decode_param_value(value: float, param_type: int, is_int: bool) -> float:
    """Inverse of `encode_param_value` for an incoming PARAM_SET.

    Integer types are read bytewise (PX4, MAVProxy for PX4 and MAVSDK): the value sits in the
    low bytes of the 32-bit word, signed or not as the type says. A REAL32 is taken as the
    shortest decimal of its float32 (see `float32_decimal`).
    """
    fmt = _INT_TYPES.get(param_type)
    if is_int and fmt is not None:
        return float(struct.unpack(fmt, struct.pack("<f", value))[0])
    return float32_decimal(float(value))


def _i16(x: float) -> int:
    return max(-32768, min(32767, int(round(x))))


def param_id_text(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


@dataclass
class LinkCounters:
    """What the ground-station link refused (visible in SYS_STATUS and STATUSTEXT)."""

    refused_setpoints: int = 0
    refused_params: int = 0
    foreign_target: int = 0
    unsupported_commands: int = 0
    by_kind: dict[str, int] = field(default_factory=dict)


class GcsProtocol:
    """Answers ground stations and decides which periodic messages are due.

    Args:
        core: the flight core (modes, arming, targets).
        store: the parameter store (the core's params are refreshed from it on change).
        system_id: our MAVLink system ID.
        on_params_changed: called after an accepted PARAM_SET (the process saves the file).
    """

    def __init__(
        self,
        core: FlightCore,
        store: ParamStore,
        system_id: int = 1,
        component_id: int = 1,
        on_params_changed: Callable[[], None] | None = None,
        bad_packet_count: Callable[[], int] | None = None,
        autopilot: int = mavlink.MAV_AUTOPILOT_GENERIC,
    ) -> None:
        self.core = core
        self.store = store
        #: HEARTBEAT autopilot: GENERIC (default) or PX4 (MAVProxy then decodes integer
        #: parameters bytewise and knows PX4's mode names; see docs/FLIGHT_CONTROLLER.md)
        self.autopilot = autopilot
        self.system_id = system_id
        self.component_id = component_id
        self.on_params_changed = on_params_changed
        self.bad_packet_count = bad_packet_count or (lambda: 0)
        self.counters = LinkCounters()
        self.intervals_us = dict(DEFAULT_INTERVALS_US)
        self._next_due: dict[int, float] = {}
        # earliest due time of any stream per clock: `streams()` returns at once before them
        self._gate_sim = -math.inf
        self._gate_wall = -math.inf
        self._last_state: tuple[bool, int, int] | None = None  # HEARTBEAT at once on change
        # the last setpoint received outside OFFBOARD: flown once OFFBOARD is entered
        self._pending: tuple[qm.Quat, float | None, qm.Vec3] | None = None
        self._statustext_id = 0
        #: the simulator's last BATTERY_STATUS (None: no battery, reported absent)
        self.battery: Msg | None = None

    # -- helpers -------------------------------------------------------------------------------
    def _for_us(self, msg: Msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, self.component_id)

    def _ack(self, msg: Msg, result: int) -> Msg:
        return mavlink.MAVLink_command_ack_message(
            msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def statustext(self, severity: int, text: str) -> Msg:
        """One STATUSTEXT; a text longer than 50 characters is the first chunk of
        `statustexts` (use that to send it whole)."""
        return self.statustexts(severity, text)[0]

    def statustexts(self, severity: int, text: str) -> list[Msg]:
        """STATUSTEXT, split the MAVLink 2 way when longer than 50 characters: every chunk
        carries the same nonzero ``id`` and its ``chunk_seq`` (0, 1, ...); a chunk shorter
        than 50 characters (NUL-padded) ends the text, so a text of a multiple of 50
        characters gets an empty last chunk. A text that fits is one message with id 0."""
        raw = text.encode("ascii", "replace")
        if len(raw) <= STATUSTEXT_CHUNK:
            return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
        self._statustext_id = self._statustext_id % UINT16_MAX + 1
        chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")
        return [
            mavlink.MAVLink_statustext_message(severity, c, self._statustext_id, i & 0xFF)
            for i, c in enumerate(chunks)
        ]

    def _texts(self, severity: int, text: str, to_sender: bool) -> list[tuple[Msg, bool]]:
        return [(m, to_sender) for m in self.statustexts(severity, text)]

    def param_value(self, name: str) -> Msg | None:
        entry = self.store.entry(name)
        if entry is None:
            return None
        value, ptype = encode_param_value(entry.value, entry.spec.is_int)
        return mavlink.MAVLink_param_value_message(
            name.encode("ascii"), value, ptype, len(self.store), entry.index
        )

    # -- incoming ------------------------------------------------------------------------------
    def handle(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        """React to one message from a ground station.

        Returns (message, to_sender_only) pairs: True = reply to the sender, False = broadcast.
        """
        kind = msg.get_type()
        handler = _HANDLERS.get(kind)
        if handler is None:
            return []
        return handler(self, msg, t_sim, t_wall)

    def _on_command(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        cmd = msg.command
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        out: list[tuple[Msg, bool]] = []
        result = mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                ok, reason = self.core.arm(t_wall, force=(p[1] == 21196.0))
                if not ok:
                    result = mavlink.MAV_RESULT_DENIED
                    out += self._texts(mavlink.MAV_SEVERITY_CRITICAL, reason, False)
            elif p[0] == 0.0:
                self.core.disarm()
            else:
                result = mavlink.MAV_RESULT_DENIED
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            base = int(p[0]) if math.isfinite(p[0]) else 0
            if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = mavlink.MAV_RESULT_DENIED
                out += self._texts(MAV_SEVERITY_WARNING, "Only custom modes", True)
            else:
                main = int(p[1]) if math.isfinite(p[1]) else -1
                sub = int(p[2]) if math.isfinite(p[2]) else -1
                was = self.core.main_mode
                core = self.core
                timeout = core.config.setpoint_timeout_s
                stale = (
                    self._pending is None
                    or t_sim - core.last_setpoint_sim > timeout
                    and t_wall - core.last_setpoint_wall > timeout
                )
                if main == MainMode.OFFBOARD and was != MainMode.OFFBOARD and stale:
                    # as PX4: OFFBOARD only with a live setpoint stream
                    ok, reason = False, "OFFBOARD refused: no setpoint stream"
                else:
                    ok, reason = core.set_mode(main, sub)
                if not ok:
                    result = mavlink.MAV_RESULT_DENIED
                    out += self._texts(MAV_SEVERITY_WARNING, reason, True)
                elif main == MainMode.OFFBOARD and was != MainMode.OFFBOARD:
                    # fly the setpoint streamed before the switch; the stream must keep coming
                    if self._pending is not None:
                        pq, pthrust, pff = self._pending
                        self.core.set_target(pq, pthrust, pff, t_sim=t_sim, t_wall=t_wall)
                    self._pending = None
                    self.core.last_setpoint_sim = max(self.core.last_setpoint_sim, t_sim)
                    self.core.last_setpoint_wall = max(self.core.last_setpoint_wall, t_wall)
        elif cmd in (mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND):
            if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
                # param7: AMSL altitude as PX4 reads it (COMMAND_INT carries it in z)
                p7 = msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z
                ok, reason = self.core.takeoff(float(p7))
            else:
                ok, reason = self.core.land()
            if not ok:
                result = mavlink.MAV_RESULT_DENIED
                out += self._texts(MAV_SEVERITY_WARNING, reason, True)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            interval = p[1]
            if msg_id not in DEFAULT_INTERVALS_US or not math.isfinite(interval):
                result = mavlink.MAV_RESULT_DENIED
            elif interval == -1:
                self.intervals_us[msg_id] = 0
            elif interval == 0:
                self.intervals_us[msg_id] = DEFAULT_INTERVALS_US[msg_id]
            elif interval < 1000 or interval > 60e6:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self.intervals_us[msg_id] = int(interval)
                self._next_due.pop(msg_id, None)
            self._gate_sim = self._gate_wall = -math.inf
        elif cmd in (
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        ):
            msg_id = mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
                msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            reply = self.make_message(msg_id, t_sim)
            if reply is None:
                known = msg_id in KNOWN_UNAVAILABLE
                result = mavlink.MAV_RESULT_DENIED if known else mavlink.MAV_RESULT_UNSUPPORTED
                if not known:
                    self.counters.unsupported_commands += 1
            else:
                out.append((self._ack(msg, result), True))
                out.append((reply, True))
                return out
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
            self.counters.unsupported_commands += 1
        out.insert(0, (self._ack(msg, result), True))
        return out

    def _on_set_attitude_target(
        self, msg: Msg, t_sim: float, t_wall: float
    ) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        mask = msg.type_mask
        core = self.core
        q = core.target.q
        if not mask & ATT_IGNORE_ATTITUDE:
            try:
                q = qm.validate_unit(tuple(msg.q), tolerance=0.05)
            except ValueError as exc:
                self.counters.refused_setpoints += 1
                return self._texts(MAV_SEVERITY_WARNING, f"Setpoint refused: {exc}", True)
        thrust: float | None = core.target.thrust
        if not mask & ATT_IGNORE_THRUST:
            t = msg.thrust
            if not (math.isfinite(t) and 0.0 <= t <= 1.0):
                self.counters.refused_setpoints += 1
                return [
                    (
                        self.statustext(
                            MAV_SEVERITY_WARNING, f"Setpoint refused: thrust {t:g} not in [0,1]"
                        ),
                        True,
                    )
                ]
            thrust = float(t)
        rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        ignore = (ATT_IGNORE_ROLL_RATE, ATT_IGNORE_PITCH_RATE, ATT_IGNORE_YAW_RATE)
        ff = tuple(0.0 if mask & bit else float(r) for r, bit in zip(rates, ignore, strict=True))
        if not all(math.isfinite(r) and abs(r) < 50.0 for r in ff):
            self.counters.refused_setpoints += 1
            return [
                (self.statustext(MAV_SEVERITY_WARNING, "Setpoint refused: bad body rates"), True)
            ]
        if core.main_mode != MainMode.OFFBOARD:
            # PX4 accepts the stream before OFFBOARD (needed to enter it) but does not fly it.
            core.last_setpoint_sim, core.last_setpoint_wall = t_sim, t_wall
            self._pending = (q, thrust, (ff[0], ff[1], ff[2]))
            return []
        core.set_target(q, thrust, (ff[0], ff[1], ff[2]), t_sim=t_sim, t_wall=t_wall)
        return []

    def _on_manual_control(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        """MANUAL_CONTROL as PX4 reads it: x pitch, y roll, r yaw in [-1000, 1000], z thrust in
        [0, 1000]; INT16_MAX marks an unused axis (roll, pitch, yaw: centred). A value out of
        range or an unused thrust axis is refused and counted."""
        if msg.target not in (0, self.system_id):
            self.counters.foreign_target += 1
            return []
        axes = []
        for v in (msg.x, msg.y, msg.r):
            axes.append(0.0 if v == INT16_MAX else v / 1000.0)
        z = msg.z
        if z == INT16_MAX or not 0 <= z <= 1000 or not all(-1.0 <= a <= 1.0 for a in axes):
            self.counters.refused_setpoints += 1
            self.counters.by_kind["MANUAL_CONTROL"] = (
                self.counters.by_kind.get("MANUAL_CONTROL", 0) + 1
            )
            return []
        pitch, roll, yaw = axes
        self.core.on_manual_control(
            Sticks(roll=roll, pitch=pitch, thrust=z / 1000.0, yaw=yaw), t_sim=t_sim, t_wall=t_wall
        )
        return []

    def _on_file_transfer(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        """MAVLink FTP is not implemented: every request gets a NAK at once (as PX4 answers
        what it cannot do), so a ground station falls back to PARAM_REQUEST_LIST instead of
        waiting for its timeout (MAVProxy: about 12 s). The NAK echoes the sequence number
        plus one, the session and the request's opcode; its one data byte is the error:
        FileNotFound for opening or listing, UnknownCommand for anything else."""
        if msg.target_system not in (0, self.system_id) or msg.target_component not in (
            0, self.component_id
        ):
            self.counters.foreign_target += 1
            return []
        req = bytes(msg.payload)
        if len(req) < 12:
            return []
        seq = req[0] | (req[1] << 8)
        session, opcode = req[2], req[3]
        if opcode in (FTP_OP_OPEN_FILE_RO, FTP_OP_LIST_DIRECTORY):
            err = FTP_ERR_FILE_NOT_FOUND
        elif opcode in (FTP_OP_TERMINATE_SESSION, FTP_OP_RESET_SESSIONS):
            err = FTP_ERR_FAIL  # no session was ever opened
        else:
            err = FTP_ERR_UNKNOWN_COMMAND
        reply = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_OP_NAK, 1, opcode,
                            0, 0, 0) + bytes([err])
        payload = list(reply + bytes(FTP_PAYLOAD_LEN - len(reply)))
        return [
            (
                mavlink.MAVLink_file_transfer_protocol_message(
                    0, msg.get_srcSystem(), msg.get_srcComponent(), payload
                ),
                True,
            )
        ]

    def _on_param_request_list(
        self, msg: Msg, t_sim: float, t_wall: float
    ) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        out = []
        for name in self.store.names:
            pv = self.param_value(name)
            if pv is not None:
                out.append((pv, True))
        return out

    def _on_param_request_read(
        self, msg: Msg, t_sim: float, t_wall: float
    ) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        if msg.param_index >= 0:
            entry = self.store.entry(int(msg.param_index))
        else:
            entry = self.store.entry(param_id_text(msg.param_id))
        if entry is None:
            self.counters.refused_params += 1
            return []
        pv = self.param_value(entry.spec.name)
        return [(pv, True)] if pv is not None else []

    def _on_param_set(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        name = param_id_text(msg.param_id)
        spec = self.store.spec(name)
        if spec is None:
            self.counters.refused_params += 1
            return self._texts(MAV_SEVERITY_WARNING, f"Unknown parameter {name}", True)
        value = decode_param_value(msg.param_value, msg.param_type, spec.is_int)
        out: list[tuple[Msg, bool]] = []
        try:
            self.store.set(name, value)
        except ParamError as exc:
            self.counters.refused_params += 1
            out += self._texts(MAV_SEVERITY_WARNING, f"Refused {exc}", True)
        else:
            self.core.set_params(self.store.attitude)
            self.core.set_config(self.store.config)
            if self.on_params_changed is not None:
                self.on_params_changed()
        pv = self.param_value(name)
        assert pv is not None
        # The new (or kept) value goes to every ground station, as PX4 does.
        out.insert(0, (pv, False))
        return out

    def _on_mission_request_list(
        self, msg: Msg, t_sim: float, t_wall: float
    ) -> list[tuple[Msg, bool]]:
        if not self._for_us(msg):
            self.counters.foreign_target += 1
            return []
        mission_type = getattr(msg, "mission_type", 0)
        return [
            (
                mavlink.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, mission_type
                ),
                True,
            )
        ]

    def _on_ping(self, msg: Msg, t_sim: float, t_wall: float) -> list[tuple[Msg, bool]]:
        if msg.target_system != 0:
            return []  # a reply to someone's ping, not a request
        reply = mavlink.MAVLink_ping_message(
            msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return [(reply, True)]

    # -- outgoing ------------------------------------------------------------------------------
    def heartbeat(self) -> Msg:
        core = self.core
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if core.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if core.main_mode == MainMode.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        elif core.main_mode == MainMode.AUTO:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if core.armed else mavlink.MAV_STATE_STANDBY
        if core.telemetry_lost and core.last_telemetry_wall is not None:
            status = mavlink.MAV_STATE_CRITICAL
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR,
            self.autopilot,
            base,
            core.custom_mode,
            status,
            3,
        )

    def make_message(self, msg_id: int, t_sim: float) -> Msg | None:
        """Build one message by ID (for streams and MAV_CMD_REQUEST_MESSAGE); None if unknown."""
        core = self.core
        t_ms = int(t_sim * 1000) & 0xFFFFFFFF
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink.MAVLink_autopilot_version_message(
                CAPABILITIES, 0x01000000, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 1
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            present = SENSORS_PRESENT
            if core.vertical is not None:
                present |= SENSORS_ALTITUDE
            if core.sticks is not None:
                present |= SENSORS_RC
            enabled = present
            health = present if not core.telemetry_lost else 0
            if core.sticks_lost:
                health &= ~SENSORS_RC
            health |= HEALTHY_ABSENT
            errors = self.bad_packet_count()
            c = self.counters
            refused = c.refused_setpoints + c.refused_params + c.foreign_target
            # without a battery: voltage UINT16_MAX, current and remaining -1 (MAVLink's "not
            # sent"), no BATTERY_STATUS and no battery sensor bit
            volt, amps, pct = UINT16_MAX, -1, -1
            bat = self.battery
            if bat is not None:
                present |= SENSOR_BATTERY
                enabled |= SENSOR_BATTERY
                if bat.charge_state < mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL:
                    health |= SENSOR_BATTERY
                cells = [v for v in bat.voltages if v != UINT16_MAX]
                volt = min(UINT16_MAX - 1, sum(cells))
                amps, pct = bat.current_battery, bat.battery_remaining
            return mavlink.MAVLink_sys_status_message(
                present,
                enabled,
                health,
                0,
                volt,
                amps,
                pct,
                0,
                min(errors, UINT16_MAX),
                min(refused, UINT16_MAX),
                0,
                0,
                0,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_BATTERY_STATUS:
            return self.battery  # as the simulator measured it (None: no battery)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            v = core.vertical
            if v is None:
                return None
            home = core.home_alt_amsl if core.home_alt_amsl is not None else v.alt_amsl
            yaw = qm.to_euler(q)[2] if (q := core.last_q) is not None else 0.0
            hdg = int(round(math.degrees(yaw) % 360.0 * 100)) % 36000
            vn, ve, vd = v.vel_ned
            return mavlink.MAVLink_global_position_int_message(
                t_ms, v.lat_e7, v.lon_e7, int(round(v.alt_amsl * 1000)),
                int(round((v.alt_amsl - home) * 1000)),
                _i16(vn * 100), _i16(ve * 100), _i16(vd * 100), hdg,
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            # no VTOL; no land detector (an attitude-only vehicle does not know its height)
            return mavlink.MAVLink_extended_sys_state_message(
                mavlink.MAV_VTOL_STATE_UNDEFINED, self._landed_state()
            )
        q = core.last_q
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            if q is None:
                return None
            r, p, y = qm.to_euler(q)
            w = core.last_w
            return mavlink.MAVLink_attitude_message(t_ms, r, p, y, w[0], w[1], w[2])
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            if q is None:
                return None
            w = core.last_w
            return mavlink.MAVLink_attitude_quaternion_message(
                t_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            tgt = core.target
            thrust = tgt.thrust if tgt.thrust is not None else core.hover
            # body rates: the law's rate setpoint while armed, as PX4 streams
            # vehicle_rates_setpoint here; the commanded feed-forward otherwise
            st = core.last_step
            w_sp = st.rate_setpoint if st is not None and core.armed else tgt.w_ff
            return mavlink.MAVLink_attitude_target_message(
                t_ms, 0, list(tgt.q), w_sp[0], w_sp[1], w_sp[2], thrust
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET:
            step = core.last_step
            if step is None:
                return None
            tau, norm = step.torque_demand, core.torque_norm
            controls = [max(-1.0, min(1.0, tau[i] / norm[i])) for i in range(3)]
            controls += [step.thrust_demand, 0.0, 0.0, 0.0, 0.0]
            return mavlink.MAVLink_actuator_control_target_message(
                int(t_sim * 1e6), 0, controls
            )
        if msg_id == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            step = core.last_step
            motors = step.motors if step is not None else (0.0, 0.0, 0.0, 0.0)
            pwm = [int(1000 + 1000 * m) if core.armed else 900 for m in motors]
            return mavlink.MAVLink_servo_output_raw_message(
                int(t_sim * 1e6) & 0xFFFFFFFF, 0, pwm[0], pwm[1], pwm[2], pwm[3], 0, 0, 0, 0
            )
        return None

    def _landed_state(self) -> int:
        """MAV_LANDED_STATE: undefined without an altitude (the test stand cannot tell)."""
        core = self.core
        if core.vertical is None:
            return int(mavlink.MAV_LANDED_STATE_UNDEFINED)
        if not core.armed:
            return int(mavlink.MAV_LANDED_STATE_ON_GROUND)
        if core.main_mode == MainMode.AUTO and core.sub_mode == AUTO_TAKEOFF:
            return int(mavlink.MAV_LANDED_STATE_TAKEOFF)
        if core.main_mode == MainMode.AUTO and core.sub_mode == AUTO_LAND:
            return int(mavlink.MAV_LANDED_STATE_LANDING)
        return int(mavlink.MAV_LANDED_STATE_IN_AIR)

    def streams(self, t_sim: float, t_wall: float) -> list[Msg]:
        """The periodic messages due now: HEARTBEAT/SYS_STATUS on the wall clock, the rest on
        simulation time (so a log at any speed has the same sample times). A change of armed
        state or mode makes the HEARTBEAT due at once (a ground station waiting for the new
        mode, as MAVSDK's offboard start does, need not wait for the next second)."""
        core = self.core
        state = (core.armed, core.main_mode, core.sub_mode)
        if state != self._last_state:
            self._last_state = state
            self._next_due.pop(mavlink.MAVLINK_MSG_ID_HEARTBEAT, None)
            self._gate_wall = -math.inf
        elif t_sim < self._gate_sim and t_wall < self._gate_wall:
            return []  # the common case on the control path: nothing is due yet
        out = []
        for msg_id, interval in self.intervals_us.items():
            if interval <= 0:
                continue
            now = t_wall if msg_id in WALL_CLOCK_STREAMS else t_sim
            due = self._next_due.get(msg_id)
            if due is not None and now < due:
                continue
            period = interval * 1e-6
            # keep the phase; after a gap (or a clock jump) restart from now
            self._next_due[msg_id] = (
                now + period if due is None or now - due > period else due + period
            )
            m = self.make_message(msg_id, t_sim)
            if m is not None:
                out.append(m)
        due_sim = [d for k, d in self._next_due.items() if k not in WALL_CLOCK_STREAMS]
        due_wall = [d for k, d in self._next_due.items() if k in WALL_CLOCK_STREAMS]
        self._gate_sim = min(due_sim, default=math.inf)
        self._gate_wall = min(due_wall, default=math.inf)
        return out


_HANDLERS: dict[str, Callable[[GcsProtocol, Msg, float, float], list[tuple[Msg, bool]]]] = {
    "COMMAND_LONG": GcsProtocol._on_command,
    "COMMAND_INT": GcsProtocol._on_command,
    "SET_ATTITUDE_TARGET": GcsProtocol._on_set_attitude_target,
    "PARAM_REQUEST_LIST": GcsProtocol._on_param_request_list,
    "PARAM_REQUEST_READ": GcsProtocol._on_param_request_read,
    "PARAM_SET": GcsProtocol._on_param_set,
    "MISSION_REQUEST_LIST": GcsProtocol._on_mission_request_list,
    "PING": GcsProtocol._on_ping,
    "MANUAL_CONTROL": GcsProtocol._on_manual_control,
    "FILE_TRANSFER_PROTOCOL": GcsProtocol._on_file_transfer,
}
