"""The lag-aware time-optimal attitude step: the best *any* controller can do on the simulator's
own motor model (pure computation; needs the optional ``casadi`` package, which brings IPOPT).

:mod:`analysis.bounds` gives the classic limit: bang-bang torque (with a body-rate limit:
accelerate, cruise, brake) and no rotor lag, so the torque can jump. Here the rotors are those
of :mod:`sitl.dynamics`: each speed follows its command through a first-order lag with
``tau_up`` speeding up and ``tau_down`` slowing down, thrust ``k_f * omega^2``, and the body
feels the angular drag. The controls are the rotor commands, held for one control period
(as the flight controller's are), and the question is: how soon can the attitude enter the
settling band and stay in it, without the body rate ever exceeding the limit?

Model. A step about a body principal axis of a quad-X (roll or pitch) splits the rotors into
two pairs: the pair whose thrust turns the body the positive way and the other. Each pair
shares one command, and the pair's own cross torques (about the other two axes) cancel
(:func:`split_rotors` checks that, or refuses the axis), so the motion stays a rotation about
the axis: four states (angle, rate, the two pairs' rotor speeds) and two controls. The lag's
up/down switch is smoothed over a few rad/s (:data:`LAG_SWITCH_SMOOTH`) so that the problem
is differentiable; a replay of the optimum through the real RK4 step
(``tests/test_optimal.py``) agrees with it to a few hundredths of a degree.

The problem, solved by direct multiple shooting (two RK4 substeps per control period, the
rotor speeds exact exponentials at the stage times as in :mod:`sitl.dynamics`):

- from rest at hover (all rotors at the hover speed);
- ``K`` control periods of length ``T / K`` (``T`` free, ``K`` the nearest whole number of
  nominal periods to a first guess), after which the angle must stay within the band;
- then a fixed tail of :data:`TAIL_PERIODS` nominal periods that must end at rest with zero
  torque (so the vehicle can hold the target from there on);
- the body rate never above ``rate_max``; the angle never past the target by more than
  ``overshoot_rad``;
- ``collective = "hover"``: the commanded thrust of the four rotors adds up to the weight
  at every period, as :class:`fc.control.mixer.Mixer` keeps it while the torque demand fits (and as
  :mod:`analysis.bounds` assumes); ``"free"``: any command in ``[0, 1]`` on each pair (a
  saturating mixer may drop the collective to give more torque);
- minimise ``T``.

IPOPT finds a local optimum; :func:`time_optimal_step` starts it from the lag-free profile of
:mod:`analysis.bounds`. Units SI (rad, rad/s, s, N*m); body FRD.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from analysis.bounds import eigen_axis_accel_limit, rest_to_rest_band_time
from sitl.vehicle import GRAVITY, Vehicle

__all__ = [
    "LAG_SWITCH_SMOOTH",
    "TAIL_PERIODS",
    "OptimalStep",
    "OptimalStepError",
    "RotorSplit",
    "split_rotors",
    "time_optimal_step",
]

F64 = NDArray[np.float64]

LAG_SWITCH_SMOOTH = 5.0
"""rad/s: the rotor lag's time constant goes from ``tau_down`` to ``tau_up`` over about this
much difference between commanded and actual speed (a tanh), instead of jumping."""
TAIL_PERIODS = 60
"""Control periods after the band entry in which the vehicle must come to rest."""
_AXES = {"roll": 0, "pitch": 1}


class OptimalStepError(ValueError):
    """The step cannot be posed (axis, vehicle) or the solver found no feasible trajectory."""


@dataclass(frozen=True)
class RotorSplit:
    """The two rotor pairs of a principal-axis step.

    ``positive``/``negative``: rotor indices whose thrust turns the body the positive/negative
    way about the axis; ``arm_positive``/``arm_negative``: torque about the axis per unit
    ``omega^2`` of the pair (N*m/(rad/s)^2, both > 0); ``inertia``: the axis' moment, kg*m^2.
    """

    axis: int
    positive: tuple[int, ...]
    negative: tuple[int, ...]
    arm_positive: float
    arm_negative: float
    inertia: float


def split_rotors(vehicle: Vehicle, axis: str) -> RotorSplit:
    """Split the rotors for a step about ``axis`` ("roll" or "pitch").

    Raises:
        OptimalStepError: for another axis, an inertia with products about it, or rotors that
            do not form two pairs whose cross torques cancel.
    """
    if axis not in _AXES:
        raise OptimalStepError(f"axis must be one of {sorted(_AXES)}, got {axis!r}")
    a = _AXES[axis]
    J = vehicle.inertia
    if any(J[a][j] != 0.0 for j in range(3) if j != a):
        raise OptimalStepError(f"the inertia has products about the {axis} axis")
    kf, km = vehicle.k_f, vehicle.k_m
    # torque per omega^2 of rotor i: (-y kf, x kf, d km)
    wrench = [(-p[1] * kf, p[0] * kf, d * km)
              for p, d in zip(vehicle.rotor_positions, vehicle.rotor_directions, strict=True)]
    pos = tuple(i for i, w in enumerate(wrench) if w[a] > 0.0)
    neg = tuple(i for i, w in enumerate(wrench) if w[a] < 0.0)
    if len(pos) + len(neg) != len(wrench) or not pos or not neg:
        raise OptimalStepError(f"every rotor must turn the body about the {axis} axis")
    for pair in (pos, neg):
        for j in range(3):
            if j != a and abs(sum(wrench[i][j] for i in pair)) > 1e-9 * kf:
                raise OptimalStepError(
                    f"rotors {[i + 1 for i in pair]} do not cancel each other's torque about "
                    f"body axis {j}: a {axis} step would not stay about its axis")
    return RotorSplit(a, pos, neg, sum(wrench[i][a] for i in pos),
                      -sum(wrench[i][a] for i in neg), J[a][a])


@dataclass(frozen=True)
class OptimalStep:
    """A lag-aware time-optimal step (see the module docstring).

    ``band_time_s``: when the angle enters the band, from which on it stays in it, s.
    ``t`` (N+1,) s; ``angle`` (N+1,) rad travelled; ``rate`` (N+1,) rad/s about the axis;
    ``rotor_speed`` (N+1, 2) rad/s of the positive and the negative pair; ``commands`` (N, 2)
    in [0, 1], held over ``[t[k], t[k+1])``; ``band_index``: ``t[band_index] == band_time_s``.
    """

    axis: str
    angle_rad: float
    rate_max: float
    collective: str
    band_time_s: float
    t: F64
    angle: F64
    rate: F64
    rotor_speed: F64
    commands: F64
    band_index: int
    split: RotorSplit

    def motor_commands(self, k: int, rotor_count: int) -> tuple[float, ...]:
        """The per-rotor commands of period ``k``."""
        u = [0.0] * rotor_count
        for i in self.split.positive:
            u[i] = float(self.commands[k, 0])
        for i in self.split.negative:
            u[i] = float(self.commands[k, 1])
        return tuple(u)


def _casadi() -> Any:
    # IPOPT's threaded linear algebra only spins on problems this small (seconds of system time)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import casadi
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise OptimalStepError(
            "the lag-aware optimum needs the 'casadi' package: pip install -e '.[analysis]'"
        ) from e
    return casadi


def time_optimal_step(
    vehicle: Vehicle,
    axis: str,
    angle_rad: float,
    rate_max: float,
    *,
    collective: str = "hover",
    dt_ctrl: float = 0.002,
    band_rad: float = math.radians(2.0),
    overshoot_rad: float = 0.0,
    max_iter: int = 3000,
) -> OptimalStep:
    """Solve for the lag-aware time-optimal rest-to-rest step (module docstring).

    ``angle_rad`` in (band, pi]; ``rate_max`` rad/s (``inf``: no limit); ``dt_ctrl`` the
    nominal control period, s.

    Raises:
        OptimalStepError: bad arguments, an axis that does not split (:func:`split_rotors`),
            a missing casadi, or no solution found.
    """
    if collective not in ("hover", "free"):
        raise OptimalStepError(f"collective must be 'hover' or 'free', got {collective!r}")
    for name, val in (("angle_rad", angle_rad), ("dt_ctrl", dt_ctrl), ("band_rad", band_rad)):
        if not (math.isfinite(val) and val > 0.0):
            raise OptimalStepError(f"{name} must be a positive number, got {val!r}")
    if not (band_rad < angle_rad <= math.pi):
        raise OptimalStepError(f"angle_rad must be in (band_rad, pi], got {angle_rad!r}")
    if not (rate_max > 0.0) or not (overshoot_rad >= 0.0 and math.isfinite(overshoot_rad)):
        raise OptimalStepError("rate_max must be > 0 and overshoot_rad >= 0")
    ca = _casadi()
    sp = split_rotors(vehicle, axis)
    n = vehicle.rotor_count
    w_h = math.sqrt(vehicle.mass * GRAVITY / (n * vehicle.k_f))
    idle, span = vehicle.omega_idle, vehicle.omega_max - vehicle.omega_idle
    tau_up, tau_dn = vehicle.tau_up, vehicle.tau_down
    drag = vehicle.drag_angular
    n_pos, n_neg = len(sp.positive), len(sp.negative)

    # first guess: the lag-free bang-cruise-bang profile, delayed by one mean rotor lag
    unit = [0.0, 0.0, 0.0]
    unit[sp.axis] = 1.0
    alpha = eigen_axis_accel_limit(vehicle, (unit[0], unit[1], unit[2]))
    t_guess = rest_to_rest_band_time(angle_rad, alpha, band_rad, rate_max) + 0.5 * (tau_up + tau_dn)
    K1 = max(10, round(t_guess / dt_ctrl))
    N = K1 + TAIL_PERIODS

    def lag(w: Any, wc: Any, h: Any) -> tuple[Any, Any]:
        up = 0.5 + 0.5 * ca.tanh((wc - w) / LAG_SWITCH_SMOOTH)
        half_dn, half_up = ca.exp(-0.5 * h / tau_dn), ca.exp(-0.5 * h / tau_up)
        full_dn, full_up = ca.exp(-h / tau_dn), ca.exp(-h / tau_up)
        e_half = half_dn + (half_up - half_dn) * up
        e_full = full_dn + (full_up - full_dn) * up
        return wc + (w - wc) * e_half, wc + (w - wc) * e_full

    def accel(p: Any, wp: Any, wn: Any) -> Any:
        return (sp.arm_positive * wp * wp - sp.arm_negative * wn * wn - drag * p) / sp.inertia

    def substep(x: Any, u: Any, h: Any) -> Any:
        th, p, wp, wn = x[0], x[1], x[2], x[3]
        wcp, wcn = idle + span * u[0], idle + span * u[1]
        wp1, wp2 = lag(wp, wcp, h)
        wn1, wn2 = lag(wn, wcn, h)
        k1 = accel(p, wp, wn)
        k2 = accel(p + 0.5 * h * k1, wp1, wn1)
        k3 = accel(p + 0.5 * h * k2, wp1, wn1)
        k4 = accel(p + h * k3, wp2, wn2)
        th_n = th + h / 6.0 * (p + 2 * (p + 0.5 * h * k1) + 2 * (p + 0.5 * h * k2) + (p + h * k3))
        return ca.vertcat(th_n, p + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), wp2, wn2)

    opti = ca.Opti()
    T = opti.variable()
    X = opti.variable(4, N + 1)
    U = opti.variable(2, N)
    opti.subject_to(X[:, 0] == ca.vertcat(0.0, 0.0, w_h, w_h))
    for k in range(N):
        h = (T / K1 if k < K1 else dt_ctrl) / 2.0
        x = substep(X[:, k], U[:, k], h)
        x = substep(x, U[:, k], h)
        opti.subject_to(X[:, k + 1] == x)
        opti.subject_to(opti.bounded(0.0, U[:, k], 1.0))
        if collective == "hover":
            wcp, wcn = idle + span * U[0, k], idle + span * U[1, k]
            opti.subject_to(n_pos * wcp**2 + n_neg * wcn**2 == n * w_h**2)
    if math.isfinite(rate_max):
        opti.subject_to(X[1, :] <= rate_max)
    opti.subject_to(X[0, :] <= angle_rad + overshoot_rad)
    opti.subject_to(X[0, K1:] >= angle_rad - band_rad)
    opti.subject_to(X[1, N] == 0.0)
    opti.subject_to(sp.arm_positive * X[2, N] ** 2 == sp.arm_negative * X[3, N] ** 2)
    opti.subject_to(opti.bounded(0.5 * t_guess, T, 3.0 * t_guess))
    opti.minimize(T)

    if collective == "hover":
        bang = _hover_bang(n_pos, n_neg, w_h, idle, vehicle.omega_max, span)
    else:
        bang = (1.0, 0.0)
    guess = _first_guess(sp, vehicle, w_h, angle_rad, alpha, rate_max, K1, N, t_guess, dt_ctrl,
                         bang)
    opti.set_initial(T, t_guess)
    opti.set_initial(X, guess[0])
    opti.set_initial(U, guess[1])
    opti.solver("ipopt", {"print_time": False, "expand": True},
                {"max_iter": max_iter, "print_level": 0, "sb": "yes", "tol": 1e-7,
                 "acceptable_tol": 1e-5, "mu_strategy": "adaptive",
                 "hessian_approximation": "limited-memory"})
    try:
        sol = opti.solve()
    except RuntimeError as e:
        raise OptimalStepError(f"IPOPT found no time-optimal {axis} step of "
                               f"{math.degrees(angle_rad):.1f} deg: {e}") from e
    Tv = float(sol.value(T))
    xs = np.asarray(sol.value(X), dtype=float)
    us = np.clip(np.asarray(sol.value(U), dtype=float), 0.0, 1.0)
    dts = np.r_[np.full(K1, Tv / K1), np.full(TAIL_PERIODS, dt_ctrl)]
    t = np.r_[0.0, np.cumsum(dts)]
    return OptimalStep(axis, angle_rad, rate_max, collective, Tv, t, xs[0], xs[1],
                       xs[2:4].T.copy(), us.T.copy(), K1, sp)


def _hover_bang(n_pos: int, n_neg: int, w_h: float, w_lo: float, w_hi: float,
                span: float) -> tuple[float, float]:
    """Commands ``(positive pair, negative pair)`` of the largest positive torque with the
    commanded thrust held at hover: one pair at its limit, the other where the sum says."""
    total = (n_pos + n_neg) * w_h * w_h
    w_neg2 = (total - n_pos * w_hi * w_hi) / n_neg
    if w_neg2 >= w_lo * w_lo:
        return 1.0, (math.sqrt(w_neg2) - w_lo) / span
    w_pos = math.sqrt((total - n_neg * w_lo * w_lo) / n_pos)
    return (w_pos - w_lo) / span, 0.0


def _first_guess(sp: RotorSplit, v: Vehicle, w_h: float, angle: float, alpha: float,
                 rate_max: float, K1: int, N: int, T: float, dt: float,
                 bang: tuple[float, float]) -> tuple[F64, F64]:
    """States and commands of a bang-cruise-bang profile (lag-free timing, ``bang`` the
    accelerating commands of the two pairs) flown through the model with Euler steps:
    consistent enough for IPOPT to start from."""
    r = min(rate_max, math.sqrt(alpha * angle))
    t_acc = r / alpha
    t_brake = angle / r
    span = v.omega_max - v.omega_idle
    u_h = (w_h - v.omega_idle) / span
    X = np.empty((4, N + 1))
    U = np.empty((2, N))
    x = np.array([0.0, 0.0, w_h, w_h])
    X[:, 0] = x
    for k in range(N):
        h = T / K1 if k < K1 else dt
        tk = k * T / K1 if k < K1 else T + (k - K1) * dt
        if tk < t_acc:
            u = bang
        elif tk < t_brake:
            u = (u_h, u_h)
        elif tk < t_brake + t_acc:
            u = (bang[1], bang[0])
        else:
            u = (u_h, u_h)
        U[:, k] = u
        for _ in range(2):
            for j, uj in enumerate(u):
                wc = v.omega_idle + span * uj
                tau = v.tau_up if wc > x[2 + j] else v.tau_down
                x[2 + j] = wc + (x[2 + j] - wc) * math.exp(-0.5 * h / tau)
            acc = (sp.arm_positive * x[2] ** 2 - sp.arm_negative * x[3] ** 2
                   - v.drag_angular * x[1]) / sp.inertia
            x[1] = min(x[1] + 0.5 * h * acc, rate_max)
            x[0] = min(x[0] + 0.5 * h * x[1], angle)
        X[:, k + 1] = x
    return X, U
