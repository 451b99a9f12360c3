"""Quad-X mixer: collective thrust and body torques to four normalized motor commands (pure).

Motor order and sense are PX4's quad X: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW (positions from :class:`fc.params.AttitudeParams`, body FRD, m).

Stated motor model, inverted here: rotor thrust ``T = k_f * omega^2`` (N) along body ``-z``;
``omega = omega_idle + (omega_max - omega_idle) * u`` for the command ``u`` in [0, 1]; reaction
torque ``+k_m * T`` about body ``+z`` for a CCW rotor and ``-k_m * T`` for a CW one. A rotor at
``(x, y)`` gives ``tau_x = -y * T`` and ``tau_y = x * T``.

Collective thrust is a fraction of the maximum total thrust ``4 * k_f * omega_max^2``.

Saturation (``MIX_SAT_MODE``): roll and pitch torque are always kept first (scaled down only
when no thrust level can hold them). The remaining trade is set by two bits:

- bit 0 clear: thrust is only ever *reduced* from the request (to make room at the top);
  bit 0 set: thrust may also be *raised* (to make room at the bottom, "airmode").
- bit 1 clear: yaw is given up before thrust (thrust fixed after roll/pitch, yaw scaled to fit);
  bit 1 set: thrust is moved (within bit 0's rule) to keep yaw before yaw is scaled.

``MIX_SAT_MODE = 0`` is PX4's default: keep roll/pitch, give up yaw first, only reduce thrust.
Every reduction is exact along its own axis: scaling roll/pitch keeps their ratio, shifting
thrust uses the zero-torque thrust direction, so what is kept is delivered undistorted. Each
stage is decided with the lower-priority demands absent, and later stages fit into what is
left without changing earlier decisions (as PX4 does); nothing is given up when the request
is feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fc.params import ROTOR_SPIN, AttitudeParams, ParamError, max_total_thrust
from fc.quaternion import Vec3

__all__ = ["Mixer", "MixerOutput", "allocation_inverse"]

Motors = tuple[float, float, float, float]
Col4 = tuple[float, float, float, float]


@dataclass(frozen=True)
class MixerOutput:
    """Result of one mix.

    ``motors``: normalized commands in [0, 1], PX4 order. ``thrust``: achieved collective,
    fraction of max total thrust. ``torque``: achieved body torque, N*m, FRD. ``saturated``:
    anything differs from the request; ``yaw_reduced``: yaw torque scaled down;
    ``thrust_reduced``: collective below the request; ``roll_pitch_reduced``: roll/pitch torque
    scaled down (no thrust level could hold them); ``thrust_raised``: collective above the
    request (idle floor, or airmode).
    """

    motors: Motors
    thrust: float
    torque: Vec3
    saturated: bool
    yaw_reduced: bool
    thrust_reduced: bool
    roll_pitch_reduced: bool = False
    thrust_raised: bool = False


def allocation_matrix(p: AttitudeParams) -> tuple[Col4, Col4, Col4, Col4]:
    """Rows ``(sum T, tau_x, tau_y, tau_z)`` as linear maps of the rotor thrusts ``T_i`` (N)."""
    pos = p.rotor_positions
    return (
        (1.0, 1.0, 1.0, 1.0),
        tuple(-y for _, y in pos),  # type: ignore[return-value]
        tuple(x for x, _ in pos),
        tuple(s * p.k_m for s in ROTOR_SPIN),
    )


def allocation_inverse(p: AttitudeParams) -> tuple[Col4, Col4, Col4, Col4]:
    """Columns ``(c_thrust, c_x, c_y, c_z)``: rotor thrusts ``T = c_thrust*S + c_x*tau_x +
    c_y*tau_y + c_z*tau_z`` give total thrust ``S`` (N) and torque ``tau`` (N*m) exactly.

    Raises:
        ParamError: if the geometry is singular.
    """
    a = [list(r) + [1.0 if i == j else 0.0 for j in range(4)]
         for i, r in enumerate(allocation_matrix(p))]
    for c in range(4):  # Gauss-Jordan with partial pivoting, once per parameter set
        piv = max(range(c, 4), key=lambda r: abs(a[r][c]))
        if abs(a[piv][c]) < 1e-12:
            raise ParamError("rotor geometry is singular (no independent torques)")
        a[c], a[piv] = a[piv], a[c]
        f = a[c][c]
        a[c] = [v / f for v in a[c]]
        for r in range(4):
            if r != c and a[r][c] != 0.0:
                g = a[r][c]
                a[r] = [v - g * w for v, w in zip(a[r], a[c], strict=True)]
    inv = [row[4:] for row in a]  # inv[i][j]: rotor i, output j
    cols = tuple(tuple(inv[i][j] for i in range(4)) for j in range(4))
    return cols  # type: ignore[return-value]


class Mixer:
    """Quad-X mixer with prioritized desaturation; see the module docstring.

    ``mix`` is pure (no state between calls) and runs on plain floats.
    """

    def __init__(self, params: AttitudeParams) -> None:
        self.params = params
        c0, cx, cy, cz = allocation_inverse(params)
        if min(c0) <= 0.0:
            raise ParamError("rotor geometry: some rotor must push less to raise thrust")
        self._c0, self._cx, self._cy, self._cz = c0, cx, cy, cz
        self._rows = allocation_matrix(params)
        self._k_f = params.k_f
        self._t_min = params.k_f * params.omega_idle**2
        self._t_max = params.k_f * params.omega_max**2
        self._s_full = max_total_thrust(params)
        self._w_idle = params.omega_idle
        self._w_span = params.omega_max - params.omega_idle
        self._lo = tuple(self._t_min / c for c in c0)  # per-rotor bounds in units of S
        self._hi = tuple(self._t_max / c for c in c0)
        self._s_min0 = max(self._lo)  # pure-thrust range (zero torque)
        self._s_max0 = min(self._hi)
        self._may_rise = bool(params.mixer_sat_mode & 1)
        self._thrust_before_yaw = bool(params.mixer_sat_mode & 2)
        self._eps = 1e-9 * self._t_max

    @property
    def rotor_thrust_limits(self) -> tuple[float, float]:
        """``(T_min, T_max)`` per rotor, N (at command 0 and 1)."""
        return self._t_min, self._t_max

    def mix(self, thrust: float, torque: Vec3) -> MixerOutput:
        """Mix a collective (fraction of max total thrust, clipped to [0, 1]) and a body
        torque (N*m, FRD) into motor commands.

        Raises:
            ValueError: if thrust or a torque component is NaN or infinite.
        """
        tx, ty, tz = torque
        if not (math.isfinite(thrust) and math.isfinite(tx + ty + tz)):
            raise ValueError(f"mixer input not finite: thrust={thrust}, torque={torque}")
        if thrust < 0.0:
            thrust = 0.0
        elif thrust > 1.0:
            thrust = 1.0
        s_req = thrust * self._s_full
        c0, cx, cy, cz = self._c0, self._cx, self._cy, self._cz
        t1 = c0[0] * s_req + cx[0] * tx + cy[0] * ty + cz[0] * tz
        t2 = c0[1] * s_req + cx[1] * tx + cy[1] * ty + cz[1] * tz
        t3 = c0[2] * s_req + cx[2] * tx + cy[2] * ty + cz[2] * tz
        t4 = c0[3] * s_req + cx[3] * tx + cy[3] * ty + cz[3] * tz
        lo, hi = self._t_min, self._t_max
        if (
            lo <= t1 <= hi and lo <= t2 <= hi and lo <= t3 <= hi and lo <= t4 <= hi
        ):  # fast path: nothing saturates
            k_f, w0, span = self._k_f, self._w_idle, self._w_span
            return MixerOutput(
                (
                    (math.sqrt(t1 / k_f) - w0) / span,
                    (math.sqrt(t2 / k_f) - w0) / span,
                    (math.sqrt(t3 / k_f) - w0) / span,
                    (math.sqrt(t4 / k_f) - w0) / span,
                ),
                thrust,
                (tx, ty, tz),
                False,
                False,
                False,
            )
        return self._mix_saturated(s_req, tx, ty, tz)

    # ---------------------------------------------------------------- saturation handling
    def _mix_saturated(self, s_req: float, tx: float, ty: float, tz: float) -> MixerOutput:
        c0 = self._c0
        # Work in units of S: rotor i is feasible iff lo_i <= S + base_i + g*d_i <= hi_i.
        rho = [(self._cx[i] * tx + self._cy[i] * ty) / c0[i] for i in range(4)]
        zeta = [self._cz[i] * tz / c0[i] for i in range(4)]
        s_cap = min(max(s_req, self._s_min0), self._s_max0)
        upper = None if self._may_rise else s_cap

        zero = [0.0, 0.0, 0.0, 0.0]
        g_rp = self._max_gain_free(zero, rho, upper)
        base = [g_rp * r for r in rho]
        s1 = self._closest_s(base, s_cap, upper)
        if self._thrust_before_yaw:
            g_y = self._max_gain_free(base, zeta, upper)
            base = [b + g_y * z for b, z in zip(base, zeta, strict=True)]
            s = self._closest_s(base, s_cap, upper)
        else:
            g_y = self._max_gain_fixed(base, zeta, s1)
            base = [b + g_y * z for b, z in zip(base, zeta, strict=True)]
            s = s1

        lo, hi, k_f, w0, span = self._t_min, self._t_max, self._k_f, self._w_idle, self._w_span
        t = [min(max(c0[i] * (s + base[i]), lo), hi) for i in range(4)]
        motors = tuple(min(max((math.sqrt(ti / k_f) - w0) / span, 0.0), 1.0) for ti in t)
        rows = self._rows
        total = sum(t)
        achieved = tuple(sum(r[i] * t[i] for i in range(4)) for r in rows[1:])
        eps = self._eps
        thrust_reduced = s < s_req - eps
        thrust_raised = s > s_req + eps
        yaw_reduced = g_y < 1.0 - 1e-12 and tz != 0.0
        rp_reduced = g_rp < 1.0 - 1e-12 and (tx != 0.0 or ty != 0.0)
        return MixerOutput(
            motors,  # type: ignore[arg-type]
            total / self._s_full,
            achieved,  # type: ignore[arg-type]
            thrust_reduced or thrust_raised or yaw_reduced or rp_reduced,
            yaw_reduced,
            thrust_reduced,
            rp_reduced,
            thrust_raised,
        )

    def _max_gain_fixed(self, base: list[float], d: list[float], s: float) -> float:
        """Largest g in [0, 1] with every rotor in range at thrust ``s`` fixed."""
        g = 1.0
        for i in range(4):
            di = d[i]
            if di > 0.0:
                g = min(g, (self._hi[i] - s - base[i]) / di)
            elif di < 0.0:
                g = min(g, (self._lo[i] - s - base[i]) / di)
        return max(g, 0.0)

    def _max_gain_free(self, base: list[float], d: list[float], upper: float | None) -> float:
        """Largest g in [0, 1] for which some thrust S (<= ``upper`` if given) keeps every
        rotor in range (a 2-variable LP solved exactly over the rotor pairs)."""
        lo, hi = self._lo, self._hi
        g = 1.0
        for i in range(4):
            for j in range(4):
                # need lo_i - b_i - g d_i <= hi_j - b_j - g d_j
                dd = d[j] - d[i]
                if dd > 0.0:
                    g = min(g, (hi[j] - base[j] - lo[i] + base[i]) / dd)
            if upper is not None and d[i] < 0.0:
                # need lo_i - b_i - g d_i <= upper
                g = min(g, (upper - lo[i] + base[i]) / -d[i])
        return max(g, 0.0)

    def _closest_s(self, base: list[float], s_cap: float, upper: float | None) -> float:
        """Thrust closest to ``s_cap`` that keeps every rotor in range (within ``upper``)."""
        s_lo = max(self._lo[i] - base[i] for i in range(4))
        s_hi = min(self._hi[i] - base[i] for i in range(4))
        if upper is not None:
            s_hi = min(s_hi, upper)
        s = min(max(s_cap, s_lo), s_hi)
        return s
