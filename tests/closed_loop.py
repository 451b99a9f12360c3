"""A small rigid-body attitude integrator that closes the loop around the law and the mixer.

Rotation only (the collective is held at hover; translation is irrelevant to the attitude
loop). Physics step 1 ms, control step 2 ms by default. Rotor speeds follow their commands
with a first-order lag (``MOT_TAU_UP`` when spinning up, ``MOT_TAU_DN`` when spinning down);
thrust ``k_f * omega^2`` and reaction torque ``+-k_m * thrust``; rigid body
``J w_dot = tau + tau_dist - w x (J w)``; attitude by the exact exponential map over each step.

Pure Python floats (the law is per-step Python anyway); used by the tests, not by the package.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from fc.control.mixer import Mixer, allocation_matrix
from fc.control.slerp import SlerpAttitudeController
from fc.params.table import AttitudeParams, hover_thrust_fraction
from geometry import quaternion as qm
from geometry.quaternion import Quat, Vec3


@dataclass
class Trace:
    """What one closed-loop run did. Lists are per control step."""

    t: list[float] = field(default_factory=list)
    q: list[Quat] = field(default_factory=list)
    w: list[Vec3] = field(default_factory=list)
    angle_to_target: list[float] = field(default_factory=list)
    path_length: float = 0.0  # total rotation travelled, rad (integral of |w| dt)
    saturated_steps: int = 0

    def settling_time(self, tol: float) -> float:
        """First time after which the angle to target stays within ``tol`` rad (inf if never)."""
        for i in range(len(self.t) - 1, -1, -1):
            if self.angle_to_target[i] > tol:
                return self.t[i + 1] if i + 1 < len(self.t) else math.inf
        return self.t[0] if self.t else math.inf


def step_metrics(trace: Trace, q0: Quat, q_target: Quat) -> tuple[float, float]:
    """``(max overshoot along the step axis, rad; max great-circle deviation, rad)``.

    Overshoot: how far the body passed the target along the step's eigen-axis. Deviation: the
    exact angular distance from each attitude to the great circle through ``q0`` and ``q_target``
    (``2 acos(sqrt(c^2 + (u . v0)^2))`` for ``q conj(q0) = (c, u)``).
    """
    v0, theta0 = qm.axis_half_angle(qm.difference(q0, q_target))
    phi0 = 2.0 * theta0
    over = 0.0
    dev = 0.0
    for q in trace.q:
        c, ux, uy, uz = qm.canonical(qm.mul(q, qm.conj(q0)))
        along = ux * v0[0] + uy * v0[1] + uz * v0[2]
        d = 2.0 * math.acos(min(1.0, math.sqrt(c * c + along * along)))
        dev = max(dev, d)
        progress = 2.0 * math.atan2(along, c)  # signed angle travelled about v0
        over = max(over, progress - phi0)
    return over, dev


def bang_bang_time(phi: float, accel: float, rate_max: float = math.inf) -> float:
    """Time-optimal rest-to-rest rotation by ``phi`` rad with acceleration bound ``accel``
    (rad/s^2) and rate bound ``rate_max`` (rad/s): accelerate, cruise, brake."""
    if accel * phi <= rate_max * rate_max:
        return 2.0 * math.sqrt(phi / accel)
    return phi / rate_max + rate_max / accel


def simulate(
    params: AttitudeParams,
    q0: Quat,
    q_target: Quat,
    duration: float,
    *,
    w0: Vec3 = (0.0, 0.0, 0.0),
    disturbance: Vec3 = (0.0, 0.0, 0.0),
    negate_every_step: bool = False,
    dt_ctrl: float = 0.002,
    dt_phys: float = 0.001,
    controller: SlerpAttitudeController | None = None,
    plant: AttitudeParams | None = None,
    feed_back_achieved: bool = True,
) -> Trace:
    """Fly the law from ``q0`` (rotors spinning at hover) toward ``q_target``.

    ``disturbance`` is a constant body torque, N*m. With ``negate_every_step`` the law sees
    ``-q`` on every other control step (it must not care). ``plant`` (default ``params``) is
    the vehicle actually flown, so the law's airframe estimates can be made wrong on purpose.
    ``feed_back_achieved`` passes the mixer's achieved torque back to the law each step.
    """
    ctl = controller or SlerpAttitudeController(params)
    mixer = Mixer(params)
    params = plant or params
    rows = allocation_matrix(params)
    k_f = params.k_f
    jx, jy, jz = params.ixx, params.iyy, params.izz
    w_idle, span = params.omega_idle, params.omega_max - params.omega_idle
    a_up = 1.0 - math.exp(-dt_phys / params.motor_tau_up) if params.motor_tau_up > 0 else 1.0
    a_dn = (
        1.0 - math.exp(-dt_phys / params.motor_tau_down) if params.motor_tau_down > 0 else 1.0
    )
    hover = hover_thrust_fraction(params)
    hover_mix = mixer.mix(hover, (0.0, 0.0, 0.0))
    omega = [w_idle + span * u for u in hover_mix.motors]
    q = qm.normalize(q0)
    wx, wy, wz = w0
    dx, dy, dz = disturbance
    n_sub = max(1, round(dt_ctrl / dt_phys))
    n_ctrl = round(duration / dt_ctrl)
    tr = Trace()
    cmd = list(omega)
    t = 0.0
    for k in range(n_ctrl):
        q_seen = (-q[0], -q[1], -q[2], -q[3]) if (negate_every_step and k % 2) else q
        out = ctl.update(q_seen, (wx, wy, wz), q_target, dt_ctrl)
        mo = mixer.mix(hover, out.torque)
        ctl.set_saturated(mo.saturated, mo.torque if feed_back_achieved else None)
        tr.saturated_steps += mo.saturated
        cmd = [w_idle + span * u for u in mo.motors]
        tr.t.append(t)
        tr.q.append(q)
        tr.w.append((wx, wy, wz))
        tr.angle_to_target.append(qm.angle_between(q, q_target))
        for _ in range(n_sub):
            for i in range(4):
                e = cmd[i] - omega[i]
                omega[i] += e * (a_up if e > 0.0 else a_dn)
            thr = [k_f * o * o for o in omega]
            r1, r2, r3 = rows[1], rows[2], rows[3]
            tx = r1[0] * thr[0] + r1[1] * thr[1] + r1[2] * thr[2] + r1[3] * thr[3] + dx
            ty = r2[0] * thr[0] + r2[1] * thr[1] + r2[2] * thr[2] + r2[3] * thr[3] + dy
            tz = r3[0] * thr[0] + r3[1] * thr[1] + r3[2] * thr[2] + r3[3] * thr[3] + dz
            hx, hy, hz = jx * wx, jy * wy, jz * wz
            # midpoint-free explicit step is accurate enough at 1 ms for these rates
            wx_n = wx + dt_phys * (tx - (wy * hz - wz * hy)) / jx
            wy_n = wy + dt_phys * (ty - (wz * hx - wx * hz)) / jy
            wz_n = wz + dt_phys * (tz - (wx * hy - wy * hx)) / jz
            mx, my, mz = 0.5 * (wx + wx_n), 0.5 * (wy + wy_n), 0.5 * (wz + wz_n)
            q = qm.integrate(q, (mx, my, mz), dt_phys)
            tr.path_length += math.sqrt(mx * mx + my * my + mz * mz) * dt_phys
            wx, wy, wz = wx_n, wy_n, wz_n
            t += dt_phys
    return tr
