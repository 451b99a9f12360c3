"""The compiled road of :mod:`fc.control.px4.vector`: one PX4 cycle (gyro filters, attitude
control, rate control, yaw low pass, sequential desaturation, motor output) for N vehicles in
one numba kernel, per vehicle in one pass, on the numpy road's state, filter coefficients and
constants (the same arrays, the same rows).

:func:`_cycle_py` is the numpy road's stages (``_gyro_filter``, ``_attitude``,
``_rate_control``, the yaw low pass, ``_setpoints`` with ``_gain``/``_desaturate``,
``_unallocated``, ``_thrust_model``) as scalar code, which is what they vectorise: the scalar
chain's operations in its order. Held bit for bit to the numpy road (tests/test_px4_vector.py).
What is shared by all vehicles (the gyro clock, filter design, the 5 ms status timer) stays in
:class:`fc.control.px4.vector.VectorPx4Chain`, which :class:`CompiledPx4Chain` extends.

Needs numba (the extras ``fast`` / ``campaign``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from fc.control.compiled import LazyKernel
from fc.control.px4 import vector as _v
from fc.control.px4.allocation import _FLT_EPSILON, _WEAK_DESAT, MINIMUM_YAW_MARGIN
from fc.control.px4.rate import _I_FACTOR_RATE
from fc.control.px4.vector import F64, B, VectorPx4Chain
from fc.params.table import AttitudeParams

__all__ = ["CompiledPx4Chain", "compiled_available"]

# row numbers as plain ints (numba reads module globals as constants)
_LP_D1, _LP_D2, _N0X1, _N1X1, _ACC, _PREV, _INT = (_v._LP_D1, _v._LP_D2, _v._N0X1, _v._N1X1,
                                                    _v._ACC, _v._PREV, _v._INT)
_N0INIT, _N1INIT, _SATP, _SATN, _YAWLP, _YAWALPHA = (_v._N0INIT, _v._N1INIT, _v._SATP,
                                                     _v._SATN, _v._YAWLP, _v._YAWALPHA)
_LPB0, _LPB1, _LPB2, _LPA1, _LPA2, _N0B0, _N1B0, _ACCALPHA = (_v._LPB0, _v._LPB1, _v._LPB2,
                                                             _v._LPA1, _v._LPA2, _v._N0B0,
                                                             _v._N1B0, _v._ACCALPHA)
_KX, _YAWW, _LIMX, _GPX, _GIX, _GDX, _GFX, _ILX = (_v._KX, _v._YAWW, _v._LIMX, _v._GPX,
                                                   _v._GIX, _v._GDX, _v._GFX, _v._ILX)
_YAWTAU, _THRFAC, _AIRMODE, _COL, _EFF, _SCALE = (_v._YAWTAU, _v._THRFAC, _v._AIRMODE,
                                                  _v._COL, _v._EFF, _v._SCALE)
_EPS = _FLT_EPSILON
_WEAK = _WEAK_DESAT
_YAW_HI = 1.0 + MINIMUM_YAW_MARGIN
_IFR = _I_FACTOR_RATE
_ROLL, _PITCH, _YAW, _TZ = 0, 1, 2, 5


def _notch(S: Any, F: Any, i: int, ax: int, x: float, xr: int, init: int, b0: int) -> float:
    """``_notch`` for vehicle ``i``, axis ``ax`` (its notch is on)."""
    c0, c1, c2, a1, a2 = F[b0, i], F[b0 + 1, i], F[b0 + 2, i], F[b0 + 3, i], F[b0 + 4, i]
    if S[init + ax, i] <= 0.0:
        xs = x if math.isfinite(x) else 0.0
        ys = xs * (c0 + c1 + c2) / (1.0 + a1 + a2)
        if not math.isfinite(ys):
            ys = 0.0
        S[xr + ax, i] = xs
        S[xr + 3 + ax, i] = xs
        S[xr + 6 + ax, i] = ys
        S[xr + 9 + ax, i] = ys
        S[init + ax, i] = 1.0
    x1, x2, y1, y2 = S[xr + ax, i], S[xr + 3 + ax, i], S[xr + 6 + ax, i], S[xr + 9 + ax, i]
    out = c0 * x + c1 * x1 + c2 * x2 - a1 * y1 - a2 * y2
    S[xr + 3 + ax, i] = x1
    S[xr + ax, i] = x
    S[xr + 9 + ax, i] = y1
    S[xr + 6 + ax, i] = out
    return out


def _clamp(x: float, lo: float, hi: float) -> float:
    m = lo if lo > x else x
    return hi if hi < m else m


def _qmul(aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float,
          bz: float) -> tuple[float, float, float, float]:
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _canonical(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    first = x if x != 0.0 else (y if y != 0.0 else z)
    if w < 0.0 or (w == 0.0 and first < 0.0):
        return -w + 0.0, -x + 0.0, -y + 0.0, -z + 0.0
    return w + 0.0, x + 0.0, y + 0.0, z + 0.0


def _gain(P: Any, i: int, b: int, u0: float, u1: float, u2: float, u3: float,
          hi: float) -> float:
    """``_gain`` for vehicle ``i`` along the mix column starting at row ``b``."""
    k_min = 0.0
    k_max = 0.0
    for r in range(4):
        v = P[b + r, i]
        if abs(v) < _WEAK:
            continue
        ur = u0 if r == 0 else (u1 if r == 1 else (u2 if r == 2 else u3))
        if ur < 0.0:
            k = -ur / v
            if k < k_min:
                k_min = k
            if k > k_max:
                k_max = k
        if ur > hi:
            k = (hi - ur) / v
            if k < k_min:
                k_min = k
            if k > k_max:
                k_max = k
    return k_min + k_max


def _desat(P: Any, i: int, axis: int, u0: float, u1: float, u2: float, u3: float, hi: float,
           inc_only: bool) -> tuple[float, float, float, float]:
    """desaturateActuators for vehicle ``i`` along mix column ``axis``."""
    b = _COL + 4 * axis
    g = _gain(P, i, b, u0, u1, u2, u3, hi)
    if inc_only and g < 0.0:
        return u0, u1, u2, u3
    u0 = u0 + g * P[b, i]
    u1 = u1 + g * P[b + 1, i]
    u2 = u2 + g * P[b + 2, i]
    u3 = u3 + g * P[b + 3, i]
    g = 0.5 * _gain(P, i, b, u0, u1, u2, u3, hi)
    return (u0 + g * P[b, i], u1 + g * P[b + 1, i], u2 + g * P[b + 2, i],
            u3 + g * P[b + 3, i])


def _thr(u: float, a: float) -> float:
    if not (_EPS < a <= 1.0):
        return u
    b = 1.0 - a
    t1 = b / (2.0 * a)
    t2 = b * b / (4.0 * a * a)
    if u > _EPS:
        return -t1 + math.sqrt(t2 + u / a)
    if u < -_EPS:
        return t1 - math.sqrt(t2 - u / a)
    return u


def _cycle_py(q: Any, gyro: Any, qt: Any, col: Any, inv_dt: float, dt_r: float,
              apply_flags: bool, flags: Any, S: Any, F: Any, P: Any, lo: int, hi: int,
              motors: Any, un: Any, ach: Any, diag: Any, two: float) -> None:
    """One cycle for vehicles ``lo .. hi-1`` (unit quaternions, finite gyro: the caller's
    checks). ``diag`` (9, N): rate, rate_sp, torque. ``two`` is 2.0, passed in so that the
    compiler cannot turn ``pow(x, 2)`` into ``x * x``: CPython's ``x ** 2`` is libm's ``pow``,
    which differs from ``x * x`` in the last bit for about 1 in 1,300 values here."""
    for i in range(lo, hi):
        # -- _gyro_filter
        rate = [0.0, 0.0, 0.0]
        for ax in range(3):
            x = gyro[ax, i]
            if F[_N0B0 + 5, i] > 0.0:
                x = _notch(S, F, i, ax, x, _N0X1, _N0INIT, _N0B0)
            if F[_N1B0 + 5, i] > 0.0:
                x = _notch(S, F, i, ax, x, _N1X1, _N1INIT, _N1B0)
            d1, d2 = S[_LP_D1 + ax, i], S[_LP_D2 + ax, i]
            d0 = x - d1 * F[_LPA1, i] - d2 * F[_LPA2, i]
            r = d0 * F[_LPB0, i] + d1 * F[_LPB1, i] + d2 * F[_LPB2, i]
            S[_LP_D2 + ax, i] = d1
            S[_LP_D1 + ax, i] = d0
            st = S[_ACC + ax, i]
            a = st + F[_ACCALPHA, i] * ((r - S[_PREV + ax, i]) * inv_dt - st)
            S[_ACC + ax, i] = a
            S[_PREV + ax, i] = r
            rate[ax] = r
        # -- _attitude
        w, x, y, z = q[0, i], q[1, i], q[2, i], q[3, i]
        dw, dx, dy, dz = qt[0, i], qt[1, i], qt[2, i], qt[3, i]
        e0, e1, e2 = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z
        f0 = 2.0 * (dx * dz + dw * dy)
        f1 = 2.0 * (dy * dz - dw * dx)
        f2 = dw * dw - dx * dx - dy * dy + dz * dz
        cx = e1 * f2 - e2 * f1
        cy = e2 * f0 - e0 * f2
        cz = e0 * f1 - e1 * f0
        d = e0 * f0 + e1 * f1 + e2 * f2
        if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and d < 0.0:
            a0, a1, a2 = abs(e0), abs(e1), abs(e2)
            if a0 < a1:
                o0, o1, o2 = (1.0, 0.0, 0.0) if a0 < a2 else (0.0, 0.0, 1.0)
            else:
                o0, o1, o2 = (0.0, 1.0, 0.0) if a1 < a2 else (0.0, 0.0, 1.0)
            cx = e1 * o2 - e2 * o1
            cy = e2 * o0 - e0 * o2
            cz = e0 * o1 - e1 * o0
            rw = 0.0
        else:
            n2 = (math.pow(e0, two) + math.pow(e1, two) + math.pow(e2, two)) * (
                math.pow(f0, two) + math.pow(f1, two) + math.pow(f2, two))
            rw = d + math.sqrt(n2)
        nn = math.sqrt(rw * rw + cx * cx + cy * cy + cz * cz)
        r0, r1, r2, r3 = rw / nn, cx / nn, cy / nn, cz / nn
        if abs(r1) > 1.0 - 1e-5 or abs(r2) > 1.0 - 1e-5:
            r0, r1, r2, r3 = dw, dx, dy, dz
        else:
            r0, r1, r2, r3 = _qmul(r0, r1, r2, r3, w, x, y, z)
        m0, m1, m2, m3 = _qmul(r0, -r1, -r2, -r3, dw, dx, dy, dz)
        m0, m1, m2, m3 = _canonical(m0, m1, m2, m3)
        mw = _clamp(m0, -1.0, 1.0)
        mz = _clamp(m3, -1.0, 1.0)
        yw = P[_YAWW, i]
        n0, n1, n2_, n3 = _qmul(r0, r1, r2, r3, math.cos(yw * math.acos(mw)), 0.0, 0.0,
                                math.sin(yw * math.asin(mz)))
        qe0, qe1, qe2, qe3 = _qmul(w, -x, -y, -z, n0, n1, n2_, n3)
        qe0, qe1, qe2, qe3 = _canonical(qe0, qe1, qe2, qe3)
        sp = [_clamp(2.0 * qe1 * P[_KX, i], -P[_LIMX, i], P[_LIMX, i]),
              _clamp(2.0 * qe2 * P[_KX + 1, i], -P[_LIMX + 1, i], P[_LIMX + 1, i]),
              _clamp(2.0 * qe3 * P[_KX + 2, i], -P[_LIMX + 2, i], P[_LIMX + 2, i])]
        # -- the allocator's last status, then _rate_control
        if apply_flags:
            for ax in range(3):
                S[_SATP + ax, i] = flags[ax, i]
                S[_SATN + ax, i] = flags[3 + ax, i]
        tq = [0.0, 0.0, 0.0]
        for ax in range(3):
            integ = S[_INT + ax, i]
            e = sp[ax] - rate[ax]
            tq[ax] = (P[_GPX + ax, i] * e + integ - P[_GDX + ax, i] * S[_ACC + ax, i]
                      + P[_GFX + ax, i] * sp[ax])
            ei = e
            if S[_SATP + ax, i] > 0.0 and 0.0 < ei:
                ei = 0.0
            if S[_SATN + ax, i] > 0.0 and 0.0 > ei:
                ei = 0.0
            fi = ei / _IFR
            fi = 1.0 - fi * fi
            if not fi > 0.0:
                fi = 0.0
            v = integ + fi * P[_GIX + ax, i] * ei * dt_r
            if math.isfinite(v):
                lim = P[_ILX + ax, i]
                S[_INT + ax, i] = _clamp(v, -lim, lim)
        # -- the yaw torque's low pass
        den = P[_YAWTAU, i] + dt_r
        if den > _EPS:
            S[_YAWALPHA, i] = dt_r / den
        tz = S[_YAWLP, i] + S[_YAWALPHA, i] * (tq[2] - S[_YAWLP, i])
        S[_YAWLP, i] = tz
        t0 = tq[0] if math.isfinite(tq[0]) else 0.0
        t1 = tq[1] if math.isfinite(tq[1]) else 0.0
        t2 = tz if math.isfinite(tz) else 0.0
        c = col[i]
        thrust = _clamp(c, 0.0, 1.0) if math.isfinite(c) else 0.0
        tzc = -thrust
        # -- _setpoints (thrust x and y are 0: skipped as there)
        u0 = u1 = u2 = u3 = 0.0
        for j, vj in ((_ROLL, t0), (_PITCH, t1), (_TZ, tzc)):
            if vj != 0.0:
                b = _COL + 4 * j
                u0 = u0 + P[b, i] * vj
                u1 = u1 + P[b + 1, i] * vj
                u2 = u2 + P[b + 2, i] * vj
                u3 = u3 + P[b + 3, i] * vj
        by = _COL + 4 * _YAW
        mode = P[_AIRMODE, i]
        if mode == 2.0:
            u0 = u0 + P[by, i] * t2
            u1 = u1 + P[by + 1, i] * t2
            u2 = u2 + P[by + 2, i] * t2
            u3 = u3 + P[by + 3, i] * t2
            u0, u1, u2, u3 = _desat(P, i, _TZ, u0, u1, u2, u3, 1.0, False)
            u0, u1, u2, u3 = _desat(P, i, _YAW, u0, u1, u2, u3, 1.0, False)
        else:
            if mode == 1.0:
                u0, u1, u2, u3 = _desat(P, i, _TZ, u0, u1, u2, u3, 1.0, False)
            else:
                u0, u1, u2, u3 = _desat(P, i, _TZ, u0, u1, u2, u3, 1.0, True)
                u0, u1, u2, u3 = _desat(P, i, _ROLL, u0, u1, u2, u3, 1.0, False)
                u0, u1, u2, u3 = _desat(P, i, _PITCH, u0, u1, u2, u3, 1.0, False)
            u0 = u0 + P[by, i] * t2
            u1 = u1 + P[by + 1, i] * t2
            u2 = u2 + P[by + 2, i] * t2
            u3 = u3 + P[by + 3, i] * t2
            u0, u1, u2, u3 = _desat(P, i, _YAW, u0, u1, u2, u3, _YAW_HI, False)
            u0, u1, u2, u3 = _desat(P, i, _TZ, u0, u1, u2, u3, 1.0, True)
        # -- the clip, _unallocated, _thrust_model
        mo0 = 0.0 if u0 < 0.0 else (1.0 if u0 > 1.0 else u0)
        mo1 = 0.0 if u1 < 0.0 else (1.0 if u1 > 1.0 else u1)
        mo2 = 0.0 if u2 < 0.0 else (1.0 if u2 > 1.0 else u2)
        mo3 = 0.0 if u3 < 0.0 else (1.0 if u3 > 1.0 else u3)
        tt = (t0, t1, t2)
        for r in range(3):
            b = _EFF + 4 * r
            s = 0.0 + P[b, i] * mo0 + P[b + 1, i] * mo1 + P[b + 2, i] * mo2 + P[b + 3, i] * mo3
            un[r, i] = tt[r] - s * P[_SCALE + r, i]
        ach[i] = un[0, i] * un[0, i] + un[1, i] * un[1, i] + un[2, i] * un[2, i] < 1e-6
        fac = P[_THRFAC, i]
        motors[0, i] = _thr(mo0, fac)
        motors[1, i] = _thr(mo1, fac)
        motors[2, i] = _thr(mo2, fac)
        motors[3, i] = _thr(mo3, fac)
        for ax in range(3):
            diag[ax, i] = rate[ax]
            diag[3 + ax, i] = sp[ax]
            diag[6 + ax, i] = tt[ax]


_KERNEL = LazyKernel(
    globals(), ("_notch", "_clamp", "_qmul", "_canonical", "_gain", "_desat", "_thr"), "_cycle_py")


def _compiled() -> Any:
    """The kernel compiled once per process (cached on disk), or ``None`` without numba."""
    return _KERNEL.get()


def compiled_available() -> bool:
    """Whether numba is installed (and not switched off by ``SITL_BATCH_NUMBA=0``)."""
    return _compiled() is not None


class CompiledPx4Chain(VectorPx4Chain):
    """:class:`fc.control.px4.vector.VectorPx4Chain` with its per-vehicle cycle in the compiled
    kernel (the same state, the same results bit for bit).

    Raises:
        ValueError: if numba is not installed, or a parameter set is not ATT_CONTROLLER 1.
    """

    def __init__(self, params: Sequence[AttitudeParams]) -> None:
        k = _compiled()
        if k is None:
            raise ValueError("the compiled PX4 chain needs numba (pip install -e '.[fast]')")
        self._kern = k
        super().__init__(params)
        self._diag = np.zeros((9, self.n))

    def _cycle(self, q: F64, gyro: F64, qt: F64, dt_c: float, dt_r: float, col: F64,
               apply_flags: bool) -> tuple[F64, F64, B]:
        n = self.n
        motors = np.empty((4, n))
        un = np.empty((3, n))
        ach = np.empty(n, dtype=np.bool_)
        self._kern(np.ascontiguousarray(q), np.ascontiguousarray(gyro),
                   np.ascontiguousarray(qt), np.ascontiguousarray(col), 1.0 / dt_c, dt_r,
                   apply_flags, self._flags, self.S, self.F, self.P, 0, n, motors, un, ach,
                   self._diag, 2.0)
        d = self._diag
        self.rate, self.rate_sp, self.torque_sp = d[0:3].copy(), d[3:6].copy(), d[6:9].copy()
        return motors, un, ach
