"""Vertical control: an altitude setpoint (or a climb rate) to a collective thrust.

The cascade of PX4's multicopter position controller, vertical axis only
(``PositionControl::_positionControl`` / ``_velocityControl``): a P loop on altitude
(``MPC_Z_P``) gives a climb rate, limited to ``MPC_Z_VEL_MAX_UP`` / ``_DN``; a PI loop on the
climb rate (``MPC_Z_VEL_P_ACC``, ``MPC_Z_VEL_I_ACC``) gives a vertical acceleration; the
collective is the hover thrust scaled by ``1 + a / g`` and divided by the cosine of the tilt
(the attitude loop owns the tilt), limited to ``[MPC_THR_MIN, 1]``. The integrator freezes
while the thrust is limited (anti-windup), as PX4's does.

Pure: no clock, no socket. Units: m, m/s (climb rate positive up), fractions of the vehicle's
maximum total thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY = 9.80665  # m/s^2


@dataclass(frozen=True)
class AltitudeGains:
    """The PX4 parameters of the vertical loop (defaults: PX4 v1.16.1's)."""

    z_p: float = 1.0  # MPC_Z_P, 1/s
    vel_p: float = 4.0  # MPC_Z_VEL_P_ACC, 1/s
    vel_i: float = 2.0  # MPC_Z_VEL_I_ACC, 1/s^2
    vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP, m/s
    vel_max_dn: float = 1.5  # MPC_Z_VEL_MAX_DN, m/s
    thr_min: float = 0.12  # MPC_THR_MIN, fraction
    tilt_cap_cos: float = 0.5  # cos of MPC_THR_TILT: the tilt compensation's cap


@dataclass(frozen=True)
class VerticalOutput:
    """One step of the vertical loop."""

    thrust: float  # collective, fraction of max total thrust
    climb_rate_sp: float  # m/s up, what the velocity loop was asked for
    saturated: bool  # the thrust was limited


class AltitudeController:
    """Altitude hold and climb-rate control (PX4's vertical cascade).

    Args:
        gains: loop gains and limits.
        hover: collective that hovers the vehicle level, fraction (the model's estimate; the
            integrator takes up its error).
    """

    def __init__(self, gains: AltitudeGains, hover: float) -> None:
        self.gains = gains
        self.hover = hover
        self.integral = 0.0  # m/s^2, vertical acceleration the integrator adds

    def reset(self) -> None:
        self.integral = 0.0

    def update(
        self,
        altitude_sp: float | None,
        climb_rate_ff: float,
        altitude: float,
        climb_rate: float,
        cos_tilt: float,
        dt: float,
    ) -> VerticalOutput:
        """One step.

        Args:
            altitude_sp: altitude to hold, m (None: no altitude loop, follow ``climb_rate_ff``).
            climb_rate_ff: climb rate added to the altitude loop's output, m/s up.
            altitude: measured altitude, m (any datum, the setpoint's).
            climb_rate: measured climb rate, m/s up.
            cos_tilt: cosine of the body's tilt (R[2][2]).
            dt: s since the last step.
        """
        g = self.gains
        vz_sp = climb_rate_ff
        if altitude_sp is not None:
            vz_sp += g.z_p * (altitude_sp - altitude)
        vz_sp = min(g.vel_max_up, max(-g.vel_max_dn, vz_sp))
        err = vz_sp - climb_rate
        acc = g.vel_p * err + self.integral
        thrust = self.hover * (1.0 + acc / GRAVITY) / max(cos_tilt, g.tilt_cap_cos)
        lo, hi = g.thr_min, 1.0
        saturated = not lo <= thrust <= hi
        thrust = min(hi, max(lo, thrust))
        # anti-windup: integrate only while not limited, or when the error pulls back inside
        if not saturated or (thrust >= hi and err < 0.0) or (thrust <= lo and err > 0.0):
            self.integral += g.vel_i * err * dt
            # the integrator alone never asks for more than the thrust range holds
            self.integral = min(GRAVITY * (1.0 / self.hover - 1.0),
                                max(-GRAVITY, self.integral))
        return VerticalOutput(thrust, vz_sp, saturated)


def stick_climb_rate(z: float, deadzone: float, vel_max_up: float, vel_max_dn: float) -> float:
    """ALTCTL's thrust stick to a climb rate, m/s up.

    ``z`` is MANUAL_CONTROL's thrust axis scaled to [0, 1] (0.5 centred). As PX4's
    ``FlightTaskManualAltitude``: centred to [-1, 1], a dead zone of ``MPC_HOLD_DZ`` around the
    centre (rescaled so the output is continuous), then up to ``MPC_Z_VEL_MAX_UP`` above and
    ``MPC_Z_VEL_MAX_DN`` below the centre.
    """
    s = max(-1.0, min(1.0, 2.0 * z - 1.0))
    if abs(s) <= deadzone:
        return 0.0
    s = math.copysign((abs(s) - deadzone) / (1.0 - deadzone), s) if deadzone < 1.0 else 0.0
    return s * (vel_max_up if s > 0.0 else vel_max_dn)
