"""The flight controller's state machine: arming, modes, targets, failsafes, one control step.

Pure: no socket, no clock. Every method takes the times it needs: ``t_sim`` (s, simulation
time, from the telemetry) and, where a timeout must also hold when simulation time stops (the
simulator is gone) or when a peer runs on the wall clock (a ground station), ``t_wall`` (s).

Timeouts (see docs/FLIGHT_CONTROLLER.md):

- telemetry loss (simulator silent): wall clock, because simulation time stops with it;
- setpoint loss in OFFBOARD: trips only when *both* clocks have passed the timeout since the
  last setpoint. In real time both agree; in lockstep at any speed a wall-clock ground
  station streaming at 20 Hz never trips it, and a stream that stops is noticed within the
  timeout of whichever clock is slower. So it never trips spuriously at high speed factors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from fc.control.mixer import Mixer, MixerOutput
from fc.control.px4.chain import Px4Chain, collective_command
from fc.control.slerp import SlerpAttitudeController, max_axis_torques
from fc.link.latency import LatencyConfig, LinkDelayCompensator, scale_torque
from fc.params.table import AttitudeParams, hover_thrust_fraction
from geometry import quaternion as qm

ZERO3: qm.Vec3 = (0.0, 0.0, 0.0)


class MainMode(IntEnum):
    """PX4 main modes (custom_mode = main << 16 | sub << 24)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


AUTO_LOITER = 3  # PX4 AUTO sub-mode LOITER: what MAVSDK asks for as HOLD


@dataclass(frozen=True)
class FcConfig:
    """Process-level settings (all validated by the FC parameter table)."""

    setpoint_timeout_s: float = 0.5  # OFFBOARD setpoint loss -> STABILIZED level
    telemetry_timeout_s: float = 0.3  # wall clock: simulator silent -> motors off, disarm
    arm_max_tilt_deg: float = 30.0  # pre-arm: refuse when tilted more than this
    thrust_tilt_max_deg: float = 60.0  # cap of the hover tilt compensation
    dt_min_s: float = 0.0005  # clamp of the law's dt taken from telemetry timestamps
    dt_max_s: float = 0.02


@dataclass(frozen=True)
class Event:
    """Something to tell the ground station (STATUSTEXT): severity per MAV_SEVERITY."""

    severity: int
    text: str


MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6


@dataclass(frozen=True)
class ControlStep:
    """The result of one control step."""

    motors: tuple[float, float, float, float]  # [0, 1], PX4 order; zeros while disarmed
    torque_demand: qm.Vec3  # N*m, what the law asked for
    thrust_demand: float  # fraction of max total thrust
    mix: MixerOutput | None
    angle_error: float  # rad, remaining rotation to the target


@dataclass
class Target:
    q: qm.Quat = qm.IDENTITY
    thrust: float | None = None  # None: hover thrust compensated for tilt
    w_ff: qm.Vec3 = ZERO3


@dataclass
class FlightCore:
    """Arming, modes and the control step around the attitude law and the mixer."""

    params: AttitudeParams
    config: FcConfig = field(default_factory=FcConfig)
    armed: bool = False
    main_mode: int = MainMode.STABILIZED
    sub_mode: int = 0
    target: Target = field(default_factory=Target)
    events: list[Event] = field(default_factory=list)
    target_changed: bool = False  # set when q_B changes; the process sends ATTITUDE_TARGET now

    def __post_init__(self) -> None:
        self._build()
        self.last_q: qm.Quat | None = None
        self.last_w: qm.Vec3 = ZERO3
        self.last_t_sim: float | None = None
        self.last_telemetry_wall: float | None = None
        self.telemetry_lost = True
        self.last_setpoint_sim = -math.inf
        self.last_setpoint_wall = -math.inf
        self.last_step: ControlStep | None = None
        self.latency_config: LatencyConfig | None = None  # None: no link-delay compensation
        self.link_delay: LinkDelayCompensator | None = None

    # -- configuration -----------------------------------------------------------------------
    def _build(self) -> None:
        # ATT_CONTROLLER: 0 = SLERP law + mixer, 1 = PX4 v1.16.1's chain (its own allocator)
        self.controller: SlerpAttitudeController | Px4Chain = (
            Px4Chain(self.params)
            if self.params.controller == 1
            else SlerpAttitudeController(self.params)
        )
        self.mixer = Mixer(self.params)
        self.hover = hover_thrust_fraction(self.params)
        # N*m per unit of normalized torque (ACTUATOR_CONTROL_TARGET), per body axis
        self.torque_norm = max_axis_torques(self.params)
        self._cos_tilt_cap = math.cos(math.radians(self.config.thrust_tilt_max_deg))
        self._build_link_delay()

    def _build_link_delay(self) -> None:
        cfg = getattr(self, "latency_config", None)
        old = getattr(self, "link_delay", None)
        if isinstance(self.controller, SlerpAttitudeController):
            # a delayed, jittery link would be learned as rotor lag (fc/control/slerp.py)
            self.controller.learn_lag = cfg is None
        if cfg is None:
            self.link_delay = None
            return
        p = self.params
        self.link_delay = LinkDelayCompensator(
            (p.ixx, p.iyy, p.izz), 0.5 * (p.motor_tau_up + p.motor_tau_down), cfg
        )
        if old is not None:
            self.link_delay.clock = old.clock  # the clock estimate survives a parameter change

    def enable_link_delay(self, config: LatencyConfig | None = None) -> None:
        """Compensate the transport delay of a real-time link (fc/link/latency.py): the law steers
        on the state predicted to when the command takes effect. Never in lockstep, where
        there is no transport delay in simulation time. ``t_wall`` must then be a clock that
        runs at the simulator's real-time rate (the process's monotonic clock)."""
        self.latency_config = config or LatencyConfig()
        self._build_link_delay()

    def set_params(self, params: AttitudeParams) -> None:
        """Swap the parameter set (law and mixer rebuilt; integrator state reset)."""
        self.params = params
        self._build()

    def set_config(self, config: FcConfig) -> None:
        self.config = config
        self._cos_tilt_cap = math.cos(math.radians(config.thrust_tilt_max_deg))

    def _say(self, severity: int, text: str) -> None:
        self.events.append(Event(severity, text))

    def take_events(self) -> list[Event]:
        out, self.events = self.events, []
        return out

    # -- modes and targets -------------------------------------------------------------------
    @property
    def custom_mode(self) -> int:
        return (self.sub_mode << 24) | (self.main_mode << 16)

    def mode_name(self) -> str:
        if self.main_mode == MainMode.AUTO and self.sub_mode == AUTO_LOITER:
            return "HOLD"
        try:
            return MainMode(self.main_mode).name
        except ValueError:
            return f"MODE{self.main_mode}"

    def set_mode(self, main_mode: int, sub_mode: int = 0) -> tuple[bool, str]:
        """Ask for a PX4 main/sub mode. Returns (accepted, reason)."""
        if main_mode == MainMode.OFFBOARD:
            pass
        elif main_mode == MainMode.STABILIZED:
            sub_mode = 0
        elif main_mode == MainMode.AUTO and sub_mode == AUTO_LOITER:
            pass
        else:
            return False, f"mode {main_mode}/{sub_mode} not supported (OFFBOARD, STABILIZED, HOLD)"
        if (main_mode, sub_mode) != (self.main_mode, self.sub_mode):
            self.main_mode, self.sub_mode = main_mode, sub_mode
            self._say(MAV_SEVERITY_INFO, f"Mode: {self.mode_name()}")
        return True, "ok"

    def set_target(
        self,
        q: qm.Quat,
        thrust: float | None = None,
        w_ff: qm.Vec3 = ZERO3,
        *,
        t_sim: float,
        t_wall: float,
    ) -> None:
        """Set the attitude target ``q_B`` (already validated unit), thrust and feed-forward."""
        q = qm.canonical(q)
        if q != self.target.q:
            self.target_changed = True
        self.target = Target(q=q, thrust=thrust, w_ff=w_ff)
        self.last_setpoint_sim = t_sim
        self.last_setpoint_wall = t_wall

    def level_target(self) -> None:
        """Stabilized level: keep the current yaw, zero roll and pitch, hover thrust."""
        yaw = 0.0
        if self.last_q is not None:
            yaw = qm.to_euler(self.last_q)[2]
        q = qm.canonical(qm.from_euler(0.0, 0.0, yaw))
        if q != self.target.q:
            self.target_changed = True
        self.target = Target(q=q)

    # -- arming --------------------------------------------------------------------------------
    def arm(self, t_wall: float, force: bool = False) -> tuple[bool, str]:
        """Arm after the pre-arm checks (fresh telemetry, level enough, valid target)."""
        if self.armed:
            return True, "already armed"
        if not force:
            if self.last_q is None or self.telemetry_lost:
                return False, "Arming denied: no attitude telemetry"
            assert self.last_telemetry_wall is not None
            if t_wall - self.last_telemetry_wall > self.config.telemetry_timeout_s:
                return False, "Arming denied: attitude telemetry stale"
            r, p, _ = qm.to_euler(self.last_q)
            tilt = math.degrees(math.acos(max(-1.0, min(1.0, math.cos(r) * math.cos(p)))))
            if tilt > self.config.arm_max_tilt_deg:
                return (
                    False,
                    f"Arming denied: tilted {tilt:.0f} deg"
                    f" (max {self.config.arm_max_tilt_deg:.0f})",
                )
        if not all(math.isfinite(c) for c in self.target.q):
            return False, "Arming denied: no valid attitude target"
        self.armed = True
        self.controller.reset()
        if self.link_delay is not None:
            self.link_delay.reset_commands()
        self._say(MAV_SEVERITY_INFO, "Armed")
        return True, "armed"

    def disarm(self, reason: str = "Disarmed") -> None:
        if self.armed:
            self.armed = False
            self._say(
                MAV_SEVERITY_NOTICE if reason == "Disarmed" else MAV_SEVERITY_CRITICAL, reason
            )
        self.controller.reset()
        if self.link_delay is not None:
            self.link_delay.reset_commands()

    # -- failsafes --------------------------------------------------------------------------
    def check_failsafes(self, t_wall: float) -> None:
        """Run the timeouts; called on every telemetry message and on every idle tick."""
        if (
            not self.telemetry_lost
            and self.last_telemetry_wall is not None
            and t_wall - self.last_telemetry_wall > self.config.telemetry_timeout_s
        ):
            self.telemetry_lost = True
            self._say(MAV_SEVERITY_CRITICAL, "Simulator telemetry lost: motors off")
            self.disarm("Failsafe: telemetry lost, disarmed")
        if self.main_mode == MainMode.OFFBOARD and self.last_t_sim is not None:
            timeout = self.config.setpoint_timeout_s
            if (
                self.last_t_sim - self.last_setpoint_sim > timeout
                and t_wall - self.last_setpoint_wall > timeout
            ):
                self.main_mode, self.sub_mode = MainMode.STABILIZED, 0
                self.level_target()
                self._say(MAV_SEVERITY_WARNING, "Offboard setpoints lost: Mode: STABILIZED (level)")

    # -- the control step -------------------------------------------------------------------
    def on_attitude(self, t_sim: float, q: qm.Quat, w_body: qm.Vec3, t_wall: float) -> ControlStep:
        """One control step for telemetry at ``t_sim`` (s); ``q`` is a valid unit quaternion."""
        if self.telemetry_lost:
            self.telemetry_lost = False
            if self.last_telemetry_wall is not None:
                self._say(MAV_SEVERITY_INFO, "Simulator telemetry back")
        dt = 0.002 if self.last_t_sim is None else t_sim - self.last_t_sim
        dt = min(max(dt, self.config.dt_min_s), self.config.dt_max_s)
        self.last_q, self.last_w = q, w_body
        self.last_t_sim = t_sim
        self.last_telemetry_wall = t_wall
        self.check_failsafes(t_wall)
        tgt = self.target
        link_delay = self.link_delay
        if link_delay is not None:
            # steer on the state when the answer takes effect (real time only)
            pred = link_delay.predict(t_sim, t_wall, q, w_body)
            q_c, w_c, g = pred.q, pred.w_body, pred.derate
        else:
            q_c, w_c, g = q, w_body, 1.0
        if not self.armed:
            angle = qm.angle_between(q, tgt.q)
            step = ControlStep((0.0, 0.0, 0.0, 0.0), ZERO3, 0.0, None, angle)
            self.last_step = step
            return step
        # on a jittery link, steer with a fraction g of the law's authority: the remaining
        # angle scaled by g (the target moved toward the attitude: angle gain and braking
        # acceleration times g) ...
        if isinstance(self.controller, Px4Chain):
            return self._px4_step(self.controller, q, w_body, dt)
        q_goal = tgt.q if g >= 1.0 else qm.slerp(q_c, tgt.q, g)
        out = self.controller.update(q_c, w_c, q_goal, dt, tgt.w_ff)
        torque = out.torque
        if g < 1.0:
            # ... and the same fraction of the rate loop's feedback (gyroscopic and integral
            # terms kept), so braking asks for no more acceleration than it will get
            torque = scale_torque(torque, self.controller.integral_torque, w_c,
                                  (self.params.ixx, self.params.iyy, self.params.izz), g)
        thrust = tgt.thrust
        if thrust is None:
            # hover thrust compensated for tilt, the compensation capped
            c = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])  # cos(tilt) = R[2][2]
            thrust = min(1.0, self.hover / max(c, self._cos_tilt_cap))
        mix = self.mixer.mix(thrust, torque)
        # the integrator freezes while the mixer saturates (anti-windup)
        if g < 1.0:
            # the law's rotor-lag model must see the scaled torque the rotors were asked for
            # (set_saturated takes it as the model's input only when saturated is True; a
            # second call clears the flag that the integrator's anti-windup reads)
            self.controller.set_saturated(True, mix.torque)
            if not mix.saturated:
                self.controller.set_saturated(False)
        else:
            self.controller.set_saturated(mix.saturated, mix.torque)
        if link_delay is not None:
            link_delay.record(t_wall, mix.torque, self.controller.integral_torque, w_c)
        angle = out.angle_remaining if g >= 1.0 else out.angle_remaining / g
        step = ControlStep(mix.motors, torque, thrust, mix, angle)
        self.last_step = step
        return step

    def _px4_step(self, chain: Px4Chain, q: qm.Quat, w_body: qm.Vec3, dt: float) -> ControlStep:
        """ATT_CONTROLLER = 1: PX4's chain on the measured state (PX4 has no link-delay
        compensation); the target's body yaw rate is PX4's yaw feed-forward (mavlink_receiver
        passes SET_ATTITUDE_TARGET's body_yaw_rate as yaw_sp_move_rate); the collective is
        converted to PX4's normalized thrust. ``mix`` is None (the chain allocates itself);
        ``torque_demand`` is PX4's normalized torque times ``torque_norm``, so
        ACTUATOR_CONTROL_TARGET reports PX4's own torque setpoint."""
        tgt = self.target
        thrust = tgt.thrust
        if thrust is None:
            c = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
            thrust = min(1.0, self.hover / max(c, self._cos_tilt_cap))
        out = chain.update(q, w_body, tgt.q, dt, collective_command(self.params, thrust),
                           tgt.w_ff[2])
        n = self.torque_norm
        tau = out.torque_sp
        step = ControlStep(out.motors, (tau[0] * n[0], tau[1] * n[1], tau[2] * n[2]), thrust,
                           None, qm.angle_between(q, tgt.q))
        self.last_step = step
        return step
