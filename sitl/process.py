"""The simulator process: a pure-ish core (`SimulatorCore`) and its I/O shell (`SimulatorProcess`).

The wire contract is docs/PROTOCOL.md. In short: the flight controller (FC) sends
HIL_ACTUATOR_CONTROLS (four motor commands in [0, 1], PX4 order, ``mode & 128`` = armed); the
simulator answers every control period with ATTITUDE_QUATERNION (measured attitude and body
rates, ``time_boot_ms`` = simulation time), every ``truth_divider`` periods HIL_STATE_QUATERNION
(ground truth) and at 1 Hz of simulation time a HEARTBEAT.

`SimulatorCore` owns the vehicle, the state, the simulation clock (an integer period counter),
the last command, the ESC timeout and the environment (disturbances, sensor noise). It never
touches a socket or a wall clock, so it is tested directly.

`SimulatorProcess` owns the UDP socket, the wall clock (lockstep resends, real-time pacing),
the wake-up pipe for signals and the optional .tlog. Its hot loop avoids per-packet work that
can be cached: the telemetry messages are reused objects, the peer address and the decoder are
locals, and nothing is logged per packet.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from protocol.mavlink import (
    Address,
    Endpoint,
    FastPacker,
    FastUnpacker,
    MavCodec,
    UdpLink,
    mavlink,
)
from sitl import dynamics
from sitl.battery import BatteryModel, BatteryReading, battery_status
from sitl.disturbance import Disturbances, load_scenario
from sitl.dynamics import State
from sitl.vehicle import GRAVITY, Vehicle

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Command4 = tuple[float, float, float, float]

ZERO3: Vec3 = (0.0, 0.0, 0.0)
ZERO4: Command4 = (0.0, 0.0, 0.0, 0.0)

#: MAVLink identity of the simulator and of the flight controller it serves (PROTOCOL.md).
SIM_SYSTEM_ID = 1
SIM_COMPONENT_ID = 51
FC_SYSTEM_ID = 1
FC_COMPONENT_ID = 1

MSG_ID_HIL_ACTUATOR_CONTROLS = mavlink.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED

#: Home position for HIL_STATE_QUATERNION's lat/lon/alt (PX4's default SITL home, Zurich).
HOME_LAT_DEG = 47.397742
HOME_LON_DEG = 8.545594
HOME_ALT_M = 488.0
EARTH_RADIUS_M = 6_378_137.0

# Results of `SimulatorCore.on_actuator`.
CURRENT = 0  #: lockstep: the command for the current period; the caller advances one period
ACCEPTED = 1  #: real time: the command is held from now on
STALE = 2  #: older than the current period (a duplicate); ignored
FUTURE = 3  #: newer than any telemetry sent: cannot happen, counted as bad and ignored


class ConfigError(ValueError):
    """An invalid simulator configuration (the message names the flag or field)."""


@dataclass(frozen=True)
class SimConfig:
    """What the core needs to know (SI units; the CLI converts deg and deg/s).

    Attributes:
        physics_rate_hz: physics steps per second (integer, > 0).
        rate_hz: control/telemetry periods per second; must divide ``physics_rate_hz``.
        truth_divider: HIL_STATE_QUATERNION every this many periods (>= 1).
        lockstep: advance only on the actuator message for the current period.
        esc_timeout_s: simulation seconds without an actuator message after which the rotors
            stop (as an ESC does when its input stops). Counts simulation time in both clocks.
        stand: attitude test stand (centre of mass pinned) instead of free flight.
        altitude_m: start height above the ground plane, m (0 = resting on the ground).
        attitude_rad: initial ZYX Euler angles (roll, pitch, yaw), rad.
        rates_rad_s: initial body rates (p, q, r), rad/s, FRD.
    """

    physics_rate_hz: int = 1000
    rate_hz: int = 500
    truth_divider: int = 10
    lockstep: bool = False
    esc_timeout_s: float = 0.1
    stand: bool = False
    altitude_m: float = 0.0
    attitude_rad: Vec3 = ZERO3
    rates_rad_s: Vec3 = ZERO3

    def __post_init__(self) -> None:
        if not (isinstance(self.physics_rate_hz, int) and self.physics_rate_hz > 0):
            raise ConfigError(f"--physics-rate must be a positive integer (Hz), got "
                              f"{self.physics_rate_hz!r}")
        if not (isinstance(self.rate_hz, int) and self.rate_hz > 0):
            raise ConfigError(f"--rate must be a positive integer (Hz), got {self.rate_hz!r}")
        if self.physics_rate_hz % self.rate_hz != 0:
            raise ConfigError(
                f"--rate {self.rate_hz} Hz must divide --physics-rate {self.physics_rate_hz} Hz "
                f"(each control period is a whole number of physics steps)"
            )
        if self.lockstep and (1000 * (self.physics_rate_hz // self.rate_hz)) % (
            self.physics_rate_hz
        ):
            raise ConfigError(
                f"in lockstep the control period must be a whole number of milliseconds "
                f"(the FC echoes time_boot_ms); --rate {self.rate_hz} Hz gives "
                f"{1000.0 / self.rate_hz:g} ms"
            )
        if not (isinstance(self.truth_divider, int) and self.truth_divider >= 1):
            raise ConfigError(f"--truth-divider must be an integer >= 1, got "
                              f"{self.truth_divider!r}")
        if not (math.isfinite(self.esc_timeout_s) and self.esc_timeout_s > 0):
            raise ConfigError(f"--esc-timeout-ms must be positive, got "
                              f"{self.esc_timeout_s * 1000:g}")
        if not (math.isfinite(self.altitude_m) and self.altitude_m >= 0):
            raise ConfigError(f"--altitude must be >= 0 m, got {self.altitude_m!r}")
        for name, vec in (("--attitude", self.attitude_rad), ("--rates", self.rates_rad_s)):
            if len(vec) != 3 or not all(math.isfinite(x) for x in vec):
                raise ConfigError(f"{name} needs three finite numbers, got {vec!r}")

    @property
    def steps_per_period(self) -> int:
        return self.physics_rate_hz // self.rate_hz

    @property
    def dt(self) -> float:
        """Physics step, s."""
        return 1.0 / self.physics_rate_hz

    @property
    def period_s(self) -> float:
        """Control/telemetry period, s."""
        return self.steps_per_period / self.physics_rate_hz


class Environment(Protocol):
    """Disturbances and sensors seen by the core (sitl/disturbance.py supplies one).

    ``wrench`` is called once per physics step with the time at the start of the step and the
    current true state; it returns ``(force_world N, torque_body N*m, wind_world m/s)``, held
    over the step. ``sense`` is called once per control period and returns the measured
    ``(q, body rates)`` reported in ATTITUDE_QUATERNION.
    """

    def wrench(self, t: float, state: State) -> tuple[Vec3, Vec3, Vec3]: ...

    def sense(self, t: float, state: State) -> tuple[Quat, Vec3]: ...


class Truth(NamedTuple):
    """Ground truth for HIL_STATE_QUATERNION (SI, NED/FRD)."""

    q: Quat
    w_body: Vec3  # rad/s FRD
    position: Vec3  # m NED
    velocity: Vec3  # m/s NED
    specific_force_body: Vec3  # m/s^2 FRD, what an accelerometer reads (at rest: (0, 0, -g))
    airspeed: float  # m/s, |velocity - wind|


class Telemetry(NamedTuple):
    """What the simulator reports for one period (the same values on every resend)."""

    time_us: int  # simulation time t_k, us
    q: Quat  # measured attitude, body -> world
    rates: Vec3  # measured body rates, rad/s FRD
    truth: Truth | None  # present every truth_divider periods
    heartbeat: bool  # a HEARTBEAT is due with this period (1 Hz of simulation time)
    battery: BatteryReading | None = None  # 1 Hz (at x.5 s), when the vehicle has one


@dataclass
class CoreStats:
    """Counters of the core (commands are HIL_ACTUATOR_CONTROLS messages)."""

    commands_applied: int = 0
    commands_stale: int = 0
    commands_future: int = 0
    commands_clamped: int = 0  # a finite value outside [0, 1], clamped
    commands_invalid: int = 0  # a NaN/inf or missing value, replaced by 0 (motor off)
    esc_timeouts: int = 0  # times the rotors were stopped for lack of commands
    physics_steps: int = 0


def _sanitize(controls: Sequence[float], stats: CoreStats) -> Command4:
    """Four motor commands in [0, 1] from ``controls``; NaN/inf/missing become 0 (motor off)."""
    bad = clamped = False
    out = [0.0, 0.0, 0.0, 0.0]
    for i in range(4):
        try:
            c = float(controls[i])
        except (IndexError, TypeError, ValueError):
            bad = True
            continue
        if c != c or c in (math.inf, -math.inf):
            bad = True
            continue
        if c < 0.0:
            c, clamped = 0.0, True
        elif c > 1.0:
            c, clamped = 1.0, True
        out[i] = c
    if bad:
        stats.commands_invalid += 1
    if clamped:
        stats.commands_clamped += 1
    return (out[0], out[1], out[2], out[3])


def _rotate_inverse(q: Quat, v: Vec3) -> Vec3:
    """``conj(q) * v * q``: a world vector in body axes."""
    w, x, y, z = q
    vx, vy, vz = v
    # R^T v with R the rotation matrix of q.
    return (
        (1 - 2 * (y * y + z * z)) * vx + 2 * (x * y + w * z) * vy + 2 * (x * z - w * y) * vz,
        2 * (x * y - w * z) * vx + (1 - 2 * (x * x + z * z)) * vy + 2 * (y * z + w * x) * vz,
        2 * (x * z + w * y) * vx + 2 * (y * z - w * x) * vy + (1 - 2 * (x * x + y * y)) * vz,
    )


class SimulatorCore:
    """Vehicle, state, simulation clock, last command and environment; no sockets, no clocks.

    The clock is the period counter ``k``; the telemetry of period ``k`` carries
    ``t_k = k * period`` (integer microseconds in `time_us`).

    Args:
        vehicle: the vehicle.
        config: rates, clock mode, initial conditions.
        environment: disturbances and sensor model, or None (no disturbance, perfect sensors).
        initial: a full initial state overriding the config's altitude/attitude/rates.
    """

    def __init__(
        self,
        vehicle: Vehicle,
        config: SimConfig,
        environment: Environment | None = None,
        initial: State | None = None,
    ) -> None:
        from geometry.quaternion import from_euler

        self.vehicle = vehicle
        self.config = config
        self.environment = environment
        self.stats = CoreStats()
        if initial is None:
            q0 = from_euler(*config.attitude_rad)
            initial = dynamics.initial_state(
                vehicle,
                position=(0.0, 0.0, -config.altitude_m),
                q=q0,
                w_body=config.rates_rad_s,
                on_ground=False if config.stand else None,
            )
        self.state: State = initial
        self.period_index = 0
        self.command: Command4 = ZERO4
        self.armed = False
        self._steps = config.steps_per_period
        self._dt = config.dt
        self._physics_rate = config.physics_rate_hz
        self._period_s = config.period_s
        self._stand = config.stand
        self._lockstep = config.lockstep
        self._truth_div = config.truth_divider
        self._esc_timeout_us = int(round(config.esc_timeout_s * 1e6))
        self._last_rx_us: int | None = None  # simulation time the last command was accepted
        self._last_stamp_us = -1  # time_usec of the last accepted command
        self._esc_stopped = True
        self._v_prev: Vec3 = self.state.velocity
        self._tel: Telemetry | None = None
        #: the vehicle's battery (sitl/battery.py), drawn once per period; None: no battery
        self.battery = (
            BatteryModel(vehicle.battery, vehicle.mass * GRAVITY)
            if vehicle.battery is not None else None
        )
        #: The sensor path (sitl/sensors.py SensorModel, see `attach_sensors`): the IMU samples
        #: of the current period, sent as HIL_SENSOR instead of ATTITUDE_QUATERNION.
        self.sensors: Any = None
        self.sensor_samples: list[Any] = []
        #: Optional source selection (sitl/can_escs.py ActuatorSelector.select): called with
        #: (t_us, MAVLink command, MAVLink armed, sim time of the last MAVLink command or None)
        #: and returns the (commands, armed) the rotors get; it applies its own ESC timeout.
        self.select_command: Callable[[int, Command4, bool, int | None],
                                      tuple[Command4, bool]] | None = None
        make = getattr(dynamics, "make_stepper", None)
        if make is not None:
            self._stepper: Callable[..., State] = make(vehicle, self._dt)
        else:  # the public step with keyword arguments (slower)
            v, dt = vehicle, self._dt

            def _fallback(s: State, c: Sequence[float], armed: bool, stand: bool,
                          f: Sequence[float], tau: Sequence[float],
                          wind: Sequence[float]) -> State:
                return dynamics.step(v, s, c, dt, armed=armed, stand=stand,
                                     external_force_world=f, external_torque_body=tau,
                                     wind_world=wind)

            self._stepper = _fallback

    # -- clock -------------------------------------------------------------------------------
    def time_us_at(self, k: int) -> int:
        """Simulation time of period ``k``, us (exact integer arithmetic)."""
        return (k * self._steps * 1_000_000) // self._physics_rate

    @property
    def time_us(self) -> int:
        """Simulation time of the current period ``t_k``, us."""
        return (self.period_index * self._steps * 1_000_000) // self._physics_rate

    @property
    def time_s(self) -> float:
        return self.period_index * self._period_s

    # -- input -------------------------------------------------------------------------------
    def on_actuator(self, time_usec: int, controls: Sequence[float], mode: int) -> int:
        """Take one HIL_ACTUATOR_CONTROLS.

        Lockstep: a message whose ``time_usec`` matches ``t_k`` on the millisecond is the
        command for this period: it is stored and `CURRENT` returned (the caller then calls
        `advance_period`). Real time: the newest message is held (`ACCEPTED`).
        Older messages are `STALE`, newer than ``t_k`` `FUTURE`; both are ignored and counted.
        Non-finite or missing values become 0 (motor off), values outside [0, 1] are clamped;
        both are counted, and the message still counts as the period's command so lockstep
        never stalls on it.
        """
        now_us = self.time_us
        try:
            stamp = int(time_usec)
        except (TypeError, ValueError, OverflowError):
            self.stats.commands_future += 1
            return FUTURE
        msg_ms = stamp // 1000
        now_ms = now_us // 1000
        if msg_ms > now_ms:
            self.stats.commands_future += 1
            return FUTURE
        if self._lockstep:
            if msg_ms < now_ms:
                self.stats.commands_stale += 1
                return STALE
        elif stamp < self._last_stamp_us:
            self.stats.commands_stale += 1
            return STALE
        c = controls
        try:
            c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
            ok = 0.0 <= c0 <= 1.0 and 0.0 <= c1 <= 1.0 and 0.0 <= c2 <= 1.0 and 0.0 <= c3 <= 1.0
        except (IndexError, TypeError):
            ok = False
        self.command = (c0, c1, c2, c3) if ok else _sanitize(c, self.stats)
        self.armed = bool(int(mode) & ARMED_FLAG)
        self._last_rx_us = now_us
        self._last_stamp_us = stamp
        self.stats.commands_applied += 1
        return CURRENT if self._lockstep else ACCEPTED

    # -- physics -----------------------------------------------------------------------------
    def effective_command(self) -> tuple[Command4, bool]:
        """The (commands, armed) the rotors get now, after the ESC timeout."""
        last = self._last_rx_us
        select = self.select_command
        if select is not None:
            return select(self.time_us, self.command, self.armed, last)
        if last is None or self.time_us - last > self._esc_timeout_us:
            return ZERO4, False
        return self.command, self.armed

    def advance_period(self) -> None:
        """Run one control period (``physics_rate / rate`` physics steps); ``k += 1``."""
        cmd, armed = self.effective_command()
        if not armed and self.armed and not self._esc_stopped:
            self.stats.esc_timeouts += 1  # held-armed command has just timed out
        self._esc_stopped = not armed
        state = self.state
        self._v_prev = state.velocity
        fn = self._stepper
        stand = self._stand
        env = self.environment
        n = self._steps
        if self.sensors is not None:
            state = self._steps_with_sensors(state, cmd, armed)
        elif env is None:
            for _ in range(n):
                state = fn(state, cmd, armed, stand, ZERO3, ZERO3, ZERO3)
        else:
            t = self.time_s
            dt = self._dt
            for i in range(n):
                force, torque, wind = env.wrench(t + i * dt, state)
                state = fn(state, cmd, armed, stand, force, torque, wind)
        self.state = state
        self.stats.physics_steps += n
        self.period_index += 1
        self._tel = None
        if self.battery is not None:
            w = state.rotor_speed
            k_f = self.vehicle.k_f
            self.battery.step(k_f * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2] + w[3] * w[3]),
                              self._period_s)

    # -- the sensor path (sitl/sensors.py) ----------------------------------------------------
    def attach_sensors(self, model: Any) -> None:
        """Sample ``model`` (a SensorModel) after every physics step from now on; the first
        sample is the current state's."""
        s = self.state
        self.sensors = model
        model.reset_velocity(s.velocity)
        first = model.sample(self.time_us, s.q, s.w_body, s.velocity, s.position, s.rotor_speed)
        self.sensor_samples = [first] if first is not None else []

    def _steps_with_sensors(self, state: State, cmd: Command4, armed: bool) -> State:
        fn, stand, env, sensors = self._stepper, self._stand, self.environment, self.sensors
        base = self.period_index * self._steps
        rate = self._physics_rate
        samples = []
        for i in range(self._steps):
            if env is None:
                state = fn(state, cmd, armed, stand, ZERO3, ZERO3, ZERO3)
            else:
                force, torque, wind = env.wrench((base + i) * self._dt, state)
                state = fn(state, cmd, armed, stand, force, torque, wind)
            s = sensors.sample(((base + i + 1) * 1_000_000) // rate, state.q, state.w_body,
                               state.velocity, state.position, state.rotor_speed)
            if s is not None:
                samples.append(s)
        self.sensor_samples = samples
        return state

    # -- output ------------------------------------------------------------------------------
    def telemetry(self) -> Telemetry:
        """The telemetry of the current period (computed once, so a resend repeats it)."""
        tel = self._tel
        if tel is None:
            tel = self._tel = self._make_telemetry()
        return tel

    def heartbeat_due(self) -> bool:
        """Whether the current period's telemetry carries the 1 Hz HEARTBEAT (its
        ``Telemetry.heartbeat``), without computing the telemetry."""
        k = self.period_index
        return k == 0 or self.time_us // 1_000_000 != self.time_us_at(k - 1) // 1_000_000

    def _make_telemetry(self) -> Telemetry:
        k = self.period_index
        s = self.state
        t_us = self.time_us
        if self.environment is not None:
            q, rates = self.environment.sense(self.time_s, s)
        else:
            q, rates = s.q, s.w_body
        truth = None
        if k % self._truth_div == 0:
            truth = self._truth(s)
        hb = k == 0 or t_us // 1_000_000 != self.time_us_at(k - 1) // 1_000_000
        # BATTERY_STATUS at 1 Hz, half a second after each HEARTBEAT (never in the same
        # period: at most three packets a period, as before)
        bat = None
        if self.battery is not None and k > 0 and (
            (t_us + 500_000) // 1_000_000 != (self.time_us_at(k - 1) + 500_000) // 1_000_000
        ):
            bat = self.battery.reading()
        return Telemetry(t_us, q, rates, truth, hb, bat)

    def _truth(self, s: State) -> Truth:
        v = s.velocity
        if self.period_index == 0:
            a = ZERO3
        else:
            vp = self._v_prev
            inv = 1.0 / self._period_s
            a = ((v[0] - vp[0]) * inv, (v[1] - vp[1]) * inv, (v[2] - vp[2]) * inv)
        f_body = _rotate_inverse(s.q, (a[0], a[1], a[2] - GRAVITY))
        wind = ZERO3
        if self.environment is not None:
            wind = getattr(self.environment, "wind_now", ZERO3)
        air = math.sqrt((v[0] - wind[0]) ** 2 + (v[1] - wind[1]) ** 2 + (v[2] - wind[2]) ** 2)
        return Truth(s.q, s.w_body, s.position, s.velocity, f_body, air)


# ---------------------------------------------------------------------------------------------
# Encoding


def _clamp_int(x: float, lo: int, hi: int) -> int:
    if x != x:  # NaN
        return 0
    if x <= lo:
        return lo
    if x >= hi:
        return hi
    return int(x)


class TelemetryEncoder:
    """Packs `Telemetry` into MAVLink 2 packets with reused message objects.

    Args:
        codec: the simulator's codec (identity system 1, component 51).
    """

    def __init__(self, codec: MavCodec, cells: int = 0) -> None:
        self.codec = codec
        self._cells = cells  # battery cells in series (BATTERY_STATUS voltages)
        self._mav = codec.mav
        # Byte-identical to pymavlink's msg.pack (tested), about 4x cheaper.
        self._aq = FastPacker(codec, mavlink.MAVLink_attitude_quaternion_message).pack
        self._hs = FastPacker(codec, mavlink.MAVLink_hil_state_quaternion_message).pack
        self._hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
            mavlink.MAV_AUTOPILOT_INVALID,
            0,
            0,
            mavlink.MAV_STATE_ACTIVE,
            3,
        )
        self._lat_per_m = 1e7 * math.degrees(1.0 / EARTH_RADIUS_M)
        self._lon_per_m = 1e7 * math.degrees(
            1.0 / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG)))
        )

    def _pack(self, msg: Any) -> bytes:
        mav = self._mav
        buf: bytes = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 255
        return buf

    def attitude(self, tel: Telemetry) -> bytes:
        """ATTITUDE_QUATERNION: measured q and body rates, ``time_boot_ms`` = t_k."""
        q = tel.q
        r = tel.rates
        return self._aq(
            (tel.time_us // 1000) & 0xFFFFFFFF,
            q[0], q[1], q[2], q[3], r[0], r[1], r[2], 0.0, 0.0, 0.0, 0.0,
        )

    def truth(self, tr: Truth, time_us: int) -> bytes:
        """HIL_STATE_QUATERNION: true attitude, rates, position (lat/lon/alt about HOME_*),
        NED velocity (cm/s), airspeed (cm/s) and specific force (mG, body FRD)."""
        q = tr.q
        w = tr.w_body
        n, e, d = tr.position
        vn, ve, vd = tr.velocity
        air = _clamp_int(tr.airspeed * 100.0, 0, 65535)
        g_to_mg = 1000.0 / GRAVITY
        fx, fy, fz = tr.specific_force_body
        return self._hs(
            time_us,
            q[0], q[1], q[2], q[3], w[0], w[1], w[2],
            _clamp_int(HOME_LAT_DEG * 1e7 + n * self._lat_per_m, -900_000_000, 900_000_000),
            _clamp_int(HOME_LON_DEG * 1e7 + e * self._lon_per_m, -1_800_000_000,
                       1_800_000_000),
            _clamp_int((HOME_ALT_M - d) * 1000.0, -(2**31), 2**31 - 1),
            _clamp_int(vn * 100.0, -32768, 32767),
            _clamp_int(ve * 100.0, -32768, 32767),
            _clamp_int(vd * 100.0, -32768, 32767),
            air,
            air,
            _clamp_int(fx * g_to_mg, -32768, 32767),
            _clamp_int(fy * g_to_mg, -32768, 32767),
            _clamp_int(fz * g_to_mg, -32768, 32767),
        )

    def heartbeat(self) -> bytes:
        return self._pack(self._hb)

    def encode(self, tel: Telemetry, heartbeat: bool = True) -> list[bytes]:
        """ATTITUDE_QUATERNION, then HIL_STATE_QUATERNION and HEARTBEAT when due."""
        out = [self.attitude(tel)]
        if tel.truth is not None:
            out.append(self.truth(tel.truth, tel.time_us))
        if heartbeat and tel.heartbeat:
            out.append(self.heartbeat())
        if heartbeat and tel.battery is not None:
            out.append(self._pack(battery_status(tel.battery, self._cells)))
        return out


# ---------------------------------------------------------------------------------------------
# The I/O shell


@dataclass
class ProcessStats:
    """Counters of the shell (packets are MAVLink packets; datagrams as received)."""

    datagrams_in: int = 0
    packets_out: int = 0
    send_errors: int = 0
    foreign: int = 0  # valid MAVLink from someone other than the FC identity
    resends: int = 0
    slips: int = 0  # real time: the loop fell behind and re-anchored its clock
    by_type: dict[str, int] = field(default_factory=dict)


class SimulatorProcess:
    """The socket loop around a `SimulatorCore`.

    Args:
        core: the simulator core (its config says lockstep or real time).
        endpoint: where to bind (``in``) or whom to send to (``out``).
        speed: real-time factor (simulation seconds per wall second), > 0.
        lockstep_spin_s: lockstep: poll this long (s) for the answer before a blocking wait
            (default 0: never, polite on a shared machine; the launcher's --fast spins).
        lockstep_resend_s: lockstep: resend the current telemetry after this much wall-clock
            silence, s.
        duration_s: stop after this much simulation time, s (None: run until stopped).
        tlog: an opened writer with ``write(packet_bytes)`` (or None).
        fc_identity: (system, component) of the flight controller; anything else is foreign.

    `open()` binds the socket; `run()` loops until `request_stop()` (e.g. from a signal
    handler: it writes to a wake-up pipe) or the duration; `close()` releases everything.
    """

    def __init__(
        self,
        core: SimulatorCore,
        endpoint: Endpoint,
        *,
        speed: float = 1.0,
        lockstep_resend_s: float = 0.05,
        lockstep_spin_s: float = 0.0,
        duration_s: float | None = None,
        tlog: Any = None,
        can: Any = None,
        can_wait_s: float = 0.02,
        fc_identity: tuple[int, int] = (FC_SYSTEM_ID, FC_COMPONENT_ID),
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"--speed must be a positive factor, got {speed!r}")
        if not (math.isfinite(lockstep_resend_s) and lockstep_resend_s > 0):
            raise ConfigError("--lockstep-resend-ms must be positive")
        if duration_s is not None and not (duration_s >= 0 and math.isfinite(duration_s)):
            raise ConfigError(f"--duration must be >= 0 s, got {duration_s!r}")
        self.core = core
        self.endpoint = endpoint
        self.speed = float(speed)
        self.resend_s = float(lockstep_resend_s)
        if not (math.isfinite(lockstep_spin_s) and 0.0 <= lockstep_spin_s <= 0.1):
            raise ConfigError("--lockstep-spin-us must be between 0 and 100000")
        self.spin_s = float(lockstep_spin_s)
        self.duration_us = None if duration_s is None else int(round(duration_s * 1e6))
        self.tlog = tlog
        # CAN (sitl/can_escs.py): `can` is an opened CanEscs (see attach_can and _advance).
        self.can: Any = None
        self.can_wait_s = float(can_wait_s)
        self.advance: Callable[[], None] = core.advance_period
        if can is not None:
            self.attach_can(can)
        self.fc_identity = fc_identity
        self.codec = MavCodec(SIM_SYSTEM_ID, SIM_COMPONENT_ID)
        self._actuators = FastUnpacker(self.codec, mavlink.MAVLink_hil_actuator_controls_message)
        bat = core.vehicle.battery
        self.encoder = TelemetryEncoder(self.codec, bat.cells if bat is not None else 0)
        #: sitl/sensors.py SensorEncoder when the core has a sensor model (the sensor path)
        self.sensor_encoder: Any = None
        if core.sensors is not None:
            from sitl.sensors import SensorEncoder

            self.sensor_encoder = SensorEncoder(self.codec)
        self.stats = ProcessStats()
        self.link: UdpLink | None = None
        self.peer: Address | None = None
        self.started = False
        self.stop_reason: str | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> SimulatorProcess:
        """Bind the socket and create the wake-up pair. Raises LinkError if binding fails."""
        self.link = UdpLink(self.endpoint).open()
        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        self._wake_r, self._wake_w = r, w
        return self

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None
        if self.tlog is not None:
            try:
                self.tlog.close()
            except Exception:  # a failing log must not turn a clean exit into a crash
                log.exception("closing the tlog failed")
            self.tlog = None

    def __enter__(self) -> SimulatorProcess:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def wakeup_fd(self) -> int:
        """The write end for ``signal.set_wakeup_fd`` (so a signal ends a blocking wait)."""
        assert self._wake_w is not None
        return self._wake_w.fileno()

    @property
    def local_address(self) -> Address:
        assert self.link is not None
        return self.link.local_address

    def request_stop(self, reason: str = "stop requested") -> None:
        """Ask `run()` to return soon; safe from a signal handler."""
        if self.stop_reason is None:
            self.stop_reason = reason
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"\0")
            except OSError:
                pass

    # -- I/O helpers -------------------------------------------------------------------------
    def _send(self, packets: list[bytes]) -> None:
        peer = self.peer
        link = self.link
        if peer is None or link is None or link.sock is None:
            return
        sendto = link.sock.sendto
        tlog = self.tlog
        for p in packets:
            try:
                sendto(p, peer)
                self.stats.packets_out += 1
            except OSError:
                self.stats.send_errors += 1
            if tlog is not None:
                tlog.write(p)

    def _send_bundle(self, packets: list[bytes]) -> None:
        """Several packets in one datagram (the tlog still gets one record per packet)."""
        peer, link, tlog = self.peer, self.link, self.tlog
        if peer is None or link is None or link.sock is None:
            return
        try:
            link.sock.sendto(b"".join(packets), peer)
            self.stats.packets_out += len(packets)
        except OSError:
            self.stats.send_errors += 1
        if tlog is not None:
            for p in packets:
                tlog.write(p)

    def _send_telemetry(self, heartbeat: bool = True) -> None:
        if self.sensor_encoder is not None:  # the sensor path: HIL_SENSOR + SYSTEM_TIME tick
            bundle, others = self.sensor_encoder.encode(self.core, self.encoder, heartbeat)
            self._send_bundle(bundle)
            self._send(others)
            self.sensor_encoder.after_send(self.core, self.encoder)  # while the FC works
            return
        self._send(self.encoder.encode(self.core.telemetry(), heartbeat))

    def _handle_datagram(self, data: bytes, addr: Address) -> int:
        """Decode one datagram; returns the best `on_actuator` result seen, or -1."""
        self.stats.datagrams_in += 1
        fsys, fcomp = self.fc_identity
        got = self._actuators.unpack(data)
        if got is not None:  # the hot path: one actuator message per datagram
            # wire order: time_usec, flags, controls[16], mode
            src_sys, src_comp, f = got
            fast = (src_sys, src_comp, f[0], f[2:18], f[18], f[1])
            if fast[0] != fsys or fast[1] != fcomp:
                self.stats.foreign += 1
                return -1
            self.peer = addr
            if not self.started:
                self.started = True
                log.info("heard from the flight controller at %s:%d", addr[0], addr[1])
            if self.tlog is not None:
                self.tlog.write(data)
            return self.core.on_actuator(fast[2], fast[3], fast[4])
        msgs = self.codec.decode(data)
        if not msgs:
            return -1
        result = -1
        core = self.core
        for m in msgs:
            h = m._header
            if h.srcSystem != fsys or h.srcComponent != fcomp:
                self.stats.foreign += 1
                continue
            self.peer = addr
            if not self.started:
                self.started = True
                log.info("heard from the flight controller at %s:%d", addr[0], addr[1])
            if self.tlog is not None:
                self.tlog.write(m.get_msgbuf())
            if m.id == MSG_ID_HIL_ACTUATOR_CONTROLS:
                r = core.on_actuator(m.time_usec, m.controls, m.mode)
                if result != CURRENT:
                    result = r
        return result

    def _drain_wake(self) -> None:
        r = self._wake_r
        if r is None:
            return
        try:
            while r.recv(64):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def _done(self) -> bool:
        d = self.duration_us
        if d is not None and self.core.time_us >= d:
            self.stop_reason = self.stop_reason or "duration reached"
            return True
        return False

    # -- loops -------------------------------------------------------------------------------
    def run(self) -> str:
        """Serve until stopped; returns the reason."""
        assert self.link is not None and self.link.sock is not None, "open() first"
        if self.core.config.lockstep:
            self._run_lockstep()
        else:
            self._run_realtime()
        return self.stop_reason or "stopped"

    def _announce(self, now: float, last: float) -> float:
        """udpout only: a HEARTBEAT to the target at 1 Hz (wall) until the FC answers."""
        if self.endpoint.mode != "out" or now - last < 1.0:
            return last
        self.peer = self.endpoint.address
        self._send([self.encoder.heartbeat()])
        self.peer = None
        return now

    def _wait_for_contact(self, sock: socket.socket, wake: socket.socket) -> tuple[bool, bool]:
        """Block until the FC is heard or a stop is requested.

        Returns (heard, current): ``current`` if a lockstep command for t_0 came with it.
        """
        last_announce = -math.inf
        current = False
        while self.stop_reason is None and not self.started:
            last_announce = self._announce(time.monotonic(), last_announce)
            ready, _, _ = select.select([sock, wake], [], [], 0.25)
            if wake in ready:
                self._drain_wake()
            if sock in ready:
                for data, addr in self._recv(sock):
                    if self._handle_datagram(data, addr) == CURRENT:
                        current = True
        return self.started and self.stop_reason is None, current

    def _recv(self, sock: socket.socket) -> list[tuple[bytes, Address]]:
        out: list[tuple[bytes, Address]] = []
        recvfrom = sock.recvfrom
        for _ in range(256):
            try:
                out.append(recvfrom(65535))
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                continue  # ICMP from an earlier send to a closed port
            except OSError as exc:  # never die on input
                log.debug("recv failed: %s", exc)
                break
        return out

    def _run_lockstep(self) -> None:
        link = self.link
        assert link is not None and link.sock is not None
        sock = link.sock
        wake = self._wake_r
        assert wake is not None
        heard, current = self._wait_for_contact(sock, wake)
        if not heard:
            return
        core = self.core
        handle = self._handle_datagram
        send_tel = self._send_telemetry
        recvfrom = sock.recvfrom
        monotonic = time.monotonic
        resend = self.resend_s
        poller = select.poll()
        poller.register(sock.fileno(), select.POLLIN)
        poller.register(wake.fileno(), select.POLLIN)
        sock_fd = sock.fileno()
        spin_s = self.spin_s
        k_sent = -1
        last_send = 0.0

        def flush() -> None:
            nonlocal k_sent, last_send
            # Advance for each applied command (the shell never advances otherwise).
            if core.period_index != k_sent:
                k_sent = core.period_index
                send_tel()
                last_send = monotonic()

        # The FC's first packet may already have been the command for t_0.
        if current:
            self.advance()
        flush()
        while self.stop_reason is None:
            if self._done():
                break
            timeout_ms = (last_send + resend - monotonic()) * 1000.0
            events = None
            if spin_s > 0.0:
                events = poller.poll(0)
                if not events:
                    # the answer is usually tens of microseconds away: a short spin saves the
                    # sleep and wake-up (and the cold caches) of a blocking wait
                    deadline = monotonic() + spin_s
                    while not events and monotonic() < deadline:
                        events = poller.poll(0)
            if not events:  # not spinning: the one system call of the wait
                events = poller.poll(timeout_ms if timeout_ms > 0 else 0)
            if not events:
                if monotonic() - last_send >= resend:
                    self.stats.resends += 1
                    send_tel(False)
                    last_send = monotonic()
                continue
            for fd, _ev in events:
                if fd != sock_fd:
                    self._drain_wake()
                    continue
                # one datagram per wake-up: the poll is level-triggered, so a queued one wakes
                # the next poll at once, and no receive call is spent on finding the queue empty
                try:
                    data, addr = recvfrom(65535)
                except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                    continue
                except OSError as exc:
                    log.debug("recv failed: %s", exc)
                    continue
                if handle(data, addr) == CURRENT:
                    self.advance()
                    flush()
        if not self._done():
            # stopped from outside (a signal): what the FC sent before the stop still counts
            for data, addr in self._recv(sock):
                if handle(data, addr) == CURRENT:
                    self.advance()
                    flush()

    def _run_realtime(self) -> None:
        link = self.link
        assert link is not None and link.sock is not None
        sock = link.sock
        wake = self._wake_r
        assert wake is not None
        if not self._wait_for_contact(sock, wake)[0]:
            return
        core = self.core
        handle = self._handle_datagram
        send_tel = self._send_telemetry
        monotonic = time.monotonic
        period_wall = core.config.period_s / self.speed
        rlist = [sock, wake]
        # The simulation clock starts at first contact: t_0 goes out now.
        t0 = monotonic()
        k0 = core.period_index
        send_tel()
        while self.stop_reason is None and not self._done():
            next_t = t0 + (core.period_index - k0 + 1) * period_wall
            timeout = next_t - monotonic()
            if timeout > 0:
                ready, _, _ = select.select(rlist, [], [], timeout)
                if ready:
                    if wake in ready:
                        self._drain_wake()
                    if sock in ready:
                        for data, addr in self._recv(sock):
                            handle(data, addr)
                    continue
            # Due: run one period. If far behind (e.g. the machine stalled), re-anchor.
            self.advance()
            send_tel()
            now = monotonic()
            if now - next_t > max(0.1, 10 * period_wall):
                self.stats.slips += 1
                t0 = now
                k0 = core.period_index

    def attach_can(self, can: Any) -> None:
        """Use the opened CAN ESC nodes ``can`` (sitl/can_escs.py CanEscs) from now on."""
        self.can = can
        self.advance = self._advance

    @property
    def selector(self) -> Any:
        """The ActuatorSelector behind ``core.select_command`` (None when not set)."""
        return getattr(self.core.select_command, "__self__", None)

    def _advance(self) -> None:
        """One period with the CAN ESC nodes: take the period's RawCommand (lockstep: wait for
        it, bounded by ``can_wait_s`` of wall clock, while CAN commands are fresh; otherwise
        whatever the bus holds), run the physics, then let the ESC nodes publish."""
        core, can, sel = self.core, self.can, self.selector
        t_us = core.time_us
        if sel is not None and sel.mode != "mavlink" and core.config.lockstep \
                and sel.can_fresh(t_us):
            got = can.wait_command(core.period_index, self.can_wait_s)
        else:
            got = can.poll()
        if got and sel is not None:
            sel.on_can_command(can.command, t_us)
        core.advance_period()
        applied = sel.applied[0] if sel is not None else core.command
        can.publish(core.time_us, core.state.rotor_speed, applied)

    # -- reporting ---------------------------------------------------------------------------
    def summary(self) -> str:
        c = self.core.stats
        d = self.codec.stats
        return (
            f"sitl: {self.stop_reason or 'stopped'}; {self.core.period_index} periods "
            f"({c.physics_steps} physics steps, sim time {self.core.time_s:.3f} s); "
            f"packets in {d.packets_ok} (bad {d.packets_bad}, foreign {self.stats.foreign}), "
            f"out {self.stats.packets_out}; commands applied {c.commands_applied}, "
            f"stale {c.commands_stale}, future {c.commands_future}, invalid "
            f"{c.commands_invalid}, clamped {c.commands_clamped}; resends {self.stats.resends}"
        ) + self._can_summary()

    def _can_summary(self) -> str:
        sel = self.selector
        text = "" if self.can is None else f"; {self.can.summary()}"
        if sel is not None:
            text += (f"; actuators {sel.mode}: source {sel.source}, switches {sel.switches}, "
                     f"MAVLink cut periods {sel.mavlink_cut_periods}, CAN commands cut "
                     f"{sel.can_cut_commands}")
        return text

# ---------------------------------------------------------------------------------------------
# Scenarios (sitl/disturbance.py)


class DisturbanceEnvironment:
    """`Environment` over `sitl.disturbance.Disturbances` (a scenario bound to its generator).

    ``wind_now`` is the wind of the last physics step (m/s NED), for the airspeed in the truth.
    """

    def __init__(self, disturbances: Disturbances) -> None:
        self.disturbances = disturbances
        self.wind_now: Vec3 = ZERO3
        self._sample = disturbances.sample
        self._measure = disturbances.measure

    def wrench(self, t: float, state: State) -> tuple[Vec3, Vec3, Vec3]:
        d = self._sample(t)
        self.wind_now = d.wind_world
        return d.force_world, d.torque_body, d.wind_world

    def sense(self, t: float, state: State) -> tuple[Quat, Vec3]:
        return self._measure(state)


def load_environment(path: str, *, seed: int = 0) -> DisturbanceEnvironment | None:
    """Load a disturbance scenario TOML (its ``[disturbance]`` table, see sitl/disturbance.py)
    bound to ``numpy.random.default_rng(seed)``; None if it disturbs nothing (fast path).

    Raises:
        ScenarioError: unreadable or invalid file (the message names file and field).
    """
    scenario = load_scenario(path)
    if scenario.is_quiet:
        return None
    return DisturbanceEnvironment(Disturbances.seeded(scenario, seed))
