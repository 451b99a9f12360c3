"""The lag-aware time-optimal attitude step about any axis: roll, pitch, yaw, a random axis or a
combined target (pure computation; needs the optional ``casadi`` package, which brings IPOPT).

:mod:`analysis.optimal` solves roll and pitch steps of a quad-X, where the rotors split into
two pairs whose cross torques cancel and the motion stays about one axis. Here nothing is
split: the full rigid body of :mod:`sitl.dynamics` on the test stand, with

- the attitude quaternion ``q`` (body -> world, Hamilton ``(w, x, y, z)``), renormalized after
  every RK4 substep as the simulator does;
- the body rate ``w`` (FRD) with Newton-Euler ``J w' = tau - drag_angular w - w x (J w)``
  (the full inertia tensor, products included, and the gyroscopic term);
- the four rotor speeds, each following its own command through the first-order lag with
  ``tau_up`` speeding up and ``tau_down`` slowing down (the exact exponential at the RK4
  stage times, the up/down switch smoothed over :data:`analysis.optimal.LAG_SWITCH_SMOOTH`
  rad/s so the problem is differentiable); thrust ``k_f omega^2`` along ``-z`` at each rotor's
  position, reaction torque ``+-k_m omega^2`` about ``z`` (the yaw torque: slow);
- the four rotor commands as controls, held over each control period (two RK4 substeps per
  period, as :mod:`analysis.stepsim` runs the simulator at twice the control rate).

The problem (as :mod:`analysis.optimal` poses it for roll and pitch): from rest at hover, after
``K`` periods of ``T / K`` (``T`` free) the attitude must be within ``band_rad`` of the goal
and stay there, through the guess's tail of nominal periods
(:data:`analysis.optimal.TAIL_PERIODS` unless asked otherwise) that ends at rest with zero rotor
torque; the progress about the step's eigen-axis ``a`` never past the goal by more than
``overshoot_rad`` (``a . vec(conj(q_goal) q) <= sin(overshoot / 2)``, which for a pure roll is
the roll problem's ``angle <= goal``); the body rate limited as the flight controller's is:

- ``rate_limit="norm"``: ``|w| <= rate_max``, the SLERP law's ``ATT_RATE_MAX`` (the
  magnitude of its rate setpoint, ``fc/control/slerp.py``) and what :mod:`analysis.bounds`
  assumes;
- ``rate_limit="box"``: ``|w_i| <= rate_max`` per body axis, PX4's ``MC_ROLLRATE_MAX``,
  ``MC_PITCHRATE_MAX``, ``MC_YAWRATE_MAX`` (``AttitudeControl::update`` constrains each
  component);

``collective="hover"``: the commanded thrust of the four rotors adds up to the weight at every
period (the mixer's rule while the demand fits); ``"free"``: any command in ``[0, 1]``.
The attitude may take any path (not only the great circle the SLERP law follows).
Minimise ``T``.

IPOPT finds a local optimum; it starts from a trajectory the simulator flies
(:func:`replay_guess`: the flown SLERP law's commands, or the lag-free bang-cruise-bang profile
of :mod:`analysis.bounds` about the eigen-axis, :func:`bang_guess`). Units SI (rad, rad/s, s,
N*m); body FRD.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from analysis.bounds import eigen_axis_accel_limit, rest_to_rest_band_time
from analysis.optimal import LAG_SWITCH_SMOOTH, TAIL_PERIODS, OptimalStepError, _casadi
from geometry import quaternion as qm
from geometry.quaternion import Quat
from sitl.dynamics import initial_state, make_stepper
from sitl.vehicle import GRAVITY, Vehicle

__all__ = [
    "AXES_STEPS",
    "Guess",
    "OptimalRotation",
    "axes_step_goal",
    "bang_guess",
    "flown_guess",
    "load_axes_optima",
    "optimum_key",
    "random_axis",
    "replay_guess",
    "time_optimal_rotation",
]

F64 = NDArray[np.float64]
_RATE_LIMITS = ("norm", "box")
_USABLE = {"Maximum_Iterations_Exceeded": "iteration limit",
           "Solved_To_Acceptable_Level": "converged (acceptable)"}
_OMEGA_SCALE = 1000.0
"""rad/s: the rotor speeds' unit in the decision variables (keeps them near 1, as q and w)."""



@dataclass(frozen=True)
class Guess:
    """A start for IPOPT: ``commands`` (K + tail, 4) in [0, 1] held per period, the first ``K``
    of them over ``band_time_s / K`` each, the rest over the nominal period; ``source`` says
    where they came from. ``x`` (11, K + tail + 1): the states the model flies with them
    (q, w, rotor speeds), from :func:`replay_guess`."""

    source: str
    band_time_s: float
    band_index: int
    commands: F64
    x: F64


@dataclass(frozen=True)
class OptimalRotation:
    """A lag-aware time-optimal step about any axis (module docstring).

    ``band_time_s``: when the attitude enters the band, from which on it stays in it, s.
    ``t`` (N+1,) s; ``q`` (N+1, 4); ``w`` (N+1, 3) rad/s body; ``rotor_speed`` (N+1, 4) rad/s;
    ``commands`` (N, 4) in [0, 1] held over ``[t[k], t[k+1])``; ``band_index``:
    ``t[band_index] == band_time_s``; ``angle_to_goal`` (N+1,) rad; ``great_circle_dev``
    (N+1,) rad: the attitude's distance from the rotation about the eigen-axis; ``guess``: the
    start's source and band time; ``iterations`` IPOPT's count.
    """

    q_goal: Quat
    angle_rad: float
    axis: tuple[float, float, float]
    rate_max: float
    rate_limit: str
    collective: str
    band_time_s: float
    t: F64
    q: F64
    w: F64
    rotor_speed: F64
    commands: F64
    band_index: int
    angle_to_goal: F64
    great_circle_dev: F64
    guess_source: str
    guess_band_time_s: float
    iterations: int
    status: str
    replay_error_rad: float
    replay_q: F64

    @property
    def peak_rate(self) -> float:
        """Largest body-rate magnitude along the optimum, rad/s."""
        return float(np.max(np.linalg.norm(self.w, axis=1)))


def _goal(q_goal: Quat) -> tuple[Quat, float, tuple[float, float, float]]:
    g = qm.normalize(q_goal)
    if g[0] < 0.0:
        g = (-g[0], -g[1], -g[2], -g[3])
    v = (g[1], g[2], g[3])
    s = math.sqrt(sum(c * c for c in v))
    angle = 2.0 * math.atan2(s, g[0])
    if s < 1e-12:
        return g, 0.0, (0.0, 0.0, 0.0)
    return g, angle, (v[0] / s, v[1] / s, v[2] / s)


AXES_STEPS: dict[str, tuple[str, tuple[float, ...]]] = {
    **{f"yaw {a}": ("axis", (0.0, 0.0, 1.0, float(a))) for a in (30, 60, 90, 135, 180)},
    **{f"axis {n} {a}": ("random", (float(k), float(a))) for k, n in enumerate("ABC")
       for a in (90, 180)},
    "roll 60 + yaw 90": ("euler", (60.0, 0.0, 90.0)),
    "pitch 45 + yaw 90": ("euler", (0.0, 45.0, 90.0)),
    "roll 30 + pitch 30 + yaw 60": ("euler", (30.0, 30.0, 60.0)),
    "roll 90 + pitch 45 + yaw 135": ("euler", (90.0, 45.0, 135.0)),
}
"""The steps of tools/compare_controllers.py that are not a roll or pitch, by its names: yaw,
90 and 180 deg about its three fixed random axes (seeded normal draws 1000 + k, normalized),
combined targets ``q = yaw * pitch * roll`` (deg)."""


def random_axis(k: int) -> tuple[float, float, float]:
    """tools/compare_controllers.py's fixed random axis ``k`` (A, B, C)."""
    v = np.random.default_rng(1000 + k).normal(size=3)
    v /= np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]))


def axes_step_goal(name: str) -> Quat:
    """The goal (from the identity) of the step ``name`` of :data:`AXES_STEPS`.

    Raises:
        OptimalStepError: for a name not in it.
    """
    if name not in AXES_STEPS:
        raise OptimalStepError(f"no step {name!r}; known: {', '.join(AXES_STEPS)}")
    kind, p = AXES_STEPS[name]
    d = math.pi / 180.0
    if kind == "axis":
        return qm.from_axis_angle(p[:3], p[3] * d)
    if kind == "random":
        return qm.from_axis_angle(random_axis(int(p[0])), p[1] * d)
    return qm.from_euler(p[0] * d, p[1] * d, p[2] * d)


def optimum_key(name: str, rate_dps: int) -> str:
    """The key of one optimum in the ``--json`` file of tools/optimal_limit.py."""
    return f"{name} @ {rate_dps}"


def load_axes_optima(path: str | os.PathLike[str]) -> dict[tuple[str, int], float]:
    """The optima ``(step name, rate dps) -> band time s`` in a ``--json`` file of
    ``tools/optimal_limit.py --axes``. A rate missing there takes the optimum of the next lower
    rate whose peak body rate stayed below that lower limit (its rate constraint inactive, the
    same trajectory is a local optimum at the higher limit too). Failed solves are left out;
    those IPOPT stopped at its iteration limit are kept (their status is in the file).

    Raises:
        OptimalStepError: if the file cannot be read or is not such a file.
    """
    import json

    try:
        with open(path, encoding="utf-8") as fh:
            optima = json.load(fh)["optima"]
        recs = {(k.rsplit(" @ ", 1)[0], int(k.rsplit(" @ ", 1)[1])): v
                for k, v in optima.items()}
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        raise OptimalStepError(f"cannot read the optima in {path}: {e}") from e
    out = {k: float(v["band_time_s"]) for k, v in recs.items()
           if math.isfinite(float(v.get("band_time_s", math.nan)))}
    for (name, rate), v in sorted(recs.items(), key=lambda kv: kv[0][1]):
        if (name, rate) not in out:
            continue
        peak = float(v.get("peak_rate_dps", math.inf))
        for higher in (720, 1000):
            if higher > rate and (name, higher) not in out and peak < rate * (1 - 1e-3):
                out[(name, higher)] = out[(name, rate)]
    return out


def _across(a: tuple[float, float, float]) -> F64:
    """Two orthonormal rows perpendicular to the unit vector ``a`` (2, 3)."""
    av = np.asarray(a, dtype=float)
    e = np.eye(3)[int(np.argmin(np.abs(av)))]
    b1 = np.cross(av, e)
    b1 /= np.linalg.norm(b1)
    return np.vstack([b1, np.cross(av, b1)])


def _hover_speed(v: Vehicle) -> float:
    return math.sqrt(v.mass * GRAVITY / (v.rotor_count * v.k_f))


def replay_guess(vehicle: Vehicle, commands: F64, band_time_s: float, band_index: int,
                 dt_ctrl: float, source: str) -> Guess:
    """Fly ``commands`` from rest at hover through the simulator's own RK4 step (two per
    period: ``band_time_s / band_index`` up to ``band_index``, ``dt_ctrl`` after) and keep the
    states at each period: a start the model agrees with up to the smoothed lag switch."""
    n = len(commands)
    w_h = _hover_speed(vehicle)
    s = initial_state(vehicle, (0.0, 0.0, -10.0), qm.IDENTITY,
                      rotor_speed=[w_h] * vehicle.rotor_count, on_ground=False)
    h_band = band_time_s / band_index / 2.0
    steps = {h_band: make_stepper(vehicle, h_band), dt_ctrl / 2.0: make_stepper(
        vehicle, dt_ctrl / 2.0)}
    x = np.empty((11, n + 1))
    x[:, 0] = [*s.q, *s.w_body, *s.rotor_speed]
    zero = (0.0, 0.0, 0.0)
    for k in range(n):
        step = steps[h_band if k < band_index else dt_ctrl / 2.0]
        u = tuple(float(c) for c in commands[k])
        for _ in range(2):
            s = step(s, u, True, True, zero, zero, zero)
        x[:, k + 1] = [*s.q, *s.w_body, *s.rotor_speed]
    return Guess(source, band_time_s, band_index, np.asarray(commands, dtype=float), x)


def flown_guess(vehicle: Vehicle, q_goal: Quat, rate_max_dps: float, *,
                dt_ctrl: float = 0.002, tail: int = TAIL_PERIODS,
                overrides: dict[str, float] | None = None) -> Guess:
    """The SLERP law (``ATT_RATE_MAX = rate_max_dps``, plus ``overrides``) flown by
    :func:`analysis.stepsim.fly_step` from rest: its commands up to its settling time, then
    ``tail`` more periods, as a start for :func:`time_optimal_rotation`.

    Raises:
        OptimalStepError: if the law does not settle within 4 s.
    """
    from analysis.stepsim import fly_step, params_for_vehicle

    p = params_for_vehicle(vehicle, overrides={"ATT_RATE_MAX": rate_max_dps,
                                               **(overrides or {})})
    r = fly_step(vehicle, p, qm.IDENTITY, q_goal, 4.0, dt_ctrl=dt_ctrl)
    ts = r.settling_s
    if not math.isfinite(ts):
        raise OptimalStepError("the flown SLERP law did not settle: no start to give IPOPT")
    k1 = max(10, math.ceil(ts / dt_ctrl - 1e-9))
    cmds = np.asarray(r.motors[: k1 + tail], dtype=float)
    if len(cmds) < k1 + tail:
        cmds = np.vstack([cmds, np.repeat(cmds[-1:], k1 + tail - len(cmds), axis=0)])
    return replay_guess(vehicle, cmds, k1 * dt_ctrl, k1, dt_ctrl, "flown SLERP law")


def _allocation_rows(v: Vehicle) -> F64:
    """Rows (sum thrust, tau_x, tau_y, tau_z) per rotor thrust, N -> N, N*m."""
    mc = v.k_m / v.k_f
    return np.array([[1.0] * 4, [-p[1] for p in v.rotor_positions],
                     [p[0] for p in v.rotor_positions],
                     [d * mc for d in v.rotor_directions]])


def bang_guess(vehicle: Vehicle, q_goal: Quat, rate_max: float, *, dt_ctrl: float = 0.002,
               tail: int = TAIL_PERIODS) -> Guess:
    """The lag-free rest-to-rest optimum about the eigen-axis (:mod:`analysis.bounds`:
    the largest torque along ``J a`` at hover collective, accelerate, cruise at ``rate_max``,
    brake), its rotor thrusts turned into commands, delayed by nothing and timed as the bound
    is (plus one mean rotor lag), then hover; a start independent of any controller."""
    g, angle, a = _goal(q_goal)
    if angle <= 0.0:
        raise OptimalStepError("the goal is the start")
    alpha = eigen_axis_accel_limit(vehicle, a)
    J = np.asarray(vehicle.inertia)
    m = _allocation_rows(vehicle)
    t0: F64 = np.linalg.solve(m, np.array([vehicle.mass * GRAVITY, 0.0, 0.0, 0.0]))
    gv: F64 = np.linalg.solve(m, np.r_[0.0, J @ np.asarray(a)]).astype(float)
    span = vehicle.omega_max - vehicle.omega_idle

    def cmd(thrust: Any) -> F64:
        w = np.sqrt(np.clip(thrust, 0.0, None) / vehicle.k_f)
        return np.clip((w - vehicle.omega_idle) / span, 0.0, 1.0)

    r = min(rate_max, math.sqrt(alpha * angle))
    t_acc = r / alpha
    t_brake = angle / r
    band = math.radians(2.0)
    t_band = rest_to_rest_band_time(angle, alpha, band, rate_max) + 0.5 * (
        vehicle.tau_up + vehicle.tau_down)
    k1 = max(10, round(t_band / dt_ctrl))
    cmds = np.empty((k1 + tail, 4))
    for k in range(k1 + tail):
        tk = k * t_band / k1 if k < k1 else t_band + (k - k1) * dt_ctrl
        if tk < t_acc:
            cmds[k] = cmd(t0 + alpha * gv)
        elif tk < t_brake:
            cmds[k] = cmd(t0)
        elif tk < t_brake + t_acc:
            cmds[k] = cmd(t0 - alpha * gv)
        else:
            cmds[k] = cmd(t0)
    return replay_guess(vehicle, cmds, t_band, k1, dt_ctrl, "lag-free bang-cruise-bang")


def time_optimal_rotation(
    vehicle: Vehicle,
    q_goal: Quat,
    rate_max: float,
    guess: Guess,
    *,
    collective: str = "hover",
    rate_limit: str = "norm",
    dt_ctrl: float = 0.002,
    band_rad: float = math.radians(2.0),
    overshoot_rad: float = 0.0,
    max_iter: int = 250,
    great_circle_rad: float | None = None,
) -> OptimalRotation:
    """Solve for the lag-aware time-optimal rest-to-rest step from the identity to ``q_goal``
    (module docstring), starting IPOPT from ``guess`` (:func:`flown_guess`,
    :func:`bang_guess`). ``rate_max`` rad/s (``inf``: no limit).

    ``great_circle_rad`` (``d``): ``None`` lets the path go anywhere (the free optimum); a number
    holds the attitude at every period near the great circle, the rotation about the step's
    eigen-axis ``a``: ``|b . vec(q)| <= sin(d / 2)`` for each of the two unit vectors ``b``
    across ``a`` (a square: the distance from the great circle stays within ``d`` in each of
    the two directions across it, at most ``2 asin(sqrt(2) sin(d / 2))``, about ``1.41 d``,
    off it); ``0``: on it exactly. That is the best a law keeping that close to the great
    circle (as the SLERP law does) can do in the same model.

    Raises:
        OptimalStepError: bad arguments, a missing casadi, or no solution found.
    """
    if collective not in ("hover", "free"):
        raise OptimalStepError(f"collective must be 'hover' or 'free', got {collective!r}")
    if rate_limit not in _RATE_LIMITS:
        raise OptimalStepError(f"rate_limit must be one of {_RATE_LIMITS}, got {rate_limit!r}")
    for name, val in (("dt_ctrl", dt_ctrl), ("band_rad", band_rad)):
        if not (math.isfinite(val) and val > 0.0):
            raise OptimalStepError(f"{name} must be a positive number, got {val!r}")
    if not (rate_max > 0.0) or not (overshoot_rad >= 0.0 and math.isfinite(overshoot_rad)):
        raise OptimalStepError("rate_max must be > 0 and overshoot_rad >= 0")
    if great_circle_rad is not None and not (
            math.isfinite(great_circle_rad) and 0.0 <= great_circle_rad < math.pi):
        raise OptimalStepError(f"great_circle_rad must be None or in [0, pi), got "
                               f"{great_circle_rad!r}")
    if vehicle.rotor_count != 4:
        raise OptimalStepError("the model is a quadrotor's (4 rotors)")
    g, angle, a = _goal(q_goal)
    if not band_rad < angle:
        raise OptimalStepError(f"the step ({math.degrees(angle):.2f} deg) must be larger "
                               f"than the band ({math.degrees(band_rad):.2f} deg)")
    K1 = guess.band_index
    N = len(guess.commands)
    if K1 < 1 or N <= K1 or guess.x.shape != (11, N + 1):
        raise OptimalStepError("the guess needs band_index >= 1, a tail after it and its states")
    ca = _casadi()
    n = 4
    w_h = _hover_speed(vehicle)
    idle, span = vehicle.omega_idle, vehicle.omega_max - vehicle.omega_idle
    tau_up, tau_dn = vehicle.tau_up, vehicle.tau_down
    drag = vehicle.drag_angular
    kf, km = vehicle.k_f, vehicle.k_m
    J = ca.DM(np.asarray(vehicle.inertia, dtype=float))
    Jinv = ca.inv(J)
    arm = ca.DM(np.array([[-p[1] * kf for p in vehicle.rotor_positions],
                          [p[0] * kf for p in vehicle.rotor_positions],
                          [d * km for d in vehicle.rotor_directions]]))  # torque per omega^2

    def lag(w: Any, wc: Any, h: Any) -> tuple[Any, Any]:
        up = 0.5 + 0.5 * ca.tanh((wc - w) / LAG_SWITCH_SMOOTH)
        half_dn, half_up = ca.exp(-0.5 * h / tau_dn), ca.exp(-0.5 * h / tau_up)
        full_dn, full_up = ca.exp(-h / tau_dn), ca.exp(-h / tau_up)
        e_half = half_dn + (half_up - half_dn) * up
        e_full = full_dn + (full_up - full_dn) * up
        return wc + (w - wc) * e_half, wc + (w - wc) * e_full

    def wdot(w: Any, om: Any) -> Any:
        tau = arm @ (om * om)
        return Jinv @ (tau - drag * w - ca.cross(w, J @ w))

    def qdot(q: Any, w: Any) -> Any:
        return 0.5 * ca.vertcat(-(q[1] * w[0] + q[2] * w[1] + q[3] * w[2]),
                                q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                                q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                                q[0] * w[2] + q[1] * w[1] - q[2] * w[0])

    xs = ca.SX.sym("x", 11)
    us = ca.SX.sym("u", 4)
    hs = ca.SX.sym("h")

    def substep(x: Any, u: Any, h: Any) -> Any:
        q, w, om = x[0:4], x[4:7], x[7:11]
        wc = idle + span * u
        om1, om2 = lag(om, wc, h)
        k1w, k1q = wdot(w, om), qdot(q, w)
        w2, q2 = w + 0.5 * h * k1w, q + 0.5 * h * k1q
        k2w, k2q = wdot(w2, om1), qdot(q2, w2)
        w3, q3 = w + 0.5 * h * k2w, q + 0.5 * h * k2q
        k3w, k3q = wdot(w3, om1), qdot(q3, w3)
        w4, q4 = w + h * k3w, q + h * k3q
        k4w, k4q = wdot(w4, om2), qdot(q4, w4)
        qn = q + h / 6.0 * (k1q + 2 * (k2q + k3q) + k4q)
        qn = qn / ca.norm_2(qn)
        wn = w + h / 6.0 * (k1w + 2 * (k2w + k3w) + k4w)
        return ca.vertcat(qn, wn, om2)

    sc = ca.DM([1.0] * 7 + [_OMEGA_SCALE] * 4)
    period = ca.Function("period", [xs, us, hs],  # scaled states in and out
                         [substep(substep(xs * sc, us, hs / 2.0), us, hs / 2.0) / sc])

    opti = ca.Opti()
    T = opti.variable()
    Xs = opti.variable(11, N + 1)  # rotor speeds in units of _OMEGA_SCALE rad/s
    X = ca.vertcat(Xs[0:7, :], _OMEGA_SCALE * Xs[7:11, :])
    U = opti.variable(4, N)
    opti.subject_to(Xs[:, 0] == ca.DM([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
                                      + [w_h / _OMEGA_SCALE] * 4))
    hb = T / K1
    band_map = period.map(K1)
    tail_map = period.map(N - K1)
    opti.subject_to(Xs[:, 1:K1 + 1] == band_map(Xs[:, :K1], U[:, :K1], ca.repmat(hb, 1, K1)))
    opti.subject_to(Xs[:, K1 + 1:] == tail_map(Xs[:, K1:N], U[:, K1:],
                                              ca.DM.ones(1, N - K1) * dt_ctrl))
    opti.subject_to(opti.bounded(0.0, ca.vec(U), 1.0))
    if collective == "hover":
        wc = idle + span * U
        opti.subject_to(ca.sum1(wc * wc) / (n * w_h**2) == 1.0)  # scaled to 1
    W = X[4:7, :]
    if math.isfinite(rate_max):
        if rate_limit == "norm":
            opti.subject_to(ca.sum1(W * W) <= rate_max**2)
        else:
            opti.subject_to(opti.bounded(-rate_max, ca.vec(W), rate_max))
    Q = X[0:4, :]
    gq = ca.DM(list(g))
    # progress about the eigen-axis never past the goal: a . vec(conj(g) q) <= sin(os / 2)
    ev = (g[0] * Q[1:4, :] - ca.DM(g[1:4]) @ Q[0, :]
          - ca.cross(ca.repmat(ca.DM(g[1:4]), 1, N + 1), Q[1:4, :]))
    av = ca.DM(list(a))
    opti.subject_to(av.T @ ev <= math.sin(0.5 * overshoot_rad))
    if great_circle_rad is not None:
        across = ca.DM(_across(a)) @ Q[1:4, 1:]  # (2, N): the vector part across the axis
        if great_circle_rad == 0.0:
            opti.subject_to(ca.vec(across) == 0.0)
        else:
            lim = math.sin(0.5 * great_circle_rad)
            opti.subject_to(opti.bounded(-lim, ca.vec(across), lim))
    opti.subject_to(gq.T @ Q[:, K1:] >= math.cos(0.5 * band_rad))
    opti.subject_to(X[4:7, N] == 0.0)
    om_end = X[7:11, N]
    opti.subject_to(arm @ (om_end * om_end) == 0.0)
    t_guess = guess.band_time_s
    opti.subject_to(opti.bounded(0.5 * t_guess, T, 2.0 * t_guess))
    opti.minimize(T)
    opti.set_initial(T, t_guess)
    x0 = guess.x.copy()
    x0[7:11] /= _OMEGA_SCALE
    opti.set_initial(Xs, x0)
    opti.set_initial(U, guess.commands.T)
    opti.solver("ipopt", {"print_time": False, "expand": True},
                {"max_iter": max_iter,
                 "print_level": int(os.environ.get("OPT_PRINT", "0")), "sb": "yes", "tol": 1e-7,
                 "acceptable_tol": 1e-3, "acceptable_iter": 10,
                 "acceptable_constr_viol_tol": 1e-7, "acceptable_obj_change_tol": 1e-6,
                 "mu_strategy": "adaptive",
                 "hessian_approximation": os.environ.get("OPT_HESS", "limited-memory")})
    try:
        sol: Any = opti.solve()
        status = "converged"
    except RuntimeError as e:
        st = str(opti.stats().get("return_status", ""))
        if st not in _USABLE:
            raise OptimalStepError(f"IPOPT found no time-optimal step to {g}: {st or e}") from e
        sol = opti.debug
        status = _USABLE[st]
    Tv = float(sol.value(T))
    x = np.asarray(sol.value(Xs), dtype=float)
    x[7:11] *= _OMEGA_SCALE
    u = np.clip(np.asarray(sol.value(U), dtype=float), 0.0, 1.0)
    dts = np.r_[np.full(K1, Tv / K1), np.full(N - K1, dt_ctrl)]
    t = np.r_[0.0, np.cumsum(dts)]
    qv = x[0:4].T.copy()
    ang = 2.0 * np.arccos(np.clip(np.abs(qv @ np.asarray(g)), 0.0, 1.0))
    # distance from the great circle: the vector part's component across the axis
    vec = qv[:, 1:4]
    across = vec - np.outer(vec @ np.asarray(a), np.asarray(a))
    dev = 2.0 * np.arcsin(np.clip(np.linalg.norm(across, axis=1), 0.0, 1.0))
    it = int(opti.stats().get("iter_count", -1))
    # the commands flown through the simulator's own step: how far the model is from it
    rep = replay_guess(vehicle, u.T, Tv, K1, dt_ctrl, "replay")
    err = 2.0 * np.arccos(np.clip(np.abs(np.sum(rep.x[0:4].T * qv, axis=1)), 0.0, 1.0))
    return OptimalRotation(g, angle, a, rate_max, rate_limit, collective, Tv, t, qv,
                           x[4:7].T.copy(), x[7:11].T.copy(), u.T.copy(), K1, ang, dev,
                           guess.source, guess.band_time_s, it, status, float(err.max()),
                           rep.x[0:4].T.copy())
