"""The compiled road of :mod:`fc.control.vector`: law + mixer for N vehicles in one numba
kernel (per vehicle, in one pass, without the GIL), for campaigns where the numpy road's ~1,500
short array operations per step would cost more than the physics.

The kernel :func:`_law_mix_py` is the scalar law (:meth:`SlerpAttitudeController.update` with
:meth:`~SlerpAttitudeController.set_saturated`) and the scalar mixer per vehicle, the same
operations in the same order on the constants :mod:`fc.control.vector` derives from them, and
the mixer's own desaturation helpers (:func:`fc.control.mixer._max_gain_free`,
``_max_gain_fixed``, ``_closest_s``, ``_axpy``) compiled as they are. It is tested bit for bit
against the numpy road (and both against the scalar classes), rotor-lag learning included.
Like the numpy road it flies fixed targets only: :meth:`CompiledLawMixer.step` takes no
feed-forward rate (the scalar law's moving target is not implemented here). Its stages are
commented with the names of the numpy road's stage functions, so a reader can follow one in
the other.

Needs numba (the optional extras ``fast`` / ``campaign``); :func:`compiled_available` says
whether it is there.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fc.control import mixer as _mixer
from fc.control.compiled import LazyKernel
from fc.control.vector import VectorMixer, _LawConsts
from fc.params.table import AttitudeParams

__all__ = ["CompiledLawMixer", "compiled_available"]

F64 = NDArray[np.float64]
_INF = math.inf
FEASIBLE_TOL_N = _mixer.FEASIBLE_TOL_N

# rows of the law's state S (_SMP, _SPP: one per lag model, nominal, 1.5x, 2x; _LM: the 1.5x
# then the 2x lag model, x y z; _LSC the winning model's lag multiple, _LAGS and _PHILS the
# lag and angle-prediction horizons in use)
_TE, _TC, _TA, _I, _WP = 0, 3, 6, 9, 12
_SMP, _SPP, _SMM, _EFF, _SAT, _GAX, _GT = 15, 18, 21, 22, 23, 24, 27
_LM, _LSC, _LAGS, _PHILS = 28, 34, 35, 36
_S_ROWS = 37
# rows of the law's constants P
(_JX, _JY, _JZ, _RMAX, _MARGIN, _KANG, _KRATE, _LAG, _PHIL, _ENTRY, _KI, _IZONE, _ILX, _ILY,
 _ILZ, _AMIN, _TAUP, _IC2X, _IC2Y, _IC2Z, _GM, _GFLOOR) = range(22)
_CAX, _CAY, _CAZ, _CUP, _CDN = 22, 26, 30, 34, 38
_PHIP, _LLAG = 42, 43  # ATT_PHI_PRED; rotor-lag learning on (1) or off (0)
_MDZ = 44  # ATT_YAW_MARGIN - ATT_ACC_MARGIN (0: off)
_P_ROWS = 45
# rows of the mixer's constants M
_C0, _CX, _CY, _CZ, _RX, _RY, _RZ, _LO4, _HI4 = 0, 4, 8, 12, 16, 20, 24, 28, 32
(_KF, _TMIN, _TMAX, _SFULL, _WIDLE, _WSPAN, _SMIN0, _SMAX0, _EPS, _RISE, _TBY) = range(36, 47)
_M_ROWS = 47


def _cap_about(P: Any, i: int, dx: float, dy: float, dz: float) -> float:
    """``accel_capacity`` for vehicle ``i`` (the scalar ``_Capacity.about``)."""
    a = _INF
    for r in range(4):
        c = P[i, _CAX + r] * dx + P[i, _CAY + r] * dy + P[i, _CAZ + r] * dz
        if c > 1e-15:
            s = P[i, _CUP + r] / c
        elif c < -1e-15:
            s = -P[i, _CDN + r] / c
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
    """Vehicles ``lo:hi``: one law update, one mix and the mixer's report back to the law
    (``P``, ``M`` and ``S`` are vehicle-major: row ``i`` holds vehicle ``i``).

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
        jx, jy, jz = P[i, _JX], P[i, _JY], P[i, _JZ]
        # -- lag_prediction
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
        lag = S[i, _LAGS]  # the lag horizon at the start of the step (learning may change it)
        if lag > 0.0:
            f = dt / (lag + dt)
            S[i, _TE] += f * (S[i, _TC] - S[i, _TE])
            S[i, _TE + 1] += f * (S[i, _TC + 1] - S[i, _TE + 1])
            S[i, _TE + 2] += f * (S[i, _TC + 2] - S[i, _TE + 2])
            px = wx + lag * (S[i, _TE] - gx) / jx
            py = wy + lag * (S[i, _TE + 1] - gy) / jy
            pz = wz + lag * (S[i, _TE + 2] - gz) / jz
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
        amin = P[i, _AMIN]
        if dt > 0.0 and (amin < 1.0 or P[i, _ENTRY] > 0.0):
            ox, oy, oz = S[i, _TA], S[i, _TA + 1], S[i, _TA + 2]
            ta = P[i, _TAUP]
            if ta > 0.0:
                fa = dt / (ta + dt)
                S[i, _TA] += fa * (S[i, _TC] - S[i, _TA])
                S[i, _TA + 1] += fa * (S[i, _TC + 1] - S[i, _TA + 1])
                S[i, _TA + 2] += fa * (S[i, _TC + 2] - S[i, _TA + 2])
            else:
                S[i, _TA], S[i, _TA + 1], S[i, _TA + 2] = S[i, _TC], S[i, _TC + 1], S[i, _TC + 2]
            if amin < 1.0:
                # -- lag_candidates: the 1.5x and 2x lag models and their interval means
                cx, cy, cz = S[i, _TC], S[i, _TC + 1], S[i, _TC + 2]
                t1, t2 = 1.5 * ta, 2.0 * ta
                f1 = dt / (t1 + dt) if t1 > 0.0 else 1.0
                f2 = dt / (t2 + dt) if t2 > 0.0 else 1.0
                h1, h2 = 0.5 * f1, 0.5 * f2
                l0, l1, l2 = S[i, _LM], S[i, _LM + 1], S[i, _LM + 2]
                l3, l4, l5 = S[i, _LM + 3], S[i, _LM + 4], S[i, _LM + 5]
                S[i, _LM] = l0 + f1 * (cx - l0)
                S[i, _LM + 1] = l1 + f1 * (cy - l1)
                S[i, _LM + 2] = l2 + f1 * (cz - l2)
                S[i, _LM + 3] = l3 + f2 * (cx - l3)
                S[i, _LM + 4] = l4 + f2 * (cy - l4)
                S[i, _LM + 5] = l5 + f2 * (cz - l5)
                if w_seen:
                    apx = (0.5 * (ox + S[i, _TA]) - gx) / jx
                    apy = (0.5 * (oy + S[i, _TA + 1]) - gy) / jy
                    apz = (0.5 * (oz + S[i, _TA + 2]) - gz) / jz
                    if (apx * apx * P[i, _IC2X] + apy * apy * P[i, _IC2Y]
                            + apz * apz * P[i, _IC2Z] > 0.09):
                        amx = (wx - S[i, _WP]) / dt
                        amy = (wy - S[i, _WP + 1]) / dt
                        amz = (wz - S[i, _WP + 2]) / dt
                        # -- lag_fit
                        S[i, _SMP] = lam * S[i, _SMP] + amx * apx + amy * apy + amz * apz
                        S[i, _SPP] = lam * S[i, _SPP] + apx * apx + apy * apy + apz * apz
                        k_best = 0
                        if P[i, _LLAG] != 0.0:
                            smm = lam * S[i, _SMM] + amx * amx + amy * amy + amz * amz
                            S[i, _SMM] = smm
                            best = smm - S[i, _SMP] * S[i, _SMP] / S[i, _SPP]
                            for k in (1, 2):
                                if k == 1:
                                    mx_ = l0 + h1 * (cx - l0)
                                    my_ = l1 + h1 * (cy - l1)
                                    mz_ = l2 + h1 * (cz - l2)
                                else:
                                    mx_ = l3 + h2 * (cx - l3)
                                    my_ = l4 + h2 * (cy - l4)
                                    mz_ = l5 + h2 * (cz - l5)
                                qx_ = (mx_ - gx) / jx
                                qy_ = (my_ - gy) / jy
                                qz_ = (mz_ - gz) / jz
                                smp = lam * S[i, _SMP + k] + amx * qx_ + amy * qy_ + amz * qz_
                                spp = lam * S[i, _SPP + k] + qx_ * qx_ + qy_ * qy_ + qz_ * qz_
                                S[i, _SMP + k] = smp
                                S[i, _SPP + k] = spp
                                res = smm - smp * smp / spp
                                if res < best:
                                    best, k_best = res, k
                        e = S[i, _SMP + k_best] / S[i, _SPP + k_best]
                        S[i, _EFF] = amin if e < amin else (1.0 if e > 1.0 else e)
                        sc = 1.0 if k_best == 0 else (1.5 if k_best == 1 else 2.0)
                        S[i, _LSC] = sc
                        S[i, _LAGS] = P[i, _LAG] * sc
                        S[i, _PHILS] = P[i, _PHIP] * S[i, _LAGS]
                S[i, _WP], S[i, _WP + 1], S[i, _WP + 2] = wx, wy, wz
        eff = S[i, _EFF]
        # -- braking_curve and the rate limit (gyroscopic cap: VectorSlerp._gyro)
        w_par = px * bx + py * by + pz * bz
        if phi > 0.0:
            a = (P[i, _MARGIN] + P[i, _MDZ] * bz * bz) * eff * a_full
            kang = P[i, _KANG]
            phi_lin = a / (kang * kang)
            phi_p = phi - S[i, _PHILS] * (wx * bx + wy * by + wz * bz)
            if phi_p <= phi_lin:
                w_sp = kang * phi_p
                slope = kang
            else:
                w_sp = math.sqrt(2.0 * a * (phi_p - 0.5 * phi_lin))
                slope = a / w_sp
            r_max = P[i, _RMAX]
            if w_sp > P[i, _GFLOOR]:
                ex = bx - S[i, _GAX]
                ey = by - S[i, _GAX + 1]
                ez = bz - S[i, _GAX + 2]
                if ex * ex + ey * ey + ez * ez > 1e-8:
                    h2x, h2y, h2z = jx * bx, jy * by, jz * bz
                    S[i, _GT] = _cap_about(P, i, (by * h2z - bz * h2y) / jx,
                                           (bz * h2x - bx * h2z) / jy,
                                           (bx * h2y - by * h2x) / jz)
                    S[i, _GAX], S[i, _GAX + 1], S[i, _GAX + 2] = bx, by, bz
                w_g = math.sqrt(P[i, _GM] * eff * S[i, _GT])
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
        kr = P[i, _KRATE]
        a_par = kr * e_par - slope * (w_par if w_par > 0.0 else 0.0)
        # -- rate_entry
        ke = P[i, _ENTRY]
        if ke > 0.0 and slope == 0.0 and w_par > 0.0 and w_c >= w_par + 0.5 * lag * a_full:
            x = ((S[i, _TA] - gx) / jx * bx + (S[i, _TA + 1] - gy) / jy * by
                 + (S[i, _TA + 2] - gz) / jz * bz) / a_full
            if x > 0.0:
                w_m = wx * bx + wy * by + wz * bz
                a_par = kr * (
                    w_sp + 0.0 * bx + 0.0 * by + 0.0 * bz - w_m
                    - P[i, _TAUP] * a_full * math.log1p(ke * x) / ke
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
        if (dt > 0.0 and phi < P[i, _IZONE] and not clamped and S[i, _SAT] == 0.0
                and P[i, _KI] > 0.0):
            ki_dt = P[i, _KI] * dt / kr
            lx, ly, lz = P[i, _ILX], P[i, _ILY], P[i, _ILZ]
            ix = S[i, _I] + ki_dt * ax
            iy = S[i, _I + 1] + ki_dt * ay
            iz = S[i, _I + 2] + ki_dt * az
            S[i, _I] = lx if ix > lx else (-lx if ix < -lx else ix)
            S[i, _I + 1] = ly if iy > ly else (-ly if iy < -ly else iy)
            S[i, _I + 2] = lz if iz > lz else (-lz if iz < -lz else iz)
        ix, iy, iz = S[i, _I], S[i, _I + 1], S[i, _I + 2]
        ax += ix
        ay += iy
        az += iz
        t_x = jx * ax + gx
        t_y = jy * ay + gy
        t_z = jz * az + gz
        S[i, _TC] = t_x - jx * ix
        S[i, _TC + 1] = t_y - jy * iy
        S[i, _TC + 2] = t_z - jz * iz

        # -- the mixer (Mixer.mix)
        th = thrust[i]
        th = 0.0 if th < 0.0 else (1.0 if th > 1.0 else th)
        s_req = th * M[i, _SFULL]
        t1 = M[i, _C0] * s_req + M[i, _CX] * t_x + M[i, _CY] * t_y + M[i, _CZ] * t_z
        t2 = (M[i, _C0 + 1] * s_req + M[i, _CX + 1] * t_x + M[i, _CY + 1] * t_y
              + M[i, _CZ + 1] * t_z)
        t3 = (M[i, _C0 + 2] * s_req + M[i, _CX + 2] * t_x + M[i, _CY + 2] * t_y
              + M[i, _CZ + 2] * t_z)
        t4 = (M[i, _C0 + 3] * s_req + M[i, _CX + 3] * t_x + M[i, _CY + 3] * t_y
              + M[i, _CZ + 3] * t_z)
        tmin, tmax = M[i, _TMIN], M[i, _TMAX]
        lo_tol, hi_tol = tmin - FEASIBLE_TOL_N, tmax + FEASIBLE_TOL_N
        k_f, w0, span = M[i, _KF], M[i, _WIDLE], M[i, _WSPAN]
        if (lo_tol <= t1 <= hi_tol and lo_tol <= t2 <= hi_tol and lo_tol <= t3 <= hi_tol
                and lo_tol <= t4 <= hi_tol):
            t1, t2 = min(max(t1, tmin), tmax), min(max(t2, tmin), tmax)
            t3, t4 = min(max(t3, tmin), tmax), min(max(t4, tmin), tmax)
            motors[0, i] = (math.sqrt(t1 / k_f) - w0) / span
            motors[1, i] = (math.sqrt(t2 / k_f) - w0) / span
            motors[2, i] = (math.sqrt(t3 / k_f) - w0) / span
            motors[3, i] = (math.sqrt(t4 / k_f) - w0) / span
            S[i, _SAT] = 0.0
            continue
        c0 = (M[i, _C0], M[i, _C0 + 1], M[i, _C0 + 2], M[i, _C0 + 3])
        cx = (M[i, _CX], M[i, _CX + 1], M[i, _CX + 2], M[i, _CX + 3])
        cy = (M[i, _CY], M[i, _CY + 1], M[i, _CY + 2], M[i, _CY + 3])
        cz = (M[i, _CZ], M[i, _CZ + 1], M[i, _CZ + 2], M[i, _CZ + 3])
        lo4 = (M[i, _LO4], M[i, _LO4 + 1], M[i, _LO4 + 2], M[i, _LO4 + 3])
        hi4 = (M[i, _HI4], M[i, _HI4 + 1], M[i, _HI4 + 2], M[i, _HI4 + 3])
        rho = ((cx[0] * t_x + cy[0] * t_y) / c0[0], (cx[1] * t_x + cy[1] * t_y) / c0[1],
               (cx[2] * t_x + cy[2] * t_y) / c0[2], (cx[3] * t_x + cy[3] * t_y) / c0[3])
        zeta = (cz[0] * t_z / c0[0], cz[1] * t_z / c0[1], cz[2] * t_z / c0[2],
                cz[3] * t_z / c0[3])
        s_cap = min(max(s_req, M[i, _SMIN0]), M[i, _SMAX0])
        upper = _INF if M[i, _RISE] != 0.0 else s_cap
        zero4 = (0.0, 0.0, 0.0, 0.0)
        g_rp = _max_gain_free(lo4, hi4, zero4, rho, upper)
        base = (g_rp * rho[0], g_rp * rho[1], g_rp * rho[2], g_rp * rho[3])
        s1 = _closest_s(lo4, hi4, base, s_cap, upper)
        if M[i, _TBY] != 0.0:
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
        a_x = M[i, _RX] * u1 + M[i, _RX + 1] * u2 + M[i, _RX + 2] * u3 + M[i, _RX + 3] * u4
        a_y = M[i, _RY] * u1 + M[i, _RY + 1] * u2 + M[i, _RY + 2] * u3 + M[i, _RY + 3] * u4
        a_z = M[i, _RZ] * u1 + M[i, _RZ + 1] * u2 + M[i, _RZ + 2] * u3 + M[i, _RZ + 3] * u4
        eps = M[i, _EPS]
        sat = (
            s_m < s_req - eps
            or s_m > s_req + eps
            or (g_y < 1.0 - 1e-12 and t_z != 0.0)
            or (g_rp < 1.0 - 1e-12 and (t_x != 0.0 or t_y != 0.0))
        )
        # -- set_saturated: the achieved torque feeds the lag model
        if sat:
            S[i, _SAT] = 1.0
            S[i, _TC] = a_x - jx * ix
            S[i, _TC + 1] = a_y - jy * iy
            S[i, _TC + 2] = a_z - jz * iz
        else:
            S[i, _SAT] = 0.0


# the mixer's own helpers; compiled in place by _compiled()
_max_gain_free = _mixer._max_gain_free
_max_gain_fixed = _mixer._max_gain_fixed
_closest_s = _mixer._closest_s
_axpy = _mixer._axpy

_KERNEL = LazyKernel(
    globals(), ("_cap_about", "_max_gain_free", "_max_gain_fixed", "_closest_s", "_axpy"),
    "_law_mix_py")


def _compiled() -> Any:
    """The kernel compiled once per process (cached on disk), or ``None`` without numba."""
    return _KERNEL.get()


def compiled_available() -> bool:
    """Whether numba is installed (and not switched off by ``SITL_BATCH_NUMBA=0``)."""
    return _compiled() is not None


class CompiledLawMixer:
    """The law and the mixer of N vehicles in one compiled call per control step (see the
    module docstring). Same state, rules and results as :class:`fc.control.vector.VectorSlerp`
    followed by :class:`fc.control.vector.VectorMixer` and ``set_saturated`` (``learn_lag`` as
    there; no feed-forward rate: the scalar law's moving target is not on this road either).

    Raises:
        ValueError: if numba is not installed, or a parameter set is not the SLERP law.
    """

    def __init__(
        self, params: Sequence[AttitudeParams], learn_lag: bool | Sequence[bool] = True
    ) -> None:
        k = _compiled()
        if k is None:
            raise ValueError("the compiled law needs numba (pip install -e '.[fast]')")
        self._kern = k
        if any(p.controller != 0 for p in params):
            raise ValueError("the compiled road flies the SLERP law only (ATT_CONTROLLER = 0)")
        c = _LawConsts.build(params, learn_lag)
        mx = VectorMixer(params)
        self.n = len(params)
        rows = [*c.j, c.rate_max, c.margin, c.k_ang, c.k_rate, c.lag, c.phi_lead, c.entry_k,
                c.k_i, c.int_zone, *c.ilim, c.adapt_min, c.tau_phys, *c.inv_cap2, c.gyro_margin,
                c.gyro_floor]
        rows += [np.zeros(self.n)] * (_PHIP - len(rows))  # the capacity rows, set below
        rows += [c.phi_pred, c.learn_lag.astype(np.float64), c.margin_dz]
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
        # vehicle-major: each vehicle's constants are one contiguous row (a few cache lines)
        self._P, self._M = np.ascontiguousarray(P.T), np.ascontiguousarray(M.T)
        self._adapting = bool(np.any(self._P[:, _AMIN] < 1.0))  # decided once, not per step
        self.reset()

    def reset(self) -> None:
        """Clear every vehicle's law state (as ``VectorSlerp.reset``)."""
        S = np.zeros((self.n, _S_ROWS))  # vehicle-major, as the constants
        S[:, _EFF] = 1.0
        S[:, _GAX] = 2.0
        S[:, _GT] = _INF
        S[:, _LSC] = 1.0
        S[:, _LAGS] = self._P[:, _LAG] * 1.0
        S[:, _PHILS] = self._P[:, _PHIP] * S[:, _LAGS]
        self._S = S
        self._w_seen = False
        self._bad = np.zeros(self.n, dtype=np.int8)

    @property
    def effectiveness(self) -> F64:
        return self._S[:, _EFF].copy()

    @property
    def lag_scale(self) -> F64:
        """Learned rotor lag per vehicle, as a multiple of the nominal one (1, 1.5 or 2)."""
        return self._S[:, _LSC].copy()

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
        if dt > 0.0 and self._adapting:
            self._w_seen = True
        return motors


# ------------------------------------------------------------------------------- step metrics

# rows of the metrics state A (vehicle-major, like S)
_A_SIGN, _A_PREV, _A_PMAX, _A_PMIN, _A_OFF, _A_PEAK, _A_LAST, _A_EOUT, _A_ENEXT, _A_ERR = (
    0, 1, 5, 6, 7, 8, 9, 10, 11, 12)
_A_ROWS = 13
_DEG = 180.0 / math.pi


def _metrics_py(q: Any, w: Any, k: int, G: Any, A: Any, band: float, lo: int, hi: int) -> None:
    """One sample (``t = k dt``) of :class:`analysis.campaign.StepMetricsAccumulator` for
    vehicles ``lo:hi``: ``q`` (4, N) and ``w`` (3, N) the true state; ``G`` (N, 15) per vehicle
    ``start (4), goal (4), axis (3), q_step (4)``; ``A`` (N, 13) the running state."""
    for i in range(lo, hi):
        qw, qx, qy, qz = q[0, i], q[1, i], q[2, i], q[3, i]
        pw, px, py, pz = A[i, _A_PREV], A[i, _A_PREV + 1], A[i, _A_PREV + 2], A[i, _A_PREV + 3]
        if k > 0 and qw * pw + qx * px + qy * py + qz * pz < 0.0:
            A[i, _A_SIGN] = -A[i, _A_SIGN]
        A[i, _A_PREV], A[i, _A_PREV + 1], A[i, _A_PREV + 2], A[i, _A_PREV + 3] = qw, qx, qy, qz
        sg = A[i, _A_SIGN]
        cw, cx, cy, cz = qw * sg, qx * sg, qy * sg, qz * sg
        c = abs(cw * G[i, 4] + cx * G[i, 5] + cy * G[i, 6] + cz * G[i, 7])
        c = 0.0 if c < 0.0 else (1.0 if c > 1.0 else c)
        err = (2.0 * math.acos(c)) * _DEG
        sw, sx, sy, sz = G[i, 0], -G[i, 1], -G[i, 2], -G[i, 3]
        rw = cw * sw - cx * sx - cy * sy - cz * sz
        rx = cw * sx + cx * sw + cy * sz - cz * sy
        ry = cw * sy - cx * sz + cy * sw + cz * sx
        rz = cw * sz + cx * sy - cy * sx + cz * sw
        prog = (2.0 * math.atan2(rx * G[i, 8] + ry * G[i, 9] + rz * G[i, 10], rw)) * _DEG
        if prog > A[i, _A_PMAX]:
            A[i, _A_PMAX] = prog
        if prog < A[i, _A_PMIN]:
            A[i, _A_PMIN] = prog
        u = cw * G[i, 0] + cx * G[i, 1] + cy * G[i, 2] + cz * G[i, 3]
        v = cw * G[i, 11] + cx * G[i, 12] + cy * G[i, 13] + cz * G[i, 14]
        o0 = cw - u * G[i, 0] - v * G[i, 11]
        o1 = cx - u * G[i, 1] - v * G[i, 12]
        o2 = cy - u * G[i, 2] - v * G[i, 13]
        o3 = cz - u * G[i, 3] - v * G[i, 14]
        off = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2 + o3 * o3)
        if off > A[i, _A_OFF]:
            A[i, _A_OFF] = off
        r = math.sqrt(w[0, i] * w[0, i] + w[1, i] * w[1, i] + w[2, i] * w[2, i])
        if r > A[i, _A_PEAK]:
            A[i, _A_PEAK] = r
        if A[i, _A_LAST] == k - 1:
            A[i, _A_ENEXT] = err
        if err > band:
            A[i, _A_LAST] = k
            A[i, _A_EOUT] = err
        A[i, _A_ERR] = err


_METRICS: Any = None


def compiled_metrics() -> Any:
    """The compiled :func:`_metrics_py` (None without numba)."""
    global _METRICS
    if _METRICS is None and _compiled() is not None:
        import numba  # type: ignore[import-not-found, import-untyped, unused-ignore]

        _METRICS = numba.njit(nogil=True, cache=True, error_model="numpy")(_metrics_py)
    return _METRICS
