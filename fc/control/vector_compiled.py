"""The compiled road of :mod:`fc.control.vector`: law + mixer for N vehicles in one numba
kernel (per vehicle, in one pass, without the GIL), for campaigns where the numpy road's ~1,500
short array operations per step would cost more than the physics.

The kernel :func:`_law_mix_py` is the scalar law (:meth:`SlerpAttitudeController.update` with
:meth:`~SlerpAttitudeController.set_saturated`) and the scalar mixer per vehicle, the same
operations in the same order on the constants :mod:`fc.control.vector` derives from them, and
the mixer's own desaturation helpers (:func:`fc.control.mixer._max_gain_free`,
``_max_gain_fixed``, ``_closest_s``, ``_axpy``) compiled as they are. It is tested bit for bit
against the numpy road (and both against the scalar classes). Its stages are commented with
the names of the numpy road's stage functions, so a reader can follow one in the other.

Needs numba (the optional extras ``fast`` / ``campaign``); :func:`compiled_available` says
whether it is there.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fc.control import mixer as _mixer
from fc.control.vector import VectorMixer, _LawConsts
from fc.params.table import AttitudeParams

__all__ = ["CompiledLawMixer", "compiled_available"]

F64 = NDArray[np.float64]
_INF = math.inf
FEASIBLE_TOL_N = _mixer.FEASIBLE_TOL_N

# rows of the law's state S
_TE, _TC, _TA, _I, _WP = 0, 3, 6, 9, 12
_SMP, _SPP, _EFF, _SAT, _GAX, _GT = 15, 16, 17, 18, 19, 22
_S_ROWS = 23
# rows of the law's constants P
(_JX, _JY, _JZ, _RMAX, _MARGIN, _KANG, _KRATE, _LAG, _PHIL, _ENTRY, _KI, _IZONE, _ILX, _ILY,
 _ILZ, _AMIN, _TAUP, _IC2X, _IC2Y, _IC2Z, _GM, _GFLOOR) = range(22)
_CAX, _CAY, _CAZ, _CUP, _CDN = 22, 26, 30, 34, 38
_P_ROWS = 42
# rows of the mixer's constants M
_C0, _CX, _CY, _CZ, _RX, _RY, _RZ, _LO4, _HI4 = 0, 4, 8, 12, 16, 20, 24, 28, 32
(_KF, _TMIN, _TMAX, _SFULL, _WIDLE, _WSPAN, _SMIN0, _SMAX0, _EPS, _RISE, _TBY) = range(36, 47)
_M_ROWS = 47


def _cap_about(P: Any, i: int, dx: float, dy: float, dz: float) -> float:
    """``accel_capacity`` for vehicle ``i`` (the scalar ``_Capacity.about``)."""
    a = _INF
    for r in range(4):
        c = P[_CAX + r, i] * dx + P[_CAY + r, i] * dy + P[_CAZ + r, i] * dz
        if c > 1e-15:
            s = P[_CUP + r, i] / c
        elif c < -1e-15:
            s = -P[_CDN + r, i] / c
        else:
            continue
        if s < a:
            a = s
    return a


def _law_mix_py(
    q: Any, w_in: Any, goal: Any, thrust: Any, dt: float, lam: float, w_seen: bool, P: Any,
    M: Any,
    S: Any, lo: int, hi: int, motors: Any, bad: Any,
) -> None:
    """Vehicles ``lo:hi``: one law update, one mix and the mixer's report back to the law.

    ``q`` (4, N), ``w_in`` (3, N) measured rates, ``goal`` (4, N), ``thrust`` (N,) collective
    fractions; ``lam`` the learning's forgetting factor ``math.exp(-dt)`` (1 s memory);
    ``P``/``M`` the law's and the mixer's constants, ``S`` the law's state (updated);
    ``motors`` (4, N) written; ``bad[i]`` set to 1 (attitude) or 2 (target) on a zero or
    non-finite quaternion (that vehicle is then left unchanged).
    """
    for i in range(lo, hi):
        qw, qx, qy, qz = q[0, i], q[1, i], q[2, i], q[3, i]
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (1e-12 < n < _INF):
            bad[i] = 1
            continue
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        tw, tx, ty, tz = goal[0, i], goal[1, i], goal[2, i], goal[3, i]
        tn = tw * tw + tx * tx + ty * ty + tz * tz
        if not (1e-24 < tn < _INF):
            bad[i] = 2
            continue
        wx, wy, wz = w_in[0, i], w_in[1, i], w_in[2, i]
        jx, jy, jz = P[_JX, i], P[_JY, i], P[_JZ, i]
        # -- lag_prediction
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
        lag = P[_LAG, i]
        if lag > 0.0:
            f = dt / (lag + dt)
            S[_TE, i] += f * (S[_TC, i] - S[_TE, i])
            S[_TE + 1, i] += f * (S[_TC + 1, i] - S[_TE + 1, i])
            S[_TE + 2, i] += f * (S[_TC + 2, i] - S[_TE + 2, i])
            px = wx + lag * (S[_TE, i] - gx) / jx
            py = wy + lag * (S[_TE + 1, i] - gy) / jy
            pz = wz + lag * (S[_TE + 2, i] - gz) / jz
        else:
            px, py, pz = wx, wy, wz
        # -- attitude_error
        dw = tw * qw + tx * qx + ty * qy + tz * qz
        dx = -tw * qx + tx * qw - ty * qz + tz * qy
        dy = -tw * qy + tx * qz + ty * qw - tz * qx
        dz = -tw * qz - tx * qy + ty * qx + tz * qw
        if dw <= 0.0:
            first = dx if dx != 0.0 else (dy if dy != 0.0 else dz)
            if dw < 0.0 or (dw == 0.0 and first < 0.0):
                dw, dx, dy, dz = -dw + 0.0, -dx + 0.0, -dy + 0.0, -dz + 0.0
            else:
                dw, dx, dy, dz = dw + 0.0, dx + 0.0, dy + 0.0, dz + 0.0
        s = math.sqrt(dx * dx + dy * dy + dz * dz)
        if s > 1e-15 * (s + abs(dw)):
            phi = 2.0 * math.atan2(s, dw)
            vx, vy, vz = dx / s, dy / s, dz / s
            t_x = 2.0 * (-qy * vz + qz * vy)
            t_y = 2.0 * (-qz * vx + qx * vz)
            t_z = 2.0 * (-qx * vy + qy * vx)
            bx = vx + qw * t_x + (-qy * t_z + qz * t_y)
            by = vy + qw * t_y + (-qz * t_x + qx * t_z)
            bz = vz + qw * t_z + (-qx * t_y + qy * t_x)
            # -- accel_capacity
            a_full = _cap_about(P, i, bx, by, bz)
        else:
            phi = 0.0
            bx = by = bz = 0.0
            a_full = _INF
        # -- effectiveness learning (VectorSlerp._learn) and the physical lag model
        amin = P[_AMIN, i]
        if dt > 0.0 and (amin < 1.0 or P[_ENTRY, i] > 0.0):
            ox, oy, oz = S[_TA, i], S[_TA + 1, i], S[_TA + 2, i]
            ta = P[_TAUP, i]
            if ta > 0.0:
                fa = dt / (ta + dt)
                S[_TA, i] += fa * (S[_TC, i] - S[_TA, i])
                S[_TA + 1, i] += fa * (S[_TC + 1, i] - S[_TA + 1, i])
                S[_TA + 2, i] += fa * (S[_TC + 2, i] - S[_TA + 2, i])
            else:
                S[_TA, i], S[_TA + 1, i], S[_TA + 2, i] = S[_TC, i], S[_TC + 1, i], S[_TC + 2, i]
            if amin < 1.0:
                if w_seen:
                    apx = (0.5 * (ox + S[_TA, i]) - gx) / jx
                    apy = (0.5 * (oy + S[_TA + 1, i]) - gy) / jy
                    apz = (0.5 * (oz + S[_TA + 2, i]) - gz) / jz
                    if (apx * apx * P[_IC2X, i] + apy * apy * P[_IC2Y, i]
                            + apz * apz * P[_IC2Z, i] > 0.09):
                        amx = (wx - S[_WP, i]) / dt
                        amy = (wy - S[_WP + 1, i]) / dt
                        amz = (wz - S[_WP + 2, i]) / dt
                        S[_SMP, i] = lam * S[_SMP, i] + amx * apx + amy * apy + amz * apz
                        S[_SPP, i] = lam * S[_SPP, i] + apx * apx + apy * apy + apz * apz
                        e = S[_SMP, i] / S[_SPP, i]
                        S[_EFF, i] = amin if e < amin else (1.0 if e > 1.0 else e)
                S[_WP, i], S[_WP + 1, i], S[_WP + 2, i] = wx, wy, wz
        eff = S[_EFF, i]
        # -- braking_curve and the rate limit (gyroscopic cap: VectorSlerp._gyro)
        w_par = px * bx + py * by + pz * bz
        if phi > 0.0:
            a = P[_MARGIN, i] * eff * a_full
            kang = P[_KANG, i]
            phi_lin = a / (kang * kang)
            phi_p = phi - P[_PHIL, i] * (wx * bx + wy * by + wz * bz)
            if phi_p <= phi_lin:
                w_sp = kang * phi_p
                slope = kang
            else:
                w_sp = math.sqrt(2.0 * a * (phi_p - 0.5 * phi_lin))
                slope = a / w_sp
            r_max = P[_RMAX, i]
            if w_sp > P[_GFLOOR, i]:
                ex = bx - S[_GAX, i]
                ey = by - S[_GAX + 1, i]
                ez = bz - S[_GAX + 2, i]
                if ex * ex + ey * ey + ez * ez > 1e-8:
                    h2x, h2y, h2z = jx * bx, jy * by, jz * bz
                    S[_GT, i] = _cap_about(P, i, (by * h2z - bz * h2y) / jx,
                                           (bz * h2x - bx * h2z) / jy,
                                           (bx * h2y - by * h2x) / jz)
                    S[_GAX, i], S[_GAX + 1, i], S[_GAX + 2, i] = bx, by, bz
                w_g = math.sqrt(P[_GM, i] * eff * S[_GT, i])
                if w_g < r_max:
                    r_max = w_g
            w_c = w_sp
            if w_sp >= r_max:
                w_sp = r_max
                slope = 0.0
        else:
            w_sp = slope = w_c = 0.0
        # -- rate_loop (no feed-forward on this road: w_ff = 0)
        sx, sy, sz = w_sp * bx + 0.0, w_sp * by + 0.0, w_sp * bz + 0.0
        ex, ey, ez = sx - px, sy - py, sz - pz
        e_par = ex * bx + ey * by + ez * bz
        kr = P[_KRATE, i]
        a_par = kr * e_par - slope * (w_par if w_par > 0.0 else 0.0)
        # -- rate_entry
        ke = P[_ENTRY, i]
        if ke > 0.0 and slope == 0.0 and w_par > 0.0 and w_c >= w_par + 0.5 * lag * a_full:
            x = ((S[_TA, i] - gx) / jx * bx + (S[_TA + 1, i] - gy) / jy * by
                 + (S[_TA + 2, i] - gz) / jz * bz) / a_full
            if x > 0.0:
                w_m = wx * bx + wy * by + wz * bz
                a_par = kr * (
                    w_sp + 0.0 * bx + 0.0 * by + 0.0 * bz - w_m
                    - P[_TAUP, i] * a_full * math.log1p(ke * x) / ke
                )
        clamped = False
        if a_par > a_full:
            a_par, clamped = a_full, True
        elif a_par < -a_full:
            a_par, clamped = -a_full, True
        ax = kr * (ex - e_par * bx) + a_par * bx
        ay = kr * (ey - e_par * by) + a_par * by
        az = kr * (ez - e_par * bz) + a_par * bz
        # -- the integral (VectorSlerp._integrate)
        if (dt > 0.0 and phi < P[_IZONE, i] and not clamped and S[_SAT, i] == 0.0
                and P[_KI, i] > 0.0):
            ki_dt = P[_KI, i] * dt / kr
            lx, ly, lz = P[_ILX, i], P[_ILY, i], P[_ILZ, i]
            ix = S[_I, i] + ki_dt * ax
            iy = S[_I + 1, i] + ki_dt * ay
            iz = S[_I + 2, i] + ki_dt * az
            S[_I, i] = lx if ix > lx else (-lx if ix < -lx else ix)
            S[_I + 1, i] = ly if iy > ly else (-ly if iy < -ly else iy)
            S[_I + 2, i] = lz if iz > lz else (-lz if iz < -lz else iz)
        ix, iy, iz = S[_I, i], S[_I + 1, i], S[_I + 2, i]
        ax += ix
        ay += iy
        az += iz
        t_x = jx * ax + gx
        t_y = jy * ay + gy
        t_z = jz * az + gz
        S[_TC, i] = t_x - jx * ix
        S[_TC + 1, i] = t_y - jy * iy
        S[_TC + 2, i] = t_z - jz * iz

        # -- the mixer (Mixer.mix)
        th = thrust[i]
        th = 0.0 if th < 0.0 else (1.0 if th > 1.0 else th)
        s_req = th * M[_SFULL, i]
        t1 = M[_C0, i] * s_req + M[_CX, i] * t_x + M[_CY, i] * t_y + M[_CZ, i] * t_z
        t2 = (M[_C0 + 1, i] * s_req + M[_CX + 1, i] * t_x + M[_CY + 1, i] * t_y
              + M[_CZ + 1, i] * t_z)
        t3 = (M[_C0 + 2, i] * s_req + M[_CX + 2, i] * t_x + M[_CY + 2, i] * t_y
              + M[_CZ + 2, i] * t_z)
        t4 = (M[_C0 + 3, i] * s_req + M[_CX + 3, i] * t_x + M[_CY + 3, i] * t_y
              + M[_CZ + 3, i] * t_z)
        tmin, tmax = M[_TMIN, i], M[_TMAX, i]
        lo_tol, hi_tol = tmin - FEASIBLE_TOL_N, tmax + FEASIBLE_TOL_N
        k_f, w0, span = M[_KF, i], M[_WIDLE, i], M[_WSPAN, i]
        if (lo_tol <= t1 <= hi_tol and lo_tol <= t2 <= hi_tol and lo_tol <= t3 <= hi_tol
                and lo_tol <= t4 <= hi_tol):
            t1, t2 = min(max(t1, tmin), tmax), min(max(t2, tmin), tmax)
            t3, t4 = min(max(t3, tmin), tmax), min(max(t4, tmin), tmax)
            motors[0, i] = (math.sqrt(t1 / k_f) - w0) / span
            motors[1, i] = (math.sqrt(t2 / k_f) - w0) / span
            motors[2, i] = (math.sqrt(t3 / k_f) - w0) / span
            motors[3, i] = (math.sqrt(t4 / k_f) - w0) / span
            S[_SAT, i] = 0.0
            continue
        c0 = (M[_C0, i], M[_C0 + 1, i], M[_C0 + 2, i], M[_C0 + 3, i])
        cx = (M[_CX, i], M[_CX + 1, i], M[_CX + 2, i], M[_CX + 3, i])
        cy = (M[_CY, i], M[_CY + 1, i], M[_CY + 2, i], M[_CY + 3, i])
        cz = (M[_CZ, i], M[_CZ + 1, i], M[_CZ + 2, i], M[_CZ + 3, i])
        lo4 = (M[_LO4, i], M[_LO4 + 1, i], M[_LO4 + 2, i], M[_LO4 + 3, i])
        hi4 = (M[_HI4, i], M[_HI4 + 1, i], M[_HI4 + 2, i], M[_HI4 + 3, i])
        rho = ((cx[0] * t_x + cy[0] * t_y) / c0[0], (cx[1] * t_x + cy[1] * t_y) / c0[1],
               (cx[2] * t_x + cy[2] * t_y) / c0[2], (cx[3] * t_x + cy[3] * t_y) / c0[3])
        zeta = (cz[0] * t_z / c0[0], cz[1] * t_z / c0[1], cz[2] * t_z / c0[2],
                cz[3] * t_z / c0[3])
        s_cap = min(max(s_req, M[_SMIN0, i]), M[_SMAX0, i])
        upper = _INF if M[_RISE, i] != 0.0 else s_cap
        zero4 = (0.0, 0.0, 0.0, 0.0)
        g_rp = _max_gain_free(lo4, hi4, zero4, rho, upper)
        base = (g_rp * rho[0], g_rp * rho[1], g_rp * rho[2], g_rp * rho[3])
        s1 = _closest_s(lo4, hi4, base, s_cap, upper)
        if M[_TBY, i] != 0.0:
            g_y = _max_gain_free(lo4, hi4, base, zeta, upper)
            base = _axpy(base, g_y, zeta)
            s_m = _closest_s(lo4, hi4, base, s_cap, upper)
        else:
            g_y = _max_gain_fixed(lo4, hi4, base, zeta, s1)
            base = _axpy(base, g_y, zeta)
            s_m = s1
        u1 = c0[0] * (s_m + base[0])
        u1 = tmin if u1 < tmin else (tmax if u1 > tmax else u1)
        u2 = c0[1] * (s_m + base[1])
        u2 = tmin if u2 < tmin else (tmax if u2 > tmax else u2)
        u3 = c0[2] * (s_m + base[2])
        u3 = tmin if u3 < tmin else (tmax if u3 > tmax else u3)
        u4 = c0[3] * (s_m + base[3])
        u4 = tmin if u4 < tmin else (tmax if u4 > tmax else u4)
        m = (math.sqrt(u1 / k_f) - w0) / span
        motors[0, i] = 0.0 if m < 0.0 else (1.0 if m > 1.0 else m)
        m = (math.sqrt(u2 / k_f) - w0) / span
        motors[1, i] = 0.0 if m < 0.0 else (1.0 if m > 1.0 else m)
        m = (math.sqrt(u3 / k_f) - w0) / span
        motors[2, i] = 0.0 if m < 0.0 else (1.0 if m > 1.0 else m)
        m = (math.sqrt(u4 / k_f) - w0) / span
        motors[3, i] = 0.0 if m < 0.0 else (1.0 if m > 1.0 else m)
        a_x = M[_RX, i] * u1 + M[_RX + 1, i] * u2 + M[_RX + 2, i] * u3 + M[_RX + 3, i] * u4
        a_y = M[_RY, i] * u1 + M[_RY + 1, i] * u2 + M[_RY + 2, i] * u3 + M[_RY + 3, i] * u4
        a_z = M[_RZ, i] * u1 + M[_RZ + 1, i] * u2 + M[_RZ + 2, i] * u3 + M[_RZ + 3, i] * u4
        eps = M[_EPS, i]
        sat = (
            s_m < s_req - eps
            or s_m > s_req + eps
            or (g_y < 1.0 - 1e-12 and t_z != 0.0)
            or (g_rp < 1.0 - 1e-12 and (t_x != 0.0 or t_y != 0.0))
        )
        # -- set_saturated: the achieved torque feeds the lag model
        if sat:
            S[_SAT, i] = 1.0
            S[_TC, i] = a_x - jx * ix
            S[_TC + 1, i] = a_y - jy * iy
            S[_TC + 2, i] = a_z - jz * iz
        else:
            S[_SAT, i] = 0.0


# the mixer's own helpers; compiled in place by _compiled()
_max_gain_free = _mixer._max_gain_free
_max_gain_fixed = _mixer._max_gain_fixed
_closest_s = _mixer._closest_s
_axpy = _mixer._axpy

_KERNEL: Any = None
_lock = threading.Lock()


def _compiled() -> Any:
    """The kernel compiled once per process (cached on disk), or ``None`` without numba."""
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    with _lock:
        if _KERNEL is None:
            if os.environ.get("SITL_BATCH_NUMBA", "1") == "0":
                return None
            try:
                import numba  # type: ignore[import-not-found, import-untyped, unused-ignore]
            except ImportError:
                return None
            jit = numba.njit(nogil=True, cache=True, error_model="numpy")
            g = globals()
            for name in ("_cap_about", "_max_gain_free", "_max_gain_fixed", "_closest_s",
                         "_axpy"):
                g[name] = jit(g[name])
            _KERNEL = jit(_law_mix_py)
    return _KERNEL


def compiled_available() -> bool:
    """Whether numba is installed (and not switched off by ``SITL_BATCH_NUMBA=0``)."""
    return _compiled() is not None


class CompiledLawMixer:
    """The law and the mixer of N vehicles in one compiled call per control step (see the
    module docstring). Same state, rules and results as :class:`fc.control.vector.VectorSlerp`
    followed by :class:`fc.control.vector.VectorMixer` and ``set_saturated``.

    Raises:
        ValueError: if numba is not installed, or a parameter set is not the SLERP law.
    """

    def __init__(self, params: Sequence[AttitudeParams]) -> None:
        k = _compiled()
        if k is None:
            raise ValueError("the compiled law needs numba (pip install -e '.[fast]')")
        self._kern = k
        if any(p.controller != 0 for p in params):
            raise ValueError("the compiled road flies the SLERP law only (ATT_CONTROLLER = 0)")
        c = _LawConsts.build(params)
        mx = VectorMixer(params)
        self.n = len(params)
        rows = [*c.j, c.rate_max, c.margin, c.k_ang, c.k_rate, c.lag, c.phi_lead, c.entry_k,
                c.k_i, c.int_zone, *c.ilim, c.adapt_min, c.tau_phys, *c.inv_cap2, c.gyro_margin,
                c.gyro_floor]
        P = np.empty((_P_ROWS, self.n))
        for r, v in enumerate(rows):
            P[r] = v
        for b, arr in zip((_CAX, _CAY, _CAZ, _CUP, _CDN), c.cap, strict=True):
            P[b:b + 4] = arr
        M = np.empty((_M_ROWS, self.n))
        for b, arr in ((_C0, mx._c0), (_CX, mx._cx), (_CY, mx._cy), (_CZ, mx._cz),
                       (_RX, mx._r[1]), (_RY, mx._r[2]), (_RZ, mx._r[3]), (_LO4, mx._lo4),
                       (_HI4, mx._hi4)):
            M[b:b + 4] = arr
        for r, v in ((_KF, mx._k_f), (_TMIN, mx._t_min), (_TMAX, mx._t_max),
                     (_SFULL, mx._s_full), (_WIDLE, mx._w_idle), (_WSPAN, mx._w_span),
                     (_SMIN0, mx._s_min0), (_SMAX0, mx._s_max0), (_EPS, mx._eps),
                     (_RISE, mx._may_rise.astype(np.float64)),
                     (_TBY, mx._tby.astype(np.float64))):
            M[r] = v
        self._P, self._M = P, M
        self.reset()

    def reset(self) -> None:
        """Clear every vehicle's law state (as ``VectorSlerp.reset``)."""
        S = np.zeros((_S_ROWS, self.n))
        S[_EFF] = 1.0
        S[_GAX] = 2.0
        S[_GT] = _INF
        self._S = S
        self._w_seen = False
        self._bad = np.zeros(self.n, dtype=np.int8)

    @property
    def effectiveness(self) -> F64:
        return self._S[_EFF].copy()

    def step(self, q: F64, w_body: F64, goal: F64, thrust: F64, dt: float) -> F64:
        """One control step for every vehicle: returns the ``(4, N)`` motor commands.

        Raises:
            ValueError: on a negative/non-finite ``dt`` or a zero/non-finite quaternion.
        """
        if not 0.0 <= dt < _INF:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        n = self.n
        motors = np.empty((4, n))
        self._kern(np.ascontiguousarray(q), np.ascontiguousarray(w_body),
                   np.ascontiguousarray(np.broadcast_to(goal, (4, n))),
                   np.ascontiguousarray(np.broadcast_to(thrust, (n,))), float(dt), math.exp(-dt),
                   self._w_seen, self._P, self._M, self._S, 0, n, motors, self._bad)
        if self._bad.any():
            i = int(np.flatnonzero(self._bad)[0])
            what = "attitude" if self._bad[i] == 1 else "target"
            self._bad[:] = 0
            raise ValueError(f"{what} quaternion of vehicle {i} is zero or not finite")
        if dt > 0.0 and bool(np.any(self._P[_AMIN] < 1.0)):
            self._w_seen = True
        return motors
