"""The time-optimal rest-to-rest eigen-axis rotation: the physical limit an attitude law is
measured against (pure; no I/O).

Model. The vehicle rotates about one fixed unit body axis ``a`` (the eigen-axis of the step,
``v_b = conj(q_start) v_ab q_start``; for an eigen-axis rotation it is the same in the body and
in the world). The collective is held at hover: the four rotor thrusts ``T_i`` (N, between
``k_f*omega_idle^2`` and ``k_f*omega_max^2``) must sum to ``T_hover = m g``. The largest
angular acceleration about ``a`` is the largest ``s`` for which

    M T = [T_hover; s * J a],      T_min <= T_i <= T_max

where ``M`` maps the rotor thrusts to ``(sum T, tau_x, tau_y, tau_z)`` (rotor at ``(x, y, z)``
gives ``(-y T, x T, 0)``, reaction ``+-k_m/k_f * T`` about ``+z`` for a CCW/CW rotor). A
torque along ``J a`` is exactly what accelerates the body along ``a`` from rest (``J w_dot =
tau`` at ``w = 0``). With four rotors ``M`` is square, so the LP is a ratio test on
``T = T0 + s * g`` with ``T0 = M^-1 [T_hover; 0]`` and ``g = M^-1 [0; J a]``. Gyroscopic
``w x (J w)`` terms are ignored (zero about a principal axis; small at these rates otherwise),
and so are rotor lag and rotational drag: the bound is optimistic, as a bound should be.

With ``alpha = s`` (rad/s^2) the optimum for an angle ``phi`` is bang-bang, ``2 sqrt(phi /
alpha)``; with a body-rate limit ``r`` that binds (``alpha * phi > r^2``) it accelerates,
cruises at ``r`` and brakes: ``phi / r + r / alpha``. The *band* times are the moments along
those optima when the remaining angle first equals the settling band (2 degrees by default):
what "settling to 2 degrees" can at best achieve.

Units: SI (rad, rad/s, rad/s^2, N, N*m, s); quaternions Hamilton ``(w, x, y, z)``, body->world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from geometry import quaternion as qm
from geometry.quaternion import Quat, Vec3
from sitl.vehicle import GRAVITY, Vehicle

__all__ = [
    "StepBound",
    "eigen_axis_accel_limit",
    "eigen_axis_torque_limit",
    "rest_to_rest_band_time",
    "rest_to_rest_time",
    "step_bound",
]


@dataclass(frozen=True)
class StepBound:
    """Time-optimal limits of one rest-to-rest attitude step.

    Attributes:
        angle_rad: step angle, rad in [0, pi].
        axis_body: unit eigen-axis in the body frame (zero for a zero step).
        torque_nm: largest torque along ``J * axis`` with the collective at hover, N*m.
        alpha_max: the angular acceleration it gives about the axis, rad/s^2.
        bang_bang_s: ``2 sqrt(angle / alpha)``, s.
        rate_limited_s: accelerate, cruise at the rate limit, brake, s (``== bang_bang_s``
            when the limit does not bind).
        bang_bang_band_s: time along the bang-bang optimum until the remaining angle first
            equals the band, s (0 when the step is inside the band).
        rate_limited_band_s: the same along the rate-limited optimum, s.
        rate_limit_binds: True when the rate limit shortens the cruise (``alpha*angle > r^2``).
    """

    angle_rad: float
    axis_body: Vec3
    torque_nm: float
    alpha_max: float
    bang_bang_s: float
    rate_limited_s: float
    bang_bang_band_s: float
    rate_limited_band_s: float
    rate_limit_binds: bool = False

    @property
    def band_s(self) -> float:
        """The band time the settling time is compared with: the rate-limited one when the
        rate limit binds, the bang-bang one otherwise (they are equal then)."""
        return self.rate_limited_band_s if self.rate_limit_binds else self.bang_bang_band_s


def _allocation(vehicle: Vehicle) -> list[list[float]]:
    """Rows ``(sum T, tau_x, tau_y, tau_z)`` per rotor thrust (N -> N, N*m)."""
    mc = vehicle.k_m / vehicle.k_f
    return [
        [1.0] * 4,
        [-p[1] for p in vehicle.rotor_positions],
        [p[0] for p in vehicle.rotor_positions],
        [d * mc for d in vehicle.rotor_directions],
    ]


def _solve4(m: list[list[float]], b: list[float]) -> list[float]:
    """Solve the 4x4 system ``m x = b`` (Gauss with partial pivoting).

    Raises:
        ValueError: if ``m`` is singular (no independent torques).
    """
    a = [row[:] + [bi] for row, bi in zip(m, b, strict=True)]
    n = 4
    for c in range(n):
        piv = max(range(c, n), key=lambda r: abs(a[r][c]))
        if abs(a[piv][c]) < 1e-12:
            raise ValueError("rotor geometry is singular (no independent torques)")
        a[c], a[piv] = a[piv], a[c]
        for r in range(c + 1, n):
            f = a[r][c] / a[c][c]
            for k in range(c, n + 1):
                a[r][k] -= f * a[c][k]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        x[r] = (a[r][n] - sum(a[r][k] * x[k] for k in range(r + 1, n))) / a[r][r]
    return x


def _unit(v: Vec3) -> Vec3:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not (math.isfinite(n) and n > 1e-15):
        raise ValueError(f"axis must be a non-zero finite vector, got {v}")
    return (v[0] / n, v[1] / n, v[2] / n)


def eigen_axis_accel_limit(
    vehicle: Vehicle, axis_body: Vec3, thrust_total_n: float | None = None
) -> float:
    """Largest angular acceleration (rad/s^2) about unit body axis ``axis_body`` from rest,
    rotor thrusts within their limits and summing to ``thrust_total_n`` (N; default the hover
    thrust ``m g``). 0 when that collective itself is outside the rotors' range.

    Raises:
        ValueError: on a zero or non-finite axis, or a singular rotor geometry.
    """
    a = _unit(axis_body)
    total = vehicle.mass * GRAVITY if thrust_total_n is None else float(thrust_total_n)
    J = vehicle.inertia
    d = [sum(J[i][j] * a[j] for j in range(3)) for i in range(3)]  # torque per unit alpha
    m = _allocation(vehicle)
    t0 = _solve4(m, [total, 0.0, 0.0, 0.0])
    g = _solve4(m, [0.0, d[0], d[1], d[2]])
    t_min = vehicle.k_f * vehicle.omega_idle**2
    t_max = vehicle.k_f * vehicle.omega_max**2
    eps = 1e-12 * t_max
    if any(t < t_min - eps or t > t_max + eps for t in t0):
        return 0.0
    s = math.inf
    for ti, gi in zip(t0, g, strict=True):
        if gi > 1e-15:
            s = min(s, (t_max - ti) / gi)
        elif gi < -1e-15:
            s = min(s, (t_min - ti) / gi)
    return max(s, 0.0)


def eigen_axis_torque_limit(
    vehicle: Vehicle, axis_body: Vec3, thrust_total_n: float | None = None
) -> float:
    """Largest torque (N*m) along ``J * axis_body`` the rotors can give with the collective
    held at ``thrust_total_n`` (N; default hover ``m g``): ``alpha_max * |J a|``.

    Raises:
        ValueError: on a zero or non-finite axis, or a singular rotor geometry.
    """
    a = _unit(axis_body)
    J = vehicle.inertia
    ja = math.sqrt(sum(sum(J[i][j] * a[j] for j in range(3)) ** 2 for i in range(3)))
    return eigen_axis_accel_limit(vehicle, a, thrust_total_n) * ja


def rest_to_rest_time(angle: float, alpha: float, rate_max: float = math.inf) -> float:
    """Time-optimal rest-to-rest rotation by ``angle`` (rad) with acceleration bound ``alpha``
    (rad/s^2) and rate bound ``rate_max`` (rad/s): bang-bang, or accelerate-cruise-brake."""
    if angle <= 0.0:
        return 0.0
    if alpha <= 0.0:
        return math.inf
    if alpha * angle <= rate_max * rate_max:
        return 2.0 * math.sqrt(angle / alpha)
    return angle / rate_max + rate_max / alpha


def rest_to_rest_band_time(
    angle: float, alpha: float, band: float, rate_max: float = math.inf
) -> float:
    """Time along the optimum of :func:`rest_to_rest_time` until the remaining angle first
    equals ``band`` (rad); 0 if ``angle <= band``."""
    if angle <= band:
        return 0.0
    if alpha <= 0.0:
        return math.inf
    w = min(rate_max, math.sqrt(alpha * angle))  # peak rate
    t1 = w / alpha  # end of acceleration
    d1 = 0.5 * w * w / alpha  # angle covered accelerating (and braking)
    total = 2.0 * t1 + (angle - 2.0 * d1) / w
    if band <= d1:  # reached while braking: remaining = 0.5 alpha (T - t)^2
        return total - math.sqrt(2.0 * band / alpha)
    if band <= angle - d1:  # while cruising
        return t1 + (angle - band - d1) / w
    return math.sqrt(2.0 * (angle - band) / alpha)  # while accelerating


def step_bound(
    vehicle: Vehicle,
    q_start: Quat,
    q_goal: Quat,
    rate_max: float = math.inf,
    band_deg: float = 2.0,
) -> StepBound:
    """The time-optimal limits of the rest-to-rest step ``q_start -> q_goal`` (shortest path).

    Args:
        vehicle: the vehicle flown (true parameters).
        q_start, q_goal: attitudes body->world (either sign; normalized here).
        rate_max: body-rate limit, rad/s (``inf``: none).
        band_deg: settling band, degrees.

    Raises:
        ValueError: on a zero or non-finite quaternion, or ``rate_max <= 0``.
    """
    if not rate_max > 0.0:
        raise ValueError(f"rate_max must be > 0 rad/s, got {rate_max}")
    qa = qm.normalize(q_start)
    qb = qm.normalize(q_goal)
    v, theta = qm.axis_half_angle(qm.difference(qa, qb))
    angle = 2.0 * theta
    band = math.radians(band_deg)
    if angle <= 0.0 or v == (0.0, 0.0, 0.0):
        return StepBound(0.0, (0.0, 0.0, 0.0), 0.0, math.inf, 0.0, 0.0, 0.0, 0.0, False)
    axis_b = _unit(qm.rotate_inverse(qa, v))
    alpha = eigen_axis_accel_limit(vehicle, axis_b)
    torque = eigen_axis_torque_limit(vehicle, axis_b)
    binds = alpha * angle > rate_max * rate_max
    return StepBound(
        angle_rad=angle,
        axis_body=axis_b,
        torque_nm=torque,
        alpha_max=alpha,
        bang_bang_s=rest_to_rest_time(angle, alpha),
        rate_limited_s=rest_to_rest_time(angle, alpha, rate_max),
        bang_bang_band_s=rest_to_rest_band_time(angle, alpha, band),
        rate_limited_band_s=rest_to_rest_band_time(angle, alpha, band, rate_max),
        rate_limit_binds=binds,
    )
