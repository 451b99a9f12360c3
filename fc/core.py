"""The flight controller's state machine: arming, modes, targets, failsafes, one control step.

Pure: no socket, no clock. Every method takes the times it needs: ``t_sim`` (s, simulation
time, from the telemetry) and, where a timeout must also hold when simulation time stops (the
simulator is gone) or when a peer runs on the wall clock (a ground station), ``t_wall`` (s).

Timeouts (see docs/FLIGHT_CONTROLLER.md):

- telemetry loss (simulator silent): wall clock, because simulation time stops with it; in
  lockstep a longer one (``telemetry_timeout_lockstep_s``): there a stall costs no simulated
  time (the vehicle waits with the simulator), so the timeout only has to notice a simulator
  that is gone, not trip on a loaded machine's pause;
- setpoint loss in OFFBOARD: trips only when *both* clocks have passed the timeout since the
  last setpoint. In real time both agree; in lockstep at any speed a wall-clock ground
  station streaming at 20 Hz never trips it, and a stream that stops is noticed within the
  timeout of whichever clock is slower. So it never trips spuriously at high speed factors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

from fc.control.altitude import AltitudeController, AltitudeGains, stick_climb_rate
from fc.control.mixer import Mixer, MixerOutput
from fc.control.px4.chain import Px4Chain, collective_command
from fc.control.slerp import SlerpAttitudeController, max_axis_torques
from fc.link.latency import LatencyConfig, LinkDelayCompensator, scale_torque
from fc.params.table import AttitudeParams, hover_thrust_fraction
from geometry import quaternion as qm

ZERO3: qm.Vec3 = (0.0, 0.0, 0.0)
TAKEOFF_BRAKE_ACC = 1.0  # m/s^2: the take-off setpoint's deceleration into its goal


class MainMode(IntEnum):
    """PX4 main modes (custom_mode = main << 16 | sub << 24)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


AUTO_TAKEOFF = 2  # PX4 AUTO sub-mode TAKEOFF (MAV_CMD_NAV_TAKEOFF)
AUTO_LOITER = 3  # PX4 AUTO sub-mode LOITER: what MAVSDK asks for as HOLD
AUTO_LAND = 6  # PX4 AUTO sub-mode LAND (MAV_CMD_NAV_LAND)

#: (main, sub) -> the name PX4 and its ground stations give the mode
MODE_NAMES: dict[tuple[int, int], str] = {
    (1, 0): "MANUAL",
    (2, 0): "ALTCTL",
    (3, 0): "POSCTL",
    (4, AUTO_TAKEOFF): "TAKEOFF",
    (4, AUTO_LOITER): "HOLD",
    (4, AUTO_LAND): "LAND",
    (5, 0): "ACRO",
    (6, 0): "OFFBOARD",
    (7, 0): "STABILIZED",
}
#: the modes this flight controller flies
SUPPORTED_MODES = ("STABILIZED", "ALTCTL", "OFFBOARD", "HOLD", "TAKEOFF", "LAND")


@dataclass(frozen=True)
class FcConfig:
    """Process-level settings (all validated by the FC parameter table)."""

    setpoint_timeout_s: float = 0.5  # OFFBOARD setpoint loss -> STABILIZED level
    telemetry_timeout_s: float = 0.3  # wall clock: simulator silent -> motors off, disarm
    telemetry_timeout_lockstep_s: float = 3.0  # the same in lockstep (wall clock)
    arm_max_tilt_deg: float = 30.0  # pre-arm: refuse when tilted more than this
    thrust_tilt_max_deg: float = 60.0  # cap of the hover tilt compensation
    dt_min_s: float = 0.0005  # clamp of the law's dt taken from telemetry timestamps
    dt_max_s: float = 0.02
    # -- sticks, altitude, take-off and landing (PX4's names and defaults, v1.16.1) --
    man_tilt_max_deg: float = 35.0  # MPC_MAN_TILT_MAX: full roll/pitch stick
    man_yaw_max_dps: float = 150.0  # MPC_MAN_Y_MAX: full yaw stick
    rc_loss_timeout_s: float = 0.5  # COM_RC_LOSS_T: MANUAL_CONTROL silent this long -> failsafe
    z_vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: float = 1.5  # MPC_Z_VEL_MAX_DN, m/s
    hold_dz: float = 0.1  # MPC_HOLD_DZ: stick dead zone around the centre (fraction)
    z_p: float = 1.0  # MPC_Z_P, 1/s
    z_vel_p_acc: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    z_vel_i_acc: float = 2.0  # MPC_Z_VEL_I_ACC, 1/s^2
    thr_min: float = 0.12  # MPC_THR_MIN, fraction of max thrust
    takeoff_speed: float = 1.5  # MPC_TKO_SPEED, m/s
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT, m above the current altitude (param7 NaN)
    land_speed: float = 0.7  # MPC_LAND_SPEED, m/s (below MPC_LAND_ALT2 above home)
    land_alt1_m: float = 10.0  # MPC_LAND_ALT1: above this (over home) descend at Z_VEL_MAX_DN
    land_alt2_m: float = 5.0  # MPC_LAND_ALT2: below this descend at LAND_SPEED
    land_trig_time_s: float = 1.0  # LNDMC_TRIG_TIME: ground contact this long = landed
    land_z_vel_max: float = 0.25  # LNDMC_Z_VEL_MAX, m/s: still enough to count as landed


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
    rate_setpoint: qm.Vec3 = ZERO3  # rad/s body FRD, the rate the law steers toward


@dataclass(frozen=True)
class Sticks:
    """MANUAL_CONTROL scaled: roll, pitch and yaw in [-1, 1], thrust in [0, 1]."""

    roll: float  # y / 1000
    pitch: float  # x / 1000 (forward stick = nose down)
    thrust: float  # z / 1000
    yaw: float  # r / 1000


@dataclass
class Vertical:
    """The latest altitude sample (the simulator's HIL_STATE_QUATERNION for now)."""

    t_sim: float  # s
    alt_amsl: float  # m
    climb_rate: float  # m/s, up
    lat_e7: int = 0
    lon_e7: int = 0
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m/s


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
        self.rate_lag_s = 0.0  # s, the lag of the rates `step` is given (set_rate_lag)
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
        # sticks (MANUAL_CONTROL), altitude and the vertical modes
        self.sticks: Sticks | None = None
        self.last_sticks_sim = -math.inf
        self.last_sticks_wall = -math.inf
        self.sticks_lost = False
        self.vertical: Vertical | None = None
        self.home_alt_amsl: float | None = None  # m, where the vehicle was armed
        self.alt_sp: float | None = None  # m AMSL, the altitude held (None: no altitude loop)
        self.takeoff_goal: float | None = None  # m AMSL
        self.yaw_sp: float | None = None  # rad, the heading sticks and vertical modes hold
        self._landed_since: float | None = None  # s (sim): ground contact seen since
        self._falling_said = False
        self._impact_said = False
        #: why the attitude is invalid (the estimator path's sensor fault), or None
        self.attitude_fault: str | None = None
        #: lockstep: the simulation clock is the only clock (DESIGN.md), so the pre-arm
        #: freshness check counts simulated time (set by the process shell)
        self.lockstep = False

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
        self._build_vertical()
        self._build_link_delay()
        if isinstance(self.controller, SlerpAttitudeController):
            # the sensor path's gyro low pass (set_rate_lag); survives a parameter change
            self.controller.set_rate_lag(self.rate_lag_s)

    def set_rate_lag(self, seconds: float) -> None:
        """The body rates given to `step` trail the true ones by this low-frequency lag, s (the
        sensor path's control-gyro filters, fc/estimation/control_gyro.py; 0 on the truth
        path): the SLERP law's torque learning then compares like with like
        (:meth:`fc.control.slerp.SlerpAttitudeController.set_rate_lag`)."""
        self.rate_lag_s = seconds
        if isinstance(self.controller, SlerpAttitudeController):
            self.controller.set_rate_lag(seconds)

    def _build_vertical(self) -> None:
        c = self.config
        gains = AltitudeGains(
            z_p=c.z_p, vel_p=c.z_vel_p_acc, vel_i=c.z_vel_i_acc, vel_max_up=c.z_vel_max_up,
            vel_max_dn=c.z_vel_max_dn, thr_min=c.thr_min, tilt_cap_cos=self._cos_tilt_cap,
        )
        old = getattr(self, "altitude_ctl", None)
        self.altitude_ctl = AltitudeController(gains, self.hover)
        if old is not None:
            self.altitude_ctl.integral = old.integral  # a parameter change is no bump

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
        self._build_vertical()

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
        name = MODE_NAMES.get((self.main_mode, self.sub_mode if self.main_mode == 4 else 0))
        return name if name is not None else f"MODE{self.main_mode}/{self.sub_mode}"

    @property
    def altitude(self) -> float | None:
        """The latest altitude AMSL, m (None before the simulator has sent one)."""
        return None if self.vertical is None else self.vertical.alt_amsl

    def vertical_active(self) -> bool:
        """The collective comes from the altitude loop (ALTCTL, TAKEOFF, HOLD, LAND)."""
        return self.vertical is not None and (
            self.main_mode == MainMode.ALTCTL
            or (self.main_mode == MainMode.AUTO
                and self.sub_mode in (AUTO_TAKEOFF, AUTO_LOITER, AUTO_LAND))
        )

    def set_mode(self, main_mode: int, sub_mode: int = 0) -> tuple[bool, str]:
        """Ask for a PX4 main/sub mode. Returns (accepted, reason)."""
        if main_mode in (MainMode.STABILIZED, MainMode.OFFBOARD, MainMode.ALTCTL):
            sub_mode = 0
        elif main_mode == MainMode.AUTO and sub_mode in (AUTO_LOITER, AUTO_TAKEOFF, AUTO_LAND):
            pass
        else:
            name = MODE_NAMES.get((main_mode, sub_mode if main_mode == 4 else 0))
            what = name or f"{main_mode}/{sub_mode}"
            return False, f"Mode {what} not supported: {', '.join(SUPPORTED_MODES)}"
        needs_alt = main_mode == MainMode.ALTCTL or (
            main_mode == MainMode.AUTO and sub_mode in (AUTO_TAKEOFF, AUTO_LAND)
        )
        if needs_alt and self.vertical is None:
            name = MODE_NAMES[(main_mode, sub_mode)]
            return False, f"{name} refused: no altitude from the simulator"
        if (main_mode, sub_mode) == (self.main_mode, self.sub_mode):
            return True, "ok"
        if main_mode == MainMode.AUTO and sub_mode == AUTO_TAKEOFF and self.takeoff_goal is None:
            assert self.vertical is not None
            self.takeoff_goal = self.vertical.alt_amsl + self.config.takeoff_alt_m
        self.main_mode, self.sub_mode = main_mode, sub_mode
        self._enter_mode()
        self._say(MAV_SEVERITY_INFO, f"Mode: {self.mode_name()}")
        return True, "ok"

    def _enter_mode(self) -> None:
        """What a mode starts from: the heading and (vertical modes) the altitude to hold."""
        self._landed_since = None
        if self.last_q is not None:
            self.yaw_sp = qm.to_euler(self.last_q)[2]
        if self.main_mode != MainMode.AUTO or self.sub_mode != AUTO_TAKEOFF:
            self.takeoff_goal = None
        if not self.vertical_active():
            self.alt_sp = None
            return
        assert self.vertical is not None
        self.alt_sp = self.vertical.alt_amsl
        if self.main_mode == MainMode.AUTO and self.sub_mode in (AUTO_TAKEOFF, AUTO_LAND):
            self.level_target()  # level, heading held: there is no position control
        elif self.main_mode == MainMode.ALTCTL and not self._sticks_fresh():
            self.level_target()

    def takeoff(self, alt_amsl: float | None) -> tuple[bool, str]:
        """MAV_CMD_NAV_TAKEOFF: climb to ``alt_amsl`` (m AMSL, PX4's param7; None or NaN: the
        current altitude plus MIS_TAKEOFF_ALT) and hold it (HOLD), level, heading held."""
        if self.vertical is None:
            return False, "Takeoff refused: no altitude from the simulator"
        now = self.vertical.alt_amsl
        if alt_amsl is None or not math.isfinite(alt_amsl):
            goal = now + self.config.takeoff_alt_m
            self._say(MAV_SEVERITY_INFO,
                      f"Using default takeoff altitude: {self.config.takeoff_alt_m:.1f} m")
        elif alt_amsl < now:
            goal = now
            self._say(MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        else:
            goal = alt_amsl
        was = (self.main_mode, self.sub_mode)
        ok, reason = self.set_mode(MainMode.AUTO, AUTO_TAKEOFF)
        if not ok:
            return ok, reason
        self.takeoff_goal = goal
        if was == (MainMode.AUTO, AUTO_TAKEOFF):
            self._enter_mode()
            self.takeoff_goal = goal
        return True, "ok"

    def land(self) -> tuple[bool, str]:
        """MAV_CMD_NAV_LAND: descend where we are, level, and disarm on touchdown."""
        return self.set_mode(MainMode.AUTO, AUTO_LAND)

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
        self.yaw_sp = yaw

    # -- sticks and altitude -------------------------------------------------------------------
    def _sticks_fresh(self) -> bool:
        return self.sticks is not None and not self.sticks_lost

    def on_manual_control(self, sticks: Sticks, *, t_sim: float, t_wall: float) -> None:
        """MANUAL_CONTROL (already scaled and validated). In STABILIZED and ALTCTL the sticks
        fly: roll and pitch to a tilt of at most MPC_MAN_TILT_MAX (PX4's mapping: the
        rotation vector ``(roll, -pitch) * tilt_max`` limited to tilt_max, after the heading),
        yaw to a rate of at most MPC_MAN_Y_MAX, thrust straight through (STABILIZED) or a
        climb rate (ALTCTL)."""
        if self.sticks is None or self.sticks_lost:
            if self.sticks_lost:
                self._say(MAV_SEVERITY_INFO, "Manual control regained")
            self.sticks_lost = False
            if self.last_q is not None and self.main_mode in (MainMode.STABILIZED,
                                                              MainMode.ALTCTL):
                self.yaw_sp = qm.to_euler(self.last_q)[2]
        changed = sticks != self.sticks
        self.sticks = sticks
        self.last_sticks_sim, self.last_sticks_wall = t_sim, t_wall
        if changed and self.main_mode in (MainMode.STABILIZED, MainMode.ALTCTL):
            self._stick_target(0.0)

    def _stick_target(self, dt: float) -> None:
        """The attitude target from the sticks; ``dt`` (s) advances the heading setpoint."""
        st = self.sticks
        assert st is not None
        c = self.config
        if self.yaw_sp is None:
            self.yaw_sp = qm.to_euler(self.last_q)[2] if self.last_q is not None else 0.0
        yaw_rate = 0.0
        if abs(st.yaw) > c.hold_dz:
            yaw_rate = st.yaw * math.radians(c.man_yaw_max_dps)
            if dt > 0.0:
                y = self.yaw_sp + yaw_rate * dt
                self.yaw_sp = math.atan2(math.sin(y), math.cos(y))
        tilt_max = math.radians(c.man_tilt_max_deg)
        vx, vy = st.roll * tilt_max, -st.pitch * tilt_max
        n = math.hypot(vx, vy)
        if n > tilt_max:
            vx, vy = vx * tilt_max / n, vy * tilt_max / n
        q_yaw = (math.cos(0.5 * self.yaw_sp), 0.0, 0.0, math.sin(0.5 * self.yaw_sp))
        q = qm.canonical(qm.mul(q_yaw, qm.from_rotation_vector((vx, vy, 0.0))))
        thrust = st.thrust if self.main_mode == MainMode.STABILIZED else None
        # the yaw rate as feed-forward, in body axes
        w_ff = ZERO3
        if yaw_rate != 0.0:
            w_ff = qm.rotate_inverse(q, (0.0, 0.0, yaw_rate))
        if q != self.target.q and dt == 0.0:
            self.target_changed = True  # a new stick position (not the heading's drift)
        self.target = Target(q=q, thrust=thrust, w_ff=w_ff)

    def on_vertical(self, sample: Vertical) -> None:
        """An altitude sample (m AMSL, climb rate m/s up): the vertical modes fly on it. Says
        so when the vehicle falls disarmed and when it hits the ground hard."""
        prev = self.vertical
        self.vertical = sample
        if prev is None:
            return
        falling = -sample.climb_rate
        if not self.armed and falling > 3.0 and not self._falling_said:
            self._falling_said = True
            self._say(MAV_SEVERITY_CRITICAL,
                      f"Falling at {falling:.1f} m/s: disarmed in the air")
        if falling < 0.5:
            self._falling_said = False
        # ground contact stops a fast descent from one sample to the next
        v_before = -prev.climb_rate
        if v_before > 3.0 and falling < 0.3 * v_before and not self._impact_said:
            self._impact_said = True
            self._say(MAV_SEVERITY_CRITICAL, f"Hit the ground at {v_before:.1f} m/s")
        elif falling > 1.0:
            self._impact_said = False

    # -- arming --------------------------------------------------------------------------------
    def arm(self, t_wall: float, force: bool = False) -> tuple[bool, str]:
        """Arm after the pre-arm checks (fresh telemetry, level enough, valid target)."""
        if self.armed:
            return True, "already armed"
        if not force:
            if self.attitude_fault is not None:  # the estimator path (fc/estimation/)
                return False, f"Arming denied: {self.attitude_fault}"
            if self.last_q is None or self.telemetry_lost:
                return False, "Arming denied: no attitude telemetry"
            assert self.last_telemetry_wall is not None
            # in lockstep the flight controller's clock is the last telemetry's simulated time:
            # its age there is zero however long the machine took (a silent simulator is
            # telemetry_lost above); in real time the age is wall-clock time
            if not self.lockstep and (
                t_wall - self.last_telemetry_wall > self.config.telemetry_timeout_s
            ):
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
        self.altitude_ctl.reset()
        self._landed_since = None
        if self.vertical is not None:
            self.home_alt_amsl = self.vertical.alt_amsl
            if self.vertical_active():
                self.alt_sp = self.vertical.alt_amsl
        if self.link_delay is not None:
            self.link_delay.reset_commands()
        self._say(MAV_SEVERITY_INFO, "Armed")
        return True, "armed"

    def disarm(self, reason: str = "Disarmed", severity: int | None = None) -> None:
        if self.armed:
            self.armed = False
            if severity is None:
                severity = MAV_SEVERITY_NOTICE if reason == "Disarmed" else MAV_SEVERITY_CRITICAL
            self._say(severity, reason)
        self.controller.reset()
        if self.link_delay is not None:
            self.link_delay.reset_commands()

    # -- failsafes --------------------------------------------------------------------------
    def check_failsafes(self, t_wall: float) -> None:
        """Run the timeouts; called on every telemetry message and on every idle tick."""
        if (
            not self.telemetry_lost
            and self.last_telemetry_wall is not None
            and t_wall - self.last_telemetry_wall > (
                self.config.telemetry_timeout_lockstep_s if self.lockstep
                else self.config.telemetry_timeout_s)
        ):
            self.telemetry_lost = True
            self._say(MAV_SEVERITY_CRITICAL, "Simulator telemetry lost: motors off")
            self.disarm("Failsafe: telemetry lost, disarmed")
        if (
            self.sticks is not None
            and not self.sticks_lost
            and self.last_t_sim is not None
            and self.last_t_sim - self.last_sticks_sim > self.config.rc_loss_timeout_s
            and t_wall - self.last_sticks_wall > self.config.rc_loss_timeout_s
        ):
            # as the setpoint loss: both clocks must have passed COM_RC_LOSS_T
            self.sticks_lost = True
            if self.main_mode in (MainMode.STABILIZED, MainMode.ALTCTL):
                self._stick_loss_failsafe()
        if self.main_mode == MainMode.OFFBOARD and self.last_t_sim is not None:
            timeout = self.config.setpoint_timeout_s
            if (
                self.last_t_sim - self.last_setpoint_sim > timeout
                and t_wall - self.last_setpoint_wall > timeout
            ):
                self.main_mode, self.sub_mode = MainMode.STABILIZED, 0
                self.level_target()
                self._say(MAV_SEVERITY_WARNING, "Offboard setpoints lost: Mode: STABILIZED (level)")

    def _stick_loss_failsafe(self) -> None:
        """COM_RC_LOSS_T passed without MANUAL_CONTROL in a stick mode: land where we are if
        there is an altitude (PX4's NAV_RCL_ACT falls back to Land without a position), else
        (test stand) hold level."""
        if self.vertical is not None and self.armed:
            self.main_mode, self.sub_mode = MainMode.AUTO, AUTO_LAND
            self._enter_mode()
            self._say(MAV_SEVERITY_WARNING, "Manual control lost: Mode: LAND")
        else:
            self.main_mode, self.sub_mode = MainMode.AUTO, AUTO_LOITER
            self._enter_mode()
            self.level_target()
            self._say(MAV_SEVERITY_WARNING, "Manual control lost: Mode: HOLD (level)")

    def _vertical_thrust(self, q: qm.Quat, dt: float) -> float:
        """The collective of the vertical modes (the altitude loop), with the take-off ramp,
        the landing descent and the land detector."""
        v = self.vertical
        assert v is not None
        c = self.config
        sub = self.sub_mode if self.main_mode == MainMode.AUTO else 0
        alt_sp = self.alt_sp
        ff = 0.0
        if self.main_mode == MainMode.ALTCTL:
            st = self.sticks if self._sticks_fresh() else None
            rate = 0.0 if st is None else stick_climb_rate(
                st.thrust, c.hold_dz, c.z_vel_max_up, c.z_vel_max_dn
            )
            if rate != 0.0:
                alt_sp, ff = None, rate
                self.alt_sp = None
            elif alt_sp is None:
                # stick back at the centre: hold where the climb rate has come to rest
                if abs(v.climb_rate) < 0.3:
                    self.alt_sp = alt_sp = v.alt_amsl
        elif sub == AUTO_TAKEOFF:
            goal = self.takeoff_goal if self.takeoff_goal is not None else v.alt_amsl
            sp = v.alt_amsl if alt_sp is None else alt_sp
            # a smooth take-off: the setpoint climbs at MPC_TKO_SPEED and slows into the goal
            # at TAKEOFF_BRAKE_ACC (PX4 shapes it with its jerk-limited trajectory)
            rate = min(c.takeoff_speed, math.sqrt(2.0 * TAKEOFF_BRAKE_ACC * max(0.0, goal - sp)))
            sp = min(goal, sp + rate * dt)
            self.alt_sp = alt_sp = sp
            ff = rate if sp < goal else 0.0
            if abs(goal - v.alt_amsl) < 0.1 and abs(v.climb_rate) < 0.2 and sp >= goal:
                self.main_mode, self.sub_mode = MainMode.AUTO, AUTO_LOITER
                self._enter_mode()
                self.alt_sp = alt_sp = goal
                self._say(MAV_SEVERITY_INFO, "Takeoff complete: Mode: HOLD")
        elif sub == AUTO_LAND:
            above = v.alt_amsl - (self.home_alt_amsl if self.home_alt_amsl is not None
                                  else v.alt_amsl)
            # PX4: MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below MPC_LAND_ALT2
            span = max(c.land_alt1_m - c.land_alt2_m, 1e-6)
            k = min(1.0, max(0.0, (above - c.land_alt2_m) / span))
            descent = c.land_speed + k * max(0.0, c.z_vel_max_dn - c.land_speed)
            alt_sp, ff = None, -descent
            self.alt_sp = None
        elif alt_sp is None:
            self.alt_sp = alt_sp = v.alt_amsl  # HOLD: the altitude where it began
        cos_tilt = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        out = self.altitude_ctl.update(alt_sp, ff, v.alt_amsl, v.climb_rate, cos_tilt, dt)
        if sub == AUTO_LAND:
            self._land_detector(v, out.thrust)
        return out.thrust

    def _land_detector(self, v: Vertical, thrust: float) -> None:
        """Landed: descending is asked for, yet the vehicle is still (LNDMC_Z_VEL_MAX) on less
        than hover thrust, for LNDMC_TRIG_TIME. Then disarm, as PX4's auto-disarm does."""
        c = self.config
        assert self.last_t_sim is not None
        if abs(v.climb_rate) < c.land_z_vel_max and thrust < 0.9 * self.hover:
            if self._landed_since is None:
                self._landed_since = self.last_t_sim
            elif self.last_t_sim - self._landed_since >= c.land_trig_time_s:
                self._landed_since = None
                # PX4's words; the mode stays LAND (arming again lands again)
                self.disarm("Disarmed by landing", MAV_SEVERITY_INFO)
        else:
            self._landed_since = None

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
        if self._sticks_fresh() and self.main_mode in (MainMode.STABILIZED, MainMode.ALTCTL):
            self._stick_target(dt)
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
        if self.vertical_active():
            thrust = self._vertical_thrust(q, dt)
        elif thrust is None:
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
        step = ControlStep(mix.motors, torque, thrust, mix, angle, out.rate_setpoint)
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
