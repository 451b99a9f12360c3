"""PX4 v1.16.1's ``RateControl`` (``src/lib/rate_control/``), pure: body-rate PID with D on the
measured angular acceleration, feed-forward on the rate setpoint, and PX4's anti-windup.

``torque = P .* e + I_state - D .* w_dot + FF .* w_sp`` with ``e = w_sp - w`` (rad/s), output in
PX4's normalized torque (the allocator's units). The gains are ``MC_*RATE_K`` times
``MC_*RATE_P/I/D`` (PX4's ideal-to-parallel form; ``K`` = 1 by default). After the output the
integrator adds ``f * I * e * dt`` with ``f = max(0, 1 - (e / 400 deg/s)^2)``; an axis flagged
saturated in a direction by the allocator integrates only errors of the other sign; the state
is clamped to ``MC_*R_INT_LIM`` and a non-finite result is dropped. Nothing is integrated while
landed.
"""

from __future__ import annotations

import math

from fc.params.table import AttitudeParams
from geometry.quaternion import Vec3

__all__ = ["RateControl"]

_I_FACTOR_RATE = math.radians(400.0)  # PX4: the I gain fades to 0 at a 400 deg/s rate error


class RateControl:
    """PX4's ``RateControl``; see the module docstring. State: the integrator and the
    allocator's saturation flags."""

    def __init__(self, params: AttitudeParams) -> None:
        p = params
        k = (p.px4_rollrate_k, p.px4_pitchrate_k, p.px4_yawrate_k)
        self.gain_p = _emul(k, (p.px4_rollrate_p, p.px4_pitchrate_p, p.px4_yawrate_p))
        self.gain_i = _emul(k, (p.px4_rollrate_i, p.px4_pitchrate_i, p.px4_yawrate_i))
        self.gain_d = _emul(k, (p.px4_rollrate_d, p.px4_pitchrate_d, p.px4_yawrate_d))
        self.gain_ff = (p.px4_rollrate_ff, p.px4_pitchrate_ff, p.px4_yawrate_ff)
        self.lim_int = (p.px4_rr_int_lim, p.px4_pr_int_lim, p.px4_yr_int_lim)
        self.integral = [0.0, 0.0, 0.0]
        self.sat_pos = [False, False, False]
        self.sat_neg = [False, False, False]

    def reset_integral(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def set_saturation_status(self, positive: tuple[bool, bool, bool],
                              negative: tuple[bool, bool, bool]) -> None:
        """PX4's ``setSaturationStatus`` (from the allocator's unallocated torque)."""
        self.sat_pos = list(positive)
        self.sat_neg = list(negative)

    def update(self, rate: Vec3, rate_sp: Vec3, angular_accel: Vec3, dt: float,
               landed: bool = False) -> Vec3:
        """Normalized torque for the measured ``rate`` and ``rate_sp`` (rad/s, body FRD) and the
        filtered ``angular_accel`` (rad/s^2); ``dt`` s for the integrator."""
        gp, gi, gd, gf = self.gain_p, self.gain_i, self.gain_d, self.gain_ff
        integ = self.integral
        e = (rate_sp[0] - rate[0], rate_sp[1] - rate[1], rate_sp[2] - rate[2])
        torque = (
            gp[0] * e[0] + integ[0] - gd[0] * angular_accel[0] + gf[0] * rate_sp[0],
            gp[1] * e[1] + integ[1] - gd[1] * angular_accel[1] + gf[1] * rate_sp[1],
            gp[2] * e[2] + integ[2] - gd[2] * angular_accel[2] + gf[2] * rate_sp[2],
        )
        if not landed:
            for i in range(3):
                ei = e[i]
                if self.sat_pos[i]:
                    ei = min(ei, 0.0)
                if self.sat_neg[i]:
                    ei = max(ei, 0.0)
                f = ei / _I_FACTOR_RATE
                f = max(0.0, 1.0 - f * f)
                v = integ[i] + f * gi[i] * ei * dt
                if math.isfinite(v):
                    lim = self.lim_int[i]
                    integ[i] = min(max(v, -lim), lim)
        return torque


def _emul(a: Vec3, b: Vec3) -> Vec3:
    return (a[0] * b[0], a[1] * b[1], a[2] * b[2])
