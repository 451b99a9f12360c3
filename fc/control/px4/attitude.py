"""A PX4-style attitude cascade, the baseline the SLERP law is compared with (pure: no clock,
socket, I/O).

Structure of PX4's ``mc_att_control`` (``AttitudeControl.cpp``) and ``mc_rate_control``
(``RateControl.cpp``), with PX4's parameter names (``MC_*``, fields ``px4_*`` of
:class:`fc.params.table.AttitudeParams`):

1. Attitude (P on the canonical error quaternion, tilt prioritized over yaw):
   ``qd_red = Quat(e_z, e_z_d) * q`` is the reduced target (the current attitude tilted so its
   body z axis meets the target's, yaw unchanged); the yaw left over, ``q_mix = qd_red^-1 qd``,
   is mixed back in scaled by ``MC_YAW_WEIGHT``:
   ``qd' = qd_red * (cos(w acos(q_mix.w)), 0, 0, sin(w asin(q_mix.z)))``. The error
   ``qe = q^-1 qd'`` gives ``e = 2 * canonical(qe).xyz`` and the body-rate setpoint
   ``w_sp = K .* e`` with ``K = (MC_ROLL_P, MC_PITCH_P, MC_YAW_P / MC_YAW_WEIGHT)`` (PX4
   divides the yaw gain by the weight to compensate it), plus the feed-forward rate, each axis
   clamped to ``MC_ROLLRATE_MAX``/``MC_PITCHRATE_MAX``/``MC_YAWRATE_MAX``.
2. Rates (PID, D on the measurement):
   ``u = P .* (w_sp - w) + I_state - D .* w_dot_filtered``, in PX4's normalized torque; the
   integrator adds ``f * I * e * dt`` with PX4's ``f = max(0, 1 - (e / 400 deg/s)^2)``, stops
   growing in the direction of a saturated axis (PX4's control-allocator saturation flags), and
   is clamped to ``MC_RR_INT_LIM``/``MC_PR_INT_LIM``/``MC_YR_INT_LIM``. ``w_dot`` is the
   differentiated gyro through PX4's 2nd-order Butterworth low pass at ``IMU_DGYRO_CUTOFF``.
3. Scaling: PX4's normalized torque 1 is the full torque the mixer can give about that axis.
   Here that is the largest torque about each body axis with the collective at hover, from the
   airframe estimates (``accel_capacity(params, e_i) * J_ii``), so
   ``torque_nm = u .* tau_max``. The gains are therefore the same numbers on any airframe, as in
   PX4, and the loop bandwidth scales with the airframe's authority. No gyroscopic term is added
   (PX4 adds none).

Frames: quaternions body->world (NED/FRD), rates and torques body FRD; SI units.
"""

from __future__ import annotations

import math

from fc.control.slerp import AttitudeOutput, accel_capacity
from fc.params.table import AttitudeParams
from geometry import quaternion as qm
from geometry.quaternion import Quat, Vec3, canonical

__all__ = ["Px4AttitudeController", "max_axis_torques"]

_ZERO3: Vec3 = (0.0, 0.0, 0.0)
_I_FACTOR_RATE = math.radians(400.0)  # PX4: the I gain fades to 0 at a 400 deg/s rate error


def max_axis_torques(params: AttitudeParams) -> Vec3:
    """Normalized torque 1 per body axis, N*m: the largest torque about x, y, z with the
    collective at hover (airframe estimates of ``params``)."""
    return (
        accel_capacity(params, (1.0, 0.0, 0.0)) * params.ixx,
        accel_capacity(params, (0.0, 1.0, 0.0)) * params.iyy,
        accel_capacity(params, (0.0, 0.0, 1.0)) * params.izz,
    )


def _dcm_z(q: Quat) -> Vec3:
    """Third column of R(q): the body z axis in the world frame."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def _quat_between(src: Vec3, dst: Vec3, eps: float = 1e-5) -> Quat:
    """PX4 matrix::Quaternion(src, dst): shortest rotation taking ``src`` to ``dst``."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    d = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < eps and d < 0.0:
        # opposite vectors: rotate by 180 deg about an axis orthogonal to src
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            o = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            o = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cx = src[1] * o[2] - src[2] * o[1]
        cy = src[2] * o[0] - src[0] * o[2]
        cz = src[0] * o[1] - src[1] * o[0]
        w = 0.0
    else:
        n2 = (src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2)
        w = d + math.sqrt(n2)
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return (w / n, cx / n, cy / n, cz / n)


class _LowPass2p:
    """PX4's ``math::LowPassFilter2p`` (2nd-order Butterworth, direct form II), per axis;
    coefficients recomputed when ``dt`` changes."""

    def __init__(self, cutoff_hz: float) -> None:
        self.cutoff = cutoff_hz
        self._dt = -1.0
        self._b0 = 1.0
        self._b1 = self._b2 = self._a1 = self._a2 = 0.0
        self._d1 = [0.0, 0.0, 0.0]
        self._d2 = [0.0, 0.0, 0.0]
        self._primed = False

    def reset(self) -> None:
        self._d1 = [0.0, 0.0, 0.0]
        self._d2 = [0.0, 0.0, 0.0]
        self._primed = False

    def _coefficients(self, dt: float) -> None:
        self._dt = dt
        fs = 1.0 / dt
        if self.cutoff <= 0.0 or self.cutoff >= 0.5 * fs:
            self._b0, self._b1, self._b2, self._a1, self._a2 = 1.0, 0.0, 0.0, 0.0, 0.0
            return
        ohm = math.tan(math.pi * self.cutoff / fs)
        c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
        self._b0 = ohm * ohm / c
        self._b1 = 2.0 * self._b0
        self._b2 = self._b0
        self._a1 = 2.0 * (ohm * ohm - 1.0) / c
        self._a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c

    def apply(self, x: Vec3, dt: float) -> Vec3:
        if dt != self._dt:
            self._coefficients(dt)
        b0, b1, b2, a1, a2 = self._b0, self._b1, self._b2, self._a1, self._a2
        if not self._primed:
            # start at steady state on the first sample (PX4's reset(sample))
            k = 1.0 + a1 + a2
            for i in range(3):
                self._d1[i] = self._d2[i] = x[i] / k if k != 0.0 else 0.0
            self._primed = True
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            d0 = x[i] - self._d1[i] * a1 - self._d2[i] * a2
            out[i] = d0 * b0 + self._d1[i] * b1 + self._d2[i] * b2
            self._d2[i] = self._d1[i]
            self._d1[i] = d0
        return (out[0], out[1], out[2])


class Px4AttitudeController:
    """PX4-style attitude P + rate PID cascade; see the module docstring.

    Same interface as :class:`fc.control.slerp.SlerpAttitudeController`: :meth:`update`,
    :meth:`reset`, :meth:`set_saturated`, :attr:`integral_torque`. State: the rate integrator,
    the previous gyro sample and the D-term filter (all cleared by :meth:`reset`).
    """

    def __init__(self, params: AttitudeParams) -> None:
        self.params = params
        p = params
        yaw_w = min(max(p.px4_yaw_weight, 0.0), 1.0)
        yaw_p = p.px4_yaw_p / yaw_w if yaw_w > 1e-4 else p.px4_yaw_p
        self._yaw_w = yaw_w
        self._k_att = (p.px4_roll_p, p.px4_pitch_p, yaw_p)
        self._rate_lim = (
            math.radians(p.px4_rollrate_max_dps),
            math.radians(p.px4_pitchrate_max_dps),
            math.radians(p.px4_yawrate_max_dps),
        )
        self._kp = (p.px4_rollrate_p, p.px4_pitchrate_p, p.px4_yawrate_p)
        self._ki = (p.px4_rollrate_i, p.px4_pitchrate_i, p.px4_yawrate_i)
        self._kd = (p.px4_rollrate_d, p.px4_pitchrate_d, p.px4_yawrate_d)
        self._int_lim = (p.px4_rr_int_lim, p.px4_pr_int_lim, p.px4_yr_int_lim)
        self.torque_scale: Vec3 = max_axis_torques(p)
        self._lpf = _LowPass2p(p.px4_dgyro_cutoff_hz)
        self._int = [0.0, 0.0, 0.0]
        self._w_prev: Vec3 | None = None
        self._sat_pos = [False, False, False]
        self._sat_neg = [False, False, False]
        self._last_torque: Vec3 = _ZERO3

    def reset(self) -> None:
        """Clear the integrator, the D-term history and the saturation flags."""
        self._int = [0.0, 0.0, 0.0]
        self._w_prev = None
        self._lpf.reset()
        self._sat_pos = [False, False, False]
        self._sat_neg = [False, False, False]
        self._last_torque = _ZERO3

    def set_saturated(self, saturated: bool, achieved_torque: Vec3 | None = None) -> None:
        """Report the mixer's result for the last demand. With ``achieved_torque`` (N*m, the
        mixer's ``torque``) each axis whose demand was cut is flagged in the direction it was
        cut (PX4's positive/negative saturation flags); without it, a saturated mix flags every
        axis in the direction of its demand. The integrator then stops growing that way."""
        for i in range(3):
            demand = self._last_torque[i]
            if not saturated:
                self._sat_pos[i] = self._sat_neg[i] = False
            elif achieved_torque is not None:
                tol = 1e-6 * max(self.torque_scale[i], 1e-12)
                cut = demand - achieved_torque[i]
                self._sat_pos[i] = cut > tol
                self._sat_neg[i] = cut < -tol
            else:
                self._sat_pos[i] = demand > 0.0
                self._sat_neg[i] = demand < 0.0

    @property
    def integral_torque(self) -> Vec3:
        """Current integral term as a body torque, N*m."""
        s = self.torque_scale
        return (self._int[0] * s[0], self._int[1] * s[1], self._int[2] * s[2])

    def rate_setpoint(self, q: Quat, q_target: Quat, w_ff: Vec3 = _ZERO3) -> Vec3:
        """PX4's AttitudeControl::update: body-rate setpoint (rad/s) for unit ``q`` and
        ``q_target`` (body->world), feed-forward ``w_ff`` (body rad/s) added before the limits."""
        qd = q_target
        e_z = _dcm_z(q)
        e_z_d = _dcm_z(qd)
        qd_red = _quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            # thrust axes exactly opposite: full attitude control already gives the right yaw
            qd_red = qd
        else:
            qd_red = qm.mul(qd_red, q)
        inv_red = (qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3])
        q_mix = canonical(qm.mul(inv_red, qd))
        mw = min(max(q_mix[0], -1.0), 1.0)
        mz = min(max(q_mix[3], -1.0), 1.0)
        yw = self._yaw_w
        qd = qm.mul(qd_red, (math.cos(yw * math.acos(mw)), 0.0, 0.0, math.sin(yw * math.asin(mz))))
        qe = canonical(qm.mul((q[0], -q[1], -q[2], -q[3]), qd))
        k = self._k_att
        lim = self._rate_lim
        out = []
        for i in range(3):
            r = 2.0 * qe[i + 1] * k[i] + w_ff[i]
            out.append(min(max(r, -lim[i]), lim[i]))
        return (out[0], out[1], out[2])

    def update(
        self,
        q: Quat,
        w_body: Vec3,
        q_target: Quat,
        dt: float,
        w_ff: Vec3 = _ZERO3,
    ) -> AttitudeOutput:
        """One step of the cascade (attitude P, then rate PID).

        Args:
            q: current attitude (body->world; either sign; normalized here).
            w_body: body rates, rad/s, FRD.
            q_target: target attitude (either sign; normalized here).
            dt: time since the last update, s (>= 0; the caller clamps it). Used by the
                integrator and the D term (``dt == 0``: neither moves).
            w_ff: feed-forward body rate, rad/s, added to the rate setpoint before the limits.

        Raises:
            ValueError: if a quaternion is zero or not finite, or ``dt`` is negative/not finite.
        """
        qw, qx, qy, qz = q
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not 1e-12 < n < math.inf:
            raise ValueError(f"attitude quaternion is zero or not finite: {q}")
        q = (qw / n, qx / n, qy / n, qz / n)
        tw, tx, ty, tz = q_target
        nt = math.sqrt(tw * tw + tx * tx + ty * ty + tz * tz)
        if not 1e-12 < nt < math.inf:
            raise ValueError(f"target quaternion is zero or not finite: {q_target}")
        qt = (tw / nt, tx / nt, ty / nt, tz / nt)
        if not 0.0 <= dt < math.inf:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")

        w_sp = self.rate_setpoint(q, qt, w_ff)

        # D on the measurement: differentiated gyro through the low pass
        w = w_body
        if self._w_prev is None or dt <= 0.0:
            acc = self._lpf.apply(_ZERO3, dt) if dt > 0.0 else _ZERO3
        else:
            wp = self._w_prev
            acc = self._lpf.apply(
                ((w[0] - wp[0]) / dt, (w[1] - wp[1]) / dt, (w[2] - wp[2]) / dt), dt
            )
        if dt > 0.0 or self._w_prev is None:
            self._w_prev = (w[0], w[1], w[2])

        u = [0.0, 0.0, 0.0]
        for i in range(3):
            e = w_sp[i] - w[i]
            u[i] = self._kp[i] * e + self._int[i] - self._kd[i] * acc[i]
            # integrator (after the output, as PX4), with PX4's anti-windup
            if dt > 0.0 and self._ki[i] > 0.0:
                if self._sat_pos[i]:
                    e = min(e, 0.0)
                if self._sat_neg[i]:
                    e = max(e, 0.0)
                f = e / _I_FACTOR_RATE
                f = max(0.0, 1.0 - f * f)
                v = self._int[i] + f * self._ki[i] * e * dt
                if math.isfinite(v):
                    lim = self._int_lim[i]
                    self._int[i] = min(max(v, -lim), lim)
        s = self.torque_scale
        torque: Vec3 = (u[0] * s[0], u[1] * s[1], u[2] * s[2])
        self._last_torque = torque
        return _diagnostics(q, w, qt, torque, w_sp)


def _diagnostics(q: Quat, w: Vec3, qt: Quat, torque: Vec3, w_sp: Vec3) -> AttitudeOutput:
    """The SLERP law's diagnostic fields for this step (difference, eigen-axis, the seed's
    split of ``q_dot``), computed the same way, so logs of both controllers compare."""
    qw, qx, qy, qz = q
    d = canonical(qm.mul(qt, (qw, -qx, -qy, -qz)))
    s = math.sqrt(d[1] * d[1] + d[2] * d[2] + d[3] * d[3])
    if s > 1e-15:
        phi = 2.0 * math.atan2(s, d[0])
        v = (d[1] / s, d[2] / s, d[3] / s)
        vb4 = qm.mul(qm.mul((qw, -qx, -qy, -qz), (0.0, *v)), q)
        b = (vb4[1], vb4[2], vb4[3])
    else:
        phi = 0.0
        v = b = _ZERO3
    wx, wy, wz = w
    qd = (
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx - qz * wy + qy * wz),
        0.5 * (qz * wx + qw * wy - qx * wz),
        0.5 * (-qy * wx + qx * wy + qw * wz),
    )
    qs = qm.mul(q, (0.0, *b))
    k = sum(a * c for a, c in zip(qd, qs, strict=True))
    qpar = (k * qs[0], k * qs[1], k * qs[2], k * qs[3])
    qperp = (qd[0] - qpar[0], qd[1] - qpar[1], qd[2] - qpar[2], qd[3] - qpar[3])
    return AttitudeOutput(torque, phi, v, b, qd, qpar, qperp, w_sp)
