"""PX4 v1.16.1's multicopter chain (:class:`fc.control.px4.chain.Px4Chain`) for N vehicles at
once, in numpy: gyro pipeline, attitude control, rate control, yaw-torque low pass, sequential
desaturation, motor output, each vehicle with its own parameters.

Every stage is the scalar code's operations in the scalar code's order on rows of N values
(``(3, N)`` vectors, ``(4, N)`` quaternions, body->world, NED/FRD, SI), so a vehicle flies the
scalar chain's flight bit for bit (tests/test_px4_vector.py holds it to that):

- a scalar branch per vehicle becomes a mask: the value is computed for every vehicle and
  ``np.where`` keeps it where the branch is taken (opposite thrust axes in ``Quat(src, dst)``,
  the per-actuator votes of ``computeDesaturationGain``, ``increase_only`` on the thrust column,
  the saturation flags of the integrator, the notch's first sample, ...);
- ``MC_AIRMODE`` changes the *sequence* of desaturations, so its vehicles are grouped: each
  airmode present runs its sequence on its own columns;
- Python's ``min(a, b)`` / ``max(a, b)`` are written ``where(b < a, b, a)`` /
  ``where(b > a, b, a)`` (the same winner on ties, signed zeros and NaN), sums in the scalar
  code's order;
- what is not per-vehicle arithmetic stays the scalar code: the constants come from the scalar
  objects themselves (:class:`~fc.control.px4.attitude.AttitudeControl`,
  :class:`~fc.control.px4.rate.RateControl`,
  :class:`~fc.control.px4.allocation.SequentialDesaturation`), the filters are *designed* by
  the scalar filter classes of :mod:`fc.estimation.gyro_filters` (one designer per distinct
  parameter set; only their coefficients are used here), and the clocks that every vehicle
  shares (the gyro's mean interval and sample rate, the allocator's 5 ms status timer) are
  plain Python floats, since all vehicles step with one ``dt``.

The compiled road (:mod:`fc.control.px4.vector_compiled`) is the same arithmetic in one numba
kernel on the same state; it is held bit for bit to this one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fc.control.px4.allocation import (
    _FLT_EPSILON,
    _WEAK_DESAT,
    MINIMUM_YAW_MARGIN,
    PITCH,
    ROLL,
    THRUST_Z,
    YAW,
    SequentialDesaturation,
)
from fc.control.px4.attitude import AttitudeControl
from fc.control.px4.chain import (
    _GYRO_DT_MAX,
    _GYRO_DT_MIN,
    _RATE_DT_MAX,
    _RATE_DT_MIN,
    _STATUS_INTERVAL_S,
    collective_command,
)
from fc.control.px4.rate import _I_FACTOR_RATE, RateControl
from fc.estimation.gyro_filters import AlphaFilter, LowPassFilter2p, NotchFilter
from fc.params.table import AttitudeParams

__all__ = ["VectorAllocator", "VectorPx4Chain", "vector_collective"]

F64 = NDArray[np.float64]
B = NDArray[np.bool_]

# rows of the state S (rows, N): one array that both roads share
(_LP_D1, _LP_D2, _N0X1, _N0X2, _N0Y1, _N0Y2, _N1X1, _N1X2, _N1Y1, _N1Y2, _ACC, _PREV,
 _INT) = (3 * k for k in range(13))
_N0INIT, _N1INIT, _SATP, _SATN = 39, 42, 45, 48  # 0/1 flags, x y z
_YAWLP, _YAWALPHA = 51, 52  # the yaw-torque AlphaFilter: state and alpha
_S_ROWS = 53
# rows of the filter coefficients F (rows, N), written by the designers
(_LPB0, _LPB1, _LPB2, _LPA1, _LPA2, _N0B0, _N0B1, _N0B2, _N0A1, _N0A2, _N0ON, _N1B0, _N1B1,
 _N1B2, _N1A1, _N1A2, _N1ON, _ACCALPHA) = range(18)
_F_ROWS = 18
# rows of the constants P (rows, N)
(_KX, _KY, _KZ, _YAWW, _LIMX, _LIMY, _LIMZ, _GPX, _GPY, _GPZ, _GIX, _GIY, _GIZ, _GDX, _GDY,
 _GDZ, _GFX, _GFY, _GFZ, _ILX, _ILY, _ILZ, _YAWTAU, _THRFAC, _AIRMODE) = range(25)
_COL = 25  # mix columns: 6 x 4 (axis-major: _COL + 4 * axis + motor)
_EFF = _COL + 24  # effectiveness rows 0..2 (roll, pitch, yaw torque): 3 x 4
_SCALE = _EFF + 12  # scale of roll, pitch, yaw
_P_ROWS = _SCALE + 3


def _pick_min(a: Any, b: Any) -> Any:
    """Python's ``min(a, b)``: ``a`` unless ``b < a``."""
    return np.where(b < a, b, a)


def _pick_max(a: Any, b: Any) -> Any:
    """Python's ``max(a, b)``: ``a`` unless ``b > a``."""
    return np.where(b > a, b, a)


def _clamp(x: Any, lo: Any, hi: Any) -> Any:
    """``min(max(x, lo), hi)`` as the scalar code writes it."""
    return _pick_min(_pick_max(x, lo), hi)


def _unique(params: Sequence[AttitudeParams]) -> tuple[list[AttitudeParams], NDArray[np.int64]]:
    """The distinct parameter objects and each vehicle's index into them (by identity: a
    campaign's vehicles share a handful of objects)."""
    seen: dict[int, int] = {}
    uniq: list[AttitudeParams] = []
    idx = np.empty(len(params), dtype=np.int64)
    for i, p in enumerate(params):
        j = seen.get(id(p))
        if j is None:
            j = seen[id(p)] = len(uniq)
            uniq.append(p)
        idx[i] = j
    return uniq, idx


def _constants(params: Sequence[AttitudeParams]) -> tuple[F64, list[SequentialDesaturation],
                                                         NDArray[np.int64]]:
    """The constants P (rows, N), read from the scalar objects of each distinct parameter set,
    the allocators, and each vehicle's index into them."""
    uniq, idx = _unique(params)
    cols = np.empty((_P_ROWS, len(uniq)))
    allocs = []
    for j, p in enumerate(uniq):
        att, rate, al = AttitudeControl(p), RateControl(p), SequentialDesaturation(p)
        if al.n != 4:
            raise ValueError("the chain drives a quadrotor (4 rotors)")
        yaw = AlphaFilter()
        yaw.set_cutoff(p.px4_yaw_tq_cutoff_hz)
        c = cols[:, j]
        c[_KX:_KZ + 1] = att.gain
        c[_YAWW] = att.yaw_weight
        c[_LIMX:_LIMZ + 1] = att.rate_limit
        c[_GPX:_GPZ + 1] = rate.gain_p
        c[_GIX:_GIZ + 1] = rate.gain_i
        c[_GDX:_GDZ + 1] = rate.gain_d
        c[_GFX:_GFZ + 1] = rate.gain_ff
        c[_ILX:_ILZ + 1] = rate.lim_int
        c[_YAWTAU] = yaw.time_constant_s
        c[_THRFAC] = p.px4_thr_mdl_fac
        c[_AIRMODE] = al.airmode
        for ax in range(6):
            c[_COL + 4 * ax:_COL + 4 * ax + 4] = al.column(ax)
        for r in range(3):
            c[_EFF + 4 * r:_EFF + 4 * r + 4] = al._eff[r]
        c[_SCALE:_SCALE + 3] = al._scale[:3]
        allocs.append(al)
    return np.ascontiguousarray(cols[:, idx]), allocs, idx


class VectorAllocator:
    """PX4's sequential desaturation (:class:`~fc.control.px4.allocation.SequentialDesaturation`)
    for N vehicles, each with its own mix and ``MC_AIRMODE``. :meth:`allocate` is pure."""

    def __init__(self, params: Sequence[AttitudeParams]) -> None:
        if len(params) == 0:
            raise ValueError("no vehicles")
        self.P, _, _ = _constants(params)
        self.n = len(params)
        self._modes = {int(m): np.flatnonzero(self.P[_AIRMODE] == m)
                       for m in np.unique(self.P[_AIRMODE])}

    def col(self, axis: int) -> F64:
        """The mix column of normalized control ``axis``: ``(4, N)``."""
        return self.P[_COL + 4 * axis:_COL + 4 * axis + 4]

    def setpoints(self, control: F64) -> F64:
        """The desaturated setpoints ``(4, N)`` for the controls ``(6, N)``, before the clip."""
        u = np.zeros((4, self.n))
        for mode, ix in self._modes.items():
            full = len(ix) == self.n
            c = control if full else control[:, ix]
            cols = self.P[_COL:_COL + 24] if full else self.P[_COL:_COL + 24, ix]
            u_m = _setpoints(c, cols.reshape(6, 4, -1), mode)
            if full:
                u = u_m
            else:
                u[:, ix] = u_m
        return u

    def allocate(self, control: F64) -> tuple[F64, F64, B]:
        """``(motors, unallocated, achieved)``: the motors ``(4, N)`` in [0, 1], the
        unallocated roll/pitch/yaw torque ``(3, N)`` and PX4's ``torque achieved`` ``(N,)``,
        as :meth:`SequentialDesaturation.allocate` for each vehicle.

        Raises:
            ValueError: if ``control`` is not ``(6, N)`` finite values.
        """
        control = np.asarray(control, dtype=np.float64)
        if control.shape != (6, self.n) or not np.all(np.isfinite(control)):
            raise ValueError(f"allocation input must be (6, {self.n}) finite numbers")
        u = self.setpoints(control)
        m = np.where(u < 0.0, 0.0, np.where(u > 1.0, 1.0, u))
        un, ach = _unallocated(self.P, m, control)
        return m, un, ach


def _unallocated(P: F64, m: F64, control: F64) -> tuple[F64, B]:
    """``sp - (E m) .* scale`` for roll, pitch, yaw and PX4's ``|.|^2 < 1e-6``."""
    un = np.empty((3, m.shape[1]))
    for r in range(3):
        e = P[_EFF + 4 * r:_EFF + 4 * r + 4]
        s = 0.0 + e[0] * m[0] + e[1] * m[1] + e[2] * m[2] + e[3] * m[3]  # sum() from int 0
        un[r] = control[r] - s * P[_SCALE + r]
    ach = un[0] * un[0] + un[1] * un[1] + un[2] * un[2] < 1e-6
    return un, ach


def _gain(vec: F64, u: F64, hi: float) -> F64:
    """computeDesaturationGain for every vehicle: ``k_min + k_max``; actuators with
    ``|vec| < 0.2`` do not vote."""
    n = u.shape[1]
    k_min = np.zeros(n)
    k_max = np.zeros(n)
    for i in range(4):
        v = vec[i]
        vote = ~(np.abs(v) < _WEAK_DESAT)
        vs = np.where(vote, v, 1.0)  # no division by a non-voting (maybe zero) entry
        ui = u[i]
        lo_out = vote & (ui < 0.0)
        k = -ui / vs
        k_min = np.where(lo_out & (k < k_min), k, k_min)
        k_max = np.where(lo_out & (k > k_max), k, k_max)
        hi_out = vote & (ui > hi)
        k = (hi - ui) / vs
        k_min = np.where(hi_out & (k < k_min), k, k_min)
        k_max = np.where(hi_out & (k > k_max), k, k_max)
    out: F64 = k_min + k_max
    return out


def _desaturate(u: F64, vec: F64, hi: float = 1.0) -> F64:
    """desaturateActuators on every vehicle: the balancing gain, then half the gain left."""
    u1 = u + _gain(vec, u, hi) * vec
    out: F64 = u1 + (0.5 * _gain(vec, u1, hi)) * vec
    return out


def _setpoints(control: F64, cols: F64, airmode: int) -> F64:
    """:meth:`SequentialDesaturation.setpoints` for vehicles of one ``airmode``; ``cols``
    ``(6, 4, n)``."""
    u = np.zeros((4, control.shape[1]))
    for j in (ROLL, PITCH, 3, 4, THRUST_Z):
        v = control[j]
        u = np.where(v != 0.0, u + cols[j] * v, u)
    cy, cz = cols[YAW], cols[THRUST_Z]
    if airmode == 2:
        u = u + cy * control[YAW]
        u = _desaturate(u, cz)
        return _desaturate(u, cy)
    if airmode == 1:
        u = _desaturate(u, cz)
    else:
        u = _desaturate_inc(u, cz)
        u = _desaturate(u, cols[ROLL])
        u = _desaturate(u, cols[PITCH])
    u = u + cy * control[YAW]
    u = _desaturate(u, cy, hi=1.0 + MINIMUM_YAW_MARGIN)
    return _desaturate_inc(u, cz)


def _desaturate_inc(u: F64, vec: F64) -> F64:
    """desaturateActuators with ``increase_only`` (the thrust column: only less thrust): the
    vehicles whose balancing gain is negative keep their setpoints."""
    g = _gain(vec, u, 1.0)
    u1 = u + g * vec
    u2 = u1 + (0.5 * _gain(vec, u1, 1.0)) * vec
    out: F64 = np.where(g < 0.0, u, u2)
    return out


def vector_collective(params: Sequence[AttitudeParams], thrust_fraction: F64) -> F64:
    """:func:`fc.control.px4.chain.collective_command` for each vehicle."""
    return np.array([collective_command(p, float(f))
                     for p, f in zip(params, thrust_fraction, strict=True)])


class _Designers:
    """The scalar filters that design each distinct parameter set's gyro filters (their
    coefficients only; the signal state lives in the vector state)."""

    def __init__(self, uniq: list[AttitudeParams]) -> None:
        self.params = uniq
        self.lp = [LowPassFilter2p() for _ in uniq]
        self.nf0 = [NotchFilter() for _ in uniq]
        self.nf1 = [NotchFilter() for _ in uniq]
        self.acc = [AlphaFilter() for _ in uniq]

    def design(self, fs: float) -> tuple[F64, NDArray[np.bool_]]:
        """GyroPipeline._reset_filters' design at ``fs`` for every set: the coefficients
        ``(_F_ROWS, sets)`` and, per set, whether the acceleration filter is reset (on its last
        value) or left with alpha 1."""
        f = np.zeros((_F_ROWS, len(self.params)))
        reset_acc = np.zeros(len(self.params), dtype=bool)
        for j, p in enumerate(self.params):
            lp = self.lp[j]
            lp.set_cutoff_frequency(fs, p.px4_gyro_cutoff_hz)
            (f[_LPB0, j], f[_LPB1, j], f[_LPB2, j]), (f[_LPA1, j], f[_LPA2, j]) = lp.coefficients
            for nf, fr, bw, b0 in ((self.nf0[j], p.px4_gyro_nf0_frq_hz, p.px4_gyro_nf0_bw_hz,
                                    _N0B0),
                                   (self.nf1[j], p.px4_gyro_nf1_frq_hz, p.px4_gyro_nf1_bw_hz,
                                    _N1B0)):
                nf.set_parameters(fs, fr, bw)
                nf.reset()
                (f[b0, j], f[b0 + 1, j], f[b0 + 2, j]), (f[b0 + 3, j], f[b0 + 4, j]) = \
                    nf.coefficients
                f[b0 + 5, j] = 1.0 if nf.notch_freq_hz > 0.0 else 0.0
            acc = self.acc[j]
            if p.px4_dgyro_cutoff_hz > 0.0 and acc.set_cutoff_freq(fs, p.px4_dgyro_cutoff_hz):
                reset_acc[j] = True
            else:
                acc.set_alpha(1.0)
            f[_ACCALPHA, j] = acc.alpha
        return f, reset_acc


class VectorPx4Chain:
    """:class:`fc.control.px4.chain.Px4Chain` for N vehicles (see the module docstring):
    ``update`` takes ``(4, N)`` attitudes and targets, ``(3, N)`` raw gyro, one ``dt`` and the
    ``(N,)`` normalized collective, and returns the ``(4, N)`` motor commands.

    After :meth:`update`: ``rate`` and ``rate_sp`` (rad/s), ``torque_sp`` (normalized, after
    the yaw low pass), ``unallocated`` ``(3, N)`` and ``achieved`` ``(N,)`` of the last cycle.
    """

    def __init__(self, params: Sequence[AttitudeParams]) -> None:
        if len(params) == 0:
            raise ValueError("no vehicles")
        if any(p.controller != 1 for p in params):
            raise ValueError("the vector PX4 chain flies ATT_CONTROLLER = 1 parameter sets only")
        self.n = len(params)
        self.params = list(params)
        self.P, _, self._set = _constants(params)
        uniq, _ = _unique(params)
        self._designers = _Designers(uniq)
        self._modes = {int(m): np.flatnonzero(self.P[_AIRMODE] == m)
                       for m in np.unique(self.P[_AIRMODE])}
        self._thr_model = bool(np.any((self.P[_THRFAC] > _FLT_EPSILON)
                                      & (self.P[_THRFAC] <= 1.0)))
        self.reset()

    # -- state -------------------------------------------------------------------------------
    def reset(self) -> None:
        """Disarm/arm (Px4Chain.reset): integrator, filters, the yaw low pass, the status."""
        old = getattr(self, "S", None)
        self.S = np.zeros((_S_ROWS, self.n))
        if old is not None:  # the acceleration filters keep their state (as the scalar ones)
            self.S[_ACC:_ACC + 3] = old[_ACC:_ACC + 3]
        self._last_acc_zero = True
        self.F = np.zeros((_F_ROWS, self.n))
        self.F[_LPB0] = self.F[_N0B0] = self.F[_N1B0] = 1.0  # disabled filters pass through
        self._sample_rate_hz = 0.0
        self._dt_mean = 0.0
        self._t = 0.0
        self._t_status = -math.inf
        self._pending = False
        self._flags = np.zeros((6, self.n))
        self.rate = np.zeros((3, self.n))
        self.rate_sp = np.zeros((3, self.n))
        self.torque_sp = np.zeros((3, self.n))
        self.unallocated = np.zeros((3, self.n))
        self.achieved = np.ones(self.n, dtype=bool)

    @property
    def integral(self) -> F64:
        """The rate integrators ``(3, N)``, normalized torque."""
        out: F64 = self.S[_INT:_INT + 3].copy()
        return out

    def _gyro_clock(self, gyro: F64, dt: float) -> float:
        """The shared sample clock of VehicleAngularVelocity: redesign (and reset) the filters
        on the first sample and when the mean rate moves by more than 1 %; returns the clamped
        interval."""
        dt_c = min(max(dt, _GYRO_DT_MIN), _GYRO_DT_MAX)
        redesign = False
        if self._sample_rate_hz <= 0.0:
            self._dt_mean = dt_c
            self._sample_rate_hz = 1.0 / dt_c
            redesign = True
        else:
            self._dt_mean += 0.02 * (dt_c - self._dt_mean)
            fs = 1.0 / self._dt_mean
            if abs(fs - self._sample_rate_hz) > 0.01 * fs:
                self._sample_rate_hz = fs
                redesign = True
        if redesign:
            self._reset_filters(gyro)
        return dt_c

    def _reset_filters(self, raw: F64) -> None:
        f, reset_acc = self._designers.design(self._sample_rate_hz)
        self.F = np.ascontiguousarray(f[:, self._set])
        S, F = self.S, self.F
        # LowPassFilter2p.reset(raw): steady state, then one apply
        x = np.where(np.isfinite(raw), raw, 0.0)
        a1, a2 = F[_LPA1], F[_LPA2]
        k = 1.0 + a1 + a2
        with np.errstate(divide="ignore", invalid="ignore"):
            d = x / k
        d = np.where(np.abs(k) > _FLT_EPSILON, np.where(np.isfinite(d), d, x), x)
        d0 = x - d * a1 - d * a2
        S[_LP_D2:_LP_D2 + 3] = d
        S[_LP_D1:_LP_D1 + 3] = d0
        S[_N0INIT:_N0INIT + 3] = 0.0  # notches: restart on their next sample
        S[_N1INIT:_N1INIT + 3] = 0.0
        # the acceleration filter restarts on the last acceleration: its own state, or 0 right
        # after reset() (GyroPipeline.reset forgets it; the filter's state is kept, as there)
        if self._last_acc_zero:
            ra = reset_acc[self._set]
            S[_ACC:_ACC + 3] = np.where(ra, 0.0, S[_ACC:_ACC + 3])
        S[_PREV:_PREV + 3] = raw

    # -- one cycle ---------------------------------------------------------------------------
    def update(self, q: F64, gyro: F64, q_target: F64, dt: float, collective: F64) -> F64:
        """One PX4 cycle for every vehicle (:meth:`Px4Chain.update` with no yaw feed-forward,
        not landed); returns the ``(4, N)`` motor commands.

        Raises:
            ValueError: on a zero or non-finite quaternion (naming the vehicle), a non-finite
                gyro, ``dt`` < 0 or not finite, or arrays of the wrong shape.
        """
        n = self.n
        q = _unit(np.asarray(q, dtype=np.float64), n, "attitude")
        qt = _unit(np.broadcast_to(np.asarray(q_target, dtype=np.float64), (4, n)), n, "target")
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        gyro = np.asarray(gyro, dtype=np.float64)
        if gyro.shape != (3, n) or not np.all(np.isfinite(gyro)):
            raise ValueError(f"gyro must be (3, {n}) finite rates")
        col = np.broadcast_to(np.asarray(collective, dtype=np.float64), (n,))
        dt_c = self._gyro_clock(gyro, dt)
        apply_flags = self._pending
        self._pending = False
        dt_r = min(max(dt, _RATE_DT_MIN), _RATE_DT_MAX)
        motors, un, ach = self._cycle(q, gyro, qt, dt_c, dt_r, col, apply_flags)
        self._last_acc_zero = False
        self._t += dt
        if self._t - self._t_status >= _STATUS_INTERVAL_S - 1e-9:
            self._t_status = self._t
            fl = self._flags
            fl[0:3] = ~ach & (un > _FLT_EPSILON)
            fl[3:6] = ~ach & (un < -_FLT_EPSILON)
            self._pending = True
        self.unallocated, self.achieved = un, ach
        return motors

    def _cycle(self, q: F64, gyro: F64, qt: F64, dt_c: float, dt_r: float, col: F64,
               apply_flags: bool) -> tuple[F64, F64, B]:
        S, F, P = self.S, self.F, self.P
        rate, accel = _gyro_filter(S, F, gyro, 1.0 / dt_c)
        rate_sp = _attitude(P, q, qt)
        if apply_flags:
            S[_SATP:_SATP + 3] = self._flags[0:3]
            S[_SATN:_SATN + 3] = self._flags[3:6]
        tq = _rate_control(S, P, rate, rate_sp, accel, dt_r)
        # the yaw torque's AlphaFilter.update_dt (alpha = dt / (tau + dt); dt_r > eps always)
        tau = P[_YAWTAU]
        den = tau + dt_r
        S[_YAWALPHA] = np.where(den > _FLT_EPSILON, dt_r / den, S[_YAWALPHA])
        tz = S[_YAWLP] + S[_YAWALPHA] * (tq[2] - S[_YAWLP])
        S[_YAWLP] = tz
        torque = np.stack([np.where(np.isfinite(tq[0]), tq[0], 0.0),
                           np.where(np.isfinite(tq[1]), tq[1], 0.0),
                           np.where(np.isfinite(tz), tz, 0.0)])
        thrust = np.where(np.isfinite(col), _clamp(col, 0.0, 1.0), 0.0)
        control = np.zeros((6, self.n))
        control[0:3] = torque
        control[THRUST_Z] = -thrust
        u = np.zeros((4, self.n))
        for mode, ix in self._modes.items():
            if len(ix) == self.n:
                u = _setpoints(control, P[_COL:_COL + 24].reshape(6, 4, -1), mode)
            else:
                u[:, ix] = _setpoints(control[:, ix], P[_COL:_COL + 24, ix].reshape(6, 4, -1),
                                      mode)
        m = np.where(u < 0.0, 0.0, np.where(u > 1.0, 1.0, u))
        un, ach = _unallocated(P, m, control)
        self.rate, self.rate_sp, self.torque_sp = rate, rate_sp, torque
        if self._thr_model:
            m = _thrust_model(m, P[_THRFAC])
        return m, un, ach


def _unit(q: F64, n: int, what: str) -> F64:
    if q.shape != (4, n):
        raise ValueError(f"{what} quaternions must be (4, {n})")
    w, x, y, z = q
    nrm = np.sqrt(w * w + x * x + y * y + z * z)
    bad = ~((nrm > 1e-12) & (nrm < math.inf))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{what} quaternion of vehicle {i} is zero or not finite: {q[:, i]}")
    out: F64 = q / nrm
    return out


def _notch(S: F64, F: F64, x: F64, xr: int, init: int, b0: int) -> F64:
    """NotchFilter.apply on the vehicles whose notch is on (the others pass ``x`` through and
    keep their state)."""
    on = F[b0 + 5] > 0.0
    if not np.any(on):
        return x
    c0, c1, c2, a1, a2 = F[b0], F[b0 + 1], F[b0 + 2], F[b0 + 3], F[b0 + 4]
    x1, x2, y1, y2 = S[xr:xr + 3], S[xr + 3:xr + 6], S[xr + 6:xr + 9], S[xr + 9:xr + 12]
    ini = S[init:init + 3] > 0.0
    xs = np.where(np.isfinite(x), x, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ys = xs * (c0 + c1 + c2) / (1.0 + a1 + a2)
    ys = np.where(np.isfinite(ys), ys, 0.0)
    x1 = np.where(ini, x1, xs)
    x2 = np.where(ini, x2, xs)
    y1 = np.where(ini, y1, ys)
    y2 = np.where(ini, y2, ys)
    out = c0 * x + c1 * x1 + c2 * x2 - a1 * y1 - a2 * y2
    S[xr + 3:xr + 6] = np.where(on, x1, S[xr + 3:xr + 6])
    S[xr:xr + 3] = np.where(on, x, S[xr:xr + 3])
    S[xr + 9:xr + 12] = np.where(on, y1, S[xr + 9:xr + 12])
    S[xr + 6:xr + 9] = np.where(on, out, S[xr + 6:xr + 9])
    S[init:init + 3] = np.where(on, 1.0, S[init:init + 3])
    res: F64 = np.where(on, out, x)
    return res


def _gyro_filter(S: F64, F: F64, gyro: F64, inv_dt: float) -> tuple[F64, F64]:
    """GyroPipeline.update's filtering: notches, the 2nd-order low pass, the acceleration."""
    x = _notch(S, F, gyro, _N0X1, _N0INIT, _N0B0)
    x = _notch(S, F, x, _N1X1, _N1INIT, _N1B0)
    d1, d2 = S[_LP_D1:_LP_D1 + 3], S[_LP_D2:_LP_D2 + 3]
    d0 = x - d1 * F[_LPA1] - d2 * F[_LPA2]
    rate = d0 * F[_LPB0] + d1 * F[_LPB1] + d2 * F[_LPB2]
    S[_LP_D2:_LP_D2 + 3] = d1
    S[_LP_D1:_LP_D1 + 3] = d0
    st = S[_ACC:_ACC + 3]
    acc = st + F[_ACCALPHA] * ((rate - S[_PREV:_PREV + 3]) * inv_dt - st)
    S[_ACC:_ACC + 3] = acc
    S[_PREV:_PREV + 3] = rate
    return rate, acc


def _qmul(a: Sequence[F64], b: Sequence[F64]) -> tuple[F64, F64, F64, F64]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _canonical(q: Sequence[F64]) -> tuple[F64, F64, F64, F64]:
    w, x, y, z = q
    first = np.where(x != 0.0, x, np.where(y != 0.0, y, z))
    flip = (w < 0.0) | ((w == 0.0) & (first < 0.0))
    return (np.where(flip, -w, w) + 0.0, np.where(flip, -x, x) + 0.0,
            np.where(flip, -y, y) + 0.0, np.where(flip, -z, z) + 0.0)


def _sq(x: F64) -> F64:
    """``x ** 2`` as CPython computes it for a float (libm ``pow``)."""
    out: F64 = np.power(x, np.full_like(x, 2.0))
    return out


def _attitude(P: F64, q: F64, qd: F64) -> F64:
    """AttitudeControl.update (no yaw feed-forward) for every vehicle."""
    w, x, y, z = q
    ez = (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)
    dw, dx, dy, dz = qd
    ezd = (2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx), dw * dw - dx * dx - dy * dy
           + dz * dz)
    # matrix::Quaternion(src = ez, dst = ezd)
    cx = ez[1] * ezd[2] - ez[2] * ezd[1]
    cy = ez[2] * ezd[0] - ez[0] * ezd[2]
    cz = ez[0] * ezd[1] - ez[1] * ezd[0]
    d = ez[0] * ezd[0] + ez[1] * ezd[1] + ez[2] * ezd[2]
    opp = (np.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5) & (d < 0.0)
    n2 = (_sq(ez[0]) + _sq(ez[1]) + _sq(ez[2])) * (_sq(ezd[0]) + _sq(ezd[1]) + _sq(ezd[2]))
    rw = np.where(opp, 0.0, d + np.sqrt(n2))
    if np.any(opp):
        a0, a1, a2 = np.abs(ez[0]), np.abs(ez[1]), np.abs(ez[2])
        o0 = np.where(a0 < a1, np.where(a0 < a2, 1.0, 0.0), 0.0)
        o1 = np.where(a0 < a1, 0.0, np.where(a1 < a2, 1.0, 0.0))
        o2 = 1.0 - o0 - o1
        cx = np.where(opp, ez[1] * o2 - ez[2] * o1, cx)
        cy = np.where(opp, ez[2] * o0 - ez[0] * o2, cy)
        cz = np.where(opp, ez[0] * o1 - ez[1] * o0, cz)
    nn = np.sqrt(rw * rw + cx * cx + cy * cy + cz * cz)
    red = (rw / nn, cx / nn, cy / nn, cz / nn)
    keep = (np.abs(red[1]) > 1.0 - 1e-5) | (np.abs(red[2]) > 1.0 - 1e-5)
    rq = _qmul(red, (w, x, y, z))
    red = (np.where(keep, dw, rq[0]), np.where(keep, dx, rq[1]), np.where(keep, dy, rq[2]),
           np.where(keep, dz, rq[3]))
    mix = _canonical(_qmul((red[0], -red[1], -red[2], -red[3]), (dw, dx, dy, dz)))
    mw = _clamp(mix[0], -1.0, 1.0)
    mz = _clamp(mix[3], -1.0, 1.0)
    yw = P[_YAWW]
    zero = np.zeros_like(mw)
    qn = _qmul(red, (np.cos(yw * np.arccos(mw)), zero, zero, np.sin(yw * np.arcsin(mz))))
    qe = _canonical(_qmul((w, -x, -y, -z), qn))
    r = np.empty((3, q.shape[1]))
    for i in range(3):
        r[i] = _clamp(2.0 * qe[1 + i] * P[_KX + i], -P[_LIMX + i], P[_LIMX + i])
    return r


def _rate_control(S: F64, P: F64, rate: F64, sp: F64, accel: F64, dt: float) -> F64:
    """RateControl.update (not landed): the torque, and the integrator in S."""
    integ = S[_INT:_INT + 3]
    e = sp - rate
    gp, gi, gd, gf = (P[_GPX:_GPZ + 1], P[_GIX:_GIZ + 1], P[_GDX:_GDZ + 1],
                      P[_GFX:_GFZ + 1])
    torque = gp * e + integ - gd * accel + gf * sp
    ei = np.where((S[_SATP:_SATP + 3] > 0.0) & (0.0 < e), 0.0, e)
    ei = np.where((S[_SATN:_SATN + 3] > 0.0) & (0.0 > ei), 0.0, ei)
    f = ei / _I_FACTOR_RATE
    f = 1.0 - f * f
    f = np.where(f > 0.0, f, 0.0)
    v = integ + f * gi * ei * dt
    lim = P[_ILX:_ILZ + 1]
    S[_INT:_INT + 3] = np.where(np.isfinite(v), _clamp(v, -lim, lim), integ)
    out: F64 = torque
    return out


def _thrust_model(u: F64, a: F64) -> F64:
    """chain._thrust_model per vehicle (identity where THR_MDL_FAC is off)."""
    on = (a > _FLT_EPSILON) & (a <= 1.0)
    a_s = np.where(on, a, 1.0)
    b = 1.0 - a_s
    t1 = b / (2.0 * a_s)
    t2 = b * b / (4.0 * a_s * a_s)
    with np.errstate(invalid="ignore"):
        pos = -t1 + np.sqrt(t2 + u / a_s)
        neg = t1 - np.sqrt(t2 - u / a_s)
    out = np.where(u > _FLT_EPSILON, pos, np.where(u < -_FLT_EPSILON, neg, u))
    res: F64 = np.where(on, out, u)
    return res

