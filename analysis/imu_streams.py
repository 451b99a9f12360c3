"""Seeded IMU streams with ground truth, for the estimator benchmark and its tests.

A stream is a closed-loop flight of the simulator core (sitl/process.py SimulatorCore, with
the sensor models of sitl/sensors.py attached) steered by the flight controller's core on the
*true* attitude (so every estimator sees the same motion), recorded at the IMU rate: time,
gyro, accel, magnetometer (with its update flag) and the true attitude at each sample.

Streams (`STREAMS`): ``hover`` (free flight, level, 20 s), ``steps220`` (the default demo on
the stand: its steps reach about 220 deg/s), ``steps720`` (scenarios/big_steps.toml with
``ATT_RATE_MAX`` 720 deg/s), ``freeflight`` (free flight with 35 deg tilts and collective
pulses between 0.25 and 0.85 of full thrust: large horizontal and vertical accelerations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fc.core import FlightCore
from fc.params.table import default_params, with_param
from fc.scenario import Scenario, ScenarioEvent, load_scenario
from geometry import quaternion as qm
from sitl.process import SimConfig, SimulatorCore
from sitl.sensors import SensorModel, SensorSample, SensorSpec
from sitl.vehicle import default_vehicle

ROOT = Path(__file__).resolve().parent.parent
STREAMS = ("hover", "steps220", "steps720", "freeflight")


@dataclass(frozen=True)
class ImuStream:
    """One recorded flight (arrays of N samples; SI, body FRD, q body -> NED)."""

    name: str
    t: np.ndarray  # (N,) s
    gyro: np.ndarray  # (N, 3) rad/s
    accel: np.ndarray  # (N, 3) m/s^2
    mag: np.ndarray  # (N, 3) gauss (the last reading when not updated)
    mag_new: np.ndarray  # (N,) bool: a new magnetometer reading with this sample
    q_true: np.ndarray  # (N, 4)
    w_true: np.ndarray  # (N, 3) rad/s
    spec: SensorSpec
    gyro_bias: tuple[float, float, float]  # the turn-on bias drawn, rad/s
    accel_bias: tuple[float, float, float]  # m/s^2

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def peak_rate_dps(self) -> float:
        return float(np.degrees(np.max(np.linalg.norm(self.w_true, axis=1))))


class _Recorder:
    """Wraps a SensorModel's `sample` to keep the true state with each sample."""

    def __init__(self, model: SensorModel) -> None:
        self.model = model
        self.rows: list[tuple[SensorSample, tuple[float, ...], tuple[float, ...]]] = []

    def reset_velocity(self, v: tuple[float, float, float]) -> None:
        self.model.reset_velocity(v)

    def sample(self, time_us: int, q: qm.Quat, w: qm.Vec3, v: qm.Vec3, p: qm.Vec3,
               rotors: tuple[float, ...]) -> SensorSample | None:
        s = self.model.sample(time_us, q, w, v, p, rotors)
        if s is not None:
            self.rows.append((s, q, w))
        return s


def _freeflight_scenario() -> Scenario:
    ev = [ScenarioEvent(0.0, arm=True)]
    plan = [
        (1.0, (35, 0, 0), 0.6), (2.5, (0, 0, 0), 0.85), (3.5, (0, -35, 0), 0.6),
        (5.0, (0, 0, 0), 0.25), (5.8, (-30, 20, 60), 0.7), (7.5, (0, 0, 0), 0.52),
        (8.5, (25, 25, 0), 0.8), (10.0, (0, 0, 0), 0.4), (11.0, (0, 0, 0), 0.52),
    ]
    for t, e, thr in plan:
        ev.append(ScenarioEvent(t, q=qm.from_euler(*(math.radians(a) for a in e)), thrust=thr))
    return Scenario("free flight, large accelerations", tuple(ev), 13.0)


def _hover_scenario() -> Scenario:
    return Scenario("hover", (ScenarioEvent(0.0, arm=True),), 20.0)


def scenario_for(name: str) -> tuple[Scenario, bool]:
    """(scenario, on the stand) of a stream name."""
    if name == "hover":
        return _hover_scenario(), False
    if name == "steps220":
        return load_scenario(ROOT / "scenarios" / "default.toml"), True
    if name == "steps720":
        return load_scenario(ROOT / "scenarios" / "big_steps.toml"), True
    if name == "freeflight":
        return _freeflight_scenario(), False
    raise ValueError(f"unknown stream {name!r}; known: {', '.join(STREAMS)}")


def make_stream(name: str, seed: int = 1, spec: SensorSpec | None = None,
                duration_s: float | None = None) -> ImuStream:
    """Fly stream ``name`` and record it. The same (name, seed, spec) gives the same arrays.

    Raises:
        ValueError: unknown stream name.
    """
    scenario, stand = scenario_for(name)
    vehicle = default_vehicle()
    config = SimConfig(lockstep=True, stand=stand, altitude_m=0.0 if stand else 100.0)
    initial = None
    if not stand:  # start hovering, rotors at hover speed (no free fall before arming)
        from sitl.dynamics import initial_state

        omega = math.sqrt(vehicle.mass * 9.80665 / (vehicle.rotor_count * vehicle.k_f))
        initial = initial_state(vehicle, position=(0.0, 0.0, -100.0), on_ground=False,
                                rotor_speed=omega)
    core = SimulatorCore(vehicle, config, initial=initial)
    spec = spec or SensorSpec()
    model = SensorModel(spec, vehicle, config.physics_rate_hz, np.random.default_rng([seed, 15]))
    rec = _Recorder(model)
    core.attach_sensors(rec)
    params = default_params()
    if name == "steps720":  # the big steps at ATT_RATE_MAX 720 deg/s
        params = with_param(params, "ATT_RATE_MAX", 720.0)
    fc = FlightCore(params)
    events = sorted(scenario.events, key=lambda e: e.t)
    i_ev = 0
    end = duration_s if duration_s is not None else scenario.duration_s
    # stop before a disarm in free flight (the vehicle would fall)
    for e in events:
        if e.disarm and not stand:
            end = min(end, e.t)
    if not stand:
        fc.set_target(qm.IDENTITY, None, t_sim=0.0, t_wall=0.0)
    while core.time_s < end - 1e-9:
        t = core.time_s
        while i_ev < len(events) and events[i_ev].t <= t + 1e-9:
            e = events[i_ev]
            i_ev += 1
            if e.arm:
                fc.arm(t, force=True)
            if e.disarm:
                fc.disarm()
            if e.q is not None or e.thrust is not None:
                q = e.q if e.q is not None else fc.target.q
                thr = e.thrust if e.thrust is not None else scenario.thrust
                fc.set_target(q, thr, t_sim=t, t_wall=t)
        s = core.state
        step = fc.on_attitude(t, s.q, s.w_body, t)
        core.on_actuator(core.time_us, step.motors, 128 if fc.armed else 0)
        core.advance_period()
    rows = rec.rows
    t_arr = np.array([r[0].time_us * 1e-6 for r in rows])
    gyro = np.array([r[0].gyro for r in rows])
    accel = np.array([r[0].accel for r in rows])
    mag = np.array([r[0].mag for r in rows])
    mag_new = np.array([bool(r[0].fields_updated & 0b111000000) for r in rows])
    q_true = np.array([r[1] for r in rows])
    w_true = np.array([r[2] for r in rows])
    return ImuStream(name, t_arr, gyro, accel, mag, mag_new, q_true, w_true, spec,
                     model.gyro_bias, model.accel_bias)


def calibrated(spec: SensorSpec | None = None) -> SensorSpec:
    """The sensor after a PX4-style calibration: accelerometer offsets and scale estimated on
    the ground (residual bias 1 mg, scale 0.1 %), board alignment set (misalignment 0.1 %)."""
    s = spec or SensorSpec()
    return replace(s, accel_bias_mg=1.0, accel_scale=0.001, accel_misalignment=0.001,
                   gyro_misalignment=0.001)


def attitude_error_deg(q_est: np.ndarray, q_true: np.ndarray) -> np.ndarray:
    """Angle of ``q_est * conj(q_true)`` per row, deg (the total attitude error)."""
    d = np.abs(np.sum(q_est * q_true, axis=1))
    return np.degrees(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))
