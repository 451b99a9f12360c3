"""Quad-X mixer: collective thrust and body torques to four normalized motor commands (pure).

Motor order and sense are PX4's quad X: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW (positions from :class:`fc.params.table.AttitudeParams`, body FRD, m).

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

from fc.params.table import ROTOR_SPIN, AttitudeParams, ParamError, max_total_thrust
from geometry.quaternion import Vec3

__all__ = ["Mixer", "MixerOutput", "allocation_inverse"]

Motors = tuple[float, float, float, float]
Col4 = tuple[float, float, float, float]


# A rotor thrust this close to its limit (N) counts as within it: round-off, not saturation.
FEASIBLE_TOL_N = 1e-9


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


_new = object.__new__
_set = object.__setattr__
_sqrt = math.sqrt


def _fast_output(
    motors: Motors,
    thrust: float,
    torque: Vec3,
    saturated: bool,
    yaw_reduced: bool,
    thrust_reduced: bool,
    roll_pitch_reduced: bool = False,
    thrust_raised: bool = False,
) -> MixerOutput:
    """``MixerOutput(...)`` built without the frozen dataclass's per-field
    ``object.__setattr__`` calls (half the cost on the hot path); identical result."""
    out = _new(MixerOutput)
    _set(
        out,
        "__dict__",
        {
            "motors": motors,
            "thrust": thrust,
            "torque": torque,
            "saturated": saturated,
            "yaw_reduced": yaw_reduced,
            "thrust_reduced": thrust_reduced,
            "roll_pitch_reduced": roll_pitch_reduced,
            "thrust_raised": thrust_raised,
        },
    )
    return out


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
    a = [
        list(r) + [1.0 if i == j else 0.0 for j in range(4)]
        for i, r in enumerate(allocation_matrix(p))
    ]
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
        self._lo: Col4 = tuple(self._t_min / c for c in c0)  # type: ignore[assignment]
        self._hi: Col4 = tuple(self._t_max / c for c in c0)  # type: ignore[assignment]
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
        lo_tol, hi_tol = lo - FEASIBLE_TOL_N, hi + FEASIBLE_TOL_N
        if (
            lo_tol <= t1 <= hi_tol
            and lo_tol <= t2 <= hi_tol
            and lo_tol <= t3 <= hi_tol
            and lo_tol <= t4 <= hi_tol
        ):  # fast path: nothing saturates (beyond round-off, which is clipped)
            # min(max(t, lo), hi) without the two builtin calls (the same value)
            t1 = lo if t1 < lo else (hi if t1 > hi else t1)
            t2 = lo if t2 < lo else (hi if t2 > hi else t2)
            t3 = lo if t3 < lo else (hi if t3 > hi else t3)
            t4 = lo if t4 < lo else (hi if t4 > hi else t4)
            k_f, w0, span = self._k_f, self._w_idle, self._w_span
            return _fast_output(
                (
                    (_sqrt(t1 / k_f) - w0) / span,
                    (_sqrt(t2 / k_f) - w0) / span,
                    (_sqrt(t3 / k_f) - w0) / span,
                    (_sqrt(t4 / k_f) - w0) / span,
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
        c0, cx, cy, cz = self._c0, self._cx, self._cy, self._cz
        # Work in units of S: rotor i is feasible iff lo_i <= S + base_i + g*d_i <= hi_i.
        rho = (
            (cx[0] * tx + cy[0] * ty) / c0[0],
            (cx[1] * tx + cy[1] * ty) / c0[1],
            (cx[2] * tx + cy[2] * ty) / c0[2],
            (cx[3] * tx + cy[3] * ty) / c0[3],
        )
        zeta = (cz[0] * tz / c0[0], cz[1] * tz / c0[1], cz[2] * tz / c0[2], cz[3] * tz / c0[3])
        s_cap = min(max(s_req, self._s_min0), self._s_max0)
        upper = _INF if self._may_rise else s_cap

        g_rp = _max_gain_free(self._lo, self._hi, _ZERO4, rho, upper)
        base = (g_rp * rho[0], g_rp * rho[1], g_rp * rho[2], g_rp * rho[3])
        s1 = _closest_s(self._lo, self._hi, base, s_cap, upper)
        if self._thrust_before_yaw:
            g_y = _max_gain_free(self._lo, self._hi, base, zeta, upper)
            base = _axpy(base, g_y, zeta)
            s = _closest_s(self._lo, self._hi, base, s_cap, upper)
        else:
            g_y = _max_gain_fixed(self._lo, self._hi, base, zeta, s1)
            base = _axpy(base, g_y, zeta)
            s = s1

        lo, hi, k_f, w0, span = self._t_min, self._t_max, self._k_f, self._w_idle, self._w_span
        # clip round-off at the rotor limits (inline: builtin min/max calls are slow here)
        t1 = c0[0] * (s + base[0])
        t1 = lo if t1 < lo else (hi if t1 > hi else t1)
        t2 = c0[1] * (s + base[1])
        t2 = lo if t2 < lo else (hi if t2 > hi else t2)
        t3 = c0[2] * (s + base[2])
        t3 = lo if t3 < lo else (hi if t3 > hi else t3)
        t4 = c0[3] * (s + base[3])
        t4 = lo if t4 < lo else (hi if t4 > hi else t4)
        sq = math.sqrt
        u1 = (sq(t1 / k_f) - w0) / span
        u2 = (sq(t2 / k_f) - w0) / span
        u3 = (sq(t3 / k_f) - w0) / span
        u4 = (sq(t4 / k_f) - w0) / span
        motors = (
            0.0 if u1 < 0.0 else (1.0 if u1 > 1.0 else u1),
            0.0 if u2 < 0.0 else (1.0 if u2 > 1.0 else u2),
            0.0 if u3 < 0.0 else (1.0 if u3 > 1.0 else u3),
            0.0 if u4 < 0.0 else (1.0 if u4 > 1.0 else u4),
        )
        _, rx, ry, rz = self._rows
        achieved = (
            rx[0] * t1 + rx[1] * t2 + rx[2] * t3 + rx[3] * t4,
            ry[0] * t1 + ry[1] * t2 + ry[2] * t3 + ry[3] * t4,
            rz[0] * t1 + rz[1] * t2 + rz[2] * t3 + rz[3] * t4,
        )
        eps = self._eps
        thrust_reduced = s < s_req - eps
        thrust_raised = s > s_req + eps
        yaw_reduced = g_y < 1.0 - 1e-12 and tz != 0.0
        rp_reduced = g_rp < 1.0 - 1e-12 and (tx != 0.0 or ty != 0.0)
        return _fast_output(
            motors,
            (t1 + t2 + t3 + t4) / self._s_full,
            achieved,
            thrust_reduced or thrust_raised or yaw_reduced or rp_reduced,
            yaw_reduced,
            thrust_reduced,
            rp_reduced,
            thrust_raised,
        )


_INF = math.inf
_ZERO4: Col4 = (0.0, 0.0, 0.0, 0.0)


def _axpy(b: Col4, g: float, d: Col4) -> Col4:
    return (b[0] + g * d[0], b[1] + g * d[1], b[2] + g * d[2], b[3] + g * d[3])


def _max_gain_fixed(lo: Col4, hi: Col4, base: Col4, d: Col4, s: float) -> float:
    """Largest g in [0, 1] with every rotor in range at thrust ``s`` fixed."""
    g = 1.0
    for i in range(4):
        di = d[i]
        if di > 0.0:
            x = (hi[i] - s - base[i]) / di
        elif di < 0.0:
            x = (lo[i] - s - base[i]) / di
        else:
            continue
        if x < g:
            g = x
    return g if g > 0.0 else 0.0


def _max_gain_free(lo: Col4, hi: Col4, base: Col4, d: Col4, upper: float) -> float:
    """Largest g in [0, 1] for which some thrust S (<= ``upper``) keeps every rotor in range.

    A two-variable LP solved exactly: for every rotor pair (i, j) the lowest S rotor i allows
    must not exceed the highest S rotor j allows, ``lo_i - b_i - g d_i <= hi_j - b_j - g d_j``,
    and the lowest S must not exceed ``upper``.
    """
    # fast accept: everything fits at g = 1
    l1 = max(
        lo[0] - base[0] - d[0],
        lo[1] - base[1] - d[1],
        lo[2] - base[2] - d[2],
        lo[3] - base[3] - d[3],
    )
    u1 = min(
        hi[0] - base[0] - d[0],
        hi[1] - base[1] - d[1],
        hi[2] - base[2] - d[2],
        hi[3] - base[3] - d[3],
    )
    if l1 <= u1 and l1 <= upper:
        return 1.0
    g = 1.0
    for i in range(4):
        di = d[i]
        low_i = lo[i] - base[i]
        for j in range(4):
            dd = d[j] - di
            if dd > 0.0:
                x = (hi[j] - base[j] - low_i) / dd
                if x < g:
                    g = x
        if di < 0.0 and upper < _INF:
            x = (upper - low_i) / -di
            if x < g:
                g = x
    return g if g > 0.0 else 0.0


def _closest_s(lo: Col4, hi: Col4, base: Col4, s_cap: float, upper: float) -> float:
    """Thrust closest to ``s_cap`` that keeps every rotor in range (and <= ``upper``)."""
    s_lo = max(lo[0] - base[0], lo[1] - base[1], lo[2] - base[2], lo[3] - base[3])
    s_hi = min(hi[0] - base[0], hi[1] - base[1], hi[2] - base[2], hi[3] - base[3], upper)
    return min(max(s_cap, s_lo), s_hi)
