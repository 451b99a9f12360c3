#!/usr/bin/env python3
"""Fly a scenario's attitude steps through PX4 in OFFBOARD attitude, as MAVSDK's offboard does.

The driver is an offboard client on PX4's API link (UDP 14540+i, PX4 sending from 14580+i):

1. waits for PX4's HEARTBEAT (system i+1), asks for its attitude, attitude-target, actuator and
   position streams at high rates (MAV_CMD_SET_MESSAGE_INTERVAL; PX4's stream clock is its own,
   the simulator's in lockstep);
2. streams SET_ATTITUDE_TARGET (attitude + normalized thrust, rates ignored) at
   ``setpoint_hz`` wall-clock Hz, from before the mode switch to the end: PX4 enters and stays in
   OFFBOARD only while the stream is fresh;
3. at the scenario's ``arm`` event: MAV_CMD_DO_SET_MODE (PX4 custom main mode 6, OFFBOARD), then
   MAV_CMD_COMPONENT_ARM_DISARM, repeated until the HEARTBEAT says armed and OFFBOARD (PX4's
   STATUSTEXTs say why not, and are in the error);
4. flies the events on PX4's clock (``time_boot_ms`` of its telemetry; t = 0 at the first
   telemetry, shifted at the arm event to the moment PX4 is armed: PX4 waits for its
   estimator, seconds, where our flight controller arms at once), disarms at ``disarm``
   (forced on the test stand: PX4 refuses to disarm what it believes flies), stops at the
   scenario's end;
5. writes every packet PX4 sends and every one it sends PX4 into a tlog (protocol/tlog.py;
   PX4's ATTITUDE_TARGET only from OFFBOARD on: before, it is its own mode's setpoint), so
   ``tools/analyze_log.py`` and the launcher's step table read PX4's own report: its estimate
   (ATTITUDE_QUATERNION), its setpoint (ATTITUDE_TARGET, stamped when PX4 received it) and its
   motor outputs (HIL_ACTUATOR_CONTROLS, with the armed flag).

Free flight from the ground (``takeoff_m`` > 0): at the arm event the driver climbs level to
that height (thrust from the hover thrust and a PD on PX4's LOCAL_POSITION_NED) and the scenario
clock starts when it is there; the steps then fly with the same altitude hold, the thrust
divided by the tilt's cosine (what the scenario's "hover compensated for tilt" asks).

Usage (PX4 already running, e.g. its SIH model or PX4 on our simulator's PX4 link):

    .venv/bin/python tools/px4_offboard.py --instance 6 --scenario scenarios/default.toml \\
        --tlog logs/px4.tlog --hover-thrust 0.6

Exit codes: 0 flown; 2 bad arguments or files; 3 PX4 refused (mode, arm) or went silent;
4 no PX4 heard within the timeout; 130 interrupted.
"""

from __future__ import annotations

import argparse
import select
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from fc.scenario import Scenario, ScenarioError, ScenarioEvent, load_scenario  # noqa: E402
from geometry import quaternion as qm  # noqa: E402
from protocol import offboard as ob  # noqa: E402
from protocol.tlog import TlogWriter  # noqa: E402

EXIT_OK, EXIT_USAGE, EXIT_REFUSED, EXIT_TIMEOUT, EXIT_INTERRUPTED = 0, 2, 3, 4, 130
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER, as MAVSDK and QGC use
MAV_AUTOPILOT_PX4 = 12

STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 250.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 250.0,
    mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS: 250.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
}
"""The streams the driver asks for (PX4's own clock, Hz). ATTITUDE_TARGET is sent by PX4 on
every new setpoint, stamped with the time it received it: a step's start to the millisecond."""


PX4_PARAMS = ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX", "MC_ROLL_P",
              "MC_ROLLRATE_P", "THR_MDL_FAC", "MPC_THR_HOVER", "CA_ROTOR_COUNT", "IMU_GYRO_CUTOFF")
"""PX4 parameters the driver reads at the start (by name), so the log says what flew."""
CLIMB_RATE = 1.5  # m/s, the take-off reference in free flight from the ground


class OffboardError(RuntimeError):
    """PX4 did not do what was asked (the message says what and PX4's last words)."""

    def __init__(self, message: str, code: int = EXIT_REFUSED) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class DriverOptions:
    """How to fly. Times in s; ``thrust_of`` maps a scenario collective (fraction of the
    maximum total thrust) to PX4's normalized thrust; ``hover_thrust`` is PX4's normalized
    hover collective (for events without thrust and for the climb)."""

    instance: int = 0
    port: int | None = None  # UDP port to bind (default 14540 + instance)
    setpoint_hz: float = 50.0
    connect_timeout_s: float = 30.0
    arm_timeout_s: float = 20.0  # wall s of retries of mode + arm
    silence_timeout_s: float = 5.0  # wall s without a packet from PX4 once flying
    hover_thrust: float = 0.5
    thrust_of: Callable[[float], float] | None = None
    takeoff_m: float = 0.0
    climb_timeout_s: float = 20.0  # PX4 s
    alt_kp: float = 0.15  # normalized thrust per m of height error (fraction of hover)
    alt_kd: float = 0.25  # ... per m/s of sink rate
    alt_ki: float = 0.05  # ... per m*s
    force_disarm: bool = True
    progress: Callable[[str], None] | None = None
    #: the simulator's simulation-time gate (``python -m sitl --px4 --px4-gate PORT``): with
    #: it every setpoint and command is sent while the simulation is held, and the driver
    #: lets it run on one ``gate_tick_s`` at a time (deterministic timing); None: wall clock
    gate_port: int | None = None
    gate_tick_s: float = 0.02
    gate_settle_s: float = 0.002  # wall s for PX4's receiver to take what was sent, per tick
    stop: Callable[[], bool] | None = None  # polled: True ends the run early (EXIT_INTERRUPTED)
    alive: Callable[[], str | None] | None = None  # polled: a reason string aborts (PX4 died)


@dataclass
class _State:
    t_px4: float = -1.0  # latest PX4 time seen, s
    armed: bool = False
    mode: ob.Px4Mode = field(default_factory=lambda: ob.Px4Mode(0, 0))
    heard: bool = False
    last_rx_wall: float = 0.0
    z: float | None = None  # LOCAL_POSITION_NED, m (down)
    vz: float = 0.0
    texts: list[str] = field(default_factory=list)
    acks: dict[int, int] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightSummary:
    tlog: Path
    t0_px4_s: float  # PX4 time of scenario t = 0
    t_end_px4_s: float
    wall_s: float
    px4_texts: tuple[str, ...]
    base_us: int = 0  # tlog stamp of PX4 time 0 (us since the Unix epoch)


class OffboardDriver:
    """One flight of ``scenario`` through PX4; :meth:`run` opens the socket and the tlog."""

    def __init__(self, scenario: Scenario, tlog: Path, opt: DriverOptions) -> None:
        self.scenario = scenario
        self.tlog_path = tlog
        self.opt = opt
        self.target_system = opt.instance + 1
        self.codec = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self.codec.robust_parsing = True
        self.st = _State()
        self._sock: socket.socket | None = None
        self._peer: tuple[str, int] | None = None
        self._tlog: TlogWriter | None = None
        self._base_us = time.time_ns() // 1000
        self._alt_i = 0.0
        self._alt_t = -1.0
        self._engaged = False  # in OFFBOARD and armed, the scenario's setpoints in force
        self._gate: socket.socket | None = None
        self._gate_us = -1  # the time the simulation is held at (gate), us

    # ---- I/O ------------------------------------------------------------------------------

    def _stamp(self) -> int:
        return self._base_us + int(max(self.st.t_px4, 0.0) * 1e6)

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        if self._sock is None or self._peer is None:
            return
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        try:
            self._sock.sendto(buf, self._peer)
        except OSError:
            return
        if self._tlog is not None:
            self._tlog.write(buf, self._stamp())

    def _poll(self, timeout: float) -> None:
        """Take what PX4 sent within ``timeout`` wall s; with the gate: one tick (PX4's
        messages, then the simulation on by ``gate_tick_s``, held again)."""
        if self._gate is None:
            self._receive(timeout)
            return
        self._receive(self.opt.gate_settle_s)
        self._gate_go(self._gate_us + int(round(self.opt.gate_tick_s * 1e6)))

    def _gate_go(self, t_us: int) -> None:
        """GO to ``t_us`` and wait (taking PX4's messages) until the simulator holds there."""
        assert self._gate is not None
        msg = f"GO {t_us}".encode() if t_us > self._gate_us else b"HELLO"
        deadline = time.monotonic() + self.opt.silence_timeout_s
        next_send = 0.0
        while True:
            self._check()
            now = time.monotonic()
            if now > deadline:
                raise OffboardError(f"the simulator's gate (UDP {self.opt.gate_port}) did not "
                                    f"answer within {self.opt.silence_timeout_s:g} s")
            if now >= next_send:
                try:
                    self._gate.sendto(msg, ("127.0.0.1", int(self.opt.gate_port or 0)))
                except OSError:
                    pass
                next_send = now + 0.5
            assert self._sock is not None
            r, _, _ = select.select([self._gate, self._sock], [], [], 0.05)
            if self._sock in r:
                self._receive(0.0)
            if self._gate in r:
                try:
                    data = self._gate.recv(256).split()
                except OSError:
                    continue
                if data[:1] == [b"AT"] and len(data) == 2 and data[1].isdigit():
                    at = int(data[1])
                    if at >= t_us or msg == b"HELLO":
                        self._gate_us = at
                        self.st.t_px4 = max(self.st.t_px4, at * 1e-6)
                        return

    def _receive(self, timeout: float) -> None:
        assert self._sock is not None
        r, _, _ = select.select([self._sock], [], [], max(timeout, 0.0))
        if not r:
            return
        for _ in range(512):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue
            try:
                msgs = self.codec.parse_buffer(data) or []
            except Exception:  # pymavlink raises assorted errors on bad bytes
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA" or m.get_srcSystem() != self.target_system:
                    continue
                self._peer = addr
                self._on_message(m)
                if m.get_type() == "ATTITUDE_TARGET" and not self._engaged:
                    continue  # the setpoints of PX4's own mode before OFFBOARD are no steps
                if self._tlog is not None:
                    self._tlog.write(m.get_msgbuf(), self._stamp())

    def _on_message(self, m: mavlink.MAVLink_message) -> None:
        st = self.st
        st.last_rx_wall = time.monotonic()
        t = m.get_type()
        tb = getattr(m, "time_boot_ms", None)
        if tb is not None and t in ("ATTITUDE_QUATERNION", "ATTITUDE", "LOCAL_POSITION_NED"):
            st.t_px4 = max(st.t_px4, tb * 1e-3)
        if t == "HEARTBEAT":
            if m.get_srcComponent() == 1 and m.autopilot == MAV_AUTOPILOT_PX4:
                st.heard = True
                st.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                st.mode = ob.px4_mode(m.custom_mode)
        elif t == "LOCAL_POSITION_NED":
            st.z, st.vz = float(m.z), float(m.vz)
        elif t == "STATUSTEXT":
            st.texts.append(str(m.text))
            self._say(f"PX4: {m.text}")
        elif t == "COMMAND_ACK":
            st.acks[int(m.command)] = int(m.result)

    def _say(self, text: str) -> None:
        if self.opt.progress is not None:
            self.opt.progress(text)

    def _check(self) -> None:
        if self.opt.stop is not None and self.opt.stop():
            raise OffboardError("interrupted", EXIT_INTERRUPTED)
        if self.opt.alive is not None and (why := self.opt.alive()) is not None:
            raise OffboardError(why, EXIT_REFUSED)
        if self.st.heard and time.monotonic() - self.st.last_rx_wall > self.opt.silence_timeout_s:
            raise OffboardError(
                f"PX4 went silent: nothing on UDP {self._port} for "
                f"{self.opt.silence_timeout_s:g} s{self._last_words()}"
            )

    def _last_words(self) -> str:
        texts = self.st.texts[-6:]
        return ("; PX4 said: " + " | ".join(texts)) if texts else ""

    @property
    def _port(self) -> int:
        return self.opt.port if self.opt.port is not None else 14540 + min(self.opt.instance, 9)

    # ---- the flight -----------------------------------------------------------------------

    def run(self) -> FlightSummary:
        """Fly; raises OffboardError (with an exit code) when PX4 refuses or is not there,
        OSError when the port cannot be bound or the tlog written."""
        wall0 = time.monotonic()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", self._port))
        except OSError as exc:
            s.close()
            raise OSError(f"cannot bind UDP 127.0.0.1:{self._port} for PX4's offboard link: "
                          f"{exc.strerror}") from None
        s.setblocking(False)
        self._sock = s
        if self.opt.gate_port is not None:
            g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            g.bind(("127.0.0.1", 0))
            g.setblocking(False)
            self._gate = g
        self._tlog = TlogWriter(self.tlog_path).open()
        try:
            if self._gate is not None:
                self._gate_connect()
            return self._fly(wall0)
        finally:
            self._tlog.close()
            s.close()
            self._sock = None
            if self._gate is not None:
                self._gate.close()
                self._gate = None

    def _gate_connect(self) -> None:
        """Wait (HELLO every 0.5 s) until the simulator holds at its first gate."""
        deadline = time.monotonic() + self.opt.connect_timeout_s
        while self._gate_us < 0:
            try:
                self._gate_go(-1)
            except OffboardError as exc:
                if exc.code == EXIT_INTERRUPTED or time.monotonic() > deadline or (
                        self.opt.alive is not None and self.opt.alive() is not None):
                    if exc.code == EXIT_INTERRUPTED or self.opt.alive is not None and \
                            self.opt.alive() is not None:
                        raise
                    raise OffboardError(f"the simulator's gate on UDP {self.opt.gate_port} did "
                                        f"not answer within {self.opt.connect_timeout_s:g} s",
                                        EXIT_TIMEOUT) from None
        self._say(f"simulation held at {self._gate_us * 1e-6:.3f} s by its gate")

    def _fly(self, wall0: float) -> FlightSummary:
        opt = self.opt
        st = self.st
        deadline = time.monotonic() + opt.connect_timeout_s
        while not (st.heard and st.t_px4 >= 0):
            self._check()
            if time.monotonic() > deadline:
                raise OffboardError(
                    f"no PX4 heartbeat and attitude from system {self.target_system} on UDP "
                    f"127.0.0.1:{self._port} within {opt.connect_timeout_s:g} s",
                    EXIT_TIMEOUT,
                )
            self._poll(0.1)
        self._say(f"PX4 system {self.target_system} heard on UDP {self._port}")
        for msg_id, hz in STREAMS_HZ.items():
            self._send(ob.message_interval(self.target_system, msg_id, hz))
        for name in PX4_PARAMS:  # their PARAM_VALUEs land in the tlog (the table reports them)
            self._send(ob.param_request_read(self.target_system, name))
        period = 1.0 / opt.setpoint_hz
        events = list(self.scenario.events)
        t0 = st.t_px4
        q_cmd: qm.Quat = (1.0, 0.0, 0.0, 0.0)
        thrust_frac: float | None = self.scenario.thrust
        started = False
        hold_z: float | None = None
        next_sp = time.monotonic()
        done = False
        while not done:
            self._check()
            now = time.monotonic()
            if now >= next_sp or self._gate is not None:  # gated: one setpoint per tick
                self._send(ob.attitude_target(int(st.t_px4 * 1000), q_cmd,
                                              self._thrust(q_cmd, thrust_frac, hold_z, started),
                                              self.target_system))
                next_sp += period
                if next_sp < now:
                    next_sp = now + period
            while events and events[0].t <= st.t_px4 - t0:
                ev = events.pop(0)
                if ev.q is not None:
                    q_cmd = ev.q
                    thrust_frac = ev.thrust if ev.thrust is not None else self.scenario.thrust
                    self._send(ob.attitude_target(int(st.t_px4 * 1000), q_cmd,
                                                  self._thrust(q_cmd, thrust_frac, hold_z,
                                                               started),
                                                  self.target_system))
                if ev.arm:
                    # setpoints have streamed since the link came up: OFFBOARD, then arm
                    self._engage(q_cmd, thrust_frac)
                    if opt.takeoff_m > 0:
                        hold_z = self._climb(q_cmd)
                    # PX4 arms when its estimator is ready (seconds after the link): the
                    # scenario resumes from the arm event when PX4 is armed (and has climbed)
                    t0 = st.t_px4 - ev.t
                    started = True
                if ev.disarm:
                    self._disarm()
            if not events and st.t_px4 - t0 >= self.scenario.duration_s:
                done = True
            self._poll(min(max(next_sp - time.monotonic(), 0.0), period))
        return FlightSummary(self.tlog_path, t0, st.t_px4, time.monotonic() - wall0,
                             tuple(st.texts), self._base_us)

    def _thrust(
        self, q: qm.Quat, frac: float | None, hold_z: float | None, started: bool
    ) -> float:
        opt = self.opt
        if frac is not None:
            return opt.thrust_of(frac) if opt.thrust_of is not None else frac
        hover = opt.hover_thrust if hold_z is None else self._hold_thrust(hold_z)
        if not started and opt.takeoff_m > 0:
            return 0.0  # on the ground, waiting to arm: motors at idle
        w, x, y, z = q
        cos_tilt = 1.0 - 2.0 * (x * x + y * y)
        return min(hover / max(cos_tilt, 0.5), 1.0)

    def _stream(self, q: qm.Quat, thrust: float) -> None:
        self._send(ob.attitude_target(int(self.st.t_px4 * 1000), q, thrust, self.target_system))

    def _engage(self, q: qm.Quat, thrust_frac: float | None) -> None:
        """OFFBOARD and armed, with the setpoint stream running throughout."""
        opt = self.opt
        st = self.st
        deadline = time.monotonic() + opt.arm_timeout_s
        period = 1.0 / opt.setpoint_hz
        next_cmd = 0.0
        thrust = (opt.thrust_of(thrust_frac) if opt.thrust_of and thrust_frac is not None
                  else (0.0 if opt.takeoff_m > 0 else opt.hover_thrust))
        while not (st.armed and st.mode.offboard):
            self._check()
            now = time.monotonic()
            if now > deadline:
                raise OffboardError(
                    f"PX4 did not enter OFFBOARD and arm within {opt.arm_timeout_s:g} s "
                    f"(mode {st.mode.main}/{st.mode.sub}, armed {st.armed}; ACKs "
                    f"{st.acks}){self._last_words()}"
                )
            self._stream(q, thrust)
            if now >= next_cmd:
                if not st.mode.offboard:
                    self._send(ob.set_mode(self.target_system, ob.PX4_CUSTOM_MAIN_MODE_OFFBOARD))
                elif not st.armed:
                    self._send(ob.arm_disarm(self.target_system, True))
                next_cmd = now + 0.5
            self._poll(period)
        self._engaged = True
        self._say(f"PX4 in OFFBOARD and armed at {st.t_px4:.3f} s (its clock)")

    def _climb(self, q: qm.Quat) -> float:
        """Climb level to ``takeoff_m`` above the arming height (a reference rising at
        ``CLIMB_RATE``, tracked by the altitude hold); the hold height (NED z)."""
        opt = self.opt
        st = self.st
        z0 = st.z if st.z is not None else 0.0
        goal = z0 - opt.takeoff_m
        t_start = st.t_px4
        period = 1.0 / opt.setpoint_hz
        while True:
            self._check()
            z = st.z if st.z is not None else z0
            ref = max(goal, z0 - CLIMB_RATE * (st.t_px4 - t_start))
            if ref == goal and abs(z - goal) < 0.3 and abs(st.vz) < 0.3:
                self._say(f"climbed to {z0 - z:.1f} m at {st.t_px4:.3f} s (PX4 clock)")
                return goal
            if st.t_px4 - t_start > opt.climb_timeout_s:
                raise OffboardError(f"PX4 did not climb to {opt.takeoff_m:g} m within "
                                    f"{opt.climb_timeout_s:g} s (at {z0 - z:.1f} m)")
            self._stream(q, self._hold_thrust(ref, -CLIMB_RATE if ref > goal else 0.0))
            self._poll(period)

    def _hold_thrust(self, z_ref: float, vz_ref: float = 0.0) -> float:
        """PID on height (NED z, m) around the hover thrust, PX4 time for the integral."""
        opt = self.opt
        st = self.st
        if st.z is None:
            return opt.hover_thrust
        err = st.z - z_ref  # > 0: below
        dt = st.t_px4 - self._alt_t if self._alt_t >= 0 else 0.0
        self._alt_t = st.t_px4
        self._alt_i = min(max(self._alt_i + opt.alt_ki * err * max(dt, 0.0), -0.3), 0.3)
        u = 1.0 + opt.alt_kp * err + opt.alt_kd * (st.vz - vz_ref) + self._alt_i
        return min(max(opt.hover_thrust * u, 0.0), 1.0)

    def _disarm(self) -> None:
        opt = self.opt
        st = self.st
        deadline = time.monotonic() + opt.arm_timeout_s
        period = 1.0 / opt.setpoint_hz
        next_cmd = 0.0
        while st.armed:
            self._check()
            now = time.monotonic()
            if now > deadline:
                raise OffboardError(f"PX4 did not disarm within {opt.arm_timeout_s:g} s"
                                    f"{self._last_words()}")
            if now >= next_cmd:
                self._send(ob.arm_disarm(self.target_system, False, force=opt.force_disarm))
                next_cmd = now + 0.5
            self._poll(period)
        self._say(f"PX4 disarmed at {st.t_px4:.3f} s (its clock)")


def _events_summary(events: tuple[ScenarioEvent, ...]) -> str:
    return f"{sum(1 for e in events if e.q is not None)} targets"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description="Fly a scenario's attitude steps through a running "
                                "PX4 in OFFBOARD attitude (MAVSDK's offboard, on pymavlink).")
    p.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "default.toml")
    p.add_argument("-i", "--instance", type=int, default=0, help="PX4 instance (port 14540+i)")
    p.add_argument("--tlog", type=Path, required=True, help="where the tlog goes")
    p.add_argument("--hover-thrust", type=float, default=0.5,
                   help="PX4's normalized hover thrust (events without thrust, the climb)")
    p.add_argument("--vehicle", help="vehicle file: a scenario's thrust fraction is converted "
                   "to PX4's normalized thrust on its motor model (default: passed as it is)")
    p.add_argument("--takeoff", type=float, default=0.0, metavar="M",
                   help="free flight from the ground: climb to M metres before the steps")
    p.add_argument("--timeout", type=float, default=30.0, help="connect timeout, s")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"px4_offboard: {exc}", file=sys.stderr)
        return EXIT_USAGE
    thrust_of = None
    if args.vehicle:
        from sitl.vehicle import VehicleError, load_vehicle
        from tools.px4_fly import thrust_converter

        try:
            thrust_of = thrust_converter(load_vehicle(args.vehicle))
        except (VehicleError, OSError) as exc:
            print(f"px4_offboard: {exc}", file=sys.stderr)
            return EXIT_USAGE
    opt = DriverOptions(
        instance=args.instance, hover_thrust=args.hover_thrust, thrust_of=thrust_of,
        takeoff_m=args.takeoff, connect_timeout_s=args.timeout,
        progress=lambda s: print(f"px4_offboard: {s}", file=sys.stderr, flush=True),
    )
    try:
        summary = OffboardDriver(scenario, args.tlog, opt).run()
    except OffboardError as exc:
        print(f"px4_offboard: {exc}", file=sys.stderr)
        return exc.code
    except OSError as exc:
        print(f"px4_offboard: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("px4_offboard: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"px4_offboard: flown ({_events_summary(scenario.events)}), PX4 time "
          f"{summary.t0_px4_s:.2f}-{summary.t_end_px4_s:.2f} s in {summary.wall_s:.1f} s wall; "
          f"tlog {summary.tlog}", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
