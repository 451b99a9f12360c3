"""From tlog bytes to what the view draws: a record splitter and a telemetry model.

Pure: no file, socket or clock. :class:`RecordSplitter` cuts a byte stream (a tlog read in
pieces as it grows) into ``(stamp_us, packet)`` records; :class:`TelemetryModel` decodes the
few message types the view needs (pymavlink's ``common`` codec) and keeps

- the latest state: attitude, target, body rates, the rate setpoint, motor commands, torque
  demand, mode, armed state, link health, ground stations heard, statustexts, parameters;
- samples for the plots, one per :data:`SAMPLE_PERIOD_S` of the vehicle's clock (so a fast
  lockstep run is decimated to the same 50 samples per simulated second as a real-time one).

Sources in the flight controller's tlog (what it sent and received): the simulator's
ATTITUDE_QUATERNION (component 51, every control period; decoded at most every
:data:`SAMPLE_PERIOD_S`), else the flight controller's own ATTITUDE_QUATERNION stream;
ATTITUDE_TARGET (``q`` = the commanded target, body rates = the law's rate setpoint, as PX4
streams them); HIL_ACTUATOR_CONTROLS (motor commands 0..1, armed bit), else SERVO_OUTPUT_RAW;
ACTUATOR_CONTROL_TARGET (torque demand per axis as a fraction of the axis's maximum, -1..1).
Quaternions are Hamilton (w, x, y, z), body to world (NED); rates rad/s in FRD.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from protocol.mavlink import crc16

SIM_COMPONENT_ID = 51
SAMPLE_PERIOD_S = 0.02
"""One plot sample per 20 ms of the vehicle's clock (50 Hz, the ground-station stream rate)."""

GCS_TIMEOUT_S = 3.0
"""A ground station is shown as connected while it was heard within this long (wall clock)."""

MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
              7: "STABILIZED"}
AUTO_SUB_MODES = {2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND"}

COLUMNS = (
    "t", "qw", "qx", "qy", "qz", "tw", "tx", "ty", "tz", "p", "q", "r", "sp_p", "sp_q", "sp_r",
    "m1", "m2", "m3", "m4", "tau_x", "tau_y", "tau_z", "thrust", "err_deg", "armed",
)
"""One sample row: time s (vehicle clock), attitude q, target q, body rates rad/s, rate
setpoint rad/s, motor commands 0..1, torque demand -1..1 per axis, collective thrust 0..1,
angle from the attitude to the target in degrees, armed (0/1)."""

_WANTED = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT,
}
# high-rate streams: decoded at most once per half sample period of their own clock
_DECIMATED = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS,
}
_TS = struct.Struct(">Q")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_INT_TYPES = {5: "<I", 6: "<i"}  # MAV_PARAM_TYPE UINT32, INT32 (smaller ones: bytewise too)
_CONSOLE_WANTED = _WANTED - {
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET,
    mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
    mavlink.MAVLINK_MSG_ID_STATUSTEXT,
}
_AQ = mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_AT = mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET
_HIL = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_SERVO = mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW
WANTED = frozenset(_WANTED)
"""The message ids the model reads (for :meth:`RecordSplitter.feed`)."""


def mode_name(custom_mode: int) -> str:
    """PX4's mode name for a HEARTBEAT ``custom_mode`` (main << 16 | sub << 24)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    if main == 4:
        return f"AUTO.{AUTO_SUB_MODES.get(sub, sub)}"
    return MAIN_MODES.get(main, f"mode {main}")


def angle_deg(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Angle of the rotation between unit quaternions ``a`` and ``b``, degrees in [0, 180]."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return math.degrees(2.0 * math.acos(min(1.0, d)))


class RecordSplitter:
    """Cuts tlog bytes, fed in arbitrary pieces, into ``(stamp_us, packet)`` records.

    A record is an 8-byte big-endian stamp and one MAVLink 1 (0xFE) or 2 (0xFD) packet whose
    length the header gives. A byte that cannot start a record is skipped (``skipped`` counts
    them), so reading resumes after damage; an incomplete tail waits for the next piece.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.skipped = 0

    def feed(
        self, data: bytes, wanted: frozenset[int] | set[int] | None = None
    ) -> list[tuple[int, bytes]]:
        """The complete records in what was fed so far; ``wanted``: only records of these
        message ids (the others are skipped without being copied)."""
        buf = self._buf
        buf += data
        out: list[tuple[int, bytes]] = []
        i, n = 0, len(buf)
        unpack_ts = _TS.unpack_from
        while n - i >= 8 + 10:
            magic = buf[i + 8]
            if magic == 0xFD:
                size = buf[i + 9] + 12 + (13 if buf[i + 10] & 1 else 0)
                msg_id = buf[i + 15] | (buf[i + 16] << 8) | (buf[i + 17] << 16)
            elif magic == 0xFE:
                size = buf[i + 9] + 8
                msg_id = buf[i + 13]
            else:
                i += 1
                self.skipped += 1
                continue
            if n - i < 8 + size:
                break
            if wanted is None or msg_id in wanted:
                out.append((unpack_ts(buf, i)[0], bytes(buf[i + 8 : i + 8 + size])))
            i += 8 + size
        del buf[:i]
        return out

    def feed_model(self, data: bytes, model: TelemetryModel, t_wall: float = 0.0) -> int:
        """Feed the complete records of ``data`` (and of what was held back) to ``model``:
        the same state, samples and counters as ``model.feed`` on every record that
        ``feed(data, model.wanted)`` returns, but a record that ``model.feed`` would drop unread (a
        500 Hz ATTITUDE_QUATERNION or HIL_ACTUATOR_CONTROLS between two samples, the flight
        controller's own attitude once the simulator's is there, SERVO_OUTPUT_RAW once
        HIL_ACTUATOR_CONTROLS is there) is judged in place in the buffer, from its header and
        its payload's first field, and is neither copied nor passed on; so is, for a
        ``console`` model, an ATTITUDE_TARGET with the same target as the last one read and
        a HIL_ACTUATOR_CONTROLS with the same mode byte.
        Returns the records of the message ids the model reads
        (``len(feed(data, model.wanted))``)."""
        buf = self._buf
        buf += data
        i, n = 0, len(buf)
        fed = dropped = 0
        wanted = model.wanted
        console = model.console
        unpack_ts = _TS.unpack_from
        u32 = _U32.unpack_from
        u64 = _U64.unpack_from
        feed = model.feed
        last_us = model._last_decoded_us
        vehicle = model.vehicle_system
        sim_comp = SIM_COMPONENT_ID
        aq, hil, servo, at = _AQ, _HIL, _SERVO, _AT
        hil_gap_us = model.sample_period_s * 1e6 * 0.9  # as model.feed computes it
        # the model's decimation state, read again after each record it is given
        nxt, sim_attitude, hil_motors = (
            model._next_sample_t, model._sim_attitude, model._hil_motors)
        while n - i >= 8 + 10:
            magic = buf[i + 8]
            if magic == 0xFD:
                size = buf[i + 9] + 12 + (13 if buf[i + 10] & 1 else 0)
                msg_id = buf[i + 15] | (buf[i + 16] << 8) | (buf[i + 17] << 16)
                start = i + 18  # the payload
                src = i + 13  # system id, then component id
            elif magic == 0xFE:
                size = buf[i + 9] + 8
                msg_id = buf[i + 13]
                start = i + 14
                src = i + 11
            else:
                i += 1
                self.skipped += 1
                continue
            if n - i < 8 + size:
                break
            j = i
            i += 8 + size
            if msg_id not in wanted:
                continue
            fed += 1
            # what model.feed would drop without reading it (nothing but its record count
            # changes then): decided here without a copy or a call
            if msg_id == aq and size >= 10:
                if buf[src + 1] != sim_comp:
                    if sim_attitude:
                        dropped += 1
                        continue
                elif buf[j + 9] >= 4:
                    t = int(u32(buf, start)[0]) * 1000 * 1e-6
                    if nxt - 1.0 <= t < nxt:
                        dropped += 1
                        continue
            elif msg_id == hil and size >= 10:
                if buf[src] != vehicle:
                    dropped += 1
                    continue
                plen = buf[j + 9]
                if plen >= 8:
                    key = (hil, buf[src + 1])
                    last = last_us.get(key)
                    t_us = int(u64(buf, start)[0])
                    if last is not None and 0 <= t_us - last < hil_gap_us:
                        dropped += 1
                        continue
                    if console and (buf[start + 80] if plen > 80 else 0) == model._hil_mode:
                        last_us[key] = t_us  # as model.feed does before it looks at the mode
                        dropped += 1
                        continue
            elif msg_id == servo and hil_motors and size >= 10:
                dropped += 1
                continue
            elif (msg_id == at and console and buf[j + 9] >= 20
                  and buf[start + 4 : start + 20] == model._target_raw):
                dropped += 1
                continue
            feed(unpack_ts(buf, j)[0], bytes(buf[j + 8 : j + 8 + size]), t_wall)
            nxt, sim_attitude, hil_motors = (
                model._next_sample_t, model._sim_attitude, model._hil_motors)
        model.records += dropped
        del buf[:i]
        return fed


class _Fields:
    """A decoded message's fields as attributes (what :meth:`TelemetryModel._on_message`
    reads from pymavlink's messages too)."""

    def __init__(self, names: tuple[str, ...], values: tuple[Any, ...]) -> None:
        self.__dict__.update(zip(names, values, strict=True))


class _FastDecoder:
    """Struct-unpacks one numeric message type's payload (zero-padded, as MAVLink 2 trims it)
    after checking its CRC: a fifth of pymavlink's ``decode`` cost. Array fields come back as
    tuples."""

    def __init__(self, cls: Any) -> None:
        self.unpack = cls.unpacker.unpack
        self.size = cls.unpacker.size
        self.crc_extra = bytes([cls.crc_extra])
        self.groups = tuple(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        self.names = tuple(n for n, _ in self.groups)

    def __call__(self, pkt: bytes) -> _Fields | None:
        start = 10 if pkt[0] == 0xFD else 6
        plen = pkt[1]
        end = start + plen
        if len(pkt) < end + 2 or plen > self.size:
            return None
        if crc16(pkt[1:end] + self.crc_extra) != pkt[end] | (pkt[end + 1] << 8):
            return None
        payload = pkt[start:end]
        if plen < self.size:
            payload += bytes(self.size - plen)
        vals = self.unpack(payload)
        out: list[Any] = []
        i = 0
        for _, n in self.groups:
            if n:
                out.append(vals[i : i + n])
                i += n
            else:
                out.append(vals[i])
                i += 1
        return _Fields(self.names, tuple(out))


_FAST = {
    cls.id: _FastDecoder(cls)
    for cls in (
        mavlink.MAVLink_heartbeat_message,
        mavlink.MAVLink_sys_status_message,
        mavlink.MAVLink_attitude_quaternion_message,
        mavlink.MAVLink_attitude_target_message,
        mavlink.MAVLink_hil_actuator_controls_message,
        mavlink.MAVLink_servo_output_raw_message,
        mavlink.MAVLink_actuator_control_target_message,
    )
}


def _msg_id(pkt: bytes) -> tuple[int, int, int]:
    """(message id, system id, component id) from a packet's header."""
    if pkt[0] == 0xFD:
        return pkt[7] | (pkt[8] << 8) | (pkt[9] << 16), pkt[5], pkt[6]
    return pkt[5], pkt[3], pkt[4]


def _payload_time_us(pkt: bytes, msg_id: int) -> int:
    """The message's own time, us, read from the payload without decoding it: the first wire
    field of ATTITUDE_QUATERNION (``time_boot_ms``) and HIL_ACTUATOR_CONTROLS (``time_usec``)."""
    start = 10 if pkt[0] == 0xFD else 6
    end = start + pkt[1]
    if msg_id == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
        if end - start >= 8:  # the usual case: read in place (no slice, no padding)
            return int(_U64.unpack_from(pkt, start)[0])
        raw = bytes(pkt[start : min(start + 8, end)]).ljust(8, b"\0")
        return int(struct.unpack("<Q", raw)[0])
    if end - start >= 4:
        return int(_U32.unpack_from(pkt, start)[0]) * 1000
    raw = bytes(pkt[start : min(start + 4, end)]).ljust(4, b"\0")
    return int(struct.unpack("<I", raw)[0]) * 1000


@dataclass
class Frame:
    """The latest state, as the page's status panel and 3-D view show it."""

    t: float = 0.0  # s, vehicle clock
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    w: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_target: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    w_sp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    motors: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    thrust: float = 0.0
    armed: bool = False
    mode: str = "-"
    system_status: int = 0
    sensors_health_ok: bool | None = None
    errors_comm: int = 0
    attitude_source: str = "-"
    seen_attitude: bool = False


@dataclass
class TelemetryModel:
    """Decodes records and keeps :class:`Frame` and the plot samples (see the module doc).

    ``vehicle_system``: the flight controller's system id (its HEARTBEATs give mode and armed
    state; every other sender's HEARTBEAT is a ground station). ``max_samples``: the rolling
    buffer (None: keep every sample, for a replay). ``sample_period_s``: one sample per this
    much of the vehicle's clock (a replay of a long log takes a longer one). ``console``:
    keep only what the console progress shows (mode, armed state, link, ground stations, the
    attitude, the target and the error): ACTUATOR_CONTROL_TARGET, SERVO_OUTPUT_RAW,
    PARAM_VALUE and STATUSTEXT are not read, ATTITUDE_TARGET only when its target changes and
    HIL_ACTUATOR_CONTROLS (at the same decimation) only when its mode byte (the armed bit)
    does, so the rate setpoint, thrust, torque and motor columns, the parameters and the
    statustexts are not kept up to date.
    """

    vehicle_system: int = 1
    max_samples: int | None = 3000
    sample_period_s: float = SAMPLE_PERIOD_S
    console: bool = False
    frame: Frame = field(default_factory=Frame)
    records: int = 0
    decoded: int = 0
    undecodable: int = 0

    def __post_init__(self) -> None:
        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True
        self.samples: deque[list[float]] = deque(maxlen=self.max_samples)
        self.seq = 0  # samples appended since the start
        self.params: dict[str, float] = {}
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=8)
        self.gcs_seen: dict[tuple[int, int], tuple[float, int]] = {}  # -> (wall s, MAV_TYPE)
        self._last_decoded_us: dict[tuple[int, int], int] = {}
        self._next_sample_t = -math.inf
        self._sim_attitude = False
        self._hil_motors = False
        self.wanted = frozenset(_CONSOLE_WANTED if self.console else _WANTED)
        self._target_raw = b""  # console: the target's bytes in the last ATTITUDE_TARGET read
        self._hil_mode = -1  # console: the mode byte of the last HIL_ACTUATOR_CONTROLS read

    # -- input ---------------------------------------------------------------------------------
    def feed(self, stamp_us: int, pkt: bytes, t_wall: float = 0.0) -> None:
        """One tlog record (``stamp_us`` its stamp, ``pkt`` the packet); ``t_wall`` (s) is when
        it was read, for the ground stations' ages."""
        self.records += 1
        if len(pkt) < 10:
            return
        msg_id, sysid, compid = _msg_id(pkt)
        if msg_id not in self.wanted:
            return
        target_raw = b""
        hil_mode = -1
        if msg_id == _AT and self.console and pkt[1] >= 20:
            target_start = (10 if pkt[0] == 0xFD else 6) + 4  # q: after time_boot_ms
            target_raw = bytes(pkt[target_start : target_start + 16])
            if target_raw == self._target_raw:
                return  # the same target: nothing the console shows changes
        if msg_id in _DECIMATED:
            key = (msg_id, compid)
            if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                if compid != SIM_COMPONENT_ID and self._sim_attitude:
                    return
            elif msg_id == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS and sysid != (
                self.vehicle_system
            ):
                return
            t_us = _payload_time_us(pkt, msg_id)
            if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
                # the attitude makes the samples: decode it when the next one is due
                t = t_us * 1e-6
                if self._next_sample_t - 1.0 <= t < self._next_sample_t:
                    return
            elif (last := self._last_decoded_us.get(key)) is not None and (
                0 <= t_us - last < self.sample_period_s * 1e6 * 0.9
            ):
                return
            self._last_decoded_us[key] = t_us
            if self.console and msg_id == _HIL:
                # the console shows the armed bit of its mode byte (the payload's last field,
                # 0 when MAVLink 2 trims it), not the motor commands
                at = (10 if pkt[0] == 0xFD else 6) + 80
                hil_mode = pkt[at] if pkt[1] > 80 else 0
                if hil_mode == self._hil_mode:
                    return
        if msg_id == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW and self._hil_motors:
            return
        fast = _FAST.get(msg_id)
        msg: Any
        if fast is not None:
            msg = fast(pkt)
        else:
            try:
                msg = self._mav.decode(bytearray(pkt))
            except Exception:  # a bad CRC or a foreign layout: counted, never fatal
                msg = None
            if msg is not None and msg.get_type() == "BAD_DATA":
                msg = None
        if msg is None:
            self.undecodable += 1
            return
        self.decoded += 1
        if target_raw:
            self._target_raw = target_raw
        if hil_mode >= 0:
            self._hil_mode = hil_mode
        self._on_message(msg_id, msg, sysid, compid, t_wall)

    def _on_message(self, mid: int, msg: Any, sysid: int, compid: int, t_wall: float) -> None:
        f = self.frame
        if mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            if compid == SIM_COMPONENT_ID:
                self._sim_attitude = True
                f.attitude_source = "simulator (component 51)"
            elif self._sim_attitude:
                return
            else:
                f.attitude_source = f"system {sysid} component {compid}"
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
            n = math.sqrt(sum(x * x for x in q))
            if not (abs(n - 1.0) < 0.05):
                return
            f.q = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
            f.w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            f.t = msg.time_boot_ms * 1e-3
            f.seen_attitude = True
            self._maybe_sample()
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET:
            q = tuple(msg.q)
            n = math.sqrt(sum(x * x for x in q))
            if abs(n - 1.0) < 0.05:
                qt = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
                if angle_deg(qt, f.q_target) > 0.1:
                    self._next_sample_t = -math.inf  # a new target: sample at once
                f.q_target = qt
            f.w_sp = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
            f.thrust = msg.thrust
        elif mid == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
            self._hil_motors = True
            c = msg.controls
            f.motors = (c[0], c[1], c[2], c[3])
            f.armed = bool(msg.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mid == mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW:
            if not self._hil_motors:
                pwm = (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.servo4_raw)
                f.motors = tuple(min(1.0, max(0.0, (x - 1000) / 1000.0)) for x in pwm)  # type: ignore[assignment]
        elif mid == mavlink.MAVLINK_MSG_ID_ACTUATOR_CONTROL_TARGET:
            c = msg.controls
            f.torque = (c[0], c[1], c[2])
        elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if sysid == self.vehicle_system and compid == 1:
                f.mode = mode_name(msg.custom_mode)
                f.system_status = msg.system_status
                if not self._hil_motors:
                    f.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            elif sysid != self.vehicle_system:
                self.gcs_seen[(sysid, compid)] = (t_wall, msg.type)
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            if sysid == self.vehicle_system:
                present = msg.onboard_control_sensors_present
                f.sensors_health_ok = (msg.onboard_control_sensors_health & present) == present
                f.errors_comm = msg.errors_comm
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_VALUE:
            value = float(msg.param_value)
            if msg.param_type in _INT_TYPES:  # bytewise: the integer's bits in the float
                raw = struct.pack("<f", value)
                value = float(struct.unpack(_INT_TYPES[msg.param_type], raw)[0])
            self.params[str(msg.param_id)] = value
        elif mid == mavlink.MAVLINK_MSG_ID_STATUSTEXT:
            if sysid == self.vehicle_system:
                self.statustexts.append((f.t, msg.severity, str(msg.text)))

    def _maybe_sample(self) -> None:
        f = self.frame
        if f.t < self._next_sample_t - 1.0:  # the clock went back: a restarted simulator
            self._next_sample_t = -math.inf
        if self.samples and f.t <= self.samples[-1][0] and self._next_sample_t > -math.inf:
            return
        if f.t < self._next_sample_t:
            return
        self._next_sample_t = f.t + self.sample_period_s * 0.999
        row = [
            round(f.t, 4), *f.q, *f.q_target, *f.w, *f.w_sp, *f.motors, *f.torque, f.thrust,
            angle_deg(f.q, f.q_target), 1.0 if f.armed else 0.0,
        ]
        self.samples.append([round(x, 5) for x in row])
        self.seq += 1

    # -- output --------------------------------------------------------------------------------
    def ground_stations(self, t_wall: float) -> list[str]:
        """The senders other than the vehicle heard within :data:`GCS_TIMEOUT_S`, as
        ``"sys/comp"`` with ``(GCS)`` for a ground-station type."""
        out = []
        for (s, c), (seen, typ) in sorted(self.gcs_seen.items()):
            if t_wall - seen <= GCS_TIMEOUT_S:
                out.append(f"{s}/{c}" + (" (GCS)" if typ == mavlink.MAV_TYPE_GCS else ""))
        return out

    def link_health(self) -> str:
        """One word or phrase: ok, telemetry lost, sensors unhealthy, waiting."""
        f = self.frame
        if not f.seen_attitude:
            return "waiting for telemetry"
        if f.system_status == mavlink.MAV_STATE_CRITICAL:
            return "telemetry lost"
        if f.sensors_health_ok is False:
            return "sensors unhealthy"
        return "ok"

    def samples_since(self, seq: int) -> list[list[float]]:
        """The samples appended after sample number ``seq`` that are still buffered."""
        n_new = self.seq - seq
        if n_new <= 0:
            return []
        buf = self.samples
        n_new = min(n_new, len(buf))
        return list(buf)[len(buf) - n_new :]
