"""Fly one attitude step in-process: an attitude controller + the mixer at the control rate,
the real simulator dynamics (:mod:`sitl.dynamics`, RK4, motor lag) at the physics rate, on the
test stand (centre of mass pinned, free rotation), collective held at the controller's hover
estimate. Pure computation (no I/O); used by tools/compare_controllers.py, tools/sweep_gains.py
and the control-quality tests.

The controller sees its airframe estimates (:class:`fc.params.table.AttitudeParams`, built from the
vehicle by :func:`params_for_vehicle`: the nominal vehicle). A :class:`Case` perturbs the *plant*,
the same for every controller (PX4's chain has no airframe estimate to perturb): the simulated
inertia, thrust and moment coefficients, motor lag, the sensors (gyro noise and bias, drawn
from a seeded ``numpy.random.Generator``) or a constant disturbance torque.

``ATT_CONTROLLER`` picks what drives the motors: 0 the SLERP law through its mixer, 1 PX4
v1.16.1's chain (:class:`fc.control.px4.chain.Px4Chain`, its own allocator; collective from
:func:`fc.control.px4.chain.collective_command`, the same rotor speeds at hover).

Units SI; quaternions body->world ``(w, x, y, z)``; rates and torques body FRD.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from analysis.bounds import StepBound, step_bound
from analysis.steps import StepMetrics, step_metrics
from fc.control.mixer import Mixer
from fc.control.px4.chain import Px4Chain, collective_command
from fc.control.slerp import SlerpAttitudeController
from fc.params.table import AttitudeParams, hover_thrust_fraction, params_from_mapping
from geometry.quaternion import Quat, Vec3
from sitl.batch import BatchState, BatchVehicles, step_batch
from sitl.disturbance import Scenario, draw_gyro_bias, measure
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import Vehicle

__all__ = [
    "CASES",
    "Case",
    "StepResult",
    "StepJob",
    "build_controller",
    "make_drive",
    "fly_batch",
    "fly_step",
    "params_for_vehicle",
]

Controller = SlerpAttitudeController | Px4Chain
F64 = NDArray[np.float64]
Motors = tuple[float, float, float, float]


@dataclass(frozen=True)
class Case:
    """A robustness case: what differs from the nominal run.

    ``inertia_scale``/``k_f_scale``: the simulated vehicle's inertia / thrust and moment
    coefficients are the nominal ones times this (the controllers keep the nominal values).
    ``motor_lag_scale``: the simulated motors' time constants times this (estimate unchanged).
    ``gyro_noise_std`` rad/s white per sample; ``gyro_bias`` rad/s; ``torque_body`` N*m constant.
    """

    name: str = "nominal"
    inertia_scale: float = 1.0
    k_f_scale: float = 1.0
    motor_lag_scale: float = 1.0
    gyro_noise_std: float = 0.0
    gyro_bias: Vec3 = (0.0, 0.0, 0.0)
    torque_body: Vec3 = (0.0, 0.0, 0.0)


CASES: tuple[Case, ...] = (
    Case("inertia +30%", inertia_scale=1.3),
    Case("inertia -30%", inertia_scale=0.7),
    Case("k_f +15%", k_f_scale=1.15),
    Case("k_f -15%", k_f_scale=0.85),
    Case("gyro noise+bias", gyro_noise_std=0.01, gyro_bias=(0.01, -0.01, 0.005)),
    Case("torque dist", torque_body=(0.15, -0.1, 0.03)),
    Case("motor lag x2", motor_lag_scale=2.0),
)
"""The robustness set. The disturbance torque is given for the Iris (about 5% of its roll
authority); :func:`fly_step` scales it by the vehicle's roll inertia relative to the Iris's so
that it is the same angular acceleration on every vehicle."""

_IRIS_IXX = 0.029125


def params_for_vehicle(
    vehicle: Vehicle, base: AttitudeParams | None = None,
    overrides: Mapping[str, float] | None = None,
) -> AttitudeParams:
    """The controller's parameter table for ``vehicle``: the airframe estimates taken from the
    vehicle (diagonal of the inertia; products are not modelled by the law); gains and limits
    from ``base`` (default: the defaults) and ``overrides`` (``{MAVLink name: value}``)."""
    J = vehicle.inertia
    pos = vehicle.rotor_positions
    values: dict[str, float] = {
        "VEH_MASS": vehicle.mass,
        "VEH_IXX": J[0][0],
        "VEH_IYY": J[1][1],
        "VEH_IZZ": J[2][2],
        "MOT_K_F": vehicle.k_f,
        "MOT_K_M": vehicle.k_m / vehicle.k_f,
        "MOT_W_IDLE": vehicle.omega_idle,
        "MOT_W_MAX": vehicle.omega_max,
        "MOT_TAU_UP": vehicle.tau_up,
        "MOT_TAU_DN": vehicle.tau_down,
    }
    for i, p in enumerate(pos, 1):
        values[f"VEH_R{i}_X"] = p[0]
        values[f"VEH_R{i}_Y"] = p[1]
    if overrides:
        values.update(overrides)
    return params_from_mapping(values, base)


def build_controller(params: AttitudeParams) -> Controller:
    """The law ``ATT_CONTROLLER`` selects (0 SLERP, 1 PX4 v1.16.1 chain), as FlightCore does."""
    if params.controller == 1:
        return Px4Chain(params)
    return SlerpAttitudeController(params)


Drive = Callable[..., Motors]
_Z3: Vec3 = (0.0, 0.0, 0.0)


def make_drive(params: AttitudeParams) -> tuple[Drive, Motors]:
    """``(drive, hover_motors)``: ``drive(q, w_gyro, q_goal, dt, w_ff=(0, 0, 0))`` gives the
    motor commands of
    the controller ``params`` selects at the hover collective (the SLERP law through the mixer,
    its saturation fed back, ``w_ff`` its body-rate feed-forward; PX4's chain through its own
    allocator, ``w_ff[2]`` its yaw feed-forward as PX4's offboard path passes SET_ATTITUDE_TARGET's
    body yaw rate, roll and pitch rates unused as in PX4); ``hover_motors`` are the
    commands that hover with zero torque (the rotor speeds a run starts from)."""
    hover = hover_thrust_fraction(params)
    if params.controller == 1:
        chain = Px4Chain(params)
        u = collective_command(params, hover)
        upd = chain.update

        def drive_px4(q: Quat, w: Vec3, q_goal: Quat, dt: float, w_ff: Vec3 = _Z3) -> Motors:
            return upd(q, w, q_goal, dt, u, w_ff[2]).motors

        return drive_px4, (u, u, u, u)
    ctl = SlerpAttitudeController(params)
    mixer = Mixer(params)
    mix, update, set_sat = mixer.mix, ctl.update, ctl.set_saturated

    def drive_slerp(q: Quat, w: Vec3, q_goal: Quat, dt: float, w_ff: Vec3 = _Z3) -> Motors:
        mo = mix(hover, update(q, w, q_goal, dt, w_ff).torque)
        set_sat(mo.saturated, mo.torque)
        return mo.motors

    return drive_slerp, mixer.mix(hover, (0.0, 0.0, 0.0)).motors


@dataclass(frozen=True)
class StepResult:
    """One flown step: the samples (at the control rate) and their metrics.

    ``t`` s; ``q`` (N, 4) true attitude; ``w`` (N, 3) true body rates; ``motors`` (N, 4) the
    commands sent; ``angle_deg`` (N,) angle to the goal. ``metrics`` from
    :func:`analysis.steps.step_metrics`; ``bound`` the time-optimal limit of the step with the
    controller's body-rate limit; ``settled`` whether it ended inside the band (and stayed).
    """

    t: F64
    q: F64
    w: F64
    motors: F64
    angle_deg: F64
    metrics: StepMetrics
    bound: StepBound

    @property
    def settling_s(self) -> float:
        s = self.metrics.settling_time_s
        return math.inf if s is None else s

    @property
    def ratio(self) -> float:
        """Settling time to 2 degrees over the bound's band time (rate-limited one if it
        binds)."""
        b = self.bound.band_s
        return self.settling_s / b if b > 0.0 else (0.0 if self.settling_s == 0.0 else math.inf)

    @property
    def overshoot_frac(self) -> float:
        """Overshoot as a fraction of the step."""
        s = self.metrics.step_deg
        return self.metrics.overshoot_deg / s if s > 0.0 else 0.0


def controller_rate_limit(params: AttitudeParams) -> float:
    """The body-rate limit the bound should use for this controller, rad/s (the SLERP law's
    eigen-axis limit; the cascade's per-axis limits bound the rate vector's largest axis
    component, so its roll/pitch limit is used as the magnitude limit)."""
    if params.controller == 1:
        return math.radians(max(params.px4_rollrate_max_dps, params.px4_pitchrate_max_dps,
                                params.px4_yawrate_max_dps))
    return math.radians(params.rate_max_dps)


def sim_vehicle(vehicle: Vehicle, case: Case) -> Vehicle:
    """The plant ``case`` flies: ``vehicle`` with its inertia, thrust and moment coefficients
    and motor time constants scaled as the case says."""
    c = case
    v = vehicle
    if c.inertia_scale != 1.0:
        k = c.inertia_scale
        (a, b, d), (e, f, g), (h, i, j) = v.inertia
        v = dataclasses.replace(v, inertia=((a * k, b * k, d * k), (e * k, f * k, g * k),
                                            (h * k, i * k, j * k)))
    if c.k_f_scale != 1.0:
        v = dataclasses.replace(v, k_f=v.k_f * c.k_f_scale, k_m=v.k_m * c.k_f_scale)
    if c.motor_lag_scale != 1.0:
        v = dataclasses.replace(v, tau_up=v.tau_up * c.motor_lag_scale,
                                tau_down=v.tau_down * c.motor_lag_scale)
    return v


def fly_step(
    vehicle: Vehicle,
    params: AttitudeParams,
    q0: Quat,
    q_goal: Quat,
    duration: float,
    *,
    case: Case | None = None,
    seed: int = 0,
    dt_ctrl: float = 0.002,
    dt_phys: float = 0.001,
    bound_rate_max: float | None = None,
) -> StepResult:
    """Fly from rest at ``q0`` (rotors at hover speed) toward ``q_goal`` for ``duration`` s.

    ``params`` are the controller's (estimates and gains, from :func:`params_for_vehicle`;
    ``ATT_CONTROLLER`` picks the law); ``vehicle`` is the nominal airframe; ``case`` perturbs
    the plant (:func:`sim_vehicle`), the sensors and the disturbance. ``seed`` seeds the sensor
    noise. ``bound_rate_max`` (rad/s) overrides the rate limit used for the bound.
    """
    c = case or Case()
    sim_v = sim_vehicle(vehicle, c)
    rng = np.random.default_rng(seed)
    scen = Scenario(gyro_noise_std=c.gyro_noise_std, gyro_bias=c.gyro_bias)
    bias = draw_gyro_bias(scen, rng)
    tq_scale = vehicle.inertia[0][0] / _IRIS_IXX
    torque = (c.torque_body[0] * tq_scale, c.torque_body[1] * tq_scale,
              c.torque_body[2] * tq_scale)
    drive, hover_motors = make_drive(params)
    # the true rotors spin at the speed the hover command asks for
    w_hover = [sim_v.rotor_speed_for(u) for u in hover_motors]
    state = initial_state(sim_v, (0.0, 0.0, -10.0), q0, rotor_speed=w_hover, on_ground=False)
    step = make_stepper(sim_v, dt_phys)
    n_sub = max(1, round(dt_ctrl / dt_phys))
    n_ctrl = round(duration / dt_ctrl)
    zero = (0.0, 0.0, 0.0)
    ts = np.empty(n_ctrl)
    qs = np.empty((n_ctrl, 4))
    ws = np.empty((n_ctrl, 3))
    ms = np.empty((n_ctrl, 4))
    noisy = c.gyro_noise_std > 0.0 or any(bias)
    for k in range(n_ctrl):
        if noisy:
            q_m, w_m = measure(scen, state, rng, bias)
        else:
            q_m, w_m = state.q, state.w_body
        motors = drive(q_m, w_m, q_goal, dt_ctrl)
        ts[k] = k * dt_ctrl
        qs[k] = state.q
        ws[k] = state.w_body
        ms[k] = motors
        for _ in range(n_sub):
            state = step(state, motors, True, True, zero, torque, zero)
    # angle to the goal
    g = np.asarray(q_goal, dtype=float) / np.linalg.norm(q_goal)
    ang = np.degrees(2.0 * np.arccos(np.clip(np.abs(qs @ g), 0.0, 1.0)))
    m = step_metrics(ts, qs, np.array([0.0]), g[None, :], w=ws, t_motors=ts, motors=ms,
                     include_initial=True)[0]
    rate = controller_rate_limit(params) if bound_rate_max is None else bound_rate_max
    b = step_bound(vehicle, q0, q_goal, rate_max=rate)
    return StepResult(ts, qs, ws, ms, ang, m, b)


@dataclass(frozen=True)
class StepJob:
    """One step for :func:`fly_batch`: the true ``vehicle``, the controller's ``params`` (made
    with :func:`params_for_vehicle`), start and goal, ``case`` and sensor ``seed``."""

    vehicle: Vehicle
    params: AttitudeParams
    q0: Quat
    q_goal: Quat
    case: Case = Case()
    seed: int = 0
    bound_rate_max: float | None = None


def fly_batch(
    jobs: list[StepJob], duration: float, *, dt_ctrl: float = 0.002, dt_phys: float = 0.001
) -> list[StepResult]:
    """:func:`fly_step` for many steps at once: one controller and mixer per job (Python), the
    physics of all of them in one vectorised :func:`sitl.batch.step_batch` per physics step.
    Same model and results as :func:`fly_step` to rounding."""
    n = len(jobs)
    sims = [sim_vehicle(j.vehicle, j.case) for j in jobs]
    bv = BatchVehicles.from_vehicles(sims)
    drives = [make_drive(j.params) for j in jobs]
    rngs = [np.random.default_rng(j.seed) for j in jobs]
    scens = [Scenario(gyro_noise_std=j.case.gyro_noise_std, gyro_bias=j.case.gyro_bias)
             for j in jobs]
    biases = [draw_gyro_bias(sc, r) for sc, r in zip(scens, rngs, strict=True)]
    noisy = [j.case.gyro_noise_std > 0.0 or any(b) for j, b in zip(jobs, biases, strict=True)]
    states = []
    for j, sv, (_, hm) in zip(jobs, sims, drives, strict=True):
        w_hover = [sv.rotor_speed_for(u) for u in hm]
        states.append(initial_state(sv, (0.0, 0.0, -10.0), j.q0, rotor_speed=w_hover,
                                    on_ground=False))
    bs = BatchState.from_states(states)
    torque = np.array([
        [c * j.vehicle.inertia[0][0] / _IRIS_IXX for c in j.case.torque_body] for j in jobs
    ])
    n_sub = max(1, round(dt_ctrl / dt_phys))
    n_ctrl = round(duration / dt_ctrl)
    ts: F64 = np.arange(n_ctrl, dtype=np.float64) * dt_ctrl
    qs = np.empty((n_ctrl, n, 4))
    ws = np.empty((n_ctrl, n, 3))
    ms = np.empty((n_ctrl, n, 4))
    cmd = np.empty((n, 4))
    goals = [j.q_goal for j in jobs]
    for k in range(n_ctrl):
        y = bs.y
        qs[k] = y[6:10].T
        ws[k] = y[10:13].T
        for i in range(n):
            q = (float(y[6, i]), float(y[7, i]), float(y[8, i]), float(y[9, i]))
            w = (float(y[10, i]), float(y[11, i]), float(y[12, i]))
            if noisy[i]:
                q, w = measure(scens[i], bs.state(i), rngs[i], biases[i])
            cmd[i] = drives[i][0](q, w, goals[i], dt_ctrl)
        ms[k] = cmd
        for _ in range(n_sub):
            bs = step_batch(bv, bs, cmd, dt_phys, stand=True, external_torque_body=torque)
    return batch_results(jobs, ts, qs, ws, ms)


def batch_results(
    jobs: list[StepJob], ts: NDArray[np.float64], qs: NDArray[np.float64],
    ws: NDArray[np.float64], ms: NDArray[np.float64],
) -> list[StepResult]:
    """The :class:`StepResult` of each job from the batch's sampled series: times ``ts`` (K,),
    attitudes ``qs`` (K, N, 4), body rates ``ws`` (K, N, 3) rad/s, motor commands ``ms``
    (K, N, 4); metrics against each job's goal and its time-optimal bound."""
    results = []
    for i, j in enumerate(jobs):
        g = np.asarray(j.q_goal, dtype=float) / np.linalg.norm(j.q_goal)
        qi = qs[:, i]
        ang = np.degrees(2.0 * np.arccos(np.clip(np.abs(qi @ g), 0.0, 1.0)))
        m = step_metrics(ts, qi, np.array([0.0]), g[None, :], w=ws[:, i], t_motors=ts,
                         motors=ms[:, i], include_initial=True)[0]
        rate = controller_rate_limit(j.params) if j.bound_rate_max is None else j.bound_rate_max
        b = step_bound(j.vehicle, j.q0, j.q_goal, rate_max=rate)
        results.append(StepResult(ts, qi.copy(), ws[:, i].copy(), ms[:, i].copy(), ang, m, b))
    return results
