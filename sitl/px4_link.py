"""The simulator's side of PX4 v1.16.1's ``simulator_mavlink`` (``python -m sitl --px4``).

The contract, read from PX4's src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp
at v1.16.1 (docs/PX4_SITL.md has the field tables):

- PX4 (``PX4_SIM_MODEL=none_iris``) is the TCP **client**: it connects to 127.0.0.1 on
  4560 + instance and retries every 0.5 ms until someone accepts; we listen and accept one
  connection. The stream carries MAVLink 2 packets back to back (PX4 parses it byte by byte
  with ``mavlink_parse_char``; packet boundaries need not match ``send`` calls).
- We send ``HIL_SENSOR`` (id 0, every period; PX4 sets its lockstep clock to its
  ``time_usec`` with ``px4_clock_settime``), ``HIL_GPS`` at the receiver's rate,
  ``HIL_STATE_QUATERNION`` at the interval PX4 asks for with ``MAV_CMD_SET_MESSAGE_INTERVAL``
  (it asks for 5000 us right after connecting) and a HEARTBEAT at 1 Hz of simulation time
  (PX4 ignores it: ``handle_message`` has no case for it).
- PX4 sends ``HIL_ACTUATOR_CONTROLS`` each time its ``actuator_outputs_sim`` topic updates,
  after ``px4_lockstep_wait_for_components``: ``controls[i]`` the output of PWM_MAIN ``i+1``
  (motors scaled to [0, 1] by pwm_out_sim, all 0 while disarmed), ``mode`` with
  MAV_MODE_FLAG_SAFETY_ARMED (128) while armed and the custom flag (1), ``flags`` bit 0 =
  lockstep build, ``time_usec`` = its clock = the ``time_usec`` of our last HIL_SENSOR. No
  actuator message is sent before its first output (``actuator_outputs.timestamp > 0``).

Lockstep as PX4's own simulators do it (Gazebo classic's mavlink_interface): until the first
HIL_ACTUATOR_CONTROLS arrives we send sensor periods at ``speed`` times the wall clock; from
then on we advance one period only when the actuator message answering our last HIL_SENSOR
(``time_usec`` equal to it) has arrived, so PX4's clock and ours never drift and the run goes
as fast as PX4 computes. If an answer does not come within ``lockstep_timeout_s`` of wall
clock, the period is advanced anyway with the last command and the miss is counted (and
logged), so a lost answer never hangs the run. ``lockstep=False``: real time, the newest
command is held.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from protocol.mavlink import FastPacker, FastUnpacker, MavCodec, mavlink
from sitl.gps import GpsFix, GpsModel, Home, _clamp, ned_to_geodetic
from sitl.process import (
    CURRENT,
    SIM_COMPONENT_ID,
    SIM_SYSTEM_ID,
    SimulatorCore,
    TelemetryEncoder,
    Truth,
)
from sitl.sensors import SensorEncoder
from sitl.vehicle import GRAVITY

log = logging.getLogger(__name__)

#: PX4's simulator port for instance 0 (px4-rc.mavlinksim: 4560 + px4_instance).
PX4_SIM_PORT = 4560
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


class Px4LinkError(RuntimeError):
    """The TCP port cannot be opened, or the link is misconfigured."""


@dataclass
class Px4LinkStats:
    """Counters of the PX4 link."""

    periods: int = 0
    sensor_msgs: int = 0
    gps_msgs: int = 0
    truth_msgs: int = 0
    actuator_msgs: int = 0
    actuator_current: int = 0  # answered the last HIL_SENSOR
    actuator_other: int = 0  # duplicates, older stamps, before lockstep
    lockstep_timeouts: int = 0
    heartbeats_in: int = 0
    bad_bytes: int = 0
    armed_changes: int = 0
    first_actuator_s: float | None = None  # simulation time of PX4's first answer
    wall_s: float = 0.0
    cpu_s: float = 0.0  # this process's CPU time over the run


class Px4Encoder:
    """The messages we send PX4, with reused packers (byte-identical to pymavlink's pack)."""

    def __init__(self, codec: MavCodec, cells: int = 0) -> None:
        self.sensor = SensorEncoder(codec)
        self.telemetry = TelemetryEncoder(codec, cells)
        self._gps = FastPacker(codec, mavlink.MAVLink_hil_gps_message).pack
        self._hsq = FastPacker(codec, mavlink.MAVLink_hil_state_quaternion_message).pack

    def truth(self, tr: Truth, time_us: int, home: Home) -> bytes:
        """HIL_STATE_QUATERNION: true attitude, body rates (rad/s), lat/lon (degE7, PX4's
        projection about ``home``), alt (mm AMSL), NED velocity (cm/s), airspeed (cm/s) and
        specific force (mG, body FRD), as PX4's handle_message_hil_state_quaternion reads
        them (its ground-truth topics)."""
        q, w = tr.q, tr.w_body
        n, e, d = tr.position
        vn, ve, vd = tr.velocity
        lat, lon = ned_to_geodetic(home, n, e)
        air = _clamp(tr.airspeed * 100.0, 0, 65535)
        k = 1000.0 / GRAVITY
        f = tr.specific_force_body
        return self._hsq(
            time_us, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
            _clamp(lat * 1e7, -900_000_000, 900_000_000),
            _clamp(lon * 1e7, -1_800_000_000, 1_800_000_000),
            _clamp((home.alt_m - d) * 1000.0, -(2**31), 2**31 - 1),
            _clamp(vn * 100.0, -32768, 32767), _clamp(ve * 100.0, -32768, 32767),
            _clamp(vd * 100.0, -32768, 32767), air, air,
            _clamp(f[0] * k, -32768, 32767), _clamp(f[1] * k, -32768, 32767),
            _clamp(f[2] * k, -32768, 32767),
        )

    def hil_gps(self, fix: GpsFix, epoch_us: int) -> bytes:
        """HIL_GPS in its wire units; ``time_usec`` = ``epoch_us`` + the fix's simulation time
        (PX4 copies it to ``sensor_gps.time_utc_usec``: a UTC time)."""
        # wire order: time_usec, lat, lon, alt, eph, epv, vel, vn, ve, vd, cog, fix_type,
        # satellites_visible, id, yaw (0: no heading)
        return self._gps(
            epoch_us + fix.time_us, fix.lat_e7, fix.lon_e7, fix.alt_mm, fix.eph_cm, fix.epv_cm,
            fix.vel_cm_s, fix.vn_cm_s, fix.ve_cm_s, fix.vd_cm_s, fix.cog_cdeg, fix.fix_type,
            fix.satellites, 0, 0,
        )


class Px4Link:
    """The TCP server PX4 connects to, around a `SimulatorCore` with a sensor model attached.

    Args:
        core: the simulator core; its config's rate is the HIL_SENSOR rate (PX4 expects
            250 Hz: px4-rc.simulator sets ``IMU_INTEG_RATE`` 250) and it must carry a sensor
            model (``core.attach_sensors``) sampling once per period.
        gps: the GNSS receiver.
        port: TCP port to listen on (4560 + instance).
        host: address to listen on (loopback only).
        lockstep: lockstep (default) or real time.
        speed: simulated seconds per wall second in real time and before PX4's first answer.
        lockstep_timeout_s: wall-clock wait for one answer before the period is advanced
            without it.
        duration_s: stop after this much simulation time (None: until stopped or PX4 leaves).
        motor_map: for PX4 output ``i``, the index of our rotor it drives (sitl/px4_params.py
            `motor_order`); default the identity.
        gps_epoch_us: UTC time (us since the Unix epoch) of simulation time 0 in HIL_GPS.
        connect_timeout_s: give up if PX4 has not connected within this wall time (None:
            wait for ever).
    """

    def __init__(
        self,
        core: SimulatorCore,
        gps: GpsModel,
        *,
        port: int = PX4_SIM_PORT,
        host: str = "127.0.0.1",
        lockstep: bool = True,
        speed: float = 1.0,
        lockstep_timeout_s: float = 0.25,
        duration_s: float | None = None,
        motor_map: Sequence[int] | None = None,
        gps_epoch_us: int = 1_767_225_600_000_000,  # 2026-01-01T00:00:00Z
        connect_timeout_s: float | None = None,
        tlog: Any = None,
        gate_port: int | None = None,
        gate_at_s: float = 0.2,
    ) -> None:
        if core.sensors is None:
            raise Px4LinkError("the PX4 link needs a sensor model on the core (HIL_SENSOR)")
        if core.sensors._every != core.config.steps_per_period:
            raise Px4LinkError(
                f"the IMU rate ({core.sensors.spec.imu_rate_hz} Hz) must equal the period rate "
                f"({core.config.rate_hz} Hz): PX4 answers one HIL_SENSOR with one actuator "
                f"message")
        if host not in ("127.0.0.1", "localhost"):
            raise Px4LinkError(f"the PX4 link listens on loopback only, got {host!r}")
        if not (math.isfinite(speed) and speed > 0):
            raise Px4LinkError(f"speed must be a positive factor, got {speed!r}")
        if not (math.isfinite(lockstep_timeout_s) and lockstep_timeout_s > 0):
            raise Px4LinkError("the lockstep timeout must be positive")
        n = core.vehicle.rotor_count
        mm = tuple(range(n)) if motor_map is None else tuple(int(i) for i in motor_map)
        if sorted(mm) != list(range(n)):
            raise Px4LinkError(f"motor_map must be a permutation of 0..{n - 1}, got {mm}")
        self.core = core
        self.gps = gps
        self.port = int(port)
        self.host = "127.0.0.1"
        self.lockstep = lockstep
        self.speed = float(speed)
        self.timeout_s = float(lockstep_timeout_s)
        self.duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.motor_map = mm
        self.gps_epoch_us = int(gps_epoch_us)
        self.connect_timeout_s = connect_timeout_s
        self.tlog = tlog
        self.codec = MavCodec(SIM_SYSTEM_ID, SIM_COMPONENT_ID)
        bat = core.vehicle.battery
        self.encoder = Px4Encoder(self.codec, bat.cells if bat is not None else 0)
        self._parser = mavlink.MAVLink(None, srcSystem=SIM_SYSTEM_ID,
                                       srcComponent=SIM_COMPONENT_ID)
        self._parser.robust_parsing = True
        # fast path for the common chunk: exactly one HIL_ACTUATOR_CONTROLS (tested equal)
        self._fast_act = FastUnpacker(self.codec,
                                      mavlink.MAVLink_hil_actuator_controls_message).unpack
        self.stats = Px4LinkStats()
        self.truth_interval_us = 0  # 0: not asked for yet
        self._next_truth_us = 0
        self._next_hb_us = 0
        self._got_first = False
        self._armed = False
        self._server: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self.stop_reason: str | None = None
        self.peer: tuple[str, int] | None = None
        #: the simulation-time gate (see `_hold`): UDP port, or None (no gate)
        self.gate_port = gate_port
        self._gate: socket.socket | None = None
        self._gate_peer: tuple[str, int] | None = None
        self._gate_until_us = int(round(gate_at_s * 1e6))
        self.holds = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> Px4Link:
        """Listen on the TCP port. Raises Px4LinkError if it cannot be bound."""
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, self.port))
            s.listen(1)
        except OSError as exc:
            s.close()
            raise Px4LinkError(f"cannot listen on TCP {self.host}:{self.port}: "
                               f"{exc.strerror or exc}") from None
        s.setblocking(False)
        self._server = s
        if self.gate_port is not None:
            g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                g.bind(("127.0.0.1", self.gate_port))
            except OSError as exc:
                g.close()
                s.close()
                self._server = None
                raise Px4LinkError(f"cannot bind the gate port UDP 127.0.0.1:{self.gate_port}: "
                                   f"{exc.strerror or exc}") from None
            g.setblocking(False)
            self._gate = g
        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        self._wake_r, self._wake_w = r, w
        return self

    @property
    def local_address(self) -> tuple[str, int]:
        assert self._server is not None
        addr = self._server.getsockname()
        return str(addr[0]), int(addr[1])

    def close(self) -> None:
        for s in (self._conn, self._server, self._wake_r, self._wake_w, self._gate):
            if s is not None:
                s.close()
        self._conn = self._server = self._wake_r = self._wake_w = self._gate = None
        if self.tlog is not None:
            try:
                self.tlog.close()
            except Exception:  # a failing log must not turn a clean exit into a crash
                log.exception("closing the tlog failed")
            self.tlog = None

    def __enter__(self) -> Px4Link:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask the loop to end (safe from a signal handler)."""
        if self.stop_reason is None:
            self.stop_reason = reason
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass

    # -- I/O ---------------------------------------------------------------------------------
    def _accept(self) -> bool:
        srv, wake = self._server, self._wake_r
        assert srv is not None and wake is not None
        deadline = None if self.connect_timeout_s is None else (
            time.monotonic() + self.connect_timeout_s)
        while self.stop_reason is None:
            wait = 1.0 if deadline is None else max(0.0, min(1.0, deadline - time.monotonic()))
            r, _, _ = select.select([srv, wake], [], [], wait)
            if srv in r:
                try:
                    conn, addr = srv.accept()
                except BlockingIOError:
                    continue
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.setblocking(False)
                self._conn = conn
                self.peer = (str(addr[0]), int(addr[1]))
                log.info("PX4 connected from %s:%d", *self.peer)
                return True
            if deadline is not None and time.monotonic() >= deadline:
                self.stop_reason = (f"PX4 did not connect within {self.connect_timeout_s:g} s "
                                    f"(TCP {self.port})")
                return False
        return False

    def _send(self, packets: list[bytes]) -> None:
        conn = self._conn
        assert conn is not None
        data = b"".join(packets)
        if self.tlog is not None:
            for p in packets:
                self.tlog.write(p)
        view = memoryview(data)
        while view:
            try:
                n = conn.send(view)
            except BlockingIOError:
                select.select([], [conn], [], 1.0)
                continue
            except OSError as exc:
                self.stop_reason = f"PX4 link lost ({exc.strerror or exc})"
                return
            view = view[n:]

    def _receive(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for bytes from PX4 and handle them. Returns True when the
        actuator message answering the current period has arrived."""
        conn, wake = self._conn, self._wake_r
        assert conn is not None and wake is not None
        r, _, _ = select.select([conn, wake], [], [], max(0.0, timeout))
        if wake in r:
            try:
                wake.recv(64)
            except OSError:
                pass
        if conn not in r:
            return False
        try:
            data = conn.recv(65536)
        except BlockingIOError:
            return False
        except OSError as exc:
            self.stop_reason = f"PX4 link lost ({exc.strerror or exc})"
            return False
        if not data:
            self.stop_reason = "PX4 closed the connection"
            return False
        return self.handle_bytes(data)

    def handle_bytes(self, data: bytes) -> bool:
        """Parse bytes of the stream (packets may straddle calls). Returns True when an actuator
        message answering the current period was among them."""
        if self._parser.buf_len() == 0:
            one = self._fast_act(data)
            if one is not None:  # (src system, src component, wire-order fields)
                f = one[2]
                if self.tlog is not None:
                    self.tlog.write(bytes(data))
                return self._on_actuator(f[0], f[2:18], f[18])
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile input
            self.stats.bad_bytes += len(data)
            self._parser.buf = bytearray()
            self._parser.buf_index = 0
            return False
        current = False
        for m in msgs:
            mid = m.get_msgId()
            if mid == mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                if self.tlog is not None:
                    self.tlog.write(bytes(m.get_msgbuf()))
                current = self._on_actuator(m.time_usec, m.controls, m.mode) or current
            elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
                if (m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
                        and int(m.param1) == mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION):
                    iv = m.param2
                    self.truth_interval_us = int(iv) if iv > 0 else 0
                    log.info("PX4 asks for HIL_STATE_QUATERNION every %d us", int(iv))
            elif mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                self.stats.heartbeats_in += 1
            elif m.get_type() == "BAD_DATA":
                self.stats.bad_bytes += len(m.get_msgbuf())
        return current

    def _on_actuator(self, time_usec: int, controls: Sequence[float], mode: int) -> bool:
        self.stats.actuator_msgs += 1
        mm = self.motor_map
        cmd = [0.0] * len(mm)
        for i, j in enumerate(mm):
            cmd[j] = controls[i]
        core = self.core
        stamp = int(time_usec)
        if self.lockstep and stamp != core.time_us:
            self.stats.actuator_other += 1
            return False
        result = core.on_actuator(stamp, cmd, mode)
        armed = bool(int(mode) & ARMED)
        if armed != self._armed:
            self._armed = armed
            self.stats.armed_changes += 1
            log.info("PX4 %s at t=%.3f s", "armed" if armed else "disarmed", core.time_s)
        if self.stats.first_actuator_s is None:
            self.stats.first_actuator_s = core.time_s
            log.info("PX4's first actuator message at t=%.3f s: lockstep from now on"
                     if self.lockstep else "PX4's first actuator message at t=%.3f s",
                     core.time_s)
        if self.lockstep and result == CURRENT:
            self.stats.actuator_current += 1
            self._got_first = True
            return True
        if not self.lockstep:
            self.stats.actuator_current += 1
        return False

    # -- the period --------------------------------------------------------------------------
    def period_packets(self) -> list[bytes]:
        """The packets of the current period, in order: HIL_SENSOR for each IMU sample, then
        HIL_GPS, HIL_STATE_QUATERNION and HEARTBEAT when due."""
        core = self.core
        enc = self.encoder
        t = core.time_us
        out = [enc.sensor.hil_sensor(s) for s in core.sensor_samples]
        self.stats.sensor_msgs += len(out)
        st = core.state
        self.gps.observe(t, st.position, st.velocity)
        fix = self.gps.fix(t)
        if fix is not None:
            out.append(enc.hil_gps(fix, self.gps_epoch_us))
            self.stats.gps_msgs += 1
        iv = self.truth_interval_us
        if iv > 0 and t >= self._next_truth_us:
            self._next_truth_us = t - t % iv + iv
            out.append(enc.truth(core._truth(st), t, self.gps.home))
            self.stats.truth_msgs += 1
        if t >= self._next_hb_us:
            self._next_hb_us = t - t % 1_000_000 + 1_000_000
            out.append(enc.telemetry.heartbeat())
        return out

    def _hold(self) -> None:
        """The simulation-time gate (``gate_port``): at ``_gate_until_us`` stop before sending
        that period (PX4 has answered the period before, its clock stands still) and tell the
        driver ``AT <t_us>`` (to the address its last datagram came from); go on when it sends
        ``GO <t_us>`` with a later time, and hold again there. A driver can so put commands
        into PX4 at exact simulation times (docs/PX4_SITL.md, determinism). ``HELLO`` asks for
        the current ``AT``."""
        g, wake = self._gate, self._wake_r
        assert g is not None and wake is not None
        t = self.core.time_us
        self.holds += 1
        if self._gate_peer is not None:
            g.sendto(f"AT {t}".encode(), self._gate_peer)
        while self.stop_reason is None:
            r, _, _ = select.select([g, wake], [], [], 1.0)
            if wake in r:
                try:
                    wake.recv(64)
                except OSError:
                    pass
            if g not in r:
                continue
            try:
                data, addr = g.recvfrom(256)
            except OSError:
                continue
            self._gate_peer = (str(addr[0]), int(addr[1]))
            words = data.decode(errors="replace").split()
            if words[:1] == ["GO"] and len(words) == 2 and words[1].isdigit() \
                    and int(words[1]) > t:
                self._gate_until_us = int(words[1])
                return
            g.sendto(f"AT {t}".encode(), self._gate_peer)  # HELLO, or a GO not ahead

    def _done(self) -> bool:
        return self.stop_reason is not None or (
            self.duration_us is not None and self.core.time_us >= self.duration_us)

    def run(self) -> str:
        """Accept PX4 and run until stopped, PX4 leaves or the duration. Returns the reason."""
        if not self._accept():
            return self.stop_reason or "stopped before PX4 connected"
        core = self.core
        # PX4's lockstep scheduler starts at time 0 and takes the first time_usec > 0 as its
        # start ("setting initial absolute time"): begin one period in, at rest and disarmed.
        if core.time_us == 0:
            core.advance_period()
        wall0 = time.monotonic()
        cpu0 = time.process_time()
        sim0 = core.time_us
        period = core.config.period_s
        while not self._done():
            if self._gate is not None and core.time_us >= self._gate_until_us:
                self._hold()
                if self.stop_reason is not None:
                    break
                wall0, sim0 = time.monotonic(), core.time_us
            self._send(self.period_packets())
            if self._done():
                break
            if self.lockstep and self._got_first:
                deadline = time.monotonic() + self.timeout_s
                while not self._receive(deadline - time.monotonic()):
                    if self.stop_reason is not None:
                        break
                    if time.monotonic() >= deadline:
                        self.stats.lockstep_timeouts += 1
                        if self.stats.lockstep_timeouts <= 5:
                            log.warning("no actuator message for t=%.3f s within %.0f ms: "
                                        "advancing without it", core.time_s,
                                        self.timeout_s * 1000)
                        break
            else:  # real time, or lockstep before PX4's first answer
                due = wall0 + (core.time_us - sim0 + core.config.period_s * 1e6) * 1e-6 \
                    / self.speed
                now = time.monotonic()
                while self.stop_reason is None:
                    now = time.monotonic()
                    if now >= due:
                        break
                    if self._receive(due - now) and self.lockstep:
                        break  # PX4 answered this period: lockstep starts
                if now - due > max(0.1, 10 * period):  # stalled: re-anchor
                    wall0, sim0 = now, core.time_us
            if self.stop_reason is not None:
                break
            core.advance_period()
            self.stats.periods += 1
        self.stats.wall_s = time.monotonic() - wall0
        self.stats.cpu_s = time.process_time() - cpu0
        return self.stop_reason or "duration reached"

    def summary(self) -> str:
        s = self.stats
        t = self.core.time_s
        speed = t / s.wall_s if s.wall_s > 0 else float("nan")
        return (f"PX4 link: {t:.3f} s simulated in {s.wall_s:.2f} s wall ({speed:.2f}x, "
                f"simulator CPU {s.cpu_s:.2f} s), "
                f"{s.sensor_msgs} HIL_SENSOR, {s.gps_msgs} HIL_GPS, {s.truth_msgs} "
                f"HIL_STATE_QUATERNION, {s.actuator_msgs} HIL_ACTUATOR_CONTROLS "
                f"({s.actuator_current} in step, {s.actuator_other} other), "
                f"{s.lockstep_timeouts} lockstep timeouts, first answer at "
                f"{'-' if s.first_actuator_s is None else f'{s.first_actuator_s:.3f} s'}")
