"""The flight-controller process: sockets, clocks and the tlog around the pure core.

One thread, one epoll loop. On every ATTITUDE_QUATERNION from the simulator it runs one
control step and answers at once with HIL_ACTUATOR_CONTROLS (the hot path: nothing else is
done before that answer), then serves the ground stations and the periodic streams.
"""

from __future__ import annotations

import hashlib
import logging
import math
import select
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from fc.airframe import VehicleRecord
from fc.core import MAV_SEVERITY_WARNING, FlightCore, MainMode, Vertical
from fc.link.bundle import PacketBundle
from fc.link.gcs import GcsProtocol
from fc.params.store import ParamStore
from fc.params.table import ParamError
from fc.scenario import Scenario, ScenarioPlayer
from fc.start import (
    RECORD_COMPONENT_ID,
    apply_start_values,
    record_messages,
    start_in_the_air,
    step_not_flown,
)
from geometry import quaternion as qm
from protocol.mavlink import (
    HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP,
    MAV_MODE_FLAG_SAFETY_ARMED,
    Endpoint,
    FastPacker,
    FastUnpacker,
    MavCodec,
    UdpLink,
)
from protocol.mavpack import MessagePacker

log = logging.getLogger(__name__)

SIM_COMPONENT_ID = 51
UNSIGNED_OK = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS}


def load_signing_key(path: Path) -> bytes:
    """A 32-byte key from a file: raw 32 bytes, 64 hex characters, or a passphrase (its
    SHA-256, as MAVProxy's ``signing setup PASSPHRASE`` does).

    Raises:
        ValueError: missing, unreadable or empty file.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read signing key {path}: {exc.strerror}") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", errors="replace").strip()
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode()).digest()


@dataclass
class FcOptions:
    sim: Endpoint
    gcs: list[tuple[Endpoint, list[tuple[str, int]]]]  # (bind endpoint, fixed targets)
    system_id: int = 1
    #: HEARTBEAT autopilot type (MAV_AUTOPILOT_GENERIC or MAV_AUTOPILOT_PX4)
    autopilot: int = mavlink.MAV_AUTOPILOT_GENERIC
    lockstep: bool = False
    tlog_path: Path | None = None
    params_path: Path | None = None
    signing_key: bytes | None = None
    scenario: Scenario | None = None
    exit_after_scenario: bool = True
    #: lockstep only: poll this long (s) for the simulator's answer before sleeping in epoll
    #: (0: never, the polite default; the launcher's --fast spins 0.0005)
    spin_wait_s: float = 0.0
    #: real time only: compensate the link's transport delay (fc/link/latency.py); never in lockstep
    link_delay_comp: bool = True
    #: stream ESC_STATUS (291) from the CAN ESCs; off: pymavlink's dialects do not decode it
    esc_status: bool = False
    #: stamp tlog records with the wall clock in lockstep too (to compare two processes' logs)
    tlog_wall_clock: bool = False
    extra_outputs: list[Callable[[tuple[float, float, float, float], bool, float], None]] = field(
        default_factory=list
    )
    #: the vehicle file's airframe estimates (fc/airframe.py), applied over the parameter file
    vehicle: VehicleRecord | None = None
    #: parameters set on purpose (--param): applied last, over the vehicle and the file
    param_overrides: dict[str, float] = field(default_factory=dict)
    #: arm at the first telemetry and hold (a start in the air, sitl --altitude)
    start_armed: bool = False
    #: "truth": steer on the simulator's ATTITUDE_QUATERNION; "estimator": on the onboard
    #: estimate from HIL_SENSOR (fc/estimation/, ticked by the simulator's SYSTEM_TIME)
    attitude_source: str = "truth"
    #: one datagram per control period and ground station for all its MAVLink packets
    #: (fc/link/bundle.py); off: a datagram per packet
    gcs_bundle: bool = True


class FlightController:
    """Owns the links, the tlog and the loop. Open with `start()`, run with `run()`."""

    def __init__(self, options: FcOptions) -> None:
        self.opt = options
        self.store = ParamStore(options.params_path)
        self.core = FlightCore(self.store.attitude, self.store.config)
        self.core.lockstep = options.lockstep
        if options.link_delay_comp and not options.lockstep:
            self.core.enable_link_delay()
        self.codec_sim = MavCodec(options.system_id, 1)
        aq_cls = mavlink.MAVLink_attitude_quaternion_message
        self._aq_unpacker = FastUnpacker(self.codec_sim, aq_cls)
        truth_cls = mavlink.MAVLink_hil_state_quaternion_message
        self._truth_unpacker = FastUnpacker(self.codec_sim, truth_cls)
        self._pack_actuators = FastPacker(
            self.codec_sim, mavlink.MAVLink_hil_actuator_controls_message
        ).pack
        self._actuator_flags = HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if options.lockstep else 0
        self.codec_gcs = MavCodec(
            options.system_id,
            1,
            signing_key=options.signing_key,
            allow_unsigned=(lambda msg_id: msg_id in UNSIGNED_OK) if options.signing_key else None,
        )
        # the 50 Hz streams through pre-built packers, pymavlink's bytes (protocol/mavpack.py)
        self._gcs_encode = MessagePacker(self.codec_gcs).encode
        self.gcs = GcsProtocol(
            self.core,
            self.store,
            options.system_id,
            on_params_changed=self._save_params,
            bad_packet_count=self._bad_packet_count,
            autopilot=options.autopilot,
        )
        self.sim_link: UdpLink | None = None
        self.gcs_links: list[UdpLink] = []
        self.tlog: Any = None
        self.poller: select.epoll | None = None
        self.running = False
        self.player = ScenarioPlayer(options.scenario) if options.scenario else None
        self.scenario_done = False
        self.steps = 0
        self.last_answer: tuple[int, bytes] | None = None  # (t_ms, packet) for lockstep resends
        self.t_sim = 0.0
        self._next_sim_heartbeat = 0.0
        # the control period's ground-station packets, sent together at its end (None: send
        # each packet at once, as outside the control step)
        self._gcs_bundle: PacketBundle | None = None
        self._bundle = PacketBundle() if options.gcs_bundle else None
        self.errors: list[str] = []
        self.can: Any = None  # fc.link.can_output.CanOutput when a CAN bus is configured
        self._can_fd: int | None = None  # the bus's descriptor when the loop waits on it
        self.sensor_path: Any = None  # fc/estimation/fc_link.py SensorPath (estimator source)
        if options.attitude_source == "estimator":
            from fc.estimation.fc_link import SensorPath

            self.sensor_path = SensorPath(self.codec_sim, self.core, store=self.store)
        elif options.attitude_source != "truth":
            raise ValueError(f"attitude source must be truth or estimator, got "
                             f"{options.attitude_source!r}")

    # -- life cycle ----------------------------------------------------------------------------
    def start(self) -> None:
        """Load parameters, open sockets and the tlog.

        Raises:
            LinkError: a socket could not be bound.
            ParamError: the parameter file is unreadable or has a bad line or value (one
                message naming the file and the first problems; nothing is half applied).
        """
        problems = self.store.load()
        if problems:
            more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
            raise ParamError(
                f"invalid parameter file, fix or remove it: {'; '.join(problems[:3])}{more}"
            )
        problems = apply_start_values(self.store, self.opt.vehicle, self.opt.param_overrides)
        if problems:
            raise ParamError("; ".join(problems))
        self.core.set_params(self.store.attitude)
        self.core.set_config(self.store.config)
        self.poller = select.epoll()
        self.sim_link = UdpLink(self.opt.sim).open()
        self.poller.register(self.sim_link.fileno(), select.EPOLLIN)
        for ep, targets in self.opt.gcs:
            # a sender becomes a peer (gets telemetry) only once it has sent a valid packet
            link = UdpLink(ep, targets, auto_peers=False).open()
            self.gcs_links.append(link)
            self.poller.register(link.fileno(), select.EPOLLIN)
        if self.opt.tlog_path is not None:
            from protocol.tlog import SimClock, TlogWriter

            # lockstep: stamps on the simulated time from the start of the run (DESIGN.md)
            sim_clock = self.opt.lockstep and not self.opt.tlog_wall_clock
            clock = SimClock(lambda: self.t_sim) if sim_clock else None
            self.tlog = TlogWriter(self.opt.tlog_path, clock_us=clock)
            self.tlog.open()
            # the flight's record: log only, from the logger's component (never on a link)
            rec_codec = MavCodec(self.opt.system_id, RECORD_COMPONENT_ID)
            for m in record_messages(self.gcs, self.opt.vehicle):
                self._log(rec_codec.encode(m))
        self.running = True

    def close(self) -> None:
        self.running = False
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        for link in [self.sim_link, *self.gcs_links]:
            if link is not None:
                link.close()
        self.gcs_links = []
        self.sim_link = None
        if self.poller is not None:
            self.poller.close()
            self.poller = None

    def stop(self, *_args: object) -> None:
        self.running = False

    def _bad_packet_count(self) -> int:
        """Malformed input on every link (SYS_STATUS errors_comm): MAVLink packets and CAN
        frames or transfers that break DroneCAN's rules (not foreign traffic)."""
        bad = self.codec_gcs.stats.packets_bad + self.codec_sim.stats.packets_bad
        port = getattr(self.can, "port", None)
        if port is not None:
            bad += port.counters.rx.malformed
            # the UDP loopback bus drops datagrams that are not frames of a bus member
            link = getattr(getattr(port, "bus", None), "counters", None)
            bad += getattr(link, "rx_invalid", 0) + getattr(link, "rx_foreign", 0)
        return int(bad)

    def _save_params(self) -> None:
        try:
            self.store.save()
        except OSError as exc:
            log.error("cannot save parameters: %s", exc)
            self._gcs_broadcast(self.gcs.statustext(MAV_SEVERITY_WARNING, "Param save failed"))

    # -- sending -------------------------------------------------------------------------------
    def _log(self, packet: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(packet)

    def _send_sim(self, msg: Any) -> bytes:
        buf = self.codec_sim.encode(msg)
        assert self.sim_link is not None
        self.sim_link.send(buf)
        self._log(buf)
        return buf

    def _gcs_broadcast(self, msg: Any) -> None:
        buf = self._gcs_encode(msg)
        bundle = self._gcs_bundle
        if bundle is not None:
            bundle.add(buf)
        else:
            for link in self.gcs_links:
                link.send(buf)
        self._log(buf)

    def _gcs_send_bundle(self) -> None:
        """Send the control period's ground-station packets: one datagram per link."""
        bundle, self._gcs_bundle = self._gcs_bundle, None
        if bundle is not None:
            for datagram in bundle.take():
                for link in self.gcs_links:
                    link.send(datagram)

    def _gcs_reply(self, msg: Any, link: UdpLink, addr: tuple[str, int]) -> None:
        buf = self.codec_gcs.encode(msg)
        link.send(buf, addr)
        self._log(buf)

    # -- the hot path --------------------------------------------------------------------------
    def _on_sim_datagram(self, data: bytes, t_wall: float) -> None:
        sp = self.sensor_path
        if sp is not None:  # the estimator path: HIL_SENSOR samples, SYSTEM_TIME ticks
            tick = sp.on_datagram(data, self._log)
            if tick is not None:
                if tick:
                    t_ms, q, w = sp.answer
                    self._on_attitude(t_ms, q, w, t_wall)
                self._flush_events()
                return
        fast = self._aq_unpacker.unpack(data)
        if fast is not None:  # the hot path: one ATTITUDE_QUATERNION per datagram
            self._log(data)
            f = fast[2]
            self._on_attitude(f[0], (f[1], f[2], f[3], f[4]), (f[5], f[6], f[7]), t_wall)
            return
        truth = self._truth_unpacker.unpack(data)
        if truth is not None:
            self._log(data)  # ground truth: the log and the altitude modes; the law never sees it
            self._on_truth(truth[2])
            return
        for msg in self.codec_sim.decode(data):
            self._log(msg.get_msgbuf())
            if msg.get_type() == "ATTITUDE_QUATERNION":
                self._on_attitude(
                    msg.time_boot_ms,
                    (msg.q1, msg.q2, msg.q3, msg.q4),
                    (msg.rollspeed, msg.pitchspeed, msg.yawspeed),
                    t_wall,
                )
            elif msg.get_type() == "BATTERY_STATUS":
                self.gcs.battery = msg  # the simulator's pack: SYS_STATUS and BATTERY_STATUS
            elif msg.get_type() == "HIL_STATE_QUATERNION":
                self._on_truth(tuple(
                    [msg.time_usec, *msg.attitude_quaternion, msg.rollspeed, msg.pitchspeed,
                     msg.yawspeed, msg.lat, msg.lon, msg.alt, msg.vx, msg.vy, msg.vz]
                ))

    def _on_truth(self, f: tuple[Any, ...]) -> None:
        """HIL_STATE_QUATERNION's fields in wire order: the altitude (AMSL, mm) and velocity
        (NED, cm/s) for the vertical modes (fc/core.py; the barometer will replace it)."""
        alt, vn, ve, vd = f[10], f[11], f[12], f[13]
        self.core.on_vertical(Vertical(
            t_sim=f[0] * 1e-6, alt_amsl=alt * 1e-3, climb_rate=-vd * 0.01, lat_e7=f[8],
            lon_e7=f[9], vel_ned=(vn * 0.01, ve * 0.01, vd * 0.01),
        ))

    def _on_attitude(
        self, t_ms: int, q_raw: tuple[float, ...], w: tuple[float, float, float], t_wall: float
    ) -> None:
        """One telemetry sample: attitude (unit quaternion) and body rates (rad/s)."""
        if self.core.telemetry_lost:
            # a (re)started simulator: its clock starts again, forget the old period
            self.last_answer = None
        last = self.last_answer
        if last is not None and last[0] == t_ms:
            # the simulator repeated telemetry we answered: resend, do not step the law again
            assert self.sim_link is not None
            self.sim_link.send(last[1])
            self._log(last[1])
            return
        if last is not None and t_ms < last[0] and last[0] - t_ms < 1000:
            return  # a late duplicate of older telemetry
        try:
            q = qm.validate_unit(q_raw, tolerance=0.05)
        except ValueError:
            self.codec_sim.stats.count_bad("bad attitude quaternion")
            return
        if not (math.isfinite(w[0]) and math.isfinite(w[1]) and math.isfinite(w[2])):
            self.codec_sim.stats.count_bad("bad body rates")
            return
        t_sim = t_ms * 1e-3
        self.t_sim = t_sim
        if self.opt.start_armed and self.steps == 0:
            start_in_the_air(self.core, t_wall)
        if self.player is not None:
            self._play(t_sim, t_wall)
        step = self.core.on_attitude(t_sim, q, w, t_wall)
        m = step.motors
        armed = self.core.armed
        # wire order: time_usec, flags, controls[16], mode
        buf = self._pack_actuators(
            t_ms * 1000,
            self._actuator_flags,
            m[0], m[1], m[2], m[3], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            MAV_MODE_FLAG_SAFETY_ARMED if armed else 0,
        )  # fmt: skip
        assert self.sim_link is not None
        self.sim_link.send(buf)
        self._log(buf)
        self.last_answer = (t_ms, buf)
        for sink in self.opt.extra_outputs:
            sink(m, armed, t_sim)
        self.steps += 1
        self._gcs_bundle = self._bundle
        try:
            if self.core.target_changed:
                self.core.target_changed = False
                tgt = self.gcs.make_message(mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, t_sim)
                self._gcs_broadcast(tgt)
            for s in self.gcs.streams(t_sim, t_wall):
                self._gcs_broadcast(s)
            if self.can is not None:
                # where the loop waits on the bus's descriptor, it reads the bus when ready
                self._service_can(t_sim, t_wall, read=self._can_fd is None)
            self._flush_events()
        finally:
            self._gcs_send_bundle()

    def _service_can(self, t_sim: float, t_wall: float, read: bool = True) -> None:
        """Read ESC status from the bus; tell the ground station about ESC health changes."""
        for severity, text in self.can.service(t_sim, t_wall, read):
            log.warning("%s", text)
            self._gcs_broadcast(self.gcs.statustext(severity, text))
        esc = self.can.esc_status_message(t_sim) if self.opt.esc_status else None
        if esc is not None:
            self._gcs_broadcast(esc)

    def _play(self, t_sim: float, t_wall: float) -> None:
        assert self.player is not None
        for ev in self.player.due(t_sim):
            if ev.arm:
                ok, reason = self.core.arm(t_wall)
                if not ok:
                    self.errors.append(reason)
                    log.error("scenario: %s", reason)
                    self._gcs_broadcast(self.gcs.statustext(2, reason))
            if ev.disarm:
                self.core.disarm()
            if ev.q is not None or ev.thrust is not None:
                why = step_not_flown(self.core)
                if why is not None:
                    # said now, in the log too: the launcher's report fails the run on it
                    text = f"Scenario step at {ev.t:.2f} s not flown: {why}"
                    self.errors.append(text)
                    log.error("scenario: %s", text)
                    for m in self.gcs.statustexts(MAV_SEVERITY_WARNING, text):
                        self._gcs_broadcast(m)
                if self.core.main_mode == MainMode.OFFBOARD:
                    self.core.set_mode(MainMode.STABILIZED)
                q = ev.q if ev.q is not None else self.core.target.q
                thrust = ev.thrust if ev.thrust is not None else self.player.scenario.thrust
                self.core.set_target(q, thrust, t_sim=t_sim, t_wall=t_wall)
        if self.player.finished(t_sim) and not self.scenario_done:
            self.scenario_done = True
            if self.opt.exit_after_scenario:
                self.running = False

    def _flush_events(self) -> None:
        if self.core.events:
            for ev in self.core.take_events():
                log.info("%s", ev.text)
                for m in self.gcs.statustexts(ev.severity, ev.text):
                    self._gcs_broadcast(m)

    # -- ground stations -----------------------------------------------------------------------
    def _on_gcs_datagram(
        self, link: UdpLink, data: bytes, addr: tuple[str, int], t_wall: float
    ) -> None:
        msgs = self.codec_gcs.decode(data)
        if msgs:
            link.add_peer(addr)
        for msg in msgs:
            self._log(msg.get_msgbuf())
            if msg.get_srcSystem() == self.opt.system_id and msg.get_srcComponent() == 1:
                continue  # our own packets echoed by a router
            for reply, to_sender in self.gcs.handle(msg, self.t_sim, t_wall):
                if to_sender:
                    self._gcs_reply(reply, link, addr)
                else:
                    self._gcs_broadcast(reply)
        self._flush_events()

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> int:
        """Run until stopped (signal, scenario end). Returns the process exit code."""
        assert self.poller is not None and self.sim_link is not None
        poll = self.poller.poll
        sim_link = self.sim_link
        sim_fd = sim_link.fileno()
        gcs_by_fd = {link.fileno(): link for link in self.gcs_links}
        monotonic = time.monotonic
        core = self.core
        spin_s = self.opt.spin_wait_s if self.opt.lockstep else 0.0
        can_fd = self.can.receive_fd() if self.can is not None else None
        if can_fd is not None:
            self.poller.register(can_fd, select.EPOLLIN)
            self._can_fd = can_fd
        t_wall = monotonic()
        while self.running:
            if t_wall >= self._next_sim_heartbeat:
                # tells the simulator we are here (it sends nothing before it hears from us)
                self._send_sim(self.gcs.heartbeat())
                # 10 Hz until the simulator answers, so a late-starting one links at once
                self._next_sim_heartbeat = t_wall + (0.1 if core.telemetry_lost else 1.0)
            if spin_s > 0.0:
                events = poll(0.0)
                if not events:
                    # lockstep: the answer is usually tens of microseconds away; a short spin
                    # saves the sleep and wake-up (and the cold caches) of a blocking wait
                    deadline = monotonic() + spin_s
                    while not events and monotonic() < deadline:
                        events = poll(0.0)
                    if not events:
                        events = poll(0.01)
            else:
                # one blocking wait (a poll(0) first would be a second system call, and system
                # calls are much of what a lockstep period costs)
                events = poll(0.01)
            t_wall = monotonic()
            for fd, _mask in events:
                if fd == sim_fd:
                    data = sim_link.recv_one()
                    if data is not None:
                        self._on_sim_datagram(data, t_wall)
                elif fd == can_fd:
                    self._service_can(self.t_sim, t_wall)
                else:
                    link = gcs_by_fd[fd]
                    for data, addr in link.recv_all():
                        self._on_gcs_datagram(link, data, addr, t_wall)
            if not events or core.telemetry_lost:
                # idle: wall-clock streams and failsafes still run without the simulator
                core.check_failsafes(t_wall)
                if self.can is not None:
                    self._service_can(self.t_sim, t_wall)
                for s in self.gcs.streams(self.t_sim, t_wall):
                    if (
                        s.get_msgId()
                        in (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_SYS_STATUS)
                        or not core.telemetry_lost
                    ):
                        self._gcs_broadcast(s)
                self._flush_events()
        return 0


def install_signal_handlers(fc: FlightController) -> None:
    signal.signal(signal.SIGINT, fc.stop)
    signal.signal(signal.SIGTERM, fc.stop)
